"""The Gymnasium face of the environment (glucorl/gym_env.py, id glucorl/T1D-v0)."""

import importlib
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import glucorl
from glucorl import metrics
from glucorl.envs import EnvConfig, GlucoseEnv
from glucorl.gym_env import GlucoseGymEnv
from glucorl.seeds import SeedPoolError

SHORT = EnvConfig(episode_days=0.05)  # 14.4 min -> 3 steps
MAX = np.ones(1, dtype=np.float32)


def run_until_done(env, action, limit=2000):
    for n in range(1, limit + 1):
        obs, r, term, trunc, info = env.step(action() if callable(action) else action)
        if term or trunc:
            return n, obs, r, term, trunc, info
    raise AssertionError("episode did not end")


@pytest.mark.filterwarnings("error:.*Box observation space m.* is (-)?infinity")
def test_check_env_passes():
    env = gym.make("glucorl/T1D-v0", config=SHORT)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)  # through make's wrappers (passive checker)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs.shape == (2, 48) and obs.dtype == np.float32 and isinstance(r, float)
    assert set(info) >= {"bg", "cgm", "insulin", "cho", "seed", "patient"}
    assert env.observation_space.shape == (2, 48)
    assert env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_observations_lie_in_finite_bounds_down_to_the_sensor_clip():
    env = GlucoseGymEnv("child#001", EnvConfig(episode_days=2))
    low, high = env.observation_space.low, env.observation_space.high
    assert np.isfinite(low).all() and np.isfinite(high).all()
    # ln(40/140), ln(400/140) (the paper's sensor); ln(1 + pump max / basal) above ln(1 + 43.2)
    assert low[0, 0] == pytest.approx(np.log(40 / 140), abs=1e-6)
    assert high[0, 0] == pytest.approx(np.log(400 / 140), abs=1e-6)
    assert low[1, 0] <= 0 and high[1, 0] > np.log1p(43.2)
    obs, _ = env.reset(seed=0)
    assert obs in env.observation_space
    term = trunc = False
    while not (term or trunc):  # the pump's maximum action until BG < 10 mg/dL
        obs, _, term, trunc, _ = env.step(MAX)
        assert obs in env.observation_space
    assert term and obs[0].min() == pytest.approx(low[0, 0], abs=1e-5)  # CGM at its clip


def test_registration_is_idempotent_and_cheap():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(glucorl)
    assert gym.spec("glucorl/T1D-v0").entry_point == "glucorl.gym_env:GlucoseGymEnv"
    assert gym.spec("glucorl/T1D-v0").max_episode_steps is None
    code = "import sys, glucorl; assert 'torch' not in sys.modules, 'import glucorl imported torch'"
    subprocess.run([sys.executable, "-W", "error", "-c", code], check=True)


def test_same_seed_same_observations_and_seed_pools():
    a = GlucoseGymEnv("adolescent#001", SHORT)
    b = GlucoseGymEnv("adolescent#001", SHORT)
    oa, ia = a.reset(seed=7)
    ob, ib = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    assert ia["seed"] == ib["seed"] == 7 and ia["patient"] == "adolescent#001"
    for act in (0.3, -0.5, 0.9):
        sa, sb = a.step(np.array([act], np.float32)), b.step(np.array([act], np.float32))
        np.testing.assert_array_equal(sa[0], sb[0])
        assert sa[1:] == sb[1:]
    # next reset takes the next index; another seed gives another rollout (the stored start's
    # first observation is the same for every seed; the seed's noise and meals follow)
    o8, i8 = a.reset()
    assert i8["seed"] == 8 and np.array_equal(o8, oa)
    a.reset(seed=7)
    s7 = [a.step(np.array([0.3], np.float32))[0] for _ in range(3)]
    a.reset(seed=8)
    s8 = [a.step(np.array([0.3], np.float32))[0] for _ in range(3)]
    assert not np.array_equal(s7[-1], s8[-1])
    assert GlucoseGymEnv(seed_base=1).reset(seed=5)[1]["seed"] == 100_005
    assert GlucoseGymEnv(seed_pool="validation").reset(seed=5)[1]["seed"] == 1_000_005
    assert GlucoseGymEnv(seed_pool="test").reset()[1]["seed"] == 2_000_000


def test_matches_torchrl_env():
    gym_env = GlucoseGymEnv("child#003", SHORT)
    obs, _ = gym_env.reset(seed=2)
    trl = GlucoseEnv(["child#003"], SHORT, first_seed=2)  # index 2 of base 0, as reset(seed=2)
    td = trl.reset()
    np.testing.assert_array_equal(obs, td["observation"][0].numpy())
    obs, r, *_ = gym_env.step(np.array([0.2], np.float32))
    td = trl.step(td.set("action", torch.tensor([[0.2]])))["next"]
    np.testing.assert_array_equal(obs, td["observation"][0].numpy())
    assert r == pytest.approx(float(td["reward"][0, 0]), rel=1e-6)


def test_random_rollout_truncates_at_episode_steps():
    cfg = EnvConfig(episode_days=0.1)  # 144 min -> 29 steps of 5 min
    env = GlucoseGymEnv("adult#001", cfg)
    env.action_space.seed(0)
    obs, info = env.reset(seed=0)
    assert info["minute"] == 0 and env.sim.t[0] == 1440  # after the warm-up day
    n, obs, r, term, trunc, info = run_until_done(env, env.action_space.sample)
    assert (n, term, trunc) == (cfg.episode_steps, False, True) == (29, False, True)
    assert info["minute"] == 29 * 5
    with pytest.raises(RuntimeError, match="reset"):
        env.step(MAX)


def test_max_insulin_terminates_child_with_penalty():
    env = GlucoseGymEnv("child#001", EnvConfig(episode_days=1))
    env.reset(seed=0)
    n, obs, r, term, trunc, info = run_until_done(env, MAX)
    assert term and not trunc and n < 288
    assert info["bg"] < 10
    assert r == pytest.approx(-1e5 - float(metrics.magni_risk(info["bg"])))
    assert info["insulin"] == pytest.approx(43.2 * env.sim.basal[0].item())


def test_paper_and_transfer_rewards():
    paper = GlucoseGymEnv("child#001", EnvConfig(episode_days=1))
    paper.reset(seed=0)
    _, r, *_, info = paper.step(np.array([0.0], np.float32))
    assert r == pytest.approx(-float(metrics.magni_risk(info["bg"])))

    env = GlucoseGymEnv("child#001", EnvConfig(episode_days=1, reward="transfer"))
    env.reset(seed=0)
    _, r, *_, info = env.step(np.array([0.0], np.float32))
    assert r == pytest.approx(100.0 - float(metrics.magni_risk(info["bg"])))
    n, obs, r, term, trunc, info = run_until_done(env, MAX)
    assert term and r == pytest.approx(100.0 - float(metrics.magni_risk(info["bg"])))
    assert r > -1e3  # no termination penalty


def test_actions_validated_and_clipped():
    env = GlucoseGymEnv("adult#001", SHORT)
    env.reset(seed=0)
    for bad in (np.array([np.nan], np.float32), np.array([np.inf])):
        with pytest.raises(ValueError, match="finite"):
            env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2, np.float32))
    other = GlucoseGymEnv("adult#001", SHORT)
    other.reset(seed=0)
    o1, r1, *_, i1 = env.step(np.array([5.0], np.float32))  # clipped to 1
    o2, r2, *_, i2 = other.step(MAX)
    np.testing.assert_array_equal(o1, o2)
    assert i1["insulin"] == i2["insulin"] > 0 and r1 == r2
    assert env.step(np.array([-7.0], np.float32))[4]["insulin"] == 0.0


def test_test_seed_refused_in_training_env():
    with pytest.raises(SeedPoolError):
        GlucoseGymEnv(seed_pool="train").reset(seed=2_000_000)
    with pytest.raises(SeedPoolError):
        GlucoseGymEnv(seed_pool="train", seed_base=2_000_000).reset()
    with pytest.raises(ValueError, match="seed_pool"):
        GlucoseGymEnv(seed_pool="testing")


def test_oracle_variant_and_bad_arguments():
    env = gym.make(
        "glucorl/T1D-v0", patient="adult#002", config=EnvConfig(variant="oracle", episode_days=0.05)
    )
    assert env.observation_space.shape == (13,)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (13,) and obs.dtype == np.float32 and obs in env.observation_space
    ma = GlucoseGymEnv("adult#002", EnvConfig(variant="ma", episode_days=0.05))
    ma.reset(seed=0)
    assert ma.step(np.zeros(1, np.float32))[0].shape == (2, 48)
    with pytest.raises(Exception, match="adult#099|patient"):
        GlucoseGymEnv("adult#099")
    with pytest.raises(ValueError, match="render_mode"):
        GlucoseGymEnv(render_mode="human")
