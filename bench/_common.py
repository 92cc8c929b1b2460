"""Shared helpers of the benchmarks: the simglucose reference, run side by side, and another
revision of glucorl to time beside this one."""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the environment variable that makes a benchmark's process import glucorl from another tree
#: (:func:`exported`): how a benchmark times the old code beside the new, one process each
TREE_VAR = "GLUCORL_BENCH_TREE"
#: the tree whose ``glucorl`` this process imports: this checkout, or the one TREE_VAR names
TREE = Path(os.environ.get(TREE_VAR) or ROOT).resolve()
sys.path.insert(0, str(ROOT))
if TREE != ROOT:
    sys.path.insert(0, str(TREE))


@contextmanager
def exported(rev: str) -> Iterator[Path]:
    """``glucorl/`` as it is at git revision ``rev`` of this repository, extracted into a
    temporary folder (removed after): run a child process with ``{TREE_VAR: str(path)}`` in
    its environment to import it instead of this checkout's (data files and ``workers`` stay
    this checkout's)."""
    with tempfile.TemporaryDirectory() as tmp:
        tar = Path(tmp) / "tree.tar"
        subprocess.run(
            ["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(tar), rev, "glucorl"], check=True
        )
        with tarfile.open(tar) as fh:
            fh.extractall(Path(tmp) / "tree", filter="data")
        yield Path(tmp) / "tree"


def check_tree() -> None:
    """Exit unless glucorl was imported from :data:`TREE` (a child of :func:`exported`)."""
    import glucorl

    if not Path(glucorl.__file__).resolve().is_relative_to(TREE):
        raise SystemExit(f"error: glucorl imported from {glucorl.__file__}, not from {TREE}")


def worker_environment() -> None:
    """Re-run this benchmark with the environment of glucorl's Ray workers (glibc malloc
    settings, ``workers.job.WORKER_ENV``), so its figures are those an actor gets."""
    from workers.job import WORKER_ENV

    if any(os.environ.get(k) != v for k, v in WORKER_ENV.items()):
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **WORKER_ENV})


def simglucose_patient_minutes_per_s(minutes: int = 2000) -> float | None:
    """simglucose 0.2.11's own speed on this machine, in its throw-away virtualenv (created by
    tests/fixtures/simglucose_venv.sh if missing). None if it cannot be set up (offline)."""
    try:
        py = (
            subprocess.run(
                ["bash", str(ROOT / "tests/fixtures/simglucose_venv.sh")],
                capture_output=True,
                text=True,
                check=True,
            )
            .stdout.strip()
            .splitlines()[-1]
        )
        out = subprocess.run(
            [py, str(ROOT / "tests/fixtures/simglucose_speed.py"), str(minutes)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (subprocess.CalledProcessError, IndexError, OSError) as exc:
        print(f"simglucose reference unavailable: {exc}", file=sys.stderr)
        return None
    return float(out.strip().splitlines()[-1].split("=")[1])


@contextmanager
def time_in_kernel() -> Iterator[list[float]]:
    """The seconds the block spends inside the simulator's C kernel (``kernel.advance`` timed
    around each call): a one-element list that grows while the block runs."""
    from glucorl.simulation import kernel

    spent = [0.0]
    advance = kernel.advance

    def timed(*a, **kw):
        t0 = time.perf_counter()
        try:
            return advance(*a, **kw)
        finally:
            spent[0] += time.perf_counter() - t0

    kernel.advance = timed
    try:
        yield spent
    finally:
        kernel.advance = advance
