"""What the commands share: the one error type of the command line (:class:`CliError`), its
parser and ``--help`` formatter, the argument types (devices, counts, numbers, patients, meal
sources, output folders) and the options several commands take (--patients-file, --pid-gains,
--meals/--warmup, --reconnect-minutes, --trust-checkpoint).

Like every module of ``glucorl.cli``, it imports torch, the simulator and the patients only
inside the functions that need them: ``--help`` imports neither.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path


class CliError(Exception):
    """Bad input on the command line; printed as one line."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one-line reason, exit 2
        self.exit(2, f"error: {message}\n")


class HelpFormatter(argparse.HelpFormatter):
    """``--help`` with every option's default (argparse's ArgumentDefaultsHelpFormatter, but
    lists shown as the comma lists the options take, numbers as they are typed (120, not
    120.0), and nothing added where the help text names its default itself (an option whose
    default is not a value to show, e.g. ``--schedule``'s) or there is none: flags, options
    without a default)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            not action.option_strings
            or default is None
            or default is argparse.SUPPRESS
            or action.nargs == 0
            or default == []
            or "default" in text.lower()
        ):
            return text
        if isinstance(default, (list, tuple)):
            shown = ",".join(map(str, default))
        else:
            shown = f"{default:g}" if isinstance(default, float) else str(default)
        return f"{text} (default: {shown.replace('%', '%%')})"


def device_name(text: str) -> str:
    """``--device``: cpu, cuda or cuda:N (whether this machine has it: :func:`check_device`)."""
    kind, colon, index = text.partition(":")
    if text == "cpu" or (kind == "cuda" and (not colon or index.isdigit())):
        return text
    raise argparse.ArgumentTypeError(f"invalid device {text!r}; valid: cpu, cuda or cuda:N")


def check_device(device: str, option: str = "--device") -> None:
    """One line unless torch can use ``device`` on this machine (a CPU-only torch, no GPU, or
    no GPU of that index), as ``train`` checks its learner's device."""
    if not device.startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        why = "this torch is built without CUDA" if torch.version.cuda is None else "torch sees no GPU here"
        raise CliError(f"{option} {device}: no CUDA device is available ({why}); use --device cpu")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise CliError(
            f"{option} {device}: this machine has {torch.cuda.device_count()} CUDA "
            f"device(s), cuda:0 … cuda:{torch.cuda.device_count() - 1}"
        )


def count(text: str) -> int:
    """An integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def positive(kind, zero: str | None = None):
    """A finite number > 0 of ``kind``; with ``zero`` (what 0 means), >= 0."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not ((value > 0 or (zero is not None and value == 0)) and math.isfinite(value)):
            raise argparse.ArgumentTypeError(
                f"{text!r} must be > 0" if zero is None else f"{text!r} must be >= 0 ({zero})"
            )
        return value

    return parse


def meal_source(text: str) -> dict[str, str]:
    """The simulator settings of ``--meals``: a named source, or a meals file (a path ending
    in .csv: its CSV text, checked; docs/patients.md)."""
    from glucorl.simulation.meals import parse_meal_table
    from glucorl.simulation.simulator import parse_meals

    try:
        if text.endswith(".csv"):
            try:
                table = Path(text).read_text()
            except (OSError, UnicodeDecodeError) as exc:
                raise ValueError(
                    f"cannot read meals file {text!r}: {exc.strerror if isinstance(exc, OSError) else exc}"
                ) from None
            parse_meal_table(table, text)
            return {"meals": "file", "meal_table": table}
        parse_meals(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return {"meals": text}


def add_protocol_options(p: argparse.ArgumentParser) -> None:
    from glucorl.simulation.simulator import MEAL_SOURCES

    p.add_argument(
        "--meals",
        type=meal_source,
        metavar="SOURCE",
        help=f"meal schedule: {', '.join(MEAL_SOURCES[:-1])}, or a meals file FILE.csv "
        "(docs/patients.md); predictable:H is the paper's "
        "predictable-meal experiment with a meal-time SD of H hours "
        "(default: the preset's, paper)",
    )
    p.add_argument(
        "--warmup",
        choices=["stored", "simulated"],
        help="start of every rollout: the authors' stored state at t = 1440 min "
        "(stored, the paper preset) or a warm-up day simulated per seed",
    )


#: the command line's patients: the :class:`~glucorl.patients.PatientTable` of its
#: ``--patients-file`` (with ``--pid-gains``' gains), set by ``glucorl.cli._run`` before the
#: options are parsed so its names check like the 30's (the argument types read it); None:
#: simglucose's 30. The library is handed it (``table=``), never reads it.
PATIENTS = None


def set_patients(table) -> None:
    """Set the command line's patients (:data:`PATIENTS`; None: simglucose's 30)."""
    global PATIENTS
    PATIENTS = table


def patients_table():
    """The command line's patients (:data:`PATIENTS`, else simglucose's 30), a
    :class:`~glucorl.patients.PatientTable`."""
    from glucorl import patients as patient_table

    return PATIENTS or patient_table.table()


def patient_names(text: str) -> list[str]:
    from glucorl import patients as patient_table

    try:
        return patients_table().resolve(text)
    except patient_table.UnknownPatientError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def output_dir(path: str) -> Path:
    """Check before a long job that ``path`` can be created/written (nothing is created yet)."""
    out = Path(path)
    probe = out if out.exists() else next((p for p in out.absolute().parents if p.exists()), Path("/"))
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {path!r} exists and is not a folder")
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise CliError(f"output folder {path!r} is not writable")
    return out


def results_dir(path: str) -> Path:
    """``output_dir`` for a folder written as one result set (it replaces the folder)."""
    from glucorl.evaluation import check_results_folder

    out = output_dir(path)
    try:
        check_results_folder(out)
    except ValueError as exc:
        raise CliError(f"--out: {exc}") from None
    return out


def disk_full_or(exc: OSError, command: str, out: Path) -> Exception:
    """A full disk as one line saying what to do (the job's last complete state is on disk:
    every file is written atomically); any other OSError as it is."""
    from glucorl.io import disk_full

    if not disk_full(exc):
        return exc
    where = exc.strerror if exc.strerror and exc.strerror.startswith("disk full") else f"disk full ({exc})"
    return CliError(
        f"{where}; the job's last complete state is kept: free space, then go on with "
        f"`python launch.py {command} --resume {out}`"
    )


def builtin(name: str) -> bool:
    from glucorl import patients as patient_table

    return patient_table.has_stored_start(name)


def cohort_of(names: Sequence[str]) -> str:
    """The CSV text of the command line's patients file if any of ``names`` is one of its patients."""
    from glucorl import patients as patient_table

    return patients_table().text if any(not patient_table.has_stored_start(n) for n in names) else ""


def read_checkpoint(path: str, trust: bool) -> dict:
    """A checkpoint, read safely (``weights_only=True``); an old or foreign one that holds
    more only with ``--trust-checkpoint``, after a one-line ``warning:``. One ``error:`` line
    otherwise."""
    import warnings

    from glucorl.agents.checkpoints import (
        CheckpointError,
        TrustedCheckpointWarning,
        load,
    )

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TrustedCheckpointWarning)
        try:
            state = load(path, trust=trust)
        except CheckpointError as exc:
            raise CliError(str(exc)) from None
    for w in caught:
        if issubclass(w.category, TrustedCheckpointWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return state


def add_trust(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help=f"read {what} even if it holds Python objects besides tensors and plain data "
        "(a checkpoint of an older glucorl, or from elsewhere): with the full pickle, "
        "which runs code from the file; only for files you trust (default: refused)",
    )


def pid_gains_for(path: str | None, methods: Sequence[str], patients: Sequence[str]) -> None:
    """``--pid-gains``: check the gains file and give its gains to the command line's patients
    (:data:`PATIENTS`, :meth:`~glucorl.patients.PatientTable.with_gains`); then, before any
    rollout, that every PID-law method has gains for every patient."""
    from glucorl.controllers import MissingGainsError, patient_gains

    if path:
        set_patients(patients_table().with_gains(path))  # one-line refusal naming the line and column
    for method in methods:
        kind = "pidma" if method.startswith("pidma") else "pid" if method.startswith("pid") else None
        if kind:
            try:
                patient_gains(patients_table().rows(patients), kind)
            except MissingGainsError as exc:
                raise CliError(str(exc)) from None


def add_patients_file(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--patients-file",
        metavar="CSV",
        help="the user's virtual patients (docs/patients.md): their names then work "
        "wherever patient names do, and `all` means the file's patients",
    )


def add_reconnect(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--reconnect-minutes",
        type=positive(float, zero="end with the cluster"),
        default=30.0,
        metavar="MIN",
        help="with --address HOST:PORT or ray://: when the cluster is lost (its head gone), "
        "wait up to MIN minutes for one at the same address and resume by itself "
        "(0: end with the cluster, as a plain Ray driver does)",
    )


def add_pid_gains(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--pid-gains",
        metavar="CSV",
        help="PID / PID-MA gains of the patients file's patients (a gains file: "
        "patient,kp,ki,kd[,kp_ma,ki_ma,kd_ma], from `tune pid`)",
    )
