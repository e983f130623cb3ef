"""Time of the cost library (standing + avoidance, obstacle in range) with derivatives.

Prints, for one knot, the calc / calc_diff time [us] of the standing sum and of every
avoidance term, the time of ``CostSum.calc`` + ``calc_diff`` over a 66-knot horizon,
the time to build those 66 knots' cost terms, and (``--mpc``) the AvoidMPC build
time and the time per replan with the obstacle approaching a torso site.

Then the MPC's per-knot library (standing + effort + contact wrench cone + avoidance, on
IntegratedActionModel knots, obstacle in range at every other knot), calc + calc_diff over
the horizon, for each evaluation path of the symbolic residuals, in one run:
per-residual CasADi (interpreted / compiled C), fused per FeatureGroup (interpreted /
compiled C) and the hand-written numpy terms (wbc_avoid.costs.numpy_terms: same features,
groups and chain rule, numpy instead of CasADi for g and dg/dphi); the paths are checked
equal first, ratios are against the default.

    OPENBLAS_NUM_THREADS=1 python benchmarks/cost_library.py [--sensors cps] [--mpc] [--no-compiled]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

import wbc_avoid  # noqa: E402
from wbc_avoid.costs import (  # noqa: E402
    OBSTACLE,
    CostSum,
    CostTerm,
    Norm,
    NormKind,
    symbolic,  # noqa: E402
)
from wbc_avoid.costs.avoidance import AvoidanceConfig, avoidance_terms  # noqa: E402
from wbc_avoid.costs.contact_costs import contact_terms  # noqa: E402
from wbc_avoid.costs.features import JointPositions, JointVelocities  # noqa: E402
from wbc_avoid.costs.numpy_terms import numpy_terms  # noqa: E402
from wbc_avoid.costs.standing import standing_terms  # noqa: E402
from wbc_avoid.costs.symbolic import SymbolicResidual  # noqa: E402
from wbc_avoid.dynamics import IntegratedActionModel  # noqa: E402
from wbc_avoid.kinematics import update_kinematics, update_kinematics_derivatives  # noqa: E402
from wbc_avoid.state import StateMultibody  # noqa: E402


def best(f, n=200, reps=5):
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(n):
            f()
        out.append((time.perf_counter() - t) / n)
    return min(out) * 1e6


def scene(robot, rng):
    q = robot.q_home.copy()
    q[7:] += rng.uniform(-0.05, 0.05, robot.nu)
    v = rng.normal(scale=0.1, size=robot.nv)
    data = robot.model.createData()
    update_kinematics(robot.model, data, q, v)
    update_kinematics_derivatives(robot.model, data, q)
    site = int(robot.cps_frame_ids[len(robot.cps_frame_ids) // 2])
    p_site = data.oMf[site].translation
    p_obs = p_site + np.array([0.25, 0.05, 0.0])  # surface 0.1 m off the site
    return np.r_[q, v], data, p_obs


def effort_residual(robot, model, ndx, nu, compile=False):
    """The MPC's effort term (wbc_avoid.task.effort_residual) with a compile switch."""
    act = model.actuation
    features = [JointPositions("qj", robot.model), JointVelocities("vj", robot.model)]

    def expression(phi, p, u):
        return (p["kp"] * (u - phi["qj"]) - p["kd"] * phi["vj"]) / p["tau_max"]

    params = {"kp": act.kp, "kd": act.kd, "tau_max": robot.effort_limit}
    return SymbolicResidual("effort", features, expression, params, ndx, nu, uses_u=True, compile=compile, cache_key=("effort", robot.name))


def mpc_knots(robot, sensors: str, n: int, compile: bool, fuse: bool, seed: int = 3, numpy: bool = False):
    """n running knots built as AvoidMPC._knot does, each with its two evaluation points, dynamics run once.

    ``numpy``: every term with a hand-written numpy g (wbc_avoid.costs.numpy_terms) uses it instead of CasADi.
    """
    old = symbolic.FUSE_GROUPS
    symbolic.FUSE_GROUPS = fuse
    try:
        rng = np.random.default_rng(seed)
        cfg = AvoidanceConfig(sensors=sensors)
        knots = []
        for k in range(n):
            am = IntegratedActionModel.from_robot(robot, dt=0.015, actuation="pd")
            ndx, nu = am.state.ndx, am.nu
            x, pd, p_obs = scene(robot, rng)
            terms = list(standing_terms(robot, ndx, nu, compile=compile))
            terms.append(CostTerm("effort", effort_residual(robot, am, ndx, nu, compile), Norm(NormKind.QUADRATIC), 10.0))
            terms += contact_terms(robot, ndx, nu, weight=100.0, compile=compile)
            avoid = avoidance_terms(robot, cfg, ndx, nu, compile=compile)
            if k % 2 == 0:  # in range of the torso sites at every other knot
                for t in avoid:
                    t.residual.set_knot_parameter(OBSTACLE, p_obs)
            terms += avoid
            if numpy:
                terms = numpy_terms(terms)  # same features, groups and obstacle; numpy g
            cs = CostSum(am.state, nu)
            for t in terms:
                cs.add(t)
            am.costs = cs
            data = am.create_data()
            x2 = x.copy()
            x2[7 : robot.nq] += rng.uniform(-0.01, 0.01, robot.nu)
            u = np.array(robot.u_home) + rng.normal(scale=0.02, size=nu)
            am.calc(data, x, u)
            am.calc_diff(data, x, u)  # the knot's contact forces and their derivatives
            knots.append((am, data, (x, x2), u))
        return knots
    finally:
        symbolic.FUSE_GROUPS = old


def library_paths(robot, sensors: str, n: int, compiled: bool) -> None:
    """Time the MPC library over n knots for every evaluation path (module docstring)."""
    model, nq = robot.model, robot.nq
    paths = [
        ("CasADi interpreted, per residual", False, False, False),
        ("CasADi fused per FeatureGroup (default)", False, True, False),
        ("numpy hand-written g, grouped per FeatureGroup", False, True, True),
    ]
    if compiled:
        paths += [("CasADi compiled C, per residual", True, False, False), ("CasADi compiled C, fused", True, True, False)]
    built = {}
    for label, comp, fuse, use_numpy in paths:
        t0 = time.perf_counter()
        built[label] = mpc_knots(robot, sensors, n, comp, fuse, numpy=use_numpy)
        print(f"  build {label}: {time.perf_counter() - t0:.1f} s")

    def sweep(knots, flip, costs=True):
        for am, d, pts, u in knots:
            xk = pts[flip]
            pd = d.pin_data
            update_kinematics(model, pd, xk[:nq], xk[nq:])
            update_kinematics_derivatives(model, pd, xk[:nq])
            if costs:
                am.costs.calc(d.costs, xk, u, pd)
                am.costs.calc_diff(d.costs, xk, u, pd)

    # every path gives the same numbers (a first sweep at the other point: the build evaluated
    # the knots inside IntegratedActionModel.calc, whose kinematics are not this loop's)
    for knots in built.values():
        sweep(knots, 1)
    ref = built[paths[0][0]]
    err = 0.0
    for label, *_ in paths[1:]:
        for flip in (0, 1):
            sweep(ref, flip)
            sweep(built[label], flip)
            for (_, da, _, _), (_, db, _, _) in zip(ref, built[label], strict=True):
                for name, ta in da.costs.terms.items():
                    tb = db.costs.terms[name]
                    scale = max(1.0, np.abs(ta.rdata.Rx).max())
                    err = max(err, np.abs(ta.rdata.r - tb.rdata.r).max(), np.abs(ta.rdata.Rx - tb.rdata.Rx).max() / scale)
    print(f"  max difference between paths (r, Rx relative): {err:.1e}")
    flips = {label: [0] for label in built}

    def run(label, costs=True):
        f = flips[label]
        f[0] ^= 1  # a new point at every pass: no cache is hit
        sweep(built[label], f[0], costs)

    times = {label: [] for label in built}
    for _ in range(3):  # interleaved rounds: the machine's load drifts
        for label in built:
            kin = best(lambda label=label: run(label, False), n=3, reps=3)
            times[label].append(best(lambda label=label: run(label), n=3, reps=3) - kin)
    default = paths[1][0]
    t_def = min(times[default])
    for label in built:
        t = min(times[label])
        print(f"  {label}: {t / 1e3:.2f} ms  ({t / t_def:.2f} x default)")
    print(f"  default: {default} (symbolic.FUSE_GROUPS = {symbolic.FUSE_GROUPS}, compile=False)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sensors", default="cps")
    ap.add_argument("--mpc", action="store_true")
    ap.add_argument("--knots", type=int, default=66)
    ap.add_argument("--no-compiled", action="store_true", help="skip the compiled-C paths (they need a C compiler)")
    args = ap.parse_args()
    robot = wbc_avoid.load_h12()
    state = StateMultibody(robot.model)
    ndx, nu = state.ndx, robot.nu
    cfg = AvoidanceConfig(sensors=args.sensors)
    rng = np.random.default_rng(0)
    x, pd, p_obs = scene(robot, rng)
    u = np.array(robot.u_home)

    t0 = time.perf_counter()
    knots = []
    for _ in range(args.knots):
        stand = CostSum(state, nu)
        for t in standing_terms(robot, ndx, nu):
            stand.add(t)
        avoid = avoidance_terms(robot, cfg, ndx, nu)
        for t in avoid:
            t.residual.set_knot_parameter(OBSTACLE, p_obs)
        full = CostSum(state, nu)
        for t in list(stand) + avoid:
            full.add(t)
        knots.append((stand, avoid, full))
    build = time.perf_counter() - t0
    print(f"build {args.knots} knots' cost terms: {build * 1e3:.0f} ms")

    stand, avoid, full = knots[0]
    x2 = scene(robot, np.random.default_rng(1))[0]
    model, nq = robot.model, robot.nq
    # Alternate two points on one Pinocchio data, updating its kinematics (as a knot does):
    # no cache is ever hit. The kinematics time is measured alone and subtracted.
    points = (x, x2)

    def kin(xx):
        update_kinematics(model, pd, xx[:nq], xx[nq:])
        update_kinematics_derivatives(model, pd, xx[:nq])

    def kin_only():
        for xx in points:
            kin(xx)

    t_kin = best(kin_only) / 2
    print(f"kinematics update alone (subtracted below): {t_kin:.1f} us")

    def split(calc, diff) -> tuple[float, float]:
        """Per-point time [us] of calc and of calc_diff after it (kinematics subtracted)."""

        def calc_only():
            for xx in points:
                kin(xx)
                calc(xx)

        def calc_and_diff():
            for xx in points:
                kin(xx)
                calc(xx)
                diff(xx)

        c = best(calc_only) / 2
        return c - t_kin, best(calc_and_diff) / 2 - c

    sd = stand.create_data()
    c, d = split(lambda xx: stand.calc(sd, xx, u, pd), lambda xx: stand.calc_diff(sd, xx, u, pd))
    print(f"standing sum: calc {c:.1f} us, calc_diff {d:.1f} us")
    s_terms = [(t.residual, sd.terms[t.name].rdata) for t in stand]

    def r_calc(xx):
        for res, rd in s_terms:
            res.calc(rd, xx, u, pd)

    def r_diff(xx):
        for res, rd in s_terms:
            res.calc_diff(rd, xx, u, pd)

    c, d = split(r_calc, r_diff)
    print(f"  standing residuals only (no norms, no sum): calc {c:.1f} us, calc_diff {d:.1f} us")
    for term in avoid:
        res = term.residual
        rd = res.create_data()
        res.calc(rd, x, u, pd)
        c, d = split(lambda xx, res=res, rd=rd: res.calc(rd, xx, u, pd), lambda xx, res=res, rd=rd: res.calc_diff(rd, xx, u, pd))
        print(f"  {term.name} (alone): calc {c:.1f} us, calc_diff {d:.1f} us")
    ad = CostSum(state, nu)
    for t in avoid:
        ad.add(t)
    add = ad.create_data()
    c, d = split(lambda xx: ad.calc(add, xx, u, pd), lambda xx: ad.calc_diff(add, xx, u, pd))
    print(f"avoidance sum: calc {c:.1f} us, calc_diff {d:.1f} us")
    # horizon: each knot its own kinematics data, x slightly different
    datas = []
    for _k, (_s, _a, full) in enumerate(knots):
        xa, pdk, _ = scene(robot, rng)
        xb = scene(robot, rng)[0]
        datas.append((full, full.create_data(), (xa, xb), pdk))
    flip = [0]

    def horizon(costs=True):
        flip[0] ^= 1  # a new point at every pass: no cache is hit
        for full, cd, pts, pdk in datas:
            xk = pts[flip[0]]
            update_kinematics(model, pdk, xk[:nq], xk[nq:])
            update_kinematics_derivatives(model, pdk, xk[:nq])
            if costs:
                full.calc(cd, xk, u, pdk)
                full.calc_diff(cd, xk, u, pdk)

    horizon()
    t_h = best(horizon, n=4, reps=5) - best(lambda: horizon(False), n=4, reps=5)
    print(f"full library over {args.knots} knots, calc + calc_diff (kinematics subtracted): {t_h / 1e3:.2f} ms")
    lib = f"standing + effort + contact + {args.sensors} avoidance"
    print(f"MPC library ({lib}) over {args.knots} knots, calc + calc_diff (kinematics subtracted):")
    library_paths(robot, args.sensors, args.knots, not args.no_compiled)

    if args.mpc:
        from wbc_avoid.mpc import AvoidMPC
        from wbc_avoid.sim import Observation

        t0 = time.perf_counter()
        mpc = AvoidMPC(robot, sensors=args.sensors)
        print(f"AvoidMPC build: {time.perf_counter() - t0:.2f} s")
        q = robot.q_home.copy()
        v = np.zeros(robot.nv)
        data = robot.model.createData()
        update_kinematics(robot.model, data, q, v)
        site = data.oMf[int(robot.cps_frame_ids[len(robot.cps_frame_ids) // 2])].translation
        p0 = site + np.array([0.45, 0.0, 0.0])
        vel = np.array([-5.0, 0.0, 0.0])
        mpc.reset(Observation(0.0, q, v, p0, vel))
        times = []
        for k in range(5):
            t = 0.02 * k
            obs = Observation(t, q, v, p0 + vel * t * 0.1, vel)
            t1 = time.perf_counter()
            mpc.act(obs)
            times.append(time.perf_counter() - t1)
        print("replan times [s]: " + ", ".join(f"{s:.3f}" for s in times))


if __name__ == "__main__":
    main()
