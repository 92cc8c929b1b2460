"""Collector actor: many rollouts of one patient in one batched TorchRL environment.

Each ``collect`` call brings the current policy weights (an ObjectRef from the learner,
resolved by Ray), runs TorchRL's ``Collector`` for a few batches and extends the run's
replay buffer directly; only counters come back to the driver.

Why not TorchRL's ``RayCollector``: its weight sync registers a receiver on each remote
collector once, at construction, so a collector that Ray restarts after a crash would keep
its initial weights; here the weights travel with every call, so a restart is harmless.
The seed cursor travels the same way: a restarted collector continues its seed range.
"""
from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from glucorl.agents.config import TrainConfig
from glucorl.agents.networks import make_modules
from glucorl.envs import GlucoseEnv


class CollectorWorker:
    """``n_envs`` parallel rollouts of ``patient`` with training seeds from ``first_seed`` on.

    ``random_frames``: uniform random actions for this many frames first (skipped after a
    restart, when the run is already past them).
    """

    def __init__(self, cfg: TrainConfig, patient: str, buffer, *, n_envs: int, first_seed: int,
                 random_frames: int, threads: int = 1):
        import ray

        torch.set_num_threads(threads)
        self.reconstructed = ray.get_runtime_context().was_current_actor_reconstructed
        self.buffer = buffer
        self.env = GlucoseEnv([patient] * n_envs, cfg.env, seed_base=cfg.seed_base, pool="train",
                              first_seed=first_seed)
        self.policy = make_modules(cfg.net, cfg.env.obs_shape)[0]
        self.collector = Collector(self.env, self.policy, frames_per_batch=n_envs * cfg.frames_per_batch,
                                   total_frames=-1,
                                   init_random_frames=0 if self.reconstructed else random_frames,
                                   exploration_type=ExplorationType.RANDOM,
                                   auto_register_policy_transforms=False)
        self._it = iter(self.collector)

    def collect(self, weights: TensorDictBase, batches: int = 1, seed_cursor: int = 0) -> dict[str, Any]:
        """Run ``batches`` collector batches with ``weights``; returns frames, summed reward,
        episodes ended (and how many by termination), the seed cursor and this process's pid."""
        self.collector.update_policy_weights_(weights)
        if self.env.seed_cursor < seed_cursor:  # after a restart: do not replay used seeds
            self.env.seed_cursor = seed_cursor
        frames, reward, episodes, terminated = 0, 0.0, 0, 0
        for _ in range(batches):
            data = next(self._it).reshape(-1)
            self.buffer.extend(data)
            frames += data.numel()
            reward += float(data["next", "reward"].sum())
            episodes += int(data["next", "done"].sum())
            terminated += int(data["next", "terminated"].sum())
        return {"frames": frames, "reward": reward, "episodes": episodes, "terminated": terminated,
                "seed_cursor": self.env.seed_cursor, "pid": os.getpid(),
                "reconstructed": self.reconstructed}

    def shutdown(self) -> None:
        self.collector.shutdown()
