"""The aggregate dataset: every supervisor-labelled step collected so far.

Observations keep the dtype the simulator made them in (uint8 images stay uint8). The
dataset is append-only; its arrays are concatenated once on first access after an
append, not at every append.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dartil.rollout import RolloutBatch

__all__ = ["Dataset"]

_FIELDS = ("observations", "labels", "actions", "actors", "iterations", "episodes", "steps")


class Dataset:
    """Aggregated training data (DAgger's and DART's D = union over iterations of D_n).

    Attributes (arrays with one row per step):
        observations: what the learner sees.
        labels: the supervisor's intended action pi*(s), the training target.
        actions: the executed action (after noise, or the learner's, or the slip-free choice).
        actors: :class:`dartil.rollout.Actor` of the executed action.
        iterations: the iteration n that collected the step.
        episodes: the episode index within that iteration.
        steps: the time step t within the episode.
    """

    def __init__(self) -> None:
        self._parts: dict[str, list[np.ndarray]] = {name: [] for name in _FIELDS}
        self._cache: dict[str, np.ndarray] = {}

    def add(self, batch: RolloutBatch, iteration: int) -> None:
        """Append a recorded batch collected at ``iteration``."""
        if batch.observations is None:
            raise ValueError("only recorded rollouts (record=True) can join the dataset")
        n = len(batch.labels)
        for name, values in (
            ("observations", batch.observations),
            ("labels", batch.labels),
            ("actions", batch.actions),
            ("actors", batch.actors),
            ("iterations", np.full(n, iteration, dtype=np.int64)),
            ("episodes", batch.episodes),
            ("steps", batch.steps),
        ):
            self._parts[name].append(values)
        self._cache.clear()

    def _get(self, name: str) -> np.ndarray:
        if name not in self._cache:
            parts = self._parts[name]
            self._cache[name] = np.concatenate(parts) if parts else np.empty(0)
        return self._cache[name]

    observations = property(lambda self: self._get("observations"))
    labels = property(lambda self: self._get("labels"))
    actions = property(lambda self: self._get("actions"))
    actors = property(lambda self: self._get("actors"))
    iterations = property(lambda self: self._get("iterations"))
    episodes = property(lambda self: self._get("episodes"))
    steps = property(lambda self: self._get("steps"))

    def __len__(self) -> int:
        return sum(len(part) for part in self._parts["labels"])

    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to one ``.npz`` file, atomically (a temporary file, renamed)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        partial = path.with_name(path.name + ".partial")
        with open(partial, "wb") as handle:
            np.savez(handle, **{name: self._get(name) for name in _FIELDS})
        os.replace(partial, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Dataset:
        """Read a dataset written by :meth:`save`."""
        dataset = cls()
        with np.load(path, allow_pickle=False) as stored:
            for name in _FIELDS:
                dataset._parts[name].append(stored[name])
        return dataset
