"""The compiled or CUDA-graph update checked against the eager one: the same networks, updated
``--updates`` times on the same random batches and policy noise with ``sac.compile=MODE`` and
with ``sac.compile=off``, must give the same losses at every update and the same networks
after (float32, to the rounding of fused kernels).

    .venv/bin/python bench/graph_check.py --device cuda --mode cudagraphs   # bench/gpu.sh
    .venv/bin/python bench/graph_check.py --device cpu --mode off --small   # its dry run

Networks: the laptop MLP (2×64) and the paper GRU (2×128 over the 48-step window) at K agents
(``--k``, default 3), batch 256. Tolerances: every update's losses within 1e-4 relative (1e-5
absolute), every parameter within 1e-3 of the eager one's after the updates (a few Adam steps
of lr 3e-4: where a gradient is near zero, Adam's normalisation turns rounding into a step).

Last line: ``mlp_equal=… mlp_max_loss_diff=… mlp_max_param_diff=… gru_equal=… …``; exits 1
if any network differs.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import torch
from tensordict import TensorDict

import _common  # noqa: F401  (puts the repository on sys.path)
from glucorl.agents import stacked
from glucorl.agents.config import make_config
from glucorl.agents.sac import StackedSAC


def batches(K: int, B: int, shape: tuple[int, ...], n: int, device: str):
    g = torch.Generator().manual_seed(0)
    for _ in range(n):
        td = TensorDict(
            {
                "observation": torch.randn(K, B, *shape, generator=g),
                "action": torch.rand(K, B, 1, generator=g) * 2 - 1,
                "reward": -torch.rand(K, B, 1, generator=g),
                "terminated": torch.rand(K, B, 1, generator=g) < 0.05,
                "next_observation": torch.randn(K, B, *shape, generator=g),
            },
            [K, B],
        )
        yield td.to(device), torch.randn(K, B, 1, generator=g).to(device)


def check(
    preset: str, mode: str, K: int, updates: int, device: str, small: bool = False
) -> tuple[bool, float, float]:
    """(equal, largest relative loss difference, largest parameter difference); ``small``:
    hidden 8, batch 32 (the dry run's)."""
    cfg = make_config(
        preset, "rl-scratch", device=device, **({"net.hidden": 8, "batch_size": 32} if small else {})
    )
    params, stats = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
    runs = {
        m: StackedSAC(params, stats, cfg.net, dataclasses.replace(cfg.sac, compile=m), device)
        for m in ("off", mode)
    }
    losses = {m: [] for m in runs}
    for batch, noise in batches(K, cfg.batch_size, cfg.env.obs_shape, updates, device):
        for m, sac in runs.items():
            losses[m].append(sac.update(batch, noise).detach().clone())
    a, b = torch.stack(losses["off"]), torch.stack(losses[mode])
    loss_ok = torch.allclose(b, a, rtol=1e-4, atol=1e-5)
    loss_diff = ((b - a).abs() / a.abs().clamp(min=1e-5)).max().item()
    pa, pb = runs["off"].params, runs[mode].params
    param_diff = max((x - y).abs().max().item() for x, y in zip(pa.values(True, True), pb.values(True, True)))
    return loss_ok and param_diff <= 1e-3, loss_diff, param_diff


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--mode", default="cudagraphs", help="the sac.compile mode checked against off")
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--updates", type=int, default=10)
    ap.add_argument("--nets", default="mlp,gru")
    ap.add_argument("--small", action="store_true", help="hidden 8, batch 32 (a dry run on the CPU)")
    args = ap.parse_args()
    out, ok = [], True
    for kind in args.nets.split(","):
        preset = {"mlp": "laptop", "gru": "paper"}[kind]
        equal, loss_diff, param_diff = check(preset, args.mode, args.k, args.updates, args.device, args.small)
        print(
            f"{kind}: {args.mode} against eager, K={args.k}, {args.updates} updates: "
            f"{'equal' if equal else 'DIFFERENT'} (losses {loss_diff:.2g} relative, "
            f"parameters {param_diff:.2g})",
            flush=True,
        )
        out.append(
            f"{kind}_equal={equal} {kind}_max_loss_diff={loss_diff:.2g} {kind}_max_param_diff={param_diff:.2g}"
        )
        ok &= equal
    print(" ".join(out), flush=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
