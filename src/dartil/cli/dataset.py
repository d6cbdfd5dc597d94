"""``dartil dataset``: what a saved dataset holds, and its export to and import from the
layouts of the neighbouring libraries (Minari, imitation's)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

#: What the command writes, by option (checked before any work).
OUTPUTS = {"out": "file"}


def add(commands) -> None:
    parser = commands.add_parser(
        "dataset", help="a saved dataset's contents; export to Minari or imitation, import"
    )
    actions = parser.add_subparsers(dest="dataset_command", required=True)
    info = actions.add_parser("info", help="a dataset file's episodes, steps and source")
    info.add_argument("file", help="a dataset file (train --save-data)")
    export = actions.add_parser(
        "export", help="write a dataset file as a Minari dataset or in imitation's layout"
    )
    export.add_argument("file", help="a dataset file (train --save-data)")
    export.add_argument("--format", choices=("minari", "imitation"), required=True)
    export.add_argument(
        "--to",
        required=True,
        metavar="TARGET",
        help="minari: the dataset id, (namespace/)name-vN, kept under $MINARI_DATASETS_PATH "
        "or ~/.minari/datasets; imitation: a directory",
    )
    export.add_argument(
        "--env",
        help="minari: the Gymnasium id Minari records to recover the env (default: the env "
        "the dataset was collected in)",
    )
    imported = actions.add_parser("import", help="a local Minari dataset as a dataset file")
    imported.add_argument("dataset_id", help="the local Minari dataset's id")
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
    exported = dataset.to_minari(args.to, env=made)
    console.print(
        f"{dataset.n_episodes} episodes written as the Minari dataset {args.to} "
        f"({exported.total_steps} steps)"
    )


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
    dataset = Dataset.from_minari(args.dataset_id)
    written = dataset.save(out)
    console.print(
        f"the Minari dataset {args.dataset_id}: {dataset.n_episodes} episodes, "
        f"{len(dataset)} steps, written to {written}"
    )
    return 0
