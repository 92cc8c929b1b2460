"""``launch.py paper``: the paper's experiments as one resumable job on Ray.

The plan (``glucorl.experiments.plan``) runs stage by stage, in order of dependency. Layout:

    DIR/paper.json            request, plan, and each stage's status (atomic, after every stage)
    DIR/baselines/            rollouts.csv, items.json            (written as a set)
    DIR/train-METHOD/         a ``launch.py train`` job folder    (resumable on its own)
    DIR/test-METHOD/          rollouts.csv, items.json            (written as a set)
    DIR/report/               report.md, report.html, tables.json, figures/*.png

A train stage is a training job (``workers.job.train``, what ``launch.py train`` runs) in this
process on the job's Ray, resumed where its folder already holds one. A baselines or test stage sends its evaluations to Ray as
tasks (one CPU each) and writes its folder into a temporary sibling renamed into place.
A stage that fails is retried once; if it fails again it is recorded (with its error) and
the stages that depend on it are skipped; the others go on. ``--resume`` continues at the
first unfinished stage (a failed one gets its two tries again).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any

from glucorl import experiments as ex
from glucorl import patients as patient_table
from glucorl.io import atomic_write_json, disk_full
from glucorl.jobs import (
    ClusterUnreachable,
    JobFolder,
    RunFolder,
    TrainRequest,
    launcher_lock,
)
from workers.cluster import cluster_reachable

if TYPE_CHECKING:
    from glucorl.calibration import Calibration

PAPER_FORMAT = "glucorl-paper-1"
ATTEMPTS = 2


class PaperError(RuntimeError):
    """A bad request or folder (printed as one ``error:`` line)."""


def selected_checkpoint(stage_dir: Path, patient: str) -> Path:
    """The checkpoint a train stage selected for ``patient`` (its selection.json)."""
    f = JobFolder(stage_dir).selection(patient)
    if not f.exists():
        raise PaperError(f"{f} is missing: the source's training has no selected model")
    return Path(json.loads(f.read_text())["checkpoint"])


def restart_pick(cfg, run: RunFolder, patient: str, restart: int) -> tuple[dict, bool]:
    """(epoch record, safe) a restart's run is tested with: protocol §6's rule (the authors'
    fallback where no epoch passes it), through the safety screen where ``cfg`` has one
    (screened here, in this process, the figures kept in the run's screens.json)."""
    from glucorl.agents import selection

    recs = run.records()
    if not recs:
        raise PaperError(f"{run.epochs} is missing or empty")
    if not cfg.screen_rollouts:
        return selection.select([recs])[1], True
    sc = screen_run(cfg, run, patient, restart)
    return sc.pick()[1], sc.safe


def screen_run(cfg, run: RunFolder, patient: str, base: int):
    """The safety screen (``cfg.screen_rollouts`` × ``cfg.screen_days``) of one run's
    candidates, decided: the figures kept in its screens.json are taken, the rest screened here
    (seed base ``base``) and kept there."""
    from glucorl.agents import evaluate, selection

    sc = selection.Screening([run.records()], cfg.screen_rollouts, cfg.screen_days)
    sc.add_known({(0, e): f for e, f in run.screened(sc.rollouts, sc.days).items()})
    if not sc.done:
        evaluate.screen_to_the_end(sc, cfg, patient, [base], lambda _, e: run.checkpoint(e))
        run.add_screened(sc.rollouts, sc.days, {e: f for (_, e), f in sc.figures().items()})
    return sc


def items_of_test_stage(stage: ex.Stage, out: Path, cfg) -> list[ex.Item]:
    """What a test stage evaluates: every restart's selected epoch (:func:`restart_pick`),
    plus the study's extra checkpoints."""
    from glucorl.agents import selection

    train = JobFolder(out / stage.name.replace("test-", "train-", 1))
    items = []
    for p in stage.patients:
        for r in range(stage.restarts):
            run = train.run(p, r)
            recs = run.records()
            sel, safe = restart_pick(cfg, run, p, r)
            ck = lambda e: str(run.checkpoint(e))  # noqa: E731
            items.append(
                ex.Item(stage.method, p, r, r, checkpoint=ck(sel["epoch"]), epoch=sel["epoch"], safe=safe)
            )
            if stage.study in ("selection", "restarts") and p in _study_patients(stage):
                last = recs[-1]
                low = min(recs, key=lambda x: x["val_risk"])
                # the rule the stage did not test: with the screen where it had none, and without
                other = (
                    dataclasses.replace(cfg, screen_rollouts=0)
                    if cfg.screen_rollouts
                    else dataclasses.replace(
                        cfg, screen_rollouts=selection.STUDY_SCREEN[0], screen_days=selection.STUDY_SCREEN[1]
                    )
                )
                alt, alt_safe = restart_pick(other, run, p, r)
                items += [
                    ex.Item(
                        f"{stage.method}@last", p, r, r, checkpoint=ck(last["epoch"]), epoch=last["epoch"]
                    ),
                    ex.Item(
                        f"{stage.method}@lowest-risk",
                        p,
                        r,
                        r,
                        checkpoint=ck(low["epoch"]),
                        epoch=low["epoch"],
                    ),
                    ex.Item(
                        f"{stage.method}@{'rule' if cfg.screen_rollouts else 'screened'}",
                        p,
                        r,
                        r,
                        checkpoint=ck(alt["epoch"]),
                        epoch=alt["epoch"],
                        safe=alt_safe,
                    ),
                ]
            if stage.study == "transfer":
                src = selected_checkpoint(out / stage.source_stage, stage.source)
                items.append(ex.Item(f"{stage.method}@0", p, r, r, checkpoint=str(src), epoch=0))
            if stage.study == "meals":
                items.append(ex.Item("pid", p, r, r, baseline="pid"))
    return items


def _study_patients(stage: ex.Stage) -> tuple[str, ...]:
    chosen = tuple(p for p in ex.RESTARTS_STUDY if p in stage.patients)
    return chosen or stage.patients[:1]


def baseline_items(stage: ex.Stage) -> list[ex.Item]:
    return [
        ex.Item(b, p, r, r, baseline=b)
        for b in ex.BASELINES
        for p in stage.patients
        for r in range(stage.restarts)
    ]


def _evaluate(items: list[ex.Item], cfg, weights, rollouts: int, days: float):
    """A Ray task: one group of items in one simulator batch; per-rollout metrics come back."""
    import torch

    torch.set_num_threads(1)
    return ex.evaluate_items(items, cfg, weights, rollouts, days)


class PaperJob:
    def __init__(
        self,
        scale: ex.Scale,
        out: Path,
        patients: list[str] | None,
        restarts: int | None,
        *,
        updates: int | None = None,
        refill_lost_buffer: bool = False,
        address: str | None = None,
        quiet: bool = False,
        dashboard: bool = True,
        logger: str = "tensorboard",
        cohort: str = "",
        reconnect_minutes: float = 0.0,
    ):
        self.scale, self.out, self.quiet, self.dashboard = scale, out, quiet, dashboard
        self.cohort = cohort  #: the patients file's CSV text ("": the 30 only)
        #: a training stage whose replay shards are gone refills them by collection (workers.job.train)
        self.refill_lost_buffer = refill_lost_buffer
        self.logger = logger
        self.address = address
        self.reconnect_minutes = reconnect_minutes  #: a joined cluster with no CPU: waited for
        self.patients = list(patients or scale.patients)
        self.restarts = restarts or scale.restarts
        self.stages = ex.plan(scale, self.patients, self.restarts, patient_table.table(cohort))
        self.request = {"scale": scale.name, "patients": self.patients, "restarts": self.restarts}
        if updates:  # the budget of ``scale.with_updates`` (a folder without it: the scale's own)
            self.request["updates"] = updates
        if cohort:
            self.request["cohort"] = cohort

    # ------------------------------------------------------------------ status file
    def _load(self) -> dict[str, Any]:
        f = self.out / "paper.json"
        if not f.exists():
            return {
                "format": PAPER_FORMAT,
                "request": self.request,
                "plan": [s.to_dict() for s in self.stages],
                "stages": {},
            }
        try:
            saved = json.loads(f.read_text())
        except json.JSONDecodeError:
            raise PaperError(f"{f} is corrupt") from None
        if saved.get("format") != PAPER_FORMAT:
            raise PaperError(f"{f}: not a glucorl paper job")
        if saved["request"] != self.request:
            raise PaperError(
                f"{self.out} holds another paper job ({saved['request']}); asked: {self.request}"
            )
        return saved

    def _save(self) -> None:
        atomic_write_json(self.out / "paper.json", self.state)

    def _save_if_room(self) -> None:
        """paper.json when the disk has room for it (else the last one written stays)."""
        try:
            self._save()
        except OSError as exc:
            if not disk_full(exc):
                raise

    def _log(self, text: str) -> None:
        if not self.quiet:
            print(text, flush=True)

    # ------------------------------------------------------------------ the job
    def run(self) -> int:
        """Every stage not done yet, in order, under the folder's launcher lock (a second
        launcher on the folder is refused: ``glucorl.jobs.JobError``)."""
        self.state = self._load()  # a folder of another job is refused before anything starts
        with launcher_lock(self.out):
            return self._run()

    def _run(self) -> int:
        import ray

        from workers import job as jobs

        started = not ray.is_initialized()
        try:
            print(
                jobs.describe(
                    jobs.connect(
                        self.address, dashboard=self.dashboard, wait_for_cpus_s=self.reconnect_minutes * 60
                    ),
                    jobs.plan_actors(
                        ray.cluster_resources()["CPU"], collectors=None, evaluators=None, groups=1
                    ),
                ),
                flush=True,
            )
        except jobs.JobError as exc:
            raise PaperError(str(exc)) from None
        self.out.mkdir(parents=True, exist_ok=True)
        if "estimate" not in self.state:  # the dry run's figures, kept beside the hours spent
            cpus = float(ray.cluster_resources().get("CPU", 1))
            self.state["estimate"] = {
                "cpus": cpus,
                "rates": "reference",
                "seconds": ex.stage_seconds(self.stages, self.scale, cpus),
            }
        self._save()
        ran = False
        try:
            with jobs.sigterm_as_interrupt():  # `docker stop`: as Ctrl-C
                for stage in self.stages:
                    st = self.state["stages"].get(stage.name, {})
                    # the report is made again whenever a stage before it ran in this launch
                    if st.get("status") == "done" and not (stage.kind == "report" and ran):
                        continue
                    ran = True
                    failed = [
                        d for d in stage.deps if self.state["stages"].get(d, {}).get("status") != "done"
                    ]
                    if failed and stage.kind != "report":
                        self.state["stages"][stage.name] = {
                            "status": "skipped",
                            "reason": f"depends on {', '.join(failed)}",
                        }
                        self._save()
                        continue
                    self._run_stage(stage)
        finally:
            if started and ray.is_initialized():
                ray.shutdown()
        bad = [n for n, s in self.state["stages"].items() if s.get("status") != "done"]
        if bad:
            print(
                f"stages not done: {', '.join(bad)} (paper.json has the reasons); "
                f"after a fix: launch.py paper --resume {self.out}",
                file=sys.stderr,
            )
            return 1
        self._log(f"wrote {self.out}/report/report.md and report.html")
        return 0

    def _run_stage(self, stage: ex.Stage) -> None:
        # every launch gives an unfinished stage ATTEMPTS tries; a kill is not a failure
        st = self.state["stages"].setdefault(stage.name, {})
        st.setdefault("attempts", 0)
        failures = 0
        while failures < ATTEMPTS:
            st["attempts"] += 1
            st["status"] = "running"
            self._save()
            self._log(f"== {stage.name} ({stage.kind}; attempt {st['attempts']})")
            t0 = time.monotonic()
            try:
                try:
                    getattr(self, f"_stage_{stage.kind}")(stage)
                finally:  # every attempt's hours, interrupted and failed ones too (over launches)
                    st["wall_seconds"] = st.get("wall_seconds", 0.0) + time.monotonic() - t0
            except KeyboardInterrupt:
                st["status"] = "interrupted"
                self._save()
                raise
            except Exception as exc:  # recorded, retried, then the job goes on without it
                if disk_full(exc):  # no stage can go on: stop the job, its state kept
                    st["status"] = "interrupted"
                    self._save_if_room()
                    raise
                if not cluster_reachable(self.address):  # its cluster went away: no stage's fault
                    st["status"] = "interrupted"
                    self._save()
                    raise ClusterUnreachable(
                        f"lost the Ray cluster at {self.address} during "
                        f"{stage.name} ({type(exc).__name__}: {exc})"
                    ) from exc
                st["status"], st["error"] = "failed", f"{type(exc).__name__}: {exc}"
                st["traceback"] = traceback.format_exc(limit=8)
                self._log(f"   {stage.name} failed: {st['error']}")
                self._save()
                failures += 1
                continue
            st["status"], st["seconds"] = "done", time.monotonic() - t0
            st.pop("error", None)
            st.pop("traceback", None)
            self._save()
            return

    # ------------------------------------------------------------------ stages
    def _stage_train(self, stage: ex.Stage) -> None:
        from workers.job import RayOptions, result_lines, train

        folder = JobFolder(self.out / stage.name)
        if folder.job.exists():
            request = TrainRequest.from_dict(folder.saved()["request"])
        else:
            source = stage.source and str(selected_checkpoint(self.out / stage.source_stage, stage.source))
            request = TrainRequest(
                stage.method,
                stage.patients,
                preset=self.scale.preset,
                restarts=stage.restarts,
                settings=stage.overrides,
                source_checkpoint=source or None,
                cohort=self.cohort,
                collectors=self.scale.collectors,
            )
        result = train(
            request,
            folder.path,
            RayOptions(address=self.address, dashboard=False),
            resume=folder.job.exists(),
            progress=not self.quiet,
            logger=self.logger,
            refill_lost_buffer=self.refill_lost_buffer,
        )
        for line in result_lines(result):
            self._log(line)
        if result.failed:
            raise RuntimeError("; ".join(result.failed))

    def _stage_baselines(self, stage: ex.Stage) -> None:
        self._evaluate_stage(stage, baseline_items(stage), self._config(stage))

    def _stage_test(self, stage: ex.Stage) -> None:
        cfg = self._config(stage)
        self._evaluate_stage(stage, items_of_test_stage(stage, self.out, cfg), cfg)

    def _config(self, stage: ex.Stage):
        """The stage's config (:func:`glucorl.experiments.stage_config`), its simulator carrying
        the patients file of the job if it has one."""
        cfg = ex.stage_config(stage, self.scale)
        if not self.cohort:
            return cfg
        return dataclasses.replace(
            cfg, env=dataclasses.replace(cfg.env, sim=dataclasses.replace(cfg.env.sim, cohort=self.cohort))
        )

    def _evaluate_stage(self, stage: ex.Stage, items: list[ex.Item], cfg) -> None:
        import ray

        from glucorl.agents import checkpoints
        from glucorl.evaluation import ROLLOUT_COLUMNS, metric_cells
        from glucorl.io import atomic_write_csv, folder_as_a_set

        task = ray.remote(_evaluate).options(num_cpus=1, max_retries=2)
        n = cfg.test_rollouts
        pending = []
        for group in ex.group_items(items):
            ck = group[0].checkpoint
            w = None if ck is None else checkpoints.stacked_weights([checkpoints.load(ck)], cfg)
            pending.append((group, task.remote(group, cfg, w, n, cfg.test_days)))
        rows = []
        for group, ref in pending:
            for it, m in zip(group, ray.get(ref)):
                rows += [
                    [
                        it.label,
                        it.patient,
                        it.restart,
                        ex.seed_pools.seed_for_test(it.base, k),
                        "" if it.epoch is None else it.epoch,
                        *metric_cells(m, k),
                    ]
                    for k in range(n)
                ]
        with folder_as_a_set(self.out / stage.name) as tmp:
            atomic_write_csv(
                tmp / "rollouts.csv", ["label", "patient", "restart", "seed", "epoch", *ROLLOUT_COLUMNS], rows
            )
            atomic_write_json(
                tmp / "items.json",
                {
                    "stage": stage.to_dict(),
                    "rollouts": cfg.test_rollouts,
                    "days": cfg.test_days,
                    "items": [vars(i) for i in items],
                },
            )

    def _stage_report(self, stage: ex.Stage) -> None:
        from glucorl import report

        report.write(self.out, self.scale, self.stages, self.state)


def _cell(value: float, scale: float = 1.0) -> str:
    """A rate for the dry run's table: 3 significant digits, ``-`` where it is unused."""
    return f"{value / scale:.3g}" if value else "-"


def dry_run(
    scale: ex.Scale,
    patients: list[str] | None,
    restarts: int | None,
    cpus: float,
    rate: float | None = None,
    measured: Calibration | None = None,
    table: patient_table.PatientTable | None = None,
) -> str:
    """The plan as text: per stage its runs and rollout-days, and for each set of rates the
    learner's agent-updates/s, the evaluations' patient-minutes/s of one process, updates per
    run (its budget's, or with ``*`` what its wall-minutes cap allows) and wall time on
    ``cpus`` CPUs (glucorl.experiments.estimate). The rates: the
    reference ones (measured once on another machine), every learner at ``rate``
    agent-updates/s where given; beside them the ones ``measured`` on this machine. ``table``:
    the patients named (default simglucose's 30)."""
    stages = ex.plan(scale, patients, restarts, table)
    reference = {s.name: ex.reference_rates(s, scale) for s in stages}
    source = (
        "reference rates: measured once, December 2026, on this project's 2-core development "
        "machine by the benches glucorl/experiments.py names; not this machine's"
    )
    if rate:
        reference = {
            n: dataclasses.replace(r, update_rate=rate) if r.update_rate else r for n, r in reference.items()
        }
        source += f"; every learner at {rate:g} agent-updates/s (--updates-per-s)"
    sets = [("reference rates", reference)]
    lines = [
        f"paper job, scale {scale.name} (preset {scale.preset}), {len(stages)} stages, "
        f"estimated on {cpus:g} CPUs",
        source,
    ]
    if measured is not None:
        sets.append(("measured here", measured.rates))
        lines.append(
            f"measured here: on this machine just now (--calibrate: {measured.seconds:g} s "
            f"per measurement, the learner on {measured.threads} torch thread(s); "
            f"glucorl/calibration.py)"
        )
        lines += [f"  {note}" for note in measured.notes]
    lines += [
        "upd/s: the learner's agent-updates/s; Mpm/s: million patient-minutes/s of one evaluation process",
        "",
    ]
    per_set = f"{'upd/s':>8} {'Mpm/s':>7} {'updates/run':>12} {'hours':>9}"
    lines += [
        " " * 66 + "  ".join(f"{'-- ' + label + ' --':^39}" for label, _ in sets),
        f"{'stage':<26} {'kind':<9} {'patients':>8} {'runs':>5} {'rollout-days':>12}  "
        + "  ".join(per_set for _ in sets),
    ]
    totals = [0.0] * len(sets)
    capped = False
    for s in stages:
        cells = []
        for i, (_, rates) in enumerate(sets):
            r = rates[s.name]
            e = ex.estimate(s, scale, cpus, r)
            totals[i] += e["seconds"]
            capped |= bool(e.get("capped"))
            mark = "*" if e.get("capped") else " "
            cells.append(
                f"{_cell(r.update_rate):>8} {_cell(r.sim, 1e6):>7} {e['updates_per_run']:>11,.0f}{mark} "
                f"{e['seconds'] / 3600:>9,.2f}"
            )
        lines.append(
            f"{s.name:<26} {s.kind:<9} {len(s.patients):>8} {e['runs']:>5} "  # rate-free
            f"{e['rollout_days']:>12,.0f}  " + "  ".join(cells)
        )
    hours = ", ".join(f"{t / 3600:,.1f} hours ({label})" for t, (label, _) in zip(totals, sets))
    lines += ["", f"total: {hours}; one stage after another, one learner per stage"]
    if capped:
        lines.append(
            "*: the stage's wall-minutes cap ends it before its budget of updates at these "
            "rates; the updates are those the cap allows"
        )
    if not rate:
        lines.append(
            "a GPU learner is not among these rates: give --updates-per-s "
            "(bench/learner_throughput.py --device cuda)"
        )
    for s in ex.skipped_studies(scale, list(patients or scale.patients)):
        lines.append(f"skipped: {s}")
    return "\n".join(lines)
