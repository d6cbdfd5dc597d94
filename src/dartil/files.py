"""Files dartil writes: atomically, with the permissions the umask gives; and locks.

Every result file is written to a temporary file beside its target, flushed, synced and
renamed over it, so that no reader (a resumed run, another process) ever sees half of
one. ``tempfile.mkstemp`` makes its file ``0600``; the rename keeps that mode, so the
temporary file gets the mode an ordinary ``open`` would give (``0666`` less the umask:
``0644`` under the usual umask 022) before it is renamed.

A :class:`FileLock` says that one process is computing something (a figure's cell): an
advisory ``flock`` on a file that names its holder, released when the holder lets go or
ends, however it ends (SIGKILL included), so a crash never leaves a stale lock.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import os
import socket
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

try:
    import fcntl
except ImportError:  # (not POSIX: no locks, see FileLock)
    fcntl = None

__all__ = [
    "FileLock",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_writer",
    "check_output",
    "default_mode",
    "holder_note",
    "holder_text",
    "is_stream",
    "lock_holder",
    "lock_is_free",
    "locks_work",
    "moved",
    "partial_path",
    "rebased",
    "relocated",
    "remove_unfinished",
]


def default_mode(directory: bool = False) -> int:
    """``0o666`` less this process's umask: the mode ``open(path, "w")`` gives (for a
    ``directory``, ``0o777`` less it: what ``mkdir`` gives)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


#: The temporary files of this process's atomic writes in progress, with the pid that
#: made each (a forked child does not own its parent's): what an exit that skips their
#: own cleanup (a second Ctrl-C) removes first (:func:`remove_unfinished`).
_UNFINISHED: set[tuple[int, str]] = set()


def remove_unfinished() -> None:
    """Remove the temporary files of this process's atomic writes in progress (before an
    exit that skips Python's unwinding, which would have removed them)."""
    for pid, temporary in list(_UNFINISHED):
        if pid == os.getpid():
            with contextlib.suppress(OSError):
                os.unlink(temporary)


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary file that becomes ``path`` only when the block ends without an error.

    The data goes to a temporary file beside ``path``, is synced, and is renamed over it;
    on an error or an interrupt the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    unfinished = (os.getpid(), temporary)
    _UNFINISHED.add(unfinished)
    try:
        with os.fdopen(handle, "wb") as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, default_mode())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    finally:
        _UNFINISHED.discard(unfinished)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that no reader ever sees a half-written file."""
    with atomic_writer(path) as file:
        file.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


#: The descriptors of the locks this process holds. A forked child shares their locks,
#: so it closes its copies at once: a lock then ends with the process that took it, not
#: with the last child it forked (a DataLoader's workers, a user's subprocess).
_HELD: set[int] = set()


def _close_held_in_child() -> None:
    for fd in _HELD:
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_held_in_child)


class FileLock:
    """An exclusive, non-blocking lock on ``path`` that records who holds it.

    :meth:`acquire` takes an ``flock`` on the file (made if missing) and writes the
    holder (pid, host, start time) into it; :meth:`release` removes the file and lets
    go. The kernel releases the lock when the holding process ends, so a killed holder
    leaves at most an unlocked file, which the next :meth:`acquire` takes over. Locks
    work between the processes of one machine, and across machines on a shared file
    system whose ``flock`` does (NFS v4 does). Where there is no ``fcntl`` (Windows),
    :meth:`acquire` always succeeds and nothing is locked. ``with lock:`` releases at
    the block's end; it does not acquire (call :meth:`acquire` and check its answer).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._fd: int | None = None
        self._owner = 0  # the pid that holds it

    @property
    def is_held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> bool:
        """Take the lock; False if another process (or lock) holds it (a refusal is
        retried for half a second, never waited out longer)."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this lock")
        if fcntl is None:
            return True
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # lock_holder's probe holds a shared lock for microseconds (longer on a loaded
        # machine or NFS): a refusal is tried again for up to half a second.
        deadline = time.monotonic() + 0.5
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, default_mode())
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                if time.monotonic() > deadline:
                    return False
                time.sleep(0.01)
                continue
            # A holder releasing meanwhile removed the file this fd opened: lock the one
            # now at the path instead (else two processes could both hold "the" lock).
            if _inode(self.path) == os.fstat(fd).st_ino:
                break
            os.close(fd)
        try:
            holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps(holder).encode())
        except BaseException:
            os.close(fd)  # (a full disk: not held, rather than held by nobody's fd)
            raise
        self._fd, self._owner = fd, os.getpid()
        _HELD.add(fd)
        return True

    def release(self) -> None:
        """Let go (the file is removed first, while still held); a no-op if not held."""
        if self._fd is None:
            return
        if os.getpid() != self._owner:  # a forked child: the lock is its parent's
            self._fd = None
            return
        self.path.unlink(missing_ok=True)
        _HELD.discard(self._fd)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> FileLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def locks_work() -> bool:
    """Whether :class:`FileLock` locks anything here (not where there is no ``fcntl``)."""
    return fcntl is not None


def lock_holder(path: str | os.PathLike) -> dict[str, Any] | None:
    """Who holds the :class:`FileLock` at ``path`` now (its pid, host and ``since``, a
    POSIX time; ``{}`` while it is being written), or None if nobody does."""
    if fcntl is None:
        return None
    return _probe(path)[1]


def lock_is_free(path: str | os.PathLike) -> bool:
    """Whether the :class:`FileLock` file at ``path`` is there and held by nobody (its
    holder ended): False where it is held, missing, or cannot be probed (an error, or no
    ``fcntl``), so that a caller removing what a dead holder left never takes a live
    one's."""
    if fcntl is None:
        return False
    try:
        return _probe(path)[0] == "free"
    except OSError:  # (the probe itself failed)
        return False


def _probe(path: str | os.PathLike) -> tuple[str | None, dict[str, Any] | None]:
    """``("held", holder)``, ``("free", None)`` (a file a killed holder left), or
    ``(None, None)`` where there is no file or this process may not read it: nothing
    known. A shared lock is tried for an instant; ``flock``'s own errors propagate."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None, None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.read(fd, 4096) or b"{}")
            except ValueError:
                holder = {}
            return "held", holder if isinstance(holder, dict) else {}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return "free", None
    finally:
        os.close(fd)


def holder_text(holder: dict) -> str:
    """``pid 5010 on epyc, since 2026-12-17 10:19``, from what a lock file says (``""``
    when it says nothing yet)."""
    known = []
    if "pid" in holder:
        known.append(f"pid {holder['pid']}" + (f" on {holder['host']}" if "host" in holder else ""))
    if isinstance(holder.get("since"), (int, float)):
        known.append(time.strftime("since %Y-%m-%d %H:%M", time.localtime(holder["since"])))
    return ", ".join(known)


def holder_note(holder: dict | None) -> str:
    """:func:`holder_text` in parentheses after a space, for the end of a message (``""``
    when the lock file says nothing yet, or there is none)."""
    text = holder_text(holder or {})
    return f" ({text})" if text else ""


def _inode(path: Path) -> int | None:
    try:
        return os.stat(path).st_ino
    except FileNotFoundError:
        return None


def is_stream(path: str | os.PathLike) -> bool:
    """Whether ``path`` (its links followed) is a device or a pipe, not a file or folder."""
    path = Path(path)
    return path.exists() and not path.is_file() and not path.is_dir()


def partial_path(path: str) -> str:
    """Where a stopped run writes its finished part: ``path`` itself, unless a file is
    there already (an earlier run's whole result, which a part must not replace): then
    beside it, ``<name>.partial<suffix>``."""
    given = Path(path)
    if is_stream(given) or not given.exists():
        return str(path)
    return str(given.with_name(f"{given.stem}.partial{given.suffix}"))


def check_output(name: str, path: Path, kind: str) -> None:
    """Refuse, before any work, an output ``path`` (a ``"file"`` or a ``"directory"``)
    that could not be written at the end: a missing or unwritable directory, a directory
    where a file goes, a file where a directory goes. The ValueError names ``name`` (an
    option or a parameter) and the path."""
    if kind == "file" and is_stream(path):
        return  # a device or a pipe (/dev/stdout): written straight, nothing to check
    path = path.resolve() if path.is_symlink() else path
    if kind == "file" and path.is_dir():
        raise ValueError(f"{name} {str(path)!r} is a directory; give a file name")
    if kind == "directory" and path.exists() and not path.is_dir():
        raise ValueError(f"{name} {str(path)!r} is a file, not a directory")
    # The directory it goes in (or, for a directory to be made, its nearest existing
    # ancestor) must exist and take a new file.
    home = path if kind == "directory" else path.parent
    while kind == "directory" and not home.exists() and home != home.parent:
        home = home.parent
    if not home.exists():
        raise ValueError(f"{name} {str(path)!r}: the directory {str(home)!r} does not exist")
    if not home.is_dir():
        raise ValueError(f"{name} {str(path)!r}: {str(home)!r} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=home):
            pass
    except OSError as error:
        raise ValueError(
            f"{name} {str(path)!r}: cannot write in {str(home)!r} ({error.strerror or error})"
        ) from None


#: (old directory, new directory) while unpickling data whose files were moved.
_MOVED: contextvars.ContextVar[tuple[Path, Path] | None] = contextvars.ContextVar(
    "dartil_moved", default=None
)


@contextlib.contextmanager
def moved(old: str | os.PathLike, new: str | os.PathLike) -> Iterator[None]:
    """Unpickle frame files and datasets that lived under ``old`` as living under ``new``
    (a run directory moved or copied since they were pickled)."""
    token = _MOVED.set((Path(old), Path(new)))
    try:
        yield
    finally:
        _MOVED.reset(token)


def rebased(path: str | os.PathLike, old: str | os.PathLike, new: str | os.PathLike) -> Path:
    """Where ``path`` is now if it lay under ``old`` and that directory is now ``new`` (a
    run directory moved or copied); ``path`` itself where it is not under ``old``. A
    relative ``path`` is taken as from where this process runs."""
    try:
        return Path(new) / Path(path).resolve().relative_to(Path(old).resolve())
    except ValueError:
        return Path(path)


def relocated(path: Path | None) -> Path | None:
    """Where ``path`` is now, inside :func:`moved` (else ``path`` itself)."""
    where = _MOVED.get()
    return path if path is None or where is None else rebased(path, *where)
