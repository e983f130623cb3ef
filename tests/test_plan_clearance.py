"""benchmarks/plan_clearance.py: the per-trajectory summary (the clearance itself: ``ClearanceModel.along``, tests/test_clearance.py)."""

from __future__ import annotations

import re

import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("plan_clearance")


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
