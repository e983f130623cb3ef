"""The kinematic quantities every cost reads, computed once per knot.

Contract: before a cost's ``calc`` the action model calls
:func:`update_kinematics`; before ``calc_diff`` it calls
:func:`update_kinematics_derivatives` (after ``update_kinematics`` at the same
point). Costs then read ``data.oMf`` (frame placements), ``data.com[0]``,
``data.vcom[0]`` (CoM position [m] and velocity [m/s]), ``data.Jcom`` (3 x nv)
and frame Jacobians through ``pin.getFrameJacobian`` — never recomputing them.

Kinematic levels. A residual may declare the kinematics it reads (its ``kinematics``
attribute, see :mod:`wbc_avoid.costs.residuals`): :data:`NONE` (it reads no Pinocchio data,
e.g. a state or control residual), :data:`POSITION` (placements, CoM position and the
Jacobians only: :func:`update_positions` is enough) or :data:`VELOCITY` (the default:
everything above, :func:`update_kinematics`). A knot whose costs need at most
:data:`POSITION` reuses the joint placements its contact dynamics left in the data, and
updates only the frames its residuals declare (``frames``); its Jacobians
(:func:`update_kinematics_derivatives` with ``q`` None) start from those placements.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = [
    "NONE",
    "POSITION",
    "VELOCITY",
    "free_flyer_model",
    "has_free_flyer_prefix",
    "highest_level",
    "update_kinematics",
    "update_kinematics_derivatives",
    "update_positions",
]

NONE = "none"
"""Kinematic level of a residual that reads no Pinocchio data."""
POSITION = "position"
"""Kinematic level of a residual that reads placements, the CoM position and Jacobians only."""
VELOCITY = "velocity"
"""Kinematic level of a residual that may also read joint / frame / CoM velocities (the default)."""

_LEVELS = {NONE: 0, POSITION: 1, VELOCITY: 2}

_FREE_FLYER: list[pin.Model] = []


def free_flyer_model() -> pin.Model:
    """A model of a lone free-flyer joint (shared, never modified). On a model that
    :func:`has_free_flyer_prefix`, ``pin.dIntegrate`` / ``pin.dDifference`` of this one at
    (q[:7], v[:6]) are exactly the leading 6 x 6 blocks of the full model's (the same joint
    code; the rest of the full matrices is the identity), for less work."""
    if not _FREE_FLYER:
        m = pin.Model()
        m.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "free_flyer")
        _FREE_FLYER.append(m)
    return _FREE_FLYER[0]


def has_free_flyer_prefix(model: pin.Model) -> bool:
    """The model is a free flyer (first joint, velocity index 0) followed by 1-dof joints with
    nq = nv = 1 (revolute, prismatic): its ``dIntegrate`` / ``dDifference`` matrices are then the
    identity outside their leading 6 x 6 block."""
    joints = list(model.joints)[1:]
    if not joints or joints[0].shortname() != "JointModelFreeFlyer" or joints[0].idx_v != 0 or joints[0].idx_q != 0:
        return False
    return all(j.nq == 1 and j.nv == 1 for j in joints[1:])


def highest_level(levels) -> str:
    """The highest of the given kinematic levels (:data:`NONE` for none); an unknown value counts as :data:`VELOCITY`."""
    rank = 0
    for level in levels:
        rank = max(rank, _LEVELS.get(level, 2))
        if rank == 2:
            break
    return (NONE, POSITION, VELOCITY)[rank]


def update_kinematics(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray) -> None:
    """Joint and frame placements, joint velocities, CoM position and velocity."""
    # centerOfMass(q, v) runs forwardKinematics(q, v) itself (joint placements and velocities).
    pin.centerOfMass(model, data, q, v, False)
    pin.updateFramePlacements(model, data)


def update_positions(model: pin.Model, data: pin.Data, q: np.ndarray | None = None, frames: tuple[int, ...] | None = None) -> None:
    """Joint and frame placements and the CoM position (no velocities: ``data.v``, ``data.vcom`` untouched).

    ``q`` None: the joint placements ``data.oMi`` / ``data.liMi`` are already those at the point
    (e.g. left by ``pin.constraintDynamics`` at q); only the CoM and the frames are updated.
    ``frames``: the ids of the frames whose placement ``data.oMf`` is updated (None: all).
    """
    if q is None:
        pin.centerOfMass(model, data, pin.KinematicLevel.POSITION, False)
    else:
        pin.centerOfMass(model, data, q, False)
    if frames is None:
        pin.updateFramePlacements(model, data)
    else:
        for f in frames:
            pin.updateFramePlacement(model, data, f)


def update_kinematics_derivatives(model: pin.Model, data: pin.Data, q: np.ndarray | None) -> None:
    """Joint Jacobians (for ``pin.getFrameJacobian``) and the CoM Jacobian ``data.Jcom``.

    ``q`` None: the joint placements ``data.oMi`` are already those at the point (after
    :func:`update_kinematics` or :func:`update_positions` there); they are not recomputed.
    """
    # jacobianCenterOfMass fills the joint Jacobians data.J on its way (same as computeJointJacobians);
    # without q it starts from the placements in data.
    if q is None:
        pin.jacobianCenterOfMass(model, data, False)
    else:
        pin.jacobianCenterOfMass(model, data, q, False)
