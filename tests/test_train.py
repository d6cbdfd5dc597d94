import math
import os
import subprocess
import sys
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.ensemble import RandomForestClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import LinearSVC

import dartil
from dartil import DART, BehaviorCloning, DAgger, FixedNoise, Mixture
from dartil.rollout import Actor

METHODS = [BehaviorCloning(), DAgger(), DAgger(beta=0.5), Mixture(0.5), FixedNoise(0.3), DART(0.5)]


class ConstantAction(ClassifierMixin, BaseEstimator):
    """A stub learner that always predicts ``action``, whatever it was fit on."""

    def __init__(self, action=0):
        self.action = action

    def fit(self, X, y):
        self.classes_ = np.unique(y)
        return self

    def predict(self, X):
        return np.full(len(X), self.action)


def _states(run, make_grid):
    env = make_grid().unwrapped
    return env.state_index(run.data.observations[:, 0], run.data.observations[:, 1])


def _train(make_grid, supervisor, method, **kwargs):
    options = {"iterations": 3, "batch_size": 4, "eval_rollouts": 4, "seed": 0} | kwargs
    return dartil.train(make_grid, supervisor, LinearSVC(), method, **options)


def test_history_records_and_counts(make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, DART(0.5, estimation_rollouts=3))
    assert [r.iteration for r in run.history] == [0, 1, 2, 3]
    assert [r.demonstrations for r in run.history] == [1, 5, 9, 13]
    # C rollouts after the fits of iterations 1 and 2; none after the last.
    assert [r.extra_rollouts for r in run.history] == [0, 3, 6, 6]
    assert [r.samples for r in run.history] == [70, 350, 630, 910]
    assert len(run.data) == 910
    assert run.supervisor_return == pytest.approx(grid_supervisor.expected_return(70))
    for record in run.history:
        assert record.normalized_reward == pytest.approx(record.reward / run.supervisor_return)
        assert 0 <= record.surrogate_loss_rate <= 1
    frame = run.history_frame()
    assert list(frame["iteration"]) == [0, 1, 2, 3]
    assert {"demonstrations", "extra_rollouts", "epsilon", "beta", "reward"} <= set(frame)


def test_dart_sets_epsilon_from_the_previous_estimate(make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, DART(0.5), iterations=4)
    eps = [r.epsilon for r in run.history]
    assert eps[0] == eps[1] == 0.5
    for previous, record in zip(run.history[1:], run.history[2:], strict=False):
        assert record.epsilon == pytest.approx(min(previous.estimated_loss / 70, 0.8))
    assert math.isnan(run.history[0].estimated_loss) and math.isnan(run.history[-1].estimated_loss)


def test_dart_update_by_hand_through_the_loop_with_early_termination():
    """Non-slippery FrozenLake and a learner that always goes Down: 0 -> 4 -> 8 -> 12, a
    hole, so every estimation rollout lasts T_c = 3 of T = 100 steps. With J_c the
    supervisor's disagreements on states 0, 4, 8, J_hat = 100 J_c / 3 and eps_2 = J_c / 3."""
    make = partial(gym.make, "FrozenLake-v1", is_slippery=False)
    supervisor = dartil.TabularSupervisor.from_env(make())
    down = 1
    j_c = int(np.sum(supervisor.policy[[0, 4, 8]] != down))
    assert j_c >= 1  # the supervisor steers around the hole at 12
    run = dartil.train(
        make,
        supervisor,
        ConstantAction(down),
        DART(0.5, estimation_rollouts=3),
        iterations=2,
        batch_size=5,
        eval_rollouts=2,
    )
    assert run.history[1].estimated_loss == pytest.approx(100 * j_c / 3)
    assert run.history[2].epsilon == pytest.approx(min(j_c / 3, 0.75))
    assert run.history[1].surrogate_loss == j_c
    assert run.history[1].surrogate_loss_rate == pytest.approx(j_c / 3)


def test_labels_are_the_supervisors_intended_actions(make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, FixedNoise(0.5))
    env = make_grid().unwrapped
    states = env.state_index(run.data.observations[:, 0], run.data.observations[:, 1])
    np.testing.assert_array_equal(run.data.labels, grid_supervisor.policy[states])
    differ = np.mean(run.data.actions != run.data.labels)
    n = len(run.data)
    assert abs(differ - 0.5) < 5 * np.sqrt(0.25 / n)
    assert np.all(run.data.actors == Actor.SUPERVISOR)


def test_dagger_indicator_supervisor_first_then_learner_only(make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, DAgger())
    first = run.data.iterations == 0
    assert np.all(run.data.actors[first] == Actor.SUPERVISOR)
    assert np.all(run.data.actors[~first] == Actor.LEARNER)
    assert [r.beta for r in run.history] == [1.0, 0.0, 0.0, 0.0]
    np.testing.assert_array_equal(run.data.labels, grid_supervisor.policy[_states(run, make_grid)])


def test_learner_steps_execute_the_learners_action(make_grid, grid_supervisor):
    run = dartil.train(
        make_grid, grid_supervisor, ConstantAction(4), DAgger(), iterations=2, batch_size=3
    )
    learner_steps = run.data.actors == Actor.LEARNER
    assert learner_steps.sum() == 2 * 3 * 70
    assert np.all(run.data.actions[learner_steps] == 4)
    np.testing.assert_array_equal(run.data.labels, grid_supervisor.policy[_states(run, make_grid)])


def test_mixture_alternates_at_about_half_the_steps(make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, Mixture(0.5), batch_size=10)
    later = run.data.iterations > 0
    share = np.mean(run.data.actors[later] == Actor.SUPERVISOR)
    n = later.sum()
    assert abs(share - 0.5) < 5 * np.sqrt(0.25 / n)
    supervisor_steps = run.data.actors == Actor.SUPERVISOR
    np.testing.assert_array_equal(
        run.data.actions[supervisor_steps], run.data.labels[supervisor_steps]
    )
    np.testing.assert_array_equal(run.data.labels, grid_supervisor.policy[_states(run, make_grid)])


@pytest.mark.parametrize("method", METHODS, ids=lambda m: m.name)
def test_same_seed_same_history(make_grid, grid_supervisor, method):
    a = _train(make_grid, grid_supervisor, method)
    b = _train(make_grid, grid_supervisor, method)
    assert a.history == b.history
    np.testing.assert_array_equal(a.data.observations, b.data.observations)
    np.testing.assert_array_equal(a.data.actions, b.data.actions)
    c = _train(make_grid, grid_supervisor, method, seed=1)
    assert not np.array_equal(a.data.observations, c.data.observations)


def test_nested_estimators_are_seeded(make_grid, grid_supervisor):
    """A forest inside a pipeline gets its random_state from the run's seed: two runs
    fit the same trees (an unseeded forest would draw other bootstrap samples)."""

    def run():
        learner = make_pipeline(StandardScaler(), RandomForestClassifier(n_estimators=5))
        return dartil.train(
            make_grid, grid_supervisor, learner, DAgger(), iterations=2, batch_size=3
        )

    first, second = run(), run()
    assert first.history == second.history
    forests = [r.learner.steps[-1][1] for r in (first, second)]
    assert all(isinstance(f.random_state, int) for f in forests)
    assert forests[0].random_state == forests[1].random_state
    for a, b in zip(forests[0].estimators_, forests[1].estimators_, strict=True):
        np.testing.assert_array_equal(a.tree_.threshold, b.tree_.threshold)


_SCRIPT = """
from functools import partial
import gymnasium as gym
from sklearn.svm import LinearSVC
import dartil
make = partial(gym.make, "dartil/GridWorld-v0", layout_seed=4)
run = dartil.train(make, dartil.TabularSupervisor.from_env(make()), LinearSVC(),
                   dartil.DART(0.5), iterations=2, batch_size=3, eval_rollouts=3, seed=7)
print([(r.reward, r.epsilon, r.surrogate_loss) for r in run.history])
"""


def outputs_across_hash_seeds(code: str, seeds=(1, 2)) -> set[str]:
    """What ``python -c code`` prints under each string hash seed (one, if it is the same)."""
    return {
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, "PYTHONHASHSEED": str(seed)},
        ).stdout
        for seed in seeds
    }


def test_same_seed_same_history_across_processes():
    outputs = outputs_across_hash_seeds(_SCRIPT)
    assert len(outputs) == 1


class CountingLogistic(LogisticRegression):
    """Logistic regression that logs the batch size of every predict call."""

    calls: list[int] = []  # noqa: RUF012 (shared across sklearn clones on purpose)

    def predict(self, X):
        CountingLogistic.calls.append(len(X))
        return super().predict(X)


def test_learner_is_asked_once_per_step_for_all_active_episodes(make_grid, grid_supervisor):
    def calls(tabulate):
        CountingLogistic.calls.clear()
        dartil.train(
            make_grid,
            grid_supervisor,
            CountingLogistic(max_iter=1000),
            DAgger(),
            iterations=1,
            batch_size=6,
            eval_rollouts=5,
            tabulate=tabulate,
        )
        return CountingLogistic.calls

    # Iteration 0: 5 evaluation rollouts; iteration 1: 6 DAgger rollouts, 5 evaluations:
    # one call a step each, of PREDICT_BLOCK rows (padded: the rows of a call do not
    # change a row's prediction, whatever the backend cut the batch into).
    from dartil.learners import PREDICT_BLOCK

    assert calls(tabulate=False) == [PREDICT_BLOCK] * (70 * 3)
    # Tabulated (the default on the Grid World): twice per fit for all 900 cells, no more.
    assert calls(tabulate=True) == [900, 900] * 2


def test_supervisor_is_asked_once_per_step_for_all_active_episodes(make_grid, grid_supervisor):
    calls = []

    def counting(observations, envs):
        assert len(observations) == len(envs)
        calls.append(len(envs))
        return grid_supervisor.act(observations, envs)

    dartil.train(
        make_grid,
        counting,
        LinearSVC(),
        BehaviorCloning(),
        iterations=1,
        batch_size=6,
        eval_rollouts=5,
    )
    # A function has no exact expected return: 5 reference rollouts estimate it first.
    # Then per iteration: its training rollouts (1, then 6), then 5 evaluation rollouts.
    assert calls == [5] * 70 + [1] * 70 + [5] * 70 + [6] * 70 + [5] * 70


def test_toy_text_env_that_terminates_early():
    make = partial(gym.make, "FrozenLake-v1")
    supervisor = dartil.TabularSupervisor.from_env(make())
    run = dartil.train(
        make,
        supervisor,
        LogisticRegression(max_iter=1000),
        DART(0.3, estimation_rollouts=4),
        iterations=2,
        batch_size=5,
        eval_rollouts=5,
    )
    assert run.data.observations.ndim == 1  # scalar state indices, one feature to the learner
    # Episodes that end in a hole or at the goal end there, before the horizon of 100,
    # with the env's terminated flag on their last step only.
    lengths = run.data.episode_length
    assert lengths.min() < 100 and run.history[-1].samples == lengths.sum() < 11 * 100
    ends = np.array([rows[-1] for rows in run.data.episode_rows()])
    assert run.data.terminated[ends][lengths < 100].all()
    assert run.data.terminated.sum() == run.data.terminated[ends].sum()


def test_dataset_round_trips(tmp_path, make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, Mixture())
    assert run.data.observations.dtype == np.int64  # the env's own dtype, never widened
    path = run.data.save(tmp_path / "data.npz")
    loaded = dartil.Dataset.load(path)
    for name in ("observations", "labels", "actions", "actors", "iterations", "episodes"):
        original, back = getattr(run.data, name), getattr(loaded, name)
        assert original.dtype == back.dtype
        np.testing.assert_array_equal(original, back)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"iterations": 0}, ValueError, "iterations must be a positive integer, got 0"),
        ({"batch_size": -2}, ValueError, "batch_size must be a positive integer, got -2"),
        ({"eval_rollouts": 0}, ValueError, "eval_rollouts must be a positive integer, got 0"),
        ({"method": "dart"}, TypeError, "method must be a dartil method"),
        ({"learner": object()}, TypeError, "learner must be a scikit-learn style estimator"),
        ({"env": 42}, TypeError, "env must be a Gymnasium id or a zero-argument callable"),
        ({"env": "NoSuchEnv-v0"}, gym.error.Error, "NoSuchEnv"),
    ],
)
def test_bad_input(make_grid, grid_supervisor, kwargs, error, message):
    options = {
        "env": make_grid,
        "supervisor": grid_supervisor,
        "learner": LinearSVC(),
        "method": BehaviorCloning(),
        "iterations": 1,
        "batch_size": 1,
    } | kwargs
    with pytest.raises(error, match=message):
        dartil.train(**options)


def test_noise_needs_a_discrete_action_space():
    with pytest.raises(ValueError, match="epsilon-greedy noise, which needs a discrete action"):
        dartil.train(
            "Pendulum-v1",
            lambda o, e: np.zeros(len(o)),
            LinearSVC(),
            FixedNoise(0.2),
            iterations=1,
            batch_size=1,
        )


def test_supervisor_action_outside_the_space(make_grid):
    def bad(observations, envs):
        return np.full(len(observations), 7)

    with pytest.raises(ValueError, match=r"supervisor returned action 7 for episode 0, outside"):
        dartil.train(make_grid, bad, LinearSVC(), BehaviorCloning(), iterations=1, batch_size=1)


def test_callable_supervisor_from_observations(make_grid, grid_supervisor):
    """A supervisor that only sees observations (no privileged state) plugs in as a function."""
    env = make_grid().unwrapped

    def from_observations(observations, envs):
        return grid_supervisor.policy[env.state_index(observations[:, 0], observations[:, 1])]

    a = _train(make_grid, from_observations, BehaviorCloning())
    b = _train(make_grid, grid_supervisor, BehaviorCloning())
    np.testing.assert_array_equal(a.data.labels, b.data.labels)


# -- policy tabulation -------------------------------------------------------------------------
def test_tabulation_changes_nothing_but_the_speed(make_grid, grid_supervisor):
    from sklearn.svm import LinearSVC

    def run(tabulate):
        return dartil.train(
            make_grid,
            grid_supervisor,
            LinearSVC(),
            dartil.DART(0.5, estimation_rollouts=3),
            iterations=3,
            batch_size=4,
            eval_rollouts=4,
            tabulate=tabulate,
        )

    fast, slow = run(True), run(False)
    assert fast.history == slow.history
    for name in ("observations", "labels", "actions", "actors"):
        np.testing.assert_array_equal(getattr(fast.data, name), getattr(slow.data, name))


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Discrete(7, start=2),
        gym.spaces.MultiDiscrete([4, 3]),
        gym.spaces.Box(-2, 3, (2,), dtype=np.int64),
    ],
)
def test_a_table_answers_as_its_learner(space):
    from dartil.learners.tabulated import Tabulated, tabulate

    class Parity:
        def predict(self, X):
            return np.asarray(X).reshape(len(X), -1).sum(axis=1) % 3

    table = tabulate(Parity(), space)
    assert isinstance(table, Tabulated)
    samples = np.stack([np.asarray(space.sample()) for _ in range(200)])
    rows = samples.reshape(200, -1) if samples.ndim > 1 else samples[:, None]
    np.testing.assert_array_equal(table.predict(rows), Parity().predict(rows))


def test_random_learners_and_large_or_continuous_spaces_are_not_tabulated():
    from dartil.learners.tabulated import tabulate

    class Coin:
        def __init__(self):
            self.rng = np.random.default_rng(0)

        def predict(self, X):
            return self.rng.integers(0, 2, len(X))

    coin = Coin()
    assert tabulate(coin, gym.spaces.MultiDiscrete([30, 30])) is coin
    learner = object()
    assert tabulate(learner, gym.spaces.Box(-1.0, 1.0, (2,))) is learner
    assert tabulate(learner, gym.spaces.MultiDiscrete([1000, 1000])) is learner


def test_save_data_writes_the_whole_aggregate_at_the_end(tmp_path, make_grid, grid_supervisor):
    run = _train(make_grid, grid_supervisor, DAgger(), save_data=tmp_path / "all.npz")
    saved = dartil.Dataset.load(tmp_path / "all.npz")
    np.testing.assert_array_equal(saved.labels, run.data.labels)
    np.testing.assert_array_equal(saved.iterations, run.data.iterations)


def test_a_stopped_run_saves_the_data_collected_so_far_and_says_so(
    tmp_path, make_grid, grid_supervisor
):
    """An error in iteration 2's callback: the file holds iterations 0-2's episodes, as
    the whole run has them, and a note on the error names it."""
    from dartil.interrupts import notes

    whole = _train(make_grid, grid_supervisor, DAgger())

    def fail(record, times):
        if record.iteration == 2:
            raise RuntimeError("the tracker's disk is full")

    with pytest.raises(RuntimeError, match="disk is full") as stopped:
        _train(make_grid, grid_supervisor, DAgger(), save_data=tmp_path / "d.npz", callbacks=fail)
    saved = dartil.Dataset.load(tmp_path / "d.npz")
    first = whole.data.iterations <= 2
    assert set(saved.iterations) == {0, 1, 2} and len(saved) == first.sum()
    np.testing.assert_array_equal(saved.observations, whole.data.observations[first])
    [note] = notes(stopped.value)
    assert note.startswith("the dataset collected so far (9 episodes, ") and "d.npz" in note


def test_save_data_keeps_what_a_failed_fit_leaves_and_refuses_a_directory_first(
    tmp_path, make_grid, grid_supervisor
):
    class Broken(ConstantAction):
        def fit(self, X, y):
            raise ValueError("no fit today")

    with pytest.raises(ValueError, match="no fit today"):
        dartil.train(
            make_grid, grid_supervisor, Broken(), DAgger(), iterations=1, batch_size=1,
            save_data=tmp_path / "d.npz",
        )  # fmt: skip
    # (iteration 0's demonstration was collected before the fit failed: it is kept)
    assert dartil.Dataset.load(tmp_path / "d.npz").n_episodes == 1
    calls = []
    with pytest.raises(ValueError, match=r"save_data .* is a directory"):
        _train(make_grid, grid_supervisor, DAgger(), save_data=tmp_path, callbacks=calls.append)
    assert not calls
    with pytest.raises(ValueError, match=r"save_data .*: the directory .* does not exist"):
        _train(make_grid, grid_supervisor, DAgger(), save_data=tmp_path / "no" / "d.npz")


def test_a_stopped_run_does_not_replace_a_finished_runs_dataset(
    tmp_path, make_grid, grid_supervisor
):
    path = tmp_path / "d.npz"
    whole = _train(make_grid, grid_supervisor, DAgger(), save_data=path)
    assert whole.saved_data == path
    before = path.read_bytes()

    def fail(record, times):
        if record.iteration == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as stopped:
        _train(make_grid, grid_supervisor, DAgger(), save_data=path, callbacks=fail)
    assert path.read_bytes() == before
    part = dartil.Dataset.load(tmp_path / "d.partial.npz")
    assert set(part.iterations) == {0, 1}
    from dartil.interrupts import notes

    assert notes(stopped.value)[0].endswith(f"is in {tmp_path / 'd.partial.npz'}")


def test_a_failed_final_save_warns_and_keeps_the_run(
    tmp_path, make_grid, grid_supervisor, monkeypatch
):
    def full_disk(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(dartil.Dataset, "save", full_disk)
    with pytest.warns(RuntimeWarning, match="the run finished, but writing its dataset to .*"
                      "No space left on device.*run.data holds it"):  # fmt: skip
        run = _train(make_grid, grid_supervisor, DAgger(), save_data=tmp_path / "d.npz")
    assert run.saved_data is None and len(run.history) == 4 and run.data.n_episodes == 13


def test_settle_drops_a_part_an_interrupt_cut_short(make_grid, grid_supervisor, tmp_path):
    run = _train(make_grid, grid_supervisor, DAgger())
    data = run.data
    whole = (len(data), data.n_episodes, data.labels.copy())
    # An interrupt after extend appended two step fields of a new part, and nothing else:
    data._parts["observations"].append(data._parts["observations"][0])
    data._parts["labels"].append(data._parts["labels"][0])
    data.settle()
    assert (len(data), data.n_episodes) == whole[:2]
    np.testing.assert_array_equal(data.labels, whole[2])
    back = dartil.Dataset.load(data.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.labels, whole[2])
    assert back.n_episodes == whole[1]
