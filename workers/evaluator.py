"""Evaluator actors and the pool that feeds them, so the learner never waits for evaluation.

An evaluator takes stacked policy weights and returns the harness's figures:
``checkpoint`` = validation (model selection, on the epoch's validation seeds) and, where
the config asks, the test rollouts of one epoch's policies of a whole group (all K runs in one simulator batch);
``screen`` = the safety screen of model selection's candidates (their runs' screening seeds);
``final`` = the test rollouts of selected policies with the baselines on the same seeds, every
policy a block of one simulator batch
(the traces come back; the driver writes the files, so nothing here needs the launcher's disk).

The pool keeps a queue and gives each idle evaluator the next job. An evaluator that dies is
restarted by Ray (``max_restarts``) and the pool submits its job again (jobs are pure
functions of their inputs); ``restarts`` counts these.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict

from glucorl.agents.config import TrainConfig
from glucorl.agents.evaluate import EvalRun, figures_on_test_seeds, results_on_test_seeds, screen, validate
from workers.loop import RETRY_S, ActorHealth


class EvaluatorWorker:
    def __init__(self, threads: int = 1):
        torch.set_num_threads(threads)

    def epoch(
        self, cfg: TrainConfig, runs: list[EvalRun], weights: TensorDict, test: bool, epoch: int
    ) -> list[dict[str, Any]]:
        """Per run: its validation figures of epoch ``epoch`` (and test figures when ``test``)."""
        out = validate(weights, cfg, runs, epoch)
        if test:
            out = [v | t for v, t in zip(out, figures_on_test_seeds(weights, cfg, runs))]
        return [o | {"eval_pid": os.getpid()} for o in out]

    def screen(self, cfg: TrainConfig, runs: list[EvalRun], weights: TensorDict) -> list[dict[str, Any]]:
        """The safety screen of M candidate checkpoints (weights [M]) on their runs' screening seeds."""
        return screen(weights, cfg, runs)

    def final(
        self, cfg: TrainConfig, runs: list[EvalRun], weights: TensorDict, baselines: tuple[str, ...]
    ) -> list[dict]:
        """The test rollouts of K selected policies (weights [K]) and the baselines."""
        return results_on_test_seeds(weights, cfg, runs, baselines)


class EvaluatorPool:
    """``n`` evaluator actors (``num_cpus`` each) behind one queue.

    ``submit(method, args, done)`` queues a job; ``done(result)`` is called from the job's
    ``loop`` (workers.loop.Loop) when it finishes.
    """

    def __init__(self, n: int, num_cpus: float, loop, max_restarts: int = 10):
        import ray

        remote = ray.remote(EvaluatorWorker).options(
            num_cpus=num_cpus, max_restarts=max_restarts, max_task_retries=0
        )
        self.actors = [remote.remote(max(1, int(num_cpus))) for _ in range(n)]
        self.idle = list(range(n))
        self.queue: deque = deque()
        self.loop = loop
        self.restarts = 0
        self.health = ActorHealth(n, max_restarts, "evaluator")

    def submit(self, method: str, args: tuple, done: Callable[[Any], None]) -> None:
        self.queue.append((method, args, done))
        self._pump()

    def _pump(self) -> None:
        while self.idle and self.queue:
            i = self.idle.pop(0)
            job = self.queue.popleft()
            ref = getattr(self.actors[i], job[0]).remote(*job[1])
            self.loop.watch(ref, lambda r, i=i, job=job: self._finished(i, job, r))

    def _finished(self, i: int, job, ref) -> None:
        import ray
        from ray.exceptions import RayActorError

        try:
            result = ray.get(ref)
        except RayActorError as e:  # died: Ray restarts it; run the job again
            self.queue.appendleft(job)
            if self.health.failed(i, e):
                self.loop.later(RETRY_S, lambda: (self.idle.append(i), self._pump()))
            else:  # dead for good: the others take its jobs
                self.actors[i] = None
                self._pump()
            return
        self.idle.append(i)
        if isinstance(result, list) and result and "eval_pid" in result[0]:
            self.restarts += self.health.answered(i, result[0]["eval_pid"])
        self._pump()
        job[2](result)

    def shutdown(self) -> None:
        import ray

        for a in self.actors:
            if a is not None:
                ray.kill(a, no_restart=True)
