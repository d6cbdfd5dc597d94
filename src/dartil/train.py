"""``dartil.train``: run a :class:`dartil.run_config.RunConfig` (or the keywords that
make one) through the learning loop (:mod:`dartil.loop`) on a backend, and give its
:class:`dartil.results.Run`, with nothing collected lost where it stops early."""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym

from dartil.backends import Backend, BackendConfig, make_backend
from dartil.checkpoint import Checkpoint
from dartil.data import Dataset
from dartil.envs.probe import RegisteredEnv, horizon_of, make_env_factory, success_rule
from dartil.files import partial_path
from dartil.interrupts import add_note
from dartil.learners import check_learner_fits
from dartil.loop import EnvFacts, Loop
from dartil.methods import Method
from dartil.results import IterationRecord, Run, history_frame
from dartil.run_config import (
    NORMALIZATIONS,
    Budget,
    DataOptions,
    Persistence,
    RunConfig,
)
from dartil.supervisors import Supervisor, unclipped
from dartil.tracking import Callback, ProgressBar

__all__ = [
    "NORMALIZATIONS",
    "Budget",
    "DataOptions",
    "IterationRecord",
    "Persistence",
    "RegisteredEnv",
    "Run",
    "RunConfig",
    "history_frame",
    "horizon_of",
    "make_env_factory",
    "success_rule",
    "train",
]


def train(
    env: RunConfig | str | Callable[[], gym.Env],
    supervisor: Supervisor | Callable | None = None,
    learner: Any = None,
    method: Method | None = None,
    *,
    iterations: int | None = None,
    batch_size: int | None = None,
    eval_rollouts: int = 20,
    seed: int = 0,
    initial_demonstrations: int = 1,
    progress: bool = False,
    backend: str | BackendConfig | Backend = "serial",
    data_dir: str | os.PathLike | None = None,
    clip_supervisor: bool = False,
    tabulate: bool = True,
    initial_data: Dataset | None = None,
    callbacks: Sequence[Callback] = (),
    normalization: str = "auto",
    checkpoint: str | os.PathLike | Checkpoint | None = None,
    save_data: str | os.PathLike | None = None,
    subsample: int | None = None,
    raw_actions: bool = False,
    evaluate_at: Sequence[int] | None = None,
    supervisor_rollouts: int = 0,
) -> Run:
    """Train ``learner`` to imitate ``supervisor`` with ``method``: the run a
    :class:`dartil.run_config.RunConfig` describes (``train(config, callbacks=...)``), or
    one given by these keywords, which make that config.

    Args:
        env: a :class:`dartil.run_config.RunConfig` (then give no other argument but
            ``callbacks``), or a Gymnasium id (e.g. ``"dartil/GridWorld-v0"``) or a
            zero-argument callable making the env (``functools.partial(gym.make, id,
            **kwargs)`` pickles well).
        supervisor: an object with ``act(observations, envs)`` or such a callable (see
            :mod:`dartil.supervisors`); it must be the supervisor *of this env*.
        learner: a scikit-learn style classifier (a regressor for a continuous action
            space); a fresh clone is fit each iteration.
        method: a :class:`dartil.methods.Method` (``BehaviorCloning()``, ``DAgger()``, ...);
            its noise is bound to the env's action space.
        iterations: N, the number of batches after the initial demonstration.
        batch_size: M, the rollouts per batch.
        eval_rollouts: learner rollouts per iteration for the reported reward and J.
        seed: the root seed; every episode's seed derives from it (:mod:`dartil.rollout`).
        initial_demonstrations: the rollouts of iteration 0 (the paper uses 1).
        progress: show a progress bar over the iterations.
        backend: where rollouts run: a name (``"serial"``, ``"processes"``, ``"ray"``), a
            :class:`dartil.backends.BackendConfig` (name, workers, address, chunks per
            worker), or a started or unstarted :class:`dartil.backends.Backend` instance
            (kept open for further runs: the caller closes it); the results are the same
            for each.
        data_dir: keep the aggregate's observations in files there, read back row by row,
            rather than in memory (see :class:`dartil.data.Dataset`); the results are the
            same.
        clip_supervisor: a continuous supervisor's actions outside the action space's
            bounds are clipped (and the clipped action is the label), where by default they
            are refused with an error naming the bound and the episode.
        tabulate: where the observation space is finite and small (the Grid World's),
            ask each fitted learner once for every observation and let the rollouts look
            its actions up (:mod:`dartil.learners.tabulated`): the same results, faster.
        initial_data: a :class:`dartil.data.Dataset` (yours, loaded with
            :meth:`~dartil.data.Dataset.load` or :meth:`~dartil.data.Dataset.from_minari`)
            the aggregate starts with, as iteration -1, beside iteration 0's
            ``initial_demonstrations`` (which may then be 0). Its episodes count as
            demonstrations; its labels are used as they are, once checked against the
            env's action space (and its observations against a Discrete observation
            space, and their shape against any other).
        callbacks: callables ``f(record, times)`` called after every iteration with its
            :class:`IterationRecord` and :class:`dartil.tracking.IterationTimes`, e.g. a
            :class:`dartil.tracking.TensorBoardTracker` (the caller closes trackers). A
            run resumed from a ``checkpoint`` first calls them with each iteration it
            read back, with the times it took (``times.replayed`` True; NaN times from
            a checkpoint that did not keep them). A callback that returns ``False``
            stops the run after that iteration (``Run.stopped``; e.g.
            :class:`dartil.tracking.StopAtReward`); optional ``on_start(start)`` and
            ``on_end(history, stopped)`` methods see the run begin and end
            (:class:`dartil.tracking.Callback`).
        normalization: ``"auto"`` (default): the paper's R / R_sup where the
            supervisor's return R_sup is > 0, else ``"random"``: (R - R_random) /
            (R_sup - R_random), with R_random a uniformly random policy's return estimated
            like R_sup (``eval_rollouts`` rollouts); ``"supervisor"``: R / R_sup always
            (NaN, with a warning, where R_sup <= 0).
        checkpoint: a directory (or a :class:`dartil.checkpoint.Checkpoint`) where the
            loop's state is written after every iteration; called again with it, the run
            goes on from the iteration after the last one written and ends exactly as an
            uninterrupted run would (:mod:`dartil.checkpoint`). It is refused where it
            holds another run's checkpoint (another method, learner, budget or seed),
            and while another process runs with it (:class:`dartil.checkpoint.
            CheckpointInUse`, naming that process: the run holds the checkpoint's lock
            file from start to end).
        save_data: write the aggregate dataset to this file (:meth:`dartil.data.Dataset.
            save`) when the run ends, and also when it stops early (an interrupt or an
            error after the loop began): then it holds the episodes collected so far,
            each with its iteration, and a note on the exception says so (or why the
            write failed). A resumed or rerun command writes the whole one at its end.
        subsample: keep every ``subsample``-th step of each training rollout, from a
            random offset (the CoRL version's MuJoCo protocol: 50 of T = 500, after Ho and
            Ermon); the other steps are held out, for DART's ``estimate_on="held-out"``.
            None (the default): every step is kept.
        raw_actions: the authors' MuJoCo convention, for a continuous action space
            (BerkeleyAutomation/DART 0e527fa: ``supervisor.py:11-14`` labels with the TRPO
            policy's raw mean, ``statistics.py:120-122`` adds the noise to it, MuJoCo's
            ``ctrllimited`` clamps the sum): the label is the supervisor's raw action (its
            ``unclipped()`` where it clips its own, :func:`dartil.supervisors.unclipped`),
            the noise is added to it, and only what reaches the env is clamped to the
            bounds; the learner is fitted to the raw labels, J compares its raw actions
            with them, and its actions are clamped when it acts. The dataset keeps both:
            ``labels`` raw, ``actions`` as executed (clamped). False (the default, dartil
            0.2's convention): labels are in the bounds (refused outside them, or clipped
            with ``clip_supervisor``) and the noisy action is clipped again.
        evaluate_at: the iterations whose learner is evaluated and recorded (N always
            is); None (the default) evaluates every one. Between them a learner is fitted
            only where the method needs one to collect (:meth:`dartil.methods.Method.
            needs_fit_after`: never for BC and fixed noise, at DART's noise updates, every
            iteration for DAgger), so 200 DART demonstrations and one policy cost the fits
            its updates need, not 200. ``run.history`` then holds those records, each with
            the seconds of the iterations since the last.
        supervisor_rollouts: noise-free supervisor rollouts held out once (seeds of their
            own), on which each record's ``supervisor_loss_rate`` is the learner's J / T:
            its loss on the supervisor's distribution, beside ``surrogate_loss_rate`` on
            its own (0, the default: none; the run's key is then as before).

    Returns:
        A :class:`Run` with ``history`` (N + 1 records, or those of ``evaluate_at``), the
        final ``learner`` and ``data``.
    """

    keywords = dict(locals())
    del keywords["env"], keywords["callbacks"]
    if isinstance(env, RunConfig):
        _nothing_beside(keywords)
        config = env
    else:
        config = _config_of(env, keywords)
    return _run(config, callbacks)


#: The keyword form's defaults: what a RunConfig given to :func:`train` must leave alone.
_KEYWORD_DEFAULTS = {
    "supervisor": None,
    "learner": None,
    "method": None,
    "iterations": None,
    "batch_size": None,
    "eval_rollouts": 20,
    "seed": 0,
    "initial_demonstrations": 1,
    "progress": False,
    "backend": "serial",
    "data_dir": None,
    "clip_supervisor": False,
    "tabulate": True,
    "initial_data": None,
    "normalization": "auto",
    "checkpoint": None,
    "save_data": None,
    "subsample": None,
    "raw_actions": False,
    "evaluate_at": None,
    "supervisor_rollouts": 0,
}


def _nothing_beside(keywords: dict) -> None:
    """A RunConfig is the whole run: no keyword may also say a part of it."""
    given = [name for name, value in keywords.items() if value is not _KEYWORD_DEFAULTS[name]
             and value != _KEYWORD_DEFAULTS[name]]  # fmt: skip
    if given:
        raise TypeError(
            f"train(config) takes the whole run from its RunConfig; {', '.join(given)} "
            "given beside it (use config.replace(...))"
        )


def _config_of(env, k: dict) -> RunConfig:
    """The RunConfig :func:`train`'s keyword form describes."""
    missing = [name for name in ("supervisor", "learner", "method") if k[name] is None]
    missing += [name for name in ("iterations", "batch_size") if k[name] is None]
    if missing:
        raise TypeError(
            f"train() needs {', '.join(missing)} (or a RunConfig as its first argument)"
        )
    budget = Budget(
        k["iterations"],
        k["batch_size"],
        k["eval_rollouts"],
        k["initial_demonstrations"],
        k["initial_data"] is not None,
        None if k["evaluate_at"] is None else tuple(k["evaluate_at"]),
        k["supervisor_rollouts"],
    )
    data = DataOptions(
        k["initial_data"],
        k["data_dir"],
        k["clip_supervisor"],
        k["tabulate"],
        k["subsample"],
        k["raw_actions"],
    )
    return RunConfig(
        env,
        k["supervisor"],
        k["learner"],
        k["method"],
        budget,
        data,
        k["backend"],
        Persistence(k["checkpoint"], k["save_data"]),
        k["normalization"],
        k["seed"],
        k["progress"],
    )


def _run(config: RunConfig, callbacks) -> Run:
    """The run ``config`` describes: the env probed, the method bound to its actions, the
    loop run on the backend under the checkpoint."""
    callbacks = _callbacks(callbacks) + ((ProgressBar(),) if config.progress else ())
    task = EnvFacts.probe(config.env, config.supervisor)
    if config.data.raw_actions:
        _check_raw_actions(task.action_space, config.data)
        config = replace(config, supervisor=unclipped(config.supervisor))
    bound = replace(config, method=config.method.for_action_space(task.action_space, config.seed))
    check_learner_fits(config.learner, task.action_space)
    checkpoint = config.persistence.checkpoint
    if checkpoint is not None and not isinstance(checkpoint, Checkpoint):
        # (a named config is keyed by its names, one of objects by the bound method)
        checkpoint = Checkpoint(checkpoint, (config if config.names else bound).key())
    loop = Loop(task, bound, callbacks, checkpoint)
    save_data = config.persistence.save_data
    history = _run_on(loop, config.backend, save_data)
    written = None if save_data is None else _save_finished(loop.carried.dataset, save_data)
    return _outcome(loop, config, history, written)


def _check_raw_actions(action_space: gym.Space, data: DataOptions) -> None:
    """``raw_actions`` is for a continuous action space, and says what clipping does."""
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(
            f"raw_actions applies to a continuous action space (a Box); this env's is "
            f"{action_space}"
        )
    if data.clip_supervisor:
        raise ValueError(
            "raw_actions keeps the supervisor's raw actions as labels; clip_supervisor would "
            "clip them: give one of the two"
        )


def _outcome(loop: Loop, config: RunConfig, history: list, written: Path | None) -> Run:
    """The :class:`Run` a finished (or stopped) loop gives."""
    about = config.about()
    return Run(
        history,
        loop.carried.fitted,
        loop.carried.dataset,
        loop.carried.supervisor_return,
        loop.method,
        loop.seed,
        config.data.clip_supervisor,
        loop.carried.normalization,
        loop.carried.random_return,
        written,
        loop.stopped,
        loop.task.observation_space,
        loop.task.action_space,
        {"env": about["env"], "env_source": loop.task.source, **about},
    )


def _run_on(loop: Loop, backend, save_data) -> list[IterationRecord]:
    """The loop's iterations on ``backend``, under its checkpoint's lock; where they stop
    early, the data collected so far goes to ``save_data`` first."""
    checkpoint = loop.checkpoint
    # Saving into it is this run's alone: a second run on it is refused, not interleaved.
    held = checkpoint.locked() if checkpoint is not None else contextlib.nullcontext()
    with held:
        # A backend passed in ready-made is the caller's to reuse and to close.
        owned = not isinstance(backend, Backend)
        loop.collector = make_backend(backend)
        try:
            loop.collector.start(loop.task.factory, loop.supervisor)
            history = loop.run()
        except BaseException as stop:
            if owned:
                loop.collector.abort()  # an error or an interrupt: stop the workers now
            if save_data is not None:
                _save_collected(loop.carried.dataset, save_data, stop)
            raise
        if owned:
            loop.collector.close()
    return history


def _save_finished(dataset: Dataset, path) -> Path | None:
    """A finished run's dataset to ``path``; where that fails (a full disk, say), a
    warning rather than an error: the run's result is returned all the same."""
    try:
        return dataset.save(path)
    except OSError as error:
        warnings.warn(
            f"the run finished, but writing its dataset to {path} failed ({error}): "
            "run.data holds it",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def _save_collected(dataset: Dataset | None, path, stop: BaseException) -> None:
    """On a stopped run: write the episodes collected so far (not only given data) to
    ``path``, or beside it where a file is there already (a finished run's, which a part
    must not replace: :func:`dartil.files.partial_path`), and note on ``stop`` where (or
    why not), for the caller's message."""
    if dataset is None:
        return
    dataset.settle()  # (the stop may have cut an extend short)
    if not dataset.n_episodes or not (dataset.episode_iteration >= 0).any():
        return  # (nothing collected: at most the given initial data)
    path = partial_path(os.fspath(path))
    what = f"the dataset collected so far ({dataset.n_episodes} episodes, {len(dataset)} steps)"
    print(f"dartil: stopped; writing {what} to {path}", file=sys.stderr, flush=True)
    try:
        written = dataset.save(path)
    except Exception as error:  # (the stop itself is what the caller must see)
        add_note(stop, f"writing {what} to {path} failed: {error}")
        return
    except BaseException as again:  # a second stop during the write: it was not written
        add_note(again, f"writing {what} to {path} was stopped: not written")
        raise
    add_note(stop, f"{what} is in {written}")


def _callbacks(callbacks) -> tuple:
    callbacks = (callbacks,) if callable(callbacks) else tuple(callbacks)
    for callback in callbacks:
        if not callable(callback):
            raise TypeError(
                f"callbacks must be callables f(record, times), got {callback!r} in callbacks"
            )
    return callbacks
