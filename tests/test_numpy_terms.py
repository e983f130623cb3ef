"""Hand-written numpy terms against their CasADi expressions (r, dg/dphi, dg/du) and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import kinematics_at, random_state, residual_fd, set_obstacle

from wbc_avoid.costs.avoidance import AvoidanceConfig, avoidance_terms
from wbc_avoid.costs.contact_costs import ContactWrenchCone
from wbc_avoid.costs.features import JointPositions, JointVelocities
from wbc_avoid.costs.numpy_terms import NumpyResidual, g_balance, numpy_g, numpy_residual, numpy_terms
from wbc_avoid.costs.standing import home_torso_height, standing_terms
from wbc_avoid.costs.symbolic import SymbolicResidual

TOL = 1e-12


def stacked(res, J: dict) -> np.ndarray:
    """dg/dphi blocks -> (nr x nphi) in the residual's feature order (missing blocks are zero)."""
    return np.hstack([J.get(f.name, np.zeros((res.nr, f.size))) for f in res.features]) if res.features else np.zeros((res.nr, 0))


def compare_g(res: SymbolicResidual, phi: np.ndarray, u: np.ndarray | None = None) -> None:
    g = numpy_g(res)
    assert g is not None, res.name
    uu = u if res._expr_u else np.zeros(0)
    r_ca, j_ca, ju_ca = (np.array(a) for a in res.function(phi, res.params, uu))
    blocks, off = {}, 0
    for f in res.features:
        blocks[f.name] = phi[off : off + f.size]
        off += f.size
    params = {k: res.params[s] for k, s in res._param_slices.items()}
    r, J, Ju = g(blocks, params, u if res._expr_u else None)
    scale = max(1.0, np.abs(j_ca).max(initial=0.0))
    np.testing.assert_allclose(r, r_ca.ravel(), rtol=0, atol=TOL, err_msg=res.name)
    np.testing.assert_allclose(stacked(res, J), j_ca, rtol=0, atol=TOL * scale, err_msg=res.name)
    if res._expr_u:
        np.testing.assert_allclose(Ju, ju_ca, rtol=0, atol=TOL * max(1.0, np.abs(ju_ca).max(initial=0.0)), err_msg=res.name)


def standing_phi(res, rng, case: str) -> np.ndarray:
    """Random features of a standing residual; ``case`` places the feet/CoM/torso to switch gates on."""
    vals = {}
    for f in res.features:
        vals[f.name] = rng.normal(scale=0.3, size=f.size)
    if "p_left" in vals:
        left, right = vals["p_left"], vals["p_right"]
        right[:2] = left[:2] + rng.normal(scale=0.2, size=2)
        if case == "close_feet":  # segment half-length floored at 0
            right[:2] = left[:2] + rng.uniform(-0.04, 0.04, 2)
        vals["p_torso"][2] = 0.5 * (left[2] + right[2]) + (0.05 if case == "crouched" else 0.7)  # s(h) < 0 when crouched
        if "com" in vals:
            centre, axis = 0.5 * (left[:2] + right[:2]), left[:2] - right[:2]
            vals["com"][:2] = centre + (rng.uniform(0.6, 2.0) if case == "beyond" else rng.uniform(-0.2, 0.2)) * axis
            vals["vcom"][:2] *= 0.1
    for key in ("z_torso", "z_pelvis", "z_left", "z_right"):
        if key in vals:
            vals[key] /= np.linalg.norm(vals[key])
    return np.concatenate([vals[f.name] for f in res.features]) if res.features else np.zeros(0)


@pytest.mark.parametrize("case", ["generic", "close_feet", "beyond", "crouched"])
def test_standing_terms_equal_casadi(h12, case):
    nu = h12.nu
    terms = standing_terms(h12, 2 * h12.nv, nu)
    rng = np.random.default_rng(7)
    for _ in range(5):
        for t in terms:
            res = t.residual
            compare_g(res, standing_phi(res, rng, case), h12.u_home + rng.normal(scale=0.1, size=nu))


@pytest.mark.parametrize(
    "cfg",
    [
        AvoidanceConfig(),
        AvoidanceConfig(cps_form="code"),
        AvoidanceConfig(sensors="cps_unnormalized"),
        AvoidanceConfig(sensors="cps_unnormalized", cps_inside="floor"),
        AvoidanceConfig(sensing_range=0.4),
    ],
    ids=["paper", "code", "unnormalized", "unnormalized-floor", "range0.4"],
)
def test_cps_terms_equal_casadi(h12, cfg):
    terms = avoidance_terms(h12, cfg)
    n = len(h12.cps_sites)
    rng = np.random.default_rng(11)
    r = cfg.sensing_range
    for trial in range(8):
        d = rng.uniform(-0.05, 2 * r, n)  # in and out of range, some inside the obstacle (d < 0.01 floor)
        if trial == 0:
            d[:] = r + 0.1  # nobody in range: the offset switches off
        elif trial == 1:
            d[:3] = [r, 0.01, 0.0]  # ties: d == r (inside), d == floor
        elif trial == 2:
            d[1:] = 3 * r  # one sensor in range
        pts = rng.normal(scale=0.3, size=3 * n)
        com = rng.normal(scale=0.3, size=3)
        for t in terms:
            res = t.residual
            vals = {"d": d, "p": pts, "com": com}
            compare_g(res, np.concatenate([vals[f.name] for f in res.features]))


def test_effort_and_contact_equal_casadi(h12):
    from wbc_avoid.costs.numpy_terms import g_effort  # noqa: F401

    m, nu, ndx = h12.model, h12.nu, 2 * h12.nv
    rng = np.random.default_rng(5)
    kp, kd = rng.uniform(50, 200, nu), rng.uniform(1, 5, nu)

    def expr(phi, p, u):
        return (p["kp"] * (u - phi["qj"]) - p["kd"] * phi["vj"]) / p["tau_max"]

    feats = [JointPositions("qj", m), JointVelocities("vj", m)]
    params = {"kp": kp, "kd": kd, "tau_max": np.array(h12.effort_limit, dtype=float)}
    effort = SymbolicResidual("effort", feats, expr, params, ndx, nu, uses_u=True)
    for yaw in (True, False):
        cone = ContactWrenchCone("contact_wrench_cone", m, h12.foot_frames, ndx, nu, mu=0.6, f_min=5.0, yaw=yaw, force_scale=600.0)
        for _ in range(4):
            compare_g(cone, rng.normal(scale=100.0, size=cone.nphi))
    for _ in range(4):
        compare_g(effort, rng.normal(size=effort.nphi), rng.normal(size=nu))


# ----------------------------------------------------------- through residuals
def knot(robot, p_obs):
    ndx, nu = 2 * robot.nv, robot.nu
    terms = standing_terms(robot, ndx, nu) + avoidance_terms(robot, AvoidanceConfig(), ndx, nu)
    set_obstacle(terms, p_obs)
    return terms


def scene(robot, rng):
    q, v = random_state(robot, rng, joint_spread=0.3)
    v *= 0.3
    pd = kinematics_at(robot, q, v)
    site = int(robot.cps_frame_ids[len(robot.cps_frame_ids) // 2])
    p_obs = pd.oMf[site].translation + np.array([0.25, 0.05, 0.0])  # surface 0.1 m off the site
    return q, v, p_obs


def test_residuals_equal_symbolic(h12):
    """Same r, Rx (and Ru) as the default (fused) symbolic path, obstacle in range, several points."""
    rng = np.random.default_rng(3)
    q, v, p_obs = scene(h12, rng)
    sym = knot(h12, p_obs)
    num = numpy_terms(sym)
    assert all(isinstance(t.residual, NumpyResidual) for t in num)
    u = h12.u_home + rng.normal(scale=0.05, size=h12.nu)
    active = 0
    for k in range(3):
        qq = q.copy()
        qq[7:] += rng.uniform(-0.02, 0.02, h12.nu) * k
        x = np.r_[qq, v]
        pa, pb = kinematics_at(h12, qq, v), kinematics_at(h12, qq, v)
        for ts, tn in zip(sym, num, strict=True):
            ds, dn = ts.residual.create_data(), tn.residual.create_data()
            ts.residual.calc(ds, x, u, pa)
            tn.residual.calc(dn, x, u, pb)
            ts.residual.calc_diff(ds, x, u, pa)
            tn.residual.calc_diff(dn, x, u, pb)
            scale = max(1.0, np.abs(ds.Rx).max())
            np.testing.assert_allclose(dn.r, ds.r, rtol=0, atol=TOL, err_msg=ts.name)
            np.testing.assert_allclose(dn.Rx, ds.Rx, rtol=0, atol=TOL * scale, err_msg=ts.name)
            np.testing.assert_allclose(dn.Ru, ds.Ru, rtol=0, atol=TOL, err_msg=ts.name)
            if ts.name == "cps_proximity":
                active += np.count_nonzero(ds.r)
    assert active > 0  # the obstacle is in range


def fd_error(robot, res, x, u, eps=1e-6) -> float:
    """max |Rx - FD| / max(1, |FD|) of a numpy residual along the state's tangent space (features recomputed)."""
    nq = robot.nq
    pd = kinematics_at(robot, x[:nq], x[nq:])
    rd = res.create_data()
    res.calc(rd, x, u, pd)
    res.calc_diff(rd, x, u, pd)
    fd = residual_fd(robot, res, x, u, eps)
    return float(np.abs(rd.Rx - fd).max() / max(1.0, np.abs(fd).max()))


def test_numpy_residuals_against_finite_differences(h12):
    rng = np.random.default_rng(9)
    q, v, p_obs = scene(h12, rng)
    x = np.r_[q, v]
    u = np.array(h12.u_home)
    for t in numpy_terms(knot(h12, p_obs)):
        if t.name == "control":
            continue
        assert fd_error(h12, t.residual, x, u) <= 1e-5, t.name


def test_wrong_sign_fails_finite_differences(h12):
    """A sign error in dg/dphi (here: the balance Jacobian negated) is caught by the finite-difference check."""
    rng = np.random.default_rng(9)
    q, v, _ = scene(h12, rng)
    x = np.r_[q, v]
    res = next(t.residual for t in standing_terms(h12, 2 * h12.nv, h12.nu) if t.name == "balance")

    def wrong(phi, p, u):
        r, J, Ju = g_balance(phi, p, u)
        return r, {k: -b for k, b in J.items()}, Ju

    good = NumpyResidual("balance", res.features, g_balance, None, res.ndx, res.nu)
    bad = NumpyResidual("balance", res.features, wrong, None, res.ndx, res.nu)
    assert fd_error(h12, good, x, None) <= 1e-5
    assert fd_error(h12, bad, x, None) > 1e-2


def test_conversion_keeps_parameters(h12):
    res = next(t.residual for t in standing_terms(h12, 2 * h12.nv, h12.nu, h_goal=0.5) if t.name == "height")
    num = numpy_residual(res)
    assert num.p["h_goal"][0] == 0.5 != home_torso_height(h12)
