"""Kinematic features and CasADi residuals: Jacobians against finite differences, compiled == interpreted."""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest
from conftest import kinematics_at, random_state, state_fd

from wbc_avoid.costs import CostConfigError
from wbc_avoid.costs.features import (
    CenterOfMass,
    CenterOfMassVelocity,
    FeatureGroup,
    FrameAxis,
    FrameLinearVelocity,
    FramePosition,
    JointPositions,
    JointVelocities,
)
from wbc_avoid.costs.symbolic import SymbolicResidual
from wbc_avoid.state import StateMultibody


def all_features(robot):
    m = robot.model
    torso, foot = robot.frame_id("torso_link"), robot.frame_id("left_foot")
    return [
        FramePosition("p", m, torso),
        FrameAxis("z", m, torso, 2),
        FrameAxis("x", m, foot, 0),
        CenterOfMass("com", m),
        CenterOfMassVelocity("vcom", m),
        FrameLinearVelocity("vfoot", m, foot),
        JointPositions("qj", m),
        JointVelocities("vj", m),
    ]


def fd_features(robot, feature, x, eps=1e-6):
    def value(xx):
        buf = np.zeros(feature.size)
        feature.value(kinematics_at(robot, xx[: robot.nq], xx[robot.nq :]), xx, buf)
        return buf

    return state_fd(robot, value, x, eps)


def test_feature_jacobians_against_finite_differences(h12):
    rng = np.random.default_rng(21)
    for _ in range(2):
        q, v = random_state(h12, rng)
        x = np.r_[q, v]
        pin_data = kinematics_at(h12, q, v)
        for feature in all_features(h12):
            jac = np.zeros((feature.size, 2 * h12.nv))
            feature.jacobian(pin_data, x, jac)
            fd = fd_features(h12, feature, x)
            err = np.linalg.norm(jac - fd) / max(np.linalg.norm(fd), 1.0)
            assert err < 1e-6, (feature.name, err)
            if not feature.uses_v:
                assert np.all(jac[:, h12.nv :] == 0)


def test_feature_group_jacobians_against_finite_differences(h12):
    """A FeatureGroup's stacked Phi, every entry: with two frame velocities, the second reuses the
    first one's computeForwardKinematicsDerivatives (``derivatives_ready``)."""
    features = [*all_features(h12), FrameLinearVelocity("vright", h12.model, h12.frame_id("right_foot"))]
    group = FeatureGroup(features)
    rng = np.random.default_rng(22)
    q, v = random_state(h12, rng)
    x = np.r_[q, v]
    Phi = group.jacobians(kinematics_at(h12, q, v), x).Phi.copy()  # noqa: N806

    def phi(xx):
        return group.values(kinematics_at(h12, xx[: h12.nq], xx[h12.nq :]), xx).phi.copy()

    fd = state_fd(h12, phi, x)
    for f in features:
        rows = group.rows(f)
        err = np.linalg.norm(Phi[rows] - fd[rows]) / max(np.linalg.norm(fd[rows]), 1.0)
        assert err < 1e-6, (f.name, err)


def _expression(phi, p, u):
    # Mixes features, a parameter and the control so that every chain-rule path is used.
    h = phi["p"][2] - p["goal"]
    tilt = phi["z"][2] - 1.0
    lean = (phi["com"][:2] - phi["p"][:2]) * phi["vcom"][:2]
    slide = ca.sumsqr(phi["vfoot"]) + phi["x"][0] * phi["qj"][3]
    effort = ca.dot(phi["vj"], phi["vj"]) + ca.dot(u - p["u0"], u - p["u0"])
    # the foot velocity itself too: through sumsqr only its component along v would be checked
    return ca.vertcat(h, tilt, lean, slide, effort, phi["vfoot"])


@pytest.mark.parametrize("compiled", [False, True])
def test_symbolic_residual_end_to_end(h12, compiled, tmp_path, monkeypatch):
    monkeypatch.setenv("WBC_AVOID_CACHE", str(tmp_path))
    state = StateMultibody(h12.model)
    res = SymbolicResidual(
        "probe", all_features(h12), _expression, {"goal": 0.9, "u0": np.zeros(h12.nu)}, state.ndx, h12.nu, uses_u=True, compile=compiled
    )
    assert res.nr == 9
    if compiled:
        assert len(list(tmp_path.glob("probe_*.so"))) == 1
    rng = np.random.default_rng(3)
    q, v = random_state(h12, rng)
    x, u = np.r_[q, v], rng.normal(size=h12.nu)
    res.set_param("u0", 0.1 * np.ones(h12.nu))
    data = res.create_data()
    pin_data = kinematics_at(h12, q, v)
    res.calc(data, x, u, pin_data)
    res.calc_diff(data, x, u, pin_data)

    def value(xx, uu):
        d2 = res.create_data()
        res.calc(d2, xx, uu, kinematics_at(h12, xx[: h12.nq], xx[h12.nq :]))
        return d2.r.copy()

    eps = 1e-6
    fd_x = np.stack(
        [(value(state.integrate(x, eps * e), u) - value(state.integrate(x, -eps * e), u)) / (2 * eps) for e in np.eye(state.ndx)], axis=1
    )
    fd_u = np.stack([(value(x, u + eps * e) - value(x, u - eps * e)) / (2 * eps) for e in np.eye(h12.nu)], axis=1)
    # row by row: a wrong row must not hide behind the large ones
    row_err = np.linalg.norm(data.Rx - fd_x, axis=1) / np.maximum(np.linalg.norm(fd_x, axis=1), 1.0)
    assert row_err.max() < 1e-6, row_err
    assert np.linalg.norm(data.Ru - fd_u) / np.linalg.norm(fd_u) < 1e-6
    # Direct evaluation matches the buffer interface.
    np.testing.assert_allclose(data.r, np.asarray(res.function(data.phi, data.p, u)[0]).ravel())


def test_compiled_library_is_reused(h12, tmp_path, monkeypatch):
    monkeypatch.setenv("WBC_AVOID_CACHE", str(tmp_path))
    features = all_features(h12)[:2]
    args = ("cached", features, lambda phi, p, u: phi["p"] - p["ref"], {"ref": np.zeros(3)}, 54, 21)
    SymbolicResidual(*args, compile=True)
    library = next(tmp_path.glob("cached_*.so"))
    stamp = library.stat().st_mtime_ns
    SymbolicResidual(*args, compile=True)
    assert library.stat().st_mtime_ns == stamp and len(list(tmp_path.glob("*.so"))) == 1


def test_bad_parameters(h12):
    res = SymbolicResidual("bad", all_features(h12)[:1], lambda phi, p, u: phi["p"] - p["ref"], {"ref": np.zeros(3)}, 54, 21)
    with pytest.raises(CostConfigError, match="unknown parameter 'goal'"):
        res.set_param("goal", 1.0)
    with pytest.raises(CostConfigError, match="size 3"):
        res.set_param("ref", np.zeros(2))
    with pytest.raises(CostConfigError, match="unique"):
        SymbolicResidual("dup", all_features(h12)[:1] * 2, lambda phi, p, u: phi["p"], None, 54, 21)


# ------------------------------------------------------------------ fused FeatureGroup path
def _library(h12, fuse):
    from wbc_avoid.costs import symbolic
    from wbc_avoid.costs.avoidance import AvoidanceConfig, avoidance_terms
    from wbc_avoid.costs.standing import standing_terms

    old = symbolic.FUSE_GROUPS
    symbolic.FUSE_GROUPS = fuse
    try:
        ndx, nu = 2 * h12.nv, h12.nu
        return standing_terms(h12, ndx, nu) + avoidance_terms(h12, AvoidanceConfig(sensors="cps"), ndx, nu)
    finally:
        symbolic.FUSE_GROUPS = old


def test_fused_group_path_equals_per_residual_path(h12):
    """Standing + CPS terms, obstacle in range: fused r, Rx (and the lazily filled J, Phi) = per-residual ones."""
    from conftest import set_obstacle

    fused, plain = _library(h12, True), _library(h12, False)
    assert any(t.residual._fusable for t in fused) and not any(t.residual._fusable for t in plain)
    rng = np.random.default_rng(5)
    u = np.array(h12.u_home)
    site = int(h12.cps_frame_ids[len(h12.cps_frame_ids) // 2])
    for _ in range(3):
        q = h12.q_home.copy()
        q[7:] += rng.uniform(-0.1, 0.1, h12.nu)
        v = rng.normal(scale=0.3, size=h12.nv)
        x = np.r_[q, v]
        pds = [kinematics_at(h12, q, v) for _ in range(2)]
        p_obs = pds[0].oMf[site].translation + np.array([0.22, 0.03, 0.0]) + rng.normal(scale=0.01, size=3)
        for terms in (fused, plain):
            set_obstacle(terms, p_obs)
        datas = [[t.residual.create_data() for t in terms] for terms in (fused, plain)]
        for terms, ds, pd in zip((fused, plain), datas, pds, strict=True):
            for t, d in zip(terms, ds, strict=True):
                t.residual.calc(d, x, u, pd)
            for t, d in zip(terms, ds, strict=True):
                t.residual.calc_diff(d, x, u, pd)
        active = 0
        for t, a, b in zip(fused, *datas, strict=True):
            scale = max(1.0, np.abs(b.Rx).max())
            np.testing.assert_allclose(a.r, b.r, rtol=0, atol=1e-12, err_msg=t.name)
            np.testing.assert_allclose(a.Rx, b.Rx, rtol=0, atol=1e-12 * scale, err_msg=t.name)
            np.testing.assert_allclose(a.J, b.J, rtol=0, atol=1e-12 * max(1.0, np.abs(b.J).max(initial=0.0)), err_msg=t.name)
            np.testing.assert_array_equal(a.Phi, b.Phi)
            active += t.name.startswith("cps") and np.abs(b.r).max() > 0
        assert active == 2  # the obstacle is in range


def test_fused_group_follows_parameters_and_obstacle_at_the_same_point(h12):
    """set_param / set_obstacle between two evaluations at the same x recompute the fused results."""
    from conftest import set_obstacle

    terms = _library(h12, True)
    by = {t.name: t for t in terms}
    q, v = h12.q_home.copy(), np.zeros(h12.nv)
    x, pd, u = np.r_[q, v], kinematics_at(h12, q, v), np.array(h12.u_home)
    height = by["height"].residual
    d = height.create_data()
    height.calc(d, x, u, pd)
    r0 = d.r.copy()
    height.set_param("h_goal", height.get_param("h_goal") + 0.1)
    height.calc(d, x, u, pd)
    np.testing.assert_allclose(d.r, r0 - 0.1, atol=1e-12)
    prox = by["cps_proximity"].residual
    dp = prox.create_data()
    prox.calc(dp, x, u, pd)
    assert np.all(dp.r == 0.0)  # obstacle far away
    site = int(h12.cps_frame_ids[0])
    set_obstacle(terms, pd.oMf[site].translation + np.array([0.2, 0.0, 0.0]))
    prox.calc(dp, x, u, pd)
    assert np.abs(dp.r).max() > 0.0


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_compiled_cache_key_covers_the_build(tmp_path, monkeypatch):
    """A cached library is reused for the same function and build, and not for other flags."""
    from wbc_avoid.costs import symbolic

    x = ca.SX.sym("x", 2)
    f = ca.Function("tiny", [x], [ca.sin(x[0]) * x[1]])
    first = symbolic.compile_function(f, tmp_path)
    symbolic.compile_function(f, tmp_path)
    assert len(list(tmp_path.glob("tiny_*.so"))) == 1
    assert float(first(ca.DM([0.5, 2.0]))) == pytest.approx(np.sin(0.5) * 2.0, rel=1e-15)
    monkeypatch.setattr(symbolic, "COMPILE_FLAGS", ("-O0", "-fPIC", "-shared"))
    symbolic.compile_function(f, tmp_path)
    assert len(list(tmp_path.glob("tiny_*.so"))) == 2
