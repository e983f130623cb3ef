"""Evaluation grid: resume without duplicates or losses, the flat CSV, summaries, figures, CLI errors
(the results store and the findings of issue 20: tests/test_results.py)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from conftest import load_benchmark

from wbc_avoid import InvalidInputError
from wbc_avoid.evaluation import (
    FIELDS,
    LEGACY_FIELDS,
    GridProgress,
    action_magnitude,
    load_results,
    make_controller,
    parse_options,
    run_grid,
)
from wbc_avoid.launcher import sample_trajectories
from wbc_avoid.report import hit_shapes, summary_markdown, write_figures
from wbc_avoid.results import EXPORT_FIELDS, STORE_NAME, ResultsStore, RunKey, TrajectorySet
from wbc_avoid.sim import EpisodeConfig

SHORT = EpisodeConfig(duration=0.6)


def _grid(h12, out, trajectories, **kw):
    return run_grid(out, make_controller, "hold", ["cps"], [0.25], trajectories, workers=1, episode=SHORT, progress=False, **kw)


def test_resume_gives_exactly_one_record_per_episode(h12, tmp_path):
    trajectories = TrajectorySet.of(sample_trajectories(h12, 4, seed=0))
    out = tmp_path / "o"
    _grid(h12, out, trajectories.first(2))  # a run stopped after two episodes
    with ResultsStore(out / STORE_NAME) as store:
        recorded = {r["trajectory"]: r["recorded_at"] for r in store.rows()}
    rows = _grid(h12, out, trajectories)
    assert sorted(int(r["trajectory"]) for r in rows) == [0, 1, 2, 3]
    assert len(load_results(out / "results.csv")) == 4  # the flat export: every episode, once
    again = _grid(h12, out, trajectories)  # nothing left to run: nothing added
    assert again == rows and len(load_results(out / "results.csv")) == 4
    assert {r["trajectory"]: r["recorded_at"] for r in again if r["trajectory"] in recorded} == recorded  # not rerun
    assert _grid(h12, out, trajectories.first(1)) == rows[:1]  # a smaller grid: its own rows


def test_flat_csv_reads_the_export_and_older_files(h12, tmp_path):
    """load_results reads the store's export, files from before the store (with or without hit_geom,
    the latter read with it empty) and drops a torn last line; a malformed middle line is an error."""
    trajectories = sample_trajectories(h12, 2, seed=0)
    out = tmp_path / "o"
    rows = _grid(h12, out, trajectories)
    assert all(r["hit"] == "1" and r["hit_geom"] for r in rows)  # hold: every launch hits, on a named shape
    assert (out / "results.csv").read_text().splitlines()[0] == ",".join(EXPORT_FIELDS)
    assert load_results(out / "results.csv") == rows
    for header in (FIELDS, LEGACY_FIELDS):  # the same rows as older versions wrote them
        path = tmp_path / f"{len(header)}.csv"
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, header, extrasaction="ignore", lineterminator="\n")
            writer.writeheader()
            writer.writerows(rows)
        old = load_results(path)
        assert [r["hit_time"] for r in old] == [r["hit_time"] for r in rows]
        assert [r["hit_geom"] == "" for r in old] == [header == LEGACY_FIELDS] * 2
    counts = hit_shapes(old)[("cps", 0.25)]
    assert sum(counts.values()) == 2 and rows[0]["hit_link"] in counts  # legacy hits count under their link
    with path.open("a") as f:  # killed while writing: a torn trailing line
        f.write("hold,cps,0.25,2,0,1,0.3")
    assert len(load_results(path)) == 2
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join([lines[0], "hold,cps\n", *lines[1:]]))
    with pytest.raises(InvalidInputError, match=r"\.csv:2: 2 fields"):
        load_results(path)


def test_records_are_deterministic(h12, tmp_path):
    trajectories = sample_trajectories(h12, 2, seed=5)
    a = _grid(h12, tmp_path / "a", trajectories)
    b = _grid(h12, tmp_path / "b", trajectories)
    drop = {"wall_time", "real_time_factor", "recorded_at"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in a] == [{k: v for k, v in r.items() if k not in drop} for r in b]


def test_two_workers_match_one(h12, tmp_path):
    """The local pool of two processes gives the one-process records; its progress bar and the
    start-up of each pool worker (issue 21: progress on both backends)."""
    trajectories = sample_trajectories(h12, 2, seed=6)
    one = _grid(h12, tmp_path / "one", trajectories)
    progress = GridProgress(stream=io.StringIO(), every=0.0)
    two = run_grid(tmp_path / "two", make_controller, "hold", ["cps"], [0.25], trajectories, workers=2, episode=SHORT, progress=progress)
    key = lambda r: int(r["trajectory"])  # noqa: E731
    assert [r["hit_time"] for r in sorted(one, key=key)] == [r["hit_time"] for r in sorted(two, key=key)]
    # each pool worker that ran an episode reports its own start-up (a spawned process builds its
    # robot once); which of the two workers take the two episodes is the pool's choice (one fast
    # worker may take both while the other is still starting)
    assert 1 <= len(progress.startup) <= 2 and all(t > 0.1 for t in progress.startup.values())
    assert sum(progress.episodes.values()) == 2 and set(progress.episodes) == set(progress.startup)
    lines = progress.stream.getvalue().splitlines()
    assert "[local] 2/2 episodes" in lines[-2] and "2 this run, 0 successes" in lines[-2] and "episodes/min" in lines[-2]
    assert lines[-1].startswith(f"[local] {len(progress.startup)} worker(s), start-up")


def test_action_magnitude():
    initial = np.zeros(21)
    targets = np.zeros((3, 21))
    targets[1, 0] = 0.3
    targets[2, :2] = [0.3, 0.4]
    np.testing.assert_allclose(action_magnitude(targets, initial), [0.0, 0.3, 0.4])


def test_summary_and_figures(h12, tmp_path):
    rows = _grid(h12, tmp_path / "r", sample_trajectories(h12, 2, seed=1))
    md = summary_markdown(rows, "hold")
    assert "| cps | 0.25 | 2 |" in md and "31% at 0.25 m" in md
    shapes = hit_shapes(rows)[("cps", 0.25)]  # hold: both launches hit
    assert sum(shapes.values()) == 2 and all(f"{name} {n}" in md for name, n in shapes.items())
    paths = write_figures(rows, tmp_path / "fig")
    assert all(p.is_file() and p.stat().st_size > 1000 for p in paths)


def test_bad_input_fails_before_simulating(h12, tmp_path):
    with pytest.raises(InvalidInputError, match="unknown controller"):
        make_controller(h12, "rl", "cps", 0.25)
    (tmp_path / "x.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(InvalidInputError, match="not a wbc_avoid results file"):
        load_results(tmp_path / "x.csv")
    run_mpc = load_benchmark("run_mpc")
    bad_argvs = (["--config", "sonar"], ["--range", "-0.1"], ["--limit", "0"], ["--mpc", "n_knots"], ["--mpc", "n_knots=abc"])
    for argv in (*bad_argvs, ["--controller", "hold", "--mpc", "max_iter=2"]):  # the last: options need the MPC
        with pytest.raises(SystemExit):
            run_mpc.parse_args(argv)
    # The default run: AvoidMPC on the first 10 trajectories; --limit / --full / hold: as asked.
    assert (run_mpc.parse_args([]).controller, run_mpc.parse_args([]).limit) == ("mpc", run_mpc.DEFAULT_LIMIT)
    assert run_mpc.parse_args(["--limit", "100"]).limit == 100
    assert run_mpc.parse_args(["--full"]).limit is None
    assert run_mpc.parse_args(["--controller", "hold"]).limit is None
    bad = tmp_path / "bad.json"
    bad.write_text('{"trajectories": [{"index": 0}]}')
    with pytest.raises(InvalidInputError, match="malformed"):
        run_mpc.main(["--trajectories", str(bad), "--out", str(tmp_path / "o"), "--controller", "hold"])
    assert not (tmp_path / "o").exists()
    with pytest.raises(InvalidInputError, match="results folder"):
        _grid(h12, tmp_path / "results.csv", sample_trajectories(h12, 1, seed=0))


def test_mpc_options(h12, tmp_path, capsys):
    """AvoidMPC keywords pass through the grid; unknown or reserved ones fail before simulating;
    the options and the timing are part of a run's identity (a folder keeps each under its own keys)."""
    mpc = make_controller(h12, "mpc", "cps", 0.25, {"n_knots": 8, "horizon": 0.3})
    assert mpc.T == 8 and mpc.warm_start == "interpolate"
    with pytest.raises(InvalidInputError, match=r"unknown option 'n_knot' \(did you mean 'n_knots'"):
        make_controller(h12, "mpc", "cps", 0.25, {"n_knot": 8})
    with pytest.raises(InvalidInputError, match="set by the grid cell"):
        make_controller(h12, "mpc", "cps", 0.25, {"sensing_range": 0.5})
    with pytest.raises(InvalidInputError, match="no options"):
        make_controller(h12, "hold", "cps", 0.25, {"max_iter": 2})
    run_mpc = load_benchmark("run_mpc")
    args = run_mpc.parse_args(["--controller", "mpc", "--mpc", "n_knots=24", "--mpc", "smooth=true", "--mpc", "time_budget=null"])
    assert args.options == {"n_knots": 24, "smooth": True, "time_budget": None}
    sync, late = EpisodeConfig(), EpisodeConfig(realtime=True, latency=0.04)
    assert RunKey.of("mpc", {"n_knots": 24}, "set", sync) == RunKey.of("mpc", {"n_knots": 24}, "set", EpisodeConfig())
    assert RunKey.of("mpc", {"n_knots": 24}, "set", sync) != RunKey.of("mpc", {"n_knots": 16}, "set", sync)
    assert RunKey.of("mpc", {"n_knots": 24}, "set", sync) != RunKey.of("mpc", {"n_knots": 24}, "set", late)
    assert RunKey.of("mpc", {}, "set", late).timing_text() == "real time, fixed 40 ms"
    for bad, match in (
        (["--latency", "0.04"], "needs realtime"),
        (["--realtime", "--latency", "-1"], "--latency"),
        (["--duration", "inf"], "--duration"),
    ):
        with pytest.raises(SystemExit):
            run_mpc.parse_args(bad)
        assert match in capsys.readouterr().err


def test_runs_record_their_provenance(h12, tmp_path):
    """Each invocation of the runner appends what made it (commit, versions, episodes before/after) to runs.jsonl."""
    import json
    import subprocess

    run_mpc = load_benchmark("run_mpc")
    out = tmp_path / "o"
    argv = ["--controller", "hold", "--limit", "1", "--duration", "0.05", "--workers", "1", "--no-progress", "--out", str(out)]
    run_mpc.main(argv)
    run_mpc.main([*argv[:3], "2", *argv[4:]])  # resumed with one more trajectory
    lines = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert [(r["event"], r["episodes_before"], r.get("episodes_after")) for r in lines] == [
        ("start", 0, None),
        ("end", 0, 1),
        ("start", 1, None),
        ("end", 1, 2),
    ]
    assert lines[0]["started"] == lines[1]["started"] and lines[0]["argv"] == lines[1]["argv"] == argv
    runs = lines[::2]  # the start lines carry the provenance and the run's identity
    assert runs[0]["argv"] == argv
    assert runs[0]["run"]["controller"] == "hold" and json.loads(runs[0]["run"]["episode"])["duration"] == 0.05
    assert runs[0]["versions"]["mujoco"] and runs[0]["versions"]["pin"]
    repo = Path(__file__).resolve().parents[1]
    if (repo / ".git").exists():
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True).stdout.strip()
        assert runs[0]["commit"] == head and isinstance(runs[0]["dirty"], bool)


def test_a_killed_run_still_names_its_code(h12, tmp_path, monkeypatch):
    """The start line of runs.jsonl is written before any episode: an interrupted run keeps its provenance."""
    import json

    import wbc_avoid.evaluation as evaluation

    run_mpc = load_benchmark("run_mpc")

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluation, "run_grid", killed)
    out = tmp_path / "o"
    with pytest.raises(KeyboardInterrupt):
        run_mpc.main(["--controller", "hold", "--limit", "1", "--duration", "0.05", "--workers", "1", "--no-progress", "--out", str(out)])
    (line,) = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    assert line["event"] == "start" and line["episodes_before"] == 0 and "episodes_after" not in line
    assert line["versions"]["mujoco"]


def test_parse_options_reads_json_values_and_names_bad_items():
    items = ["max_iter=4", 'weights="code"', "avoidance_margin=null", 'weight_overrides={"cps_proximity": 20}']
    assert parse_options(items) == {"max_iter": 4, "weights": "code", "avoidance_margin": None, "weight_overrides": {"cps_proximity": 20}}
    assert parse_options([]) == {}
    for bad, message in (("max_iter", "KEY=VALUE"), ("1x=2", "KEY=VALUE"), ("weights=code", "weights: VALUE must be JSON")):
        with pytest.raises(InvalidInputError, match=message):
            parse_options([bad])
