"""The domains experiments run on, each with everything the runner, ``compare``, the
theory plot and the command line need to know about it.

A :class:`Domain` says how to make one environment's setting (the env maker and its
supervisor) from an environment index and the spec's env options, how many environments
(or trials) and evaluation rollouts each scale uses, what an environment is called
(Grid-World layouts, or trials of the algorithm), whether a run's frames go to disk, and
which noise level its tables show. The success rule lives with the env: an env with a
``success_return`` attribute (dartil's LunarLander sets 200) gets a success rate.

=========  ======================================  ===================  ==============
domain     one environment                         supervisor           noise column
=========  ======================================  ===================  ==============
gridworld  the Grid World of ``layout_seed = e``   the optimal policy   epsilon
driving    trial e (its own root seed)             the planner          epsilon
lunar      trial e (its own root seed)             Gymnasium heuristic  noise_trace
mujoco     trial e of a task (Hopper-v5, ...)      dartil's expert      noise_trace
=========  ======================================  ===================  ==============
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import gymnasium as gym

__all__ = ["DOMAINS", "GRIDWORLD_ID", "Domain", "Scale", "Setting", "domain"]

#: The Gymnasium id of the paper's Grid World.
GRIDWORLD_ID = "dartil/GridWorld-v0"


@dataclass(frozen=True)
class Scale:
    """How many environments and evaluation rollouts a run uses."""

    environments: int
    eval_rollouts: int


@dataclass(frozen=True)
class Setting:
    """One environment of a domain: a picklable env maker and the supervisor of that env."""

    make_env: Callable[[], gym.Env]
    supervisor: Any


@dataclass(frozen=True)
class Domain:
    """A simulator and its supervisor, as experiments use it.

    Attributes:
        name: the key in :data:`DOMAINS` (a spec's ``domain``).
        build: ``build(environment, **supervisor_options, **env_options) -> Setting``.
        supervisor_options: the names of the options the domain's supervisor takes (the
            others are the env's).
        scales: per scale name, its :class:`Scale`.
        units: what ``environments`` counts: ``"environments"`` or ``"trials"``.
        frames_on_disk: whether a running cell keeps its aggregate's observations in files.
        checkpoints: whether a running cell writes its state after every iteration
            (:mod:`dartil.checkpoint`), so that a resumed run goes on inside the cell: the
            domains whose cells take minutes to hours.
        shares_setting: whether the cells of one environment run in one task, the
            supervisor built once (the Grid World's exact solve).
        noise_column: the noise level the printed tables show.
        behaviour_columns: each cell's rows also say what the behaviour policy earned (the
            mean return of the iteration's training rollouts: the noisy supervisor's, or
            the policy DAgger executes) and the iteration's wall-clock seconds.
    """

    name: str
    build: Callable[..., Setting]
    scales: dict[str, Scale]
    units: str = "trials"
    frames_on_disk: bool = False
    checkpoints: bool = False
    shares_setting: bool = False
    noise_column: str = "epsilon"
    supervisor_options: tuple[str, ...] = ()
    behavior_columns: bool = False

    def setting(
        self, environment: int, supervisor_options: dict | None = None, **env_options: Any
    ) -> Setting:
        """The env maker and supervisor of ``environment`` (a layout or a trial).

        ``supervisor_options`` go to the domain's supervisor (the Grid World's
        ``value_iteration="authors"``), ``env_options`` to its env; an option given to the
        wrong one is refused by name (each would otherwise reach the other).
        """
        supervisor_options = dict(supervisor_options or {})
        self.check_options(supervisor_options, env_options)
        return self.build(environment, **supervisor_options, **env_options)

    def check_options(self, supervisor_options: dict, env_options: dict) -> None:
        """Each option where it belongs: the supervisor's names in ``supervisor_options``,
        every other in ``env_options`` (a ValueError names the misplaced ones)."""
        taken = ", ".join(self.supervisor_options) or "none"
        misplaced = sorted(k for k in supervisor_options if k not in self.supervisor_options)
        if misplaced:
            raise ValueError(
                f"supervisor_options {misplaced}: the {self.name} domain's supervisor takes "
                f"{taken} (the env's options go in env_options)"
            )
        misplaced = sorted(k for k in env_options if k in self.supervisor_options)
        if misplaced:
            raise ValueError(
                f"env_options {misplaced}: options of the {self.name} domain's supervisor, "
                "not of its env: move them to supervisor_options"
            )


def _gridworld(environment: int, value_iteration: str = "paper", **env_options) -> Setting:
    from dartil.supervisors import TabularSupervisor

    make_env = partial(gym.make, GRIDWORLD_ID, layout_seed=int(environment), **env_options)
    supervisor = TabularSupervisor.from_env(make_env(), value_iteration=value_iteration)
    return Setting(make_env, supervisor)


def _driving(environment: int, planner: str = "paper", **env_options) -> Setting:
    """The driving simulator and its planner: the text's (``planner="paper"``) or the
    authors' cost and search (``"authors"``, :meth:`PlannerSupervisor.authors`)."""
    from dartil.envs.driving import PlannerSupervisor

    if planner not in ("paper", "authors"):
        raise ValueError(f"planner must be 'paper' or 'authors', got {planner!r}")
    supervisor = PlannerSupervisor() if planner == "paper" else PlannerSupervisor.authors()
    return Setting(partial(gym.make, "dartil/Driving-v0", **env_options), supervisor)


def _lunar(environment: int, **env_options) -> Setting:
    from dartil.envs.lunar import HeuristicSupervisor, make_lunar

    return Setting(partial(make_lunar, **env_options), HeuristicSupervisor())


def _mujoco(environment: int, task: str = "Hopper-v5", expert: str | None = None, **options):
    """A MuJoCo task at T = 500 and its expert: the one dartil ships for ``task``, or the
    expert directory ``expert`` (``dartil expert train``), checked against the task."""
    from dartil.envs.mujoco import make_mujoco
    from dartil.experts import load_expert

    make_env = partial(make_mujoco, task, **options)
    supervisor = load_expert(expert or task)
    env = make_env()
    try:
        supervisor.check_env(env)
    finally:
        env.close()
    return Setting(make_env, supervisor)


#: The simulators a spec can run on: the paper's two, Gymnasium's continuous LunarLander
#: with its heuristic supervisor (:mod:`dartil.envs.lunar`), and the CoRL version's MuJoCo
#: tasks with dartil's experts (:mod:`dartil.envs.mujoco`).
DOMAINS: dict[str, Domain] = {
    "gridworld": Domain(
        "gridworld",
        _gridworld,
        {"quick": Scale(environments=4, eval_rollouts=10), "paper": Scale(50, 20)},
        units="environments",
        shares_setting=True,
        supervisor_options=("value_iteration",),
    ),
    "driving": Domain(
        "driving",
        _driving,
        {"quick": Scale(environments=5, eval_rollouts=10), "paper": Scale(20, 20)},
        frames_on_disk=True,
        checkpoints=True,
        supervisor_options=("planner",),
    ),
    "lunar": Domain(
        "lunar",
        _lunar,
        {"quick": Scale(environments=4, eval_rollouts=10), "paper": Scale(20, 20)},
        noise_column="noise_trace",
        checkpoints=True,
    ),
    "mujoco": Domain(
        "mujoco",
        _mujoco,
        {"quick": Scale(environments=2, eval_rollouts=3), "paper": Scale(10, 3)},
        noise_column="noise_trace",
        supervisor_options=("expert",),
        behavior_columns=True,
    ),
}


def domain(name: str) -> Domain:
    """The domain called ``name``, or a ValueError listing the known ones."""
    if name not in DOMAINS:
        raise ValueError(f"domain must be one of {sorted(DOMAINS)}, got {name!r}")
    return DOMAINS[name]
