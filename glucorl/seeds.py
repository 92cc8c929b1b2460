"""Seed pools (protocol §3). Every rollout's seed belongs to exactly one pool and one
seed base, and no two (pool, base) pairs share a seed, by construction:

    seed = pool · POOL_SIZE + base · BLOCK + i        0 <= base < BASES, 0 <= i < BLOCK

    pool        index  what draws from it
    train       0      training episodes (a run's collectors split its block, workers.run)
    validation  1      validation rollouts of every epoch (new ones each epoch)
    test        2      the test rollouts (k = 0 … 99 in the protocol)
    screen      3      the safety screen of a candidate checkpoint (agents.selection)

The base is a run's restart (``TrainConfig.seed_base + restart``): restart r of every
method draws from block r, so methods are compared on the same test seeds of a restart
(paired), while two restarts never share a training, validation, screening or test seed.
Base 0 keeps the seeds of the first layout (``pool · POOL_SIZE + i``).

Code that trains calls :func:`check_pool` on every seed it resets with, so a test seed can
never reach a training environment.
"""

from __future__ import annotations

POOL_SIZE = 1_000_000
BASES = 10  #: seed bases (restarts) a pool holds
BLOCK = POOL_SIZE // BASES  #: seeds of one base in one pool
POOLS = ("train", "validation", "test", "screen")


class SeedPoolError(ValueError):
    """A seed used outside its pool (e.g. a test seed in training), or an index that would
    leave its (pool, base) block."""


def train_seed(base: int, i: int) -> int:
    return _seed(base, i, 0)


def validation_seed(base: int, i: int) -> int:
    return _seed(base, i, 1)


def seed_for_test(base: int, k: int) -> int:
    return _seed(base, k, 2)


def screen_seed(base: int, i: int) -> int:
    return _seed(base, i, 3)


def pool_seed(pool: str, base: int, i: int) -> int:
    """Seed number ``i`` of ``pool`` (one of :data:`POOLS`) with base ``base``."""
    if pool not in POOLS:
        raise SeedPoolError(f"unknown seed pool {pool!r}; valid: {', '.join(POOLS)}")
    return _seed(base, i, POOLS.index(pool))


def _seed(base: int, i: int, pool: int) -> int:
    if not 0 <= base < BASES:
        raise SeedPoolError(f"seed base {base} leaves its pool: bases are 0 … {BASES - 1}")
    if not 0 <= i < BLOCK:
        raise SeedPoolError(f"seed index {i} of base {base} leaves its pool: {BLOCK:,} seeds per base")
    return pool * POOL_SIZE + base * BLOCK + i


def pool_of(seed: int) -> str:
    """Which pool a seed belongs to."""
    if seed < 0 or seed >= len(POOLS) * POOL_SIZE:
        raise SeedPoolError(f"seed {seed} is in no pool")
    return POOLS[seed // POOL_SIZE]


def base_of(seed: int) -> int:
    """Which seed base (restart block) a seed belongs to."""
    pool_of(seed)
    return (seed % POOL_SIZE) // BLOCK


def check_pool(seeds, pool: str) -> None:
    """Raise SeedPoolError unless every seed is in ``pool``."""
    for s in seeds:
        if pool_of(int(s)) != pool:
            raise SeedPoolError(f"seed {int(s)} belongs to the {pool_of(int(s))} pool, not {pool}")
