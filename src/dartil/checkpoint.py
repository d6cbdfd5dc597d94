"""A :func:`dartil.train` run that resumes between iterations: its state after each one.

With ``train(..., checkpoint=DIR)``, the loop writes its whole state to ``DIR`` after
every finished iteration, and a later call with the same ``DIR`` (after a crash, a
SIGKILL or the end of a session) goes on from the iteration after the last one written.
A resumed run ends with exactly the run an uninterrupted one gives: an iteration's
episodes and fit are seeded by the root seed and its index alone
(:func:`dartil.rollout.episode_seeds`), and everything else it reads (the aggregate, the
fitted learner, DART's estimate, the counts) is in the state. Only the iteration that
was running when the run stopped is lost. Layout of ``DIR``::

    checkpoint.json   {"format": 1, "key": ..., "iteration": n, "state": "state-000n.pkl",
                       "sha256": <of the state file>, "data_dir": <the frames' directory>,
                       "frames": {name: [bytes, sha256]}, "dartil": <version>,
                       "progress": [{"reward", "normalized_reward", "surrogate_loss_rate"}
                       of each finished iteration: shown by `dartil status`, not read back]}
    state-000n.pkl    the loop's state after iteration n (a pickle)
    lock              held (``flock``) by the process running with the checkpoint, naming
                      it (:meth:`Checkpoint.locked`): a second run on ``DIR`` is refused
    fit.json, fit.pt  while a torch learner's fit runs: its progress after its last saved
                      epoch (:class:`FitProgress`), so a resumed run goes on inside the fit

Each file is written atomically (:mod:`dartil.files`), the state before the record that
names it, so a run stopped while writing leaves the previous checkpoint whole. Nothing is
used on trust: :meth:`Checkpoint.load` checks the record's format and key, the state's
checksum, and the size and checksum of every frame file of an on-disk aggregate
(``data_dir``, whose files the state refers to rather than copies, by their names
relative to it, so a run directory may be moved) before it unpickles anything. An
unsound checkpoint (truncated, edited, a frame file gone, a state this dartil cannot
read) is reported and the run starts over (at its first new save, the frame files the
unsound record names inside ``data_dir`` and that the new run does not use are removed,
so a start-over does not leave an aggregate's worth of frames behind); a checkpoint of
another run (another key) is an error. The state is a pickle: load only checkpoints you
wrote. Trackers are shown the iterations read back (with the times they took, kept in the
state) before the new ones. A file that cannot be read now (permissions, an I/O error)
is not unsound: its OSError stops the run and nothing is removed. A directory that holds
other files and no record is refused (:meth:`Checkpoint.check_own`), as a run removes
files of its own names in it.

Inside an iteration, a fit of dartil's torch learners (hours for the paper's CNN at 300 x
300 on a CPU) saves its progress at the end of an epoch, at most once a minute
(:attr:`Checkpoint.fit_every`), and after its last epoch (removed when the iteration's
state is saved): the weights, the optimizer's momentum, the minibatch
order's generator and the early-stopping record. The resumed run repeats the iteration's
collection (seeded, so the same aggregate), and the fit goes on from that epoch, to the
weights the uninterrupted fit ends with, bit for bit at the same thread count. The
progress names the fit it belongs to (the run's key, the iteration, and a fingerprint of
the learner's parameters, seed and data) and is checked like the state; an unsound or
foreign one is ignored with a warning, and the fit starts from its first epoch.

The key says which run a checkpoint belongs to: by default the method, the learner's
class and parameters, the budget, the seed, the loop's options, a digest of the
initial data, the env's id (or a ``functools.partial``'s function and arguments) and the
supervisor's class (:func:`run_key`); an env's or supervisor's contents are the caller's
to keep the same. The figure runner's key is its spec's digest and the cell's name.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import pickle
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dartil.files import (
    FileLock,
    atomic_write_text,
    atomic_writer,
    holder_note,
    lock_holder,
    moved,
    rebased,
)
from dartil.learners.progress import current_fit_progress, fit_progress

# (LoopState lives in dartil.loop_state; named here too, as the checkpoints pickled
# before it moved refer to dartil.checkpoint.LoopState)
from dartil.loop_state import LoopState
from dartil.reprs import address_free_repr

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "CheckpointInUse",
    "FitProgress",
    "LoopState",
    "address_free_repr",
    "current_fit_progress",
    "fit_saved",
    "run_key",
]

_FORMAT = 1
_RECORD = "checkpoint.json"
_LOCK = "lock"  # held by the run that uses the checkpoint (dartil.files.FileLock)
#: The measures of each finished iteration the record carries ("progress").
_PROGRESS = ("reward", "normalized_reward", "surrogate_loss_rate")
_FIT_RECORD, _FIT_STATE = "fit.json", "fit.pt"


class CheckpointError(ValueError):
    """A checkpoint that cannot be trusted; the message says why."""


class CheckpointInUse(RuntimeError):
    """Another run (another process) holds the checkpoint: it is saving into it."""


#: The modules whose classes moved since a checkpoint of an older dartil pickled them.
_MOVED = {
    "dartil.frames": "dartil.data.frames",
    "dartil.dataset_file": "dartil.data.file",
    "dartil.interop": "dartil.data.interop",
    "dartil.lerobot": "dartil.data.lerobot",
    "dartil.envs.source": "dartil.data.source",
    "dartil.policy_file": "dartil.policy.file",
    "dartil.experts.policy": "dartil.policy.expert",
}


class _Unpickler(pickle.Unpickler):
    """Unpickles a state, finding a class where it now lives (:data:`_MOVED`)."""

    def find_class(self, module: str, name: str):
        return super().find_class(_MOVED.get(module, module), name)


def run_key(**parts: Any) -> str:
    """A key naming a run by its parts' reprs (sorted by name), object addresses left
    out (:func:`address_free_repr`)."""
    text = json.dumps({name: address_free_repr(value) for name, value in sorted(parts.items())})
    return hashlib.sha256(text.encode()).hexdigest()


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while block := file.read(1 << 24):
            digest.update(block)
    return digest.hexdigest()


class _HashingWriter:
    """A file that hashes what is written to it."""

    def __init__(self, file) -> None:
        self.file, self.digest = file, hashlib.sha256()

    def write(self, data) -> int:
        self.digest.update(data)
        return self.file.write(data)

    def flush(self) -> None:
        self.file.flush()


@dataclass
class Checkpoint:
    """A run's checkpoint directory (see the module docs).

    Args:
        directory: where the checkpoint lives (created when a run takes its lock,
            :meth:`locked`; removed again if the run ends before its first save).
        key: which run it belongs to; a checkpoint with another key is refused.
        fit_every: seconds between two saves of a running torch fit's progress (after
            an epoch, at most this often; :class:`FitProgress`).
    """

    directory: Path
    key: str = ""
    #: Frame files already hashed: path -> ((bytes, mtime, inode), sha256), so each file
    #: is hashed once (and again only if it is replaced).
    _hashed: dict = field(default_factory=dict, repr=False)
    #: The frame files of an unsound checkpoint that the run started over from: removed
    #: at the first new save (what the new run does not use, inside its data_dir).
    _stale: list = field(default_factory=list, repr=False)
    #: Seconds between two saves of a running fit's progress (:class:`FitProgress`).
    fit_every: float = 60.0
    #: The lock while a :meth:`locked` block of this object runs (None otherwise).
    _lock: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.directory = Path(self.directory)

    @property
    def record_path(self) -> Path:
        return self.directory / _RECORD

    def exists(self) -> bool:
        return self.record_path.exists()

    def save(self, state: LoopState) -> None:
        """Write ``state``: the state file, then the record naming it; older states go."""
        self.directory.mkdir(parents=True, exist_ok=True)
        name = f"state-{state.iteration:04d}.pkl"
        with atomic_writer(self.directory / name) as file:
            hashing = _HashingWriter(file)
            pickle.dump(state, hashing, protocol=pickle.HIGHEST_PROTOCOL)
        record = {
            "format": _FORMAT,
            "key": self.key,
            "iteration": state.iteration,
            "state": name,
            "sha256": hashing.digest.hexdigest(),
            "data_dir": state.data_dir,
            "frames": {
                _relative(p, state.data_dir): self._frame_digest(p)
                for p in state.dataset.frame_files()
            },
            "dartil": _version(),
            # What each finished iteration measured, for `dartil status` (not read back).
            "progress": [
                {name: float(getattr(r, name, math.nan)) for name in _PROGRESS}
                for r in state.history
            ],
        }
        atomic_write_text(self.record_path, json.dumps(record, indent=1))
        FitProgress(self.directory, self.key).clear()  # the state holds the fit now
        self._remove_other_states(keep=name)
        self._remove_stale_frames(state)

    def _remove_stale_frames(self, state: LoopState) -> None:
        """The unsound checkpoint's frame files, now that a sound one replaces it: only
        those under the run's data_dir that its aggregate does not use."""
        stale, self._stale = self._stale, []
        if not stale or state.data_dir is None:
            return
        home = Path(state.data_dir).resolve()
        used = {Path(p).resolve() for p in state.dataset.frame_files()}
        for path in stale:
            with contextlib.suppress(OSError, ValueError):
                path = Path(path).resolve()
                if path not in used and path.is_relative_to(home) and path.suffix == ".npy":
                    path.unlink(missing_ok=True)

    def _states(self) -> list[Path]:
        """The state files in the directory (``state-<4 digits>.pkl``)."""
        return sorted(p for p in self.directory.glob("state-*.pkl") if _STATE.fullmatch(p.name))

    def _remove_other_states(self, keep: str | None = None) -> None:
        """Older states, and temporary files a stopped save of one of dartil's own files
        left (:func:`dartil.files.atomic_writer` names them ``.<name>.<random>.tmp``)."""
        left = [p for p in self.directory.glob(".*.tmp") if _own(p.name)]
        for old in [*self._states(), *left]:
            if old.name != keep:
                old.unlink(missing_ok=True)

    def check_own(self) -> None:
        """The directory is new, empty or a checkpoint's: one that holds other files and
        no record is refused (a ValueError naming some). Subdirectories (a run's own
        ``data_dir`` inside it, say) and hidden files (``.DS_Store``, NFS's ``.nfs*``)
        do not count: a run never removes those; a ``fit.pt`` without its ``fit.json``
        does (a run would remove it)."""
        if self.exists() or not self.directory.is_dir():
            return
        names = {p.name for p in self.directory.iterdir() if not p.is_dir()}
        mine = {n for n in names if _own(n) or n.startswith(".")}
        if _FIT_STATE in names and _FIT_RECORD not in names:
            mine.discard(_FIT_STATE)
        foreign = sorted(names - mine)
        if foreign:
            raise ValueError(
                f"the checkpoint directory {self.directory} holds files that are not a "
                f"dartil checkpoint's ({', '.join(foreign[:3])}"
                f"{', ...' if len(foreign) > 3 else ''}): give a new or empty directory"
            )

    def _frame_digest(self, path: Path) -> list:
        found = _identity(path)
        cached = self._hashed.get(path)
        if cached is None or cached[0] != found:
            cached = self._hashed[path] = (found, _sha256(path))
        return [found[0], cached[1]]

    def load(self, data_dir: str | None = None) -> LoopState | None:
        """The state written last; None where there is no checkpoint.

        ``data_dir`` is where the run keeps its aggregate's frames now (absolute, or
        None): where the checkpoint's frame directory has been moved or copied there,
        the frames are checked and read there.

        Raises:
            CheckpointError: the checkpoint is unsound (the message says why).
            ValueError: it belongs to another run (another key).
        """
        if not self.exists():
            return None
        try:
            record = json.loads(_read(self.record_path).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise CheckpointError(f"{self.record_path} is unreadable ({error})") from None
        if isinstance(record, dict) and not {"format", "key"} & set(record):
            raise ValueError(
                f"{self.record_path} is not a dartil checkpoint's record (it has neither "
                "'format' nor 'key'): give a checkpoint directory of its own"
            )
        if not isinstance(record, dict) or record.get("format") != _FORMAT:
            raise CheckpointError(f"{self.record_path} is not a format-{_FORMAT} record")
        if record.get("key") != self.key:
            raise ValueError(
                f"{self.directory} holds the checkpoint of another run (its key differs: "
                "another env, supervisor, learner, method, budget, seed, initial data or "
                "option); choose another checkpoint directory, or remove it to start this "
                "run over there (its finished iterations are then lost)"
            )
        state_path = self.directory / str(record.get("state"))
        try:
            data = _read(state_path)
        except FileNotFoundError:
            raise CheckpointError(f"its state file {state_path.name} is gone") from None
        if hashlib.sha256(data).hexdigest() != record.get("sha256"):
            raise CheckpointError(f"{state_path.name} does not match its checksum")
        old, new = _data_dirs(record, data_dir)
        try:
            for path, (size, sha) in dict(record.get("frames", {})).items():
                self._check_frames(_located(path, old, new), int(size), str(sha))
        except CheckpointError:
            raise
        except (TypeError, ValueError, AttributeError):
            raise CheckpointError(
                f"{self.record_path}'s list of frame files is malformed"
            ) from None
        relocation = moved(old, new) if old != new else contextlib.nullcontext()
        try:
            with relocation:
                state = _Unpickler(io.BytesIO(data)).load()
        except Exception as error:  # e.g. a class that changed since it was written
            raise CheckpointError(
                f"{state_path.name} cannot be read by this dartil ({type(error).__name__}: "
                f"{error}; written by dartil {record.get('dartil', 'unknown')})"
            ) from None
        if not isinstance(state, LoopState) or state.iteration != record.get("iteration"):
            raise CheckpointError(f"{state_path.name} is not the state of its record")
        if old is not None:  # (records written before frames were relative say none)
            state.data_dir = new
        return state

    def _check_frames(self, path: Path, size: int, sha: str) -> None:
        try:
            found = _identity(path)
        except (FileNotFoundError, NotADirectoryError):
            raise CheckpointError(f"the aggregate's frame file {path} is gone") from None
        if found[0] != size or _sha256(path) != sha:
            raise CheckpointError(f"the aggregate's frame file {path} has changed")
        self._hashed[path] = (found, sha)

    def resume(self, data_dir: str | None = None) -> LoopState | None:
        """:meth:`load`, or None with a warning where the checkpoint is unsound (its
        files are left until the first new save replaces them). A file that cannot be
        read now (permissions, an I/O error) is not unsound: its OSError propagates, and
        nothing is removed."""
        orphans = [] if self.exists() else self._states()
        if orphans:
            warnings.warn(
                f"the checkpoint in {self.directory} has state files but no {_RECORD} to "
                f"vouch for them ({', '.join(p.name for p in orphans)}): the run "
                "starts over",
                RuntimeWarning,
                stacklevel=3,
            )
            return None
        try:
            return self.load(data_dir)
        except CheckpointError as error:
            warnings.warn(
                f"the checkpoint in {self.directory} is unsound ({error}): the run starts over",
                RuntimeWarning,
                stacklevel=3,
            )
            self._stale = self._recorded_frames(data_dir)
            return None

    def _recorded_frames(self, data_dir: str | None) -> list[Path]:
        """The frame files the record names, where it can still be read; else none."""
        try:
            record = json.loads(self.record_path.read_text(encoding="utf-8"))
            old, new = _data_dirs(record, data_dir)
            return [_located(name, old, new) for name in dict(record["frames"])]
        except Exception:  # an unreadable record: nothing known to remove
            return []

    @contextlib.contextmanager
    def locked(self):
        """Hold the checkpoint for one run (``lock`` in its directory); a
        :class:`CheckpointInUse` naming the holder if another process holds it. Inside
        a ``locked()`` block of the same object (the CLI's, around its trackers, and then
        :func:`dartil.train`'s), a nested one holds nothing more."""
        if self._lock is not None:
            yield self
            return
        self.check_own()
        made = not self.directory.exists()
        lock = FileLock(self.directory / _LOCK)
        if not lock.acquire():
            raise CheckpointInUse(
                f"the checkpoint in {self.directory} is in use by another run"
                f"{holder_note(lock_holder(lock.path))}; let it finish (the same call then returns "
                "its run), or choose another checkpoint directory"
            )
        self._lock = lock
        try:
            with lock:
                yield self
        finally:
            self._lock = None
            if made:  # (made for the lock: a run stopped before its first save leaves
                with contextlib.suppress(OSError):  # no empty directory; a given one stays)
                    self.directory.rmdir()

    @contextlib.contextmanager
    def fitting(self, iteration: int):
        """While iteration ``iteration`` fits its learner: where the fit keeps its
        progress (:func:`current_fit_progress`). The fit saves its last epoch too, and
        the progress stays until the iteration's state is saved (:meth:`save`), so a
        stop after the fit and before that save does not cost the fit."""
        progress = FitProgress(self.directory, f"{self.key}/{iteration}", self.fit_every)
        with fit_progress(progress):  # (the learners read it: dartil.learners.progress)
            yield progress

    def clear(self) -> None:
        """Remove the checkpoint's files (and the directory, if it is then empty)."""
        self.record_path.unlink(missing_ok=True)
        FitProgress(self.directory, self.key).clear()
        self._remove_other_states()
        with contextlib.suppress(OSError):
            self.directory.rmdir()


_STATE = re.compile(r"state-\d{4,}\.pkl")


def _own(name: str) -> bool:
    """Whether a file name is one a checkpoint writes (or a save of one left, stopped:
    ``.<name>.<random>.tmp``, :func:`dartil.files.atomic_writer`'s)."""
    if name.startswith(".") and name.endswith(".tmp"):
        name = ".".join(name.split(".")[1:-2])
    return name in (_RECORD, _LOCK, _FIT_RECORD, _FIT_STATE) or bool(_STATE.fullmatch(name))


def _read(path: Path) -> bytes:
    """A checkpoint file's bytes. An OSError other than the file being gone says it
    cannot be read now (permissions, storage), not that it is unsound: it is raised as
    such, naming the file, so that the run stops and its checkpoint stays as it is."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise
    except OSError as error:
        raise OSError(
            error.errno,
            f"cannot read the checkpoint file {path} ({error.strerror}); it is left as it "
            "is: make it readable and run again",
        ) from None


def _identity(path: Path) -> tuple[int, int, int]:
    """(bytes, modification time, inode): what tells a file replaced since it was hashed."""
    stat = path.stat()
    return stat.st_size, stat.st_mtime_ns, stat.st_ino


def _version() -> str:
    from dartil._version import __version__

    return __version__


def _relative(path: Path, data_dir: str | None) -> str:
    """A frame file's name in a record: relative to the run's data_dir when inside it."""
    if data_dir is not None:
        try:
            return str(Path(path).relative_to(data_dir))
        except ValueError:
            pass
    return str(path)


def _data_dirs(record: dict, data_dir: str | None) -> tuple[str | None, str | None]:
    """(where the record's frames were written, where they are now): ``data_dir`` when
    the run keeps them somewhere (a moved run directory), else where they were."""
    old = record.get("data_dir")
    return old, (data_dir if old is not None and data_dir is not None else old)


def _located(name: str, old: str | None, new: str | None) -> Path:
    """Where a recorded frame file is now: relative names (and absolute ones under the
    old data_dir) under the new data_dir."""
    path = Path(name)
    if not path.is_absolute():
        return Path(new) / path
    return path if old is None or new is None else rebased(path, old, new)


@dataclass
class FitProgress:
    """A running fit's progress in a checkpoint directory: ``fit.pt`` (what the learner
    saves, written with ``torch.save``) and ``fit.json`` (format, key, fingerprint, epoch
    and the checksum of ``fit.pt``), each written atomically, the state first.

    Args:
        directory: the checkpoint's directory.
        key: which fit (the run's key and the iteration).
        every: seconds between two saves (:meth:`due`).
    """

    directory: Path
    key: str
    every: float = 60.0
    _last: float = field(default_factory=time.monotonic, repr=False)

    def due(self) -> bool:
        """Whether ``every`` seconds have passed since the fit started or last saved."""
        return time.monotonic() - self._last >= self.every

    def save(self, fingerprint: str, epoch: int, state: dict, unit: str = "epochs") -> None:
        """Keep ``state``, the fit after ``epoch`` epochs (of the fit ``fingerprint``);
        a step-counted fit counts in ``unit="steps"``."""
        import torch

        self.directory.mkdir(parents=True, exist_ok=True)
        with atomic_writer(self.directory / _FIT_STATE) as file:
            hashing = _HashingWriter(file)
            torch.save(state, hashing)
        record = {
            "format": _FORMAT,
            "key": self.key,
            "fingerprint": fingerprint,
            "epoch": epoch,
            "unit": unit,
            "sha256": hashing.digest.hexdigest(),
        }
        atomic_write_text(self.directory / _FIT_RECORD, json.dumps(record, indent=1))
        self._last = time.monotonic()

    def load(self, fingerprint: str) -> tuple[int, dict] | None:
        """(epochs done, state) of this fit's saved progress; None where there is none,
        or (with a warning) where it is unsound or another fit's."""
        record_path = self.directory / _FIT_RECORD
        if not record_path.exists():
            return None
        try:
            record = json.loads(_read(record_path).decode("utf-8"))
            if record.get("key") != self.key or record.get("fingerprint") != fingerprint:
                raise CheckpointError("it belongs to another fit")
            data = _read(self.directory / _FIT_STATE)
            if hashlib.sha256(data).hexdigest() != record.get("sha256"):
                raise CheckpointError(f"{_FIT_STATE} does not match its checksum")
            import torch

            state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
            return int(record["epoch"]), state
        except OSError as error:
            if not isinstance(error, FileNotFoundError):
                raise  # (cannot be read now: not unsound, and its epochs are not given up)
            reason = f"{Path(error.filename or '?').name} is gone"
        except CheckpointError as error:
            reason = str(error)
        except Exception as error:  # (a malformed record, or a state torch cannot read)
            reason = f"{type(error).__name__}: {error}"
        warnings.warn(
            f"the fit's progress in {self.directory} is not used ({reason}): the fit "
            "starts from its first epoch",
            RuntimeWarning,
            stacklevel=2,
        )
        return None

    def clear(self) -> None:
        for name in (_FIT_RECORD, _FIT_STATE):
            (self.directory / name).unlink(missing_ok=True)


def fit_saved(directory: Path) -> tuple[int, str] | None:
    """How far a checkpoint's running fit has saved its progress, for ``dartil status``:
    ``(count, unit)``, the unit ``"epochs"`` or (a step-counted fit) ``"steps"``."""
    with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
        record = json.loads((Path(directory) / _FIT_RECORD).read_text())
        return int(record["epoch"]), str(record.get("unit", "epochs"))
    return None
