"""``dartil dataset``: what a saved dataset holds, and its export to and import from the
layouts of the neighbouring libraries (Minari, imitation's, LeRobot's)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from dartil.cli.options import add_options, positive

#: What the command writes, by option (checked before any work).
OUTPUTS = {"out": "file"}


def add(commands) -> None:
    parser = commands.add_parser(
        "dataset",
        help="a saved dataset's contents; export to Minari, imitation or LeRobot, import",
    )
    actions = parser.add_subparsers(dest="dataset_command", required=True)
    info = actions.add_parser("info", help="a dataset file's episodes, steps and source")
    info.add_argument("file", help="a dataset file (train --save-data)")
    export = actions.add_parser(
        "export",
        help="write a dataset file as a Minari dataset, in imitation's layout or as a "
        "LeRobot dataset (v3.0)",
    )
    export.add_argument("file", help="a dataset file (train --save-data)")
    export.add_argument("--format", choices=("minari", "imitation", "lerobot"), required=True)
    export.add_argument(
        "--to",
        required=True,
        metavar="TARGET",
        help="minari: the dataset id, (namespace/)name-vN, kept under $MINARI_DATASETS_PATH "
        "or ~/.minari/datasets; imitation and lerobot: a new directory",
    )
    export.add_argument(
        "--env",
        help="minari: the Gymnasium id Minari records to recover the env (default: the env "
        "the dataset was collected in)",
    )
    export.add_argument(
        "--supervisor",
        help="minari: a supervisor (as train's --supervisor) whose mean return, and a random "
        "policy's, are the dataset's ref_max_score and ref_min_score",
    )
    add_options(export, "--supervisor-arg", "a keyword argument of the supervisor")
    export.add_argument(
        "--reference-episodes",
        type=positive,
        default=100,
        help="minari: the episodes each reference score averages (default 100, Minari's)",
    )
    export.add_argument(
        "--fps", type=float, default=10.0, help="lerobot: frames a second (default 10)"
    )
    export.add_argument(
        "--task", help="lerobot: the task's text (default: 'imitate the supervisor on ENV')"
    )
    imported = actions.add_parser(
        "import", help="a local Minari dataset or a LeRobot dataset as a dataset file"
    )
    imported.add_argument(
        "dataset_id", help="the local Minari dataset's id, or a LeRobot dataset's directory"
    )
    imported.add_argument(
        "--format",
        choices=("minari", "lerobot"),
        default="minari",
        help="what dataset_id names (default minari)",
    )
    imported.add_argument("--out", required=True, help="the dataset file to write")
    imported.add_argument(
        "--overwrite", action="store_true", help="replace an existing --out (else refused)"
    )


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.data import Dataset

    if args.dataset_command == "import":
        return _import(args, console)
    dataset = Dataset.load(args.file)
    if args.dataset_command == "info":
        _info(console, args.file, dataset)
    else:
        _export(args, console, dataset)
    return 0


def _info(console: Console, path: str, dataset) -> None:
    import numpy as np

    iterations = sorted({int(i) for i in np.asarray(dataset.episode_iteration)})
    source = dataset.source or {}
    env = source.get("env", "an env without a Gymnasium id")
    options = source.get("env_kwargs") or {}
    console.print(
        f"{path}: {dataset.n_episodes} episodes, {len(dataset)} steps, iterations "
        f"{iterations[0]} to {iterations[-1]}; collected in {env} {options or ''}".rstrip()
    )


def _export(args: argparse.Namespace, console: Console, dataset) -> None:
    if args.format != "minari" and args.supervisor is not None:
        raise ValueError("--supervisor (the reference scores) applies to --format minari")
    if args.format == "lerobot":
        if args.env is not None:
            raise ValueError("--env applies to --format minari")
        written = dataset.to_lerobot(args.to, fps=args.fps, task=args.task)
        console.print(
            f"{dataset.n_episodes} episodes written as a LeRobot dataset (v3.0) to {written}"
        )
        return
    if args.format == "imitation":
        if args.env is not None:
            raise ValueError("--env applies to --format minari")
        written = dataset.to_imitation(args.to)
        console.print(f"{dataset.n_episodes} episodes written in imitation's layout to {written}")
        return
    env = args.env or (dataset.source or {}).get("env")
    if env is None:
        raise ValueError(
            f"{args.file} records no Gymnasium env it was collected in: give --env (the id "
            "Minari records to recover it)"
        )
    options = {} if args.env else (dataset.source or {}).get("env_kwargs") or {}
    made = _env_spec(env, options)
    scores = _reference_scores(args, env, options)
    exported = dataset.to_minari(args.to, env=made, eval_env=made, **scores)
    shown = ""
    if scores:
        shown = f"; reference scores {scores['ref_min_score']:.3f} (random) to "
        shown += f"{scores['ref_max_score']:.3f} (the supervisor)"
    console.print(
        f"{dataset.n_episodes} episodes written as the Minari dataset {args.to} "
        f"({exported.total_steps} steps){shown}"
    )


def _reference_scores(args: argparse.Namespace, env: str, options: dict) -> dict:
    """Minari's ref_min_score and ref_max_score: a random policy's and ``--supervisor``'s
    mean returns on the env the data was collected in (none without --supervisor)."""
    if args.supervisor is None:
        if args.supervisor_arg:
            raise ValueError("--supervisor-arg needs --supervisor")
        return {}
    from dartil.cli.options import env_maker
    from dartil.evaluation import reference_returns
    from dartil.supervisors import make_supervisor

    make_env = env_maker(env, options)
    supervisor = make_supervisor(args.supervisor, make_env, **dict(args.supervisor_arg))
    low, high = reference_returns(supervisor, make_env, args.reference_episodes)
    return {
        "ref_min_score": low,
        "ref_max_score": high,
        "num_episodes_average_score": args.reference_episodes,
    }


def _env_spec(env_id: str, options: dict):
    """The Gymnasium spec of ``env_id`` with the options the data was collected with."""
    import dataclasses

    import gymnasium as gym

    try:
        spec = gym.spec(env_id)
    except gym.error.Error as error:
        raise ValueError(f"--env {env_id!r}: {error}") from None
    limit = options.get("max_episode_steps")
    kwargs = {k: v for k, v in options.items() if k != "max_episode_steps"}
    return dataclasses.replace(
        spec,
        kwargs={**(spec.kwargs or {}), **kwargs},
        **({} if limit is None else {"max_episode_steps": int(limit)}),
    )


def _import(args: argparse.Namespace, console: Console) -> int:
    from dartil.data import Dataset

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise FileExistsError(
            f"--out {out} exists: give --overwrite to replace it, or another path"
        )
    if args.format == "lerobot":
        dataset, what = Dataset.from_lerobot(args.dataset_id), "the LeRobot dataset"
    else:
        dataset, what = Dataset.from_minari(args.dataset_id), "the Minari dataset"
    written = dataset.save(out)
    console.print(
        f"{what} {args.dataset_id}: {dataset.n_episodes} episodes, "
        f"{len(dataset)} steps, written to {written}"
    )
    return 0
