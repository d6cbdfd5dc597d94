import itertools

import gymnasium as gym
import numpy as np
import pytest

import dartil
from dartil.mdp import TabularModel, evaluate_policy, value_iteration


def _random_mdp(rng, n_states=3, n_actions=2, n_outcomes=2) -> TabularModel:
    shape = (n_states, n_actions, n_outcomes)
    probabilities = rng.dirichlet(np.ones(n_outcomes), size=(n_states, n_actions))
    return TabularModel(
        next_states=rng.integers(0, n_states, shape),
        probabilities=probabilities,
        rewards=rng.normal(size=shape),
        terminal=np.zeros(shape, dtype=bool),
        initial_distribution=np.full(n_states, 1 / n_states),
    )


def _discounted_values(model: TabularModel, policy, gamma: float) -> np.ndarray:
    """V of a deterministic policy by solving (I - gamma P_pi) V = r_pi exactly."""
    n = model.n_states
    transition = np.zeros((n, n))
    reward = np.zeros(n)
    for s in range(n):
        a = policy[s]
        for s_next, p, r in zip(
            model.next_states[s, a], model.probabilities[s, a], model.rewards[s, a], strict=True
        ):
            transition[s, s_next] += p
            reward[s] += p * r
    return np.linalg.solve(np.eye(n) - gamma * transition, reward)


@pytest.mark.parametrize("seed", range(10))
def test_value_iteration_is_optimal_by_brute_force(seed):
    model = _random_mdp(np.random.default_rng(seed))
    gamma = 0.9
    supervisor = dartil.TabularSupervisor(model, gamma=gamma)
    best = _discounted_values(model, supervisor.policy, gamma)
    np.testing.assert_allclose(best, supervisor.values, atol=1e-8)
    for policy in itertools.product(range(model.n_actions), repeat=model.n_states):
        assert np.all(_discounted_values(model, policy, gamma) <= best + 1e-8)


def test_ties_go_to_the_lowest_action():
    # Actions 0 and 2 are identical and best; action 1 is worse.
    next_states = np.zeros((1, 3, 1), dtype=int)
    model = TabularModel(
        next_states=next_states,
        probabilities=np.ones((1, 3, 1)),
        rewards=np.array([[[1.0], [0.5], [1.0]]]),
        terminal=np.zeros((1, 3, 1), dtype=bool),
        initial_distribution=np.ones(1),
    )
    assert dartil.TabularSupervisor(model).policy.tolist() == [0]


def test_expected_return_matches_sampled_supervisor_rollouts(grid_supervisor, make_grid):
    env = make_grid()
    returns = []
    for episode in range(300):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            action = grid_supervisor.act(None, [env])[0]
            _, reward, terminated, truncated, _ = env.step(int(action))
            total += reward
            done = terminated or truncated
        returns.append(total)
    exact = grid_supervisor.expected_return(70)
    assert abs(np.mean(returns) - exact) < 5 * np.std(returns) / np.sqrt(len(returns))
    assert exact > 0


@pytest.mark.parametrize("layout", range(5))
def test_supervisor_reaches_the_goal_and_stays_there(layout):
    """Without slips the optimal policy walks to the goal well within T and stays."""
    env = dartil.GridWorld(layout_seed=layout, slip_probability=0.0)
    supervisor = dartil.TabularSupervisor.from_env(env)
    env.reset(seed=0)
    goal = env.state_index(*env.goal)
    visited = []
    for _ in range(env.horizon):
        env.step(int(supervisor.act(None, [env])[0]))
        visited.append(env.s)
    arrival = visited.index(goal)
    assert arrival < 50
    assert all(s == goal for s in visited[arrival:])


def test_toy_text_p_table():
    env = gym.make("FrozenLake-v1")
    supervisor = dartil.TabularSupervisor.from_env(env)
    assert supervisor.policy.shape == (16,)
    env.reset(seed=0)
    assert supervisor.act(None, [env]).tolist() == [supervisor.policy[0]]
    # The known optimum of slippery FrozenLake 4x4 reaches the goal ~74% of the time; its
    # expected return, computed forward here from Gymnasium's own P table (the state
    # distribution pushed through 100 steps of the policy), is the supervisor's exactly.
    P, n = env.unwrapped.P, env.observation_space.n
    distribution, reward = np.eye(n)[0], 0.0
    for _ in range(100):
        after = np.zeros(n)
        for state in np.flatnonzero(distribution):
            for probability, to, gain, done in P[state][supervisor.policy[state]]:
                reward += distribution[state] * probability * gain
                if not done:
                    after[to] += distribution[state] * probability
        distribution = after
    assert 0.7 < reward < 0.78
    assert supervisor.expected_return(100) == pytest.approx(reward, abs=1e-9)


def test_env_without_a_model_is_refused():
    with pytest.raises(TypeError, match="exposes no exact model"):
        dartil.TabularSupervisor.from_env(gym.make("CartPole-v1"))


def test_value_iteration_gamma_check():
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\)"):
        value_iteration(_random_mdp(np.random.default_rng(0)), gamma=1.0)


def test_model_checks_its_probabilities():
    model = _random_mdp(np.random.default_rng(0))
    with pytest.raises(ValueError, match="sum to"):
        TabularModel(
            model.next_states,
            model.probabilities * 0.5,
            model.rewards,
            model.terminal,
            model.initial_distribution,
        )


def test_evaluate_policy_on_a_hand_example():
    # One state, reward 1 per step, terminates with probability 0.5 each step.
    model = TabularModel(
        next_states=np.zeros((1, 1, 2), dtype=int),
        probabilities=np.array([[[0.5, 0.5]]]),
        rewards=np.ones((1, 1, 2)),
        terminal=np.array([[[True, False]]]),
        initial_distribution=np.ones(1),
    )
    # E[return over 3 steps] = 1 + 0.5 + 0.25
    assert evaluate_policy(model, np.zeros(1, dtype=int), 3) == pytest.approx(1.75)


@pytest.mark.parametrize(
    ("grid", "layouts"),
    [({"size": 30}, 10), ({"size": 15, "layout": "authors", "slip": "authors"}, 40)],
    ids=["paper-30x30", "authors-15x15"],
)
def test_policy_iteration_gives_value_iterations_policy_on_50_layouts(grid, layouts):
    from dartil.mdp import greedy_policy, policy_iteration

    for layout in range(layouts):
        model = dartil.GridWorld(layout_seed=layout, **grid).tabular_model()
        values, q_values = value_iteration(model, gamma=0.99, tolerance=1e-10)
        exact_values, exact_q = policy_iteration(model, gamma=0.99)
        np.testing.assert_allclose(exact_values, values, atol=1e-7)
        np.testing.assert_array_equal(greedy_policy(exact_q), greedy_policy(q_values))
    # The supervisor solves exactly unless it is given a tolerance.
    supervisor = dartil.TabularSupervisor(model)
    np.testing.assert_array_equal(supervisor.values, exact_values)
    iterated = dartil.TabularSupervisor(model, tolerance=1e-10)
    np.testing.assert_array_equal(iterated.values, values)


def test_policy_iteration_refuses_an_undiscounted_problem():
    from dartil.mdp import policy_iteration

    model = dartil.GridWorld(size=3).tabular_model()
    with pytest.raises(ValueError, match="gamma must be in"):
        policy_iteration(model, gamma=1.0)


def test_the_supervisor_reads_each_envs_current_state_whatever_it_is_asked_with(make_grid):
    import pickle

    envs = [make_grid() for _ in range(3)]
    supervisor = dartil.TabularSupervisor.from_env(envs[0])
    for i, env in enumerate(envs):
        env.reset(seed=i)
    asked = tuple(envs)
    first = supervisor.act(None, asked)
    for env in envs:  # the envs move on: the same tuple must give the new states' actions
        for _ in range(5):
            env.step(1)
    expected = supervisor.policy[[env.unwrapped.s for env in envs]]
    assert np.array_equal(supervisor.act(None, asked), expected)
    assert np.array_equal(supervisor.act(None, list(envs)), expected)
    assert np.array_equal(supervisor.act(None, asked[1:]), expected[1:])
    assert len(first) == 3
    # The envs it was last asked about are not part of the supervisor when it travels.
    assert "_inner" not in pickle.loads(pickle.dumps(supervisor)).__dict__


def test_a_bad_supervisor_option_names_the_ones_it_takes():
    from dartil.supervisors import make_supervisor

    pytest.importorskip("mujoco")
    from functools import partial

    from dartil.envs.mujoco import make_mujoco

    with pytest.raises(ValueError, match=r"bad option in \{'pth': 'x'\}.*\(it takes path\)"):
        make_supervisor("expert", partial(make_mujoco, "Hopper-v5"), pth="x")
