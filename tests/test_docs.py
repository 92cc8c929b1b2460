"""The examples of docs/ and of the README run as they are written: each ```python block of a
section is executed in a fresh namespace in an empty working folder (with the files it names
made there for real: a checkpoint of fresh networks). The README starts with the two commands
of a fresh machine, every relative link of the guide and the docs leads to a file of the
repository, docs/README.md indexes every page, and docs/protocol.md holds every section the
code cites."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def blocks(doc: str, lang: str = "python") -> dict[str, list[str]]:
    """{the ``##`` heading above it: the code of every ```LANG block under it}."""
    out: dict[str, list[str]] = {}
    heading = ""
    for part in re.split(r"(^```\w*\n.*?^```$)", (DOCS / doc).read_text(), flags=re.S | re.M):
        if part.startswith("```"):
            if part.startswith(f"```{lang}\n"):
                out.setdefault(heading, []).append(part[len(lang) + 4 : -3])
            continue
        for line in part.splitlines():
            if line.startswith("## "):
                heading = line[3:].strip()
    return out


def run_blocks(code: list[str], folder: Path, monkeypatch) -> dict:
    monkeypatch.chdir(folder)
    ns: dict = {"__name__": "__doc_example__"}
    for block in code:
        exec(compile(block, f"<{folder.name}>", "exec"), ns)
    return ns


def test_the_policy_example_runs_on_a_real_checkpoint(tmp_path, monkeypatch, capsys):
    from glucorl.agents import checkpoints, stacked
    from glucorl.agents.config import make_config

    code = blocks("controllers.md")["A trained policy out of a checkpoint"]
    path = tmp_path / "runs/rl/adult001/restart_0/checkpoints/epoch_0010.pt"
    assert f'"{path.relative_to(tmp_path)}"' in code[0]
    path.parent.mkdir(parents=True)
    cfg = make_config("laptop", "rl-scratch")
    states = stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [0]), cfg.net, cfg.env.obs_shape
    )
    checkpoints.save(path, cfg, "adult#001", states[0], {"epoch": 10})
    ns = run_blocks(code, tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert out.startswith("rl-scratch adult#001 10 (2, 48)\n"), out
    assert "BG after an hour: " in out and "torch.Size([2, 12, 1])" in out
    assert ns["ro"].bg.shape == (2, 288) and ns["td"]["next", "bg"].shape == (2, 12, 1)


def test_blocks_finds_every_python_block():
    found = blocks("controllers.md")
    text = (DOCS / "controllers.md").read_text()
    assert sum(len(v) for v in found.values()) == text.count("```python\n") > 0


def test_the_controller_example_runs_and_its_command_line_gives_the_same_table(tmp_path, monkeypatch, capsys):
    import json
    import shlex

    from conftest import run_main

    code = blocks("controllers.md")["Your own controller on the test protocol"]
    assert len(code) == 1 and len(code[0].splitlines()) <= 25
    ns = run_blocks(code, tmp_path, monkeypatch)
    out = capsys.readouterr().out
    ev = ns["ev"]
    assert list(ev.summary["methods"]) == ["basal+correction", "pid", "bb"]
    assert "| basal+correction |" in out and "| PID |" in out
    assert sorted(p.name for p in (tmp_path / "runs/my-controller").iterdir()) == [
        "agp.png",
        "one_day.png",
        "risk_by_patient.png",
        "rollouts.csv",
        "summary.json",
        "table.md",
    ]
    # the command line of the doc, on the class as a file beside it: the same numbers
    (tmp_path / "my_controllers.py").write_text(code[0].split("\nev = ")[0])
    (line,) = [
        c.strip() for c in blocks("controllers.md", "bash")["Your own controller on the test protocol"]
    ]
    argv = shlex.split(line)
    assert argv[:2] == ["python", "launch.py"]
    rc, _, err = run_main(argv[2:] + ["--quiet"], capsys)
    assert rc == 0, err
    cli = json.loads((tmp_path / "runs/my-controller/summary.json").read_text())
    assert cli["methods"] == ev.summary["methods"]
    assert cli["settings"]["methods"]["basal+correction"].startswith(
        "Basal rate plus 1 U/h for every 50 mg/dL of CGM above 180"
    )


def test_the_safety_command_of_the_doc_runs_at_a_smaller_size(tmp_path, monkeypatch, capsys):
    """The doc's command as written, on one patient, one half-day rollout (its table was
    measured at 30 × 20 × 10 days): its rows, and the copy of PID equal to PID."""
    import csv
    import shlex

    from conftest import run_main

    (line,) = [c.strip() for c in blocks("controllers.md", "bash")["A safety layer, as deployed pumps have"]]
    argv = shlex.split(line)[2:]
    argv[argv.index("--rollouts") + 1] = "1"
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_main(argv + ["--patients", "child#001", "--days", "0.5", "--quiet"], capsys)
    assert rc == 0, err
    assert [r.split(":")[0].strip() for r in out.splitlines()[:4]] == [
        "pid-copy",
        "pid-copy+plgs",
        "pid",
        "bb",
    ]
    with open(tmp_path / "runs/pid-plgs/rollouts.csv", newline="") as fh:
        rows = {r["method"]: {k: v for k, v in r.items() if k != "method"} for r in csv.DictReader(fh)}
    assert rows["pid-copy"] == rows["pid"] != rows["pid-copy+plgs"]


def _fresh_checkpoint(path: Path) -> None:
    """A checkpoint of fresh laptop-preset RL-Scratch networks for adult#001 at ``path``."""
    from glucorl.agents import checkpoints, stacked
    from glucorl.agents.config import make_config

    path.parent.mkdir(parents=True)
    cfg = make_config("laptop", "rl-scratch")
    states = stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [0]), cfg.net, cfg.env.obs_shape
    )
    checkpoints.save(path, cfg, "adult#001", states[0], {"epoch": 14})


def test_the_readme_starts_with_the_two_commands_of_a_fresh_machine():
    """What the project is in a few lines, then ``make run`` and ``make test`` (both Makefile
    targets), then ``pip install -e .`` for library users; the guide stays a guide."""
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert lines[0] == "# glucorl"
    first = re.search(r"^```bash\n(.*?)^```$", text, flags=re.S | re.M)
    assert first.group(1) == "make run\nmake test\n"
    intro = text[len(lines[0]) : first.start()].strip()
    assert 0 < len(intro.splitlines()) <= 3 and "```" not in intro
    second = re.findall(r"^```bash\n(.*?)^```$", text, flags=re.S | re.M)[1]
    assert second == "pip install -e .\n"
    targets = re.findall(r"^([a-z-]+):", (ROOT / "Makefile").read_text(), flags=re.M)
    assert {"run", "test"} <= set(targets)
    assert len(lines) <= 220, "the README is the guide (and the PyPI page): details go to docs/"


def test_the_readme_quickstart_runs_and_its_command_line_gives_the_same_table(tmp_path, monkeypatch, capsys):
    import json
    import shlex

    from conftest import run_main

    code = blocks("../README.md")["Python quickstart"]
    assert len(code) == 4
    path = Path("runs/main/adult001/restart_0/checkpoints/epoch_0014.pt")
    _fresh_checkpoint(tmp_path / path)
    (tmp_path / "runs/main/adult001/selection.json").write_text(json.dumps({"checkpoint": str(path)}))
    ns = run_blocks(code, tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert re.match(r"BG \d+ mg/dL, reward -?\d+\.\d\d\n", out), out
    assert "torch.Size([3, 12, 1])" in out
    assert "| basal+correction |" in out and "| PID |" in out and "| BB |" in out
    assert "rl-scratch adult#001 (2, 48)" in out and "| RL-Scratch |" in out
    assert ns["policy"].patient == "adult#001"
    mine = json.loads((tmp_path / "runs/my-controller/summary.json").read_text())
    # the command line beside it, on the class as a file: the same numbers
    (tmp_path / "my_controllers.py").write_text(code[2].split("\nev = ")[0])
    (line,) = [c.strip() for c in blocks("../README.md", "bash")["Python quickstart"]]
    argv = shlex.split(line)
    assert argv[:2] == ["python", "launch.py"]
    rc, _, err = run_main(argv[2:] + ["--quiet"], capsys)
    assert rc == 0, err
    cli = json.loads((tmp_path / "runs/my-controller/summary.json").read_text())
    assert cli["methods"] == mine["methods"]


def _guide_pages() -> list[Path]:
    """The README, the docs' pages and the hand-written pages of docs/results (a result
    folder's generated job reports name figures that were not committed with them)."""
    return [
        ROOT / "README.md",
        *sorted(DOCS.glob("*.md")),
        *sorted((DOCS / "results").rglob("README.md")),
        DOCS / "results/history.md",
    ]


def test_every_relative_link_of_the_guide_and_the_docs_leads_to_a_file_of_the_repository():
    bad = []
    for page in _guide_pages():
        text = re.sub(r"^```.*?^```$", "", page.read_text(), flags=re.S | re.M)
        for target in re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            dest = (page.parent / target.split("#")[0]).resolve()
            if not dest.exists() or ROOT not in dest.parents:
                bad.append(f"{page.relative_to(ROOT)}: {target}")
    assert bad == []


def test_the_docs_index_names_every_page():
    index = (DOCS / "README.md").read_text()
    linked = set(re.findall(r"\]\(([^)#]+\.md)\)", index))
    pages = {p.name for p in DOCS.glob("*.md")} - {"README.md"}
    assert pages - linked == set()
    assert "results/history.md" in linked


def test_the_protocol_holds_every_section_the_code_cites():
    """docs/protocol.md keeps its nine numbered sections, and every "protocol §N" of the
    repository (code, --help, tests, docs) names one of them."""
    protocol = (DOCS / "protocol.md").read_text()
    titles = re.findall(r"^## (\d+)\. (.+)$", protocol, flags=re.M)
    assert [int(n) for n, _ in titles] == list(range(1, 10))
    assert [t.split(" (")[0] for _, t in titles] == [
        "The job",
        "Simulator",
        "Environment of the paper",
        "Meal schedule",
        "Baselines",
        "RL agents",
        "Evaluation",
        "Distributed shape",
        "Data",
    ]
    files = subprocess.run(
        ["git", "ls-files", "*.py", "*.md"], cwd=ROOT, capture_output=True, text=True
    ).stdout.split()
    if not files:
        pytest.skip("not a git checkout")
    cited = set()
    for name in files:
        cited |= {int(n) for n in re.findall(r"protocol §(\d+)", (ROOT / name).read_text())}
    assert cited and cited <= set(range(1, 10))
