"""Gates: who acts at each step of a gated interactive method's rollouts.

In the gated family (HG-DAgger, SafeDAgger, EnsembleDAgger, LazyDAgger, ThriftyDAgger)
the learner drives, and the supervisor takes over where a *gate* says so; only the
supervisor's segments are labelled. A gate is an object, so a person, a learned model or a simulated
human can be it. Each collection call opens a :class:`GateSession` on its episodes, which
holds per episode whether the supervisor is intervening, and decides step by step from a
:class:`GateView` (the learner's and the supervisor's actions at the active episodes'
states). A gate's randomness comes from each episode's own seed, so the same episode
gives the same decisions in any batch, on any backend.

==========================  =======================================================
gate                        the supervisor takes over where ... and hands back where
==========================  =======================================================
DiscrepancyGate             ``|pi(x) - pi*(x)| > tau`` or a safety rule fires; back
                            after ``patience`` steps in agreement (a simulated human)
ClassifierGate              a learned classifier says the learner's discrepancy
                            exceeds tau; back at once (SafeDAgger), or once the true
                            discrepancy is below ``hysteresis * tau`` (LazyDAgger)
EnsembleGate                the ensemble's variance exceeds chi, or the discrepancy
                            tau; back as soon as neither holds (EnsembleDAgger)
ThriftyGate                 the ensemble's novelty exceeds delta_h or the risk 1 - Q
                            beta_h; back once within tau and no longer risky
PersonGate                  the supervisor's ``takes_over`` hook says so (a person at
                            the keyboard: ``dartil teleop --takeover``)
==========================  =======================================================

The discrepancy is ``||pi(x) - pi*(x)||_2`` for continuous actions (the learner's raw
action against the label, as the surrogate loss compares them) and ``1[pi(x) != pi*(x)]``
for discrete ones.

A safety rule (:data:`SAFETY_RULES`) names a failure state: ``"fall"`` (a MuJoCo walker
whose torso angle is near the end of its healthy range) and ``"near-car"`` (the driving
sim's ego car close to another). A gate with a rule counts the steps spent where it
fires (``failure_steps``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dartil.validation import positive_int, positive_number, probability

__all__ = [
    "SAFETY_RULES",
    "ClassifierGate",
    "DiscrepancyGate",
    "EnsembleGate",
    "Gate",
    "GateSession",
    "GateView",
    "PersonGate",
    "ThriftyGate",
    "discrepancy",
    "fall",
    "near_car",
]


@dataclass(frozen=True)
class GateView:
    """What a gate sees at step t of its active episodes (``active``: their indices in
    the call's batch): the learner's observations, the learner's actions (raw, as the
    surrogate loss compares them), the supervisor's labels, and the envs."""

    t: int
    active: np.ndarray
    observations: np.ndarray
    learner_actions: np.ndarray
    labels: np.ndarray
    envs: Sequence[Any]
    supervisor: Any = None

    @property
    def discrepancy(self) -> np.ndarray:
        return discrepancy(self.learner_actions, self.labels)


def discrepancy(learner_actions: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per row, ``||a - a*||_2`` (continuous actions) or ``1[a != a*]`` (discrete)."""
    learner_actions, labels = np.asarray(learner_actions), np.asarray(labels)
    if np.issubdtype(labels.dtype, np.integer) and labels.ndim == 1:
        return (learner_actions.reshape(len(labels)) != labels).astype(float)
    difference = learner_actions.reshape(len(labels), -1) - labels.reshape(len(labels), -1)
    return np.sqrt(np.sum(difference**2, axis=1))


# -- safety rules ---------------------------------------------------------------------------
def fall(env, fraction: float = 0.75) -> bool:
    """A MuJoCo walker about to fall: not healthy, or its torso angle beyond ``fraction``
    of its healthy range (Hopper and Walker2d: ``qpos[2]`` against
    ``healthy_angle_range``)."""
    base = env.unwrapped
    if hasattr(base, "is_healthy") and not base.is_healthy:
        return True
    limits = getattr(base, "_healthy_angle_range", None)
    if limits is None:
        return False
    angle = float(base.data.qpos[2])
    low, high = limits
    return angle < fraction * low or angle > fraction * high


def near_car(env, distance: float = 6.0) -> bool:
    """The driving sim's ego car within ``distance`` metres of another car's centre."""
    from dartil.envs.driving.dynamics import X, Y

    cars = np.asarray(env.unwrapped.cars)
    if len(cars) < 2:
        return False
    gaps = np.hypot(cars[1:, X] - cars[0, X], cars[1:, Y] - cars[0, Y])
    return bool(gaps.min() < distance)


#: Safety rules by the names a gate's ``safety`` takes: ``rule(env) -> bool``.
SAFETY_RULES: dict[str, Callable[[Any], bool]] = {"fall": fall, "near-car": near_car}


def _rule(name: str | None) -> Callable[[Any], bool] | None:
    if name is None:
        return None
    if name not in SAFETY_RULES:
        raise ValueError(f"safety must be one of {sorted(SAFETY_RULES)} or None, got {name!r}")
    return SAFETY_RULES[name]


# -- the session ----------------------------------------------------------------------------
@dataclass
class GateSession:
    """One collection call's gate state, per episode of its batch.

    Attributes:
        intervening: whether the supervisor is in control.
        calm: the steps in a row the hand-back condition has held while it is.
        interventions: the takeovers so far (context switches from learner to supervisor).
        failure_steps: the steps where the gate's safety rule fired.
    """

    gate: Gate
    rngs: list[np.random.Generator]
    intervening: np.ndarray
    calm: np.ndarray
    interventions: np.ndarray
    failure_steps: np.ndarray

    @classmethod
    def open(cls, gate: Gate, seeds: Sequence[np.random.SeedSequence]) -> GateSession:
        # (spawn key 3: the gate's stream, apart from the coins' and the noise's)
        rngs = [
            np.random.default_rng(
                np.random.SeedSequence(s.entropy, spawn_key=(*s.spawn_key, 3, gate.seed))
            )
            for s in seeds
        ]
        n = len(seeds)
        zeros = np.zeros(n, dtype=np.int64)
        return cls(gate, rngs, np.zeros(n, dtype=bool), zeros.copy(), zeros.copy(), zeros.copy())

    def decide(self, view: GateView) -> np.ndarray:
        """Whether the supervisor acts at each active episode's step ``view.t``."""
        active = view.active
        unsafe = self.gate.unsafe(view)
        if unsafe is not None:
            self.failure_steps[active] += unsafe
        take, release = self.gate.triggers(view, unsafe)
        noticed = np.array([self.rngs[i].random() >= self.gate.lapse for i in active], bool)
        was = self.intervening[active]
        starts = ~was & take & noticed
        calm = np.where(was & release, self.calm[active] + 1, 0)
        ends = was & ~take & (calm >= self.gate.patience)
        now = (was & ~ends) | starts
        self.intervening[active] = now
        self.calm[active] = np.where(now, calm, 0)
        self.interventions[active] += starts
        return now.copy()


# -- the gates -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Gate(ABC):
    """Base class: a gate says per step where the supervisor takes over
    (:meth:`triggers`' ``take``) and where the hand-back condition holds (``release``);
    the supervisor hands back after ``patience`` steps in a row of it (and never while
    ``take`` holds).

    Attributes:
        patience: k, the steps of the hand-back condition before control returns.
        safety: a :data:`SAFETY_RULES` name whose firing also makes the supervisor take
            over (and counts a failure step), or None.
        lapse: the probability that a takeover the gate calls for is missed at a step (a
            simulated human's inattention; 0: never).
        seed: the gate's own stream, beside each episode's seed.
    """

    patience: int = 1
    safety: str | None = None
    lapse: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        positive_int("patience", self.patience)
        _rule(self.safety)
        probability("lapse", self.lapse)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise TypeError(f"seed must be an integer, got {self.seed!r}")

    def session(self, seeds: Sequence[np.random.SeedSequence]) -> GateSession:
        return GateSession.open(self, seeds)

    def unsafe(self, view: GateView) -> np.ndarray | None:
        """Per active episode, whether the safety rule fires (None: no rule)."""
        rule = _rule(self.safety)
        if rule is None:
            return None
        return np.array([bool(rule(env)) for env in view.envs], dtype=bool)

    def triggers(self, view: GateView, unsafe: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(take over, hand back) per active episode: the doubt and the safety rule."""
        take, release = self.doubt(view)
        if unsafe is not None:
            take, release = take | unsafe, release & ~unsafe
        return take, release

    @abstractmethod
    def doubt(self, view: GateView) -> tuple[np.ndarray, np.ndarray]:
        """(take over, hand-back condition) per active episode, from the gate's own signal."""


@dataclass(frozen=True)
class DiscrepancyGate(Gate):
    """A simulated human (HG-DAgger's expert, Kelly et al. 2019, Sec. III): takes over
    when the learner's action differs from the supervisor's by more than ``tau`` (or the
    safety rule fires), and hands back after ``patience`` steps in a row within ``tau``
    (the state back in the supervisor's distribution)."""

    tau: float = 0.5
    patience: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_number("tau", self.tau)

    def doubt(self, view):
        far = view.discrepancy > self.tau
        return far, ~far


@dataclass(frozen=True)
class ClassifierGate(Gate):
    """A learned gate (SafeDAgger's safety policy, Zhang & Cho 2017, Eq. 4-5): a
    classifier of states predicts whether the learner's discrepancy there exceeds
    ``tau``; the supervisor takes over where it says so (probability above ``threshold``).

    With ``hysteresis`` h (LazyDAgger, Hoque et al. 2021, Sec. IV-B) it hands back only
    once the true discrepancy (the supervisor acts, so it is queried) is below ``h tau``;
    without, as soon as the classifier says safe (SafeDAgger).

    Attributes:
        model: the fitted classifier (``predict_proba``; class 1: unsafe), or None before
            the first fit (then it never takes over).
    """

    tau: float = 0.5
    threshold: float = 0.5
    hysteresis: float | None = None
    model: Any = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_number("tau", self.tau)
        probability("threshold", self.threshold)
        if self.hysteresis is not None:
            probability("hysteresis", self.hysteresis)

    def unsafe_probability(self, observations: np.ndarray) -> np.ndarray:
        """The classifier's P(discrepancy > tau) per state (0 before any fit)."""
        if self.model is None:
            return np.zeros(len(observations))
        return predicted_unsafe(self.model, observations)

    def doubt(self, view):
        take = self.unsafe_probability(view.observations) > self.threshold
        if self.hysteresis is None:
            return take, ~take
        # (LazyDAgger: the switch back needs the actual discrepancy low, however sure)
        return take, view.discrepancy < self.hysteresis * self.tau


def predicted_unsafe(model, observations: np.ndarray) -> np.ndarray:
    """A fitted classifier's P(class 1) per row (0 or 1 where it saw one class only)."""
    features = np.asarray(observations, dtype=float).reshape(len(observations), -1)
    classes = list(getattr(model, "classes_", [0, 1]))
    if 1 not in classes:
        return np.zeros(len(features))
    if len(classes) == 1:
        return np.ones(len(features))
    return np.asarray(model.predict_proba(features))[:, classes.index(1)]


@dataclass(frozen=True)
class EnsembleGate(Gate):
    """EnsembleDAgger's gate (Menda et al. 2019, Alg. 1): the learner acts only where its
    ensemble is sure (the members' action variance at most ``variance_threshold`` chi)
    and close to the supervisor (discrepancy at most ``discrepancy_threshold`` tau); the
    supervisor acts elsewhere, and hands back as soon as both hold again.

    The variance is the mean over action dimensions of the members' variance (continuous
    actions), or one minus the largest share of members that agree (discrete ones).

    Attributes:
        members: the fitted ensemble members (None before the first fit: then only the
            discrepancy gates).
    """

    variance_threshold: float = 0.05
    discrepancy_threshold: float = 0.5
    members: tuple = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_number("variance_threshold", self.variance_threshold)
        positive_number("discrepancy_threshold", self.discrepancy_threshold)

    def variance(self, observations: np.ndarray) -> np.ndarray:
        """The ensemble's disagreement per state (0 without members)."""
        if not self.members:
            return np.zeros(len(observations))
        return ensemble_variance(self.members, observations)

    def doubt(self, view):
        sure = self.variance(view.observations) <= self.variance_threshold
        close = view.discrepancy <= self.discrepancy_threshold
        take = ~(sure & close)
        return take, ~take


@dataclass(frozen=True)
class ThriftyGate(Gate):
    """ThriftyDAgger's gate (Hoque et al. 2021, Alg. 1): the supervisor takes over where
    the learner's ensemble is unsure (novelty, :func:`ensemble_variance`, above
    ``novelty_threshold`` delta_h) or its action is risky (``1 - Q(x, pi(x))`` above
    ``risk_threshold`` beta_h, Q the estimated probability of the task's success from
    taking the learner's action); it hands back where the learner's action is within
    ``tau`` of the supervisor's and the risk is at most beta_h again.

    Attributes:
        members: the fitted ensemble (None before the first fit: no novelty).
        risk_model: a regressor of Q on ``[x, a]`` (None before the first fit: no risk).
        bounds: (low, high) of a continuous action space: the learner's actions are
            clamped to them before Q sees them, as the executed actions it learned from
            were ((None, None): as they are).
    """

    novelty_threshold: float = math.inf
    risk_threshold: float = 1.0
    tau: float = 0.5
    members: tuple = field(default=(), compare=False, repr=False)
    risk_model: Any = field(default=None, compare=False, repr=False)
    bounds: tuple = field(default=(None, None), compare=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_number("tau", self.tau)
        if not self.novelty_threshold >= 0:
            raise ValueError(f"novelty_threshold must be >= 0, got {self.novelty_threshold!r}")
        probability("risk_threshold", self.risk_threshold)

    def novelty(self, observations: np.ndarray) -> np.ndarray:
        if not self.members:
            return np.zeros(len(observations))
        return ensemble_variance(self.members, observations)

    def risk(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``1 - Q(x, a)`` per row, Q clipped to [0, 1] (0 before any fit)."""
        if self.risk_model is None:
            return np.zeros(len(observations))
        low, high = self.bounds
        if low is not None:
            actions = np.clip(np.asarray(actions, float).reshape(len(observations), -1), low, high)
        features = state_actions(observations, actions)
        return 1.0 - np.clip(np.asarray(self.risk_model.predict(features), float), 0.0, 1.0)

    def doubt(self, view):
        risky = self.risk(view.observations, view.learner_actions) > self.risk_threshold
        novel = self.novelty(view.observations) > self.novelty_threshold
        return novel | risky, (view.discrepancy <= self.tau) & ~risky


def state_actions(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``[x, a]`` per row: a Q-function's features (a discrete action as its index)."""
    x = np.asarray(observations, dtype=float).reshape(len(observations), -1)
    return np.hstack([x, np.asarray(actions, dtype=float).reshape(len(x), -1)])


def ensemble_variance(members: Sequence[Any], observations: np.ndarray) -> np.ndarray:
    """The members' disagreement at each state: the mean per-dimension variance of their
    actions, or ``1 - max_a share(a)`` for discrete actions."""
    from dartil.learners import batch_free_predict

    predictions = np.stack([np.asarray(batch_free_predict(m, observations)) for m in members])
    n = len(observations)
    if np.issubdtype(predictions.dtype, np.integer):
        predictions = predictions.reshape(len(members), n)
        shares = [np.max(np.unique(column, return_counts=True)[1]) for column in predictions.T]
        return 1.0 - np.asarray(shares, float) / len(members)
    return predictions.reshape(len(members), n, -1).var(axis=0).mean(axis=1)


@dataclass(frozen=True)
class PersonGate(Gate):
    """A person who takes over (HG-DAgger's human gate): the supervisor's own
    ``takes_over(observations, envs) -> bools`` hook says per episode whether the person
    holds control at this step (:class:`dartil.teleop.KeyboardSupervisor` with its
    take-over key). They hand back when they let go."""

    def doubt(self, view):
        hook = getattr(view.supervisor, "takes_over", None)
        if not callable(hook):
            raise TypeError(
                f"PersonGate needs a supervisor with a takes_over(observations, envs) "
                f"hook (a person at the keyboard); {type(view.supervisor).__name__} has none"
            )
        take = np.asarray(hook(view.observations, view.envs), dtype=bool).reshape(-1)
        return take, ~take
