"""One training run (a patient × a restart) driven as an event loop over its Ray actors.

    collectors ──extend──▶ replay buffer (TorchRL RayReplayBuffer) ◀──sample── learner
         ▲                                                                  │
         └───────────── policy weights (ObjectRef from learn()) ◀───────────┘

The driver keeps the learner at ``cfg.utd`` updates per collected transition (after the
``random_frames``): a collector is given its next batch only while the learner is less than
one batch per collector behind, and the learner is kept two ``learn(chunk)`` calls ahead.
An epoch ends when one training episode per rollout has been collected (``episode_steps ×
n_envs`` frames); neither collection nor learning stops for it. The learner's snapshot is
queued behind its ``learn`` calls, so it is one consistent point (the few updates still owed
then, at most one batch per collector, are owed in the saved state too). Then:

    checkpoints/epoch_XXXX.pt   the policy (format glucorl-policy-1), atomically
    state/buffer_XXXX.pt        the transitions written to the buffer since the last epoch
                                (shards older than the newest ``buffer_size`` are deleted)
                                (collectors write directly, so this includes the batches
                                under way: ``buffer_rows`` ≥ ``frames``, by at most one
                                collector call each)
    state/state.pt              learner (networks, optimisers, α, RNG), counters, seed
                                cursors, pending records: written last, atomically

and the checkpoint goes to the evaluator pool; its record joins ``epochs.json`` when the
validation (and test) figures come back, so the learner never waits for evaluation.
Resuming reads state.pt, refills the buffer from the shards (the newest ``buffer_size``
transitions), re-submits the evaluations that had not come back, and goes on with the next
epoch. A collector that dies is restarted by Ray (``max_restarts``) and given its batch
again with the current weights and its seed cursor.
"""
from __future__ import annotations

import dataclasses
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable

import torch

from glucorl.agents.config import TrainConfig
from glucorl.agents.train import (atomic_torch_save, learning_curve, load_torch_file,
                                  save_policy_states, select_epoch)
from glucorl.io import atomic_write_json
from glucorl.seeds import POOL_SIZE

from workers.collector import CollectorWorker
from workers.learner import LearnerWorker
from workers.loop import RETRY_S

STATE_FORMAT = "glucorl-run-state-1"
COLLECT_FRAMES = 256      #: frames per collector call (a few TorchRL batches)


class RunStateError(ValueError):
    """A run folder whose saved state cannot be used (corrupt, another config)."""


@dataclasses.dataclass(frozen=True)
class Resources:
    """Logical Ray resources of each actor of a run (fractions share a small machine)."""

    learner_cpus: float = 1.0
    learner_gpus: float = 0.0
    collector_cpus: float = 1.0
    max_restarts: int = 10        #: Ray restarts of a collector before the run fails


def _replay_buffer_cls():
    from torchrl.data import ReplayBuffer

    class GlucoseReplayBuffer(ReplayBuffer):
        """TorchRL's ReplayBuffer; a one-line repr, which Ray uses as the actor's log prefix."""

        def __repr__(self) -> str:
            return "ReplayBuffer"

    return GlucoseReplayBuffer


def split(n: int, parts: int) -> list[int]:
    """``n`` rollouts over ``parts`` collectors, as evenly as possible."""
    return [n // parts + (k < n % parts) for k in range(parts)]


def load_state(path: Path) -> dict[str, Any]:
    return load_torch_file(path, STATE_FORMAT, RunStateError, "run state")


class RunDriver:
    """Drives one run in the job's ``loop`` (workers.loop.Loop); ``pool`` is the evaluator
    pool; ``done(driver)`` is called once every epoch is trained and evaluated."""

    def __init__(self, cfg: TrainConfig, patient: str, restart: int, out: Path, *,
                 collectors: int, resources: Resources, pool, loop,
                 done: Callable[["RunDriver"], None], source: dict | None = None,
                 on_epoch: Callable[["RunDriver", dict], None] | None = None):
        self.cfg, self.patient, self.restart, self.out = cfg, patient, restart, out
        self.n_collectors = min(collectors, cfg.n_envs)
        self.resources, self.pool, self.loop, self.done_cb = resources, pool, loop, done
        self.watch = loop.watch
        self.source, self.on_epoch = source, on_epoch
        self.name = f"{patient} r{restart}"
        self.records: list[dict[str, Any]] = []
        self.pending: dict[int, dict[str, Any]] = {}   # epoch -> training record awaiting eval
        self.finished = False
        self.collector_restarts = 0

    # ------------------------------------------------------------------ start / resume
    def start(self) -> None:
        import ray
        from torchrl.data import LazyTensorStorage, RayReplayBuffer
        from torchrl.data.replay_buffers.samplers import RandomSampler

        cfg, res = self.cfg, self.resources
        (self.out / "checkpoints").mkdir(parents=True, exist_ok=True)
        (self.out / "state").mkdir(parents=True, exist_ok=True)
        if not (self.out / "config.json").exists():
            atomic_write_json(self.out / "config.json", {"config": cfg.to_dict(), "patient": self.patient,
                                                         "restart": self.restart})
        state_path = self.out / "state" / "state.pt"
        state = load_state(state_path) if state_path.exists() else None
        if (self.out / "epochs.json").exists():
            import json
            self.records = json.loads((self.out / "epochs.json").read_text())
        self.epoch = state["epoch"] if state else 0            # next epoch to train
        self.frames = state["frames"] if state else 0
        self.elapsed0 = state["elapsed_s"] if state else 0.0   # training seconds before now
        self.learn_from = state["learn_from"] if state else None
        self.training_done = state["training_done"] if state else False
        self.n_shards = state["shards"] if state else 0
        self.shard_rows: dict[int, int] = dict(state["shard_rows"]) if state else {}  # kept shards
        self.collector_restarts = state.get("collector_restarts", 0) if state else 0
        self.rows0 = state["buffer_rows"] if state else 0   # transitions in the shards
        done_epochs = {r["epoch"] for r in self.records}
        self.pending = {e: r for e, r in (state["pending"] if state else {}).items() if e not in done_epochs}
        cursors = state["seed_cursors"] if state else None
        self.updates = state["learner"]["updates"] if state else 0
        self.updates0 = self.updates
        self.t0 = time.monotonic()
        self.collectors, self.learner, self.buffer = [], None, None
        if self.training_done:  # only evaluations were left
            for epoch, rec in sorted(self.pending.items()):
                self._evaluate(epoch, rec, self._checkpoint_weights(epoch))
            self._maybe_finish()
            return

        self.buffer = RayReplayBuffer(storage=partial(LazyTensorStorage, cfg.buffer_size),
                                      sampler=RandomSampler, replay_buffer_cls=_replay_buffer_cls(),
                                      remote_config={"num_cpus": 0, "max_restarts": 0})
        self._refill()
        threads = max(1, int(res.learner_cpus))
        self.learner = ray.remote(LearnerWorker).options(
            num_cpus=res.learner_cpus, num_gpus=res.learner_gpus, max_restarts=0).remote(
            cfg, self.buffer.client(), seed=1000 * cfg.seed_base + self.restart,
            source=self.source, resume=state["learner"] if state else None, threads=threads)
        self.weights = self.learner.weights.remote()
        self.in_flight_updates = 0
        self.learn_calls = 0
        self.snapshot_due = False

        # collectors: disjoint ranges of the training seed pool, continued on resume; with
        # another number of collectors, new ranges above every seed used so far
        sizes = split(cfg.n_envs, self.n_collectors)
        if cursors and len(cursors) == self.n_collectors:
            self.cursors = list(cursors)
        else:
            base = max(cursors) if cursors else 0
            stride = (POOL_SIZE - base) // self.n_collectors
            self.cursors = [base + k * stride for k in range(self.n_collectors)]
        random_each = 0 if self.frames >= cfg.random_frames else cfg.random_frames // self.n_collectors
        remote = ray.remote(CollectorWorker).options(
            num_cpus=res.collector_cpus, max_restarts=res.max_restarts, max_task_retries=0)
        self.collectors = [remote.remote(cfg, self.patient, self.buffer.client(), n_envs=n,
                                         first_seed=self.cursors[k], random_frames=random_each)
                           for k, n in enumerate(sizes)]
        self.batches = [max(1, COLLECT_FRAMES // (n * cfg.frames_per_batch)) for n in sizes]
        self.frames_per_call = [b * n * cfg.frames_per_batch for b, n in zip(self.batches, sizes)]
        self.pids: dict[int, int] = {}
        self.alive = set(range(self.n_collectors))
        self.parked: set[int] = set()
        self.epoch_frames = self.epoch_reward = 0.0
        self.epoch_episodes = self.epoch_terminated = 0
        self.t_epoch = time.monotonic()
        self.losses: dict[str, float] = {}

        for epoch, rec in sorted(self.pending.items()):  # evaluations that had not come back
            self._evaluate(epoch, rec, self._checkpoint_weights(epoch))
        for k in range(self.n_collectors):
            self._collect(k)

    def _refill(self) -> None:
        """Put back the newest ``buffer_size`` transitions of the saved shards."""
        shards = []
        kept = 0
        for i in sorted(self.shard_rows, reverse=True):
            if kept >= self.cfg.buffer_size:
                break
            td = load_torch_file(self.out / "state" / f"buffer_{i:04d}.pt", None, RunStateError,
                                 "replay-buffer shard")
            shards.append(td)
            kept += td.shape[0]
        if shards:
            data = torch.cat(shards[::-1])[-self.cfg.buffer_size:]
            for start in range(0, data.shape[0], 50_000):
                self.buffer.extend(data[start:start + 50_000])
        self.written = self.buffer.write_count    # buffer rows already in shards
        self.wc0 = self.written

    # ------------------------------------------------------------------ event handlers
    def _collect(self, k: int) -> None:
        ref = self.collectors[k].collect.remote(self.weights, self.batches[k], self.cursors[k])
        self.watch(ref, lambda r, k=k: self._collected(k, r))

    def _collected(self, k: int, ref) -> None:
        import ray
        from ray.exceptions import ActorDiedError, RayActorError

        if not self.collectors:  # training is over; a late answer
            return
        try:
            out = ray.get(ref)
        except ActorDiedError:  # out of restarts: go on without it, unless none is left
            self.alive.discard(k)
            if not self.alive:
                raise RuntimeError(f"{self.name}: every collector died for good") from None
            return
        except RayActorError:  # died or restarting: Ray restarts it; give it the batch again
            self.loop.later(RETRY_S, lambda: self.collectors and self._collect(k))
            return
        if k in self.pids and out["pid"] != self.pids[k]:
            self.collector_restarts += 1
        self.pids[k] = out["pid"]
        self.cursors[k] = out["seed_cursor"]
        self.frames += out["frames"]
        self.epoch_frames += out["frames"]
        self.epoch_reward += out["reward"]
        self.epoch_episodes += out["episodes"]
        self.epoch_terminated += out["terminated"]
        if self.learn_from is None and self.frames >= max(self.cfg.random_frames, self.cfg.batch_size):
            self.learn_from = self.frames
        self._learn()
        if self.training_done:
            return
        if self._lag() <= self._lag_limit():
            self._collect(k)
        else:
            self.parked.add(k)
        self._maybe_end_epoch()

    def _owed(self) -> float:
        return 0.0 if self.learn_from is None else self.cfg.utd * (self.frames - self.learn_from)

    def _lag(self) -> float:
        """Updates owed for the frames collected so far, minus those done or under way
        (every update of a run happens after its learning started)."""
        return self._owed() - self.updates - self.in_flight_updates

    def _lag_limit(self) -> float:
        return self.cfg.utd * sum(self.frames_per_call)

    def _learn(self) -> None:
        if self.learn_from is None:
            return
        while self.learn_calls < 2:
            n = int(min(self.cfg.learn_chunk, self._lag()))
            if n < 1:
                return
            losses_ref, weights_ref = self.learner.learn.options(num_returns=2).remote(n)
            self.in_flight_updates += n
            self.learn_calls += 1
            self.watch(losses_ref, lambda r, n=n, w=weights_ref: self._learned(n, r, w))

    def _learned(self, n: int, ref, weights_ref) -> None:
        import ray

        if self.learner is None:
            return
        self.losses = ray.get(ref)
        self.updates = self.losses.pop("updates")
        self.in_flight_updates -= n
        self.learn_calls -= 1
        self.weights = weights_ref
        self._learn()
        for k in sorted(self.parked):
            if self._lag() <= self._lag_limit():
                self.parked.discard(k)
                self._collect(k)
        self._maybe_end_epoch()

    # ------------------------------------------------------------------ epochs
    def _maybe_end_epoch(self) -> None:
        cfg = self.cfg
        if self.snapshot_due or self.training_done:
            return
        if self.epoch_frames < cfg.env.episode_steps * cfg.n_envs:
            return
        self.snapshot_due = True
        # this epoch's figures stop here; frames collected from now count towards the next
        self.cut = {"frames": self.frames, "reward": self.epoch_reward, "episodes": self.epoch_episodes,
                    "terminated": self.epoch_terminated, "seconds": time.monotonic() - self.t_epoch}
        self.epoch_frames = self.epoch_reward = 0.0
        self.epoch_episodes = self.epoch_terminated = 0
        self.t_epoch = time.monotonic()
        ref = self.learner.snapshot.remote()
        self.watch(ref, self._snapshot)

    def _snapshot(self, ref) -> None:
        import ray

        cfg = self.cfg
        snap = ray.get(ref)
        epoch = self.epoch
        now = time.monotonic()
        elapsed = self.elapsed0 + now - self.t0
        session_updates = snap["updates"] - self.updates0
        cut = self.cut
        record = {"epoch": epoch, "train_return": cut["reward"] / cfg.n_envs / cfg.env.reward_scale,
                  "frames": cut["frames"], "updates": snap["updates"],
                  "updates_per_s": session_updates / max(1e-9, now - self.t0),
                  "epoch_seconds": cut["seconds"], "episodes": cut["episodes"],
                  "terminated_episodes": cut["terminated"],
                  "collector_restarts": self.collector_restarts, "wall_minutes": elapsed / 60,
                  **self.losses}
        # the transitions written since the last epoch, then the checkpoint, then the state
        wc = self.buffer.write_count
        new = min(wc - self.written, cfg.buffer_size)
        if new > 0:
            idx = torch.arange(wc - new, wc) % cfg.buffer_size
            atomic_torch_save(self.out / "state" / f"buffer_{self.n_shards:04d}.pt", self.buffer[idx])
            self.shard_rows[self.n_shards] = new
            self.n_shards += 1
        # shards wholly older than the newest buffer_size transitions are no longer needed
        stale, newer = [], 0
        for i in sorted(self.shard_rows, reverse=True):
            if newer >= cfg.buffer_size:
                stale.append(i)
            newer += self.shard_rows[i]
        self.written = wc
        save_policy_states(self.out / "checkpoints" / f"epoch_{epoch:04d}.pt", cfg, self.patient,
                           snap["modules"], record)
        self.epoch += 1
        stop_minutes = cfg.minutes is not None and elapsed / 60 >= cfg.minutes
        self.training_done = self.epoch >= cfg.epochs or stop_minutes
        self.pending[epoch] = record
        atomic_torch_save(self.out / "state" / "state.pt", {
            "format": STATE_FORMAT, "epoch": self.epoch, "frames": self.frames,
            "elapsed_s": elapsed, "learn_from": self.learn_from, "training_done": self.training_done,
            "shards": self.n_shards, "buffer_rows": self.rows0 + wc - self.wc0,
            "shard_rows": {i: r for i, r in self.shard_rows.items() if i not in stale},
            "seed_cursors": self.cursors, "pending": self.pending,
            "collector_restarts": self.collector_restarts,
            "learner": {k: snap[k] for k in ("updates", "rng", "sac")}})
        for i in stale:  # only once the state that no longer lists them is written
            (self.out / "state" / f"buffer_{i:04d}.pt").unlink(missing_ok=True)
            del self.shard_rows[i]
        self._evaluate(epoch, record, snap["modules"]["actor"])
        self.snapshot_due = False
        if self.training_done:
            self._stop_actors()

    def _checkpoint_weights(self, epoch: int) -> dict:
        from glucorl.agents.train import load_checkpoint

        return load_checkpoint(self.out / "checkpoints" / f"epoch_{epoch:04d}.pt")["actor"]

    def _evaluate(self, epoch: int, record: dict, weights: dict) -> None:
        test = self.cfg.test_every > 0 and (epoch + 1) % self.cfg.test_every == 0
        self.pool.submit("checkpoint", (self.cfg, self.patient, weights, test),
                         lambda result, e=epoch: self._evaluated(e, result))

    def _evaluated(self, epoch: int, result: dict) -> None:
        result = {k: v for k, v in result.items() if k != "eval_pid"}
        record = self.pending.pop(epoch) | result
        self.records = sorted([r for r in self.records if r["epoch"] != epoch] + [record],
                              key=lambda r: r["epoch"])
        atomic_write_json(self.out / "epochs.json", self.records)
        if self.on_epoch is not None:
            self.on_epoch(self, record)
        self._maybe_finish()

    def _maybe_finish(self) -> None:
        if self.finished or not self.training_done or self.pending:
            return
        self.finished = True
        if self.records:
            learning_curve(self.records, self.out / "learning_curve.png",
                           f"{self.cfg.method} {self.patient}, restart {self.restart}")
        self.done_cb(self)

    @property
    def best(self) -> dict[str, Any] | None:
        return select_epoch(self.records)

    # ------------------------------------------------------------------ shutdown
    def _stop_actors(self) -> None:
        import ray

        for a in getattr(self, "collectors", []):
            ray.kill(a, no_restart=True)
        self.collectors = []
        if getattr(self, "learner", None) is not None:
            ray.kill(self.learner, no_restart=True)
            self.learner = None
        if getattr(self, "buffer", None) is not None:
            self.buffer.close()
            self.buffer = None

    def shutdown(self) -> None:
        self._stop_actors()
