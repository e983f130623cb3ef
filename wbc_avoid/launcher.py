"""Obstacle launcher of the paper's evaluation (Sec. IV-A).

A sphere (0.15 m radius, 0.1 kg) starts at a uniformly random point 2-3 m from
the robot's centre, above the floor, and flies on a ballistic arc that reaches a
uniformly drawn skin site (at the home posture) after ``t = distance / speed``
with the speed uniform in [4, 6] m/s (the reference launcher's rule; the launch
velocity's magnitude differs from ``speed`` by the gravity correction).
Trajectories are plain data, saved to and loaded from JSON with validation.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import InvalidInputError, finite_number
from .robot import Robot

__all__ = [
    "GRAVITY",
    "LauncherConfig",
    "Trajectory",
    "aimed_trajectory",
    "ballistic",
    "load_trajectories",
    "sample_trajectories",
    "save_trajectories",
]

GRAVITY = np.array([0.0, 0.0, -9.81])  # [m/s^2]


def ballistic(position: np.ndarray, velocity: np.ndarray, tau: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Free flight under gravity: position [m] and velocity [m/s] after tau [s] (scalar or (n, 1) array)."""
    p0, v0 = np.asarray(position, dtype=float), np.asarray(velocity, dtype=float)
    return p0 + v0 * tau + 0.5 * GRAVITY * tau * tau, v0 + GRAVITY * tau


@dataclass(frozen=True)
class LauncherConfig:
    """Launcher parameters: distances [m], speeds [m/s], obstacle radius [m], launch time [s]."""

    min_distance: float = 2.0
    max_distance: float = 3.0
    min_speed: float = 4.0
    max_speed: float = 6.0
    obstacle_radius: float = 0.15
    floor_margin: float = 0.05
    launch_time: float = 0.0


@dataclass(frozen=True)
class Trajectory:
    """One obstacle launch: initial position [m] and velocity [m/s] at ``launch_time`` [s], its target site."""

    index: int
    target_site: str
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    speed: float
    flight_time: float
    launch_time: float = 0.0

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Free-flight position and velocity at time t [s] (before any contact)."""
        return ballistic(self.position, self.velocity, t - self.launch_time)


def _robot_centre_and_sites(robot: Robot) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    centre = pin.centerOfMass(robot.model, data, robot.q_home)
    sites = {name: data.oMf[robot.frame_id(name)].translation.copy() for name in robot.cps_sites}
    return centre, sites


def sample_trajectories(robot: Robot, n: int, seed: int, config: LauncherConfig | None = None) -> list[Trajectory]:
    """n launches drawn with ``np.random.default_rng(seed)`` by the paper's protocol."""
    config = config or LauncherConfig()
    if n < 1:
        raise InvalidInputError(f"number of trajectories must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    centre, sites = _robot_centre_and_sites(robot)
    names = sorted(sites)
    out = []
    while len(out) < n:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        start = centre + rng.uniform(config.min_distance, config.max_distance) * direction
        if start[2] < config.obstacle_radius + config.floor_margin:
            continue  # below (or in) the floor: draw again
        target_name = names[int(rng.integers(len(names)))]
        speed = rng.uniform(config.min_speed, config.max_speed)
        out.append(aimed_trajectory(start, sites[target_name], speed, len(out), target_name, config.launch_time))
    return out


def aimed_trajectory(
    start: np.ndarray, target: np.ndarray, speed: float, index: int = 0, target_site: str = "", launch_time: float = 0.0
) -> Trajectory:
    """The ballistic launch from ``start`` [m] that reaches ``target`` [m] after ``distance / speed`` [s]
    of flight (``speed`` [m/s]); ``target_site`` names what it is aimed at."""
    start, target = np.asarray(start, dtype=float), np.asarray(target, dtype=float)
    delta = target - start
    flight = float(np.linalg.norm(delta) / speed)
    velocity = delta / flight - 0.5 * GRAVITY * flight
    return Trajectory(
        index=int(index),
        target_site=target_site,
        position=tuple(float(x) for x in start),
        velocity=tuple(float(x) for x in velocity),
        speed=float(speed),
        flight_time=flight,
        launch_time=float(launch_time),
    )


def save_trajectories(path: str | Path, trajectories: Sequence[Trajectory], meta: dict | None = None) -> None:
    """Write trajectories as JSON (stable formatting)."""
    doc = {"meta": meta or {}, "trajectories": [asdict(t) for t in trajectories]}
    Path(path).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


_FIELDS = {"index": int, "target_site": str, "position": list, "velocity": list, "speed": float, "flight_time": float, "launch_time": float}


def load_trajectories(path: str | Path, robot: Robot | None = None) -> list[Trajectory]:
    """Read and validate a trajectories JSON file; with ``robot``, target sites must exist on it."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"trajectories file not found: {path}")
    try:
        doc = json.loads(path.read_text())
        rows = doc["trajectories"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InvalidInputError(f"malformed trajectories file {path}: {exc}") from exc
    if not isinstance(rows, list) or not rows:
        raise InvalidInputError(f"malformed trajectories file {path}: 'trajectories' must be a non-empty list")
    out = []
    def bad(k: int, key: str, what: str, value) -> InvalidInputError:
        return InvalidInputError(f"malformed trajectories file {path}: entry {k} {key} must be {what}, got {value!r}")

    for k, row in enumerate(rows):
        if not isinstance(row, dict) or set(row) != set(_FIELDS):
            raise InvalidInputError(f"malformed trajectories file {path}: entry {k} must have exactly the fields {sorted(_FIELDS)}")
        if not isinstance(row["index"], int) or isinstance(row["index"], bool) or row["index"] < 0:
            raise bad(k, "index", "an integer >= 0", row["index"])
        if not isinstance(row["target_site"], str):
            raise bad(k, "target_site", "a site name", row["target_site"])
        for key in ("position", "velocity"):
            vec = row[key]
            if not (isinstance(vec, list) and len(vec) == 3 and all(finite_number(x) for x in vec)):
                raise bad(k, key, "3 finite numbers [m or m/s]", vec)
        for key in ("speed", "flight_time", "launch_time"):
            if not finite_number(row[key]) or row[key] < 0:
                raise bad(k, key, "a finite number >= 0", row[key])
        if robot is not None and row["target_site"] not in robot.cps_sites:
            raise InvalidInputError(f"trajectories file {path}: entry {k} targets unknown site {row['target_site']!r}")
        out.append(
            Trajectory(
                index=int(row["index"]),
                target_site=row["target_site"],
                position=tuple(float(x) for x in row["position"]),
                velocity=tuple(float(x) for x in row["velocity"]),
                speed=float(row["speed"]),
                flight_time=float(row["flight_time"]),
                launch_time=float(row["launch_time"]),
            )
        )
    if len({t.index for t in out}) != len(out):
        raise InvalidInputError(f"malformed trajectories file {path}: duplicate indices")
    return out
