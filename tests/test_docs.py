"""The documentation's examples run as written, and its commands are the CLI's.

Every ```python block of README.md and of docs/*.md is executed as a reader would paste
it: one namespace per page, the page's blocks in order, in a scratch directory. Two HTML
comments on the lines just before a block's fence (invisible on the rendered page) tell
the test about it:

- ``<!-- slow -->``: the block takes long or needs an optional extra; it runs only under
  pytest's ``slow`` mark (``make test``, or ``-m "slow or not slow"``). A block that is
  not slow must not depend on one that is.
- ``<!-- test: replace "OLD" with "NEW" -->``: the test runs the block with OLD replaced
  by NEW (a smaller budget than the page shows; OLD must be in the block).

Output samples use ```text fences and commands ```bash fences; every ``dartil ...``
line of a shell block must parse with the command line's parser. The CLI reference of
the site is written by an mkdocs hook (docs/hooks/cli_reference.py), tested here too, as
is the strict build of the whole site where mkdocs is installed.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
#: The pages whose examples run: the README and every page of the site's own.
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
#: Pages kept as their authors wrote them (audits): not held to the fence rules.
AS_WRITTEN = {"gridworld-authors.md", "driving-authors.md"}
#: Fences whose lines are shell commands (``dartil ...`` lines are parsed).
SHELL_FENCES = ("", "bash", "sh", "shell", "console")
#: What an example's code names, and the optional module it then needs.
NEEDS = {
    "make_mujoco": "mujoco",
    "envs.lunar": "Box2D",
    "torch-mlp": "torch",
    "TorchMLPRegressor": "torch",
    "CNNClassifier": "torch",
    "to_minari": "minari",
    "to_imitation": "datasets",
    "to_lerobot": "av",
    "TensorBoardTracker": "tensorboard",
    "WandbTracker": "wandb",
}

_REPLACE = re.compile(r'<!-- test: replace ("(?:[^"\\]|\\.)*") with ("(?:[^"\\]|\\.)*") -->')


@dataclass
class Block:
    """One ```python block: where it is, its code, and what its markers say."""

    page: Path
    line: int
    code: str
    slow: bool = False
    replacements: list[tuple[str, str]] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.page.relative_to(ROOT)}, the block at line {self.line}"

    def runnable(self) -> str:
        code = self.code
        for old, new in self.replacements:
            assert old in code, f"{self.name}: no {old!r} to replace"
            code = code.replace(old, new)
        return code


def fences(page: Path) -> list[tuple[int, str, list[str]]]:
    """(line of the opening fence, its label, the lines inside) of each fenced block."""
    found, label, start, body = [], None, 0, []
    for number, line in enumerate(page.read_text().splitlines(), 1):
        if label is None and line.startswith("```"):
            label, start, body = line[3:].strip(), number, []
        elif label is not None and line.strip() == "```":
            found.append((start, label, body))
            label = None
        elif label is not None:
            body.append(line)
    assert label is None, f"{page.name}: the fence at line {start} is never closed"
    return found


def python_blocks(page: Path) -> list[Block]:
    lines = page.read_text().splitlines()
    blocks = []
    for start, label, body in fences(page):
        if label != "python":
            continue
        block = Block(page, start + 1, "\n".join(body) + "\n")
        above = start - 2  # the line before the fence (0-based)
        while above >= 0 and lines[above].strip().startswith("<!--"):
            marker = lines[above].strip()
            if marker == "<!-- slow -->":
                block.slow = True
            elif match := _REPLACE.fullmatch(marker):
                block.replacements.insert(0, (json.loads(match[1]), json.loads(match[2])))
            else:
                raise ValueError(f"{page.name} line {above + 1}: unknown marker {marker!r}")
            above -= 1
        blocks.append(block)
    return blocks


def _ids(pages):
    return [str(page.relative_to(ROOT)) for page in pages]


_FAST = [p for p in PAGES if any(not b.slow for b in python_blocks(p))]
_ANY = [p for p in PAGES if python_blocks(p)]


def _run_page(page: Path, slow: bool, tmp_path, monkeypatch) -> dict:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__docs__"}
    for block in python_blocks(page):
        if block.slow and not slow:
            continue
        if block.slow:
            for text, module in NEEDS.items():
                if text in block.code:
                    pytest.importorskip(module)
        exec(compile(block.runnable(), block.name, "exec"), namespace)
    return namespace


@pytest.mark.parametrize("page", _FAST, ids=_ids(_FAST))
def test_the_quick_examples_of_each_page_run(page, tmp_path, monkeypatch):
    _run_page(page, False, tmp_path, monkeypatch)


@pytest.mark.slow
@pytest.mark.parametrize("page", _ANY, ids=_ids(_ANY))
def test_every_example_of_each_page_runs(page, tmp_path, monkeypatch):
    _run_page(page, True, tmp_path, monkeypatch)


def test_the_examples_and_their_markers_are_found():
    blocks = [block for page in PAGES for block in python_blocks(page)]
    assert len(blocks) >= 10 and any(b.slow for b in blocks) and any(not b.slow for b in blocks)
    for block in blocks:
        block.runnable()  # every replacement names text of its block
    readme = python_blocks(ROOT / "README.md")
    assert not readme[0].slow and "dartil.TabularSupervisor.from_env" in readme[0].code


def test_every_fence_says_what_it_holds():
    """Output samples are ```text, commands ```bash: an unlabelled fence is neither."""
    for page in PAGES:
        if page.name in AS_WRITTEN:
            continue
        for start, label, _ in fences(page):
            assert label, f"{page.relative_to(ROOT)} line {start}: a fence without a language"


def _command_lines(page: Path) -> list[tuple[int, str]]:
    """(line, command) of each ``dartil ...`` line of the page's shell blocks, with
    backslash continuations joined and comments cut."""
    commands = []
    for start, label, body in fences(page):
        if label not in SHELL_FENCES:
            continue
        pending = None
        for offset, line in enumerate(body, start + 1):
            if pending is not None:
                pending = (pending[0], pending[1] + " " + line.strip())
            elif line.lstrip().startswith("dartil "):
                pending = (offset, line.strip())
            else:
                continue
            if pending[1].endswith("\\"):
                pending = (pending[0], pending[1][:-1].rstrip())
            else:
                commands.append((pending[0], pending[1].split("  #")[0].strip()))
                pending = None
    return commands


def test_every_command_of_the_docs_parses():
    """Each ``dartil`` command the pages show names options the CLI has, with values of
    the right kind (parsing only: several run for hours)."""
    from dartil.cli import build_parser

    count = 0
    for page in PAGES:
        for line, command in _command_lines(page):
            count += 1
            try:
                build_parser().parse_args(shlex.split(command)[1:])
            except SystemExit:
                pytest.fail(f"{page.relative_to(ROOT)} line {line}: {command!r} does not parse")
    assert count >= 30


def _hook():
    path = DOCS / "hooks" / "cli_reference.py"
    spec = importlib.util.spec_from_file_location("cli_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cli_reference_is_the_parsers_help():
    import argparse

    from dartil.cli import build_parser

    hook = _hook()
    page = (DOCS / "cli.md").read_text()
    assert page.count(hook.MARKER) == 1
    written = hook.on_page_markdown(page, None, None, None)
    assert hook.MARKER not in written
    assert hook.on_page_markdown("# no marker\n", None, None, None) == "# no marker\n"

    def commands(parser, level):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    yield sub, level
                    yield from commands(sub, level + 1)

    parser = build_parser()
    expected = [(parser, 2), *commands(parser, 2)]
    assert {p.prog for p, _ in expected} >= {
        "dartil train",
        "dartil reproduce",
        "dartil expert train",
    }
    headings = re.findall(r"^(#+) (dartil.*)$", written, flags=re.MULTILINE)
    assert headings == [("#" * level, p.prog) for p, level in expected]
    for sub, _ in expected:
        # Each section's text block is that command's --help (argparse wraps the usage
        # by width: compare the options it lists).
        options = {o for a in sub._actions if a.help != argparse.SUPPRESS for o in a.option_strings}
        section = written.split(f" {sub.prog}\n", 1)[1].split("\n```\n", 1)[0]
        assert section.lstrip().startswith("```text\nusage: " + sub.prog)
        for option in options:
            assert option in section, f"{sub.prog}: {option} missing from the reference"


@pytest.mark.slow
def test_the_site_builds_without_a_warning(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    pytest.importorskip("material")
    built = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert built.returncode == 0, built.stderr[-3000:]
    assert "WARNING" not in built.stderr, built.stderr[-3000:]
    reference = (tmp_path / "cli" / "index.html").read_text()
    assert "dartil expert train" in reference and "--protocol" in reference


def _glance_rows() -> list[tuple[str, str]]:
    """(figure, row) of each row of docs/reproducing.md's "Every figure at a glance"."""
    text = (DOCS / "reproducing.md").read_text(encoding="utf-8")
    table = text.split("## Every figure at a glance", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in table.splitlines():
        found = re.search(r"`dartil reproduce (\S+)", line)
        if line.startswith("|") and found:
            rows.append((found.group(1), line))
    return rows


def test_the_figures_at_a_glance_name_figures_and_results_that_exist():
    """Each row of the at-a-glance table runs a figure dartil has, or a committed spec
    file (``docs/results/<name>-spec.json``); a figure whose results are committed
    (docs/results/<name>/results.csv) is not "not measured yet"; and every committed
    figure has its row."""
    from dartil.experiments.specs import FIGURES

    rows = _glance_rows()
    assert len(rows) >= 8
    for figure, row in rows:
        spec_file = figure.startswith("docs/results/") and figure.endswith("-spec.json")
        assert figure in FIGURES or (spec_file and (ROOT / figure).is_file()), (
            f"the at-a-glance row {row[:60]!r} names no figure"
        )
        name = Path(figure).name.removesuffix("-spec.json") if spec_file else figure
        if (DOCS / "results" / name / "results.csv").exists():
            assert "not measured" not in row, f"{figure}'s results are committed: {row[:80]}"
    committed = {p.parent.name for p in (DOCS / "results").glob("*/results.csv")}
    named = {figure for figure, _ in rows}
    assert committed & set(FIGURES) <= named, f"no row for {sorted(committed - named)}"


#: The lines of a ``<!-- run -->`` shell block that the test does not run: the install
#: from a clone (the suite runs on the installed tree).
_NOT_RUN = ("git clone", "make install", ". .venv/bin/activate")


def shell_runs(page: Path) -> list[Block]:
    """The ```bash blocks marked ``<!-- run -->`` (with their replacements): walkthroughs
    whose ``dartil`` commands the slow test runs in order."""
    lines = page.read_text().splitlines()
    blocks = []
    for start, label, body in fences(page):
        if label != "bash":
            continue
        block, run, above = Block(page, start + 1, "\n".join(body) + "\n"), False, start - 2
        while above >= 0 and lines[above].strip().startswith("<!--"):
            marker = lines[above].strip()
            if marker == "<!-- run -->":
                run = True
            elif match := _REPLACE.fullmatch(marker):
                block.replacements.insert(0, (json.loads(match[1]), json.loads(match[2])))
            above -= 1
        if run:
            blocks.append(block)
    return blocks


def _commands_of(block: Block) -> list[str]:
    """The block's commands (continuations joined, comments cut), its replacements made."""
    commands, pending = [], ""
    for line in block.runnable().splitlines():
        text = line.split("#")[0].rstrip() if not line.lstrip().startswith("#") else ""
        if not text.strip():
            continue
        pending = f"{pending} {text.strip()}".strip()
        if pending.endswith("\\"):
            pending = pending[:-1].rstrip()
            continue
        commands.append(pending)
        pending = ""
    return commands


_WALKTHROUGHS = [b for page in PAGES for b in shell_runs(page)]


def test_the_walkthroughs_are_found_and_say_only_what_runs():
    assert any(b.page.name == "your-continuous-task.md" for b in _WALKTHROUGHS)
    for block in _WALKTHROUGHS:
        for command in _commands_of(block):
            assert command.startswith("dartil ") or command.startswith(_NOT_RUN), command


@pytest.mark.slow
@pytest.mark.parametrize("block", _WALKTHROUGHS, ids=[b.name for b in _WALKTHROUGHS])
def test_every_command_of_a_walkthrough_runs(block, tmp_path):
    """Each ``dartil`` line of a walkthrough, in order, in one scratch directory, as a
    reader would type them (smaller budgets by the page's replacements)."""
    from tests.forked_cli import DARTIL, run_cli

    pytest.importorskip("torch")
    pytest.importorskip("minari")
    pytest.importorskip("stable_baselines3")
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "minari"), "MPLBACKEND": "Agg"}
    ran = 0
    for command in _commands_of(block):
        if command.startswith(_NOT_RUN):
            continue
        result = run_cli([DARTIL, *shlex.split(command)[1:]], cwd=tmp_path, env=env, timeout=900)
        assert result.returncode == 0, f"{command}\n{result.stdout}\n{result.stderr}"
        ran += 1
    assert ran >= 5


def test_the_architecture_page_draws_the_layers_the_import_contract_enforces():
    """docs/ARCHITECTURE.md's layer list (its top-level lines, the experiments' and the
    command line's inside) is pyproject.toml's first import-linter contract, in order."""
    import tomllib

    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    enforced = [
        " | ".join(m.strip() for m in layer.split("|"))
        for layer in contracts["contracts"][0]["layers"]
    ]
    page = (DOCS / "ARCHITECTURE.md").read_text()
    drawing = page.split("```text", 1)[1].split("```", 1)[0]
    drawn = [
        re.split(r"\s{2,}", line)[0] for line in drawing.splitlines() if re.match(r"[a-z_]", line)
    ]
    assert drawn == enforced
