"""``dartil compare``: a comparison of the methods on random Grid Worlds, or on any env."""

from __future__ import annotations

import argparse
import time

from rich.console import Console

from dartil.cli.options import (
    Task,
    add_budget,
    backend_config,
    check_clip,
    check_method_args,
    kept,
    key_parts,
    method_names,
    method_of,
    non_negative,
    positive,
    resolve_learner,
    tracking_config,
    write_output,
)
from dartil.cli.output import counted, noise_column, print_frame
from dartil.experiments.domains import GRIDWORLD_ID
from dartil.methods import METHODS, PAPER_METHODS

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"out": "file", "plot": "file", "checkpoint": "directory"}

#: The defaults: random Grid Worlds, or root seeds on any other env.
_LAYOUTS, _TRIALS = 10, 5


def add(commands) -> None:
    parser = commands.add_parser(
        "compare",
        help="compare BC, DAgger, 50/50, fixed noise and DART on Grid Worlds or any env",
    )
    parser.add_argument(
        "--layouts",
        type=positive,
        help=f"random Grid Worlds (the Grid World only; default {_LAYOUTS})",
    )
    parser.add_argument(
        "--first-layout",
        type=non_negative,
        help="first layout_seed (the Grid World only; default 0)",
    )
    parser.add_argument(
        "--trials",
        type=positive,
        help=f"root seeds (any env but the Grid World; default {_TRIALS})",
    )
    parser.add_argument(
        "--methods",
        type=method_names,
        default=PAPER_METHODS,
        help=f"comma-separated methods of {', '.join(METHODS)} (default: the paper's, "
        f"{', '.join(PAPER_METHODS)})",
    )
    add_budget(parser)
    parser.add_argument("--out", help="also write the per-iteration table to this CSV file")
    parser.add_argument("--plot", help="also draw normalised reward against demonstrations here")
    parser.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="keep each run's state in DIR/<layout or trial>/<method> after every iteration; "
        "the same command again reads the finished runs back and goes on",
    )


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.experiments.compare import plot_comparison
    from dartil.plugins import load_plugins

    load_plugins(args.plugin)  # (again in Task.of off the Grid World: imports are once)
    check_method_args(args, args.methods)
    on_grid = args.env == GRIDWORLD_ID and args.supervisor == "tabular" and not args.env_arg
    layouts, trials = _units(args, on_grid)
    found = None if on_grid else Task.of(args)
    discrete = on_grid or found.discrete
    resolve_learner(args, discrete)
    check_clip(args, discrete)
    methods = [method_of(args, name, discrete) for name in args.methods]
    start = time.perf_counter()
    if on_grid:
        frame = _compare(args, console, methods, layouts, len(layouts), None)
        where = f"Grid World, {counted(len(layouts), 'layout')}"
    else:
        frame = _compare(args, console, methods, trials, trials, found)
        where = f"{args.env}, {counted(trials, 'trial')}"
    _print_summary(args, console, frame, where, len(layouts) if on_grid else trials, discrete)
    console.print(f"{len(frame)} rows in {time.perf_counter() - start:.1f} s")
    if args.out:
        write_output(args.out, frame.to_csv(index=False))
        console.print(f"table written to {args.out}")
    if args.plot:
        paths = plot_comparison(frame, args.plot, title=where)
        console.print(f"plot written to {paths[0]}")
    return 0


def _compare(args: argparse.Namespace, console: Console, methods: list, which, units: int, found):
    """The comparison's table: on the Grid World (``found`` None) a new random layout
    per unit of ``which`` (a range of layouts), else ``which`` trials of the task
    ``found``; with a progress bar, and its finished runs kept if it stops."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from dartil.experiments.compare import comparison, gridworld_comparison
    from dartil.experiments.domains import Setting

    columns = ("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn())
    finished: list = []  # each finished run's rows, kept if the comparison stops
    keeping = kept(args, finished, units * len(methods), "runs", _rows_csv)
    progress = Progress(*columns, TimeRemainingColumn(), console=console, transient=True)
    with keeping, progress as bar:
        task = bar.add_task("runs", total=units * len(methods))
        key = list(which) if found is None else which  # (for the key: which layouts)
        options = _options(args, methods, key, lambda: bar.advance(task), finished.append)
        if found is None:  # the paper's comparison: a new random Grid World per layout
            supervisor = dict(args.supervisor_arg)  # (value_iteration="authors")
            return gridworld_comparison(
                which, methods, options=options, supervisor_options=supervisor
            )
        setting = Setting(found.make_env, found.supervisor)
        name = args.env.replace("/", "-")
        return comparison(setting, which, methods, name=name, options=options)


def _options(args: argparse.Namespace, methods: list, which, on_cell, on_rows):
    """The comparison's options, as the command line gives them."""
    from dartil.experiments.compare import CompareOptions
    from dartil.run_config import Budget, DataOptions

    return CompareOptions(
        learner=args.learner,
        learner_options=tuple(args.learner_arg),
        budget=Budget(
            args.iterations,
            args.batch_size,
            args.eval_rollouts,
            supervisor_rollouts=args.supervisor_rollouts,
        ),
        data=DataOptions(clip_supervisor=args.clip_supervisor, raw_actions=args.raw_actions),
        backend=backend_config(args),
        checkpoint=args.checkpoint,
        normalization=args.normalization,
        seed=args.seed,
        on_cell=on_cell,
        on_rows=on_rows,
        tracking=tracking_config(args),
        tracking_name=f"compare/{_key(args, methods, which)[:8]}",
    )


def _print_summary(
    args: argparse.Namespace, console: Console, frame, where: str, units: int, discrete: bool
):
    """Each method's final iteration, over the layouts or trials."""
    from dartil.experiments.compare import summarise

    summary = summarise(frame)
    scale = "1.0 = the supervisor"
    if "random" in set(frame.get("normalization", ())):
        scale += ", 0 = random"  # (mixed rules have had their warning)
    title = (
        f"{where}, M = {args.batch_size}, N = {args.iterations}, {args.learner}: the final "
        f"iteration (normalised reward {scale})"
    )
    shown = ("demonstrations", "extra_rollouts", "normalized_reward", "sem")
    if (summary["runs"] < units).any():  # some runs had no normalised reward (a warning)
        shown = (*shown, "runs")
    column = noise_column(summary, discrete)
    print_frame(console, summary, title, (*shown, "surrogate_loss_rate", column))


def _units(args: argparse.Namespace, on_grid: bool) -> tuple[range, int]:
    """The layouts (the paper's Grid World comparison) or the trials (any other task)
    the command runs; the options of the other kind are refused, not ignored."""
    if on_grid:
        given = {"--trials": args.trials}
    else:
        given = {"--layouts": args.layouts, "--first-layout": args.first_layout}
    unused = [flag for flag, value in given.items() if value is not None]
    if unused:
        why = (
            "the Grid World with its tabular supervisor compares on --layouts"
            if on_grid
            else "only the Grid World with its tabular supervisor and no --env-arg compares "
            f"on random layouts; --env {args.env} here runs --trials"
        )
        raise ValueError(f"{', '.join(unused)} does not apply: {why}")
    first = args.first_layout or 0
    layouts = range(first, first + (args.layouts or _LAYOUTS))
    return layouts, args.trials or _TRIALS


def _key(args: argparse.Namespace, methods: list, units) -> str:
    """The key of a comparison, of everything its results depend on (as train's;
    ``units``: its layouts or its number of trials): in its runs' tracking names, so that
    two comparisons are separate runs there."""
    from dartil.checkpoint import run_key

    return run_key(methods=methods, units=units, **key_parts(args))


def _rows_csv(runs: list[list[dict]]) -> str:
    import pandas as pd

    return pd.DataFrame([row for rows in runs for row in rows]).to_csv(index=False)
