"""Stopping cleanly on Ctrl-C and SIGTERM.

The command line runs its work inside :func:`stop_on_signals`: the first SIGINT or
SIGTERM raises :class:`Interrupted` in the main thread, so every ``finally`` runs (pools
cancelled, worker processes terminated and reaped, shared memory unlinked) and the
finished cells of a figure stay on disk for ``--resume``; a second SIGINT exits at once.
Worker processes call :func:`worker_signals` when they start: they ignore SIGINT (the
terminal sends it to the whole process group; the driver decides), and turn SIGTERM (the
driver terminating them) into :class:`Interrupted` so that their own ``finally`` blocks
release what they hold.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress

__all__ = [
    "FORKSERVER_PRELOAD",
    "Interrupted",
    "exit_now",
    "forkserver",
    "stop_on_signals",
    "terminate_pool",
    "worker_signals",
]

#: What the forkserver imports once, before it forks any worker: every worker of the
#: figure runner's job pool and of the processes backend then starts with dartil and
#: scikit-learn loaded (milliseconds), not with its own import (about 1.5 s each here).
#: The driver's ``__main__`` is not among them (see ``processes._main_not_imported``).
FORKSERVER_PRELOAD = ("dartil.experiments.runner", "dartil.backends.processes", "sklearn.svm")


def forkserver():
    """multiprocessing's forkserver context, preloading :data:`FORKSERVER_PRELOAD`.

    dartil's pools use the forkserver, not fork: a forked child of a process whose
    PyTorch (OpenMP) threads are running can deadlock. The forkserver is one clean
    process per driver, started at the first pool; its preload applies from then on.
    """
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return context


class Interrupted(BaseException):
    """A SIGINT or SIGTERM arrived; ``exit_code`` is 128 + the signal's number.

    A BaseException, as KeyboardInterrupt is, so that ``except Exception`` does not
    swallow it.
    """

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(signal.Signals(signum).name)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Raise :class:`Interrupted` at the first SIGINT or SIGTERM; exit at a second SIGINT."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def handler(signum, frame):
        if received and signum == signal.SIGINT:
            os._exit(128 + signum)  # the second Ctrl-C: now
        received.append(signum)
        raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def worker_signals(driver: int | None = None) -> None:
    """In a worker process: ignore SIGINT; SIGTERM raises :class:`Interrupted`; and, on
    Linux, a SIGTERM when the parent dies (``PR_SET_PDEATHSIG``), so that no worker
    outlives the run that started it, whatever killed that run.

    A forkserver's worker has the forkserver as its parent, not the ``driver`` process
    that made the pool; and a worker the driver's death caught mid-start would wait for
    tasks forever (it holds the write end of its own task pipe), keeping the forkserver
    alive too. So, given the ``driver``'s pid, a watchdog thread ends the worker within
    half a second of the driver's death.
    """
    if driver is not None:
        threading.Thread(target=_watch, args=(driver,), daemon=True, name="dartil-watchdog").start()

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second one ends it outright
        raise Interrupted(signum)

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, handler)
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
            return
        if os.getppid() != parent:  # the parent died before the request took effect
            os.kill(os.getpid(), signal.SIGTERM)


_PR_SET_PDEATHSIG = 1


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True  # no /proc: kill(0) said it exists


def _watch(driver: int, period: float = 0.5) -> None:
    while _running(driver):
        time.sleep(period)
    os._exit(128 + signal.SIGTERM)  # the driver is gone: so is its work


def terminate_pool(pool, timeout: float = 5.0) -> None:
    """Cancel a ``ProcessPoolExecutor``'s work and terminate and reap its processes."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout)
        if process.is_alive():
            process.kill()
            process.join(timeout)


def exit_now(code: int) -> None:
    """Flush and leave the process at once, skipping interpreter shutdown (whose joins of
    the executors' threads could wait on workers that were just terminated)."""
    for stream in (sys.stdout, sys.stderr):
        with suppress(OSError, ValueError):
            stream.flush()
    os._exit(code)
