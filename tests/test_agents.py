"""SAC agents: the stacked networks and loss, learning on a small task, model selection,
checkpoints, seeds, specs."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import check_env_specs

from glucorl import patients as patient_table
from glucorl import seeds
from glucorl.agents import checkpoints, replay, stacked
from glucorl.agents.checkpoints import CheckpointError
from glucorl.agents.config import make_config
from glucorl.agents.networks import NetConfig, deterministic_action, make_modules
from glucorl.agents.sac import SACConfig, StackedSAC, stacked_policy
from glucorl.agents.selection import FALLBACK, RULE, select, select_epoch, select_restart
from glucorl.envs import EnvConfig, GlucoseEnv, observation
from glucorl.simulation.simulator import SimConfig, Simulator

NETS = [
    (NetConfig("mlp", 32, 2), (2, 48)),
    (NetConfig("gru", 8, 2), (2, 12)),
    (NetConfig("mlp", 32, 2, batch_norm=True), (13,)),
    # rl-pop's window with the 7 context channels (the MLP reads them once)
    (NetConfig("mlp", 32, 2), (9, 48)),
    (NetConfig("gru", 8, 2), (9, 12)),
]
IDS = ["mlp", "gru", "batchnorm", "mlp-context", "gru-context"]


def _batch(K, B, shape, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)  # noqa: E731
    return TensorDict(
        {
            "observation": r(K, B, *shape),
            "action": torch.rand(K, B, 1, generator=g, dtype=dtype) * 2 - 1,
            "reward": -torch.rand(K, B, 1, generator=g, dtype=dtype),
            "terminated": torch.rand(K, B, 1, generator=g) < 0.1,
            "next_observation": r(K, B, *shape),
        },
        [K, B],
    ), r(K, B, 1)


@pytest.mark.parametrize("net, shape", NETS, ids=IDS)
def test_stacked_networks_equal_the_torchrl_modules(net, shape):
    """Row k of the stacked forward is run k's TorchRL module (nn.GRU, nn.Linear,
    nn.BatchNorm1d in train and eval mode), and the conversion round-trips."""
    runs = []
    for k in range(3):
        torch.manual_seed(k)
        runs.append(make_modules(net, shape))
    p, s = stacked.from_modules(runs, net)
    obs, a = torch.randn(3, 10, *shape), torch.rand(3, 10, 1) * 2 - 1
    stats = s.clone() if net.batch_norm else None  # updated by the training pass, as the modules'
    for training in (True, False):
        mu, log_std = stacked.actor(p["actor"], obs, net, None if stats is None else stats["actor"], training)
        q = stacked.qvalue(p["qvalue"], obs, a, net, None if stats is None else stats["qvalue"], training)
        v = stacked.value(p["value"], obs, net, None if stats is None else stats["value"], training)
        for k, (actor, qnet, vnet) in enumerate(runs):
            for m in (actor, qnet, vnet):
                m.train(training)
            loc, scale = actor.module[0].module(obs[k])
            torch.testing.assert_close(mu[k], loc, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(log_std[k].exp(), scale, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(q[k], qnet.module(obs[k], a[k]), rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(v[k], vnet.module(obs[k]), rtol=1e-5, atol=1e-6)
    back = stacked.to_states(p, s if stats is None else stats, net, shape)
    for k, modules in enumerate(runs):
        for name, m in zip(stacked.NETS, modules):
            for key, t in m.state_dict().items():
                if "num_batches_tracked" not in key:
                    torch.testing.assert_close(back[k][name][key], t)


@pytest.mark.parametrize("K", [1, 3])
def test_stacked_gru_gradients_equal_nn_grus(K):
    """The stacked GRU's forward and its gradients (inputs and every weight) are nn.GRU's,
    for one agent and for K stacked (a 2-layer GRU over a 48-step window, the paper's T)."""
    torch.manual_seed(0)
    grus = [torch.nn.GRU(3, 16, num_layers=2, batch_first=True) for _ in range(K)]
    params = TensorDict(
        {
            f"l{i}": TensorDict(
                {
                    key: torch.stack([getattr(g, f"{name}_l{i}") for g in grus])
                    .detach()
                    .clone()
                    .requires_grad_(True)
                    for key, name in (
                        ("w_ih", "weight_ih"),
                        ("w_hh", "weight_hh"),
                        ("b_ih", "bias_ih"),
                        ("b_hh", "bias_hh"),
                    )
                },
                [K],
            )
            for i in range(2)
        },
        [K],
    )
    x = torch.randn(K, 5, 48, 3)
    xs = x.clone().requires_grad_(True)
    h = stacked.gru_layer(stacked.gru_layer(xs, params["l0"], False), params["l1"], True)
    weight = torch.randn(K, 5, 16)
    (h * weight).sum().backward()
    for k, g in enumerate(grus):
        xk = x[k].clone().requires_grad_(True)
        out, _ = g(xk)
        torch.testing.assert_close(h[k], out[:, -1], rtol=1e-5, atol=1e-6)
        (out[:, -1] * weight[k]).sum().backward()
        torch.testing.assert_close(xs.grad[k], xk.grad, rtol=1e-5, atol=1e-6)
        for i in range(2):
            for key, name in (
                ("w_ih", "weight_ih"),
                ("w_hh", "weight_hh"),
                ("b_ih", "bias_ih"),
                ("b_hh", "bias_hh"),
            ):
                torch.testing.assert_close(
                    params[f"l{i}", key].grad[k], getattr(g, f"{name}_l{i}").grad, rtol=1e-4, atol=1e-6
                )


def test_the_update_is_one_function_of_one_tensordict():
    """Every compile mode calls the update with one TensorDict that holds the batch and the
    noise ε (what a captured CUDA graph replays with new inputs: tensordict's CudaGraphModule
    refuses tensors passed beside it), and it returns the losses of ``losses``."""
    net, shape = NETS[0]
    p, s = stacked.init_params(net, shape, [0, 1])
    sac, ref = StackedSAC(p, s, net, SACConfig()), StackedSAC(p, s, net, SACConfig())
    calls = []
    step = sac._step
    sac._step = lambda *args, **kw: calls.append((args, kw)) or step(*args, **kw)
    batch, noise = _batch(2, 16, shape)
    out = sac.update(batch, noise)
    ((args, kw),) = calls
    assert kw == {} and len(args) == 1 and isinstance(args[0], TensorDict)
    assert set(args[0].keys()) == set(batch.keys()) | {"noise"} and torch.equal(args[0]["noise"], noise)
    losses = ref.losses(batch, noise)
    for j, key in enumerate(("loss_actor", "loss_qvalue", "loss_value", "loss_alpha")):
        torch.testing.assert_close(out[j], losses[key].detach())


def test_updates_at_one_and_two_threads_agree():
    """The laptop learner (MLP 2×64, K = 30, batch 256) gives the same networks at 1 and 2
    torch threads, bit for bit on this machine's CPU (the threads split the matmuls' rows, not
    their sums), so the learner's default thread count changes no result."""
    cfg = make_config("laptop", "rl-scratch")
    p, s = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(30)))
    batches = [_batch(30, cfg.batch_size, cfg.env.obs_shape, seed=i) for i in range(20)]
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            sac = StackedSAC(p, s, cfg.net, SACConfig())
            for batch, noise in batches:
                sac.update(batch, noise)
            results.append(sac.params)
    finally:
        torch.set_num_threads(threads)
    assert all(
        torch.equal(a, b) for a, b in zip(results[0].values(True, True), results[1].values(True, True))
    )


def _fixture_cases():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parent / "fixtures" / "make_stacked_fixture.py"
    spec = importlib.util.spec_from_file_location("make_stacked_fixture", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("case", ["mlp", "batchnorm", "mlp-context", "gru"])
def test_the_update_gives_what_it_gave_before_its_rewrite(case, fixtures):
    """Three updates of K = 2 agents (float64) give the losses, networks, target V, log α
    and BatchNorm statistics the update gave before it was rewritten for speed
    (tests/fixtures/stacked_updates.pt, written by make_stacked_fixture.py at 5c93e9c): the
    same to float64 rounding (the rewrite sums some products in another order)."""
    gen = _fixture_cases()
    name, net, shape = next(c for c in gen.CASES if c[0] == case)
    want_losses, want = torch.load(fixtures / "stacked_updates.pt", weights_only=False)[case]
    losses, got = gen.run(net, shape)
    torch.testing.assert_close(losses, want_losses, rtol=1e-10, atol=1e-12)
    for key in ("params", "stats", "target_v"):
        a, b = TensorDict(got[key], []).flatten_keys(), TensorDict(want[key], []).flatten_keys()
        assert sorted(a.keys()) == sorted(b.keys())
        for k in a.keys():
            torch.testing.assert_close(a[k], b[k], rtol=1e-10, atol=1e-12, msg=lambda m: f"{key} {k}: {m}")
    torch.testing.assert_close(got["log_alpha"], want["log_alpha"], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("net, shape", NETS, ids=IDS)
def test_three_runs_stacked_train_exactly_as_alone(net, shape):
    """K = 3 runs updated as one give the weights of the same 3 runs updated alone on the same
    batches and noise (float64: BatchNorm makes some gradients exact zeros that float32
    leaves as rounding noise, which Adam would amplify)."""
    torch.set_default_dtype(torch.float64)
    try:
        p, s = stacked.init_params(net, shape, [11, 12, 13])
        group = StackedSAC(p, s, net, SACConfig())
        alone = [StackedSAC(p[k : k + 1], s[k : k + 1], net, SACConfig()) for k in range(3)]
        for i in range(4):
            batch, noise = _batch(3, 16, shape, seed=i, dtype=torch.float64)
            group.update(batch, noise)
            for k in range(3):
                alone[k].update(batch[k : k + 1], noise[k : k + 1])
        for k in range(3):
            for a, b in zip(group.params[k].values(True, True), alone[k].params[0].values(True, True)):
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(group.log_alpha[k], alone[k].log_alpha[0])
            for a, b in zip(group.target_v[k].values(True, True), alone[k].target_v[0].values(True, True)):
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
        assert not torch.allclose(group.params["actor", "head", "w"][0], p["actor", "head", "w"][0].double())
    finally:
        torch.set_default_dtype(torch.float32)


def test_changing_one_runs_data_changes_no_other_run():
    net, shape = NETS[0]
    p, s = stacked.init_params(net, shape, [1, 2, 3])
    a, b = StackedSAC(p, s, net, SACConfig()), StackedSAC(p, s, net, SACConfig())
    for i in range(3):
        batch, noise = _batch(3, 32, shape, seed=i)
        other = batch.clone()
        other["reward"][1] = 100.0  # run 1's data only
        other["observation"][1] *= -1
        a.update(batch, noise)
        b.update(other, noise)
    for k, same in ((0, True), (1, False), (2, True)):
        pairs = list(zip(a.params[k].values(True, True), b.params[k].values(True, True)))
        if same:  # bit for bit: nothing of run 1 reached runs 0 and 2
            assert all(torch.equal(x, y) for x, y in pairs)
        else:
            assert not all(torch.equal(x, y) for x, y in pairs)


@pytest.mark.parametrize("net, shape", NETS, ids=IDS)
def test_update_lowers_the_critic_losses_on_a_fixed_batch(net, shape):
    p, s = stacked.init_params(net, shape, [0, 1])
    sac = StackedSAC(p, s, net, SACConfig(lr=1e-3))
    batch, noise = _batch(2, 64, shape)
    first = sac.update(batch, noise)
    for _ in range(100):
        last = sac.update(batch, noise)
    q, v, alpha = 1, 2, 4  # rows of LOSS_KEYS
    assert (last[q] < 0.5 * first[q]).all() and (last[v] < 0.5 * first[v]).all()
    assert (last[alpha] < first[alpha]).all()  # entropy above the target -1: α decreases


def test_bfloat16_is_opt_in_with_float32_master_copies():
    """``sac.dtype=bfloat16``: every matrix product of the update (forward and backward) runs
    in bfloat16 while the weights, their gradients, Adam's moments and the losses stay
    float32; the first update's losses are float32's to bfloat16's precision, and 100 updates
    on a fixed batch still fit the critics. float32, the default, has no bfloat16 product."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Products(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.dtypes = set()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.__name__.split(".")[0] in ("bmm", "baddbmm"):
                self.dtypes.add(args[1].dtype)
            return func(*args, **(kwargs or {}))

    net, shape = NETS[0]
    p, s = stacked.init_params(net, shape, [0, 1])
    batch, noise = _batch(2, 64, shape)
    first = {}
    for dtype in ("float32", "bfloat16"):
        sac = StackedSAC(p, s, net, SACConfig(dtype=dtype, compile="off"))
        with Products() as seen:
            first[dtype] = sac.update(batch, noise)
        assert seen.dtypes == {getattr(torch, dtype)}
        assert all(
            t.dtype == torch.float32 and t.grad.dtype == torch.float32 for t in sac.params.values(True, True)
        )
        assert all(v.dtype == torch.float32 for st in sac.optim.state.values() for v in st.values())
        assert sac.target_v.dtype == torch.float32 and first[dtype].dtype == torch.float32
    torch.testing.assert_close(first["bfloat16"], first["float32"], rtol=0.03, atol=0.01)
    assert not torch.equal(first["bfloat16"], first["float32"])
    for _ in range(100):
        last = sac.update(batch, noise)
    assert (last[1] < 0.5 * first["bfloat16"][1]).all() and (last[2] < 0.5 * first["bfloat16"][2]).all()
    assert SACConfig().dtype == "float32"
    with pytest.raises(ValueError, match="dtype"):
        SACConfig(dtype="float16")


def test_agent_solves_a_small_control_task_in_seconds():
    """Observe c ∈ (−1, 1) (a [2, 4] window), the best action is 0.8·c, reward −(a − 0.8c)²;
    two agents learn it at once from their own replay data."""
    torch.manual_seed(0)
    net, shape, K = NetConfig("mlp", 32, 2), (2, 4), 2
    sac = StackedSAC(*stacked.init_params(net, shape, [0, 1]), net, SACConfig(lr=3e-3, gamma=0.5))
    buf = replay.make_buffer(5000)
    g = torch.Generator().manual_seed(0)
    for _ in range(60):
        c = torch.rand(32, K, generator=g) * 2 - 1
        obs = c[..., None, None].expand(32, K, *shape).clone()
        a = stacked_policy(sac.policy_weights(), net, obs.transpose(0, 1), torch.randn(K, 32, 1)).transpose(
            0, 1
        )
        r = -((a[..., 0] - 0.8 * c) ** 2)
        buf.extend(
            replay.compact(
                obs, a, r[..., None], torch.zeros(32, K, 1, dtype=torch.bool), obs.clone(), window=False
            )
        )
        for _ in range(16):
            batch = replay.expand(buf.sample(64))  # [64, K]: each run's own data
            sac.update(batch.permute(1, 0), torch.randn(K, 64, 1))
    c = torch.linspace(-1, 1, 41)
    obs = c[None, :, None, None].expand(K, 41, *shape)
    act = stacked_policy(sac.policy_weights(), net, obs)[..., 0]
    err = ((act - 0.8 * c) ** 2).mean(1)
    assert (err < 0.1 * (0.8 * c).pow(2).mean()).all(), err


def test_the_replay_buffer_holds_no_multiprocessing_semaphore(monkeypatch):
    """The learner's buffer is one process's: TorchRL's default counters are
    ``multiprocessing.Value``s, each a named semaphore that the learner's resource tracker
    unlinked twice at exit (``KeyError: '/mp-…'`` tracebacks from a successful job)."""
    import multiprocessing.synchronize as sync

    made = []
    real = sync.SemLock.__init__
    monkeypatch.setattr(
        sync.SemLock, "__init__", lambda self, *a, **k: (made.append(a), real(self, *a, **k))[1]
    )
    buf = replay.make_buffer(100)
    buf.extend(TensorDict({"x": torch.arange(30.0).reshape(10, 3)}, [10, 3]))
    assert buf.sample(4).shape == (4, 3) and len(buf) == 10 and buf._writer._write_count == 10
    assert made == []
    torchrl_default = ReplayBuffer(storage=LazyTensorStorage(100))  # what it replaces: the test can fail
    torchrl_default.extend(TensorDict({"x": torch.zeros(2, 3)}, [2, 3]))
    assert made


def test_compact_replay_rebuilds_the_next_window():
    obs = torch.arange(2 * 2 * 5, dtype=torch.float32).reshape(2, 1, 2, 5)
    nxt = torch.cat([obs[..., 1:], torch.full((2, 1, 2, 1), -1.0)], -1)
    td = replay.compact(
        obs,
        torch.zeros(2, 1, 1),
        torch.zeros(2, 1, 1),
        torch.zeros(2, 1, 1, dtype=torch.bool),
        nxt,
        window=True,
    )
    assert "next_observation" not in td.keys() and td["next_step"].shape == (2, 1, 2)
    assert torch.equal(replay.expand(td)["next_observation"], nxt)
    with pytest.raises(ValueError, match="shifted"):
        replay.compact(
            obs,
            torch.zeros(2, 1, 1),
            torch.zeros(2, 1, 1),
            torch.zeros(2, 1, 1, dtype=torch.bool),
            obs,
            window=True,
        )


def test_model_selection_rule():
    recs = [
        {"epoch": 0, "val_risk": 3.0, "val_min_bg": 25.0, "val_terminated": False},  # hypo
        {"epoch": 1, "val_risk": 2.0, "val_min_bg": 80.0, "val_terminated": True},  # ended early
        {"epoch": 2, "val_risk": 6.0, "val_min_bg": 30.0, "val_terminated": False},
        {"epoch": 3, "val_risk": 5.0, "val_min_bg": 45.0, "val_terminated": False},  # winner
        {"epoch": 4, "val_risk": 9.0, "val_min_bg": 90.0, "val_terminated": False},
    ]
    assert select_epoch(recs)["epoch"] == 3
    assert select_epoch(recs[:2]) is None
    assert select_restart([None, recs[3], recs[2]]) == 1
    assert select_restart([None, None]) is None
    assert select([recs[:2], recs]) == (1, recs[3], RULE)
    assert select([recs[:2], recs[:1]]) == (0, recs[0], FALLBACK)  # the authors' rule, said so


def test_checkpoint_split_round_trip_gives_identical_actions(tmp_path):
    cfg = make_config("smoke", "oracle", **{"net.batch_norm": True})
    p, s = stacked.init_params(cfg.net, cfg.env.obs_shape, [4, 5])
    s = s.apply(lambda t: t + torch.rand_like(t))  # running statistics of a trained BatchNorm
    log_alpha = torch.tensor([-0.5, 0.25])
    for k, ckpt in enumerate(
        checkpoints.per_run(p, s, cfg, ["adult#001", "child#002"], [{"epoch": 0}] * 2, log_alpha)
    ):
        checkpoints.atomic_torch_save(tmp_path / f"{k}.pt", ckpt)
    states = [checkpoints.load(tmp_path / f"{k}.pt") for k in range(2)]
    assert states[1]["patient"] == "child#002" and states[1]["format"] == checkpoints.CHECKPOINT_FORMAT
    assert [st["log_alpha"] for st in states] == [-0.5, 0.25]  # each run's temperature
    obs = torch.randn(2, 16, *cfg.env.obs_shape)
    w = checkpoints.stacked_weights(states, cfg)
    torch.testing.assert_close(
        stacked_policy(w, cfg.net, obs), stacked_policy(checkpoints.policy_weights(p, s), cfg.net, obs)
    )
    # and each split checkpoint loads into plain TorchRL modules that act the same
    modules = make_modules(cfg.net, cfg.env.obs_shape)
    for m, name in zip(modules, stacked.NETS):
        m.load_state_dict(states[1][name])
    torch.testing.assert_close(
        deterministic_action(modules[0], obs[1]), stacked_policy(w, cfg.net, obs)[1], rtol=1e-5, atol=1e-6
    )


def test_bad_checkpoints_are_refused(tmp_path):
    cfg = make_config("smoke", "rl-scratch")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        checkpoints.load(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        checkpoints.load(tmp_path / "none.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a glucorl"):
        checkpoints.load(tmp_path / "other.pt")
    p, s = stacked.init_params(cfg.net, cfg.env.obs_shape, [0])
    checkpoints.atomic_torch_save(
        tmp_path / "p.pt", checkpoints.per_run(p, s, cfg, ["adult#001"], [{}], torch.zeros(1))[0]
    )
    bigger = make_config("smoke", "rl-scratch", net=NetConfig("mlp", 32, 1))
    with pytest.raises(CheckpointError, match="does not match"):
        checkpoints.stacked_weights([checkpoints.load(tmp_path / "p.pt")], bigger)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        make_config("desktop", "rl-scratch")
    with pytest.raises(ValueError, match="unknown method"):
        make_config("smoke", "rl-magic")
    with pytest.raises(ValueError, match="unknown setting"):
        make_config("smoke", "rl-scratch", epoch=3)
    with pytest.raises(ValueError, match="compile"):
        make_config("smoke", "rl-scratch", **{"sac.compile": "fast"})
    with pytest.raises(ValueError, match="cudagraphs needs a CUDA"):
        StackedSAC(
            *stacked.init_params(NETS[0][0], NETS[0][1], [0]),
            NETS[0][0],
            SACConfig(compile="cudagraphs"),
            "cpu",
        )


def test_nan_in_observation_is_refused():
    sim = Simulator(patient_table.table().rows(["adult#001"]), [0], SimConfig(), days=1)
    sim._hist["cgm"][:] = float("nan")
    with pytest.raises(ValueError, match="non-finite observation"):
        observation(sim, EnvConfig())


@pytest.mark.parametrize("variant", ["scratch", "ma", "oracle"])
def test_env_specs(variant):
    env = GlucoseEnv(["adult#001", "child#003"], EnvConfig(variant=variant, episode_days=0.05))
    check_env_specs(env)


def test_seed_streams_are_per_run_and_never_test_seeds():
    with pytest.raises(seeds.SeedPoolError):
        GlucoseEnv(["adult#001"], EnvConfig(episode_days=0.05), seed_base=2_000_000).reset()
    cfg = EnvConfig(episode_days=10 / 1440)  # 2 steps
    env = GlucoseEnv(
        ["adult#001", "adult#001", "child#001"],
        cfg,
        seed_base=[0, 2],
        first_seed=[10, 500],
        streams=[0, 0, 1],
    )
    env.reset()
    b2 = 2 * seeds.BLOCK  # base 2's block of the training pool
    assert env.sim.seeds.tolist() == [10, 11, b2 + 500]
    assert env.seed_cursors == [12, 501]
    td = env.reset()
    td.set("_reset", torch.tensor([[False], [True], [True]]))
    env.reset(td)
    assert env.sim.seeds.tolist() == [12, 14, b2 + 502] and env.seed_cursors == [
        15,
        503,
    ]  # base 2's block + index
    assert all(seeds.pool_of(int(x)) == "train" for x in env.sim.seeds)


def test_final_tests_of_several_policies_in_one_batch_equal_each_alone():
    """The final test of K selected policies runs as one simulator batch per method (run k's
    rows a block); each run's policy and baseline rollouts are those it gets tested alone."""
    from glucorl.agents.evaluate import results_on_test_seeds

    cfg = make_config("smoke", "rl-scratch", test_rollouts=2, test_days=0.2)
    runs = [("child#001", 0), ("adult#001", 1), ("adolescent#004", 0)]
    p, s = stacked.init_params(cfg.net, cfg.env.obs_shape, [5, 6, 7])
    weights = checkpoints.policy_weights(p, s)
    together = results_on_test_seeds(weights, cfg, runs, ("pid", "bb"))
    for k, run in enumerate(runs):
        (alone,) = results_on_test_seeds(weights[k : k + 1], cfg, [run], ("pid", "bb"))
        assert set(together[k]) == set(alone) == {"rl-scratch", "pid", "bb"}
        for method, (r, m) in alone.items():
            r2, m2 = together[k][method]
            assert r2.patients == r.patients == [run[0]] * 2 and r2.seeds == r.seeds
            np.testing.assert_array_equal(r2.bg, r.bg)
            np.testing.assert_array_equal(r2.insulin, r.insulin)
            np.testing.assert_array_equal(m2["risk"], m["risk"])
    assert not np.array_equal(together[0]["rl-scratch"][0].bg, together[1]["rl-scratch"][0].bg)
