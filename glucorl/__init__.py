"""glucorl: distributed deep RL for closed-loop blood glucose control (Fox et al., MLHC 2020)."""

__version__ = "0.1.0"
