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
from pathlib import Path

import numpy as np

from dartil.rollout import RolloutBatch

__all__ = ["Dataset", "FrameFile", "FrameStore"]

_FIELDS = ("observations", "labels", "actions", "actors", "iterations", "episodes", "steps")


class FrameFile:
    """The rows of one ``.npy`` file, read on demand with positioned reads (read-only).

    Supports ``len``, ``shape``, ``dtype`` and indexing by an integer array (or anything
    :func:`numpy.asarray` makes one of); ``np.asarray`` loads the whole file.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        with open(self.path, "rb") as handle:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(handle)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(handle)
            self.offset = handle.tell()
        if fortran or dtype.hasobject or not shape:
            raise ValueError(f"{self.path} is not a C-ordered array of rows")
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._fd: int | None = None

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.dtype)
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        flat = out.reshape(len(rows), -1).view(np.uint8)
        for i, row in enumerate(rows):
            if not 0 <= row < len(self):
                raise IndexError(f"row {row} out of range for {len(self)} rows")
            read = os.preadv(self._fd, [flat[i]], self.offset + int(row) * self.row_bytes)
            if read != self.row_bytes:
                raise OSError(f"{self.path}: short read of row {row}")
        return out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = np.load(self.path)
        return whole if dtype is None else whole.astype(dtype)

    def __getstate__(self):
        return {**self.__dict__, "_fd": None}  # a descriptor does not travel

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)


class FrameStore:
    """Rows of several arrays (:class:`FrameFile` or in-memory), seen as one (read-only).

    Supports ``len``, ``shape``, ``dtype``, ``ndim``, indexing by an integer, a slice or
    an integer array (rows gathered file by file, in the order asked), and
    ``np.asarray`` (which loads everything: for learners that need it).
    """

    def __init__(self, parts: list[np.ndarray]) -> None:
        self.parts = parts
        self.bounds = np.cumsum([0] + [len(part) for part in parts])

    def __len__(self) -> int:
        return int(self.bounds[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self.parts[0].shape[1:])

    @property
    def dtype(self) -> np.dtype:
        return self.parts[0].dtype

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getitem__(self, index) -> np.ndarray:
        if isinstance(index, int | np.integer):
            return self[np.array([index])][0]
        if isinstance(index, slice):
            index = np.arange(len(self))[index]
        index = np.asarray(index)
        if index.size and (index.min() < -len(self) or index.max() >= len(self)):
            raise IndexError(f"row index out of range for {len(self)} rows")
        index = np.where(index < 0, index + len(self), index)
        out = np.empty((len(index), *self.shape[1:]), dtype=self.dtype)
        part = np.searchsorted(self.bounds, index, side="right") - 1
        for k in np.unique(part):
            where = part == k
            out[where] = self.parts[k][index[where] - self.bounds[k]]
        return out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = np.concatenate([np.asarray(part) for part in self.parts])
        return whole if dtype is None else whole.astype(dtype)


class Dataset:
    """Aggregated training data (DAgger's and DART's D = union over iterations of D_n).

    Attributes (arrays with one row per step):
        observations: what the learner sees.
        labels: the supervisor's intended action pi*(s), the training target.
        actions: the executed action (after noise, or the learner's, or the slip-free choice).
        actors: :class:`dartil.rollout.Actor` of the executed action.
        iterations: the iteration n that collected the step.
        episodes: the episode index within that iteration.
        steps: the time step t within the episode.
    """

    def __init__(self, directory: str | os.PathLike | None = None) -> None:
        self._parts: dict[str, list[np.ndarray]] = {name: [] for name in _FIELDS}
        self._cache: dict[str, np.ndarray] = {}
        self.directory = None if directory is None else Path(directory)
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)

    def add(self, batch: RolloutBatch, iteration: int) -> None:
        """Append a recorded batch collected at ``iteration``."""
        if batch.observations is None:
            raise ValueError("only recorded rollouts (record=True) can join the dataset")
        n = len(batch.labels)
        observations = batch.observations
        if self.directory is not None:
            observations = self._store(observations)
        for name, values in (
            ("observations", observations),
            ("labels", batch.labels),
            ("actions", batch.actions),
            ("actors", batch.actors),
            ("iterations", np.full(n, iteration, dtype=np.int64)),
            ("episodes", batch.episodes),
            ("steps", batch.steps),
        ):
            self._parts[name].append(values)
        self._cache.clear()

    def _store(self, observations: np.ndarray) -> FrameFile:
        """Write a batch's observations to the directory; a reader of the file."""
        path = self.directory / f"observations-{len(self._parts['observations']):05d}.npy"
        partial = path.with_name(f".{path.name}.tmp")
        with open(partial, "wb") as handle:
            np.save(handle, np.ascontiguousarray(observations))
        os.replace(partial, path)
        return FrameFile(path)

    def _get(self, name: str) -> np.ndarray:
        if name == "observations" and self.directory is not None:
            return FrameStore(self._parts[name])
        if name not in self._cache:
            parts = self._parts[name]
            self._cache[name] = np.concatenate(parts) if parts else np.empty(0)
        return self._cache[name]

    observations = property(lambda self: self._get("observations"))
    labels = property(lambda self: self._get("labels"))
    actions = property(lambda self: self._get("actions"))
    actors = property(lambda self: self._get("actors"))
    iterations = property(lambda self: self._get("iterations"))
    episodes = property(lambda self: self._get("episodes"))
    steps = property(lambda self: self._get("steps"))

    def __len__(self) -> int:
        return sum(len(part) for part in self._parts["labels"])

    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to one ``.npz`` file, atomically (a temporary file, renamed)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        partial = path.with_name(path.name + ".partial")
        with open(partial, "wb") as handle:
            np.savez(handle, **{name: self._get(name) for name in _FIELDS})
        os.replace(partial, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Dataset:
        """Read a dataset written by :meth:`save`."""
        dataset = cls()
        with np.load(path, allow_pickle=False) as stored:
            for name in _FIELDS:
                dataset._parts[name].append(stored[name])
        return dataset
