"""The computation claim: DAgger's compute over DART's on a MuJoCo task, each fitted only
where it needs a learner (``evaluate_at``: the last iteration only).

    python benchmarks/bench_scaling.py [--task Hopper-v5] [--trials 3]
        [--schedule published|humanoid] [--backend serial|processes] [--workers 2]

The published schedule: 20 demonstrations, one an iteration, every 10th step kept, DART's
Sigma set before iterations 1 and 7 (``test.sh`` at 0e527fa); the Humanoid one: 200
demonstrations, DART's updates at 60, 75, ..., 195. Each run is evaluated once, at its
end; its compute is its seconds less that evaluation (``IterationTimes.compute``):
collection (the expert's labels included) and the fits its method needs (DART: 3 at the
published schedule; DAgger: one per iteration, since its learner acts in the next; BC:
1), and DART's estimates. Prints, after the machine's line, each method's mean compute
per trial, with s.e., and where it went (collection, of it the labelling calls, fitting,
estimation), then DAgger's over DART's. Timings compare only within one run on one
machine.
"""

from __future__ import annotations

import argparse
import statistics
from functools import partial

from dartil.experiments.specs import figure_spec
from dartil.learners import named_learner
from dartil.machine import summary

SCHEDULES = {
    "published": (19, [1, 7]),
    "humanoid": (199, list(range(60, 200, 15))),
}


def _trial(task: str, label: str, seed: int, schedule: str, backend):
    """One trial's :class:`dartil.tracking.IterationTimes` (its one record's: every
    iteration's seconds add up in it)."""
    import dartil
    from dartil.envs.mujoco import make_mujoco
    from dartil.experts import load_expert
    from dartil.methods import make_method

    iterations, updates = SCHEDULES[schedule]
    spec = figure_spec("mujoco", "paper", "authors", tasks=(task,))
    (panel,) = spec.panels
    line = next(m for m in panel.methods if m.label == label)
    params = dict(line.params)
    if "updates" in params:
        params["updates"] = updates
    if "actor_updates" in params:
        params["actor_updates"] = updates
    seen = []
    dartil.train(
        partial(make_mujoco, task),
        load_expert(task),
        named_learner(panel.learner, **panel.learner_options),
        make_method(line.method, **params),
        iterations=iterations,
        batch_size=1,
        eval_rollouts=spec.eval_rollouts,
        seed=seed,
        subsample=panel.subsample,
        raw_actions=True,
        evaluate_at=[iterations],
        backend=backend,
        callbacks=[lambda record, times: seen.append(times)],
    )
    (times,) = seen
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--schedule", choices=sorted(SCHEDULES), default="published")
    parser.add_argument("--backend", default="serial")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    from dartil.backends import BackendConfig

    backend = BackendConfig(args.backend, args.workers)
    print(f"machine: {summary()}")
    print(f"{args.task}, the {args.schedule} schedule, {args.trials} trials, {args.backend}")
    _trial(args.task, "BC", 0, "published", backend)  # warm-up: imports, the first fit
    seconds = {}
    for label in ("BC", "DAgger", "DART"):
        trials = [
            _trial(args.task, label, seed, args.schedule, backend) for seed in range(args.trials)
        ]
        times = [t.compute for t in trials]
        seconds[label] = times
        sem = statistics.stdev(times) / len(times) ** 0.5 if len(times) > 1 else 0.0
        parts = {
            name: statistics.mean(getattr(t, name) for t in trials)
            for name in ("collect", "label", "fit", "estimate", "evaluate")
        }
        print(
            f"{label}: compute {statistics.mean(times):.2f} +- {sem:.2f} s a trial "
            f"(collect {parts['collect']:.2f}, of it labels {parts['label']:.2f}; fit "
            f"{parts['fit']:.2f}; estimate {parts['estimate']:.2f}; evaluation "
            f"{parts['evaluate']:.2f} apart)",
            flush=True,
        )
    ratios = [a / b for a, b in zip(seconds["DAgger"], seconds["DART"], strict=True)]
    sem = statistics.stdev(ratios) / len(ratios) ** 0.5 if len(ratios) > 1 else 0.0
    print(f"DAgger's compute over DART's: {statistics.mean(ratios):.2f} +- {sem:.2f}")


if __name__ == "__main__":
    main()
