"""The paper's driving simulator: dynamics, scene, rendering, planner, Gymnasium env."""

from dartil.envs.driving.env import DrivingEnv
from dartil.envs.driving.planner import PlannerSupervisor

__all__ = ["DrivingEnv", "PlannerSupervisor"]
