"""A training job without Ray: what was asked (:class:`TrainRequest`), what it resolves to
(:class:`JobSpec`: the config and the runs), where everything of it lives on disk
(:class:`JobFolder`), the check that a resume asks for the same job.
``workers.job.train`` runs one; ``glucorl.cli`` and the paper runner (``workers.paper``) build
the request; its report is :func:`glucorl.report.write_job_report`'s.

Layout of a job folder (``--out``), spelled only here:

    job.json                       what was asked (request, config); a resume must ask the same
    groups/gNNN/                   group.json (its runs), state/ (state.pt, buffer shards)
    PATIENT/restart_R/             one folder per run: config.json, checkpoints/epoch_EEEE.pt,
                                   epochs.json, tensorboard/, learning_curve.png
    PATIENT/                       selection.json, summary.json, rollouts.csv, table.md,
                                   risk_by_patient.png, one_day.png, agp.png (its test days by
                                   time of day), learning_curve.png (the selected run)
    summary.json, report.md        every patient, the method beside PID and BB; with two or more
    risk_by_patient.png,           patients the Table-1 layout and its figures: risk per patient
    time_in_range.png              by age group, the time-in-range bars

PATIENT is the patient's name without ``#`` (``adult001``); rl-pop's one run is
``population/restart_R/``, its test patients ``PATIENT/``.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from glucorl.io import atomic_write_json

if TYPE_CHECKING:  # the config pulls in torch and TorchRL: a folder's paths need neither
    from glucorl.agents.config import TrainConfig

JOB_FORMAT = "glucorl-job-2"
#: the budgets of a run that a request gives as fields of its own (``TrainConfig`` fields too)
BUDGETS = ("epochs", "updates", "minutes")
METHODS = ("rl-scratch", "rl-trans", "rl-ma", "oracle", "rl-pop")


class JobError(RuntimeError):
    """A job that cannot start or go on (bad request, unreachable cluster, resume mismatch)."""


#: the environment variable that makes a launcher a supervised child (``workers.supervisor``):
#: the resolved job folder whose lock its supervisor holds, so the child takes no lock of it
SUPERVISED = "GLUCORL_SUPERVISED"


class ClusterUnreachable(JobError):
    """The Ray cluster of ``--address`` does not answer (never did, or went away): a launcher
    that outlives its cluster (``workers.supervisor``) waits for it; others stop."""


# ---------------------------------------------------------------------- the folder
def slug(patient: str) -> str:
    """A patient's folder name: ``adult#001`` → ``adult001``."""
    return patient.replace("#", "")


@dataclass(frozen=True)
class RunFolder:
    """One training run's folder (``PATIENT/restart_R``)."""

    path: Path

    @property
    def epochs(self) -> Path:
        """epochs.json: one record per evaluated epoch (validation, updates, wall minutes)."""
        return self.path / "epochs.json"

    @property
    def config(self) -> Path:
        return self.path / "config.json"

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def tensorboard(self) -> Path:
        return self.path / "tensorboard"

    @property
    def learning_curve(self) -> Path:
        return self.path / "learning_curve.png"

    def checkpoint(self, epoch: int) -> Path:
        """The run's policy after ``epoch`` (glucorl-policy-1)."""
        return self.checkpoints / f"epoch_{epoch:04d}.pt"

    @property
    def screens(self) -> Path:
        """screens.json: the safety screen's figures of the run's screened epochs
        (``{"rollouts", "days", "epochs": {EPOCH: figures}}``): a checkpoint is screened once."""
        return self.path / "screens.json"

    def screened(self, rollouts: int, days: float) -> dict[int, dict[str, Any]]:
        """The figures of the epochs screened with this screen's size (others: none)."""
        if not self.screens.exists():
            return {}
        d = json.loads(self.screens.read_text())
        if (d.get("rollouts"), d.get("days")) != (rollouts, days):
            return {}
        return {int(e): f for e, f in d["epochs"].items()}

    def add_screened(self, rollouts: int, days: float, figures: dict[int, dict[str, Any]]) -> None:
        """Keep the screen's figures of more epochs (screens.json, written atomically)."""
        known = self.screened(rollouts, days) | figures
        atomic_write_json(
            self.screens,
            {"rollouts": rollouts, "days": days, "epochs": {str(e): f for e, f in sorted(known.items())}},
        )

    def records(self) -> list[dict[str, Any]]:
        """The run's epoch records ([] before its first); :class:`JobError` naming the file if
        it cannot be read (a truncated copy: refused, never read as a shorter run)."""
        if not self.epochs.exists():
            return []
        try:
            records = json.loads(self.epochs.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise JobError(
                f"{self.epochs} is unreadable ({type(exc).__name__}: truncated or not "
                f"JSON): restore it, the job cannot go on without its records"
            ) from None
        if not isinstance(records, list) or not all(isinstance(r, dict) and "epoch" in r for r in records):
            raise JobError(f"{self.epochs} is not a list of epoch records")
        return records


@dataclass(frozen=True)
class GroupFolder:
    """One run group's folder (``groups/gNNN``): its runs and the stacked learner's state."""

    path: Path

    @property
    def runs(self) -> Path:
        """group.json: the group's (patient, restart) runs and config."""
        return self.path / "group.json"

    @property
    def state_dir(self) -> Path:
        """state/: state.pt and the buffer shards (``buffer_XXXX.pt``)."""
        return self.path / "state"

    @property
    def state(self) -> Path:
        """state.pt: the stacked learner, counters, seed cursors, pending records."""
        return self.state_dir / "state.pt"

    def shard(self, i: int) -> Path:
        """Buffer shard i: the transitions [n, K] of one epoch."""
        return self.state_dir / f"buffer_{i:04d}.pt"


@dataclass(frozen=True)
class JobFolder:
    """A training job's folder: every path of it (see the module's layout)."""

    path: Path

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))

    @property
    def job(self) -> Path:
        """job.json: the request and the config."""
        return self.path / "job.json"

    @property
    def summary(self) -> Path:
        return self.path / "summary.json"

    @property
    def report(self) -> Path:
        return self.path / "report.md"

    def group(self, g: int) -> GroupFolder:
        return GroupFolder(self.path / "groups" / f"g{g:03d}")

    def run(self, patient: str, restart: int) -> RunFolder:
        return RunFolder(self.path / slug(patient) / f"restart_{restart}")

    def patient(self, patient: str) -> Path:
        """A test patient's folder: selection.json, summary.json, rollouts.csv, ..."""
        return self.path / slug(patient)

    def selection(self, patient: str) -> Path:
        """selection.json: the restart and epoch the rule picked for ``patient``."""
        return self.patient(patient) / "selection.json"

    def patient_summary(self, patient: str) -> Path:
        """summary.json of ``patient``'s test (written last: the patient is done)."""
        return self.patient(patient) / "summary.json"

    def patient_summaries(self) -> list[Path]:
        return sorted(self.path.glob("*/summary.json"))

    def run_records(self) -> list[Path]:
        """Every run's epochs.json."""
        return sorted(self.path.glob("*/restart_*/epochs.json"))

    def saved(self) -> dict[str, Any]:
        """job.json's content (a ``--resume``)."""
        if not self.job.exists():
            raise JobError(f"--resume {str(self.path)!r}: no job.json there (not a glucorl training folder)")
        try:
            return json.loads(self.job.read_text())
        except json.JSONDecodeError:
            raise JobError(f"{self.job} is corrupt") from None


#: the file of a job (or paper job) folder that its launcher holds locked while it runs
LOCK_FILE = ".launcher.lock"


@contextmanager
def launcher_lock(folder: Path) -> Iterator[None]:
    """One launcher per job folder: an advisory lock (``flock``) on ``FOLDER/.launcher.lock``,
    held while the job runs. The kernel drops it when its holder ends, however it ends (a
    kill, a lost machine's process gone), so a dead holder never blocks a ``--resume``. A
    second launcher on the folder (another terminal, a second ``compose run``) is refused with
    one line naming the holder: :class:`JobError`. A supervised launcher's child
    (:data:`SUPERVISED`) runs under its supervisor's lock."""
    folder = Path(folder)
    if os.environ.get(SUPERVISED) == str(folder.resolve()):  # the supervisor holds it for us
        yield
        return
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    f = open(folder / LOCK_FILE, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "a process that has not written its name yet"
        f.close()
        raise JobError(
            f"{folder} is in use by another launcher ({holder}): let it finish or stop "
            f"it (its state is kept), then --resume"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    f.flush()
    try:
        yield
    finally:
        f.truncate(0)
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
        if created and os.listdir(folder) == [LOCK_FILE]:  # the job never started: as it was
            (folder / LOCK_FILE).unlink(missing_ok=True)
            folder.rmdir()


# ---------------------------------------------------------------------- the request
@dataclass(frozen=True)
class TrainRequest:
    """What a training job is asked to do: the fields of job.json's ``request`` (a resume must
    ask the same). ``patients``: one run per patient and restart (rl-pop: its test patients,
    and ``train_patients`` the patients its one policy trains on); ``settings``: config
    overrides by dotted key (``utd``, ``env.reward_scale``, ...); ``epochs``/``updates``/
    ``minutes``: budget overrides per run (updates: the learner's per run; minutes of wall
    time; a budget given here and in ``settings`` too is refused), see
    :class:`~glucorl.agents.budget.Budget`; ``collectors`` per group and
    ``group_size`` (runs per stacked learner): None for the cluster's defaults; ``cohort``:
    the CSV text of the patients file whose patients it names ("": simglucose's 30 only),
    kept in job.json and every config so workers, resumes and checkpoints know them."""

    method: str
    patients: tuple[str, ...]
    preset: str = "laptop"
    restarts: int = 1
    epochs: int | None = None
    minutes: float | None = None
    updates: int | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)
    source_checkpoint: str | None = None
    collectors: int | None = None
    device: str = "cpu"
    group_size: int | None = None
    train_patients: tuple[str, ...] | None = None
    cohort: str = ""

    def __post_init__(self):
        from glucorl import patients as patient_table

        if self.method not in METHODS:
            raise JobError(f"unknown method {self.method!r}; valid: {', '.join(METHODS)}")
        object.__setattr__(self, "patients", tuple(self.patients))
        object.__setattr__(self, "settings", dict(self.settings))
        if self.train_patients is not None:
            object.__setattr__(self, "train_patients", tuple(self.train_patients))
        if not self.patients:
            raise JobError("a training job needs at least one patient")
        # UnknownPatientError (a ValueError) names the valid ones
        patient_table.table(self.cohort, "the job's patients file").rows(
            self.patients + (self.train_patients or ())
        )
        if self.method == "rl-pop" and not self.train_patients:
            raise JobError("rl-pop trains one policy on train_patients: none given")
        if self.method != "rl-pop" and self.train_patients:
            raise JobError("train_patients: only rl-pop trains on one set of patients and tests on another")
        for k in ("restarts", "epochs", "updates", "collectors", "group_size"):
            v = getattr(self, k)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise JobError(f"{k}: {v!r} is not an integer >= 1")
        if self.minutes is not None and not self.minutes > 0:
            raise JobError(f"minutes: {self.minutes!r} is not > 0")
        twice = [k for k in BUDGETS if getattr(self, k) is not None and k in self.settings]
        if twice:
            raise JobError(
                f"{', '.join(twice)}: a budget given twice (as --{twice[0]} and in --set "
                f"{twice[0]}=...); give it once"
            )

    def to_dict(self) -> dict[str, Any]:
        """job.json's ``request`` (lists for tuples, as JSON has them)."""
        d = dataclasses.asdict(self)
        d["patients"] = list(self.patients)
        d["train_patients"] = list(self.train_patients) if self.train_patients else None
        if not self.cohort:
            del d["cohort"]  # job.json as it was before patients files
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainRequest:
        """A saved request (job.json); an unknown key is refused."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise JobError(
                f"unknown request field(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}"
            )
        return cls(**d)

    def config(self, source: dict | None = None) -> TrainConfig:
        """The training config: the preset's for the method, the settings, the budget
        overrides, rl-pop's training patients; fine-tuning a population policy (``source``
        with an env context) reads the context too."""
        from glucorl.agents.config import make_config

        overrides = dict(self.settings)
        overrides["device"] = self.device
        for k in BUDGETS:
            if getattr(self, k) is not None:
                overrides[k] = getattr(self, k)
        if self.train_patients:
            overrides["patients"] = tuple(self.train_patients)
        if self.cohort:
            overrides["env.sim.cohort"] = self.cohort
        if source is not None and "env.context" not in overrides and (source.get("env") or {}).get("context"):
            overrides["env.context"] = True
        return make_config(self.preset, self.method, **overrides)

    def spec(self, source: dict | None = None) -> JobSpec:
        """The job this asks for (``source``: the loaded source checkpoint of rl-trans; the
        settings are checked first, then that rl-trans, and only it, has a source)."""
        cfg = self.config(source)
        if self.method == "rl-trans" and not self.source_checkpoint:
            raise JobError("rl-trans fine-tunes a trained model: give --source-checkpoint")
        if self.source_checkpoint and self.method != "rl-trans":
            raise JobError(
                f"--source-checkpoint: only rl-trans starts from a trained model "
                f"({self.method} trains from scratch)"
            )
        return JobSpec(
            cfg, list(self.patients), self.restarts, self.collectors, self.source_checkpoint, self.group_size
        )


@dataclass
class JobSpec:
    """A request resolved: the config and the runs (patients × restarts), in groups."""

    config: TrainConfig
    patients: list[str]
    restarts: int = 1
    collectors: int | None = None
    source_checkpoint: str | None = None
    group_size: int | None = None  #: runs per group (None: every run in one group)

    def run_name(self, patient: str) -> str:
        """The run that a test patient's policy comes from: its own, or rl-pop's population."""
        from glucorl.agents.config import POPULATION

        return POPULATION if self.config.method == "rl-pop" else patient

    def runs(self) -> list[tuple[str, int]]:
        names = dict.fromkeys(self.run_name(p) for p in self.patients)
        return [(p, r) for p in names for r in range(self.restarts)]

    def groups(self) -> list[list[tuple[str, int]]]:
        """The job's runs, in groups of ``group_size``."""
        runs = self.runs()
        size = self.group_size or len(runs)
        return [runs[i : i + size] for i in range(0, len(runs), size)]


# ---------------------------------------------------------------------- resume
def _old_ma_map(env: dict[str, Any]) -> str:
    """The RL-MA map of a saved env without ``ma_map``: RL-MA ran the legacy one; to other
    variants the map means nothing (they count as the default)."""
    from glucorl.envs import LEGACY_MA_MAP

    return LEGACY_MA_MAP if env.get("variant") == "ma" else "authors"


#: settings added since earlier job folders were made, with the value those jobs ran with (or a
#: function of the saved settings beside it that gives it): a folder without them is the same
#: job as one that asks for that value
ADDED_SETTINGS = {
    "config.patients": (),
    "config.env.context": False,
    "request.train_patients": None,
    "request.updates": None,
    "config.env.ma_map": _old_ma_map,
    "config.learn_after": 0,
    "config.val_seeds": "fixed",
    "config.updates": None,
    "config.screen_rollouts": 0,
    "config.screen_days": 2.0,
}


def job_record(request: TrainRequest, config: TrainConfig) -> dict[str, Any]:
    """job.json of a job."""
    return {"format": JOB_FORMAT, "request": request.to_dict(), "config": config.to_dict()}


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
