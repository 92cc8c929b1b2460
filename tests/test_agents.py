"""SAC agents: the loss, learning on a small task, model selection, checkpoints, seeds, specs."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, check_env_specs

from glucorl import seeds
from glucorl.agents.config import make_config
from glucorl.agents.networks import NetConfig, deterministic_action, make_modules
from glucorl.agents.sac import SAC, SACConfig
from glucorl.agents.train import (CheckpointError, load_checkpoint, load_into, run_training,
                                  save_policy, select_epoch, select_restart, train_one)
from glucorl.envs import EnvConfig, GlucoseEnv, observation
from glucorl.simulation.simulator import SimConfig, Simulator


def _batch(B=64, shape=(2, 48), seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(B, *shape, generator=g),
                       "action": torch.rand(B, 1, generator=g) * 2 - 1,
                       ("next", "observation"): torch.randn(B, *shape, generator=g),
                       ("next", "reward"): -torch.rand(B, 1, generator=g),
                       ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
                       ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool)}, [B])


@pytest.mark.parametrize("net", [NetConfig("mlp", 32, 2), NetConfig("gru", 8, 1),
                                 NetConfig("mlp", 32, 2, batch_norm=True)])
def test_sac_update_lowers_the_critic_losses_on_a_fixed_batch(net):
    torch.manual_seed(0)
    sac = SAC(*make_modules(net, (2, 48)), SACConfig(lr=1e-3))
    batch = _batch()
    first = sac.update(batch.clone())
    for _ in range(100):
        last = sac.update(batch.clone())
    assert last["loss_qvalue"] < 0.5 * first["loss_qvalue"]
    assert last["loss_value"] < 0.5 * first["loss_value"]
    assert last["alpha"] < first["alpha"]  # entropy above the target -1: alpha decreases


def test_value_form_matches_spec_choices():
    sac = SAC(*make_modules(NetConfig("mlp", 8, 1), (2, 48)), SACConfig())
    loss = sac.loss
    assert loss._version == 1 and loss.num_qvalue_nets == 1
    assert not loss.delay_qvalue and not loss.delay_actor and loss.delay_value
    assert float(loss.target_entropy) == -1.0 and loss.loss_function == "smooth_l1"


class _TargetEnv(EnvBase):
    """A small control task on the same pieces: observe c ∈ (-1, 1) (in the first channel of
    a [2, 4] window), the best action is 0.8·c, reward −(a − 0.8c)²."""

    def __init__(self, n=8):
        super().__init__(batch_size=torch.Size([n]))
        self.observation_spec = Composite(observation=Unbounded(shape=(n, 2, 4)), shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 1))
        self.reward_spec = Unbounded(shape=(n, 1))
        self.g = torch.Generator().manual_seed(0)

    def _obs(self):
        c = torch.rand(self.batch_size[0], generator=self.g) * 2 - 1
        self.c = c
        return c[:, None, None].expand(-1, 2, 4).clone()

    def _reset(self, td=None, **kw):
        return TensorDict({"observation": self._obs()}, self.batch_size)

    def _step(self, td):
        r = -(td["action"][:, 0] - 0.8 * self.c) ** 2
        done = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        return TensorDict({"observation": self._obs(), "reward": r[:, None], "done": done,
                           "terminated": done}, self.batch_size)

    def _set_seed(self, seed):
        pass


def test_agent_solves_a_small_control_task_in_seconds():
    torch.manual_seed(0)
    env = _TargetEnv()
    actor, q, v = make_modules(NetConfig("mlp", 32, 2), (2, 4))
    sac = SAC(actor, q, v, SACConfig(lr=3e-3, gamma=0.5))
    buffer = ReplayBuffer(storage=LazyTensorStorage(5000), batch_size=64)
    collector = Collector(env, actor, frames_per_batch=32, total_frames=32 * 60,
                          exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)
    for data in collector:
        buffer.extend(data.reshape(-1))
        for _ in range(16):
            sac.update(buffer.sample())
    collector.shutdown()
    c = torch.linspace(-1, 1, 41)
    a = deterministic_action(actor, c[:, None, None].expand(-1, 2, 4))[:, 0]
    err = ((a - 0.8 * c) ** 2).mean()
    assert err < 0.1 * (0.8 * c).pow(2).mean(), err   # far better than doing nothing


def test_model_selection_rule():
    recs = [
        {"epoch": 0, "val_risk": 3.0, "val_min_bg": 25.0, "val_terminated": False},   # hypo
        {"epoch": 1, "val_risk": 2.0, "val_min_bg": 80.0, "val_terminated": True},    # ended early
        {"epoch": 2, "val_risk": 6.0, "val_min_bg": 30.0, "val_terminated": False},
        {"epoch": 3, "val_risk": 5.0, "val_min_bg": 45.0, "val_terminated": False},   # winner
        {"epoch": 4, "val_risk": 9.0, "val_min_bg": 90.0, "val_terminated": False},
    ]
    assert select_epoch(recs)["epoch"] == 3
    assert select_epoch(recs[:2]) is None
    assert select_restart([None, recs[3], recs[2]]) == 1
    assert select_restart([None, None]) is None


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    cfg = make_config("smoke", "rl-scratch")
    modules = make_modules(cfg.net, cfg.env.obs_shape)
    save_policy(tmp_path / "p.pt", cfg, "adult#001", modules, {"epoch": 0})
    other = make_modules(cfg.net, cfg.env.obs_shape)
    load_into(other, load_checkpoint(tmp_path / "p.pt"), cfg)
    obs = torch.randn(16, *cfg.env.obs_shape)
    assert torch.equal(deterministic_action(modules[0], obs), deterministic_action(other[0], obs))


def test_bad_checkpoints_are_refused(tmp_path):
    cfg = make_config("smoke", "rl-scratch")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a glucorl"):
        load_checkpoint(tmp_path / "other.pt")
    save_policy(tmp_path / "p.pt", cfg, "adult#001", make_modules(cfg.net, cfg.env.obs_shape), {})
    bigger = make_config("smoke", "rl-scratch", net=NetConfig("mlp", 32, 1))
    with pytest.raises(CheckpointError, match="does not match"):
        load_into(make_modules(bigger.net, bigger.env.obs_shape), load_checkpoint(tmp_path / "p.pt"), bigger)
    # a bad source is refused before anything is written
    out = tmp_path / "run"
    trans = make_config("smoke", "rl-trans")
    with pytest.raises(CheckpointError):
        run_training(trans, "adult#001", out, source_checkpoint=str(tmp_path / "junk.pt"), progress=False)
    assert not out.exists()


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        make_config("desktop", "rl-scratch")
    with pytest.raises(ValueError, match="unknown method"):
        make_config("smoke", "rl-magic")
    with pytest.raises(ValueError, match="unknown setting"):
        make_config("smoke", "rl-scratch", epoch=3)


def test_nan_in_observation_is_refused():
    sim = Simulator(["adult#001"], [0], SimConfig(), days=1)
    sim._hist["cgm"][:] = float("nan")
    with pytest.raises(ValueError, match="non-finite observation"):
        observation(sim, EnvConfig())


@pytest.mark.parametrize("variant", ["scratch", "ma", "oracle"])
def test_env_specs(variant):
    env = GlucoseEnv(["adult#001", "child#003"], EnvConfig(variant=variant, episode_days=0.05))
    check_env_specs(env)


def test_training_never_sees_a_test_seed(tmp_path):
    with pytest.raises(seeds.SeedPoolError):
        GlucoseEnv(["adult#001"], EnvConfig(episode_days=0.05), seed_base=2_000_000).reset()
    cfg = make_config("smoke", "rl-scratch")
    seen = []
    orig = GlucoseEnv._take_seeds

    def spy(self, n):
        out = orig(self, n)
        seen.extend(out)
        return out

    GlucoseEnv._take_seeds = spy
    try:
        res = train_one(cfg, "adult#001", tmp_path, progress=False)
    finally:
        GlucoseEnv._take_seeds = orig
    assert len(res.records) == cfg.epochs and len(seen) >= 2 * cfg.n_envs  # resets happened
    assert all(seeds.pool_of(s) == "train" for s in seen)
    assert (tmp_path / "checkpoints" / "epoch_0001.pt").exists()
    rec = res.records[-1]
    assert math.isfinite(rec["val_risk"]) and rec["updates"] > 0


@pytest.mark.parametrize("method", ["oracle", "rl-ma"])
def test_oracle_and_ma_variants_train(method, tmp_path):
    """Oracle (13 true states, MLP with BatchNorm) and RL-MA (announced bolus on top of the
    action) go through the same loop and produce validated checkpoints."""
    cfg = make_config("smoke", method)
    res = train_one(cfg, "child#001", tmp_path, progress=False)
    assert len(res.records) == cfg.epochs
    state = load_checkpoint(tmp_path / "checkpoints" / "epoch_0000.pt")
    assert state["method"] == method and tuple(state["obs_shape"]) == cfg.env.obs_shape
