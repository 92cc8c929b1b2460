"""The paper's RL methods as the authors ran them (protocol §5-§6): RL-MA's action map, Oracle
without normalisation, the temperature's start at the reward scale (kept in checkpoints, not
carried by RL-Trans), no update before one epoch of a run's own transitions, budgets of
updates, validation on a new seed every epoch, and the authors' fallback of model selection."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from glucorl import evaluation
from glucorl.agents import checkpoints, stacked
from glucorl.agents.config import PRESETS, make_config
from glucorl.agents.networks import NetConfig, make_modules
from glucorl.agents.sac import SACConfig, StackedSAC
from glucorl.agents.selection import FALLBACK, fallback_epoch, select
from glucorl.controllers import AnnouncedBolus
from glucorl.envs import ActionMap, EnvConfig, episode_figures
from glucorl.jobs import JOB_FORMAT, JobError, check_resume
from glucorl.simulation.simulator import SimConfig

PATIENTS = ["child#001", "adolescent#004", "adult#001"]


def f32(a: float) -> float:
    """An action as the policy gives it (float32), as a Python float."""
    return float(torch.tensor(a, dtype=torch.float32))


# ------------------------------------------------------------------ RL-MA's action map
def _one_day_of_maps(configs: dict[str, EnvConfig], actions: tuple[float, ...]):
    """One day of the stored start for PATIENTS (seed 0), the rows stepped under the bolus
    alone; per step, the insulin (U/min) each (config, a) map asks for and the announced bolus
    rate bolus/5 of an independent AnnouncedBolus."""
    sim = evaluation.warmed_up(PATIENTS, [0, 0, 0], SimConfig(dbar_units="paper", meals="paper"), days=1)
    maps = {(name, a): ActionMap(sim, cfg) for name, cfg in configs.items() for a in actions}
    ref = AnnouncedBolus(sim)
    out = {key: [] for key in maps}
    bolus = []
    for _ in range(288):
        rate = ref(sim.upcoming_meals(), sim.last("cgm"), sim.t) / sim.config.control_minutes
        for (name, a), m in maps.items():
            out[name, a].append(m(sim, torch.full((len(sim), 1), a)))
        bolus.append(rate)
        sim.step(torch.clamp(rate, min=0.0))
    return sim, {k: torch.stack(v) for k, v in out.items()}, torch.stack(bolus)


def test_authors_ma_map_trims_the_bolus_and_floors_once():
    """insulin = max(0, a·ω_b + bolus/5): a = 0 is exactly the bolus (0 between meals); a < 0
    lowers the total below the bolus at meals, never below 0; a > 0 adds a·ω_b to it."""
    cfg = EnvConfig(variant="ma")
    assert cfg.ma_map == "authors"
    sim, ins, bolus = _one_day_of_maps({"authors": cfg}, (-0.2, 0.0, 0.2))
    omega = cfg.action_scale * sim.basal
    meal = bolus != 0
    a = f32(0.2)
    assert meal.any(0).all() and (bolus > 0).any()
    torch.testing.assert_close(ins["authors", 0.0], torch.clamp(bolus, min=0.0), rtol=0, atol=0)
    assert (ins["authors", 0.0][~meal] == 0).all()
    low = ins["authors", -0.2]
    assert (low >= 0).all() and (low[~meal] == 0).all()
    torch.testing.assert_close(low, torch.clamp(-a * omega + bolus, min=0.0), rtol=0, atol=0)
    trimmed = (low > 0) & (low < bolus)
    assert trimmed.any() and (low <= torch.clamp(bolus, min=0.0)).all()  # trims, not only zeroes
    torch.testing.assert_close(ins["authors", 0.2], torch.clamp(a * omega + bolus, min=0.0), rtol=0, atol=0)


def test_floored_ma_map_is_the_former_map_exactly():
    """ma_map=floored is glucorl's former RL-MA map, bit for bit: the agent's part floored
    first (with or without the basal under it), then the bolus added and the sum floored."""
    configs = {
        "floored": EnvConfig(variant="ma", ma_map="floored"),
        "floored+basal": EnvConfig(variant="ma", ma_map="floored", residual_basal=True, action_scale=5.0),
    }
    sim, ins, bolus = _one_day_of_maps(configs, (-0.2, 0.0, 0.2))
    for name, cfg in configs.items():
        omega = cfg.action_scale * sim.basal
        for a in (-0.2, 0.0, 0.2):
            a_t = torch.full_like(sim.basal, f32(a))
            own = (
                torch.clamp(sim.basal + a_t * omega, min=0.0)
                if cfg.residual_basal
                else torch.clamp(a_t, min=0.0) * omega
            )
            assert torch.equal(ins[name, a], torch.clamp(own + bolus, min=0.0))
    meal = bolus != 0
    assert torch.equal(
        ins["floored+basal", 0.0][~meal], sim.basal.expand_as(bolus)[~meal]
    )  # basal between meals
    assert (ins["floored+basal", 0.0][bolus > 0] > bolus[bolus > 0]).all()  # and under the bolus
    assert torch.equal(ins["floored", -0.2], ins["floored", 0.0])  # a < 0 cannot trim it


def test_ma_map_settings_and_presets():
    with pytest.raises(ValueError, match="invalid ma_map='pump'; valid: authors, floored"):
        EnvConfig(variant="ma", ma_map="pump")
    with pytest.raises(ValueError, match="no basal under the bolus"):
        EnvConfig(variant="ma", residual_basal=True)
    EnvConfig(variant="ma", residual_basal=True, ma_map="floored")
    EnvConfig(variant="scratch", residual_basal=True)  # the map of RL-MA only
    for preset in PRESETS:
        env = make_config(preset, "rl-ma").env
        assert env.variant == "ma" and env.ma_map == "authors" and not env.residual_basal
    assert make_config("laptop", "rl-scratch").env.residual_basal  # the other methods keep it
    with pytest.raises(ValueError, match="no basal under the bolus"):
        make_config("laptop", "rl-ma", **{"env.residual_basal": True})
    former = make_config("laptop", "rl-ma", **{"env.residual_basal": True, "env.ma_map": "floored"})
    assert former.env.ma_map == "floored"


def test_job_folders_without_ma_map_resume_with_the_map_they_ran():
    """A job.json written before ``ma_map`` existed: an RL-MA job ran the floored map (it
    resumes only as that), any other job is the same job as today's default."""
    for method, same in (("rl-scratch", {}), ("rl-ma", {"env.ma_map": "floored"})):
        asked = {
            "format": JOB_FORMAT,
            "request": {"method": method},
            "config": make_config("paper", method, **same).to_dict(),
        }
        old = json.loads(json.dumps(asked))
        del old["config"]["env"]["ma_map"]
        check_resume(old, asked)
    asked = {
        "format": JOB_FORMAT,
        "request": {"method": "rl-ma"},
        "config": make_config("paper", "rl-ma").to_dict(),
    }
    old = json.loads(json.dumps(asked))
    del old["config"]["env"]["ma_map"]
    with pytest.raises(JobError, match="env.ma_map: 'floored' \\(saved\\) vs 'authors'"):
        check_resume(old, asked)


def test_a_source_of_another_ma_map_is_refused():
    cfg = make_config("smoke", "rl-ma")
    states = stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [0]), cfg.net, cfg.env.obs_shape
    )
    ck = checkpoints.checkpoint(cfg, "adult#001", states[0], {}, 0.0)
    checkpoints.check_source(ck, cfg)
    del ck["env"]["ma_map"]  # written before ma_map: the floored map
    with pytest.raises(checkpoints.CheckpointError, match="ma_map='floored'"):
        checkpoints.check_source(ck, cfg)
    scratch = make_config("smoke", "rl-scratch")
    states = stacked.to_states(
        *stacked.init_params(scratch.net, scratch.env.obs_shape, [0]), scratch.net, scratch.env.obs_shape
    )
    old = checkpoints.checkpoint(scratch, "adult#001", states[0], {}, 0.0)
    del old["env"]["ma_map"]
    checkpoints.check_source(old, make_config("smoke", "rl-trans"))  # the map means nothing there


# ------------------------------------------------------------------ Oracle
def test_oracle_has_no_normalisation_layer_in_any_preset_and_batchnorm_stays_an_option():
    for preset in PRESETS:
        net = make_config(preset, "oracle").net
        assert net.kind == "mlp" and not net.batch_norm
        assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in make_modules(net, (13,))[0].modules())
        bn = make_config(preset, "oracle", **{"net.batch_norm": True}).net
        assert bn.batch_norm and bn.hidden == net.hidden and bn.layers == net.layers
    bn = make_config("smoke", "oracle", **{"net.batch_norm": True}).net
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in make_modules(bn, (13,))[0].modules())
    _, stats = stacked.init_params(bn, (13,), [0])
    assert stats["actor", "l0", "mean"].shape == (1, bn.hidden)
    assert make_config("paper", "oracle").net.hidden == 256 and make_config("paper", "oracle").net.layers == 2


# ------------------------------------------------------------------ temperature
def test_alpha_starts_at_the_reward_scale_unless_set():
    for preset in PRESETS:
        for method in ("rl-scratch", "rl-trans", "rl-ma", "oracle"):
            cfg = make_config(preset, method)
            assert cfg.sac.alpha_init == cfg.env.reward_scale
    assert make_config("paper", "rl-scratch").sac.alpha_init == 1.0
    assert make_config("laptop", "rl-scratch").sac.alpha_init == 0.01
    assert make_config("laptop", "rl-scratch", **{"env.reward_scale": 0.5}).sac.alpha_init == 0.5
    given = make_config("laptop", "rl-scratch", **{"env.reward_scale": 0.5, "sac.alpha_init": 2.0})
    assert given.sac.alpha_init == 2.0
    with pytest.raises(ValueError, match="sac: invalid alpha_init=0"):
        make_config("laptop", "rl-scratch", **{"sac.alpha_init": 0})


@pytest.fixture
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.mark.parametrize(
    "net, shape", [(NetConfig("mlp", 32, 2), (2, 48)), (NetConfig("gru", 8, 2), (2, 12))], ids=["mlp", "gru"]
)
@pytest.mark.parametrize("s", [0.25, 0.01])
def test_scaled_rewards_with_alpha_at_the_scale_are_the_same_problem(float64, monkeypatch, net, shape, s):
    """At step 0, on the same batch and noise, a run with rewards × s, α₀ = s and critics whose
    outputs are s times the unscaled run's (its Q and V heads × s: what a critic of rewards × s
    is) has s times the unscaled run's (α₀ = 1) losses, in float64:

    * the policy loss α·log π − Q (regulariser 1e-3·(μ² + log σ²) off: it is not scaled);
    * the TD errors of Q and V, seen through a squared loss in place of Huber (losses s² ×:
      Huber with δ = 1 is not homogeneous, so those two losses are s² × only where every
      error is below 1 and about s × where all are far above);
    * the temperature's gradient is the same (log α differs by ln s, the loss by a constant).

    s = 0.25, a power of 2: bit for bit. s = 0.01: within 2 ulp (relative 4.4e-16), the
    rounding of the products by 0.01 and of α = exp(ln 0.01). With the SAME critics the
    losses are not s times at all (V_target(s') and Q would stay unscaled)."""
    monkeypatch.setattr(F, "smooth_l1_loss", lambda x, y, reduction: 0.5 * (x - y) ** 2)
    p, st = stacked.init_params(net, shape, [0, 1])
    ps = p.clone()
    for name in ("qvalue", "value"):
        ps[name, "head", "w"] = ps[name, "head", "w"] * s
        ps[name, "head", "b"] = ps[name, "head", "b"] * s
    g = torch.Generator().manual_seed(0)
    K, B = 2, 64
    batch = TensorDict(
        {
            "observation": torch.randn(K, B, *shape, generator=g),
            "action": torch.rand(K, B, 1, generator=g) * 2 - 1,
            "reward": -25 * torch.rand(K, B, 1, generator=g),
            "terminated": torch.rand(K, B, 1, generator=g) < 0.1,
            "next_observation": torch.randn(K, B, *shape, generator=g),
        },
        [K, B],
    )
    noise = torch.randn(K, B, 1, generator=g)
    scaled = batch.clone()
    scaled["reward"] = batch["reward"] * s
    a = StackedSAC(p, st, net, SACConfig(policy_reg=0.0, alpha_init=1.0))
    b = StackedSAC(ps, st, net, SACConfig(policy_reg=0.0, alpha_init=s))
    la, lb = a.losses(batch, noise), b.losses(scaled, noise)
    assert la["loss_actor"].dtype == torch.float64
    expect = {
        "loss_actor": s * la["loss_actor"],
        "loss_qvalue": s * s * la["loss_qvalue"],
        "loss_value": s * s * la["loss_value"],
    }
    for key, want in expect.items():
        if s == 0.25:
            assert torch.equal(lb[key], want), key
        else:
            torch.testing.assert_close(lb[key], want, rtol=1e-15, atol=0)
    (grad_a,) = torch.autograd.grad(la["loss_alpha"].sum(), a.log_alpha)
    (grad_b,) = torch.autograd.grad(lb["loss_alpha"].sum(), b.log_alpha)
    assert torch.equal(grad_a, grad_b)


def test_rl_trans_restarts_alpha_and_checkpoints_carry_it():
    """A checkpoint holds its run's ln α; a learner started from it (RL-Trans's path:
    ``checkpoints.stacked_networks``) starts at ln ``alpha_init`` = ln s, not the source's."""
    from workers.learner import LearnerWorker

    src_cfg = make_config("smoke", "rl-scratch")
    p, st = stacked.init_params(src_cfg.net, src_cfg.env.obs_shape, [0])
    (source,) = checkpoints.per_run(p, st, src_cfg, ["adult#001"], [{"epoch": 7}], torch.tensor([1.5]))
    assert source["log_alpha"] == 1.5
    cfg = make_config("smoke", "rl-trans")
    threads = torch.get_num_threads()
    try:
        learner = LearnerWorker(cfg, checkpoints.stacked_networks([source] * 2, cfg), seed=0)
    finally:
        torch.set_num_threads(threads)
    torch.testing.assert_close(learner.sac.log_alpha, torch.full((2,), math.log(cfg.env.reward_scale)))
    assert torch.equal(learner.sac.params["actor", "head", "w"][1], p["actor", "head", "w"][0])


# ------------------------------------------------------------------ warm start
def test_no_update_before_one_epoch_as_the_authors_in_the_paper_preset_and_for_rl_trans():
    """The authors' loop (protocol §6): no uniform-random phase and no update before one epoch of
    the run's own transitions: every method of the paper preset, RL-Trans in every preset.
    The laptop and smoke presets keep their random frames for the methods from scratch."""
    for method in ("rl-scratch", "rl-trans", "rl-ma", "oracle"):
        cfg = make_config("paper", method)
        assert cfg.random_frames == 0 and cfg.learn_after == cfg.epoch_frames == 5760 == cfg.learn_start
        assert cfg.budget.planned() == ((50, 49 * 5760) if method == "rl-trans" else (300, 299 * 5760))
    for preset in PRESETS:
        cfg = make_config(preset, "rl-trans")
        assert cfg.random_frames == 0 and cfg.learn_start == cfg.learn_after == cfg.epoch_frames
    laptop = make_config("laptop", "rl-scratch")
    assert (laptop.random_frames, laptop.learn_after, laptop.learn_start) == (2000, 0, 2000)
    assert make_config("laptop", "rl-trans").epoch_frames == 576 * 8
    # one epoch of the final config's episodes and rollouts, unless learn_after is given
    assert make_config("laptop", "rl-trans", n_envs=2, **{"env.episode_days": 1.0}).learn_after == 288 * 2
    assert make_config("paper", "rl-trans", learn_after=300).learn_start == 300
    with pytest.raises(ValueError, match="invalid random_frames=100 for rl-trans"):
        make_config("laptop", "rl-trans", random_frames=100)


def test_an_updates_budget_gives_its_epochs_and_needs_learning():
    cfg = make_config("laptop", "rl-scratch", updates=120_000)
    # 2,000 frames before learning, 2,304 updates per epoch: spent within epoch 52
    assert cfg.budget.planned() == (53, 120_000) and cfg.budget.epochs_for(120_000) == 53
    assert make_config("laptop", "rl-scratch", updates=120_000, epochs=10).budget.planned() == (
        10,
        0.5 * (10 * 4608 - 2000),
    )
    assert make_config("laptop", "rl-trans", updates=20_000).budget.planned() == (10, 20_000)
    assert (
        make_config("laptop", "rl-scratch", updates=1.2e5).updates == 120_000
    )  # --set reads 1.2e5 as a float
    with pytest.raises(ValueError, match="invalid updates=0"):
        make_config("laptop", "rl-scratch", updates=0)
    with pytest.raises(ValueError, match="utd=0"):
        make_config("laptop", "rl-scratch", updates=10, utd=0)


def test_the_budget_owns_the_updates_owed_and_when_training_is_done():
    """One rule for the plan (``Budget.planned``) and the driver (``Budget.owed`` from the frame
    count its learning started at, ``Budget.done`` at an epoch end)."""
    b = make_config("laptop", "rl-scratch", updates=120_000, minutes=30.0).budget
    assert (b.epochs, b.updates, b.minutes, b.utd, b.learn_start, b.epoch_frames) == (
        1000,
        120_000,
        30.0,
        0.5,
        2000,
        4608,
    )
    assert b.owed(1999) == 0.0 and b.owed(2000) == 0.0 and b.owed(3000) == 500.0
    assert b.owed(3000, learn_from=2010) == 495.0  # a collector call overshot learn_start
    assert b.owed(10**9) == 120_000  # never past the budget
    assert b.planned() == (53, b.owed(53 * 4608)) == (53, 120_000)
    assert not b.done(52, 119_999, 29.9) and not b.counts_epochs
    assert b.done(52, 120_000, 1.0) and b.done(1, 0, 30.0) and b.done(1000, 0, 0.0)
    plain = make_config("laptop", "rl-scratch", minutes=None).budget
    assert plain.counts_epochs and plain.owed(10**9) == 0.5 * (10**9 - 2000)
    assert not plain.done(999, 10**9, 10**6) and plain.done(1000, 0, 0.0)


def test_job_folders_without_the_warm_start_budget_and_validation_settings_resume_as_they_ran():
    """A job.json from before ``learn_after``, ``val_seeds``, ``updates`` and the screen: those
    jobs learned from their random frames, validated on fixed seeds, had no updates budget and
    no screen (a laptop job of then asked for all of these; today's laptop preset differs)."""
    added = ("learn_after", "val_seeds", "updates", "screen_rollouts", "screen_days")
    then = make_config("laptop", "rl-scratch", val_seeds="fixed", screen_rollouts=0, val_rollouts=4)
    asked = {"format": JOB_FORMAT, "request": {"method": "rl-scratch"}, "config": then.to_dict()}
    old = json.loads(json.dumps(asked))
    for key in added:
        del old["config"][key]
    check_resume(old, asked)
    asked["config"] = make_config("laptop", "rl-scratch").to_dict()
    with pytest.raises(
        JobError,
        match="config.screen_rollouts: 0 \\(saved\\) vs 100; config.val_rollouts: 4 "
        "\\(saved\\) vs 32; config.val_seeds: "
        "'fixed' \\(saved\\) vs 'per-epoch'",
    ):
        check_resume(old, asked)
    asked["config"] = make_config("paper", "rl-scratch").to_dict()
    old = json.loads(json.dumps(asked))
    for key in added:
        del old["config"][key]
    with pytest.raises(
        JobError,
        match="config.learn_after: 0 \\(saved\\) vs 5760; config.val_seeds: "
        "'fixed' \\(saved\\) vs 'per-epoch'",
    ):
        check_resume(old, asked)


# ------------------------------------------------------------------ validation seeds
def test_validation_takes_a_new_seed_every_epoch_or_the_same_ones(monkeypatch):
    """``val_seeds=per-epoch`` (the paper preset's, protocol §6): epoch e validates on validation
    seeds e·n + i of the base's validation block, new ones every epoch (every preset's
    default); ``fixed`` on the same n every epoch. Never a seed of another pool: past the
    base's block it raises."""
    from glucorl import seeds
    from glucorl.agents import evaluate

    for preset in ("paper", "laptop", "smoke"):
        assert (
            make_config(preset, "rl-scratch").val_seeds
            == make_config(preset, "rl-trans").val_seeds
            == "per-epoch"
        )
    with pytest.raises(ValueError, match="invalid val_seeds='daily'; valid: per-epoch, fixed"):
        make_config("smoke", "rl-scratch", val_seeds="daily")
    used = []

    def spy(make, patients, seed_list, *args, **kw):
        used.append(list(seed_list))
        return real(make, patients, seed_list, *args, **kw)

    real = evaluate.run_rollouts
    monkeypatch.setattr(evaluate, "run_rollouts", spy)
    runs = [("adult#001", 0), ("child#001", 1)]
    figures = {}
    for mode in ("per-epoch", "fixed"):
        cfg = make_config("smoke", "rl-scratch", val_rollouts=2, val_seeds=mode)
        p, st = stacked.init_params(cfg.net, cfg.env.obs_shape, [0, 1])
        for epoch in (0, 1, 7):
            figures[mode, epoch] = evaluate.validate(checkpoints.policy_weights(p, st), cfg, runs, epoch)
    first = {
        (mode, e): 2 * e if mode == "per-epoch" else 0 for mode in ("per-epoch", "fixed") for e in (0, 1, 7)
    }
    assert used == [
        [seeds.validation_seed(b, first[key] + i) for _, b in runs for i in range(2)] for key in first
    ]
    assert all(seeds.pool_of(x) == "validation" for u in used for x in u)
    assert figures["per-epoch", 0] == figures["fixed", 0] == figures["fixed", 7]  # the same seeds
    assert figures["per-epoch", 1] != figures["per-epoch", 0]  # new seeds
    cfg = make_config("smoke", "rl-scratch", val_seeds="per-epoch")
    assert list(evaluate.validation_indices(cfg, 5)) == [5]
    p, st = stacked.init_params(cfg.net, cfg.env.obs_shape, [0])
    with pytest.raises(seeds.SeedPoolError, match="leaves its pool"):  # it would be a test seed
        evaluate.validate(checkpoints.policy_weights(p, st), cfg, [("adult#001", 0)], seeds.BLOCK)


# ------------------------------------------------------------------ selection fallback
def _rec(epoch, steps, min_bg, reward, risk=5.0):
    return {
        "epoch": epoch,
        "val_risk": risk,
        "val_min_bg": min_bg,
        "val_terminated": steps < 2880,
        "val_steps": float(steps),
        "val_reward": reward,
    }


def test_fallback_is_the_authors_get_best_itr():
    """No epoch passes the filter: the longest validation runs, then min BG >= 30, then the
    highest mean reward (not the lowest risk); where no long run reaches 30 mg/dL, >= 0.9 × the
    best min BG of the long runs."""
    recs = [
        _rec(0, 2880, 25.0, -9.0, risk=1.0),  # full length but hypo: filtered out by the rule
        _rec(1, 1500, 90.0, -2.0),  # short run, best reward: not the longest
        _rec(2, 2880, 28.0, -6.0),
        _rec(3, 2880, 20.0, -3.0),  # below 0.9 × 28 = 25.2
        _rec(4, 2880, 26.0, -5.0),  # winner: long, >= 25.2, best reward among them
        _rec(5, 2880, 25.2, -7.0),
    ]
    assert fallback_epoch(recs)["epoch"] == 4
    assert fallback_epoch(recs[:3])["epoch"] == 2  # 25 < 25.2: only epoch 2 is left
    recs30 = recs + [_rec(6, 2880, 31.0, -8.0), _rec(7, 2880, 45.0, -7.5)]
    for r in recs30:
        r["val_terminated"] = True  # every epoch dropped by the filter
    assert fallback_epoch(recs30)["epoch"] == 7  # >= 30 exists: the best reward of those
    tie = [_rec(0, 2000, 40.0, -4.0), _rec(1, 2000, 40.0, -4.0)]
    assert fallback_epoch(tie)["epoch"] == 0  # first on a tie, as idxmax
    # across restarts: the pooled epochs, and the restart they belong to
    assert select([recs[:2], recs[2:]]) == (1, recs[4], FALLBACK)


def test_fallback_reads_records_written_before_its_figures():
    old = [
        {"epoch": 0, "val_risk": 3.0, "val_min_bg": 26.0, "val_terminated": False},
        {"epoch": 1, "val_risk": 2.0, "val_min_bg": 80.0, "val_terminated": True},
        {"epoch": 2, "val_risk": 4.0, "val_min_bg": 28.0, "val_terminated": False},
    ]
    assert fallback_epoch(old)["epoch"] == 0  # not terminated: longest; 26 >= 0.9 × 28; −risk


def test_episode_figures_stop_where_the_env_would():
    cfg = EnvConfig(reward_scale=0.01)
    bg = np.array([[140.0, 140.0, 140.0, 140.0], [140.0, 5.0, 140.0, 1200.0], [140.0, 140.0, 140.0, 1001.0]])
    f = episode_figures(bg, cfg)
    assert f["steps"].tolist() == [4, 2, 4]
    from glucorl.metrics import magni_risk

    r140, r5 = float(magni_risk(140.0)), float(magni_risk(5.0))
    np.testing.assert_allclose(
        f["reward"], [-4 * r140, -r140 - r5 - 1e5, -3 * r140 - float(magni_risk(1001.0)) - 1e5]
    )


def test_validation_records_its_run_length_and_mean_reward():
    from glucorl.agents.evaluate import validate

    cfg = make_config("smoke", "rl-scratch", val_rollouts=2)
    p, st = stacked.init_params(cfg.net, cfg.env.obs_shape, [0, 1])
    figs = validate(checkpoints.policy_weights(p, st), cfg, [("adult#001", 0), ("child#001", 1)], 0)
    steps = round(cfg.val_days * 1440 / 5)
    for f in figs:
        assert f["val_steps"] == (steps if not f["val_terminated"] else f["val_steps"])
        assert 0 < f["val_steps"] <= steps
        assert f["val_reward"] < 0 and (f["val_terminated"] or abs(f["val_reward"] + f["val_risk"]) < 1e-3)


def test_saved_envs_read_back_with_the_map_they_ran():
    """``EnvConfig.from_saved`` (``launch.py evaluate`` reads a checkpoint's env with it): an
    RL-MA env saved before ``ma_map`` ran the floored map; a saved env reads back as itself."""
    import dataclasses

    for preset, method in (("laptop", "rl-ma"), ("paper", "rl-ma"), ("laptop", "rl-scratch")):
        env = make_config(preset, method).env
        assert EnvConfig.from_saved(dataclasses.asdict(env)) == env
    old = dataclasses.asdict(
        make_config("laptop", "rl-ma", **{"env.ma_map": "floored", "env.residual_basal": True}).env
    )
    del old["ma_map"]
    assert EnvConfig.from_saved(old).ma_map == "floored" and EnvConfig.from_saved(old).residual_basal
    old = dataclasses.asdict(make_config("laptop", "rl-scratch").env)
    del old["ma_map"]
    assert EnvConfig.from_saved(old).ma_map == "authors"
