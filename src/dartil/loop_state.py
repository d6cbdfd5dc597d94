"""What the learning loop carries from one iteration to the next, spelled once.

:class:`Carried` is the loop's own state (:class:`dartil.loop.Loop` holds one and
changes it as it goes); :class:`LoopState` is what a checkpoint keeps after iteration n:
the history, the iterations' times, the frame directory and a copy of the carried state.
A :class:`LoopState` pickled by a dartil that kept these fields flat (the same twelve
beside the history) loads into this form (:meth:`LoopState.__setstate__`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

__all__ = ["Carried", "LoopState"]


@dataclass
class Carried:
    """The loop's state between iterations.

    Attributes:
        dataset: the aggregate (:class:`dartil.data.Dataset`).
        fitted: the last fitted learner (None before the first fit).
        estimate: DART's last estimate (:class:`dartil.noise.SurrogateEstimate`).
        demonstrations: the demonstrations collected so far (the given data's included).
        extra_rollouts: the learner rollouts spent on estimates beyond the evaluation.
        supervisor_return: the noise-free supervisor's mean return (normalisation).
        random_return: a random policy's mean return (``"random"`` normalisation).
        normalization: the rule (``"auto"`` until the run resolves it at its start).
        held_out: per training episode so far, its held-out (observations, labels) where
            the run subsamples.
        actor: the learner that acts in the rollouts, where it is not the last fit's
            (DAgger-B, DART's freeze); None: the last fit's.
        gate: a gated method's gate as fitted after the last fit (None: its rule).
        interaction: the gated family's tally (:class:`dartil.results.InteractionTally`).
    """

    dataset: Any = None
    fitted: Any = None
    estimate: Any = None
    demonstrations: int = 0
    extra_rollouts: int = 0
    supervisor_return: float = math.nan
    random_return: float = math.nan
    normalization: str = "auto"
    held_out: list = field(default_factory=list)
    actor: Any = None
    gate: Any = None
    interaction: Any = None


#: The fields a flat LoopState (before :class:`Carried`) kept beside its own.
_FLAT = tuple(f.name for f in fields(Carried))


@dataclass
class LoopState:
    """What a checkpoint keeps after iteration ``iteration``: enough for the next."""

    iteration: int  # the last finished iteration
    history: list
    carried: Carried
    data_dir: str | None = None
    #: The history's IterationTimes, replayed to a resumed run's trackers (empty in a
    #: checkpoint of a dartil that did not keep them: the trackers then get NaN times).
    times: tuple = ()

    @property
    def dataset(self) -> Any:
        """The aggregate (the checkpoint hashes its frame files)."""
        return self.carried.dataset

    def __setstate__(self, state: dict) -> None:
        """Unpickle; a flat state (an older dartil's) has its carried fields gathered."""
        if "carried" not in state:
            state = dict(state)
            present = {name: state.pop(name) for name in _FLAT if name in state}
            present["held_out"] = list(present.get("held_out") or ())
            state["carried"] = Carried(**present)
        self.__dict__.update(state)
