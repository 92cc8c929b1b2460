"""The native Gymnasium vector env (glucorl/gym_vector.py): one batched simulator behind
``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``, row for row the same as
Gymnasium's SyncVectorEnv over single envs."""

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import glucorl  # noqa: F401  (registers glucorl/T1D-v0)
from glucorl.envs import EnvConfig
from glucorl.gym_vector import GlucoseVectorEnv
from glucorl.seeds import SeedPoolError

ROOT = Path(__file__).resolve().parents[1]


def test_vector_env_equals_sync_vector_env_over_single_envs_across_resets():
    """Three episodes per row at least, one row terminated by maximal insulin (child#001,
    bg<10), the others truncated: identical observations, rewards, flags and BG."""
    cfg = EnvConfig(episode_days=0.3)  # 86 steps per episode
    patients = ["child#001", "adult#001", "adolescent#003"]
    native = gym.make_vec(
        "glucorl/T1D-v0", num_envs=3, vectorization_mode="vector_entry_point", patients=patients, config=cfg
    )
    sync = gym.vector.SyncVectorEnv(
        [lambda p=p: gym.make("glucorl/T1D-v0", patient=p, config=cfg) for p in patients]
    )
    assert native.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"]
    o1, i1 = native.reset(seed=5)
    o2, i2 = sync.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    assert list(i1["seed"]) == list(i2["seed"]) == [5, 6, 7]
    rng = np.random.default_rng(0)
    ended, reasons = np.zeros(3, int), set()
    for _ in range(300):
        a = rng.uniform(-1, 0.04, (3, 1)).astype(np.float32)  # about basal on average
        a[0] = 1.0
        s1, s2 = native.step(a), sync.step(a)
        np.testing.assert_allclose(s1[0], s2[0], rtol=0, atol=1e-6)  # observations
        np.testing.assert_allclose(s1[1], s2[1], rtol=1e-9, atol=1e-9)  # rewards
        np.testing.assert_array_equal(s1[2], s2[2])  # terminated
        np.testing.assert_array_equal(s1[3], s2[3])  # truncated
        np.testing.assert_allclose(s1[4]["bg"], s2[4]["bg"], rtol=1e-9)
        assert list(s1[4]["seed"]) == list(s2[4]["seed"])
        ended += s1[2] | s1[3]
        reasons |= set(s1[4]["reason"]) - {""}
    assert (ended >= 3).all() and reasons == {"bg<10", "time limit"}


def test_cleanrl_style_random_loop_resets_rows_independently_and_stays_finite():
    envs = gym.make_vec(
        "glucorl/T1D-v0",
        num_envs=64,
        vectorization_mode="vector_entry_point",
        patients="all",
        config=EnvConfig(episode_days=0.25),
    )
    assert isinstance(envs.unwrapped, GlucoseVectorEnv)
    assert list(envs.unwrapped.names[:31:10]) == ["child#001", "adolescent#001", "adult#001", "child#001"]
    assert np.isfinite(envs.observation_space.low).all() and np.isfinite(envs.observation_space.high).all()
    obs, _ = envs.reset(seed=0)
    envs.action_space.seed(0)
    episodes = np.zeros(64, int)
    for _ in range(2000):
        obs, reward, term, trunc, info = envs.step(envs.action_space.sample())
        assert np.isfinite(reward).all() and obs in envs.observation_space  # finite bounds
        assert obs.shape == (64, 2, 48) and obs.dtype == np.float32
        episodes += term | trunc
    # rows end at different steps (terminations), and each starts again on its own
    assert (episodes >= 20).all() and len(set(episodes.tolist())) > 1
    assert envs.unwrapped.rollout_seeds.min() > 0


def test_vector_env_bad_input():
    with pytest.raises(ValueError, match="num_envs"):
        GlucoseVectorEnv(0)
    with pytest.raises(Exception, match="adult#099"):
        GlucoseVectorEnv(2, patients="adult#099")
    env = GlucoseVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 1)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="row 1"):
        env.step(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 1)))
    with pytest.raises(SeedPoolError):
        GlucoseVectorEnv(2).reset(seed=2_000_000)


def test_console_command_and_a_build_without_deprecation_warnings(tmp_path):
    exe = Path(sys.executable).with_name("glucorl")
    out = subprocess.run([str(exe), "paper", "--scale", "paper", "--dry-run"], capture_output=True, text=True)
    assert out.returncode == 0 and "train-rl-scratch" in out.stdout, out.stderr
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    text = build.stdout + build.stderr
    assert "Deprecat" not in text and "BuildBackendWarning" not in text, text[-3000:]
