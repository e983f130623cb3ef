"""Grid backends (issue 21): the same records on the local backend and on Ray, a Ray worker or a
local pool worker killed mid-episode is rerun and its episode written once, run_mpc.py --backend /
--address, Ray is an optional extra (the Ray tests skip without it; CI installs ".[dev,ray]")."""

from __future__ import annotations

import importlib.util
import io
import os
import signal
import sys
import types
from pathlib import Path

import pytest
from conftest import load_benchmark

from wbc_avoid.backends import LocalBackend, RayBackend, WorkerLostError, WorkerStartError, make_backend
from wbc_avoid.errors import InvalidInputError
from wbc_avoid.evaluation import GridProgress, make_controller, run_grid
from wbc_avoid.launcher import sample_trajectories
from wbc_avoid.results import STORE_NAME, ResultsStore, TrajectorySet
from wbc_avoid.sim import EpisodeConfig, HoldHome

HOLD = EpisodeConfig(duration=0.6)
MPC = EpisodeConfig(duration=0.3)  # 15 replans
CHEAP_MPC = {"n_knots": 8, "horizon": 0.3, "max_iter": 2}  # about 1 s per episode


def _comparable(rows: list[dict[str, str]]) -> list[dict]:
    """Rows without their wall times (nor the solver's, inside controller_stats): the benchmark's own."""
    return load_benchmark("backend_throughput").comparable(rows)


def test_run_mpc_on_a_ray_instance_of_its_own(tmp_path):
    """``run_mpc.py --backend ray`` (no --address): a local Ray instance sized by --workers,
    stopped after the run; the same rows as --backend local."""
    ray = pytest.importorskip("ray", reason='the Ray backend needs the ray extra: pip install "wbc_avoid[ray]"')
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process (this test starts its own)")
    run_mpc = load_benchmark("run_mpc")
    argv = ["--controller", "hold", "--limit", "3", "--duration", "0.3", "--no-progress"]
    assert run_mpc.main([*argv, "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray")]) == 0
    assert not ray.is_initialized()  # the instance it started is stopped
    run_mpc.main([*argv, "--workers", "1", "--out", str(tmp_path / "local")])
    rows = {}
    for name in ("ray", "local"):
        with ResultsStore(tmp_path / name / STORE_NAME) as store:
            rows[name] = store.rows()
    assert len(rows["ray"]) == 3
    assert _comparable(rows["ray"]) == _comparable(rows["local"])


def test_bad_backend_or_address_stops_before_any_file(tmp_path, capsys):
    run_mpc = load_benchmark("run_mpc")
    out = tmp_path / "o"
    for argv, named in [
        (["--backend", "dask"], "unknown backend 'dask'"),
        (["--address", "auto"], "--address 'auto' is a Ray cluster's"),
        (["--backend", "ray", "--address", "not an address"], "Ray address 'not an address'"),
        (["--backend", "ray", "--address", "127.0.0.1:1"], "Ray address '127.0.0.1:1': nothing answers"),  # in seconds
    ]:
        if "127.0.0.1:1" in argv and importlib.util.find_spec("ray") is None:
            named = "needs Ray, an optional extra"
        with pytest.raises(SystemExit) as stop:
            run_mpc.main(["--controller", "hold", "--out", str(out), *argv])
        assert named in capsys.readouterr().err + str(stop.value.code)  # a parser error, or sys.exit's message
        assert not out.exists()


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray with 2 CPUs for this module's tests, shut down after them."""
    ray = pytest.importorskip("ray", reason='the Ray backend needs the ray extra: pip install "wbc_avoid[ray]"')
    import ray.cloudpickle  # noqa: F811 (the submodule, not a new name)

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _grid(out: Path, backend, controller, trajectories, episode, options=None, workers=None, progress=False, factory=make_controller):
    return run_grid(
        out, factory, controller, ["cps"], [0.25], trajectories, workers=workers, episode=episode, progress=progress, options=options,
        backend=backend,
    )  # fmt: skip


def test_both_backends_give_the_same_records(h12, ray_local, tmp_path):
    """The hold controller and two short AvoidMPC episodes: the same rows (but wall times) from
    the local backend (in this process) and from Ray (two actors)."""
    hold = TrajectorySet.of(sample_trajectories(h12, 3, seed=2))
    mpc = TrajectorySet.of(sample_trajectories(h12, 2, seed=3))
    local = _grid(tmp_path / "local", LocalBackend(), "hold", hold, HOLD, workers=1)
    local += _grid(tmp_path / "local", LocalBackend(), "mpc", mpc, MPC, dict(CHEAP_MPC), workers=1)
    progress = GridProgress(stream=io.StringIO(), every=0.0)
    on_ray = _grid(tmp_path / "ray", RayBackend(), "hold", hold, HOLD, workers=2, progress=progress)
    assert len(progress.startup) == 2 and sum(progress.episodes.values()) == 3  # two actors, each built once
    assert all(t > 0 for t in progress.startup.values())
    lines = progress.stream.getvalue().splitlines()
    assert "[ray] 3/3 episodes" in lines[-2] and "3 this run" in lines[-2] and "episodes/min" in lines[-2] and "ETA 00:00" in lines[-2]
    assert "2 worker(s), start-up" in lines[-1]
    progress = GridProgress(stream=io.StringIO())
    on_ray += _grid(tmp_path / "ray", RayBackend(), "mpc", mpc, MPC, dict(CHEAP_MPC), workers=3, progress=progress)
    assert progress.notes == ["ray: 3 workers asked, but Ray has 2 CPU(s): 2 worker(s)"]  # not a third actor waiting forever
    assert len(local) == len(on_ray) == 5
    assert _comparable(local) == _comparable(on_ray)
    assert _grid(tmp_path / "ray", RayBackend(), "hold", hold, HOLD, workers=2) == on_ray[:3]  # resumed: nothing rerun
    with ResultsStore(tmp_path / "ray" / STORE_NAME) as store:
        assert len(store.rows()) == 5


class _KillOnce:
    """HoldHome that SIGKILLs its own process in the middle of the first episode any worker runs
    (``marker``: a file made first, so that exactly one worker dies in the whole run)."""

    def __init__(self, robot, marker: str) -> None:
        self.inner, self.marker, self.steps = HoldHome(robot), marker, 0

    def reset(self, observation) -> None:
        self.steps = 0
        self.inner.reset(observation)

    def act(self, observation):
        self.steps += 1
        if self.steps == 20:
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.close(fd)
                os.kill(os.getpid(), signal.SIGKILL)
        return self.inner.act(observation)


def _killing_factory(robot, controller, config, sensing_range, options):
    return _KillOnce(robot, options["marker"])


def test_a_killed_ray_worker_is_rerun_and_its_episode_written_once(h12, ray_local, tmp_path):
    trajectories = TrajectorySet.of(sample_trajectories(h12, 4, seed=4))
    marker = tmp_path / "killed"
    progress = GridProgress(stream=io.StringIO())
    options = {"marker": str(marker)}
    rows = _grid(tmp_path / "o", RayBackend(), "hold", trajectories, HOLD, options, workers=2, progress=progress, factory=_killing_factory)
    assert marker.is_file()  # a worker process was killed mid-episode
    assert [n for n in progress.notes if "worker was lost" in n and "try 1/3" in n]
    assert sorted(int(r["trajectory"]) for r in rows) == [0, 1, 2, 3]
    with ResultsStore(tmp_path / "o" / STORE_NAME) as store:
        assert sorted(int(r["trajectory"]) for r in store.rows()) == [0, 1, 2, 3]  # exactly one record per episode
    plain = _grid(tmp_path / "plain", LocalBackend(), "hold", trajectories, HOLD, workers=1)
    assert [r["hit_time"] for r in rows] == [r["hit_time"] for r in plain]  # and the rerun episode is the same episode


def test_a_killed_local_pool_worker_is_rerun_and_its_episode_written_once(h12, tmp_path):
    """The local pool loses a worker mid-episode: the run goes on in a new pool (it used to wait for
    the dead worker forever), every episode is written once and the rerun one is the same episode."""
    trajectories = TrajectorySet.of(sample_trajectories(h12, 4, seed=4))
    marker = tmp_path / "killed"
    progress = GridProgress(stream=io.StringIO())
    options = {"marker": str(marker)}
    local = LocalBackend()
    rows = _grid(tmp_path / "o", local, "hold", trajectories, HOLD, options, workers=2, progress=progress, factory=_killing_factory)
    assert marker.is_file()  # a worker process was killed mid-episode
    assert [n for n in progress.notes if "pool worker was lost (pool 1/3)" in n]
    assert sorted(int(r["trajectory"]) for r in rows) == [0, 1, 2, 3]
    with ResultsStore(tmp_path / "o" / STORE_NAME) as store:
        assert sorted(int(r["trajectory"]) for r in store.rows()) == [0, 1, 2, 3]
    plain = _grid(tmp_path / "plain", LocalBackend(), "hold", trajectories, HOLD, workers=1)
    assert [r["hit_time"] for r in rows] == [r["hit_time"] for r in plain]


def test_a_local_pool_that_keeps_losing_workers_stops_the_run(h12, tmp_path):
    """With one try, the lost worker stops the run with WorkerLostError (not a hang)."""
    trajectories = TrajectorySet.of(sample_trajectories(h12, 2, seed=4))
    options = {"marker": str(tmp_path / "killed")}
    with pytest.raises(WorkerLostError, match="lost in each of 1 pools"):
        _grid(tmp_path / "o", LocalBackend(tries=1), "hold", trajectories, HOLD, options, workers=2, factory=_killing_factory)
    for bad in (0, 1.5, True):
        with pytest.raises(InvalidInputError, match="LocalBackend.tries"):
            LocalBackend(tries=bad)


def test_a_worker_that_cannot_start_stops_the_run(h12, ray_local, tmp_path, monkeypatch):
    """A factory the workers cannot import (as wbc_avoid missing on a node): WorkerStartError at
    once, not three tries of every episode; nothing stored."""
    module = types.ModuleType("only_in_this_process")
    exec("def factory(*args):\n    raise AssertionError('never called')\n", module.__dict__)
    module.factory.__module__ = module.__name__
    monkeypatch.setitem(sys.modules, module.__name__, module)  # pickled by reference: the workers cannot import it
    trajectories = sample_trajectories(h12, 2, seed=0)
    with pytest.raises(WorkerStartError, match="could not build its EpisodeWorker"):
        _grid(tmp_path / "o", RayBackend(), "hold", trajectories, HOLD, workers=2, factory=module.factory)
    with ResultsStore(tmp_path / "o" / STORE_NAME) as store:
        assert store.rows() == []


def test_backend_choice_and_the_missing_extra(monkeypatch, tmp_path, h12):
    assert isinstance(make_backend("local"), LocalBackend)
    if importlib.util.find_spec("ray") is not None:  # else: the missing extra below
        assert make_backend("ray", "auto") == RayBackend("auto")
    with pytest.raises(InvalidInputError, match="needs --backend ray"):
        make_backend("local", "auto")
    with pytest.raises(InvalidInputError, match="unknown backend"):
        make_backend("dask")
    for bad in ("", "localhost", "ray://", "host:port", "a b:1"):
        with pytest.raises(InvalidInputError, match=f"Ray address '{bad}'"):
            RayBackend(bad)
    for good in ("auto", "10.0.0.1:6379", "head:6379", "ray://head:10001"):
        assert RayBackend(good).address == good
    with pytest.raises(InvalidInputError, match="must be a wbc_avoid.backends.Backend"):
        _grid(tmp_path / "o", "ray", "hold", sample_trajectories(h12, 1, seed=0), HOLD)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(InvalidInputError, match=r'--backend ray: .*pip install "wbc_avoid\[ray\]"'):
        make_backend("ray")
    with pytest.raises(ImportError, match=r'pip install "wbc_avoid\[ray\]"'):
        _grid(tmp_path / "o", RayBackend(), "hold", sample_trajectories(h12, 1, seed=0), HOLD)
