"""How much room each RL-MA action map (``env.ma_map``, protocol §5) leaves the agent: a constant
action a ∈ {−0.2, 0, +0.2} through :class:`glucorl.envs.ActionMap` on top of the announced
bolus, on the three tuning patients, under the paper protocol (stored start, test seeds of
base 0, BG metrics after the start), with PID-MA on the same seeds for reference.

Maps, each in the env of a preset's rl-ma (``make_config(preset, "rl-ma")``):

* ``authors``: insulin = max(0, a·ω_b + bolus/5), one floor; a = 0 is the bolus alone.
* ``floored``: max(0, max(0, a)·ω_b + bolus/5) (paper), or with the laptop preset's former
  residual basal max(0, max(0, basal + a·ω_b) + bolus/5): glucorl's map before.

ω_b = 43.2·basal in the paper preset, 5·basal in the laptop preset.

    .venv/bin/python bench/ma_action_map.py [--rollouts 20] [--days 10]

Prints a markdown table (cells: median risk (IQR) / lowest BG of all rollouts mg/dL /
% of rollouts with a failure, min BG < 5), then one summary line: the median risk over the
three patients' rollouts and the failure rate per (preset, map, a).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl.agents.config import make_config
from glucorl.agents.evaluate import protocol_of
from glucorl.controllers import make_controller
from glucorl.envs import ActionMap, EnvConfig
from glucorl.evaluation import run_rollouts, seeds_for_test
from glucorl.simulation.simulator import Simulator

PATIENTS = ("child#001", "adolescent#004", "adult#001")
ACTIONS = (-0.2, 0.0, 0.2)
#: (preset, map) -> the settings beside make_config(preset, "rl-ma")
MAPS = {
    ("paper", "authors"): {},
    ("paper", "floored"): {"env.ma_map": "floored"},
    ("laptop", "authors"): {},
    ("laptop", "floored"): {"env.ma_map": "floored", "env.residual_basal": True},
}


class ConstantAction:
    """A controller that gives every row its constant action a (one per row) through the
    env's action map, the announced bolus included."""

    def __init__(self, sim: Simulator, cfg: EnvConfig, actions: np.ndarray):
        self.map = ActionMap(sim, cfg)
        self.a = torch.as_tensor(actions, dtype=torch.float32)[:, None]
        self.name = f"ma-{cfg.ma_map}"

    def reset(self, sim: Simulator, rows: torch.Tensor | None = None) -> None:
        self.map.reset(rows)

    def act(self, sim: Simulator) -> torch.Tensor:
        return self.map(sim, self.a)


def cell(m: dict[str, np.ndarray], rows: np.ndarray) -> str:
    q25, med, q75 = np.percentile(m["risk"][rows], [25, 50, 75])
    low = max(float(m["min_bg"][rows].min()), 0.0)  # an overdose ends a hair below 0 mg/dL
    return f"{med:.2f} ({q25:.2f}-{q75:.2f}) / {low:.0f} / {100 * m['failure'][rows].mean():.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=20, help="test rollouts per patient and action")
    ap.add_argument("--days", type=float, default=10.0, help="days per rollout (after the start)")
    args = ap.parse_args()
    seeds = seeds_for_test(0, args.rollouts)
    t0 = time.perf_counter()
    lines = [
        "| preset (ω_b) | map | a | " + " | ".join(PATIENTS) + " |",
        "|---|---|---|" + "---|" * len(PATIENTS),
    ]
    summary = []
    for (preset, name), settings in MAPS.items():
        cfg = make_config(preset, "rl-ma", **settings)
        names = [p for _ in ACTIONS for p in PATIENTS for _ in seeds]
        acts = np.repeat(ACTIONS, len(PATIENTS) * len(seeds))
        m = run_rollouts(
            lambda sim: ConstantAction(sim, cfg.env, acts),
            names,
            seeds * len(ACTIONS) * len(PATIENTS),
            protocol_of(cfg),
            args.days,
        ).metrics()
        for a in ACTIONS:
            mine = acts == a
            cells = [cell(m, mine & (np.array(names) == p)) for p in PATIENTS]
            lines.append(
                f"| {preset} ({cfg.env.action_scale:g}·basal) | {name} | {a:+.1f} | "
                + " | ".join(cells)
                + " |"
            )
            summary.append(
                f"{preset}/{name}/a={a:+.1f}: risk={np.median(m['risk'][mine]):.2f} "
                f"fail={100 * m['failure'][mine].mean():.0f}%"
            )
    cfg = make_config("paper", "rl-ma")
    names = [p for p in PATIENTS for _ in seeds]
    ref = run_rollouts(
        lambda sim: make_controller("pidma", sim), names, seeds * len(PATIENTS), protocol_of(cfg), args.days
    ).metrics()
    lines.append(
        "| PID-MA (reference) | | | " + " | ".join(cell(ref, np.array(names) == p) for p in PATIENTS) + " |"
    )
    summary.append(f"pidma: risk={np.median(ref['risk']):.2f} fail={100 * ref['failure'].mean():.0f}%")
    print(
        f"{args.rollouts} test rollouts x {args.days:g} days per patient and action, paper protocol; "
        f"cells: median risk (IQR) / lowest BG (mg/dL) / % failure (min BG < 5); "
        f"{time.perf_counter() - t0:.0f} s\n"
    )
    print("\n".join(lines))
    print()
    print("summary: " + "; ".join(summary))


if __name__ == "__main__":
    main()
