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
``reward_fn``: a reward of the last hour instead, (BG [12] mg/dL, insulin [12] U/min) → float
(:func:`glucorl.envs.history_reward_function`), the penalty kept.
Truncation after ``EnvConfig.episode_days`` (20 days = 5,760 steps by default; the
``episode_days`` keyword sets it, ``meals`` the meal schedule of protocol §4).
Patients: ``patient`` (or ``patients``) a name, a group, ``all`` or a list: with several,
each reset draws one with ``np_random`` (seeded by ``reset(seed=...)``), named in ``info``.
``render_mode="rgb_array"``: ``render()`` is the episode's BG/insulin trace so far.
The keywords, seeds and bounds are those of the TorchRL and the vector env (docs/gymnasium.md).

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

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from glucorl.envs import (
    EnvConfig,
    Episodes,
    HistoryRewardFn,
    RewardFn,
    check_pool_index,
    check_seed_pool,
    env_config,
    env_patients,
    observation_bounds,
    termination_reason,
)
from glucorl.simulation.simulator import Simulator

RENDER_MODES = ("rgb_array",)
#: the size of ``render()``'s frame (pixels)
RENDER_SIZE = (480, 640)


def check_env_args(
    config: EnvConfig | None,
    seed_pool: str,
    render_mode: str | None,
    reward: RewardFn | None = None,
    reward_fn: HistoryRewardFn | str | None = None,
) -> None:
    """The constructor keywords the single and the vector env share, checked alike."""
    if reward is not None and not callable(reward):
        raise TypeError(
            f"reward must be a function of the step's mean BG (mg/dL), got {type(reward).__name__}"
        )
    if reward_fn is not None and not (callable(reward_fn) or isinstance(reward_fn, str)):
        raise TypeError(
            "reward_fn must be a function (bg [12] mg/dL, insulin [12] U/min) -> float or its "
            f"name, got {type(reward_fn).__name__}"
        )
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode={render_mode!r} is not supported; valid: None, {', '.join(RENDER_MODES)}"
        )
    check_seed_pool(seed_pool)
    if config is not None and not isinstance(config, EnvConfig):
        raise TypeError(f"config must be a glucorl.envs.EnvConfig, got {type(config).__name__}")


class Trace:
    """What ``render()`` draws: each row's per-step means since its episode started (minutes
    since the start, BG mg/dL, insulin U/min delivered), kept only when rendering."""

    def __init__(self, rows: int):
        self.steps: list[list[tuple[int, float, float]]] = [[] for _ in range(rows)]

    def reset(self, rows, minute, bg, insulin) -> None:
        for i in rows:
            self.steps[i] = [(int(minute[i]), float(bg[i]), float(insulin[i]))]

    def add(self, minute, bg, insulin) -> None:
        for i, row in enumerate(self.steps):
            row.append((int(minute[i]), float(bg[i]), float(insulin[i])))

    def frame(self, row: int, patient: str) -> np.ndarray:
        """The BG and insulin trace of ``row`` so far, RGB uint8 [H, W, 3] (:data:`RENDER_SIZE`)."""
        return render_trace(np.array(self.steps[row], dtype=np.float64).reshape(-1, 3), patient)


def render_trace(steps: np.ndarray, patient: str) -> np.ndarray:
    """An episode's trace as an RGB image, uint8 [480, 640, 3]: BG (mg/dL, the 70–180 mg/dL
    target range shaded, at least 0–400 mg/dL) above, insulin delivered (U/min) below,
    against hours since the episode's start. ``steps``: rows of (minute, BG, insulin)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = RENDER_SIZE
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax_bg, ax_ins = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    hours = steps[:, 0] / 60.0
    ax_bg.axhspan(70, 180, color="tab:green", alpha=0.15, lw=0)
    ax_bg.plot(hours, steps[:, 1], color="tab:blue", lw=1.2)
    ax_bg.set_ylabel("BG (mg/dL)")
    ax_bg.set_ylim(0, max(400.0, float(steps[:, 1].max(initial=0.0)) * 1.05))
    ax_bg.set_title(f"{patient}: {hours[-1] if len(hours) else 0:.1f} h", fontsize=10)
    ax_ins.step(hours, steps[:, 2], where="post", color="tab:orange", lw=1.0)
    ax_ins.set_ylabel("insulin (U/min)")
    ax_ins.set_xlabel("hours since the episode's start")
    ax_ins.set_xlim(0, max(1.0, float(hours.max(initial=0.0))))
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


class GlucoseGymEnv(gym.Env):
    """One rollout of the paper's environment as a ``gymnasium.Env``.

    patient (or patients, the same keyword): a simglucose patient name (``adult#001``,
    ``child#006``, ...), or several: a group (``child``, ``adolescent``, ``adult``), ``all``,
    or a list / comma string of names and groups, of which each reset draws one with the
    env's RNG (``np_random``, seeded by ``reset(seed=...)``); ``info["patient"]`` names it.
    config: the environment settings (:class:`glucorl.envs.EnvConfig`, the paper preset by
    default); meals, episode_days: the config's ``sim.meals`` (protocol §4) and
    ``episode_days`` in its place; seed_pool / seed_base: where rollout seeds come from (see
    the module docstring); render_mode: ``None`` or ``"rgb_array"`` (``render()`` gives the
    BG/insulin trace of the episode so far, uint8 [480, 640, 3]); reward: a function of the
    step's mean BG (a tensor, mg/dL) in place of −risk; reward_fn: a reward of the last hour
    (:func:`glucorl.envs.history_reward_function`: (BG [12] mg/dL, insulin [12] U/min) →
    float, or a name).

    ``info`` of ``step``: ``bg``, ``cgm`` (mg/dL), ``insulin`` (U/min delivered), ``cho``
    (g/min eaten): the step's means; ``seed`` (the rollout seed), ``patient``, ``minute``
    (simulator minutes since the start at t = 1440), ``reason`` ("" while running, "bg<10",
    "bg>1000" or "time limit"). ``reset`` gives the same keys for the last step of the
    warm-up day. For N rollouts as one batched simulator: ``gymnasium.make_vec(...,
    vectorization_mode="vector_entry_point")`` (:mod:`glucorl.gym_vector`).
    """

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(
        self,
        patient: str | Sequence[str] | None = None,
        config: EnvConfig | None = None,
        seed_pool: str = "train",
        seed_base: int = 0,
        render_mode: str | None = None,
        patients_file: str | Path | None = None,
        reward: RewardFn | None = None,
        reward_fn: HistoryRewardFn | str | None = None,
        meals: str | None = None,
        episode_days: float | None = None,
        patients: str | Sequence[str] | None = None,
    ):
        super().__init__()
        check_env_args(config, seed_pool, render_mode, reward, reward_fn)
        self.cfg = env_config(config, patients_file=patients_file, meals=meals, episode_days=episode_days)
        #: the patients a reset draws from (one: every reset's)
        self.patients = env_patients(patient, patients, self.cfg.sim.cohort, "adult#001")
        self.render_mode = render_mode
        self.patient = self.patients[0]
        self.episodes = Episodes(
            [self.patient],
            self.cfg,
            pool=seed_pool,
            seed_base=int(seed_base),
            reward=reward,
            reward_fn=reward_fn,
        )
        self._trace = Trace(1) if render_mode is not None else None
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
        """Start a rollout: with ``seed`` the pool's rollout of index ``seed`` (and ``np_random``
        seeded with it), else the next index, from the configured start (protocol §3); with
        several patients, one drawn with ``np_random``. ``options``: ``{"patient": name}``
        starts that patient (of the env's) instead of a draw; no other option is known."""
        if seed is not None:
            self.episodes.cursors = [check_pool_index(seed)]
        super().reset(seed=seed)
        options = dict(options or {})
        chosen = options.pop("patient", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; valid: patient")
        if chosen is not None:
            if chosen not in self.patients:
                raise ValueError(
                    f"options['patient']={chosen!r} is not one of the env's: {', '.join(self.patients)}"
                )
            self.patient = chosen
        elif len(self.patients) > 1:
            self.patient = self.patients[int(self.np_random.integers(len(self.patients)))]
        self.episodes.names = [self.patient]
        self.episodes.reset()
        self._done = False
        sim = self.sim
        info = self._info(
            float(sim.last("bg")[0]),
            float(sim.last("cgm")[0]),
            float(sim.last("insulin")[0]),
            float(sim.last("cho")[0]),
        )
        if self._trace is not None:
            self._trace.reset([0], [info["minute"]], [info["bg"]], [info["insulin"]])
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
        if self._trace is not None:
            self._trace.add([info["minute"]], [info["bg"]], [info["insulin"]])
        return self._obs(), float(reward[0]), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: the BG/insulin trace of the episode so far, uint8
        [480, 640, 3] (:func:`render_trace`); ``None`` without a render mode."""
        if self._trace is None:
            return None
        if self.sim is None:
            raise RuntimeError("call reset() before render()")
        return self._trace.frame(0, self.patient)
