"""benchmarks/pd_step_fidelity.py: one implicit-PD knot against MuJoCo after a target step."""

from __future__ import annotations

import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("pd_step_fidelity")


def test_short_knots_match_mujoco_and_long_ones_lag(h12, bench):
    fine = bench.knot_vs_mujoco(h12, "left_elbow_joint", 0.005, 0.3)
    coarse = bench.knot_vs_mujoco(h12, "left_elbow_joint", 0.015, 0.3)
    assert fine[0] > 0 and fine[1] > 0 and coarse[0] > 0 and coarse[1] > 0  # both move toward the target
    assert fine[0] == pytest.approx(fine[1], rel=0.15)  # a 5 ms knot follows MuJoCo's 2 ms steps
    assert 0.5 < coarse[0] / coarse[1] < 0.9  # the 15 ms implicit step under-predicts the fast response
    down = bench.knot_vs_mujoco(h12, "left_elbow_joint", 0.005, -0.3)
    assert down[0] < 0 and down[1] < 0


def test_main_prints_a_row_per_joint_and_dt(bench, capsys):
    assert bench.main(["--joints", "left_elbow_joint", "--dt", "0.005"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("left_elbow_joint")]
    assert len(rows) == 1 and len(rows[0].split()) == 5
