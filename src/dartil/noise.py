"""Noise injected into the supervisor, and the per-step choice of who acts.

The epsilon-greedy supervisor of Sec. 5.1 takes its intended action pi*(s) with
probability ``1 - epsilon`` and each of the ``K - 1`` other actions with probability
``epsilon / (K - 1)``. (Not "a uniformly random action among all K", which is what the
authors' grid-world code did: its true disagreement rate was ``epsilon (K - 1) / K``.)

For continuous actions (the CoRL 2017 version of DART) the supervisor's intended action
is perturbed with Gaussian noise, ``a ~ N(pi*(x), Sigma)``, clipped to the action space's
bounds: the clipped action is the one executed, while the label stays pi*(x).

The beta mixture of DAgger (Alg. 1) lets the supervisor act with probability ``beta`` at
each step and the current learner otherwise.

Each family is a :class:`Noise` type, :class:`EpsilonGreedy` for ``Discrete`` action
spaces and :class:`Gaussian` for ``Box`` ones, owning everything that differs between the
two: checking actions, perturbing them, the surrogate loss J, and DART's update. The
functions :func:`epsilon_greedy` and :func:`gaussian` sample the same laws directly.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from dartil.validation import any_out_of_range, positive_int, positive_number, probability

__all__ = [
    "FAMILIES",
    "GRID_STATISTICS",
    "LAWS",
    "UPDATES",
    "EpsilonGreedy",
    "Gaussian",
    "Noise",
    "SurrogateEstimate",
    "UniformBox",
    "choose_supervisor",
    "covariance_factor",
    "epsilon_greedy",
    "gaussian",
    "gaussian_perturb",
    "grid_epsilon",
    "noise_free",
    "perturb",
    "perturb_uniform",
    "random_covariance",
    "uniform_noise",
    "validate_covariance",
    "validate_epsilon",
]


def validate_epsilon(epsilon: float, name: str = "epsilon") -> float:
    """Return ``epsilon`` as a float, or raise naming the parameter if it is not in [0, 1]."""
    return probability(name, epsilon)


def _validate_n_actions(n_actions: int) -> int:
    if isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer):
        raise TypeError(f"n_actions must be an integer >= 2, got {n_actions!r}")
    if n_actions < 2:
        raise ValueError(f"n_actions must be >= 2 for epsilon-greedy noise, got {n_actions!r}")
    return int(n_actions)


def perturb(
    intended: np.ndarray,
    epsilon: float | np.ndarray,
    n_actions: int,
    uniforms: np.ndarray,
    offsets: np.ndarray,
) -> np.ndarray:
    """Epsilon-greedy actions from pre-drawn randomness.

    ``uniforms`` are U[0, 1) draws and ``offsets`` integers in ``[1, K - 1]``, both shaped
    like ``intended``. Where ``uniform < epsilon`` the action becomes
    ``(intended + offset) mod K``: since the offset is uniform over the ``K - 1`` non-zero
    shifts, each other action has probability ``epsilon / (K - 1)``. The rollout
    collector draws these per episode so that results do not depend on how episodes are
    batched; :func:`epsilon_greedy` draws them from a generator.
    """
    intended = np.asarray(intended)
    shifts = _deviations(uniforms, epsilon, offsets, "others")
    return _deviate(intended, shifts, n_actions, "others").astype(intended.dtype, copy=False)


def perturb_uniform(
    intended: np.ndarray, epsilon: float | np.ndarray, uniforms: np.ndarray, choices: np.ndarray
) -> np.ndarray:
    """The authors' eps-greedy law from pre-drawn randomness: where ``uniform < epsilon``
    the action becomes ``choice``, uniform over all K actions (the intended one included),
    so the action actually changes with probability ``epsilon (K - 1) / K``."""
    intended = np.asarray(intended)
    replacements = _deviations(uniforms, epsilon, choices, "uniform")
    return _deviate(intended, replacements, 0, "uniform").astype(intended.dtype, copy=False)


def _deviations(uniforms, epsilon, offsets, law: str) -> np.ndarray:
    """Each draw's deviation, whatever the intended action: for the paper's law
    (``"others"``) the shift ``(intended + shift) mod K`` makes, 0 where the coin says
    keep; for the uniform law the action that replaces the intended one, -1 where kept."""
    return np.where(np.asarray(uniforms) < epsilon, offsets, -1 if law == "uniform" else 0)


def _deviate(intended: np.ndarray, deviations: np.ndarray, n_actions: int, law: str):
    """The executed actions: ``intended`` (in ``[0, K)``) with :func:`_deviations` applied."""
    if law == "uniform":
        return np.where(deviations >= 0, deviations, intended)
    return (intended + deviations) % n_actions


#: The eps-greedy laws: "others" (the paper's text, Sec. 5.1: each of the K - 1 other
#: actions w.p. eps / (K - 1)) and "uniform" (the authors' code: w.p. eps an action drawn
#: uniformly from all K, the intended one included).
LAWS = ("others", "uniform")


def _validate_law(law: str) -> str:
    if law not in LAWS:
        raise ValueError(f"law must be one of {LAWS}, got {law!r}")
    return law


def epsilon_greedy(
    intended: int | np.ndarray,
    epsilon: float,
    n_actions: int,
    rng: np.random.Generator,
    law: str = "others",
) -> int | np.ndarray:
    """Sample the epsilon-greedy supervisor's executed action(s) (Sec. 5.1).

    Args:
        intended: the supervisor's intended action, a scalar or an array of them.
        epsilon: the noise level, in [0, 1].
        n_actions: K, the number of discrete actions.
        rng: the random generator to draw from.
        law: ``"others"`` (the paper: w.p. eps one of the K - 1 other actions, uniformly)
            or ``"uniform"`` (the authors' code: w.p. eps a uniform draw from all K).

    Returns:
        The executed action(s), the same shape as ``intended`` (a Python int for a scalar).
    """
    epsilon = validate_epsilon(epsilon)
    law = _validate_law(law)
    n_actions = _validate_n_actions(n_actions)
    actions = np.asarray(intended)
    if not np.issubdtype(actions.dtype, np.integer):
        raise TypeError(f"intended must hold integer actions, got dtype {actions.dtype}")
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        bad = actions[(actions < 0) | (actions >= n_actions)].ravel()[0]
        raise ValueError(f"intended actions must be in [0, {n_actions}), got {bad}")
    uniforms = rng.random(actions.shape)
    if law == "uniform":
        executed = perturb_uniform(
            actions, epsilon, uniforms, rng.integers(0, n_actions, actions.shape)
        )
    else:
        offsets = rng.integers(1, n_actions, size=actions.shape)
        executed = perturb(actions, epsilon, n_actions, uniforms, offsets)
    return int(executed) if executed.ndim == 0 else executed


def choose_supervisor(beta: float, uniforms: np.ndarray) -> np.ndarray:
    """The beta mixture of Alg. 1: True where the supervisor acts this step.

    The supervisor acts with probability ``beta``; ``beta = 1`` is the supervisor alone
    and ``beta = 0`` the learner alone, whatever the draws.
    """
    return np.asarray(uniforms) < beta


def validate_covariance(covariance, dimension: int | None = None, name: str = "covariance"):
    """``covariance`` as a read-only symmetric positive semi-definite ``(d, d)`` array.

    Accepts a number (isotropic variance, ``v I``; needs ``dimension``), a length-d vector
    (a diagonal) or a ``(d, d)`` matrix. Raises naming ``name`` and the bad value.
    """
    try:
        array = np.array(covariance, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(
            f"{name} must be a number, a vector or a matrix, got {covariance!r}"
        ) from None
    if array.ndim == 0:
        if dimension is None:
            raise ValueError(f"{name} is a number; the action dimension is needed to expand it")
        array = np.eye(dimension) * float(array)
    elif array.ndim == 1:
        array = np.diag(array)
    if array.ndim != 2 or array.shape[0] != array.shape[1]:
        raise ValueError(f"{name} must be square, got shape {array.shape}")
    if dimension is not None and array.shape[0] != dimension:
        raise ValueError(
            f"{name} is {array.shape[0]} x {array.shape[0]}, but the actions have "
            f"{dimension} dimension{'s' * (dimension != 1)}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite, got {covariance!r}")
    if not np.allclose(array, array.T, rtol=1e-9, atol=1e-12):
        raise ValueError(f"{name} must be symmetric, got {covariance!r}")
    smallest = float(np.linalg.eigvalsh(array).min()) if array.size else 0.0
    if smallest < -1e-10 * max(1.0, float(np.abs(array).max())):
        raise ValueError(
            f"{name} must be positive semi-definite; its smallest eigenvalue is {smallest:.3g}"
        )
    array = (array + array.T) / 2
    array.setflags(write=False)
    return array


def random_covariance(dimension: int, trace: float, rng: np.random.Generator) -> np.ndarray:
    """A random covariance ``Sigma = W^T W``, scaled to ``tr Sigma = trace``, where W is a
    ``(d, d)`` matrix of i.i.d. standard normals drawn from ``rng``.

    The CoRL version's appendix baseline (``experiments/test_rand.py:56-59`` at
    BerkeleyAutomation/DART 0e527fa: a new W each trial, traces 0.005, 0.5 and 5): noise
    of a given total variance whose shape owes nothing to the learner's errors.
    """
    dimension = positive_int("dimension", dimension)
    trace = positive_number("trace", trace)
    w = rng.standard_normal((dimension, dimension))
    sigma = w.T @ w
    return validate_covariance(sigma * (trace / np.trace(sigma)), dimension)


def covariance_factor(covariance: np.ndarray) -> np.ndarray:
    """A matrix ``L`` with ``L @ L.T == covariance``; works for singular ones (eigh)."""
    values, vectors = np.linalg.eigh(np.asarray(covariance, dtype=float))
    return vectors * np.sqrt(np.clip(values, 0.0, None))


def gaussian_perturb(
    intended: np.ndarray,
    factor: np.ndarray,
    normals: np.ndarray,
    low: np.ndarray | None = None,
    high: np.ndarray | None = None,
) -> np.ndarray:
    """Gaussian-noisy actions from pre-drawn standard normals, clipped to [low, high].

    ``intended`` and ``normals`` are ``(n, d)``; ``factor`` is :func:`covariance_factor`
    of Sigma, so ``intended + normals @ factor.T`` is distributed N(intended, Sigma).
    """
    noisy = np.asarray(intended, dtype=float) + np.asarray(normals) @ np.asarray(factor).T
    if low is not None or high is not None:
        noisy = np.clip(noisy, low, high)
    return noisy


def gaussian(
    intended: np.ndarray,
    covariance,
    rng: np.random.Generator,
    low=None,
    high=None,
) -> np.ndarray:
    """Sample the Gaussian-noisy supervisor's executed actions N(pi*(x), Sigma), clipped.

    Args:
        intended: the supervisor's intended actions, ``(n, d)`` (or one ``(d,)`` action).
        covariance: Sigma: a ``(d, d)`` matrix, a length-d diagonal, or a number (v I).
        rng: the random generator to draw from.
        low, high: the action space's bounds (scalars or length-d); None leaves a side open.

    Returns:
        The executed actions, shaped like ``intended`` (float). The label for training
        stays ``intended``; only the executed action is noisy.
    """
    actions = np.asarray(intended, dtype=float)
    if actions.ndim not in (1, 2) or actions.shape[-1] == 0:
        raise ValueError(f"intended must be (d,) or (n, d) actions, got shape {actions.shape}")
    if not np.isfinite(actions).all():
        raise ValueError("intended actions must be finite")
    dimension = actions.shape[-1]
    sigma = validate_covariance(covariance, dimension)
    if low is not None and high is not None and np.any(np.asarray(low) > np.asarray(high)):
        raise ValueError(f"low must not exceed high, got low={low!r}, high={high!r}")
    batch = actions.reshape(-1, dimension)
    normals = rng.standard_normal(batch.shape)
    executed = gaussian_perturb(batch, covariance_factor(sigma), normals, low, high)
    return executed.reshape(actions.shape)


# -- the surrogate loss and its estimate ----------------------------------------------------
@dataclass(frozen=True)
class SurrogateEstimate:
    """The surrogate loss J of C rollouts, the input of DART's update.

    Attributes:
        losses: ``(C,)`` J_c, the number of steps where learner and supervisor disagree
            (for continuous actions, the sum over steps of ``|pi_theta(x) - pi*(x)|^2``).
        lengths: ``(C,)`` T_c, the number of steps of each rollout.
        horizon: T, the full horizon.
        error_outer: continuous actions only, ``(C, d, d)``: per rollout the sum over its
            steps of ``e e^T`` with ``e = pi_theta(x) - pi*(x)``.
    """

    losses: np.ndarray
    lengths: np.ndarray
    horizon: int
    error_outer: np.ndarray | None = field(default=None, compare=False)

    @classmethod
    def of(cls, batch, horizon: int) -> SurrogateEstimate:
        """The estimate from a collected batch (a :class:`dartil.rollout.RolloutBatch`)."""
        return cls(batch.losses, batch.lengths, horizon, error_outer=batch.error_outer)

    def joined(self, later: SurrogateEstimate) -> SurrogateEstimate:
        """This estimate's rollouts and ``later``'s as one (DART's ``pooled``: every
        evaluation since the run began, as the authors' driving ``cal_eps`` pools them)."""
        outer = None
        if self.error_outer is not None and later.error_outer is not None:
            outer = np.concatenate([self.error_outer, later.error_outer])
        return SurrogateEstimate(
            np.concatenate([self.losses, later.losses]),
            np.concatenate([self.lengths, later.lengths]),
            self.horizon,
            error_outer=outer,
        )

    @property
    def reweighted_losses(self) -> np.ndarray:
        """``(C,)`` T J_c / T_c: each rollout's J re-weighted to the full horizon."""
        lengths = np.maximum(np.asarray(self.lengths, dtype=float), 1.0)
        return self.horizon * np.asarray(self.losses, dtype=float) / lengths

    @property
    def j_hat(self) -> float:
        """J_hat = mean_c T J_c / T_c (Sec. 6.2): rollouts that end early are re-weighted.

        The paper prints a sum over c; with the 1/C of Alg. 2 it is this mean.
        """
        return float(np.mean(self.reweighted_losses))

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


class _Disagreements:
    """Per episode J: the steps where the learner's action differs from the label."""

    def __init__(self, n_episodes: int) -> None:
        self.losses = np.zeros(n_episodes)

    def add(self, active: np.ndarray, predicted: np.ndarray, labels: np.ndarray) -> None:
        if len(active) == len(self.losses):  # every episode (active is then 0, 1, ...)
            self.losses += predicted != labels
        else:
            self.losses[active] += predicted != labels

    def fields(self) -> dict[str, np.ndarray | None]:
        return {"losses": self.losses, "error_outer": None}


class _SquaredErrors:
    """Per episode J = sum_t |e_t|^2 and sum_t e_t e_t^T, with e = learner - label."""

    def __init__(self, n_episodes: int, dimension: int) -> None:
        self.losses = np.zeros(n_episodes)
        self.error_outer = np.zeros((n_episodes, dimension, dimension))

    def add(self, active: np.ndarray, predicted: np.ndarray, labels: np.ndarray) -> None:
        errors = predicted - labels
        self.losses[active] += np.einsum("ij,ij->i", errors, errors)
        self.error_outer[active] += errors[:, :, None] * errors[:, None, :]

    def fields(self) -> dict[str, np.ndarray | None]:
        return {"losses": self.losses, "error_outer": self.error_outer}


# -- the noise families ---------------------------------------------------------------------
class Noise(ABC):
    """A family of noise on the supervisor's executed actions, for one kind of action space.

    A noise object knows its action space once bound (:meth:`bind`): how to check the
    actions a supervisor or learner returns, how to perturb the intended ones from
    pre-drawn randomness (:meth:`draw`, then :meth:`apply`), what the surrogate loss J is
    (:meth:`tally`), and how DART updates it from an estimate of J (:meth:`updated`). The
    rollout collector and the methods use only this interface; a new noise law is one
    subclass. The label for training is always the intended action: noise only changes
    what is executed.
    """

    #: The Gymnasium space type this family acts on.
    space_type: ClassVar[type[gym.Space]]
    #: Whether DART estimates the next noise from rollouts of the noisy supervisor itself
    #: (the CoRL version's Gaussian DART) rather than of the learner alone (Alg. 2).
    estimates_under_noise: ClassVar[bool] = False
    #: What the family is called in error messages.
    family: ClassVar[str]
    #: The space this noise is bound to (None until :meth:`bind`).
    space: gym.Space | None

    @classmethod
    def none(cls, space: gym.Space) -> Noise:
        """The noise-free member of this family, bound to ``space``."""
        return cls().bind(space)

    def bind(self, space: gym.Space) -> Noise:
        """This noise checked against ``space`` and ready to collect in it."""
        if not self.fits(space):
            raise ValueError(f"{self.family} noise {self.mismatch(space)}")
        return self._bind(space)

    def fits(self, space: gym.Space) -> bool:
        """Whether this family can act on ``space``."""
        return isinstance(space, self.space_type)

    def mismatch(self, space: gym.Space) -> str:
        """Why this family cannot act on ``space``, as the end of a sentence."""
        return f"needs {self.space_kind}; the env's action space is {space}"

    @abstractmethod
    def _bind(self, space: gym.Space) -> Noise: ...

    @abstractmethod
    def draw(self, rng: np.random.Generator, horizon: int) -> tuple[np.ndarray, ...]:
        """One episode's randomness for ``horizon`` steps, each array led by the step axis."""

    def prepare(self, draws: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
        """A batch's draws (:meth:`draw`'s arrays of every episode, stacked:
        ``(episodes, horizon, ...)``) in the form :meth:`apply` takes them, worked out
        once per batch rather than at every step. By default, as drawn."""
        return draws

    @abstractmethod
    def apply(self, intended: np.ndarray, *prepared: np.ndarray) -> np.ndarray:
        """The executed actions for ``intended`` (checked, one per episode) at one step,
        from that step's :meth:`prepare`-d draws."""

    @abstractmethod
    def check(self, actions: Any, n_active: int, who: str, episodes) -> np.ndarray:
        """``actions`` as an array of ``n_active`` valid actions, or a ValueError."""

    def unbounded(self, intended: np.ndarray, *prepared: np.ndarray) -> np.ndarray:
        """The executed actions for ``intended`` before the space's bounds clamp them:
        the noise added to a raw (possibly out-of-bounds) action, as the authors' MuJoCo
        code adds it (``train(raw_actions=True)``; :meth:`executable` then clamps). By
        default, :meth:`apply`'s."""
        return self.apply(intended, *prepared)

    def executable(self, actions: np.ndarray) -> np.ndarray:
        """The learner's checked actions as the env executes them."""
        return actions

    def bounded(self, actions: np.ndarray, who: str, episodes, clip: bool) -> np.ndarray:
        """Checked actions inside the space's bounds: clipped with ``clip``, else an
        out-of-bounds one is refused naming the bound and the episode. (A discrete
        action's range is already checked by :meth:`check`.)"""
        return actions

    @abstractmethod
    def to_env(self, action: np.ndarray) -> Any:
        """One executed action in the form ``env.step`` takes."""

    @abstractmethod
    def tally(self, n_episodes: int):
        """A fresh per-episode surrogate-loss accumulator (``add``, ``fields``)."""

    @abstractmethod
    def updated(self, estimate: SurrogateEstimate) -> Noise:
        """DART's next noise from the surrogate loss of the current learner."""

    @property
    @abstractmethod
    def action_dtype(self) -> np.dtype:
        """The dtype of stored labels and actions."""

    @property
    @abstractmethod
    def levels(self) -> dict[str, float]:
        """The :class:`dartil.train.IterationRecord` fields this noise sets."""

    @property
    @abstractmethod
    def label(self) -> str:
        """A short description for method names, e.g. ``eps=0.5``."""

    #: What the family's action space is called in error messages.
    space_kind: ClassVar[str]

    @property
    def magnitude(self) -> float:
        """The one number that says how much noise this is: eps for eps-greedy noise,
        tr(Sigma) for Gaussian noise (what DART's ``freeze_below`` compares)."""
        levels = self.levels
        return float(levels.get("epsilon", levels.get("noise_trace", 0.0)))

    @property
    def ignores_intended(self) -> bool:
        """Whether every executed action is drawn without regard to the intended one (a
        uniformly random policy): then a rollout that records nothing and asks no learner
        need not ask the supervisor either (:func:`dartil.rollout.collect`)."""
        return False

    @abstractmethod
    def placeholder(self, n: int) -> np.ndarray:
        """``n`` valid actions standing in for labels nobody asked for."""


#: DART's eps updates: the closed form eps = J_hat / T (Alg. 2, Eq. 4), or a search of a
#: grid of eps for the largest sample estimate of the bound (Eq. 3; the authors' code).
UPDATES = ("closed-form", "grid")
#: What the grid search puts in the bound:
#:
#: - ``"mean"``: each rollout's J, d_eps averaged over the rollouts (the sample estimate of
#:   Eq. 3; the commented-out block of the authors' ``Optimize_Eps.py:97-107`` sums the
#:   rollouts' d_eps squared instead);
#: - ``"mean-loss"``: d_eps at the mean J (a plug-in estimate): what the authors' code ran,
#:   ``grid_search_eps`` at ``compute_avg_case``'s mean surrogate loss
#:   (jon--lee/grid ``Optimize_Eps.py:22-46, 76-114``, blob 9021d7c);
#: - ``"worst"``: the largest J alone (the worst case that line 46 comments out).
GRID_STATISTICS = ("mean", "mean-loss", "worst")


@dataclass(frozen=True)
class EpsilonGreedy(Noise):
    """Sec. 5.1's eps-greedy supervisor on a ``Discrete(K)`` action space.

    Args:
        epsilon: the noise level in [0, 1].
        law: ``"others"`` (the paper; the default): the intended action is kept w.p.
            ``1 - epsilon``, else replaced by one of the K - 1 others, uniformly
            (:func:`perturb`). ``"uniform"`` (the authors' code): w.p. ``epsilon`` an
            action drawn uniformly from all K, so it deviates w.p. ``epsilon (K - 1) / K``
            (:attr:`deviation_rate`).
        update: DART's update. ``"closed-form"``: ``eps <- min(J_hat / T, ceiling)``
            (Alg. 2; Eq. 4), with ceiling (K - 1) / K for the paper's law (uniform
            randomness) and 1 for the uniform law. ``"grid"``: the point of ``grid`` that
            maximises the sample estimate of the bound's d_eps (Eq. 3, the paper's
            per-step probabilities eps / (K - 1) and 1 - eps, as the authors' code
            computes it whatever its law), averaged over each rollout's J
            (``grid_statistic="mean"``), at the mean J (``"mean-loss"``, the authors'
            code) or at the worst rollout's (``"worst"``); ties go to the smallest eps.
        grid: the grid's points: a number n for ``linspace(0, 1, n)`` (the authors': 10),
            or the points themselves.
        grid_statistic: ``"mean"``, ``"mean-loss"`` or ``"worst"`` (:data:`GRID_STATISTICS`).
    """

    epsilon: float = 0.0
    law: str = "others"
    update: str = "closed-form"
    grid: Any = 10
    grid_statistic: str = "mean"
    n_actions: int | None = field(default=None, compare=False)
    space: gym.Space | None = field(default=None, compare=False, repr=False)

    space_type: ClassVar[type[gym.Space]] = gym.spaces.Discrete
    family: ClassVar[str] = "epsilon-greedy"
    space_kind: ClassVar[str] = "a discrete action space"

    def __post_init__(self) -> None:
        object.__setattr__(self, "epsilon", validate_epsilon(self.epsilon))
        _validate_law(self.law)
        if self.update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {self.update!r}")
        if self.grid_statistic not in GRID_STATISTICS:
            raise ValueError(
                f"grid_statistic must be one of {GRID_STATISTICS}, got {self.grid_statistic!r}"
            )
        object.__setattr__(self, "grid", _grid_points(self.grid))
        searched = self.grid != _DEFAULT_POINTS or self.grid_statistic != "mean"
        if searched and self.update != "grid":
            raise ValueError(
                "grid and grid_statistic apply to update='grid' (the grid search), not to "
                f"update={self.update!r}; got grid_statistic={self.grid_statistic!r} and "
                f"{len(self.grid)} grid points"
            )

    def _bind(self, space: gym.spaces.Discrete) -> EpsilonGreedy:
        if space.start != 0:
            raise ValueError(f"a Discrete action space must start at 0, got {space}")
        return dataclasses.replace(self, n_actions=int(space.n), space=space)

    def draw(self, rng, horizon):
        uniforms = rng.random(horizon)
        if self.law == "uniform":
            return uniforms, rng.integers(0, self.n_actions, horizon)
        return uniforms, rng.integers(1, max(self.n_actions, 2), horizon)

    def prepare(self, draws):
        """Each step's deviation worked out ahead (:func:`_deviations`: the shift, or the
        replacement, that :func:`perturb` or :func:`perturb_uniform` applies)."""
        uniforms, offsets = draws
        return (_deviations(uniforms, self.epsilon, offsets, self.law),)

    def apply(self, intended, deviations):
        return _deviate(intended, deviations, self.n_actions, self.law)

    @property
    def deviation_rate(self) -> float:
        """The probability that the executed action differs from the intended one."""
        if self.law == "uniform":
            return self.epsilon * (self.n_actions - 1) / self.n_actions
        return self.epsilon

    def check(self, actions, n_active, who, episodes):
        array = np.asarray(actions)
        # The common case: int64 actions of the right shape, checked in one comparison.
        if (
            array.dtype == np.int64
            and array.shape == (n_active,)
            and not any_out_of_range(array, self._bound)
        ):
            return array
        if array.shape != (n_active,) and array.size == n_active:
            array = array.reshape(-1)
        if array.shape != (n_active,):
            raise ValueError(
                f"{who} returned actions of shape {np.shape(actions)} for {n_active} active "
                f"episodes; expected ({n_active},)"
            )
        if array.dtype == np.bool_:
            array = array.astype(np.int64)  # e.g. `expr > 0` for Discrete(2)
        if not np.issubdtype(array.dtype, np.integer):
            if not np.issubdtype(array.dtype, np.number):
                raise ValueError(f"{who} returned non-numeric actions {array[:3]!r}...")
            self._refuse(who, array, np.mod(array, 1) != 0, episodes)
            array = array.astype(np.int64)
        self._refuse(who, array, (array < 0) | (array >= self.n_actions), episodes)
        return array.astype(np.int64, copy=False)

    @cached_property
    def _bound(self) -> np.uint64:
        return np.uint64(self.n_actions)

    def _refuse(self, who: str, array: np.ndarray, outside: np.ndarray, episodes) -> None:
        if outside.any():
            i = int(np.argmax(outside))
            raise ValueError(
                f"{who} returned action {array[i].item()!r} for episode {episodes[i]}, outside "
                f"the action space Discrete({self.n_actions})"
            )

    def to_env(self, action):
        return int(action)

    def tally(self, n_episodes):
        return _Disagreements(n_episodes)

    def updated(self, estimate):
        if self.update == "grid":
            epsilon = grid_epsilon(estimate, self.n_actions, self.grid, self.grid_statistic)
        else:
            ceiling = 1.0 if self.law == "uniform" else (self.n_actions - 1) / self.n_actions
            epsilon = min(estimate.j_hat / estimate.horizon, ceiling)
        return dataclasses.replace(self, epsilon=epsilon)

    action_dtype = property(lambda self: np.dtype(np.int64))

    @property
    def ignores_intended(self) -> bool:
        return self.epsilon == 1.0 and self.law == "uniform"

    def placeholder(self, n: int) -> np.ndarray:
        return np.zeros(n, dtype=np.int64)

    @property
    def levels(self) -> dict[str, float]:
        deviation = self.deviation_rate if self.n_actions else self.epsilon
        return {"epsilon": self.epsilon, "deviation_rate": deviation}

    @property
    def label(self) -> str:
        return f"eps={self.epsilon:g}" + (", uniform law" if self.law == "uniform" else "")


#: The authors' grid: 10 points of linspace(0, 1, 10).
_DEFAULT_GRID = 10


def _grid_points(grid: Any) -> tuple[float, ...]:
    """``grid`` as a tuple of points in [0, 1]: n points of linspace(0, 1, n), or as given."""
    if grid is _DEFAULT_POINTS or (type(grid) is int and grid == _DEFAULT_GRID):
        return _DEFAULT_POINTS
    if isinstance(grid, int | np.integer) and not isinstance(grid, bool):
        if grid < 2:
            raise ValueError(f"grid must have at least 2 points, got {grid!r}")
        return tuple(float(e) for e in np.linspace(0.0, 1.0, int(grid)))
    try:
        points = tuple(validate_epsilon(e, "grid point") for e in grid)
    except TypeError:
        raise TypeError(f"grid must be a number of points or a list of eps, got {grid!r}") from None
    if not points:
        raise ValueError("grid must not be empty")
    return points


#: The default grid's points, checked once (every bound copy of a noise passes them again).
_DEFAULT_POINTS = tuple(float(e) for e in np.linspace(0.0, 1.0, _DEFAULT_GRID))


def grid_epsilon(
    estimate: SurrogateEstimate, n_actions: int, grid, statistic: str = "mean"
) -> float:
    """The point of ``grid`` maximising the sample estimate of d_eps (Eq. 3).

    d_eps(J) = sqrt((eps / (K - 1))^J (1 - eps)^(T - J)): the Bhattacharyya coefficient of
    a learner rollout with J disagreements under the eps-noisy supervisor. ``"mean"``
    averages it over the rollouts (each J re-weighted to the horizon, as J_hat is);
    ``"mean-loss"`` evaluates it at their mean J (J_hat, the authors' rule); ``"worst"``
    at the largest J alone. Ties go to the first (smallest) point.

    At one J (``"mean-loss"``, ``"worst"``) the divisor K - 1 is a constant factor
    (K - 1)^-J and leaves the argmax where it is: the authors' driving ``cal_eps``, which
    writes ``(e/5.0)**J`` (dart_agent.py:65), picks the same point as this rule.
    """
    from scipy.special import logsumexp, xlogy

    horizon = float(estimate.horizon)
    losses = estimate.reweighted_losses
    if statistic == "worst":
        losses = losses.max(keepdims=True)
    elif statistic == "mean-loss":
        losses = losses.mean(keepdims=True)
    points = np.asarray(_grid_points(grid))
    # log d_eps per (point, rollout); xlogy keeps 0 log 0 = 0 at eps = 0 and eps = 1.
    log_d = 0.5 * (
        xlogy(losses[None, :], points[:, None] / (n_actions - 1))
        + xlogy(horizon - losses[None, :], 1.0 - points[:, None])
    )
    objective = logsumexp(log_d, axis=1) - np.log(len(losses))
    return float(points[int(np.argmax(objective))])


@dataclass(frozen=True)
class Gaussian(Noise):
    """Gaussian noise ``N(pi*(x), Sigma)`` on a 1-d ``Box``, clipped to its bounds.

    Args:
        covariance: Sigma: a ``(d, d)`` matrix, a length-d diagonal, a number (isotropic,
            ``v I``, expanded once bound), or None for no noise (the intended action,
            clipped).
        trace_budget: DART's alpha: after an update Sigma is scaled to ``T tr Sigma =
            alpha``; None keeps the estimate's scale.
        isotropic: DART's update keeps only the estimate's trace, ``(tr Sigma / d) I``.

    DART's update (the CoRL 2017 version) sets Sigma to the learner's mean per-step error
    second moment (:attr:`SurrogateEstimate.covariance`), measured on rollouts of the noisy
    supervisor itself (:attr:`estimates_under_noise`).
    """

    covariance: Any = field(default=None, compare=False)
    trace_budget: float | None = None
    isotropic: bool = False
    space: gym.Space | None = field(default=None, compare=False, repr=False)
    factor: np.ndarray | None = field(default=None, compare=False, repr=False)

    space_type: ClassVar[type[gym.Space]] = gym.spaces.Box
    estimates_under_noise: ClassVar[bool] = True
    family: ClassVar[str] = "Gaussian"
    space_kind: ClassVar[str] = "a continuous action space (a 1-d Box)"

    def __post_init__(self) -> None:
        if self.trace_budget is not None and not (
            np.isfinite(self.trace_budget) and self.trace_budget > 0
        ):
            raise ValueError(
                f"trace_budget must be a positive number or None, got {self.trace_budget!r}"
            )
        if self.covariance is None:
            return
        if np.ndim(self.covariance) == 0:
            validate_covariance(self.covariance, 1)  # a number: expanded to v I once bound
        else:
            object.__setattr__(self, "covariance", validate_covariance(self.covariance))

    def fits(self, space: gym.Space) -> bool:
        return isinstance(space, gym.spaces.Box) and len(space.shape) == 1

    def _bind(self, space: gym.spaces.Box) -> Gaussian:
        sigma = self.covariance
        if sigma is not None:
            sigma = validate_covariance(sigma, int(space.shape[0]))
        factor = None if sigma is None else covariance_factor(sigma)
        return dataclasses.replace(self, covariance=sigma, space=space, factor=factor)

    @property
    def dimension(self) -> int:
        return int(self.space.shape[0])

    @cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bound space's (low, high) as floats, made once, not at every step."""
        return self.space.low.astype(float), self.space.high.astype(float)

    def draw(self, rng, horizon):
        return (rng.standard_normal((horizon, self.dimension)),)

    def apply(self, intended, normals):
        low, high = self._bounds
        if self.factor is None:
            return np.clip(intended, low, high)
        return gaussian_perturb(intended, self.factor, normals, low, high)

    def unbounded(self, intended, normals):
        if self.factor is None:
            return np.asarray(intended, dtype=float)
        return gaussian_perturb(intended, self.factor, normals)

    def check(self, actions, n_active, who, episodes):
        d = self.dimension
        array = np.asarray(actions, dtype=float)
        if array.shape != (n_active, d) and array.size == n_active * d:
            array = array.reshape(n_active, d)
        if array.shape != (n_active, d):
            raise ValueError(
                f"{who} returned actions of shape {np.shape(actions)} for {n_active} active "
                f"episodes; expected ({n_active}, {d})"
            )
        bad = ~np.isfinite(array).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"{who} returned a non-finite action {array[i]} for episode {episodes[i]}"
            )
        return array

    def executable(self, actions):
        return np.clip(actions, *self._bounds)

    def bounded(self, actions, who, episodes, clip):
        low, high = self._bounds
        if clip:
            return np.clip(actions, low, high)
        outside = (actions < low) | (actions > high)
        if outside.any():
            i, k = (int(v) for v in np.argwhere(outside)[0])
            raise ValueError(
                f"{who} returned action {actions[i].tolist()} for episode {episodes[i]}, "
                f"outside the action space's bounds (component {k} must be in "
                f"[{low[k]:g}, {high[k]:g}]); clip it, or train with clip_supervisor=True "
                "(on the command line: --clip-supervisor)"
            )
        return actions

    def to_env(self, action):
        return action.astype(self.space.dtype)

    def tally(self, n_episodes):
        return _SquaredErrors(n_episodes, self.dimension)

    def updated(self, estimate):
        sigma = estimate.covariance
        trace = float(np.trace(sigma))
        if self.isotropic:
            sigma = np.eye(len(sigma)) * trace / len(sigma)
        if self.trace_budget is not None and trace > 0:
            sigma = self.trace_budget * sigma / (estimate.horizon * trace)
        return dataclasses.replace(self, covariance=sigma).bind(self.space)

    action_dtype = property(lambda self: np.dtype(np.float32))

    def placeholder(self, n: int) -> np.ndarray:
        return np.tile(self._bounds[0], (n, 1))

    @property
    def levels(self) -> dict[str, float]:
        """tr(Sigma), recorded as ``noise_trace`` (0 without noise)."""
        if self.covariance is None:
            return {"noise_trace": 0.0}
        trace = float(np.trace(np.atleast_2d(self.covariance)))
        # Continuous noise changes the action almost surely (clipping aside).
        return {"noise_trace": trace, "deviation_rate": 1.0 if trace > 0 else 0.0}

    @property
    def label(self) -> str:
        if np.ndim(self.covariance) == 0:
            return f"Sigma={float(self.covariance or 0.0):g} I"
        return f"tr Sigma={np.trace(self.covariance):.3g}"


@dataclass(frozen=True)
class UniformBox(Gaussian):
    """Every executed action drawn uniformly within a bounded ``Box``'s bounds.

    Not a noise DART injects: it makes the supervisor's rollouts those of a uniformly
    random policy, the baseline of the ``"random"`` normalisation (:func:`uniform_noise`).
    """

    family: ClassVar[str] = "uniform"

    def _bind(self, space: gym.spaces.Box) -> UniformBox:
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(
                f"a uniformly random policy needs finite action bounds; the env's action "
                f"space is {space} (the 'random' normalisation needs one, and 'auto' picks it "
                "where the supervisor's return is <= 0: give normalization='supervisor', "
                "--normalization supervisor)"
            )
        return dataclasses.replace(self, covariance=None, space=space, factor=None)

    def draw(self, rng, horizon):
        return (rng.random((horizon, self.dimension)),)

    def apply(self, intended, uniforms):
        low, high = self._bounds
        return low + uniforms * (high - low)

    def unbounded(self, intended, uniforms):
        return self.apply(intended, uniforms)  # (drawn inside the bounds)

    @property
    def levels(self) -> dict[str, float]:
        return {"noise_trace": math.nan, "deviation_rate": 1.0}

    @property
    def label(self) -> str:
        return "uniform"

    ignores_intended = property(lambda self: True)


def uniform_noise(space: gym.Space) -> Noise:
    """The noise that turns the supervisor into a uniformly random policy on ``space``:
    eps-greedy with eps = 1 over all K actions for a ``Discrete``, :class:`UniformBox`
    for a bounded ``Box``."""
    if isinstance(space, gym.spaces.Discrete):
        return EpsilonGreedy(1.0, law="uniform").bind(space)
    return UniformBox().bind(space)


#: The noise family of each kind of action space, the order in which they are tried.
FAMILIES: tuple[type[Noise], ...] = (EpsilonGreedy, Gaussian)


def noise_free(space: gym.Space) -> Noise:
    """The noise-free member of ``space``'s family: what collects without noise there."""
    for family in FAMILIES:
        if family().fits(space):
            return family.none(space)
    raise ValueError(f"dartil collects with a Discrete or a 1-d Box action space, got {space}")
