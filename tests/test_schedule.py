"""Fit the learner only where a method needs it (issue 46): ``evaluate_at`` records the
iterations asked for, the loop fits between them only where the method needs a learner to
collect, and every recorded iteration is the one an every-iteration run records."""

import pandas as pd
import pytest
from sklearn.tree import DecisionTreeClassifier
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.backends.base import SerialBackend
from dartil.run_config import Budget


class CountedTree(DecisionTreeClassifier):
    """A depth-4 tree that counts its fits (a class counter: the loop fits clones)."""

    fits = 0

    def __init__(self, max_depth=4, random_state=None):
        super().__init__(max_depth=max_depth, random_state=random_state)

    def fit(self, X, y, *args, **kwargs):
        CountedTree.fits += 1
        return super().fit(X, y, *args, **kwargs)


def _run(make_grid, grid_supervisor, method, **options):
    CountedTree.fits = 0
    run = dartil.train(
        make_grid, grid_supervisor, CountedTree(), method,
        iterations=5, batch_size=2, eval_rollouts=3, seed=2, tabulate=False, **options,
    )  # fmt: skip
    return run, CountedTree.fits


@pytest.mark.parametrize(
    ("method", "fits"),
    [
        (dartil.BehaviorCloning(), 2),  # the evaluations' fits only: at 2 and 5
        (dartil.FixedNoise(0.3), 2),
        (dartil.DART(epsilon0=0.5, updates=[1, 4]), 4),  # 0 and 3 for the updates, 2, 5
        (dartil.DART(epsilon0=0.5), 5),  # every fit from 1 on (eps_0 covers 0 and 1)
        (dartil.DAgger(), 6),  # the learner acts in every iteration
        (dartil.DAgger(beta=0.5, actor_updates=[1, 4]), 4),
    ],
    ids=["bc", "fixed", "dart-updates", "dart", "dagger", "dagger-b"],
)
def test_only_the_needed_fits_and_the_same_records(make_grid, grid_supervisor, method, fits):
    every, every_fits = _run(make_grid, grid_supervisor, method)
    some, some_fits = _run(make_grid, grid_supervisor, method, evaluate_at=[2])
    assert every_fits == 6 and some_fits == fits
    assert [r.iteration for r in some.history] == [2, 5]  # (N always)
    assert some.history == [every.history[2], every.history[5]]
    assert some.data.digest() == every.data.digest()  # the same demonstrations


def test_a_stopped_run_resumes_between_evaluations(make_grid, grid_supervisor, tmp_path):
    method = dartil.DART(epsilon0=0.5, updates=[1, 4])
    whole, _ = _run(make_grid, grid_supervisor, method, evaluate_at=[1, 3])
    seen = []
    stop = lambda record, times: seen.append(times) or False  # noqa: E731
    first, _ = _run(
        make_grid, grid_supervisor, method, evaluate_at=[1, 3], checkpoint=tmp_path,
        callbacks=[stop],
    )  # fmt: skip
    assert first.stopped and [r.iteration for r in first.history] == [1]
    assert seen[0].total >= seen[0].collect > 0  # iterations 0 and 1's seconds together
    again, _ = _run(make_grid, grid_supervisor, method, evaluate_at=[1, 3], checkpoint=tmp_path)
    pd.testing.assert_frame_equal(again.history_frame(), whole.history_frame())  # (NaN too)
    assert not again.stopped


@pytest.mark.parametrize(
    ("value", "error", "message"),
    [
        ([7], ValueError, "evaluate_at must hold iterations 0 to N = 5, got 7"),
        ([-1], ValueError, "got -1"),
        ("3", TypeError, "evaluate_at must be a list of iterations"),
        ([1.5], ValueError, "got 1.5"),
    ],
)
def test_a_bad_evaluate_at_is_named(value, error, message):
    with pytest.raises(error, match=message):
        Budget(5, 2, evaluate_at=value)


def test_the_key_and_the_records_follow_evaluate_at(make_grid, grid_supervisor):
    config = dartil.RunConfig(
        make_grid, grid_supervisor, CountedTree(), dartil.BehaviorCloning(), Budget(5, 2)
    )
    later = config.replace(budget=Budget(5, 2, evaluate_at=[2]))
    assert later.budget.evaluate_at == (2, 5) and later.budget.records == 2
    assert config.budget.records == 6 and later.key() != config.key()
    assert "evaluate_at" not in repr(config.budget)  # (keys of runs without it stay)


def test_evaluate_every_from_the_cli(tmp_path):
    flags = ["--iterations", "6", "--batch-size", "2", "--eval-rollouts", "2", "--method", "bc"]
    done = run_cli(
        [DARTIL, "train", *flags, "--evaluate-every", "4", "--out", "h.csv"], cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert list(pd.read_csv(tmp_path / "h.csv")["iteration"]) == [4, 6]
    printed = run_cli([DARTIL, "train", *flags, "--evaluate-every", "4", "--print-config"])
    (tmp_path / "run.json").write_text(printed.stdout)
    assert '"evaluate_at": [\n      4,\n      6\n    ]' in printed.stdout
    again = run_cli([DARTIL, "train", "--config", "run.json", "--out", "g.csv"], cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert list(pd.read_csv(tmp_path / "g.csv")["iteration"]) == [4, 6]


def test_dagger_b_acts_with_iteration_zeros_learner_between_evaluations(make_grid, grid_supervisor):
    method = dartil.DAgger(beta=0.5, actor_updates=[2])
    every, _ = _run(make_grid, grid_supervisor, method)
    some, fits = _run(make_grid, grid_supervisor, method, evaluate_at=[3])
    assert fits == 4  # 0 (it acts first), 1 (refit before 2), 3 and 5 (evaluated)
    assert some.history == [every.history[3], every.history[5]]


class StopsAtEpisode:
    """The Grid World's supervisor, stopping the run as episode ``stop`` starts."""

    def __init__(self, supervisor, stop: int) -> None:
        self.supervisor, self.stop, self.started = supervisor, stop, 0

    def act(self, observations, envs):
        return self.supervisor.act(observations, envs)

    def expected_return(self, horizon):
        return self.supervisor.expected_return(horizon)

    def episode_start(self, episode, env, seed):
        self.started += 1
        if self.started == self.stop:
            raise RuntimeError("stopped here")


def test_a_run_resumes_from_a_checkpoint_saved_before_its_first_fit(
    make_grid, grid_supervisor, tmp_path
):
    whole, _ = _run(make_grid, grid_supervisor, dartil.BehaviorCloning(), evaluate_at=[4])
    with pytest.raises(RuntimeError, match="stopped here"):  # in iteration 2: no fit yet
        _run(
            make_grid, StopsAtEpisode(grid_supervisor, 4), dartil.BehaviorCloning(),
            evaluate_at=[4], checkpoint=tmp_path,
        )  # fmt: skip
    again, _ = _run(
        make_grid,
        StopsAtEpisode(grid_supervisor, 0),
        dartil.BehaviorCloning(),
        evaluate_at=[4],
        checkpoint=tmp_path,
    )  # fmt: skip (the same supervisor's class: the same run's key)
    pd.testing.assert_frame_equal(again.history_frame(), whole.history_frame())


class CountingBackend(SerialBackend):
    """The serial backend, keeping the episodes of each training call (recorded)."""

    def __init__(self) -> None:
        super().__init__()
        self.training_calls: list[int] = []

    def rollouts(self, request):
        if request.record:
            self.training_calls.append(request.n_episodes)
        return super().rollouts(request)


@pytest.mark.parametrize(
    ("method", "calls"),
    [
        (dartil.BehaviorCloning(), [11, 4]),  # 0-5 (1 + 5 x 2), then 6-7 after the fit at 5
        (dartil.DART(epsilon0=0.5, updates=[3]), [5, 6, 4]),  # 0-2 | its update | 3-5 | 6-7
        (dartil.DAgger(), [1, 2, 2, 2, 2, 2, 2, 2]),  # the learner acts: one at a time
    ],
    ids=["bc", "dart", "dagger"],
)
def test_off_policy_stretches_are_collected_as_one_batch(make_grid, grid_supervisor, method, calls):
    """Between two fits the off-policy iterations' demonstrations are one call (the
    workers share it), and the data are what one call per iteration gives."""
    backend = CountingBackend()
    run = dartil.train(
        make_grid, grid_supervisor, CountedTree(), method,
        iterations=7, batch_size=2, eval_rollouts=2, seed=2, evaluate_at=[5],
        backend=backend,
    )  # fmt: skip
    backend.close()
    assert backend.training_calls == calls
    every = dartil.train(
        make_grid, grid_supervisor, CountedTree(), method,
        iterations=7, batch_size=2, eval_rollouts=2, seed=2,
    )  # fmt: skip
    assert run.data.digest() == every.data.digest()
    assert run.history[-1] == every.history[-1]
