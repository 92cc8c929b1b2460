"""Command line of glucorl (``python launch.py COMMAND --help``).

Every command fails with a one-line ``error: ...`` and a non-zero exit on bad input, and
writes its result files atomically: a command raises :class:`~glucorl.cli.args.CliError`
(or the library's ValueError, OSError, RuntimeError), and :func:`main` alone turns it into
that line and the exit code.

One module per command (``glucorl.cli.simulate``, ``baseline``, ``run``, ``train``,
``paper``, ``evaluate``, ``report``, ``tune``, ``cohort``), each with its ``SUMMARY``, its
``add_options(parser)`` and its ``run(args) -> exit code``; what they share is in
``glucorl.cli.args``. Only the command given gets its options built (:func:`build_parser`),
and the modules a command needs (torch, the simulator; Ray, TorchRL and ``workers`` for
training) are imported where it needs them: ``--help`` imports neither, and ``simulate``
and ``baseline`` import no Ray, TorchRL or ``workers`` (tests/test_cli.py checks it).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

from glucorl.cli import baseline, cohort, evaluate, paper, report, run, simulate, train, tune
from glucorl.cli.args import CliError, HelpFormatter, Parser, output_dir, set_patients

#: the commands, in the order ``--help`` lists them: name → its module
COMMANDS: dict[str, ModuleType] = {
    "simulate": simulate,
    "baseline": baseline,
    "run": run,
    "train": train,
    "paper": paper,
    "evaluate": evaluate,
    "report": report,
    "tune": tune,
    "cohort": cohort,
}

#: the commands that take the user's patients (--patients-file), docs/patients.md
PATIENT_FILE_COMMANDS = ("simulate", "baseline", "train", "evaluate", "paper", "tune")


def version() -> str:
    """glucorl's version as installed (the package's metadata), or ``unknown`` for a source
    tree that was never installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("glucorl")
    except PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The command line; only the ``commands`` named (default: all) get their options (the
    others are listed with their help line), since building a command's options imports what
    its checks need (the patients, the simulator's settings: torch)."""
    parser = Parser(prog="launch.py", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s (glucorl) {version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name, module in COMMANDS.items():
        p = sub.add_parser(
            name,
            help=module.SUMMARY,
            description=module.SUMMARY,
            usage=getattr(module, "USAGE", None),
            formatter_class=HelpFormatter,
        )
        if commands is None or name in commands:
            module.add_options(p)
            p.set_defaults(func=module.run)
    return parser


def _use_patients_file(argv: list[str], command: str | None) -> None:
    """Load ``--patients-file`` before the options are parsed, so its names check like the 30's
    (the command line's patients, ``args.PATIENTS``; simglucose's 30 without one)."""
    set_patients(None)
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--patients-file")
    known, _ = pre.parse_known_args(argv)
    if known.patients_file is None:
        return
    from glucorl import patients as patient_table  # torch: only when a file is given

    if command not in PATIENT_FILE_COMMANDS:
        raise CliError(
            f"--patients-file: {command} does not take the user's patients "
            f"(commands that do: {', '.join(PATIENT_FILE_COMMANDS)})"
        )
    table = patient_table.read_table(known.patients_file)
    set_patients(table)
    names = table.all_names()
    print(
        f"patients file {known.patients_file}: {len(names)} patients ({', '.join(names[:5])}"
        f"{', …' if len(names) > 5 else ''}); they start with a simulated warm-up day (the "
        "authors' stored start exists for the 30 only)"
    )


def main(argv: list[str] | None = None) -> int:
    """``launch.py``: the command's exit code (0 done, 1 a job with failed parts, 2 bad input or
    a job that cannot run, 130 interrupted). The one place a command's error becomes its
    ``error:`` line. A launcher that outlives its cluster (``workers.supervisor``) runs the job
    as its child; the child says how it ended (``GLUCORL_STATUS_FILE``)."""
    rc, error = 1, None
    try:
        rc = _run(sys.argv[1:] if argv is None else argv)
    except (CliError, ValueError, OSError, RuntimeError) as exc:
        error, rc = exc, 2
        print(f"error: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        rc = 130
        print("interrupted", file=sys.stderr)
    except BaseException as exc:  # argparse's exit, a bug: the status line below, then as it was
        error = exc
        raise
    finally:
        if os.environ.get("GLUCORL_STATUS_FILE"):
            from workers.supervisor import write_status

            write_status(rc, _lost(error))
    return rc


def _lost(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or an error it was raised from) says the cluster is gone."""
    from glucorl.jobs import ClusterUnreachable

    while exc is not None:
        if isinstance(exc, (ClusterUnreachable, ConnectionError)):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _supervised(args: argparse.Namespace) -> bool:
    """Whether this train/paper launch runs its job under a supervisor (``workers.supervisor``)."""
    from workers.supervisor import supervises

    return supervises(args.command, args.address, args.reconnect_minutes, getattr(args, "dry_run", False))


def _run(argv: list[str]) -> int:
    """The command of ``argv``: its exit code; bad input raises (:func:`main` says it)."""
    command = next((a for a in argv if not a.startswith("-")), None)  # the top level has -h only
    _use_patients_file(argv, command)
    args = build_parser([command] if command else []).parse_args(argv)
    if hasattr(args, "out") and args.out and Path(args.out).suffix == ".csv":
        parent = Path(args.out).resolve().parent
        if not parent.is_dir():
            raise CliError(f"folder of --out does not exist: {parent}")
    folder = getattr(args, "resume", None) or getattr(args, "out", None)
    if command in ("train", "paper") and folder and _supervised(args):
        from workers.supervisor import Supervisor

        output_dir(folder)
        rest = list(argv)
        rest.remove(command)
        return Supervisor(command, rest, Path(folder), args.address, args.reconnect_minutes).run()
    return args.func(args)
