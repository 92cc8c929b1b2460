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
