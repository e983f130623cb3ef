"""Time-of-flight imagers (SparkFun VL53L5CX) of the skin.

Each ToF site carries an 8 x 8 zone imager with a 45 deg square field of view
looking along the site's z-axis. A zone measures the distance [m] along its
central ray to the first surface it hits (a depth camera with one ray per zone,
as in the paper). Output rule of the VL53L5CX: 0 when the distance is outside
0.02-4 m (no target); error within +-15 mm below 0.2 m and +-5 % above. Noise is
off by default (the paper's noiseless baseline) and uniform within those bounds
when a seeded generator is given.

* :class:`ToFModel` predicts the depth images from the robot configuration and
  the obstacle sphere (ray-sphere intersection), with Jacobians.
* :func:`tof_depths_mujoco` casts the same rays in a MuJoCo simulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError
from ..robot import Robot

__all__ = ["ToFConfig", "ToFData", "ToFModel", "tof_depths_mujoco", "vl53l5cx_output", "zone_directions"]

MIN_RANGE = 0.02  # [m]
MAX_RANGE = 4.0  # [m]


@dataclass(frozen=True)
class ToFConfig:
    """ToF parameters: zones per side, field of view [rad], sensing range [m] (<= 4 m)."""

    resolution: int = 8
    fov: float = np.deg2rad(45.0)
    sensing_range: float = MAX_RANGE

    def __post_init__(self) -> None:
        if self.resolution < 1:
            raise InvalidInputError(f"ToF resolution must be >= 1, got {self.resolution}")
        if not 0 < self.fov < np.pi:
            raise InvalidInputError(f"ToF field of view must be in (0, pi) rad, got {self.fov}")
        if not np.isfinite(self.sensing_range) or self.sensing_range <= 0:
            raise InvalidInputError(f"ToF sensing_range must be a positive distance in m, got {self.sensing_range}")


def zone_directions(resolution: int = 8, fov: float = np.deg2rad(45.0)) -> np.ndarray:
    """Unit ray directions (resolution^2, 3) in the site frame, row-major over (y, x) zones."""
    edges = np.tan(0.5 * fov)
    centres = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    gx, gy = np.meshgrid(centres * edges, centres * edges)
    rays = np.stack([gx.ravel(), gy.ravel(), np.ones(resolution * resolution)], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def vl53l5cx_output(distance: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """Sensor output [m] from true distances [m] (np.inf = no hit): 0 outside 0.02-4 m, optional noise."""
    distance = np.asarray(distance, dtype=float)
    valid = (distance >= MIN_RANGE) & (distance <= MAX_RANGE)
    out = np.where(valid, distance, 0.0)
    if rng is not None:
        bound = np.where(distance < 0.2, 0.015, 0.05 * np.where(valid, distance, 0.0))
        out = np.where(valid, out + rng.uniform(-1.0, 1.0, size=out.shape) * bound, 0.0)
    return out


class ToFData:
    """Buffers of one ToF evaluation (n sensors x m zones).

    depth: distance along each ray to the obstacle [m], np.inf without a hit;
    hit: the ray meets the obstacle within the sensing range; origins (n, 3) and
    rays (n, m, 3) in the world; depth_q (n, m, nv) and depth_obs (n, m, 3) are
    the Jacobians of depth (0 where there is no hit).
    """

    def __init__(self, n: int, m: int, nv: int) -> None:
        self.origins = np.zeros((n, 3))
        self.rotations = np.zeros((n, 3, 3))
        self.rays = np.zeros((n, m, 3))
        self.depth = np.full((n, m), np.inf)
        self.hit = np.zeros((n, m), dtype=bool)
        self.depth_q = np.zeros((n, m, nv))
        self.depth_obs = np.zeros((n, m, 3))


class ToFModel:
    """Differentiable ToF depth images against a spherical obstacle."""

    def __init__(self, robot: Robot, config: ToFConfig | None = None, obstacle_radius: float = 0.15) -> None:
        self.config = config or ToFConfig()
        self.model = robot.model
        self.sites = robot.tof_sites
        self.frame_ids = tuple(int(f) for f in robot.tof_frame_ids)
        self.n = len(self.sites)
        self.local_rays = zone_directions(self.config.resolution, self.config.fov)
        self.m = len(self.local_rays)
        self.obstacle_radius = float(obstacle_radius)

    def create_data(self) -> ToFData:
        return ToFData(self.n, self.m, self.model.nv)

    def calc(self, data: ToFData, pin_data: pin.Data, p_obs: np.ndarray) -> None:
        """Depths along every zone's ray; ``pin_data`` holds updated frame placements."""
        for k, fid in enumerate(self.frame_ids):
            placement = pin_data.oMf[fid]
            data.origins[k] = placement.translation
            data.rotations[k] = placement.rotation
        np.einsum("nij,mj->nmi", data.rotations, self.local_rays, out=data.rays)
        rel = data.origins - p_obs  # m = o - c
        b = np.einsum("nmi,ni->nm", data.rays, rel)
        h = b * b - (np.einsum("ni,ni->n", rel, rel) - self.obstacle_radius**2)[:, None]
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(np.maximum(h, 0.0))
        hit = (h > 0.0) & (t > 0.0) & (t <= self.config.sensing_range)
        data.hit[:] = hit
        data.depth[:] = np.where(hit, t, np.inf)

    def calc_diff(self, data: ToFData, pin_data: pin.Data, p_obs: np.ndarray) -> None:
        """d depth / dq (tangent) and d depth / dp_obs for the rays that hit; joint Jacobians computed."""
        data.depth_q[:] = 0.0
        data.depth_obs[:] = 0.0
        sensors = np.flatnonzero(data.hit.any(axis=1))
        for k in sensors:
            zones = np.flatnonzero(data.hit[k])
            w = data.rays[k, zones]  # (z, 3)
            rel = data.origins[k] - p_obs
            b = w @ rel
            sq = np.sqrt(b * b - (rel @ rel - self.obstacle_radius**2))
            dt_dm = -w - (b[:, None] * w - rel[None, :]) / sq[:, None]  # d t / d(o - c)
            dt_dw = -rel[None, :] * (1.0 + b / sq)[:, None]  # d t / d w
            jac = pin.getFrameJacobian(self.model, pin_data, int(self.frame_ids[k]), pin.LOCAL_WORLD_ALIGNED)
            # do = J_lin dq; dw = (J_ang dq) x w  =>  dt/dw . dw = (w x dt/dw) . J_ang dq
            data.depth_q[k, zones] = dt_dm @ jac[:3] + np.cross(w, dt_dw) @ jac[3:]
            data.depth_obs[k, zones] = -dt_dm


def tof_depths_mujoco(
    robot: Robot,
    mj_data: mujoco.MjData,
    obstacle_geom: int,
    config: ToFConfig | None = None,
    obstacle_only: bool = True,
) -> np.ndarray:
    """Ground truth by MuJoCo ray casts: (n, m) distances [m] to the first surface, np.inf without a hit.

    With ``obstacle_only`` (default) only the obstacle geom is seen, as by the
    differentiable prediction. Otherwise every geom is seen but those of the
    sensor's own body, and a zone reads the first surface whatever it is.
    """
    config = config or ToFConfig()
    mj = robot.mj_model
    local = zone_directions(config.resolution, config.fov)
    out = np.full((len(robot.tof_sites), len(local)), np.inf)
    geomid = np.zeros(1, dtype=np.int32)
    for k, name in enumerate(robot.tof_sites):
        sid = robot.mj_site_id(name)
        origin = mj_data.site_xpos[sid]
        rays = local @ mj_data.site_xmat[sid].reshape(3, 3).T
        for j, ray in enumerate(rays):
            if obstacle_only:
                pos, mat = mj_data.geom_xpos[obstacle_geom], mj_data.geom_xmat[obstacle_geom]
                dist = mujoco.mju_rayGeom(pos, mat, mj.geom_size[obstacle_geom], origin, ray, mj.geom_type[obstacle_geom])
            else:
                dist = mujoco.mj_ray(mj, mj_data, origin, ray, None, True, int(mj.site_bodyid[sid]), geomid)
            if 0.0 <= dist <= config.sensing_range:
                out[k, j] = dist
    return out
