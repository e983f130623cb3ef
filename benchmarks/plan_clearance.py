"""Does each replan's plan itself still collide? The predicted clearance along every plan.

Runs AvoidMPC in closed loop on one or more trajectories. After every replan it takes the plan's
states and the obstacle positions predicted at the knot times, and computes the smallest signed
distance (coal, every collision shape of the robot) between them over the horizon. That is
what the plan expects, whatever its sensors read. Per trajectory it prints the episode's outcome,
that clearance at the first replan and at the last one before the episode ends (the hit, or
``--duration``), and how many of those replans predict a collision (clearance < 0).

    python benchmarks/plan_clearance.py --config tof --trajectory 26          # ToF 0.25 m
    python benchmarks/plan_clearance.py --config cps --range 0.15 --indices 23,26 --verbose
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run(robot, mpc, trajectory, duration: float) -> tuple[object, list[tuple[float, float, int, str]]]:
    """One closed-loop episode; returns (record, [(replan time [s], clearance [m], knot, shape)])."""
    from wbc_avoid.sensors.clearance import ClearanceModel
    from wbc_avoid.sim import EpisodeConfig, run_episode

    clearance = ClearanceModel(robot, obstacle_radius=mpc.config_radius)
    cdata, pdata = clearance.create_data(), robot.model.createData()
    log: list[tuple[float, float, int, str]] = []
    plan = mpc.plan

    def logged_plan(observation):
        out = plan(observation)
        obstacle = mpc.obstacle_model.predict(observation, mpc.knot_times)
        log.append((observation.time, *clearance.along(cdata, pdata, mpc.problem.xs, obstacle)))
        return out  # the episode applies it

    mpc.plan = logged_plan
    record = run_episode(robot, mpc, trajectory, EpisodeConfig(duration=duration, record_targets=False))
    return record, log


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid import load_h12
    from wbc_avoid.evaluation import episode_arguments, episode_controller
    from wbc_avoid.launcher import load_trajectories

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, sensing_range=0.25, trajectory=0, trajectories=HERE / "trajectories.json", duration=3.0)
    p.add_argument("--indices", help="comma-separated trajectory indices (instead of --trajectory)")
    p.add_argument("--verbose", action="store_true", help="print every replan")
    args = p.parse_args(argv)
    try:
        indices = [int(i) for i in args.indices.split(",")] if args.indices else [args.trajectory]
    except ValueError:
        p.error(f"--indices must be comma-separated integers, got {args.indices!r}")
    robot = load_h12()
    trajectories = load_trajectories(args.trajectories, robot)
    if any(not 0 <= i < len(trajectories) for i in indices):
        p.error(f"trajectory indices must be in [0, {len(trajectories)}), got {indices}")
    print(f"AvoidMPC {args.config} at {args.sensing_range} m: smallest predicted clearance [m] of each replan's plan")
    for i in indices:
        mpc = episode_controller(p, args, robot)  # a bad option is a parser error at the first one
        record, log = run(robot, mpc, trajectories[i], args.duration)
        end = record.hit_time if record.hit else (record.fell_time if record.fell else args.duration)
        before = [row for row in log if row[0] < end - 1e-9]  # the first replan is at t = 0
        if args.verbose:
            for t, c, k, shape in before:
                print(f"  t={t:.3f} s  {c:+.4f} at knot {k} ({shape})")
        outcome = (
            "success"
            if record.success
            else (f"hit {record.hit_link} at {record.hit_time:.3f} s" if record.hit else f"fell at {record.fell_time:.3f} s")
        )
        colliding = sum(c < 0.0 for _, c, _, _ in before)
        print(
            f"trajectory {i}: {outcome}; first replan {before[0][1]:+.4f} ({before[0][3]}), last {before[-1][1]:+.4f} ({before[-1][3]});"
            f" {colliding} of {len(before)} replans predict a collision"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
