"""The aggregate dataset: every supervisor-labelled step collected so far.

Observations keep the dtype the simulator made them in (uint8 images stay uint8). The
dataset is append-only; its arrays are concatenated once on first access after an
append, not at every append.

With ``directory`` set, each batch's observations go to a ``.npy`` file there (written
atomically) and leave memory: ``observations`` is then a :class:`FrameStore`, a read-only
view over the files that reads just the rows a minibatch asks for (positioned reads,
``os.preadv``, rather than a memory map, so the pages read never count in the process's
resident memory), and the frames of all iterations need not fit in memory at once.
"""

from __future__ import annotations

import os
import uuid
import warnings
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np

from dartil.data.frames import EPISODE_FIELDS, STEP_FIELDS, FrameFile, FrameStore
from dartil.files import atomic_writer, moved, relocated
from dartil.rollout import Purpose, RolloutBatch
from dartil.row_sample import spaced_rows

__all__ = ["EPISODE_FIELDS", "STEP_FIELDS", "Dataset", "FrameFile", "FrameStore", "moved"]


class Dataset:
    """Aggregated training data (DAgger's and DART's D = union over iterations of D_n).

    Step attributes (arrays with one row per step, in :data:`STEP_FIELDS`):
        observations: what the learner sees (a :class:`FrameStore` when on disk).
        labels: the supervisor's intended action pi*(s), the training target.
        actions: the executed action (after noise, or the learner's).
        actors: :class:`dartil.rollout.Actor` of the executed action.
        iterations: the iteration n that collected the step.
        episodes: the episode index within that iteration.
        steps: the time step t within the episode.
        rewards: the env's reward for the step.
        terminated, truncated: the env's flags after the step (``truncated`` is also True
            where dartil's horizon T ended the episode).
        infos: a dict of arrays, the env's ``info`` entries that were a number or a
            boolean at every step (other entries are not kept).

    Episode attributes (one row per episode, in the order they were added): the
    ``episode_`` + name of each of :data:`EPISODE_FIELDS`: ``episode_final_observations``
    (the observation after its last action), ``episode_iteration``, ``episode_index``
    (within its iteration), ``episode_purpose`` (:class:`dartil.rollout.Purpose`),
    ``episode_seed`` (the env's reset seed), ``episode_length``, ``episode_return``, and
    the behaviour that collected it: ``episode_beta``, ``episode_epsilon``,
    ``episode_noise_trace``.
    """

    #: Where the data was collected: ``{"env": id, "env_kwargs": {...}}`` of the env's
    #: Gymnasium spec (:func:`dartil.data.source.env_source`), saved in its file; None where
    #: unknown (an env made without a spec, or a file written before 2026-12-17).
    source: dict | None = None

    def __init__(self, directory: str | os.PathLike | None = None) -> None:
        self._parts: dict[str, list[np.ndarray]] = {name: [] for name in STEP_FIELDS}
        self._episode_parts: dict[str, list[np.ndarray]] = {name: [] for name in EPISODE_FIELDS}
        self._info_parts: list[dict[str, np.ndarray]] = []
        self._cache: dict[str, np.ndarray] = {}
        # Frame files carry this dataset's own token, so that two datasets sharing a
        # directory (given data and a run's, or two runs) never write over each other.
        self._token = uuid.uuid4().hex[:12]
        # Absolute: a pickled dataset (a checkpoint) then names its files whatever the cwd.
        self.directory = None if directory is None else Path(directory).resolve()
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)

    def add(
        self,
        batch: RolloutBatch,
        iteration: int,
        levels: dict[str, float] | None = None,
        first_episode: int = 0,
    ) -> None:
        """Append a recorded batch collected at ``iteration``.

        ``levels`` is the collecting behaviour's ``beta``, ``epsilon`` and ``noise_trace``
        (``{"beta": behavior.beta, **behavior.levels}``, as :func:`dartil.train` passes
        it; other entries are not kept; NaN where not given). The batch's
        episodes are numbered from ``first_episode`` within the iteration (for an
        iteration collected in several batches, as teleoperation does, one at a time).
        """
        if batch.observations is None:
            raise ValueError("only recorded rollouts (record=True) can join the dataset")
        n, e = len(batch.labels), batch.n_episodes
        levels = levels or {}
        steps = {
            "observations": batch.observations,
            "labels": batch.labels,
            "actions": batch.actions,
            "actors": batch.actors,
            "iterations": np.full(n, iteration, dtype=np.int64),
            "episodes": batch.episodes + first_episode,
            "steps": batch.steps,
            "rewards": batch.rewards,
            "terminated": batch.terminated,
            "truncated": batch.truncated,
        }
        episodes = {
            "final_observations": batch.final_observations,
            "iteration": np.full(e, iteration, dtype=np.int64),
            "index": np.arange(first_episode, first_episode + e, dtype=np.int64),
            "purpose": np.full(e, int(Purpose.TRAIN), dtype=np.int8),
            "seed": batch.reset_seeds,
            "length": batch.lengths,
            "return": batch.returns,
            **{k: np.full(e, levels.get(k, np.nan)) for k in ("beta", "epsilon", "noise_trace")},
        }
        self.extend(steps, episodes, batch.infos)

    def extend(
        self,
        steps: dict[str, np.ndarray],
        episodes: dict[str, np.ndarray],
        infos: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Append steps and the episodes they belong to, field by field (all fields needed).

        The loaders (:meth:`load`, :func:`dartil.data.interop.from_minari`) build datasets
        with it; :meth:`add` is the training loop's way in.
        """
        missing = [f for f in STEP_FIELDS if f not in steps] + [
            f"episode {f}" for f in EPISODE_FIELDS if f not in episodes
        ]
        if missing:
            raise ValueError(f"Dataset.extend needs every field; missing: {', '.join(missing)}")
        self._check_like_its_parts(steps, self._parts, "step")
        self._check_like_its_parts(episodes, self._episode_parts, "episode")
        keys = self._new_episode_keys(episodes)
        steps = dict(steps)
        episodes = dict(episodes)
        if self.directory is not None:
            steps["observations"] = self._store("observations", steps["observations"])
            episodes["final_observations"] = self._store(
                "final-observations", episodes["final_observations"]
            )
        self._cache.clear()
        for name in STEP_FIELDS:
            self._parts[name].append(steps[name])
        for name in EPISODE_FIELDS:
            self._episode_parts[name].append(episodes[name])
        self._info_parts.append(dict(infos or {}))
        self._episode_keys().update(keys)

    @property
    def trajectory_ids(self) -> np.ndarray:
        """One id per step: its episode's (iteration, index), as one integer (a learner's
        ``groups``)."""
        iterations = np.asarray(self.iterations, dtype=np.int64)
        return (iterations - iterations.min(initial=0)) * (1 << 32) + np.asarray(
            self.episodes, dtype=np.int64
        )

    def settle(self) -> None:
        """Drop a part that an interrupt (a Ctrl-C) cut off while :meth:`extend` added it,
        so that what is held is whole again: the fields are appended one after another,
        so every field keeps as many parts as the shortest one has."""
        lists = [*self._parts.values(), *self._episode_parts.values(), self._info_parts]
        whole = min(len(parts) for parts in lists)
        for parts in lists:
            del parts[whole:]
        self._cache.clear()
        self.__dict__.pop("_keys", None)  # (made again from the episodes kept)

    @staticmethod
    def _check_like_its_parts(new: dict, parts: dict, kind: str) -> None:
        """Every field of ``new`` has the per-row shape of the parts already held (another
        env's frames, say, would make a dataset that cannot be saved or read back)."""
        for name, held in parts.items():
            if not held:
                continue
            have, given = np.shape(held[0])[1:], np.shape(new[name])[1:]
            if have != given:
                raise ValueError(
                    f"Dataset.extend: {name} of shape {given} per {kind}, but this dataset's "
                    f"are {have} (data of another env or setting?)"
                )

    def _new_episode_keys(self, episodes: dict) -> list[tuple[int, int]]:
        """The new episodes' (iteration, index), checked: no two episodes share one, as
        :meth:`episode_rows` tells the episodes' steps apart by it (two would interleave,
        in an export too)."""
        iterations, indices = (np.asarray(episodes[k]).tolist() for k in ("iteration", "index"))
        new = list(zip(iterations, indices, strict=True))
        held = self._episode_keys()
        twice = {key for key in new if key in held} | {k for k, n in Counter(new).items() if n > 1}
        if twice:
            listed = ", ".join(f"(iteration {i}, episode {e})" for i, e in sorted(twice)[:3])
            raise ValueError(
                f"Dataset.extend: episodes {listed} are in this dataset already (or twice in "
                "the new ones): give the new episodes another iteration or other indices"
            )
        return new

    def _episode_keys(self) -> set[tuple[int, int]]:
        """The (iteration, index) of every episode held, kept as episodes are added (made
        from the episode arrays where missing: a dataset unpickled, which drops it)."""
        keys = self.__dict__.get("_keys")
        if keys is None:
            keys = self._keys = set()
            if self.n_episodes:
                held = (self.episode_iteration.tolist(), self.episode_index.tolist())
                keys.update(zip(*held, strict=True))
        return keys

    def append_episodes(self, other: Dataset, iteration: int) -> None:
        """Append all of ``other``'s episodes as one ``iteration``, numbered 0, 1, ...

        Frames are not copied (a view over files stays one). :func:`dartil.train` starts
        from given data this way, as iteration -1. An ``iteration`` this dataset holds
        already is refused (its episodes' numbers would clash).
        """
        rows = other.episode_rows()
        number = np.empty(len(other), dtype=np.int64)
        for k, episode_rows in enumerate(rows):
            number[episode_rows] = k
        steps = {name: getattr(other, name) for name in STEP_FIELDS}
        steps["iterations"] = np.full(len(other), iteration, dtype=np.int64)
        steps["episodes"] = number
        episodes = {name: getattr(other, "episode_" + name) for name in EPISODE_FIELDS}
        episodes["iteration"] = np.full(other.n_episodes, iteration, dtype=np.int64)
        episodes["index"] = np.arange(other.n_episodes, dtype=np.int64)
        self.extend(steps, episodes, other.infos)

    def _store(self, kind: str, observations: np.ndarray) -> FrameFile:
        """Write a batch's observations to the directory; a reader of the file."""
        if isinstance(observations, FrameFile | FrameStore):
            return observations  # already on disk
        path = self.directory / f"{kind}-{self._token}-{len(self._parts['labels']):05d}.npy"
        with atomic_writer(path) as handle:  # synced: a checkpoint may name it next
            np.save(handle, np.ascontiguousarray(observations))
        return FrameFile(path)

    def _get(self, name: str) -> np.ndarray:
        if name == "observations" and _on_disk(self._parts[name]):
            return FrameStore(self._parts[name])
        if name not in self._cache:
            parts = self._parts[name]
            self._cache[name] = np.concatenate(parts) if parts else np.empty(0)
        return self._cache[name]

    def _episode(self, name: str) -> np.ndarray:
        parts = self._episode_parts[name]
        if name == "final_observations" and _on_disk(parts):
            return FrameStore(parts)
        key = "episode_" + name
        if key not in self._cache:
            self._cache[key] = np.concatenate(parts) if parts else np.empty(0)
        return self._cache[key]

    observations = property(lambda self: self._get("observations"))
    labels = property(lambda self: self._get("labels"))
    actions = property(lambda self: self._get("actions"))
    actors = property(lambda self: self._get("actors"))
    iterations = property(lambda self: self._get("iterations"))
    episodes = property(lambda self: self._get("episodes"))
    steps = property(lambda self: self._get("steps"))
    rewards = property(lambda self: self._get("rewards"))
    terminated = property(lambda self: self._get("terminated"))
    truncated = property(lambda self: self._get("truncated"))
    episode_final_observations = property(lambda self: self._episode("final_observations"))
    episode_iteration = property(lambda self: self._episode("iteration"))
    episode_index = property(lambda self: self._episode("index"))
    episode_purpose = property(lambda self: self._episode("purpose"))
    episode_seed = property(lambda self: self._episode("seed"))
    episode_length = property(lambda self: self._episode("length"))
    episode_return = property(lambda self: self._episode("return"))
    episode_beta = property(lambda self: self._episode("beta"))
    episode_epsilon = property(lambda self: self._episode("epsilon"))
    episode_noise_trace = property(lambda self: self._episode("noise_trace"))

    def frames(self, name: str = "observations") -> FrameStore:
        """The observations (or ``"final_observations"``) as a :class:`FrameStore` over
        the parts as added: no concatenated copy (what :meth:`save` streams)."""
        parts = self._episode_parts[name] if name == "final_observations" else self._parts[name]
        if not parts:
            return np.empty(0)
        return FrameStore(parts)

    def __getstate__(self):  # (concatenated copies and episode keys: made again on demand)
        return {k: v for k, v in {**self.__dict__, "_cache": {}}.items() if k != "_keys"}

    def __setstate__(self, state) -> None:
        self.__dict__.update(state)
        self.directory = relocated(self.directory)  # (see :func:`moved`)
        if self.directory is not None:  # (pickled before directories were made absolute)
            self.directory = self.directory.resolve()

    def frame_files(self) -> list[Path]:
        """The files on disk the observations and final observations are read from."""
        paths: list[Path] = []

        def visit(part) -> None:
            if isinstance(part, FrameFile):
                paths.append(part.path)
            elif isinstance(part, FrameStore):
                for inner in part.parts:
                    visit(inner)

        for part in [*self._parts["observations"], *self._episode_parts["final_observations"]]:
            visit(part)
        return list(dict.fromkeys(paths))

    @property
    def infos(self) -> dict[str, np.ndarray]:
        """The env's numeric ``info`` entries kept at every step, one array per key."""
        if "infos" not in self._cache:
            keys = set.intersection(*(set(p) for p in self._info_parts)) if self._info_parts else ()
            self._cache["infos"] = {
                key: np.concatenate([part[key] for part in self._info_parts])
                for key in sorted(keys)
            }
        return self._cache["infos"]

    @property
    def n_episodes(self) -> int:
        return sum(len(part) for part in self._episode_parts["length"])

    def __len__(self) -> int:
        return sum(len(part) for part in self._parts["labels"])

    def __repr__(self) -> str:
        if not len(self):
            return "Dataset(empty)"
        observations = self.observations
        where = ", on disk" if isinstance(observations, FrameStore) else ""
        iterations = np.unique(self.iterations)
        return (
            f"Dataset({len(self)} steps, {self.n_episodes} episodes, iterations "
            f"{iterations.min()} to {iterations.max()}, observations "
            f"{observations.shape[1:]} {observations.dtype}{where})"
        )

    def episode_rows(self) -> list[np.ndarray]:
        """Per episode (in episode order), the rows of its steps in time order.

        An episode's rows are found by its (iteration, index), so an episode of which only
        some steps were kept (held-out steps, a gated method's supervisor segments) has
        just those, and one with none kept an empty array."""
        iterations, episodes, steps = self.iterations, self.episodes, self.steps
        order = np.lexsort((steps, episodes, iterations))

        # (iteration, episode) as one sortable integer: iterations from -1 (initial data)
        def key(iteration, episode):
            return (np.asarray(iteration, np.int64) + 1) << 32 | np.asarray(episode, np.int64)

        sorted_keys = key(iterations, episodes)[order]
        wanted = key(self.episode_iteration, self.episode_index)
        starts = np.searchsorted(sorted_keys, wanted, side="left")
        stops = np.searchsorted(sorted_keys, wanted, side="right")
        return [order[a:b] for a, b in zip(starts, stops, strict=True)]

    def digest(self) -> str:
        """``"<n> steps, <sha256>"``: a digest of the labels, actions, episode seeds,
        lengths and iterations, and of the observations (their shape and dtype, and every
        row where they are up to 64 MiB; else 64 evenly spaced rows, as frames may be
        gigabytes; the same in memory or on disk), naming a run's initial data in its
        checkpoint key."""
        import hashlib

        digest = hashlib.sha256()
        steps = (self.labels, self.actions, self.episode_seed, self.episode_length)
        for array in (*steps, self.iterations):
            digest.update(np.ascontiguousarray(array).tobytes())
        observations = self.observations
        digest.update(repr((observations.shape, str(observations.dtype))).encode())
        size = int(np.prod(observations.shape, dtype=np.int64)) * observations.dtype.itemsize
        rows = slice(None) if size <= 64 << 20 else spaced_rows(len(self), 64)
        digest.update(np.ascontiguousarray(observations[rows]).tobytes())
        return f"{len(self)} steps, {digest.hexdigest()}"

    def check_fits(
        self,
        observation_space,
        action_space,
        whose: str = "initial_data's",
        source: dict | None = None,
    ) -> None:
        """This data (``initial_data``, the demonstrations a teleop session appends to, a
        dataset to export) is of the env with these spaces: its observations' shape (and
        range, for a Discrete space: frames are not read), its labels and its actions fit.
        Another env's data fails here, not in the fit; the ValueError's message starts
        with ``whose``. Where both the data and ``source`` (:func:`dartil.data.source.env_source`)
        name the env, another env or other options are a RuntimeWarning naming the
        difference, not an error: data of another horizon, or of a release that added an
        option, is fine."""
        if self.source is not None and source is not None and self.source != source:
            warnings.warn(
                f"{whose} episodes were {_source_difference(self.source, source)}: "
                "check that this is the data you meant",
                RuntimeWarning,
                stacklevel=3,
            )
        shape = getattr(observation_space, "shape", None)
        if shape is not None and tuple(self.observations.shape[1:]) != tuple(shape):
            raise ValueError(
                f"{whose} observations are {tuple(self.observations.shape[1:])}, the env's "
                f"observation space is {observation_space}"
            )
        _check_in_space(f"{whose} labels", self.labels, action_space)
        _check_in_space(f"{whose} actions", self.actions, action_space)
        if isinstance(observation_space, gym.spaces.Discrete):
            _check_in_space(f"{whose} observations", self.observations, observation_space)

    def save(self, path: str | os.PathLike) -> Path:
        """Write every field to ``path``, atomically (:mod:`dartil.data.file`).

        The file is an uncompressed zip of ``.npy`` arrays with a version record; frames
        on disk are copied a block at a time, never loaded whole. Returns the path.
        """
        from dartil.data.file import write_dataset

        return write_dataset(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, observations: str = "auto") -> Dataset:
        """Read a dataset written by :meth:`save`.

        ``observations``: ``"memory"`` reads the frames into memory, ``"disk"`` reads
        them row by row from the file when asked (as a :class:`FrameStore`), ``"auto"``
        (default) chooses the disk from 64 MiB of frames up.
        """
        from dartil.data.file import read_dataset

        return read_dataset(cls, path, observations)

    def to_minari(self, dataset_id: str, **kwargs):
        """This dataset as a Minari dataset (:func:`dartil.data.interop.to_minari`)."""
        from dartil.data.interop import to_minari

        return to_minari(self, dataset_id, **kwargs)

    @classmethod
    def from_minari(cls, dataset_id: str, **kwargs) -> Dataset:
        """A Minari dataset's episodes as a dartil dataset
        (:func:`dartil.data.interop.from_minari`)."""
        from dartil.data.interop import from_minari

        return from_minari(cls, dataset_id, **kwargs)

    def to_lerobot(self, root: str | os.PathLike, **kwargs) -> Path:
        """This dataset as a LeRobotDataset v3.0 (:func:`dartil.data.lerobot.to_lerobot`)."""
        from dartil.data.lerobot import to_lerobot

        return to_lerobot(self, root, **kwargs)

    @classmethod
    def from_lerobot(cls, root: str | os.PathLike, **kwargs) -> Dataset:
        """A LeRobotDataset v3.0 as a dartil dataset (:func:`dartil.data.lerobot.from_lerobot`)."""
        from dartil.data.lerobot import from_lerobot

        return from_lerobot(cls, root, **kwargs)

    def to_imitation(self, path: str | os.PathLike, **kwargs) -> Path:
        """This dataset in ``imitation``'s layout (:func:`dartil.data.interop.to_imitation`)."""
        from dartil.data.interop import to_imitation

        return to_imitation(self, path, **kwargs)


def _on_disk(parts: list) -> bool:
    return any(isinstance(part, FrameFile | FrameStore) for part in parts)


def _source_difference(collected: dict, this: dict) -> str:
    """How the env some data was collected on differs from this one, in words."""
    if collected.get("env") != this.get("env"):
        return f"collected on {collected.get('env')!r}, this env is {this.get('env')!r}"
    old, new = collected.get("env_kwargs", {}), this.get("env_kwargs", {})
    differ = sorted(k for k in old.keys() | new.keys() if old.get(k, ...) != new.get(k, ...))

    def options(values: dict) -> str:
        return ", ".join(f"{k}={values[k]!r}" if k in values else f"{k} unset" for k in differ)

    return f"collected on {this.get('env')!r} with {options(old)}; this one has {options(new)}"


def _check_in_space(what: str, values, space) -> None:
    """``what`` (some data's labels or observations) fit ``space``: a Discrete range, or
    a Box's shape."""
    values = np.asarray(values)
    if isinstance(space, gym.spaces.Discrete):
        start, stop = int(space.start), int(space.start + space.n)
        outside = values[(values < start) | (values >= stop)]
        if len(outside):
            raise ValueError(
                f"{what} include {np.unique(outside)[:5].tolist()}, outside the env's space {space}"
            )
    elif isinstance(space, gym.spaces.Box) and tuple(values.shape[1:]) != tuple(space.shape):
        raise ValueError(
            f"{what} have shape {tuple(values.shape[1:])} per step, the env's space is {space}"
        )
