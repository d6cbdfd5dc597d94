"""The one learning loop behind every method (Algs. 1 and 2 of the paper).

For n = 0, 1, ..., N:

1. collect rollouts with the method's behaviour for iteration n: the initial
   demonstration(s) at n = 0, a batch of M rollouts at n >= 1;
2. label every visited state with the supervisor's intended action and aggregate;
3. fit a fresh learner theta_{n+1} on the aggregate;
4. evaluate it on ``eval_rollouts`` learner rollouts (reward, surrogate loss J);
5. if the method asks (DART), roll the learner out C more times for J_hat, which sets the
   next iteration's behaviour.

Each evaluated iteration (every one, unless ``Budget.evaluate_at`` says which) leaves one
:class:`dartil.results.IterationRecord` in ``run.history``.
:func:`dartil.train` makes a :class:`Loop` of a :class:`dartil.run_config.RunConfig`
and runs it on a backend.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.backends import Backend
from dartil.checkpoint import Checkpoint
from dartil.data import Dataset
from dartil.data.source import env_source
from dartil.envs.probe import horizon_of, make_env_factory, success_rule
from dartil.estimates import Measured
from dartil.learners import batch_free_predict, fit_learner
from dartil.learners.tabulated import tabulate as tabulated
from dartil.loop_state import Carried, LoopState
from dartil.methods import Behavior, GateFit, Method, Transitions
from dartil.noise import SurrogateEstimate, uniform_noise
from dartil.results import (
    InteractionTally,
    IterationRecord,
    normalization_rule,
    normalize,
)
from dartil.rollout import (
    Actor,
    Purpose,
    RolloutBatch,
    RolloutRequest,
    action_space_of,
    episode_seeds,
    subsample_steps,
)
from dartil.run_config import Budget, DataOptions, RunConfig
from dartil.supervisors import Supervisor
from dartil.tracking import Hooks, IterationTimes, RunStart

__all__ = ["EnvFacts", "Loop"]


@dataclass(frozen=True)
class EnvFacts:
    """What the env says about itself, probed once: its maker, actions, T and success."""

    factory: Callable[[], gym.Env]
    action_space: gym.Space
    horizon: int
    success: Callable[[np.ndarray], float]
    observation_space: gym.Space
    source: dict | None = None  # (env_source: where its data comes from)

    @classmethod
    def probe(cls, env: str | Callable[[], gym.Env], supervisor: Any = None) -> EnvFacts:
        """The env's facts, from one instance; a ``supervisor`` with a ``check_env(env)``
        hook (an expert, which knows its spaces) checks it too, before any work."""
        factory = make_env_factory(env)
        probe = factory()
        if not isinstance(probe, gym.Env):
            raise TypeError(f"the env factory {factory!r} returned {probe!r}, not a gymnasium.Env")
        try:
            check = getattr(supervisor, "check_env", None)
            if callable(check):
                check(probe)
            return cls(
                factory,
                action_space_of(probe.action_space),
                horizon_of(probe),
                success_rule(probe),
                probe.observation_space,
                env_source(probe),
            )
        finally:
            probe.close()


def _same_behavior(a: Behavior, b: Behavior) -> bool:
    """Whether two behaviours collect alike: the same beta and the same noise, to the
    byte (a DART's noise is remade from one estimate at each iteration)."""
    import pickle

    if a.beta != b.beta or type(a.noise) is not type(b.noise):
        return False
    try:
        return pickle.dumps(a.noise) == pickle.dumps(b.noise)
    except Exception:  # (a noise that does not pickle: taken as another)
        return False


def _aggregate(data_dir, initial_data: Dataset | None, task: EnvFacts) -> Dataset:
    """The run's aggregate: empty, or the given data as iteration -1."""
    dataset = Dataset(data_dir)
    dataset.source = task.source
    if initial_data is None:
        return dataset
    if not len(initial_data):
        raise ValueError("initial_data is empty")
    initial_data.check_fits(task.observation_space, task.action_space, source=task.source)
    dataset.append_episodes(initial_data, iteration=-1)
    return dataset


class Clock:
    """The seconds of one iteration's parts, as :class:`dartil.tracking.IterationTimes`
    names them: ``collect`` (the training rollouts, their labels included), ``label``
    (the supervisor's labelling calls within them), ``fit``, ``estimate`` (DART's
    estimation rollouts and its estimate) and ``evaluate``."""

    PARTS = ("collect", "label", "fit", "estimate", "evaluate")

    def __init__(self) -> None:
        self.spent = dict.fromkeys(self.PARTS, 0.0)

    @contextlib.contextmanager
    def part(self, name: str):
        started = time.perf_counter()
        try:
            yield
        finally:
            self.spent[name] += time.perf_counter() - started

    def move(self, source: str, to: str, share: float) -> None:
        """Move ``share`` of ``source``'s seconds to ``to`` (a call that did both)."""
        moved = self.spent[source] * share
        self.spent[source] -= moved
        self.spent[to] += moved


@dataclass
class Loop:
    """The iterations of one :func:`dartil.train` call, and the state they carry.

    ``config`` is the run's, its method bound to the env's action space (and its
    supervisor unclipped under ``raw_actions``)."""

    task: EnvFacts
    config: RunConfig
    callbacks: tuple = ()
    checkpoint: Checkpoint | None = None
    #: Where the rollouts run (set by :func:`dartil.train`).
    collector: Backend | None = field(default=None, init=False)
    #: Whether a callback stopped the run early.
    stopped: bool = field(default=False, init=False)
    #: What the iterations carry (:class:`dartil.loop_state.Carried`): the aggregate, the
    #: fitted learner, DART's estimate, the counts, the returns, the gate.
    carried: Carried = field(default_factory=Carried, init=False)
    #: What the rollouts ask: the fitted learner, or its table.
    policy: Any = field(default=None, init=False)
    #: Training batches collected ahead, by iteration (:meth:`training_rollouts`).
    ahead: dict = field(default_factory=dict, init=False, repr=False)
    #: The held-out supervisor rollouts (``Budget.supervisor_rollouts``), recorded.
    supervisor_set: RolloutBatch | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.carried = Carried(normalization=self.config.normalization)
        self.carried.interaction = InteractionTally()

    # The run's parts, as its config names them.
    @property
    def supervisor(self) -> Supervisor:
        return self.config.supervisor

    @property
    def learner(self) -> Any:
        return self.config.learner

    @property
    def method(self) -> Method:
        return self.config.method

    @property
    def budget(self) -> Budget:
        return self.config.budget

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def data(self) -> DataOptions:
        return self.config.data

    def rollouts(
        self,
        iteration: int,
        purpose: Purpose,
        count: int,
        behavior: Behavior,
        learner,
        record: bool = False,
    ) -> RolloutBatch:
        seeds = episode_seeds(self.seed, iteration, purpose, count)
        return self.collector.rollouts(self.request(seeds, behavior, learner, record))

    def request(self, seeds, behavior: Behavior, learner, record: bool = False):
        """The rollout request of episodes ``seeds`` under ``behavior``."""
        return RolloutRequest(
            seeds,
            behavior,
            self.task.horizon,
            self.task.action_space,
            learner=learner,
            record=record,
            clip_supervisor=self.data.clip_supervisor,
            raw_actions=self.data.raw_actions,
        )

    def run(self) -> list[IterationRecord]:
        """Every iteration (those after a checkpoint's last one, when there is one)."""
        data_dir = self.data.resolved_dir
        state = self.checkpoint.resume(data_dir) if self.checkpoint is not None else None
        if state is None:
            self.start(_aggregate(self.data.data_dir, self.data.initial_data, self.task))
            history, timing, first = [], [], 0
        else:
            history, timing = self.restore(state, data_dir)
            first = state.iteration + 1
        hooks = Hooks(self.callbacks)
        hooks.start(RunStart(self.method.name, self.budget.records, len(history)))
        stopped, n = False, first - 1
        unrecorded = dict.fromkeys((*Clock.PARTS, "total"), 0.0)  # (not yet recorded)
        try:
            for record, times in zip(history, timing, strict=True):  # trackers see the
                stopped = hooks.each(record, times) or stopped  # whole run, resumed or not
            for n in range(first, self.budget.iterations + 1):
                if stopped:
                    break
                started = time.perf_counter()
                record, parts = self.iteration(n)
                # (an unrecorded iteration's time goes to the next record's; not
                # checkpointed: a resumed run's next record lacks the seconds before it)
                parts = {**parts, "total": time.perf_counter() - started}
                unrecorded = {name: unrecorded[name] + parts[name] for name in unrecorded}
                if record is not None:
                    times = IterationTimes(**unrecorded)
                    unrecorded = dict.fromkeys(unrecorded, 0.0)
                    history.append(record)
                    timing.append(times)
                if self.checkpoint is not None:
                    self.checkpoint.save(self.state(n, history, timing, data_dir))
                if record is not None:
                    hooks.fitted(record, self.policy)
                    stopped = hooks.each(record, times)
        finally:
            hooks.end(history, stopped)
        self.stopped = stopped and n < self.budget.iterations
        return history

    def start(self, dataset: Dataset) -> None:
        self.carried.dataset = dataset
        if self.method.keeps_transitions:  # (every training step, for the gate's fit)
            self.carried.interaction.transitions = Transitions()
        self.carried.demonstrations = dataset.n_episodes  # the given data's episodes count
        self.carried.supervisor_return = _supervisor_return(self)
        self.carried.normalization = self.normalization_rule()
        if self.carried.normalization == "random":
            self.carried.random_return = _random_return(self)
        self.hold_out_supervisor()

    def hold_out_supervisor(self) -> None:
        """The noise-free supervisor's ``Budget.supervisor_rollouts`` held-out rollouts
        (their own seeds: the same on a resumed run), kept for the learner's loss on the
        supervisor's distribution (:meth:`supervisor_loss_rate`)."""
        count = self.budget.supervisor_rollouts
        if not count:
            return
        self.supervisor_set = self.rollouts(
            0, Purpose.HELD_OUT, count, Behavior(), None, record=True
        )

    def supervisor_loss_rate(self) -> float:
        """The fitted learner's J / T on the held-out supervisor rollouts, J as the
        collector tallies it on the learner's own (:meth:`dartil.noise.Noise.tally`, step
        by step; the learner's actions clipped to the bounds, or raw under
        ``raw_actions``); NaN without them."""
        held = self.supervisor_set
        if held is None:
            return math.nan
        noise = Behavior().noise_in(self.task.action_space)
        raw = batch_free_predict(self.policy, held.observations)
        predicted = noise.check(raw, len(held.labels), "learner", held.episodes)
        if not self.data.raw_actions:
            predicted = noise.executable(predicted)
        tally = noise.tally(held.n_episodes)
        for t in np.unique(held.steps):  # (each step's episodes once, as collect adds them)
            rows = held.steps == t
            tally.add(held.episodes[rows], predicted[rows], held.labels[rows])
        losses = tally.fields()["losses"]
        return float(np.mean(losses / np.maximum(held.lengths, 1)))

    def state(self, n: int, history: list, timing: list, data_dir: str | None) -> LoopState:
        """What iteration n + 1 needs: the checkpoint's content."""
        carried = self.carried
        kept = replace(
            carried,
            held_out=list(carried.held_out),
            actor=None if carried.actor is self.policy else carried.actor,  # (None: the fit)
            interaction=replace(carried.interaction),
        )
        return LoopState(n, list(history), kept, data_dir, tuple(timing))

    def restore(self, state: LoopState, data_dir: str | None) -> tuple[list, list]:
        """Go on from a checkpoint's state; its history and the times of its iterations,
        as replayed (:class:`dartil.tracking.IterationTimes`)."""
        if state.data_dir != data_dir:
            raise ValueError(
                f"the checkpoint in {self.checkpoint.directory} keeps its aggregate in "
                f"data_dir={state.data_dir!r}, not {data_dir!r}: pass the same data_dir"
            )
        carried = self.carried = replace(state.carried)
        carried.held_out = list(carried.held_out)
        carried.interaction = replace(carried.interaction or InteractionTally())
        self.policy = carried.fitted  # (None: a checkpoint saved before the first fit)
        if self.data.tabulate and carried.fitted is not None:
            self.policy = tabulated(carried.fitted, self.task.observation_space)
        carried.actor = self.policy if carried.actor is None else carried.actor
        self.hold_out_supervisor()  # (recollected: its seeds are its own)
        unknown = IterationTimes(math.nan, math.nan, math.nan, math.nan)
        timing = list(state.times)  # (empty in a LoopState pickled before it had times)
        timing += [unknown] * (len(state.history) - len(timing))
        return list(state.history), [replace(t, replayed=True) for t in timing]

    def normalization_rule(self) -> str:
        """``"supervisor"`` or ``"random"``: the rule ``"auto"`` resolves to here."""
        return normalization_rule(self.carried.normalization, self.carried.supervisor_return)

    def iteration(self, n: int) -> tuple[IterationRecord | None, dict[str, float]]:
        """Collect, aggregate, fit, evaluate and (DART) estimate: iteration n's record
        (None where n is not evaluated: ``Budget.evaluate_at``), and the seconds of its
        parts (:class:`Clock`). A learner is fitted where n is evaluated or the method
        needs one to collect n + 1 (:meth:`Method.needs_fit_after`)."""
        clock = Clock()
        behavior = self.method.behavior(n, self.carried.estimate)
        if behavior.gate is not None and self.carried.gate is not None:
            behavior = replace(behavior, gate=self.carried.gate)  # (its models as last fitted)
        if n == 0 and behavior.needs_learner:
            raise ValueError(
                f"{self.method.name} lets the learner act at iteration 0, before any fit"
            )
        if behavior.needs_learner and self.carried.actor is None:
            raise ValueError(
                f"{self.method.name} lets the learner act at iteration {n}, but its "
                f"needs_fit_after({n - 1}) said no learner was needed: none was fitted"
            )
        count = self.budget.rollouts(n)
        learner = self.carried.actor if behavior.needs_learner else None
        with clock.part("collect"):
            if count:
                collected = self.training_rollouts(n, behavior, learner)
                clock.spent["label"] += collected.labelling_seconds
                batch = self.hold_out(n, self.labelled(collected))
                levels = {"beta": behavior.beta, **behavior.levels}
                self.carried.dataset.add(batch, n, levels)
        # (on disk with data_dir: the batch's frames need not stay in memory)
        self.carried.demonstrations += count
        # The learner's random_state derives from the root seed and n.
        learner_seed = int(np.random.SeedSequence(self.seed, spawn_key=(n, 9)).generate_state(1)[0])
        # (a method may keep its learner: DART's freeze, a refit schedule)
        evaluated = self.budget.evaluates(n)
        refit = self.fits_after(n) and (n == 0 or self.method.refits(n, self.carried.estimate))
        with clock.part("fit"):
            if refit:
                self.fit(n, learner_seed)
                if n == 0 or self.method.updates_actor(n):
                    self.carried.actor = self.policy
                if self.method.gated:
                    self.carried.gate = self.method.fit_gate(self.gate_fit(n))
        estimating = refit and n < self.budget.iterations and self.method.estimates_after(n)
        source = self.method.estimation if estimating else None
        c = source.extra_rollouts if source is not None else 0
        evaluation, extra = None, None
        if evaluated or (source is not None and source.reads_evaluation):
            evaluation, extra = self.evaluate_and_estimate(n, behavior, c, clock)
        elif c:
            with clock.part("estimate"):
                extra = self.estimation_only(n, behavior, c)
        self.carried.extra_rollouts += c
        if source is not None:  # (else the last estimate stays, and the behaviour it set)
            measured = Measured(
                extra, evaluation, self.held_out_estimate, self.carried.estimate, self.task.horizon
            )
            with clock.part("estimate"):
                self.carried.estimate = source.estimate(measured)
        if not evaluated:
            return None, clock.spent
        return self.record(n, behavior, evaluation, source is not None), clock.spent

    def labelled(self, batch: RolloutBatch) -> RolloutBatch:
        """The steps of a training batch that join the aggregate: all of them, or, for
        a gated method, the supervisor's segments (its takeovers, learner steps and
        failure steps counted first)."""
        self.carried.interaction.add(batch)
        if not self.method.gated:
            return batch
        return batch.steps_of(batch.actors == Actor.SUPERVISOR)

    def gate_fit(self, n: int) -> GateFit:
        """What a gated method fits its gate on after iteration n's fit."""
        seed = int(np.random.SeedSequence(self.seed, spawn_key=(n, 14)).generate_state(1)[0])
        return GateFit(
            self.carried.dataset.observations,
            self.carried.dataset.labels,
            self.carried.dataset.trajectory_ids,
            self.learner,
            self.carried.fitted,
            seed,
            self.carried.interaction.transitions,
            self.task.success,
            self.task.action_space,
        )

    def fits_after(self, n: int) -> bool:
        """Whether iteration n asks for a fit (where it is evaluated, or where the method
        needs a learner to collect n + 1)."""
        return self.budget.evaluates(n) or (
            n < self.budget.iterations and self.method.needs_fit_after(n)
        )

    def training_rollouts(self, n: int, behavior: Behavior, learner) -> RolloutBatch:
        """Iteration n's training rollouts. Where no fit comes between n and the
        iterations after it, and they collect as n does without a learner (BC, fixed
        noise, DART between its updates), they are collected with n as one batch, which
        the backend's workers share; each iteration then takes its own episodes, the
        same as a call of its own gives (each episode's seeds are its own)."""
        if n in self.ahead:
            return self.ahead.pop(n)
        stretch = [n] if learner is not None else self.off_policy_stretch(n, behavior)
        counts = [self.budget.rollouts(k) for k in stretch]
        seeds = [
            seed
            for k, c in zip(stretch, counts, strict=True)
            for seed in episode_seeds(self.seed, k, Purpose.TRAIN, c)
        ]
        batch = self.collector.rollouts(self.request(seeds, behavior, learner, record=True))
        if len(stretch) == 1:
            return batch
        first = 0
        for k, c in zip(stretch, counts, strict=True):
            part = batch.episodes_of(range(first, first + c))
            # (the labels were paid now, with this collection: n's, not the later ones')
            self.ahead[k] = replace(part, label_seconds=np.zeros(part.n_episodes))
            first += c
        own = self.ahead.pop(n)
        return replace(
            own,
            label_seconds=np.full(own.n_episodes, batch.labelling_seconds / max(own.n_episodes, 1)),
        )

    def off_policy_stretch(self, n: int, behavior: Behavior) -> list[int]:
        """n and the iterations after it that collect as n does, with no fit between."""
        stretch = [n]
        while stretch[-1] < self.budget.iterations and not self.fits_after(stretch[-1]):
            following = self.method.behavior(stretch[-1] + 1, self.carried.estimate)
            if following.needs_learner or not _same_behavior(following, behavior):
                break
            stretch.append(stretch[-1] + 1)
        return stretch

    def estimation_only(self, n: int, behavior: Behavior, c: int) -> RolloutBatch | None:
        """DART's ``c`` estimation rollouts after n's fit, in a call of their own (None for
        ``c = 0``): where n is not evaluated, or where they and the evaluation do not share
        a behaviour (their seeds are their own: the same episodes either way)."""
        if not c:
            return None
        estimating = self.method.estimation_behavior(behavior)
        return self.rollouts(n, Purpose.ESTIMATE, c, estimating, self.policy)

    def hold_out(self, n: int, batch: RolloutBatch) -> RolloutBatch:
        """The steps of a training batch the aggregate keeps (all of them, or every
        ``subsample``-th of each episode from a random offset); the others are held out,
        per episode, in ``carried.held_out``."""
        if self.data.subsample is None:
            return batch
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(n, 11)))
        kept = subsample_steps(batch, self.data.subsample, rng)
        held = batch.steps_of(~kept)
        for e in range(batch.n_episodes):
            rows = held.episodes == e
            self.carried.held_out.append((held.observations[rows], held.labels[rows]))
        return batch.steps_of(kept)

    def held_out_estimate(self, window: int) -> SurrogateEstimate:
        """The fitted learner's errors on the held-out steps of the last ``window``
        demonstrations: per demonstration J = sum |e|^2 and sum e e^T (so Sigma_hat is
        the mean over them of (1/T_c) sum e e^T, the authors' ``sample_covariance_trajs``)."""
        if not self.carried.held_out:
            raise ValueError(
                "estimate_on='held-out' (HeldOutSteps) needs held-out steps: train with "
                "subsample= (the "
                "steps of each demonstration that the aggregate does not keep)"
            )
        losses, lengths, outer = [], [], []
        for observations, labels in self.carried.held_out[-window:]:
            errors = np.asarray(self.carried.fitted.predict(observations), dtype=float)
            errors = errors.reshape(len(labels), -1) - np.asarray(labels, float).reshape(
                len(labels), -1
            )
            losses.append(float(np.sum(errors**2)))
            lengths.append(len(labels))
            outer.append(errors.T @ errors)
        return SurrogateEstimate(
            np.asarray(losses),
            np.asarray(lengths),
            self.task.horizon,
            error_outer=np.asarray(outer),
        )

    def fit(self, n: int, learner_seed: int) -> None:
        """A fresh learner fitted on the aggregate (its table too, where it tabulates)."""
        # (checkpointed: a long fit saves its progress, so a resumed run goes on inside it)
        fitting = (
            contextlib.nullcontext() if self.checkpoint is None else self.checkpoint.fitting(n)
        )
        with fitting:
            self.carried.fitted = fit_learner(
                self.learner,
                self.carried.dataset.observations,
                self.carried.dataset.labels,
                learner_seed,
                self.carried.fitted,
                groups=self.carried.dataset.trajectory_ids,
            )
        self.policy = self.carried.fitted
        if self.data.tabulate:
            self.policy = tabulated(self.carried.fitted, self.task.observation_space)

    def evaluate_and_estimate(
        self, n: int, behavior: Behavior, c: int, clock: Clock
    ) -> tuple[RolloutBatch, RolloutBatch | None]:
        """The evaluation rollouts and DART's ``c`` estimation rollouts of iteration n
        (None for ``c = 0``: no estimate after this iteration), their seconds on ``clock``.

        Where both are the learner's own rollouts (Alg. 2's policy evaluation), they run as
        one lockstep batch (one call's set-up, steps shared), each episode with its own
        seed, so each part is what a call of its own would give
        (:meth:`dartil.rollout.RolloutBatch.episodes_of`); its seconds are shared by the
        parts' steps."""
        evaluating = Behavior(beta=0.0)
        estimating = self.method.estimation_behavior(behavior) if c else None
        count = self.budget.eval_rollouts
        if estimating != evaluating:
            with clock.part("evaluate"):
                evaluation = self.rollouts(n, Purpose.EVALUATE, count, evaluating, self.policy)
            if not c:
                return evaluation, None
            with clock.part("estimate"):
                return evaluation, self.estimation_only(n, behavior, c)
        seeds = [
            *episode_seeds(self.seed, n, Purpose.EVALUATE, count),
            *episode_seeds(self.seed, n, Purpose.ESTIMATE, c),
        ]
        with clock.part("evaluate"):
            both = self.collector.rollouts(self.request(seeds, evaluating, self.policy))
        evaluation, extra = (
            both.episodes_of(range(count)),
            both.episodes_of(range(count, count + c)),
        )
        clock.move("evaluate", "estimate", len(extra.steps) / max(len(both.steps), 1))
        return evaluation, extra

    def record(
        self, n: int, behavior: Behavior, evaluation: RolloutBatch, estimated: bool = True
    ) -> IterationRecord:
        reward = float(evaluation.returns.mean())
        levels = behavior.levels
        return IterationRecord(
            iteration=n,
            demonstrations=self.carried.demonstrations,
            extra_rollouts=self.carried.extra_rollouts,
            samples=len(self.carried.dataset),
            beta=behavior.beta,
            epsilon=levels["epsilon"],
            reward=reward,
            reward_std=float(evaluation.returns.std()),
            normalized_reward=normalize(
                reward, self.carried.supervisor_return, self.carried.random_return
            ),
            surrogate_loss=float(evaluation.losses.mean()),
            surrogate_loss_rate=float(
                (evaluation.losses / np.maximum(evaluation.lengths, 1)).mean()
            ),
            estimated_loss=self.carried.estimate.j_hat if estimated else math.nan,
            noise_trace=levels["noise_trace"],
            success_rate=self.task.success(evaluation.returns),
            deviation_rate=levels["deviation_rate"],
            interventions=self.carried.interaction.interventions,
            robot_steps=self.carried.interaction.robot_steps,
            failure_steps=self.carried.interaction.failure_steps,
            supervisor_loss_rate=self.supervisor_loss_rate(),
        )


def _supervisor_return(loop: Loop) -> float:
    """The deterministic supervisor's expected return: exact if it can say, else sampled."""
    exact = getattr(loop.supervisor, "expected_return", None)
    if callable(exact):
        return float(exact(loop.task.horizon))
    batch = loop.rollouts(0, Purpose.REFERENCE, loop.budget.eval_rollouts, Behavior(), None)
    return float(batch.returns.mean())


def _random_return(loop: Loop) -> float:
    """A uniformly random policy's expected return, sampled like the supervisor's."""
    behavior = Behavior(beta=1.0, noise=uniform_noise(loop.task.action_space))
    batch = loop.rollouts(0, Purpose.BASELINE, loop.budget.eval_rollouts, behavior, None)
    return float(batch.returns.mean())
