"""A training job: Ray start or connect, resources, many runs over the cluster, progress,
TensorBoard, and the per-patient selection and test evaluation.

Layout of a job folder (``--out``):

    job.json                       what was asked (config, patients, restarts, collectors);
                                   a resume must ask the same
    PATIENT/restart_R/             one folder per run: config.json, checkpoints/, epochs.json, state/,
                                   tensorboard/, learning_curve.png
    PATIENT/                       selection.json, summary.json, rollouts.csv, table.md,
                                   risk_by_patient.png, learning_curve.png (the selected run)
    summary.json, report.md        every patient, the method beside PID and BB

Runs are started as the cluster's CPUs allow (``parallel_runs``); the evaluator pool is shared.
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

from glucorl.agents.config import TrainConfig
from glucorl.agents.train import load_checkpoint, select_restart, write_test_results
from glucorl.io import atomic_write_json, atomic_write_text

from workers.evaluator import EvaluatorPool
from workers.loop import Loop
from workers.run import Resources, RunDriver

JOB_FORMAT = "glucorl-job-1"
BASELINES = ("pid", "bb")


class JobError(RuntimeError):
    """A job that cannot start or go on (unreachable cluster, resume mismatch)."""


# ---------------------------------------------------------------------- Ray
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
           "RL_LOGGING_LEVEL": "WARNING"}
    try:
        if address is None:
            ctx = ray.init(address="local", num_cpus=num_cpus or os.cpu_count(),
                           include_dashboard=dashboard, dashboard_host="127.0.0.1",
                           runtime_env={"env_vars": env}, logging_level="WARNING")
        else:
            ctx = ray.init(address=address, runtime_env={"env_vars": env}, logging_level="WARNING")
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
    parallel_runs: int
    resources: Resources
    evaluator_cpus: float


def plan(cpus: float, *, collectors: int | None, evaluators: int | None, runs: int,
         parallel_runs: int | None = None, learner_gpus: float = 0.0) -> Plan:
    """Defaults from the cluster's CPUs: 2 collectors per run (more on big machines), one
    evaluator per 4 CPUs; as many runs at once as fit; each actor's CPU share is what the
    cluster allows (fractions on a laptop, so that a 2-core machine runs the whole shape)."""
    c = collectors or max(2, min(8, int(cpus) // 8))
    e = evaluators or max(1, int(cpus) // 4)
    per_run = 1 + c
    p = parallel_runs or max(1, min(runs, int((cpus - e) // per_run)))
    share = min(1.0, cpus / (p * per_run + e))
    return Plan(c, e, p, Resources(learner_cpus=share, learner_gpus=learner_gpus,
                                   collector_cpus=share), share)


def default_counts(cpus: int | None = None) -> tuple[int, int]:
    """(collectors, evaluators) that ``plan`` picks on a machine of ``cpus`` CPUs."""
    p = plan(float(cpus or os.cpu_count() or 1), collectors=None, evaluators=None, runs=1)
    return p.collectors, p.evaluators


# ---------------------------------------------------------------------- job spec
@dataclass
class JobSpec:
    config: TrainConfig
    patients: list[str]
    restarts: int = 1
    collectors: int | None = None
    source_checkpoint: str | None = None

    def to_dict(self, collectors: int) -> dict[str, Any]:
        return {"format": JOB_FORMAT, "config": self.config.to_dict(), "patients": self.patients,
                "restarts": self.restarts, "collectors": collectors,
                "source_checkpoint": self.source_checkpoint}


def check_resume(saved: dict[str, Any], asked: dict[str, Any]) -> None:
    """Refuse to resume a folder made by another job (any difference but the paths)."""
    if saved.get("format") != JOB_FORMAT:
        raise JobError("not a glucorl job folder (job.json of another format)")
    diffs = _diff(saved, asked)
    if diffs:
        raise JobError("the folder was made by another job; different: " + "; ".join(diffs[:6]))


def _diff(a: Any, b: Any, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else k)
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
    runs: dict[tuple[str, int], RunDriver] = field(default_factory=dict)
    collector_restarts: int = 0
    evaluator_restarts: int = 0


class Job:
    """Every (patient, restart) run of ``spec``, then the per-patient test evaluation."""

    def __init__(self, spec: JobSpec, out: Path, plan: Plan, *, progress: bool = True,
                 tensorboard: bool = True, on_epoch: Callable[[RunDriver, dict], None] | None = None):
        self.spec, self.out, self.plan = spec, out, plan
        self.progress, self.tensorboard, self.on_epoch = progress, tensorboard, on_epoch
        self.loop = Loop()
        self.runs: dict[tuple[str, int], RunDriver] = {}
        self.finals_pending: set[str] = set()
        self.writers: dict[tuple[str, int], Any] = {}

    # -- main loop
    def run(self) -> JobResult:
        from tqdm import tqdm

        spec, cfg = self.spec, self.spec.config
        self.source = load_checkpoint(spec.source_checkpoint) if spec.source_checkpoint else None
        self.pool = EvaluatorPool(self.plan.evaluators, self.plan.evaluator_cpus, self.loop)
        todo = [(p, r) for p in spec.patients for r in range(spec.restarts)]
        self.queue = [(p, r) for p, r in todo if not self._run_complete(p, r)]
        self.patients_left = [p for p in spec.patients if not (self.out / _slug(p) / "summary.json").exists()]
        total = len(todo) * cfg.epochs if cfg.minutes is None else None
        self.bar = tqdm(total=total, unit="epoch", desc=f"{cfg.method} ×{len(todo)} runs",
                        disable=not self.progress, dynamic_ncols=True)
        self.bar.update(sum(len(self._records(p, r)) for p, r in todo))
        self.t0 = time.monotonic()
        try:
            for p in list(self.patients_left):
                self._maybe_final(p)
            self._start_runs()
            while not self.loop.idle or self.queue:
                self.loop.step(timeout=1.0)
                self._start_runs()
                self._refresh()
        finally:
            self.bar.close()
            for w in self.writers.values():
                w.close()
            for d in self.runs.values():
                d.shutdown()
            self.pool.shutdown()
        summary = write_report(self.out)
        return JobResult(self.out, summary, self.runs,
                         sum(d.collector_restarts for d in self.runs.values()), self.pool.restarts)

    def _start_runs(self) -> None:
        """Start queued runs while fewer than ``parallel_runs`` are training (a run whose
        training is over holds no actors while its last evaluations finish)."""
        active = sum(1 for d in self.runs.values() if not getattr(d, "training_done", False))
        while self.queue and active < self.plan.parallel_runs:
            p, r = self.queue.pop(0)
            d = RunDriver(self.spec.config, p, r, self._run_dir(p, r), collectors=self.plan.collectors,
                          resources=self.plan.resources, pool=self.pool, loop=self.loop,
                          done=self._run_done, source=self.source, on_epoch=self._epoch)
            self.runs[(p, r)] = d
            d.start()
            active += 1

    # -- per epoch
    def _epoch(self, d: RunDriver, record: dict) -> None:
        self.bar.update(1)
        if self.tensorboard:
            w = self.writers.get((d.patient, d.restart))
            if w is None:
                from torch.utils.tensorboard import SummaryWriter
                w = self.writers[(d.patient, d.restart)] = SummaryWriter(str(d.out / "tensorboard"))
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "epoch" and math.isfinite(float(v)):
                    w.add_scalar(k, float(v), record["epoch"])
            w.flush()
        self.last = (d.name, record)
        if self.on_epoch is not None:
            self.on_epoch(d, record)

    def _refresh(self) -> None:
        active = [d for d in self.runs.values() if not d.finished and hasattr(d, "frames")]
        if not active:
            return
        steps = sum(d.frames for d in active)
        ups = sum(d.updates - d.updates0 for d in active) / max(1e-9, time.monotonic() - self.t0)
        post = {"steps": steps, "upd/s": f"{ups:.0f}"}
        if getattr(self, "last", None):
            name, rec = self.last
            post["val_risk"] = f"{rec['val_risk']:.2f} ({name} ep {rec['epoch']})"
        self.bar.set_postfix(post, refresh=True)

    # -- per run and per patient
    def _run_dir(self, p: str, r: int) -> Path:
        return self.out / _slug(p) / f"restart_{r}"

    def _records(self, p: str, r: int) -> list[dict]:
        f = self._run_dir(p, r) / "epochs.json"
        return json.loads(f.read_text()) if f.exists() else []

    def _run_complete(self, p: str, r: int) -> bool:
        from workers.run import load_state

        s = self._run_dir(p, r) / "state" / "state.pt"
        if not s.exists():
            return False
        st = load_state(s)
        return st["training_done"] and {rec["epoch"] for rec in self._records(p, r)} >= set(range(st["epoch"]))

    def _run_done(self, d: RunDriver) -> None:
        self._start_runs()
        self._maybe_final(d.patient)

    def _maybe_final(self, patient: str) -> None:
        """Once every restart of ``patient`` is done: pick the run and epoch, test it."""
        if patient not in self.patients_left or patient in self.finals_pending:
            return
        if not all(self._run_complete(patient, r) for r in range(self.spec.restarts)):
            return
        records = [self._records(patient, r) for r in range(self.spec.restarts)]
        from glucorl.agents.train import select_epoch

        best = [select_epoch(rs) for rs in records]
        i = select_restart(best)
        if i is None:  # nothing passed the safety filter: say so, fall back to lowest risk
            i, rec = min(((k, rec) for k, rs in enumerate(records) for rec in rs),
                         key=lambda kr: kr[1]["val_risk"])
            rule = "no epoch passed the filter (terminated or min BG < 30); lowest risk used"
        else:
            rec = best[i]
            rule = "lowest validation risk among epochs without termination and min BG >= 30"
        ckpt = self._run_dir(patient, i) / "checkpoints" / f"epoch_{rec['epoch']:04d}.pt"
        weights = load_checkpoint(ckpt)["actor"]
        self.finals_pending.add(patient)
        self.pool.submit("final", (self.spec.config, patient, weights, BASELINES),
                         lambda results, p=patient, i=i, rec=rec, ckpt=ckpt, rule=rule, rs=records:
                         self._final(p, i, rec, ckpt, rule, rs, results))

    def _final(self, patient, i, rec, ckpt, rule, records, results) -> None:
        from glucorl.agents.train import learning_curve

        cfg = self.spec.config
        pdir = self.out / _slug(patient)
        learning_curve(records[i], pdir / "learning_curve.png", f"{cfg.method} {patient} (restart {i})")
        atomic_write_json(pdir / "selection.json", {
            "restart": i, "epoch": rec["epoch"], "rule": rule, "checkpoint": str(ckpt), "record": rec,
            "compared": selection_comparison(records[i])})
        write_test_results(cfg, patient, results, pdir, ckpt, rec)  # summary.json last
        self.finals_pending.discard(patient)
        self.patients_left.remove(patient)


def selection_comparison(records: list[dict]) -> dict[str, Any]:
    """SPEC §7: the epoch three selection rules pick, with its test figures where measured."""
    from glucorl.agents.train import select_epoch

    if not records:
        return {}
    keys = ("epoch", "val_risk", "val_min_bg", "test_risk", "test_fail_rate")
    pick = {"last_epoch": records[-1], "lowest_risk": min(records, key=lambda r: r["val_risk"]),
            "lowest_risk_min_bg_30": select_epoch(records)}
    return {k: ({f: r.get(f) for f in keys} if r else None) for k, r in pick.items()}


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
    summary = {"patients": per_patient}
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return summary


def describe(info: dict[str, Any], p: Plan) -> str:
    dash = info.get("dashboard")
    if dash and not dash.startswith("http"):
        dash = "http://" + dash
    text = [f"Ray: {info['cpus']:g} CPUs, {info['gpus']:g} GPUs; {p.collectors} collectors per run, "
            f"{p.evaluators} evaluators, {p.parallel_runs} run(s) at once, "
            f"{p.resources.collector_cpus:.2g} CPU per actor"]
    if dash:
        text.append(f"Ray dashboard: {dash}" + (" (token auth: `ray get-auth-token` prints the token)"
                                                if info.get("token_auth") else ""))
    return "\n".join(text)

