"""The ``ray`` backend: Ray actors, on this machine or a cluster (``dartil[ray]``)."""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

from dartil.backends.base import Backend, CollectionError, Worker
from dartil.freed_memory import keep_freed_memory

__all__ = ["RayBackend"]


class _RayWorker(Worker):
    """A worker that fetches each learner from the object store once, not once a call."""

    def __init__(self, factory, supervisor) -> None:
        keep_freed_memory()  # (each call's frames in reused memory, as a process worker's)
        super().__init__(factory, supervisor)
        self._learner: tuple[str, Any] | None = None  # (object id, learner)

    def collect_shared(self, request, boxed):
        learner = None
        if boxed is not None:
            (ref,) = boxed
            if self._learner is None or self._learner[0] != ref.hex():
                self._learner = (ref.hex(), _ray().get(ref))
            learner = self._learner[1]
        return self.collect(request, learner)


#: The Ray this process runs, where dartil started it: (``"local"`` or the address of the
#: cluster it joined, the connection's job id); None where Ray is not dartil's or not
#: running. It is kept for the next run with the same address (a reproduce runs every
#: cell on it, and a start costs seconds), and replaced for another. The job id tells a
#: Ray the user started since (``ray.shutdown()``, then their own ``ray.init``) from it.
_STARTED: tuple[str, str] | None = None


def _ours(ray) -> str | None:
    """What dartil started the Ray running now for (``"local"``, an address), or None
    where it did not start it."""
    if _STARTED is None or not ray.is_initialized():
        return None
    wanted, job = _STARTED
    return wanted if ray.get_runtime_context().get_job_id() == job else None


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError("backend='ray' needs Ray: pip install 'dartil[ray]'") from None
    return ray


def _reachable(address: str | None, timeout: float = 5.0) -> None:
    """For a Ray Client address (``ray://host:port``), whether anything listens there:
    an OSError at once, rather than after the client's 30 s of retries."""
    if not address or not address.startswith("ray://"):
        return
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(address)
    port = parts.port if parts.port is not None else 10001  # Ray Client's default
    with socket.create_connection((parts.hostname or "localhost", port), timeout=timeout):
        pass


def _described(address: str | None) -> str:
    """The address Ray was asked to reach, and where it came from: the argument, or for
    ``"auto"`` the RAY_ADDRESS variable or Ray's current-cluster file."""
    if address is None:
        return "address=None (a new local Ray)"
    if address != "auto":
        return f"address={address!r} (the argument)"
    if os.environ.get("RAY_ADDRESS"):
        return f"address='auto', which is RAY_ADDRESS={os.environ['RAY_ADDRESS']!r}"
    path = _current_cluster_file()
    if path.is_file():
        named = path.read_text(errors="replace").strip()[:100]
        return f"address='auto', which is {named!r} from Ray's current-cluster file {path}"
    return f"address='auto' (no RAY_ADDRESS is set and there is no {path}: no cluster to join)"


def _current_cluster_file() -> Path:
    """Where Ray records the cluster last started on this machine (``ray start``)."""
    root = os.environ.get("RAY_TMPDIR") or tempfile.gettempdir()
    return Path(root) / "ray" / "ray_current_cluster"


class RayBackend(Backend):
    """Ray actors, one per worker, each with its own envs and supervisor.

    Faults. An actor lost mid-call (its process killed, or its node gone: a raylet
    killed, a machine down) loses only the chunks it held: they go to the other actors,
    and since an episode's seed does not depend on where it runs, the result is the one
    a serial run gives. Before each call the actors are topped up to ``workers`` (by
    default the cluster's CPU count, so a node that joined mid-run gets actors), as far
    as the cluster has CPUs free; an actor that cannot be placed is not waited for. Where
    every actor is lost and none can be placed, the call stops with one
    :class:`CollectionError` naming what was lost (``reproduce --resume`` goes on once
    the cluster is back). Dead actors are not restarted by Ray (its restart waits, with
    the tasks, for a CPU a lost node took with it): dartil replaces them.

    Args:
        workers: actors (default: the cluster's CPU count, read again before each call).
        address: None runs on the Ray already running in this process (whoever started
            it), else starts a new local Ray, every time (even with another cluster on
            the machine, a RAY_ADDRESS set, or a stale current-cluster file left by a
            killed one); ``"auto"`` (RAY_ADDRESS, else Ray's current-cluster file),
            ``"host:port"`` or ``"ray://host:port"`` joins one (a Ray dartil started
            for another address is shut down first; one the user started is refused).
        max_restarts: how many rounds of replacement actors one call may start after
            losing its last actor, before it stops (actors that die as they start, say
            on an env that cannot be made there, would otherwise be replaced forever).
    """

    name = "ray"
    #: Not kept across runs: an actor whose node died while no run was using it is
    #: pending a restart that a cluster without free CPUs never gives, and a task sent
    #: to it waits for ever; a fresh backend per run reads the cluster anew and says
    #: at once that it has no CPU (a lost node's test in tests/test_ray_cluster.py).
    outlives_runs = False

    def __init__(
        self, workers: int | None = None, address: str | None = None, max_restarts: int = 3
    ) -> None:
        super().__init__(workers)
        self._requested_workers = workers
        self.address = address
        self.max_restarts = max_restarts
        self._actors: list[Any] = []
        self._actor_class: Any = None
        self._per_actor = 1.0  # the CPUs each actor holds
        self._lost: list[str] = []  # why actors were lost, for the error that ends a call
        self._asked = 0.0  # when the cluster's free CPUs were last read (time.monotonic)
        self._init_refs: tuple = ()
        self._put: tuple[Any, Any] | None = None  # (learner, its object ref)

    def _start(self, factory, supervisor) -> None:
        # The merge of each call's frames reuses memory rather than faulting in 50 MB.
        keep_freed_memory()
        ray = _ray()
        self._join(ray)
        target = self._target(ray)
        cpus = float(ray.cluster_resources().get("CPU", 1))
        # More actors than the cluster's CPUs would wait forever for a CPU each: share them.
        self._per_actor = min(1.0, cpus / target)
        self._actor_class = ray.remote(num_cpus=self._per_actor, max_restarts=0)(_RayWorker)
        # Held for the backend's life: a replacement actor is built from them.
        self._init_refs = (ray.put(factory), ray.put(supervisor))
        self._add_actors(target)

    def _join(self, ray) -> None:
        """Ray in this process: the cluster at ``address``, or a new local Ray."""
        global _STARTED
        wanted = "local" if self.address is None else self.address
        if ray.is_initialized():
            ours = _ours(ray)
            if self.address is None or wanted == ours:
                return  # (address None runs on the Ray running, whoever started it)
            if ours is None:
                raise ValueError(
                    f"Ray is already running in this process, so address={self.address!r} "
                    "cannot be joined; call ray.shutdown() first, or pass address=None to use it"
                )
            ray.shutdown()  # the Ray an earlier dartil run started: join this one instead
        _STARTED = None
        options = {"include_dashboard": False, "log_to_driver": False}
        if self.address is None and self._requested_workers:
            options["num_cpus"] = self._requested_workers
        try:
            _reachable(self.address)
            # None is a fresh local Ray every time: never a cluster that RAY_ADDRESS or
            # a (stale) current-cluster file names; joining one is "auto" or an address.
            ray.init(address=wanted, **options)
            _STARTED = (wanted, ray.get_runtime_context().get_job_id())
        except Exception as error:
            raise ConnectionError(
                f"could not reach a Ray cluster at {_described(self.address)} "
                f"({type(error).__name__}: {error}); start one with `ray start --head`, "
                "or pass address=None for a local Ray"
            ) from error

    def _target(self, ray) -> int:
        """The actors wanted: ``workers``, or the cluster's CPUs now."""
        if self._requested_workers:
            return self._requested_workers
        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def _add_actors(self, count: int, placed_within: float | None = None) -> int:
        """Start ``count`` actors; with ``placed_within``, keep only those Ray placed
        within that many seconds (the cluster's view of free CPUs lags: an actor that
        cannot be placed would hold its chunks for ever). How many were kept."""
        ray = _ray()
        new = [self._actor_class.remote(*self._init_refs) for _ in range(count)]
        if placed_within is not None and new:
            ready = [actor.__ray_ready__.remote() for actor in new]
            done, _ = ray.wait(ready, num_returns=len(ready), timeout=placed_within)
            placed = {ref.hex() for ref in done}
            for actor, ref in zip(new, ready, strict=True):
                if ref.hex() not in placed:
                    _kill(ray, actor)
            new = [a for a, ref in zip(new, ready, strict=True) if ref.hex() in placed]
        self._actors += new
        self.workers = max(1, len(self._actors))
        return len(new)

    def _top_up(self, ray, now: bool = False) -> int:
        """Start actors in place of lost ones (or on a node that joined), as many as the
        cluster has CPUs free for; how many were started. Without ``now``, the cluster is
        asked at most once a second (two queries take milliseconds, a Grid-World batch
        not many more)."""
        if self._requested_workers and len(self._actors) >= self._requested_workers:
            return 0  # (no query of the cluster: the common case, every call)
        if not now and time.monotonic() - self._asked < 1.0:
            return 0
        self._asked = time.monotonic()
        free = float(ray.available_resources().get("CPU", 0.0))
        placeable = int(free / self._per_actor + 1e-9)
        count = max(0, min(self._target(ray) - len(self._actors), placeable))
        return self._add_actors(count, placed_within=_PLACED_WITHIN) if count else 0

    def rollouts(self, request):
        ray = _ray()
        self._lost = []  # (what this call loses: the error that may end it names it)
        if ray.is_initialized() and self._actor_class is not None:
            try:
                self._top_up(ray)
            except Exception as error:  # a lost head node: said by _run's error
                self._lost.append(f"{type(error).__name__}: {error}")
        return super().rollouts(request)

    def worker_pids(self) -> list[int]:
        ray = _ray()
        return ray.get([a.pid.remote() for a in self._actors])

    def _run(self, chunks):
        ray = _ray()
        lost = (
            "the Ray cluster lost the rollout workers ({}); finished work is kept: resume the "
            "experiment (dartil reproduce ... --resume) once the cluster is back"
        )
        if not ray.is_initialized():
            raise CollectionError(lost.format("Ray is no longer running in this process"))
        try:
            # The learner goes into the object store once per call, shared by every chunk.
            learner = chunks[0].learner
            if learner is not None and (self._put is None or self._put[0] is not learner):
                self._put = (learner, ray.put(learner))  # once per learner object
            boxed = None if learner is None else [self._put[1]]  # not resolved by Ray
            return self._deal(ray, [chunk.with_learner(None) for chunk in chunks], boxed)
        except ray.exceptions.RayTaskError as error:  # e.g. a RolloutError from a worker:
            cause = getattr(error, "cause", None)  # itself, whose message is one line (not
            if isinstance(cause, Exception):  # Ray's coloured traceback of the actor)
                raise cause from None
            raise error.as_instanceof_cause() from None
        except CollectionError:
            raise
        except Exception as error:  # a lost head node, a failed submission
            raise CollectionError(lost.format(f"{type(error).__name__}: {error}")) from error

    def _deal(self, ray, chunks: list, boxed) -> list:
        """Each actor takes the next chunk when it is free (:class:`Pace`); the results
        of finished chunks are fetched while the others still run. Where there are more
        chunks than actors, an actor holds one chunk in hand beside the one it runs, so
        that it never waits for the driver's next hand-out (a round trip through Ray's
        scheduler). A lost actor's chunks go back to the queue, for the others."""
        deal = _Deal(ray, self, chunks, boxed)
        if not self._actors:  # (every actor lost in an earlier call, none placed since)
            deal.replace_all()
        deal.hand_out()
        if len(chunks) <= len(self._actors):  # one share each, the usual case: one get
            try:
                values = ray.get(list(deal.running))
            except _lost_errors(ray):
                pass  # (the loop below finds the lost ones and deals them again)
            else:
                for (index, _), value in zip(deal.running.values(), values, strict=True):
                    deal.results[index] = value
                return deal.results
        while deal.running:
            (done,), _ = ray.wait(list(deal.running), num_returns=1)
            index, actor = deal.running.pop(done)
            deal.hand(actor)  # before the fetch, so that the actor is not idle meanwhile
            try:
                deal.results[index] = ray.get(done)
            except _lost_errors(ray) as error:
                deal.lose(index, actor, error)
        return deal.results

    def _lose(self, actor, error: Exception) -> None:
        """``actor`` is gone (its process or its node): no more chunks for it."""
        if actor in self._actors:
            self._actors.remove(actor)
            self.workers = max(1, len(self._actors))
            self._lost.append(_why_lost(error))
            _kill(_ray(), actor)  # (a result lost from a live actor: its CPU is freed)

    def _lost_all(self, rounds: int | None = None) -> CollectionError:
        """The error of a call that lost every actor and could place no other (or whose
        replacements kept dying: ``rounds`` of them)."""
        why = "; ".join(dict.fromkeys(self._lost)) or "no actor could be placed"
        what = (
            "has no CPU free for another"
            if rounds is None
            else f"its replacements died too ({rounds} rounds)"
        )
        return CollectionError(
            f"the Ray cluster lost every rollout worker and {what} ({why[:300]}); finished "
            "work is kept: resume the experiment (dartil reproduce ... --resume) once the "
            "cluster has nodes again"
        )

    def close(self) -> None:
        ray = _ray()
        if ray.is_initialized():  # (a lost cluster has nothing left to release)
            for actor in self._actors:
                _kill(ray, actor)
        self._actors, self._init_refs, self._put = [], (), None


#: How long a replacement actor may take to be placed and built before it is given up.
_PLACED_WITHIN = 30.0

#: After the last actor is lost: how long the cluster's view of free CPUs may take to
#: count the CPUs it freed (a killed actor's), asked every half second.
_GRACE_SECONDS = 5.0


def _kill(ray, actor) -> None:
    """End ``actor`` where it still runs (one whose node is gone has nothing to end)."""
    with contextlib.suppress(Exception):
        ray.kill(actor)


def _lost_errors(ray) -> tuple[type[Exception], ...]:
    """What a chunk's result raises when its actor or its stored result is gone."""
    return (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError)


def _why_lost(error: Exception) -> str:
    """Which actor was lost and why, from Ray's error: ``the actor on 127.0.0.3 (pid
    4242): its node has died``, or the error's first line where it says neither."""
    text = str(error)
    where = re.search(r"^\s*ip: (\S+)", text, re.MULTILINE)
    pid = re.search(r"^\s*pid: (\d+)", text, re.MULTILINE)
    why = re.search(r"The actor (?:is dead|died) because ([^.]*)", text)
    if where and why:
        return f"the actor on {where[1]}{f' (pid {pid[1]})' if pid else ''}: {why[1]}"
    lines = text.strip().splitlines()
    return f"{type(error).__name__}: {lines[0] if lines else ''}"[:200]


class _Deal:
    """One call's chunks, the actors holding them, and the results so far."""

    def __init__(self, ray, backend: RayBackend, chunks: list, boxed) -> None:
        self.ray, self.backend, self.chunks, self.boxed = ray, backend, chunks, boxed
        self.waiting = deque(range(len(chunks)))  # chunk indices, in order
        self.running: dict[Any, tuple[int, Any]] = {}  # object ref -> (chunk, its actor)
        self.results: list = [None] * len(chunks)
        self.rounds = 0  # of replacement actors after losing the last one

    @property
    def in_hand(self) -> int:
        """The chunks an actor holds at once: two where there are more than actors."""
        return 1 if len(self.chunks) <= len(self.backend._actors) else 2

    def hand(self, actor) -> None:
        if self.waiting and actor in self.backend._actors:
            index = self.waiting.popleft()
            self.running[actor.collect_shared.remote(self.chunks[index], self.boxed)] = (
                index,
                actor,
            )

    def hand_out(self) -> None:
        """Fill every actor up to :attr:`in_hand` chunks, a round at a time."""
        in_hand = self.in_hand
        held = Counter(actor for _, actor in self.running.values())
        for _ in range(in_hand):
            for actor in list(self.backend._actors):
                if held[actor] < in_hand:
                    self.hand(actor)
                    held[actor] += 1

    def lose(self, index: int, actor, error: Exception) -> None:
        """The chunk ``index`` is lost with ``actor``: back to the front of the queue,
        for the actors left (or new ones, where the last is gone and CPUs are free)."""
        self.backend._lose(actor, error)
        self.waiting.appendleft(index)
        if not self.backend._actors:
            self.replace_all()
        self.hand_out()

    def replace_all(self) -> None:
        """With no actor left: new ones where CPUs are free (waiting a few seconds for
        the cluster to count the CPUs the lost ones freed), or the call's end."""
        self.rounds += 1
        if self.rounds > self.backend.max_restarts:
            raise self.backend._lost_all(self.rounds - 1)
        deadline = time.monotonic() + _GRACE_SECONDS
        while not self.backend._top_up(self.ray, now=True):
            if time.monotonic() > deadline:
                raise self.backend._lost_all()
            time.sleep(0.5)
