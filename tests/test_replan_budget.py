"""benchmarks/replan_budget.py: the replan time split runs and its parts add up to the replan."""

from __future__ import annotations

import re

from conftest import load_benchmark


def test_replan_budget_runs(capsys):
    module = load_benchmark("replan_budget")
    assert module.main(["--duration", "0.07", "--mpc", "horizon=0.15", "--mpc", "warmup_iter=2"]) == 0
    out = capsys.readouterr().out
    assert "replans after the first" in out and "10 knots" in out
    ms = {k: float(v) for k, v in re.findall(r"^\s+(derivatives|backward|line_search|other|total)\s+(-?[\d.]+)", out, re.M)}
    assert ms["derivatives"] > 0 and ms["backward"] > 0 and ms["line_search"] > 0 and ms["other"] >= 0
    assert abs(ms["derivatives"] + ms["backward"] + ms["line_search"] + ms["other"] - ms["total"]) < 0.5
    assert re.search(r"replan / budget = [\d.]+", out)
