"""Each of issue 20's four changes alone, on the three source patients: a training job with
that one change reverted (everything else as today, the same budget in updates as the 30-patient
laptop run's stage) against that run's stage ("after"), on the same test seeds.

    .venv/bin/python bench/before_after.py --new runs/paper-laptop-30 --out runs/before-after
    .venv/bin/python bench/before_after.py --new runs/paper-laptop-30 --out runs/before-after --table-only

The reverted jobs (``launch.py train``; each is skipped once its summary.json exists, and a
killed one goes on with ``--resume``):

* ``rl-scratch``: α starts at 1 (``sac.alpha_init=1``) under the laptop preset's rewards × 0.01,
  instead of at the reward scale;
* ``rl-ma``: the former map, the agent's rate floored before the bolus is added, with the
  residual basal under it (``env.ma_map=floored``, ``env.residual_basal=true``), instead of
  the authors' max(0, a·ω_b + bolus/5);
* ``oracle``: BatchNorm on the 13 states (``net.batch_norm=true``) instead of no normalisation;
* ``rl-trans-GROUP``: fine-tuning a source (the new run's selected RL-Scratch checkpoint of
  that age group's source patient) on the source patient itself with updates from the first
  batch of the loaded policy's data on (``learn_after=0``) and the source's own α
  (``sac.alpha_init`` = its checkpoint's), instead of a fresh α and one epoch of that data
  before any update. The former 2,000 uniform-random frames cannot be put back: the config
  refuses ``random_frames`` > 0 for RL-Trans (protocol §6), so this revert is partial.

Budgets: 36,000 updates per run (RL-Scratch, RL-MA, Oracle), 6,000 (RL-Trans), as the new run's
stages; 100 test rollouts × 10 days on the test seeds of restart 0, which the new run's stages
used too. "After" is the new run's stage (its training job's own test of the selected epoch):
the same patients and test seeds, another stacked group (K = 30 or 10 there, 3 or 1 here) and
so other training seeds. One training run per cell: the restarts study measured up to 3.6 risk
points between restarts of one patient, the noise any single cell carries.

Prints a markdown table (patient, method, what was reverted, before and after: median test
risk and % failure) and, last, ``changes=4 cells=N``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)

ROOT = Path(__file__).resolve().parent.parent
SOURCES = {"child": "child#001", "adolescent": "adolescent#004", "adult": "adult#001"}
PATIENTS = ",".join(SOURCES.values())
CHANGES = {
    "rl-scratch": ("α starts at 1 instead of at the reward scale (0.01)", ["--set", "sac.alpha_init=1"]),
    "rl-ma": (
        "the former map: agent's rate floored, then + bolus/5, residual basal under it "
        "(now: max(0, a·ω_b + bolus/5), no basal under the bolus)",
        ["--set", "env.ma_map=floored", "--set", "env.residual_basal=true"],
    ),
    "oracle": ("BatchNorm on the 13 states (now: no normalisation)", ["--set", "net.batch_norm=true"]),
    "rl-trans": (
        "updates from the first batch on, the source's α (now: α restarts, one epoch of "
        "the loaded policy's data first)",
        ["--set", "learn_after=0"],
    ),
}


def jobs(new: Path) -> dict[str, list[str]]:
    """name → ``launch.py train`` arguments of every reverted job."""
    import torch

    from workers.paper import selected_checkpoint

    out = {}
    for method in ("rl-scratch", "rl-ma", "oracle"):
        out[method] = [
            "--method",
            method,
            "--patients",
            PATIENTS,
            "--preset",
            "laptop",
            "--set",
            "updates=36000",
            "--minutes",
            "90",
            *CHANGES[method][1],
        ]
    for group, patient in SOURCES.items():
        ckpt = selected_checkpoint(new / "train-rl-scratch", patient)
        alpha = math.exp(torch.load(ckpt, map_location="cpu", weights_only=False)["log_alpha"])
        out[f"rl-trans-{group}"] = [
            "--method",
            "rl-trans",
            "--patients",
            patient,
            "--preset",
            "laptop",
            "--source-checkpoint",
            str(ckpt),
            "--set",
            "updates=6000",
            "--minutes",
            "10",
            *CHANGES["rl-trans"][1],
            "--set",
            f"sac.alpha_init={alpha:.6g}",
        ]
    return out


def run_jobs(new: Path, out: Path) -> None:
    for name, args in jobs(new).items():
        folder = out / name
        if (folder / "summary.json").exists():
            print(f"{name}: done ({folder})", flush=True)
            continue
        cmd = ["--resume", str(folder)] if (folder / "job.json").exists() else [*args, "--out", str(folder)]
        print(f"{name}: launch.py train {' '.join(cmd)}", flush=True)
        subprocess.run(
            [sys.executable, str(ROOT / "launch.py"), "train", *cmd, "--no-dashboard", "--logger", "none"],
            check=True,
        )


def figures(summary: Path, method: str) -> dict[str, tuple[float, float]]:
    """patient → (median test risk, % failure) of ``method`` in a train job's summary.json."""
    if not summary.exists():
        return {}
    per = json.loads(summary.read_text())["patients"]
    return {p: (v[method]["risk_median"], v[method]["fail_rate"]) for p, v in per.items() if method in v}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--new", type=Path, required=True, help="the 30-patient laptop paper job folder")
    ap.add_argument("--out", type=Path, required=True, help="folder of the reverted jobs")
    ap.add_argument("--table-only", action="store_true", help="print the table of the jobs done")
    args = ap.parse_args()
    if not args.table_only:
        run_jobs(args.new, args.out)
    print(
        "| patient | method | reverted | before (one change reverted): risk, % fail | after (today): risk, % fail |"
    )
    print("|---|---|---|---|---|")
    cells = 0
    for group, patient in SOURCES.items():
        for method, (what, _) in CHANGES.items():
            job = f"rl-trans-{group}" if method == "rl-trans" else method
            stage = f"train-rl-trans-{group}" if method == "rl-trans" else f"train-{method}"
            b = figures(args.out / job / "summary.json", method).get(patient)
            a = figures(args.new / stage / "summary.json", method).get(patient)
            cell = lambda x: "not run" if x is None else f"{x[0]:.2f}, {x[1]:.1f} %"  # noqa: E731
            cells += b is not None and a is not None
            print(f"| {patient} | {method} | {what} | {cell(b)} | {cell(a)} |")
    print(f"changes={len(CHANGES)} cells={cells}")


if __name__ == "__main__":
    main()
