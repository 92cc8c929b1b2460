"""The paper's baseline table, reproduced byte for byte: bench/baseline_table.py on a small
configuration (BB, PID and PID-MA, the 30 patients × 3 test rollouts × 2 days, one simulator
batch of 270 rows, real simulator) against the files the harness wrote before it shared one
batch between the methods (tests/fixtures/baseline_table_small)."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from glucorl import patients as patient_table
from glucorl.evaluation import RowBlocks, baseline_factory, get_protocol, run_methods, run_rollouts
from glucorl.simulation.simulator import Simulator

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("baseline_table", ROOT / "bench/baseline_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline_table")
    summary, _ = _bench().baseline_table(3, 2.0, out)
    return out, summary


@pytest.mark.parametrize("name", ["table.md", "rollouts.csv"])
def test_small_baseline_table_is_byte_identical(written, fixtures, name):
    out, _ = written
    assert (out / name).read_bytes() == (fixtures / "baseline_table_small" / name).read_bytes()


def _same(a, b, path="summary"):
    """``a`` equals ``b`` key for key and string for string; floats to 1e-12 relative: the
    last bit of a median over summed risks moves with the CPU's vector kernels and the numpy
    build (9.881505020533316 on an AMD EPYC here against ...318 in the fixture), which the
    rounded table.md and rollouts.csv above do not show."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), f"{path}: keys {sorted(a.keys() ^ b.keys())}"
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), f"{path}: {len(a)} items against {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12), f"{path}: {a!r} against {b!r}"
    else:
        assert a == b, f"{path}: {a!r} against {b!r}"


def test_small_baseline_summary_is_identical(written, fixtures):
    _, summary = written
    ref = json.loads((fixtures / "baseline_table_small/summary.json").read_text())
    _same(json.loads(json.dumps(summary)), ref)
    with pytest.raises(AssertionError, match="risk.median"):  # the comparison sees a real change
        moved = json.loads(json.dumps(summary))
        moved["methods"]["bb"]["risk"]["median"] *= 1 + 1e-9
        _same(moved, ref)


def test_a_method_sharing_the_batch_gets_its_rollouts_alone():
    """PID-MA's block of a BB/PID/PID-MA batch equals PID-MA run alone, row for row (the
    composite splits the rows; controllers, CGM noise and meals are per row)."""
    protocol = get_protocol("paper")
    names, seeds = ["child#003", "adult#007", "adolescent#002"], [2_000_004, 2_000_001, 7]
    shared = run_methods(
        {m: baseline_factory(m, protocol) for m in ("bb", "pid", "pidma")}, names, seeds, protocol, days=0.5
    )
    for method in ("bb", "pidma"):
        alone = run_rollouts(baseline_factory(method, protocol), names, seeds, protocol, days=0.5)
        for k in ("bg", "cgm", "insulin", "cho"):
            np.testing.assert_allclose(
                getattr(shared[method], k), getattr(alone, k), rtol=1e-6, atol=1e-6, err_msg=f"{method} {k}"
            )
    assert not np.allclose(shared["bb"].insulin, shared["pidma"].insulin)
    # one chunk per batch of at most max_batch rows, every method in each
    chunked = run_methods(
        {m: baseline_factory(m, protocol) for m in ("bb", "pidma")},
        names,
        seeds,
        protocol,
        days=0.5,
        max_batch=2,
    )
    np.testing.assert_allclose(chunked["pidma"].bg, shared["pidma"].bg, rtol=1e-6, atol=1e-6)


class _Log:
    """Basal insulin; records the rows it was reset with and what it sees."""

    def __init__(self, sim):
        self.n, self.resets = len(sim), []
        self.names = sim.names

    def reset(self, sim, rows=None):
        self.resets.append(None if rows is None else rows.tolist())

    def act(self, sim):
        assert len(sim.t) == len(sim.last("cgm")) == len(sim.upcoming_meals()) == self.n
        return sim.basal * (1.0 + len(self.resets))


def test_row_blocks_give_each_controller_its_rows():
    sim = Simulator(
        patient_table.table().rows(["adult#001", "child#002", "adult#003", "child#004"]), [1, 2, 3, 4]
    )
    blocks = RowBlocks(sim, [_Log, _Log])
    (va, a), (vb, b) = blocks.blocks
    assert a.names == ["adult#001", "child#002"] and b.names == ["adult#003", "child#004"]
    blocks.reset(sim, torch.tensor([0, 3]))
    assert a.resets == [[0]] and b.resets == [[1]]
    blocks.reset(sim)
    assert a.resets == [[0], None] and b.resets == [[1], None]
    torch.testing.assert_close(blocks.act(sim), sim.basal * 3.0)
    sim.step(blocks.act(sim))
    assert torch.equal(vb.t, sim.t[2:]) and torch.equal(va.last("cgm"), sim.last("cgm")[:2])
    assert torch.equal(vb.history("bg"), sim.history("bg")[2:])
    torch.testing.assert_close(vb.upcoming_meals(600), sim.upcoming_meals(600)[2:])
    with pytest.raises(ValueError, match="equal blocks"):
        RowBlocks(sim, [_Log] * 3)
