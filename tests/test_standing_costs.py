"""Standing terms of Table V: Jacobians vs manifold finite differences, values vs MuJoCo, weights, signs."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from conftest import kinematics_at, mujoco_at, random_state, residual_fd

from wbc_avoid.costs import CostConfigError, CostSum, NormKind
from wbc_avoid.costs.standing import (
    STANDING_TERM_NAMES,
    home_torso_height,
    standing_cost_sum,
    standing_terms,
)
from wbc_avoid.state import StateMultibody

NAMES = ("height", "com_velocity", "joint_velocity", "balance", "upright", "posture", "foot_velocity", "control")
# Table V of the paper and the reference task file, written out independently of the module.
PAPER = {
    "height": 30.0,
    "com_velocity": 10.0,
    "joint_velocity": 0.01,
    "balance": 10.0,
    "upright": 5.0,
    "posture": 0.03,
    "foot_velocity": 0.625,
    "control": 0.1,
}
CODE = {**PAPER, "height": 100.0, "upright": 10.0}
NORMS = {
    "height": (NormKind.SMOOTH_ABS, 0.1, 0.0),
    "com_velocity": (NormKind.QUADRATIC, 0.0, 0.0),
    "joint_velocity": (NormKind.QUADRATIC, 0.0, 0.0),
    "balance": (NormKind.L22, 0.02, 4.0),
    "upright": (NormKind.L2, 0.01, 0.0),
    "posture": (NormKind.QUADRATIC, 0.0, 0.0),
    "foot_velocity": (NormKind.SMOOTH_ABS2, 0.2, 4.0),
    "control": (NormKind.COSH, 0.3, 0.0),
}
SIZES = {"height": 1, "com_velocity": 2, "joint_velocity": 21, "balance": 2, "upright": 8, "posture": 21, "foot_velocity": 2, "control": 21}


@pytest.fixture(scope="module")
def terms(h12):
    return {t.name: t for t in standing_terms(h12, 2 * h12.nv, h12.nu)}


def residuals(robot, terms, x, u):
    """Every term's residual at (x, u) from a fresh kinematics data."""
    nq = robot.nq
    pin_data = kinematics_at(robot, x[:nq], x[nq:])
    out = {}
    for name, term in terms.items():
        rd = term.residual.create_data()
        term.residual.calc(rd, x, u, pin_data)
        out[name] = rd.r.copy()
    return out


def derivatives(robot, terms, x, u):
    nq = robot.nq
    pin_data = kinematics_at(robot, x[:nq], x[nq:])
    out = {}
    for name, term in terms.items():
        rd = term.residual.create_data()
        term.residual.calc(rd, x, u, pin_data)
        term.residual.calc_diff(rd, x, u, pin_data)
        out[name] = (rd.r.copy(), rd.Rx.copy(), rd.Ru.copy())
    return out


def near_home(robot, rng, scale=0.05, push=0.0):
    """Home posture, small joint offsets, a slight base tilt and small velocities plus a lateral push [m/s] of the base.

    Without a push the capture point projects inside the foot segment; a push of 1 m/s carries it past an end.
    """
    q = robot.q_home.copy()
    q[7:] += rng.uniform(-scale, scale, robot.nu)
    q = pin.integrate(robot.model, q, np.r_[rng.uniform(-0.02, 0.02, 3), rng.uniform(-scale, scale, 3), np.zeros(robot.nu)])
    v = rng.normal(scale=0.1, size=robot.nv)
    v[1] += push
    return q, v


def fd_states(robot):
    rng = np.random.default_rng(20240611)
    states = [random_state(robot, rng) for _ in range(3)]
    states += [near_home(robot, rng) for _ in range(2)]
    states += [near_home(robot, rng, push=push) for push in (1.0, -1.5)]
    return states


# --------------------------------------------------------------- reference
def mujoco_moving(robot, q, v):
    """MuJoCo model and data at (q, v) after mj_forward and mj_subtreeVel."""
    m = robot.mj_model
    d = mujoco_at(robot, q)
    d.qvel[:] = robot.v_to_mujoco(q, v)
    mujoco.mj_forward(m, d)
    mujoco.mj_subtreeVel(m, d)
    return m, d


def mujoco_residuals(robot, q, v, u, h_goal):
    """The standing residuals from MuJoCo quantities only (independent of Pinocchio and CasADi)."""
    m, d = mujoco_moving(robot, q, v)
    root = robot.mj_root_body
    com, vcom = d.subtree_com[root].copy(), d.subtree_linvel[root].copy()
    torso_b, pelvis_b = m.body("torso_link").id, m.body("pelvis").id
    sites = [robot.mj_site_id(n) for n in robot.foot_frames]
    p_torso = d.xpos[torso_b]
    z_torso, z_pelvis = d.xmat[torso_b].reshape(3, 3)[:, 2], d.xmat[pelvis_b].reshape(3, 3)[:, 2]
    p_feet = [d.site_xpos[s].copy() for s in sites]
    z_feet = [d.site_xmat[s].reshape(3, 3)[:, 2].copy() for s in sites]
    v_feet = []
    for s in sites:
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, s, vel, 0)
        v_feet.append(vel[3:])  # [angular, linear], world-aligned
    h = p_torso[2] - 0.5 * (p_feet[0][2] + p_feet[1][2])
    s = h / np.sqrt(h * h + 0.45**2) - 0.4
    cp = com[:2] + 0.3 * vcom[:2]
    left, right = p_feet[0][:2], p_feet[1][:2]
    dist = np.linalg.norm(left - right)
    axis = (left - right) / dist
    half = max(0.5 * dist - 0.05, 0.0)
    centre = 0.5 * (left + right)
    t_raw = float((cp - centre) @ axis)
    t = min(max(t_raw, -half), half)
    ez = np.array([0.0, 0.0, 1.0])
    q_home_j = robot.q_home[7:]
    res = {
        "height": np.array([h - h_goal]),
        "com_velocity": vcom[:2],
        "joint_velocity": d.qvel[robot.mj_joint_dof],
        "balance": s * (cp - (centre + t * axis)),
        "upright": np.r_[z_torso[2] - 1.0, 0.3 * (z_pelvis[2] - 1.0), 0.1 * s * (z_feet[0] - ez), 0.1 * s * (z_feet[1] - ez)],
        "posture": d.qpos[robot.mj_joint_qpos] - q_home_j,
        "foot_velocity": s * (vcom[:2] - 0.5 * (v_feet[0][:2] + v_feet[1][:2])),
        "control": u - q_home_j,
    }
    return res, {"t": t_raw, "half": half, "h": h, "s": s}


def mujoco_home_height(robot):
    d = mujoco_at(robot, robot.q_home)
    z = [d.site_xpos[robot.mj_site_id(n)][2] for n in robot.foot_frames]
    return float(d.xpos[robot.mj_model.body("torso_link").id][2] - 0.5 * sum(z))


# ------------------------------------------------------------------- tests
def test_names_sizes_norms_and_paper_weights(h12, terms):
    assert STANDING_TERM_NAMES == NAMES
    assert tuple(terms) == NAMES
    for name, term in terms.items():
        assert term.weight == PAPER[name], name
        kind, p, q = NORMS[name]
        assert (term.norm.kind, term.norm.p, term.norm.q) == (kind, p, q), name
        assert term.residual.nr == SIZES[name], name
        assert term.active
        assert term.residual.uses_u == (name == "control")
        assert term.residual.uses_x == (name != "control")


def test_code_weights_and_overrides(h12):
    ndx, nu = 2 * h12.nv, h12.nu
    assert {t.name: t.weight for t in standing_terms(h12, ndx, nu, weights="code")} == CODE
    over = {t.name: t.weight for t in standing_terms(h12, ndx, nu, weights="code", overrides={"balance": 3.0})}
    assert over == {**CODE, "balance": 3.0}
    mapping = {t.name: t.weight for t in standing_terms(h12, ndx, nu, weights={"posture": 1.0})}
    assert mapping == {**PAPER, "posture": 1.0}
    assert [t.name for t in standing_terms(h12, ndx, nu, include=("upright", "height"))] == ["upright", "height"]
    with pytest.raises(CostConfigError, match="weights"):
        standing_terms(h12, ndx, nu, weights="mjpc")
    with pytest.raises(CostConfigError, match="unknown standing term"):
        standing_terms(h12, ndx, nu, overrides={"heigth": 1.0})
    with pytest.raises(CostConfigError, match="ndx"):
        standing_terms(h12, h12.nv, nu)
    with pytest.raises(CostConfigError, match="nu"):
        standing_terms(h12, ndx, nu + 1)


def test_cost_sum_builder(h12):
    state = StateMultibody(h12.model)
    running = standing_cost_sum(h12, state, h12.nu)
    terminal = standing_cost_sum(h12, state, h12.nu, terminal=True, weights="code")
    assert isinstance(running, CostSum) and running.names == NAMES
    assert terminal.terminal and terminal.names == tuple(n for n in NAMES if n != "control")
    assert {n: terminal[n].weight for n in terminal.names} == {n: CODE[n] for n in terminal.names}
    # Total = sum of weighted norms; at home with u = q_home only balance costs.
    x, u = np.r_[h12.q_home, np.zeros(h12.nv)], h12.q_home[7:].copy()
    pin_data = kinematics_at(h12, h12.q_home)
    cdata = running.create_data()
    total = running.calc(cdata, x, u, pin_data)
    running.calc_diff(cdata, x, u, pin_data)
    assert total == pytest.approx(cdata.values["balance"]) and total > 0.0
    assert np.all(np.isfinite(cdata.Lxx)) and np.all(np.isfinite(cdata.Luu))
    tdata = terminal.create_data()
    assert terminal.calc(tdata, x, None, pin_data) == pytest.approx(tdata.values["balance"])


def test_jacobians_match_manifold_finite_differences(h12, terms):
    state = StateMultibody(h12.model)
    eps = 1e-6
    rng = np.random.default_rng(7)
    inside = clamped = 0
    for q, v in fd_states(h12):
        x, u = np.r_[q, v], h12.q_home[7:] + rng.normal(scale=0.2, size=h12.nu)
        # Keep the balance projection away from its kinks (segment ends, zero half-length).
        _, info = mujoco_residuals(h12, q, v, u, 0.0)
        assert info["half"] > 1e-3 and abs(abs(info["t"]) - info["half"]) > 1e-3, info
        inside += abs(info["t"]) < info["half"]
        clamped += abs(info["t"]) > info["half"]
        analytic = derivatives(h12, terms, x, u)
        plus, minus = [], []
        for e in np.eye(state.ndx):
            plus.append(residuals(h12, terms, state.integrate(x, eps * e), u))
            minus.append(residuals(h12, terms, state.integrate(x, -eps * e), u))
        for name in NAMES:
            _, Rx, Ru = analytic[name]
            fd = np.stack([(p[name] - m[name]) / (2 * eps) for p, m in zip(plus, minus, strict=True)], axis=1)
            err = np.linalg.norm(Rx - fd) / max(np.linalg.norm(fd), 1.0)
            assert err < 1e-6, (name, err)
            if name == "control":
                assert not np.any(Rx)
                fd_u = np.stack(
                    [
                        (
                            residuals(h12, {name: terms[name]}, x, u + eps * e)[name]
                            - residuals(h12, {name: terms[name]}, x, u - eps * e)[name]
                        )
                        / (2 * eps)
                        for e in np.eye(h12.nu)
                    ],
                    axis=1,
                )
                assert np.linalg.norm(Ru - fd_u) / np.linalg.norm(fd_u) < 1e-6
            else:
                assert not np.any(Ru)
            if name in ("height", "upright", "posture"):
                assert not np.any(Rx[:, h12.nv :]), name  # configuration-only terms
    assert inside and clamped  # both branches of the clamp were differentiated


def test_compiled_terms_match_and_differentiate(h12, terms, tmp_path, monkeypatch):
    monkeypatch.setenv("WBC_AVOID_CACHE", str(tmp_path))
    state = StateMultibody(h12.model)
    compiled = {t.name: t for t in standing_terms(h12, state.ndx, h12.nu, compile=True, include=("balance", "upright"))}
    assert all(t.residual.compiled for t in compiled.values())
    assert len(list(tmp_path.glob("*.so"))) == 2
    q, v = fd_states(h12)[3]
    x, u = np.r_[q, v], h12.q_home[7:].copy()
    got = derivatives(h12, compiled, x, u)
    ref = derivatives(h12, {n: terms[n] for n in compiled}, x, u)
    eps = 1e-6
    for name in compiled:
        np.testing.assert_allclose(got[name][0], ref[name][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[name][1], ref[name][1], rtol=0, atol=1e-10)
        fd = np.stack(
            [
                (
                    residuals(h12, compiled, state.integrate(x, eps * e), u)[name]
                    - residuals(h12, compiled, state.integrate(x, -eps * e), u)[name]
                )
                / (2 * eps)
                for e in np.eye(state.ndx)
            ],
            axis=1,
        )
        assert np.linalg.norm(got[name][1] - fd) / max(np.linalg.norm(fd), 1.0) < 1e-6


def test_values_match_mujoco(h12, terms):
    h_goal = mujoco_home_height(h12)
    assert terms["height"].residual.get_param("h_goal")[0] == pytest.approx(h_goal, abs=1e-12)
    assert home_torso_height(h12) == pytest.approx(h_goal, abs=1e-12)
    rng = np.random.default_rng(11)
    states = fd_states(h12) + [random_state(h12, rng) for _ in range(3)]
    worst = 0.0
    for q, v in states:
        u = h12.q_home[7:] + rng.normal(scale=0.3, size=h12.nu)
        ours = residuals(h12, terms, np.r_[q, v], u)
        ref, _ = mujoco_residuals(h12, q, v, u, h_goal)
        for name in NAMES:
            np.testing.assert_allclose(ours[name], ref[name], rtol=0, atol=1e-9, err_msg=name)
            worst = max(worst, float(np.max(np.abs(ours[name] - ref[name]))))
    assert worst < 1e-9


def test_home_at_rest_is_zero_except_balance(h12, terms):
    x, u = np.r_[h12.q_home, np.zeros(h12.nv)], h12.q_home[7:].copy()
    r = residuals(h12, terms, x, u)
    for name in NAMES:
        if name != "balance":
            assert np.max(np.abs(r[name])) < 1e-9, (name, r[name])
    # The CoM is 7.5 mm behind the soles' centre: balance pulls forward only, with s(h) ≈ 0.51.
    assert r["balance"][0] < 0.0 and abs(r["balance"][1]) < 1e-3


def test_perturbations_give_known_signs(h12, terms):
    nv, q0 = h12.nv, h12.q_home
    u0 = q0[7:].copy()
    j = {n: 7 + i for i, n in enumerate(h12.joint_names)}  # index in q
    jv = {n: 6 + i for i, n in enumerate(h12.joint_names)}  # index in v

    def at(q=q0, v=None, u=u0):
        return residuals(h12, terms, np.r_[q, np.zeros(nv) if v is None else v], u)

    # Height: deeper knees lower the torso; a lower goal makes the home height positive.
    q = q0.copy()
    q[[j["left_knee_joint"], j["right_knee_joint"]]] += 0.3
    q[[j["left_hip_pitch_joint"], j["right_hip_pitch_joint"]]] -= 0.15
    q[[j["left_ankle_pitch_joint"], j["right_ankle_pitch_joint"]]] -= 0.15
    assert at(q)["height"][0] < -1e-3
    terms["height"].residual.set_param("h_goal", home_torso_height(h12) - 0.1)
    try:
        assert at()["height"][0] == pytest.approx(0.1, abs=1e-12)
    finally:
        terms["height"].residual.set_param("h_goal", home_torso_height(h12))

    # A pure base translation at +1 m/s in x (identity base orientation): vcom = (1, 0), feet move with it.
    v = np.zeros(nv)
    v[0] = 1.0
    r = at(v=v)
    np.testing.assert_allclose(r["com_velocity"], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(r["foot_velocity"], 0.0, atol=1e-12)
    assert r["balance"][0] > 0.1 and abs(r["balance"][1]) < 1e-9  # the capture point runs 0.3 m ahead
    v[0], v[1] = 0.0, -3.0
    r = at(v=v)
    assert r["balance"][1] < -0.1  # 0.9 m to the right, past the (shortened) right end of the segment
    v[1] = 0.2
    assert abs(at(v=v)["balance"][1]) < 1e-12  # 6 cm: still on the segment

    # Joint velocity / posture / control pick the right entries with the right sign.
    k = j["left_elbow_joint"] - 7
    v = np.zeros(nv)
    v[6 + k] = 0.5
    rv = at(v=v)["joint_velocity"]
    assert rv[k] == 0.5 and np.count_nonzero(rv) == 1
    q = q0.copy()
    q[7 + k] += 0.2
    rp = at(q)["posture"]
    assert rp[k] == pytest.approx(0.2) and np.count_nonzero(np.abs(rp) > 1e-15) == 1
    u = u0.copy()
    u[k] -= 0.1
    rc = at(u=u)["control"]
    assert rc[k] == pytest.approx(-0.1) and np.count_nonzero(np.abs(rc) > 1e-15) == 1

    # Upright: tilting the whole robot by a about x gives cos(a) - 1 on torso and 0.3 (cos(a) - 1) on pelvis.
    a = 0.2
    q = pin.integrate(h12.model, q0, np.r_[0.0, 0.0, 0.0, a, 0.0, 0.0, np.zeros(h12.nu)])
    r = at(q)["upright"]
    assert r[0] == pytest.approx(np.cos(a) - 1.0, abs=1e-12)
    assert r[1] == pytest.approx(0.3 * (np.cos(a) - 1.0), abs=1e-12)
    s = mujoco_residuals(h12, q, np.zeros(nv), u0, 0.0)[1]["s"]  # h changes slightly with the tilt
    assert s > 0.5
    for foot in (r[2:5], r[5:8]):  # rotating e_z about x by a: (0, -sin a, cos a)
        np.testing.assert_allclose(foot, 0.1 * s * np.array([0.0, -np.sin(a), np.cos(a) - 1.0]), atol=1e-9)

    # Foot velocity: swinging the left hip pitch moves the left sole much more than the CoM.
    v = np.zeros(nv)
    v[jv["left_hip_pitch_joint"]] = -1.0  # leg swings forward: sole moves +x
    r = at(v=v)
    assert r["foot_velocity"][0] < -0.05 and r["com_velocity"][0] > 0.0


def test_standing_factor_flips_sign_when_lying(h12, terms):
    # Pitched by 90 degrees the torso is level with the soles (h = 2 cm): s(h) < 0 flips the scaled entries.
    q = pin.integrate(h12.model, h12.q_home, np.r_[0.0, 0.0, 0.0, 0.0, np.pi / 2, 0.0, np.zeros(h12.nu)])
    r = residuals(h12, terms, np.r_[q, np.zeros(h12.nv)], h12.q_home[7:])
    _, info = mujoco_residuals(h12, q, np.zeros(h12.nv), h12.q_home[7:], 0.0)
    assert abs(info["h"]) < 0.05 and info["s"] < -0.3
    assert r["height"][0] == pytest.approx(info["h"] - home_torso_height(h12), abs=1e-12)
    assert r["upright"][0] == pytest.approx(-1.0, abs=1e-12) and r["upright"][1] == pytest.approx(-0.3, abs=1e-12)
    for foot in (r["upright"][2:5], r["upright"][5:8]):  # sole z-axis is now +x: 0.1 s (1, 0, -1)
        np.testing.assert_allclose(foot, 0.1 * info["s"] * np.array([1.0, 0.0, -1.0]), atol=1e-9)
        assert foot[0] < 0.0 < foot[2]


def test_shared_feature_cache_follows_the_point_and_the_data(h12):
    """Terms share one feature evaluation per (Pinocchio data, x): reusing a data at a new point recomputes it."""
    from wbc_avoid.kinematics import update_kinematics, update_kinematics_derivatives

    terms = standing_terms(h12, 2 * h12.nv, h12.nu)
    again = standing_terms(h12, 2 * h12.nv, h12.nu)
    for a, b in zip(terms, again, strict=True):
        assert a.residual.function is b.residual.function  # one CasADi function for every knot
    rng = np.random.default_rng(11)
    u = h12.q_home[7:] + 0.1
    points = [np.r_[q, v] for q, v in (random_state(h12, rng), random_state(h12, rng))]
    reference = [derivatives(h12, {t.name: t for t in terms}, x, u) for x in points]
    shared = h12.model.createData()
    datas = [t.residual.create_data() for t in terms]
    nq = h12.nq
    for _ in range(2):
        for x, ref in zip(points, reference, strict=True):
            update_kinematics(h12.model, shared, x[:nq], x[nq:])
            update_kinematics_derivatives(h12.model, shared, x[:nq])
            for t, rd in zip(terms, datas, strict=True):
                t.residual.calc(rd, x, u, shared)
                t.residual.calc_diff(rd, x, u, shared)
                r, Rx, Ru = ref[t.name]
                np.testing.assert_array_equal(rd.r, r)
                np.testing.assert_allclose(rd.Rx, Rx, rtol=0, atol=1e-12)
                np.testing.assert_array_equal(rd.Ru, Ru)


# ------------------------------------------------------------ capture point (extra term)
def mujoco_capture_rows(robot, q, v, margin):
    """The capture_point rows from MuJoCo quantities (subtree CoM and velocity, sole sites)."""
    _, d = mujoco_moving(robot, q, v)
    root = robot.mj_root_body
    com, vcom = d.subtree_com[root], d.subtree_linvel[root]
    left, right = (d.site_xpos[robot.mj_site_id(n)] for n in robot.foot_frames)
    hc = max(com[2] - 0.5 * (left[2] + right[2]), 0.1)
    xi = com[:2] + vcom[:2] * np.sqrt(hc / 9.81)
    ey = (left[:2] - right[:2]) / np.linalg.norm(left[:2] - right[:2])
    ex = np.array([ey[1], -ey[0]])
    rel = xi - 0.5 * (left[:2] + right[:2])
    a, b = rel @ ex, rel @ ey
    ax, by = 0.115 - margin, 0.5 * np.linalg.norm(left[:2] - right[:2]) + 0.04 - margin
    return np.array([a - ax, -ax - a, b - by, -by - b])


@pytest.fixture(scope="module")
def capture_terms(h12):
    return {t.name: t for t in standing_terms(h12, 2 * h12.nv, h12.nu, capture_weight=250.0, capture_margin=0.02)}


def test_capture_point_term_is_extra_and_validated(h12, capture_terms):
    assert "capture_point" not in {t.name for t in standing_terms(h12, 2 * h12.nv, h12.nu)}
    term = capture_terms["capture_point"]
    assert list(capture_terms)[-1] == "capture_point" and term.weight == 250.0
    assert term.norm.kind == NormKind.RECTIFY and term.residual.nr == 4 and not term.residual.uses_u
    with pytest.raises(CostConfigError, match="capture_weight"):
        standing_terms(h12, 2 * h12.nv, h12.nu, capture_weight=-1.0)
    with pytest.raises(CostConfigError, match="margin"):
        standing_terms(h12, 2 * h12.nv, h12.nu, capture_weight=1.0, capture_margin=0.05)


def test_capture_point_values_match_mujoco_and_signs(h12, capture_terms):
    term = {"capture_point": capture_terms["capture_point"]}
    rest = residuals(h12, term, np.r_[h12.q_home, np.zeros(h12.nv)], h12.q_home[7:])["capture_point"]
    assert np.all(rest < -0.05)  # at rest the capture point is well inside both soles
    np.testing.assert_allclose(rest, mujoco_capture_rows(h12, h12.q_home, np.zeros(h12.nv), 0.02), atol=1e-9)
    rng = np.random.default_rng(11)
    for push, row in (
        (np.array([0.6, 0.0, 0.0]), 0),
        (np.array([-0.6, 0.0, 0.0]), 1),
        (np.array([0.0, 0.8, 0.0]), 2),
        (np.array([0.0, -0.8, 0.0]), 3),
    ):
        q, v = near_home(h12, rng, scale=0.01)
        v[:3] = push  # base linear velocity (LOCAL, base near level): the whole body moves with it
        r = residuals(h12, term, np.r_[q, v], h12.q_home[7:])["capture_point"]
        np.testing.assert_allclose(r, mujoco_capture_rows(h12, q, v, 0.02), atol=1e-9)
        assert r[row] > 0.0 and np.argmax(r) == row, (push, r)


def test_capture_point_jacobian_matches_manifold_finite_differences(h12, capture_terms):
    term = capture_terms["capture_point"]
    rng = np.random.default_rng(5)
    for q, v in fd_states(h12):
        x, u = np.r_[q, v], h12.q_home[7:] + rng.normal(scale=0.2, size=h12.nu)
        _, Rx, Ru = derivatives(h12, {"capture_point": term}, x, u)["capture_point"]
        fd = residual_fd(h12, term.residual, x, u)
        assert np.linalg.norm(Rx - fd) / max(np.linalg.norm(fd), 1.0) < 1e-6
        assert np.linalg.norm(Rx[:, h12.nv :]) > 1e-3  # the velocity enters through the CoM velocity
        assert not np.any(Ru)


# ------------------------------------------------------------ single support
def mujoco_single_support(robot, q, v, u, h_goal, stance, margin):
    """The single-support residuals on the sole ``stance`` from MuJoCo quantities only."""
    m, d = mujoco_moving(robot, q, v)
    root = robot.mj_root_body
    com, vcom = d.subtree_com[root].copy(), d.subtree_linvel[root].copy()
    site = robot.mj_site_id(stance)
    p_sole, rot = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3)
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, site, vel, 0)
    h = d.xpos[m.body("torso_link").id][2] - p_sole[2]
    s = h / np.sqrt(h * h + 0.45**2) - 0.4
    xi = com[:2] + vcom[:2] * np.sqrt(max(com[2] - p_sole[2], 0.1) / 9.81)
    ex = rot[:2, 0] / np.linalg.norm(rot[:2, 0])
    ey = np.array([-ex[1], ex[0]])
    a, b = (xi - p_sole[:2]) @ ex, (xi - p_sole[:2]) @ ey
    ax, by = 0.115 - margin, 0.04 - margin
    torso_b, pelvis_b = m.body("torso_link").id, m.body("pelvis").id
    z_torso, z_pelvis = d.xmat[torso_b].reshape(3, 3)[:, 2], d.xmat[pelvis_b].reshape(3, 3)[:, 2]
    z_feet = [d.site_xmat[robot.mj_site_id(n)].reshape(3, 3)[:, 2] for n in robot.foot_frames]  # both soles' own
    ez = np.array([0.0, 0.0, 1.0])
    return {
        "upright": np.r_[z_torso[2] - 1.0, 0.3 * (z_pelvis[2] - 1.0), 0.1 * s * (z_feet[0] - ez), 0.1 * s * (z_feet[1] - ez)],
        "height": np.array([h - h_goal]),
        "balance": s * (com[:2] + 0.3 * vcom[:2] - p_sole[:2]),
        "foot_velocity": s * (vcom[:2] - vel[3:5]),
        "capture_point": np.array([a - ax, -ax - a, b - by, -by - b]),
    }


@pytest.mark.parametrize("stance", ["left_foot", "right_foot"])
def test_single_support_terms_match_mujoco_and_finite_differences(h12, stance):
    """On one sole: height above it, capture point over its origin, its velocity alone, its
    rectangle (inside at rest, outside under a push), and exact Jacobians at random states."""
    ndx, nu = 2 * h12.nv, h12.nu
    single = {t.name: t for t in standing_terms(h12, ndx, nu, capture_weight=1.0, support=stance)}
    double = {t.name: t for t in standing_terms(h12, ndx, nu, capture_weight=1.0)}
    assert tuple(single) == (*NAMES, "capture_point")
    h_goal = home_torso_height(h12)
    rng = np.random.default_rng(31)
    states = [near_home(h12, rng, scale=0.01)] + [random_state(h12, rng) for _ in range(2)]
    states.append(near_home(h12, rng, push=1.5))
    outside = 0
    for q, v in states:
        x, u = np.r_[q, v], h12.q_home[7:] + rng.normal(scale=0.2, size=nu)
        got = residuals(h12, single, x, u)
        want = mujoco_single_support(h12, q, v, u, h_goal, stance, 0.03)
        for name, value in want.items():
            np.testing.assert_allclose(got[name], value, atol=1e-9, err_msg=name)
        outside += bool(np.any(got["capture_point"] > 0.0))
        # the terms that do not read the support are the double-support ones
        two = residuals(h12, double, x, u)
        for name in ("com_velocity", "joint_velocity", "posture", "control"):
            np.testing.assert_array_equal(got[name], two[name])
        analytic = derivatives(h12, single, x, u)
        for name, term in single.items():
            _, Rx, _ = analytic[name]
            fd = residual_fd(h12, term.residual, x, u)
            assert np.linalg.norm(Rx - fd) / max(np.linalg.norm(fd), 1.0) < 1e-6, name
    assert outside >= 1  # the pushed and the random states leave the one sole's rectangle
    rest = residuals(h12, single, np.r_[h12.q_home, np.zeros(h12.nv)], h12.q_home[7:])
    assert np.all(rest["capture_point"][:2] < 0.0)  # along the sole, the CoM at home is inside it
    with pytest.raises(CostConfigError, match="support"):
        standing_terms(h12, ndx, nu, support="pelvis")
