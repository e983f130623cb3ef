"""The swing-foot residual: values against MuJoCo, Jacobians against manifold finite differences,
its knot parameter and its refusals."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import kinematics_at, mujoco_at, random_state, residual_fd

from wbc_avoid import InvalidInputError
from wbc_avoid.costs import CostConfigError, CostSum, NormKind
from wbc_avoid.costs.swing import SWING_TARGET, SwingFootResidual, swing_term
from wbc_avoid.state import StateMultibody


def mujoco_swing(robot, q, v, foot, stance, ref, c_v):
    """The 7 rows from MuJoCo sites only."""
    m = robot.mj_model
    d = mujoco_at(robot, q)
    d.qvel[:] = robot.v_to_mujoco(q, v)
    mujoco.mj_forward(m, d)
    s, t = robot.mj_site_id(foot), robot.mj_site_id(stance)
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, s, vel, 0)
    xf, xs = d.site_xmat[s].reshape(3, 3)[:, 0], d.site_xmat[t].reshape(3, 3)[:, 0]
    return np.r_[d.site_xpos[s] - ref[:3], c_v * (vel[3:] - ref[3:]), xf[0] * xs[1] - xf[1] * xs[0]]


@pytest.mark.parametrize(("foot", "stance"), [("left_foot", "right_foot"), ("right_foot", "left_foot")])
def test_values_and_jacobians(h12, foot, stance):
    ndx, nu = 2 * h12.nv, h12.nu
    residual = SwingFootResidual(h12, foot, stance, ndx, nu, velocity_scale=0.2)
    assert residual.knot_parameters == {SWING_TARGET: 6} and residual.nr == 7 and not residual.uses_u
    rng = np.random.default_rng(17)
    for _ in range(4):
        q, v = random_state(h12, rng)
        ref = rng.normal(scale=0.3, size=6)
        residual.set_knot_parameter(SWING_TARGET, ref)
        x = np.r_[q, v]
        data = residual.create_data()
        pin_data = kinematics_at(h12, q, v)
        residual.calc(data, x, None, pin_data)
        np.testing.assert_allclose(data.r, mujoco_swing(h12, q, v, foot, stance, ref, 0.2), atol=1e-9)
        residual.calc_diff(data, x, None, pin_data)
        fd = residual_fd(h12, residual, x)
        assert np.linalg.norm(data.Rx - fd) / max(np.linalg.norm(fd), 1.0) < 1e-6
        assert np.linalg.norm(data.Rx[:, h12.nv :]) > 1e-3  # the velocity rows read v
    # at home, on its own reference and at rest, the residual is zero (the soles are parallel)
    state = StateMultibody(h12.model)
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    d = kinematics_at(h12, h12.q_home, np.zeros(h12.nv))
    p = d.oMf[h12.frame_id(foot)].translation
    residual.set_knot_parameter(SWING_TARGET, np.r_[p, 0.0, 0.0, 0.0])
    data = residual.create_data()
    residual.calc(data, x, None, d)
    np.testing.assert_allclose(data.r, 0.0, atol=1e-12)
    # a yaw of the swinging sole shows in the last row, with its sign
    names = list(h12.joint_names)
    q = h12.q_home.copy()
    q[7 + names.index(f"{foot.split('_')[0]}_hip_yaw_joint")] += 0.1
    d = kinematics_at(h12, q)
    residual.calc(data, state.integrate(np.r_[q, np.zeros(h12.nv)], np.zeros(state.ndx)), None, d)
    rf, rs = d.oMf[h12.frame_id(foot)].rotation, d.oMf[h12.frame_id(stance)].rotation
    yaw = np.arctan2(rf[1, 0], rf[0, 0]) - np.arctan2(rs[1, 0], rs[0, 0])  # the swinging sole turned by about +0.1 rad
    assert yaw == pytest.approx(0.1, rel=0.05)
    assert data.r[6] == pytest.approx(-np.sin(yaw), rel=0.02)  # (x_foot x x_stance)_z = -sin(yaw of the foot from the stance)


def test_term_in_a_sum_and_refusals(h12):
    ndx, nu = 2 * h12.nv, h12.nu
    term = swing_term(h12, "left_foot", ndx, nu, weight=100.0)
    assert (term.name, term.weight, term.norm.kind) == ("swing_foot", 100.0, NormKind.QUADRATIC)
    assert term.residual.stance == "right_foot"
    costs = CostSum(StateMultibody(h12.model), nu)
    costs.add(term)
    assert costs.knot_parameters == {SWING_TARGET: 6}
    costs.set_knot_parameter(SWING_TARGET, np.arange(6.0))
    np.testing.assert_array_equal(term.residual.get_param("ref"), np.arange(6.0))
    with pytest.raises(InvalidInputError, match="swing_target"):
        costs.set_knot_parameter(SWING_TARGET, np.zeros(3))
    with pytest.raises(InvalidInputError, match="swing_target"):
        term.residual.set_knot_parameter(SWING_TARGET, [0, 0, 0, 0, 0, np.nan])
    with pytest.raises(CostConfigError, match="two different soles"):
        SwingFootResidual(h12, "left_foot", "left_foot", ndx, nu)
    with pytest.raises(CostConfigError, match="two different soles"):
        SwingFootResidual(h12, "pelvis", "left_foot", ndx, nu)
    with pytest.raises(CostConfigError, match="velocity_scale"):
        SwingFootResidual(h12, "left_foot", "right_foot", ndx, nu, velocity_scale=0.0)
