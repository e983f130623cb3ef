"""The compiled knot (wbc_avoid.costs.compiled_knot, symbolic_kinematics) against the numeric path.

Every feature's symbolic form against its Pinocchio value and Jacobian; the compiled terms' values
and Gauss-Newton blocks against CostSum.calc / calc_diff at random states with the obstacle in
range of some skin sites and out of range; the blocks against central finite differences of the
compiled cost on the state manifold; the horizon batch inside a shooting problem against the
numeric batch; the norms' CasADi forms against their values.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from conftest import kinematics_at, random_state, set_obstacle, state_fd

from wbc_avoid import AvoidMPC
from wbc_avoid.costs import CostConfigError, CostSum, CostTerm, Norm, NormKind
from wbc_avoid.costs.compiled_knot import CompiledHorizonCosts, CompiledKnotCosts, CompiledKnotData, evaluate
from wbc_avoid.costs.features import (
    CenterOfMass,
    CenterOfMassVelocity,
    FrameAxis,
    FrameLinearVelocity,
    FramePosition,
    JointPositions,
    JointVelocities,
)
from wbc_avoid.costs.skin_features import CPSDistances, SiteAxes, SitePositions
from wbc_avoid.costs.symbolic_kinematics import SymbolicKinematics
from wbc_avoid.errors import InvalidInputError
from wbc_avoid.state import StateMultibody


def _rel(a, b) -> float:
    return float(np.abs(a - b).max() / max(1e-12, np.abs(b).max()))


def _function(robot, feature) -> ca.Function:
    """(q, v, obstacle) -> (value, Jacobian in the state tangent) of a feature's symbolic form."""
    qs, vs, dx, obs = ca.SX.sym("q", robot.nq), ca.SX.sym("v", robot.nv), ca.SX.sym("dx", 2 * robot.nv), ca.SX.sym("o", 3)
    kin = SymbolicKinematics(robot.model, qs, vs, dx, obs)
    phi = ca.vec(feature.expression(kin))
    outs = [ca.substitute(e, dx, ca.SX.zeros(2 * robot.nv)) for e in (phi, ca.jacobian(phi, dx))]
    return ca.Function("f", [qs, vs, obs], outs)


def _symbolic(robot, feature, q, v, p_obs, function=None):
    """(value, Jacobian in the state tangent) of a feature's symbolic form at (q, v)."""
    value, jac = (function or _function(robot, feature))(q, v, p_obs)
    return np.asarray(value).ravel(), np.asarray(jac)


def _features(robot):
    m = robot.model
    foot = m.getFrameId("left_ankle_roll_link") if m.existFrame("left_ankle_roll_link") else m.nframes - 1
    torso = m.getFrameId("torso_link") if m.existFrame("torso_link") else 2
    cps = list(robot.cps_frame_ids)
    return [
        FramePosition("p", m, foot),
        FrameAxis("a", m, torso, 2),
        FrameAxis("ax", m, foot, 0),
        CenterOfMass("c", m),
        CenterOfMassVelocity("vc", m),
        FrameLinearVelocity("vf", m, foot),
        FrameLinearVelocity("vt", m, torso),
        JointPositions("qj", m),
        JointVelocities("vj", m),
        SitePositions("sp", m, cps, obstacle_radius=0.15),
        SiteAxes("sa", m, list(robot.tof_frame_ids), obstacle_radius=0.15),
        CPSDistances("d", robot, obstacle_radius=0.15),
    ]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_feature_equals_pinocchio(h12, seed):
    rng = np.random.default_rng(seed)
    q, v = random_state(h12, rng)
    x = np.r_[q, v]
    data = kinematics_at(h12, q, v)
    p_obs = data.oMf[int(h12.cps_frame_ids[seed])].translation + rng.normal(scale=0.1, size=3)
    for feature in _features(h12):
        if hasattr(feature, "set_obstacle"):
            feature.set_obstacle(p_obs)
        value, jac = np.zeros(feature.size), np.zeros((feature.size, 2 * h12.nv))
        feature.value(data, x, value)
        feature.jacobian(data, x, jac)
        s_value, s_jac = _symbolic(h12, feature, q, v, p_obs)
        assert _rel(s_value, value) < 1e-12, feature.name
        assert _rel(s_jac, jac) < 1e-9, (feature.name, _rel(s_jac, jac))


def test_the_symbolic_jacobian_is_the_manifold_derivative(h12):
    """Against central differences on the state manifold (not only against Pinocchio)."""
    rng = np.random.default_rng(7)
    q, v = random_state(h12, rng)
    feature = CenterOfMassVelocity("vc", h12.model)
    function = _function(h12, feature)
    _, jac = _symbolic(h12, feature, q, v, np.zeros(3), function)

    def value(xx):
        return _symbolic(h12, feature, xx[: h12.nq], xx[h12.nq :], np.zeros(3), function)[0]

    assert _rel(jac, state_fd(h12, value, np.r_[q, v])) < 1e-6


def test_a_model_without_a_free_flyer_is_refused(h12):
    model = pin.buildSampleModelManipulator()
    with pytest.raises(CostConfigError, match="free flyer"):
        SymbolicKinematics(model, ca.SX.sym("q", model.nq), ca.SX.sym("v", model.nv), ca.SX.sym("dx", 2 * model.nv), ca.SX.sym("o", 3))


# ------------------------------------------------------------------ norms
@pytest.mark.parametrize(
    "norm",
    [
        Norm(NormKind.QUADRATIC),
        Norm(NormKind.L2, p=0.3),
        Norm(NormKind.L22, p=0.2, q=2.0),
        Norm(NormKind.L22, p=0.2, q=3.0),
        Norm(NormKind.COSH, p=0.5),
        Norm(NormKind.POWER_LOSS, p=2.5),
        Norm(NormKind.SMOOTH_ABS, p=0.1),
        Norm(NormKind.SMOOTH_ABS2, p=0.1, q=2.5),
        Norm(NormKind.RECTIFY, p=0.01),
        Norm(NormKind.RECTIFY, p=0.0),
    ],
    ids=repr,
)
def test_norm_expressions_equal_their_values(norm):
    rng = np.random.default_rng(3)
    r_sym = ca.SX.sym("r", 12)
    f = ca.Function("n", [r_sym], [norm.expression(r_sym), ca.gradient(norm.expression(r_sym), r_sym)])
    for scale in (0.01, 1.0, 30.0):
        r = rng.normal(scale=scale, size=12)
        value, grad = f(r)
        assert abs(float(value) - norm.value(r)) <= 1e-12 * max(1.0, abs(norm.value(r)))
        g, hd, u = np.zeros(12), np.zeros(12), np.zeros(12)
        norm.derivatives_into(r, g, hd, u)
        np.testing.assert_allclose(np.asarray(grad).ravel(), g, rtol=1e-9, atol=1e-12)


def test_a_singular_norm_has_no_expression():
    with pytest.raises(NotImplementedError, match="singular"):
        Norm(NormKind.POWER_LOSS, p=1.0).expression(ca.SX.sym("r", 3))


# ------------------------------------------------------------------ one knot
@pytest.fixture(scope="module")
def knots(h12):
    """The cost terms of AvoidMPC knots of three sensor sets but the contact-force term (whose
    forces come from a knot's dynamics: the horizon test covers it)."""
    out = {}
    for sensors, rng in (("cps", 0.15), ("cps_unnormalized", 0.15), ("cps+tof", 0.15)):
        mpc = AvoidMPC(h12, sensors=sensors, sensing_range=rng, smooth=sensors == "cps+tof")
        full = mpc.problem.running_models[10].costs
        costs = CostSum(full.state, full.nu)
        for t in full:
            if t.name != "contact_wrench_cone":
                costs.add(CostTerm(t.name, t.residual, t.norm, t.weight))
        out[sensors] = costs
    return out


def _point(h12, rng, near: bool):
    q, v = random_state(h12, rng, 0.3)
    u = h12.q_home[7:] + rng.normal(scale=0.1, size=h12.nu)
    data = kinematics_at(h12, q, v)
    site = data.oMf[int(h12.cps_frame_ids[int(rng.integers(len(h12.cps_frame_ids)))])].translation
    p_obs = site + np.array([0.15 + 0.05, 0.0, 0.0]) if near else np.array([5.0, 5.0, 5.0])
    return np.r_[q, v], u, data, p_obs


@pytest.fixture(scope="module")
def compiled(knots):
    return {sensors: CompiledKnotCosts(costs) for sensors, costs in knots.items()}


@pytest.mark.parametrize("sensors", ["cps", "cps_unnormalized", "cps+tof"])
@pytest.mark.parametrize("near", [True, False], ids=["in_range", "out_of_range"])
def test_compiled_knot_equals_the_cost_sum(h12, knots, compiled, sensors, near):
    costs, knot = knots[sensors], compiled[sensors]
    assert not knot.skipped
    rng = np.random.default_rng(11 + near)
    x, u, data, p_obs = _point(h12, rng, near)
    set_obstacle(list(costs), p_obs)
    reference = CostSum(costs.state, costs.nu)
    for term in knot.terms:
        reference.add(CostTerm(term.name, term.residual, term.norm, term.weight))
    cd = reference.create_data()
    reference.calc(cd, x, u, data)
    reference.calc_diff(cd, x, u, data)
    kd = CompiledKnotData(knot)
    evaluate(knot, kd, knot.terms, x, u)
    values = dict(zip(knot.names, kd.values * kd.weights, strict=True))
    for name in knot.names:
        assert abs(values[name] - cd.values[name]) <= 1e-9 * max(1.0, abs(cd.values[name])), name
    if near:
        assert cd.values[[n for n in knot.names if n.endswith("proximity")][0]] > 0.0  # the obstacle is read
    for block in ("Lx", "Lu", "Lxx", "Lxu", "Luu"):
        assert _rel(getattr(kd, block), getattr(cd, block)) < 1e-9, block


@pytest.mark.parametrize("near", [True, False], ids=["in_range", "out_of_range"])
def test_compiled_blocks_against_finite_differences(h12, knots, compiled, near):
    """Lx (on the state's tangent space) and Lu of the compiled knot against central differences of
    its own cost value, with the obstacle within and out of the skin's reach."""
    costs, knot = knots["cps"], compiled["cps"]
    rng = np.random.default_rng(5 + near)
    x, u, _, p_obs = _point(h12, rng, near)
    set_obstacle(list(costs), p_obs)
    kd = CompiledKnotData(knot)

    def total(xx, uu=u):
        evaluate(knot, kd, knot.terms, xx, uu, derivatives=False)
        return np.array([kd.values @ kd.weights])

    evaluate(knot, kd, knot.terms, x, u)
    lx, lu = kd.Lx.copy(), kd.Lu.copy()
    eps = 1e-6
    lu_fd = np.array([(total(x, u + eps * e) - total(x, u - eps * e))[0] / (2 * eps) for e in np.eye(h12.nu)])
    assert _rel(lx, state_fd(h12, total, x).ravel()) < 1e-7
    assert _rel(lu, lu_fd) < 1e-7


def test_terms_the_knot_cannot_write_are_skipped(h12):
    mpc = AvoidMPC(h12, sensors="tof", sensing_range=0.25)
    knot = CompiledKnotCosts(mpc.problem.running_models[10].costs)
    assert "tof_proximity" in knot.skipped and "tof_com_offset" in knot.skipped
    assert "posture" in knot.names and "contact_wrench_cone" in knot.names  # forces as inputs


# ------------------------------------------------------------------ the horizon
def test_the_compiled_horizon_equals_the_numeric_batch(h12):
    numeric = AvoidMPC(h12, sensors="cps", sensing_range=0.15, horizon=0.15)
    compiled = AvoidMPC(h12, sensors="cps", sensing_range=0.15, horizon=0.15, compiled_costs="vm")
    assert isinstance(compiled.problem._batch.cost_batch, CompiledHorizonCosts)
    rng = np.random.default_rng(2)
    for mpc in (numeric, compiled):
        rng_k = np.random.default_rng(2)
        xs = mpc.problem.xs
        for k in range(xs.shape[0]):
            q, v = random_state(h12, rng_k, 0.2)
            xs[k] = np.r_[q, 0.1 * v]
        mpc.problem.us[:] = h12.q_home[7:] + rng_k.normal(scale=0.05, size=mpc.problem.us.shape)
        data = kinematics_at(h12, xs[3, : h12.nq])
        p_obs = data.oMf[int(h12.cps_frame_ids[3])].translation + np.array([0.2, 0.0, 0.0])
        for terms in mpc.avoidance:
            set_obstacle(terms, p_obs)
        mpc.problem.calc()
        mpc.problem.calc_diff()
    del rng
    a, b = numeric.problem, compiled.problem
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9
    k = 3
    assert b.running_datas[k].costs.values["cps_proximity"] > 0.0
    assert abs(b.running_datas[k].costs.values["cps_proximity"] - a.running_datas[k].costs.values["cps_proximity"]) < 1e-9
    # edits between calls: a weight, the avoidance switched off at some knots (the variant
    # without it), the wrench cone off at one knot; then a norm replaced (the batch steps aside)
    for mpc in (numeric, compiled):
        for j, m in enumerate(mpc.problem.running_models):
            m.costs["posture"].weight *= 3.0
            if j % 2:
                for t in mpc.avoidance[j]:
                    t.active = False
        mpc.problem.running_models[4].costs["contact_wrench_cone"].active = False
        mpc.problem.calc()
        mpc.problem.calc_diff()
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9
    assert b.running_datas[k].costs.values["cps_proximity"] == 0.0
    # a value edit of one knot's sum only (that knot's weights and variant are gathered again)
    for mpc in (numeric, compiled):
        mpc.problem.running_models[5].costs["posture"].weight = 0.0
        for t in mpc.avoidance[3]:
            t.active = True
        mpc.problem.calc()
        mpc.problem.calc_diff()
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9
    assert b.running_datas[3].costs.values["cps_proximity"] > 0.0
    for mpc in (numeric, compiled):  # a norm parameter edited in place (the compiled functions hold it)
        mpc.problem.running_models[2].costs["control"].norm.p *= 4.0
        mpc.problem.calc()
        mpc.problem.calc_diff()
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9
    a.use_batch = False  # knot by knot, each term with its own norm: neither batch may be stale
    a.calc()
    a.calc_diff()
    a.use_batch = True
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9
    for mpc in (numeric, compiled):
        mpc.problem.running_models[2].costs["height"].norm = Norm(NormKind.QUADRATIC)
        mpc.problem.calc()
        mpc.problem.calc_diff()
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9


def test_stacked_contact_forces_equal_the_knots_own(h12):
    """The contact forces and their derivatives the knots' batch passes stacked fill the compiled
    inputs as each knot's data does (the path without them)."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.15, horizon=0.15, compiled_costs="vm")
    p = mpc.problem
    rng = np.random.default_rng(4)
    p.us[:] = h12.q_home[7:] + rng.normal(scale=0.05, size=p.us.shape)
    p.rollout(p.us, out=p.xs)
    p.calc()
    p.calc_diff()
    batch = p._batch.cost_batch
    stacked = batch.F.copy()
    assert np.abs(stacked).max() > 0.0 and batch.knot.input_features
    batch.F[:] = 0.0
    batch.calc_diff_residuals(p.xs, p.us, p._batch._pin_datas)
    np.testing.assert_array_equal(batch.F, stacked)


def test_skipped_terms_in_the_horizon_equal_the_numeric_batch(h12):
    """ToF ranges have no symbolic form: their terms take the numeric path inside the compiled horizon."""
    numeric = AvoidMPC(h12, sensors="tof", sensing_range=0.25, horizon=0.1)
    compiled = AvoidMPC(h12, sensors="tof", sensing_range=0.25, horizon=0.1, compiled_costs="vm")
    batch = compiled.problem._batch.cost_batch
    assert isinstance(batch, CompiledHorizonCosts) and "tof_proximity" in batch.knot.skipped
    for mpc in (numeric, compiled):
        xs = mpc.problem.xs
        xs[:] = np.r_[h12.q_home, np.zeros(h12.nv)]
        mpc.problem.us[:] = h12.q_home[7:]
        data = kinematics_at(h12, h12.q_home)
        site = data.oMf[int(h12.tof_frame_ids[5])]
        p_obs = site.translation + 0.3 * site.rotation[:, 2]  # on the sensor's axis, within its range
        for terms in mpc.avoidance:
            set_obstacle(terms, p_obs)
        mpc.problem.calc()
        mpc.problem.calc_diff()
    a, b = numeric.problem, compiled.problem
    assert b.running_datas[2].costs.values["tof_proximity"] > 0.0
    np.testing.assert_allclose(b.costs, a.costs, rtol=1e-9)
    assert _rel(b.L, a.L) < 1e-9


def test_compiled_c_equals_the_virtual_machine(h12, tmp_path, monkeypatch):
    """The C-compiled knot gives the virtual machine's numbers (a small sum: gcc takes seconds)."""
    import shutil

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler: the virtual machine is the fallback")
    monkeypatch.setenv("WBC_AVOID_CACHE", str(tmp_path))
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.15, horizon=0.15)
    full = mpc.problem.running_models[2].costs
    small = CostSum(full.state, full.nu)
    for name in ("posture", "height"):
        t = full[name]
        small.add(CostTerm(name, t.residual, t.norm, t.weight))
    vm, c = CompiledKnotCosts(small), CompiledKnotCosts(small, compile=True)
    q, v = random_state(h12, np.random.default_rng(1), 0.3)
    x, u = np.r_[q, v], h12.q_home[7:]
    dv, dc = CompiledKnotData(vm), CompiledKnotData(c)
    evaluate(vm, dv, vm.terms, x, u)
    evaluate(c, dc, c.terms, x, u)
    np.testing.assert_allclose(dc.Lzz, dv.Lzz, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dc.values, dv.values, rtol=1e-12)


def test_without_a_compiler_c_runs_in_the_virtual_machine(h12, monkeypatch):
    import shutil

    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.warns(UserWarning, match="virtual machine"):
        mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.15, horizon=0.1, compiled_costs="c")
    batch = mpc.problem._batch.cost_batch
    assert isinstance(batch, CompiledHorizonCosts) and not batch.knot.compiled


def test_bad_settings_are_refused(h12):
    state = StateMultibody(h12.model)
    with pytest.raises(CostConfigError, match="compiled"):
        CostSum(state, h12.nu, compiled="gpu")
    with pytest.raises(InvalidInputError, match="compiled_costs"):
        AvoidMPC(h12, compiled_costs=True)
