"""The backend interface, what every worker keeps, and the serial backend."""

from __future__ import annotations

import math
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from dartil.rollout import RolloutBatch, RolloutRequest, collect, merge
from dartil.validation import count, optional_count

__all__ = ["Backend", "CollectionError", "Pace", "SerialBackend"]


class CollectionError(RuntimeError):
    """Rollouts could not be collected (the workers or the cluster are gone)."""


class Worker:
    """What each worker keeps between calls: its envs and its supervisor."""

    def __init__(self, factory: Callable[[], gym.Env], supervisor: Any) -> None:
        self.factory = factory
        self.supervisor = supervisor
        self.envs: list[gym.Env] = []

    def collect(self, request: RolloutRequest, learner: Any = None) -> RolloutBatch:
        """Roll ``request`` out; ``learner``, when given, replaces the request's (the
        processes and Ray backends send each learner once, apart from the requests)."""
        if learner is not None:
            request = request.with_learner(learner)
        while len(self.envs) < request.n_episodes:
            self.envs.append(self.factory())
        return collect(self.envs, self.supervisor, request)

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _same(first: tuple, second: tuple) -> bool:
    """Whether two (env factory, supervisor) pairs are the same, seeing through wrappers."""

    def key(item):
        return getattr(item, "function", item)  # a plain function wrapped as a supervisor

    return all(key(a) is key(b) or key(a) == key(b) for a, b in zip(first, second, strict=True))


@dataclass
class Pace:
    """How many chunks a backend cuts a request into: its workers take them in turns.

    By default one equal share per worker (``per_worker=1``): the least overhead, and
    right where a call is short (a Grid World batch takes milliseconds, and its batch
    step is fastest on many episodes at once) or its steps are cheap. Where episodes are
    long and their lengths vary (driving episodes end at a crash, from 7 to 100 steps),
    equal shares finish unequally: the worker with the long episodes is still running
    while the other waits. With ``per_worker`` above 1 a request is cut into chunks of
    about :attr:`chunk_seconds` of work each, by the seconds per episode the previous
    call measured, and at most ``per_worker`` chunks per worker; a free worker takes the
    next chunk (the first two calls deal one share each: the first's time holds the
    workers' start-up, so it is not measured). Each chunk runs its own lockstep loop,
    whose per-step work does not shrink with fewer episodes, so chunks pay where a step
    is costly (rendered images) and cost where it is cheap. Measured on 2 workers
    (``benchmarks/bench_backends.py``, the README): driving with 300 x 300 images on
    ``processes`` 1.35-1.67x with ``per_worker=4`` against 1.40-1.62x (4% slower to 9%
    faster), on Ray 2-5% slower; LunarLander 9% slower. The split never shows in the
    result (:func:`dartil.rollout.merge`).
    """

    chunk_seconds: float = 0.1
    per_worker: int = 1
    seconds_per_episode: float | None = None  # one worker's, measured on the last call
    calls: int = 0  # observed so far; the first, which starts the workers, is not used

    def __post_init__(self) -> None:
        count("per_worker", self.per_worker)
        if not self.chunk_seconds > 0:
            raise ValueError(f"chunk_seconds must be positive, got {self.chunk_seconds!r}")

    def parts(self, n_episodes: int, workers: int) -> int:
        if workers == 1 or self.per_worker == 1 or self.seconds_per_episode is None:
            return workers
        wanted = math.ceil(n_episodes * self.seconds_per_episode / self.chunk_seconds)
        return max(workers, min(wanted, workers * self.per_worker, n_episodes))

    def observe(self, n_episodes: int, parallel: int, seconds: float) -> None:
        """A call of ``n_episodes`` took ``seconds`` on ``parallel`` workers at once."""
        self.calls += 1
        if self.calls > 1:  # (the first call's time holds the workers' start-up)
            self.seconds_per_episode = seconds * parallel / max(n_episodes, 1)


class Backend(ABC):
    """Runs batches of episodes; start it with the env factory and supervisor first."""

    name = "backend"
    #: Whether a started backend may serve later runs (:class:`dartil.backends.BackendReuse`).
    outlives_runs = True

    def __init__(self, workers: int | None = None) -> None:
        self.workers = optional_count("workers", workers) or 1
        self.pace = Pace()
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
    def _run(self, chunks: list[RolloutRequest]) -> list[RolloutBatch]:
        """Roll out each chunk of a request, one result per chunk."""

    def rollouts(self, request: RolloutRequest) -> RolloutBatch:
        """The episodes of ``request``, merged in lockstep order whatever the split."""
        chunks = request.split(self.pace.parts(request.n_episodes, self.workers))
        start = time.perf_counter()
        batch = self._collect(chunks)
        parallel = min(self.workers, len(chunks))
        self.pace.observe(request.n_episodes, parallel, time.perf_counter() - start)
        return batch

    def _collect(self, chunks: list[RolloutRequest]) -> RolloutBatch:
        """Roll the chunks out and merge them."""
        return merge(self._run(chunks), [chunk.episode_ids for chunk in chunks])

    def close(self) -> None:  # noqa: B027 - a no-op for backends without resources
        """Release the workers."""

    def abort(self) -> None:
        """Release the workers at once, after an error or an interrupt (default: close)."""
        self.close()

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
        self._worker = Worker(factory, supervisor)

    def _run(self, chunks):
        return [self._worker.collect(chunk) for chunk in chunks]

    def close(self) -> None:
        if hasattr(self, "_worker"):
            self._worker.close()
