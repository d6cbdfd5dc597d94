"""The README is for users: short, it starts with the two set-up commands, its quick start
prints what it shows, and its commands are the CLI's.

Every ```python block of the README (and of docs/*.md) runs in tests/test_docs.py; this
file checks what is particular to the README.
"""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"
#: The README's shell blocks: unlabelled fences and those labelled a shell.
_SHELL_FENCES = ("", "bash", "sh", "shell", "console")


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


def _run(block: tuple[int, str], namespace: dict) -> str:
    """Execute a block in ``namespace``; what it printed."""
    line, code = block
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, f"README.md, the block at line {line}", "exec"), namespace)
    return printed.getvalue()


def _shown_output() -> list[str]:
    """The quick start's printed ``Run(...)`` lines, as the README shows them."""
    return re.findall(r"^Run\(.*\)$", README.read_text(), flags=re.MULTILINE)


def test_the_readme_starts_with_the_two_set_up_commands_and_stays_short():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines (at most 300)"
    assert lines[0] == "# dartil"
    first_block = re.search(r"^```(\w*)\n(.*?)^```$", text, flags=re.MULTILINE | re.DOTALL)
    assert first_block.start() < 40  # near the top
    assert first_block[2].splitlines() == ["make demo", "make test"]
    for section in ("## Install", "## Reproducing the paper", "## Your own task"):
        assert section in lines, f"README.md: no {section!r} section"


def test_the_readme_has_its_examples():
    assert len(_python_blocks()) == 3  # the two quick starts and your own task
    assert len(_shown_output()) == 2


def test_the_quick_start_prints_what_the_readme_shows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    printed = _run(_block("dartil.TabularSupervisor.from_env"), {}).splitlines()
    assert [line for line in printed if line.startswith("Run(")] == _shown_output()
    assert printed[-1] == "[2]"  # "then DART's seven records and `[2]`"


def test_the_reproduction_table_has_a_row_per_figure():
    from dartil.experiments.specs import FIGURES

    rows = [line for line in README.read_text().splitlines() if line.startswith("| ")]
    commands = re.findall(r"`dartil reproduce ([^\s`]+)", "\n".join(rows))
    named = {command for command in commands if not command.endswith("-spec.json")}
    assert named == set(FIGURES), set(FIGURES) ^ named
    for spec in set(commands) - named:  # a row may run a committed spec file
        assert (README.parent / spec).is_file(), spec


# (Each `dartil ...` line of the README is parsed by tests/test_docs.py, with every page.)
