"""The page faults that :func:`dartil.freed_memory.keep_freed_memory` saves a CNN fit.

    python benchmarks/bench_freed_memory.py            # both settings, the faults and ratio
    python benchmarks/bench_freed_memory.py --one 1    # one process's JSON (DARTIL_MALLOPT=1)

Three fits of the paper's CNN at 300 x 300 in a fresh process (128 frames, one epoch
each: its 110 MB activations are what glibc would mmap afresh at every step), under
glibc's default (``DARTIL_MALLOPT=0``) and with freed memory kept (``1``): the minor page
faults of the third fit, and a digest of its weights and predictions, which must be the
same under both (tests/test_freed_memory.py checks that; the faults, which the machine's
load changes, are this benchmark's to print).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys


def _three_fits() -> dict:
    import resource

    import numpy as np
    import torch

    from dartil.freed_memory import keep_freed_memory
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
    return {"kept": keep_freed_memory(), "faults": faults, "sha": digest.hexdigest()}


def fit_in_a_process(mallopt: str) -> dict:
    """:func:`_three_fits` in a fresh process with ``DARTIL_MALLOPT=mallopt``."""
    env = {**os.environ, "DARTIL_MALLOPT": mallopt}
    out = subprocess.run(
        [sys.executable, __file__, "--one", mallopt],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", choices=("0", "1"), help="one process's fits, as JSON")
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(_three_fits()))
        return
    from dartil.machine import summary

    print(f"machine: {summary()}")
    default, kept = fit_in_a_process("0"), fit_in_a_process("1")
    print(f"glibc's default: {default['faults']:,} page faults in the third fit")
    print(f"freed memory kept: {kept['faults']:,} ({kept['faults'] / default['faults']:.3f}x)")
    print(f"the same weights and predictions: {kept['sha'] == default['sha']}")


if __name__ == "__main__":
    main()
