"""Frames from worker processes to the driver through shared memory, not a pipe.

Frames are most of a batch. A worker copies its batch's observations (from 1 MiB up) into
shared memory with one memcpy: into the slot the driver keeps for its chunk, reused across
calls and so already mapped, or into a new block when the slot is too small (the driver
then grows the slot for the next call). The driver reads them in place
(:meth:`Transport.receive`), and frees what it borrowed once the batch is merged
(:meth:`Transport.release`).

Nothing is left in ``/dev/shm`` when a worker dies between writing a new block and
returning its batch: the driver names that block in advance (:attr:`Delivery.spare`), so
it can unlink it after the round (:meth:`Transport.sweep`); and the block stays registered
with the resource tracker the forkserver's workers share with the driver, which unlinks
whatever is left when the driver ends, however it ends.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from dartil.rollout import RolloutBatch

__all__ = [
    "SHARED_MINIMUM",
    "Delivery",
    "SharedArray",
    "Transport",
    "forget_stale",
    "send",
    "share",
]

#: Observation arrays from this many bytes up travel through shared memory.
SHARED_MINIMUM = 1 << 20

#: A worker's view of the driver's slots: chunk index -> the slot block it last attached.
_ATTACHED: dict[int, shared_memory.SharedMemory] = {}


def _attach(chunk: int, name: str) -> shared_memory.SharedMemory:
    """Attach to chunk's slot, a block the driver owns (and will unlink), once per block.

    A worker may be handed any chunk, so it keeps one view per chunk index: a view it
    dropped would fault every page of the slot in again at its next write (each page
    costs microseconds on a virtual machine). When the driver replaces a chunk's slot
    (grown), the view of the old one is closed. The forkserver's workers share the
    driver's resource tracker, which already holds the block: attaching adds nothing
    there, and the driver's unlink removes it.
    """
    held = _ATTACHED.get(chunk)
    if held is None or held.name != name:
        if held is not None:
            held.close()  # the driver has replaced this slot
        _ATTACHED[chunk] = held = shared_memory.SharedMemory(name=name)
    return held


def forget_stale(live: frozenset[str]) -> None:
    """Close a worker's views of slots the driver no longer keeps (``live``: the names of
    those it does): a replaced slot's memory is freed only once no process maps it, and
    the worker holding the view may not be handed that chunk index again."""
    for chunk, held in list(_ATTACHED.items()):
        if held.name not in live:
            held.close()
            del _ATTACHED[chunk]


def _unlink_name(name: str) -> None:
    """Remove a block by name where it cannot be attached (POSIX; elsewhere nothing)."""
    unlink = getattr(getattr(shared_memory, "_posixshmem", None), "shm_unlink", None)
    if unlink is not None:
        with contextlib.suppress(OSError):
            unlink("/" + name if not name.startswith("/") else name)


@dataclass(frozen=True)
class SharedArray:
    """A numpy array a worker left in shared memory: in the driver's slot, or a new block."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    in_slot: bool

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class Delivery:
    """What the driver tells a worker about where one chunk's frames go.

    Attributes:
        chunk: the chunk's index.
        slot: (name, size) of the chunk's slot; None before its first frames.
        live: the names of every slot the driver keeps (the worker's other views are
            stale), ``slot``'s included.
        spare: the name to give a new block when the frames do not fit the slot.
    """

    chunk: int
    slot: tuple[str, int] | None
    live: frozenset[str]
    spare: str


def share(array: np.ndarray, delivery: Delivery) -> SharedArray:
    """Copy ``array`` into the chunk's slot if it fits, else into a new block named
    ``delivery.spare`` (left registered with the shared resource tracker: the driver's
    unlink unregisters it)."""
    slot = delivery.slot
    if slot is not None and array.nbytes <= slot[1]:
        block, in_slot = _attach(delivery.chunk, slot[0]), True
    else:
        size = max(array.nbytes, 1)
        try:
            block = shared_memory.SharedMemory(delivery.spare, create=True, size=size)
        except FileExistsError:  # pragma: no cover - a name the driver gave out twice
            block = shared_memory.SharedMemory(create=True, size=size)
        in_slot = False
    np.ndarray(array.shape, array.dtype, buffer=block.buf)[...] = array
    shared = SharedArray(block.name, array.shape, array.dtype.str, in_slot)
    if not in_slot:
        block.close()
    return shared


def send(batch: RolloutBatch, delivery: Delivery) -> RolloutBatch:
    """A worker's batch ready to return, its large frames moved into shared memory."""
    forget_stale(delivery.live)
    if batch.observations is not None and batch.observations.nbytes >= SHARED_MINIMUM:
        batch.observations = share(batch.observations, delivery)
    return batch


class Transport:
    """The driver's side: a slot per chunk, and the blocks one call borrowed."""

    def __init__(self) -> None:
        self._slots: dict[int, shared_memory.SharedMemory] = {}
        self._blocks: list[shared_memory.SharedMemory] = []  # one call's overflow blocks
        self._lent: list[np.ndarray] = []
        self._spares: set[str] = set()  # names handed out whose batch has not arrived
        # Short (macOS allows 31 characters), and unique to this transport.
        self._prefix = f"dartil_{os.getpid():x}{secrets.token_hex(3)}_"
        self._handed = 0

    def delivery(self, chunk: int) -> Delivery:
        """Where chunk's frames go, for the worker about to collect it."""
        block = self._slots.get(chunk)
        spare = self._name()
        self._spares.add(spare)
        return Delivery(
            chunk,
            None if block is None else (block.name, block.size),
            frozenset(slot.name for slot in self._slots.values()),
            spare,
        )

    def _name(self) -> str:
        self._handed += 1
        return f"{self._prefix}{self._handed:x}"

    def receive(self, delivery: Delivery, batch: RolloutBatch) -> RolloutBatch:
        """``batch``, sent with ``delivery``, with its observations read in place from
        shared memory."""
        self._spares.discard(delivery.spare)
        chunk, shared = delivery.chunk, batch.observations
        if isinstance(shared, SharedArray):
            if shared.in_slot:
                block = self._slots[chunk]
            else:
                block = shared_memory.SharedMemory(name=shared.name)
                self._blocks.append(block)  # freed after the merge
            batch.observations = np.ndarray(shared.shape, np.dtype(shared.dtype), block.buf)
            self._lent.append(batch.observations)
            if not shared.in_slot:  # grow the slot for the next call, with headroom
                self._grow(chunk, shared.nbytes * 5 // 4)
        return batch

    def _grow(self, chunk: int, size: int) -> None:
        old = self._slots.pop(chunk, None)
        if old is not None:
            self._blocks.append(old)  # a view may still point into it: freed after merge
        self._slots[chunk] = shared_memory.SharedMemory(self._name(), create=True, size=size)

    def lent(self, array: np.ndarray | None) -> bool:
        """Whether ``array`` is one of this call's views into shared memory."""
        return any(array is view for view in self._lent)

    def release(self, batches: list[RolloutBatch]) -> None:
        """Free what this call borrowed; ``batches`` drop their views first."""
        for batch in batches:
            if self.lent(batch.observations):
                batch.observations = None
        self._lent = []
        for block in self._blocks:
            block.close()
            block.unlink()
        self._blocks = []
        self.sweep()

    def sweep(self) -> None:
        """Unlink the new blocks that chunks whose batch never arrived may have left (a
        worker that died after writing its frames); call once those workers are gone."""
        spares, self._spares = self._spares, set()
        for name in spares:
            try:
                block = shared_memory.SharedMemory(name)
            except FileNotFoundError:
                continue  # the usual case: it never wrote one
            except (OSError, ValueError):  # e.g. made but not sized (empty: no mmap)
                _unlink_name(name)
                continue
            block.close()
            block.unlink()

    def close(self) -> None:
        self._blocks += self._slots.values()
        self._slots = {}
        self.release([])
