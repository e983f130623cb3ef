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


def _command(script: str, *args: str) -> subprocess.CompletedProcess:
    """Run a benchmark script in a fresh process (mujoco picks its GL backend at import: MUJOCO_GL=egl
    unless set); skip the test, with the command's message, where no OpenGL context can be made."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), *args, "--no-progress"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
    if proc.returncode == render.NO_GL_EXIT or "found no OpenGL context" in proc.stderr:
        pytest.skip(f"no OpenGL context for offscreen rendering: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    return proc


def _frames(path: Path) -> tuple[list[np.ndarray], list[int]]:
    """A GIF's frames (RGB) and their durations [ms]."""
    from PIL import Image, ImageSequence

    with Image.open(path) as gif:
        frames = [(np.asarray(f.convert("RGB")), f.info["duration"]) for f in ImageSequence.Iterator(gif)]
    return [f for f, _ in frames], [d for _, d in frames]


def test_renders_a_short_hold_episode_and_reads_it_back(tmp_path):
    """0.2 s of the hold controller at 160x120: one frame per 1/30 s of simulated time, read back with Pillow,
    each shown 1/30 s (30 ms: GIF keeps 10 ms units), the last one 1 s longer."""
    out = tmp_path / "hold.gif"
    proc = _command(
        "render_episode.py", "--controller", "hold", "--trajectory", "1", "--duration", "0.2", "--size", "160x120", "--out", str(out)
    )
    frames, durations = _frames(out)
    assert all(f.shape == (120, 160, 3) for f in frames)
    # ticks at 0, 0.002, ..., 0.198 s: frames at 0, 1/30, ..., 5/30 s
    assert len(frames) == len(render.frame_times(0.198, 30.0)) == 6
    assert durations == [30] * 5 + [1030]
    assert out.stat().st_size < 200_000
    assert "6 frames 160x120" in proc.stdout and "success" in proc.stdout  # trajectory 1 reaches the robot at 0.33 s


def _red_text(frame: np.ndarray, line: int) -> int:
    """Pixels of the red text colour in the left half of the frame's top text line ``line`` (0, 1) at 320x240
    (draw_text: 10 px font, 12 px per line, 3 px border)."""
    band = frame[3 + 12 * line : 3 + 12 * (line + 1), :160].astype(int)
    return int(np.sum((band[..., 0] > 200) & (band[..., 1] < 150) & (band[..., 2] < 150)))


def test_a_hit_episode_ends_on_a_frame_that_names_the_hit(tmp_path):
    """Trajectory 1 hits the holding robot at 0.33 s, where the episode ends: frames at 0, ..., 9/30 s
    and one more at the hit, whose time line turns red and names the shape."""
    out = tmp_path / "hit.gif"
    proc = _command(
        "render_episode.py", "--controller", "hold", "--trajectory", "1", "--duration", "0.5", "--size", "320x240", "--out", str(out)
    )
    frames, durations = _frames(out)
    assert len(frames) == 11 and "hit on left_upper_arm_capsule at 0.33 s" in proc.stdout
    assert len(durations) == 11 and durations[-1] > 1000
    assert _red_text(frames[0], 1) == 0 and _red_text(frames[-2], 1) == 0  # before the hit: white
    assert _red_text(frames[-1], 1) > 20


def test_run_mpc_video_renders_the_first_episodes(tmp_path):
    """``run_mpc.py --video 1``: the run's first episode rendered into OUT/video/, its outcome as stored."""
    proc = _command(
        "run_mpc.py", "--controller", "hold", "--limit", "2", "--duration", "0.2", "--workers", "1", "--video", "1", "--out", str(tmp_path)
    )
    videos = sorted((tmp_path / "video").iterdir())
    assert [v.name for v in videos] == ["hold_cps_0.25_traj0.gif"]
    frames, _ = _frames(videos[0])
    assert len(frames) == 6 and frames[0].shape == (480, 640, 3)
    assert "(as stored)" in proc.stdout


def test_gif_palette_keeps_the_overlay_colours(tmp_path):
    """A short yellow line over smooth shading and a shaded red ball keeps its colour (one palette over the
    frames with the overlays' swatches; a per-frame median cut of 128 colours gives those 40 pixels
    (191, 186, 147), and turned the rendered path pink)."""
    yy, xx = np.mgrid[:120, :160]
    frame = np.stack([60 + 120 * yy / 119 * xx / 159, 70 + 110 * yy / 119, 90 + 100 * xx / 159], axis=-1)
    ball = (yy - 60) ** 2 + (xx - 110) ** 2 < 25**2
    frame[ball] = np.stack([150 + 2 * (xx[ball] - 85), np.full(ball.sum(), 20), np.full(ball.sum(), 20)], axis=-1)
    frame = frame.astype(np.uint8)
    frame[100, 20:60] = (255, 217, 25)  # the path's yellow
    out = render.write_video([frame] * 4, tmp_path / "p.gif", fps=30.0)
    back, _ = _frames(out)
    assert np.abs(back[-1][100, 20:60].astype(int) - [255, 217, 25]).max() <= 24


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
    # In front of the robot (it faces +x), across the approach: 90 - 25 deg from its horizontal direction.
    assert cam.position()[0] > cam.lookat[0]
    approach = np.array([-1.0, -0.5]) / np.hypot(1.0, 0.5)
    assert abs(f[:2] @ approach) / np.linalg.norm(f[:2]) == pytest.approx(np.sin(np.deg2rad(25.0)))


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
    assert record.hit and render.outcome_text(record) == f"hit on {record.hit_geom} at {record.hit_time:.2f} s"
    assert render.time_line(record, record.hit_time - 0.01) == (f"t = {record.hit_time - 0.01:.2f} s", (255, 255, 255))
    text, colour = render.time_line(record, record.hit_time)
    assert text.endswith(f"HIT {record.hit_geom}") and colour != (255, 255, 255)
