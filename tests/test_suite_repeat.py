"""bench/suite_repeat.py on a file of four tests (one passes, one fails, one is skipped, one
sleeps), run twice in this checkout: its table counts them, names the failing test, lists
the slow one among the slowest, and its last line tallies the runs."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TESTS = """
import time, pytest

def test_passes():
    pass

def test_fails():
    assert 1 == 2

@pytest.mark.skip(reason="not here")
def test_skipped():
    pass

def test_sleeps():
    time.sleep(0.3)
"""


def test_two_runs_of_a_file_are_tallied(tmp_path):
    target = tmp_path / "test_four.py"
    target.write_text(TESTS)
    out = tmp_path / "results" / "table.md"
    p = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "suite_repeat.py"),
            "--target",
            str(target),
            "--count",
            "2",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 1, p.stderr  # red: a test fails
    assert p.stdout.strip().splitlines()[-1] == "runs=2 green=0"
    md = out.read_text()
    rows = [x for x in md.splitlines() if x.startswith("| 1 ") or x.startswith("| 2 ")]
    assert len(rows) == 2
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[2] == "red (exit 1)" and cells[3:7] == ["2", "1", "1", "0"], row
        assert cells[9].startswith("FAILED ") and cells[9].endswith("test_four.py::test_fails"), row
    assert "test_four.py::test_sleeps` | call |" in md
    assert "python bench/suite_repeat.py --target" in md
    assert (out.parent / "table-run1.log").exists() and (out.parent / "table-run2.log").exists()
