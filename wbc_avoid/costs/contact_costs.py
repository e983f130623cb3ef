r"""Contact wrench cone of a rectangular sole: a cost keeping the planned foot wrenches physical.

The knot's contact dynamics (:mod:`wbc_avoid.dynamics.contact`) treat each foot as a rigid 6D
contact, so a plan may ask the floor to pull on the foot, to hold a centre of pressure (CoP)
beyond the sole's edge or to resist a tangential force beyond friction. This module penalises
the wrench ``w = (f, tau)`` of each foot (LOCAL sole frame, origin at the centre of the sole's
bottom face, acting on the robot; :class:`~wbc_avoid.costs.features.ContactForces`) outside the
contact wrench cone of a rectangular sole of half sizes X (along x) and Y (along y) with friction
coefficient mu (linearised friction pyramid; Caron, Pham, Nakamura, "Stability of surface
contacts for humanoid robots", ICRA 2015):

* unilateral:      f_z ≥ f_min
* friction:        |f_x| ≤ mu f_z,  |f_y| ≤ mu f_z
* CoP in the sole: |tau_x| ≤ Y f_z, |tau_y| ≤ X f_z    (CoP = (-tau_y, tau_x) / f_z)
* yaw (optional):  tau_min ≤ tau_z ≤ tau_max with
  tau_min = -mu (X + Y) f_z + |Y f_x - mu tau_x| + |X f_y - mu tau_y|,
  tau_max = +mu (X + Y) f_z - |Y f_x + mu tau_x| - |X f_y + mu tau_y|
  (8 linear rows).

Every condition is written as one linear row ``a_i·w - b_i ≤ 0`` scaled to newtons (the CoP rows
divided by the half size, the yaw rows by X + Y) and divided by ``force_scale`` (default: the
robot's weight m g), so the residual ``r = (A w - b) / force_scale`` is a dimensionless fraction of
the body weight, negative inside the cone. With the rectify norm (MJPC id 8, small ``p``) the cost
is ~0 inside the cone and grows linearly with the violation outside. :func:`wrench_cone_matrix`
gives the numeric ``A``, ``b`` (the same rows; rows 0: unilateral, 1-4: friction, 5-8: CoP,
9-16: yaw).

The residual uses u (the forces depend on the control): it belongs on running knots only (a
terminal :class:`~wbc_avoid.costs.cost_sum.CostSum` refuses it; the feature raises at a knot
without forces).
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from ..kinematics import NONE
from . import CostConfigError
from .cost_sum import CostTerm
from .features import ContactForces
from .norms import Norm, NormKind
from .symbolic import SymbolicResidual

__all__ = [
    "SOLE_HALF_LENGTH",
    "SOLE_HALF_WIDTH",
    "ContactForces",
    "ContactWrenchCone",
    "contact_terms",
    "wrench_cone_matrix",
    "wrench_cone_rows",
]

SOLE_HALF_LENGTH = 0.115
"""X [m]: half length of the H12 sole box along the sole frame's x (robots/h12/generate.py SOLE_HALF)."""
SOLE_HALF_WIDTH = 0.04
"""Y [m]: half width of the H12 sole box along y."""


def wrench_cone_rows(w, mu, half_length, half_width, f_min=0.0, yaw: bool = True) -> list:
    """The cone rows ``a_i·w - b_i`` (newtons, unscaled) of a wrench ``w`` = (fx, fy, fz, tx, ty, tz).

    Plain arithmetic: ``w`` and the parameters may be floats, numpy arrays or CasADi symbols.
    """
    fx, fy, fz, tx, ty, tz = (w[i] for i in range(6))
    x, y = half_length, half_width
    rows = [
        f_min - fz,
        fx - mu * fz,
        -fx - mu * fz,
        fy - mu * fz,
        -fy - mu * fz,
        tx / y - fz,
        -tx / y - fz,
        ty / x - fz,
        -ty / x - fz,
    ]
    if yaw:
        xy = x + y
        for s1 in (1.0, -1.0):
            for s2 in (1.0, -1.0):
                # tau_z >= tau_min
                rows.append((-tz + s1 * (y * fx - mu * tx) + s2 * (x * fy - mu * ty)) / xy - mu * fz)
        for s1 in (1.0, -1.0):
            for s2 in (1.0, -1.0):
                # tau_z <= tau_max
                rows.append((tz + s1 * (y * fx + mu * tx) + s2 * (x * fy + mu * ty)) / xy - mu * fz)
    return rows


def wrench_cone_matrix(
    mu: float = 0.7,
    half_length: float = SOLE_HALF_LENGTH,
    half_width: float = SOLE_HALF_WIDTH,
    f_min: float = 0.0,
    yaw: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` with the cone ``A w ≤ b`` (rows in newtons, as :func:`wrench_cone_rows`)."""
    zero = np.array(wrench_cone_rows(np.zeros(6), mu, half_length, half_width, f_min, yaw))
    A = np.stack([np.array(wrench_cone_rows(e, mu, half_length, half_width, f_min, yaw)) - zero for e in np.eye(6)], axis=1)  # noqa: N806
    return A, -zero


class ContactWrenchCone(SymbolicResidual):
    """``r = (A w - b) / force_scale`` for the wrench ``w`` of one or more contact frames (17 rows each, 9 without yaw).

    Args:
        name: residual name.
        model: the robot's Pinocchio model.
        frames: contact frame(s) (names or ids) whose wrenches are constrained; they must be
            contacts of the knots the cost is used on.
        ndx, nu: knot sizes.
        mu: friction coefficient (> 0).
        half_length, half_width: sole half sizes X, Y [m] (> 0) in the contact frame, centred on its origin.
        f_min: minimum normal force [N] (≥ 0).
        yaw: include the 8 yaw-torque rows.
        force_scale: divides every row [N] (> 0; :func:`contact_terms` uses m g).
        compile: C-compile the CasADi function.

    ``mu``, ``half_length``, ``half_width``, ``f_min`` and ``force_scale`` are parameters
    (:meth:`set_param`), e.g. to change mu per knot.

    It reads the knot's contact forces only, no kinematics (``kinematics = "none"``): a knot whose
    other costs need none (the compiled knot's) skips Pinocchio's kinematics for it.
    """

    kinematics = NONE
    frames = ()

    def __init__(
        self,
        name: str,
        model,
        frames,
        ndx: int,
        nu: int,
        *,
        mu: float = 0.7,
        half_length: float = SOLE_HALF_LENGTH,
        half_width: float = SOLE_HALF_WIDTH,
        f_min: float = 0.0,
        yaw: bool = True,
        force_scale: float = 1.0,
        compile: bool = False,
    ) -> None:
        for key, value, low in (
            ("mu", mu, 0.0),
            ("half_length", half_length, 0.0),
            ("half_width", half_width, 0.0),
            ("force_scale", force_scale, 0.0),
        ):
            if not np.isfinite(value) or value <= low:
                raise CostConfigError(f"{name}: {key} must be finite and > 0, got {value}")
        if not np.isfinite(f_min) or f_min < 0.0:
            raise CostConfigError(f"{name}: f_min must be finite and >= 0 [N], got {f_min}")
        feature = ContactForces("w", model, frames)
        ncontacts = len(feature.frame_ids)
        self.yaw = bool(yaw)
        self.rows_per_contact = 17 if yaw else 9

        def expression(phi, p, u):
            w = phi["w"]
            rows = []
            for k in range(ncontacts):
                rows += wrench_cone_rows(w[6 * k : 6 * k + 6], p["mu"], p["half_length"], p["half_width"], p["f_min"], yaw)
            return ca.vertcat(*rows) / p["force_scale"]

        params = {"mu": mu, "half_length": half_length, "half_width": half_width, "f_min": f_min, "force_scale": force_scale}
        super().__init__(
            name, [feature], expression, params, ndx, nu, compile=compile, cache_key=("wbc_avoid.contact_wrench_cone", ncontacts, self.yaw)
        )
        self.frame_ids = feature.frame_ids


def contact_terms(
    robot,
    ndx: int | None = None,
    nu: int | None = None,
    weight: float = 10.0,
    mu: float = 0.7,
    *,
    half_length: float = SOLE_HALF_LENGTH,
    half_width: float = SOLE_HALF_WIDTH,
    f_min: float = 0.0,
    yaw: bool = True,
    p: float = 0.01,
    force_scale: float | None = None,
    frames: Sequence[str] | None = None,
    per_foot: bool = False,
    compile: bool = False,
) -> list[CostTerm]:
    """Contact wrench cone terms: :class:`ContactWrenchCone` with the rectify norm (MJPC id 8).

    Args:
        robot: the :class:`~wbc_avoid.robot.Robot`.
        ndx, nu: knot sizes (default 2 nv and the robot's nu).
        weight: weight of each term (untuned default).
        mu: friction coefficient.
        half_length, half_width, f_min, yaw: see :class:`ContactWrenchCone`.
        p: rectify smoothing (in units of ``force_scale``: 0.01 m g ≈ 6.6 N on the H12).
        force_scale: [N], default the robot's weight m g.
        frames: contact frames (default ``robot.foot_frames``).
        per_foot: one term per frame, ``contact_wrench_cone_<frame>`` (per-foot cost values);
            default one stacked term ``contact_wrench_cone`` (all frames, 17 rows each, in
            ``frames`` order; one norm evaluation instead of one per foot).
        compile: C-compile the CasADi function.

    Returns:
        Terms for the running knots (they use u: not for a terminal cost).
    """
    ndx = 2 * robot.nv if ndx is None else int(ndx)
    nu = robot.nu if nu is None else int(nu)
    scale = robot.total_mass * 9.81 if force_scale is None else float(force_scale)
    frames = tuple(robot.foot_frames if frames is None else frames)
    groups = [(f"contact_wrench_cone_{f}", (f,)) for f in frames] if per_foot else [("contact_wrench_cone", frames)]
    terms = []
    for name, fr in groups:
        res = ContactWrenchCone(
            name, robot.model, fr, ndx, nu,
            mu=mu, half_length=half_length, half_width=half_width, f_min=f_min, yaw=yaw, force_scale=scale, compile=compile,
        )  # fmt: skip
        terms.append(CostTerm(name, res, Norm(NormKind.RECTIFY, p=p), weight))
    return terms
