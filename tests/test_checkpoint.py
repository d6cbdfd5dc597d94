"""train(checkpoint=...) and the figure runner's cells go on after an interruption, exactly."""

from __future__ import annotations

import dataclasses
import json
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from sklearn.svm import LinearSVC

import dartil  # noqa: F401  (registers the envs)
from dartil.checkpoint import Checkpoint
from dartil.data import STEP_FIELDS
from dartil.experiments.runner import run_figure
from dartil.methods import DART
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


def _train(**options):
    options = {"iterations": ITERATIONS, "batch_size": 4, "seed": 1, **options}
    return train(MAKE, SUPERVISOR, LinearSVC(), DART(), **options)


def _same_run(a, b) -> None:
    pd.testing.assert_frame_equal(a.history_frame(), b.history_frame())
    for name in STEP_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a.data, name)), getattr(b.data, name))
    states = np.asarray(b.data.observations)
    np.testing.assert_array_equal(a.learner.predict(states), b.learner.predict(states))


def _interrupted(tmp_path: Path, after: int, **options) -> Path:
    directory = tmp_path / "checkpoint"
    with pytest.raises(Stop):
        _train(checkpoint=directory, callbacks=[_stop_after(after)], **options)
    return directory


@pytest.mark.parametrize("on_disk", [False, True])
def test_a_resumed_run_is_the_uninterrupted_run(tmp_path, on_disk):
    options = {"data_dir": tmp_path / "frames"} if on_disk else {}
    whole = _train()
    directory = _interrupted(tmp_path, 2, **options)
    assert json.loads((directory / "checkpoint.json").read_text())["iteration"] == 2
    seen = []
    note = [lambda r, t: seen.append(r.iteration)]
    resumed = _train(checkpoint=directory, callbacks=note, **options)
    assert seen == [3, 4, 5]  # only the iterations after the checkpoint ran
    _same_run(resumed, whole)
    # Called once more, the finished run comes back whole without running anything.
    again = _train(checkpoint=directory, callbacks=note, **options)
    assert seen == [3, 4, 5]
    _same_run(again, whole)
    assert list(directory.glob("state-*.pkl")) == [directory / "state-0005.pkl"]


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda d: _truncate(next(d.glob("state-*.pkl"))), "does not match its checksum"),
        (lambda d: (d / "checkpoint.json").write_text("{"), "unreadable"),
        (lambda d: _truncate(_first_frame_file(d)), "has changed"),
        (lambda d: _first_frame_file(d).unlink(), "is gone"),
    ],
    ids=["state truncated", "record broken", "frames edited", "frames gone"],
)
def test_an_unsound_checkpoint_is_reported_and_the_run_starts_over(tmp_path, damage, reason):
    frames = tmp_path / "frames"
    directory = _interrupted(tmp_path, 1, data_dir=frames)
    damage(directory)
    seen = []
    with pytest.warns(RuntimeWarning, match=reason):
        resumed = _train(
            checkpoint=directory, data_dir=frames, callbacks=[lambda r, t: seen.append(1)]
        )
    assert len(seen) == ITERATIONS + 1
    _same_run(resumed, _train())


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _first_frame_file(directory: Path) -> Path:
    record = json.loads((directory / "checkpoint.json").read_text())
    return Path(next(iter(record["frames"])))


def test_another_runs_checkpoint_is_refused(tmp_path):
    directory = _interrupted(tmp_path, 1)
    with pytest.raises(ValueError, match="checkpoint of another run"):
        _train(checkpoint=directory, seed=2)
    with pytest.raises(ValueError, match="checkpoint of another run"):
        _train(checkpoint=directory, batch_size=5)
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
    dart = [m for m in panel.methods if m.method == "dart"]
    return dataclasses.replace(
        spec, panels=(dataclasses.replace(panel, methods=tuple(dart)),), environments=1
    )


def test_a_driving_cell_goes_on_from_its_checkpoint(tmp_path, monkeypatch):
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
    resumed = run_figure(spec, out, resume=True)
    assert saves == [0, 1, 2]  # the resumed run wrote only iteration 2's state
    pd.testing.assert_frame_equal(resumed, whole)
    assert not (run / "checkpoints" / "p0-m00-e000").exists()
    assert not any((run / "frames").iterdir())
