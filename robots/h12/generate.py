"""Generate ``h12.xml``: the Unitree H1-2 without wrists and hands, with its skin.

Run ``python robots/h12/generate.py`` to rewrite ``h12.xml`` next to this file, or
``python robots/h12/generate.py --check`` to verify that the committed file is
what this script produces (the test suite does the same).

Where the numbers come from
---------------------------
* Link masses, centres of mass, inertias, joint frames, axes, position ranges and
  effort limits: Unitree's H1-2 description (the 27-joint, handless version).
* The three wrist links of each arm are lumped rigidly into the elbow link at zero
  wrist angles (mass, centre of mass and inertia combined exactly with the
  parallel-axis theorem). Total mass stays 66.984 kg.
* Armature (reflected rotor inertia) per motor type from the H1-2 actuator
  figures; the torso motor is not named there, we assume the M107-24 of the hips.
* PD gains: our own choice, per joint group, documented in ``GAINS`` below.
* Collision shapes: capsules, spheres and boxes sized from the joint layout
  (no meshes); a box sole on each foot for ground contact.
* Skin: 63 capacitive (CPS) sites, 58 of which also carry a ToF imager, laid out
  evenly on the collision surfaces of the pelvis, torso, upper arms and forearms.

The output depends only on this file: it uses plain Python floats (no numpy), so
the text is identical on every machine.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

Vec = tuple[float, float, float]

HERE = Path(__file__).resolve().parent
OUTPUT = HERE / "h12.xml"

# --------------------------------------------------------------------------- #
# Unitree's figures
# --------------------------------------------------------------------------- #
# link: (mass [kg], centre of mass [m] in the link frame,
#        inertia about the CoM [kg m^2]: ixx, iyy, izz, ixy, ixz, iyz)
LINKS: dict[str, tuple[float, Vec, tuple[float, ...]]] = {
    "pelvis": (5.983, (-0.0004, 3.7e-05, -0.046864), (0.049168411, 0.009025844, 0.053155891, -1.9869e-05, -4.846e-05, 3.431e-06)),
    "left_hip_yaw_link": (2.829, (0.0, -0.026197, 0.006647), (0.004553605, 0.00568873, 0.003548907, 5e-09, 8.17e-07, -0.000345157)),
    "left_hip_pitch_link": (2.92, (-0.00781, -0.004724, -6.3e-05), (0.0055947, 0.003862581, 0.004450563, 0.000143308, -1.1847e-05, -9.607e-06)),
    "left_hip_roll_link": (4.962, (0.004171, -0.008576, -0.194509), (0.046305869, 0.047955402, 0.008914518, -0.000322626, -0.001199703, 0.000288147)),
    "left_knee_link": (3.839, (0.000179, 0.000121, -0.168936), (0.039002363, 0.039042376, 0.005029829, -7.2364e-05, -0.000794506, -1.8663e-05)),
    "left_ankle_pitch_link": (0.102, (-0.000294, 0.0, -0.010794), (2.3944e-05, 2.1837e-05, 1.3414e-05, 0.0, 1.21e-07, 0.0)),
    "left_ankle_roll_link": (0.747, (0.029589, 0.0, -0.015973), (0.00064883, 0.003435339, 0.003583259, 0.0, 0.00015838, 0.0)),
    "right_hip_yaw_link": (2.829, (0.0, 0.026197, 0.006647), (0.004553605, 0.00568873, 0.003548907, -5e-09, 8.17e-07, 0.000345157)),
    "right_hip_pitch_link": (2.92, (-0.00781, 0.004724, -6.3e-05), (0.0055947, 0.003862581, 0.004450563, -0.000143308, -1.1847e-05, 9.607e-06)),
    "right_hip_roll_link": (4.962, (0.004171, 0.008576, -0.194509), (0.046305869, 0.047955402, 0.008914518, 0.000322626, -0.001199703, -0.000288147)),
    "right_knee_link": (3.839, (0.000179, -0.000121, -0.168936), (0.039002363, 0.039042376, 0.005029829, 7.2364e-05, -0.000794506, 1.8663e-05)),
    "right_ankle_pitch_link": (0.102, (-0.000294, 0.0, -0.010794), (2.3944e-05, 2.1837e-05, 1.3414e-05, 0.0, 1.21e-07, 0.0)),
    "right_ankle_roll_link": (0.747, (0.029589, 0.0, -0.015973), (0.00064883, 0.003435339, 0.003583259, 0.0, 0.00015838, 0.0)),
    "torso_link": (17.789, (0.000489, 0.002797, 0.20484), (0.4873, 0.40963, 0.12785, -0.00053763, 0.0020276, -0.00074582)),
    "left_shoulder_pitch_link": (1.327, (0.003053, 0.06042, -0.0059), (0.00058661, 0.0003989, 0.00052936, -2.0157e-05, 2.985e-06, 2.238e-05)),
    "left_shoulder_roll_link": (1.393, (-0.030932, -1e-06, -0.10609), (0.0018408, 0.001934638, 0.000617733, 3.98e-07, -0.00048324, 1.61e-07)),
    "left_shoulder_yaw_link": (1.505, (0.004583, 0.001128, -0.001128), (0.004199, 0.0043139, 0.00065755, -1.7786e-05, 0.00018372, 9.278e-05)),
    "left_elbow_link": (0.691, (0.077092, -0.028751, -0.009714), (0.000318491, 0.000861224, 0.000897899, 0.000224554, 6.62076e-05, -2.3329e-05)),
    "left_wrist_roll_link": (0.683, (0.035281, -0.00232, 0.000337), (0.000313275, 0.000310412, 0.000345998, 1.6521e-05, -2.501e-06, 5.435e-06)),
    "left_wrist_pitch_link": (0.484, (0.020395, 3.6e-05, -0.002973), (7.1364e-05, 6.9915e-05, 7.0702e-05, 3.08e-07, 1.485e-06, -8.8e-08)),
    "left_wrist_yaw_link": (0.124, (0.027967, 9.6e-05, 0.000739), (0.0001373, 0.000169998, 8.4808e-05, -1.71e-07, 2.942e-06, -2.5e-08)),
    "right_shoulder_pitch_link": (1.327, (0.003053, -0.06042, -0.0059), (0.00058661, 0.0003989, 0.00052936, 2.0157e-05, 2.985e-06, -2.238e-05)),
    "right_shoulder_roll_link": (1.393, (-0.030932, 1e-06, -0.10609), (0.0018408, 0.001934638, 0.000617733, -3.98e-07, -0.00048324, -1.61e-07)),
    "right_shoulder_yaw_link": (1.505, (0.004583, -0.001128, -0.001128), (0.004199, 0.0043139, 0.00065755, 1.7786e-05, 0.00018372, -9.278e-05)),
    "right_elbow_link": (0.691, (0.077092, 0.028751, -0.009714), (0.000318491, 0.000861224, 0.000897899, -0.000224554, 6.62076e-05, 2.3329e-05)),
    "right_wrist_roll_link": (0.683, (0.035281, -0.00232, 0.000337), (0.000313275, 0.000310412, 0.000345998, 1.6521e-05, -2.501e-06, 5.435e-06)),
    "right_wrist_pitch_link": (0.484, (0.020395, 3.6e-05, -0.002973), (7.1364e-05, 6.9915e-05, 7.0702e-05, 3.08e-07, 1.485e-06, -8.8e-08)),
    "right_wrist_yaw_link": (0.124, (0.027967, -9.6e-05, 0.000739), (0.0001373, 0.000169998, 8.4808e-05, 1.71e-07, 2.942e-06, 2.5e-08)),
}

# (joint, parent link, child link, origin xyz [m], origin rpy [rad], axis,
#  lower [rad], upper [rad], effort [N m])
JOINTS: list[tuple[str, str, str, Vec, Vec, Vec, float, float, float]] = [
    ("left_hip_yaw_joint", "pelvis", "left_hip_yaw_link", (0, 0.0875, -0.1632), (0, 0, 0), (0, 0, 1), -0.43, 0.43, 200),
    ("left_hip_pitch_joint", "left_hip_yaw_link", "left_hip_pitch_link", (0, 0.0755, 0), (0, 0, 0), (0, 1, 0), -3.14, 2.5, 200),
    ("left_hip_roll_joint", "left_hip_pitch_link", "left_hip_roll_link", (0, 0, 0), (0, 0, 0), (1, 0, 0), -0.43, 3.14, 200),
    ("left_knee_joint", "left_hip_roll_link", "left_knee_link", (0, 0, -0.4), (0, 0, 0), (0, 1, 0), -0.12, 2.19, 300),
    ("left_ankle_pitch_joint", "left_knee_link", "left_ankle_pitch_link", (0, 0, -0.4), (0, 0, 0), (0, 1, 0), -0.897334, 0.523598, 60),
    ("left_ankle_roll_joint", "left_ankle_pitch_link", "left_ankle_roll_link", (0, 0, -0.02), (0, 0, 0), (1, 0, 0), -0.261799, 0.261799, 40),
    ("right_hip_yaw_joint", "pelvis", "right_hip_yaw_link", (0, -0.0875, -0.1632), (0, 0, 0), (0, 0, 1), -0.43, 0.43, 200),
    ("right_hip_pitch_joint", "right_hip_yaw_link", "right_hip_pitch_link", (0, -0.0755, 0), (0, 0, 0), (0, 1, 0), -3.14, 2.5, 200),
    ("right_hip_roll_joint", "right_hip_pitch_link", "right_hip_roll_link", (0, 0, 0), (0, 0, 0), (1, 0, 0), -3.14, 0.43, 200),
    ("right_knee_joint", "right_hip_roll_link", "right_knee_link", (0, 0, -0.4), (0, 0, 0), (0, 1, 0), -0.12, 2.19, 300),
    ("right_ankle_pitch_joint", "right_knee_link", "right_ankle_pitch_link", (0, 0, -0.4), (0, 0, 0), (0, 1, 0), -0.897334, 0.523598, 60),
    ("right_ankle_roll_joint", "right_ankle_pitch_link", "right_ankle_roll_link", (0, 0, -0.02), (0, 0, 0), (1, 0, 0), -0.261799, 0.261799, 40),
    ("torso_joint", "pelvis", "torso_link", (0, 0, 0), (0, 0, 0), (0, 0, 1), -2.35, 2.35, 200),
    ("left_shoulder_pitch_joint", "torso_link", "left_shoulder_pitch_link", (0, 0.14806, 0.42333), (0.2618, 0, 0), (0, 1, 0), -3.14, 1.57, 40),
    ("left_shoulder_roll_joint", "left_shoulder_pitch_link", "left_shoulder_roll_link", (0.0342, 0.061999, -0.0060011), (-0.2618, 0, 0), (1, 0, 0), -0.38, 3.4, 40),
    ("left_shoulder_yaw_joint", "left_shoulder_roll_link", "left_shoulder_yaw_link", (-0.0342, 0, -0.1456), (0, 0, 0), (0, 0, 1), -2.66, 3.01, 18),
    ("left_elbow_joint", "left_shoulder_yaw_link", "left_elbow_link", (0.006, 0.0329, -0.182), (0, 0, 0), (0, 1, 0), -0.95, 3.18, 18),
    ("right_shoulder_pitch_joint", "torso_link", "right_shoulder_pitch_link", (0, -0.14806, 0.42333), (-0.2618, 0, 0), (0, 1, 0), -3.14, 1.57, 40),
    ("right_shoulder_roll_joint", "right_shoulder_pitch_link", "right_shoulder_roll_link", (0.0342, -0.061999, -0.0060011), (0.2618, 0, 0), (1, 0, 0), -3.4, 0.38, 40),
    ("right_shoulder_yaw_joint", "right_shoulder_roll_link", "right_shoulder_yaw_link", (-0.0342, 0, -0.1456), (0, 0, 0), (0, 0, 1), -3.01, 2.66, 18),
    ("right_elbow_joint", "right_shoulder_yaw_link", "right_elbow_link", (0.006, -0.0329, -0.182), (0, 0, 0), (0, 1, 0), -0.95, 3.18, 18),
]

# Wrist chains lumped into the elbow link: (link, translation of its frame in
# the elbow frame at zero wrist angles; all wrist joint origins have rpy = 0).
WRIST_LUMPS: dict[str, list[tuple[str, Vec]]] = {
    side + "_elbow_link": [
        (side + "_wrist_roll_link", (0.121, -s * 0.0329, -0.011)),
        (side + "_wrist_pitch_link", (0.121 + 0.087, -s * 0.0329, -0.011)),
        (side + "_wrist_yaw_link", (0.121 + 0.087 + 0.020, -s * 0.0329, -0.011)),
    ]
    for side, s in (("left", 1.0), ("right", -1.0))
}

# Armature [kg m^2] per motor type and the motor of each joint.
ARMATURE = {
    "M107-24": 0.160478022,
    "M107-15": 0.063259741,
    "N7520-22.5": 0.025101925,
    "N7520-14.3": 0.01017752,
}
MOTOR = {
    "hip_yaw": "M107-15",
    "hip_pitch": "M107-24",
    "hip_roll": "M107-24",
    "knee": "M107-24",
    "ankle_pitch": "N7520-14.3",
    "ankle_roll": "N7520-14.3",
    "torso": "M107-24",  # not named in the figures: assumed
    "shoulder_pitch": "N7520-22.5",
    "shoulder_roll": "N7520-22.5",
    "shoulder_yaw": "N7520-14.3",
    "elbow": "N7520-22.5",
}

# PD gains of the position actuators, per joint group: kp [N m/rad], kv [N m s/rad].
# The legs are stiff enough that the PD loop alone holds the standing robot
# (no balance controller): the body is an inverted pendulum of 67 kg with its
# CoM 0.92 m above the ankles (m g h ~ 600 N m/rad) on a chain of joint springs
# in series, and with 600 N m/rad per joint it sways and falls within seconds.
# With 1000 N m/rad it settles within 3 mm (see tests/test_standing.py). The arms
# are softer. Damping is integrated implicitly by MuJoCo's implicitfast
# integrator; at the MPC's 0.015 s step it must be treated implicitly as well
# (kv dt / I >> 2 for the ankles).
GAINS = {
    "hip_yaw": (400.0, 10.0),
    "hip_pitch": (1000.0, 25.0),
    "hip_roll": (1000.0, 25.0),
    "knee": (1000.0, 25.0),
    "ankle_pitch": (1000.0, 25.0),
    "ankle_roll": (500.0, 12.0),
    "torso": (1000.0, 25.0),
    "shoulder_pitch": (100.0, 3.0),
    "shoulder_roll": (100.0, 3.0),
    "shoulder_yaw": (60.0, 2.0),
    "elbow": (60.0, 2.0),
}

# Home posture: knees slightly bent with flat feet (hip + knee + ankle pitch = 0),
# arms relaxed along the body with the forearms angled forward. The hip pitch puts
# the CoM 3.7 cm ahead of the ankles, over the middle of the soles, where the PD
# loop holds it with the least sag.
HOME = {
    "hip_yaw": 0.0,
    "hip_pitch": -0.18,
    "hip_roll": 0.0,
    "knee": 0.42,
    "ankle_pitch": -0.24,
    "ankle_roll": 0.0,
    "torso": 0.0,
    "shoulder_pitch": 0.0,
    "shoulder_roll": 0.15,  # mirrored for the right arm
    "shoulder_yaw": 0.0,
    "elbow": 1.0,
}

# Foot sole: box in the ankle-roll frame, centre [m] and half sizes [m].
SOLE_CENTER: Vec = (0.045, 0.0, -0.04)
SOLE_HALF: Vec = (0.115, 0.04, 0.01)


def group_of(joint: str) -> str:
    """Joint group key, e.g. ``left_hip_pitch_joint`` -> ``hip_pitch``."""
    name = joint.removesuffix("_joint")
    for prefix in ("left_", "right_"):
        name = name.removeprefix(prefix)
    return name


# --------------------------------------------------------------------------- #
# Collision shapes (per link) and skin layout
# --------------------------------------------------------------------------- #
def _capsule(name: str, a: Vec, b: Vec, radius: float) -> dict:
    return {"name": name, "type": "capsule", "a": a, "b": b, "radius": radius}


def _sphere(name: str, c: Vec, radius: float) -> dict:
    return {"name": name, "type": "sphere", "c": c, "radius": radius}


def _box(name: str, c: Vec, half: Vec) -> dict:
    return {"name": name, "type": "box", "c": c, "half": half}


def collision_shapes() -> dict[str, list[dict]]:
    """Primitive collision shapes per link, in the link frame [m]."""
    shapes: dict[str, list[dict]] = {
        "pelvis": [_box("pelvis_box", (0.0, 0.0, -0.07), (0.08, 0.12, 0.07))],
        "torso_link": [
            _box("torso_box", (0.0, 0.0, 0.25), (0.09, 0.13, 0.17)),
            _sphere("head_sphere", (0.02, 0.0, 0.6), 0.1),
        ],
    }
    for side, s in (("left", 1.0), ("right", -1.0)):
        shapes[f"{side}_hip_pitch_link"] = [_sphere(f"{side}_hip_sphere", (0.0, 0.0, 0.0), 0.07)]
        shapes[f"{side}_hip_roll_link"] = [_capsule(f"{side}_thigh_capsule", (0.0, 0.0, -0.06), (0.0, 0.0, -0.33), 0.07)]
        shapes[f"{side}_knee_link"] = [_capsule(f"{side}_shank_capsule", (0.0, 0.0, -0.03), (0.0, 0.0, -0.34), 0.05)]
        shapes[f"{side}_ankle_roll_link"] = [_box(f"{side}_foot_sole", SOLE_CENTER, SOLE_HALF)]
        shapes[f"{side}_shoulder_pitch_link"] = [_sphere(f"{side}_shoulder_sphere", (0.017, s * 0.055, -0.003), 0.055)]
        shapes[f"{side}_shoulder_roll_link"] = [_capsule(f"{side}_upper_arm_top_capsule", (-0.015, 0.0, -0.03), (-0.0342, 0.0, -0.13), 0.045)]
        shapes[f"{side}_shoulder_yaw_link"] = [_capsule(f"{side}_upper_arm_capsule", (0.0, 0.0, -0.01), (0.006, s * 0.0329, -0.165), 0.045)]
        shapes[f"{side}_elbow_link"] = [_capsule(f"{side}_forearm_capsule", (0.01, -s * 0.0329, -0.011), (0.25, -s * 0.0329, -0.011), 0.04)]
    return shapes


def _sub(a: Vec, b: Vec) -> Vec:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _add(a: Vec, b: Vec) -> Vec:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _scale(a: Vec, s: float) -> Vec:
    return (a[0] * s, a[1] * s, a[2] * s)


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a: Vec) -> Vec:
    return _scale(a, 1.0 / math.sqrt(_dot(a, a)))


def _quat_from_axes(x: Vec, y: Vec, z: Vec) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of the rotation whose columns are x, y, z."""
    m00, m01, m02 = x[0], y[0], z[0]
    m10, m11, m12 = x[1], y[1], z[1]
    m20, m21, m22 = x[2], y[2], z[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


def _frame_from_normal(normal: Vec, hint: Vec) -> tuple[float, float, float, float]:
    """Site orientation: z along the outward normal, x along ``hint`` made orthogonal."""
    z = _unit(normal)
    x = _unit(_sub(hint, _scale(z, _dot(hint, z))))
    y = _cross(z, x)
    return _quat_from_axes(x, y, z)


def _capsule_ring_sites(shape: dict, fractions: list[float], azimuths_deg: list[float], ref: Vec) -> list[tuple[Vec, Vec, Vec]]:
    """Sites on the cylindrical part of a capsule: (position, normal, x hint).

    Azimuth 0 is the direction of ``ref`` made orthogonal to the capsule axis;
    azimuths turn positively about the axis a -> b.
    """
    a, b, r = shape["a"], shape["b"], shape["radius"]
    axis = _unit(_sub(b, a))
    e1 = _unit(_sub(ref, _scale(axis, _dot(ref, axis))))
    e2 = _cross(axis, e1)
    sites = []
    for f in fractions:
        centre = _add(a, _scale(_sub(b, a), f))
        for az in azimuths_deg:
            t = math.radians(az)
            n = _add(_scale(e1, math.cos(t)), _scale(e2, math.sin(t)))
            sites.append((_add(centre, _scale(n, r)), n, axis))
    return sites


def _box_face_sites(shape: dict, axis: int, sign: float, grid: list[tuple[float, float]], hint: Vec) -> list[tuple[Vec, Vec, Vec]]:
    """Sites on one face of a box: grid entries are fractions (-1..1) of the two other half sizes."""
    c, h = shape["c"], shape["half"]
    others = [i for i in range(3) if i != axis]
    sites = []
    for u, w in grid:
        p = list(c)
        p[axis] += sign * h[axis]
        p[others[0]] += u * h[others[0]]
        p[others[1]] += w * h[others[1]]
        n = [0.0, 0.0, 0.0]
        n[axis] = sign
        sites.append((tuple(p), tuple(n), hint))
    return sites


def skin_layout(shapes: dict[str, list[dict]]) -> list[tuple[str, Vec, tuple[float, float, float, float], bool]]:
    """The skin: (link, position, quaternion, carries ToF) per site, in a fixed order.

    63 sites: torso 24 (front 9, back 9, sides 3 + 3), pelvis 5 (front 2, back 1,
    sides 1 + 1), each upper arm 8 (2 rings of 4), each forearm 9 (3 rings of 3).
    Every site but the 5 on the pelvis also carries a ToF imager (58).
    """
    up: Vec = (0.0, 0.0, 1.0)
    out: list[tuple[str, Vec, tuple[float, float, float, float], bool]] = []

    def add(link: str, sites: list[tuple[Vec, Vec, Vec]], tof: bool) -> None:
        for p, n, hint in sites:
            out.append((link, p, _frame_from_normal(n, hint), tof))

    torso = shapes["torso_link"][0]
    grid9 = [(u, w) for w in (-0.6, 0.0, 0.6) for u in (-0.6, 0.0, 0.6)]
    grid3 = [(0.0, w) for w in (-0.6, 0.0, 0.6)]
    add("torso_link", _box_face_sites(torso, 0, 1.0, grid9, up), True)
    add("torso_link", _box_face_sites(torso, 0, -1.0, grid9, up), True)
    add("torso_link", _box_face_sites(torso, 1, 1.0, grid3, up), True)
    add("torso_link", _box_face_sites(torso, 1, -1.0, grid3, up), True)

    pelvis = shapes["pelvis"][0]
    add("pelvis", _box_face_sites(pelvis, 0, 1.0, [(-0.5, 0.0), (0.5, 0.0)], up), False)
    add("pelvis", _box_face_sites(pelvis, 0, -1.0, [(0.0, 0.0)], up), False)
    add("pelvis", _box_face_sites(pelvis, 1, 1.0, [(0.0, 0.0)], up), False)
    add("pelvis", _box_face_sites(pelvis, 1, -1.0, [(0.0, 0.0)], up), False)

    for side in ("left", "right"):
        upper = shapes[f"{side}_shoulder_yaw_link"][0]
        add(f"{side}_shoulder_yaw_link", _capsule_ring_sites(upper, [0.3, 0.75], [0.0, 90.0, 180.0, 270.0], (1.0, 0.0, 0.0)), True)
        fore = shapes[f"{side}_elbow_link"][0]
        add(f"{side}_elbow_link", _capsule_ring_sites(fore, [0.2, 0.5, 0.8], [0.0, 120.0, 240.0], (0.0, 0.0, 1.0)), True)
    return out


# --------------------------------------------------------------------------- #
# Inertia lumping and FK helpers
# --------------------------------------------------------------------------- #
def lumped_inertial(link: str) -> tuple[float, Vec, tuple[float, ...]]:
    """Mass, CoM and inertia of ``link`` with its wrist chain (if any) rigidly attached."""
    parts = [(LINKS[link][0], LINKS[link][1], LINKS[link][2])]
    for child, offset in WRIST_LUMPS.get(link, []):
        m, c, inertia = LINKS[child]
        parts.append((m, _add(c, offset), inertia))
    mass = sum(p[0] for p in parts)
    com = _scale((sum(p[0] * p[1][0] for p in parts), sum(p[0] * p[1][1] for p in parts), sum(p[0] * p[1][2] for p in parts)), 1.0 / mass)
    ixx = iyy = izz = ixy = ixz = iyz = 0.0
    for m, c, (jxx, jyy, jzz, jxy, jxz, jyz) in parts:
        dx, dy, dz = _sub(c, com)
        ixx += jxx + m * (dy * dy + dz * dz)
        iyy += jyy + m * (dx * dx + dz * dz)
        izz += jzz + m * (dx * dx + dy * dy)
        ixy += jxy - m * dx * dy
        ixz += jxz - m * dx * dz
        iyz += jyz - m * dy * dz
    return mass, com, (ixx, iyy, izz, ixy, ixz, iyz)


def home_angle(joint: str) -> float:
    """Home angle of a joint [rad]; roll angles are mirrored on the right side."""
    value = HOME[group_of(joint)]
    if joint.startswith("right_") and group_of(joint) == "shoulder_roll":
        value = -value
    return value


def home_pelvis_height() -> float:
    """Pelvis height [m] that puts the flat soles on z = 0 at the home posture."""
    hp, kn = HOME["hip_pitch"], HOME["knee"]
    hip_z = 0.1632
    thigh = 0.4 * math.cos(hp)
    shank = 0.4 * math.cos(hp + kn)
    ankle = 0.02
    sole = -(SOLE_CENTER[2] - SOLE_HALF[2])
    return hip_z + thigh + shank + ankle + sole


# --------------------------------------------------------------------------- #
# Writing
# --------------------------------------------------------------------------- #
def fmt(x: float) -> str:
    """Shortest stable text for a float (10 significant digits, no negative zero)."""
    s = f"{x:.10g}"
    return "0" if s in ("-0", "0") else s


def fv(v) -> str:
    return " ".join(fmt(float(x)) for x in v)


def _quat_rpy(rpy: Vec) -> tuple[float, float, float, float]:
    r, p, y = rpy
    cr, sr = math.cos(r / 2), math.sin(r / 2)
    cp, sp = math.cos(p / 2), math.sin(p / 2)
    cy, sy = math.cos(y / 2), math.sin(y / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


RGBA = {
    "pelvis": "0.35 0.35 0.4 1",
    "torso_link": "0.35 0.35 0.4 1",
    "leg": "0.55 0.55 0.6 1",
    "arm": "0.7 0.7 0.75 1",
    "foot": "0.2 0.2 0.25 1",
}


def _geom_xml(shape: dict, rgba: str) -> str:
    common = f'name="{shape["name"]}" class="collision" rgba="{rgba}"'
    if shape["type"] == "sphere":
        return f'<geom {common} type="sphere" size="{fmt(shape["radius"])}" pos="{fv(shape["c"])}"/>'
    if shape["type"] == "box":
        return f'<geom {common} type="box" size="{fv(shape["half"])}" pos="{fv(shape["c"])}"/>'
    a, b = shape["a"], shape["b"]
    centre = _scale(_add(a, b), 0.5)
    d = _sub(b, a)
    half_len = 0.5 * math.sqrt(_dot(d, d))
    # Capsule frame: z along the segment; x from a fixed hint, made orthogonal.
    z = _unit(d)
    hint: Vec = (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0)
    x = _unit(_sub(hint, _scale(z, _dot(hint, z))))
    quat = _quat_from_axes(x, _cross(z, x), z)
    return f'<geom {common} type="capsule" size="{fmt(shape["radius"])} {fmt(half_len)}" pos="{fv(centre)}" quat="{fv(quat)}"/>'


def build_xml() -> str:
    shapes = collision_shapes()
    skin = skin_layout(shapes)
    children: dict[str, list[tuple]] = {}
    for j in JOINTS:
        children.setdefault(j[1], []).append(j)

    lines: list[str] = []
    w = lines.append
    w("<!-- Unitree H1-2 without wrist joints and hands: 21 actuated joints, 63 skin sites.")
    w("     GENERATED by robots/h12/generate.py: edit that script, not this file.")
    w("     Sources of every number are listed in the script's docstring.")
    w("     Position actuators: kp [N m/rad], kv [N m s/rad] per joint group; force")
    w("     limited to Unitree's effort limits; ctrlrange = joint range.")
    for g, (kp, kv) in GAINS.items():
        w(f"       {g:15s} kp {fmt(kp):>5s}  kv {fmt(kv):>4s}  armature {fmt(ARMATURE[MOTOR[g]])} ({MOTOR[g]})")
    w("     Skin sites: cps_<link>_<k> (63) and tof_<link>_<k> (58, same frame as the CPS")
    w("     site with the same name); each site's z-axis is the outward surface normal. -->")
    w('<mujoco model="h12">')
    w('  <compiler angle="radian" autolimits="true"/>')
    w("  <default>")
    w('    <default class="collision">')
    w('      <geom contype="2" conaffinity="1" condim="3" friction="1 0.005 0.0001" density="0"/>')
    w("    </default>")
    w('    <default class="cps">')
    w('      <site type="sphere" size="0.012" rgba="0.1 0.8 0.2 1" group="3"/>')
    w("    </default>")
    w('    <default class="tof">')
    w('      <site type="sphere" size="0.008" rgba="0.9 0.4 0.1 1" group="4"/>')
    w("    </default>")
    w("  </default>")
    w("  <worldbody>")

    counters: dict[str, int] = {}
    skin_by_link: dict[str, list[str]] = {}
    for link, p, q, tof in skin:
        k = counters.get(link, 0)
        counters[link] = k + 1
        attrs = f'pos="{fv(p)}" quat="{fv(q)}"'
        skin_by_link.setdefault(link, []).append(f'<site name="cps_{link}_{k:02d}" class="cps" {attrs}/>')
        if tof:
            skin_by_link[link].append(f'<site name="tof_{link}_{k:02d}" class="tof" {attrs}/>')

    def rgba_of(link: str) -> str:
        if link in RGBA:
            return RGBA[link]
        if "ankle_roll" in link:
            return RGBA["foot"]
        if any(k in link for k in ("hip", "knee", "ankle")):
            return RGBA["leg"]
        return RGBA["arm"]

    def body(link: str, indent: int, joint: tuple | None) -> None:
        pad = "  " * indent
        if joint is None:
            w(f'{pad}<body name="{link}" pos="0 0 {fmt(home_pelvis_height())}">')
            w(f'{pad}  <freejoint name="floating_base_joint"/>')
        else:
            name, _, _, xyz, rpy, axis, lo, hi, _ = joint
            quat = "" if rpy == (0, 0, 0) else f' quat="{fv(_quat_rpy(rpy))}"'
            w(f'{pad}<body name="{link}" pos="{fv(xyz)}"{quat}>')
            arm = ARMATURE[MOTOR[group_of(name)]]
            w(f'{pad}  <joint name="{name}" axis="{fv(axis)}" range="{fmt(lo)} {fmt(hi)}" armature="{fmt(arm)}"/>')
        m, c, (ixx, iyy, izz, ixy, ixz, iyz) = lumped_inertial(link)
        w(f'{pad}  <inertial pos="{fv(c)}" mass="{fmt(m)}" fullinertia="{fv((ixx, iyy, izz, ixy, ixz, iyz))}"/>')
        for shape in shapes.get(link, []):
            w(f"{pad}  {_geom_xml(shape, rgba_of(link))}")
        if "ankle_roll" in link:
            bottom = (SOLE_CENTER[0], SOLE_CENTER[1], SOLE_CENTER[2] - SOLE_HALF[2])
            foot = link.split("_")[0] + "_foot"
            w(f'{pad}  <site name="{foot}" pos="{fv(bottom)}" size="0.01" group="5"/>')
        for s in skin_by_link.get(link, []):
            w(f"{pad}  {s}")
        for j in children.get(link, []):
            body(j[2], indent + 1, j)
        w(f"{pad}</body>")

    body("pelvis", 2, None)
    w("  </worldbody>")
    w("  <actuator>")
    for name, *_, lo, hi, effort in JOINTS:
        kp, kv = GAINS[group_of(name)]
        w(
            f'    <position name="{name.removesuffix("_joint")}" joint="{name}" kp="{fmt(kp)}" kv="{fmt(kv)}" '
            f'ctrlrange="{fmt(lo)} {fmt(hi)}" forcerange="{fmt(-effort)} {fmt(effort)}"/>'
        )
    w("  </actuator>")
    qpos = [0.0, 0.0, home_pelvis_height(), 1.0, 0.0, 0.0, 0.0] + [home_angle(j[0]) for j in JOINTS]
    ctrl = [home_angle(j[0]) for j in JOINTS]
    w("  <keyframe>")
    w(f'    <key name="home" qpos="{fv(qpos)}" ctrl="{fv(ctrl)}"/>')
    w("  </keyframe>")
    w("</mujoco>")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if h12.xml differs from what this script generates")
    parser.add_argument("--output", type=Path, default=OUTPUT)
    args = parser.parse_args(argv)
    text = build_xml()
    if args.check:
        same = args.output.exists() and args.output.read_text() == text
        print(f"{args.output}: {'up to date' if same else 'DIFFERS from the generator output'}")
        return 0 if same else 1
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
