"""Contact schedules: which soles are on the floor when, and where a swinging sole should be.

A :class:`Step` lifts one sole at ``liftoff`` [s, episode time], swings it for ``duration`` [s]
and puts it down flat with its sole frame's origin at ``target`` (x, y) [m, world], on the floor
height it left. A :class:`ContactSchedule` is a sequence of steps, one sole in the air at a time
(no flight phase). :func:`swing_reference` is the reference the swing-foot cost tracks:

* horizontally, the minimum-jerk blend ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` from the sole's position at
  liftoff to the target (zero velocity and acceleration at both ends), τ = (t − liftoff) / duration;
* vertically, the floor height plus ``height · 16 τ² (1 − τ)²`` (apex ``height`` at mid-swing, zero
  vertical velocity at liftoff and touchdown).

The reference is a pair (position [m], velocity [m/s]) in the world frame; before liftoff it is the
liftoff position, after touchdown the target, both at rest.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .errors import InvalidInputError, finite_number

__all__ = ["STEP_MODES", "TIME_TOLERANCE", "ContactSchedule", "Step", "StepMode", "other_sole", "swing_reference"]

TIME_TOLERANCE = 1e-9
"""[s]: times closer than this count as equal (knot times are sums of floats)."""


@dataclass(frozen=True)
class Step:
    """One step of a sole.

    Attributes:
        foot: the sole frame that swings (one of the robot's ``foot_frames``).
        target: (x, y) [m] world position of the sole frame's origin at touchdown.
        liftoff: episode time [s] the sole leaves the floor.
        duration: swing time [s] from liftoff to touchdown (> 0).
        height: apex [m] of the swing above the floor (>= 0).
    """

    foot: str
    target: tuple[float, float]
    liftoff: float
    duration: float = 0.4
    height: float = 0.05

    def __post_init__(self) -> None:
        if not isinstance(self.foot, str) or not self.foot:
            raise InvalidInputError(f"Step.foot must be a sole frame name, got {self.foot!r}")
        target = tuple(self.target) if isinstance(self.target, Iterable) and not isinstance(self.target, str) else None
        if target is None or len(target) != 2 or not all(finite_number(c) for c in target):
            raise InvalidInputError(f"Step.target must be two finite numbers (x, y) in m, got {self.target!r}")
        object.__setattr__(self, "target", (float(target[0]), float(target[1])))
        for name, low, strict in (("liftoff", None, False), ("duration", 0.0, True), ("height", 0.0, False)):
            value = getattr(self, name)
            if not finite_number(value) or (low is not None and (value <= low if strict else value < low)):
                bound = "" if low is None else (" > 0" if strict else " >= 0")
                raise InvalidInputError(f"Step.{name} must be a finite number{bound} in s or m, got {value!r}")
            object.__setattr__(self, name, float(value))

    @property
    def touchdown(self) -> float:
        """Episode time [s] the sole lands: ``liftoff + duration``."""
        return self.liftoff + self.duration


@dataclass(frozen=True)
class ContactSchedule:
    """Steps in time order, one sole in the air at a time (a step lifts at or after the previous
    one's touchdown). The empty schedule is standing on both soles throughout."""

    steps: tuple[Step, ...] = ()

    def __post_init__(self) -> None:
        steps = tuple(self.steps)
        for k, step in enumerate(steps):
            if not isinstance(step, Step):
                raise InvalidInputError(f"ContactSchedule.steps[{k}] must be a Step, got {type(step).__name__}")
        for k in range(1, len(steps)):
            if steps[k].liftoff < steps[k - 1].touchdown - TIME_TOLERANCE:
                raise InvalidInputError(
                    f"ContactSchedule.steps[{k}] lifts at {steps[k].liftoff!r} s, before steps[{k - 1}] lands "
                    f"({steps[k - 1].touchdown!r} s): one sole in the air at a time, in time order"
                )
        object.__setattr__(self, "steps", steps)

    def swing_at(self, t: float) -> Step | None:
        """The step whose sole is in the air at time ``t`` [s] (liftoff <= t < touchdown, times
        within :data:`TIME_TOLERANCE` counting as equal), or None."""
        t = t + TIME_TOLERANCE
        for step in self.steps:
            if step.liftoff <= t < step.touchdown:
                return step
        return None

    def landed_between(self, t0: float, t1: float) -> Step | None:
        """The step that lands in (t0, t1] [s] (its touchdown; :data:`TIME_TOLERANCE`), or None."""
        for step in self.steps:
            if t0 + TIME_TOLERANCE < step.touchdown <= t1 + TIME_TOLERANCE:
                return step
        return None


@dataclass(frozen=True)
class StepMode:
    """A dodge by one step, relative to where the robot stands when it is chosen.

    Attributes:
        sole: index of the stepping sole in the robot's ``foot_frames`` (0: the first, the H12's left).
        offset: (forward, leftward) [m] of the landing from the sole's position, in the frame of
            the base's heading (its yaw).
        delay: time [s] from the plan's start to liftoff (>= 0).
        duration: swing time [s] (> 0).
        height: swing apex [m] (>= 0).
        seed: the dodge seed (a name of :data:`wbc_avoid.mpc.DODGE_SEEDS`) whose targets start the
            step's solve, rolled out with the step's schedule; None starts from the warm start.
    """

    sole: int
    offset: tuple[float, float]
    delay: float = 0.0
    duration: float = 0.3
    height: float = 0.05
    seed: str | None = None

    def step(self, feet: tuple[str, ...], position: np.ndarray, yaw: float, t_plan: float) -> Step:
        """The :class:`Step` of this mode for a plan starting at ``t_plan`` [s], the sole standing
        at ``position`` (3) [m] and the base heading ``yaw`` [rad]."""
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = self.offset
        target = (float(position[0] + c * dx - s * dy), float(position[1] + s * dx + c * dy))
        return Step(feet[self.sole], target, t_plan + self.delay, self.duration, self.height)


STEP_MODES = MappingProxyType(
    {
        "step_left": StepMode(0, (0.0, 0.25), seed="sway_left"),
        "step_right": StepMode(1, (0.0, -0.25), seed="sway_right"),
        "step_left_back": StepMode(0, (-0.2, 0.15)),
        "step_right_back": StepMode(1, (-0.2, -0.15)),
    }
)
"""Named step modes of ``MPCConfig.solver.dodge_steps``: a sideways step of 25 cm of either sole
started from the sway to that side, or a step back and out of 20 cm and 15 cm from the warm start;
0.3 s swings, 5 cm high, lifting at once."""


def other_sole(feet, foot: str) -> str:
    """The sole of the two ``feet`` that is not ``foot`` (the stance while ``foot`` swings)."""
    left, right = feet
    return right if foot == left else left


def swing_reference(step: Step, start: np.ndarray, t: float) -> np.ndarray:
    """The swinging sole's reference at time ``t`` [s]: (position [m], velocity [m/s]) (6,), world
    frame, from its sole position ``start`` (3) [m] at liftoff (module docstring)."""
    start = np.asarray(start, dtype=float)
    tau = min(max((t - step.liftoff) / step.duration, 0.0), 1.0)
    s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / step.duration
    bump = 16.0 * tau**2 * (1.0 - tau) ** 2
    dbump = 32.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / step.duration
    delta = np.array([step.target[0] - start[0], step.target[1] - start[1]])
    out = np.empty(6)
    out[:2] = start[:2] + s * delta
    out[2] = start[2] + step.height * bump
    out[3:5] = ds * delta
    out[5] = step.height * dbump
    return out
