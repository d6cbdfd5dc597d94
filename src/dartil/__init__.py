"""dartil: imitation learning with noise injection into the supervisor (DART).

Laskey et al., "Iterative Noise Injection for Scalable Imitation Learning" (2017).
"""

from dartil import gates, noise
from dartil._version import __version__
from dartil.backends import BackendConfig
from dartil.data import Dataset
from dartil.envs import GridWorld, register_envs
from dartil.evaluation import evaluate_policy
from dartil.methods import (
    DART,
    Behavior,
    BehaviorCloning,
    DAgger,
    EnsembleDAgger,
    Exponential,
    FixedNoise,
    HGDAgger,
    Indicator,
    LazyDAgger,
    Method,
    Mixture,
    SafeDAgger,
    make_method,
)
from dartil.noise import EpsilonGreedy, Gaussian
from dartil.policy import Policy, load_policy
from dartil.run_config import Budget, RunConfig
from dartil.supervisors import (
    SB3Supervisor,
    Supervisor,
    TabularSupervisor,
    make_supervisor,
    register_supervisor,
)
from dartil.tracking import StopAtReward
from dartil.train import IterationRecord, Run, train

register_envs()

__all__ = [
    "DART",
    "BackendConfig",
    "Behavior",
    "BehaviorCloning",
    "Budget",
    "DAgger",
    "Dataset",
    "EnsembleDAgger",
    "EpsilonGreedy",
    "Exponential",
    "FixedNoise",
    "Gaussian",
    "GridWorld",
    "HGDAgger",
    "Indicator",
    "IterationRecord",
    "LazyDAgger",
    "Method",
    "Mixture",
    "Policy",
    "Run",
    "RunConfig",
    "SB3Supervisor",
    "SafeDAgger",
    "StopAtReward",
    "Supervisor",
    "TabularSupervisor",
    "__version__",
    "evaluate_policy",
    "gates",
    "load_policy",
    "make_method",
    "make_supervisor",
    "noise",
    "register_supervisor",
    "train",
]


def __getattr__(name: str):
    """``Behaviour``, :class:`Behavior`'s old name, as :mod:`dartil.methods` gives it."""
    if name == "Behaviour":
        from dartil import methods

        return methods.__getattr__(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
