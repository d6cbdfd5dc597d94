"""``dartil expert``: train, evaluate or list the MuJoCo experts (dartil[mujoco])."""

from __future__ import annotations

import argparse

from rich.console import Console

from dartil.cli.options import non_negative, positive

#: What the command writes, by option (none is checked before the work: see
#: :func:`dartil.cli.options.check_paths`).
OUTPUTS: dict[str, str] = {}


def add(commands) -> None:
    parser = commands.add_parser(
        "expert", help="train, evaluate or list the MuJoCo experts (dartil[mujoco])"
    )
    actions = parser.add_subparsers(dest="expert_command", required=True)
    train = actions.add_parser(
        "train",
        help="train an expert (RL Zoo's settings, or an algorithm's defaults for any env), "
        "checkpointed and resumable",
    )
    train.add_argument(
        "env",
        help="a Gymnasium id with a Box action space: Hopper-v5, Walker2d-v5, HalfCheetah-v5 "
        "(the shipped experts' RL Zoo settings), Pendulum-v1 (RL Zoo's SAC), or any other "
        "with --algorithm",
    )
    train.add_argument(
        "--algorithm",
        choices=("ppo", "trpo", "a2c", "sac", "td3"),
        help="the algorithm: RL Zoo's tuned settings where it has them for the env (SAC on "
        "Pendulum-v1 and the MuJoCo v5 tasks), else its library's defaults (the card says "
        "which; default: the env's recipe)",
    )
    train.add_argument(
        "--out", required=True, help="the expert's directory (run again to resume from it)"
    )
    train.add_argument("--steps", type=positive, help="environment steps (default: the recipe's)")
    train.add_argument("--seed", type=non_negative, default=0, help="the training seed")
    train.add_argument(
        "--checkpoint-every", type=positive, default=50_000, help="steps between checkpoints"
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    evaluate = actions.add_parser("eval", help="an expert's return over episodes")
    evaluate.add_argument("env", help="a shipped expert's env id, or an expert's directory")
    evaluate.add_argument("--horizon", type=positive, default=1000, help="T (default 1000)")
    evaluate.add_argument("--episodes", type=positive, default=20, help="episodes (default 20)")
    evaluate.add_argument("--seed", type=non_negative, default=0, help="the first reset seed")
    evaluate.add_argument(
        "--noise",
        type=_noise,
        help="the expert under Gaussian noise N(0, Sigma) on its actions, beside its "
        "noise-free return on the same episodes: 'training' (the noise it was trained "
        "under, where its policy.npz keeps log_std) or a variance v per dimension (v I)",
    )
    evaluate.add_argument(
        "--raw-actions",
        action="store_true",
        help="with --noise: the noise on the raw mean and the sum clamped (the authors' "
        "MuJoCo convention), not on the clipped action",
    )
    actions.add_parser("list", help="the shipped experts and their cards' returns")


def run(args: argparse.Namespace, console: Console) -> int:
    if args.expert_command == "train":
        _train(args, console)
    elif args.expert_command == "eval":
        _evaluate(args, console)
    else:
        _list(console)
    return 0


def _train(args: argparse.Namespace, console: Console) -> None:
    from dartil.experts.training import train_expert

    policy = train_expert(
        args.env,
        args.out,
        algorithm=args.algorithm,
        steps=args.steps,
        seed=args.seed,
        progress=not args.no_progress,
        checkpoint_every=args.checkpoint_every,
    )
    card = policy.card
    returns = ", ".join(
        f"at T = {key.removeprefix('return_T')} {value['mean']:.0f}"
        for key, value in card.items()
        if key.startswith("return_T")
    )
    console.print(
        f"{card['env']}: {card['algorithm']}, {card['steps']:,} steps in "
        f"{card['training_seconds'] / 3600:.2f} h ({card['settings_from']}); return "
        f"{returns}: wrote {args.out}"
    )


def _noise(text: str) -> str | float:
    """``--noise``: ``training`` or a non-negative variance."""
    if text == "training":
        return text
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (value >= 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(
            f"--noise takes 'training' or a variance v >= 0 (Sigma = v I), got {text!r}"
        )
    return value


def _evaluate(args: argparse.Namespace, console: Console) -> None:
    from dartil.experts import load_expert
    from dartil.experts.training import evaluate_policy

    policy = load_expert(args.env)
    env_id = policy.card["env"]
    if args.noise is not None:
        _evaluate_under_noise(policy, env_id, args, console)
        return
    if args.raw_actions:
        raise ValueError("--raw-actions applies with --noise (the convention of the noise)")
    mean, std = evaluate_policy(policy, env_id, args.horizon, args.episodes, args.seed)
    sem = std / max(args.episodes - 1, 1) ** 0.5
    console.print(
        f"{env_id}: return {mean:.1f} +- {sem:.1f} (s.e.) over {args.episodes} episodes "
        f"of T = {args.horizon}"
    )


def _list(console: Console) -> None:
    from dartil.experts import load_expert, shipped_experts

    for name in shipped_experts():
        card = load_expert(name).card
        console.print(
            f"{name}: {card['algorithm']}, {card['steps']:,} steps, return "
            f"{card['return_T1000']['mean']:.0f} (T = 1000), {card['return_T500']['mean']:.0f} "
            "(T = 500)"
        )


def _evaluate_under_noise(policy, env_id: str, args: argparse.Namespace, console: Console) -> None:
    import functools

    import gymnasium as gym
    import numpy as np

    from dartil.evaluation import supervisor_under_noise

    training = args.noise == "training"
    covariance = policy.training_covariance() if training else float(args.noise)
    make_env = functools.partial(gym.make, env_id, max_episode_steps=args.horizon)
    result = supervisor_under_noise(
        policy, make_env, covariance, args.episodes, args.seed, raw_actions=args.raw_actions
    )
    trace = (
        float(np.trace(np.atleast_2d(covariance))) if training else covariance * policy.action_size
    )
    where = "its raw mean, then clamped" if args.raw_actions else "its clipped action, then clipped"
    console.print(
        f"{env_id}: return {result.mean:.1f} +- {result.sem:.1f} (s.e.) over {args.episodes} "
        f"episodes of T = {args.horizon} under N(0, Sigma) "
        f"({'its training noise, ' if training else ''}tr Sigma {trace:.3g}) on {where}; "
        f"{result.supervisor_return:.1f} without noise on the same episodes "
        f"({100 * (result.normalized - 1):+.0f}%)"
    )
