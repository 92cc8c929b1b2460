"""``launch.py report``: report.md and summary.json of a training job folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from glucorl.cli.args import CliError

#: the command's one-line help
SUMMARY = "report.md and summary.json of a training job folder"


def run(args: argparse.Namespace) -> int:
    from glucorl.report import write_job_report

    folder = Path(args.folder)
    if not folder.is_dir():
        raise CliError(f"{args.folder!r} is not a folder")
    summary = write_job_report(folder)
    if not summary:
        raise CliError(f"no patient results (PATIENT/summary.json) under {args.folder!r}")
    print((folder / "report.md").read_text(), end="")
    return 0


def add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", help="a training job's folder (train --out)")
