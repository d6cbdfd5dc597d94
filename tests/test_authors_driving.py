"""The authors' driving rules (Fig. 4, issue 33), each against a hand-computed case: the
first-batch counting, the running mean, their noise rule, and their CNN fit."""

import dataclasses

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from sklearn.svm import LinearSVC

import dartil
from dartil.experiments.plots import curves, final_summary, with_running_mean
from dartil.experiments.specs import FIG4_AUTHORS_DIFFERENCES, FigureSpec, figure_spec
from dartil.learners.steps import trajectory_sampler
from dartil.noise import EpsilonGreedy, SurrogateEstimate, grid_epsilon


def test_the_running_mean_is_the_cumulative_mean_of_each_runs_evaluations():
    rows = []
    for env, rewards in ((0, [10.0, 20.0, 60.0]), (1, [30.0, 30.0, 0.0])):
        for n, reward in enumerate(rewards):
            rows.append(
                dict(
                    panel="P",
                    method="DART",
                    environment=env,
                    iteration=n,
                    x=n,
                    reward=reward,
                    surrogate_loss_rate=0.0,
                    epsilon=0.0,
                )
            )
    frame = pd.DataFrame(rows).sample(frac=1.0, random_state=0)  # any row order
    running = with_running_mean(frame, "reward").sort_values(["environment", "iteration"])
    assert running["running_mean_reward"].tolist() == [10.0, 15.0, 30.0, 30.0, 30.0, 20.0]
    # The view's table: at the last iteration, the mean over runs of (30, 20) = 25.
    last = final_summary(frame, "running_mean_reward")
    assert last["mean"].item() == 25.0 and last["iteration"].item() == 2
    # The per-iteration view is untouched: (60 + 0) / 2.
    assert final_summary(frame, "reward")["mean"].item() == 30.0
    assert curves(frame, "running_mean_reward")["mean"].tolist() == [20.0, 22.5, 25.0]


def test_the_first_batch_counting(make_grid, grid_supervisor):
    def run(method):
        return dartil.train(
            make_grid,
            grid_supervisor,
            LinearSVC(),
            method,
            iterations=2,
            batch_size=4,
            initial_demonstrations=4,
            eval_rollouts=3,
            seed=5,
        ).history

    bc, dagger = run(dartil.BehaviorCloning()), run(dartil.DAgger())
    # Iteration 0 is M supervisor rollouts: DAgger's first M demonstrations are BC's.
    assert bc[0] == dagger[0] and bc[0].demonstrations == 4
    assert [r.demonstrations for r in dagger] == [4, 8, 12]
    # The spec's first_batch says so for each line, a line's own M included.
    spec = figure_spec("fig4", "quick", protocol="authors")
    panel = spec.panels[0]
    assert panel.first_batch and panel.iterations == 3
    assert panel.line("dagger", batch_size=10).batch_size == 10
    dart = panel.line("dart").build()
    assert dart.schedule.first_update == 0 and dart.estimates_after(0)
    assert FigureSpec.from_dict(spec.to_dict()) == spec
    # The text's spec JSON has no first_batch key: its digest is as before.
    assert "first_batch" not in figure_spec("fig4", "quick").to_dict()["panels"][0]


def test_their_noise_rule_against_cal_eps_by_hand():
    # dart_agent.py:46-70: J = mean of 100 l / r; argmax over linspace(0, 1, 100) of
    # (e/5)^J (1 - e)^(100 - J).
    losses, lengths = np.array([3.0, 10.0, 4.0]), np.array([50, 100, 80])
    cum = np.mean(100 * losses / lengths)  # (6 + 10 + 5) / 3 = 7
    grid = np.linspace(0, 1, 100)
    by_hand = grid[int(np.argmax([(e / 5) ** cum * (1 - e) ** (100 - cum) for e in grid]))]
    estimate = SurrogateEstimate(losses, lengths, horizon=100)
    assert grid_epsilon(estimate, 5, 100, "mean-loss") == by_hand  # (e/4 or e/5: one argmax)
    noise = EpsilonGreedy(0.5, "uniform", "grid", 100, "mean-loss").bind(gym.spaces.Discrete(5))
    assert noise.updated(estimate).epsilon == by_hand


def test_dart_from_the_evaluations_pooled(make_grid, grid_supervisor):
    method = dartil.DART(
        0.5,
        update="grid",
        grid_statistic="mean-loss",
        estimate_on="evaluation",
        pooled=True,
        first_update=0,
    )
    run = dartil.train(
        make_grid,
        grid_supervisor,
        LinearSVC(),
        method,
        iterations=3,
        batch_size=3,
        initial_demonstrations=3,
        eval_rollouts=4,
        seed=2,
    )
    history = run.history
    assert [r.extra_rollouts for r in history] == [0, 0, 0, 0]  # no extra queries
    # The pooled J_hat after fit n is the mean of every evaluation's J so far (the
    # Grid World's rollouts all run T steps, so J_hat is the plain mean).
    for n, record in enumerate(history[:-1]):
        pooled = np.mean([r.surrogate_loss for r in history[: n + 1]])
        assert record.estimated_loss == pytest.approx(pooled)
    # The first update follows iteration 0's fit: iteration 1 already has the new eps.
    grid = SurrogateEstimate(np.array([history[0].surrogate_loss]), np.array([70]), 70)
    assert history[1].epsilon == grid_epsilon(grid, 5, 10, "mean-loss")
    with pytest.raises(ValueError, match="estimate_on must be one of"):
        dartil.DART(0.5, estimate_on="elsewhere")
    with pytest.raises(ValueError, match="first_update must be 0 or 1"):
        dartil.DART(0.5, first_update=2)


def test_the_trajectory_sampler_is_uniform_over_trajectories_then_states():
    # Trajectories of 1, 3 and 6 rows: each trajectory w.p. 1/3, then its rows uniformly.
    groups = np.repeat([7, 8, 9], [1, 3, 6])
    draw = trajectory_sampler(groups, np.arange(10), np.random.default_rng(0))
    n = 60_000
    counts = np.bincount(draw(n), minlength=10) / n
    expected = np.repeat([1 / 3, 1 / 9, 1 / 18], [1, 3, 6])
    tolerance = 5 * np.sqrt(expected * (1 - expected) / n)  # five standard errors
    assert np.all(np.abs(counts - expected) < tolerance)
    # Only the rows given are drawn (the held-out ones are not).
    held = trajectory_sampler(groups, np.arange(4, 10), np.random.default_rng(1))
    assert set(held(1000)) <= set(range(4, 10))


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    X = np.zeros((300, 12, 12), dtype=np.uint8)
    y = rng.integers(0, 2, 300)
    X[y == 1, :, :6] = 255  # the class is whether the left half is lit
    return X, y, np.repeat(np.arange(30), 10)


def test_the_authors_cnn_stops_at_an_accuracy_and_keeps_the_image_size(images):
    from dartil.learners.cnn import CNNClassifier

    X, y, groups = images
    options = dict(
        padding="same",
        hidden_units=16,
        init_std=0.005,
        batch_size=50,
        learning_rate=0.05,
        device="cpu",
        random_state=0,
    )
    stopped = CNNClassifier(max_steps=500, stop_accuracy=(0.9, 0.95), **options).fit(X, y, groups)
    assert stopped.n_steps_ < 500 and max(stopped.held_out_accuracy_, stopped.train_accuracy_) > 0.9
    assert (stopped.predict(X) == y).mean() > 0.9
    capped = CNNClassifier(max_steps=7, **options).fit(X, y, groups)
    assert capped.n_steps_ == 7
    # SAME padding: the hidden layer sees filters x 12 x 12 features.
    assert capped.network_[3].in_features == 5 * 12 * 12
    # N(0, 0.005) initial weights.
    fresh = CNNClassifier(max_steps=1, **{**options, "learning_rate": 1e-12}).fit(X, y, groups)
    assert abs(float(fresh.network_[0].weight.detach().std()) - 0.005) < 0.002
    # Fine-tuning (warm_start) goes on from the previous fit's weights.
    again = dartil.learners.fit_learner(
        CNNClassifier(max_steps=1, warm_start=True, **{**options, "learning_rate": 1e-12}),
        X,
        y,
        0,
        stopped,
        groups=groups,
    )
    assert (again.predict(X) == stopped.predict(X)).all()
    with pytest.raises(ValueError, match="stop_accuracy needs max_steps"):
        CNNClassifier(stop_accuracy=(0.9, 0.95)).fit(X, y)
    with pytest.raises(ValueError, match="padding must be one of"):
        CNNClassifier(padding="full").fit(X, y)


def test_the_fig4_ablation_switches_each_difference_on_alone():
    spec = figure_spec("fig4-ablation", "quick")
    assert len(spec.panels) == len(FIG4_AUTHORS_DIFFERENCES) + 2
    text, first, noise, fit, network, every = spec.panels
    assert not text.first_batch and first.first_batch and every.first_batch
    assert "max_steps" in fit.learner_options and "max_steps" not in noise.learner_options
    assert network.learner_options["padding"] == "same"
    assert noise.line("dart").build().estimation.kind == "evaluation"
    assert dataclasses.replace(spec).metrics == ("reward", "running_mean_reward")
