"""A run's training budget and its rule, in one place: how many updates a run owes for the
frames it has collected, how many epochs and updates its budget gives it, and when its
training is done. :attr:`glucorl.agents.config.TrainConfig.budget` builds it from a config;
the paper runner's estimate (``glucorl.experiments.estimate``) plans with it and the group
driver (``workers.run.GroupDriver``) keeps its learner to it.

Three budgets, per run: ``epochs``, ``updates`` and ``minutes`` (wall time of the training
loop); training ends at the first epoch end where any of them is spent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Budget:
    """A run's budget (``epochs``, ``updates``, ``minutes``; None: no such limit) and what
    the update rule needs of its config: ``utd`` updates per collected frame (> 0 where
    ``updates`` is set) from ``learn_start`` frames per run on, ``epoch_frames`` frames per
    run in one epoch."""

    epochs: int
    updates: int | None
    minutes: float | None
    utd: float
    learn_start: int
    epoch_frames: int

    def owed(self, frames: float, learn_from: float | None = None) -> float:
        """Updates a run owes after ``frames`` frames per run: ``utd`` per frame since
        learning started at ``learn_from`` frames (default :attr:`learn_start`; a collector
        call may overshoot it, and the driver counts from the frames it had then), none
        before, at most ``updates``."""
        start = self.learn_start if learn_from is None else learn_from
        owed = max(0.0, self.utd * (frames - start))
        return owed if self.updates is None else min(owed, float(self.updates))

    def epochs_for(self, updates: float) -> int:
        """Epochs of a run until it has done ``updates`` updates (utd > 0): epoch e ends once
        (e + 1)·``epoch_frames`` frames per run are collected, and a run owes ``utd`` updates
        per frame after ``learn_start``."""
        return max(1, math.ceil((updates / self.utd + self.learn_start) / self.epoch_frames))

    def planned(self) -> tuple[int, float]:
        """(epochs, updates per run) that ``epochs`` and ``updates`` give a run, ``minutes``
        aside (:meth:`epochs_for`; at most ``updates``)."""
        epochs = self.epochs if self.updates is None else min(self.epochs, self.epochs_for(self.updates))
        return epochs, self.owed(epochs * self.epoch_frames)

    def done(self, epochs: int, updates: int, minutes: float) -> bool:
        """Whether a run's training is over after ``epochs`` epochs, ``updates`` updates
        (per run) and ``minutes`` of wall time: any of its budgets spent."""
        return (
            epochs >= self.epochs
            or (self.minutes is not None and minutes >= self.minutes)
            or (self.updates is not None and updates >= self.updates)
        )

    @property
    def counts_epochs(self) -> bool:
        """Whether the epochs alone end the training (no updates or minutes budget), so an
        epoch count of a total can be shown."""
        return self.minutes is None and self.updates is None
