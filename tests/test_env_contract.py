"""One env contract across the three faces (docs/gymnasium.md, "One contract"): the TorchRL
GlucoseEnv, the Gymnasium GlucoseGymEnv and the native GlucoseVectorEnv take the same keywords,
seed alike, share bounds, sample patients per reset, render a trace and take a reward of the
last hour."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import glucorl  # noqa: F401  (registers glucorl/T1D-v0)
from glucorl import metrics
from glucorl.envs import EnvConfig, GlucoseEnv
from glucorl.gym_env import GlucoseGymEnv
from glucorl.gym_vector import GlucoseVectorEnv

SHORT = EnvConfig(episode_days=0.05)  # 3 steps
ZERO = np.zeros(1, np.float32)


def make_all(**kw):
    """The three faces of one patient with the same keywords."""
    return (
        GlucoseEnv(patient="child#002", **kw),
        GlucoseGymEnv(patient="child#002", **kw),
        GlucoseVectorEnv(1, patient="child#002", **kw),
    )


def test_the_same_keywords_reach_the_config_in_all_three():
    for env in make_all(meals="none", episode_days=0.1, seed_pool="validation", seed_base=3):
        assert env.cfg.sim.meals == "none" and env.cfg.episode_days == 0.1
        assert env.episodes.pool == "validation" and env.episodes.seed_bases[0] == 3
    for env in make_all(meals="predictable:1"):
        assert env.cfg.sim.meals == "predictable:1" and env.cfg.episode_days == 20.0
    # patients= and patient= are one keyword; a group gives its names
    assert GlucoseEnv(patients="adult").names == [f"adult#{i:03d}" for i in range(1, 11)]
    assert GlucoseVectorEnv(2, patients="child#001,adult#002").names == ["child#001", "adult#002"]
    assert GlucoseGymEnv(patients=["child#001", "adult#002"]).patients == ["child#001", "adult#002"]
    for cls in (GlucoseEnv, GlucoseGymEnv):
        with pytest.raises(ValueError, match="not both"):
            cls(patient="adult#001", patients="adult#002")
    for bad, err in (({"meals": "lunch"}, ValueError), ({"episode_days": 0}, ValueError)):
        for cls in (GlucoseEnv, GlucoseGymEnv, GlucoseVectorEnv):
            with pytest.raises(err):
                cls(**bad)
    for cls in (GlucoseEnv, GlucoseGymEnv, GlucoseVectorEnv):
        with pytest.raises(ValueError, match="unknown seed_pool"):
            cls(seed_pool="holdout")


def test_meals_none_eats_nothing_and_the_paper_schedule_eats():
    eaten = {}
    for meals in ("none", "paper"):
        env = GlucoseGymEnv("adult#001", meals=meals, episode_days=1.0)
        env.reset(seed=0)
        total, done = 0.0, False
        while not done:
            _, _, te, tr, info = env.step(ZERO)
            total += info["cho"]
            done = te or tr
        eaten[meals] = total
    assert eaten["none"] == 0.0 and eaten["paper"] > 10.0


def test_same_bounds_in_all_three():
    trl, single, vec = make_all()
    spec = trl.observation_spec["observation"]
    np.testing.assert_array_equal(spec.space.low[0].numpy(), single.observation_space.low)
    np.testing.assert_array_equal(spec.space.high[0].numpy(), single.observation_space.high)
    assert vec.single_observation_space == single.observation_space
    assert vec.single_action_space == single.action_space
    a = trl.action_spec.space
    assert float(a.low.min()) == single.action_space.low[0] == -1.0
    assert float(a.high.max()) == single.action_space.high[0] == 1.0


def test_one_seed_is_the_same_rollout_in_all_three():
    """reset(seed=k) / set_seed(k): pool index k, the same rollout in each face."""
    trl, single, vec = make_all(config=SHORT)
    obs_s, info_s = single.reset(seed=4)
    obs_v, info_v = vec.reset(seed=4)
    trl.set_seed(4)
    td = trl.reset()
    assert info_s["seed"] == info_v["seed"][0] == trl.episodes.seeds[0] == 4
    np.testing.assert_array_equal(obs_s, obs_v[0])
    np.testing.assert_array_equal(obs_s, td["observation"][0].numpy())
    for a in (0.4, 0.0, 0.9):
        o1, r1, *_ = single.step(np.array([a], np.float32))
        o2, r2, *_ = vec.step(np.array([[a]], np.float32))
        td = trl.step(td.set("action", torch.tensor([[a]]))).get("next")
        np.testing.assert_array_equal(o1, o2[0])
        np.testing.assert_array_equal(o1, td["observation"][0].numpy())
        assert r1 == r2[0] == pytest.approx(float(td["reward"][0, 0]), rel=1e-6)
    # the TorchRL env's rows, like the vector env's, take k, k + 1, ...
    env = GlucoseEnv(["adult#001", "child#001", "adult#002"], SHORT)
    env.set_seed(10)
    env.reset()
    assert env.episodes.seeds.tolist() == [10, 11, 12]
    vec3 = GlucoseVectorEnv(3, patients=["adult#001", "child#001", "adult#002"], config=SHORT)
    vec3.reset(seed=10)
    assert vec3.rollout_seeds.tolist() == [10, 11, 12]
    with pytest.raises(ValueError, match="non-negative int"):
        env.set_seed(-1)


def test_patients_are_sampled_per_reset_deterministically_under_a_seed():
    names = ["adult#001", "child#002", "adolescent#003"]

    def draws(seed, n=12):
        env = GlucoseGymEnv(patients=names, config=SHORT)
        first = env.reset(seed=seed)[1]["patient"]
        return [first] + [env.reset()[1]["patient"] for _ in range(n - 1)]

    a, b = draws(3), draws(3)
    assert a == b and set(a) == set(names)  # the same draws, every patient drawn
    assert any(draws(s) != a for s in (4, 5, 6))
    env = GlucoseGymEnv(patients="all", config=SHORT)
    seen = {env.reset(seed=s)[1]["patient"] for s in range(40)}
    assert len(seen) > 10 and seen <= set(env.patients) and len(env.patients) == 30
    # the drawn patient is the one simulated: the same rollout as a one-patient env
    env = GlucoseGymEnv(patients=names, config=SHORT)
    obs, info = env.reset(seed=1)
    one = GlucoseGymEnv(info["patient"], SHORT)
    obs1, info1 = one.reset(seed=1)
    np.testing.assert_array_equal(obs, obs1)
    o, r, *_ = env.step(np.array([0.5], np.float32))
    o1, r1, *_ = one.step(np.array([0.5], np.float32))
    np.testing.assert_array_equal(o, o1)
    assert r == r1 and env.sim.names == [info["patient"]]
    obs, info = env.reset(options={"patient": "child#002"})
    assert info["patient"] == "child#002"
    with pytest.raises(ValueError, match="not one of"):
        env.reset(options={"patient": "adult#009"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": 3})


def test_render_gives_the_trace_so_far_as_rgb():
    env = GlucoseGymEnv("adult#001", SHORT, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    env.step(np.array([0.8], np.float32))
    env.step(np.array([0.8], np.float32))
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5  # a drawing, not a blank
    assert not np.array_equal(first, frame)  # two more steps drawn
    assert len(env._trace.steps[0]) == 3
    assert GlucoseGymEnv("adult#001", SHORT).render() is None
    vec = gym.make_vec(
        "glucorl/T1D-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        patients="adult#001,child#001",
        config=SHORT,
        render_mode="rgb_array",
    )
    vec.reset(seed=0)
    vec.step(np.zeros((2, 1), np.float32))
    frames = vec.render()
    assert len(frames) == 2 and all(f.shape == (480, 640, 3) and f.dtype == np.uint8 for f in frames)
    with pytest.raises(ValueError, match="render_mode"):
        GlucoseGymEnv(render_mode="human")


def test_a_reward_of_the_last_hour_sees_12_bg_and_insulin_values():
    seen = []

    def penalise_insulin(bg, insulin):
        seen.append((bg.copy(), insulin.copy()))
        return float(-metrics.magni_risk(torch.as_tensor(bg[-1:]))[0] - 10.0 * insulin.sum())

    env = GlucoseGymEnv("adult#001", SHORT, reward_fn=penalise_insulin)
    ref = GlucoseGymEnv("adult#001", SHORT)
    env.reset(seed=0)
    ref.reset(seed=0)
    bgs, ins = [], []
    for a in (0.5, 0.5, 0.5):
        _, r, *_, info = env.step(np.array([a], np.float32))
        _, r0, *_ = ref.step(np.array([a], np.float32))
        bgs.append(info["bg"])
        ins.append(info["insulin"])
        bg, insulin = seen[-1]
        assert bg.shape == insulin.shape == (12,)
        assert bg[-1] == pytest.approx(info["bg"]) and insulin[-1] == pytest.approx(info["insulin"])
        assert r == pytest.approx(r0 - 10.0 * insulin.sum())  # the paper's part unchanged
    np.testing.assert_allclose(seen[-1][0][-3:], bgs)
    np.testing.assert_allclose(seen[-1][1][-3:], ins)
    assert seen[-1][1][-1] > 10 * seen[-1][1][0]  # the agent's 0.5·ω_b beside the warm-up's basal
    # by name, "paper" is the paper's reward; the same keyword in the other faces
    paper = GlucoseGymEnv("adult#001", SHORT, reward_fn="paper")
    paper.reset(seed=0)
    ref.reset(seed=0)
    for a in (0.2, 0.9):
        assert paper.step(np.array([a], np.float32))[1] == pytest.approx(
            ref.step(np.array([a], np.float32))[1]
        )
    calls = []
    td = GlucoseEnv(
        ["adult#001", "child#001"], SHORT, reward_fn=lambda b, i: calls.append(len(b)) or 1.0
    ).rollout(2)
    assert td["next", "reward"].flatten().tolist() == [1.0] * 4 and calls == [12] * 4
    vec = GlucoseVectorEnv(2, patients="adult", config=SHORT, reward_fn=lambda b, i: float(b.size))
    vec.reset(seed=0)
    assert vec.step(np.zeros((2, 1)))[1].tolist() == [12.0, 12.0]
    with pytest.raises(ValueError, match="finite float"):
        bad = GlucoseGymEnv("adult#001", SHORT, reward_fn=lambda b, i: float("nan"))
        bad.reset(seed=0)
        bad.step(ZERO)
    with pytest.raises(ValueError, match="unknown reward_fn"):
        GlucoseGymEnv(reward_fn="risk")
    with pytest.raises(ValueError, match="not both"):
        GlucoseGymEnv(reward=lambda bg: bg, reward_fn="paper")


def test_check_env_and_check_env_specs_with_the_new_keywords():
    env = gym.make(
        "glucorl/T1D-v0",
        patients=["adult#001", "child#002"],
        config=SHORT,
        meals="none",
        render_mode="rgb_array",
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # render modes tested through the spec, no warning
        check_env(env.unwrapped, skip_render_check=False)
    check_env_specs(GlucoseEnv(["adult#001", "child#002"], SHORT, meals="predictable:1", reward_fn="paper"))
    check_env_specs(GlucoseEnv(["adult#001"], EnvConfig(variant="oracle", episode_days=0.05)))


def test_the_examples_of_the_keywords_in_docs_gymnasium_run(tmp_path, monkeypatch):
    from test_docs import blocks, run_blocks

    code = blocks("gymnasium.md")["Install"]
    assert len(code) == 3
    ns = run_blocks(code, tmp_path, monkeypatch)
    assert ns["frame"].shape == (480, 640, 3) and ns["frame"].dtype == np.uint8
    assert ns["info"]["patient"] in ("adult#001", "child#002") and ns["info"]["seed"] == 3
    env = ns["env"]
    env.reset(seed=0)
    _, r, *_ = env.step(np.array([0.5], np.float32))
    ins = env.unwrapped.episodes.sim.history("insulin")[0, -12:].double().numpy()
    bg = env.unwrapped.episodes.sim.history("bg")[0, -12:].double().numpy()
    assert r == pytest.approx(ns["risk_and_insulin"](bg, ins))
