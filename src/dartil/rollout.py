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

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import sklearn

from dartil.learners import as_features
from dartil.methods import Behaviour
from dartil.noise import choose_supervisor, covariance_factor, gaussian_perturb, perturb
from dartil.supervisors import Supervisor

__all__ = [
    "Actor",
    "Purpose",
    "RolloutBatch",
    "RolloutError",
    "action_space_of",
    "collect",
    "episode_seeds",
    "merge",
]


class Actor(enum.IntEnum):
    """Who chose the executed action at a step."""

    SUPERVISOR = 0
    LEARNER = 1


class Purpose(enum.IntEnum):
    """Why rollouts are collected; part of every episode's seed."""

    TRAIN = 0  # supervisor-labelled data for the aggregate
    ESTIMATE = 1  # DART's C learner rollouts for J_hat
    EVALUATE = 2  # the reported reward and surrogate loss
    REFERENCE = 3  # the deterministic supervisor's return, when it has no exact one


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
    (index within the batch) and ``steps`` (t). Per episode: ``returns``, ``lengths`` and
    ``losses`` (J, the steps where the learner's action differs from the supervisor's;
    NaN where the learner was not queried). For continuous actions labels and actions are
    ``(steps, d)`` floats, J is the sum of squared errors ``|pi_theta(x) - pi*(x)|^2``, and
    ``error_outer`` holds per episode the sum of ``e e^T`` over its steps (``(E, d, d)``;
    None for discrete actions or when the learner was not queried).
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

    @property
    def n_episodes(self) -> int:
        return len(self.returns)


class RolloutError(RuntimeError):
    """A supervisor, learner or env raised while collecting; names the episode.

    It carries only a message (the original exception's type, text and traceback), so it
    crosses process and Ray boundaries intact.
    """


def _culprit(call, observations: np.ndarray, envs: Sequence[gym.Env], episodes) -> int | None:
    """The first episode on which ``call`` raises alone (None if none does)."""
    for i, env in enumerate(envs):
        try:
            call(observations[i : i + 1], [env])
        except Exception:
            return int(episodes[i])
    return None


def _ask(who: str, call, observations, envs, episodes, t: int):
    """``call(observations, envs)``, turning an exception into a RolloutError naming its episode."""
    try:
        return call(observations, envs)
    except Exception as error:
        import traceback

        culprit = _culprit(call, observations, envs, episodes)
        where = f"episode {culprit}" if culprit is not None else f"episodes {list(episodes)}"
        raise RolloutError(
            f"the {who} raised {type(error).__name__}: {error} at step {t} of {where}\n"
            + "".join(traceback.format_exception(error))
        ) from error


def _check_actions(actions: Any, n_active: int, n_actions: int, who: str, episodes) -> np.ndarray:
    array = np.asarray(actions)
    if array.shape != (n_active,):
        array = array.reshape(-1) if array.size == n_active else array
    if array.shape != (n_active,):
        raise ValueError(
            f"{who} returned actions of shape {np.shape(actions)} for {n_active} active "
            f"episodes; expected ({n_active},)"
        )
    if not np.issubdtype(array.dtype, np.integer):
        if not np.issubdtype(array.dtype, np.number):
            raise ValueError(f"{who} returned non-numeric actions {array[:3]!r}...")
        fractional = np.mod(array, 1) != 0
        if fractional.any():
            i = int(np.argmax(fractional))
            raise ValueError(
                f"{who} returned action {array[i].item()!r} for episode {episodes[i]}, outside "
                f"the action space Discrete({n_actions})"
            )
        array = array.astype(np.int64)
    outside = (array < 0) | (array >= n_actions)
    if outside.any():
        i = int(np.argmax(outside))
        raise ValueError(
            f"{who} returned action {array[i].item()!r} for episode {episodes[i]}, outside the "
            f"action space Discrete({n_actions})"
        )
    return array.astype(np.int64, copy=False)


def _check_continuous(
    actions: Any, n_active: int, dimension: int, who: str, episodes
) -> np.ndarray:
    array = np.asarray(actions, dtype=float)
    if array.shape != (n_active, dimension) and array.size == n_active * dimension:
        array = array.reshape(n_active, dimension)
    if array.shape != (n_active, dimension):
        raise ValueError(
            f"{who} returned actions of shape {np.shape(actions)} for {n_active} active "
            f"episodes; expected ({n_active}, {dimension})"
        )
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{who} returned a non-finite action {array[i]} for episode {episodes[i]}")
    return array


def action_space_of(action_space: gym.Space | int) -> gym.Space:
    """The action space a collector works in: a Discrete, a 1-d Box, or an int K."""
    if isinstance(action_space, bool):
        raise TypeError(f"action_space must be a Discrete or a Box, got {action_space!r}")
    if isinstance(action_space, int | np.integer):
        if action_space < 1:
            raise ValueError(f"action_space (K) must be a positive integer, got {action_space}")
        return gym.spaces.Discrete(int(action_space))
    if isinstance(action_space, gym.spaces.Discrete):
        if action_space.start != 0:
            raise ValueError(f"a Discrete action space must start at 0, got {action_space}")
        return action_space
    if isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1:
        return action_space
    raise ValueError(
        f"dartil collects with a Discrete or a 1-d Box action space, got {action_space}"
    )


def collect(
    envs: Sequence[gym.Env],
    seeds: Sequence[np.random.SeedSequence],
    supervisor: Supervisor,
    learner: Any | None,
    behaviour: Behaviour,
    *,
    horizon: int,
    action_space: gym.Space | int,
    record: bool = True,
    episode_ids: Sequence[int] | None = None,
) -> RolloutBatch:
    """Roll out ``len(seeds)`` episodes in lockstep under ``behaviour``.

    Args:
        envs: at least ``len(seeds)`` environments; episode i runs in ``envs[i]``.
        seeds: one SeedSequence per episode (:func:`episode_seeds`).
        supervisor: labels every visited state (and acts where the behaviour says so).
        learner: the fitted learner, or None when ``behaviour.beta == 1`` and no surrogate
            loss is wanted.
        behaviour: who acts, and the noise on the supervisor's actions (eps-greedy for a
            discrete action space, Gaussian for a continuous one).
        horizon: T, the step cap.
        action_space: the env's action space: ``Discrete(K)`` (or just K) or a 1-d
            ``Box``, whose bounds clip noisy and learner actions before they execute.
        record: keep the observations (training data); False for evaluation.
        episode_ids: the episodes' indices in their whole batch, for error messages
            (default 0, 1, ...).
    """
    n_episodes = len(seeds)
    if len(envs) < n_episodes:
        raise ValueError(f"collect needs {n_episodes} envs, got {len(envs)}")
    names = np.arange(n_episodes) if episode_ids is None else np.asarray(episode_ids)
    query_learner = learner is not None
    if behaviour.needs_learner and not query_learner:
        raise ValueError(f"behaviour {behaviour} lets the learner act, but learner is None")
    space = action_space_of(action_space)
    continuous = isinstance(space, gym.spaces.Box)
    if continuous and behaviour.epsilon > 0:
        raise ValueError(
            f"epsilon-greedy noise (epsilon={behaviour.epsilon:g}) needs a discrete action "
            f"space; the env's action space is {space}"
        )
    if not continuous and behaviour.covariance is not None:
        raise ValueError(
            f"Gaussian noise needs a continuous (Box) action space; the env's action space "
            f"is {space}"
        )
    if continuous:
        dimension = int(space.shape[0])
        low, high = space.low.astype(float), space.high.astype(float)
        sigma = behaviour.covariance
        if sigma is not None and sigma.shape != (dimension, dimension):
            raise ValueError(
                f"the behaviour's covariance is {sigma.shape}, but the actions have "
                f"{dimension} dimensions"
            )
        factor = None if sigma is None else covariance_factor(sigma)
    else:
        n_actions = int(space.n)

    observations = []
    for index, (env, seed) in enumerate(zip(envs, seeds, strict=False)):
        try:
            obs, _ = env.reset(seed=int(seed.generate_state(1)[0]))
        except Exception as error:
            raise RolloutError(
                f"the env raised {type(error).__name__}: {error} on reset of episode {names[index]}"
            ) from error
        observations.append(obs)
    # Each episode's noise stream, drawn up front from its own generator.
    streams = [
        np.random.default_rng(np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, 1)))
        for seed in seeds
    ]
    coins = np.stack([rng.random(horizon) for rng in streams])
    if continuous:
        normals = np.stack([rng.standard_normal((horizon, dimension)) for rng in streams])
    else:
        uniforms = np.stack([rng.random(horizon) for rng in streams])
        offsets = np.stack([rng.integers(1, max(n_actions, 2), horizon) for rng in streams])

    current = np.stack([np.asarray(o) for o in observations])
    active = np.arange(n_episodes)
    returns = np.zeros(n_episodes)
    lengths = np.zeros(n_episodes, dtype=np.int64)
    losses = np.zeros(n_episodes) if query_learner else np.full(n_episodes, np.nan)
    error_outer = np.zeros((n_episodes, dimension, dimension)) if continuous else None
    log: dict[str, list[np.ndarray]] = {
        k: [] for k in ("observations", "labels", "actions", "actors", "episodes", "steps")
    }

    for t in range(horizon):
        active_envs = [envs[i] for i in active]
        asked = _ask("supervisor", supervisor.act, current, active_envs, names[active], t)
        supervisor_acts = choose_supervisor(behaviour.beta, coins[active, t])
        if continuous:
            labels = _check_continuous(asked, len(active), dimension, "supervisor", names[active])
            executed = (
                np.clip(labels, low, high)
                if factor is None
                else gaussian_perturb(labels, factor, normals[active, t], low, high)
            )
        else:
            labels = _check_actions(asked, len(active), n_actions, "supervisor", names[active])
            executed = perturb(
                labels, behaviour.epsilon, n_actions, uniforms[active, t], offsets[active, t]
            )
        if query_learner:
            # Simulator observations need no finiteness scan (a third of a small predict).
            with sklearn.config_context(assume_finite=True):
                raw = _ask(
                    "learner",
                    lambda obs, _envs: learner.predict(as_features(obs)),
                    current,
                    active_envs,
                    names[active],
                    t,
                )
            if continuous:
                predicted = _check_continuous(raw, len(active), dimension, "learner", names[active])
                errors = predicted - labels
                losses[active] += np.einsum("ij,ij->i", errors, errors)
                error_outer[active] += errors[:, :, None] * errors[:, None, :]
                predicted = np.clip(predicted, low, high)
                executed = np.where(supervisor_acts[:, None], executed, predicted)
            else:
                predicted = _check_actions(raw, len(active), n_actions, "learner", names[active])
                losses[active] += predicted != labels
                executed = np.where(supervisor_acts, executed, predicted)
        if record:
            log["observations"].append(current)
        log["labels"].append(labels)
        log["actions"].append(executed)
        log["actors"].append(np.where(supervisor_acts, Actor.SUPERVISOR, Actor.LEARNER))
        log["episodes"].append(active)
        log["steps"].append(np.full(len(active), t))

        next_observations, still_active = [], []
        for env, i, action in zip(active_envs, active, executed, strict=True):
            try:
                step_action = action.astype(space.dtype) if continuous else int(action)
                obs, reward, terminated, truncated, _ = env.step(step_action)
            except Exception as error:
                raise RolloutError(
                    f"the env raised {type(error).__name__}: {error} at step {t} of episode "
                    f"{names[i]}"
                ) from error
            returns[i] += reward
            lengths[i] += 1
            if not (terminated or truncated):
                next_observations.append(obs)
                still_active.append(i)
        if not still_active:
            break
        active = np.asarray(still_active)
        current = np.stack([np.asarray(o) for o in next_observations])

    def joined(name: str, dtype=None) -> np.ndarray:
        parts = log[name]
        if name == "observations":
            # Copied step by step into one array, each step's frames freed once copied:
            # a batch of images is never held twice (its frames can be most of memory).
            values = np.empty((sum(map(len, parts)), *parts[0].shape[1:]), parts[0].dtype)
            start = 0
            for k in range(len(parts)):
                part, parts[k] = parts[k], None
                values[start : start + len(part)] = part
                start += len(part)
                del part
            return values
        values = np.concatenate(parts)
        return values if dtype is None else values.astype(dtype, copy=False)

    action_dtype = np.float32 if continuous else np.int64
    return RolloutBatch(
        observations=joined("observations") if record else None,
        labels=joined("labels", action_dtype),
        actions=joined("actions", action_dtype),
        actors=joined("actors", np.int8),
        episodes=joined("episodes", np.int64),
        steps=joined("steps", np.int64),
        returns=returns,
        lengths=lengths,
        losses=losses,
        error_outer=error_outer if continuous and query_learner else None,
    )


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

    return RolloutBatch(
        observations=steps_of("observations"),
        labels=steps_of("labels"),
        actions=steps_of("actions"),
        actors=steps_of("actors"),
        episodes=episodes[order],
        steps=steps[order],
        returns=episodes_of("returns"),
        lengths=episodes_of("lengths"),
        losses=episodes_of("losses"),
        error_outer=episodes_of("error_outer"),
    )
