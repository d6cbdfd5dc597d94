"""Gymnasium's LunarLander with continuous actions, supervised by Gymnasium's own heuristic.

``LunarLander-v3`` with ``continuous=True``: an 8-dimensional state (position, velocity,
angle, angular velocity, leg contacts) and a 2-dimensional action in [-1, 1]^2 (main and
lateral engines); an episode ends on landing, crashing or flying off, or after 1000
steps. A return of 200 or more counts as solving it (:data:`SUCCESS_RETURN`, which
:func:`make_lunar` sets as the env's ``success_return``, read by :func:`dartil.train`).

The supervisor is ``gymnasium.envs.box2d.lunar_lander.heuristic``, the PID-style
controller Gymnasium ships with the env, called as it is (not copied): it is a supervisor
written by someone else, which is what DART is for. It needs the optional extra
``pip install 'dartil[box2d]'``.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

__all__ = ["LUNAR_ID", "SUCCESS_RETURN", "HeuristicSupervisor", "make_lunar"]

#: The Gymnasium id of the env.
LUNAR_ID = "LunarLander-v3"

#: The return from which an episode counts as a success: Gymnasium's "solved" threshold.
SUCCESS_RETURN = 200.0


def _heuristic():
    try:
        from gymnasium.envs.box2d.lunar_lander import heuristic
    except (ImportError, gym.error.DependencyNotInstalled) as error:
        raise ImportError(
            f"LunarLander needs Box2D and pygame: pip install 'dartil[box2d]' ({error})"
        ) from None
    return heuristic


def make_lunar(**options) -> gym.Env:
    """``gym.make("LunarLander-v3", continuous=True, **options)``, with a clear error
    when Box2D is missing, and its ``success_return`` (200) set."""
    _heuristic()
    env = gym.make(LUNAR_ID, **{"continuous": True, **options})
    env.unwrapped.success_return = SUCCESS_RETURN
    return env


class HeuristicSupervisor:
    """Gymnasium's LunarLander heuristic as a dartil supervisor (``act(observations, envs)``).

    It reads only the observation, and the env for whether its actions are continuous;
    its actions are already clipped to [-1, 1].
    """

    def __init__(self) -> None:
        self._act = _heuristic()

    def act(self, observations: np.ndarray, envs: Sequence[gym.Env]) -> np.ndarray:
        return np.stack(
            [
                np.asarray(self._act(env.unwrapped, obs), dtype=np.float32)
                for env, obs in zip(envs, observations, strict=True)
            ]
        )

    def __getstate__(self):
        return {}  # the heuristic is re-imported where the supervisor is unpickled

    def __setstate__(self, state) -> None:
        self._act = _heuristic()
