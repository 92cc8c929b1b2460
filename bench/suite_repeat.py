"""The test suite (or one test file) run several times in a row, and a table of the runs: is
it green every time, and which tests are slow?

    python bench/suite_repeat.py --count 3 --out docs/results/test-suite/README.md
        # each run: a fresh `git clone -q` of this checkout's HEAD, then `make test` there
        # (which builds its .venv first, as CI does)
    python bench/suite_repeat.py --target tests/test_cluster.py --count 5 --out FILE.md
        # in this checkout, with its .venv: `python -m pytest -q --durations=15 TARGET`, 5 times
    python bench/suite_repeat.py --clone --target tests/test_cluster.py --count 2 --out FILE.md
        # a fresh clone each run, `make venv`, then that pytest target

Written to ``--out`` (markdown): the command, the machine's CPUs, and per run its commit,
result (green: pytest exited 0), passed / failed / skipped / errors, wall time (the clone and
the venv included where there are), pytest's own time, the failing tests, and the 15 slowest
tests (pytest's ``--durations=15``). Each run's output is kept beside it
(``<out stem>-run<k>.log``, pip's ``Location … is ignored`` noise left out, the clone's
folder written ``<clone>``). Last line: ``runs=N green=G``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DURATIONS = 15


@dataclasses.dataclass
class Run:
    """One run of the suite (or of a target)."""

    k: int
    commit: str
    rc: int | None  # None: killed at --timeout
    wall_s: float
    pytest_s: float | None
    counts: dict[str, int]
    failing: list[str]
    slowest: list[tuple[float, str, str]]  # (seconds, phase, test)
    log: str

    @property
    def green(self) -> bool:
        return self.rc == 0

    @property
    def result(self) -> str:
        return "green" if self.green else ("timeout" if self.rc is None else f"red (exit {self.rc})")


SUMMARY = re.compile(r"^=*\s*((?:\d+ \w+(?:, )?)+) in ([\d.]+)s\b", re.M)
DURATION = re.compile(r"^([\d.]+)s (call|setup|teardown)\s+(\S+)", re.M)
FAILING = re.compile(r"^(FAILED|ERROR) (\S+)", re.M)


def parse(output: str) -> tuple[dict[str, int], float | None, list[str], list[tuple[float, str, str]]]:
    """pytest's last summary line (counts, seconds), its FAILED / ERROR lines (``-ra``), and
    its ``--durations`` lines."""
    counts: dict[str, int] = {}
    seconds = None
    found = SUMMARY.findall(output)
    if found:
        words, secs = found[-1]
        for n, what in re.findall(r"(\d+) (\w+)", words):
            counts[{"error": "errors", "warning": "warnings"}.get(what, what)] = int(n)
        seconds = float(secs)
    failing = sorted({f"{kind} {test}" for kind, test in FAILING.findall(output)})
    slowest = [(float(s), phase, test) for s, phase, test in DURATION.findall(output)][:DURATIONS]
    return counts, seconds, failing, slowest


def clean(output: str, folder: Path) -> str:
    """The output as kept: no pip index-location noise, no machine path of the run's folder."""
    lines = [x for x in output.splitlines() if not re.match(r"WARNING: Location '.*' is ignored", x)]
    text = "\n".join(lines) + "\n"
    return text.replace(str(folder), "<clone>" if folder != ROOT else ".")


def commit_of(folder: Path) -> str:
    sha = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=folder, capture_output=True, text=True, check=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"],
        cwd=folder,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    return sha + ("+dirty" if dirty else "")


def pytest_args(target: list[str]) -> list[str]:
    return ["-m", "pytest", "-q", f"--durations={DURATIONS}", "-p", "no:cacheprovider", *target]


def one(k: int, args) -> Run:
    """Run ``k``: in a fresh clone (``--clone``, or no ``--target``) or in this checkout."""
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="suite-repeat-") as tmp:
        if args.clone or not args.target:
            folder = Path(tmp) / "clone"
            subprocess.run(["git", "clone", "-q", str(ROOT), str(folder)], check=True)
            if args.target:
                py = ".venv/bin/python"
                cmd = f"make venv && {py} " + shlex.join(pytest_args(args.target))
            else:
                cmd = "make test"
        else:
            folder = ROOT
            py = ROOT / ".venv" / "bin" / "python"
            cmd = shlex.join([str(py if py.exists() else Path(sys.executable)), *pytest_args(args.target)])
        commit = commit_of(folder)
        print(f"run {k}: {commit}: {cmd.replace(str(ROOT), '.')}", file=sys.stderr, flush=True)
        try:
            p = subprocess.run(
                ["bash", "-c", cmd],
                cwd=folder,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                timeout=args.timeout,
            )
            rc, output = p.returncode, p.stdout
        except subprocess.TimeoutExpired as exc:
            rc = None
            output = (
                (exc.stdout or b"").decode(errors="replace")
                if isinstance(exc.stdout, bytes)
                else (exc.stdout or "")
            )
        wall = time.monotonic() - t0
        text = clean(output, folder)
    counts, seconds, failing, slowest = parse(text)
    return Run(k, commit, rc, wall, seconds, counts, failing, slowest, text)


def minutes(s: float | None) -> str:
    if s is None:
        return "–"
    return f"{int(s // 60)} min {s % 60:04.1f} s" if s >= 60 else f"{s:.1f} s"


def table(runs: list[Run], args, command: str) -> str:
    """The markdown written to ``--out``."""
    what = (
        "`make test` in a fresh clone of this checkout's HEAD, each run"
        if not args.target
        else f"`pytest {' '.join(args.target)}` "
        + ("in a fresh clone each run (after `make venv`)" if args.clone else "in this checkout")
    )
    green = sum(r.green for r in runs)
    out = [
        f"# {what}: {green} of {len(runs)} green",
        "",
        f"{datetime.datetime.now(datetime.timezone.utc):%d %B %Y, %H:%M} UTC, {os.cpu_count()} CPUs, "
        f"one run after the other. Command:",
        "",
        f"    {command}",
        "",
        "| run | commit | result | passed | failed | skipped | errors | wall | pytest's time | failing |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        c = r.counts
        out.append(
            f"| {r.k} | {r.commit} | {r.result} | {c.get('passed', 0)} | {c.get('failed', 0)} | "
            f"{c.get('skipped', 0)} | {c.get('errors', 0)} | {minutes(r.wall_s)} | "
            f"{minutes(r.pytest_s)} | {'<br>'.join(r.failing) or '–'} |"
        )
    out += ["", f"Slowest {DURATIONS} (pytest's `--durations`), seconds per run:", ""]
    tests: dict[tuple[str, str], dict[int, float]] = {}
    for r in runs:
        for s, phase, test in r.slowest:
            tests.setdefault((test, phase), {})[r.k] = s
    order = sorted(tests, key=lambda t: -max(tests[t].values()))[:DURATIONS]
    out.append("| test | phase | " + " | ".join(f"run {r.k}" for r in runs) + " |")
    out.append("|---|---|" + "---|" * len(runs))
    for test, phase in order:
        cells = [f"{tests[(test, phase)][r.k]:.1f}" if r.k in tests[(test, phase)] else "–" for r in runs]
        out.append(f"| `{test}` | {phase} | " + " | ".join(cells) + " |")
    out += [
        "",
        "(– : not among that run's slowest.) Each run's output: "
        + ", ".join(f"`{Path(args.out).stem}-run{r.k}.log`" for r in runs)
        + ".",
    ]
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=3, help="runs, one after the other")
    ap.add_argument(
        "--target", nargs="+", help="pytest targets instead of `make test` (e.g. tests/test_cluster.py)"
    )
    ap.add_argument(
        "--clone",
        action="store_true",
        help="with --target: in a fresh clone each run too (without --target always)",
    )
    ap.add_argument("--out", required=True, type=Path, help="the markdown table (its folder is created)")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds a run may take (default 3600)")
    args = ap.parse_args()
    command = "python bench/suite_repeat.py " + shlex.join(sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    runs: list[Run] = []
    for k in range(1, args.count + 1):
        r = one(k, args)
        runs.append(r)
        (args.out.parent / f"{args.out.stem}-run{k}.log").write_text(r.log)
        args.out.write_text(table(runs, args, command))  # written after each run
        print(
            f"run {k}: {r.result}, {r.counts}, {minutes(r.wall_s)}"
            + (f", failing: {'; '.join(r.failing)}" if r.failing else ""),
            file=sys.stderr,
            flush=True,
        )
    print(f"runs={len(runs)} green={sum(r.green for r in runs)}")
    return 0 if all(r.green for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
