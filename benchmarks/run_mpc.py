"""Main job: the paper's MPC evaluation (issue 5, not built yet).

Until ``AvoidMPC`` lands, this runs what the toolkit can already show: the H12
model loaded by Pinocchio and MuJoCo, standing under its PD loop with the
targets held at ``home`` for ``--seconds`` of simulated time, and the MuJoCo
real-time factor of that ground-truth simulation. It prints measurements only.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

import wbc_avoid


def stand_under_pd(robot: wbc_avoid.Robot, seconds: float) -> dict[str, float]:
    """Hold the PD targets at home; return pelvis drift [m], floor contacts off the feet, and the real-time factor."""
    mj = robot.mj_model
    d = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, d, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    d.ctrl[robot.mj_actuators] = robot.u_home
    mujoco.mj_forward(mj, d)
    adr = robot.mj_root_qpos
    pelvis0 = d.qpos[adr : adr + 3].copy()
    feet = {mj.body(f"{side}_ankle_roll_link").id for side in ("left", "right")}
    floor = mj.geom("floor").id
    drift, bad_contacts = 0.0, 0
    start = time.perf_counter()
    while d.time < seconds:
        mujoco.mj_step(mj, d)
        drift = max(drift, float(np.linalg.norm(d.qpos[adr : adr + 3] - pelvis0)))
        for c in d.contact[: d.ncon]:
            other = c.geom2 if c.geom1 == floor else c.geom1 if c.geom2 == floor else -1
            bad_contacts += other >= 0 and mj.geom_bodyid[other] not in feet and mj.body(mj.geom_bodyid[other]).name != "obstacle"
    wall = time.perf_counter() - start
    return {"pelvis_drift_m": drift, "non_foot_floor_contacts": bad_contacts, "real_time_factor": d.time / wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated time [s]")
    args = parser.parse_args()
    if args.seconds <= 0:
        parser.error(f"--seconds must be positive, got {args.seconds}")
    if not hasattr(wbc_avoid, "AvoidMPC"):
        print("AvoidMPC is not built yet (issue 5): running the foundation check instead.")
    robot = wbc_avoid.load_h12()
    print(
        f"H12: {robot.nu} actuated joints, {robot.total_mass:.3f} kg, "
        f"{len(robot.cps_sites)} CPS / {len(robot.tof_sites)} ToF sites, timestep {robot.mj_model.opt.timestep} s"
    )
    result = stand_under_pd(robot, args.seconds)
    print(f"PD hold at home for {args.seconds:.1f} s:")
    print(f"  max pelvis drift        {result['pelvis_drift_m'] * 1000:.2f} mm")
    print(f"  non-foot floor contacts {result['non_foot_floor_contacts']}")
    print(f"  MuJoCo real-time factor {result['real_time_factor']:.1f}")


if __name__ == "__main__":
    main()
