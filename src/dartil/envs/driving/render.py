"""Vectorised rendering of the road and the cars, centred on the ego car.

The scene is first drawn as a label image (off road, road, road edge, ego car, other
cars) and then coloured through a palette: 8-bit grayscale for the observations,
RGB for ``render_mode="rgb_array"``. The image axes are the world's (x to the right,
y up), so the road runs left to right; pixel centres are sampled, and with an even size
the ego car's centre falls between the four middle pixels.

The road depends only on the row, so it is one column broadcast across the image; each
car is rasterised inside its own bounding box only. A 300 x 300 frame costs a fraction
of a millisecond.
"""

from __future__ import annotations

import math

import numpy as np

from dartil.envs.driving.dynamics import RHO, X, Y
from dartil.envs.driving.scene import CAR_LENGTH, CAR_WIDTH, ROAD_WIDTH

__all__ = ["GRAY", "RGB", "Renderer"]

OFF_ROAD, ROAD, EDGE, EGO, OTHER, OTHER_ALT = range(6)
#: Grayscale value per label: the ego car white, as in the paper's Fig. 3.
GRAY = np.array([0, 96, 200, 255, 160, 128], dtype=np.uint8)
#: RGB per label: the other cars blue and green, as in the paper's Fig. 3.
RGB = np.array(
    [(20, 90, 30), (90, 90, 90), (235, 235, 235), (255, 255, 255), (40, 90, 220), (40, 180, 70)],
    dtype=np.uint8,
)
EDGE_WIDTH = 0.3  # metres of white line inside each road edge


class Renderer:
    """Draws label images of ``size x size`` pixels at ``pixels_per_meter``."""

    def __init__(
        self, size: int = 300, pixels_per_meter: float = 10.0, road_width: float = ROAD_WIDTH
    ) -> None:
        if not isinstance(size, int | np.integer) or size < 8:
            raise ValueError(f"image_size must be an integer >= 8, got {size!r}")
        if not pixels_per_meter > 0:
            raise ValueError(f"pixels_per_meter must be positive, got {pixels_per_meter!r}")
        self.size = int(size)
        self.pixels_per_meter = float(pixels_per_meter)
        self.road_width = float(road_width)
        offsets = (np.arange(self.size) - self.size / 2 + 0.5) / self.pixels_per_meter
        self._dx = offsets  # world x offset of each column's centre
        self._dy = -offsets  # world y offset of each row's centre (row 0 on top)

    def labels(self, cars: np.ndarray) -> np.ndarray:
        """The label image ``(size, size)`` uint8 of car states ``(1 + n, 5)`` (ego first)."""
        return self.draw(cars, np.arange(len(GRAY), dtype=np.uint8))

    def draw(self, cars: np.ndarray, palette: np.ndarray) -> np.ndarray:
        """The image of car states ``(1 + n, 5)`` (ego first), each label coloured by
        ``palette`` (:data:`GRAY` gives ``(size, size)``, :data:`RGB` ``(size, size, 3)``).
        """
        ego_x, ego_y = cars[0, X], cars[0, Y]
        distance = np.abs(ego_y + self._dy)
        half = self.road_width / 2
        row = np.where(
            distance <= half - EDGE_WIDTH, ROAD, np.where(distance <= half, EDGE, OFF_ROAD)
        )
        colours = palette[row]  # one colour per row: the road depends on y alone
        image = np.repeat(colours[:, None], self.size, axis=1)
        # The others first, so that the ego car is drawn on top.
        for index in [*range(1, len(cars)), 0]:
            label = EGO if index == 0 else (OTHER if index % 2 else OTHER_ALT)
            self._draw_car(image, cars[index], ego_x, ego_y, palette[label])
        return image

    def _draw_car(self, image: np.ndarray, car: np.ndarray, ego_x, ego_y, colour) -> None:
        ppm, centre = self.pixels_per_meter, self.size / 2 - 0.5
        cos, sin = math.cos(car[RHO]), math.sin(car[RHO])
        # Half extents of the rotated rectangle's axis-aligned bounding box, metres.
        reach_x = abs(cos) * CAR_LENGTH / 2 + abs(sin) * CAR_WIDTH / 2
        reach_y = abs(sin) * CAR_LENGTH / 2 + abs(cos) * CAR_WIDTH / 2
        column, row = (car[X] - ego_x) * ppm + centre, -(car[Y] - ego_y) * ppm + centre
        c0 = max(0, math.floor(column - reach_x * ppm))
        c1 = min(self.size, math.ceil(column + reach_x * ppm) + 1)
        r0 = max(0, math.floor(row - reach_y * ppm))
        r1 = min(self.size, math.ceil(row + reach_y * ppm) + 1)
        if c0 >= c1 or r0 >= r1:
            return  # entirely outside the view
        dx = (ego_x + self._dx[c0:c1])[None, :] - car[X]
        dy = (ego_y + self._dy[r0:r1])[:, None] - car[Y]
        along = dx * cos + dy * sin
        across = dy * cos - dx * sin
        inside = (np.abs(along) <= CAR_LENGTH / 2) & (np.abs(across) <= CAR_WIDTH / 2)
        image[r0:r1, c0:c1][inside] = colour
