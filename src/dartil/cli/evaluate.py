"""``dartil evaluate DIR``: a saved policy's return over fresh episodes, with its s.e."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from dartil.cli.options import (
    add_collection,
    add_normalization,
    add_options,
    backend_config,
    env_maker,
    non_negative,
    positive,
)
from dartil.cli.output import film

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"render": "file", "video": "file"}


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
        help="a supervisor (as train's --supervisor: expert with --supervisor-arg path=DIR "
        "for one's own) to normalise by: its return on the same episodes' seeds is the 1.0",
    )
    add_options(parser, "--supervisor-arg", "a keyword argument of the supervisor")
    add_normalization(parser, "with --supervisor, as train's")
    parser.add_argument(
        "--render",
        metavar="GIF",
        help="also write the first episode as a GIF (an mp4 for a name ending in .mp4)",
    )
    parser.add_argument(
        "--video",
        metavar="MP4",
        help="also write the first episode as an mp4 video (H.264; dartil[lerobot]: PyAV)",
    )
    parser.add_argument(
        "--fps",
        type=positive,
        help="the GIF's frames a second (default: the env's; fewer keep every k-th frame)",
    )
    parser.add_argument(
        "--max-frames", type=positive, help="at most this many frames (more keep every k-th)"
    )
    add_collection(parser)


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.evaluation import evaluate_policy
    from dartil.policy import load_policy

    policy = load_policy(args.policy)
    env_id, env_kwargs = _env_of(args, policy.card)
    make_env = env_maker(env_id, env_kwargs)
    supervisor = None
    if args.supervisor:
        from dartil.supervisors import make_supervisor

        supervisor = make_supervisor(args.supervisor, make_env, **dict(args.supervisor_arg))
    elif args.supervisor_arg or args.normalization != "auto":
        raise ValueError("--supervisor-arg and --normalization apply with --supervisor")
    result = evaluate_policy(
        policy,
        make_env,
        args.episodes,
        args.seed,
        supervisor=supervisor,
        normalization=args.normalization,
        backend=backend_config(args),
    )
    text = (
        f"{env_id}: return {result.mean:.2f} +- {result.sem:.2f} (s.e.) over "
        f"{len(result.returns)} episodes"
    )
    if supervisor is not None:
        text += f"; normalised {result.normalized:.3f} ({_rule(result)})"
    console.print(text + f" ({policy.card.get('method')})")
    outputs = [Path(path) for path in (args.render, args.video) if path]
    if outputs:
        steps, total = _render(args, env_id, env_kwargs, policy, outputs)
        written = " and ".join(str(path) for path in outputs)
        console.print(f"{steps} steps, return {total:g}: wrote {written}")
    return 0


def _render(args: argparse.Namespace, env_id: str, env_kwargs: dict, policy, outputs):
    """The first episode as a GIF and/or an mp4 (``outputs``); on a machine without a
    display, MuJoCo renders offscreen (``MUJOCO_GL=egl`` unless set), and a rendering
    error says what to set."""
    import os

    from dartil.envs.probe import horizon_of

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        env = env_maker(env_id, {**env_kwargs, "render_mode": "rgb_array"})()
        steps, total, _ = film(
            env, policy, args.seed, horizon_of(env), outputs, args.fps, args.max_frames,
        )  # fmt: skip
    except Exception as error:
        said = f"{type(error).__name__} {error}".lower()
        if not any(word in said for word in ("opengl", "glfw", "egl", "osmesa", "mujoco_gl")):
            raise
        raise ValueError(
            f"--render: the env could not render ({type(error).__name__}: {error}); on a "
            "machine without a display set MUJOCO_GL=egl or MUJOCO_GL=osmesa (now "
            f"{os.environ.get('MUJOCO_GL')!r})"
        ) from None
    return steps, total


def _rule(result) -> str:
    """What the normalised reward divides by, in words."""
    if result.normalization == "random":
        return (
            f"(R - R_random) / (R_sup - R_random): the supervisor's {result.supervisor_return:.2f}"
            f", a random policy's {result.random_return:.2f}"
        )
    return f"R / R_sup: the supervisor's {result.supervisor_return:.2f}"


def _env_of(args: argparse.Namespace, card: dict) -> tuple[str, dict]:
    """The env to evaluate in: --env (with --env-arg), else the one the card names, with
    the options it was trained with (its time limit among them)."""
    if args.env:
        return args.env, dict(args.env_arg)
    source = card.get("env_source") or {}
    if not source.get("env"):
        raise ValueError(
            f"the policy in {args.policy} names no Gymnasium env it was trained on: give --env"
        )
    return source["env"], {**source.get("env_kwargs", {}), **dict(args.env_arg)}
