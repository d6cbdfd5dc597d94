"""``dartil train``: one method on one env (any Gymnasium id and supervisor), its history."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
from pathlib import Path

from rich.console import Console

from dartil.cli.options import (
    Task,
    add_budget,
    add_config,
    add_method,
    backend_config,
    check_clip,
    check_method_args,
    json_form,
    kept,
    method_params,
    positive,
    run_form,
    tracking_config,
    write_output,
)
from dartil.cli.output import noise_column, normalized, print_frame

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {
    "out": "file",
    "save_data": "file",
    "save_learner": "directory",
    "checkpoint": "directory",
    "data_dir": "directory",
    "video_dir": "directory",
}


def add(commands) -> None:
    parser = commands.add_parser("train", help="train one method on one env and print its history")
    add_method(parser)
    add_budget(parser)
    parser.add_argument("--out", help="also write the history to this CSV file")
    parser.add_argument(
        "--save-data",
        metavar="PATH",
        help="save the aggregate dataset to this file at the end (and, on a stop, the "
        "episodes collected so far)",
    )
    parser.add_argument(
        "--save-learner",
        metavar="DIR",
        help="save the final learner as a policy directory (dartil evaluate DIR, "
        "dartil.load_policy)",
    )
    parser.add_argument(
        "--initial-data",
        metavar="PATH",
        help="start the aggregate from a dataset file (written by --save-data)",
    )
    parser.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="write the run's state to DIR after every iteration; the same command run "
        "again goes on from the last one written (an interrupted run loses one iteration)",
    )
    parser.add_argument(
        "--data-dir",
        metavar="DIR",
        help="keep the aggregate's observations in files in DIR, not in memory (images: "
        "a --checkpoint then names those files instead of copying them at every save)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out, --save-data or --save-learner (else refused; a "
        "run resumed from its --checkpoint writes them again)",
    )
    parser.add_argument(
        "--video-every",
        type=positive,
        metavar="K",
        help="film one rollout of the learner at iterations 0, K, 2K, ... and N: an mp4 in "
        "--video-dir, shown by --tensorboard and --wandb (dartil[lerobot]: PyAV)",
    )
    parser.add_argument(
        "--video-dir",
        metavar="DIR",
        help="where --video-every's videos go (default: videos/<the run's tracking name>)",
    )
    add_config(parser)


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.data import Dataset

    task = Task.of(args)
    check_method_args(args, [args.method])
    check_clip(args, task.discrete)
    params = method_params(args, args.method, discrete=task.discrete)
    form = run_form(args, params)
    if args.print_config:
        print(json_form(form))
        return 0
    _refuse_overwrites(args)
    initial = Dataset.load(args.initial_data) if args.initial_data else None
    if initial is not None:
        _check_initial_data(initial, args.initial_data, task.make_env)
    config = _config(args, console, task, form, initial)
    result = _train(args, config)
    _print_history(args, console, task, config.method, result)
    if args.out:
        write_output(args.out, result.history_frame().to_csv(index=False))
        console.print(f"history written to {args.out}")
    if args.save_data and result.saved_data is None:  # (the warning above said why)
        print(f"dartil: error: the dataset was not written to {args.save_data}", file=sys.stderr)
        return 1
    if args.save_data:
        console.print(f"dataset ({len(result.data)} steps) written to {result.saved_data}")
    if args.save_learner:
        console.print(f"policy written to {result.save(args.save_learner)}")
    return 0


#: The outputs a second run would replace, and what each holds.
_KEPT_OUTPUTS = {"out": "a history", "save_data": "a dataset", "save_learner": "a policy"}


def _refuse_overwrites(args: argparse.Namespace) -> None:
    """An existing ``--out``, ``--save-data`` or ``--save-learner`` is another run's: it
    is refused before any work, unless ``--overwrite``, or this run resumes from its
    ``--checkpoint`` (the same run, writing them again)."""
    from pathlib import Path

    checkpoint = args.checkpoint and Path(args.checkpoint)
    resuming = bool(checkpoint) and checkpoint.is_dir() and any(checkpoint.iterdir())
    if args.overwrite or resuming:
        return
    for name, holds in _KEPT_OUTPUTS.items():
        value = getattr(args, name)
        path = Path(value) if value else None
        if path is None or not path.exists() or (path.is_dir() and not any(path.iterdir())):
            continue
        if path.is_char_device() or path.is_fifo():  # (/dev/stdout: a stream, not a file)
            continue
        flag = f"--{name.replace('_', '-')}"
        raise FileExistsError(
            f"{flag} {value} exists ({holds} of another run?): give --overwrite to replace "
            "it, or another path"
        )


def _config(args: argparse.Namespace, console: Console, task: Task, form: dict, initial):
    """The run's :class:`dartil.run_config.RunConfig`: its JSON form, with the parts the
    command made already (the env, supervisor, learner and method, the initial data)."""
    from dartil.methods import make_method
    from dartil.run_config import DataOptions, RunConfig

    data = form["data"]
    return RunConfig.from_dict(
        {**form, "backend": dataclasses.asdict(backend_config(args))},
        env=task.make_env,
        supervisor=task.supervisor,
        learner=task.learner(args),
        method=make_method(args.method, **form["method"]["options"]),
        data=DataOptions(
            initial,
            data["data_dir"],
            data["clip_supervisor"],
            data["tabulate"],
            data["subsample"],
            data["raw_actions"],
        ),
        progress=console.is_terminal,
    )


def _train(args: argparse.Namespace, config):
    """The run (:func:`dartil.train.train`), checkpointed (under its key,
    :meth:`~dartil.run_config.RunConfig.key`), tracked, and its finished iterations kept
    if it stops."""
    from dartil.tracking import LineTracker
    from dartil.train import train

    # The run's key, of everything its results depend on (the env, supervisor and
    # learner as named on the command line): its checkpoint's, and in its tracking name,
    # so that runs that differ in any of it are separate runs in TensorBoard.
    key = config.key()
    name = f"train/{args.env.replace('/', '-')}/{config.method.name}/seed-{args.seed}-{key[:8]}"
    tracked = {**config.tracked_config(), "initial_data": args.initial_data}
    finished: list = []  # the iterations done so far, kept if the run is interrupted
    what = "iterations" if config.budget.evaluate_at is None else "evaluated iterations"
    keeping = kept(args, finished, config.budget.records, what, _history_csv)
    # Off a terminal (a log, a pipe), a line per iteration as it ends, on stderr (stdout
    # may carry the history: --out /dev/stdout).
    lines = [] if sys.stderr.isatty() and sys.stdout.isatty() else [LineTracker(name, sys.stderr)]
    with tracking_config(args).session(name, tracked) as callbacks, keeping:
        said = _SaysResumed(args.checkpoint)
        videos = _videos(args, config, name, callbacks)
        callbacks = [said, *lines, *callbacks, *videos, lambda r, t: finished.append(r)]
        return train(config, callbacks=callbacks)


def _videos(args: argparse.Namespace, config, name: str, callbacks: list) -> list:
    """``--video-every``: the callback that films the learner, shown on the run's
    trackers (the session's callback, whose trackers open at the first iteration)."""
    if args.video_every is None:
        if args.video_dir is not None:
            raise ValueError("--video-dir applies with --video-every")
        return []
    import os

    from dartil.cli.options import env_maker
    from dartil.tracking import RolloutVideo

    if not os.environ.get("DISPLAY"):  # (MuJoCo renders offscreen, as evaluate's videos)
        os.environ.setdefault("MUJOCO_GL", "egl")
    make_env = env_maker(args.env, {**dict(args.env_arg), "render_mode": "rgb_array"})
    directory = Path(args.video_dir) if args.video_dir else Path("videos") / name
    video = RolloutVideo(
        make_env, args.video_every, directory, lambda: _opened(callbacks),
        iterations=args.iterations,
        seed=config.seed,
    )  # fmt: skip
    return [video]


def _opened(callbacks: list) -> tuple:
    """The trackers a tracking session's callbacks have opened so far."""
    return tuple(t for c in callbacks for t in (getattr(c, "trackers", None) or ()))


class _SaysResumed:
    """Says on stderr, as the run starts, that it goes on from its checkpoint."""

    def __init__(self, checkpoint: str | None) -> None:
        self.checkpoint = checkpoint

    def on_start(self, start) -> None:
        if start.resumed:
            print(
                f"dartil: resuming from the checkpoint in {self.checkpoint}: "
                f"{start.resumed} of {start.iterations} records read back",
                file=sys.stderr,
                flush=True,
            )

    def __call__(self, record, times) -> None:
        return None


def _print_history(args: argparse.Namespace, console: Console, task: Task, method, result):
    """The run's history, a row per iteration, and what its normalised reward is."""
    history = result.history_frame().set_index("iteration")
    # (a gated method: who acted, not beta; the labelled steps beside the demonstrations)
    who = ("samples", "interventions") if method.gated else ("extra_rollouts", "beta")
    print_frame(
        console,
        history,
        f"{method.name} on {args.env} {task.env_kwargs or ''}".strip(),
        (
            "demonstrations",
            *who,
            noise_column(history, task.discrete),
            "reward",
            "normalized_reward",
            "surrogate_loss_rate",
        ),
    )
    console.print(
        f"supervisor's expected return: {result.supervisor_return:.3f}; {normalized(result)}"
    )


def _check_initial_data(initial, path: str, make_env) -> None:
    """``--initial-data`` fits the command's spaces (as ``train`` checks ``initial_data``,
    but with errors naming the option and the file; the warning of data from another
    env or setting is train's alone)."""
    if not len(initial):
        raise ValueError(f"--initial-data {path!r} holds no steps")
    with contextlib.closing(make_env()) as env:
        initial.check_fits(env.observation_space, env.action_space, f"--initial-data {path!r}:")


def _history_csv(records: list) -> str:
    from dartil.train import history_frame

    return history_frame(records).to_csv(index=False)
