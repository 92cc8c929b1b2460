"""bench/gpu.sh, the GPU measurements in one call: its dry run on the CPU (every part at toy
sizes, eager: the script, not the GPU paths) and its refusal without a GPU."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, timeout=600):
    env = {**os.environ, "PY": sys.executable}
    env.pop("OUT", None)
    return subprocess.run(
        ["bash", str(ROOT / "bench/gpu.sh"), *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.ray
@pytest.mark.slow
def test_the_dry_run_runs_every_part(tmp_path):
    done = _run("--dry", "--out", tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    parts = {line.split()[0]: line for line in lines[:-1]}
    assert list(parts) == ["env", "sim", "mlp-eager", "gru-eager", "graphs", "job"], lines
    assert all(" ok: " in line for line in parts.values()), lines
    assert lines[-1].startswith("gpu_sh device=cpu parts=6 ok=6 ")
    assert "patient_minutes_per_s=" in parts["sim"] and "mlp_k3=" in parts["mlp-eager"]
    assert (
        "gru_k1=" in parts["gru-eager"]
        and "mlp_equal=True" in parts["graphs"]
        and "gru_equal=True" in parts["graphs"]
    )
    assert (tmp_path / "job" / "summary.json").exists()
    assert all((tmp_path / f"{name}.log").exists() for name in parts)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here: the real run would start")
def test_without_a_gpu_it_refuses_and_names_the_dry_run(tmp_path):
    done = _run("--out", tmp_path, timeout=120)
    assert done.returncode == 2
    assert "no CUDA device" in done.stderr and "--dry" in done.stderr
    assert done.stdout.startswith("env failed rc=1")
