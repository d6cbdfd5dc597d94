"""The ``dartil`` command line.

dartil compare    a comparison of the methods on random Grid Worlds, or on any env
dartil reproduce  a figure of the paper (make demo: fig1 at quick scale)
dartil status     where each cell of a figure run stands, and its results so far
dartil train      one method on one env (any Gymnasium id and supervisor), its history
dartil teleop     demonstrations by keyboard with noise injected, then the learner
dartil render     a GIF of a supervisor rollout
dartil theory     the paper's bounds against the exact quantities on a Grid World
dartil expert     train, evaluate or list the MuJoCo experts (dartil[mujoco])
dartil dataset    a saved dataset's contents; its export to Minari or imitation, import

Each command is a module here, with ``add(commands)`` (its sub-parser), ``run(args,
console)`` (the command, its exit code) and ``OUTPUTS`` (what it writes, checked before
any work); :mod:`dartil.cli.options` holds the options several commands share and
:mod:`dartil.cli.output` what several print.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Sequence
from typing import NoReturn

import gymnasium as gym
from rich.console import Console

from dartil.backends import CollectionError
from dartil.checkpoint import CheckpointInUse
from dartil.cli import (
    compare,
    dataset,
    evaluate,
    expert,
    options,
    output,
    render,
    reproduce,
    status,
    teleop,
    theory,
    train,
)
from dartil.rollout import RolloutError

#: The commands, by name: their modules.
_MODULES = {
    "compare": compare,
    "dataset": dataset,
    "evaluate": evaluate,
    "expert": expert,
    "reproduce": reproduce,
    "render": render,
    "status": status,
    "teleop": teleop,
    "theory": theory,
    "train": train,
}
#: What each command runs: ``run(args, console) -> exit code``.
_COMMANDS = {name: module.run for name, module in _MODULES.items()}
#: What each command writes, by option: a "file" or a "directory". Checked before any
#: work starts (:func:`dartil.cli.options.check_paths`), so that a bad path does not cost
#: a finished run.
_OUTPUTS = {name: module.OUTPUTS for name, module in _MODULES.items()}

# The names the tests (and scripts) import from here.
_backend = options.backend_config
_method = options.method_of
_formatted = output.formatted


class _Parser(argparse.ArgumentParser):
    """argparse's errors in one line in dartil's style, ``dartil: error: ...`` (the
    sub-command first where a sub-command's parser found it), exit code 2; ``--help``
    is argparse's."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]  # ("dartil train": "train")
        where = f"{command}: " if command else ""
        self.exit(2, f"dartil: error: {where}{' '.join(message.splitlines())}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dartil", description="Imitation learning with noise injection (DART).")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an error (default: one line)"
    )
    commands = parser.add_subparsers(dest="command", parser_class=_Parser)
    for module in _MODULES.values():
        module.add(commands)
    return parser


#: The errors a user's input causes: one line, exit code 2.
_USER_ERRORS = (
    ValueError,
    CheckpointInUse,
    TypeError,
    KeyError,
    FileExistsError,
    FileNotFoundError,
    PermissionError,
    ConnectionError,
    CollectionError,
    RolloutError,
    ImportError,
    gym.error.Error,
)


def main(argv: Sequence[str] | None = None) -> int:
    from dartil.interrupts import Interrupted, exit_now, quiet_resource_tracker, stop_on_signals

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "config", None):
        try:
            args = options.with_config(args, argv)
        except ValueError as error:
            print(f"dartil: error: {_one_line(error)}", file=sys.stderr)
            return 2
    console = Console()
    if args.version:
        from dartil._version import __version__

        console.print(f"dartil {__version__}")
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    quiet_resource_tracker()  # an interrupted command leaves its semaphores to it
    _import_from_here()
    warnings.showwarning = _one_line_warning
    try:
        options.check_paths(args, _OUTPUTS.get(args.command, {}))
        with stop_on_signals():
            return _COMMANDS[args.command](args, console)
    except Interrupted as stop:
        hints = {
            "reproduce": " (the finished cells are kept: run it again with --resume)",
            "expert": " (the training's last checkpoint is kept in --out: run the same "
            "command again to go on from it)",
        }
        hint = hints.get(args.command, "")
        print(f"dartil: interrupted by {stop}{hint}", file=sys.stderr)
        exit_now(stop.exit_code)
    except _USER_ERRORS as error:
        if args.debug:
            raise
        print(f"dartil: error: {_one_line(error)}", file=sys.stderr)
        return 2
    except Exception as error:
        if args.debug:
            raise
        print(
            f"dartil: error: {type(error).__name__}: {_one_line(error)} (run with --debug for "
            "the traceback)",
            file=sys.stderr,
        )
        return 1


def _import_from_here() -> None:
    """Import strings and ``--plugin`` modules are found in the current directory too, as
    ``python -m`` finds them (last on ``sys.path``: an installed package of the same name
    wins; the processes backend's workers inherit the path)."""
    here = os.getcwd()
    if here not in sys.path and "" not in sys.path:
        sys.path.append(here)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as ``dartil: warning: ...`` (Python's shows the file, line and source)."""
    print(f"dartil: warning: {message}", file=sys.stderr if file is None else file)


def _one_line(error: BaseException) -> str:
    """The error's message; a RolloutError's traceback is left for --debug."""
    text = str(error) or type(error).__name__
    if isinstance(error, KeyError) and error.args:
        text = str(error.args[0])
    return text.split("\nTraceback", 1)[0].strip()
