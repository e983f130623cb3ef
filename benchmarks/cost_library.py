"""Time of the cost library (standing + avoidance, obstacle in range) with derivatives.

Prints, for one knot, the calc / calc_diff time [us] of the standing sum and of every
avoidance term, the time of ``CostSum.calc`` + ``calc_diff`` over a 66-knot horizon,
the time to build those 66 knots' cost terms, and (``--mpc``) the AvoidMPC build
time and the time per replan with the obstacle approaching a torso site.

    OPENBLAS_NUM_THREADS=1 python benchmarks/cost_library.py [--sensors cps] [--mpc]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

import wbc_avoid  # noqa: E402
from wbc_avoid.costs import CostSum  # noqa: E402
from wbc_avoid.costs.avoidance import AvoidanceConfig, avoidance_terms, set_obstacle  # noqa: E402
from wbc_avoid.costs.standing import standing_terms  # noqa: E402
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sensors", default="cps")
    ap.add_argument("--mpc", action="store_true")
    ap.add_argument("--knots", type=int, default=66)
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
        set_obstacle(avoid, p_obs)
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
    sd = stand.create_data()

    def s_calc():
        for xx in points:
            kin(xx)
            stand.calc(sd, xx, u, pd)

    def s_both():
        for xx in points:
            kin(xx)
            stand.calc(sd, xx, u, pd)
            stand.calc_diff(sd, xx, u, pd)

    c = best(s_calc) / 2
    print(f"standing sum: calc {c - t_kin:.1f} us, calc_diff {best(s_both) / 2 - c:.1f} us")
    s_terms = [(t.residual, sd.terms[t.name].rdata) for t in stand]

    def r_calc():
        for xx in points:
            kin(xx)
            for res, rd in s_terms:
                res.calc(rd, xx, u, pd)

    def r_both():
        for xx in points:
            kin(xx)
            for res, rd in s_terms:
                res.calc(rd, xx, u, pd)
            for res, rd in s_terms:
                res.calc_diff(rd, xx, u, pd)

    c = best(r_calc) / 2
    print(f"  standing residuals only (no norms, no sum): calc {c - t_kin:.1f} us, calc_diff {best(r_both) / 2 - c:.1f} us")
    for term in avoid:
        res = term.residual
        rd = res.create_data()
        res.calc(rd, x, u, pd)

        def one(res=res, rd=rd):
            for xx in points:
                kin(xx)
                res.calc(rd, xx, u, pd)

        def both(res=res, rd=rd):
            for xx in points:
                kin(xx)
                res.calc(rd, xx, u, pd)
                res.calc_diff(rd, xx, u, pd)

        c = best(one) / 2
        print(f"  {term.name} (alone): calc {c - t_kin:.1f} us, calc_diff {best(both) / 2 - c:.1f} us")
    ad = CostSum(state, nu)
    for t in avoid:
        ad.add(t)
    add = ad.create_data()

    def a_calc():
        for xx in points:
            kin(xx)
            ad.calc(add, xx, u, pd)

    def a_both():
        for xx in points:
            kin(xx)
            ad.calc(add, xx, u, pd)
            ad.calc_diff(add, xx, u, pd)

    c = best(a_calc) / 2
    print(f"avoidance sum: calc {c - t_kin:.1f} us, calc_diff {best(a_both) / 2 - c:.1f} us")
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
