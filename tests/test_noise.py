import numpy as np
import pytest

from dartil.noise import choose_supervisor, epsilon_greedy


def _five_sigma(p: float, n: int) -> float:
    """Tolerance for an empirical frequency of n Bernoulli(p) draws: five standard errors."""
    return 5 * np.sqrt(p * (1 - p) / n)


@pytest.mark.parametrize("epsilon", [0.1, 0.3, 0.5, 0.9])
def test_epsilon_greedy_matches_the_papers_distribution(epsilon):
    n, k, intended = 200_000, 5, 2
    rng = np.random.default_rng(0)
    actions = epsilon_greedy(np.full(n, intended), epsilon, k, rng)
    frequencies = np.bincount(actions, minlength=k) / n
    assert abs(frequencies[intended] - (1 - epsilon)) < _five_sigma(1 - epsilon, n)
    other = epsilon / (k - 1)
    for a in range(k):
        if a != intended:
            assert abs(frequencies[a] - other) < _five_sigma(other, n)


def test_epsilon_greedy_deviates_from_each_intended_action_alike():
    n, k, epsilon = 100_000, 4, 0.4
    rng = np.random.default_rng(1)
    intended = rng.integers(0, k, n)
    actions = epsilon_greedy(intended, epsilon, k, rng)
    for a in range(k):
        chosen = actions[intended == a]
        m = len(chosen)
        assert abs(np.mean(chosen == a) - (1 - epsilon)) < _five_sigma(1 - epsilon, m)


def test_epsilon_zero_never_deviates():
    intended = np.random.default_rng(2).integers(0, 5, 10_000)
    actions = epsilon_greedy(intended, 0.0, 5, np.random.default_rng(3))
    np.testing.assert_array_equal(actions, intended)


def test_epsilon_k_minus_one_over_k_is_uniform():
    n, k = 200_000, 5
    actions = epsilon_greedy(np.zeros(n, dtype=int), (k - 1) / k, k, np.random.default_rng(4))
    frequencies = np.bincount(actions, minlength=k) / n
    np.testing.assert_allclose(frequencies, 1 / k, atol=_five_sigma(1 / k, n))


def test_epsilon_one_never_takes_the_intended_action():
    actions = epsilon_greedy(np.full(5_000, 3), 1.0, 5, np.random.default_rng(5))
    assert not np.any(actions == 3)


def test_scalar_in_scalar_out_and_determinism():
    a = epsilon_greedy(1, 0.5, 5, np.random.default_rng(6))
    b = epsilon_greedy(1, 0.5, 5, np.random.default_rng(6))
    assert isinstance(a, int) and a == b


@pytest.mark.parametrize("epsilon", [-0.1, 1.5, float("nan")])
def test_bad_epsilon_names_parameter_and_value(epsilon):
    with pytest.raises(ValueError, match=r"epsilon must be in \[0, 1\], got"):
        epsilon_greedy(0, epsilon, 5, np.random.default_rng())


def test_bad_actions_and_action_counts_are_refused():
    rng = np.random.default_rng()
    with pytest.raises(ValueError, match="n_actions must be >= 2"):
        epsilon_greedy(0, 0.1, 1, rng)
    with pytest.raises(ValueError, match=r"intended actions must be in \[0, 5\), got 7"):
        epsilon_greedy(np.array([1, 7]), 0.1, 5, rng)
    with pytest.raises(TypeError, match="integer actions"):
        epsilon_greedy(np.array([0.5]), 0.1, 5, rng)


def test_beta_mixture_at_the_extremes_and_half():
    u = np.random.default_rng(7).random(100_000)
    assert choose_supervisor(1.0, u).all()
    assert not choose_supervisor(0.0, u).any()
    assert abs(choose_supervisor(0.5, u).mean() - 0.5) < _five_sigma(0.5, len(u))
