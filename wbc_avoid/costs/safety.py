"""Physically needed terms the paper's MPC lacked: joint-limit and obstacle-clearance penalties.

* :class:`JointLimitResidual`: ``r = [q_j - (q_max - margin); (q_min + margin) - q_j]``
  (2 n entries, positive beyond the soft limits), meant for the rectify norm
  (MJPC id 8) so that the cost is ~0 inside the range and grows linearly outside.
* :class:`ClearanceResidual`: ``r_k = d_safe - clearance_k`` for every robot
  collision shape (coal signed distance to the obstacle sphere, fixed pair
  order), also for the rectify norm: zero cost while every shape keeps
  ``d_safe`` away, a penalty growing with the penetration of that margin.
  The obstacle position is the knot parameter :data:`~wbc_avoid.costs.residuals.OBSTACLE`.
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np
import pinocchio as pin

from ..robot import Robot
from ..sensors.clearance import ClearanceData, ClearanceModel
from . import CostConfigError
from .residuals import OBSTACLE, Residual, ResidualData

__all__ = ["ClearanceResidual", "ClearanceResidualData", "JointLimitResidual"]


class JointLimitResidual(Residual):
    """Distance [rad] beyond the soft joint limits (``margin`` inside Pinocchio's position limits)."""

    def __init__(self, model: pin.Model, nu: int, margin: float = 0.05) -> None:
        n = model.nq - 7
        super().__init__(2 * n, 2 * model.nv, nu)
        lo, hi = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise CostConfigError("joint limits must be finite for a joint-limit residual")
        if margin < 0 or np.any(hi - lo <= 2 * margin):
            raise CostConfigError(f"margin {margin} rad leaves no admissible range for some joint")
        self.nq, self.nv = model.nq, model.nv
        self.upper = hi - margin
        self.lower = lo + margin

    def create_data(self) -> ResidualData:
        data = super().create_data()
        n = self.nr // 2
        data.Rx[np.arange(n), 6 + np.arange(n)] = 1.0
        data.Rx[n + np.arange(n), 6 + np.arange(n)] = -1.0
        return data

    def calc(self, rdata, x, u, pin_data) -> None:
        qj = x[7 : self.nq]
        n = self.nr // 2
        np.subtract(qj, self.upper, out=rdata.r[:n])
        np.subtract(self.lower, qj, out=rdata.r[n:])

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        pass  # constant Jacobian, written at data creation


class ClearanceResidualData(ResidualData):
    """Residual buffers plus the coal clearance data."""

    __slots__ = ("clearance",)

    def __init__(self, residual: ClearanceResidual) -> None:
        super().__init__(residual.nr, residual.ndx, residual.nu)
        self.clearance: ClearanceData = residual.model.create_data()


class ClearanceResidual(Residual):
    """``d_safe - clearance`` [m] for every collision shape of the robot against the obstacle sphere."""

    def __init__(self, robot: Robot, nu: int, d_safe: float = 0.05, obstacle_radius: float = 0.15) -> None:
        if not np.isfinite(d_safe) or d_safe < 0:
            raise CostConfigError(f"d_safe must be a distance >= 0 in m, got {d_safe}")
        self.model = ClearanceModel(robot, obstacle_radius)
        super().__init__(len(self.model.names), 2 * robot.nv, nu)
        self.nv = robot.nv
        self.d_safe = float(d_safe)
        self.obstacle = np.array([0.0, 0.0, 1e6])  # far away until set

    knot_parameters = MappingProxyType({OBSTACLE: 3})

    def _set_knot_parameter(self, name: str, value: np.ndarray) -> None:
        """The :data:`~wbc_avoid.costs.residuals.OBSTACLE` centre [m] predicted at this knot."""
        self.obstacle[:] = value

    def create_data(self) -> ClearanceResidualData:
        return ClearanceResidualData(self)

    def calc(self, rdata: ClearanceResidualData, x, u, pin_data) -> None:
        self.model.calc(rdata.clearance, pin_data, self.obstacle)
        np.subtract(self.d_safe, rdata.clearance.clearance, out=rdata.r)

    def calc_diff(self, rdata: ClearanceResidualData, x, u, pin_data) -> None:
        self.model.calc_diff(rdata.clearance, pin_data, self.obstacle)
        np.negative(rdata.clearance.d_q, out=rdata.Rx[:, : self.nv])
