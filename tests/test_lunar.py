"""The torch MLP regressor, and LunarLander with Gymnasium's heuristic as the supervisor."""

import dataclasses
import json
import pickle

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from sklearn.base import clone
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.backends import BackendConfig

torch = pytest.importorskip("torch")
pytest.importorskip("Box2D")

from gymnasium.envs.box2d.lunar_lander import heuristic  # noqa: E402

from dartil.envs.lunar import HeuristicSupervisor, make_lunar  # noqa: E402
from dartil.experiments.specs import figure_spec  # noqa: E402
from dartil.learners import TorchMLPRegressor  # noqa: E402


def test_torch_mlp_fits_a_smooth_map_and_repeats():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (1000, 3)).astype(np.float32)
    y = np.stack([X[:, 0] - 2 * X[:, 1], np.sin(2 * X[:, 2])], axis=1)
    model = TorchMLPRegressor(epochs=30, random_state=0, device="cpu").fit(X, y)
    assert model.predict(X).shape == (1000, 2)
    assert np.mean((model.predict(X) - y) ** 2) < 0.01
    same = TorchMLPRegressor(epochs=30, random_state=0, device="cpu").fit(X, y)
    np.testing.assert_array_equal(model.predict(X), same.predict(X))
    # One output in, one out; predictions do not depend on the batch; clone and pickle.
    flat = TorchMLPRegressor(epochs=2, random_state=1).fit(X, y[:, 0])
    assert flat.predict(X).shape == (1000,)
    np.testing.assert_array_equal(flat.predict(X[:7]), flat.predict(X)[:7])
    assert clone(model).get_params() == model.get_params()
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(model)).predict(X), model.predict(X))
    with pytest.raises(ValueError, match="hidden_layer_sizes must be positive integers"):
        TorchMLPRegressor(hidden_layer_sizes=(0,)).fit(X, y)
    with pytest.raises(ValueError, match="epochs must be a positive integer"):
        TorchMLPRegressor(epochs=0).fit(X, y)
    with pytest.raises(ValueError, match="X has 2 features, the fit had 3"):
        model.predict(X[:, :2])


def test_the_supervisor_is_gymnasiums_heuristic():
    envs = [make_lunar() for _ in range(3)]
    observations = np.stack([env.reset(seed=s)[0] for s, env in enumerate(envs)])
    actions = HeuristicSupervisor().act(observations, envs)
    expected = np.stack(
        [heuristic(e.unwrapped, o) for e, o in zip(envs, observations, strict=True)]
    )
    np.testing.assert_allclose(actions, expected, rtol=1e-6)
    assert actions.shape == (3, 2)
    assert pickle.loads(pickle.dumps(HeuristicSupervisor())).act(observations, envs).shape == (
        3,
        2,
    )


def _tiny_lunar(run=2):
    spec = figure_spec("lunar", "quick")
    panel = dataclasses.replace(
        spec.panels[0], batch_size=1, iterations=2, learner_options={"epochs": 2}
    )
    return dataclasses.replace(spec, panels=(panel,), environments=run, eval_rollouts=2)


def test_dart_on_lunar_is_the_same_on_every_backend():
    def run(**kwargs):
        return dartil.train(
            make_lunar,
            HeuristicSupervisor(),
            TorchMLPRegressor(epochs=2),
            dartil.DART(estimation_rollouts=2),
            iterations=2,
            batch_size=2,
            eval_rollouts=2,
            **kwargs,
        )

    serial = run()
    assert serial.history == run(backend=BackendConfig("processes", 2)).history
    assert serial.supervisor_return > 200  # the heuristic lands
    assert serial.history[-1].noise_trace > 0


def test_lunar_experiment_cli_end_to_end(tmp_path):
    path = tmp_path / "lunar.json"
    path.write_text(json.dumps(_tiny_lunar().to_dict()))
    result = run_cli(
        [DARTIL, "reproduce", str(path), "--out", str(tmp_path), "--jobs", "2"],
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "success rate at the last iteration" in " ".join(result.stdout.split())
    table = pd.read_csv(tmp_path / "lunar" / "results.csv")
    assert set(table["method"]) == {
        "Supervised",
        "DAgger",
        "Fixed Sigma=0.1 I",
        "DART (Gaussian)",
    }
    assert table["success_rate"].between(0, 1).all()
    fixed = table[table["method"] == "Fixed Sigma=0.1 I"]
    assert np.allclose(fixed["noise_trace"], 0.2)  # 0.1 I in two dimensions
    dart = table[(table["method"] == "DART (Gaussian)") & (table["environment"] == 0)]
    assert list(dart["x"]) == [1, 2 + 2, 3 + 2]  # its 2 estimation rollouts count
    assert (tmp_path / "lunar" / "lunar.png").stat().st_size > 1000


def test_lunar_spec():
    spec = figure_spec("lunar", "paper")
    assert spec.domain == "lunar" and spec.metrics == ("reward", "success_rate")
    assert spec.environments == 20 and spec.panels[0].learner == "torch-mlp"
    box = gym.spaces.Box(-1.0, 1.0, (2,))
    methods = [m.build().for_action_space(box) for m in spec.panels[0].methods]
    names = ["BC", "DAgger", "Fixed(tr Sigma=0.2)", "DART(Gaussian, C=2)"]
    assert [m.name for m in methods] == names
    assert [m.behavior(1, None).noise_trace for m in methods] == [0.0, 0.0, 0.2, 0.0]


def test_some_episodes_of_a_lunar_batch_are_what_collecting_them_alone_gives():
    # Episodes that end at different times: the split keeps each one's steps in order.
    from dartil.methods import Behavior
    from dartil.noise import Gaussian
    from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds

    envs = [make_lunar() for _ in range(6)]
    space = envs[0].action_space
    behavior = Behavior(1.0, Gaussian(0.5))
    seeds = episode_seeds(3, 0, Purpose.ESTIMATE, 6)
    whole = collect(envs, HeuristicSupervisor(), RolloutRequest(seeds, behavior, 250, space))
    assert len(set(whole.lengths.tolist())) > 1
    chosen = [0, 2, 3]
    alone = collect(
        envs,
        HeuristicSupervisor(),
        RolloutRequest([seeds[i] for i in chosen], behavior, 250, space),
    )
    part = whole.episodes_of(chosen)
    for name in (
        "observations",
        "labels",
        "actions",
        "episodes",
        "steps",
        "rewards",
        "terminated",
        "truncated",
        "returns",
        "lengths",
        "final_observations",
    ):
        np.testing.assert_array_equal(getattr(part, name), getattr(alone, name), err_msg=name)


def test_gaussian_noise_from_the_cli(tmp_path):
    """`compare` and `train` on a continuous env: DART takes Gaussian noise by default
    (Sigma_0 = 0, then its estimate) and fixed noise its --method-arg covariance; the
    command line's eps-greedy default does not get in their way."""
    task = [
        "--env", "LunarLander-v3", "--env-arg", "continuous=True", "--supervisor", "heuristic",
        "--learner", "ridge", "--iterations", "2", "--batch-size", "1", "--eval-rollouts", "1",
    ]  # fmt: skip
    out = tmp_path / "compare.csv"
    args = ["--methods", "fixed,dart", "--method-arg", "covariance=0.1", "--trials", "1"]
    result = run_cli(
        [DARTIL, "compare", *task, *args, "--out", str(out)],
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "tr Sigma" in result.stdout  # the summary shows Gaussian noise, not eps
    table = pd.read_csv(out)
    fixed = table[table["method"] == "Fixed(Sigma=0.1 I)"]
    dart = table[table["method"] == "DART"]
    assert np.allclose(fixed["noise_trace"], 0.2)  # 0.1 I in two dimensions
    # Supervised demonstrations, then Sigma_0 = 0, then the estimate from that fit's rollouts
    assert list(dart["noise_trace"].iloc[:2]) == [0, 0] and dart["noise_trace"].iloc[2] > 0
    eps_greedy = run_cli([DARTIL, "train", *task, "--method", "fixed"], timeout=300)
    assert eps_greedy.returncode == 2
    assert "--method-arg covariance=" in eps_greedy.stderr


def test_the_heuristic_takes_a_subclass_of_lunarlander():
    """`--supervisor heuristic` checks its env's class, and a user's subclass passes."""
    from gymnasium.envs.box2d.lunar_lander import LunarLander

    import dartil

    class WindyLander(LunarLander):
        pass

    supervisor = dartil.make_supervisor(
        "heuristic", lambda: WindyLander(continuous=True, enable_wind=True)
    )
    assert isinstance(supervisor, HeuristicSupervisor)
    with pytest.raises(ValueError, match="--supervisor heuristic acts on a LunarLander"):
        dartil.make_supervisor("heuristic", lambda: gym.make("CartPole-v1"))
