"""A training job: Ray start or connect, resources, run groups over the cluster, progress,
TensorBoard, and the per-patient selection and test evaluation.

The job's runs (patients × restarts of one method) train in groups of ``group_size`` (all of
them by default): each group is one stacked learner and its collectors
(``workers.run.GroupDriver``). The folder's layout: ``glucorl.jobs``.

Groups are started as the cluster's CPUs allow (``parallel_groups``); the evaluator pool is
shared by all of them.

rl-pop: the job's runs are the restarts of one :data:`~glucorl.agents.config.POPULATION` run
(folder ``population/restart_R/``) that trains on ``config.patients``; the job's ``patients``
are its test patients, each tested (``PATIENT/``) with the one selected checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from glucorl import loggers
from glucorl.actor_counts import default_collectors, default_evaluators
from glucorl.agents import checkpoints, selection
from glucorl.agents.evaluate import write_test_results
from glucorl.agents.selection import MIN_BG_SELECT
from glucorl.controllers import REFERENCES
from glucorl.figures import learning_curve
from glucorl.io import atomic_write_json
from glucorl.jobs import (
    ClusterUnreachable,
    JobError,
    JobFolder,
    JobSpec,
    TrainRequest,
    check_resume,
    job_record,
    launcher_lock,
    slug,
)
from glucorl.report import write_job_report
from workers.cluster import cluster_endpoint
from workers.evaluator import EvaluatorPool
from workers.loop import Loop
from workers.run import GroupDriver, Resources, Run, load_state, seed_base

#: the environment of every worker. glibc malloc: the learner's per-update tensors (MBs each)
#: would otherwise be mmap-ed and page-faulted afresh at every allocation; kept in the heap,
#: the stacked update is faster (bench/learner_throughput.py measures it, with and without).
#: OpenMP threads that wait passively (sleep, not spin) at the end of a parallel region: with
#: spinning threads a multi-thread learner beside one other busy process (an evaluator's
#: validation) slowed several-fold on the 2-core development machine, with passive ones it
#: kept its speed
WORKER_ENV = {
    "MALLOC_MMAP_THRESHOLD_": "268435456",
    "MALLOC_TRIM_THRESHOLD_": "1073741824",
    "OMP_WAIT_POLICY": "PASSIVE",
}
#: an embedded Ray's system config. A worker process that ran a task (a test stage's
#: evaluation) stays alive this long while idle: at Ray's default (1 s) it is killed at once
#: whenever more workers than CPUs exist (a training stage's actors), and the next stage's
#: tasks pay torch's and glucorl's imports again in new processes (seconds of CPU each; the
#: smoke paper job's CPU time and wall time before and after: docs/results/history.md). Memory:
#: the task workers are at most one per CPU (each task asks one), ~0.3 GB each, idle this
#: long at most.
EMBEDDED_RAY_CONFIG = {"idle_worker_killing_time_threshold_ms": 120_000}
#: test rollouts (policy rows) of one evaluator job of final tests: 3,000 rows × 10 days hold
#: ~140 MB of float32 traces per method (30 patients × 100 rollouts: one job)
FINAL_ROWS = 3000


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


def connect(
    address: str | None,
    *,
    num_cpus: int | None = None,
    dashboard: bool = True,
    timeout_s: float = 5.0,
    wait_for_cpus_s: float = 0.0,
) -> dict[str, Any]:
    """Start an embedded local Ray sized to this machine (``address`` None) or join a cluster
    (``auto`` or ``HOST:PORT``). Fails within seconds with a clear message if unreachable
    (:class:`~glucorl.jobs.ClusterUnreachable`). A joined cluster with no CPU yet (a head
    with ``--num-cpus=0`` whose workers have not joined: a head that came back before them)
    is waited for up to ``wait_for_cpus_s`` seconds, with a line saying so."""
    import ray

    end = cluster_endpoint(address)
    if end is not None:
        try:
            socket.create_connection(end, timeout=timeout_s).close()
        except OSError as exc:
            raise ClusterUnreachable(
                f"cannot reach a Ray cluster at {address} ({exc.strerror or exc}); "
                f"is `ray start --head` running there?"
            ) from None
    if ray.is_initialized():  # a caller (a test, a notebook) already set Ray up
        return _cluster_info()
    import logging

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    # Ray's notice that a new local cluster turned token auth on: describe() says it in one
    # line with what to do (its warning that auth is OFF is kept: that one is a risk)
    logging.getLogger("ray._private.authentication.authentication_token_setup").addFilter(
        lambda r: not r.getMessage().startswith("Token authentication is enabled")
    )
    env = {
        "PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::UserWarning",
        "RL_LOGGING_LEVEL": "WARNING",
        **WORKER_ENV,
    }
    try:
        if address is None:
            for attempt in range(3):
                try:
                    ctx = ray.init(
                        address="local",
                        num_cpus=num_cpus or os.cpu_count(),
                        include_dashboard=dashboard,
                        dashboard_host="127.0.0.1",
                        runtime_env={"env_vars": env},
                        logging_level="WARNING",
                        _system_config=EMBEDDED_RAY_CONFIG,
                    )
                    break
                except Exception as exc:  # noqa: BLE001 (Ray raises a bare Exception here)
                    # on a loaded machine the raylet can give up waiting for its agents
                    # ("timed out during startup"); a new start usually makes it
                    if "timed out during startup" not in str(exc):
                        raise
                    ray.shutdown()
                    if attempt == 2:
                        raise JobError(
                            "the embedded Ray did not start: its node timed out during "
                            "start-up three times (a machine this busy slows Ray's agents "
                            "past its start-up timeout); try again when it is less busy"
                        ) from None
                    time.sleep(5.0)
        else:
            for attempt in range(3):
                try:
                    ctx = ray.init(address=address, runtime_env={"env_vars": env}, logging_level="WARNING")
                    break
                except ConnectionError as exc:
                    # a Ray Client server that could not start this client's server in time
                    # (a busy head) says so at once; a second try usually gets one
                    if not (
                        address.startswith("ray://")
                        and attempt < 2
                        and str(exc).startswith("Initialization failure")
                    ):
                        raise
                    time.sleep(2.0)
    except ray.exceptions.AuthenticationError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise JobError(
            f"the Ray cluster at {address} refused this launcher's token ({first}); "
            "give its token: RAY_AUTH_MODE=token and RAY_AUTH_TOKEN_PATH (or RAY_AUTH_TOKEN)"
        ) from None
    except ConnectionError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ClusterUnreachable(f"cannot join the Ray cluster at {address}: {first}") from None
    except (RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise JobError(f"cannot join the Ray cluster at {address}: {first}") from None
    if address is not None:
        _wait_for_cpus(address, wait_for_cpus_s)
    info = _cluster_info()
    info["dashboard"] = getattr(ctx, "dashboard_url", None) or None
    mode = os.environ.get("RAY_AUTH_MODE")
    info["token_auth"] = (mode or "token").lower() == "token" if address is None else (mode or "") == "token"
    return info


def _cluster_info() -> dict[str, Any]:
    import ray

    res = ray.cluster_resources()
    return {
        "cpus": float(res.get("CPU", 0)),
        "gpus": float(res.get("GPU", 0)),
        "dashboard": None,
        "token_auth": False,
        "node_cpus": alive_cpus()[1],
    }


def alive_cpus() -> tuple[float, float]:
    """CPUs of the cluster's alive nodes now: in all, and of the largest node."""
    import ray

    cpus = [float(n["Resources"].get("CPU", 0)) for n in ray.nodes() if n.get("Alive")]
    return sum(cpus), max(cpus, default=0.0)


def _wait_for_cpus(address: str, seconds: float) -> None:
    """Until the joined cluster offers a CPU, at most ``seconds``; then :class:`JobError`."""
    import ray

    t0 = time.monotonic()
    said = False
    while ray.cluster_resources().get("CPU", 0) <= 0:
        if time.monotonic() - t0 >= seconds:
            raise JobError(
                f"the Ray cluster at {address} has no CPU for the job's actors (no worker "
                f"node has joined{f' within {seconds / 60:.3g} min' if seconds else ''})"
            )
        if not said:
            print(
                f"the Ray cluster at {address} has no CPU yet (its workers have not joined): "
                f"waiting up to {seconds / 60:.3g} min",
                file=sys.stderr,
                flush=True,
            )
            said = True
        time.sleep(2.0)


@dataclass(frozen=True)
class ActorPlan:
    """How many actors of each kind, and their logical CPUs."""

    collectors: int
    evaluators: int
    parallel_groups: int
    resources: Resources
    evaluator_cpus: float


#: logical CPUs of a collector: it steps its rows' simulator and the policy's forward, about
#: 3 % of a core at K = 30 and utd 0.5 (docs/agents.md), so it never holds a whole core
COLLECTOR_CPUS = 0.25
#: torch threads of one learner at most (more threads help small matmuls less and less)
MAX_LEARNER_THREADS = 8


def plan_actors(
    cpus: float,
    *,
    collectors: int | None,
    evaluators: int | None,
    groups: int,
    parallel_groups: int | None = None,
    learner_gpus: float = 0.0,
    max_recoveries: int = 3,
    learner_threads: int | None = None,
    node_cpus: float | None = None,
    stall_s: float = 120.0,
    wait_s: float = 300.0,
) -> ActorPlan:
    """Defaults from the cluster's CPUs: 2 collectors per group (more on big machines), one
    evaluator per 4 CPUs; as many groups at once as fit.

    The learner is the one actor that is busy all the time, so it gets the cores: its logical
    CPUs are what the collectors (:data:`COLLECTOR_CPUS` each) and evaluators leave, at most
    the largest node's (``node_cpus``: a learner asking more would never start), and its torch
    threads the whole cores among them (``learner_threads`` overrides; at most
    :data:`MAX_LEARNER_THREADS`). A thread more than that shares a core with a collector or an
    evaluator, and every parallel region then waits for it: on a 2-core machine the main job's
    learner (K = 3) is faster on 1 thread than on 2 (its 1.25 CPUs; bench/learner_throughput.py
    times a learner at 1 thread and at the job's).
    ``stall_s``, ``wait_s``: :class:`~workers.run.Resources`. Evaluators hold a core each
    where the cluster has one per actor; on a machine short of cores they
    are as light as the collectors (they run between epochs), and a 2-core laptop gives its
    learner 1.25 CPUs and 1 thread."""
    c = collectors or default_collectors(cpus)
    e = evaluators or default_evaluators(cpus)
    per_group = 1 + c
    p = parallel_groups or max(1, min(groups, int((cpus - e) // per_group)))
    share = min(1.0, cpus / (p * per_group + e))
    collector_cpus = min(COLLECTOR_CPUS, share)
    evaluator_cpus = share if share >= 1.0 else collector_cpus
    learner_cpus = max(collector_cpus, (cpus - e * evaluator_cpus - p * c * collector_cpus) / p)
    threads = learner_threads or max(1, min(MAX_LEARNER_THREADS, int(learner_cpus + 1e-9)))
    if node_cpus:
        learner_cpus = min(learner_cpus, node_cpus)
        threads = learner_threads or max(1, min(threads, int(node_cpus)))
    return ActorPlan(
        c,
        e,
        p,
        Resources(
            learner_cpus=learner_cpus,
            learner_threads=threads,
            learner_gpus=learner_gpus,
            collector_cpus=collector_cpus,
            max_recoveries=max_recoveries,
            stall_s=stall_s,
            wait_s=wait_s,
        ),
        evaluator_cpus,
    )


# ---------------------------------------------------------------------- the job
@dataclass
class JobResult:
    out: Path
    summary: dict[str, Any]
    groups: list[GroupDriver] = field(default_factory=list)
    collector_restarts: int = 0
    evaluator_restarts: int = 0
    recoveries: int = 0  #: learner rebuilds, all groups
    failed: list[str] = field(default_factory=list)  #: one line per group out of recoveries


class Job:
    """Every run group of ``spec``, then the per-patient test evaluation."""

    def __init__(
        self,
        spec: JobSpec,
        out: Path,
        plan: ActorPlan,
        *,
        progress: bool = True,
        logger: str = "tensorboard",
        on_epoch: Callable[[GroupDriver, int, dict], None] | None = None,
        cpus: float | None = None,
        source: dict[str, Any] | None = None,
        refill_lost_buffer: bool = False,
    ):
        """``source``: RL-Trans's source checkpoint as :func:`train` read it (default: read
        from ``spec.source_checkpoint`` here, with ``weights_only=True``);
        ``refill_lost_buffer``: a group whose replay shards are gone refills its buffer by
        collection (workers.run.GroupDriver) instead of refusing to resume."""
        self.spec, self.out, self.plan = spec, out, plan
        self.refill_lost_buffer = refill_lost_buffer
        #: the cluster's CPUs the plan was made for (fewer alive: groups are re-planned)
        self.cpus_planned = cpus
        self.folder = JobFolder(out)
        loggers.check(logger)
        self.progress, self.logger, self.on_epoch = progress, logger, on_epoch
        self.loop = Loop()
        self.drivers: list[GroupDriver] = []
        self.finals_pending: set[str] = set()
        self.writers: dict[tuple[str, int], Any] = {}
        self.groups = spec.groups()
        self.group_of = {run: g for g, runs in enumerate(self.groups) for run in runs}
        if source is None and spec.source_checkpoint:
            source = checkpoints.load(spec.source_checkpoint)
        self.source = source
        self.pool: EvaluatorPool | None = None  # started by run()
        self.queue: list[int] = []  # groups not started yet
        self.patients_left: list[str] = []  # patients not tested yet
        self.bar = None
        self.t0 = time.monotonic()
        self.last: tuple[str, dict] | None = None  # the newest epoch record, for the bar
        #: no terminal (a log file, CI): one plain line per group epoch instead of the bar
        self.lines = progress and not sys.stderr.isatty()
        self.epoch_records: dict[tuple[int, int], list[dict]] = {}  # (group, epoch) → records

    # -- main loop
    def run(self) -> JobResult:
        from tqdm import tqdm

        spec, cfg = self.spec, self.spec.config
        self.pool = EvaluatorPool(
            self.plan.evaluators,
            self.plan.evaluator_cpus,
            self.loop,
            max_restarts=self.plan.resources.max_restarts,
        )
        self.queue = [g for g in range(len(self.groups)) if not self._group_complete(g)]
        self.patients_left = [p for p in spec.patients if not self.folder.patient_summary(p).exists()]
        todo = spec.runs()
        total = len(todo) * cfg.budget.planned()[0] if cfg.minutes is None else None
        # a resumed job starts the bar at the epochs already done (so its rate is this launch's)
        self.bar = tqdm(
            total=total,
            unit="epoch",
            desc=f"{cfg.method} ×{len(todo)} runs",
            initial=sum(len(self._records(p, r)) for p, r in todo),
            disable=not self.progress or self.lines,
            dynamic_ncols=True,
        )
        self.t0 = time.monotonic()
        try:
            self._maybe_finals(list(self.patients_left))
            self._start_groups()
            while not self.loop.idle or self.queue:
                self.loop.step(timeout=1.0)
                self._start_groups()
                self._rebuild_stalled()
                self._refresh()
        finally:
            self.bar.close()
            for w in self.writers.values():
                loggers.close(w)
            for d in self.drivers:
                d.shutdown()
            self.pool.shutdown()
        summary = write_job_report(self.out)
        return JobResult(
            self.out,
            summary,
            self.drivers,
            sum(d.collector_restarts for d in self.drivers),
            self.pool.restarts,
            sum(d.recoveries for d in self.drivers),
            [d.failed for d in self.drivers if d.failed],
        )

    def _start_groups(self) -> None:
        """Start queued groups while fewer than ``parallel_groups`` are training (a group whose
        training is over, or that failed, holds no actors while its last evaluations finish)."""
        active = sum(1 for d in self.drivers if not d.training_done and not d.failed)
        while self.queue and active < self.plan.parallel_groups:
            g = self.queue.pop(0)
            runs = [Run(p, r, self.folder.run(p, r)) for p, r in self.groups[g]]
            d = GroupDriver(
                self.spec.config,
                runs,
                self.folder.group(g),
                collectors=self.plan.collectors,
                resources=self.plan.resources,
                pool=self.pool,
                loop=self.loop,
                done=self._group_done,
                source=self.source,
                on_epoch=self._epoch,
                replan=self._replan,
                refill_lost_buffer=self.refill_lost_buffer,
            )
            self.drivers.append(d)
            d.start()
            active += 1

    def _replan(self) -> Resources:
        """A group's resources for the cluster as it is now (after a lost node: fewer CPUs,
        fractional shares, the learner on the largest node left); the job's own plan while the
        cluster has what it was planned for."""
        cpus, node = alive_cpus()
        r = self.plan.resources
        if self.cpus_planned is None or (cpus >= self.cpus_planned and node >= r.learner_cpus):
            return r
        p = plan_actors(
            cpus,
            collectors=self.plan.collectors,
            evaluators=self.plan.evaluators,
            groups=len(self.groups),
            parallel_groups=self.plan.parallel_groups,
            learner_gpus=r.learner_gpus,
            max_recoveries=r.max_recoveries,
            learner_threads=r.learner_threads,
            node_cpus=node,
            stall_s=r.stall_s,
            wait_s=r.wait_s,
        )
        return dataclasses.replace(p.resources, max_restarts=r.max_restarts)

    def _rebuild_stalled(self) -> None:
        for d in list(self.drivers):
            if d.stalled():
                d.rebuild_stalled()

    # -- per epoch
    def _epoch(self, d: GroupDriver, k: int, record: dict) -> None:
        run = d.runs[k]
        self.bar.update(1)
        if self.logger != "none":
            w = self.writers.get((run.patient, run.restart))
            if w is None:
                w = self.writers[(run.patient, run.restart)] = loggers.open_logger(
                    self.logger, self.out, run.folder.path, f"{slug(run.patient)}-r{run.restart}"
                )
            loggers.log_record(w, record)
        self.last = (run.name, record)
        if self.lines:
            self._epoch_line(d, record)
        if self.on_epoch is not None:
            self.on_epoch(d, k, record)

    def _epoch_line(self, d: GroupDriver, record: dict) -> None:
        """Once every run of a group has its record of an epoch: one line (no terminal)."""
        key = (self.drivers.index(d), record["epoch"])
        recs = self.epoch_records.setdefault(key, [])
        recs.append(record)
        if len(recs) < d.K:
            return
        del self.epoch_records[key]
        risks = sorted(r["val_risk"] for r in recs)
        cfg = self.spec.config
        # a budget of updates ends when the learner has done them, an epoch or two after the
        # epochs they would take at the update-to-data ratio (the learner lags the collectors):
        # the line counts the updates against it; a budget of epochs counts the epochs
        epoch = f"{record['epoch'] + 1}" + (f"/{cfg.epochs}" if cfg.budget.counts_epochs else "")
        updates = f"{record['updates']:,}" + (f"/{cfg.updates:,}" if cfg.updates is not None else "")
        spread = f" ({risks[0]:.2f}–{risks[-1]:.2f})" if len(risks) > 1 else ""
        print(
            f"{d.name}: epoch {epoch}, validation risk {float(np.median(risks)):.2f}{spread}, "
            f"{updates} updates per run, {record['updates_per_s'] * d.K:.0f} agent-updates/s, "
            f"{record['wall_minutes']:.1f} min",
            file=sys.stderr,
            flush=True,
        )

    def _refresh(self) -> None:
        active = [p for p in (d.progress() for d in self.drivers) if not p.finished]
        if not active:
            return
        steps = sum(p.frames * p.runs for p in active)
        ups = sum(p.updates_here * p.runs for p in active) / max(1e-9, time.monotonic() - self.t0)
        post = {"steps": steps, "agent-upd/s": f"{ups:.0f}"}
        minutes = self.spec.config.minutes
        if minutes is not None:  # no epoch total to count down: the time budget instead
            running = [p.training_s for p in active if not p.training_done]
            left = training_seconds_left(minutes * 60, running, len(self.queue), self.plan.parallel_groups)
            post["left"] = self.bar.format_interval(left)
        if self.last is not None:
            name, rec = self.last
            post["val_risk"] = f"{rec['val_risk']:.2f} ({name} ep {rec['epoch']})"
        self.bar.set_postfix(post, refresh=True)

    # -- per group, run and patient
    def _records(self, p: str, r: int) -> list[dict]:
        return self.folder.run(p, r).records()

    def _group_complete(self, g: int) -> bool:
        s = self.folder.group(g).state
        if not s.exists():
            return False
        st = load_state(s)
        return st["training_done"] and all(
            {rec["epoch"] for rec in self._records(p, r)} >= set(range(st["epoch"]))
            for p, r in self.groups[g]
        )

    def _group_done(self, d: GroupDriver) -> None:
        self._start_groups()
        names = {r.patient for r in d.runs}
        self._maybe_finals([p for p in self.spec.patients if self.spec.run_name(p) in names])

    def _maybe_finals(self, patients: list[str]) -> None:
        """Test every patient of ``patients`` whose restarts are all done: pick its run and
        epoch (through the safety screen where the config has one), then test the picked
        policies together, :data:`FINAL_RUNS` patients to an evaluator job (one simulator
        batch per method)."""
        cfg = self.spec.config
        ready, screens = [], []
        for patient in patients:
            if patient not in self.patients_left or patient in self.finals_pending:
                continue
            restarts = range(self.spec.restarts)
            run = self.spec.run_name(patient)
            if not all(self._group_complete(self.group_of[(run, r)]) for r in restarts):
                continue
            records = [self._records(run, r) for r in restarts]
            self.finals_pending.add(patient)
            if not cfg.screen_rollouts:
                ready.append(self._pick(patient, records, *selection.select(records)))
                continue
            sc = selection.Screening(records, cfg.screen_rollouts, cfg.screen_days)
            sc.add_known(
                {
                    (r, e): f
                    for r in restarts
                    for e, f in self.folder.run(run, r).screened(sc.rollouts, sc.days).items()
                }
            )
            if sc.done:  # screened before (a resumed job)
                ready.append(self._pick(patient, records, *sc.pick(), screen=sc))
            else:
                screens.append((patient, records, sc))
        self._screen(screens)
        self._test(ready)

    def _pick(
        self,
        patient: str,
        records: list,
        restart: int,
        record: dict,
        rule: str,
        screen: selection.Screening | None = None,
    ) -> _Final:
        ckpt = self.folder.run(self.spec.run_name(patient), restart).checkpoint(record["epoch"])
        return _Final(
            patient,
            restart,
            record,
            rule,
            ckpt,
            records,
            seed_base(self.spec.config, restart),
            None if screen is None else screen.to_dict(),
        )

    def _screen(self, screens: list[tuple[str, list, selection.Screening]]) -> None:
        """The next chunk of candidates of every patient of ``screens``, a few patients to an
        evaluator job (at most :data:`FINAL_ROWS` rollouts); patients whose screen is decided go
        to their test, the others to their next chunk."""
        if not screens:
            return
        cfg = self.spec.config
        per_job = max(1, FINAL_ROWS // (selection.SCREEN_CHUNK * cfg.screen_rollouts))
        for start in range(0, len(screens), per_job):
            self._screen_job(screens[start : start + per_job])

    def _screen_job(self, screens: list[tuple[str, list, selection.Screening]]) -> None:
        cfg = self.spec.config
        items = [(patient, k, rec) for patient, _, sc in screens for k, rec in sc.next_chunk()]
        weights = checkpoints.stacked_weights(
            [
                checkpoints.load(self.folder.run(self.spec.run_name(p), k).checkpoint(rec["epoch"]))
                for p, k, rec in items
            ],
            cfg,
        )
        runs = [(p, seed_base(cfg, k)) for p, k, _ in items]

        def screened(figures: list[dict]) -> None:
            at, ready, more = 0, [], []
            for patient, records, sc in screens:
                n = len(sc.next_chunk())
                sc.add(figures[at : at + n])
                at += n
                run = self.spec.run_name(patient)
                for r in range(self.spec.restarts):  # kept: a resumed job screens no checkpoint twice
                    mine = {e: f for (k, e), f in sc.figures().items() if k == r}
                    if mine:
                        self.folder.run(run, r).add_screened(sc.rollouts, sc.days, mine)
                if sc.done:
                    ready.append(self._pick(patient, records, *sc.pick(), screen=sc))
                else:
                    more.append((patient, records, sc))
            self._screen(more)
            self._test(ready)

        self.pool.submit("screen", (cfg, runs, weights), screened)

    def _test(self, ready: list[_Final]) -> None:
        cfg = self.spec.config
        per_job = max(1, FINAL_ROWS // cfg.test_rollouts)
        for start in range(0, len(ready), per_job):
            chunk = ready[start : start + per_job]
            weights = checkpoints.stacked_weights([checkpoints.load(f.checkpoint) for f in chunk], cfg)
            self.pool.submit(
                "final",
                (cfg, [(f.patient, f.seed_base) for f in chunk], weights, REFERENCES),
                lambda results, chunk=chunk: [self._final(f, r) for f, r in zip(chunk, results)],
            )

    def _final(self, f: _Final, results) -> None:
        cfg = self.spec.config
        pdir = self.folder.patient(f.patient)
        pdir.mkdir(parents=True, exist_ok=True)  # an rl-pop test patient has no run folder
        run = "" if self.spec.run_name(f.patient) == f.patient else " (population policy)"
        learning_curve(
            f.records[f.restart],
            pdir / "learning_curve.png",
            f"{cfg.method} {f.patient}{run} (restart {f.restart})",
            MIN_BG_SELECT,
            selected_epoch=f.record["epoch"],
            pid_risk=float(np.median(results["pid"][1]["risk"])) if "pid" in results else None,
        )
        chosen = {
            "restart": f.restart,
            "epoch": f.record["epoch"],
            "rule": f.rule,
            "safe": f.screen is None or f.screen["safe"],
            "screen": f.screen,
        }
        atomic_write_json(
            self.folder.selection(f.patient),
            chosen
            | {
                "checkpoint": str(f.checkpoint),
                "record": f.record,
                "compared": selection.comparison(f.records[f.restart]),
            },
        )
        write_test_results(
            cfg,
            f.patient,
            results,
            pdir,
            f.checkpoint,
            f.record,
            f.seed_base,  # summary.json last
            selection=chosen,
        )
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
    screen: dict | None = None  #: the safety screen (selection.Screening.to_dict), where run


@dataclass(frozen=True)
class RayOptions:
    """How a training job runs on Ray: none of it defines the job (job.json does not keep it,
    and a resume may change any of it).

    Args:
        address: None for an embedded local Ray, ``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``
            to join a cluster.
        dashboard: the embedded Ray's dashboard.
        reconnect_minutes: how long a joined cluster with no CPU yet is waited for (minutes;
            :func:`connect`); a supervised launcher also waits this long for a lost cluster.
        evaluators: evaluator actors (None: from the cluster's CPUs, :func:`plan_actors`).
        parallel_groups: run groups at once (None: what fits).
        learner_threads: torch threads of each group's learner (None: its whole cores).
        gpus_per_group: the GPU share of each group's learner with a CUDA device.
        max_recoveries: rebuilds of a group's dead learner before the group fails.
        stall_s: seconds without an answer of a group's actors before it is rebuilt.
        wait_s: seconds a rebuilt group waits for a node that can host its learner.
    """

    address: str | None = None
    dashboard: bool = True
    reconnect_minutes: float = 0.0
    evaluators: int | None = None
    parallel_groups: int | None = None
    learner_threads: int | None = None
    gpus_per_group: float = 1.0
    max_recoveries: int = 3
    stall_s: float = 120.0
    wait_s: float = 300.0


def train(
    request: TrainRequest,
    out: Path,
    ray_options: RayOptions | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    logger: str = "tensorboard",
    trust_checkpoint: bool = False,
    refill_lost_buffer: bool = False,
) -> JobResult:
    """Run a training job: check the request (and, with ``resume``, that ``out`` holds the
    same job), start or join Ray (``ray_options``: :class:`RayOptions`, default: an embedded
    local Ray with its defaults), plan the actors, write job.json, train every group, select
    and test each patient, write the job's report. The one entry point of ``launch.py train`` and ``run`` and of the paper runner's training
    stages. Raises :class:`JobError` on a job that cannot start; Ctrl-C (KeyboardInterrupt)
    leaves the state of the last epoch to resume from. ``progress``: a progress bar (else one
    line per epoch where the output is no terminal); ``logger``: every run's experiment logger
    (glucorl.loggers); ``trust_checkpoint``: read an RL-Trans source checkpoint that holds
    more than tensors and plain data with the full pickle
    (:func:`glucorl.agents.checkpoints.load`'s ``trust``); ``refill_lost_buffer``: resume a
    folder whose replay-buffer shards are gone (moved to another machine without them) by
    refilling the buffers by collection (:meth:`workers.run.GroupDriver._drop_lost_shards`)."""
    import ray
    import torch

    loggers.check(logger)
    folder = JobFolder(out)
    saved = folder.saved() if resume else None
    if saved is None and folder.job.exists():
        raise JobError(
            f"{out} already holds a training job: resume it with --resume {out}, or choose another --out"
        )
    source = (
        checkpoints.load(request.source_checkpoint, trust=trust_checkpoint)
        if request.source_checkpoint
        else None
    )
    spec = request.spec(source)
    cfg = spec.config
    opts = ray_options or RayOptions()
    if cfg.device.startswith("cuda") and opts.address is None:  # a cluster's GPUs are its own
        if not torch.cuda.is_available():
            raise JobError(f"--device {cfg.device}: no CUDA device is available")
        if int(cfg.device.partition(":")[2] or 0) >= torch.cuda.device_count():
            raise JobError(
                f"--device {cfg.device}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    if source is not None:  # refuse a bad source before anything starts
        checkpoints.check_source(source, cfg)
    record = job_record(request, cfg)
    if saved is not None:
        check_resume({k: saved.get(k) for k in record}, record)
    with launcher_lock(folder.path):
        if saved is None and folder.job.exists():  # another launcher made it meanwhile
            raise JobError(f"{out} already holds a training job: resume it with --resume {out}")
        started_ray = not ray.is_initialized()
        info = connect(opts.address, dashboard=opts.dashboard, wait_for_cpus_s=opts.reconnect_minutes * 60)
        try:
            p = plan_actors(
                info["cpus"],
                collectors=request.collectors,
                evaluators=opts.evaluators,
                groups=len(spec.groups()),
                parallel_groups=opts.parallel_groups,
                learner_threads=opts.learner_threads,
                learner_gpus=opts.gpus_per_group if cfg.device.startswith("cuda") else 0.0,
                max_recoveries=opts.max_recoveries,
                node_cpus=info.get("node_cpus"),
                stall_s=opts.stall_s,
                wait_s=opts.wait_s,
            )
            if saved is None:
                atomic_write_json(folder.job, record)
            print(describe(info, p), flush=True)
            with sigterm_as_interrupt():
                return Job(
                    spec,
                    folder.path,
                    p,
                    progress=progress,
                    logger=logger,
                    cpus=info["cpus"],
                    source=source,
                    refill_lost_buffer=refill_lost_buffer,
                ).run()
        finally:
            if started_ray and ray.is_initialized():
                ray.shutdown()


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (``docker stop``, a scheduler ending the job) as Ctrl-C: the job stops at once
    and its launcher says how to resume. Installed once Ray runs, because Ray's core worker
    puts its own SIGTERM handler in place when it starts (it ends the process at once, with a
    stack dump and no word on resuming). In the main thread only (a signal's rule)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def result_lines(result: JobResult) -> list[str]:
    """What a finished job prints: each patient's median test risk beside the baselines, the
    actors' restarts, where the results are."""
    lines = []
    unsafe = result.summary.get("unsafe", [])
    for patient, methods in result.summary.get("patients", {}).items():
        cells = ", ".join(
            f"{m} {v['risk_median']:.2f} ({v['fail_rate']:.1f}% fail)" for m, v in methods.items()
        )
        mark = " UNSAFE (no checkpoint passed the safety screen)" if patient in unsafe else ""
        lines.append(f"{patient}:{mark} median test risk {cells}")
    if result.collector_restarts or result.evaluator_restarts or result.recoveries:
        lines.append(
            f"actor restarts: {result.collector_restarts} collector, {result.evaluator_restarts} "
            f"evaluator; learner recoveries: {result.recoveries}"
        )
    lines.append(f"wrote {result.out} (report.md, summary.json; per patient and run below it)")
    return lines


def describe(info: dict[str, Any], p: ActorPlan) -> str:
    dash = info.get("dashboard")
    if dash and not dash.startswith("http"):
        dash = "http://" + dash
    text = [
        f"Ray: {info['cpus']:g} CPUs, {info['gpus']:g} GPUs; {p.collectors} collectors per group, "
        f"{p.evaluators} evaluators, {p.parallel_groups} group(s) at once, "
        f"learner: {p.resources.learner_threads} torch thread(s), {p.resources.learner_cpus:.3g} CPU; "
        f"{p.resources.collector_cpus:.2g} CPU per collector, {p.evaluator_cpus:.2g} per evaluator"
    ]
    if dash:
        text.append(f"Ray dashboard: {dash}")
    if info.get("token_auth"):
        text.append(
            "Ray token authentication is on: `ray get-auth-token` prints the token "
            "(the dashboard and `ray` commands ask for it)"
        )
    return "\n".join(text)
