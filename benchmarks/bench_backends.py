"""Collection backends: one DART iteration's collection step on the driving simulator.

    python benchmarks/bench_backends.py [--episodes 20] [--repeats 3]

Collects ``--episodes`` (M = 20) planner-supervised rollouts with 300 x 300 images
recorded (the data a DART iteration aggregates), with each backend at 1 and 2 workers,
and prints the median wall time, the speedup against serial, and the overhead: the part
of the wall time not explained by the serial work divided among the workers,
``1 - (serial / workers) / wall`` (transfers, start of tasks, and load imbalance
together). Each backend's workers are started (and warmed up) before timing.
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import gymnasium as gym

from dartil.backends import make_backend
from dartil.envs.driving import PlannerSupervisor
from dartil.methods import Behaviour
from dartil.rollout import Purpose, episode_seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    make_env = partial(gym.make, "dartil/Driving-v0")
    behaviour = Behaviour(beta=1.0, epsilon=0.5)  # DART's noisy supervisor
    results = {}
    for name, workers in (
        ("serial", 1),
        ("processes", 1),
        ("processes", 2),
        ("ray", 1),
        ("ray", 2),
    ):
        backend = make_backend(name, workers)
        backend.start(make_env, PlannerSupervisor())

        def step(backend=backend, iteration=0):
            return backend.rollouts(
                episode_seeds(0, iteration, Purpose.TRAIN, args.episodes),
                behaviour,
                None,
                record=True,
                horizon=100,
                n_actions=5,
            )

        step()  # warm-up: workers started, envs built
        times = []
        for repeat in range(args.repeats):
            start = time.perf_counter()
            batch = step(iteration=repeat + 1)
            times.append(time.perf_counter() - start)
        backend.close()
        if name == "ray":
            import ray

            ray.shutdown()  # the next Ray starts with its own number of CPUs
        results[name, workers] = statistics.median(times)
        frames = len(batch.labels)
        megabytes = batch.observations.nbytes / 1e6
        serial = results["serial", 1]
        overhead = 1 - (serial / workers) / results[name, workers]
        print(
            f"{name:9s} workers={workers}: {results[name, workers]:.2f} s for {frames} frames "
            f"({megabytes:.0f} MB), speedup {serial / results[name, workers]:.2f}x, "
            f"overhead {max(overhead, 0):.1%}",
            flush=True,
        )


if __name__ == "__main__":
    main()
