"""benchmarks/plan_clearance.py: the clearance a plan predicts, and the per-trajectory summary."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import load_benchmark

from wbc_avoid.sensors.clearance import ClearanceModel


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("plan_clearance")


def test_predicted_clearance_finds_the_colliding_knot_and_shape(h12, bench):
    model = ClearanceModel(h12)
    cdata, pdata = model.create_data(), h12.model.createData()
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    xs = np.tile(x, (3, 1))
    far = np.array([10.0, 0.0, 1.0])
    pelvis = h12.q_home[:3].copy()  # the obstacle centre at the pelvis origin: a deep collision
    c, k, shape = bench.predicted_clearance(model, cdata, pdata, xs, np.array([far, pelvis, far]))
    assert k == 1 and shape == "pelvis_box" and c < -0.1
    c_far, _, _ = bench.predicted_clearance(model, cdata, pdata, xs, np.array([far, far, far]))
    assert c_far > 9.0
    # 0.5 m straight ahead of the pelvis at its height, the obstacle (radius 0.15 m) misses by more than 0.1 m
    ahead = pelvis + np.array([0.5, 0.0, 0.0])
    c_ahead, _, _ = bench.predicted_clearance(model, cdata, pdata, xs[:1], ahead[None])
    assert 0.1 < c_ahead < 0.35


def test_main_prints_one_summary_per_trajectory(bench, capsys):
    argv = ["--indices", "0,1", "--duration", "0.06", "--mpc", "horizon=0.15", "--mpc", "warmup_iter=2", "--verbose"]
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"^trajectory (\d+): .*; (\d+) of (\d+) replans predict a collision$", out, re.M)
    assert [int(r[0]) for r in rows] == [0, 1]
    assert all(0 <= int(neg) <= int(n) and int(n) >= 1 for _, neg, n in rows)
    assert len(re.findall(r"^  t=", out, re.M)) >= 2  # --verbose: every replan


@pytest.mark.parametrize("argv", [["--indices", "1,x"], ["--indices", "100000"], ["--mpc", "max_iter"], ["--config", "sonar"]])
def test_main_rejects_bad_arguments(bench, argv, capsys):
    with pytest.raises(SystemExit):
        bench.main(argv)
    assert "error:" in capsys.readouterr().err
