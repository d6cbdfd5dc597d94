"""Keeping what was learned (issue 38): a run's policy saved and loaded back, refused
where it does not fit or was changed; callbacks that stop a run and see it start and end."""

import json

import gymnasium as gym
import numpy as np
import pytest
from sklearn.svm import LinearSVC

import dartil
from dartil.policy.file import PolicyFileError
from dartil.tracking import RunStart, StopAtReward


def _grid_run(make_grid, grid_supervisor, **options):
    return dartil.train(
        make_grid,
        grid_supervisor,
        LinearSVC(),
        dartil.DART(0.5),
        iterations=2,
        batch_size=2,
        eval_rollouts=2,
        **options,
    )


def _same_actions(run, policy, observations):
    expected = np.asarray(run.learner.predict(observations))
    np.testing.assert_array_equal(policy.predict(observations), expected)


def test_a_classifier_policy_round_trips(tmp_path, make_grid, grid_supervisor):
    run = _grid_run(make_grid, grid_supervisor)
    run.save(tmp_path / "policy")
    policy = dartil.load_policy(tmp_path / "policy", env=make_grid())
    rng = np.random.default_rng(0)
    observations = rng.integers(0, 30, size=(1000, 2))
    _same_actions(run, policy, observations)
    card = json.loads((tmp_path / "policy" / "card.json").read_text())
    assert card["method"] == run.method.name and card["dartil"] == dartil.__version__
    assert card["last_record"]["iteration"] == 2 and card["options"]["batch_size"] == 2
    assert card["env_source"]["env"] == "dartil/GridWorld-v0"


@pytest.mark.filterwarnings("ignore:the supervisor.s return")
def test_a_regressor_policy_round_trips(tmp_path):
    from sklearn.linear_model import Ridge

    def supervisor(observations, envs):
        return np.clip(-0.5 * np.asarray(observations, dtype=np.float32)[:, 2:3], -2, 2)

    run = dartil.train(
        lambda: gym.make("Pendulum-v1", max_episode_steps=20),
        supervisor,
        Ridge(),
        dartil.BehaviorCloning(),
        iterations=1,
        batch_size=1,
        eval_rollouts=1,
    )
    run.save(tmp_path / "p")
    policy = dartil.load_policy(tmp_path / "p")
    observations = np.random.default_rng(1).normal(size=(1000, 3))
    _same_actions(run, policy, observations)
    assert policy.act(observations).shape == (1000, 1)


def test_the_cnn_policy_round_trips(tmp_path):
    from dartil.learners.cnn import CNNClassifier

    X = (np.random.default_rng(0).random((60, 12, 12)) * 255).astype(np.uint8)
    y = np.arange(60) % 3
    learner = CNNClassifier(epochs=1, hidden_units=8, device="cpu", random_state=0).fit(X, y)
    from dartil.policy import save_policy

    save_policy(tmp_path / "cnn", {}, learner)
    # A torch learner as its state_dict, constructor parameters and fitted attributes.
    assert sorted(p.name for p in (tmp_path / "cnn").iterdir()) == ["card.json", "learner.pt"]
    policy = dartil.load_policy(tmp_path / "cnn")
    assert policy.learner.get_params() == learner.get_params()
    many = (np.random.default_rng(1).random((1000, 12, 12)) * 255).astype(np.uint8)
    np.testing.assert_array_equal(policy.predict(many), learner.predict(many))


def test_the_torch_mlp_policy_round_trips(tmp_path):
    from dartil.learners import named_learner
    from dartil.policy import save_policy

    X = np.random.default_rng(0).normal(size=(200, 5)).astype(np.float32)
    y = X[:, :2] * 2.0
    learner = named_learner("torch-mlp", epochs=2, device="cpu", random_state=0).fit(X, y)
    save_policy(tmp_path / "mlp", {}, learner)
    policy = dartil.load_policy(tmp_path / "mlp")
    many = np.random.default_rng(1).normal(size=(1000, 5)).astype(np.float32)
    np.testing.assert_array_equal(policy.predict(many), learner.predict(many))


def test_a_policy_is_refused_where_it_does_not_fit_or_was_changed(
    tmp_path, make_grid, grid_supervisor
):
    run = _grid_run(make_grid, grid_supervisor)
    run.save(tmp_path / "policy")
    with pytest.raises(PolicyFileError, match="observation_space"):
        dartil.load_policy(tmp_path / "policy", env=gym.make("CartPole-v1"))
    path = tmp_path / "policy" / "learner.joblib"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(PolicyFileError, match=r"learner\.joblib does not match the checksum"):
        dartil.load_policy(tmp_path / "policy")
    card_path = tmp_path / "policy" / "card.json"
    card = json.loads(card_path.read_text())
    card_path.write_text(json.dumps({**card, "dartil": "0.0.1"}))
    with pytest.raises(PolicyFileError, match=r"written by dartil '0\.0\.1'"):
        dartil.load_policy(tmp_path / "policy")
    with pytest.raises(PolicyFileError, match="is missing"):
        dartil.load_policy(tmp_path / "nothing")


def test_a_callback_stops_the_run_and_sees_it_start_and_end(make_grid, grid_supervisor):
    seen = []

    class Watcher:
        def on_start(self, start):
            seen.append(("start", start))

        def __call__(self, record, times):
            seen.append(("iteration", record.iteration))
            return record.iteration < 1  # False after iteration 1: stop

        def on_end(self, history, stopped):
            seen.append(("end", len(history), stopped))

    run = dartil.train(
        make_grid,
        grid_supervisor,
        LinearSVC(),
        dartil.BehaviorCloning(),
        iterations=5,
        batch_size=2,
        eval_rollouts=2,
        callbacks=[Watcher()],
        progress=True,
    )
    assert run.stopped and len(run.history) == 2
    assert seen == [
        ("start", RunStart("BC", 6, 0)),
        ("iteration", 0),
        ("iteration", 1),
        ("end", 2, True),
    ]
    # A run to its end is not stopped; StopAtReward stops at its threshold.
    whole = _grid_run(make_grid, grid_supervisor)
    assert not whole.stopped and len(whole.history) == 3
    stop = StopAtReward(-1e9)  # any reward reaches it: one iteration
    early = _grid_run(make_grid, grid_supervisor, callbacks=[stop])
    assert early.stopped and len(early.history) == 1
    with pytest.raises(ValueError, match="metric must be a record field"):
        StopAtReward(1.0, metric="luck")


def test_evaluate_from_the_cli_on_the_grid_world_and_pendulum(tmp_path):
    from tests.forked_cli import DARTIL, run_cli

    def dartil_cli(*args):
        return run_cli([DARTIL, *args], cwd=tmp_path, timeout=300)

    trained = dartil_cli(
        "train", "--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2",
        "--save-learner", "grid",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    serial = dartil_cli(
        "evaluate", "grid", "--episodes", "4", "--supervisor", "tabular", "--render", "g.gif"
    )
    assert serial.returncode == 0, serial.stderr
    assert "over 4 episodes; normalised" in " ".join(serial.stdout.split())
    assert (tmp_path / "g.gif").stat().st_size > 0
    parallel = dartil_cli(
        "evaluate", "grid", "--episodes", "4", "--backend", "processes", "--workers", "2"
    )
    assert parallel.returncode == 0, parallel.stderr
    # The same episodes' returns on either backend.
    assert (
        serial.stdout.split("return ")[1].split()[0]
        == parallel.stdout.split("return ")[1].split()[0]
    )
    other = dartil_cli("evaluate", "grid", "--env", "CartPole-v1")
    assert other.returncode == 2 and "give the env it was trained on" in other.stderr
    from tests.test_cli import _pendulum  # (its supervisor module, written to tmp_path)

    pendulum = _pendulum(tmp_path, "--method", "bc", "--learner", "ridge", "--save-learner", "pend")
    assert pendulum.returncode == 0, pendulum.stderr
    evaluated = dartil_cli("evaluate", "pend", "--episodes", "3", "--supervisor", "pend:act")
    assert evaluated.returncode == 0, evaluated.stderr
    assert "Pendulum-v1: return" in evaluated.stdout


def test_the_figure_runner_keeps_each_cells_policy_where_asked(tmp_path):
    import dataclasses

    from dartil.experiments.runner import run_figure
    from dartil.experiments.specs import figure_spec

    spec = figure_spec("fig1", "quick")
    panel = dataclasses.replace(spec.panels[0], iterations=1, methods=spec.panels[0].methods[:2])
    spec = dataclasses.replace(spec, environments=1, panels=(panel,))
    run_figure(spec, tmp_path, keep_policies=True)
    kept = sorted(p.name for p in (tmp_path / "fig1" / "policies").iterdir())
    assert kept == ["p0-m00-e000", "p0-m01-e000"]
    policy = dartil.load_policy(tmp_path / "fig1" / "policies" / "p0-m01-e000")
    assert policy.card["method"] == "DAgger" and policy.card["last_record"]["iteration"] == 1
    run_figure(dataclasses.replace(spec, seed=1), tmp_path / "plain")
    assert not (tmp_path / "plain" / "fig1" / "policies").exists()
