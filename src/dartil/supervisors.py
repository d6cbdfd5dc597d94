"""Supervisors: who labels the data, and the protocol they follow.

A supervisor is any object with an ``act(observations, envs)`` method (or a plain callable
with that signature) returning one intended action per active episode:

* ``observations`` is the stacked batch of the active episodes' observations, for experts
  that act from what the learner sees (a trained policy, a human at a screen);
* ``envs`` is the list of the corresponding environments, for experts that use the
  simulator's privileged state (the tabular supervisor reads ``env.unwrapped.s``; the
  driving planner reads the cars' true poses).

The rollout collector calls it once per time step for all active episodes together.
Supervisors may also offer:

* ``expected_return(horizon)``, their exact expected return; the training loop then
  normalises rewards by it instead of by a sampled estimate;
* ``unclipped()``, the same supervisor without a clip of its own actions to the action
  space's bounds (dartil's MuJoCo experts clip, as SB3's ``predict`` does): what
  ``train(raw_actions=True)`` labels with (:func:`unclipped`); a supervisor without it is
  taken to give its raw actions already;
* ``episode_start(episode, env, seed)``, called as each episode starts (after its env's
  reset, before its first ``act``), with the episode's index in its batch, its env, and
  the int the env was reset with. A controller with per-episode state (a filter, an
  integrator, a plan, a human's session) resets it there, and one with randomness of its
  own seeds it from ``seed``, so that its history is the same on every backend. Each
  active episode of a lockstep batch has its own env, so such a supervisor keys its state
  by the env (``self.state[id(env)]``) and finds it again in ``act``'s ``envs``. The hook
  runs wherever the episode runs (serial, each worker process, each Ray actor). (Not
  ``reset``: supervisors often have a ``reset()`` of their own.)

For a structured observation space (a Gymnasium ``Dict`` or ``Tuple``), the learner sees
each observation flattened (``gymnasium.spaces.flatten``) while the supervisor's
``observations`` keep the structure, batched: a dict (or tuple) of stacked arrays, the
form stable-baselines3's ``predict`` takes.

Supervisors by name (:data:`SUPERVISORS`, :func:`make_supervisor`): ``tabular`` (value
iteration on an exact model), ``planner`` (the driving planner), ``heuristic``
(LunarLander's), ``keyboard`` (a human, :mod:`dartil.teleop`), and whatever a plugin adds
with :func:`register_supervisor`; or an import string ``package.module:object``.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from dartil.mdp import (
    TabularModel,
    evaluate_policy,
    greedy_policy,
    policy_iteration,
    value_iteration,
)
from dartil.validation import env_name

__all__ = [
    "SUPERVISORS",
    "SB3Supervisor",
    "Supervisor",
    "TabularSupervisor",
    "as_supervisor",
    "make_supervisor",
    "register_supervisor",
    "tabular_model_of",
    "unclipped",
]


@runtime_checkable
class Supervisor(Protocol):
    """The supervisor protocol: intended actions for a batch of active episodes."""

    def act(self, observations: np.ndarray, envs: Sequence[gym.Env]) -> np.ndarray: ...


class _CallableSupervisor:
    """Adapts a plain function ``f(observations, envs) -> actions`` to the protocol."""

    def __init__(self, function: Any) -> None:
        self.function = function

    def act(self, observations: np.ndarray, envs: Sequence[gym.Env]) -> np.ndarray:
        return self.function(observations, envs)

    def __repr__(self) -> str:
        return f"CallableSupervisor({self.function!r})"


def as_supervisor(supervisor: Any) -> Supervisor:
    """Return ``supervisor`` as an object with ``act``, wrapping a plain callable."""
    if hasattr(supervisor, "act") and callable(supervisor.act):
        return supervisor
    if callable(supervisor):
        return _CallableSupervisor(supervisor)
    raise TypeError(
        "supervisor must have an act(observations, envs) method or be a callable "
        f"f(observations, envs), got {supervisor!r}"
    )


def unclipped(supervisor: Supervisor) -> Supervisor:
    """``supervisor`` giving its raw actions: its ``unclipped()`` where it offers one (a
    supervisor that clips its own output), else itself."""
    method = getattr(supervisor, "unclipped", None)
    return method() if callable(method) else supervisor


def tabular_model_of(env: gym.Env) -> TabularModel:
    """The exact model of ``env``: its own ``tabular_model()``, or its toy-text ``P`` table."""
    inner = env.unwrapped
    if hasattr(inner, "tabular_model"):
        return inner.tabular_model()
    if hasattr(inner, "P"):
        initial = getattr(inner, "initial_state_distrib", None)
        return TabularModel.from_toy_text(inner.P, initial)
    raise TypeError(
        f"env {env_name(env)} exposes no exact model: it needs a tabular_model() method or a "
        "toy-text P table (env.unwrapped.P)"
    )


class TabularSupervisor:
    """The optimal policy of a finite MDP, solved on its exact model.

    The problem is discounted with ``gamma`` (0.99 by default, as the paper's authors
    used) and solved exactly by policy iteration (:func:`dartil.mdp.policy_iteration`,
    8x faster than value iteration to 1e-10 on the Grid World, with the same policy);
    with a ``tolerance``, value iteration runs to that tolerance instead. Either gives a
    stationary policy over state indices; ties
    between actions are broken towards the lowest action index, so the policy is
    deterministic. The supervisor reads the current state index from the simulator
    (``env.unwrapped.s``, as Gymnasium's toy-text envs and :class:`dartil.GridWorld` keep
    it), i.e. it uses privileged state, not the observation.

    ``value_iteration="authors"`` is the authors' code's solver instead: values floored at
    0, a tolerance of 1e-2, and the Stay action wherever no action's value is above 0
    (their policy keeps Stay unless an action strictly beats 0). It needs an env whose
    actions include ``"Stay"`` (the Grid World). dartil sweeps synchronously where their
    code updated in place; both converge to the same fixed point within the tolerance.

    Attributes:
        policy: ``(S,)`` the supervisor's action for each state index.
        values: ``(S,)`` the optimal discounted values.
        q_values: ``(S, A)`` the optimal discounted action values.
        model: the exact model it was computed on.
    """

    def __init__(
        self,
        model: TabularModel,
        gamma: float = 0.99,
        tolerance: float | None = None,
        floor: float | None = None,
        fallback_action: int | None = None,
    ):
        self.model = model
        self.gamma = gamma
        if tolerance is None and floor is None:
            self.values, self.q_values = policy_iteration(model, gamma=gamma)
        else:
            self.values, self.q_values = value_iteration(
                model, gamma=gamma, tolerance=1e-10 if tolerance is None else tolerance, floor=floor
            )
        self.policy = greedy_policy(self.q_values)
        if fallback_action is not None:
            # The action where no action's value beats the floor (the authors': Stay).
            beaten = self.q_values.max(axis=1) > (0.0 if floor is None else floor)
            self.policy = np.where(beaten, self.policy, fallback_action)

    @classmethod
    def from_env(
        cls,
        env: gym.Env | str,
        gamma: float = 0.99,
        value_iteration: str = "paper",
        tolerance: float | None = None,
        **env_kwargs: Any,
    ):
        """The optimal policy of ``env``'s exact model (an env, or a Gymnasium id made
        with ``env_kwargs``).

        ``value_iteration``: ``"paper"`` (solved exactly, or by value iteration to
        ``tolerance`` where one is given; ties to the lowest action) or ``"authors"`` (see
        the class docs; its tolerance is theirs, 1e-2). ``gamma`` is in (0, 1).
        """
        if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real) or not 0 < gamma < 1:
            raise ValueError(f"gamma must be a number in (0, 1), got {gamma!r}")
        if tolerance is not None and (
            isinstance(tolerance, bool)
            or not isinstance(tolerance, numbers.Real)
            or not tolerance > 0
        ):
            raise ValueError(f"tolerance must be a positive number or None, got {tolerance!r}")
        if isinstance(env, str):
            env = gym.make(env, **env_kwargs)
        elif env_kwargs:
            raise TypeError(
                f"TabularSupervisor.from_env got an env object and options {env_kwargs}: "
                "options other than gamma, value_iteration and tolerance make an env from an id"
            )
        if value_iteration == "paper":
            return cls(tabular_model_of(env), gamma=gamma, tolerance=tolerance)
        if value_iteration != "authors":
            raise ValueError(
                f"value_iteration must be 'paper' or 'authors', got {value_iteration!r}"
            )
        actions = getattr(env.unwrapped, "action_names", None)
        if actions is None or "Stay" not in actions:
            raise ValueError(
                f"value_iteration='authors' needs an env with a 'Stay' action, not {env_name(env)}"
            )
        if tolerance is not None:
            raise ValueError("value_iteration='authors' uses the authors' tolerance (1e-2)")
        stay = list(actions).index("Stay")
        return cls(tabular_model_of(env), gamma, tolerance=1e-2, floor=0.0, fallback_action=stay)

    def act(self, observations: np.ndarray, envs: Sequence[gym.Env]) -> np.ndarray:
        inner = self._unwrapped(envs)
        states = np.fromiter((env.s for env in inner), dtype=np.int64, count=len(inner))
        return self.policy[states]

    def _unwrapped(self, envs: Sequence[gym.Env]) -> list:
        """The envs behind their wrappers; kept for the last tuple of envs asked about
        (``collect`` asks with one tuple for as long as the same episodes run, and a tuple
        held here cannot change), worked out afresh for anything else."""
        kept = self.__dict__.get("_inner")
        if kept is not None and kept[0] is envs:
            return kept[1]
        inner = [env.unwrapped for env in envs]
        if isinstance(envs, tuple):
            self.__dict__["_inner"] = (envs, inner)
        return inner

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_inner", None)  # envs are not part of the supervisor
        return state

    def expected_return(self, horizon: int) -> float:
        """The exact expected undiscounted return of this policy over ``horizon`` steps."""
        return evaluate_policy(self.model, self.policy, horizon)

    def __repr__(self) -> str:
        return f"TabularSupervisor(n_states={self.model.n_states}, gamma={self.gamma})"


class SB3Supervisor:
    """A stable-baselines3 policy as the supervisor: ``model.predict(obs, deterministic=True)``.

    ``SB3Supervisor(model)`` wraps a loaded model (or any object with SB3's ``predict``);
    :meth:`load` reads one from a local ``.zip`` file (``dartil[sb3]``; nothing is
    downloaded). The model sees the observations as the env makes them (structured ones
    batched as a dict of arrays, as SB3 expects).
    """

    def __init__(self, model: Any) -> None:
        if not callable(getattr(model, "predict", None)):
            raise TypeError(f"SB3Supervisor needs a model with predict(obs), got {model!r}")
        self.model = model

    @classmethod
    def load(cls, path: str, algorithm: str | type = "PPO", device: str = "cpu") -> SB3Supervisor:
        """The model saved at ``path`` by ``algorithm`` (a stable-baselines3 class or its
        name: ``"PPO"``, ``"DQN"``, ``"SAC"``, ...) as a supervisor."""
        from pathlib import Path

        if not Path(path).is_file():
            raise FileNotFoundError(f"no stable-baselines3 model file at {path!r}")
        if isinstance(algorithm, str):
            try:
                import stable_baselines3
            except ImportError as error:
                raise ImportError(
                    "SB3Supervisor.load needs stable-baselines3: pip install 'dartil[sb3]'"
                ) from error
            if not hasattr(stable_baselines3, algorithm):
                raise ValueError(f"stable-baselines3 has no algorithm {algorithm!r}")
            algorithm = getattr(stable_baselines3, algorithm)
        return cls(algorithm.load(path, device=device))

    def act(self, observations, envs: Sequence[gym.Env]) -> np.ndarray:
        actions, _ = self.model.predict(observations, deterministic=True)
        return np.asarray(actions)

    def __repr__(self) -> str:
        return f"SB3Supervisor({type(self.model).__name__})"


#: A supervisor maker: ``factory(make_env, **options) -> supervisor``.
SupervisorFactory = Callable[..., Any]


def _tabular(make_env, **options):
    env = make_env()
    try:
        try:
            tabular_model_of(env)
        except TypeError as error:
            raise ValueError(
                f"--supervisor tabular needs an env with an exact model: {error}; give "
                "another supervisor (a built-in name or an import string package.module:object)"
            ) from None
        return TabularSupervisor.from_env(env, **options)
    finally:
        env.close()


def _import_factory(text: str) -> SupervisorFactory:
    def factory(make_env, **options):
        from dartil.plugins import import_object

        return import_object(text, "supervisor")(**options)

    return factory


def _for_env(name: str, factory: SupervisorFactory, env_class: str) -> SupervisorFactory:
    """``factory``, for the envs whose unwrapped class is named ``env_class`` (or derives
    from it) only: a built-in supervisor on another env is refused by name, not failed on
    inside."""

    def checked(make_env, **options):
        env = make_env()
        try:
            found = type(env.unwrapped).__name__
            if all(kind.__name__ != env_class for kind in type(env.unwrapped).__mro__):
                raise ValueError(
                    f"--supervisor {name} acts on a {env_class}; the env is {env_name(env)} "
                    f"({found}): give another supervisor (an import string "
                    "package.module:object)"
                )
        finally:
            env.close()
        return factory(make_env, **options)

    return checked


def _expert(make_env, path: str | None = None):
    """The MuJoCo expert dartil ships for the env's id (or the expert directory ``path``),
    checked against the env's spaces (``--supervisor expert``, ``--supervisor-arg path=DIR``)."""
    from dartil.experts import load_expert

    env = make_env()
    try:
        spec_id = getattr(getattr(env, "spec", None), "id", None)
        if path is None and spec_id is None:
            raise ValueError("--supervisor expert needs an env with a Gymnasium id, or path=DIR")
        expert = load_expert(path or spec_id)
        expert.check_env(env)
    finally:
        env.close()
    return expert


#: Supervisors by name, each a :data:`SupervisorFactory` (``--supervisor NAME``).
SUPERVISORS: dict[str, SupervisorFactory] = {
    "expert": _expert,
    "tabular": _tabular,
    "planner": _for_env(
        "planner", _import_factory("dartil.envs.driving:PlannerSupervisor"), "DrivingEnv"
    ),
    "heuristic": _for_env(
        "heuristic", _import_factory("dartil.envs.lunar:HeuristicSupervisor"), "LunarLander"
    ),
    "keyboard": _import_factory("dartil.teleop:KeyboardSupervisor"),
}


def register_supervisor(name: str, factory: SupervisorFactory) -> None:
    """Make ``--supervisor name`` build ``factory(make_env, **options)`` (for plugins)."""
    if not isinstance(name, str) or not name or ":" in name:
        raise ValueError(f"a supervisor name must be a non-empty string without ':', got {name!r}")
    if not callable(factory):
        raise TypeError(f"the factory of supervisor {name!r} must be callable, got {factory!r}")
    SUPERVISORS[name] = factory


def make_supervisor(spec: Any, make_env: Callable[[], gym.Env], **options) -> Supervisor:
    """A supervisor from a name in :data:`SUPERVISORS`, an import string, or an object.

    An import string may name a supervisor object, a class (made with ``options``), or a
    function ``f(observations, envs)``. Errors name the string and what was expected.
    """
    text = spec if isinstance(spec, str) else None
    try:
        return _made(spec, make_env, options)
    except TypeError as error:  # a class or factory given options it does not take
        if text is None or not options:
            raise
        takes = _options_of(text)
        said = f" (it takes {', '.join(takes)})" if takes else " (it takes no options)"
        if takes is None:
            said = ""
        raise ValueError(f"supervisor {text!r}: bad option in {options}: {error}{said}") from None
    except _Raised as raised:
        error = raised.__cause__
        raise ValueError(
            f"supervisor {text or spec!r} raised {type(error).__name__} while it was made: {error}"
        ) from error


def _options_of(name: str) -> list[str] | None:
    """The keyword options the supervisor ``name`` takes (a built-in's factory, less its
    env maker; an import string's class), or None where they cannot be told."""
    import inspect

    factory = SUPERVISORS.get(name)
    try:
        if factory is None:
            from dartil.plugins import import_object

            factory = import_object(name, "supervisor")
        parameters = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError, ImportError):
        return None
    if name in SUPERVISORS:
        parameters = parameters[1:]  # (make_env)
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return [p.name for p in parameters if p.kind in kinds]


class _Raised(Exception):
    """A supervisor's class raised while it was made (its cause)."""


def _made(spec: Any, make_env, options: dict) -> Supervisor:
    from dartil.plugins import import_object, is_import_string

    if isinstance(spec, str):
        if spec in SUPERVISORS:
            return as_supervisor(SUPERVISORS[spec](make_env, **options))
        if not is_import_string(spec):
            names = ", ".join(sorted(SUPERVISORS))
            raise ValueError(
                f"supervisor {spec!r} is neither a built-in name ({names}) nor an import "
                "string 'package.module:object'"
            )
        spec = import_object(spec, "supervisor")
    if isinstance(spec, type):
        try:
            spec = spec(**options)
        except TypeError:
            raise  # (options it does not take: named by make_supervisor)
        except Exception as error:
            raise _Raised from error
    elif options:
        raise ValueError(f"supervisor options {options} need a class to make, not {spec!r}")
    return as_supervisor(spec)
