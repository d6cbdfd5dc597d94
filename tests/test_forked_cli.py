"""The suite's forked CLI runs (tests/forked_cli.py) are what a fresh ``dartil`` gives."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from tests.forked_cli import DARTIL, run_cli, start_differences

# A --plugin module that records, when the command imports it, where and how it runs.
_PROBE = """
import json, os, sys, time
record = {
    "cwd": os.getcwd(),
    "marker": os.environ.get("DARTIL_PROBE_MARKER"),
    "argv0": sys.argv[0],
    "pid": os.getpid(),
    "preloaded": "matplotlib.pyplot" in sys.modules,
    "draw": __import__("numpy").random.random(),
}
with open("probe.json", "w") as file:
    json.dump(record, file)
time.sleep(float(os.environ.get("DARTIL_PROBE_SLEEP", "0")))
if os.environ.get("DARTIL_PROBE_LATE") and os.fork() == 0:  # outlives the command
    time.sleep(1.0)
    print("written late", flush=True)
    os._exit(0)
"""


@pytest.mark.parametrize("args", [["--version"], ["train", "--no-such-flag"], ["status"]])
def test_a_forked_run_prints_and_exits_as_the_command_does(args):
    fresh = subprocess.run([DARTIL, *args], capture_output=True, text=True)
    forked = run_cli([DARTIL, *args])
    assert (forked.returncode, forked.stdout, forked.stderr) == (
        fresh.returncode,
        fresh.stdout,
        fresh.stderr,
    )
    assert forked.args == [DARTIL, *args]


def _probe(tmp_path, **env):
    (tmp_path / "probe.py").write_text(_PROBE)
    command = [DARTIL, "train", "--plugin", "probe", "--iterations", "1", "--batch-size", "1",
               "--eval-rollouts", "1"]  # fmt: skip
    return command, {**os.environ, **env}


def _recorded(tmp_path) -> dict:
    return json.loads((tmp_path / "probe.json").read_text())


def test_a_forked_run_has_its_own_process_directory_and_environment(tmp_path):
    command, env = _probe(tmp_path, DARTIL_PROBE_MARKER="here")
    result = run_cli(command, cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stderr
    record = _recorded(tmp_path)
    assert record["cwd"] == str(tmp_path.resolve()) and record["marker"] == "here"
    assert record["argv0"] == DARTIL and record["pid"] != os.getpid()
    # Forked from the server, not started afresh (whatever earlier tests did to this
    # process's environment: Ray's driver, for one, sets PYTHONBREAKPOINT in it).
    assert record["preloaded"], start_differences(env)
    # Nothing of the run's environment stays for the next run.
    del env["DARTIL_PROBE_MARKER"]
    assert run_cli(command, cwd=tmp_path, env=env).returncode == 0
    assert _recorded(tmp_path)["marker"] is None


def test_an_interpreter_setting_in_the_environment_gets_a_fresh_process(tmp_path):
    seed = "2" if os.environ.get("PYTHONHASHSEED") == "1" else "1"  # (not the server's)
    command, env = _probe(tmp_path, PYTHONHASHSEED=seed)
    assert run_cli(command, cwd=tmp_path, env=env).returncode == 0
    assert not _recorded(tmp_path)["preloaded"]


def test_a_run_past_its_timeout_is_killed_and_the_next_one_runs(tmp_path):
    command, env = _probe(tmp_path, DARTIL_PROBE_SLEEP="60")
    with pytest.raises(subprocess.TimeoutExpired):
        run_cli(command, cwd=tmp_path, env=env, timeout=2)
    with pytest.raises(ProcessLookupError):  # killed, and reaped by the server
        os.kill(_recorded(tmp_path)["pid"], 0)
    command, env = _probe(tmp_path)
    assert run_cli(command, cwd=tmp_path, env=env).returncode == 0


def test_a_forked_run_is_read_to_the_end_of_its_output_as_subprocess_reads_it(tmp_path):
    """Output written by a process the command started, after the command ended, is
    read (as subprocess.run reads its pipes until every writer closes them)."""
    command, env = _probe(tmp_path, DARTIL_PROBE_LATE="1")
    result = run_cli(command, cwd=tmp_path, env=env)
    assert result.returncode == 0 and "written late" in result.stdout, result.stdout


def test_forked_runs_do_not_share_a_global_generator(tmp_path):
    command, env = _probe(tmp_path)
    draws = []
    for _ in range(2):
        assert run_cli(command, cwd=tmp_path, env=env).returncode == 0
        draws.append(_recorded(tmp_path)["draw"])
    assert draws[0] != draws[1]


def test_check_and_a_missing_directory_behave_as_in_subprocess(tmp_path):
    with pytest.raises(subprocess.CalledProcessError):
        run_cli([DARTIL, "train", "--no-such-flag"], check=True)
    with pytest.raises(FileNotFoundError):
        run_cli([DARTIL, "--version"], cwd=tmp_path / "missing")
