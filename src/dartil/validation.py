"""The one home of dartil's argument checks: each names the parameter and the bad value.

Every public entry point (``train``, the methods, the envs, the specs, the backends, the
learners) checks its arguments with these, so a bad value fails at once with the same
kind of message wherever it is given: ``"batch_size must be a positive integer, got 0"``.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

__all__ = [
    "any_out_of_range",
    "count",
    "env_name",
    "iteration_schedule",
    "optional_count",
    "out_of_range",
    "positive_int",
    "positive_number",
    "probability",
]


def count(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int >= ``minimum``, or a ValueError naming ``name`` and the value.

    Booleans and floats are refused even when they equal an integer (``True``, ``3.0``).
    """
    if not _is_count(value, minimum):
        raise ValueError(f"{name} must be {_kind(minimum)}, got {value!r}")
    return int(value)


def _is_count(value: Any, minimum: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | np.integer) and value >= minimum


def _kind(minimum: int) -> str:
    return {1: "a positive integer", 0: "a non-negative integer"}.get(
        minimum, f"an integer >= {minimum}"
    )


def positive_int(name: str, value: Any) -> int:
    """``value`` as a positive int, or a ValueError naming ``name``."""
    return count(name, value, 1)


def positive_number(name: str, value: Any) -> float:
    """``value`` as a finite float above 0, or a ValueError naming ``name`` and the value
    (a string or a boolean is refused, not converted)."""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    if not (real and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def optional_count(name: str, value: Any, minimum: int = 1) -> int | None:
    """Like :func:`count`, with None passing through (a default chosen later)."""
    if value is None:
        return None
    if not _is_count(value, minimum):
        raise ValueError(
            f"{name} must be {_kind(minimum)}, got {value!r} (or None for the default)"
        )
    return int(value)


def probability(name: str, value: Any) -> float:
    """``value`` as a float in [0, 1], or an error naming ``name`` and the value.

    Only real numbers: a string (``"0.5"``) or a boolean is refused, not converted."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number in [0, 1], got {value!r}")
    number = float(value)
    if not 0.0 <= number <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return number


def out_of_range(values: np.ndarray, high) -> np.ndarray:
    """Where int64 ``values`` fall outside ``[0, high)`` (``high`` broadcasts), in one
    comparison: a negative value viewed as unsigned is larger than any bound."""
    return values.view(np.uint64) >= np.asarray(high, dtype=np.uint64)


def any_out_of_range(values: np.ndarray, high) -> bool:
    """Whether any of :func:`out_of_range` holds (for the per-step checks of a rollout:
    ``count_nonzero`` is a few times faster than ``ndarray.any()`` on a short array,
    which goes through a Python wrapper; pass ``high`` as uint64 to skip its
    conversion)."""
    return bool(np.count_nonzero(out_of_range(values, high)))


def env_name(env: Any) -> str:
    """A Gymnasium env as a message names it: its id where it has a spec, else its class
    (never its repr, which is an object address)."""
    spec = getattr(env, "spec", None)
    if spec is not None:
        return repr(spec.id)
    return type(getattr(env, "unwrapped", env)).__name__


def iteration_schedule(name: str, values) -> tuple[int, ...]:
    """A schedule of iterations: non-negative integers, as a sorted tuple."""
    try:
        chosen = tuple(sorted({int(v) for v in values}))
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a list of iterations, got {values!r}") from None
    if not chosen or chosen[0] < 0 or any(float(v) != int(v) for v in values):
        raise ValueError(f"{name} must be non-negative whole iterations, got {values!r}")
    return chosen
