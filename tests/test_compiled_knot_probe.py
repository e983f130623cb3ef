"""benchmarks/compiled_knot_probe.py: its CasADi kinematics are Pinocchio's (positions and tangent
Jacobians of the CPS sites, at random configurations with a moved and turned base)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
from conftest import load_benchmark


def test_site_kinematics_match_pinocchio(h12):
    probe = load_benchmark("compiled_knot_probe")
    model, data = h12.model, h12.model.createData()
    frames = [int(f) for f in h12.cps_frame_ids]
    q, dq = ca.SX.sym("q", model.nq), ca.SX.sym("dq", model.nv)
    sites = ca.vec(probe.site_positions(model, frames, q, dq))
    at_zero = ca.Function(
        "f", [q], [ca.substitute(sites, dq, ca.DM.zeros(model.nv)), ca.substitute(ca.jacobian(sites, dq), dq, ca.DM.zeros(model.nv))]
    )
    rng = np.random.default_rng(7)
    for _ in range(5):
        qk = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
        qk[:3] = rng.uniform(-1.0, 1.0, 3)
        value, jac = (np.array(a) for a in at_zero(qk))
        pin.framesForwardKinematics(model, data, qk)
        pin.computeJointJacobians(model, data, qk)
        ref = np.concatenate([data.oMf[f].translation for f in frames])
        jref = np.vstack([pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED)[:3] for f in frames])
        np.testing.assert_allclose(value[:, 0], ref, atol=1e-12)
        np.testing.assert_allclose(jac, jref, atol=1e-12)


def test_gauss_newton_blocks_are_the_residual_jacobians_product(h12):
    """gauss_newton(q, c, w) gives r, J^T (w r) and J^T diag(w) J of the proximity residual, J its
    tangent Jacobian from Pinocchio's site Jacobians (sites within range of the obstacle)."""
    probe = load_benchmark("compiled_knot_probe")
    model, data = h12.model, h12.model.createData()
    frames = [int(f) for f in h12.cps_frame_ids]
    _, gauss_newton = probe.knot_functions(model, frames, r_max=0.15, radius=0.15)
    rng = np.random.default_rng(11)
    q = pin.neutral(model)
    q[7:] = rng.uniform(-0.3, 0.3, model.nq - 7)
    pin.framesForwardKinematics(model, data, q)
    pin.computeJointJacobians(model, data, q)
    positions = np.array([data.oMf[f].translation for f in frames])
    centre = positions[5] + np.array([0.2, 0.05, 0.0])  # some sites within range, most not
    w = rng.uniform(0.5, 2.0, len(frames))
    r, g, h = (np.asarray(ca.densify(a)) for a in gauss_newton(q, centre, w))
    gaps = positions - centre
    dist = np.linalg.norm(gaps, axis=1)
    r_ref = np.maximum(0.0, 0.15 - (dist - 0.15))
    assert 0 < np.count_nonzero(r_ref) < len(frames) // 2
    jac = np.zeros((len(frames), model.nv))
    for i, f in enumerate(frames):
        if r_ref[i] > 0:  # the rectified residual's slope is zero out of range
            jac[i] = -(gaps[i] / dist[i]) @ pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED)[:3]
    np.testing.assert_allclose(r[:, 0], r_ref, atol=1e-12)
    np.testing.assert_allclose(g[:, 0], jac.T @ (w * r_ref), atol=1e-12)
    np.testing.assert_allclose(h, jac.T @ (w[:, None] * jac), atol=1e-12)
