"""Where a replan's time goes, against the real-time budget (issue 5's real-time factor target).

Runs AvoidMPC in closed loop on one trajectory and times, per replan, the derivatives
(``ShootingProblem.calc_diff``: knot dynamics and cost derivatives), the backward passes, the
line-search trials (``forward_pass``: rollouts with dynamics and cost values) and the rest.
It also times, at the last plan, the knots' contact dynamics alone (Pinocchio's
``constraintDynamics`` and its derivatives, nothing else) and scales them by the evaluations a
replan made: the floor that no cost evaluation, batching or Python work can go below with this
many knots and iterations. All figures come from one run, so the shares and the ratio to the budget hold under load even
when the absolute times move.

    python benchmarks/replan_budget.py                       # CPS 0.25 m, trajectory 0, 0.6 s
    python benchmarks/replan_budget.py --config tof --range 0.25 --mpc max_iter=1
    python benchmarks/replan_budget.py --range 0.15 --duration 3 --against standing_iter=null

``--against KEY=VALUE`` then runs the whole episode again with those options changed ("B") and
with the options as given ("A"), in interleaved rounds in this process, and prints the ratio of
their wall times: a speed ratio measured in one run, so it holds under load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# One BLAS thread, as the main job's workers (the backward pass's small products run ~2x slower threaded).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent


def _timed(counter: dict, key: str, fn):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            counter[key] += time.perf_counter() - t
            counter["n_" + key] += 1

    return wrapper


def dynamics_floor(mpc, repeats: int = 20) -> tuple[float, float]:
    """Seconds per knot of the contact dynamics ``calc`` and ``calc_diff`` (Pinocchio only) at the
    plan's states and the actuation torques of its controls, best of ``repeats`` passes over the
    horizon. Uses fresh dynamics datas, so the plan's datas are untouched."""
    problem = mpc.problem
    xs, us, nq = problem.xs, problem.us, problem.state.nq
    points = []
    for k, m in enumerate(problem.running_models):
        q, v = xs[k, :nq], xs[k, nq:]
        tau = m.actuation.calc(m.actuation.create_data(), q, v, us[k], m.implicit_dt).copy()
        points.append((m.dynamics, m.dynamics.create_data(), q.copy(), v.copy(), tau))
    best_calc = best_diff = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for dyn, dd, q, v, tau in points:
            dyn.calc(dd, q, v, tau)
        t1 = time.perf_counter()
        for dyn, dd, q, v, tau in points:  # each knot's own data holds its calc at this point
            dyn.calc_diff(dd, q, v, tau)
        t2 = time.perf_counter()
        best_calc, best_diff = min(best_calc, t1 - t0), min(best_diff, t2 - t1)
    return best_calc / len(points), best_diff / len(points)


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid import InvalidInputError
    from wbc_avoid.evaluation import episode_arguments, episode_setup, parse_options
    from wbc_avoid.sim import EpisodeConfig, run_episode

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    excluded = " (the first replan is excluded)"
    episode_arguments(p, sensing_range=0.25, trajectory=0, trajectories=HERE / "trajectories.json", duration=0.6, duration_help=excluded)
    p.add_argument("--against", action="append", default=[], metavar="KEY=VALUE", help="compare with these AvoidMPC options changed")
    p.add_argument("--rounds", type=int, default=2, help="--against: interleaved rounds of each episode (default 2)")
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error(f"--rounds must be >= 1, got {args.rounds}")
    robot, trajectory, mpc = episode_setup(p, args)
    try:
        options = parse_options(args.mpc)
        against = options | parse_options(args.against)
    except InvalidInputError as exc:
        p.error(str(exc))
    parts = ("derivatives", "backward", "line_search", "replan")
    counter = dict.fromkeys((*parts, "calc"), 0.0) | {f"n_{k}": 0 for k in (*parts, "calc")}
    mpc.problem.calc = _timed(counter, "calc", mpc.problem.calc)  # counted: a full evaluation of every knot
    mpc.problem.calc_diff = _timed(counter, "derivatives", mpc.problem.calc_diff)
    mpc.solver.backward_pass = _timed(counter, "backward", mpc.solver.backward_pass)
    mpc.solver.forward_pass = _timed(counter, "line_search", mpc.solver.forward_pass)
    plan = mpc.plan
    first: dict = {}
    durations: list[float] = []

    def timed_plan(observation):
        if not first:  # the obstacle's first sight (warmup_iter iterations) is not a steady-state replan
            t = time.perf_counter()
            out = plan(observation)
            first["time"] = time.perf_counter() - t
            first["iterations"] = mpc.stats_.iterations
            for key in counter:
                counter[key] = 0 if key.startswith("n_") else 0.0
            return out
        t = time.perf_counter()
        out = _timed(counter, "replan", plan)(observation)
        durations.append(time.perf_counter() - t)
        return out

    mpc.plan = timed_plan  # the episode applies what it returns
    record = run_episode(robot, mpc, trajectory, EpisodeConfig(duration=args.duration, record_targets=False))
    n = counter["n_replan"]
    if n == 0:
        sys.exit("no replan after the first one: give a longer --duration")
    stats = mpc.stats()
    budget = mpc.replan_period
    per = {k: counter[k] / n for k in parts}
    other = per["replan"] - per["derivatives"] - per["backward"] - per["line_search"]
    iterations = (stats["iterations"] - first["iterations"]) / n
    print(f"AvoidMPC {args.config} at {args.sensing_range} m, {mpc.T} knots, max_iter {mpc.max_iter}, trajectory {args.trajectory}:")
    sight = f"the first, at the obstacle's first sight, {1e3 * first['time']:.0f} ms"
    outcome = f"success {record.success}, hit {record.hit}, min clearance {record.min_clearance:.6f} m"
    print(f"  {n} replans after the first ({sight}); episode: {outcome}")
    print(f"  iterations per replan {iterations:.2f}, line-search trials per replan {counter['n_line_search'] / n:.2f}")
    print("  ms per replan (share):")
    for key in ("derivatives", "backward", "line_search"):
        print(f"    {key:12s} {1e3 * per[key]:8.1f}  ({per[key] / per['replan']:.0%})")
    print(f"    {'other':12s} {1e3 * other:8.1f}  ({other / per['replan']:.0%})")
    print(f"    {'total':12s} {1e3 * per['replan']:8.1f}")

    def per_knot(key: str) -> float:
        return 1e3 * counter[key] / max(counter["n_" + key], 1) / mpc.T

    print(f"  ms per knot: derivatives {per_knot('derivatives'):.3f} per evaluation, line-search trial {per_knot('line_search'):.3f}")
    med, p95, worst = np.percentile(durations, [50, 95, 100])
    over = float(np.mean(np.asarray(durations) > budget))
    times = f"median {1e3 * med:.1f} ms, p95 {1e3 * p95:.1f} ms, max {1e3 * worst:.1f} ms"
    print(f"  replan time: {times}; {over:.0%} over the {1e3 * budget:.0f} ms replan period")
    print(f"  real-time budget per replan at {1 / budget:.0f} Hz: {1e3 * budget:.0f} ms; replan / budget = {per['replan'] / budget:.1f}")
    t_calc, t_diff = dynamics_floor(mpc)
    calcs = (counter["n_line_search"] + counter["n_calc"]) / n  # rollouts and full evaluations per replan
    diffs = counter["n_derivatives"] / n
    floor = mpc.T * (calcs * t_calc + diffs * t_diff)
    print(
        f"  contact dynamics alone (Pinocchio): {1e3 * t_calc:.3f} ms per knot calc, {1e3 * t_diff:.3f} ms calc_diff;"
        f" x {mpc.T} knots x ({calcs:.2f} calcs + {diffs:.2f} calc_diffs) per replan = {1e3 * floor:.1f} ms,"
        f" floor / budget = {floor / budget:.2f}"
    )
    if args.against:
        compare(robot, trajectory, args, options, against)
    return 0


def compare(robot, trajectory, args, options_a: dict, options_b: dict) -> None:
    """Whole episodes with options A and B, interleaved ``args.rounds`` times: their wall-time ratio."""
    from wbc_avoid.evaluation import make_controller
    from wbc_avoid.sim import EpisodeConfig, run_episode

    walls: dict[str, list[float]] = {"A": [], "B": []}
    last = {}
    for _ in range(args.rounds):
        for name, options in (("A", options_a), ("B", options_b)):
            mpc = make_controller(robot, "mpc", args.config, args.sensing_range, options)
            last[name] = record = run_episode(robot, mpc, trajectory, EpisodeConfig(duration=args.duration, record_targets=False))
            walls[name].append(record.wall_time)
    ratio = float(np.median(np.divide(walls["B"], walls["A"])))
    rounds = f"{args.rounds} interleaved round{'s' if args.rounds > 1 else ''}"
    print(f"  against {' '.join(args.against)} (B; A: the options as given), {args.duration:g} s episodes, {rounds}:")
    for name in ("A", "B"):
        record = last[name]
        stats = record.controller_stats
        outcome = "success" if record.success else "hit" if record.hit else "fell" if record.fell else "failed"
        print(
            f"    {name}: wall {np.median(walls[name]):.1f} s, {stats['mean_iterations']:.2f} iterations per replan"
            f" (the first plan's included), {outcome}"
        )
    print(f"    wall B / A = {ratio:.2f} (median of the rounds' ratios)")


if __name__ == "__main__":
    sys.exit(main())
