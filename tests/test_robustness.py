"""Stopping cleanly, resuming only what is sound, files others can read, and actions
refused or accepted as a user would expect."""

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium import spaces
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.experiments.cells import CellError, read_cell, spec_digest
from dartil.experiments.runner import run_figure
from dartil.experiments.specs import FigureSpec, MethodSpec, Panel
from dartil.files import FileLock, atomic_write_text, lock_holder
from dartil.interrupts import (
    TERMINATION_GRACE,
    terminate_pool,
    worker_pool,
    worker_signals,
    worker_task,
)


def tiny_spec(environments: int = 2) -> FigureSpec:
    methods = (MethodSpec("Supervised", "bc"), MethodSpec("DAgger", "dagger"))
    return FigureSpec(
        name="tiny",
        title="tiny",
        panels=(Panel("M = 2", batch_size=2, iterations=2, learner="linear-svc", methods=methods),),
        environments=environments,
        eval_rollouts=2,
    )


# -- resume trusts only sound cells ---------------------------------------------------------
@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda text: text.replace("-0.", "9.99", 1), "checksum"),
        (lambda text: text[:700], "checksum|rows"),
        (lambda text: "hello,world\n", "no dartil-cell header"),
        (lambda text: text.split("\n", 1)[1], "no dartil-cell header"),  # dartil 0.1's format
    ],
)
def test_resume_recomputes_a_damaged_cell_and_names_it(tmp_path, damage, reason):
    spec = tiny_spec()
    full = run_figure(spec, tmp_path / "full")
    cell = tmp_path / "full" / "tiny" / "cells" / "p0-m01-e001.csv"
    cell.write_text(damage(cell.read_text()))
    with pytest.raises(CellError, match=reason):
        read_cell(cell, spec_digest(spec), 3)
    messages = []
    resumed = run_figure(spec, tmp_path / "full", resume=True, warn=messages.append)
    assert len(messages) == 1 and "p0-m01-e001.csv is not sound" in messages[0]
    pd.testing.assert_frame_equal(resumed, full)


def test_a_cell_of_another_spec_is_not_used(tmp_path):
    spec = tiny_spec()
    run_figure(spec, tmp_path)
    other = tiny_spec(3)
    cell = tmp_path / "tiny" / "cells" / "p0-m00-e000.csv"
    with pytest.raises(CellError, match="another spec"):
        read_cell(cell, spec_digest(other), 3)


def test_bad_run_files_are_named(tmp_path):
    spec = tiny_spec(1)
    run_figure(spec, tmp_path)
    spec_file = tmp_path / "tiny" / "spec.json"
    spec_file.write_text('{"name": ')
    with pytest.raises(ValueError, match=r"spec\.json is not a readable JSON file"):
        run_figure(spec, tmp_path, resume=True)
    spec_file.write_text(json.dumps(spec.to_dict()))
    (tmp_path / "tiny" / "meta.json").write_text("{bad")
    with pytest.raises(ValueError, match=r"meta\.json is not a readable JSON file"):
        run_figure(spec, tmp_path, resume=True)


def test_files_get_the_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        run_figure(tiny_spec(1), tmp_path)
        atomic_write_text(tmp_path / "x.txt", "x")
    finally:
        os.umask(old)
    written = [tmp_path / "x.txt", *(tmp_path / "tiny").glob("*.*")]
    written += list((tmp_path / "tiny" / "cells").glob("*.csv"))
    assert len(written) >= 5
    for path in written:
        assert path.stat().st_mode & 0o777 == 0o644, path


# -- two runs on one directory ---------------------------------------------------------------
_HOLD = """
import sys, time
from dartil.files import FileLock
lock = FileLock(sys.argv[1])
assert lock.acquire()
print("held", flush=True)
time.sleep(300)
"""


def test_a_file_lock_is_exclusive_and_ends_with_its_holder(tmp_path):
    import socket

    path = tmp_path / "running" / "cell.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert not FileLock(path).acquire()
        said = lock_holder(path)
        assert (said["pid"], said["host"]) == (holder.pid, socket.gethostname())
        assert abs(said["since"] - time.time()) < 120
    finally:
        holder.kill()  # SIGKILL: the kernel lets go of the lock
        holder.wait()
    assert path.exists() and lock_holder(path) is None  # a file left, but nobody holds it
    with FileLock(path) as lock:
        assert lock.acquire() and lock_holder(path)["pid"] == os.getpid()
        assert not FileLock(path).acquire()  # a second lock in this process too
    assert not path.exists() and lock_holder(path) is None


_FORK_THEN_HOLD = """
import os, sys, time
from dartil.files import FileLock
lock = FileLock(sys.argv[1])
assert lock.acquire()
child = os.fork()
if child == 0:  # (its at-fork handlers have run once fork returns here)
    os.write(1, f"child {os.getpid()}\\n".encode())  # (one write each: lines never mix)
    time.sleep(300)
    os._exit(0)
os.write(1, f"parent {child}\\n".encode())
time.sleep(300)
"""


def test_a_lock_ends_with_its_holder_not_with_a_child_it_forked(tmp_path):
    path = tmp_path / "cell.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", _FORK_THEN_HOLD, str(path)], stdout=subprocess.PIPE, text=True
    )
    said = dict(holder.stdout.readline().split() for _ in range(2))  # both are running
    child = int(said["child"])
    assert int(said["parent"]) == child
    try:
        assert lock_holder(path)["pid"] == holder.pid
        holder.kill()
        holder.wait()
        assert lock_holder(path) is None  # the child, still alive, does not hold it
        with FileLock(path) as lock:
            assert lock.acquire()
    finally:
        os.kill(child, signal.SIGKILL)


def test_a_lock_is_taken_past_a_status_probe_and_a_holder_releasing_meanwhile(
    tmp_path, monkeypatch
):
    import fcntl
    import threading

    import dartil.files

    path = tmp_path / "cell.lock"
    path.write_text("")
    probe = os.open(path, os.O_RDONLY)
    fcntl.flock(probe, fcntl.LOCK_SH)  # what lock_holder does, for microseconds; here 50 ms
    threading.Timer(0.05, lambda: os.close(probe)).start()
    with FileLock(path) as lock:
        assert lock.acquire()  # retried past the probe
    # A holder that lets go between our open and our lock removes the file we opened:
    # the lock taken must be on the file now at the path, not on the removed one.
    inodes = iter([-1])
    real = dartil.files._inode
    monkeypatch.setattr(dartil.files, "_inode", lambda p: next(inodes, None) or real(p))
    with FileLock(path) as lock:
        assert lock.acquire()
        assert os.fstat(lock._fd).st_ino == os.stat(path).st_ino
        assert next(inodes, "used") == "used"  # (the mismatch was seen, then tried again)


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_cell_another_run_holds_is_left_to_it_and_resume_finishes_it(tmp_path, jobs):
    from dartil.experiments.runner import cell_lock

    spec = tiny_spec()
    reference = run_figure(spec, tmp_path / "reference")
    out = tmp_path / "out"
    messages, progress = [], []
    with cell_lock(out / "tiny", "p0-m01-e001") as held:
        assert held.acquire()
        frame = run_figure(
            spec, out, jobs=jobs, warn=messages.append, on_progress=lambda *p: progress.append(p)
        )
    assert frame is None and not (out / "tiny" / "results.csv").exists()
    assert len(messages) == 1, messages
    assert messages[0].startswith(
        f"p0-m01-e001 is being computed by another run (pid {os.getpid()}"
    )
    assert progress[-1] == (3, 3)  # the held cell is not counted as this run's
    done = sorted(path.stem for path in (out / "tiny" / "cells").glob("*.csv"))
    assert done == ["p0-m00-e000", "p0-m00-e001", "p0-m01-e000"]
    pd.testing.assert_frame_equal(run_figure(spec, out, resume=True), reference)


def test_of_two_runs_that_left_cells_to_each_other_the_last_makes_the_table(tmp_path):
    from dartil.experiments.runner import cell_lock

    spec = tiny_spec()
    reference = run_figure(spec, tmp_path / "reference")
    finished = (tmp_path / "reference" / "tiny" / "cells" / "p0-m00-e000.csv").read_bytes()
    out = tmp_path / "out"
    other = cell_lock(out / "tiny", "p0-m00-e000")
    assert other.acquire()

    def the_other_run_finishes_its_cell(message):  # (while this run goes on with the rest)
        (out / "tiny" / "cells" / "p0-m00-e000.csv").write_bytes(finished)
        other.release()

    frame = run_figure(spec, out, warn=the_other_run_finishes_its_cell)
    assert not other.is_held
    pd.testing.assert_frame_equal(frame, reference)
    assert (out / "tiny" / "results.csv").exists()


def test_a_cell_another_run_finishes_meanwhile_is_not_computed_again(tmp_path):
    spec = tiny_spec()
    reference = run_figure(spec, tmp_path)
    cell = tmp_path / "tiny" / "cells" / "p0-m01-e001.csv"
    finished = cell.read_bytes()
    cell.unlink()
    written = []

    def another_run_finishes_it(done, total):  # (called once the tasks are planned)
        if not written:
            cell.write_bytes(finished)
            written.append(cell.stat().st_mtime_ns)

    resumed = run_figure(spec, tmp_path, resume=True, on_progress=another_run_finishes_it)
    assert cell.stat().st_mtime_ns == written[0]  # read, not computed and written again
    pd.testing.assert_frame_equal(resumed, reference)


def test_reproduce_and_status_name_the_run_that_holds_a_cell(tmp_path, plain_output):
    from dartil.experiments.runner import cell_lock

    spec_file = tmp_path / "tiny.json"
    spec_file.write_text(json.dumps(tiny_spec().to_dict()))
    out = tmp_path / "out"
    plain_output["COLUMNS"] = "200"
    reproduce = [DARTIL, "reproduce", str(spec_file), "--out", str(out)]
    with cell_lock(out / "tiny", "p0-m00-e001") as held:
        assert held.acquire()
        first = run_cli(reproduce, env=plain_output)
        status = run_cli([DARTIL, "status", str(out / "tiny")], env=plain_output)
    assert first.returncode == 0, first.stdout + first.stderr
    said = " ".join(first.stdout.split())  # (rich wraps long lines)
    assert f"warning: p0-m00-e001 is being computed by another run (pid {os.getpid()}" in said
    assert "this run's cells are done" in said and "no table or plot" in said
    assert status.returncode == 0, status.stderr
    assert f"running now: p0-m00-e001 (pid {os.getpid()} on " in status.stdout
    row = next(line for line in status.stdout.splitlines() if "p0-m00-e001" in line and "│" in line)
    assert "not started, running" in row
    after = run_cli([DARTIL, "status", str(out / "tiny")], env=plain_output)
    assert "running now" not in after.stdout
    finished = run_cli([*reproduce, "--resume"], env=plain_output)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert (out / "tiny" / "results.csv").exists()


@pytest.mark.slow
def test_two_reproduce_runs_at_once_on_one_directory_make_the_one_table(tmp_path, plain_output):
    spec = tiny_spec(environments=6)
    spec_file = tmp_path / "tiny.json"
    spec_file.write_text(json.dumps(spec.to_dict()))
    reference = run_figure(spec, tmp_path / "reference")
    out = tmp_path / "out"
    command = [DARTIL, "reproduce", str(spec_file), "--out", str(out), "--resume"]
    runs = [
        subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=plain_output
        )
        for _ in range(2)
    ]
    results = [run.communicate(timeout=600) for run in runs]
    for run, (stdout, stderr) in zip(runs, results, strict=True):
        assert run.returncode == 0, stdout + stderr
    pd.testing.assert_frame_equal(pd.read_csv(out / "tiny" / "results.csv"), reference)
    assert not any((out / "tiny" / "running").iterdir())  # every lock let go


# -- signals ---------------------------------------------------------------------------------
def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.add(pid)
    return alive


@pytest.mark.slow
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_reproduce_cleanly_and_resume_finishes_it(tmp_path, signum, code):
    spec = tiny_spec(6)
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(spec.to_dict()))
    command = [DARTIL, "reproduce", str(spec_file), "--out", str(tmp_path / "run"), "--jobs"]
    command += ["2", "--backend", "processes", "--workers", "2"]
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr_file:
        process = subprocess.Popen(
            command, stdout=subprocess.DEVNULL, stderr=stderr_file, start_new_session=True
        )
    cells = tmp_path / "run" / "tiny" / "cells"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(cells.glob("*.csv")):
        time.sleep(0.2)
    workers = _descendants(process.pid)
    assert workers, (
        f"no worker processes: dartil's exit code {process.poll()}, a cell written "
        f"{bool(list(cells.glob('*.csv')))}, its stderr: {log.read_text()}"
    )
    if signum == signal.SIGINT:
        os.killpg(process.pid, signum)  # Ctrl-C: the whole process group
    else:
        os.kill(process.pid, signum)  # SIGTERM to dartil alone
    start = time.monotonic()
    process.wait(timeout=60)
    stderr = log.read_text()
    assert process.returncode == code, stderr
    assert time.monotonic() - start < 20
    # dartil's own last word is one line, and no worker or forkserver adds its own (a
    # traceback of a worker stopped between tasks, or of the forkserver's preload).
    lines = stderr.strip().splitlines()
    assert lines[-1].startswith("dartil: interrupted by"), stderr
    assert "--resume" in stderr and "Traceback" not in stderr and "leaked" not in stderr
    deadline = time.monotonic() + 15  # workers whose parent died get SIGTERM (Linux)
    while time.monotonic() < deadline and _alive(workers):
        time.sleep(0.2)
    assert not _alive(workers), "worker processes outlived dartil"
    done = len(list(cells.glob("*.csv")))
    assert 0 < done < 12
    resumed = run_cli([*command, "--resume"], timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    table = pd.read_csv(tmp_path / "run" / "tiny" / "results.csv")
    expected = run_figure(spec, tmp_path / "uninterrupted")
    pd.testing.assert_frame_equal(table, expected)


# -- actions -----------------------------------------------------------------------------------
class Line(gym.Env):
    """x' = x + a, a in [-2, 2]; T = 10. A stand-in for Pendulum's torque bounds."""

    horizon = 10

    def __init__(self) -> None:
        self.action_space = spaces.Box(-2.0, 2.0, (1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1, 1, 1)
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self.x + np.asarray(action, dtype=float)
        return self.x.astype(np.float32), 1.0 - float(abs(self.x[0])), False, False, {}


def _too_strong(observations, envs):
    return np.full((len(envs), 1), 5.0)  # outside [-2, 2]


def _train_line(supervisor, learner=None, **kwargs):
    from sklearn.linear_model import Ridge

    return dartil.train(
        Line,
        supervisor,
        Ridge() if learner is None else learner,
        dartil.BehaviorCloning(),
        iterations=1,
        batch_size=2,
        eval_rollouts=2,
        **kwargs,
    )


@pytest.mark.filterwarnings("ignore:the supervisor.s (expected )?return")
def test_out_of_bounds_continuous_actions_are_refused_or_clipped_on_request():
    with pytest.raises(ValueError, match=r"action \[5\.0\] for episode 0, outside .*\[-2, 2\]"):
        _train_line(_too_strong)
    run = _train_line(_too_strong, clip_supervisor=True)
    assert run.clip_supervisor and np.all(run.data.labels == 2.0)


def test_one_dimensional_box_labels_reach_regressors_as_vectors():
    from sklearn.exceptions import DataConversionWarning
    from sklearn.linear_model import LinearRegression

    with warnings.catch_warnings():
        warnings.simplefilter("error", DataConversionWarning)
        run = _train_line(
            lambda obs, envs: np.clip(-np.asarray(obs, float), -2, 2), LinearRegression()
        )
    assert run.history[-1].surrogate_loss_rate < 1e-6


class Overshoot:
    """A 'learner' predicting 100: clipped to 2 before it executes, and before J."""

    def fit(self, X, y):
        return self

    def predict(self, X):
        return np.full(len(X), 100.0)


def test_continuous_j_uses_the_executed_clipped_actions():
    run = _train_line(lambda obs, envs: np.zeros((len(envs), 1)), Overshoot())
    # |clip(100) - 0|^2 = 4 per step, not 100^2.
    assert run.history[-1].surrogate_loss_rate == pytest.approx(4.0)


def test_boolean_actions_are_accepted_for_two_actions():
    from dartil.methods import Behavior
    from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds

    envs = [gym.make("CartPole-v1") for _ in range(3)]
    request = RolloutRequest(episode_seeds(0, 0, Purpose.TRAIN, 3), Behavior(), 20, 2)
    batch = collect(envs, dartil.supervisors.as_supervisor(lambda o, e: o[:, 2] > 0), request)
    assert batch.labels.dtype == np.int64 and set(np.unique(batch.labels)) <= {0, 1}
    assert batch.lengths.min() > 5  # the pole-angle rule balances a while


_UNGUARDED = """
import gymnasium as gym
from sklearn.svm import LinearSVC
import dartil

def expert(observations, envs):  # defined in __main__
    return supervisor.act(observations, envs)

supervisor = dartil.TabularSupervisor.from_env(gym.make("dartil/GridWorld-v0", layout_seed=1))
histories = [
    dartil.train(lambda: gym.make("dartil/GridWorld-v0", layout_seed=1), expert, LinearSVC(),
                 dartil.DART(0.5, estimation_rollouts=2), iterations=1, batch_size=3,
                 eval_rollouts=2, backend=dartil.BackendConfig(*config)).history
    for config in (("processes", 2), ("serial",))
]
assert histories[0] == histories[1], histories
print("same on processes and serial")
"""


def test_a_plain_script_and_python_c_run_on_processes(tmp_path):
    """No main guard, a lambda env factory, a supervisor defined in __main__: the workers
    neither re-run the script nor need to import it."""
    script = tmp_path / "unguarded.py"
    script.write_text(_UNGUARDED)
    for command in ([sys.executable, str(script)], [sys.executable, "-c", _UNGUARDED]):
        result = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        assert result.stdout.count("same on processes and serial") == 1  # ran once, not per worker


_SECOND_CTRL_C_WHILE_SAVING = """
import os, signal, sys, time
from dartil.files import atomic_writer
from dartil.interrupts import Interrupted, stop_on_signals
with stop_on_signals():
    try:
        os.kill(os.getpid(), signal.SIGINT)  # the first Ctrl-C
        time.sleep(5)
    except Interrupted:
        with atomic_writer(sys.argv[1]) as file:  # what the stop saves
            file.write(b"part of it")
            os.kill(os.getpid(), signal.SIGINT)  # the second Ctrl-C: out at once
            time.sleep(5)
print("went on")
"""


def test_a_second_ctrl_c_during_a_save_leaves_no_temporary_file(tmp_path):
    """The second Ctrl-C ends the process at once (as it always has), and now removes
    the temporary file of the write it cut off; the file itself is never half-written."""
    target = tmp_path / "data.npz"
    result = subprocess.run(
        [sys.executable, "-c", _SECOND_CTRL_C_WHILE_SAVING, str(target)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 130 and "went on" not in result.stdout, result.stderr
    assert list(tmp_path.iterdir()) == []


_TERMINATED_WHILE_STARTING = """
import os, pathlib, signal, sys, time
sys.path.insert(0, sys.argv[1])
import dartil_test_plugin
from dartil.interrupts import worker_pool
marker = pathlib.Path(sys.argv[2])
pool = worker_pool(1, dartil_test_plugin.slow_worker_start, (os.getpid(), str(marker)))
pool.submit(os.getpid)  # starts the worker, which is then in its initializer for 30 s
deadline = time.monotonic() + 60
while not marker.exists() and time.monotonic() < deadline:  # its handler is in place
    time.sleep(0.05)
(worker,) = pool._processes.values()
os.kill(worker.pid, signal.SIGTERM)
worker.join(10)
print("ended" if worker.exitcode is not None else "running")
pool.shutdown(wait=False, cancel_futures=True)
"""


def test_a_worker_terminated_while_it_starts_ends_quietly(tmp_path):
    """A SIGTERM that lands in a pool worker's initializer (after its handler is in
    place, before its start is done) ends it without an "Exception in initializer"
    traceback: the driver's stop is dartil's last word on the terminal. (The exit code
    that reaches the driver through the forkserver is not checked: it reads 255.)"""
    plugins = str(Path(__file__).parent / "plugins")
    result = subprocess.run(
        [sys.executable, "-c", _TERMINATED_WHILE_STARTING, plugins, str(tmp_path / "started")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.stdout.split() == ["ended"], result.stdout + result.stderr
    assert (tmp_path / "started").exists()  # (terminated inside its initializer)
    assert "Traceback" not in result.stderr and "initializer" not in result.stderr, result.stderr


def test_a_worker_ends_when_its_driver_is_gone():
    """The watchdog of worker_signals(driver): a forkserver's worker, whose parent is not
    the driver, still ends once the driver has died (a zombie counts as dead)."""
    driver = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(1)"])
    code = (
        "import time\nfrom dartil.interrupts import worker_signals\n"
        f"worker_signals({driver.pid})\ntime.sleep(60)\n"
    )
    worker = subprocess.Popen([sys.executable, "-c", code])
    try:
        assert worker.wait(timeout=30) == 128 + signal.SIGTERM
    finally:
        worker.kill()
        driver.wait()


@worker_task
def _sleep_in_a_task(started: str) -> None:
    Path(started).touch()
    time.sleep(120)


@pytest.mark.parametrize("inside_a_task", [True, False], ids=["in-a-task", "between-tasks"])
def test_a_terminated_worker_ends_at_once(tmp_path, inside_a_task):
    """SIGTERM (the driver terminating its pool) ends a worker with exit code 143, inside
    a task once its cleanup has run (a pool's worker would report the exception as the
    task's result and wait for the next), and between tasks. (That it ends without a
    traceback is checked where the workers' stderr is the command's:
    test_a_signal_stops_reproduce_cleanly_and_resume_finishes_it.)"""
    pool = worker_pool(1, worker_signals, (os.getpid(),))
    try:
        if inside_a_task:
            started = tmp_path / "started"
            pool.submit(_sleep_in_a_task, str(started))
            deadline = time.monotonic() + 60
            while not started.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert started.exists()  # (else this would be the between-tasks case)
        else:
            pool.submit(int).result(timeout=60)
        (process,) = pool._processes.values()
        manager = pool._executor_manager_thread
        process.terminate()
        # The pool's manager thread sees the worker die and joins it: a second join from
        # here would race it for the exit code the forkserver sends (CPython's forkserver
        # Popen is not thread-safe; the loser reads EOF and records 255). So wait for the
        # manager, then read the code it got.
        manager.join(60)
        assert not manager.is_alive()
        assert process.exitcode == 128 + signal.SIGTERM
    finally:
        terminate_pool(pool)


_SIGNAL_IN_A_FINALIZER = """
import os, signal, sys, time
import dartil.interrupts
from dartil.interrupts import Interrupted, stop_on_signals, worker_signals

dartil.interrupts._AGAIN_AFTER = {delay}
sent = []

class Finalized:
    def __del__(self):  # the signal's handler runs here, where it cannot raise
        sent.append(time.monotonic())
        os.kill(os.getpid(), signal.{name})
        for _ in range(10**6):
            pass

def work():
    Finalized()
    time.sleep(20)
    print("went on")

def took():
    return f"{time.monotonic() - sent[0]:.3f}"

if sys.argv[1] == "driver":
    with stop_on_signals():
        try:
            work()
        except Interrupted as stop:
            print("stopped by", stop.signum, "after", took())
else:
    worker_signals()
    try:
        work()
    finally:  # (not reached where the grace period's forced exit ends it)
        print("after", took(), flush=True)
"""


@pytest.mark.parametrize("delay", ["0.01", "0.0"], ids=["as-shipped", "no-delay"])
@pytest.mark.parametrize(
    ("role", "name"), [("driver", "SIGINT"), ("driver", "SIGTERM"), ("worker", "SIGTERM")]
)
def test_a_signal_that_lands_in_a_finalizer_still_stops_and_quietly(role, name, delay):
    """A signal's handler that runs inside a finalizer (in CI: multiprocessing's Finalize
    in a worker) cannot raise there; Python would print "Exception ignored in" and go
    on. The signal is sent again and stops the work at the next point that can raise.

    With no delay before the second sending, it arrives while the hook that schedules it
    is still starting its thread, as a loaded CI machine once made the 10 ms delay run
    out: the sending waits until the hook has returned (a plain Timer failed this every
    time)."""
    code = _SIGNAL_IN_A_FINALIZER.replace("{name}", name).replace("{delay}", delay)
    start = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-c", code, role], capture_output=True, text=True, timeout=60
    )
    signum = int(getattr(signal, name))
    assert result.stderr == ""
    assert "went on" not in result.stdout
    # Raised in the main code at once, cutting its sleep short: well before the 20 s
    # sleep ends, and (a worker) before the grace period's forced exit.
    after = float(result.stdout.split("after ")[-1])
    assert after < TERMINATION_GRACE / 2, result.stdout
    if role == "driver":
        assert (result.returncode, result.stdout) == (0, f"stopped by {signum} after {after:.3f}\n")
    else:
        assert result.returncode == 128 + signum
    assert time.monotonic() - start < 20  # (the sleep was not waited out)


def test_a_worker_whose_start_was_cut_off_is_quiet():
    """The forkserver's excepthook (dartil._forkserver) silences only a process object cut
    off while its worker read it, in multiprocessing.spawn._main."""
    import pickle
    from multiprocessing import spawn

    from dartil import _forkserver

    def raised_in(function, error):
        try:
            function(error)
        except BaseException as caught:
            return type(caught), caught, caught.__traceback__

    namespace = {}
    exec(compile("def _main(error):\n    raise error\n", spawn.__file__, "exec"), namespace)
    assert _forkserver._cut_off_start(*raised_in(namespace["_main"], EOFError()))
    truncated = pickle.UnpicklingError("pickle data was truncated")
    assert _forkserver._cut_off_start(*raised_in(namespace["_main"], truncated))
    assert not _forkserver._cut_off_start(*raised_in(namespace["_main"], ValueError()))

    from multiprocessing import reduction

    exec(compile("def recvfds(error):\n    raise error\n", reduction.__file__, "exec"), namespace)
    received = RuntimeError("received 0 items of ancdata")
    assert _forkserver._cut_off_start(*raised_in(namespace["recvfds"], received))
    assert not _forkserver._cut_off_start(*raised_in(namespace["recvfds"], KeyError()))

    def _main(error):  # the same name, elsewhere
        raise error

    assert not _forkserver._cut_off_start(*raised_in(_main, EOFError()))
