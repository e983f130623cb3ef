"""The knots' cost terms of wbc_avoid.task: the effort terms' values and Jacobians against central
finite differences, on running knots only."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_avoid import AvoidMPC, InvalidInputError, MPCConfig
from wbc_avoid.task import knot_model


def test_effort_term(h12):
    """The optional actuator-effort term: PD torque over the effort limit, exact Jacobians."""
    from conftest import kinematics_at, random_state

    from wbc_avoid.state import StateMultibody
    from wbc_avoid.task import effort_residual

    mpc = AvoidMPC(h12, horizon=0.045, n_knots=None, effort_weight=10.0, contact_weight=0.0)
    assert "effort" in mpc.running[0].costs and "effort" not in mpc.terminal.costs
    model = mpc.running[0]
    res = effort_residual(h12, model, 2 * h12.nv, h12.nu)
    rng = np.random.default_rng(4)
    q, v = random_state(h12, rng)
    x, u = np.r_[q, v], q[7:] + 0.1 * rng.normal(size=h12.nu)
    data = res.create_data()
    res.calc(data, x, u, kinematics_at(h12, q, v))
    res.calc_diff(data, x, u, kinematics_at(h12, q, v))
    act = model.actuation
    np.testing.assert_allclose(data.r, (act.kp * (u - q[7:]) - act.kd * v[6:]) / h12.effort_limit)
    state = StateMultibody(h12.model)
    eps = 1e-6

    def r_at(xx, uu):
        d2 = res.create_data()
        res.calc(d2, xx, uu, kinematics_at(h12, xx[: h12.nq], xx[h12.nq :]))
        return d2.r.copy()

    fd_x = np.stack([(r_at(state.integrate(x, eps * e), u) - r_at(state.integrate(x, -eps * e), u)) / (2 * eps) for e in np.eye(54)], 1)
    fd_u = np.stack([(r_at(x, u + eps * e) - r_at(x, u - eps * e)) / (2 * eps) for e in np.eye(21)], 1)
    np.testing.assert_allclose(data.Rx, fd_x, atol=1e-6)
    np.testing.assert_allclose(data.Ru, fd_u, atol=1e-6)


def test_effort_limit_term(h12):
    """The optional effort-limit term: ±tau/tau_max - (1 - margin), exact Jacobians, on running knots only."""
    from conftest import kinematics_at, random_state, state_fd

    from wbc_avoid.task import effort_limit_residual

    mpc = AvoidMPC(h12, horizon=0.045, effort_limit_weight=50.0, effort_limit_margin=0.2, contact_weight=0.0)
    assert "effort_limit" in mpc.running[0].costs and "effort_limit" not in mpc.terminal.costs
    assert mpc.running[0].costs.terms["effort_limit"].weight == 50.0
    model = mpc.running[0]
    res = effort_limit_residual(h12, model, 2 * h12.nv, h12.nu, 0.2)
    rng = np.random.default_rng(8)
    q, v = random_state(h12, rng)
    x, u = np.r_[q, v], q[7:] + 0.3 * rng.normal(size=h12.nu)

    def r_at(xx, uu):
        d = res.create_data()
        res.calc(d, xx, uu, kinematics_at(h12, xx[: h12.nq], xx[h12.nq :]))
        return d.r.copy()

    data = res.create_data()
    res.calc(data, x, u, kinematics_at(h12, q, v))
    res.calc_diff(data, x, u, kinematics_at(h12, q, v))
    act = model.actuation
    tau = (act.kp * (u - q[7:]) - act.kd * v[6:]) / h12.effort_limit
    np.testing.assert_allclose(data.r, np.r_[tau - 0.8, -tau - 0.8], atol=1e-12)
    assert np.any(data.r > 0) and np.any(data.r < 0)  # the state is beyond some limits, inside others
    np.testing.assert_allclose(data.Rx, state_fd(h12, lambda xx: r_at(xx, u), x), atol=1e-6)
    fd_u = np.stack([(r_at(x, u + 1e-6 * e) - r_at(x, u - 1e-6 * e)) / 2e-6 for e in np.eye(h12.nu)], 1)
    np.testing.assert_allclose(data.Ru, fd_u, atol=1e-6)


def test_tail_value_is_the_riccati_value_of_the_standing_tail(h12):
    """The terminal ``tail_value`` term's Hessian equals the value Hessian at home of its standing
    problem (two knots here), from a dense Riccati recursion written out in the test on the
    problem's own derivatives; and it is symmetric positive semi-definite."""
    from conftest import set_obstacle

    from wbc_avoid.solvers import ShootingProblem, SolverFDDP
    from wbc_avoid.task import TAIL_ITERATIONS, knot_model

    mpc = AvoidMPC(h12, horizon=0.045, tail_value=0.03)
    term = mpc.terminal.costs.terms["tail_value"]
    S = term.residual.S  # noqa: N806
    assert "tail_value" not in mpc.running[-1].costs
    flat = mpc.config.with_options(tail_value=0.0)
    dt = flat.transcription.dt
    model, avoid = knot_model(h12, flat, mpc.avoidance_config, terminal=False, dt=dt, start=0.045, obstacle_radius=mpc.config_radius)
    radius, later = mpc.config_radius, 0.045 + 2 * dt
    end, end_avoid = knot_model(h12, flat, mpc.avoidance_config, terminal=True, dt=dt, start=later, obstacle_radius=radius)
    x_home = np.r_[h12.q_home, np.zeros(h12.nv)]
    set_obstacle(avoid + end_avoid, x_home[:3] + [0.0, 0.0, 1e3])
    problem = ShootingProblem(x_home, [model, model], end)
    SolverFDDP(problem).solve(np.tile(x_home, (3, 1)), np.tile(h12.u_home, (2, 1)), max_iter=TAIL_ITERATIONS)
    problem.calc_diff()
    V = problem.LxxT.copy()  # noqa: N806
    for t in (1, 0):
        Fx, Fu = problem.Fx[t], problem.Fu[t]  # noqa: N806
        Qxx = problem.Lxx[t] + Fx.T @ V @ Fx  # noqa: N806
        Qxu = problem.Lxu[t] + Fx.T @ V @ Fu  # noqa: N806
        Quu = problem.Luu[t] + Fu.T @ V @ Fu  # noqa: N806
        V = Qxx - Qxu @ np.linalg.solve(Quu, Qxu.T)  # noqa: N806
    V = 0.5 * (V + V.T)  # noqa: N806
    np.testing.assert_allclose(S.T @ S, V, rtol=1e-7, atol=1e-7 * np.abs(V).max())
    assert np.linalg.eigvalsh(S.T @ S).min() > -1e-9 * np.abs(V).max()


def test_tail_value_weight_follows_the_overrides(h12):
    mpc = AvoidMPC(h12, horizon=0.045, tail_value=0.03, weight_overrides={"tail_value": 7.0})
    assert mpc.terminal.costs["tail_value"].weight == 7.0


def test_tail_value_term_refuses_a_tail_without_knots(h12):
    """Called directly with a configuration whose tail is off (0 s), the builder names the field
    instead of building a one-knot tail."""
    from wbc_avoid import InvalidInputError
    from wbc_avoid.task import tail_value_term

    mpc = AvoidMPC(h12, horizon=0.045)
    with pytest.raises(InvalidInputError, match="MPCConfig.costs.tail_value = 0.0"):
        tail_value_term(h12, mpc.config, mpc.avoidance_config, mpc.config_radius)


def test_knot_model_in_single_support_and_at_landing(h12):
    """A knot on one sole: that sole's contact and wrench cone, the single-support standing terms,
    the swing term of the other sole; a landing knot: both soles and the swing term; refusals."""
    from wbc_avoid.costs.avoidance import AvoidanceConfig
    from wbc_avoid.costs.swing import SWING_TARGET

    config = MPCConfig().with_options(swing_weight=250.0)
    avoidance = AvoidanceConfig(sensors="cps", sensing_range=0.15)
    kw = {"terminal": False, "dt": 0.02, "start": 0.1, "obstacle_radius": 0.15}
    one, _ = knot_model(h12, config, avoidance, stance="right_foot", swing="left_foot", **kw)
    assert one.dynamics.frame_names == ("right_foot",) and one.nc == 6
    assert one.costs["contact_wrench_cone"].residual.frame_ids == (h12.frame_id("right_foot"),)
    assert one.costs["swing_foot"].weight == pytest.approx(250.0 * 0.02 / config.transcription.dt)  # a Riemann sum, as every running weight
    assert one.costs["swing_foot"].residual.foot == "left_foot"
    assert one.costs["balance"].residual.name == "standing_balance_single"
    assert one.knot_parameters[SWING_TARGET] == 6
    landing, _ = knot_model(h12, config, avoidance, swing="left_foot", **kw)
    assert landing.nc == 12 and "swing_foot" in landing.costs and landing.costs["balance"].residual.name == "standing_balance"
    both, _ = knot_model(h12, config, avoidance, **kw)
    assert "swing_foot" not in both.costs and SWING_TARGET not in both.knot_parameters
    end, _ = knot_model(h12, config, avoidance, stance="left_foot", swing="right_foot", **{**kw, "terminal": True})
    assert end.costs["swing_foot"].weight == 250.0 and "contact_wrench_cone" not in end.costs
    for stance, swing, match in (
        ("pelvis", "left_foot", "stance must be None or one of"),
        ("left_foot", "left_foot", "swing must be None or a sole"),
        ("left_foot", None, "needs its swinging sole"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            knot_model(h12, config, avoidance, stance=stance, swing=swing, **kw)
