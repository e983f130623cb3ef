"""Pinocchio and MuJoCo read the same H12: kinematics, inertia and bias forces agree."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from conftest import random_state

N_STATES = 20
RTOL = 1e-8


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), 1e-12))


@pytest.fixture(scope="module")
def states(h12):
    rng = np.random.default_rng(20261213)
    return [random_state(h12, rng) for _ in range(N_STATES)]


def mj_at(h12, q, v):
    d = mujoco.MjData(h12.mj_model)
    d.qpos[:] = h12.q_to_mujoco(q)
    d.qvel[:] = h12.v_to_mujoco(q, v)
    mujoco.mj_forward(h12.mj_model, d)
    return d


def test_total_mass(h12):
    mj_mass = h12.mj_model.body_subtreemass[h12.mj_root_body]
    assert h12.total_mass == pytest.approx(mj_mass, rel=RTOL)
    assert h12.total_mass == pytest.approx(66.984, abs=1e-9)  # Unitree's link masses, wrists lumped


def test_converters_round_trip(h12, states):
    for q, v in states:
        qpos = h12.q_to_mujoco(q)
        np.testing.assert_allclose(h12.q_from_mujoco(qpos), q, atol=1e-15)
        np.testing.assert_allclose(h12.v_from_mujoco(qpos, h12.v_to_mujoco(q, v)), v, atol=1e-14)


def test_sites_and_bodies_agree(h12, states):
    model, data = h12.model, h12.model.createData()
    mj = h12.mj_model
    sites = [mj.site(i).name for i in range(mj.nsite)]
    bodies = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
    assert len(sites) == 63 + 58 + 2
    for q, v in states:
        d = mj_at(h12, q, v)
        pin.framesForwardKinematics(model, data, q)
        for name in sites:
            oMf = data.oMf[model.getFrameId(name)]
            assert rel_err(oMf.translation, d.site(name).xpos) < RTOL, name
            np.testing.assert_allclose(oMf.rotation, d.site(name).xmat.reshape(3, 3), atol=1e-12, err_msg=name)
        for name in bodies:
            oMf = data.oMf[model.getFrameId(name)]
            assert rel_err(oMf.translation, d.body(name).xpos) < RTOL, name
            np.testing.assert_allclose(oMf.rotation, d.body(name).xmat.reshape(3, 3), atol=1e-12, err_msg=name)


def test_center_of_mass_agrees(h12, states):
    data = h12.model.createData()
    for q, v in states:
        d = mj_at(h12, q, v)
        com = pin.centerOfMass(h12.model, data, q)
        assert rel_err(com, d.subtree_com[h12.mj_root_body]) < RTOL


def test_mass_matrix_agrees_with_armature(h12, states):
    data = h12.model.createData()
    dofs = h12.mj_robot_dofs
    assert np.count_nonzero(h12.model.armature) == h12.nu  # armature on every actuated joint
    for q, v in states:
        d = mj_at(h12, q, v)
        full = np.zeros((h12.mj_model.nv, h12.mj_model.nv))
        mujoco.mj_fullM(h12.mj_model, d, full)
        m_mj = full[np.ix_(dofs, dofs)]
        t = h12.mj_velocity_map(q)  # qvel_robot = T v
        m_pin = pin.crba(h12.model, data, q)
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        assert rel_err(m_pin, t.T @ m_mj @ t) < RTOL


def test_bias_forces_agree(h12, states):
    """Coriolis + gravity. With qvel = T v: b_pin = T^T (b_mj + M_mj Tdot v), Tdot v = (R (w x v_lin), 0)."""
    data = h12.model.createData()
    dofs = h12.mj_robot_dofs
    for q, v in states:
        d = mj_at(h12, q, v)
        full = np.zeros((h12.mj_model.nv, h12.mj_model.nv))
        mujoco.mj_fullM(h12.mj_model, d, full)
        m_mj = full[np.ix_(dofs, dofs)]
        t = h12.mj_velocity_map(q)
        tdot_v = np.zeros(h12.nv)
        tdot_v[0:3] = t[0:3, 0:3] @ np.cross(v[3:6], v[0:3])
        b_mj = d.qfrc_bias[dofs]
        b_pin = pin.rnea(h12.model, data, q, v, np.zeros(h12.nv))
        assert rel_err(b_pin, t.T @ (b_mj + m_mj @ tdot_v)) < RTOL
