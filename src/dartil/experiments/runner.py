"""Run a figure spec: every (panel, method, environment) cell, in parallel, resumably.

Layout of a run directory ``OUT/<figure>/``:

    spec.json       the spec as run (scale applied)
    meta.json       dartil's version, the root seed, the scale
    cells/*.csv     one finished cell each, written atomically (temporary file + rename)
    results.csv     the tidy table of all cells, written last, atomically

A cell's result depends only on the spec and its (panel, method, environment), never on
the number of jobs or on which cells ran before, so a run killed at any moment (SIGKILL
included) and restarted with ``resume=True`` recomputes only the missing cells and ends
with exactly the table an uninterrupted run gives.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from functools import partial
from pathlib import Path

import gymnasium as gym

from dartil.experiments.specs import FigureSpec
from dartil.learners import named_learner
from dartil.supervisors import TabularSupervisor
from dartil.train import train

__all__ = ["atomic_write_text", "cell_name", "run_figure"]


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that no reader ever sees a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "w") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def cell_name(panel: int, method: int, environment: int) -> str:
    return f"p{panel}-m{method:02d}-e{environment:03d}"


def _run_environment(
    spec: FigureSpec,
    environment: int,
    cells: list[tuple[int, int]],
    cell_dir: Path,
    collection: dict | None = None,
) -> int:
    """Run the given cells of one environment (value iteration once), writing each."""
    import pandas as pd

    make_env = partial(gym.make, "dartil/GridWorld-v0", layout_seed=environment)
    supervisor = TabularSupervisor.from_env(make_env())
    for panel_index, method_index in cells:
        panel = spec.panels[panel_index]
        method = panel.methods[method_index]
        run = train(
            make_env,
            supervisor,
            named_learner(panel.learner),
            method.build(),
            iterations=panel.iterations,
            batch_size=panel.batch_size,
            eval_rollouts=spec.eval_rollouts,
            seed=spec.seed + environment,
            **(collection or {}),
        )
        rows = []
        for record in run.history:
            row = asdict(record)
            x = row["demonstrations"] + (row["extra_rollouts"] if spec.count_extra_rollouts else 0)
            rows.append(
                {
                    "figure": spec.name,
                    "panel": panel.name,
                    "method": method.label,
                    "learner": panel.learner,
                    "batch_size": panel.batch_size,
                    "environment": environment,
                    "x": x,
                    **row,
                }
            )
        frame = pd.DataFrame(rows)
        atomic_write_text(
            cell_dir / f"{cell_name(panel_index, method_index, environment)}.csv",
            frame.to_csv(index=False),
        )
    return len(cells)


def _prepare(spec: FigureSpec, directory: Path, resume: bool, scale: str) -> None:
    from dartil import __version__

    spec_path = directory / "spec.json"
    stored = json.loads(spec_path.read_text()) if spec_path.exists() else None
    if stored is not None and not resume:
        raise FileExistsError(
            f"{directory} already holds a run; pass --resume to finish it, or choose another --out"
        )
    if stored is not None and FigureSpec.from_dict(stored) != spec:
        raise ValueError(
            f"{directory} holds a run of a different spec; --resume needs the same figure, "
            "scale and options (or choose another --out)"
        )
    atomic_write_text(spec_path, json.dumps(spec.to_dict(), indent=2))
    meta = {"dartil_version": __version__, "seed": spec.seed, "scale": scale}
    atomic_write_text(directory / "meta.json", json.dumps(meta, indent=2))


def run_figure(
    spec: FigureSpec,
    out: str | os.PathLike,
    *,
    jobs: int = 1,
    resume: bool = False,
    scale: str = "custom",
    on_progress: Callable[[int, int], None] | None = None,
    backend: str = "serial",
    workers: int | None = None,
    address: str | None = None,
):
    """Run every cell of ``spec`` under ``out/<figure>/``; the tidy results DataFrame.

    Args:
        spec: the figure spec (see :func:`dartil.experiments.specs.figure_spec`).
        out: the output root.
        jobs: local worker processes (cells of one environment run in one process).
        resume: finish a run already started in that directory.
        scale: recorded in ``meta.json``.
        on_progress: called as ``on_progress(done, total)`` in cells.
        backend, workers, address: where each cell's rollouts run (see
            :mod:`dartil.backends`); they never change the results.
    """
    import pandas as pd

    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    directory = Path(out) / spec.name
    cell_dir = directory / "cells"
    _prepare(spec, directory, resume, scale)
    cell_dir.mkdir(parents=True, exist_ok=True)

    all_cells = [
        (p, m, e)
        for e in range(spec.environments)
        for p, panel in enumerate(spec.panels)
        for m in range(len(panel.methods))
    ]
    todo: dict[int, list[tuple[int, int]]] = {}
    for p, m, e in all_cells:
        if not (cell_dir / f"{cell_name(p, m, e)}.csv").exists():
            todo.setdefault(e, []).append((p, m))
    done = len(all_cells) - sum(len(c) for c in todo.values())
    if on_progress:
        on_progress(done, len(all_cells))
    collection = {"backend": backend, "workers": workers, "address": address}
    if jobs == 1:
        for environment, cells in todo.items():
            done += _run_environment(spec, environment, cells, cell_dir, collection)
            if on_progress:
                on_progress(done, len(all_cells))
    elif todo:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [
                pool.submit(_run_environment, spec, environment, cells, cell_dir, collection)
                for environment, cells in todo.items()
            ]
            for future in as_completed(futures):
                done += future.result()
                if on_progress:
                    on_progress(done, len(all_cells))

    frame = pd.concat(
        [pd.read_csv(cell_dir / f"{cell_name(p, m, e)}.csv") for p, m, e in sorted(all_cells)],
        ignore_index=True,
    )
    atomic_write_text(directory / "results.csv", frame.to_csv(index=False))
    return frame
