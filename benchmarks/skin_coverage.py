"""Which launches the skin can sense before they touch the robot (the robot frozen at ``home``).

For every trajectory, the obstacle flies its ballistic arc past the robot held at ``home``
(MuJoCo kinematics, no dynamics) until it first touches a collision shape. The script reports
that shape and the surface distance [m] from the obstacle to the nearest CPS site at that
moment: a launch whose nearest site is farther than the sensing range when it touches is one the
CPS skin does not read before contact (a *blind* launch at that range; the H12's skin covers the
torso box, pelvis and arms, not the head sphere, the shoulder spheres or the top of the upper
arms). With ``--results``, the hits of an evaluation run (``results.csv``) are split by that.

The obstacle does not follow a robot that moves, so this is the geometry of the launches, not a
bound on any controller: a dodge started for another reason can still clear a blind launch.

    python benchmarks/skin_coverage.py                                   # seed-0 set, 0.15 m
    python benchmarks/skin_coverage.py --results results/run_mpc/results.csv --range 0.15
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import mujoco
import numpy as np

HERE = Path(__file__).resolve().parent


def first_contacts(robot, trajectories, step: float = 0.0005, horizon: float = 1.5) -> dict[int, tuple[str | None, float | None]]:
    """Trajectory index -> (collision shape first touched, nearest CPS site's surface distance [m] then);
    (None, None) for a launch that misses the robot frozen at home within ``horizon`` [s]."""
    from wbc_avoid.sim import Scene

    mj = robot.mj_model
    d = mujoco.MjData(mj)
    d.qpos[:] = robot.q_to_mujoco(robot.q_home, d.qpos.copy())
    scene = Scene(robot)
    obstacle, adr, shapes = scene.obstacle_geom, scene.obstacle_qpos, [int(g) for g in scene.robot_geoms]
    radius = float(mj.geom_size[obstacle, 0])
    sites = np.array([robot.mj_site_id(name) for name in robot.cps_sites])
    fromto = np.zeros(6)
    out = {}
    for tr in trajectories:
        out[tr.index] = (None, None)
        for t in np.arange(0.0, horizon, step):
            p, _ = tr.state_at(tr.launch_time + t)
            d.qpos[adr : adr + 3] = p
            mujoco.mj_kinematics(mj, d)
            dist, g = min((mujoco.mj_geomDistance(mj, d, g, obstacle, 0.5, fromto), g) for g in shapes)
            if dist <= 0.0:
                nearest = float(np.min(np.linalg.norm(d.site_xpos[sites] - p, axis=1)) - radius)
                out[tr.index] = (mj.geom(g).name, nearest)
                break
    return out


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid.evaluation import load_results
    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.report import hit_shapes
    from wbc_avoid.robot import load_h12

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trajectories", type=Path, default=HERE / "trajectories.json")
    p.add_argument("--range", dest="sensing_range", type=float, default=0.15, help="CPS sensing range [m]")
    p.add_argument("--results", type=Path, help="results.csv of an evaluation on the same trajectories")
    args = p.parse_args(argv)
    if not args.sensing_range > 0:
        p.error(f"--range must be positive, got {args.sensing_range}")
    robot = load_h12()
    trajectories = load_trajectories(args.trajectories, robot)
    contacts = first_contacts(robot, trajectories)
    blind = sorted(k for k, (_, s) in contacts.items() if s is not None and s > args.sensing_range)
    print(f"{args.trajectories.name}: {len(contacts)} launches, robot frozen at home")
    print("  first shape touched: " + ", ".join(f"{name} {n}" for name, n in Counter(g for g, _ in contacts.values()).most_common()))
    distances = np.array([s for _, s in contacts.values() if s is not None])
    median, p90 = np.median(distances), np.quantile(distances, 0.9)
    print(f"  nearest CPS site's surface distance at that moment [m]: median {median:.3f}, 90th percentile {p90:.3f}")
    for r in (0.1, 0.15, 0.2, 0.25, 0.5):
        print(f"  blind at {r:g} m (no site in range at contact): {int(np.sum(distances > r))}")
    print(f"  blind at {args.sensing_range:g} m: {blind}")
    if args.results:
        rows = [r for r in load_results(args.results) if float(r["sensing_range"]) == args.sensing_range]
        if not rows:
            p.error(f"{args.results}: no episode at {args.sensing_range} m")
        for config in sorted({r["config"] for r in rows}):
            rs = [r for r in rows if r["config"] == config]
            hits = [int(r["trajectory"]) for r in rs if int(r["hit"])]
            done = {int(r["trajectory"]) for r in rs}
            blind_run = [k for k in blind if k in done]
            blind_hits = [k for k in hits if k in blind]
            print(
                f"  {config} at {args.sensing_range:g} m, {len(rs)} episodes: {len(hits)} hits, {len(blind_hits)} of them blind launches"
                f" ({len(blind_run)} blind launches run: {sum(int(r['success']) for r in rs if int(r['trajectory']) in blind)} successes)"
            )
            shapes = hit_shapes(rs).get((config, args.sensing_range), {})
            print("    hits by shape: " + ", ".join(f"{name} {n}" for name, n in shapes.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
