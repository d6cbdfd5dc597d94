"""Objects named on the command line: built-in names, import strings and plugin modules.

An import string is ``package.module:object`` (``object`` may be dotted, e.g.
``mypkg.experts:Expert.default``). A plugin module (``--plugin mypkg.plugin``) is imported
before anything is looked up, so it can register its env with Gymnasium
(``gymnasium.register``) and its supervisor with dartil
(:func:`dartil.supervisors.register_supervisor`) together; a supervisor's import string
imports its module too, which registers whatever that module registers.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import Any

__all__ = ["import_extra", "import_object", "is_import_string", "load_plugins"]


def import_extra(module: str, extra: str) -> Any:
    """The optional ``module`` a feature needs, or an ImportError naming the dartil
    extra that installs it (``pip install 'dartil[extra]'``)."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(f"this needs {module}: pip install 'dartil[{extra}]'") from error


def is_import_string(text: str) -> bool:
    return ":" in text


def import_object(text: str, what: str) -> Any:
    """The object an import string ``module:attribute`` names; errors say which part failed.

    ``what`` names the option in the messages (e.g. ``"--supervisor"``).
    """
    module_name, sep, attribute = text.partition(":")
    if not sep or not module_name or not attribute:
        raise ValueError(
            f"{what} {text!r} is not an import string of the form 'package.module:object'"
        )
    try:
        module = importlib.import_module(module_name)
    except Exception as error:  # an ImportError, or the module's own error
        raise ValueError(
            f"{what} {text!r}: cannot import module {module_name!r} "
            f"({type(error).__name__}: {error})"
        ) from error
    found: Any = module
    for part in attribute.split("."):
        try:
            found = getattr(found, part)
        except AttributeError:
            raise ValueError(
                f"{what} {text!r}: {module_name!r} has no attribute {attribute!r}"
            ) from None
    return found


def load_plugins(modules: Iterable[str]) -> None:
    """Import each plugin module (``--plugin``), naming the one that fails."""
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception as error:
            raise ValueError(
                f"--plugin {name!r}: cannot import it ({type(error).__name__}: {error})"
            ) from error
