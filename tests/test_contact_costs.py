"""Contact-force features and the contact wrench cone cost: values, derivatives (per knot and batched), signs."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import random_state

from wbc_avoid.costs import CostConfigError, CostSum, CostTerm, Norm, NormKind, StateResidual
from wbc_avoid.costs.contact_costs import (
    SOLE_HALF_LENGTH,
    SOLE_HALF_WIDTH,
    ContactForces,
    ContactWrenchCone,
    contact_terms,
    wrench_cone_matrix,
)
from wbc_avoid.costs.features import KNOT_ATTR, CenterOfMass, FeatureGroup
from wbc_avoid.costs.symbolic import SymbolicResidual
from wbc_avoid.dynamics import IntegratedActionModel
from wbc_avoid.dynamics import integrated as integrated_module
from wbc_avoid.solvers.problem import ShootingProblem

EPS = 1e-6
TOL = 1e-5


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))  # relative, no floor


def random_point(h12, actuation: str, rng: np.random.Generator):
    q, v = random_state(h12, rng)
    u = q[7:] + rng.normal(scale=0.2, size=h12.nu) if actuation == "pd" else rng.normal(scale=40.0, size=h12.nu)
    return np.r_[q, v], u


def central_fd(am, data, x, u, read):
    """Central differences of read(data) (after am.calc) w.r.t. the tangent of x and w.r.t. u."""
    st = am.state

    def f(xx, uu):
        am.calc(data, xx, uu)
        return np.array(read(data), dtype=float, copy=True)

    jx = np.stack([(f(st.integrate(x, e), u) - f(st.integrate(x, -e), u)) / (2 * EPS) for e in EPS * np.eye(st.ndx)], axis=1)
    ju = np.stack([(f(x, u + e) - f(x, u - e)) / (2 * EPS) for e in EPS * np.eye(am.nu)], axis=1)
    am.calc(data, x, u)
    return jx, ju


def with_costs(h12, terms, actuation: str = "pd", frames=None) -> IntegratedActionModel:
    am = IntegratedActionModel.from_robot(h12, frames, actuation=actuation)
    cs = CostSum(am.state, am.nu)
    for t in terms:
        cs.add(t)
    am.costs = cs
    return am


def test_sole_constants_and_hook_name_match(h12):
    for side in ("left", "right"):
        geom = h12.mj_model.geom(f"{side}_foot_sole")
        np.testing.assert_allclose(geom.size[:2], [SOLE_HALF_LENGTH, SOLE_HALF_WIDTH])
        site = h12.mj_model.site(f"{side}_foot")  # the sole frame: centre of the box's bottom face
        np.testing.assert_allclose(site.pos, geom.pos - np.array([0.0, 0.0, geom.size[2]]), atol=1e-12)
    assert KNOT_ATTR == integrated_module.KNOT_ATTR


# ------------------------------------------------------------------ force feature
@pytest.mark.parametrize("actuation", ["pd", "torque"])
def test_force_feature_matches_knot_forces_and_central_differences(h12, actuation):
    am = IntegratedActionModel.from_robot(h12, actuation=actuation)
    data = am.create_data()
    pd, model, ndx, nu = data.pin_data, h12.model, am.state.ndx, am.nu
    # one foot, and both feet in the reverse of the contact order (gathered rows)
    feats = [
        ContactForces("l", model, "left_foot"),
        ContactForces("r", model, "right_foot"),
        ContactForces("rl", model, ["right_foot", "left_foot"]),
    ]
    rows = [np.arange(6), np.arange(6, 12), np.r_[np.arange(6, 12), np.arange(6)]]
    rng = np.random.default_rng(7 if actuation == "pd" else 8)
    worst_x = worst_u = 0.0
    for _ in range(2):
        x, u = random_point(h12, actuation, rng)
        am.calc(data, x, u)
        assert np.linalg.norm(data.forces[:6]) > 10.0 and np.linalg.norm(data.forces[6:]) > 10.0
        for f, r in zip(feats, rows, strict=True):
            out = np.zeros(f.size)
            f.value(pd, x, out)
            np.testing.assert_array_equal(out, data.forces[r])
        am.calc_diff(data, x, u)
        analytic = []
        for f in feats:
            jx, ju = np.zeros((f.size, ndx)), np.zeros((f.size, nu))
            f.jacobian(pd, x, jx)
            f.jacobian_u(pd, x, ju)
            analytic.append((jx, ju))
        fx, fu = central_fd(am, data, x, u, lambda d: d.forces)
        for (jx, ju), r in zip(analytic, rows, strict=True):
            worst_x = max(worst_x, rel_err(jx, fx[r]))
            worst_u = max(worst_u, rel_err(ju, fu[r]))
    print(f"{actuation}: force feature Jacobian rel. errors vs central FD: x {worst_x:.2e}, u {worst_u:.2e}")
    assert worst_x < TOL and worst_u < TOL


# ------------------------------------------------------------------ wrench cone residual
def _residual_fd_errors(am, data, x, u):
    """Worst relative errors of every term's Rx, Ru and of Lx, Lu against central differences."""
    am.calc(data, x, u)
    am.calc_diff(data, x, u)
    names = list(data.costs.terms)
    analytic = {n: (data.costs.terms[n].rdata.Rx.copy(), data.costs.terms[n].rdata.Ru.copy()) for n in names}
    lx, lu = data.Lx.copy(), data.Lu.copy()
    errs = {}
    for n in names:
        fx, fu = central_fd(am, data, x, u, lambda d, n=n: d.costs.terms[n].rdata.r)
        errs[n] = (rel_err(analytic[n][0], fx), rel_err(analytic[n][1], fu))
    cx, cu = central_fd(am, data, x, u, lambda d: [d.cost])
    errs["L"] = (rel_err(lx, cx[0]), rel_err(lu, cu[0]))
    return errs


@pytest.mark.parametrize("actuation", ["pd", "torque"])
def test_wrench_cone_derivatives_through_the_knot(h12, actuation):
    am = with_costs(h12, contact_terms(h12, weight=3.0, p=0.05, per_foot=actuation == "pd"), actuation)
    data = am.create_data()
    rng = np.random.default_rng(11 if actuation == "pd" else 12)
    worst = 0.0
    for _ in range(2):
        x, u = random_point(h12, actuation, rng)
        errs = _residual_fd_errors(am, data, x, u)
        assert any(np.any(td.rdata.r > 0) for td in data.costs.terms.values())  # some rows active
        worst = max(worst, max(max(e) for e in errs.values()))
    print(f"{actuation}: wrench cone Rx/Ru/Lx/Lu worst rel. error vs central FD {worst:.2e}")
    assert worst < TOL


def test_group_and_control_expression_combine_in_ru(h12):
    """A grouped residual mixing a u-feature, an x-feature and u itself: r keyed by (x, u), Ru = dg/du + J Phi_u."""
    model = h12.model
    forces, com = ContactForces("w", model, ["left_foot", "right_foot"]), CenterOfMass("com", model)
    group = FeatureGroup([com, forces])

    def expression(phi, p, u):
        w = phi["w"]
        return ca.vertcat(w[2] * phi["com"][0] + 0.01 * u[0] * w[8], w[3] - 0.1 * u[1] ** 2, phi["com"][2] * u[2])

    ndx, nu = 2 * h12.nv, h12.nu
    res = SymbolicResidual("mixed_u", [forces, com], expression, None, ndx, nu, uses_u=True, group=group)
    assert res.uses_u
    am = with_costs(h12, [CostTerm("mixed", res, Norm(NormKind.QUADRATIC), 1.0)])
    data = am.create_data()
    rng = np.random.default_rng(3)
    x, u = random_point(h12, "pd", rng)
    am.calc(data, x, u)
    r1 = data.costs.terms["mixed"].rdata.r.copy()
    am.calc(data, x, u + 0.3)  # same x, new u: the group must not serve the old forces
    r2 = data.costs.terms["mixed"].rdata.r.copy()
    assert np.abs(r1 - r2).max() > 1e-3
    errs = _residual_fd_errors(am, data, x, u)
    assert max(max(e) for e in errs.values()) < TOL, errs


def test_problem_stacked_derivatives_match_per_knot(h12):
    """ShootingProblem.calc_diff (batched when the batch takes these costs, else per knot) against knot-by-knot calc_diff."""
    T = 3
    rng = np.random.default_rng(5)

    def knot():
        am = IntegratedActionModel.from_robot(h12)
        cs = CostSum(am.state, am.nu)
        for t in contact_terms(h12, am.state.ndx, am.nu, p=0.05):
            cs.add(t)
        cs.add(CostTerm("state", StateResidual(am.state, np.r_[h12.q_home, np.zeros(h12.nv)], am.nu), Norm(NormKind.QUADRATIC), 1.0))
        am.costs = cs
        return am

    running = [knot() for _ in range(T)]
    terminal = IntegratedActionModel.from_robot(h12)
    tc = CostSum(terminal.state, terminal.nu, terminal=True)
    tc.add(
        CostTerm("state", StateResidual(terminal.state, np.r_[h12.q_home, np.zeros(h12.nv)], terminal.nu), Norm(NormKind.QUADRATIC), 1.0)
    )
    terminal.costs = tc
    x0 = np.r_[h12.q_home, np.zeros(h12.nv)]
    problem = ShootingProblem(x0, running, terminal)
    xs = np.array([random_point(h12, "pd", rng)[0] for _ in range(T + 1)])
    us = np.array([xs[k, 7 : h12.nq] + rng.normal(scale=0.2, size=h12.nu) for k in range(T)])
    problem.calc(xs, us)
    problem.calc_diff()
    ndx = problem.ndx
    for k, m in enumerate(running):
        d = m.create_data()
        m.calc(d, xs[k], us[k])
        m.calc_diff(d, xs[k], us[k])
        assert any(np.any(td.rdata.r > 0) for td in d.costs.terms.values())
        for name in ("Lx", "Lu", "Lxx", "Lxu", "Luu", "Fx", "Fu"):
            np.testing.assert_allclose(
                getattr(problem, name)[k], getattr(d, name), rtol=1e-10, atol=1e-9 * (1 + np.abs(getattr(d, name)).max())
            )
        np.testing.assert_allclose(problem.L[k, 1 + ndx :, 1 : 1 + ndx], d.Lxu.T, rtol=1e-10, atol=1e-8)


class _StubCostBatch:
    """Residual calc_diff inside the knot batch (as a CostSumBatch would run them), no products."""

    def __init__(self, knot_terms):
        self.knot_terms = knot_terms

    def prepare(self):
        return True

    def finish(self):
        pass


def test_knot_batch_fills_forces_before_the_costs(h12):
    """The batched calc_diff path: force-cost residual Jacobians equal the per-knot path's."""
    T = 3
    running = [with_costs(h12, contact_terms(h12, p=0.05, per_foot=True)) for _ in range(T)]
    terminal = IntegratedActionModel.from_robot(h12)
    rng = np.random.default_rng(9)
    problem = ShootingProblem(np.r_[h12.q_home, np.zeros(h12.nv)], running, terminal)
    datas = problem.running_datas
    knot_terms = [[(t.residual, d.costs.terms[t.name].rdata) for t in m.costs] for m, d in zip(running, datas, strict=True)]
    batch = integrated_module._KnotBatch(running, datas, problem.F, problem.L, _StubCostBatch(knot_terms))
    xs = np.array([random_point(h12, "pd", rng)[0] for _ in range(T + 1)])
    us = np.array([xs[k, 7 : h12.nq] + rng.normal(scale=0.2, size=h12.nu) for k in range(T)])
    problem.calc(xs, us)
    assert batch.calc_diff(xs, us)
    for k, (m, d) in enumerate(zip(running, datas, strict=True)):
        ref = m.create_data()
        m.calc(ref, xs[k], us[k])
        m.calc_diff(ref, xs[k], us[k])
        np.testing.assert_allclose(d.dforces_dx, ref.dforces_dx, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(d.dforces_du, ref.dforces_du, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(problem.Fx[k], ref.Fx, rtol=1e-12, atol=1e-9)
        for res, rd in knot_terms[k]:
            rref = ref.costs.terms[res.name].rdata
            np.testing.assert_allclose(rd.Rx, rref.Rx, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(rd.Ru, rref.Ru, rtol=1e-12, atol=1e-12)
            assert np.abs(rd.Ru).max() > 0.0


# ------------------------------------------------------------------ values and signs
@pytest.mark.parametrize("per_foot", [False, True])
def test_home_standing_is_inside_the_cone(h12, per_foot):
    terms = contact_terms(h12, per_foot=per_foot)
    names = ["contact_wrench_cone_left_foot", "contact_wrench_cone_right_foot"] if per_foot else ["contact_wrench_cone"]
    assert [t.name for t in terms] == names
    am = with_costs(h12, terms)
    data = am.create_data()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    for _ in range(2):  # the first knot, and a knot 1 s later holding the home targets
        am.calc(data, x, h12.u_home)
        for name, td in data.costs.terms.items():
            assert td.rdata.r.shape == ((17,) if per_foot else (34,))
            assert td.rdata.r.max() < -0.1, (name, td.rdata.r)
            assert td.cost < 1e-6
        for _ in range(66):
            am.calc(data, x, h12.u_home)
            x = data.xnext.copy()


def _wrench_at(point, force):
    """Wrench about the sole frame origin of a point force at ``point`` (sole frame)."""
    return np.r_[force, np.cross(point, force)]


class _Knot:
    """Stand-in for a knot's data carrying a chosen wrench."""

    def __init__(self, h12, w_left):
        self.contact_frames = tuple(int(f) for f in h12.foot_frame_ids)
        self.has_forces = True
        self.forces = np.r_[w_left, 0.0, 0.0, 300.0, 0.0, 0.0, 0.0]


def _cone(h12, w_left, yaw=True):
    res = ContactWrenchCone("cwc_test", h12.model, "left_foot", 2 * h12.nv, h12.nu, yaw=yaw, force_scale=2.0)
    pd = h12.model.createData()
    setattr(pd, KNOT_ATTR, _Knot(h12, w_left))
    rd = res.create_data()
    res.calc(rd, np.zeros(h12.nq + h12.nv), np.zeros(h12.nu), pd)
    return rd.r.copy()


def test_wrenches_outside_the_cone_have_positive_rows_with_the_right_sign(h12):
    X, Y, mu, fz = SOLE_HALF_LENGTH, SOLE_HALF_WIDTH, 0.7, 300.0  # noqa: N806
    A, b = wrench_cone_matrix(mu, X, Y)  # noqa: N806
    # pulling up: unilateral row = (f_min - f_z) / scale
    r = _cone(h12, np.array([0.0, 0.0, -100.0, 0.0, 0.0, 0.0]))
    assert r[0] == pytest.approx(50.0) and np.all(r[1:5] > 0)
    # CoP 3.5 cm beyond the toe / the heel / the outer edge; slipping forward
    cases = [
        (_wrench_at([X + 0.035, 0.0, 0.0], [0.0, 0.0, fz]), 8, fz * (X + 0.035) / X - fz),
        (_wrench_at([-X - 0.035, 0.0, 0.0], [0.0, 0.0, fz]), 7, fz * (X + 0.035) / X - fz),
        (_wrench_at([0.0, Y + 0.01, 0.0], [0.0, 0.0, fz]), 5, fz * (Y + 0.01) / Y - fz),
        (_wrench_at([0.0, 0.0, 0.0], [0.8 * fz, 0.0, fz]), 1, 0.1 * fz),
        (_wrench_at([0.0, 0.0, 0.0], [0.0, -0.8 * fz, fz]), 4, 0.1 * fz),
    ]
    for w, row, expected in cases:
        r = _cone(h12, w)
        np.testing.assert_allclose(r, (A @ w - b) / 2.0, atol=1e-10)
        assert r[row] == pytest.approx(expected / 2.0)
        assert np.argmax(r) == row and np.sum(r[:9] > 0) == 1, (row, r)
    # yaw torque beyond mu (X + Y) f_z: only the upper yaw rows (13-16) become positive
    r = _cone(h12, np.array([0.0, 0.0, fz, 0.0, 0.0, 1.1 * mu * (X + Y) * fz]))
    assert np.all(r[13:] > 0) and np.all(r[:13] < 0)
    r = _cone(h12, np.array([0.0, 0.0, fz, 0.0, 0.0, -1.1 * mu * (X + Y) * fz]))
    assert np.all(r[9:13] > 0) and np.all(r[:9] < 0) and np.all(r[13:] < 0)
    assert _cone(h12, np.array([0.0, 0.0, fz, 0.0, 0.0, 0.0]), yaw=False).shape == (9,)


def test_wrenches_of_forces_in_the_corner_pyramids_are_inside(h12):
    """Any sum of point forces on the sole, each in its friction pyramid, satisfies every row (yaw included)."""
    X, Y, mu = SOLE_HALF_LENGTH, SOLE_HALF_WIDTH, 0.7  # noqa: N806
    A, b = wrench_cone_matrix(mu, X, Y)  # noqa: N806
    rng = np.random.default_rng(2)
    worst = -np.inf
    for _ in range(2000):
        w = np.zeros(6)
        for _ in range(rng.integers(1, 5)):
            p = np.r_[rng.uniform([-X, -Y], [X, Y]), 0.0]
            if rng.random() < 0.5:  # corners and edges, where the bounds are tight
                p[:2] = np.sign(p[:2]) * [X, Y]
            fz = rng.uniform(0.0, 200.0)
            w += _wrench_at(p, [mu * fz * rng.uniform(-1, 1), mu * fz * rng.choice([-1.0, 1.0]), fz])
        worst = max(worst, float((A @ w - b).max() / max(w[2], 1.0)))
    assert worst < 1e-12
    # ... and the bounds are reached: the pure yaw torque of opposite tangential forces at the corners
    corners = [np.array([sx * X, sy * Y, 0.0]) for sx in (-1, 1) for sy in (-1, 1)]
    w = sum(_wrench_at(c, [-mu * 100.0 * c[1] / Y, mu * 100.0 * c[0] / X, 100.0]) for c in corners)
    assert (A @ w - b).max() == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------------ misuse
def test_terminal_and_foreign_use_raise_clear_errors(h12):
    terms = contact_terms(h12)
    am = IntegratedActionModel.from_robot(h12)
    with pytest.raises(CostConfigError, match="uses u"):
        CostSum(am.state, am.nu, terminal=True).add(terms[0])
    # a running cost sum evaluated as a terminal knot
    terminal = with_costs(h12, terms)
    data = terminal.create_data()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    with pytest.raises(CostConfigError, match="u is None"):
        terminal.calc(data, x, None)
    # the feature itself, at a knot that ran without u, and on a data of no knot
    f = ContactForces("w", h12.model, "left_foot")
    with pytest.raises(CostConfigError, match="terminal knot"):
        f.value(data.pin_data, x, np.zeros(6))
    with pytest.raises(CostConfigError, match="no knot"):
        f.value(h12.model.createData(), x, np.zeros(6))
    # a frame that is not a contact of the knot
    single = with_costs(h12, contact_terms(h12), frames=("left_foot",))
    with pytest.raises(CostConfigError, match="not contacts"):
        single.calc(single.create_data(), x, h12.u_home)
    with pytest.raises(CostConfigError):
        ContactForces("w", h12.model, "no_such_frame")
    with pytest.raises(CostConfigError):
        contact_terms(h12, mu=0.0)
