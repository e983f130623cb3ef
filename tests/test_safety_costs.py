"""Joint-limit and clearance residuals: values, signs and Jacobians against finite differences."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import kinematics_at, mujoco_at, random_state, residual_fd

from wbc_avoid import InvalidInputError
from wbc_avoid.costs import OBSTACLE, CostConfigError, CostSum, CostTerm, Norm, NormKind
from wbc_avoid.costs.safety import ClearanceResidual, JointLimitResidual
from wbc_avoid.state import StateMultibody


def fd_rx(robot, residual, x, eps=1e-6):
    return residual_fd(robot, residual, x, None, eps)


def test_joint_limits(h12):
    res = JointLimitResidual(h12.model, h12.nu, margin=0.05)
    data = res.create_data()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    res.calc(data, x, None, None)
    assert np.all(data.r < 0)  # home is inside every soft limit
    knee = h12.joint_names.index("left_knee_joint")
    x[7 + knee] = h12.model.upperPositionLimit[7 + knee] + 0.1
    res.calc(data, x, None, None)
    assert data.r[knee] == pytest.approx(0.15)
    rng = np.random.default_rng(1)
    q, v = random_state(h12, rng)
    x = np.r_[q, v]
    res.calc(data, x, None, None)
    res.calc_diff(data, x, None, None)
    np.testing.assert_allclose(data.Rx, fd_rx(h12, res, x), atol=1e-8)
    with pytest.raises(CostConfigError, match="margin"):
        JointLimitResidual(h12.model, h12.nu, margin=2.0)
    # With the rectify norm the cost is ~0 inside the range and linear outside.
    costs = CostSum(StateMultibody(h12.model), h12.nu, terminal=True)
    costs.add(CostTerm("limits", res, Norm(NormKind.RECTIFY, 0.01), 1.0))
    cd = costs.create_data()
    assert costs.calc(cd, np.r_[h12.q_home, np.zeros(h12.nv)]) < 1e-3


def test_clearance_residual(h12):
    res = ClearanceResidual(h12, h12.nu, d_safe=0.05)
    data = res.create_data()
    rng = np.random.default_rng(2)
    mj = h12.mj_model
    for _ in range(3):
        q, v = random_state(h12, rng)
        x = np.r_[q, v]
        pin_data = kinematics_at(h12, q, v)
        centre = pin_data.oMf[h12.frame_id("torso_link")].translation + np.array([0.0, 0.0, 0.25])
        p_obs = centre + rng.uniform(0.3, 0.5) * rng.normal(size=3) / np.sqrt(3)
        res.set_knot_parameter(OBSTACLE, p_obs)
        res.calc(data, x, None, pin_data)
        res.calc_diff(data, x, None, pin_data)
        d = mujoco_at(h12, q, p_obs)
        for k, name in enumerate(res.model.names):
            truth = mujoco.mj_geomDistance(mj, d, mj.geom(name).id, mj.geom("obstacle").id, 10.0, None)
            assert data.r[k] == pytest.approx(0.05 - truth, abs=1e-6)
        sep = data.clearance.clearance > 1e-3
        fd = fd_rx(h12, res, x)
        err = np.linalg.norm(data.Rx[sep] - fd[sep]) / max(np.linalg.norm(fd[sep]), 1.0)
        assert err < 1e-5
        assert np.all(data.Rx[:, h12.nv :] == 0)
    with pytest.raises(InvalidInputError, match="knot parameter 'obstacle' must be 3 finite numbers"):
        res.set_knot_parameter(OBSTACLE, [0.0, np.nan, 1.0])
    with pytest.raises(InvalidInputError, match="reads no knot parameter 'goal'"):
        res.set_knot_parameter("goal", [0.0, 0.0, 1.0])
    with pytest.raises(CostConfigError, match="d_safe"):
        ClearanceResidual(h12, h12.nu, d_safe=-1.0)
