"""dartil datasets in LeRobot's format (LeRobotDataset v3.0), and back.

:func:`to_lerobot` writes the layout LeRobot's ``LeRobotDataset(repo_id, root=...)``
reads, with pyarrow for the parquet files and PyAV for the videos (the ``dartil[lerobot]``
extra; LeRobot itself is not needed)::

    root/meta/info.json                             codebase_version "v3.0", fps, features
    root/meta/stats.json                            min, max, mean, std, count per feature
    root/meta/tasks.parquet                         the task, task_index 0
    root/meta/episodes/chunk-000/file-000.parquet   per episode: length, rows, video span
    root/data/chunk-000/file-000.parquet            one row per step
    root/videos/observation.image/chunk-000/file-000.mp4   image observations only

Per step (a row): ``observation.state`` (vector observations; images go to the
``observation.image`` video), ``action`` (the supervisor's label, the training target, as
LeRobot's policies learn it), ``executed_action`` (what the env got), ``next.reward``,
``next.done``, ``intervention`` (whether the supervisor acted: the flag of LeRobot's
human-in-the-loop datasets; every step of a BC or DART dataset, a gated method's takeovers
only), ``actor``, and LeRobot's own ``timestamp`` (frame_index / fps), ``frame_index``
(the step's place in its episode: t where every step is kept, dartil's t in
``dartil.step``),
``episode_index`` (0, 1, ... in the dataset's episode order), ``index`` and
``task_index``; and dartil's ``dartil.iteration`` and ``dartil.episode`` (the episode's
key), so that :func:`from_lerobot` gives a dartil export back as it was (but for the
images, which the video codec stores lossily, and image episodes' final observations,
which LeRobot has no place for: the last frame stands in).

:func:`from_lerobot` also reads anyone's v3.0 dataset of vector observations: labels are
its ``action``, every step the supervisor's, the iteration 0.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dartil.files import atomic_write_text
from dartil.plugins import import_extra
from dartil.rollout import Actor, Purpose
from dartil.video import read_video, rgb, write_video

__all__ = ["CODEBASE_VERSION", "from_lerobot", "to_lerobot"]

#: The LeRobotDataset format version written and read.
CODEBASE_VERSION = "v3.0"
_DATA = "data/chunk-000/file-000.parquet"
_EPISODES = "meta/episodes/chunk-000/file-000.parquet"
_VIDEO_KEY = "observation.image"
_VIDEO = f"videos/{_VIDEO_KEY}/chunk-000/file-000.mp4"


def _is_image(observations: np.ndarray) -> bool:
    """Image observations: (H, W) or (H, W, 1 or 3) frames of uint8."""
    shape = observations.shape[1:]
    channels_ok = len(shape) == 2 or (len(shape) == 3 and shape[2] in (1, 3))
    return observations.dtype == np.uint8 and channels_ok


def _action_feature(values: np.ndarray) -> dict:
    if np.issubdtype(values.dtype, np.integer):
        return {"dtype": "int64", "shape": [1], "names": None}
    width = int(np.prod(values.shape[1:], dtype=np.int64)) or 1
    return {"dtype": "float32", "shape": [width], "names": [f"a{i}" for i in range(width)]}


def _features(dataset, image: bool) -> dict:
    """LeRobot's ``features`` entry of each column."""
    observations = dataset.observations
    if image:
        h, w = observations.shape[1:3]
        observation = {
            _VIDEO_KEY: {
                "dtype": "video",
                "shape": [int(h), int(w), 3],
                "names": ["height", "width", "channels"],
            }
        }
    else:
        width = int(np.prod(observations.shape[1:], dtype=np.int64))
        names = [f"x{i}" for i in range(width)]
        observation = {"observation.state": {"dtype": "float32", "shape": [width], "names": names}}
    action = _action_feature(dataset.labels)
    scalar = {"shape": [1], "names": None}
    return {
        **observation,
        "action": action,
        "executed_action": dict(action),
        "next.reward": {"dtype": "float64", **scalar},
        "next.done": {"dtype": "bool", **scalar},
        "intervention": {"dtype": "bool", **scalar},
        "actor": {"dtype": "int64", **scalar},
        "dartil.iteration": {"dtype": "int64", **scalar},
        "dartil.episode": {"dtype": "int64", **scalar},
        "dartil.truncated": {"dtype": "bool", **scalar},
        "dartil.step": {"dtype": "int64", **scalar},
        **{
            f"info.{key}": {"dtype": str(np.asarray(values).dtype), **scalar}
            for key, values in dataset.infos.items()
        },
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def _columns(dataset, rows: np.ndarray, episode_of_row: np.ndarray, fps: float, image: bool):
    """The data parquet's columns, the dataset's steps in episode order."""

    def flat(values):
        values = np.asarray(values)[rows]
        if np.issubdtype(values.dtype, np.integer):
            return values.reshape(len(rows)).astype(np.int64)
        return values.reshape(len(rows), -1).astype(np.float32)

    # LeRobot's frames are contiguous in an episode: frame_index is the kept step's place
    # (t itself where every step is kept), dartil.step its t.
    starts = np.searchsorted(episode_of_row, episode_of_row, side="left")
    frame = np.arange(len(rows)) - starts
    columns = {
        "action": flat(dataset.labels),
        "executed_action": flat(dataset.actions),
        "next.reward": np.asarray(dataset.rewards, np.float64)[rows],
        "next.done": (np.asarray(dataset.terminated) | np.asarray(dataset.truncated))[rows],
        "intervention": np.asarray(dataset.actors)[rows] == Actor.SUPERVISOR,
        "actor": np.asarray(dataset.actors, np.int64)[rows],
        "dartil.iteration": np.asarray(dataset.iterations, np.int64)[rows],
        "dartil.episode": np.asarray(dataset.episodes, np.int64)[rows],
        "dartil.truncated": np.asarray(dataset.truncated, bool)[rows],
        **{f"info.{key}": np.asarray(values)[rows] for key, values in dataset.infos.items()},
        "dartil.step": np.asarray(dataset.steps, np.int64)[rows],
        "timestamp": (frame / fps).astype(np.float32),
        "frame_index": frame.astype(np.int64),
        "episode_index": episode_of_row,
        "index": np.arange(len(rows), dtype=np.int64),
        "task_index": np.zeros(len(rows), dtype=np.int64),
    }
    if not image:  # (float32, as LeRobot's state; the dtype is in info.json's "dartil")
        state = np.asarray(dataset.observations)[rows].reshape(len(rows), -1)
        columns = {"observation.state": state.astype(np.float32), **columns}
    return columns


def _table(columns: dict):
    pa = import_extra("pyarrow", "lerobot")
    arrays = {}
    for name, values in columns.items():
        values = np.asarray(values)
        if values.ndim == 2:  # (a fixed-size list per row, as LeRobot's Sequence features)
            flat = pa.array(values.reshape(-1))
            arrays[name] = pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
        else:
            arrays[name] = pa.array(values)
    return pa.table(arrays)


def _stats(columns: dict, frames: np.ndarray | None) -> dict:
    """LeRobot's ``stats.json``: per numeric feature its min, max, mean, std and count
    (per channel, in [0, 1], for the video)."""
    stats = {}
    for name, values in columns.items():
        values = np.asarray(values, dtype=np.float64)
        values = values.reshape(len(values), -1)
        stats[name] = {
            "min": values.min(axis=0).tolist(),
            "max": values.max(axis=0).tolist(),
            "mean": values.mean(axis=0).tolist(),
            "std": values.std(axis=0).tolist(),
            "count": [len(values)],
        }
    if frames is not None:
        colour = rgb(frames).astype(np.float64) / 255.0
        per_channel = colour.reshape(-1, 3)
        shaped = lambda v: [[[float(c)]] for c in v]  # noqa: E731 (LeRobot's (3, 1, 1))
        stats[_VIDEO_KEY] = {
            "min": shaped(per_channel.min(axis=0)),
            "max": shaped(per_channel.max(axis=0)),
            "mean": shaped(per_channel.mean(axis=0)),
            "std": shaped(per_channel.std(axis=0)),
            "count": [len(frames)],
        }
    return stats


def _read_video(path: Path, count: int, shape: tuple[int, ...]) -> np.ndarray:
    """The first ``count`` frames of the mp4, as the dataset's frames (gray where it was;
    the padding to even sides cut off)."""
    av = import_extra("av", "lerobot")
    try:
        frames = read_video(path, count)
    except (OSError, av.FFmpegError, ValueError) as error:
        raise ValueError(f"{path} is not a readable video ({error})") from None
    if len(frames) < count:
        raise ValueError(f"{path} holds {len(frames)} frames, the data {count}")
    frames = frames[:, : shape[0], : shape[1]]
    if len(shape) == 2:
        return frames.mean(axis=3).round().astype(np.uint8)
    return frames[..., :1] if shape[2] == 1 else frames


def to_lerobot(
    dataset,
    root: str | os.PathLike,
    *,
    fps: float = 10.0,
    task: str | None = None,
    robot_type: str | None = None,
    codec: str = "libsvtav1",
) -> Path:
    """Write ``dataset`` as a LeRobotDataset v3.0 in the directory ``root`` (see the
    module docs); the path.

    Args:
        fps: the frames a second LeRobot's timestamps count (t / fps), and the video's.
        task: the task's text (LeRobot's ``tasks``; default: the env the data came from).
        robot_type: ``info.json``'s robot type (default: the env's id).
        codec: the video codec, for image observations (LeRobot's default AV1).

    ``root`` must not exist: the dataset is written beside it and renamed into place, so
    a failed export leaves nothing.
    """
    pq = import_extra("pyarrow.parquet", "lerobot")
    if not dataset.n_episodes:
        raise ValueError("the dataset has no episodes to export")
    if not (isinstance(fps, int | float) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"root {str(root)!r} exists: give a new directory")
    env = (dataset.source or {}).get("env") or "dartil"
    task = task or f"imitate the supervisor on {env}"
    image = _is_image(np.asarray(dataset.observations[:1]))
    episodes = dataset.episode_rows()
    rows = np.concatenate(episodes) if episodes else np.empty(0, np.int64)
    episode_of_row = np.repeat(np.arange(len(episodes)), [len(e) for e in episodes])
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}-", dir=root.parent))
    try:
        columns = _columns(dataset, rows, episode_of_row, fps, image)
        (staging / _DATA).parent.mkdir(parents=True)
        pq.write_table(_table(columns), staging / _DATA)
        frames = np.asarray(dataset.observations)[rows] if image else None
        if image:
            write_video(staging / _VIDEO, frames, fps, codec)
        _write_episodes(pq, staging, dataset, episodes, task, fps, image)
        _write_meta(staging, dataset, columns, frames, fps, task, robot_type or env, image)
        os.replace(staging, root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


def _write_episodes(pq, staging: Path, dataset, episodes, task: str, fps: float, image: bool):
    """``meta/episodes``: per episode its length, its rows' span, its video's time span,
    and dartil's key, length and final observation (vector observations)."""
    lengths = np.array([len(e) for e in episodes], dtype=np.int64)
    ends = np.cumsum(lengths)
    columns: dict[str, Any] = {
        "episode_index": np.arange(len(episodes), dtype=np.int64),
        "tasks": [[task]] * len(episodes),
        "length": lengths,
        "data/chunk_index": np.zeros(len(episodes), np.int64),
        "data/file_index": np.zeros(len(episodes), np.int64),
        "dataset_from_index": ends - lengths,
        "dataset_to_index": ends,
        "meta/episodes/chunk_index": np.zeros(len(episodes), np.int64),
        "meta/episodes/file_index": np.zeros(len(episodes), np.int64),
        "dartil.iteration": np.asarray(dataset.episode_iteration, np.int64),
        "dartil.episode": np.asarray(dataset.episode_index, np.int64),
        "dartil.length": np.asarray(dataset.episode_length, np.int64),
        "dartil.seed": np.asarray(dataset.episode_seed, np.int64),
        "dartil.return": np.asarray(dataset.episode_return, np.float64),
        **{
            f"dartil.{name}": np.asarray(getattr(dataset, f"episode_{name}"), np.float64)
            for name in ("beta", "epsilon", "noise_trace")
        },
    }
    if image:
        prefix = f"videos/{_VIDEO_KEY}"
        columns |= {
            f"{prefix}/chunk_index": np.zeros(len(episodes), np.int64),
            f"{prefix}/file_index": np.zeros(len(episodes), np.int64),
            f"{prefix}/from_timestamp": (ends - lengths) / fps,
            f"{prefix}/to_timestamp": ends / fps,
        }
    else:
        final = np.asarray(dataset.episode_final_observations, np.float64)
        columns["dartil.final_observation"] = final.reshape(len(episodes), -1)
    (staging / _EPISODES).parent.mkdir(parents=True)
    pq.write_table(_table(columns), staging / _EPISODES)


def _write_meta(staging, dataset, columns, frames, fps, task, robot_type, image) -> None:
    import pandas as pd

    features = _features(dataset, image)
    n_episodes = dataset.n_episodes
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": n_episodes,
        "total_frames": len(columns["index"]),
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": (
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
            if image
            else None
        ),
        "features": features,
        "dartil": {
            "source": dataset.source,
            "observation_shape": list(dataset.observations.shape[1:]),
            "observation_dtype": str(dataset.observations.dtype),
        },
    }
    atomic_write_text(staging / "meta" / "info.json", json.dumps(info, indent=2))
    numeric = {k: v for k, v in columns.items() if np.asarray(v).dtype.kind in "biuf"}
    atomic_write_text(staging / "meta" / "stats.json", json.dumps(_stats(numeric, frames)))
    pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(
        staging / "meta" / "tasks.parquet"
    )


def from_lerobot(cls, root: str | os.PathLike, directory: str | os.PathLike | None = None):
    """The LeRobotDataset v3.0 in ``root`` as a :class:`dartil.data.Dataset` (see the
    module docs): a dartil export as it was, anyone's with its ``action`` as the labels.
    A missing, damaged or inconsistent part is a one-line ValueError naming it."""
    root = Path(root)
    info = _info(root)
    data = _tables(root, "data")
    episodes = _tables(root, "meta/episodes")
    for name in ("action", "episode_index", "frame_index", "index"):
        if name not in data:
            raise ValueError(f"{root}: its data has no {name!r} column")
    if len(data["index"]) != info.get("total_frames", len(data["index"])):
        raise ValueError(
            f"{root}: its data has {len(data['index'])} frames, its info.json says "
            f"{info.get('total_frames')} (a truncated or mixed dataset)"
        )
    dataset = cls(directory)
    steps, about, infos = _steps_of(root, info, data, episodes)
    dataset.extend(steps, about, infos)
    dataset.source = (info.get("dartil") or {}).get("source")
    return dataset


def _tables(root: Path, folder: str) -> dict:
    """Every ``folder/chunk-*/file-*.parquet`` of ``root``, in order, as one dict of
    columns; a ValueError naming a missing or unreadable file."""
    pa, pq = import_extra("pyarrow", "lerobot"), import_extra("pyarrow.parquet", "lerobot")
    files = sorted((root / folder).glob("chunk-*/file-*.parquet"))
    if not files:
        raise ValueError(f"{root} holds no {folder}/chunk-*/file-*.parquet files")
    tables = []
    for path in files:
        try:
            tables.append(pq.read_table(path))
        except (OSError, pa.ArrowException) as error:
            raise ValueError(f"{path} is not a readable parquet file ({error})") from None
    try:
        return pa.concat_tables(tables).to_pydict()
    except pa.ArrowException as error:
        raise ValueError(
            f"{root / folder}: its files disagree in their columns ({error})"
        ) from None


def _info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise ValueError(f"{root} is not a LeRobot dataset: it has no meta/info.json")
    try:
        info = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not valid JSON ({error})") from None
    if not isinstance(info, dict) or "features" not in info:
        raise ValueError(f"{path} has no features: not a LeRobot dataset's info.json")
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise ValueError(
            f"{root} is a LeRobot dataset of version {info.get('codebase_version')!r}; "
            f"dartil reads {CODEBASE_VERSION} (LeRobot converts older ones)"
        )
    return info


def _steps_of(root: Path, info: dict, data: dict, episodes: dict):
    """(steps, episodes, infos) for ``Dataset.extend``, from the parquet columns."""
    n = len(data["index"])
    features = info["features"]
    ours = "dartil.iteration" in data

    def column(name, default):
        return np.asarray(data[name]) if name in data else default

    action = np.asarray(data["action"])
    discrete = features["action"]["dtype"].startswith("int")
    action = action.reshape(n).astype(np.int64) if discrete else action.astype(np.float32)
    if "observation.state" in data:
        observations = np.asarray(data["observation.state"], dtype=np.float32)
        ours_info = info.get("dartil") or {}
        if ours_info.get("observation_shape"):
            observations = observations.reshape(n, *ours_info["observation_shape"])
        observations = observations.astype(ours_info.get("observation_dtype", "float32"))
    elif _VIDEO_KEY in features:
        shape = (info.get("dartil") or {}).get("observation_shape") or features[_VIDEO_KEY]["shape"]
        observations = _read_video(root / _VIDEO, n, tuple(shape))
    else:
        raise ValueError(f"{root}: no observation.state or {_VIDEO_KEY} feature to read")
    executed = column("executed_action", action)
    executed = executed.reshape(action.shape).astype(action.dtype)
    episode_of_row = np.asarray(data["episode_index"], np.int64)
    actors = column("actor", np.full(n, int(Actor.SUPERVISOR))).astype(np.int8)
    done = column("next.done", np.zeros(n, bool)).astype(bool)
    truncated = column("dartil.truncated", np.zeros(n, bool)).astype(bool)
    rewards = column("next.reward", np.zeros(n)).astype(float)
    steps = {
        "observations": observations,
        "labels": action,
        "actions": executed,
        "actors": actors,
        "iterations": column("dartil.iteration", np.zeros(n, np.int64)).astype(np.int64),
        "episodes": column("dartil.episode", episode_of_row).astype(np.int64),
        "steps": column("dartil.step", np.asarray(data["frame_index"])).astype(np.int64),
        "rewards": rewards,
        # (LeRobot has one done flag; a dartil export says which ends were truncations)
        "terminated": done & ~truncated,
        "truncated": truncated,
    }
    about = _episodes_of(episodes, observations, episode_of_row, ours)
    if not ours:  # (anyone's: the return its rewards add up to)
        about["return"] = np.bincount(episode_of_row, rewards, minlength=len(about["index"]))
    infos = {
        k.removeprefix("info."): np.asarray(v) for k, v in data.items() if k.startswith("info.")
    }
    return steps, about, infos


def _episodes_of(episodes: dict, observations: np.ndarray, episode_of_row, ours: bool) -> dict:
    count = len(episodes["episode_index"])
    lengths = np.asarray(episodes["length"], np.int64)

    def field(name, default):
        return np.asarray(episodes[name]) if ours and name in episodes else default

    last = np.array([np.flatnonzero(episode_of_row == e)[-1] for e in range(count)])
    final = observations[last]
    if ours and "dartil.final_observation" in episodes:
        final = np.asarray(episodes["dartil.final_observation"], np.float32).reshape(final.shape)
    nan = np.full(count, np.nan)
    return {
        "final_observations": final,
        "iteration": field("dartil.iteration", np.zeros(count, np.int64)).astype(np.int64),
        "index": field("dartil.episode", np.arange(count)).astype(np.int64),
        "purpose": np.full(count, int(Purpose.TRAIN), np.int8),
        "seed": field("dartil.seed", np.full(count, -1)).astype(np.int64),
        "length": field("dartil.length", lengths).astype(np.int64),
        "return": field("dartil.return", nan).astype(float),
        **{
            name: field(f"dartil.{name}", nan).astype(float)
            for name in ("beta", "epsilon", "noise_trace")
        },
    }
