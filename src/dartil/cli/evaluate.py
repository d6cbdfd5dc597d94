"""``dartil evaluate DIR``: a saved policy's return over fresh episodes, with its s.e."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from dartil.cli.options import (
    add_collection,
    add_options,
    backend_config,
    env_maker,
    non_negative,
    positive,
)
from dartil.cli.output import film

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"render": "file"}


def add(commands) -> None:
    parser = commands.add_parser(
        "evaluate", help="a saved policy's return (train --save-learner), with its s.e."
    )
    parser.add_argument("policy", metavar="DIR", help="the policy's directory")
    parser.add_argument("--env", help="a Gymnasium id (default: the env it was trained on)")
    add_options(parser, "--env-arg", "a keyword argument of the env")
    parser.add_argument("--episodes", type=positive, default=20, help="episodes (default 20)")
    parser.add_argument("--seed", type=non_negative, default=0, help="root seed of the episodes")
    parser.add_argument(
        "--supervisor",
        help="a supervisor (as train's --supervisor) to normalise by: its return on the same "
        "episodes' seeds is the 1.0",
    )
    parser.add_argument("--render", metavar="GIF", help="also write a GIF of the first episode")
    add_collection(parser)


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.policy import load_policy

    policy = load_policy(args.policy)
    env_id, env_kwargs = _env_of(args, policy.card)
    make_env = env_maker(env_id, env_kwargs)
    request = _request(make_env, policy, args)
    returns = _returns(make_env, policy, request, args)
    mean, sem = returns.mean(), returns.std(ddof=1) / max(len(returns), 2) ** 0.5
    text = f"{env_id}: return {mean:.2f} +- {sem:.2f} (s.e.) over {len(returns)} episodes"
    if args.supervisor:
        from dartil.supervisors import make_supervisor

        supervisor = make_supervisor(args.supervisor, make_env)
        expert = _returns(make_env, supervisor, request, args).mean()
        text += f"; normalised {mean / expert:.3f} (the supervisor's {expert:.2f})"
    console.print(text + f" ({policy.card.get('method')})")
    if args.render:
        env = env_maker(env_id, {**env_kwargs, "render_mode": "rgb_array"})()
        steps, total, _ = film(env, policy, args.seed, request.horizon, Path(args.render))
        console.print(f"{steps} steps, return {total:g}: wrote {args.render}")
    return 0


def _env_of(args: argparse.Namespace, card: dict) -> tuple[str, dict]:
    """The env to evaluate in: --env (with --env-arg), else the one the card names."""
    if args.env:
        return args.env, dict(args.env_arg)
    source = card.get("env_source") or {}
    if not source.get("env"):
        raise ValueError(
            f"the policy in {args.policy} names no Gymnasium env it was trained on: give --env"
        )
    return source["env"], {**source.get("env_kwargs", {}), **dict(args.env_arg)}


def _request(make_env, policy, args: argparse.Namespace):
    """The ``--episodes`` episodes' rollout request, from one probe of the env (which
    also checks the policy's spaces against it)."""
    from dartil.envs.probe import horizon_of
    from dartil.methods import Behaviour
    from dartil.rollout import Purpose, RolloutRequest, action_space_of, episode_seeds

    probe = make_env()
    try:
        policy.check_env(probe)
        space, horizon = action_space_of(probe.action_space), horizon_of(probe)
    finally:
        probe.close()
    seeds = episode_seeds(args.seed, 0, Purpose.EVALUATE, args.episodes)
    # (a regressor's actions just past a bound are clipped to it, not refused)
    return RolloutRequest(seeds, Behaviour(), horizon, space, record=False, clip_supervisor=True)


def _returns(make_env, actor, request, args: argparse.Namespace):
    """The returns of ``actor`` acting alone in ``request``'s episodes on the backend."""
    from dartil.backends import make_backend

    backend = make_backend(backend_config(args))
    backend.start(make_env, actor)
    try:
        return backend.rollouts(request).returns
    finally:
        backend.close()
