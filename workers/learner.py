"""Learner actor: SAC updates (``glucorl.agents.sac``) on batches from the run's replay buffer.

``learn(n)`` samples ``n`` batches in one round trip to the buffer actor (uniform sampling
with replacement, so one draw of n·B rows is n independent batches of B), does ``n``
updates and returns the losses and the new policy weights. The driver calls it with
``num_returns=2`` and forwards the weights' ObjectRef to the collectors, which is how the
learner publishes its weights: through Ray's object store, never via the driver's memory.
"""
from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict

from glucorl.agents.config import TrainConfig
from glucorl.agents.networks import make_modules
from glucorl.agents.sac import SAC
from glucorl.agents.train import load_into


class LearnerWorker:
    """The networks, optimisers and temperature of one run, on ``cfg.device``."""

    def __init__(self, cfg: TrainConfig, buffer, *, seed: int, source: dict | None = None,
                 resume: dict | None = None, threads: int = 1):
        torch.set_num_threads(threads)
        torch.manual_seed(seed)
        self.cfg, self.buffer = cfg, buffer
        self.modules = make_modules(cfg.net, cfg.env.obs_shape)
        if source is not None:  # RL-Trans: start from a trained source patient's networks
            load_into(self.modules, source, cfg)
        self.modules = [m.to(cfg.device) for m in self.modules]
        self.sac = SAC(*self.modules, cfg.sac)
        self.updates = 0
        if resume is not None:
            self.sac.load_state_dict(resume["sac"])
            self.updates = int(resume["updates"])
            torch.set_rng_state(resume["rng"])

    def weights(self) -> TensorDict:
        """The policy's weights on the CPU (what collectors and evaluators load)."""
        return TensorDict.from_module(self.modules[0]).data.to("cpu").clone()

    def learn(self, n: int) -> tuple[dict[str, float], TensorDict]:
        B = self.cfg.batch_size
        data = self.buffer.sample(batch_size=n * B).to(self.cfg.device).reshape(n, B)
        losses: dict[str, float] = {}
        for i in range(n):
            losses = self.sac.update(data[i])
        self.updates += n
        return {**losses, "updates": self.updates}, self.weights()

    def snapshot(self) -> dict[str, Any]:
        """Everything a resumed run needs from the learner (networks, optimisers, α, RNG)."""
        actor, qvalue, value = self.modules
        return {"updates": self.updates, "rng": torch.get_rng_state(),
                "sac": self.sac.state_dict(), "pid": os.getpid(),
                "modules": {"actor": actor.state_dict(), "qvalue": qvalue.state_dict(),
                            "value": value.state_dict()}}
