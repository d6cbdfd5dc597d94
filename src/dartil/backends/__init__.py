"""Where rollouts run: in this process, in local worker processes, or on a Ray cluster.

One interface, three backends, identical results. :func:`dartil.train` hands its backend
one :class:`dartil.rollout.RolloutRequest` per batch of episodes (their seeds, the
behaviour, the current learner, the horizon and the action space). A backend splits the
request into a few chunks (one per worker by default, episodes dealt round-robin; with
``chunks_per_worker`` above 1, smaller chunks that free workers take in turns:
:class:`Pace`), each worker rolls its chunk out in lockstep with the env pool and
supervisor it built once at start-up, and the chunks are merged back into the order one
lockstep batch gives (:func:`dartil.rollout.merge`). Since every episode depends only on
its own seed, the backend and the number of workers never change a result.

* ``serial`` (:class:`SerialBackend`): no extra services; the default.
* ``processes`` (:class:`ProcessBackend`): a local pool of ``workers`` processes; frames
  come back through shared memory (:mod:`dartil.backends.shared`). A worker that dies
  (killed, out of memory) is replaced and its chunk re-run; results are unchanged.
* ``ray`` (:class:`RayBackend`): Ray actors (``pip install 'dartil[ray]'``).
  ``address=None`` starts a local Ray with ``workers`` CPUs; ``"auto"`` or
  ``"ray://host:port"`` joins a running cluster. The learner goes into the object store
  once per learner (``ray.put``); each chunk's result is fetched as it finishes. Actors that
  die are restarted by Ray and their tasks retried; if the cluster itself is gone, a
  :class:`CollectionError` says so and the experiment can be resumed with
  ``dartil reproduce ... --resume``.

Where collection runs is one settings object, :class:`BackendConfig` (backend name,
workers, address, chunks per worker), passed whole from the command line to
:func:`make_backend`.

A backend outlives one :func:`dartil.train` call where it is passed in started (it
serves every run with the same env factory and supervisor): :class:`BackendReuse` keeps
one so, while a figure's cells of one environment or a comparison's runs on one setting
go, so that they pay a process pool's start-up once (a Ray backend is made per run).

What scales is collection: rollouts are independent. Fitting the learner stays in the
driver process, once per iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

from dartil.backends.base import Backend, CollectionError, Pace, SerialBackend
from dartil.backends.processes import ProcessBackend
from dartil.backends.ray import RayBackend
from dartil.validation import count, optional_count

__all__ = [
    "BACKENDS",
    "Backend",
    "BackendConfig",
    "BackendReuse",
    "CollectionError",
    "Pace",
    "ProcessBackend",
    "RayBackend",
    "SerialBackend",
    "make_backend",
]

#: The backends, by the name ``BackendConfig``, ``dartil.train(backend=...)`` and
#: ``--backend`` take.
BACKENDS: dict[str, type[Backend]] = {
    "serial": SerialBackend,
    "processes": ProcessBackend,
    "ray": RayBackend,
}


@dataclass(frozen=True)
class BackendConfig:
    """Where collection runs: a backend's name, its workers, and (Ray) the cluster.

    Attributes:
        backend: a key of :data:`BACKENDS`.
        workers: worker processes or Ray actors (None: the CPU count); serial takes
            none (1 at most).
        address: ``backend="ray"`` only: None starts a local Ray, ``"auto"`` or
            ``"ray://host:port"`` joins a cluster.
        chunks_per_worker: at most this many chunks per worker, of about 0.1 s of work
            each, that free workers take in turns (:class:`Pace`); 1 (the default) deals
            one equal share to each worker.
    """

    backend: str = "serial"
    workers: int | None = None
    address: str | None = None
    chunks_per_worker: int = 1

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {self.backend!r}")
        optional_count("workers", self.workers)
        if self.backend == "serial" and self.workers not in (None, 1):
            raise ValueError(
                "workers applies to backend='processes' and 'ray' only (serial runs in this "
                f"process), got workers={self.workers}"
            )
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"address applies to backend='ray' only, got backend={self.backend!r}")
        count("chunks_per_worker", self.chunks_per_worker)
        if self.chunks_per_worker > 1 and self.backend == "serial":
            raise ValueError(
                "chunks_per_worker applies to backend='processes' and 'ray' only (serial runs "
                f"one chunk), got chunks_per_worker={self.chunks_per_worker}"
            )

    def make(self) -> Backend:
        """A new, unstarted backend of these settings."""
        if self.backend == "ray":
            backend = RayBackend(self.workers, self.address)
        else:
            backend = BACKENDS[self.backend](self.workers)
        backend.pace = Pace(per_worker=self.chunks_per_worker)
        return backend


def make_backend(
    backend: str | BackendConfig | Backend = "serial",
    workers: int | None = None,
    address: str | None = None,
) -> Backend:
    """A backend from its settings, its name (with ``workers`` and ``address``), or the
    instance itself."""
    if isinstance(backend, Backend):
        return backend
    if isinstance(backend, BackendConfig):
        return backend.make()
    return BackendConfig(backend, workers, address).make()


class BackendReuse:
    """One backend kept across :func:`dartil.train` calls on one setting, inside a
    ``with`` block: :meth:`backend` gives the runs of a setting (a key: the object that
    holds its env factory and supervisor, by identity) the same backend, which the first run
    starts and the later ones reuse. A new setting closes the last one's first (one
    pool at a time, however many settings), and the block's end closes the last (or,
    on an error or an interrupt, aborts it). A serial backend has nothing to keep, and
    a Ray one is not kept (:attr:`RayBackend.outlives_runs`): each run gets the
    settings and builds its own."""

    def __init__(self, config: BackendConfig | None = None) -> None:
        self.config = config or BackendConfig()
        self._key: object = None
        self._backend: Backend | None = None

    def backend(self, key: object) -> Backend | BackendConfig:
        """What the runs of setting ``key`` run on (:class:`dartil.run_config.RunConfig`'s
        ``backend``)."""
        if self.config.backend == "serial" or not BACKENDS[self.config.backend].outlives_runs:
            return self.config
        if self._backend is None or key is not self._key:
            self._release(error=False)
            self._backend, self._key = self.config.make(), key
        return self._backend

    def _release(self, error: bool) -> None:
        backend, self._backend, self._key = self._backend, None, None
        if backend is not None:
            backend.abort() if error else backend.close()

    def __enter__(self) -> BackendReuse:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        self._release(error=kind is not None)
