"""Soft actor-critic in its first form (Haarnoja et al. 2018; protocol §6) for K independent
agents at once, with stacked parameters (:mod:`glucorl.agents.stacked`).

Per agent k, on its own batch (s, a, r, s', terminated) of B transitions, with one sample
ã = tanh(μ + σ·ε) of its policy per state (ε given, so the caller owns the randomness):

    loss_q     = Huber(Q(s, a), r + γ·(1 − terminated)·V_target(s'))
    loss_v     = Huber(V(s), Q(s, ã) − α·log π(ã|s))           (target detached)
    loss_actor = α·log π(ã|s) − Q(s, ã)  +  1e-3·(mean μ² + mean log σ²)
                 (Q's parameters detached: the policy's gradient flows through ã only)
    loss_alpha = −log α · (log π(ã|s) + target_entropy)         (target entropy −1)

each a mean over the agent's B transitions; then V_target ← (1 − τ)·V_target + τ·V
(τ = 0.005). Learned temperature (α₀ = ``alpha_init``: 1 with the paper's unscaled rewards,
s with rewards × s), log σ clamped to [−20, 2] in the actor. The same
ã serves the V target and the policy loss, as the authors' code (rlkit) does, so an update
costs 5 network forwards: π(s), Q(s, a), Q(s, ã), V(s), V_target(s').

Why not TorchRL's ``SACLoss`` (which takes this form when given ``value_network``): its
parameters are one set per loss and its temperature one scalar, so K agents would be K loss
objects stepped in a Python loop (the overhead measured in docs/agents.md: ~70% of an update's time
at batch 256), and running it over stacked parameters would need ``vmap`` over the networks,
which ``nn.GRU`` does not support. Here the loss is written on TensorDicts over [K, ...]
tensors, and nothing couples the agents:

* the loss minimised is the SUM over agents of each agent's loss, so agent k's gradients are
  exactly those it would get alone;
* one Adam over the stacked tensors is K Adams (Adam is elementwise); all networks share
  lr 3e-4, and α has its own entry per agent;
* gradient clipping (off in every preset) is per agent: each agent's gradients are scaled by
  its own norm;
* the target update is a per-element lerp (TorchRL's ``SoftUpdate`` needs a ``LossModule``).

BatchNorm (``net.batch_norm``, off in every preset) normalises with each agent's batch
statistics in every training forward; the running statistics, used when acting (collectors,
evaluation), follow π's, Q's and V's forward on the batch's states s once per update.

``compile`` (one setting): ``"off"``, ``"compile"`` (``torch.compile`` of the whole update,
optimiser step included), ``"cudagraphs"`` (that, captured as a CUDA graph by tensordict's
``CudaGraphModule``; CUDA only), or ``"auto"``: CUDA graphs on CUDA, eager on the CPU
(bench/learner_throughput.py measured no gain from compiling there). In every mode the
update is one function of one TensorDict (:func:`update_inputs`: the batch and the policy
noise ε under ``"noise"``), the only call a captured CUDA graph can replay with new inputs.

``dtype`` (``--set sac.dtype=bfloat16``; float32 by default): the network passes of the update
under ``torch.autocast`` to bfloat16, so their matrix products (forward and backward) run in
bfloat16 (this CPU's AVX-512 BF16; a GPU's tensor cores) while the weights, gradients, Adam's
state, the losses and the target V stay float32 (the master copies); BatchNorm normalises in
float32. Acting (:func:`stacked_policy`) stays float32. Whether it trains as well as float32
is not shown yet (long training runs), hence opt-in.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from glucorl.agents import stacked as S
from glucorl.agents.networks import NetConfig
from glucorl.validation import check, is_number, positive

COMPILE_MODES = ("auto", "off", "compile", "cudagraphs")
#: ``dtype``: the networks' arithmetic in the update (float32; or their matrix products in
#: bfloat16 under autocast, with float32 weights, gradients, optimizer and losses)
DTYPES = ("float32", "bfloat16")
LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_value", "loss_alpha", "alpha")


@dataclass(frozen=True)
class SACConfig:
    gamma: float = 0.99
    lr: float = 3e-4
    tau: float = 0.005
    target_entropy: float = -1.0
    #: α₀, the temperature's start (log α₀ in the optimiser): 1 for the paper's unscaled
    #: rewards; ``make_config`` sets it to ``env.reward_scale`` unless given (protocol §6)
    alpha_init: float = 1.0
    policy_reg: float = 1e-3
    grad_clip: float | None = None  #: per-agent gradient-norm clip (None: off)
    compile: str = "auto"  #: auto, off, compile, cudagraphs
    #: float32, or bfloat16: the update's network passes under ``torch.autocast`` (matrix
    #: products in bfloat16; weights, gradients, Adam and the losses in float32, the master
    #: copies). Opt-in: its training quality is not yet shown equal to float32's
    dtype: str = "float32"

    def __post_init__(self) -> None:
        g, t = self.gamma, self.tau
        check(
            self,
            {
                "compile": (self.compile in COMPILE_MODES, ", ".join(COMPILE_MODES)),
                "dtype": (self.dtype in DTYPES, ", ".join(DTYPES)),
                **positive(self, "lr", "alpha_init"),
                "gamma": (is_number(g, 0.0, open_low=False) and g <= 1, "a number in [0, 1]"),
                "tau": (is_number(t, 0.0) and t <= 1, "a number in (0, 1]"),
                "target_entropy": (is_number(self.target_entropy, -math.inf), "a number"),
                "policy_reg": (is_number(self.policy_reg, 0.0, open_low=False), "a number >= 0"),
                "grad_clip": (
                    self.grad_clip is None or is_number(self.grad_clip, 0.0),
                    "null or a number > 0",
                ),
            },
        )


def compile_mode(mode: str, device: torch.device) -> str:
    """The mode ``"auto"`` resolves to on ``device``."""
    if mode == "auto":
        return "cudagraphs" if device.type == "cuda" else "off"
    if mode == "cudagraphs" and device.type != "cuda":
        raise ValueError("compile=cudagraphs needs a CUDA device")
    return mode


def adam(
    leaves: list[torch.Tensor], lr: float, device: torch.device, *, capturable: bool
) -> torch.optim.Adam:
    """One Adam over the stacked tensors: torch's fused kernel (all tensors in one pass) on the
    CPU and CUDA, else the per-tensor loop. The math is the same; the fused kernel saves the
    loop's small-op overhead, which dominates a small group's update (bench/learner_throughput.py
    measures both side by side). A CUDA graph (``capturable``) keeps the per-tensor form."""
    fused = device.type in ("cpu", "cuda") and not capturable
    return torch.optim.Adam(leaves, lr=lr, capturable=capturable, fused=fused or None)


class StackedSAC:
    """The networks, target V, temperatures and optimiser of K agents, on one device.

    params, stats: stacked networks (:func:`glucorl.agents.stacked.init_params`). ``update``
    takes a batch TensorDict [K, B] with ``observation``, ``action`` [1], ``reward`` [1],
    ``terminated`` [1] and ``next_observation``, and the policy noise ε [K, B, 1].
    """

    def __init__(
        self,
        params: TensorDict,
        stats: TensorDict,
        net: NetConfig,
        cfg: SACConfig,
        device: str | torch.device = "cpu",
    ):
        self.net, self.cfg = net, cfg
        self.device = torch.device(device)
        self.K = params.shape[0]
        self.params = params.to(self.device).detach().clone()
        self.stats = stats.to(self.device).detach().clone()
        self.target_v = self.params["value"].detach().clone()
        self.log_alpha = torch.full((self.K,), math.log(cfg.alpha_init), device=self.device)
        leaves = list(self.params.values(True, True)) + [self.log_alpha]
        for t in leaves:
            t.requires_grad_(True)
        self.mode = compile_mode(cfg.compile, self.device)
        self.optim = adam(leaves, cfg.lr, self.device, capturable=self.mode == "cudagraphs")
        self.updates = 0
        self.compile_seconds: float | None = None
        self._step = self._update  # one TensorDict in (update_inputs), the losses out
        if self.mode != "off":
            self._step = torch.compile(self._update, fullgraph=False)
            if self.mode == "cudagraphs":
                from tensordict.nn import CudaGraphModule

                self._step = CudaGraphModule(self._step, in_keys=[], out_keys=[], warmup=5)

    # ------------------------------------------------------------------ the update
    def losses(self, batch: TensorDict, noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-agent losses [K] of protocol §6 on ``batch`` [K, B] (see the module docstring)."""
        net, cfg, p = self.net, self.cfg, self.params
        obs, act = batch["observation"], batch["action"]
        alpha = self.log_alpha.exp().detach()[:, None, None]
        with self._networks():
            mu, log_std = S.actor(p["actor"], obs, net, self.stats.get("actor"))
        mu, log_std = _full(mu), _full(log_std)
        a_new, logp = S.tanh_normal_sample(mu, log_std, noise)
        with self._networks():
            q_pred, q_new = S.qvalue_pair(p["qvalue"], obs, act, a_new, net, self.stats.get("qvalue"))
            v_pred = S.value(p["value"], obs, net, self.stats.get("value"))
            with torch.no_grad():
                v_next = S.value(self.target_v, batch["next_observation"], net)
        q_pred, q_new, v_pred, v_next = (_full(t) for t in (q_pred, q_new, v_pred, v_next))
        with torch.no_grad():
            q_target = batch["reward"] + cfg.gamma * (1.0 - batch["terminated"].float()) * v_next
            v_target = q_new.detach() - alpha * logp.detach()
        per_agent = (1, 2)
        return {
            "loss_qvalue": F.smooth_l1_loss(q_pred, q_target, reduction="none").mean(per_agent),
            "loss_value": F.smooth_l1_loss(v_pred, v_target, reduction="none").mean(per_agent),
            "loss_actor": (alpha * logp - q_new).mean(per_agent)
            + cfg.policy_reg * (mu.pow(2).mean(per_agent) + log_std.pow(2).mean(per_agent)),
            "loss_alpha": -(self.log_alpha * (logp.detach() + cfg.target_entropy).mean(per_agent)),
        }

    def _networks(self):
        """The context of the update's network passes: autocast to bfloat16 (``dtype``)."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.dtype == "bfloat16")

    def _update(self, inputs: TensorDict) -> torch.Tensor:
        out = self.losses(inputs, inputs["noise"])
        total = sum(v.sum() for v in out.values())
        # zeros, not None: the gradients keep their buffers from one update to the next (with
        # None, the fill and add saved were lost again to slower copies into fresh activation
        # buffers: bench/learner_profile.py, docs/engine.md); a CUDA graph needs fixed buffers
        self.optim.zero_grad(set_to_none=False)
        total.backward()
        if self.cfg.grad_clip:
            self._clip_per_agent(self.cfg.grad_clip)
        self.optim.step()
        with torch.no_grad():
            for t, s in zip(self.target_v.values(True, True), self.params["value"].values(True, True)):
                t.lerp_(s, self.cfg.tau)
        return torch.stack([out[k].detach() for k in LOSS_KEYS[:-1]] + [self.log_alpha.detach().exp()])

    def _clip_per_agent(self, max_norm: float) -> None:
        grads = [t.grad for t in self.params.values(True, True)] + [self.log_alpha.grad]
        sq = sum(g.reshape(self.K, -1).pow(2).sum(1) for g in grads)
        scale = torch.clamp(max_norm / (sq.sqrt() + 1e-6), max=1.0)
        for g in grads:
            g.mul_(scale.reshape(-1, *([1] * (g.dim() - 1))))

    def update(self, batch: TensorDict, noise: torch.Tensor) -> torch.Tensor:
        """One gradient step of every agent; returns the losses and α, [5, K] (LOSS_KEYS)."""
        inputs = update_inputs(batch, noise).to(self.device)
        if self.compile_seconds is None and self.mode != "off":
            t0 = time.perf_counter()
            out = self._step(inputs)
            self.compile_seconds = time.perf_counter() - t0
        else:
            out = self._step(inputs)
        self.updates += 1
        return out

    # ------------------------------------------------------------------ acting, state
    def policy_weights(self) -> TensorDict:
        """The actors' parameters and statistics [K], on the CPU (what collectors load)."""
        return (
            TensorDict(
                {
                    "params": self.params["actor"].detach(),
                    "stats": self.stats.get("actor", TensorDict({}, [self.K])),
                },
                [self.K],
            )
            .to("cpu")
            .clone()
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything to go on from, as CPU tensors (a CPU-only driver or evaluator loads it)."""
        optim = self.optim.state_dict()
        optim["state"] = {
            i: {k: v.detach().to("cpu").clone() if torch.is_tensor(v) else v for k, v in st.items()}
            for i, st in optim["state"].items()
        }
        return {
            "params": self.params.detach().to("cpu").clone(),
            "stats": self.stats.to("cpu").clone(),
            "target_v": self.target_v.detach().to("cpu").clone(),
            "log_alpha": self.log_alpha.detach().to("cpu").clone(),
            "optim": optim,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            for dst, src in (
                (self.params, state["params"]),
                (self.stats, state["stats"]),
                (self.target_v, state["target_v"]),
            ):
                for a, b in zip(dst.values(True, True), src.to(self.device).values(True, True)):
                    a.copy_(b)
            self.log_alpha.copy_(state["log_alpha"].to(self.device))
        self.optim.load_state_dict(state["optim"])
        self.updates = int(state["updates"])


def _full(t: torch.Tensor) -> torch.Tensor:
    """``t`` in float32 if autocast left it in half precision, else ``t`` itself."""
    return t.float() if t.dtype in (torch.bfloat16, torch.float16) else t


def update_inputs(batch: TensorDict, noise: torch.Tensor) -> TensorDict:
    """What one update reads, as one TensorDict [K, B]: the batch's entries (not copied) and
    the policy noise ε [K, B, 1] under ``"noise"``."""
    inputs = batch.copy()
    inputs["noise"] = noise
    return inputs


def stacked_policy(
    weights: TensorDict, net: NetConfig, obs: torch.Tensor, noise: torch.Tensor | None = None
) -> torch.Tensor:
    """Actions [K, N, 1] of the policies in ``weights`` (:meth:`StackedSAC.policy_weights`)
    for observations [K, N, ...]: sampled with ε = ``noise``, or deterministic tanh(μ)."""
    with torch.no_grad():
        stats = weights["stats"] if net.batch_norm else None
        mu, log_std = S.actor(weights["params"], obs, net, stats, training=False)
        if noise is None:
            return torch.tanh(mu)
        return S.tanh_normal_sample(mu, log_std, noise)[0]
