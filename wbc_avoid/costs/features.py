"""Kinematic features of a knot: the quantities symbolic residuals are written in.

A :class:`Feature` reads one quantity phi (a small vector) from a Pinocchio data
that fulfils the :mod:`wbc_avoid.kinematics` contract, and its Jacobian
Phi = d phi / d(dx) (size x ndx, tangent of x = (q, v): the first nv columns
are the configuration part, the last nv the velocity part). Features are
stateless; they write into arrays the caller owns.

Residuals built on features (:mod:`wbc_avoid.costs.symbolic`) get r_x by the
chain rule ``Rx = (dr/dphi) Phi``.

Features that depend on the control (``uses_u``, e.g. :class:`ContactForces`, the
knot's contact forces) also give ``Phi_u = d phi / du`` (size x nu,
:meth:`Feature.jacobian_u`); the residual then adds ``(dr/dphi) Phi_u`` to ``Ru``.
They read what the knot computed at (x, u) (the knot's data, reached from the
Pinocchio data, see :data:`wbc_avoid.dynamics.integrated.KNOT_ATTR`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import pinocchio as pin

from . import CostConfigError

__all__ = [
    "KNOT_ATTR",
    "CenterOfMass",
    "ContactForces",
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
        uses_u: the quantity depends on the control (then :meth:`jacobian_u` gives d phi / du).
    """

    uses_v: bool = False
    uses_u: bool = False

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

    def jacobian_u(self, pin_data: pin.Data, x: np.ndarray, out: np.ndarray) -> None:  # noqa: B027
        """Write d phi / du into ``out`` (size, nu); a feature that does not use u leaves it untouched (zero)."""

    def expression(self, kin):
        """phi (size) as a CasADi expression of a :class:`~wbc_avoid.costs.symbolic_kinematics.SymbolicKinematics`
        (the compiled knot, :mod:`wbc_avoid.costs.compiled_knot`); NotImplementedError for a feature
        without one (its terms stay on the Pinocchio path)."""
        raise NotImplementedError(f"{type(self).__name__} has no symbolic form")


class FramePosition(Feature):
    """World position [m] of a frame: J = (R J_local)[:3] (world-aligned linear Jacobian)."""

    def __init__(self, name: str, model: pin.Model, frame_id: int) -> None:
        super().__init__(name, 3, model)
        self.frame_id = int(frame_id)

    def value(self, pin_data, x, out):
        out[:] = pin_data.oMf[self.frame_id].translation

    def expression(self, kin):
        return kin.frame_placement(self.frame_id)[1]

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

    def expression(self, kin):
        return kin.frame_placement(self.frame_id)[0][:, self.axis]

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

    def expression(self, kin):
        return kin.com()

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

    def expression(self, kin):
        return kin.com_velocity()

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

    def expression(self, kin):
        return kin.frame_velocity(self.frame_id)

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
        self._eye = np.eye(self.size)

    def value(self, pin_data, x, out):
        out[:] = x[7 : self.nq]

    def expression(self, kin):
        return kin.q_joints

    def jacobian(self, pin_data, x, out):
        out[:, 6 : self.nv] = self._eye


class JointVelocities(Feature):
    """Actuated joint velocities v[6:] [rad/s] of a free-flyer model: J = [0 0 I]."""

    uses_v = True

    def __init__(self, name: str, model: pin.Model) -> None:
        super().__init__(name, model.nv - 6, model)
        self._eye = np.eye(self.size)

    def value(self, pin_data, x, out):
        out[:] = x[self.nq + 6 :]

    def expression(self, kin):
        return kin.v[6:]

    def jacobian(self, pin_data, x, out):
        out[:, self.nv + 6 :] = self._eye


KNOT_ATTR = "_wbc_knot"
"""Attribute of a knot's Pinocchio data holding the knot's data (same value as
:data:`wbc_avoid.dynamics.integrated.KNOT_ATTR`; not imported to keep the costs
independent of the dynamics package)."""


class ContactForces(Feature):
    """Contact wrenches of a knot at the given contact frames: 6 per frame, force [N] then torque [N m],
    in the LOCAL contact frame, acting on the robot (what the knot's contact dynamics computed at (x, u)).

    Read from the knot's data (``pin_data._wbc_knot``, see :mod:`wbc_avoid.dynamics.integrated`):
    ``forces`` for the value, ``dforces_dx`` / ``dforces_du`` for the Jacobians. Only on the running
    knots of an :class:`~wbc_avoid.dynamics.integrated.IntegratedActionModel` whose contacts include
    ``frames``; a terminal knot (u None) has no forces and raises :class:`CostConfigError`.
    """

    uses_v = True  # forces depend on the velocity (Coriolis, PD damping)
    uses_u = True

    def __init__(self, name: str, model: pin.Model, frames) -> None:
        if isinstance(frames, str | int | np.integer):
            frames = (frames,)
        ids = []
        for f in frames:
            if isinstance(f, str):
                if not model.existFrame(f):
                    raise CostConfigError(f"{name}: unknown frame {f!r}")
                f = model.getFrameId(f)
            if not 0 <= int(f) < model.nframes:
                raise CostConfigError(f"{name}: frame id {f} out of range")
            ids.append(int(f))
        if not ids or len(set(ids)) != len(ids):
            raise CostConfigError(f"{name}: give one or more distinct contact frames, got {frames!r}")
        super().__init__(name, 6 * len(ids), model)
        self.frame_ids = tuple(ids)
        self._rows: dict[tuple[int, ...], slice | np.ndarray] = {}  # knot contact frames -> rows of its forces

    def _knot(self, pin_data: pin.Data):
        """(knot data, rows of this feature in the knot's forces)."""
        knot = getattr(pin_data, KNOT_ATTR, None)
        if knot is None:
            raise CostConfigError(
                f"{self.name}: contact forces are read from a knot of an IntegratedActionModel; this Pinocchio data belongs to no knot"
            )
        if not knot.has_forces:
            raise CostConfigError(
                f"{self.name}: the knot has no contact forces (terminal knot, u is None); "
                "contact-force costs can only be used on running knots"
            )
        rows = self._rows.get(knot.contact_frames)
        if rows is None:
            contacts = knot.contact_frames
            missing = [f for f in self.frame_ids if f not in contacts]
            if missing:
                names = [self.model.frames[f].name for f in missing]
                raise CostConfigError(f"{self.name}: frames {names} are not contacts of this knot")
            idx = np.concatenate([np.arange(6 * contacts.index(f), 6 * contacts.index(f) + 6) for f in self.frame_ids])
            contiguous = np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size))
            rows = self._rows[knot.contact_frames] = slice(int(idx[0]), int(idx[0]) + idx.size) if contiguous else idx
        return knot, rows

    def value(self, pin_data, x, out):
        knot, rows = self._knot(pin_data)
        out[:] = knot.forces[rows]

    def jacobian(self, pin_data, x, out):
        knot, rows = self._knot(pin_data)
        out[:] = knot.dforces_dx[rows]

    def jacobian_u(self, pin_data, x, out):
        knot, rows = self._knot(pin_data)
        out[:] = knot.dforces_du[rows]


class FeatureGroupData:
    """Stacked values and Jacobians of a :class:`FeatureGroup` at one point, stored on the Pinocchio data."""

    __slots__ = ("x", "stamp", "phi", "Phi", "Phi_u", "has_value", "has_jacobian", "active", "fused", "fused_r", "fused_rx")

    def __init__(self, group: FeatureGroup, nx: int) -> None:
        self.x = b""  # bytes of the state (and, for a group using u, the control) the buffers hold (b"": none)
        self.stamp = -1  # the group's stamp the buffers were computed at (see FeatureGroup.invalidate)
        self.phi = np.zeros(group.nphi)
        self.Phi = np.zeros((group.nphi, 2 * group.nv))
        self.Phi_u: np.ndarray | None = None  # d phi / du (nphi x nu) of a group using u, allocated at first use
        self.has_value = False
        self.has_jacobian = False
        self.active: list[np.ndarray | None] = [None] * len(group.features)  # rows a gated feature wrote (None: all)
        # Fused evaluation of the group's symbolic residuals (wbc_avoid.costs.symbolic): its buffers
        # (None until first used) and whether they hold r / Rx at this point.
        self.fused = None
        self.fused_r = False
        self.fused_rx = False


class FeatureGroup:
    """Features shared by several residuals of a knot, each evaluated once per point.

    The stacked values phi and Jacobians Phi live in a :class:`FeatureGroupData`
    attached to the Pinocchio data (``pin_data._wbc_feature_groups[group]``), so
    the group itself stays stateless: every knot (Pinocchio data) has its own
    buffers, and they are valid for the state x they were computed at (a new x
    recomputes them; the kinematics contract makes the Pinocchio data a function
    of x). Frame-velocity features share one ``computeForwardKinematicsDerivatives``.
    A group with a feature that uses u (``uses_u``) keys its buffers by (x, u) and
    also stacks ``Phi_u`` (nphi x nu; zero rows for the features that do not use u).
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
        self.uses_u = any(f.uses_u for f in self.features)
        self.uses_v = any(f.uses_v for f in self.features)
        self.members: list = []  # symbolic residuals over this group (they register themselves)
        self.fused = None  # their fused evaluator (wbc_avoid.costs.symbolic), built at first use
        self.stamp = 0

    def invalidate(self) -> None:
        """Mark every buffer of this group stale (a feature's model parameter, e.g. the obstacle, or a residual parameter changed)."""
        self.stamp += 1

    def __contains__(self, feature: Feature) -> bool:
        return id(feature) in self.index

    def rows(self, feature: Feature) -> slice:
        """Rows of a feature in the stacked phi."""
        return self.slices[id(feature)]

    def data(self, pin_data: pin.Data, x: np.ndarray, u: np.ndarray | None = None) -> FeatureGroupData:
        """This group's buffers on ``pin_data``, invalidated when x (or, for a group using u, u) changed."""
        store = getattr(pin_data, self._ATTR, None)
        if store is None:
            store = {}
            setattr(pin_data, self._ATTR, store)
        gd = store.get(self)
        if gd is None:
            gd = store[self] = FeatureGroupData(self, x.shape[0])
        key = np.ascontiguousarray(x, dtype=float).tobytes()  # exact equality, ~10x cheaper than array_equal
        if self.uses_u:
            key += b"u" if u is None else b"u" + np.ascontiguousarray(u, dtype=float).tobytes()
        if gd.x != key or gd.stamp != self.stamp:
            gd.x = key
            gd.stamp = self.stamp
            gd.has_value = gd.has_jacobian = gd.fused_r = gd.fused_rx = False
        return gd

    def values(self, pin_data: pin.Data, x: np.ndarray, u: np.ndarray | None = None) -> FeatureGroupData:
        gd = self.data(pin_data, x, u)
        if not gd.has_value:
            phi = gd.phi
            for f, s in zip(self.features, self._slices, strict=True):
                f.value(pin_data, x, phi[s])
            gd.has_value = True
        return gd

    def jacobians(self, pin_data: pin.Data, x: np.ndarray, u: np.ndarray | None = None) -> FeatureGroupData:
        """Stacked Phi (and, for a group using u and a given u, Phi_u) at (x, u)."""
        gd = self.data(pin_data, x, u)
        if not gd.has_jacobian:
            if self.uses_u and u is not None:
                if gd.Phi_u is None or gd.Phi_u.shape[1] != u.shape[0]:
                    gd.Phi_u = np.zeros((self.nphi, u.shape[0]))
                for f, s in zip(self.features, self._slices, strict=True):
                    if f.uses_u:
                        f.jacobian_u(pin_data, x, gd.Phi_u[s])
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
