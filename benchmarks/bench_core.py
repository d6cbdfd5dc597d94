"""Core benchmark: Grid-World stepping, value iteration, and one DART run.

    python benchmarks/bench_core.py [--repeats 5]

Prints, each as the median over repeats on this machine:
  * Grid-World env steps per second in lockstep batches of 20 (and 100) episodes:
    supervisor acting, a fitted LinearSVC acting (one predict call per time step) and
    the LinearSVC tabulated (what train does); a call's set-up and its time a step; and
    without the Grid World's batch step;
  * the tabular supervisor's solve on the 30 x 30 grid (policy iteration), and value
    iteration to tolerance 1e-10 (gamma = 0.99);
  * wall time of one dartil.train run with DART, N = 6, M = 20, LinearSVC.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

from sklearn.svm import LinearSVC

import dartil
from dartil import rollout
from dartil.experiments.domains import DOMAINS
from dartil.learners.tabulated import tabulate
from dartil.machine import summary
from dartil.methods import Behavior
from dartil.noise import EpsilonGreedy
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds


def _median_seconds(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


@contextlib.contextmanager
def _one_env_at_a_time():
    """collect without the Grid World's batch step (each env's own step, in turn)."""
    original = rollout.batch_stepper
    rollout.batch_stepper = lambda envs, steps: None
    try:
        yield
    finally:
        rollout.batch_stepper = original


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured

    setting = DOMAINS["gridworld"].setting(0)
    make_env, supervisor = setting.make_env, setting.supervisor
    envs = [make_env() for _ in range(100)]
    warm = dartil.train(
        make_env, supervisor, LinearSVC(), dartil.BehaviorCloning(), iterations=1, batch_size=5
    )

    def rollouts(learner, behavior, episodes=20, horizon=70):
        seeds = episode_seeds(0, 0, Purpose.TRAIN, episodes)
        request = RolloutRequest(seeds, behavior, horizon, 5, learner=learner)
        return collect(envs[:episodes], supervisor, request)

    noisy = Behavior(1.0, EpsilonGreedy(0.5))
    tabulated = tabulate(warm.learner, envs[0].observation_space)
    for label, learner, behavior, episodes in (
        ("supervisor acting", None, noisy, 20),
        ("LinearSVC acting", warm.learner, Behavior(0.0), 20),
        ("LinearSVC acting, tabulated", tabulated, Behavior(0.0), 20),
        ("supervisor acting", None, noisy, 100),
        ("LinearSVC acting, tabulated", tabulated, Behavior(0.0), 100),
    ):
        seconds = _median_seconds(
            lambda: rollouts(learner, behavior, episodes),  # noqa: B023
            args.repeats,
        )
        print(
            f"lockstep batch of {episodes} episodes, {label}: "
            f"{episodes * 70 / seconds:,.0f} env steps/s"
        )
    # A call of one step is its set-up and teardown (the seeding, resets, coin plan):
    # what a batch of 20 pays besides its steps.
    one_step = _median_seconds(lambda: rollouts(None, noisy, horizon=1), args.repeats)
    whole = _median_seconds(lambda: rollouts(None, noisy), args.repeats)
    print(
        f"lockstep batch of 20 episodes, supervisor acting: {one_step * 1000:.2f} ms of "
        f"set-up and teardown a call, then {(whole - one_step) / 69 * 1e6:.0f} us a step"
    )
    with _one_env_at_a_time():
        seconds = _median_seconds(lambda: rollouts(None, noisy), args.repeats)
    print(
        "lockstep batch of 20 episodes, supervisor acting, each env stepped alone: "
        f"{20 * 70 / seconds:,.0f} env steps/s"
    )

    model = envs[0].unwrapped.tabular_model()
    seconds = _median_seconds(lambda: dartil.TabularSupervisor(model), args.repeats)
    print(f"tabular supervisor (policy iteration), 30 x 30 grid: {seconds * 1000:.0f} ms")
    seconds = _median_seconds(
        lambda: dartil.TabularSupervisor(model, tolerance=1e-10), args.repeats
    )
    print(f"value iteration to 1e-10, 30 x 30 grid: {seconds * 1000:.0f} ms")

    seconds = _median_seconds(
        lambda: dartil.train(
            make_env, supervisor, LinearSVC(), dartil.DART(0.5), iterations=6, batch_size=20
        ),
        args.repeats,
    )
    print(f"one DART run, N = 6, M = 20, LinearSVC, 20 evaluation rollouts: {seconds:.2f} s")


if __name__ == "__main__":
    main()
