"""Safe checkpoints (``torch.load(weights_only=True)``; the full pickle only when trusted) and
policies out of them (``glucorl.load_policy``) as a controller of the test protocol and in the
Gymnasium and TorchRL envs (docs/controllers.md)."""

import dataclasses
import json
import os
import pickle

import gymnasium
import numpy as np
import pytest
import torch

import glucorl
from conftest import assert_one_line_error, run_main
from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.agents import checkpoints, stacked
from glucorl.agents.checkpoints import CheckpointError, TrustedCheckpointWarning, UntrustedCheckpointError
from glucorl.agents.config import make_config
from glucorl.agents.evaluate import protocol_of
from glucorl.agents.evaluate import rollouts as policy_rollouts
from glucorl.envs import GlucoseEnv
from glucorl.evaluation import run_rollouts


class WritesAFile:
    """What a crafted checkpoint carries: unpickling it runs ``touch PATH``."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return os.system, (f"touch {self.path}",)


def _states(cfg, seed=0):
    return stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [seed]), cfg.net, cfg.env.obs_shape
    )[0]


def _checkpoint(path, preset="smoke", method="rl-scratch", patient="adult#001", record=None, seed=0):
    cfg = make_config(preset, method)
    checkpoints.save(path, cfg, patient, _states(cfg, seed), record or {"epoch": 3})
    return cfg


def _old_style(path, cfg, record):
    """A checkpoint as a hand-made or older writer could save it: the same keys, but numpy
    scalars in the record (objects that weights_only=True does not read)."""
    state = checkpoints.checkpoint(cfg, "adult#001", _states(cfg), {}, 0.0) | {"record": record}
    torch.save(state, path)


def test_a_checkpoint_holds_tensors_and_plain_data_only(tmp_path):
    cfg = make_config("smoke", "rl-ma")
    record = {
        "epoch": np.int64(4),
        "val_risk": np.float32(7.5),
        "val_min_bg": torch.tensor(81.0),
        "shape": (2, 48),
    }
    checkpoints.save(tmp_path / "c.pt", cfg, "adult#001", _states(cfg), record, log_alpha=-1.0)
    raw = torch.load(tmp_path / "c.pt", weights_only=True)  # no pickle beyond plain data
    meta = {k: v for k, v in raw.items() if k not in stacked.NETS}
    assert json.loads(json.dumps(meta)) == meta  # the settings are JSON as they are
    assert raw["record"] == {"epoch": 4, "val_risk": 7.5, "val_min_bg": 81.0, "shape": [2, 48]}
    assert all(isinstance(t, torch.Tensor) for n in stacked.NETS for t in raw[n].values())
    assert torch.serialization.get_unsafe_globals_in_checkpoint(tmp_path / "c.pt") == []
    state = checkpoints.load(tmp_path / "c.pt")
    assert state["env"]["variant"] == "ma" and state["log_alpha"] == -1.0
    assert not list(tmp_path.glob(".*tmp"))  # written through a rename


@pytest.mark.parametrize("how", ["torch.save", "pickle.dump"])
def test_a_crafted_pickle_is_refused_and_its_code_never_runs(how, tmp_path, capsys):
    marker = tmp_path / "ran"
    evil = {"format": checkpoints.CHECKPOINT_FORMAT, "method": "rl-scratch", "payload": WritesAFile(marker)}
    path = tmp_path / "shared.pt"
    if how == "torch.save":
        torch.save(evil, path)
    else:
        path.write_bytes(pickle.dumps(evil, protocol=4))
    with pytest.raises(UntrustedCheckpointError, match=r"posix\.system.*--trust-checkpoint") as exc:
        checkpoints.load(path)
    assert "\n" not in str(exc.value)
    with pytest.raises(UntrustedCheckpointError):
        glucorl.load_policy(path)
    for argv in (
        ["evaluate", "--checkpoint", path, "--rollouts", 1, "--days", 0.1, "--out", tmp_path / "e"],
        [
            "train",
            "--method",
            "rl-trans",
            "--patients",
            "adult#002",
            "--preset",
            "smoke",
            "--source-checkpoint",
            path,
            "--out",
            tmp_path / "t",
        ],
    ):
        rc, _, err = run_main(argv, capsys)
        assert_one_line_error(rc, err, "posix.system", "could run code", "--trust-checkpoint")
    assert not marker.exists()  # the code never ran
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.pt"]
    # the payload is live: read with the full pickle (trusted), it runs, after a warning
    with pytest.warns(TrustedCheckpointWarning, match="full pickle"), pytest.raises(CheckpointError):
        checkpoints.load(path, trust=True)  # then it is no checkpoint (no networks)
    assert marker.exists()


def test_a_checkpoint_with_other_objects_loads_only_when_trusted(tmp_path, capsys):
    cfg = make_config("smoke", "rl-scratch")
    _old_style(tmp_path / "old.pt", cfg, {"epoch": 2, "val_risk": np.float64(9.25)})
    with pytest.raises(UntrustedCheckpointError, match="numpy"):
        checkpoints.load(tmp_path / "old.pt")
    with pytest.warns(TrustedCheckpointWarning, match="old.pt"):
        state = checkpoints.load(tmp_path / "old.pt", trust=True)
    assert state["record"] == {"epoch": 2, "val_risk": 9.25} and type(state["record"]["val_risk"]) is float
    with pytest.warns(TrustedCheckpointWarning):
        pol = glucorl.load_policy(tmp_path / "old.pt", trust=True)
    assert pol.record["epoch"] == 2
    argv = [
        "evaluate",
        "--checkpoint",
        tmp_path / "old.pt",
        "--rollouts",
        1,
        "--days",
        0.05,
        "--out",
        tmp_path / "e",
    ]
    rc, _, err = run_main(argv, capsys)
    assert_one_line_error(rc, err, "numpy", "--trust-checkpoint")
    assert not (tmp_path / "e").exists()
    rc, out, err = run_main(argv + ["--trust-checkpoint"], capsys)
    assert rc == 0, err
    assert [line for line in err.splitlines() if line.startswith("warning: ")] == [
        line for line in err.splitlines() if "old.pt" in line
    ] and "full pickle" in err
    assert json.loads((tmp_path / "e" / "summary.json").read_text())["settings"]["selected"]["epoch"] == 2


def test_files_that_are_no_checkpoint_are_refused_as_before(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt") as exc:
        checkpoints.load(tmp_path / "junk.pt")
    assert not isinstance(exc.value, UntrustedCheckpointError)
    with pytest.raises(CheckpointError, match="does not exist"):
        glucorl.load_policy(tmp_path / "none.pt")
    torch.save({"hello": [1, 2]}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a glucorl-policy-1"):
        checkpoints.load(tmp_path / "other.pt", trust=True)


@pytest.mark.parametrize(
    "preset, method",
    [("smoke", "rl-scratch"), ("smoke", "rl-ma"), ("smoke", "oracle"), ("paper", "rl-scratch")],
)
def test_a_loaded_policy_acts_on_the_protocol_as_the_checkpoints_evaluation(preset, method, tmp_path):
    """The policy as a controller of ``run_rollouts`` gives the rollouts the evaluator's
    stacked policy gives on the same seeds, to the bit (RL-MA's bolus, Oracle's states, the
    paper's GRU too)."""
    cfg = _checkpoint(tmp_path / "p.pt", preset=preset, method=method, seed=3)
    pol = glucorl.load_policy(tmp_path / "p.pt")
    assert (pol.method, pol.patient, pol.obs_shape, pol.record) == (
        method,
        "adult#001",
        cfg.env.obs_shape,
        {"epoch": 3},
    )
    days, n = 0.5, 2
    want = policy_rollouts(
        checkpoints.stacked_weights([checkpoints.load(tmp_path / "p.pt")], cfg),
        cfg,
        [("adult#001", 0)],
        "test",
        n,
        days,
    )
    got = run_rollouts(pol, want.patients, want.seeds, protocol_of(cfg), days)
    for key in ("bg", "cgm", "insulin", "cho"):
        np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=key)
    assert got.insulin.max() > 0


def test_a_loaded_policy_drives_the_gymnasium_and_torchrl_envs_as_on_the_protocol(tmp_path):
    cfg = _checkpoint(tmp_path / "p.pt", method="rl-ma", seed=1)
    pol = glucorl.load_policy(tmp_path / "p.pt")
    steps = 120  # 10 hours: breakfast and its bolus among them
    seeds = [seed_pools.pool_seed("train", 0, k) for k in range(2)]
    ref = run_rollouts(pol, ["adult#001", "child#001"], seeds, protocol_of(cfg), steps * 5 / 1440)
    config = dataclasses.replace(pol.env, episode_days=1.0)  # the smoke preset's episodes are 29 steps
    env = gymnasium.make("glucorl/T1D-v0", patient="child#001", config=config)
    obs, info = env.reset(seed=1)
    assert info["seed"] == seeds[1] and obs.shape == pol.obs_shape
    insulin, bg = [], []
    for _ in range(steps):
        a = pol.action(obs)
        assert a.shape == (1,) and a.dtype == np.float32 and env.action_space.contains(a)
        obs, _, term, trunc, info = env.step(a)
        insulin.append(info["insulin"])
        bg.append(info["bg"])
        assert not (term or trunc)
    # the same to float32 rounding (a batch of one row and one of two round the network apart)
    np.testing.assert_allclose(insulin, ref.insulin[1], rtol=1e-4)
    np.testing.assert_allclose(bg, ref.bg[1], rtol=1e-5)
    assert ref.insulin[1].max() > 10 * ref.insulin[1].min() + 1e-6  # the bolus came through
    tenv = GlucoseEnv(["adult#001", "child#001"], config)
    td = tenv.rollout(steps, pol.module())
    np.testing.assert_allclose(td["next", "insulin"][..., 0].numpy(), ref.insulin, rtol=1e-4)
    assert pol.action(obs[None]).shape == (1, 1)
    with pytest.raises(ValueError, match="this policy reads"):
        pol.action(np.zeros((3, 48), np.float32))


def test_a_policy_refuses_a_simulator_of_another_control_step(tmp_path):
    from glucorl.simulation.simulator import SimConfig, Simulator

    _checkpoint(tmp_path / "p.pt")
    pol = glucorl.load_policy(tmp_path / "p.pt")
    with pytest.raises(ValueError, match="every 5 minutes"):
        pol(Simulator(patient_table.table().rows(["adult#001"]), [0], SimConfig(control_minutes=1)))


def test_import_glucorl_stays_free_of_torch_until_load_policy_is_used():
    import subprocess
    import sys

    code = (
        "import sys, glucorl; before = 'torch' in sys.modules; glucorl.load_policy; "
        "print(before, 'torch' in sys.modules)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.stdout.split() == ["False", "True"], p.stderr
    with pytest.raises(AttributeError, match="no attribute 'load_polic'"):
        glucorl.load_polic  # noqa: B018
