"""The population study (RL-Pop): one policy for all 30 patients, one for 21 tested on the 9
held out, the same without the patient context, and fine-tuning from the held-out policy to
adult#001 and child#001. Runs the ``launch.py train`` jobs that are missing under ``--out``
(a job folder that exists is resumed), then prints the figures.

    .venv/bin/python bench/population.py --out runs/population --minutes 45 [--parallel]
    .venv/bin/python bench/population.py --out runs/population --report-only \\
        [--scratch runs/laptop30]
    .venv/bin/python bench/population.py --learner [--seconds 20]

Jobs (folders under ``--out``):
    all30               rl-pop, laptop preset, trains on all 30, tests each of the 30
    heldout             trains on ``heldin`` (21), tests on ``heldout`` (child, adolescent and
                        adult #001-#003)
    heldout-nocontext   the same without the patient context (``env.context=false``)
    finetune            rl-trans on adult#001 and child#001 from heldout's selected checkpoint,
                        ``--finetune-epochs`` epochs, test rollouts after every epoch
    finetune-paper-reward  the same with the paper's reward (the source's) instead of RL-Trans's
                        transfer reward (+100, no termination penalty)
    restarts-context-on, restarts-context-off
                        the held-out split with 3 restarts each (one stacked learner of 3),
                        context on and off, ``--restart-minutes`` each: the context
                        comparison with its run-to-run spread
``--parallel`` runs the pairs (heldout and heldout-nocontext, the two restarts jobs) side by
side (each gets half the machine).
``--scratch``: a per-patient RL-Scratch job over the same patients (the laptop preset, e.g.
``runs/laptop30``) printed beside RL-Pop. All test figures: 100 × 10-day rollouts per patient
on the test seeds of base 0, the same for every method.
``--learner``: the cost of the context to the learner, side by side in one run: stacked SAC
updates/s of one laptop agent (MLP 2×64, batch 256, one torch thread) on the observation
without the context [2, 48], with it as the MLP reads it (103 inputs), and with the context
flattened whole (9 × 48 = 432 inputs: what reading it naively would cost).
Last line: key=value figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)
from _common import ROOT
from glucorl.agents.config import POPULATION, make_config
from glucorl.jobs import JobFolder

FINETUNE = ("adult#001", "child#001")
AFTER = (2, 5, 10)
FT_JOBS = {"finetune": [], "finetune-paper-reward": ["--set", "env.reward=paper"]}


def jobs(out: Path, minutes: float, ft_epochs: int, restart_minutes: float = 25.0) -> dict[str, list[str]]:
    base = ["train", "--method", "rl-pop", "--preset", "laptop", "--minutes", f"{minutes:g}", "--quiet"]
    held = ["--train-patients", "heldin", "--test-patients", "heldout"]
    return {
        "all30": base + ["--out", str(out / "all30")],
        "heldout": base + held + ["--out", str(out / "heldout")],
        "heldout-nocontext": base
        + held
        + ["--set", "env.context=false", "--out", str(out / "heldout-nocontext")],
        **{
            f"restarts-context-{v}": [
                "train",
                "--method",
                "rl-pop",
                "--preset",
                "laptop",
                "--minutes",
                f"{restart_minutes:g}",
                "--restarts",
                "3",
                "--quiet",
                *held,
                "--set",
                f"env.context={'true' if v == 'on' else 'false'}",
                "--out",
                str(out / f"restarts-context-{v}"),
            ]
            for v in ("on", "off")
        },
        **{
            name: [
                "train",
                "--method",
                "rl-trans",
                "--preset",
                "laptop",
                "--patients",
                ",".join(FINETUNE),
                "--epochs",
                str(ft_epochs),
                "--source-checkpoint",
                "SOURCE",
                "--quiet",
                *extra,
                "--out",
                str(out / name),
            ]
            for name, extra in FT_JOBS.items()
        },
    }


def _done(folder: Path) -> bool:
    return JobFolder(folder).summary.exists()


def _start(argv: list[str], folder: Path) -> subprocess.Popen:
    if JobFolder(folder).job.exists():
        argv = ["train", "--resume", str(folder), "--quiet"]
    print("+ launch.py " + " ".join(argv), flush=True)
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), *argv])


def run_missing(out: Path, minutes: float, ft_epochs: int, parallel: bool, restart_minutes: float) -> None:
    todo = jobs(out, minutes, ft_epochs, restart_minutes)
    pairs = [["heldout", "heldout-nocontext"], ["restarts-context-on", "restarts-context-off"]]
    waves = [["all30"]]
    for pair in pairs:
        waves += [pair] if parallel else [[name] for name in pair]
    waves.append(list(FT_JOBS))
    for wave in waves:
        procs = []
        for name in wave:
            if _done(out / name):
                continue
            argv = todo[name]
            if name in FT_JOBS:
                argv = [a if a != "SOURCE" else selected(out / "heldout") for a in argv]
            procs.append((name, _start(argv, out / name)))
        for name, p in procs:
            if p.wait() != 0:
                raise SystemExit(f"{name}: launch.py exited with {p.returncode}")


def _selection(job: Path) -> dict:
    """A job's selection (an rl-pop job's test patients all have the same one)."""
    return json.loads(next(job.glob("*/selection.json")).read_text())


def selected(job: Path) -> str:
    """The population checkpoint a job selected."""
    return _selection(job)["checkpoint"]


# ---------------------------------------------------------------------- figures
def per_patient(job: Path) -> dict[str, dict]:
    return json.loads(JobFolder(job).summary.read_text())["patients"]


def _median(pp: dict[str, dict], method: str, patients=None) -> float:
    return statistics.median(
        v[method]["risk_median"] for p, v in pp.items() if method in v and (patients is None or p in patients)
    )


def training(job: Path) -> dict:
    recs = JobFolder(job).run(POPULATION, 0).records()
    sel = _selection(job)
    return {
        "epochs": len(recs),
        "updates": recs[-1]["updates"],
        "minutes": recs[-1]["wall_minutes"],
        "selected_epoch": sel["epoch"],
        "rule": sel["rule"],
    }


def describe(name: str, job: Path, scratch: dict[str, dict] | None) -> dict[str, float]:
    summary = json.loads(JobFolder(job).summary.read_text())  # written by the job's report
    pp, table, medians = summary["patients"], summary["table"]["all"], summary["median_of_patient_medians"]
    t = training(job)
    patients = list(pp)
    print(
        f"\n## {name}: {len(patients)} test patients; trained {t['minutes']:.1f} min, {t['epochs']} "
        f"epochs, {t['updates']} updates; selected epoch {t['selected_epoch']} ({t['rule']})"
    )
    print("Table-1 layout (rollouts pooled): method, risk median (IQR), % failure, Mood p vs PID")
    for m, e in table.items():
        r = e["risk"]
        print(
            f"  {m:>7}: {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}), {e['fail_rate']:.2f}% failure, "
            f"p vs PID {e.get('mood_p_vs_pid', float('nan')):.3g}"
        )
    print(
        "median over patients of each patient's median risk: group  n  RL-Pop  PID  BB"
        + ("  RL-Scratch" if scratch else "")
    )
    for g, v in medians.items():
        row = [v[m] for m in ("rl-pop", "pid", "bb")]
        if scratch:  # the per-patient job's medians over the same patients
            row.append(
                _median(scratch, "rl-scratch", [p for p in patients if g == "all" or p.startswith(g + "#")])
            )
        print(f"  {g:>10}  {v['n_patients']:2d}  " + "  ".join(f"{x:.2f}" for x in row))
    wins = sum(pp[p]["rl-pop"]["risk_median"] < pp[p]["pid"]["risk_median"] for p in patients)
    fails = {m: sum(pp[p][m]["fail_rate"] > 0 for p in patients) for m in ("rl-pop", "pid", "bb")}
    print(
        f"RL-Pop's median risk is below PID's on {wins} of {len(patients)} patients; patients with "
        f"any failure: RL-Pop {fails['rl-pop']}, PID {fails['pid']}, BB {fails['bb']}"
    )
    return {
        "median": medians["all"]["rl-pop"],
        "pid": medians["all"]["pid"],
        "wins": wins,
        "n": len(patients),
        "fail": table["rl-pop"]["fail_rate"],
    }


def finetune(
    out: Path, name: str, scratch: dict[str, dict] | None, solo: Path | None
) -> dict[str, list[float]]:
    held = per_patient(out / "heldout")
    sel = per_patient(out / name)
    print(
        f"\n## {name}: from heldout's policy (epoch 0: the policy itself, never trained on the "
        f"patient); median test risk after N epochs, and at the epoch its validation selects"
    )
    print("  patient     " + "  ".join(f"{n:>5}" for n in (0,) + AFTER) + "  selected    PID  RL-Scratch")
    res = {}
    for p in FINETUNE:
        recs = JobFolder(out / name).run(p, 0).records()
        by = {r["epoch"] + 1: r["test_risk"] for r in recs if "test_risk" in r}
        row = [held[p]["rl-pop"]["risk_median"]] + [by.get(n, float("nan")) for n in AFTER]
        ref = []
        if scratch and p in scratch:
            ref.append(f"{scratch[p]['rl-scratch']['risk_median']:.2f} (group job)")
        if solo is not None and p == "adult#001" and (f := JobFolder(solo).patient_summary(p)).exists():
            s = json.loads(f.read_text())["methods"]["rl-scratch"]
            ref.append(f"{s['risk']['median']:.2f} (alone)")
        print(
            f"  {p:<11} "
            + "  ".join(f"{v:5.2f}" for v in row)
            + f"  {sel[p]['rl-trans']['risk_median']:8.2f}  {held[p]['pid']['risk_median']:5.2f}  "
            + ", ".join(ref)
        )
        res[p] = row + [sel[p]["rl-trans"]["risk_median"]]
    return res


def context_line(out: Path) -> dict[str, float]:
    """Context on against off on the held-out nine (the same test seeds): pooled median risk,
    Mood's test, and the best validation risk on the 21 training patients."""
    from glucorl import metrics, report
    from glucorl.agents.selection import select_epoch

    on, off = (report.job_rows(out / n)["rl-pop"] for n in ("heldout", "heldout-nocontext"))
    p = metrics.mood_median_test(on.cols["risk"], off.cols["risk"])
    best = {
        n: select_epoch(JobFolder(out / n).run(POPULATION, 0).records())["val_risk"]
        for n in ("heldout", "heldout-nocontext")
    }
    print(
        f"\n## context on / off (held-out nine, pooled): median risk "
        f"{statistics.median(on.cols['risk']):.2f} / {statistics.median(off.cols['risk']):.2f}, "
        f"Mood p = {p:.3g}; best validation risk on the 21: {best['heldout']:.2f} / "
        f"{best['heldout-nocontext']:.2f}"
    )
    return {"p": p}


def restarts_lines(out: Path) -> dict[str, float]:
    """The 3 restarts of context on and off: each restart's best validation risk on the 21
    (protocol §6's filter), the selected restart's test on the nine."""
    from glucorl import metrics, report
    from glucorl.agents.selection import select_epoch

    print(
        "\n## context on / off, 3 restarts each (held-out split): best validation risk per "
        "restart; the selected restart on the nine unseen patients"
    )
    figs, rows = {}, {}
    for v in ("on", "off"):
        job = out / f"restarts-context-{v}"
        best = []
        for r in range(3):
            recs = JobFolder(job).run(POPULATION, r).records()
            sel = select_epoch(recs)
            best.append(sel["val_risk"] if sel else float("nan"))
        t = training(job)
        rows[v] = report.job_rows(job)["rl-pop"]
        pp = per_patient(job)
        med = _median(pp, "rl-pop")
        shown = " / ".join("none passed the filter" if b != b else f"{b:.2f}" for b in best)
        print(
            f"  context {v:>3}: validation {shown} ({t['epochs']} epochs, "
            f"{t['updates']} updates per restart); test median of medians {med:.2f}, pooled "
            f"{statistics.median(rows[v].cols['risk']):.2f}, below PID on "
            f"{sum(pp[p]['rl-pop']['risk_median'] < pp[p]['pid']['risk_median'] for p in pp)} of {len(pp)}"
        )
        figs[f"{v}_val_mean"] = statistics.mean(b for b in best if b == b)  # over the restarts that passed
        figs[f"{v}_test"] = med
    p = metrics.mood_median_test(rows["on"].cols["risk"], rows["off"].cols["risk"])
    print(f"  Mood p (selected policies, pooled test rollouts) = {p:.3g}")
    figs["p"] = p
    return figs


def learner_rates(seconds: float) -> dict[str, float]:
    import time

    import torch
    from tensordict import TensorDict

    from glucorl.agents import stacked
    from glucorl.agents.sac import SACConfig, StackedSAC

    torch.set_num_threads(1)
    cfg = make_config("laptop", "rl-pop")
    shapes = {"no_context": (2, 48), "context": (9, 48), "context_flattened": (432,)}
    sacs, batches = {}, {}
    for name, shape in shapes.items():
        params, stats = stacked.init_params(cfg.net, shape, [0])
        sacs[name] = StackedSAC(params, stats, cfg.net, SACConfig(compile="off"), "cpu")
        obs = torch.randn(1, cfg.batch_size, *shape)
        batches[name] = (
            TensorDict(
                {
                    "observation": obs,
                    "action": torch.rand(1, cfg.batch_size, 1) * 2 - 1,
                    "reward": -torch.rand(1, cfg.batch_size, 1),
                    "terminated": torch.zeros(1, cfg.batch_size, 1, dtype=torch.bool),
                    "next_observation": torch.randn_like(obs),
                },
                [1, cfg.batch_size],
            ),
            torch.randn(1, cfg.batch_size, 1),
        )
    counts = dict.fromkeys(shapes, 0)
    spent = dict.fromkeys(shapes, 0.0)
    t_end = time.perf_counter() + seconds * len(shapes)
    while time.perf_counter() < t_end:  # interleaved, so that a noisy second hits all three
        for name in shapes:
            t0 = time.perf_counter()
            for _ in range(20):
                sacs[name].update(*batches[name])
            spent[name] += time.perf_counter() - t0
            counts[name] += 20
    return {name: counts[name] / spent[name] for name in shapes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "population")
    ap.add_argument("--minutes", type=float, default=45.0, help="training budget of each rl-pop job")
    ap.add_argument("--finetune-epochs", type=int, default=max(AFTER))
    ap.add_argument("--restart-minutes", type=float, default=25.0, help="each restarts-context job")
    ap.add_argument("--parallel", action="store_true", help="the two held-out jobs side by side")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--scratch", type=Path, help="a per-patient RL-Scratch job (e.g. runs/laptop30)")
    ap.add_argument("--solo", type=Path, help="bench/learn_adult001.py's job (adult#001 alone)")
    ap.add_argument("--learner", action="store_true", help="the learner's cost of the context only")
    ap.add_argument("--seconds", type=float, default=20.0, help="--learner: seconds per variant")
    args = ap.parse_args()
    if args.learner:
        r = learner_rates(args.seconds)
        for name, v in r.items():
            print(f"{name:>18}: {v:6.1f} updates/s")
        print(
            " ".join(f"{k}={v:.1f}" for k, v in r.items())
            + f" context_over_no_context={r['context'] / r['no_context']:.2f}"
            f" context_over_flattened={r['context'] / r['context_flattened']:.2f}"
        )
        return
    if not args.report_only:
        run_missing(args.out, args.minutes, args.finetune_epochs, args.parallel, args.restart_minutes)
    scratch = per_patient(args.scratch) if args.scratch else None
    figs = {}
    for name in ("all30", "heldout", "heldout-nocontext"):
        if _done(args.out / name):
            figs[name] = describe(name, args.out / name, scratch)
    if "heldout" in figs and "heldout-nocontext" in figs:
        figs["context"] = context_line(args.out)
    if all(_done(args.out / f"restarts-context-{v}") for v in ("on", "off")):
        figs["restarts"] = restarts_lines(args.out)
    ft = {
        f"{name}_{p}": row
        for name in FT_JOBS
        if _done(args.out / name)
        for p, row in finetune(args.out, name, scratch, args.solo).items()
    }
    line = []
    for name, f in figs.items():
        if name == "context":
            line += [f"context_p={f['p']:.3g}"]
            continue
        if name == "restarts":
            line += [f"restarts_{k}={v:.2f}" for k, v in f.items()]
            continue
        line += [
            f"{name}_median={f['median']:.2f}",
            f"{name}_pid={f['pid']:.2f}",
            f"{name}_wins={f['wins']}/{f['n']}",
            f"{name}_fail={f['fail']:.2f}",
        ]
    for p, row in ft.items():
        line += [f"{p}=" + "/".join(f"{v:.2f}" for v in row)]
    print("\n" + " ".join(line))


if __name__ == "__main__":
    main()
