"""Noise injected into the supervisor, and the per-step choice of who acts.

The epsilon-greedy supervisor of Sec. 5.1 takes its intended action pi*(s) with
probability ``1 - epsilon`` and each of the ``K - 1`` other actions with probability
``epsilon / (K - 1)``. (Not "a uniformly random action among all K", which is what the
authors' grid-world code did: its true disagreement rate was ``epsilon (K - 1) / K``.)

The beta mixture of DAgger (Alg. 1) lets the supervisor act with probability ``beta`` at
each step and the current learner otherwise.
"""

from __future__ import annotations

import numpy as np

__all__ = ["choose_supervisor", "epsilon_greedy", "perturb", "validate_epsilon"]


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
