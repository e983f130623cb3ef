"""ShootingProblem and the DDP family: exactness on LQ problems, gaps, bounds, failures, budgets."""

from __future__ import annotations

import time
import warnings

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg as sla
from conftest import TickingClock
from scipy.optimize import lsq_linear

from wbc_avoid import InvalidInputError, SolverError
from wbc_avoid.solvers import (
    ActionModel,
    ActionModelLQ,
    ShootingProblem,
    SolverBoxFDDP,
    SolverDDP,
    SolverFDDP,
    StopReason,
    box_qp,
)
from wbc_avoid.state import StateMultibody, StateVector

NX, NU, T = 6, 3, 20


# ---------------------------------------------------------------------- LQ helpers
def lq_problem(seed: int = 0, u_bound: float | None = None, T: int = T, nx: int = NX, nu: int = NU) -> ShootingProblem:  # noqa: N803
    rng = np.random.default_rng(seed)
    running = [ActionModelLQ.random(nx, nu, rng, u_bound=u_bound) for _ in range(T)]
    M = rng.standard_normal((nx, nx))  # noqa: N806
    terminal = ActionModelLQ.terminal(M @ M.T / nx + np.eye(nx), rng.standard_normal(nx))
    return ShootingProblem(rng.standard_normal(nx), running, terminal)


def qp_matrices(p: ShootingProblem):
    """Whole QP in w = [x_0..x_T, u_0..u_{T-1}]: 0.5 wᵀHw + hᵀw s.t. G w = b."""
    T, nx, nu = p.T, p.nx, p.nu  # noqa: N806
    nw = (T + 1) * nx + T * nu
    H, h = np.zeros((nw, nw)), np.zeros(nw)  # noqa: N806
    G, b = np.zeros(((T + 1) * nx, nw)), np.zeros((T + 1) * nx)  # noqa: N806
    xi = lambda k: slice(k * nx, (k + 1) * nx)  # noqa: E731
    ui = lambda k: slice((T + 1) * nx + k * nu, (T + 1) * nx + (k + 1) * nu)  # noqa: E731
    for k, m in enumerate(p.running_models):
        H[xi(k), xi(k)] += m.Q
        H[ui(k), ui(k)] += m.R
        H[xi(k), ui(k)] += m.N
        H[ui(k), xi(k)] += m.N.T
        h[xi(k)] += m.q
        h[ui(k)] += m.r
        G[xi(k + 1), xi(k + 1)] = np.eye(nx)
        G[xi(k + 1), xi(k)] = -m.A
        G[xi(k + 1), ui(k)] = -m.B
        b[xi(k + 1)] = m.c
    H[xi(T), xi(T)] += p.terminal_model.Q
    h[xi(T)] += p.terminal_model.q
    G[xi(0), xi(0)] = np.eye(nx)
    b[xi(0)] = p.x0
    return H, h, G, b


def kkt_solution(p: ShootingProblem) -> tuple[np.ndarray, np.ndarray, float]:
    H, h, G, b = qp_matrices(p)  # noqa: N806
    nw, nc = H.shape[0], G.shape[0]
    kkt = np.block([[H, G.T], [G, np.zeros((nc, nc))]])
    w = sla.solve(kkt, np.r_[-h, b])[:nw]
    nxs = (p.T + 1) * p.nx
    return w[:nxs].reshape(p.T + 1, p.nx), w[nxs:].reshape(p.T, p.nu), float(0.5 * w @ H @ w + h @ w)


def box_qp_solution(p: ShootingProblem) -> tuple[np.ndarray, np.ndarray]:
    """Condensed bound-constrained QP in us solved by bounded least squares (BVLS)."""
    H, h, G, b = qp_matrices(p)  # noqa: N806
    nxs = (p.T + 1) * p.nx
    Gx, Gu = G[:, :nxs], G[:, nxs:]  # noqa: N806
    P = np.vstack([-np.linalg.solve(Gx, Gu), np.eye(p.T * p.nu)])  # noqa: N806
    p0 = np.r_[np.linalg.solve(Gx, b), np.zeros(p.T * p.nu)]
    Hc, gc = P.T @ H @ P, P.T @ (H @ p0 + h)  # noqa: N806
    Lc = np.linalg.cholesky(Hc)  # noqa: N806
    res = lsq_linear(Lc.T, -sla.solve_triangular(Lc, gc, lower=True), bounds=(p.u_lb.ravel(), p.u_ub.ravel()), method="bvls", tol=1e-15)
    u = res.x
    w = P @ u + p0
    return w[:nxs].reshape(p.T + 1, p.nx), u.reshape(p.T, p.nu)


# ---------------------------------------------------------------------- nonlinear models
class Unicycle(ActionModel):
    """x = (px, py, θ), u = (v, ω), Euler step; cost 0.5 wx |x|² + 0.5 wu |u|² (terminal: wT)."""

    def __init__(self, dt: float = 0.1, wx: float = 1.0, wu: float = 0.1, terminal: bool = False) -> None:
        super().__init__(StateVector(3), 2)
        self.dt, self.wx, self.wu, self.is_terminal = dt, wx, wu, terminal

    def calc(self, data, x, u=None):
        if u is None:
            data.xnext[:] = x
            data.cost = 0.5 * self.wx * float(x @ x)
            return
        c, s = np.cos(x[2]), np.sin(x[2])
        data.xnext[:] = x + self.dt * np.array([u[0] * c, u[0] * s, u[1]])
        data.cost = 0.5 * self.wx * float(x @ x) + 0.5 * self.wu * float(u @ u)

    def calc_diff(self, data, x, u=None):
        data.Lx[:] = self.wx * x
        data.Lxx[:] = self.wx * np.eye(3)
        if u is None:
            return
        c, s, dt = np.cos(x[2]), np.sin(x[2]), self.dt
        data.Lu[:] = self.wu * u
        data.Luu[:] = self.wu * np.eye(2)
        data.Fx[:] = np.eye(3)
        data.Fx[0, 2] = -dt * u[0] * s
        data.Fx[1, 2] = dt * u[0] * c
        data.Fu[:] = [[dt * c, 0.0], [dt * s, 0.0], [0.0, dt]]


class Pendulum(ActionModel):
    """Torque-driven pendulum (θ, ω), semi-implicit Euler; swing-up cost to θ = π."""

    def __init__(self, dt: float = 0.05, wu: float = 1e-2, wx: float = 1e-2, u_max: float | None = None) -> None:
        b = None if u_max is None else np.array([u_max])
        super().__init__(StateVector(2), 1, None if b is None else -b, b)
        self.dt, self.wu, self.wx = dt, wu, wx
        self.goal = np.array([np.pi, 0.0])

    def calc(self, data, x, u=None):
        e = x - self.goal
        if u is None:
            data.xnext[:] = x
            data.cost = 50.0 * float(e @ e)
            return
        w = x[1] + self.dt * (u[0] - 9.81 * np.sin(x[0]) - 0.1 * x[1])
        data.xnext[:] = [x[0] + self.dt * w, w]
        data.cost = 0.5 * self.wx * float(e @ e) + 0.5 * self.wu * float(u @ u)

    def calc_diff(self, data, x, u=None):
        e = x - self.goal
        if u is None:
            data.Lx[:] = 100.0 * e
            data.Lxx[:] = 100.0 * np.eye(2)
            return
        dt = self.dt
        data.Lx[:] = self.wx * e
        data.Lxx[:] = self.wx * np.eye(2)
        data.Lu[:] = self.wu * u
        data.Luu[:] = self.wu
        dw = np.array([-dt * 9.81 * np.cos(x[0]), 1.0 - 0.1 * dt])
        data.Fx[1] = dw
        data.Fx[0] = np.array([1.0, 0.0]) + dt * dw
        data.Fu[:, 0] = [dt * dt, dt]


class FloatingBody(ActionModel):
    """A free-flyer body on StateMultibody (nx = 13, ndx = 12): v+ = v + dt a, q+ = q ⊕ dt v+;
    cost 0.5 w |x ⊖ x_ref|² + 0.5 wu |a|² (Gauss–Newton)."""

    def __init__(self, state: StateMultibody, x_ref: np.ndarray, dt: float = 0.1, w: float = 1.0, wu: float = 0.1) -> None:
        super().__init__(state, state.nv)
        self.x_ref, self.dt, self.w, self.wu = x_ref, dt, w, wu

    def calc(self, data, x, u=None):
        st = self.state
        r = st.diff(self.x_ref, x)
        if u is None:
            data.xnext[:] = x
            data.cost = 0.5 * self.w * float(r @ r)
            return
        nq = st.nq
        v1 = x[nq:] + self.dt * u
        data.xnext[:] = np.r_[pin.integrate(st.model, x[:nq], self.dt * v1), v1]
        data.cost = 0.5 * self.w * float(r @ r) + 0.5 * self.wu * float(u @ u)

    def calc_diff(self, data, x, u=None):
        st = self.state
        r = st.diff(self.x_ref, x)
        J = st.Jdiff(self.x_ref, x)[1]  # noqa: N806
        data.Lx[:] = self.w * J.T @ r
        data.Lxx[:] = self.w * J.T @ J
        if u is None:
            return
        nq, nv, dt = st.nq, st.nv, self.dt
        v1 = x[nq:] + dt * u
        dq_q = pin.dIntegrate(st.model, x[:nq], dt * v1, pin.ARG0)
        dq_v = pin.dIntegrate(st.model, x[:nq], dt * v1, pin.ARG1)
        data.Fx[:] = 0.0
        data.Fx[:nv, :nv] = dq_q
        data.Fx[:nv, nv:] = dt * dq_v
        data.Fx[nv:, nv:] = np.eye(nv)
        data.Fu[:nv] = dt * dt * dq_v
        data.Fu[nv:] = dt * np.eye(nv)
        data.Lu[:] = self.wu * u
        data.Luu[:] = self.wu * np.eye(nv)


def free_flyer_state() -> StateMultibody:
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
    model.appendBodyToJoint(jid, pin.Inertia.FromBox(1.0, 0.2, 0.3, 0.4), pin.SE3.Identity())
    return StateMultibody(model)


def unicycle_problem(T: int = 30) -> ShootingProblem:  # noqa: N803
    return ShootingProblem(np.array([-1.0, -1.0, 1.0]), [Unicycle() for _ in range(T)], Unicycle(wx=100.0, terminal=True))


def fd_check(model: ActionModel, x: np.ndarray, u: np.ndarray, eps: float = 1e-6) -> None:
    """The analytical Fx, Fu, Lx, Lu of a test model against central differences."""
    st = model.state
    d, dp, dm = model.create_data(), model.create_data(), model.create_data()
    model.calc(d, x, u)
    model.calc_diff(d, x, u)
    for i in range(st.ndx):
        e = np.zeros(st.ndx)
        e[i] = eps
        model.calc(dp, st.integrate(x, e), u)
        model.calc(dm, st.integrate(x, -e), u)
        dx = st.diff(dm.xnext, dp.xnext) / (2 * eps)
        np.testing.assert_allclose(d.Fx[:, i], dx, atol=1e-6)
        np.testing.assert_allclose(d.Lx[i], (dp.cost - dm.cost) / (2 * eps), atol=1e-6)
    for i in range(model.nu):
        e = np.zeros(model.nu)
        e[i] = eps
        model.calc(dp, x, u + e)
        model.calc(dm, x, u - e)
        np.testing.assert_allclose(d.Fu[:, i], st.diff(dm.xnext, dp.xnext) / (2 * eps), atol=1e-6)
        np.testing.assert_allclose(d.Lu[i], (dp.cost - dm.cost) / (2 * eps), atol=1e-6)


# ---------------------------------------------------------------------- problem
def test_problem_gaps_rollout_shift():
    p = lq_problem()
    rng = np.random.default_rng(1)
    xs, us = rng.standard_normal((T + 1, NX)), rng.standard_normal((T, NU))
    cost = p.calc(xs, us)
    m = p.running_models
    expected = sum(
        0.5 * x @ mk.Q @ x + 0.5 * u @ mk.R @ u + x @ mk.N @ u + mk.q @ x + mk.r @ u for x, u, mk in zip(xs, us, m, strict=False)
    )
    expected += 0.5 * xs[T] @ p.terminal_model.Q @ xs[T] + p.terminal_model.q @ xs[T]
    assert cost == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(p.fs[0], p.x0 - xs[0])  # Crocoddyl's convention: fs[k+1] = xnext_k ⊖ xs[k+1]
    for k in range(T):
        np.testing.assert_allclose(p.fs[k + 1], m[k].A @ xs[k] + m[k].B @ us[k] + m[k].c - xs[k + 1], atol=1e-12)
    p.calc_diff()
    np.testing.assert_array_equal(p.Fx[3], m[3].A)
    np.testing.assert_array_equal(p.Fu[3], m[3].B)
    np.testing.assert_array_equal(p.L[3, 1 + NX :, 1 : 1 + NX], m[3].N.T)  # symmetric homogeneous blocks
    np.testing.assert_array_equal(p.F[3, 1:, 0], p.fs[4])

    xr = p.rollout(us)
    p.calc(xr, us)
    assert p.gap_norm < 1e-12
    buffers = (p.xs, p.us)
    p.shift(2)
    assert p.xs is buffers[0] and p.us is buffers[1]
    np.testing.assert_array_equal(p.xs[: T - 1], xr[2:])
    np.testing.assert_array_equal(p.xs[T - 1 :], np.tile(xr[T], (2, 1)))
    np.testing.assert_array_equal(p.us[: T - 2], us[2:])
    np.testing.assert_array_equal(p.us[T - 2 :], np.tile(us[T - 1], (2, 1)))
    x0 = p.x0
    p.x0 = np.ones(NX)
    assert p.x0 is x0 and np.all(x0 == 1.0)


# ---------------------------------------------------------------------- LQ exactness
@pytest.mark.parametrize("solver_cls", [SolverDDP, SolverFDDP, SolverBoxFDDP])
def test_lq_one_iteration_exact(solver_cls):
    p = lq_problem()
    xs_ref, us_ref, cost_ref = kkt_solution(p)
    sol = solver_cls(p).solve(max_iter=10)
    assert sol.converged and sol.stop_reason is StopReason.CONVERGED
    assert sol.iterations == 2  # one full Newton step, then the stopping criterion confirms it
    assert sol.history[0].step == 1.0 and sol.history[1].step == 0.0
    assert sol.history[1].stop < 1e-12
    assert sol.history[0].expected == pytest.approx(sol.history[0].actual, rel=1e-10)  # exact model on LQ
    np.testing.assert_allclose(sol.xs, xs_ref, atol=1e-8)
    np.testing.assert_allclose(sol.us, us_ref, atol=1e-8)
    assert sol.cost == pytest.approx(cost_ref, rel=1e-10)
    assert sol.gains_current and sol.K.shape == (T, NU, NX) and sol.k.shape == (T, NU)
    assert np.abs(sol.k).max() < 1e-8


def test_lq_feedback_gains_are_the_optimal_policy():
    """For LQ the optimal policy is affine: u = us + K (x - xs) rolls out the optimum from another x0."""
    p = lq_problem()
    sol = SolverFDDP(p).solve()
    p.x0 = p.x0 + np.random.default_rng(3).standard_normal(NX)
    xs_ref, us_ref, _ = kkt_solution(p)
    x = p.x0.copy()
    for t, m in enumerate(p.running_models):
        u = sol.control(t, x)
        np.testing.assert_allclose(u, us_ref[t], atol=1e-7)
        x = m.A @ x + m.B @ u + m.c


def test_fddp_lq_infeasible_warm_start():
    p = lq_problem()
    xs_ref, us_ref, _ = kkt_solution(p)
    rng = np.random.default_rng(7)
    init_xs, init_us = 3.0 * rng.standard_normal((T + 1, NX)), rng.standard_normal((T, NU))
    p.calc(init_xs, init_us)
    assert p.gap_norm > 0.1
    sol = SolverFDDP(p).solve(init_xs, init_us)
    assert sol.converged and sol.iterations == 2 and sol.gap_norm == 0.0
    np.testing.assert_allclose(sol.xs, xs_ref, atol=1e-8)
    np.testing.assert_allclose(sol.us, us_ref, atol=1e-8)

    # with a partial first step the gaps contract by (1 - α) and the model stays exact
    solver = SolverFDDP(p, alphas=[0.5])
    sol = solver.solve(init_xs, init_us, max_iter=1)
    p.calc(init_xs, init_us)
    assert sol.gap_norm == pytest.approx(0.5 * p.gap_norm, rel=1e-9)
    assert sol.history[0].expected == pytest.approx(sol.history[0].actual, rel=1e-9, abs=1e-9)
    sol = solver.solve(max_iter=100)  # resumes from the stored trajectory
    assert sol.converged
    np.testing.assert_allclose(sol.us, us_ref, atol=1e-6)


# ---------------------------------------------------------------------- nonlinear
def test_nonlinear_models_derivatives():
    rng = np.random.default_rng(0)
    fd_check(Unicycle(), rng.standard_normal(3), rng.standard_normal(2))
    fd_check(Pendulum(), rng.standard_normal(2), rng.standard_normal(1))
    st = free_flyer_state()
    x = np.r_[random_pose(rng), rng.standard_normal(6)]
    fd_check(FloatingBody(st, st.zero()), x, rng.standard_normal(6))


@pytest.mark.parametrize("solver_cls", [SolverDDP, SolverFDDP])
def test_nonlinear_unicycle_monotone(solver_cls):
    p = unicycle_problem()
    sol = solver_cls(p).solve(max_iter=50)
    assert sol.converged
    costs = [p.calc(p.rollout(np.zeros((p.T, 2))), np.zeros((p.T, 2)))] + [e.cost for e in sol.history]
    assert np.all(np.diff(costs) <= 1e-12), costs
    assert costs[-1] < 0.5 * costs[0]
    assert sol.gap_norm < 1e-12
    assert np.linalg.norm(sol.xs[-1]) < 0.1


def test_nonlinear_pendulum_ddp_fddp_agree():
    T_ = 60  # noqa: N806
    sols = []
    for cls in (SolverDDP, SolverFDDP):
        p = ShootingProblem(np.zeros(2), [Pendulum() for _ in range(T_)], Pendulum())
        sol = cls(p).solve(max_iter=200)
        assert sol.converged, (cls, sol.stop_reason, sol.iterations)
        costs = [e.cost for e in sol.history]
        assert np.all(np.diff(costs) <= 1e-10)
        assert abs(sol.xs[-1, 0] - np.pi) < 0.1
        sols.append(sol)
    np.testing.assert_allclose(sols[0].us, sols[1].us, atol=1e-5)


def random_pose(rng: np.random.Generator, max_angle: float = 2.0) -> np.ndarray:
    """Free-flyer configuration (position in [-1, 1]^3, rotation of at most max_angle rad) from a numpy generator."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, max_angle)
    return np.r_[rng.uniform(-1.0, 1.0, 3), np.sin(angle / 2) * axis, np.cos(angle / 2)]


def test_fddp_manifold_infeasible_warm_start():
    st = free_flyer_state()
    rng = np.random.default_rng(4)
    x_ref = np.r_[random_pose(rng), np.zeros(6)]
    T_ = 25  # noqa: N806
    running = [FloatingBody(st, x_ref) for _ in range(T_)]
    terminal = FloatingBody(st, x_ref, w=100.0)
    x0 = st.zero()
    init_xs = np.array([np.r_[random_pose(rng, 1.0), 0.3 * rng.standard_normal(6)] for _ in range(T_ + 1)])
    p = ShootingProblem(x0, running, terminal)
    sol = SolverFDDP(p, th_stop=1e-14).solve(init_xs, np.zeros((T_, 6)), max_iter=100)
    assert sol.converged and sol.gap_norm <= 1e-9
    p2 = ShootingProblem(x0, running, terminal)
    ref = SolverDDP(p2, th_stop=1e-14).solve(max_iter=100)
    assert ref.converged
    np.testing.assert_allclose(sol.us, ref.us, atol=1e-6)
    assert np.linalg.norm(st.diff(x_ref, sol.xs[-1])) < 0.1 * np.linalg.norm(st.diff(x_ref, x0))


@pytest.mark.parametrize("alpha", [0.5, 0.25])
def test_fddp_manifold_partial_step_contracts_the_gaps(alpha):
    """The line-search rollout on a StateMultibody (the robot MPC's path) with gaps and α < 1 is
    Crocoddyl's: x[0] = xs[0] ⊕ α f[0], u = us + K [α, x ⊖ xs], x[t+1] = f(x[t], u[t]) ⊕ (α - 1) f[t+1];
    written here with pin.integrate / difference from the initial guess (not the solver's code),
    and the trial's own gaps are (1 - α) times the initial ones."""
    st = free_flyer_state()
    model, nq, nv = st.model, st.nq, st.nv
    rng = np.random.default_rng(9)
    x_ref = np.r_[random_pose(rng), np.zeros(6)]
    T_ = 8  # noqa: N806
    running = [FloatingBody(st, x_ref) for _ in range(T_)]
    terminal = FloatingBody(st, x_ref, w=10.0)
    x0 = np.r_[random_pose(rng), 0.2 * rng.standard_normal(6)]
    init_xs = np.array([np.r_[random_pose(rng, 1.0), 0.3 * rng.standard_normal(6)] for _ in range(T_ + 1)])
    init_us = 0.5 * rng.standard_normal((T_, 6))
    p = ShootingProblem(x0, running, terminal)
    solver = SolverFDDP(p, alphas=[alpha])
    sol = solver.solve(init_xs.copy(), init_us.copy(), max_iter=1)  # one backward pass, one trial at α
    assert sol.history[0].step == alpha  # accepted: the solution is the trial
    KK = solver.KK.copy()  # noqa: N806

    def plus(x, dx):
        return np.r_[pin.integrate(model, x[:nq], dx[:nv]), x[nq:] + dx[nv:]]

    def minus(x_from, x_to):
        return np.r_[pin.difference(model, x_from[:nq], x_to[:nq]), x_to[nq:] - x_from[nq:]]

    def step(x, u):
        d = running[0].create_data()
        running[0].calc(d, x, u)
        return d.xnext.copy(), d.cost

    gaps = [minus(init_xs[0], x0)] + [minus(init_xs[t + 1], step(init_xs[t], init_us[t])[0]) for t in range(T_)]
    assert min(np.abs(f).max() for f in gaps) > 0.05  # every knot has a gap
    xs, us, cost = [plus(init_xs[0], alpha * gaps[0])], [], 0.0
    for t in range(T_):
        us.append(init_us[t] + KK[t] @ np.r_[alpha, minus(init_xs[t], xs[t])])
        xnext, c = step(xs[t], us[t])
        cost += c
        xs.append(plus(xnext, (alpha - 1.0) * gaps[t + 1]))
    td = terminal.create_data()
    terminal.calc(td, xs[-1])
    cost += td.cost
    np.testing.assert_allclose(solver.xs_try, np.array(xs), atol=1e-12)
    np.testing.assert_allclose(solver.us_try, np.array(us), atol=1e-12)
    assert sol.cost == pytest.approx(cost, rel=1e-12)
    p.calc(solver.xs_try, solver.us_try)
    np.testing.assert_allclose(p.fs, (1.0 - alpha) * np.array(gaps), atol=1e-12)


# ---------------------------------------------------------------------- bounds
def test_box_qp_against_bvls():
    rng = np.random.default_rng(5)
    for _ in range(20):
        n = int(rng.integers(1, 12))
        M = rng.standard_normal((n, n))  # noqa: N806
        H = M @ M.T + 0.1 * np.eye(n)  # noqa: N806
        q = 3.0 * rng.standard_normal(n)
        lb, ub = -rng.uniform(0.0, 1.0, n), rng.uniform(0.0, 1.0, n)
        x, free, fac = box_qp(H, q, lb, ub, rng.standard_normal(n))
        L = np.linalg.cholesky(H)  # noqa: N806
        ref = lsq_linear(L.T, -sla.solve_triangular(L, q, lower=True), bounds=(lb, ub), method="bvls", tol=1e-15).x
        np.testing.assert_allclose(x, ref, atol=1e-9)
        assert np.all(x >= lb) and np.all(x <= ub)
        if fac is not None:
            assert fac.shape == (free.sum(), free.sum())


def test_boxfddp_matches_bound_constrained_qp():
    bound = 0.4
    p = lq_problem(seed=2, u_bound=bound)
    _, us_free, _ = kkt_solution(p)
    assert np.abs(us_free).max() > 1.5 * bound  # the unconstrained optimum violates the bounds
    xs_ref, us_ref = box_qp_solution(p)
    rng = np.random.default_rng(0)
    sol = SolverBoxFDDP(p).solve(rng.standard_normal((T + 1, NX)), 2.0 * rng.standard_normal((T, NU)), max_iter=100)
    assert sol.converged, sol.stop_reason
    assert np.all(sol.us >= p.u_lb) and np.all(sol.us <= p.u_ub)
    np.testing.assert_allclose(sol.us, us_ref, atol=1e-5)
    np.testing.assert_allclose(sol.xs, xs_ref, atol=1e-5)
    clamped = np.isclose(np.abs(sol.us), bound)
    assert clamped.any() and np.all(sol.K[clamped] == 0.0)  # no feedback through a clamped control


def test_boxfddp_interior_steps_skip_the_box_qp(monkeypatch):
    """Where a knot's unconstrained Newton step lies inside its box, the box solver takes it without
    the projected-Newton QP: with loose bounds it returns the unconstrained optimum and the DDP gains
    (no control clamped), calling box_qp only while the iterate's steps leave the box."""
    import wbc_avoid.solvers.ddp as ddp

    p = lq_problem(seed=2, u_bound=100.0)
    xs_free, us_free, _ = kkt_solution(p)
    calls = []
    real = ddp.box_qp
    monkeypatch.setattr(ddp, "box_qp", lambda *a, **k: calls.append(1) or real(*a, **k))
    sol = SolverBoxFDDP(p).solve(max_iter=10)
    assert sol.converged
    assert not calls  # every step of this LQ problem is interior
    np.testing.assert_allclose(sol.us, us_free, atol=1e-8)
    np.testing.assert_allclose(sol.xs, xs_free, atol=1e-8)
    ref = SolverFDDP(lq_problem(seed=2)).solve(max_iter=10)
    np.testing.assert_allclose(sol.K, ref.K, rtol=1e-9, atol=1e-10)
    # a box the free optimum leaves: the QP runs (and gives the BVLS solution, test above)
    p = lq_problem(seed=2, u_bound=0.4)
    SolverBoxFDDP(p).solve(max_iter=10)
    assert calls


@pytest.mark.parametrize("criterion", ["decrement", "gradient", "expected"])
def test_stop_criteria_box_lq(criterion):
    p = lq_problem(seed=2, u_bound=0.4)
    _, us_ref = box_qp_solution(p)
    sol = SolverBoxFDDP(p, stop_criterion=criterion, th_stop=1e-12).solve(max_iter=100)
    assert sol.converged and sol.stop <= 1e-12
    np.testing.assert_allclose(sol.us, us_ref, atol=1e-6)
    with pytest.raises(ValueError):
        SolverFDDP(p, stop_criterion="nope")


def test_expected_stop_criterion_is_half_the_decrement_when_feasible():
    """Crocoddyl 2.x/3.x's criterion max(|f|, |g + h/2|): half the Newton decrement -Σ Quᵀk at a
    feasible iterate (unregularised: h = -g), and at least the gap norm otherwise."""
    p = lq_problem(seed=3)
    s = SolverFDDP(p, stop_criterion="expected")
    p.calc(p.rollout(p.us), p.us)  # feasible
    p.calc_diff()
    assert s.backward_pass(0.0) is None
    dec = float(-np.einsum("ti,ti->", s.Qu, s.k))
    assert s.stopping_criterion() == pytest.approx(0.5 * dec, rel=1e-9)
    p.xs[3] += 0.1  # a gap
    p.calc()
    p.calc_diff()
    assert s.backward_pass(0.0) is None
    assert s.stopping_criterion() >= p.gap_norm > 0.0


def test_boxfddp_nonlinear_bounds_respected():
    T_ = 60  # noqa: N806
    p = ShootingProblem(np.zeros(2), [Pendulum(u_max=3.0) for _ in range(T_)], Pendulum())
    solver = SolverBoxFDDP(p)
    seen = []
    solver.callbacks.append(lambda e: seen.append(np.abs(solver.us).max()))
    sol = solver.solve(max_iter=200)
    assert sol.converged, sol.stop_reason
    assert np.abs(sol.us).max() <= 3.0 and max(seen) <= 3.0
    assert np.isclose(np.abs(sol.us).max(), 3.0)  # the torque limit is active for the swing-up


# ---------------------------------------------------------------------- failures and budgets
class CopiedLQ(ActionModelLQ):
    """An LQ knot with the matrices of ``base`` (subclasses alter its calc)."""

    def __init__(self, base: ActionModelLQ) -> None:
        super().__init__(base.A, base.B, base.Q, base.R, base.N, base.c, base.q, base.r)


class NaNModel(CopiedLQ):
    def __init__(self, base: ActionModelLQ, where: str) -> None:
        super().__init__(base)
        self.where = where

    def calc(self, data, x, u=None):
        super().calc(data, x, u)
        if self.where == "calc":
            data.cost = np.nan
        elif self.where == "xnext":
            data.xnext[0] = np.inf

    def calc_diff(self, data, x, u=None):
        super().calc_diff(data, x, u)
        if self.where == "diff":
            data.Fu[0, 0] = np.nan


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("where", ["calc", "xnext", "diff"])
@pytest.mark.parametrize("solver_cls", [SolverDDP, SolverFDDP, SolverBoxFDDP])
def test_nan_model_raises(where, solver_cls):
    p0 = lq_problem()
    running = list(p0.running_models)
    running[7] = NaNModel(running[7], where)
    p = ShootingProblem(p0.x0, running, p0.terminal_model)
    with pytest.raises(SolverError):
        solver_cls(p).solve()


class BlowUpModel(CopiedLQ):
    """An LQ knot whose next state overflows to 1e200 when |u| exceeds a threshold."""

    def __init__(self, base: ActionModelLQ, u_max: float) -> None:
        super().__init__(base)
        self.u_max = u_max

    def calc(self, data, x, u=None):
        super().calc(data, x, u)
        if u is not None and np.abs(u).max() > self.u_max:
            data.xnext[:] = 1e200  # the next knot's quadratic cost overflows to inf


@pytest.mark.parametrize("solver_cls", [SolverDDP, SolverFDDP, SolverBoxFDDP])
def test_diverging_trial_is_rejected_without_warnings(solver_cls):
    """A line-search trial whose rollout overflows is rejected quietly; a shorter step is taken."""
    p0 = lq_problem()
    u_star = solver_cls(p0).solve().us[3]
    running = list(p0.running_models)
    running[3] = BlowUpModel(running[3], 0.75 * np.abs(u_star).max())
    p = ShootingProblem(p0.x0, running, p0.terminal_model)
    solver = solver_cls(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = solver.solve(max_iter=1)
    assert 0.0 < sol.history[0].step < 1.0  # α = 1 diverged and was rejected
    assert np.all(np.isfinite(sol.us)) and np.isfinite(sol.cost)


def test_not_positive_definite_raises():
    p0 = lq_problem()
    m = p0.running_models[4]
    running = list(p0.running_models)
    running[4] = ActionModelLQ(m.A, m.B, m.Q, -10.0 * np.eye(NU), c=m.c)
    p = ShootingProblem(p0.x0, running, p0.terminal_model)
    with pytest.raises(SolverError, match="positive definite"):
        SolverFDDP(p, reg_max=1e-3).solve()


def test_max_iter_time_budget_callbacks():
    entries = []
    p = unicycle_problem()
    solver = SolverFDDP(p, callbacks=[entries.append])
    sol = solver.solve(max_iter=2)
    assert sol.stop_reason is StopReason.MAX_ITER and not sol.converged and sol.iterations == 2
    assert [e.iteration for e in entries] == [0, 1] and len(sol.history) == 2
    assert all(e.step > 0 and e.time >= e.duration > 0 for e in entries)

    entries.clear()
    sol = solver.solve(init_us=np.zeros((p.T, 2)), init_xs=p.rollout(np.zeros((p.T, 2))), max_iter=100)
    assert sol.converged and len(entries) == sol.iterations == len(sol.history)
    assert np.all(np.diff([e.time for e in entries]) > 0)

    sol = solver.solve(time_budget=0.0)
    assert sol.stop_reason is StopReason.TIME_BUDGET and sol.iterations == 0

    solver.callbacks.append(lambda e: e.iteration == 0)
    sol = solver.solve(init_xs=p.rollout(np.zeros((p.T, 2))), init_us=np.zeros((p.T, 2)))
    assert sol.stop_reason is StopReason.CALLBACK and sol.iterations == 1


def test_time_budget_stops_the_solve(monkeypatch):
    p = ShootingProblem(np.array([-1.0, -1.0, 1.0]), [Unicycle() for _ in range(30)], Unicycle(wx=100.0))
    clock = TickingClock(1e-3)
    monkeypatch.setattr(time, "perf_counter", clock)  # the solver reads time.perf_counter
    sol = SolverDDP(p).solve(max_iter=1000, time_budget=0.03)
    assert sol.stop_reason is StopReason.TIME_BUDGET and not sol.converged
    assert 1 <= sol.iterations < 30  # each iteration reads the clock several times
    assert 0.03 <= sol.time_total < 0.03 + 0.02  # stopped at the first check past the budget
    assert np.all(np.isfinite(sol.us))
    # without the budget the same problem converges: the stop above is the budget's
    monkeypatch.setattr(time, "perf_counter", TickingClock(0.0))
    assert SolverDDP(p).solve(max_iter=1000).stop_reason is StopReason.CONVERGED


def test_mpc_warm_start_with_shift():
    p = unicycle_problem(T=30)
    solver = SolverFDDP(p)
    sol = solver.solve(max_iter=100)
    assert sol.converged
    n_cold = sol.iterations
    x1 = sol.xs[1].copy()
    p.x0 = x1 + 1e-3
    p.shift()
    sol = solver.solve(max_iter=100)  # warm start from the shifted stored trajectory (infeasible at x0)
    assert sol.converged and sol.iterations < n_cold


def test_regularisation_options_still_converge():
    for kw in ({"reg_vxx": True, "reg_init": 1e-3}, {"reg_init": 1.0, "reg_min": 1e-9}):
        p = unicycle_problem()
        sol = SolverFDDP(p, **kw).solve(max_iter=100)
        assert sol.converged, kw
        assert sol.history[0].reg == kw["reg_init"] and sol.history[-1].reg < kw["reg_init"]


# ---------------------------------------------------------------------- real-time iteration
def _manifold_mpc_problem(seed: int, box: bool) -> tuple[ShootingProblem, np.ndarray, np.ndarray, np.ndarray]:
    """A free-flyer problem (gaps, a manifold state, optionally bounds), an infeasible warm start
    and a second initial state."""
    st = free_flyer_state()
    rng = np.random.default_rng(seed)
    x_ref = np.r_[random_pose(rng), np.zeros(6)]
    running = [FloatingBody(st, x_ref) for _ in range(12)]
    p = ShootingProblem(np.r_[random_pose(rng), 0.2 * rng.standard_normal(6)], running, FloatingBody(st, x_ref, w=10.0))
    if box:
        p.u_lb[:], p.u_ub[:] = -0.3, 0.3
    xs = np.array([np.r_[random_pose(rng, 1.0), 0.3 * rng.standard_normal(6)] for _ in range(p.T + 1)])
    us = 0.2 * rng.standard_normal((p.T, 6))
    return p, xs, us, np.r_[random_pose(rng), 0.2 * rng.standard_normal(6)]


@pytest.mark.parametrize("solver_cls", [SolverFDDP, SolverBoxFDDP])
@pytest.mark.parametrize("iterations", [1, 3])
def test_prepared_solve_equals_the_plain_solve_from_the_new_state(solver_cls, iterations):
    """prepare() at one x0, update_x0 to another, solve(prepared=True): bit for bit the solve from
    the other x0 (no knot, no derivative and no backward pass reads x0; only fs[0] does)."""
    plain, xs, us, x1 = _manifold_mpc_problem(3, box=solver_cls is SolverBoxFDDP)
    plain.set_x0(x1)
    ref = solver_cls(plain, reg_init=1e-3, reg_vxx=True).solve(xs.copy(), us.copy(), max_iter=iterations)
    p, _, _, _ = _manifold_mpc_problem(3, box=solver_cls is SolverBoxFDDP)
    solver = solver_cls(p, reg_init=1e-3, reg_vxx=True)
    solver.prepare(xs.copy(), us.copy())
    assert p.evaluated and p.differentiated
    p.update_x0(x1)
    assert p.evaluated and p.differentiated
    np.testing.assert_array_equal(p.fs[0], plain.state.diff(xs[0], x1))
    sol = solver.solve(max_iter=iterations, prepared=True)
    assert sol.iterations == ref.iterations == iterations
    for name in ("xs", "us", "K", "k"):
        np.testing.assert_array_equal(getattr(sol, name), getattr(ref, name), err_msg=name)
    assert sol.cost == ref.cost and [e.cost for e in sol.history] == [e.cost for e in ref.history]


def test_prepared_solve_refuses_a_problem_changed_since():
    p, xs, us, x1 = _manifold_mpc_problem(4, box=False)
    solver = SolverFDDP(p)
    with pytest.raises(InvalidInputError, match="needs prepare"):
        solver.solve(max_iter=1, prepared=True)  # never prepared
    solver.prepare(xs, us)
    p.set_x0(x1)  # invalidates the evaluations, unlike update_x0
    with pytest.raises(InvalidInputError, match="needs prepare"):
        solver.solve(max_iter=1, prepared=True)
    solver.prepare(xs, us)
    with pytest.raises(InvalidInputError, match="init_xs and init_us"):
        solver.solve(xs, us, max_iter=1, prepared=True)
    solver.prepare(xs, us)
    solver.solve(max_iter=1, prepared=True)
    with pytest.raises(InvalidInputError, match="needs prepare"):  # one preparation serves one solve
        solver.solve(max_iter=1, prepared=True)


@pytest.mark.parametrize("solver_cls", [SolverFDDP, SolverBoxFDDP])
def test_prepared_iterations_then_the_last_line_search_are_the_whole_solve(solver_cls):
    """prepare(iterations=3), then solve(prepared=True, max_iter=1) at the same x0: bit for bit
    three iterations of a plain solve, counted and logged as three; a changed x0 changes only the
    last iteration (the first two ran at the old one)."""
    box = solver_cls is SolverBoxFDDP
    plain, xs, us, x1 = _manifold_mpc_problem(5, box=box)
    ref = solver_cls(plain, reg_init=1e-3, reg_vxx=True).solve(xs.copy(), us.copy(), max_iter=3)
    p, _, _, _ = _manifold_mpc_problem(5, box=box)
    solver = solver_cls(p, reg_init=1e-3, reg_vxx=True)
    solver.prepare(xs.copy(), us.copy(), iterations=3)
    sol = solver.solve(max_iter=1, prepared=True)
    assert sol.iterations == ref.iterations == 3 and [e.iteration for e in sol.history] == [0, 1, 2]
    for name in ("xs", "us", "K", "k"):
        np.testing.assert_array_equal(getattr(sol, name), getattr(ref, name), err_msg=name)
    assert [e.cost for e in sol.history] == [e.cost for e in ref.history] and sol.reg == ref.reg
    solver.prepare(xs.copy(), us.copy(), iterations=3)
    p.update_x0(x1)
    moved = solver.solve(max_iter=1, prepared=True)
    assert [e.cost for e in moved.history[:2]] == [e.cost for e in ref.history[:2]]
    assert not np.array_equal(moved.us, ref.us)
    for bad in (0, 1.0, True, "2"):
        with pytest.raises(InvalidInputError, match="iterations"):
            solver.prepare(iterations=bad)


# ---------------------------------------------------------------------- knot parameters
class _TargetLQ(ActionModelLQ):
    """An LQ knot that reads a knot parameter ``target`` (nx): its cost is 0.5 (x - t)ᵀQ(x - t) + ...,
    through its linear term q = -Q t."""

    @property
    def knot_parameters(self):
        return {"target": self.state.nx}

    def _set_knot_parameter(self, name, value):
        self.target = np.array(value, dtype=float)
        self.q[:] = -self.Q @ self.target


def _target_problem(seed: int = 0, skip: int = 2) -> ShootingProblem:
    """A random LQ problem whose knots read ``target``, except running knot ``skip``."""
    rng = np.random.default_rng(seed)
    running = []
    for k in range(T):
        m = ActionModelLQ.random(NX, NU, rng)
        if k != skip:
            m.__class__ = _TargetLQ
        running.append(m)
    M = rng.standard_normal((NX, NX))  # noqa: N806
    terminal = _TargetLQ(np.eye(NX), np.zeros((NX, 0)), M @ M.T / NX + np.eye(NX), np.zeros((0, 0)))
    return ShootingProblem(rng.standard_normal(NX), running, terminal)


def test_knot_parameters_reach_their_knots_and_void_the_evaluations():
    """Row k of the values goes to knot k (row T to the terminal knot), a knot that does not read the
    parameter keeps its own cost, and the evaluations and a preparation are void after it: the solve
    then equals a fresh one on the same numbers."""
    p = _target_problem()
    assert p.knot_parameters == {"target": NX}
    values = np.random.default_rng(1).normal(size=(T + 1, NX))
    q_skipped = p.running_models[2].q.copy()
    solver = SolverFDDP(p)
    solver.prepare(iterations=1)
    assert p.evaluated and p.differentiated
    p.set_knot_parameter("target", values)
    assert not p.evaluated and not p.differentiated
    for k, m in enumerate((*p.running_models, p.terminal_model)):
        if k == 2:
            assert not hasattr(m, "target")
            np.testing.assert_array_equal(m.q, q_skipped)
        else:
            np.testing.assert_array_equal(m.target, values[k])
    with pytest.raises(InvalidInputError, match="needs prepare"):
        solver.solve(max_iter=1, prepared=True)
    xs, us, cost = kkt_solution(p)  # the LQ optimum with the new linear terms
    sol = SolverFDDP(p).solve(max_iter=3)
    np.testing.assert_allclose(sol.xs, xs, atol=1e-8)
    assert sol.cost == pytest.approx(cost, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(
    ("name", "values", "match"),
    [
        ("goal", np.zeros((T + 1, NX)), "no knot reads the knot parameter 'goal'"),
        ("target", np.zeros((T, NX)), r"must have shape \(21, 6\), got \(20, 6\)"),
        ("target", np.zeros(NX), r"must have shape \(21, 6\), got \(6,\)"),
        ("target", np.where(np.arange(T + 1)[:, None] == 5, np.nan, np.zeros((T + 1, NX))), r"values at knots \[5\] are not finite"),
        ("target", "near", "array of numbers"),
    ],
)
def test_bad_knot_parameters_are_refused_before_any_knot_is_touched(name, values, match):
    p = _target_problem()
    p.set_knot_parameter("target", np.ones((T + 1, NX)))
    p.calc()
    with pytest.raises(InvalidInputError, match=match):
        p.set_knot_parameter(name, values)
    assert p.evaluated  # nothing changed
    for k, m in enumerate((*p.running_models, p.terminal_model)):
        if k != 2:
            np.testing.assert_array_equal(m.target, np.ones(NX))
    with pytest.raises(InvalidInputError, match="reads no knot parameter 'target'"):
        p.running_models[2].set_knot_parameter("target", np.ones(NX))


# ---------------------------------------------------------------------- swapping a knot's model
def test_set_model_swaps_a_knot_and_takes_its_data_up_again():
    """A knot's model replaced (running and terminal) gives the problem built with that model list:
    the same cost, bounds and solution; the evaluations and a preparation are void after it; a
    model that comes back takes up its own data; wrong knots and sizes are refused, nothing changed."""
    p = lq_problem(seed=3, u_bound=0.5)
    rng = np.random.default_rng(4)
    other = ActionModelLQ.random(NX, NU, rng, u_bound=0.2)
    end = ActionModelLQ.terminal(2.0 * np.eye(NX), rng.standard_normal(NX))
    first, first_data, first_end = p.running_models[7], p.running_datas[7], p.terminal_model
    solver = SolverBoxFDDP(p)
    solver.prepare(iterations=1)
    p.set_model(7, other)
    p.set_model(T, end)
    assert not p.evaluated and not p.differentiated
    with pytest.raises(InvalidInputError, match="needs prepare"):
        solver.solve(max_iter=1, prepared=True)
    models = list(p.running_models)
    assert models[7] is other and p.terminal_model is end and p.running_datas[7] is not first_data
    np.testing.assert_array_equal(p.u_lb[7], -0.2)
    fresh = ShootingProblem(p.x0, models, end)
    assert p.calc() == pytest.approx(fresh.calc(), rel=1e-12)
    a = SolverBoxFDDP(p).solve(max_iter=20)
    b = SolverBoxFDDP(fresh).solve(max_iter=20)
    np.testing.assert_allclose(a.xs, b.xs, atol=1e-10)
    np.testing.assert_allclose(a.us, b.us, atol=1e-10)
    p.set_model(7, first)
    p.set_model(T, first_end)
    assert p.running_datas[7] is first_data  # taken up again
    np.testing.assert_array_equal(p.u_lb[7], first.u_lb)
    p.calc()
    for k, bad, match in (
        (T + 1, other, r"knot must be an int in \[0, 20\]"),
        (True, other, "knot must be an int"),
        (3, "model", "must be an ActionModel"),
        (3, ActionModelLQ.random(NX + 1, NU, rng), r"\(nx, ndx, nu\) = \(7, 7, 3\)"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            p.set_model(k, bad)
    assert p.evaluated  # nothing changed
