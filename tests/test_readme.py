"""The README's Python examples run as written, and print what the README says they print.

Each ```python block is executed as a user would paste it, one namespace for the whole
README (its later examples use the quick start's ``run``, ``make_env`` and
``supervisor``), in a scratch directory. Two examples run with smaller budgets, named in
the test; the one sized for hours (the driving simulator at the paper's scale) runs with
``dartil.train`` recording its arguments.
"""

import contextlib
import io
import re
from pathlib import Path

import pytest

import dartil

README = Path(__file__).resolve().parent.parent / "README.md"


def _python_blocks() -> list[tuple[int, str]]:
    """(line number, code) of each ```python block, in order."""
    blocks, code, start = [], None, 0
    for number, line in enumerate(README.read_text().splitlines(), 1):
        if code is None and line.strip() == "```python":
            code, start = [], number + 1
        elif code is not None and line.strip() == "```":
            blocks.append((start, "\n".join(code) + "\n"))
            code = None
        elif code is not None:
            code.append(line)
    return blocks


def _block(holding: str) -> tuple[int, str]:
    """The one block whose code holds ``holding``."""
    found = [block for block in _python_blocks() if holding in block[1]]
    assert len(found) == 1, f"README: {len(found)} python blocks hold {holding!r}"
    return found[0]


def _run(block: tuple[int, str], namespace: dict, smaller: dict | None = None) -> str:
    """Execute a block in ``namespace``; what it printed. ``smaller`` maps text of the
    block to what replaces it, for a smaller budget (each must be in the block)."""
    line, code = block
    for written, replacement in (smaller or {}).items():
        assert written in code, f"README.md, the block at line {line}: no {written!r}"
        code = code.replace(written, replacement)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, f"README.md, the block at line {line}", "exec"), namespace)
    return printed.getvalue()


def _quick_start(namespace: dict) -> str:
    return _run(_block("dartil.TabularSupervisor.from_env"), namespace)


def _shown_output() -> list[str]:
    """The quick start's printed ``Run(...)`` lines, as the README shows them."""
    return re.findall(r"^Run\(.*\)$", README.read_text(), flags=re.MULTILINE)


def test_the_readme_has_the_examples_these_tests_run():
    assert len(_python_blocks()) == 6  # a new example needs a test here
    assert len(_shown_output()) == 2


def test_the_quick_start_prints_what_the_readme_shows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    printed = _quick_start({}).splitlines()
    assert [line for line in printed if line.startswith("Run(")] == _shown_output()
    assert printed[-1] == "[2]"  # "then DART's seven records and `[2]`"


@pytest.mark.slow
def test_every_readme_example_runs_as_written(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    pytest.importorskip("minari")
    pytest.importorskip("datasets")
    pytest.importorskip("tensorboard")
    pytest.importorskip("wandb")
    pytest.importorskip("Box2D")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    namespace: dict = {}
    _quick_start(namespace)
    _run(_block("run.data.save("), namespace)
    assert Path("grid.data").is_file() and Path("grid-imitation").is_dir()
    assert (tmp_path / "minari" / "dartil" / "grid-dart-v0").is_dir()
    _run(_block("from dartil.tracking import"), namespace)
    assert Path("dart.csv").is_file() and list(Path("tb", "dart").iterdir())
    assert list(Path("wandb-runs", "wandb").glob("offline-run-*"))
    # The next two as written, but for their budgets (minutes each on these 2 cores).
    cartpole = {"trials=5": "trials=2", "iterations=4, batch_size=5": "iterations=1, batch_size=2"}
    _run(_block('gym.make("CartPole-v1")'), {}, smaller=cartpole)
    assert Path("cartpole.png").is_file()
    lunar = {"iterations=6, batch_size=2)": "iterations=1, batch_size=1, eval_rollouts=2)"}
    _run(_block("from dartil.envs.lunar import"), namespace, smaller=lunar)
    assert len(namespace["run"].history) == 2

    asked = []
    monkeypatch.setattr(dartil, "train", lambda *args, **kwargs: asked.append((args, kwargs)))
    _run(_block('"dartil/Driving-v0"'), {})  # hours at the paper's scale: what it asks for
    (make_env, supervisor, learner, method), options = asked[0]
    assert make_env().spec.id == "dartil/Driving-v0"
    assert type(supervisor).__name__ == "PlannerSupervisor"
    assert (learner.epochs, method.estimation_rollouts, options["batch_size"]) == (10, 10, 100)


#: The README's shell blocks: unlabelled fences and those labelled a shell.
_SHELL_FENCES = ("", "bash", "sh", "shell", "console")


def _command_lines() -> list[tuple[int, str]]:
    """(line number, command) of each ``dartil ...`` line in the README's shell blocks:
    backslash continuations joined, comments cut."""
    commands, fence, pending = [], None, None
    for number, line in enumerate(README.read_text().splitlines(), 1):
        if line.startswith("```"):
            fence = None if fence is not None else line[3:].strip()
            continue
        if fence not in _SHELL_FENCES:
            continue
        if pending is not None:
            pending = (pending[0], pending[1] + " " + line.strip())
        elif line.lstrip().startswith("dartil "):
            pending = (number, line.strip())
        else:
            continue
        if pending[1].endswith("\\"):
            pending = (pending[0], pending[1][:-1].rstrip())
        else:
            commands.append((pending[0], pending[1].split("  #")[0].strip()))
            pending = None
    return commands


def test_every_readme_command_line_parses():
    """Each ``dartil`` command the README shows names options the CLI has, with values of
    the right kind (parsing only: several run for hours)."""
    import shlex

    from dartil.cli import build_parser

    commands = _command_lines()
    assert len(commands) >= 15
    for line, command in commands:
        try:
            build_parser().parse_args(shlex.split(command)[1:])
        except SystemExit:
            pytest.fail(f"README.md line {line}: {command!r} does not parse")
