"""Kinematic features of a knot: the quantities symbolic residuals are written in.

A :class:`Feature` reads one quantity phi (a small vector) from a Pinocchio data
that fulfils the :mod:`wbc_avoid.kinematics` contract, and its Jacobian
Phi = d phi / d(dx) (size x ndx, tangent of x = (q, v): the first nv columns
are the configuration part, the last nv the velocity part). Features are
stateless; they write into arrays the caller owns.

Residuals built on features (:mod:`wbc_avoid.costs.symbolic`) get r_x by the
chain rule ``Rx = (dr/dphi) Phi``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import pinocchio as pin

__all__ = [
    "CenterOfMass",
    "CenterOfMassVelocity",
    "Feature",
    "FeatureGroup",
    "FeatureGroupData",
    "FrameAxis",
    "FrameLinearVelocity",
    "FramePosition",
    "JointPositions",
    "JointVelocities",
]


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


class Feature(ABC):
    """One kinematic quantity and its Jacobian on a model with nv velocity dimensions.

    Attributes:
        name: identifier used in symbolic expressions.
        size: length of phi.
        uses_v: the quantity depends on the velocity (else the last nv Jacobian columns are zero).
    """

    uses_v: bool = False

    def __init__(self, name: str, size: int, model: pin.Model) -> None:
        self.name = name
        self.size = int(size)
        self.model = model
        self.nv = model.nv
        self.nq = model.nq

    @abstractmethod
    def value(self, pin_data: pin.Data, x: np.ndarray, out: np.ndarray) -> None:
        """Write phi into ``out`` (size,)."""

    @abstractmethod
    def jacobian(self, pin_data: pin.Data, x: np.ndarray, out: np.ndarray) -> None:
        """Write d phi / d(dx) into ``out`` (size, 2 nv); columns it does not use are left untouched (zero)."""


class FramePosition(Feature):
    """World position [m] of a frame: J = (R J_local)[:3] (world-aligned linear Jacobian)."""

    def __init__(self, name: str, model: pin.Model, frame_id: int) -> None:
        super().__init__(name, 3, model)
        self.frame_id = int(frame_id)

    def value(self, pin_data, x, out):
        out[:] = pin_data.oMf[self.frame_id].translation

    def jacobian(self, pin_data, x, out):
        jac = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        out[:, : self.nv] = jac[:3]


class FrameAxis(Feature):
    """World direction of one axis of a frame (unit vector): d a = w x a, J = -[a]x J_ang."""

    def __init__(self, name: str, model: pin.Model, frame_id: int, axis: int = 2) -> None:
        super().__init__(name, 3, model)
        self.frame_id = int(frame_id)
        self.axis = int(axis)

    def value(self, pin_data, x, out):
        out[:] = pin_data.oMf[self.frame_id].rotation[:, self.axis]

    def jacobian(self, pin_data, x, out):
        jac = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        a = pin_data.oMf[self.frame_id].rotation[:, self.axis]
        out[:, : self.nv] = -_skew(a) @ jac[3:]


class CenterOfMass(Feature):
    """Whole-body centre of mass [m]: J = Jcom."""

    def __init__(self, name: str, model: pin.Model) -> None:
        super().__init__(name, 3, model)

    def value(self, pin_data, x, out):
        out[:] = pin_data.com[0]

    def jacobian(self, pin_data, x, out):
        out[:, : self.nv] = pin_data.Jcom


class CenterOfMassVelocity(Feature):
    """Whole-body CoM velocity [m/s]: d/dq from Pinocchio, d/dv = Jcom.

    ``pin.getCenterOfMassVelocityDerivatives`` needs the subtree CoMs, which the
    kinematics contract does not compute; the Jacobian recomputes them (~1 us).
    """

    uses_v = True

    def __init__(self, name: str, model: pin.Model) -> None:
        super().__init__(name, 3, model)

    def value(self, pin_data, x, out):
        out[:] = pin_data.vcom[0]

    def jacobian(self, pin_data, x, out):
        pin.centerOfMass(self.model, pin_data, x[: self.nq], x[self.nq :], True)
        out[:, : self.nv] = pin.getCenterOfMassVelocityDerivatives(self.model, pin_data)
        out[:, self.nv :] = pin_data.Jcom


class FrameLinearVelocity(Feature):
    """World-aligned linear velocity [m/s] of a frame's origin.

    Its Jacobian needs ``pin.computeForwardKinematicsDerivatives``; this feature
    runs it (with zero acceleration) on the data before reading the derivatives.
    """

    uses_v = True

    def __init__(self, name: str, model: pin.Model, frame_id: int) -> None:
        super().__init__(name, 3, model)
        self.frame_id = int(frame_id)

    def value(self, pin_data, x, out):
        out[:] = pin.getFrameVelocity(self.model, pin_data, self.frame_id, pin.LOCAL_WORLD_ALIGNED).linear

    def jacobian(self, pin_data, x, out, derivatives_ready: bool = False):
        """``derivatives_ready``: ``computeForwardKinematicsDerivatives`` already ran on ``pin_data`` at x (a group does it once)."""
        # v_world = R v_local: d/dq = R dv_local/dq - [v_world]x J_ang (world-aligned), d/dv = R dv_local/dv.
        if not derivatives_ready:
            q, v = x[: self.nq], x[self.nq :]
            pin.computeForwardKinematicsDerivatives(self.model, pin_data, q, v, np.zeros(self.nv))
        dq, dv = pin.getFrameVelocityDerivatives(self.model, pin_data, self.frame_id, pin.LOCAL)
        rot = pin_data.oMf[self.frame_id].rotation
        v_world = rot @ pin.getFrameVelocity(self.model, pin_data, self.frame_id, pin.LOCAL).linear
        jac = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        out[:, : self.nv] = rot @ dq[:3] - _skew(v_world) @ jac[3:]
        out[:, self.nv :] = rot @ dv[:3]


class JointPositions(Feature):
    """Actuated joint angles q[7:] [rad] of a free-flyer model: J = [0 I 0]."""

    def __init__(self, name: str, model: pin.Model) -> None:
        super().__init__(name, model.nq - 7, model)

    def value(self, pin_data, x, out):
        out[:] = x[7 : self.nq]

    def jacobian(self, pin_data, x, out):
        out[:, 6 : self.nv] = np.eye(self.size)


class JointVelocities(Feature):
    """Actuated joint velocities v[6:] [rad/s] of a free-flyer model: J = [0 0 I]."""

    uses_v = True

    def __init__(self, name: str, model: pin.Model) -> None:
        super().__init__(name, model.nv - 6, model)

    def value(self, pin_data, x, out):
        out[:] = x[self.nq + 6 :]

    def jacobian(self, pin_data, x, out):
        out[:, self.nv + 6 :] = np.eye(self.size)


class FeatureGroupData:
    """Stacked values and Jacobians of a :class:`FeatureGroup` at one point, stored on the Pinocchio data."""

    __slots__ = ("x", "phi", "Phi", "has_value", "has_jacobian", "active")

    def __init__(self, group: FeatureGroup, nx: int) -> None:
        self.x = b""  # bytes of the state the buffers hold (b"": none)
        self.phi = np.zeros(group.nphi)
        self.Phi = np.zeros((group.nphi, 2 * group.nv))
        self.has_value = False
        self.has_jacobian = False
        self.active: list[np.ndarray | None] = [None] * len(group.features)  # rows a gated feature wrote (None: all)


class FeatureGroup:
    """Features shared by several residuals of a knot, each evaluated once per point.

    The stacked values phi and Jacobians Phi live in a :class:`FeatureGroupData`
    attached to the Pinocchio data (``pin_data._wbc_feature_groups[group]``), so
    the group itself stays stateless: every knot (Pinocchio data) has its own
    buffers, and they are valid for the state x they were computed at (a new x
    recomputes them; the kinematics contract makes the Pinocchio data a function
    of x). Frame-velocity features share one ``computeForwardKinematicsDerivatives``.
    """

    _ATTR = "_wbc_feature_groups"

    def __init__(self, features) -> None:
        self.features = tuple(features)
        if not self.features:
            raise ValueError("FeatureGroup needs at least one feature")
        if len({id(f) for f in self.features}) != len(self.features):
            raise ValueError("FeatureGroup: a feature is listed twice")
        self.nv = self.features[0].nv
        self.slices: dict[int, slice] = {}
        offset = 0
        self._slices = []
        for f in self.features:
            s = slice(offset, offset + f.size)
            self.slices[id(f)] = s
            self._slices.append(s)
            offset += f.size
        self.nphi = offset
        self.index = {id(f): k for k, f in enumerate(self.features)}

    def __contains__(self, feature: Feature) -> bool:
        return id(feature) in self.index

    def rows(self, feature: Feature) -> slice:
        """Rows of a feature in the stacked phi."""
        return self.slices[id(feature)]

    def data(self, pin_data: pin.Data, x: np.ndarray) -> FeatureGroupData:
        """This group's buffers on ``pin_data``, invalidated when x changed."""
        store = getattr(pin_data, self._ATTR, None)
        if store is None:
            store = {}
            setattr(pin_data, self._ATTR, store)
        gd = store.get(self)
        if gd is None:
            gd = store[self] = FeatureGroupData(self, x.shape[0])
        key = np.ascontiguousarray(x, dtype=float).tobytes()  # exact equality, ~10x cheaper than array_equal
        if gd.x != key:
            gd.x = key
            gd.has_value = gd.has_jacobian = False
        return gd

    def values(self, pin_data: pin.Data, x: np.ndarray) -> FeatureGroupData:
        gd = self.data(pin_data, x)
        if not gd.has_value:
            phi = gd.phi
            for f, s in zip(self.features, self._slices, strict=True):
                f.value(pin_data, x, phi[s])
            gd.has_value = True
        return gd

    def jacobians(self, pin_data: pin.Data, x: np.ndarray) -> FeatureGroupData:
        gd = self.data(pin_data, x)
        if not gd.has_jacobian:
            Phi = gd.Phi  # noqa: N806
            fkd = False
            for k, (f, s) in enumerate(zip(self.features, self._slices, strict=True)):
                if isinstance(f, FrameLinearVelocity):
                    f.jacobian(pin_data, x, Phi[s], derivatives_ready=fkd)
                    fkd = True
                else:
                    f.jacobian(pin_data, x, Phi[s])
                active = getattr(f, "active_rows", None)
                gd.active[k] = None if active is None else active().copy()
            gd.has_jacobian = True
        return gd
