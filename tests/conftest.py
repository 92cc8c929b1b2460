import json
from pathlib import Path

import pytest
import torch

# Tests use small tensors: one intra-op thread avoids oversubscribing CI's 2 cores (and the
# simulator kernel's own threads), which made small steps 10-100x slower there.
torch.set_num_threads(1)

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session")
def fixtures() -> Path:
    return FIXTURES


def load_json(name: str):
    return json.loads((FIXTURES / name).read_text())


@pytest.fixture(scope="session")
def ray_local():
    """A real local Ray of 2 CPUs, shared by the tests that need one (started once)."""
    import os
    import warnings

    import ray

    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING",
             runtime_env={"env_vars": {"PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::UserWarning",
                                       "RL_LOGGING_LEVEL": "WARNING"}})
    yield ray
    ray.shutdown()
