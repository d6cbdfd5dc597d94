"""train(checkpoint=...) and the figure runner's cells go on after an interruption, exactly."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli
from tests.test_train import outputs_across_hash_seeds

import dartil
from dartil.checkpoint import Checkpoint, CheckpointInUse
from dartil.data import EPISODE_FIELDS, STEP_FIELDS
from dartil.experiments.runner import run_figure, run_status
from dartil.methods import DART, DAgger
from dartil.supervisors import TabularSupervisor
from dartil.train import train

MAKE = partial(gym.make, "dartil/GridWorld-v0", layout_seed=3)
SUPERVISOR = TabularSupervisor.from_env(MAKE())
ITERATIONS = 5


class Stop(Exception):
    pass


def _stop_after(iteration: int):
    def callback(record, times):
        if record.iteration == iteration:
            raise Stop

    return callback


def _train(method=None, supervisor=SUPERVISOR, **options):
    options = {"iterations": ITERATIONS, "batch_size": 4, "seed": 1, **options}
    return train(MAKE, supervisor, LinearSVC(), method or DART(), **options)


def _same_run(a, b) -> None:
    pd.testing.assert_frame_equal(a.history_frame(), b.history_frame())
    for name in STEP_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a.data, name)), getattr(b.data, name))
    states = np.asarray(b.data.observations)
    np.testing.assert_array_equal(a.learner.predict(states), b.learner.predict(states))


def _interrupted(tmp_path: Path, after: int, **options) -> Path:
    directory = options.pop("directory", tmp_path / "checkpoint")
    with pytest.raises(Stop):
        _train(checkpoint=directory, callbacks=[_stop_after(after)], **options)
    return directory


@pytest.mark.parametrize(
    "on_disk, method", [(False, DART()), (True, DART()), (False, DAgger())], ids=str
)
def test_a_resumed_run_is_the_uninterrupted_run(tmp_path, on_disk, method):
    options = {"data_dir": tmp_path / "frames", "method": method} if on_disk else {}
    options["method"] = method  # DAgger: the restored learner drives the next batch
    whole = _train(**options)
    directory = _interrupted(tmp_path, 2, **options)
    assert json.loads((directory / "checkpoint.json").read_text())["iteration"] == 2
    (directory / ".state-0003.pkl.left.tmp").write_bytes(b"a save stopped half way")
    seen = []  # (iteration, whether it ran now) as trackers see them
    note = [lambda r, t: seen.append((r.iteration, not t.replayed))]
    resumed = _train(checkpoint=directory, callbacks=note, **options)
    # Trackers see every iteration; only those after the checkpoint ran again.
    assert seen == [(0, False), (1, False), (2, False), (3, True), (4, True), (5, True)]
    _same_run(resumed, whole)
    # Called once more, the finished run comes back whole without running anything,
    # with the times its iterations took when they ran.
    seen.clear()
    times = []
    again = _train(checkpoint=directory, callbacks=[*note, lambda r, t: times.append(t)], **options)
    assert seen == [(n, False) for n in range(6)]
    assert all(t.total > 0 and t.collect + t.fit + t.evaluate <= t.total for t in times)
    _same_run(again, whole)
    assert sorted(p.name for p in directory.iterdir()) == ["checkpoint.json", "state-0005.pkl"]


@pytest.mark.parametrize("relative", [False, True], ids=["absolute", "relative"])
def test_a_moved_run_directory_goes_on_from_its_checkpoint(tmp_path, monkeypatch, relative):
    monkeypatch.chdir(tmp_path)
    before, after = Path("before"), Path("after")  # as --out runs/... names them
    if not relative:
        before, after = tmp_path / before, tmp_path / after
    _interrupted(tmp_path, 2, directory=before / "ck", data_dir=before / "frames")
    shutil.move(before, after)
    ran = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # sound where it is now: no start-over
        resumed = _train(
            checkpoint=after / "ck",
            data_dir=after / "frames",
            callbacks=[lambda r, t: ran.append(not t.replayed)],
        )
    assert ran == [False, False, False, True, True, True]
    _same_run(resumed, _train())
    assert all(after.resolve() in path.parents for path in resumed.data.frame_files())
    assert resumed.data.directory == (after / "frames").resolve()


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda d: _truncate(next(d.glob("state-*.pkl"))), "does not match its checksum"),
        (lambda d: (d / "checkpoint.json").write_text("{"), "unreadable"),
        (lambda d: _truncate(_first_frame_file(d)), "has changed"),
        (lambda d: _first_frame_file(d).unlink(), "is gone"),
        (lambda d: _flip_last_byte(_first_frame_file(d)), "has changed"),
        (lambda d: _rewrite_record(d, frames=[1, 2]), "list of frame files is malformed"),
        (lambda d: _unreadable_state(d), "cannot be read by this dartil"),
    ],
    ids=[
        "state truncated",
        "record broken",
        "frames truncated",
        "frames gone",
        "frames edited",
        "frames listed wrongly",
        "state unreadable",
    ],
)
def test_an_unsound_checkpoint_is_reported_and_the_run_starts_over(tmp_path, damage, reason):
    frames = tmp_path / "frames"
    directory = _interrupted(tmp_path, 1, data_dir=frames)
    before = set(frames.iterdir())
    damage(directory)
    ran = []
    with pytest.warns(RuntimeWarning, match=reason):
        resumed = _train(
            checkpoint=directory,
            data_dir=frames,
            callbacks=[lambda r, t: ran.append(not t.replayed)],
        )
    assert ran == [True] * (ITERATIONS + 1)  # all of it again
    _same_run(resumed, _train())
    # The unsound run's frames are gone once the new run saved, where the record still
    # named them; where it did not (a broken record or list), they are left.
    used = {path.resolve() for path in resumed.data.frame_files()}
    left = {path.resolve() for path in frames.iterdir()} - used
    if reason in ("unreadable", "list of frame files is malformed"):
        assert left == {p.resolve() for p in before if p.exists()} and left
    else:
        assert not left


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_last_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))


def _rewrite_record(directory: Path, **changes) -> None:
    path = directory / "checkpoint.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def _unreadable_state(directory: Path) -> None:
    """A state file whose checksum matches but which does not unpickle."""
    record = json.loads((directory / "checkpoint.json").read_text())
    garbage = b"not a pickle"
    (directory / record["state"]).write_bytes(garbage)
    _rewrite_record(directory, sha256=hashlib.sha256(garbage).hexdigest())


def _first_frame_file(directory: Path) -> Path:
    record = json.loads((directory / "checkpoint.json").read_text())
    return Path(record["data_dir"]) / next(iter(record["frames"]))


def test_a_record_with_absolute_frame_paths_still_goes_on(tmp_path):
    """As checkpoints were written before frames were recorded relative to data_dir."""
    frames = tmp_path / "frames"
    directory = _interrupted(tmp_path, 2, data_dir=frames)
    record = json.loads((directory / "checkpoint.json").read_text())
    absolute = {str(frames.resolve() / name): value for name, value in record["frames"].items()}
    del record["data_dir"]
    (directory / "checkpoint.json").write_text(json.dumps({**record, "frames": absolute}))
    ran = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resumed = _train(
            checkpoint=directory,
            data_dir=frames,
            callbacks=[lambda r, t: ran.append(not t.replayed)],
        )
    assert ran == [False, False, False, True, True, True]
    _same_run(resumed, _train())


def test_another_runs_checkpoint_is_refused(tmp_path):
    directory = _interrupted(tmp_path, 1)
    with pytest.raises(ValueError, match="checkpoint of another run"):
        _train(checkpoint=directory, seed=2)
    with pytest.raises(ValueError, match="checkpoint of another run"):
        _train(checkpoint=directory, batch_size=5)
    with pytest.raises(ValueError, match="checkpoint of another run"):
        _train(checkpoint=directory, supervisor=lambda obs, envs: SUPERVISOR.act(obs, envs))
    with pytest.raises(ValueError, match="checkpoint of another run"):
        other = partial(gym.make, "dartil/GridWorld-v0", layout_seed=4)
        train(
            other,
            SUPERVISOR,
            LinearSVC(),
            DART(),
            iterations=ITERATIONS,
            batch_size=4,
            seed=1,
            checkpoint=directory,
        )
    with pytest.raises(ValueError, match="data_dir"):
        _train(checkpoint=directory, data_dir=tmp_path / "elsewhere")


def test_a_plain_function_supervisor_or_other_initial_data_is_another_run(tmp_path):
    """A supervisor given as a plain function is keyed by its code and the values it
    closes over, not only as "a function"; initial data by its observations too."""

    def expert(bias):
        return lambda observations, envs: SUPERVISOR.act(observations, envs) * 0 + bias

    first, second = expert(1), expert(2)  # one code, other values
    directory = _interrupted(tmp_path, 1, supervisor=first, method=DAgger())
    with pytest.raises(ValueError, match="checkpoint of another run"):
        _train(checkpoint=directory, supervisor=second, method=DAgger())
    assert _train(checkpoint=directory, supervisor=expert(1), method=DAgger()).history
    data = _train(iterations=1).data
    assert dartil.Dataset.load(data.save(tmp_path / "copy.data")).digest() == data.digest()
    changed = dartil.Dataset()
    steps = {name: getattr(data, name) for name in STEP_FIELDS}
    steps["observations"] = steps["observations"][::-1].copy()  # other states, same labels
    episodes = {name: getattr(data, "episode_" + name) for name in EPISODE_FIELDS}
    changed.extend(steps, episodes, data.infos)
    assert changed.digest() != data.digest()


def test_a_function_s_key_is_the_same_in_every_process():
    """A lambda's key holds its code and constants, whose reprs (a set's order) follow
    the string hash seed: the key does not."""
    code = (
        "from dartil.run_config import describe as _describe\n"
        "def make(k):\n"
        "    return lambda o, e: o if o in {'a', 'b', 'c', 'd', k} else e\n"
        "print(_describe(make({'x', 'y', 'z'} and 'w')), _describe(make))\n"
    )
    keys = outputs_across_hash_seeds(code, seeds=(1, 2, 3))
    assert len(keys) == 1
    (key,) = keys
    assert "#" in key.split()[0] and "#" not in key.split()[1]  # (a module's function: its name)


def test_a_checkpoint_that_cannot_be_read_now_stops_the_run_and_stays(tmp_path, monkeypatch):
    """Permissions or a storage error are not damage: the run stops with the OSError,
    naming the file, and the checkpoint is left as it was (not started over)."""
    directory = _interrupted(tmp_path, 1)
    (state,) = directory.glob("state-*.pkl")
    read = Path.read_bytes

    def denied(path):
        if path.name == state.name:
            raise PermissionError(13, "Permission denied", str(path))
        return read(path)

    with monkeypatch.context() as patch:
        patch.setattr(Path, "read_bytes", denied)
        with pytest.raises(OSError, match=f"cannot read the checkpoint file .*{state.name}"):
            _train(checkpoint=directory)
    assert state.exists()
    _same_run(_train(checkpoint=directory), _train())


def test_a_directory_that_is_not_a_checkpoint_is_refused_and_kept(tmp_path):
    directory = tmp_path / "mine"
    directory.mkdir()
    for name in ("notes.txt", "state-mine.pkl", ".editor.tmp"):
        (directory / name).write_text("mine")
    with pytest.raises(ValueError, match=r"holds files that are not a dartil checkpoint's"):
        _train(checkpoint=directory)
    assert sorted(p.name for p in directory.iterdir()) == [
        ".editor.tmp", "notes.txt", "state-mine.pkl"
    ]  # fmt: skip
    other = tmp_path / "other"
    other.mkdir()
    (other / "checkpoint.json").write_text('{"epoch": 12, "model": "resnet"}')
    with pytest.raises(ValueError, match="is not a dartil checkpoint's record"):
        _train(checkpoint=other)
    assert (other / "checkpoint.json").read_text() == '{"epoch": 12, "model": "resnet"}'
    for name, entries in (("frames", ["frames/"]), ("hidden", [".DS_Store"]), ("fit", ["fit.pt"])):
        given = tmp_path / name  # its own data_dir inside, a hidden file: a checkpoint's
        given.mkdir()
        for entry in entries:
            (given / entry.rstrip("/")).mkdir() if entry.endswith("/") else (given / entry).touch()
        if name == "fit":  # (a fit.pt without its fit.json is someone else's: refused)
            with pytest.raises(ValueError, match=r"not a dartil checkpoint's \(fit.pt\)"):
                _train(checkpoint=given, iterations=1)
        else:
            assert _train(checkpoint=given, iterations=1).history
    empty = tmp_path / "empty"  # given, and stopped before its first save: it stays
    empty.mkdir()
    with pytest.raises(Stop):
        _train(checkpoint=empty, callbacks=[_stop_after(0)])
    assert empty.is_dir()


def test_state_files_without_their_record_are_reported(tmp_path):
    directory = _interrupted(tmp_path, 2)
    (directory / "checkpoint.json").unlink()
    with pytest.warns(RuntimeWarning, match=r"state files but no checkpoint.json .*state-0002"):
        _same_run(_train(checkpoint=directory), _train())


def test_a_checkpoint_another_process_holds_is_refused_naming_it(tmp_path):
    from dartil.files import FileLock

    directory = _interrupted(tmp_path, 1)
    with FileLock(directory / "lock") as other:  # (flock: a second lock in one process fails too)
        assert other.acquire()
        with pytest.raises(
            CheckpointInUse, match=rf"in use by another run \(pid {os.getpid()} on "
        ):
            _train(checkpoint=directory)
    resumed = _train(checkpoint=directory)  # once it is free, the run goes on from it
    _same_run(resumed, _train())
    assert not (directory / "lock").exists()  # (the run let go of it)


def test_a_checkpoint_with_another_key_is_refused(tmp_path):
    directory = _interrupted(tmp_path, 0)
    record = json.loads((directory / "checkpoint.json").read_text())
    assert Checkpoint(directory, record["key"]).load().iteration == 0
    with pytest.raises(ValueError, match="another run"):
        Checkpoint(directory, "another").load()


def _tiny_driving_spec():
    from tests.test_fig4 import tiny_fig4

    spec = tiny_fig4()
    panel = spec.panels[0]
    # DAgger first (its learner drives the next batch: the restored CNN acts), then DART.
    chosen = [m for m in panel.methods if m.label in ("DAgger", "DART")]
    return dataclasses.replace(
        spec, panels=(dataclasses.replace(panel, methods=tuple(chosen)),), environments=1
    )


def test_a_driving_cell_goes_on_from_its_checkpoint(tmp_path, monkeypatch, plain_output):
    spec = _tiny_driving_spec()
    whole = run_figure(spec, tmp_path / "whole")
    saves = []
    original = Checkpoint.save

    def save_then_stop(self, state):
        original(self, state)
        saves.append(state.iteration)
        if state.iteration == 1 and len(saves) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(Checkpoint, "save", save_then_stop)
    out = tmp_path / "parts"
    with pytest.raises(KeyboardInterrupt):
        run_figure(spec, out)
    run = out / spec.run_name
    assert (run / "checkpoints" / "p0-m00-e000" / "checkpoint.json").exists()
    assert any((run / "frames" / "p0-m00-e000").iterdir()), "the checkpoint's frames are kept"
    states = {s.cell: (s.state, s.iteration) for s in run_status(run)}
    assert states == {"p0-m00-e000": ("checkpointed", 1), "p0-m01-e000": ("not started", None)}
    shown = run_cli(
        [DARTIL, "status", str(run)],
        env={**plain_output, "COLUMNS": "200"},  # (no row wrapped)
    )
    # iterations 0 and 1 of 0, 1, 2, with the figure's metric after each, as in the table
    (cell,) = [s for s in run_status(run) if s.cell == "p0-m00-e000"]
    measured = whole[(whole["method"] == cell.method) & (whole["environment"] == 0)]
    assert cell.progress == pytest.approx(tuple(measured[spec.metric].iloc[:2]), rel=1e-12)
    values = ", ".join(f"{value:.4g}" for value in cell.progress)
    assert f"checkpointed: 2/3 done ({values})" in shown.stdout
    assert "2 cells: 1 done" not in shown.stdout
    assert "2 cells: 1 checkpointed, 1 not started" in shown.stdout
    resumed = run_figure(spec, out, resume=True)
    assert {s.state for s in run_status(run)} == {"done"}
    _flip_last_byte(run / "cells" / "p0-m01-e000.csv")  # what --resume would recompute
    assert [s.state for s in run_status(run)] == ["done", "unsound"]
    assert saves[:3] == [0, 1, 2]  # the resumed cell wrote only iteration 2's state
    assert saves[3:] == [0, 1, 2]  # (then the second cell, whole)
    pd.testing.assert_frame_equal(resumed, whole)
    assert not (run / "checkpoints" / "p0-m00-e000").exists()
    assert not any((run / "frames").iterdir())


#: The real CLI, killed (SIGKILL, by itself: at a known point) right after cell
#: p0-m00-e001 has written its checkpoint of iteration 0.
_KILLED_AFTER_A_CHECKPOINT = """
import os, signal, sys
from dartil.checkpoint import Checkpoint
save = Checkpoint.save
def save_then_die(self, state):
    save(self, state)
    if self.directory.name == "p0-m00-e001" and state.iteration == 0:
        os.kill(os.getpid(), signal.SIGKILL)
Checkpoint.save = save_then_die
from dartil.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_a_driving_run_killed_mid_cell_resumes_to_the_same_table(tmp_path, plain_output):
    """SIGKILL of the real CLI inside a cell, after a checkpoint; --resume finishes it."""
    spec = dataclasses.replace(_tiny_driving_spec(), environments=2)
    whole = run_figure(spec, tmp_path / "whole")
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(spec.to_dict()))
    arguments = ["reproduce", str(spec_file), "--out", str(tmp_path / "parts")]
    killed = subprocess.run(
        [sys.executable, "-c", _KILLED_AFTER_A_CHECKPOINT, *arguments],
        capture_output=True,
        timeout=600,
    )
    assert killed.returncode == -9, killed.stderr
    run = tmp_path / "parts" / spec.run_name
    assert (run / "checkpoints" / "p0-m00-e001" / "checkpoint.json").exists()
    # The killed run's lock files are left, unlocked: the resumed run takes them over.
    assert (run / "running" / "p0-m00-e001.lock").exists()
    assert (run / "checkpoints" / "p0-m00-e001" / "lock").exists()
    assert sorted(p.name for p in (run / "cells").iterdir()) == [
        "p0-m00-e000.csv",
        "p0-m01-e000.csv",
    ]
    result = run_cli(
        [DARTIL, *arguments, "--resume"],
        timeout=600,
        env=plain_output,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "unsound" not in result.stderr
    # The log's lines: the killed cell went on from its checkpoint (iteration 0 read back).
    lines = [line for line in result.stdout.splitlines() if "p0-m00-e001: iteration" in line]
    assert lines[0].startswith(f"{spec.run_name}/p0-m00-e001: iteration 0 done")
    assert lines[0].endswith("(read back)") and not lines[1].endswith("(read back)")
    pd.testing.assert_frame_equal(pd.read_csv(run / "results.csv"), whole)
    assert (
        not any((run / "running").iterdir()) and not (run / "checkpoints" / "p0-m00-e001").exists()
    )


def test_a_finished_cells_leftovers_are_removed_on_resume(tmp_path):
    spec = _tiny_driving_spec()
    run_figure(spec, tmp_path)
    run = tmp_path / spec.run_name
    # As a run stopped between a cell's file and the removal of its checkpoint leaves it.
    (run / "checkpoints" / "p0-m00-e000").mkdir(parents=True)
    (run / "checkpoints" / "p0-m00-e000" / "checkpoint.json").write_text("{}")
    (run / "checkpoints" / "p0-m00-e000" / ".checkpoint.json.x.tmp").write_text("")
    (run / "frames" / "p0-m00-e000").mkdir(parents=True)
    (run / "frames" / "p0-m00-e000" / "observations-x-00000.npy").write_bytes(b"")
    run_figure(spec, tmp_path, resume=True)
    assert not (run / "checkpoints" / "p0-m00-e000").exists()
    assert not (run / "frames" / "p0-m00-e000").exists()


# -- inside a fit -----------------------------------------------------------------------------
def _images(n: int = 150):
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (n, 16, 16), dtype=np.uint8), rng.integers(0, 3, n)


def _cnn(**options):
    from dartil.learners import CNNClassifier

    options = {"epochs": 4, "batch_size": 32, "random_state": 0, "device": "cpu", **options}
    return CNNClassifier(filters=2, kernel_size=3, hidden_units=8, **options)


def _same_weights(a, b) -> None:
    for (name, x), (_, y) in zip(
        a.network_.state_dict().items(), b.network_.state_dict().items(), strict=True
    ):
        assert x.equal(y), name


def _fit_stopped_after(
    checkpoint: Checkpoint, epochs_saved: int, learner, X, y, iteration=1, groups=None
):
    """Fit ``learner`` inside ``checkpoint``'s iteration, interrupted right after it saved
    the progress of ``epochs_saved`` epochs (or steps)."""
    from dartil.checkpoint import FitProgress

    save = FitProgress.save

    def save_then_stop(self, fingerprint, epoch, state, **unit):
        save(self, fingerprint, epoch, state, **unit)
        if epoch == epochs_saved:
            raise KeyboardInterrupt

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(FitProgress, "save", save_then_stop)
        with pytest.raises(KeyboardInterrupt), checkpoint.fitting(iteration):
            learner.fit(X, y) if groups is None else learner.fit(X, y, groups)


@pytest.mark.parametrize(
    "early_stopping, convolution",
    [(False, "direct"), (True, "direct"), (False, "space-to-depth")],
    ids=["epochs", "early-stopping", "space-to-depth"],
)
def test_an_interrupted_fit_goes_on_from_its_last_saved_epoch(
    tmp_path, early_stopping, convolution
):
    """The resumed fit runs only the epochs after the saved one and ends with the
    uninterrupted fit's weights, bit for bit."""
    from dartil.checkpoint import fit_saved

    X, y = _images()
    options = {"early_stopping": early_stopping, "n_iter_no_change": 5}
    options["convolution"] = convolution
    whole = _cnn(**options).fit(X, y)
    checkpoint = Checkpoint(tmp_path, "run", fit_every=0.0)
    _fit_stopped_after(checkpoint, 2, _cnn(**options), X, y)
    assert fit_saved(tmp_path) == (2, "epochs")
    batches = []
    resumed = _cnn(**options)
    batch = resumed._batch
    resumed._batch = lambda images, index: batches.append(len(index)) or batch(images, index)
    with checkpoint.fitting(1):
        resumed.fit(X, y)
    training = 135 if early_stopping else 150  # (the held-out rows' loss is also batched)
    assert sum(batches) == 2 * training + (2 * 15 if early_stopping else 0)
    _same_weights(resumed, whole)
    assert resumed.n_epochs_ == whole.n_epochs_
    # The last epoch is kept until the iteration's state is saved: a stop before that
    # save (during the evaluation) costs no epoch; the fit, run again, trains nothing.
    assert fit_saved(tmp_path) == (4, "epochs")
    batches.clear()
    again = _cnn(**options)
    again._batch = lambda images, index: batches.append(len(index)) or batch(images, index)
    with checkpoint.fitting(1):
        again.fit(X, y)
    assert sum(batches) == 0 and again.n_epochs_ == whole.n_epochs_
    _same_weights(again, whole)


@pytest.mark.parametrize("warm", [False, True], ids=["fresh", "warm-start"])
def test_an_interrupted_step_counted_fit_goes_on_from_its_last_saved_step(tmp_path, warm):
    """The authors' step-counted fit (max_steps, batches drawn by trajectory, the
    accuracy stop), killed after step 13 of 40 was saved, runs only steps 14-40 when
    resumed and ends with the uninterrupted fit's weights and accuracies, bit for bit."""
    from dartil.checkpoint import fit_saved

    X, y = _images(200)
    groups = np.repeat(np.arange(20), 10)
    options = {"max_steps": 40, "batch_size": 16, "held_out_batch": 8, "warm_start": warm}
    options["stop_accuracy"] = (1.0, 1.0)  # (never passed: all 40 steps run)
    start = _cnn(**{**options, "max_steps": 3}).fit(X, y, groups) if warm else None

    def learner():
        fresh = _cnn(**options)
        if warm:  # (the previous iteration's fitted network, as the loop hands it on)
            fresh.network_ = copy.deepcopy(start.network_)
            fresh.classes_, fresh.convolution_ = start.classes_, start.convolution_
        return fresh

    whole = learner().fit(X, y, groups)
    assert whole.n_steps_ == 40
    checkpoint = Checkpoint(tmp_path, "run", fit_every=0.0)
    _fit_stopped_after(checkpoint, 13, learner(), X, y, groups=groups)
    assert fit_saved(tmp_path) == (13, "steps")
    resumed, batches = learner(), []
    batch = resumed._batch
    resumed._batch = lambda images, index: batches.append(len(index)) or batch(images, index)
    with checkpoint.fitting(1):
        resumed.fit(X, y, groups)
    held_out_checks = sum((s - 1) % 20 == 0 for s in range(14, 41))  # (step 21)
    assert sum(batches) == 27 * 16 + held_out_checks * 8
    _same_weights(resumed, whole)
    assert resumed.n_steps_ == 40
    assert (resumed.train_accuracy_, resumed.held_out_accuracy_) == (
        whole.train_accuracy_,
        whole.held_out_accuracy_,
    )
    assert fit_saved(tmp_path) == (40, "steps")  # (the last step is kept)
    other = _cnn(**{**options, "learning_rate": 0.5})  # another fit: not its progress
    with pytest.warns(RuntimeWarning, match="belongs to another fit"), checkpoint.fitting(1):
        other.fit(X, y, groups)


def test_a_step_counted_fit_whose_progress_cannot_be_restored_starts_over(tmp_path):
    """Saved steps whose state fails part-way through its restore (the network and the
    momentum put back, then the batch draws refused, as a state from another numpy would
    be): a warning, and the fit from its first step, to the uninterrupted weights."""
    from dartil.checkpoint import FitProgress

    X, y = _images(120)
    groups = np.repeat(np.arange(12), 10)
    whole = _cnn(**_STEPS).fit(X, y, groups)
    checkpoint = Checkpoint(tmp_path, "run", fit_every=0.0)
    _fit_stopped_after(checkpoint, 2, _cnn(**_STEPS), X, y, groups=groups)
    load = FitProgress.load

    def foreign_draws(self, fingerprint):
        found = load(self, fingerprint)
        assert found is not None and found[0] == 2  # (its own progress, found)
        return found[0], {**found[1], "draws": {"bit_generator": "no such generator"}}

    fresh = _cnn(**_STEPS)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(FitProgress, "load", foreign_draws)
        warned = pytest.warns(RuntimeWarning, match="starts from its first step")
        with warned, checkpoint.fitting(1):
            fresh.fit(X, y, groups)
    _same_weights(fresh, whole)
    assert fresh.n_steps_ == whole.n_steps_ == 3


def test_a_fit_never_trusts_progress_that_is_not_its_own(tmp_path):
    X, y = _images()
    whole = _cnn().fit(X, y)
    checkpoint = Checkpoint(tmp_path, "run", fit_every=0.0)

    def stopped_then_fit(iteration=1, learner=None, data=(X, y), damage=None):
        for left in tmp_path.iterdir():  # (the last call's finished fit)
            left.unlink()
        _fit_stopped_after(checkpoint, 2, _cnn(), X, y)
        if damage is not None:
            damage()
        fresh = learner or _cnn()
        warned = pytest.warns(RuntimeWarning, match="starts from its first epoch")
        with warned as caught, checkpoint.fitting(iteration):
            fresh.fit(*data)
        return fresh, str(caught[0].message)

    fresh, why = stopped_then_fit(iteration=2)  # another iteration's fit
    assert "belongs to another fit" in why
    _same_weights(fresh, whole)
    other = _cnn(learning_rate=0.01)
    _, why = stopped_then_fit(learner=other)  # another learner
    assert "belongs to another fit" in why
    _same_weights(other, _cnn(learning_rate=0.01).fit(X, y))
    flipped = y.copy()
    flipped[7] = (flipped[7] + 1) % 3
    _, why = stopped_then_fit(data=(X, flipped))  # other labels
    assert "belongs to another fit" in why

    def flip_a_byte():
        data = bytearray((tmp_path / "fit.pt").read_bytes())
        data[len(data) // 2] ^= 0xFF
        (tmp_path / "fit.pt").write_bytes(bytes(data))

    fresh, why = stopped_then_fit(damage=flip_a_byte)
    assert "does not match its checksum" in why
    _same_weights(fresh, whole)
    fresh, why = stopped_then_fit(damage=lambda: (tmp_path / "fit.pt").unlink())
    assert "fit.pt is gone" in why
    _same_weights(fresh, whole)


_EPOCHS = {"epochs": 3}
#: The authors' step-counted fit (fig4-300-authors' kind), small.
_STEPS = {"max_steps": 3, "batch_size": 8, "held_out_batch": 4, "stop_accuracy": (1.0, 1.0)}


@pytest.mark.parametrize(
    "options, unit", [(_EPOCHS, "epoch"), (_STEPS, "step")], ids=["epochs", "steps"]
)
def test_a_cell_stopped_inside_a_fit_goes_on_from_the_saved_epoch(
    tmp_path, monkeypatch, options, unit
):
    """The figure runner: a driving cell interrupted in iteration 1's fit, after epoch
    (or step) 1 of 3 was saved, resumes inside that fit, to the uninterrupted table."""
    from dartil.checkpoint import FitProgress

    base = _tiny_driving_spec()
    panel = dataclasses.replace(base.panels[0], learner_options=options)
    spec = dataclasses.replace(base, panels=(panel,))
    whole = run_figure(spec, tmp_path / "whole")
    monkeypatch.setattr(FitProgress, "due", lambda self: True)
    save, load, loaded = FitProgress.save, FitProgress.load, []

    def save_then_stop(self, fingerprint, epoch, state, **unit):
        save(self, fingerprint, epoch, state, **unit)
        if self.key.endswith("p0-m00-e000/1") and epoch == 1:
            raise KeyboardInterrupt

    def recording_load(self, fingerprint):
        found = load(self, fingerprint)
        loaded.append((self.key.rsplit("/", 2)[1:], None if found is None else found[0]))
        return found

    monkeypatch.setattr(FitProgress, "save", save_then_stop)
    monkeypatch.setattr(FitProgress, "load", recording_load)
    out = tmp_path / "parts"
    with pytest.raises(KeyboardInterrupt):
        run_figure(spec, out)
    cell = out / spec.run_name / "checkpoints" / "p0-m00-e000"
    assert sorted(p.name for p in cell.iterdir()) == [
        "checkpoint.json",
        "fit.json",
        "fit.pt",
        "state-0000.pkl",
    ]
    run = out / spec.run_name
    assert {s.cell: s.fit_saved for s in run_status(run)} == {
        "p0-m00-e000": (1, f"{unit}s"),
        "p0-m01-e000": None,
    }
    shown = run_cli([DARTIL, "status", str(run)], env={"COLUMNS": "200"})
    assert "checkpointed: 1/3 done" in shown.stdout
    assert f"next fit: 1 {unit} saved" in shown.stdout
    loaded.clear()
    resumed = run_figure(spec, out, resume=True)
    assert loaded[0] == (["p0-m00-e000", "1"], 1)  # iteration 1's fit, after epoch 1
    pd.testing.assert_frame_equal(resumed, whole)


def test_a_run_key_leaves_object_addresses_out():
    """Two objects of one class (two addresses, as two processes give) name one run."""
    from dartil.checkpoint import address_free_repr, run_key

    class Expert:  # (repr: <...Expert object at 0x7f...>)
        pass

    first, second = Expert(), Expert()
    assert repr(first) != repr(second) and " at 0x" in repr(first)
    assert address_free_repr(first) == address_free_repr(second)
    assert " at 0x" not in address_free_repr(first) and "Expert object" in address_free_repr(first)
    assert run_key(supervisor=first, seed=0) == run_key(seed=0, supervisor=second)
    assert run_key(supervisor=first, seed=0) != run_key(supervisor=first, seed=1)


def test_a_loop_state_pickled_flat_by_an_older_dartil_loads_into_its_carried_form():
    """Before :class:`dartil.loop_state.Carried`, a LoopState kept the loop's twelve
    carried fields flat beside its own, pickled as ``dartil.checkpoint.LoopState``."""
    import pickle

    from dartil.loop_state import Carried, LoopState

    carried = dict(
        dataset="the aggregate",
        fitted="theta",
        estimate=0.25,
        demonstrations=7,
        extra_rollouts=2,
        supervisor_return=10.0,
        random_return=1.0,
        normalization="supervisor",
    )
    flat = object.__new__(LoopState)
    flat.__dict__.update(
        iteration=3,
        history=["r0"],
        **carried,
        data_dir="frames",
        times=("t0",),
        held_out=(("x", "y"),),
    )  # (one from before the actor, the gate and the tally: they were added later)
    older = pickle.dumps(flat).replace(b"dartil.loop_state", b"dartil.checkpoint")
    assert b"dartil.checkpoint" in older and b"carried" not in older
    state = pickle.loads(older)
    assert isinstance(state, LoopState)
    assert (state.iteration, state.history, state.data_dir, state.times) == (
        3,
        ["r0"],
        "frames",
        ("t0",),
    )
    assert state.carried == Carried(**carried, held_out=[("x", "y")])
    assert state.dataset == "the aggregate"
    assert pickle.loads(pickle.dumps(state)) == state  # (the new form round-trips)


def test_a_checkpoint_of_an_older_dartil_finds_its_classes_where_they_moved(tmp_path):
    """The frame files' class lived in ``dartil.frames`` before the dataset package: a
    state that names it there unpickles, to the frames as they were."""
    import io
    import pickle

    from dartil.checkpoint import _Unpickler
    from dartil.data.frames import FrameFile

    np.save(tmp_path / "a.npy", np.arange(12, dtype=np.uint8).reshape(3, 2, 2))
    data = pickle.dumps({"frames": FrameFile(tmp_path / "a.npy")}, protocol=2)
    older = data.replace(b"dartil.data.frames\n", b"dartil.frames\n")
    assert older != data
    with pytest.raises(ModuleNotFoundError, match=r"dartil\.frames"):
        pickle.loads(older)
    frames = _Unpickler(io.BytesIO(older)).load()["frames"]
    assert isinstance(frames, FrameFile)
    np.testing.assert_array_equal(np.asarray(frames), np.arange(12).reshape(3, 2, 2))
