"""bench/learner_throughput.py's FLOP accounting: the FLOPs it counts for one stacked update
(torch's FlopCounterMode over the real update) against the count written out by hand from
the networks' shapes, and the same-FLOP matmul it times against."""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from glucorl.agents.config import make_config
from glucorl.agents.networks import mlp_input

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("learner_throughput", ROOT / "bench/learner_throughput.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def mlp_update_flops(preset: str, K: int, **overrides) -> int:
    """One update's matmul FLOPs from the shapes: per net, layer sizes d0 → h → … → head; a
    forward costs 2·B·Σ in·out; a trained pass (π(s), Q(s, a), V(s)) adds the weights'
    gradients (the forward again) and the inputs' gradients of every layer but the first
    (the batch's observations need none). Q's first layer is a product with the observation
    alone (the action's column is an elementwise product, not a matmul), which Q(s, ã) shares
    with Q(s, a); Q(s, ã), with detached weights, adds its other layers' forward and their
    inputs' gradients (ã needs one). The target V(s') is a forward only."""
    cfg = make_config(preset, "rl-scratch", **overrides)
    d = mlp_input(torch.zeros(1, *cfg.env.obs_shape), cfg.env.obs_shape).shape[-1]
    H, L, B = cfg.net.hidden, cfg.net.layers, cfg.batch_size

    def layers(out: int) -> list[int]:
        sizes = [d] + [H] * L + [out]
        return [2 * B * a * b for a, b in zip(sizes, sizes[1:])]

    pi, q, v = layers(2), layers(1), layers(1)

    def trained(f):
        return sum(f) * 2 + sum(f[1:])

    return K * (trained(pi) + trained(q) + 2 * sum(q[1:]) + trained(v) + sum(v))


@pytest.mark.parametrize(
    "preset,K,overrides", [("smoke", 3, {}), ("smoke", 2, {"net.layers": 2, "net.hidden": 8})]
)
def test_counted_flops_are_the_networks_matmuls(preset, K, overrides):
    counted = _bench().update_flops(preset, K, **overrides)
    assert counted == mlp_update_flops(preset, K, **overrides)
    assert counted > 0


def test_same_flop_matmul():
    gflops, n = _bench().square_matmul_gflops(2 * 64**3, "cpu", 0.05)
    assert n == 64 and gflops > 0
