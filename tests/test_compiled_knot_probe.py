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
