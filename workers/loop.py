"""The driver's event loop: callbacks on finished Ray tasks, and timers (for retries).

Everything the driver does happens in these callbacks, on one thread, so the run drivers
and the evaluator pool need no locks.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from typing import Any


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


class ActorHealth:
    """Deaths and restarts of a set of ``n`` actors that Ray restarts (``max_restarts``), for
    whoever gives them calls (a group's collectors, the evaluator pool): the one place that
    decides whether a failed call is given again, or its actor is dead for good and the
    others go on without it (RLlib's ``FaultTolerantActorManager`` does this for its actors).

    ``failed(i, exc)`` after actor i's call raised; ``answered(i, pid)`` after it answered
    (True: a new process answers, i.e. Ray restarted it)."""

    def __init__(self, n: int, max_restarts: int, what: str):
        self.max_restarts, self.what = max_restarts, what
        self.alive = set(range(n))
        self.deaths: dict[int, int] = {}  # ActorDiedError answers per actor
        self.pids: dict[int, int] = {}

    def failed(self, i: int, exc: Exception) -> bool:
        """Whether to give actor i's call again (after :data:`RETRY_S`): yes while Ray may be
        restarting it; no once it is dead for good (:func:`gone_for_good`); raises
        RuntimeError when no actor of the set is left."""
        from ray.exceptions import ActorDiedError

        if not isinstance(exc, ActorDiedError):
            return True
        self.deaths[i] = self.deaths.get(i, 0) + 1
        if not gone_for_good(self.deaths[i], self.max_restarts):
            return True
        self.alive.discard(i)
        if not self.alive:
            raise RuntimeError(f"every {self.what} died for good") from None
        return False

    def answered(self, i: int, pid: int) -> bool:
        """Note that actor i answered from process ``pid``; True if that is a restart."""
        restarted = i in self.pids and self.pids[i] != pid
        self.pids[i] = pid
        return restarted
