"""Skin features and avoidance terms: Jacobians against finite differences, MuJoCo ground truth, direct evaluation, config."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import kinematics_at, mujoco_at, random_state, set_obstacle

from wbc_avoid import InvalidInputError
from wbc_avoid.costs import OBSTACLE, CostConfigError, CostSum, NormKind
from wbc_avoid.costs.avoidance import TERM_NAMES, AvoidanceConfig, avoidance_terms
from wbc_avoid.costs.skin_features import CPSDistances, SiteAxes, SitePositions, ToFRanges
from wbc_avoid.sensors import ToFConfig, cps_distances_mujoco, tof_depths_mujoco
from wbc_avoid.state import StateMultibody

R_OBS = 0.15
EPS = 1e-6
MARGIN = 1e-4  # [m] distance of every active-set threshold from the evaluation point


# ------------------------------------------------------------------ helpers
def smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def cps_distances_pin(robot, pin_data, p_obs):
    pos = np.array([pin_data.oMf[int(f)].translation for f in robot.cps_frame_ids])
    return np.linalg.norm(pos - p_obs, axis=1) - R_OBS


def tof_zone_signature(feature: ToFRanges, pin_data, x):
    out = np.zeros(feature.size)
    feature.value(pin_data, x, out)
    return np.where(feature.has_hit, feature.zone, -1), out


def cone_gate(pos, axes, p_obs, cfg):
    """Smooth ToF cone model in plain numpy: surface distance s, FOV gate argument t, total gate."""
    rel = p_obs - pos
    dist = np.linalg.norm(rel, axis=1)
    s = dist - R_OBS
    cos_t = np.sum(axes * rel, axis=1) / dist
    sin_b = np.minimum(R_OBS / dist, 1.0)
    cos_b = np.sqrt(np.maximum(1 - sin_b**2, 1e-12))
    half = 0.5 * cfg.tof_fov
    t = (cos_t - (np.cos(half) * cos_b - np.sin(half) * sin_b)) / cfg.tof_fov_width
    gate = smoothstep((cfg.sensing_range - s) / cfg.width) * smoothstep(t)
    return s, t, gate


def thresholds(cfg: AvoidanceConfig):
    r = cfg.sensing_range
    return [r, r - cfg.width, cfg.cps_min_distance, cfg.tof_weight_floor, 0.0]


_TOF_CACHE: dict = {}


def tof_feature(robot, r, p_obs):
    key = (id(robot), r)
    if key not in _TOF_CACHE:
        _TOF_CACHE[key] = ToFRanges("t", robot, R_OBS, min(r, 4.0), no_hit=r)
    tof = _TOF_CACHE[key]
    tof.set_obstacle(p_obs)
    return tof


def signature(robot, cfg, x, p_obs):
    """Everything discrete at x: which side of each threshold every distance lies, ToF nearest zones and hits."""
    q = x[: robot.nq]
    pd = kinematics_at(robot, q)
    d = cps_distances_pin(robot, pd, p_obs)
    tof = tof_feature(robot, cfg.sensing_range, p_obs)
    zones, ranges = tof_zone_signature(tof, pd, x)
    pos = np.array([pd.oMf[int(f)].translation for f in robot.tof_frame_ids])
    axes = np.array([pd.oMf[int(f)].rotation[:, 2] for f in robot.tof_frame_ids])
    s, t, _ = cone_gate(pos, axes, p_obs, cfg)
    parts = [zones]
    for thr in thresholds(cfg):
        parts += [d <= thr, ranges <= thr, s <= thr]
    parts += [t <= 0.0, t <= 1.0]
    return np.concatenate([np.asarray(p, dtype=int) for p in parts])


def clear_of_thresholds(robot, cfg, x, p_obs):
    """True when every distance is at least MARGIN away from every threshold (no kink within FD reach)."""
    q = x[: robot.nq]
    pd = kinematics_at(robot, q)
    d = cps_distances_pin(robot, pd, p_obs)
    tof = tof_feature(robot, cfg.sensing_range, p_obs)
    _, ranges = tof_zone_signature(tof, pd, x)
    pos = np.array([pd.oMf[int(f)].translation for f in robot.tof_frame_ids])
    axes = np.array([pd.oMf[int(f)].rotation[:, 2] for f in robot.tof_frame_ids])
    s, t, _ = cone_gate(pos, axes, p_obs, cfg)
    hit = tof.has_hit
    for thr in thresholds(cfg):
        if np.any(np.abs(d - thr) < MARGIN) or np.any(np.abs(s - thr) < MARGIN) or np.any(np.abs(ranges[hit] - thr) < MARGIN):
            return False
    return not (np.any(np.abs(t) < 1e-3) or np.any(np.abs(t - 1) < 1e-3))


def obstacle_near(robot, rng, pd, sites="cps"):
    """An obstacle centre 0.02-0.2 m (surface) off a random site; ToF: roughly along the site's axis."""
    fids = robot.cps_frame_ids if sites == "cps" else robot.tof_frame_ids
    M = pd.oMf[int(fids[rng.integers(len(fids))])]
    if sites == "cps":
        direction = rng.normal(size=3)
    else:
        direction = M.rotation[:, 2] + 0.25 * rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return M.translation + (R_OBS + rng.uniform(0.02, 0.2)) * direction


def draw_case(robot, rng, cfg, sites="cps", min_cps=3, min_tof=2, both=False):
    """A random state and obstacle with several sensors in range and no threshold within FD reach."""
    state = StateMultibody(robot.model)
    for _ in range(200):
        q, v = random_state(robot, rng)
        x = np.r_[q, v]
        pd = kinematics_at(robot, q, v)
        p_obs = obstacle_near(robot, rng, pd, sites)
        n_cps = np.sum(cps_distances_pin(robot, pd, p_obs) <= cfg.sensing_range)
        tof = tof_feature(robot, cfg.sensing_range, p_obs)
        tof_zone_signature(tof, pd, x)
        n_tof = int(tof.has_hit.sum())
        enough = n_cps >= min_cps if sites == "cps" else n_tof >= min_tof
        if both:
            enough = n_cps >= min_cps and n_tof >= min_tof
        if enough and clear_of_thresholds(robot, cfg, x, p_obs):
            return state, x, pd, p_obs
    raise AssertionError("no admissible random case found")


def manifold_fd_x(robot, state, f, x, check=None):
    """Central differences of f(x) along the state tangent; check(xx) must equal check(x) at every FD point."""
    ref = None if check is None else check(x)
    cols = []
    for i in range(state.ndx):
        dx = np.zeros(state.ndx)
        dx[i] = EPS
        xp, xm = state.integrate(x, dx), state.integrate(x, -dx)
        if check is not None:
            assert np.array_equal(check(xp), ref) and np.array_equal(check(xm), ref), f"FD step {i} changes the active set"
        cols.append((f(xp) - f(xm)) / (2 * EPS))
    return np.stack(cols, axis=1)


def rel_err(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12)


CONFIGS = [
    AvoidanceConfig(sensors="cps"),
    AvoidanceConfig(sensors="cps", cps_form="code", weights="code"),
    AvoidanceConfig(sensors="cps_unnormalized", sensing_range=0.2),
    AvoidanceConfig(sensors="tof", sensing_range=0.3),
    AvoidanceConfig(sensors="cps+tof", sensing_range=0.25),
    AvoidanceConfig(sensors="cps", smooth=True),
    AvoidanceConfig(sensors="cps", cps_form="code", smooth=True),
    AvoidanceConfig(sensors="cps_unnormalized", smooth=True, sensing_range=0.2),
    AvoidanceConfig(sensors="tof", smooth=True, sensing_range=0.3),
    AvoidanceConfig(sensors="cps+tof", smooth=True, smooth_width=0.03),
    AvoidanceConfig(sensors="cps_unnormalized", sensing_range=0.2, cps_inside="floor"),
]


def cfg_id(cfg):
    return f"{cfg.sensors}-{cfg.cps_form}-{'smooth' if cfg.smooth else 'hard'}-r{cfg.sensing_range}-{cfg.cps_inside}"


# ------------------------------------------------------------------ features
def skin_features(robot, r):
    m = robot.model
    return [
        CPSDistances("d", robot, R_OBS),
        CPSDistances("d_gated", robot, R_OBS, active_range=r),
        SitePositions("p", m, robot.cps_frame_ids, R_OBS),
        SitePositions("p_gated", m, robot.cps_frame_ids, R_OBS, active_range=r),
        SiteAxes("a", m, robot.tof_frame_ids, 2, R_OBS),
        SiteAxes("a_gated", m, robot.tof_frame_ids, 2, R_OBS, active_range=r),
        ToFRanges("range", robot, R_OBS, r),
    ]


@pytest.mark.parametrize("sites", ["cps", "tof"])
def test_feature_jacobians_against_finite_differences(h12, sites):
    cfg = AvoidanceConfig(sensors="cps+tof", sensing_range=0.3)
    rng = np.random.default_rng(101 if sites == "cps" else 202)
    nv = h12.nv
    for _ in range(2):
        state, x, pd, p_obs = draw_case(h12, rng, cfg, sites, min_cps=3, min_tof=1, both=True)
        feats = skin_features(h12, cfg.sensing_range)
        for f in feats:
            f.set_obstacle(p_obs)

        def val(xx, feats=feats):
            pdx = kinematics_at(h12, xx[: h12.nq])
            outs = [np.zeros(f.size) for f in feats]
            for f, out in zip(feats, outs, strict=True):
                f.value(pdx, xx, out)
            return np.concatenate(outs)

        fd_all = manifold_fd_x(h12, state, val, x, check=lambda xx, p_obs=p_obs: signature(h12, cfg, xx, p_obs))
        offsets = np.cumsum([0] + [f.size for f in feats])
        for i, f in enumerate(feats):
            jac = np.zeros((f.size, state.ndx))
            f.value(pd, x, np.zeros(f.size))
            f.jacobian(pd, x, jac)
            fd = fd_all[offsets[i] : offsets[i + 1]]
            assert np.all(jac[:, nv:] == 0.0)
            rows = f.active_rows()
            assert 0 < rows.size, f.name
            assert rel_err(jac[rows], fd[rows]) <= 1e-5, (f.name, rel_err(jac[rows], fd[rows]))
            others = np.setdiff1d(np.arange(f.size), rows)
            assert np.all(jac[others] == 0.0)
            if f.name in ("d", "p", "a"):  # ungated: every row
                assert rows.size == f.size
            if isinstance(f, ToFRanges):
                np.testing.assert_array_equal(fd[others], 0.0)  # no hit: constant sentinel
            if f.name == "d_gated":  # gated rows are the sensors that cannot be active
                d = np.zeros(f.size)
                f.value(pd, x, d)
                np.testing.assert_array_equal(rows, np.flatnonzero(d <= cfg.sensing_range))


def site_inside_obstacle(robot, rng, frame_ids):
    """A random state with site k of ``frame_ids`` 3-12 cm deep in the obstacle: (x, pin data, k, p_obs, signed depth [m])."""
    q, v = random_state(robot, rng)
    pd = kinematics_at(robot, q, v)
    k = int(rng.integers(len(frame_ids)))
    site = pd.oMf[int(frame_ids[k])].translation.copy()
    direction = rng.normal(size=3)
    p_obs = site + rng.uniform(0.03, 0.12) * direction / np.linalg.norm(direction)
    return np.r_[q, v], pd, k, p_obs, float(np.linalg.norm(site - p_obs) - R_OBS)


@pytest.mark.parametrize("inside", ["signed", "none"])
def test_tof_sensor_inside_the_obstacle(h12, inside):
    """A sensor inside the sphere (a predicted collision) reads its signed surface distance, or no hit."""
    rng = np.random.default_rng(404)
    state = StateMultibody(h12.model)
    r = 0.5
    tof = ToFRanges("range", h12, R_OBS, r, inside=inside)
    cfg = AvoidanceConfig(sensors="tof", sensing_range=r, tof_inside=inside)
    (prox,) = [t for t in avoidance_terms(h12, cfg, obstacle_radius=R_OBS) if t.name == "tof_proximity"]
    checked = 0
    for _ in range(3):
        x, pd, k, p_obs, depth = site_inside_obstacle(h12, rng, h12.tof_frame_ids)
        tof.set_obstacle(p_obs)
        out = np.zeros(tof.size)
        tof.value(pd, x, out)
        assert depth < -0.02
        set_obstacle([prox], p_obs)
        rd = prox.residual.create_data()
        prox.residual.calc(rd, x, None, pd)
        entries = rd.r
        if inside == "none":
            assert out[k] == r and not tof.has_hit[k]
            assert entries[k] == 0.0  # a predicted collision costs nothing: why "signed" is the default
            continue
        assert out[k] == pytest.approx(depth, abs=1e-12) and tof.penetrating[k]
        assert entries[k] == pytest.approx(1.0 - depth / r) and entries[k] > 1.0  # more than any reading outside
        jac = np.zeros((tof.size, state.ndx))
        tof.jacobian(pd, x, jac)
        assert k in tof.active_rows()

        def val(xx, tof=tof):
            o = np.zeros(tof.size)
            tof.value(kinematics_at(h12, xx[: h12.nq]), xx, o)
            return o

        def penetrating(xx, tof=tof):
            val(xx)
            return tof.penetrating.copy()

        fd = manifold_fd_x(h12, state, val, x, check=penetrating)
        assert rel_err(jac[k], fd[k]) <= 1e-6, rel_err(jac[k], fd[k])
        assert np.linalg.norm(jac[k]) > 0.5  # the radial direction moves the sensor out
        checked += 1
    assert checked == (3 if inside == "signed" else 0)
    with pytest.raises(CostConfigError, match="inside"):
        ToFRanges("range", h12, R_OBS, r, inside="exit")
    with pytest.raises(CostConfigError, match="tof_inside"):
        AvoidanceConfig(sensors="tof", tof_inside="exit")


@pytest.mark.parametrize("inside", ["linear", "floor"])
def test_cps_site_inside_the_obstacle_unnormalized(h12, inside):
    """Below the 1 cm floor the raw reading continues along its tangent ("linear") or stays flat ("floor")."""
    rng = np.random.default_rng(405)
    state = StateMultibody(h12.model)
    cfg = AvoidanceConfig(sensors="cps_unnormalized", sensing_range=0.2, cps_inside=inside)
    (prox,) = [t for t in avoidance_terms(h12, cfg, obstacle_radius=R_OBS) if t.name == "cps_proximity"]
    for _ in range(3):
        x, pd, k, p_obs, depth = site_inside_obstacle(h12, rng, h12.cps_frame_ids)
        set_obstacle([prox], p_obs)
        rd = prox.residual.create_data()
        prox.residual.calc(rd, x, None, pd)
        prox.residual.calc_diff(rd, x, None, pd)
        assert depth < -0.02
        if inside == "floor":
            assert rd.r[k] == pytest.approx(100.0)  # 1 / 1 cm, whatever the depth
            assert np.linalg.norm(rd.Rx[k]) == 0.0  # no way out: why "linear" is the default
            continue
        assert rd.r[k] == pytest.approx((0.02 - depth) / 1e-4) and rd.r[k] > 100.0 + 2e-2 / 1e-4

        def val(xx, prox=prox):
            d2 = prox.residual.create_data()
            prox.residual.calc(d2, xx, None, kinematics_at(h12, xx[: h12.nq], xx[h12.nq :]))
            return d2.r.copy()

        fd = manifold_fd_x(h12, state, val, x)
        assert rel_err(rd.Rx[k], fd[k]) <= 1e-6, rel_err(rd.Rx[k], fd[k])
        assert np.linalg.norm(rd.Rx[k]) > 0.5 / 1e-4  # |dz/dd| = 1 / floor^2, the site moves out radially
    with pytest.raises(CostConfigError, match="cps_inside"):
        AvoidanceConfig(sensors="cps_unnormalized", cps_inside="clamp")


def test_feature_values_match_mujoco_ground_truth(h12):
    rng = np.random.default_rng(7)
    geom = h12.mj_model.geom("obstacle").id
    r = 0.3
    cps_ids = [h12.mj_site_id(s) for s in h12.cps_sites]
    tof_ids = [h12.mj_site_id(s) for s in h12.tof_sites]
    n_hits = 0
    for k in range(6):
        q, v = random_state(h12, rng)
        x = np.r_[q, v]
        pd = kinematics_at(h12, q, v)
        p_obs = obstacle_near(h12, rng, pd, "cps" if k % 2 else "tof")
        mjd = mujoco_at(h12, q, p_obs)
        np.testing.assert_allclose(mjd.geom_xpos[geom], p_obs, atol=1e-12)
        feats = {f.name: f for f in skin_features(h12, r)}
        vals = {}
        for name, f in feats.items():
            f.set_obstacle(p_obs)
            vals[name] = np.zeros(f.size)
            f.value(pd, x, vals[name])
        d_truth = cps_distances_mujoco(h12, mjd, geom)
        np.testing.assert_allclose(vals["d"], d_truth, atol=1e-6)
        np.testing.assert_allclose(vals["d_gated"], d_truth, atol=1e-6)
        np.testing.assert_allclose(vals["p"].reshape(-1, 3), mjd.site_xpos[cps_ids], atol=1e-6)
        axes = mjd.site_xmat[tof_ids].reshape(-1, 3, 3)[:, :, 2]
        np.testing.assert_allclose(vals["a"].reshape(-1, 3), axes, atol=1e-6)
        depths = tof_depths_mujoco(h12, mjd, geom, ToFConfig(sensing_range=r), obstacle_only=True)
        truth = np.where(np.isfinite(depths).any(axis=1), depths.min(axis=1), r)
        centre = np.linalg.norm(mjd.site_xpos[tof_ids] - p_obs, axis=1)
        outside = centre > R_OBS  # inside the sphere: the signed surface distance by design
        assert outside.sum() >= len(tof_ids) - 15
        np.testing.assert_allclose(vals["range"][outside], truth[outside], atol=1e-6)
        np.testing.assert_allclose(vals["range"][~outside], centre[~outside] - R_OBS, atol=1e-6)
        n_hits += int(np.isfinite(depths).any(axis=1).sum())
    assert n_hits >= 6


# ------------------------------------------------------------------ terms
@pytest.mark.parametrize("cfg", CONFIGS, ids=cfg_id)
def test_term_jacobians_against_finite_differences(h12, cfg):
    terms = avoidance_terms(h12, cfg, obstacle_radius=R_OBS)
    assert tuple(t.name for t in terms) == cfg.term_names
    rng = np.random.default_rng(5 + CONFIGS.index(cfg))
    sites = "tof" if cfg.sensors == "tof" else "cps"
    for k in range(2):
        state, x, pd, p_obs = draw_case(h12, rng, cfg, "tof" if (cfg.uses_tof and k == 1) else sites)
        set_obstacle(terms, p_obs)
        datas = [t.residual.create_data() for t in terms]

        def val(xx, datas=datas):
            pdx = kinematics_at(h12, xx[: h12.nq], xx[h12.nq :])
            outs = []
            for t, d2 in zip(terms, datas, strict=True):
                t.residual.calc(d2, xx, None, pdx)
                outs.append(d2.r.copy())
            return np.concatenate(outs)

        fd_all = manifold_fd_x(h12, state, val, x, check=lambda xx, p_obs=p_obs: signature(h12, cfg, xx, p_obs))
        offsets = np.cumsum([0] + [t.residual.nr for t in terms])
        for i, term in enumerate(terms):
            res = term.residual
            rd = res.create_data()
            res.calc(rd, x, None, pd)
            res.calc_diff(rd, x, None, pd)
            fd = fd_all[offsets[i] : offsets[i + 1]]
            assert np.linalg.norm(fd) > 1e-3, (term.name, "obstacle not in range")
            assert rel_err(rd.Rx, fd) <= 1e-5, (term.name, rel_err(rd.Rx, fd))
            # the sparse product equals the dense chain rule
            np.testing.assert_allclose(rd.Rx, rd.J @ rd.Phi, rtol=0, atol=1e-12 * max(1.0, np.abs(rd.Rx).max()))


def reference_residuals(robot, cfg, mjd, geom):
    """Plain numpy from MuJoCo site positions, site frames, ray casts and subtree_com."""
    r, w = cfg.sensing_range, cfg.width
    com = mjd.subtree_com[robot.mj_root_body]
    p_obs = mjd.geom_xpos[geom]

    def eq6(weights, points, ref):
        total = weights.sum()
        if total <= 0:
            return np.zeros(2)
        est = weights @ points / total
        delta = com[:2] - est
        dist = np.linalg.norm(delta)
        c = (dist - cfg.d_des) * delta / dist
        return c * smoothstep(total / ref) if cfg.smooth else c

    out = {}
    if cfg.uses_cps:
        ids = [robot.mj_site_id(s) for s in robot.cps_sites]
        pos = mjd.site_xpos[ids]
        d = np.linalg.norm(pos - p_obs, axis=1) - mjd.model.geom_size[geom, 0]
        z = 1.0 / np.maximum(d, 0.01)
        if cfg.cps_inside == "linear":
            z = np.where(d < 0.01, (0.02 - d) / 0.01**2, z)
        if cfg.sensors == "cps_unnormalized":
            entry, weight, ref = z, z, 1.0 / (r - w)
        elif cfg.cps_form == "code":
            entry, weight, ref = 1.0 - r * z, z, 1.0 / (r - w)
        else:
            entry, weight, ref = 1.0 - d / r, 1.0 - d / r, w / r
        gate = smoothstep((r - d) / w) if cfg.smooth else (d <= r).astype(float)
        out["cps_proximity"] = entry * gate
        out["cps_com_offset"] = eq6(weight * gate, pos[:, :2], ref)
    if cfg.uses_tof:
        ids = [robot.mj_site_id(s) for s in robot.tof_sites]
        pos = mjd.site_xpos[ids]
        axes = mjd.site_xmat[ids].reshape(-1, 3, 3)[:, :, 2]
        if cfg.smooth:
            s, _, gate = cone_gate(pos, axes, p_obs, cfg)
            out["tof_proximity"] = (1 - s / r) * gate
            weight = gate / np.maximum(s, 0.1)
            hits = pos[:, :2] + s[:, None] * axes[:, :2]
            out["tof_com_offset"] = eq6(weight, hits, 1.0 / max(0.1, r - w))
        else:
            depths = tof_depths_mujoco(robot, mjd, geom, ToFConfig(sensing_range=min(r, 4.0)), obstacle_only=True)
            # design choice of ToFRanges: a sensor inside the sphere reads its signed surface distance
            # (MuJoCo would see the exit)
            centre = np.linalg.norm(pos - p_obs, axis=1)
            inside = centre <= mjd.model.geom_size[geom, 0]
            rng_ = np.where(inside, centre - R_OBS, depths.min(axis=1))  # inf without a hit
            active = rng_ < r
            out["tof_proximity"] = np.where(active, 1 - rng_ / r, 0.0)
            weight = np.where(active, 1.0 / np.maximum(np.where(active, rng_, 1.0), 0.1), 0.0)
            hits = pos[:, :2] + np.where(active, np.maximum(rng_, 0.0), 0.0)[:, None] * axes[:, :2]
            out["tof_com_offset"] = eq6(weight, hits, None)
    return out


@pytest.mark.parametrize("cfg", CONFIGS, ids=cfg_id)
def test_terms_match_direct_evaluation(h12, cfg):
    rng = np.random.default_rng(300 + CONFIGS.index(cfg))
    geom = h12.mj_model.geom("obstacle").id
    terms = avoidance_terms(h12, cfg, obstacle_radius=R_OBS)
    nonzero = dict.fromkeys(cfg.term_names, 0)
    for k in range(4):
        q, v = random_state(h12, rng)
        x = np.r_[q, v]
        pd = kinematics_at(h12, q, v)
        p_obs = obstacle_near(h12, rng, pd, "tof" if (cfg.uses_tof and k % 2) else "cps")
        set_obstacle(terms, p_obs)
        ref = reference_residuals(h12, cfg, mujoco_at(h12, q, p_obs), geom)
        for term in terms:
            rd = term.residual.create_data()
            term.residual.calc(rd, x, None, pd)
            np.testing.assert_allclose(rd.r, ref[term.name], rtol=1e-6, atol=1e-6, err_msg=term.name)
            nonzero[term.name] += bool(np.any(rd.r != 0))
    assert all(n >= 2 for n in nonzero.values()), nonzero


@pytest.mark.parametrize("cfg", CONFIGS, ids=cfg_id)
def test_terms_vanish_out_of_range(h12, cfg):
    rng = np.random.default_rng(9)
    terms = avoidance_terms(h12, cfg, obstacle_radius=R_OBS)
    q, v = random_state(h12, rng)
    x = np.r_[q, v]
    pd = kinematics_at(h12, q, v)
    for p_obs in (None, q[:3] + np.array([3.0, 0.5, 0.2])):  # never set (far away), then 3 m off
        if p_obs is not None:
            set_obstacle(terms, p_obs)
        for term in terms:
            rd = term.residual.create_data()
            term.residual.calc(rd, x, None, pd)
            term.residual.calc_diff(rd, x, None, pd)
            assert np.all(rd.r == 0.0) and np.all(rd.Rx == 0.0), term.name
            assert np.isfinite(rd.J).all()
            assert term.norm.value(rd.r) == 0.0


def test_com_offset_is_safe_without_readings_and_at_the_obstacle(h12):
    """No reading: exactly 0 with finite derivatives; centroid under the CoM: finite."""
    cfg = AvoidanceConfig(sensors="cps")
    term = avoidance_terms(h12, cfg)[1]
    res = term.residual
    rd = res.create_data()
    rd.phi[:] = 0.0
    rd.phi[: len(h12.cps_sites)] = 1.0  # every sensor 1 m away: no reading
    rd.p[:] = res.params
    rd._eval()
    assert np.all(rd.r == 0.0) and np.isfinite(rd.J).all()
    # one sensor in range exactly below the CoM: d = 0
    n = len(h12.cps_sites)
    rd.phi[0] = 0.1
    rd.phi[n : n + 3] = [0.3, -0.2, 1.0]
    rd.phi[-3:] = [0.3, -0.2, 0.9]
    rd._eval()
    assert np.isfinite(rd.r).all() and np.isfinite(rd.J).all()


# ------------------------------------------------------------------ config
def test_weights_and_norms_follow_table_v(h12):
    table = {"cps_proximity": 200.0, "cps_com_offset": 100.0, "tof_proximity": 100.0, "tof_com_offset": 50.0}
    assert AvoidanceConfig(sensors="cps").term_weights() == {k: table[k] for k in TERM_NAMES[:2]}
    assert AvoidanceConfig(sensors="cps_unnormalized").term_weights() == {k: table[k] for k in TERM_NAMES[:2]}
    assert AvoidanceConfig(sensors="tof").term_weights() == {k: table[k] for k in TERM_NAMES[2:]}
    both = AvoidanceConfig(sensors="cps+tof").term_weights()
    assert both == table
    assert both["cps_proximity"] == 2 * both["tof_proximity"] and both["cps_com_offset"] == 2 * both["tof_com_offset"]
    assert AvoidanceConfig(sensors="cps", weights="code").term_weights() == {"cps_proximity": 2.0, "cps_com_offset": 1.0}
    code_both = AvoidanceConfig(sensors="cps+tof", weights="code").term_weights()
    assert code_both == {"cps_proximity": 2.0, "cps_com_offset": 1.0, "tof_proximity": 1.0, "tof_com_offset": 0.5}
    terms = {t.name: t for t in avoidance_terms(h12, AvoidanceConfig(sensors="cps+tof"))}
    assert {k: t.weight for k, t in terms.items()} == table
    for name in ("cps_proximity", "tof_proximity"):
        assert terms[name].norm.kind == NormKind.QUADRATIC
    for name in ("cps_com_offset", "tof_com_offset"):
        assert terms[name].norm.kind == NormKind.SMOOTH_ABS and terms[name].norm.p == 0.1
    assert terms["cps_proximity"].residual.nr == 63 and terms["tof_proximity"].residual.nr == 58
    assert terms["cps_com_offset"].residual.nr == 2 and terms["tof_com_offset"].residual.nr == 2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sensors": "lidar"}, "lidar"),
        ({"sensors": "CPS"}, "CPS"),
        ({"sensing_range": 0.0}, "sensing_range.*0.0"),
        ({"sensing_range": -0.25}, "sensing_range.*-0.25"),
        ({"sensing_range": float("nan")}, "sensing_range"),
        ({"sensing_range": "far"}, "sensing_range.*far"),
        ({"weights": "table"}, "table"),
        ({"cps_form": "raw"}, "raw"),
        ({"smooth_width": 0.5}, "smooth_width.*0.5"),
        ({"smooth_width": -0.01}, "smooth_width"),
        ({"d_des": 0.0}, "d_des"),
    ],
)
def test_bad_config_values_raise(kwargs, match):
    with pytest.raises(CostConfigError, match=match):
        AvoidanceConfig(**kwargs)


def test_the_obstacle_knot_parameter_checks_its_input(h12):
    """Every avoidance term reads the obstacle knot parameter; a sum of them hands it to each, and
    refuses a value of the wrong size or not finite (naming it) and a name no term reads."""
    terms = avoidance_terms(h12, AvoidanceConfig(sensors="cps+tof", smooth=True))
    costs = CostSum(StateMultibody(h12.model), h12.nu)
    for t in terms:
        assert dict(t.residual.knot_parameters) == {OBSTACLE: 3}
        costs.add(t)
    assert dict(costs.knot_parameters) == {OBSTACLE: 3}
    with pytest.raises(InvalidInputError, match="knot parameter 'obstacle' must be 3 finite numbers"):
        costs.set_knot_parameter(OBSTACLE, [0.0, 1.0])
    with pytest.raises(InvalidInputError, match="knot parameter 'obstacle' must be 3 finite numbers"):
        terms[0].residual.set_knot_parameter(OBSTACLE, [0.0, np.inf, 1.0])
    with pytest.raises(InvalidInputError, match="no cost term reads the knot parameter 'target'"):
        costs.set_knot_parameter("target", [0.0, 1.0, 2.0])
    costs.set_knot_parameter(OBSTACLE, [0.1, 0.2, 1.3])
    for t in terms:
        for f in t.residual.features:
            if hasattr(f, "p_obs"):
                np.testing.assert_array_equal(f.p_obs, [0.1, 0.2, 1.3])
    assert np.array_equal(terms[2].residual.get_param("p_obs"), [0.1, 0.2, 1.3])
    with pytest.raises(CostConfigError, match="AvoidanceConfig"):
        avoidance_terms(h12, {"sensors": "cps"})
