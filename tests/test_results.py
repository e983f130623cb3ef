"""The results store (issue 20): an episode's identity is everything that determines it, written
once even by two processes, read alike by the resume, the summary, the figures and the export;
bad arguments are refused before anything is written."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import BENCHMARKS, load_benchmark

ROOT = BENCHMARKS.parent
HOLD = ["--controller", "hold", "--workers", "1", "--no-progress"]


@pytest.fixture(scope="module")
def run_mpc():
    return load_benchmark("run_mpc")


def _main(run_mpc, out: Path, *extra: str, limit: int = 2, duration: float = 0.05) -> int:
    return run_mpc.main([*HOLD, "--limit", str(limit), "--duration", str(duration), "--out", str(out), *extra])


def _csv(out: Path) -> list[dict[str, str]]:
    with (out / "results.csv").open(newline="") as f:
        return [r for r in csv.DictReader(f) if any(r.values())]


# --- findings of issue 20, through the command line (each fails on the code before the store) ---


def test_another_duration_is_another_episode(run_mpc, tmp_path):
    """A rerun with another --duration ran nothing and reported the old 0.05 s episodes as 0.1 s ones."""
    out = tmp_path / "o"
    _main(run_mpc, out, duration=0.05)
    _main(run_mpc, out, duration=0.1)
    rows = _csv(out)
    assert len(rows) == 4
    by_duration = {d: [r for r in rows if json.loads(r["episode"])["duration"] == d] for d in (0.05, 0.1)}
    assert [len(v) for v in by_duration.values()] == [2, 2]
    assert {r["survival_time"] for r in by_duration[0.1]} == {"0.100"}  # nothing lands within 0.1 s
    summary = (out / "summary.md").read_text()
    assert "| cps | 0.25 | 2 |" in summary and "Runs in this folder: 2" in summary
    (this,) = [line for line in summary.splitlines() if line.startswith("| **this** |")]
    assert "| 0.1 |" in this


def test_another_trajectory_file_is_another_episode(run_mpc, tmp_path):
    """A rerun with --trajectories trajectories_seed1.json reported the seed-0 episodes as seed 1's."""
    out = tmp_path / "o"
    _main(run_mpc, out)
    _main(run_mpc, out, "--trajectories", str(BENCHMARKS / "trajectories_seed1.json"))
    rows = _csv(out)
    assert len(rows) == 4 and len({r["trajectory_set"] for r in rows}) == 2
    assert {Path(r["trajectory_source"]).name for r in rows} == {"trajectories.json", "trajectories_seed1.json"}
    summary = (out / "summary.md").read_text()
    (this,) = [line for line in summary.splitlines() if line.startswith("| **this** |")]
    assert "trajectories_seed1.json" in this


def test_another_range_adds_to_the_summary(run_mpc, tmp_path):
    """--range 0.2 into a 0.15 m folder rewrote the summary for 0.2 alone."""
    out = tmp_path / "o"
    _main(run_mpc, out, "--range", "0.15")
    _main(run_mpc, out, "--range", "0.2")
    summary = (out / "summary.md").read_text()
    assert "| cps | 0.15 | 2 |" in summary and "| cps | 0.2 | 2 |" in summary
    assert "Runs in this folder: 1" in summary and "cps 0.15 m (2), cps 0.2 m (2)" in summary
    assert len(_csv(out)) == 4


def test_a_blank_line_in_the_csv_loses_nothing(run_mpc, tmp_path):
    """One blank line in results.csv made the resume cut every row after it; a smaller rerun never redid them."""
    from wbc_avoid.evaluation import load_results

    out = tmp_path / "o"
    _main(run_mpc, out, limit=3)
    lines = (out / "results.csv").read_text().splitlines(keepends=True)
    (out / "results.csv").write_text("".join([*lines[:2], "\n", *lines[2:]]))
    assert [r["trajectory"] for r in load_results(out / "results.csv")] == ["0", "1", "2"]
    _main(run_mpc, out, limit=1)
    assert sorted(r["trajectory"] for r in _csv(out)) == ["0", "1", "2"]


def test_two_runs_on_one_folder_write_each_episode_once(tmp_path):
    """Two processes on one --out wrote every episode twice, and the summary counted both."""
    out = tmp_path / "o"
    argv = [sys.executable, str(BENCHMARKS / "run_mpc.py"), *HOLD, "--limit", "30", "--duration", "0.05", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    procs = [subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    rows = _csv(out)
    assert sorted(int(r["trajectory"]) for r in rows) == list(range(30))
    assert "| cps | 0.25 | 30 |" in (out / "summary.md").read_text()


@pytest.mark.parametrize(
    "argv",
    [
        ["--duration", "0"],
        ["--duration", "-1"],
        ["--duration", "nan"],
        ["--duration", "inf"],
        ["--limit", "100000"],
        ["--seed", "1", "--limit", "101"],
        ["--seed", "-1"],
        ["--range", "nan"],
        ["--range", "inf"],
    ],
)
def test_bad_arguments_are_refused_before_any_file(run_mpc, tmp_path, argv, capsys):
    """--duration 0/-1/nan left an options.json behind, --limit 100000 was capped without a word."""
    out = tmp_path / "o"
    base = [*HOLD, "--out", str(out)]
    if "--limit" not in argv:
        base += ["--limit", "1"]
    with pytest.raises(SystemExit) as exc:
        run_mpc.main([*base, *argv])
    message = str(exc.value.code) + capsys.readouterr().err
    assert argv[-2] in message and argv[-1] in message.lower()
    assert not out.exists()


def test_a_folder_from_before_the_store_is_refused(run_mpc, tmp_path):
    """Its episodes' duration, timing and trajectories are unknown: neither resumed nor mixed."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "results.csv").write_text("controller,config\n")
    with pytest.raises(SystemExit, match="before the results store"):
        _main(run_mpc, out)
    assert sorted(p.name for p in out.iterdir()) == ["results.csv"]


# --- the store itself ---


def _key(index: int, duration: float = 0.5):
    from wbc_avoid.results import EpisodeKey, RunKey
    from wbc_avoid.sim import EpisodeConfig

    return EpisodeKey(RunKey.of("hold", {}, "ab" * 32, EpisodeConfig(duration=duration)), "cps", 0.25, index)


def _outcome(index: int):
    from wbc_avoid.results import Outcome

    return Outcome(True, False, None, None, None, False, None, 1.5, 0.5, 250, 0.1, 5.0, "{}", json.dumps([0.0] * 3))


WRITER = """
import sys
from test_results import _key, _outcome
from wbc_avoid.results import CodeVersion, ResultsStore
store = ResultsStore(sys.argv[1])
first = int(sys.argv[2])
added = sum(store.add(_key(i), _outcome(i), CodeVersion("writer" + sys.argv[2], False)) for i in range(first, first + 200))
print(added)
"""


def test_two_writer_processes_never_duplicate(tmp_path):
    """Two processes insert 200 keys each into one store, 100 of them the same: 300 rows, each once."""
    from wbc_avoid.results import ResultsStore

    path = tmp_path / "results.sqlite"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    procs = [
        subprocess.Popen([sys.executable, "-c", WRITER, str(path), first], env=env, stdout=subprocess.PIPE, text=True)
        for first in ("0", "100")
    ]
    added = []
    for p in procs:
        stdout, _ = p.communicate(timeout=60)
        assert p.returncode == 0
        added.append(int(stdout))
    assert sum(added) == 300  # every shared key went in once, whichever process came first
    with ResultsStore(path) as store:
        rows = store.rows()
        assert sorted(int(r["trajectory"]) for r in rows) == list(range(300))
        (info,) = store.runs()
    assert info.episodes == 300 and set(info.code_versions) <= {"writer0", "writer100"}


def test_store_keys_the_whole_identity(tmp_path):
    from wbc_avoid.results import CodeVersion, EpisodeKey, ResultsStore, RunKey
    from wbc_avoid.sim import EpisodeConfig

    code = CodeVersion("abc", None)
    with ResultsStore(tmp_path / "r.sqlite") as store:
        assert store.add(_key(0), _outcome(0), code) and not store.add(_key(0), _outcome(0), code)
        assert store.add(_key(0, duration=0.6), _outcome(0), code)
        # 3 and 3.0 s are one duration; the same options in another order are the same options
        a = RunKey.of("mpc", {"n_knots": 8, "smooth": True}, "cd" * 32, EpisodeConfig(duration=3))
        b = RunKey.of("mpc", {"smooth": True, "n_knots": 8}, "cd" * 32, EpisodeConfig(duration=3.0))
        assert a == b and store.add(EpisodeKey(a, "cps", 0.25, 0), _outcome(0), code)
        assert not store.add(EpisodeKey(b, "cps", 0.25, 0), _outcome(0), code)
        realtime = RunKey.of("mpc", {"n_knots": 8, "smooth": True}, "cd" * 32, EpisodeConfig(realtime=True))
        assert store.add(EpisodeKey(realtime, "cps", 0.25, 0), _outcome(0), code)
        assert len(store.rows()) == 4 and len(store.runs()) == 4
        assert [r["trajectory"] for r in store.rows(a)] == ["0"] and realtime.timing_text() == "real time, measured"


def test_trajectory_sets_and_foreign_files(h12, tmp_path):
    from wbc_avoid import InvalidInputError
    from wbc_avoid.launcher import load_trajectories, sample_trajectories
    from wbc_avoid.results import ResultsStore, TrajectorySet

    seed0 = TrajectorySet.of(load_trajectories(BENCHMARKS / "trajectories.json", h12))
    seed1 = TrajectorySet.of(load_trajectories(BENCHMARKS / "trajectories_seed1.json", h12))
    assert seed0.digest != seed1.digest and seed0.first(3).digest == seed0.digest and len(seed0.first(3)) == 3
    assert TrajectorySet.of(sample_trajectories(h12, 2, seed=0)).digest != TrajectorySet.of(sample_trajectories(h12, 3, seed=0)).digest
    with pytest.raises(InvalidInputError, match="holds 100 trajectories, not 101"):
        seed0.first(101)
    (tmp_path / "x.sqlite").write_text("not a database\n")
    with pytest.raises(InvalidInputError, match="not a wbc_avoid results store"):
        ResultsStore(tmp_path / "x.sqlite")
    with pytest.raises(InvalidInputError, match="no results store"):
        ResultsStore(tmp_path / "missing.sqlite", create=False)
    assert not (tmp_path / "missing.sqlite").exists()
