"""End-to-end runs of the real ``dartil`` console script with tiny budgets."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from tests.forked_cli import DARTIL, run_cli

TINY = ["--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2"]


def _dartil(*args, cwd=None):
    return run_cli([DARTIL, *args], cwd=cwd, timeout=300)


def test_train_prints_its_history(tmp_path):
    out = tmp_path / "history.csv"
    result = _dartil(
        "train", "--method", "dart", "--env-arg", "layout_seed=2", *TINY, "--out", str(out)
    )
    assert result.returncode == 0, result.stderr
    assert "DART(eps0=0.5)" in result.stdout and "supervisor's expected return" in result.stdout
    history = pd.read_csv(out)
    assert list(history["iteration"]) == [0, 1]
    assert list(history["demonstrations"]) == [1, 3]


def test_train_on_processes_takes_chunks_per_worker_and_gives_the_serial_history(tmp_path):
    """The flag reaches the backend, and the run's history is serial's. (These Grid-World
    calls are too short for Pace to cut them: the cut itself is tested in
    test_backends.test_chunked_collection_gives_the_serial_result.)"""
    base = ["train", "--method", "dart", "--env-arg", "layout_seed=2", *TINY]
    serial = _dartil(*base, "--out", str(tmp_path / "serial.csv"))
    chunked = _dartil(
        *base, "--backend", "processes", "--workers", "2", "--chunks-per-worker", "4",
        "--out", str(tmp_path / "chunked.csv"),
    )  # fmt: skip
    assert serial.returncode == 0 and chunked.returncode == 0, chunked.stderr
    from dartil.cli import _backend, build_parser

    parsed = build_parser().parse_args([*base[:1], "--backend", "ray", "--chunks-per-worker", "3"])
    assert _backend(parsed).chunks_per_worker == 3  # the flag reaches the BackendConfig
    drop = ["seconds", "fit_seconds", "collect_seconds"]  # (wall times)
    first, second = (pd.read_csv(tmp_path / f"{n}.csv") for n in ("serial", "chunked"))
    pd.testing.assert_frame_equal(
        first.drop(columns=drop, errors="ignore"), second.drop(columns=drop, errors="ignore")
    )


def test_train_checkpoint_goes_on_and_refuses_another_run(tmp_path):
    base = ["train", "--env-arg", "layout_seed=2", *TINY, "--checkpoint", str(tmp_path / "ck")]
    first = _dartil(*base, "--out", str(tmp_path / "a.csv"))
    assert first.returncode == 0, first.stderr
    record = (tmp_path / "ck" / "checkpoint.json").read_text()
    assert '"iteration": 1' in record
    again = _dartil(*base, "--out", str(tmp_path / "b.csv"))  # finished: read back, the same
    assert again.returncode == 0, again.stderr
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv"))
    other = _dartil(*base, "--seed", "3")
    assert other.returncode == 2
    assert "holds the checkpoint of another run" in other.stdout + other.stderr
    # While another process runs with it: refused, naming it, before any tracker opens.
    import os

    from dartil.files import FileLock

    with FileLock(tmp_path / "ck" / "lock") as running:
        assert running.acquire()
        busy = _dartil(*base, "--tensorboard", str(tmp_path / "tb"))
    assert busy.returncode == 2
    assert f"is in use by another run (pid {os.getpid()} on" in busy.stderr
    assert not (tmp_path / "tb").exists()


def test_compare_prints_a_table_and_writes_csv(tmp_path):
    out = tmp_path / "compare.csv"
    result = _dartil("compare", "--layouts", "1", *TINY, "--out", str(out))
    assert result.returncode == 0, result.stderr
    for name in ("BC", "DAgger", "50/50", "Fixed(eps=0.5)", "DART(eps0=0.5)"):
        assert name in result.stdout
    table = pd.read_csv(out)
    assert len(table) == 5 * 2  # five methods, iterations 0 and 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["train", "--method", "fixed", "--epsilon", "2"],
            "--epsilon: expected a number in [0, 1]",
        ),
        (["train", "--method", "dagger", "--beta", "1.5"], "--beta: expected a number in [0, 1]"),
        (["train", "--batch-size", "0"], "expected a positive integer, got '0'"),
        (["train", "--chunks-per-worker", "0"], "--chunks-per-worker: expected a positive"),
        (["train", "--env-arg", "layout_seed"], "argument --env-arg: expected KEY=VALUE"),
        (["train", "--learner-arg", "C"], "argument --learner-arg: expected KEY=VALUE"),
        (["train", "--learner", "nope"], "learner 'nope' is neither a built-in name"),
    ],
)
def test_bad_arguments_get_a_clear_error(args, message):
    result = _dartil(*args, *TINY)
    assert result.returncode == 2
    assert message in result.stdout + result.stderr


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["train", "--epsilon", "2"], "train: argument --epsilon: expected a number in [0, 1]"),
        (["train", "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
        (["expert", "train"], "expert train: the following arguments are required: env"),
    ],
)
def test_an_argparse_error_is_one_line_in_dartils_style(capsys, args, words):
    """argparse's own errors, the sub-commands' too: one line, no usage block, exit 2."""
    from dartil.cli import main

    with pytest.raises(SystemExit) as exited:
        main(args)
    assert exited.value.code == 2
    shown = capsys.readouterr()
    (line,) = shown.err.splitlines()
    assert line.startswith("dartil: error: ") and words in line, line
    assert shown.out == ""


def test_train_help_names_the_methods_and_the_default_of_method(capsys):
    from dartil.cli import main
    from dartil.methods import METHODS

    with pytest.raises(SystemExit) as exited:
        main(["train", "--help"])
    assert exited.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # (argparse wraps at the terminal's width)
    assert text.startswith("usage: dartil train")
    described = text.split(" the method ")[1].split(" --")[0]
    assert described.startswith("(default: dart)"), described
    assert all(f"{name} (" in described for name in METHODS), described


def test_version_and_help():
    import dartil

    assert _dartil("--version").stdout.strip() == f"dartil {dartil.__version__}"
    bare = _dartil()  # no command: the help, and exit code 2
    assert bare.returncode == 2 and bare.stdout.startswith("usage: dartil")
    for command in ("train", "compare", "reproduce", "status", "teleop"):
        assert command in bare.stdout


@pytest.mark.slow
def test_demo_comparison_separates_the_methods(tmp_path):
    """`make demo`'s default comparison: DAgger and the noise methods beat plain BC."""
    out = tmp_path / "compare.csv"
    result = _dartil("compare", "--out", str(out))
    assert result.returncode == 0, result.stderr
    table = pd.read_csv(out)
    last = table[table["iteration"] == table["iteration"].max()]
    means = last.groupby("method")["normalized_reward"].mean()
    assert means["DAgger"] > means["BC"] + 0.2
    assert means["Fixed(eps=0.5)"] > means["BC"]


#: The real CLI, stopped by a SIGINT to itself right after iteration 2's record.
_INTERRUPTED_AFTER_ITERATION_2 = """
import os, signal, sys
from dartil.cli import main
loop = sys.modules["dartil.train"]  # (the module: dartil.train is also the function)
train = loop.train
def interrupted(*args, callbacks=(), **kwargs):
    def stop(record, times):
        if record.iteration == 2:
            os.kill(os.getpid(), signal.SIGINT)
    return train(*args, callbacks=[*callbacks, stop], **kwargs)
loop.train = interrupted
sys.exit(main(sys.argv[1:]))
"""


def _interrupted_after_iteration_2(command: list, cwd):
    """The dartil ``command``, in ``cwd``, with a SIGINT once its iteration 2 is done."""
    return subprocess.run(
        [sys.executable, "-c", _INTERRUPTED_AFTER_ITERATION_2, *command],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_an_interrupted_train_keeps_the_finished_iterations_history_and_data(tmp_path):
    """Without --checkpoint too: --out gets the finished iterations' rows, --save-data
    the episodes collected so far (iterations 0-2), each as the whole run has it."""
    from dartil.data import Dataset

    base = ["train", "--method", "dart", "--iterations", "5", "--batch-size", "2"]
    whole = _dartil(*base, "--out", "whole.csv", "--save-data", "whole.npz", cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    stopped = _interrupted_after_iteration_2(
        [*base, "--out", "part.csv", "--save-data", "part.npz"], tmp_path
    )
    assert stopped.returncode == 130, stopped.stderr
    lines = stopped.stderr.strip().splitlines()
    assert lines[-1] == "dartil: interrupted by SIGINT"
    assert lines[-2].startswith("dartil: 3 of 6 iterations were finished; their table is in")
    assert "--checkpoint DIR" in lines[-2]
    assert lines[-3].startswith("dartil: the dataset collected so far (")
    assert lines[-3].endswith("is in part.npz")
    part, expected = pd.read_csv(tmp_path / "part.csv"), pd.read_csv(tmp_path / "whole.csv")
    pd.testing.assert_frame_equal(part, expected.iloc[:3])
    kept, full = (Dataset.load(tmp_path / name) for name in ("part.npz", "whole.npz"))
    assert set(kept.iterations) == {0, 1, 2}
    first = full.iterations <= 2
    assert len(kept) == int(first.sum()) < len(full)
    np.testing.assert_array_equal(kept.observations, np.asarray(full.observations)[first])
    np.testing.assert_array_equal(kept.labels, full.labels[first])


def test_a_stopped_rerun_keeps_the_whole_table_and_says_how_to_go_on(tmp_path):
    """A rerun stopped partway does not replace an earlier run's whole --out table: its
    part goes beside it; with --checkpoint, the same command then goes on to the end."""
    base = ["train", "--method", "dart", "--iterations", "5", "--batch-size", "2"]
    assert _dartil(*base, "--out", "whole.csv", cwd=tmp_path).returncode == 0
    before = (tmp_path / "whole.csv").read_text()
    command = [*base, "--out", "whole.csv", "--checkpoint", "ck", "--overwrite"]
    stopped = _interrupted_after_iteration_2(command, tmp_path)
    assert stopped.returncode == 130, stopped.stderr
    assert (tmp_path / "whole.csv").read_text() == before
    assert (
        "3 of 6 iterations were finished; their table is in whole.partial.csv; the same "
        "command goes on from the state in ck"
    ) in stopped.stderr
    part, whole = pd.read_csv(tmp_path / "whole.partial.csv"), pd.read_csv(tmp_path / "whole.csv")
    pd.testing.assert_frame_equal(part, whole.iloc[:3])
    resumed = _dartil(*command, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert (tmp_path / "whole.csv").read_text() == before


def test_a_second_run_does_not_replace_the_first_runs_outputs(tmp_path):
    """--out, --save-data and --save-learner that exist are refused in one line naming
    the flag, before any work, and left as they were; --overwrite replaces them, and a
    run resumed from its --checkpoint writes them again."""
    outputs = ["--out", "h.csv", "--save-data", "d.npz", "--save-learner", "p"]
    assert _dartil("train", *TINY, *outputs, cwd=tmp_path).returncode == 0
    kept = {name: (tmp_path / name).stat().st_mtime_ns for name in ("h.csv", "d.npz")}
    for flag, value in zip(outputs[::2], outputs[1::2], strict=True):
        again = _dartil("train", *TINY, "--seed", "1", flag, value, cwd=tmp_path)
        assert again.returncode == 2
        assert f"{flag} {value} exists" in again.stderr and "--overwrite" in again.stderr
        assert again.stderr.count("\n") == 1
    assert kept == {name: (tmp_path / name).stat().st_mtime_ns for name in kept}
    replaced = _dartil("train", *TINY, "--seed", "1", *outputs, "--overwrite", cwd=tmp_path)
    assert replaced.returncode == 0, replaced.stderr
    assert kept["h.csv"] != (tmp_path / "h.csv").stat().st_mtime_ns
    checkpointed = [*TINY, "--out", "c.csv", "--checkpoint", "ck"]
    assert _dartil("train", *checkpointed, cwd=tmp_path).returncode == 0
    assert _dartil("train", *checkpointed, cwd=tmp_path).returncode == 0  # resumed


@pytest.mark.parametrize("flag", ["--checkpoint", "--out", "--save-data"])
def test_an_empty_path_is_refused(flag):
    result = _dartil("train", *TINY, flag, "")
    assert result.returncode == 2
    assert f"{flag} is empty; give a" in result.stderr


def test_a_warning_is_one_line_naming_dartil(tmp_path):
    checkpoint = tmp_path / "ck"
    checkpoint.mkdir()
    (checkpoint / "checkpoint.json").write_text("garbage")
    result = _dartil("train", *TINY, "--checkpoint", str(checkpoint))
    assert result.returncode == 0, result.stderr
    # (beside the lines of a piped run's iterations)
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("dartil:")]
    assert line.startswith(f"dartil: warning: the checkpoint in {checkpoint} is unsound")


def test_out_writes_through_a_link_and_to_a_device(tmp_path):
    target, link = tmp_path / "target.csv", tmp_path / "link.csv"
    link.symlink_to(target)
    through = _dartil("train", *TINY, "--out", str(link))
    assert through.returncode == 0, through.stderr
    assert link.is_symlink() and list(pd.read_csv(target)["iteration"]) == [0, 1]
    shown = _dartil("train", *TINY, "--out", "/dev/stdout")
    assert shown.returncode == 0, shown.stderr
    assert "iteration,demonstrations" in shown.stdout


def test_method_flags_reach_the_method_and_leave_its_defaults_alone():
    from dartil.cli import _method, build_parser
    from dartil.methods import DART, DAgger

    def method(*flags, discrete=True):
        return _method(build_parser().parse_args(["train", *flags]), discrete=discrete)

    assert method("--method", "dart") == DART(0.5)  # --epsilon's default, on discrete actions
    assert method("--method", "dart", discrete=False) == DART()  # Gaussian: DART's own
    three = DART(0.5, estimation_rollouts=3)
    assert method("--method", "dart", "--estimation-rollouts", "3") == three
    assert method("--method", "dart", "--epsilon", "0.2").epsilon0 == 0.2
    assert method("--method", "dagger", "--beta", "0.3") == DAgger(beta=0.3)
    assert method("--method", "fixed").epsilon == 0.5
    covariance = method("--method", "fixed", "--method-arg", "covariance=0.1", discrete=False)
    assert covariance.epsilon is None and covariance.name == "Fixed(Sigma=0.1 I)"


def test_key_value_options_read_words_as_a_shell_user_writes_them():
    from dartil.cli import build_parser

    parsed = build_parser().parse_args(
        ["train", "--env-arg", "continuous=false", "--env-arg", "a=True", "--env-arg", "b=none",
         "--env-arg", "c=0.5", "--env-arg", "d=[1, 2]", "--env-arg", "e=falsy"]
    )  # fmt: skip
    assert dict(parsed.env_arg) == {
        "continuous": False, "a": True, "b": None, "c": 0.5, "d": [1, 2], "e": "falsy"
    }  # fmt: skip


def test_the_summary_says_when_a_run_has_no_normalized_reward():
    import warnings

    from dartil.experiments.compare import summarise

    frame = pd.DataFrame(
        {
            "method": ["A"] * 3 + ["B"] * 3,
            "trial": [0, 1, 2] * 2,
            "iteration": [1] * 6,
            "demonstrations": [2] * 6,
            "extra_rollouts": [0] * 6,
            "normalized_reward": [0.2, 0.4, float("nan"), 0.1, 0.2, 0.6],
            "surrogate_loss_rate": [0.1] * 6,
            "epsilon": [0.0] * 6,
        }
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = summarise(frame)
    assert "1 of 6 runs have no normalised reward" in str(caught[0].message)
    assert list(summary["runs"]) == [2, 3]
    assert summary.loc["A", "normalized_reward"] == pytest.approx(0.3)
    assert summary.loc["A", "sem"] == pytest.approx(0.1)  # std 0.1414 / sqrt(2), both defined


def test_the_learner_help_sorts_every_built_in_learner_by_its_action_space():
    from sklearn.base import is_regressor

    from dartil.cli import build_parser
    from dartil.learners import LEARNERS, make_learner

    text = " ".join(
        build_parser()._subparsers._group_actions[0].choices["train"].format_help().split()
    )
    discrete = text.split("discrete actions: ")[1].split(";")[0].split(", ")
    continuous = text.split("continuous: ")[1].split(")")[0].split(", ")
    assert sorted(discrete + continuous) == sorted(LEARNERS)
    assert not any(is_regressor(make_learner(name)) for name in discrete)
    assert all(is_regressor(make_learner(name)) for name in continuous)


def test_printed_counts_are_whole_numbers_and_the_rest_three_decimals():
    from dartil.cli import _formatted

    assert _formatted(pd.Series([201.0, 101.0], name="demonstrations")) == ["201", "101"]
    assert _formatted(pd.Series([201.5, 101.0], name="x")) == ["201.500", "101.000"]
    assert _formatted(pd.Series([1.0, 0.0], name="mean")) == ["1.000", "0.000"]
    assert _formatted(pd.Series([3, 4], name="trials")) == ["3", "4"]


def test_train_keeps_its_aggregate_on_disk_with_data_dir(tmp_path):
    """--data-dir: the aggregate's observations in files there, the same history."""
    memory = _dartil("train", *TINY, "--out", "memory.csv", cwd=tmp_path)
    disk = _dartil(
        "train", *TINY, "--data-dir", "frames", "--checkpoint", "ck", "--out", "disk.csv",
        cwd=tmp_path,
    )  # fmt: skip
    assert memory.returncode == 0 and disk.returncode == 0, disk.stderr
    assert (tmp_path / "memory.csv").read_text() == (tmp_path / "disk.csv").read_text()
    assert list((tmp_path / "frames").glob("observations-*.npy"))
    record = json.loads((tmp_path / "ck" / "checkpoint.json").read_text())
    assert record["frames"] and record["data_dir"] == str((tmp_path / "frames").resolve())


def test_an_interrupted_compare_goes_on_from_its_checkpoint(tmp_path):
    """compare --checkpoint: each run's state in DIR/<layout>/<method>; the same command
    after a Ctrl-C reads the finished runs back, goes on inside the stopped one, and
    ends with the uninterrupted comparison's table."""
    base = ["compare", "--layouts", "2", "--methods", "bc,dagger", "--iterations", "3"]
    base += ["--batch-size", "2", "--eval-rollouts", "2"]
    assert _dartil(*base, "--out", "whole.csv", cwd=tmp_path).returncode == 0
    command = [*base, "--checkpoint", "ck", "--out", "part.csv"]
    stopped = _interrupted_after_iteration_2(command, tmp_path)
    assert stopped.returncode == 130, stopped.stderr
    assert "the same command goes on from the state in ck" in stopped.stderr
    assert (tmp_path / "ck" / "layout-0" / "BC" / "checkpoint.json").exists()
    resumed = _dartil(*command, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    pd.testing.assert_frame_equal(
        pd.read_csv(tmp_path / "part.csv"), pd.read_csv(tmp_path / "whole.csv")
    )


def test_normalization_random_reaches_train_and_its_history(tmp_path):
    """--normalization random: R_rand is estimated and said, and each normalised reward
    is (R - R_rand) / (R_sup - R_rand) from the printed returns."""
    import re

    out = tmp_path / "h.csv"
    result = _dartil("train", *TINY, "--normalization", "random", "--out", str(out))
    assert result.returncode == 0, result.stderr
    text = " ".join(result.stdout.split())
    supervisor = float(re.search(r"supervisor's expected return: (-?[\d.]+)", text)[1])
    rand = float(re.search(r"R_rand = (-?[\d.]+)", text)[1])
    history = pd.read_csv(out)
    expected = (history["reward"] - rand) / (supervisor - rand)
    np.testing.assert_allclose(history["normalized_reward"], expected, atol=2e-3)
    assert not np.allclose(history["normalized_reward"], history["reward"] / supervisor)


PENDULUM = """
import numpy as np

def act(observations, envs):
    cos, sin, velocity = np.asarray(observations, dtype=float).T
    return np.clip(-2.0 * np.arctan2(sin, cos) - 0.5 * velocity, -2, 2)[:, None].astype(np.float32)
"""


def _pendulum(tmp_path, *args):
    (tmp_path / "pend.py").write_text(PENDULUM)
    command = [
        DARTIL,
        "train",
        "--env",
        "Pendulum-v1",
        "--env-arg",
        "max_episode_steps=20",
        "--supervisor",
        "pend:act",
        "--iterations",
        "1",
        "--batch-size",
        "1",
        "--eval-rollouts",
        "2",
        *args,
    ]
    return run_cli(command, cwd=tmp_path, timeout=300)


def test_a_continuous_env_gets_a_regressor_and_tr_sigma_by_default(tmp_path):
    # No --learner: an MLP regressor (was linear-svc, failing with scikit-learn's text);
    # BC's table shows tr Sigma (was an all-zero eps column).
    done = _pendulum(tmp_path, "--method", "bc")
    assert done.returncode == 0, done.stderr
    assert "tr Sigma" in done.stdout and " eps " not in done.stdout
    refused = _pendulum(tmp_path, "--learner", "linear-svc")
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [refused.stderr.strip()]
    assert "is a classifier" in refused.stderr and "'torch-mlp', 'mlp', 'ridge'" in refused.stderr


def test_fixed_noise_on_a_continuous_env_names_the_method_arg(tmp_path):
    done = _pendulum(tmp_path, "--method", "fixed")
    assert done.returncode == 2
    assert "--method-arg covariance=" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    given = _pendulum(tmp_path, "--method", "fixed", "--method-arg", "covariance=0.1")
    assert given.returncode == 0, given.stderr
    assert "random_trace=V" in done.stderr
    drawn = _pendulum(tmp_path, "--method", "fixed", "--method-arg", "random_trace=0.3")
    assert drawn.returncode == 0, drawn.stderr
    assert "Fixed(random Sigma, tr=0.3)" in drawn.stdout


def test_a_piped_train_says_each_iteration_and_a_resumed_one_says_so(tmp_path):
    command = ["train", *TINY, "--checkpoint", "ck"]
    first = _dartil(*command, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert ": iteration 0 done, reward" in first.stderr  # (a pipe: a line an iteration)
    assert "resuming" not in first.stderr
    again = _dartil(*command, cwd=tmp_path)
    assert "dartil: resuming from the checkpoint in ck: 2 of 2 records read back" in again.stderr
    assert "iteration 1 done, reward" in again.stderr and "(read back)" in again.stderr
