"""Bad input, one row each: what is given, the error expected, and the words its message
must contain (the parameter or file it names, and the bad value)."""

from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.experiments.specs import MethodSpec, figure_spec

GRID = partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)


def _train(**changes):
    arguments = {
        "env": GRID,
        "supervisor": lambda observations, envs: np.zeros(len(envs), dtype=int),
        "learner": LinearSVC(),
        "method": dartil.BehaviorCloning(),
        "iterations": 1,
        "batch_size": 1,
        "eval_rollouts": 1,
        **changes,
    }
    return dartil.train(**arguments)


class _Box(gym.Env):
    horizon = 3
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), dtype=np.float32)
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, {}


class _RaisingSupervisor:
    def __init__(self):
        raise RuntimeError("no expert today")


def _compare(methods):
    """A comparison on the Box env that must refuse before its first run (``on_cell``
    counts the runs that ended)."""
    from dartil.experiments.compare import comparison
    from dartil.experiments.domains import Setting

    ended = []
    comparison(
        Setting(_Box, lambda o, e: np.zeros((len(e), 1))),
        1,
        methods,
        learner="ridge",
        iterations=1,
        batch_size=1,
        eval_rollouts=1,
        on_cell=lambda: ended.append(1),
    )
    raise AssertionError(f"the comparison ran ({len(ended)} runs) instead of refusing")


PYTHON_CASES = [
    (lambda: _train(iterations=0), ValueError, "iterations must be a positive integer, got 0"),
    (lambda: _train(batch_size=True), ValueError, "batch_size must be a positive integer"),
    (lambda: _train(seed=-1), ValueError, "seed must be a non-negative integer, got -1"),
    (lambda: _train(method="dart"), TypeError, "method must be a dartil method"),
    (lambda: _train(learner=object()), TypeError, "learner must be a scikit-learn style"),
    (lambda: _train(env=42), TypeError, "env must be a Gymnasium id or a zero-argument"),
    (lambda: _train(env=lambda: "env"), TypeError, "returned 'env', not a gymnasium.Env"),
    (lambda: _train(supervisor=42), TypeError, "supervisor must have an act"),
    (
        lambda: _train(supervisor=lambda o, e: np.full(len(e), 7)),
        ValueError,
        "supervisor returned action 7 for episode 0, outside the action space Discrete(5)",
    ),
    (
        lambda: _train(supervisor=lambda o, e: np.full(len(e), 0.5)),
        ValueError,
        "supervisor returned action 0.5",
    ),
    (
        lambda: dartil.train(
            _Box,
            lambda o, e: np.full((len(e), 1), 3.0),
            __import__("sklearn.linear_model", fromlist=["Ridge"]).Ridge(),
            dartil.BehaviorCloning(),
            iterations=1,
            batch_size=1,
        ),
        ValueError,
        r"outside the action space's bounds (component 0 must be in [-2, 2])",
    ),
    (
        lambda: _train(method=dartil.FixedNoise(covariance=0.1)),
        ValueError,
        "Fixed(Sigma=0.1 I) injects Gaussian noise, which needs a continuous action space",
    ),
    (lambda: dartil.FixedNoise(1.5), ValueError, "epsilon must be in [0, 1], got 1.5"),
    (lambda: dartil.FixedNoise(0.5, law="all"), ValueError, "law must be one of"),
    (lambda: dartil.DART(0.5, update="newton"), ValueError, "update must be one of"),
    (lambda: dartil.DART(0.5, grid=1), ValueError, "grid must have at least 2 points"),
    (lambda: dartil.DART(estimation_rollouts=0), ValueError, "estimation_rollouts must be"),
    (lambda: dartil.DART(0.5, isotropic=True), ValueError, "not both"),
    (lambda: dartil.DART(isotropic="false"), TypeError, "isotropic must be True or False"),
    (lambda: dartil.DART(grid=5), ValueError, "grid and grid_statistic apply to update='grid'"),
    (
        lambda: dartil.DART(grid_statistic="worst"),
        ValueError,
        "apply to update='grid' (the grid search), not to update='closed-form'",
    ),
    (
        lambda: dartil.DART(law="uniform").for_action_space(_Box().action_space),
        ValueError,
        "DART(uniform law) injects epsilon-greedy noise, which needs a discrete action space; "
        "the env's action space is Box(-2.0, 2.0, (1,), float32) (for continuous actions, give "
        "covariance0 or trace_budget (or nothing) instead of epsilon0 / law / update)",
    ),
    (
        lambda: _compare([dartil.BehaviorCloning(), dartil.FixedNoise(0.5)]),
        ValueError,
        "Fixed(eps=0.5) injects epsilon-greedy noise",
    ),
    (
        lambda: _compare([dartil.DAgger(), dartil.DAgger()]),
        ValueError,
        "share the name 'DAgger', by which the comparison groups its rows",
    ),
    (lambda: dartil.Mixture(2.0), ValueError, "beta must be in [0, 1], got 2.0"),
    (lambda: dartil.DART(epsilon0="0.5"), TypeError, "epsilon0 must be a number in [0, 1]"),
    (lambda: dartil.DART(epsilon0=True), TypeError, "epsilon0 must be a number in [0, 1]"),
    (lambda: dartil.FixedNoise("0.5"), TypeError, "epsilon must be a number in [0, 1]"),
    (lambda: dartil.DAgger(beta="0.5"), TypeError, "beta must be a number in [0, 1], got"),
    (
        lambda: _train(learner=__import__("sklearn.linear_model", fromlist=["Ridge"]).Ridge()),
        ValueError,
        "learner Ridge() is a regressor, but the env's action space Discrete(5) is discrete",
    ),
    (lambda: dartil.make_method("dagger2"), ValueError, "method must be one of"),
    (lambda: dartil.BackendConfig("threads"), ValueError, "backend must be one of"),
    (lambda: dartil.BackendConfig("processes", 0), ValueError, "workers must be a positive"),
    (lambda: dartil.BackendConfig("serial", address="auto"), ValueError, "address applies to"),
    (
        lambda: dartil.BackendConfig("serial", workers=3),
        ValueError,
        "(serial runs in this process), got workers=3",
    ),
    (lambda: MethodSpec("x", "fixed", {"eps": 0.1}), ValueError, "method 'x': method 'fixed'"),
    (lambda: figure_spec("lunar", protocol="authors"), ValueError, "applies to fig1, fig2"),
    (lambda: figure_spec("fig1", protocol="theirs"), ValueError, "protocol must be one of"),
    (lambda: dartil.GridWorld(size=1), ValueError, "size must be an integer >= 2, got 1"),
    (lambda: dartil.GridWorld(layout_seed=-1), ValueError, "layout_seed must be a non-negative"),
    (
        lambda: dartil.make_supervisor(_RaisingSupervisor, GRID),
        ValueError,
        "supervisor <class 'test_bad_inputs._RaisingSupervisor'> raised RuntimeError while it "
        "was made: no expert today",
    ),
    (
        lambda: dartil.TabularSupervisor.from_env(GRID(), gamma="nan"),
        ValueError,
        "gamma must be a number in (0, 1), got 'nan'",
    ),
    (
        lambda: dartil.TabularSupervisor.from_env(GRID(), tolerance=-1),
        ValueError,
        "tolerance must be a positive number or None, got -1",
    ),
    (
        lambda: dartil.TabularSupervisor.from_env(GRID(), gamm=0.5),
        TypeError,
        "got an env object and options {'gamm': 0.5}",
    ),
    (
        lambda: dartil.make_supervisor("tabular", GRID, nosuch=1),
        ValueError,
        "supervisor 'tabular': bad option in {'nosuch': 1}",
    ),
    (lambda: dartil.GridWorld(slip="x"), ValueError, "slip must be one of"),
    (lambda: dartil.GridWorld(slip_probability=1.5), ValueError, "slip_probability must be"),
]


@pytest.mark.parametrize(("make", "error", "words"), PYTHON_CASES)
def test_bad_python_input(make, error, words):
    with pytest.raises(error) as raised:
        make()
    assert words in str(raised.value)


CLI_CASES = [
    (["train", "--env", "Nope-v0"], "dartil: error: --env 'Nope-v0'"),
    (["render", "gridworld", "--out", "g.png"], "render writes a GIF or an mp4; give a file"),
    (
        ["teleop", "LunarLander-v3", "--keys", "lunar", "--out", "t.data"],
        "the lunar key map commands actions of Box(-1.0, 1.0, (2,), float32); the env's "
        "action space is Discrete(4)",
    ),
    (
        ["reproduce", "mine.json", "--protocol", "authors"],
        "--protocol applies to the named figures (fig1, ...), not to a spec file",
    ),
    (["reproduce", "fig2", "--dagger-beta-grid"], "--dagger-beta-grid applies to fig1"),
    (
        ["train", "--env", "CartPole-v1", "--supervisor", "planner"],
        "--supervisor planner acts on a DrivingEnv; the env is 'CartPole-v1' (CartPoleEnv)",
    ),
    (
        ["train", "--env", "CliffWalking-v1", "--method", "bc", "--iterations", "1"],
        "env 'CliffWalking-v1' has no horizon: give it a `horizon` attribute or make it with "
        "max_episode_steps (--env-arg max_episode_steps=T on the command line",
    ),
    (["train", "--batch-size", "0"], "argument --batch-size: expected a positive integer"),
    (["train", "--seed", "-3"], "argument --seed: expected a non-negative integer, got '-3'"),
    (
        ["train", "--method", "fixed", "--epsilon", "2"],
        "--epsilon: expected a number in [0, 1], got '2'",
    ),
    (["render", "driving", "--out", "/nonexistent/dir/x.gif"], "the directory '/nonexistent"),
    (["theory", "gridworld", "--layout-seed", "-1"], "argument --layout-seed: expected a non"),
    (["reproduce", "lunar", "--protocol", "authors"], "applies to fig1, fig2, fig4, fig5, mujoco"),
    (["reproduce", "nofile.json"], "spec file 'nofile.json' does not exist"),
    (["reproduce", "fig9"], "figure must be one of"),
    (["status", "nowhere"], "'nowhere' is not a figure run's directory (it has no spec.json)"),
    (["reproduce", "fig1", "--backend", "serial", "--address", "auto"], "--address auto applies"),
    (["train", "--chunks-per-worker", "2"], "--chunks-per-worker 2 applies to --backend"),
]


@pytest.mark.parametrize(("args", "words"), CLI_CASES)
def test_bad_command_line_input_gets_one_line(tmp_path, args, words):
    result = run_cli([DARTIL, *args], timeout=120, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert words in result.stderr
    assert "Traceback" not in result.stderr


def test_debug_shows_the_traceback(tmp_path):
    result = run_cli(
        [DARTIL, "--debug", "train", "--env", "Nope-v0"],
        timeout=120,
        cwd=tmp_path,
    )
    assert result.returncode != 0 and "Traceback" in result.stderr


#: Paths a command could not write (or read) at its end: refused before any work, naming
#: the option (run in a directory holding a file "afile" and a directory "adir").
PATH_CASES = [
    (["train", "--out", "nodir/x.csv"], "--out 'nodir/x.csv': the directory 'nodir' does not"),
    (["train", "--out", "adir"], "--out 'adir' is a directory; give a file name"),
    (["train", "--save-data", "afile/x.data"], "--save-data 'afile/x.data': 'afile' is not a"),
    (["train", "--out", "/proc/x.csv"], "--out '/proc/x.csv': cannot write in '/proc'"),
    (["train", "--checkpoint", "afile"], "--checkpoint 'afile' is a file, not a directory"),
    (["train", "--checkpoint", "/proc/ck"], "--checkpoint '/proc/ck': cannot write in '/proc'"),
    (["train", "--tensorboard", "afile"], "--tensorboard 'afile' is a file, not a directory"),
    (["train", "--initial-data", "adir"], "--initial-data 'adir' is not a file"),
    (["train", "--initial-data", "none.data"], "--initial-data 'none.data' does not exist"),
    (["compare", "--plot", "nodir/c.png"], "--plot 'nodir/c.png': the directory 'nodir' does"),
    (["reproduce", "fig1", "--out", "afile"], "--out 'afile' is a file, not a directory"),
    (["teleop", "driving", "--out", "adir"], "--out 'adir' is a directory; give a file name"),
    (["teleop", "driving", "--script", "adir"], "--script 'adir' is not a file"),
    (["theory", "gridworld", "--out", "nodir/t.png"], "--out 'nodir/t.png': the directory"),
    (["render", "driving", "--out", "adir"], "--out 'adir' is a directory; give a file name"),
]


@pytest.mark.parametrize(("args", "words"), PATH_CASES)
def test_a_bad_path_is_refused_before_any_work(tmp_path, monkeypatch, capsys, args, words):
    from dartil.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("")
    (tmp_path / "adir").mkdir()
    started = []
    commands = {name: lambda args, console: started.append(args) or 0 for name in _COMMAND_NAMES}
    monkeypatch.setattr("dartil.cli._COMMANDS", commands)
    assert main(args) == 2
    assert words in capsys.readouterr().err
    assert not started, "the command ran"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]


_COMMAND_NAMES = ("compare", "reproduce", "render", "status", "teleop", "theory", "train")


def _tiny_spec_dict() -> dict:
    from tests.test_robustness import tiny_spec

    return tiny_spec(2).to_dict()


#: A spec file's fields with bad values: refused with the file and the field named, and
#: nothing written (a corrected rerun must not find a run directory in its way).
SPEC_CASES = [
    ({"environments": 0}, "environments must be a positive integer, got 0"),
    ({"environments": "3"}, "environments must be a positive integer, got '3'"),
    ({"eval_rollouts": -1}, "eval_rollouts must be a positive integer, got -1"),
    ({"seed": "x"}, "seed must be a non-negative integer, got 'x'"),
    ({"seed": -5}, "seed must be a non-negative integer, got -5"),
    ({"panels": []}, "figure 'tiny' has no panels"),
    ({"name": "../../escape"}, "name must be a plain directory name"),
    ({"name": ""}, "name must be a plain directory name"),
    ({"panels": None}, "malformed figure spec"),
    ({"title": None}, "title must be a string, got None"),
    ({"count_extra_rollouts": "yes"}, "count_extra_rollouts must be true or false, got 'yes'"),
    ({"extra": [1]}, "extra must be an object (a dict), got [1]"),
    ({"secondary_metrics": "reward"}, "secondary_metrics must be a list of metrics"),
    (
        {"supervisor_options": {"nope": 1}},
        "supervisor_options ['nope']: the gridworld domain's supervisor takes value_iteration",
    ),
    (
        {"env_options": {"value_iteration": "authors"}},
        "env_options ['value_iteration']: options of the gridworld domain's supervisor, not of "
        "its env: move them to supervisor_options",
    ),
]


@pytest.mark.parametrize(("changes", "words"), SPEC_CASES)
def test_a_bad_spec_file_is_refused_and_leaves_nothing(tmp_path, capsys, changes, words):
    import json

    from dartil.cli import main

    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({**_tiny_spec_dict(), **changes}))
    assert main(["reproduce", str(spec_file), "--out", str(tmp_path / "runs")]) == 2
    error = capsys.readouterr().err
    assert f"spec file {str(spec_file)!r}: " in error and words in error
    assert not (tmp_path / "runs").exists()


def test_a_panel_without_methods_is_refused():
    spec = _tiny_spec_dict()
    spec["panels"][0]["methods"] = []
    from dartil.experiments.specs import FigureSpec

    with pytest.raises(ValueError, match=r"panel '.*' has no methods"):
        FigureSpec.from_dict(spec)


def test_a_cells_pattern_that_matches_nothing_writes_nothing(tmp_path):
    from dartil.experiments.runner import run_figure
    from dartil.experiments.specs import FigureSpec

    spec = FigureSpec.from_dict(_tiny_spec_dict())
    with pytest.raises(ValueError, match="cells pattern 'zzz' matches none"):
        run_figure(spec, tmp_path / "runs", cells=["zzz"])
    with pytest.raises(ValueError, match="cells must hold at least one pattern"):
        run_figure(spec, tmp_path / "runs", cells=[])
    assert not (tmp_path / "runs").exists()
    run_figure(spec, tmp_path / "runs", cells=["p0-m00-e000"])  # the corrected command
    assert (tmp_path / "runs" / "tiny" / "cells" / "p0-m00-e000.csv").exists()


#: Options that would be ignored: refused, naming them (in-process, before any run).
IGNORED_CASES = [
    (["train", "--method", "dart", "--beta", "0.5"], "--beta does not apply to method 'dart'"),
    (["train", "--method", "bc", "--epsilon", "0.2"], "--epsilon does not apply to method 'bc'"),
    (
        ["train", "--method", "dart", "--epsilon", "0.7", "--method-arg", "epsilon0=0.3"],
        "--epsilon and --method-arg epsilon0=... set the same parameter",
    ),
    (["train", "--backend", "serial", "--workers", "3"], "--workers 3 applies to --backend"),
    (["compare", "--methods", "bc,bc"], "--methods names a method twice: 'bc,bc'"),
    (["train", "--clip-supervisor"], "--clip-supervisor applies to continuous actions"),
    (["compare", "--supervisor-arg", "gama=0.5"], "supervisor_options ['gama']: the gridworld"),
    (
        ["train", "--method", "dart", "--method-arg", "isotropic=true"],
        "DART(Gaussian, isotropic) injects Gaussian noise, which needs a continuous action",
    ),
    (["train", "--wandb-dir", "wandb"], "--wandb-dir wandb applies with --wandb"),
    (
        ["compare", "--methods", "bc,dagger", "--estimation-rollouts", "3"],
        "--estimation-rollouts does not apply to methods bc, dagger",
    ),
    (["compare", "--trials", "2"], "--trials does not apply: the Grid World"),
    (
        ["compare", "--env", "CartPole-v1", "--layouts", "3", "--first-layout", "2"],
        "--layouts, --first-layout does not apply: only the Grid World",
    ),
    (
        ["compare", "--env-arg", "size=8", "--layouts", "3"],
        "--env dartil/GridWorld-v0 here runs --trials",
    ),
]


@pytest.mark.parametrize(("args", "words"), IGNORED_CASES)
def test_an_option_that_would_be_ignored_is_refused(tmp_path, monkeypatch, capsys, args, words):
    from dartil.cli import main

    monkeypatch.chdir(tmp_path)
    try:
        code = main([*args, "--iterations", "1", "--batch-size", "1"])
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    assert code == 2
    assert words in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_a_spec_file_records_its_scale_as_custom_whatever_its_name(tmp_path):
    """A spec file named like a figure ("fig1") is not fig1 at quick scale."""
    import json

    from dartil.cli import main

    spec_file = tmp_path / "mine.json"
    spec_file.write_text(json.dumps({**_tiny_spec_dict(), "name": "fig1"}))
    out = tmp_path / "runs"
    assert main(["reproduce", str(spec_file), "--out", str(out), "--cells", "p0-m00-e000"]) == 0
    assert json.loads((out / "fig1" / "meta.json").read_text())["scale"] == "custom"
