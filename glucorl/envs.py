"""RL environments over the batched simulator (protocol §3): TorchRL ``GlucoseEnv`` with
``batch_size=[N]`` (N rollouts stepped together), and the pieces it shares with the policy
adapter used in evaluation (observation, action → insulin, reward), so training and
evaluation see exactly the same thing. :class:`Episodes` (seeds, start, partial reset,
truncation) is what ``GlucoseEnv`` and the two Gymnasium envs (:mod:`glucorl.gym_vector`,
:mod:`glucorl.gym_env`) run underneath.

Observation (paper): the last 48 per-step means of CGM and of insulin (4 hours), [2, 48],
scaled to order 1 as ln(CGM / 140 mg/dL) (−1.25 … 1.05 over the sensor's range) and
ln(1 + insulin / basal) (0 at no insulin, 0.69 at the basal rate, 3.79 at ω_b). Oracle: the
13 true states as ln(1 + max(x, 0) / x_ref), x_ref the patient's initial state (1,000 mg
for the empty gut).

Patient context (``context``, for the population policy): the patient's
:meth:`glucorl.patients.PatientTable.context` (standardized ln basal, ln body weight, ln CR, ln CF, age
group one-hot) as 7 constant channels after CGM and insulin, [9, 48].

Action a ∈ (−1, 1) (a tanh output): insulin = max(0, a)·ω_b U/min, ω_b = 43.2·basal; with
``residual_basal`` (a documented departure, not in the paper preset) insulin =
max(0, basal + a·ω_b) instead, so a = 0 is the basal rate and a < 0 lowers it.
RL-MA adds PID-MA's announced bolus (protocol §5, :class:`~glucorl.controllers.AnnouncedBolus`,
U, spread over the 5-minute step as bolus/5 U/min) by one of two maps (``ma_map``):

* ``"authors"`` (every preset; the authors' env): insulin = max(0, a·ω_b + bolus/5), floored
  once, as their pump did. The agent's rate a·ω_b is not floored on its own: a < 0 trims the
  bolus (by up to ω_b·5 U in a meal's step) and is 0 insulin between meals; a = 0 is "bolus
  only". No basal lies under the bolus, so ``residual_basal`` is refused with this map (its
  basal would sit under the bolus, which is the other map's behaviour).
* ``"floored"`` (glucorl's map before it followed the authors; jobs and checkpoints without
  ``ma_map`` ran it): the scratch map above, floored, plus bolus/5, the sum floored again.
  The agent cannot trim a positive bolus; with ``residual_basal`` the basal lies under it.

Start: every episode starts from the authors' stored state at t = 1440 min
(``warmup="stored"``, protocol §3), or after a warm-up day simulated per seed (``"simulated"``).

Reward: −Magni risk of the step's mean BG; BG < 10 or > 1000 mg/dL terminates the episode
and that step's reward gets −1e5 (``termination_penalty``). The transfer variant adds +100 to
every reward and has no penalty. ``reward_scale`` multiplies the result (1 in the paper).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache, lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from glucorl import evaluation, metrics
from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.controllers import AnnouncedBolus
from glucorl.simulation.simulator import SimConfig, Simulator, StepResult, init_states
from glucorl.validation import check, flags, is_number, positive

VARIANTS = ("scratch", "ma", "oracle")
REWARDS = ("paper", "transfer")
#: RL-MA's action maps (module docstring); the second is what glucorl ran before the first
MA_MAPS = ("authors", "floored")
LEGACY_MA_MAP = "floored"
WINDOW = 48


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the RL environment (units: days, mg/dL, U/min)."""

    sim: SimConfig = field(default_factory=lambda: SimConfig(dbar_units="paper"))
    variant: str = "scratch"  #: scratch (CGM+insulin), ma (+ announced bolus), oracle
    reward: str = "paper"  #: paper, transfer (+100, no termination penalty), or a user's module:function
    reward_scale: float = 1.0
    termination_penalty: float = 1e5
    episode_days: float = 20.0  #: training episode (truncated after it)
    warmup: str = "stored"  #: stored (the authors' state at t = 1440) or simulated
    warmup_days: int = 1
    warmup_controller: str = "bb"  #: controller of a simulated warm-up
    action_scale: float = 43.2  #: ω_b / basal
    residual_basal: bool = False
    ma_map: str = "authors"  #: RL-MA's bolus + action: authors (one floor) or floored
    context: bool = False  #: the patient context as extra constant channels

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; valid: {', '.join(VARIANTS)}")
        if self.reward not in REWARDS:
            reward_function(self.reward)  # a user's module:function, importable here
        evaluation.check_warmup(self.warmup, self.warmup_days, self.warmup_controller)
        check(
            self,
            {
                **positive(self, "reward_scale", "episode_days", "action_scale"),
                "termination_penalty": (
                    is_number(self.termination_penalty, 0.0, open_low=False),
                    "a number >= 0",
                ),
                "ma_map": (self.ma_map in MA_MAPS, ", ".join(MA_MAPS)),
                **flags(self, "residual_basal", "context"),
            },
        )
        if self.variant == "ma" and self.ma_map == "authors" and self.residual_basal:
            raise ValueError(
                "invalid residual_basal=True: the authors' RL-MA map (ma_map=authors) "
                "has no basal under the bolus; residual basal needs ma_map=floored"
            )
        if self.context and self.variant == "oracle":
            raise ValueError(
                "invalid context=True: the patient context extends the CGM/insulin "
                "window; Oracle observes the true states"
            )
        if self.episode_steps < 1:
            raise ValueError(
                f"invalid episode_days={self.episode_days!r}: shorter than one "
                f"{self.sim.control_minutes}-minute control step"
            )

    @classmethod
    def from_saved(cls, values: dict[str, Any]) -> EnvConfig:
        """The settings as ``dataclasses.asdict`` saved them (a checkpoint's ``env``); a setting
        saved before it existed takes the value those ran with (RL-MA: :data:`LEGACY_MA_MAP`)."""
        old = {"ma_map": LEGACY_MA_MAP} if values.get("variant") == "ma" else {}
        return cls(**(old | values | {"sim": SimConfig.from_dict(values["sim"])}))

    @property
    def obs_shape(self) -> tuple[int, ...]:
        if self.variant == "oracle":
            return (13,)
        return (2 + len(patient_table.CONTEXT_FEATURES) * self.context, WINDOW)

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_days * 1440 / self.sim.control_minutes))


def observation(sim: Simulator, cfg: EnvConfig, ref: Tensor | None = None) -> Tensor:
    """The agent's observation of every row, float32, [B, 2, 48] (or [B, 13] for Oracle)."""
    if cfg.variant == "oracle":
        if ref is None:
            ref = oracle_reference(sim)
        return torch.log1p(torch.clamp(sim.state, min=0.0) / ref).float()
    cgm = sim.history("cgm")[:, -WINDOW:]
    ins = sim.history("insulin")[:, -WINDOW:]
    if not (torch.isfinite(cgm).all() and torch.isfinite(ins).all()):
        raise ValueError("non-finite observation (NaN or infinite CGM/insulin)")
    # zeros before the first reading (only before any warm-up) read as 140 mg/dL
    cgm = torch.where(cgm > 0, cgm, torch.full_like(cgm, 140.0))
    obs = torch.stack([torch.log(cgm / 140.0), torch.log1p(ins / sim.basal[:, None])], dim=1).float()
    if cfg.context:
        ctx = _context(cfg.sim.cohort, tuple(sim.names)).to(obs.device)
        obs = torch.cat([obs, ctx[:, :, None].expand(-1, -1, obs.shape[-1])], dim=1)
    return obs


@lru_cache(maxsize=32)
def _context(cohort: str, names: tuple[str, ...]) -> Tensor:
    """The rows' patient context [B, 7] (float32) (``cohort``: the patients file's text the
    config carries), cached: a batch keeps its patients."""
    return torch.from_numpy(patient_table.table(cohort).context(list(names))).float()


def observation_bounds(
    cfg: EnvConfig, patients: Sequence[str] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The range of :func:`observation` over rollouts of ``patients`` (by default every patient
    of the config's table, ``cfg.sim.cohort``: the 30 and a patients file's; the
    Gymnasium envs use that, so every patient's env has the same space, as
    ``SyncVectorEnv`` requires), as float32 arrays of ``cfg.obs_shape``, each bound one
    float32 step outside the exact value.

    CGM channel: ln(sensor min / 140) … ln(sensor max / 140) (the sensor's clip; a reading of 0
    before any warm-up reads as 140, i.e. 0); insulin channel: ln(1 + pump min / basal) …
    ln(1 + pump max / basal), over the patients' basal rates (the step mean of the delivered
    rate lies within the pump's limits); context channels: their range over the 30 patients.
    All are finite for every clipping sensor; the unclipped ``none`` sensor leaves the CGM
    channel unbounded. Oracle: [0, ∞) (the true states are floored at 0 and have no upper
    bound).
    """
    table = patient_table.table(cfg.sim.cohort)
    patients = table.known_names() if patients is None else list(patients)
    if not patients:
        raise ValueError("observation_bounds needs at least one patient")
    shape = cfg.obs_shape
    if cfg.variant == "oracle":
        return np.zeros(shape, np.float32), np.full(shape, np.inf, np.float32)
    from glucorl.simulation.sensor import get_pump, get_sensor

    sensor, pump = get_sensor(cfg.sim.sensor), get_pump(cfg.sim.pump)
    basal = np.array([table.get(p).basal for p in patients])
    with np.errstate(divide="ignore"):
        cgm = (min(np.log(sensor.min / 140.0), 0.0), max(np.log(sensor.max / 140.0), 0.0))
    ins = (np.log1p(pump.min_rate / basal.max()), np.log1p(pump.max_rate / basal.min()))
    low = np.empty(shape, np.float32)
    high = np.empty(shape, np.float32)
    low[0], low[1] = cgm[0], ins[0]
    high[0], high[1] = cgm[1], ins[1]
    if cfg.context:
        ctx = table.context(table.known_names())
        low[2:] = ctx.min(0)[:, None]
        high[2:] = ctx.max(0)[:, None]
    return np.nextafter(low, np.float32(-np.inf)), np.nextafter(high, np.float32(np.inf))


def with_patients_file(config: EnvConfig, patients_file: str | Path | None) -> EnvConfig:
    """``config`` whose simulator carries the patients of ``patients_file`` (docs/patients.md:
    its CSV text in ``sim.cohort``, which is how a Ray worker's env, built from a pickled
    config, knows them), or ``config`` itself for None."""
    if patients_file is None:
        return config
    text = patient_table.read_table(patients_file).text
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, cohort=text))


def env_config(
    config: EnvConfig | None = None,
    *,
    patients_file: str | Path | None = None,
    meals: str | None = None,
    episode_days: float | None = None,
) -> EnvConfig:
    """The settings of an env built with the keywords every face takes alike (GlucoseEnv,
    GlucoseGymEnv, GlucoseVectorEnv): ``config`` (the paper preset by default) with the
    patients of ``patients_file`` (:func:`with_patients_file`), the meal schedule ``meals``
    (``SimConfig.meals``: ``"paper"``, ``"predictable:1"``, ``"none"``, ... protocol §4) and
    ``episode_days`` (days) in place of the config's, where given."""
    if config is not None and not isinstance(config, EnvConfig):
        raise TypeError(f"config must be a glucorl.envs.EnvConfig, got {type(config).__name__}")
    cfg = with_patients_file(config or EnvConfig(), patients_file)
    if meals is not None:
        if not isinstance(meals, str):
            raise TypeError(f"meals must be a meal-schedule name (str), got {type(meals).__name__}")
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, meals=meals))
    if episode_days is not None:
        cfg = dataclasses.replace(cfg, episode_days=episode_days)
    return cfg


def env_patients(
    patient: str | Sequence[str] | None, patients: str | Sequence[str] | None, cohort: str, default: str
) -> list[str]:
    """The names that ``patient`` or ``patients`` (the same keyword under two names; give one)
    stand for: a name, a group (``child``, ``adolescent``, ``adult``), ``all``, or a list /
    comma string of those (:meth:`glucorl.patients.PatientTable.resolve`), of the patients
    ``cohort`` (a patients file's text) adds to the 30; ``default`` when neither is given."""
    if patient is not None and patients is not None:
        raise ValueError("give patient= or patients= (the same keyword), not both")
    spec = patients if patient is None else patient
    if spec is None:
        spec = default
    if not isinstance(spec, str) and not (
        isinstance(spec, Sequence) and spec and all(isinstance(s, str) for s in spec)
    ):
        raise TypeError(f"patients must be a name, a group, 'all' or a list of names, got {spec!r}")
    return patient_table.table(cohort).resolve(spec)


def check_seed_pool(seed_pool: str) -> None:
    """``seed_pool`` is one of :data:`glucorl.seeds.POOLS` (else ``ValueError``)."""
    if seed_pool not in seed_pools.POOLS:
        raise ValueError(f"unknown seed_pool {seed_pool!r}; valid: {', '.join(seed_pools.POOLS)}")


def check_pool_index(seed: Any) -> int:
    """A seed given to ``reset(seed=...)`` / ``set_seed``: a non-negative int, the index of
    the rollout in the seed pool (protocol §3); else ``ValueError``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int (a pool index), got {seed!r}")
    return int(seed)


def oracle_reference(sim: Simulator) -> Tensor:
    init = init_states(sim.patients, sim.dtype, sim.device).T
    return torch.where(init > 0, init, torch.full_like(init, 1000.0))


class ActionMap:
    """a ∈ (−1, 1) → insulin (U/min) for the rows of a simulator (with RL-MA's bolus, by
    ``cfg.ma_map``: see the module docstring)."""

    def __init__(self, sim: Simulator, cfg: EnvConfig):
        self.cfg = cfg
        self.omega = cfg.action_scale * sim.basal
        self.bolus = AnnouncedBolus(sim) if cfg.variant == "ma" else None

    def reset(self, rows: Tensor | None = None) -> None:
        if self.bolus is not None:
            self.bolus.reset(rows)

    def __call__(self, sim: Simulator, action: Tensor) -> Tensor:
        a = action.reshape(len(sim)).to(sim.dtype)
        if not torch.isfinite(a).all():
            raise ValueError("non-finite action")
        if self.bolus is not None:
            bolus = self.bolus(sim.upcoming_meals(), sim.last("cgm"), sim.t)  # U, any sign
            bolus_rate = bolus / sim.config.control_minutes
            if self.cfg.ma_map == "authors":  # one floor: a < 0 trims the bolus
                return torch.clamp(a * self.omega + bolus_rate, min=0.0)
        if self.cfg.residual_basal:  # a < 0 lowers the basal rate, down to 0
            ins = torch.clamp(sim.basal + a * self.omega, min=0.0)
        else:
            ins = torch.clamp(a, min=0.0) * self.omega
        if self.bolus is not None:  # "floored": the agent's part floored, then the sum
            ins = torch.clamp(ins + bolus_rate, min=0.0)
        return ins


RewardFn = Callable[[Tensor], Tensor]
#: a reward of the last hour: (BG mg/dL [12], insulin U/min [12], oldest first) → float
HistoryRewardFn = Callable[[np.ndarray, np.ndarray], float]
#: the steps of the last hour a history reward sees (12 five-minute steps)
REWARD_WINDOW = 12


def history_reward_function(spec: HistoryRewardFn | str) -> HistoryRewardFn:
    """A reward of the last hour (``reward_fn`` of the envs): a callable, or a name:
    ``"paper"`` (−Magni risk of the newest step's mean BG: the paper's reward, the default)
    or a user's ``module:function`` (importable wherever the env runs). It is called once
    per row and step with the per-step means of BG (mg/dL, float64 [12]) and of the insulin
    delivered (U/min, float64 [12]) over the last hour, oldest first, the step just taken
    last, and returns a float; the termination penalty and ``reward_scale`` apply as to the
    paper's reward (:func:`reward_and_termination`)."""
    if callable(spec):
        return spec
    if spec == "paper":
        return paper_history_reward
    if isinstance(spec, str) and ":" in spec:
        return reward_function(spec)
    raise ValueError(
        f"unknown reward_fn {spec!r}; valid: a callable (bg [12] mg/dL, insulin [12] U/min) -> float, "
        "'paper', or module:function"
    )


def paper_history_reward(bg: np.ndarray, insulin: np.ndarray) -> float:
    """The paper's reward seen as a reward of the last hour: −Magni risk of the newest BG
    (mg/dL); ``insulin`` (U/min) is not used."""
    return float(-metrics.magni_risk(torch.as_tensor(bg[-1:], dtype=torch.float64))[0])


def history_reward(sim: Simulator, fn: HistoryRewardFn) -> RewardFn:
    """The batched reward (:data:`RewardFn`) that gives each row ``fn`` of its last hour of
    BG and insulin (``sim``'s history after the step)."""
    bg_hist = sim.history("bg")[:, -REWARD_WINDOW:].double().cpu().numpy()
    ins_hist = sim.history("insulin")[:, -REWARD_WINDOW:].double().cpu().numpy()

    def batched(bg: Tensor) -> Tensor:
        values = []
        for i in range(bg.shape[0]):
            v = fn(bg_hist[i].copy(), ins_hist[i].copy())
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v):
                raise ValueError(f"reward_fn returned {v!r}; it must return a finite float")
            values.append(float(v))
        return torch.tensor(values, dtype=bg.dtype, device=bg.device)

    return batched


@cache
def reward_function(spec: str) -> RewardFn:
    """The user's reward ``module:function`` (``EnvConfig.reward``), imported: a function of
    the per-step mean BG (a float64 tensor of any shape, mg/dL) returning the reward of each
    element (same shape). It must be importable wherever the env runs (Ray workers too)."""
    module, colon, name = spec.partition(":")
    if not (colon and module and name):
        raise ValueError(
            f"unknown reward {spec!r}; valid: {', '.join(REWARDS)}, or a function of "
            "the step's mean BG as module:function (e.g. mypkg.rewards:time_in_range)"
        )
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"reward {spec!r}: cannot import it ({exc})") from None
    if not callable(fn):
        raise ValueError(f"reward {spec!r} is not callable")
    return fn


def reward_and_termination(bg: Tensor, cfg: EnvConfig, fn: RewardFn | None = None) -> tuple[Tensor, Tensor]:
    """(reward [B], terminated [B] bool) of a step whose mean BG is ``bg`` (mg/dL): the
    paper's −risk(BG) minus the termination penalty (``transfer``: +100, no penalty), or a
    user's reward ``fn`` (else ``cfg.reward`` as module:function) in place of −risk(BG),
    the penalty as the paper's; all times ``reward_scale``."""
    terminated = (bg < evaluation.TERMINATION_LOW) | (bg > evaluation.TERMINATION_HIGH)
    if fn is None and cfg.reward not in REWARDS:
        fn = reward_function(cfg.reward)
    if fn is not None:
        r = torch.as_tensor(fn(bg), dtype=bg.dtype, device=bg.device)
        if r.shape != bg.shape:
            raise ValueError(
                f"the reward function gave shape {tuple(r.shape)} for BG of shape {tuple(bg.shape)}"
            )
    else:
        r = -metrics.magni_risk(bg)
    if cfg.reward == "transfer":
        r = r + 100.0
    else:
        r = r - cfg.termination_penalty * terminated.to(r.dtype)
    return r * cfg.reward_scale, terminated


def episode_figures(bg: np.ndarray, cfg: EnvConfig, fn: RewardFn | None = None) -> dict[str, np.ndarray]:
    """What this env would have returned for rollouts of per-step mean BG ``bg`` [R, T]
    (mg/dL; the evaluation harness runs every rollout its full length): ``steps`` [R], the
    control steps up to and including the one that terminates the episode (T if none does),
    and ``reward`` [R], the sum of the rewards of those steps, unscaled (``reward_scale``
    set aside: the reward of protocol §3, penalty included)."""
    b = torch.as_tensor(np.asarray(bg, dtype=np.float64))
    r, terminated = reward_and_termination(b, dataclasses.replace(cfg, reward_scale=1.0), fn)
    T = b.shape[1]
    last = torch.where(
        terminated.any(1),
        terminated.to(torch.int8).argmax(1),  # first terminating
        torch.full((b.shape[0],), T - 1),
    )
    alive = torch.arange(T)[None, :] <= last[:, None]
    return {"steps": (last + 1).numpy(), "reward": (r * alive).sum(1).numpy()}


def termination_reason(bg: Tensor, terminated: Any, truncated: Any) -> np.ndarray:
    """Why each row's episode ended at this step (object array): "bg<10", "bg>1000",
    "time limit", or "" (still running)."""
    low = f"bg<{evaluation.TERMINATION_LOW:g}"
    high = f"bg>{evaluation.TERMINATION_HIGH:g}"
    b = np.asarray(bg, dtype=np.float64).reshape(-1)
    term = np.asarray(terminated, dtype=bool).reshape(-1)
    trunc = np.asarray(truncated, dtype=bool).reshape(-1)
    out = np.full(b.shape, "", dtype=object)
    out[trunc] = "time limit"
    out[term & (b < evaluation.TERMINATION_LOW)] = low
    out[term & ~(b < evaluation.TERMINATION_LOW)] = high
    return out


def warmed_up(names: list[str], seeds: list[int], cfg: EnvConfig, days: float) -> Simulator:
    """A fresh simulator for these rows at the start of an episode (the evaluation harness's
    start, with this env's settings)."""
    return evaluation.warmed_up(
        names, seeds, cfg.sim, days, cfg.warmup, cfg.warmup_days, cfg.warmup_controller
    )


def _per_stream(value: int | Sequence[int], n: int, what: str) -> list[int]:
    values = [int(value)] * n if isinstance(value, (int, np.integer)) else [int(v) for v in value]
    if len(values) != n:
        raise ValueError(f"{what}: {len(values)} values for {n} seed streams")
    return values


class Episodes:
    """The episodes of B rows stepped together: what every face of the environment runs
    (the TorchRL :class:`GlucoseEnv`, Gymnasium's :class:`~glucorl.gym_vector.GlucoseVectorEnv`
    and :class:`~glucorl.gym_env.GlucoseGymEnv`), so they seed, start, reset and truncate alike.
    Units: simulator minutes (an episode starts at t = 1440 min, after the stored or simulated
    warm-up day), BG and CGM in mg/dL, insulin in U/min.

    Seeds (protocol §3): row i takes its seeds from stream ``streams[i]`` (default: one stream for
    all rows); stream k's seed is ``pool_seed(pool, seed_bases[k], cursors[k])`` and each reset
    of one of its rows advances ``cursors[k]`` by one (starting at ``first_seed[k]``). Every
    seed goes through :func:`glucorl.seeds.check_pool` before a cursor moves, so a training
    env can never see a test seed. ``seed_base`` and ``first_seed``: an int or one per stream.

    * :meth:`reset` starts the next episode of some rows: all of them in a new simulator (with
      its action map and Oracle reference), or a few warmed up apart and copied in while the
      other rows go on;
    * :meth:`step` maps the actions to insulin (:class:`ActionMap`), runs one control step and
      gives its reward and flags (:func:`reward_and_termination`; truncated: ``episode_days``
      elapsed and not terminated);
    * :meth:`observe` is every row's :func:`observation`, :meth:`elapsed` its minutes since the
      episode's start.
    """

    def __init__(
        self,
        names: Sequence[str],
        cfg: EnvConfig,
        *,
        pool: str = "train",
        seed_base: int | Sequence[int] = 0,
        first_seed: int | Sequence[int] = 0,
        streams: Sequence[int] | None = None,
        reward: RewardFn | None = None,
        reward_fn: HistoryRewardFn | str | None = None,
    ):
        self.names = list(names)
        self.cfg = cfg
        self.reward = reward  #: the user's reward function of the step's BG (None: ``cfg.reward``)
        if reward is not None and reward_fn is not None:
            raise ValueError("give reward= (of the step's BG) or reward_fn= (of the last hour), not both")
        #: the user's reward of the last hour (None: ``reward`` or ``cfg.reward``)
        self.reward_fn = None if reward_fn is None else history_reward_function(reward_fn)
        self.pool = pool
        self.streams = [0] * len(self.names) if streams is None else [int(k) for k in streams]
        if len(self.streams) != len(self.names):
            raise ValueError(f"{len(self.names)} patients but {len(self.streams)} streams")
        n_streams = max(self.streams, default=0) + 1
        self.seed_bases = _per_stream(seed_base, n_streams, "seed_base")
        self.cursors = _per_stream(first_seed, n_streams, "first_seed")  #: per stream: next pool index
        self.seeds = np.full(len(self.names), -1, dtype=np.int64)  #: each row's rollout seed (-1: none)
        self.sim: Simulator | None = None
        self.actions: ActionMap | None = None
        self.ref: Tensor | None = None  #: Oracle's reference states (None for the other variants)
        self.start: Tensor | None = None  #: [B] each row's episode start (simulator minute)

    def _take_seeds(self, rows: list[int]) -> list[int]:
        """The next seed of each row's stream, in order; the cursors move once all are checked."""
        cursors = list(self.cursors)
        seeds = []
        for i in rows:
            k = self.streams[i]
            seeds.append(seed_pools.pool_seed(self.pool, self.seed_bases[k], cursors[k]))
            cursors[k] += 1
        seed_pools.check_pool(seeds, self.pool)
        self.cursors = cursors
        self.seeds[rows] = seeds
        return seeds

    def reset(self, rows: Sequence[int] | None = None) -> None:
        """Start the next episode of ``rows`` with their next seeds: all rows (``None``, every
        row, or no simulator yet) in a new simulator; else those rows' warm-up apart, copied in
        (their action-map state reset, the Oracle reference kept: a row keeps its patient)."""
        B = len(self.names)
        rows = list(range(B)) if rows is None or self.sim is None else [int(i) for i in rows]
        if not rows:
            return
        seeds = self._take_seeds(rows)
        if len(rows) == B:
            self.sim = warmed_up(self.names, seeds, self.cfg, self.cfg.episode_days)
            self.actions = ActionMap(self.sim, self.cfg)
            self.ref = oracle_reference(self.sim) if self.cfg.variant == "oracle" else None
            self.start = self.sim.t.clone()
            return
        idx = torch.as_tensor(rows)
        side = warmed_up([self.names[i] for i in rows], seeds, self.cfg, self.cfg.episode_days)
        self.sim.load_rows(idx, side)
        self.actions.reset(idx)
        self.start[idx] = side.t

    def step(self, action: Tensor) -> tuple[StepResult, Tensor, Tensor, Tensor]:
        """One control step of every row for actions a ∈ [−1, 1] ([B] or [B, 1]): the step's
        means, and reward [B], terminated [B] and truncated [B] (bool)."""
        sim = self.sim
        res = sim.step(self.actions(sim, action))
        fn = self.reward if self.reward_fn is None else history_reward(sim, self.reward_fn)
        reward, terminated = reward_and_termination(res.bg, self.cfg, fn)
        truncated = (self.elapsed() >= self.cfg.episode_steps * sim.config.control_minutes) & ~terminated
        return res, reward, terminated, truncated

    def observe(self) -> Tensor:
        return observation(self.sim, self.cfg, self.ref)

    def elapsed(self) -> Tensor:
        """[B] minutes since each row's episode started (int64)."""
        return self.sim.t - self.start


class GlucoseEnv(EnvBase):
    """N rollouts of the paper's environment stepped together (TorchRL ``EnvBase``) over
    :class:`Episodes`.

    patients (or patient, the same keyword): a list gives one row per name (repeats kept); a
    name, a group or ``all`` one row per patient of it. Seeds come from ``seed_pool`` (train by
    default): each reset of a row takes the next seed of its stream (protocol §3: indices 0, 1, 2, ... of the base's block), checked with
    :func:`glucorl.seeds.check_pool`, so a training env can never see a test seed. A stream is
    one run's share of the rows: ``streams`` gives each row's stream (default: one stream),
    and ``seed_base`` and ``first_seed`` (the index in the pool of the stream's first seed;
    collectors of one run get disjoint ranges) are an int or one per stream.
    ``seed_cursors`` are the indices of each stream's next seed. ``patients_file``: the
    user's patients (docs/patients.md); ``reward``: a function of the step's mean BG (mg/dL)
    in place of the paper's −risk (:func:`reward_and_termination`); ``reward_fn``: a reward of
    the last hour of BG and insulin (:func:`history_reward_function`); ``meals``,
    ``episode_days``: the config's meal schedule and episode length in its place
    (:func:`env_config`). ``set_seed(k)``: the next resets take pool index k on, as the
    Gymnasium envs' ``reset(seed=k)``. The observation spec is ``Bounded`` by
    :func:`observation_bounds` (the Gymnasium envs' Box), ``Unbounded`` where a bound is
    infinite (Oracle, the unclipped sensor).
    Keys: ``observation`` (float32), ``action`` [N, 1], ``reward`` [N, 1], ``done``,
    ``terminated``, ``truncated`` (after ``episode_days``), and ``bg``/``cgm``/``insulin``
    (the step's means, float32) for logging.
    """

    def __init__(
        self,
        patients: str | Sequence[str] | None = None,
        config: EnvConfig | None = None,
        *,
        seed_base: int | Sequence[int] = 0,
        seed_pool: str = "train",
        first_seed: int | Sequence[int] = 0,
        streams: Sequence[int] | None = None,
        device: str | torch.device = "cpu",
        patients_file: str | Path | None = None,
        reward: RewardFn | None = None,
        reward_fn: HistoryRewardFn | str | None = None,
        meals: str | None = None,
        episode_days: float | None = None,
        patient: str | Sequence[str] | None = None,
    ):
        self.cfg = env_config(config, patients_file=patients_file, meals=meals, episode_days=episode_days)
        if isinstance(patients, (list, tuple)) and patient is None:
            self.names = list(patients)  # one row per name, repeats kept
            patient_table.table(self.cfg.sim.cohort).rows(
                self.names
            )  # UnknownPatientError names the valid ones
        else:  # a name, a group, all: one row per patient
            self.names = env_patients(patient, patients, self.cfg.sim.cohort, "adult#001")
        check_seed_pool(seed_pool)
        N = len(self.names)
        super().__init__(batch_size=torch.Size([N]), device=device)
        self.episodes = Episodes(
            self.names,
            self.cfg,
            pool=seed_pool,
            seed_base=seed_base,
            first_seed=first_seed,
            streams=streams,
            reward=reward,
            reward_fn=reward_fn,
        )
        self._first_seeds = list(self.episodes.cursors)
        low, high = observation_bounds(self.cfg)
        if np.isfinite(low).all() and np.isfinite(high).all():
            obs_spec = Bounded(
                low=torch.from_numpy(low).expand(N, *low.shape),
                high=torch.from_numpy(high).expand(N, *high.shape),
                shape=(N, *self.cfg.obs_shape),
                dtype=torch.float32,
                device=device,
            )
        else:  # Oracle's states and the unclipped sensor have no upper bound
            obs_spec = Unbounded(shape=(N, *self.cfg.obs_shape), dtype=torch.float32, device=device)
        self.observation_spec = Composite(
            observation=obs_spec,
            bg=Unbounded(shape=(N, 1), dtype=torch.float32, device=device),
            cgm=Unbounded(shape=(N, 1), dtype=torch.float32, device=device),
            insulin=Unbounded(shape=(N, 1), dtype=torch.float32, device=device),
            shape=(N,),
            device=device,
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(N, 1), dtype=torch.float32, device=device)
        self.reward_spec = Unbounded(shape=(N, 1), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            {
                k: Binary(n=1, shape=(N, 1), dtype=torch.bool, device=device)
                for k in ("done", "terminated", "truncated")
            },
            shape=(N,),
            device=device,
        )

    @property
    def sim(self) -> Simulator | None:
        return self.episodes.sim

    # -- seeds
    @property
    def seed_cursors(self) -> list[int]:
        """Per stream, the index in the pool of the seed its next reset will take."""
        return list(self.episodes.cursors)

    @seed_cursors.setter
    def seed_cursors(self, cursors: Sequence[int]) -> None:
        self.episodes.cursors = _per_stream(list(cursors), len(self.episodes.cursors), "seed_cursors")

    def _set_seed(self, seed: int | None) -> None:
        """``set_seed(k)``: the next resets take pool index k on, as Gymnasium's
        ``reset(seed=k)`` (a stream's cursor is k plus its ``first_seed`` offset from the
        first stream's, so the default one stream's rows take k, k + 1, ..., k + N − 1, as
        the vector env's rows do); ``seed_base`` is kept."""
        if seed is not None:
            check_pool_index(seed)
            self.episodes.cursors = [int(seed) + f - self._first_seeds[0] for f in self._first_seeds]

    # -- TorchRL API
    def _obs_td(self, extra: dict[str, Tensor] | None = None) -> TensorDict:
        sim = self.sim
        td = {
            "observation": self.episodes.observe().to(self.device),
            "bg": sim.last("bg").float()[:, None].to(self.device),
            "cgm": sim.last("cgm").float()[:, None].to(self.device),
            "insulin": sim.last("insulin").float()[:, None].to(self.device),
        }
        if extra:
            td.update(extra)
        return TensorDict(td, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        rows = None
        if tensordict is not None and "_reset" in tensordict.keys():
            rows = tensordict.get("_reset").reshape(len(self.names)).cpu().nonzero()[:, 0].tolist()
        self.episodes.reset(rows)
        return self._obs_td()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        _, reward, terminated, truncated = self.episodes.step(tensordict.get("action").cpu())
        terminated = terminated[:, None].to(self.device)
        truncated = truncated[:, None].to(self.device)
        return self._obs_td(
            {
                "reward": reward.float()[:, None].to(self.device),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            }
        )
