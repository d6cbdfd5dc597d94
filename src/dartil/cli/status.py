"""``dartil status``: where each cell of a figure run stands, and its results so far."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table
from rich.text import Text

from dartil.cli.options import write_output
from dartil.cli.output import print_claims

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"table": "file", "plot": "file"}


def add(commands) -> None:
    parser = commands.add_parser(
        "status",
        help="where each cell of a figure run stands (done, checkpointed, ...) and which "
        "run computes it now (its pid and host)",
    )
    parser.add_argument("run", help="the run's directory, e.g. runs/fig4 (OUT/<figure>)")
    parser.add_argument(
        "--results",
        action="store_true",
        help="also print the results so far: per method and iteration, the mean and "
        "standard error over the finished cells, and J/T",
    )
    parser.add_argument(
        "--plot",
        metavar="FILE",
        help="also draw the figure over the finished cells so far as FILE (.png and "
        ".svg); each line's legend says how many of its trials it has",
    )
    parser.add_argument(
        "--table",
        metavar="FILE",
        help="also write the finished cells' rows so far as a CSV FILE, in the columns of "
        "the run's results.csv (which the run writes only once every cell is done)",
    )


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.experiments.runner import run_status

    directory = Path(args.run)
    if not (directory / "spec.json").exists() and (directory.parent / "spec.json").exists():
        directory = directory.parent  # (given a file or folder inside the run)
    if not (directory / "spec.json").exists():
        raise ValueError(f"{args.run!r} is not a figure run's directory (it has no spec.json)")
    cells = run_status(directory)
    console.print(_cells_table(directory, cells))
    _print_counts(cells, console)
    _print_machines(cells, console)
    if args.results or args.plot or args.table:
        _so_far(args, directory, cells, console)
    return 0


def _cells_table(directory: Path, cells) -> Table:
    """A row per cell: its method, trial, state and when it was last written."""
    table = Table(title=Text(str(directory)))
    for column in ("cell", "method", "trial", "state (iterations)", "last written"):
        table.add_column(column)
    for cell in cells:
        when = (
            ""
            if cell.modified is None
            else time.strftime("%Y-%m-%d %H:%M", time.localtime(cell.modified))
        )
        table.add_row(cell.cell, cell.method, str(cell.environment), _state(cell), when)
    return table


def _state(cell) -> str:
    """A cell's state in words: done, checkpointed (how far), running, ..."""
    state = cell.state
    if state == "checkpointed":
        state = f"checkpointed: {cell.iteration + 1}/{cell.iterations} done"
        if cell.progress:
            state += " (" + ", ".join(f"{value:.4g}" for value in cell.progress) + ")"
    if cell.fit_saved is not None:
        count, unit = cell.fit_saved
        state += f", next fit: {count} {unit if count != 1 else unit[:-1]} saved"
    if cell.holder is not None:
        state += ", running"
    return state


def _print_counts(cells, console: Console) -> None:
    """How many cells are in each state, and those running now."""
    from collections import Counter

    from dartil.files import holder_note

    counts = Counter(cell.state for cell in cells)
    order = ("done", "checkpointed", "started", "unsound", "not started")
    parts = [f"{counts[state]} {state}" for state in order]
    console.print(f"{len(cells)} cells: " + ", ".join(p for p in parts if not p.startswith("0 ")))
    for cell in cells:
        if cell.holder is not None:
            console.print(f"running now: {cell.cell}{holder_note(cell.holder)}")


def _so_far(args: argparse.Namespace, directory: Path, cells, console: Console) -> None:
    """``--table``, ``--plot`` and ``--results``: over the finished cells so far."""
    from dartil.experiments.runner import finished_results

    spec, frame = finished_results(directory, cells)  # (read once for all)
    if frame is None:
        asked = [name for name in ("results", "plot", "table") if getattr(args, name)]
        console.print("no finished cells yet: no " + " or ".join(asked))
        return
    if args.table:  # (the files first: a failure while printing loses neither)
        write_output(args.table, frame.to_csv(index=False))
        console.print(f"table of the results so far: {args.table} ({len(frame)} rows)")
    if args.plot:
        _plot_so_far(spec, frame, args.plot, console)
    if args.results:
        _print_results_so_far(spec, frame, console)


def _plot_so_far(spec, frame, path: str, console: Console) -> None:
    """The figure over the finished cells' rows (``status --plot``)."""
    from dartil.experiments.figures import draw

    written = draw(frame, spec, path)
    console.print("plot of the results so far: " + ", ".join(str(p) for p in written))


def _print_machines(cells, console: Console) -> None:
    """Where the finished cells were computed, one line per machine (a fit's last bits
    depend on the CPU and its thread count)."""
    from collections import Counter

    from dartil.machine import summary

    done = [cell for cell in cells if cell.state == "done"]
    machines = Counter(
        f"computed on {summary(c.machine)}" if c.machine else "machine not recorded" for c in done
    )
    for line, count in machines.most_common():
        console.print(f"{line}: {count} cell{'s' * (count != 1)}")


def _print_results_so_far(spec, frame, console: Console) -> None:
    """Per panel, each method's curve over the finished cells' rows (mean +- s.e. and
    J/T), then the paper's claims against them."""
    from dartil.experiments.plots import curves, supervisor_level

    label = spec.label_of(spec.metric)
    for panel, rows in curves(frame, spec.metric).groupby("panel", sort=False):
        level = supervisor_level(frame, panel, spec.metric)
        title = f"{panel}: {label} so far" + (
            f" (supervisor {level:.3g})" if level == level else ""  # (NaN: unknown)
        )
        table = Table(title=Text(title))
        for column in ("method", "iteration", "x", "trials", "mean +- s.e.", "J/T", "eps"):
            table.add_column(column)
        for row in rows.itertuples():
            table.add_row(
                str(row.method),
                str(row.iteration),
                f"{row.x:g}",
                str(row.n),
                f"{row.mean:.4g} +- {row.sem:.2g}" if row.n > 1 else f"{row.mean:.4g}",
                f"{row.surrogate_loss_rate:.2f}",
                f"{row.epsilon:.2f}",
            )
        console.print(table)
    print_claims(console, frame, spec, "the finished cells so far")
