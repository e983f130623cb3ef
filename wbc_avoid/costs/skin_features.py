"""Skin features: CPS distances, ToF ranges, site positions and viewing axes against a spherical obstacle.

These are :class:`~wbc_avoid.costs.features.Feature` s whose value depends on
the obstacle sphere (centre ``p_obs`` [m], radius R [m]). The obstacle centre is
a *model parameter* of the feature, not part of the state: a residual over these features
takes the position predicted at its knot as the knot parameter
:data:`~wbc_avoid.costs.residuals.OBSTACLE` and hands it to them with
:meth:`ObstacleFeature.set_obstacle` (every knot owns its own feature objects). Until it is set
the obstacle sits at :data:`FAR_AWAY`, out of range of every sensor.

Sparsity ("gating"). Only sensors near the obstacle can be active in the
avoidance costs. A feature built with ``active_range=r`` writes the Jacobian
rows of the sensors whose site-to-obstacle-surface distance is ``<= r`` and
leaves the other rows zero. The *values* are always exact for every sensor; the
gated Jacobian is exact for any residual that does not depend on the gated
sensors (which is the case of every avoidance term when ``r`` is the sensing
range: their entries and centroid weights are identically zero there).

Speed. Reading ``pin_data.oMf[f]`` costs microseconds per frame from Python,
and the 121 skin sites of the H12 hang off only 6 joints. A
:class:`SkinKinematics` therefore computes all site placements at once from
their parent joints' placements (``oMf = oMi[parent] * placement``, what
``updateFramePlacements`` computes) and site Jacobians from the parent joints'
Jacobians (``J_lin = J_lin,joint - [r]x J_ang,joint``, r = site - joint
origin). One object is shared by every skin feature of a knot
(:func:`~wbc_avoid.costs.avoidance.avoidance_terms` does so) and caches its
results for one (``pin_data`` object, ``x``) pair: the kinematics contract
(``calc`` then ``calc_diff`` at one point) makes them valid; a new ``x`` or a
new data object recomputes them. Features cache what they derive (distances,
rays) for the same key and obstacle. Caches never change a result.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np
import pinocchio as pin

from ..robot import Robot
from ..sensors.cps import CPSConfig, CPSModel
from ..sensors.tof import MAX_RANGE, ToFConfig, ToFModel
from . import CostConfigError
from .features import Feature

__all__ = [
    "FAR_AWAY",
    "CPSDistances",
    "ObstacleFeature",
    "SkinKinematics",
    "SiteAxes",
    "SitePositions",
    "ToFRanges",
]

FAR_AWAY = np.array([0.0, 0.0, 1.0e6])
"""Default obstacle centre [m]: out of range of every sensor."""


def _rows3(sensors: np.ndarray) -> np.ndarray:
    """Rows 3k, 3k+1, 3k+2 of each sensor k."""
    return (3 * sensors[:, None] + np.arange(3)).reshape(-1)


class SkinKinematics:
    """World placements and Jacobians of a set of frames, read through their parent joints, cached per (pin_data, x).

    Args:
        model: the Pinocchio model.
        frame_ids: the frames (duplicates are merged).
    """

    def __init__(self, model: pin.Model, frame_ids: Sequence[int]) -> None:
        self.model = model
        self.nv = model.nv
        self.frame_ids = tuple(sorted({int(f) for f in frame_ids}))
        self.row = {f: k for k, f in enumerate(self.frame_ids)}
        parents = np.array([model.frames[f].parentJoint for f in self.frame_ids], dtype=int)
        joints, self._joint_of = np.unique(parents, return_inverse=True)
        self.joints = tuple(int(j) for j in joints)
        self._local = np.array([model.frames[f].placement.homogeneous for f in self.frame_ids])
        self._oMi = np.zeros((len(self.joints), 4, 4))
        self._Jj = np.zeros((len(self.joints), 6, self.nv))
        self.H = np.zeros((len(self.frame_ids), 4, 4))
        self.positions = self.H[:, :3, 3]  # views, updated in place
        self.rotations = self.H[:, :3, :3]
        self.version = 0  # incremented at every recomputation
        self._key_data: pin.Data | None = None
        self._key_x = np.zeros(0)
        self._jac_version = -1

    def rows(self, frame_ids: Sequence[int]) -> np.ndarray:
        """Rows of the given frames in :attr:`positions` / :attr:`rotations`."""
        return np.array([self.row[int(f)] for f in frame_ids], dtype=int)

    def update(self, pin_data: pin.Data, x: np.ndarray) -> None:
        """Placements at the kinematics stored in ``pin_data`` (at state ``x``); no-op when already done."""
        if self._key_data is pin_data and self._key_x.shape == x.shape and np.array_equal(self._key_x, x):
            return
        for k, j in enumerate(self.joints):
            self._oMi[k] = pin_data.oMi[j].homogeneous
        np.matmul(self._oMi[self._joint_of], self._local, out=self.H)
        self._key_data = pin_data
        self._key_x = np.array(x, dtype=float, copy=True)
        self.version += 1

    def _joint_terms(self, pin_data: pin.Data, x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Parent-joint Jacobians (k, 6, nv) and levers site - joint origin (k, 3) of the frames in ``rows``."""
        self.update(pin_data, x)
        if self._jac_version != self.version:
            for k, j in enumerate(self.joints):
                self._Jj[k] = pin.getJointJacobian(self.model, pin_data, j, pin.LOCAL_WORLD_ALIGNED)
            self._jac_version = self.version
        joint = self._joint_of[rows]
        return self._Jj[joint], self.positions[rows] - self._oMi[joint, :3, 3]

    def jacobians(self, pin_data: pin.Data, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """World-aligned Jacobians (k, 6, nv) of the frames in ``rows``; needs the joint Jacobians in ``pin_data``."""
        jj, lever = self._joint_terms(pin_data, x, rows)
        # v_site = v_joint + w x r: J_lin += -[r]x J_ang, column c = J_ang[:, c] x r
        jj[:, :3] += _cross_cols(jj[:, 3:], lever)
        return jj

    def project(self, pin_data: pin.Data, x: np.ndarray, rows: np.ndarray, lin: np.ndarray, ang: np.ndarray | None = None) -> np.ndarray:
        """Rows ``lin_k' J_lin,k + ang_k' J_ang,k`` (k, nv) of the frames in ``rows`` without forming their Jacobians.

        With ``J_lin = J_lin,joint - [r]x J_ang,joint``: ``lin' J_lin = lin' J_lin,joint + (r x lin)' J_ang,joint``.
        """
        jj, lever = self._joint_terms(pin_data, x, rows)
        a = _cross(lever, lin) if ang is None else _cross(lever, lin) + ang
        return np.einsum("ki,kiv->kv", lin, jj[:, :3]) + np.einsum("ki,kiv->kv", a, jj[:, 3:])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (k, 3) arrays (np.cross has a large fixed overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _cross_cols(cols: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(k, 3, nv): every column c of cols[k] crossed with r[k] (cols[k][:, c] x r[k])."""
    out = np.empty_like(cols)
    rx, ry, rz = (r[:, i, None] for i in range(3))
    out[:, 0] = cols[:, 1] * rz - cols[:, 2] * ry
    out[:, 1] = cols[:, 2] * rx - cols[:, 0] * rz
    out[:, 2] = cols[:, 0] * ry - cols[:, 1] * rx
    return out


def set_features_obstacle(features, p_obs: np.ndarray) -> None:
    """Set the obstacle centre [m] on every :class:`ObstacleFeature` among ``features`` (others are skipped)."""
    for f in features:
        if isinstance(f, ObstacleFeature):
            f.set_obstacle(p_obs)


class ObstacleFeature(Feature):
    """A feature over skin sites that depends on the obstacle sphere; ``p_obs`` is settable per knot.

    Args:
        name, size, model: as :class:`Feature`.
        frame_ids: the sites (one sensor each).
        obstacle_radius: R [m] of the obstacle sphere.
        active_range: gate [m] on the site-to-surface distance beyond which
            Jacobian rows are left zero; None = every row (no gating).
        kinematics: a :class:`SkinKinematics` covering ``frame_ids`` to share
            with the other features of the knot (default: a new one).
    """

    def __init__(
        self,
        name: str,
        size: int,
        model: pin.Model,
        frame_ids: Sequence[int],
        obstacle_radius: float,
        active_range: float | None,
        kinematics: SkinKinematics | None = None,
    ) -> None:
        super().__init__(name, size, model)
        if not np.isfinite(obstacle_radius) or obstacle_radius < 0:
            raise CostConfigError(f"{name}: obstacle_radius must be a finite distance >= 0 in m, got {obstacle_radius}")
        if active_range is not None and not active_range > 0:
            raise CostConfigError(f"{name}: active_range must be > 0 m or None, got {active_range}")
        self.frame_ids = tuple(int(f) for f in frame_ids)
        if not self.frame_ids:
            raise CostConfigError(f"{name}: needs at least one site")
        self.n = len(self.frame_ids)
        self.obstacle_radius = float(obstacle_radius)
        self.active_range = None if active_range is None else float(active_range)
        self.kin = kinematics if kinematics is not None else SkinKinematics(model, self.frame_ids)
        if kinematics is not None and not set(self.frame_ids) <= set(kinematics.frame_ids):
            raise CostConfigError(f"{name}: the shared SkinKinematics does not cover this feature's sites")
        self._kin_rows = self.kin.rows(self.frame_ids)
        self.p_obs = FAR_AWAY.copy()
        self._seen = (-1, -1)  # (kinematics id, version) the derived quantities were computed at
        self._active = np.arange(self.n)
        self.surface_distance = np.zeros(self.n)  # site-to-obstacle-surface distances [m]
        self.positions = np.zeros((self.n, 3))

    def set_obstacle(self, p_obs: np.ndarray) -> None:
        """Set the obstacle centre [m] (world frame) this feature measures against."""
        p = np.asarray(p_obs, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise CostConfigError(f"{self.name}: obstacle position must be 3 finite numbers, got {p_obs!r}")
        self.p_obs[:] = p
        self._seen = (-1, -1)

    def _read(self, pin_data: pin.Data, x: np.ndarray) -> bool:
        """Update placements and distances; True when they were recomputed."""
        self.kin.update(pin_data, x)
        key = (id(self.kin), self.kin.version)
        if key == self._seen:
            return False
        self.positions[:] = self.kin.positions[self._kin_rows]
        self.surface_distance[:] = np.linalg.norm(self.positions - self.p_obs, axis=1) - self.obstacle_radius
        self._derive()
        self._seen = key
        return True

    def _derive(self) -> None:
        """Quantities a subclass derives from positions (hook)."""

    def _gate(self) -> np.ndarray:
        """Indices of the sensors whose Jacobian rows are written (also kept for :meth:`active_rows`)."""
        if self.active_range is None:
            self._active = np.arange(self.n)
        else:
            self._active = np.flatnonzero(self.surface_distance <= self.active_range)
        return self._active

    def active_rows(self) -> np.ndarray:
        """Rows of phi whose Jacobian the last ``jacobian`` call wrote (the others are zero)."""
        per = self.size // self.n
        return (per * self._active[:, None] + np.arange(per)).reshape(-1)

    def _jacobians(self, pin_data: pin.Data, x: np.ndarray, sensors: np.ndarray) -> np.ndarray:
        return self.kin.jacobians(pin_data, x, self._kin_rows[sensors])

    def _surface_distance_rows(self, pin_data: pin.Data, x: np.ndarray, sensors: np.ndarray) -> np.ndarray:
        """Jacobian rows (k, nv) of d_i = ‖p_i − c‖ − R: the outward unit vector times J_lin."""
        unit = (self.positions[sensors] - self.p_obs) / (self.surface_distance[sensors] + self.obstacle_radius)[:, None]
        return self.kin.project(pin_data, x, self._kin_rows[sensors], unit)


class SitePositions(ObstacleFeature):
    """World positions [m] of a list of sites, stacked (3n): J rows = world-aligned linear Jacobians.

    With ``active_range`` only the rows of sites within that distance of the
    obstacle surface are written (see the module docstring).
    """

    def __init__(
        self,
        name: str,
        model: pin.Model,
        frame_ids: Sequence[int],
        obstacle_radius: float = 0.15,
        active_range: float | None = None,
        kinematics: SkinKinematics | None = None,
    ) -> None:
        super().__init__(name, 3 * len(frame_ids), model, frame_ids, obstacle_radius, active_range, kinematics)

    def value(self, pin_data, x, out):
        self._read(pin_data, x)
        out[:] = self.positions.reshape(-1)

    def expression(self, kin):
        return ca.vertcat(*(kin.frame_placement(f)[1] for f in self.frame_ids))

    def jacobian(self, pin_data, x, out):
        self._read(pin_data, x)
        if self.active_range is not None:
            out[:, : self.nv] = 0.0
        sensors = self._gate()
        jac = self._jacobians(pin_data, x, sensors)
        out[_rows3(sensors), : self.nv] = jac[:, :3].reshape(-1, self.nv)


class SiteAxes(ObstacleFeature):
    """World directions (unit, 3n) of one axis of each site (default z: the ToF viewing direction).

    d a = w x a, so J rows = -[a]x J_ang. Gated like :class:`SitePositions`.
    """

    def __init__(
        self,
        name: str,
        model: pin.Model,
        frame_ids: Sequence[int],
        axis: int = 2,
        obstacle_radius: float = 0.15,
        active_range: float | None = None,
        kinematics: SkinKinematics | None = None,
    ) -> None:
        if axis not in (0, 1, 2):
            raise CostConfigError(f"{name}: axis must be 0, 1 or 2, got {axis!r}")
        super().__init__(name, 3 * len(frame_ids), model, frame_ids, obstacle_radius, active_range, kinematics)
        self.axis = int(axis)

    def value(self, pin_data, x, out):
        self._read(pin_data, x)
        out[:] = self.kin.rotations[self._kin_rows, :, self.axis].reshape(-1)

    def expression(self, kin):
        return ca.vertcat(*(kin.frame_placement(f)[0][:, self.axis] for f in self.frame_ids))

    def jacobian(self, pin_data, x, out):
        self._read(pin_data, x)
        if self.active_range is not None:
            out[:, : self.nv] = 0.0
        sensors = self._gate()
        rows = self._kin_rows[sensors]
        jj, _ = self.kin._joint_terms(pin_data, x, rows)  # J_ang of a site = J_ang of its joint
        a = self.kin.rotations[rows, :, self.axis]  # (k, 3)
        out[_rows3(sensors), : self.nv] = _cross_cols(jj[:, 3:], a).reshape(-1, self.nv)  # -[a]x J_ang


class CPSDistances(ObstacleFeature):
    """Distances d_i [m] from the CPS sites to the obstacle surface: d_i = ‖p_i − p_obs‖ − R (63 on the H12).

    The sites, their frames and R are those of a :class:`wbc_avoid.sensors.CPSModel`
    (same formula as ``CPSModel.calc``, evaluated on all sites at once).
    Jacobian rows ``u_i' J_i`` (u_i the unit vector from the obstacle centre
    to site i, J_i the site's world-aligned linear Jacobian), only for sites
    within ``active_range`` of the obstacle surface when it is given.
    """

    def __init__(
        self,
        name: str,
        robot: Robot,
        obstacle_radius: float = 0.15,
        active_range: float | None = None,
        kinematics: SkinKinematics | None = None,
    ) -> None:
        # The sensing range of the CPS model only affects its readings z, c, not d.
        self.cps = CPSModel(robot, CPSConfig(sensing_range=active_range or 1.0), obstacle_radius=obstacle_radius)
        super().__init__(name, self.cps.n, robot.model, self.cps.frame_ids, obstacle_radius, active_range, kinematics)
        self.sites = self.cps.sites

    def value(self, pin_data, x, out):
        self._read(pin_data, x)
        out[:] = self.surface_distance

    def jacobian(self, pin_data, x, out):
        self._read(pin_data, x)
        if self.active_range is not None:
            out[:, : self.nv] = 0.0
        sensors = self._gate()
        out[sensors, : self.nv] = self._surface_distance_rows(pin_data, x, sensors)

    def expression(self, kin):
        return ca.vertcat(*(ca.norm_2(kin.frame_placement(f)[1] - kin.obstacle) - self.obstacle_radius for f in self.frame_ids))


class ToFRanges(ObstacleFeature):
    """One range [m] per ToF sensor: the nearest zone depth of its 8x8 image against the obstacle sphere.

    The zones and the ray-sphere intersection are those of
    :class:`wbc_avoid.sensors.ToFModel` (depth along each zone's central ray
    to the sphere, hits with 0 < t <= ``sensing_range``), evaluated only for
    the sensors whose surface distance is within ``sensing_range`` (the
    others cannot hit).

    No-hit sentinel: a sensor none of whose zones hits the obstacle within
    ``sensing_range`` reads exactly ``no_hit`` (finite, default
    ``sensing_range``), with a zero Jacobian row. A cost that is active only
    for ``range < no_hit`` (strict), as the ToF proximity of the paper, is then
    exactly zero there.

    A sensor inside the sphere (a predicted collision): with ``inside="signed"`` (default) it reads
    its signed surface distance ``‖p_i − c‖ − R <= 0`` with that distance's Jacobian, so a deeper
    predicted penetration reads less and the cost keeps a gradient that pushes the sensor out
    (continuous with the zone depths, which tend to 0 as the sensor reaches the surface). With
    ``inside="none"`` it sees no hit (the ray starts inside the sphere), which makes a predicted
    collision cost less than a near miss.

    Jacobian row of a sensor with a hit = the Jacobian of the depth of its
    nearest zone (the min is differentiable wherever the nearest zone is
    unique and stays the same; the range jumps when the obstacle leaves that
    zone's ray, a property of the sensor). Only sensors with a hit get rows.

    The VL53L5CX's 0.02 m dead zone (output 0) is not applied: it would switch
    the cost off at contact.
    """

    def __init__(
        self,
        name: str,
        robot: Robot,
        obstacle_radius: float = 0.15,
        sensing_range: float = MAX_RANGE,
        resolution: int = 8,
        fov: float = np.deg2rad(45.0),
        no_hit: float | None = None,
        kinematics: SkinKinematics | None = None,
        inside: str = "signed",
    ) -> None:
        if inside not in ("signed", "none"):
            raise CostConfigError(f"{name}: inside must be 'signed' or 'none', got {inside!r}")
        self.inside = inside
        self.tof = ToFModel(robot, ToFConfig(resolution=resolution, fov=fov, sensing_range=sensing_range), obstacle_radius=obstacle_radius)
        super().__init__(name, self.tof.n, robot.model, self.tof.frame_ids, obstacle_radius, None, kinematics)
        self.sensing_range = float(self.tof.config.sensing_range)
        self.no_hit = self.sensing_range if no_hit is None else float(no_hit)
        if not self.no_hit >= self.sensing_range:
            raise CostConfigError(f"{name}: the no-hit sentinel must be >= sensing_range={self.sensing_range} m, got {no_hit}")
        self.sites = self.tof.sites
        self.local_rays = self.tof.local_rays  # (m, 3) in the site frame
        self.zone = np.zeros(self.n, dtype=int)  # nearest zone of each sensor with a hit
        self.has_hit = np.zeros(self.n, dtype=bool)
        self.range_ = np.full(self.n, self.no_hit)
        self.ray = np.zeros((self.n, 3))  # world direction of the nearest zone's ray
        self.penetrating = np.zeros(self.n, dtype=bool)  # inside the sphere, reading the signed distance

    def _derive(self) -> None:
        self.has_hit[:] = False
        self.penetrating[:] = False
        self.range_[:] = self.no_hit
        if self.inside == "signed":
            inner = self.surface_distance < 0.0
            self.penetrating[inner] = self.has_hit[inner] = True
            self.zone[inner] = -1
            self.range_[inner] = self.surface_distance[inner]
        near = np.flatnonzero(self.surface_distance <= self.sensing_range)
        if near.size == 0:
            return
        rot = self.kin.rotations[self._kin_rows[near]]  # (k, 3, 3)
        rel = self.positions[near] - self.p_obs  # m = o - c
        # b_km = ray_km . rel_k with ray_km = R_k l_m: b = (R_k' rel_k) . l_m (rays are never formed)
        rel_local = np.matmul(rel[:, None, :], rot)[:, 0]  # (k, 3)
        b = rel_local @ self.local_rays.T  # (k, m)
        h = b * b - (np.sum(rel * rel, axis=1) - self.obstacle_radius**2)[:, None]
        t = -b - np.sqrt(np.maximum(h, 0.0))
        hit = (h > 0.0) & (t > 0.0) & (t <= self.sensing_range)
        depth = np.where(hit, t, np.inf)
        zone = np.argmin(depth, axis=1)
        any_hit = hit.any(axis=1) & ~self.penetrating[near]
        idx = near[any_hit]
        self.has_hit[idx] = True
        self.zone[idx] = zone[any_hit]
        self.range_[idx] = depth[any_hit, zone[any_hit]]
        self.ray[idx] = np.matmul(rot[any_hit], self.local_rays[zone[any_hit], :, None])[:, :, 0]

    def value(self, pin_data, x, out):
        self._read(pin_data, x)
        out[:] = self.range_

    def jacobian(self, pin_data, x, out):
        self._read(pin_data, x)
        out[:, : self.nv] = 0.0
        R = self.obstacle_radius
        self._active = np.flatnonzero(self.has_hit)
        inner = np.flatnonzero(self.penetrating)
        if inner.size:
            out[inner, : self.nv] = self._surface_distance_rows(pin_data, x, inner)
        sensors = np.flatnonzero(self.has_hit & ~self.penetrating)
        w = self.ray[sensors]  # (k, 3) nearest-zone rays
        rel = self.positions[sensors] - self.p_obs  # m = o - c
        b = np.einsum("ki,ki->k", w, rel)
        sq = np.sqrt(b * b - (np.einsum("ki,ki->k", rel, rel) - R * R))[:, None]
        # t = -b - sqrt(b^2 - |m|^2 + R^2) (as ToFModel.calc_diff, for the nearest zone only);
        # do = J_lin dq, dw = (J_ang dq) x w  =>  dt = dt/dm . J_lin dq + (w x dt/dw) . J_ang dq
        dt_dm = -w - (b[:, None] * w - rel) / sq
        dt_dw = -rel * (1.0 + b[:, None] / sq)
        out[sensors, : self.nv] = self.kin.project(pin_data, x, self._kin_rows[sensors], dt_dm, _cross(w, dt_dw))
