"""What filming the learner costs a run: ``train`` with and without a rollout video at
every iteration (:class:`dartil.tracking.RolloutVideo`, ``dartil train --video-every 1``).

    python benchmarks/bench_videos.py [--repeats 3]

The driving simulator at the paper's 300 x 300 render (behaviour cloning of the planner,
4 iterations of one demonstration, a logistic regression on 24 x 24 views, one
evaluation rollout), in one process, interleaved: the seconds of each run, and of each
filmed iteration's rollout in the driver (the encoding runs in a background thread; the
run waits for it only at its end). Prints the machine first.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import tempfile
import time


def _runs(repeats: int) -> None:
    import gymnasium as gym
    import numpy as np
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import FunctionTransformer

    import dartil
    from dartil.machine import summary
    from dartil.supervisors import make_supervisor
    from dartil.tracking import RolloutVideo

    print(summary())
    make = functools.partial(gym.make, "dartil/Driving-v0", image_size=24)
    rendered = functools.partial(make, render_mode="rgb_array")
    supervisor = make_supervisor("planner", make)

    def flat(x):
        return np.asarray(x, float).reshape(len(x), -1)

    def once(video: bool) -> tuple[float, float]:
        learner = make_pipeline(FunctionTransformer(flat), LogisticRegression(max_iter=200))
        with tempfile.TemporaryDirectory() as directory:
            callbacks = [RolloutVideo(rendered, 1, directory, iterations=4)] if video else []
            started = time.perf_counter()
            dartil.train(make, supervisor, learner, dartil.BehaviorCloning(), iterations=4,
                         batch_size=1, eval_rollouts=1, seed=0, callbacks=callbacks)  # fmt: skip
            return time.perf_counter() - started, len(callbacks and callbacks[0].written)

    timings = {False: [], True: []}
    for _ in range(repeats):
        for video in (False, True):
            seconds, written = once(video)
            timings[video].append(seconds)
            assert written == (5 if video else 0)
    plain, filmed = (statistics.median(timings[v]) for v in (False, True))
    print(f"without videos: median {plain:.2f} s ({', '.join(f'{t:.2f}' for t in timings[False])})")
    print(f"with a video every iteration: median {filmed:.2f} s "
          f"({', '.join(f'{t:.2f}' for t in timings[True])})")  # fmt: skip
    print(f"5 videos cost {filmed - plain:.2f} s: {(filmed - plain) / 5:.2f} s a video, "
          f"{filmed / plain:.2f}x the run")  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    _runs(parser.parse_args().repeats)
