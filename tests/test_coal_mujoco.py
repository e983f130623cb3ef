"""coal distances from the obstacle sphere to every robot collision shape match MuJoCo's."""

from __future__ import annotations

import coal
import mujoco
import numpy as np
import pinocchio as pin
from conftest import random_state

OBSTACLE_RADIUS = 0.15
N_CASES = 20


def test_obstacle_distances_match_mujoco(h12):
    mj = h12.mj_model
    obstacle_geom = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "obstacle")
    obstacle_body = mj.geom_bodyid[obstacle_geom]
    assert mj.geom_size[obstacle_geom, 0] == OBSTACLE_RADIUS
    assert mj.body_mass[obstacle_body] == 0.1

    model, data = h12.model, h12.model.createData()
    gmodel = h12.geom_model
    gdata = pin.GeometryData(gmodel)
    sphere = coal.Sphere(OBSTACLE_RADIUS)
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    names = [o.name for o in gmodel.geometryObjects]
    robot_geoms = [g for g in range(mj.ngeom) if mj.geom_bodyid[g] not in (0, obstacle_body)]
    assert sorted(names) == sorted(mj.geom(g).name for g in robot_geoms)

    rng = np.random.default_rng(7)
    checked = penetrating = 0
    for _ in range(N_CASES):
        q, _v = random_state(h12, rng)
        d = mujoco.MjData(mj)
        d.qpos[:] = h12.q_to_mujoco(q)
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, gmodel, gdata)
        # Obstacle near the robot: within 0.5 m (per axis) of a random collision shape.
        target = gdata.oMg[int(rng.integers(len(names)))].translation
        p_obs = target + rng.uniform(-0.5, 0.5, 3)
        adr = mj.jnt_qposadr[mj.body_jntadr[obstacle_body]]
        d.qpos[adr : adr + 3] = p_obs
        d.qpos[adr + 3 : adr + 7] = [1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(mj, d)
        obstacle_pose = pin.SE3(np.eye(3), p_obs)
        for k, name in enumerate(names):
            result.clear()
            dist_coal = coal.distance(sphere, obstacle_pose, gmodel.geometryObjects[k].geometry, gdata.oMg[k], request, result)
            gid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, name)
            fromto = np.zeros(6)
            dist_mj = mujoco.mj_geomDistance(mj, d, obstacle_geom, gid, 10.0, fromto)
            assert abs(dist_coal - dist_mj) < 1e-6, (name, dist_coal, dist_mj)
            checked += 1
            penetrating += dist_mj < 0.0
    assert checked == N_CASES * len(names)
    assert 0 < penetrating < checked  # both separated and penetrating pairs were compared
