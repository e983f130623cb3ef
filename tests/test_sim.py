"""Closed-loop episodes: success, hit and fall detection, determinism, bad controllers."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from wbc_avoid import InvalidInputError
from wbc_avoid.launcher import Trajectory, aimed_trajectory
from wbc_avoid.sim import EpisodeConfig, HoldHome, PreparingPlanner, run_episode


def aimed_at(robot, site: str, start: np.ndarray, speed: float = 5.0, miss: np.ndarray | None = None) -> Trajectory:
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    target = data.oMf[robot.frame_id(site)].translation + (0 if miss is None else miss)
    return aimed_trajectory(start, target, speed, target_site=site)


def test_no_obstacle_hold_home_stands(h12):
    record = run_episode(h12, HoldHome(h12), None, EpisodeConfig(duration=1.0))
    assert record.success and not record.hit and not record.fell
    assert record.steps == 500 and record.targets.shape == (500, 21)


def test_obstacle_at_torso_hits_and_names_the_link(h12):
    trajectory = aimed_at(h12, "cps_torso_link_04", np.array([2.5, 0.0, 1.3]))
    record = run_episode(h12, HoldHome(h12), trajectory)
    assert record.hit and not record.success
    assert record.hit_link == "torso_link"
    assert record.hit_geom == "torso_box"  # the front of the torso box, not the link's head sphere
    assert record.hit_time == pytest.approx(trajectory.flight_time, abs=0.08)
    assert record.min_clearance <= 0.0
    assert record.survival_time == record.hit_time


def test_wide_miss_succeeds(h12):
    trajectory = aimed_at(h12, "cps_torso_link_04", np.array([2.5, 0.0, 1.3]), miss=np.array([0.0, 1.5, 0.0]))
    record = run_episode(h12, HoldHome(h12), trajectory, EpisodeConfig(duration=1.5))
    assert record.success and record.min_clearance > 0.5


def test_pushed_over_robot_falls(h12):
    class Slump:
        def reset(self, observation):
            pass

        def act(self, observation):
            u = np.array(h12.u_home)
            u[[h12.joint_names.index(j) for j in ("left_knee_joint", "right_knee_joint")]] = 2.0
            return u

    record = run_episode(h12, Slump(), None, EpisodeConfig(duration=3.0))
    assert record.fell and not record.success and record.fell_time < 3.0


def test_deterministic(h12):
    trajectory = aimed_at(h12, "cps_left_elbow_link_03", np.array([0.5, 2.5, 1.5]))
    a = run_episode(h12, HoldHome(h12), trajectory)
    b = run_episode(h12, HoldHome(h12), trajectory)
    assert (a.hit_time, a.hit_link, a.min_clearance) == (b.hit_time, b.hit_link, b.min_clearance)
    np.testing.assert_array_equal(a.targets, b.targets)


def test_nan_targets_are_refused(h12):
    class Broken:
        def reset(self, observation):
            pass

        def act(self, observation):
            return np.full(21, np.nan)

    with pytest.raises(InvalidInputError, match="invalid targets"):
        run_episode(h12, Broken(), None, EpisodeConfig(duration=0.1))
    with pytest.raises(InvalidInputError, match="duration"):
        EpisodeConfig(duration=-1.0)


class _StepPlanner:
    """A planner double: plan n is the observation step it was made from; its targets are that number."""

    def __init__(self, period_steps: int) -> None:
        self.period = period_steps * 0.002
        self.made: list[int] = []

    def reset(self, observation):
        self.applied, self.next = -1.0, observation.time

    def replan_due(self, time):
        return time + 1e-12 >= self.next

    def plan(self, observation):
        self.next = max(self.next + self.period, observation.time + self.period) if self.made else observation.time + self.period
        self.made.append(round(observation.time / 0.002))
        return float(self.made[-1])

    def apply(self, plan):
        self.applied = plan

    def control(self, observation):
        return np.full(21, self.applied)

    def act(self, observation):
        if self.replan_due(observation.time):
            self.apply(self.plan(observation))
        return self.control(observation)


def test_realtime_applies_each_plan_its_latency_after_its_observation(h12):
    """A fixed latency of 20 steps with a 10-step replan period: plans start back to back (every 20
    steps) and each acts from 20 steps after its observation until the next one takes effect."""
    planner = _StepPlanner(period_steps=10)
    record = run_episode(h12, planner, None, EpisodeConfig(duration=0.2, realtime=True, latency=0.04))
    assert planner.made == [0, 20, 40, 60, 80]
    assert record.plan_delays == [20] * 5
    applied = record.targets[:, 0]
    expected = np.array([-1.0 if s < 20 else 20.0 * (s // 20 - 1) for s in range(100)])
    np.testing.assert_array_equal(applied, expected)
    # a latency below the period: each plan acts 3 steps after its observation, replans every 10 steps
    planner = _StepPlanner(period_steps=10)
    record = run_episode(h12, planner, None, EpisodeConfig(duration=0.1, realtime=True, latency=0.005))
    assert planner.made == [0, 10, 20, 30, 40] and record.plan_delays == [3] * 5
    expected = np.array([-1.0 if s < 3 else 10.0 * ((s - 3) // 10) for s in range(50)])
    np.testing.assert_array_equal(record.targets[:, 0], expected)
    # half a step rounds up to one: the plan of step 0 acts from step 1
    planner = _StepPlanner(period_steps=10)
    record = run_episode(h12, planner, None, EpisodeConfig(duration=0.04, realtime=True, latency=0.001))
    assert record.plan_delays == [1, 1] and record.targets[0, 0] == -1.0 and record.targets[1, 0] == 0.0


class _PreparingStepPlanner(_StepPlanner):
    """A :class:`_StepPlanner` that prepares each replan for the observation ``wait_steps`` steps
    after the step it prepares at (``prepared``: those steps)."""

    def __init__(self, period_steps: int, wait_steps: int) -> None:
        super().__init__(period_steps)
        self.wait, self.prepared, self.leads = wait_steps * 0.002, [], []

    def plan(self, observation):
        self.next += self.period  # AvoidMPC's schedule: one period after the last due time
        self.made.append(round(observation.time / 0.002))
        return float(self.made[-1])

    def prepare(self, observation, lead=None):
        self.prepared.append(round(observation.time / 0.002))
        self.leads.append(lead)
        return observation.time + self.wait


def test_realtime_preparing_planner_observes_when_its_preparation_asks(h12):
    """A preparation at step n asking for the observation 6 steps later, a fixed latency of 4
    steps and a 10-step period: the plan is made from step n + 6 and acts from n + 10; the next
    preparation starts at the step that plan takes effect (the planner was busy until then)."""
    planner = _PreparingStepPlanner(period_steps=10, wait_steps=6)
    assert isinstance(planner, PreparingPlanner) and not isinstance(_StepPlanner(10), PreparingPlanner)
    record = run_episode(h12, planner, None, EpisodeConfig(duration=0.1, realtime=True, latency=0.008))
    assert planner.prepared == [0, 10, 20, 30, 40] and planner.made == [6, 16, 26, 36, 46]
    assert planner.leads == [0.0] * 5  # a fixed latency charges the preparation nothing
    assert record.plan_delays == [4] * 5
    expected = np.array([-1.0 if s < 10 else 6.0 + 10.0 * ((s - 10) // 10) for s in range(50)])
    np.testing.assert_array_equal(record.targets[:, 0], expected)
    # the synchronous loop never prepares
    planner = _PreparingStepPlanner(period_steps=10, wait_steps=6)
    run_episode(h12, planner, None, EpisodeConfig(duration=0.04))
    assert planner.prepared == [] and planner.made == [0, 10]


def test_realtime_latency_zero_is_the_synchronous_episode(h12):
    from wbc_avoid.mpc import AvoidMPC

    trajectory = aimed_at(h12, "cps_torso_link_04", np.array([1.5, 0.0, 1.2]))
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3)
    sync = run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.2))
    rt = run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.2, realtime=True, latency=0.0))
    np.testing.assert_array_equal(rt.targets, sync.targets)
    assert (rt.success, rt.hit, rt.fell, rt.steps, rt.min_clearance) == (sync.success, sync.hit, sync.fell, sync.steps, sync.min_clearance)
    assert rt.plan_delays == [0] * 10 and sync.plan_delays == []
    # HoldHome is no Planner: the real-time mode runs it as the synchronous one
    assert np.array_equal(
        run_episode(h12, HoldHome(h12), trajectory, EpisodeConfig(duration=0.1, realtime=True)).targets,
        run_episode(h12, HoldHome(h12), trajectory, EpisodeConfig(duration=0.1)).targets,
    )


def test_realtime_avoid_mpc_plans_act_their_latency_late(h12):
    """AvoidMPC at a fixed 0.04 s latency: at every step the targets are those of the last plan
    whose observation is at least 20 steps old, read at that step's time (feed-forward only)."""
    from wbc_avoid.mpc import AvoidMPC

    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3)
    plans = []
    plan = mpc.plan

    def kept(observation):
        out = plan(observation)
        plans.append((round(observation.time / 0.002), out))
        return out

    mpc.plan = kept
    trajectory = aimed_at(h12, "cps_torso_link_04", np.array([1.5, 0.0, 1.2]))
    record = run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.2, realtime=True, latency=0.04))
    assert [s for s, _ in plans] == [0, 20, 40, 60, 80] and all(p is not None for _, p in plans)
    for (step, p), (following, _) in zip(plans, [*plans[1:], (100 + 20, None)], strict=True):
        for s in range(step + 20, min(following + 20, record.steps)):
            k = min(int(np.searchsorted(mpc.knot_times, s * 0.002 - p.time + 1e-9, side="right")) - 1, mpc.T - 1)
            np.testing.assert_array_equal(record.targets[s], np.clip(p.us[k], p.u_lb[k], p.u_ub[k]))
    assert not np.array_equal(record.targets[19], record.targets[20])  # the first replan switches at step 20


def test_episode_config_refuses_bad_timing():
    for kwargs, match in (
        ({"latency": 0.04}, "needs realtime=True"),
        ({"realtime": True, "latency": -0.01}, "latency"),
        ({"realtime": True, "latency": float("nan")}, "latency"),
        ({"realtime": True, "latency": True}, "latency"),
        ({"realtime": 1}, "realtime"),
        ({"duration": float("inf")}, "duration"),
        ({"duration": float("nan")}, "duration"),
        ({"duration": "3"}, "duration"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            EpisodeConfig(**kwargs)
