"""The computation claim: DAgger's compute over DART's on a MuJoCo task, each fitted only
where it needs a learner (``evaluate_at``: the last iteration only).

    python benchmarks/bench_scaling.py [--task Hopper-v5] [--trials 3]
        [--schedule published|humanoid|once] [--methods DAgger,DART]
        [--backend serial|processes|ray] [--workers 2] [--address auto] [--scaling]

``--task driving``: the driving sim at the paper's M = 100 and N = 4, the planner
labelling (Fig. 4's quick spec otherwise: the CNN on 64 x 64 images; DART's eps
estimated after every iteration from C = 10 extra rollouts), BC as "Supervised".
``--schedule once`` sets DART's noise once, before iteration 1, from the learner fitted
after iteration 0, and keeps it (the published MuJoCo schedule's shape, with one update):
DART then fits twice, after iteration 0 and at the end, wherever it runs.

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

``--scaling`` measures DART alone (or ``--methods``), serially and on ``--backend`` with
1 and with ``--workers`` workers (2 by default), in turns, and prints each one's compute
and collection against the ideal: the serial time over the workers (1.00 is the ideal). In
the same turns it measures the machine's ceiling for that many workers on this task (as
``bench_backends.py`` does on the driving sim): the expert's ``--ceiling-episodes``
rollouts collected by one plain process alone, then dealt to the workers' number of
plain processes at once, nothing sent back; the first's seconds over the busiest one's
are what that many processes give here before any transfer (a measurement, not a bound:
it has come out above the worker count). Timings compare only within one run on one
machine.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from functools import partial

from dartil.experiments.specs import figure_spec
from dartil.learners import named_learner
from dartil.machine import summary

#: A schedule's (the last iteration, DART's noise updates); None: the panel's own. On the
#: driving sim "published" is Fig. 4's own protocol (eps after every iteration).
SCHEDULES = {
    "published": (19, [1, 7]),
    "humanoid": (199, list(range(60, 200, 15))),
    "once": (None, [1]),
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
    """The panel's line ``label`` as a method, at ``schedule`` and its N."""
    from dartil.methods import make_method

    line = next(m for m in setting.panel.methods if m.label == label)
    iterations, updates = SCHEDULES[schedule]
    params = dict(line.params)
    if setting.task == DRIVING:  # Fig. 4's own protocol, or DART's noise set "once"
        if schedule == "once" and line.method == "dart":
            params["updates"] = updates
        return make_method(line.method, **params), setting.panel.iterations
    if "updates" in params:
        params["updates"] = updates
    if "actor_updates" in params:
        params["actor_updates"] = updates
    return make_method(line.method, **params), iterations or setting.panel.iterations


def _trial(setting: _Setting, label: str, seed: int, schedule: str, backend):
    """One trial's :class:`dartil.tracking.IterationTimes` (its one record's: every
    iteration's seconds add up in it) and its record (what the compute bought)."""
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
        callbacks=[lambda record, times: seen.append((times, record))],
    )
    (found,) = seen
    return found


def _compare(setting: _Setting, args, reuse) -> None:
    """DAgger's compute over DART's (and BC's beside them unless ``args.methods`` leaves
    it out), ``args.trials`` trials each."""
    seconds = {}
    for label in args.methods:
        found = [
            _trial(setting, label, seed, args.schedule, reuse.backend(setting))
            for seed in range(args.trials)
        ]
        trials, records = [t for t, _ in found], [r for _, r in found]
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
            f"{parts['evaluate']:.2f} apart); at its end "
            f"{_mean_se([r.normalized_reward for r in records])} of the supervisor's reward, "
            f"{statistics.mean(r.samples for r in records):,.0f} labelled steps; its last "
            f"iteration's noise: eps {statistics.mean(r.epsilon for r in records):.3f}, "
            f"tr Sigma {statistics.mean(r.noise_trace for r in records):.3g}",
            flush=True,
        )
    if not {"DAgger", "DART"} <= seconds.keys():
        return
    ratios = [a / b for a, b in zip(seconds["DAgger"], seconds["DART"], strict=True)]
    print(f"DAgger's compute over DART's: {_mean_se(ratios)}")


_WORKER = None  # in each process of the ceiling's pool


def _start_worker(make_env, supervisor, episodes: int) -> None:
    """A ceiling's process: its worker, with the envs of ``episodes`` rollouts built
    before anything is timed."""
    from dartil.backends.base import Worker
    from dartil.freed_memory import keep_freed_memory

    global _WORKER
    keep_freed_memory()  # (as dartil's own workers do: the ceiling is theirs, less sending)
    _WORKER = Worker(make_env, supervisor)
    _WORKER.envs = [make_env() for _ in range(episodes)]


def _busy_seconds(request) -> tuple[int, float]:
    """Collect ``request`` here: (this pid, the seconds it took)."""
    start = time.perf_counter()
    _WORKER.collect(request)
    return os.getpid(), time.perf_counter() - start


class _Ceiling:
    """What ``workers`` plain processes give on this task: the expert's ``episodes``
    rollouts collected by one of them alone, then dealt to all at once (nothing sent
    back); the first's seconds over the busiest process's."""

    def __init__(self, setting: _Setting, workers: int, episodes: int) -> None:
        from dartil.envs.probe import horizon_of
        from dartil.interrupts import forkserver

        self.workers, self.episodes = workers, episodes
        env = setting.make_env()  # (the rollouts' action space and horizon, read once)
        self.space, self.horizon = env.action_space, horizon_of(env)
        env.close()
        self.raw_actions = setting.panel.raw_actions
        self.pool = ProcessPoolExecutor(
            workers,
            mp_context=forkserver(),
            initializer=_start_worker,
            initargs=(setting.make_env, setting.supervisor, episodes),
        )

    def __enter__(self) -> _Ceiling:
        return self

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(cancel_futures=True)

    def measure(self, seed: int) -> float:
        from dartil.methods import Behavior
        from dartil.rollout import Purpose, RolloutRequest, episode_seeds

        seeds = episode_seeds(seed, 0, Purpose.TRAIN, self.episodes)
        request = RolloutRequest(
            seeds, Behavior(), self.horizon, self.space, raw_actions=self.raw_actions
        )
        ((_, alone),) = self.pool.map(_busy_seconds, [request])
        busy: dict[int, float] = {}
        for pid, seconds in self.pool.map(_busy_seconds, request.split(self.workers)):
            busy[pid] = busy.get(pid, 0.0) + seconds
        if len(busy) < self.workers:  # (one process took two shares: not a ceiling)
            return math.nan
        return alone / max(busy.values())


def _scaling(setting: _Setting, args) -> None:
    """Each of ``args.methods``' compute and collection serially and on ``args.backend``
    with 1 and ``args.workers`` workers, trial by trial in turns, against the ideal; and
    the machine's ceiling in the same turns."""
    from dartil.backends import BackendConfig, BackendReuse

    workers = args.workers or 2
    ways = {
        "serial": BackendConfig(),
        f"{args.backend}, 1 worker": BackendConfig(args.backend, 1, args.address),
        f"{args.backend}, {workers} workers": BackendConfig(args.backend, workers, args.address),
    }
    found = {(label, name): [] for label in args.methods for name in ways}
    ceilings = []
    with ExitStack() as pools:  # (closed at the end, or aborted on an error)
        reuses = {name: pools.enter_context(BackendReuse(way)) for name, way in ways.items()}
        ceiling = pools.enter_context(_Ceiling(setting, workers, args.ceiling_episodes))
        for reuse in reuses.values():  # warm-up: each pool started, its imports done
            _trial(setting, args.methods[0], 0, "published", reuse.backend(setting))
        ceiling.measure(0)  # (its processes started, their first calls made)
        for seed in range(args.trials):
            for (label, name), trials in found.items():
                backend = reuses[name].backend(setting)
                trials.append(_trial(setting, label, seed, args.schedule, backend)[0])
            ceilings.append(ceiling.measure(1 + seed))
    for (label, name), trials in found.items():
        serial = found[label, "serial"]
        n = ways[name].workers or 1
        compute = [t.compute for t in trials]
        collect = [t.collect for t in trials]
        ideal = [s.compute / n / c for s, c in zip(serial, compute, strict=True)]
        ideal_collect = [s.collect / n / c for s, c in zip(serial, collect, strict=True)]
        print(
            f"{label}, {name}: compute {_mean_se(compute)} s a trial, of the ideal "
            f"{_mean_se(ideal)}; collection {_mean_se(collect)} s, of the ideal "
            f"{_mean_se(ideal_collect)}",
            flush=True,
        )
    dealt = [c for c in ceilings if not math.isnan(c)]  # (NaN: a process took two shares)
    print(
        f"the ceiling, {workers} plain processes, {args.ceiling_episodes} of the expert's "
        f"rollouts dealt to them, nothing sent: {_mean_se(dealt) if dealt else 'n/a'}x one "
        f"process alone ({len(dealt)} of {len(ceilings)} turns dealt a share to each)"
    )


def _labels(setting: _Setting, methods: str | None, default=None) -> list[str]:
    """``--methods``' labels, checked against the panel; by default ``default``, or BC's
    line (Supervised on the driving sim), DAgger and DART."""
    known = [m.label for m in setting.panel.methods]
    if methods is None:
        return default or [known[0], "DAgger", "DART"]
    labels = [label.strip() for label in methods.split(",")]
    unknown = [label for label in labels if label not in known]
    if unknown:
        raise SystemExit(f"--methods: {', '.join(unknown)} not among {', '.join(known)}")
    return labels


def _check(parser: argparse.ArgumentParser, args) -> None:
    """The arguments' errors, before any pool starts."""
    if args.task == DRIVING and args.schedule == "humanoid":
        parser.error("--schedule: the driving sim has no 'humanoid' schedule")
    if args.scaling and args.ceiling_episodes < (args.workers or 2):
        parser.error(
            f"--ceiling-episodes: {args.ceiling_episodes}; needs at least one a worker "
            f"({args.workers or 2})"
        )
    if args.trials < 1:
        parser.error(f"--trials: {args.trials}; needs at least 1")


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
    parser.add_argument("--methods", default=None, help="labels, comma-separated")
    parser.add_argument("--scaling", action="store_true", help="1 and 2 workers against serial")
    parser.add_argument("--ceiling-episodes", type=int, default=100, help="(--scaling)")
    args = parser.parse_args()
    _check(parser, args)
    from dartil.backends import BackendConfig, BackendReuse

    print(f"machine: {summary()}")
    print(f"{args.task}, the {args.schedule} schedule, {args.trials} trials, {args.backend}")
    setting = _Setting(args.task)
    args.methods = _labels(setting, args.methods, ["DART"] if args.scaling else None)
    if args.scaling:
        _scaling(setting, args)
        return
    with BackendReuse(BackendConfig(args.backend, args.workers, args.address)) as reuse:
        _trial(setting, args.methods[0], 0, "published", reuse.backend(setting))  # warm-up
        _compare(setting, args, reuse)


if __name__ == "__main__":
    main()
