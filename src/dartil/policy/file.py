"""A trained policy in a directory: the format, below the run that writes it.

As stable-baselines3's ``save_util`` works on plain dicts and files, this module works on
a card (a dict) and a learner object, and knows nothing of runs or methods:

- ``card.json``: what :meth:`dartil.train.Run.save` puts in it (dartil's version, the
  method, its final noise level, the run's options, the env id and spaces, the
  supervisor, the last record) and ``files``: the SHA-256 of each other file;
- the learner's file(s): ``learner.joblib`` for a scikit-learn estimator (its own
  persistence), or ``learner.pt`` for a torch learner: its ``state_dict``, its
  constructor's parameters and its fitted attributes (:mod:`dartil.policy` makes them).

Each file is written atomically, the learner first and the card last, so a card always
vouches for a complete learner. Reading checks the format, the checksums and dartil's
version, each failure one line naming the file and what differs
(:class:`PolicyFileError`).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from dartil.files import atomic_write_bytes, atomic_write_text

__all__ = ["CARD", "FORMAT", "PolicyFileError", "read_policy", "write_policy"]

FORMAT = "dartil.Policy/1"
CARD = "card.json"


class PolicyFileError(ValueError):
    """A policy directory that cannot be used: missing, corrupt, or of another version."""


def write_policy(directory: str | Path, card: dict[str, Any], files: dict[str, bytes]) -> Path:
    """Write ``files`` (name -> bytes) and ``card`` (with their checksums) to ``directory``,
    each atomically, the card last."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"the policy path {str(directory)!r} is a file; give a directory")
    directory.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        atomic_write_bytes(directory / name, data)
    sums = {name: hashlib.sha256(data).hexdigest() for name, data in files.items()}
    card = _strict({**card, "format": FORMAT, "files": sums})
    text = json.dumps(card, indent=2, sort_keys=True, default=str, allow_nan=False)
    atomic_write_text(directory / CARD, text)
    return directory


def _strict(value: Any) -> Any:
    """``value`` with every NaN or infinite float as None (JSON's null): strict JSON,
    which every reader takes (``JSON.parse`` refuses NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(item) for item in value]
    return value


def read_policy(directory: str | Path, version: str) -> tuple[dict[str, Any], dict[str, bytes]]:
    """(the card, its files' bytes) of the policy in ``directory``, checked: its format,
    each file's checksum, and that dartil ``version`` wrote it (another version is
    refused, naming both: a learner saved by another dartil may not load the same)."""
    directory = Path(directory)
    card = _card(directory)
    if card.get("dartil") != version:
        raise PolicyFileError(
            f"{directory / CARD} was written by dartil {card.get('dartil')!r}, this is "
            f"{version}: save the policy again with this version"
        )
    files = card.get("files")
    if not isinstance(files, dict) or not files:
        raise PolicyFileError(f"{directory / CARD} names no files with their checksums")
    return card, {name: _checked(directory / name, str(digest)) for name, digest in files.items()}


def _checked(path: Path, digest: str) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as error:
        raise PolicyFileError(f"cannot read {path}: {error.strerror or error}") from None
    if hashlib.sha256(data).hexdigest() != digest:
        raise PolicyFileError(
            f"{path} does not match the checksum in {CARD}: the file is corrupt or was "
            "changed after it was saved"
        )
    return data


def _card(directory: Path) -> dict[str, Any]:
    path = directory / CARD
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PolicyFileError(f"no policy in {directory}: {path} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise PolicyFileError(f"{path} is not a readable policy card: {error}") from None
    if not isinstance(card, dict) or card.get("format") != FORMAT:
        raise PolicyFileError(f"{path} is not a {FORMAT} card")
    return card
