"""Contact dynamics and actuation: analytical derivatives against central differences on the manifold."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_state

from wbc_avoid.dynamics import ContactDynamics, PDActuation, TorqueActuation
from wbc_avoid.errors import InvalidInputError, UnknownNameError

EPS = 1e-6
TOL = 1e-5


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1.0))


def fd_contact(dyn: ContactDynamics, data, q, v, tau):
    """Central differences of (a, lambda) w.r.t. q (tangent, via pin.integrate), v and tau."""
    nv, nc = dyn.nv, dyn.nc

    def f(qq, vv, tt):
        dyn.calc(data, qq, vv, tt)
        return data.a.copy(), data.lam.copy()

    out = {k: np.zeros((nv if k[0] == "a" else nc, nv)) for k in ("aq", "av", "at", "lq", "lv", "lt")}
    for i in range(nv):
        e = np.zeros(nv)
        e[i] = EPS
        for key, plus, minus in (
            ("q", (pin.integrate(dyn.model, q, e), v, tau), (pin.integrate(dyn.model, q, -e), v, tau)),
            ("v", (q, v + e, tau), (q, v - e, tau)),
            ("t", (q, v, tau + e), (q, v, tau - e)),
        ):
            ap, lp = f(*plus)
            am, lm = f(*minus)
            out["a" + key][:, i] = (ap - am) / (2 * EPS)
            out["l" + key][:, i] = (lp - lm) / (2 * EPS)
    return out


CASES = {
    "both_feet": dict(frames=("left_foot", "right_foot")),
    "unconstrained": dict(frames=()),
    "left_foot": dict(frames=("left_foot",)),
    "both_feet_baumgarte": dict(frames=("left_foot", "right_foot"), kp=40.0, kd=8.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_contact_dynamics_derivatives_match_central_differences(h12, case):
    spec = CASES[case]
    dyn = ContactDynamics(h12.model, spec["frames"], kp=spec.get("kp", 0.0), kd=spec.get("kd", 0.0), reference_q=h12.q_home)
    data = dyn.create_data()
    rng = np.random.default_rng(0)
    worst = {}
    for _ in range(3):
        q, v = random_state(h12, rng)
        tau = np.r_[np.zeros(6), rng.normal(scale=40.0, size=h12.nu)]
        dyn.calc(data, q, v, tau)
        if dyn.nc:
            assert np.linalg.norm(data.lam) > 10.0  # non-trivial contact forces
        dyn.calc_diff(data, q, v, tau)
        analytic = {
            "aq": data.da_dq.copy(),
            "av": data.da_dv.copy(),
            "at": data.da_dtau.copy(),
            "lq": data.dlam_dq.copy(),
            "lv": data.dlam_dv.copy(),
            "lt": data.dlam_dtau.copy(),
        }
        num = fd_contact(dyn, data, q, v, tau)
        for key in analytic:
            if key[0] == "l" and not dyn.nc:
                assert analytic[key].shape == (0, dyn.nv)
                continue
            err = rel_err(analytic[key], num[key])
            worst[key] = max(worst.get(key, 0.0), err)
    assert all(e < TOL for e in worst.values()), worst


def test_contact_dynamics_solves_the_constrained_equations(h12):
    rng = np.random.default_rng(1)
    dyn = ContactDynamics(h12.model, h12.foot_frames)
    data = dyn.create_data()
    q, v = random_state(h12, rng)
    tau = np.r_[np.zeros(6), rng.normal(scale=40.0, size=h12.nu)]
    a = dyn.calc(data, q, v, tau).copy()
    model, d = h12.model, h12.model.createData()
    pin.computeJointJacobians(model, d, q)
    jac = np.vstack([pin.getFrameJacobian(model, d, f, pin.LOCAL) for f in dyn.frame_ids])
    # M a + h = tau + J^T lambda (armature included in M)
    np.testing.assert_allclose(pin.rnea(model, d, q, v, a), tau + jac.T @ data.lam, atol=1e-8)
    # The contact frames do not accelerate (spatial acceleration in LOCAL, zero Baumgarte gains).
    pin.forwardKinematics(model, d, q, v, a)
    for f in dyn.frame_ids:
        np.testing.assert_allclose(pin.getFrameAcceleration(model, d, f, pin.LOCAL).vector, 0.0, atol=1e-8)


def test_added_armature_is_extra_joint_inertia(h12):
    rng = np.random.default_rng(2)
    dyn = ContactDynamics(h12.model, h12.foot_frames)
    extra = np.r_[np.zeros(6), rng.uniform(0.1, 1.0, h12.nu)]
    aug = dyn.with_added_armature(extra)
    assert aug.model is not dyn.model and aug.frame_ids == dyn.frame_ids
    np.testing.assert_allclose(aug.model.armature, h12.model.armature + extra)
    np.testing.assert_allclose(dyn.model.armature, h12.model.armature)  # original untouched
    data = aug.create_data()
    q, v = random_state(h12, rng)
    tau = np.r_[np.zeros(6), rng.normal(scale=40.0, size=h12.nu)]
    a = aug.calc(data, q, v, tau)
    d = h12.model.createData()
    pin.computeJointJacobians(h12.model, d, q)
    jac = np.vstack([pin.getFrameJacobian(h12.model, d, f, pin.LOCAL) for f in dyn.frame_ids])
    np.testing.assert_allclose(pin.rnea(h12.model, d, q, v, a) + extra * a, tau + jac.T @ data.lam, atol=1e-8)


def test_contact_dynamics_rejects_bad_input(h12):
    with pytest.raises(UnknownNameError):
        ContactDynamics(h12.model, ("no_such_frame",))
    dyn = ContactDynamics(h12.model, h12.foot_frames)
    with pytest.raises(InvalidInputError):
        dyn.with_added_armature(np.zeros(3))
    with pytest.raises(InvalidInputError):
        ContactDynamics(h12.model, h12.foot_frames, references=[pin.SE3.Identity()])


def test_pd_actuation_reads_the_mujoco_position_actuators(h12):
    act = PDActuation.from_robot(h12)
    names = h12.joint_names
    gains = {
        "left_hip_yaw_joint": (400, 10),
        "left_knee_joint": (1000, 25),
        "right_ankle_roll_joint": (500, 12),
        "right_elbow_joint": (60, 2),
    }
    for jn, (kp, kv) in gains.items():
        i = names.index(jn)
        assert act.kp[i] == kp and act.kd[i] == kv
    np.testing.assert_array_equal(act.effort_limit, h12.effort_limit)
    assert act.effort_limit[names.index("left_knee_joint")] == 300
    np.testing.assert_allclose(act.u_lb, h12.model.lowerPositionLimit[7:])
    np.testing.assert_allclose(act.u_ub, h12.model.upperPositionLimit[7:])
    dt = 0.015
    np.testing.assert_allclose(act.implicit_armature(dt), np.r_[np.zeros(6), dt * act.kd + dt * dt * act.kp])
    np.testing.assert_allclose(act.implicit_armature(dt, 0.5), 0.5 * act.implicit_armature(dt))
    # The torque is MuJoCo's (below the force limits) and ignores the limits.
    rng = np.random.default_rng(3)
    q, v = random_state(h12, rng)
    u = q[7:] + rng.normal(scale=1.0, size=h12.nu)
    data = act.create_data()
    tau = act.calc(data, q, v, u).copy()
    np.testing.assert_array_equal(tau[:6], 0.0)
    np.testing.assert_allclose(tau[6:], act.kp * (u - q[7:]) - act.kd * v[6:])
    assert np.any(np.abs(tau[6:]) > act.effort_limit)
    tau_dt = act.calc(data, q, v, u, dt)
    np.testing.assert_allclose(tau_dt[6:], act.kp * (u - q[7:] - dt * v[6:]) - act.kd * v[6:])
    act.calc_diff(data, q, v, u, dt)
    np.testing.assert_allclose(data.dtau_dqj, -act.kp)
    np.testing.assert_allclose(data.dtau_dvj, -(act.kp * dt + act.kd))
    np.testing.assert_allclose(data.dtau_du, act.kp)


def test_torque_actuation(h12):
    act = TorqueActuation.from_robot(h12)
    assert act.nu == 21 and act.nv == 27
    np.testing.assert_array_equal(act.u_ub, h12.effort_limit)
    np.testing.assert_array_equal(act.u_lb, -h12.effort_limit)
    data = act.create_data()
    u = np.arange(21.0)
    q, v = h12.q_home, np.ones(h12.nv)
    np.testing.assert_array_equal(act.calc(data, q, v, u, 0.015), np.r_[np.zeros(6), u])
    act.calc_diff(data, q, v, u, 0.015)
    np.testing.assert_array_equal(data.dtau_du, 1.0)
    np.testing.assert_array_equal(data.dtau_dqj, 0.0)
    np.testing.assert_array_equal(act.implicit_armature(0.015), 0.0)
