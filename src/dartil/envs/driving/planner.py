"""The driving supervisor: a cost-based search planner with the simulator's own dynamics.

At every step it searches all ``5 ** depth`` sequences of steering actions, each action
held for ``hold`` simulator steps (a lookahead of ``depth * hold`` steps), predicting the
other cars with the same bicycle model, and takes the first action of the cheapest
sequence (receding horizon). The cost of a sequence is

    collision_cost * (S - s_crash)          crashing (off road or into a car), earlier is worse
  + centre_weight  * sum_s (y_s / (W/2))^2   distance from the road centre, while alive
  + heading_weight * sum_s rho_s^2           pointing along the road, while alive
  + steering_weight * sum_s |delta_s|        a gentle preference for going straight

``cost="authors"`` is the cost of the authors' planner (GitHub ``WesleyHsieh/gym-driving``,
``gym_driving/envs/agents/driving_agent.py`` at acfff33, lines 86-97): 1e10 for a crash,
else the forward progress along the road after the last step (their A*'s heuristic),
nothing for the road centre, the heading or the steering; :meth:`PlannerSupervisor.authors`
also searches as they did, one-step actions to depth 5 (line 15).

All sequences are evaluated at once: their trajectories relative to the car are computed
once per speed (a rotation by the current heading places them, exactly, since the Euler
bicycle step is rotation-equivariant), and the crash tests are vectorised over
(sequence, step, car). It is deterministic given the state: ties go to the first
sequence in lexicographic order of action indices.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from functools import lru_cache

import gymnasium as gym
import numpy as np

from dartil.envs.driving.dynamics import DT, RHO, A, V, X, Y, yaw
from dartil.envs.driving.geometry import rectangle_corners, rectangles_overlap
from dartil.envs.driving.scene import (
    CAR_LENGTH,
    CAR_WIDTH,
    ROAD_WIDTH,
    STEERING,
    car_corners,
    off_road,
)

__all__ = ["PlannerSupervisor"]

_REACH = float(np.hypot(CAR_LENGTH, CAR_WIDTH))  # centres further apart cannot touch


@lru_cache(maxsize=32)
def _relative_trajectories(depth: int, hold: int, speed: float, dynamics: str = "bicycle"):
    """Per sequence: first action, steering, and poses relative to a car at the origin.

    Also the poses that are distinct: sequences sharing their first k actions share
    their first k * hold poses, so of the N x S poses only ``representatives`` (flat
    indices) need crash tests; ``gather`` maps every (sequence, step) to its position
    among them.
    """
    n_actions = len(STEERING)
    sequences = np.array(list(itertools.product(range(n_actions), repeat=depth)))
    steering = STEERING[np.repeat(sequences, hold, axis=1)]  # (N, S)
    turn = yaw(dynamics, speed, steering)
    heading_after = np.cumsum(turn, axis=1)
    # The bicycle's Euler step moves along the old heading, the point mass the new one.
    moving = heading_after if dynamics == "point" else heading_after - turn
    x = np.cumsum(speed * DT * np.cos(moving), axis=1)
    y = np.cumsum(speed * DT * np.sin(moving), axis=1)
    n, steps = steering.shape
    # Sequence n's pose at step s equals that of the first sequence with its prefix.
    group = n_actions ** (depth - 1 - np.arange(steps) // hold)  # (S,)
    owner = np.arange(n)[:, None] // group[None, :] * group[None, :]  # (N, S)
    flat_owner = owner * steps + np.arange(steps)[None, :]
    representatives, gather = np.unique(flat_owner, return_inverse=True)
    return sequences[:, 0], steering, x, y, heading_after, representatives, gather.reshape(n, steps)


def _straight_ahead(cars: np.ndarray, steps: int) -> np.ndarray:
    """States ``(steps, C, 5)`` after 1..steps bicycle steps with zero steering.

    The closed form of the Euler recursion: the heading stays, the speed grows by a dt per
    step, so after s steps the car has moved dt (s v + a dt s (s - 1) / 2) along it.
    """
    s = np.arange(1, steps + 1, dtype=float)[:, None]
    v, a = cars[None, :, V], cars[None, :, A]
    travelled = DT * (s * v + a * DT * s * (s - 1) / 2)
    predicted = np.broadcast_to(cars, (steps, *cars.shape)).copy()
    predicted[..., X] += travelled * np.cos(cars[:, RHO])
    predicted[..., Y] += travelled * np.sin(cars[:, RHO])
    predicted[..., V] = v + a * DT * s
    return predicted


def _road(env: gym.Env) -> tuple[float, str]:
    """The env's road width and car model (the text's for an env without them)."""
    inner = env.unwrapped
    return float(getattr(inner, "road_width", ROAD_WIDTH)), getattr(inner, "dynamics", "bicycle")


class PlannerSupervisor:
    """Search-based supervisor for :class:`dartil.envs.driving.DrivingEnv` (Sec. 6.2).

    It reads the simulator's true car states (``env.unwrapped.cars``): privileged
    information the learner, which sees only images, does not have.

    Args:
        depth: actions per searched sequence.
        hold: simulator steps each action is held.
        collision_cost, centre_weight, heading_weight, steering_weight: the cost terms.
        cost: ``"paper"`` (the terms above: collision-free, near the road centre, as
            Sec. 6.2 says) or ``"authors"`` (their code's: a crash, else forward progress).
    """

    def __init__(
        self,
        depth: int = 3,
        hold: int = 5,
        collision_cost: float = 1000.0,
        centre_weight: float = 0.5,
        heading_weight: float = 2.0,
        steering_weight: float = 0.01,
        cost: str = "paper",
    ) -> None:
        if depth < 1 or hold < 1:
            raise ValueError(f"depth and hold must be positive, got {depth}, {hold}")
        if cost not in ("paper", "authors"):
            raise ValueError(f"cost must be 'paper' or 'authors', got {cost!r}")
        self.cost = cost
        self.depth, self.hold = int(depth), int(hold)
        self.collision_cost = collision_cost
        self.centre_weight = centre_weight
        self.heading_weight = heading_weight
        self.steering_weight = steering_weight

    def act(self, observations: np.ndarray, envs: Sequence[gym.Env]) -> np.ndarray:
        return np.array(
            [self.plan(env.unwrapped.cars, *_road(env)) for env in envs],
            dtype=np.int64,
        )

    def costs(
        self, cars: np.ndarray, road_width: float = ROAD_WIDTH, dynamics: str = "bicycle"
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(first action, crash step, cost) of every searched sequence from ``cars``.

        The crash step is the index of the first simulated step that ends in a crash
        (``depth * hold`` for none).
        """
        ego, others = cars[0], cars[1:]
        first, steering, rel_x, rel_y, rel_heading, representatives, gather = (
            _relative_trajectories(self.depth, self.hold, float(ego[V]), dynamics)
        )
        steps = steering.shape[1]
        cos, sin = np.cos(ego[RHO]), np.sin(ego[RHO])
        x = ego[X] + cos * rel_x - sin * rel_y
        y = ego[Y] + sin * rel_x + cos * rel_y
        heading = ego[RHO] + rel_heading
        # Crash tests on the distinct poses only.
        px, py = x.ravel()[representatives], y.ravel()[representatives]
        corners = rectangle_corners(px, py, heading.ravel()[representatives], CAR_LENGTH, CAR_WIDTH)
        bad = off_road(corners, road_width)
        if len(others):
            predicted = _straight_ahead(others, steps)  # (S, C, 5)
            step = representatives % steps
            distance = np.hypot(
                px[:, None] - predicted[step, :, X], py[:, None] - predicted[step, :, Y]
            )  # (U, C)
            # Closer than the inscribed discs' radii (W/2 each): certainly touching.
            bad |= (distance <= CAR_WIDTH).any(axis=1)
            unsure = (distance > CAR_WIDTH) & (distance <= _REACH)
            if unsure.any():
                u, c = np.nonzero(unsure)
                hits = rectangles_overlap(corners[u], car_corners(predicted[step[u], c]))
                bad[u[hits]] = True
        bad = bad[gather]  # (N, S)
        crash_step = np.where(bad.any(axis=1), bad.argmax(axis=1), steps)
        if self.cost == "authors":  # a crash, else the progress along the road
            last = np.minimum(crash_step, steps - 1)
            progress = x[np.arange(len(x)), last] - ego[X]
            return first, crash_step, 1e10 * (crash_step < steps) - progress
        alive = np.arange(steps)[None, :] < crash_step[:, None]
        cost = (
            self.collision_cost * (steps - crash_step)
            + self.centre_weight * np.sum(alive * (y / (road_width / 2)) ** 2, axis=1)
            + self.heading_weight * np.sum(alive * heading**2, axis=1)
            + self.steering_weight * np.abs(steering).sum(axis=1)
        )
        return first, crash_step, cost

    @classmethod
    def authors(cls) -> PlannerSupervisor:
        """The authors' planner: their cost, one-step actions searched to depth 5."""
        return cls(depth=5, hold=1, cost="authors")

    def plan(self, cars: np.ndarray, road_width: float = ROAD_WIDTH, dynamics="bicycle") -> int:
        """The action to take now: the first of the cheapest sequence."""
        first, _, cost = self.costs(np.asarray(cars, dtype=float), road_width, dynamics)
        return int(first[np.argmin(cost)])

    def __repr__(self) -> str:
        cost = "" if self.cost == "paper" else f", cost={self.cost!r}"
        return f"PlannerSupervisor(depth={self.depth}, hold={self.hold}{cost})"
