"""The ``processes`` backend: a local pool of worker processes (forkserver)."""

from __future__ import annotations

import contextlib
import os
import pickle
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import cloudpickle
import numpy as np

from dartil.backends.base import Backend, CollectionError, Worker
from dartil.backends.shared import Delivery, Transport, send
from dartil.files import FileLock, lock_is_free, locks_work
from dartil.freed_memory import keep_freed_memory
from dartil.interrupts import (
    Terminated,
    terminate_pool,
    worker_pool,
    worker_signals,
    worker_task,
)
from dartil.rollout import RolloutBatch, RolloutRequest, merge
from dartil.validation import optional_count

__all__ = ["ProcessBackend", "learner_directory"]

#: The driver's directory of its pickled learners: ``<tmp>/dartil-learner-<random>``
#: (:func:`tempfile.mkdtemp`'s name).
LEARNER_PREFIX = "dartil-learner-"

#: A directory without a lock (from dartil before 2026-12-18) counts as abandoned after
#: this many seconds unchanged; one whose lock file nobody holds, after a minute.
_UNLOCKED_AGE, _LOCKED_AGE = 86_400.0, 60.0


def learner_directory() -> tuple[str, FileLock]:
    """A new directory for the driver's pickled learners, held by a lock in it while the
    backend runs (removed by its ``close``, ``abort`` or an error). A driver that was
    killed (SIGKILL, a crash) cannot remove its directory, and a CNN's file is 100 MB: so
    a new one first removes this user's abandoned ones (:func:`_remove_abandoned`)."""
    _remove_abandoned(Path(tempfile.gettempdir()))
    directory = tempfile.mkdtemp(prefix=LEARNER_PREFIX)
    lock = FileLock(Path(directory) / "lock")
    try:
        if not lock.acquire():  # (a fresh directory: nobody else can hold it)
            raise RuntimeError(f"could not lock the new learner directory {directory}")
    except BaseException:
        shutil.rmtree(directory, ignore_errors=True)
        raise
    return directory, lock


def _remove_abandoned(tmp: Path) -> None:
    """Remove the learner directories under ``tmp`` whose driver has ended: its lock file
    is held by nobody (the kernel let go when the process ended) and a minute old, or
    (older dartil) it has none and has not changed for a day. Only this user's; none
    where file locks do not work (Windows: a lock cannot tell a live driver there)."""
    if not locks_work():
        return
    now = time.time()
    for directory in tmp.glob(f"{LEARNER_PREFIX}*"):
        with contextlib.suppress(OSError):  # (gone meanwhile, or not ours to read)
            if not directory.is_dir() or directory.stat().st_uid != os.getuid():
                continue
            lock = directory / "lock"
            if lock.exists():
                abandoned = now - lock.stat().st_mtime > _LOCKED_AGE and lock_is_free(lock)
            else:
                abandoned = now - directory.stat().st_mtime > _UNLOCKED_AGE
            if abandoned:
                shutil.rmtree(directory, ignore_errors=True)


# -- in each worker process ------------------------------------------------------------------
_PROCESS_WORKER: Worker | None = None
_PROCESS_START_ERROR: BaseException | None = None


def _process_init(payload: bytes, driver: int | None = None) -> None:
    global _PROCESS_WORKER, _PROCESS_START_ERROR
    worker_signals(driver)
    try:
        # Each call's frames (62 MB for 20 driving episodes) in reused memory, not
        # faulted in afresh: 11,000 page faults and 8% of a call's time (dartil.freed_memory).
        keep_freed_memory()
        # Unpickled here, not by the pool, so that a failure is reported, not fatal.
        _PROCESS_WORKER = Worker(*pickle.loads(payload))
    except Terminated:
        raise  # the driver is stopping the pool: interrupts._initialize ends it quietly
    except BaseException as error:  # reported by the first task, not as a dying pool
        _PROCESS_START_ERROR = error


_LEARNER: tuple[int, object] | None = None  # (token, learner): the last one loaded


def _load_learner(shared: tuple[int, str] | None):
    """The learner the driver left in file ``shared`` = (token, path), loaded once a token."""
    global _LEARNER
    if shared is None:
        return None
    token, path = shared
    if _LEARNER is None or _LEARNER[0] != token:
        with open(path, "rb") as file:
            _LEARNER = (token, pickle.load(file))
    return _LEARNER[1]


@worker_task
def _process_collect(
    request: RolloutRequest, learner: tuple[int, str] | None, delivery: Delivery
) -> RolloutBatch:
    if _PROCESS_START_ERROR is not None:
        raise CollectionError(
            f"a worker process could not start: {type(_PROCESS_START_ERROR).__name__}: "
            f"{_PROCESS_START_ERROR}"
        ) from _PROCESS_START_ERROR
    # One memcpy into shared memory (the driver's slot, its pages already mapped after
    # the first call) instead of a pickle of the frames through the pipe.
    return send(_PROCESS_WORKER.collect(request, _load_learner(learner)), delivery)


@worker_task
def _process_pid(_: object = None) -> int:
    return os.getpid()


# -- in the driver ----------------------------------------------------------------------------
@contextlib.contextmanager
def _main_not_imported():
    """Start worker processes without them importing the driver's ``__main__``.

    multiprocessing's forkserver (and spawn) re-imports the main script or module in each
    new process, so that pickles by reference find its functions; a script without an
    ``if __name__ == "__main__":`` guard would then run again in every worker. The
    payload travels by value (cloudpickle), so the workers need nothing from it: while
    they start, ``__main__`` shows neither a file nor a module spec (as an interactive
    session's does), and is restored at once after.
    """
    main = sys.modules.get("__main__")
    hidden = {
        name: main.__dict__.pop(name) for name in ("__file__",) if main and name in main.__dict__
    }
    spec = getattr(main, "__spec__", None)
    if main is not None:
        main.__spec__ = None
    try:
        yield
    finally:
        if main is not None:
            main.__dict__.update(hidden)
            main.__spec__ = spec


class ProcessBackend(Backend):
    """A local pool of ``workers`` processes, each with its own envs and supervisor.

    The learner is pickled once per fitted learner (a new learner object), to a file each
    worker loads once, rather than with every chunk of every call: a DART iteration asks
    the same learner for its evaluation, its estimate and the next batch. (So a learner
    changed in place between calls must be passed as a new object.) A worker that dies
    (killed, out of memory) is replaced and its chunk re-run; results are unchanged.

    Args:
        workers: processes (default: the machine's CPU count).
        max_restarts: how many times a pool whose worker died is rebuilt per call.
    """

    name = "processes"

    def __init__(self, workers: int | None = None, max_restarts: int = 3) -> None:
        super().__init__(optional_count("workers", workers) or os.cpu_count() or 1)
        self.max_restarts = max_restarts
        self._pool: ProcessPoolExecutor | None = None
        self._transport = Transport()
        self._served = 0  # chunks the workers have returned, over the backend's life
        self._learner: tuple[object, tuple[int, str]] | None = None  # (learner, its file)
        self._learner_dir: str | None = None
        self._learner_lock: FileLock | None = None

    def _start(self, factory, supervisor) -> None:
        # The merge of each call's frames reuses memory rather than faulting in 50 MB.
        keep_freed_memory()
        try:
            # cloudpickle: lambdas, closures and what a script, a notebook or `python -c`
            # defines in __main__ travel by value (the workers never import __main__).
            self._payload = cloudpickle.dumps((factory, supervisor))
        except Exception as error:
            raise TypeError(
                "backend='processes' sends the env factory and the supervisor to its workers, "
                f"so both must be picklable by cloudpickle ({type(error).__name__}: {error})"
            ) from None
        self._open()

    def _open(self) -> None:
        self._pool = worker_pool(self.workers, _process_init, (self._payload, os.getpid()))

    def worker_pids(self) -> list[int]:
        """The pids of the pool's live worker processes (started on first use)."""
        if not self._pool._processes:
            with _main_not_imported():
                list(self._pool.map(_process_pid, range(self.workers)))
        return sorted(self._pool._processes)

    def _collect(self, chunks: list[RolloutRequest]) -> RolloutBatch:
        """As :meth:`Backend._collect`; the merged batch owns its frames, and the shared
        memory the chunks were read from is freed before it returns."""
        results = self._run(chunks)
        merged = None
        try:
            merged = merge(results, [chunk.episode_ids for chunk in chunks])
            if self._transport.lent(merged.observations):
                merged.observations = np.array(merged.observations)  # own what it keeps
            return merged
        finally:
            self._transport.release([batch for batch in results if batch is not merged])

    def _run(self, chunks):
        results: dict[int, RolloutBatch] = {}
        for _ in range(self.max_restarts + 1):
            broken, error = self._round(chunks, results)
            if error is not None:
                self._transport.release(list(results.values()))
                raise error
            if not broken:
                return [results[i] for i in range(len(chunks))]
            terminate_pool(self._pool)  # then no worker of this round writes any more
            self._transport.sweep()  # the frames of the chunks whose worker died
            self._open()
        raise CollectionError(
            f"worker processes kept dying: {self.max_restarts} pools were rebuilt and "
            f"{len(chunks) - len(results)} chunk(s) still did not finish"
        )

    def _shared_learner(self, learner) -> tuple[int, str] | None:
        """(token, file) of ``learner``, pickled once per learner object."""
        if learner is None:
            return None
        if self._learner is None or self._learner[0] is not learner:
            if self._learner_dir is None:
                self._learner_dir, self._learner_lock = learner_directory()
            token = 0 if self._learner is None else self._learner[1][0] + 1
            path = os.path.join(self._learner_dir, f"learner-{token}.pkl")
            with open(path, "wb") as file:
                cloudpickle.dump(learner, file, protocol=pickle.HIGHEST_PROTOCOL)
            if self._learner is not None:
                os.unlink(self._learner[1][1])  # workers that loaded it keep it in memory
            self._learner = (learner, (token, path))
        return self._learner[1]

    def _round(self, chunks, results: dict) -> tuple[bool, BaseException | None]:
        """Submit the chunks not in ``results`` and collect them: (pool broken, error)."""
        broken, error, futures = False, None, {}
        shared = self._shared_learner(chunks[0].learner)
        with _main_not_imported():  # workers start here, on the first submit
            try:
                for i, chunk in enumerate(chunks):
                    if i not in results:
                        delivery = self._transport.delivery(i)
                        future = self._pool.submit(
                            _process_collect, chunk.with_learner(None), shared, delivery
                        )
                        futures[i] = (future, delivery)
            except (BrokenProcessPool, OSError):
                broken = True  # the pool could not even start its workers
        for i, (future, delivery) in futures.items():  # every future: no block is left
            try:
                results[i] = self._transport.receive(delivery, future.result())
                self._served += 1
            except BrokenProcessPool:
                broken = True  # a worker died: keep what finished, re-run the rest
            except Exception as raised:  # e.g. a RolloutError: raised after the others
                error = error or raised
        return broken, error

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._release_all()

    def abort(self) -> None:
        """Stop now: terminate and reap the workers, free the shared memory."""
        if self._pool is not None:
            terminate_pool(self._pool)
            self._pool = None
        self._release_all()

    def _release_all(self) -> None:
        self._transport.close()
        if self._learner_dir is not None:
            # The learners' files first (the large part), then the lock, then the rest: a
            # driver killed before the lock went keeps it, free for the next to find.
            for learner in Path(self._learner_dir).glob("learner-*.pkl"):
                learner.unlink(missing_ok=True)
            self._learner_lock.release()
            shutil.rmtree(self._learner_dir, ignore_errors=True)
        self._learner_dir, self._learner = None, None
