"""Core benchmark: Grid-World stepping, value iteration, and one DART run.

    python benchmarks/bench_core.py [--repeats 5]

Prints, each as the median over repeats on this machine:
  * Grid-World env steps per second in lockstep batches of 20 episodes (supervisor acting,
    and a fitted LinearSVC acting, which adds one predict call per time step);
  * value iteration time on the 30 x 30 grid (gamma = 0.99, to tolerance 1e-10);
  * wall time of one dartil.train run with DART, N = 6, M = 20, LinearSVC.
"""

from __future__ import annotations

import argparse
import statistics
import time

from sklearn.svm import LinearSVC

import dartil
from dartil.experiments.domains import DOMAINS
from dartil.learners.tabulated import tabulate
from dartil.methods import Behaviour
from dartil.noise import EpsilonGreedy
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds


def _median_seconds(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    setting = DOMAINS["gridworld"].setting(0)
    make_env, supervisor = setting.make_env, setting.supervisor
    envs = [make_env() for _ in range(20)]
    warm = dartil.train(
        make_env, supervisor, LinearSVC(), dartil.BehaviorCloning(), iterations=1, batch_size=5
    )

    def rollouts(learner, behaviour):
        seeds = episode_seeds(0, 0, Purpose.TRAIN, 20)
        return collect(envs, supervisor, RolloutRequest(seeds, behaviour, 70, 5, learner=learner))

    steps = 20 * 70
    for label, learner, behaviour in (
        ("supervisor acting", None, Behaviour(1.0, EpsilonGreedy(0.5))),
        ("LinearSVC acting", warm.learner, Behaviour(0.0)),
        (
            "LinearSVC acting, tabulated",
            tabulate(warm.learner, envs[0].observation_space),
            Behaviour(0.0),
        ),
    ):
        seconds = _median_seconds(lambda: rollouts(learner, behaviour), args.repeats)  # noqa: B023
        print(f"lockstep batch of 20 episodes, {label}: {steps / seconds:,.0f} env steps/s")

    model = envs[0].unwrapped.tabular_model()
    seconds = _median_seconds(lambda: dartil.TabularSupervisor(model), args.repeats)
    print(f"value iteration, 30 x 30 grid: {seconds * 1000:.0f} ms")

    seconds = _median_seconds(
        lambda: dartil.train(
            make_env, supervisor, LinearSVC(), dartil.DART(0.5), iterations=6, batch_size=20
        ),
        args.repeats,
    )
    print(f"one DART run, N = 6, M = 20, LinearSVC, 20 evaluation rollouts: {seconds:.2f} s")


if __name__ == "__main__":
    main()
