"""wbc_avoid.report's figures: the paper's stated figures drawn beside ours, and other timings of a grid beside it."""

from __future__ import annotations

import json
from pathlib import Path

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


def test_paper_figures_are_the_texts():
    """The figures as the paper's text states them (Sec. IV-A.1: CPS 31 % at 0.25 m, 23 % at 0.15 m,
    15.4 % over all ranges; ToF 11 % at 1 m; CPS+ToF 25 % at 0.15 m; unnormalized CPS 27 % at 0.2 m;
    (mu, sigma) of the action magnitude over 220 steps: (0.029, 0.022), (0.056, 0.036), (0.039, 0.029))."""
    from wbc_avoid.evaluation import PAPER_ACTION_MAGNITUDE
    from wbc_avoid.report import PAPER_MPC_MEAN

    points = {"cps": {0.15: 0.23, 0.25: 0.31}, "tof": {1.0: 0.11}, "cps+tof": {0.15: 0.25}, "cps_unnormalized": {0.2: 0.27}}
    assert PAPER_MPC_POINTS == points
    assert PAPER_MPC_MEAN == {"cps": 0.154}
    assert PAPER_ACTION_MAGNITUDE == {"cps": (0.029, 0.022), "tof": (0.056, 0.036), "cps+tof": (0.039, 0.029)}
    assert PAPER_RL_BOUNDS == {"cps+tof": (0.15, 0.5, 0.75), "cps": (1.0, 4.0, 0.90)}


def test_figures_draw_the_papers_figures(tmp_path, monkeypatch):
    """What each figure draws of the paper's, read from the axes as they are saved: Fig. 3a its MPC points
    [%] at their ranges, the CPS mean and the RL bounds; Fig. 3b and Fig. 7 its 220-step means."""
    from matplotlib.figure import Figure

    drawn = {}

    def capture(fig, path, *args, **kwargs):
        ax = fig.axes[0]
        lines = {ln.get_label(): (list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.lines}
        drawn[Path(path).name] = (lines, [c.get_label() for c in ax.collections], [c.get_segments() for c in ax.collections])

    monkeypatch.setattr(Figure, "savefig", capture)
    write_figures(_rows("cps", [0.15], 1) + _rows("tof", [1.0], 0), tmp_path)
    lines, _, _ = drawn["fig3a_success_vs_range.png"]
    assert lines["paper MPC cps"] == ([0.15, 0.25], [23.0, 31.0])
    assert lines["paper MPC tof"] == ([1.0], [11.0])
    assert lines["paper MPC cps, mean of 8 ranges"][1] == [15.4, 15.4]
    rl = next(v for k, v in lines.items() if k.startswith("paper RL cps >"))
    assert rl == ([1.0, 4.0], [90.0, 90.0])
    assert lines["cps"] == ([0.15], [100.0]) and lines["tof"] == ([1.0], [0.0])
    _, labels, segments = drawn["fig3b_action_magnitude_50.png"]  # the reference lines: one LineCollection per configuration
    assert labels[0] == "paper mean, first 220 steps"
    assert sorted(seg[0][0][1] for seg in segments) == pytest.approx([0.029, 0.056])
    lines, _, _ = drawn["fig7_action_magnitude_220.png"]
    assert lines["paper mean cps (0.029)"][1] == [0.029, 0.029] and lines["paper mean tof (0.056)"][1] == [0.056, 0.056]


def test_replan_time_line_gives_the_feedback_phase_and_the_preparations():
    from wbc_avoid.report import replan_time_line

    def row(stats):
        return {"controller_stats": json.dumps(stats)}

    plain = [row({"replan_ms": [10.0, 30.0]}), row({"replan_ms": [20.0]}), row({})]
    assert replan_time_line(plain, 0.025) == (
        "Replan time: median 20.0 ms, p95 29.0 ms, max 30.0 ms over 3 replans; 33% over the 25 ms replan period."
    )
    prepared = [row({"replan_ms": [5.0, 7.0], "preparation_ms": [16.0, 18.0]})]
    assert replan_time_line(prepared, None) == (
        "Replan time (feedback phase, from the observation): median 6.0 ms, p95 6.9 ms, max 7.0 ms over 2 replans."
        " Preparation before the observation: median 17.0 ms, p95 17.9 ms, max 18.0 ms."
    )
    assert replan_time_line([row({})], 0.02) is None
