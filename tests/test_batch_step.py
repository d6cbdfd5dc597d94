"""The Grid World's batch step (dartil.envs.lockstep) and the generators it draws ahead
(dartil.batch_random): the same histories, bit for bit, as stepping one env at a time."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from sklearn.tree import DecisionTreeClassifier

import dartil
from dartil import rollout
from dartil.batch_random import CoinPlan, supports
from dartil.envs.lockstep import StepError, batch_stepper
from dartil.methods import Behavior
from dartil.noise import EpsilonGreedy
from dartil.rollout import Purpose, RolloutError, RolloutRequest, collect, episode_seeds


def _twins(n, seed):
    seeds = np.random.default_rng(seed).integers(1 << 62, size=n)
    return [np.random.default_rng(int(s)) for s in seeds], [
        np.random.default_rng(int(s)) for s in seeds
    ]


@pytest.mark.parametrize("buffered", [False, True])
def test_a_coin_plan_gives_what_each_generator_would(buffered):
    # Each step: u = random(); on u < p, integers(k): the Grid World's slip.
    generators, references = _twins(6, seed=int(buffered))
    if buffered:  # a 32-bit half already kept by PCG64 changes where the next one comes from
        for g, r in zip(generators, references, strict=True):
            g.integers(3), r.integers(3)
    steps, p = 80, 0.4
    plan = CoinPlan(generators, steps, p)
    ks = np.random.default_rng(9).integers(2, 7, size=(6, steps))
    levels = 60  # every k of 2 .. 6 divides it
    codes = plan.codes(levels)
    for row, reference in enumerate(references):
        for t in range(steps):
            heads = reference.random() < p
            assert plan.heads[row, t] == heads
            if heads:
                k = ks[row, t]
                assert codes[row, t] // (levels // k) == reference.integers(k)
            else:
                assert codes[row, t] == levels
    assert 0.3 < plan.heads.mean() < 0.5 and not plan.rejects([2, 3, 4, 5, 6])
    # Left where their own calls would have left them, at any step of each row.
    taken = [0, 1, 17, 40, 79, 80]
    generators, references = _twins(6, seed=int(buffered))
    plan = CoinPlan(generators, steps, p)
    for reference, n in zip(references, taken, strict=True):
        for _ in range(n):
            if reference.random() < p:
                reference.integers(4)
    plan.leave(taken)
    for g, r in zip(generators, references, strict=True):
        assert g.bit_generator.state == r.bit_generator.state
        assert g.integers(7) == r.integers(7) and g.random() == r.random()


def test_a_half_numpy_would_redraw_for_is_reported():
    generators, _ = _twins(2, seed=3)
    plan = CoinPlan(generators, 30, 0.5)
    assert not plan.rejects([2, 3, 4, 5])
    row, t = np.argwhere(plan.heads)[0]
    plan.halves[row, t] = 0  # 0 * k leaves 0 < (2**32 - k) % k for odd k: numpy redraws
    assert plan.rejects([3]) and plan.rejects([2, 5]) and not plan.rejects([2, 4])
    assert plan.rejects([1])  # integers(1) draws nothing: the plan does not fit
    assert not supports([np.random.Generator(np.random.MT19937(0))])
    with pytest.raises(TypeError, match="PCG64"):
        CoinPlan([np.random.Generator(np.random.MT19937(0))], 3, 0.5)


def _collect(batched, monkeypatch, behavior, learner=None, **grid):
    envs = [gym.make("dartil/GridWorld-v0", **grid) for _ in range(12)]
    supervisor = dartil.TabularSupervisor.from_env(envs[0])
    used = []

    def spy(envs, steps):
        stepper = batch_stepper(envs, steps) if batched else None
        used.append(stepper is not None)
        return stepper

    with monkeypatch.context() as patch:
        patch.setattr(rollout, "batch_stepper", spy)
        request = RolloutRequest(
            episode_seeds(4, 2, Purpose.TRAIN, 12), behavior, 70, 5, learner=learner
        )
        batch = collect(envs, supervisor, request)
    assert used == [batched]
    grids = [env.unwrapped for env in envs]
    after = [(grid.s, grid.t, grid.np_random.bit_generator.state) for grid in grids]
    return batch, after


def _fitted_tree():
    rng = np.random.default_rng(0)
    observations = rng.integers(0, 30, size=(300, 2))
    return DecisionTreeClassifier(max_depth=3, random_state=0).fit(
        observations, rng.integers(0, 5, 300)
    )


@pytest.mark.parametrize(
    "grid",
    [{"layout_seed": 1}, {"layout_seed": 2, "slip": "authors", "layout": "authors", "size": 15}],
)
@pytest.mark.parametrize("who", ["supervisor", "noisy supervisor", "learner"])
def test_collect_with_the_batch_step_equals_stepping_one_env_at_a_time(monkeypatch, grid, who):
    behavior, learner = {
        "supervisor": (Behavior(1.0), None),
        "noisy supervisor": (Behavior(1.0, EpsilonGreedy(0.5)), _fitted_tree()),
        "learner": (Behavior(0.0), _fitted_tree()),
    }[who]
    batched, after_batched = _collect(True, monkeypatch, behavior, learner, **grid)
    single, after_single = _collect(False, monkeypatch, behavior, learner, **grid)
    for name in (*rollout._STEP_FIELDS, *rollout._EPISODE_FIELDS):
        a, b = getattr(batched, name), getattr(single, name)
        if b is None:
            assert a is None, name
            continue
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert batched.infos.keys() == single.infos.keys() == {"state", "slipped"}
    for key, values in single.infos.items():
        assert batched.infos[key].dtype == values.dtype
        np.testing.assert_array_equal(batched.infos[key], values)
    assert single.infos["slipped"].any()
    assert after_batched == after_single  # states, times and generators as if stepped alone


def test_the_batch_step_is_used_only_where_it_is_exact():
    grid = [gym.make("dartil/GridWorld-v0", layout_seed=1) for _ in range(3)]
    for env in grid:
        env.reset(seed=0)
    assert batch_stepper(grid, 70) is not None
    other = gym.make("dartil/GridWorld-v0", layout_seed=2)
    other.reset(seed=0)
    assert batch_stepper([*grid, other], 70) is None  # another layout
    limited = gym.make("dartil/GridWorld-v0", layout_seed=1, max_episode_steps=20)
    limited.reset(seed=0)
    assert batch_stepper([*grid, limited], 70) is None  # a TimeLimit: each env steps through it
    mersenne = gym.make("dartil/GridWorld-v0", layout_seed=1)
    mersenne.reset(seed=0)
    mersenne.unwrapped._np_random = np.random.Generator(np.random.MT19937(0))
    assert batch_stepper([*grid, mersenne], 70) is None
    assert batch_stepper([gym.make("CartPole-v1")], 70) is None

    class Shaped(dartil.GridWorld):  # a subclass with its own step: stepped by its code
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, reward + 1.0, terminated, truncated, info

    shaped = [Shaped(layout_seed=1) for _ in range(2)]
    for env in shaped:
        env.reset(seed=0)
    assert batch_stepper(shaped, 70) is None
    assert batch_stepper([grid[0], grid[0]], 70) is None  # one generator twice


def test_a_stepper_on_envs_at_different_times_matches_their_own_steps():
    # Episodes partway through (they end at different steps), one env never seeded.
    def grids():
        envs = [dartil.GridWorld(layout_seed=3, size=6, horizon=9) for _ in range(4)]
        for k, env in enumerate(envs):
            env.reset(seed=None if k == 3 else k)
            for _ in range(3 * k if k < 3 else 2):
                env.step(k % 5)
        return envs

    alone = grids()
    together = copy.deepcopy(alone)  # the same states, times and generators
    actions = np.array([0, 1, 2, 3])
    stepper = batch_stepper(together, 100)
    expected = [
        [env.step(int(action))[:4] for env, action in zip(alone, actions, strict=True)]
        for _ in range(3)
    ]
    rows = np.arange(4)
    returned = []  # what each step returned, checked again at the end
    for step in expected:
        result = stepper.step(rows, actions)
        returned.append((result, result.infos["state"].copy(), result.observations.copy()))
        for row, (obs, reward, _, truncated) in enumerate(step):
            np.testing.assert_array_equal(result.observations[row], obs)
            assert result.rewards[row] == reward and result.truncated[row] == truncated
    assert result.truncated.tolist() == [False, False, True, False]  # row 2 ended first
    # Rows 0 and 3 step on alone.
    more = np.array([0, 3])
    for env in (alone[0], alone[3]):
        env.step(1)
    stepper.step(more, np.array([1, 1]))
    stepper.close()
    for result, states, observations in returned:  # later steps changed none of them
        np.testing.assert_array_equal(result.infos["state"], states)
        np.testing.assert_array_equal(result.observations, observations)
    for a, b in zip(alone, together, strict=True):
        assert (a.s, a.t, a.np_random.bit_generator.state) == (
            b.s,
            b.t,
            b.np_random.bit_generator.state,
        )


def test_the_plan_covers_the_requested_steps_not_a_long_horizon():
    envs = [dartil.GridWorld(size=10, horizon=10**6) for _ in range(2)]
    for env in envs:
        env.reset(seed=0)
    stepper = batch_stepper(envs, 70)
    assert stepper.plan.heads.shape == (2, 70)
    stepper.close()


def test_drawing_from_an_env_generator_during_a_batch_warns():
    envs = [gym.make("dartil/GridWorld-v0", layout_seed=1) for _ in range(2)]
    for env in envs:
        env.reset(seed=0)
    stepper = batch_stepper(envs, 70)
    envs[0].unwrapped.np_random.random()  # e.g. a supervisor's own randomness
    with pytest.warns(RuntimeWarning, match="drawn from while"):
        stepper.close()


def test_a_bad_action_in_a_batch_step_names_its_episode(grid_supervisor, make_grid, monkeypatch):
    class Wrong:
        def act(self, observations, envs):
            actions = np.zeros(len(envs), dtype=np.int64)
            actions[-1] = 7
            return actions

    envs = [make_grid() for _ in range(3)]
    request = RolloutRequest(
        episode_seeds(0, 0, Purpose.TRAIN, 3), Behavior(1.0), 70, 8, episode_ids=[4, 5, 6]
    )
    steppers = []

    def spy(envs, steps):  # (the batch path raised it: collect made a batch stepper)
        steppers.append(batch_stepper(envs, steps))
        return steppers[-1]

    monkeypatch.setattr(rollout, "batch_stepper", spy)
    with pytest.raises(RolloutError, match=r"ValueError: action must be .* got 7 at step 0 of "):
        collect(envs, Wrong(), request)
    assert len(steppers) == 1 and steppers[0] is not None
    grids = [env.unwrapped for env in envs]
    before = [(g.s, g.t) for g in grids]
    with pytest.raises(RolloutError, match="episode 6"):
        collect(envs, Wrong(), request)
    assert [(g.s, g.t) for g in grids] == before  # nothing moved


def test_a_stepper_checks_actions_unless_they_were_checked_against_its_own_space(make_grid):
    """collect vouches for its actions (checked against the request's action space); the
    Grid World's stepper skips its own check only where that space is its own."""
    envs = [make_grid() for _ in range(2)]
    rows, bad = np.arange(2), np.array([0, 5])
    for space, checks in ((gym.spaces.Discrete(8), True), (gym.spaces.Discrete(5), False)):
        for env in envs:
            env.reset(seed=0)
        stepper = batch_stepper(envs, 3)
        stepper.assume_valid(space)
        if checks:
            with pytest.raises(StepError):
                stepper.step(rows, bad)
        else:
            stepper.step(rows, bad)  # taken as vouched for: stepped, not checked
        stepper.step(rows, np.array([1, 4]))
        stepper.close()
        assert [env.unwrapped.t for env in envs] == ([1, 1] if checks else [2, 2])


def test_where_numpy_would_redraw_the_envs_step_one_at_a_time(monkeypatch):
    behavior = Behavior(1.0, EpsilonGreedy(0.3))
    single, after_single = _collect(False, monkeypatch, behavior, layout_seed=1)
    monkeypatch.setattr(CoinPlan, "rejects", lambda self, ks: True)
    envs = [gym.make("dartil/GridWorld-v0", layout_seed=1) for _ in range(2)]
    for env in envs:
        env.reset(seed=0)
    before = [env.unwrapped.np_random.bit_generator.state for env in envs]
    assert batch_stepper(envs, 70) is None
    # The plan read ahead on the generators themselves: they are wound back.
    assert [env.unwrapped.np_random.bit_generator.state for env in envs] == before
    envs = [gym.make("dartil/GridWorld-v0", layout_seed=1) for _ in range(12)]
    request = RolloutRequest(episode_seeds(4, 2, Purpose.TRAIN, 12), behavior, 70, 5)
    batch = collect(envs, dartil.TabularSupervisor.from_env(envs[0]), request)
    np.testing.assert_array_equal(batch.observations, single.observations)
    assert [(e.unwrapped.s, e.unwrapped.np_random.bit_generator.state) for e in envs] == [
        (s, g) for s, _, g in after_single
    ]


def _follow_one_by_one(coins, words, steps, holding, half):
    """The walk of one row, step by step: the definition :func:`_walk` must match."""
    heads, halves = [False] * steps, [0] * steps
    used, kept, kept_half = [0] * (steps + 1), [holding] * (steps + 1), [half] * (steps + 1)
    position = 0
    for t in range(steps):
        if coins[position]:
            heads[t] = True
            if holding:
                halves[t], holding = half, False
            else:
                word = words[position + 1]
                halves[t], half, holding = word & 0xFFFFFFFF, word >> 32, True
                position += 1
        position += 1
        used[t + 1], kept[t + 1], kept_half[t + 1] = position, holding, half
    return heads, halves, used, kept, kept_half


@pytest.mark.parametrize("steps", [0, 1, 2, 5, 64, 70, 129])
def test_the_array_walk_is_the_step_by_step_walk(steps):
    from dartil.batch_random import _walk

    rng = np.random.default_rng(steps)
    n = 40
    words = rng.integers(0, 2**63, size=(n, 2 * steps + 1), dtype=np.uint64) * np.uint64(2)
    words += rng.integers(0, 2, size=words.shape, dtype=np.uint64)  # all 64 bits vary
    # Rows from no heads to all heads, each starting with or without a kept half.
    density = np.linspace(0.0, 1.0, n)[:, None]
    is_heads = rng.random(words.shape) < density
    holding = np.arange(n) % 2 == 1
    half = rng.integers(0, 2**32, size=n, dtype=np.uint64)
    walk = _walk(is_heads, words, steps, holding, half)
    for row in range(n):
        expected = _follow_one_by_one(
            is_heads[row].tolist(), words[row].tolist(), steps, bool(holding[row]), int(half[row])
        )
        got = (walk.heads, walk.halves, walk.used, walk.kept, walk.kept_half)
        for name, want, array in zip(
            ("heads", "halves", "used", "kept", "kept_half"), expected, got, strict=True
        ):
            assert array[row].tolist() == want, (name, row)


@pytest.mark.parametrize("who", ["noisy supervisor", "learner"])
def test_some_episodes_of_a_batch_are_what_collecting_them_alone_gives(who):
    # How train runs the evaluation and DART's estimation rollouts: one batch, split.
    behavior = Behavior(1.0, EpsilonGreedy(0.5)) if who != "learner" else Behavior(0.0)
    envs = [gym.make("dartil/GridWorld-v0", layout_seed=1, horizon=40) for _ in range(9)]
    supervisor = dartil.TabularSupervisor.from_env(envs[0])
    learner = _fitted_tree()
    seeds = episode_seeds(4, 1, Purpose.EVALUATE, 9)
    whole = collect(envs, supervisor, RolloutRequest(seeds, behavior, 40, 5, learner=learner))
    chosen = [1, 4, 5, 8]
    part = whole.episodes_of(chosen)
    alone = collect(
        envs,
        supervisor,
        RolloutRequest([seeds[i] for i in chosen], behavior, 40, 5, learner=learner),
    )
    assert part.n_episodes == 4 and len(part.labels) == int(alone.lengths.sum())
    for name in (*rollout._STEP_FIELDS, *rollout._EPISODE_FIELDS):
        a, b = getattr(part, name), getattr(alone, name)
        if b is None:
            assert a is None, name
            continue
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert part.infos.keys() == alone.infos.keys()
    for key, values in alone.infos.items():
        np.testing.assert_array_equal(part.infos[key], values)
