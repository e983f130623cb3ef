"""The standing terms of the paper's Table V, written as CasADi residuals of kinematic features.

Each term is a :class:`~wbc_avoid.costs.symbolic.SymbolicResidual` (one CasADi
expression of :mod:`features <wbc_avoid.costs.features>`, exact Jacobians by the
chain rule) with the norm and weight of the reference MPC (MJPC task code, see
``shared/reference/mjpc_avoid.md``). :func:`standing_terms` returns the eight
:class:`~wbc_avoid.costs.cost_sum.CostTerm` s; :func:`standing_cost_sum` puts them
into a :class:`~wbc_avoid.costs.cost_sum.CostSum`.

Terms (residual size; MJPC norm id (parameters); weight paper / code):

* ``height`` (1): h − h_goal; 6 smooth abs (0.1); 30 / 100.
* ``com_velocity`` (2): vcom_xy; 0 quadratic; 10 / 10.
* ``joint_velocity`` (21): v_joints; 0 quadratic; 0.01 / 0.01.
* ``balance`` (2): s(h) (cp − P(cp)), cp = com_xy + 0.3 s · vcom_xy, P the
  projection onto the foot segment shortened 5 cm at each end; 1 L22
  (0.02, 4); 10 / 10.
* ``upright`` (8): [z_torso,z − 1; 0.3 (z_pelvis,z − 1); 0.1 s(h) (z_left − e_z);
  0.1 s(h) (z_right − e_z)] with z_* the frames' world z-axes; 2 L2 (0.01); 5 / 10.
* ``posture`` (21): q_joints − q_home[7:]; 0 quadratic; 0.03 / 0.03.
* ``foot_velocity`` (2): s(h) (vcom_xy − ½ (v_left,xy + v_right,xy)); 7 smooth
  abs 2 (0.2, 4); 0.625 / 0.625.
* ``control`` (21): u − q_home[7:]; 3 cosh (0.3); 0.1 / 0.1.

Mapping of the reference's quantities onto the H12 (Pinocchio frames; the
MuJoCo counterparts used by the tests are in brackets):

* torso frame: the ``torso_link`` body frame [``xpos``/``xmat`` of body
  ``torso_link``]. On the H12 its origin is the torso joint, i.e. the pelvis
  origin (≈ 1.015 m above the soles at home).
* feet: the ``left_foot`` / ``right_foot`` sole frames (sites at the bottom of
  the sole boxes) [``site_xpos``/``site_xmat``].
* pelvis axis: the ``pelvis`` body frame (the free-flyer base).
* CoM: the whole-body centre of mass and its velocity, which are the pelvis
  (root) subtree's [``subtree_com``/``subtree_linvel`` of the root body]. The
  reference's "torso subtree" is its humanoid's root subtree, i.e. the same.
* foot velocity: the reference uses the foot *subtree* CoM velocity; here the
  world-aligned linear velocity of the sole frame origin (a foot is a single
  body, ankle_roll_link, whose subtree CoM velocity differs from its sole
  velocity only by ω × (c − p_sole)) [``mj_objectVelocity`` of the sites,
  world orientation].
* torso height h = z_torso − ½ (z_left + z_right): the torso frame's height
  above the mean sole height. Height uses h − h_goal; the standing factor
  s(h) = h / sqrt(h² + 0.45²) − 0.4 of Balance, Upright and Foot velocity uses
  the same h. (The reference code feeds the torso's absolute z to s; on flat
  ground with the soles at z = 0 both agree.) s ≈ 0.51 at home, 0 at h ≈ 0.196 m.
* control: u are the 21 joint position targets of the PD actuators; the
  reference is the home joint configuration ``q_home[7:]``.

Single support (``standing_terms(..., support=sole)``, the knots of a step's swing): the "feet"
positions and velocities are the stance sole's, so h is the torso above it, ``balance`` is
s(h) (cp − p_stance,xy), ``foot_velocity`` s(h) (vcom_xy − v_stance,xy), and ``capture_point`` the
stance sole's own rectangle about its origin (x along its horizontal x-axis); ``upright`` keeps
both soles' z-axes, so the lifted sole stays flat.

Balance details: the segment runs between the feet's xy positions, shortened by
5 cm at each end; the capture point (xy) is projected onto it with a clamp
(CasADi ``fmin``/``fmax``), whose derivative is exact except at the segment's
ends, where it is one-sided. Deviations from the reference code, both only
relevant in degenerate stances: the projection is done in the xy plane (the
code normalises the foot axis after setting its z to 1e-3); the foot distance is
regularised as sqrt(|Δ|² + (1e-6 m)²) so that coincident feet stay finite; the
segment half-length 0.5 |Δ| − 0.05 is floored at 0 (the code leaves it negative
when the feet are closer than 10 cm, which mirrors the clamp).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import casadi as ca
import numpy as np
import pinocchio as pin

from . import CostConfigError
from .contact_costs import SOLE_HALF_LENGTH, SOLE_HALF_WIDTH
from .cost_sum import CostSum, CostTerm
from .features import (
    CenterOfMass,
    CenterOfMassVelocity,
    Feature,
    FeatureGroup,
    FrameAxis,
    FrameLinearVelocity,
    FramePosition,
    JointPositions,
    JointVelocities,
)
from .norms import Norm
from .symbolic import SymbolicResidual

__all__ = [
    "CAPTURE_TIME",
    "CODE_WEIGHTS",
    "NORMS",
    "PAPER_WEIGHTS",
    "SEGMENT_MARGIN",
    "STANDING_TERM_NAMES",
    "TORSO_FRAME",
    "PELVIS_FRAME",
    "CAPTURE_POINT_NORM",
    "SUPPORT_MARGIN",
    "balance_residual",
    "capture_point_residual",
    "com_velocity_residual",
    "control_residual",
    "foot_velocity_residual",
    "height_residual",
    "home_torso_height",
    "joint_velocity_residual",
    "posture_residual",
    "standing_cost_sum",
    "standing_factor",
    "standing_terms",
    "upright_residual",
]

STANDING_TERM_NAMES = (
    "height",
    "com_velocity",
    "joint_velocity",
    "balance",
    "upright",
    "posture",
    "foot_velocity",
    "control",
)
"""Term names, in the order :func:`standing_terms` returns them."""

PAPER_WEIGHTS: Mapping[str, float] = {
    "height": 30.0,
    "com_velocity": 10.0,
    "joint_velocity": 0.01,
    "balance": 10.0,
    "upright": 5.0,
    "posture": 0.03,
    "foot_velocity": 0.625,
    "control": 0.1,
}
"""Weights of the paper's Table V (the default)."""

CODE_WEIGHTS: Mapping[str, float] = {**PAPER_WEIGHTS, "height": 100.0, "upright": 10.0}
"""Weights of the reference task code (differ from the paper for height and upright)."""

NORMS: Mapping[str, tuple[int, tuple[float, ...]]] = {
    "height": (6, (0.1,)),
    "com_velocity": (0, ()),
    "joint_velocity": (0, ()),
    "balance": (1, (0.02, 4.0)),
    "upright": (2, (0.01,)),
    "posture": (0, ()),
    "foot_velocity": (7, (0.2, 4.0)),
    "control": (3, (0.3,)),
}
"""MJPC norm id and parameters of each term (task code)."""

TORSO_FRAME = "torso_link"
PELVIS_FRAME = "pelvis"
CAPTURE_TIME = 0.3
"""Look-ahead of the capture point [s]."""
SEGMENT_MARGIN = 0.05
"""Shortening of the foot segment at each end [m]."""
STANDING_HEIGHT_SCALE = 0.45
"""[m] in s(h) = h / sqrt(h² + 0.45²) − 0.4."""
STANDING_OFFSET = 0.4
FOOT_DISTANCE_EPS = 1e-6
"""Regularisation of the foot distance in Balance [m]."""
SUPPORT_MARGIN = 0.03
"""Default inset [m] of the support rectangle of :func:`capture_point_residual` from the sole edges."""
CAPTURE_POINT_NORM = (8, (0.01,))
"""MJPC norm id and parameters of the (extra) ``capture_point`` term: rectify, 1 cm smoothing."""
GRAVITY = 9.81
"""[m/s²] of the capture point's natural frequency."""
UPRIGHT_PELVIS_SCALE = 0.3
UPRIGHT_FOOT_SCALE = 0.1


def standing_factor(h):
    """s(h) = h / sqrt(h² + 0.45²) − 0.4 (CasADi or float); ≈ 1 when tall, < 0 below ≈ 0.196 m."""
    return h / ca.sqrt(h * h + STANDING_HEIGHT_SCALE**2) - STANDING_OFFSET


# ------------------------------------------------------------------ features
def _features(robot, support: str | None = None) -> dict[str, Feature]:
    """The features the standing terms use (stateless, shared between residuals).

    ``support`` (a sole frame of ``robot.foot_frames``) is single support on that sole: the
    positions and velocities of both "feet" (``p_left``, ``p_right``, ``v_left``, ``v_right``) are
    then the stance sole's, and ``x_support`` is its x-axis; the sole axes ``z_left`` and
    ``z_right`` stay the two soles' own.
    """
    m = robot.model
    torso, pelvis = robot.frame_id(TORSO_FRAME), robot.frame_id(PELVIS_FRAME)
    left, right = (robot.frame_id(name) for name in robot.foot_frames)
    at_left, at_right = (left, right) if support is None else (robot.frame_id(support),) * 2
    features = {
        "p_torso": FramePosition("p_torso", m, torso),
        "p_left": FramePosition("p_left", m, at_left),
        "p_right": FramePosition("p_right", m, at_right),
        "z_torso": FrameAxis("z_torso", m, torso, 2),
        "z_pelvis": FrameAxis("z_pelvis", m, pelvis, 2),
        "z_left": FrameAxis("z_left", m, left, 2),
        "z_right": FrameAxis("z_right", m, right, 2),
        "com": CenterOfMass("com", m),
        "vcom": CenterOfMassVelocity("vcom", m),
        "v_left": FrameLinearVelocity("v_left", m, at_left),
        "v_right": FrameLinearVelocity("v_right", m, at_right),
        "q_joints": JointPositions("q_joints", m),
        "v_joints": JointVelocities("v_joints", m),
    }
    if support is not None:
        features["x_support"] = FrameAxis("x_support", m, at_left, 0)
    return features


_KEY = "wbc_avoid.standing"
"""Cache key of the standing expressions (they depend on module constants only)."""


def _pick(robot, features: Mapping[str, Feature] | None, names: Sequence[str]) -> list[Feature]:
    features = _features(robot) if features is None else features
    return [features[n] for n in names]


def _torso_height(phi):
    """h = torso z above the mean sole z (CasADi)."""
    return phi["p_torso"][2] - 0.5 * (phi["p_left"][2] + phi["p_right"][2])


_HEIGHT_FEATURES = ("p_torso", "p_left", "p_right")


def home_torso_height(robot) -> float:
    """h at ``robot.q_home``: torso-frame height above the mean sole height [m] (default ``h_goal``)."""
    model = robot.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, robot.q_home)
    z = [data.oMf[robot.frame_id(n)].translation[2] for n in (TORSO_FRAME, *robot.foot_frames)]
    return float(z[0] - 0.5 * (z[1] + z[2]))


# ----------------------------------------------------------------- residuals
def _check_sizes(robot, ndx: int, nu: int) -> None:
    if ndx != 2 * robot.nv:
        raise CostConfigError(f"standing terms need ndx = 2 nv = {2 * robot.nv}, got {ndx}")


def _standing_residual(robot, name, feature_names, expression, params, ndx, nu, compile, features, group) -> SymbolicResidual:
    """A standing-term residual over the named features (shared ones from ``features``), in the library's cache."""
    return SymbolicResidual(
        name, _pick(robot, features, feature_names), expression, params, ndx, nu, compile=compile, group=group, cache_key=_KEY
    )


def height_residual(robot, ndx, nu, *, h_goal=None, compile=False, features=None, group=None) -> SymbolicResidual:
    """r = h − h_goal [m] (1); parameter ``h_goal`` (default: h at the home posture)."""
    _check_sizes(robot, ndx, nu)
    goal = home_torso_height(robot) if h_goal is None else float(h_goal)

    def expr(phi, p, u):
        return _torso_height(phi) - p["h_goal"]

    return _standing_residual(robot, "standing_height", _HEIGHT_FEATURES, expr, {"h_goal": goal}, ndx, nu, compile, features, group)


def com_velocity_residual(robot, ndx, nu, *, compile=False, features=None, group=None) -> SymbolicResidual:
    """r = vcom_xy [m/s] (2): the whole-body CoM's horizontal velocity."""
    _check_sizes(robot, ndx, nu)
    return _standing_residual(
        robot, "standing_com_velocity", ("vcom",), lambda phi, p, u: phi["vcom"][:2], None, ndx, nu, compile, features, group
    )


def joint_velocity_residual(robot, ndx, nu, *, compile=False, features=None, group=None) -> SymbolicResidual:
    """r = v[6:] [rad/s] (21): the actuated joint velocities."""
    _check_sizes(robot, ndx, nu)
    return _standing_residual(
        robot, "standing_joint_velocity", ("v_joints",), lambda phi, p, u: phi["v_joints"], None, ndx, nu, compile, features, group
    )


def _balance(phi):
    cp = phi["com"][:2] + CAPTURE_TIME * phi["vcom"][:2]
    left, right = phi["p_left"][:2], phi["p_right"][:2]
    delta = left - right
    dist = ca.sqrt(ca.sumsqr(delta) + FOOT_DISTANCE_EPS**2)
    axis = delta / dist
    half = ca.fmax(0.5 * dist - SEGMENT_MARGIN, 0.0)
    centre = 0.5 * (left + right)
    t = ca.fmax(-half, ca.fmin(half, ca.dot(cp - centre, axis)))
    return standing_factor(_torso_height(phi)) * (cp - (centre + t * axis))


def _balance_single(phi):
    cp = phi["com"][:2] + CAPTURE_TIME * phi["vcom"][:2]
    return standing_factor(_torso_height(phi)) * (cp - phi["p_left"][:2])


def balance_residual(robot, ndx, nu, *, single: bool = False, compile=False, features=None, group=None) -> SymbolicResidual:
    """r = s(h) (cp − P(cp)) [m] (2): capture point minus its projection P on the shortened foot segment (xy).

    ``single`` (features of single support, :func:`standing_terms` ``support``): the segment is the
    stance sole's origin, r = s(h) (cp − p_stance,xy).
    """
    _check_sizes(robot, ndx, nu)
    names = ("com", "vcom", *_HEIGHT_FEATURES)
    if single:
        name, expression = "standing_balance_single", lambda phi, p, u: _balance_single(phi)
    else:
        name, expression = "standing_balance", lambda phi, p, u: _balance(phi)
    return _standing_residual(robot, name, names, expression, None, ndx, nu, compile, features, group)


def _capture_point(phi, p, u=None):
    left, right = phi["p_left"], phi["p_right"]
    com, vcom = phi["com"], phi["vcom"]
    hc = ca.fmax(com[2] - 0.5 * (left[2] + right[2]), 0.1)  # CoM height above the soles, floored at 10 cm
    xi = com[:2] + vcom[:2] * ca.sqrt(hc / GRAVITY)  # instantaneous capture point (LIP), xy
    delta = left[:2] - right[:2]
    dist = ca.sqrt(ca.sumsqr(delta) + FOOT_DISTANCE_EPS**2)
    ey = delta / dist  # right -> left foot
    ex = ca.vertcat(ey[1], -ey[0])  # forward
    rel = xi - 0.5 * (left[:2] + right[:2])
    a, b = ca.dot(rel, ex), ca.dot(rel, ey)
    ax = SOLE_HALF_LENGTH - p["margin"]
    by = 0.5 * dist + SOLE_HALF_WIDTH - p["margin"]
    return ca.vertcat(a - ax, -ax - a, b - by, -by - b)


def _capture_point_single(phi, p, u=None):
    sole, com, vcom = phi["p_left"], phi["com"], phi["vcom"]
    hc = ca.fmax(com[2] - sole[2], 0.1)  # CoM height above the stance sole, floored at 10 cm
    xi = com[:2] + vcom[:2] * ca.sqrt(hc / GRAVITY)
    axis = phi["x_support"][:2]
    ex = axis / ca.sqrt(ca.sumsqr(axis) + FOOT_DISTANCE_EPS**2)  # the sole's forward direction, horizontal
    ey = ca.vertcat(-ex[1], ex[0])
    rel = xi - sole[:2]
    a, b = ca.dot(rel, ex), ca.dot(rel, ey)
    ax, by = SOLE_HALF_LENGTH - p["margin"], SOLE_HALF_WIDTH - p["margin"]
    return ca.vertcat(a - ax, -ax - a, b - by, -by - b)


def capture_point_residual(
    robot, ndx, nu, *, margin: float = SUPPORT_MARGIN, single: bool = False, compile=False, features=None, group=None
) -> SymbolicResidual:
    """Capture point beyond the support rectangle of both soles [m] (4; negative inside). Not in the paper.

    ξ = c_xy + v_c,xy sqrt(h_c / g) (linear inverted pendulum, h_c the CoM height above the mean
    sole height) in the frame of the feet: x forward (perpendicular to the right→left sole
    segment), y along it, origin at the soles' midpoint. Rows ``[a − X', −X' − a, b − Y', −Y' − b]``
    with (a, b) = ξ there, X' = X − margin (X the sole half length) and Y' = ½ |Δ| + Y − margin.
    A state whose ξ leaves the feet's support cannot be stopped without a step; with the rectify norm
    the term is ~0 inside and grows linearly outside. The rectangle is the support polygon of two
    parallel soles side by side (the stance of this task); for staggered feet it approximates it.

    ``single`` (features of single support, :func:`standing_terms` ``support``): the rectangle is
    the stance sole's, X' by Y − margin about its origin, x along its horizontal x-axis.
    """
    _check_sizes(robot, ndx, nu)
    if not (np.isfinite(margin) and 0.0 <= margin < SOLE_HALF_WIDTH):
        raise CostConfigError(f"capture-point margin must be in [0, {SOLE_HALF_WIDTH}) m, got {margin}")
    if single:
        names, name, expression = ("com", "vcom", "p_left", "x_support"), "standing_capture_point_single", _capture_point_single
    else:
        names, name, expression = ("com", "vcom", "p_left", "p_right"), "standing_capture_point", _capture_point
    return _standing_residual(robot, name, names, expression, {"margin": margin}, ndx, nu, compile, features, group)


def _upright(phi):
    s = standing_factor(_torso_height(phi))
    ez = ca.DM([0.0, 0.0, 1.0])
    return ca.vertcat(
        phi["z_torso"][2] - 1.0,
        UPRIGHT_PELVIS_SCALE * (phi["z_pelvis"][2] - 1.0),
        UPRIGHT_FOOT_SCALE * s * (phi["z_left"] - ez),
        UPRIGHT_FOOT_SCALE * s * (phi["z_right"] - ez),
    )


def upright_residual(robot, ndx, nu, *, compile=False, features=None, group=None) -> SymbolicResidual:
    """r (8) = [torso z-axis z − 1; 0.3 (pelvis z-axis z − 1); 0.1 s(h) (left sole z-axis − e_z); 0.1 s(h) (right − e_z)]."""
    _check_sizes(robot, ndx, nu)
    names = ("z_torso", "z_pelvis", "z_left", "z_right", *_HEIGHT_FEATURES)
    return _standing_residual(robot, "standing_upright", names, lambda phi, p, u: _upright(phi), None, ndx, nu, compile, features, group)


def posture_residual(robot, ndx, nu, *, q_ref=None, compile=False, features=None, group=None) -> SymbolicResidual:
    """r = q[7:] − q_ref [rad] (21); parameter ``q_ref`` (default ``q_home[7:]``)."""
    _check_sizes(robot, ndx, nu)
    ref = np.array(robot.q_home[7:] if q_ref is None else q_ref, dtype=float)
    return _standing_residual(
        robot,
        "standing_posture",
        ("q_joints",),
        lambda phi, p, u: phi["q_joints"] - p["q_ref"],
        {"q_ref": ref},
        ndx,
        nu,
        compile,
        features,
        group,
    )


def _foot_velocity(phi):
    s = standing_factor(_torso_height(phi))
    return s * (phi["vcom"][:2] - 0.5 * (phi["v_left"][:2] + phi["v_right"][:2]))


def foot_velocity_residual(robot, ndx, nu, *, compile=False, features=None, group=None) -> SymbolicResidual:
    """r = s(h) (vcom_xy − ½ (v_left,xy + v_right,xy)) [m/s] (2), sole-frame world velocities."""
    _check_sizes(robot, ndx, nu)
    names = ("vcom", "v_left", "v_right", *_HEIGHT_FEATURES)
    return _standing_residual(
        robot, "standing_foot_velocity", names, lambda phi, p, u: _foot_velocity(phi), None, ndx, nu, compile, features, group
    )


def control_residual(robot, ndx, nu, *, u_ref=None, compile=False) -> SymbolicResidual:
    """r = u − u_ref [rad] (nu); u are joint position targets, parameter ``u_ref`` (default ``q_home[7:]``)."""
    _check_sizes(robot, ndx, nu)
    ref = np.array(robot.q_home[7:] if u_ref is None else u_ref, dtype=float)
    if nu != ref.size:
        raise CostConfigError(f"control term: u are {ref.size} joint position targets, got nu = {nu}")
    return SymbolicResidual(
        "standing_control", (), lambda phi, p, u: u - p["u_ref"], {"u_ref": ref}, ndx, nu, uses_u=True, compile=compile, cache_key=_KEY
    )


# ------------------------------------------------------------------ builders
def _weights(weights: str | Mapping[str, float], overrides: Mapping[str, float] | None) -> dict[str, float]:
    if isinstance(weights, str):
        table = {"paper": PAPER_WEIGHTS, "code": CODE_WEIGHTS}.get(weights)
        if table is None:
            raise CostConfigError(f"weights must be 'paper', 'code' or a mapping, got {weights!r}")
        out = dict(table)
    else:
        out = dict(PAPER_WEIGHTS)
        overrides = {**dict(weights), **dict(overrides or {})}
    for name, value in dict(overrides or {}).items():
        if name not in out:
            raise CostConfigError(f"unknown standing term {name!r}; terms: {list(STANDING_TERM_NAMES)}")
        out[name] = value
    return out


def standing_terms(
    robot,
    ndx: int,
    nu: int,
    weights: str | Mapping[str, float] = "paper",
    compile: bool = False,
    *,
    overrides: Mapping[str, float] | None = None,
    include: Sequence[str] | None = None,
    h_goal: float | None = None,
    q_ref: np.ndarray | None = None,
    u_ref: np.ndarray | None = None,
    capture_weight: float = 0.0,
    capture_margin: float = SUPPORT_MARGIN,
    support: str | None = None,
) -> list[CostTerm]:
    """The standing cost terms of Table V (and, with ``capture_weight`` > 0, the extra ``capture_point`` term).

    Args:
        robot: the :class:`~wbc_avoid.robot.Robot` (H12 frame names ``torso_link``,
            ``pelvis`` and ``robot.foot_frames``).
        ndx: tangent size of the state (2 nv).
        nu: control size (the 21 joint position targets when ``control`` is included).
        weights: ``"paper"`` (Table V, default), ``"code"`` (the reference task file),
            or a mapping name -> weight overriding the paper's values.
        compile: C-compile the CasADi functions (cached on disk).
        overrides: name -> weight applied on top of ``weights``.
        include: names of the terms to build (default all, in
            :data:`STANDING_TERM_NAMES` order).
        h_goal: height goal [m] (default: h at the home posture).
        q_ref, u_ref: posture and control references (default ``q_home[7:]``).
        capture_weight: weight of a ``capture_point`` term (:func:`capture_point_residual`,
            rectify norm :data:`CAPTURE_POINT_NORM`), appended after the paper's terms and sharing
            their features; 0 (default) leaves it out, as in the paper.
        capture_margin: inset [m] of that term's support rectangle.
        support: None (default) stands on both soles; a sole frame of ``robot.foot_frames`` is
            single support on it (the other sole swings): ``height`` is the torso above that
            sole, ``balance`` pulls the capture point over its origin, ``foot_velocity`` reads
            its velocity alone, ``capture_point`` keeps the capture point in its rectangle, and
            ``upright`` still keeps both soles flat.

    Returns:
        CostTerms named as in :data:`STANDING_TERM_NAMES` (plus ``capture_point``), all active.
    """
    if not (np.isfinite(capture_weight) and capture_weight >= 0.0):
        raise CostConfigError(f"capture_weight must be >= 0, got {capture_weight}")
    _check_sizes(robot, ndx, nu)
    table = _weights(weights, overrides)
    names = STANDING_TERM_NAMES if include is None else tuple(include)
    unknown = [n for n in names if n not in STANDING_TERM_NAMES]
    if unknown:
        raise CostConfigError(f"unknown standing terms {unknown}; terms: {list(STANDING_TERM_NAMES)}")
    if support is not None and support not in robot.foot_frames:
        raise CostConfigError(f"standing_terms: support must be None or one of {list(robot.foot_frames)}, got {support!r}")
    single = support is not None
    feats = _features(robot, support)
    # one evaluation of every feature per knot and point, shared by the terms
    kw = {"compile": compile, "group": FeatureGroup(feats.values())}
    builders = {
        "height": lambda: height_residual(robot, ndx, nu, h_goal=h_goal, features=feats, **kw),
        "com_velocity": lambda: com_velocity_residual(robot, ndx, nu, features=feats, **kw),
        "joint_velocity": lambda: joint_velocity_residual(robot, ndx, nu, features=feats, **kw),
        "balance": lambda: balance_residual(robot, ndx, nu, single=single, features=feats, **kw),
        "upright": lambda: upright_residual(robot, ndx, nu, features=feats, **kw),
        "posture": lambda: posture_residual(robot, ndx, nu, q_ref=q_ref, features=feats, **kw),
        "foot_velocity": lambda: foot_velocity_residual(robot, ndx, nu, features=feats, **kw),
        "control": lambda: control_residual(robot, ndx, nu, u_ref=u_ref, compile=compile),
    }
    terms = []
    for name in names:
        norm_id, params = NORMS[name]
        terms.append(CostTerm(name, builders[name](), Norm.from_mjpc(norm_id, params), table[name]))
    if capture_weight > 0.0:
        residual = capture_point_residual(robot, ndx, nu, margin=capture_margin, single=single, features=feats, **kw)
        terms.append(CostTerm("capture_point", residual, Norm.from_mjpc(*CAPTURE_POINT_NORM), capture_weight))
    return terms


def standing_cost_sum(
    robot,
    state,
    nu: int,
    terminal: bool = False,
    weights: str | Mapping[str, float] = "paper",
    compile: bool = False,
    **kwargs,
) -> CostSum:
    """A :class:`CostSum` of the standing terms; a terminal sum skips ``control`` (it has no u).

    ``kwargs`` go to :func:`standing_terms` (``overrides``, ``include``, ``h_goal``, ``q_ref``, ``u_ref``).
    """
    include = kwargs.pop("include", None)
    names = STANDING_TERM_NAMES if include is None else tuple(include)
    if terminal:
        names = tuple(n for n in names if n != "control")
    cost = CostSum(state, nu, terminal=terminal)
    for term in standing_terms(robot, state.ndx, nu, weights, compile, include=names, **kwargs):
        cost.add(term)
    return cost
