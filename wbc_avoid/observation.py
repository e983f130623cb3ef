"""What a controller observes and how the obstacle is predicted from it.

An :class:`Observation` is the robot's state at one control tick (time [s]; ``q``, ``v`` in
Pinocchio's conventions: base position [m], base quaternion (x, y, z, w), joint angles [rad];
base twist in the base frame [m/s, rad/s], joint velocities [rad/s]) with the obstacle centre's
position [m] and velocity [m/s] in the world frame. An :class:`ObstacleModel` predicts the
obstacle centre [m] at times [s] after an observation; :class:`BallisticObstacle` is free flight
under gravity (9.81 m/s^2, no bounce).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .errors import InvalidInputError, finite_number
from .launcher import ballistic

__all__ = ["BallisticObstacle", "Observation", "ObstacleModel"]


@dataclass
class Observation:
    """What a controller sees at one control tick (Pinocchio conventions for q, v).

    Attributes:
        time: [s] since the episode's start.
        q: configuration (nq,): base position [m], base quaternion (x, y, z, w), joint angles [rad].
        v: velocity (nv,): base twist in the base frame [m/s, rad/s], joint velocities [rad/s].
        obstacle_position: obstacle centre (3,) [m], world frame.
        obstacle_velocity: (3,) [m/s], world frame. Taken as given however fast: an obstacle at
            1e6 m/s is predicted (ballistically) to be far from the robot at every knot after
            the first, so the avoidance terms see it at the first knot at most.

    Construction refuses a non-finite or non-numeric time and arrays that are not 1-D (q, v) or
    3-vectors (the obstacle), or that hold a non-finite value, naming the field and the value. The
    controller checks what depends on its robot (sizes, a unit base quaternion).
    """

    time: float
    q: np.ndarray
    v: np.ndarray
    obstacle_position: np.ndarray
    obstacle_velocity: np.ndarray

    def __post_init__(self) -> None:
        if not finite_number(self.time):
            raise InvalidInputError(f"Observation.time must be a finite number in s, got {self.time!r}")
        object.__setattr__(self, "time", float(self.time))  # a numpy or exact number, stored as a float
        for name, size in (("q", None), ("v", None), ("obstacle_position", 3), ("obstacle_velocity", 3)):
            value = getattr(self, name)
            arr = np.asarray(value)
            if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number) or arr.ndim != 1 or (size is not None and arr.shape != (size,)):
                shape = f"shape ({size},)" if size else "a 1-D array"
                raise InvalidInputError(f"Observation.{name} must be {shape} of numbers, got {value!r}")
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise InvalidInputError(f"Observation.{name}[{bad[0]}] must be finite, got {arr[bad[0]]!r}")



class ObstacleModel(Protocol):
    """Predicts the obstacle centre [m] at given times [s] after the observation."""

    def predict(self, observation: Observation, times: np.ndarray) -> np.ndarray: ...


class BallisticObstacle:
    """Free flight under gravity from the observed position and velocity (no bounce)."""

    def predict(self, observation: Observation, times: np.ndarray) -> np.ndarray:
        return ballistic(observation.obstacle_position, observation.obstacle_velocity, np.asarray(times, dtype=float)[:, None])[0]
