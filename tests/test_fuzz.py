"""Fuzzed inputs (Hypothesis): spec JSON, cell files, checkpoints, dataset files and
command lines. Every case ends in a one-line error of the kinds dartil names, a named
recomputation, or the same result as the intact file; never a traceback of another
kind, a hang, or a silent wrong result. A few hundred cases run by default; the ``slow``
mark runs many more (docs: the counts by kind)."""

import json
import warnings
from functools import partial

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sklearn.svm import LinearSVC

import dartil
from dartil.data.file import DatasetFileError
from dartil.experiments.cells import CellError, read_cell, write_cell
from dartil.experiments.specs import FigureSpec, figure_spec
from dartil.train import history_frame

#: Cases per kind in the default run, and under the slow mark.
FAST, SLOW = 60, 600
_SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _paths(value, prefix=()):
    """Every (path, leaf) of a JSON value."""
    if isinstance(value, dict):
        for key, inner in value.items():
            yield from _paths(inner, (*prefix, key))
    elif isinstance(value, list):
        for i, inner in enumerate(value):
            yield from _paths(inner, (*prefix, i))
    yield prefix, value


def _set(value, path, new):
    if not path:
        return new
    copy = json.loads(json.dumps(value))
    node = copy
    for step in path[:-1]:
        node = node[step]
    node[path[-1]] = new
    return copy


VALID_SPEC = figure_spec("fig2", "quick").to_dict()
SPEC_PATHS = [p for p, _ in _paths(VALID_SPEC)]


def _mutated_spec(draw):
    path = draw(st.sampled_from(SPEC_PATHS))
    return _set(VALID_SPEC, path, draw(JSON))


@st.composite
def specs(draw):
    return _mutated_spec(draw) if draw(st.booleans()) else draw(JSON)


def _spec_case(data):
    try:
        spec = FigureSpec.from_dict(data)
    except (ValueError, TypeError) as error:
        assert "\n" not in str(error) and str(error)
        return "refused"
    # Accepted: a real spec, which round-trips.
    assert FigureSpec.from_dict(json.loads(json.dumps(spec.to_dict(), default=str))) is not None
    return "accepted"


@settings(max_examples=FAST, **_SETTINGS)
@given(specs())
def test_fuzzed_spec_json_is_refused_in_one_line_or_accepted(data):
    _spec_case(data)


@pytest.mark.slow
@settings(max_examples=SLOW, **_SETTINGS)
@given(specs())
def test_fuzzed_spec_json_slow(data):
    _spec_case(data)


# -- cell files -----------------------------------------------------------------------------
CELL = pd.DataFrame({"iteration": range(4), "reward": [0.5, 1.25, np.nan, 3.0]})


def _damaged(data: bytes, draw) -> bytes:
    kind = draw(st.sampled_from(["truncate", "flip", "insert", "replace-line"]))
    if kind == "truncate":
        return data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    if kind == "flip":
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + bytes([data[i] ^ (1 << draw(st.integers(0, 7)))]) + data[i + 1 :]
    if kind == "insert":
        i = draw(st.integers(0, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=16)) + data[i:]
    lines = data.split(b"\n")
    i = draw(st.integers(0, len(lines) - 1))
    lines[i] = json.dumps(draw(JSON)).encode()
    return b"\n".join(lines)


def _cell_case(tmp_path, draw):
    path = tmp_path / "p0-m00-e000.csv"
    write_cell(path, CELL, "digest")
    intact = path.read_bytes()
    damaged = _damaged(intact, draw)
    path.write_bytes(damaged)
    try:
        frame = read_cell(path, "digest", 4)
    except CellError as error:
        assert "\n" not in str(error)
        return
    # Read back: only where the rows are the intact ones (a flip in the header's JSON
    # whitespace, say, changes nothing that is checked).
    pd.testing.assert_frame_equal(frame, CELL.astype(frame.dtypes.to_dict()), check_dtype=False)


@pytest.mark.parametrize("header", ["[1, 2]", "5", '"text"', "null"])
def test_a_cell_header_of_another_json_type_is_refused(tmp_path, header):
    from dartil.experiments.cells import _MAGIC

    path = tmp_path / "p0-m00-e000.csv"
    path.write_text(_MAGIC + header + "\niteration\n0\n")
    with pytest.raises(CellError, match="not a JSON object"):  # (was an AttributeError)
        read_cell(path, "digest", 1)


@settings(max_examples=FAST, **_SETTINGS)
@given(st.data())
def test_fuzzed_cell_files_are_refused_or_read_intact(tmp_path, data):
    _cell_case(tmp_path, data.draw)


@pytest.mark.slow
@settings(max_examples=SLOW, **_SETTINGS)
@given(st.data())
def test_fuzzed_cell_files_slow(tmp_path, data):
    _cell_case(tmp_path, data.draw)


# -- dataset files --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def grid():
    make = partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)
    return make, dartil.TabularSupervisor.from_env(make())


@pytest.fixture(scope="module")
def dataset_bytes(grid, tmp_path_factory):
    make, supervisor = grid
    run = dartil.train(
        make,
        supervisor,
        LinearSVC(),
        dartil.DART(0.5, estimation_rollouts=2),
        iterations=1,
        batch_size=2,
        eval_rollouts=2,
    )
    path = tmp_path_factory.mktemp("data") / "d.zip"
    run.data.save(path)
    return path.read_bytes(), run.data


def _dataset_case(tmp_path, draw, dataset_bytes):
    intact, data = dataset_bytes
    path = tmp_path / "d.zip"
    path.write_bytes(_damaged(intact, draw))
    try:
        back = dartil.Dataset.load(path)
    except DatasetFileError as error:
        assert "\n" not in str(error).strip()
        return
    for name in ("observations", "labels", "actions", "rewards", "episode_return"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))


@settings(max_examples=FAST, **_SETTINGS)
@given(st.data())
def test_fuzzed_dataset_files_are_refused_or_read_intact(tmp_path, dataset_bytes, data):
    _dataset_case(tmp_path, data.draw, dataset_bytes)


@pytest.mark.slow
@settings(max_examples=SLOW, **_SETTINGS)
@given(st.data())
def test_fuzzed_dataset_files_slow(tmp_path, dataset_bytes, data):
    _dataset_case(tmp_path, data.draw, dataset_bytes)


# -- checkpoints ----------------------------------------------------------------------------
def _checkpointed_run(grid, directory):
    make, supervisor = grid
    return dartil.train(
        make,
        supervisor,
        LinearSVC(),
        dartil.BehaviorCloning(),
        iterations=2,
        batch_size=2,
        eval_rollouts=2,
        checkpoint=directory,
    )


@pytest.fixture(scope="module")
def checkpointed(grid, tmp_path_factory):
    """A finished run's checkpoint directory (its files' bytes) and its history."""
    directory = tmp_path_factory.mktemp("ck")
    run = _checkpointed_run(grid, directory)
    files = {p.name: p.read_bytes() for p in directory.iterdir() if p.is_file()}
    return files, run.history


def _checkpoint_case(tmp_path, draw, checkpointed, grid):
    files, history = checkpointed
    directory = tmp_path / "ck"
    directory.mkdir(exist_ok=True)
    for p in directory.iterdir():
        p.unlink()
    damaged = draw(st.sampled_from(sorted(n for n in files if n != "lock")))
    for name, content in files.items():
        (directory / name).write_bytes(_damaged(content, draw) if name == damaged else content)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            run = _checkpointed_run(grid, directory)
        except ValueError as error:  # a damaged key reads as another run's: refused, kept
            assert "another run" in str(error) and "\n" not in str(error)
            return
    # Resumed from a sound file, or recomputed with a warning naming why: the same history
    # (compared as frames: NaN equals NaN there, not in the records' == once unpickled).
    pd.testing.assert_frame_equal(history_frame(run.history), history_frame(history))
    for warning in caught:
        assert "\n" not in str(warning.message)


@settings(max_examples=FAST // 2, **_SETTINGS)
@given(st.data())
def test_fuzzed_checkpoints_resume_or_recompute_the_same_run(tmp_path, checkpointed, grid, data):
    _checkpoint_case(tmp_path, data.draw, checkpointed, grid)


@pytest.mark.slow
@settings(max_examples=SLOW // 3, **_SETTINGS)
@given(st.data())
def test_fuzzed_checkpoints_slow(tmp_path, checkpointed, grid, data):
    _checkpoint_case(tmp_path, data.draw, checkpointed, grid)


# -- command lines --------------------------------------------------------------------------
WORDS = [
    "train",
    "reproduce",
    "compare",
    "status",
    "expert",
    "--env",
    "--method",
    "--epsilon",
    "--iterations",
    "--batch-size",
    "--seed",
    "--learner",
    "--backend",
    "--workers",
    "--scale",
    "-1",
    "0",
    "2",
    "1e9",
    "nan",
    "inf",
    "dart",
    "fig1",
    "Pendulum-v1",
    "--method-arg",
    "x=1",
    "--out",
    "",
    "--resume",
    "--protocol",
    "authors",
]


def _command_line_case(capsys, words):
    from dartil.cli import build_parser

    try:
        build_parser().parse_args(words)
    except SystemExit as stop:
        err = capsys.readouterr().err.strip()
        assert stop.code in (0, 2)
        if stop.code == 2:
            assert err.startswith("dartil: error:") and "\n" not in err, err


@settings(max_examples=FAST, **_SETTINGS)
@given(st.lists(st.sampled_from(WORDS) | st.text(max_size=6), max_size=8))
def test_fuzzed_command_lines_parse_or_fail_in_one_line(capsys, words):
    _command_line_case(capsys, words)


@pytest.mark.slow
@settings(max_examples=SLOW, **_SETTINGS)
@given(st.lists(st.sampled_from(WORDS) | st.text(max_size=6), max_size=8))
def test_fuzzed_command_lines_slow(capsys, words):
    _command_line_case(capsys, words)
