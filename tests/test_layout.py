"""The layering of the tree: ``glucorl/`` is the library (simulator, agents, protocol, the
job's request and folder), ``workers/`` the Ray layer above it, and the ``glucorl.cli``
package (every module of it) the one part of the library that reaches up into ``workers``
(lazily, inside the commands that need it). The import graph (modules as nodes, every import
an edge, those inside functions too) has no cycle, and every edge goes down or sideways in
:data:`LAYERS`."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _is_module(name: str) -> bool:
    """Whether ``name`` is a module or package of this tree (``glucorl.patients``)."""
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _imports(path: Path) -> set[str]:
    """Every module an ``import`` / ``from … import`` names anywhere in the file (also inside
    functions: a lazy import is an edge of the graph too). ``from glucorl import patients``
    names ``glucorl.patients`` (a module of the tree), not the package ``glucorl`` itself."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = {f"{node.module}.{a.name}" for a in node.names}
            out |= names
            if not all(_is_module(n) for n in names):
                out.add(node.module)
    return out


def _name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules(package: str) -> dict[str, set[str]]:
    return {_name(p): _imports(p) for p in sorted((ROOT / package).rglob("*.py"))}


def _graph() -> dict[str, set[str]]:
    """{module: the modules of the tree it imports} over ``glucorl`` and ``workers``: each
    name an import gives stands for the longest module of the tree it starts with."""
    mods = _modules("glucorl") | _modules("workers")

    def node(name: str) -> str | None:
        while name not in mods:
            if "." not in name:
                return None
            name = name.rsplit(".", 1)[0]
        return name

    return {m: {t for n in names if (t := node(n)) and t != m} for m, names in mods.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


#: the layers, bottom first: a module imports only from its own layer or those below. A name
#: stands for the module and everything under it; the most specific name decides.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    (
        "simulation and utilities",
        (
            "glucorl.simulation",
            "glucorl.validation",
            "glucorl.io",
            "glucorl.seeds",
            "glucorl.metrics",
            "glucorl.loggers",
            "glucorl.actor_counts",
            "glucorl.data",
        ),
    ),
    ("patients, gains, figures", ("glucorl.patients", "glucorl.gains", "glucorl.figures")),
    (
        "controllers, protocol, envs",
        (
            "glucorl.controllers",
            "glucorl.evaluation",
            "glucorl.safety",
            "glucorl.envs",
            "glucorl.gym_env",
            "glucorl.gym_vector",
            "glucorl.tuning",
            "glucorl.cohort",
        ),
    ),
    ("agents", ("glucorl.agents", "glucorl.policy", "glucorl.user_controller")),
    (
        "experiments, jobs, report",
        (
            "glucorl.experiments",
            "glucorl.jobs",
            "glucorl.report",
            "glucorl.calibration",
            "glucorl.claims",
            "glucorl.curves",
        ),
    ),
    ("workers (Ray)", ("workers",)),
    ("command line and the package's API", ("glucorl.cli", "glucorl")),
]


def _layer(module: str) -> int:
    best = max(
        (
            (len(n), i)
            for i, (_, names) in enumerate(LAYERS)
            for n in names
            if module == n or module.startswith(n + ".")
        ),
        default=None,
    )
    if best is None:
        raise AssertionError(f"{module} is in no layer of LAYERS (tests/test_layout.py): add it")
    return best[1]


def _under(names: set[str], top: str) -> list[str]:
    return sorted(n for n in names if n == top or n.startswith(top + "."))


def _in_cli(module: str) -> bool:
    """Whether ``module`` is part of the command line (the ``glucorl.cli`` package)."""
    return module == "glucorl.cli" or module.startswith("glucorl.cli.")


def _top_level_imports(path: Path) -> set[str]:
    """The modules a file imports when it is imported (its module-level statements, not the
    bodies of its functions)."""
    out = set()
    for node in ast.parse(path.read_text(), str(path)).body:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_the_graph_holds_the_modules_it_checks():
    lib, ray_layer = _modules("glucorl"), _modules("workers")
    commands = {
        f"glucorl.cli.{c}"
        for c in ("simulate", "baseline", "run", "train", "paper", "evaluate", "report", "tune", "cohort")
    }
    assert {
        "glucorl.cli",
        "glucorl.cli.args",
        "glucorl.jobs",
        "glucorl.simulation.simulator",
    } | commands <= set(lib)
    assert {"workers.job", "workers.run", "workers.paper"} <= set(ray_layer)
    assert "workers.job" in _under(lib["glucorl.cli.train"], "workers")  # the one edge up


def test_the_import_graph_has_no_cycle():
    """Modules as nodes, every import an edge (inside functions too): no circle, of any length."""
    graph = _graph()
    cycles = _cycles(graph)
    shown = ["; ".join(f"{a} -> {b}" for a in c for b in sorted(graph[a]) if b in c) for c in cycles]
    assert cycles == [], "import cycles: " + " | ".join(shown)


def test_every_import_goes_down_or_sideways_in_the_layers():
    up = sorted(
        f"{a} ({LAYERS[_layer(a)][0]}) imports {b} ({LAYERS[_layer(b)][0]})"
        for a, names in _graph().items()
        for b in names
        if _layer(b) > _layer(a)
    )
    assert up == [], "imports up the layers: " + "; ".join(up)


def test_the_layer_rule_sees_an_edge_up_and_a_cycle():
    """The two checks fail where they should: on a graph with an edge up and a circle."""
    bad = {
        "glucorl.simulation.simulator": {"glucorl.patients"},
        "glucorl.patients": {"glucorl.simulation.simulator"},
    }
    assert _cycles(bad) == [["glucorl.patients", "glucorl.simulation.simulator"]]
    assert _layer("glucorl.patients") > _layer("glucorl.simulation.simulator")
    assert (
        _layer("glucorl.agents.sac")
        == _layer("glucorl.policy")
        < _layer("workers.job")
        < _layer("glucorl.cli")
    )


def test_the_simulator_imports_nothing_of_glucorl_above_it():
    graph = _graph()
    sim = {
        m: sorted(
            b
            for b in graph[m]
            if _layer(b) > 0 or not b.startswith(("glucorl.simulation", "glucorl.validation"))
        )
        for m in graph
        if m.startswith("glucorl.simulation")
    }
    assert {m: v for m, v in sim.items() if v} == {}


def test_workers_never_import_the_command_line():
    bad = {m: [n for n in names if _in_cli(n)] for m, names in _modules("workers").items()}
    assert {m: v for m, v in bad.items() if v} == {}


def test_only_the_command_line_of_the_library_imports_workers():
    up = {m: _under(names, "workers") for m, names in _modules("glucorl").items()}
    assert {m: v for m, v in up.items() if v and not _in_cli(m)} == {}


def test_the_command_line_imports_workers_only_inside_its_commands():
    """No module of ``glucorl.cli`` imports ``workers`` (nor Ray, TorchRL or torch) when it is
    imported: ``--help``, ``simulate`` and ``baseline`` stay free of the training stack."""
    heavy = ("workers", "ray", "torchrl", "torch")
    eager = {
        p.stem: sorted(n for n in _top_level_imports(p) if n.split(".")[0] in heavy)
        for p in sorted((ROOT / "glucorl" / "cli").glob("*.py"))
    }
    assert len(eager) == 11 and {m: v for m, v in eager.items() if v} == {}


def test_the_job_request_and_folder_are_ray_free():
    names = _modules("glucorl")["glucorl.jobs"]
    assert _under(names, "ray") == [] and _under(names, "workers") == []


def _tracked_texts():
    """(name, text) of every tracked text file but this one (binary and data files left out)."""
    import subprocess

    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    if not files:
        pytest.skip("not a git checkout")
    for name in files:
        if name.endswith((".png", ".gz", ".pt", ".csv", ".jpg")) or name == "tests/test_layout.py":
            continue
        try:
            yield name, (ROOT / name).read_text()
        except (UnicodeDecodeError, FileNotFoundError):
            continue


def test_no_tracked_text_file_names_a_path_of_the_machine_it_was_made_on():
    """A reader of the repository has none of the development machine's folders: a committed
    text file says a path relative to the repo (or as a command), never the checkout's parent
    folder."""
    parent = ROOT.parent  # a folder of the machine, unless it is the root or a shared system folder
    if len(parent.parts) < 2 or str(parent) in {"/tmp", "/home", "/root", "/usr", "/opt", "/var", "/srv"}:
        pytest.skip(f"the checkout's parent {parent} is not a folder of one machine")
    needle = str(parent) + "/"
    assert [name for name, text in _tracked_texts() if needle in text] == []


def test_the_repository_points_to_nothing_outside_itself():
    """The protocol is docs/protocol.md: no tracked file names the notes it was written from
    (a SPEC.md or NOTES.md beside the checkout) or a folder next to it (../shared)."""
    needles = ("SPEC.md", "NOTES.md", "../shared")
    bad = [f"{name}: {n}" for name, text in _tracked_texts() for n in needles if n in text]
    assert bad == []


def test_no_library_function_is_named_like_a_test():
    """pytest collects a ``test*`` function (or ``Test*`` class) that a test module imports:
    no function or class of glucorl/ or workers/ is named so."""
    bad = []
    for package in ("glucorl", "workers"):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith("test"):
                    bad.append(f"{path.relative_to(ROOT)}: {node.name}")
                elif isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
                    bad.append(f"{path.relative_to(ROOT)}: {node.name}")
    assert bad == []


def test_the_tree_is_ruff_clean_and_formatted():
    """`make lint`: ruff's lint rules (pyproject.toml) and its formatter hold over the code, the
    tests and the benches (a change that breaks either fails here, not only in review)."""
    import shutil
    import subprocess
    import sys

    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (pip install -e '.[test]')")
    paths = ["glucorl", "workers", "tests", "bench", "launch.py"]
    for args in (["check", "--quiet"], ["format", "--check", "--quiet"]):
        done = subprocess.run([ruff, *args, *paths], cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-1000:]
