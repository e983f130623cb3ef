"""Our FDDP against Crocoddyl's SolverFDDP on the same standing OCP, in one process.

The OCP (both sides built from the same numbers): the H12 with torque actuation,
two 6D foot contacts (LOCAL, no Baumgarte), knots of 0.015 s, semi-implicit
Euler, quadratic costs (running costs integrated over dt, as Crocoddyl's Euler knots do):
state regularisation to x0, control regularisation,
CoM target 5 cm sideways, torso frame 10 cm down (running and terminal).
Both solvers start from the same warm start (x0 repeated, Crocoddyl's
quasi-static torques) with the same stopping threshold, one thread each
(Crocoddyl's ShootingProblem.nthreads is set to 1; ``--croc-threads`` changes it).

Needs Crocoddyl and a Pinocchio it was built against (crocoddyl 3.2.1 wheel:
``pip install pin==4.0.0 crocoddyl==3.2.1``); the script checks the versions.

    python benchmarks/solver_vs_crocoddyl.py [--horizons 33 66 132] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass

# One thread each: no multi-threaded BLAS under our numpy either (set before numpy is imported).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

import wbc_avoid  # noqa: E402
from wbc_avoid.costs import (  # noqa: E402
    CoMPositionResidual,
    ControlResidual,
    CostSum,
    CostTerm,
    FrameTranslationResidual,
    Norm,
    NormKind,
    StateResidual,
)
from wbc_avoid.dynamics import IntegratedActionModel  # noqa: E402
from wbc_avoid.solvers import ShootingProblem, SolverFDDP  # noqa: E402


@dataclass(frozen=True)
class StandingOCP:
    """The numbers both builders use."""

    dt: float = 0.015
    w_state: float = 1e-1
    w_control: float = 1e-3
    w_com: float = 1e3
    w_torso: float = 1e3
    terminal_factor: float = 10.0
    com_shift: tuple[float, float, float] = (0.0, 0.05, 0.0)
    torso_shift: tuple[float, float, float] = (0.0, 0.0, -0.10)
    torso_frame: str = "torso_link"


def targets(robot: wbc_avoid.Robot, ocp: StandingOCP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x0 = (q_home, 0), the CoM target and the torso target [m]."""
    data = robot.model.createData()
    q0 = np.array(robot.q_home)
    pin.framesForwardKinematics(robot.model, data, q0)
    com = pin.centerOfMass(robot.model, data, q0) + np.asarray(ocp.com_shift)
    torso = data.oMf[robot.frame_id(ocp.torso_frame)].translation + np.asarray(ocp.torso_shift)
    return np.r_[q0, np.zeros(robot.nv)], com, torso


def build_ours(robot: wbc_avoid.Robot, ocp: StandingOCP, T: int) -> ShootingProblem:
    x0, com, torso = targets(robot, ocp)
    nu = robot.nu
    quad = Norm(NormKind.QUADRATIC)
    frame = robot.frame_id(ocp.torso_frame)

    def knot(terminal: bool) -> IntegratedActionModel:
        model = IntegratedActionModel.from_robot(robot, dt=ocp.dt, actuation="torque")
        # Crocoddyl's Euler knots integrate the running cost over dt (cost = dt * l); do the same.
        f = ocp.terminal_factor if terminal else ocp.dt
        costs = CostSum(model.state, nu, terminal=terminal)
        costs.add(CostTerm("state", StateResidual(model.state, x0, nu), quad, f * ocp.w_state))
        if not terminal:
            costs.add(CostTerm("control", ControlResidual(nu, ndx=model.state.ndx), quad, f * ocp.w_control))
        costs.add(CostTerm("com", CoMPositionResidual(robot.model, com, nu), quad, f * ocp.w_com))
        costs.add(CostTerm("torso", FrameTranslationResidual(robot.model, frame, torso, nu), quad, f * ocp.w_torso))
        model.costs = costs
        return model

    running = [knot(False) for _ in range(T)]
    return ShootingProblem(x0, running, knot(True))


def build_crocoddyl(robot: wbc_avoid.Robot, ocp: StandingOCP, T: int):
    import crocoddyl

    x0, com, torso = targets(robot, ocp)
    # Crocoddyl recognises a floating base by the joint name "root_joint": rename it on a copy.
    model = pin.Model(robot.model)
    model.names[1] = "root_joint"
    state = crocoddyl.StateMultibody(model)
    actuation = crocoddyl.ActuationModelFloatingBase(state)
    nu = actuation.nu
    data = model.createData()
    pin.framesForwardKinematics(model, data, x0[: model.nq])
    frame = robot.frame_id(ocp.torso_frame)

    def knot(terminal: bool):
        contacts = crocoddyl.ContactModelMultiple(state, nu)
        for name in robot.foot_frames:
            fid = robot.frame_id(name)
            contacts.addContact(name, crocoddyl.ContactModel6D(state, fid, pin.SE3(data.oMf[fid]), pin.LOCAL, nu, np.zeros(2)))
        f = ocp.terminal_factor if terminal else 1.0
        costs = crocoddyl.CostModelSum(state, nu)
        costs.addCost("state", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelState(state, x0, nu)), f * ocp.w_state)
        if not terminal:
            costs.addCost("control", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelControl(state, nu)), ocp.w_control)
        costs.addCost("com", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelCoMPosition(state, com, nu)), f * ocp.w_com)
        costs.addCost(
            "torso", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelFrameTranslation(state, frame, torso, nu)), f * ocp.w_torso
        )
        dam = crocoddyl.DifferentialActionModelContactFwdDynamics(state, actuation, contacts, costs, 0.0, True)
        return crocoddyl.IntegratedActionModelEuler(dam, 0.0 if terminal else ocp.dt)

    return crocoddyl.ShootingProblem(x0, [knot(False) for _ in range(T)], knot(True))


def check_versions() -> None:
    import crocoddyl  # noqa: F401

    pin_version = tuple(int(x) for x in pin.__version__.split(".")[:2])
    try:
        from importlib.metadata import version

        croc = version("crocoddyl")
        libpin = version("libpinocchio")
    except Exception:  # pragma: no cover - metadata missing
        croc, libpin = "?", "?"
    print(f"pin {pin.__version__} (libpinocchio {libpin}), crocoddyl {croc}, numpy {np.__version__}")
    if croc.startswith("3.2") and pin_version != (4, 0):
        sys.exit(
            f"crocoddyl {croc} is built against libpinocchio 4.0.0; this environment has pin {pin.__version__}: results would be garbage"
        )


def _median_ms(f, reps: int) -> float:
    f()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def crocoddyl_split(solver, reps: int = 10) -> dict:
    """Crocoddyl's phases timed separately at its final iterate (medians of ``reps`` calls)."""
    problem = solver.problem
    xs, us = [np.array(x) for x in solver.xs], [np.array(u) for u in solver.us]
    solver.setCandidate(xs, us, False)
    problem.calc(xs, us)
    problem.calcDiff(xs, us)
    return {
        "calc_diff": _median_ms(lambda: problem.calcDiff(xs, us), reps),
        "backward": _median_ms(solver.backwardPass, reps),
        "forward_trial": _median_ms(lambda: solver.tryStep(0.5), reps),
    }


def run(T: int, robot: wbc_avoid.Robot, ocp: StandingOCP, max_iter: int, th_stop: float, croc_threads: int = 1) -> dict:
    import crocoddyl

    croc_problem = build_crocoddyl(robot, ocp, T)
    # Crocoddyl's ShootingProblem parallelises calc/calcDiff over the knots with OpenMP
    # (its default nthreads is the number of cores); ours is single-threaded.
    croc_problem.nthreads = croc_threads
    x0 = croc_problem.x0
    init_xs = [x0.copy() for _ in range(T + 1)]
    # Copy at once: the binding returns references into a temporary vector.
    init_us = [np.array(u, copy=True) for u in croc_problem.quasiStatic(init_xs[:-1])]
    if not all(np.all(np.isfinite(u)) and np.abs(u).max() < 1e3 for u in init_us):
        sys.exit("Crocoddyl's quasi-static warm start is not finite: broken Crocoddyl/Pinocchio pairing?")

    # Crocoddyl
    solver = crocoddyl.SolverFDDP(croc_problem)
    solver.th_stop = th_stop
    stamps: list[float] = []

    class Stamp(crocoddyl.CallbackAbstract):
        def __call__(self, s):  # noqa: D401
            stamps.append(time.perf_counter())

    solver.setCallbacks([Stamp()])
    c0 = time.thread_time()
    t0 = time.perf_counter()
    solver.solve(init_xs, init_us, max_iter, False)
    croc_cpu = time.thread_time() - c0
    croc_times = np.diff(np.r_[t0, stamps])
    croc = {
        "iterations": int(solver.iter) + 1,
        "cost": float(solver.cost),
        "ms_per_iter": 1e3 * float(np.median(croc_times)),
        "cpu_ms_per_iter": 1e3 * croc_cpu / (int(solver.iter) + 1),
        "threads": int(croc_problem.nthreads),
    }
    croc["split_ms"] = crocoddyl_split(solver)

    # Ours
    problem = build_ours(robot, ocp, T)
    # Crocoddyl 2.x/3.x's criterion: max(gap norm, |expected full-step improvement|) < th_stop (the
    # older sum |Qu|^2 stops at T = 132 after 31 iterations, ~1e-6 above Crocoddyl's cost).
    ours_solver = SolverFDDP(problem, th_stop=th_stop, stop_criterion="expected")
    trials = [0]
    forward_pass = ours_solver.forward_pass

    def counted_forward_pass(alpha: float):
        trials[0] += 1
        return forward_pass(alpha)

    ours_solver.forward_pass = counted_forward_pass  # line-search trials per iteration
    c0 = time.thread_time()
    sol = ours_solver.solve(np.array(init_xs), np.array(init_us), max_iter=max_iter)
    ours_cpu = time.thread_time() - c0
    durations = np.array([h.duration for h in sol.history])
    ours = {
        "iterations": sol.iterations,
        "cost": sol.cost,
        "ms_per_iter": 1e3 * float(np.median(durations)),
        "cpu_ms_per_iter": 1e3 * ours_cpu / max(sol.iterations, 1),
        "converged": sol.converged,
        "split_ms": {
            "calc_diff": 1e3 * sol.time_calc_diff / sol.iterations,
            "backward": 1e3 * sol.time_backward / sol.iterations,
            "forward": 1e3 * sol.time_forward / sol.iterations,
        },
        "trials_per_iter": trials[0] / max(sol.iterations, 1),
    }
    rel = abs(ours["cost"] - croc["cost"]) / abs(croc["cost"])
    return {"T": T, "ours": ours, "crocoddyl": croc, "ratio": ours["ms_per_iter"] / croc["ms_per_iter"], "cost_rel_diff": rel}


def _spread(values: list[float]) -> str:
    v = np.asarray(values)
    return f"median {np.median(v):.2f} (min {v.min():.2f}, max {v.max():.2f}, n={v.size})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[33, 66, 132])
    parser.add_argument("--max-iter", type=int, default=100)
    parser.add_argument("--th-stop", type=float, default=1e-9)
    parser.add_argument("--repeats", type=int, default=1, help="solve each horizon this many times; medians over all")
    parser.add_argument("--json", type=str, default=None)
    parser.add_argument(
        "--croc-threads",
        type=int,
        default=1,
        help="Crocoddyl's ShootingProblem.nthreads (default 1: one thread each, as ours; Crocoddyl's own default is the core count)",
    )
    args = parser.parse_args(argv)
    check_versions()
    robot = wbc_avoid.load_h12()
    ocp = StandingOCP()
    results = []
    header = f"{'T':>4} {'ours ms/it':>11} {'croc ms/it':>11} {'ratio':>6} {'iters ours/croc':>16}"
    print(header + f" {'cost ours':>14} {'cost croc':>14} {'rel diff':>9}")
    for T in args.horizons:
        runs = [run(T, robot, ocp, args.max_iter, args.th_stop, args.croc_threads) for _ in range(args.repeats)]
        r = runs[0]
        paired = [x["ratio"] for x in runs]  # each repeat's ours/Crocoddyl (run back to back)
        cpu = [x["ours"]["cpu_ms_per_iter"] / x["crocoddyl"]["cpu_ms_per_iter"] for x in runs]
        for key in ("ms_per_iter", "cpu_ms_per_iter"):
            for side in ("ours", "crocoddyl"):
                r[side][key] = float(np.median([x[side][key] for x in runs]))
        r["ratio"] = r["ours"]["ms_per_iter"] / r["crocoddyl"]["ms_per_iter"]
        r["paired_ratios"] = paired
        r["cpu_ratios"] = cpu
        results.append(r)
        print(
            f"{T:>4} {r['ours']['ms_per_iter']:>11.2f} {r['crocoddyl']['ms_per_iter']:>11.2f} {r['ratio']:>6.2f} "
            f"{r['ours']['iterations']:>7}/{r['crocoddyl']['iterations']:<8} {r['ours']['cost']:>14.8g} {r['crocoddyl']['cost']:>14.8g} "
            f"{r['cost_rel_diff']:>9.1e}"
        )
        split = r["ours"]["split_ms"]
        print(
            f"      ours per iteration: calc_diff {split['calc_diff']:.2f} ms, backward {split['backward']:.2f} ms, "
            f"forward {split['forward']:.2f} ms "
            f"({r['ours']['trials_per_iter']:.2f} line-search trials per iteration)"
        )
        print(
            f"      per repeat: ratio of median ms/it {_spread(r['paired_ratios'])}; "
            f"ratio of thread CPU time per iteration (mean over the iterations, less sensitive to other load) {_spread(r['cpu_ratios'])}"
        )
        cs = r["crocoddyl"]["split_ms"]
        print(
            f"      crocoddyl ({r['crocoddyl']['threads']} thread(s)) at its solution: calcDiff {cs['calc_diff']:.2f} ms, "
            f"backwardPass {cs['backward']:.2f} ms, one tryStep {cs['forward_trial']:.2f} ms"
        )
    if len(results) > 1:
        per_knot = [r["ours"]["ms_per_iter"] / r["T"] for r in results]
        print(f"ours ms per iteration per knot: {', '.join(f'{x:.3f}' for x in per_knot)} (linear in T when constant)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "ocp": vars(ocp) if hasattr(ocp, "__dict__") else {}}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
