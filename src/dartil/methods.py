"""The paper's methods: who acts while data is collected, and how that is updated.

Every method is the same loop (:func:`dartil.train`); a method only says, for each
iteration, which :class:`Behaviour` collects the data:

=================  ==============================================  =========================
method             who acts at each step                           update after each fit
=================  ==============================================  =========================
BehaviorCloning    the supervisor                                  none
DAgger(beta)       the supervisor w.p. beta_n, else the learner     n -> beta_{n+1}
Mixture(0.5)       the supervisor w.p. 0.5, else the learner        none ("50/50")
FixedNoise(eps)    the eps-greedy supervisor                        none
DART(eps0, C)      the eps-greedy supervisor                        eps <- J_hat / T (Alg. 2)
=================  ==============================================  =========================

Continuous actions (a ``Box`` action space; the CoRL 2017 version of DART). BC, DAgger and
50/50 work unchanged with a regressor. ``FixedNoise(covariance=Sigma)`` executes
``N(pi*(x), Sigma)`` clipped to the bounds, and ``DART`` with a Box space sets Sigma from
the learner's errors after each fit (see :class:`DART`). :func:`dartil.train` calls
:meth:`Method.for_action_space`, which picks the discrete or the continuous form from the
env's action space, or refuses clearly (eps-greedy noise on a Box, Gaussian noise on a
Discrete).

Iteration 0 is the initialisation (Sec. 6.1): one demonstration (``initial_demonstrations``
in :func:`dartil.train`) of the deterministic supervisor for BC, DAgger and 50/50, and of
the eps_0-noisy supervisor for the noise methods. Iterations ``n >= 1`` each collect a
batch of ``M`` rollouts. DAgger's schedule is indexed by the same ``n``, so its default
indicator schedule ``beta_n = 1[n == 0]`` is "the supervisor only in the first iteration,
the learner only afterwards" and ``beta ** 0 = 1`` makes every exponential schedule agree.

The label is always the supervisor's intended action; methods never change it.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from dartil.noise import validate_covariance, validate_epsilon

__all__ = [
    "DART",
    "BehaviorCloning",
    "Behaviour",
    "DAgger",
    "Exponential",
    "FixedNoise",
    "Indicator",
    "Method",
    "Mixture",
    "SurrogateEstimate",
]


@dataclass(frozen=True)
class Behaviour:
    """The behaviour policy of one iteration's rollouts.

    At each step the supervisor acts with probability ``beta`` (else the learner acts), and
    when it acts its intended action is replaced with probability ``epsilon`` by one of the
    other actions (eps-greedy, Sec. 5.1), or, for continuous actions, perturbed by Gaussian
    noise of ``covariance`` Sigma (a ``(d, d)`` array; None for none).
    """

    beta: float = 1.0
    epsilon: float = 0.0
    covariance: np.ndarray | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        validate_epsilon(self.beta, "beta")
        validate_epsilon(self.epsilon, "epsilon")
        if self.covariance is not None:
            if self.epsilon > 0:
                raise ValueError("a behaviour has eps-greedy or Gaussian noise, not both")
            object.__setattr__(self, "covariance", validate_covariance(self.covariance))

    @property
    def needs_learner(self) -> bool:
        return self.beta < 1.0

    @property
    def noise_trace(self) -> float:
        """tr(Sigma) of the Gaussian noise (0 without)."""
        return 0.0 if self.covariance is None else float(np.trace(self.covariance))


@dataclass(frozen=True)
class SurrogateEstimate:
    """The surrogate loss J of C learner rollouts, the input of DART's update.

    Attributes:
        losses: ``(C,)`` J_c, the number of steps where learner and supervisor disagree
            (for continuous actions, the sum over steps of ``|pi_theta(x) - pi*(x)|^2``).
        lengths: ``(C,)`` T_c, the number of steps of each rollout.
        horizon: T, the full horizon.
        n_actions: K (None for continuous actions).
        error_outer: continuous actions only, ``(C, d, d)``: per rollout the sum over its
            steps of ``e e^T`` with ``e = pi_theta(x) - pi*(x)``.
    """

    losses: np.ndarray
    lengths: np.ndarray
    horizon: int
    n_actions: int | None
    error_outer: np.ndarray | None = field(default=None, compare=False)

    @property
    def j_hat(self) -> float:
        """J_hat = mean_c T J_c / T_c (Sec. 6.2): rollouts that end early are re-weighted.

        The paper prints a sum over c; with the 1/C of Alg. 2 it is this mean.
        """
        lengths = np.maximum(np.asarray(self.lengths, dtype=float), 1.0)
        return float(np.mean(self.horizon * np.asarray(self.losses) / lengths))

    @property
    def covariance(self) -> np.ndarray:
        """Sigma_hat = (1/T) E[sum_t e_t e_t^T], each rollout re-weighted to the horizon.

        A rollout of T_c steps counts as ``(T / T_c) sum_t e_t e_t^T``, as J_hat does, so
        Sigma_hat = mean_c (1/T_c) sum_t e_t e_t^T: the learner's mean per-step error
        covariance (about its zero mean: the second moment, as in the CoRL version).
        """
        if self.error_outer is None:
            raise ValueError("this estimate has no error covariances (discrete actions)")
        lengths = np.maximum(np.asarray(self.lengths, dtype=float), 1.0)
        return np.mean(np.asarray(self.error_outer) / lengths[:, None, None], axis=0)


class Method(ABC):
    """Base class: a method maps an iteration to its :class:`Behaviour`.

    Attributes:
        estimation_rollouts: C, the learner rollouts the method needs after each fit to
            choose the next behaviour (DART's policy evaluation); 0 for the others.
    """

    estimation_rollouts: int = 0
    #: Whether the method injects noise (eps-greedy, or Gaussian for continuous actions).
    uses_noise: bool = False

    def for_action_space(self, space: gym.Space) -> Method:
        """This method in the form for ``space`` (Discrete or Box), or a clear ValueError."""
        if not isinstance(space, gym.spaces.Discrete | gym.spaces.Box):
            raise ValueError(f"{self.name} needs a Discrete or a Box action space, got {space}")
        return self

    def estimation_behaviour(self, behaviour: Behaviour) -> Behaviour:
        """Who acts in the C estimation rollouts after iteration ``behaviour``'s fit.

        The learner alone (Alg. 2's policy evaluation), by default.
        """
        return Behaviour(beta=0.0)

    @abstractmethod
    def behaviour(
        self, iteration: int, previous: Behaviour | None, estimate: SurrogateEstimate | None
    ) -> Behaviour:
        """The behaviour of ``iteration``.

        Args:
            iteration: n, 0 for the initial demonstration.
            previous: the behaviour of iteration n - 1 (None at n = 0).
            estimate: the surrogate loss of the learner fitted after iteration n - 1, when
                :meth:`estimates_after` asked for one (else None).
        """

    def estimates_after(self, iteration: int) -> bool:
        """Whether the learner fitted after ``iteration`` is rolled out C times for J_hat."""
        return self.estimation_rollouts > 0

    @property
    def name(self) -> str:
        return type(self).__name__


# -- beta schedules -------------------------------------------------------------------------
@dataclass(frozen=True)
class Indicator:
    """beta_n = 1 if n == 0 else 0: the supervisor only in the first iteration (Sec. 6.1)."""

    def __call__(self, iteration: int) -> float:
        return 1.0 if iteration == 0 else 0.0


@dataclass(frozen=True)
class Exponential:
    """beta_n = base ** n (Alg. 1); ``Exponential(0.0)`` equals the indicator schedule."""

    base: float

    def __post_init__(self) -> None:
        validate_epsilon(self.base, "beta")

    def __call__(self, iteration: int) -> float:
        return 1.0 if iteration == 0 else float(self.base) ** iteration


# -- the methods ----------------------------------------------------------------------------
@dataclass(frozen=True)
class BehaviorCloning(Method):
    """Supervised learning on demonstrations of the deterministic supervisor (Sec. 3.1)."""

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        return Behaviour(beta=1.0, epsilon=0.0)

    @property
    def name(self) -> str:
        return "BC"


@dataclass(frozen=True)
class DAgger(Method):
    """DAgger (Alg. 1): the supervisor acts w.p. beta_n at each step, else the learner.

    Args:
        beta: the schedule, a callable ``n -> beta_n``, or a number ``b`` for the
            exponential schedule ``b ** n``. Defaults to the indicator ``1[n == 0]``, the
            paper's best.
    """

    beta: Callable[[int], float] | float = field(default_factory=Indicator)

    def __post_init__(self) -> None:
        if not callable(self.beta):
            object.__setattr__(self, "beta", Exponential(validate_epsilon(self.beta, "beta")))

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        if iteration == 0:
            # Every schedule starts from the deterministic supervisor's demonstration.
            return Behaviour(beta=1.0)
        beta = self.beta(iteration)
        return Behaviour(beta=validate_epsilon(beta, f"beta (schedule value at n={iteration})"))

    @property
    def name(self) -> str:
        if isinstance(self.beta, Indicator):
            return "DAgger"
        if isinstance(self.beta, Exponential):
            return f"DAgger(beta={self.beta.base:g})"
        return f"DAgger({self.beta!r})"


@dataclass(frozen=True)
class Mixture(Method):
    """The '50/50' baseline: a constant per-step mixture of supervisor and learner.

    Iteration 0 is the deterministic supervisor's demonstration, as for DAgger.
    """

    beta: float = 0.5

    def __post_init__(self) -> None:
        validate_epsilon(self.beta, "beta")

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        return Behaviour(beta=1.0 if iteration == 0 else self.beta)

    @property
    def name(self) -> str:
        return "50/50" if self.beta == 0.5 else f"Mixture({self.beta:g})"


def _check_discrete(method: Method, space: gym.Space) -> None:
    if not isinstance(space, gym.spaces.Discrete):
        raise ValueError(
            f"{method.name} injects epsilon-greedy noise, which needs a discrete action "
            f"space; the env's action space is {space} (give a covariance for Gaussian noise)"
        )


def _box_dimension(method: Method, space: gym.Space) -> int:
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(
            f"{method.name} injects Gaussian noise, which needs a continuous action space "
            f"(a 1-d Box); the env's action space is {space}"
        )
    return int(space.shape[0])


@dataclass(frozen=True)
class FixedNoise(Method):
    """The noisy supervisor with fixed noise in every iteration (Figs. 2A, 5).

    Args:
        epsilon: eps-greedy noise, for a discrete action space.
        covariance: Gaussian noise N(pi*(x), Sigma) for a continuous one: a ``(d, d)``
            matrix, a length-d diagonal, or a number (isotropic, ``v I``). Give one of the
            two; with neither, ``epsilon = 0`` (no noise).
    """

    epsilon: float | None = None
    covariance: object = field(default=None, compare=False)
    uses_noise = True

    def __post_init__(self) -> None:
        if self.epsilon is not None and self.covariance is not None:
            raise ValueError("FixedNoise takes an epsilon or a covariance, not both")
        if self.epsilon is not None:
            validate_epsilon(self.epsilon)
        elif self.covariance is None:
            object.__setattr__(self, "epsilon", 0.0)
        elif np.ndim(self.covariance) == 0:
            validate_covariance(self.covariance, 1)  # a number: expanded to v I once bound
        else:
            object.__setattr__(self, "covariance", validate_covariance(self.covariance))

    def for_action_space(self, space: gym.Space) -> Method:
        if self.covariance is None:
            _check_discrete(self, space)
            return self
        dimension = _box_dimension(self, space)
        sigma = validate_covariance(self.covariance, dimension)
        return dataclasses.replace(self, covariance=sigma)

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        if self.covariance is not None:
            return Behaviour(beta=1.0, covariance=self.covariance)
        return Behaviour(beta=1.0, epsilon=self.epsilon)

    @property
    def name(self) -> str:
        if self.covariance is not None:
            if np.ndim(self.covariance) == 0:
                return f"Fixed(Sigma={float(self.covariance):g} I)"
            return f"Fixed(tr Sigma={np.trace(self.covariance):.3g})"  # a (d, d) array
        return f"Fixed(eps={self.epsilon:g})"


@dataclass(frozen=True)
class DART(Method):
    """DART (Alg. 2): the eps-greedy supervisor, eps set from the learner's surrogate loss.

    After the fit of every iteration n >= 1, C learner rollouts estimate J_hat (re-weighted
    to the full horizon for rollouts that end early) and

        eps_{n+1} = min(J_hat / T, (K - 1) / K)        # Alg. 2, last line; Eq. 4

    the closed-form maximiser of the approximate bound (Eq. 4); eps never needs to exceed
    (K - 1) / K, where the supervisor's actions are uniformly random. The initial
    demonstration (n = 0) and the first batch (n = 1) use ``epsilon0``, as Alg. 2 starts
    its loop with eps_0.

    Continuous actions (a Box space; the CoRL 2017 version): the supervisor's action is
    perturbed as N(pi*(x), Sigma), clipped to the bounds. Iterations 0 and 1 use
    ``covariance0`` (default zero: noise-free demonstrations). After the fit of every
    iteration n >= 1, C rollouts *of the noisy supervisor* (Sigma_n, the learner queried
    but not acting, and the rollouts kept out of the training data, so the estimate is not
    biased by the fit) give

        Sigma_{n+1} = (1/T) E[sum_t (pi_theta(x_t) - pi*(x_t)) (pi_theta(x_t) - pi*(x_t))^T]

    (:attr:`SurrogateEstimate.covariance`), then, with ``isotropic``, ``(tr Sigma / d) I``,
    and with a ``trace_budget`` alpha, ``alpha Sigma / (T tr Sigma)`` (the total variance
    over the horizon, ``T tr Sigma``, is then alpha).

    Args:
        epsilon0: eps_0, in [0, 1] (discrete actions; default 0.5).
        estimation_rollouts: C, the rollouts per estimate (5 in Sec. 6.1, 10 in
            Sec. 6.2); they are extra supervisor queries, counted in ``extra_rollouts``.
        covariance0: Sigma_0 (continuous actions): a matrix, diagonal, or number.
        trace_budget: alpha (continuous actions), or None to use the estimate as it is.
        isotropic: use a multiple of the identity with the estimate's trace.
    """

    epsilon0: float | None = None
    estimation_rollouts: int = 5
    covariance0: object = field(default=None, compare=False)
    trace_budget: float | None = None
    isotropic: bool = False
    uses_noise = True

    def __post_init__(self) -> None:
        if self.epsilon0 is not None:
            validate_epsilon(self.epsilon0, "epsilon0")
        c = self.estimation_rollouts
        if isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 1:
            raise ValueError(f"estimation_rollouts must be a positive integer, got {c!r}")
        if self.trace_budget is not None and not (
            np.isfinite(self.trace_budget) and self.trace_budget > 0
        ):
            raise ValueError(
                f"trace_budget must be a positive number or None, got {self.trace_budget!r}"
            )
        if self.continuous and self.epsilon0 is not None:
            raise ValueError(
                "DART takes epsilon0 (discrete actions) or covariance0 / trace_budget / "
                "isotropic (continuous actions), not both"
            )

    @property
    def continuous(self) -> bool:
        """Whether the Gaussian form was asked for (its parameters were given)."""
        return self.covariance0 is not None or self.trace_budget is not None or self.isotropic

    def for_action_space(self, space: gym.Space) -> Method:
        if isinstance(space, gym.spaces.Box) and self.epsilon0 is None:
            dimension = _box_dimension(self, space)
            sigma0 = 0.0 if self.covariance0 is None else self.covariance0
            return dataclasses.replace(
                self, covariance0=validate_covariance(sigma0, dimension, "covariance0")
            )
        if self.continuous:
            _box_dimension(self, space)
        _check_discrete(self, space)
        return self

    def estimates_after(self, iteration: int) -> bool:
        # eps_0 covers iterations 0 and 1; the first update follows the first batch's fit.
        return iteration >= 1

    def estimation_behaviour(self, behaviour: Behaviour) -> Behaviour:
        if self.covariance0 is not None:
            return behaviour  # the noisy supervisor itself (the CoRL version)
        return Behaviour(beta=0.0)

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        if self.covariance0 is not None:
            if iteration <= 1 or estimate is None:
                return Behaviour(beta=1.0, covariance=self.covariance0)
            return Behaviour(beta=1.0, covariance=self._next_covariance(estimate))
        epsilon0 = 0.5 if self.epsilon0 is None else self.epsilon0
        if iteration <= 1 or estimate is None:
            return Behaviour(beta=1.0, epsilon=epsilon0)
        ceiling = (estimate.n_actions - 1) / estimate.n_actions
        return Behaviour(beta=1.0, epsilon=min(estimate.j_hat / estimate.horizon, ceiling))

    def _next_covariance(self, estimate: SurrogateEstimate) -> np.ndarray:
        sigma = estimate.covariance
        trace = float(np.trace(sigma))
        if self.isotropic:
            sigma = np.eye(len(sigma)) * trace / len(sigma)
        if self.trace_budget is not None and trace > 0:
            sigma = self.trace_budget * sigma / (estimate.horizon * trace)
        return sigma

    @property
    def name(self) -> str:
        if self.continuous:
            return "DART(Gaussian" + (", isotropic" if self.isotropic else "") + ")"
        if self.epsilon0 is None:
            return "DART"  # its form is picked from the env's action space
        return f"DART(eps0={self.epsilon0:g})"
