"""AvoidMPC in closed loop with MuJoCo: standing, wide misses, determinism, bad input, no NaN."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from conftest import TickingClock

from wbc_avoid import InvalidInputError
from wbc_avoid.evaluation import action_magnitude
from wbc_avoid.launcher import Trajectory, aimed_trajectory
from wbc_avoid.mpc import AvoidMPC, Plan, skin_reach
from wbc_avoid.sim import EpisodeConfig, Observation, run_episode


@pytest.fixture(scope="module")
def mpc(h12):
    # The paper's 1 s horizon: with 0.3 s the feed-forward-only MPC does not keep the robot standing.
    return AvoidMPC(h12, sensors="cps", sensing_range=0.25)


def torso_shot(robot, start, miss=(0.0, 0.0, 0.0)) -> Trajectory:
    """A 5 m/s ballistic shot from ``start`` [m] at the torso site (at home) shifted by ``miss`` [m]."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    target = data.oMf[robot.frame_id("cps_torso_link_04")].translation + np.asarray(miss, dtype=float)
    return aimed_trajectory(start, target, 5.0, target_site="cps_torso_link_04")


def miss_trajectory(robot) -> Trajectory:
    """An obstacle that passes 1.5 m to the side of the torso."""
    return torso_shot(robot, (2.5, 0.0, 1.3), miss=(0.0, 1.5, 0.0))


def test_stands_without_obstacle(h12, mpc):
    record = run_episode(h12, mpc, None, EpisodeConfig(duration=3.0))
    assert record.success, record
    stats = record.controller_stats
    assert stats["replans"] >= 140 and stats["failures"] == 0


def test_wide_miss_needs_no_avoidance(h12):
    # warmup_iter = max_iter: the replan where the obstacle first comes within reach iterates as
    # many times as every other, so the two runs below make the same solver calls
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, warmup_iter=2)
    missed = run_episode(h12, mpc, miss_trajectory(h12), EpisodeConfig(duration=1.0))
    assert missed.success and missed.min_clearance > 0.5
    magnitude = action_magnitude(missed.targets, h12.u_home)
    assert magnitude[10:].max() < 0.05
    # Out of sensing range the avoidance terms are zero: the targets match the no-obstacle run
    # (both iterate max_iter times at every replan; with standing_iter=1 the replans with the
    # obstacle within reach would iterate more than the no-obstacle run's, and the targets differ).
    quiet = run_episode(h12, mpc, None, EpisodeConfig(duration=1.0))
    np.testing.assert_allclose(missed.targets, quiet.targets, atol=1e-9)


def test_deterministic(h12, mpc):
    """Same trajectory twice: the same record. Targets agree to round-off (numpy's SIMD reductions
    depend on buffer alignment, so the last bits may differ between runs in one process)."""
    a = run_episode(h12, mpc, miss_trajectory(h12), EpisodeConfig(duration=0.3))
    b = run_episode(h12, mpc, miss_trajectory(h12), EpisodeConfig(duration=0.3))
    assert (a.success, a.hit, a.fell, a.steps) == (b.success, b.hit, b.fell, b.steps)
    assert a.min_clearance == pytest.approx(b.min_clearance, abs=1e-9)
    np.testing.assert_allclose(a.targets, b.targets, atol=1e-9)


def test_bad_input(h12):
    """The sensor set and range are AvoidMPC's own arguments; the settings' checks are MPCConfig's
    (tests/test_config.py), and reach AvoidMPC's keywords."""
    with pytest.raises(InvalidInputError, match="sonar"):
        AvoidMPC(h12, sensors="sonar")
    with pytest.raises(InvalidInputError, match="obstacle_model"):
        AvoidMPC(h12, horizon=0.045, obstacle_model="ballistic")
    for bad in (0.0, -0.25, float("nan"), float("inf"), True, "0.2"):
        with pytest.raises(InvalidInputError, match="sensing_range"):
            AvoidMPC(h12, horizon=0.045, sensing_range=bad)
    with pytest.raises(InvalidInputError, match="MPCConfig.transcription.horizon"):
        AvoidMPC(h12, horizon=0.0)
    with pytest.raises(InvalidInputError, match="MPCConfig: unknown option 'n_knot'"):
        AvoidMPC(h12, horizon=0.045, n_knot=3)


def test_observations_are_checked_against_the_robot(h12):
    mpc = AvoidMPC(h12, horizon=0.045)
    home = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    for call in (mpc.act, mpc.plan, mpc.control):  # before reset: refused, not the home targets
        with pytest.raises(InvalidInputError, match="reset"):
            call(home)
    zero = np.array(h12.q_home)
    zero[3:7] = 0.0
    long = np.array(h12.q_home)
    long[3:7] *= 1.01
    for q, v, message in (
        (zero, np.zeros(h12.nv), r"q\[3:7\] \(base quaternion.*norm 0\)"),
        (long, np.zeros(h12.nv), r"q\[3:7\] \(base quaternion.*norm 1.01\)"),
        (np.array(h12.q_home)[:-1], np.zeros(h12.nv), r"shapes \(28,\) and \(27,\), got \(27,\)"),
        (np.array(h12.q_home), np.zeros(h12.nv + 1), r"got \(28,\) and \(28,\)"),
    ):
        bad = Observation(0.0, q, v, home.obstacle_position, home.obstacle_velocity)
        with pytest.raises(InvalidInputError, match=message):
            mpc.reset(bad)
        mpc.reset(home)
        for call in (mpc.act, mpc.plan, mpc.control):
            with pytest.raises(InvalidInputError, match=message):
                call(bad)
    for bad_time in (float("nan"), float("inf"), "0.1"):
        with pytest.raises(InvalidInputError, match="replan_due: time"):
            mpc.replan_due(bad_time)
    # a refused reset leaves the controller unready
    with pytest.raises(InvalidInputError):
        mpc.reset(Observation(0.0, zero, np.zeros(h12.nv), home.obstacle_position, home.obstacle_velocity))
    with pytest.raises(InvalidInputError, match="reset"):
        mpc.act(home)


def test_pd_theta_reaches_every_knot(h12):
    mpc = AvoidMPC(h12, horizon=0.045, pd_theta=0.5)
    assert mpc.pd_theta == 0.5
    assert all(m.pd_theta == 0.5 and m.implicit_dt == 0.5 * m.dt for m in [*mpc.running, mpc.terminal])


def test_never_emits_nan(h12, mpc):
    """A state the solver cannot handle: the controller holds a finite plan and counts the failure."""
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(obs)
    u = mpc.act(obs)
    assert np.all(np.isfinite(u))
    bad = Observation(0.02, np.array(h12.q_home), np.full(h12.nv, 1e6), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    u = mpc.act(bad)
    assert np.all(np.isfinite(u))


def test_skin_reach_bounds_random_configurations(h12):
    """The reach bound holds at random configurations (every skin site within it of the base origin)."""
    reach = skin_reach(h12)
    rng = np.random.default_rng(7)
    data = h12.model.createData()
    frames = [int(f) for f in list(h12.cps_frame_ids) + list(h12.tof_frame_ids)]
    worst = 0.0
    for _ in range(50):
        q = pin.randomConfiguration(h12.model)
        q[:3] = rng.normal(size=3)
        pin.framesForwardKinematics(h12.model, data, q)
        worst = max(worst, max(np.linalg.norm(data.oMf[f].translation - q[:3]) for f in frames))
    assert worst <= reach
    assert reach < 1.5  # a tight bound: the H12's arm reach from the pelvis is about 1 m


def test_warm_start_resamples_the_plan(h12):
    mpc = AvoidMPC(h12, horizon=0.15, n_knots=None, dt=0.015)
    rng = np.random.default_rng(3)
    T = mpc.T
    xs = np.tile(np.r_[h12.q_home, np.zeros(h12.nv)], (T + 1, 1))
    xs[:, mpc.robot.nq :] = rng.normal(size=(T + 1, h12.nv))
    us = rng.normal(size=(T, h12.nu))
    mpc._plan = Plan(0.0, xs, us, np.zeros((T, h12.nu, 2 * h12.nv)), us, us)
    x0, u0 = mpc._warm_start(0.0)
    np.testing.assert_allclose(x0, xs, atol=1e-12)
    np.testing.assert_allclose(u0, us)
    x1, u1 = mpc._warm_start(2 * 0.015)  # two knots later: the shift, the tail held
    np.testing.assert_allclose(u1[:-2], us[2:])
    np.testing.assert_allclose(u1[-2:], np.tile(us[-1], (2, 1)))
    np.testing.assert_allclose(x1[:-2], xs[2:], atol=1e-12)
    xh, _ = mpc._warm_start(0.5 * 0.015)  # half a knot: the midpoint of the velocities
    np.testing.assert_allclose(xh[0, h12.nq :], 0.5 * (xs[0, h12.nq :] + xs[1, h12.nq :]))


def test_avoidance_selection_is_exact(h12):
    """Switching the avoidance terms off where the obstacle cannot be in range changes no cost or derivative."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([1.8, 0.1, 1.2]), np.array([-5.0, 0.0, 1.0]))
    mpc.reset(obs)
    mpc.act(obs)  # plans: the selection is made for this obstacle
    p = mpc.problem
    on = [c.terms[names[0]].active for c, names in zip(mpc._costs, mpc._avoid_names, strict=True)]
    assert 0 < sum(on) < len(on)  # some knots near, some far
    p.calc()
    p.calc_diff()
    costs, L = p.costs.copy(), p.L.copy()
    for c, names in zip(mpc._costs, mpc._avoid_names, strict=True):
        for name in names:
            c.set_active(name, True)
    p.invalidate()
    p.calc()
    p.calc_diff()
    np.testing.assert_allclose(p.costs, costs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p.L, L, rtol=0, atol=1e-9)


def test_adaptive_line_search_starts_at_twice_the_last_step(h12):
    mpc = AvoidMPC(h12, horizon=0.3, n_knots=None, adaptive_line_search=True, warmup_iter=2)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(obs)
    assert mpc.solver.alphas[0] == 1.0  # the standing plan of reset: the full schedule
    for k in range(2):
        last = mpc._last_step
        assert 0.0 < last <= 1.0
        obs.time = k * mpc.replan_period
        mpc.act(obs)
        assert mpc.solver.alphas[0] == pytest.approx(min(1.0, 2.0 * last))
        assert all(a <= mpc.solver.alphas[0] for a in mpc.solver.alphas)
    mpc.reset(obs)
    assert mpc.solver.alphas[0] == 1.0


def test_capture_point_option_selects_knots(h12):
    """capture_weight adds the capture_point term at the knots starting at or after capture_after."""
    mpc = AvoidMPC(h12, horizon=0.09, capture_weight=20.0, capture_after=0.045)
    has = ["capture_point" in m.costs for m in mpc.running] + ["capture_point" in mpc.terminal.costs]
    assert has == [False, False, False, True, True, True, True]
    assert mpc.running[-1].costs.terms["capture_point"].weight == 20.0  # uniform grid: no dt scaling
    assert mpc.terminal.costs.terms["capture_point"].weight == 20.0
    assert not any("capture_point" in m.costs for m in AvoidMPC(h12, horizon=0.045).running)
    # capture_after = horizon: the terminal knot only, also where the knots end short of the horizon
    # (6 knots of 15 ms end at 0.09 s of a 0.1 s horizon, as 66 end at 0.99 s of 1 s)
    end = AvoidMPC(h12, horizon=0.1, capture_weight=20.0, capture_after=0.1)
    assert end.knot_times[-1] < 0.1
    assert ["capture_point" in m.costs for m in end.running] == [False] * 6
    assert "capture_point" in end.terminal.costs


def test_weight_overrides(h12):
    """weight_overrides sets any knot term's weight (running and terminal); names of no term raise."""
    mpc = AvoidMPC(
        h12, sensors="cps_unnormalized", sensing_range=0.2, horizon=0.045, weight_overrides={"cps_proximity": 2.0, "height": 0.0}
    )
    for costs in [m.costs for m in mpc.running] + [mpc.terminal.costs]:
        assert costs.terms["cps_proximity"].weight == 2.0 and costs.terms["height"].weight == 0.0
        assert costs.terms["cps_com_offset"].weight == 100.0  # untouched: Table V
    with pytest.raises(InvalidInputError, match="unknown cost terms"):
        AvoidMPC(h12, horizon=0.045, weight_overrides={"tof_proximity": 1.0})  # not in the cps set


@pytest.mark.parametrize("mode", ["contain", "clip"])
def test_effort_bounds_hold_the_warm_start(h12, mode):
    """'contain': updating the effort bounds never clips the shifted plan (no new dynamic gaps)."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, effort_bounds=mode)
    outside = []
    solve = mpc.solver.solve

    def checked(*args, **kwargs):
        p = mpc.problem
        if mpc._plan is not None:
            outside.append(int(np.count_nonzero((p.us < p.u_lb) | (p.us > p.u_ub))))
        return solve(*args, **kwargs)

    mpc.solver.solve = checked
    run_episode(h12, mpc, torso_shot(h12, (2.5, 0.0, 1.2)), EpisodeConfig(duration=0.3))
    assert len(outside) >= 10
    if mode == "contain":
        assert sum(outside) == 0
    else:
        assert sum(outside) > 0  # the dodge leaves the bounds of the next warm start: what 'contain' avoids


def test_effort_bounds_none_keeps_the_joint_ranges(h12):
    """'none': every replan's box is the joint ranges, whatever the warm start (the effort limits are
    then the effort_limit term's business)."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, effort_bounds="none", effort_limit_weight=100.0)
    boxes = []
    solve = mpc.solver.solve

    def checked(*args, **kwargs):
        boxes.append((mpc.problem.u_lb.copy(), mpc.problem.u_ub.copy()))
        return solve(*args, **kwargs)

    mpc.solver.solve = checked
    run_episode(h12, mpc, torso_shot(h12, (2.5, 0.0, 1.2)), EpisodeConfig(duration=0.1))
    assert len(boxes) >= 5
    lb, ub = np.array(h12.model.lowerPositionLimit[7:]), np.array(h12.model.upperPositionLimit[7:])
    for lo, hi in boxes:
        np.testing.assert_array_equal(lo, np.broadcast_to(mpc._joint_lb, lo.shape))
        np.testing.assert_array_equal(hi, np.broadcast_to(mpc._joint_ub, hi.shape))
    assert np.all(mpc._joint_lb >= lb - 1e-12) and np.all(mpc._joint_ub <= ub + 1e-12)
    assert "effort_limit" in mpc.running[0].costs
    boxed = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.045, effort_bounds="contain")
    boxed.reset(Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3)))
    boxed._effort_bounds()
    assert np.any(boxed.problem.u_ub < boxed._joint_ub)  # the effort box is tighter: the effort limits


@pytest.mark.parametrize("sensors", ["cps", "tof", "cps+tof", "cps_unnormalized"])
def test_effort_bounds_default_per_sensor_set(h12, sensors):
    """The default box: joint ranges plus the effort-limit penalty for the normalised sets, the
    warm-start effort box without the penalty for the unnormalized form; explicit values win."""
    mpc = AvoidMPC(h12, sensors=sensors, horizon=0.045)
    unnormalized = sensors == "cps_unnormalized"
    assert mpc.effort_bounds == ("contain" if unnormalized else "none")
    assert ("effort_limit" in mpc.running[0].costs) is not unnormalized
    if not unnormalized:
        assert mpc.running[0].costs.terms["effort_limit"].weight == 100.0
    off = AvoidMPC(h12, sensors=sensors, horizon=0.045, effort_bounds="none", effort_limit_weight=0.0)
    assert off.effort_bounds == "none" and "effort_limit" not in off.running[0].costs
    boxed = AvoidMPC(h12, sensors=sensors, horizon=0.045, effort_bounds="contain")
    assert boxed.effort_bounds == "contain" and "effort_limit" not in boxed.running[0].costs


def test_the_obstacle_is_a_knot_parameter_of_the_problem(h12):
    """The MPC's problem declares one knot parameter, the obstacle centre; row k of its values
    reaches every obstacle feature of knot k (the terminal knot's row T included) and the knots'
    cost values follow it."""
    from wbc_avoid.costs import OBSTACLE
    from wbc_avoid.costs.skin_features import ObstacleFeature

    mpc = AvoidMPC(h12, sensors="cps+tof", horizon=0.09)
    p = mpc.problem
    assert p.knot_parameters == {OBSTACLE: 3}
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    p.set_x0(x)
    p.set_trajectory(np.tile(x, (p.T + 1, 1)), np.tile(h12.u_home, (p.T, 1)))
    site = h12.model.frames[int(h12.cps_frame_ids[0])]
    rows = np.tile(x[:3] + [0.0, 0.0, 1e3], (p.T + 1, 1))
    p.calc()
    far = np.array([d.costs.values["cps_proximity"] for d in p.running_datas])
    pin_data = h12.model.createData()
    pin.framesForwardKinematics(h12.model, pin_data, h12.q_home)
    near = pin_data.oMf[int(h12.cps_frame_ids[0])].translation + [0.2, 0.0, 0.0]  # 5 cm off the first CPS site's surface
    rows[1] = near
    p.set_knot_parameter(OBSTACLE, rows)
    for k, model in enumerate((*p.running_models, p.terminal_model)):
        features = [f for t in model.costs for f in getattr(t.residual, "features", ()) if isinstance(f, ObstacleFeature)]
        assert features, k
        for f in features:
            np.testing.assert_array_equal(f.p_obs, rows[k], err_msg=f"knot {k} ({site.name})")
    p.calc()
    values = np.array([d.costs.values["cps_proximity"] for d in p.running_datas])
    assert np.all(far == 0.0) and values[1] > 0.0 and np.all(np.delete(values, 1) == 0.0)


def test_clearance_oracle_term(h12):
    """The optional clearance term sits with the avoidance terms, sees the predicted obstacle of its own
    knot, and costs where the predicted sphere comes within the margin of the body (not before)."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, clearance_weight=10.0, clearance_margin=0.05)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([0.8, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0]))
    mpc.reset(obs)
    mpc.act(obs)
    predicted = mpc.obstacle_model.predict(obs, mpc.knot_times)
    for terms, p_obs in zip(mpc.avoidance, predicted, strict=True):
        (term,) = [t for t in terms if t.name == "clearance"]
        np.testing.assert_array_equal(term.residual.obstacle, p_obs)
    assert all("clearance" in names for names in mpc._avoid_names)
    p = mpc.problem
    p.calc()
    values = np.array([d.costs.values["clearance"] for d in p.running_datas])
    assert values[0] < 1e-6  # the sphere starts ~0.5 m clear of the torso
    assert values.max() > 0.1  # and passes through it within the horizon
    default = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.045)
    assert "clearance" not in default.running[0].costs


def test_dodge_seeds_keep_the_lowest_cost_start(h12):
    """At the replan where an obstacle first comes within reach the plan is the cheapest of the warm
    start and each seed (the docstring's example: seed-0 trajectory 13, where the start from home keeps
    a torso collision and the crouch seed dodges); later replans with the obstacle in reach do not
    restart, and a new obstacle after replans without one does."""
    from conftest import BENCHMARKS

    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.sensors.clearance import ClearanceModel

    trajectory = load_trajectories(BENCHMARKS / "trajectories.json", h12)[13]
    p_obs, v_obs = trajectory.state_at(0.0)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), p_obs, v_obs)
    seeded = AvoidMPC(h12, sensors="cps", sensing_range=0.15, dodge_seeds=["crouch"], dodge_iter=30)
    plain = AvoidMPC(h12, sensors="cps", sensing_range=0.15, warmup_iter=30)  # the warm start alone, as many iterations
    model = ClearanceModel(h12, obstacle_radius=0.15)
    cleared = []
    for mpc in (seeded, plain):
        mpc.reset(obs)
        mpc.act(obs)
        predicted = mpc.obstacle_model.predict(obs, mpc.knot_times)
        cleared.append(model.along(model.create_data(), h12.model.createData(), mpc.problem.xs, predicted)[0])
    assert seeded.stats()["dodge_starts"] == {"crouch": 1}
    assert seeded.stats_.costs[0] < 0.6 * plain.stats_.costs[0]  # 1095 against 2649 (docstring)
    # the crouch plan dodges by more than the warm start's (which collided when the first plan started
    # cold from home targets; from reset's standing plan it clears by about 1 cm)
    assert cleared[0] > 0.05 and cleared[1] < cleared[0] - 0.05
    assert seeded.stats_.iterations >= 2 * 20  # both starts were solved (and counted)
    x1 = seeded.problem.xs[1]
    later = Observation(seeded.replan_period, x1[: h12.nq].copy(), x1[h12.nq :].copy(), *trajectory.state_at(seeded.replan_period))
    seeded.act(later)
    assert seeded.stats()["dodge_starts"] == {"crouch": 1}
    far = Observation(2 * seeded.replan_period, later.q, later.v, np.array([0.0, 50.0, 1.0]), np.zeros(3))
    seeded.act(far)  # the obstacle gone: no avoidance term on
    near = Observation(3 * seeded.replan_period, later.q, later.v, p_obs, v_obs)
    seeded.act(near)  # a new obstacle: the starts again
    assert sum(seeded.stats()["dodge_starts"].values()) == 2


def test_dodge_score_clearance_keeps_the_cheapest_plan_that_clears_the_whole_body(h12, monkeypatch):
    """With ``dodge_score="clearance"`` every start's plan is checked with coal against the predicted
    obstacle (its clearance recorded, in start order); the kept plan is the cheapest that predicts no
    collision, else the one with the largest clearance, whatever the costs say."""
    from wbc_avoid.sensors.clearance import ClearanceModel

    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([0.9, 0.05, 1.1]), np.array([-5.0, 0.0, 0.0]))
    seeds = ["crouch", "twist_left", "twist_right"]
    options = dict(sensors="cps", sensing_range=0.25, horizon=0.3, dodge_seeds=seeds, dodge_iter=2)
    seen = []
    along = ClearanceModel.along

    def spy(self, data, pin_data, xs, obstacle):
        out = along(self, data, pin_data, xs, obstacle)
        seen.append((out[0], xs.copy(), obstacle.copy()))
        return out

    monkeypatch.setattr(ClearanceModel, "along", spy)
    mpc = AvoidMPC(h12, **options, dodge_score="clearance")
    mpc.reset(obs)
    costs = []
    solve = mpc.solver.solve
    mpc.solver.solve = lambda *a, **k: costs.append((s := solve(*a, **k)).cost) or s
    mpc.act(obs)
    assert len(seen) == len(costs) == 4 and mpc.stats()["dodge_clearances_m"] == [round(c, 5) for c, _, _ in seen]
    predicted = mpc.obstacle_model.predict(obs, mpc.knot_times)
    fresh = ClearanceModel(h12, obstacle_radius=mpc.config_radius)
    for c, xs, centres in seen:  # each on its own plan's states, against the obstacle predicted at the knots
        np.testing.assert_array_equal(centres, predicted)
        assert along(fresh, fresh.create_data(), h12.model.createData(), xs, centres)[0] == c
    names = ["warm start", *seeds]
    clear = [i for i, (c, _, _) in enumerate(seen) if c >= 0.0]
    best = min(clear, key=lambda i: costs[i]) if clear else max(range(4), key=lambda i: seen[i][0])
    assert mpc.stats()["dodge_starts"] == {names[best]: 1}
    np.testing.assert_array_equal(mpc.problem.xs, seen[best][1])

    # the rule itself, on made-up clearances: the cheapest start collides, a dearer one clears
    for fake, expect in (([-0.05, 0.02, 0.03, -0.01], "clears"), ([-0.05, -0.2, -0.01, -0.3], "largest")):
        mpc = AvoidMPC(h12, **options, dodge_score="clearance")
        mpc.reset(obs)
        costs.clear()
        solve = mpc.solver.solve
        mpc.solver.solve = lambda *a, solve=solve, **k: costs.append((s := solve(*a, **k)).cost) or s
        values = iter(fake)
        monkeypatch.setattr(ClearanceModel, "along", lambda self, *a, values=values: (next(values), 0, "torso_box"))
        mpc.act(obs)
        clear = [i for i, c in enumerate(fake) if c >= 0.0]
        best = min(clear, key=lambda i: costs[i]) if expect == "clears" else int(np.argmax(fake))
        assert mpc.stats()["dodge_starts"] == {names[best]: 1}, (fake, costs)
    by_cost = AvoidMPC(h12, **options)
    by_cost.reset(obs)
    costs.clear()
    solve = by_cost.solver.solve
    by_cost.solver.solve = lambda *a, **k: costs.append((s := solve(*a, **k)).cost) or s
    by_cost.act(obs)
    assert by_cost.stats()["dodge_starts"] == {names[int(np.argmin(costs))]: 1} and by_cost.stats()["dodge_clearances_m"] == []


def test_dodge_candidate_selection_is_deterministic(h12):
    """Three controllers built alike, on the same observation, keep the same start (seeds and a step
    mode) with the same clearances and schedule and return the same plan, bit for bit (issue 23: the
    selection is deterministic)."""
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([0.9, -0.05, 1.3]), np.array([-5.0, 0.1, 0.0]))
    runs = []
    for _ in range(3):
        seeds = dict(dodge_seeds=["crouch", "twist_left"], dodge_steps=["step_right"], dodge_iter=2, dodge_score="clearance")
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, **seeds)
        mpc.reset(obs)
        targets = mpc.act(obs)
        stats = mpc.stats()
        runs.append((targets, mpc.problem.xs.copy(), stats["dodge_starts"], stats["dodge_clearances_m"], mpc.schedule))
    t0, xs0, kept0, c0, schedule0 = runs[0]
    assert sum(kept0.values()) == 1 and len(c0) == 4  # the warm start, two seeds and a step
    assert len(schedule0.steps) == ("step_right" in kept0)  # a kept step stays in the schedule
    for t1, xs1, kept1, c1, schedule1 in runs[1:]:
        assert kept1 == kept0 and c1 == c0 and schedule1 == schedule0
        np.testing.assert_array_equal(t1, t0)
        np.testing.assert_array_equal(xs1, xs0)


def test_failed_dodge_replan_is_retried(h12):
    """A solver failure at the obstacle's first replan keeps the last plan and the next replan starts the seeds again."""
    from wbc_avoid.errors import SolverError

    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, dodge_seeds=[{"torso_joint": 0.3}], dodge_iter=2)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([0.8, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0]))
    mpc.reset(obs)
    solve = mpc.solver.solve
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        raise SolverError("injected")

    mpc.solver.solve = failing
    standing = mpc._applied
    targets = mpc.act(obs)
    assert mpc.stats()["failures"] == 1 and mpc.stats()["dodge_starts"] == {} and len(calls) == 2  # both starts tried
    assert mpc._applied is standing  # the standing plan of reset still acts
    np.testing.assert_array_equal(targets, standing.us[0])
    mpc.solver.solve = solve
    obs.time = mpc.replan_period
    mpc.act(obs)
    assert sum(mpc.stats()["dodge_starts"].values()) == 1


def test_standing_iter_only_where_no_avoidance_term_is_on(h12):
    """``standing_iter`` iterations at the replans without an avoidance term on, ``max_iter`` at the others."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, standing_iter=1)
    assert mpc.standing_iter == 1 and AvoidMPC(h12, horizon=0.045).standing_iter == 2  # default: max_iter
    solve = mpc.solver.solve
    calls = []

    def counted(*args, **kwargs):
        calls.append((kwargs["max_iter"], mpc._avoid_was_on))  # the replan's gating, decided before the solve
        return solve(*args, **kwargs)

    mpc.solver.solve = counted
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(obs)
    for k in range(3):  # a still obstacle 5 m away: out of reach
        obs.time = k * mpc.replan_period
        mpc.act(obs)
    obs.obstacle_position, obs.obstacle_velocity = np.array([1.0, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0])  # now a torso shot
    for k in range(3, 5):
        obs.time = k * mpc.replan_period
        mpc.act(obs)
    # reset's standing plan (warmup_iter), the replans, warmup_iter again where the obstacle first comes within reach
    assert calls == [(3, False), (1, False), (1, False), (1, False), (3, True), (2, True)]


def test_standing_tol_keeps_max_iter_until_the_last_replan_converged(h12):
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    counts = {}
    for tol in (0.0, 1e12):
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, standing_iter=1, standing_tol=tol)
        solve, calls = mpc.solver.solve, []

        def counted(*args, solve=solve, calls=calls, **kwargs):
            calls.append(kwargs["max_iter"])
            return solve(*args, **kwargs)

        mpc.solver.solve = counted
        obs.time = 0.0
        mpc.reset(obs)
        for k in range(3):  # out of reach at every replan
            obs.time = k * mpc.replan_period
            mpc.act(obs)
        assert mpc._last_stop > 0.0  # FDDP's criterion after two iterations from home is not exactly 0
        counts[tol] = calls
    assert counts == {0.0: [3, 2, 2, 2], 1e12: [3, 1, 1, 1]}  # reset's standing plan, then three replans


def test_dodge_seed_bad_input(h12):
    """Seeds are checked against the robot (their form is MPCConfig's: tests/test_config.py)."""
    for bad, match in (
        (["jump"], "unknown dodge seed"),
        ([{"left_knee": 0.5}], "unknown actuated joint"),
        ([{"left_knee_joint": 5.0}], "joint range of \\['left_knee_joint'\\]"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            AvoidMPC(h12, horizon=0.045, dodge_seeds=bad)
    assert AvoidMPC(h12, horizon=0.045, dodge_seeds=[{"torso_joint": 0.3}]).dodge_seeds["seed 0"][12] == 0.3


def _counted_solves(mpc, calls):
    """Record the iteration count of every solve of ``mpc``."""
    solve = mpc.solver.solve

    def counted(*args, **kwargs):
        calls.append(kwargs["max_iter"])
        return solve(*args, **kwargs)

    mpc.solver.solve = counted


def test_standing_weights_switch_with_the_standing_replans(h12):
    """standing_weights holds at the replans without an avoidance term on; the usual weights at the others."""
    mpc = AvoidMPC(
        h12, sensors="cps", sensing_range=0.25, horizon=0.09, warmup_iter=1, capture_after=0.045,
        standing_weights={"capture_point": 1e4, "height": 50.0},
    )  # fmt: skip
    costs = [m.costs for m in mpc.running] + [mpc.terminal.costs]
    assert ["capture_point" in c for c in costs] == [False, False, False, True, True, True, True]
    usual = costs[0].terms["height"].weight
    assert usual != 50.0

    def weights():
        cap = [(c.terms["capture_point"].weight, c.terms["capture_point"].active) for c in costs if "capture_point" in c]
        return cap, {c.terms["height"].weight for c in costs}

    assert weights() == ([(0.0, False)] * 4, {usual})  # built for the standing replans alone: off until one
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(obs)
    mpc.act(obs)  # out of reach: standing
    assert weights() == ([(1e4, True)] * 4, {50.0})
    obs.time = mpc.replan_period
    obs.obstacle_position, obs.obstacle_velocity = np.array([1.0, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0])  # a torso shot
    mpc.act(obs)
    assert weights() == ([(0.0, False)] * 4, {usual})
    obs.time = 2 * mpc.replan_period
    obs.obstacle_position, obs.obstacle_velocity = np.array([5.0, 0.0, 1.0]), np.zeros(3)
    mpc.act(obs)
    assert weights() == ([(1e4, True)] * 4, {50.0})
    obs.time = 3 * mpc.replan_period
    obs.obstacle_position, obs.obstacle_velocity = np.array([1.0, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0])
    mpc.act(obs)
    assert weights() == ([(0.0, False)] * 4, {usual})
    mpc.reset(obs)  # a new episode's standing plan: the standing weights
    assert weights() == ([(1e4, True)] * 4, {50.0})
    # the standing weights count in the cost: one trajectory evaluated in either mode
    moving = mpc.problem.xs.copy()
    moving[:, h12.nq] = 1.0  # the base moving forward at 1 m/s at every knot: the capture point past the toes
    mpc._set_standing_mode(True)
    standing = mpc.problem.calc(moving, mpc.problem.us)
    mpc._set_standing_mode(False)
    assert standing - mpc.problem.calc(moving, mpc.problem.us) > 1.0
    for bad, match in (
        ({"cps_proximity": 1.0}, "not standing-time cost terms"),
        ({"jump": 1.0}, "not standing-time cost terms"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            AvoidMPC(h12, horizon=0.045, standing_weights=bad)


def test_standing_after_pass_counts_a_receding_obstacle_as_standing(h12):
    """standing_after="pass": a replan with the obstacle in reach but moving away counts as standing."""
    behind = (np.array([-0.5, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0]))  # past the robot, within reach, receding
    coming = (np.array([1.0, 0.0, 1.2]), np.array([-5.0, 0.0, 0.0]))
    counts = {}
    for after in ("reach", "pass"):
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, standing_iter=1, standing_after=after)
        calls = []
        _counted_solves(mpc, calls)
        obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), *coming)
        mpc.reset(obs)
        for k, (p, v) in enumerate((coming, coming, behind, behind)):
            obs.time, obs.obstacle_position, obs.obstacle_velocity = k * mpc.replan_period, p, v
            mpc.act(obs)
            assert mpc._avoid_was_on  # in reach at every replan
        counts[after] = calls
    # reset's standing plan, then four replans (the first sees the obstacle: warmup_iter)
    assert counts == {"reach": [3, 3, 2, 2, 2], "pass": [3, 3, 2, 1, 1]}


def test_standing_weights_default_per_sensor_set(h12):
    """None: a capture term for cps_unnormalized that counts only at the standing replans, none for cps."""
    kwargs = {"sensing_range": 0.15, "horizon": 0.09, "capture_after": 0.045, "warmup_iter": 1}
    unnormalized = AvoidMPC(h12, sensors="cps_unnormalized", **kwargs)
    assert unnormalized.standing_weights == {"capture_point": 1e4} and unnormalized.standing_after == "pass"
    costs = [m.costs for m in unnormalized.running] + [unnormalized.terminal.costs]

    def capture():
        return [(c.terms["capture_point"].weight, c.terms["capture_point"].active) for c in costs if "capture_point" in c]

    assert capture() == [(0.0, False)] * 4  # built, and off until a standing replan
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    unnormalized.reset(obs)
    unnormalized.act(obs)  # out of reach: standing
    assert capture() == [(1e4, True)] * 4
    for standing_weights in (None, {}):  # cps by default, and cps_unnormalized with {}: no capture term at all
        sensors = "cps" if standing_weights is None else "cps_unnormalized"
        mpc = AvoidMPC(h12, sensors=sensors, standing_weights=standing_weights, **kwargs)
        assert mpc.standing_weights == {}
        assert not any("capture_point" in m.costs for m in mpc.running) and "capture_point" not in mpc.terminal.costs


def test_smooth_targets_interpolate_between_knot_midpoints_and_blend_in_a_new_plan(h12):
    mpc = AvoidMPC(h12, horizon=0.15, targets="smooth")
    rng = np.random.default_rng(5)
    T, x = mpc.T, np.r_[h12.q_home, np.zeros(h12.nv)]
    wide = np.full((T, h12.nu), 10.0)

    def plan(t0):
        return Plan(t0, np.tile(x, (T + 1, 1)), rng.normal(size=(T, h12.nu)), np.zeros((T, h12.nu, 2 * h12.nv)), -wide, wide)

    first = plan(0.0)
    mpc.apply(first)  # no plan before it: nothing to blend from
    dt = mpc.knot_dts[0]
    for k in range(T):
        np.testing.assert_allclose(mpc._control((k + 0.5) * dt, x), first.us[k], atol=1e-12)  # knot midpoints
    np.testing.assert_allclose(mpc._control(0.0, x), first.us[0])  # before the first midpoint: held
    np.testing.assert_allclose(mpc._control(1.25 * dt, x), 0.25 * first.us[0] + 0.75 * first.us[1], atol=1e-12)
    np.testing.assert_allclose(mpc._control(T * dt, x), first.us[-1])  # past the last midpoint: held
    # a new plan at 0.05 s, first acting at 0.052 s: blended in from the first over one knot
    second = plan(0.05)
    mpc.apply(second)
    t_a = 0.052
    np.testing.assert_allclose(mpc._control(t_a, x), mpc._plan_targets(first, t_a, x), atol=1e-12)
    half = mpc._control(t_a + 0.5 * dt, x)
    expected = 0.5 * (mpc._plan_targets(first, t_a + 0.5 * dt, x) + mpc._plan_targets(second, t_a + 0.5 * dt, x))
    np.testing.assert_allclose(half, expected, atol=1e-12)
    np.testing.assert_allclose(mpc._control(t_a + dt, x), mpc._plan_targets(second, t_a + dt, x), atol=1e-12)
    # "hold" keeps each knot's target over its knot
    hold = AvoidMPC(h12, horizon=0.15)
    hold.apply(first)
    np.testing.assert_array_equal(hold._control(1.25 * dt, x), first.us[1])


def test_smooth_targets_do_not_jump_in_closed_loop(h12):
    """A torso shot, CPS 0.25 m: the largest per-step target change with "smooth" is a fraction of "hold"'s."""
    trajectory = torso_shot(h12, (2.0, 0.0, 1.3))
    largest = {}
    for targets in ("hold", "smooth"):
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, targets=targets)
        record = run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.3))
        largest[targets] = action_magnitude(record.targets, record.targets[0])[1:].max()
    assert largest["smooth"] < 0.4 * largest["hold"], largest


def test_lookahead_plans_from_the_state_predicted_at_their_arrival(h12):
    """A fixed 0.04 s latency with ``lookahead=0.04``: each plan starts (its time, its knot 0) when it
    arrives, 20 steps after its observation, and its first state is the prediction of the state
    observed then: closer to it than the observation the plan was made from (torso shot, CPS 0.25 m)."""
    trajectory = torso_shot(h12, (1.5, 0.0, 1.2))
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, lookahead=0.04)
    plans, seen = [], {}
    plan, control = mpc.plan, mpc.control

    def kept(observation):
        out = plan(observation)
        plans.append((round(observation.time / 0.002), observation, out))
        return out

    def observed(observation):
        seen[round(observation.time / 0.002)] = observation
        return control(observation)

    mpc.plan, mpc.control = kept, observed
    record = run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.3, realtime=True, latency=0.04))
    assert [s for s, _, _ in plans] == [0, 20, 40, 60, 80, 100, 120]
    checked = 0
    for step, observation, p in plans:
        if step + 20 >= record.steps:
            continue
        assert p is not None and p.time == pytest.approx(observation.time + 0.04, abs=1e-12)
        np.testing.assert_array_equal(record.targets[step + 20], np.clip(p.us[0], p.u_lb[0], p.u_ub[0]))
        arrival = seen[step + 20]
        x_arrival = np.r_[arrival.q, arrival.v]
        predicted = np.linalg.norm(mpc.state.diff(p.xs[0], x_arrival))
        unpredicted = np.linalg.norm(mpc.state.diff(np.r_[observation.q, observation.v], x_arrival))
        assert predicted < 0.6 * unpredicted, (step, predicted, unpredicted)
        checked += 1
    assert checked == 6


def test_a_plan_acting_before_its_start_gives_its_first_knot(h12):
    """A plan made with a lookahead acts, in a synchronous loop, from before its start: knot 0's
    targets there (not the last knot's)."""
    mpc = AvoidMPC(h12, horizon=0.15)
    T, x = mpc.T, np.r_[h12.q_home, np.zeros(h12.nv)]
    wide = np.full((T, h12.nu), 10.0)
    us = np.random.default_rng(6).normal(size=(T, h12.nu))
    plan = Plan(0.1, np.tile(x, (T + 1, 1)), us, np.zeros((T, h12.nu, 2 * h12.nv)), -wide, wide)
    np.testing.assert_array_equal(mpc._plan_targets(plan, 0.06, x), us[0])


def test_the_prediction_follows_the_smooth_blend(h12):
    """With ``targets="smooth"`` the state prediction over the lookahead uses the blended targets
    the controller gives (from the replaced plan to the new one), not the new plan's alone."""
    mpc = AvoidMPC(h12, horizon=0.15, targets="smooth", lookahead=0.02)
    T, x = mpc.T, np.r_[h12.q_home, np.zeros(h12.nv)]
    wide = np.full((T, h12.nu), 10.0)

    def plan(t0, offset):
        return Plan(t0, np.tile(x, (T + 1, 1)), np.tile(h12.u_home + offset, (T, 1)), np.zeros((T, h12.nu, 2 * h12.nv)), -wide, wide)

    mpc.apply(plan(0.0, 0.0))
    mpc._control(0.0, x)
    mpc.apply(plan(0.05, 0.3))
    mpc._control(0.05, x)  # the new plan's first tick: the blend starts
    blended = mpc._predict(0.05, x, 0.02)
    mpc._previous = None  # the new plan alone
    alone = mpc._predict(0.05, x, 0.02)
    assert np.linalg.norm(mpc.state.diff(alone, blended)) > 1e-3


def test_lookahead_zero_is_no_lookahead(h12):
    trajectory = torso_shot(h12, (1.5, 0.0, 1.2))
    records = [
        run_episode(h12, AvoidMPC(h12, horizon=0.3, warmup_iter=3, lookahead=la), trajectory, EpisodeConfig(duration=0.1))
        for la in (None, 0.0)
    ]
    np.testing.assert_array_equal(records[0].targets, records[1].targets)
    assert AvoidMPC(h12, horizon=0.3, lookahead="measured")._lookahead_time() == 0.0  # no replan measured yet


def test_tail_value_keeps_a_short_horizon_standing(h12):
    """With no obstacle, 0.5 s of 20 ms knots falls (at 2.07 s, measured): nothing in the horizon
    prices the drift that takes the CoM over the soles' edge after it. The standing tail's value at
    the terminal knot (``tail_value``, 1 s) keeps the same horizon standing."""
    options = {"horizon": 0.5, "dt": 0.02}
    short = run_episode(h12, AvoidMPC(h12, **options), None, EpisodeConfig(duration=2.5))
    assert short.fell
    tailed = run_episode(h12, AvoidMPC(h12, tail_value=1.0, **options), None, EpisodeConfig(duration=2.5))
    assert tailed.success and not tailed.fell, tailed


@pytest.mark.parametrize(
    ("options", "solver", "reg_vxx"),
    [
        ({}, "SolverBoxFDDP", False),
        ({"bounded": False}, "SolverFDDP", False),
        ({"reg_vxx": True, "reg_init": 30.0}, "SolverBoxFDDP", True),
        ({"bounded": False, "reg_vxx": True, "reg_init": 100.0}, "SolverFDDP", True),
    ],
)
def test_solver_settings_choose_the_solver(h12, options, solver, reg_vxx):
    """``bounded``, ``reg_init`` and ``reg_vxx`` reach the solver the replans use."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.15, **options)
    assert type(mpc.solver).__name__ == solver
    assert mpc.solver.reg_vxx is reg_vxx and mpc.solver.reg_init == options.get("reg_init", 0.0)
    home = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([0.6, 0.0, 1.0]), np.array([-5.0, 0.0, 0.0]))
    mpc.reset(home)
    assert np.all(np.isfinite(mpc.act(home)))  # an obstacle in reach: the replan runs on that solver
    assert mpc.stats()["replans"] >= 1 and mpc.stats()["failures"] == 0


@pytest.mark.parametrize("timing", [{"latency": 0.0}, {"latency": 0.04, "lookahead": 0.04}])
def test_prepared_replans_at_a_fixed_latency_are_the_unprepared_episode(h12, timing):
    """Both ``prepare`` modes at a fixed latency (the preparation charged nothing and made at the
    step of its observation, so "iterations" predicts nothing): bit for bit the episode without
    it, through the obstacle's first replan; at zero latency that is the synchronous episode."""
    trajectory = torso_shot(h12, (1.5, 0.0, 1.2))
    latency, options = timing["latency"], {k: v for k, v in timing.items() if k != "latency"}
    records, stats = [], []
    for mode in ("none", "derivatives", "iterations"):
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, prepare=mode, **options)
        records.append(run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.3, realtime=True, latency=latency)))
        stats.append(mpc.stats())
    if latency == 0.0:
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3)
        records.append(run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.3)))
    for other in records[1:]:
        np.testing.assert_array_equal(other.targets, records[0].targets)
        assert other.min_clearance == records[0].min_clearance
    assert stats[0]["preparation_ms"] == []
    for s in stats[1:]:
        assert len(s["preparation_ms"]) == s["replans"] > 5 and s["lag_ms"] == [0.0] * s["replans"]
        assert s["iterations"] == stats[0]["iterations"]


@pytest.mark.parametrize("mode", ["derivatives", "iterations"])
def test_prepared_replans_observe_at_the_time_prepared_for(h12, mode, monkeypatch):
    """Measured real time with ``prepare`` (a clock ticking per call, so that the charges do not
    depend on the machine's load): every plan is made from an observation at or after the time
    its preparation returned, starts at that observation (its knot 0), and the lag is recorded
    (the first asks for its own observation's time, so it comes late); each other preparation
    is for an observation ahead of its own, by whole prediction steps."""
    import time

    monkeypatch.setattr(time, "perf_counter", TickingClock(5e-4))  # sim, AvoidMPC and the solver read it
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, prepare=mode)
    asked, made = [], []
    prepare, plan = mpc.prepare, mpc.plan

    def prepared(observation, lead=None):
        out = prepare(observation, 0.0 if not asked else lead)  # the first one asks too early: it comes late
        asked.append((observation.time, lead, out))
        return out

    def planned(observation):
        out = plan(observation)
        made.append((observation.time, out))
        return out

    mpc.prepare, mpc.plan = prepared, planned
    run_episode(h12, mpc, torso_shot(h12, (1.5, 0.0, 1.2)), EpisodeConfig(duration=0.5, realtime=True, stop_on_failure=False))
    stats = mpc.stats()
    assert len(made) >= 10 and len(asked) in (len(made), len(made) + 1)
    assert all(lead is None for _, lead, _ in asked)
    assert asked[0][2] == asked[0][0] and stats["lag_ms"][0] > 0.0
    for t, _, out in asked[1:]:  # the longest recent preparation ahead
        assert out > t and (out - t) / mpc.PREDICT_DT == pytest.approx(round((out - t) / mpc.PREDICT_DT), abs=1e-9)
    for (t_obs, p), (_, _, observe_at), lag in zip(made, asked, stats["lag_ms"], strict=False):
        assert t_obs >= observe_at - 1e-9 and p is not None and p.time == t_obs
        assert lag == pytest.approx(1e3 * (t_obs - observe_at), abs=0.01)


def test_prepare_refuses_bad_leads_and_early_observations(h12):
    mpc = AvoidMPC(h12, horizon=0.15, prepare="derivatives", warmup_iter=2)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(obs)
    for lead in (-0.01, float("nan"), "0.02", True):
        with pytest.raises(InvalidInputError, match="lead"):
            mpc.prepare(obs, lead)
    assert mpc.prepare(obs, 0.02) == pytest.approx(obs.time + 0.02)
    with pytest.raises(InvalidInputError, match="before the time prepared for"):
        mpc.plan(obs)
    v = np.random.default_rng(2).normal(scale=0.1, size=h12.nv)
    later = Observation(obs.time + 0.02, obs.q, v, obs.obstacle_position, obs.obstacle_velocity)
    prepared = mpc.plan(later)
    # the same plan as the whole replan from the later observation (the obstacle out of reach at both)
    plain = AvoidMPC(h12, horizon=0.15, warmup_iter=2)
    plain.reset(obs)
    whole = plain.plan(later)
    assert prepared.time == whole.time == later.time
    for name in ("xs", "us", "K"):
        np.testing.assert_array_equal(getattr(prepared, name), getattr(whole, name), err_msg=name)
    off = AvoidMPC(h12, horizon=0.15, warmup_iter=2)
    off.reset(obs)
    assert off.prepare(obs) is None and off.stats()["preparation_ms"] == []


def test_prepared_iterations_start_from_the_state_predicted_at_the_observation(h12):
    """``prepare="iterations"`` runs every iteration but the last line search from the state
    predicted ``lead`` ahead (under the applied standing plan): where the observation then equals
    that prediction, the plan is bit for bit the whole replan from it; the standing plan moves
    the robot, so the prediction is not the state prepared at."""
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    x = np.r_[obs.q, obs.v]
    mpc = AvoidMPC(h12, horizon=0.15, prepare="iterations", warmup_iter=2)
    mpc.reset(obs)
    predicted = mpc._predict(0.0, x, 0.02)
    assert np.linalg.norm(mpc.state.diff(x, predicted)) > 1e-4
    assert mpc.prepare(obs, 0.02) == pytest.approx(0.02)
    later = Observation(0.02, predicted[: h12.nq], predicted[h12.nq :], obs.obstacle_position, obs.obstacle_velocity)
    prepared = mpc.plan(later)
    plain = AvoidMPC(h12, horizon=0.15, warmup_iter=2)
    plain.reset(obs)
    whole = plain.plan(later)
    for name in ("xs", "us", "K"):
        np.testing.assert_array_equal(getattr(prepared, name), getattr(whole, name), err_msg=name)
    assert mpc.stats()["iterations"] == plain.stats()["iterations"] == 2


# ------------------------------------------------------------------ stepping
def _sole(robot, q, name):
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    return data.oMf[robot.frame_id(name)].translation.copy()


def test_contact_schedule_gives_each_knot_its_phase(h12):
    """Knots in the swing stand on the other sole with the swing term at the reference of their
    time, the first knot after touchdown is on both soles with the term at the target at rest, the
    others are the knots as built; the schedule outlives reset, and None brings the built knots back."""
    from wbc_avoid.costs.swing import SWING_TARGET  # noqa: F401  (the term's knot parameter)
    from wbc_avoid.gait import ContactSchedule, Step, swing_reference

    mpc = AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, warmup_iter=1, max_iter=1)
    built = list(mpc.problem.running_models) + [mpc.problem.terminal_model]
    start = _sole(h12, h12.q_home, "left_foot")
    step = Step("left_foot", (start[0], start[1] + 0.1), liftoff=0.1, duration=0.12, height=0.04)
    mpc.set_steps(ContactSchedule((step,)))
    home = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3))
    mpc.reset(home)
    assert mpc.schedule.steps == (step,)
    mpc.plan(home)
    p = mpc.problem
    models = [*p.running_models, p.terminal_model]
    for k, model in enumerate(models):
        t = mpc.knot_times[k]
        swinging, landing = 0.1 - 1e-9 <= t < 0.22 - 1e-9, abs(t - 0.22) < 1e-9
        assert model.nc == (6 if swinging else 12), k
        assert ("swing_foot" in model.costs) == (swinging or landing), k
        if swinging or landing:
            residual = model.costs["swing_foot"].residual
            assert residual.foot == "left_foot"
            np.testing.assert_allclose(residual.get_param("ref"), swing_reference(step, start, t), atol=1e-12)
            assert model.dynamics.frame_names == (("right_foot",) if swinging else h12.foot_frames)
        else:
            assert model is built[k], k
    np.testing.assert_allclose(models[11].costs["swing_foot"].residual.get_param("ref"), [*step.target, start[2], 0, 0, 0], atol=1e-12)
    assert "contact_wrench_cone" in models[6].costs  # the stance sole's cone
    mpc.set_steps(None)
    mpc.plan(Observation(0.02, np.array(h12.q_home), np.zeros(h12.nv), np.array([5.0, 0.0, 1.0]), np.zeros(3)))
    assert [*p.running_models, p.terminal_model] == built
    with pytest.raises(InvalidInputError, match=r"steps\[0\].foot = 'pelvis'"):
        mpc.set_steps(ContactSchedule((Step("pelvis", (0.0, 0.0), liftoff=0.1),)))
    with pytest.raises(InvalidInputError, match="ContactSchedule or None"):
        mpc.set_steps([step])


def test_steps_to_the_side_on_request_and_stands_after(h12):
    """Issue 23's stepping episode without an obstacle: the left sole steps 12 cm out on request,
    lands where asked, flat, and the robot stands on the wider stance for 3 s after touchdown."""
    from wbc_avoid.gait import ContactSchedule, Step

    mpc = AvoidMPC(h12, "cps", 0.15, horizon=0.7, dt=0.02, tail_value=2.0, reg_vxx=True, reg_init=30.0, warmup_iter=2)
    left, right = _sole(h12, h12.q_home, "left_foot"), _sole(h12, h12.q_home, "right_foot")
    step = Step("left_foot", (left[0], left[1] + 0.12), liftoff=0.3, duration=0.4, height=0.05)
    mpc.set_steps(ContactSchedule((step,)))
    record = run_episode(h12, mpc, None, EpisodeConfig(duration=step.touchdown + 3.0))
    assert record.success and not record.fell, record
    stats = record.controller_stats
    assert stats["failures"] == 0 and stats["replans"] >= 180
    q = record.final_q
    new_left, new_right = _sole(h12, q, "left_foot"), _sole(h12, q, "right_foot")
    assert np.linalg.norm(new_left[:2] - step.target) < 0.015, new_left
    assert abs(new_left[2]) < 0.005 and abs(new_right[2]) < 0.005  # both soles on the floor
    assert np.linalg.norm(new_right[:2] - right[:2]) < 0.01, new_right
    data = h12.model.createData()
    com = pin.centerOfMass(h12.model, data, q)
    assert new_right[1] + 0.05 < com[1] < new_left[1] - 0.05 and abs(com[0] - new_left[0]) < 0.06  # over the new stance


def test_dodge_steps_are_checked_and_their_seeds_are_named_seeds(h12):
    from wbc_avoid.gait import STEP_MODES
    from wbc_avoid.mpc import DODGE_SEEDS

    for mode in STEP_MODES.values():
        assert mode.seed is None or mode.seed in DODGE_SEEDS
    mpc = AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, dodge_steps=["step_left", "step_right_back"])
    assert list(mpc.dodge_steps) == ["step_left", "step_right_back"] and "sway_left" in mpc._step_seeds
    with pytest.raises(InvalidInputError, match="unknown step mode 'hop'"):
        AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, dodge_steps=["hop"])
    with pytest.raises(InvalidInputError, match=r"dodge_steps lists \['step_left'\] twice"):
        AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, dodge_steps=["step_left", "step_left"])


def test_a_head_shot_the_fixed_feet_cannot_dodge_is_dodged_by_a_step(h12):
    """Issue 23's head shot: a 6 m/s launch from 3 m ahead at the head sphere (8 cm left of its
    centre; the head carries no skin). With the fixed-foot modes (crouch, twists, sways) ranked by
    the whole-body clearance, every start predicts a collision and the closed loop is hit on the
    head; with the two side steps added, a step is kept and the launch misses (CPS 0.15 m)."""
    data = h12.model.createData()
    pin.framesForwardKinematics(h12.model, data, h12.q_home)
    head = data.oMf[h12.frame_id("torso_link")].act(np.array([0.02, 0.0, 0.6]))  # the head sphere's centre
    shot = aimed_trajectory((3.0, 0.0, 1.6), head + np.array([0.0, 0.08, 0.0]), 6.0, target_site="head")
    design = {"horizon": 0.7, "dt": 0.02, "tail_value": 2.0, "reg_vxx": True, "reg_init": 30.0, "warmup_iter": 2}
    seeds = ("crouch", "twist_left", "twist_right", "sway_left", "sway_right")
    fixed = AvoidMPC(h12, "cps", 0.15, dodge_seeds=seeds, dodge_score="clearance", **design)
    stepping = AvoidMPC(h12, "cps", 0.15, dodge_seeds=seeds, dodge_steps=("step_left", "step_right"), dodge_score="clearance", **design)
    episode = EpisodeConfig(duration=0.9)  # the launch passes the head about 0.5 s in
    hit = run_episode(h12, fixed, shot, episode)
    assert hit.hit and hit.hit_geom == "head_sphere", hit
    assert max(hit.controller_stats["dodge_clearances_m"]) < -0.1  # no fixed-foot plan clears the head
    dodged = run_episode(h12, stepping, shot, episode)
    assert dodged.success and dodged.min_clearance > 0.0, dodged
    stats = dodged.controller_stats
    assert set(stats["dodge_starts"]) <= {"step_left", "step_right"}, stats["dodge_starts"]
    clearances = stats["dodge_clearances_m"]
    assert max(clearances[len(seeds) + 1 :]) > max(clearances[: len(seeds) + 1]) + 0.05  # the steps' plans clear far more
    feet = [data.oMf[h12.frame_id(f)].translation.copy() for f in h12.foot_frames]
    moved = [np.linalg.norm(_sole(h12, dodged.final_q, f)[:2] - p[:2]) for f, p in zip(h12.foot_frames, feet, strict=True)]
    assert max(moved) > 0.15, moved  # a sole stepped


def test_recovery_step_is_tried_where_the_capture_point_leaves_the_soles(h12, monkeypatch):
    """``recovery_step``: at a standing replan whose capture point lies beyond the heels, staying
    and a step of each sole back by the excess plus the margin are solved; at rest, or with a step
    to come, no recovery replan is made; the next one waits RECOVERY_HOLD."""
    mpc = AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, dodge_iter=2, recovery_step=True)
    far = np.array([5.0, 0.0, 1.0])
    rest = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), far, np.zeros(3))
    mpc.reset(rest)
    seen = []
    solve = AvoidMPC._solve_from_starts

    def spy(self, obstacle, starts, by_clearance, kept_counts=None):
        seen.append(starts)
        return solve(self, obstacle, starts, by_clearance, kept_counts)

    monkeypatch.setattr(AvoidMPC, "_solve_from_starts", spy)
    mpc.plan(rest)
    assert seen == [] and mpc.stats()["recovery_starts"] == {}
    v = np.zeros(h12.nv)
    v[0] = -0.6  # the whole robot moving backwards at 0.6 m/s (base frame; the base is level at home)
    q = h12.q_home
    backwards = Observation(0.02, np.array(q), v, far, np.zeros(3))
    mpc.plan(backwards)
    assert len(seen) == 1 and [name for name, _, _ in seen[0]] == ["stay", "step left_foot", "step right_foot"]
    data = h12.model.createData()
    com = pin.centerOfMass(h12.model, data, q, v)
    pin.updateFramePlacements(h12.model, data)
    soles = [data.oMf[h12.frame_id(f)].translation.copy() for f in h12.foot_frames]
    xi_x = com[0] + data.vcom[0][0] * np.sqrt((com[2] - soles[0][2]) / 9.81)  # ahead of the sole frames' midpoint
    excess = xi_x - soles[0][0] + (0.115 - 0.02)  # beyond the heel line, shrunk by the margin (negative: behind)
    assert excess < -0.02
    for (_, offset, schedule), sole in zip(seen[0][1:], soles, strict=True):
        (step,) = schedule.steps
        assert offset is None and step.liftoff == pytest.approx(0.02) and step.duration == mpc.RECOVERY_SWING
        np.testing.assert_allclose(step.target, (sole[0] + excess - 0.02, sole[1]), atol=1e-9)
    assert sum(mpc.stats()["recovery_starts"].values()) == 1
    mpc.plan(Observation(0.04, np.array(q), v, far, np.zeros(3)))  # within the hold (or a kept step to come)
    assert len(seen) == 1
    with pytest.raises(InvalidInputError, match="recovery_margin"):
        AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, recovery_margin=-0.01)


def test_a_kept_dodge_step_lasts_until_reset_and_the_requested_schedule_comes_back(h12, monkeypatch):
    """A step the dodge replan keeps is followed until the episode ends; reset brings back the
    schedule set_steps gave (none, or the user's), so one episode's dodge does not step in the next."""
    from wbc_avoid.gait import ContactSchedule, Step
    from wbc_avoid.sensors.clearance import ClearanceModel

    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([0.9, -0.05, 1.3]), np.array([-5.0, 0.1, 0.0]))
    clearances = iter([-0.1, 0.2] * 2)  # the warm start collides, the step clears
    monkeypatch.setattr(ClearanceModel, "along", lambda self, *a: (next(clearances), 0, "torso_box"))
    mpc = AvoidMPC(h12, "cps", 0.15, horizon=0.3, dt=0.02, dodge_steps=["step_right"], dodge_iter=1, dodge_score="clearance")
    for requested in (None, ContactSchedule((Step("left_foot", (0.02, 0.2), liftoff=-1.0),))):  # a step already made
        mpc.set_steps(requested)
        mpc.reset(obs)
        mpc.act(obs)
        assert mpc.stats()["dodge_starts"] == {"step_right": 1}
        kept = mpc.schedule.steps[-1]
        assert kept.foot == "right_foot" and kept.liftoff == pytest.approx(0.0)
        mpc.reset(obs)
        assert mpc.schedule == (requested or ContactSchedule())
    # where the fixed-foot plan clears too, it is kept however cheap the step's plan (a step only where needed)
    clearances = iter([0.01, 0.2])
    mpc.set_steps(None)
    mpc.reset(obs)
    solve, costs = mpc.solver.solve, iter([100.0, 1.0])  # the step's plan made far cheaper
    mpc.solver.solve = lambda *a, **k: dataclasses.replace(solve(*a, **k), cost=next(costs))
    mpc.act(obs)
    assert mpc.stats()["dodge_starts"] == {"warm start": 1} and mpc.schedule == ContactSchedule()
