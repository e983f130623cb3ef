"""How fast would a compiled knot be? A probe for the real-time issue, not a controller part.

Builds the H12's forward kinematics to every CPS site as one CasADi expression (free flyer and
revolute joints from the Pinocchio model), with a CPS-style proximity residual per site against a
predicted obstacle centre (rectified ``r_max - (|p_site - c| - radius)``), and its Jacobian in the
configuration tangent (the free flyer's local twist, as Pinocchio's ``integrate``). It then times,
per knot, over a horizon of ``--knots`` knots:

* the library's path for the same quantities: Pinocchio kinematics and the site Jacobians
  (``framesForwardKinematics``, ``computeJointJacobians``, one ``getFrameJacobian`` per site);
* the CasADi function evaluated by its virtual machine, one ``map`` call over the horizon;
* the same, compiled with the C compiler (``-O1``, :func:`wbc_avoid.costs.symbolic.compile_function`),
  where one is found.

Then the Gauss-Newton blocks of the same residual with unit weights per site (its gradient
``J^T W r`` and Hessian ``J^T W J`` in the configuration tangent), as a cost term needs them:

* numpy's dense product alone (one batched ``matmul`` over the horizon, on Jacobians already in
  numpy), as the library's horizon batch forms its blocks (:class:`wbc_avoid.costs.horizon.HorizonCostBatch`);
* kinematics, r, gradient and Hessian as one compiled CasADi function, whose symbolic sparsity
  skips the zero blocks (a site's Jacobian touches only its chain's joints).

The values and Jacobians are checked against Pinocchio's (1e-9), the blocks against numpy's
product. Ratios come from one run.

    python benchmarks/compiled_knot_probe.py --knots 24
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402


def site_positions(model: pin.Model, frames: list[int], q, dq):
    """World positions (3 x n) of ``frames`` at ``q ⊕ dq`` (dq the tangent, free-flyer twist local):
    the library's symbolic kinematics (:class:`wbc_avoid.costs.symbolic_kinematics.SymbolicKinematics`)."""
    from wbc_avoid.costs.symbolic_kinematics import SymbolicKinematics

    kin = SymbolicKinematics(model, q, ca.SX.zeros(model.nv), ca.vertcat(dq, ca.SX.zeros(model.nv)), ca.SX.zeros(3))
    return ca.horzcat(*(kin.frame_placement(f)[1] for f in frames))


def knot_functions(model: pin.Model, frames: list[int], r_max: float = 0.15, radius: float = 0.15) -> tuple[ca.Function, ca.Function]:
    """CasADi functions of one knot: ``knot(q, c) -> (site positions and residual, their tangent
    Jacobian)`` and ``gauss_newton(q, c, w) -> (r, J^T (w r), J^T diag(w) J)`` of the proximity
    residual ``max(0, r_max - (|p_site - c| - radius))`` [m] per site, c the obstacle centre [m]."""
    q = ca.SX.sym("q", model.nq)
    dq = ca.SX.sym("dq", model.nv)
    centre = ca.SX.sym("c", 3)
    weights = ca.SX.sym("w", len(frames))
    sites = site_positions(model, frames, q, dq)
    dist = ca.sqrt(ca.sum1((sites - centre) ** 2)).T - radius
    residual = ca.fmax(0, r_max - dist)
    zero = ca.DM.zeros(model.nv)
    jac = ca.substitute(ca.jacobian(ca.vertcat(ca.vec(sites), residual), dq), dq, zero)
    val = ca.substitute(ca.vertcat(ca.vec(sites), residual), dq, zero)
    knot = ca.Function("knot", [q, centre], [val, jac])
    jr = ca.jacobian(residual, dq)
    blocks = [residual, jr.T @ (weights * residual), jr.T @ ca.diag(weights) @ jr]
    gauss_newton = ca.Function("gauss_newton", [q, centre, weights], [ca.substitute(b, dq, zero) for b in blocks])
    return knot, gauss_newton


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid import load_h12

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--knots", type=int, default=24)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    robot = load_h12()
    model, data = robot.model, robot.model.createData()
    frames = [int(f) for f in robot.cps_frame_ids]
    knot, gauss_newton = knot_functions(model, frames)
    horizon = knot.map(args.knots)
    gn_horizon = gauss_newton.map(args.knots)
    n, nv, T = len(frames), model.nv, args.knots  # noqa: N806

    rng = np.random.default_rng(0)
    qs = [pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq)) for _ in range(args.knots)]
    for qk in qs:
        qk[:3] = rng.uniform(-0.2, 0.2, 3)
    Q = np.column_stack(qs)  # noqa: N806
    C = np.tile(np.array([[0.3], [0.0], [1.2]]), (1, args.knots))  # noqa: N806

    # check against Pinocchio at the first knot
    v0, j0 = (np.array(a) for a in knot(qs[0], C[:, 0]))
    pin.framesForwardKinematics(model, data, qs[0])
    pin.computeJointJacobians(model, data, qs[0])
    ref = np.concatenate([data.oMf[f].translation for f in frames])
    jref = np.vstack([pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED)[:3] for f in frames])
    err_v = np.abs(v0[: 3 * len(frames), 0] - ref).max()
    err_j = np.abs(j0[: 3 * len(frames)] - jref).max()
    print(f"{len(frames)} CPS sites, {args.knots} knots; CasADi vs Pinocchio: positions {err_v:.1e} m, Jacobians {err_j:.1e}")
    if max(err_v, err_j) > 1e-9:
        sys.exit("the CasADi kinematics disagree with Pinocchio")

    def best(fn) -> float:
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return min(times) / args.knots

    def library():
        for qk in qs:
            pin.framesForwardKinematics(model, data, qk)
            pin.computeJointJacobians(model, data, qk)
            for f in frames:
                pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED)

    rows = [("Pinocchio from Python (kinematics + one getFrameJacobian per site)", best(library))]
    rows.append(("CasADi virtual machine, one map call", best(lambda: horizon(Q, C))))
    from wbc_avoid.costs import CostConfigError
    from wbc_avoid.costs.symbolic import compile_function

    W = np.ones((n, T))  # noqa: N806
    gn_rows = []
    with tempfile.TemporaryDirectory() as tmp:  # a fresh folder: the build is timed, not read from the cache
        t = time.perf_counter()
        try:
            compiled = compile_function(horizon, Path(tmp))
            compiled_gn = compile_function(gn_horizon, Path(tmp))
        except CostConfigError as exc:
            print(f"not compiled: {exc}")
        else:
            build = time.perf_counter() - t
            difference = np.abs(np.array(compiled(Q, C)[1]) - np.array(horizon(Q, C)[1])).max()
            print(f"compiled vs virtual machine: {difference:.1e}; the C compiler (-O1) took {build:.1f} s for both functions")
            rows.append(("the same, compiled (C compiler, -O1)", best(lambda: compiled(Q, C))))
            value, jacobian = compiled(Q, C)
            jac = np.ascontiguousarray(np.asarray(ca.densify(jacobian))[3 * n :].reshape(n, T, nv).transpose(1, 0, 2))  # (T, n, nv)
            r = np.asarray(value)[3 * n :].T  # (T, n)
            wj, h_dense, g_dense = np.empty_like(jac), np.empty((T, nv, nv)), np.empty((T, nv, 1))

            def dense_blocks():  # the product alone, on dense Jacobians already in numpy
                np.multiply(jac, W.T[:, :, None], out=wj)
                np.matmul(wj.transpose(0, 2, 1), r[:, :, None], out=g_dense)
                np.matmul(jac.transpose(0, 2, 1), wj, out=h_dense)
                return g_dense[:, :, 0], h_dense

            g_ref, h_ref = (a.copy() for a in dense_blocks())
            _, g_out, h_out = compiled_gn(Q, C, W)
            g_sym = np.asarray(g_out).T
            h_sym = np.asarray(ca.densify(h_out)).reshape(nv, T, nv).transpose(1, 0, 2)
            err = max(np.abs(g_sym - g_ref).max(), np.abs(h_sym - h_ref).max())
            print(f"Gauss-Newton blocks, symbolic vs numpy's product: {err:.1e}; Hessian nonzeros {h_out.nnz() // T} of {nv * nv}")
            if err > 1e-9:
                sys.exit("the compiled Gauss-Newton blocks disagree with numpy's product")
            gn_rows.append(("numpy's dense product alone (batched matmul over the horizon)", best(dense_blocks)))
            gn_rows.append(("kinematics, r, gradient and Hessian: one compiled function", best(lambda: compiled_gn(Q, C, W))))
    base = rows[0][1]
    for name, t in rows:
        print(f"  {name:70s} {1e3 * t:7.3f} ms per knot  ({t / base:.2f}x)")
    if gn_rows:
        print("Gauss-Newton blocks of the proximity residual (gradient and Hessian in the configuration tangent):")
        base = gn_rows[0][1]
        for name, t in gn_rows:
            print(f"  {name:70s} {1e3 * t:7.3f} ms per knot  ({t / base:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
