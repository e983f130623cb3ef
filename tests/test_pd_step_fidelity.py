"""benchmarks/pd_step_fidelity.py: one implicit-PD knot against MuJoCo after a target step."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("pd_step_fidelity")


def test_short_knots_match_mujoco_and_long_ones_lag(h12, bench):
    (fine,) = bench.knot_vs_mujoco(h12, "left_elbow_joint", 0.005, 0.3)
    (coarse,) = bench.knot_vs_mujoco(h12, "left_elbow_joint", 0.015, 0.3)
    assert fine[0] > 0 and fine[1] > 0 and coarse[0] > 0 and coarse[1] > 0  # both move toward the target
    assert fine[0] == pytest.approx(fine[1], rel=0.15)  # a 5 ms knot follows MuJoCo's 2 ms steps
    assert 0.5 < coarse[0] / coarse[1] < 0.9  # the 15 ms implicit step under-predicts the fast response
    (down,) = bench.knot_vs_mujoco(h12, "left_elbow_joint", 0.005, -0.3)
    assert down[0] < 0 and down[1] < 0


@pytest.mark.parametrize("joint", ["left_elbow_joint", "left_shoulder_pitch_joint"])
def test_trapezoidal_pd_follows_mujoco_where_the_end_of_step_law_lags(h12, bench, joint):
    """Over 4 knots of 15 ms after a 0.3 rad target step, pd_theta = 1/2 tracks MuJoCo's joint
    velocity within 10 % (measured: elbow 0.97, 0.95, 0.97, 1.05; shoulder 0.96, 0.93, 0.93, 0.95);
    the end-of-step law (1) lags by more than 15 % at the first knot (0.71, 0.78)."""
    trapezoid = np.array(bench.knot_vs_mujoco(h12, joint, 0.015, 0.3, theta=0.5, knots=4))
    end = np.array(bench.knot_vs_mujoco(h12, joint, 0.015, 0.3, theta=1.0, knots=4))
    np.testing.assert_allclose(trapezoid[:, 1], end[:, 1])  # the same MuJoCo reference
    ratio_trapezoid, ratio_end = trapezoid[:, 0] / trapezoid[:, 1], end[:, 0] / end[:, 1]
    assert np.all(np.abs(ratio_trapezoid - 1.0) < 0.1), ratio_trapezoid
    assert ratio_end[0] < 0.85, ratio_end


def test_main_prints_a_row_per_joint_dt_theta_and_knot(bench, capsys):
    assert bench.main(["--joints", "left_elbow_joint", "--dt", "0.005", "--theta", "1", "0.5", "--knots", "2"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("left_elbow_joint")]
    assert len(rows) == 4 and all(len(r.split()) == 7 for r in rows)
    assert [r.split()[2:4] for r in rows] == [["1.00", "1"], ["1.00", "2"], ["0.50", "1"], ["0.50", "2"]]


def test_main_rejects_a_theta_outside_the_stable_range(bench):
    with pytest.raises(SystemExit):
        bench.main(["--theta", "0.3"])
