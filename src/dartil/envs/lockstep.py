"""The batch step an env can offer :func:`dartil.rollout.collect` for its lockstep batches.

``collect`` steps every running episode of a batch at each time step. By default it calls
each env's ``step`` in turn. An env class that can step many of its instances in one
numpy operation offers a classmethod ``batch_stepper(envs, steps) -> BatchStepper |
None`` (``steps``: the most steps the caller will take; None where these instances cannot
be stepped together, e.g. different layouts);
``collect`` uses it when every env of the batch is that class behind no wrapper other
than Gymnasium's ``OrderEnforcing`` (which only checks that ``reset`` came first).

A :class:`BatchStepper` must give exactly what the envs' own ``step`` calls would have
given, in the same order, and keep each env's state (what a supervisor reads, such as
the Grid World's ``s``) current after every step. Its :meth:`BatchStepper.close` leaves
each env as its own steps would have (the generators included). A step with a bad
action raises :class:`StepError` before moving any env (stepping one by one would have
moved the rows before it; the next episode's reset makes that moot).

The Grid World's stepper reads each env's generator ahead, so nothing else may draw from
``env.np_random`` while a batch runs (no dartil supervisor does; a supervisor that does
gets a warning at the end of the batch, and its draws are not those of stepping one by
one). A copy of an env made mid-batch (a look-ahead planner's, say) carries its
generator as read ahead, not as its own steps would have left it. The Grid World's
(:meth:`dartil.GridWorld.batch_stepper`) is tested to give the same histories, bit for
bit, as stepping one env at a time.

This is not a Gymnasium ``VectorEnv``: a lockstep batch steps only the episodes still
running (episodes end at different times) and never resets one by itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Protocol

import gymnasium as gym
import numpy as np

__all__ = ["BatchStep", "BatchStepper", "StepError", "batch_stepper"]


class BatchStep(NamedTuple):
    """One step of the given rows: ``(n, ...)`` observations and ``(n,)`` arrays; ``infos``
    maps each info key to its ``(n,)`` array (numbers or booleans). The arrays are the
    caller's to keep: a stepper never changes them after it returns them."""

    observations: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    infos: dict[str, np.ndarray]


class StepError(Exception):
    """An env's step failed for row ``row`` of a batch step (``error`` says why)."""

    def __init__(self, row: int, error: Exception) -> None:
        super().__init__(str(error))
        self.row, self.error = row, error


class BatchStepper(Protocol):
    def step(self, rows: np.ndarray, actions: np.ndarray) -> BatchStep:
        """Step the envs ``rows`` (distinct indices into the batch, ascending, as
        ``collect`` passes its running episodes) with ``actions``."""

    def close(self) -> None:
        """Leave every env as its own ``step`` calls would have (also after an error)."""


# Optional: ``assume_valid(space)``. ``collect`` calls it, where a stepper has it, with the
# space its actions are checked against (every action it passes is then a valid member:
# labels and learner actions are checked, noise keeps them in the space). A stepper whose
# envs' action space is that space may skip its own check of each step's actions.


def batch_stepper(envs: Sequence[gym.Env], steps: int) -> BatchStepper | None:
    """The batch stepper of ``envs`` for up to ``steps`` steps, or None where they are
    stepped one at a time."""
    if not envs:
        return None
    inner = []
    for env in envs:
        while isinstance(env, gym.wrappers.OrderEnforcing):
            env = env.env
        if isinstance(env, gym.Wrapper):
            return None  # a wrapper that may act on steps: each env steps through it
        inner.append(env)
    kind = type(inner[0])
    make = getattr(kind, "batch_stepper", None)
    if make is None or any(type(env) is not kind for env in inner):
        return None
    return make(inner, steps)
