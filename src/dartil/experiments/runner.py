"""Run a figure spec: every (panel, method, environment) cell, in parallel, resumably.

Layout of a run directory ``OUT/<figure>/``:

    spec.json       the spec as run (scale applied)
    meta.json       dartil's version, the root seed, the scale
    cells/*.csv     one finished cell each, written atomically (temporary file + rename),
                    with a header naming its spec and a checksum of its rows
                    (:mod:`dartil.experiments.cells`): ``resume`` recomputes, with a
                    warning, any cell file that is not sound
    results.csv     the tidy table of all cells, written last, atomically
    frames/<cell>/  driving only: the frames a running cell has aggregated, on disk and
                    read back by row (:class:`dartil.data.Dataset`); removed when the cell
                    ends, and on ``resume`` before the cell runs again unless it has a
                    checkpoint
    checkpoints/<cell>/  driving and LunarLander: a running cell's state after its last
                    finished iteration (:mod:`dartil.checkpoint`), so that ``resume`` goes
                    on inside a cell of hours rather than starting it over; checked before
                    it is used, and removed when the cell ends
    running/<cell>.lock  held (``flock``) by the process computing the cell, naming it
                    (:class:`dartil.files.FileLock`): a second run on the same directory
                    leaves that cell to it rather than computing it twice into the same
                    frames and checkpoint, and ``dartil status`` shows who runs what

A cell's result depends only on the spec and its (panel, method, environment), never on
the number of jobs or on which cells ran before, so a run killed at any moment (SIGKILL
included) and restarted with ``resume=True`` recomputes only the missing cells and ends
with exactly the table an uninterrupted run gives; a checkpointed cell loses only the
iteration it was in. For the same reason a figure can be computed in parts (``cells=``,
``--cells``: only the chosen cells), on several machines or in several sessions, and
the cell files gathered into one run directory; the run that finishes the last cell
writes the table.

Grid-World cells of one environment run in one task (its supervisor solved once); every
driving and LunarLander cell is a task of its own (:attr:`Domain.shares_setting
<dartil.experiments.domains.Domain>`). A task that fits the CNN uses ``cpus // jobs`` PyTorch
threads, so ``--jobs`` never oversubscribes the cores, or ``OMP_NUM_THREADS`` where that
is set (:func:`torch_threads`: two ``reproduce --cells`` runs side by side on 2 cores
want 1 each, which ``--jobs 1`` alone would make 2). On the CPU a CNN fit is bit-exact
for a given thread count only (the order of a sum's terms changes with it), so a driving
run repeats exactly, resumed or not, with the same threads on the same machine.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shutil
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from dartil.backends import BackendConfig, BackendReuse
from dartil.checkpoint import Checkpoint, fit_saved
from dartil.experiments.cells import CellError, read_cell, spec_digest, write_cell
from dartil.experiments.domains import DOMAINS, Setting
from dartil.experiments.specs import FigureSpec, MethodSpec, Panel
from dartil.files import FileLock, atomic_write_text, holder_note, lock_holder
from dartil.interrupts import terminate_pool, worker_pool, worker_signals, worker_task
from dartil.learners import named_learner
from dartil.results import GATED_FIELDS
from dartil.run_config import Budget, DataOptions, Persistence, RunConfig
from dartil.tracking import TrackingConfig, tracked
from dartil.train import Run, train
from dartil.validation import positive_int

__all__ = [
    "CellStatus",
    "atomic_write_text",
    "cell_name",
    "finished_results",
    "run_figure",
    "run_status",
    "torch_threads",
]


def cell_name(panel: int, method: int, environment: int) -> str:
    return f"p{panel}-m{method:02d}-e{environment:03d}"


@dataclass
class _TaskOutcome:
    """What a task did: the cells it finished, and those another run was computing
    (by name, with the lock's holder: :func:`dartil.files.lock_holder`)."""

    done: list[tuple[int, int]] = field(default_factory=list)
    busy: dict[str, dict] = field(default_factory=dict)


def cell_lock(directory: Path, name: str) -> FileLock:
    """The lock a run holds on a cell while computing it (``running/<cell>.lock``)."""
    return FileLock(directory / "running" / f"{name}.lock")


def torch_threads(jobs: int) -> int:
    """The PyTorch threads of each of ``jobs`` tasks: ``OMP_NUM_THREADS`` where it is set
    to a positive integer (the user's choice, as PyTorch itself reads it), else the CPUs
    shared out, ``cpus // jobs`` (at least 1)."""
    given = os.environ.get("OMP_NUM_THREADS", "").strip()
    if given.isdigit() and int(given) > 0:
        return int(given)
    return max(1, (os.cpu_count() or 1) // jobs)


@dataclass(frozen=True)
class CellRun:
    """How every cell of a figure runs: where its rollouts go, its trackers, and whether
    its final policy is kept (``OUT/<run>/policies/<cell>``, :meth:`dartil.train.Run.save`).
    """

    backend: BackendConfig = field(default_factory=BackendConfig)
    tracking: TrackingConfig | None = None
    keep_policies: bool = False


@worker_task
def _run_environment(
    spec: FigureSpec,
    environment: int,
    cells: list[tuple[int, int]],
    cell_dir: Path,
    cell_run: CellRun,
    threads: int | None = None,
) -> _TaskOutcome:
    """Run the given cells of one environment (its supervisor built once), writing each.

    Each cell is computed under its lock (:func:`cell_lock`): a cell that another run
    holds is left to it, and one that another run finished meanwhile is not recomputed.
    With ``tracking``, each cell's run has its own trackers, named ``<run>/<cell>``."""
    if threads is not None and any(p.learner in ("cnn", "torch-mlp") for p in spec.panels):
        import torch

        torch.set_num_threads(threads)
    digest = spec_digest(spec)
    outcome = _TaskOutcome()
    with BackendReuse(cell_run.backend) as reuse:
        settings = _Settings(spec, environment, reuse)
        for panel_index, method_index in cells:
            name = cell_name(panel_index, method_index, environment)
            lock = cell_lock(cell_dir.parent, name)
            if not lock.acquire():
                outcome.busy[name] = lock_holder(lock.path) or {}
                continue
            with lock:
                cell = (panel_index, method_index, environment)
                # (finished by another run since this one planned its tasks: not redone)
                if _finished(spec, cell_dir, cell, digest) is None:
                    _run_cell(spec, cell, settings, cell_dir, digest, cell_run)
            outcome.done.append((panel_index, method_index))
    return outcome


class _Settings:
    """One environment's settings, one per distinct panel options (the ablation's), each
    built once, and the backend its cells share (:class:`BackendReuse`: a pool's
    start-up paid once per setting, not per cell)."""

    def __init__(self, spec: FigureSpec, environment: int, reuse: BackendReuse) -> None:
        self.spec, self.environment, self.reuse = spec, environment, reuse
        self.made: dict[str, Setting] = {}

    def of(self, panel: Panel) -> tuple[Setting, Any]:
        """(the panel's setting, the backend its runs go to)."""
        env_options, supervisor_options = self.spec.options_of(panel)
        key = json.dumps([env_options, supervisor_options], sort_keys=True)
        if key not in self.made:
            domain = DOMAINS[self.spec.domain]
            self.made[key] = domain.setting(self.environment, supervisor_options, **env_options)
        setting = self.made[key]
        return setting, self.reuse.backend(setting)


def _run_cell(spec, cell, settings, cell_dir: Path, digest: str, cell_run: CellRun) -> None:
    """Compute one cell and write its file (``settings``: the environment's
    :class:`_Settings`)."""
    import pandas as pd

    panel_index, method_index, environment = cell
    domain = DOMAINS[spec.domain]
    panel = spec.panels[panel_index]
    line = panel.methods[method_index]
    setting, backend = settings.of(panel)
    name = cell_name(*cell)
    # Frames on disk (driving): one directory per cell, gone once the cell is done.
    frames = cell_dir.parent / "frames" / name if domain.frames_on_disk else None
    checkpoint = None
    if domain.checkpoints:
        checkpoint = Checkpoint(cell_dir.parent / "checkpoints" / name, f"{digest}/{name}")
    if frames is not None and not (checkpoint and checkpoint.exists()):
        shutil.rmtree(frames, ignore_errors=True)  # left by a killed run
    watched = {"panel": panel.name, "method": line.label, "environment": environment}
    seconds: list = []  # (each iteration's IterationTimes, for the behaviour columns)
    try:
        with tracked(cell_run.tracking, f"{spec.run_name}/{name}", watched) as callbacks:
            callbacks = [*callbacks, lambda record, times: seconds.append(times)]
            config = _cell_config(
                spec, cell, setting, cell_run, frames=frames, checkpoint=checkpoint
            )
            run = train(replace(config, backend=backend), callbacks=callbacks)
    except BaseException:
        if checkpoint is None and frames is not None:
            shutil.rmtree(frames, ignore_errors=True)  # kept with a checkpoint
        raise
    rows = _rows(spec, panel, line, environment, run)
    if domain.behavior_columns:
        _add_behavior_columns(rows, run, seconds)
    if cell_run.keep_policies:  # (before the cell's file: a kept cell has its policy)
        run.save(cell_dir.parent / "policies" / name)
    write_cell(cell_dir / f"{name}.csv", pd.DataFrame(rows), digest)
    if checkpoint is not None:
        checkpoint.clear()
    if frames is not None:
        shutil.rmtree(frames, ignore_errors=True)


def _cell_config(spec, cell, setting, cell_run: CellRun, *, frames, checkpoint) -> RunConfig:
    """The run of one cell: its panel's line on its trial (``frames``: where its frames
    go, or None; ``checkpoint``: its checkpoint, or None)."""
    panel_index, method_index, environment = cell
    panel = spec.panels[panel_index]
    line = panel.methods[method_index]
    batch_size = line.batch_size or panel.batch_size
    return RunConfig(
        setting.make_env,
        setting.supervisor,
        named_learner(panel.learner, **panel.learner_options),
        line.build(),
        Budget(
            panel.iterations_of(line),
            batch_size,
            spec.eval_rollouts,
            batch_size if panel.first_batch else 1,
            supervisor_rollouts=spec.supervisor_rollouts,
        ),
        DataOptions(data_dir=frames, subsample=panel.subsample, raw_actions=panel.raw_actions),
        cell_run.backend,
        Persistence(checkpoint=checkpoint),
        seed=spec.seed + environment,
    )


def _rows(spec: FigureSpec, panel: Panel, line: MethodSpec, environment: int, run: Run):
    """A cell's rows of the tidy table, one per iteration."""
    rows = []
    # (the gated family's counts only in a figure with a gated line: older figures' cells
    # keep their columns)
    gated = spec.has_gated_lines
    for record in run.history:
        row = asdict(record)
        if not gated:
            for name in GATED_FIELDS:
                row.pop(name)
        if not spec.supervisor_rollouts:  # (asked for: older figures' cells keep their columns)
            row.pop("supervisor_loss_rate")
        x = row[spec.x_axis] + (row["extra_rollouts"] if spec.count_extra_rollouts else 0)
        rows.append(
            {
                "figure": spec.name,
                "panel": panel.name,
                "method": line.label,
                "learner": panel.learner,
                "batch_size": line.batch_size or panel.batch_size,
                "environment": environment,
                "x": x,
                "supervisor_return": run.supervisor_return,
                **row,
            }
        )
    return rows


def _add_behavior_columns(rows: list[dict], run: Run, seconds: list) -> None:
    """Per row (iteration): ``behaviour_return``, the mean return of that iteration's
    training rollouts (what the behaviour policy earned: the noisy supervisor's return
    under DART's noise, or the return of the policy DAgger executes), ``seconds``, the
    iteration's wall-clock time, and ``compute_seconds``, that time less its evaluation
    (:attr:`dartil.tracking.IterationTimes.compute`; a resumed cell's earlier
    iterations: their first run's)."""
    import numpy as np
    import pandas as pd

    data = run.data
    returns = pd.Series(data.episode_return).groupby(np.asarray(data.episode_iteration)).mean()
    for row, spent in zip(rows, seconds, strict=True):
        row["behaviour_return"] = float(returns.get(row["iteration"], np.nan))
        row["seconds"] = float(spent.total)
        row["compute_seconds"] = float(spent.compute)


def _read_json(path: Path):
    """A run file's JSON, or None if there is none; a ValueError naming a bad one."""
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(
            f"{path} is not a readable JSON file ({error}); remove it to start this run "
            "over, or choose another --out"
        ) from None


def _prepare(spec: FigureSpec, directory: Path, resume: bool, scale: str) -> None:
    from dartil._version import __version__

    spec_path = directory / "spec.json"
    stored = _read_json(spec_path)
    _read_json(directory / "meta.json")
    if stored is not None and not resume:
        raise FileExistsError(
            f"{directory} already holds a run; pass --resume to finish it, or choose another --out"
        )
    try:
        # By digest, as the cells are keyed (1 and 1.0 are ==, but not the same cells).
        same = stored is None or spec_digest(FigureSpec.from_dict(stored)) == spec_digest(spec)
    except ValueError as error:
        raise ValueError(f"{spec_path}: {error}") from None
    if not same:
        raise ValueError(
            f"{directory} holds a run of a different spec; --resume needs the same figure, "
            "scale and options (or choose another --out)"
        )
    atomic_write_text(spec_path, json.dumps(spec.to_dict(), indent=2))
    meta = {"dartil_version": __version__, "seed": spec.seed, "scale": scale}
    atomic_write_text(directory / "meta.json", json.dumps(meta, indent=2))


def _rows_of(spec: FigureSpec, panel: int, method: int) -> int:
    return spec.panels[panel].iterations_of(spec.panels[panel].methods[method]) + 1


def _trusted_rows(spec: FigureSpec, cell_dir: Path, cell: tuple[int, int, int], digest: str, warn):
    """A finished cell's rows if its file can be trusted, else None (a bad file is named
    in a warning and removed, with the run's ``results.csv``, which it no longer makes)."""
    path = cell_dir / f"{cell_name(*cell)}.csv"
    if not path.exists():
        return None
    try:
        return read_cell(path, digest, _rows_of(spec, cell[0], cell[1]))
    except CellError as why:
        results = cell_dir.parent / "results.csv"
        also = f" (and {results} is removed until the run ends)" if results.exists() else ""
        warn(f"{path} is not sound ({why}): it is recomputed{also}")
        path.unlink(missing_ok=True)
        results.unlink(missing_ok=True)
        return None


def _finished(spec: FigureSpec, cell_dir: Path, cell: tuple[int, int, int], digest: str):
    """A cell's rows if its file is there and sound, else None (nothing removed)."""
    try:
        return read_cell(
            cell_dir / f"{cell_name(*cell)}.csv", digest, _rows_of(spec, cell[0], cell[1])
        )
    except CellError:
        return None


def _tasks(spec: FigureSpec, cell_dir: Path, all_cells, digest: str, warn, chosen=None):
    """(the unfinished cells as tasks, {cell: rows} of the sound finished ones).

    A task is {key: (environment, [(panel, method), ...])}. A cell counts as finished
    only if its file is sound (:func:`_trusted_rows`); a cell outside the ``chosen`` ones (the
    ``cells`` patterns) is read if sound but never removed (it is another run's). Cells
    of one environment share a task where the domain builds its setting once for them
    (the Grid World's value iteration); elsewhere every cell is a task.
    """
    todo: dict[tuple, tuple[int, list[tuple[int, int]]]] = {}
    kept = {}
    for p, m, e in all_cells:
        if chosen is None or (p, m, e) in chosen:
            rows = _trusted_rows(spec, cell_dir, (p, m, e), digest, warn)
        else:
            rows = _finished(spec, cell_dir, (p, m, e), digest)
        if rows is not None:
            kept[p, m, e] = rows
            _remove_leftovers(cell_dir.parent, cell_name(p, m, e))
            continue
        key = (e,) if DOMAINS[spec.domain].shares_setting else (e, p, m)
        todo.setdefault(key, (e, []))[1].append((p, m))
    return todo, kept


def _selected(spec: FigureSpec, all_cells, patterns: Sequence[str]) -> set:
    """The cells whose names match any of the shell-style ``patterns`` (``p0-m02-*``), or
    a ValueError naming a pattern that matches none."""
    if isinstance(patterns, str):
        raise TypeError(f"cells must be a list of patterns, not the string {patterns!r}")
    if not patterns:
        raise ValueError("cells must hold at least one pattern (None: every cell)")
    names = {cell_name(*cell): cell for cell in all_cells}
    chosen = set()
    for pattern in patterns:
        matched = fnmatch.filter(names, pattern)
        if not matched:
            first, last = cell_name(*all_cells[0]), cell_name(*all_cells[-1])
            raise ValueError(
                f"cells pattern {pattern!r} matches none of {spec.run_name}'s cells (named "
                f"p<panel>-m<method>-e<environment>, {first} to {last}; `dartil status` "
                "lists them)"
            )
        chosen.update(names[name] for name in matched)
    return chosen


def _only(todo: dict, chosen: set) -> dict:
    """The tasks of ``todo`` cut to the chosen cells (a task with none left dropped)."""
    kept = {}
    for key, (environment, cells) in todo.items():
        left = [(p, m) for p, m in cells if (p, m, environment) in chosen]
        if left:
            kept[key] = (environment, left)
    return kept


def _remove_leftovers(directory: Path, name: str) -> None:
    """A finished cell's checkpoint and frames, left by a run stopped just after it."""
    Checkpoint(directory / "checkpoints" / name).clear()
    shutil.rmtree(directory / "frames" / name, ignore_errors=True)


class _Progress:
    """Cells done out of the total, reported to ``on_progress(done, total)``."""

    def __init__(self, done: int, total: int, on_progress) -> None:
        self.done, self.total, self.on_progress = done, total, on_progress
        self.advance(0)

    def advance(self, count: int, left: int = 0) -> None:
        """``count`` more cells done; ``left`` of the total left to other runs."""
        self.done += count
        self.total -= left
        if self.on_progress:
            self.on_progress(self.done, self.total)


def _execute(spec, todo, cell_dir, cell_run: CellRun, jobs: int, progress: _Progress, read, warn):
    """Run the tasks in this process (``jobs == 1``) or a forkserver pool of ``jobs``.

    A task that fits a torch learner uses :func:`torch_threads` threads. ``read(environment,
    cells)`` is called as each task finishes (the pool's other tasks still running), so
    the finished cells' files are read while the rest compute; ``warn`` names each cell
    left to another run that holds it.
    """
    threads = torch_threads(jobs)
    read = read or (lambda environment, cells: None)
    warn = warn or (lambda message: warnings.warn(message, RuntimeWarning, stacklevel=2))

    def finished(environment, outcome: _TaskOutcome):
        read(environment, outcome.done)
        for name, holder in outcome.busy.items():
            warn(f"{name} is being computed by another run{holder_note(holder)}: left to it")
        progress.advance(len(outcome.done), left=len(outcome.busy))

    if jobs == 1:
        for environment, cells in todo.values():
            outcome = _run_environment(spec, environment, cells, cell_dir, cell_run, threads)
            finished(environment, outcome)
        return
    if not todo:
        return
    # (each job's watchdog ends it if this process dies)
    pool = worker_pool(jobs, worker_signals, (os.getpid(),))
    try:
        futures = {
            pool.submit(_run_environment, spec, environment, cells, cell_dir, cell_run, threads): (
                environment,
                cells,
            )
            for environment, cells in todo.values()
        }
        for future in as_completed(futures):
            finished(futures[future][0], future.result())
    except BaseException:
        terminate_pool(pool)  # an error or an interrupt: finished cells stay on disk
        raise
    pool.shutdown()


def run_figure(
    spec: FigureSpec,
    out: str | os.PathLike,
    *,
    jobs: int = 1,
    resume: bool = False,
    scale: str = "custom",
    on_progress: Callable[[int, int], None] | None = None,
    backend: BackendConfig | None = None,
    warn: Callable[[str], None] | None = None,
    tracking: TrackingConfig | None = None,
    cells: Sequence[str] | None = None,
    keep_policies: bool = False,
):
    """Run every cell of ``spec`` under ``out/<figure>/`` (``<figure>-authors`` for the
    authors' protocol); the tidy results DataFrame (None while ``cells`` leaves some
    unfinished).

    Args:
        spec: the figure spec (see :func:`dartil.experiments.specs.figure_spec`).
        out: the output root.
        jobs: local worker processes (cells of one environment run in one process).
        resume: finish a run already started in that directory.
        scale: recorded in ``meta.json``.
        on_progress: called as ``on_progress(done, total)`` in cells (``total``: the
            cells finished and those this call computes: with ``cells``, the chosen).
        backend: where each cell's rollouts run (a :class:`dartil.backends.BackendConfig`;
            default serial); it never changes the results.
        warn: called with a message for each unsound cell file found on resume (default:
            :func:`warnings.warn`).
        keep_policies: keep each finished cell's final policy in ``<run>/policies/<cell>``
            (:meth:`dartil.train.Run.save`; ``dartil evaluate`` reads it).
        tracking: trackers for each cell's run (:class:`dartil.tracking.TrackingConfig`);
            they watch, and never change the results.
        cells: compute only the cells whose names match one of these shell-style
            patterns (``["p0-m02-e001"]``, ``["*-e001"]``: trial 1). A figure's cells are
            independent and each is deterministic, so one figure can be computed in parts,
            on several machines, and their ``cells/`` files gathered into one directory:
            a run with ``resume=True`` then computes only what is missing. The results
            table (``results.csv``) is written, and returned, once every cell is finished.
    """
    import pandas as pd

    positive_int("jobs", jobs)
    backend = BackendConfig() if backend is None else backend
    directory = Path(out) / spec.run_name
    cell_dir = directory / "cells"
    all_cells = [
        (p, m, e)
        for e in range(spec.environments)
        for p, panel in enumerate(spec.panels)
        for m in range(len(panel.methods))
    ]
    chosen = None if cells is None else _selected(spec, all_cells, cells)  # (before any file)
    _prepare(spec, directory, resume, scale)
    cell_dir.mkdir(parents=True, exist_ok=True)

    warn = warn or (lambda message: warnings.warn(message, RuntimeWarning, stacklevel=3))
    digest = spec_digest(spec)
    todo, kept = _tasks(spec, cell_dir, all_cells, digest, warn, chosen)
    if chosen is not None:
        todo = _only(todo, chosen)
    # Out of the finished cells and those to compute now (with `cells`, not the figure's).
    progress = _Progress(len(kept), len(kept) + sum(len(c) for _, c in todo.values()), on_progress)

    def read(environment, cells):  # a new cell, from the file its task has just written
        for p, m in cells:
            path = cell_dir / f"{cell_name(p, m, environment)}.csv"
            kept[p, m, environment] = read_cell(path, digest, _rows_of(spec, p, m))

    cell_run = CellRun(backend, tracking, keep_policies)
    _execute(spec, todo, cell_dir, cell_run, jobs, progress, read, warn)
    # Cells left to other runs (or to come, with `cells`) that are finished by now: of
    # two runs that skipped each other's cells, the one that ends last makes the table.
    for cell in set(all_cells) - set(kept):
        rows = _finished(spec, cell_dir, cell, digest)
        if rows is not None:
            kept[cell] = rows
    if len(kept) < len(all_cells):
        return None
    frame = pd.concat([kept[cell] for cell in sorted(all_cells)], ignore_index=True)
    atomic_write_text(directory / "results.csv", frame.to_csv(index=False))
    return frame


@dataclass(frozen=True)
class CellStatus:
    """Where one cell of a run stands (:func:`run_status`).

    Attributes:
        cell: its name, ``p<panel>-m<method>-e<environment>``.
        panel, method: the panel's name and the method's label.
        environment: the environment (layout or trial).
        state: ``"done"`` (a sound cell file), ``"unsound"`` (a cell file that a resume
            would recompute), ``"checkpointed"`` (a checkpoint, no cell file yet: running,
            or stopped there), ``"started"`` (frames on disk, no checkpoint yet: in its
            first iteration, or stopped there) or ``"not started"``.
        iteration: for a checkpointed cell, the last iteration its checkpoint holds.
        iterations: the cell's iterations, N + 1.
        modified: when its cell file or checkpoint was last written (POSIX time).
        rows: a done cell's rows, as its file holds them (None for any other state).
        holder: while a run computes the cell, what its lock says (pid, host, ``since``:
            :func:`dartil.files.lock_holder`); None when no run holds it.
        progress: for a checkpointed cell, the figure's metric after each finished
            iteration, as its checkpoint record says (None where it says nothing).
        fit_saved: for a cell inside a torch learner's fit, how far that fit's saved
            progress goes, ``(count, "epochs" or "steps")``
            (:class:`dartil.checkpoint.FitProgress`); else None.
    """

    cell: str
    panel: str
    method: str
    environment: int
    state: str
    iteration: int | None
    iterations: int
    modified: float | None
    rows: Any = field(default=None, repr=False, compare=False)
    holder: dict | None = field(default=None, compare=False)
    progress: tuple[float, ...] | None = None
    fit_saved: tuple[int, str] | None = None

    @property
    def machine(self) -> dict | None:
        """For a done cell, where it was computed (:func:`dartil.machine.describe`, as its
        file records it); None for any other state or a file that predates the record."""
        return None if self.rows is None else self.rows.attrs.get("machine")


def _run_spec(directory: Path) -> FigureSpec:
    stored = _read_json(directory / "spec.json")
    if stored is None:
        raise FileNotFoundError(f"{directory} holds no run (no spec.json)")
    try:
        return FigureSpec.from_dict(stored)
    except ValueError as error:
        raise ValueError(f"{directory / 'spec.json'}: {error}") from None


def _cell_indices(cell) -> tuple[int, int, int]:
    """(panel, method, environment) of a cell status, from its name ``p0-m02-e013``."""
    p, m, e = cell.cell.split("-")
    return int(p[1:]), int(m[1:]), int(e[1:])


def finished_results(directory: str | os.PathLike, cells: list[CellStatus] | None = None):
    """``(spec, rows)``: the run's spec, and the rows of every finished cell of the run in
    ``directory`` (``OUT/<figure>``) as one DataFrame, one row per (cell, iteration) as
    the cells hold them (None where no cell is finished): its results so far. Only cells
    whose files are sound (as ``--resume`` checks them) count; nothing is changed.
    ``cells``: the run's :func:`run_status`, where the caller has it (not read again).
    :func:`dartil.experiments.plots.curves` summarises them as ``status --results``
    prints them."""
    import pandas as pd

    directory = Path(directory)
    cells = run_status(directory) if cells is None else cells
    # In results.csv's order: by panel, method, environment (as run_figure sorts cells).
    done = sorted((cell for cell in cells if cell.state == "done"), key=_cell_indices)
    frames = [cell.rows for cell in done]
    return _run_spec(directory), (pd.concat(frames, ignore_index=True) if frames else None)


def run_status(directory: str | os.PathLike) -> list[CellStatus]:
    """Every cell of the run in ``directory`` (``OUT/<figure>``), read without changing
    anything: finished cells are checked as ``--resume`` checks them; a running cell's
    checkpoint record is read, not verified (that reads all its frames)."""
    directory = Path(directory)
    spec = _run_spec(directory)
    digest = spec_digest(spec)
    statuses = []
    for e in range(spec.environments):
        for p, panel in enumerate(spec.panels):
            for m, line in enumerate(panel.methods):
                name = cell_name(p, m, e)
                state, iteration, modified, rows, progress = _cell_state(
                    spec, directory, name, (p, m), digest
                )
                statuses.append(
                    CellStatus(
                        name,
                        panel.name,
                        line.label,
                        e,
                        state,
                        iteration,
                        _rows_of(spec, p, m),
                        modified,
                        rows,
                        lock_holder(cell_lock(directory, name).path),
                        progress,
                        fit_saved(directory / "checkpoints" / name),
                    )
                )
    return statuses


def _cell_state(spec, directory: Path, name: str, line: tuple[int, int], digest: str):
    path = directory / "cells" / f"{name}.csv"
    if path.exists():
        try:
            rows = read_cell(path, digest, _rows_of(spec, *line))
            return "done", None, path.stat().st_mtime, rows, None
        except CellError:
            return "unsound", None, path.stat().st_mtime, None, None
    record_path = Checkpoint(directory / "checkpoints" / name).record_path
    try:
        record = json.loads(record_path.read_text())
        iteration = int(record["iteration"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    else:
        return (
            "checkpointed",
            iteration,
            record_path.stat().st_mtime,
            None,
            _progress(record, spec.metric),
        )
    frames = directory / "frames" / name
    if frames.is_dir():
        return "started", None, frames.stat().st_mtime, None, None
    return "not started", None, None, None, None


def _progress(record: dict, metric: str) -> tuple[float, ...] | None:
    """``metric`` after each iteration a checkpoint record lists (None: none it knows)."""
    try:
        return tuple(float(entry[metric]) for entry in record["progress"]) or None
    except (KeyError, TypeError, ValueError):
        return None  # (a record from before dartil wrote "progress")
