"""``launch.py cohort``: new virtual patients (``sample``) and the steady state of a
patients file's rows (``steady``), glucorl.cohort."""

from __future__ import annotations

import argparse
from pathlib import Path

from glucorl.cli.args import CliError, HelpFormatter, Parser, count, positive

#: the command's one-line help
SUMMARY = "new virtual patients (sample) and steady states of a patients file (steady)"


def _csv_out(path: str, option: str = "--out") -> Path:
    """``option`` (--out, --rejected) of a CSV file to write: its folder must exist and be
    writable, and it must not be a folder."""
    out = Path(path)
    if out.is_dir():
        raise CliError(f"{option} {path!r} is a folder: give the CSV file to write")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise CliError(f"folder of {option} does not exist: {parent}")
    import tempfile

    try:  # a probe file (access() says yes to root on a read-only file system)
        with tempfile.TemporaryFile(dir=parent, prefix=f".{out.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise CliError(f"{option} {path!r}: cannot write in {parent}: {exc.strerror}") from None
    return out


def rejected_path(out: Path) -> Path:
    """Where ``cohort sample`` writes the record of the rejected draws by default: beside the
    patients file, ``<its name without .csv>.rejected.csv``."""
    stem = out.name[:-4] if out.name.lower().endswith(".csv") else out.name
    return out.with_name(f"{stem}.rejected.csv")


def run(args: argparse.Namespace) -> int:
    """``cohort sample``: new virtual patients drawn from simglucose's 30; ``cohort steady``:
    re-solve the steady state of a patients file's rows (glucorl.cohort, docs/patients.md)."""
    import time

    from glucorl import cohort
    from glucorl.io import atomic_write_text

    out = _csv_out(args.out)
    if args.cohort_command == "sample":
        rejected = _csv_out(args.rejected or str(rejected_path(out)), "--rejected")
        if rejected.resolve() == out.resolve():
            raise CliError(f"--rejected {str(rejected)!r} is the --out file: give another file")
        start = time.monotonic()
        s = cohort.sample(args.group, args.n, args.seed, screen_rule=args.screen)
        atomic_write_text(rejected, s.rejected_csv())
        atomic_write_text(out, s.text)
        print(
            f"wrote {out}: {args.n} {args.group} patients ({s.rows[0]['Name']} … "
            f"{s.rows[-1]['Name']}), screen {args.screen}: {s.summary()}, listed in {rejected}; "
            f"seed {args.seed}, {time.monotonic() - start:.0f} s"
        )
        return 0
    try:
        text = Path(args.inp).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(
            f"cannot read --in {args.inp!r}: {exc.strerror if isinstance(exc, OSError) else exc}"
        ) from None
    r = cohort.resteady(text, args.inp, from_clearance=args.from_clearance)
    atomic_write_text(out, r.text)
    how = (
        "at the file's Gb and EGPb (kp1, Vm0 and the rest follow)"
        if r.mode == "targets"
        else "keeping kp1 and Vm0 (no Gb and EGPb columns: fasting BG solved)"
    )
    for name, cols in r.changed.items():
        print(f"{name}: {'changed ' + ', '.join(cols) if cols else 'already steady'}")
    print(f"wrote {out}: the steady state of {len(r.changed)} patient(s), {how}")
    return 0


def add_options(p: argparse.ArgumentParser) -> None:
    from glucorl.patients import GROUPS

    sub = p.add_subparsers(
        dest="cohort_command", required=True, parser_class=Parser, metavar="{sample,steady}"
    )
    s = sub.add_parser(
        "sample",
        formatter_class=HelpFormatter,
        help="draw new virtual patients of an age group into a patients file",
    )
    s.add_argument("--group", required=True, choices=GROUPS, help="age group to draw from")
    s.add_argument("--n", type=positive(int), default=100, help="patients to write")
    s.add_argument("--seed", type=count, default=0, help="seed (the same call writes the same file)")
    s.add_argument("--out", required=True, help="the patients file to write (CSV)")
    s.add_argument(
        "--screen",
        choices=("basal", "ideal-bb"),
        default="basal",
        help="the screen of a draw (docs/patients.md): basal = physiological ranges, "
        "the steady state and a day on the patient's own basal rate only "
        "(no controller under test); ideal-bb = the screen before issue 37 "
        "(a day under ideal BB in 40-400 mg/dL: it favours BB; kept to "
        "regenerate docs/results/population/cohort2026)",
    )
    s.add_argument(
        "--rejected",
        metavar="CSV",
        help="the record of the rejected draws to write (one line per draw: its "
        "number, seed, the failed check, the figure and the bound) "
        "(default: beside --out, NAME.rejected.csv)",
    )
    t = sub.add_parser(
        "steady",
        formatter_class=HelpFormatter,
        help="re-solve x0 and the derived steady-state values of a patients file",
    )
    t.add_argument("--in", dest="inp", required=True, metavar="CSV", help="the patients file")
    t.add_argument(
        "--from-clearance",
        action="store_true",
        help="also derive m2, m4, m30 from CL and HEb (Dalla Man 2007) instead of keeping them",
    )
    t.add_argument("--out", required=True, help="the patients file to write (CSV)")
