r"""One knot of a whole-body OCP: contact dynamics + actuation + semi-implicit Euler step + costs.

Discrete step over ``dt`` (semi-implicit / symplectic Euler on the manifold)::

    v+ = v + dt a,        q+ = q ⊕ dt v+

Implicit PD
-----------
With PD actuation the joint torque is evaluated at the *end* of the step,

    tau_j = Kp (u - q_j+) - Kd v_j+,   q_j+ = q_j + dt v_j+,   v_j+ = v_j + dt a_j,

which, substituting, is

    tau_j = [Kp (u - q_j - dt v_j) - Kd v_j] - (dt Kd + dt² Kp) a_j .

The last term is linear in the acceleration, so it moves to the left-hand side
of M a + h = S tau + J^T lambda:

    (M + S diag(dt Kd + dt² Kp) S^T) a + h = S tau_e + J^T lambda,
    tau_e = Kp (u - q_j - dt v_j) - Kd v_j .

That is exactly the (contact) forward dynamics of a copy of the model whose
joint ``armature`` is increased by dt Kd + dt² Kp on the actuated dofs, driven
by the explicit torque tau_e. Pinocchio's analytical derivatives of that model
(w.r.t. q, v, tau) chained with the diagonal derivatives of tau_e (d/dq_j =
-Kp, d/dv_j = -(dt Kp + Kd), d/du = Kp) are the exact derivatives of the
implicit step. The step is unconditionally stable for the PD part (at the
ankles kv dt / I is far above the explicit-Euler limit of 2). Torque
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
The contact forces of the knot and their derivatives are in ``data.forces``,
``data.dforces_dx``, ``data.dforces_du`` (for contact-force costs).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError
from ..kinematics import update_kinematics, update_kinematics_derivatives
from ..solvers.action import ActionData, ActionModel
from ..state import StateMultibody
from .actuation import PDActuation, TorqueActuation
from .contact import ContactDynamics

__all__ = ["IntegratedActionModel", "IntegratedActionData"]


class IntegratedActionData(ActionData):
    """Buffers of one knot.

    Besides :class:`~wbc_avoid.solvers.action.ActionData`'s fields:

    Attributes:
        dynamics: :class:`~wbc_avoid.dynamics.contact.ContactDynamicsData` of the
            (armature-augmented) dynamics.
        actuation: :class:`~wbc_avoid.dynamics.actuation.ActuationData` (tau is
            the explicit torque tau_e of the step).
        pin_data: Pinocchio data of the robot model with the kinematics at x
            (what the costs read).
        costs: the cost data (None without costs).
        a: acceleration of the step (nv), v+ = v + dt a.
        forces: contact forces (6 per contact, LOCAL frame) at the knot.
        da_dx (nv, ndx), da_du (nv, nu): derivatives of ``a``.
        dforces_dx (nc, ndx), dforces_du (nc, nu): derivatives of ``forces``.
    """

    def __init__(self, model: IntegratedActionModel) -> None:
        state = model.state
        super().__init__(state.nx, state.ndx, model.nu)
        nv, nc = state.nv, model.dynamics.nc
        self.dynamics = model.dynamics.create_data()
        self.actuation = model.actuation.create_data()
        self.pin_data = model.state.model.createData()
        self.costs = None if model.costs is None else model.costs.create_data()
        self.a = self.dynamics.a
        self.forces = self.dynamics.lam
        self.da_dx = np.zeros((nv, state.ndx))
        self.da_du = np.zeros((nv, model.nu))
        self.dforces_dx = np.zeros((nc, state.ndx))
        self.dforces_du = np.zeros((nc, model.nu))
        self._dt_vnext = np.zeros(nv)
        # dtau_j/dx (nu, ndx): two diagonal blocks, refreshed from the actuation derivatives.
        ndx, nu = state.ndx, model.nu
        self._dtauj_dx = np.zeros((nu, ndx))
        flat = self._dtauj_dx.reshape(-1)
        self._dtauj_dq_diag = flat[6 :: ndx + 1]
        self._dtauj_dv_diag = flat[nv + 6 :: ndx + 1]
        self._tmp_a = np.zeros((nv, ndx))
        self._tmp_f = np.zeros((nc, ndx))
        # Diagonal of Fx's velocity-velocity block, as a strided view of the contiguous Fx.
        ndx = state.ndx
        self._fx_vv_diag = self.Fx.reshape(-1)[nv * (ndx + 1) :: ndx + 1]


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
    """

    def __init__(self, dynamics: ContactDynamics, actuation, dt: float = 0.015, costs=None, *, implicit_actuation: bool = True) -> None:
        if dt <= 0:
            raise InvalidInputError(f"dt must be positive, got {dt}")
        if actuation.nv != dynamics.nv:
            raise InvalidInputError(f"actuation nv={actuation.nv} does not match the model's nv={dynamics.nv}")
        state = StateMultibody(dynamics.model)
        super().__init__(state, actuation.nu, actuation.u_lb, actuation.u_ub)
        self.dt = float(dt)
        self.actuation = actuation
        self.costs = costs
        self.base_dynamics = dynamics
        self.implicit_dt = self.dt if implicit_actuation else 0.0
        extra = actuation.implicit_armature(self.implicit_dt)
        self.dynamics = dynamics.with_added_armature(extra) if np.any(extra) else dynamics
        self.nc = dynamics.nc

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
    ) -> IntegratedActionModel:
        """Knot on a :class:`wbc_avoid.Robot`: contacts (default: both feet, references at home),
        ``actuation`` "pd" (MuJoCo's position actuators) or "torque"."""
        frames = robot.foot_frames if contact_frames is None else contact_frames
        dyn = ContactDynamics(robot.model, frames, kp=kp, kd=kd, reference_q=robot.q_home)
        if actuation == "pd":
            act = PDActuation.from_robot(robot)
        elif actuation == "torque":
            act = TorqueActuation.from_robot(robot)
        else:
            raise InvalidInputError(f"actuation must be 'pd' or 'torque', got {actuation!r}")
        return cls(dyn, act, dt, costs)

    def create_data(self) -> IntegratedActionData:
        return IntegratedActionData(self)

    # ------------------------------------------------------------------- calc
    def calc(self, data: IntegratedActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        state = self.state
        nq = state.nq
        q, v = x[:nq], x[nq:]
        if u is None:
            data.xnext[:] = x
        else:
            tau = self.actuation.calc(data.actuation, q, v, u, self.implicit_dt)
            a = self.dynamics.calc(data.dynamics, q, v, tau)
            vnext = data.xnext[nq:]
            np.multiply(a, self.dt, out=vnext)
            vnext += v
            np.multiply(vnext, self.dt, out=data._dt_vnext)
            data.xnext[:nq] = pin.integrate(state.model, q, data._dt_vnext)
        if self.costs is None:
            data.cost = 0.0
        else:
            update_kinematics(state.model, data.pin_data, q, v)
            data.cost = float(self.costs.calc(data.costs, x, u, data.pin_data))

    def calc_diff(self, data: IntegratedActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        state = self.state
        nq = state.nq
        q, v = x[:nq], x[nq:]
        if u is not None:
            self._step_diff(data, q, v, u)
        if self.costs is not None:
            update_kinematics_derivatives(state.model, data.pin_data, q)
            cd = data.costs
            self.costs.calc_diff(cd, x, u, data.pin_data)
            data.Lx[:] = cd.Lx
            data.Lxx[:] = cd.Lxx
            if u is not None:
                data.Lu[:] = cd.Lu
                data.Lxu[:] = cd.Lxu
                data.Luu[:] = cd.Luu

    def _chain(self, d_dq, d_dv, d_dtauj, data, out_x, out_u, tmp) -> None:
        """out_x = [d_dq  d_dv] + d_dtau_j dtau_j/dx, out_u = d_dtau_j dtau_j/du (diagonal actuation)."""
        nv = self.state.nv
        np.matmul(d_dtauj, data._dtauj_dx, out=tmp)
        np.add(d_dq, tmp[:, :nv], out=out_x[:, :nv])
        np.add(d_dv, tmp[:, nv:], out=out_x[:, nv:])
        np.multiply(d_dtauj, data.actuation.dtau_du, out=out_u)

    def _step_diff(self, data: IntegratedActionData, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> None:
        nv, dt = self.state.nv, self.dt
        dd, ad = data.dynamics, data.actuation
        self.dynamics.calc_diff(dd, q, v, ad.tau)
        self.actuation.calc_diff(ad, q, v, u, self.implicit_dt)
        # Chain rule through tau_e: only its actuated columns (6:) depend on x, u, diagonally.
        data._dtauj_dq_diag[:] = ad.dtau_dqj
        data._dtauj_dv_diag[:] = ad.dtau_dvj
        self._chain(dd.da_dq, dd.da_dv, dd.da_dtau[:, 6:], data, data.da_dx, data.da_du, data._tmp_a)
        if self.nc:
            self._chain(dd.dlam_dq, dd.dlam_dv, dd.dlam_dtau[:, 6:], data, data.dforces_dx, data.dforces_du, data._tmp_f)
        # Velocity rows: dv+/dx = [0 I] + dt da/dx, dv+/du = dt da/du.
        fv = data.Fx[nv:]
        np.multiply(data.da_dx, dt, out=fv)
        data._fx_vv_diag += 1.0
        np.multiply(data.da_du, dt, out=data.Fu[nv:])
        # Configuration rows: dq+/dx = [Jq 0] + dt Jv dv+/dx, dq+/du = dt Jv dv+/du.
        model = self.state.model
        jq = pin.dIntegrate(model, q, data._dt_vnext, pin.ARG0)
        jv = pin.dIntegrate(model, q, data._dt_vnext, pin.ARG1)
        jv *= dt
        np.matmul(jv, fv, out=data.Fx[:nv])
        data.Fx[:nv, :nv] += jq
        np.matmul(jv, data.Fu[nv:], out=data.Fu[:nv])
