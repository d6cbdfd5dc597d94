"""The code's names are spelled one way (docs/development.md, "Names and spelling")."""

from __future__ import annotations

import io
import re
import tokenize
import warnings
from pathlib import Path

import pytest

import dartil

SOURCE = Path(dartil.__file__).resolve().parent
#: British spellings of the words dartil's names use (prose may keep them).
BRITISH = re.compile(r"[Bb]ehaviour|[Nn]ormalis(e|ed|es|ing|ation)")


def _names(path: Path) -> set[str]:
    tokens = tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
    return {token.string for token in tokens if token.type == tokenize.NAME}


def test_every_name_in_the_package_is_spelled_in_american_english():
    british = {
        f"{path.relative_to(SOURCE)}: {name}"
        for path in sorted(SOURCE.rglob("*.py"))
        for name in _names(path)
        if BRITISH.search(name)
    }
    assert not british


def test_the_finder_sees_a_british_name(tmp_path):
    """(The check above can fail: a file with one such name is caught.)"""
    module = tmp_path / "m.py"
    module.write_text('def normalise(x):\n    """behaviour in prose is fine"""\n')
    assert {name for name in _names(module) if BRITISH.search(name)} == {"normalise"}


@pytest.mark.parametrize("where", [dartil, dartil.methods], ids=["dartil", "dartil.methods"])
def test_the_old_name_of_behavior_still_imports_with_a_warning(where):
    with pytest.warns(DeprecationWarning, match="Behaviour is now Behavior"):
        old = where.Behaviour
    assert old is dartil.Behavior
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(AttributeError, match="no attribute 'Behaviours'"):
            where.Behaviours  # noqa: B018
