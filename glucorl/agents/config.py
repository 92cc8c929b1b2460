"""Hyper-parameters of a training job in one typed config, with three presets.

``paper``   protocol §6 exactly: GRU 2×128 for π, Q and V, batch 256, replay 1e6, one update per
            transition, one 20-day episode per epoch, validation on one 10-day rollout on a
            new validation seed every epoch (``val_seeds="per-epoch"``), 300 epochs (50 for
            RL-Trans), paper reward, no reward scaling; as the authors' loop, no
            uniform-random actions and no update before one epoch of the run's own
            transitions (``learn_after`` = 5,760 frames: epoch 0 only collects); no safety
            screen (``screen_rollouts=0``: the authors' rule picks; the model-selection
            study reports the screen beside it).
``laptop``  what learns something useful on 2 CPU cores in an hour. The paper's GRU 2×128
            is a few hundred times slower per update than an MLP on a CPU
            (bench/learner_throughput.py measures both; its figures on the development
            machine: :data:`glucorl.experiments.REFERENCE_UPDATE_RATES`), so the laptop
            preset uses an MLP 2×64 over the flattened 4-hour window,
            8 rollouts in parallel with 2-day episodes (more starts, more meals per minute
            of wall time), rewards × 0.01 (order-1 targets for the critics), and insulin =
            max(0, basal + a·ω_b) with ω_b = 5·basal (a = 0 is the basal rate; the
            paper's 43.2·basal puts "basal" at a = 0.023 and half the action space at "no
            insulin", the trap measured in docs/agents.md). RL-MA has no residual basal: the
            authors' map max(0, a·ω_b + bolus/5) puts no basal under the bolus (protocol §5;
            ``env.ma_map``), with the same ω_b = 5·basal. Validation on 32 two-day rollouts
            on new validation seeds every epoch (as the authors', more of them: a policy
            that fails ~2 % of days passes 4 rollouts most of the time; 32 cost ~1 % of an
            epoch, bench/validation_cost.py), the safety screen on (100 two-day rollouts of
            the screening pool per candidate, ``screen_rollouts``), and 2,000 uniform-random
            frames per run before learning starts (RL-Scratch, RL-MA, Oracle, RL-Pop).
``smoke``   seconds, for tests: tiny MLP, short episodes, few updates.

In every preset: RL-MA uses the authors' action map (``env.ma_map="authors"``; the map glucorl
ran before, ``"floored"``, is a setting away), Oracle's MLPs have no normalisation layer as in
the authors' code (``net.batch_norm=true`` adds BatchNorm), and the temperature starts at the
reward scale, α₀ = ``env.reward_scale`` (protocol §6: α₀ = 1 with unscaled rewards; rewards × s
need α₀ = s for the same balance of entropy and reward) unless ``sac.alpha_init`` is set, and
RL-Trans warm-starts as the authors' (protocol §6): no uniform-random frames (``random_frames`` must
be 0: the loaded policy collects) and no update before one epoch of its own transitions
(``learn_after`` = one epoch's frames, :attr:`TrainConfig.epoch_frames`).

Budgets: ``epochs``, ``updates`` (per run; the paper runner's laptop scale gives every method
its training as a number of updates) and ``minutes`` (wall time); training ends at the first
epoch end where any of them is spent (:attr:`TrainConfig.budget`, glucorl.agents.budget).

``rl-pop`` (one policy for a set of patients, ``patients``) takes its preset's settings with
one rollout row per training patient (``n_envs`` = the number of patients; a multiple gives
each patient that many rows), the residual-basal action in every preset (insulin relative to
each patient's basal rate), the patient context (``env.context``) on, and no test rollouts
during training (its test is per test patient, after selection).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

from glucorl import patients as patient_table
from glucorl.agents.budget import Budget
from glucorl.agents.networks import NetConfig
from glucorl.agents.sac import SACConfig
from glucorl.envs import EnvConfig
from glucorl.seeds import BLOCK
from glucorl.simulation.simulator import SimConfig
from glucorl.validation import check, ints, is_int, is_number, positive

METHODS = ("rl-scratch", "rl-trans", "rl-ma", "oracle", "rl-pop")
#: the name of an rl-pop run (in place of a patient's): its rows are its training patients
POPULATION = "population"
PRESETS = ("paper", "laptop", "smoke")
#: ``val_seeds``: a new validation seed per rollout every epoch (the authors', every preset's), or
#: the same ones
VAL_SEEDS = ("per-epoch", "fixed")


@dataclass(frozen=True)
class TrainConfig:
    preset: str
    method: str
    env: EnvConfig
    net: NetConfig
    sac: SACConfig = field(default_factory=SACConfig)
    n_envs: int = 1  #: rollouts collected in parallel
    epochs: int = 300
    batch_size: int = 256
    buffer_size: int = 1_000_000
    utd: float = 1.0  #: gradient updates per collected transition
    random_frames: int = 0  #: frames per run of uniform random actions at the start
    #: frames per run collected before a run's first update (see :attr:`learn_start`)
    learn_after: int = 0
    collect_frames: int = 256  #: frames per run per collector call
    val_rollouts: int = 1
    val_days: float = 10.0
    #: validation seeds of epoch e: "per-epoch" indices e·val_rollouts + i (a new seed each
    #: epoch, the authors' +1 per reset), "fixed" indices i (the same ones every epoch);
    #: i < val_rollouts, seeds of the validation pool (protocol §3)
    val_seeds: str = "per-epoch"
    #: the safety screen of model selection (agents.selection, a departure from the authors'
    #: rule; 0: off): a candidate checkpoint is taken only if none of ``screen_rollouts``
    #: rollouts of ``screen_days`` on its run's screening seeds fails and their lowest BG is
    #: >= 30 mg/dL; otherwise the rule's next candidate
    screen_rollouts: int = 0
    screen_days: float = 2.0
    test_rollouts: int = 100
    test_days: float = 10.0
    test_every: int = 1  #: test rollouts for every n-th checkpoint (0: selected only)
    learn_chunk: int = 32  #: updates per learner call in the distributed loop
    device: str = "cpu"
    seed_base: int = 0  #: restart r trains and is evaluated on seed base seed_base + r
    minutes: float | None = None  #: wall-time budget of the training loop (minutes)
    #: updates per run: training ends at the first epoch end where every run has done this many
    #: (the learner stops there, so every run ends with exactly this many)
    updates: int | None = None
    #: rl-pop: the training patients; rollout row i of a run is patient i mod len(patients)
    patients: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.patients, (list, tuple)):
            object.__setattr__(self, "patients", tuple(self.patients))
        else:
            raise ValueError(f"invalid patients={self.patients!r}: a list of patient names")
        cohort = getattr(getattr(self.env, "sim", None), "cohort", "")  # (env checked below)
        patient_table.table(cohort).rows(self.patients)  # the 30 and the user's (docs/patients.md)
        if self.method == "rl-pop":
            if not self.patients:
                raise ValueError("rl-pop needs its training patients (patients=...)")
            if len(set(self.patients)) != len(self.patients):
                raise ValueError(f"invalid patients={list(self.patients)}: a patient twice")
            if isinstance(self.n_envs, int) and self.n_envs % len(self.patients):
                raise ValueError(
                    f"invalid n_envs={self.n_envs}: rl-pop needs a multiple of its "
                    f"{len(self.patients)} training patients (every patient the same rows)"
                )
        elif self.patients:
            raise ValueError(
                f"invalid patients={list(self.patients)}: only rl-pop trains on a "
                f"set of patients ({self.method} trains one run per patient)"
            )
        check(
            self,
            {
                # "checkpoint": a config rebuilt from a checkpoint's settings (``evaluate``)
                "preset": (self.preset in PRESETS + ("checkpoint",), ", ".join(PRESETS)),
                "method": (self.method in METHODS, ", ".join(METHODS)),
                **ints(
                    self,
                    1,
                    "n_envs",
                    "epochs",
                    "batch_size",
                    "buffer_size",
                    "collect_frames",
                    "val_rollouts",
                    "test_rollouts",
                    "learn_chunk",
                ),
                **ints(self, 0, "random_frames", "learn_after", "test_every", "seed_base", "screen_rollouts"),
                "utd": (is_number(self.utd, 0.0, open_low=False), "a number >= 0 (0: collect only)"),
                **positive(self, "val_days", "test_days", "screen_days"),
                "val_seeds": (self.val_seeds in VAL_SEEDS, ", ".join(VAL_SEEDS)),
                "minutes": (self.minutes is None or is_number(self.minutes, 0.0), "a number > 0 or null"),
                "updates": (self.updates is None or is_int(self.updates, 1), "an integer >= 1 or null"),
                "device": (
                    isinstance(self.device, str) and (self.device == "cpu" or self.device.startswith("cuda")),
                    "cpu, cuda or cuda:N",
                ),
            },
        )
        for key, typ in (("env", EnvConfig), ("net", NetConfig), ("sac", SACConfig)):
            if not isinstance(getattr(self, key), typ):
                raise ValueError(
                    f"invalid {key}={getattr(self, key)!r}: settings of {key} are set "
                    f"one by one, e.g. {key}.{fields(typ)[0].name}=..."
                )
        if self.val_seeds == "per-epoch" and self.epochs * self.val_rollouts > BLOCK:
            raise ValueError(
                f"epochs={self.epochs} × val_rollouts={self.val_rollouts} new validation seeds "
                f"per run leave the validation pool's {BLOCK:,} seeds per seed base"
            )
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size={self.batch_size} is larger than buffer_size={self.buffer_size}")
        if self.updates is not None and self.utd == 0:
            raise ValueError(f"updates={self.updates} with utd=0: a run that collects only makes no update")
        if self.method == "rl-pop" and self.screen_rollouts:
            raise ValueError(
                f"invalid screen_rollouts={self.screen_rollouts} for rl-pop: its test patients are "
                f"unseen, and a screen on them would select on them; valid: 0"
            )
        if self.method == "rl-trans" and self.random_frames:
            raise ValueError(
                f"invalid random_frames={self.random_frames} for rl-trans: the loaded policy "
                f"collects from the start (protocol §6); valid: 0"
            )

    @property
    def epoch_frames(self) -> int:
        """Frames per run of one epoch: one training episode of each of its ``n_envs`` rollouts."""
        return self.env.episode_steps * self.n_envs

    @property
    def learn_start(self) -> int:
        """Frames per run collected before a run's first update: its random frames, ``learn_after``
        and one batch, whichever is most; from then on ``utd`` updates per frame."""
        return max(self.learn_after, self.random_frames, self.batch_size)

    @property
    def budget(self) -> Budget:
        """The run's budget (``epochs``, ``updates``, ``minutes``) and its update rule
        (:class:`~glucorl.agents.budget.Budget`: updates owed, epochs and updates planned,
        when training is done)."""
        return Budget(
            epochs=self.epochs,
            updates=self.updates,
            minutes=self.minutes,
            utd=self.utd,
            learn_start=self.learn_start,
            epoch_frames=self.epoch_frames,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def run_patients(self, name: str) -> tuple[str, ...]:
        """The patients of the rows of a run called ``name``: rl-pop's :data:`POPULATION` run
        has its training patients, any other run its one patient."""
        return self.patients if self.method == "rl-pop" and name == POPULATION else (name,)


def _with(obj, values: dict[str, Any]):
    """``obj`` with ``values`` replaced; dotted keys (``env.reward_scale``, ``env.sim.sensor``)
    reach into the nested configs. Unknown keys raise ValueError naming the valid ones."""
    names = {f.name for f in fields(obj)}
    top = {k: v for k, v in values.items() if "." not in k}
    nested: dict[str, dict[str, Any]] = {}
    for k, v in values.items():
        if "." in k:
            head, rest = k.split(".", 1)
            nested.setdefault(head, {})[rest] = v
    unknown = sorted(set(top) - names) + sorted(
        f"{h}.*" for h in nested if h not in names or not dataclasses.is_dataclass(getattr(obj, h))
    )
    if unknown:
        raise ValueError(f"unknown setting(s) {unknown} of {type(obj).__name__}; valid: {sorted(names)}")
    types = {f.name: f.type for f in fields(obj)}
    for k, v in top.items():  # --set buffer_size=1e6 reads 1e6 as a float: an integer it is
        if types[k] in ("int", int, "int | None") and isinstance(v, float) and v.is_integer():
            top[k] = int(v)
    for head, vals in nested.items():
        try:
            top[head] = _with(getattr(obj, head), vals)
        except ValueError as exc:
            raise ValueError(f"{head}: {exc}") from None
    return dataclasses.replace(obj, **top)


def make_config(preset: str, method: str, **overrides: Any) -> TrainConfig:
    """The config of ``method`` under ``preset``; ``overrides`` replace fields (dotted keys
    such as ``env.reward_scale`` reach nested settings). ``sac.alpha_init`` is set to the
    final ``env.reward_scale`` unless an override gives it, so the config (and a job's
    job.json) holds the number the temperature starts at; likewise ``learn_after`` to the final
    :attr:`TrainConfig.epoch_frames` in the paper preset and for rl-trans (the authors' loop:
    no update before one epoch of the run's own transitions)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    pop = method == "rl-pop"
    pop_kw: dict[str, Any] = {}
    if pop:  # one row per training patient to start with; overrides may give more
        names = overrides.pop("patients", None)
        names = tuple(patient_table.builtin_names()) if names is None else names
        pop_kw = {
            "patients": names,
            "n_envs": len(names) if isinstance(names, (list, tuple)) else 1,
            "test_every": 0,
            "screen_rollouts": 0,
        }
        for k, v in (("env.residual_basal", True), ("env.context", True)):
            overrides.setdefault(k, v)
        if preset == "paper":  # the residual-basal action of the action study
            overrides.setdefault("env.action_scale", 5.0)
    sim = SimConfig(dbar_units="paper", sensor="dexcom", meals="paper")
    variant = {"rl-ma": "ma", "oracle": "oracle"}.get(method, "scratch")
    reward = "transfer" if method == "rl-trans" else "paper"
    if preset == "paper":
        env = EnvConfig(sim=sim, variant=variant, reward=reward, episode_days=20.0)
        net = NetConfig("mlp", 256, 2) if method == "oracle" else NetConfig("gru", 128, 2)
        kw = dict(epochs=50 if method == "rl-trans" else 300, val_seeds="per-epoch")
    elif preset == "laptop":
        env = EnvConfig(
            sim=sim,
            variant=variant,
            reward=reward,
            episode_days=2.0,
            reward_scale=0.01,
            residual_basal=variant != "ma",
            action_scale=5.0,
        )
        net = NetConfig("mlp", 64, 2)
        kw = dict(
            n_envs=8,
            epochs=1000,
            buffer_size=300_000,
            utd=0.5,
            random_frames=2000,
            val_rollouts=32,
            val_days=2.0,
            screen_rollouts=100,
            screen_days=2.0,
            minutes=45.0,
        )
    else:
        env = EnvConfig(
            sim=sim,
            variant=variant,
            reward=reward,
            episode_days=0.1,
            reward_scale=0.01,
            residual_basal=variant != "ma",
            action_scale=10.0,
        )
        net = NetConfig("mlp", 16, 1)
        kw = dict(
            n_envs=2,
            epochs=2,
            batch_size=32,
            buffer_size=5000,
            utd=0.25,
            random_frames=32,
            collect_frames=16,
            val_rollouts=1,
            val_days=0.1,
            screen_rollouts=2,
            screen_days=0.1,
            test_rollouts=2,
            test_days=0.2,
        )
    if method == "rl-trans":  # the loaded policy collects from the start (protocol §6)
        kw["random_frames"] = 0
    cfg = _with(TrainConfig(preset, method, env, net, **(kw | pop_kw)), overrides)
    if "sac.alpha_init" not in overrides:  # α₀ = the reward scale (protocol §6), once it is known
        cfg = _with(cfg, {"sac.alpha_init": cfg.env.reward_scale})
    if "learn_after" not in overrides and (preset == "paper" or method == "rl-trans"):
        cfg = _with(cfg, {"learn_after": cfg.epoch_frames})  # once the epoch's size is known
    return cfg
