"""The paper's experiments (protocol §6–§7) as a plan of stages, and what each evaluation stage
computes. ``workers/paper.py`` runs the plan on Ray; ``glucorl/report/`` writes the report.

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
    train-termination / test-  RL-Scratch without the termination penalty (protocol §6 subset)
    train-action / test-       RL-Scratch with the other action space (protocol §6 subset)
    train-meals-SD / test-     adult#001 with predictable meals, meal-time SD 0.1, 1, 10 h,
                               with PID on the same seeds
    report                     report.md, report.html, figures, tables.json

Scales: ``smoke`` (seconds per stage: every stage and file, for tests), ``laptop`` (the
laptop preset with a budget of updates per run for each training stage, the same for
RL-Scratch, RL-MA and Oracle, and wall minutes as a cap, see :data:`SCALES`), ``paper`` (the
paper preset exactly: 300 epochs, 50 for transfer, 3 restarts, i.e. 299 and 49 epochs of
5,760 updates per run for every method after the first epoch's collection; a cluster job
with GPU learners).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.controllers import BASELINES

#: RL-Trans sources, one per age group (protocol §6: the tuning patients)
SOURCES = {"child": "child#001", "adolescent": "adolescent#004", "adult": "adult#001"}
#: protocol §6's patient subsets
TERMINATION_STUDY = ("child#001", "child#003", "adolescent#002", "adolescent#008", "adult#008", "adult#009")
ACTION_STUDY = ("child#006", "child#008", "adolescent#002", "adult#009")
RESTARTS_STUDY = (
    "child#001",
    "child#006",
    "child#008",
    "adolescent#002",
    "adolescent#003",
    "adult#001",
    "adult#009",
)
MEALS_STUDY = ("adult#001",)
MEAL_SDS = (0.1, 1.0, 10.0)  #: hours (protocol §4's predictable meals)
RL_METHODS = ("rl-scratch", "rl-ma", "oracle")


@dataclass(frozen=True)
class Scale:
    """How big each stage is. ``train`` (RL-Scratch, RL-MA, Oracle), ``trans`` (RL-Trans) and
    ``study`` (the studies) are config overrides of the training stages: ``updates`` (per run),
    ``epochs``, ``minutes`` (the wall-time cap of one training stage on the resources it
    sees); a stage ends at the first epoch end where one of them is spent."""

    name: str
    preset: str
    restarts: int
    patients: tuple[str, ...]
    train: dict[str, Any] = field(default_factory=dict)
    trans: dict[str, Any] = field(default_factory=dict)
    study: dict[str, Any] = field(default_factory=dict)
    trans_test_every: int = 5
    #: where a protocol §6 subset has no patient of the run: use the run's first patient (smoke
    #: only, so that every stage runs) or skip the study
    subsets_fall_back: bool = False
    #: restarts of the restarts study (protocol §6) where the scale trains one restart per
    #: patient: its patients get a stage of their own with this many (0: no such stage; a
    #: scale of several restarts studies them in its RL-Scratch stage)
    restarts_study: int = 0
    #: collectors per run group of a training stage (None: from the cluster's CPUs). Smoke
    #: asks one: its stages run for seconds, and a process start (~5 s CPU of imports) is
    #: most of a smoke actor's cost
    collectors: int | None = None

    def with_updates(self, updates: int) -> Scale:
        """This scale at a budget of ``updates`` per run: RL-Scratch, RL-MA, Oracle and the
        studies train ``updates`` each, RL-Trans a sixth of it (the paper's 50 epochs against
        300), and no stage has a wall-minutes cap, so that the budget, not the machine's
        speed, decides what a run trains (a job that lasts several sittings)."""
        if updates < 6:
            raise ValueError(f"updates {updates}: a budget needs at least 6 updates per run")
        return dataclasses.replace(
            self,
            train=self.train | {"updates": updates, "minutes": None},
            trans=self.trans | {"updates": updates // 6, "minutes": None},
            study=self.study | {"updates": updates, "minutes": None},
        )


SCALES = {
    "smoke": Scale(
        "smoke",
        "smoke",
        1,
        ("child#001", "adult#001"),
        train={"epochs": 2},
        trans={"epochs": 2},
        study={"epochs": 2},
        trans_test_every=1,
        subsets_fall_back=True,
        collectors=1,
    ),
    # equal compute: 36,000 updates per run for RL-Scratch, RL-MA and Oracle, the studies
    # the same (RL-Scratch's, whose figures they are compared with), RL-Trans a sixth of it as
    # in the paper (50 epochs against 300; 4 epochs here, so its test figures come every
    # epoch: the transfer curve). The budget is what one sitting allows: the whole
    # plan on all 30 patients at the reference rates in ≤ 2.5 hours (``--dry-run``); at
    # 2,304 updates per epoch (8 × 2-day rollouts, utd 0.5) it is 16 epochs of updates after
    # the collection-only first one. The minutes are caps, about twice the time at the
    # reference rates of the largest group (44 runs: RL-Scratch with the restarts study).
    "laptop": Scale(
        "laptop",
        "laptop",
        1,
        tuple(SOURCES.values()),
        train={"updates": 36_000, "minutes": 90.0},
        trans={"updates": 6_000, "minutes": 10.0},
        study={"updates": 36_000, "minutes": 30.0},
        trans_test_every=1,
        restarts_study=3,
    ),
    "paper": Scale("paper", "paper", 3, tuple(patient_table.builtin_names())),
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
    source: str | None = None  #: RL-Trans: source patient
    source_stage: str | None = None  #: RL-Trans: the stage that trained the source
    study: str | None = None  #: which analysis reads the stage
    note: str = ""

    @property
    def runs(self) -> int:
        """Training runs (patients × restarts) of the stage: one stacked group."""
        return len(self.patients) * self.restarts

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def stage_config(stage: Stage, scale: Scale):
    """The training config a stage trains, tests or evaluates with (its method's under the
    scale's preset, with the stage's overrides)."""
    from glucorl.agents.config import make_config

    return make_config(scale.preset, stage.method or "rl-scratch", **stage.overrides)


def subset(study: Sequence[str], patients: Sequence[str], scale: Scale) -> tuple[str, ...]:
    """The patients of a protocol §6 subset that this run trains (or the fallback of the scale)."""
    chosen = tuple(p for p in study if p in patients)
    if not chosen and scale.subsets_fall_back:
        return (patients[0],)
    return chosen


def plan(
    scale: Scale,
    patients: Sequence[str] | None = None,
    restarts: int | None = None,
    table: patient_table.PatientTable | None = None,
) -> list[Stage]:
    """Every stage of the paper's experiments for these patients (default: the scale's), of
    ``table`` (default simglucose's 30; a patients file's: its patients, and the baselines'
    stage on all of them)."""
    table = table or patient_table.table()
    patients = tuple(patients or scale.patients)
    R = restarts or scale.restarts
    # the sources of the age groups that have patients here are trained from scratch too
    groups = [g for g in patient_table.GROUPS if any(table.group_of(p) == g for p in patients)]
    scratch = tuple(dict.fromkeys(patients + tuple(SOURCES[g] for g in groups)))
    stages = [
        Stage(
            "baselines",
            "baselines",
            patients=tuple(table.all_names()),
            restarts=R,
            note="the clinical baselines on every patient (all 30), one test-seed base per restart",
        )
    ]
    # the test stages test the selected checkpoints: no test rollouts at every epoch
    # (except for RL-Trans, whose test figures every few epochs are the transfer analysis)
    train = {"test_every": 0} | scale.train
    # the restarts study: in RL-Scratch's stage where it has several restarts, else its own
    restarts_stage = R == 1 and scale.restarts_study > 1 and subset(RESTARTS_STUDY, patients, scale)
    for m in RL_METHODS:
        ps = scratch if m == "rl-scratch" else patients
        stages += [
            Stage(f"train-{m}", "train", method=m, patients=ps, restarts=R, overrides=dict(train)),
            Stage(
                f"test-{m}",
                "test",
                deps=(f"train-{m}",),
                method=m,
                patients=ps,
                restarts=R,
                study="selection" if m == "rl-scratch" and not restarts_stage else None,
            ),
        ]
    for g in groups:
        targets = tuple(p for p in patients if table.group_of(p) == g)
        over = dict(scale.trans) | {"test_every": scale.trans_test_every}
        stages += [
            Stage(
                f"train-rl-trans-{g}",
                "train",
                deps=("train-rl-scratch",),
                method="rl-trans",
                patients=targets,
                restarts=R,
                overrides=over,
                source=SOURCES[g],
                source_stage="train-rl-scratch",
            ),
            Stage(
                f"test-rl-trans-{g}",
                "test",
                deps=(f"train-rl-trans-{g}",),
                method="rl-trans",
                patients=targets,
                restarts=R,
                source=SOURCES[g],
                source_stage="train-rl-scratch",
                study="transfer",
            ),
        ]
    studies = [
        (
            "termination",
            TERMINATION_STUDY,
            {"env.termination_penalty": 0.0},
            "RL-Scratch without the termination penalty",
        )
    ]
    if scale.preset == "paper":
        studies.append(
            (
                "action",
                ACTION_STUDY,
                {"env.residual_basal": True, "env.action_scale": 5.0},
                "RL-Scratch with the residual-basal action (insulin = max(0, basal + 5·basal·a))",
            )
        )
    else:
        studies.append(
            (
                "action",
                ACTION_STUDY,
                {"env.residual_basal": False, "env.action_scale": 43.2},
                "RL-Scratch with the paper's action (insulin = max(0, a)·43.2·basal)",
            )
        )
    for sd in MEAL_SDS:
        studies.append(
            (
                f"meals-{sd:g}",
                MEALS_STUDY,
                {"env.sim.meals": f"predictable:{sd:g}"},
                f"RL-Scratch and PID with predictable meals, meal-time SD {sd:g} h",
            )
        )
    if restarts_stage:
        ps, n = restarts_stage, scale.restarts_study
        note = f"RL-Scratch with {n} restarts (restart r on seed base r), model selection three ways"
        stages += [
            Stage(
                "train-restarts",
                "train",
                method="rl-scratch",
                patients=ps,
                restarts=n,
                overrides=dict(train),
                study="restarts",
                note=note,
            ),
            Stage(
                "test-restarts",
                "test",
                deps=("train-restarts",),
                method="rl-scratch",
                patients=ps,
                restarts=n,
                study="restarts",
                note=note,
            ),
        ]
    for name, study, over, note in studies:
        ps = subset(study, patients, scale)
        if not ps:
            continue
        # the job's restarts (each on Table 1's seed base of the same restart): one run per
        # setting cannot tell a setting from a lucky seed (the restarts study)
        stages += [
            Stage(
                f"train-{name}",
                "train",
                method="rl-scratch",
                patients=ps,
                restarts=R,
                overrides={"test_every": 0} | scale.study | over,
                study=name.split("-")[0],
                note=note,
            ),
            Stage(
                f"test-{name}",
                "test",
                deps=(f"train-{name}",),
                method="rl-scratch",
                patients=ps,
                restarts=R,
                overrides=over,
                study=name.split("-")[0],
                note=note,
            ),
        ]
    stages.append(Stage("report", "report", deps=tuple(s.name for s in stages)))
    return stages


def skipped_studies(scale: Scale, patients: Sequence[str]) -> list[str]:
    """The protocol §6 studies that have no patient in this run (and so no stage)."""
    out = []
    for name, study in (("termination", TERMINATION_STUDY), ("action", ACTION_STUDY), ("meals", MEALS_STUDY)):
        if not subset(study, tuple(patients), scale):
            out.append(f"{name} study: none of {', '.join(study)} is in this run")
    return out


# ------------------------------------------------------------------------ cost estimate
# Reference rates: each measured once on this project's 2-core development machine (whose
# speed varied ~2x by the hour: docs/agents.md) by the bench named, and typed in here; run the
# bench again to measure them anew. They are not the speeds of the machine that reads them:
# ``launch.py paper --dry-run --calibrate`` measures the same quantities there
# (glucorl/calibration.py).

#: agent-updates/s of one stacked learner on one torch thread, eager (the CPU default: SAC's
#: ``compile="auto"`` is eager there), batch 256 per agent, by network kind and group size K:
#: bench/learner_throughput.py, docs/ray.md's learner table, the laptop MLP 2x64 at K = 1, 30,
#: 90 and the paper GRU 2x128 at K = 1, 30 (the GRU with its former layer that sliced its
#: input in the time loop). Other networks of a kind (Oracle's, with BatchNorm) get these.
REFERENCE_UPDATE_RATES = {
    ("mlp", 1): 272.5,
    ("mlp", 30): 634.1,
    ("mlp", 90): 672.0,
    ("gru", 1): 0.5,
    ("gru", 30): 0.2,
}
#: patient-minutes/s of one process running the baselines end to end (set-up, 5-minute steps,
#: metrics; batches of 3,000 rollouts): bench/baseline_table.py ran BB, PID and PID-MA on
#: 3 x 3,000 ten-day rollouts in 140 s (docs/baselines.md), 0.93 M. On the same
#: day bench/sim_throughput.py measured the simulator's steps alone at 2.4 M (batch 30,000).
REFERENCE_BASELINE_RATE = 3 * 3000 * 10 * 1440 / 140.0
#: patient-minutes/s of one process evaluating RL policies end to end: bench/distributed_throughput.py,
#: one evaluator actor took a checkpoint of 30 laptop runs (MLP 2x64, the 30 policies stacked
#: in one batch of 3,000 rows) to their validation (4 rollouts x 2 days) and test (100 x 10
#: days) figures in 36.3 s (docs/ray.md): 30 x 1,008 rollout-days x 1,440 min / 36.3 s = 1.2 M.
#: A test stage evaluates one checkpoint per task (100 rows), slower per patient-minute.
REFERENCE_POLICY_RATE = 30 * (4 * 2 + 100 * 10) * 1440 / 36.3
#: seconds of the report stage (a round figure: it reads the results and draws the figures)
REPORT_SECONDS = 30.0


@dataclass(frozen=True)
class StageRates:
    """The two speeds a stage's cost follows from (:func:`estimate`)."""

    update_rate: float = 0.0  #: train: agent-updates/s of the stage's learner (its runs as one group)
    sim: float = 0.0  #: patient-minutes/s of one process running the stage's evaluations


def reference_update_rate(net_kind: str, K: int) -> float:
    """Agent-updates/s of :data:`REFERENCE_UPDATE_RATES` at group size K, interpolated
    between the Ks measured (the nearest one's beyond them)."""
    pts = sorted((k, r) for (n, k), r in REFERENCE_UPDATE_RATES.items() if n == net_kind)
    ks, rs = [k for k, _ in pts], [r for _, r in pts]
    return float(np.interp(K, ks, rs))


def reference_rates(stage: Stage, scale: Scale) -> StageRates:
    """The reference rates (above) of a stage: the baselines' or the policies' simulation
    rate, and a train stage's learner at its K (and its validations' rate, without a minutes
    cap: :func:`estimate` counts them only then)."""
    if stage.kind == "report":
        return StageRates()
    if stage.kind == "baselines":
        return StageRates(sim=REFERENCE_BASELINE_RATE)
    if stage.kind == "test":
        return StageRates(sim=REFERENCE_POLICY_RATE)
    cfg = stage_config(stage, scale)
    return StageRates(
        reference_update_rate(cfg.net.kind, stage.runs), REFERENCE_POLICY_RATE if cfg.minutes is None else 0.0
    )


def _evaluation_seconds(days: float, rates: StageRates, cpus: float, tasks: int) -> float:
    """Wall seconds of ``days`` rollout-days in ``tasks`` equal evaluation tasks, one process
    each, on ``cpus`` CPUs less one (the driver's)."""
    return days * 1440 / (rates.sim * max(1, min(tasks, cpus - 1)))


def estimate(stage: Stage, scale: Scale, cpus: float, rates: StageRates) -> dict[str, float]:
    """Updates per run, rollout-days and wall seconds of a stage on ``cpus`` CPUs at ``rates``
    (a pure function of them): a training stage's learner at ``rates.update_rate`` for the updates
    its budget of epochs and updates gives (``TrainConfig.budget``, ``Budget.planned``; ``capped``: its
    ``minutes`` end it sooner at these rates, and the updates are what the minutes allow) and,
    without a minutes cap, its validations in one process at ``rates.sim`` (rollout-days: the
    validation of every epoch); an evaluation stage's tasks (one per baseline, one per tested
    checkpoint) at ``rates.sim`` each, as many at once as the CPUs allow."""
    if stage.kind == "report":
        return {"runs": 0, "updates_per_run": 0, "rollout_days": 0, "seconds": REPORT_SECONDS}
    cfg = stage_config(stage, scale)
    runs = stage.runs
    if stage.kind == "baselines":
        days = runs * cfg.test_rollouts * cfg.test_days * len(BASELINES)
        return {
            "runs": 0,
            "updates_per_run": 0,
            "rollout_days": days,
            "seconds": _evaluation_seconds(days, rates, cpus, len(BASELINES)),
        }
    if stage.kind == "test":
        extra, tasks = 0, runs  # one task per tested checkpoint
        if stage.study in ("selection", "restarts"):  # three more checkpoints of the restarts-study patients
            extra = 3 * stage.restarts * max(1, sum(p in RESTARTS_STUDY for p in stage.patients))
            tasks += extra
        elif stage.study == "transfer":  # the source at epoch 0 on every patient: one task
            extra, tasks = runs, runs + 1
        days = (runs + extra) * cfg.test_rollouts * cfg.test_days
        if stage.study == "meals":  # PID on the same seeds: one task
            days, tasks = 2 * days, runs + 1
        return {
            "runs": runs,
            "updates_per_run": 0,
            "rollout_days": days,
            "seconds": _evaluation_seconds(days, rates, cpus, tasks),
        }
    budget = cfg.budget
    epochs, updates = budget.planned()
    seconds = updates * runs / rates.update_rate
    capped = cfg.minutes is not None and seconds > 60.0 * cfg.minutes
    if capped:
        seconds = 60.0 * cfg.minutes
        updates = rates.update_rate * seconds / runs
        epochs = min(epochs, budget.epochs_for(updates))
    val_days = epochs * runs * cfg.val_rollouts * cfg.val_days
    if cfg.minutes is None:  # within a minutes cap the validations run beside the learner
        seconds += val_days * 1440 / rates.sim
    return {
        "runs": runs,
        "updates_per_run": updates,
        "rollout_days": val_days,
        "seconds": seconds,
        "capped": capped,
    }


def stage_seconds(
    stages: Sequence[Stage], scale: Scale, cpus: float, update_rate: float | None = None
) -> dict[str, float]:
    """Wall seconds of every stage (:func:`estimate`) at the reference rates, every learner at
    ``update_rate`` agent-updates/s where given: what the paper job keeps at its start and a
    budget's cost is read from."""
    out = {}
    for s in stages:
        r = reference_rates(s, scale)
        if update_rate and r.update_rate:
            r = dataclasses.replace(r, update_rate=update_rate)
        out[s.name] = estimate(s, scale, cpus, r)["seconds"]
    return out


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
    #: False where no candidate of the run passed the safety screen (the rule's pick is tested)
    safe: bool = True


def group_items(items: Sequence[Item]) -> list[list[Item]]:
    """Items that one simulator batch can run: the same baseline, or the same checkpoint."""
    groups: dict[tuple, list[Item]] = {}
    for it in items:
        groups.setdefault((it.baseline, it.checkpoint), []).append(it)
    return list(groups.values())


def evaluate_items(
    items: Sequence[Item],
    cfg,
    weights,
    rollouts: int,
    days: float,
    progress: Callable[[int], None] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Per-rollout metrics of each item (one group of :func:`group_items`, one batch);
    ``cfg`` is the training config whose protocol (simulator, meals, start) the rollouts
    use; ``weights`` the stacked policy [1] of a checkpoint group, or one policy per item
    (None for a baseline); ``progress``: :func:`~glucorl.evaluation.run_rollouts`'s."""
    from glucorl.agents.evaluate import StackedPolicyController, protocol_of
    from glucorl.evaluation import baseline_factory, get_protocol, run_rollouts

    patients = [it.patient for it in items for _ in range(rollouts)]
    seeds = [seed_pools.seed_for_test(it.base, k) for it in items for k in range(rollouts)]
    baseline = items[0].baseline
    if baseline is not None:
        make = baseline_factory(baseline, get_protocol("paper"))
        r = run_rollouts(make, patients, seeds, protocol_of(cfg), days, progress=progress)
    else:
        r = run_rollouts(
            lambda sim: StackedPolicyController(sim, cfg, weights),
            patients,
            seeds,
            protocol_of(cfg),
            days,
            max_batch=len(patients),
            progress=progress,
        )
    m = r.metrics()
    return [{k: v[i * rollouts : (i + 1) * rollouts] for k, v in m.items()} for i in range(len(items))]
