"""AvoidMPC in closed loop with MuJoCo: standing, wide misses, determinism, bad input, no NaN."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from wbc_avoid import InvalidInputError
from wbc_avoid.evaluation import action_magnitude
from wbc_avoid.launcher import GRAVITY, Trajectory
from wbc_avoid.mpc import AvoidMPC, BallisticObstacle
from wbc_avoid.sim import EpisodeConfig, Observation, run_episode


@pytest.fixture(scope="module")
def mpc(h12):
    # A 0.3 s horizon keeps the closed-loop tests fast; benchmarks/run_mpc.py uses the paper's 1 s.
    return AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3)


def miss_trajectory(robot) -> Trajectory:
    """An obstacle that passes 1.5 m to the side of the torso."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    start = np.array([2.5, 0.0, 1.3])
    target = data.oMf[robot.frame_id("cps_torso_link_04")].translation + np.array([0.0, 1.5, 0.0])
    flight = float(np.linalg.norm(target - start) / 5.0)
    velocity = (target - start) / flight - 0.5 * GRAVITY * flight
    return Trajectory(0, "cps_torso_link_04", tuple(start), tuple(velocity), 5.0, flight)


def test_stands_without_obstacle(h12, mpc):
    record = run_episode(h12, mpc, None, EpisodeConfig(duration=3.0))
    assert record.success, record
    stats = record.controller_stats
    assert stats["replans"] >= 140 and stats["failures"] == 0


def test_wide_miss_needs_no_avoidance(h12, mpc):
    quiet = run_episode(h12, mpc, None, EpisodeConfig(duration=1.0))
    missed = run_episode(h12, mpc, miss_trajectory(h12), EpisodeConfig(duration=1.0))
    assert missed.success and missed.min_clearance > 0.5
    # Out of sensing range the avoidance terms are zero: the targets match the no-obstacle run.
    np.testing.assert_allclose(missed.targets, quiet.targets, atol=1e-9)
    magnitude = action_magnitude(missed.targets, h12.u_home)
    assert magnitude[10:].max() < 0.05


def test_deterministic(h12, mpc):
    """Same trajectory twice: the same record. Targets agree to round-off (numpy's SIMD reductions
    depend on buffer alignment, so the last bits may differ between runs in one process)."""
    a = run_episode(h12, mpc, miss_trajectory(h12), EpisodeConfig(duration=0.3))
    b = run_episode(h12, mpc, miss_trajectory(h12), EpisodeConfig(duration=0.3))
    assert (a.success, a.hit, a.fell, a.steps) == (b.success, b.hit, b.fell, b.steps)
    assert a.min_clearance == pytest.approx(b.min_clearance, abs=1e-9)
    np.testing.assert_allclose(a.targets, b.targets, atol=1e-9)


def test_ballistic_prediction():
    obs = Observation(0.0, np.zeros(28), np.zeros(27), np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 2.0]))
    p = BallisticObstacle().predict(obs, np.array([0.0, 0.5]))
    np.testing.assert_allclose(p[1], [1.5, 2.0, 3.0 + 1.0 - 0.5 * 9.81 * 0.25])


def test_bad_input(h12):
    with pytest.raises(InvalidInputError, match="sonar"):
        AvoidMPC(h12, sensors="sonar")
    with pytest.raises(InvalidInputError, match="sensing_range"):
        AvoidMPC(h12, sensing_range=-0.25)
    with pytest.raises(InvalidInputError, match="horizon"):
        AvoidMPC(h12, horizon=0.0)


def test_never_emits_nan(h12, mpc):
    """A state the solver cannot handle: the controller holds a finite plan and counts the failure."""
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(obs)
    u = mpc.act(obs)
    assert np.all(np.isfinite(u))
    bad = Observation(0.02, np.array(h12.q_home), np.full(h12.nv, 1e6), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    u = mpc.act(bad)
    assert np.all(np.isfinite(u))
