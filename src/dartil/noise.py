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
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "choose_supervisor",
    "covariance_factor",
    "epsilon_greedy",
    "gaussian",
    "gaussian_perturb",
    "perturb",
    "validate_covariance",
    "validate_epsilon",
]


def validate_epsilon(epsilon: float, name: str = "epsilon") -> float:
    """Return ``epsilon`` as a float, or raise naming the parameter if it is not in [0, 1]."""
    try:
        value = float(epsilon)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number in [0, 1], got {epsilon!r}") from None
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {epsilon!r}")
    return value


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
    deviate = np.asarray(uniforms) < epsilon
    return np.where(deviate, (intended + offsets) % n_actions, intended).astype(
        intended.dtype, copy=False
    )


def epsilon_greedy(
    intended: int | np.ndarray,
    epsilon: float,
    n_actions: int,
    rng: np.random.Generator,
) -> int | np.ndarray:
    """Sample the epsilon-greedy supervisor's executed action(s) (Sec. 5.1).

    Args:
        intended: the supervisor's intended action, a scalar or an array of them.
        epsilon: probability of executing some other action, in [0, 1].
        n_actions: K, the number of discrete actions.
        rng: the random generator to draw from.

    Returns:
        The executed action(s), the same shape as ``intended`` (a Python int for a scalar).
    """
    epsilon = validate_epsilon(epsilon)
    n_actions = _validate_n_actions(n_actions)
    actions = np.asarray(intended)
    if not np.issubdtype(actions.dtype, np.integer):
        raise TypeError(f"intended must hold integer actions, got dtype {actions.dtype}")
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        bad = actions[(actions < 0) | (actions >= n_actions)].ravel()[0]
        raise ValueError(f"intended actions must be in [0, {n_actions}), got {bad}")
    uniforms = rng.random(actions.shape)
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
            f"{dimension} dimensions"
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
