"""Learner throughput of the stacked engine: agent-updates per second (K agents × updates/s,
batch 256 per agent) for the laptop networks (MLP 2×64) and the paper's (GRU 2×128), for
K ∈ {1, 30, 90} agents updated as one, eager and compiled, on the CPU (one torch thread,
as a learner actor runs) and on CUDA where a GPU is present (eager, compiled, CUDA graphs).
Beside them, in the same run, TorchRL's ``SACLoss`` (value-network form) updating one agent
of the laptop networks: the per-agent path this engine replaced.

    .venv/bin/python bench/learner_throughput.py [--seconds 10] [--gru-k 1,30] [--gru-compile-k 1]

Also printed: the first call's compile time, and the GRU's FLOPs per update against the
measured time (the CPU's achieved GFLOP/s).
Last line: mlp_k1=… mlp_k30=… mlp_k90=… gru_k1=… gru_k30=… (best of eager/compiled,
agent-updates/s, this machine's CPU)
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

import _common  # noqa: F401
from glucorl.agents import stacked
from glucorl.agents.config import make_config
from glucorl.agents.sac import SACConfig, StackedSAC


def batch(K: int, B: int, shape, device) -> tuple[TensorDict, torch.Tensor]:
    td = TensorDict({"observation": torch.randn(K, B, *shape), "action": torch.rand(K, B, 1) * 2 - 1,
                     "reward": -torch.rand(K, B, 1), "terminated": torch.zeros(K, B, 1, dtype=torch.bool),
                     "next_observation": torch.randn(K, B, *shape)}, [K, B]).to(device)
    return td, torch.randn(K, B, 1, device=device)


def agent_updates_per_s(preset: str, K: int, device: str, mode: str, seconds: float
                        ) -> tuple[float, float | None]:
    """(agent-updates/s, first-call seconds when compiling)."""
    cfg = make_config(preset, "rl-scratch")
    params, stats = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
    sac = StackedSAC(params, stats, cfg.net, SACConfig(compile=mode), device)
    td, noise = batch(K, cfg.batch_size, cfg.env.obs_shape, device)
    sac.update(td, noise)                       # the first call (compiles where asked)
    first = sac.compile_seconds
    for _ in range(2 if mode != "off" else 0):  # CUDA graphs: warm-up calls before capture
        sac.update(td, noise)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    sync()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 2:
        sac.update(td, noise)
        n += 1
    sync()
    return K * n / (time.perf_counter() - t0), first


def torchrl_reference(seconds: float) -> float:
    """TorchRL's SACLoss (value network, one Q, Huber, target V) on one laptop agent."""
    from torchrl.objectives import SACLoss, SoftUpdate

    from glucorl.agents.networks import make_modules

    cfg = make_config("laptop", "rl-scratch")
    actor, q, v = make_modules(cfg.net, cfg.env.obs_shape)
    loss = SACLoss(actor, q, value_network=v, num_qvalue_nets=1, loss_function="smooth_l1",
                   fixed_alpha=False, target_entropy=-1.0, delay_actor=False, delay_qvalue=False,
                   delay_value=True, deactivate_vmap=True)
    loss.make_value_estimator(gamma=0.99)
    target = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    B, shape = cfg.batch_size, cfg.env.obs_shape
    td = TensorDict({"observation": torch.randn(B, *shape), "action": torch.rand(B, 1) * 2 - 1,
                     ("next", "observation"): torch.randn(B, *shape), ("next", "reward"): -torch.rand(B, 1),
                     ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
                     ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool)}, [B])
    n, t0 = -1, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 3:
        if n == 0:
            t0 = time.perf_counter()
        out = loss(td.clone())
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_value"] + out["loss_alpha"]
        opt.zero_grad()
        total.backward()
        opt.step()
        target.step()
        n += 1
    return n / (time.perf_counter() - t0)


def gru_flops_per_update(K: int, B: int = 256, H: int = 128, T: int = 48) -> float:
    """Multiply-adds ×2 of the paper's networks in one update: 5 forwards (π, Q, Q, V, V̄) of a
    2-layer GRU over 48 steps, backward ≈ 2× the forward of the 3 trained passes (π, Q, V)."""
    def gru(inp):   # per row: 3 gates × (input + recurrent) projections, both layers
        return T * 3 * H * ((inp + H) + (H + H)) * 2
    fwd = B * (gru(2) * 4 + gru(3))   # Q reads the action as a third channel
    return K * (fwd + 2 * 3 / 5 * fwd)


def main() -> None:
    _common.worker_environment()
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--gru-k", default="1,30", help="K values for the GRU on the CPU")
    ap.add_argument("--gru-compile-k", default="1",
                    help="K values at which the GRU is also compiled on the CPU (the 48-step loop "
                         "unrolled over 5 networks compiles for minutes)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (a learner actor: 1)")
    ap.add_argument("--no-compile", action="store_true", help="eager only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    modes = ["off"] if args.no_compile else ["off", "compile"]
    best: dict[str, float] = {}
    ref = torchrl_reference(args.seconds)
    print(f"cpu  TorchRL SACLoss, 1 laptop agent: {ref:8.1f} agent-updates/s")
    plan = [("laptop", "mlp", K) for K in (1, 30, 90)] + \
           [("paper", "gru", int(k)) for k in args.gru_k.split(",") if k]
    gru_compile = {int(k) for k in args.gru_compile_k.split(",") if k}
    for preset, kind, K in plan:
        for mode in modes:
            if kind == "gru" and mode != "off" and K not in gru_compile:
                continue
            seconds = args.seconds if kind == "mlp" else max(args.seconds, 1.0)
            rate, first = agent_updates_per_s(preset, K, "cpu", mode, seconds)
            extra = f" (first call {first:.0f} s)" if first is not None else ""
            if kind == "gru":
                gflops = gru_flops_per_update(K) * rate / K / 1e9
                extra += f", {gflops:.1f} GFLOP/s achieved"
            print(f"cpu  {kind} K={K:3d} {mode:>10}: {rate:8.1f} agent-updates/s{extra}", flush=True)
            key = f"{kind}_k{K}"
            best[key] = max(best.get(key, 0.0), rate)
    print(f"cpu  mlp K=30 against TorchRL's per-agent SACLoss: {best['mlp_k30'] / ref:.1f}x")
    if torch.cuda.is_available():
        name = torch.cuda.get_device_name()
        for preset, kind, K in [("laptop", "mlp", 30), ("laptop", "mlp", 90), ("paper", "gru", 1),
                                ("paper", "gru", 30), ("paper", "gru", 90)]:
            for mode in ("off", "compile", "cudagraphs"):
                rate, first = agent_updates_per_s(preset, K, "cuda", mode, args.seconds)
                extra = f" (first call {first:.0f} s)" if first is not None else ""
                print(f"cuda {name} {kind} K={K:3d} {mode:>10}: {rate:8.1f} agent-updates/s{extra}",
                      flush=True)
    print(" ".join(f"{k}={v:.1f}" for k, v in best.items()))


if __name__ == "__main__":
    main()
