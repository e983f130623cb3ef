"""One robot description read identically by Pinocchio, coal and MuJoCo.

``load_robot`` reads a floating-base humanoid from an MJCF (or URDF) file for
Pinocchio and coal and from an MJCF scene for MuJoCo, matches their joints by
name and returns a :class:`Robot`. ``load_h12`` loads the bundled Unitree H1-2.

Conventions
-----------
* Pinocchio configuration ``q`` (nq = 7 + n): base position [m] in the world,
  base quaternion (x, y, z, w), joint angles [rad] in ``Robot.joint_names`` order.
* Pinocchio velocity ``v`` (nv = 6 + n): base linear velocity [m/s] and angular
  velocity [rad/s], both in the base frame, then joint velocities [rad/s].
* MuJoCo ``qpos``/``qvel`` of the whole scene: the free joint's quaternion is
  (w, x, y, z) and its linear velocity is expressed in the world frame; its
  angular velocity is in the base frame, as in Pinocchio.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from .errors import InvalidInputError, ModelMismatchError, RobotFileError, UnknownNameError

_FREE, _HINGE, _SLIDE = (int(t) for t in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE))

__all__ = ["Robot", "load_robot", "load_h12", "robot_dir", "quat_wxyz_to_rotation"]


def robot_dir(name: str = "h12") -> Path:
    """Folder of a bundled robot: inside the installed package, else the source tree."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "robots" / name, here.parent / "robots" / name):
        if candidate.is_dir():
            return candidate
    raise RobotFileError(f"bundled robot {name!r} not found (looked in {here / 'robots'} and {here.parent / 'robots'})")


def quat_wxyz_to_rotation(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion, normalised first."""
    w, x, y, z = np.asarray(quat, dtype=float) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _vector(value: np.ndarray, size: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise InvalidInputError(f"{what} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{what} holds non-finite values: {arr[~np.isfinite(arr)][:5]}")
    return arr


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Robot:
    """A floating-base robot as Pinocchio (dynamics), coal (distances) and MuJoCo (simulation) see it.

    Attributes are read-only; create Pinocchio/MuJoCo data objects from the models.
    """

    name: str
    description_path: Path
    scene_path: Path
    model: pin.Model
    geom_model: pin.GeometryModel
    mj_model: mujoco.MjModel
    joint_names: tuple[str, ...]
    cps_sites: tuple[str, ...]
    tof_sites: tuple[str, ...]
    foot_frames: tuple[str, ...]
    q_home: np.ndarray
    u_home: np.ndarray
    effort_limit: np.ndarray
    mj_root_body: int
    mj_root_qpos: int
    mj_root_dof: int
    mj_joint_qpos: np.ndarray
    mj_joint_dof: np.ndarray
    mj_actuators: np.ndarray

    # ------------------------------------------------------------------ sizes
    @property
    def nq(self) -> int:
        """Size of the Pinocchio configuration (7 + number of joints)."""
        return self.model.nq

    @property
    def nv(self) -> int:
        """Size of the Pinocchio velocity (6 + number of joints)."""
        return self.model.nv

    @property
    def nu(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    @property
    def total_mass(self) -> float:
        """Total mass [kg]."""
        return float(sum(inertia.mass for inertia in self.model.inertias))

    # ----------------------------------------------------------------- frames
    def frame_id(self, name: str) -> int:
        """Pinocchio frame id of a frame, body or site name."""
        if not self.model.existFrame(name):
            raise UnknownNameError(f"unknown frame or site {name!r} in {self.description_path.name}")
        return int(self.model.getFrameId(name))

    def frame_ids(self, names: Sequence[str]) -> np.ndarray:
        """Pinocchio frame ids of several names, in order."""
        return np.array([self.frame_id(n) for n in names], dtype=int)

    @property
    def cps_frame_ids(self) -> np.ndarray:
        """Pinocchio frame ids of the CPS skin sites."""
        return self.frame_ids(self.cps_sites)

    @property
    def tof_frame_ids(self) -> np.ndarray:
        """Pinocchio frame ids of the ToF skin sites."""
        return self.frame_ids(self.tof_sites)

    @property
    def foot_frame_ids(self) -> np.ndarray:
        """Pinocchio frame ids of the foot (sole) frames."""
        return self.frame_ids(self.foot_frames)

    def mj_site_id(self, name: str) -> int:
        """MuJoCo site id of a site name."""
        sid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            raise UnknownNameError(f"unknown site {name!r} in {self.scene_path.name}")
        return int(sid)

    # ------------------------------------------------------------- converters
    def q_from_mujoco(self, qpos: np.ndarray) -> np.ndarray:
        """Pinocchio configuration from a MuJoCo scene ``qpos``."""
        qpos = _vector(qpos, self.mj_model.nq, "qpos")
        a = self.mj_root_qpos
        q = np.empty(self.nq)
        q[0:3] = qpos[a : a + 3]
        q[3:6] = qpos[a + 4 : a + 7]
        q[6] = qpos[a + 3]
        q[7:] = qpos[self.mj_joint_qpos]
        return q

    def q_to_mujoco(self, q: np.ndarray, qpos: np.ndarray | None = None) -> np.ndarray:
        """MuJoCo scene ``qpos`` holding ``q``; other entries copied from ``qpos`` (default: the model's qpos0)."""
        q = _vector(q, self.nq, "q")
        out = np.array(self.mj_model.qpos0 if qpos is None else _vector(qpos, self.mj_model.nq, "qpos"))
        a = self.mj_root_qpos
        out[a : a + 3] = q[0:3]
        out[a + 3] = q[6]
        out[a + 4 : a + 7] = q[3:6]
        out[self.mj_joint_qpos] = q[7:]
        return out

    def v_from_mujoco(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Pinocchio velocity from MuJoCo ``qpos`` and ``qvel`` (world-frame base linear velocity rotated into the base frame)."""
        qpos = _vector(qpos, self.mj_model.nq, "qpos")
        qvel = _vector(qvel, self.mj_model.nv, "qvel")
        a, d = self.mj_root_qpos, self.mj_root_dof
        rot = quat_wxyz_to_rotation(qpos[a + 3 : a + 7])
        v = np.empty(self.nv)
        v[0:3] = rot.T @ qvel[d : d + 3]
        v[3:6] = qvel[d + 3 : d + 6]
        v[6:] = qvel[self.mj_joint_dof]
        return v

    def v_to_mujoco(self, q: np.ndarray, v: np.ndarray, qvel: np.ndarray | None = None) -> np.ndarray:
        """MuJoCo scene ``qvel`` holding ``v`` at configuration ``q``; other entries from ``qvel`` (default: zeros)."""
        q = _vector(q, self.nq, "q")
        v = _vector(v, self.nv, "v")
        out = np.zeros(self.mj_model.nv) if qvel is None else np.array(_vector(qvel, self.mj_model.nv, "qvel"))
        d = self.mj_root_dof
        rot = quat_wxyz_to_rotation(np.r_[q[6], q[3:6]])
        out[d : d + 3] = rot @ v[0:3]
        out[d + 3 : d + 6] = v[3:6]
        out[self.mj_joint_dof] = v[6:]
        return out

    def mj_velocity_map(self, q: np.ndarray) -> np.ndarray:
        """T (nv x nv) with MuJoCo robot velocities = T v: blockdiag(R, I, I)."""
        q = _vector(q, self.nq, "q")
        t = np.eye(self.nv)
        t[0:3, 0:3] = quat_wxyz_to_rotation(np.r_[q[6], q[3:6]])
        return t

    @property
    def mj_robot_dofs(self) -> np.ndarray:
        """MuJoCo dof indices of the robot, in Pinocchio velocity order."""
        return np.r_[np.arange(self.mj_root_dof, self.mj_root_dof + 6), self.mj_joint_dof]


# ---------------------------------------------------------------------- loading
def _check_file(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise RobotFileError(f"{what} file not found: {path}")
    return path


def _build_pinocchio(path: Path) -> tuple[pin.Model, pin.GeometryModel]:
    suffix = path.suffix.lower()
    try:
        if suffix == ".urdf":
            model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
            geom = pin.buildGeomFromUrdf(model, str(path), pin.GeometryType.COLLISION, package_dirs=[str(path.parent)])
        elif suffix == ".xml":
            model = pin.buildModelFromMJCF(str(path))
            if model.njoints < 2 or model.joints[1].shortname() != "JointModelFreeFlyer":
                model = pin.buildModelFromMJCF(str(path), pin.JointModelFreeFlyer())
            geom = pin.buildGeomFromMJCF(model, str(path), pin.GeometryType.COLLISION)
        else:
            raise RobotFileError(f"robot description must be .xml (MJCF) or .urdf, got {path}")
    except RobotFileError:
        raise
    except Exception as exc:  # Pinocchio raises ValueError/RuntimeError/IndexError on bad files
        raise RobotFileError(f"Pinocchio cannot read {path}: {exc}") from exc
    return model, geom


def _build_mujoco(path: Path) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:
        raise RobotFileError(f"MuJoCo cannot read {path}: {exc}") from exc


def load_robot(
    description: str | Path,
    scene: str | Path | None = None,
    *,
    name: str | None = None,
    foot_frames: Sequence[str] = ("left_foot", "right_foot"),
    cps_prefix: str = "cps_",
    tof_prefix: str = "tof_",
    home_key: str = "home",
    num_actuated: int | None = None,
) -> Robot:
    """Load a floating-base robot for Pinocchio, coal and MuJoCo.

    Args:
        description: MJCF (``.xml``) or URDF (``.urdf``) of the robot alone, read
            by Pinocchio and coal. Without a free joint a free flyer is added.
        scene: MJCF scene for MuJoCo containing the robot (its joints with the
            same names, on a free joint). Defaults to ``description``.
        foot_frames: frames of the feet (soles) used for contacts.
        cps_prefix, tof_prefix: frames whose names start with these are the
            CPS and ToF skin sites (in model order).
        home_key: MuJoCo keyframe of the home posture; qpos0 when absent.
        num_actuated: expected number of actuated joints, checked when given.

    Raises:
        RobotFileError: a file is missing or cannot be parsed.
        ModelMismatchError: Pinocchio and MuJoCo models disagree.
        UnknownNameError: a foot frame does not exist.
    """
    description = _check_file(Path(description), "robot description")
    scene = description if scene is None else _check_file(Path(scene), "scene")
    model, geom_model = _build_pinocchio(description)
    mj = _build_mujoco(scene)

    joint_names = tuple(model.names[i] for i in range(2, model.njoints))
    for i in range(2, model.njoints):
        if model.joints[i].nq != 1 or model.joints[i].nv != 1:
            raise ModelMismatchError(f"{description.name}: joint {model.names[i]!r} is not a 1-dof joint")
    if num_actuated is not None and len(joint_names) != num_actuated:
        raise ModelMismatchError(f"{description.name}: expected {num_actuated} actuated joints, Pinocchio reads {len(joint_names)}")

    # MuJoCo root: the free joint named like Pinocchio's root joint, else the
    # free joint of the body that Pinocchio's root joint carries.
    root_jnt = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, model.names[1])
    if root_jnt < 0 or mj.jnt_type[root_jnt] != _FREE:
        base = next(f.name for f in model.frames if f.type == pin.FrameType.BODY and f.parentJoint == 1)
        free = [j for j in range(mj.njnt) if mj.jnt_type[j] == _FREE and mj.body(int(mj.jnt_bodyid[j])).name == base]
        if not free:
            raise ModelMismatchError(f"{scene.name}: no free joint on the robot's root body {base!r}")
        root_jnt = free[0]
    root_body = int(mj.jnt_bodyid[root_jnt])

    qadr, dadr = [], []
    for jn in joint_names:
        j = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, jn)
        if j < 0:
            raise ModelMismatchError(f"{scene.name}: joint {jn!r} of {description.name} is missing")
        if mj.jnt_type[j] not in (_HINGE, _SLIDE):
            raise ModelMismatchError(f"{scene.name}: joint {jn!r} is not a hinge or slide joint")
        qadr.append(int(mj.jnt_qposadr[j]))
        dadr.append(int(mj.jnt_dofadr[j]))
    n_mj_robot = sum(1 for j in range(mj.njnt) if _in_subtree(mj, int(mj.jnt_bodyid[j]), root_body) and j != root_jnt)
    if n_mj_robot != len(joint_names):
        raise ModelMismatchError(f"{scene.name}: the robot has {n_mj_robot} joints in MuJoCo, {len(joint_names)} in {description.name}")

    # Actuators, ordered like joint_names.
    act_of_joint = {}
    for a in range(mj.nu):
        if mj.actuator_trntype[a] == int(mujoco.mjtTrn.mjTRN_JOINT):
            act_of_joint[mj.joint(int(mj.actuator_trnid[a, 0])).name] = a
    missing = [jn for jn in joint_names if jn not in act_of_joint]
    if mj.nu and missing:
        raise ModelMismatchError(f"{scene.name}: joints without actuator: {missing}")
    actuators = np.array([act_of_joint[jn] for jn in joint_names], dtype=int) if mj.nu else np.zeros(0, dtype=int)
    effort = np.array([mj.actuator_forcerange[a, 1] if mj.actuator_forcelimited[a] else np.inf for a in actuators])

    robot_name = name or description.stem
    frames = [f.name for f in model.frames]
    cps = tuple(f for f in frames if f.startswith(cps_prefix))
    tof = tuple(f for f in frames if f.startswith(tof_prefix))

    key = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, home_key)
    qpos_home = mj.key_qpos[key] if key >= 0 else mj.qpos0
    ctrl_home = mj.key_ctrl[key] if key >= 0 else None

    robot = Robot(
        name=robot_name,
        description_path=description,
        scene_path=scene,
        model=model,
        geom_model=geom_model,
        mj_model=mj,
        joint_names=joint_names,
        cps_sites=cps,
        tof_sites=tof,
        foot_frames=tuple(foot_frames),
        q_home=np.zeros(model.nq),
        u_home=np.zeros(len(joint_names)),
        effort_limit=_frozen(effort),
        mj_root_body=root_body,
        mj_root_qpos=int(mj.jnt_qposadr[root_jnt]),
        mj_root_dof=int(mj.jnt_dofadr[root_jnt]),
        mj_joint_qpos=_frozen(qadr),
        mj_joint_dof=_frozen(dadr),
        mj_actuators=_frozen(actuators),
    )
    robot.frame_ids(robot.foot_frames)  # validate: raises UnknownNameError on a bad foot frame
    q_home = robot.q_from_mujoco(qpos_home)
    u_home = q_home[7:] if ctrl_home is None or not len(actuators) else np.asarray(ctrl_home)[actuators]
    object.__setattr__(robot, "q_home", _frozen(q_home))
    object.__setattr__(robot, "u_home", _frozen(u_home))
    return robot


def _in_subtree(mj: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(mj.body_parentid[body])
    return body == root


def load_h12() -> Robot:
    """The bundled Unitree H1-2: 21 actuated joints, 63 CPS and 58 ToF sites."""
    folder = robot_dir("h12")
    return load_robot(folder / "h12.xml", folder / "scene.xml", name="h12", num_actuated=21)
