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

Iteration 0 is the initialisation (Sec. 6.1): one demonstration (``initial_demonstrations``
in :func:`dartil.train`) of the deterministic supervisor for BC, DAgger and 50/50, and of
the eps_0-noisy supervisor for the noise methods. Iterations ``n >= 1`` each collect a
batch of ``M`` rollouts. DAgger's schedule is indexed by the same ``n``, so its default
indicator schedule ``beta_n = 1[n == 0]`` is "the supervisor only in the first iteration,
the learner only afterwards" and ``beta ** 0 = 1`` makes every exponential schedule agree.

The label is always the supervisor's intended action; methods never change it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dartil.noise import validate_epsilon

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
    other actions (eps-greedy, Sec. 5.1).
    """

    beta: float = 1.0
    epsilon: float = 0.0

    def __post_init__(self) -> None:
        validate_epsilon(self.beta, "beta")
        validate_epsilon(self.epsilon, "epsilon")

    @property
    def needs_learner(self) -> bool:
        return self.beta < 1.0


@dataclass(frozen=True)
class SurrogateEstimate:
    """The surrogate loss J of C learner rollouts, the input of DART's update.

    Attributes:
        losses: ``(C,)`` J_c, the number of steps where learner and supervisor disagree.
        lengths: ``(C,)`` T_c, the number of steps of each rollout.
        horizon: T, the full horizon.
        n_actions: K.
    """

    losses: np.ndarray
    lengths: np.ndarray
    horizon: int
    n_actions: int

    @property
    def j_hat(self) -> float:
        """J_hat = mean_c T J_c / T_c (Sec. 6.2): rollouts that end early are re-weighted.

        The paper prints a sum over c; with the 1/C of Alg. 2 it is this mean.
        """
        lengths = np.maximum(np.asarray(self.lengths, dtype=float), 1.0)
        return float(np.mean(self.horizon * np.asarray(self.losses) / lengths))


class Method(ABC):
    """Base class: a method maps an iteration to its :class:`Behaviour`.

    Attributes:
        estimation_rollouts: C, the learner rollouts the method needs after each fit to
            choose the next behaviour (DART's policy evaluation); 0 for the others.
    """

    estimation_rollouts: int = 0
    #: Whether the method injects eps-greedy noise (and so needs a discrete action space).
    uses_noise: bool = False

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


@dataclass(frozen=True)
class FixedNoise(Method):
    """The eps-greedy supervisor with a fixed epsilon in every iteration (Figs. 2A, 5)."""

    epsilon: float = 0.0
    uses_noise = True

    def __post_init__(self) -> None:
        validate_epsilon(self.epsilon)

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        return Behaviour(beta=1.0, epsilon=self.epsilon)

    @property
    def name(self) -> str:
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

    Args:
        epsilon0: eps_0, in [0, 1].
        estimation_rollouts: C, the learner rollouts per estimate (5 in Sec. 6.1, 10 in
            Sec. 6.2); they are extra supervisor queries, counted in ``extra_rollouts``.
    """

    epsilon0: float = 0.5
    estimation_rollouts: int = 5
    uses_noise = True

    def __post_init__(self) -> None:
        validate_epsilon(self.epsilon0, "epsilon0")
        c = self.estimation_rollouts
        if isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 1:
            raise ValueError(f"estimation_rollouts must be a positive integer, got {c!r}")

    def estimates_after(self, iteration: int) -> bool:
        # eps_0 covers iterations 0 and 1; the first update follows the first batch's fit.
        return iteration >= 1

    def behaviour(self, iteration, previous, estimate) -> Behaviour:
        if iteration <= 1 or estimate is None:
            return Behaviour(beta=1.0, epsilon=self.epsilon0)
        ceiling = (estimate.n_actions - 1) / estimate.n_actions
        return Behaviour(beta=1.0, epsilon=min(estimate.j_hat / estimate.horizon, ceiling))

    @property
    def name(self) -> str:
        return f"DART(eps0={self.epsilon0:g})"
