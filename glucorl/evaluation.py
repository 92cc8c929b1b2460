"""The evaluation protocol (protocol §7): many independent rollouts per patient, batched.

One harness serves the baseline table, validation during training and the evaluator pool:
given a controller factory (``make(sim) -> controller``), patients and seeds, it simulates
every (patient, seed) rollout as a row of one batch from the same start for every method:
the authors' stored state at t = 1440 min (``warmup="stored"``, the paper preset, protocol §3)
or a warm-up day simulated per seed under a baseline (``warmup="simulated"``), then ``days``
days under the controller, with metrics on true BG after the start. Several methods can
share the batches (``run_methods``: each method drives its own block of rows). Rollouts run
their full length; a rollout whose BG left [10, 1000] mg/dL is flagged ``terminated`` (the
training environment would have ended it there).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from glucorl import metrics
from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.controllers import make_controller
from glucorl.figures import risk_by_patient_figure
from glucorl.io import atomic_write_csv, atomic_write_json, atomic_write_text
from glucorl.patients import PatientTable
from glucorl.simulation.simulator import SimConfig, Simulator

TERMINATION_LOW, TERMINATION_HIGH = 10.0, 1000.0  # mg/dL (protocol §3)
WARMUPS = ("stored", "simulated")


def check_warmup(warmup: str, warmup_days: int, warmup_controller: str) -> None:
    """ValueError unless (warmup, warmup_days, warmup_controller) is a valid start."""
    from glucorl.controllers import CONTROLLERS

    if warmup not in WARMUPS:
        raise ValueError(f"invalid warmup={warmup!r}; valid: {', '.join(WARMUPS)}")
    if warmup == "stored" and warmup_days != 1:
        raise ValueError("warmup=stored is the authors' one stored day: warmup_days must be 1")
    if not (isinstance(warmup_days, int) and warmup_days >= 0):
        raise ValueError(f"invalid warmup_days={warmup_days!r}; valid: an integer >= 0")
    if warmup_controller not in CONTROLLERS:
        raise ValueError(f"invalid warmup_controller={warmup_controller!r}; valid: {', '.join(CONTROLLERS)}")


@dataclass(frozen=True)
class Protocol:
    """Everything that shapes an evaluation besides the controller (recorded in outputs)."""

    name: str
    sim: SimConfig
    bb_carb_error_sd: float = 0.2  #: relative carb-count error of ``bb-noisy``
    bb_miss_prob: float = 0.05  #: chance of a missed bolus of ``bb-noisy``
    warmup: str = "stored"  #: "stored" (the authors' state at t = 1440) or "simulated"
    warmup_days: int = 1  #: days before the rollout (1 for the stored start)
    warmup_controller: str = "bb"  #: controller of a simulated warm-up

    def __post_init__(self) -> None:
        check_warmup(self.warmup, self.warmup_days, self.warmup_controller)

    def to_dict(self) -> dict[str, Any]:
        """The settings as a result file records them: a patients file's or meals file's text
        as its size and SHA-256 (the job's config keeps the text), absent when not used."""
        d = dataclasses.asdict(self)
        for key in ("cohort", "meal_table"):
            text = d["sim"].pop(key, "")
            if text:
                d["sim"][key] = (
                    f"{len(text.splitlines()) - 1} rows, sha256 {hashlib.sha256(text.encode()).hexdigest()[:16]}"
                )
        return d


PROTOCOLS: dict[str, Protocol] = {
    # protocol §3-§5 as the authors ran it
    "paper": Protocol("paper", SimConfig(sensor="dexcom", dbar_units="paper", meals="paper")),
    # simglucose 0.2.11's current gut equation and sensor limits; the rest as the paper
    "simglucose": Protocol(
        "simglucose", SimConfig(sensor="dexcom-simglucose", dbar_units="mg", meals="paper")
    ),
}


def get_protocol(name: str, warmup: str | None = None, **sim_overrides: Any) -> Protocol:
    """A named protocol, with its start (``warmup``) and simulator settings replaced."""
    if name not in PROTOCOLS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PROTOCOLS)}")
    p = PROTOCOLS[name]
    if sim_overrides:
        p = dataclasses.replace(p, sim=dataclasses.replace(p.sim, **sim_overrides))
    return dataclasses.replace(p, warmup=warmup) if warmup else p


def seeds_for_test(base: int, rollouts: int) -> list[int]:
    """The first ``rollouts`` seeds of base ``base``'s block of the test pool (protocol §3, glucorl.seeds)."""
    return [seed_pools.seed_for_test(base, k) for k in range(rollouts)]


@dataclass
class Rollouts:
    """Per-step traces [R, T] after the warm-up (float32) and who each row is."""

    patients: list[str]
    seeds: list[int]
    bg: np.ndarray
    cgm: np.ndarray
    insulin: np.ndarray
    cho: np.ndarray
    step_minutes: float = 5.0  #: simulator minutes per trace step (the control step)
    #: each row's age group (child, adolescent, adult); default: those of simglucose's 30
    groups: list[str] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.groups:
            self.groups = [patient_table.table().group_of(p) for p in self.patients]

    def metrics(self) -> dict[str, np.ndarray]:
        m = metrics.rollout_metrics(self.bg, cgm=self.cgm, insulin=self.insulin)
        m["terminated"] = ((self.bg < TERMINATION_LOW) | (self.bg > TERMINATION_HIGH)).any(1)
        m["post_meal_insulin"] = metrics.post_meal_insulin_share(self.insulin, self.cho, self.step_minutes)
        return m


ControllerFactory = Callable[[Simulator], Any]


def baseline_factory(method: str, protocol: Protocol) -> ControllerFactory:
    return lambda sim: make_controller(
        method, sim, carb_error_sd=protocol.bb_carb_error_sd, miss_prob=protocol.bb_miss_prob
    )


def warmed_up(
    names: Sequence[str],
    seeds: Sequence[int],
    sim_config: SimConfig,
    days: float,
    warmup: str = "stored",
    warmup_days: int = 1,
    warmup_controller: str = "bb",
    table: PatientTable | None = None,
) -> Simulator:
    """A simulator of these rows where every rollout starts (protocol §3), with meals drawn for
    ``days`` after it: the authors' stored state at t = 1440 min (``warmup="stored"``), or
    ``warmup_days`` simulated under ``warmup_controller``. Either way the row's meals and
    CGM noise are those of its seed at the same minutes, so the two starts differ only in
    the state and history at t = 1440. ``table``: the patients the names are of (default: the
    patients file ``sim_config.cohort`` carries, else simglucose's 30)."""
    check_warmup(warmup, warmup_days, warmup_controller)
    table = table or patient_table.table(sim_config.cohort)
    sim = Simulator(table.rows(names), list(seeds), sim_config, days=warmup_days + days + 1)
    warmup = start_of(names, warmup)
    if warmup == "stored":
        sim.start_stored([table.stored_start(n) for n in names])
    elif warmup_days:
        sim.warm_up(make_controller(warmup_controller, sim), warmup_days * 1440)
    return sim


def start_of(names: Sequence[str], warmup: str) -> str:
    """The start a batch of these patients gets: the stored start needs every row to be one of
    simglucose's 30 (the authors' warm-up day exists for those only); a batch with a patient
    of a patients file starts with the simulated warm-up day instead."""
    if warmup == "stored" and not all(patient_table.has_stored_start(n) for n in names):
        return "simulated"
    return warmup


class RowBlocks:
    """Controllers of equal blocks of one batch: block i, rows [i·n, (i+1)·n) of B = K·n,
    is driven by the controller that ``makes[i]`` builds on a view of those rows
    (:meth:`~glucorl.simulation.simulator.Simulator.rows`); ``act`` joins their insulin."""

    def __init__(self, sim: Simulator, makes: Sequence[ControllerFactory]):
        n, rest = divmod(len(sim), len(makes))
        if rest:
            raise ValueError(f"{len(sim)} rows do not split into {len(makes)} equal blocks")
        self.blocks = []  #: (view of the block's rows, its controller)
        for i, make in enumerate(makes):
            view = sim.rows(i * n, (i + 1) * n)
            self.blocks.append((view, make(view)))

    def reset(self, sim: Simulator, rows: torch.Tensor | None = None) -> None:
        for view, controller in self.blocks:
            if rows is None:
                controller.reset(view)
                continue
            mine = rows[(rows >= view.start) & (rows < view.stop)] - view.start
            if len(mine):
                controller.reset(view, mine)

    def act(self, sim: Simulator) -> torch.Tensor:
        return torch.cat([controller.act(view) for view, controller in self.blocks])


TRACES = ("bg", "cgm", "insulin", "cho")  #: the per-step traces a rollout keeps


def run_methods(
    makes: dict[str, ControllerFactory],
    patients: Sequence[str],
    seeds: Sequence[int],
    protocol: Protocol,
    days: float,
    max_batch: int = 3000,
    progress: Callable[[int], None] | None = None,
    table: PatientTable | None = None,
) -> dict[str, Rollouts]:
    """Simulate one rollout per (patients[i], seeds[i]) row under every method of ``makes``
    ({method: controller factory}), all methods in the same simulator batches: a batch holds
    a chunk of max(1, max_batch // len(makes)) rows once per method, method by method, each
    block driven by its method's controller (:class:`RowBlocks`): the chunk's start (and
    warm-up) once, tiled once per method (:meth:`~glucorl.simulation.simulator.Simulator.tiled`:
    the copies share their meal plans and CGM noise). A rollout does not depend on the rest
    of its batch, so each method gets the rollouts it would get alone; sharing the batch
    shares the per-step cost of the loop. ``progress(n)`` is called with the
    number of control steps done in each batch. ``table``: the patients the names are of
    (default: the patients file ``protocol.sim.cohort`` carries, else simglucose's 30)."""
    if len(patients) != len(seeds):
        raise ValueError("one seed per rollout")
    if days <= 0:
        raise ValueError(f"days must be > 0 (got {days})")
    if not makes:
        raise ValueError("no method to run")
    cfg = protocol.sim
    table = table or patient_table.table(cfg.cohort)
    groups = [table.group_of(p) for p in patients]
    steps = int(round(days * 1440 / cfg.control_minutes))
    K = len(makes)
    chunk = max(1, max_batch // K)
    parts: dict[str, list[dict[str, torch.Tensor]]] = {m: [] for m in makes}
    for start in range(0, len(patients), chunk):
        names = list(patients[start : start + chunk])
        sim = warmed_up(
            names,
            list(seeds[start : start + chunk]),
            cfg,
            days,
            protocol.warmup,
            protocol.warmup_days,
            protocol.warmup_controller,
            table,
        )
        if K > 1:  # one copy of the chunk per method, its meals and CGM noise drawn once
            sim = sim.tiled(K, move=True)
        controller = next(iter(makes.values()))(sim) if K == 1 else RowBlocks(sim, list(makes.values()))
        controller.reset(sim)
        rec = {k: torch.empty((steps, len(sim)), dtype=torch.float32) for k in TRACES}
        for i in range(steps):
            r = sim.step(controller.act(sim))
            for k, v in rec.items():
                v[i] = getattr(r, k)
            if progress is not None and (i + 1) % 32 == 0:
                progress(32)
        if progress is not None:
            progress(steps % 32)
        n = len(names)
        for j, method in enumerate(makes):
            parts[method].append({k: v[:, j * n : (j + 1) * n] for k, v in rec.items()})
    out = {}
    for method, chunks in parts.items():
        cat = {k: torch.cat([c[k] for c in chunks], dim=1).T.contiguous().numpy() for k in TRACES}
        out[method] = Rollouts(
            list(patients), [int(s) for s in seeds], **cat, step_minutes=cfg.control_minutes, groups=groups
        )
    return out


def run_rollouts(
    make: ControllerFactory,
    patients: Sequence[str],
    seeds: Sequence[int],
    protocol: Protocol,
    days: float,
    max_batch: int = 3000,
    progress: Callable[[int], None] | None = None,
    table: PatientTable | None = None,
) -> Rollouts:
    """Simulate one rollout per (patients[i], seeds[i]) row, in batches of ``max_batch``
    (:func:`run_methods` with one method). ``progress(n)`` is called with the number of
    control steps done in each batch; ``table`` as there."""
    return run_methods({"rollouts": make}, patients, seeds, protocol, days, max_batch, progress, table)[
        "rollouts"
    ]


# ------------------------------------------------------------------------- outputs
ROLLOUT_COLUMNS = (
    "risk",
    "eu",
    "hypo",
    "hyper",
    "failure",
    "terminated",
    "min_bg",
    "max_bg",
    "mean_bg",
    *metrics.CONSENSUS,
    "insulin_per_day",
    "post_meal_insulin",
    *(f"cgm_{k}" for k in metrics.CONSENSUS),
)


def rollout_rows(method: str, r: Rollouts, m: dict[str, np.ndarray]) -> list[list[Any]]:
    return [[method, p, s, *metric_cells(m, i)] for i, (p, s) in enumerate(zip(r.patients, r.seeds))]


def metric_cells(m: dict[str, np.ndarray], i: int) -> list[Any]:
    """Rollout ``i``'s ROLLOUT_COLUMNS as CSV cells."""
    return [_fmt(m[k][i]) for k in ROLLOUT_COLUMNS]


def _fmt(v: Any) -> Any:
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    return f"{float(v):.6g}"


def summarize_methods(results: dict[str, tuple[Rollouts, dict[str, np.ndarray]]]) -> dict[str, Any]:
    """Per method over all rollouts, per method and age group, and pairwise tests."""
    out: dict[str, Any] = {"methods": {}, "by_group": {}, "comparisons": {}}
    for method, (r, m) in results.items():
        out["methods"][method] = metrics.summarize(m) | {
            "terminated_rate": 100.0 * float(np.mean(m["terminated"]))
        }
        groups = np.array(r.groups)
        out["by_group"][method] = {
            g: metrics.summarize({k: v[groups == g] for k, v in m.items()})
            for g in patient_table.GROUPS
            if (groups == g).any()
        }
    names = list(results)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ma, mb = results[a][1], results[b][1]
            out["comparisons"][f"{a}_vs_{b}"] = {
                "risk_mood_p": metrics.mood_median_test(ma["risk"], mb["risk"]),
                "failure_p": metrics.binomial_failure_test(ma["failure"], mb["failure"]),
            }
    return out


GROUP_TITLES = {"child": "Children", "adolescent": "Adolescents", "adult": "Adults"}
LABELS = {
    "bb": "BB",
    "bb-noisy": "BB (carb errors, missed boluses)",
    "pid": "PID",
    "pid-tuning": "PID (tuning form)",
    "pidma": "PID-MA",
    "pidma-tuning": "PID-MA (tuning form)",
    "basal": "Basal",
    "rl-scratch": "RL-Scratch",
    "rl-trans": "RL-Trans",
    "rl-ma": "RL-MA",
    "oracle": "Oracle",
    "rl-pop": "RL-Pop",
}


def protocol_caption(settings: dict[str, Any]) -> str:
    """One paragraph naming every protocol choice of a result (from its ``settings``)."""
    from glucorl.controllers import DESCRIPTIONS

    proto = settings.get("protocol") or {}
    sim = proto.get("sim") or {}
    parts = []
    if proto:
        start = (
            "the authors' stored state at t = 1440 min (observation window from their warm-up day)"
            if proto.get("warmup") == "stored"
            else f"{proto.get('warmup_days')} simulated warm-up day(s) under "
            f"{proto.get('warmup_controller')}, per seed"
        )
        parts.append(
            f"Protocol `{proto.get('name')}`: start from {start}; meals `{sim.get('meals')}`; "
            f"sensor `{sim.get('sensor')}`; gut Dbar `{sim.get('dbar_units')}`; "
            f"RK4 {sim.get('substeps')} steps/min, {sim.get('control_minutes')}-min control."
        )
    methods = settings.get("methods") or {}
    if methods:
        parts.append(
            "Methods: "
            + "; ".join(f"{LABELS.get(k, k)} = {DESCRIPTIONS.get(k, v)}" for k, v in methods.items())
            + "."
        )
    if "rollouts" in settings:
        parts.append(
            f"{settings['rollouts']} test rollouts × {settings.get('days')} days per patient "
            f"(test seeds base {settings.get('seed_base')})."
        )
    return " ".join(parts)


def markdown_table(summary: dict[str, Any], title: str) -> str:
    """The paper's table layout: median (IQR) of risk and % time eu/hypo/hyper, % failure,
    captioned with the protocol that produced it."""

    def cell(d):
        return f"{d['median']:.2f} ({d['q25']:.2f}–{d['q75']:.2f})"

    head = (
        "| Method | Risk | % Time Euglycemia | % Time Hypoglycemia | % Time Hyperglycemia "
        "| % Catastrophic Failure |\n|---|---|---|---|---|---|\n"
    )

    def rows(block):
        return "".join(
            f"| {LABELS.get(k, k)} | {cell(v['risk'])} | {cell(v['eu'])} | "
            f"{cell(v['hypo'])} | {cell(v['hyper'])} | {v['fail_rate']:.2f} |\n"
            for k, v in block.items()
        )

    caption = protocol_caption(summary.get("settings") or {})
    text = (
        f"# {title}\n\nMedian (inter-quartile range) over rollouts."
        + (f" {caption}" if caption else "")
        + "\n\n## All patients\n\n"
    )
    text += head + rows(summary["methods"])
    for g in patient_table.GROUPS:
        block = {k: v[g] for k, v in summary["by_group"].items() if g in v}
        if block:
            text += f"\n## {GROUP_TITLES[g]}\n\n" + head + rows(block)
    return text


def risk_figure(results: dict[str, tuple[Rollouts, dict[str, np.ndarray]]], path: Path) -> None:
    """Risk per patient faceted by age group (:func:`glucorl.figures.risk_by_patient_figure`):
    median and IQR of each patient's rollouts, methods side by side."""
    groups = {p: g for r, _ in results.values() for p, g in zip(r.patients, r.groups)}
    risk_by_patient_figure(
        {k: (r.patients, m["risk"]) for k, (r, m) in results.items()}, groups, path, LABELS
    )


#: the files of one result set (``write_results``)
RESULT_FILES = ("rollouts.csv", "summary.json", "table.md", "risk_by_patient.png")
#: what ``evaluate`` writes beside them (its first test day, the ambulatory glucose profile of
#: its test days): still a result set's
RESULT_EXTRAS = ("one_day.png", "agp.png")


def check_results_folder(out: Path) -> None:
    """Refuse (``ValueError``) to replace ``out`` by a new result set when it holds anything
    but a previous result set (a user's ``--out runs`` must not lose the runs in it)."""
    out = Path(out)
    if not out.is_dir():
        return
    other = sorted(p.name for p in out.iterdir() if p.name not in RESULT_FILES + RESULT_EXTRAS)
    if other:
        shown = ", ".join(other[:5]) + (", ..." if len(other) > 5 else "")
        raise ValueError(
            f"{out} holds files that are not a result set ({shown}): the results "
            "replace the folder as a whole; choose a new or empty folder"
        )


def write_results(
    out: Path,
    results: dict[str, tuple[Rollouts, dict[str, np.ndarray]]],
    meta: dict[str, Any],
    title: str = "Test evaluation",
    descriptions: dict[str, str] | None = None,
) -> dict[str, Any]:
    """rollouts.csv, summary.json, table.md and risk_by_patient.png, each written atomically.
    ``descriptions``: one line per method that is no baseline (a user's controller), for the
    settings and the table's caption."""
    from glucorl.controllers import DESCRIPTIONS

    rows = [row for method, (r, m) in results.items() for row in rollout_rows(method, r, m)]
    atomic_write_csv(out / "rollouts.csv", ["method", "patient", "seed", *ROLLOUT_COLUMNS], rows)
    given = descriptions or {}
    methods = {m: given.get(m) or DESCRIPTIONS.get(m, "RL policy (see train_config)") for m in results}
    summary = summarize_methods(results) | {"settings": {"methods": methods, **meta}}
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "table.md", markdown_table(summary, title))
    risk_figure(results, out / "risk_by_patient.png")
    return summary
