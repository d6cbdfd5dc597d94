"""dartil.allocator: freed memory kept for reuse, the same fits, far fewer page faults."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

pytest.importorskip("torch")

# Three fits of the paper's CNN at 300 x 300 (its 110 MB activations are what glibc would
# mmap afresh at every step): the weights' hash, and the page faults of the third fit.
_SCRIPT = """
import hashlib, json, resource
import numpy as np, torch
from dartil.allocator import keep_freed_memory
from dartil.learners import CNNClassifier
torch.set_num_threads(1)
rng = np.random.default_rng(0)
frames = rng.integers(0, 256, (128, 300, 300), dtype=np.uint8)
labels = rng.integers(0, 5, 128)
model = CNNClassifier(epochs=1, random_state=3, device="cpu")
model.fit(frames, labels)
model.fit(frames, labels)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
model.fit(frames, labels)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
digest = hashlib.sha256()
for value in model.network_.state_dict().values():
    digest.update(value.numpy().tobytes())
digest.update(model.predict_proba(frames[:8]).tobytes())
print(json.dumps({"kept": keep_freed_memory(), "faults": faults, "sha": digest.hexdigest()}))
"""


def _fit(mallopt: str) -> dict:
    env = {**os.environ, "DARTIL_MALLOPT": mallopt}
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)
def test_kept_memory_gives_the_same_fit_with_a_fraction_of_the_page_faults():
    default, kept = _fit("0"), _fit("1")
    assert (default["kept"], kept["kept"]) == (False, True)
    assert kept["sha"] == default["sha"]  # bit-identical weights and predictions
    # Under glibc's default every step faults its ~300 MB of fresh tensors in again
    # (about 75,000 pages a step, two steps); kept, the third fit reuses the first two's.
    if default["faults"] < 50_000:  # huge pages for every mapping (THP "always"): few
        pytest.skip(f"only {default['faults']} page faults under glibc's default here")
    assert kept["faults"] < default["faults"] / 10
