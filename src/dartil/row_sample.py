"""Small array helpers that modules of every layer use."""

from __future__ import annotations

import numpy as np

__all__ = ["spaced_rows"]


def spaced_rows(n: int, count: int) -> np.ndarray:
    """``count`` evenly spaced row indices of ``n`` rows (all of them where ``n`` is at
    most ``count``), first and last included: a sample of a dataset for a digest."""
    return np.unique(np.linspace(0, n - 1, num=min(n, count)).astype(np.int64))
