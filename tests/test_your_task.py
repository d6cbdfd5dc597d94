"""Bring your own env, expert and learner: import strings, plugins, adapters (issue 18)."""

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.cli import main

PLUGINS = str(Path(__file__).parent / "plugins")
TINY = ["--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2"]


@pytest.fixture
def plugins_importable(monkeypatch):
    monkeypatch.syspath_prepend(PLUGINS)


def _dartil(*args, tmp_path):
    env = {**os.environ, "PYTHONPATH": PLUGINS}
    return run_cli([DARTIL, *args], timeout=300, cwd=tmp_path, env=env)


def test_cli_trains_dart_on_cartpole_with_a_controller_by_import_string(tmp_path):
    out = tmp_path / "history.csv"
    result = _dartil(
        "train", "--env", "CartPole-v1", "--supervisor", "dartil_test_plugin:balance",
        "--learner", "sklearn.linear_model:LogisticRegression", "--learner-arg", "max_iter=500",
        "--method", "dart", "--iterations", "2", "--batch-size", "3", "--eval-rollouts", "3",
        "--out", str(out), tmp_path=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "DART(eps0=0.5) on CartPole-v1" in result.stdout
    import pandas as pd

    history = pd.read_csv(out)
    assert list(history["demonstrations"]) == [1, 4, 7]
    assert history["epsilon"].iloc[-1] < 0.5  # DART's update moved eps


def test_cli_trains_on_driving_with_the_planner(tmp_path):
    pytest.importorskip("torch")
    result = _dartil(
        "train", "--env", "dartil/Driving-v0", "--env-arg", "image_size=24",
        "--env-arg", "pixels_per_meter=1.0", "--supervisor", "planner",
        "--supervisor-arg", "depth=2", "--supervisor-arg", "hold=4",
        "--learner", "cnn", "--learner-arg", "epochs=1", "--method", "dart", *TINY,
        tmp_path=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "on dartil/Driving-v0" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--supervisor", "nobody"], "supervisor 'nobody' is neither a built-in name"),
        (["--supervisor", "no_such_module:x"], "cannot import module 'no_such_module'"),
        (["--supervisor", "dartil:nothing"], "'dartil' has no attribute 'nothing'"),
        (["--env", "CartPole-v1"], "--supervisor tabular needs an env with an exact model"),
        (["--learner", "sklearn.tree:Nope"], "'sklearn.tree' has no attribute 'Nope'"),
        (["--learner", "svm"], "learner 'svm' is neither a built-in name"),
        (["--learner", "sklearn.tree:DecisionTreeClassifier", "--learner-arg", "max_dpth=2"],
         "bad option in {'max_dpth': 2}"),
        (["--method-arg", "foo=1"], "--method-arg 'foo': method 'dart' take"),
        (["--method", "bc", "--method-arg", "law=uniform"], "'bc' takes no parameters"),
        (["--plugin", "no_such_plugin"], "--plugin 'no_such_plugin': cannot import it"),
        (["--env", "dartil/Driving-v0", "--env-arg", "observation=state", "--supervisor",
          "planner", "--supervisor-arg", "depht=2"], "bad option in {'depht'"),
        (["--supervisor", "planner"], "--supervisor planner acts on a DrivingEnv; the env is "
         "'dartil/GridWorld-v0' (GridWorld)"),
    ],
)  # fmt: skip
def test_bad_strings_get_clear_errors(args, message, capsys):
    assert main(["train", *TINY, *args]) == 2
    assert message in capsys.readouterr().err


def test_a_plugin_registers_its_env_and_supervisor_together(plugins_importable, capsys):
    """The plugin's env has Dict observations: the learner sees them flattened."""
    code = main(
        ["train", "--plugin", "dartil_test_plugin", "--env", "dartil-test/DictCartPole-v0",
         "--supervisor", "dict-balance", "--learner", "logistic", *TINY]
    )  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert "on dartil-test/DictCartPole-v0" in capsys.readouterr().out


def test_dict_observations_are_flattened_for_the_learner_only(plugins_importable):
    import dartil_test_plugin as plugin

    seen = []

    def expert(observations, envs):
        seen.append(observations)
        return plugin.dict_balance(observations, envs)

    def run(make, supervisor):
        return dartil.train(
            make,
            supervisor,
            LogisticRegression(),
            dartil.DART(0.3, estimation_rollouts=2),
            iterations=1,
            batch_size=3,
            eval_rollouts=3,
        )

    structured = run(lambda: plugin.DictCartPole(gym.make("CartPole-v1")), expert)
    flat = run(lambda: gym.make("CartPole-v1"), plugin.balance)
    assert isinstance(seen[0], dict) and set(seen[0]) == {"cart", "pole"}
    assert seen[0]["pole"].ndim == 2 and seen[0]["pole"].shape[1] == 2  # batched
    assert structured.data.observations.shape[1:] == (4,)  # flattened, cart then pole
    np.testing.assert_array_equal(structured.data.observations, flat.data.observations)
    assert structured.history == flat.history


def test_stable_baselines3_policy_as_the_supervisor(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    model = sb3.PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    model.save(tmp_path / "ppo-cartpole.zip")
    supervisor = dartil.SB3Supervisor.load(str(tmp_path / "ppo-cartpole.zip"), "PPO")
    observations = np.random.default_rng(0).normal(size=(6, 4)).astype(np.float32)
    expected, _ = model.predict(observations, deterministic=True)
    np.testing.assert_array_equal(supervisor.act(observations, [None] * 6), expected)
    run = dartil.train(
        lambda: gym.make("CartPole-v1"),
        supervisor,
        LogisticRegression(),
        dartil.DAgger(),
        iterations=1,
        batch_size=2,
        eval_rollouts=2,
    )
    data = run.data
    again, _ = model.predict(np.asarray(data.observations), deterministic=True)
    np.testing.assert_array_equal(data.labels, again)  # every label is the policy's
    with pytest.raises(FileNotFoundError, match="no stable-baselines3 model file"):
        dartil.SB3Supervisor.load(str(tmp_path / "missing.zip"))
    with pytest.raises(ValueError, match="has no algorithm 'PPX'"):
        dartil.SB3Supervisor.load(str(tmp_path / "ppo-cartpole.zip"), "PPX")


def test_learners_and_supervisors_by_name_or_import_string(make_grid):
    from dartil.learners import make_learner

    tree = make_learner("sklearn.tree:DecisionTreeClassifier", max_depth=3)
    assert type(tree).__name__ == "DecisionTreeClassifier" and tree.max_depth == 3
    assert make_learner("tree").max_depth == 4
    supervisor = dartil.make_supervisor("tabular", make_grid)
    assert isinstance(supervisor, dartil.TabularSupervisor)
    with pytest.raises(ValueError, match="need a class to make"):
        dartil.make_supervisor(supervisor, make_grid, gamma=0.5)
    dartil.register_supervisor("grid-test", lambda make_env: supervisor)
    try:
        assert dartil.make_supervisor("grid-test", make_grid) is supervisor
    finally:
        dartil.supervisors.SUPERVISORS.pop("grid-test")
    with pytest.raises(ValueError, match="without ':'"):
        dartil.register_supervisor("a:b", lambda make_env: supervisor)


def test_cli_compares_methods_on_any_env_and_plots(tmp_path):
    result = _dartil(
        "compare", "--env", "CartPole-v1", "--supervisor", "dartil_test_plugin:balance",
        "--learner", "logistic", "--methods", "dagger,dart", "--trials", "2", *TINY,
        "--out", str(tmp_path / "compare.csv"), "--plot", str(tmp_path / "compare.png"),
        tmp_path=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "CartPole-v1, 2 trials" in result.stdout
    import pandas as pd

    table = pd.read_csv(tmp_path / "compare.csv")
    assert sorted(table["trial"].unique()) == [0, 1]
    assert list(dict.fromkeys(table["method"])) == ["DAgger", "DART(eps0=0.5)"]
    assert (tmp_path / "compare.png").stat().st_size > 1000


def test_method_args_win_over_the_flags_and_reach_every_method_that_takes_them(tmp_path):
    out = tmp_path / "history.csv"
    assert main(["train", *TINY, "--method-arg", "epsilon0=0.3", "--out", str(out)]) == 0
    import pandas as pd

    assert pd.read_csv(out)["epsilon"].iloc[0] == 0.3
    table = tmp_path / "compare.csv"
    args = ["compare", "--layouts", "1", *TINY, "--methods", "bc,fixed,dart"]
    assert main([*args, "--method-arg", "law=uniform", "--out", str(table)]) == 0
    frame = pd.read_csv(table)
    uniform = frame[frame["method"] != "BC"]
    np.testing.assert_allclose(uniform["deviation_rate"], uniform["epsilon"] * 4 / 5)


def test_the_cli_imports_from_the_current_directory_and_module_colon_env_ids(tmp_path):
    """A user's module beside them is found without PYTHONPATH, as `python -m` finds it,
    for --supervisor and for Gymnasium's `module:EnvId` form of --env."""
    source = Path(PLUGINS, "dartil_test_plugin.py").read_text()
    (tmp_path / "my_cartpole.py").write_text(source)
    result = run_cli(
        [DARTIL, "train", "--env", "my_cartpole:dartil-test/DictCartPole-v0",
         "--supervisor", "my_cartpole:dict_balance", "--learner", "logistic", "--method",
         "dagger", *TINY], timeout=300, cwd=tmp_path,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "DAgger on my_cartpole:dartil-test/DictCartPole-v0" in result.stdout
    missing = run_cli(
        [DARTIL, "train", "--env", "no_such_module:Env-v0"],
        timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert missing.returncode == 2
    assert "--env 'no_such_module:Env-v0': 'no_such_module': cannot import it" in missing.stderr


def test_a_failed_train_keeps_its_finished_iterations(tmp_path):
    """A supervisor that raises in iteration 2 of 3: the CLI's one-line error, and the
    history of iterations 0 and 1 in --out, the same as the run without the failure."""
    (tmp_path / "flaky.py").write_text(
        "import numpy as np\n"
        "from dartil_test_plugin import balance\n"
        "class Flaky:\n"
        "    calls = 0\n"
        "    def act(self, observations, envs):\n"
        "        Flaky.calls += 1\n"
        "        if Flaky.calls > 1600:\n"
        "            raise RuntimeError('the expert hung up')\n"
        "        return balance(observations, envs)\n"
    )
    task = ["--env", "CartPole-v1", "--learner", "logistic", "--method", "dagger",
            "--iterations", "3", "--batch-size", "1", "--eval-rollouts", "1"]  # fmt: skip
    failed = _dartil(
        "train", *task, "--supervisor", "flaky:Flaky", "--out", "failed.csv", tmp_path=tmp_path
    )
    assert failed.returncode == 2
    assert "the expert hung up" in failed.stderr
    assert "iterations were finished; their table is in failed.csv" in failed.stderr
    whole = _dartil(
        "train", *task, "--supervisor", "dartil_test_plugin:balance", "--out", "whole.csv",
        tmp_path=tmp_path,
    )  # fmt: skip
    assert whole.returncode == 0, whole.stderr
    import pandas as pd

    kept, full = (pd.read_csv(tmp_path / name) for name in ("failed.csv", "whole.csv"))
    assert 1 <= len(kept) < len(full)
    drop = ["seconds", "fit_seconds", "collect_seconds"]
    pd.testing.assert_frame_equal(
        kept.drop(columns=drop, errors="ignore"),
        full.head(len(kept)).drop(columns=drop, errors="ignore"),
    )


def test_a_failed_compare_keeps_its_finished_runs(tmp_path):
    """The supervisor fails in the second method's run: the first run's rows are in --out,
    the same as that run's rows in a comparison that does not fail."""
    (tmp_path / "flaky.py").write_text(
        "from dartil_test_plugin import balance\n"
        "class Flaky:\n"
        "    calls = 0\n"
        "    def act(self, observations, envs):\n"
        "        Flaky.calls += 1\n"
        "        if Flaky.calls > 2500:\n"
        "            raise RuntimeError('the expert hung up')\n"
        "        return balance(observations, envs)\n"
    )
    task = ["compare", "--env", "CartPole-v1", "--learner", "logistic", "--methods",
            "bc,dagger", "--trials", "1", "--iterations", "1", "--batch-size", "1",
            "--eval-rollouts", "1"]  # fmt: skip
    failed = _dartil(*task, "--supervisor", "flaky:Flaky", "--out", "failed.csv", tmp_path=tmp_path)
    assert failed.returncode == 2, failed.stderr
    assert "1 of 2 runs were finished; their table is in failed.csv" in failed.stderr
    whole = _dartil(
        *task, "--supervisor", "dartil_test_plugin:balance", "--out", "whole.csv",
        tmp_path=tmp_path,
    )  # fmt: skip
    assert whole.returncode == 0, whole.stderr
    import pandas as pd

    kept, full = (pd.read_csv(tmp_path / name) for name in ("failed.csv", "whole.csv"))
    drop = ["seconds", "fit_seconds", "collect_seconds"]
    pd.testing.assert_frame_equal(
        kept.drop(columns=drop, errors="ignore"),
        full[full["method"] == "BC"].drop(columns=drop, errors="ignore"),
    )


def test_a_stateful_supervisor_class_from_the_cli_is_made_with_its_args_in_each_worker(
    tmp_path,
):
    """``--supervisor module:Class --supervisor-arg k=v``: the class is made with its
    options and told each episode's start (``episode_start``) wherever the episode runs,
    so 2 worker processes give serial's history; a wrong reset would show, since the
    start depends on the episode."""
    import pandas as pd

    task = ["train", "--env", "CartPole-v1", "--supervisor", "dartil_test_plugin:Hysteresis",
            "--supervisor-arg", "margin=0.05", "--learner", "logistic", "--method", "dart",
            "--iterations", "2", "--batch-size", "4", "--eval-rollouts", "2"]  # fmt: skip
    serial = _dartil(*task, "--out", "serial.csv", tmp_path=tmp_path)
    assert serial.returncode == 0, serial.stderr
    parallel = _dartil(
        *task, "--backend", "processes", "--workers", "2", "--out", "p.csv", tmp_path=tmp_path
    )
    assert parallel.returncode == 0, parallel.stderr
    drop = ["seconds", "fit_seconds", "collect_seconds"]
    first, second = (pd.read_csv(tmp_path / n).drop(columns=drop, errors="ignore")
                     for n in ("serial.csv", "p.csv"))  # fmt: skip
    pd.testing.assert_frame_equal(first, second)
    other = _dartil(*task[:6], "margin=0.5", *task[7:], "--out", "o.csv", tmp_path=tmp_path)
    assert other.returncode == 0, other.stderr
    assert not pd.read_csv(tmp_path / "o.csv").drop(columns=drop, errors="ignore").equals(first)


def test_clip_supervisor_from_the_cli(tmp_path):
    """A supervisor's torque of 5 on Pendulum's [-2, 2]: refused, naming the bound; with
    --clip-supervisor the labels are the clipped 2."""
    task = ["train", "--env", "Pendulum-v1", "--supervisor", "dartil_test_plugin:push_hard",
            "--learner", "ridge", "--method", "bc", *TINY]  # fmt: skip
    refused = _dartil(*task, tmp_path=tmp_path)
    assert refused.returncode == 2 and "outside" in refused.stderr and "[-2, 2]" in refused.stderr
    assert "--clip-supervisor" in refused.stderr  # (the error says what to pass)
    clipped = _dartil(*task, "--clip-supervisor", "--save-data", "d.npz", tmp_path=tmp_path)
    assert clipped.returncode == 0, clipped.stderr
    assert np.all(dartil.Dataset.load(tmp_path / "d.npz").labels == 2.0)


def test_compare_starts_at_first_layout(tmp_path):
    result = _dartil(
        "compare", "--methods", "bc", "--layouts", "2", "--first-layout", "3", *TINY,
        "--out", "c.csv", tmp_path=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    import pandas as pd

    assert sorted(set(pd.read_csv(tmp_path / "c.csv")["layout"])) == [3, 4]


def test_train_refuses_an_expert_of_another_env_before_any_work():
    """In Python, as on the command line: the Hopper expert on Walker2d is one line naming
    both spaces, raised before the first rollout (not a RolloutError at step 0)."""
    pytest.importorskip("mujoco")
    from sklearn.linear_model import Ridge

    from dartil.experts import load_expert
    from dartil.policy.expert import ExpertCardError

    with pytest.raises(
        ExpertCardError, match=r"trained on Hopper-v5 .*this env has observations \(17,\)"
    ):
        dartil.train("Walker2d-v5", load_expert("Hopper-v5"), Ridge(), dartil.BehaviorCloning(),
                     iterations=1, batch_size=1)  # fmt: skip
