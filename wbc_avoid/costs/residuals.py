"""Residuals r(x, u) of cost terms and their Jacobians in the tangent space of the state.

A :class:`Residual` is stateless; :meth:`Residual.create_data` returns a
:class:`ResidualData` with preallocated ``r`` (nr), ``Rx`` (nr x ndx) and
``Ru`` (nr x nu). ``Rx`` is d r / d(dx) where x ⊕ dx perturbs the state in its
tangent space: for a multibody state its first nv columns are the configuration
part (q ⊕ dq, Pinocchio's ``integrate``) and its last nv columns the velocity
part, so velocity-dependent residuals fit the same interface.

Contract (see :mod:`wbc_avoid.kinematics`): before ``calc`` the caller has run
``update_kinematics(model, pin_data, q, v)``; before ``calc_diff`` also
``update_kinematics_derivatives(model, pin_data, q)``, and ``calc`` at the same
point. Residuals read ``pin_data`` and never recompute kinematics.

A residual's ``kinematics`` tells which of those quantities it reads (see
:mod:`wbc_avoid.kinematics`): ``"none"``, ``"position"`` (placements, CoM position,
Jacobians) or ``"velocity"`` (the default, also velocities). A knot whose residuals all
read at most positions may skip the joint velocities; :func:`kinematic_level` trusts a
declaration only on the residual's own class (a subclass that does not declare it again
counts as ``"velocity"``). A residual may also declare ``frames``, the ids of the frames
whose placement it reads (:func:`kinematic_frames`, same rule); at the ``"position"`` level
only the declared frames' ``oMf`` are then updated.

Entries of ``Rx``/``Ru`` a residual does not depend on stay zero: they are zero
when the data is created and no residual writes them.

Knot parameters. What a knot's residual reads besides (x, u) and the kinematics and that changes
from one knot and one replan to the next (the obstacle centre predicted at the knot, the
:data:`OBSTACLE` parameter) is a *knot parameter*: a residual declares the ones it reads in
``knot_parameters`` (name -> size) and takes their values through
:meth:`Residual.set_knot_parameter`, the one way in. A
:class:`~wbc_avoid.costs.cost_sum.CostSum` forwards a parameter to every term that reads it, a
knot to its costs, and :meth:`ShootingProblem.set_knot_parameter
<wbc_avoid.solvers.problem.ShootingProblem.set_knot_parameter>` sets a value per knot (and voids
the problem's evaluations). Like Crocoddyl's references, the value is held by the knot's residual
object, which each knot owns.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError, finite_vector
from ..kinematics import NONE, POSITION, VELOCITY, free_flyer_model, has_free_flyer_prefix, highest_level
from ..state import StateMultibody
from . import CostConfigError

__all__ = [
    "OBSTACLE",
    "CoMPositionResidual",
    "ControlResidual",
    "FramePlacementData",
    "FramePlacementResidual",
    "FrameTranslationResidual",
    "LinearStateData",
    "LinearStateResidual",
    "Residual",
    "ResidualData",
    "StateResidual",
    "kinematic_frames",
    "kinematic_level",
    "kinematic_needs",
]

OBSTACLE = "obstacle"
"""Name of the knot parameter that is the obstacle centre [m] (world frame, 3) predicted at the knot."""


class ResidualData:
    """Preallocated residual ``r`` (nr), ``Rx`` (nr x ndx) and ``Ru`` (nr x nu)."""

    __slots__ = ("r", "Rx", "Ru")

    def __init__(self, nr: int, ndx: int, nu: int) -> None:
        self.r = np.zeros(nr)
        self.Rx = np.zeros((nr, ndx))
        self.Ru = np.zeros((nr, nu))


class Residual(ABC):
    """A residual r(x, u) of size ``nr`` on a state with tangent size ``ndx`` and ``nu`` controls.

    Attributes:
        nr, ndx, nu: sizes.
        uses_x: r depends on x (else ``Rx`` is zero and never written).
        uses_u: r depends on u (else ``Ru`` is zero and never written); such a
            residual cannot be evaluated at a terminal knot (``u=None``).
        uses_v: whether the velocity columns of ``Rx`` (the last ndx/2, multibody
            state) can be nonzero. ``None`` (default): not declared, a
            :class:`~wbc_avoid.costs.cost_sum.CostSum` then assumes they can, except
            for the library's kinematic residuals and symbolic residuals whose
            features do not use v. ``False`` lets the sum touch only the
            configuration block of Lxx for this term; a subclass whose
            ``calc_diff`` writes velocity columns must not declare ``False``.
        kinematics: the Pinocchio quantities ``calc``/``calc_diff`` read (module docstring):
            ``"none"``, ``"position"`` or ``"velocity"`` (default); see :func:`kinematic_level`.
        frames: ids of the frames whose ``oMf`` it reads, or None (default: any frame); see
            :func:`kinematic_frames`.
        knot_parameters: the knot parameters it reads, name -> size (module docstring; default
            none), set with :meth:`set_knot_parameter`.
    """

    knot_parameters: Mapping[str, int] = MappingProxyType({})
    uses_x: bool = True
    uses_u: bool = False
    uses_v: bool | None = None
    kinematics: str = VELOCITY
    frames: tuple[int, ...] | None = None

    def __init__(self, nr: int, ndx: int, nu: int) -> None:
        for name, size in (("nr", nr), ("ndx", ndx), ("nu", nu)):
            if int(size) != size or size < (1 if name == "nr" else 0):
                raise CostConfigError(f"{type(self).__name__}: bad size {name}={size!r}")
        self.nr, self.ndx, self.nu = int(nr), int(ndx), int(nu)

    def create_data(self) -> ResidualData:
        """New data with zeroed buffers."""
        return ResidualData(self.nr, self.ndx, self.nu)

    @abstractmethod
    def calc(self, rdata: ResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        """Fill ``rdata.r`` at (x, u)."""

    @abstractmethod
    def calc_diff(self, rdata: ResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        """Fill ``rdata.Rx`` (tangent of x) and ``rdata.Ru``; ``calc`` ran at the same point."""

    def set_knot_parameter(self, name: str, value) -> None:
        """Set the value of the knot parameter ``name`` (one of ``knot_parameters``) this residual
        reads; InvalidInputError for a name it does not read or a value of the wrong size or not finite."""
        size = self.knot_parameters.get(name)
        if size is None:
            raise InvalidInputError(f"{type(self).__name__} reads no knot parameter {name!r} (it reads {sorted(self.knot_parameters)})")
        self._set_knot_parameter(name, finite_vector(value, size, f"{type(self).__name__}: knot parameter {name!r}"))

    def _set_knot_parameter(self, name: str, value: np.ndarray) -> None:
        """Take the checked value (a float vector of the declared size) of a declared knot
        parameter: the hook of :meth:`set_knot_parameter`, which a residual with
        ``knot_parameters`` implements (a :class:`~wbc_avoid.costs.cost_sum.CostSum` calls it
        after checking the value once for all its terms)."""
        raise NotImplementedError(f"{type(self).__name__} declares knot parameters but does not take them")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(nr={self.nr}, ndx={self.ndx}, nu={self.nu})"


def kinematic_level(res: Residual) -> str:
    """The kinematic level ``res`` needs: its ``kinematics`` when set on the instance or declared by
    its own class (not only inherited), else ``"velocity"``."""
    level = getattr(res, "__dict__", {}).get("kinematics")
    if level is None:
        level = type(res).__dict__.get("kinematics", VELOCITY)
    return level if level in (NONE, POSITION, VELOCITY) else VELOCITY


def kinematic_frames(res: Residual) -> tuple[int, ...] | None:
    """The frames whose placement ``res`` reads: its ``frames`` when set on the instance or declared
    by its own class (not only inherited), else None (any frame)."""
    frames = getattr(res, "__dict__", {}).get("frames")
    if frames is None:
        if "frames" not in type(res).__dict__:
            return None
        frames = res.frames
    return None if frames is None else tuple(int(f) for f in frames)


def kinematic_needs(residuals) -> tuple[str, tuple[int, ...] | None]:
    """What these residuals read together: ``(level, frames)``, the highest :func:`kinematic_level`
    (``"none"`` for no residual) and the union of their :func:`kinematic_frames` (None: any frame;
    residuals of level ``"none"`` read no frame)."""
    residuals = list(residuals)
    levels = [kinematic_level(r) for r in residuals]
    frames: set[int] | None = set()
    for r, level in zip(residuals, levels, strict=True):
        if level == NONE:
            continue
        f = kinematic_frames(r)
        if f is None:
            frames = None
            break
        frames.update(f)
    return highest_level(levels), None if frames is None else tuple(sorted(frames))


def link_revisions(part, revisions) -> None:
    """Record that the sums with these :class:`~wbc_avoid.costs.cost_sum.Revision` hold ``part``, a
    residual or a :class:`~wbc_avoid.costs.norms.Norm` of one of their terms (an edit of the
    residual's frame, or of the norm's kind or parameters, moves their ``structure`` count)."""
    if revisions:
        held = getattr(part, "_revisions", None)
        if held is None:
            held = part._revisions = []
        held.extend(revisions)


def unlink_revisions(part, revisions) -> None:
    """Undo one :func:`link_revisions` of each of these revisions."""
    held = getattr(part, "_revisions", [])
    for r in revisions:
        held.remove(r)


def _frame_id_property() -> property:
    """``frame_id`` of a frame residual: validated, and an edit (the cost sums' cached kinematic
    needs, which list the frames, are refreshed)."""

    def get(self) -> int:
        return self._frame_id

    def set(self, value: int | str) -> None:
        self._frame_id = _frame(self.model, value, type(self).__name__)
        for r in self.__dict__.get("_revisions", ()):  # the sums holding it re-read their kinematic needs
            r.structure += 1

    return property(get, set, doc="Id of the frame (a name is looked up).")


def _vec(value: np.ndarray, size: int, what: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (size,):
        raise InvalidInputError(f"{what} must have shape ({size},), got {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{what} holds non-finite values")
    return arr


def _frame(model: pin.Model, frame: int | str, who: str) -> int:
    if isinstance(frame, str):
        if not model.existFrame(frame):
            raise CostConfigError(f"{who}: unknown frame {frame!r}")
        return int(model.getFrameId(frame))
    if not 0 <= int(frame) < model.nframes:
        raise CostConfigError(f"{who}: frame id {frame} out of range [0, {model.nframes})")
    return int(frame)


# ----------------------------------------------------------------------- state
class StateResidual(Residual):
    """r = x ⊖ x_ref = ``state.diff(x_ref, x)`` (ndx), Rx = d diff / d x (Crocoddyl's convention).

    For a multibody state: configuration difference [m, rad] then velocity
    difference [m/s, rad/s].
    """

    kinematics = NONE
    frames = ()

    def __init__(self, state, x_ref: np.ndarray, nu: int) -> None:
        super().__init__(state.ndx, state.ndx, nu)
        self.state = state
        # For a multibody state Rx = [[dDifference(q_ref, q, ARG1), 0], [0, I]]: only the
        # configuration block varies (the constant identity is written once into the data).
        self._multibody = type(state) is StateMultibody
        # Free flyer + 1-dof joints: dDifference is the identity (written once) but for its leading
        # 6 x 6 block, that of the lone free flyer.
        self._ff = free_flyer_model() if self._multibody and has_free_flyer_prefix(state.model) else None
        self.x_ref = x_ref

    @property
    def x_ref(self) -> np.ndarray:
        """Reference state (nx)."""
        return self._x_ref

    @x_ref.setter
    def x_ref(self, value: np.ndarray) -> None:
        self._x_ref = _vec(value, self.state.nx, "x_ref")
        if self._multibody:
            self._q_ref = self._x_ref[: self.state.nq]
            self._v_ref = self._x_ref[self.state.nq :]
            self._q_ref_ff = self._x_ref[:7]

    def create_data(self) -> ResidualData:
        data = super().create_data()
        if self._multibody:
            nv = self.state.nv
            data.Rx[nv:, nv:] = np.eye(nv)  # d(v - v_ref)/dv: constant, written once
            if self._ff is not None:
                data.Rx[6:nv, 6:nv] = np.eye(nv - 6)  # the 1-dof joints' block of dDifference
        return data

    def calc(self, rdata, x, u, pin_data) -> None:
        if self._multibody:
            st = self.state
            nq, nv = st.nq, st.nv
            rdata.r[:nv] = pin.difference(st.model, self._q_ref, x[:nq])
            np.subtract(x[nq:], self._v_ref, out=rdata.r[nv:])
        else:
            rdata.r[:] = self.state.diff(self._x_ref, x)

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        if self._ff is not None:
            rdata.Rx[:6, :6] = pin.dDifference(self._ff, self._q_ref_ff, x[:7], pin.ARG1)
        elif self._multibody:
            st = self.state
            rdata.Rx[: st.nv, : st.nv] = pin.dDifference(st.model, self._q_ref, x[: st.nq], pin.ARG1)
        else:
            rdata.Rx[:] = self.state.Jdiff(self._x_ref, x)[1]


class LinearStateData(ResidualData):
    """:class:`ResidualData` plus the data of the inner state difference."""

    __slots__ = ("difference",)

    def __init__(self, nr: int, ndx: int, nu: int, difference: ResidualData) -> None:
        super().__init__(nr, ndx, nu)
        self.difference = difference


class LinearStateResidual(Residual):
    """r = S (x ⊖ x_ref) + s (nr = rows of S), Rx = S d(x ⊖ x_ref)/dx.

    With the quadratic norm (0.5 rᵀr) it is the quadratic model of a value function around
    x_ref, 0.5 dxᵀ SᵀS dx + sᵀS dx + const: :meth:`from_value` builds it from a Hessian Vxx
    and gradient Vx (tangent coordinates of x_ref, the units of :class:`StateResidual`'s
    difference), as a terminal cost standing for the cost-to-go past the horizon.
    """

    kinematics = NONE
    frames = ()

    def __init__(self, state, x_ref: np.ndarray, S: np.ndarray, s: np.ndarray, nu: int) -> None:  # noqa: N803
        S = np.array(S, dtype=float)  # noqa: N806
        if S.ndim != 2 or S.shape[1] != state.ndx or S.shape[0] < 1:
            raise CostConfigError(f"LinearStateResidual: S must be (nr, {state.ndx}), got shape {S.shape}")
        s = np.array(s, dtype=float).reshape(-1)
        if s.shape != (S.shape[0],):
            raise CostConfigError(f"LinearStateResidual: s must have {S.shape[0]} entries, got {s.shape[0]}")
        if not (np.all(np.isfinite(S)) and np.all(np.isfinite(s))):
            raise CostConfigError("LinearStateResidual: S and s must be finite")
        super().__init__(S.shape[0], state.ndx, nu)
        self.difference = StateResidual(state, x_ref, nu)
        self.S, self.s = S, s

    @classmethod
    def from_value(cls, state, x_ref: np.ndarray, Vxx: np.ndarray, Vx: np.ndarray, nu: int) -> LinearStateResidual:  # noqa: N803
        """The residual whose quadratic norm is 0.5 dxᵀ Vxx dx + Vxᵀ dx + const, dx = x ⊖ x_ref.

        Vxx must be symmetric positive semi-definite (eigenvalues below -1e-9 of the largest are
        refused, smaller negative ones are rounding and count as 0). Along Vxx's null space the
        gradient cannot be represented and is dropped.
        """
        Vxx = np.asarray(Vxx, dtype=float)  # noqa: N806
        Vx = np.asarray(Vx, dtype=float).reshape(-1)  # noqa: N806
        n = state.ndx
        if Vxx.shape != (n, n) or Vx.shape != (n,):
            raise CostConfigError(f"LinearStateResidual.from_value: Vxx must be ({n}, {n}) and Vx ({n},), got {Vxx.shape} and {Vx.shape}")
        if not (np.all(np.isfinite(Vxx)) and np.all(np.isfinite(Vx))):
            raise CostConfigError("LinearStateResidual.from_value: Vxx and Vx must be finite")
        if not np.allclose(Vxx, Vxx.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(Vxx).max()))):
            raise CostConfigError("LinearStateResidual.from_value: Vxx must be symmetric")
        lam, U = np.linalg.eigh(0.5 * (Vxx + Vxx.T))  # noqa: N806
        top = max(float(lam.max()), 0.0)
        if lam.min() < -1e-9 * top:
            raise CostConfigError(f"LinearStateResidual.from_value: Vxx has a negative eigenvalue {lam.min():.3g} (largest {top:.3g})")
        keep = lam > 1e-12 * top if top > 0 else np.zeros(n, dtype=bool)
        if not np.any(keep):
            raise CostConfigError("LinearStateResidual.from_value: Vxx is zero")
        root = np.sqrt(lam[keep])
        S = root[:, None] * U[:, keep].T  # noqa: N806  SᵀS = Vxx
        s = (U[:, keep].T @ Vx) / root  # Sᵀs = Vx on Vxx's range
        return cls(state, x_ref, S, s, nu)

    @property
    def x_ref(self) -> np.ndarray:
        """Reference state (nx)."""
        return self.difference.x_ref

    def create_data(self) -> LinearStateData:
        return LinearStateData(self.nr, self.ndx, self.nu, self.difference.create_data())

    def calc(self, rdata, x, u, pin_data) -> None:
        d = rdata.difference
        self.difference.calc(d, x, u, pin_data)
        np.matmul(self.S, d.r, out=rdata.r)
        rdata.r += self.s

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        d = rdata.difference
        self.difference.calc_diff(d, x, u, pin_data)
        np.matmul(self.S, d.Rx, out=rdata.Rx)


# --------------------------------------------------------------------- control
class ControlResidual(Residual):
    """r = u − u_ref (nu), Ru = I. Needs u: not allowed at a terminal knot.

    Args:
        nu: control dimension.
        u_ref: reference control (default zeros), in the controls' units.
        ndx: tangent size of the state (``Rx`` stays zero).
    """

    uses_x = False
    uses_u = True
    kinematics = NONE
    frames = ()

    def __init__(self, nu: int, u_ref: np.ndarray | None = None, *, ndx: int) -> None:
        if nu < 1:
            raise CostConfigError(f"ControlResidual needs nu >= 1, got {nu}")
        super().__init__(nu, ndx, nu)
        self.u_ref = np.zeros(nu) if u_ref is None else u_ref

    @property
    def u_ref(self) -> np.ndarray:
        """Reference control (nu)."""
        return self._u_ref

    @u_ref.setter
    def u_ref(self, value: np.ndarray) -> None:
        self._u_ref = _vec(value, self.nu, "u_ref")

    def create_data(self) -> ResidualData:
        data = super().create_data()
        data.Ru[:] = np.eye(self.nu)  # constant: written once
        return data

    def calc(self, rdata, x, u, pin_data) -> None:
        if u is None:
            raise CostConfigError("ControlResidual needs u; it cannot be part of a terminal cost")
        np.subtract(u, self._u_ref, out=rdata.r)

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        if u is None:
            raise CostConfigError("ControlResidual needs u; it cannot be part of a terminal cost")


# ------------------------------------------------------------------ kinematics
class CoMPositionResidual(Residual):
    """r = com − ref [m] (3) from ``pin_data.com[0]``; Rx = [Jcom, 0]."""

    kinematics = POSITION
    frames = ()

    def __init__(self, model: pin.Model, ref: np.ndarray, nu: int) -> None:
        super().__init__(3, 2 * model.nv, nu)
        self.model = model
        self.ref = ref

    @property
    def ref(self) -> np.ndarray:
        """Reference CoM position in the world [m]."""
        return self._ref

    @ref.setter
    def ref(self, value: np.ndarray) -> None:
        self._ref = _vec(value, 3, "CoM reference")

    def calc(self, rdata, x, u, pin_data) -> None:
        np.subtract(pin_data.com[0], self._ref, out=rdata.r)

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        rdata.Rx[:, : self.model.nv] = pin_data.Jcom


class FrameTranslationResidual(Residual):
    """r = oMf.translation − ref [m] (3); Rx = [R J_local[:3], 0], R = oMf.rotation (the LOCAL_WORLD_ALIGNED Jacobian's linear rows).

    Pinocchio's LOCAL Jacobian gives the frame's linear velocity in the frame's
    axes; rotating by R expresses it in the world, where ``ref`` lives.
    """

    kinematics = POSITION
    frame_id = _frame_id_property()

    @property
    def frames(self) -> tuple[int, ...]:
        """The frame whose placement it reads."""
        return (self.frame_id,)

    def __init__(self, model: pin.Model, frame_id: int | str, ref: np.ndarray, nu: int) -> None:
        super().__init__(3, 2 * model.nv, nu)
        self.model = model
        self.frame_id = _frame(model, frame_id, type(self).__name__)
        self.ref = ref

    @property
    def ref(self) -> np.ndarray:
        """Reference frame position in the world [m]."""
        return self._ref

    @ref.setter
    def ref(self, value: np.ndarray) -> None:
        self._ref = _vec(value, 3, "frame translation reference")

    def calc(self, rdata, x, u, pin_data) -> None:
        np.subtract(pin_data.oMf[self.frame_id].translation, self._ref, out=rdata.r)

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        # R J_local[:3] is the linear part of the LOCAL_WORLD_ALIGNED Jacobian
        rdata.Rx[:, : self.model.nv] = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)[:3]


class FramePlacementData(ResidualData):
    """Residual data plus the relative placement ``rMf = ref⁻¹ oMf`` of the last ``calc``."""

    __slots__ = ("rMf",)

    def __init__(self, nr: int, ndx: int, nu: int) -> None:
        super().__init__(nr, ndx, nu)
        self.rMf = pin.SE3.Identity()


class FramePlacementResidual(Residual):
    """r = log6(ref⁻¹ oMf) (6: linear [m] then angular [rad]); Rx = [Jlog6(ref⁻¹ oMf) J_local, 0]."""

    kinematics = POSITION
    frame_id = _frame_id_property()

    @property
    def frames(self) -> tuple[int, ...]:
        """The frame whose placement it reads."""
        return (self.frame_id,)

    def __init__(self, model: pin.Model, frame_id: int | str, ref: pin.SE3, nu: int) -> None:
        super().__init__(6, 2 * model.nv, nu)
        self.model = model
        self.frame_id = _frame(model, frame_id, type(self).__name__)
        self.ref = ref

    @property
    def ref(self) -> pin.SE3:
        """Reference placement of the frame in the world."""
        return self._ref

    @ref.setter
    def ref(self, value: pin.SE3) -> None:
        if not isinstance(value, pin.SE3):
            raise InvalidInputError(f"frame placement reference must be a pinocchio.SE3, got {type(value).__name__}")
        self._ref = pin.SE3(value)
        self._ref_inv = self._ref.inverse()

    def create_data(self) -> FramePlacementData:
        return FramePlacementData(self.nr, self.ndx, self.nu)

    def calc(self, rdata, x, u, pin_data) -> None:
        rdata.rMf = self._ref_inv * pin_data.oMf[self.frame_id]
        rdata.r[:] = pin.log6(rdata.rMf).vector

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        J = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL)
        rdata.Rx[:, : self.model.nv] = pin.Jlog6(rdata.rMf) @ J
