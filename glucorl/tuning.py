"""PID and PID-MA gains for any patient (issue 22): the authors' grid search, batched, and the
gains file.

The paper's per-patient gains (``data/pid_gains.csv``, ``pid_ma_gains.csv``) exist for
simglucose's 30 patients only. :func:`tune` finds gains for any patient (a patients file's
too) the way the authors found theirs (protocol §5 for the form, their released tuning script
``bgp/pid_tester.py`` of MLD3/RL4BG for the search):

* the law tuned is the *tuning form* of protocol §5: setpoint 120 mg/dL and no basal term (the
  gains then run in the paper form, setpoint 140 with the basal added, as the paper did);
  the previous error starts at 0, as in the authors' ``pid.py``. PID-MA is tuned with the
  announced bolus of the authors' tuning environment (``residual_bolus``: carbs/CR +
  correction, 5 minutes ahead, total floored at 0). ``law="paper"`` tunes the form that runs
  instead (a documented variant, not the paper's);
* objective: per candidate, the mean over seeds of each rollout's mean Magni risk of BG
  (:func:`glucorl.metrics.magni_risk` of the per-step mean BG, the ``risk`` of
  :func:`glucorl.metrics.rollout_metrics`), after the start, over ``days`` days; lower wins;
* seeds: training seeds only (:func:`glucorl.seeds.check_pool`): a test seed is refused;
* grid: gains are negative and searched on a log10 scale. Iteration 0 is the authors' first
  grid, kp ∈ −{1e-5, 1e-4, 1e-3}, ki ∈ −{1e-7, 1e-6, 1e-5}, kd ∈ −{1e-4, 1e-3, 1e-2} (27
  candidates). Each later iteration halves the spacing (in decades) and centres ``points``
  values per gain on that patient's best so far (``points``³ candidates); with 5 points the
  new grid reaches the old neighbours, and a best at the edge moves the grid outward. The
  authors ran 3 iterations of 5 points with 3 seeds of 10 days; their refinement function
  (``update_grid_dict``) is not in the released code, so this halving rule is glucorl's.

Every candidate of every patient (and of both forms) of an iteration is a row of ONE
simulator batch (rows = form × candidate × patient × seed; each form's block is driven by one
controller with per-row gains): one warm start per (patient, seed) — the authors' stored
state for the 30, a simulated warm-up day for a patients file's patients
(:func:`glucorl.evaluation.start_of`) — tiled into every candidate's rows
(:meth:`~glucorl.simulation.simulator.Simulator.tiled`: the copies of a (patient, seed) share
one meal plan and one CGM noise stream, drawn once); ``max_batch`` splits an iteration into
batches of whole patients only when asked to.

The gains file (``glucorl tune pid --out gains.csv``, read back with ``--pid-gains``) is a
CSV ``patient,kp,ki,kd`` with optionally ``kp_ma,ki_ma,kd_ma`` (the PID-MA gains); see
:func:`glucorl.gains.read_gains` and :func:`glucorl.gains.write_gains`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from glucorl import metrics
from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.controllers import PAPER_PID, PIDController, PIDForm, PIDMAController
from glucorl.evaluation import TERMINATION_HIGH, TERMINATION_LOW, Protocol, start_of, warmed_up
from glucorl.patients import PatientTable
from glucorl.simulation.simulator import RowView, Simulator, one_torch_thread

#: controller families tuned: PID and PID-MA (the PID law with the announced meal bolus)
FORMS = ("pid", "pidma")
#: the law the gains are scored with: the authors' tuning form (protocol §5) or the paper form
LAWS = ("tuning", "paper")
#: the tuning form as the authors' tuning script ran it: setpoint 120 mg/dL, no basal term,
#: previous error 0 after a reset (their ``pid.PID(120, kp, ki, kd)``)
AUTHORS_TUNING_PID = PIDForm(120.0, False, True)
GAINS = ("kp", "ki", "kd")
#: log10 |gain| of the authors' first grid (``pid_tester.py``): one decade apart
START = ((-5.0, -4.0, -3.0), (-7.0, -6.0, -5.0), (-4.0, -3.0, -2.0))

#: which Patient field each tuned form fills
FORM_FIELD = {"pid": "pid", "pidma": "pid_ma"}
FORM_LABEL = {"pid": "PID", "pidma": "PID-MA"}


# ------------------------------------------------------------------------------ search
@dataclass(frozen=True)
class Grid:
    """The search: ``iterations`` grids per patient, the first :data:`START` (log10 |gain|,
    one value list per gain), each later one ``points`` values per gain centred on the best
    so far, at half the previous spacing (decades)."""

    iterations: int = 3
    points: int = 5
    start: tuple[tuple[float, ...], ...] = START

    def __post_init__(self) -> None:
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"invalid iterations={self.iterations!r}; valid: an integer >= 1")
        if not (isinstance(self.points, int) and self.points >= 2):
            raise ValueError(f"invalid points={self.points!r}; valid: an integer >= 2")
        if len(self.start) != 3 or not all(len(v) >= 1 for v in self.start):
            raise ValueError("start: one non-empty list of log10 |gain| per gain (kp, ki, kd)")

    @property
    def spacing(self) -> float:
        """Decades between the first grid's values (1 for the authors' grid)."""
        gaps = [b - a for v in self.start for a, b in zip(sorted(v), sorted(v)[1:])]
        return min(gaps) if gaps else 1.0

    def first(self) -> np.ndarray:
        """The first grid's candidates, [C, 3] log10 |gain| (kp, ki, kd)."""
        return _product(*self.start)

    def refined(self, best: np.ndarray, iteration: int) -> np.ndarray:
        """The grid of ``iteration`` (>= 1) around ``best`` (log10 |gain|, [3]): [points³, 3]."""
        step = self.spacing / 2**iteration
        offsets = (np.arange(self.points) - (self.points - 1) / 2) * step
        return _product(*(b + offsets for b in best))

    def sizes(self) -> list[int]:
        """Candidates per patient and form in each iteration."""
        first = math.prod(len(v) for v in self.start)
        return [first] + [self.points**3] * (self.iterations - 1)


def _product(a: Sequence[float], b: Sequence[float], c: Sequence[float]) -> np.ndarray:
    return np.array([(x, y, z) for x in a for y in b for z in c], dtype=np.float64)


def to_gains(log10_abs: np.ndarray) -> np.ndarray:
    """Negative gains from log10 |gain| ([..., 3]), rounded to 4 significant digits (what is
    scored is what the gains file holds)."""
    a = np.asarray(log10_abs, dtype=np.float64)
    return -np.array([float(f"{10.0**x:.4g}") for x in a.reshape(-1)]).reshape(a.shape)


def training_seeds(n: int, first: int = 0) -> list[int]:
    """``n`` training seeds from offset ``first`` of the training pool (protocol §3)."""
    return [seed_pools.train_seed(0, first + i) for i in range(n)]


def pid_law(law: str) -> PIDForm:
    if law not in LAWS:
        raise ValueError(f"invalid law={law!r}; valid: {', '.join(LAWS)}")
    return AUTHORS_TUNING_PID if law == "tuning" else PAPER_PID


def make_tuned_controller(form: str, law: str, view, gains) -> PIDController:
    """The controller of ``form`` ("pid", "pidma") with the PID law ``law`` and the given
    per-row gains ([rows, 3]); PID-MA always with the announced bolus (the authors' tuning
    environment's ``residual_bolus`` and the paper's PID-MA)."""
    if form == "pid":
        return PIDController(view, pid_law(law), gains=gains)
    if form == "pidma":
        return PIDMAController(view, pid_law(law), bolus_rule="announced", gains=gains)
    raise ValueError(f"unknown form {form!r}; valid: {', '.join(FORMS)}")


class _Blocks:
    """Controllers of consecutive row ranges of one batch (blocks may differ in size)."""

    def __init__(self, sim: Simulator, blocks: Sequence[tuple[int, int, Callable]]):
        self.parts = []
        for start, stop, make in blocks:
            view = RowView(sim, start, stop)
            self.parts.append((view, make(view)))

    def reset(self, sim: Simulator, rows=None) -> None:
        for view, c in self.parts:
            c.reset(view)

    def act(self, sim: Simulator) -> torch.Tensor:
        return torch.cat([c.act(view) for view, c in self.parts])


@dataclass
class Scores:
    """Per (form, patient): the objective of each candidate ([C], mean over seeds of the
    rollouts' mean Magni risk), the rollouts' risk [C, S], lowest BG [C, S] (mg/dL) and
    whether each rollout left [10, 1000] mg/dL [C, S]; ``batches``: rows of each simulator
    batch run."""

    objective: dict[tuple[str, str], np.ndarray]
    risk: dict[tuple[str, str], np.ndarray]
    min_bg: dict[tuple[str, str], np.ndarray]
    terminated: dict[tuple[str, str], np.ndarray]
    batches: list[int] = field(default_factory=list)


def score(
    candidates: dict[tuple[str, str], np.ndarray],
    seeds: Sequence[int],
    protocol: Protocol,
    days: float,
    law: str = "tuning",
    max_batch: int | None = None,
    progress: Callable[[int], None] | None = None,
    table: PatientTable | None = None,
) -> Scores:
    """The objective of every candidate: ``candidates`` maps (form, patient), for every form
    and patient named (all pairs), to gains [C, 3] (the same C for all); one rollout per
    (form, patient, candidate, seed), all in ONE simulator batch (rows = form × candidate ×
    patient × seed), or, given ``max_batch``, in batches of whole patients of at most that
    many rows. Training seeds only (:class:`~glucorl.seeds.SeedPoolError` otherwise).
    ``progress(n)``: called with the control steps done. ``table``: the patients named
    (default: the patients file ``protocol.sim.cohort`` carries, else simglucose's 30)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no seed to score on")
    seed_pools.check_pool(seeds, "train")
    if len(set(seeds)) != len(seeds):
        raise ValueError("the seeds must differ")
    if not days > 0:
        raise ValueError(f"days must be > 0 (got {days})")
    if not candidates:
        raise ValueError("no candidate to score")
    forms = list(dict.fromkeys(f for f, _ in candidates))
    patients = list(dict.fromkeys(p for _, p in candidates))
    for f in forms:
        if f not in FORMS:
            raise ValueError(f"unknown form {f!r}; valid: {', '.join(FORMS)}")
    if any((f, p) not in candidates for f in forms for p in patients):
        raise ValueError("candidates: give every (form, patient) pair")
    sizes = {np.asarray(v).shape for v in candidates.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 2 or next(iter(sizes))[1] != 3:
        raise ValueError("candidates: the same number of (kp, ki, kd) triples for every pair")
    C = next(iter(sizes))[0]
    per_patient = len(forms) * C * len(seeds)
    chunk = len(patients) if not max_batch else max(1, max_batch // per_patient)
    out = Scores({}, {}, {}, {})
    for i in range(0, len(patients), chunk):
        part = patients[i : i + chunk]
        res = _score_batch(forms, part, candidates, seeds, protocol, days, law, progress, table)
        out.batches.append(len(part) * per_patient)
        for unit, (risk, low, term) in res.items():
            out.risk[unit], out.min_bg[unit], out.terminated[unit] = risk, low, term
            out.objective[unit] = risk.mean(1)
    return out


def warm_starts(
    patients: Sequence[str],
    seeds: Sequence[int],
    protocol: Protocol,
    days: float,
    table: PatientTable | None = None,
) -> list[tuple[Simulator, list[tuple[str, int]]]]:
    """The start of every (patient, seed) rollout: one warmed-up simulator per start kind —
    the protocol's (the authors' stored state under ``warmup="stored"``) for the 30, a
    simulated warm-up day for a patients file's patients
    (:func:`~glucorl.evaluation.start_of`) — of one row per (patient, seed), with the
    (patient, seed) of each row (``table``: the patients named, as :func:`score`'s)."""
    groups: dict[str, list[str]] = {}
    for p in patients:
        groups.setdefault(start_of([p], protocol.warmup), []).append(p)
    out = []
    for kind, names in groups.items():
        rows = [(p, int(s)) for p in names for s in seeds]
        wdays = protocol.warmup_days if kind == protocol.warmup else 1
        sim = warmed_up(
            [p for p, _ in rows],
            [s for _, s in rows],
            protocol.sim,
            days,
            kind,
            wdays,
            protocol.warmup_controller,
            table,
        )
        out.append((sim, rows))
    return out


def _score_batch(forms, patients, candidates, seeds, protocol, days, law, progress, table):
    """One simulator batch: rows form × candidate × (patient, seed), the (patient, seed) rows
    in the order of their warm start: the block of warm starts tiled once per (form,
    candidate) (:meth:`~glucorl.simulation.simulator.Simulator.tiled`), so every copy of a
    (patient, seed) shares its meals and CGM noise, drawn once."""
    starts = warm_starts(patients, seeds, protocol, days, table)
    order = [ps for _, rows in starts for ps in rows]  # (patient, seed) of a block
    C, n = len(next(iter(candidates.values()))), len(order)
    if len(starts) == 1:
        base = starts[0][0]
    else:  # the starts' rows side by side: one block of every (patient, seed)
        base = Simulator(
            [row for warm, _ in starts for row in warm.patients],
            [s for _, s in order],
            protocol.sim,
            days=starts[0][0].days,
        )
        offset = 0
        for warm, rows in starts:
            base.load_rows(range(offset, offset + len(rows)), warm)
            offset += len(rows)
    sim = base.tiled(len(forms) * C, move=True)  # a copy of the block per (form, candidate)
    blocks = []
    for j, form in enumerate(forms):
        gains = np.stack(
            [np.asarray(candidates[(form, p)], dtype=np.float64)[c] for c in range(C) for p, _ in order]
        )
        blocks.append(
            (j * C * n, (j + 1) * C * n, lambda view, f=form, g=gains: make_tuned_controller(f, law, view, g))
        )
    controller = _Blocks(sim, blocks)
    controller.reset(sim)
    steps = int(round(days * 1440 / protocol.sim.control_minutes))
    risk = torch.zeros(len(sim), dtype=torch.float64, device=sim.device)
    low = torch.full((len(sim),), math.inf, dtype=torch.float64, device=sim.device)
    high = torch.full((len(sim),), -math.inf, dtype=torch.float64, device=sim.device)
    for i in range(steps):
        # the controllers' and the metrics' small operations on one torch thread, as the
        # simulator's own (simulator.one_torch_thread: on a busy machine a second thread
        # makes each of them wait); the kernel inside step() keeps the caller's threads
        with one_torch_thread():
            insulin = controller.act(sim)
        r = sim.step(insulin)
        with one_torch_thread():
            bg = r.bg.detach().to(torch.float64)
            risk += metrics.magni_risk(bg)
            torch.minimum(low, bg, out=low)
            torch.maximum(high, bg, out=high)
        if progress is not None and (i + 1) % 32 == 0:
            progress(32)
    if progress is not None and steps % 32:
        progress(steps % 32)
    term = ((low < TERMINATION_LOW) | (high > TERMINATION_HIGH)).cpu().numpy().reshape(len(forms), C, n)
    risk = (risk / steps).cpu().numpy().reshape(len(forms), C, n)
    low_a = low.cpu().numpy().reshape(len(forms), C, n)
    col = {ps: i for i, ps in enumerate(order)}
    out = {}
    for j, form in enumerate(forms):
        for p in patients:
            idx = [col[(p, int(s))] for s in seeds]
            out[(form, p)] = (risk[j][:, idx], low_a[j][:, idx], term[j][:, idx])
    return out


@dataclass
class TuneResult:
    """What :func:`tune` found: ``gains`` in the shape of :func:`write_gains`
    ({patient: {"pid": (kp, ki, kd), "pid_ma": (kp, ki, kd)}}), and per (form, patient) the
    best candidate's objective (``objective``), its rollouts that left [10, 1000] mg/dL
    (``terminated``) and lowest BG (``min_bg``); ``scores`` and ``grids`` (log10 |gain|) of
    every iteration; ``batches``: rows of each simulator batch; ``seconds``: wall time."""

    gains: dict[str, dict[str, tuple[float, float, float]]]
    objective: dict[tuple[str, str], float]
    terminated: dict[tuple[str, str], int]
    min_bg: dict[tuple[str, str], float]
    scores: list[Scores]
    grids: list[dict[tuple[str, str], np.ndarray]]
    batches: list[int]
    seconds: float
    settings: dict


def tune(
    patients: Sequence[str],
    forms: Sequence[str] = FORMS,
    seeds: Sequence[int] | None = None,
    days: float = 10.0,
    protocol: Protocol | None = None,
    law: str = "tuning",
    grid: Grid = Grid(),
    max_batch: int | None = None,
    progress: Callable[[int], None] | None = None,
    table: PatientTable | None = None,
) -> TuneResult:
    """Grid-search the gains of ``forms`` ("pid", "pidma") for every patient (module
    docstring): ``grid.iterations`` iterations, each ONE batch of every form × patient ×
    candidate × seed (:func:`score`); seeds: training seeds (default
    :func:`training_seeds` (3)); protocol: default the paper preset (stored start for the 30,
    simulated warm-up day for a patients file's patients); table: the patients named
    (default: the patients file ``protocol.sim.cohort`` carries, else simglucose's 30)."""
    from glucorl.evaluation import get_protocol

    t0 = time.perf_counter()
    protocol = protocol or get_protocol("paper")
    seeds = training_seeds(3) if seeds is None else [int(s) for s in seeds]
    seed_pools.check_pool(seeds, "train")
    pid_law(law)
    forms = list(dict.fromkeys(forms))
    for f in forms:
        if f not in FORMS:
            raise ValueError(f"unknown form {f!r}; valid: {', '.join(FORMS)}")
    table = table or patient_table.table(protocol.sim.cohort)
    names = [table.get(p).name for p in patients]
    if not names or not forms:
        raise ValueError("no patient or no form to tune")
    units = [(f, p) for f in forms for p in names]
    best_log: dict[tuple[str, str], np.ndarray] = {}
    best: dict[tuple[str, str], tuple[float, int, float]] = {}  # objective, terminated, min BG
    all_scores, grids, batches = [], [], []
    for it in range(grid.iterations):
        logs = {u: grid.first() if it == 0 else grid.refined(best_log[u], it) for u in units}
        sc = score(
            {u: to_gains(v) for u, v in logs.items()}, seeds, protocol, days, law, max_batch, progress, table
        )
        for u in units:
            obj = np.where(np.isfinite(sc.objective[u]), sc.objective[u], np.inf)
            k = int(np.argmin(obj))
            if u not in best or obj[k] < best[u][0]:
                best_log[u] = logs[u][k]
                best[u] = (float(obj[k]), int(sc.terminated[u][k].sum()), float(sc.min_bg[u][k].min()))
        all_scores.append(sc)
        grids.append(logs)
        batches += sc.batches
    gains: dict[str, dict[str, tuple[float, float, float]]] = {p: {} for p in names}
    for (f, p), v in best_log.items():
        gains[p][FORM_FIELD[f]] = tuple(float(x) for x in to_gains(v))
    settings = {
        "forms": forms,
        "law": law,
        "seeds": seeds,
        "days": days,
        "iterations": grid.iterations,
        "points": grid.points,
        "start": grid.start,
        "protocol": protocol.name,
        "warmup": protocol.warmup,
    }
    return TuneResult(
        gains,
        {u: b[0] for u, b in best.items()},
        {u: b[1] for u, b in best.items()},
        {u: b[2] for u, b in best.items()},
        all_scores,
        grids,
        batches,
        time.perf_counter() - t0,
        settings,
    )


def steps_of(
    patients: int,
    forms: int,
    grid: Grid,
    days: float,
    control_minutes: int = 5,
    max_batch: int | None = None,
    seeds: int = 3,
) -> int:
    """Control steps a :func:`tune` run simulates (batches × steps), for a progress bar."""
    steps = int(round(days * 1440 / control_minutes))
    total = 0
    for c in grid.sizes():
        per_patient = forms * c * seeds
        chunk = patients if not max_batch else max(1, max_batch // per_patient)
        total += steps * -(-patients // chunk)
    return total


def table(result: TuneResult) -> str:
    """A plain-text table of the gains found: patient, form, kp, ki, kd, objective (mean
    Magni risk over the training seeds) and the best candidate's rollouts out of range."""
    head = f"{'patient':<16} {'form':<6} {'kp':>10} {'ki':>10} {'kd':>10} {'risk':>8} {'out':>4}"
    lines = [head, "-" * len(head)]
    for (f, p), obj in result.objective.items():
        kp, ki, kd = result.gains[p][FORM_FIELD[f]]
        lines.append(
            f"{p:<16} {FORM_LABEL[f]:<6} {kp:>10.3g} {ki:>10.3g} {kd:>10.3g} "
            f"{obj:>8.3f} {result.terminated[(f, p)]:>4d}"
        )
    return "\n".join(lines)
