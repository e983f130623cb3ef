"""Loading robots: the H12 defaults, the generic path, and clear errors on bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from wbc_avoid import InvalidInputError, ModelMismatchError, RobotFileError, UnknownNameError, load_robot, robot_dir


def test_h12_layout(h12):
    assert (h12.nq, h12.nv, h12.nu) == (28, 27, 21)
    assert h12.model.joints[1].shortname() == "JointModelFreeFlyer"
    assert h12.joint_names[:6] == (
        "left_hip_yaw_joint",
        "left_hip_pitch_joint",
        "left_hip_roll_joint",
        "left_knee_joint",
        "left_ankle_pitch_joint",
        "left_ankle_roll_joint",
    )
    assert "torso_joint" in h12.joint_names and not any("wrist" in n for n in h12.joint_names)
    assert h12.foot_frames == ("left_foot", "right_foot")
    mj = h12.mj_model
    # Actuators follow joint_names, are position servos limited to the effort limits.
    for k, a in enumerate(h12.mj_actuators):
        assert mj.joint(int(mj.actuator_trnid[a, 0])).name == h12.joint_names[k]
        kp, kv = mj.actuator_gainprm[a, 0], -mj.actuator_biasprm[a, 2]
        assert kp > 0 and kv > 0 and mj.actuator_biasprm[a, 1] == -kp
    assert np.all(np.isfinite(h12.effort_limit)) and h12.effort_limit.max() == 300.0
    np.testing.assert_allclose(h12.u_home, h12.q_home[7:])
    assert mj.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_converter_conventions(h12):
    """Quaternion order and the world-frame linear velocity of MuJoCo's free joint."""
    q = h12.q_home.copy()
    angle = 0.7
    q[3:7] = [0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)]  # yaw, Pinocchio (x, y, z, w)
    qpos = h12.q_to_mujoco(q)
    np.testing.assert_allclose(qpos[3:7], [np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])
    v = np.zeros(h12.nv)
    v[0] = 1.0  # 1 m/s forward in the base frame
    qvel = h12.v_to_mujoco(q, v)
    np.testing.assert_allclose(qvel[0:3], [np.cos(angle), np.sin(angle), 0.0], atol=1e-15)


def test_frame_lookup(h12):
    assert h12.model.frames[h12.frame_id("cps_torso_link_00")].name == "cps_torso_link_00"
    assert len(h12.cps_frame_ids) == 63 and len(h12.tof_frame_ids) == 58


def test_unknown_site_names_the_site(h12):
    with pytest.raises(UnknownNameError, match="cps_torso_link_99"):
        h12.frame_id("cps_torso_link_99")
    with pytest.raises(UnknownNameError, match="no_such_site"):
        h12.mj_site_id("no_such_site")


def test_missing_file_names_the_file(tmp_path):
    missing = tmp_path / "nowhere" / "robot.xml"
    with pytest.raises(RobotFileError, match="nowhere/robot.xml"):
        load_robot(missing)
    with pytest.raises(RobotFileError, match="scene_missing.xml"):
        load_robot(robot_dir() / "h12.xml", tmp_path / "scene_missing.xml")


def test_malformed_file_names_the_file(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body name='a'></worldbody></mujoco>")
    with pytest.raises(RobotFileError, match="broken.xml"):
        load_robot(bad)


def test_joint_count_mismatch(tmp_path):
    with pytest.raises(ModelMismatchError, match="expected 20 actuated joints"):
        load_robot(robot_dir() / "h12.xml", robot_dir() / "scene.xml", num_actuated=20)


def test_unknown_foot_frame():
    with pytest.raises(UnknownNameError, match="left_toe"):
        load_robot(robot_dir() / "h12.xml", robot_dir() / "scene.xml", foot_frames=("left_toe", "right_foot"))


def test_bad_arrays_are_rejected(h12):
    with pytest.raises(InvalidInputError, match=r"q must have shape \(28,\)"):
        h12.q_to_mujoco(np.zeros(27))
    q = h12.q_home.copy()
    q[10] = np.nan
    with pytest.raises(InvalidInputError, match="non-finite"):
        h12.q_to_mujoco(q)


TINY_MJCF = """<mujoco model="tiny">
  <worldbody>
    <body name="base" pos="0 0 1">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="3" diaginertia="0.1 0.2 0.3"/>
      <geom name="base_box" type="box" size="0.1 0.1 0.1"/>
      <site name="cps_base_00" pos="0.1 0 0"/>
      <body name="leg" pos="0 0 -0.1">
        <joint name="hip" axis="0 1 0" armature="0.01"/>
        <inertial pos="0 0 -0.2" mass="1" diaginertia="0.01 0.01 0.001"/>
        <geom name="leg_capsule" type="capsule" size="0.03 0.15" pos="0 0 -0.2"/>
        <site name="foot" pos="0 0 -0.4"/>
        <site name="tof_leg_00" pos="0.03 0 -0.2" quat="0.7071068 0 0.7071068 0"/>
      </body>
      <body name="arm" pos="0 0 0.1">
        <joint name="shoulder" axis="1 0 0"/>
        <inertial pos="0 0 0.2" mass="0.5" diaginertia="0.01 0.01 0.001"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position joint="shoulder" kp="10"/>
    <position joint="hip" kp="20"/>
  </actuator>
</mujoco>
"""

TINY_URDF = """<robot name="tiny">
  <link name="base"><inertial><origin xyz="0 0 0"/><mass value="3"/>
    <inertia ixx="0.1" iyy="0.2" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><geometry><box size="0.2 0.2 0.2"/></geometry></collision></link>
  <link name="leg"><inertial><origin xyz="0 0 -0.2"/><mass value="1"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="arm"><inertial><origin xyz="0 0 0.2"/><mass value="0.5"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="foot"/>
  <joint name="hip" type="revolute"><parent link="base"/><child link="leg"/><origin xyz="0 0 -0.1"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="10"/></joint>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.1"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="10"/></joint>
  <joint name="foot_joint" type="fixed"><parent link="leg"/><child link="foot"/><origin xyz="0 0 -0.4"/></joint>
</robot>
"""


def test_any_mjcf_humanoid_loads_the_same_way(tmp_path):
    path = tmp_path / "tiny.xml"
    path.write_text(TINY_MJCF)
    robot = load_robot(path, foot_frames=("foot",))
    assert robot.joint_names == ("hip", "shoulder")
    assert robot.cps_sites == ("cps_base_00",) and robot.tof_sites == ("tof_leg_00",)
    # Actuators are re-ordered to follow the joints, whatever their order in the file.
    assert [robot.mj_model.joint(int(robot.mj_model.actuator_trnid[a, 0])).name for a in robot.mj_actuators] == ["hip", "shoulder"]
    assert robot.total_mass == pytest.approx(4.5)


def test_urdf_description_with_mjcf_scene(tmp_path):
    urdf, scene = tmp_path / "tiny.urdf", tmp_path / "tiny.xml"
    urdf.write_text(TINY_URDF)
    scene.write_text(TINY_MJCF.replace(' armature="0.01"', ""))
    robot = load_robot(urdf, scene, foot_frames=("foot",))
    assert robot.joint_names == ("hip", "shoulder")
    rng = np.random.default_rng(0)
    q = np.r_[rng.uniform(-1, 1, 3), [0.0, 0.0, np.sin(0.3), np.cos(0.3)], rng.uniform(-1, 1, robot.nq - 7)]
    v = rng.normal(size=robot.nv)
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = robot.q_to_mujoco(q)
    d.qvel[:] = robot.v_to_mujoco(q, v)
    mujoco.mj_forward(robot.mj_model, d)
    data = robot.model.createData()
    np.testing.assert_allclose(pin.centerOfMass(robot.model, data, q), d.subtree_com[robot.mj_root_body], atol=1e-12)
    pin.framesForwardKinematics(robot.model, data, q)
    np.testing.assert_allclose(data.oMf[robot.frame_id("foot")].translation, d.site("foot").xpos, atol=1e-12)


def test_scene_missing_a_joint(tmp_path):
    urdf, scene = tmp_path / "tiny.urdf", tmp_path / "other.xml"
    urdf.write_text(TINY_URDF)
    scene.write_text(TINY_MJCF.replace('name="shoulder"', 'name="elbow"').replace('joint="shoulder"', 'joint="elbow"'))
    with pytest.raises(ModelMismatchError, match="'shoulder'.*missing"):
        load_robot(urdf, scene, foot_frames=("foot",))
