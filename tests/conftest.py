"""Shared fixtures: the H12 robot is loaded once per test session."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_avoid import Robot, load_h12


@pytest.fixture(scope="session")
def h12() -> Robot:
    return load_h12()


def random_state(robot: Robot, rng: np.random.Generator, joint_spread: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """A random (q, v): base anywhere with a random orientation, joints within their ranges."""
    model = robot.model
    q = robot.q_home.copy()
    q[0:3] = rng.uniform(-1.0, 1.0, 3) + np.array([0.0, 0.0, 1.0])
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    lo, hi = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    q[7:] = centre + joint_spread * half * rng.uniform(-1.0, 1.0, robot.nu)
    v = rng.normal(scale=1.0, size=robot.nv)
    return q, v
