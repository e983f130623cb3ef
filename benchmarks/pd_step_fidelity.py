"""How well one implicit-PD knot predicts MuJoCo's response to a joint-target step.

From the ``home`` keyframe at rest, one joint's position target steps by ``--step`` rad; the
knot model (:class:`~wbc_avoid.dynamics.integrated.IntegratedActionModel`, PD actuation) takes one
step of ``dt`` and MuJoCo takes ``dt / 0.002`` steps. Printed: that joint's velocity after the
knot in both, per joint and knot duration. Light, stiffly servoed joints (the elbows) respond
faster in MuJoCo than the implicit step at the paper's 15 ms predicts.

    python benchmarks/pd_step_fidelity.py
    python benchmarks/pd_step_fidelity.py --joints left_elbow_joint torso_joint --dt 0.015 0.005
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np


def knot_vs_mujoco(robot, joint: str, dt: float, step: float) -> tuple[float, float]:
    """(model, MuJoCo) velocity [rad/s] of ``joint`` one knot of ``dt`` [s] after its target steps by ``step`` [rad]."""
    from wbc_avoid.dynamics.integrated import IntegratedActionModel

    mj = robot.mj_model
    j = robot.joint_names.index(joint)
    u = robot.u_home.copy()
    u[j] += step
    model = IntegratedActionModel.from_robot(robot, dt=dt, actuation="pd")
    data = model.create_data()
    model.calc(data, np.r_[robot.q_home, np.zeros(robot.nv)], u)
    md = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, md, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    md.ctrl[robot.mj_actuators] = u
    for _ in range(int(round(dt / mj.opt.timestep))):
        mujoco.mj_step(mj, md)
    return float(data.xnext[robot.nq + 6 + j]), float(robot.v_from_mujoco(md.qpos, md.qvel)[6 + j])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--joints", nargs="+", default=["left_elbow_joint", "left_shoulder_pitch_joint", "torso_joint", "left_knee_joint"])
    p.add_argument("--dt", nargs="+", type=float, default=[0.015, 0.005], help="knot durations [s]")
    p.add_argument("--step", type=float, default=0.3, help="target step [rad]")
    args = p.parse_args(argv)

    from wbc_avoid import load_h12

    robot = load_h12()
    print(f"joint velocity [rad/s] after one knot, target step {args.step} rad from home at rest")
    print(f"{'joint':28s} {'dt [s]':>7s} {'model':>8s} {'MuJoCo':>8s} {'model/MuJoCo':>13s}")
    for name in args.joints:
        for dt in args.dt:
            v_model, v_mj = knot_vs_mujoco(robot, name, dt, args.step)
            print(f"{name:28s} {dt:7.3f} {v_model:8.3f} {v_mj:8.3f} {v_model / v_mj:13.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
