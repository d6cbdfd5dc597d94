"""The paper's environments, registered with Gymnasium on ``import dartil``."""

from __future__ import annotations

import gymnasium as gym

from dartil.envs.gridworld import GridWorld

__all__ = ["GridWorld", "register_envs"]


def register_envs() -> None:
    """Register ``dartil/GridWorld-v0`` (idempotent)."""
    if "dartil/GridWorld-v0" not in gym.registry:
        # The env truncates itself at its horizon (T = 70), so no TimeLimit is added.
        gym.register(id="dartil/GridWorld-v0", entry_point="dartil.envs.gridworld:GridWorld")
