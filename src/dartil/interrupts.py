"""Stopping cleanly on Ctrl-C and SIGTERM.

The command line runs its work inside :func:`stop_on_signals`: the first SIGINT or
SIGTERM raises :class:`Interrupted` in the main thread, so every ``finally`` runs (pools
cancelled, worker processes terminated and reaped, shared memory unlinked) and the
finished cells of a figure stay on disk for ``--resume``; a second SIGINT exits at once.
Worker processes call :func:`worker_signals` when they start: they ignore SIGINT (the
terminal sends it to the whole process group; the driver decides), and turn SIGTERM (the
driver terminating them) into :class:`Terminated` so that their own ``finally`` blocks
release what they hold; their tasks are wrapped in :func:`worker_task`, which then ends
the process at once (a pool's worker would otherwise report the exception as the task's
result and wait for the next one). Terminated is a SystemExit, so a worker stopped between
tasks also ends quietly, without a traceback. The forkserver starts with SIGINT
ignored, not only once its preload is imported (:func:`forkserver`).

Python runs a signal's handler in the main thread wherever that thread is, and where it
is inside a finalizer (a ``__del__``, a weakref callback such as multiprocessing's
``Finalize``), the exception cannot propagate: Python prints it as "Exception ignored
in" and goes on as if no signal had come. Both handlers therefore install a
``sys.unraisablehook`` that sends the signal again a moment later (:func:`_raise_again`),
once the finalizer has returned, and prints nothing.
"""

from __future__ import annotations

import ctypes
import functools
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager, suppress

from dartil.files import remove_unfinished

__all__ = [
    "FORKSERVER_PRELOAD",
    "Interrupted",
    "Terminated",
    "add_note",
    "exit_now",
    "forkserver",
    "notes",
    "quiet_resource_tracker",
    "stop_on_signals",
    "terminate_pool",
    "worker_pool",
    "worker_signals",
    "worker_task",
]

#: What the forkserver imports once, before it forks any worker: every worker of the
#: figure runner's job pool and of the processes backend then starts with dartil and
#: scikit-learn loaded (milliseconds), not with its own import (about 1.5 s each here).
#: The driver's ``__main__`` is not among them (see ``processes._main_not_imported``).
FORKSERVER_PRELOAD = (
    "dartil._forkserver",  # a worker whose start is cut off ends quietly
    "dartil.experiments.runner",
    "dartil.backends.processes",
    "sklearn.svm",
)


def forkserver():
    """multiprocessing's forkserver context, preloading :data:`FORKSERVER_PRELOAD`.

    dartil's pools use the forkserver, not fork: a forked child of a process whose
    PyTorch (OpenMP) threads are running can deadlock. The forkserver is one clean
    process per driver, started at the first pool; its preload applies from then on.
    """
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    _start_forkserver_ignoring_sigint()
    return context


def _start_forkserver_ignoring_sigint() -> None:
    """Start the forkserver with SIGINT ignored from its first instruction (an ignored
    signal stays ignored across exec, and Python then installs no KeyboardInterrupt
    handler): it ignores SIGINT anyway once its preload is imported, but a Ctrl-C during
    that import would print a traceback. As the resource tracker's start does, and only
    from the main thread, where the driver's handler is restored at once."""
    from multiprocessing import forkserver as server

    if threading.current_thread() is not threading.main_thread():
        server.ensure_running()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        server.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)


def worker_pool(workers: int, initializer, initargs: tuple) -> ProcessPoolExecutor:
    """A ``ProcessPoolExecutor`` of ``workers`` forkserver processes (:func:`forkserver`),
    each running ``initializer(*initargs)`` first, whose workers end quietly where the
    process that made the pool is gone while they read from it (a task cut off in the
    pipe): nobody is left to report to, and a traceback would only clutter the terminal."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=_QuietWorkers(forkserver()),
        initializer=_initialize,
        initargs=(initializer, *initargs),
    )


def _initialize(initializer, *initargs) -> None:
    """A pool worker's ``initializer(*initargs)``; where the driver terminates the worker
    while it runs (its handler installed, its start not done), the worker ends quietly
    (exit code 143), rather than as the pool logs an initializer's exception: with a
    traceback, under the command's own last line."""
    if initializer is None:
        return
    try:
        initializer(*initargs)
    except Terminated as stop:
        exit_now(stop.code)


class _QuietWorkers:
    """A multiprocessing context whose processes run their target in :func:`_quietly`."""

    def __init__(self, context) -> None:
        self._context = context

    def __getattr__(self, name: str):
        return getattr(self._context, name)

    def Process(self, *args, target=None, **kwargs):
        kwargs["args"] = (target, *kwargs.get("args", ()))
        return self._context.Process(*args, target=_quietly, **kwargs)


def _quietly(target, *args) -> None:
    """A pool worker's loop, ended quietly where the pool is torn down under it: an
    EOFError reading its call queue (the pool's maker closed it: a stop, not a task's
    failure, which the pool sends back as a result), or an OSError once the maker is gone."""
    try:
        target(*args)
    except EOFError:
        os._exit(1)  # the call queue closed while this worker waited on it
    except OSError:
        parent = multiprocessing.parent_process()
        if parent is not None and not parent.is_alive():
            os._exit(1)  # the pool's maker ended while this worker read from it
        raise


def add_note(error: BaseException, note: str) -> None:
    """Add ``note`` to ``error`` as :meth:`BaseException.add_note` does (Python 3.11),
    on Python 3.10 too; :func:`notes` reads them back."""
    if hasattr(error, "add_note"):
        error.add_note(note)
    else:
        error.__notes__ = [*notes(error), note]


def notes(error: BaseException) -> list[str]:
    """The notes :func:`add_note` left on ``error``."""
    return list(getattr(error, "__notes__", ()))


class Interrupted(BaseException):
    """A SIGINT or SIGTERM arrived; ``exit_code`` is 128 + the signal's number.

    A BaseException, as KeyboardInterrupt is, so that ``except Exception`` does not
    swallow it.
    """

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(signal.Signals(signum).name)


#: Seconds a terminated worker has for its cleanup before it ends regardless (less than
#: :func:`terminate_pool`'s wait before its SIGKILL).
TERMINATION_GRACE = 3.0


class Terminated(SystemExit):
    """In a worker process: the driver terminated it (SIGTERM); ``code`` is 143."""

    @property
    def signum(self) -> int:
        return self.code - 128


#: The signals :func:`_raise_again` sent again, which their handler must treat as the
#: first arrival it could not raise, not as a second signal; and their timers.
_SENT_AGAIN: set[int] = set()
_AGAIN_TIMERS: list[_SendAgain] = []


def _raise_again(previous_hook):
    """A ``sys.unraisablehook``: an :class:`Interrupted` or :class:`Terminated` that a
    signal's handler raised inside a finalizer is sent again as its signal, to be raised
    where it can be; anything else goes to ``previous_hook`` (the hook it replaces)."""

    def hook(unraisable) -> None:
        stop = unraisable.exc_value
        if not isinstance(stop, (Interrupted, Terminated)):
            previous_hook(unraisable)
            return
        # Not from here: the handler would run at once, inside this hook, which cannot
        # raise either. A moment later the finalizer has returned.
        _SENT_AGAIN.add(stop.signum)
        again = _SendAgain(stop.signum)
        _AGAIN_TIMERS.append(again)
        again.start()
        again.armed.set()  # (only now: a signal inside start() would land in this hook)

    return hook


class _SendAgain(threading.Thread):
    """Sends ``signum`` to the main thread :data:`_AGAIN_AFTER` seconds after it is
    ``armed``. :func:`_raise_again`'s hook arms it once ``start()`` has returned: under
    load, a plain Timer's delay could run out while the hook still waited in
    ``start()``, and the handler then raised inside the hook, which cannot raise
    ("Exception ignored in sys.unraisablehook"; seen in CI)."""

    def __init__(self, signum: int) -> None:
        super().__init__(daemon=True, name="dartil-send-again")
        self.signum = signum
        self.armed = threading.Event()
        self.cancelled = threading.Event()

    def run(self) -> None:
        self.armed.wait()
        if not self.cancelled.wait(_AGAIN_AFTER):
            _to_main_thread(self.signum)

    def cancel(self) -> None:
        self.cancelled.set()
        self.armed.set()


def _to_main_thread(signum: int) -> None:
    """Send ``signum`` to the main thread, which runs its handler: delivered to that
    thread, it also cuts short a blocking call there (a sleep, a wait on a result), as
    the first arrival would have. ``signal.raise_signal`` from this timer's thread would
    only mark it pending until the main thread's call returned (20 s of a sleep, in the
    test). Where there is no ``pthread_kill`` (Windows), ``raise_signal`` it is: not
    ``os.kill``, which ends a Windows process."""
    if hasattr(signal, "pthread_kill"):
        signal.pthread_kill(threading.main_thread().ident, signum)
    else:
        signal.raise_signal(signum)


def _forget_sent_again() -> None:
    """Cancel the signals :func:`_raise_again` is about to send (their handler is going)."""
    for timer in _AGAIN_TIMERS:
        timer.cancel()
    _AGAIN_TIMERS.clear()
    _SENT_AGAIN.clear()


#: Seconds after which :func:`_raise_again` sends the signal again.
_AGAIN_AFTER = 0.01


def _sent_again(signum: int) -> bool:
    """Whether this arrival of ``signum`` is one :func:`_raise_again` sent."""
    if signum in _SENT_AGAIN:
        _SENT_AGAIN.discard(signum)
        return True
    return False


def worker_task(function):
    """A worker process's task: where the driver terminates the worker during it, the
    task's ``finally`` blocks run and then the process ends (exit code 143)."""

    @functools.wraps(function)
    def task(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except Terminated as stop:
            exit_now(stop.code)

    return task


def quiet_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (if not yet started) without its warnings.

    A command that was interrupted leaves through :func:`exit_now`, so its pools' queues
    never unlink their semaphores; the tracker, a process of its own, unlinks them once
    every process of the run has ended, and warns about each ("leaked semaphore
    objects"). dartil ended those pools itself, so the command line starts the tracker
    with those warnings off (a ``-W`` option it inherits); the library leaves it as is.
    """
    from multiprocessing import resource_tracker

    option = "ignore:resource_tracker:UserWarning"
    if option not in sys.warnoptions:
        sys.warnoptions.append(option)
    resource_tracker.ensure_running()


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Raise :class:`Interrupted` at the first SIGINT or SIGTERM; exit at a second SIGINT."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def handler(signum, frame):
        if not _sent_again(signum):
            if received and signum == signal.SIGINT:
                _exit_at_once(128 + signum)  # the second Ctrl-C: now
            received.append(signum)
        raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    previous_hook = sys.unraisablehook
    sys.unraisablehook = _raise_again(previous_hook)
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        _forget_sent_again()  # (the block is over: a late re-send would meet SIG_DFL)
        for signum, old in previous.items():
            signal.signal(signum, old)


def worker_signals(driver: int | None = None) -> None:
    """In a worker process: ignore SIGINT; SIGTERM raises :class:`Terminated`; and, on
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

    received: list[int] = []

    def handler(signum, frame):
        if not _sent_again(signum):
            if received:
                _exit_at_once(128 + signum)  # a second SIGTERM ends it outright
            received.append(signum)
            # The exception may land where a pool's worker loop swallows it (while it
            # sends a result back); the process then ends anyway, after a grace period.
            ender = threading.Timer(TERMINATION_GRACE, _exit_at_once, (128 + signum,))
            ender.daemon = True
            ender.start()
        raise Terminated(128 + signum)

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.unraisablehook = _raise_again(sys.unraisablehook)
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):  # (a libc without prctl: no death signal)
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
            if os.getppid() != parent:  # the parent died before the request took effect
                os.kill(os.getpid(), signal.SIGTERM)  # (still the default: it ends here)
    # Last: a SIGTERM before this ends the process as SIGTERM does; one after it raises
    # Terminated outside the pool's initializer (which would log it as a traceback).
    signal.signal(signal.SIGTERM, handler)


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
    _exit_at_once(128 + signal.SIGTERM)  # the driver is gone: so is its work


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


def _exit_at_once(code: int) -> None:
    """End the process now, without Python's unwinding; first remove the temporary files
    of the atomic writes it was in the middle of (which that unwinding would have)."""
    remove_unfinished()
    os._exit(code)


def exit_now(code: int) -> None:
    """Flush and leave the process at once, skipping interpreter shutdown (whose joins of
    the executors' threads could wait on workers that were just terminated)."""
    for stream in (sys.stdout, sys.stderr):
        with suppress(OSError, ValueError):
            stream.flush()
    os._exit(code)
