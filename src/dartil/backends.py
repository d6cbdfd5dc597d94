"""Where rollouts run: in this process, in local worker processes, or on a Ray cluster.

One interface, three backends, identical results. :func:`dartil.train` asks its backend
for a batch of episodes, given their seeds (:func:`dartil.rollout.episode_seeds`), the
behaviour and the current learner. A backend splits the episodes into a few contiguous
chunks (one per worker), each worker rolls its chunk out in lockstep with the env pool
and supervisor it built once at start-up, and the chunks are merged back into the order
one lockstep batch gives (:func:`dartil.rollout.merge`). Since every episode depends only
on its own seed, the backend and the number of workers never change a result.

* ``serial``: no extra services; the default.
* ``processes``: a local pool of ``workers`` processes. The learner is pickled once per
  call and sent with each worker's chunk. A worker that dies (killed, out of memory) is
  replaced and its chunk re-run; results are unchanged.
* ``ray``: Ray actors (``pip install 'dartil[ray]'``). ``address=None`` starts a local Ray
  with ``workers`` CPUs; ``"auto"`` or ``"ray://host:port"`` joins a running cluster. The
  learner goes into the object store once per call (``ray.put``); all chunks are fetched
  with one ``ray.get``. Actors that die are restarted by Ray and their tasks retried; if
  the cluster itself is gone, a :class:`CollectionError` says so and the experiment can
  be resumed with ``dartil reproduce ... --resume``.

What scales is collection: rollouts are independent. Fitting the learner stays in the
driver process, once per iteration.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.methods import Behaviour
from dartil.rollout import RolloutBatch, collect, merge

__all__ = [
    "BACKENDS",
    "Backend",
    "CollectionError",
    "ProcessBackend",
    "RayBackend",
    "SerialBackend",
    "make_backend",
]


class CollectionError(RuntimeError):
    """Rollouts could not be collected (the workers or the cluster are gone)."""


class _Worker:
    """What each worker keeps between calls: its envs and its supervisor."""

    def __init__(self, factory: Callable[[], gym.Env], supervisor: Any) -> None:
        self.factory = factory
        self.supervisor = supervisor
        self.envs: list[gym.Env] = []

    def collect(
        self,
        seeds: Sequence[np.random.SeedSequence],
        behaviour: Behaviour,
        learner: Any | None,
        record: bool,
        horizon: int,
        action_space: gym.Space | int,
        episode_ids: np.ndarray,
    ) -> RolloutBatch:
        while len(self.envs) < len(seeds):
            self.envs.append(self.factory())
        return collect(
            self.envs,
            seeds,
            self.supervisor,
            learner,
            behaviour,
            horizon=horizon,
            action_space=action_space,
            record=record,
            episode_ids=episode_ids,
        )

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _chunks(count: int, parts: int) -> list[np.ndarray]:
    """Deal episodes ``0 .. count - 1`` round-robin into at most ``parts`` chunks.

    Dealing (not cutting into contiguous runs) spreads long and short episodes evenly, so
    the workers finish together.
    """
    parts = max(1, min(parts, count))
    return [np.arange(k, count, parts) for k in range(parts)]


def _same(first: tuple, second: tuple) -> bool:
    """Whether two (env factory, supervisor) pairs are the same, seeing through wrappers."""

    def key(item):
        return getattr(item, "function", item)  # a plain function wrapped as a supervisor

    return all(key(a) is key(b) or key(a) == key(b) for a, b in zip(first, second, strict=True))


def _check_workers(workers: int | None) -> int | None:
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return workers


class Backend(ABC):
    """Runs batches of episodes; start it with the env factory and supervisor first."""

    name = "backend"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = _check_workers(workers) or 1
        self.started_with: tuple[Callable[[], gym.Env], Any] | None = None

    def start(self, factory: Callable[[], gym.Env], supervisor: Any) -> None:
        """Build the workers (each makes its envs and keeps the supervisor).

        A started backend serves further :func:`dartil.train` calls with the same env
        factory and supervisor; it refuses others (start a new backend for those).
        """
        if self.started_with is not None:
            if _same(self.started_with, (factory, supervisor)):
                return
            raise ValueError(
                f"this {self.name} backend was started with another env factory or "
                "supervisor; start a new backend for this one"
            )
        self._start(factory, supervisor)
        self.started_with = (factory, supervisor)

    @abstractmethod
    def _start(self, factory: Callable[[], gym.Env], supervisor: Any) -> None:
        """Build the workers."""

    @abstractmethod
    def _run(self, learner, behaviour, record, horizon, action_space, chunks) -> list[RolloutBatch]:
        """Roll out ``chunks`` = [(seeds, episode ids)], one result per chunk."""

    def rollouts(
        self,
        seeds: Sequence[np.random.SeedSequence],
        behaviour: Behaviour,
        learner: Any | None,
        *,
        record: bool,
        horizon: int,
        action_space: gym.Space | int,
    ) -> RolloutBatch:
        """The episodes of ``seeds``, merged in lockstep order whatever the split."""
        chunks = [([seeds[i] for i in ids], ids) for ids in _chunks(len(seeds), self.workers)]
        results = self._run(learner, behaviour, record, horizon, action_space, chunks)
        merged = None
        try:
            merged = merge(results, [ids for _, ids in chunks])
            if any(batch is merged for batch in results) and self._borrows():
                merged.observations = np.array(merged.observations)  # own what it keeps
            return merged
        finally:
            for batch in results:
                if batch is not merged:
                    batch.observations = None  # drop views into shared memory first
            self._release()

    def _borrows(self) -> bool:
        """Whether the last call's results point into memory that :meth:`_release` frees."""
        return False

    def _release(self) -> None:  # noqa: B027 - only the processes backend holds blocks
        """Free what the last call's results borrowed."""

    def close(self) -> None:  # noqa: B027 - a no-op for backends without resources
        """Release the workers."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SerialBackend(Backend):
    """Everything in this process (one chunk, so one lockstep batch)."""

    name = "serial"

    def __init__(self, workers: int | None = None) -> None:
        super().__init__(1)

    def _start(self, factory, supervisor) -> None:
        self._worker = _Worker(factory, supervisor)

    def _run(self, learner, behaviour, record, horizon, action_space, chunks):
        return [
            self._worker.collect(seeds, behaviour, learner, record, horizon, action_space, ids)
            for seeds, ids in chunks
        ]

    def close(self) -> None:
        if hasattr(self, "_worker"):
            self._worker.close()


# -- local processes ------------------------------------------------------------------------
_PROCESS_WORKER: _Worker | None = None


_PROCESS_START_ERROR: BaseException | None = None


def _process_init(payload: bytes) -> None:
    global _PROCESS_WORKER, _PROCESS_START_ERROR
    try:
        # Unpickled here, not by the pool, so that a failure is reported, not fatal.
        _PROCESS_WORKER = _Worker(*pickle.loads(payload))
    except BaseException as error:  # reported by the first task, not as a dying pool
        _PROCESS_START_ERROR = error


_SHARED_MINIMUM = 1 << 20  # observation arrays from 1 MiB up travel through shared memory
_ATTACHED: dict[str, shared_memory.SharedMemory] = {}  # a worker's view of the driver's slots


def _attach(name: str) -> shared_memory.SharedMemory:
    """Attach to a block the driver owns (and will unlink), once per process.

    The forkserver's workers share the driver's resource tracker, which already holds
    the block: attaching adds nothing there, and the driver's unlink removes it.
    """
    if name not in _ATTACHED:
        while len(_ATTACHED) >= 4:  # slots the driver has since replaced: let them go
            _ATTACHED.pop(next(iter(_ATTACHED))).close()
        _ATTACHED[name] = shared_memory.SharedMemory(name=name)
    return _ATTACHED[name]


@dataclass(frozen=True)
class _SharedArray:
    """A numpy array a worker left in shared memory: in the driver's slot, or a new block."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    in_slot: bool

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * np.dtype(self.dtype).itemsize


def _share(array: np.ndarray, slot: tuple[str, int] | None) -> _SharedArray:
    """Copy ``array`` into the driver's slot if it fits, else into a new block."""
    if slot is not None and array.nbytes <= slot[1]:
        block, in_slot = _attach(slot[0]), True
    else:
        block = shared_memory.SharedMemory(create=True, size=max(array.nbytes, 1))
        resource_tracker.unregister(block._name, "shared_memory")  # the driver unlinks it
        in_slot = False
    np.ndarray(array.shape, array.dtype, buffer=block.buf)[...] = array
    shared = _SharedArray(block.name, array.shape, array.dtype.str, in_slot)
    if not in_slot:
        block.close()
    return shared


def _process_collect(*args, slot: tuple[str, int] | None = None) -> RolloutBatch:
    if _PROCESS_START_ERROR is not None:
        raise CollectionError(
            f"a worker process could not start: {type(_PROCESS_START_ERROR).__name__}: "
            f"{_PROCESS_START_ERROR}"
        ) from _PROCESS_START_ERROR
    batch = _PROCESS_WORKER.collect(*args)
    # Frames are most of a batch: one memcpy into shared memory (the driver's slot, its
    # pages already mapped after the first call) instead of a pickle through the pipe.
    if batch.observations is not None and batch.observations.nbytes >= _SHARED_MINIMUM:
        batch.observations = _share(batch.observations, slot)
    return batch


def _process_pid(_: object = None) -> int:
    return os.getpid()


class ProcessBackend(Backend):
    """A local pool of ``workers`` processes, each with its own envs and supervisor.

    Args:
        workers: processes (default: the machine's CPU count).
        max_restarts: how many times a pool whose worker died is rebuilt per call.
    """

    name = "processes"

    def __init__(self, workers: int | None = None, max_restarts: int = 3) -> None:
        super().__init__(_check_workers(workers) or os.cpu_count() or 1)
        self.max_restarts = max_restarts
        self._pool: ProcessPoolExecutor | None = None
        # Per chunk, a block the workers write frames into, reused across calls.
        self._slots: dict[int, shared_memory.SharedMemory] = {}
        self._blocks: list[shared_memory.SharedMemory] = []  # one call's overflow blocks
        self._borrowed = False

    def _receive(self, chunk: int, batch: RolloutBatch) -> RolloutBatch:
        shared = batch.observations
        if isinstance(shared, _SharedArray):
            if shared.in_slot:
                block = self._slots[chunk]
            else:
                block = shared_memory.SharedMemory(name=shared.name)
                self._blocks.append(block)  # freed after the merge
            batch.observations = np.ndarray(shared.shape, np.dtype(shared.dtype), block.buf)
            self._borrowed = True
            if not shared.in_slot:  # grow the slot for the next call, with headroom
                self._grow(chunk, shared.nbytes * 5 // 4)
        return batch

    def _grow(self, chunk: int, size: int) -> None:
        old = self._slots.pop(chunk, None)
        if old is not None:
            self._blocks.append(old)  # a view may still point into it: freed after merge
        self._slots[chunk] = shared_memory.SharedMemory(create=True, size=size)

    def _borrows(self) -> bool:
        return self._borrowed

    def _release(self) -> None:
        for block in self._blocks:
            block.close()
            block.unlink()
        self._blocks = []
        self._borrowed = False

    def _start(self, factory, supervisor) -> None:
        try:
            self._payload = pickle.dumps((factory, supervisor))
        except Exception as error:
            raise TypeError(
                "backend='processes' sends the env factory and the supervisor to its workers, "
                f"so both must be picklable ({type(error).__name__}: {error}); use a "
                "module-level function or functools.partial instead of a lambda or closure"
            ) from None
        self._open()

    def _open(self) -> None:
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            # Not fork: a forked child of a process whose PyTorch (OpenMP) threads are
            # running can deadlock. The forkserver forks from a clean interpreter.
            mp_context=multiprocessing.get_context("forkserver"),
            initializer=_process_init,
            initargs=(self._payload,),
        )

    def worker_pids(self) -> list[int]:
        """The pids of the pool's live worker processes (started on first use)."""
        if not self._pool._processes:
            list(self._pool.map(_process_pid, range(self.workers)))
        return sorted(self._pool._processes)

    def _run(self, learner, behaviour, record, horizon, action_space, chunks):
        results: dict[int, RolloutBatch] = {}
        for _ in range(self.max_restarts + 1):
            futures = {
                i: self._pool.submit(
                    _process_collect,
                    seeds,
                    behaviour,
                    learner,
                    record,
                    horizon,
                    action_space,
                    ids,
                    slot=(self._slots[i].name, self._slots[i].size) if i in self._slots else None,
                )
                for i, (seeds, ids) in enumerate(chunks)
                if i not in results
            }
            broken, error = False, None
            for i, future in futures.items():  # every future, so that no block is left
                try:
                    results[i] = self._receive(i, future.result())
                except BrokenProcessPool:
                    broken = True  # a worker died: keep what finished, re-run the rest
                except Exception as raised:  # e.g. a RolloutError: raised after the others
                    error = error or raised
            if error is not None:
                self._release()
                raise error
            if not broken:
                return [results[i] for i in range(len(chunks))]
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._open()
        raise CollectionError(
            f"worker processes kept dying: {self.max_restarts} pools were rebuilt and "
            f"{len(chunks) - len(results)} chunk(s) still did not finish"
        )

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._blocks += self._slots.values()
        self._slots = {}
        self._release()


# -- Ray ------------------------------------------------------------------------------------
#: Whether the Ray this process runs is a local one that dartil started (it is kept for
#: the next run, which saves seconds per run, and replaced if a later run names a cluster).
_LOCAL_RAY = False


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError("backend='ray' needs Ray: pip install 'dartil[ray]'") from None
    return ray


class RayBackend(Backend):
    """Ray actors, one per worker, each with its own envs and supervisor.

    Args:
        workers: actors (default: the cluster's CPU count).
        address: None starts a local Ray; ``"auto"`` or ``"ray://host:port"`` joins one.
        max_restarts: how often Ray restarts a dead actor (its tasks are retried).
    """

    name = "ray"

    def __init__(
        self, workers: int | None = None, address: str | None = None, max_restarts: int = 3
    ) -> None:
        super().__init__(workers)
        self._requested_workers = workers
        self.address = address
        self.max_restarts = max_restarts
        self._actors: list[Any] = []
        self._init_refs: tuple = ()

    def _start(self, factory, supervisor) -> None:
        ray = _ray()
        global _LOCAL_RAY
        if ray.is_initialized() and self.address is not None:
            if not _LOCAL_RAY:
                raise ValueError(
                    f"Ray is already running in this process, so address={self.address!r} "
                    "cannot be joined; call ray.shutdown() first, or pass address=None to use it"
                )
            ray.shutdown()  # a local Ray an earlier dartil run started: join the cluster
        if not ray.is_initialized():
            _LOCAL_RAY = self.address is None
            options = {"include_dashboard": False, "log_to_driver": False}
            if self.address is None and self._requested_workers:
                options["num_cpus"] = self._requested_workers
            try:
                ray.init(address=self.address, **options)
            except Exception as error:
                raise ConnectionError(
                    f"could not reach a Ray cluster at address={self.address!r} "
                    f"({type(error).__name__}: {error}); start one with `ray start --head`, "
                    "or pass address=None for a local Ray"
                ) from error
        cpus = float(ray.cluster_resources().get("CPU", 1))
        if self._requested_workers is None:
            self.workers = max(1, int(cpus))
        # More actors than the cluster's CPUs would wait forever for a CPU each: share them.
        per_actor = min(1.0, cpus / self.workers)
        actor = ray.remote(num_cpus=per_actor, max_restarts=self.max_restarts, max_task_retries=-1)(
            _Worker
        )
        # Held for the backend's life: a restarted actor is built again from them (Ray
        # cannot restart an actor whose constructor arguments have left the object store).
        self._init_refs = (ray.put(factory), ray.put(supervisor))
        self._actors = [actor.remote(*self._init_refs) for _ in range(self.workers)]

    def worker_pids(self) -> list[int]:
        ray = _ray()
        return ray.get([a.pid.remote() for a in self._actors])

    def _run(self, learner, behaviour, record, horizon, action_space, chunks):
        ray = _ray()
        lost = (
            "the Ray cluster lost the rollout workers ({}); finished work is kept: resume the "
            "experiment (dartil reproduce ... --resume) once the cluster is back"
        )
        if not ray.is_initialized():
            raise CollectionError(lost.format("Ray is no longer running in this process"))
        try:
            learner_ref = ray.put(learner)  # once per call, shared by every chunk
            refs = [
                actor.collect.remote(
                    seeds, behaviour, learner_ref, record, horizon, action_space, ids
                )
                for actor, (seeds, ids) in zip(self._actors, chunks, strict=False)
            ]
            return ray.get(refs)  # one get for all chunks
        except ray.exceptions.RayTaskError as error:
            raise error.as_instanceof_cause() from None  # e.g. a RolloutError from a worker
        except Exception as error:  # dead actors, a lost head node, a failed submission
            raise CollectionError(lost.format(f"{type(error).__name__}: {error}")) from error

    def close(self) -> None:
        ray = _ray()
        if ray.is_initialized():  # (a lost cluster has nothing left to release)
            for actor in self._actors:
                ray.kill(actor)
        self._actors, self._init_refs = [], ()


#: The backends, by the name ``dartil.train(backend=...)`` and ``--backend`` take.
BACKENDS = {"serial": SerialBackend, "processes": ProcessBackend, "ray": RayBackend}


def make_backend(
    backend: str | Backend = "serial", workers: int | None = None, address: str | None = None
) -> Backend:
    """A backend from its name (or the instance itself)."""
    if isinstance(backend, Backend):
        return backend
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError(f"address applies to backend='ray' only, got backend={backend!r}")
    if backend == "ray":
        return RayBackend(workers, address)
    return BACKENDS[backend](workers)
