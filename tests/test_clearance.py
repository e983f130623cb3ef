"""coal clearances: values against MuJoCo, Jacobians against finite differences, fixed rows."""

from __future__ import annotations

import mujoco
import numpy as np
from conftest import kinematics_at, manifold_fd, mujoco_at, random_state

from wbc_avoid.sensors import ClearanceModel


def obstacle_near(data, model, rng):
    """Obstacle 0.05-0.4 m off a random collision shape (separated from most shapes)."""
    k = int(rng.integers(len(model.names)))
    pin_placement = data.geom_data.oMg[k]
    direction = rng.normal(size=3)
    return pin_placement.translation + direction / np.linalg.norm(direction) * rng.uniform(0.25, 0.6)


def test_clearance_matches_mujoco_and_rows_are_fixed(h12):
    model = ClearanceModel(h12)
    data = model.create_data()
    assert model.names == tuple(o.name for o in h12.geom_model.geometryObjects)
    assert model.links[model.names.index("torso_box")] == "torso_link"
    mj = h12.mj_model
    obstacle = mj.geom("obstacle").id
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, _ = random_state(h12, rng)
        pin_data = kinematics_at(h12, q)
        model.calc(data, pin_data, np.zeros(3))
        p_obs = obstacle_near(data, model, rng)
        model.calc(data, pin_data, p_obs)
        d = mujoco_at(h12, q, p_obs)
        for k, name in enumerate(model.names):
            truth = mujoco.mj_geomDistance(mj, d, mj.geom(name).id, obstacle, 10.0, None)
            assert abs(data.clearance[k] - truth) < 1e-6, name
        # Witness points: on the obstacle surface, and n points from the link towards the obstacle.
        sep = data.clearance > 1e-3
        np.testing.assert_allclose(np.linalg.norm(data.p_obs[sep] - p_obs, axis=1), 0.15, atol=1e-6)
        np.testing.assert_allclose(np.einsum("ij,ij->i", data.normal[sep], p_obs - data.p_link[sep]) > 0, True)
        per_link = model.link_min(data)
        assert per_link["torso_link"] == min(data.clearance[model.names.index(n)] for n in ("torso_box", "head_sphere"))


def test_clearance_jacobians_against_finite_differences(h12):
    model = ClearanceModel(h12)
    data = model.create_data()
    rng = np.random.default_rng(8)
    for _ in range(4):
        q, _ = random_state(h12, rng)
        pin_data = kinematics_at(h12, q)
        model.calc(data, pin_data, np.zeros(3))
        p_obs = obstacle_near(data, model, rng)
        model.calc(data, pin_data, p_obs)
        model.calc_diff(data, pin_data, p_obs)
        sep = data.clearance > 1e-3  # the distance is smooth away from contact

        def clearance(qq, p=p_obs, sep=sep):
            d2 = model.create_data()
            model.calc(d2, kinematics_at(h12, qq), p)
            return d2.clearance[sep]

        fd_q = manifold_fd(h12, clearance, q)
        err = np.linalg.norm(data.d_q[sep] - fd_q) / np.linalg.norm(fd_q)
        assert err < 1e-5, err
        eps = 1e-6
        fd_obs = np.stack([(clearance(q, p_obs + eps * e) - clearance(q, p_obs - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(data.d_obs[sep], fd_obs, atol=1e-6)


def overlapping(data, k, depth):
    """Obstacle centre outside shape k, ``depth`` into its surface: clearance of row k = -depth.

    With the obstacle far off, shape k's witness point w and normal n; every point w + t n (t > 0)
    has w as its nearest point on the convex shape, so at t = radius - depth the sphere overlaps."""
    return data.p_link[k] + data.normal[k] * (0.15 - depth)


def test_clearance_jacobians_when_overlapping(h12):
    """The overlap branch (coal's normal, where a clearance cost is on): clearance, normal and both
    Jacobians against finite differences, on every kind of shape, centre outside the shape."""
    model = ClearanceModel(h12)
    data = model.create_data()
    rng = np.random.default_rng(12)
    kinds = {}
    for k, o in enumerate(h12.geom_model.geometryObjects):
        kinds.setdefault(type(o.geometry).__name__, []).append(k)
    assert set(kinds) == {"Box", "Capsule", "Sphere"}
    eps = 1e-6
    for kind, rows in sorted(kinds.items()):
        for _ in range(2):
            k = int(rng.choice(rows))
            q, _ = random_state(h12, rng)
            pin_data = kinematics_at(h12, q)
            model.calc(data, pin_data, np.zeros(3))  # the shapes' placements at q
            direction = rng.normal(size=3)
            model.calc(data, pin_data, data.geom_data.oMg[k].translation + 3.0 * direction / np.linalg.norm(direction))
            assert data.clearance[k] > 2.0
            depth = rng.uniform(0.02, 0.1)
            p_obs = overlapping(data, k, depth)
            model.calc(data, pin_data, p_obs)
            model.calc_diff(data, pin_data, p_obs)
            assert abs(data.clearance[k] + depth) < 1e-6, (kind, data.clearance[k], depth)
            # n points from the link towards the obstacle centre, and d clearance / d p_obs = n
            centre_dir = (p_obs - data.p_link[k]) / np.linalg.norm(p_obs - data.p_link[k])
            np.testing.assert_allclose(data.normal[k], centre_dir, atol=1e-6, err_msg=kind)

            def clearance(qq, p=p_obs, k=k):
                d2 = model.create_data()
                model.calc(d2, kinematics_at(h12, qq), p)
                return d2.clearance[k : k + 1]

            fd_q = manifold_fd(h12, clearance, q)[0]
            err = np.linalg.norm(data.d_q[k] - fd_q) / np.linalg.norm(fd_q)
            assert err < 1e-5, (kind, err)
            fd_obs = np.array([(clearance(q, p_obs + eps * e) - clearance(q, p_obs - eps * e))[0] / (2 * eps) for e in np.eye(3)])
            np.testing.assert_allclose(data.d_obs[k], fd_obs, atol=1e-6, err_msg=kind)


def test_clearance_along_a_trajectory_is_the_smallest_over_knots_and_shapes(h12):
    """``along`` gives the smallest clearance over every knot and shape, with its knot and shape,
    each knot against its own obstacle centre (checked against MuJoCo's distances), and refuses
    mismatched arrays."""
    import pytest

    from wbc_avoid import InvalidInputError

    model = ClearanceModel(h12)
    data, pin_data = model.create_data(), h12.model.createData()
    rng = np.random.default_rng(7)
    xs, centres = [], []
    for _ in range(4):
        q, v = random_state(h12, rng)
        xs.append(np.r_[q, v])
        centres.append(kinematics_at(h12, q).oMf[h12.frame_id("torso_link")].translation + rng.uniform(-0.5, 0.5, size=3))
    xs, centres = np.array(xs), np.array(centres)
    best, knot, shape = model.along(data, pin_data, xs, centres)
    mj = h12.mj_model
    truth = np.zeros((len(xs), len(model.names)))
    for k, (x, p) in enumerate(zip(xs, centres, strict=True)):
        d = mujoco_at(h12, x[: h12.nq], p)
        truth[k] = [mujoco.mj_geomDistance(mj, d, mj.geom(n).id, mj.geom("obstacle").id, 10.0, None) for n in model.names]
    k, i = np.unravel_index(np.argmin(truth), truth.shape)
    assert (knot, shape) == (k, model.names[i])
    assert best == pytest.approx(truth[k, i], abs=1e-6)
    with pytest.raises(InvalidInputError, match="obstacle centres"):
        model.along(data, pin_data, xs, centres[:3])


def test_predicted_clearance_finds_the_colliding_knot_and_shape(h12):
    model = ClearanceModel(h12)
    cdata, pdata = model.create_data(), h12.model.createData()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    xs = np.tile(x, (3, 1))
    far = np.array([10.0, 0.0, 1.0])
    pelvis = h12.q_home[:3].copy()  # the obstacle centre at the pelvis origin: a deep collision
    c, k, shape = model.along(cdata, pdata, xs, np.array([far, pelvis, far]))
    assert k == 1 and shape == "pelvis_box" and c < -0.1
    c_far, _, _ = model.along(cdata, pdata, xs, np.array([far, far, far]))
    assert c_far > 9.0
    # 0.5 m straight ahead of the pelvis at its height, the obstacle (radius 0.15 m) misses by more than 0.1 m
    ahead = pelvis + np.array([0.5, 0.0, 0.0])
    c_ahead, _, _ = model.along(cdata, pdata, xs[:1], ahead[None])
    assert 0.1 < c_ahead < 0.35
