"""Gymnasium face of the paper's environment (protocol §3), for people who use simglucose today.

``GlucoseGymEnv`` is one rollout (a :class:`~glucorl.simulation.simulator.Simulator` with one
row) built only from the pieces that the TorchRL ``GlucoseEnv`` and the evaluation harness
share (:mod:`glucorl.envs`): :class:`~glucorl.envs.Episodes` (seeds, start, truncation; the
TorchRL and the vector env run it too) over :func:`~glucorl.envs.observation`,
:class:`~glucorl.envs.ActionMap` and :func:`~glucorl.envs.reward_and_termination`. It is
registered as ``glucorl/T1D-v0``::

    import gymnasium, glucorl
    env = gymnasium.make("glucorl/T1D-v0", patient="adolescent#001")

Observation: float32 (2, 48) — ln(CGM / 140 mg/dL) and ln(1 + insulin / basal) over the last
48 five-minute steps (4 hours), oldest first; (13,) true states for ``variant="oracle"``.
Action: shape (1,), a ∈ [−1, 1]; insulin = max(0, a)·43.2·basal U/min held for 5 minutes.
Out-of-range actions are clipped to [−1, 1] (as Gymnasium users expect of a Box action
space); NaN or infinite actions raise ``ValueError``.
Reward: −Magni risk of the step's mean BG (true subcutaneous glucose); BG < 10 or > 1000 mg/dL
terminates with −1e5 added (``EnvConfig(reward="transfer")``: +100 per step, no penalty).
Truncation after ``EnvConfig.episode_days`` (20 days = 5,760 steps by default).

Seeds: ``reset(seed=k)`` starts the rollout of index ``k`` of the seed pool (``seed_pool``
"train", "validation", "test" or "screen", base ``seed_base`` 0–9, a restart's block of
:mod:`glucorl.seeds`: seed = pool · 1,000,000 + base · 100,000 + k); a reset without
a seed takes the next index (k + 1 after ``reset(seed=k)``; 0, 1, 2, ... from construction).
Every rollout seed goes through :func:`glucorl.seeds.check_pool`, so a training env never
sees a test seed (``SeedPoolError``). Each reset starts from the authors' stored state at
t = 1440 min (``EnvConfig.warmup="stored"``, the default) or simulates a warm-up day first
(``"simulated"``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.envs import (
    EnvConfig,
    Episodes,
    RewardFn,
    observation_bounds,
    termination_reason,
    with_patients_file,
)
from glucorl.simulation.simulator import Simulator


def check_env_args(
    config: EnvConfig | None, seed_pool: str, render_mode: str | None, reward: RewardFn | None = None
) -> None:
    """The constructor keywords the single and the vector env share, checked alike."""
    if reward is not None and not callable(reward):
        raise TypeError(
            f"reward must be a function of the step's mean BG (mg/dL), got {type(reward).__name__}"
        )
    if render_mode is not None:
        raise ValueError(f"render_mode={render_mode!r} is not supported; valid: None")
    if seed_pool not in seed_pools.POOLS:
        raise ValueError(f"unknown seed_pool {seed_pool!r}; valid: {', '.join(seed_pools.POOLS)}")
    if config is not None and not isinstance(config, EnvConfig):
        raise TypeError(f"config must be a glucorl.envs.EnvConfig, got {type(config).__name__}")


class GlucoseGymEnv(gym.Env):
    """One rollout of the paper's environment as a ``gymnasium.Env``.

    patient: a simglucose patient name (``adult#001``, ``child#006``, ...); config: the
    environment settings (:class:`glucorl.envs.EnvConfig`, the paper preset by default);
    seed_pool / seed_base: where rollout seeds come from (see the module docstring);
    render_mode: only ``None`` (no rendering).

    ``info`` of ``step``: ``bg``, ``cgm`` (mg/dL), ``insulin`` (U/min delivered), ``cho``
    (g/min eaten): the step's means; ``seed`` (the rollout seed), ``patient``, ``minute``
    (simulator minutes since the start at t = 1440), ``reason`` ("" while running, "bg<10",
    "bg>1000" or "time limit"). ``reset`` gives the same keys for the last step of the
    warm-up day. For N rollouts as one batched simulator: ``gymnasium.make_vec(...,
    vectorization_mode="vector_entry_point")`` (:mod:`glucorl.gym_vector`).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        patient: str = "adult#001",
        config: EnvConfig | None = None,
        seed_pool: str = "train",
        seed_base: int = 0,
        render_mode: str | None = None,
        patients_file: str | Path | None = None,
        reward: RewardFn | None = None,
    ):
        super().__init__()
        check_env_args(config, seed_pool, render_mode, reward)
        self.cfg = with_patients_file(config or EnvConfig(), patients_file)
        patient_table.table(self.cfg.sim.cohort).get(patient)  # raises a clear error listing the valid names
        self.render_mode = render_mode
        self.patient = patient
        self.episodes = Episodes([patient], self.cfg, pool=seed_pool, seed_base=int(seed_base), reward=reward)
        self._done = False
        low, high = observation_bounds(self.cfg)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    @property
    def sim(self) -> Simulator | None:
        return self.episodes.sim

    @property
    def rollout_seed(self) -> int | None:
        """The rollout's seed (None before the first reset)."""
        seed = int(self.episodes.seeds[0])
        return None if seed < 0 else seed

    # ----------------------------------------------------------------- helpers
    def _obs(self) -> np.ndarray:
        return self.episodes.observe()[0].numpy().copy()

    def _info(self, bg: float, cgm: float, insulin: float, cho: float, reason: str = "") -> dict[str, Any]:
        return {
            "bg": bg,
            "cgm": cgm,
            "insulin": insulin,
            "cho": cho,
            "seed": self.rollout_seed,
            "patient": self.patient,
            "minute": int(self.episodes.elapsed()[0]),
            "reason": reason,
        }

    # ----------------------------------------------------------------- Gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a rollout: with ``seed`` the pool's rollout of index ``seed``, else the next
        index, from the configured start (protocol §3). ``options`` is accepted and ignored."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a non-negative int (a pool index), got {seed!r}")
            self.episodes.cursors = [int(seed)]
        super().reset(seed=seed)
        self.episodes.reset()
        self._done = False
        sim = self.sim
        info = self._info(
            float(sim.last("bg")[0]),
            float(sim.last("cgm")[0]),
            float(sim.last("insulin")[0]),
            float(sim.last("cho")[0]),
        )
        return self._obs(), info

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One 5-minute control step; ``action`` of shape (1,) (a scalar is accepted)."""
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.size != 1:
            raise ValueError(f"action must have shape (1,), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(
                f"action must be finite, got {a.reshape(-1)[0]!r} "
                "(NaN or infinity; check the policy's output)"
            )
        a = np.clip(a.reshape(1), -1.0, 1.0)
        res, reward, terminated, truncated = self.episodes.step(torch.as_tensor(a))
        terminated, truncated = bool(terminated[0]), bool(truncated[0])
        self._done = terminated or truncated
        info = self._info(
            float(res.bg[0]),
            float(res.cgm[0]),
            float(res.insulin[0]),
            float(res.cho[0]),
            termination_reason(res.bg, terminated, truncated)[0],
        )
        return self._obs(), float(reward[0]), terminated, truncated, info

    def render(self) -> None:
        return None
