"""Why a dodge ends in a fall: the real robot against what each replan plans, and what the knot model
predicts from the observed state.

Runs AvoidMPC in closed loop on one trajectory. Every ``--every`` seconds it prints the observed
pelvis pitch, the CoM minus the mid-point of the soles (xy) and the larger sole tilt, beside the
same figures at the end of the plan (its terminal knot), the plan's cost and its largest terms.
At ``--at`` seconds it rolls three control sequences out in the knot model from the observed state
(the plan's controls, the ``home`` targets, the current joint positions held) and prints, for each,
the cost and its largest terms, the CoM offset along the horizon and the largest PD torque over
its effort limit (MuJoCo clips there, the knot model does not).

    python benchmarks/fall_anatomy.py                                   # CPS 0.15 m, seed-0 trajectory 2
    python benchmarks/fall_anatomy.py --config cps_unnormalized --mpc weights='"code"' --at 0.6
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin

HERE = Path(__file__).resolve().parent


def posture(robot, data: pin.Data, q: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(pelvis pitch [deg], CoM minus the mid-point of the soles (xy) [m], larger sole tilt [deg]) at ``q``."""
    model = robot.model
    pin.centerOfMass(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    soles = [data.oMf[int(f)] for f in robot.foot_frame_ids]
    mid = np.mean([s.translation[:2] for s in soles], axis=0)
    rot = pin.Quaternion(q[3:7]).matrix()
    pitch = float(np.degrees(np.arctan2(rot[0, 2], rot[2, 2])))
    tilt = max(float(np.degrees(np.arccos(np.clip(s.rotation[2, 2], -1.0, 1.0)))) for s in soles)
    return pitch, data.com[0][:2] - mid, tilt


def term_totals(problem, top: int = 3) -> dict[str, float]:
    """The ``top`` largest cost terms, summed over the running knots, of the problem's datas (after a
    ``calc`` at its stored trajectory: after a solve they may hold a rejected line-search trial)."""
    totals: dict[str, float] = {}
    for d in problem.running_datas:
        for name, value in d.costs.values.items():
            totals[name] = totals.get(name, 0.0) + value
    return dict(sorted(totals.items(), key=lambda kv: -kv[1])[:top])


def rollout_report(mpc, us: np.ndarray) -> dict:
    """Roll ``us`` (T, nu) out in the knot model from the problem's x0.

    Returns the cost, its largest terms, the CoM offset x [m] at the knots 0, T/3, 2T/3, T, and
    the largest |PD torque| / effort limit over the rollout. The problem's stored trajectory is
    restored, and its datas evaluated there again.
    """
    robot, problem = mpc.robot, mpc.problem
    saved = problem.xs.copy(), problem.us.copy()
    xs = problem.rollout(us)
    cost = problem.calc(xs, us)
    terms = term_totals(problem)
    problem.calc(*saved)
    data = robot.model.createData()
    knots = [round(i * mpc.T / 3) for i in range(4)]
    com_x = [float(posture(robot, data, xs[k][: robot.nq])[1][0]) for k in knots]
    nq = robot.nq
    tau = mpc._kp * (us - xs[:-1, 7:nq]) - mpc._kd * xs[:-1, nq + 6 :]
    ratio = float(np.max(np.abs(tau) / robot.effort_limit))
    return {"cost": float(cost), "terms": terms, "knots": knots, "com_x": com_x, "torque_ratio": ratio}


def _fmt_terms(terms: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in terms.items())


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid.evaluation import episode_arguments, episode_setup
    from wbc_avoid.sim import EpisodeConfig, run_episode

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, sensing_range=0.15, trajectory=2, trajectories=HERE / "trajectories.json", duration=3.0)
    p.add_argument("--every", type=float, default=0.1, help="print period [s] (a multiple of the replan period)")
    p.add_argument("--at", type=float, default=0.6, help="time [s] of the rollout comparison (none if past the episode)")
    args = p.parse_args(argv)
    robot, trajectory, mpc = episode_setup(p, args)
    data = robot.model.createData()
    every = max(1, int(round(args.every / mpc.replan_period)))
    at = int(round(args.at / mpc.replan_period))
    plan, count = mpc.plan, [0]
    print(f"AvoidMPC {args.config} at {args.sensing_range} m, trajectory {args.trajectory} of {args.trajectories.name}")
    print("  t [s] | observed: pitch [deg], CoM - mid-soles xy [m], sole tilt [deg]", end="")
    print(" | plan end: pitch, CoM - mid-soles | plan cost: largest terms")

    def traced(observation):
        out = plan(observation)
        i, count[0] = count[0], count[0] + 1
        if i % every == 0:
            pitch, com, tilt = posture(robot, data, observation.q)
            end_pitch, end_com, _ = posture(robot, data, mpc.problem.xs[-1][: robot.nq])
            cost = mpc.problem.calc()  # the plan's cost, and its terms in the datas
            print(
                f"  {observation.time:5.2f} | {pitch:+6.1f} ({com[0]:+.3f}, {com[1]:+.3f}) {tilt:5.1f} | "
                f"{end_pitch:+6.1f} ({end_com[0]:+.3f}, {end_com[1]:+.3f}) | {cost:.3g}: {_fmt_terms(term_totals(mpc.problem))}"
            )
        if i == at:
            w = observation.v[3:6]
            print(f"  knot-model rollouts from the state at {observation.time:.2f} s (base angular velocity {np.round(w, 2)} rad/s):")
            sequences = {
                "plan controls": mpc.problem.us.copy(),
                "home targets": np.tile(mpc.u_home, (mpc.T, 1)),
                "joints held": np.tile(observation.q[7:], (mpc.T, 1)),
            }
            for name, us in sequences.items():
                r = rollout_report(mpc, us)
                path = ", ".join(f"{c:+.2f}" for c in r["com_x"])
                print(f"    {name:13s} cost {r['cost']:.3g} ({_fmt_terms(r['terms'])}); CoM x at knots {r['knots']}: {path} m;", end="")
                print(f" max |tau| / limit {r['torque_ratio']:.1f}")
        return out  # the episode applies it

    mpc.plan = traced
    record = run_episode(robot, mpc, trajectory, EpisodeConfig(duration=args.duration, record_targets=False))
    print(f"  episode: success {record.success}, hit {record.hit} ({record.hit_link}), fell {record.fell} at {record.fell_time}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
