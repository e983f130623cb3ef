"""Capacitive proximity sensors (CPS) of the skin.

Paper model (Sec. III-D): the reading of electrode i is
``z_i = alpha_i / d_i + sum_{j != i} C_ij``, with d_i [m] the distance from the
site to the obstacle surface (parallel-plate analog plus mutual capacitance).
No reading (z = 0) beyond the sensing range. The paper's CPS configuration uses
the range-normalised form ``c_i = 1 - d_i / r_max`` (Eq. 5) inside the range,
the "unnormalized CPS" configuration the raw reading.

Two implementations that must agree:

* :class:`CPSModel` predicts distances and readings from a Pinocchio data (the
  kinematics contract of :mod:`wbc_avoid.kinematics`) and an obstacle position,
  with Jacobians with respect to the configuration tangent and the obstacle.
* :func:`cps_distances_mujoco` reads the ground truth from a MuJoCo simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError
from ..robot import Robot

__all__ = ["CPSConfig", "CPSData", "CPSModel", "cps_distances_mujoco"]


@dataclass(frozen=True)
class CPSConfig:
    """CPS parameters.

    Attributes:
        sensing_range: r_max [m]; no reading beyond it.
        alpha: alpha_i (scalar or one per site) [m], permittivity/area factor.
        coupling: mutual capacitance matrix C (n x n), diagonal ignored; None = no coupling.
        min_distance: floor on d_i [m] in 1/d_i (a touching obstacle reads alpha / min_distance).
    """

    sensing_range: float = 0.25
    alpha: float | np.ndarray = 1.0
    coupling: np.ndarray | None = field(default=None, repr=False)
    min_distance: float = 0.01

    def __post_init__(self) -> None:
        if not np.isfinite(self.sensing_range) or self.sensing_range <= 0:
            raise InvalidInputError(f"CPS sensing_range must be a positive distance in m, got {self.sensing_range}")
        if self.min_distance <= 0:
            raise InvalidInputError(f"CPS min_distance must be positive, got {self.min_distance}")
        if np.any(np.asarray(self.alpha) <= 0):
            raise InvalidInputError("CPS alpha must be positive")


class CPSData:
    """Buffers of one CPS evaluation (n sites, nv velocity dimension).

    d: surface distances [m]; in_range: d <= r_max; z: raw readings (0 out of
    range); c: normalised readings 1 - d / r_max (0 out of range);
    positions: site positions [m] (n, 3); d_q: dd/dq (n, nv); d_obs: dd/dp_obs (n, 3).
    """

    def __init__(self, n: int, nv: int) -> None:
        self.positions = np.zeros((n, 3))
        self.offsets = np.zeros((n, 3))
        self.d = np.zeros(n)
        self.in_range = np.zeros(n, dtype=bool)
        self.z = np.zeros(n)
        self.c = np.zeros(n)
        self.d_q = np.zeros((n, nv))
        self.d_obs = np.zeros((n, 3))


class CPSModel:
    """Differentiable CPS prediction for the skin sites of a robot."""

    def __init__(self, robot: Robot, config: CPSConfig | None = None, obstacle_radius: float = 0.15) -> None:
        self.config = config or CPSConfig()
        self.model = robot.model
        self.sites = robot.cps_sites
        self.frame_ids = tuple(int(f) for f in robot.cps_frame_ids)
        self.n = len(self.sites)
        self.obstacle_radius = float(obstacle_radius)
        alpha = np.broadcast_to(np.asarray(self.config.alpha, dtype=float), (self.n,))
        self.alpha = alpha.copy()
        if self.config.coupling is None:
            self.coupling_offset = np.zeros(self.n)
        else:
            coupling = np.asarray(self.config.coupling, dtype=float)
            if coupling.shape != (self.n, self.n):
                raise InvalidInputError(f"CPS coupling must be ({self.n}, {self.n}), got {coupling.shape}")
            self.coupling_offset = coupling.sum(axis=1) - np.diag(coupling)

    def create_data(self) -> CPSData:
        return CPSData(self.n, self.model.nv)

    def calc(self, data: CPSData, pin_data: pin.Data, p_obs: np.ndarray) -> None:
        """Distances and readings; ``pin_data`` holds updated frame placements."""
        for k, fid in enumerate(self.frame_ids):
            data.positions[k] = pin_data.oMf[fid].translation
        np.subtract(data.positions, p_obs, out=data.offsets)
        centre = np.linalg.norm(data.offsets, axis=1)
        data.d[:] = centre - self.obstacle_radius
        r_max = self.config.sensing_range
        np.less_equal(data.d, r_max, out=data.in_range)
        inv = self.alpha / np.maximum(data.d, self.config.min_distance)
        data.z[:] = np.where(data.in_range, inv + self.coupling_offset, 0.0)
        data.c[:] = np.where(data.in_range, 1.0 - data.d / r_max, 0.0)

    def calc_diff(self, data: CPSData, pin_data: pin.Data, p_obs: np.ndarray) -> None:
        """dd/dq (tangent) and dd/dp_obs; joint Jacobians are computed in ``pin_data``."""
        centre = data.d + self.obstacle_radius
        unit = data.offsets / centre[:, None]
        data.d_obs[:] = -unit
        for k, fid in enumerate(self.frame_ids):
            jac = pin.getFrameJacobian(self.model, pin_data, int(fid), pin.LOCAL_WORLD_ALIGNED)
            data.d_q[k] = unit[k] @ jac[:3]

    def reading_derivatives(self, data: CPSData) -> tuple[np.ndarray, np.ndarray]:
        """dz/dd and dc/dd per site (0 out of range; z is clamped below min_distance)."""
        dz = np.where(data.in_range & (data.d > self.config.min_distance), -self.alpha / np.maximum(data.d, 1e-12) ** 2, 0.0)
        dc = np.where(data.in_range, -1.0 / self.config.sensing_range, 0.0)
        return dz, dc


def cps_distances_mujoco(robot: Robot, mj_data: mujoco.MjData, obstacle_geom: int, sites: tuple[str, ...] | None = None) -> np.ndarray:
    """Ground truth: distance [m] from each CPS site to the obstacle geom's surface in a MuJoCo simulation."""
    mj = robot.mj_model
    if mj.geom_type[obstacle_geom] != int(mujoco.mjtGeom.mjGEOM_SPHERE):
        raise InvalidInputError(f"obstacle geom {mj.geom(obstacle_geom).name!r} is not a sphere")
    ids = [robot.mj_site_id(s) for s in (sites or robot.cps_sites)]
    offsets = mj_data.site_xpos[ids] - mj_data.geom_xpos[obstacle_geom]
    return np.linalg.norm(offsets, axis=1) - mj.geom_size[obstacle_geom, 0]
