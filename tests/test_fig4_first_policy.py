"""benchmarks/fig4_first_policy.py on a committed cell: DAgger's first learner at
300 x 300 under the authors' protocol steers straight everywhere (docs/fig4.md)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"


def test_daggers_first_point_at_300_is_straight_held():
    spec, cells = RESULTS / "fig4-300-authors-spec.json", RESULTS / "fig4-300-authors" / "cells"
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "fig4_first_policy.py"), str(spec), str(cells)],
        capture_output=True, text=True, check=True, timeout=300,
    )  # fmt: skip
    lines = [line for line in done.stdout.splitlines() if "trial 0:" in line]
    assert any("DAgger" in line and "22.85" in line and "action 2 held" in line for line in lines)
    assert "first points are a constant policy's" in done.stdout


def test_it_refuses_an_odd_number_of_paths():
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "fig4_first_policy.py"), "only-one"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 2 and "SPEC TABLE pairs, got 1" in done.stderr
