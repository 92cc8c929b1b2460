"""The user's own patients (a patients file), meals (a meals file) and reward (issue 22).

docs/patients.md has the formats; glucorl.patients.parse_patients and
glucorl.simulation.meals.parse_meal_table the checks."""

import csv
import io
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import assert_one_line_error, run_main
from glucorl import patients
from glucorl.simulation.simulator import SimConfig, Simulator

DATA = Path(patients.__file__).parent / "data"


def _rows(names: dict[str, str]) -> tuple[list[str], list[dict[str, str]]]:
    """simglucose's rows of ``names`` (old name -> new name) with the paper's CR, CF, age, TDI."""
    with open(DATA / "vpatient_params.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    with open(DATA / "bb_params.csv", newline="") as fh:
        clinical = {r["patient"]: r for r in csv.DictReader(fh)}
    header = list(table[0]) + ["CR", "CF", "age", "TDI"]
    out = []
    for old, new in names.items():
        row = dict(next(r for r in table if r["Name"] == old))
        c = clinical[old]
        row.update(Name=new, CR=c["CR"], CF=c["CF"], age=c["age"], TDI=c["TDI"])
        out.append(row)
    return header, out


def _text(header: list[str], rows: list[dict[str, str]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, header, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


@pytest.fixture
def twins(tmp_path) -> Path:
    """A patients file holding adult#001 and child#003 under new names."""
    path = tmp_path / "twins.csv"
    header, rows = _rows({"adult#001": "adult#t001", "child#003": "kid-a"})
    header.append("group")
    rows[0]["group"], rows[1]["group"] = "", "child"
    path.write_text(_text(header, rows))
    return path


def _trace(name: str, seed: int, table=None) -> np.ndarray:
    from glucorl.evaluation import warmed_up

    sim = warmed_up([name], [seed], SimConfig(meals="paper"), 1.0, warmup="simulated", table=table)
    bg = []
    for _ in range(48):
        bg.append(float(sim.step(sim.basal).bg[0]))
    return np.array(bg)


def test_a_renamed_row_of_the_30_simulates_exactly_as_that_patient(twins):
    table = patients.read_table(twins)
    names = table.all_names()
    assert names == ["adult#t001", "kid-a"]
    assert table.resolve("all") == names
    assert table.resolve("child") == ["kid-a"] and table.group_of("kid-a") == "child"
    assert table.get("adult#001").name == "adult#001"  # the 30 still answer by name
    np.testing.assert_array_equal(_trace("adult#t001", 7, table), _trace("adult#001", 7))
    np.testing.assert_array_equal(_trace("kid-a", 3, table), _trace("child#003", 3))
    p, q = table.get("kid-a"), table.get("child#003")
    assert (p.cr, p.cf, p.age, p.tdi, p.basal) == (q.cr, q.cf, q.age, q.tdi, q.basal)
    np.testing.assert_allclose(table.context(["kid-a"]), table.context(["child#003"]))
    assert patients.table().all_names() == patients.builtin_names()  # the 30's table is untouched


def test_the_stored_start_is_for_the_30_and_a_file_batch_gets_the_simulated_day(twins):
    from glucorl.evaluation import start_of

    table = patients.read_table(twins)
    assert not patients.has_stored_start("kid-a") and patients.has_stored_start("child#003")
    assert start_of(["child#003"], "stored") == "stored"
    assert start_of(["child#003", "kid-a"], "stored") == "simulated"
    with pytest.raises(ValueError, match="warmup=simulated"):
        table.stored_start("kid-a")


def test_the_config_carries_the_file_to_a_process_that_never_read_it(twins):
    cfg = pickle.loads(pickle.dumps(SimConfig(cohort=patients.read_table(twins).text)))
    with pytest.raises(patients.UnknownPatientError):  # a Ray worker: the 30 known, and what it is handed
        patients.table().get("kid-a")
    sim = Simulator(patients.table(cfg.cohort).rows(["kid-a"]), [1], cfg, days=1)
    assert sim.names == ["kid-a"] and sim.patients[0].group == "child"
    assert "cohort" not in repr(cfg)  # the text is carried, not printed


def _bad(tmp_path, edit) -> Path:
    header, rows = _rows({"adult#002": "adult#x01", "adolescent#004": "adolescent#x02"})
    header, rows = edit(header, rows) or (header, rows)
    path = tmp_path / "bad.csv"
    path.write_text(_text(header, rows) if isinstance(rows, list) else rows)
    return path


def _set(col, value, row=1):
    def edit(header, rows):
        rows[row][col] = value

    return edit


def _drop(col):
    def edit(header, rows):
        header.remove(col)
        for r in rows:
            del r[col]

    return edit


def _add(col, value=""):
    def edit(header, rows):
        header.append(col)
        for r in rows:
            r[col] = value

    return edit


BAD_FILES = {
    "missing column": (_drop("kp1"), ["line 1", "missing column", "'kp1'"]),
    "unknown column": (_add("x0_1", "0"), ["line 1", "unknown column 'x0_1'", "'x0_ 1'"]),
    "not a number": (_set("BW", "heavy"), ["line 3", "adolescent#x02", "'BW'", "not a number"]),
    "not finite": (_set("Vg", "inf"), ["line 3", "'Vg'", "not finite"]),
    "not positive": (_set("kabs", "0"), ["line 3", "'kabs'", "<= 0"]),
    "negative state": (_set("x0_ 4", "-1"), ["line 3", "'x0_ 4'", "< 0"]),
    "fraction": (_set("f", "1.2"), ["line 3", "'f'", "(0, 1)"]),
    "duplicate name": (_set("Name", "adult#x01"), ["line 3", "appears twice"]),
    "one of the 30": (_set("Name", "adult#002", 0), ["line 2", "one of simglucose's 30"]),
    "group word": (_set("Name", "child", 0), ["line 2", "group word"]),
    "unknown group": (_set("Name", "elder#1", 0), ["line 2", "age group 'elder'"]),
    "CR without CF": (_set("CF", "", 0), ["line 2", "'CF'", "both CR and CF"]),
    "positive gain": (_add("pid_kp", "0.1"), ["line 2", "'pid_kp'", "<= 0"]),
    "gains in part": (_add("pid_kp", "-1e-5"), ["line 2", "'pid_ki'", "all of"]),
    "steady state": (_set("kp1", "9.0"), ["line 3", "not a steady state", "u2ss·BW/6000"]),
    "empty": (lambda h, r: (h, ""), ["empty file"]),
    "header only": (lambda h, r: (h, ",".join(h) + "\n"), ["no patient rows"]),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_patients_file_is_refused_in_one_line_before_anything_runs(tmp_path, capsys, case):
    edit, needles = BAD_FILES[case]
    path = _bad(tmp_path, edit)
    out = tmp_path / "out.csv"
    rc, stdout, err = run_main(
        ["simulate", "--patients-file", path, "--patient", "adult#001", "--days", "1", "--out", out], capsys
    )
    assert_one_line_error(rc, err, str(path), *needles)
    assert not out.exists()
    assert patients.table().all_names() == patients.builtin_names()  # nothing half-loaded


def test_cli_names_of_the_file_work_where_names_do_and_unknown_ones_are_refused(twins, tmp_path, capsys):
    out = tmp_path / "base"
    rc, stdout, err = run_main(
        [
            "baseline",
            "--patients-file",
            twins,
            "--patients",
            "child",
            "--method",
            "bb",
            "--rollouts",
            "2",
            "--days",
            "0.5",
            "--quiet",
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 0, err
    with open(out / "rollouts.csv") as fh:
        assert {r["patient"] for r in csv.DictReader(fh)} == {"kid-a"}
    rc, _, err = run_main(
        [
            "baseline",
            "--patients-file",
            twins,
            "--patients",
            "kid-b",
            "--method",
            "bb",
            "--out",
            tmp_path / "b2",
        ],
        capsys,
    )
    assert_one_line_error(rc, err, "unknown patient 'kid-b'", "kid-a")
    rc, _, err = run_main(["report", "--patients-file", twins, tmp_path], capsys)
    assert_one_line_error(rc, err, "report does not take the user's patients")


def test_make_vec_with_a_patients_file(twins):
    import gymnasium as gym

    import glucorl.gym_vector  # noqa: F401  (registers the env)

    envs = gym.make_vec(
        "glucorl/T1D-v0",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        patients="all",
        patients_file=str(twins),
    )
    obs, info = envs.reset(seed=0)
    assert list(info["patient"]) == ["adult#t001", "kid-a", "adult#t001"]
    obs, r, term, trunc, info = envs.step(np.zeros((3, 1), np.float32))
    assert np.isfinite(obs).all() and np.isfinite(r).all()
    envs.close()


# ------------------------------------------------------------------------------------ meals


def test_a_meals_file_reaches_the_simulator(tmp_path, capsys):
    path = tmp_path / "meals.csv"
    path.write_text(
        "minute,grams,day,probability,minute_sd,grams_sd\n"
        "480,60,,1,0,0\n"  # every day at 8:00
        "720,25,1,1,0,0\n"  # day 1 only, noon
        "1000,90,,0,0,0\n"
    )  # never eaten
    out = tmp_path / "trace.csv"
    rc, _, err = run_main(
        [
            "simulate",
            "--patient",
            "adult#001",
            "--days",
            "3",
            "--schedule",
            path,
            "--resolution",
            "1",
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 0, err
    with open(out) as fh:
        # a row is the minute that ends at its ``minute``
        eaten = {int(r["minute"]) - 1: float(r["cho"]) for r in csv.DictReader(fh) if float(r["cho"]) > 0}
    starts = sorted(m for m in eaten if m - 1 not in eaten)
    assert starts == [480, 1440 + 480, 1440 + 720, 2880 + 480]
    day1_noon = sum(v for m, v in eaten.items() if 1440 + 720 <= m < 1440 + 780)
    assert day1_noon == pytest.approx(25.0)


@pytest.mark.parametrize(
    "text,needles",
    [
        ("minute,grams\n480,abc\n", ["line 2", "'grams'", "not a number"]),
        ("minute,grams\n1500,40\n", ["line 2", "'minute'", "[0, 1439]"]),
        ("minute,grams,probability\n480,40,1.5\n", ["line 2", "'probability'"]),
        ("minute,grams,day\n480,40,1.5\n", ["line 2", "whole day"]),
        ("time,grams\n480,40\n", ["unknown column 'time'"]),
        ("grams\n40\n", ["missing column 'minute'"]),
    ],
)
def test_a_bad_meals_file_is_refused_in_one_line(tmp_path, capsys, text, needles):
    path = tmp_path / "meals.csv"
    path.write_text(text)
    rc, _, err = run_main(
        ["baseline", "--meals", path, "--patients", "adult#001", "--method", "bb", "--out", tmp_path / "b"],
        capsys,
    )
    assert_one_line_error(rc, err, str(path), *needles)
    assert not (tmp_path / "b").exists()


def test_a_meals_file_in_the_paper_protocol_draws_the_same_meals_for_the_same_seed(tmp_path):
    from glucorl.simulation.simulator import meal_lists

    table = "minute,grams,minute_sd,grams_sd,probability\n420,50,30,5,1\n720,70,30,10,0.5\n"
    a = meal_lists("file", patients.table().rows(["adult#001"]) * 2, [5, 6], 4, table)
    b = meal_lists("file", patients.table().rows(["adult#001"]), [5], 4, table)
    assert a[0] == b[0] and a[0] != a[1]
    assert all(0 <= m % 1440 < 1440 and g >= 0 for m, g in a[0])
    with pytest.raises(ValueError, match="needs the meals file"):
        SimConfig(meals="file")


# ----------------------------------------------------------------------------------- reward


def in_range(bg: torch.Tensor) -> torch.Tensor:
    """A user's reward: 1 per step in 70-180 mg/dL."""
    return ((bg >= 70) & (bg <= 180)).to(bg.dtype)


def test_a_reward_of_the_user_on_the_gym_envs_and_by_name_in_the_config():
    from glucorl.envs import EnvConfig, GlucoseEnv, reward_and_termination
    from glucorl.gym_env import GlucoseGymEnv

    env = GlucoseGymEnv("adult#001", reward=in_range)
    env.reset(seed=0)
    rewards = [env.step(np.zeros(1, np.float32))[1] for _ in range(12)]
    assert set(rewards) <= {0.0, 1.0} and sum(rewards) > 0

    cfg = EnvConfig(reward="test_user_patients:in_range", reward_scale=0.5, termination_penalty=7.0)
    bg = torch.tensor([30.0, 100.0, 250.0, 5.0], dtype=torch.float64)
    r, term = reward_and_termination(bg, cfg)
    assert r.tolist() == [0.0, 0.5, 0.0, -3.5]  # (in range − penalty if terminated) · scale
    td = GlucoseEnv(["adult#001"], cfg).rollout(6)
    assert set(td["next", "reward"].flatten().tolist()) <= {0.0, 0.5}
    for bad, needle in (("nomodule:f", "cannot import"), ("in_range", "module:function")):
        with pytest.raises(ValueError, match=needle):
            EnvConfig(reward=bad)
    with pytest.raises(TypeError, match="reward must be a function"):
        GlucoseGymEnv("adult#001", reward=3)


def test_a_custom_reward_and_a_file_patient_reach_the_learners_replay_batches(twins):
    """The config as a Ray collector gets it (the file's text inside, the reward by name): its
    transitions of a file patient, through the learner's TorchRL buffer, carry the user's reward."""
    from glucorl.agents import replay
    from glucorl.agents.config import make_config
    from workers.collector import CollectorWorker

    cfg = make_config(
        "smoke",
        "rl-scratch",
        **{
            "env.reward": "test_user_patients:in_range",
            "env.reward_scale": 2.0,
            "env.sim.cohort": patients.read_table(twins).text,
        },
    )
    cfg = pickle.loads(pickle.dumps(cfg))  # as a fresh worker process gets it
    worker = CollectorWorker(cfg, [("kid-a", 0)], rows=2, first_seeds=[0], random_frames=10**6, seed=0)
    counters, data = worker.collect(None, 24, [0])
    buffer = replay.make_buffer(1000)
    buffer.extend(data)
    batch = replay.expand(buffer.sample(batch_size=64))
    rewards = set(batch["reward"].flatten().tolist())
    assert rewards <= {0.0, 2.0} and 2.0 in rewards  # in range · reward_scale, never −risk
    assert worker.env.names == ["kid-a", "kid-a"]
