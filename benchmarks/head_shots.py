"""Head shots: launches at the head sphere (which carries no skin), with the fixed-foot dodge modes
and with the side steps added, in closed loop.

Each shot starts at one of ``--starts`` (x, y, z [m], world), flies at ``--speed`` [m/s] and is
aimed at the head sphere's centre at ``home`` shifted by one of ``--offsets`` (dx, dy, dz [m]). Each
runs twice on the real-time design of issue 19 (CPS, ``--range``): with the fixed-foot seeds
(``--seeds``) ranked by the whole-body clearance, and with ``--steps`` added. Per shot it prints
each run's outcome (hit shape or fall), its smallest clearance over the episode, the start it
kept, and the best clearance its fixed-foot and its step starts predicted.

    python benchmarks/head_shots.py                               # the 7 shots of benchmarks/RESULTS.md
    python benchmarks/head_shots.py --starts 3,0,1.6 --offsets 0,0.08,0
"""

from __future__ import annotations

import argparse
import sys

DESIGN = {"horizon": 0.7, "dt": 0.02, "tail_value": 2.0, "reg_vxx": True, "reg_init": 30.0, "warmup_iter": 2}
"""The real-time design of issue 19 (benchmarks/RESULTS.md), without the compiled costs."""
SHOTS = (
    ((3.0, 0.0, 1.6), (0.0, 0.0, 0.0)),
    ((3.0, 0.0, 1.6), (0.0, 0.08, 0.0)),
    ((3.0, 0.0, 1.6), (0.0, -0.08, 0.0)),
    ((3.0, 0.0, 1.6), (0.0, 0.1, -0.05)),
    ((0.0, 3.0, 1.6), (0.0, 0.0, 0.0)),
    ((2.1, 2.1, 1.6), (0.0, 0.0, 0.0)),
    ((2.1, -2.1, 1.6), (0.0, 0.0, 0.0)),
)
"""(start, aim offset) of the default shots: ahead (centre, 8 cm either side, 10 cm left and 5 cm
low), from the left and from both front diagonals."""


def _triples(text: str, what: str) -> list[tuple[float, float, float]]:
    out = []
    for item in text.split(";"):
        values = item.split(",")
        if len(values) != 3:
            raise ValueError(f"{what}: each entry is x,y,z, got {item!r}")
        out.append(tuple(float(v) for v in values))
    return out


def head_centre(robot):
    """The head sphere's centre [m] at ``home`` (on ``torso_link``, 0.02 m ahead and 0.6 m up)."""
    import numpy as np
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    return data.oMf[robot.frame_id("torso_link")].act(np.array([0.02, 0.0, 0.6]))


def run_shot(robot, start, offset, speed: float, sensing_range: float, seeds, steps, duration: float) -> dict:
    """Both runs of one shot: {"fixed": ..., "steps": ...}, each a dict of the outcome."""
    import numpy as np

    from wbc_avoid import AvoidMPC
    from wbc_avoid.launcher import aimed_trajectory
    from wbc_avoid.sim import EpisodeConfig, run_episode

    shot = aimed_trajectory(start, head_centre(robot) + np.asarray(offset), speed, target_site="head")
    out = {}
    for label, modes in (("fixed", ()), ("steps", steps)):
        mpc = AvoidMPC(robot, "cps", sensing_range, dodge_seeds=seeds, dodge_steps=modes, dodge_score="clearance", **DESIGN)
        record = run_episode(robot, mpc, shot, EpisodeConfig(duration=duration, record_targets=False))
        clearances = record.controller_stats["dodge_clearances_m"]
        n_fixed = 1 + len(seeds)
        out[label] = {
            "outcome": "dodged" if record.success else ("fell" if record.fell else f"hit {record.hit_geom}"),
            "clearance": record.min_clearance,
            "kept": ", ".join(record.controller_stats["dodge_starts"]) or "-",
            "fixed_plan": max(clearances[:n_fixed], default=float("nan")),
            "step_plan": max(clearances[n_fixed:], default=float("nan")),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid import load_h12

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--starts", help="launch points x,y,z [m], ';'-separated (with --offsets: every pair)")
    p.add_argument("--offsets", help="aim offsets dx,dy,dz [m] from the head's centre, ';'-separated")
    p.add_argument("--speed", type=float, default=6.0, help="launch speed [m/s] (default 6)")
    p.add_argument("--range", dest="sensing_range", type=float, default=0.15, help="CPS sensing range [m] (default 0.15)")
    p.add_argument("--seeds", default="crouch,twist_left,twist_right,sway_left,sway_right", help="fixed-foot dodge seeds")
    p.add_argument("--steps", default="step_left,step_right", help="step modes of the second run")
    p.add_argument("--duration", type=float, default=2.5, help="episode length [s] (default 2.5)")
    args = p.parse_args(argv)
    try:
        starts = _triples(args.starts, "--starts") if args.starts else None
        offsets = _triples(args.offsets, "--offsets") if args.offsets else None
    except ValueError as exc:
        p.error(str(exc))
    if starts is None and offsets is None:
        shots = list(SHOTS)
    else:
        shots = [(s, o) for s in (starts or [(3.0, 0.0, 1.6)]) for o in (offsets or [(0.0, 0.0, 0.0)])]
    seeds = tuple(s for s in args.seeds.split(",") if s)
    steps = tuple(s for s in args.steps.split(",") if s)
    robot = load_h12()
    print("| start [m] | aim offset [m] | fixed feet: outcome, clearance [cm], kept, best plan [cm] | with steps: the same |")
    print("| --- | --- | --- | --- |")
    for start, offset in shots:
        try:
            runs = run_shot(robot, start, offset, args.speed, args.sensing_range, seeds, steps, args.duration)
        except Exception as exc:  # noqa: BLE001  (a bad option reaches AvoidMPC: report it as the CLI's error)
            p.error(str(exc))
        f, s = runs["fixed"], runs["steps"]
        print(
            f"| {start} | {offset} | {f['outcome']}, {100 * f['clearance']:.2f}, {f['kept']}, {100 * f['fixed_plan']:.1f} "
            f"| {s['outcome']}, {100 * s['clearance']:.2f}, {s['kept']}, {100 * s['step_plan']:.1f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
