"""A fitted learner asked once per fit for every state of a small finite observation space.

Rollouts ask the learner for its action at every step of every episode; a LinearSVC on
the Grid World spends most of that time in scikit-learn's input checks, not arithmetic.
Where the observation space is finite and small (a ``Discrete``, a ``MultiDiscrete``, or
an integer ``Box`` with finite bounds, at most :data:`LIMIT` observations), the training
loop asks the fitted learner once for all of them and the rollouts look its action up
(:class:`Tabulated`). The table is the learner's own predictions, so the rollouts are the
same, provided the learner is a deterministic function of the observation:
:func:`tabulate` predicts the table twice and keeps it only if both agree, so a learner
that answers at random is never tabulated.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from dartil.validation import any_out_of_range

__all__ = ["LIMIT", "Tabulated", "tabulate"]

#: The most observations a table holds.
LIMIT = 100_000


class Tabulated:
    """``predict`` by table lookup; ``learner`` is the fitted learner it was made from."""

    #: Each row looked up on its own: asked directly, in any batch (batch_free_predict).
    is_table = True

    def __init__(self, learner: Any, low: np.ndarray, sizes: np.ndarray, table: np.ndarray):
        self.learner, self.low, self.sizes, self.table = learner, low, sizes, table
        self._bounds = np.asarray(sizes, dtype=np.uint64)
        # Row-major strides: a cell's index in the table is its offsets dotted with them.
        self.strides = np.cumprod([1, *sizes[:0:-1]])[::-1].astype(np.int64)

    def predict(self, X) -> np.ndarray:
        rows = np.asarray(X).reshape(len(X), -1).astype(np.int64) - self.low
        if any_out_of_range(rows, self._bounds):
            np.ravel_multi_index(rows.T, self.sizes)  # raises, naming the bad observation
        return self.table[rows @ self.strides]

    def __setstate__(self, state: dict) -> None:  # (tables pickled before _bounds existed)
        self.__dict__.update(state)
        self._bounds = np.asarray(self.sizes, dtype=np.uint64)

    def __repr__(self) -> str:
        return f"Tabulated({self.learner!r}, {len(self.table)} observations)"


def _grid(space: gym.Space) -> tuple[np.ndarray, np.ndarray] | None:
    """(lowest value, number of values) per observation component, or None if not finite."""
    if isinstance(space, gym.spaces.Discrete):
        return np.array([space.start]), np.array([space.n])
    if isinstance(space, gym.spaces.MultiDiscrete) and space.nvec.ndim == 1:
        return np.zeros(len(space.nvec), dtype=np.int64), space.nvec.astype(np.int64)
    if (
        isinstance(space, gym.spaces.Box)
        and np.issubdtype(space.dtype, np.integer)
        and len(space.shape) == 1
        and space.is_bounded()
    ):
        low = space.low.astype(np.int64)
        return low, space.high.astype(np.int64) - low + 1
    return None


def tabulate(learner: Any, space: gym.Space, limit: int = LIMIT) -> Any:
    """``learner`` as a :class:`Tabulated` lookup where ``space`` allows it, else itself.

    The observations are enumerated as the env makes them (a ``Discrete`` state as one
    column, as :func:`dartil.learners.as_features` passes it).
    """
    grid = _grid(space)
    if grid is None or int(np.prod(grid[1], dtype=np.float64)) > limit:
        return learner
    low, sizes = grid
    cells = np.indices(sizes).reshape(len(sizes), -1).T + low
    if isinstance(space, gym.spaces.Discrete):
        cells = cells.reshape(-1, 1)
    observations = cells.astype(space.dtype if space.dtype is not None else np.int64)
    first, second = learner.predict(observations), learner.predict(observations)
    if not np.array_equal(first, second):
        return learner  # not a deterministic function of the observation
    return Tabulated(learner, low, sizes, np.asarray(first))
