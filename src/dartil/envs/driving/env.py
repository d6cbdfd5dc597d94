"""The paper's driving simulator as a Gymnasium environment (Sec. 6.2).

Five cars on a straight road, each a kinematic bicycle (:mod:`.dynamics`) stepped every
0.1 s. The agent steers the ego car with one of five angles, {-30, -15, 0, 15, 30}
degrees, at a constant 10 m/s; the other cars drive straight ahead at 5 m/s, so the
agent has to overtake them. Reward 1 per step survived; the episode terminates on a
crash (leaving the road, or touching another car, by exact rotated-rectangle overlap)
and is truncated after T = 100 steps. ``info["distance"]`` is the distance the ego car
has travelled, in metres.

Observations are 8-bit grayscale images centred on the ego car (300 x 300 and 10 pixels
per metre, a 30 m view, by default), or with ``observation="state"`` the low-dimensional
state: the ego car's (x, y, rho, v, a) followed by each other car's (x - x_ego, y, rho,
v, a), as float32.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dartil.envs.driving.dynamics import DT, DYNAMICS, V, X
from dartil.envs.driving.render import GRAY, RGB, Renderer
from dartil.envs.driving.scene import (
    CAR_WIDTH,
    ROAD_WIDTH,
    STEERING,
    STEERING_DEGREES,
    crashed,
    place_cars,
)
from dartil.validation import positive_int

__all__ = ["DrivingEnv"]

_MAX_HEADING = np.deg2rad(30.0)


class DrivingEnv(gym.Env):
    """The image-based driving simulator (see the module docs).

    Args:
        image_size: side of the square grayscale observation, pixels.
        pixels_per_meter: image scale.
        observation: ``"image"`` or ``"state"``.
        n_cars: other cars on the road.
        horizon: T.
        render_mode: ``"rgb_array"`` or None.
        road_width: metres (12: three 4 m lanes, six car widths). The authors' simulator's
            road was eight car widths wide (16 m here; README, "The authors' driving
            simulator against the text").
        dynamics: ``"bicycle"`` (the text) or ``"point"`` (the authors' point-mass car:
            the heading turns by half the steering angle a step, and the initial heading
            is one of -30, -15, 0, 15, 30 degrees; :mod:`dartil.envs.driving.dynamics`).
        steering_noise: the standard deviation, in degrees, of Gaussian noise added to
            the ego car's steering angle whenever it is not 0, from the env's own
            generator; the planner does not plan for it. The authors' simulator: 1.5
            degrees on the heading's turn, ``steering_noise=3.0`` with ``"point"``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        image_size: int = 300,
        pixels_per_meter: float = 10.0,
        observation: str = "image",
        n_cars: int = 5,
        horizon: int = 100,
        render_mode: str | None = None,
        road_width: float = ROAD_WIDTH,
        dynamics: str = "bicycle",
        steering_noise: float = 0.0,
    ) -> None:
        if observation not in ("image", "state"):
            raise ValueError(f"observation must be 'image' or 'state', got {observation!r}")
        if not isinstance(n_cars, int | np.integer) or not 0 <= n_cars <= 12:
            raise ValueError(f"n_cars must be an integer in [0, 12], got {n_cars!r}")
        positive_int("horizon", horizon)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if not (np.isfinite(road_width) and road_width >= 2 * CAR_WIDTH):
            raise ValueError(
                f"road_width must be at least two car widths ({2 * CAR_WIDTH} m), "
                f"got {road_width!r}"
            )
        self.road_width = float(road_width)
        if dynamics not in DYNAMICS:
            raise ValueError(f"dynamics must be one of {sorted(DYNAMICS)}, got {dynamics!r}")
        if not (np.isfinite(steering_noise) and steering_noise >= 0):
            raise ValueError(f"steering_noise must be >= 0 degrees, got {steering_noise!r}")
        self.dynamics, self.steering_noise = dynamics, float(steering_noise)
        self.renderer = Renderer(image_size, pixels_per_meter, self.road_width)
        self.observation_mode = observation
        self.n_cars = int(n_cars)
        self.horizon = int(horizon)
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(len(STEERING))
        if observation == "image":
            shape = (self.renderer.size, self.renderer.size)
            self.observation_space = spaces.Box(0, 255, shape, dtype=np.uint8)
        else:
            shape = (5 * (1 + self.n_cars),)
            # Generous finite bounds: an episode covers at most T x 1 m along the road.
            self.observation_space = spaces.Box(-1e4, 1e4, shape, dtype=np.float32)
        #: The true state of every car, ``(1 + n_cars, 5)``: the ego car first.
        self.cars = place_cars(
            np.random.default_rng(0), self.n_cars, 0.0, road_width=self.road_width
        )
        self.t = 0
        self.distance = 0.0

    @property
    def steering_degrees(self) -> tuple[float, ...]:
        return STEERING_DEGREES

    def _observation(self) -> np.ndarray:
        if self.observation_mode == "image":
            return self.renderer.draw(self.cars, GRAY)
        state = self.cars.copy()
        state[1:, X] -= state[0, X]
        return state.ravel().astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if self.dynamics == "point":  # the authors': one of five headings
            heading = float(np.deg2rad(self.np_random.choice([-30.0, -15.0, 0.0, 15.0, 30.0])))
        else:
            heading = self.np_random.uniform(-_MAX_HEADING, _MAX_HEADING)
        self.cars = place_cars(self.np_random, self.n_cars, heading, road_width=self.road_width)
        self.t = 0
        self.distance = 0.0
        return self._observation(), {"distance": 0.0}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {len(STEERING)}), got {action!r}")
        steering = np.zeros(len(self.cars))
        steering[0] = STEERING[int(action)]
        if self.steering_noise and steering[0] != 0:
            steering[0] += np.deg2rad(self.steering_noise) * self.np_random.standard_normal()
        self.cars = DYNAMICS[self.dynamics](self.cars, steering)
        self.distance += float(self.cars[0, V]) * DT
        self.t += 1
        crash, reason = crashed(self.cars, self.road_width)
        truncated = not crash and self.t >= self.horizon
        info = {"distance": self.distance, "crashed": crash, "crash": reason}
        return self._observation(), 0.0 if crash else 1.0, crash, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self.renderer.draw(self.cars, RGB)
        return None
