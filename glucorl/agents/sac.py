"""Soft actor-critic in its first form (Haarnoja et al. 2018; SPEC §6) on TorchRL's SACLoss.

TorchRL's ``SACLoss`` becomes the value-network form when given ``value_network``. Where its
defaults differ from SPEC §6, and what is chosen here:

* ``num_qvalue_nets`` defaults to 2 (clipped double Q, each Q net trained on half of the
  batch); SPEC §6 has one soft Q: ``num_qvalue_nets=1``.
* ``delay_qvalue`` defaults to True, which makes the V target use a slowly updated Q; SPEC
  uses the current Q in V's target: ``delay_qvalue=False``. ``delay_actor=False`` (the default)
  samples ã from the current policy. ``delay_value=True``: the target V of the Q target,
  soft-updated with τ = 0.005 (``SoftUpdate``).
* ``loss_function="smooth_l1"`` (Huber) is used for both Q and V (SPEC says Huber for Q;
  TorchRL applies the same distance to V).
* ``target_entropy`` defaults to "auto" (−action dims, counting batch dims unless given the
  per-env spec); SPEC: −1, given explicitly. α is learned (``fixed_alpha=False``), α₀ = 1.
* TorchRL has no policy regulariser: ``GlucoseSACLoss`` adds 1e-3·(mean(μ²) + mean(log σ²))
  to the actor loss (SPEC §6), from the same forward pass of the actor.
* The GRU critics do not run under ``vmap``: ``deactivate_vmap=True``.
* Rewards are not scaled unless the preset says so (the ``laptop`` preset does, documented
  there).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.objectives import SACLoss, SoftUpdate


@dataclass(frozen=True)
class SACConfig:
    gamma: float = 0.99
    lr: float = 3e-4
    tau: float = 0.005
    target_entropy: float = -1.0
    alpha_init: float = 1.0
    policy_reg: float = 1e-3
    grad_clip: float | None = None


class GlucoseSACLoss(SACLoss):
    """SACLoss (value-network form) plus the policy mean/log-std regulariser of SPEC §6."""

    policy_reg: float = 1e-3

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        loss, meta = super().actor_loss(tensordict)
        if self.policy_reg:
            with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
                td = self.actor_network.module[0](tensordict.select(*self.actor_network.in_keys).copy())
            loc, scale = td.get("loc"), td.get("scale")
            loss = loss + self.policy_reg * (loc.pow(2).mean() + torch.log(scale).pow(2).mean())
        return loss, meta


class SAC:
    """Loss, optimisers (Adam, one per network and one for α) and the target update."""

    def __init__(self, actor, qvalue, value, cfg: SACConfig):
        self.cfg = cfg
        self.loss = GlucoseSACLoss(actor, qvalue, value_network=value, num_qvalue_nets=1,
                                   loss_function="smooth_l1", alpha_init=cfg.alpha_init,
                                   fixed_alpha=False, target_entropy=cfg.target_entropy,
                                   delay_actor=False, delay_qvalue=False, delay_value=True,
                                   deactivate_vmap=True)
        self.loss.policy_reg = cfg.policy_reg
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.target = SoftUpdate(self.loss, tau=cfg.tau)
        self.actor, self.qvalue, self.value = actor, qvalue, value
        lp = self.loss
        self.optims = {
            "actor": torch.optim.Adam(lp.actor_network_params.values(True, True), lr=cfg.lr),
            "qvalue": torch.optim.Adam(lp.qvalue_network_params.values(True, True), lr=cfg.lr),
            "value": torch.optim.Adam(lp.value_network_params.values(True, True), lr=cfg.lr),
            "alpha": torch.optim.Adam([lp.log_alpha], lr=cfg.lr),
        }

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step of every network on ``batch``; returns the losses."""
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_value"] + out["loss_alpha"]
        for opt in self.optims.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        if self.cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.grad_clip)
        for opt in self.optims.values():
            opt.step()
        self.target.step()
        return {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "loss_value", "loss_alpha", "alpha")}

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(),
                "optims": {k: o.state_dict() for k, o in self.optims.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        for k, o in self.optims.items():
            o.load_state_dict(state["optims"][k])
