"""Learner actor of a run group: the stacked SAC of ``glucorl.agents.sac`` for K runs, with
the group's replay data (``glucorl.agents.replay``) in the same process.

The replay buffer lives with the learner because each update samples K × 256 transitions:
``learn(32)`` would move ~200 MB (laptop preset, K = 30) from a separate buffer actor per
call, while the collectors' writes are ~200 KB per environment step. Collectors' batches
reach it as ObjectRefs forwarded by the driver (``add``), so the data never passes through
the driver's memory either.

``learn(n)`` samples n·B indices at once (uniform with replacement: n independent batches
of B for every run), does n updates and returns the per-run losses and the new policy
weights (with ``num_returns=2``: the weights' ObjectRef goes to the collectors' next calls).
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict

from glucorl.agents import replay
from glucorl.agents.config import TrainConfig
from glucorl.agents.sac import LOSS_KEYS, StackedSAC


class LearnerWorker:
    """K runs' networks, optimiser, temperatures and replay data on ``cfg.device``.

    init: (params, stats) stacked networks to start from; seed: the learner's torch seed
    (its policy noise and batch indices); resume: a :meth:`snapshot` to go on from.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        init: tuple[TensorDict, TensorDict],
        *,
        seed: int,
        resume: dict | None = None,
        threads: int = 1,
    ):
        torch.set_num_threads(threads)
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.sac = StackedSAC(*init, cfg.net, cfg.sac, self.device)
        self.K = self.sac.K
        self.buffer = replay.make_buffer(cfg.buffer_size, self.device)
        torch.manual_seed(int(seed))  # this process's RNG: the sampler's indices, the noise
        if resume is not None:
            self.sac.load_state_dict(resume["sac"])
            torch.set_rng_state(resume["rng"])
            if resume.get("cuda_rng") is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state(resume["cuda_rng"], self.device)

    def pid(self) -> int:
        """This actor's process id (tests and ``bench/chaos.py`` kill it by id)."""
        return os.getpid()

    # ------------------------------------------------------------------ data
    def add(self, data: TensorDict) -> int:
        """Append transitions [n, K]; returns the buffer's write count."""
        if data.shape[-1] != self.K:
            raise ValueError(f"transitions for {data.shape[-1]} runs, the group has {self.K}")
        self.buffer.extend(data.to(self.device))
        return self.write_count()

    def write_count(self) -> int:
        return int(self.buffer.write_count)

    def rows(self, start: int, stop: int) -> TensorDict:
        """Transitions written [start, stop) (write counts; the newest ``buffer_size`` only)."""
        idx = torch.arange(start, stop) % self.cfg.buffer_size
        return self.buffer.storage[idx].to("cpu")

    # ------------------------------------------------------------------ learning
    def learn(self, n: int) -> tuple[dict[str, Any], TensorDict]:
        B, K = self.cfg.batch_size, self.K
        data = replay.expand(self.buffer.sample(batch_size=n * B))  # [n·B, K]
        data = data.reshape(n, B, K).permute(0, 2, 1)  # [n, K, B]
        noise = torch.randn((n, K, B, 1), device=self.device)
        out = None
        for i in range(n):
            out = self.sac.update(data[i], noise[i])
        losses = {k: out[j].tolist() for j, k in enumerate(LOSS_KEYS)}
        return {
            "losses": losses,
            "updates": self.sac.updates,
            "compile_seconds": self.sac.compile_seconds,
        }, self.weights()

    def weights(self) -> TensorDict:
        """The policies' weights [K] on the CPU (what collectors and evaluators load)."""
        return self.sac.policy_weights()

    def snapshot(self) -> dict[str, Any]:
        """Everything a resumed group needs from the learner (networks, target V, optimiser,
        temperatures, RNG), as CPU tensors; ``write_count`` says how much data it has seen."""
        cuda_rng = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        return {
            "sac": self.sac.state_dict(),
            "rng": torch.get_rng_state(),
            "cuda_rng": cuda_rng,
            "updates": self.sac.updates,
            "write_count": self.write_count(),
            "pid": os.getpid(),
        }
