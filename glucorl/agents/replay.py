"""Replay data of a group of K runs: one TorchRL ``ReplayBuffer`` whose every element holds
one transition of each run, ``[K]``.

All runs of a group collect at the same rate (the same rollouts per run, stepped together),
so transition i of every run is written at once, and a sampled index gives each run a
transition of its own data: sampling B indices uniformly gives every run a uniform batch of
B over its own replay data (the runs share only the draw of the indices, never data).

A transition is stored compactly: the observation window (2 × 48) and only the newest step of
the next window (``next_step``, [2]); the next observation is the window shifted by one
step, rebuilt by :func:`expand` when sampling. This halves the memory of the buffer (the
laptop preset's 30 runs × 300,000 transitions take ~3.6 GB instead of 7.2). Observations that
are not windows (Oracle's 13 states) keep ``next_observation`` whole.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.data.replay_buffers.writers import RoundRobinWriter


def compact(
    obs: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_obs: torch.Tensor,
    window: bool,
) -> TensorDict:
    """Transitions (leading shape that of ``reward`` without its last dim) in the stored form;
    ``window``: the observation is a [C, T] window (its next one is the shift by one step)."""
    td = {"observation": obs, "action": action, "reward": reward, "terminated": terminated}
    if window:
        if not torch.equal(obs[..., 1:], next_obs[..., :-1]):
            raise ValueError("next observation is not the observation window shifted by one step")
        td["next_step"] = next_obs[..., -1]
    else:
        td["next_observation"] = next_obs
    return TensorDict(td, reward.shape[:-1])


def expand(batch: TensorDict) -> TensorDict:
    """The sampled transitions with ``next_observation`` rebuilt from ``next_step``."""
    if "next_step" in batch.keys():
        obs = batch["observation"]
        nxt = torch.cat([obs[..., 1:], batch["next_step"].unsqueeze(-1)], -1)
        batch = batch.exclude("next_step")
        batch.set("next_observation", nxt)
    return batch


def make_buffer(capacity: int, device: str | torch.device = "cpu") -> ReplayBuffer:
    """A TorchRL buffer of ``capacity`` elements (each [K]), uniform sampling with
    replacement, storage on ``device``.

    The buffer lives in one process (the learner's), so its storage and writer keep their
    counters as plain numbers (``compilable=True``) instead of ``multiprocessing.Value``s:
    each of those holds a named semaphore, which the process's resource tracker then
    unlinked a second time at exit (``KeyError: '/mp-…'`` tracebacks from a Ray worker)."""
    return ReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device, compilable=True),
        sampler=RandomSampler(),
        writer=RoundRobinWriter(compilable=True),
    )
