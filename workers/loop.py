"""The driver's event loop: callbacks on finished Ray tasks, and timers (for retries).

Everything the driver does happens in these callbacks, on one thread, so the run drivers
and the evaluator pool need no locks.
"""
from __future__ import annotations

import heapq
import itertools
import time
from typing import Any, Callable


class Loop:
    def __init__(self) -> None:
        self.owners: dict[Any, Callable[[Any], None]] = {}
        self.timers: list[tuple[float, int, Callable[[], None]]] = []
        self._n = itertools.count()

    def watch(self, ref, callback: Callable[[Any], None]) -> None:
        """Call ``callback(ref)`` once the task behind ``ref`` has finished (or failed)."""
        self.owners[ref] = callback

    def later(self, seconds: float, fn: Callable[[], None]) -> None:
        heapq.heappush(self.timers, (time.monotonic() + seconds, next(self._n), fn))

    @property
    def idle(self) -> bool:
        return not self.owners and not self.timers

    def step(self, timeout: float = 1.0) -> None:
        """Wait up to ``timeout`` s for one task; run its callback and any timers due."""
        import ray

        if self.timers:
            timeout = max(0.0, min(timeout, self.timers[0][0] - time.monotonic()))
        if self.owners:
            ready, _ = ray.wait(list(self.owners), num_returns=1, timeout=timeout)
            for ref in ready:
                self.owners.pop(ref)(ref)
        elif timeout:
            time.sleep(timeout)
        while self.timers and self.timers[0][0] <= time.monotonic():
            heapq.heappop(self.timers)[2]()


#: seconds before a task is given again to an actor that Ray is restarting
RETRY_S = 1.0


def gone_for_good(deaths: int, max_restarts: int) -> bool:
    """Whether an actor whose calls have raised ``ActorDiedError`` ``deaths`` times is dead
    for good (out of its ``max_restarts``).

    The exception alone does not say: a call that a killed actor was running may raise
    ``ActorDiedError`` (not ``ActorUnavailableError``) even though Ray is restarting the actor
    (seen on CI's machine). An actor dies at most ``max_restarts + 1`` times, and every call
    to one that is dead for good raises at once, so one death more than that settles it.
    """
    return deaths > max_restarts + 1
