"""What a run gives: a record per iteration (:class:`IterationRecord`) and the outcome
(:class:`Run`), which saves its final learner as a policy."""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dartil.data import Dataset
from dartil.methods import Method, Transitions

__all__ = [
    "GATED_FIELDS",
    "InteractionTally",
    "IterationRecord",
    "Run",
    "Transitions",
    "history_frame",
    "normalization_rule",
    "normalize",
]


@dataclass(frozen=True)
class IterationRecord:
    """What iteration n collected, and how the learner fitted after it performs.

    Attributes:
        iteration: n (0 = the initial demonstration).
        demonstrations: supervisor-labelled training rollouts aggregated so far.
        extra_rollouts: further supervisor-queried rollouts so far (DART's C per update).
        samples: labelled steps aggregated so far.
        beta: probability the supervisor acted at each step of this iteration's rollouts.
        epsilon: eps-greedy noise on the supervisor's actions in this iteration.
        noise_trace: tr(Sigma) of the Gaussian noise in this iteration (continuous
            actions; 0 otherwise).
        reward: mean return of the fitted learner over the evaluation rollouts.
        reward_std: standard deviation of those returns.
        normalized_reward: ``reward`` over the deterministic supervisor's expected return
            (the paper's), or ``(reward - R_random) / (R_supervisor - R_random)`` under the
            ``"random"`` normalisation (see :func:`dartil.train`'s ``normalization``).
        surrogate_loss: mean J, steps where learner and supervisor disagree, per rollout
            (continuous actions: the sum of squared action errors).
        surrogate_loss_rate: mean J_c / T_c, the per-step disagreement rate (continuous
            actions: the mean squared action error).
        estimated_loss: DART's J_hat from its C rollouts after this fit (NaN if none).
        success_rate: the share of evaluation rollouts that count as a success by their
            return (:func:`dartil.envs.probe.success_rule`: an env's ``success_return``,
            200 for dartil's LunarLander); NaN where the env defines no success.
        deviation_rate: the probability that the supervisor's executed action differs
            from its intended one when it acts in this iteration: eps for the paper's
            eps-greedy law, eps (K - 1) / K for the authors' uniform law, 1 for Gaussian
            noise, 0 without noise.
        interventions: a gated method's takeovers so far (context switches from the
            learner to the supervisor, :mod:`dartil.gates`); 0 for the others.
        robot_steps: the training steps so far where the learner acted (a gated
            method's unlabelled steps; DAgger's learner steps, which it labels).
        failure_steps: the training steps so far where a gate's safety rule fired
            (NaN without a rule).
        supervisor_loss_rate: the fitted learner's J / T on the noise-free supervisor's
            held-out rollouts (``Budget.supervisor_rollouts``): its loss on the
            supervisor's distribution, beside ``surrogate_loss_rate`` on its own (the
            gap is the covariate shift of Thm. 4.1); NaN unless asked.

    ``samples`` counts the supervisor-labelled steps: every visited state for the
    ungated methods, the supervisor's segments alone for a gated one.
    """

    iteration: int
    demonstrations: int
    extra_rollouts: int
    samples: int
    beta: float
    epsilon: float
    reward: float
    reward_std: float
    normalized_reward: float
    surrogate_loss: float
    surrogate_loss_rate: float
    estimated_loss: float = math.nan
    noise_trace: float = 0.0
    success_rate: float = math.nan
    deviation_rate: float = 0.0
    interventions: int = 0
    robot_steps: int = 0
    failure_steps: float = math.nan
    supervisor_loss_rate: float = math.nan


#: The record fields of the gated family (a figure's table has them for gated lines).
GATED_FIELDS = ("interventions", "robot_steps", "failure_steps")


@dataclass
class InteractionTally:
    """The training rollouts' takeovers, learner steps and failure steps so far, and,
    for a method that asks (``Method.keeps_transitions``), their :class:`Transitions`."""

    interventions: int = 0
    robot_steps: int = 0
    failure_steps: float = math.nan
    transitions: Transitions | None = None

    def add(self, batch) -> None:
        """Count a training batch (:class:`dartil.rollout.RolloutBatch`)."""
        from dartil.rollout import Actor

        self.robot_steps += int(np.count_nonzero(batch.actors == Actor.LEARNER))
        if batch.interventions is not None:
            self.interventions += int(batch.interventions.sum())
        if batch.failure_steps is not None:
            so_far = 0.0 if math.isnan(self.failure_steps) else self.failure_steps
            self.failure_steps = so_far + float(batch.failure_steps.sum())
        if self.transitions is not None:
            self.transitions.add(batch, batch.actors == Actor.LEARNER)


def history_frame(history: Sequence[IterationRecord]):
    """Iteration records as a pandas DataFrame, one row per iteration (also a run's
    finished iterations, where it was stopped before it returned)."""
    import pandas as pd

    return pd.DataFrame([asdict(record) for record in history])


@dataclass
class Run:
    """The outcome of :func:`dartil.train`."""

    history: list[IterationRecord]
    learner: Any
    data: Dataset
    supervisor_return: float
    method: Method
    seed: int
    #: Whether out-of-bounds supervisor actions were clipped (see :func:`dartil.train`).
    clip_supervisor: bool = False
    #: How ``normalized_reward`` was computed: ``"supervisor"`` or ``"random"``.
    normalization: str = "supervisor"
    #: A uniformly random policy's estimated return (NaN unless normalised by it).
    random_return: float = math.nan
    #: Where ``train(save_data=...)`` wrote the dataset (None: not asked, or the write
    #: failed, with a warning that says why: ``data`` holds it all the same).
    saved_data: Path | None = None
    #: Whether a callback stopped the run before its last iteration (returned False).
    stopped: bool = False
    #: What :meth:`save` records of the run: the env's spaces, the env and supervisor as
    #: named in the run's key, and the run's options.
    observation_space: Any = None
    action_space: Any = None
    about: dict = field(default_factory=dict)

    def save(self, directory: str | os.PathLike) -> Path:
        """Write the final learner as a policy directory (:mod:`dartil.policy.file`:
        ``card.json`` and the learner, each checksummed, written atomically: joblib for a
        scikit-learn estimator, the state_dict and constructor parameters for a torch
        learner), which :func:`dartil.load_policy` reads anywhere."""
        from dartil.policy import save_policy

        last = self.history[-1]
        card = {
            "method": self.method.name,
            "noise": {"epsilon": last.epsilon, "noise_trace": last.noise_trace},
            "seed": self.seed,
            "normalization": self.normalization,
            "observation_space": repr(self.observation_space),
            "action_space": repr(self.action_space),
            **self.about,
            "last_record": asdict(last),
            "stopped": self.stopped,
        }
        return save_policy(directory, card, self.learner)

    def history_frame(self):
        """The history as a pandas DataFrame, one row per iteration."""
        return history_frame(self.history)

    def to_minari(self, dataset_id: str, **kwargs):
        """The run's data as a Minari dataset (:meth:`dartil.data.Dataset.to_minari`)
        with the reference scores the run computed: ``ref_max_score`` the supervisor's
        expected return, ``ref_min_score`` the random policy's (where the run measured
        it: the "random" normalisation; else Minari measures it on the eval env, as it
        does, over ``num_episodes_average_score`` episodes). ``env`` is also the eval env
        unless ``eval_env`` is given. Keywords given win."""
        scores = {"ref_max_score": float(self.supervisor_return)}
        if math.isfinite(self.random_return):
            scores["ref_min_score"] = float(self.random_return)
        if "env" in kwargs:
            scores["eval_env"] = kwargs["env"]
        return self.data.to_minari(dataset_id, **{**scores, **kwargs})

    def __repr__(self) -> str:
        last = self.history[-1]
        return (
            f"Run({self.method.name}, {len(self.history)} iterations, seed {self.seed}: "
            f"last reward {last.reward:.4g} (normalised {last.normalized_reward:.3f}), "
            f"J/T {last.surrogate_loss_rate:.3f}, {last.demonstrations} demonstrations, "
            f"{last.samples} samples)"
        )


def normalization_rule(rule: str, supervisor_return: float) -> str:
    """``"supervisor"`` or ``"random"``: what ``rule`` (:data:`dartil.run_config.
    NORMALIZATIONS`) is where the supervisor returns ``supervisor_return``: ``"auto"`` is
    the paper's R / R_sup where R_sup > 0, else the random policy's rule."""
    if rule == "auto":
        return "supervisor" if supervisor_return > 0 else "random"
    return rule


def normalize(reward: float, supervisor_return: float, random_return: float = math.nan) -> float:
    """The normalised reward: ``(R - R_random) / (R_sup - R_random)`` where a random
    policy's return is given, else ``R / R_sup``; NaN, with a warning, where that is
    undefined (R_sup <= R_random, or R_sup <= 0)."""
    if not math.isnan(random_return):
        span = supervisor_return - random_return
        if span <= 0:
            warnings.warn(
                f"the supervisor's return {supervisor_return:.4g} does not exceed a random "
                f"policy's {random_return:.4g}, so the normalised reward is undefined; it is NaN",
                RuntimeWarning,
                stacklevel=3,
            )
            return math.nan
        return (reward - random_return) / span
    if supervisor_return <= 0:
        warnings.warn(
            f"the supervisor's expected return is {supervisor_return:.4g} <= 0, so the "
            "normalised reward (reward / supervisor return) is undefined; it is NaN",
            RuntimeWarning,
            stacklevel=3,
        )
        return math.nan
    return reward / supervisor_return
