"""The simulator's fast paths give what its general ones give: rows on one clock and rows on
their own clocks, CGM noise read for all rows at once or per row, kernel threads, meals in
any order (issue 25: the step's bookkeeping was cut to a few tensor operations)."""

import numpy as np
import pytest
import torch

from glucorl import patients as patient_table
from glucorl.simulation import kernel
from glucorl.simulation.sensor import NoiseStream, get_sensor, legacy_rng, noise
from glucorl.simulation.simulator import SimConfig, Simulator


def _cgm(sim: Simulator, row: int, steps: int, minutes=(5,)) -> torch.Tensor:
    return torch.cat(
        [sim.step(sim.basal, minutes=minutes[i % len(minutes)]).cgm_minutes[row] for i in range(steps)]
    )


@pytest.mark.parametrize("minutes", [(5,), (1, 2, 7, 3)])
def test_rows_on_their_own_clocks_read_the_cgm_as_rows_on_one(minutes):
    """A row reset late (t = 0 beside a row at t = 2000: the per-row path) reads the CGM a
    fresh batch of that row reads (one clock), with the noise of a fresh stream."""
    cfg = SimConfig(sensor="dexcom", meals="paper")
    sim = Simulator(patient_table.table().rows(["adult#001", "child#004"]), [1, 2], cfg, days=3)
    for _ in range(400):  # past the first noise buffer (500 readings = 1,500 min)
        sim.step(sim.basal)
    sim.reset_rows([1], [9])
    fresh = Simulator(patient_table.table().rows(["child#004"]), [9], cfg, days=3)
    torch.testing.assert_close(_cgm(sim, 1, 400, minutes), _cgm(fresh, 0, 400, minutes), rtol=0, atol=1e-9)


def test_noise_of_all_rows_at_once_equals_per_row_and_a_late_reset_is_fresh():
    spec = get_sensor("dexcom")
    seeds = np.array([3, 4, 5])
    a, b = NoiseStream(spec, seeds), NoiseStream(spec, seeds)
    for first in range(0, 3000, 2):  # rows on one clock, two readings a step
        k = first + np.arange(2)
        assert np.array_equal(a.readings(k[None]), b.readings(np.tile(k, (3, 1))))
    assert a.window().shape == (3, 500)  # memory does not grow with the rollout
    a.reset_rows(np.array([1]), np.array([11]))
    assert np.array_equal(
        a.readings(np.array([[3000, 3001], [0, 1], [3000, 3001]]))[1],
        NoiseStream(spec, [11]).readings(np.array([[0, 1]]))[0],
    )
    # read far ahead in one go: the same noise, up to the product's rounding
    far = NoiseStream(spec, seeds).readings(np.arange(2000)[None])
    np.testing.assert_allclose(far, noise(spec, seeds, 2000), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="forward only"):
        a.readings(np.array([[5], [0], [5]]))


def test_legacy_rng_is_numpys_random_state():
    for seed in (0, 7, 2_000_099, 2**32 - 1):
        mine, numpys = legacy_rng(seed), np.random.RandomState(seed)
        assert np.array_equal(mine.randn(101), numpys.randn(101))
        reseeded = legacy_rng(seed, mine)
        assert reseeded is mine
        assert np.array_equal(mine.rand(5), np.random.RandomState(seed).rand(5))


def test_kernel_results_do_not_depend_on_its_threads():
    if not kernel.available():
        pytest.skip("no C compiler")
    names = ["adult#001", "child#002"] * 300  # 10 tiles: parallel
    runs = []
    for threads in (1, 2):
        sim = Simulator(patient_table.table().rows(names), list(range(600)), SimConfig(), days=1)
        x, eat = sim.x.clone(), sim.eat.clone()
        ins = sim.basal.expand(5, -1).contiguous()
        meal = torch.full((5, 600), 3.0, dtype=torch.float64)
        runs.append(kernel.advance(x, eat, sim.params, meal, ins, 3, 1.0, threads) + (x,))
    assert all(torch.equal(p, q) for p, q in zip(*runs))
    assert kernel.threads(30, 2) == 1 and kernel.threads(600, 1) == 1
    assert kernel.threads(600, 2) in (1, 2)  # 2 where OpenMP may start a second thread


def test_meals_given_in_any_order_are_announced_and_eaten_in_time():
    meals = [(300, 20.0), (12, 30.0), (12, 5.0), (14, 10.0)]
    a = Simulator(
        patient_table.table().rows(["adult#001"]), [0], SimConfig(sensor="none"), days=1, meals=[meals]
    )
    in_order = sorted(meals, key=lambda m: m[0])
    b = Simulator(
        patient_table.table().rows(["adult#001"]), [0], SimConfig(sensor="none"), days=1, meals=[in_order]
    )
    assert a.upcoming_meals(20).item() == 45.0 and a.upcoming_meals(300).item() == 65.0
    ra, rb = a.step(a.basal, minutes=400), b.step(b.basal, minutes=400)
    assert torch.equal(ra.cho_minutes, rb.cho_minutes) and ra.cho_minutes.sum().item() == 60.0
