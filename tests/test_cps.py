"""CPS prediction: distances and readings, Jacobians against finite differences, MuJoCo ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import kinematics_at, manifold_fd, mujoco_at, random_state

from wbc_avoid import InvalidInputError
from wbc_avoid.sensors import CPSConfig, CPSModel, cps_distances_mujoco


def near_site(robot, data, rng, site_ids, spread=0.3):
    """An obstacle centre 0.15-0.45 m off a random site (in range of some sensors)."""
    k = rng.integers(len(site_ids))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return data.oMf[int(site_ids[k])].translation + (0.15 + spread * rng.uniform()) * direction


def test_readings_follow_the_paper(h12):
    cps = CPSModel(h12, CPSConfig(sensing_range=0.25))
    data = cps.create_data()
    pin_data = kinematics_at(h12, h12.q_home)
    site = pin_data.oMf[int(cps.frame_ids[0])]
    p_obs = site.translation + site.rotation[:, 2] * (0.15 + 0.1)  # 0.1 m in front of site 0
    cps.calc(data, pin_data, p_obs)
    assert data.d[0] == pytest.approx(0.1, abs=1e-12)
    assert data.c[0] == pytest.approx(1 - 0.1 / 0.25)
    assert data.z[0] == pytest.approx(1 / 0.1)
    far = ~data.in_range
    assert far.any() and np.all(data.z[far] == 0) and np.all(data.c[far] == 0)


def test_coupling_and_alpha(h12):
    n = len(h12.cps_sites)
    rng = np.random.default_rng(1)
    coupling = rng.uniform(0, 0.1, (n, n))
    alpha = rng.uniform(0.5, 2.0, n)
    cps = CPSModel(h12, CPSConfig(sensing_range=4.0, alpha=alpha, coupling=coupling))
    data = cps.create_data()
    cps.calc(data, kinematics_at(h12, h12.q_home), np.array([0.6, 0.0, 1.2]))
    expected = alpha / data.d + coupling.sum(1) - np.diag(coupling)
    np.testing.assert_allclose(data.z[data.in_range], expected[data.in_range])
    with pytest.raises(InvalidInputError, match="coupling"):
        CPSModel(h12, CPSConfig(coupling=np.zeros((3, 3))))
    with pytest.raises(InvalidInputError, match="sensing_range"):
        CPSConfig(sensing_range=-0.1)


def test_distance_jacobians_against_finite_differences(h12):
    cps = CPSModel(h12)
    data = cps.create_data()
    rng = np.random.default_rng(11)
    for _ in range(4):
        q, _ = random_state(h12, rng)
        pin_data = kinematics_at(h12, q)
        p_obs = near_site(h12, pin_data, rng, cps.frame_ids)
        cps.calc(data, pin_data, p_obs)
        cps.calc_diff(data, pin_data, p_obs)

        def dist(qq, p=p_obs):
            d2 = cps.create_data()
            cps.calc(d2, kinematics_at(h12, qq), p)
            return d2.d.copy()

        fd_q = manifold_fd(h12, dist, q)
        assert np.linalg.norm(data.d_q - fd_q) / np.linalg.norm(fd_q) < 1e-6
        eps = 1e-6
        fd_obs = np.stack([(dist(q, p_obs + eps * e) - dist(q, p_obs - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(data.d_obs, fd_obs, atol=1e-8)
        # Reading derivatives: z and c against finite differences in d.
        dz, dc = cps.reading_derivatives(data)
        inside = data.in_range & (data.d > 0.02)
        assert inside.any()
        h = 1e-7
        np.testing.assert_allclose(dz[inside], (1 / (data.d[inside] + h) - 1 / (data.d[inside] - h)) / (2 * h), rtol=1e-5)
        np.testing.assert_allclose(dc[inside], -1 / cps.config.sensing_range)


def test_prediction_matches_mujoco(h12):
    cps = CPSModel(h12)
    data = cps.create_data()
    obstacle = h12.mj_model.geom("obstacle").id
    rng = np.random.default_rng(5)
    for _ in range(10):
        q, _ = random_state(h12, rng)
        pin_data = kinematics_at(h12, q)
        p_obs = near_site(h12, pin_data, rng, cps.frame_ids)
        cps.calc(data, pin_data, p_obs)
        truth = cps_distances_mujoco(h12, mujoco_at(h12, q, p_obs), obstacle)
        np.testing.assert_allclose(data.d, truth, atol=1e-6)
