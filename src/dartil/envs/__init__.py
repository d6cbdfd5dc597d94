"""The paper's environments, registered with Gymnasium on ``import dartil``."""

from __future__ import annotations

import gymnasium as gym

from dartil.envs.gridworld import GridWorld

__all__ = ["GridWorld", "register_envs"]


def register_envs() -> None:
    """Register ``dartil/GridWorld-v0`` and ``dartil/Driving-v0`` (idempotent).

    Both envs truncate themselves at their horizon (T = 70 and T = 100), so no TimeLimit
    wrapper is added, and both check their own actions and observations, so Gymnasium's
    passive env checker (a wrapper on every step) is left out.
    """
    if "dartil/GridWorld-v0" not in gym.registry:
        gym.register(
            id="dartil/GridWorld-v0",
            entry_point="dartil.envs.gridworld:GridWorld",
            disable_env_checker=True,
        )
    if "dartil/Driving-v0" not in gym.registry:
        gym.register(
            id="dartil/Driving-v0",
            entry_point="dartil.envs.driving.env:DrivingEnv",
            disable_env_checker=True,
        )
