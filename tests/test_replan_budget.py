"""benchmarks/replan_budget.py: the replan time split runs, its parts add up to the replan, and the
contact-dynamics floor is part of it."""

from __future__ import annotations

import re

import pytest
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
    floor = re.search(r"x (\d+) knots x \(([\d.]+) calcs \+ ([\d.]+) calc_diffs\) per replan = ([\d.]+) ms", out)
    assert floor, out
    knots, calcs, diffs, floor_ms = int(floor[1]), float(floor[2]), float(floor[3]), float(floor[4])
    trials = float(re.search(r"line-search trials per replan ([\d.]+)", out)[1])
    # every replan re-evaluates the warm start once (problem.calc) besides its trials
    assert knots == 10 and calcs - trials > 0.98 and diffs >= 1.0
    # the contact dynamics are part of every replan, so their floor is below the whole replan
    assert 0.0 < floor_ms < ms["total"]


def test_against_prints_a_ratio_of_one_run(capsys):
    module = load_benchmark("replan_budget")
    options = ["--duration", "0.07", "--mpc", "horizon=0.15", "--mpc", "warmup_iter=2"]
    assert module.main([*options, "--against", "max_iter=1", "--against", "standing_iter=null", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    a = re.search(r"A: wall [\d.]+ s, ([\d.]+) iterations per replan", out)
    b = re.search(r"B: wall [\d.]+ s, ([\d.]+) iterations per replan", out)
    assert a and b, out
    assert float(b[1]) < float(a[1])  # B: one iteration at every replan, A: two where the obstacle is within reach
    assert re.search(r"wall B / A = [\d.]+", out)


def test_the_timed_episode_is_the_plain_episode(h12, capsys):
    """The timing wrappers change nothing the episode does: its smallest clearance equals that of the
    same episode run without them (a wrapper that dropped the plans it timed let only reset's standing
    plan act)."""
    from conftest import BENCHMARKS

    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.mpc import AvoidMPC
    from wbc_avoid.sim import EpisodeConfig, run_episode

    module = load_benchmark("replan_budget")
    options = ["--mpc", "horizon=0.3", "--mpc", "warmup_iter=3"]
    assert module.main(["--range", "0.25", "--trajectory", "1", "--duration", "0.2", *options]) == 0
    timed = float(re.search(r"min clearance ([-\d.e]+) m", capsys.readouterr().out)[1])
    trajectory = load_trajectories(BENCHMARKS / "trajectories.json", h12)[1]
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3)
    plain = run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.2, record_targets=False))
    assert timed == pytest.approx(plain.min_clearance, abs=2e-6)
    standing = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3)
    standing.plan = lambda observation: None  # the bug: no replan ever acts
    dropped = run_episode(h12, standing, trajectory, EpisodeConfig(duration=0.2, record_targets=False))
    assert abs(dropped.min_clearance - plain.min_clearance) > 1e-4  # the check can tell them apart
