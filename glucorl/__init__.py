"""glucorl: distributed deep RL for closed-loop blood glucose control (Fox et al., MLHC 2020)."""

__version__ = "0.1.0"

# Gymnasium id (protocol §3 env, glucorl/gym_env.py): imports gymnasium only, never torch; skipped
# when already registered (re-import) or when gymnasium is absent.
try:
    import gymnasium as _gym
except ImportError:  # pragma: no cover - gymnasium is a dependency
    _gym = None
if _gym is not None and "glucorl/T1D-v0" not in _gym.registry:
    _gym.register(
        id="glucorl/T1D-v0",
        entry_point="glucorl.gym_env:GlucoseGymEnv",
        vector_entry_point="glucorl.gym_vector:GlucoseVectorEnv",
        max_episode_steps=None,
    )
del _gym


def __getattr__(name: str):
    """The user's API, imported on first use (``import glucorl`` stays free of torch):
    ``glucorl.load_policy`` (:mod:`glucorl.policy`) and ``glucorl.evaluate_controller``
    (:mod:`glucorl.user_controller`), docs/controllers.md."""
    if name == "load_policy":
        from glucorl.policy import load_policy

        return load_policy
    if name == "evaluate_controller":
        from glucorl.user_controller import evaluate_controller

        return evaluate_controller
    raise AttributeError(f"module 'glucorl' has no attribute {name!r}")
