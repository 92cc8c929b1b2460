"""Shared helpers of the benchmarks: the simglucose reference, run side by side."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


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
        py = subprocess.run(["bash", str(ROOT / "tests/fixtures/simglucose_venv.sh")],
                            capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        out = subprocess.run([py, str(ROOT / "tests/fixtures/simglucose_speed.py"), str(minutes)],
                             capture_output=True, text=True, check=True).stdout
    except (subprocess.CalledProcessError, IndexError, OSError) as exc:
        print(f"simglucose reference unavailable: {exc}", file=sys.stderr)
        return None
    return float(out.strip().splitlines()[-1].split("=")[1])
