"""Actuation models: generalized torques (nv) from the control u (nu = number of actuated joints).

Both models act joint by joint on the actuated dofs 6..nv-1 (the 6 base rows
of tau are always zero), so their derivatives are diagonal and stored as
vectors:

    tau_j = dtau_dqj * q_j + dtau_dvj * v_j + dtau_du * u + const

* :class:`TorqueActuation`: tau_j = u (joint torques [N m]).
* :class:`PDActuation` (default of the integrated model): u are joint position
  targets [rad] and tau_j = Kp (u - q_j) - Kd v_j with Kp, Kd of the MuJoCo
  position actuators, i.e. exactly the force MuJoCo's ``<position>`` actuator
  applies below its force limit.

Effort limits are exposed (``effort_limit``) but never applied inside these
smooth models: MuJoCo saturates the actuator force at ``forcerange``, so the
model and the simulator differ whenever a joint torque reaches its limit;
keep it away from the limits with a cost or a constraint.

``calc(data, q, v, u, dt=0.0)`` takes the implicit horizon of the discrete step
(θ times the knot's step with the θ-method, see :mod:`wbc_avoid.dynamics.integrated`):
the PD torque is then evaluated at the explicitly predicted joint state,
tau_j = Kp (u - q_j - dt v_j) - Kd v_j, the rest of the implicit terms being an
added armature (:meth:`PDActuation.implicit_armature` of the knot's step and θ).
``dt = 0`` gives the continuous-time torque.
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidInputError

__all__ = ["ActuationData", "TorqueActuation", "PDActuation"]


class ActuationData:
    """tau (nv) and the diagonal derivatives (nu each) of its actuated rows."""

    def __init__(self, nv: int, nu: int) -> None:
        self.tau = np.zeros(nv)
        self.dtau_dqj = np.zeros(nu)
        self.dtau_dvj = np.zeros(nu)
        self.dtau_du = np.zeros(nu)


class _JointActuation:
    """Common part: the actuated dofs are the last ``nu`` of ``nv`` (after the 6 free-flyer dofs)."""

    def __init__(self, nv: int, nu: int, effort_limit: np.ndarray | None, u_lb: np.ndarray, u_ub: np.ndarray) -> None:
        if nv != nu + 6:
            raise InvalidInputError(f"actuation expects nv = nu + 6 (free-flyer root), got nv={nv}, nu={nu}")
        self.nv, self.nu = nv, nu
        self.effort_limit = np.full(nu, np.inf) if effort_limit is None else np.asarray(effort_limit, dtype=float).copy()
        self.u_lb = np.asarray(u_lb, dtype=float).copy()
        self.u_ub = np.asarray(u_ub, dtype=float).copy()

    def create_data(self) -> ActuationData:
        return ActuationData(self.nv, self.nu)

    def implicit_armature(self, dt: float, theta: float = 1.0) -> np.ndarray:
        """Joint-space inertia (nv) added by treating the actuation implicitly over ``dt`` with the
        θ-method at ``theta`` (zero here)."""
        return np.zeros(self.nv)


class TorqueActuation(_JointActuation):
    """tau = S u: u are the joint torques [N m]; zero torque on the 6 base rows.

    Args:
        nv: velocity size of the model (6 + nu).
        effort_limit: |u| limits [N m] (exposed as ``effort_limit`` and as the
            control bounds ``u_lb``/``u_ub``); unbounded when None.
    """

    def __init__(self, nv: int, effort_limit: np.ndarray | None = None) -> None:
        nu = nv - 6
        lim = np.full(nu, np.inf) if effort_limit is None else np.asarray(effort_limit, dtype=float)
        super().__init__(nv, nu, lim, -lim, lim)

    @classmethod
    def from_robot(cls, robot) -> TorqueActuation:
        """Torque actuation of a :class:`wbc_avoid.Robot`, bounded by its effort limits."""
        return cls(robot.nv, robot.effort_limit)

    def calc(self, data: ActuationData, q: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float = 0.0) -> np.ndarray:
        data.tau[:6] = 0.0
        data.tau[6:] = u
        return data.tau

    def calc_diff(self, data: ActuationData, q: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float = 0.0) -> None:
        data.dtau_dqj[:] = 0.0
        data.dtau_dvj[:] = 0.0
        data.dtau_du[:] = 1.0


class PDActuation(_JointActuation):
    """Joint PD around position targets u: tau_j = Kp (u - q_j) - Kd v_j (MuJoCo ``<position>`` actuators).

    Args:
        kp, kd: stiffness [N m/rad] and damping [N m s/rad] per actuated joint.
        effort_limit: exposed only (not applied: MuJoCo saturates, see module doc).
        u_lb, u_ub: target bounds (default unbounded).
    """

    def __init__(
        self,
        kp: np.ndarray,
        kd: np.ndarray,
        effort_limit: np.ndarray | None = None,
        u_lb: np.ndarray | None = None,
        u_ub: np.ndarray | None = None,
    ) -> None:
        kp = np.asarray(kp, dtype=float)
        kd = np.asarray(kd, dtype=float)
        if kp.ndim != 1 or kp.shape != kd.shape:
            raise InvalidInputError(f"kp and kd must be vectors of the same size, got {kp.shape} and {kd.shape}")
        nu = kp.size
        super().__init__(
            nu + 6,
            nu,
            effort_limit,
            np.full(nu, -np.inf) if u_lb is None else u_lb,
            np.full(nu, np.inf) if u_ub is None else u_ub,
        )
        self.kp = kp.copy()
        self.kd = kd.copy()

    def _effective_damping(self, dt: float) -> np.ndarray:
        """Kp dt + Kd [N m s/rad]: the damping of the end-of-step PD law."""
        return self.kp * dt + self.kd

    @classmethod
    def from_robot(cls, robot) -> PDActuation:
        """Gains of the robot's MuJoCo position actuators (joint order), its effort limits and ctrl ranges."""
        mj = robot.mj_model
        act = np.asarray(robot.mj_actuators, dtype=int)
        if act.size != robot.nu:
            raise InvalidInputError(f"{robot.name}: {act.size} MuJoCo actuators for {robot.nu} joints")
        kp = mj.actuator_gainprm[act, 0].copy()
        kd = -mj.actuator_biasprm[act, 2]
        if not np.allclose(mj.actuator_biasprm[act, 1], -kp):
            raise InvalidInputError(f"{robot.name}: actuators are not position actuators (biasprm[1] != -kp)")
        limited = mj.actuator_ctrllimited[act].astype(bool)
        lb = np.where(limited, mj.actuator_ctrlrange[act, 0], -np.inf)
        ub = np.where(limited, mj.actuator_ctrlrange[act, 1], np.inf)
        return cls(kp, kd, robot.effort_limit, lb, ub)

    def implicit_armature(self, dt: float, theta: float = 1.0) -> np.ndarray:
        """θ (dt Kd + dt² Kp) on the actuated dofs: the inertia the implicit PD adds over a step of
        ``dt`` evaluated at ``theta`` along it (see integrated.py); pairs with ``calc(..., theta dt)``."""
        out = np.zeros(self.nv)
        out[6:] = theta * (dt * self.kd + dt * dt * self.kp)
        return out

    def calc(self, data: ActuationData, q: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float = 0.0) -> np.ndarray:
        """tau_j = Kp (u - q_j - dt v_j) - Kd v_j (dt = 0: the continuous PD torque)."""
        return self.torque(data, q, v, u, self._effective_damping(dt))

    def torque(self, data: ActuationData, q: np.ndarray, v: np.ndarray, u: np.ndarray, damping: np.ndarray) -> np.ndarray:
        """:meth:`calc` with its damping ``Kp dt + Kd`` [N m s/rad] given (a knot of fixed dt computes it once)."""
        tj = data.tau[6:]
        data.tau[:6] = 0.0
        np.subtract(u, q[7:], out=tj)
        tj *= self.kp
        tj -= damping * v[6:]
        return data.tau

    def calc_diff(self, data: ActuationData, q: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float = 0.0) -> None:
        np.negative(self.kp, out=data.dtau_dqj)
        np.negative(self._effective_damping(dt), out=data.dtau_dvj)
        data.dtau_du[:] = self.kp
