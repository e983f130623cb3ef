"""benchmarks/render_episode.py: a short episode rendered and read back (skipped where no GL is found),
the recorder around run_episode, and the drawing's pure parts (no GL needed)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import load_benchmark

from wbc_avoid.launcher import sample_trajectories
from wbc_avoid.sim import EpisodeConfig, HoldHome, Planner, run_episode

ROOT = Path(__file__).resolve().parents[1]
render = load_benchmark("render_episode")


def test_renders_a_short_hold_episode_and_reads_it_back(tmp_path):
    """0.2 s of the hold controller at 160x120: one frame per 1/30 s of simulated time, read back with Pillow.

    Run as the command (a fresh process: mujoco picks its GL backend at import, with MUJOCO_GL=egl
    unless set); skipped, with the command's message, where no OpenGL context can be made."""
    from PIL import Image

    out = tmp_path / "hold.gif"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "render_episode.py"), "--controller", "hold", "--trajectory", "1"]
    cmd += ["--duration", "0.2", "--size", "160x120", "--out", str(out), "--no-progress"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
    if proc.returncode == render.NO_GL_EXIT:
        pytest.skip(f"no OpenGL context for offscreen rendering: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    with Image.open(out) as gif:
        assert gif.size == (160, 120)
        # ticks at 0, 0.002, ..., 0.198 s: frames at 0, 1/30, ..., 5/30 s
        assert gif.n_frames == len(render.frame_times(0.198, 30.0)) == 6
    assert out.stat().st_size < 200_000
    assert "6 frames 160x120" in proc.stdout and "success" in proc.stdout  # trajectory 1 reaches the robot at 0.33 s


def test_recorder_keeps_every_tick_of_run_episode(h12):
    trajectory = sample_trajectories(h12, 1, seed=0)[0]
    recorder = render.recorder_for(HoldHome(h12))
    assert not isinstance(recorder, Planner)
    record = run_episode(h12, recorder, trajectory, EpisodeConfig(duration=0.05))
    times = [t.observation.time for t in recorder.ticks]
    assert len(times) == record.steps == 25
    np.testing.assert_allclose(times, 0.002 * np.arange(25), atol=1e-12)
    assert all(t.plan is None for t in recorder.ticks)
    np.testing.assert_allclose(recorder.ticks[0].observation.obstacle_position, trajectory.position)


class _Planner:
    """A planner whose ``act`` composes plan / apply / control itself, as AvoidMPC's does."""

    def __init__(self, targets: np.ndarray) -> None:
        self.targets, self.plans, self.current = targets, 0, None

    def reset(self, observation) -> None:
        self.next = 0.0

    def replan_due(self, time: float) -> bool:
        return time + 1e-12 >= self.next

    def plan(self, observation):
        self.next = observation.time + 0.02
        self.plans += 1
        return ("plan", self.plans)

    def apply(self, plan) -> None:
        self.current = plan

    def control(self, observation) -> np.ndarray:
        return self.targets

    def act(self, observation) -> np.ndarray:
        if self.replan_due(observation.time):
            self.apply(self.plan(observation))
        return self.control(observation)


@pytest.mark.parametrize("realtime", [False, True])
def test_recorder_sees_the_applied_plan_in_both_timings(h12, realtime):
    """Synchronous: the plans applied inside ``act``; real time (run_episode's own loop): those applied
    when their fixed latency has passed. Either way each tick names the plan that acted on it."""
    planner = _Planner(np.array(h12.u_home))
    recorder = render.recorder_for(planner)
    assert isinstance(recorder, Planner)
    episode = EpisodeConfig(duration=0.1, realtime=True, latency=0.004) if realtime else EpisodeConfig(duration=0.1)
    run_episode(h12, recorder, None, episode)
    plans = [t.plan for t in recorder.ticks]
    assert len(plans) == 50
    if realtime:  # made at 0 s, acting from step 2 (0.004 s)
        assert plans[:2] == [None, None] and plans[2] == ("plan", 1)
    else:
        assert plans[0] == ("plan", 1)
    assert plans[-1] == planner.current and planner.plans == 5


def test_cps_readings_are_the_papers_normalised_form():
    d = np.array([-0.01, 0.0, 0.05, 0.15, 0.2])
    np.testing.assert_allclose(render.cps_readings(d, 0.15), [1.0, 1.0, 1 - 0.05 / 0.15, 0.0, 0.0])
    rgba = render.reading_colours(render.cps_readings(d, 0.15))
    assert rgba.shape == (5, 4) and np.all(rgba[:, 3] == 1)
    np.testing.assert_allclose(rgba[1, :3], [1.0, 0.0, 0.0])  # full reading: red
    assert rgba[4, 1] > rgba[4, 0]  # no reading: green


def test_frames_sample_the_last_tick_at_or_before_them():
    ticks = 0.002 * np.arange(1500)
    times = render.frame_times(ticks[-1], 30.0)
    assert len(times) == 90 and times[1] == pytest.approx(1 / 30)
    idx = render.tick_indices(ticks, times)
    assert np.all(ticks[idx] <= times + 1e-9) and np.all(times - ticks[idx] < 0.002)


def test_camera_keeps_every_point_in_view():
    rng = np.random.default_rng(0)
    points = np.r_[rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 1.7], (50, 3)), [[2.0, 1.5, 2.5], [0.5, -2.0, 0.3]]]
    aspect, fovy = 4 / 3, 45.0
    cam = render.framing_camera(points, np.array([-1.0, -0.5, 0.0]), aspect, fovy)
    f = cam.forward()
    right = np.cross(f, [0, 0, 1])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    rel = points - cam.position()
    depth = rel @ f
    assert np.all(depth > 0)
    tan_y = np.tan(np.deg2rad(fovy) / 2)
    assert np.all(np.abs(rel @ up) / depth <= tan_y + 1e-9)
    assert np.all(np.abs(rel @ right) / depth <= aspect * tan_y + 1e-9)


def test_outputs_are_checked_before_simulating(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=".gif or .mp4"):
        render.check_output(tmp_path / "x.avi")
    monkeypatch.setattr(render.shutil, "which", lambda name: None)
    with pytest.raises(ValueError, match="ffmpeg"):
        render.check_output(tmp_path / "x.mp4")
    with pytest.raises(SystemExit):
        render.parse_args(["--out", str(tmp_path / "x.mp4")])
    render.check_output(tmp_path / "x.gif")
    assert render.parse_size("320x240") == (320, 240)
    run_mpc = load_benchmark("run_mpc")
    for argv in (["--video", "-1"], ["--video", "1", "--video-format", "mp4"]):
        with pytest.raises(SystemExit):
            run_mpc.parse_args(argv)
    assert run_mpc.parse_args(["--video", "2"]).video == 2


def test_outcome_text_names_the_shape_or_the_fall(h12):
    record = run_episode(h12, HoldHome(h12), sample_trajectories(h12, 1, seed=0)[0], EpisodeConfig(duration=1.0))
    assert record.hit and render.outcome_text(record).startswith(f"hit: {record.hit_geom} ({record.hit_link}) at ")
