"""One episode rendered offscreen with MuJoCo's renderer, to a GIF (or an MP4 where ffmpeg is found).

    python benchmarks/render_episode.py --trajectory 0 --range 0.15 --out docs/dodge.gif
    python benchmarks/render_episode.py --trajectory 3 --controller hold --duration 1 --out hold.gif
    python benchmarks/render_episode.py --trajectory 0 --size 320x240 --fps 15 --speed 0.5 --out slow.gif

The episode is simulated by :func:`wbc_avoid.sim.run_episode` itself (one episode loop): the
controller is wrapped in a recorder whose ``act`` / ``control`` keep each 0.002 s tick's
observation and the plan the MPC follows; the frames are drawn afterwards from that record, at
``--fps`` frames per second of simulated time (default 30), with a fixed camera that frames the
robot and the obstacle's flight. Drawn over the scene:

* the skin's 63 CPS sites, coloured by their reading ``c_i = 1 - d_i / r_max`` inside the range
  (``--range``), else 0 (the paper's Eq. 5; green: no reading, yellow to red: 0 to 1), with ``d_i``
  the distance from the site to the obstacle's surface, computed from the simulator's obstacle
  position (the true one: no perturbation is rendered);
* the obstacle's predicted path over the controller's horizon (its obstacle model, ballistic;
  yellow), from the tick's observation;
* the plan's ghost (translucent magenta): the planned pose at the plan's knot of closest approach
  (the knot where the predicted obstacle comes nearest to a planned CPS site), with the obstacle
  where it is predicted then (a translucent magenta ball); none once the obstacle recedes;
* the controller, the sim time (red, naming the shape, from a hit or fall on) and the episode's
  outcome (success with its minimum clearance / hit, with the collision shape and body / fall).

The sky is a gradient skybox added to the rendering's copy of the scene (the scene has none).
Progress bars (tqdm) on stderr while it simulates and while it renders; ``--no-progress``: none.

MuJoCo renders through EGL (``MUJOCO_GL=egl``, set here unless already set; ``osmesa`` is the
software fallback). ``.mp4`` needs an ``ffmpeg`` binary on PATH; a ``.gif`` needs only Pillow.
"""

import os

# Offscreen GL through EGL unless told otherwise; set before mujoco is imported (it picks its
# backend at import). One BLAS thread, as the main job's workers.
os.environ.setdefault("MUJOCO_GL", "egl")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
FORMATS = (".gif", ".mp4")
NO_GL_EXIT = 3
"""Exit status of the command when no OpenGL context can be made (the test skips on it)."""
NO_GL_HELP = (
    "MuJoCo found no OpenGL context for offscreen rendering (MUJOCO_GL={gl!r}): {error}\n"
    "Install an EGL driver (Debian/Ubuntu: apt-get install libegl1 libgl1; with an NVIDIA GPU its driver "
    "provides EGL) and keep MUJOCO_GL=egl, or install OSMesa (apt-get install libosmesa6) and set "
    "MUJOCO_GL=osmesa (software, slower); PyOpenGL comes with mujoco."
)


class NoGLError(RuntimeError):
    """No OpenGL context could be made for MuJoCo's offscreen renderer (the message says what to install)."""


# --------------------------------------------------------------------------- recording
@dataclass(frozen=True)
class Tick:
    """One control tick as the controller saw it: the observation (its time [s], robot state in
    Pinocchio conventions, obstacle centre [m] and velocity [m/s]) and the plan it followed (None:
    the controller does not plan, or no replan was applied yet)."""

    observation: object
    plan: object | None


class EpisodeRecorder:
    """A controller wrapper that records every tick of :func:`~wbc_avoid.sim.run_episode`.

    ``act`` records the tick's observation and the controller's applied plan, then returns the
    controller's targets unchanged. Where the controller plans (``apply``), its ``apply`` method is
    wrapped on the instance so that the plans :meth:`act` applies inside are seen too. Other
    attributes (``stats``, ``set_skin_faults``, ``horizon``...) are the controller's.

    Args:
        controller: the controller to record (it is used, and its ``apply`` wrapped, in place).
        progress: called with each tick's time [s] (a progress line), or None.
    """

    def __init__(self, controller, progress=None) -> None:
        self.controller = controller
        self.ticks: list[Tick] = []
        self.applied: object | None = None
        self._progress = progress
        apply = getattr(controller, "apply", None)
        if callable(apply):

            def recorded_apply(plan, _apply=apply):
                self.applied = plan
                return _apply(plan)

            controller.apply = recorded_apply

    def __getattr__(self, name: str):
        controller = self.__dict__.get("controller")
        if controller is None:
            raise AttributeError(name)
        return getattr(controller, name)

    def reset(self, observation) -> None:
        """Start a new record and reset the controller."""
        self.ticks, self.applied = [], None
        self.controller.reset(observation)

    def _record(self, observation) -> None:
        self.ticks.append(Tick(observation, self.applied))
        if self._progress is not None:
            self._progress(float(observation.time))

    def act(self, observation) -> np.ndarray:
        """The controller's targets [rad]; the tick is recorded after it acted (its plan applied)."""
        u = self.controller.act(observation)
        self._record(observation)
        return u


class PlannerRecorder(EpisodeRecorder):
    """:class:`EpisodeRecorder` of a :class:`~wbc_avoid.sim.Planner` (its methods spelled out, so
    that the real-time loop of ``run_episode`` sees a Planner); ``control`` records the tick."""

    def replan_due(self, time: float) -> bool:
        return self.controller.replan_due(time)

    def plan(self, observation):
        return self.controller.plan(observation)

    def apply(self, plan) -> None:
        self.controller.apply(plan)

    def control(self, observation) -> np.ndarray:
        u = self.controller.control(observation)
        self._record(observation)
        return u


def recorder_for(controller, progress=None) -> EpisodeRecorder:
    """The recorder of ``controller``: a :class:`PlannerRecorder` for a Planner, else an :class:`EpisodeRecorder`."""
    from wbc_avoid.sim import Planner

    cls = PlannerRecorder if isinstance(controller, Planner) else EpisodeRecorder
    return cls(controller, progress)


# --------------------------------------------------------------------------- pure helpers
def cps_readings(distances: np.ndarray, sensing_range: float) -> np.ndarray:
    """The paper's normalised CPS readings (Eq. 5): ``1 - d / r_max`` where ``d <= r_max``, else 0.

    Args:
        distances: site-to-obstacle-surface distances d [m] (negative: inside the obstacle).
        sensing_range: r_max [m].
    Returns:
        readings in [0, 1] (a site inside the obstacle reads 1).
    """
    d = np.asarray(distances, dtype=float)
    return np.where(d <= sensing_range, np.clip(1.0 - d / sensing_range, 0.0, 1.0), 0.0)


def reading_colours(readings: np.ndarray) -> np.ndarray:
    """RGBA (n, 4) of CPS readings in [0, 1]: green where 0 (no reading), yellow to red from 0 to 1."""
    c = np.clip(np.asarray(readings, dtype=float), 0.0, 1.0)
    rgba = np.tile([0.2, 0.75, 0.3, 1.0], (c.size, 1))
    on = c > 0
    rgba[on, 0] = 1.0
    rgba[on, 1] = 0.9 * (1.0 - c[on])
    rgba[on, 2] = 0.0
    return rgba


def frame_times(duration: float, fps: float) -> np.ndarray:
    """Times [s] of the frames of an episode that lasted ``duration`` [s] at ``fps`` frames per simulated second."""
    return np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps


def tick_indices(tick_times: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Index of the last tick at or before each time [s] (the first tick for earlier times)."""
    return np.clip(np.searchsorted(np.asarray(tick_times), np.asarray(times) + 1e-9, side="right") - 1, 0, len(tick_times) - 1)


@dataclass(frozen=True)
class CameraPose:
    """A free MuJoCo camera: point looked at [m], distance [m], azimuth and elevation [deg]."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def forward(self) -> np.ndarray:
        """Unit viewing direction (world frame)."""
        az, el = np.deg2rad(self.azimuth), np.deg2rad(self.elevation)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    def position(self) -> np.ndarray:
        """Camera position [m]."""
        return np.asarray(self.lookat) - self.distance * self.forward()


def framing_camera(
    points: np.ndarray, approach: np.ndarray, aspect: float, fovy: float = 45.0, elevation: float = -12.0, margin: float = 1.15
) -> CameraPose:
    """A fixed camera that sees every point, looking across the obstacle's approach.

    Args:
        points: (n, 3) world points [m] to keep in view (the robot's geoms and the obstacle's flight).
        approach: the obstacle's direction of travel (3,), world frame; the camera looks at right
            angles to its horizontal part (from the side where the robot faces, +x), tilted 25 deg
            towards the robot's front so that a sideways dodge reads too.
        aspect: image width / height.
        fovy: vertical field of view [deg] (the model's ``vis.global_.fovy``).
        elevation: [deg], negative looks down.
        margin: scale on the fitted distance (> 1 leaves a border).
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    heading = np.arctan2(approach[1], approach[0]) if np.hypot(approach[0], approach[1]) > 1e-6 else 0.0
    # The two views at right angles to the approach; keep the one whose camera sits in front (+x).
    candidates = [np.rad2deg(heading) + s * 90.0 for s in (1.0, -1.0)]
    azimuth = min(candidates, key=lambda a: np.cos(np.deg2rad(a)))  # forward's x < 0: the camera at +x
    azimuth += 25.0 if np.sin(np.deg2rad(azimuth)) * np.cos(np.deg2rad(azimuth)) >= 0 else -25.0
    f = CameraPose(tuple(centre), 1.0, float(azimuth), float(elevation)).forward()
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    tan_y = np.tan(np.deg2rad(fovy) / 2.0)
    tan_x = aspect * tan_y
    distance = 1.0
    for _ in range(4):  # fit the distance, then centre the points' image, twice over
        rel = pts - centre
        x, y, z = rel @ right, rel @ up, rel @ f
        distance = margin * float(max((np.maximum(np.abs(x) / tan_x, np.abs(y) / tan_y) - z).max(), 0.5))
        u, v = x / (distance + z), y / (distance + z)  # image coordinates (tangents)
        centre = centre + distance * (0.5 * (u.max() + u.min()) * right + 0.5 * (v.max() + v.min()) * up)
    return CameraPose(tuple(float(c) for c in centre), distance, float(azimuth), float(elevation))


def outcome_text(record) -> str:
    """``success (min clearance 0.02 m)``, ``hit on <shape> at 0.42 s`` (the collision shape; its body
    where the record names no shape) and/or ``fall at 1.10 s`` of an EpisodeRecord."""
    parts = []
    if record.hit:
        parts.append(f"hit on {record.hit_geom or record.hit_link} at {record.hit_time:.2f} s")
    if record.fell:
        parts.append(f"fall at {record.fell_time:.2f} s")
    return "; ".join(parts) if parts else f"success (min clearance {record.min_clearance:.2f} m)"


def time_line(record, t: float) -> tuple[str, tuple[int, int, int]]:
    """The frame's sim-time line at ``t`` [s] with its RGB colour: white, then red from the hit or fall on,
    naming it (``t = 0.50 s   HIT torso_box``)."""
    events = []
    if record.hit and t + 1e-9 >= record.hit_time:
        events.append(f"HIT {record.hit_geom or record.hit_link}")
    if record.fell and t + 1e-9 >= record.fell_time:
        events.append("FELL")
    text = f"t = {t:.2f} s" + (f"   {', '.join(events)}" if events else "")
    return text, ((255, 110, 110) if events else (255, 255, 255))


def episode_label(controller: str, config: str, sensing_range: float, trajectory: int) -> str:
    """The frames' first text line: ``mpc cps 0.15 m, trajectory 0`` (``hold`` names the skin's colours' range)."""
    if controller == "hold":
        return f"hold (PD at home), skin {sensing_range:g} m, trajectory {trajectory}"
    return f"{controller} {config} {sensing_range:g} m, trajectory {trajectory}"


def parse_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` in pixels, e.g. ``320x240``."""
    w, sep, h = text.lower().partition("x")
    if not sep or not (w.isdigit() and h.isdigit()) or int(w) < 16 or int(h) < 16:
        raise argparse.ArgumentTypeError(f"--size takes WIDTHxHEIGHT in pixels (at least 16x16), got {text!r}")
    return int(w), int(h)


def check_output(path: Path) -> None:
    """Raise ValueError unless ``path`` is a .gif, or an .mp4 with ffmpeg on PATH (checked before simulating)."""
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"--out must end in .gif or .mp4, got {path}")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise ValueError(
            f"writing {path} needs an ffmpeg binary on PATH (e.g. apt-get install ffmpeg), which is not found; "
            "write a .gif instead (Pillow, no extra install)"
        )


# --------------------------------------------------------------------------- drawing
@dataclass
class Overlay:
    """What a frame draws over the simulator's state."""

    path: np.ndarray | None = None  # predicted obstacle centres (n, 3) [m]
    ghost_q: np.ndarray | None = None  # planned configuration (Pinocchio)
    ghost_obstacle: np.ndarray | None = None  # predicted obstacle centre at that knot [m]
    readings: np.ndarray = field(default_factory=lambda: np.zeros(0))


def predicted_path(controller, observation, horizon: float, n: int = 30) -> np.ndarray:
    """Obstacle centres [m] (n, 3) the controller's obstacle model predicts over ``horizon`` [s]
    (ballistic flight where it has none)."""
    times = np.linspace(0.0, horizon, n)
    model = getattr(controller, "obstacle_model", None)
    if model is not None and hasattr(model, "predict"):
        return np.asarray(model.predict(observation, times), dtype=float)
    from wbc_avoid.launcher import ballistic

    return ballistic(observation.obstacle_position, observation.obstacle_velocity, times[:, None])[0]


def closest_approach(robot, pin_data, plan, knot_times: np.ndarray, controller, observation) -> tuple[int, np.ndarray] | None:
    """The plan's knot of closest approach at the observation's time: (knot, predicted obstacle
    centre [m]) where the predicted obstacle is nearest a planned CPS site, over the knots still
    ahead; None when no knot is ahead or the nearest is the first of them (the obstacle recedes).

    Args:
        plan: a Plan (``time`` [s] of its knot 0, states ``xs`` (T+1, nx), Pinocchio conventions).
        knot_times: [s] of the knots after the plan's start (T+1,).
    """
    import pinocchio as pin

    ahead = np.flatnonzero(plan.time + knot_times >= observation.time - 1e-9)
    if ahead.size == 0:
        return None
    times = plan.time + knot_times[ahead] - observation.time
    obstacle = predicted_path_at(controller, observation, times)
    frames = robot.cps_frame_ids
    best, best_k, best_p = np.inf, -1, None
    for k, p in zip(ahead, obstacle, strict=True):
        pin.framesForwardKinematics(robot.model, pin_data, plan.xs[k, : robot.nq])
        d = min(np.linalg.norm(pin_data.oMf[int(f)].translation - p) for f in frames)
        if d < best:
            best, best_k, best_p = d, int(k), p
    if best_k == int(ahead[0]):
        return None  # nearest now: the obstacle recedes (passed, or not coming), no approach ahead to show
    return best_k, best_p


def predicted_path_at(controller, observation, times: np.ndarray) -> np.ndarray:
    """Obstacle centres [m] (len(times), 3) predicted ``times`` [s] after the observation."""
    model = getattr(controller, "obstacle_model", None)
    if model is not None and hasattr(model, "predict"):
        return np.asarray(model.predict(observation, np.asarray(times, dtype=float)), dtype=float)
    from wbc_avoid.launcher import ballistic

    return ballistic(observation.obstacle_position, observation.obstacle_velocity, np.asarray(times, dtype=float)[:, None])[0]


SKY = ((0.62, 0.74, 0.86), (0.18, 0.22, 0.28))
"""Sky gradient (RGB, top and bottom) of the rendered scene: the scene has no skybox (black)."""


def render_model(robot):
    """The robot's MuJoCo scene recompiled with a gradient skybox (:data:`SKY`) for rendering; the
    same bodies, joints, geoms and sites in the same order (checked), so ``qpos`` and ids carry over.
    The simulation's own model where the scene file cannot be read back (a robot built in memory)."""
    import mujoco

    mj = robot.mj_model
    path = getattr(robot, "scene_path", None) or getattr(robot, "description_path", None)
    if path is None or not Path(path).is_file():
        return mj
    spec = mujoco.MjSpec.from_file(str(path))
    top, bottom = SKY
    spec.add_texture(
        name="render_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=list(top), rgb2=list(bottom), width=256, height=256,
    )  # fmt: skip
    model = spec.compile()
    same = all(getattr(model, n) == getattr(mj, n) for n in ("nq", "nv", "nbody", "njnt", "ngeom", "nsite"))
    return model if same else mj


class FrameRenderer:
    """MuJoCo's offscreen renderer of the scene at recorded ticks, with the overlays drawn in.

    Raises NoGLError (what to install) when no OpenGL context can be made.
    """

    GHOST_RGBA = (1.0, 0.25, 0.9, 0.3)
    """The plan's ghost robot: translucent magenta (the robot is grey, the skin green to red)."""
    GHOST_OBSTACLE_RGBA = (1.0, 0.25, 0.9, 0.45)
    """The predicted obstacle at the ghost's knot: the ghost's magenta (the obstacle itself is red)."""
    PATH_RGBA = (1.0, 0.85, 0.1, 0.9)
    OFF = ("mjRND_SHADOW", "mjRND_REFLECTION")
    """Scene flags turned off: shadows and the floor's reflection cost ~10x under software GL (llvmpipe)."""

    def __init__(self, robot, width: int, height: int, camera: CameraPose) -> None:
        import mujoco

        mj = render_model(robot)
        if width > mj.vis.global_.offwidth or height > mj.vis.global_.offheight:
            buffer = f"{mj.vis.global_.offwidth}x{mj.vis.global_.offheight}"
            raise ValueError(f"--size {width}x{height} exceeds the scene's offscreen buffer {buffer}")
        try:
            self.renderer = mujoco.Renderer(mj, height, width)
        except Exception as exc:  # the GL backends raise ImportError, RuntimeError or their own errors
            raise NoGLError(NO_GL_HELP.format(gl=os.environ.get("MUJOCO_GL", ""), error=exc)) from exc
        from wbc_avoid.sim import Scene

        self.robot, self.mj = robot, mj
        self.scene = Scene(robot)
        self.data = mujoco.MjData(mj)
        self.ghost = mujoco.MjData(mj)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = camera.lookat
        self.camera.distance = camera.distance
        self.camera.azimuth = camera.azimuth
        self.camera.elevation = camera.elevation
        self.option = mujoco.MjvOption()
        self.site_ids = np.array([robot.mj_site_id(s) for s in robot.cps_sites])

    def close(self) -> None:
        self.renderer.close()

    def pose(self, data, q: np.ndarray, obstacle: np.ndarray) -> None:
        """Put the robot at ``q`` (Pinocchio) and the obstacle's centre at ``obstacle`` [m] in ``data``; kinematics."""
        import mujoco

        data.qpos[:] = self.robot.q_to_mujoco(q, data.qpos)
        a = self.scene.obstacle_qpos
        data.qpos[a : a + 7] = np.r_[obstacle, 1.0, 0.0, 0.0, 0.0]
        mujoco.mj_kinematics(self.mj, data)
        mujoco.mj_camlight(self.mj, data)

    def site_distances(self) -> np.ndarray:
        """Distances [m] from the CPS sites to the obstacle's surface in the posed data."""
        from wbc_avoid.sensors.cps import cps_distances_mujoco

        return cps_distances_mujoco(self.robot, self.data, self.scene.obstacle_geom)

    def render(self, overlay: Overlay) -> np.ndarray:
        """RGB image (height, width, 3) of the posed data with ``overlay`` drawn in."""
        import mujoco

        r = self.renderer
        r.update_scene(self.data, self.camera, self.option)
        scn = r.scene
        for flag in self.OFF:
            scn.flags[getattr(mujoco.mjtRndFlag, flag)] = False
        if overlay.ghost_q is not None:
            self.pose(self.ghost, overlay.ghost_q, overlay.ghost_obstacle)
            first = scn.ngeom
            mujoco.mjv_addGeoms(self.mj, self.ghost, self.option, mujoco.MjvPerturb(), mujoco.mjtCatBit.mjCAT_DYNAMIC, scn)
            for g in scn.geoms[first : scn.ngeom]:
                is_obstacle = g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid == self.scene.obstacle_geom
                g.rgba[:] = self.GHOST_OBSTACLE_RGBA if is_obstacle else self.GHOST_RGBA
        if overlay.path is not None:
            for a, b in zip(overlay.path[:-1], overlay.path[1:], strict=True):
                if scn.ngeom >= scn.maxgeom:
                    break
                g = scn.geoms[scn.ngeom]
                rgba = np.array(self.PATH_RGBA, dtype=np.float32)
                mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(), rgba)
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.008, a, b)
                scn.ngeom += 1
        colours = reading_colours(overlay.readings)
        for sid, c, rgba in zip(self.site_ids, overlay.readings, colours, strict=True):
            if scn.ngeom >= scn.maxgeom:
                break
            size = np.full(3, 0.014 + 0.03 * c)  # radius [m]: 14 mm, up to 44 mm at a full reading
            pos, mat = self.data.site_xpos[sid], np.eye(3).ravel()
            mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, size, pos, mat, rgba.astype(np.float32))
            scn.ngeom += 1
        return r.render()


TextLines = Sequence[tuple[str, tuple[int, int, int]]]
"""Lines of text, each with its RGB colour."""


def check_gl(robot) -> None:
    """Raise NoGLError (with what to install) unless MuJoCo can render offscreen here (a 16x16 frame)."""
    FrameRenderer(robot, 16, 16, CameraPose((0.0, 0.0, 1.0), 3.0, 0.0, -10.0)).close()


def draw_text(image: np.ndarray, lines: TextLines, bottom: TextLines) -> np.ndarray:
    """The image with text lines (text, RGB colour) at the top left and ``bottom`` lines at the bottom left
    (Pillow), in the largest font up to 1/22 of the image height that fits the widest line in its width."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    texts = [t for t, _ in (*lines, *bottom)]
    size = max(9, img.height // 22)
    while True:  # the largest size up to height / 22 [px] at which the widest line fits the width
        try:
            font = ImageFont.load_default(size=size)
        except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
            font = ImageFont.load_default()
            break
        if size <= 8 or max(draw.textlength(t, font=font) for t in texts) <= img.width - 2 * max(2, size // 3):
            break
        size -= 1
    step = int(size * 1.25)
    pad = max(2, size // 3)
    rows = [(pad + i * step, t, c) for i, (t, c) in enumerate(lines)]
    rows += [(img.height - pad - (len(bottom) - i) * step, t, c) for i, (t, c) in enumerate(bottom)]
    for y, text, colour in rows:
        draw.text((pad + 1, y + 1), text, fill=(0, 0, 0), font=font)  # a shadow: legible on the floor and the sky
        draw.text((pad, y), text, fill=colour, font=font)
    return np.asarray(img)


# --------------------------------------------------------------------------- output
def gif_palette(frames: Sequence[np.ndarray], colours: int = 256, swatches: Sequence[Sequence[float]] = ()):
    """One palette (a Pillow "P" image) for every frame of a GIF: median cut over up to 12 of the
    frames side by side and a strip of ``swatches`` (RGB in [0, 1]: the overlays' colours, which
    cover too few pixels to win a palette entry by count; per-frame palettes turned the yellow path pink)."""
    from PIL import Image

    picked = list(frames)[:: max(1, len(frames) // 12)][:12]
    strip = np.repeat(np.asarray(swatches, dtype=float).reshape(-1, 1, 3) * 255, 8, axis=1).astype(np.uint8)
    strip = np.repeat(strip, 8, axis=0)  # 8x8 pixels per swatch
    mosaic = np.concatenate([f.reshape(-1, 1, 3) for f in picked] + [np.repeat(strip.reshape(-1, 1, 3), 200, axis=0)])
    return Image.fromarray(mosaic).quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)


def write_gif(frames: Sequence[np.ndarray], path: Path, frame_s: float, hold_s: float = 1.0) -> None:
    """An animated GIF, each frame shown ``frame_s`` [s] (GIF keeps 10 ms units), the last one ``hold_s``
    [s] longer; loops. One palette for all frames (:func:`gif_palette`) with the overlays' colours kept."""
    from PIL import Image

    swatches = [FrameRenderer.PATH_RGBA[:3], FrameRenderer.GHOST_RGBA[:3], *reading_colours(np.linspace(0, 1, 6))[:, :3]]
    swatches += [(1.0, 1.0, 1.0), (0.47, 1.0, 0.47), (1.0, 0.43, 0.43)]  # the text
    palette = gif_palette(frames, swatches=swatches)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    ms = max(20, int(round(100 * frame_s)) * 10)
    durations = [ms] * len(images)
    durations[-1] += int(round(1000 * hold_s))
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=True, disposal=1)


def write_mp4(frames: Sequence[np.ndarray], path: Path, fps: float) -> None:
    """An H.264 MP4 at ``fps`` playback frames per second through the ffmpeg binary (check_output found it)."""
    h, w = frames[0].shape[:2]
    cmd = [
        shutil.which("ffmpeg") or "ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
        "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        "-pix_fmt", "yuv420p", "-c:v", "libx264", str(path),
    ]  # fmt: skip
    proc = subprocess.run(cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames), capture_output=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"ffmpeg failed ({proc.returncode}): {proc.stderr.decode(errors='replace').strip()}")


def write_video(frames: Sequence[np.ndarray], path: Path, fps: float, speed: float = 1.0) -> Path:
    """Write the frames (taken ``1 / fps`` s of simulated time apart) played at ``speed`` x real time; GIF or MP4 by suffix."""
    path = Path(path)
    check_output(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        write_gif(frames, path, 1.0 / (fps * speed))
    else:
        write_mp4(frames, path, fps * speed)
    return path


def progress_bar(desc: str, total: float, unit: str, enabled: bool):
    """A tqdm progress bar on stderr over ``total``: simulated seconds (a float, shown to 0.01 s) or a
    count of frames (an int); ``enabled=False``: silent."""
    from tqdm import tqdm

    count = "{n:.2f}/{total:.2f}" if isinstance(total, float) else "{n_fmt}/{total_fmt}"
    fmt = "{desc}: {percentage:3.0f}%|{bar}| " + count + " {unit} [{elapsed}<{remaining}{postfix}]"
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr, dynamic_ncols=True, bar_format=fmt)


# --------------------------------------------------------------------------- one episode
@dataclass(frozen=True)
class Rendered:
    """A rendered episode: its record, the file written, the number of frames and the frame size [px]."""

    record: object
    path: Path
    frames: int
    size: tuple[int, int]


def render_episode(
    robot,
    controller,
    trajectory,
    episode,
    out: str | Path,
    sensing_range: float,
    label: str = "",
    fps: float = 30.0,
    size: tuple[int, int] = (640, 480),
    speed: float = 1.0,
    progress: bool = True,
) -> Rendered:
    """Simulate one episode with :func:`~wbc_avoid.sim.run_episode` and render it to ``out``.

    Args:
        controller: made for this rendering (its ``apply`` is wrapped in place, :class:`EpisodeRecorder`).
        trajectory: the obstacle's launch (None: parked).
        episode: an EpisodeConfig without perturbation (the drawing shows the observed state,
            which is the simulator's only without one).
        out: a .gif, or an .mp4 where ffmpeg is found.
        sensing_range: r_max [m] of the skin colours (the controller's range).
        label: the first text line (e.g. ``mpc cps 0.15 m, trajectory 0``).
        fps: frames per second of simulated time (frames at 0, 1/fps, ... up to the last tick; an
            episode that ends at a hit or fall gets one more frame at that time).
        size: (width, height) [px].
        speed: playback speed relative to simulated time (0.5: twice as slow).
    Raises:
        NoGLError where no OpenGL context can be made (before simulating); ValueError for a bad output.
    """
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.sim import run_episode

    out = Path(out)
    check_output(out)
    if getattr(episode, "perturbation", None) is not None:
        raise InvalidInputError("render_episode draws the observed state, which is the simulator's only without a perturbation")
    if not (fps > 0 and speed > 0 and sensing_range > 0):
        raise ValueError(f"fps, speed and sensing range must be positive, got {fps}, {speed}, {sensing_range}")
    width, height = size
    check_gl(robot)  # NoGLError now, not after a minute of simulation

    with progress_bar("simulating", episode.duration, "s sim", progress) as sim_bar:
        recorder = recorder_for(controller, lambda t: sim_bar.update(t - sim_bar.n))
        record = run_episode(robot, recorder, trajectory, episode)
        if record.hit or record.fell:
            sim_bar.set_postfix_str("ended at the " + ("hit" if record.hit else "fall"))
    ticks = recorder.ticks
    tick_times = np.array([float(t.observation.time) for t in ticks])
    times = frame_times(float(tick_times[-1]), fps)
    failed_at = [t for t in (record.hit_time, record.fell_time) if t is not None]
    if failed_at and min(failed_at) > times[-1] + 1e-9:
        # The episode ends at the hit or fall, up to 1/fps after the last frame: one more frame then,
        # showing the last tick (one 0.002 s step before it) with the event named.
        times = np.r_[times, min(failed_at)]
    chosen = [ticks[i] for i in tick_indices(tick_times, times)]

    points = _framing_points(robot, ticks, record)
    camera = framing_camera(points, _approach(trajectory), width / height, float(robot.mj_model.vis.global_.fovy))
    renderer = FrameRenderer(robot, width, height, camera)
    pin_data = robot.model.createData()
    horizon = float(getattr(controller, "horizon", 1.0))
    knot_times = getattr(controller, "knot_times", None)
    outcome = (f"outcome: {outcome_text(record)}", (120, 255, 120) if record.success else (255, 110, 110))
    frames = []
    try:
        with progress_bar("rendering", len(chosen), "frames", progress) as bar:
            for t, tick in zip(times, chosen, strict=True):
                obs = tick.observation
                renderer.pose(renderer.data, obs.q, obs.obstacle_position)
                overlay = Overlay(readings=cps_readings(renderer.site_distances(), sensing_range))
                if _in_flight(obs):
                    overlay.path = predicted_path(controller, obs, horizon)
                    if tick.plan is not None and knot_times is not None:
                        found = closest_approach(robot, pin_data, tick.plan, np.asarray(knot_times), controller, obs)
                        if found is not None:
                            overlay.ghost_q, overlay.ghost_obstacle = tick.plan.xs[found[0], : robot.nq], found[1]
                image = renderer.render(overlay)
                frames.append(draw_text(image, [(label, (255, 255, 255)), time_line(record, float(t))], [outcome]))
                bar.update(1)
    finally:
        renderer.close()
    write_video(frames, out, fps, speed)
    return Rendered(record, out, len(frames), (width, height))


def _in_flight(observation, speed: float = 0.5) -> bool:
    """Whether the obstacle moves faster than ``speed`` [m/s] (launched, not yet at rest)."""
    return float(np.linalg.norm(observation.obstacle_velocity)) > speed


def _approach(trajectory) -> np.ndarray:
    """The obstacle's launch velocity (3,) [m/s]; +x for a parked obstacle."""
    return np.array([1.0, 0.0, 0.0]) if trajectory is None else np.asarray(trajectory.velocity, dtype=float)


def _framing_points(robot, ticks: Sequence[Tick], record, after: float = 0.3, reach: float = 4.0, every: float = 0.1) -> np.ndarray:
    """Points [m] the camera keeps in view: the robot's geoms (each centre +- its bounding radius
    along the world axes) every ``every`` [s] of the episode and at its last tick, and the
    obstacle's centre (+- 0.15 m) while in flight up to ``after`` [s] past its closest approach to the
    pelvis (or the hit), within ``reach`` [m] of the robot's start."""
    import mujoco

    mj = robot.mj_model
    d = mujoco.MjData(mj)
    root = mj.body_rootid[robot.mj_root_body]
    geoms = np.flatnonzero(mj.body_rootid[mj.geom_bodyid] == root)
    radius = np.minimum(mj.geom_rbound[geoms], 0.4)[:, None]  # a plane's rbound is 0; no geom of a humanoid is wider
    times = np.array([float(t.observation.time) for t in ticks])
    sampled = sorted(set(tick_indices(times, np.arange(0.0, times[-1] + 1e-9, every)).tolist()) | {len(ticks) - 1})
    pts = []
    for i in sampled:
        d.qpos[:] = robot.q_to_mujoco(ticks[i].observation.q, d.qpos)
        mujoco.mj_kinematics(mj, d)
        centres = d.geom_xpos[geoms]
        pts += [centres + sign * radius * e for e in np.eye(3) for sign in (1.0, -1.0)]
    body = np.concatenate(pts)
    floor = body.copy()
    floor[:, 2] = 0.0  # the feet on the floor, whatever their origins
    start = ticks[0].observation.q[:3]
    flying = [t.observation for t in ticks if _in_flight(t.observation)]
    obstacle = np.zeros((0, 3))
    if flying:
        centres = np.array([o.obstacle_position for o in flying])
        obs_times = np.array([float(o.time) for o in flying])
        pelvis = np.array([o.q[:3] for o in flying])
        closest = float(obs_times[np.argmin(np.linalg.norm(centres - pelvis, axis=1))])
        if record.hit_time is not None:
            closest = min(closest, float(record.hit_time))
        keep = (obs_times <= closest + after) & (np.linalg.norm(centres - start, axis=1) <= reach)
        obstacle = centres[keep]
        obstacle = np.concatenate([obstacle + r * e for e in np.eye(3) for r in (0.15, -0.15)]) if obstacle.size else obstacle
    return np.concatenate([body, floor, obstacle])


# --------------------------------------------------------------------------- command line
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from wbc_avoid.evaluation import CONTROLLERS, episode_arguments

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    episode_arguments(p, sensing_range=0.15, trajectory=0, trajectories=HERE / "trajectories.json", duration=3.0)
    p.add_argument("--controller", choices=CONTROLLERS, default="mpc", help="mpc: AvoidMPC (default); hold: the PD loop at home")
    p.add_argument(
        "--out", type=Path, default=None, help="output .gif or .mp4 (default: episode_<controller>_<config>_<range>_<trajectory>.gif)"
    )
    p.add_argument("--fps", type=float, default=30.0, help="frames per second of simulated time (default 30)")
    p.add_argument("--size", type=parse_size, default=(640, 480), metavar="WxH", help="frame size in pixels (default 640x480)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed relative to simulated time (default 1: real time)")
    p.add_argument("--realtime", action="store_true", help="charge the planner its measured compute time (run_mpc.py --realtime)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path(f"episode_{args.controller}_{args.config}_{args.sensing_range:g}_{args.trajectory}.gif")
    for name in ("fps", "speed"):
        if not (np.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            p.error(f"--{name} must be positive, got {getattr(args, name)}")
    if args.controller == "hold" and args.mpc:
        p.error("--mpc options need --controller mpc")
    try:
        check_output(args.out)
    except ValueError as exc:
        p.error(str(exc))
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.evaluation import make_controller, parse_options
    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.robot import load_h12
    from wbc_avoid.sim import EpisodeConfig

    robot = load_h12()
    try:
        trajectories = load_trajectories(args.trajectories, robot)
        if not 0 <= args.trajectory < len(trajectories):
            sys.exit(f"--trajectory {args.trajectory}: {args.trajectories} holds {len(trajectories)} trajectories")
        controller = make_controller(robot, args.controller, args.config, args.sensing_range, parse_options(args.mpc))
        episode = EpisodeConfig(duration=args.duration, realtime=args.realtime)
    except InvalidInputError as exc:
        sys.exit(str(exc))
    label = episode_label(args.controller, args.config, args.sensing_range, args.trajectory)
    try:
        rendered = render_episode(
            robot, controller, trajectories[args.trajectory], episode, args.out, args.sensing_range,
            label=label, fps=args.fps, size=args.size, speed=args.speed, progress=not args.no_progress,
        )  # fmt: skip
    except NoGLError as exc:
        print(exc, file=sys.stderr)
        return NO_GL_EXIT
    kib = rendered.path.stat().st_size / 1024
    width, height = rendered.size
    print(f"{rendered.path}: {rendered.frames} frames {width}x{height}, {kib:.0f} KiB; {outcome_text(rendered.record)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
