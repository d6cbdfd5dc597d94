"""The one learning loop behind every method (Algs. 1 and 2 of the paper).

For n = 0, 1, ..., N:

1. collect rollouts with the method's behaviour for iteration n: the initial
   demonstration(s) at n = 0, a batch of M rollouts at n >= 1;
2. label every visited state with the supervisor's intended action and aggregate;
3. fit a fresh learner theta_{n+1} on the aggregate;
4. evaluate it on ``eval_rollouts`` learner rollouts (reward, surrogate loss J);
5. if the method asks (DART), roll the learner out C more times for J_hat, which sets the
   next iteration's behaviour.

Each iteration leaves one :class:`IterationRecord` in ``run.history``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.backends import Backend, BackendConfig, make_backend
from dartil.checkpoint import Checkpoint, LoopState, run_key
from dartil.data import Dataset
from dartil.envs.source import env_source
from dartil.files import check_output, partial_path
from dartil.interrupts import add_note
from dartil.learners import check_learner, check_learner_fits, fit_learner
from dartil.learners.tabulated import tabulate as tabulated
from dartil.methods import Behaviour, Method
from dartil.noise import SurrogateEstimate, uniform_noise
from dartil.reprs import stable_repr
from dartil.rollout import (
    Purpose,
    RolloutBatch,
    RolloutRequest,
    action_space_of,
    episode_seeds,
    subsample_steps,
)
from dartil.supervisors import Supervisor, _CallableSupervisor, as_supervisor, unclipped
from dartil.tracking import Callback, Hooks, IterationTimes, ProgressBar, RunStart
from dartil.validation import count, env_name, positive_int

__all__ = [
    "NORMALIZATIONS",
    "Budget",
    "DataOptions",
    "IterationRecord",
    "Persistence",
    "Run",
    "horizon_of",
    "make_env_factory",
    "success_rule",
    "train",
]


@dataclass(frozen=True)
class IterationRecord:
    """What iteration n collected, and how the learner fitted after it performs.

    Attributes:
        iteration: n (0 = the initial demonstration).
        demonstrations: supervisor-labelled training rollouts aggregated so far.
        extra_rollouts: further supervisor-queried rollouts so far (DART's C per update).
        samples: labelled steps aggregated so far.
        beta: probability the supervisor acted at each step of this iteration's rollouts.
        epsilon: eps-greedy noise on the supervisor's actions in this iteration.
        noise_trace: tr(Sigma) of the Gaussian noise in this iteration (continuous
            actions; 0 otherwise).
        reward: mean return of the fitted learner over the evaluation rollouts.
        reward_std: standard deviation of those returns.
        normalized_reward: ``reward`` over the deterministic supervisor's expected return
            (the paper's), or ``(reward - R_random) / (R_supervisor - R_random)`` under the
            ``"random"`` normalisation (see :func:`train`'s ``normalization``).
        surrogate_loss: mean J, steps where learner and supervisor disagree, per rollout
            (continuous actions: the sum of squared action errors).
        surrogate_loss_rate: mean J_c / T_c, the per-step disagreement rate (continuous
            actions: the mean squared action error).
        estimated_loss: DART's J_hat from its C rollouts after this fit (NaN if none).
        success_rate: the share of evaluation rollouts that count as a success by their
            return (:func:`success_rule`: an env's ``success_return``, 200 for dartil's
            LunarLander); NaN where the env defines no success.
        deviation_rate: the probability that the supervisor's executed action differs
            from its intended one when it acts in this iteration: eps for the paper's
            eps-greedy law, eps (K - 1) / K for the authors' uniform law, 1 for Gaussian
            noise, 0 without noise.
    """

    iteration: int
    demonstrations: int
    extra_rollouts: int
    samples: int
    beta: float
    epsilon: float
    reward: float
    reward_std: float
    normalized_reward: float
    surrogate_loss: float
    surrogate_loss_rate: float
    estimated_loss: float = math.nan
    noise_trace: float = 0.0
    success_rate: float = math.nan
    deviation_rate: float = 0.0


def history_frame(history: Sequence[IterationRecord]):
    """Iteration records as a pandas DataFrame, one row per iteration (also a run's
    finished iterations, where it was stopped before it returned)."""
    import pandas as pd

    return pd.DataFrame([asdict(record) for record in history])


@dataclass
class Run:
    """The outcome of :func:`train`."""

    history: list[IterationRecord]
    learner: Any
    data: Dataset
    supervisor_return: float
    method: Method
    seed: int
    #: Whether out-of-bounds supervisor actions were clipped (see :func:`train`).
    clip_supervisor: bool = False
    #: How ``normalized_reward`` was computed: ``"supervisor"`` or ``"random"``.
    normalization: str = "supervisor"
    #: A uniformly random policy's estimated return (NaN unless normalised by it).
    random_return: float = math.nan
    #: Where ``train(save_data=...)`` wrote the dataset (None: not asked, or the write
    #: failed, with a warning that says why: ``data`` holds it all the same).
    saved_data: Path | None = None
    #: Whether a callback stopped the run before its last iteration (returned False).
    stopped: bool = False
    #: What :meth:`save` records of the run: the env's spaces, the env and supervisor as
    #: named in the run's key, and the run's options.
    observation_space: Any = None
    action_space: Any = None
    about: dict = field(default_factory=dict)

    def save(self, directory: str | os.PathLike) -> Path:
        """Write the final learner as a policy directory (:mod:`dartil.policy_file`:
        ``card.json`` and the learner, each checksummed, written atomically: joblib for a
        scikit-learn estimator, the state_dict and constructor parameters for a torch
        learner), which :func:`dartil.load_policy` reads anywhere."""
        from dartil.policy import save_policy

        last = self.history[-1]
        card = {
            "method": self.method.name,
            "noise": {"epsilon": last.epsilon, "noise_trace": last.noise_trace},
            "seed": self.seed,
            "normalization": self.normalization,
            "observation_space": repr(self.observation_space),
            "action_space": repr(self.action_space),
            **self.about,
            "last_record": asdict(last),
            "stopped": self.stopped,
        }
        return save_policy(directory, card, self.learner)

    def history_frame(self):
        """The history as a pandas DataFrame, one row per iteration."""
        return history_frame(self.history)

    def __repr__(self) -> str:
        last = self.history[-1]
        return (
            f"Run({self.method.name}, {len(self.history)} iterations, seed {self.seed}: "
            f"last reward {last.reward:.4g} (normalised {last.normalized_reward:.3f}), "
            f"J/T {last.surrogate_loss_rate:.3f}, {last.demonstrations} demonstrations, "
            f"{last.samples} samples)"
        )


#: How the normalised reward is computed: ``"supervisor"`` R / R_sup (the paper's),
#: ``"random"`` (R - R_random) / (R_sup - R_random), ``"auto"`` the first where
#: R_sup > 0, else the second.
NORMALIZATIONS = ("auto", "supervisor", "random")


@dataclass(frozen=True)
class RegisteredEnv:
    """A zero-argument maker of a registered Gymnasium env, by its spec as registered
    here: a worker process or Ray actor makes it without the registration (a
    ``--plugin`` module's, a script's ``gym.register``), as the spec names its entry
    point. Equal for equal specs and options, so a backend started for one run is the
    same for the next run's ``"CartPole-v1"``."""

    spec: Any  # gymnasium.envs.registration.EnvSpec
    options: tuple = ()  # (name, value) pairs, sorted: the env's constructor options

    @classmethod
    def of(cls, env_id: str, **options: Any) -> RegisteredEnv:
        """The maker of ``env_id`` (a gymnasium error naming it if not registered)."""
        return cls(gym.spec(env_id), tuple(sorted(options.items())))

    def __call__(self) -> gym.Env:
        return gym.make(self.spec, **dict(self.options))

    def describe(self) -> str:
        """Its name in a checkpoint's key: the id and the options."""
        return f"{self.spec.id}{list(self.options)!r}"


def make_env_factory(env: str | Callable[[], gym.Env], **env_kwargs: Any) -> Callable[[], gym.Env]:
    """A zero-argument env maker from a Gymnasium id (with kwargs: a
    :class:`RegisteredEnv`) or a callable."""
    if isinstance(env, str):
        return RegisteredEnv.of(env, **env_kwargs)
    if callable(env):
        if env_kwargs:
            raise TypeError("env_kwargs apply to a Gymnasium id, not to a callable env")
        return env
    raise TypeError(f"env must be a Gymnasium id or a zero-argument callable, got {env!r}")


def horizon_of(env: gym.Env) -> int:
    """T: the smaller of the env's own ``horizon`` and its ``max_episode_steps``."""
    limits = [getattr(env.unwrapped, "horizon", None)]
    if env.spec is not None:
        limits.append(env.spec.max_episode_steps)
    limits = [int(limit) for limit in limits if limit is not None]
    horizon = min(limits) if limits else None
    if horizon is None:
        raise ValueError(
            f"env {env_name(env)} has no horizon: give it a `horizon` attribute or make it "
            "with max_episode_steps (--env-arg max_episode_steps=T on the command line; T is "
            "needed for the rollouts and for DART's eps = J/T)"
        )
    return int(horizon)


def success_rule(env: gym.Env) -> Callable[[np.ndarray], float]:
    """The evaluation rollouts' success rate from their returns, for envs that define one.

    An env defines success with a ``success_return`` attribute (on the env or the env it
    wraps): an episode whose return reaches it is a success. dartil's LunarLander
    (:func:`dartil.envs.lunar.make_lunar`) sets 200, the return at which Gymnasium counts
    it solved. Others give NaN.
    """
    threshold = getattr(env.unwrapped, "success_return", None)
    if threshold is None:
        return lambda returns: math.nan
    return lambda returns: float(np.mean(np.asarray(returns) >= threshold))


@dataclass(frozen=True)
class Budget:
    """How much a run collects: N, M, the evaluations, and iteration 0's demonstrations."""

    iterations: int
    batch_size: int
    eval_rollouts: int = 20
    initial_demonstrations: int = 1
    #: Whether iteration 0 may collect nothing (it starts from given data).
    has_initial_data: bool = False

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "eval_rollouts"):
            positive_int(name, getattr(self, name))
        if self.has_initial_data:
            count("initial_demonstrations", self.initial_demonstrations, minimum=0)
        else:
            positive_int("initial_demonstrations", self.initial_demonstrations)

    def rollouts(self, iteration: int) -> int:
        """The training rollouts of ``iteration``: the demonstrations at 0, else M."""
        return self.initial_demonstrations if iteration == 0 else self.batch_size


@dataclass(frozen=True)
class _Task:
    """What the env says about itself, probed once: its maker, actions, T and success."""

    factory: Callable[[], gym.Env]
    action_space: gym.Space
    horizon: int
    success: Callable[[np.ndarray], float]
    observation_space: gym.Space
    source: dict | None = None  # (env_source: where its data comes from)

    @classmethod
    def probe(cls, env: str | Callable[[], gym.Env]) -> _Task:
        factory = make_env_factory(env)
        probe = factory()
        if not isinstance(probe, gym.Env):
            raise TypeError(f"the env factory {factory!r} returned {probe!r}, not a gymnasium.Env")
        try:
            return cls(
                factory,
                action_space_of(probe.action_space),
                horizon_of(probe),
                success_rule(probe),
                probe.observation_space,
                env_source(probe),
            )
        finally:
            probe.close()


def train(
    env: str | Callable[[], gym.Env],
    supervisor: Supervisor | Callable,
    learner: Any,
    method: Method,
    *,
    iterations: int,
    batch_size: int,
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
) -> Run:
    """Train ``learner`` to imitate ``supervisor`` with ``method``.

    Args:
        env: a Gymnasium id (e.g. ``"dartil/GridWorld-v0"``) or a zero-argument callable
            making the env (``functools.partial(gym.make, id, **kwargs)`` pickles well).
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

    Returns:
        A :class:`Run` with ``history`` (N + 1 records), the final ``learner`` and ``data``.
    """
    budget = Budget(
        iterations, batch_size, eval_rollouts, initial_demonstrations, initial_data is not None
    )
    data = DataOptions(initial_data, data_dir, clip_supervisor, tabulate, subsample, raw_actions)
    saved = Persistence(checkpoint, save_data)
    seed = count("seed", seed, minimum=0)
    _check_arguments(method, learner, normalization)
    supervisor = as_supervisor(supervisor)
    task = _Task.probe(env)
    if data.raw_actions:
        _check_raw_actions(task.action_space, data)
        supervisor = unclipped(supervisor)
    method = method.for_action_space(task.action_space, seed)
    check_learner_fits(learner, task.action_space)
    parts = _RunParts(env, supervisor, learner, method, budget, seed, data, normalization)
    loop = _Loop(
        task,
        supervisor,
        learner,
        method,
        budget,
        seed,
        data,
        _callbacks(callbacks) + ((ProgressBar(),) if progress else ()),
        normalization,
        saved.checkpoint_of(parts),
    )
    history = _run_on(loop, backend, saved.save_data)
    written = None if save_data is None else _save_finished(loop.dataset, save_data)
    return _outcome(loop, parts, history, written)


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


def _outcome(loop: _Loop, parts: _RunParts, history: list, written: Path | None) -> Run:
    """The :class:`Run` a finished (or stopped) loop gives."""
    return Run(
        history,
        loop.fitted,
        loop.dataset,
        loop.supervisor_return,
        loop.method,
        loop.seed,
        parts.data.clip_supervisor,
        loop.normalization,
        loop.random_return,
        written,
        loop.stopped,
        loop.task.observation_space,
        loop.task.action_space,
        {
            "env": _describe(parts.env),
            "env_source": loop.task.source,
            "supervisor": _describe_supervisor(parts.supervisor),
            "options": {
                **asdict(parts.budget),
                "clip_supervisor": parts.data.clip_supervisor,
                **({"raw_actions": True} if parts.data.raw_actions else {}),
            },
        },
    )


def _check_arguments(method, learner, normalization: str) -> None:
    """The method, learner and normalisation rule are of the kinds train takes."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    if not isinstance(method, Method):
        raise TypeError(
            f"method must be a dartil method (BehaviorCloning(), DAgger(), Mixture(), "
            f"FixedNoise(eps), DART()), got {method!r}"
        )
    check_learner(learner)


@dataclass(frozen=True)
class DataOptions:
    """How a run treats its data (:func:`train`'s keywords of the same names).

    Attributes:
        initial_data: a :class:`dartil.data.Dataset` the aggregate starts with.
        data_dir: where the aggregate's frames go (files, read back row by row).
        clip_supervisor: clip a continuous supervisor's actions to the bounds.
        tabulate: ask a learner on a small finite observation space once per observation.
        subsample: keep every k-th step of each training rollout; the rest are held out.
        raw_actions: the authors' MuJoCo convention: raw labels, the clamp last.
    """

    initial_data: Dataset | None = None
    data_dir: str | os.PathLike | None = None
    clip_supervisor: bool = False
    tabulate: bool = True
    subsample: int | None = None
    raw_actions: bool = False

    def __post_init__(self) -> None:
        if self.initial_data is not None and not isinstance(self.initial_data, Dataset):
            raise TypeError(
                f"initial_data must be a dartil.Dataset, got {type(self.initial_data)!r}"
            )
        if self.subsample is not None:
            object.__setattr__(self, "subsample", positive_int("subsample", self.subsample))
        object.__setattr__(self, "clip_supervisor", bool(self.clip_supervisor))
        object.__setattr__(self, "tabulate", bool(self.tabulate))
        object.__setattr__(self, "raw_actions", bool(self.raw_actions))

    @property
    def resolved_dir(self) -> str | None:
        """``data_dir`` as an absolute path (what a checkpoint records), or None."""
        return None if self.data_dir is None else str(Path(self.data_dir).resolve())


@dataclass(frozen=True)
class _RunParts:
    """What names a run, for its checkpoint's key."""

    env: Any
    supervisor: Supervisor
    learner: Any
    method: Method
    budget: Budget
    seed: int
    data: DataOptions
    normalization: str

    def key(self) -> str:
        """The run's key (the parts as they were keyed before the options were grouped:
        a checkpoint written then is this run's now)."""
        initial = self.data.initial_data
        subsample = self.data.subsample
        return run_key(
            env=_describe(self.env),
            supervisor=_describe_supervisor(self.supervisor),
            method=self.method,
            learner=_parameters(self.learner),
            budget=self.budget,
            seed=self.seed,
            clip_supervisor=self.data.clip_supervisor,
            tabulate=self.data.tabulate,
            normalization=self.normalization,
            initial_data=None if initial is None else initial.digest(),
            **({} if subsample is None else {"subsample": subsample}),
            **({"raw_actions": True} if self.data.raw_actions else {}),
        )


@dataclass(frozen=True)
class Persistence:
    """What a run writes as it goes (:func:`train`'s keywords of the same names).

    Attributes:
        checkpoint: a directory (or :class:`dartil.checkpoint.Checkpoint`) for the loop's
            state after every iteration.
        save_data: a file for the aggregate dataset, at the end and on an early stop.
    """

    checkpoint: str | os.PathLike | Checkpoint | None = None
    save_data: str | os.PathLike | None = None

    def __post_init__(self) -> None:
        if self.save_data is not None:  # (refused before any work if it could not be written)
            check_output("save_data", Path(self.save_data), "file")

    def checkpoint_of(self, parts: _RunParts) -> Checkpoint | None:
        """The checkpoint, keyed by the run's parts where given as a directory."""
        if self.checkpoint is None or isinstance(self.checkpoint, Checkpoint):
            return self.checkpoint
        return Checkpoint(self.checkpoint, parts.key())


def _run_on(loop: _Loop, backend, save_data) -> list[IterationRecord]:
    """The loop's iterations on ``backend``, under its checkpoint's lock; where they stop
    early, the data collected so far goes to ``save_data`` first."""
    checkpoint = loop.checkpoint
    # Saving into it is this run's alone: a second run on it is refused, not interleaved.
    held = checkpoint.held() if checkpoint is not None else contextlib.nullcontext()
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
                _save_collected(loop.dataset, save_data, stop)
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


def _describe(maker) -> str:
    """A stable name of an env (an id, a ``functools.partial`` or a callable) or of a
    supervisor's function, for a checkpoint's key: no object addresses. A function that
    its module and name do not tell apart (a lambda, one defined inside another) carries
    a digest of its code and of the values it closes over, not of where its lines are
    (two lambdas are two names); a module's own function is named by its name alone
    (``gymnasium.make`` stays itself across upgrades), its contents the caller's to keep."""
    if isinstance(maker, str):
        return maker
    if isinstance(maker, RegisteredEnv):
        return maker.describe()
    if isinstance(maker, functools.partial):
        keywords = sorted(maker.keywords.items())
        return f"{_describe(maker.func)}{maker.args!r}{keywords!r}"
    name = getattr(maker, "__qualname__", type(maker).__qualname__)
    code = getattr(maker, "__code__", None)
    body = ""
    if code is not None and "<" in name:  # (<lambda>, <locals>)
        cells = [_contents(cell) for cell in maker.__closure__ or ()]
        bound = stable_repr((cells, maker.__defaults__, maker.__kwdefaults__))
        body = f"#{hashlib.sha256((_code_digest(code) + bound).encode()).hexdigest()[:12]}"
    return f"{getattr(maker, '__module__', '')}.{name}{body}"


def _contents(cell):
    try:
        return cell.cell_contents
    except ValueError:  # (a cell not yet bound)
        return None


def _code_digest(code) -> str:
    """A digest of a code object's instructions, names and constants (nested functions'
    code included), not of its file or line numbers."""
    digest = hashlib.sha256(code.co_code)
    digest.update(repr((code.co_names, code.co_varnames)).encode())
    for constant in code.co_consts:
        is_code = hasattr(constant, "co_code")
        digest.update((_code_digest(constant) if is_code else stable_repr(constant)).encode())
    return digest.hexdigest()


def _describe_supervisor(supervisor: Supervisor) -> str:
    """A supervisor for a checkpoint's key: a plain function's own name and code (see
    :func:`_describe`), else the class (its contents are the caller's to keep)."""
    if isinstance(supervisor, _CallableSupervisor):
        return _describe(supervisor.function)
    return _describe(type(supervisor))


def _parameters(learner) -> Any:
    """A learner as its class and all its parameters (nested ones too), for a key."""
    if hasattr(learner, "get_params"):
        return (_describe(type(learner)), sorted(learner.get_params(deep=True).items()))
    return learner


def _callbacks(callbacks) -> tuple:
    callbacks = (callbacks,) if callable(callbacks) else tuple(callbacks)
    for callback in callbacks:
        if not callable(callback):
            raise TypeError(
                f"callbacks must be callables f(record, times), got {callback!r} in callbacks"
            )
    return callbacks


def _aggregate(data_dir, initial_data: Dataset | None, task: _Task) -> Dataset:
    """The run's aggregate: empty, or the given data as iteration -1."""
    dataset = Dataset(data_dir)
    dataset.source = task.source
    if initial_data is None:
        return dataset
    if not len(initial_data):
        raise ValueError("initial_data is empty")
    initial_data.check_fits(task.observation_space, task.action_space, source=task.source)
    dataset.append_episodes(initial_data, iteration=-1)
    return dataset


@dataclass
class _Loop:
    """The iterations of one :func:`train` call, and the state they carry."""

    task: _Task
    supervisor: Supervisor
    learner: Any
    method: Method
    budget: Budget
    seed: int
    data: DataOptions
    callbacks: tuple = ()
    normalization: str = "auto"
    checkpoint: Checkpoint | None = None
    #: Where the rollouts run (set by :func:`_run_on`).
    collector: Backend | None = field(default=None, init=False)
    #: Whether a callback stopped the run early.
    stopped: bool = field(default=False, init=False)
    fitted: Any = field(default=None, init=False)
    #: The learner that acts in the rollouts (the last fit's, but for DAgger-B).
    actor: Any = field(default=None, init=False)
    #: Per training episode so far, its held-out (observations, labels) (``subsample``).
    held_out: list = field(default_factory=list, init=False)
    #: What the rollouts ask: the fitted learner, or its table.
    policy: Any = field(default=None, init=False)
    estimate: SurrogateEstimate | None = field(default=None, init=False)
    demonstrations: int = field(default=0, init=False)
    extra_rollouts: int = field(default=0, init=False)
    dataset: Dataset | None = field(default=None, init=False)
    supervisor_return: float = field(default=math.nan, init=False)
    random_return: float = field(default=math.nan, init=False)

    def rollouts(
        self,
        iteration: int,
        purpose: Purpose,
        count: int,
        behaviour: Behaviour,
        learner,
        record: bool = False,
    ) -> RolloutBatch:
        seeds = episode_seeds(self.seed, iteration, purpose, count)
        return self.collector.rollouts(self.request(seeds, behaviour, learner, record))

    def request(self, seeds, behaviour: Behaviour, learner, record: bool = False):
        """The rollout request of episodes ``seeds`` under ``behaviour``."""
        return RolloutRequest(
            seeds,
            behaviour,
            self.task.horizon,
            self.task.action_space,
            learner=learner,
            record=record,
            clip_supervisor=self.data.clip_supervisor,
            raw_actions=self.data.raw_actions,
        )

    def run(self) -> list[IterationRecord]:
        """Every iteration (those after a checkpoint's last one, when there is one)."""
        data_dir = self.data.resolved_dir
        state = self.checkpoint.resume(data_dir) if self.checkpoint is not None else None
        if state is None:
            self.start(_aggregate(self.data.data_dir, self.data.initial_data, self.task))
            history, timing = [], []
        else:
            history, timing = self.restore(state, data_dir)
        hooks = Hooks(self.callbacks)
        hooks.start(RunStart(self.method.name, self.budget.iterations + 1, len(history)))
        stopped = False
        try:
            for record, times in zip(history, timing, strict=True):  # trackers see the
                stopped = hooks.each(record, times) or stopped  # whole run, resumed or not
            for n in range(len(history), self.budget.iterations + 1):
                if stopped:
                    break
                started = time.perf_counter()
                record, times = self.iteration(n)
                times = IterationTimes(*times, time.perf_counter() - started)
                history.append(record)
                timing.append(times)
                if self.checkpoint is not None:
                    self.checkpoint.save(self.state(n, history, timing, data_dir))
                stopped = hooks.each(record, times)
        finally:
            hooks.end(history, stopped)
        self.stopped = stopped and len(history) < self.budget.iterations + 1
        return history

    def start(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.demonstrations = dataset.n_episodes  # the given data's episodes count
        self.supervisor_return = _supervisor_return(self)
        self.normalization = self.normalization_rule()
        if self.normalization == "random":
            self.random_return = _random_return(self)

    def state(self, n: int, history: list, timing: list, data_dir: str | None) -> LoopState:
        """What iteration n + 1 needs: the checkpoint's content."""
        return LoopState(
            n,
            list(history),
            self.dataset,
            self.fitted,
            self.estimate,
            self.demonstrations,
            self.extra_rollouts,
            self.supervisor_return,
            self.random_return,
            self.normalization,
            data_dir,
            tuple(timing),
            tuple(self.held_out),
            None if self.actor is self.policy else self.actor,
        )

    def restore(self, state: LoopState, data_dir: str | None) -> tuple[list, list]:
        """Go on from a checkpoint's state; its history and the times of its iterations,
        as replayed (:class:`dartil.tracking.IterationTimes`)."""
        if state.data_dir != data_dir:
            raise ValueError(
                f"the checkpoint in {self.checkpoint.directory} keeps its aggregate in "
                f"data_dir={state.data_dir!r}, not {data_dir!r}: pass the same data_dir"
            )
        self.dataset, self.fitted, self.estimate = state.dataset, state.fitted, state.estimate
        self.demonstrations, self.extra_rollouts = state.demonstrations, state.extra_rollouts
        self.supervisor_return, self.random_return = state.supervisor_return, state.random_return
        self.normalization = state.normalization
        self.policy = self.fitted
        if self.data.tabulate:
            self.policy = tabulated(self.fitted, self.task.observation_space)
        self.held_out = list(getattr(state, "held_out", ()))
        actor = getattr(state, "actor", None)
        self.actor = self.policy if actor is None else actor
        unknown = IterationTimes(math.nan, math.nan, math.nan, math.nan)
        timing = list(state.times)  # (empty in a LoopState pickled before it had times)
        timing += [unknown] * (len(state.history) - len(timing))
        return list(state.history), [replace(t, replayed=True) for t in timing]

    def normalization_rule(self) -> str:
        """``"supervisor"`` or ``"random"``: the rule ``"auto"`` resolves to here."""
        if self.normalization == "auto":
            return "supervisor" if self.supervisor_return > 0 else "random"
        return self.normalization

    def iteration(self, n: int) -> tuple[IterationRecord, tuple[float, float, float]]:
        """Collect, aggregate, fit, evaluate and (DART) estimate: iteration n's record,
        and the seconds spent collecting, fitting and evaluating."""
        started = time.perf_counter()
        behaviour = self.method.behaviour(n, self.estimate)
        if n == 0 and behaviour.needs_learner:
            raise ValueError(
                f"{self.method.name} lets the learner act at iteration 0, before any fit"
            )
        count = self.budget.rollouts(n)
        learner = self.actor if behaviour.needs_learner else None
        if count:
            batch = self.hold_out(
                n, self.rollouts(n, Purpose.TRAIN, count, behaviour, learner, True)
            )
            levels = {"beta": behaviour.beta, **behaviour.levels}
            self.dataset.add(batch, n, levels)
        # (on disk with data_dir: the batch's frames need not stay in memory)
        self.demonstrations += count
        collected = time.perf_counter()
        # The learner's random_state derives from the root seed and n.
        learner_seed = int(np.random.SeedSequence(self.seed, spawn_key=(n, 9)).generate_state(1)[0])
        # (a method may keep its learner: DART's freeze, a refit schedule)
        refit = n == 0 or self.method.refits(n, self.estimate)
        if refit:
            self.fit(n, learner_seed)
            if n == 0 or self.method.updates_actor(n):
                self.actor = self.policy
        fitted = time.perf_counter()
        estimating = refit and n < self.budget.iterations and self.method.estimates_after(n)
        source = self.method.estimate_on if estimating else None
        c = self.method.estimation_rollouts if source == "extra" else 0
        evaluation, estimation = self.evaluate_and_estimate(n, behaviour, c)
        if source == "evaluation":  # (the evaluations themselves: no further queries)
            estimation = evaluation
        self.extra_rollouts += c
        self.estimate = self.next_estimate(estimation)
        if source == "held-out":
            self.estimate = self.held_out_estimate(self.method.estimation_window)
            estimation = self.estimate
        times = (collected - started, fitted - collected, time.perf_counter() - fitted)
        return self.record(n, behaviour, evaluation, estimation is not None), times

    def next_estimate(self, estimation: RolloutBatch | None):
        """The estimate the next behaviour comes from: this iteration's (pooled with the
        earlier ones' rollouts where the method pools them), or, where none was made (a
        kept learner, a schedule of updates), the last one: the behaviour it set stays."""
        if estimation is None:
            return self.estimate
        estimate = SurrogateEstimate.of(estimation, self.task.horizon)
        if self.method.pools_estimates and self.estimate is not None:
            estimate = self.estimate.joined(estimate)
        return estimate

    def hold_out(self, n: int, batch: RolloutBatch) -> RolloutBatch:
        """The steps of a training batch the aggregate keeps (all of them, or every
        ``subsample``-th of each episode from a random offset); the others are held out,
        per episode, in ``held_out``."""
        if self.data.subsample is None:
            return batch
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(n, 11)))
        kept = subsample_steps(batch, self.data.subsample, rng)
        held = batch.steps_of(~kept)
        for e in range(batch.n_episodes):
            rows = held.episodes == e
            self.held_out.append((held.observations[rows], held.labels[rows]))
        return batch.steps_of(kept)

    def held_out_estimate(self, window: int) -> SurrogateEstimate:
        """The fitted learner's errors on the held-out steps of the last ``window``
        demonstrations: per demonstration J = sum |e|^2 and sum e e^T (so Sigma_hat is
        the mean over them of (1/T_c) sum e e^T, the authors' ``sample_covariance_trajs``)."""
        if not self.held_out:
            raise ValueError(
                "estimate_on='held-out' needs held-out steps: train with subsample= (the "
                "steps of each demonstration that the aggregate does not keep)"
            )
        losses, lengths, outer = [], [], []
        for observations, labels in self.held_out[-window:]:
            errors = np.asarray(self.fitted.predict(observations), dtype=float)
            errors = errors.reshape(len(labels), -1) - np.asarray(labels, float).reshape(
                len(labels), -1
            )
            losses.append(float(np.sum(errors**2)))
            lengths.append(len(labels))
            outer.append(errors.T @ errors)
        return SurrogateEstimate(
            np.asarray(losses),
            np.asarray(lengths),
            self.task.horizon,
            error_outer=np.asarray(outer),
        )

    def fit(self, n: int, learner_seed: int) -> None:
        """A fresh learner fitted on the aggregate (its table too, where it tabulates)."""
        # (checkpointed: a long fit saves its progress, so a resumed run goes on inside it)
        fitting = (
            contextlib.nullcontext() if self.checkpoint is None else self.checkpoint.fitting(n)
        )
        with fitting:
            self.fitted = fit_learner(
                self.learner,
                self.dataset.observations,
                self.dataset.labels,
                learner_seed,
                self.fitted,
                groups=self.dataset.trajectory_ids,
            )
        self.policy = self.fitted
        if self.data.tabulate:
            self.policy = tabulated(self.fitted, self.task.observation_space)

    def evaluate_and_estimate(
        self, n: int, behaviour: Behaviour, c: int
    ) -> tuple[RolloutBatch, RolloutBatch | None]:
        """The evaluation rollouts and DART's ``c`` estimation rollouts of iteration n
        (None for ``c = 0``: no estimate after this iteration).

        Where both are the learner's own rollouts (Alg. 2's policy evaluation), they run as
        one lockstep batch (one call's set-up, steps shared), each episode with its own
        seed, so each part is what a call of its own would give
        (:meth:`dartil.rollout.RolloutBatch.episodes_of`)."""
        evaluating = Behaviour(beta=0.0)
        estimating = self.method.estimation_behaviour(behaviour) if c else None
        count = self.budget.eval_rollouts
        if estimating != evaluating:
            evaluation = self.rollouts(n, Purpose.EVALUATE, count, evaluating, self.policy)
            if not c:
                return evaluation, None
            return evaluation, self.rollouts(n, Purpose.ESTIMATE, c, estimating, self.policy)
        seeds = [
            *episode_seeds(self.seed, n, Purpose.EVALUATE, count),
            *episode_seeds(self.seed, n, Purpose.ESTIMATE, c),
        ]
        both = self.collector.rollouts(self.request(seeds, evaluating, self.policy))
        return both.episodes_of(range(count)), both.episodes_of(range(count, count + c))

    def record(
        self, n: int, behaviour: Behaviour, evaluation: RolloutBatch, estimated: bool = True
    ) -> IterationRecord:
        reward = float(evaluation.returns.mean())
        levels = behaviour.levels
        return IterationRecord(
            iteration=n,
            demonstrations=self.demonstrations,
            extra_rollouts=self.extra_rollouts,
            samples=len(self.dataset),
            beta=behaviour.beta,
            epsilon=levels["epsilon"],
            reward=reward,
            reward_std=float(evaluation.returns.std()),
            normalized_reward=_normalise(reward, self.supervisor_return, self.random_return),
            surrogate_loss=float(evaluation.losses.mean()),
            surrogate_loss_rate=float(
                (evaluation.losses / np.maximum(evaluation.lengths, 1)).mean()
            ),
            estimated_loss=self.estimate.j_hat if estimated else math.nan,
            noise_trace=levels["noise_trace"],
            success_rate=self.task.success(evaluation.returns),
            deviation_rate=levels["deviation_rate"],
        )


def _supervisor_return(loop: _Loop) -> float:
    """The deterministic supervisor's expected return: exact if it can say, else sampled."""
    exact = getattr(loop.supervisor, "expected_return", None)
    if callable(exact):
        return float(exact(loop.task.horizon))
    batch = loop.rollouts(0, Purpose.REFERENCE, loop.budget.eval_rollouts, Behaviour(), None)
    return float(batch.returns.mean())


def _random_return(loop: _Loop) -> float:
    """A uniformly random policy's expected return, sampled like the supervisor's."""
    behaviour = Behaviour(beta=1.0, noise=uniform_noise(loop.task.action_space))
    batch = loop.rollouts(0, Purpose.BASELINE, loop.budget.eval_rollouts, behaviour, None)
    return float(batch.returns.mean())


def _normalise(reward: float, supervisor_return: float, random_return: float) -> float:
    if not math.isnan(random_return):
        span = supervisor_return - random_return
        if span <= 0:
            warnings.warn(
                f"the supervisor's return {supervisor_return:.4g} does not exceed a random "
                f"policy's {random_return:.4g}, so the normalised reward is undefined; it is NaN",
                RuntimeWarning,
                stacklevel=3,
            )
            return math.nan
        return (reward - random_return) / span
    if supervisor_return <= 0:
        warnings.warn(
            f"the supervisor's expected return is {supervisor_return:.4g} <= 0, so the "
            "normalised reward (reward / supervisor return) is undefined; it is NaN",
            RuntimeWarning,
            stacklevel=3,
        )
        return math.nan
    return reward / supervisor_return
