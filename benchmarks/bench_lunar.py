"""LunarLander (continuous): supervisor steps per second through dartil's collection.

    python benchmarks/bench_lunar.py [--episodes 40]

Compares, over the same seeded episodes of the heuristic supervisor, on one core:
  * the raw Gymnasium loop: ``heuristic(env, obs)`` then ``env.step`` per step, episode by
    episode;
  * ``dartil.rollout.collect`` with the same supervisor (``HeuristicSupervisor``), the
    episodes in one lockstep batch, labels and observations recorded;
  * the same with Gaussian noise on the supervisor (Sigma = 0.1 I).
Goal: dartil's overhead under 20% of the raw loop's time. The timing is the best of 3.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from gymnasium.envs.box2d.lunar_lander import heuristic

from dartil.envs.lunar import HeuristicSupervisor, make_lunar
from dartil.machine import summary
from dartil.methods import Behavior
from dartil.noise import Gaussian
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds


def raw(envs, seeds) -> tuple[int, float]:
    steps, start = 0, time.perf_counter()
    for env, seed in zip(envs, seeds, strict=True):
        obs, _ = env.reset(seed=int(seed.generate_state(1)[0]))
        for _ in range(1000):
            obs, _, terminated, truncated, _ = env.step(heuristic(env.unwrapped, obs))
            steps += 1
            if terminated or truncated:
                break
    return steps, time.perf_counter() - start


def library(envs, seeds, behavior) -> tuple[int, float]:
    start = time.perf_counter()
    request = RolloutRequest(seeds, behavior, 1000, envs[0].action_space)
    batch = collect(envs, HeuristicSupervisor(), request)
    return int(batch.lengths.sum()), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured
    envs = [make_lunar() for _ in range(args.episodes)]
    seeds = episode_seeds(0, 1, Purpose.TRAIN, args.episodes)
    results = {}
    for name, run in (
        ("raw Gymnasium loop", lambda: raw(envs, seeds)),
        ("dartil collect", lambda: library(envs, seeds, Behavior())),
        (
            "dartil collect, Gaussian noise",
            lambda: library(envs, seeds, Behavior(noise=Gaussian(np.eye(2) * 0.1))),
        ),
    ):
        best = min((run() for _ in range(3)), key=lambda r: r[1])
        results[name] = best
        print(f"{name}: {best[0] / best[1]:,.0f} supervisor steps/s ({best[0]} steps)")
    raw_rate = results["raw Gymnasium loop"][0] / results["raw Gymnasium loop"][1]
    ours = results["dartil collect"][0] / results["dartil collect"][1]
    print(f"dartil's overhead: {100 * (raw_rate / ours - 1):.1f}% of the raw loop's time per step")


if __name__ == "__main__":
    main()
