"""Driving benchmark: rendering, planning, and full supervisor rollouts.

    python benchmarks/bench_driving.py [--episodes 100]

Prints, on one core (torch and BLAS threads are not involved):
  * env steps per second with 300 x 300 grayscale rendering (random steering);
  * planner milliseconds per decision;
  * wall time of one full 100-step planner rollout with rendering (the paper: 5 s);
  * the planner's mean steps before a crash over ``--episodes`` seeded episodes
    (the paper's supervisor: about 70 of 100).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from dartil.envs.driving import DrivingEnv, PlannerSupervisor
from dartil.machine import summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured

    env = DrivingEnv()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < 2.0:
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        steps += 1
        if terminated or truncated:
            env.reset(seed=steps)
    print(f"env steps/s with 300 x 300 rendering: {steps / (time.perf_counter() - start):,.0f}")

    planner = PlannerSupervisor()
    decisions, rollout_seconds, survived = [], [], []
    for seed in range(args.episodes):
        env.reset(seed=seed)
        start, total = time.perf_counter(), 0.0
        while True:
            tick = time.perf_counter()
            action = planner.act(None, [env])[0]
            decisions.append(time.perf_counter() - tick)
            _, reward, terminated, truncated, _ = env.step(int(action))
            total += reward
            if terminated or truncated:
                break
        if total == env.horizon:
            rollout_seconds.append(time.perf_counter() - start)
        survived.append(total)
    print(f"planner decision: {1000 * statistics.median(decisions):.2f} ms (median)")
    print(
        f"full 100-step planner rollout with rendering: "
        f"{statistics.median(rollout_seconds):.3f} s (median of {len(rollout_seconds)})"
    )
    print(
        f"planner steps before a crash over {args.episodes} episodes: mean "
        f"{np.mean(survived):.1f} of 100, {np.mean(np.array(survived) == 100):.0%} never crash"
    )


if __name__ == "__main__":
    main()
