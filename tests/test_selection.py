"""Model selection: seed pools disjoint by construction over every plan, the rule's candidate
order, and the safety screen on the real simulator (a crafted overdosing checkpoint is refused
and the next candidate taken; a patient none of whose candidates passes is unsafe)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from glucorl import experiments as ex
from glucorl import patients as patient_table
from glucorl import seeds
from glucorl.agents import evaluate, selection, stacked
from glucorl.agents.checkpoints import policy_weights
from glucorl.agents.config import make_config
from workers.run import collector_first_seeds, seed_base


# ---------------------------------------------------------------------- seed pools
def _run_seeds(cfg, restart: int, collectors: int) -> dict[str, set[int]]:
    """Every seed a run of ``cfg`` with this restart may draw, pool by pool, through the code's
    own seed functions: its collectors' training ranges (as many resets as its epochs give
    each collector's rows), every epoch's validation seeds, its screening and test seeds."""
    b = seed_base(cfg, restart)
    episodes = cfg.epochs * cfg.n_envs  # resets of the run at its epoch budget
    firsts = collector_first_seeds(0, collectors)
    per = -(-episodes // collectors)
    train = {seeds.train_seed(b, f + i) for f in firsts for i in range(per)}
    val = {
        seeds.validation_seed(b, i) for e in range(cfg.epochs) for i in evaluate.validation_indices(cfg, e)
    }
    screen = {seeds.screen_seed(b, i) for i in range(cfg.screen_rollouts)}
    test = {seeds.seed_for_test(b, k) for k in range(cfg.test_rollouts)}
    return {"train": train, "validation": val, "screen": screen, "test": test}


@pytest.mark.parametrize("scale", ["paper", "laptop"])
def test_no_seed_is_in_two_pools_or_two_restarts_over_the_whole_plan(scale):
    """``launch.py paper --scale S --patients all``: every train stage's runs (patient ×
    restart), the seeds each can draw. A seed belongs to one pool only, and to the block of its
    restart only: two restarts of a patient share no training, validation, screening or test
    seed; the methods of one restart share the test seeds (paired comparisons)."""
    sc = ex.SCALES[scale]
    stages = [s for s in ex.plan(sc, patient_table.table().all_names()) if s.kind == "train"]
    assert stages and max(s.restarts for s in stages) >= 3
    by_pool: dict[str, dict[int, tuple]] = {p: {} for p in seeds.POOLS}
    for stage in stages:
        cfg = ex.stage_config(stage, sc)
        for r in range(stage.restarts):
            for pool, got in _run_seeds(cfg, r, collectors=16).items():
                assert {seeds.pool_of(s) for s in got} <= {pool}
                assert {seeds.base_of(s) for s in got} <= {seed_base(cfg, r)}
                for s in got:
                    by_pool[pool].setdefault(s, (stage.name, r))
                    assert by_pool[pool][s][1] == r, (pool, s, by_pool[pool][s], stage.name, r)
    used = [set(v) for v in by_pool.values()]
    for i in range(len(used)):
        for j in range(i + 1, len(used)):
            assert not used[i] & used[j]
    # the paper's protocol: every restart tested on its own 100 rollouts
    assert len({s for s in by_pool["test"] if seeds.base_of(s) < 3}) == 300


def test_seed_layout_keeps_base_0_and_refuses_what_leaves_a_block():
    assert seeds.seed_for_test(0, 57) == 2_000_057 and seeds.validation_seed(0, 3) == 1_000_003
    assert seeds.seed_for_test(1, 0) == 2_000_000 + seeds.BLOCK
    assert seeds.screen_seed(2, 4) == 3_000_000 + 2 * seeds.BLOCK + 4
    assert seeds.pool_of(seeds.screen_seed(0, 0)) == "screen"
    for bad in ((0, seeds.BLOCK), (seeds.BASES, 0), (-1, 0), (0, -1)):
        with pytest.raises(seeds.SeedPoolError, match="leaves its pool"):
            seeds.seed_for_test(*bad)
    with pytest.raises(ValueError, match="leave the validation pool"):
        make_config("laptop", "rl-scratch", epochs=10_000)


# ---------------------------------------------------------------------- candidates
def _rec(epoch, risk, min_bg=80.0, terminated=False):
    return {
        "epoch": epoch,
        "val_risk": risk,
        "val_min_bg": min_bg,
        "val_terminated": terminated,
        "val_steps": 576.0 if not terminated else 100.0,
        "val_reward": -risk,
    }


def test_candidates_follow_the_rule_across_restarts_and_begin_with_its_pick():
    records = [
        [_rec(0, 9.0), _rec(1, 5.0, min_bg=20.0), _rec(2, 6.0)],
        [_rec(0, 7.0), _rec(1, 6.0), _rec(2, 4.0, terminated=True)],
    ]
    order, rule = selection.candidates(records)
    assert rule == selection.RULE
    assert [(k, r["epoch"]) for k, r in order] == [(0, 2), (1, 1), (1, 0), (0, 0)]  # filtered; tie: restart 0
    k, rec, _ = selection.select(records)
    assert (k, rec["epoch"]) == (0, 2)
    # nothing passes the filter: the authors' order, their pick first
    bad = [[_rec(0, 3.0, min_bg=20.0), _rec(1, 9.0, terminated=True)], [_rec(0, 5.0, min_bg=25.0)]]
    order, rule = selection.candidates(bad)
    assert rule == selection.FALLBACK and len(order) == 3
    assert order[0] == (1, bad[1][0]) and selection.select(bad)[:2] == (1, bad[1][0])


def test_screening_takes_the_first_candidate_that_passes_and_records_every_one():
    records = [[_rec(e, 10.0 - e) for e in range(12)]]
    sc = selection.Screening(records, rollouts=100, days=2.0)
    chunk = sc.next_chunk()
    assert [r["epoch"] for _, r in chunk] == list(range(11, 3, -1)) and len(chunk) == selection.SCREEN_CHUNK
    figs = [
        {"rollouts": 100, "days": 2.0, "failures": f, "min_bg": lo, "seconds": 0.1}
        for f, lo in [(3, 0.0), (0, 25.0), (0, 31.0), (0, 50.0)] + [(0, 60.0)] * 4
    ]
    sc.add(figs)
    assert sc.done and sc.safe
    k, rec, rule = sc.pick()
    assert (k, rec["epoch"]) == (0, 9) and "safety screen passes" in rule
    d = sc.to_dict()
    assert [(c["epoch"], c["failures"], c["min_bg"], c["passed"]) for c in d["candidates"]] == [
        (11, 3, 0.0, False),
        (10, 0, 25.0, False),
        (9, 0, 31.0, True),
    ]
    assert d["safe"] and d["rollouts"] == 100 and d["seconds"] == pytest.approx(0.3)


def test_screening_with_no_candidate_passing_is_unsafe_and_keeps_the_rules_pick():
    records = [[_rec(e, 10.0 - e) for e in range(10)]]
    sc = selection.Screening(records, rollouts=4, days=1.0)
    fail = {"rollouts": 4, "days": 1.0, "failures": 1, "min_bg": 2.0, "seconds": 0.0}
    sc.add([fail] * len(sc.next_chunk()))
    assert not sc.done and len(sc.next_chunk()) == 2
    with pytest.raises(RuntimeError):
        sc.pick()
    sc.add([fail] * 2)
    assert sc.done and not sc.safe and sc.next_chunk() == []
    k, rec, rule = sc.pick()
    assert (k, rec["epoch"]) == (0, 9) and "UNSAFE" in rule
    assert not sc.to_dict()["safe"] and len(sc.to_dict()["candidates"]) == 10


# ------------------------------------------------------- the screen on the simulator
def crafted_weights(cfg, actions: list[float]):
    """Policies [len(actions)] that ignore their observation and always act tanh(μ) = a."""
    p, st = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(len(actions))))
    with torch.no_grad():
        p["actor", "head", "w"].zero_()
        p["actor", "head", "b"].zero_()
        p["actor", "head", "b"][:, 0] = torch.atanh(torch.tensor(actions).clamp(-0.999, 0.999))
    return policy_weights(p, st)


def test_the_screen_refuses_an_overdosing_checkpoint_and_takes_the_next_candidate(monkeypatch):
    """Candidate 1 always gives 6 × basal (a = 1 of the laptop's residual map), candidate 2 the
    basal rate (a = 0): on 4 one-day screening rollouts of adult#001 the first goes below 30
    mg/dL (and fails), the second does not; the screen takes the second."""
    cfg = dataclasses.replace(make_config("laptop", "rl-scratch"), screen_rollouts=4, screen_days=1.0)
    figs = evaluate.screen(crafted_weights(cfg, [1.0, 0.0]), cfg, [("adult#001", 0), ("adult#001", 0)])
    assert [f["rollouts"] for f in figs] == [4, 4]
    assert figs[0]["min_bg"] < selection.MIN_BG_SELECT and not selection.passes_screen(figs[0])
    assert figs[1]["failures"] == 0 and figs[1]["min_bg"] >= selection.MIN_BG_SELECT
    assert selection.passes_screen(figs[1])
    sc = selection.Screening([[_rec(0, 6.0), _rec(1, 5.0)]], cfg.screen_rollouts, cfg.screen_days)
    assert [r["epoch"] for _, r in sc.next_chunk()] == [1, 0]  # the overdosing one is the rule's pick
    sc.add(figs)
    k, rec, _ = sc.pick()
    assert sc.safe and rec["epoch"] == 0
    # the screening seeds are their own: not the validation's nor the test's
    used, real = [], evaluate.run_rollouts
    monkeypatch.setattr(
        evaluate,
        "run_rollouts",
        lambda make, patients, s, *a, **kw: used.extend(s) or real(make, patients, s, *a, **kw),
    )
    evaluate.screen(
        crafted_weights(cfg, [0.0]), dataclasses.replace(cfg, screen_days=0.1), [("adult#001", 1)]
    )
    assert used == [seeds.screen_seed(1, i) for i in range(4)]


def test_the_paper_report_lists_the_tables_unsafe_runs_and_not_a_studys_extra_checkpoints(tmp_path):
    import json

    from glucorl import report

    stage = ex.Stage("test-rl-scratch", "test", method="rl-scratch", patients=("adult#001",), restarts=2)
    (tmp_path / stage.name).mkdir()
    items = [
        ex.Item("rl-scratch", "adult#001", 0, 0, epoch=3, safe=True),
        ex.Item("rl-scratch", "adult#001", 1, 1, epoch=5, safe=False),
        ex.Item("rl-scratch@screened", "adult#001", 0, 0, epoch=4, safe=False),
    ]
    (tmp_path / stage.name / "items.json").write_text(json.dumps({"items": [vars(i) for i in items]}))
    assert report.unsafe_runs(tmp_path, [stage]) == ["rl-scratch adult#001 restart 1"]
