"""The main job (`make run`) N times from fresh clones, one after the other, and one table: is RL
below PID on every patient, with no failure, every time?

    python3 bench/make_run_repeat.py --count 5 --out docs/results/make-run/repeat
    python3 bench/make_run_repeat.py --count 1 --out DIR --keep     # keep the clone (its runs/main)

Each run: ``git clone -q`` of this checkout's HEAD into a temporary folder, then ``make run``
there (it builds its .venv, as a new user's does), its screen kept as ``OUT/run<k>.log`` (pip's
``Location … is ignored`` noise left out), its ``runs/main`` summary, selections and learning
curves' records copied to ``OUT/run<k>/``. ``OUT/README.md``: per run its commit, wall time,
agent-updates/s, each patient's RL / PID / BB median test risk and RL failures, the pick
(restart, epoch, whether the safety screen passed and how many candidates it screened), and
whether the goal held (RL below PID on every patient, no RL failure). Last line:
``runs=N goal=G below_pid_all=… no_failure=… unsafe=…``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOISE = re.compile(r"^WARNING: Location .* is ignored.*\n", re.M)


def run_once(k: int, out: Path, keep: bool, timeout_s: float) -> dict:
    clone = Path(tempfile.mkdtemp(prefix="glucorl-make-run-"))
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    commit = subprocess.run(
        ["git", "-C", str(clone), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    t0 = time.monotonic()
    try:
        p = subprocess.run(["make", "run"], cwd=clone, capture_output=True, text=True, timeout=timeout_s)
        rc, text = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as exc:
        rc, text = None, (exc.stdout or b"").decode() + (exc.stderr or b"").decode()
    wall = time.monotonic() - t0
    (out / f"run{k}.log").write_text(NOISE.sub("", text).replace(str(clone), "<clone>"))
    job = clone / "runs" / "main"
    row = {"run": k, "commit": commit, "rc": rc, "wall_min": wall / 60, "patients": {}}
    if (job / "summary.json").exists():
        dest = out / f"run{k}"
        dest.mkdir(exist_ok=True)
        shutil.copy(job / "summary.json", dest / "summary.json")
        summary = json.loads((job / "summary.json").read_text())
        for patient, methods in summary["patients"].items():
            slug = patient.replace("#", "")
            sel = json.loads((job / slug / "selection.json").read_text())
            (dest / slug).mkdir(exist_ok=True)
            shutil.copy(job / slug / "selection.json", dest / slug / "selection.json")
            for f in (job / slug).glob("restart_*/epochs.json"):
                shutil.copy(f, dest / slug / f"epochs_{f.parent.name}.json")
            screen = sel.get("screen") or {}
            row["patients"][patient] = {
                "rl": methods["rl-scratch"]["risk_median"],
                "pid": methods["pid"]["risk_median"],
                "bb": methods["bb"]["risk_median"],
                "rl_fail": methods["rl-scratch"]["fail_rate"],
                "restart": sel["restart"],
                "epoch": sel["epoch"],
                "safe": sel.get("safe", True),
                "screened": len(screen.get("candidates", [])),
            }
        rate = re.findall(r"(\d+) agent-updates/s", text)
        row["agent_updates_per_s"] = int(rate[-1]) if rate else None
        ups = re.findall(r"([\d,]+) updates per run( \(stopped by the --minutes cap\))?", text)
        row["updates"] = int(ups[-1][0].replace(",", "")) if ups else None
        row["capped"] = bool(ups and ups[-1][1])
    if keep:
        row["clone"] = str(clone)
    else:
        shutil.rmtree(clone, ignore_errors=True)
    return row


def goal(row: dict) -> tuple[bool, bool, bool]:
    """(RL below PID on every patient, no RL failure, every pick safe)."""
    ps = row["patients"].values()
    return (
        bool(ps) and all(v["rl"] < v["pid"] for v in ps),
        bool(ps) and all(v["rl_fail"] == 0 for v in ps),
        all(v["safe"] for v in ps),
    )


def write_table(rows: list[dict], out: Path, argv: str) -> None:
    lines = [
        "# `make run` from fresh clones",
        "",
        f"`python3 bench/make_run_repeat.py {argv}`: each run a fresh "
        "clone of the commit, `make run` there (install included), one after the other.",
        "",
        "| run | commit | wall (min) | updates per run | agent-updates/s | patient: RL / PID / BB (RL % fail; "
        "restart, epoch, screened, safe) | RL below PID on every patient | no RL failure |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = (
            "<br>".join(
                f"{p}: {v['rl']:.2f} / {v['pid']:.2f} / {v['bb']:.2f} ({v['rl_fail']:.0f} %; r{v['restart']}, "
                f"ep {v['epoch']}, {v['screened']} screened, {'safe' if v['safe'] else 'UNSAFE'})"
                for p, v in r["patients"].items()
            )
            or f"no result (exit {r['rc']})"
        )
        below, nofail, _ = goal(r)
        ups = f"{r['updates']:,}" + (" (cap)" if r.get("capped") else "") if r.get("updates") else "–"
        lines.append(
            f"| {r['run']} | {r['commit']} | {r['wall_min']:.1f} | {ups} | {r.get('agent_updates_per_s') or '–'} | "
            f"{cells} | {'yes' if below else 'no'} | {'yes' if nofail else 'no'} |"
        )
    (out / "README.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=5, help="runs, one after the other")
    ap.add_argument("--out", type=Path, required=True, help="folder of the table, logs and records")
    ap.add_argument("--keep", action="store_true", help="keep each clone (and its runs/main)")
    ap.add_argument("--timeout", type=float, default=40 * 60, help="seconds a run may take")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    argv = f"--count {args.count} --out {args.out}"
    for k in range(1, args.count + 1):
        rows.append(run_once(k, args.out, args.keep, args.timeout))
        (args.out / "runs.json").write_text(json.dumps(rows, indent=1))
        write_table(rows, args.out, argv)
        print(f"run {k}: {rows[-1]['patients'] or rows[-1]['rc']}", flush=True)
    g = [goal(r) for r in rows]
    print(
        f"runs={len(rows)} goal={sum(a and b for a, b, _ in g)} below_pid_all={sum(a for a, _, _ in g)} "
        f"no_failure={sum(b for _, b, _ in g)} unsafe={sum(not c for _, _, c in g)}"
    )


if __name__ == "__main__":
    main()
