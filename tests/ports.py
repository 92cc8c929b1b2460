"""TCP ports for the tests' servers (Ray nodes, a Redis, a published dashboard) that no one
else on the host is handed.

Asking the kernel for a free port (bind port 0, close, pass the number on) races: the
number is back in the ephemeral range the moment the socket closes, so the kernel may give
it to any client socket or ``bind(0)`` on the host (Ray's own components bind port 0), and
two asks may return the same number. Here ports come in blocks of ``BLOCK`` consecutive
ports **outside** the ephemeral range (``/proc/sys/net/ipv4/ip_local_port_range``) and
outside Ray's fixed ranges, and a process owns a block by an exclusive ``flock`` on the
block's lock file under the temp dir: the kernel drops the lock when the process dies, so
parallel pytest-xdist workers, concurrent pytest runs of other clones and the benches never
share a block, and no stale lock outlives its holder (the lock files, empty, stay). Within
a process no port is handed twice, and each is checked bindable (on every address) just
before it is handed out.

    from ports import ALLOCATOR
    block = ALLOCATOR.block()          # 64 ports this process owns
    port = block.take()                # one of them, bindable now
    low, high = block.take_range(32)   # a run of 32 bindable ports (a Ray worker port range)
"""

from __future__ import annotations

import errno
import fcntl
import os
import random
import socket
import tempfile
import threading
from pathlib import Path

#: ports in a block (a Ray node takes up to 11 for its servers and 40 for its workers)
BLOCK = 64
#: Linux's default ephemeral range, used where /proc does not say
DEFAULT_EPHEMERAL = (32768, 60999)
#: ranges Ray uses by default, not ours to hand out: the Ray Client's specific servers
#: (23000-24000), the default worker ports (10002-19999) with the client server (10001),
#: and everything below them (well-known ports, Redis 6379, the dashboard 8265)
RAY_RANGES = ((0, 19999), (23000, 24000))
LOCK_DIR = Path(tempfile.gettempdir()) / "glucorl-test-ports"


class PortsExhausted(RuntimeError):
    """No block (or no bindable port in the blocks) left to claim."""


def ephemeral_range(path: str = "/proc/sys/net/ipv4/ip_local_port_range") -> tuple[int, int]:
    """The kernel's ephemeral port range (the ports it picks for ``bind(0)`` and clients)."""
    try:
        low, high = (int(x) for x in Path(path).read_text().split())
        return low, high
    except (OSError, ValueError):
        return DEFAULT_EPHEMERAL


def pool(
    ephemeral: tuple[int, int] | None = None, avoid: tuple[tuple[int, int], ...] = RAY_RANGES
) -> list[tuple[int, int]]:
    """The port ranges blocks are cut from: 1024-65535 less the ephemeral range and ``avoid``
    (inclusive bounds). Empty only where the ephemeral range covers everything else."""
    low, high = ephemeral or ephemeral_range()
    taken = sorted([(low, high), *avoid, (0, 1023)])
    out, start = [], 0
    for a, b in taken:
        if a > start:
            out.append((start, a - 1))
        start = max(start, b + 1)
    if start <= 65535:
        out.append((start, 65535))
    return out


def bindable(port: int) -> bool:
    """Whether a TCP socket can bind ``port`` on every address now (no ``SO_REUSEADDR``:
    a listener, a connection or a socket in TIME_WAIT on it makes it unbindable)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("", port))
        except OSError:
            return False
    return True


def held(port: int) -> bool:
    """Whether a socket holds ``port`` now: one listening on it, or bound to it without
    ``SO_REUSEADDR`` (a connection in TIME_WAIT does not count, as it does not for a server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("", port))
        except OSError:
            return True
    return False


class PortBlock:
    """``BLOCK`` consecutive ports this process owns while ``fd`` holds the lock."""

    def __init__(self, allocator: PortAllocator, first: int, size: int, fd: int) -> None:
        self.allocator, self.first, self.size, self._fd = allocator, first, size, fd
        self._next = first

    @property
    def last(self) -> int:
        return self.first + self.size - 1

    def __repr__(self) -> str:
        return f"PortBlock({self.first}-{self.last})"

    def take(self) -> int:
        """The block's next port that is bindable now (the unbindable ones are skipped and
        never handed out)."""
        while self._next <= self.last:
            port, self._next = self._next, self._next + 1
            if self.allocator._hand(port):
                return port
        raise PortsExhausted(f"{self!r}: no bindable port left")

    def take_range(self, n: int) -> tuple[int, int]:
        """``n`` consecutive bindable ports of the block: (the first, the last)."""
        run: list[int] = []
        while len(run) < n and self._next <= self.last:
            port, self._next = self._next, self._next + 1
            run = [*run, port] if bindable(port) and port not in self.allocator._handed else []
        if len(run) < n:
            raise PortsExhausted(f"{self!r}: no {n} consecutive bindable ports left")
        for port in run:
            self.allocator._handed.add(port)
        return run[0], run[-1]

    def release(self) -> None:
        """Give the block back (its ports stay handed within this process: none twice)."""
        if self._fd >= 0:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = -1


class PortAllocator:
    """Claims blocks for this process. One per process (``ALLOCATOR``) in normal use; a test
    of the allocator makes its own, with its own lock folder."""

    def __init__(
        self,
        lock_dir: Path = LOCK_DIR,
        ranges: list[tuple[int, int]] | None = None,
        block_size: int = BLOCK,
        seed: int | None = None,
    ) -> None:
        self.lock_dir, self.block_size = Path(lock_dir), block_size
        self.ranges = pool() if ranges is None else ranges
        self.starts = [s for a, b in self.ranges for s in range(a, b - block_size + 2, block_size)]
        # blocks scanned from a random one: concurrent processes do not all contend for the
        # first, and a block given back is not the next one claimed
        self._rng = random.Random(seed)  # None: seeded from os.urandom
        self._handed: set[int] = set()
        self._held: dict[int, PortBlock] = {}
        self._lock = threading.RLock()
        self._misc: PortBlock | None = None

    def _hand(self, port: int) -> bool:
        if port in self._handed or not bindable(port):
            return False
        self._handed.add(port)
        return True

    def _claim(self, first: int) -> int | None:
        """The descriptor holding block ``first``'s lock, or None if another process has it."""
        path = self.lock_dir / f"tcp-{first}-{first + self.block_size - 1}.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except PermissionError:  # another user's lock file: read access is enough
            try:
                fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                return None
            raise
        return fd

    def block(self) -> PortBlock:
        """A block no other process holds and none of whose ports this process was handed,
        with at least one bindable port."""
        with self._lock:
            self.lock_dir.mkdir(parents=True, exist_ok=True)
            try:
                os.chmod(self.lock_dir, 0o1777)  # other users' tests claim blocks here too
            except OSError:
                pass
            if not self.starts:
                raise PortsExhausted(f"no port range outside the ephemeral one {ephemeral_range()}")
            k0 = self._rng.randrange(len(self.starts))
            for i in range(len(self.starts)):
                first = self.starts[(k0 + i) % len(self.starts)]
                if first in self._held or any(
                    p in self._handed for p in range(first, first + self.block_size)
                ):
                    continue
                fd = self._claim(first)
                if fd is None:
                    continue
                if not any(bindable(p) for p in range(first, first + self.block_size)):
                    os.close(fd)
                    continue
                self._held[first] = b = PortBlock(self, first, self.block_size, fd)
                return b
            raise PortsExhausted(
                f"every block of {self.ranges} is held or used (locks under {self.lock_dir})"
            )

    def port(self) -> int:
        """One port, from a block this allocator keeps for single ports."""
        with self._lock:
            for _ in range(2):
                if self._misc is not None:
                    try:
                        return self._misc.take()
                    except PortsExhausted:
                        pass
                self._misc = self.block()
            raise PortsExhausted("no bindable port in two fresh blocks")


#: this process's allocator
ALLOCATOR = PortAllocator()


def free_port() -> int:
    """A TCP port this process owns (no other cooperating process is handed it, nor the
    kernel's ``bind(0)``), bindable now, never handed twice by this process."""
    return ALLOCATOR.port()
