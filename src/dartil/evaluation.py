"""A saved policy's return on fresh episodes, normalised as :func:`dartil.train`
normalises: :func:`evaluate_policy` (``dartil evaluate`` runs it).

The episodes' seeds are ``episode_seeds(seed, 0, EVALUATE, episodes)``: the same seed,
the same episodes, on any backend. The supervisor (and, under the ``"random"`` rule, a
uniformly random policy) runs on the same episodes, so the normalised reward compares
like with like. Under the default ``"auto"`` rule the paper's R / R_sup applies where
R_sup > 0, and (R - R_random) / (R_sup - R_random) elsewhere (Pendulum's and Reacher's
returns are negative: their ratio would read a policy 8 times worse than its supervisor
as 7.8).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.backends import BackendConfig, make_backend
from dartil.envs.probe import horizon_of
from dartil.methods import Behavior
from dartil.noise import Gaussian, uniform_noise
from dartil.results import normalization_rule, normalize
from dartil.rollout import Purpose, RolloutRequest, action_space_of, episode_seeds
from dartil.run_config import NORMALIZATIONS
from dartil.supervisors import as_supervisor, unclipped
from dartil.validation import count, positive_int

__all__ = ["Evaluation", "evaluate_policy", "reference_returns", "supervisor_under_noise"]


@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate_policy` measured.

    Attributes:
        returns: the policy's return in each episode.
        supervisor_return: the supervisor's mean return on the same episodes (NaN
            without a supervisor).
        random_return: a uniformly random policy's mean return on them (NaN unless the
            ``"random"`` rule applies).
        normalization: the rule applied: ``"supervisor"``, ``"random"`` or None.
        normalized: the normalised mean return (NaN without a supervisor).
    """

    returns: np.ndarray
    supervisor_return: float = math.nan
    random_return: float = math.nan
    normalization: str | None = None
    normalized: float = math.nan

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def sem(self) -> float:
        """The standard error of the mean return (0 for one episode)."""
        n = len(self.returns)
        return float(np.std(self.returns, ddof=1) / math.sqrt(n)) if n > 1 else 0.0


def evaluate_policy(
    policy: Any,
    make_env: Callable[[], gym.Env],
    episodes: int = 20,
    seed: int = 0,
    *,
    supervisor: Any = None,
    normalization: str = "auto",
    backend: str | BackendConfig = "serial",
) -> Evaluation:
    """The return of ``policy`` (a :class:`dartil.Policy`, :func:`dartil.load_policy`'s,
    or any object with ``act(observations, envs)``) acting alone in ``episodes`` fresh
    episodes of the env ``make_env`` makes, from root ``seed``; with a ``supervisor``,
    normalised by its return on the same episodes under ``normalization`` (as
    :func:`dartil.train`'s)."""
    episodes = positive_int("episodes", episodes)
    seed = count("seed", seed, minimum=0)
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    request = _request(policy, make_env, episodes, seed)
    returns = _returns(make_env, policy, request, backend)
    if supervisor is None:
        return Evaluation(returns)
    supervisor = as_supervisor(supervisor)
    expert = float(_returns(make_env, supervisor, request, backend).mean())
    rule = normalization_rule(normalization, expert)
    random = math.nan
    if rule == "random":
        noise = uniform_noise(request.action_space)
        randomly = dataclasses.replace(request, behavior=Behavior(1.0, noise))
        random = float(_returns(make_env, supervisor, randomly, backend).mean())
    normalized = normalize(float(np.mean(returns)), expert, random)
    return Evaluation(returns, expert, random, rule, normalized)


def reference_returns(
    supervisor: Any, make_env: Callable[[], gym.Env], episodes: int = 100, seed: int = 0
) -> tuple[float, float]:
    """(a uniformly random policy's, the supervisor's) mean return on ``episodes`` fresh
    episodes, as :func:`evaluate_policy` measures them: Minari's ``ref_min_score`` and
    ``ref_max_score`` (``dartil dataset export --format minari --supervisor ...``)."""
    episodes = positive_int("episodes", episodes)
    supervisor = as_supervisor(supervisor)
    request = _request(supervisor, make_env, episodes, count("seed", seed, minimum=0))
    expert = float(_returns(make_env, supervisor, request, "serial").mean())
    randomly = dataclasses.replace(
        request, behavior=Behavior(1.0, uniform_noise(request.action_space))
    )
    return float(_returns(make_env, supervisor, randomly, "serial").mean()), expert


def supervisor_under_noise(
    supervisor: Any,
    make_env: Callable[[], gym.Env],
    covariance,
    episodes: int = 20,
    seed: int = 0,
    *,
    raw_actions: bool = False,
    backend: str | BackendConfig = "serial",
) -> Evaluation:
    """The return of a continuous ``supervisor`` executing its actions with Gaussian noise
    N(0, ``covariance``), as DART's collection executes them, beside its noise-free return
    on the same episodes (``supervisor_return``; ``normalized`` is their ratio).

    ``raw_actions`` picks the convention as :func:`dartil.train`'s does: False adds the
    noise to the supervisor's clipped action and clips the sum (dartil's default); True
    adds it to the raw action and clamps only what reaches the env (the authors' MuJoCo
    convention). An expert's own training noise is
    :meth:`~dartil.experts.ExpertPolicy.training_covariance`
    (``dartil expert eval ENV --noise training``).
    """
    episodes = positive_int("episodes", episodes)
    supervisor = as_supervisor(unclipped(supervisor) if raw_actions else supervisor)
    request = _request(supervisor, make_env, episodes, count("seed", seed, minimum=0))
    if not isinstance(request.action_space, gym.spaces.Box):
        raise ValueError(
            f"supervisor_under_noise is for a continuous action space (a Box), got "
            f"{request.action_space}"
        )
    request = dataclasses.replace(request, raw_actions=raw_actions, clip_supervisor=not raw_actions)
    noise_free = float(_returns(make_env, supervisor, request, backend).mean())
    noisy = dataclasses.replace(request, behavior=Behavior(1.0, Gaussian(covariance)))
    returns = _returns(make_env, supervisor, noisy, backend)
    return Evaluation(
        returns,
        noise_free,
        normalization="supervisor",
        normalized=normalize(float(returns.mean()), noise_free, math.nan),
    )


def _request(policy, make_env, episodes: int, seed: int) -> RolloutRequest:
    """The episodes' request, from one probe of the env (which also checks the policy's
    spaces against it, where the policy can)."""
    probe = make_env()
    try:
        check = getattr(policy, "check_env", None)
        if callable(check):
            check(probe)
        space, horizon = action_space_of(probe.action_space), horizon_of(probe)
    finally:
        probe.close()
    seeds = episode_seeds(seed, 0, Purpose.EVALUATE, episodes)
    # (a regressor's actions just past a bound are clipped to it, not refused)
    return RolloutRequest(seeds, Behavior(), horizon, space, record=False, clip_supervisor=True)


def _returns(make_env, actor, request: RolloutRequest, backend) -> np.ndarray:
    """The returns of ``actor`` (anything with ``act(observations, envs)``: a policy, a
    supervisor) acting in ``request``'s episodes on ``backend``."""
    collector = make_backend(backend)
    collector.start(make_env, as_supervisor(actor))
    try:
        return collector.rollouts(request).returns
    finally:
        collector.close()
