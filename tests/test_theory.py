"""The paper's bounds hold where everything can be computed exactly."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dartil.mdp import TabularModel
from dartil.theory import (
    MAX_TRAJECTORIES,
    agreement_tv_bound,
    best_epsilon,
    bhattacharyya,
    closed_form_epsilon,
    d_epsilon,
    epsilon_greedy_policy,
    exact_quantities,
    general_noise_bound,
    noise_bound,
    perfect_agreement_bound,
    ross_bagnell_bound,
    total_variation,
)


def random_mdp(seed: int, n_states: int, n_actions: int, n_outcomes: int = 2) -> TabularModel:
    rng = np.random.default_rng(seed)
    shape = (n_states, n_actions, n_outcomes)
    return TabularModel(
        next_states=rng.integers(0, n_states, shape),
        probabilities=rng.dirichlet(np.ones(n_outcomes), size=(n_states, n_actions)),
        rewards=np.zeros(shape),
        terminal=np.zeros(shape, dtype=bool),
        initial_distribution=rng.dirichlet(np.ones(n_states)),
    )


def _deterministic(policy, k):
    out = np.zeros((len(policy), k))
    out[np.arange(len(policy)), policy] = 1.0
    return out


def test_the_papers_worked_example():
    # T = 100, E d_0 = 0.99: "<= 15", precisely 14.1.
    assert perfect_agreement_bound(100, 0.99) == pytest.approx(14.107, abs=1e-3)
    assert agreement_tv_bound(1.0) == 0.0 and agreement_tv_bound(0.0) == 1.0
    assert ross_bagnell_bound(70, 0.2) == pytest.approx(14.0)
    assert ross_bagnell_bound(70, 3.0) == 70


def test_d_epsilon_by_hand():
    # K = 5, eps = 0.2, T = 4, J = 1: sqrt(0.05) * 0.8^(3/2)
    assert d_epsilon(1, 4, 0.2, 5) == pytest.approx(np.sqrt(0.05) * 0.8**1.5)
    assert d_epsilon(0, 4, 0.0, 5) == 1.0  # d_0: perfect agreement
    assert d_epsilon(2, 4, 0.0, 5) == 0.0


def test_closed_form_maximises_the_approximate_objective():
    T, k = 70, 5
    grid = np.linspace(1e-4, (k - 1) / k, 20001)
    for expected_J in (1.0, 7.0, 14.0, 30.0):
        objective = d_epsilon(expected_J, T, grid, k)  # Eq. 4
        assert grid[np.argmax(objective)] == pytest.approx(
            closed_form_epsilon(expected_J, T), abs=1e-3
        )


def test_best_epsilon_of_the_sample_estimate():
    T, k = 70, 5
    losses = np.array([2, 5, 30, 9])
    grid = np.linspace(1e-6, 0.8, 200001)
    sample = np.mean([d_epsilon(j, T, grid, k) for j in losses], axis=0)
    assert best_epsilon(losses, T, k) == pytest.approx(grid[np.argmax(sample)], abs=1e-4)
    # It differs from the closed form J_hat / T of the approximation (Jensen).
    assert best_epsilon(losses, T, k) != pytest.approx(losses.mean() / T, abs=1e-3)
    assert best_epsilon([0, 0], T, k) == 0.0
    # A sample estimate with two peaks (K = 2, T = 8): the global one is at eps = 0.5.
    assert best_epsilon([7, 1, 6, 7, 6], 8, 2) == pytest.approx(0.5, abs=1e-6)


def test_tv_by_enumeration_on_a_two_state_example_by_hand():
    # Two states, two actions; action a moves to state a with certainty; start in 0.
    model = TabularModel(
        next_states=np.array([[[0], [1]], [[0], [1]]]),
        probabilities=np.ones((2, 2, 1)),
        rewards=np.zeros((2, 2, 1)),
        terminal=np.zeros((2, 2, 1), dtype=bool),
        initial_distribution=np.array([1.0, 0.0]),
    )
    # p: always action 0; q: action 0 w.p. 0.7. T = 2: p puts 1 on (0,0,0,0,0);
    # q puts 0.49 there, so TV = 1 - 0.49 = 0.51.
    p = np.array([[1.0, 0.0], [1.0, 0.0]])
    q = np.array([[0.7, 0.3], [0.7, 0.3]])
    assert total_variation(model, p, q, 2) == pytest.approx(0.51)
    assert bhattacharyya(model, p, q, 2) == pytest.approx(np.sqrt(0.49))


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_states=st.integers(1, 3),
    n_actions=st.integers(2, 3),
    T=st.integers(1, 3),
    epsilon_fraction=st.floats(0.0, 1.0),
    data=st.data(),
)
def test_the_bounds_hold_on_random_small_mdps(seed, n_states, n_actions, T, epsilon_fraction, data):
    model = random_mdp(seed, n_states, n_actions)
    policy = st.lists(st.integers(0, n_actions - 1), min_size=n_states, max_size=n_states)
    learner = np.array(data.draw(policy))
    supervisor = np.array(data.draw(policy))
    epsilon = epsilon_fraction * (n_actions - 1) / n_actions
    exact = exact_quantities(model, learner, supervisor, epsilon, T)
    tolerance = 1e-9

    gap_noiseless = abs(exact.learner_loss - exact.supervisor_loss)
    assert gap_noiseless <= ross_bagnell_bound(T, exact.supervisor_loss) + tolerance  # Thm 4.1
    assert gap_noiseless <= perfect_agreement_bound(T, exact.d_zero) + tolerance  # Thm 4.3
    gap_noisy = abs(exact.learner_loss - exact.noisy_supervisor_loss)
    assert gap_noisy <= noise_bound(T, exact.d_epsilon) + tolerance  # Thm 5.1
    assert gap_noisy <= general_noise_bound(T, exact.bhattacharyya) + tolerance  # Cor. 5.2

    learner_distribution = _deterministic(learner, n_actions)
    noisy = epsilon_greedy_policy(supervisor, epsilon, n_actions)
    tv = total_variation(model, learner_distribution, noisy, T)
    assert tv <= exact.tv_bound + tolerance  # Le Cam, as Lemma 4.2 uses it
    assert tv >= exact.hellinger_squared / 2 - tolerance  # 1 - BC <= TV
    tv_deterministic = total_variation(
        model, learner_distribution, _deterministic(supervisor, n_actions), T
    )
    assert tv_deterministic <= agreement_tv_bound(exact.d_zero) + tolerance  # Lemma 4.2


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 10_000), T=st.integers(1, 3), data=st.data())
def test_dynamic_programming_bhattacharyya_equals_enumeration(seed, T, data):
    model = random_mdp(seed, 3, 2)
    rng = np.random.default_rng(seed)
    first = rng.dirichlet(np.ones(2), size=3)
    second = rng.dirichlet(np.ones(2), size=3)
    from dartil.theory import _trajectory_probabilities

    p = _trajectory_probabilities(model, first, T)
    q = _trajectory_probabilities(model, second, T)
    enumerated = sum(np.sqrt(p[key] * q.get(key, 0.0)) for key in p)
    assert bhattacharyya(model, first, second, T) == pytest.approx(enumerated, rel=1e-9)


def test_exact_d_epsilon_matches_its_definition_by_sampling():
    """E_theta d_eps by DP equals the mean of d_eps(J) over sampled learner trajectories."""
    model = random_mdp(3, 3, 3)
    learner, supervisor, T, epsilon = np.array([0, 1, 2]), np.array([0, 2, 2]), 6, 0.3
    exact = exact_quantities(model, learner, supervisor, epsilon, T)
    rng = np.random.default_rng(0)
    values = []
    for _ in range(40_000):
        s = rng.choice(3, p=model.initial_distribution)
        J = 0
        for _ in range(T):
            J += learner[s] != supervisor[s]
            b = rng.choice(2, p=model.probabilities[s, learner[s]])
            s = model.next_states[s, learner[s], b]
        values.append(d_epsilon(J, T, epsilon, 3))
    assert abs(np.mean(values) - exact.d_epsilon) < 5 * np.std(values) / np.sqrt(len(values))


def test_enumeration_refuses_large_problems_with_the_size():
    model = random_mdp(0, 30, 5, 5)
    p = _deterministic(np.zeros(30, dtype=int), 5)
    with pytest.raises(ValueError, match=r"needs up to [\d,]+ trajectories .*S=30.*T=10"):
        total_variation(model, p, p, 10)
    assert MAX_TRAJECTORIES >= 1_000_000


def test_theory_cli_plots_the_bound_and_the_gap(tmp_path):
    from tests.forked_cli import DARTIL, run_cli

    out = tmp_path / "theory.png"
    result = run_cli(
        [
            DARTIL,
            "theory",
            "gridworld",
            "--layout-seed",
            "2",
            "--demonstrations",
            "3",
            "--rollouts",
            "5",
            "--out",
            str(out),
        ],
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "DART's eps, closed form" in result.stdout and "Eq. 3 maximiser" in result.stdout
    assert out.stat().st_size > 1000 and out.with_suffix(".svg").exists()


def test_gridworld_sweep_is_consistent():
    from dartil.experiments.theory_plot import gridworld_theory

    frame, choices = gridworld_theory(
        3, demonstrations=3, rollouts=30, epsilons=np.array([0.0, 0.4])
    )
    # Theorem 5.1 holds on the 30 x 30 grid, computed exactly.
    assert np.all(frame["exact_gap"] <= frame["bound"] + 1e-9)
    # The sampled gap estimates the exact one, within 5 standard errors of 30 rollouts.
    assert np.all(frame["sampled_gap_se"] > 0)
    assert np.all(np.abs(frame["sampled_gap"] - frame["exact_gap"]) < 5 * frame["sampled_gap_se"])
    closed, maximiser = choices.values()
    assert closed == closed_form_epsilon(frame["learner_loss"][0], 70)
    assert 0 <= maximiser <= 0.8
