"""The learner's loss on the supervisor's distribution (issue 43): held-out noise-free
supervisor rollouts, the loss by hand, keys, resume, the CLI and the figures."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli
from tests.test_train import ConstantAction as Constant

import dartil
from dartil.methods import Behavior
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds


def _run(make_grid, supervisor, learner, **options):
    kwargs = {"iterations": 2, "batch_size": 2, "eval_rollouts": 2, "seed": 3} | options
    return dartil.train(make_grid, supervisor, learner, dartil.BehaviorCloning(), **kwargs)


def test_the_loss_on_the_supervisors_rollouts_by_hand(make_grid, grid_supervisor):
    """A learner that always answers 0: its J / T on the held-out rollouts is, per
    episode, the share of the supervisor's states whose label is not 0, averaged."""
    run = _run(make_grid, grid_supervisor, Constant(0), supervisor_rollouts=4)
    env = make_grid()
    seeds = episode_seeds(3, 0, Purpose.HELD_OUT, 4)
    request = RolloutRequest(seeds, Behavior(), 70, env.action_space, record=True)
    envs = [make_grid() for _ in range(4)]
    batch = collect(envs, grid_supervisor, request)
    shares = [np.mean(batch.labels[batch.episodes == e] != 0) for e in range(4)]
    for record in run.history:
        assert record.supervisor_loss_rate == pytest.approx(np.mean(shares))
    assert 0 < np.mean(shares) < 1


def test_a_perfect_learner_has_no_loss_there_and_nothing_is_asked_by_default(
    make_grid, grid_supervisor
):
    run = _run(make_grid, grid_supervisor, LinearSVC(), supervisor_rollouts=3)
    assert all(0 <= r.supervisor_loss_rate <= 1 for r in run.history)
    plain = _run(make_grid, grid_supervisor, LinearSVC())
    assert all(math.isnan(r.supervisor_loss_rate) for r in plain.history)
    # The same run otherwise: the held-out rollouts have seeds of their own.
    for a, b in zip(run.history, plain.history, strict=True):
        assert a.reward == b.reward and a.surrogate_loss_rate == b.surrogate_loss_rate


def test_the_key_changes_only_when_asked(make_grid, grid_supervisor):
    from dartil.run_config import Budget, RunConfig

    def config(**budget):
        return RunConfig(make_grid, grid_supervisor, LinearSVC(), dartil.DAgger(),
                         Budget(2, 2, 2, **budget))  # fmt: skip

    assert config().key() == config(supervisor_rollouts=0).key()
    assert config().key() != config(supervisor_rollouts=5).key()
    with pytest.raises(ValueError, match="supervisor_rollouts"):
        Budget(2, 2, 2, supervisor_rollouts=-1)


def test_a_resumed_run_measures_on_the_same_rollouts(make_grid, grid_supervisor, tmp_path):
    whole = _run(make_grid, grid_supervisor, LinearSVC(), supervisor_rollouts=3)

    def stop(record, times):
        return record.iteration < 1

    _run(make_grid, grid_supervisor, LinearSVC(), supervisor_rollouts=3,
         checkpoint=tmp_path / "c", callbacks=[stop])  # fmt: skip
    resumed = _run(make_grid, grid_supervisor, LinearSVC(), supervisor_rollouts=3,
                   checkpoint=tmp_path / "c")  # fmt: skip
    pd.testing.assert_frame_equal(resumed.history_frame(), whole.history_frame())


def test_the_cli_records_it(tmp_path):
    out = tmp_path / "h.csv"
    result = run_cli([DARTIL, "train", "--env", "dartil/GridWorld-v0", "--method", "bc",
                      "--iterations", "1", "--batch-size", "1", "--eval-rollouts", "1",
                      "--supervisor-rollouts", "2", "--out", out])  # fmt: skip
    assert result.returncode == 0, result.stderr
    table = pd.read_csv(out)
    assert table["supervisor_loss_rate"].notna().all()


def test_a_figure_measures_it_only_where_its_spec_asks():
    from dartil.experiments.specs import FigureSpec, figure_spec

    hopper = figure_spec("interactive-hopper", "quick")
    assert hopper.supervisor_rollouts == 5 and "supervisor_loss_rate" in hopper.metrics
    assert "supervisor_rollouts" not in figure_spec("mujoco", "paper").to_dict()  # (0.2.0's)
    authors = figure_spec("mujoco", "paper", "authors")  # (issue 43: beside the paper's loss)
    assert authors.supervisor_rollouts == 5 and "supervisor_loss_rate" in authors.metrics
    assert figure_spec("mujoco-caps", "paper", "authors") == figure_spec("mujoco-caps", "paper")
    data = figure_spec("fig1", "quick").to_dict()
    data["secondary_metrics"] = ["supervisor_loss_rate"]
    with pytest.raises(ValueError, match="needs supervisor_rollouts"):
        FigureSpec.from_dict(data)
