"""Where a running fit keeps its progress: an object the loop hands to the learners.

A checkpointed run (:meth:`dartil.checkpoint.Checkpoint.fitting`) sets the progress of
the fit in hand with :func:`fit_progress`; a torch learner's fit reads it with
:func:`current_fit_progress` and, where there is one, saves its epochs into it and goes
on from the last one saved. The learners know only this protocol, never the checkpoint:

- ``load(fingerprint)``: ``(epochs, state)`` saved for this fit, or None;
- ``due()``: whether a save is due (by the seconds since the last);
- ``save(fingerprint, epochs, state)``.
"""

from __future__ import annotations

import contextlib
import contextvars
import warnings
from collections.abc import Iterator
from typing import Any

__all__ = ["current_fit_progress", "fit_progress", "warn_unrestorable"]

_FIT: contextvars.ContextVar[Any] = contextvars.ContextVar("dartil_fit_progress", default=None)


def current_fit_progress() -> Any:
    """The running fit's progress object (inside :func:`fit_progress`), else None."""
    return _FIT.get()


@contextlib.contextmanager
def fit_progress(progress: Any) -> Iterator[Any]:
    """While the block runs, fits keep their progress in ``progress``."""
    token = _FIT.set(progress)
    try:
        yield progress
    finally:
        _FIT.reset(token)


def warn_unrestorable(error: Exception, start: str, stacklevel: int) -> None:
    """Say that saved progress could not be restored (saved by another torch, say), and
    that the fit starts from its first ``start`` ("epoch", "step") instead."""
    warnings.warn(
        f"the fit's progress could not be restored ({type(error).__name__}: {error}): "
        f"the fit starts from its first {start}",
        RuntimeWarning,
        stacklevel=stacklevel + 1,
    )
