"""Collection backends: one DART iteration's collection step on the driving simulator.

    python benchmarks/bench_backends.py [--episodes 20] [--repeats 7]

Collects ``--episodes`` (M = 20) planner-supervised rollouts with 300 x 300 images
recorded (the data a DART iteration aggregates, eps = 0.5) with each backend at 1 and
2 workers. All backends are started and warmed up first, then timed in turns (every
repeat runs each once), so that a change in the shared machine's speed hits them alike.
Prints the median wall time, the speedup against serial, and the overhead: the share of
the wall time not explained by the serial work divided among the workers,
``1 - (serial / workers) / wall`` (transfers, task start-up and load imbalance together).
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import gymnasium as gym

from dartil.backends import make_backend
from dartil.envs.driving import PlannerSupervisor
from dartil.machine import summary
from dartil.methods import Behaviour
from dartil.noise import EpsilonGreedy
from dartil.rollout import Purpose, RolloutRequest, episode_seeds

CONFIGURATIONS = (("serial", 1), ("processes", 1), ("processes", 2), ("ray", 1), ("ray", 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured

    import ray

    # Room for the 1- and the 2-actor backend at once; only one of them runs at a time.
    ray.init(num_cpus=3, include_dashboard=False, log_to_driver=False)
    make_env = partial(gym.make, "dartil/Driving-v0")
    behaviour = Behaviour(beta=1.0, noise=EpsilonGreedy(0.5))  # DART's noisy supervisor
    backends = {}
    for name, workers in CONFIGURATIONS:
        backend = make_backend(name, workers)
        backend.start(make_env, PlannerSupervisor())
        backends[name, workers] = backend

    def step(backend, iteration):
        seeds = episode_seeds(0, iteration, Purpose.TRAIN, args.episodes)
        return backend.rollouts(RolloutRequest(seeds, behaviour, 100, 5, record=True))

    for backend in backends.values():
        step(backend, 0)  # warm-up: workers started, envs built
    times = {key: [] for key in backends}
    for repeat in range(args.repeats):
        for key, backend in backends.items():
            start = time.perf_counter()
            batch = step(backend, 1 + repeat)
            times[key].append(time.perf_counter() - start)
    for backend in backends.values():
        backend.close()
    ray.shutdown()

    serial = statistics.median(times["serial", 1])
    print(
        f"{args.episodes} episodes, the last of {len(batch.labels)} frames "
        f"({batch.observations.nbytes / 1e6:.0f} MB); medians of {args.repeats}"
    )
    for (name, workers), measured in times.items():
        wall = statistics.median(measured)
        overhead = max(0.0, 1 - (serial / workers) / wall)
        print(
            f"{name:9s} workers={workers}: {wall:.3f} s, speedup {serial / wall:.2f}x, "
            f"overhead {overhead:.1%}"
        )


if __name__ == "__main__":
    main()
