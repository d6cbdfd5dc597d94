"""Fig. 4 at paper scale: the cost of one iteration, and the peak memory of a trial.

    python benchmarks/bench_fig4.py [--frames 40000] [--skip-memory]
                                    [--convolution direct|space-to-depth]

Part 1, the costs of the paper's protocol (300 x 300 images, M = 100), measured:
  * collecting one batch of M = 100 planner rollouts, frames written to disk;
  * the CNN's training throughput (frames per second, one epoch over that batch);
  * 20 evaluation rollouts of the fitted CNN;
and extrapolated to one trial (five methods, N = 4, 10 epochs per fit) and to 20 trials.

Part 2, memory: in a fresh process, one real batch of M = 100 rollouts is collected to an
on-disk dataset, which is then grown to ``--frames`` frames (the aggregate of DAgger's
last iteration, 3.6 GB at 40,000) by writing copies of that batch, and the CNN is fitted
for one epoch over all of it, streaming minibatches. The process's peak resident memory
(ru_maxrss) is printed, against the goal of 1.5 GB plus one iteration's frames.
"""

from __future__ import annotations

import argparse
import functools
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym

import dartil  # noqa: F401 - registers the envs
from dartil.data import Dataset
from dartil.envs.driving import PlannerSupervisor
from dartil.learners import CNNClassifier
from dartil.machine import summary
from dartil.methods import Behavior
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds

MAKE = functools.partial(gym.make, "dartil/Driving-v0")  # 300 x 300, the paper's images
M, N, EPOCHS, EVAL, TRIALS, C = 100, 4, 10, 20, 20, 10


def _batch(count: int, iteration: int, learner=None, record: bool = True):
    envs = [MAKE() for _ in range(count)]
    behavior = Behavior() if learner is None else Behavior(beta=0.0)
    purpose = Purpose.TRAIN if learner is None else Purpose.EVALUATE
    seeds = episode_seeds(0, iteration, purpose, count)
    request = RolloutRequest(seeds, behavior, 100, 5, learner=learner, record=record)
    return collect(envs, PlannerSupervisor(), request)


def costs(convolution: str = "direct") -> dict:
    with tempfile.TemporaryDirectory() as directory:
        start = time.perf_counter()
        data = Dataset(directory)
        data.add(_batch(M, 1), 1)
        collect_s = time.perf_counter() - start
        frames = len(data)
        start = time.perf_counter()
        model = CNNClassifier(epochs=1, random_state=0, convolution=convolution)
        model.fit(data.observations, data.labels)
        fit_s = time.perf_counter() - start
        start = time.perf_counter()
        evaluation = _batch(EVAL, 1, learner=model, record=False)
        eval_s = time.perf_counter() - start
    per_frame = fit_s / frames
    steps_per_rollout = frames / M
    # Per method and trial: N + 1 fits on aggregates of (1 + n M) rollouts, 10 epochs each.
    fitted_frames = sum((1 + n * M) * steps_per_rollout for n in range(N + 1)) * EPOCHS
    rollouts = 1 + N * M
    per_method = (
        fitted_frames * per_frame
        + rollouts * collect_s / M
        + (N + 1) * eval_s
        + N * C * eval_s / EVAL
    )
    return {
        "frames_per_batch": frames,
        "collect_batch_s": collect_s,
        "cnn_frames_per_s": frames / fit_s,
        "eval_20_s": eval_s,
        "eval_mean_steps": float(evaluation.lengths.mean()),
        "trial_h": 5 * per_method / 3600,
        "paper_h": TRIALS * 5 * per_method / 3600,
    }


def memory(target_frames: int, convolution: str = "direct") -> dict:
    """Run in a fresh process: collect, grow the on-disk aggregate, fit one epoch."""
    with tempfile.TemporaryDirectory() as directory:
        start = time.perf_counter()
        data = Dataset(directory)
        batch = _batch(M, 1)
        iteration_mb = batch.observations.nbytes / 2**20
        while len(data) < target_frames:
            data.add(batch, 1)
        del batch
        model = CNNClassifier(epochs=1, random_state=0, convolution=convolution)
        model.fit(data.observations, data.labels)
        on_disk = sum(p.stat().st_size for p in Path(directory).glob("*.npy")) / 2**30
        return {
            "frames": len(data),
            "on_disk_gb": on_disk,
            "iteration_frames_mb": iteration_mb,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "wall_s": time.perf_counter() - start,
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40_000)
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument(
        "--convolution",
        default="direct",
        choices=("direct", "space-to-depth"),
        help="the CNN's convolution (CNNClassifier(convolution=...)); default direct",
    )
    parser.add_argument("--memory-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured
    if args.memory_only:
        print(json.dumps(memory(args.frames, args.convolution)))
        return
    measured = costs(args.convolution)
    print(f"the CNN's convolution: {args.convolution}")
    print(
        f"one batch of M = {M} planner rollouts at 300 x 300, to disk: "
        f"{measured['collect_batch_s']:.1f} s ({measured['frames_per_batch']} frames)"
    )
    print(f"CNN training at 300 x 300: {measured['cnn_frames_per_s']:.0f} frames/s")
    print(
        f"20 evaluation rollouts of the CNN: {measured['eval_20_s']:.1f} s "
        f"(mean {measured['eval_mean_steps']:.1f} steps)"
    )
    print(
        f"extrapolated: one trial (5 methods) {measured['trial_h']:.1f} h, "
        f"20 trials {measured['paper_h']:.0f} h on this machine"
    )
    if args.skip_memory:
        return
    out = subprocess.run(
        [
            *(sys.executable, __file__, "--memory-only", "--frames", str(args.frames)),
            *("--convolution", args.convolution),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    goal = 1536 + result["iteration_frames_mb"]
    print(
        f"memory: {result['frames']} frames aggregated on disk ({result['on_disk_gb']:.1f} GB), "
        f"one CNN epoch over them in {result['wall_s']:.0f} s: peak RSS "
        f"{result['peak_rss_mb']:.0f} MB (goal: 1536 MB + one iteration's frames, "
        f"{result['iteration_frames_mb']:.0f} MB = {goal:.0f} MB)"
    )


if __name__ == "__main__":
    main()
