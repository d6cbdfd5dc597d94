import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dartil
from dartil.envs.gridworld import ACTIONS, GOAL, PENALTY


def test_registered_and_passes_check_env():
    env = gym.make("dartil/GridWorld-v0", layout_seed=3)
    assert isinstance(env.unwrapped, dartil.GridWorld)
    for mode in ("ansi", "rgb_array"):
        check_env(
            gym.make("dartil/GridWorld-v0", layout_seed=3, render_mode=mode).unwrapped,
            skip_render_check=False,
        )
    frame = dartil.GridWorld(render_mode="rgb_array").render()
    assert frame.shape == (240, 240, 3) and frame.dtype == np.uint8


def test_layout_follows_the_paper():
    fractions = []
    for seed in range(20):
        env = dartil.GridWorld(layout_seed=seed)
        assert env.cells.shape == (30, 30)
        (sx, sy), (gx, gy) = env.start, env.goal
        assert env.cells[sy, sx] != PENALTY and env.cells[gy, gx] == GOAL
        assert (env.cells == GOAL).sum() == 1
        assert 15 <= abs(sx - gx) + abs(sy - gy) <= 35
        fractions.append((env.cells == PENALTY).sum() / (900 - 2))
    n = 20 * 898
    assert abs(np.mean(fractions) - 0.08) < 5 * np.sqrt(0.08 * 0.92 / n)


def test_layout_seed_fixes_the_layout_and_reset_seed_the_episode():
    a, b, c = (dartil.GridWorld(layout_seed=s) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.cells, b.cells)
    assert a.start == b.start and not np.array_equal(a.cells, c.cells)

    def trajectory(env, seed):
        obs, _ = env.reset(seed=seed)
        states = [tuple(obs)]
        for _ in range(30):
            obs, *_ = env.step(1)
            states.append(tuple(obs))
        return states

    assert trajectory(a, 0) == trajectory(b, 0)
    assert trajectory(a, 0) != trajectory(a, 1)
    assert trajectory(a, 0)[0] == trajectory(a, 1)[0] == a.start  # fixed start state


def test_episode_lasts_the_horizon_and_is_truncated():
    env = dartil.GridWorld(layout_seed=0)
    env.reset(seed=0)
    for t in range(70):
        _, _, terminated, truncated, _ = env.step(4)
        assert not terminated
        assert truncated == (t == 69)


def test_transition_model_by_hand():
    env = dartil.GridWorld(layout_seed=0)
    # An interior cell, action Right: the right neighbour w.p. 0.84, each other 0.04.
    s = env.state_index(10, 10)
    table = {s_next: p for p, s_next, _, _ in env.P[s][ACTIONS.index("Right")]}
    assert table == pytest.approx(
        {
            env.state_index(11, 10): 0.84,
            env.state_index(9, 10): 0.04,
            env.state_index(10, 11): 0.04,
            env.state_index(10, 9): 0.04,
            s: 0.04,
        }
    )
    # The corner (0, 0), action Left: the wall clips Left, so the intended cell is the
    # corner itself (0.84); the other adjacent states, (1, 0) and (0, 1), get 0.16 / 2.
    corner = env.state_index(0, 0)
    table = {s_next: p for p, s_next, _, _ in env.P[corner][ACTIONS.index("Left")]}
    assert table == pytest.approx(
        {corner: 0.84, env.state_index(1, 0): 0.08, env.state_index(0, 1): 0.08}
    )
    # An edge cell (5, 0), action Stay: itself 0.84, its three neighbours 0.16 / 3 each.
    edge = env.state_index(5, 0)
    table = {s_next: p for p, s_next, _, _ in env.P[edge][ACTIONS.index("Stay")]}
    assert table == pytest.approx(
        {
            edge: 0.84,
            env.state_index(4, 0): 0.16 / 3,
            env.state_index(6, 0): 0.16 / 3,
            env.state_index(5, 1): 0.16 / 3,
        }
    )


@pytest.mark.parametrize("size", [2, 3, 30])
def test_the_intended_cell_has_probability_084_everywhere(size):
    model = dartil.GridWorld(size=size).tabular_model()
    np.testing.assert_allclose(model.probabilities.sum(axis=2), 1.0)
    np.testing.assert_allclose(model.probabilities[:, :, 0], 0.84)
    slips = model.probabilities[:, :, 1:] > 0
    # Slips never land on the intended cell.
    assert not np.any((model.next_states[:, :, 1:] == model.next_states[:, :, :1]) & slips)


def test_sampled_steps_match_the_model():
    env = dartil.GridWorld(layout_seed=0)
    model = env.tabular_model()
    env.reset(seed=0)
    s, a, n = env.state_index(0, 7), ACTIONS.index("Left"), 40_000  # an edge, into the wall
    counts: dict[int, int] = {}
    for _ in range(n):
        env.s = s
        env.step(a)
        counts[env.s] = counts.get(env.s, 0) + 1
    expected: dict[int, float] = {}
    for s_next, p in zip(model.next_states[s, a], model.probabilities[s, a], strict=True):
        expected[int(s_next)] = expected.get(int(s_next), 0.0) + p
    assert set(counts) == set(expected)
    for s_next, p in expected.items():
        assert abs(counts[s_next] / n - p) < 5 * np.sqrt(p * (1 - p) / n)


def test_rewards_goal_keeps_paying():
    env = dartil.GridWorld(layout_seed=0, slip_probability=0.0)
    env.reset(seed=0)
    env.s = env.state_index(*env.goal)
    rewards = [env.step(ACTIONS.index("Stay"))[1] for _ in range(5)]
    assert rewards == [10.0] * 5
    penalty = np.argwhere(env.cells == PENALTY)[0]
    env.s = env.state_index(penalty[1], penalty[0])
    assert env.step(ACTIONS.index("Stay"))[1] == -10.0
    blank = np.argwhere(env.cells == 0)[0]
    env.s = env.state_index(blank[1], blank[0])
    assert env.step(ACTIONS.index("Stay"))[1] == pytest.approx(-0.02)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"size": 1}, "size must be an integer >= 2, got 1"),
        ({"horizon": 0}, "horizon must be a positive integer, got 0"),
        ({"slip_probability": 1.2}, r"slip_probability must be in \[0, 1\], got 1.2"),
        ({"render_mode": "human"}, "render_mode must be one of"),
    ],
)
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        dartil.GridWorld(**kwargs)


def test_invalid_action():
    env = dartil.GridWorld()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 5\), got 9"):
        env.step(9)
