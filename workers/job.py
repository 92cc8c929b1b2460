"""A training job: Ray start or connect, resources, run groups over the cluster, progress,
TensorBoard, and the per-patient selection and test evaluation.

The job's runs (patients × restarts of one method) train in groups of ``group_size`` (all of
them by default): each group is one stacked learner and its collectors
(``workers.run.GroupDriver``). Layout of a job folder (``--out``):

    job.json                       what was asked (config, patients, restarts, collectors,
                                   group size); a resume must ask the same
    groups/gNNN/                   group.json (its runs), state/ (state.pt, buffer shards)
    PATIENT/restart_R/             one folder per run: config.json, checkpoints/, epochs.json,
                                   tensorboard/, learning_curve.png
    PATIENT/                       selection.json, summary.json, rollouts.csv, table.md,
                                   risk_by_patient.png, learning_curve.png (the selected run)
    summary.json, report.md        every patient, the method beside PID and BB

Groups are started as the cluster's CPUs allow (``parallel_groups``); the evaluator pool is
shared by all of them.

rl-pop: the job's runs are the restarts of one :data:`~glucorl.agents.config.POPULATION` run
(folder ``population/restart_R/``) that trains on ``config.patients``; the job's ``patients``
are its test patients, each tested (``PATIENT/``) with the one selected checkpoint.
"""
from __future__ import annotations

import json
import math
import os
import socket
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from glucorl.actor_counts import default_collectors, default_evaluators
from glucorl.agents import checkpoints, selection
from glucorl.agents.config import POPULATION, TrainConfig
from glucorl.agents.evaluate import learning_curve, write_test_results
from glucorl.envs import LEGACY_MA_MAP
from glucorl.io import atomic_write_json, atomic_write_text

from workers.evaluator import EvaluatorPool
from workers.loop import Loop
from workers.run import GroupDriver, Resources, Run, load_state, seed_base

JOB_FORMAT = "glucorl-job-2"
#: the environment of every worker. glibc malloc: the learner's per-update tensors (MBs each)
#: would otherwise be mmap-ed and page-faulted afresh at every allocation; keeping them in the
#: heap made the stacked update 1.2-1.4x faster (bench/learner_throughput.py, 2-core machine).
#: OpenMP threads that wait passively (sleep, not spin) at the end of a parallel region: a
#: 2-thread learner beside one other busy process (an evaluator's validation) fell from ~300
#: to ~60 agent-updates/s with spinning threads, and stayed at ~340-390 with passive ones
#: (laptop MLP, K = 30, 2-core machine, December 2026)
WORKER_ENV = {"MALLOC_MMAP_THRESHOLD_": "268435456", "MALLOC_TRIM_THRESHOLD_": "1073741824",
              "OMP_WAIT_POLICY": "PASSIVE"}
BASELINES = ("pid", "bb")
#: test rollouts (policy rows) of one evaluator job of final tests: 3,000 rows × 10 days hold
#: ~140 MB of float32 traces per method (30 patients × 100 rollouts: one job)
FINAL_ROWS = 3000


class JobError(RuntimeError):
    """A job that cannot start or go on (unreachable cluster, resume mismatch)."""


# ---------------------------------------------------------------------- Ray
def training_seconds_left(budget_s: float, elapsed_s: list[float], queued: int, parallel: int) -> float:
    """Seconds of training left in a ``--minutes`` job: the running groups' budgets (each
    group trains ``budget_s``), then ``queued`` groups starting in the ``parallel`` slots as
    they free up (a queued group counts at its whole budget; evaluations after training are
    not counted)."""
    slots = sorted([max(0.0, budget_s - e) for e in elapsed_s] + [0.0] * max(0, parallel - len(elapsed_s)))
    for _ in range(queued):
        slots[0] += budget_s
        slots.sort()
    return max(slots, default=0.0)


def connect(address: str | None, *, num_cpus: int | None = None, dashboard: bool = True,
            timeout_s: float = 5.0) -> dict[str, Any]:
    """Start an embedded local Ray sized to this machine (``address`` None) or join a cluster
    (``auto`` or ``HOST:PORT``). Fails within seconds with a clear message if unreachable."""
    import ray

    if address not in (None, "auto"):
        host, _, port = address.rpartition(":")
        if address.startswith("ray://"):
            host, port = address[6:].rsplit(":", 1)
        if not host or not port.isdigit():
            raise JobError(f"--address {address!r}: expected auto or HOST:PORT (e.g. 10.0.0.5:6379)")
        try:
            socket.create_connection((host, int(port)), timeout=timeout_s).close()
        except OSError as exc:
            raise JobError(f"cannot reach a Ray cluster at {address} ({exc.strerror or exc}); "
                           f"is `ray start --head` running there?") from None
    if ray.is_initialized():  # a caller (a test, a notebook) already set Ray up
        return _cluster_info()
    import logging

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    env = {"PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::UserWarning",
           "RL_LOGGING_LEVEL": "WARNING", **WORKER_ENV}
    try:
        if address is None:
            ctx = ray.init(address="local", num_cpus=num_cpus or os.cpu_count(),
                           include_dashboard=dashboard, dashboard_host="127.0.0.1",
                           runtime_env={"env_vars": env}, logging_level="WARNING")
        else:
            for attempt in range(3):
                try:
                    ctx = ray.init(address=address, runtime_env={"env_vars": env}, logging_level="WARNING")
                    break
                except ConnectionError as exc:
                    # a Ray Client server that could not start this client's server in time
                    # (a busy head) says so at once; a second try usually gets one
                    if not (address.startswith("ray://") and attempt < 2
                            and str(exc).startswith("Initialization failure")):
                        raise
                    time.sleep(2.0)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise JobError(f"cannot join the Ray cluster at {address}: {first}") from None
    info = _cluster_info()
    info["dashboard"] = getattr(ctx, "dashboard_url", None) or None
    mode = os.environ.get("RAY_AUTH_MODE")
    info["token_auth"] = (mode or "token").lower() == "token" if address is None else (mode or "") == "token"
    return info


def _cluster_info() -> dict[str, Any]:
    import ray

    res = ray.cluster_resources()
    return {"cpus": float(res.get("CPU", 1)), "gpus": float(res.get("GPU", 0)), "dashboard": None,
            "token_auth": False}


@dataclass(frozen=True)
class Plan:
    """How many actors of each kind, and their logical CPUs."""

    collectors: int
    evaluators: int
    parallel_groups: int
    resources: Resources
    evaluator_cpus: float


#: logical CPUs of a collector: it steps its rows' simulator and the policy's forward, about
#: 3 % of a core at K = 30 and utd 0.5 (NOTES.md), so it never holds a whole core
COLLECTOR_CPUS = 0.25
#: torch threads of one learner at most (measured up to 2 on this project's 2-core machine:
#: bench/learner_throughput.py; more threads help small matmuls less and less)
MAX_LEARNER_THREADS = 8


def plan(cpus: float, *, collectors: int | None, evaluators: int | None, groups: int,
         parallel_groups: int | None = None, learner_gpus: float = 0.0, max_recoveries: int = 3,
         learner_threads: int | None = None) -> Plan:
    """Defaults from the cluster's CPUs: 2 collectors per group (more on big machines), one
    evaluator per 4 CPUs; as many groups at once as fit.

    The learner is the one actor that is busy all the time, so it gets the cores: its torch
    threads are the cores of its share of the cluster that no evaluator holds whole
    (``learner_threads`` overrides; at most :data:`MAX_LEARNER_THREADS`), and its logical
    CPUs what the collectors (:data:`COLLECTOR_CPUS` each) and evaluators leave. Evaluators
    hold a core each where the cluster has one per actor; on a machine short of cores they
    are as light as the collectors (they run between epochs), and a 2-core laptop gives its
    learner 2 threads."""
    c = collectors or default_collectors(cpus)
    e = evaluators or default_evaluators(cpus)
    per_group = 1 + c
    p = parallel_groups or max(1, min(groups, int((cpus - e) // per_group)))
    share = min(1.0, cpus / (p * per_group + e))
    collector_cpus = min(COLLECTOR_CPUS, share)
    evaluator_cpus = share if share >= 1.0 else collector_cpus
    learner_cpus = max(collector_cpus, (cpus - e * evaluator_cpus - p * c * collector_cpus) / p)
    whole = e if share >= 1.0 else 0
    threads = learner_threads or max(1, min(MAX_LEARNER_THREADS, int((cpus - whole) // p)))
    return Plan(c, e, p, Resources(learner_cpus=learner_cpus, learner_threads=threads,
                                   learner_gpus=learner_gpus, collector_cpus=collector_cpus,
                                   max_recoveries=max_recoveries), evaluator_cpus)


# ---------------------------------------------------------------------- job spec
@dataclass
class JobSpec:
    config: TrainConfig
    patients: list[str]
    restarts: int = 1
    collectors: int | None = None
    source_checkpoint: str | None = None
    group_size: int | None = None      #: runs per group (None: every run in one group)

    def run_name(self, patient: str) -> str:
        """The run that a test patient's policy comes from: its own, or rl-pop's population."""
        return POPULATION if self.config.method == "rl-pop" else patient

    def runs(self) -> list[tuple[str, int]]:
        names = dict.fromkeys(self.run_name(p) for p in self.patients)
        return [(p, r) for p in names for r in range(self.restarts)]

    def groups(self) -> list[list[tuple[str, int]]]:
        """The job's runs, in groups of ``group_size``."""
        runs = self.runs()
        size = self.group_size or len(runs)
        return [runs[i:i + size] for i in range(0, len(runs), size)]


def _old_ma_map(env: dict[str, Any]) -> str:
    """The RL-MA map of a saved env without ``ma_map``: RL-MA ran the legacy one; to other
    variants the map means nothing (they count as the default)."""
    return LEGACY_MA_MAP if env.get("variant") == "ma" else "authors"


#: settings added since earlier job folders were made, with the value those jobs ran with (or a
#: function of the saved settings beside it that gives it): a folder without them is the same
#: job as one that asks for that value
ADDED_SETTINGS = {"config.patients": (), "config.env.context": False, "request.train_patients": None,
                  "config.env.ma_map": _old_ma_map, "config.learn_after": 0, "config.val_seeds": "fixed",
                  "config.updates": None}


def check_resume(saved: dict[str, Any], asked: dict[str, Any]) -> None:
    """Refuse to resume a folder made by another job (any difference but the paths; a setting
    added since the folder was made counts as its old value, :data:`ADDED_SETTINGS`)."""
    if saved.get("format") != JOB_FORMAT:
        raise JobError("not a glucorl job folder (job.json of another format)")
    diffs = _diff(saved, asked)
    if diffs:
        raise JobError("the folder was made by another job; different: " + "; ".join(diffs[:6]))


def _diff(a: Any, b: Any, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            sub = f"{path}.{k}" if path else k
            old = ADDED_SETTINGS.get(sub)
            out += _diff(a.get(k, old(a) if callable(old) else old), b.get(k), sub)
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} (saved) vs {b!r}"]


def saved_job(out: Path) -> dict[str, Any]:
    path = out / "job.json"
    if not path.exists():
        raise JobError(f"--resume {str(out)!r}: no job.json there (not a glucorl training folder)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        raise JobError(f"{path} is corrupt") from None


# ---------------------------------------------------------------------- the job
@dataclass
class JobResult:
    out: Path
    summary: dict[str, Any]
    groups: list[GroupDriver] = field(default_factory=list)
    collector_restarts: int = 0
    evaluator_restarts: int = 0
    recoveries: int = 0                  #: learner rebuilds, all groups
    failed: list[str] = field(default_factory=list)   #: one line per group out of recoveries


class Job:
    """Every run group of ``spec``, then the per-patient test evaluation."""

    def __init__(self, spec: JobSpec, out: Path, plan: Plan, *, progress: bool = True,
                 tensorboard: bool = True,
                 on_epoch: Callable[[GroupDriver, int, dict], None] | None = None):
        self.spec, self.out, self.plan = spec, out, plan
        self.progress, self.tensorboard, self.on_epoch = progress, tensorboard, on_epoch
        self.loop = Loop()
        self.drivers: list[GroupDriver] = []
        self.finals_pending: set[str] = set()
        self.writers: dict[tuple[str, int], Any] = {}

    # -- main loop
    def run(self) -> JobResult:
        from tqdm import tqdm

        spec, cfg = self.spec, self.spec.config
        self.source = checkpoints.load(spec.source_checkpoint) if spec.source_checkpoint else None
        self.pool = EvaluatorPool(self.plan.evaluators, self.plan.evaluator_cpus, self.loop,
                                  max_restarts=self.plan.resources.max_restarts)
        groups = spec.groups()
        self.group_of = {run: g for g, runs in enumerate(groups) for run in runs}
        self.groups = groups  # before the queue: _group_complete reads it
        self.queue = [g for g in range(len(groups)) if not self._group_complete(g)]
        self.patients_left = [p for p in spec.patients if not (self.out / _slug(p) / "summary.json").exists()]
        todo = spec.runs()
        total = len(todo) * cfg.budget()[0] if cfg.minutes is None else None
        # a resumed job starts the bar at the epochs already done (so its rate is this launch's)
        self.bar = tqdm(total=total, unit="epoch", desc=f"{cfg.method} ×{len(todo)} runs",
                        initial=sum(len(self._records(p, r)) for p, r in todo),
                        disable=not self.progress, dynamic_ncols=True)
        self.t0 = time.monotonic()
        try:
            self._maybe_finals(list(self.patients_left))
            self._start_groups()
            while not self.loop.idle or self.queue:
                self.loop.step(timeout=1.0)
                self._start_groups()
                self._refresh()
        finally:
            self.bar.close()
            for w in self.writers.values():
                w.close()
            for d in self.drivers:
                d.shutdown()
            self.pool.shutdown()
        summary = write_report(self.out)
        return JobResult(self.out, summary, self.drivers,
                         sum(d.collector_restarts for d in self.drivers), self.pool.restarts,
                         sum(d.recoveries for d in self.drivers), [d.failed for d in self.drivers if d.failed])

    def _start_groups(self) -> None:
        """Start queued groups while fewer than ``parallel_groups`` are training (a group whose
        training is over, or that failed, holds no actors while its last evaluations finish)."""
        active = sum(1 for d in self.drivers if not d.training_done and not d.failed)
        while self.queue and active < self.plan.parallel_groups:
            g = self.queue.pop(0)
            runs = [Run(p, r, self._run_dir(p, r)) for p, r in self.groups[g]]
            d = GroupDriver(self.spec.config, runs, self._group_dir(g), collectors=self.plan.collectors,
                            resources=self.plan.resources, pool=self.pool, loop=self.loop,
                            done=self._group_done, source=self.source, on_epoch=self._epoch)
            self.drivers.append(d)
            d.start()
            active += 1

    # -- per epoch
    def _epoch(self, d: GroupDriver, k: int, record: dict) -> None:
        run = d.runs[k]
        self.bar.update(1)
        if self.tensorboard:
            w = self.writers.get((run.patient, run.restart))
            if w is None:
                from torch.utils.tensorboard import SummaryWriter
                w = self.writers[(run.patient, run.restart)] = SummaryWriter(str(run.out / "tensorboard"))
            scalars = {f"{key}/{sub}": x for key, v in record.items() if isinstance(v, dict)
                       for sub, x in v.items()}   # rl-pop: val_risk_by_patient/child#001, ...
            for key, v in {**record, **scalars}.items():
                if isinstance(v, (int, float)) and key != "epoch" and math.isfinite(float(v)):
                    w.add_scalar(key, float(v), record["epoch"])
            w.flush()
        self.last = (run.name, record)
        if self.on_epoch is not None:
            self.on_epoch(d, k, record)

    def _refresh(self) -> None:
        active = [d for d in self.drivers if not d.finished and hasattr(d, "frames")]
        if not active:
            return
        steps = sum(d.frames * d.K for d in active)
        ups = sum((d.updates - d.updates0) * d.K for d in active) / max(1e-9, time.monotonic() - self.t0)
        post = {"steps": steps, "agent-upd/s": f"{ups:.0f}"}
        minutes = self.spec.config.minutes
        if minutes is not None:  # no epoch total to count down: the time budget instead
            now = time.monotonic()
            running = [d.elapsed0 + now - d.t0 for d in active if not d.training_done]
            left = training_seconds_left(minutes * 60, running, len(self.queue), self.plan.parallel_groups)
            post["left"] = self.bar.format_interval(left)
        if getattr(self, "last", None):
            name, rec = self.last
            post["val_risk"] = f"{rec['val_risk']:.2f} ({name} ep {rec['epoch']})"
        self.bar.set_postfix(post, refresh=True)

    # -- per group, run and patient
    def _group_dir(self, g: int) -> Path:
        return self.out / "groups" / f"g{g:03d}"

    def _run_dir(self, p: str, r: int) -> Path:
        return self.out / _slug(p) / f"restart_{r}"

    def _records(self, p: str, r: int) -> list[dict]:
        f = self._run_dir(p, r) / "epochs.json"
        return json.loads(f.read_text()) if f.exists() else []

    def _group_complete(self, g: int) -> bool:
        s = self._group_dir(g) / "state" / "state.pt"
        if not s.exists():
            return False
        st = load_state(s)
        return st["training_done"] and all(
            {rec["epoch"] for rec in self._records(p, r)} >= set(range(st["epoch"])) for p, r in self.groups[g])

    def _group_done(self, d: GroupDriver) -> None:
        self._start_groups()
        names = {r.patient for r in d.runs}
        self._maybe_finals([p for p in self.spec.patients if self.spec.run_name(p) in names])

    def _maybe_finals(self, patients: list[str]) -> None:
        """Test every patient of ``patients`` whose restarts are all done: pick its run and
        epoch, then test the picked policies together, :data:`FINAL_RUNS` patients to an
        evaluator job (one simulator batch per method)."""
        cfg = self.spec.config
        ready = []
        for patient in patients:
            if patient not in self.patients_left or patient in self.finals_pending:
                continue
            restarts = range(self.spec.restarts)
            run = self.spec.run_name(patient)
            if not all(self._group_complete(self.group_of[(run, r)]) for r in restarts):
                continue
            records = [self._records(run, r) for r in restarts]
            i, rec, rule = selection.select(records)
            ckpt = self._run_dir(run, i) / "checkpoints" / f"epoch_{rec['epoch']:04d}.pt"
            ready.append(_Final(patient, i, rec, rule, ckpt, records, seed_base(cfg, i)))
            self.finals_pending.add(patient)
        per_job = max(1, FINAL_ROWS // cfg.test_rollouts)
        for start in range(0, len(ready), per_job):
            chunk = ready[start:start + per_job]
            weights = checkpoints.stacked_weights([checkpoints.load(f.checkpoint) for f in chunk], cfg)
            self.pool.submit("final", (cfg, [(f.patient, f.seed_base) for f in chunk], weights, BASELINES),
                             lambda results, chunk=chunk: [self._final(f, r) for f, r in zip(chunk, results)])

    def _final(self, f: "_Final", results) -> None:
        cfg = self.spec.config
        pdir = self.out / _slug(f.patient)
        pdir.mkdir(parents=True, exist_ok=True)  # an rl-pop test patient has no run folder
        run = "" if self.spec.run_name(f.patient) == f.patient else " (population policy)"
        learning_curve(f.records[f.restart], pdir / "learning_curve.png",
                       f"{cfg.method} {f.patient}{run} (restart {f.restart})")
        atomic_write_json(pdir / "selection.json", {
            "restart": f.restart, "epoch": f.record["epoch"], "rule": f.rule, "checkpoint": str(f.checkpoint),
            "record": f.record, "compared": selection.comparison(f.records[f.restart])})
        write_test_results(cfg, f.patient, results, pdir, f.checkpoint, f.record, f.seed_base)  # summary.json last
        self.finals_pending.discard(f.patient)
        self.patients_left.remove(f.patient)


@dataclass(frozen=True)
class _Final:
    """A test patient's selected policy: restart, epoch record, rule, checkpoint, the records
    of every restart (for the figure and the comparison), and the restart's seed base."""

    patient: str
    restart: int
    record: dict
    rule: str
    checkpoint: Path
    records: list
    seed_base: int


def _slug(patient: str) -> str:
    return patient.replace("#", "")


def write_report(out: Path) -> dict[str, Any]:
    """summary.json and report.md of a job folder from its patients' summaries."""
    rows, per_patient = [], {}
    for s in sorted(out.glob("*/summary.json")):
        summ = json.loads(s.read_text())
        patient = summ["settings"]["patient"]
        methods = {m: {"risk_median": v["risk"]["median"], "risk_q25": v["risk"]["q25"],
                       "risk_q75": v["risk"]["q75"], "eu_median": v["eu"]["median"],
                       "fail_rate": v["fail_rate"]} for m, v in summ["methods"].items()}
        per_patient[patient] = methods
        rows.append((patient, methods))
    if not rows:
        return {}
    names = list(rows[0][1])
    lines = ["# Test results per patient", "", "Median risk (IQR) over the test rollouts; failure "
             "= % of rollouts with BG < 5 mg/dL.", "",
             "| patient | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for patient, methods in rows:
        cells = [f"{methods[m]['risk_median']:.2f} ({methods[m]['risk_q25']:.2f}–{methods[m]['risk_q75']:.2f}), "
                 f"{methods[m]['fail_rate']:.1f}%" if m in methods else "–" for m in names]
        lines.append(f"| {patient} | " + " | ".join(cells) + " |")
    runs = {}
    for f in sorted(out.glob("*/restart_*/epochs.json")):
        recs = json.loads(f.read_text())
        if recs:
            runs[f"{f.parent.parent.name} {f.parent.name}"] = {
                "epochs": len(recs), "collector_restarts": recs[-1].get("collector_restarts", 0),
                "recoveries": recs[-1].get("recoveries", 0)}
    if runs:
        lines += ["", "Per run: epochs, collector restarts by Ray, learner recoveries in the job.", "",
                  "| run | epochs | collector restarts | recoveries |", "|---|---|---|---|"]
        lines += [f"| {name} | {r['epochs']} | {r['collector_restarts']} | {r['recoveries']} |"
                  for name, r in runs.items()]
    summary = {"patients": per_patient, "runs": runs}
    if len(rows) > 1:
        summary |= _table_one(out, per_patient, lines)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return summary


def _table_one(out: Path, per_patient: dict[str, dict], lines: list[str]) -> dict[str, Any]:
    """The paper's Table-1 layout over the job's patients (rollouts pooled, each age group
    apart, Mood and binomial tests against PID and BB on the same seeds), the median over
    patients of each patient's median risk, and the per-patient figure; appended to ``lines``."""
    from glucorl import patients as patient_table
    from glucorl import report
    from glucorl.evaluation import GROUP_TITLES, LABELS, risk_points_figure

    methods = report.job_rows(out)
    tables = report.table(methods)
    rep = report.Report()
    rep.h(1, "Table-1 layout")
    rep.p("Rollouts of the patients above pooled: median (IQR), % failure, p-values against PID "
          "and BB on the same test seeds.")
    for g, block in tables.items():
        rep.h(2, "All patients" if g == "all" else GROUP_TITLES[g])
        rep.table(report.TABLE_HEAD, report.table_rows(block))
    names = list(next(iter(per_patient.values())))
    medians: dict[str, dict[str, float]] = {}
    for g in ("all",) + patient_table.GROUPS:
        ps = [p for p in per_patient if g == "all" or p.startswith(g + "#")]
        if ps:
            medians[g] = {m: float(np.median([per_patient[p][m]["risk_median"] for p in ps if m in per_patient[p]]))
                          for m in names}
            medians[g]["n_patients"] = len(ps)
    rep.h(2, "Median over patients of each patient's median risk")
    rep.table(["patients", "n", *(LABELS.get(m, m) for m in names)],
              [[g, str(v["n_patients"]), *(f"{v[m]:.2f}" for m in names)] for g, v in medians.items()])
    figure = out / "risk_by_patient.png"
    risk_points_figure({m: (r.patient, r.cols["risk"]) for m, r in methods.items()}, figure)
    rep.figure(figure, "Risk per patient: one point per test rollout, the median as a line")
    lines += ["", rep.markdown(out).rstrip("\n")]
    return {"table": tables, "median_of_patient_medians": medians}


def describe(info: dict[str, Any], p: Plan) -> str:
    dash = info.get("dashboard")
    if dash and not dash.startswith("http"):
        dash = "http://" + dash
    text = [f"Ray: {info['cpus']:g} CPUs, {info['gpus']:g} GPUs; {p.collectors} collectors per group, "
            f"{p.evaluators} evaluators, {p.parallel_groups} group(s) at once, "
            f"learner: {p.resources.learner_threads} torch thread(s), {p.resources.learner_cpus:.3g} CPU; "
            f"{p.resources.collector_cpus:.2g} CPU per collector, {p.evaluator_cpus:.2g} per evaluator"]
    if dash:
        text.append(f"Ray dashboard: {dash}" + (" (token auth: `ray get-auth-token` prints the token)"
                                                if info.get("token_auth") else ""))
    return "\n".join(text)

