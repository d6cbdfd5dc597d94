"""Rollouts collected in lockstep batches.

All the episodes of a batch advance one time step together: the supervisor and the
learner are each asked once per step for the actions of every active episode, which is
what keeps a rollout cheap when the learner is a scikit-learn model or a CNN. Episodes
end when their env terminates or truncates, or after ``horizon`` steps.

Seeds. Every episode owns a :class:`numpy.random.SeedSequence` derived from (root seed,
iteration, purpose, episode index) by :func:`episode_seeds`. It seeds the env's reset and
the episode's own noise stream (the beta coin and the eps-greedy or Gaussian draws,
pre-drawn at reset), so an episode's trajectory does not depend on which other episodes share its
batch, nor, later, on which worker runs it.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.envs.lockstep import StepError, batch_stepper
from dartil.gates import GateView
from dartil.learners import batch_free_predict
from dartil.methods import Behavior
from dartil.noise import Noise, choose_supervisor, noise_free
from dartil.supervisors import Supervisor, as_supervisor

__all__ = [
    "Actor",
    "Purpose",
    "RolloutBatch",
    "RolloutError",
    "RolloutRequest",
    "action_space_of",
    "collect",
    "episode_seeds",
    "filmed_rollout",
    "merge",
]


class Actor(enum.IntEnum):
    """Who chose the executed action at a step."""

    SUPERVISOR = 0
    LEARNER = 1


_SUPERVISOR, _LEARNER = int(Actor.SUPERVISOR), int(Actor.LEARNER)  # plain ints: fast in np.where


class Purpose(enum.IntEnum):
    """Why rollouts are collected; part of every episode's seed."""

    TRAIN = 0  # supervisor-labelled data for the aggregate
    ESTIMATE = 1  # DART's C learner rollouts for J_hat
    EVALUATE = 2  # the reported reward and surrogate loss
    REFERENCE = 3  # the deterministic supervisor's return, when it has no exact one
    BASELINE = 4  # a uniformly random policy's return, for the "random" normalisation
    HELD_OUT = 5  # the noise-free supervisor's held-out rollouts (supervisor_loss_rate)


def episode_seeds(
    root: int, iteration: int, purpose: Purpose, count: int, start: int = 0
) -> list[np.random.SeedSequence]:
    """SeedSequences for episodes ``start .. start + count - 1`` of one (iteration, purpose)."""
    return [
        np.random.SeedSequence(root, spawn_key=(iteration, int(purpose), episode))
        for episode in range(start, start + count)
    ]


@dataclass
class RolloutBatch:
    """The steps of a batch of episodes, flattened in time-major order.

    Per step: ``observations`` (only when recorded), ``labels`` (the supervisor's intended
    action), ``actions`` (the executed action), ``actors`` (:class:`Actor`), ``episodes``
    (index within the batch), ``steps`` (t), ``rewards``, ``terminated`` and ``truncated``
    (True also where dartil's horizon T, not the env, cut the episode) and ``infos`` (the
    env's per-step ``info`` entries that are numbers or booleans at every step of the
    batch, one array per key; only when recorded). Per episode: ``returns``, ``lengths``,
    ``losses`` (J, the steps where the learner's action differs from the supervisor's;
    NaN where the learner was not queried), ``reset_seeds`` (the seed each env was reset
    with), ``final_observations`` (the observation after the last step, so an episode
    of T actions has T + 1 observations; only when recorded), and under a gate
    (:mod:`dartil.gates`) ``interventions`` (the supervisor's takeovers) and
    ``failure_steps`` (the steps its safety rule fired; None without one). For continuous actions
    labels and actions are ``(steps, d)`` floats, J is the sum of squared errors
    ``|pi_theta(x) - pi*(x)|^2``, and ``error_outer`` holds per episode the sum of
    ``e e^T`` over its steps (``(E, d, d)``; None for discrete actions or when the learner
    was not queried).
    """

    observations: np.ndarray | None
    labels: np.ndarray
    actions: np.ndarray
    actors: np.ndarray
    episodes: np.ndarray
    steps: np.ndarray
    returns: np.ndarray
    lengths: np.ndarray
    losses: np.ndarray
    error_outer: np.ndarray | None = None
    rewards: np.ndarray | None = None
    terminated: np.ndarray | None = None
    truncated: np.ndarray | None = None
    infos: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    reset_seeds: np.ndarray | None = None
    final_observations: np.ndarray | None = None
    interventions: np.ndarray | None = None
    failure_steps: np.ndarray | None = None
    #: Per episode, the seconds of the supervisor's labelling calls (each lockstep
    #: call's time shared equally by the episodes it labelled): wall time, so not data.
    label_seconds: np.ndarray | None = dataclasses.field(default=None, compare=False)

    @property
    def n_episodes(self) -> int:
        return len(self.returns)

    def episodes_of(self, chosen: Sequence[int] | np.ndarray) -> RolloutBatch:
        """Episodes ``chosen`` (indices into this batch, ascending) alone, numbered 0, 1,
        ...: what one :func:`collect` of just those episodes gives, since an episode's
        trajectory does not depend on the others in its batch."""
        chosen = np.asarray(chosen, dtype=np.int64)
        renumbered = np.full(self.n_episodes, -1, dtype=np.int64)
        renumbered[chosen] = np.arange(len(chosen))
        kept = renumbered[self.episodes] >= 0

        def of_steps(values):
            return None if values is None else values[kept]

        def of_episodes(values):
            return None if values is None else values[chosen]

        fields = {name: of_steps(getattr(self, name)) for name in _STEP_FIELDS}
        fields["episodes"] = renumbered[self.episodes[kept]]
        return RolloutBatch(
            **fields,
            **{name: of_episodes(getattr(self, name)) for name in _EPISODE_FIELDS},
            infos={key: values[kept] for key, values in self.infos.items()},
            label_seconds=of_episodes(self.label_seconds),
        )

    def steps_of(self, kept: np.ndarray) -> RolloutBatch:
        """The same episodes with only the steps where ``kept`` (a boolean per step) is
        True: the per-episode fields (returns, lengths, J, seeds) stay the episodes'."""
        kept = np.asarray(kept, dtype=bool)
        fields = {
            name: None if getattr(self, name) is None else getattr(self, name)[kept]
            for name in _STEP_FIELDS
        }
        return RolloutBatch(
            **fields,
            **{name: getattr(self, name) for name in _EPISODE_FIELDS},
            infos={key: values[kept] for key, values in self.infos.items()},
            label_seconds=self.label_seconds,
        )

    @property
    def labelling_seconds(self) -> float:
        """The seconds the supervisor's labelling calls took (0 where not measured)."""
        return 0.0 if self.label_seconds is None else float(np.sum(self.label_seconds))


def subsample_steps(batch: RolloutBatch, every: int, rng: np.random.Generator) -> np.ndarray:
    """Per step, whether it is kept: every ``every``-th step of each episode from a random
    offset in [0, every) (the authors' MuJoCo ``utils.filter_data``: 50 of T = 500)."""
    offsets = rng.integers(0, every, batch.n_episodes)
    return (np.asarray(batch.steps) - offsets[batch.episodes]) % every == 0


class RolloutError(RuntimeError):
    """A supervisor, learner or env raised while collecting; names the episode.

    It carries only a message (the original exception's type, text and traceback), so it
    crosses process and Ray boundaries intact.
    """


def _rows(observations, i: int):
    """Row ``i`` (kept as a batch of one) of an array, or of a dict or tuple of arrays."""
    if isinstance(observations, dict):
        return {key: _rows(value, i) for key, value in observations.items()}
    if isinstance(observations, tuple):
        return tuple(_rows(value, i) for value in observations)
    return observations[i : i + 1]


def _culprit(call, observations: np.ndarray, envs: Sequence[gym.Env], episodes) -> int | None:
    """The first episode on which ``call`` raises alone (None if none does)."""
    for i, env in enumerate(envs):
        try:
            call(_rows(observations, i), [env])
        except Exception:
            return int(episodes[i])
    return None


def _ask(who: str, call, observations, envs, episodes, t: int, find_culprit: bool = True):
    """``call(observations, envs)``, turning an exception into a RolloutError naming its
    episode (found by asking again one episode at a time, unless ``find_culprit`` is
    False: a call that keeps state per episode, a gate's, is not asked twice)."""
    try:
        return call(observations, envs)
    except Exception as error:
        import traceback

        culprit = _culprit(call, observations, envs, episodes) if find_culprit else None
        listed = ", ".join(str(int(e)) for e in episodes)
        one = culprit if culprit is not None else (listed if len(episodes) == 1 else None)
        where = f"episode {one}" if one is not None else f"episodes {listed}"
        raise RolloutError(
            f"the {who} raised {type(error).__name__}: {error} at step {t} of {where}\n"
            + "".join(traceback.format_exception(error))
        ) from error


def action_space_of(action_space: gym.Space | int) -> gym.Space:
    """The action space a collector works in: a Discrete, a 1-d Box, or an int K."""
    if isinstance(action_space, bool):
        raise TypeError(f"action_space must be a Discrete or a Box, got {action_space!r}")
    if isinstance(action_space, int | np.integer):
        if action_space < 1:
            raise ValueError(f"action_space (K) must be a positive integer, got {action_space}")
        return gym.spaces.Discrete(int(action_space))
    noise_free(action_space)  # refuses what no noise family acts on, naming the space
    return action_space


@dataclass(frozen=True, eq=False)
class RolloutRequest:
    """One collection call, passed whole from the training loop through a backend to
    :func:`collect`.

    Attributes:
        seeds: one SeedSequence per episode (:func:`episode_seeds`).
        behavior: who acts, and the noise on the supervisor's actions.
        horizon: T, the step cap.
        action_space: the env's action space: ``Discrete(K)`` (or just K) or a 1-d
            ``Box``, whose bounds clip noisy and learner actions before they execute.
        learner: the fitted learner, or None when ``behavior.beta == 1`` and no surrogate
            loss is wanted.
        record: keep the observations (training data); False for evaluation.
        episode_ids: the episodes' indices in their whole batch, for error messages and
            for :func:`merge` (default 0, 1, ...).
        clip_supervisor: clip a continuous supervisor's out-of-bounds actions to the
            bounds (the clipped action is then the label), rather than refuse them.
        raw_actions: the authors' MuJoCo convention (BerkeleyAutomation/DART 0e527fa,
            ``supervisor.py:11-14``, ``statistics.py:120-122``): the label is the
            supervisor's raw action, out of bounds or not; the noise is added to it; only
            what reaches the env is clamped to the bounds. The learner's raw action is
            what J compares with the label, and is clamped when it acts.
    """

    seeds: tuple[np.random.SeedSequence, ...]
    behavior: Behavior
    horizon: int
    action_space: gym.Space
    learner: Any | None = None
    record: bool = True
    episode_ids: np.ndarray | None = None
    clip_supervisor: bool = False
    raw_actions: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "seeds", tuple(self.seeds))
        object.__setattr__(self, "action_space", action_space_of(self.action_space))
        ids = np.arange(len(self.seeds)) if self.episode_ids is None else self.episode_ids
        object.__setattr__(self, "episode_ids", np.asarray(ids))

    @property
    def n_episodes(self) -> int:
        return len(self.seeds)

    def split(self, parts: int) -> list[RolloutRequest]:
        """The episodes dealt round-robin into at most ``parts`` requests.

        Dealing (not cutting into contiguous runs) spreads long and short episodes evenly,
        so the workers finish together.
        """
        parts = max(1, min(parts, self.n_episodes))
        return [
            dataclasses.replace(
                self,
                seeds=[self.seeds[i] for i in chunk],
                episode_ids=self.episode_ids[chunk],
            )
            for chunk in (np.arange(k, self.n_episodes, parts) for k in range(parts))
        ]

    def with_learner(self, learner: Any | None) -> RolloutRequest:
        return dataclasses.replace(self, learner=learner)


def collect(
    envs: Sequence[gym.Env], supervisor: Supervisor, request: RolloutRequest
) -> RolloutBatch:
    """Roll out the episodes of ``request`` in lockstep, episode i in ``envs[i]``.

    The supervisor labels every visited state (and acts where the behaviour says so); the
    learner, when the request has one, is queried at every step for the surrogate loss.
    """
    n_episodes = request.n_episodes
    if len(envs) < n_episodes:
        raise ValueError(f"collect needs {n_episodes} envs, got {len(envs)}")
    if request.behavior.needs_learner and request.learner is None:
        raise ValueError(f"behaviour {request.behavior} lets the learner act, but learner is None")
    noise = request.behavior.noise_in(request.action_space)
    reset_seeds = np.array([_reset_seed(seed) for seed in request.seeds], dtype=np.int64)
    first = _reset(envs, reset_seeds, request.episode_ids)
    _announce(supervisor, envs, request.episode_ids, reset_seeds)
    coins, draws = _randomness(request.seeds, request.horizon, noise)
    tally = noise.tally(n_episodes) if request.learner is not None else None
    run = _Lockstep(envs, supervisor, request, noise, tally, _Observer(envs[0]))
    run.reset_seeds = reset_seeds
    try:
        # Simulator observations need no finiteness scan (a third of a small predict);
        # this covers a scikit-learn supervisor's inputs too, which are the same ones.
        import sklearn  # (here: `import dartil` stays quick without it)

        with sklearn.config_context(assume_finite=True):
            run.roll(first, coins, draws)
    finally:
        if run.stepper is not None:
            run.stepper.close()
    losses = {"losses": np.full(n_episodes, np.nan), "error_outer": None}
    return run.batch(**(tally.fields() if tally is not None else losses))


def _reset_seed(seed: np.random.SeedSequence) -> int:
    """The integer an episode's env is reset with."""
    return int(seed.generate_state(1)[0])


def _announce(supervisor, envs: Sequence[gym.Env], names: np.ndarray, seeds: np.ndarray):
    """Tell a supervisor with an ``episode_start(episode, env, seed)`` hook that each
    episode starts (``seed``: the int its env was reset with)."""
    hook = getattr(supervisor, "episode_start", None)
    if not callable(hook):
        return
    for env, name, seed in zip(envs, names, seeds, strict=False):
        try:
            hook(int(name), env, int(seed))
        except Exception as error:
            raise RolloutError(
                f"the supervisor's episode_start raised {type(error).__name__}: {error} at "
                f"the start of episode {name}"
            ) from error


class _Observer:
    """The active episodes' observations stacked: for the learner, and for the supervisor.

    For an array observation space both are the same stacked array. For a ``Dict`` or
    ``Tuple`` space the learner (and the dataset) get each observation flattened
    (``gymnasium.spaces.flatten``) and the supervisor the structure batched.
    """

    def __init__(self, env: gym.Env) -> None:
        space = env.observation_space
        structured = isinstance(space, gym.spaces.Dict | gym.spaces.Tuple)
        self.space = space if structured else None

    def flat(self, observation) -> np.ndarray:
        """One observation as the learner sees it."""
        if self.space is None:
            return np.asarray(observation)
        return gym.spaces.flatten(self.space, observation)

    def stack(self, observations: list | np.ndarray) -> tuple[np.ndarray, Any]:
        if isinstance(observations, np.ndarray):  # a batch step's, already stacked
            return observations, observations
        flat = np.stack([self.flat(o) for o in observations])
        if self.space is None:
            return flat, flat
        from gymnasium.vector.utils import concatenate, create_empty_array

        empty = create_empty_array(self.space, n=len(observations))
        return flat, concatenate(self.space, observations, empty)


def _reset(envs: Sequence[gym.Env], seeds: np.ndarray, names: np.ndarray) -> list:
    """Every episode's first observation; its env reset from its own seed."""
    observations = []
    for index, (env, seed) in enumerate(zip(envs, seeds, strict=False)):
        try:
            obs, _ = env.reset(seed=int(seed))
        except Exception as error:
            raise RolloutError(
                f"the env raised {type(error).__name__}: {error} on reset of episode {names[index]}"
            ) from error
        observations.append(obs)
    return observations


def _randomness(seeds, horizon: int, noise: Noise) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Each episode's noise stream, drawn up front from its own generator.

    The beta coins first, then the noise's own draws: ``(episodes, horizon, ...)`` arrays,
    the draws as the noise prepares them for its steps (:meth:`dartil.noise.Noise.prepare`).
    """
    streams = [
        np.random.default_rng(np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, 1)))
        for seed in seeds
    ]
    coins = np.stack([rng.random(horizon) for rng in streams])
    per_episode = [noise.draw(rng, horizon) for rng in streams]
    return coins, noise.prepare(tuple(np.stack(parts) for parts in zip(*per_episode, strict=True)))


class _Lockstep:
    """The step loop of one :func:`collect` call, and the log it keeps."""

    def __init__(
        self, envs, supervisor, request: RolloutRequest, noise: Noise, tally, observer: _Observer
    ) -> None:
        self.envs, self.supervisor, self.request = envs, supervisor, request
        self.noise, self.tally, self.observer = noise, tally, observer
        self.names = request.episode_ids
        n = request.n_episodes
        self.reset_seeds: np.ndarray | None = None
        # Per step, what it logs (the step indices follow from the episodes' counts).
        self.log: dict[str, list[np.ndarray]] = {n: [] for n in _STEP_FIELDS if n != "steps"}
        self.infos: list[dict] = []  # the recorded steps' infos, in log order
        self.info_blocks: list[dict[str, np.ndarray]] = []  # or, from a batch step, arrays
        # The env's own batch step where it has one (dartil.envs.lockstep), else None.
        self.stepper = None
        if observer.space is None:
            self.stepper = batch_stepper(envs[:n], request.horizon)
        vouch = getattr(self.stepper, "assume_valid", None)
        if vouch is not None:  # every action it is given is checked (_act) and in the space
            vouch(request.action_space)
        self.finals: list[Any] = [None] * n  # each episode's last observation, when recorded
        self.label_seconds = np.zeros(n)  # the supervisor's calls' seconds, per episode
        # The gate's per-episode state, where the behaviour has a gate (dartil.gates).
        gate = request.behavior.gate
        self.gate = None if gate is None else gate.session(request.seeds)
        # A random policy that records nothing and asks no learner: no labels are needed.
        self.ask_supervisor = not (
            noise.ignores_intended and request.learner is None and not request.record
        )

    def roll(self, first: list, coins: np.ndarray, draws: tuple[np.ndarray, ...]) -> None:
        active = np.arange(self.request.n_episodes)
        current, seen = self.observer.stack(first)  # the learner's, the supervisor's
        envs, envs_of = [], None
        everyone = len(active)
        beta = self.request.behavior.beta
        # Where beta is 0 or 1 the coins decide nothing: one read-only answer for all steps.
        constant = np.full(everyone, beta == 1.0) if beta in (0.0, 1.0) else None
        if constant is not None:
            constant.flags.writeable = False
        for t in range(self.request.horizon):
            if active is not envs_of:  # the same episodes run on: the same envs
                # (a tuple: a supervisor may keep what it works out from it while it lasts)
                envs, envs_of = tuple(self.envs[i] for i in active), active
            # While every episode runs, a step's draws are columns (no gather).
            at_t = slice(None) if len(active) == everyone else active
            if constant is not None:
                supervisor_acts = constant[: len(active)]
            else:
                supervisor_acts = choose_supervisor(beta, coins[at_t, t])
            step_draws = [d[at_t, t] for d in draws]
            labels, executed, supervisor_acts = self._act(
                t, (current, seen), envs, active, supervisor_acts, step_draws
            )
            if self.request.record:
                self.log["observations"].append(current)
            for name, values in (
                ("labels", labels),
                ("actions", executed),
                ("actors", supervisor_acts),  # made Actor codes once, in batch()
                ("episodes", active),
            ):
                self.log[name].append(values)
            active, following = self._step(t, envs, active, executed)
            if not len(active):
                break
            current, seen = self.observer.stack(following)
        for i, obs in zip(active, [] if current is None else current, strict=False):
            if self.request.record:  # cut by the horizon: this is its final observation
                self.finals[i] = obs

    def _act(self, t, observations, envs, active, supervisor_acts, draws):
        """(labels, executed actions, whether the supervisor acted) of the active episodes
        at step t (``draws``: this step's noise draws of the active episodes; a gate, where
        the behaviour has one, decides who acts instead of the coins)."""
        names = self.names if len(active) == len(self.names) else self.names[active]
        noise = self.noise
        current, seen = observations
        if self.ask_supervisor:
            started = time.perf_counter()
            asked = _ask("supervisor", self.supervisor.act, seen, envs, names, t)
            self.label_seconds[active] += (time.perf_counter() - started) / len(active)
        else:
            asked = noise.placeholder(len(active))
        labels = noise.check(asked, len(active), "supervisor", names)
        raw_actions = self.request.raw_actions
        if not raw_actions:  # (raw: the label is the supervisor's action, in bounds or not)
            labels = noise.bounded(labels, "supervisor", names, self.request.clip_supervisor)
        learner, beta = self.request.learner, self.request.behavior.beta
        if learner is None:
            return labels, self._noisy(labels, draws), supervisor_acts
        raw = _ask(
            "learner", lambda obs, _envs: batch_free_predict(learner, obs), current, envs, names, t
        )
        predicted = noise.check(raw, len(active), "learner", names)
        if raw_actions:  # J compares the raw actions; the learner's acts clamped
            self.tally.add(active, predicted, labels)
            compared, predicted = predicted, noise.executable(predicted)
        else:  # J compares the actions as executed: the learner's clipped to the bounds too
            predicted = noise.executable(predicted)
            self.tally.add(active, predicted, labels)
            compared = predicted
        if self.gate is not None:
            view = GateView(t, active, current, compared, labels, envs, self.supervisor)
            supervisor_acts = _ask(
                "gate", lambda _obs, _envs: self.gate.decide(view), current, envs, names, t,
                find_culprit=False,
            )  # fmt: skip
        elif beta == 0.0:  # the learner acts at every step: its actions, as np.where would
            # (copied: a learner may reuse its output array)
            return labels, predicted.copy(), supervisor_acts
        executed = self._noisy(labels, draws)
        if beta == 1.0 and self.gate is None:  # the supervisor acts at every step
            return labels, executed, supervisor_acts
        mask = supervisor_acts.reshape((-1,) + (1,) * (executed.ndim - 1))
        return labels, np.where(mask, executed, predicted), supervisor_acts

    def _noisy(self, labels, draws):
        """The supervisor's executed actions: the noise on its labels, clipped to the
        bounds (or, with ``raw_actions``, on its raw labels, then clamped)."""
        if self.request.raw_actions:
            return self.noise.executable(self.noise.unbounded(labels, *draws))
        return self.noise.apply(labels, *draws)

    def _step(self, t, envs, active, executed):
        """Step every active env; the episodes still running and their observations."""
        if self.stepper is not None:
            done = self._batch_step(t, active, executed)
        else:
            done = self._step_each(t, envs, active, executed)
        rewards, terminated, truncated, following, still_active = done
        if t == self.request.horizon - 1:  # dartil's horizon cuts what is still running
            truncated = truncated | ~terminated
        self.log["rewards"].append(rewards)
        self.log["terminated"].append(terminated)
        self.log["truncated"].append(truncated)
        return still_active, following

    def _batch_step(self, t, active, executed):
        try:
            result = self.stepper.step(active, executed)
        except StepError as error:
            cause = error.error
            raise RolloutError(
                f"the env raised {type(cause).__name__}: {cause} at step {t} of episode "
                f"{self.names[active[error.row]]}"
            ) from cause
        terminated = np.asarray(result.terminated, dtype=bool)
        truncated = np.asarray(result.truncated, dtype=bool)
        if self.request.record:
            self.info_blocks.append(result.infos)
        ended = terminated | truncated
        if not np.count_nonzero(ended):  # (faster than .any() on a short array)
            return result.rewards, terminated, truncated, result.observations, active
        if self.request.record:
            for i, obs in zip(active[ended], result.observations[ended], strict=True):
                self.finals[i] = obs
        running = ~ended
        following = result.observations[running]
        return result.rewards, terminated, truncated, following, active[running]

    def _step_each(self, t, envs, active, executed):
        next_observations, still_active = [], []
        rewards = np.empty(len(active))
        flags = np.zeros((2, len(active)), dtype=bool)  # terminated, truncated
        record = self.request.record
        for k, (env, i, action) in enumerate(zip(envs, active, executed, strict=True)):
            try:
                obs, reward, terminated, truncated, info = env.step(self.noise.to_env(action))
            except Exception as error:
                raise RolloutError(
                    f"the env raised {type(error).__name__}: {error} at step {t} of episode "
                    f"{self.names[i]}"
                ) from error
            rewards[k] = reward
            flags[0, k], flags[1, k] = terminated, truncated
            if record:
                self.infos.append(info)
            if not (terminated or truncated):
                next_observations.append(obs)
                still_active.append(i)
            elif record:
                self.finals[i] = self.observer.flat(obs)
        still_active = np.asarray(still_active, dtype=np.int64)
        return rewards, flags[0], flags[1], next_observations, still_active

    def batch(self, losses: np.ndarray, error_outer: np.ndarray | None) -> RolloutBatch:
        dtype = self.noise.action_dtype
        episodes = np.concatenate(self.log["episodes"]).astype(np.int64, copy=False)
        rewards = np.concatenate(self.log["rewards"])
        n = self.request.n_episodes
        return RolloutBatch(
            observations=_join_frames(self.log["observations"]) if self.request.record else None,
            labels=np.concatenate(self.log["labels"]).astype(dtype, copy=False),
            actions=np.concatenate(self.log["actions"]).astype(dtype, copy=False),
            actors=np.where(np.concatenate(self.log["actors"]), _SUPERVISOR, _LEARNER).astype(
                np.int8
            ),
            episodes=episodes,
            # Step t's rows are its active episodes: t repeated as many times.
            steps=np.repeat(
                np.arange(len(self.log["episodes"]), dtype=np.int64),
                [len(part) for part in self.log["episodes"]],
            ),
            # Each episode's rewards added in its steps' order, as a running sum would.
            returns=np.bincount(episodes, weights=rewards, minlength=n),
            lengths=np.bincount(episodes, minlength=n),
            losses=losses,
            error_outer=error_outer,
            rewards=rewards,
            terminated=np.concatenate(self.log["terminated"]),
            truncated=np.concatenate(self.log["truncated"]),
            infos=self._infos() if self.request.record else {},
            reset_seeds=self.reset_seeds,
            final_observations=np.stack(self.finals) if self.request.record else None,
            **self._gate_counts(),
            label_seconds=self.label_seconds,
        )

    def _gate_counts(self) -> dict[str, np.ndarray | None]:
        """Per episode, the gate's takeovers and the steps its safety rule fired (None
        without a gate; the failure steps None without a safety rule)."""
        if self.gate is None:
            return {}
        failures = self.gate.failure_steps if self.gate.gate.safety is not None else None
        return {"interventions": self.gate.interventions, "failure_steps": failures}

    def _infos(self) -> dict[str, np.ndarray]:
        if self.stepper is None:
            return _info_arrays(self.infos)
        if not self.info_blocks:
            return {}
        keys = self.info_blocks[0]
        return {key: np.concatenate([block[key] for block in self.info_blocks]) for key in keys}


_STEP_FIELDS = (
    "observations",
    "labels",
    "actions",
    "actors",
    "episodes",
    "steps",
    "rewards",
    "terminated",
    "truncated",
)


def _info_arrays(infos: list[dict]) -> dict[str, np.ndarray]:
    """The ``info`` keys whose values are numbers or booleans at every step, as arrays.

    Other entries (strings, arrays, missing at some steps) are left out: the dataset keeps
    what is small and has one type.
    """
    if not infos or not infos[0]:
        return {}
    scalar = bool | int | float | np.bool_ | np.number
    kept = {}
    for key in infos[0]:
        values = [info.get(key) for info in infos]
        if all(isinstance(value, scalar) for value in values):
            array = np.asarray(values)
            if array.dtype.kind in "biuf":  # (a mix of bools and floats becomes floats)
                kept[key] = array
    return kept


def _join_frames(parts: list[np.ndarray]) -> np.ndarray:
    """The steps' observations in one array, each step's frames freed once copied.

    A batch of images is never held twice (its frames can be most of memory).
    """
    values = np.empty((sum(map(len, parts)), *parts[0].shape[1:]), parts[0].dtype)
    start = 0
    for k in range(len(parts)):
        part, parts[k] = parts[k], None
        values[start : start + len(part)] = part
        start += len(part)
        del part
    return values


def merge(batches: Sequence[RolloutBatch], episode_ids: Sequence[np.ndarray]) -> RolloutBatch:
    """One batch from parts of a batch, in exactly the order one :func:`collect` gives.

    Part k rolled out the episodes ``episode_ids[k]`` of the whole batch (its own episode
    indices count from 0). The steps are re-ordered time-major, episodes ascending within
    a step, the order of a single lockstep batch; so how episodes were split across
    workers never shows in the data. Each part's observations are copied once, straight
    to their place.
    """
    if len(batches) == 1 and np.array_equal(episode_ids[0], np.arange(batches[0].n_episodes)):
        return batches[0]
    episodes = np.concatenate(
        [np.asarray(ids)[b.episodes] for b, ids in zip(batches, episode_ids, strict=True)]
    )
    steps = np.concatenate([b.steps for b in batches])
    order = np.lexsort((episodes, steps))
    destination = np.empty_like(order)
    destination[order] = np.arange(len(order))
    bounds = np.cumsum([0] + [len(b.steps) for b in batches])

    def steps_of(name: str) -> np.ndarray | None:
        parts = [getattr(b, name) for b in batches]
        if parts[0] is None:
            return None
        out = np.empty((len(order), *parts[0].shape[1:]), dtype=parts[0].dtype)
        for part, start, stop in zip(parts, bounds[:-1], bounds[1:], strict=True):
            out[destination[start:stop]] = part
        return out

    n_episodes = sum(b.n_episodes for b in batches)

    def episodes_of(name: str) -> np.ndarray | None:
        first = getattr(batches[0], name)
        if first is None:
            return None
        out = np.empty((n_episodes, *first.shape[1:]), dtype=first.dtype)
        for b, ids in zip(batches, episode_ids, strict=True):
            out[np.asarray(ids)] = getattr(b, name)
        return out

    shared_keys = set.intersection(*(set(b.infos) for b in batches))
    infos = {}
    for key in sorted(shared_keys):
        parts = [b.infos[key] for b in batches]
        infos[key] = np.empty(len(order), dtype=np.result_type(*parts))
        for part, start, stop in zip(parts, bounds[:-1], bounds[1:], strict=True):
            infos[key][destination[start:stop]] = part
    return RolloutBatch(
        **{name: steps_of(name) for name in _STEP_FIELDS if name not in ("episodes", "steps")},
        episodes=episodes[order],
        steps=steps[order],
        **{name: episodes_of(name) for name in _EPISODE_FIELDS},
        infos=infos,
        label_seconds=episodes_of("label_seconds"),
    )


_EPISODE_FIELDS = (
    "returns",
    "lengths",
    "losses",
    "error_outer",
    "reset_seeds",
    "final_observations",
    "interventions",
    "failure_steps",
)


@dataclass(frozen=True)
class Film:
    """A filmed rollout: the frames kept, the seconds each stands for (real time), and
    the episode's length, return and last step's info."""

    frames: list
    seconds: float
    length: int
    total: float
    info: dict


def filmed_rollout(
    env: gym.Env,
    actor: Any,
    seed: int,
    steps: int,
    fps: float | None = None,
    max_frames: int | None = None,
) -> Film:
    """One episode of ``actor`` (a supervisor or a policy: ``act(observations, envs)``)
    acting alone in ``env`` (made with ``render_mode="rgb_array"``), from the episode
    seeds of train's evaluation, and its rendered frames: every one at the env's
    ``render_fps``, or every k-th for ``fps`` frames a second, at most ``max_frames`` of
    them (more keep every k-th)."""

    class Filmed(gym.Wrapper):
        """Keeps every rendered frame of the episode it runs, and the last step's info."""

        def reset(self, **kwargs):
            observation, self.info = self.env.reset(**kwargs)
            self.frames = [self.env.render()]
            return observation, self.info

        def step(self, action):
            observation, reward, terminated, truncated, self.info = self.env.step(action)
            self.frames.append(self.env.render())
            return observation, reward, terminated, truncated, self.info

    if not callable(getattr(actor, "act", None)):  # (a fitted learner: its predictions)
        learner = actor

        def actor(observations, envs):
            return batch_free_predict(learner, observations)

        actor = as_supervisor(actor)
    filmed = Filmed(env)
    seeds = episode_seeds(seed, 0, Purpose.EVALUATE, 1)
    # (a regressor's actions just past a bound are clipped to it, as evaluate's are)
    request = RolloutRequest(
        seeds, Behavior(), steps, filmed.action_space, record=False, clip_supervisor=True
    )
    batch = collect([filmed], actor, request)
    frames, seconds = kept_frames(
        filmed.frames, filmed.metadata.get("render_fps") or 10, fps, max_frames
    )
    return Film(
        frames,
        seconds,
        int(batch.lengths[0]),
        float(batch.returns[0]),
        filmed.info,
    )


def kept_frames(frames: list, source_fps: float, fps: float | None, max_frames: int | None):
    """Every k-th of ``frames`` (rendered at ``source_fps``) for ``fps`` and
    ``max_frames``, and the seconds each kept frame stands for (real time)."""
    import math

    stride = 1 if fps is None else max(1, round(source_fps / fps))
    if max_frames is not None and math.ceil(len(frames) / stride) > max_frames:
        stride = math.ceil(len(frames) / max_frames)
    return frames[::stride], stride / source_fps
