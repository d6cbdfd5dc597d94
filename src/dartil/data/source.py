"""Where an env's data comes from, as a dataset records it (``Dataset.source``)."""

from __future__ import annotations

import json
from typing import Any

from dartil.reprs import stable_repr

__all__ = ["env_source", "spec_source"]


def env_source(env: Any) -> dict | None:
    """The source of the data of ``env``: :func:`spec_source` of its Gymnasium spec;
    None for an env made without one."""
    return spec_source(getattr(env, "spec", None))


def spec_source(spec: Any) -> dict | None:
    """The id and constructor options of a Gymnasium ``EnvSpec`` (its ``render_mode``
    left out: it does not change the data; options at their defaults filled in), as JSON
    values; None without a spec or an id. A time limit other than the registered one
    (``gym.make(id, max_episode_steps=T)``) is one of the options: the same id with
    another T is another env."""
    if spec is None or not getattr(spec, "id", None):
        return None
    options = {**_defaults(spec.entry_point), **(spec.kwargs or {})}
    options = {k: v for k, v in sorted(options.items()) if k != "render_mode"}
    limit = getattr(spec, "max_episode_steps", None)
    if limit is not None and limit != _registered_limit(spec.id):
        options["max_episode_steps"] = int(limit)
    return {"env": spec.id, "env_kwargs": json.loads(json.dumps(options, default=stable_repr))}


def _registered_limit(env_id: str) -> int | None:
    """The time limit ``env_id`` is registered with (None where it is not registered)."""
    import gymnasium as gym

    registered = gym.registry.get(env_id)
    return None if registered is None else registered.max_episode_steps


def _defaults(entry_point) -> dict:
    """The keyword defaults of an env's constructor: an option given at its default is
    the same env as one left out. Empty where the entry point cannot be inspected."""
    import inspect

    from gymnasium.envs.registration import load_env_creator

    try:
        creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
        parameters = inspect.signature(creator).parameters.values()
    except Exception:  # (a C extension, an entry point that does not import here)
        return {}
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {p.name: p.default for p in parameters if p.kind in named and p.default is not p.empty}
