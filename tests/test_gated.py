"""The gated interactive family: each gate's rule by hand, hysteresis, labels only on the
supervisor's segments, the counts, determinism, backends, and the CLI."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.backends import BackendConfig
from dartil.gates import (
    ClassifierGate,
    DiscrepancyGate,
    EnsembleGate,
    GateView,
    PersonGate,
    ThriftyGate,
    discrepancy,
    ensemble_variance,
    fall,
    near_car,
)
from dartil.methods import (
    METHODS,
    Behavior,
    EnsembleDAgger,
    GateFit,
    HGDAgger,
    LazyDAgger,
    SafeDAgger,
    ThriftyDAgger,
    make_method,
)
from dartil.rollout import Actor

GATED = ("hg-dagger", "safe-dagger", "lazy-dagger", "ensemble-dagger", "thrifty-dagger")
#: What each needs beyond its defaults on the Grid World (which defines no success:
#: reaching the goal's cell is a positive return).
OPTIONS = {"thrifty-dagger": {"success_return": 0.0}}


def _view(t, learner, labels, observations=None, envs=None, supervisor=None):
    learner = np.asarray(learner, dtype=float).reshape(-1, 1)
    labels = np.asarray(labels, dtype=float).reshape(-1, 1)
    n = len(labels)
    observations = np.zeros((n, 1)) if observations is None else np.asarray(observations)
    return GateView(t, np.arange(n), observations, learner, labels, envs or [None] * n, supervisor)


def _who(gate, learner_actions, labels=0.0):
    """Who acts at each step of one episode whose learner actions are ``learner_actions``
    (a list of floats) and whose labels are ``labels``: 'S' or 'L' per step."""
    session = gate.session([np.random.SeedSequence(0)])
    out = []
    for t, a in enumerate(learner_actions):
        out.append("S" if session.decide(_view(t, [a], [labels]))[0] else "L")
    return "".join(out), session


def test_the_discrepancy_is_the_norm_or_a_disagreement():
    np.testing.assert_allclose(discrepancy(np.array([[3.0, 4.0]]), np.zeros((1, 2))), [5.0])
    np.testing.assert_array_equal(discrepancy(np.array([1, 2, 2]), np.array([1, 2, 0])), [0, 0, 1])


def test_the_simulated_human_takes_over_past_tau_and_hands_back_after_k_agreeing_steps():
    gate = DiscrepancyGate(tau=0.5, patience=3)
    # discrepancies:  0   0   .9  .1  .1  .9  .1  .1  .1  .1
    actions = [0.0, 0.0, 0.9, 0.1, 0.1, 0.9, 0.1, 0.1, 0.1, 0.1]
    who, session = _who(gate, actions)
    # takes over at step 2; steps 3, 4 agree (calm 1, 2); step 5 is far again (calm 0);
    # steps 6, 7 agree (1, 2); at step 8 the third agreeing step hands back.
    assert who == "LLSSSSSSLL"
    assert session.interventions.tolist() == [1]
    assert session.failure_steps.tolist() == [0]


def test_hysteresis_one_step_hands_back_at_once():
    who, session = _who(DiscrepancyGate(tau=0.5, patience=1), [0.9, 0.1, 0.9, 0.9, 0.1])
    assert who == "SLSSL"
    assert session.interventions.tolist() == [2]


def test_a_lapse_misses_takeovers_at_its_rate():
    """With the learner always far off, the first takeover of an episode comes after a
    geometric number of missed steps, mean p / (1 - p)."""
    p, episodes, steps = 0.3, 4000, 40
    gate = DiscrepancyGate(tau=0.5, patience=1000, lapse=p, seed=7)
    session = gate.session(
        [np.random.SeedSequence(1, spawn_key=(0, 0, e)) for e in range(episodes)]
    )
    first = np.full(episodes, steps)
    for t in range(steps):
        view = _view(t, np.ones(episodes), np.zeros(episodes))
        acts = session.decide(view)
        first = np.where(acts & (first == steps), t, first)
    mean, expected = first.mean(), p / (1 - p)
    sd = math.sqrt(p) / (1 - p)  # the geometric's standard deviation
    assert abs(mean - expected) < 4 * sd / math.sqrt(episodes)
    assert session.interventions.tolist() == [1] * episodes  # (patience: it never hands back)


def test_a_gate_is_deterministic_per_episode_seed_whatever_its_batch():
    gate = DiscrepancyGate(tau=0.5, patience=2, lapse=0.5, seed=3)
    seeds = [np.random.SeedSequence(5, spawn_key=(1, 0, e)) for e in range(6)]
    actions = np.random.default_rng(0).random((20, 6))

    def who(chosen):
        session = gate.session([seeds[i] for i in chosen])
        return np.stack(
            [session.decide(_view(t, actions[t, chosen], np.zeros(len(chosen)))) for t in range(20)]
        )

    whole = who(list(range(6)))
    np.testing.assert_array_equal(whole[:, [1, 4]], who([1, 4]))


class _Stub:
    """A 'classifier' whose P(unsafe) is the first feature; a 'regressor' adding a bias."""

    classes_ = np.array([0, 1])

    def __init__(self, bias=0.0):
        self.bias = bias

    def predict_proba(self, x):
        p = np.asarray(x, float)[:, 0]
        return np.stack([1 - p, p], axis=1)

    def predict(self, x):
        return np.asarray(x, float)[:, :1] + self.bias


def test_the_safety_classifier_gates_by_its_probability_and_lazy_hands_back_by_the_truth():
    safe = ClassifierGate(tau=0.5, threshold=0.5, model=_Stub())
    observations = np.array([[0.2], [0.8], [0.6]])
    view = _view(0, [0.0, 0.0, 0.9], [0.0, 0.0, 0.0], observations)
    assert safe.session([np.random.SeedSequence(i) for i in range(3)]).decide(view).tolist() == [
        False,
        True,
        True,
    ]
    # LazyDAgger: once in control, the supervisor stays until the true discrepancy is
    # below h tau = 0.25, however safe the classifier says the state is.
    lazy = ClassifierGate(tau=0.5, threshold=0.5, hysteresis=0.5, model=_Stub())
    session = lazy.session([np.random.SeedSequence(0)])
    steps = [(0.9, 0.0), (0.1, 0.4), (0.1, 0.3), (0.1, 0.2), (0.1, 0.0)]  # (P(unsafe), |e|)
    who = [bool(session.decide(_view(t, [e], [0.0], [[p]]))[0]) for t, (p, e) in enumerate(steps)]
    assert who == [True, True, True, False, False]
    assert ClassifierGate().session([np.random.SeedSequence(0)]).decide(
        _view(0, [9.0], [0.0], [[1.0]])
    ).tolist() == [False]  # (no model yet: it never takes over)


def test_the_ensemble_gate_needs_a_sure_and_close_learner():
    members = (_Stub(0.0), _Stub(0.2), _Stub(-0.2))  # variance 0.0267 at every state
    np.testing.assert_allclose(ensemble_variance(members, np.zeros((2, 1))), [0.08 / 3] * 2)
    sure = EnsembleGate(variance_threshold=0.05, discrepancy_threshold=0.5, members=members)
    unsure = EnsembleGate(variance_threshold=0.01, discrepancy_threshold=0.5, members=members)
    view = _view(0, [0.1, 0.9], [0.0, 0.0])
    seeds = [np.random.SeedSequence(i) for i in range(2)]
    assert sure.session(seeds).decide(view).tolist() == [False, True]
    assert unsure.session(seeds).decide(view).tolist() == [True, True]
    votes = (_Const(1), _Const(1), _Const(2), _Const(1))
    np.testing.assert_allclose(ensemble_variance(votes, np.zeros((3, 1))), [0.25] * 3)


class _Const:
    def __init__(self, action):
        self.action = action

    def predict(self, x):
        return np.full(len(x), self.action, dtype=np.int64)


def test_a_person_gate_asks_the_supervisor_and_refuses_one_without_the_hook():
    class Person:
        def takes_over(self, observations, envs):
            return observations[:, 0] > 0

    view = _view(0, [0.0, 0.0], [0.0, 0.0], np.array([[1.0], [-1.0]]), supervisor=Person())
    seeds = [np.random.SeedSequence(i) for i in range(2)]
    assert PersonGate().session(seeds).decide(view).tolist() == [True, False]
    with pytest.raises(TypeError, match="takes_over"):
        PersonGate().session(seeds).decide(_view(0, [0.0], [0.0], supervisor=object()))


def test_safety_rules_fire_on_hand_made_states():
    env = gym.make("dartil/Driving-v0", image_size=32)
    env.reset(seed=0)
    cars = env.unwrapped.cars
    cars[1, :2] = cars[0, :2] + [3.0, 0.0]
    assert near_car(env, distance=6.0)
    cars[1, :2] = cars[0, :2] + [30.0, 0.0]
    assert not near_car(env, distance=6.0)
    pytest.importorskip("mujoco")
    hopper = gym.make("Hopper-v5")
    hopper.reset(seed=0)
    assert not fall(hopper)
    qpos, qvel = hopper.unwrapped.data.qpos.copy(), hopper.unwrapped.data.qvel.copy()
    qpos[2] = 0.18  # beyond 0.75 of the healthy angle 0.2, still healthy
    hopper.unwrapped.set_state(qpos, qvel)
    assert hopper.unwrapped.is_healthy and fall(hopper)


def test_bad_gate_parameters_name_themselves():
    with pytest.raises(ValueError, match="tau"):
        DiscrepancyGate(tau=-1)
    with pytest.raises(ValueError, match="safety must be one of"):
        HGDAgger(safety="cliff")
    with pytest.raises(ValueError, match="lapse"):
        HGDAgger(lapse=2.0)
    with pytest.raises(ValueError, match="members"):
        EnsembleDAgger(members=0)
    with pytest.raises(TypeError, match="gate must be"):
        Behavior(gate="human")
    with pytest.raises(ValueError, match=r"epsilon .*or covariance"):
        LazyDAgger(epsilon=0.1, covariance=0.1)


def _gated_run(make_grid, supervisor, method, **options):
    kwargs = {"iterations": 3, "batch_size": 4, "eval_rollouts": 3, "seed": 0} | options
    return dartil.train(make_grid, supervisor, LinearSVC(), method, **kwargs)


@pytest.mark.parametrize("name", GATED)
def test_only_the_supervisors_segments_are_labelled(make_grid, grid_supervisor, name):
    run = _gated_run(make_grid, grid_supervisor, make_method(name, **OPTIONS.get(name, {})))
    assert METHODS[name].gated
    data = run.data
    assert (data.actors == Actor.SUPERVISOR).all()
    last = run.history[-1]
    assert last.samples == len(data)
    # Every training step is either labelled (the supervisor's) or the robot's alone.
    assert last.samples + last.robot_steps == int(np.sum(data.episode_length))
    assert last.robot_steps > 0 and last.interventions > 0
    assert math.isnan(last.failure_steps)  # (no safety rule)
    # Iteration 0 is the supervisor's demonstration, every step labelled.
    assert run.history[0].samples == data.episode_length[0] and run.history[0].robot_steps == 0
    # The labels are the supervisor's own at the states kept.
    states = make_grid().unwrapped.state_index(data.observations[:, 0], data.observations[:, 1])
    np.testing.assert_array_equal(data.labels, grid_supervisor.policy[states])


def test_the_ungated_methods_count_no_takeovers(make_grid, grid_supervisor):
    run = _gated_run(make_grid, grid_supervisor, dartil.DAgger())
    assert run.history[-1].interventions == 0
    assert run.history[-1].robot_steps > 0  # (DAgger's learner steps, labelled)
    assert not dartil.DAgger.gated


@pytest.mark.parametrize("name", GATED)
def test_a_gated_run_is_deterministic_and_the_same_on_worker_processes(
    make_grid, grid_supervisor, name
):
    method = make_method(name, **({"lapse": 0.3} if name == "hg-dagger" else OPTIONS.get(name, {})))
    a = _gated_run(make_grid, grid_supervisor, method)
    b = _gated_run(make_grid, grid_supervisor, method)
    c = _gated_run(make_grid, grid_supervisor, method, backend=BackendConfig("processes", 2))
    assert a.history == b.history == c.history
    np.testing.assert_array_equal(a.data.observations, c.data.observations)


def test_lazy_daggers_noise_acts_only_in_the_supervisors_segments(make_grid, grid_supervisor):
    run = _gated_run(make_grid, grid_supervisor, LazyDAgger(epsilon=0.5))
    data = run.data
    later = data.iterations > 0
    assert (data.actions[later] != data.labels[later]).any()  # (noise in the segments)
    assert run.history[-1].epsilon == 0.5


def test_a_gated_method_resumes_from_its_checkpoint(make_grid, grid_supervisor, tmp_path):
    method = SafeDAgger()
    whole = _gated_run(make_grid, grid_supervisor, method)

    def stop_after_one(record, times):
        return record.iteration < 1

    first = _gated_run(
        make_grid, grid_supervisor, method, checkpoint=tmp_path / "c", callbacks=[stop_after_one]
    )
    assert first.stopped
    resumed = _gated_run(make_grid, grid_supervisor, method, checkpoint=tmp_path / "c")
    # (NaN fields: read back, they are other NaN objects; the frames compare them as equal)
    pd.testing.assert_frame_equal(resumed.history_frame(), whole.history_frame())


def test_fit_gate_fits_on_out_of_fold_errors(make_grid, grid_supervisor):
    """A tree fits its training data exactly; the safety classifier still sees errors,
    because its labels come from fits on the other half of the trajectories."""
    from sklearn.tree import DecisionTreeClassifier

    run = dartil.train(
        make_grid, grid_supervisor, LinearSVC(), dartil.BehaviorCloning(),
        iterations=2, batch_size=6, eval_rollouts=2, seed=0,
    )  # fmt: skip
    data = run.data
    fit = GateFit(
        data.observations, data.labels, data.trajectory_ids, DecisionTreeClassifier(), None, 0
    )
    gate = SafeDAgger().fit_gate(fit)
    assert set(gate.model.classes_) == {0, 1}
    assert 0 < gate.unsafe_probability(data.observations).mean() < 1
    ensemble = EnsembleDAgger(members=3).fit_gate(fit)
    assert len(ensemble.members) == 3
    assert ensemble.variance(data.observations).max() > 0


@pytest.mark.parametrize("name", GATED)
def test_the_cli_trains_each_gated_method(tmp_path, name, plain_output):
    out = tmp_path / "h.csv"
    options = [f"--method-arg={k}={v}" for k, v in OPTIONS.get(name, {}).items()]
    result = run_cli(
        [DARTIL, "train", "--env", "dartil/GridWorld-v0", "--method", name, "--iterations",
         "2", "--batch-size", "2", "--eval-rollouts", "2", "--out", str(out), *options],
        env=plain_output,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "takeovers" in result.stdout and "labelled" in result.stdout
    header = out.read_text().splitlines()[0].split(",")
    assert {"interventions", "robot_steps", "failure_steps"} <= set(header)


def test_the_cli_takes_a_gates_parameters_and_names_a_bad_one(tmp_path, plain_output):
    base = [DARTIL, "train", "--env", "dartil/GridWorld-v0", "--method", "hg-dagger",
            "--iterations", "1", "--batch-size", "1", "--eval-rollouts", "1"]  # fmt: skip
    ok = run_cli([*base, "--method-arg", "patience=2", "--method-arg", "lapse=0.1"],
                 env=plain_output)  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    assert "HG-DAgger(tau=0.5, k=2, lapse=0.1)" in ok.stdout
    bad = run_cli([*base, "--method-arg", "safety=cliff"], env=plain_output)
    assert bad.returncode != 0 and "safety must be one of" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_the_interactive_figure_runs_from_its_spec_with_its_claims(tmp_path):
    """The Grid World's interactive figure, trimmed to one panel of 4 iterations and 2
    layouts: x is the supervisor-labelled steps, the table has the gated counts, the plot
    has a row against the takeovers, and the gated papers' claims are printed."""
    import dataclasses
    import json

    from dartil.experiments.specs import figure_spec

    spec = figure_spec("interactive-gridworld", "quick")
    panel = dataclasses.replace(spec.panels[1], iterations=4, batch_size=3)
    spec = dataclasses.replace(spec, panels=(panel,), environments=2, eval_rollouts=3)
    assert spec.x_axis == "samples" and spec.extra_x_axes == ("interventions",)
    given = tmp_path / "interactive.json"
    given.write_text(json.dumps(spec.to_dict()))
    result = run_cli([DARTIL, "reproduce", str(given), "--out", str(tmp_path / "out")], timeout=900)
    assert result.returncode == 0, result.stdout + result.stderr
    table = pd.read_csv(tmp_path / "out" / "interactive-gridworld" / "results.csv")
    assert (table["x"] == table["samples"]).all()
    gated = table[table["method"].isin(["HG-DAgger", "SafeDAgger", "LazyDAgger"])]
    assert (gated.groupby("method")["interventions"].max() > 0).all()
    assert (table[table["method"] == "DAgger"]["interventions"] == 0).all()
    from dartil.experiments.claims import claims

    found = {c.claim: c for c in claims(table, spec)}
    human = found[f"{panel.name}: HG-DAgger beats DAgger and BC (final normalized_reward)"]
    assert human.measured.startswith("HG-DAgger ") and "Supervised" in human.measured
    lazy = next(c for c in found.values() if "context switches" in c.claim)
    assert "60% fewer" in lazy.paper and "takeovers (" in lazy.measured
    assert "Hoque" in result.stdout  # (the claims table is printed)
    assert (tmp_path / "out" / "interactive-gridworld" / "interactive-gridworld.png").exists()


def test_older_figures_keep_their_columns_and_digests():
    """A figure without a gated line writes no gated counts, and its spec's JSON (its
    digest) has no x-axis fields."""
    from dartil.experiments.specs import figure_spec

    spec = figure_spec("fig1", "quick")
    assert not spec.has_gated_lines
    assert "x_axis" not in spec.to_dict() and "extra_x_axes" not in spec.to_dict()
    assert figure_spec("interactive-lunar", "quick").to_dict()["x_axis"] == "samples"


def test_a_gate_that_raises_is_a_rollout_error_naming_the_gate(make_grid, grid_supervisor):
    """A gate keeps state per episode, so it is not asked again episode by episode to find
    a culprit: the error names the gate, the step and the episodes of the call."""
    from dataclasses import dataclass

    from dartil.rollout import RolloutError

    @dataclass(frozen=True)
    class Broken(DiscrepancyGate):
        def doubt(self, view):
            raise ZeroDivisionError("no doubt")

    with pytest.raises(
        RolloutError,
        match=r"the gate raised ZeroDivisionError: no doubt at step 0 of episodes 0, 1",
    ):
        _gated_run(make_grid, grid_supervisor, HGDAgger(gate=Broken()), batch_size=2)


class _Risk:
    """A Q 'regressor' on [x, a]: Q = 1 - |a| (so the risk 1 - Q is |a|)."""

    def predict(self, features):
        return 1.0 - np.abs(np.asarray(features, float)[:, -1])


def test_the_thrifty_gate_takes_over_where_novel_or_risky_and_hands_back_where_safe():
    members = (_Stub(0.0), _Stub(0.2), _Stub(-0.2))  # novelty 0.0267 everywhere
    calm = ThriftyGate(novelty_threshold=0.05, risk_threshold=0.3, tau=0.5, members=members,
                       risk_model=_Risk())  # fmt: skip
    novel = dataclasses.replace(calm, novelty_threshold=0.01)
    seeds = [np.random.SeedSequence(i) for i in range(3)]
    # Learner actions 0.1 (safe), 0.4 (risky: 1 - Q = 0.4 > 0.3), labels 0: risk decides.
    view = _view(0, [0.1, 0.4, 0.2], [0.0, 0.0, 0.0])
    assert calm.session(seeds).decide(view).tolist() == [False, True, False]
    assert novel.session(seeds).decide(view).tolist() == [True, True, True]
    # Hand-back: within tau and not risky; a safe action far from the label keeps control.
    take, release = calm.doubt(_view(0, [0.2, 0.2, 0.4], [0.0, 0.9, 0.0]))
    assert take.tolist() == [False, False, True] and release.tolist() == [True, False, False]
    before = ThriftyGate()  # (no fit yet: neither novelty nor risk, it never takes over)
    assert before.session(seeds).decide(view).tolist() == [False] * 3
    with pytest.raises(ValueError, match="risk_threshold"):
        ThriftyGate(risk_threshold=1.5)
    with pytest.raises(ValueError, match="target_rate"):
        ThriftyDAgger(target_rate=2.0)


def test_thriftys_risk_learns_success_and_its_thresholds_follow_the_target_rate():
    """The Monte Carlo Q target by hand (an episode that succeeded gives gamma^(steps to
    its end), one that failed 0), learned; the thresholds are quantiles over the states
    the learner drove, so alpha_h of them are above the risk's."""
    from sklearn.linear_model import Ridge

    from dartil.methods import Transitions

    method = ThriftyDAgger(members=2, success_return=0.0, gamma=0.99, target_rate=0.25)
    succeeded = method._succeeded(np.array([5.0, 5.0, -1.0]), None)
    assert (succeeded * 0.5 ** np.array([1, 0, 1])).tolist() == [0.5, 1.0, 0.0]
    env_rule = ThriftyDAgger()._succeeded(np.array([250.0, 10.0]), lambda r: float(r[0] >= 200))
    assert env_rule.tolist() == [1.0, 0.0]
    # 400 states x in [0, 1), all succeeding, 100 x steps from the end: Q = 0.99^(100 x)
    # falls with x, so the risk rises with it; the learner drove the last 300.
    x = np.arange(400)[:, None] / 400
    transitions = Transitions(
        [x], [np.zeros((400, 1))], [np.arange(400) >= 100], [np.arange(400) // 4],
        [np.full(400, 5.0)],
    )  # fmt: skip
    fit = GateFit(
        x, np.zeros(400), np.zeros(400, dtype=np.int64), Ridge(), Ridge().fit(x, np.zeros(400)),
        seed=3, transitions=transitions,
    )  # fmt: skip
    gate = method.fit_gate(fit)
    risk = gate.risk(x, np.zeros((400, 1)))
    assert risk[0] < 0.1 and risk[-1] > 0.5 and np.corrcoef(x[:, 0], risk)[0, 1] > 0.99
    above = np.mean(risk[100:] > gate.risk_threshold)
    assert abs(above - 0.25) <= 0.05  # (ties of 4 states in the target's steps)
    assert gate.novelty_threshold == 0.0  # (the members agree exactly: no novelty)
    with pytest.raises(ValueError, match="needs the task's success"):
        ThriftyDAgger().fit_gate(dataclasses.replace(fit, success=lambda r: math.nan))
    # No training step yet (given data only): the ensemble, no risk.
    empty = dataclasses.replace(fit, transitions=Transitions())
    assert ThriftyDAgger(members=2).fit_gate(empty).risk_model is None
    # A continuous action space's bounds clamp the learner's actions before Q sees them.
    box = dataclasses.replace(fit, action_space=gym.spaces.Box(-0.5, 0.5, (1,)))
    clamped = method.fit_gate(box)
    high, far = np.full((3, 1), 0.5), np.full((3, 1), 9.0)
    np.testing.assert_array_equal(clamped.risk(x[:3], far), clamped.risk(x[:3], high))


def test_thriftys_survival_rule_discounts_the_failure_not_the_end():
    """success="survival": Q's target is 1 - gamma^(steps to the failure) on an episode
    the env terminated, 1 on one a time limit cut (by hand, gamma = 0.5); the kept steps
    say which episodes the env terminated."""
    from types import SimpleNamespace

    from dartil.methods import Transitions

    batch = SimpleNamespace(  # episode 0 falls after 3 steps; episode 1 runs to T = 2
        episodes=np.array([0, 1, 0, 1, 0]), steps=np.array([0, 0, 1, 1, 2]),
        lengths=np.array([3, 2]), returns=np.array([3.0, 2.0]), n_episodes=2,
        terminated=np.array([False, False, False, False, True]),
        observations=np.zeros((5, 1)), actions=np.zeros((5, 1)),
    )  # fmt: skip
    kept = Transitions()
    kept.add(batch, np.ones(5, dtype=bool))
    steps = kept.arrays()
    assert steps["terminated"].tolist() == [1.0, 0.0, 1.0, 0.0, 1.0]
    target = ThriftyDAgger(gamma=0.5, success="survival")._q_target(steps, None)
    assert target.tolist() == [0.75, 1.0, 0.5, 1.0, 0.0]
    goal = ThriftyDAgger(gamma=0.5, success_return=2.5)._q_target(steps, None)
    assert goal.tolist() == [0.25, 0.0, 0.5, 0.0, 1.0]  # (the goal's form: gamma^to_end)
    import pickle

    old = pickle.loads(pickle.dumps(kept))
    del old.__dict__["terminated"]  # a buffer kept before dartil recorded termination
    old = pickle.loads(pickle.dumps(old))
    with pytest.raises(ValueError, match=r"survival.*start the run afresh"):
        ThriftyDAgger(success="survival")._q_target(old.arrays(), None)
    with pytest.raises(ValueError, match=r"success must be one of .* got 'goal'"):
        ThriftyDAgger(success="goal")


def test_thrifty_dagger_learns_where_to_ask_on_lunarlander():
    """LunarLander defines success (a return of 200), so ThriftyDAgger needs nothing more;
    its learner's takeovers start once its gate is fitted."""
    from dartil.experiments.domains import DOMAINS

    setting = DOMAINS["lunar"].setting(0)
    from sklearn.linear_model import Ridge

    run = dartil.train(
        setting.make_env, setting.supervisor, Ridge(), ThriftyDAgger(members=3),
        iterations=2, batch_size=2, eval_rollouts=2, seed=0,
    )  # fmt: skip
    last = run.history[-1]
    assert last.interventions > 0 and last.robot_steps > 0
    assert last.samples == len(run.data)


def test_thriftys_figure_is_the_gated_figures_panels_and_trials_with_its_line(tmp_path):
    """ThriftyDAgger's figures keep the gated figures' panels, trials and settings (their
    committed cells keep their spec), and a cell is the one it would be inside that
    figure: trimmed to one panel and 2 layouts, run, its claims printed."""
    import dataclasses

    from dartil.experiments.claims import claims
    from dartil.experiments.runner import run_figure
    from dartil.experiments.specs import figure_spec

    for name in ("interactive-gridworld", "interactive-lunar", "interactive-hopper"):
        gated, thrifty = figure_spec(name, "paper"), figure_spec(f"{name}-thrifty", "paper")
        assert thrifty.environments == gated.environments and thrifty.seed == gated.seed
        assert [p.name for p in thrifty.panels] == [p.name for p in gated.panels]
        assert all([m.method for m in p.methods] == ["thrifty-dagger"] for p in thrifty.panels)
        line = thrifty.panels[0].methods
        assert thrifty.panels == tuple(dataclasses.replace(p, methods=line) for p in gated.panels)
    spec = figure_spec("interactive-gridworld-thrifty", "quick")
    panel = dataclasses.replace(spec.panels[0], iterations=3, batch_size=3)
    spec = dataclasses.replace(spec, panels=(panel,), environments=2, eval_rollouts=3)
    table = run_figure(spec, tmp_path / "out")
    assert set(table["method"]) == {"ThriftyDAgger"}
    assert (table.groupby("environment")["interventions"].max() > 0).any()
    (found,) = claims(table, spec)
    assert "ThriftyDAgger's final normalized_reward" in found.claim and "Hoque" in found.paper
