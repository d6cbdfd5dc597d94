"""DART's estimate of the learner's surrogate loss, as named parts of the method: where
the estimate comes from (a source), when it is made (a schedule), and the freeze.

Alg. 2 makes one estimate after every fit from C extra rollouts (:class:`ExtraRollouts`,
the default of :class:`dartil.DART`). The authors' code differs from the text in each
part, and dartil's reproductions name them (``dartil.experiments.specs``):

- the source: the driving code reuses its 20 evaluation rollouts
  (:class:`EvaluationRollouts`), pooled over the run (``cal_eps``,
  ``dart_agent.py:46-60``); the MuJoCo code reads the held-out steps of the last 5
  demonstrations (:class:`HeldOutSteps`, ``test_dart.py:47-58``, ``noise.py:34-50``);
- the schedule: ``--update 1 7`` (:class:`UpdateSchedule` ``updates``), and the driving
  code's first update after its first batch of M (``first_update=0``);
- the freeze (:class:`Freeze`): the Grid-World code keeps the noise and the learner once
  the noise falls below a level (``scikit_supervise.py:125-126, 151-152`` at 44fe41a).

The loop (:mod:`dartil.loop`) asks the source how many extra rollouts it needs and
whether it reads the evaluation, then hands it what it measured (:class:`Measured`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from dartil.noise import SurrogateEstimate
from dartil.validation import iteration_schedule, positive_int

__all__ = [
    "SOURCES",
    "EstimateSource",
    "EvaluationRollouts",
    "ExtraRollouts",
    "Freeze",
    "HeldOutSteps",
    "Measured",
    "UpdateSchedule",
]

#: C of Alg. 2 where none is given (Sec. 6.1's 5).
DEFAULT_C = 5


@dataclass(frozen=True)
class Measured:
    """What the loop measured after a fit, for a source to take its estimate from.

    Attributes:
        extra: the source's extra estimation rollouts (a RolloutBatch), or None.
        evaluation: the iteration's evaluation rollouts, or None where not evaluated.
        held_out: the fitted learner's estimate on the held-out steps of the last k
            demonstrations, given k (``Loop.held_out_estimate``).
        previous: the estimate that set the current behaviour (None before the first).
        horizon: T.
    """

    extra: Any
    evaluation: Any
    held_out: Callable[[int], SurrogateEstimate]
    previous: SurrogateEstimate | None
    horizon: int


class EstimateSource(ABC):
    """Where an estimate of the fitted learner's surrogate loss comes from."""

    #: Whether the source reads the iteration's evaluation rollouts (the loop then makes
    #: them, evaluated iteration or not).
    reads_evaluation: ClassVar[bool] = False
    #: The ``estimate_on`` name of this source (DART's flat keyword).
    kind: ClassVar[str] = "custom"

    @property
    def extra_rollouts(self) -> int:
        """C, the rollouts made for the estimate alone (counted in ``extra_rollouts``)."""
        return 0

    @abstractmethod
    def estimate(self, measured: Measured) -> SurrogateEstimate:
        """The estimate of the learner that was just fitted."""

    def label(self, continuous: bool) -> str | None:
        """What DART's name says of this source (None: the default, unnamed)."""
        return f"J from the {self.kind} steps"

    @property
    def pooled(self) -> bool:
        return False


def _pooled(previous: SurrogateEstimate | None, batch, horizon: int, pool: bool):
    estimate = SurrogateEstimate.of(batch, horizon)
    return previous.joined(estimate) if pool and previous is not None else estimate


def _flag(name: str, value) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


@dataclass(frozen=True)
class ExtraRollouts(EstimateSource):
    """Alg. 2: C rollouts after each fit (the learner's; the noisy supervisor's for
    Gaussian noise, the CoRL version), kept out of the training data.

    Args:
        rollouts: C (5 in Sec. 6.1, 10 in Sec. 6.2; the authors' Grid-World code 50).
        pooled: each estimate pools every estimation rollout since the run began.
    """

    rollouts: int = DEFAULT_C
    pooled: bool = False
    kind: ClassVar[str] = "extra"

    def __post_init__(self) -> None:
        positive_int("rollouts (DART's estimation_rollouts)", self.rollouts)
        _flag("pooled", self.pooled)

    @property
    def extra_rollouts(self) -> int:
        return self.rollouts

    def estimate(self, measured: Measured) -> SurrogateEstimate:
        return _pooled(measured.previous, measured.extra, measured.horizon, self.pooled)

    def label(self, continuous: bool) -> str | None:
        return None if self.rollouts == DEFAULT_C else f"C={self.rollouts}"


@dataclass(frozen=True)
class EvaluationRollouts(EstimateSource):
    """The iteration's evaluation rollouts themselves: no extra supervisor queries (the
    authors' driving code reuses its 20)."""

    pooled: bool = False
    reads_evaluation: ClassVar[bool] = True
    kind: ClassVar[str] = "evaluation"

    def __post_init__(self) -> None:
        _flag("pooled", self.pooled)

    def estimate(self, measured: Measured) -> SurrogateEstimate:
        return _pooled(measured.previous, measured.evaluation, measured.horizon, self.pooled)


@dataclass(frozen=True)
class HeldOutSteps(EstimateSource):
    """The fitted learner's errors on the held-out steps of the last ``window``
    demonstrations of a run that subsamples them (``train(subsample=)``): the CoRL
    version's MuJoCo code. Never pooled (each estimate reads its window)."""

    window: int = 5
    kind: ClassVar[str] = "held-out"

    def __post_init__(self) -> None:
        positive_int("window (DART's estimation_window)", self.window)

    def estimate(self, measured: Measured) -> SurrogateEstimate:
        return measured.held_out(self.window)

    def label(self, continuous: bool) -> str | None:
        return f"Sigma from {self.window} held-out demos"  # (both forms, as before)


#: The sources by their ``estimate_on`` name.
SOURCES: dict[str, type[EstimateSource]] = {
    source.kind: source for source in (ExtraRollouts, EvaluationRollouts, HeldOutSteps)
}


def source_of(estimate_on: str, rollouts: int, window: int, pooled: bool) -> EstimateSource:
    """The source DART's flat keywords name (``estimate_on`` and the rest)."""
    if estimate_on not in SOURCES:
        raise ValueError(f"estimate_on must be one of {tuple(SOURCES)}, got {estimate_on!r}")
    positive_int("estimation_rollouts", rollouts)
    positive_int("estimation_window", window)
    if estimate_on == "extra":
        return ExtraRollouts(rollouts, pooled)
    if estimate_on == "evaluation":
        return EvaluationRollouts(pooled)
    _flag("pooled", pooled)
    return HeldOutSteps(window)


@dataclass(frozen=True)
class UpdateSchedule:
    """When DART updates its noise.

    Args:
        updates: None (Alg. 2: after every fit from ``first_update`` on), or the
            iterations that start with a new estimate: the authors' ``--update 1 7`` (the
            learner fitted on the data before iteration 1, and before 7, sets the noise
            from then on).
        first_update: the iteration whose fit the first update follows (1: eps_0 covers
            the initial demonstration and the first batch, Alg. 2 as dartil counts it; 0
            where iteration 0 is itself a batch of M, the authors' driving counting).
    """

    updates: tuple[int, ...] | None = None
    first_update: int = 1

    def __post_init__(self) -> None:
        if self.updates is not None:
            object.__setattr__(self, "updates", iteration_schedule("updates", self.updates))
        if self.first_update not in (0, 1):
            raise ValueError(f"first_update must be 0 or 1, got {self.first_update!r}")

    def estimates_after(self, iteration: int) -> bool:
        """Whether the learner fitted after ``iteration`` sets the next noise."""
        if self.updates is not None:  # (the authors' --update: i in update refits first)
            return iteration + 1 in self.updates
        return iteration >= self.first_update

    def starts(self, iteration: int) -> bool:
        """Whether ``iteration`` still runs with the initial noise (eps_0 or Sigma_0)
        whatever estimate there is: Alg. 2's iterations up to the first update."""
        return self.updates is None and iteration <= self.first_update

    def label(self) -> str | None:
        return "first update after n = 0" if self.first_update == 0 else None


@dataclass(frozen=True)
class Freeze:
    """The freeze of the authors' Grid-World code: once an update sets the noise below
    ``below`` (eps, or tr Sigma; :attr:`dartil.noise.Noise.magnitude`), the noise and the
    learner stay as they are for the rest of the run (collection goes on with that
    noise, the learner is not refit, no more estimation rollouts are made)."""

    below: float

    def __post_init__(self) -> None:
        level = self.below
        if isinstance(level, bool) or not isinstance(level, int | float | np.number):
            raise TypeError(f"freeze_below must be a number (Freeze's below), got {level!r}")
        if not (np.isfinite(level) and level > 0):
            raise ValueError(
                f"freeze_below must be a positive noise level (Freeze's below), got {level!r}"
            )

    def holds(self, magnitude: float) -> bool:
        """Whether a noise of ``magnitude`` freezes the run."""
        return magnitude < self.below

    def label(self) -> str:
        return f"freeze below {self.below}"
