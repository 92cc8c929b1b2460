import json
from pathlib import Path

import pytest
import torch

# Tests use small tensors: one intra-op thread avoids oversubscribing CI's 2 cores (and the
# simulator kernel's own threads), which made small steps 10-100x slower there.
torch.set_num_threads(1)

FIXTURES = Path(__file__).parent / "fixtures"


#: fixtures whose tests are marked for them (pyproject's markers): a test on the session's Ray
#: starts a cluster (``ray``); the smoke job of tests/test_workers.py trains for ~40 s before its
#: first test (``slow``). Tests that start their own cluster, or take > ~30 s themselves
#: (docs/results/test-suite: pytest's --durations), carry the marks by hand.
MARKS_OF_FIXTURES = {"ray_local": ("ray",), "smoke_cli_job": ("slow",)}


def pytest_collection_modifyitems(config, items):
    for item in items:
        for fixture, marks in MARKS_OF_FIXTURES.items():
            if fixture in getattr(item, "fixturenames", ()):
                for mark in marks:
                    item.add_marker(getattr(pytest.mark, mark))


@pytest.fixture(scope="session")
def fixtures() -> Path:
    return FIXTURES


def run_main(argv, capsys):
    """launch.py's main() in-process: (exit code, stdout, stderr)."""
    from glucorl.cli import main

    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        rc = exc.code
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def assert_one_line_error(rc, err, *needles):
    """A refusal: a non-zero exit and one ``error: ...`` line naming every needle."""
    assert rc not in (0, None), err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], lines[0]
    assert "Traceback" not in err


def load_json(name: str):
    return json.loads((FIXTURES / name).read_text())


@pytest.fixture(scope="session")
def ray_local():
    """A real local Ray of 2 CPUs, shared by the tests that need one (started once)."""
    import os
    import warnings

    import ray

    from workers.job import EMBEDDED_RAY_CONFIG

    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        logging_level="WARNING",
        _system_config=EMBEDDED_RAY_CONFIG,
        runtime_env={
            "env_vars": {
                "PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::UserWarning",
                "RL_LOGGING_LEVEL": "WARNING",
            }
        },
    )
    yield ray
    ray.shutdown()


def free_port() -> int:
    """A TCP port bindable now that no other process of this host is handed (outside the
    kernel's ephemeral range, from a block this process holds: ``tests/ports.py``), never
    the same twice in this process."""
    from ports import free_port as port

    return port()
