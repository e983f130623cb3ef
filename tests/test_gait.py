"""Contact schedules: the checks of a step and a schedule, the phases, and the swing reference."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_avoid import InvalidInputError
from wbc_avoid.gait import ContactSchedule, Step, swing_reference


def test_step_checks_every_field():
    step = Step("left_foot", (0.02, 0.3), liftoff=0.5, duration=0.4, height=0.05)
    assert step.target == (0.02, 0.3) and step.touchdown == pytest.approx(0.9)
    for kwargs, field in (
        ({"foot": ""}, "foot"),
        ({"target": (0.0,)}, "target"),
        ({"target": (0.0, np.nan)}, "target"),
        ({"target": "ab"}, "target"),
        ({"liftoff": np.inf}, "liftoff"),
        ({"duration": 0.0}, "duration"),
        ({"duration": True}, "duration"),
        ({"height": -0.01}, "height"),
    ):
        args = {"foot": "left_foot", "target": (0.0, 0.3), "liftoff": 0.5, **kwargs}
        with pytest.raises(InvalidInputError, match=f"Step.{field}"):
            Step(**args)


def test_schedule_phases_and_refusals():
    a = Step("left_foot", (0.0, 0.3), liftoff=0.2, duration=0.4)
    b = Step("right_foot", (0.0, 0.0), liftoff=0.6, duration=0.3)
    schedule = ContactSchedule((a, b))
    assert schedule.swing_at(0.19) is None and schedule.swing_at(0.2) is a and schedule.swing_at(0.5999) is a
    assert schedule.swing_at(0.6) is b and schedule.swing_at(0.9) is None
    assert schedule.landed_between(0.5, 0.6) is a and schedule.landed_between(0.6, 0.7) is None
    assert schedule.landed_between(0.85, 0.95) is b
    assert ContactSchedule().swing_at(0.0) is None
    with pytest.raises(InvalidInputError, match=r"steps\[1\] lifts at 0.5"):
        ContactSchedule((a, Step("right_foot", (0.0, 0.0), liftoff=0.5)))
    with pytest.raises(InvalidInputError, match=r"steps\[0\] must be a Step"):
        ContactSchedule(({"foot": "left_foot"},))


def test_swing_reference_ends_apex_and_velocity():
    step = Step("left_foot", (0.1, 0.4), liftoff=1.0, duration=0.5, height=0.06)
    start = np.array([0.02, 0.16, -0.001])
    before, lift, mid, land, after = (swing_reference(step, start, t) for t in (0.5, 1.0, 1.25, 1.5, 2.0))
    for ref in (before, lift):
        np.testing.assert_allclose(ref, np.r_[start, 0.0, 0.0, 0.0], atol=1e-15)
    for ref in (land, after):
        np.testing.assert_allclose(ref, np.r_[0.1, 0.4, start[2], 0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(mid[:3], [0.06, 0.28, start[2] + 0.06], atol=1e-15)  # half way, at the apex
    assert mid[5] == pytest.approx(0.0, abs=1e-15) and mid[3] > 0.0 and mid[4] > 0.0
    rng = np.random.default_rng(3)
    for t in rng.uniform(1.0, 1.5, 5):  # the velocity is the time derivative of the position
        h = 1e-6
        fd = (swing_reference(step, start, t + h)[:3] - swing_reference(step, start, t - h)[:3]) / (2 * h)
        np.testing.assert_allclose(swing_reference(step, start, t)[3:], fd, rtol=1e-6, atol=1e-8)


def test_step_mode_lands_at_its_offset_in_the_heading_frame():
    from wbc_avoid.gait import STEP_MODES, StepMode

    mode = StepMode(1, (0.1, -0.2), delay=0.04, duration=0.25, height=0.03)
    feet = ("left_foot", "right_foot")
    step = mode.step(feet, np.array([1.0, 2.0, 0.0]), np.pi / 2, t_plan=0.5)  # facing +y: forward is +y, left is -x
    assert step.foot == "right_foot" and (step.liftoff, step.duration, step.height) == (0.54, 0.25, 0.03)
    np.testing.assert_allclose(step.target, (1.2, 2.1), atol=1e-12)
    assert set(STEP_MODES) == {"step_left", "step_right", "step_left_back", "step_right_back"}
    with pytest.raises(TypeError):
        STEP_MODES["mine"] = mode  # the named modes are read-only
