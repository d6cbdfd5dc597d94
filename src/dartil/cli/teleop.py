"""``dartil teleop``: demonstrations by keyboard with noise injected, then the learner."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from dartil.cli.options import (
    action_space,
    add_options,
    env_maker,
    non_negative,
    positive,
    probability,
)

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"out": "file"}

#: What ``dartil teleop driving|lunar`` means: the env id, its options and the key map.
_ENVS = {
    "driving": ("dartil/Driving-v0", {"render_mode": "rgb_array"}, "driving"),
    "lunar": ("LunarLander-v3", {"continuous": True, "render_mode": "rgb_array"}, "lunar"),
}

#: The noise where its flag is not given: eps-greedy, or Gaussian ``v I``.
_EPSILON, _COVARIANCE = 0.2, 0.05


def add(commands) -> None:
    parser = commands.add_parser(
        "teleop",
        help="demonstrate by keyboard with noise injected (DART), then train and show the learner",
    )
    parser.add_argument("env", help="driving, lunar, or a Gymnasium id (with --keys)")
    add_options(parser, "--env-arg", "a keyword argument of the env")
    parser.add_argument("--keys", choices=("driving", "lunar"), help="the key map (for an id)")
    parser.add_argument("--episodes", type=positive, default=5, help="demonstrations (5)")
    parser.add_argument(
        "--epsilon",
        type=probability,
        help=f"eps-greedy noise, discrete actions ({_EPSILON})",
    )
    parser.add_argument(
        "--covariance",
        type=float,
        help=f"Gaussian noise v I, continuous actions ({_COVARIANCE})",
    )
    parser.add_argument(
        "--out",
        default="demonstrations.data",
        help="dataset file, saved after every episode (an existing one is refused without "
        "--append)",
    )
    parser.add_argument(
        "--append",
        action="store_true",
        help="add this session's demonstrations to those already in --out",
    )
    parser.add_argument(
        "--learner", help="learner to fit (default: cnn for driving, else torch-mlp)"
    )
    add_options(parser, "--learner-arg", "a keyword argument of the learner")
    parser.add_argument("--fps", type=float, default=10.0, help="steps per second (10)")
    parser.add_argument("--scale", type=positive, default=2, help="window pixels per pixel (2)")
    parser.add_argument("--seed", type=non_negative, default=0, help="root seed (default 0)")
    parser.add_argument("--no-rollout", action="store_true", help="do not show the learner")
    parser.add_argument(
        "--script", help="a JSON list of the keys held at each step (headless runs, tests)"
    )
    parser.add_argument(
        "--takeover",
        action="store_true",
        help="HG-DAgger with you as the gate: the learner, fitted on --out's demonstrations, "
        "drives; hold Space to take over. Only your segments are kept (with the noise), "
        "added to --out",
    )


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.learners import make_learner
    from dartil.teleop import KeyboardSupervisor, teleop

    env_id, options, keys = _ENVS.get(args.env, (args.env, {}, args.keys))
    if keys is None:
        raise ValueError(f"--keys driving|lunar is needed to teleoperate {args.env!r}")
    if args.keys is not None and args.keys != keys:
        raise ValueError(f"--keys {args.keys}: {args.env} uses the {keys!r} key map")
    make_env = env_maker(env_id, {**options, **dict(args.env_arg)}, "env")
    noise = _noise(args, action_space(make_env))
    script = _script(args)
    learner_name = args.learner or ("cnn" if keys == "driving" else "torch-mlp")
    learner = make_learner(learner_name, **dict(args.learner_arg))
    keyboard = KeyboardSupervisor(keys, fps=args.fps, scale=args.scale, script=script)
    takeover = "; hold Space to take over from the learner" if args.takeover else ""
    console.print(
        f"dartil teleop {args.env}: {keyboard.key_map.help}{takeover}; close the window to stop"
    )
    result = teleop(
        make_env,
        keyboard,
        noise,
        episodes=args.episodes,
        out=args.out,
        learner=learner,
        seed=args.seed,
        show_rollout=not args.no_rollout,
        append=args.append,
        takeover=args.takeover,
    )
    data = result.data
    took = f"; {result.takeovers} takeovers this session" if args.takeover else ""
    console.print(
        f"{data.n_episodes} demonstrations ({len(data)} steps, {noise.label}) saved to "
        f"{result.path}{took}" + (" (the window was closed)" if result.closed else "")
    )
    if result.rollout_return is not None:
        console.print(f"the learner's rollout: return {result.rollout_return:.2f}")
    return 0


def _noise(args: argparse.Namespace, space):
    """``--epsilon`` on a discrete action space, ``--covariance`` on a continuous one; the
    other flag is refused, not ignored."""
    import gymnasium as gym

    from dartil.noise import EpsilonGreedy, Gaussian

    discrete = isinstance(space, gym.spaces.Discrete)
    flag, value = ("--covariance", args.covariance) if discrete else ("--epsilon", args.epsilon)
    if value is not None:
        kind = "discrete" if discrete else "continuous"
        use = "--epsilon" if discrete else "--covariance"
        raise ValueError(
            f"{flag} does not apply to {args.env}'s {kind} actions ({space}): use {use}"
        )
    if discrete:
        return EpsilonGreedy(_EPSILON if args.epsilon is None else args.epsilon)
    return Gaussian(_COVARIANCE if args.covariance is None else args.covariance)


def _script(args: argparse.Namespace) -> list | None:
    """``--script``: the keys held at each step, a JSON list of key lists."""
    import json

    if not args.script:
        return None
    try:
        script = json.loads(Path(args.script).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"--script {args.script!r} is not JSON ({error})") from None
    if not isinstance(script, list) or not all(isinstance(s, list) for s in script):
        raise ValueError(f"--script {args.script!r} must hold a JSON list of key lists")
    return script
