"""Networks of the SAC agents (protocol §6) and their TorchRL wrappers.

GRU (paper): the observation [*, 2, 48] (scaled CGM and insulin windows, see glucorl.envs)
is read as a sequence of 48 steps of 2 channels by a GRU (``layers`` × ``hidden``); the last
step's output feeds a linear head. Q reads the action as a third channel repeated along the
window. MLP (Oracle, and the laptop preset's fast variant): two hidden layers with ReLU (no
normalisation, as the authors' rlkit ``FlattenMlp``; BatchNorm after each hidden layer with
``batch_norm``) over the flattened observation (and the action for Q); of a window
with the patient context ([2 + 7, 48], channels 2… constant along it) the MLP reads the two
windows and the context once (:func:`mlp_input`: 96 + 7 inputs, not 9 × 48).

The actor outputs (mu, log_std), log_std clamped to [-20, 2]; the action is tanh of a
sample of N(mu, std) (TorchRL's TanhNormal on (-1, 1)); at test time the action is tanh(mu).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from glucorl.validation import check, flags, ints

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


@dataclass(frozen=True)
class NetConfig:
    kind: str = "gru"  #: gru (paper) or mlp
    hidden: int = 128
    layers: int = 2
    batch_norm: bool = False  #: MLP only; off in every preset (the authors' Oracle has none)

    def __post_init__(self) -> None:
        if self.kind not in ("gru", "mlp"):
            raise ValueError(f"unknown network kind {self.kind!r}; valid: gru, mlp")
        check(self, {**ints(self, 1, "hidden", "layers"), **flags(self, "batch_norm")})


def mlp_input(obs: Tensor, obs_shape: tuple[int, ...]) -> Tensor:
    """The MLP's input [*, D] of observations [*, *obs_shape]: flattened; of a window whose
    channels after the first two are the constant patient context, the CGM and insulin windows
    and the context's last column (the same numbers, 48 times fewer inputs)."""
    lead = obs.shape[: obs.dim() - len(obs_shape)]
    if len(obs_shape) == 2 and obs_shape[0] > 2:
        return torch.cat([obs[..., :2, :].reshape(*lead, -1), obs[..., 2:, -1]], -1)
    return obs.reshape(*lead, -1)


class Encoder(nn.Module):
    """[*, C, T] (GRU) or [*, D] (MLP) → features [*, hidden]."""

    def __init__(self, cfg: NetConfig, obs_shape: tuple[int, ...], extra: int = 0):
        super().__init__()
        self.cfg = cfg
        self.obs_shape = tuple(obs_shape)
        if cfg.kind == "gru":
            if len(obs_shape) != 2:
                raise ValueError("the GRU networks need a [channels, window] observation")
            self.rnn = nn.GRU(obs_shape[0] + extra, cfg.hidden, cfg.layers, batch_first=True)
        else:
            d = mlp_input(torch.zeros(1, *self.obs_shape), self.obs_shape).shape[-1] + extra
            layers: list[nn.Module] = []
            for i in range(cfg.layers):
                layers.append(nn.Linear(d if i == 0 else cfg.hidden, cfg.hidden))
                if cfg.batch_norm:
                    layers.append(nn.BatchNorm1d(cfg.hidden))
                layers.append(nn.ReLU())
            self.mlp = nn.Sequential(*layers)

    def forward(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        if self.cfg.kind == "gru":
            x = obs.transpose(-1, -2)  # [*, T, C]
            if action is not None:
                x = torch.cat([x, action.unsqueeze(-2).expand(*x.shape[:-1], action.shape[-1])], -1)
            lead = x.shape[:-2]
            out, _ = self.rnn(x.reshape(-1, *x.shape[-2:]))
            return out[:, -1].reshape(*lead, -1)
        x = mlp_input(obs, self.obs_shape)
        if action is not None:
            x = torch.cat([x, action], -1)
        lead = x.shape[:-1]
        return self.mlp(x.reshape(-1, x.shape[-1])).reshape(*lead, -1)


class ActorNet(nn.Module):
    """obs → (loc, scale) of the pre-tanh Gaussian."""

    def __init__(self, cfg: NetConfig, obs_shape: tuple[int, ...]):
        super().__init__()
        self.enc = Encoder(cfg, obs_shape)
        self.head = nn.Linear(cfg.hidden, 2)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        mu, log_std = self.head(self.enc(obs)).chunk(2, -1)
        log_std = torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)
        return mu, log_std.exp()


class QNet(nn.Module):
    def __init__(self, cfg: NetConfig, obs_shape: tuple[int, ...]):
        super().__init__()
        self.enc = Encoder(cfg, obs_shape, extra=1)
        self.head = nn.Linear(cfg.hidden, 1)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        return self.head(self.enc(obs, action))


class VNet(nn.Module):
    def __init__(self, cfg: NetConfig, obs_shape: tuple[int, ...]):
        super().__init__()
        self.enc = Encoder(cfg, obs_shape)
        self.head = nn.Linear(cfg.hidden, 1)

    def forward(self, obs: Tensor) -> Tensor:
        return self.head(self.enc(obs))


def make_modules(cfg: NetConfig, obs_shape: tuple[int, ...]):
    """(actor, qvalue, value) TorchRL modules reading ``observation`` (and ``action``)."""
    actor_net = ActorNet(cfg, obs_shape)
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        spec=Bounded(-1.0, 1.0, shape=(1,)),
        return_log_prob=False,
    )
    qvalue = ValueOperator(QNet(cfg, obs_shape), in_keys=["observation", "action"])
    value = ValueOperator(VNet(cfg, obs_shape), in_keys=["observation"])
    return actor, qvalue, value


def deterministic_action(actor: ProbabilisticActor, obs: Tensor) -> Tensor:
    """tanh(mu): the test-time action of protocol §6, [*, 1]."""
    net: ActorNet = actor.module[0].module
    was_training = net.training
    net.eval()
    try:
        return torch.tanh(net(obs)[0])
    finally:
        net.train(was_training)
