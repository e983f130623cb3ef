"""The PD loop alone holds the H12 at ``home`` in MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np


def test_stands_five_seconds_under_pd_at_home(h12):
    mj = h12.mj_model
    assert mj.opt.timestep == 0.002
    d = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, d, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    d.ctrl[h12.mj_actuators] = h12.u_home
    mujoco.mj_forward(mj, d)
    adr = h12.mj_root_qpos
    pelvis0 = d.qpos[adr : adr + 3].copy()
    foot_bodies = {mj.body(f"{side}_ankle_roll_link").id for side in ("left", "right")}
    floor = mj.geom("floor").id
    max_shift = 0.0
    while d.time < 5.0:
        mujoco.mj_step(mj, d)
        max_shift = max(max_shift, float(np.linalg.norm(d.qpos[adr : adr + 3] - pelvis0)))
        for c in d.contact[: d.ncon]:
            if floor in (c.geom1, c.geom2):
                other = c.geom2 if c.geom1 == floor else c.geom1
                body = mj.geom_bodyid[other]
                assert body in foot_bodies or mj.body(body).name == "obstacle", f"{mj.body(body).name} touches the floor at t={d.time:.3f}"
    assert max_shift < 0.01, f"pelvis moved {max_shift * 100:.2f} cm"
    # The feet carry the weight: both soles are in contact at the end.
    soles = {mj.geom(f"{side}_foot_sole").id for side in ("left", "right")}
    touching = {c.geom1 if c.geom2 == floor else c.geom2 for c in d.contact[: d.ncon]}
    assert soles <= touching


def test_home_feet_flat_on_floor(h12):
    mj = h12.mj_model
    d = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, d, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    mujoco.mj_forward(mj, d)
    for side in ("left", "right"):
        site = d.site(f"{side}_foot")
        assert abs(site.xpos[2]) < 1e-9
        np.testing.assert_allclose(site.xmat.reshape(3, 3), np.eye(3), atol=1e-9)
    # Knees slightly bent.
    knees = [h12.joint_names.index(f"{s}_knee_joint") for s in ("left", "right")]
    assert np.all((h12.q_home[7:][knees] > 0.2) & (h12.q_home[7:][knees] < 0.8))
