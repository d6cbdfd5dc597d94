"""Imported first by the forkserver (:data:`dartil.interrupts.FORKSERVER_PRELOAD`).

A worker the forkserver forks reads its process object from the process that asked for
it, and the forkserver reads that process's request. Where that process was stopped while
sending either (a Ctrl-C, which the terminal sends to the whole process group, or the
driver terminating a job), the read fails (the pickle truncated, or nothing at all) and
the reader, which has nobody left to serve, would print a traceback. From this import on
it ends quietly; any other error is printed as before. Imported anywhere else (not the
forkserver's preload), it does nothing.
"""

import pickle
import sys
import traceback
from multiprocessing import forkserver, reduction, spawn


def _importing_for_the_forkserver() -> bool:
    """Whether this import runs inside ``multiprocessing.forkserver.main``."""
    frame = sys._getframe()
    while frame is not None:
        if frame.f_code is forkserver.main.__code__:
            return True
        frame = frame.f_back
    return False


def _cut_off_start(kind, error, trace) -> bool:
    """Whether the error is a start cut off in transit: a worker's process object (in
    ``spawn._main``), or the file descriptors a client process sends the forkserver with
    its request (``reduction.recvfds``: the client is gone, and so is its forkserver)."""
    if trace is None:
        return False
    innermost = traceback.extract_tb(trace)[-1]
    if innermost.name == "_main" and innermost.filename == spawn.__file__:
        return issubclass(kind, EOFError | pickle.UnpicklingError)
    if innermost.name == "recvfds" and innermost.filename == reduction.__file__:
        return issubclass(kind, EOFError | RuntimeError | OSError)
    return False


def _quiet_about_cut_off_starts(kind, error, trace) -> None:
    if not _cut_off_start(kind, error, trace):
        sys.__excepthook__(kind, error, trace)


if _importing_for_the_forkserver():
    sys.excepthook = _quiet_about_cut_off_starts
