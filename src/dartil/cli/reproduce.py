"""``dartil reproduce``: a figure of the paper (make demo: fig1 at quick scale)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from functools import partial
from pathlib import Path

from rich.console import Console
from rich.table import Table

from dartil.cli.options import (
    add_collection,
    add_tracking,
    backend_config,
    patterns,
    positive,
    tracking_config,
)
from dartil.cli.output import print_claims, print_frame

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"out": "directory"}

#: The options for the named figures, and whether each was given.
_FIGURE_OPTIONS = {
    "--protocol": lambda args: args.protocol != "paper",
    "--dagger-beta-grid": lambda args: args.dagger_beta_grid,
}


def add(commands) -> None:
    parser = commands.add_parser(
        "reproduce",
        help="reproduce a figure of the paper (fig1, fig2, fig4, fig5), the continuous-action "
        "experiments (lunar; mujoco and mujoco-random, the published version's), the "
        "ablations of the authors' settings (ablation, fig4-ablation, mujoco-caps and "
        "mujoco-caps-walker2d), the "
        "gated interactive family beside DART (interactive), or all",
    )
    parser.add_argument(
        "figure",
        help="fig1, fig2, fig4, fig5, lunar, ablation, fig4-ablation, mujoco, mujoco-random, "
        "mujoco-caps, mujoco-caps-walker2d, interactive (interactive-gridworld, "
        "interactive-lunar, interactive-hopper and ThriftyDAgger's "
        "interactive-gridworld-thrifty, interactive-lunar-thrifty and "
        "interactive-hopper-thrifty), all, or a spec file "
        "(JSON)",
    )
    parser.add_argument(
        "--scale",
        choices=("quick", "paper"),
        help="quick (a small version, the default for a named figure) or paper (the paper's)",
    )
    parser.add_argument("--out", default="runs", help="output root (default ./runs)")
    parser.add_argument("--jobs", type=positive, default=1, help="local worker processes")
    parser.add_argument("--resume", action="store_true", help="finish an interrupted run")
    parser.add_argument(
        "--cells",
        type=patterns,
        metavar="PATTERNS",
        help="compute only these cells: comma-separated names or shell patterns, e.g. "
        "'p0-m02-e001' or '*-e001' (trial 1); the figure is made once every cell is done",
    )
    parser.add_argument(
        "--keep-policies",
        action="store_true",
        help="keep each finished cell's final policy in OUT/<figure>/policies/<cell> "
        "(dartil evaluate DIR)",
    )
    parser.add_argument(
        "--protocol",
        choices=("paper", "authors"),
        default="paper",
        help="fig1, fig2, fig4, fig5, mujoco and mujoco-random: the paper's text (default) "
        "or the authors' code's settings (MuJoCo: their action convention, raw labels and "
        "the clamp last)",
    )
    parser.add_argument(
        "--dagger-beta-grid",
        action="store_true",
        help="fig1: add DAgger with beta^n for beta in 0.1..0.9 (the paper's grid search)",
    )
    add_collection(parser)
    add_tracking(parser)


def run(args: argparse.Namespace, console: Console) -> int:
    specs = _figure_specs(args)
    if args.cells is not None and len(specs) > 1:
        raise ValueError(f"--cells chooses cells of one figure, not of {args.figure!r}")
    for spec in specs:
        _reproduce_one(spec, args, console)
    return 0


def _figure_specs(args: argparse.Namespace) -> list:
    """The specs the command runs: named figures at a scale, or a spec file."""
    from dartil.experiments.specs import FIGURE_GROUPS, FIGURES, figure_spec

    if args.figure.endswith(".json"):
        return [_spec_file(args)]
    scale = args.scale or "quick"
    names = sorted(FIGURES) if args.figure == "all" else [args.figure]
    names = list(FIGURE_GROUPS.get(args.figure, names))
    if args.figure == "all" and args.protocol != "paper":
        names = ["fig1", "fig2", "fig4", "fig5", "mujoco", "mujoco-random"]  # (its figures)
    if args.dagger_beta_grid and "fig1" not in names:
        raise ValueError(f"--dagger-beta-grid applies to fig1 (and all), not to {args.figure}")
    specs = []
    for name in names:
        options = {"dagger_beta_grid": True} if name == "fig1" and args.dagger_beta_grid else {}
        specs.append(figure_spec(name, scale, protocol=args.protocol, **options))
    return specs


def _spec_file(args: argparse.Namespace):
    """The spec file ``args.figure`` (JSON), at ``--scale`` if given."""
    import json

    from dartil.experiments.specs import FigureSpec

    given = [f for f, on in _FIGURE_OPTIONS.items() if on(args)]
    if given:
        raise ValueError(
            f"{', '.join(given)} applies to the named figures (fig1, ...), not to a spec "
            f"file: {args.figure} says its own protocol and lines"
        )
    path = Path(args.figure)
    if not path.is_file():
        raise ValueError(f"spec file {args.figure!r} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"spec file {args.figure!r} is not valid JSON: {error}") from None
    try:
        spec = FigureSpec.from_dict(data)
    except ValueError as error:
        raise ValueError(f"spec file {args.figure!r}: {error}") from None
    return spec.at_scale(args.scale) if args.scale else spec


def _iteration_lines(spec, console: Console) -> bool:
    """Whether a log should show each iteration: off a terminal, where cells are slow (the
    domains that checkpoint them: driving, LunarLander)."""
    from dartil.experiments.domains import DOMAINS

    return not sys.stdout.isatty() and DOMAINS[spec.domain].checkpoints


def _update_bar(bar, task, done: int, total: int) -> None:
    bar.update(task, completed=done, total=total)
    if not sys.stdout.isatty():  # a log (nohup, a batch job): one line a task
        elapsed = bar.tasks[task].elapsed or 0.0
        bar.console.print(
            f"{bar.tasks[task].description}: {done}/{total} done, {elapsed / 60:.1f} min"
        )


def _reproduce_one(spec, args: argparse.Namespace, console: Console) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from dartil.experiments.figures import draw
    from dartil.experiments.runner import run_figure

    start = time.perf_counter()
    columns = ("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn())
    with Progress(*columns, TimeRemainingColumn(), console=console, transient=True) as bar:
        task = bar.add_task(f"{spec.run_name} cells", total=None)
        frame = run_figure(
            spec,
            args.out,
            jobs=args.jobs,
            resume=args.resume,
            scale=args.scale or ("custom" if args.figure.endswith(".json") else "quick"),
            on_progress=partial(_update_bar, bar, task),
            backend=backend_config(args),
            warn=lambda message: console.print(f"dartil: warning: {message}"),
            # Off a terminal (a log), a line per iteration of each hour-long cell as well.
            tracking=dataclasses.replace(
                tracking_config(args), lines=_iteration_lines(spec, console)
            ),
            cells=args.cells,
            keep_policies=args.keep_policies,
        )
    directory = Path(args.out) / spec.run_name
    if frame is None:  # --cells, or cells another run holds: others are still to come
        chosen = "the chosen cells" if args.cells is not None else "this run's cells"
        console.print(
            f"{spec.run_name}: {chosen} are done in {time.perf_counter() - start:.1f} "
            f"s; other cells are not yet (`dartil status {directory}`), so no table or plot: "
            "the figure is made by a run that finishes the last cell"
        )
        return
    if spec.name.endswith("ablation"):
        _print_ablation(console, frame, spec)
    else:
        _print_summaries(console, frame, spec)
    print_claims(console, frame, spec)
    paths = draw(frame, spec, directory / spec.name)
    console.print(
        f"{spec.run_name}: {len(frame)} rows in {time.perf_counter() - start:.1f} s; "
        f"table {directory / 'results.csv'}; plot {paths[0]}"
    )


def _print_summaries(console: Console, frame, spec) -> None:
    """Per metric and panel, every line's last iteration."""
    from dartil.experiments.domains import DOMAINS
    from dartil.experiments.plots import final_summary

    noise = DOMAINS[spec.domain].noise_column
    for metric in spec.metrics:
        summary = final_summary(frame, metric).set_index("method")
        if metric in summary.columns:  # (the loss, which the summary has already)
            summary = summary.drop(columns=metric)
        summary = summary.rename(columns={"mean": metric})
        columns = tuple(dict.fromkeys(("x", metric, "sem", "surrogate_loss_rate", noise)))
        for panel in spec.panels:
            held = frame.loc[frame["panel"] == panel.name, "environment"].nunique()
            print_frame(
                console,
                summary[summary["panel"] == panel.name],
                f"{spec.title}: {panel.name}, {spec.label_of(metric).lower()} at the last "
                f"iteration, {held} {spec.units}",
                columns,
            )


def _print_ablation(console: Console, frame, spec) -> None:
    from dartil.experiments.ablation import ablation_table

    for metric in spec.metrics:
        table = ablation_table(frame, spec, metric)
        what = spec.label_of(metric).lower()
        grid = Table(title=f"{spec.title}: {what} at the last iteration (change)")
        grid.add_column("variant")
        lines = list(dict.fromkeys(table["line"]))
        for line in lines:
            grid.add_column(line, justify="right")
        for variant, rows in table.groupby("variant", sort=False):
            cells = rows.set_index("line")
            grid.add_row(
                variant,
                *(
                    f"{cells.loc[line, 'value']:.2f} +- {cells.loc[line, 'sem']:.2f} "
                    f"({cells.loc[line, 'change']:+.2f})"
                    for line in lines
                ),
            )
        console.print(grid)
