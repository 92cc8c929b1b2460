"""A native Gymnasium vector env: N rollouts of ``glucorl/T1D-v0`` stepped as one batched
simulator (one ``Simulator`` of N rows) instead of N Python objects::

    import gymnasium, glucorl
    envs = gymnasium.make_vec("glucorl/T1D-v0", num_envs=1000, vectorization_mode="vector_entry_point",
                              patients="adult")        # rows cycle through the ten adults

Each row is exactly what one ``GlucoseGymEnv`` would be with the same patient and seeds: the
same observation, action map, reward and termination (the functions of :mod:`glucorl.envs`
that the single env, the TorchRL env and the evaluation harness share) and the same episodes
(:class:`glucorl.envs.Episodes`, as those two envs), checked against Gymnasium's
``SyncVectorEnv`` over N single envs in the tests.

patients: one name (every row), a group (``child``, ``adolescent``, ``adult``, ``all``), or a
list / comma string of names and groups; rows take them in turn (row i: names[i % len]).

Autoreset: Gymnasium 1.x's ``NEXT_STEP`` mode (``metadata["autoreset_mode"]``), as
``SyncVectorEnv`` by default: the step after a row terminates or truncates resets that row
(its action is ignored) and returns its first observation with reward 0 and both flags False.

Seeds: as the single env, a row's seed is an index into the pool (``seed_pool``, ``seed_base``),
every seed checked with :func:`glucorl.seeds.check_pool`. ``reset(seed=k)`` starts row i at
index k + i (a list gives one index per row); each later reset of a row takes the row's next
index (+1), so row i's j-th episode is index k + i + j, as N single envs under
``SyncVectorEnv`` would do. Give ``seed=[0, M, 2M, ...]`` for rows whose first M episodes
differ. ``reset()`` without a seed goes on from each row's next index (0, 1, ..., N−1 at first).

info (dict of arrays of N, each with its ``_key`` mask as Gymnasium's vector envs give):
``bg``, ``cgm`` (mg/dL), ``insulin`` (U/min delivered), ``cho`` (g/min eaten): the step's
means; ``seed`` (rollout seed), ``patient``, ``minute`` (since the start at t = 1440),
``reason`` ("" while running, "bg<10", "bg>1000" or "time limit").
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from glucorl.envs import (
    EnvConfig,
    Episodes,
    HistoryRewardFn,
    RewardFn,
    check_pool_index,
    env_config,
    env_patients,
    observation_bounds,
    termination_reason,
)
from glucorl.gym_env import RENDER_MODES, Trace, check_env_args
from glucorl.simulation.simulator import Simulator


class GlucoseVectorEnv(VectorEnv):
    """``num_envs`` rollouts of the paper's environment in one batched simulator (see the
    module docstring); the constructor keywords are the single env's (``patients`` and
    ``patient`` the same keyword), but a row keeps its patient: row i takes names[i % len]."""

    metadata: dict[str, Any] = {
        "render_modes": list(RENDER_MODES),
        "render_fps": 4,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        patients: str | Sequence[str] | None = None,
        config: EnvConfig | None = None,
        seed_pool: str = "train",
        seed_base: int = 0,
        render_mode: str | None = None,
        patient: str | Sequence[str] | None = None,
        patients_file: str | Path | None = None,
        reward: RewardFn | None = None,
        reward_fn: HistoryRewardFn | str | None = None,
        meals: str | None = None,
        episode_days: float | None = None,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        check_env_args(config, seed_pool, render_mode, reward, reward_fn)
        self.num_envs = int(num_envs)
        self.cfg = env_config(config, patients_file=patients_file, meals=meals, episode_days=episode_days)
        names = env_patients(patient, patients, self.cfg.sim.cohort, "adult#001")
        self.names = [names[i % len(names)] for i in range(self.num_envs)]
        self.render_mode = render_mode
        self._trace = Trace(self.num_envs) if render_mode is not None else None
        rows = list(range(self.num_envs))  # a seed stream per row, row i from pool index i
        self.episodes = Episodes(
            self.names,
            self.cfg,
            pool=seed_pool,
            seed_base=int(seed_base),
            first_seed=rows,
            streams=rows,
            reward=reward,
            reward_fn=reward_fn,
        )
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self.single_observation_space = spaces.Box(*observation_bounds(self.cfg), dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    @property
    def sim(self) -> Simulator | None:
        return self.episodes.sim

    @property
    def rollout_seeds(self) -> np.ndarray:
        """Each row's rollout seed (-1 before the first reset)."""
        return self.episodes.seeds

    # ----------------------------------------------------------------- helpers
    def _obs(self) -> np.ndarray:
        return self.episodes.observe().numpy().astype(np.float32, copy=True)

    def _info(self, values: dict[str, np.ndarray], reason: np.ndarray) -> dict[str, Any]:
        minute = self.episodes.elapsed().numpy().astype(np.int64)
        info = {
            **values,
            "seed": self.rollout_seeds.copy(),
            "patient": np.array(self.names, dtype=object),
            "minute": minute,
            "reason": reason,
        }
        mask = np.ones(self.num_envs, dtype=bool)
        return info | {f"_{k}": mask for k in info}

    def _last(self) -> dict[str, np.ndarray]:
        return {k: self.sim.last(k).numpy().astype(np.float64) for k in ("bg", "cgm", "insulin", "cho")}

    # ----------------------------------------------------------------- Gymnasium API
    def reset(
        self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every row's episode: with ``seed`` row i at pool index seed + i (or seed[i])."""
        if seed is not None:
            seeds = (
                [seed + i for i in range(self.num_envs)]
                if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)
                else list(seed)
            )
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be a non-negative int or {self.num_envs} of them (pool indices)")
            self.episodes.cursors = [check_pool_index(s) for s in seeds]
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; the vector env takes none")
        self.episodes.reset()
        self._autoreset[:] = False
        last = self._last()
        if self._trace is not None:
            self._trace.reset(
                range(self.num_envs), self.episodes.elapsed().numpy(), last["bg"], last["insulin"]
            )
        return self._obs(), self._info(last, np.full(self.num_envs, "", dtype=object))

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One 5-minute control step of every row; ``actions`` of shape (N, 1) (or (N,))."""
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=np.float64)
        if a.size != self.num_envs:
            raise ValueError(f"actions must have shape ({self.num_envs}, 1), got shape {a.shape}")
        a = a.reshape(self.num_envs)
        if not np.isfinite(a).all():
            bad = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ValueError(f"actions must be finite: row {bad} is {a[bad]!r} (check the policy's output)")
        a = np.clip(a, -1.0, 1.0)
        resetting = np.flatnonzero(self._autoreset)
        a[resetting] = 0.0  # those rows' states are replaced below; their actions are ignored
        res, reward, terminated, truncated = self.episodes.step(torch.as_tensor(a))
        reward = reward.numpy().astype(np.float64)
        terminated, truncated = terminated.numpy().copy(), truncated.numpy().copy()
        reason = termination_reason(res.bg, terminated, truncated)
        values = {k: getattr(res, k).numpy().astype(np.float64) for k in ("bg", "cgm", "insulin", "cho")}
        if len(resetting):
            self.episodes.reset(resetting)
            last = self._last()
            for k in values:
                values[k][resetting] = last[k][resetting]
            reward[resetting] = 0.0
            terminated[resetting] = truncated[resetting] = False
            reason[resetting] = ""
        self._autoreset = terminated | truncated
        if self._trace is not None:
            minute = self.episodes.elapsed().numpy()
            self._trace.add(minute, values["bg"], values["insulin"])
            if len(resetting):
                self._trace.reset(resetting, minute, values["bg"], values["insulin"])
        return self._obs(), reward, terminated, truncated, self._info(values, reason)

    def render(self) -> tuple[np.ndarray, ...] | None:
        """``render_mode="rgb_array"``: each row's BG/insulin trace of its episode so far, a
        tuple of N uint8 [480, 640, 3] frames (as ``SyncVectorEnv.render`` gives); ``None``
        without a render mode."""
        if self._trace is None:
            return None
        if self.sim is None:
            raise RuntimeError("call reset() before render()")
        return tuple(self._trace.frame(i, self.names[i]) for i in range(self.num_envs))
