"""A :class:`dartil.data.Dataset` in one file, lossless, and read back.

The file is a zip archive with no compression (so frames can be read in place), holding:

- ``dartil-dataset.json``: ``{"format": "dartil.Dataset", "version": 2, ...}``;
- ``steps/<field>.npy`` for each of :data:`dartil.data.STEP_FIELDS`;
- ``infos/<key>.npy`` for each kept ``info`` entry;
- ``episodes/<field>.npy`` for each of :data:`dartil.data.EPISODE_FIELDS`.

Every array keeps its dtype and shape (images stay uint8). It is written to a temporary
file and renamed (:func:`dartil.files.atomic_writer`), so a crash leaves the old file or
none; frames on disk are copied a block at a time. Reading checks the version and each
member's CRC (frames read in place, ``observations="disk"``, are checked for length only).
A file that is truncated, of another version, or not a dartil dataset is refused with a
:class:`DatasetFileError` naming it.
"""

from __future__ import annotations

import json
import os
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from dartil.data.frames import EPISODE_FIELDS, STEP_FIELDS, FrameFile, FrameStore
from dartil.files import atomic_writer

__all__ = ["FORMAT", "VERSION", "DatasetFileError", "read_dataset", "write_dataset"]

FORMAT = "dartil.Dataset"
VERSION = 2
_INDEX = "dartil-dataset.json"
_ON_DISK_FROM = 64 << 20  # "auto": frames from this many bytes up stay on disk
_BLOCK = 32 << 20  # bytes of frames copied at a time


class DatasetFileError(ValueError):
    """A dataset file that cannot be read: truncated, another version, or not one."""


def _members(dataset: Any) -> dict[str, object]:
    """Each member's array; the frames as their parts, never joined into a copy."""
    members = {
        f"steps/{name}.npy": dataset.frames() if name == "observations" else getattr(dataset, name)
        for name in STEP_FIELDS
    }
    members |= {f"infos/{key}.npy": values for key, values in dataset.infos.items()}
    members |= {
        f"episodes/{name}.npy": dataset.frames(name)
        if name == "final_observations"
        else getattr(dataset, "episode_" + name)
        for name in EPISODE_FIELDS
    }
    return members


def write_dataset(dataset: Any, path: str | os.PathLike) -> Path:
    """Write ``dataset`` to ``path`` (exactly that path), atomically."""
    from dartil._version import __version__

    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"the dataset path {str(path)!r} is a directory; give a file name")
    index = {
        "format": FORMAT,
        "version": VERSION,
        "dartil": __version__,
        "steps": len(dataset),
        "episodes": dataset.n_episodes,
        "infos": sorted(dataset.infos),
        **({"source": dataset.source} if dataset.source is not None else {}),
    }
    with atomic_writer(path) as file, zipfile.ZipFile(file, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr(_INDEX, json.dumps(index, indent=1))
        for name, values in _members(dataset).items():
            with archive.open(name, "w", force_zip64=True) as member:
                _write_array(member, values)
    return path


def _write_array(handle, values) -> None:
    """One ``.npy`` into ``handle``; a frame store is copied a block at a time."""
    if not isinstance(values, FrameFile | FrameStore):
        np.lib.format.write_array(handle, np.ascontiguousarray(values), allow_pickle=False)
        return
    header = {
        "descr": np.lib.format.dtype_to_descr(values.dtype),
        "fortran_order": False,
        "shape": tuple(values.shape),
    }
    np.lib.format.write_array_header_2_0(handle, header)
    for part in values.parts if isinstance(values, FrameStore) else [values]:
        _copy_rows(handle, part, values.dtype)


def _copy_rows(handle, part, dtype: np.dtype) -> None:
    """A part's rows in ``dtype`` (the header's), a block at a time from a file."""
    if isinstance(part, FrameStore):
        for inner in part.parts:
            _copy_rows(handle, inner, dtype)
        return
    if not isinstance(part, FrameFile):
        handle.write(np.ascontiguousarray(part, dtype=dtype).tobytes())
        return
    rows = max(1, _BLOCK // max(part.row_bytes, 1))
    for start in range(0, len(part), rows):
        handle.write(part.block(start, start + rows).astype(dtype, copy=False).tobytes())


def read_dataset(cls, path: str | os.PathLike, observations: str = "auto") -> Any:
    """The dataset in ``path``, made as ``cls()`` and extended with its arrays (see
    :meth:`dartil.data.Dataset.load`, which passes its class)."""
    if observations not in ("auto", "memory", "disk"):
        raise ValueError(f"observations must be 'auto', 'memory' or 'disk', got {observations!r}")
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            index = _index(archive, path)
            arrays = {
                name: _read_member(archive, path, name, observations)
                for name in _expected(index, path, archive)
            }
    # (a damaged header can also name a compression method zipfile lacks, or say that
    # a member is encrypted: NotImplementedError, RuntimeError)
    except (
        zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, NotImplementedError,
        RuntimeError,
    ) as error:  # fmt: skip
        if isinstance(error, DatasetFileError) or _not_content(error):
            raise
        raise DatasetFileError(
            f"{path} is not a complete dartil dataset file (truncated or damaged?): {error}"
        ) from error
    dataset = cls()
    try:
        dataset.extend(
            {name: arrays[f"steps/{name}.npy"] for name in STEP_FIELDS},
            {name: arrays[f"episodes/{name}.npy"] for name in EPISODE_FIELDS},
            {key: arrays[f"infos/{key}.npy"] for key in index["infos"]},
        )
    except ValueError as error:  # (e.g. two episodes of one number, written by hand)
        raise DatasetFileError(f"{path} holds data dartil cannot use: {error}") from None
    if len(dataset) != index["steps"] or dataset.n_episodes != index["episodes"]:
        raise DatasetFileError(f"{path}: its arrays do not hold the steps its index counts")
    if isinstance(index.get("source"), dict):
        dataset.source = index["source"]
    return dataset


def _not_content(error: BaseException) -> bool:
    """An OSError about reaching the file (missing, a directory, no permission), not
    about what it holds: it is raised as it is."""
    return isinstance(error, FileNotFoundError | IsADirectoryError | PermissionError)


def _index(archive: zipfile.ZipFile, path: Path) -> dict:
    if _INDEX not in archive.namelist():
        raise DatasetFileError(
            f"{path} has no {_INDEX}: it is not a dartil dataset file of version {VERSION} "
            "(dartil 0.1's Dataset.save wrote a plain .npz with fewer fields; collect the "
            "data again to save it in this version)"
        )
    index = json.loads(archive.read(_INDEX))
    if not isinstance(index, dict):
        raise DatasetFileError(f"{path}'s {_INDEX} is not a dartil index (a JSON object)")
    if index.get("format") != FORMAT or index.get("version") != VERSION:
        raise DatasetFileError(
            f"{path} is a {index.get('format')!r} file of version {index.get('version')!r}; "
            f"this dartil reads {FORMAT!r} version {VERSION}"
        )
    return index


def _expected(index: dict, path: Path, archive: zipfile.ZipFile) -> list[str]:
    names = [f"steps/{n}.npy" for n in STEP_FIELDS] + [f"episodes/{n}.npy" for n in EPISODE_FIELDS]
    names += [f"infos/{key}.npy" for key in index["infos"]]
    missing = sorted(set(names) - set(archive.namelist()))
    if missing:
        raise DatasetFileError(f"{path} lacks {', '.join(missing)}")
    return names


def _read_member(archive: zipfile.ZipFile, path: Path, name: str, observations: str):
    info = archive.getinfo(name)
    frames = name in ("steps/observations.npy", "episodes/final_observations.npy")
    in_place = frames and (
        observations == "disk" or (observations == "auto" and info.file_size >= _ON_DISK_FROM)
    )
    if in_place and info.compress_type == zipfile.ZIP_STORED:
        start = _data_offset(path, info)
        rows = FrameFile(path, start=start)
        end = start + info.file_size
        if rows.offset + len(rows) * rows.row_bytes != end or path.stat().st_size < end:
            raise DatasetFileError(f"{path}: member {name} does not hold the rows it declares")
        return FrameStore([rows])
    with archive.open(name) as member:
        array = np.lib.format.read_array(member, allow_pickle=False)
        if member.read(1):
            raise DatasetFileError(f"{path}: member {name} has bytes after its array")
    return array


def _data_offset(path: Path, info: zipfile.ZipInfo) -> int:
    """Where an uncompressed member's bytes start in the archive file."""
    with open(path, "rb") as handle:
        handle.seek(info.header_offset)
        header = handle.read(30)
    signature, *_, name_length, extra_length = struct.unpack("<4s5H3I2H", header)
    if signature != b"PK\x03\x04":
        raise DatasetFileError(f"{path}: a damaged entry for {info.filename}")
    return info.header_offset + 30 + name_length + extra_length
