"""K independent agents' networks as one set of stacked parameters, ``[K, ...]``.

The networks are those of :mod:`glucorl.agents.networks` (protocol §6): π, Q and V, each a GRU
over the 48-step window or an MLP (BatchNorm for Oracle) followed by a linear head. Here
their parameters live in one :class:`~tensordict.TensorDict` with batch size ``[K]`` (agent
k's tensors are row k), and the forward passes are plain functions of (params, inputs), the
way LeanRL and PureJaxRL write them:

* a linear layer is one ``baddbmm`` over the agent dimension ([K, N, in] × [K, in, out]);
  Q's first MLP layer is that product with the observation's columns (a strided view of the
  weight) plus the action column's weight times the action (``addcmul``): the sum over the
  concatenated input [obs, a] without concatenating it, and the update's Q(s, a) and Q(s, ã)
  share the observation's part (:func:`qvalue_pair`);
* the GRU is written out with batched matmuls (``torch.vmap`` does not cover ``nn.GRU``):
  the input projection of all 48 steps is one ``baddbmm``, and only the recurrent h·W_hh
  stays in the time loop; gates and layout are those of ``nn.GRU`` (r, z, n);
* BatchNorm keeps per-agent batch statistics and per-agent running statistics.

Inputs are ``[K, N, ...]``: N rows (batch entries or rollouts) for each agent. Nothing mixes
agents: row k of every output depends on row k of the parameters and inputs only.

Conversions to and from the per-run TorchRL modules (:func:`from_modules`, :func:`to_states`)
keep the checkpoint format ``glucorl-policy-1``: a run's networks still load into TorchRL's
``ProbabilisticActor`` and ``ValueOperator``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import Tensor, nn

from glucorl.agents.networks import LOG_STD_MAX, LOG_STD_MIN, NetConfig, make_modules, mlp_input

NETS = ("actor", "qvalue", "value")
BN_EPS, BN_MOMENTUM = 1e-5, 0.1  # nn.BatchNorm1d's defaults


# ------------------------------------------------------------------ layers
def linear(x: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """x [K, N, in], w [K, out, in] (nn.Linear's layout), b [K, out] → [K, N, out]."""
    return torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))


def gru_layer(x: Tensor, p: TensorDict, last_only: bool) -> Tensor:
    """One GRU layer as ``nn.GRU`` computes it, for K agents: x [K, N, T, in] → outputs
    [K, N, T, H] (or the last one, [K, N, H]). p: w_ih [K, 3H, in], w_hh [K, 3H, H], b_ih,
    b_hh [K, 3H]."""
    K, N, T, _ = x.shape
    w_hh_t, b_hh = p["w_hh"].transpose(1, 2), p["b_hh"].unsqueeze(1)
    H = w_hh_t.shape[1]
    gi = linear(x.reshape(K, N * T, -1), p["w_ih"], p["b_ih"]).reshape(K, N, T, 3 * H)
    # r and z side by side ([.., 2H]: one sigmoid for both), n apart. The steps come from
    # ``unbind``, not ``gi[:, :, t]``: autograd's backward of a slice writes a zero gradient
    # the size of the whole tensor at every step (cost ∝ T²), unbind's stacks them once.
    gi_rz, gi_n = gi.split([2 * H, H], -1)
    h = x.new_zeros(K, N, H)
    outs = []
    for i_rz, i_n in zip(gi_rz.unbind(2), gi_n.unbind(2)):
        gh = torch.baddbmm(b_hh, h, w_hh_t)
        h_rz, h_n = gh.split([2 * H, H], -1)
        r, z = torch.sigmoid(i_rz + h_rz).chunk(2, -1)
        n = torch.tanh(i_n + r * h_n)
        h = n + z * (h - n)
        if not last_only:
            outs.append(h)
    return h if last_only else torch.stack(outs, 2)


def batch_norm(x: Tensor, p: TensorDict, stats: TensorDict | None, training: bool) -> Tensor:
    """Per-agent BatchNorm1d over the N rows of each agent: x [K, N, C]. In training mode the
    batch's statistics normalise, and ``stats`` (mean, var [K, C]; None: leave them) are
    updated in place as nn.BatchNorm1d does (momentum 0.1, unbiased variance). Half-precision
    inputs (autocast's bfloat16) are normalised in float32."""
    if x.dtype in (torch.bfloat16, torch.float16):
        x = x.float()
    if training:
        mean = x.mean(1)
        var = x.var(1, unbiased=False)
        if stats is not None:
            n = x.shape[1]
            with torch.no_grad():
                stats["mean"].lerp_(mean.detach(), BN_MOMENTUM)
                stats["var"].lerp_(var.detach() * n / max(n - 1, 1), BN_MOMENTUM)
    else:
        mean, var = stats["mean"], stats["var"]
    return (x - mean.unsqueeze(1)) * torch.rsqrt(var.unsqueeze(1) + BN_EPS) * p["bn_w"].unsqueeze(1) + p[
        "bn_b"
    ].unsqueeze(1)


# ------------------------------------------------------------------ networks
def encode(
    p: TensorDict,
    obs: Tensor,
    cfg: NetConfig,
    action: Tensor | None = None,
    stats: TensorDict | None = None,
    training: bool = True,
) -> Tensor:
    """Features [K, N, hidden] of obs [K, N, C, T] (GRU) or [K, N, ...] (MLP); ``action``
    [K, N, 1] is Q's extra input (a channel along the window for the GRU)."""
    if cfg.kind == "gru":
        x = obs.transpose(-1, -2)  # [K, N, T, C]
        if action is not None:
            x = torch.cat([x, action.unsqueeze(-2).expand(*x.shape[:-1], action.shape[-1])], -1)
        for i in range(cfg.layers):
            x = gru_layer(x, p[f"l{i}"], last_only=i == cfg.layers - 1)
        return x
    first = mlp_first_layer(p, obs) if action is None else with_action(mlp_first_layer(p, obs, 1), p, action)
    return mlp_layers(p, first, cfg, stats, training)


def mlp_first_layer(p: TensorDict, obs: Tensor, extra: int = 0) -> Tensor:
    """The MLP's first linear layer on the observation part of its input (bias included),
    [K, N, hidden]: of Q's (``extra`` = 1: the action is the input's last column, see
    :func:`with_action`) the product with the observation's columns alone, so Q(s, a) and
    Q(s, ã) share it."""
    x = mlp_input(obs, tuple(obs.shape[2:]))
    w, b = p["l0"]["w"], p["l0"]["b"]
    if extra:  # a view of the observation's columns: no copy (the BLAS reads its stride)
        w = w[:, :, : w.shape[-1] - extra]
    return linear(x, w, b)


def with_action(first: Tensor, p: TensorDict, action: Tensor) -> Tensor:
    """Q's first layer: ``first`` (:func:`mlp_first_layer` of the observation) plus the action
    column's weight times the action, [K, N, hidden] (a new tensor; ``first`` is not changed).
    The same sum as the layer on the concatenated input [obs, a], without the concatenation."""
    # the column made contiguous ([K, 1, hidden], small): addcmul over a strided one is ~5x slower
    return torch.addcmul(first, action, p["l0"]["w"][:, :, -1].unsqueeze(1).contiguous())


def mlp_layers(
    p: TensorDict, first: Tensor, cfg: NetConfig, stats: TensorDict | None = None, training: bool = True
) -> Tensor:
    """The MLP's features [K, N, hidden] from its first linear layer's output ``first`` (a
    fresh tensor: the ReLU writes into it)."""
    x = first
    for i in range(cfg.layers):
        layer = p[f"l{i}"]
        if i:
            x = linear(x, layer["w"], layer["b"])
        if cfg.batch_norm:
            x = batch_norm(x, layer, None if stats is None else stats[f"l{i}"], training)
        x = F.relu(x, inplace=True)  # on a fresh output: one allocation less per layer
    return x


def actor(
    p: TensorDict, obs: Tensor, cfg: NetConfig, stats: TensorDict | None = None, training: bool = True
) -> tuple[Tensor, Tensor]:
    """(mu, log_std) [K, N, 1] of the pre-tanh Gaussian; log_std clamped to [−20, 2]."""
    out = linear(encode(p["enc"], obs, cfg, stats=stats, training=training), p["head"]["w"], p["head"]["b"])
    mu, log_std = out.chunk(2, -1)
    return mu, torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)


def qvalue(
    p: TensorDict,
    obs: Tensor,
    action: Tensor,
    cfg: NetConfig,
    stats: TensorDict | None = None,
    training: bool = True,
) -> Tensor:
    """Q(s, a) [K, N, 1]."""
    return linear(encode(p["enc"], obs, cfg, action, stats, training), p["head"]["w"], p["head"]["b"])


def qvalue_pair(
    p: TensorDict, obs: Tensor, action: Tensor, other: Tensor, cfg: NetConfig, stats: TensorDict | None = None
) -> tuple[Tensor, Tensor]:
    """(Q(s, a), Q̄(s, ã)) [K, N, 1] of the update: the first as :func:`qvalue` (training
    mode, ``stats`` updated), the second with Q's parameters detached (the gradient reaches
    ``other`` only) and no statistics updated, as ``qvalue(p.detach(), obs, other, cfg)``.
    The MLP computes the observation's part of the first layer once for both."""
    if cfg.kind != "mlp":
        return qvalue(p, obs, action, cfg, stats), qvalue(p.detach(), obs, other, cfg)
    first = mlp_first_layer(p["enc"], obs, 1)
    q = mlp_layers(p["enc"], with_action(first, p["enc"], action), cfg, stats)
    fixed = p.detach()
    q_other = mlp_layers(fixed["enc"], with_action(first.detach(), fixed["enc"], other), cfg)
    return (
        linear(q, p["head"]["w"], p["head"]["b"]),
        linear(q_other, fixed["head"]["w"], fixed["head"]["b"]),
    )


def value(
    p: TensorDict, obs: Tensor, cfg: NetConfig, stats: TensorDict | None = None, training: bool = True
) -> Tensor:
    """V(s) [K, N, 1]."""
    return linear(encode(p["enc"], obs, cfg, stats=stats, training=training), p["head"]["w"], p["head"]["b"])


def tanh_normal_sample(mu: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """a = tanh(mu + σ·ε) and log π(a) (tanh-squashed Gaussian, [K, N, 1] each)."""
    u = mu + log_std.exp() * noise
    logp = (
        -0.5 * noise.pow(2)
        - log_std
        - 0.5 * math.log(2 * math.pi)
        - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    )
    return torch.tanh(u), logp


# ------------------------------------------------------------------ parameters
def _net_of(module: nn.Module) -> nn.Module:
    """The plain nn.Module inside a TorchRL actor / ValueOperator."""
    if hasattr(module, "module") and isinstance(module.module, nn.ModuleList):  # ProbabilisticActor
        return module.module[0].module
    return module.module


def _encoder_params(enc: nn.Module, cfg: NetConfig) -> tuple[dict, dict]:
    params, stats = {}, {}
    if cfg.kind == "gru":
        for i in range(cfg.layers):
            params[f"l{i}"] = {
                "w_ih": getattr(enc.rnn, f"weight_ih_l{i}"),
                "w_hh": getattr(enc.rnn, f"weight_hh_l{i}"),
                "b_ih": getattr(enc.rnn, f"bias_ih_l{i}"),
                "b_hh": getattr(enc.rnn, f"bias_hh_l{i}"),
            }
        return params, stats
    mods = list(enc.mlp)
    linears = [m for m in mods if isinstance(m, nn.Linear)]
    norms = [m for m in mods if isinstance(m, nn.BatchNorm1d)]
    for i, lin in enumerate(linears):
        params[f"l{i}"] = {"w": lin.weight, "b": lin.bias}
        if cfg.batch_norm:
            params[f"l{i}"] |= {"bn_w": norms[i].weight, "bn_b": norms[i].bias}
            stats[f"l{i}"] = {"mean": norms[i].running_mean, "var": norms[i].running_var}
    return params, stats


def from_modules(
    runs: list[tuple[nn.Module, nn.Module, nn.Module]], cfg: NetConfig
) -> tuple[TensorDict, TensorDict]:
    """(params, stats) [K] stacked from K runs' (actor, qvalue, value) TorchRL modules
    (:func:`glucorl.agents.networks.make_modules`). ``stats``: BatchNorm running statistics."""
    per_run_p, per_run_s = [], []
    for modules in runs:
        p, s = {}, {}
        for name, m in zip(NETS, modules):
            net = _net_of(m)
            enc_p, enc_s = _encoder_params(net.enc, cfg)
            p[name] = {"enc": enc_p, "head": {"w": net.head.weight, "b": net.head.bias}}
            s[name] = enc_s
        per_run_p.append(TensorDict(p, []).detach().clone())
        per_run_s.append(TensorDict(s, []).detach().clone())
    return torch.stack(per_run_p), torch.stack(per_run_s)


def to_states(
    params: TensorDict, stats: TensorDict, cfg: NetConfig, obs_shape: tuple[int, ...]
) -> list[dict[str, dict[str, Tensor]]]:
    """Per-run state dicts {"actor", "qvalue", "value"} of the TorchRL modules (CPU tensors),
    from stacked (params, stats): the inverse of :func:`from_modules`."""
    params, stats = params.detach().to("cpu"), stats.detach().to("cpu")
    out = []
    template = make_modules(cfg, obs_shape)
    for k in range(params.shape[0]):
        states = {}
        for name, m in zip(NETS, template):
            net = _net_of(m)
            enc_p, enc_s = _encoder_params(net.enc, cfg)
            with torch.no_grad():
                for layer, tensors in enc_p.items():
                    for key, t in tensors.items():
                        t.copy_(params[name, "enc", layer, key][k])
                for layer, tensors in enc_s.items():
                    for key, t in tensors.items():
                        t.copy_(stats[name, layer, key][k])
                net.head.weight.copy_(params[name, "head", "w"][k])
                net.head.bias.copy_(params[name, "head", "b"][k])
            states[name] = {key: v.clone() for key, v in m.state_dict().items()}
        out.append(states)
    return out


def load_states(
    states: list[dict[str, dict[str, Tensor]]], cfg: NetConfig, obs_shape: tuple[int, ...]
) -> tuple[TensorDict, TensorDict]:
    """Stacked (params, stats) from per-run state dicts (checkpoints of glucorl-policy-1)."""
    runs = []
    for s in states:
        modules = make_modules(cfg, obs_shape)
        for m, name in zip(modules, NETS):
            m.load_state_dict(s[name])
        runs.append(modules)
    return from_modules(runs, cfg)


def init_params(
    cfg: NetConfig, obs_shape: tuple[int, ...], seeds: list[int]
) -> tuple[TensorDict, TensorDict]:
    """Fresh networks for K runs, run k's drawn with ``torch.manual_seed(seeds[k])`` exactly
    as a run alone would draw them (PyTorch's default initialisation)."""
    runs = []
    state = torch.get_rng_state()
    try:
        for s in seeds:
            torch.manual_seed(int(s))
            runs.append(make_modules(cfg, obs_shape))
    finally:
        torch.set_rng_state(state)
    return from_modules(runs, cfg)
