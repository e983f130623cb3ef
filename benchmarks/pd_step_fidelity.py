"""How well one implicit-PD knot predicts MuJoCo's response to a joint-target step.

From the ``home`` keyframe at rest, one joint's position target steps by ``--step`` rad; the
knot model (:class:`~wbc_avoid.dynamics.integrated.IntegratedActionModel`, PD actuation) takes one
step of ``dt`` and MuJoCo takes ``dt / 0.002`` steps. Printed: that joint's velocity after the
knot in both, per joint and knot duration. Light, stiffly servoed joints (the elbows) respond
faster in MuJoCo than the implicit step at the paper's 15 ms predicts.

    python benchmarks/pd_step_fidelity.py
    python benchmarks/pd_step_fidelity.py --joints left_elbow_joint torso_joint --dt 0.015 0.005
    python benchmarks/pd_step_fidelity.py --theta 1 0.5 --knots 4    # end-of-step vs trapezoidal PD

``--theta`` is the knot's ``pd_theta`` (where along the step the implicit PD is evaluated);
``--knots`` prints the velocity after each of that many knots (MuJoCo stepping alongside).
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np


def knot_vs_mujoco(robot, joint: str, dt: float, step: float, theta: float = 1.0, knots: int = 1) -> list[tuple[float, float]]:
    """(model, MuJoCo) velocity [rad/s] of ``joint`` after each of ``knots`` knots of ``dt`` [s]
    (``pd_theta`` ``theta``) once its target steps by ``step`` [rad] from home at rest."""
    from wbc_avoid.dynamics.integrated import IntegratedActionModel

    mj = robot.mj_model
    j = robot.joint_names.index(joint)
    u = robot.u_home.copy()
    u[j] += step
    model = IntegratedActionModel.from_robot(robot, dt=dt, actuation="pd", pd_theta=theta)
    data = model.create_data()
    x = np.r_[robot.q_home, np.zeros(robot.nv)]
    md = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, md, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    md.ctrl[robot.mj_actuators] = u
    out = []
    for _ in range(knots):
        model.calc(data, x, u)
        x = data.xnext.copy()
        for _ in range(int(round(dt / mj.opt.timestep))):
            mujoco.mj_step(mj, md)
        out.append((float(x[robot.nq + 6 + j]), float(robot.v_from_mujoco(md.qpos, md.qvel)[6 + j])))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--joints", nargs="+", default=["left_elbow_joint", "left_shoulder_pitch_joint", "torso_joint", "left_knee_joint"])
    p.add_argument("--dt", nargs="+", type=float, default=[0.015, 0.005], help="knot durations [s]")
    p.add_argument("--step", type=float, default=0.3, help="target step [rad]")
    p.add_argument("--theta", nargs="+", type=float, default=[1.0], help="pd_theta of the knot, in [0.5, 1]")
    p.add_argument("--knots", type=int, default=1, help="knots to step (velocity after each)")
    args = p.parse_args(argv)
    if args.knots < 1:
        p.error(f"--knots must be >= 1, got {args.knots}")
    if any(not 0.5 <= t <= 1.0 for t in args.theta):
        p.error(f"--theta values must be in [0.5, 1], got {args.theta}")

    from wbc_avoid import load_h12

    robot = load_h12()
    print(f"joint velocity [rad/s] after each knot, target step {args.step} rad from home at rest")
    print(f"{'joint':28s} {'dt [s]':>7s} {'theta':>6s} {'knot':>5s} {'model':>8s} {'MuJoCo':>8s} {'model/MuJoCo':>13s}")
    for name in args.joints:
        for dt in args.dt:
            for theta in args.theta:
                for k, (v_model, v_mj) in enumerate(knot_vs_mujoco(robot, name, dt, args.step, theta, args.knots)):
                    print(f"{name:28s} {dt:7.3f} {theta:6.2f} {k + 1:5d} {v_model:8.3f} {v_mj:8.3f} {v_model / v_mj:13.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
