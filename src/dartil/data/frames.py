"""What a :class:`dartil.data.Dataset` is made of: its fields, and frames that stay in
files (read row by row on demand), shared by the dataset, its file format
(:mod:`dartil.data.file`) and its converters (:mod:`dartil.data.interop`), which all sit
above this module and none of which the others need to import.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from dartil.files import relocated

__all__ = ["EPISODE_FIELDS", "STEP_FIELDS", "FrameFile", "FrameStore"]


#: The per-step arrays, one row per labelled step.
STEP_FIELDS = (
    "observations",
    "labels",
    "actions",
    "actors",
    "iterations",
    "episodes",
    "steps",
    "rewards",
    "terminated",
    "truncated",
)
#: The per-episode arrays (``episode_`` + name on a :class:`Dataset`), one row per episode.
EPISODE_FIELDS = (
    "final_observations",
    "iteration",
    "index",
    "purpose",
    "seed",
    "length",
    "return",
    "beta",
    "epsilon",
    "noise_trace",
)


class FrameFile:
    """The rows of one ``.npy`` file, read on demand with positioned reads (read-only).

    Supports ``len``, ``shape``, ``dtype`` and indexing by an integer array (or anything
    :func:`numpy.asarray` makes one of); ``np.asarray`` loads the whole file.
    """

    def __init__(self, path: str | os.PathLike, start: int = 0) -> None:
        self.path = Path(path).resolve()  # a later chdir changes nothing
        with open(self.path, "rb") as handle:
            handle.seek(start)  # an array inside another file (an uncompressed zip member)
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
        # Opened now, so that the rows read later are this file's even if its name is
        # given to another file meanwhile (a dataset saved over the one loaded).
        self._fd: int | None = os.open(self.path, os.O_RDONLY)

    def __len__(self) -> int:
        return self.shape[0]

    def block(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start .. stop - 1`` in one positioned read."""
        start, stop = max(0, start), min(len(self), stop)
        out = np.empty((max(stop - start, 0), *self.shape[1:]), dtype=self.dtype)
        flat = out.reshape(-1).view(np.uint8)
        done, position = 0, self.offset + start * self.row_bytes
        while done < flat.size:  # one call reads at most about 2 GiB
            read = os.preadv(self._fd, [flat[done:]], position + done)
            if read <= 0:
                raise OSError(f"{self.path}: the file ends before row {stop} (truncated?)")
            done += read
        return out

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.dtype)
        flat = out.reshape(len(rows), -1).view(np.uint8)
        for i, row in enumerate(rows):
            if not 0 <= row < len(self):
                raise IndexError(f"row {row} out of range for {len(self)} rows")
            read = os.preadv(self._fd, [flat[i]], self.offset + int(row) * self.row_bytes)
            if read != self.row_bytes:
                raise OSError(f"{self.path}: short read of row {row}")
        return out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = self.block(0, len(self))
        return whole if dtype is None else whole.astype(dtype)

    def __getstate__(self):
        return {**self.__dict__, "_fd": None}  # a descriptor does not travel

    def __setstate__(self, state) -> None:
        self.__dict__.update(state)
        self.path = relocated(self.path)  # (see :func:`moved`)
        self._fd = os.open(self.path, os.O_RDONLY)  # by its absolute path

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
        self.parts = list(parts)  # a snapshot: the dataset's later parts are not its
        self.bounds = np.cumsum([0] + [len(part) for part in parts])
        # The parts' common dtype (NumPy's promotion, as np.concatenate's: parts of uint8
        # and int64 read as int64, never cast down to the first part's).
        self._dtype = functools.reduce(np.promote_types, (part.dtype for part in self.parts))

    def __len__(self) -> int:
        return int(self.bounds[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self.parts[0].shape[1:])

    @property
    def dtype(self) -> np.dtype:
        """The parts' common dtype (promoted: see ``__init__``)."""
        return self._dtype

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
