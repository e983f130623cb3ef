"""benchmarks/realtime_frontier.py: one row per results folder, paired on the common episodes, with
the replan times the episodes recorded and the timing each folder was run in."""

from __future__ import annotations

import re

import pytest
from conftest import load_benchmark


def test_frontier_rows_pair_folders_and_read_their_timing(capsys, tmp_path):
    run_mpc = load_benchmark("run_mpc")
    base = ["--range", "0.25", "--duration", "0.1", "--workers", "1", "--no-progress", "--mpc", "horizon=0.09", "--mpc", "warmup_iter=1"]
    assert run_mpc.main([*base, "--limit", "2", "--out", str(tmp_path / "sync")]) in (0, 1)
    assert run_mpc.main([*base, "--limit", "3", "--realtime", "--latency", "0.01", "--out", str(tmp_path / "late")]) in (0, 1)
    prepared = [*base, "--limit", "2", "--realtime", "--mpc", 'prepare="derivatives"', "--out", str(tmp_path / "prepared")]
    assert run_mpc.main(prepared) in (0, 1)
    capsys.readouterr()
    frontier = load_benchmark("realtime_frontier")
    assert frontier.main([str(tmp_path / "sync"), str(tmp_path / "late"), str(tmp_path / "prepared")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("2 episodes common to every folder")
    rows = [line for line in out.splitlines() if line.startswith("| horizon")]
    assert len(rows) == 3
    assert "| synchronous |" in rows[0] and "| real time, fixed 10 ms |" in rows[1] and "| real time, measured |" in rows[2]
    for row in rows:
        assert re.search(r"\| \d / 2 \(\d+%\) \|", row), row
        median, p95, worst = (float(x) for x in re.search(r"\| ([\d.]+) / ([\d.]+) / ([\d.]+) \| ", row).groups())
        assert 0 < median <= p95 <= worst
    assert rows[0].endswith("| - |") and rows[1].endswith("| - |")
    median, p95 = (float(x) for x in re.search(r"\| ([\d.]+) / ([\d.]+) \|$", rows[2]).groups())
    assert 0 < median <= p95
    with pytest.raises(SystemExit):
        frontier.main([str(tmp_path / "sync"), str(tmp_path / "nothing")])
