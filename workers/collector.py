"""Collector actor of a run group: the rollouts of all K runs in one batched environment.

One TorchRL ``GlucoseEnv`` holds ``rows`` rollouts of each of the group's K runs (any mix of
patients is one simulator batch; an rl-pop run's rows cycle through its training patients,
row i of the run — this collector's rows start at ``row_offset`` — being patient
i mod len(patients), so a run's collectors together hold every patient equally often); each
run's rows take training seeds from that run's own stream (its seed base, from its cursor on). The stacked policy of the group acts for every
row at once (``glucorl.agents.sac.stacked_policy``: row block k uses run k's weights,
BatchNorm in eval mode), with ε drawn from this actor's seeded torch RNG. The loop is
TorchRL's ``EnvBase.step_and_maybe_reset`` (partial resets of the rows that ended) without a
``Collector`` around it: at K × 8 rollouts a step costs about what the simulator costs.

``collect(weights, steps, cursors)`` runs ``steps`` environment steps and returns, with
``num_returns=2``, the counters (per run) and the transitions [steps·rows, K] in the replay
form of ``glucorl.agents.replay``: the driver forwards that ObjectRef to the learner.

Why not TorchRL's ``RayCollector``: its weight sync registers a receiver on each remote
collector once, at construction, so a collector that Ray restarts would keep its initial
weights; here the weights (an ObjectRef) travel with every call, so a restart is harmless.
The seed cursors travel the same way: a restarted collector continues its seed ranges.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict

from glucorl.agents import replay
from glucorl.agents.config import TrainConfig
from glucorl.agents.sac import stacked_policy
from glucorl.envs import GlucoseEnv


class CollectorWorker:
    """``rows`` rollouts of each run of ``runs`` ((patient, seed base) per run), training seeds
    from ``first_seeds[k]`` on for run k.

    random_frames: uniform random actions for this many frames per run first (skipped after
    a restart, when the group is already past them); seed: this actor's torch seed.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        runs: list[tuple[str, int]],
        *,
        rows: int,
        first_seeds: list[int],
        random_frames: int,
        seed: int,
        threads: int = 1,
        row_offset: int = 0,
    ):
        import ray

        torch.set_num_threads(threads)
        torch.manual_seed(int(seed))
        # False outside an actor (a benchmark or test drives the class in-process)
        self.reconstructed = (
            ray.is_initialized()
            and ray.get_runtime_context().worker.mode == ray.WORKER_MODE
            and ray.get_runtime_context().was_current_actor_reconstructed
        )
        self.cfg, self.K, self.rows = cfg, len(runs), int(rows)
        self.window = len(cfg.env.obs_shape) == 2
        patients = []
        for p, _ in runs:
            names = cfg.run_patients(p)
            patients += [names[(row_offset + j) % len(names)] for j in range(self.rows)]
        streams = [k for k in range(self.K) for _ in range(self.rows)]
        self.env = GlucoseEnv(
            patients,
            cfg.env,
            seed_base=[b for _, b in runs],
            seed_pool="train",
            first_seed=first_seeds,
            streams=streams,
        )
        self.random_left = 0 if self.reconstructed else int(random_frames)
        self.td = None

    def collect(
        self, weights: TensorDict, steps: int, seed_cursors: list[int]
    ) -> tuple[dict[str, Any], TensorDict]:
        """Run ``steps`` environment steps of every row with the policies in ``weights``."""
        env, K, n = self.env, self.K, self.rows
        # after a restart: never replay seeds the group has used
        env.seed_cursors = [max(a, b) for a, b in zip(env.seed_cursors, seed_cursors)]
        if self.td is None:
            self.td = env.reset()
        keys = ("observation", "action", "reward", "terminated", "next_observation")
        out: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
        done = torch.zeros(K * n, dtype=torch.int64)
        terminated = torch.zeros(K * n, dtype=torch.int64)
        for _ in range(steps):
            obs = self.td["observation"]
            if self.random_left > 0:
                action = torch.rand(K * n, 1) * 2 - 1
                self.random_left -= n
            else:
                noise = torch.randn(K, n, 1)
                action = stacked_policy(
                    weights, self.cfg.net, obs.reshape(K, n, *obs.shape[1:]), noise
                ).reshape(K * n, 1)
            self.td.set("action", action)
            step, self.td = env.step_and_maybe_reset(self.td)
            nxt = step["next"]
            for k, v in (
                ("observation", obs),
                ("action", action),
                ("reward", nxt["reward"]),
                ("terminated", nxt["terminated"]),
                ("next_observation", nxt["observation"]),
            ):
                out[k].append(v)
            done += nxt["done"][:, 0]
            terminated += nxt["terminated"][:, 0]
        # [steps, K·n, ...] → [steps·n, K, ...]: element i holds one transition of every run
        cols = {
            k: torch.stack(v)
            .reshape(steps, K, n, *v[0].shape[1:])
            .transpose(1, 2)
            .reshape(steps * n, K, *v[0].shape[1:])
            for k, v in out.items()
        }
        data = replay.compact(
            cols["observation"],
            cols["action"],
            cols["reward"],
            cols["terminated"],
            cols["next_observation"],
            self.window,
        )
        per_run = lambda t: t.reshape(K, n).sum(1).tolist()  # noqa: E731
        rewards = cols["reward"].sum((0, 2)).tolist()
        counters = {
            "frames": steps * n,
            "reward": rewards,
            "episodes": per_run(done),
            "terminated": per_run(terminated),
            "seed_cursors": env.seed_cursors,
            "pid": os.getpid(),
            "reconstructed": self.reconstructed,
        }
        return counters, data
