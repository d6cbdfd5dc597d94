"""LeRobotDataset v3.0 export and import (issue 49): the layout, the schema, the round
trip, videos of image observations, anyone's dataset, the CLI, and bad input."""

from __future__ import annotations

import json
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli

import dartil

pq = pytest.importorskip("pyarrow.parquet")

_STEPS = ("observations", "labels", "actions", "actors", "iterations", "episodes", "steps")
_EPISODES = ("index", "iteration", "length", "seed", "return", "final_observations")


@pytest.fixture(scope="module")
def kept_run(make_grid, grid_supervisor):
    """DART on the Grid World, every 3rd step kept: episodes whose rows are fewer than
    their length, steps of several iterations."""
    return dartil.train(
        make_grid, grid_supervisor, LinearSVC(), dartil.DART(0.5), iterations=2, batch_size=3,
        eval_rollouts=2, seed=0, subsample=3,
    )  # fmt: skip


def test_the_layout_and_schema_are_lerobots(kept_run, tmp_path):
    data = kept_run.data
    root = data.to_lerobot(tmp_path / "grid", fps=5, task="reach the goal")
    parts = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
    parts += ("meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet")
    for part in parts:
        assert (root / part).is_file(), part
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5
    assert info["total_episodes"] == data.n_episodes and info["total_frames"] == len(data)
    assert info["splits"] == {"train": f"0:{data.n_episodes}"} and info["video_path"] is None
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][name] == {"dtype": "int64" if name != "timestamp" else "float32",
                                          "shape": [1], "names": None}  # fmt: skip
    assert info["features"]["observation.state"]["shape"] == [2]
    assert info["features"]["action"]["dtype"] == "int64"
    table = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    assert set(table) == set(info["features"])
    # Frames are contiguous per episode at fps: frame_index counts the kept steps.
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    first = episodes["dataset_from_index"][1], episodes["dataset_to_index"][1]
    assert table["frame_index"][first[0] : first[1]] == list(range(first[1] - first[0]))
    assert table["timestamp"][first[0] + 2] == pytest.approx(2 / 5)
    assert (
        episodes["tasks"][0] == ["reach the goal"] and episodes["length"][1] == first[1] - first[0]
    )
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pandas()
    assert tasks.loc["reach the goal", "task_index"] == 0
    # stats.json by hand: the actor column is 0 (supervisor) at every step of DART.
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["actor"] == {"min": [0.0], "max": [0.0], "mean": [0.0], "std": [0.0],
                              "count": [len(data)]}  # fmt: skip
    rewards = np.asarray(data.rewards)
    assert stats["next.reward"]["mean"][0] == pytest.approx(rewards.mean())
    assert all(table["intervention"])  # (the supervisor acted at every step)


def test_a_dartil_export_comes_back_as_it_was(kept_run, tmp_path):
    data = kept_run.data
    back = dartil.Dataset.from_lerobot(data.to_lerobot(tmp_path / "grid"))
    order = np.concatenate(data.episode_rows())  # (LeRobot's rows: episode by episode)
    for name in (*_STEPS, "rewards", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name)[order], name)
    for name in _EPISODES:
        np.testing.assert_array_equal(
            getattr(back, f"episode_{name}"), getattr(data, f"episode_{name}"), name
        )
    np.testing.assert_array_equal(back.episode_epsilon, data.episode_epsilon)
    np.testing.assert_array_equal(back.infos["state"], data.infos["state"][order])
    assert back.source == data.source
    assert len(back) < int(back.episode_length.sum())  # (only the kept steps)


def test_a_gated_run_marks_its_interventions(make_grid, grid_supervisor, tmp_path):
    run = dartil.train(make_grid, grid_supervisor, LinearSVC(), dartil.HGDAgger(),
                       iterations=2, batch_size=3, eval_rollouts=2, seed=0)  # fmt: skip
    root = run.data.to_lerobot(tmp_path / "gated")
    table = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    assert all(table["intervention"]) and len(table["index"]) == run.history[-1].samples


def test_image_observations_go_to_one_video(tmp_path):
    """The driving sim's frames: an AV1 mp4 (lossy: close, not equal), the labels exact."""
    pytest.importorskip("av")
    from dartil.supervisors import make_supervisor

    make = partial(gym.make, "dartil/Driving-v0", image_size=24, pixels_per_meter=1.0)
    run = dartil.train(make, make_supervisor("planner", make), _Flat(), dartil.BehaviorCloning(),
                       iterations=1, batch_size=1, eval_rollouts=1, seed=0)  # fmt: skip
    data = run.data
    root = data.to_lerobot(tmp_path / "drive", fps=10)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"]["observation.image"]["dtype"] == "video"
    assert (root / "videos/observation.image/chunk-000/file-000.mp4").stat().st_size > 0
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["videos/observation.image/to_timestamp"][-1] == pytest.approx(len(data) / 10)
    back = dartil.Dataset.from_lerobot(root)
    order = np.concatenate(data.episode_rows())
    assert back.observations.shape == data.observations.shape
    error = np.abs(back.observations.astype(int) - data.observations[order].astype(int))
    assert error.mean() < 8  # (AV1 at crf 30 on 24 x 24 frames)
    np.testing.assert_array_equal(back.labels, data.labels[order])


class _Flat:
    """A classifier of flattened frames (a stand-in for the CNN: quick)."""

    def fit(self, x, y):
        self.action = int(np.bincount(np.asarray(y)).argmax())
        self.classes_ = np.unique(y)
        return self

    def predict(self, x):
        return np.full(len(x), self.action)

    def get_params(self, deep=True):
        return {}

    def set_params(self, **params):
        return self


def test_anyones_dataset_reads_with_its_actions_as_labels(kept_run, tmp_path):
    """A dataset without dartil's columns (as LeRobot's own recordings): its action is the
    label, every step the supervisor's, iteration 0, the episodes LeRobot's."""
    import pyarrow as pa

    root = kept_run.data.to_lerobot(tmp_path / "theirs")
    for part in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        table = pq.read_table(root / part)
        keep = [c for c in table.column_names if not c.startswith(("dartil.", "info."))]
        keep = [c for c in keep if c not in ("executed_action", "actor")]
        pq.write_table(pa.table({c: table[c] for c in keep}), root / part)
    info = json.loads((root / "meta/info.json").read_text())
    info.pop("dartil")
    (root / "meta/info.json").write_text(json.dumps(info))
    back = dartil.Dataset.from_lerobot(root)
    data = kept_run.data
    order = np.concatenate(data.episode_rows())
    np.testing.assert_array_equal(back.labels, data.labels[order])
    np.testing.assert_array_equal(back.actions, back.labels)
    assert (back.iterations == 0).all() and (back.actors == 0).all()
    assert list(back.episode_index) == list(range(data.n_episodes))
    rewards = np.asarray(data.rewards)[order]
    assert back.episode_return[0] == pytest.approx(rewards[: data.episode_rows()[0].size].sum())


def test_bad_exports_and_imports_say_why_and_leave_nothing(kept_run, tmp_path, monkeypatch):
    data = kept_run.data
    with pytest.raises(ValueError, match="fps must be a positive number"):
        data.to_lerobot(tmp_path / "a", fps=0)
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError, match="exists"):
        data.to_lerobot(tmp_path / "taken")
    import dartil.data.lerobot as lerobot

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(lerobot, "_write_meta", broken)
    with pytest.raises(OSError, match="disk full"):
        data.to_lerobot(tmp_path / "half")
    assert not (tmp_path / "half").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # (no staging left)
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"no meta/info\.json"):
        dartil.Dataset.from_lerobot(tmp_path / "taken")
    root = data.to_lerobot(tmp_path / "old")
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match=r"of version 'v2\.1'; dartil reads v3\.0"):
        dartil.Dataset.from_lerobot(root)


def test_the_cli_exports_and_imports_lerobot(kept_run, tmp_path):
    saved = kept_run.data.save(tmp_path / "grid.data")
    out = tmp_path / "lerobot"
    exported = run_cli([DARTIL, "dataset", "export", saved, "--format", "lerobot", "--to", out,
                        "--fps", "4", "--task", "reach the goal"])  # fmt: skip
    assert exported.returncode == 0, exported.stderr
    assert "written as a LeRobot dataset (v3.0)" in exported.stdout
    imported = run_cli([DARTIL, "dataset", "import", out, "--format", "lerobot", "--out",
                        tmp_path / "back.data"])  # fmt: skip
    assert imported.returncode == 0, imported.stderr
    back = dartil.Dataset.load(tmp_path / "back.data")
    assert len(back) == len(kept_run.data)
    again = run_cli([DARTIL, "dataset", "export", saved, "--format", "lerobot", "--to", out])
    assert again.returncode != 0 and "exists" in again.stderr and "Traceback" not in again.stderr


def test_a_rollout_renders_as_an_mp4_in_real_time(tmp_path):
    """`dartil render --out x.mp4`: an H.264 video of every frame (T + 1 of them) at the
    env's own rate, read back frame for frame."""
    pytest.importorskip("av")
    from dartil.video import read_video, write_video

    out = tmp_path / "rollout.mp4"
    result = run_cli([DARTIL, "render", "gridworld", "--out", out, "--steps", "12"])
    assert result.returncode == 0, result.stderr
    frames = read_video(out)
    assert len(frames) == 13 and frames.shape[3] == 3
    gray = np.tile(np.arange(0, 240, 16, dtype=np.uint8), (3, 15, 1))  # 3 frames of 15 x 15
    written = write_video(tmp_path / "g.mp4", gray, fps=5)
    back = read_video(written)
    assert back.shape == (3, 16, 16, 3)  # (odd sides padded to even, as yuv420p needs)
    assert np.abs(back[:, :15, :15, 0].astype(int) - gray).mean() < 6
    with pytest.raises(ValueError, match="fps must be a positive number"):
        write_video(tmp_path / "bad.mp4", gray, fps=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.mp4", "rollout.mp4"]


def test_a_minari_export_carries_its_reference_scores(kept_run, tmp_path, grid_supervisor):
    """`dataset export --format minari --supervisor tabular`: the supervisor's and a random
    policy's mean returns are Minari's reference scores (its normalised score then reads
    a return as dartil's "random" normalisation does), and the eval env is recorded."""
    minari = pytest.importorskip("minari")
    import os

    saved = kept_run.data.save(tmp_path / "grid.data")
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    result = run_cli([DARTIL, "dataset", "export", saved, "--format", "minari", "--to",
                      "me/grid-v0", "--supervisor", "tabular", "--reference-episodes", "20"],
                     env=env)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "reference scores" in " ".join(result.stdout.split())
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "minari")
    try:
        dataset = minari.load_dataset("me/grid-v0")
        low, high = (
            dataset.storage.metadata["ref_min_score"],
            dataset.storage.metadata["ref_max_score"],
        )
        assert dataset.storage.metadata.get("eval_env_spec")
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    assert low < high
    from dartil.evaluation import reference_returns

    make = partial(gym.make, "dartil/GridWorld-v0", **kept_run.data.source["env_kwargs"])
    assert (low, high) == pytest.approx(reference_returns(grid_supervisor, make, 20))
    bad = run_cli([DARTIL, "dataset", "export", saved, "--format", "lerobot", "--to",
                   tmp_path / "x", "--supervisor", "tabular"])  # fmt: skip
    assert bad.returncode != 0 and "applies to --format minari" in bad.stderr


def test_a_damaged_lerobot_dataset_is_a_one_line_error(kept_run, tmp_path):
    data = kept_run.data
    root = data.to_lerobot(tmp_path / "grid")
    part = root / "data/chunk-000/file-000.parquet"
    whole = part.read_bytes()
    part.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match=r"file-000\.parquet is not a readable parquet file"):
        dartil.Dataset.from_lerobot(root)
    part.write_bytes(whole)
    info = root / "meta/info.json"
    text = info.read_text()
    info.write_text(text[:40])
    with pytest.raises(ValueError, match=r"info\.json is not valid JSON"):
        dartil.Dataset.from_lerobot(root)
    info.write_text(json.dumps({**json.loads(text), "total_frames": len(data) + 5}))
    with pytest.raises(ValueError, match=r"its info\.json says"):
        dartil.Dataset.from_lerobot(root)
    (root / "meta/episodes/chunk-000/file-000.parquet").unlink()
    with pytest.raises(ValueError, match="holds no meta/episodes"):
        dartil.Dataset.from_lerobot(root)
    broken = run_cli([DARTIL, "dataset", "import", root, "--format", "lerobot", "--out",
                      tmp_path / "x.data"])  # fmt: skip
    assert broken.returncode != 0 and "Traceback" not in broken.stderr
    assert len(broken.stderr.strip().splitlines()) == 1


def test_a_video_that_lost_frames_is_named(tmp_path):
    pytest.importorskip("av")
    from dartil.data.lerobot import _read_video
    from dartil.video import write_video

    path = write_video(tmp_path / "v.mp4", np.zeros((4, 8, 8), np.uint8), fps=10)
    with pytest.raises(ValueError, match="holds 4 frames, the data 9"):
        _read_video(path, 9, (8, 8))
    (tmp_path / "w.mp4").write_bytes(b"not a video")
    with pytest.raises(ValueError, match="is not a readable video"):
        _read_video(tmp_path / "w.mp4", 1, (8, 8))


def test_evaluate_and_render_write_a_video_beside_the_gif(tmp_path, make_grid, grid_supervisor):
    pytest.importorskip("av")
    import os
    import stat

    from dartil.video import read_video

    result = run_cli([DARTIL, "render", "gridworld", "--out", tmp_path / "r.gif", "--video",
                      tmp_path / "r.mp4", "--steps", "8"])  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert len(read_video(tmp_path / "r.mp4")) == 9 and (tmp_path / "r.gif").stat().st_size
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE((tmp_path / "r.mp4").stat().st_mode) == 0o666 & ~umask
    run = dartil.train(make_grid, grid_supervisor, LinearSVC(), dartil.BehaviorCloning(),
                       iterations=1, batch_size=2, eval_rollouts=1, seed=0)  # fmt: skip
    run.save(tmp_path / "policy")
    shown = run_cli([DARTIL, "evaluate", tmp_path / "policy", "--episodes", "2", "--video",
                     tmp_path / "p.mp4"])  # fmt: skip
    assert shown.returncode == 0, shown.stderr
    assert len(read_video(tmp_path / "p.mp4")) >= 2 and "p.mp4" in shown.stdout


def test_a_runs_minari_export_carries_the_runs_own_reference_scores(
    tmp_path, monkeypatch, make_grid, grid_supervisor
):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    run = dartil.train(make_grid, grid_supervisor, LinearSVC(), dartil.DAgger(), iterations=1,
                       batch_size=2, eval_rollouts=2, seed=0, normalization="random")  # fmt: skip
    run.to_minari("me/run-v0", env=make_grid().spec)
    metadata = minari.load_dataset("me/run-v0").storage.metadata
    assert metadata["ref_max_score"] == pytest.approx(run.supervisor_return)
    assert metadata["ref_min_score"] == pytest.approx(run.random_return)
    assert metadata.get("eval_env_spec")
