"""Forward kinematics of a free-flyer Pinocchio model as CasADi expressions, for compiled knots.

:class:`SymbolicKinematics` writes the joint placements, frame placements, the centre of mass and
point velocities of a model whose first joint is a free flyer and whose other joints are revolute
about a joint axis (``JointModelRX`` / ``RY`` / ``RZ``: the H12 and most humanoids in
example-robot-data), at the perturbed state ``(q ⊕ dq, v + dv)``, where q (nq, quaternion
``x y z w`` at ``q[3:7]``) and v (nv) are the knot's state and ``dx = (dq, dv)`` (2 nv) a tangent
perturbation in Pinocchio's convention (the free flyer's ``dq[:6]`` a twist in the base frame,
``integrate``). Differentiating a feature written with it in ``dx`` at ``dx = 0`` gives the
feature's Jacobian in the state tangent, the ``Phi`` of :class:`~wbc_avoid.costs.features.Feature`.

The base perturbation is Pinocchio's ``exp6`` to first order (rotation ``R (I + [w]x)``, position
``p + R v``): exact in value at ``dx = 0`` and in the first derivative, which is all a Gauss-Newton
knot needs; the base rotation is taken from the unit quaternion's formula, so q must hold a unit
quaternion (the state always does). Velocities are the directional derivatives of positions along
the perturbed velocity: ``v_p = (d p(q' ⊕ d) / d d)(0) v'``, so that one implementation of the
kinematics serves positions and velocities.

Each feature class gives its own expression (:meth:`Feature.expression
<wbc_avoid.costs.features.Feature.expression>`) from this object; tests compare every one with the
feature's Pinocchio value and Jacobian.
"""

from __future__ import annotations

import casadi as ca
import pinocchio as pin

from . import CostConfigError

__all__ = ["SymbolicKinematics", "skew"]

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


def skew(a) -> ca.SX:
    """The cross-product matrix [a]x of a 3-vector (CasADi)."""
    return ca.vertcat(ca.horzcat(0, -a[2], a[1]), ca.horzcat(a[2], 0, -a[0]), ca.horzcat(-a[1], a[0], 0))


def _quaternion_matrix(x, y, z, w) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _axis_rotation(axis: int, angle) -> ca.SX:
    c, s = ca.cos(angle), ca.sin(angle)
    if axis == 0:
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == 1:
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def check_model(model: pin.Model) -> None:
    """CostConfigError unless ``model`` is a free flyer followed by revolute joints about their x, y or z axis."""
    joints = list(model.joints)[1:]
    if not joints or joints[0].shortname() != "JointModelFreeFlyer" or int(model.parents[1]) != 0:
        raise CostConfigError("symbolic kinematics need a model whose first joint is a free flyer on the universe")
    for j, joint in enumerate(joints[1:], start=2):
        if joint.shortname() not in _AXES:
            raise CostConfigError(f"symbolic kinematics: joint {model.names[j]!r} is a {joint.shortname()}; only RX, RY, RZ are written")


class SymbolicKinematics:
    """Placements, centre of mass and velocities of a free-flyer model at ``(q ⊕ dq, v + dv)`` (module docstring).

    Args:
        model: the Pinocchio model (free flyer, then RX / RY / RZ joints).
        q, v: CasADi symbols or expressions of the knot's state (nq, nv).
        dx: the tangent perturbation (2 nv) to differentiate in, at 0.
        obstacle: the obstacle centre [m] (3) the skin features measure against.

    Attributes:
        q_joints, v: the perturbed joint angles (nq - 7) [rad] and velocity (nv).
        obstacle: as given.
    """

    def __init__(self, model: pin.Model, q, v, dx, obstacle) -> None:
        check_model(model)
        self.model = model
        nv = model.nv
        self.nv = nv
        self.obstacle = obstacle
        dq, dv = dx[:nv], dx[nv:]
        rot0 = _quaternion_matrix(q[3], q[4], q[5], q[6])
        base_rotation = rot0 @ (ca.SX.eye(3) + skew(dq[3:6]))
        base_position = q[0:3] + rot0 @ dq[0:3]
        self.q_joints = q[7:] + dq[6:]
        self.v = v + dv
        self._base = (base_rotation, base_position)
        self._placements = self._joint_placements(base_rotation, base_position, self.q_joints)
        # second perturbation (d), for velocities as directional derivatives at the perturbed point
        self._d = ca.SX.sym("d", nv)
        moved_rotation = base_rotation @ (ca.SX.eye(3) + skew(self._d[3:6]))
        moved_position = base_position + base_rotation @ self._d[0:3]
        self._moved = self._joint_placements(moved_rotation, moved_position, self.q_joints + self._d[6:])

    def _joint_placements(self, base_rotation, base_position, angles) -> list[tuple[ca.SX, ca.SX]]:
        """World (rotation, position) of every joint, universe included."""
        model = self.model
        out: list[tuple[ca.SX, ca.SX]] = [(ca.SX.eye(3), ca.SX.zeros(3))]
        for j in range(1, model.njoints):
            placement = model.jointPlacements[j]
            rp, pp = out[int(model.parents[j])]
            rj = rp @ ca.SX(placement.rotation)
            pj = pp + rp @ ca.SX(placement.translation)
            if j == 1:
                rj, pj = rj @ base_rotation, pj + rj @ base_position
            else:
                rj = rj @ _axis_rotation(_AXES[model.joints[j].shortname()], angles[model.joints[j].idx_q - 7])
            out.append((rj, pj))
        return out

    def _frame(self, placements, frame_id: int) -> tuple[ca.SX, ca.SX]:
        frame = self.model.frames[int(frame_id)]
        rj, pj = placements[int(frame.parentJoint)]
        return rj @ ca.SX(frame.placement.rotation), pj + rj @ ca.SX(frame.placement.translation)

    def frame_placement(self, frame_id: int) -> tuple[ca.SX, ca.SX]:
        """World rotation (3 x 3) and position (3) [m] of a frame."""
        return self._frame(self._placements, frame_id)

    def _com(self, placements) -> ca.SX:
        model = self.model
        total, weighted = 0.0, ca.SX.zeros(3)
        for j in range(1, model.njoints):
            inertia = model.inertias[j]
            if inertia.mass == 0.0:
                continue
            rj, pj = placements[j]
            weighted += inertia.mass * (pj + rj @ ca.SX(inertia.lever))
            total += inertia.mass
        return weighted / total

    def com(self) -> ca.SX:
        """Whole-body centre of mass [m]."""
        return self._com(self._placements)

    def _velocity(self, moved) -> ca.SX:
        """d moved / dt: its derivative along the perturbed velocity, at the perturbed point."""
        return ca.substitute(ca.jtimes(moved, self._d, self.v), self._d, ca.SX.zeros(self.nv))

    def frame_velocity(self, frame_id: int) -> ca.SX:
        """World-aligned linear velocity [m/s] of a frame's origin."""
        return self._velocity(self._frame(self._moved, frame_id)[1])

    def com_velocity(self) -> ca.SX:
        """Whole-body centre-of-mass velocity [m/s]."""
        return self._velocity(self._com(self._moved))

