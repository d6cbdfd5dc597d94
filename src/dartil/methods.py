"""The paper's methods: who acts while data is collected, and how that is updated.

Every method is the same loop (:func:`dartil.train`); a method only says, for each
iteration, which :class:`Behavior` collects the data:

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
the learner's errors after each fit (see :class:`DART`). The noise itself is a
:class:`dartil.noise.Noise` object (eps-greedy or Gaussian) that owns its update; the
methods never branch on the kind of action space. :func:`dartil.train` calls
:meth:`Method.for_action_space`, which binds the method's noise to the env's action space
(a DART given no parameters picks the family of that space), or refuses clearly
(eps-greedy noise on a Box, Gaussian noise on a Discrete).

The methods are registered by name in :data:`METHODS` (``"bc"``, ``"dagger"``,
``"mixture"``, ``"fixed"``, ``"dart"``); :func:`make_method` builds one from its name and
keyword arguments, which is how the command line and the experiment specs name them.

Iteration 0 is the initialisation (Sec. 6.1): one demonstration (``initial_demonstrations``
in :func:`dartil.train`) of the deterministic supervisor for BC, DAgger and 50/50, and of
the eps_0-noisy supervisor for the noise methods. Iterations ``n >= 1`` each collect a
batch of ``M`` rollouts. DAgger's schedule is indexed by the same ``n``, so its default
indicator schedule ``beta_n = 1[n == 0]`` is "the supervisor only in the first iteration,
the learner only afterwards" and ``beta ** 0 = 1`` makes every exponential schedule agree.

The label is always the supervisor's intended action; methods never change it.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import KW_ONLY, InitVar, dataclass, field, replace
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from dartil.estimates import (
    DEFAULT_C,
    SOURCES,
    EstimateSource,
    ExtraRollouts,
    Freeze,
    UpdateSchedule,
    source_of,
)
from dartil.gates import ClassifierGate, DiscrepancyGate, EnsembleGate, Gate, ThriftyGate
from dartil.noise import (
    EpsilonGreedy,
    Gaussian,
    Noise,
    SurrogateEstimate,
    noise_free,
    random_covariance,
)
from dartil.validation import iteration_schedule, positive_int, positive_number, probability

__all__ = [
    "BETA_SCHEDULES",
    "DART",
    "METHODS",
    "PAPER_METHODS",
    "Behavior",
    "BehaviorCloning",
    "DAgger",
    "EnsembleDAgger",
    "Exponential",
    "FixedNoise",
    "GateFit",
    "HGDAgger",
    "Indicator",
    "LazyDAgger",
    "Method",
    "Mixture",
    "SafeDAgger",
    "Squared",
    "SurrogateEstimate",
    "ThriftyDAgger",
    "Transitions",
    "make_method",
]


@dataclass(frozen=True)
class Behavior:
    """The behaviour policy of one iteration's rollouts: beta and one noise, or a gate.

    At each step the supervisor acts with probability ``beta`` (else the learner acts), and
    when it acts its intended action goes through ``noise`` (a :class:`dartil.noise.Noise`:
    eps-greedy for a discrete action space, Gaussian for a continuous one; None for none).
    With a ``gate`` (:class:`dartil.gates.Gate`) the learner acts unless the gate says the
    supervisor takes over (``beta`` is then unused): the gated interactive methods.
    """

    beta: float = 1.0
    noise: Noise | None = None
    gate: Gate | None = None

    def __post_init__(self) -> None:
        probability("beta", self.beta)
        if self.noise is not None and not isinstance(self.noise, Noise):
            raise TypeError(
                "noise must be a dartil.noise.Noise (EpsilonGreedy(eps), Gaussian(Sigma)) "
                f"or None, got {self.noise!r}"
            )
        if self.gate is not None and not isinstance(self.gate, Gate):
            raise TypeError(f"gate must be a dartil.gates.Gate or None, got {self.gate!r}")

    @property
    def needs_learner(self) -> bool:
        return self.beta < 1.0 or self.gate is not None

    def noise_in(self, space: gym.Space) -> Noise:
        """The behaviour's noise bound to ``space`` (the family's noise-free one if None)."""
        return noise_free(space) if self.noise is None else self.noise.bind(space)

    @property
    def levels(self) -> dict[str, float]:
        """The noise levels a record shows: ``epsilon`` and ``noise_trace`` (0 without)."""
        levels = {"epsilon": 0.0, "noise_trace": 0.0, "deviation_rate": 0.0}
        return {**levels, **(self.noise.levels if self.noise else {})}

    @property
    def epsilon(self) -> float:
        return self.levels["epsilon"]

    @property
    def noise_trace(self) -> float:
        """tr(Sigma) of the Gaussian noise (0 without)."""
        return self.levels["noise_trace"]


class Method(ABC):
    """Base class: a method maps an iteration to its :class:`Behavior`.

    Attributes:
        uses_noise: whether the method injects noise into the supervisor's actions.
    """

    uses_noise: bool = False
    #: Where the estimate that chooses the next behaviour comes from
    #: (:mod:`dartil.estimates`); None: the method makes none.
    estimation: EstimateSource | None = None
    #: Whether a gate decides who acts and only the supervisor's steps are labelled
    #: (the gated interactive family; :meth:`fit_gate` fits the gate after each fit).
    gated: ClassVar[bool] = False
    #: Whether the loop keeps every training step for :meth:`fit_gate` (``GateFit``'s
    #: ``transitions``; ThriftyDAgger's risk model learns from the learner's too).
    keeps_transitions: ClassVar[bool] = False

    def for_action_space(self, space: gym.Space, seed: int = 0) -> Method:
        """This method in the form for ``space`` (Discrete or Box), or a clear ValueError.

        ``seed`` is the run's root seed: a method whose noise is drawn once per run
        (:class:`FixedNoise`'s ``random_trace``) draws it from there, so a trial's noise is
        its seed's.
        """
        noise_free(space)  # refuses spaces no noise family acts on
        return self

    def estimation_behavior(self, behavior: Behavior) -> Behavior:
        """Who acts in the C estimation rollouts after iteration ``behavior``'s fit.

        The learner alone (Alg. 2's policy evaluation), by default.
        """
        return Behavior(beta=0.0)

    @abstractmethod
    def behavior(self, iteration: int, estimate: SurrogateEstimate | None) -> Behavior:
        """The behaviour of ``iteration``.

        Args:
            iteration: n, 0 for the initial demonstration.
            estimate: the surrogate loss of the learner fitted after iteration n - 1, when
                :meth:`estimates_after` asked for one (else None).
        """

    def estimates_after(self, iteration: int) -> bool:
        """Whether the learner fitted after ``iteration`` is estimated (its
        :attr:`estimation` then says from what)."""
        return self.estimation is not None

    def updates_actor(self, iteration: int) -> bool:
        """Whether the learner fitted after ``iteration`` acts in the rollouts from
        iteration + 1 on (where a method lets the learner act). Always, by default; where
        not, the acting learner stays the last one that did."""
        return True

    def needs_fit_after(self, iteration: int) -> bool:
        """Whether collecting iteration + 1 needs the learner fitted after ``iteration``:
        the learner acts in it (DAgger, 50/50), or its behaviour comes from that learner's
        errors (DART's updates). Where not, the loop fits only at the iterations it
        evaluates (``Budget.evaluate_at``): off-policy stretches need no learner. Always,
        by default (a method of one's own is fitted every iteration)."""
        return True

    def refits(self, iteration: int, estimate: SurrogateEstimate | None) -> bool:
        """Whether the loop fits a new learner after collecting ``iteration`` (n >= 1;
        iteration 0 always fits). Where it does not, the last learner is kept: it acts in
        the next rollouts, it is evaluated again, and no new estimate is made (so the
        behaviour that ``estimate`` set stays). Always, by default."""
        return True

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
        probability("beta", self.base)

    def __call__(self, iteration: int) -> float:
        return 1.0 if iteration == 0 else float(self.base) ** iteration


@dataclass(frozen=True)
class Squared:
    """beta_1 = base, then beta <- beta^2 each iteration: beta_n = base ** (2 ** (n - 1))
    (the CoRL version's MuJoCo DAgger, ``test_dagger.py``: ``beta = beta * beta``)."""

    base: float

    def __post_init__(self) -> None:
        probability("beta", self.base)

    def __call__(self, iteration: int) -> float:
        return 1.0 if iteration == 0 else float(self.base) ** (2 ** (iteration - 1))


#: beta schedules by the names a spec or the command line gives (``beta_schedule=``).
BETA_SCHEDULES = {"exponential": Exponential, "squared": Squared}


# -- the methods ----------------------------------------------------------------------------
@dataclass(frozen=True)
class BehaviorCloning(Method):
    """Supervised learning on demonstrations of the deterministic supervisor (Sec. 3.1)."""

    def behavior(self, iteration, estimate) -> Behavior:
        return Behavior(beta=1.0)

    def needs_fit_after(self, iteration: int) -> bool:
        return False  # (the supervisor alone collects)

    @property
    def name(self) -> str:
        return "BC"


@dataclass(frozen=True)
class DAgger(Method):
    """DAgger (Alg. 1): the supervisor acts w.p. beta_n at each step, else the learner.

    Args:
        beta: the schedule, a callable ``n -> beta_n``, or a number ``b`` for the
            exponential schedule ``b ** n`` (or the one ``beta_schedule`` names).
            Defaults to the indicator ``1[n == 0]``, the paper's best.
        beta_schedule: with a number ``beta``: ``"exponential"`` (``b ** n``, Alg. 1) or
            ``"squared"`` (``beta <- beta^2``, the CoRL version's MuJoCo DAgger).
        actor_updates: None (the learner fitted after each iteration acts in the next),
            or the iterations at whose start the acting learner is refit: DAgger-B of the
            CoRL version (``test_dagger_b.py``, ``--update 1 7``). The learner evaluated
            each iteration is fit on all the data as usual.
    """

    beta: Callable[[int], float] | float = field(default_factory=Indicator)
    beta_schedule: str = "exponential"
    actor_updates: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(
                f"beta_schedule must be one of {sorted(BETA_SCHEDULES)}, got {self.beta_schedule!r}"
            )
        if not callable(self.beta):
            schedule = BETA_SCHEDULES[self.beta_schedule]
            object.__setattr__(self, "beta", schedule(probability("beta", self.beta)))
        if self.actor_updates is not None:
            object.__setattr__(
                self, "actor_updates", iteration_schedule("actor_updates", self.actor_updates)
            )

    def updates_actor(self, iteration: int) -> bool:
        # (test_dagger_b.py:65-66: `if i in update: lnr.train()` before iteration i)
        return self.actor_updates is None or iteration + 1 in self.actor_updates

    def needs_fit_after(self, iteration: int) -> bool:
        # (iteration 0's learner acts first, whatever the updates; DAgger-B then only at
        # its updates)
        return iteration == 0 or self.updates_actor(iteration)

    def behavior(self, iteration, estimate) -> Behavior:
        if iteration == 0:
            # Every schedule starts from the deterministic supervisor's demonstration.
            return Behavior(beta=1.0)
        beta = self.beta(iteration)
        return Behavior(beta=probability(f"beta (schedule value at n={iteration})", beta))

    @property
    def name(self) -> str:
        actor = ""
        if self.actor_updates is not None:
            actor = f", actor refit at {', '.join(map(str, self.actor_updates))}"
        if isinstance(self.beta, Indicator):
            return f"DAgger({actor[2:]})" if actor else "DAgger"
        if isinstance(self.beta, Exponential):
            return f"DAgger(beta={self.beta.base:g}{actor})"
        if isinstance(self.beta, Squared):
            return f"DAgger(beta={self.beta.base:g} squared{actor})"
        return f"DAgger({self.beta!r}{actor})"


@dataclass(frozen=True)
class Mixture(Method):
    """The '50/50' baseline: a constant per-step mixture of supervisor and learner.

    Iteration 0 is the deterministic supervisor's demonstration, as for DAgger.
    """

    beta: float = 0.5

    def __post_init__(self) -> None:
        probability("beta", self.beta)

    def behavior(self, iteration, estimate) -> Behavior:
        return Behavior(beta=1.0 if iteration == 0 else self.beta)

    @property
    def name(self) -> str:
        return "50/50" if self.beta == 0.5 else f"Mixture({self.beta:g})"


class _NoisyMethod(Method):
    """A method whose supervisor acts through a noise object (``self.noise``).

    Binding to an action space binds the noise, with an error naming the method when the
    noise's family does not fit the space.
    """

    uses_noise = True
    noise: Noise
    #: The parameter that picks the noise for discrete and for continuous actions (named
    #: where the noise given does not fit the env).
    family_parameters: ClassVar[dict[str, str]] = {}

    def for_action_space(self, space: gym.Space, seed: int = 0) -> Method:
        noise = self.noise
        if not noise.fits(space):
            kind = "discrete" if isinstance(space, gym.spaces.Discrete) else "continuous"
            wanted = self.family_parameters.get(kind)
            hint = f" (for {kind} actions, give {wanted})" if wanted else ""
            raise ValueError(
                f"{self.name} injects {noise.family} noise, which {noise.mismatch(space)}{hint}"
            )
        bound = copy.copy(self)
        object.__setattr__(bound, "noise", self._drawn(noise, space, seed).bind(space))
        return bound

    def _drawn(self, noise: Noise, space: gym.Space, seed: int) -> Noise:
        """The noise this run injects: by default the one given."""
        return noise


def _one_family(method: str, discrete: dict[str, Any], continuous: dict[str, Any]) -> None:
    given = [
        name
        for name, value in {**discrete, **continuous}.items()
        if value is not None and value is not False
    ]
    if any(name in discrete for name in given) and any(name in continuous for name in given):
        raise ValueError(
            f"{method} takes {' / '.join(discrete)} (discrete actions) or "
            f"{' / '.join(continuous)} (continuous actions), not both"
        )


@dataclass(frozen=True)
class FixedNoise(_NoisyMethod):
    """The noisy supervisor with fixed noise in every iteration (Figs. 2A, 5).

    Args:
        epsilon: eps-greedy noise, for a discrete action space.
        covariance: Gaussian noise N(pi*(x), Sigma) for a continuous one: a ``(d, d)``
            matrix, a length-d diagonal, or a number (isotropic, ``v I``). Give one of the
            two; with neither, ``epsilon = 0`` (no noise).
        law: the eps-greedy law, ``"others"`` (the paper's) or ``"uniform"`` (the
            authors' code's; see :class:`dartil.noise.EpsilonGreedy`).
        random_trace: instead of ``covariance``, a random Sigma = W^T W scaled to this
            trace, W's entries i.i.d. N(0, 1) and drawn from the run's seed, so each trial
            has its own (:func:`dartil.noise.random_covariance`; the CoRL version's
            appendix baseline, traces 0.005, 0.5 and 5). W depends on the seed alone, so
            lines of several traces on one trial share it and differ only in size (common
            random numbers; the authors' separate runs drew one W each).
    """

    epsilon: float | None = None
    covariance: object = field(default=None, compare=False)
    law: str = "others"
    random_trace: float | None = None
    noise: Noise = field(init=False, repr=False, compare=False)
    family_parameters: ClassVar[dict[str, str]] = {
        "discrete": "epsilon instead of covariance",
        "continuous": "covariance or random_trace instead of epsilon",
    }

    def __post_init__(self) -> None:
        _one_family(
            "FixedNoise",
            {"epsilon": self.epsilon, "law": None if self.law == "others" else self.law},
            {"covariance": self.covariance, "random_trace": self.random_trace},
        )
        if self.random_trace is not None:
            if self.covariance is not None:
                raise ValueError("FixedNoise takes covariance or random_trace, not both")
            # (checked now; the matrix is drawn once the action space and seed are known)
            positive_number("random_trace", self.random_trace)
            noise = Gaussian(0.0)
        elif self.covariance is None:
            noise = EpsilonGreedy(0.0 if self.epsilon is None else self.epsilon, law=self.law)
            object.__setattr__(self, "epsilon", noise.epsilon)
        else:
            noise = Gaussian(self.covariance)
        object.__setattr__(self, "noise", noise)

    def _drawn(self, noise: Noise, space: gym.Space, seed: int) -> Noise:
        if self.random_trace is None:
            return noise
        # (spawn key 13: a stream of its own, apart from the loop's (n, purpose) ones)
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(13,)))
        return Gaussian(random_covariance(int(space.shape[0]), self.random_trace, rng))

    def behavior(self, iteration, estimate) -> Behavior:
        if self.random_trace is not None and np.ndim(self.noise.covariance) != 2:
            raise RuntimeError(
                f"{self.name} draws its Sigma once bound to a run: call "
                "for_action_space(space, seed) first (dartil.train does)"
            )
        return Behavior(beta=1.0, noise=self.noise)

    def needs_fit_after(self, iteration: int) -> bool:
        return False  # (the noise is fixed: the noisy supervisor alone collects)

    @property
    def name(self) -> str:
        if self.random_trace is not None:
            return f"Fixed(random Sigma, tr={self.random_trace:g})"
        return f"Fixed({self.noise.label})"


@dataclass(frozen=True)
class DART(_NoisyMethod):
    """DART (Alg. 2): the noisy supervisor, its noise set from the learner's surrogate loss.

    Discrete actions (eps-greedy, :class:`dartil.noise.EpsilonGreedy`): after the fit of
    every iteration n >= 1, C learner rollouts estimate J_hat (re-weighted to the full
    horizon for rollouts that end early) and

        eps_{n+1} = min(J_hat / T, (K - 1) / K)        # Alg. 2, last line; Eq. 4

    the closed-form maximiser of the approximate bound (Eq. 4); eps never needs to exceed
    (K - 1) / K, where the supervisor's actions are uniformly random. The initial
    demonstration (n = 0) and the first batch (n = 1) use ``epsilon0``, as Alg. 2 starts
    its loop with eps_0.

    Continuous actions (a Box space; the CoRL 2017 version, :class:`dartil.noise.Gaussian`):
    the supervisor's action is perturbed as N(pi*(x), Sigma), clipped to the bounds.
    Iterations 0 and 1 use ``covariance0`` (default zero: noise-free demonstrations). After
    the fit of every iteration n >= 1, C rollouts *of the noisy supervisor* (Sigma_n, the
    learner queried but not acting, and the rollouts kept out of the training data, so the
    estimate is not biased by the fit) give

        Sigma_{n+1} = (1/T) E[sum_t (pi_theta(x_t) - pi*(x_t)) (pi_theta(x_t) - pi*(x_t))^T]

    (:attr:`SurrogateEstimate.covariance`), then, with ``isotropic``, ``(tr Sigma / d) I``,
    and with a ``trace_budget`` alpha, ``alpha Sigma / (T tr Sigma)`` (the total variance
    over the horizon, ``T tr Sigma``, is then alpha).

    With none of the parameters of either form, the form is picked from the env's action
    space (eps_0 = 0.5 for a discrete one, Sigma_0 = 0 for a continuous one).

    The estimate is three named parts (:mod:`dartil.estimates`): where it comes from
    (``estimation``: Alg. 2's C extra rollouts by default), when it is made
    (``schedule``) and the freeze; the authors' protocols choose other parts
    (``dartil.experiments.specs``). The flat keywords DART took before its parts were
    named still build them, as the figures' specs and ``--method-arg`` give them:
    ``estimation_rollouts`` (C), ``estimate_on`` (``"extra"``, ``"evaluation"`` or
    ``"held-out"``), ``estimation_window``, ``pooled``, ``updates``, ``first_update`` and
    ``freeze_below``; its repr is that flat form, so a run's key is what it was.

    Args:
        epsilon0: eps_0, in [0, 1] (discrete actions; default 0.5).
        covariance0: Sigma_0 (continuous actions): a matrix, diagonal, or number.
        trace_budget: alpha (continuous actions), or None to use the estimate as it is.
        isotropic: use a multiple of the identity with the estimate's trace.
        law: the eps-greedy law, ``"others"`` (the paper's) or ``"uniform"`` (the
            authors' code's).
        update: ``"closed-form"`` (eps = J_hat / T, the paper's) or ``"grid"`` (the grid
            point maximising the sample estimate of the bound, the authors' code's).
        grid, grid_statistic: the grid search's points (a number n for
            ``linspace(0, 1, n)``, the authors' 10, or the points) and ``"mean"``,
            ``"mean-loss"`` (the authors' code) or ``"worst"`` (see
            :class:`dartil.noise.EpsilonGreedy`).
        estimation: where each estimate comes from: :class:`ExtraRollouts` (Alg. 2, C
            of them, extra supervisor queries counted in ``extra_rollouts``),
            :class:`EvaluationRollouts` or :class:`HeldOutSteps`.
        schedule: when the noise is updated (:class:`UpdateSchedule`; Alg. 2's: after
            every fit from n = 1 on).
        freeze: the authors' freeze (:class:`Freeze`), or None (Alg. 2: none).
    """

    epsilon0: float | None = None
    _: KW_ONLY  # (the rest by keyword: DART's second positional was once C)
    covariance0: object = field(default=None, compare=False)
    trace_budget: float | None = None
    isotropic: bool = False
    law: str = "others"
    update: str = "closed-form"
    grid: Any = 10
    grid_statistic: str = "mean"
    estimation: EstimateSource = field(default_factory=ExtraRollouts)
    schedule: UpdateSchedule = field(default_factory=UpdateSchedule)
    freeze: Freeze | None = None
    noise: Noise | None = field(init=False, repr=False, compare=False)
    estimation_rollouts: InitVar[int | None] = None
    estimate_on: InitVar[str | None] = None
    estimation_window: InitVar[int | None] = None
    pooled: InitVar[bool | None] = None
    updates: InitVar[Any] = None
    first_update: InitVar[int | None] = None
    freeze_below: InitVar[float | None] = None
    family_parameters: ClassVar[dict[str, str]] = {
        "discrete": "epsilon0 (or nothing) instead of covariance0 / trace_budget / isotropic",
        "continuous": "covariance0 or trace_budget (or nothing) instead of epsilon0 / law / update",
    }

    def __post_init__(self, *flat) -> None:
        if self.epsilon0 is not None:
            probability("epsilon0", self.epsilon0)
        self._parts_from(*flat)
        if not isinstance(self.isotropic, bool | np.bool_):
            raise TypeError(f"isotropic must be True or False, got {self.isotropic!r}")
        object.__setattr__(self, "grid", self._eps_noise(0.0).grid)  # validated, as points
        _one_family(
            "DART",
            {
                "epsilon0": self.epsilon0,
                "law": None if self.law == "others" else self.law,
                "update": None if self.update == "closed-form" else self.update,
            },
            {
                "covariance0": self.covariance0,
                "trace_budget": self.trace_budget,
                "isotropic": self.isotropic,
            },
        )
        object.__setattr__(self, "noise", self._start(None))

    def _parts_from(self, rollouts, on, window, pooled, updates, first, below) -> None:
        """The estimate's parts from the flat keywords, where any is given."""
        for name, part, kind in (
            ("estimation", self.estimation, EstimateSource),
            ("schedule", self.schedule, UpdateSchedule),
        ):
            if not isinstance(part, kind):
                raise TypeError(f"{name} must be a dartil.estimates.{kind.__name__}, got {part!r}")
        if self.freeze is not None and not isinstance(self.freeze, Freeze):
            raise TypeError(
                f"freeze must be a dartil.estimates.Freeze or None, got {self.freeze!r}"
            )
        given = {
            "estimation": (rollouts, on, window, pooled),
            "schedule": (updates, first),
            "freeze": (below,),
        }
        defaults = {"estimation": ExtraRollouts(), "schedule": UpdateSchedule(), "freeze": None}
        for part, values in given.items():
            if all(v is None for v in values):
                continue
            if getattr(self, part) != defaults[part]:
                raise TypeError(
                    f"DART takes its {part} as a part ({part}=) or as flat keywords, not both "
                    f"(dataclasses.replace passes the parts: replace {part}= itself)"
                )
        source = self.estimation
        if any(v is not None for v in given["estimation"]):
            source = source_of(
                "extra" if on is None else on,
                DEFAULT_C if rollouts is None else rollouts,
                5 if window is None else window,
                False if pooled is None else pooled,
            )
        schedule = self.schedule
        if updates is not None or first is not None:
            schedule = UpdateSchedule(updates, 1 if first is None else first)
        object.__setattr__(self, "estimation", source)
        object.__setattr__(self, "schedule", schedule)
        if below is not None:
            object.__setattr__(self, "freeze", Freeze(below))
        # The flat values as given, a source's unused ones too (C beside the evaluation
        # rollouts): the repr, so the run key, shows them as before. Not a field: a
        # dataclasses.replace() builds from the parts, and shows the parts' values.
        given_flat = {
            "estimation_rollouts": rollouts,
            "estimation_window": window,
            "pooled": pooled,
        }
        object.__setattr__(self, "_given", {k: v for k, v in given_flat.items() if v is not None})

    def __repr__(self) -> str:
        """The flat constructor form (the keywords DART took before its parts were
        named): the same text, so the same run key, as before. A source of one's own
        (not one of :data:`dartil.estimates.SOURCES`) shows as its own repr."""
        source = self.estimation
        builtin = type(source) in SOURCES.values()
        given = getattr(self, "_given", {})
        flat = {
            "epsilon0": self.epsilon0,
            "estimation_rollouts": given.get(
                "estimation_rollouts", source.extra_rollouts or DEFAULT_C
            ),
            "covariance0": self.covariance0,
            "trace_budget": self.trace_budget,
            "isotropic": self.isotropic,
            "law": self.law,
            "update": self.update,
            "grid": self.grid,
            "grid_statistic": self.grid_statistic,
            "estimate_on": source.kind if builtin else source,
            "estimation_window": given.get("estimation_window", getattr(source, "window", 5)),
            "updates": self.schedule.updates,
            "pooled": given.get("pooled", source.pooled),
            "first_update": self.schedule.first_update,
            "freeze_below": None if self.freeze is None else self.freeze.below,
        }
        parts = ", ".join(f"{key}={value!r}" for key, value in flat.items())
        return f"{type(self).__name__}({parts})"

    def _start(self, space: gym.Space | None) -> Noise | None:
        """eps_0 or Sigma_0 as a noise object; None while the family is open (no space)."""
        open_on_a_box = space is not None and not self._eps_asked and Gaussian().fits(space)
        if self._gaussian_asked or open_on_a_box:
            return Gaussian(
                0.0 if self.covariance0 is None else self.covariance0,
                trace_budget=self.trace_budget,
                isotropic=self.isotropic,
            )
        if self.epsilon0 is None and space is None:
            return None
        return self._eps_noise(0.5 if self.epsilon0 is None else self.epsilon0)

    def _eps_noise(self, epsilon: float) -> EpsilonGreedy:
        return EpsilonGreedy(epsilon, self.law, self.update, self.grid, self.grid_statistic)

    def _sigma0_text(self) -> str:
        return Gaussian(self.covariance0).label.replace("Sigma=", "")

    @property
    def _eps_asked(self) -> bool:
        """Whether a parameter of eps-greedy noise alone was given (not picked by space)."""
        return self.epsilon0 is not None or self.law != "others" or self.update != "closed-form"

    @property
    def _gaussian_asked(self) -> bool:
        return self.covariance0 is not None or self.trace_budget is not None or self.isotropic

    @property
    def continuous(self) -> bool:
        """Whether this is the Gaussian form (asked for, or picked for a Box space)."""
        return self._gaussian_asked or isinstance(self.noise, Gaussian)

    def for_action_space(self, space: gym.Space, seed: int = 0) -> Method:
        if self.noise is None:
            opened = copy.copy(self)
            object.__setattr__(opened, "noise", self._start(space))
            return _NoisyMethod.for_action_space(opened, space, seed)
        return super().for_action_space(space, seed)

    def estimates_after(self, iteration: int) -> bool:
        return self.schedule.estimates_after(iteration)

    def needs_fit_after(self, iteration: int) -> bool:
        return self.estimates_after(iteration)  # (the noise comes from that fit's errors)

    def estimation_behavior(self, behavior: Behavior) -> Behavior:
        if behavior.noise is not None and behavior.noise.estimates_under_noise:
            return behavior  # the noisy supervisor itself (the CoRL version)
        return Behavior(beta=0.0)

    def behavior(self, iteration, estimate) -> Behavior:
        noise = self.noise if self.noise is not None else self._eps_noise(0.5)
        if self.schedule.starts(iteration) or estimate is None:
            return Behavior(beta=1.0, noise=noise)
        return Behavior(beta=1.0, noise=noise.updated(estimate))

    def frozen(self, estimate: SurrogateEstimate | None) -> bool:
        """Whether ``estimate`` set the noise below the freeze's level (then nothing moves)."""
        if self.freeze is None or estimate is None:
            return False
        noise = self.noise if self.noise is not None else self._eps_noise(0.5)
        return self.freeze.holds(noise.updated(estimate).magnitude)

    def refits(self, iteration, estimate) -> bool:
        # (scikit_supervise.py:151-152 at 44fe41a: train() refits only while unfrozen)
        return not self.frozen(estimate)

    @property
    def name(self) -> str:
        """``DART``, with what differs from the defaults (two DARTs of one name run alike,
        but for parameters whose object has no short text: a covariance matrix's trace
        stands for it)."""
        parts = self._continuous_parts() if self.continuous else self._discrete_parts()
        estimate = [self.estimation.label(self.continuous)]
        estimate.append(None if self.freeze is None else self.freeze.label())
        parts += [text for text in estimate if text]
        if self.continuous:
            return f"DART({', '.join(parts)})"
        if self.epsilon0 is None and not parts:
            return "DART"  # its form is picked from the env's action space
        eps0 = [] if self.epsilon0 is None else [f"eps0={self.epsilon0:g}"]
        return f"DART({', '.join(eps0 + parts)})"

    def _continuous_parts(self) -> list[str]:
        parts = ["Gaussian"]
        if self.covariance0 is not None and np.any(np.asarray(self.covariance0) != 0):
            parts.append(f"Sigma0 {self._sigma0_text()}")  # (0, the default: unnamed)
        if self.trace_budget is not None:
            parts.append(f"trace budget {self.trace_budget:g}")
        if self.isotropic:
            parts.append("isotropic")
        return parts

    def _discrete_parts(self) -> list[str]:
        named = (
            ("uniform law", self.law == "uniform"),
            (f"grid of {len(self.grid)}, {self.grid_statistic} J", self.update == "grid"),
            ("pooled", self.estimation.pooled),
            (self.schedule.label(), self.schedule.label() is not None),
        )
        return [text for text, on in named if on]


# -- the gated interactive family -------------------------------------------------------------
@dataclass
class Transitions:
    """Every training step so far, the learner's included (ThriftyDAgger's buffer, for
    its risk model): the observation, the executed action, whether the learner acted
    (``driven``), the steps left to the episode's end, the episode's return and whether
    the env ended the episode (``terminated``: a fall, a crash, the goal; not a time
    limit or dartil's horizon)."""

    observations: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    driven: list = field(default_factory=list)
    to_end: list = field(default_factory=list)
    returns: list = field(default_factory=list)
    terminated: list = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.__dict__.get("terminated", ())) != len(self.driven):  # (unknown: NaN)
            self.terminated = [np.full(len(driven), np.nan) for driven in self.driven]

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__post_init__()  # (kept before ``terminated`` was)

    def add(self, batch, driven: np.ndarray) -> None:
        """Keep a training batch's steps (:class:`dartil.rollout.RolloutBatch`), and per
        step whether the learner acted (``driven``)."""
        episodes = batch.episodes
        self.observations.append(np.asarray(batch.observations))
        self.actions.append(np.asarray(batch.actions))
        self.driven.append(np.asarray(driven, dtype=bool))
        self.to_end.append(batch.lengths[episodes] - 1 - batch.steps)
        self.returns.append(batch.returns[episodes])
        ended = np.zeros(batch.n_episodes, dtype=bool)
        if batch.terminated is not None:
            ended[episodes[np.asarray(batch.terminated, dtype=bool)]] = True
        self.terminated.append(ended[episodes].astype(float))

    def arrays(self) -> dict[str, np.ndarray]:
        """The steps kept, joined: one array per field (empty before any step)."""
        names = ("observations", "actions", "driven", "to_end", "returns", "terminated")
        if not self.driven:
            return {name: np.zeros(0, dtype=bool if name == "driven" else float) for name in names}
        return {name: np.concatenate(getattr(self, name)) for name in names}


@dataclass(frozen=True)
class GateFit:
    """What a gated method fits its gate on after the loop's fit: the aggregate (its
    observations, supervisor labels and trajectory ids), the learner as configured (a
    template to clone) and as fitted, and a seed of the iteration's own."""

    observations: np.ndarray
    labels: np.ndarray
    groups: np.ndarray
    learner: Any
    fitted: Any
    seed: int
    #: Every training step so far (a method that ``keeps_transitions``), else None.
    transitions: Transitions | None = None
    #: The env's success rate of a batch of returns (NaN where it defines no success).
    success: Callable[[np.ndarray], float] | None = None
    #: The env's action space (a gate that compares actions clamps them to its bounds).
    action_space: Any = None


class _Gated(Method):
    """A gated interactive method: iteration 0 is the supervisor's demonstration; from
    n = 1 the learner drives and the gate (:mod:`dartil.gates`) hands control to the
    supervisor where it says so, with ``noise`` on the supervisor's actions while it acts
    (LazyDAgger's; none for the others). Only the supervisor's steps join the aggregate.
    The loop refits after every iteration, and :meth:`fit_gate` fits the gate's models
    after each fit; that gate then collects the next iteration."""

    gated: ClassVar[bool] = True

    @abstractmethod
    def gate_rule(self) -> Gate:
        """The gate before any fit (its models, where it has any, not yet fitted)."""

    def fit_gate(self, fit: GateFit) -> Gate:
        """The gate with its models fitted on ``fit`` (by default the rule as it is)."""
        return self.gate_rule()

    def intervention_noise(self) -> Noise | None:
        return None

    def behavior(self, iteration, estimate) -> Behavior:
        if iteration == 0:
            return Behavior(beta=1.0)
        return Behavior(beta=0.0, noise=self.intervention_noise(), gate=self.gate_rule())


def _out_of_fold_discrepancy(fit: GateFit) -> np.ndarray:
    """The learner's discrepancy at each aggregated state, from a fit on the other half
    of the trajectories (two folds by trajectory id; by the rows' halves with one
    trajectory), so a flexible learner's near-zero training error does not hide where it
    errs: SafeDAgger's separate safety set (Zhang & Cho 2017, Sec. 3.2), by cross-fitting."""
    from dartil.gates import discrepancy
    from dartil.learners import batch_free_predict, fit_learner

    n = len(fit.labels)
    folds = np.asarray(fit.groups) % 2
    if len(np.unique(folds)) < 2:  # (one trajectory, or ids of one parity)
        folds = (np.arange(n) >= n // 2).astype(int)
    errors = np.zeros(n)
    for fold in (0, 1):
        held = folds == fold
        if held.all() or not held.any():
            continue
        model = fit_learner(fit.learner, fit.observations[~held], fit.labels[~held], fit.seed)
        predicted = np.asarray(batch_free_predict(model, fit.observations[held]))
        errors[held] = discrepancy(predicted, fit.labels[held])
    return errors


def _safety_classifier(fit: GateFit, tau: float, classifier: Any):
    """A classifier of ``1[discrepancy > tau]`` on the aggregate's states."""
    from dartil.learners import fit_learner

    unsafe = (_out_of_fold_discrepancy(fit) > tau).astype(np.int64)
    if classifier is None:
        from sklearn.ensemble import HistGradientBoostingClassifier

        classifier = HistGradientBoostingClassifier(max_iter=50)
    features = np.asarray(fit.observations, dtype=float).reshape(len(unsafe), -1)
    return fit_learner(classifier, features, unsafe, fit.seed)


@dataclass(frozen=True)
class HGDAgger(_Gated):
    """HG-DAgger (Kelly et al. 2019, Alg. 1): the learner drives; the human expert takes
    over where they judge it unsafe, drives until they hand back, and only their
    segments are aggregated.

    Args:
        gate: the human: a :class:`dartil.gates.Gate` (a :class:`~dartil.gates.PersonGate`
            for a person at the keyboard), or None for the simulated human of the other
            parameters (:class:`~dartil.gates.DiscrepancyGate`).
        tau: the simulated human takes over where ``||pi(x) - pi*(x)|| > tau``
            (continuous actions; any disagreement for discrete ones).
        patience: and hands back after this many agreeing steps in a row.
        safety: a safety rule (:data:`dartil.gates.SAFETY_RULES`) that also makes them
            take over, or None.
        lapse: the probability they miss a takeover at a step.
        gate_seed: the simulated human's own seed.
    """

    gate: Gate | None = None
    tau: float = 0.5
    patience: int = 5
    safety: str | None = None
    lapse: float = 0.0
    gate_seed: int = 0

    def __post_init__(self) -> None:
        if self.gate is None:
            self.gate_rule()  # (checks the simulated human's parameters now)
        elif not isinstance(self.gate, Gate):
            raise TypeError(f"gate must be a dartil.gates.Gate or None, got {self.gate!r}")

    def gate_rule(self) -> Gate:
        if self.gate is not None:
            return self.gate
        return DiscrepancyGate(
            tau=self.tau,
            patience=self.patience,
            safety=self.safety,
            lapse=self.lapse,
            seed=self.gate_seed,
        )

    @property
    def name(self) -> str:
        if self.gate is not None:
            return f"HG-DAgger({type(self.gate).__name__})"
        parts = [f"tau={self.tau:g}"]
        if self.patience != 5:
            parts.append(f"k={self.patience}")
        if self.safety:
            parts.append(f"safety={self.safety}")
        if self.lapse:
            parts.append(f"lapse={self.lapse:g}")
        return f"HG-DAgger({', '.join(parts)})"


@dataclass(frozen=True)
class SafeDAgger(_Gated):
    """SafeDAgger (Zhang & Cho 2017, Alg. 1): a safety classifier, fitted after each fit
    to predict where the learner's discrepancy exceeds ``tau`` (Eq. 4; out of fold, by
    cross-fitting the learner on half the trajectories), hands control to the supervisor
    at the states it calls unsafe, step by step (Eq. 5).

    Args:
        tau: the discrepancy that counts as unsafe.
        threshold: the classifier's probability above which the supervisor acts.
        classifier: a scikit-learn classifier (default: a histogram gradient-boosted
            one, 50 iterations).
    """

    tau: float = 0.5
    threshold: float = 0.5
    classifier: Any = field(default=None, compare=False)

    def __post_init__(self) -> None:
        self.gate_rule()

    def gate_rule(self) -> ClassifierGate:
        return ClassifierGate(tau=self.tau, threshold=self.threshold)

    def fit_gate(self, fit: GateFit) -> ClassifierGate:
        model = _safety_classifier(fit, self.tau, self.classifier)
        return replace(self.gate_rule(), model=model)

    @property
    def name(self) -> str:
        return f"SafeDAgger(tau={self.tau:g})"


@dataclass(frozen=True)
class LazyDAgger(_Gated, _NoisyMethod):
    """LazyDAgger (Hoque et al. 2021, Alg. 1): SafeDAgger's safety classifier switches
    to the supervisor, which keeps control until the actual discrepancy falls below
    ``hysteresis * tau`` (fewer, longer interventions), and noise is injected into the
    supervisor's actions during its interventions (Sec. IV-C) as DART injects it.

    Args:
        tau, threshold, classifier: as :class:`SafeDAgger`'s.
        hysteresis: beta_H, the share of tau below which control returns.
        epsilon: eps-greedy noise during interventions (discrete actions).
        covariance: Gaussian noise N(pi*(x), Sigma) during interventions (continuous
            ones): a matrix, a diagonal or a number. Neither: no noise.
    """

    tau: float = 0.5
    threshold: float = 0.5
    hysteresis: float = 0.5
    epsilon: float | None = None
    covariance: object = field(default=None, compare=False)
    classifier: Any = field(default=None, compare=False)
    noise: Noise = field(init=False, repr=False, compare=False)
    family_parameters: ClassVar[dict[str, str]] = {
        "discrete": "epsilon instead of covariance",
        "continuous": "covariance instead of epsilon",
    }

    def __post_init__(self) -> None:
        _one_family("LazyDAgger", {"epsilon": self.epsilon}, {"covariance": self.covariance})
        self.gate_rule()
        if self.covariance is not None:
            noise = Gaussian(self.covariance)
        else:
            noise = EpsilonGreedy(0.0 if self.epsilon is None else self.epsilon)
        object.__setattr__(self, "noise", noise)

    def for_action_space(self, space: gym.Space, seed: int = 0) -> Method:
        if self.epsilon is None and self.covariance is None and not self.noise.fits(space):
            bound = copy.copy(self)  # (no noise asked: the space's noise-free one)
            object.__setattr__(bound, "noise", noise_free(space))
            return bound
        return _NoisyMethod.for_action_space(self, space, seed)

    def intervention_noise(self) -> Noise | None:
        return self.noise

    def gate_rule(self) -> ClassifierGate:
        return ClassifierGate(tau=self.tau, threshold=self.threshold, hysteresis=self.hysteresis)

    def fit_gate(self, fit: GateFit) -> ClassifierGate:
        model = _safety_classifier(fit, self.tau, self.classifier)
        return replace(self.gate_rule(), model=model)

    @property
    def name(self) -> str:
        noise = "" if self.noise.magnitude == 0 else f", {self.noise.label}"
        return f"LazyDAgger(tau={self.tau:g}, h={self.hysteresis:g}{noise})"


@dataclass(frozen=True)
class EnsembleDAgger(_Gated):
    """EnsembleDAgger (Menda et al. 2019, Alg. 1): an ensemble of ``members`` learners,
    each fitted on a bootstrap resample of the aggregate; the learner acts where the
    members' variance is at most ``variance_threshold`` and its action is within
    ``discrepancy_threshold`` of the supervisor's, and the supervisor acts elsewhere.

    The learner that acts (and is evaluated) is the run's, fitted on all the data; the
    members only gate (the paper's novice is the ensemble's mean).
    """

    members: int = 5
    variance_threshold: float = 0.05
    discrepancy_threshold: float = 0.5

    def __post_init__(self) -> None:
        positive_int("members", self.members)
        self.gate_rule()

    def gate_rule(self) -> EnsembleGate:
        return EnsembleGate(
            variance_threshold=self.variance_threshold,
            discrepancy_threshold=self.discrepancy_threshold,
        )

    def fit_gate(self, fit: GateFit) -> EnsembleGate:
        return replace(self.gate_rule(), members=_bootstrap_members(fit, self.members))

    @property
    def name(self) -> str:
        return (
            f"EnsembleDAgger({self.members} members, chi={self.variance_threshold:g}, "
            f"tau={self.discrepancy_threshold:g})"
        )


def _bootstrap_members(fit: GateFit, count: int) -> tuple:
    """``count`` learners, each fitted on a bootstrap resample of the aggregate."""
    from dartil.learners import fit_learner

    rng = np.random.default_rng(fit.seed)
    n = len(fit.labels)
    members = []
    for k in range(count):
        rows = rng.integers(0, n, n)
        seed = int(np.random.SeedSequence(fit.seed, spawn_key=(k,)).generate_state(1)[0])
        members.append(fit_learner(fit.learner, fit.observations[rows], fit.labels[rows], seed))
    return tuple(members)


#: What ThriftyDAgger's Q counts as the task's success (see its docs).
SUCCESS_RULES = ("return", "survival")


@dataclass(frozen=True)
class ThriftyDAgger(_Gated):
    """ThriftyDAgger (Hoque et al. 2021, Alg. 1): EnsembleDAgger's novelty beside a risk,
    ``1 - Q(x, pi(x))``, Q the probability of the task's success from taking an action,
    learned from every training step (the learner's too, not only the labelled ones).

    Q is fitted after each fit by regression (scikit-learn's histogram gradient boosting)
    of the Monte Carlo target ``1[success] gamma^(steps to the episode's end)`` on
    ``[x, a]``, a: the executed action. Success is the env's (``success_return``: a return
    that reaches it, dartil's LunarLander 200) or this method's ``success_return``.

    ``success="survival"`` is for a task whose failure is an event and whose success is
    its absence (a MuJoCo walker's fall: the env terminates the episode): Q is then the
    discounted chance of not failing, the target ``1 - gamma^(steps to the failure)`` on
    an episode the env terminated and 1 on one that ran to its time limit, as the safety
    critic of Recovery RL (Thananjeyan, Balakrishna, ..., Hoque, ..., Goldberg 2021, the
    same group) learns it. The goal's form would make every early state of a long
    episode look risky (gamma^(steps to the end) is small there), whatever comes next.

    The thresholds follow ``target_rate`` alpha_h as the paper sets them: each of delta_h and
    beta_h is its signal's (1 - alpha_h) quantile over the states the learner visited in
    the training rollouts so far (all of them before it has driven), at the fitted
    learner's actions. The supervisor hands back where the learner's action is within
    ``tau`` of its own and no longer risky.
    """

    members: int = 5
    target_rate: float = 0.1
    tau: float = 0.5
    gamma: float = 0.99
    success_return: float | None = None
    success: str = "return"
    keeps_transitions: ClassVar[bool] = True

    def __post_init__(self) -> None:
        positive_int("members", self.members)
        if self.success not in SUCCESS_RULES:
            raise ValueError(f"success must be one of {SUCCESS_RULES}, got {self.success!r}")
        probability("target_rate", self.target_rate)
        probability("gamma", self.gamma)
        if self.success_return is not None and not np.isfinite(self.success_return):
            raise ValueError(
                f"success_return must be a finite return or None, got {self.success_return!r}"
            )
        self.gate_rule()

    def gate_rule(self) -> ThriftyGate:
        return ThriftyGate(tau=self.tau)

    def fit_gate(self, fit: GateFit) -> ThriftyGate:
        from sklearn.ensemble import HistGradientBoostingRegressor

        from dartil.gates import state_actions
        from dartil.learners import batch_free_predict

        bounds = getattr(fit.action_space, "low", None), getattr(fit.action_space, "high", None)
        gate = replace(
            self.gate_rule(), members=_bootstrap_members(fit, self.members), bounds=bounds
        )
        steps = fit.transitions.arrays()
        if not len(steps["driven"]):  # (no training step yet: given data only)
            return gate
        target = self._q_target(steps, fit.success)
        features = state_actions(steps["observations"], steps["actions"])
        risk_model = HistGradientBoostingRegressor(random_state=fit.seed % 2**32)
        gate = replace(gate, risk_model=risk_model.fit(features, target))
        driven = steps["driven"]
        states = steps["observations"][driven] if driven.any() else steps["observations"]
        actions = batch_free_predict(fit.fitted, states)
        quantile = 1.0 - self.target_rate
        return replace(
            gate,
            novelty_threshold=float(np.quantile(gate.novelty(states), quantile)),
            risk_threshold=float(np.quantile(gate.risk(states, actions), quantile)),
        )

    def _q_target(self, steps: dict[str, np.ndarray], success) -> np.ndarray:
        """Per kept step, the Monte Carlo target of Q (see the class docs)."""
        discount = self.gamma ** steps["to_end"]
        if self.success == "survival":
            ended = steps["terminated"]
            if np.isnan(ended).any():
                raise ValueError(
                    'success="survival" needs whether each episode was terminated: these '
                    "steps were kept before dartil recorded it; start the run afresh"
                )
            return np.where(ended > 0, 1.0 - discount, 1.0)
        return self._succeeded(steps["returns"], success) * discount

    def _succeeded(self, returns: np.ndarray, success) -> np.ndarray:
        """Per step, whether its episode succeeded (a ValueError where nothing says)."""
        if self.success_return is not None:
            return (returns >= self.success_return).astype(float)
        distinct, at = np.unique(returns, return_inverse=True)  # (a rate per episode's return)
        rates = np.array([success(np.array([r])) for r in distinct]) if success else []
        if len(rates) == 0 or np.isnan(rates).any():
            raise ValueError(
                "ThriftyDAgger needs the task's success: this env defines no success_return; "
                "give one (ThriftyDAgger(success_return=R), --method-arg success_return=R)"
            )
        return rates[at.reshape(-1)]

    @property
    def name(self) -> str:
        survival = ", survival" if self.success == "survival" else ""
        return (
            f"ThriftyDAgger({self.members} members, alpha_h={self.target_rate:g}, "
            f"tau={self.tau:g}{survival})"
        )


#: The methods by the names the command line and the experiment specs use.
METHODS: dict[str, type[Method]] = {
    "bc": BehaviorCloning,
    "dagger": DAgger,
    "mixture": Mixture,
    "fixed": FixedNoise,
    "dart": DART,
    "hg-dagger": HGDAgger,
    "safe-dagger": SafeDAgger,
    "lazy-dagger": LazyDAgger,
    "ensemble-dagger": EnsembleDAgger,
    "thrifty-dagger": ThriftyDAgger,
}


#: The paper's methods (``dartil compare``'s default), the gated family aside.
PAPER_METHODS = ("bc", "dagger", "mixture", "fixed", "dart")


def make_method(name: str, **params: Any) -> Method:
    """The method registered as ``name`` in :data:`METHODS`, built with ``params``.

    Raises a ValueError naming the unknown method or the parameters it does not take.
    """
    if name not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {name!r}")
    try:
        return METHODS[name](**params)
    except TypeError as error:
        raise ValueError(f"method {name!r}: bad parameters {params}: {error}") from None


def __getattr__(name: str):
    """``Behaviour``, :class:`Behavior`'s old name, with a deprecation warning."""
    if name == "Behaviour":
        import warnings

        warnings.warn(
            "dartil's Behaviour is now Behavior (names are American English)",
            DeprecationWarning,
            stacklevel=2,
        )
        return Behavior
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
