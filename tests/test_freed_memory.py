"""dartil.freed_memory: freed memory kept for reuse, the same fits, far fewer page faults."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

# Three fits of the paper's CNN at 300 x 300, each in a fresh process, by the benchmark
# that prints their page faults (a figure the machine's load changes: not asserted here).
_BENCHMARK = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_freed_memory.py"


def _fit(mallopt: str) -> dict:
    env = {**os.environ, "DARTIL_MALLOPT": mallopt}
    out = subprocess.run(
        [sys.executable, str(_BENCHMARK), "--one", mallopt],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)
def test_kept_memory_gives_the_same_fit():
    """Kept freed memory changes where tensors live, never what they hold: the weights
    and predictions are bit-identical. (The page faults it saves are measured by
    benchmarks/bench_freed_memory.py and docs/performance.md: a machine under load faults
    differently, so no test asserts them.)"""
    default, kept = _fit("0"), _fit("1")
    assert (default["kept"], kept["kept"]) == (False, True)
    assert kept["sha"] == default["sha"]  # bit-identical weights and predictions
