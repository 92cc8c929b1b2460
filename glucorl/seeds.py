"""Seed pools of SPEC §3. Training, validation and test seeds never overlap:

    training    base + i                 (base in {0, 1, 2}, i = 0, 1, ... per reset), < 1,000,000
    validation  base + 1,000,000 + i
    test        base + 2,000,000 + k     (k = 0 ... 99)

Code that trains calls :func:`check_pool` on every seed it resets with, so a test seed can
never reach a training environment.
"""
from __future__ import annotations

POOL_SIZE = 1_000_000
POOLS = ("train", "validation", "test")


class SeedPoolError(ValueError):
    """A seed used outside its pool (e.g. a test seed in training)."""


def train_seed(base: int, i: int) -> int:
    return _seed(base, i, 0)


def validation_seed(base: int, i: int) -> int:
    return _seed(base, i, 1)


def test_seed(base: int, k: int) -> int:
    return _seed(base, k, 2)


test_seed.__test__ = False  # not a pytest test


def pool_seed(pool: str, base: int, i: int) -> int:
    """Seed number ``i`` of ``pool`` ("train", "validation" or "test") with base ``base``."""
    if pool not in POOLS:
        raise SeedPoolError(f"unknown seed pool {pool!r}; valid: {', '.join(POOLS)}")
    return _seed(base, i, POOLS.index(pool))


def _seed(base: int, i: int, pool: int) -> int:
    seed = pool * POOL_SIZE + base + i
    if not 0 <= base + i < POOL_SIZE:
        raise SeedPoolError(f"seed offset base + i = {base + i} leaves its pool")
    return seed


def pool_of(seed: int) -> str:
    """Which pool a seed belongs to."""
    if seed < 0 or seed >= len(POOLS) * POOL_SIZE:
        raise SeedPoolError(f"seed {seed} is in no pool")
    return POOLS[seed // POOL_SIZE]


def check_pool(seeds, pool: str) -> None:
    """Raise SeedPoolError unless every seed is in ``pool``."""
    for s in seeds:
        if pool_of(int(s)) != pool:
            raise SeedPoolError(f"seed {int(s)} belongs to the {pool_of(int(s))} pool, "
                                f"not {pool}")
