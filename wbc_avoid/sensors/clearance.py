"""Signed clearance between the obstacle sphere and every robot collision shape (coal).

A fixed list of pairs, one row per collision geometry of ``robot.geom_model``
(so rows never reorder), gives the signed distance [m] (negative when
penetrating), the witness points on the link and on the obstacle, the unit
normal n from the link towards the obstacle, and the Jacobians

    d clearance / dq     = -n^T J(p_link)   (J: world-aligned point Jacobian),
    d clearance / dp_obs =  n^T,

exact for a sphere (the distance to a convex shape is differentiable wherever
the normal is unique). ``link_min`` reduces rows to one clearance per link.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError
from ..robot import Robot

__all__ = ["ClearanceData", "ClearanceModel"]


class ClearanceData:
    """Buffers: clearance (n,), link/obstacle witness points (n, 3), normals (n, 3), d_q (n, nv), d_obs (n, 3)."""

    def __init__(self, geom_model: pin.GeometryModel, nv: int) -> None:
        n = geom_model.ngeoms
        self.geom_data = pin.GeometryData(geom_model)
        self.clearance = np.zeros(n)
        self.p_link = np.zeros((n, 3))
        self.p_obs = np.zeros((n, 3))
        self.normal = np.zeros((n, 3))
        self.d_q = np.zeros((n, nv))
        self.d_obs = np.zeros((n, 3))
        self.request = coal.DistanceRequest()
        self.result = coal.DistanceResult()


class ClearanceModel:
    """Obstacle-to-link clearances of a robot from coal distance queries."""

    def __init__(self, robot: Robot, obstacle_radius: float = 0.15) -> None:
        self.model = robot.model
        self.geom_model = robot.geom_model
        self.names = tuple(o.name for o in robot.geom_model.geometryObjects)
        self.parent_joints = tuple(int(o.parentJoint) for o in robot.geom_model.geometryObjects)
        body_of_joint = {f.parentJoint: f.name for f in robot.model.frames if f.type == pin.FrameType.BODY}
        self.links = tuple(body_of_joint[j] for j in self.parent_joints)
        self.obstacle_radius = float(obstacle_radius)
        self.sphere = coal.Sphere(self.obstacle_radius)

    def create_data(self) -> ClearanceData:
        return ClearanceData(self.geom_model, self.model.nv)

    def calc(self, data: ClearanceData, pin_data: pin.Data, p_obs: np.ndarray) -> None:
        """Clearances and witness points; ``pin_data`` holds updated joint placements."""
        pin.updateGeometryPlacements(self.model, pin_data, self.geom_model, data.geom_data)
        sphere_pose = pin.SE3(np.eye(3), np.asarray(p_obs, dtype=float))
        for k, obj in enumerate(self.geom_model.geometryObjects):
            data.result.clear()
            dist = coal.distance(obj.geometry, data.geom_data.oMg[k], self.sphere, sphere_pose, data.request, data.result)
            data.clearance[k] = dist
            p1, p2 = data.result.getNearestPoint1(), data.result.getNearestPoint2()
            data.p_link[k] = p1
            data.p_obs[k] = p2
            gap = p2 - p1
            norm = np.linalg.norm(gap)
            # Separated: the witness segment gives n; penetrating: coal's normal (from shape 1 to 2).
            data.normal[k] = gap / norm if dist > 0.0 and norm > 1e-12 else np.asarray(data.result.normal)

    def calc_diff(self, data: ClearanceData, pin_data: pin.Data, p_obs: np.ndarray) -> None:
        """Jacobians of the clearances; joint Jacobians computed in ``pin_data``."""
        for k, joint in enumerate(self.parent_joints):
            jac = pin.getJointJacobian(self.model, pin_data, joint, pin.LOCAL_WORLD_ALIGNED)
            lever = data.p_link[k] - pin_data.oMi[joint].translation
            point_jac = jac[:3] - np.cross(lever, jac[3:].T).T  # v_p = v_o + w x r = v_o - r x w
            data.d_q[k] = -data.normal[k] @ point_jac
        data.d_obs[:] = data.normal

    def along(self, data: ClearanceData, pin_data: pin.Data, xs: np.ndarray, obstacle: np.ndarray) -> tuple[float, int, str]:
        """The smallest clearance [m] between a trajectory and the obstacle predicted along it:
        ``(clearance, knot, shape name)`` over the states ``xs`` (K, nx) against the centres
        ``obstacle`` (K, 3), knot by knot, every collision shape. ``pin_data`` (a data of this
        model) is overwritten with each knot's joint placements."""
        xs, obstacle = np.asarray(xs, dtype=float), np.asarray(obstacle, dtype=float)
        if xs.ndim != 2 or obstacle.shape != (xs.shape[0], 3):
            raise InvalidInputError(f"ClearanceModel.along: states (K, nx) and obstacle centres (K, 3); got {xs.shape}, {obstacle.shape}")
        best = (np.inf, -1, "")
        nq = self.model.nq
        for k in range(xs.shape[0]):
            pin.forwardKinematics(self.model, pin_data, xs[k, :nq])  # the joint placements calc reads
            self.calc(data, pin_data, obstacle[k])
            i = int(np.argmin(data.clearance))
            if data.clearance[i] < best[0]:
                best = (float(data.clearance[i]), k, self.names[i])
        return best

    def link_min(self, data: ClearanceData) -> dict[str, float]:
        """Smallest clearance [m] per link."""
        out: dict[str, float] = {}
        for link, value in zip(self.links, data.clearance, strict=True):
            out[link] = min(out.get(link, np.inf), float(value))
        return out
