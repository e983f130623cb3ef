"""The discrete knot: Fx/Fu against central differences, implicit-PD step, stability, agreement with MuJoCo, costs."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from conftest import random_state

from wbc_avoid.dynamics import ContactDynamics, IntegratedActionModel, PDActuation
from wbc_avoid.errors import InvalidInputError
from wbc_avoid.kinematics import update_kinematics, update_kinematics_derivatives

EPS = 1e-6
TOL = 1e-6  # observed errors are below 1e-7; a missing dIntegrate(ARG1) factor gives ~2e-5


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1.0))


def random_control(h12, actuation: str, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if actuation == "pd":
        return q[7:] + rng.normal(scale=0.2, size=h12.nu)
    return rng.normal(scale=40.0, size=h12.nu)


def fd_step(am: IntegratedActionModel, data, x: np.ndarray, u: np.ndarray):
    """Central differences of xnext (measured with state.diff at xnext), a and the forces w.r.t. dx and u."""
    st = am.state
    am.calc(data, x, u)
    x1 = data.xnext.copy()
    ndx, nu, nv, nc = st.ndx, am.nu, st.nv, am.nc
    fx, fu = np.zeros((ndx, ndx)), np.zeros((ndx, nu))
    ax, au = np.zeros((nv, ndx)), np.zeros((nv, nu))
    lx, lu = np.zeros((nc, ndx)), np.zeros((nc, nu))

    def f(xx, uu):
        am.calc(data, xx, uu)
        return data.xnext.copy(), data.a.copy(), data.forces.copy()

    for i in range(ndx):
        e = np.zeros(ndx)
        e[i] = EPS
        xp, ap, lp = f(st.integrate(x, e), u)
        xm, am_, lm = f(st.integrate(x, -e), u)
        fx[:, i] = (st.diff(x1, xp) - st.diff(x1, xm)) / (2 * EPS)
        ax[:, i] = (ap - am_) / (2 * EPS)
        lx[:, i] = (lp - lm) / (2 * EPS)
    for i in range(nu):
        e = np.zeros(nu)
        e[i] = EPS
        xp, ap, lp = f(x, u + e)
        xm, am_, lm = f(x, u - e)
        fu[:, i] = (st.diff(x1, xp) - st.diff(x1, xm)) / (2 * EPS)
        au[:, i] = (ap - am_) / (2 * EPS)
        lu[:, i] = (lp - lm) / (2 * EPS)
    return dict(Fx=fx, Fu=fu, da_dx=ax, da_du=au, dforces_dx=lx, dforces_du=lu)


@pytest.mark.parametrize(("actuation", "theta"), [("pd", 1.0), ("pd", 0.5), ("torque", 1.0)])
@pytest.mark.parametrize("frames", ["feet", "left_foot", "none"])
def test_step_derivatives_match_central_differences(h12, actuation, theta, frames):
    """The knot's derivatives against central differences on the manifold, with both feet, one foot
    (a stance phase of a step) and no foot in contact."""
    contacts = {"feet": None, "left_foot": h12.foot_frames[:1], "none": ()}[frames]
    am = IntegratedActionModel.from_robot(h12, contacts, actuation=actuation, pd_theta=theta)
    data = am.create_data()
    assert data.Fx.shape == (54, 54) and data.Fu.shape == (54, 21)
    rng = np.random.default_rng(0)
    worst = {}
    for _ in range(2):
        q, v = random_state(h12, rng)
        x, u = np.r_[q, v], random_control(h12, actuation, q, rng)
        am.calc(data, x, u)
        if am.nc:
            assert np.linalg.norm(data.forces) > 10.0
        am.calc_diff(data, x, u)
        analytic = {k: getattr(data, k).copy() for k in ("Fx", "Fu", "da_dx", "da_du", "dforces_dx", "dforces_du")}
        num = fd_step(am, data, x, u)
        for k, val in analytic.items():
            worst[k] = max(worst.get(k, 0.0), rel_err(val, num[k]))
    assert all(e < TOL for e in worst.values()), worst


@pytest.mark.parametrize("theta", [1.0, 0.5, 0.75])
def test_implicit_pd_step_satisfies_the_theta_method_equations(h12, theta):
    """v+ = v + dt a with M a + h = S [Kp (u - q_j - θ dt v_j+) - Kd ((1 - θ) v_j + θ v_j+)] + J^T lambda
    on the ORIGINAL model (θ = 1: Kp (u - q_j+) - Kd v_j+, the end of the step)."""
    am = IntegratedActionModel.from_robot(h12, pd_theta=theta)
    act: PDActuation = am.actuation
    data = am.create_data()
    rng = np.random.default_rng(4)
    q, v = random_state(h12, rng)
    u = q[7:] + rng.normal(scale=0.2, size=h12.nu)
    am.calc(data, np.r_[q, v], u)
    a = data.a
    q1, v1 = data.xnext[: h12.nq], data.xnext[h12.nq :]
    np.testing.assert_allclose(v1, v + am.dt * a, atol=1e-12)
    np.testing.assert_allclose(q1, pin.integrate(h12.model, q, am.dt * v1), atol=1e-12)
    v_theta = (1.0 - theta) * v[6:] + theta * v1[6:]
    tau_end = np.r_[np.zeros(6), act.kp * (u - q[7:] - theta * am.dt * v1[6:]) - act.kd * v_theta]
    if theta == 1.0:  # the end-of-step law
        np.testing.assert_allclose(tau_end[6:], act.kp * (u - q1[7:]) - act.kd * v1[6:], atol=1e-9)
    d = h12.model.createData()
    pin.computeJointJacobians(h12.model, d, q)
    jac = np.vstack([pin.getFrameJacobian(h12.model, d, f, pin.LOCAL) for f in am.dynamics.frame_ids])
    np.testing.assert_allclose(pin.rnea(h12.model, d, q, v, a), tau_end + jac.T @ data.forces, atol=1e-7)


def _rollout_home(am, h12, seconds: float):
    data = am.create_data()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    for _ in range(int(round(seconds / am.dt))):
        am.calc(data, x, h12.u_home)
        x = data.xnext.copy()
        if not np.all(np.isfinite(x)) or np.abs(x[h12.nq :]).max() > 1e3:
            break
    return x, data


@pytest.mark.parametrize("theta", [1.0, 0.5])
def test_one_second_rollout_holding_home_is_stable(h12, theta):
    am = IntegratedActionModel.from_robot(h12, dt=0.015, pd_theta=theta)
    x, data = _rollout_home(am, h12, 1.0)
    assert np.all(np.isfinite(x))
    assert np.abs(x[h12.nq + 6 :]).max() < 0.05  # joint velocities [rad/s]
    assert np.linalg.norm(x[:3] - h12.q_home[:3]) < 0.01
    # Nearly static: the feet (flat, LOCAL z = world z) carry the weight, pushing up.
    fz = data.forces[2] + data.forces[8]
    assert data.forces[2] > 0 and data.forces[8] > 0
    assert abs(fz - h12.total_mass * 9.81) < 0.02 * h12.total_mass * 9.81


@pytest.mark.parametrize("theta", [0.49, 1.01, float("nan")])
def test_pd_theta_outside_the_stable_range_is_an_error(h12, theta):
    with pytest.raises(InvalidInputError, match="pd_theta"):
        IntegratedActionModel.from_robot(h12, pd_theta=theta)


def test_explicit_pd_is_unstable_at_this_step(h12):
    """Why the PD is implicit: the explicit PD step diverges at dt = 0.015 with the H12 gains."""
    am = IntegratedActionModel(ContactDynamics(h12.model, h12.foot_frames), PDActuation.from_robot(h12), 0.015, implicit_actuation=False)
    with np.errstate(all="ignore"):
        x, _ = _rollout_home(am, h12, 1.0)
    assert not np.all(np.isfinite(x)) or np.abs(x[h12.nq :]).max() > 1e3


# ------------------------------------------------------------------ MuJoCo
def _mj_positions(mj, d, bodies, sites):
    return np.r_[[d.body(n).xpos for n in bodies], [d.site(n).xpos for n in sites]]


@pytest.mark.parametrize("dt", [0.015, 0.005])
def test_step_agrees_with_mujoco(h12, dt):
    mj, model = h12.mj_model, h12.model
    d = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, d, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    d.ctrl[h12.mj_actuators] = h12.u_home
    while d.time < 0.5 - 1e-9:  # let MuJoCo settle its soft contacts
        mujoco.mj_step(mj, d)
    d.time = 0.0
    x = np.r_[h12.q_from_mujoco(d.qpos), h12.v_from_mujoco(d.qpos, d.qvel)]
    u = h12.u_home.copy()
    for jn, du in (
        ("left_shoulder_pitch_joint", 0.05),
        ("right_shoulder_roll_joint", -0.05),
        ("left_elbow_joint", 0.05),
        ("torso_joint", 0.05),
        ("left_hip_pitch_joint", 0.05),
        ("right_hip_pitch_joint", 0.05),
    ):
        u[h12.joint_names.index(jn)] += du
    d.ctrl[h12.mj_actuators] = u
    bodies = [mj.body(i).name for i in range(mj.nbody) if mj.body(i).name and model.existFrame(mj.body(i).name)]
    sites = [mj.site(i).name for i in range(mj.nsite) if model.existFrame(mj.site(i).name)]
    assert len(sites) == len(h12.cps_sites) + len(h12.tof_sites) + 2 and "pelvis" in bodies
    fids = [model.getFrameId(n) for n in bodies + sites]
    start = _mj_positions(mj, d, bodies, sites)

    am = IntegratedActionModel.from_robot(h12, dt=dt)
    data, pd = am.create_data(), model.createData()
    worst, compared = 0.0, 0
    for k in range(1, int(round(0.3 / dt)) + 1):
        am.calc(data, x, u)
        x = data.xnext.copy()
        assert np.all(np.abs(data.actuation.tau[6:]) < h12.effort_limit)  # MuJoCo does not saturate either
        while d.time < k * dt - 1e-9:
            mujoco.mj_step(mj, d)
        if abs(d.time - k * dt) < 1e-9:  # common instants (0.015 / 0.002 is not an integer)
            pin.framesForwardKinematics(model, pd, x[: h12.nq])
            ours = np.array([pd.oMf[f].translation for f in fids])
            worst = max(worst, float(np.linalg.norm(ours - _mj_positions(mj, d, bodies, sites), axis=1).max()))
            compared += 1
    motion = float(np.linalg.norm(_mj_positions(mj, d, bodies, sites) - start, axis=1).max())
    print(
        f"dt={dt}: max site/body deviation from MuJoCo {worst * 1000:.2f} mm over {compared} instants; MuJoCo motion {motion * 1000:.1f} mm"
    )
    assert compared >= 10
    assert motion > 0.03  # there is motion
    assert worst < 0.01


# ------------------------------------------------------------------- costs
class _CostData:
    def __init__(self, ndx, nu):
        self.Lx, self.Lu = np.zeros(ndx), np.zeros(nu)
        self.Lxx, self.Lxu, self.Luu = np.zeros((ndx, ndx)), np.zeros((ndx, nu)), np.zeros((nu, nu))
        self.seen = {}


class _FootHeightCost:
    """0.5 w z_foot² + 0.5 r |u|²: records the kinematics it was given."""

    def __init__(self, h12, w=3.0, r=0.1):
        self.model, self.fid, self.w, self.r = h12.model, h12.frame_id("left_foot"), w, r
        self.nv, self.nu = h12.nv, h12.nu

    def create_data(self):
        return _CostData(2 * self.nv, self.nu)

    def calc(self, cd, x, u, pin_data):
        z = pin_data.oMf[self.fid].translation[2]
        cd.seen["z"], cd.seen["com"], cd.seen["u"] = z, pin_data.com[0].copy(), u
        return 0.5 * self.w * z * z + (0.0 if u is None else 0.5 * self.r * float(u @ u))

    def calc_diff(self, cd, x, u, pin_data):
        jac = pin.getFrameJacobian(self.model, pin_data, self.fid, pin.LOCAL_WORLD_ALIGNED)[2]
        cd.seen["jac"] = jac.copy()
        z = pin_data.oMf[self.fid].translation[2]
        cd.Lx[: self.nv] = self.w * z * jac
        cd.Lxx[: self.nv, : self.nv] = self.w * np.outer(jac, jac)
        if u is not None:
            cd.Lu[:] = self.r * u
            np.fill_diagonal(cd.Luu, self.r)


def test_costs_see_the_kinematics_of_the_knot(h12):
    cost = _FootHeightCost(h12)
    am = IntegratedActionModel.from_robot(h12, costs=cost)
    data = am.create_data()
    rng = np.random.default_rng(5)
    q, v = random_state(h12, rng)
    x, u = np.r_[q, v], q[7:] + 0.1
    ref = h12.model.createData()
    update_kinematics(h12.model, ref, q, v)
    update_kinematics_derivatives(h12.model, ref, q)
    am.calc(data, x, u)
    assert data.cost == pytest.approx(cost.calc(cost.create_data(), x, u, ref))
    np.testing.assert_allclose(data.costs.seen["com"], ref.com[0])
    am.calc_diff(data, x, u)
    np.testing.assert_allclose(data.costs.seen["jac"], pin.getFrameJacobian(h12.model, ref, cost.fid, pin.LOCAL_WORLD_ALIGNED)[2])
    np.testing.assert_allclose(data.Lu, cost.r * u)
    np.testing.assert_allclose(np.diag(data.Luu), cost.r)
    # Gauss-Newton gradient on the manifold: Lx against central differences of the cost.
    st = am.state
    num = np.zeros(st.ndx)
    for i in range(st.ndx):
        e = np.zeros(st.ndx)
        e[i] = EPS
        am.calc(data, st.integrate(x, e), u)
        cp = data.cost
        am.calc(data, st.integrate(x, -e), u)
        num[i] = (cp - data.cost) / (2 * EPS)
    assert rel_err(data.Lx, num) < TOL
    # The knot's contact forces are exposed.
    am.calc(data, x, u)
    assert data.forces.shape == (12,) and np.linalg.norm(data.forces) > 0
    assert data.forces is data.dynamics.lam


def test_terminal_knot_only_evaluates_the_cost(h12):
    cost = _FootHeightCost(h12)
    am = IntegratedActionModel.from_robot(h12, costs=cost)
    data = am.create_data()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    x[2] += 0.1
    am.calc(data, x, None)
    np.testing.assert_array_equal(data.xnext, x)
    assert data.costs.seen["u"] is None
    assert data.cost == pytest.approx(0.5 * cost.w * 0.1**2, rel=1e-6)
    am.calc_diff(data, x, None)
    assert np.linalg.norm(data.Lx) > 0 and not np.any(data.Fx)
    no_cost = IntegratedActionModel.from_robot(h12)
    nd = no_cost.create_data()
    no_cost.calc(nd, x, h12.u_home)
    no_cost.calc_diff(nd, x, h12.u_home)
    assert nd.cost == 0.0 and not np.any(nd.Lx)


def test_control_bounds_follow_the_actuation(h12):
    pd_model = IntegratedActionModel.from_robot(h12)
    np.testing.assert_allclose(pd_model.u_lb, h12.model.lowerPositionLimit[7:])
    tq = IntegratedActionModel.from_robot(h12, actuation="torque")
    np.testing.assert_allclose(tq.u_ub, h12.effort_limit)
    assert pd_model.dt == 0.015 and pd_model.nu == 21


@pytest.mark.parametrize("actuation", ("pd", "torque"))
def test_structured_step_derivatives_match_the_general_path(h12, actuation):
    """The free-flyer block shortcut for Fx/Fu and the binding into a problem's stacked buffers
    give the numbers of the general path on a stand-alone data."""
    from wbc_avoid.solvers import ShootingProblem

    am = IntegratedActionModel.from_robot(h12, actuation=actuation)
    assert am._nbase == 6
    rng = np.random.default_rng(11)
    q, v = random_state(h12, rng)
    x, u = np.r_[q, v], h12.u_home + 0.1 * rng.normal(size=h12.nu)
    fast = am.create_data()
    am.calc(fast, x, u)
    am.calc_diff(fast, x, u)
    am._nbase = None  # general dense path
    try:
        ref = am.create_data()
        am.calc(ref, x, u)
        am.calc_diff(ref, x, u)
    finally:
        am._nbase = 6
    np.testing.assert_allclose(fast.Fx, ref.Fx, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fast.Fu, ref.Fu, rtol=1e-12, atol=1e-12)
    problem = ShootingProblem(x, [am, am], am)
    problem.calc_diff(np.array([x, x, x]), np.array([u, u]))
    d = problem.running_datas[1]
    for name in ("Fx", "Fu", "Lx", "Lu", "Lxx", "Lxu", "Luu"):
        np.testing.assert_allclose(getattr(problem, name)[1], getattr(fast, name), rtol=1e-12, atol=1e-12)
        assert np.shares_memory(getattr(problem, name)[1], getattr(d, name))  # bound, not copied


def _batch_problem(h12, actuation: str, T: int = 5, placement: bool = False):
    """A shooting problem of integrated knots with the library's quadratic costs, at a random trajectory
    (``placement``: plus a foot placement term, a residual the batch evaluates by its own methods)."""
    from wbc_avoid.costs import (
        CoMPositionResidual,
        ControlResidual,
        CostSum,
        CostTerm,
        FramePlacementResidual,
        FrameTranslationResidual,
        Norm,
        NormKind,
        StateResidual,
    )
    from wbc_avoid.solvers import ShootingProblem

    rng = np.random.default_rng(7)
    x0 = np.r_[h12.q_home, np.zeros(h12.nv)]
    quad = Norm(NormKind.QUADRATIC)
    frame = h12.frame_id("torso_link")

    def knot(terminal: bool, w: float):
        am = IntegratedActionModel.from_robot(h12, dt=0.015 + 0.001 * w, actuation=actuation)
        c = CostSum(am.state, am.nu, terminal=terminal)
        c.add(CostTerm("state", StateResidual(am.state, x0, am.nu), quad, 0.1 * w))
        if not terminal:
            c.add(CostTerm("control", ControlResidual(am.nu, rng.normal(size=am.nu), ndx=am.state.ndx), quad, 1e-3 * w))
        c.add(CostTerm("com", CoMPositionResidual(h12.model, rng.normal(size=3), am.nu), quad, 10.0 * w))
        c.add(CostTerm("torso", FrameTranslationResidual(h12.model, frame, rng.normal(size=3), am.nu), quad, 5.0 + w))
        if placement:
            ref = pin.SE3(pin.exp6(rng.normal(scale=0.3, size=6)))
            c.add(CostTerm("foot", FramePlacementResidual(h12.model, h12.frame_id("left_foot"), ref, am.nu), quad, 2.0 * w))
        am.costs = c
        return am

    problem = ShootingProblem(x0, [knot(False, 1.0 + k) for k in range(T)], knot(True, 1.0))
    xs, us = [], []
    for _ in range(T + 1):
        q, v = random_state(h12, rng)
        xs.append(np.r_[q, v])
    for k in range(T):
        us.append(random_control(h12, actuation, xs[k][: h12.model.nq], rng))
    return problem, np.array(xs), np.array(us)


@pytest.mark.parametrize("placement", [False, True])
@pytest.mark.parametrize("actuation", ["torque", "pd"])
def test_batched_problem_derivatives_match_the_per_knot_path(h12, actuation, placement):
    problem, xs, us = _batch_problem(h12, actuation, placement=placement)
    assert problem._batch is not None
    problem.calc(xs, us)
    problem.calc_diff()
    names = ("Fx", "Fu", "Lx", "Lu", "Lxx", "Lxu", "Luu", "da_dx", "da_du", "dforces_dx", "dforces_du")
    batched_F, batched_L = problem.F.copy(), problem.L.copy()  # noqa: N806
    batched = [{n: getattr(d, n).copy() for n in names} for d in problem.running_datas]
    problem.use_batch = False
    problem._diff_valid = False
    problem.calc_diff()
    scale_F, scale_L = max(np.abs(problem.F).max(), 1.0), max(np.abs(problem.L).max(), 1.0)  # noqa: N806
    np.testing.assert_allclose(batched_F, problem.F, rtol=0, atol=1e-12 * scale_F)
    np.testing.assert_allclose(batched_L, problem.L, rtol=0, atol=1e-12 * scale_L)
    for b, d in zip(batched, problem.running_datas, strict=True):
        for n in names:
            np.testing.assert_allclose(b[n], getattr(d, n), rtol=0, atol=1e-12 * max(np.abs(getattr(d, n)).max(), 1.0), err_msg=n)
    # the knot's own calc_diff writes the same numbers into the same (bound) buffers
    m, d = problem.running_models[2], problem.running_datas[2]
    m.calc(d, xs[2], us[2])
    m.calc_diff(d, xs[2], us[2])
    np.testing.assert_allclose(d.Fx, batched[2]["Fx"], rtol=0, atol=1e-12 * scale_F)


def test_batched_problem_falls_back_when_the_costs_change(h12):
    problem, xs, us = _batch_problem(h12, "torque", T=4)
    problem.calc(xs, us)
    problem.running_models[1].costs.set_active("com", False)  # structure differs at one knot: per-knot path
    problem.running_models[3].costs.set_weight("torso", 123.0)
    assert not problem._batch.calc_diff(problem.xs, problem.us)
    problem.calc()
    problem.calc_diff()
    L = problem.L.copy()  # noqa: N806
    problem.use_batch = False
    problem._diff_valid = False
    problem.calc_diff()
    np.testing.assert_array_equal(L, problem.L)
    problem.running_models[1].costs.set_active("com", True)  # batchable again, with the new weight
    problem.use_batch = True
    problem.calc()
    assert problem._batch.cost_batch.prepare()
    problem.calc_diff()
    L = problem.L.copy()  # noqa: N806
    problem.use_batch = False
    problem._diff_valid = False
    problem.calc_diff()
    np.testing.assert_allclose(L, problem.L, rtol=0, atol=1e-12 * np.abs(L).max())


def test_batch_clears_blocks_another_path_wrote(h12):
    """The batch fills only its own blocks of L; after another writer (the per-knot path marks
    itself) it clears all of L once, so no stale entry survives."""
    problem, xs, us = _batch_problem(h12, "pd", T=4)
    problem.calc(xs, us)
    problem.calc_diff()
    clean = problem.L.copy()
    tol = 1e-12 * np.abs(clean).max()
    problem.use_batch = False
    problem._diff_valid = False
    problem.calc_diff()  # the per-knot path marks the batch dirty
    assert problem._batch.cost_batch._dirty
    problem.L[:, 1:, 1:] = 7.0  # a stale dense pattern where the batch writes nothing
    problem.use_batch = True
    problem._diff_valid = False
    problem.calc_diff()
    np.testing.assert_allclose(problem.L, clean, rtol=0, atol=tol)
    problem._diff_valid = False
    problem.calc_diff()  # clean now: only the accumulated diagonals are reset
    np.testing.assert_allclose(problem.L, clean, rtol=0, atol=tol)


def _calc_snapshot(problem):
    """Everything ``calc`` leaves observable: totals, next states, gaps, per-knot and per-term costs."""
    snap = {"cost": problem.cost, "costs": problem.costs.copy(), "xnexts": problem.xnexts.copy(), "fs": problem.fs.copy()}
    datas = [*problem.running_datas, problem.terminal_data]
    snap["knots"] = [
        (d.cost, d.costs.cost, dict(d.costs.values), {n: (td.value, td.cost) for n, td in d.costs.terms.items()}, d.forces.copy())
        for d in datas
    ]
    snap["oMf"] = [np.array([f.homogeneous for f in d.pin_data.oMf]) for d in datas]
    snap["com"] = [(d.pin_data.com[0].copy(), d.pin_data.vcom[0].copy()) for d in datas]
    return snap


def _assert_same_calc(a, b, rtol=1e-14):
    np.testing.assert_allclose(a["costs"], b["costs"], rtol=rtol, atol=0)
    np.testing.assert_allclose(a["cost"], b["cost"], rtol=rtol, atol=0)
    np.testing.assert_array_equal(a["xnexts"], b["xnexts"])
    np.testing.assert_array_equal(a["fs"], b["fs"])
    for ka, kb in zip(a["knots"], b["knots"], strict=True):
        np.testing.assert_allclose(ka[:2], kb[:2], rtol=rtol, atol=0)
        assert ka[2].keys() == kb[2].keys()
        for n in ka[2]:
            np.testing.assert_allclose(ka[2][n], kb[2][n], rtol=rtol, atol=0, err_msg=n)
            np.testing.assert_allclose(ka[3][n], kb[3][n], rtol=rtol, atol=0, err_msg=n)
        np.testing.assert_array_equal(ka[4], kb[4])
    for oa, ob in zip(a["oMf"], b["oMf"], strict=True):
        np.testing.assert_array_equal(oa, ob)
    for ca, cb in zip(a["com"], b["com"], strict=True):
        np.testing.assert_array_equal(ca[0], cb[0])
        np.testing.assert_array_equal(ca[1], cb[1])


def _calc_both(problem, xs, us):
    problem.use_batch = True
    problem.calc(xs, us)
    batched = _calc_snapshot(problem)
    problem.use_batch = False
    problem.calc(xs, us)
    per_knot = _calc_snapshot(problem)
    problem.use_batch = True
    return batched, per_knot


@pytest.mark.parametrize("placement", [False, True])
@pytest.mark.parametrize("actuation", ["torque", "pd"])
def test_batched_problem_calc_matches_the_per_knot_path(h12, actuation, placement):
    problem, xs, us = _batch_problem(h12, actuation, placement=placement)
    assert problem._batch is not None
    batched, per_knot = _calc_both(problem, xs, us)
    _assert_same_calc(batched, per_knot)
    # the knot's own calc gives the same numbers
    m, d = problem.running_models[3], problem.running_datas[3]
    m.calc(d, xs[3], us[3])
    assert d.cost == pytest.approx(batched["costs"][3], rel=1e-14)
    np.testing.assert_array_equal(d.xnext, batched["xnexts"][3])


def test_calc_dynamics_then_calc_costs_is_calc(h12):
    problem, xs, us = _batch_problem(h12, "pd", T=2)
    am = problem.running_models[0]
    d1, d2 = am.create_data(), am.create_data()
    am.calc(d1, xs[0], us[0])
    am.calc(d2, xs[1], us[1])  # another point first: calc_dynamics must leave nothing stale
    am.calc_dynamics(d2, xs[0], us[0])
    np.testing.assert_array_equal(d2.xnext, d1.xnext)
    assert am.calc_costs(d2, xs[0], us[0]) == d1.cost == d2.cost
    tm, td = problem.terminal_model, problem.terminal_model.create_data()
    tm.calc_dynamics(td, xs[1], None)  # terminal: no dynamics, the costs run the kinematics
    np.testing.assert_array_equal(td.xnext, xs[1])
    ref = tm.create_data()
    tm.calc(ref, xs[1], None)
    assert tm.calc_costs(td, xs[1], None) == ref.cost


def _velocity_level_problem(h12, actuation: str):
    """_batch_problem whose CoM residuals are an undeclared subclass (so the costs need the velocity level)."""
    from wbc_avoid.costs import CoMPositionResidual

    class UndeclaredCoM(CoMPositionResidual):
        pass

    problem, xs, us = _batch_problem(h12, actuation, T=3)
    for m in [*problem.running_models, problem.terminal_model]:
        term = m.costs.terms["com"]
        term.residual = UndeclaredCoM(h12.model, term.residual.ref, m.nu)
    problem = type(problem)(problem.x0, problem.running_models, problem.terminal_model)
    return problem, xs, us


@pytest.mark.parametrize("actuation", ["torque", "pd"])
def test_costs_get_the_kinematics_they_declare(h12, actuation):
    """Velocity-level costs see the full kinematics at x (constraintDynamics alone leaves data.v
    elsewhere); position-level costs see the placements, CoM and declared frames at x."""
    model, nq = h12.model, h12.model.nq
    torso = h12.frame_id("torso_link")
    problem, xs, us = _velocity_level_problem(h12, actuation)
    assert problem.running_models[0].costs.kinematic_needs() == ("velocity", None)
    problem.calc(xs, us)
    problem.calc_diff()
    for k, d in enumerate([*problem.running_datas, problem.terminal_data]):
        ref = model.createData()
        pin.forwardKinematics(model, ref, xs[k][:nq], xs[k][nq:])
        pin.centerOfMass(model, ref, xs[k][:nq], xs[k][nq:], False)
        for a, b in zip(d.pin_data.v, ref.v, strict=True):
            np.testing.assert_allclose(a.vector, b.vector, rtol=0, atol=1e-12)
        np.testing.assert_allclose(d.pin_data.vcom[0], ref.vcom[0], rtol=0, atol=1e-12)
    problem, xs, us = _batch_problem(h12, actuation, T=3)
    assert problem.running_models[0].costs.kinematic_needs() == ("position", (torso,))
    problem.calc(xs, us)
    problem.calc_diff()
    for k, d in enumerate([*problem.running_datas, problem.terminal_data]):
        ref = model.createData()
        pin.framesForwardKinematics(model, ref, xs[k][:nq])
        pin.jacobianCenterOfMass(model, ref, xs[k][:nq], False)
        pd = d.pin_data
        for name in ("oMi", "liMi"):
            for a, b in zip(getattr(pd, name), getattr(ref, name), strict=True):
                np.testing.assert_allclose(a.homogeneous, b.homogeneous, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pd.oMf[torso].homogeneous, ref.oMf[torso].homogeneous, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pd.com[0], ref.com[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(pd.Jcom, ref.Jcom, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pd.J, ref.J, rtol=0, atol=1e-12)


@pytest.mark.parametrize("actuation", ["torque", "pd"])
@pytest.mark.parametrize("use_batch", [True, False])
def test_position_level_kinematics_give_the_full_kinematics_numbers(h12, actuation, use_batch):
    """Costs, gaps and derivatives with the position-level shortcut (placements from the contact
    dynamics, declared frames only, Jacobians from those placements) equal those of the full
    kinematics at seeded random trajectories."""
    problem, xs, us = _batch_problem(h12, actuation, T=4)
    problem.use_batch = use_batch
    knots = [*problem.running_models, problem.terminal_model]
    assert all(m.costs.kinematic_needs()[0] == "position" for m in knots)
    names = ("F", "L", "VT", "fs", "costs")

    def snapshot():
        problem.calc(xs, us)
        problem.calc_diff()
        return {n: getattr(problem, n).copy() for n in names}

    problem.calc(xs + 0.01, us)  # elsewhere first: nothing may be stale
    problem.calc_diff()
    fast = snapshot()
    problem.calc(xs + 0.01, us)
    for m in knots:
        m.costs.kinematic_needs = lambda: ("velocity", None)  # instance attribute: the full kinematics
    full = snapshot()
    for n in names:
        np.testing.assert_allclose(fast[n], full[n], rtol=1e-13, atol=1e-13 * max(np.abs(full[n]).max(), 1.0), err_msg=n)


def test_batched_calc_honours_term_edits(h12):
    from wbc_avoid.costs import Norm, NormKind

    problem, xs, us = _batch_problem(h12, "torque", T=4)
    cb = problem._batch.cost_batch
    _assert_same_calc(*_calc_both(problem, xs, us))
    assert cb.prepare()
    costs1 = problem.running_models[1].costs
    costs1.set_weight("torso", 77.0)  # reweight: batched, with the new weight
    b, k = _calc_both(problem, xs, us)
    assert cb.prepare()
    _assert_same_calc(b, k)
    assert b["knots"][1][2]["torso"] == pytest.approx(77.0 * b["knots"][1][3]["torso"][0], rel=1e-15)
    costs1["com"].weight = 3.0  # the setter too
    b, k = _calc_both(problem, xs, us)
    _assert_same_calc(b, k)
    assert b["knots"][1][2]["com"] == pytest.approx(3.0 * b["knots"][1][3]["com"][0], rel=1e-15)
    costs1.set_active("com", False)  # switched off: per-knot path, the term counts 0
    b, k = _calc_both(problem, xs, us)
    assert not cb.prepare()
    _assert_same_calc(b, k)
    assert b["knots"][1][2]["com"] == 0.0
    costs1.set_active("com", True)
    assert cb.prepare()
    norm = problem.running_models[2].costs["state"].norm
    norm_kind = norm.kind
    norm.kind = NormKind.L2  # a norm changed in place (shared by every term of the problem)
    norm.p = 1.0
    try:
        b, k = _calc_both(problem, xs, us)
        assert not cb.prepare()
        _assert_same_calc(b, k)
    finally:
        norm.kind = norm_kind
    assert cb.prepare()
    problem.running_models[0].costs["control"].norm = Norm(NormKind.L2, p=0.5)  # a new norm object
    b, k = _calc_both(problem, xs, us)
    assert not cb.prepare()
    _assert_same_calc(b, k)
    problem.running_models[0].costs["control"].norm = Norm(NormKind.QUADRATIC)
    assert cb.prepare()
    _assert_same_calc(*_calc_both(problem, xs, us))
    removed = problem.running_models[3].costs.remove("torso")  # removed: per-knot path
    b, k = _calc_both(problem, xs, us)
    assert not cb.prepare()
    _assert_same_calc(b, k)
    problem.running_models[3].costs.add(removed)
    assert cb.prepare()
    _assert_same_calc(*_calc_both(problem, xs, us))


def test_solver_with_and_without_the_batch(h12):
    from wbc_avoid.solvers import SolverFDDP

    problem, xs, us = _batch_problem(h12, "torque", T=6)
    x0 = np.r_[h12.q_home, np.zeros(h12.nv)]
    init_xs, init_us = np.tile(x0, (7, 1)), np.zeros((6, h12.nu))
    sols = []
    for use_batch in (True, False):
        problem.use_batch = use_batch
        sols.append(SolverFDDP(problem, th_stop=1e-9, stop_criterion="expected").solve(init_xs, init_us, max_iter=8))
    a, b = sols
    assert a.iterations == b.iterations
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    np.testing.assert_allclose(a.xs, b.xs, rtol=0, atol=1e-9)


def test_position_level_costs_without_contacts(h12):
    """Without contact dynamics (ABA) the position-level kinematics run from q: the same cost and
    derivatives as the full kinematics."""
    from wbc_avoid.costs import CoMPositionResidual, CostSum, CostTerm, FrameTranslationResidual, Norm, NormKind

    am = IntegratedActionModel.from_robot(h12, (), actuation="torque")
    quad = Norm(NormKind.QUADRATIC)
    c = CostSum(am.state, am.nu)
    c.add(CostTerm("com", CoMPositionResidual(h12.model, np.array([0.1, 0.0, 0.9]), am.nu), quad, 3.0))
    c.add(CostTerm("torso", FrameTranslationResidual(h12.model, h12.frame_id("torso_link"), np.zeros(3), am.nu), quad, 2.0))
    am.costs = c
    assert c.kinematic_needs()[0] == "position" and am.nc == 0
    rng = np.random.default_rng(3)
    q, v = random_state(h12, rng)
    x, u = np.r_[q, v], rng.normal(scale=10.0, size=h12.nu)
    fast, full = am.create_data(), am.create_data()
    am.calc(fast, x + 0.0, u)
    am.calc(fast, np.r_[h12.q_home, v], u)  # elsewhere first
    am.calc(fast, x, u)
    am.calc_diff(fast, x, u)
    c.kinematic_needs = lambda: ("velocity", None)
    am.calc(full, x, u)
    am.calc_diff(full, x, u)
    assert fast.cost == pytest.approx(full.cost, rel=1e-13)
    for name in ("Lx", "Lxx", "Fx"):
        np.testing.assert_allclose(getattr(fast, name), getattr(full, name), rtol=0, atol=1e-12 * max(np.abs(getattr(full, name)).max(), 1))


@pytest.mark.parametrize("actuation", ["torque", "pd"])
def test_batched_knot_derivatives_survive_a_later_calc(h12, actuation):
    """The knots' da_dx, da_du, dforces_dx, dforces_du after a batched calc_diff (filled from the
    dynamics' buffers when read, without a chain rule) are those of that calc_diff, also when read
    only after a calc at another trajectory."""
    names = ("da_dx", "da_du", "dforces_dx", "dforces_du")
    problem, xs, us = _batch_problem(h12, actuation, T=3)
    ref, _, _ = _batch_problem(h12, actuation, T=3)
    ref.use_batch = False
    ref.calc(xs, us)
    ref.calc_diff()
    expected = [{n: getattr(d, n).copy() for n in names} for d in ref.running_datas]
    problem.calc(xs, us)
    problem.calc_diff()
    problem.calc(xs + 0.02, us + 1.0)
    for e, d in zip(expected, problem.running_datas, strict=True):
        for n in names:
            np.testing.assert_allclose(getattr(d, n), e[n], rtol=0, atol=1e-12 * max(np.abs(e[n]).max(), 1.0), err_msg=n)


@pytest.mark.parametrize("gaps", [False, True])
def test_forward_pass_fast_loop_matches_the_general_loop(h12, gaps):
    """The solver's branch-free rollout (problem batch, no gap contraction, no bounds) gives the
    trial trajectory and cost of the general per-knot loop."""
    from wbc_avoid.solvers import SolverFDDP

    problem, xs, us = _batch_problem(h12, "torque", T=5)
    x0 = np.r_[h12.q_home, np.zeros(h12.nv)]
    init_xs = np.tile(x0, (6, 1)) if gaps else None
    solver = SolverFDDP(problem)
    solver._init_trajectory(init_xs if gaps else xs, us)
    if not gaps:
        problem.rollout(us, out=problem.xs)
    problem.calc()
    problem.calc_diff()
    assert solver.backward_pass(1e-6) is None
    solver._has_gaps = problem.gap_norm > 0.0
    assert solver._has_gaps == gaps
    for alpha in (1.0, 0.5):
        results = []
        for use_batch in (True, False):
            problem.use_batch = use_batch
            cost = solver.forward_pass(alpha)
            results.append((cost, solver.xs_try.copy(), solver.us_try.copy()))
        (ca, xa, ua), (cb, xb, ub) = results
        assert ca == pytest.approx(cb, rel=1e-13)
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(ua, ub)
    problem.use_batch = True


def test_batched_costs_read_positions_from_views_and_honour_edits(h12, monkeypatch):
    """The batch's CoM / frame positions gathered from views of the Pinocchio datas (one concatenate
    per term) equal those of the per-knot path and of the per-element reads, also after a frame id
    change (the view cache follows the edit) and an in-place edit of a reference."""
    from wbc_avoid.costs.cost_sum import CostSumBatch

    problem, xs, us = _batch_problem(h12, "torque", T=4)
    cb = problem._batch.cost_batch
    _assert_same_calc(*_calc_both(problem, xs, us))
    assert cb._pos_views and all(v[2] is not None for v in cb._pos_views.values())  # the views were used
    torso = problem.running_models[2].costs["torso"].residual
    torso.frame_id = h12.frame_id("left_foot")  # an edit: the cached views of that term are rebuilt
    _assert_same_calc(*_calc_both(problem, xs, us))
    problem.running_models[1].costs["com"].residual.ref[:] += 0.25  # in place: read at every call
    problem.running_models[3].costs["state"].residual.x_ref[-3:] += 0.5
    problem.running_models[0].costs["control"].residual.u_ref[:4] -= 2.0
    batched, per_knot = _calc_both(problem, xs, us)
    _assert_same_calc(batched, per_knot)
    # the per-element fallback (bindings returning copies) gives the same numbers
    monkeypatch.setattr(CostSumBatch, "_position_views", lambda *args: None)
    problem.calc(xs, us)
    _assert_same_calc(_calc_snapshot(problem), batched, rtol=0)


def test_batched_term_values_are_those_of_the_last_calc(h12):
    """The per-term values a batched calc leaves pending (copied on first read) are those of that calc,
    also when read only after a later batched calc, or after a per-knot calc of one knot's costs."""
    problem, xs, us = _batch_problem(h12, "torque", T=4)
    ref, _, _ = _batch_problem(h12, "torque", T=4)
    ref.use_batch = False
    problem.calc(xs, us)
    problem.calc(xs + 0.01, us + 0.5)  # nothing read in between
    ref.calc(xs + 0.01, us + 0.5)
    _assert_same_calc(_calc_snapshot(problem), _calc_snapshot(ref))
    problem.calc(xs, us)
    ref.calc(xs, us)
    # a per-knot calc of knot 2's costs at another point before any read: its values are that calc's
    m, d = problem.running_models[2], problem.running_datas[2]
    mr, dr = ref.running_models[2], ref.running_datas[2]
    for mm, dd in ((m, d), (mr, dr)):
        mm.calc(dd, xs[3], us[3])
    for k, (dd, de) in enumerate(zip(problem.running_datas, ref.running_datas, strict=True)):
        if k == 1:  # the first read resolves: the values (1), a term's value (0), a term's cost (3)
            assert dd.costs.values == pytest.approx(de.costs.values, rel=1e-14)
        for name, td in dd.costs.terms.items():
            te = de.costs.terms[name]
            pair = (td.cost, td.value) if k == 3 else (td.value, td.cost)
            assert pair == pytest.approx((te.cost, te.value) if k == 3 else (te.value, te.cost), rel=1e-14)
        assert dd.costs.values == pytest.approx(de.costs.values, rel=1e-14)
    # an inactive term keeps the value of the calc that had it active, as in the per-knot path
    problem.calc(xs, us)
    ref.calc(xs, us)
    for mm, dd in ((m, d), (mr, dr)):
        mm.costs.set_active("com", False)
        mm.calc(dd, xs[1], us[1])
        mm.costs.set_active("com", True)
    assert d.costs.terms["com"].value == pytest.approx(dr.costs.terms["com"].value, rel=1e-14)
    assert d.costs.values["com"] == 0.0 and d.costs.terms["com"].cost == 0.0


@pytest.mark.parametrize("actuation", ["torque", "pd"])
def test_forward_pass_inlined_dynamics_match_calc_dynamics(h12, actuation, monkeypatch):
    """The rollout's inlined torque-actuated step (the batch's dynamics plan) gives the trial
    trajectory, cost, next states and forces of the loop that calls calc_dynamics; PD knots have no plan."""
    from wbc_avoid.dynamics.integrated import _KnotBatch
    from wbc_avoid.solvers import SolverFDDP

    problem, xs, us = _batch_problem(h12, actuation, T=5)
    assert (problem._batch.dynamics_plan() is not None) == (actuation == "torque")
    solver = SolverFDDP(problem)
    solver._init_trajectory(xs, us)
    problem.rollout(us, out=problem.xs)
    problem.calc()
    problem.calc_diff()
    assert solver.backward_pass(1e-6) is None
    solver._has_gaps = False
    results = []
    for plan in (True, False):
        if not plan:
            monkeypatch.setattr(_KnotBatch, "dynamics_plan", lambda self: None)
        runs = []
        for alpha in (1.0, 0.5):
            cost = solver.forward_pass(alpha)
            datas = [(d.xnext.copy(), d.forces.copy(), d.a.copy(), d.has_forces) for d in problem.running_datas]
            runs.append((cost, solver.xs_try.copy(), solver.us_try.copy(), datas))
        results.append(runs)
    for ra, rb in zip(*results, strict=True):
        assert ra[0] == rb[0]
        np.testing.assert_array_equal(ra[1], rb[1])
        np.testing.assert_array_equal(ra[2], rb[2])
        for da, db in zip(ra[3], rb[3], strict=True):
            for a, b in zip(da[:3], db[:3], strict=True):
                np.testing.assert_array_equal(a, b)
            assert da[3] is db[3] is True


def test_batched_com_jacobians_from_views_match_the_per_element_reads(h12, monkeypatch):
    """The batch's CoM Jacobians gathered from views of the Pinocchio datas equal the per-element
    reads (the fallback when the bindings return copies) and the per-knot path."""
    from wbc_avoid.costs.cost_sum import CostSumBatch

    problem, xs, us = _batch_problem(h12, "pd", T=4)
    problem.calc(xs, us)
    problem.calc_diff()
    assert problem._batch.cost_batch._jcom_cache[1] is not None  # the views were used
    L_views = problem.L.copy()  # noqa: N806
    monkeypatch.setattr(CostSumBatch, "_jcom_views", lambda *args: None)
    problem._diff_valid = False
    problem.calc_diff()
    np.testing.assert_array_equal(problem.L, L_views)
    problem.use_batch = False
    problem._diff_valid = False
    problem.calc_diff()
    np.testing.assert_allclose(problem.L, L_views, rtol=0, atol=1e-12 * max(np.abs(L_views).max(), 1.0))
