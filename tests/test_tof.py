"""ToF prediction: zone geometry, output rule, Jacobians against finite differences, MuJoCo ray casts."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import kinematics_at, manifold_fd, mujoco_at, random_state

from wbc_avoid.sensors import ToFConfig, ToFModel, tof_depths_mujoco, vl53l5cx_output, zone_directions


def test_zone_directions_span_the_field_of_view():
    rays = zone_directions(8, np.deg2rad(45.0))
    assert rays.shape == (64, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    half_angle_x = np.arctan2(rays[:, 0], rays[:, 2])
    # Outermost zone centres sit 7/8 of the half field of view off-axis (in tan space).
    assert np.tan(half_angle_x).max() == pytest.approx(np.tan(np.deg2rad(22.5)) * 7 / 8)
    assert np.all(rays[:, 2] > np.cos(np.deg2rad(22.5 * np.sqrt(2))))  # corners are the widest


def test_output_rule():
    d = np.array([0.01, 0.05, 0.5, 3.9, 4.5, np.inf])
    np.testing.assert_array_equal(vl53l5cx_output(d), [0.0, 0.05, 0.5, 3.9, 0.0, 0.0])
    rng = np.random.default_rng(0)
    noisy = vl53l5cx_output(np.repeat(d[None], 2000, axis=0), rng)
    assert np.all(noisy[:, [0, 4, 5]] == 0)
    assert np.abs(noisy[:, 1] - 0.05).max() <= 0.015 and np.abs(noisy[:, 1] - 0.05).max() > 0.012
    assert np.abs(noisy[:, 2] - 0.5).max() <= 0.025 and np.abs(noisy[:, 2] - 0.5).max() > 0.02
    np.testing.assert_array_equal(vl53l5cx_output(d, np.random.default_rng(3)), vl53l5cx_output(d, np.random.default_rng(3)))


def in_view(robot, data, model, rng, k=None):
    """An obstacle centre 0.4-1.5 m ahead of a random ToF site, roughly on its axis."""
    k = rng.integers(model.n) if k is None else k
    frame = data.oMf[int(model.frame_ids[k])]
    off = frame.rotation @ np.r_[rng.uniform(-0.15, 0.15, 2), 0.0]
    return frame.translation + frame.rotation[:, 2] * rng.uniform(0.4, 1.5) + off


def test_depth_jacobians_against_finite_differences(h12):
    tof = ToFModel(h12)
    data = tof.create_data()
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(3):
        q, _ = random_state(h12, rng)
        pin_data = kinematics_at(h12, q)
        p_obs = in_view(h12, pin_data, tof, rng)
        tof.calc(data, pin_data, p_obs)
        tof.calc_diff(data, pin_data, p_obs)
        hit = data.hit.copy()
        assert hit.sum() >= 5

        def depth(qq, p=p_obs, hit=hit):
            d2 = tof.create_data()
            tof.calc(d2, kinematics_at(h12, qq), p)
            assert np.array_equal(d2.hit, hit)  # no zone switches inside the FD step
            return d2.depth[hit]

        fd_q = manifold_fd(h12, depth, q, eps=1e-7)
        assert np.linalg.norm(data.depth_q[hit] - fd_q) / np.linalg.norm(fd_q) < 1e-5
        eps = 1e-7
        fd_obs = np.stack([(depth(q, p_obs + eps * e) - depth(q, p_obs - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1)
        assert np.linalg.norm(data.depth_obs[hit] - fd_obs) / np.linalg.norm(fd_obs) < 1e-5
        assert np.all(data.depth_q[~hit] == 0)
        checked += hit.sum()
    assert checked > 20


def test_prediction_matches_mujoco_ray_casts(h12):
    tof = ToFModel(h12)
    data = tof.create_data()
    obstacle = h12.mj_model.geom("obstacle").id
    rng = np.random.default_rng(9)
    hits = 0
    for _ in range(6):
        q, _ = random_state(h12, rng)
        pin_data = kinematics_at(h12, q)
        p_obs = in_view(h12, pin_data, tof, rng)
        tof.calc(data, pin_data, p_obs)
        truth = tof_depths_mujoco(h12, mujoco_at(h12, q, p_obs), obstacle)
        np.testing.assert_array_equal(np.isfinite(truth), data.hit)
        np.testing.assert_allclose(data.depth[data.hit], truth[data.hit], atol=1e-6)
        hits += data.hit.sum()
    assert hits > 50


def test_full_scene_rays_see_other_surfaces(h12):
    """Without obstacle_only, downward-looking zones see the floor or the robot."""
    d = mujoco_at(h12, h12.q_home, np.array([5.0, 5.0, 0.15]))
    obstacle = h12.mj_model.geom("obstacle").id
    only = tof_depths_mujoco(h12, d, obstacle, ToFConfig(), obstacle_only=True)
    everything = tof_depths_mujoco(h12, d, obstacle, ToFConfig(), obstacle_only=False)
    assert not np.isfinite(only).any()
    assert np.isfinite(everything).sum() > 100
