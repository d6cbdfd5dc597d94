"""The kinematic bicycle model of every car, with a fixed time step.

State per car: ``x``, ``y`` (m, centre of the car), heading ``rho`` (rad, 0 = along the
road), velocity ``v`` (m/s) and acceleration ``a`` (m/s^2). With steering angle
``delta``, wheelbase ``L`` and time step ``dt`` (forward Euler, the heading updated last):

    x'   = x + v cos(rho) dt
    y'   = y + v sin(rho) dt
    rho' = rho + (v / L) tan(delta) dt
    v'   = v + a dt
    a'   = a

``point_step`` is the authors' simulator's point-mass car instead (GitHub
``WesleyHsieh/gym-driving``, ``car.py`` at e39f824, lines 41-45 and 65-67): the heading
turns by half the steering angle each step (their {-15, -7.5, 0, 7.5, 15} degrees for
the five actions) and the car then moves along the new heading.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DT", "DYNAMICS", "WHEELBASE", "bicycle_step", "point_step", "yaw"]

#: The time step, seconds: 10 simulator steps per second.
DT = 0.1
#: Distance between the axles, metres.
WHEELBASE = 2.5

# Columns of a car-state array.
X, Y, RHO, V, A = range(5)


def bicycle_step(
    state: np.ndarray, steering: np.ndarray | float, dt: float = DT, wheelbase: float = WHEELBASE
) -> np.ndarray:
    """One Euler step of the bicycle model for states ``(..., 5)`` and steering (rad)."""
    state = np.asarray(state, dtype=float)
    x, y, rho, v, a = (state[..., i] for i in range(5))
    return np.stack(
        [
            x + v * np.cos(rho) * dt,
            y + v * np.sin(rho) * dt,
            rho + v / wheelbase * np.tan(steering) * dt,
            v + a * dt,
            a,
        ],
        axis=-1,
    )


def point_step(state: np.ndarray, steering: np.ndarray | float, dt: float = DT) -> np.ndarray:
    """One step of the authors' point-mass car: turn by ``steering / 2``, then move."""
    state = np.asarray(state, dtype=float)
    x, y, rho, v, a = (state[..., i] for i in range(5))
    turned = rho + np.asarray(steering) / 2
    return np.stack(
        [x + v * np.cos(turned) * dt, y + v * np.sin(turned) * dt, turned, v + a * dt, a],
        axis=-1,
    )


#: The car models by name: ``DrivingEnv(dynamics=...)``.
DYNAMICS = {"bicycle": bicycle_step, "point": point_step}


def yaw(dynamics: str, speed: float, steering: np.ndarray) -> np.ndarray:
    """The heading change of one step at ``speed`` with ``steering`` (rad)."""
    if dynamics == "point":
        return np.asarray(steering) / 2
    return speed / WHEELBASE * np.tan(steering) * DT
