"""dartil: imitation learning with noise injection into the supervisor (DART).

Laskey et al., "Iterative Noise Injection for Scalable Imitation Learning" (2017).
"""

from dartil import noise
from dartil.data import Dataset
from dartil.envs import GridWorld, register_envs
from dartil.methods import (
    DART,
    BehaviorCloning,
    Behaviour,
    DAgger,
    Exponential,
    FixedNoise,
    Indicator,
    Method,
    Mixture,
)
from dartil.supervisors import Supervisor, TabularSupervisor
from dartil.train import IterationRecord, Run, train

__version__ = "0.1.0"

register_envs()

__all__ = [
    "DART",
    "BehaviorCloning",
    "Behaviour",
    "DAgger",
    "Dataset",
    "Exponential",
    "FixedNoise",
    "GridWorld",
    "Indicator",
    "IterationRecord",
    "Method",
    "Mixture",
    "Run",
    "Supervisor",
    "TabularSupervisor",
    "__version__",
    "noise",
    "train",
]
