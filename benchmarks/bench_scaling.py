"""The computation claim: DAgger's compute over DART's on a MuJoCo task, each fitted only
where it needs a learner (``evaluate_at``: the last iteration only).

    python benchmarks/bench_scaling.py [--task Hopper-v5] [--trials 3]
        [--schedule published|humanoid] [--backend serial|processes|ray] [--workers 2]
        [--address auto] [--scaling]

``--task driving``: the driving sim at the paper's M = 100 and N = 4, the planner
labelling (Fig. 4's quick spec otherwise: the CNN on 64 x 64 images; DART's eps
estimated after every iteration from C = 10 extra rollouts), BC as "Supervised".

The published schedule: 20 demonstrations, one an iteration, every 10th step kept, DART's
Sigma set before iterations 1 and 7 (``test.sh`` at 0e527fa); the Humanoid one: 200
demonstrations, DART's updates at 60, 75, ..., 195. Each run is evaluated once, at its
end; its compute is its seconds less that evaluation (``IterationTimes.compute``):
collection (the expert's labels included) and the fits its method needs (DART: 3 at the
published schedule; DAgger: one per iteration, since its learner acts in the next; BC:
1), and DART's estimates. Prints, after the machine's line, each method's mean compute
per trial, with s.e., and where it went (collection, of it the labelling calls, fitting,
estimation), then DAgger's over DART's. The trials of a backend share one pool
(:class:`dartil.backends.BackendReuse`: its start-up is paid once; Ray's actors are made
per run). ``--address`` joins a running Ray cluster (``--backend ray``).

``--scaling`` measures DART alone, serially and on ``--backend`` with 1 and with
``--workers`` workers (2 by default), in turns, and prints each one's compute and
collection against the ideal: the serial time over the workers (1.00 is the ideal).
Timings compare only within one run on one machine.
"""

from __future__ import annotations

import argparse
import statistics
from contextlib import ExitStack
from functools import partial

from dartil.experiments.specs import figure_spec
from dartil.learners import named_learner
from dartil.machine import summary

SCHEDULES = {
    "published": (19, [1, 7]),
    "humanoid": (199, list(range(60, 200, 15))),
}


#: The driving sim at the paper's M = 100 and N = 4 (Fig. 4's quick spec otherwise: the
#: CNN of 5 epochs on 64 x 64 images of the 30 m view, DART's C = 10 and eps0 = 0.5).
DRIVING = "driving"


class _Setting:
    """A task's env factory and supervisor (the shipped expert, or the driving sim's
    planner), built once: the key its runs share a pool by; and its figure's panel."""

    def __init__(self, task: str) -> None:
        import dataclasses

        from dartil.experiments.domains import DOMAINS

        self.task = task
        if task == DRIVING:
            self.spec = figure_spec("fig4", "quick")
            (panel,) = self.spec.panels
            self.panel = dataclasses.replace(panel, batch_size=100, iterations=4)
            built = DOMAINS["driving"].setting(0, **self.spec.env_options)
            self.make_env, self.supervisor = built.make_env, built.supervisor
            return
        from dartil.envs.mujoco import make_mujoco
        from dartil.experts import load_expert

        self.spec = figure_spec("mujoco", "paper", "authors", tasks=(task,))
        (self.panel,) = self.spec.panels
        self.make_env, self.supervisor = partial(make_mujoco, task), load_expert(task)


def _method(setting: _Setting, label: str, schedule: str):
    """The panel's line ``label`` as a method, at ``schedule`` (MuJoCo's) and its N."""
    from dartil.methods import make_method

    line = next(m for m in setting.panel.methods if m.label == label)
    if setting.task == DRIVING:
        return make_method(line.method, **line.params), setting.panel.iterations
    iterations, updates = SCHEDULES[schedule]
    params = dict(line.params)
    if "updates" in params:
        params["updates"] = updates
    if "actor_updates" in params:
        params["actor_updates"] = updates
    return make_method(line.method, **params), iterations


def _trial(setting: _Setting, label: str, seed: int, schedule: str, backend):
    """One trial's :class:`dartil.tracking.IterationTimes` (its one record's: every
    iteration's seconds add up in it)."""
    import dartil

    panel = setting.panel
    method, iterations = _method(setting, label, schedule)
    seen = []
    dartil.train(
        setting.make_env,
        setting.supervisor,
        named_learner(panel.learner, **panel.learner_options),
        method,
        iterations=iterations,
        batch_size=panel.batch_size,
        eval_rollouts=setting.spec.eval_rollouts,
        seed=seed,
        subsample=panel.subsample,
        raw_actions=panel.raw_actions,
        evaluate_at=[iterations],
        backend=backend,
        callbacks=[lambda record, times: seen.append(times)],
    )
    (times,) = seen
    return times


def _compare(setting: _Setting, args, reuse) -> None:
    """DAgger's compute over DART's (and BC's beside them), ``args.trials`` trials each."""
    seconds = {}
    for label in (setting.panel.methods[0].label, "DAgger", "DART"):
        trials = [
            _trial(setting, label, seed, args.schedule, reuse.backend(setting))
            for seed in range(args.trials)
        ]
        times = [t.compute for t in trials]
        seconds[label] = times
        parts = {
            name: statistics.mean(getattr(t, name) for t in trials)
            for name in ("collect", "label", "fit", "estimate", "evaluate")
        }
        print(
            f"{label}: compute {_mean_se(times)} s a trial "
            f"(collect {parts['collect']:.2f}, of it labels {parts['label']:.2f}; fit "
            f"{parts['fit']:.2f}; estimate {parts['estimate']:.2f}; evaluation "
            f"{parts['evaluate']:.2f} apart)",
            flush=True,
        )
    ratios = [a / b for a, b in zip(seconds["DAgger"], seconds["DART"], strict=True)]
    print(f"DAgger's compute over DART's: {_mean_se(ratios)}")


def _scaling(setting: _Setting, args) -> None:
    """DART's compute and collection serially and on ``args.backend`` with 1 and
    ``args.workers`` workers, trial by trial in turns, against the ideal."""
    from dartil.backends import BackendConfig, BackendReuse

    workers = args.workers or 2
    ways = {
        "serial": BackendConfig(),
        f"{args.backend}, 1 worker": BackendConfig(args.backend, 1, args.address),
        f"{args.backend}, {workers} workers": BackendConfig(args.backend, workers, args.address),
    }
    found = {name: [] for name in ways}
    with ExitStack() as pools:  # (closed at the end, or aborted on an error)
        reuses = {name: pools.enter_context(BackendReuse(way)) for name, way in ways.items()}
        for reuse in reuses.values():  # warm-up: each pool started, its imports done
            _trial(setting, "DART", 0, "published", reuse.backend(setting))
        for seed in range(args.trials):
            for name, reuse in reuses.items():
                found[name].append(
                    _trial(setting, "DART", seed, args.schedule, reuse.backend(setting))
                )
    serial = found["serial"]
    for name, trials in found.items():
        n = ways[name].workers or 1
        compute = [t.compute for t in trials]
        collect = [t.collect for t in trials]
        ideal = [s.compute / n / c for s, c in zip(serial, compute, strict=True)]
        ideal_collect = [s.collect / n / c for s, c in zip(serial, collect, strict=True)]
        print(
            f"DART, {name}: compute {_mean_se(compute)} s a trial, of the ideal "
            f"{_mean_se(ideal)}; collection {_mean_se(collect)} s, of the ideal "
            f"{_mean_se(ideal_collect)}",
            flush=True,
        )


def _mean_se(values) -> str:
    sem = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.2f} +- {sem:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Hopper-v5", help="a MuJoCo task, or driving")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--schedule", choices=sorted(SCHEDULES), default="published")
    parser.add_argument("--backend", default="serial")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--address", default=None, help="a Ray cluster (--backend ray)")
    parser.add_argument("--scaling", action="store_true", help="DART on 1 and 2 workers")
    args = parser.parse_args()
    from dartil.backends import BackendConfig, BackendReuse

    print(f"machine: {summary()}")
    print(f"{args.task}, the {args.schedule} schedule, {args.trials} trials, {args.backend}")
    setting = _Setting(args.task)
    if args.scaling:
        _scaling(setting, args)
        return
    with BackendReuse(BackendConfig(args.backend, args.workers, args.address)) as reuse:
        first = setting.panel.methods[0].label  # (BC's line: Supervised on the driving sim)
        _trial(setting, first, 0, "published", reuse.backend(setting))  # warm-up: imports, a fit
        _compare(setting, args, reuse)


if __name__ == "__main__":
    main()
