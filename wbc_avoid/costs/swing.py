"""The swing-foot term of a step: the swinging sole follows its reference and lands flat, at rest.

:class:`SwingFootResidual` (7 rows) of the swinging sole ``foot`` and the other sole ``stance``::

    r = [ p_foot − p_ref                        (3) [m]
          c_v (v_foot − v_ref)                  (3) [m/s, times c_v in s]
          (x_foot × x_stance)_z ]               (1)

with p_foot, v_foot the sole frame origin's world position and world-aligned linear velocity,
(p_ref, v_ref) the knot parameter :data:`SWING_TARGET` (6: the reference of
:func:`~wbc_avoid.gait.swing_reference` at the knot's time), and x_foot, x_stance the soles' world
x-axes: the last row is the sine of the yaw between the soles when both are flat, zero when they
are parallel. Keeping the swinging sole flat is the ``upright`` term's (its sole rows read both
soles in single support, :func:`~wbc_avoid.costs.standing.standing_terms`). On the first
knot after touchdown (both soles in contact) the same term with the reference (target, 0) makes the
landing one at rest where the step asked.
"""

from __future__ import annotations

from types import MappingProxyType

import casadi as ca
import numpy as np

from ..gait import other_sole
from . import CostConfigError
from .cost_sum import CostTerm
from .features import FrameAxis, FrameLinearVelocity, FramePosition
from .norms import Norm, NormKind
from .symbolic import SymbolicResidual

__all__ = ["SWING_TARGET", "SwingFootResidual", "swing_term"]

SWING_TARGET = "swing_target"
"""Knot parameter of :class:`SwingFootResidual`: the swinging sole's reference (position [m],
velocity [m/s]) at the knot, world frame (6)."""

_KEY = "wbc_avoid.swing"


class SwingFootResidual(SymbolicResidual):
    """The 7 rows of the module docstring for the sole ``foot`` (the other sole ``stance``);
    ``velocity_scale`` c_v [s] > 0 weighs the velocity rows against the position rows."""

    knot_parameters = MappingProxyType({SWING_TARGET: 6})

    def __init__(self, robot, foot: str, stance: str, ndx: int, nu: int, *, velocity_scale: float = 0.1, compile: bool = False) -> None:
        feet = tuple(robot.foot_frames)
        if foot not in feet or stance not in feet or foot == stance:
            raise CostConfigError(
                f"SwingFootResidual: foot and stance must be two different soles of {list(feet)}, got {foot!r}, {stance!r}"
            )
        if not (np.isfinite(velocity_scale) and velocity_scale > 0.0):
            raise CostConfigError(f"SwingFootResidual: velocity_scale must be finite and > 0 [s], got {velocity_scale!r}")
        m = robot.model
        fid, sid = robot.frame_id(foot), robot.frame_id(stance)
        features = [
            FramePosition("p_foot", m, fid),
            FrameLinearVelocity("v_foot", m, fid),
            FrameAxis("x_foot", m, fid, 0),
            FrameAxis("x_stance", m, sid, 0),
        ]

        def expression(phi, p, u):
            xf, xs = phi["x_foot"], phi["x_stance"]
            return ca.vertcat(
                phi["p_foot"] - p["ref"][:3],
                p["velocity_scale"] * (phi["v_foot"] - p["ref"][3:]),
                xf[0] * xs[1] - xf[1] * xs[0],
            )

        params = {"ref": np.zeros(6), "velocity_scale": float(velocity_scale)}
        super().__init__("swing_foot", features, expression, params, ndx, nu, compile=compile, cache_key=_KEY)
        self.foot, self.stance = foot, stance

    def _set_knot_parameter(self, name: str, value: np.ndarray) -> None:
        """The reference (position [m], velocity [m/s]) of :data:`SWING_TARGET` at this knot."""
        self.set_param("ref", value)


def swing_term(robot, foot: str, ndx: int, nu: int, *, weight: float, velocity_scale: float = 0.1, compile: bool = False) -> CostTerm:
    """The ``swing_foot`` term of the sole ``foot`` (the other sole the stance): quadratic norm, ``weight``."""
    stance = other_sole(robot.foot_frames, foot) if foot in robot.foot_frames else None  # the residual refuses a non-sole
    residual = SwingFootResidual(robot, foot, stance, ndx, nu, velocity_scale=velocity_scale, compile=compile)
    return CostTerm("swing_foot", residual, Norm(NormKind.QUADRATIC), weight)
