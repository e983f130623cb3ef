"""wbc_avoid.report's figures: the paper's stated figures drawn beside ours, and other timings of a grid beside it."""

from __future__ import annotations

import json

import pytest

from wbc_avoid.evaluation import PAPER_MPC_SUCCESS
from wbc_avoid.report import PAPER_MPC_POINTS, PAPER_RL_BEST, PAPER_RL_BOUNDS, companion_runs, write_figures
from wbc_avoid.results import RunKey
from wbc_avoid.sim import EpisodeConfig


def _rows(config: str, ranges: list[float], success: int, n: int = 2) -> list[dict[str, str]]:
    return [
        {
            "config": config,
            "sensing_range": str(r),
            "success": str(success),
            "hit": str(1 - success),
            "fell": "0",
            "real_time_factor": "0.1",
            "action_magnitude": json.dumps([0.01 * (k + 1)] * 230),
        }
        for r in ranges
        for k in range(n)
    ]


def test_paper_points_hold_its_best_figures():
    """Every configuration's best stated MPC figure is the one the summary table quotes."""
    for config, (rate, rng) in PAPER_MPC_SUCCESS.items():
        assert max(PAPER_MPC_POINTS[config].items(), key=lambda kv: kv[1]) == (rng, rate)
    assert all(lo < hi and 0 < rate < 1 for lo, hi, rate in PAPER_RL_BOUNDS.values()) and PAPER_RL_BEST == (0.96, 0.97)


def test_figures_with_another_timing_beside(tmp_path):
    rows = _rows("cps", [0.15, 0.25], 1) + _rows("tof", [1.0], 0)
    beside = {"real time, measured": _rows("cps", [0.15, 0.25], 0)}
    paths = write_figures(rows, tmp_path, label="synchronous", beside=beside)
    assert [p.name for p in paths] == ["fig3a_success_vs_range.png", "fig3b_action_magnitude_50.png", "fig7_action_magnitude_220.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


@pytest.mark.parametrize(
    ("other", "companion"),
    [
        (EpisodeConfig(realtime=True), True),
        (EpisodeConfig(realtime=True, latency=0.04), True),
        (EpisodeConfig(duration=1.0, realtime=True), False),  # another duration: another grid
    ],
)
def test_companion_runs_differ_in_timing_only(other, companion):
    sync = RunKey.of("mpc", {"n_knots": 16}, "set", EpisodeConfig())
    run = RunKey.of("mpc", {"n_knots": 16}, "set", other)
    unrelated = [RunKey.of("mpc", {"n_knots": 24}, "set", other), RunKey.of("mpc", {"n_knots": 16}, "other set", other)]
    assert companion_runs([sync, run, *unrelated], sync) == ([run] if companion else [])
