"""The skin: 63 CPS and 58 ToF sites on the collision surfaces, normals outward, regenerable."""

from __future__ import annotations

import importlib.util
import re

import coal
import mujoco
import numpy as np
import pinocchio as pin

from wbc_avoid import robot_dir

SKIN_LINKS = {"pelvis", "torso_link"} | {f"{side}_{link}" for side in ("left", "right") for link in ("shoulder_yaw_link", "elbow_link")}


def test_site_counts_and_names(h12):
    assert len(h12.cps_sites) == 63
    assert len(h12.tof_sites) == 58
    mj = h12.mj_model
    for name in h12.cps_sites + h12.tof_sites:
        m = re.fullmatch(r"(cps|tof)_(.+)_(\d\d)", name)
        assert m, name
        body = mj.body(int(mj.site(name).bodyid[0])).name
        assert m.group(2) == body, f"{name} sits on {body}"
        assert body in SKIN_LINKS
    # Every ToF imager shares the frame of the CPS site with the same suffix.
    for name in h12.tof_sites:
        twin = "cps_" + name.removeprefix("tof_")
        assert twin in h12.cps_sites
        np.testing.assert_array_equal(mj.site(name).pos, mj.site(twin).pos)
        np.testing.assert_array_equal(mj.site(name).quat, mj.site(twin).quat)


def _signed_distance(point: np.ndarray, shapes: list[tuple[coal.CollisionGeometry, pin.SE3]]) -> float:
    """Signed distance [m] from a point to the union of shapes (negative inside)."""
    probe_radius = 1e-4
    probe = coal.Sphere(probe_radius)
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    best = np.inf
    for geometry, placement in shapes:
        result.clear()
        best = min(best, coal.distance(probe, pin.SE3(np.eye(3), point), geometry, placement, request, result) + probe_radius)
    return best


def test_sites_on_surface_with_outward_normals(h12):
    model, data = h12.model, h12.model.createData()
    gmodel = h12.geom_model
    gdata = pin.GeometryData(gmodel)
    rng = np.random.default_rng(3)
    from conftest import random_state

    q, _ = random_state(h12, rng)
    pin.framesForwardKinematics(model, data, q)
    pin.updateGeometryPlacements(model, data, gmodel, gdata)
    step = 0.01
    for name in h12.cps_sites:
        frame = model.frames[model.getFrameId(name)]
        shapes = [(o.geometry, gdata.oMg[k]) for k, o in enumerate(gmodel.geometryObjects) if o.parentJoint == frame.parentJoint]
        assert shapes, f"{name}: no collision shape on its link"
        oMs = data.oMf[model.getFrameId(name)]
        p, n = oMs.translation, oMs.rotation[:, 2]
        sd = _signed_distance(p, shapes)
        assert abs(sd) <= 0.005, f"{name} is {sd * 1000:.1f} mm off its link surface"
        # Outward: stepping along +z moves away from the surface, along -z into it.
        assert _signed_distance(p + step * n, shapes) - sd > 0.9 * step, name
        assert _signed_distance(p - step * n, shapes) - sd < -0.9 * step, name


def test_skin_covers_torso_and_upper_limbs(h12):
    mj = h12.mj_model
    bodies = [mj.body(int(mj.site(n).bodyid[0])).name for n in h12.cps_sites]
    counts = {b: bodies.count(b) for b in set(bodies)}
    assert counts == {
        "torso_link": 24,
        "pelvis": 5,
        "left_shoulder_yaw_link": 8,
        "right_shoulder_yaw_link": 8,
        "left_elbow_link": 9,
        "right_elbow_link": 9,
    }
    # Sites are distinct points (no two closer than 3 cm on the same link).
    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    pos = np.array([d.site(n).xpos for n in h12.cps_sites])
    gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos))
    assert gaps.min() > 0.03


def test_generator_reproduces_committed_model():
    folder = robot_dir("h12")
    spec = importlib.util.spec_from_file_location("h12_generate", folder / "generate.py")
    generator = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generator)
    assert generator.build_xml() == (folder / "h12.xml").read_text()
