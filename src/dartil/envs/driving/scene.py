"""The road, the cars on it, and what counts as a crash (Sec. 6.2).

The road is straight along +x, ``ROAD_WIDTH`` wide, centred on y = 0. The ego car starts
at the origin at ``EGO_SPEED`` with heading uniform in [-30, 30] degrees; ``n_cars``
other cars are placed uniformly at random on the road ahead (x in ``PLACEMENT_X``, y so
the whole car is on the road), heading forward (rho = 0) at half the ego car's speed,
never overlapping each other or the ego car (rejection sampling, with a margin). A crash
is any part of the ego car off the road, or the ego car touching another car.
"""

from __future__ import annotations

import numpy as np

from dartil.envs.driving.dynamics import RHO, X, Y
from dartil.envs.driving.geometry import rectangle_corners, rectangles_overlap

__all__ = [
    "CAR_LENGTH",
    "CAR_WIDTH",
    "EGO_SPEED",
    "PLACEMENT_X",
    "ROAD_WIDTH",
    "STEERING",
    "STEERING_DEGREES",
    "car_corners",
    "crashed",
    "off_road",
    "place_cars",
]

ROAD_WIDTH = 12.0  # metres: three 4 m lanes
CAR_LENGTH = 4.0
CAR_WIDTH = 2.0
EGO_SPEED = 10.0  # m/s, 1 m per step; the other cars drive at half of it
PLACEMENT_X = (10.0, 60.0)  # where the other cars start, metres ahead of the ego car
_MARGIN = 1.0  # free space around every car at the start
#: The steering angles of the five actions, degrees (the paper's set, not +-15 only).
STEERING_DEGREES = (-30.0, -15.0, 0.0, 15.0, 30.0)
STEERING = np.deg2rad(STEERING_DEGREES)


def car_corners(cars: np.ndarray, length: float = CAR_LENGTH, width: float = CAR_WIDTH):
    """Corners ``(..., 4, 2)`` of car states ``(..., 5)``."""
    return rectangle_corners(cars[..., X], cars[..., Y], cars[..., RHO], length, width)


def off_road(corners: np.ndarray, road_width: float = ROAD_WIDTH) -> np.ndarray:
    """Whether any corner of each rectangle ``(..., 4, 2)`` is beyond the road's edges."""
    return np.any(np.abs(corners[..., 1]) > road_width / 2, axis=-1)


def crashed(cars: np.ndarray, road_width: float = ROAD_WIDTH) -> tuple[bool, str | None]:
    """Whether the ego car (row 0 of ``cars``) has crashed, and how."""
    ego = car_corners(cars[0])
    if off_road(ego, road_width):
        return True, "off road"
    # Only cars whose centres are within a car's diagonal can touch the ego car.
    near = cars[1:][np.hypot(*(cars[1:, :2] - cars[0, :2]).T) <= np.hypot(CAR_LENGTH, CAR_WIDTH)]
    if len(near) and rectangles_overlap(ego, car_corners(near)).any():
        return True, "collision"
    return False, None


def place_cars(
    rng: np.random.Generator,
    n_cars: int,
    ego_heading: float,
    max_tries: int = 10_000,
    road_width: float = ROAD_WIDTH,
) -> np.ndarray:
    """The initial states ``(1 + n_cars, 5)``: the ego car first, then the others."""
    ego = np.array([0.0, 0.0, ego_heading, EGO_SPEED, 0.0])
    cars = [ego]
    padded = (CAR_LENGTH + 2 * _MARGIN, CAR_WIDTH + 2 * _MARGIN)
    lateral = road_width / 2 - CAR_WIDTH / 2
    for _ in range(max_tries):
        if len(cars) == n_cars + 1:
            return np.stack(cars)
        candidate = np.array(
            [rng.uniform(*PLACEMENT_X), rng.uniform(-lateral, lateral), 0.0, EGO_SPEED / 2, 0.0]
        )
        placed = np.stack(cars)
        clash = rectangles_overlap(car_corners(candidate, *padded), car_corners(placed, *padded))
        if not clash.any():
            cars.append(candidate)
    raise RuntimeError(f"could not place {n_cars} cars without overlap in {max_tries} tries")
