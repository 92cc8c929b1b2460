"""tests/ports.py, the tests' port allocator: ports outside the kernel's ephemeral range and
Ray's own ranges, none handed twice, blocks disjoint between processes (a ``flock`` each,
dropped by the kernel when its holder dies), unbindable ports skipped."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from ports import (
    ALLOCATOR,
    BLOCK,
    RAY_RANGES,
    PortAllocator,
    PortsExhausted,
    bindable,
    ephemeral_range,
    free_port,
    pool,
)

HERE = Path(__file__).resolve().parent


@pytest.fixture
def owned():
    """``owned(n)``: the ranges of n blocks this process holds from the module allocator, for
    an allocator of a test's own to cut (no other process of the host uses them meanwhile)."""
    blocks = []

    def take(n: int) -> list[tuple[int, int]]:
        blocks.extend(ALLOCATOR.block() for _ in range(n))
        return [(b.first, b.last) for b in blocks[-n:]]

    yield take
    for b in blocks:
        b.release()


def _outside(port: int, ranges) -> bool:
    return all(not a <= port <= b for a, b in ranges)


def test_the_pool_leaves_out_the_ephemeral_range_and_rays_ranges(tmp_path):
    f = tmp_path / "range"
    f.write_text("32768\t60999\n")
    assert ephemeral_range(str(f)) == (32768, 60999)
    assert ephemeral_range(str(tmp_path / "missing")) == (32768, 60999)  # Linux's default
    assert pool((32768, 60999)) == [(20000, 22999), (24001, 32767), (61000, 65535)]
    assert pool((1024, 65535)) == []  # nothing left outside: no block at all
    assert pool((40000, 50000), avoid=()) == [(1024, 39999), (50001, 65535)]


def test_many_asks_never_get_the_same_port_and_none_is_ephemeral(tmp_path):
    alloc = PortAllocator(tmp_path)
    lo, hi = ephemeral_range()
    got = [alloc.port() for _ in range(300)]
    for _ in range(5):
        block = alloc.block()
        got += [block.take() for _ in range(10)]
        a, b = block.take_range(40)
        got += list(range(a, b + 1))
    assert len(got) == len(set(got)) == 300 + 5 * 50
    assert all(_outside(p, [(lo, hi), *RAY_RANGES]) for p in got)
    assert all(p >= 1024 for p in got)


def test_the_module_allocator_hands_ports_out_of_the_ephemeral_range():
    lo, hi = ephemeral_range()
    ports = [free_port() for _ in range(20)]
    assert len(set(ports)) == 20 and all(_outside(p, [(lo, hi), *RAY_RANGES]) for p in ports)
    assert all(bindable(p) for p in ports)


HOLDER = """
import json, sys
sys.path.insert(0, {here!r})
from ports import PortAllocator, PortsExhausted
alloc = PortAllocator({lock_dir!r}, ranges={ranges!r}, block_size={size})
firsts = []
try:
    for _ in range({n}):
        firsts.append(alloc.block().first)
except PortsExhausted:
    pass
print(json.dumps(firsts), flush=True)
sys.stdin.read()   # holds its blocks until its stdin closes
"""


def _holder(lock_dir: Path, ranges, size: int, n: int) -> tuple[subprocess.Popen, list[int]]:
    """Another process that claims up to ``n`` blocks and holds them: (it, their first ports)."""
    code = HOLDER.format(here=str(HERE), lock_dir=str(lock_dir), ranges=ranges, size=size, n=n)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    return proc, json.loads(proc.stdout.readline())


def test_two_processes_get_disjoint_blocks_and_a_dead_ones_blocks_come_free(tmp_path, owned):
    ranges = owned(20)  # 20 blocks
    other, theirs = _holder(tmp_path, ranges, BLOCK, 8)
    try:
        mine = PortAllocator(tmp_path, ranges=ranges)
        ours = [mine.block().first for _ in range(8)]
        assert len(theirs) == 8 and not set(theirs) & set(ours)
        # all the rest: the other process's blocks are not among them
        rest = []
        with pytest.raises(PortsExhausted):
            while True:
                rest.append(mine.block().first)
        assert len(rest) == 20 - 16 and not set(rest) & set(theirs)
    finally:
        other.stdin.close()
        other.wait(30)
    # it ended: the kernel dropped its locks, its blocks are claimable
    assert sorted(mine.block().first for _ in range(8)) == sorted(theirs)


def test_a_port_someone_listens_on_is_skipped(tmp_path, owned):
    [(first, _)] = owned(1)
    alloc = PortAllocator(tmp_path, ranges=[(first, first + BLOCK - 1)])
    with socket.socket() as s:
        s.bind(("127.0.0.1", first))
        s.listen()
        block = alloc.block()
        assert block.first == first
        assert block.take() == first + 1  # the first is taken: never handed out
        assert block.take_range(10) == (first + 2, first + 11)
    block.release()
    with pytest.raises(PortsExhausted):  # a block once used is not handed again
        alloc.block()
