"""The paper's experiments (SPEC §6–§7) as a plan of stages, and what each evaluation stage
computes. ``workers/paper.py`` runs the plan on Ray; ``glucorl/report.py`` writes the report.

A plan is a list of :class:`Stage`, in order of dependency:

    baselines                  BB, PID, PID-MA on every patient × restart seed base (all 30)
    train-rl-scratch           RL-Scratch on the patients × restarts (and the three sources)
    test-rl-scratch            each restart's selected epoch on its test seeds; for the
                               restarts-study patients also the last epoch and the lowest
                               risk without the min-BG filter (model selection three ways)
    train-rl-ma / test-rl-ma, train-oracle / test-oracle
    train-rl-trans-GROUP       fine-tune the group's RL-Scratch source (child#001,
    test-rl-trans-GROUP        adolescent#004, adult#001; its selected checkpoint) on the
                               group's patients, with test figures every few epochs; the
                               source itself at epoch 0 on each patient's test seeds
    train-termination / test-  RL-Scratch without the termination penalty (SPEC §6 subset)
    train-action / test-       RL-Scratch with the other action space (SPEC §6 subset)
    train-meals-SD / test-     adult#001 with predictable meals, meal-time SD 0.1, 1, 10 h,
                               with PID on the same seeds
    report                     report.md, report.html, figures, tables.json

Scales: ``smoke`` (seconds per stage: every stage and file, for tests), ``laptop`` (the
laptop preset with a wall-time budget per training stage that fits a 2-core machine, see
:data:`SCALES`), ``paper`` (the paper preset exactly: 300 epochs, 50 for transfer, 3
restarts; a cluster job with GPU learners).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from glucorl import patients as patient_table
from glucorl import seeds as seed_pools

#: RL-Trans sources, one per age group (SPEC §6: the tuning patients)
SOURCES = {"child": "child#001", "adolescent": "adolescent#004", "adult": "adult#001"}
#: SPEC §6's patient subsets
TERMINATION_STUDY = ("child#001", "child#003", "adolescent#002", "adolescent#008", "adult#008", "adult#009")
ACTION_STUDY = ("child#006", "child#008", "adolescent#002", "adult#009")
RESTARTS_STUDY = ("child#001", "child#006", "child#008", "adolescent#002", "adolescent#003",
                  "adult#001", "adult#009")
MEALS_STUDY = ("adult#001",)
MEAL_SDS = (0.1, 1.0, 10.0)         #: hours (SPEC §4's predictable meals)
BASELINES = ("bb", "pid", "pidma")
RL_METHODS = ("rl-scratch", "rl-ma", "oracle")


@dataclass(frozen=True)
class Scale:
    """How big each stage is. ``train`` and ``trans`` are config overrides of the training
    stages (``minutes``: the wall-time budget of one training stage on the resources it sees)."""

    name: str
    preset: str
    restarts: int
    patients: tuple[str, ...]
    train: dict[str, Any] = field(default_factory=dict)
    trans: dict[str, Any] = field(default_factory=dict)
    study: dict[str, Any] = field(default_factory=dict)
    trans_test_every: int = 5
    #: where a SPEC §6 subset has no patient of the run: use the run's first patient (smoke
    #: only, so that every stage runs) or skip the study
    subsets_fall_back: bool = False


SCALES = {
    "smoke": Scale("smoke", "smoke", 1, ("child#001", "adult#001"),
                   train={"epochs": 2}, trans={"epochs": 2}, study={"epochs": 2},
                   trans_test_every=1, subsets_fall_back=True),
    # 2 cores: 3 × 20 min (RL-Scratch, RL-MA, Oracle) + 3 × 10 (transfer) + up to 5 × 10
    # (studies) = 140 min of training, plus the evaluation stages
    "laptop": Scale("laptop", "laptop", 1, tuple(SOURCES.values()),
                    train={"minutes": 20.0}, trans={"minutes": 10.0}, study={"minutes": 10.0}),
    "paper": Scale("paper", "paper", 3, tuple(patient_table.all_names())),
}


@dataclass(frozen=True)
class Stage:
    """One step of the plan. ``kind``: baselines | train | test | report. A train stage
    names its method, patients, config overrides and (RL-Trans) the stage whose selected
    checkpoint of ``source`` it fine-tunes; a test stage names the train stage it tests."""

    name: str
    kind: str
    deps: tuple[str, ...] = ()
    method: str | None = None
    patients: tuple[str, ...] = ()
    restarts: int = 1
    overrides: dict[str, Any] = field(default_factory=dict)
    source: str | None = None           #: RL-Trans: source patient
    source_stage: str | None = None     #: RL-Trans: the stage that trained the source
    study: str | None = None            #: which analysis reads the stage
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def subset(study: Sequence[str], patients: Sequence[str], scale: Scale) -> tuple[str, ...]:
    """The patients of a SPEC §6 subset that this run trains (or the fallback of the scale)."""
    chosen = tuple(p for p in study if p in patients)
    if not chosen and scale.subsets_fall_back:
        return (patients[0],)
    return chosen


def plan(scale: Scale, patients: Sequence[str] | None = None, restarts: int | None = None) -> list[Stage]:
    """Every stage of the paper's experiments for these patients (default: the scale's)."""
    patients = tuple(patients or scale.patients)
    R = restarts or scale.restarts
    # the sources of the age groups that have patients here are trained from scratch too
    groups = [g for g in patient_table.GROUPS if any(p.startswith(g + "#") for p in patients)]
    scratch = tuple(dict.fromkeys(patients + tuple(SOURCES[g] for g in groups)))
    stages = [Stage("baselines", "baselines", patients=tuple(patient_table.all_names()), restarts=R,
                    note="the clinical baselines on every patient (all 30), one test-seed base per restart")]
    # the test stages test the selected checkpoints: no test rollouts at every epoch
    # (except for RL-Trans, whose test figures every few epochs are the transfer analysis)
    train = {"test_every": 0} | scale.train
    for m in RL_METHODS:
        ps = scratch if m == "rl-scratch" else patients
        stages += [Stage(f"train-{m}", "train", method=m, patients=ps, restarts=R, overrides=dict(train)),
                   Stage(f"test-{m}", "test", deps=(f"train-{m}",), method=m, patients=ps, restarts=R,
                         study="selection" if m == "rl-scratch" else None)]
    for g in groups:
        targets = tuple(p for p in patients if p.startswith(g + "#"))
        over = dict(scale.trans) | {"test_every": scale.trans_test_every}
        stages += [Stage(f"train-rl-trans-{g}", "train", deps=("train-rl-scratch",), method="rl-trans",
                         patients=targets, restarts=R, overrides=over, source=SOURCES[g],
                         source_stage="train-rl-scratch"),
                   Stage(f"test-rl-trans-{g}", "test", deps=(f"train-rl-trans-{g}",), method="rl-trans",
                         patients=targets, restarts=R, source=SOURCES[g], source_stage="train-rl-scratch",
                         study="transfer")]
    studies = [("termination", TERMINATION_STUDY, {"env.termination_penalty": 0.0},
                "RL-Scratch without the termination penalty")]
    if scale.preset == "paper":
        studies.append(("action", ACTION_STUDY, {"env.residual_basal": True, "env.action_scale": 5.0},
                        "RL-Scratch with the residual-basal action (insulin = max(0, basal + 5·basal·a))"))
    else:
        studies.append(("action", ACTION_STUDY, {"env.residual_basal": False, "env.action_scale": 43.2},
                        "RL-Scratch with the paper's action (insulin = max(0, a)·43.2·basal)"))
    for sd in MEAL_SDS:
        studies.append((f"meals-{sd:g}", MEALS_STUDY, {"env.sim.meals": f"predictable:{sd:g}"},
                        f"RL-Scratch and PID with predictable meals, meal-time SD {sd:g} h"))
    for name, study, over, note in studies:
        ps = subset(study, patients, scale)
        if not ps:
            continue
        stages += [Stage(f"train-{name}", "train", method="rl-scratch", patients=ps, restarts=1,
                         overrides={"test_every": 0} | scale.study | over, study=name.split("-")[0], note=note),
                   Stage(f"test-{name}", "test", deps=(f"train-{name}",), method="rl-scratch", patients=ps,
                         restarts=1, overrides=over, study=name.split("-")[0], note=note)]
    stages.append(Stage("report", "report", deps=tuple(s.name for s in stages)))
    return stages


def skipped_studies(scale: Scale, patients: Sequence[str]) -> list[str]:
    """The SPEC §6 studies that have no patient in this run (and so no stage)."""
    out = []
    for name, study in (("termination", TERMINATION_STUDY), ("action", ACTION_STUDY),
                        ("meals", MEALS_STUDY)):
        if not subset(study, tuple(patients), scale):
            out.append(f"{name} study: none of {', '.join(study)} is in this run")
    return out


# ------------------------------------------------------------------------ cost estimate
#: measured rates (this 2-core machine, December 2026): agent-updates/s of one learner
#: thread (bench/learner_throughput.py: the laptop MLP 2×64 and the paper GRU 2×128; other
#: sizes, such as Oracle's MLP 2×256, are estimated with these), simulated patient-minutes/s of the batched
#: simulator under the baselines (bench/sim_throughput.py at batch 30,000)
UPDATE_RATES = {("mlp", 1): 272.5, ("mlp", 30): 634.1, ("mlp", 90): 672.0,
                ("gru", 1): 1.2, ("gru", 30): 0.2}
SIM_RATE = 2.4e6
#: RL-policy evaluation is slower than the baselines' (the policy's forward pass per step):
#: bench/distributed_throughput.py measured 36 s per evaluation of a group of 30 laptop runs
POLICY_EVAL_FACTOR = 3.0


def update_rate(net_kind: str, K: int) -> float:
    """Agent-updates/s at group size K, interpolated between the measured Ks."""
    pts = sorted((k, r) for (n, k), r in UPDATE_RATES.items() if n == net_kind)
    ks, rs = [k for k, _ in pts], [r for _, r in pts]
    return float(np.interp(K, ks, rs))


def estimate(stage: Stage, scale: Scale, cpus: float, rate: float | None = None) -> dict[str, float]:
    """Updates per run and wall seconds of a stage on ``cpus`` CPUs, from the measured rates
    (one learner thread per group; evaluation spread over the CPUs); ``rate`` replaces the
    learner's agent-updates/s (e.g. measured on a GPU)."""
    from glucorl.agents.config import make_config

    if stage.kind == "report":
        return {"runs": 0, "updates_per_run": 0, "rollout_days": 0, "seconds": 30.0}
    method = stage.method or "rl-scratch"
    over = dict(stage.overrides)
    cfg = make_config(scale.preset, method, **over)
    runs = len(stage.patients) * stage.restarts
    if stage.kind == "baselines":
        days = runs * cfg.test_rollouts * cfg.test_days * len(BASELINES)
        return {"runs": 0, "updates_per_run": 0, "rollout_days": days,
                "seconds": days * 1440 / (SIM_RATE * max(1.0, cpus - 1))}
    if stage.kind == "test":
        extra = 0
        if stage.study == "selection":  # two more checkpoints of the restarts-study patients
            extra = 2 * stage.restarts * max(1, sum(p in RESTARTS_STUDY for p in stage.patients))
        elif stage.study == "transfer":  # the source at epoch 0
            extra = runs
        days = (runs + extra) * cfg.test_rollouts * cfg.test_days
        if stage.study == "meals":
            days *= 2  # PID on the same seeds
        return {"runs": runs, "updates_per_run": 0, "rollout_days": days,
                "seconds": POLICY_EVAL_FACTOR * days * 1440 / (SIM_RATE * max(1.0, cpus - 1))}
    rate = rate or update_rate(cfg.net.kind, runs)
    if cfg.minutes is not None:
        seconds = 60.0 * cfg.minutes
        updates = rate * seconds / runs
    else:
        frames = cfg.epochs * cfg.env.episode_steps * cfg.n_envs
        updates = cfg.utd * frames
        seconds = updates * runs / rate
    val_days = cfg.epochs * runs * cfg.val_rollouts * cfg.val_days if cfg.minutes is None else 0.0
    return {"runs": runs, "updates_per_run": updates, "rollout_days": val_days,
            "seconds": seconds + POLICY_EVAL_FACTOR * val_days * 1440 / SIM_RATE}


# ------------------------------------------------------------------------ evaluation items
@dataclass(frozen=True)
class Item:
    """One evaluation of a test stage: a policy (stacked weights [1]) or a baseline on one
    patient's test seeds of base ``base``. ``label`` names the row in the report
    (``rl-scratch``, ``rl-scratch@last``, ``rl-trans@0``, ``pid``, ...)."""

    label: str
    patient: str
    restart: int
    base: int
    baseline: str | None = None
    checkpoint: str | None = None
    epoch: int | None = None


def group_items(items: Sequence[Item]) -> list[list[Item]]:
    """Items that one simulator batch can run: the same baseline, or the same checkpoint."""
    groups: dict[tuple, list[Item]] = {}
    for it in items:
        groups.setdefault((it.baseline, it.checkpoint), []).append(it)
    return list(groups.values())


def evaluate_items(items: Sequence[Item], cfg, weights, rollouts: int, days: float
                   ) -> list[dict[str, np.ndarray]]:
    """Per-rollout metrics of each item (one group of :func:`group_items`, one batch);
    ``cfg`` is the training config whose protocol (simulator, meals, start) the rollouts
    use; ``weights`` the stacked policy [1] of a checkpoint group (None for a baseline)."""
    from glucorl.agents.evaluate import StackedPolicyController, protocol_of
    from glucorl.evaluation import baseline_factory, get_protocol, run_rollouts

    patients = [it.patient for it in items for _ in range(rollouts)]
    seeds = [seed_pools.test_seed(it.base, k) for it in items for k in range(rollouts)]
    baseline = items[0].baseline
    if baseline is not None:
        make = baseline_factory(baseline, get_protocol("paper"))
        r = run_rollouts(make, patients, seeds, protocol_of(cfg), days)
    else:
        r = run_rollouts(lambda sim: StackedPolicyController(sim, cfg, weights), patients, seeds,
                         protocol_of(cfg), days, max_batch=len(patients))
    m = r.metrics()
    return [{k: v[i * rollouts:(i + 1) * rollouts] for k, v in m.items()} for i in range(len(items))]
