"""benchmarks/fall_anatomy.py: posture figures, knot-model rollouts from the observed state, the printed trace."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import load_benchmark

from wbc_avoid import AvoidMPC


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("fall_anatomy")


def test_posture_at_home_and_pitched(h12, bench):
    data = h12.model.createData()
    pitch, com, tilt = bench.posture(h12, data, h12.q_home)
    assert abs(pitch) < 1.0 and tilt < 1.0 and np.all(np.abs(com) < 0.03)
    q = h12.q_home.copy()
    q[3:7] = pin.Quaternion(pin.utils.rpyToMatrix(0.0, np.radians(30.0), 0.0)).coeffs()  # lean forward (about +y)
    pitch, com_pitched, tilt = bench.posture(h12, data, q)
    assert pitch == pytest.approx(30.0, abs=1e-6)
    assert tilt == pytest.approx(30.0, abs=1e-6)  # the whole robot turns: the soles with it
    # the rotation is about the pelvis, above the soles: the soles swing back, the CoM ends up ahead of them
    assert com_pitched[0] > com[0] + 0.2


def test_rollout_report_home_stands_and_a_lean_tips(h12, bench):
    mpc = AvoidMPC(h12, horizon=0.3, n_knots=None)
    mpc.problem.set_x0(np.r_[h12.q_home, np.zeros(h12.nv)])
    saved = mpc.problem.xs.copy()
    home = bench.rollout_report(mpc, np.tile(mpc.u_home, (mpc.T, 1)))
    assert np.array_equal(mpc.problem.xs, saved)  # the stored trajectory is left as it was
    assert home["knots"] == [0, 7, 13, 20] and len(home["com_x"]) == 4
    assert max(abs(c - home["com_x"][0]) for c in home["com_x"]) < 0.005  # PD at home holds the robot
    assert home["torque_ratio"] < 0.5 and np.isfinite(home["cost"]) and home["terms"]
    # ankle pitch targets +0.3 rad: the robot leans back (CoM -0.23 m in 0.3 s), the ankles ask 5x what they have
    u = mpc.u_home.copy()
    u[[h12.joint_names.index(n) for n in h12.joint_names if "ankle_pitch" in n]] += 0.3
    lean = bench.rollout_report(mpc, np.tile(u, (mpc.T, 1)))
    assert lean["com_x"][-1] < lean["com_x"][0] - 0.1
    assert lean["torque_ratio"] > 2.0 and lean["cost"] > home["cost"]


def test_main_prints_the_trace_and_the_rollouts(bench, capsys):
    argv = ["--duration", "0.08", "--every", "0.02", "--at", "0.04", "--mpc", "horizon=0.09", "--mpc", "warmup_iter=2"]
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.strip()[:4].replace(".", "").isdigit()]
    assert len(rows) == 4  # replans at 0, 0.02, 0.04, 0.06 s
    for name in ("plan controls", "home targets", "joints held"):
        assert name in out
    assert "episode: success" in out
