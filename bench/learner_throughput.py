"""Learner throughput of the stacked engine: agent-updates per second (K agents × updates/s,
batch 256 per agent) for the laptop networks (MLP 2×64) and the paper's (GRU 2×128), K agents
updated as one, on the CPU and, with ``--device cuda``, on a GPU.

    .venv/bin/python bench/learner_throughput.py --quick        # eager only, a few minutes
    .venv/bin/python bench/learner_throughput.py                # + compiled, TorchRL, K = 90
    .venv/bin/python bench/learner_throughput.py --device cuda  # GPU: eager, compiled, CUDA graphs

Measured side by side in the same process, so that the hour's speed of a shared machine
moves both figures of a ratio alike:

* the laptop MLP at K = 30 with 1 torch thread and with the learner's default thread count
  (``workers.job.plan`` on this machine's cores), interleaved (1, N, 1, N; best of each);
* the laptop MLP at K = 3 (`launch.py run`'s group) and K = 30 with the fused Adam and with
  torch's per-tensor Adam loop (what the update used before), interleaved;
* the paper GRU at K = 1 with today's layer against the former one that sliced ``gi[:, :, t]``
  in its time loop (a backward ∝ T²: every slice's backward wrote a zero gradient the size of
  the whole input projection), same batch;
* the GRU's achieved GFLOP/s against this machine's: a large single-precision matmul and one
  of the GRU's own recurrent shape ([K, 256, 128] × [K, 128, 384]), same threads;
* the laptop MLP's FLOP accounting at K = 30 and K = 90: the FLOPs of one update counted by
  ``torch.utils.flop_counter.FlopCounterMode`` (the matrix products: baddbmm and bmm of the
  forwards and the backward; the elementwise ops, the losses and the fused Adam are not
  counted, so the figure is the useful arithmetic), the learner's GFLOP/s at that count, and
  one square float32 matmul of the same total FLOPs as one update of the K agents, timed the
  same way, interleaved (learner, matmul, learner, matmul; best of each). ``efficiency`` is
  the learner's GFLOP/s over the matmul's: what the small GEMMs and the launches between them
  leave of the machine's matmul speed;
* the update in bfloat16 (``sac.dtype=bfloat16``: autocast, float32 master copies) against
  float32, the laptop MLP at K = 30 and 90 (and in full mode the paper GRU at K = 1),
  interleaved (float32, bfloat16, float32, bfloat16; best of each).

Full mode adds the compiled update (``torch.compile``; the GRU's 48-step loop over 5 networks
compiles for minutes, hence at K = 1 only unless ``--gru-compile-k``), K = 90, and TorchRL's
``SACLoss`` (value-network form) on one laptop agent, the per-agent path this engine replaced.
``--device cuda`` runs the paper GRU at K = 1, 30, 90 (and the MLP at 30, 90) eager, compiled
and with CUDA graphs (``sac.compile=cudagraphs``); ``--plan`` and ``--modes`` choose others
(bench/gpu.sh runs them in parts, each under its own time limit), and on the CPU run those
alone instead of the figures above (bench/gpu.sh's dry run).

Last line (agent-updates/s; each figure the best of the modes run):
``mlp_k1=… mlp_k30=… [mlp_k90=…] gru_k1=… [gru_k30=…] threads=N mlp_k30_1t=… gru_speedup=…
adam_speedup_k3=… adam_speedup_k30=… mlp_gflops_k30=… matmul_gflops_k30=… efficiency_k30=…
mlp_gflops_k90=… matmul_gflops_k90=… efficiency_k90=… bf16_speedup_mlp_k30=…
bf16_speedup_mlp_k90=… [bf16_speedup_gru_k1=…]`` (the fused Adam against the per-tensor one,
interleaved; the FLOP accounting above; ``sac.dtype=bfloat16`` against float32, interleaved,
best of two each) where ``mlp_k30`` is at N threads. With ``--device cuda`` the keys are the GPU's (the best
mode's, and every mode's as ``gru_k30_compile=…``) and ``threads`` is omitted.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager

import torch
from tensordict import TensorDict

import _common
from glucorl.agents import stacked
from glucorl.agents.config import make_config
from glucorl.calibration import timed_updates


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def agent_updates_per_s(
    preset: str, K: int, device: str, mode: str, seconds: float, dtype: str = "float32"
) -> tuple[float, float | None]:
    """(agent-updates/s, first-call seconds when compiling) of the preset's networks."""
    cfg = make_config(preset, "rl-scratch", device=device, **{"sac.compile": mode, "sac.dtype": dtype})
    return timed_updates(cfg, K, seconds)


# ------------------------------------------------------------------ the former GRU layer
def sliced_gru_layer(x, p, last_only):
    """The GRU layer as it was before the fix (``gi[:, :, t]`` in the loop): the reference of
    ``gru_speedup``. Same forward, bit for bit."""
    K, N, T, _ = x.shape
    w_hh_t, b_hh = p["w_hh"].transpose(1, 2), p["b_hh"].unsqueeze(1)
    H = w_hh_t.shape[1]
    gi = stacked.linear(x.reshape(K, N * T, -1), p["w_ih"], p["b_ih"]).reshape(K, N, T, 3 * H)
    h = x.new_zeros(K, N, H)
    outs = []
    for t in range(T):
        gh = torch.baddbmm(b_hh, h, w_hh_t)
        i_r, i_z, i_n = gi[:, :, t].chunk(3, -1)
        h_r, h_z, h_n = gh.chunk(3, -1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        h = n + z * (h - n)
        if not last_only:
            outs.append(h)
    return h if last_only else torch.stack(outs, 2)


@contextmanager
def per_tensor_adam():
    """The optimiser as it was before the fused kernel (``torch.optim.Adam``'s per-tensor loop
    on the CPU): the reference of ``adam_speedup``."""
    from glucorl.agents import sac

    saved = sac.adam
    sac.adam = lambda leaves, lr, device, capturable: torch.optim.Adam(leaves, lr=lr, capturable=capturable)
    try:
        yield
    finally:
        sac.adam = saved


@contextmanager
def gru_layer(fn):
    saved = stacked.gru_layer
    stacked.gru_layer = fn
    try:
        yield
    finally:
        stacked.gru_layer = saved


# ------------------------------------------------------------------ what bounds the GRU
def gru_flops_per_update(K: int, B: int = 256, H: int = 128, T: int = 48) -> float:
    """Multiply-adds ×2 of the paper's networks in one update: 5 forwards (π, Q, Q, V, V̄) of a
    2-layer GRU over 48 steps, backward ≈ 2× the forward of the 3 trained passes (π, Q, V)."""

    def gru(inp):  # per row: 3 gates × (input + recurrent) projections, both layers
        return T * 3 * H * ((inp + H) + (H + H)) * 2

    fwd = B * (gru(2) * 4 + gru(3))  # Q reads the action as a third channel
    return K * (fwd + 2 * 3 / 5 * fwd)


def update_flops(preset: str, K: int, **overrides) -> int:
    """FLOPs of one update of K agents of the preset's networks (``FlopCounterMode``: matrix
    products of the forwards and the backward), counted on a random batch after a first
    update."""
    from torch.utils.flop_counter import FlopCounterMode

    from glucorl.agents.sac import StackedSAC
    from glucorl.calibration import random_batch

    cfg = make_config(preset, "rl-scratch", **{"sac.compile": "off", **overrides})
    params, stats = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
    sac = StackedSAC(params, stats, cfg.net, cfg.sac, cfg.device)
    batch, noise = random_batch(K, cfg.batch_size, cfg.env.obs_shape, cfg.device)
    sac.update(batch, noise)
    with FlopCounterMode(display=False) as counter:
        sac.update(batch, noise)
    return counter.get_total_flops()


def square_matmul_gflops(flops: float, device: str, seconds: float) -> tuple[float, int]:
    """(achieved GFLOP/s, n) of ``torch.mm`` of two [n, n] float32 matrices, n such that one
    product costs ``flops`` (2n³ ≈ flops), timed for about ``seconds`` (two calls at least)."""
    n = max(1, round((flops / 2) ** (1 / 3)))
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    out = torch.mm(a, b)
    _sync(device)
    count, t0 = 0, time.perf_counter()
    while count < 2 or time.perf_counter() - t0 < seconds:
        torch.mm(a, b, out=out)
        count += 1
    _sync(device)
    return 2 * n**3 * count / (time.perf_counter() - t0) / 1e9, n


def flop_accounting(K: int, seconds: float, reps: int = 2) -> dict[str, float]:
    """The laptop MLP's FLOP accounting at K agents (module docstring): FLOPs per
    agent-update, the learner's agent-updates/s and GFLOP/s and the same-FLOP matmul's
    GFLOP/s, interleaved ``reps`` times, best of each; ``efficiency`` their ratio."""
    flops = update_flops("laptop", K)
    rate = mm = 0.0
    n = 0
    for _ in range(reps):
        rate = max(rate, agent_updates_per_s("laptop", K, "cpu", "off", seconds)[0])
        g, n = square_matmul_gflops(flops, "cpu", seconds)
        mm = max(mm, g)
    mlp = flops / K * rate / 1e9
    return {
        "flops": flops / K,
        "rate": rate,
        "mlp_gflops": mlp,
        "matmul_gflops": mm,
        "efficiency": mlp / mm,
        "n": n,
    }


def matmul_gflops(shape: tuple[int, int, int, int], device: str, seconds: float = 1.0) -> float:
    """Achieved GFLOP/s of ``torch.bmm`` of [K, M, k] × [K, k, N] (float32)."""
    K, M, k, N = shape
    a, b = torch.randn(K, M, k, device=device), torch.randn(K, k, N, device=device)
    torch.bmm(a, b)
    _sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        torch.bmm(a, b)
        n += 1
    _sync(device)
    return 2 * K * M * k * N * n / (time.perf_counter() - t0) / 1e9


def torchrl_reference(seconds: float) -> float:
    """TorchRL's SACLoss (value network, one Q, Huber, target V) on one laptop agent."""
    from torchrl.objectives import SACLoss, SoftUpdate

    from glucorl.agents.networks import make_modules

    cfg = make_config("laptop", "rl-scratch")
    actor, q, v = make_modules(cfg.net, cfg.env.obs_shape)
    loss = SACLoss(
        actor,
        q,
        value_network=v,
        num_qvalue_nets=1,
        loss_function="smooth_l1",
        fixed_alpha=False,
        target_entropy=-1.0,
        delay_actor=False,
        delay_qvalue=False,
        delay_value=True,
        deactivate_vmap=True,
    )
    loss.make_value_estimator(gamma=0.99)
    target = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    B, shape = cfg.batch_size, cfg.env.obs_shape
    td = TensorDict(
        {
            "observation": torch.randn(B, *shape),
            "action": torch.rand(B, 1) * 2 - 1,
            ("next", "observation"): torch.randn(B, *shape),
            ("next", "reward"): -torch.rand(B, 1),
            ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool),
        },
        [B],
    )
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


def default_threads() -> int:
    """The learner's torch threads that a job on this machine's cores gets (workers.job.plan)."""
    import os

    from workers.job import plan_actors

    return plan_actors(
        float(os.cpu_count() or 1), collectors=None, evaluators=None, groups=1
    ).resources.learner_threads


def line(device: str, what: str, rate: float, extra: str = "") -> None:
    print(f"{device:<5}{what}: {rate:8.1f} agent-updates/s{extra}", flush=True)


def cpu(args) -> str:
    modes = ["off"] if args.quick else ["off", "compile"]
    best: dict[str, float] = {}
    threads = args.threads or default_threads()
    seconds = args.seconds

    def record(key: str, rate: float) -> None:
        best[key] = max(best.get(key, 0.0), rate)

    # the laptop MLP at K = 30: 1 thread and the default, interleaved
    per_threads = {1: 0.0, threads: 0.0}
    for _ in range(2):
        for t in per_threads:
            torch.set_num_threads(t)
            rate, _ = agent_updates_per_s("laptop", 30, "cpu", "off", seconds)
            per_threads[t] = max(per_threads[t], rate)
            line("cpu", f"  mlp K= 30 {'off':>10} {t} thread(s)", rate)
    torch.set_num_threads(threads)
    record("mlp_k30", per_threads[threads])
    # the fused Adam against the per-tensor loop, interleaved: K = 3 is `launch.py run`'s group
    adam = {}
    for K in (3, 30):
        for _ in range(2):
            for impl in ("per-tensor", "fused"):
                if impl == "fused":
                    rate, _ = agent_updates_per_s("laptop", K, "cpu", "off", seconds)
                else:
                    with per_tensor_adam():
                        rate, _ = agent_updates_per_s("laptop", K, "cpu", "off", seconds)
                adam[K, impl] = max(adam.get((K, impl), 0.0), rate)
                line("cpu", f"  mlp K={K:3d} Adam {impl:>10} {threads} thread(s)", rate)
    if not args.quick:
        ref = torchrl_reference(seconds)
        line("cpu", f"  TorchRL SACLoss, 1 laptop agent, {threads} thread(s)", ref)
    plan = [("laptop", "mlp", K) for K in ((1,) if args.quick else (1, 30, 90))] + [
        ("paper", "gru", int(k)) for k in args.gru_k.split(",") if k
    ]
    gru_compile = {int(k) for k in args.gru_compile_k.split(",") if k}
    for preset, kind, K in plan:
        for mode in modes:
            if kind == "gru" and mode != "off" and K not in gru_compile:
                continue
            rate, first = agent_updates_per_s(preset, K, "cpu", mode, seconds)
            extra = f" (first call {first:.0f} s)" if first is not None else ""
            if kind == "gru":
                extra += f", {gru_flops_per_update(K) * rate / K / 1e9:.1f} GFLOP/s achieved"
            line("cpu", f"  {kind} K={K:3d} {mode:>10} {threads} thread(s)", rate, extra)
            record(f"{kind}_k{K}", rate)
    # the GRU fix, side by side (K = 1, eager, the same batch shapes)
    with gru_layer(sliced_gru_layer):
        old, _ = agent_updates_per_s("paper", 1, "cpu", "off", seconds)
    new, _ = agent_updates_per_s("paper", 1, "cpu", "off", seconds)
    line("cpu", f"  gru K=  1 sliced (before)  {threads} thread(s)", old)
    line("cpu", f"  gru K=  1 unbind (now)     {threads} thread(s)", new)
    record("gru_k1", new)
    big = matmul_gflops((1, 1024, 1024, 1024), "cpu")
    rec = matmul_gflops((30, 256, 128, 384), "cpu")
    print(
        f"cpu    matmul {threads} thread(s): {big:.1f} GFLOP/s (1024³), {rec:.1f} GFLOP/s "
        f"(the GRU's recurrent bmm, K = 30); the GRU at K = 1 reaches "
        f"{gru_flops_per_update(1) * best['gru_k1'] / 1e9:.1f}"
    )
    if not args.quick:
        print(f"cpu    mlp K=30 against TorchRL's per-agent SACLoss: {best['mlp_k30'] / ref:.1f}x")
    # bfloat16 (sac.dtype) against float32, interleaved: MLP at K = 30 and 90 (+ the GRU at
    # K = 1 in full mode)
    bf16 = {}
    for kind, preset, K in [("mlp", "laptop", 30), ("mlp", "laptop", 90)] + (
        [] if args.quick else [("gru", "paper", 1)]
    ):
        for _ in range(2):
            for dtype in ("float32", "bfloat16"):
                rate, _ = agent_updates_per_s(preset, K, "cpu", "off", seconds, dtype)
                bf16[kind, K, dtype] = max(bf16.get((kind, K, dtype), 0.0), rate)
                line("cpu", f"  {kind} K={K:3d} {dtype:>10} {threads} thread(s)", rate)
    flops = {}
    for K in (30, 90):
        f = flops[K] = flop_accounting(K, seconds)
        print(
            f"cpu    mlp K={K:3d} FLOPs: {f['flops'] / 1e6:.1f} MFLOP per agent-update "
            f"(FlopCounterMode), {f['rate']:.1f} agent-updates/s = {f['mlp_gflops']:.1f} GFLOP/s; "
            f"one {f['n']}x{f['n']} matmul of the same FLOPs as the update: "
            f"{f['matmul_gflops']:.1f} GFLOP/s; efficiency {f['efficiency']:.2f}",
            flush=True,
        )
    head = " ".join(
        f"{k}={v:.1f}" for k, v in sorted(best.items(), key=lambda kv: (kv[0][:3] != "mlp", int(kv[0][5:])))
    )
    return (
        f"{head} threads={threads} mlp_k30_1t={per_threads[1]:.1f} "
        f"gru_speedup={new / old:.2f} adam_speedup_k3={adam[3, 'fused'] / adam[3, 'per-tensor']:.2f} "
        f"adam_speedup_k30={adam[30, 'fused'] / adam[30, 'per-tensor']:.2f} "
        + " ".join(
            f"mlp_gflops_k{K}={f['mlp_gflops']:.1f} matmul_gflops_k{K}={f['matmul_gflops']:.1f} "
            f"efficiency_k{K}={f['efficiency']:.2f}"
            for K, f in flops.items()
        )
        + " "
        + " ".join(
            f"bf16_speedup_{kind}_k{K}={bf16[kind, K, 'bfloat16'] / bf16[kind, K, 'float32']:.2f}"
            for kind, K, dtype in bf16
            if dtype == "float32"
        )
    )


def parse_plan(text: str) -> list[tuple[str, str, int]]:
    """``--plan`` ("gru:1,30,90 mlp:30,90") as (preset, kind, K) triples."""
    presets = {"gru": "paper", "mlp": "laptop"}
    out = []
    for part in text.split():
        kind, _, ks = part.partition(":")
        if kind not in presets or not ks:
            raise SystemExit(f"error: --plan {text!r}: give KIND:K,K,... with KIND gru or mlp")
        out += [(presets[kind], kind, int(k)) for k in ks.split(",")]
    return out


def planned(args) -> str:
    """The ``--plan`` × ``--modes`` figures on ``--device`` (the GPU's; on the CPU, bench/gpu.sh's
    dry run)."""
    name = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    best: dict[str, float] = {}
    for preset, kind, K in parse_plan(args.plan):
        for mode in args.modes.split(","):
            rate, first = agent_updates_per_s(preset, K, args.device, mode, args.seconds)
            extra = f" (first call {first:.0f} s)" if first is not None else ""
            line(args.device, f" {name} {kind} K={K:3d} {mode:>10}", rate, extra)
            key = f"{kind}_k{K}"
            best[key] = max(best.get(key, 0.0), rate)
            best[f"{key}_{mode}"] = rate
    return " ".join(f"{k}={v:.1f}" for k, v in best.items())


def main() -> None:
    _common.worker_environment()
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--quick",
        action="store_true",
        help="eager only, MLP at K = 1 and 30 (and 30, 90 for the FLOP accounting), "
        "the GRU at K = 1: a few minutes",
    )
    ap.add_argument(
        "--seconds", type=float, default=None, help="seconds per figure (default 3 with --quick, else 10)"
    )
    ap.add_argument(
        "--gru-k", default=None, help="K values for the GRU on the CPU (default 1,30; --quick: 1)"
    )
    ap.add_argument(
        "--gru-compile-k", default="1", help="K values at which the GRU is also compiled on the CPU"
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of the figures (default: the learner's default here)",
    )
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument(
        "--plan",
        default=None,
        help="the networks and K values, e.g. 'gru:1,30,90 mlp:1,30,90' (default with "
        "--device cuda: 'gru:1,30,90 mlp:30,90'); on the CPU, these alone",
    )
    ap.add_argument("--modes", default="off,compile,cudagraphs", help="sac.compile modes of --plan")
    args = ap.parse_args()
    args.seconds = args.seconds or (3.0 if args.quick else 10.0)
    args.gru_k = args.gru_k if args.gru_k is not None else ("1" if args.quick else "1,30")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda: no CUDA device is available")
    if args.device == "cuda" or args.plan:
        args.plan = args.plan or "gru:1,30,90 mlp:30,90"
        last = planned(args)
    else:
        last = cpu(args)
    print(last, flush=True)


if __name__ == "__main__":
    main()
