"""CostSum: total cost, Gauss–Newton derivatives against finite differences, editing terms by name."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_state

from wbc_avoid import InvalidInputError
from wbc_avoid.costs import (
    CoMPositionResidual,
    ControlResidual,
    CostConfigError,
    CostSum,
    CostTerm,
    FramePlacementResidual,
    FrameTranslationResidual,
    Norm,
    NormKind,
    Residual,
    StateResidual,
)
from wbc_avoid.kinematics import update_kinematics, update_kinematics_derivatives
from wbc_avoid.state import StateMultibody, StateVector

K = NormKind
TOL = 1e-6


def kinematics(model: pin.Model, x: np.ndarray) -> pin.Data:
    data = model.createData()
    update_kinematics(model, data, x[: model.nq], x[model.nq :])
    update_kinematics_derivatives(model, data, x[: model.nq])
    return data


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def sample(h12, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q, v = random_state(h12, rng)
    return np.r_[q, v], h12.u_home + rng.normal(scale=0.3, size=h12.nu)


def h12_sum(h12, state: StateMultibody) -> CostSum:
    """Terms resembling the MJPC task, one norm of each kind."""
    model, nu = h12.model, h12.nu
    x_home = np.r_[h12.q_home, np.zeros(h12.nv)]
    x_home[2] += 0.05
    data = kinematics(model, x_home)
    foot = h12.frame_id("left_foot")
    costs = CostSum(state, nu)
    costs.add(CostTerm("posture", StateResidual(state, x_home, nu), Norm(K.QUADRATIC), 0.03))
    costs.add(CostTerm("control", ControlResidual(nu, h12.u_home, ndx=state.ndx), Norm(K.COSH, 0.3), 0.1))
    costs.add(CostTerm("com", CoMPositionResidual(model, data.com[0].copy(), nu), Norm(K.L2, 0.01), 5.0))
    costs.add(CostTerm("foot", FrameTranslationResidual(model, foot, data.oMf[foot].translation, nu), Norm(K.SMOOTH_ABS, 0.1), 30.0))
    costs.add(
        CostTerm(
            "torso", FramePlacementResidual(model, "torso_link", data.oMf[h12.frame_id("torso_link")], nu), Norm(K.L22, 0.02, 4.0), 10.0
        )
    )
    costs.add(
        CostTerm(
            "hand",
            FrameTranslationResidual(model, "right_elbow_link", np.array([0.3, -0.3, 1.0]), nu),
            Norm(K.SMOOTH_ABS2, 0.2, 4.0),
            0.625,
        )
    )
    costs.add(CostTerm("rect", CoMPositionResidual(model, np.array([0.0, 0.0, 1.2]), nu), Norm(K.RECTIFY, 0.05), 2.0))
    costs.add(CostTerm("power", StateResidual(state, x_home, nu), Norm(K.POWER_LOSS, 3.0), 0.01))
    return costs


@pytest.fixture(scope="module")
def state(h12) -> StateMultibody:
    return StateMultibody(h12.model)


def total_cost(costs: CostSum, model: pin.Model, x: np.ndarray, u: np.ndarray | None) -> float:
    cdata = costs.create_data()
    data = model.createData()
    update_kinematics(model, data, x[: model.nq], x[model.nq :])
    return costs.calc(cdata, x, u, data)


def independent_terms(costs: CostSum, model: pin.Model, x: np.ndarray, u: np.ndarray, h: float = 1e-6):
    """Per active term: weight, r, and Rx, Ru by central differences (not the residuals' calc_diff)."""
    state = costs.state
    out = []
    for term in costs:
        if not term.active:
            continue
        res = term.residual

        def r_at(xx, uu, res=res):
            rd = res.create_data()
            data = model.createData()
            update_kinematics(model, data, xx[: model.nq], xx[model.nq :])
            res.calc(rd, xx, uu, data)
            return rd.r.copy()

        Rx = np.zeros((res.nr, state.ndx))
        for i in range(state.ndx):
            dx = np.zeros(state.ndx)
            dx[i] = h
            Rx[:, i] = (r_at(state.integrate(x, dx), u) - r_at(state.integrate(x, -dx), u)) / (2 * h)
        Ru = np.zeros((res.nr, res.nu))
        for j in range(res.nu):
            du = np.zeros(res.nu)
            du[j] = h
            Ru[:, j] = (r_at(x, u + du) - r_at(x, u - du)) / (2 * h)
        out.append((term, r_at(x, u), Rx, Ru))
    return out


@pytest.mark.parametrize("seed", (0, 1))
def test_cost_and_derivatives(h12, state, seed: int) -> None:
    model = h12.model
    costs = h12_sum(h12, state)
    x, u = sample(h12, seed)
    cdata = costs.create_data()
    data = kinematics(model, x)
    cost = costs.calc(cdata, x, u, data)
    costs.calc_diff(cdata, x, u, data)
    terms = independent_terms(costs, model, x, u)

    # total = sum of weighted terms, each stored by name
    expected = {t.name: t.weight * t.norm.value(r) for t, r, _, _ in terms}
    assert cost == pytest.approx(sum(expected.values()), rel=1e-12)
    assert cdata.cost == cost
    for name, value in expected.items():
        assert cdata.values[name] == pytest.approx(value, rel=1e-9, abs=1e-12)
        assert value > 0.0  # every term contributes: a dropped term would change the total

    # Lx, Lu: finite differences of the total cost
    h = 1e-6
    Lx_fd = np.array(
        [
            (total_cost(costs, model, state.integrate(x, h * e), u) - total_cost(costs, model, state.integrate(x, -h * e), u)) / (2 * h)
            for e in np.eye(state.ndx)
        ]
    )
    Lu_fd = np.array([(total_cost(costs, model, x, u + h * e) - total_cost(costs, model, x, u - h * e)) / (2 * h) for e in np.eye(h12.nu)])
    assert rel_err(cdata.Lx, Lx_fd) <= TOL
    assert rel_err(cdata.Lu, Lu_fd) <= TOL

    # Gauss–Newton Hessians: Σ w Rxᵀ H Rx with FD residual Jacobians
    Lxx = sum(t.weight * Rx.T @ t.norm.evaluate(r)[2] @ Rx for t, r, Rx, _ in terms)
    Lxu = sum(t.weight * Rx.T @ t.norm.evaluate(r)[2] @ Ru for t, r, Rx, Ru in terms)
    Luu = sum(t.weight * Ru.T @ t.norm.evaluate(r)[2] @ Ru for t, r, _, Ru in terms)
    assert rel_err(cdata.Lxx, Lxx) <= TOL
    assert rel_err(cdata.Luu, Luu) <= TOL
    assert np.linalg.norm(cdata.Lxu - Lxu) <= TOL * np.linalg.norm(Lxx)
    assert np.allclose(cdata.Lxx, cdata.Lxx.T)


class LinearResidual(Residual):
    """r = A x + B u + c on a vector state: Gauss–Newton is then the exact Hessian."""

    uses_u = True

    def __init__(self, A: np.ndarray, B: np.ndarray, c: np.ndarray) -> None:
        super().__init__(A.shape[0], A.shape[1], B.shape[1])
        self.A, self.B, self.c = A, B, c

    def calc(self, rdata, x, u, pin_data) -> None:
        rdata.r[:] = self.A @ x + self.B @ u + self.c

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        rdata.Rx[:] = self.A
        rdata.Ru[:] = self.B


def test_full_hessian_of_linear_residuals() -> None:
    """Lxx, Lxu, Luu against differences of Lx, Lu where Gauss–Newton is exact (one norm of each kind)."""
    rng = np.random.default_rng(3)
    nx, nu = 5, 3
    state = StateVector(nx)
    costs = CostSum(state, nu)
    norms = [Norm(K.QUADRATIC), Norm(K.L22, 0.3, 3.0), Norm(K.L2, 0.1), Norm(K.COSH, 0.5), Norm(K.POWER_LOSS, 3.0),
             Norm(K.SMOOTH_ABS, 0.2), Norm(K.SMOOTH_ABS2, 0.2, 4.0), Norm(K.RECTIFY, 0.3)]  # fmt: skip
    for k, norm in enumerate(norms):
        nr = 4
        res = LinearResidual(rng.normal(size=(nr, nx)), rng.normal(size=(nr, nu)), rng.normal(size=nr))
        costs.add(CostTerm(f"t{k}", res, norm, weight=0.5 + k))
    costs.add(CostTerm("null", LinearResidual(rng.normal(size=(1, nx)), rng.normal(size=(1, nu)), np.zeros(1)), Norm(K.NULL), 2.0))
    x, u = rng.normal(size=nx), rng.normal(size=nu)
    cdata = costs.create_data()

    def grads(xx, uu):
        costs.calc(cdata, xx, uu)
        costs.calc_diff(cdata, xx, uu)
        return cdata.Lx.copy(), cdata.Lu.copy()

    Lx, Lu = grads(x, u)
    Lxx, Lxu, Luu = cdata.Lxx.copy(), cdata.Lxu.copy(), cdata.Luu.copy()
    h = 1e-6
    Lxx_fd = np.array([(grads(x + h * e, u)[0] - grads(x - h * e, u)[0]) / (2 * h) for e in np.eye(nx)])  # row i: d Lx / dx_i
    Lux_fd = np.array([(grads(x, u + h * e)[0] - grads(x, u - h * e)[0]) / (2 * h) for e in np.eye(nu)])  # d Lx / du
    Luu_fd = np.array([(grads(x, u + h * e)[1] - grads(x, u - h * e)[1]) / (2 * h) for e in np.eye(nu)])
    assert rel_err(Lxx, Lxx_fd) <= TOL
    assert rel_err(Lxu, Lux_fd.T) <= TOL
    assert rel_err(Luu, Luu_fd) <= TOL
    # and the gradients against the cost
    Lx_fd = np.array([(costs.calc(cdata, x + h * e, u) - costs.calc(cdata, x - h * e, u)) / (2 * h) for e in np.eye(nx)])
    Lu_fd = np.array([(costs.calc(cdata, x, u + h * e) - costs.calc(cdata, x, u - h * e)) / (2 * h) for e in np.eye(nu)])
    assert rel_err(Lx, Lx_fd) <= TOL and rel_err(Lu, Lu_fd) <= TOL


def test_toggle_without_reallocation(h12, state) -> None:
    model = h12.model
    costs = h12_sum(h12, state)
    x, u = sample(h12, 2)
    data = kinematics(model, x)
    cdata = costs.create_data()
    full = costs.calc(cdata, x, u, data)
    costs.calc_diff(cdata, x, u, data)
    foot_cost = cdata.values["foot"]
    Lx_full, Lxx_full = cdata.Lx.copy(), cdata.Lxx.copy()
    arrays = [cdata.Lx, cdata.Lu, cdata.Lxx, cdata.Lxu, cdata.Luu, cdata.terms["foot"].rdata.Rx, cdata.terms["foot"].H]

    costs.set_active("foot", False)
    assert "foot" not in costs.active_names and "foot" in costs
    reduced = costs.calc(cdata, x, u, data)
    costs.calc_diff(cdata, x, u, data)
    assert reduced == pytest.approx(full - foot_cost, rel=1e-12)
    assert cdata.values["foot"] == 0.0
    # the same as a sum built without the term
    other = h12_sum(h12, state)
    other.remove("foot")
    odata = other.create_data()
    assert other.calc(odata, x, u, data) == pytest.approx(reduced, rel=1e-12)
    other.calc_diff(odata, x, u, data)
    assert np.allclose(cdata.Lx, odata.Lx, rtol=1e-12, atol=1e-12) and np.allclose(cdata.Lxx, odata.Lxx, rtol=1e-12, atol=1e-12)
    assert not np.allclose(cdata.Lx, Lx_full)

    costs.set_active("foot", True)
    assert costs.calc(cdata, x, u, data) == pytest.approx(full, rel=1e-12)
    costs.calc_diff(cdata, x, u, data)
    assert np.allclose(cdata.Lx, Lx_full, rtol=1e-12) and np.allclose(cdata.Lxx, Lxx_full, rtol=1e-12)
    now = [cdata.Lx, cdata.Lu, cdata.Lxx, cdata.Lxu, cdata.Luu, cdata.terms["foot"].rdata.Rx, cdata.terms["foot"].H]
    assert all(a is b for a, b in zip(arrays, now, strict=True))

    # reweighting scales the term's contribution
    costs.set_weight("foot", 2 * costs["foot"].weight)
    assert costs.calc(cdata, x, u, data) == pytest.approx(full + foot_cost, rel=1e-12)


def test_add_and_remove_by_name(h12, state) -> None:
    model, nu = h12.model, h12.nu
    costs = h12_sum(h12, state)
    x, u = sample(h12, 4)
    data = kinematics(model, x)
    cdata = costs.create_data()
    full = costs.calc(cdata, x, u, data)
    com_cost = cdata.values["com"]

    term = costs.remove("com")
    assert "com" not in costs and len(costs) == 7
    assert costs.calc(cdata, x, u, data) == pytest.approx(full - com_cost, rel=1e-12)  # old data still works
    with pytest.raises(CostConfigError):
        costs.remove("com")
    with pytest.raises(CostConfigError):
        costs.set_active("com", True)

    costs.add(term)
    assert costs.names[-1] == "com"
    assert costs.calc(cdata, x, u, data) == pytest.approx(full, rel=1e-12)  # same residual object: data matches
    with pytest.raises(CostConfigError):
        costs.add(term)  # duplicate name
    costs.add(CostTerm("extra", CoMPositionResidual(model, np.zeros(3), nu), Norm(K.QUADRATIC), 1.0))
    with pytest.raises(CostConfigError, match="create_data"):
        costs.calc(cdata, x, u, data)  # data predates the new term
    cdata = costs.create_data()
    assert costs.calc(cdata, x, u, data) > full


def test_terminal_knot(h12, state) -> None:
    model, nu = h12.model, h12.nu
    x, _ = sample(h12, 5)
    data = kinematics(model, x)
    control = CostTerm("control", ControlResidual(nu, ndx=state.ndx), Norm(K.QUADRATIC), 1.0)
    terminal = CostSum(state, nu, terminal=True)
    with pytest.raises(CostConfigError):
        terminal.add(control)
    terminal.add(CostTerm("com", CoMPositionResidual(model, np.zeros(3), nu), Norm(K.QUADRATIC), 1.0))
    tdata = terminal.create_data()
    assert terminal.calc(tdata, x, None, data) == pytest.approx(0.5 * data.com[0] @ data.com[0])
    terminal.calc_diff(tdata, x, None, data)
    assert np.allclose(tdata.Lx[: h12.nv], data.Jcom.T @ data.com[0])
    assert not tdata.Lu.any() and not tdata.Lxu.any() and not tdata.Luu.any()

    running = CostSum(state, nu)
    running.add(control)
    rdata = running.create_data()
    with pytest.raises(CostConfigError, match="u is None"):
        running.calc(rdata, x, None, data)
    running.set_active("control", False)
    assert running.calc(rdata, x, None, data) == 0.0


def test_configuration_errors(h12, state) -> None:
    model, nu = h12.model, h12.nu
    com = CoMPositionResidual(model, np.zeros(3), nu)
    with pytest.raises(CostConfigError):
        CostTerm("com", com, Norm(K.NULL), 1.0)  # null norm needs dimension 1
    with pytest.raises(CostConfigError):
        CostTerm("com", com, Norm(K.QUADRATIC), -1.0)
    with pytest.raises(CostConfigError):
        CostTerm("com", com, Norm(K.QUADRATIC), float("nan"))
    with pytest.raises(CostConfigError):
        CostTerm("", com, Norm(K.QUADRATIC), 1.0)
    with pytest.raises(CostConfigError):
        CostTerm("com", com, "quadratic", 1.0)
    with pytest.raises(CostConfigError):
        CostSum(state, nu + 1).add(CostTerm("com", com, Norm(K.QUADRATIC), 1.0))  # nu mismatch
    costs = CostSum(state, nu)
    costs.add(CostTerm("com", com, Norm(K.QUADRATIC), 1.0))
    cdata = costs.create_data()
    x, u = sample(h12, 0)
    with pytest.raises(InvalidInputError):
        costs.calc(cdata, x[:-1], u, kinematics(model, x))
    with pytest.raises(InvalidInputError):
        costs.calc(cdata, x, u[:-1], kinematics(model, x))


class _DenseState(StateResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:  # same Jacobian, through the dense path
        super().calc_diff(rdata, x, u, pin_data)


class _DenseCoM(CoMPositionResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:
        super().calc_diff(rdata, x, u, pin_data)


class _DenseFrame(FrameTranslationResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:
        super().calc_diff(rdata, x, u, pin_data)


class _DenseControl(ControlResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:
        super().calc_diff(rdata, x, u, pin_data)


@pytest.mark.parametrize("terminal", (False, True))
def test_quadratic_fast_paths_match_the_dense_path(h12, state, terminal: bool) -> None:
    """The structured quadratic paths (state, control, q-only residuals) give the dense path's numbers."""
    model, nu = h12.model, h12.nu
    x, u = sample(h12, 7)
    x_ref, _ = sample(h12, 8)
    data = kinematics(model, x)
    fid = h12.frame_id("torso_link")
    quad = Norm(K.QUADRATIC)

    def build(dense: bool) -> CostSum:
        st, com, fr, ctl = (
            (_DenseState, _DenseCoM, _DenseFrame, _DenseControl)
            if dense
            else (StateResidual, CoMPositionResidual, FrameTranslationResidual, ControlResidual)
        )
        costs = CostSum(state, nu, terminal=terminal)
        costs.add(CostTerm("state", st(state, x_ref, nu), quad, 0.3))
        if not terminal:
            costs.add(CostTerm("control", ctl(nu, h12.u_home, ndx=state.ndx), quad, 0.01))
        costs.add(CostTerm("com", com(model, np.array([0.0, 0.1, 0.9]), nu), quad, 50.0))
        costs.add(CostTerm("torso", fr(model, fid, np.array([0.1, 0.0, 1.0]), nu), quad, 20.0))
        costs.add(CostTerm("smooth", com(model, np.zeros(3), nu), Norm(K.SMOOTH_ABS, 0.1), 2.0))
        return costs

    uu = None if terminal else u
    out = []
    for dense in (False, True):
        costs = build(dense)
        cdata = costs.create_data()
        costs.calc(cdata, x, uu, data)
        costs.calc_diff(cdata, x, uu, data)
        out.append((cdata.cost, cdata.Lx.copy(), cdata.Lu.copy(), cdata.Lxx.copy(), cdata.Lxu.copy(), cdata.Luu.copy()))
    (c0, *fast), (c1, *dense) = out
    assert c0 == pytest.approx(c1, rel=1e-14)
    for a, b in zip(fast, dense, strict=True):
        assert rel_err(a, b) <= 1e-12


# ----------------------------------------------------- stacked products vs the dense reference
def dense_reference(costs: CostSum, model: pin.Model, x: np.ndarray, u: np.ndarray | None):
    """Σ w norm(r), Σ w Rxᵀ g, ..., Σ w Rxᵀ H Rx with the dense norm Hessian, term by term on fresh data."""
    ndx, nu = costs.ndx, costs.nu
    data = kinematics(model, x)
    cost, Lx, Lu = 0.0, np.zeros(ndx), np.zeros(nu)
    Lxx, Lxu, Luu = np.zeros((ndx, ndx)), np.zeros((ndx, nu)), np.zeros((nu, nu))
    for term in costs:
        if not term.active:
            continue
        res, w = term.residual, term.weight
        rd = res.create_data()
        res.calc(rd, x, u, data)
        res.calc_diff(rd, x, u, data)
        value, g, H = term.norm.evaluate(rd.r)
        Rx = rd.Rx if res.uses_x else np.zeros((res.nr, ndx))
        Ru = rd.Ru if (res.uses_u and u is not None) else np.zeros((res.nr, nu))
        cost += w * value
        Lx += w * Rx.T @ g
        Lu += w * Ru.T @ g
        Lxx += w * Rx.T @ H @ Rx
        Lxu += w * Rx.T @ H @ Ru
        Luu += w * Ru.T @ H @ Ru
    return cost, Lx, Lu, Lxx, Lxu, Luu


def library_sum(h12, state: StateMultibody, terminal: bool = False) -> tuple[CostSum, list]:
    from wbc_avoid.costs.avoidance import AvoidanceConfig, avoidance_terms
    from wbc_avoid.costs.standing import standing_terms

    costs = CostSum(state, h12.nu, terminal=terminal)
    for t in standing_terms(h12, state.ndx, h12.nu):
        if not (terminal and t.residual.uses_u):
            costs.add(t)
    avoid = avoidance_terms(h12, AvoidanceConfig(sensors="cps+tof"), state.ndx, h12.nu)
    for t in avoid:
        costs.add(t)
    return costs, avoid


def near_state(h12, rng: np.random.Generator) -> np.ndarray:
    q = h12.q_home.copy()
    q[7:] += rng.uniform(-0.2, 0.2, h12.nu)
    return np.r_[q, rng.normal(scale=0.5, size=h12.nv)]


def compare(costs: CostSum, cdata, model, x, u, tol: float = 1e-12) -> None:
    data = kinematics(model, x)
    cost = costs.calc(cdata, x, u, data)
    costs.calc_diff(cdata, x, u, data)
    ref = dense_reference(costs, model, x, u)
    assert cost == pytest.approx(ref[0], rel=1e-13, abs=1e-14)
    scale = max(np.linalg.norm(ref[3]), np.linalg.norm(ref[5]), 1e-12)
    for name, a, b in zip(("Lx", "Lu", "Lxx", "Lxu", "Luu"), (cdata.Lx, cdata.Lu, cdata.Lxx, cdata.Lxu, cdata.Luu), ref[1:], strict=True):
        err = np.linalg.norm(a - b) / max(np.linalg.norm(b), scale if name != "Lx" and name != "Lu" else 1e-12)
        assert err <= tol, f"{name}: {err:.2e}"


@pytest.mark.parametrize("seed", (0, 1, 2))
def test_standing_and_avoidance_match_the_dense_reference(h12, state, seed: int) -> None:
    """The stacked Gauss–Newton products give the term-by-term dense products (standing + CPS/ToF terms)."""
    from conftest import set_obstacle

    model = h12.model
    rng = np.random.default_rng(seed)
    costs, avoid = library_sum(h12, state)
    cdata = costs.create_data()
    x = near_state(h12, rng)
    u = h12.u_home + rng.normal(scale=0.3, size=h12.nu)
    data = kinematics(model, x)
    site = data.oMf[int(h12.cps_frame_ids[rng.integers(len(h12.cps_frame_ids))])].translation
    set_obstacle(avoid, site + rng.normal(size=3) * 0.05 + np.array([0.2, 0.0, 0.0]))
    compare(costs, cdata, model, x, u)
    assert np.any(cdata.terms["cps_proximity"].rdata.Rx), "obstacle out of range: the avoidance rows are not tested"
    # switched off, reweighted, back on: the same data keeps matching
    costs.set_active("balance", False)
    costs.set_active("cps_com_offset", False)
    costs.set_weight("upright", 3.0)
    compare(costs, cdata, model, near_state(h12, rng), u)
    costs.set_active("balance", True)
    costs.set_weight("control", 0.0)
    compare(costs, cdata, model, near_state(h12, rng), u)
    costs.set_active("cps_com_offset", True)
    compare(costs, cdata, model, near_state(h12, rng), u)
    # a removed term no longer counts
    costs.remove("posture")
    compare(costs, cdata, model, near_state(h12, rng), u)


def test_terminal_library_sum_matches_the_dense_reference(h12, state) -> None:
    costs, _ = library_sum(h12, state, terminal=True)
    cdata = costs.create_data()
    rng = np.random.default_rng(5)
    compare(costs, cdata, h12.model, near_state(h12, rng), None)
    assert not cdata.Lu.any() and not cdata.Lxu.any() and not cdata.Luu.any()


def test_all_norms_and_structures_match_the_dense_reference(h12, state) -> None:
    """Every norm on every row group (q-only, full x, x and u, u only), norms changed after create_data."""
    model, nu = h12.model, h12.nu
    rng = np.random.default_rng(11)
    costs = h12_sum(h12, state)  # state (x), control (u), CoM / frames (q only)
    A, B = rng.normal(size=(4, state.ndx)), rng.normal(size=(4, nu))  # noqa: N806

    class Mixed(Residual):
        uses_u = True

        def calc(self, rdata, x, u, pin_data) -> None:
            rdata.r[:] = A @ state.diff(np.r_[h12.q_home, np.zeros(h12.nv)], x) * 0.1 + B @ (u - h12.u_home)

        def calc_diff(self, rdata, x, u, pin_data) -> None:
            rdata.Rx[:] = 0.1 * A @ state.Jdiff(np.r_[h12.q_home, np.zeros(h12.nv)], x)[1]
            rdata.Ru[:] = B

    costs.add(CostTerm("mixed_l2", Mixed(4, state.ndx, nu), Norm(K.L2, 0.3), 0.7))
    costs.add(CostTerm("mixed_l22", Mixed(4, state.ndx, nu), Norm(K.L22, 0.2, 3.0), 0.4))
    costs.add(CostTerm("control_l2", ControlResidual(nu, h12.u_home, ndx=state.ndx), Norm(K.L2, 0.5), 0.2))
    costs.add(CostTerm("state_l22", StateResidual(state, np.r_[h12.q_home, np.zeros(h12.nv)], nu), Norm(K.L22, 0.5, 1.5), 0.3))
    cdata = costs.create_data()
    x, u = sample(h12, 12)
    compare(costs, cdata, model, x, u)
    # norms replaced after the data was made (rank-one parts without a row of their own, and back)
    costs["foot"].norm = Norm(K.L2, 0.05)
    costs["control"].norm = Norm(K.L22, 0.3, 4.0)
    costs["mixed_l2"].norm = Norm(K.QUADRATIC)
    costs["power"].norm = Norm(K.RECTIFY, 0.2)
    compare(costs, cdata, model, x, u)
    costs["mixed_l2"].norm = Norm(K.SMOOTH_ABS2, 0.2, 4.0)
    costs["mixed_l22"].norm = Norm(K.COSH, 0.3)
    compare(costs, cdata, model, *sample(h12, 13))


def test_rdata_jacobians_are_views_of_the_stacked_rows(h12, state) -> None:
    """A residual whose data replaces rdata.Rx (or a data type that is not bound) is copied: same numbers."""
    model, nu = h12.model, h12.nu

    class Rebinding(CoMPositionResidual):
        def calc_diff(self, rdata, x, u, pin_data) -> None:
            rdata.Rx = np.zeros((3, state.ndx))
            rdata.Rx[:, : model.nv] = pin_data.Jcom

    costs = CostSum(state, nu)
    costs.add(CostTerm("com", Rebinding(model, np.array([0.0, 0.0, 1.0]), nu), Norm(K.SMOOTH_ABS, 0.1), 2.0))
    costs.add(CostTerm("state", StateResidual(state, np.r_[h12.q_home, np.zeros(h12.nv)], nu), Norm(K.QUADRATIC), 0.1))
    cdata = costs.create_data()
    x, u = sample(h12, 14)
    compare(costs, cdata, model, x, u)
    compare(costs, cdata, model, *sample(h12, 15))


def test_norm_hessian_of_the_term_data(h12, state) -> None:
    """td.g and td.H hold the norm's gradient and (dense) Hessian at the last calc_diff."""
    model = h12.model
    costs = h12_sum(h12, state)
    cdata = costs.create_data()
    x, u = sample(h12, 16)
    data = kinematics(model, x)
    costs.calc(cdata, x, u, data)
    costs.calc_diff(cdata, x, u, data)
    for term in costs:
        td = cdata.terms[term.name]
        _, g, H = term.norm.evaluate(td.rdata.r)
        assert np.allclose(td.g, g, rtol=1e-12, atol=1e-14)
        assert np.allclose(td.H, H, rtol=1e-12, atol=1e-12 * np.abs(H).max())


def test_kinematic_needs_follow_the_terms(h12, state) -> None:
    """The sum's kinematic level is the highest of its residuals', its frames the union of theirs
    (None once one reads any frame); edits refresh the cached answer."""
    nu, quad = h12.nu, Norm(K.QUADRATIC)
    x_ref = np.r_[h12.q_home, np.zeros(h12.nv)]
    c = CostSum(state, nu)
    assert c.kinematic_needs() == ("none", ())
    c.add(CostTerm("state", StateResidual(state, x_ref, nu), quad, 1.0))
    c.add(CostTerm("control", ControlResidual(nu, ndx=state.ndx), quad, 1.0))
    assert c.kinematic_needs() == ("none", ())
    c.add(CostTerm("com", CoMPositionResidual(h12.model, np.zeros(3), nu), quad, 1.0))
    assert c.kinematic_needs() == ("position", ())
    feet = sorted(h12.frame_id(n) for n in ("left_foot", "right_foot"))
    c.add(CostTerm("lf", FrameTranslationResidual(h12.model, feet[1], np.zeros(3), nu), quad, 1.0))
    c.add(CostTerm("rf", FramePlacementResidual(h12.model, feet[0], pin.SE3.Identity(), nu), quad, 1.0))
    assert c.kinematic_needs() == ("position", tuple(feet))
    c.set_active("lf", False)  # inactive terms still count (their data stays consistent)
    assert c.kinematic_needs() == ("position", tuple(feet))

    class Undeclared(CoMPositionResidual):
        pass

    c.add(CostTerm("other", Undeclared(h12.model, np.zeros(3), nu), quad, 1.0))
    assert c.kinematic_needs() == ("velocity", None) and c.kinematic_level() == "velocity"
    c.remove("other")
    assert c.kinematic_needs() == ("position", tuple(feet))
    c["com"].residual = Undeclared(h12.model, np.zeros(3), nu)
    assert c.kinematic_needs() == ("velocity", None)


def test_kinematic_needs_follow_a_frame_change(h12, state) -> None:
    nu, quad = h12.nu, Norm(K.QUADRATIC)
    c = CostSum(state, nu)
    res = FrameTranslationResidual(h12.model, "left_foot", np.zeros(3), nu)
    c.add(CostTerm("foot", res, quad, 1.0))
    assert c.kinematic_needs() == ("position", (h12.frame_id("left_foot"),))
    res.frame_id = "right_foot"
    assert res.frame_id == h12.frame_id("right_foot")
    assert c.kinematic_needs() == ("position", (h12.frame_id("right_foot"),))
    with pytest.raises(CostConfigError):
        res.frame_id = "no_such_frame"


def test_only_changes_count_as_edits() -> None:
    """Setting a term's weight or activity to its current value is no edit (the batches keep their
    plan: the MPC sets every knot's avoidance activity at every replan); a change is one, of the
    values of every sum that holds the term and of no other. Adding, removing, renaming and
    replacing a residual or norm are structural edits, as is a change of a held residual's frame."""
    state = StateVector(6)
    term = CostTerm("t", ControlResidual(2, ndx=6), Norm(NormKind.QUADRATIC), 2.0)
    a, b, other = CostSum(state, 2), CostSum(state, 2), CostSum(state, 2)
    a.add(term)
    b.add(term)
    start = a.revision
    assert start == (1, 0) and b.revision == (1, 0) and other.revision == (0, 0)
    term.weight = 2.0
    term.active = True
    assert a.revision == start
    term.weight = 3.0
    assert a.revision == b.revision == (1, 1)
    term.active = False
    assert a.revision == b.revision == (1, 2) and other.revision == (0, 0)
    assert term.weight == 3.0 and term.active is False
    term.norm = Norm(NormKind.QUADRATIC)
    assert a.revision == (2, 2)
    old = term.residual
    term.residual = ControlResidual(2, ndx=6)
    assert a.revision == b.revision == (3, 2)
    b.remove("t")
    assert b.revision == (4, 2)
    term.weight = 4.0
    assert a.revision == (3, 3) and b.revision == (4, 2)  # b no longer holds it
    assert not old.__dict__.get("_revisions")  # the replaced residual is unlinked from both sums


def test_an_in_place_norm_edit_is_a_structural_edit() -> None:
    """A norm's kind or parameter changed in place moves the structure count of every sum holding a
    term with that norm (a norm can be shared by many knots' terms), and of no other; a replaced or
    removed term's old norm no longer moves it. Bad values are refused, naming the parameter."""
    state = StateVector(6)
    shared = Norm(NormKind.L2, p=0.5)
    a, b, other = CostSum(state, 2), CostSum(state, 2), CostSum(state, 2)
    a.add(CostTerm("t", ControlResidual(2, ndx=6), shared, 1.0))
    b.add(CostTerm("t", ControlResidual(2, ndx=6), shared, 1.0))
    other.add(CostTerm("t", ControlResidual(2, ndx=6), Norm(NormKind.L2, p=0.5), 1.0))
    assert a.revision == b.revision == other.revision == (1, 0)
    shared.p = 0.7
    assert a.revision == b.revision == (2, 0) and other.revision == (1, 0)
    shared.kind = NormKind.SMOOTH_ABS  # an int or a NormKind
    assert shared.kind is NormKind.SMOOTH_ABS and a.revision == b.revision == (3, 0)
    shared.kind = int(NormKind.L2)
    assert shared.kind is NormKind.L2 and a.revision == (4, 0)
    for bad in ("x", float("nan"), -1.0):
        with pytest.raises(CostConfigError, match="parameter p"):
            shared.p = bad
    assert shared.p == 0.7 and a.revision == (4, 0)  # a refused value is no edit
    a["t"].norm = Norm(NormKind.QUADRATIC)  # a replaced norm: an edit of a only
    assert a.revision == (5, 0) and b.revision == (4, 0)
    shared.p = 0.9
    assert a.revision == (5, 0) and b.revision == (5, 0)  # a no longer holds it
    b.remove("t")
    shared.p = 1.0
    assert b.revision == (6, 0) and not shared._revisions


def test_a_copied_sum_keeps_its_norms_linked() -> None:
    """A deep copy (or a pickle) of a sum links the copied norms to the copy's revision only."""
    import copy
    import pickle

    state = StateVector(6)
    norm = Norm(NormKind.L22, p=0.1, q=3.0)
    a = CostSum(state, 2)
    a.add(CostTerm("t", ControlResidual(2, ndx=6), norm, 1.0))
    for b in (copy.deepcopy(a), pickle.loads(pickle.dumps(a))):
        assert (b["t"].norm.kind, b["t"].norm.p, b["t"].norm.q) == (NormKind.L22, 0.1, 3.0)
        before = a.revision
        b["t"].norm.p = 0.2
        assert a.revision == before and b.revision == (2, 0) and norm.p == 0.1
