"""Collection backends: one DART iteration's collection step on the driving simulator.

    python benchmarks/bench_backends.py [--episodes 20] [--repeats 7]

Collects ``--episodes`` (M = 20) planner-supervised rollouts with 300 x 300 images
recorded (the data a DART iteration aggregates, eps = 0.5) with each backend at 1 and
2 workers; at 2 workers both with one equal share each (the default) and with up to 4
chunks a worker of about 0.1 s of work each, which free workers take in turns
(``chunks_per_worker=4``, ``dartil.backends.Pace``). All backends are started and warmed
up first, then timed in turns (every repeat runs each once), so that a change in the
shared machine's speed hits them alike.
Prints the median wall time, the speedup against serial, and the overhead: the share of
the wall time not explained by the serial work divided among the workers,
``1 - (serial / workers) / wall`` (transfers, task start-up and load imbalance together);
for 2 workers also the share of the ceiling (below) reached, ``ceiling / wall``.

And the machine's own ceiling for 2 workers, measured in the same turns: the two equal
shares the backends deal (or 8 smaller chunks, which two processes take in turns) collected
in two plain processes that send nothing back, timed inside them (the busier one's sum).
On a shared virtual machine two busy processes can run well below twice one's speed (the
cores' caches and memory, and the host's other guests, are shared), so a backend is judged
against this ceiling as much as against 2x; the 8-chunk row is the most that dealing
episodes out in turns could add here, before its own cost (each chunk runs its own
lockstep loop, whose per-step work does not shrink with fewer episodes).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial

import gymnasium as gym

from dartil.backends import BackendConfig, make_backend
from dartil.backends.base import Worker
from dartil.envs.driving import PlannerSupervisor
from dartil.freed_memory import keep_freed_memory
from dartil.interrupts import forkserver
from dartil.machine import summary
from dartil.methods import Behavior
from dartil.noise import EpsilonGreedy
from dartil.rollout import Purpose, RolloutRequest, episode_seeds

#: (backend, workers, chunks per worker at most: BackendConfig.chunks_per_worker, whose
#: default 1 deals one equal share to each worker)
CONFIGURATIONS = (
    ("serial", 1, 1),
    ("processes", 1, 1),
    ("processes", 2, 1),
    ("processes", 2, 4),
    ("ray", 1, 1),
    ("ray", 2, 1),
    ("ray", 2, 4),
)

BEHAVIOUR = Behavior(beta=1.0, noise=EpsilonGreedy(0.5))  # DART's noisy supervisor
_WORKER: Worker | None = None  # in each process of the ceiling's pool


def _request(iteration: int, episodes: int) -> RolloutRequest:
    seeds = episode_seeds(0, iteration, Purpose.TRAIN, episodes)
    return RolloutRequest(seeds, BEHAVIOUR, 100, 5, record=True)


def _start_worker() -> None:
    global _WORKER
    keep_freed_memory()  # (as dartil's own workers do: the ceiling is theirs, less sending)
    _WORKER = Worker(partial(gym.make, "dartil/Driving-v0"), PlannerSupervisor())


def _share_seconds(task: tuple[int, int, int, int]) -> tuple[int, float]:
    """Collect chunk ``k`` of ``parts`` of the request: (this pid, the seconds it took)."""
    iteration, episodes, k, parts = task
    share = _request(iteration, episodes).split(parts)[k]
    start = time.perf_counter()
    _WORKER.collect(share)
    return os.getpid(), time.perf_counter() - start


def _ceiling(pool: ProcessPoolExecutor, iteration: int, episodes: int, parts: int) -> float:
    """The busier process's seconds, ``parts`` chunks taken in turns by the two."""
    busy: dict[int, float] = {}
    tasks = [(iteration, episodes, k, parts) for k in range(parts)]
    for pid, seconds in pool.map(_share_seconds, tasks):
        busy[pid] = busy.get(pid, 0.0) + seconds
    return max(busy.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured

    import ray

    # Room for the 1- and both 2-actor backends at once; only one of them runs at a time.
    ray.init(num_cpus=5, include_dashboard=False, log_to_driver=False)
    make_env = partial(gym.make, "dartil/Driving-v0")
    backends = {}
    for name, workers, per_worker in CONFIGURATIONS:
        backend = make_backend(BackendConfig(name, workers, chunks_per_worker=per_worker))
        backend.start(make_env, PlannerSupervisor())
        backends[name, workers, per_worker] = backend

    def step(backend, iteration):
        return backend.rollouts(_request(iteration, args.episodes))

    pool = ProcessPoolExecutor(2, mp_context=forkserver(), initializer=_start_worker)
    _ceiling(pool, 0, args.episodes, 2)
    for backend in backends.values():
        step(backend, 0)  # warm-up: workers started, envs built, the pace measured
    times = {key: [] for key in backends}
    ceiling: dict[int, list[float]] = {2: [], 8: []}  # one share each; 8 chunks in turns
    for repeat in range(args.repeats):
        for key, backend in backends.items():
            start = time.perf_counter()
            batch = step(backend, 1 + repeat)
            times[key].append(time.perf_counter() - start)
        for parts, measured in ceiling.items():
            measured.append(_ceiling(pool, 1 + repeat, args.episodes, parts))
    for backend in backends.values():
        backend.close()
    ray.shutdown()
    pool.shutdown()

    serial = statistics.median(times["serial", 1, 1])
    print(
        f"{args.episodes} episodes, the last of {len(batch.labels)} frames "
        f"({batch.observations.nbytes / 1e6:.0f} MB); medians of {args.repeats}"
    )
    limit = statistics.median(ceiling[2])  # what two processes give here, one share each
    for (name, workers, per_worker), measured in times.items():
        wall = statistics.median(measured)
        overhead = max(0.0, 1 - (serial / workers) / wall)
        share = f", {limit / wall:.0%} of the ceiling" if workers == 2 else ""
        split = "" if workers == 1 else " one share each" if per_worker == 1 else " 4 chunks each"
        print(
            f"{name:9s} workers={workers}{split}: {wall:.3f} s, speedup {serial / wall:.2f}x, "
            f"overhead {overhead:.1%}{share}"
        )
    for parts, measured in ceiling.items():
        wall = statistics.median(measured)
        split = "one share each" if parts == 2 else f"{parts} chunks in turns"
        print(
            f"ceiling, 2 plain processes, {split}, nothing sent: {wall:.3f} s, "
            f"speedup {serial / wall:.2f}x"
        )


if __name__ == "__main__":
    main()
