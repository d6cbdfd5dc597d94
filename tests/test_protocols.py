"""The authors' protocol beside the paper's text: each difference as an option, tested
against its definition, and the protocol and the ablation end to end."""

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.envs.gridworld import ACTIONS, GridWorld
from dartil.experiments.specs import AUTHORS_DIFFERENCES, FigureSpec, figure_spec
from dartil.noise import EpsilonGreedy, SurrogateEstimate, epsilon_greedy, grid_epsilon
from dartil.supervisors import TabularSupervisor

STAY = ACTIONS.index("Stay")


def _five_sigma(p: float, n: int) -> float:
    return 5 * np.sqrt(p * (1 - p) / n)


@pytest.mark.parametrize("epsilon", [0.2, 0.8, 1.0])
def test_the_uniform_law_keeps_the_intended_action_with_one_minus_eps_plus_eps_over_k(epsilon):
    n, k, intended = 200_000, 5, 3
    actions = epsilon_greedy(np.full(n, intended), epsilon, k, np.random.default_rng(0), "uniform")
    frequencies = np.bincount(actions, minlength=k) / n
    keep = 1 - epsilon + epsilon / k
    assert abs(frequencies[intended] - keep) < _five_sigma(keep, n)
    for a in set(range(k)) - {intended}:
        assert abs(frequencies[a] - epsilon / k) < _five_sigma(epsilon / k, n)


def test_the_deviation_rate_is_recorded_for_both_laws(make_grid, grid_supervisor):
    from sklearn.svm import LinearSVC

    def run(law):
        return dartil.train(
            make_grid,
            grid_supervisor,
            LinearSVC(),
            dartil.FixedNoise(0.5, law=law),
            iterations=1,
            batch_size=2,
            eval_rollouts=2,
        )

    assert run("others").history[-1].deviation_rate == 0.5
    assert run("uniform").history[-1].deviation_rate == pytest.approx(0.4)
    uniform = run("uniform").data
    noisy = uniform.actors == 0
    observed = np.mean(uniform.actions[noisy] != uniform.labels[noisy])
    assert abs(observed - 0.4) < _five_sigma(0.4, int(noisy.sum()))
    with pytest.raises(ValueError, match="law must be one of"):
        dartil.FixedNoise(0.5, law="gaussian")


def test_the_grid_update_picks_the_argmax_of_a_hand_computed_example():
    # T = 10, K = 5, two rollouts with J = 2 and 4. The mean of
    # d_eps(J) = sqrt((eps / 4)^J (1 - eps)^(10 - J)) over the grid {0, 0.25, 0.5, 0.75, 1}:
    grid = [0.0, 0.25, 0.5, 0.75, 1.0]
    by_hand = [np.mean([np.sqrt((e / 4) ** j * (1 - e) ** (10 - j)) for j in (2, 4)]) for e in grid]
    assert int(np.argmax(by_hand)) == 1  # eps = 0.25
    estimate = SurrogateEstimate(np.array([2, 4]), np.array([10, 10]), horizon=10)
    assert grid_epsilon(estimate, 5, grid, "mean") == 0.25
    # The worst rollout (J = 4) alone: (e/4)^4 (1-e)^6 peaks at 0.4; of the grid, 0.5.
    worst = [np.sqrt((e / 4) ** 4 * (1 - e) ** 6) for e in grid]
    assert grid[int(np.argmax(worst))] == grid_epsilon(estimate, 5, grid, "worst") == 0.5
    # Ten points of linspace(0, 1, 10), as the authors' Optimize_Eps.py; J = 0 gives eps 0.
    zero = SurrogateEstimate(np.array([0, 0]), np.array([10, 10]), horizon=10)
    assert grid_epsilon(zero, 5, 10) == 0.0
    noise = EpsilonGreedy(0.5, update="grid", grid=grid).bind(gym.spaces.Discrete(5))
    assert noise.updated(estimate).epsilon == 0.25
    with pytest.raises(ValueError, match="update must be one of"):
        dartil.DART(0.5, update="newton")


def test_the_authors_layout_rule():
    goals = set()
    for seed in range(40):
        grid = GridWorld(size=15, layout_seed=seed, layout="authors")
        assert grid.start == (0, 0) and grid.goal != (0, 0)
        assert grid.cells[grid.goal[1], grid.goal[0]] == 2
        goals.add(grid.goal)
    assert len(goals) > 30  # spread over the grid, not near the start only
    far = [GridWorld(size=15, layout_seed=s, layout="authors").goal for s in range(200)]
    assert max(x + y for x, y in far) > 20  # the paper's rule would cap it at T // 2 = 35
    # Uniform over the other 224 cells: 27 of them lie within distance 6 of the start,
    # where the paper's rule (distance 7 to 35 on 15 x 15) puts none. Within 5 s.e.:
    p, near = 27 / 224, sum(x + y < 7 for x, y in far)
    assert abs(near - 200 * p) < 5 * np.sqrt(200 * p * (1 - p)) and near > 0


def test_the_authors_slip_model_against_their_definition():
    grid = GridWorld(size=15, layout_seed=0, layout="authors", slip="authors")
    model = grid.tabular_model()
    np.testing.assert_allclose(model.probabilities.sum(axis=2), 1.0)

    def distribution(s, a):
        out = np.zeros(grid.n_states)
        np.add.at(out, model.next_states[s, a], model.probabilities[s, a])
        return out

    interior = grid.state_index(7, 7)
    right = distribution(interior, ACTIONS.index("Right"))
    assert right[grid.state_index(8, 7)] == pytest.approx(0.8)
    for cell in ((6, 7), (7, 8), (7, 6)):
        assert right[grid.state_index(*cell)] == pytest.approx(0.04)
    assert right[interior] == pytest.approx(0.08)  # Stay's 0.04 and the rest 0.04
    # In the corner (0, 0), Left and Backward are walls: they stay.
    corner = distribution(grid.state_index(0, 0), ACTIONS.index("Right"))
    assert corner[grid.state_index(1, 0)] == pytest.approx(0.8)
    assert corner[grid.state_index(0, 1)] == pytest.approx(0.04)
    assert corner[grid.state_index(0, 0)] == pytest.approx(0.16)
    # step() samples the same law.
    env = GridWorld(size=15, layout_seed=0, layout="authors", slip="authors")
    landed = []
    env.reset(seed=1)
    for _ in range(20_000):
        env.s = interior
        env.step(ACTIONS.index("Right"))
        landed.append(env.s)
    share = np.mean(np.asarray(landed) == grid.state_index(8, 7))
    assert abs(share - 0.8) < _five_sigma(0.8, 20_000)


def test_the_authors_value_iteration_floors_and_stays():
    env = GridWorld(size=15, layout_seed=3, layout="authors", slip="authors")
    text = TabularSupervisor.from_env(env)
    authors = TabularSupervisor.from_env(env, value_iteration="authors")
    assert authors.values.min() >= 0.0
    unbeaten = authors.q_values.max(axis=1) <= 0.0
    assert np.all(authors.policy[unbeaten] == STAY)
    # Where some action is worth more than 0, both solvers agree almost everywhere.
    agree = np.mean(authors.policy[~unbeaten] == text.policy[~unbeaten])
    assert agree > 0.95
    with pytest.raises(ValueError, match="value_iteration must be"):
        TabularSupervisor.from_env(env, value_iteration="fast")


def test_the_authors_protocol_spec_and_its_json_round_trip():
    spec = figure_spec("fig2", "quick", protocol="authors")
    assert spec.protocol == "authors" and spec.run_name == "fig2-authors"
    panel = spec.panels[0]
    assert panel.iterations == 7 and panel.env_options == {
        "size": 15,
        "layout": "authors",
        "slip": "authors",
    }
    assert panel.supervisor_options == {"value_iteration": "authors"}
    dart = spec.panels[1].methods[0].build()
    assert (
        dart.law,
        dart.update,
        dart.grid_statistic,
        dart.estimation.rollouts,
        len(dart.grid),
        dart.freeze.below,
    ) == ("uniform", "grid", "mean-loss", 20, 10, 0.15)
    assert FigureSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert figure_spec("fig2", "quick") == figure_spec("fig2", "quick", protocol="paper")
    with pytest.raises(ValueError, match="applies to fig1, fig2, fig4, fig5, mujoco"):
        figure_spec("lunar", "quick", protocol="authors")
    ablation = figure_spec("ablation", "quick")
    assert len(ablation.panels) == len(AUTHORS_DIFFERENCES) + 2


def test_the_authors_protocol_follows_each_figures_scripts():
    # docs/gridworld-authors.md: Fig. 1's DART (feb23/4, feb23/5 at df25091) ran without
    # the freeze and with C = 50, ITER 8 at M = 10 and 4 at M = 20; Fig. 2's DART (feb16/,
    # 44fe41a) with the freeze and C = 20; Fig. 5's sweep ITER 15 at M = 1.
    fig1 = figure_spec("fig1", "quick", protocol="authors")
    small, large = fig1.panels
    assert (small.batch_size, small.iterations, large.batch_size, large.iterations) == (
        10,
        7,
        20,
        3,
    )
    dart = small.line("dart", epsilon0=0.4).build()
    assert (dart.freeze, dart.estimation.rollouts, dart.grid_statistic) == (
        None,
        50,
        "mean-loss",
    )
    fig5 = figure_spec("fig5", "quick", protocol="authors")
    assert {(p.batch_size, p.iterations) for p in fig5.panels} == {(1, 14)}
    # The ablation's DAgger at M = 20 gets its own N, as its script had.
    last = figure_spec("ablation", "quick").panels[-1]
    assert last.iterations == 7
    assert last.iterations_of(last.line("dagger", batch_size=20)) == 3
    # A line's own N is in its JSON only where it has one: older specs keep their digest.
    text = figure_spec("fig2", "quick").to_dict()
    assert all("iterations" not in m for p in text["panels"] for m in p["methods"])
    assert "iterations" in last.line("dagger", batch_size=20).__dict__
    round_trip = FigureSpec.from_dict(json.loads(json.dumps(fig1.to_dict())))
    assert round_trip == fig1


def test_the_mean_loss_rule_is_the_bound_at_the_mean_j_by_hand():
    # The authors' grid_search_eps (Optimize_Eps.py:76-114): the first argmax over
    # linspace(0, 1, 10) of sqrt((e/(K-1))^Jbar (1-e)^(T-Jbar)), Jbar the mean J; T = 70, K = 5.
    grid = np.linspace(0, 1, 10)
    for losses in ([10, 30], [0, 0, 1], [70, 70], [3, 5, 8]):
        jbar = float(np.mean(losses))
        by_hand = [np.sqrt((e / 4) ** jbar * (1 - e) ** (70 - jbar)) for e in grid]
        estimate = SurrogateEstimate(np.array(losses), np.full(len(losses), 70), horizon=70)
        assert grid_epsilon(estimate, 5, 10, "mean-loss") == grid[int(np.argmax(by_hand))]
    # Jbar = 20: log d = 10 log(e/4) + 25 log(1 - e) peaks at e = 2/7; of the grid,
    # 2 log d is 20 ln(1/18) + 50 ln(7/9) = -70.37 at 2/9 and 20 ln(1/12) + 50 ln(2/3)
    # = -69.97 at 3/9, so 3/9 wins. The mean of d over J = 10 and J = 30 is led by the
    # J = 10 rollout and picks a smaller eps: the two rules differ.
    estimate = SurrogateEstimate(np.array([10, 30]), np.array([70, 70]), horizon=70)
    assert grid_epsilon(estimate, 5, 10, "mean-loss") == pytest.approx(3 / 9)
    assert grid_epsilon(estimate, 5, 10, "mean") != grid_epsilon(estimate, 5, 10, "mean-loss")
    with pytest.raises(ValueError, match="grid_statistic must be one of"):
        EpsilonGreedy(0.5, update="grid", grid_statistic="median")


def test_the_freeze_stops_fits_and_eps_updates(make_grid, grid_supervisor):
    from sklearn.svm import LinearSVC

    fits = []

    class Counted(LinearSVC):
        def fit(self, X, y):
            fits.append(len(X))
            return super().fit(X, y)

    def run(freeze):
        fits.clear()
        method = dartil.DART(0.8, update="grid", estimation_rollouts=5, freeze_below=freeze)
        history = dartil.train(
            make_grid,
            grid_supervisor,
            Counted(),
            method,
            iterations=6,
            batch_size=2,
            eval_rollouts=3,
        ).history
        return history, list(fits)

    free, free_fits = run(None)
    # A level above every reachable eps freezes after the first update (iteration 1's fit):
    frozen, frozen_fits = run(1.5)
    assert len(free_fits) == 7 and len(frozen_fits) == 2  # fits at n = 0 and n = 1 only
    eps = [r.epsilon for r in frozen]
    assert eps[:2] == [0.8, 0.8] and len(set(eps[2:])) == 1  # the first update, kept
    assert eps[2] == free[2].epsilon  # the same update as the free run's
    # No estimation rollouts once frozen: C = 5 after iteration 1's fit, then none.
    assert [r.extra_rollouts for r in frozen] == [0, 5, 5, 5, 5, 5, 5]
    assert np.isnan([r.estimated_loss for r in frozen[2:]]).all()
    # Collection goes on: the aggregate grows by M = 2 demonstrations an iteration.
    assert [r.demonstrations for r in frozen] == [1, 3, 5, 7, 9, 11, 13]
    # Until the freeze the two runs are the same run.
    assert frozen[:2] == free[:2]
    assert dartil.DART(0.8, freeze_below=0.15).name == "DART(eps0=0.8, freeze below 0.15)"
    with pytest.raises(ValueError, match="freeze_below must be a positive"):
        dartil.DART(0.8, freeze_below=0.0)
    with pytest.raises(TypeError, match="freeze_below must be a number"):
        dartil.DART(0.8, freeze_below="low")


def test_the_freeze_applies_to_gaussian_noise_by_its_trace():
    from dartil.noise import Gaussian

    dart = dartil.DART(covariance0=0.0, freeze_below=0.5).for_action_space(
        gym.spaces.Box(-1.0, 1.0, (2,))
    )
    assert Gaussian(0.3).bind(gym.spaces.Box(-1.0, 1.0, (2,))).magnitude == pytest.approx(0.6)
    errors = np.array([[0.1, 0.0], [0.0, 0.1]])  # per-step error second moment 0.005 I

    class Estimate:  # what Gaussian.updated reads: the error covariance
        covariance = errors.T @ errors / 2
        horizon = 2

    assert dart.frozen(Estimate())
    assert not dart.refits(2, Estimate()) and dart.refits(2, None)


def _reproduce(*args: str) -> str:
    """``dartil reproduce ARGS``' standard output, after checking that it succeeded."""
    result = run_cli([DARTIL, "reproduce", *args], timeout=900)
    assert result.returncode == 0, result.stderr
    return " ".join(result.stdout.split())


@pytest.mark.slow
def test_the_authors_protocol_and_the_ablation_from_the_cli(tmp_path):
    small = figure_spec("fig2", "quick", protocol="authors")
    assert small.environments == 4
    # The quick ablation on two layouts rather than four and 3 iterations rather than 15
    # (the table and plot are the same code; figure_spec("ablation", "quick") itself is
    # checked above).
    quick = figure_spec("ablation", "quick")
    panels = tuple(dataclasses.replace(panel, iterations=3) for panel in quick.panels)
    ablation = dataclasses.replace(quick, environments=2, panels=panels)
    spec_file = tmp_path / "ablation.json"
    spec_file.write_text(json.dumps(ablation.to_dict()))
    stdout = _reproduce(str(spec_file), "--out", str(tmp_path), "--jobs", "2")
    assert "one difference at a time" in stdout
    frame = pd.read_csv(tmp_path / "ablation" / "results.csv")
    assert frame["panel"].nunique() == len(AUTHORS_DIFFERENCES) + 2
    assert frame["iteration"].max() == 3
    assert set(frame["method"]) == {
        "Fixed eps=0.8",
        "DART eps0=0.8",
        "Fixed eps=0.5",
        "DAgger M=10",
        "DAgger M=20",
    }
    assert (tmp_path / "ablation" / "ablation.png").exists()
    assert "At 61 demonstrations" in _reproduce(
        "fig1", "--protocol", "authors", "--out", str(tmp_path), "--jobs", "2"
    )
    fig1 = pd.read_csv(tmp_path / "fig1-authors" / "results.csv")
    # The scripts' ITER - 1: 7 at M = 10 (ITER 8), 3 at M = 20 (ITER 4).
    last = fig1.groupby("panel")["iteration"].max().to_dict()
    assert last == {"M = 10": 7, "M = 20": 3}
