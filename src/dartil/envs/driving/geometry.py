"""Rotated rectangles: corners and exact overlap by the separating-axis theorem.

Every function broadcasts over leading batch dimensions, so the planner can test all its
candidate poses against all cars in one call.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rectangle_corners", "rectangles_overlap"]

# Corner offsets in the car's frame, in order around the rectangle (front-left first).
_UNIT_CORNERS = np.array([(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)])


def rectangle_corners(
    x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: float, width: float
) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of rectangles centred at (x, y), long axis along ``heading``."""
    x, y, heading = np.broadcast_arrays(
        np.asarray(x, float), np.asarray(y, float), np.asarray(heading, float)
    )
    local = _UNIT_CORNERS * (length, width)  # (4, 2)
    cos, sin = np.cos(heading)[..., None], np.sin(heading)[..., None]
    corner_x = x[..., None] + cos * local[:, 0] - sin * local[:, 1]
    corner_y = y[..., None] + sin * local[:, 0] + cos * local[:, 1]
    return np.stack([corner_x, corner_y], axis=-1)


def _edge_normals(corners: np.ndarray) -> np.ndarray:
    """The two edge normals ``(..., 2, 2)`` of rectangles (opposite edges are parallel)."""
    edges = corners[..., 1:3, :] - corners[..., 0:2, :]
    return np.stack([-edges[..., 1], edges[..., 0]], axis=-1)


def rectangles_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rectangles ``a`` and ``b`` (corners ``(..., 4, 2)``) intersect.

    Touching counts as overlap: two convex polygons are disjoint exactly when some edge
    normal strictly separates their projections (the separating-axis theorem).
    """
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    axes = np.concatenate([_edge_normals(a), _edge_normals(b)], axis=-2)  # (..., 4, 2)
    # Projections (..., 4 axes, 4 corners); written out, faster than einsum at this size.
    ax, ay = axes[..., :, 0, None], axes[..., :, 1, None]
    project_a = ax * a[..., None, :, 0] + ay * a[..., None, :, 1]
    project_b = ax * b[..., None, :, 0] + ay * b[..., None, :, 1]
    separated = (project_a.max(-1) < project_b.min(-1)) | (project_b.max(-1) < project_a.min(-1))
    return ~separated.any(axis=-1)
