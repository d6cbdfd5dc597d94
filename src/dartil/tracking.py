"""Watching a run as it goes: a callback per iteration, and writers for the usual tools.

:func:`dartil.train` calls each of its ``callbacks`` after every iteration with the
iteration's :class:`dartil.train.IterationRecord` and its :class:`IterationTimes` (wall
times, kept out of the record so that records stay the same from run to run). Any callable
``f(record, times)`` will do; the trackers here write the scalars of :func:`scalars`:

- :class:`CSVTracker`: one row per iteration, flushed as it goes;
- :class:`TensorBoardTracker`: an event file (``torch.utils.tensorboard``; the
  ``dartil[tensorboard]`` extra);
- :class:`WandbTracker`: a Weights & Biases run, offline by default (``dartil[wandb]``;
  ``wandb sync`` uploads it later);
- :class:`LineTracker`: one line per iteration on standard output, for the log of a
  long run (``dartil reproduce`` off a terminal).

Each is a context manager that closes its file. :class:`TrackingConfig` names trackers
from the command line (``--tensorboard DIR``, ``--wandb``) and opens one set per run, also
inside the figure runner's worker processes, at the run's first finished iteration: a run
refused or failed before it leaves no log. A run that stops (an error, Ctrl-C) closes its
trackers with its exit code (:meth:`Tracker.stopped`), so W&B does not list it as finished.

A resumed run (``checkpoint=``) calls its callbacks with the iterations it read back
first, with their times as the earlier run measured them (``IterationTimes.replayed``):
a tracker opened for the resumed run holds the whole run. A TensorBoard log directory
holds one run: a new tracker's events replace those of earlier event files in it, so a
resumed or repeated run leaves no duplicate steps.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

__all__ = [
    "SCALARS",
    "TIMES",
    "CSVTracker",
    "Callback",
    "Hooks",
    "IterationTimes",
    "LineTracker",
    "ProgressBar",
    "RolloutVideo",
    "RunStart",
    "StopAtReward",
    "TensorBoardTracker",
    "Tracker",
    "TrackingConfig",
    "WandbTracker",
    "scalars",
    "tracked",
]


@dataclass(frozen=True)
class IterationTimes:
    """Wall-clock seconds of one iteration's parts.

    Attributes:
        collect: collecting the training rollouts, their labelling included.
        fit: fitting the learner on the aggregate (and tabulating it).
        evaluate: the evaluation rollouts (DART's estimation apart since 0.3; a call that
            rolls out both has its seconds shared by their steps).
        total: the whole iteration.
        replayed: a resumed run's iteration read back from its checkpoint, not run now
            (its times are the earlier run's; NaN where that checkpoint did not keep them).
        label: of ``collect``, the supervisor's labelling calls (summed over the
            workers' episodes, so up to ``workers`` times the wall time they overlap).
        estimate: DART's estimation rollouts and its estimate (0 for the other methods).

    :attr:`compute` is the run's cost: everything but the evaluation.
    """

    collect: float
    fit: float
    evaluate: float
    total: float
    replayed: bool = False
    label: float = math.nan
    estimate: float = math.nan

    @property
    def compute(self) -> float:
        """The iteration's seconds less its evaluation: what a run costs that evaluates
        only where asked (``Budget.evaluate_at``); NaN where the estimation was not
        timed apart (an iteration read back from a checkpoint written before it was)."""
        if math.isnan(self.estimate):
            return math.nan
        return self.total - self.evaluate


class Callback(Protocol):
    """What :func:`dartil.train` calls after every iteration, with its (immutable)
    record and times. Returning ``False`` stops the run after that iteration (the
    :class:`dartil.train.Run` says ``stopped``); anything else goes on. A callback may
    also have ``on_start(start: RunStart)``, called before the first iteration, and
    ``on_end(history, stopped)``, called once the run ends, however it ends (an error
    included, with ``stopped`` False)."""

    def __call__(self, record: Any, times: IterationTimes) -> bool | None: ...


@dataclass(frozen=True)
class RunStart:
    """What a callback's ``on_start`` sees.

    Attributes:
        method: the method's name.
        iterations: the records a full run has (N + 1).
        resumed: the records read back from a checkpoint, replayed to the callbacks
            before the new ones (0 for a fresh run).
    """

    method: str
    iterations: int
    resumed: int = 0


class StopAtReward:
    """Stops a run once an iteration's ``metric`` (a record field: ``"reward"``,
    ``"normalized_reward"``, ``"success_rate"``, ...) reaches ``threshold``."""

    def __init__(self, threshold: float, metric: str = "reward") -> None:
        import math

        if not isinstance(threshold, int | float) or math.isnan(threshold):
            raise ValueError(f"threshold must be a number, got {threshold!r}")
        if metric not in _RECORD_FIELDS:
            raise ValueError(
                f"metric must be a record field {sorted(_RECORD_FIELDS)}, got {metric!r}"
            )
        self.threshold, self.metric = float(threshold), metric

    def __call__(self, record: Any, times: IterationTimes) -> bool:
        return not getattr(record, self.metric) >= self.threshold

    def __repr__(self) -> str:
        return f"StopAtReward({self.threshold:g}, metric={self.metric!r})"


class ProgressBar:
    """A rich progress bar over a run's iterations (``train(progress=True)`` adds one)."""

    def on_start(self, start: RunStart) -> None:
        from rich.progress import Progress

        self._bar = Progress(transient=True)
        self._bar.__enter__()
        self._task = self._bar.add_task(f"{start.method}: iterations", total=start.iterations)

    def __call__(self, record: Any, times: IterationTimes) -> None:
        self._bar.advance(self._task)

    def on_end(self, history: list, stopped: bool) -> None:
        self._bar.__exit__(None, None, None)


#: The fields of an iteration record a StopAtReward may watch.
_RECORD_FIELDS = {
    "reward",
    "normalized_reward",
    "success_rate",
    "surrogate_loss",
    "surrogate_loss_rate",
    "demonstrations",
    "samples",
}


class Hooks:
    """The callbacks of one run, called in order: each after every iteration, their
    ``on_start`` and ``on_end`` where they have them."""

    def __init__(self, callbacks: tuple) -> None:
        self.callbacks = callbacks

    def start(self, start: RunStart) -> None:
        for callback in self.callbacks:
            if callable(getattr(callback, "on_start", None)):
                callback.on_start(start)

    def fitted(self, record: Any, policy: Any) -> None:
        """Give the learner evaluated in ``record`` to the callbacks that take it (an
        ``on_policy(record, policy)`` hook: :class:`RolloutVideo`)."""
        for callback in self.callbacks:
            if callable(getattr(callback, "on_policy", None)):
                callback.on_policy(record, policy)

    def each(self, record: Any, times: IterationTimes) -> bool:
        """Call every callback; whether one of them asked the run to stop."""
        answers = [callback(record, times) for callback in self.callbacks]
        return any(answer is False for answer in answers)

    def end(self, history: list, stopped: bool) -> None:
        for callback in self.callbacks:
            if callable(getattr(callback, "on_end", None)):
                callback.on_end(history, stopped)


#: The record fields every tracker writes, beside the times.
SCALARS = (
    "reward",
    "normalized_reward",
    "surrogate_loss",
    "surrogate_loss_rate",
    "estimated_loss",
    "epsilon",
    "noise_trace",
    "beta",
    "samples",
    "demonstrations",
    "success_rate",
    "interventions",
    "robot_steps",
    "failure_steps",
    "supervisor_loss_rate",
)


#: The scalars that count things (whole numbers, written as such in a CSV).
_COUNTS = ("samples", "demonstrations", "interventions", "robot_steps")
#: The times :func:`scalars` adds (where known).
TIMES = (
    "collect_seconds",
    "fit_seconds",
    "evaluate_seconds",
    "iteration_seconds",
    "label_seconds",
    "estimate_seconds",
    "compute_seconds",
)


def scalars(record: Any, times: IterationTimes) -> dict[str, float]:
    """What a tracker logs for one iteration: :data:`SCALARS` and the times (:data:`TIMES`:
    ``collect_seconds``, ``fit_seconds``, ``evaluate_seconds``, ``iteration_seconds``,
    ``label_seconds``, ``estimate_seconds``, ``compute_seconds``); those that are defined
    (not NaN)."""
    values = {name: float(getattr(record, name)) for name in SCALARS}
    parts = (times.collect, times.fit, times.evaluate, times.total)
    values |= zip(TIMES, (*parts, times.label, times.estimate, times.compute), strict=True)
    return {name: value for name, value in values.items() if not math.isnan(value)}


class Tracker(ABC):
    """A callback that writes somewhere and must be closed (also a context manager)."""

    def __call__(self, record: Any, times: IterationTimes) -> None:
        self.log(int(record.iteration), scalars(record, times))

    @abstractmethod
    def log(self, step: int, values: dict[str, float]) -> None:
        """Write one iteration's ``values`` at ``step`` (the iteration n)."""

    @abstractmethod
    def close(self) -> None:
        """Flush and release the file or run."""

    def log_video(self, step: int, path: Path, frames: list, fps: float) -> None:
        """Show a rollout video of iteration ``step`` (``path``: its mp4; ``frames``: its
        RGB frames at ``fps``), where the tool shows videos (by default it does not)."""
        return None

    def stopped(self, exit_code: int) -> None:
        """Close a run that did not finish: an error (``exit_code`` 1) or a signal (128 +
        its number). As :meth:`close`, unless the tool records how a run ended."""
        self.close()

    def end(self, exit_code: int) -> None:
        """:meth:`close` for a run that finished (``exit_code`` 0), else :meth:`stopped`."""
        if exit_code == 0:
            self.close()
        else:
            self.stopped(exit_code)

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        self.end(0 if error is None else _exit_code(error))


def _exit_code(error: BaseException) -> int:
    """The exit code of a run that ``error`` stopped: 128 + the signal's number for a
    signal (:class:`dartil.interrupts.Interrupted`; 130 for a KeyboardInterrupt), a
    SystemExit's own (0 for ``sys.exit()``), else 1."""
    if isinstance(error, KeyboardInterrupt):
        return 130
    if isinstance(error, SystemExit):
        return error.code if isinstance(error.code, int) else (0 if error.code is None else 1)
    code = getattr(error, "exit_code", None)
    return code if isinstance(code, int) and code != 0 else 1


class CSVTracker(Tracker):
    """One CSV row per iteration (``iteration`` and every scalar), flushed at each row.

    The file is made (or replaced) at the first row, not before: a run that fails before
    its first iteration leaves an earlier file as it was. A ``path`` that cannot be a
    file (a directory, or under a file) is refused at once.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        blocking = next((p for p in self.path.parents if p.exists()), None)
        if self.path.is_dir() or (blocking is not None and not blocking.is_dir()):
            what = "a directory" if self.path.is_dir() else f"under the file {blocking}"
            raise ValueError(f"path must name a CSV file to write, got {str(path)!r} ({what})")
        self._file = None
        self._writer: csv.DictWriter | None = None

    def log(self, step: int, values: dict[str, float]) -> None:
        counts = {name: int(values[name]) for name in _COUNTS if name in values}
        row = {"iteration": step, **values, **counts}  # (70, not 70.0)
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", newline="")  # noqa: SIM115 (closed by close())
            # Every scalar and time has its column from the first row on (a resumed run's
            # first rows may lack times: those of a checkpoint that did not keep them).
            known = (*SCALARS, *TIMES)
            fields = ["iteration", *known, *(k for k in values if k not in known)]
            self._writer = csv.DictWriter(self._file, fieldnames=fields, restval="")
            self._writer.writeheader()
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


class TensorBoardTracker(Tracker):
    """Scalars in a TensorBoard event file under ``logdir``, step = the iteration n.

    Tags are ``dartil/<scalar>``; ``tensorboard --logdir DIR`` shows them. ``logdir``
    holds one run: the new file's events replace those of its earlier event files (it
    starts with TensorBoard's purge of every step from 0), so that a resumed run, which
    logs its earlier iterations again, or a repeated one leaves no duplicate steps.
    """

    def __init__(self, logdir: str | os.PathLike) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as error:
            raise ImportError(
                "TensorBoard tracking needs torch and tensorboard: "
                "pip install 'dartil[tensorboard]'"
            ) from error
        self.logdir = Path(logdir)
        self._writer = SummaryWriter(log_dir=str(self.logdir), purge_step=0)

    def log(self, step: int, values: dict[str, float]) -> None:
        for name, value in values.items():
            self._writer.add_scalar(f"dartil/{name}", value, step)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()

    def log_video(self, step: int, path: Path, frames: list, fps: float) -> None:
        """The rollout as an animated GIF in TensorBoard's images (``dartil/rollout``),
        encoded by Pillow (TensorBoard's own ``add_video`` needs moviepy)."""
        import io

        from PIL import Image
        from tensorboard.compat.proto.summary_pb2 import Summary

        images = [Image.fromarray(frame) for frame in frames]
        buffer = io.BytesIO()
        images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(int(1000 / fps), 20), loop=0)  # fmt: skip
        height, width = frames[0].shape[:2]
        image = Summary.Image(
            height=height, width=width, colorspace=3, encoded_image_string=buffer.getvalue()
        )
        summary = Summary(value=[Summary.Value(tag="dartil/rollout", image=image)])
        self._writer._get_file_writer().add_summary(summary, step)
        self._writer.flush()


class WandbTracker(Tracker):
    """A Weights & Biases run; offline unless ``mode="online"`` (which needs a network).

    Args:
        project: the W&B project name.
        name: the run's name.
        config: the run's configuration (method, budget, seed), shown beside it.
        mode: ``"offline"`` (default: files under ``dir``, ``wandb sync`` uploads them),
            ``"online"`` or ``"disabled"``.
        dir: where the run's files go (default: W&B's own, ``./wandb``).
    """

    def __init__(
        self,
        project: str = "dartil",
        name: str | None = None,
        config: dict | None = None,
        mode: str = "offline",
        dir: str | os.PathLike | None = None,
    ) -> None:
        if mode not in ("offline", "online", "disabled"):
            raise ValueError(f"mode must be 'offline', 'online' or 'disabled', got {mode!r}")
        try:
            import wandb
        except ImportError as error:
            raise ImportError("W&B tracking needs wandb: pip install 'dartil[wandb]'") from error
        # Absolute: a process started by one that runs W&B (WANDB_SERVICE inherited)
        # hands its run to that parent's service, whose working directory differs; a
        # relative directory was then resolved there, and the run's file never written.
        dir = Path("." if dir is None else dir).resolve()
        dir.mkdir(parents=True, exist_ok=True)
        self._run = wandb.init(
            project=project,
            name=name,
            config=config or {},
            mode=mode,
            dir=str(dir),
            reinit="create_new",
            settings=wandb.Settings(silent=True),  # no banner in dartil's tables
        )

    @property
    def run_dir(self) -> Path | None:
        """The run's local directory (``.../wandb/offline-run-<time>-<id>``: what
        ``wandb sync`` takes)."""
        return Path(self._run.dir).parent if getattr(self._run, "dir", None) else None

    def log(self, step: int, values: dict[str, float]) -> None:
        self._run.log(values, step=step)

    def log_video(self, step: int, path: Path, frames: list, fps: float) -> None:
        """The mp4 as ``rollout/video``, on an axis of its own (``rollout/iteration``): a
        video encoded after its iteration's scalars still lands at its iteration."""
        import wandb

        self._run.define_metric("rollout/*", step_metric="rollout/iteration")
        self._run.log({"rollout/video": wandb.Video(str(path), format="mp4"),
                       "rollout/iteration": step})  # fmt: skip

    def close(self) -> None:
        self._run.finish()

    def stopped(self, exit_code: int) -> None:
        self._run.finish(exit_code=exit_code)  # W&B lists the run as failed


class RolloutVideo:
    """A callback that films one rollout of the learner every ``every``-th recorded
    iteration (0, k, 2k, ...; the last one too), writes it as ``directory/iteration-NNN.mp4``
    and shows it on ``trackers`` (:meth:`Tracker.log_video`: TensorBoard, W&B).

    The rollout runs in the driver on an env from ``make_env`` (which must render:
    ``render_mode="rgb_array"``), from the episode seeds of train's evaluation (``seed``);
    its frames are encoded and handed to the trackers in a background thread, so that the
    run goes on while they are written. ``dartil train --video-every K``.
    """

    def __init__(
        self,
        make_env,
        every: int,
        directory: str | os.PathLike,
        trackers: tuple | Callable[[], tuple] = (),
        *,
        fps: float | None = None,
        max_frames: int | None = 300,
        seed: int = 0,
        iterations: int | None = None,
    ) -> None:
        from dartil.validation import positive_int

        self.make_env, self.every = make_env, positive_int("every", every)
        self.directory = Path(directory)
        # (a callable: the trackers as they are when a video is ready, as a session's,
        # which open at the run's first iteration)
        self.trackers = trackers if callable(trackers) else (lambda: tuple(trackers))
        self.fps, self.max_frames, self.seed = fps, max_frames, seed
        self.last = iterations  # (N: its video is made whatever k)
        self.written: list[Path] = []
        self._pending: list = []
        self._shot = None  # (this iteration's, handed on after the trackers saw its record)
        self._pool = None

    def __call__(self, record: Any, times: IterationTimes) -> None:
        """Hand this iteration's rollout (if it was filmed) to the background writer: after
        ``on_policy``, and after the trackers before this callback saw the record."""
        if self._shot is None:
            return
        from concurrent.futures import ThreadPoolExecutor

        n, frames, fps = self._shot
        self._shot = None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="dartil-video")
        self._pending.append(self._pool.submit(self._deliver, n, frames, fps))

    def due(self, iteration: int) -> bool:
        return iteration % self.every == 0 or iteration == self.last

    def on_policy(self, record: Any, policy: Any) -> None:
        n = int(record.iteration)
        if not self.due(n):
            return
        from dartil.rollout import filmed_rollout

        env = self.make_env()
        try:
            steps = env.spec.max_episode_steps if env.spec else None
            shot = filmed_rollout(env, policy, self.seed, steps or 1000, self.fps, self.max_frames)
        finally:
            env.close()
        self._shot = (n, shot.frames, 1 / shot.seconds)

    def _deliver(self, n: int, frames: list, fps: float) -> Path:
        import numpy as np

        from dartil.video import write_video

        path = write_video(self.directory / f"iteration-{n:03d}.mp4", np.stack(frames), fps)
        for tracker in self.trackers():
            tracker.log_video(n, path, frames, fps)
        return path

    def on_end(self, history: list, stopped: bool) -> None:
        """Wait for the videos still being written (an error in one is raised here)."""
        try:
            for future in self._pending:
                self.written.append(future.result())
        finally:
            self._pending = []
            if self._pool is not None:
                self._pool.shutdown()
                self._pool = None


class LineTracker(Tracker):
    """One line per iteration on standard output: the run's name, the iteration, its
    reward and minutes (flushed, so that a log shows it at once)."""

    def __init__(self, name: str, stream: Any = None) -> None:
        self.name = name
        self.stream = stream  # (None: standard output)

    def __call__(self, record: Any, times: IterationTimes) -> None:
        values = scalars(record, times)
        if times.replayed:  # (the earlier run's time is not this run's)
            values.pop("iteration_seconds", None)
        self.log(int(record.iteration), values)

    def log(self, step: int, values: dict[str, float]) -> None:
        seconds = values.get("iteration_seconds", math.nan)
        took = "read back" if math.isnan(seconds) else f"{seconds / 60:.1f} min"
        reward = values.get("reward", math.nan)
        line = f"{self.name}: iteration {step} done, reward {reward:.2f} ({took})"
        print(line, file=self.stream or sys.stdout, flush=True)

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class TrackingConfig:
    """Which trackers each run opens: picklable, so worker processes open their own.

    Attributes:
        tensorboard: a root directory; each run writes to ``tensorboard/<run name>``.
        wandb: open a W&B run per run (offline unless ``wandb_mode`` says otherwise).
        wandb_project, wandb_mode, wandb_dir: passed to :class:`WandbTracker`.
        lines: print a line per iteration of each run (:class:`LineTracker`).
    """

    tensorboard: str | None = None
    wandb: bool = False
    wandb_project: str = "dartil"
    wandb_mode: str = "offline"
    wandb_dir: str | None = None
    lines: bool = False

    @property
    def enabled(self) -> bool:
        return self.tensorboard is not None or self.wandb or self.lines

    def open(self, name: str, config: dict | None = None) -> list[Tracker]:
        """The trackers of one run called ``name`` (a relative path, e.g. ``fig1/p0-m00-e003``);
        the caller closes them (or uses :meth:`session`). If one cannot open, those
        already open are closed before the error propagates."""
        trackers: list[Tracker] = []
        try:
            if self.lines:
                trackers.append(LineTracker(name))
            if self.tensorboard is not None:
                trackers.append(TensorBoardTracker(Path(self.tensorboard) / name))
            if self.wandb:
                trackers.append(
                    WandbTracker(self.wandb_project, name, config, self.wandb_mode, self.wandb_dir)
                )
        except BaseException:
            for tracker in trackers:
                tracker.close()
            raise
        return trackers

    def check_installed(self) -> None:
        """The packages the trackers need are installed (an ImportError saying which)."""
        import importlib.util

        needed = ["tensorboard"] if self.tensorboard is not None else []
        needed += ["wandb"] if self.wandb else []
        for module in needed:  # (each the name of its extra too)
            if importlib.util.find_spec(module) is None:
                raise ImportError(f"{module} tracking needs it: pip install 'dartil[{module}]'")

    @contextlib.contextmanager
    def session(self, name: str, config: dict | None = None) -> Iterator[list[Callback]]:
        """``with config.session(name) as callbacks: train(..., callbacks=callbacks)``:
        one callback that opens the run's trackers (:meth:`open`) at the first iteration
        it is given; they are closed when the block ends, as :meth:`Tracker.stopped` with
        the exit code where an exception ends it. A run that stops before its first
        iteration opens none, and leaves no log."""
        self.check_installed()  # (now, not after the run's first iteration)
        opening = _Opening(self, name, config)
        try:
            yield [opening]
        except BaseException as error:
            opening.close(_exit_code(error))
            raise
        opening.close(0)


class _Opening:
    """The callback of :meth:`TrackingConfig.session`: one run's trackers, opened at the
    first iteration."""

    def __init__(self, tracking: TrackingConfig, name: str, config: dict | None) -> None:
        self.tracking, self.name, self.config = tracking, name, config
        self.trackers: list[Tracker] | None = None

    def __call__(self, record: Any, times: IterationTimes) -> None:
        if self.trackers is None:
            self.trackers = self.tracking.open(self.name, self.config)
        for tracker in self.trackers:
            tracker(record, times)

    def close(self, code: int) -> None:
        """Close every tracker (each, even where one fails: the first error is raised)."""
        trackers, self.trackers = self.trackers or [], []
        with contextlib.ExitStack() as stack:
            for tracker in reversed(trackers):  # (an ExitStack closes the last first)
                stack.callback(tracker.end, code)


def tracked(tracking: TrackingConfig | None, name: str, config: dict | None = None):
    """:meth:`TrackingConfig.session` of ``tracking``, or no trackers when it is None."""
    if tracking is None or not tracking.enabled:
        return contextlib.nullcontext([])
    return tracking.session(name, config)
