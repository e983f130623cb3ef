"""Closed-loop episodes: success, hit and fall detection, determinism, bad controllers."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from wbc_avoid import InvalidInputError
from wbc_avoid.launcher import Trajectory, aimed_trajectory
from wbc_avoid.sim import EpisodeConfig, HoldHome, run_episode


def aimed_at(robot, site: str, start: np.ndarray, speed: float = 5.0, miss: np.ndarray | None = None) -> Trajectory:
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    target = data.oMf[robot.frame_id(site)].translation + (0 if miss is None else miss)
    return aimed_trajectory(start, target, speed, target_site=site)


def test_no_obstacle_hold_home_stands(h12):
    record = run_episode(h12, HoldHome(h12), None, EpisodeConfig(duration=1.0))
    assert record.success and not record.hit and not record.fell
    assert record.steps == 500 and record.targets.shape == (500, 21)


def test_obstacle_at_torso_hits_and_names_the_link(h12):
    trajectory = aimed_at(h12, "cps_torso_link_04", np.array([2.5, 0.0, 1.3]))
    record = run_episode(h12, HoldHome(h12), trajectory)
    assert record.hit and not record.success
    assert record.hit_link == "torso_link"
    assert record.hit_geom == "torso_box"  # the front of the torso box, not the link's head sphere
    assert record.hit_time == pytest.approx(trajectory.flight_time, abs=0.08)
    assert record.min_clearance <= 0.0
    assert record.survival_time == record.hit_time


def test_wide_miss_succeeds(h12):
    trajectory = aimed_at(h12, "cps_torso_link_04", np.array([2.5, 0.0, 1.3]), miss=np.array([0.0, 1.5, 0.0]))
    record = run_episode(h12, HoldHome(h12), trajectory, EpisodeConfig(duration=1.5))
    assert record.success and record.min_clearance > 0.5


def test_pushed_over_robot_falls(h12):
    class Slump:
        def reset(self, observation):
            pass

        def act(self, observation):
            u = np.array(h12.u_home)
            u[[h12.joint_names.index(j) for j in ("left_knee_joint", "right_knee_joint")]] = 2.0
            return u

    record = run_episode(h12, Slump(), None, EpisodeConfig(duration=3.0))
    assert record.fell and not record.success and record.fell_time < 3.0


def test_deterministic(h12):
    trajectory = aimed_at(h12, "cps_left_elbow_link_03", np.array([0.5, 2.5, 1.5]))
    a = run_episode(h12, HoldHome(h12), trajectory)
    b = run_episode(h12, HoldHome(h12), trajectory)
    assert (a.hit_time, a.hit_link, a.min_clearance) == (b.hit_time, b.hit_link, b.min_clearance)
    np.testing.assert_array_equal(a.targets, b.targets)


def test_nan_targets_are_refused(h12):
    class Broken:
        def reset(self, observation):
            pass

        def act(self, observation):
            return np.full(21, np.nan)

    with pytest.raises(InvalidInputError, match="invalid targets"):
        run_episode(h12, Broken(), None, EpisodeConfig(duration=0.1))
    with pytest.raises(InvalidInputError, match="duration"):
        EpisodeConfig(duration=-1.0)
