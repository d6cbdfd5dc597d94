"""The paper's analysis as code: its bounds, and the exact quantities they bound.

Notation (Secs. 4-5). T the horizon, K the number of actions, J(theta, theta* | xi) the
number of steps of trajectory xi where learner and supervisor disagree, E_theta the
expectation over the learner's trajectories, E_{theta*, eps} over the eps-greedy
supervisor's.

* Theorem 4.1 (Ross and Bagnell): |E_theta J - E_theta* J| <= min(T E_theta* J, T).
* Lemma 4.2: ||p_theta1 - p_theta2||_TV <= sqrt(1 - (E d_0)^2), d_0 = 1[J = 0].
* Theorem 4.3: |E_theta J - E_theta* J| <= T sqrt(1 - (E_theta* d_0)^2).
* Theorem 5.1: |E_theta J - E_{theta*, eps} J| <= T sqrt(1 - (E_theta d_eps)^2), with
  d_eps = (eps / (K - 1))^(J / 2) (1 - eps)^((T - J) / 2).
* Corollary 5.2: the same with E_theta prod_t sqrt(pi*(a_t | s_t)) for any noise.
* Eq. 3: eps* = argmax_eps E_theta d_eps; Eq. 4, its first-order approximation, is
  maximised in closed form by eps = E_theta J / T.

Two typos of the paper are fixed here (see PAPER_NOTES): Le Cam's inequality is
TV <= H sqrt(1 - H^2 / 4) = sqrt(1 - BC^2) with H^2 = 2 (1 - BC) and BC the
Bhattacharyya coefficient (not "TV <= H^2 / 4"), which is what Lemma 4.2 states; and the
re-weighted J_hat of Sec. 6.2 is a mean, not a sum.

On a small tabular MDP everything is computed exactly by dynamic programming over
(time, state): :func:`exact_quantities`. The total variation distance needs the
trajectories themselves, so :func:`total_variation` enumerates them, and refuses, naming
the count, when there are too many. Episodes run the full horizon (terminal flags of the
model are ignored).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import logsumexp

from dartil.mdp import TabularModel

__all__ = [
    "ExactQuantities",
    "agreement_tv_bound",
    "best_epsilon",
    "bhattacharyya",
    "closed_form_epsilon",
    "d_epsilon",
    "epsilon_greedy_policy",
    "exact_quantities",
    "general_noise_bound",
    "noise_bound",
    "perfect_agreement_bound",
    "ross_bagnell_bound",
    "total_variation",
]

#: The most trajectories :func:`total_variation` will enumerate.
MAX_TRAJECTORIES = 2_000_000


def d_epsilon(J, T: int, epsilon: float, n_actions: int):
    """d_eps = (eps / (K - 1))^(J / 2) (1 - eps)^((T - J) / 2) (Theorem 5.1).

    With eps = 0 it is d_0 = 1[J = 0], the indicator of perfect agreement (Lemma 4.2).
    """
    J = np.asarray(J, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        log = 0.5 * J * np.log(epsilon / (n_actions - 1)) + 0.5 * (T - J) * np.log1p(-epsilon)
    log = np.where(J == 0, 0.5 * T * np.log1p(-epsilon), log)  # 0 * log 0 = 0
    return np.exp(log)


def ross_bagnell_bound(T: int, expected_J: float) -> float:
    """Theorem 4.1: min(T E_theta* J, T)."""
    return float(min(T * expected_J, T))


def agreement_tv_bound(expected_d0: float) -> float:
    """Lemma 4.2: the TV distance of two deterministic agents, <= sqrt(1 - (E d_0)^2)."""
    return float(np.sqrt(max(0.0, 1.0 - expected_d0**2)))


def perfect_agreement_bound(T: int, expected_d0: float) -> float:
    """Theorem 4.3: T sqrt(1 - (E_theta* d_0)^2). T = 100, E d_0 = 0.99 gives 14.1."""
    return T * agreement_tv_bound(expected_d0)


def noise_bound(T: int, expected_d_epsilon: float) -> float:
    """Theorem 5.1: T sqrt(1 - (E_theta d_eps)^2)."""
    return T * agreement_tv_bound(expected_d_epsilon)


def general_noise_bound(T: int, expected_root_likelihood: float) -> float:
    """Corollary 5.2: T sqrt(1 - (E_theta prod_t sqrt(pi*(a_t | s_t)))^2), any noise."""
    return T * agreement_tv_bound(expected_root_likelihood)


def closed_form_epsilon(expected_J: float, T: int) -> float:
    """The maximiser eps = E_theta J / T of the approximate objective of Eq. 4."""
    return float(expected_J) / T


def best_epsilon(losses, T: int, n_actions: int) -> float:
    """The maximiser over eps in [0, (K-1)/K] of the sample estimate of Eq. 3 itself,
    (1/C) sum_c d_eps(J_c), not of its first-order approximation (compare
    :func:`closed_form_epsilon`)."""
    losses = np.asarray(losses, dtype=float)
    ceiling = (n_actions - 1) / n_actions
    if np.all(losses == 0):
        return 0.0

    def negative_log_objective(epsilon: float) -> float:
        log_terms = 0.5 * losses * np.log(epsilon / (n_actions - 1)) + 0.5 * (
            T - losses
        ) * np.log1p(-epsilon)
        return -float(logsumexp(log_terms) - np.log(len(losses)))

    # The mean of d_eps over rollouts can have several peaks: search a grid (both ends
    # included), then refine around the best point.
    grid = np.linspace(1e-12, ceiling, 401)
    values = np.array([negative_log_objective(e) for e in grid])
    best = int(np.argmin(values))
    low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    result = minimize_scalar(
        negative_log_objective, bounds=(low, high), method="bounded", options={"xatol": 1e-10}
    )
    return float(result.x if result.fun <= values[best] else grid[best])


def epsilon_greedy_policy(policy: np.ndarray, epsilon: float, n_actions: int) -> np.ndarray:
    """The ``(S, A)`` action distribution of the eps-greedy version of ``policy`` (S,)."""
    distribution = np.full((len(policy), n_actions), epsilon / (n_actions - 1))
    distribution[np.arange(len(policy)), policy] = 1.0 - epsilon
    return distribution


def _deterministic(policy: np.ndarray, n_actions: int) -> np.ndarray:
    distribution = np.zeros((len(policy), n_actions))
    distribution[np.arange(len(policy)), policy] = 1.0
    return distribution


def _state_transitions(model: TabularModel, weights: np.ndarray) -> np.ndarray:
    """``(S, S)``: sum_a weights(s, a) P(s' | s, a); with an action distribution as the
    weights, P(s' | s) under that policy."""
    n = model.n_states
    per_action = np.zeros((n, model.n_actions, n))
    states = np.arange(n)[:, None, None]
    actions = np.arange(model.n_actions)[None, :, None]
    np.add.at(per_action, (states, actions, model.next_states), model.probabilities)
    return np.einsum("sa,sat->st", weights, per_action)


def _expected_loss(model, distribution, mismatch, T) -> float:
    """E sum_{t < T} mismatch(s_t) with actions from ``distribution``."""
    transitions = _state_transitions(model, distribution)
    occupancy, total = model.initial_distribution.copy(), 0.0
    for _ in range(T):
        total += occupancy @ mismatch
        occupancy = occupancy @ transitions
    return float(total)


def bhattacharyya(model: TabularModel, first: np.ndarray, second: np.ndarray, T: int) -> float:
    """BC = sum over T-step trajectories of sqrt(p_1(xi) p_2(xi)), by dynamic programming.

    ``first`` and ``second`` are action distributions ``(S, A)``. With the dynamics shared,
    sqrt(p_1 p_2) = p(s_0) prod_t sqrt(pi_1(a_t|s_t) pi_2(a_t|s_t)) P(s_t+1 | s_t, a_t),
    so a forward pass carries the weight sqrt(pi_1 pi_2) per step.
    """
    transitions = _state_transitions(model, np.sqrt(first * second))
    mass = model.initial_distribution.copy()
    for _ in range(T):
        mass = mass @ transitions
    return float(mass.sum())


@dataclass(frozen=True)
class ExactQuantities:
    """The quantities of Secs. 4-5 for a learner and an eps-greedy supervisor, exactly.

    Attributes:
        learner_loss: E_theta J.
        supervisor_loss: E_theta* J (the deterministic supervisor).
        noisy_supervisor_loss: E_{theta*, eps} J.
        d_epsilon: E_theta d_eps (equal to the Bhattacharyya coefficient below).
        d_zero: E_theta* d_0, the probability of perfect agreement along the supervisor's
            trajectories (equal to E_theta d_0).
        bhattacharyya: BC(p_theta, p_{theta*, eps}).
        hellinger_squared: H^2 = 2 (1 - BC), the paper's convention.
        tv_bound: sqrt(1 - BC^2), Le Cam's bound on the TV distance (typo fixed).
    """

    learner_loss: float
    supervisor_loss: float
    noisy_supervisor_loss: float
    d_epsilon: float
    d_zero: float
    bhattacharyya: float
    hellinger_squared: float
    tv_bound: float


def exact_quantities(
    model: TabularModel, learner: np.ndarray, supervisor: np.ndarray, epsilon: float, T: int
) -> ExactQuantities:
    """Exact E J's, E d_eps, BC and Hellinger for deterministic ``learner`` and
    ``supervisor`` policies ``(S,)`` and the eps-greedy supervisor, over T steps."""
    k = model.n_actions
    learner, supervisor = np.asarray(learner), np.asarray(supervisor)
    mismatch = (learner != supervisor).astype(float)
    learner_distribution = _deterministic(learner, k)
    supervisor_distribution = _deterministic(supervisor, k)
    noisy = epsilon_greedy_policy(supervisor, epsilon, k)
    coefficient = bhattacharyya(model, learner_distribution, noisy, T)
    return ExactQuantities(
        learner_loss=_expected_loss(model, learner_distribution, mismatch, T),
        supervisor_loss=_expected_loss(model, supervisor_distribution, mismatch, T),
        noisy_supervisor_loss=_expected_loss(model, noisy, mismatch, T),
        d_epsilon=coefficient,
        d_zero=bhattacharyya(model, learner_distribution, supervisor_distribution, T),
        bhattacharyya=coefficient,
        hellinger_squared=2.0 * (1.0 - coefficient),
        tv_bound=agreement_tv_bound(coefficient),
    )


def _trajectory_probabilities(model: TabularModel, distribution: np.ndarray, T: int):
    """Every T-step trajectory's probability, as a dict keyed by its (s, a, ...) tuple."""
    probabilities = {(s,): p for s, p in enumerate(model.initial_distribution) if p > 0}
    for _ in range(T):
        extended = {}
        for path, p in probabilities.items():
            s = path[-1]
            for a in range(model.n_actions):
                pa = p * distribution[s, a]
                if pa == 0:
                    continue
                for s_next, q in zip(
                    model.next_states[s, a], model.probabilities[s, a], strict=True
                ):
                    if q > 0:
                        key = (*path, a, int(s_next))
                        extended[key] = extended.get(key, 0.0) + pa * q
        probabilities = extended
    return probabilities


def total_variation(model: TabularModel, first: np.ndarray, second: np.ndarray, T: int) -> float:
    """||p_1 - p_2||_TV over T-step trajectories, by enumerating them.

    Refuses (ValueError, with the count) when there could be more than
    :data:`MAX_TRAJECTORIES` trajectories, (S A B)^T S.
    """
    worst = model.n_states * (model.n_actions * model.next_states.shape[2]) ** T
    if worst > MAX_TRAJECTORIES:
        raise ValueError(
            f"total variation by enumeration needs up to {worst:,} trajectories "
            f"(S={model.n_states}, A={model.n_actions}, B={model.next_states.shape[2]}, "
            f"T={T}); the limit is {MAX_TRAJECTORIES:,}: use a smaller MDP or horizon"
        )
    p = _trajectory_probabilities(model, first, T)
    q = _trajectory_probabilities(model, second, T)
    return 0.5 * sum(abs(p.get(key, 0.0) - q.get(key, 0.0)) for key in set(p) | set(q))
