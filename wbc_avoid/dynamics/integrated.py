r"""One knot of a whole-body OCP: contact dynamics + actuation + semi-implicit Euler step + costs.

Discrete step over ``dt`` (semi-implicit / symplectic Euler on the manifold)::

    v+ = v + dt a,        q+ = q ⊕ dt v+

Implicit PD
-----------
With PD actuation the joint torque is evaluated along the step with the θ-method
(``pd_theta``; θ = 1, the default, is the end of the step):

    tau_j = Kp (u - q_j - θ dt v_j+) - Kd ((1 - θ) v_j + θ v_j+),   v_j+ = v_j + dt a_j,

which, substituting, is

    tau_j = [Kp (u - q_j - θ dt v_j) - Kd v_j] - θ (dt Kd + dt² Kp) a_j .

The last term is linear in the acceleration, so it moves to the left-hand side
of M a + h = S tau + J^T lambda:

    (M + S diag(θ (dt Kd + dt² Kp)) S^T) a + h = S tau_e + J^T lambda,
    tau_e = Kp (u - q_j - θ dt v_j) - Kd v_j .

That is exactly the (contact) forward dynamics of a copy of the model whose
joint ``armature`` is increased by θ (dt Kd + dt² Kp) on the actuated dofs, driven
by the explicit torque tau_e. Pinocchio's analytical derivatives of that model
(w.r.t. q, v, tau) chained with the diagonal derivatives of tau_e (d/dq_j =
-Kp, d/dv_j = -(θ dt Kp + Kd), d/du = Kp) are the exact derivatives of the
implicit step. For a joint PD alone (q+ = q + dt v+) the step is unconditionally
stable for θ >= 1/2 (at the ankles kv dt / I is far above the explicit-Euler limit
of 2). θ = 1 (backward Euler in the PD) damps the fast servo response numerically:
after one 15 ms knot a light joint moves at 0.7-0.8 of MuJoCo's velocity;
θ = 1/2 (trapezoidal) is second-order accurate and matches it within a few
per cent (``python benchmarks/pd_step_fidelity.py --theta 1 0.5``). Torque
actuation adds no armature (plain semi-implicit Euler).

Derivatives of the step (tangent spaces at x and at x+, ``pin.dIntegrate``
conventions as in :class:`wbc_avoid.state.StateMultibody`)::

    dv+/dx = [0  I] + dt da/dx,        dv+/du = dt da/du,
    dq+/dx = [Jq 0] + dt Jv dv+/dx,     dq+/du = dt Jv dv+/du,

with Jq = dIntegrate(q, dt v+, ARG0), Jv = dIntegrate(q, dt v+, ARG1).

Costs
-----
``costs`` is any object with ``create_data()``, ``calc(cdata, x, u, pin_data)
-> float`` and ``calc_diff(cdata, x, u, pin_data)`` filling ``cdata.Lx``,
``Lu``, ``Lxx``, ``Lxu``, ``Luu`` (Lx w.r.t. the tangent of x). Before
``costs.calc`` the knot calls :func:`wbc_avoid.kinematics.update_kinematics` on
a Pinocchio data of the robot model it owns (``data.pin_data``), before
``costs.calc_diff`` :func:`wbc_avoid.kinematics.update_kinematics_derivatives`.
(Pinocchio's ``constraintDynamics`` leaves the joint placements at q but not the
local joint velocities ``data.v`` at v, so the full forward kinematics runs again.)
Costs that declare a lower kinematic level (``costs.kinematic_needs()``, see
:meth:`wbc_avoid.costs.cost_sum.CostSum.kinematic_needs`) get less: ``"position"`` only the
CoM position and the placements of the frames they declare (all frames if they do not say),
from the joint placements the contact dynamics left at q (``data.v``, ``data.vcom`` and the
other frames' ``oMf`` are then not those at x); ``"none"`` nothing. The Jacobians before
``costs.calc_diff`` start from those placements too.

``calc`` is :meth:`IntegratedActionModel.calc_dynamics` (the step) followed by
:meth:`IntegratedActionModel.calc_costs`; a problem whose knots form a
:class:`_KnotBatch` rolls out the dynamics first and evaluates the costs of all
knots at once (same numbers, up to the rounding of the norms' dot products).
The contact forces of the knot and their derivatives are in ``data.forces``,
``data.dforces_dx``, ``data.dforces_du`` (for contact-force costs).

Force hook: the knot's data is reachable from the Pinocchio data the costs receive,
``getattr(pin_data, KNOT_ATTR)`` (set once at data creation), so a cost can read
``forces`` (after the dynamics, before ``costs.calc``) and ``dforces_dx``/``dforces_du``
(filled before ``costs.calc_diff``, in the per-knot and in the batched path);
``data.has_forces`` is False at a terminal knot (``u`` None: no dynamics, no forces).
See :class:`wbc_avoid.costs.features.ContactForces`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from .._lazy import LazyAttribute
from ..errors import InvalidInputError
from ..kinematics import (
    NONE,
    POSITION,
    VELOCITY,
    free_flyer_model,
    has_free_flyer_prefix,
    update_kinematics,
    update_kinematics_derivatives,
    update_positions,
)
from ..solvers.action import ActionData, ActionModel
from ..state import StateMultibody
from .actuation import PDActuation, TorqueActuation
from .contact import ContactDynamics

__all__ = ["KNOT_ATTR", "IntegratedActionModel", "IntegratedActionData"]

KNOT_ATTR = "_wbc_knot"
"""Attribute of a knot's ``pin_data`` holding its :class:`IntegratedActionData` (the force hook)."""


def _diagonal(a: np.ndarray, start: int, stop: int) -> np.ndarray:
    """Writable view of the diagonal entries a[i, i], start <= i < stop, of a 2-D array (any strides)."""
    s0, s1 = a.strides
    return np.lib.stride_tricks.as_strided(a[start:, start:], shape=(max(stop - start, 0),), strides=(s0 + s1,))


_ALL = (VELOCITY, None)


def _cost_needs(costs) -> tuple[str, tuple[int, ...] | None]:
    """Kinematics the costs need, ``(level, frames)`` (``costs.kinematic_needs()``; full kinematics
    and every frame when they do not say)."""
    needs = getattr(costs, "kinematic_needs", None)
    return _ALL if needs is None else needs()


def _identity_tail(model: pin.Model) -> int | None:
    """6 when the model is a free flyer followed by 1-dof joints with nq = nv (revolute,
    prismatic): ``pin.dIntegrate`` is then exactly the identity outside its leading 6 x 6
    block, which is that of the lone free flyer (:func:`~wbc_avoid.kinematics.free_flyer_model`);
    None otherwise (general path)."""
    return 6 if has_free_flyer_prefix(model) else None


class IntegratedActionData(ActionData):
    """Buffers of one knot.

    Besides :class:`~wbc_avoid.solvers.action.ActionData`'s fields:

    Attributes:
        dynamics: :class:`~wbc_avoid.dynamics.contact.ContactDynamicsData` of the
            (armature-augmented) dynamics.
        actuation: :class:`~wbc_avoid.dynamics.actuation.ActuationData` (tau is
            the explicit torque tau_e of the step).
        pin_data: Pinocchio data with the kinematics at x (what the costs read); it is
            the dynamics' Pinocchio data (``dynamics.pin_data``), completed by
            :func:`~wbc_avoid.kinematics.update_kinematics` and
            :func:`~wbc_avoid.kinematics.update_kinematics_derivatives`.
        costs: the cost data (None without costs).
        a: acceleration of the step (nv), v+ = v + dt a.
        forces: contact forces (6 per contact, LOCAL frame) at the knot.
        da_dx (nv, ndx), da_du (nv, nu): derivatives of ``a``.
        dforces_dx (nc, ndx), dforces_du (nc, nu): derivatives of ``forces``.
        contact_frames: frame ids of the contacts, in the order of ``forces``.
        has_forces: the last ``calc`` had a control (False at a terminal knot: no forces).

    ``getattr(pin_data, KNOT_ATTR)`` is this data (the force hook of the costs).
    """

    def __init__(self, model: IntegratedActionModel) -> None:
        state = model.state
        super().__init__(state.nx, state.ndx, model.nu)
        nv, nc = state.nv, model.dynamics.nc
        self.dynamics = model.dynamics.create_data()
        self.actuation = model.actuation.create_data()
        # The costs read the kinematics from the dynamics' own Pinocchio data: it is hot in
        # the cache right after the dynamics, and the armature of the implicit-PD model copy
        # does not change any kinematic quantity. update_kinematics (after the dynamics in
        # calc) and update_kinematics_derivatives (after the dynamics derivatives in
        # calc_diff) complete it exactly as on a separate data; neither disturbs what the
        # dynamics derivatives read from the dynamics' calc.
        self.pin_data = self.dynamics.pin_data
        # Force hook (see the module docstring): costs reach the knot's forces from pin_data.
        self.contact_frames = tuple(model.dynamics.frame_ids)
        self.has_forces = False
        setattr(self.pin_data, KNOT_ATTR, self)
        self.costs = None if model.costs is None else model.costs.create_data()
        # Share the cost data's derivative buffers when they fit (no copy per calc_diff).
        self._shared_cost_buffers = self.costs is not None and all(
            isinstance(getattr(self.costs, name, None), np.ndarray)
            and getattr(self.costs, name).shape == getattr(self, name).shape
            and getattr(self.costs, name).dtype == np.float64
            for name in ("Lx", "Lu", "Lxx", "Lxu", "Luu")
        )
        if self._shared_cost_buffers:
            c = self.costs
            self.Lx, self.Lu, self.Lxx, self.Lxu, self.Luu = c.Lx, c.Lu, c.Lxx, c.Lxu, c.Luu
        self.a = self.dynamics.a
        self.forces = self.dynamics.lam
        self._pending = False  # see _sync_derivatives
        self.da_dx = np.zeros((nv, state.ndx))
        self.da_du = np.zeros((nv, model.nu))
        self.dforces_dx = np.zeros((nc, state.ndx))
        self.dforces_du = np.zeros((nc, model.nu))
        self._dt_vnext = np.zeros(nv)
        self._dt_vnext_base = self._dt_vnext[:6]  # free-flyer part (see kinematics.free_flyer_model)
        self._xnext_q, self._xnext_v = self.xnext[: state.nq], self.xnext[state.nq :]
        # Column-scaled copies of d(a, lambda)/dtau_j (diagonal actuation derivatives).
        nu = model.nu
        self._tmp_a = np.zeros((nv, nu))
        self._tmp_f = np.zeros((nc, nu))
        self._nb = model._nbase or 0
        self._make_views()

    # da_dx, da_du, dforces_dx, dforces_du: a problem batch without a chain rule (torque actuation)
    # assembles Fx/Fu straight from the dynamics' buffers and leaves these to be copied from them on
    # first access (``_pending``); those buffers keep the last calc_diff's values until the next one
    # (a calc does not touch them).
    def _sync_derivatives(self) -> None:
        self._pending = False
        dd = self.dynamics
        nv = self._da_dx.shape[0]
        self._da_dx[:, :nv] = dd.da_dq
        self._da_dx[:, nv:] = dd.da_dv
        self._da_du[:] = dd.da_dtau[:, 6:]
        if self._dforces_dx.shape[0]:
            self._dforces_dx[:, :nv] = dd.dlam_dq
            self._dforces_dx[:, nv:] = dd.dlam_dv
            self._dforces_du[:] = dd.dlam_dtau[:, 6:]

    def _sync_pending(self) -> None:
        if self._pending:
            self._sync_derivatives()

    da_dx = LazyAttribute("_sync_pending")
    da_du = LazyAttribute("_sync_pending")
    dforces_dx = LazyAttribute("_sync_pending")
    dforces_du = LazyAttribute("_sync_pending")

    def _make_views(self) -> None:
        nv = self._da_dx.shape[0]
        # Diagonals of Fx's velocity-velocity block and of its configuration block past the
        # free-flyer dofs (see _identity_tail), as strided views of Fx (any strides).
        self._fx_vv_diag = _diagonal(self.Fx, nv, 2 * nv)
        self._fx_qq_diag_joints = _diagonal(self.Fx, self._nb, nv)

    def _bind_buffers(self, **buffers: np.ndarray) -> tuple[str, ...]:
        """Use the given arrays (e.g. views of a problem's stacked derivatives) as this data's
        ``Fx``, ``Fu``, ``Lx``, ``Lu``, ``Lxx``, ``Lxu``, ``Luu``; returns the names bound.

        The cost buffers are bound only when they are a :class:`CostSumData`'s (shared with it).
        """
        bound = []
        cost_names = ("Lx", "Lu", "Lxx", "Lxu", "Luu")
        can_bind_costs = self.costs is None or (self._shared_cost_buffers and hasattr(self.costs, "_bind_buffers"))
        for name, buf in buffers.items():
            if name in cost_names and not can_bind_costs:
                continue
            old = getattr(self, name)
            if buf.shape != old.shape:
                raise InvalidInputError(f"{name}: buffer of shape {buf.shape}, expected {old.shape}")
            buf[...] = old
            setattr(self, name, buf)
            bound.append(name)
        if self.costs is not None and self._shared_cost_buffers and can_bind_costs:
            self.costs._bind_buffers(**{n: getattr(self, n) for n in cost_names})
        self._make_views()
        return tuple(bound)


class IntegratedActionModel(ActionModel):
    """Knot = contact dynamics + actuation + semi-implicit Euler step over ``dt`` + costs.

    Args:
        dynamics: contact dynamics on the robot model (its contacts and gains
            are used; with an actuation that adds implicit armature, a copy on
            an augmented model is built, ``self.dynamics``).
        actuation: :class:`PDActuation` or :class:`TorqueActuation` (or any
            object with the same interface).
        dt: step [s].
        costs: cost object (see module doc) or None.
        implicit_actuation: treat the PD terms implicitly (default, required for
            stability at dt = 0.015 with the H12 gains); False gives the plain
            explicit PD torque.
        pd_theta: where along the step the implicit PD is evaluated, in [1/2, 1] (module
            doc): 1 the end of the step (backward Euler), 1/2 the trapezoidal rule.
    """

    def __init__(
        self,
        dynamics: ContactDynamics,
        actuation,
        dt: float = 0.015,
        costs=None,
        *,
        implicit_actuation: bool = True,
        pd_theta: float = 1.0,
    ) -> None:
        if dt <= 0:
            raise InvalidInputError(f"dt must be positive, got {dt}")
        if not 0.5 <= pd_theta <= 1.0:
            raise InvalidInputError(f"pd_theta must be in [0.5, 1] (below 1/2 the PD step is not unconditionally stable), got {pd_theta}")
        if actuation.nv != dynamics.nv:
            raise InvalidInputError(f"actuation nv={actuation.nv} does not match the model's nv={dynamics.nv}")
        state = StateMultibody(dynamics.model)
        super().__init__(state, actuation.nu, actuation.u_lb, actuation.u_ub)
        self.dt = float(dt)
        self.actuation = actuation
        self.costs = costs
        self.base_dynamics = dynamics
        self.pd_theta = float(pd_theta)
        # the explicit part of the PD is evaluated at q + θ dt v (0: the continuous torque)
        self.implicit_dt = self.pd_theta * self.dt if implicit_actuation else 0.0
        extra = actuation.implicit_armature(self.dt, self.pd_theta if implicit_actuation else 0.0)
        self.dynamics = dynamics.with_added_armature(extra) if np.any(extra) else dynamics
        self.nc = dynamics.nc
        # Structure used by the derivatives (fixed at construction; the model stays stateless).
        self._zero_dtau_dx = type(actuation) is TorqueActuation  # dtau/dq = dtau/dv = 0
        self._unit_dtau_du = type(actuation) is TorqueActuation  # dtau/du = I
        # PDActuation: tau_j = Kp (u - q_j) - (Kp implicit_dt + Kd) v_j, its damping fixed here
        self._pd_damping = actuation._effective_damping(self.implicit_dt) if type(actuation) is PDActuation else None
        self._nbase = _identity_tail(state.model)
        self._ff_model = free_flyer_model() if self._nbase == 6 else None

    @classmethod
    def from_robot(
        cls,
        robot,
        contact_frames: Sequence[int | str] | None = None,
        dt: float = 0.015,
        costs=None,
        *,
        actuation: str = "pd",
        kp: float = 0.0,
        kd: float = 0.0,
        pd_theta: float = 1.0,
    ) -> IntegratedActionModel:
        """Knot on a :class:`wbc_avoid.Robot`: contacts (default: both feet, references at home),
        ``actuation`` "pd" (MuJoCo's position actuators) or "torque"; ``pd_theta`` see the class."""
        frames = robot.foot_frames if contact_frames is None else contact_frames
        dyn = ContactDynamics(robot.model, frames, kp=kp, kd=kd, reference_q=robot.q_home)
        if actuation == "pd":
            act = PDActuation.from_robot(robot)
        elif actuation == "torque":
            act = TorqueActuation.from_robot(robot)
        else:
            raise InvalidInputError(f"actuation must be 'pd' or 'torque', got {actuation!r}")
        return cls(dyn, act, dt, costs, pd_theta=pd_theta)

    def create_data(self) -> IntegratedActionData:
        return IntegratedActionData(self)

    @property
    def knot_parameters(self) -> Mapping[str, int]:
        """The knot parameters its costs read (:attr:`CostSum.knot_parameters
        <wbc_avoid.costs.cost_sum.CostSum.knot_parameters>`; none without costs)."""
        return getattr(self.costs, "knot_parameters", MappingProxyType({}))

    def _set_knot_parameter(self, name: str, value: np.ndarray) -> None:
        """Hand the checked value of a knot parameter to the costs, which read it."""
        self.costs._set_knot_parameter(name, value)

    @classmethod
    def create_batch(cls, models, datas, F, L) -> _KnotBatch | None:  # noqa: N803
        """Problem-level batch of the derivatives of these running knots (see :class:`_KnotBatch`), or None."""
        return _KnotBatch.create(models, datas, F, L)

    # ------------------------------------------------------------------- calc
    def calc(self, data: IntegratedActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """Step and costs at (x, u): :meth:`calc_dynamics` then :meth:`calc_costs`."""
        self.calc_dynamics(data, x, u)
        self.calc_costs(data, x, u)

    def calc_dynamics(self, data: IntegratedActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """The step only: ``data.xnext``, ``data.a`` [m/s², rad/s²] and ``data.forces`` [N, N m] at (x, u).

        ``u`` None (terminal knot): ``xnext = x``, no dynamics. ``data.cost`` is not touched:
        :meth:`calc_costs` at the same (x, u) completes :meth:`calc` (a problem evaluates the
        costs of all its knots after the rollout, see :class:`_KnotBatch`).
        """
        nq = self.state.nq
        data.has_forces = u is not None
        if u is None:
            data.xnext[:] = x
            return
        q, v = x[:nq], x[nq:]
        if self._unit_dtau_du:  # TorqueActuation: tau = [0, u] (its base rows stay zero)
            tau = data.actuation.tau
            tau[6:] = u
        elif self._pd_damping is not None:  # PDActuation.calc with its damping at this dt computed once
            tau = self.actuation.torque(data.actuation, q, v, u, self._pd_damping)
        else:
            tau = self.actuation.calc(data.actuation, q, v, u, self.implicit_dt)
        a = self.dynamics.calc(data.dynamics, q, v, tau)
        vnext, dt = data._xnext_v, self.dt
        np.multiply(a, dt, out=vnext)
        vnext += v
        np.multiply(vnext, dt, out=data._dt_vnext)
        data._xnext_q[:] = pin.integrate(self.state.model, q, data._dt_vnext)

    def calc_costs(self, data: IntegratedActionData, x: np.ndarray, u: np.ndarray | None = None) -> float:
        """Kinematics and costs at (x, u) into ``data.cost`` (returned), after :meth:`calc_dynamics`
        at the same point on this data (the costs may read its contact forces)."""
        if self.costs is None:
            data.cost = 0.0
            return 0.0
        self._update_kinematics(data, x, _cost_needs(self.costs))
        data.cost = c = float(self.costs.calc(data.costs, x, u, data.pin_data))
        return c

    def _placements_current(self, data: IntegratedActionData) -> bool:
        """The joint placements in ``data.pin_data`` are those at the knot's x: the contact dynamics
        (``pin.constraintDynamics``, which computes them) ran there in :meth:`calc_dynamics`."""
        return data.has_forces and self.nc > 0

    def _update_kinematics(self, data: IntegratedActionData, x: np.ndarray, needs: tuple[str, tuple[int, ...] | None]) -> None:
        """The kinematics the costs read at x (``needs``: see :func:`_cost_needs`), after
        :meth:`calc_dynamics` there (module docstring)."""
        level = needs[0]
        if level == NONE:
            return
        nq = self.state.nq
        if level == POSITION:
            update_positions(self.state.model, data.pin_data, None if self._placements_current(data) else x[:nq], needs[1])
        else:
            update_kinematics(self.state.model, data.pin_data, x[:nq], x[nq:])

    def _update_kinematics_derivatives(self, data: IntegratedActionData, x: np.ndarray, needs: tuple[str, tuple[int, ...] | None]) -> None:
        """The Jacobians the costs read at x, after :meth:`calc_costs` there."""
        if needs[0] == NONE:
            return
        # After calc_costs the joint placements are those at x (from the contact dynamics or
        # the kinematics update); only without contact dynamics are they recomputed, as before.
        q = None if self._placements_current(data) else x[: self.state.nq]
        update_kinematics_derivatives(self.state.model, data.pin_data, q)

    def calc_diff(self, data: IntegratedActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        state = self.state
        nq = state.nq
        q, v = x[:nq], x[nq:]
        if u is not None:
            self._step_diff(data, q, v, u)
        if self.costs is not None:
            self._update_kinematics_derivatives(data, x, _cost_needs(self.costs))
            cd = data.costs
            self.costs.calc_diff(cd, x, u, data.pin_data)
            if (
                data._shared_cost_buffers
                and data.Lx is cd.Lx
                and data.Lxx is cd.Lxx
                and data.Lu is cd.Lu
                and data.Lxu is cd.Lxu
                and data.Luu is cd.Luu
            ):
                return  # the knot's L* are the cost data's buffers
            data.Lx[:] = cd.Lx
            data.Lxx[:] = cd.Lxx
            if u is not None:
                data.Lu[:] = cd.Lu
                data.Lxu[:] = cd.Lxu
                data.Luu[:] = cd.Luu

    def _chain(self, d_dq, d_dv, d_dtauj, data, out_x, out_u, tmp) -> None:
        """out_x = [d_dq  d_dv] + d_dtau_j dtau_j/dx, out_u = d_dtau_j dtau_j/du.

        The actuation derivatives are diagonal (dtau_j/dq_j, dtau_j/dv_j, dtau_j/du_j), so the
        products are column scalings of d_dtau_j; they are skipped when known to be zero
        (torque actuation).
        """
        nv = self.state.nv
        ad = data.actuation
        out_x[:, :nv] = d_dq
        out_x[:, nv:] = d_dv
        if not self._zero_dtau_dx:
            na = nv - d_dtauj.shape[1]  # unactuated (base) dofs: 6
            np.multiply(d_dtauj, ad.dtau_dqj, out=tmp)
            out_x[:, na:nv] += tmp
            np.multiply(d_dtauj, ad.dtau_dvj, out=tmp)
            out_x[:, nv + na :] += tmp
        if self._unit_dtau_du:
            out_u[:] = d_dtauj
        else:
            np.multiply(d_dtauj, ad.dtau_du, out=out_u)

    def _step_diff(self, data: IntegratedActionData, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> None:
        nv, dt = self.state.nv, self.dt
        dd, ad = data.dynamics, data.actuation
        data._pending = False  # written below
        self.dynamics.calc_diff(dd, q, v, ad.tau)
        self.actuation.calc_diff(ad, q, v, u, self.implicit_dt)
        # Chain rule through tau_e: only its actuated columns (6:) depend on x, u, diagonally.
        self._chain(dd.da_dq, dd.da_dv, dd.da_dtau[:, 6:], data, data.da_dx, data.da_du, data._tmp_a)
        if self.nc:
            self._chain(dd.dlam_dq, dd.dlam_dv, dd.dlam_dtau[:, 6:], data, data.dforces_dx, data.dforces_du, data._tmp_f)
        # Velocity rows: dv+/dx = [0 I] + dt da/dx, dv+/du = dt da/du.
        Fx, Fu = data.Fx, data.Fu  # noqa: N806
        fv = Fx[nv:]
        np.multiply(data.da_dx, dt, out=fv)
        data._fx_vv_diag += 1.0
        fuv = Fu[nv:]
        np.multiply(data.da_du, dt, out=fuv)
        # Configuration rows: dq+/dx = [Jq 0] + dt Jv dv+/dx, dq+/du = dt Jv dv+/du.
        model = self.state.model
        nb = self._nbase
        if nb is not None:
            # Free flyer + 1-dof joints: Jq and Jv are identity outside their leading nb x nb block,
            # which is that of the lone free flyer.
            ff, qb, dtvb = self._ff_model, q[:7], data._dt_vnext_base
            jq = pin.dIntegrate(ff, qb, dtvb, pin.ARG0)
            jvb = pin.dIntegrate(ff, qb, dtvb, pin.ARG1)
            jvb *= dt
            np.matmul(jvb, fv[:nb], out=Fx[:nb])
            np.multiply(fv[nb:], dt, out=Fx[nb:nv])
            Fx[:nb, :nb] += jq
            data._fx_qq_diag_joints += 1.0
            np.matmul(jvb, fuv[:nb], out=Fu[:nb])
            np.multiply(fuv[nb:], dt, out=Fu[nb:nv])
        else:
            jq = pin.dIntegrate(model, q, data._dt_vnext, pin.ARG0)
            jv = pin.dIntegrate(model, q, data._dt_vnext, pin.ARG1)
            jv *= dt
            np.matmul(jv, fv, out=Fx[:nv])
            Fx[:nv, :nv] += jq
            np.matmul(jv, fuv, out=Fu[:nv])


class _KnotBatch:
    """``calc_diff`` of T running :class:`IntegratedActionModel` knots at once, and their costs
    after the dynamics (:meth:`calc_costs`, the cost half of ``calc``).

    The Pinocchio work stays per knot (dynamics derivatives, ``dIntegrate``, the kinematics
    derivatives and the residual Jacobians of the costs); the chain rules, the assembly of
    ``Fx``/``Fu`` and the Gauss–Newton cost products are done for all knots with a few batched
    numpy calls on stacked arrays (the problem's ``F`` (T, 1+ndx, n) and ``L`` (T, n, n)). The
    results are those of :meth:`IntegratedActionModel.calc_diff` knot by knot (up to the rounding
    of the summation order). The knots' ``da_dx``, ``da_du``, ``dforces_dx``, ``dforces_du`` become
    views of stacked buffers (same shapes; the per-knot path writes them the same way); without a
    chain rule (torque actuation) they are filled from the dynamics' buffers when first read.

    Supported: exact :class:`IntegratedActionModel` knots (no subclass) on the same state with a
    free-flyer + 1-dof joints model, the same number of contacts, :class:`TorqueActuation` or
    :class:`PDActuation`, costs a :class:`~wbc_avoid.costs.cost_sum.CostSumBatch` or (any norm,
    symbolic residuals, terms switched per knot) a :class:`~wbc_avoid.costs.horizon.HorizonCostBatch` accepts, and
    datas bound to the problem's stacked arrays. :meth:`calc_diff` returns False (the caller then
    uses the per-knot path) when the costs' structure changed, or a knot's ``costs`` was replaced;
    :meth:`calc_costs` returns None then.
    """

    lxu_zero = True
    """After a successful :meth:`calc_diff` the Lxu and Lux blocks of ``L`` are zero: true with a
    :class:`~wbc_avoid.costs.cost_sum.CostSumBatch` (its costs have no residual of both x and u, it
    never writes those blocks and clears all of ``L`` after another writer, so the problem need not
    mirror Lxu into Lux); an instance takes its cost batch's value (False for a
    :class:`~wbc_avoid.costs.horizon.HorizonCostBatch`, the general case the MPC's knots use)."""

    def __init__(self, models, datas, F, L, cost_batch) -> None:  # noqa: N803
        self.models, self.datas, self.F, self.L, self.cost_batch = models, datas, F, L, cost_batch
        self.lxu_zero = getattr(cost_batch, "lxu_zero", True)
        self._costs = [m.costs for m in models]  # the cost objects the batch was built on
        self._pin_datas = [d.pin_data for d in datas]
        self._pin_models = [m.state.model for m in models]
        m0 = models[0]
        T, nv, nu, nc = len(models), m0.state.nv, m0.nu, m0.nc
        ndx = 2 * nv
        self.T, self.nq, self.nv, self.nu, self.nc, self.nb = T, m0.state.nq, nv, nu, nc, m0._nbase
        self.GA = np.zeros((T, nv, ndx + nu))  # [da_dq, da_dv, da_du] of every knot
        self.GF = np.zeros((T, nc, ndx + nu))  # the same for the contact forces
        self.LAM = np.zeros((T, nc))  # the contact forces, stacked for a cost batch that takes them
        for k, d in enumerate(datas):
            self.GA[k, :, :ndx], self.GA[k, :, ndx:] = d.da_dx, d.da_du
            self.GF[k, :, :ndx], self.GF[k, :, ndx:] = d.dforces_dx, d.dforces_du
            d.da_dx, d.da_du = self.GA[k, :, :ndx], self.GA[k, :, ndx:]
            d.dforces_dx, d.dforces_du = self.GF[k, :, :ndx], self.GF[k, :, ndx:]
        self._pd = any(type(m.actuation) is not TorqueActuation for m in models)
        self._act = np.zeros((3, T, 1, nu))
        # PD actuation: the derivatives of tau_j do not depend on (x, u) (the gains): evaluated once here
        self._act_fixed = all(type(m.actuation) is PDActuation for m in models)
        if self._act_fixed:
            for k, (m, d) in enumerate(zip(models, datas, strict=True)):
                ad, x0 = d.actuation, np.zeros(m.state.nx)
                m.actuation.calc_diff(ad, x0[: self.nq], x0[self.nq :], np.zeros(nu), m.implicit_dt)
                self._act[0, k, 0], self._act[1, k, 0], self._act[2, k, 0] = ad.dtau_dqj, ad.dtau_dvj, ad.dtau_du
        self._tmp = np.zeros((T, max(nv, nc), nu))
        nb = self.nb
        self._JQ = np.zeros((T, nb, nb))
        self._JV = np.zeros((T, nb, nb))
        self._dts = np.zeros((T, 1, 1))
        # Constant parts: dv+/dv = I (velocity rows) and dq+/dq = I past the free-flyer block.
        # indices into F of the diagonals of the velocity-velocity block and of the joint block
        self._dv = 1 + nv + np.arange(nv)
        self._dq = 1 + np.arange(nb, nv)
        # per knot: F's velocity rows and its joints' configuration rows (past the free-flyer block)
        self._fv_views = [
            (F[k, 1 + nv :, 1:], F[k, 1 + nv :, 1 : 1 + nv], F[k, 1 + nv :, 1 + nv : 1 + ndx], F[k, 1 + nv :, 1 + ndx :]) for k in range(T)
        ]
        self._fq_views = [F[k, 1 + nb : 1 + nv, 1:] for k in range(T)]

    @classmethod
    def create(cls, models, datas, F, L) -> _KnotBatch | None:  # noqa: N803
        from ..costs.cost_sum import CostSumBatch
        from ..costs.horizon import HorizonCostBatch

        if len(models) < 2 or any(type(m) is not IntegratedActionModel for m in models):
            return None
        m0 = models[0]
        nq, nv, nc = m0.state.nq, m0.state.nv, m0.nc
        for m, d in zip(models, datas, strict=True):
            if (
                type(d) is not IntegratedActionData
                or m.state.nq != nq
                or m.state.nv != nv
                or m.nc != nc
                or m._nbase != 6
                or type(m.actuation) not in (TorqueActuation, PDActuation)
                or m.costs is None
                or d.costs is None
                or not np.shares_memory(d.Fx, F)
                or not np.shares_memory(d.Lxx, L)
            ):
                return None
        costs, cdatas = [m.costs for m in models], [d.costs for d in datas]
        cost_batch = None
        if getattr(costs[0], "compiled", None) is not None:
            from ..costs.compiled_knot import CompiledHorizonCosts

            cost_batch = CompiledHorizonCosts.create(costs, cdatas, L)
        cost_batch = cost_batch or CostSumBatch.create(costs, cdatas, L) or HorizonCostBatch.create(costs, cdatas, L)
        if cost_batch is None:
            return None
        return cls(list(models), list(datas), F, L, cost_batch)

    def _costs_current(self) -> bool:
        """The knots still hold the cost objects the batch was built on."""
        return all(m.costs is c for m, c in zip(self.models, self._costs, strict=True))

    def calc_costs(self, xs: np.ndarray, us: np.ndarray) -> list[float] | None:
        """Kinematics and costs of every knot at (xs[k], us[k]), after
        :meth:`IntegratedActionModel.calc_dynamics` there: fills each data's ``cost`` and its cost
        data's ``cost``, ``values`` and per-term ``value``/``cost`` (as
        :meth:`IntegratedActionModel.calc_costs` knot by knot, up to the rounding of the norms'
        dot products). Returns the knots' costs, or None (not done: use the per-knot path).
        Only the knots' norms and weights are batched; kinematics and residuals stay per knot."""
        cb = self.cost_batch
        if not cb.prepare() or not self._costs_current():
            return None
        com, level, frame = pin.centerOfMass, pin.KinematicLevel.POSITION, pin.updateFramePlacement
        # knots with contacts (nc > 0, the same for all): the placements are current when the
        # dynamics ran there (has_forces, see IntegratedActionModel._placements_current)
        knots = zip(self.models, self.datas, self._pin_models, self._pin_datas, self._needs(), strict=True)
        for k, (m, d, model, pdata, needs) in enumerate(knots):
            frames = needs[1]
            if needs[0] == POSITION and frames is not None and self.nc and d.has_forces:
                com(model, pdata, level, False)  # update_positions from the dynamics' placements, inlined
                for f in frames:
                    frame(model, pdata, f)
            else:
                m._update_kinematics(d, xs[k], needs)
        self._residuals(cb, "calc", xs, us)
        costs = cb.finish_calc()
        for d, c in zip(self.datas, costs, strict=True):
            d.cost = c
        return costs

    def dynamics_plan(self) -> list | None:
        """Per knot, what :meth:`IntegratedActionModel.calc_dynamics` of a torque-actuated knot with
        contacts reads and writes, for a rollout that inlines it (see
        :meth:`wbc_avoid.solvers.ddp.SolverFDDP.forward_pass`): ``(dynamics model, Pinocchio data,
        constraint models, constraint datas, proximal settings, tau, tau[6:], a, v+ (view of
        xnext), dt v+, q+ (view of xnext), dt, knot data, state model)``; None with PD actuation or
        without contacts. Built once (the knots' dynamics, actuation and dt are fixed at
        construction, as their derivative structure is)."""
        plan = self.__dict__.get("_dyn_plan", False)
        if plan is False:
            plan = None
            if not self._pd and self.nc and all(m._unit_dtau_du and m.dynamics.nc for m in self.models):
                plan = []
                for m, d in zip(self.models, self.datas, strict=True):
                    dyn, dd, ad = m.dynamics, d.dynamics, d.actuation
                    plan.append((
                        dyn.model, dd.pin_data, dd.constraint_models, dd.constraint_datas, dyn.prox_settings, ad.tau, ad.tau[6:],
                        dd.a, d._xnext_v, d._dt_vnext, d._xnext_q, m.dt, d, m.state.model,
                    ))  # fmt: skip
            self._dyn_plan = plan
        return plan

    def _diff_plan(self) -> list | None:
        """Per knot, what the torque-actuated branch of :meth:`calc_diff` reads and writes
        (Pinocchio's constraint-dynamics derivative arguments and buffers, F's velocity-row and
        joint configuration-row views), or None with PD actuation or without contacts; built once
        (as :meth:`dynamics_plan`)."""
        plan = self.__dict__.get("_cd_plan", False)
        if plan is False:
            plan = None
            if self.dynamics_plan() is not None:
                plan = []
                for k, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
                    dyn, dd = m.dynamics, d.dynamics
                    fv, fv_q, fv_v, fv_u = self._fv_views[k]
                    plan.append((
                        dyn.model, dd.pin_data, dd.constraint_models, dd.constraint_datas, dyn.prox_settings, d, m.dt,
                        fv, fv_q, fv_v, fv_u, self._fq_views[k], dd.da_dq, dd.da_dv, dd.da_dtau[:, 6:],
                    ))  # fmt: skip
            self._cd_plan = plan
        return plan

    def _needs(self) -> list:
        """Every knot's ``costs.kinematic_needs()``, cached until their revisions
        (:attr:`CostSum.revision <wbc_avoid.costs.cost_sum.CostSum.revision>`) move; not cached
        where a cost object has none."""
        own = getattr(self.cost_batch, "kinematic_needs", None)
        if own is not None:  # a batch that reads less than the sums declare (the compiled knot)
            return own()
        from ..costs.cost_sum import revisions

        costs = self._costs  # the knots' own (the callers checked _costs_current)
        stamp = revisions(costs)
        cached = self.__dict__.get("_needs_cache")
        if cached is None or cached[0] != stamp or None in stamp:
            cached = self._needs_cache = (stamp, [c.kinematic_needs() for c in costs])
        return cached[1]

    def _residuals(self, cb, method: str, xs: np.ndarray, us: np.ndarray) -> None:
        """Every knot's residual ``calc`` / ``calc_diff``: the cost batch's ``calc_residuals`` /
        ``calc_diff_residuals`` when it has them, else each residual's own, knot by knot."""
        run = getattr(cb, method + "_residuals", None)
        if run is not None:
            if not (self.nc and getattr(cb, "takes_contact_forces", False)):
                run(xs, us, self._pin_datas)
                return
            # the contact forces stacked, and (PD actuation: the chain rule filled GF) their derivatives
            np.concatenate([d.forces for d in self.datas], out=self.LAM.reshape(-1))
            if method == "calc":
                run(xs, us, self._pin_datas, forces=self.LAM)
            else:
                run(xs, us, self._pin_datas, forces=self.LAM, dforces=self.GF if self._pd else None)
            return
        for k, (kterms, pdata) in enumerate(zip(cb.knot_terms, self._pin_datas, strict=True)):
            x, u = xs[k], us[k]
            for res, rd in kterms:
                getattr(res, method)(rd, x, u, pdata)

    def mark_dirty(self) -> None:
        """The per-knot path is writing the stacked cost blocks (see :meth:`CostSumBatch.mark_dirty`)."""
        self.cost_batch.mark_dirty()

    def calc_diff(self, xs: np.ndarray, us: np.ndarray) -> bool:
        """Derivatives of every knot at (xs[k], us[k]) (``calc`` ran there); False: not done (use the per-knot path)."""
        cb = self.cost_batch
        if not cb.prepare() or not self._costs_current():
            return False  # the problem's per-knot path then runs and marks the batch dirty
        nq, nb, nv = self.nq, self.nb, self.nv
        jq, jv, dts = self._JQ, self._JV, self._dts
        arg0, arg1, dintegrate, ff = pin.ARG0, pin.ARG1, pin.dIntegrate, free_flyer_model()
        GA, GF, act = self.GA, self.GF, self._act  # noqa: N806
        ndx = 2 * nv
        nc, pd = self.nc, self._pd
        fvs, fqs = self._fv_views, self._fq_views
        multiply = np.multiply
        plan = None if pd else self._diff_plan()
        if plan is not None:
            # torque actuation with contacts: the loop below without a chain rule, the dynamics'
            # calc_diff inlined (the same operations)
            cdd = pin.computeConstraintDynamicsDerivatives
            for k, (pm, pdat, cms, cds, prox, d, dt, fv, fv_q, fv_v, fv_u, fq, da_dq, da_dv, da_du) in enumerate(plan):
                cdd(pm, pdat, cms, cds, prox)
                d._pending = True
                multiply(da_dq, dt, out=fv_q)
                multiply(da_dv, dt, out=fv_v)
                multiply(da_du, dt, out=fv_u)
                d._fx_vv_diag += 1.0
                multiply(fv[nb:], dt, out=fq)
                qb, dtvb = xs[k, :7], d._dt_vnext_base
                jq[k] = dintegrate(ff, qb, dtvb, arg0)
                jv[k] = dintegrate(ff, qb, dtvb, arg1)
                dts[k] = dt
        for k, (m, d) in enumerate(() if plan is not None else zip(self.models, self.datas, strict=True)):
            x, u = xs[k], us[k]
            q, v = x[:nq], x[nq:]
            ad, dd = d.actuation, d.dynamics
            m.dynamics.calc_diff(dd, q, v, ad.tau)
            if pd:
                # Copy Pinocchio's derivative buffers into the stacked arrays while they are hot.
                d._pending = False
                ga = GA[k]
                ga[:, :nv] = dd.da_dq
                ga[:, nv:ndx] = dd.da_dv
                ga[:, ndx:] = dd.da_dtau[:, 6:]
                if nc:
                    gf = GF[k]
                    gf[:, :nv] = dd.dlam_dq
                    gf[:, nv:ndx] = dd.dlam_dv
                    gf[:, ndx:] = dd.dlam_dtau[:, 6:]
                if not self._act_fixed:
                    m.actuation.calc_diff(ad, q, v, u, m.implicit_dt)
                    act[0, k, 0] = ad.dtau_dqj
                    act[1, k, 0] = ad.dtau_dvj
                    act[2, k, 0] = ad.dtau_du
            else:
                # No chain rule: the velocity rows [0 I 0] + dt da/d(x, u) and the joints'
                # configuration rows dt dv+/d(x, u) of F straight from Pinocchio's buffers (hot);
                # the knot's da_dx, ..., dforces_du are copied from them when read.
                d._pending = True
                dt = m.dt
                fv, fv_q, fv_v, fv_u = fvs[k]
                multiply(dd.da_dq, dt, out=fv_q)
                multiply(dd.da_dv, dt, out=fv_v)
                multiply(dd.da_dtau[:, 6:], dt, out=fv_u)
                d._fx_vv_diag += 1.0
                multiply(fv[nb:], dt, out=fqs[k])
            qb, dtvb = q[:7], d._dt_vnext_base
            jq[k] = dintegrate(ff, qb, dtvb, arg0)
            jv[k] = dintegrate(ff, qb, dtvb, arg1)
            dts[k] = m.dt
        if pd:
            self._chain(GA)
            if nc:
                self._chain(GF)
        # The costs after the chain rules: contact-force costs read the knots' da_dx/dforces_dx
        # (views of GA/GF, or copied from Pinocchio's buffers on access), complete only now.
        jcom = pin.jacobianCenterOfMass
        knots = zip(self.models, self.datas, self._pin_models, self._pin_datas, self._needs(), strict=True)
        for k, (m, d, model, pdata, needs) in enumerate(knots):
            if needs[0] != NONE and self.nc and d.has_forces:  # m._placements_current(d)
                jcom(model, pdata, False)  # update_kinematics_derivatives from the placements, inlined
            else:
                m._update_kinematics_derivatives(d, xs[k], needs)
        self._residuals(cb, "calc_diff", xs, us)
        # Velocity rows: dv+/d(x, u) = [0 I 0] + dt da/d(x, u).
        F = self.F  # noqa: N806
        fv = F[:, 1 + nv :, 1:]
        if pd:
            np.multiply(self.GA, dts, out=fv)
            F[:, self._dv, self._dv] += 1.0
        # Configuration rows: dq+/d(x, u) = [Jq 0 0] + dt Jv dv+/d(x, u) (Jq, Jv identity past nb).
        JV = self._JV  # noqa: N806
        JV *= dts
        np.matmul(JV, fv[:, :nb], out=F[:, 1 : 1 + nb, 1:])
        if pd:
            np.multiply(fv[:, nb:], dts, out=F[:, 1 + nb : 1 + nv, 1:])
        F[:, self._dq, self._dq] += 1.0
        F[:, 1 : 1 + nb, 1 : 1 + nb] += self._JQ
        cb.finish()
        return True

    def _chain(self, G) -> None:  # noqa: N803
        """The diagonal PD actuation chain rule on G = [d_dq, d_dv, d_dtau_j] (as ``_chain`` per knot)."""
        nv, nu = self.nv, self.nu
        ndx = 2 * nv
        act = self._act
        dtau = G[:, :, ndx:]
        tmp = self._tmp[:, : G.shape[1]]
        na = nv - nu
        np.multiply(dtau, act[0], out=tmp)
        G[:, :, na:nv] += tmp
        np.multiply(dtau, act[1], out=tmp)
        G[:, :, nv + na : ndx] += tmp
        dtau *= act[2]
