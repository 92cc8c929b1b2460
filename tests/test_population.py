"""rl-pop: one policy for a set of patients. Its rollout rows mix patients, a held-out patient
never reaches its training data, its inputs are finite for every patient, and its job tests
each test patient with the one selected checkpoint (and fine-tunes from it)."""

import json

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from conftest import assert_one_line_error, run_main
from glucorl import patients as patient_table
from glucorl.agents import checkpoints, replay
from glucorl.agents.config import POPULATION, make_config
from glucorl.envs import GlucoseEnv, observation, observation_bounds
from glucorl.jobs import JOB_FORMAT, JobError, check_resume
from workers.collector import CollectorWorker
from workers.run import share_rollouts

TRAIN = ["child#004", "adolescent#006", "adult#009"]
HELD_OUT = ["child#001", "adult#001"]


def _patients_of(obs: torch.Tensor) -> list[str]:
    """The patient of each observation [N, 9, 48], read from its context channels."""
    names = patient_table.table().all_names()
    table = torch.from_numpy(patient_table.table().context(names)).float()
    ctx = obs[:, 2:, -1]
    assert torch.equal(obs[:, 2:, :], ctx[:, :, None].expand_as(obs[:, 2:, :])), "context not constant"
    dist = (ctx[:, None] - table[None]).abs().amax(-1)
    assert float(dist.min(1).values.max()) < 1e-6, "a context that is no patient's"
    return [names[i] for i in dist.argmin(1).tolist()]


def test_context_tells_every_patient_apart():
    ctx = patient_table.table().context(patient_table.table().all_names())
    assert ctx.shape == (30, len(patient_table.CONTEXT_FEATURES))
    d = np.linalg.norm(ctx[:, None] - ctx[None], axis=-1)
    assert d[~np.eye(30, dtype=bool)].min() > 1e-3  # so a test can tell patients from it
    np.testing.assert_allclose(ctx[:, :4].mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(ctx[:, 4:].sum(1), 1)


def test_held_out_split_is_three_of_each_group():
    held, rest = patient_table.table().resolve("heldout"), patient_table.table().resolve("heldin")
    assert len(held) == 9 and len(rest) == 21 and not set(held) & set(rest)
    for g in patient_table.GROUPS:
        assert sum(p.startswith(g + "#") for p in held) == 3


def test_rollout_rows_mix_patients_over_the_collectors():
    """Two collectors of one rl-pop run (2 rows per patient): every training patient has the
    same number of rows, each row simulates its patient (its basal rate), no other patient
    is there."""
    cfg = make_config("smoke", "rl-pop", patients=TRAIN, n_envs=6)
    sizes = share_rollouts(cfg.n_envs, 2)
    names, basal = [], []
    for c, n in enumerate(sizes):
        w = CollectorWorker(
            cfg,
            [(POPULATION, 0)],
            rows=n,
            first_seeds=[1000 * c],
            random_frames=0,
            seed=c,
            row_offset=sum(sizes[:c]),
        )
        w.env.reset()
        names += w.env.names
        basal += w.env.sim.basal.tolist()
    assert sorted(names) == sorted(TRAIN * 2)
    assert len(set(names[:3])) == 3  # one collector's rows are not all one patient
    np.testing.assert_allclose(basal, [patient_table.table().get(p).basal for p in names])


def test_mixed_env_specs_and_finite_inputs_for_every_patient():
    """check_env_specs of a 30-patient env with the context; then every patient's observation
    stays finite and inside the observation bounds at the extreme actions."""
    cfg = make_config("smoke", "rl-pop")
    assert cfg.env.obs_shape == (9, 48)
    names = patient_table.table().all_names()
    env = GlucoseEnv(names, cfg.env)
    check_env_specs(env)
    low, high = (torch.from_numpy(b) for b in observation_bounds(cfg.env))
    td = env.reset()
    for a in (-1.0, 1.0):
        for _ in range(12):
            td.set("action", torch.full((30, 1), a))
            step, td = env.step_and_maybe_reset(td)
            obs = step["next", "observation"]
            assert torch.isfinite(obs).all()
            assert ((obs >= low) & (obs <= high)).all()
    assert _patients_of(observation(env.sim, cfg.env)) == names


def test_population_settings_are_checked():
    with pytest.raises(ValueError, match="multiple of its 3 training patients"):
        make_config("smoke", "rl-pop", patients=TRAIN, n_envs=4)
    with pytest.raises(ValueError, match="only rl-pop"):
        make_config("smoke", "rl-scratch", patients=TRAIN)
    with pytest.raises(ValueError, match="a patient twice"):
        make_config("smoke", "rl-pop", patients=TRAIN + TRAIN[:1])
    with pytest.raises(ValueError, match="unknown patient"):
        make_config("smoke", "rl-pop", patients=["adult#011"])
    with pytest.raises(ValueError, match="Oracle observes"):
        make_config("smoke", "oracle", **{"env.context": True})


def test_resume_of_a_folder_made_before_the_population_settings():
    """job.json of an earlier version (no patients, no context, no train_patients) is the same
    job as the defaults; a job that asks for the context is not."""
    cfg = make_config("smoke", "rl-scratch").to_dict()
    asked = {"format": JOB_FORMAT, "request": {"method": "rl-scratch", "train_patients": None}, "config": cfg}
    old = json.loads(json.dumps(asked))
    del old["config"]["patients"], old["config"]["env"]["context"], old["request"]["train_patients"]
    check_resume(old, asked)
    other = json.loads(json.dumps(asked))
    other["config"]["env"]["context"] = True
    with pytest.raises(JobError, match="env.context"):
        check_resume(old, other)


@pytest.fixture(scope="module")
def pop_job(tmp_path_factory, ray_local):
    out = tmp_path_factory.mktemp("pop") / "job"
    argv = [
        "train",
        "--method",
        "rl-pop",
        "--preset",
        "smoke",
        "--train-patients",
        ",".join(TRAIN),
        "--test-patients",
        ",".join(HELD_OUT),
        "--set",
        "n_envs=6",
        "--epochs",
        "3",
        "--out",
        out,
        "--quiet",
        "--no-dashboard",
    ]
    return out, argv


def test_held_out_patients_never_reach_the_training_data(pop_job, capsys):
    """Every transition the learner was given (its buffer shards) is of a training patient,
    every training patient is there, and validation ran on exactly the training patients;
    the held-out patients are tested (with PID and BB) on the selected population checkpoint."""
    out, argv = pop_job
    rc, stdout, err = run_main(argv, capsys)
    assert rc == 0, err
    shards = sorted((out / "groups" / "g000" / "state").glob("buffer_*.pt"))
    assert shards
    seen = []
    for f in shards:
        td = replay.expand(torch.load(f, weights_only=False))
        obs = torch.cat([td["observation"].reshape(-1, 9, 48), td["next_observation"].reshape(-1, 9, 48)])
        seen += _patients_of(obs)
    assert set(seen) == set(TRAIN)
    assert not set(seen) & set(HELD_OUT)
    records = json.loads((out / POPULATION / "restart_0" / "epochs.json").read_text())
    assert [r["epoch"] for r in records] == [0, 1, 2]
    assert all(set(r["val_risk_by_patient"]) == set(TRAIN) for r in records)
    for r in records:  # the population's validation figure is over its patients
        assert r["val_risk"] == pytest.approx(np.mean(list(r["val_risk_by_patient"].values())))
    for p in HELD_OUT:
        d = out / p.replace("#", "")
        sel = json.loads((d / "selection.json").read_text())
        assert f"{POPULATION}/restart_0/checkpoints/epoch_" in sel["checkpoint"]
        summ = json.loads((d / "summary.json").read_text())
        assert summ["settings"]["patient"] == p and set(summ["methods"]) == {"rl-pop", "pid", "bb"}
        assert f"{p}: median test risk rl-pop" in stdout
    report = (out / "report.md").read_text()
    assert "Table-1 layout" in report and "Median over patients" in report
    assert (out / "risk_by_patient.png").stat().st_size > 0
    assert "Time in ranges per method" in report and (out / "time_in_range.png").stat().st_size > 10_000
    ckpt = checkpoints.load(sel["checkpoint"])
    assert ckpt["patient"] == POPULATION and ckpt["train_patients"] == TRAIN


def test_fine_tuning_from_the_population_policy(pop_job, tmp_path, capsys):
    """RL-Trans from the selected population checkpoint: it reads the context (taken from
    the source without being asked), starts from the source's weights, and a population
    checkpoint cannot be evaluated without a patient."""
    out, _ = pop_job
    if not (out / "adult001" / "selection.json").exists():
        pytest.skip("needs the population job of the test above")
    source = json.loads((out / "adult001" / "selection.json").read_text())["checkpoint"]
    rc, _, err = run_main(["evaluate", "--checkpoint", source, "--out", tmp_path / "e"], capsys)
    assert rc == 2 and "population policy" in err and "--patient" in err
    rc, stdout, err = run_main(
        [
            "train",
            "--method",
            "rl-trans",
            "--preset",
            "smoke",
            "--patients",
            "adult#001",
            "--source-checkpoint",
            source,
            "--epochs",
            "1",
            "--out",
            tmp_path / "ft",
            "--quiet",
            "--no-dashboard",
        ],
        capsys,
    )
    assert rc == 0, err
    saved = json.loads((tmp_path / "ft" / "job.json").read_text())
    assert saved["config"]["env"]["context"] is True
    assert "adult#001: median test risk rl-trans" in stdout


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--method", "rl-pop", "--patients", "adult#001"], "--train-patients"),
        (["--method", "rl-scratch", "--patients", "adult#001", "--train-patients", "child"], "only rl-pop"),
        (["--method", "rl-scratch", "--patients", "adult#001", "--test-patients", "child"], "only rl-pop"),
        (["--method", "rl-pop", "--train-patients", "adult#999"], "adult#999"),
        (["--method", "rl-pop", "--train-patients", "child", "--set", "n_envs=4"], "multiple of its 10"),
    ],
)
def test_population_options_are_refused_with_one_line(argv, needle, tmp_path, capsys):
    rc, _, err = run_main(["train", "--preset", "smoke", *argv, "--out", tmp_path / "t"], capsys)
    assert_one_line_error(rc, err, needle)
    assert not (tmp_path / "t").exists()
