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

import math
import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.backends import Backend, make_backend
from dartil.data import Dataset
from dartil.learners import check_learner, fit_learner
from dartil.methods import Behaviour, Method, SurrogateEstimate
from dartil.rollout import Purpose, RolloutBatch, action_space_of, episode_seeds
from dartil.supervisors import Supervisor, as_supervisor

__all__ = [
    "SUCCESS_RETURNS",
    "IterationRecord",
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
        normalized_reward: ``reward`` over the deterministic supervisor's expected return.
        surrogate_loss: mean J, steps where learner and supervisor disagree, per rollout
            (continuous actions: the sum of squared action errors).
        surrogate_loss_rate: mean J_c / T_c, the per-step disagreement rate (continuous
            actions: the mean squared action error).
        estimated_loss: DART's J_hat from its C rollouts after this fit (NaN if none).
        success_rate: the share of evaluation rollouts that count as a success by their
            return (:func:`success_rule`: for LunarLander, 200 or more); NaN where the env
            defines no success.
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


@dataclass
class Run:
    """The outcome of :func:`train`."""

    history: list[IterationRecord]
    learner: Any
    data: Dataset
    supervisor_return: float
    method: Method
    seed: int

    def history_frame(self):
        """The history as a pandas DataFrame, one row per iteration."""
        import pandas as pd

        return pd.DataFrame([asdict(record) for record in self.history])


def make_env_factory(env: str | Callable[[], gym.Env], **env_kwargs: Any) -> Callable[[], gym.Env]:
    """A zero-argument env maker from a Gymnasium id (with kwargs) or a callable."""
    if isinstance(env, str):
        gym.spec(env)  # fails early, naming the id, if it is not registered

        def factory() -> gym.Env:
            return gym.make(env, **env_kwargs)

        return factory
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
            f"env {env.unwrapped!r} has no horizon: give it a `horizon` attribute or make it "
            "with max_episode_steps (T is needed for the rollouts and for DART's eps = J/T)"
        )
    return int(horizon)


#: Returns at or above which an episode of these envs counts as a success (their docs').
SUCCESS_RETURNS = {"LunarLander": 200.0}


def success_rule(env: gym.Env) -> Callable[[np.ndarray], float]:
    """The evaluation rollouts' success rate from their returns, for envs that define one.

    An env can name its own threshold with a ``success_return`` attribute; Gymnasium's
    LunarLander counts as solved at a return of 200. Others give NaN.
    """
    threshold = getattr(env.unwrapped, "success_return", None)
    if threshold is None:
        threshold = SUCCESS_RETURNS.get(type(env.unwrapped).__name__)
    if threshold is None:
        return lambda returns: math.nan
    return lambda returns: float(np.mean(np.asarray(returns) >= threshold))


def _check_count(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        kind = "positive" if minimum == 1 else f">= {minimum}"
        raise ValueError(f"{name} must be a {kind} integer, got {value!r}")
    return int(value)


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
    backend: str | Backend = "serial",
    workers: int | None = None,
    address: str | None = None,
    data_dir: str | os.PathLike | None = None,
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
            its discrete or continuous form is picked from the env's action space.
        iterations: N, the number of batches after the initial demonstration.
        batch_size: M, the rollouts per batch.
        eval_rollouts: learner rollouts per iteration for the reported reward and J.
        seed: the root seed; every episode's seed derives from it (:mod:`dartil.rollout`).
        initial_demonstrations: the rollouts of iteration 0 (the paper uses 1).
        progress: show a progress bar over the iterations.
        backend: where rollouts run: ``"serial"``, ``"processes"`` or ``"ray"``, or a
            :class:`dartil.backends.Backend` instance (kept open for further runs: the
            caller closes it); the results are the same for each.
        workers: worker processes or Ray actors (default: the CPU count).
        address: with ``backend="ray"``: None starts a local Ray, ``"auto"`` or
            ``"ray://host:port"`` joins a cluster.
        data_dir: keep the aggregate's observations in files there, read back row by row, rather
            than in memory (see :class:`dartil.data.Dataset`); the results are the same.

    Returns:
        A :class:`Run` with ``history`` (N + 1 records), the final ``learner`` and ``data``.
    """
    iterations = _check_count("iterations", iterations)
    batch_size = _check_count("batch_size", batch_size)
    eval_rollouts = _check_count("eval_rollouts", eval_rollouts)
    initial_demonstrations = _check_count("initial_demonstrations", initial_demonstrations)
    seed = _check_count("seed", seed, minimum=0)
    if not isinstance(method, Method):
        raise TypeError(
            f"method must be a dartil method (BehaviorCloning(), DAgger(), Mixture(), "
            f"FixedNoise(eps), DART()), got {method!r}"
        )
    check_learner(learner)
    supervisor = as_supervisor(supervisor)
    factory = make_env_factory(env)
    probe = factory()
    action_space = action_space_of(probe.action_space)
    method = method.for_action_space(action_space)
    n_actions = int(action_space.n) if isinstance(action_space, gym.spaces.Discrete) else None
    horizon = horizon_of(probe)
    success = success_rule(probe)
    probe.close()
    # A backend passed in ready-made is the caller's to reuse and to close.
    owned = not isinstance(backend, Backend)
    collector = make_backend(backend, workers, address)
    collector.start(factory, supervisor)

    def rollouts(
        iteration: int, purpose: Purpose, count: int, behaviour: Behaviour, policy, record: bool
    ) -> RolloutBatch:
        return collector.rollouts(
            episode_seeds(seed, iteration, purpose, count),
            behaviour,
            policy,
            record=record,
            horizon=horizon,
            action_space=action_space,
        )

    try:
        supervisor_return = _supervisor_return(supervisor, horizon, eval_rollouts, rollouts)
        dataset = Dataset(data_dir)
        history: list[IterationRecord] = []
        fitted = None
        previous: Behaviour | None = None
        estimate: SurrogateEstimate | None = None
        demonstrations = extra_rollouts = 0
        with _progress(progress, iterations + 1, method.name) as advance:
            for n in range(iterations + 1):
                behaviour = method.behaviour(n, previous, estimate)
                if n == 0 and behaviour.needs_learner:
                    raise ValueError(
                        f"{method.name} lets the learner act at iteration 0, before any fit"
                    )
                count = initial_demonstrations if n == 0 else batch_size
                batch = rollouts(
                    n,
                    Purpose.TRAIN,
                    count,
                    behaviour,
                    fitted if behaviour.needs_learner else None,
                    True,
                )
                dataset.add(batch, n)
                del batch  # on disk with data_dir: its frames need not stay in memory
                demonstrations += count
                # The learner's random_state derives from the root seed and n.
                learner_seed = int(
                    np.random.SeedSequence(seed, spawn_key=(n, 9)).generate_state(1)[0]
                )
                fitted = fit_learner(learner, dataset.observations, dataset.labels, learner_seed)

                evaluation = rollouts(
                    n, Purpose.EVALUATE, eval_rollouts, Behaviour(beta=0.0), fitted, False
                )
                estimate = None
                if n < iterations and method.estimates_after(n):
                    c = method.estimation_rollouts
                    estimation = rollouts(
                        n,
                        Purpose.ESTIMATE,
                        c,
                        method.estimation_behaviour(behaviour),
                        fitted,
                        False,
                    )
                    extra_rollouts += c
                    estimate = SurrogateEstimate(
                        estimation.losses,
                        estimation.lengths,
                        horizon,
                        n_actions,
                        error_outer=estimation.error_outer,
                    )
                reward = float(evaluation.returns.mean())
                history.append(
                    IterationRecord(
                        iteration=n,
                        demonstrations=demonstrations,
                        extra_rollouts=extra_rollouts,
                        samples=len(dataset),
                        beta=behaviour.beta,
                        epsilon=behaviour.epsilon,
                        reward=reward,
                        reward_std=float(evaluation.returns.std()),
                        normalized_reward=_normalise(reward, supervisor_return),
                        surrogate_loss=float(evaluation.losses.mean()),
                        surrogate_loss_rate=float(
                            (evaluation.losses / np.maximum(evaluation.lengths, 1)).mean()
                        ),
                        estimated_loss=estimate.j_hat if estimate is not None else math.nan,
                        noise_trace=behaviour.noise_trace,
                        success_rate=success(evaluation.returns),
                    )
                )
                previous = behaviour
                advance()
    finally:
        if owned:
            collector.close()
    return Run(history, fitted, dataset, supervisor_return, method, seed)


def _supervisor_return(supervisor, horizon: int, rollouts_count: int, rollouts) -> float:
    """The deterministic supervisor's expected return: exact if it can say, else sampled."""
    exact = getattr(supervisor, "expected_return", None)
    if callable(exact):
        return float(exact(horizon))
    batch = rollouts(0, Purpose.REFERENCE, rollouts_count, Behaviour(), None, False)
    return float(batch.returns.mean())


def _normalise(reward: float, supervisor_return: float) -> float:
    if supervisor_return <= 0:
        warnings.warn(
            f"the supervisor's expected return is {supervisor_return:.4g} <= 0, so the "
            "normalised reward (reward / supervisor return) is undefined; it is NaN",
            RuntimeWarning,
            stacklevel=3,
        )
        return math.nan
    return reward / supervisor_return


class _progress:
    """A rich progress bar over iterations, or nothing."""

    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self.enabled, self.total, self.label = enabled, total, label

    def __enter__(self) -> Callable[[], None]:
        if not self.enabled:
            return lambda: None
        from rich.progress import Progress

        self._bar = Progress(transient=True)
        self._bar.__enter__()
        task = self._bar.add_task(f"{self.label}: iterations", total=self.total)
        return lambda: self._bar.advance(task)

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self._bar.__exit__(*exc)
