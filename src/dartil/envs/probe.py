"""What a run asks of its env before it starts: a maker by its registered id (one a
worker process can use), T, and the rule that says which returns are a success."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.validation import env_name

__all__ = ["RegisteredEnv", "horizon_of", "make_env_factory", "registered", "success_rule"]


@dataclass(frozen=True)
class RegisteredEnv:
    """A zero-argument maker of a registered Gymnasium env, by its spec as registered
    here: a worker process or Ray actor makes it without the registration (a
    ``--plugin`` module's, a script's ``gym.register``), as the spec names its entry
    point. Equal for equal specs and options, so a backend started for one run is the
    same for the next run's ``"CartPole-v1"``."""

    spec: Any  # gymnasium.envs.registration.EnvSpec
    options: tuple = ()  # (name, value) pairs, sorted: the env's constructor options

    @classmethod
    def of(cls, env_id: str, **options: Any) -> RegisteredEnv:
        """The maker of ``env_id`` (a gymnasium error naming it if not registered)."""
        return cls(gym.spec(env_id), tuple(sorted(options.items())))

    def __call__(self) -> gym.Env:
        return gym.make(self.spec, **dict(self.options))

    def describe(self) -> str:
        """Its name in a checkpoint's key: the id and the options."""
        return f"{self.spec.id}{list(self.options)!r}"


def make_env_factory(env: str | Callable[[], gym.Env], **env_kwargs: Any) -> Callable[[], gym.Env]:
    """A zero-argument env maker from a Gymnasium id (with kwargs: a
    :class:`RegisteredEnv`) or a callable."""
    if isinstance(env, str):
        return RegisteredEnv.of(env, **env_kwargs)
    if callable(env):
        if env_kwargs:
            raise TypeError("env_kwargs apply to a Gymnasium id, not to a callable env")
        return env
    raise TypeError(f"env must be a Gymnasium id or a zero-argument callable, got {env!r}")


def horizon_of(env: gym.Env) -> int:
    """T: the smaller of the env's own ``horizon`` and its ``max_episode_steps``."""
    limits = [getattr(env.unwrapped, "horizon", None)]
    if env.spec is not None:
        limits.append(env.spec.max_episode_steps)
    limits = [int(limit) for limit in limits if limit is not None]
    horizon = min(limits) if limits else None
    if horizon is None:
        raise ValueError(
            f"env {env_name(env)} has no horizon: give it a `horizon` attribute or make it "
            "with max_episode_steps (--env-arg max_episode_steps=T on the command line; T is "
            "needed for the rollouts and for DART's eps = J/T)"
        )
    return int(horizon)


def success_rule(env: gym.Env) -> Callable[[np.ndarray], float]:
    """The evaluation rollouts' success rate from their returns, for envs that define one.

    An env defines success with a ``success_return`` attribute (on the env or the env it
    wraps): an episode whose return reaches it is a success. dartil's LunarLander
    (:func:`dartil.envs.lunar.make_lunar`) sets 200, the return at which Gymnasium counts
    it solved. Others give NaN.
    """
    threshold = getattr(env.unwrapped, "success_return", None)
    if threshold is None:
        return lambda returns: math.nan
    return lambda returns: float(np.mean(np.asarray(returns) >= threshold))


def registered(env_id: str, options: dict, flag: str = "--env") -> RegisteredEnv:
    """The maker of the Gymnasium env ``env_id`` with ``options``, or a ValueError naming
    ``flag``. ``module:EnvId`` (Gymnasium's form) imports ``module`` first, which
    registers the env."""
    module, sep, name = env_id.rpartition(":")
    if sep:
        from dartil.plugins import load_plugins

        try:
            load_plugins([module])
        except ValueError as error:
            raise ValueError(f"{flag} {env_id!r}: {error}".replace("--plugin ", "")) from None
    try:  # (by its spec: workers make it without the plugin's registration)
        return RegisteredEnv.of(name if sep else env_id, **options)
    except gym.error.Error as error:
        raise ValueError(f"{flag} {env_id!r}: {error}") from None
