"""The kinematic quantities every cost reads, computed once per knot.

Contract: before a cost's ``calc`` the action model calls
:func:`update_kinematics`; before ``calc_diff`` it calls
:func:`update_kinematics_derivatives` (after ``update_kinematics`` at the same
point). Costs then read ``data.oMf`` (frame placements), ``data.com[0]``,
``data.vcom[0]`` (CoM position [m] and velocity [m/s]), ``data.Jcom`` (3 x nv)
and frame Jacobians through ``pin.getFrameJacobian`` — never recomputing them.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def update_kinematics(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray) -> None:
    """Joint and frame placements, joint velocities, CoM position and velocity."""
    # centerOfMass(q, v) runs forwardKinematics(q, v) itself (joint placements and velocities).
    pin.centerOfMass(model, data, q, v, False)
    pin.updateFramePlacements(model, data)


def update_kinematics_derivatives(model: pin.Model, data: pin.Data, q: np.ndarray) -> None:
    """Joint Jacobians (for ``pin.getFrameJacobian``) and the CoM Jacobian ``data.Jcom``."""
    # jacobianCenterOfMass(q) fills the joint Jacobians data.J on its way (same as computeJointJacobians).
    pin.jacobianCenterOfMass(model, data, q, False)
