"""Closed-loop evaluation against the MuJoCo ground truth (paper Sec. IV-A).

MuJoCo steps at 0.002 s with the position actuators (the PD loop); a
:class:`Controller` is asked for the 21 joint position targets at every step
(500 Hz). An episode lasts 3.0 s. It succeeds when the obstacle never touches
the robot (a MuJoCo contact between the obstacle and any robot geom) and the
robot stays upright to the end: no robot geom but the soles touches the floor
and the pelvis stays above ``EpisodeConfig.fall_height``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import numpy as np

from .errors import InvalidInputError
from .launcher import Trajectory
from .robot import Robot

__all__ = ["Controller", "EpisodeConfig", "EpisodeRecord", "HoldHome", "Observation", "Scene", "run_episode"]


@dataclass
class Observation:
    """What a controller sees at one control tick (Pinocchio conventions for q, v)."""

    time: float
    q: np.ndarray
    v: np.ndarray
    obstacle_position: np.ndarray
    obstacle_velocity: np.ndarray


class Controller(Protocol):
    """A joint-target policy: ``reset`` once per episode, then ``act`` every control tick."""

    def reset(self, observation: Observation) -> None: ...

    def act(self, observation: Observation) -> np.ndarray: ...


class HoldHome:
    """The PD loop alone: targets held at the home posture."""

    def __init__(self, robot: Robot) -> None:
        self.targets = np.array(robot.u_home)

    def reset(self, observation: Observation) -> None:
        pass

    def act(self, observation: Observation) -> np.ndarray:
        return self.targets


@dataclass(frozen=True)
class EpisodeConfig:
    """Episode parameters: duration [s], fall height of the pelvis [m], clearance query range [m]."""

    duration: float = 3.0
    fall_height: float = 0.6
    clearance_range: float = 2.0
    stop_on_failure: bool = True
    record_targets: bool = True

    def __post_init__(self) -> None:
        if not self.duration > 0:
            raise InvalidInputError(f"episode duration must be positive, got {self.duration}")


@dataclass
class EpisodeRecord:
    """Outcome of one episode; ``targets`` holds the 21 position targets of every 0.002 s step.

    A hit names the robot body (``hit_link``) and the collision shape (``hit_geom``, e.g. the
    torso link's ``head_sphere``, which carries no skin) of the first obstacle contact.
    """

    trajectory: int
    success: bool
    hit: bool
    hit_time: float | None
    hit_link: str | None
    fell: bool
    fell_time: float | None
    min_clearance: float
    survival_time: float
    steps: int
    wall_time: float
    controller_stats: dict = field(default_factory=dict)
    targets: np.ndarray | None = field(default=None, repr=False)
    hit_geom: str | None = None

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.steps * 0.002 / self.wall_time if self.wall_time > 0 else float("inf")


class Scene:
    """Indices of the scene's obstacle (body, geom, qpos and dof addresses), floor and robot geoms
    (every collision shape of the robot's bodies; the soles among them)."""

    def __init__(self, robot: Robot) -> None:
        mj = robot.mj_model
        self.obstacle_body = mj.body("obstacle").id
        self.obstacle_geom = mj.geom("obstacle").id
        self.obstacle_qpos = int(mj.jnt_qposadr[mj.body_jntadr[self.obstacle_body]])
        self.obstacle_dof = int(mj.jnt_dofadr[mj.body_jntadr[self.obstacle_body]])
        self.floor = mj.geom("floor").id
        robot_bodies = {b for b in range(mj.nbody) if _descends(mj, b, robot.mj_root_body)}
        self.robot_geoms = np.array([g for g in range(mj.ngeom) if mj.geom_bodyid[g] in robot_bodies])
        self.is_robot_geom = np.zeros(mj.ngeom, dtype=bool)
        self.is_robot_geom[self.robot_geoms] = True
        self.sole_geoms = {mj.geom(f"{side}_foot_sole").id for side in ("left", "right")}


def _descends(mj: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(mj.body_parentid[body])
    return False


def _observe(robot: Robot, scene: Scene, d: mujoco.MjData) -> Observation:
    a, b = scene.obstacle_qpos, scene.obstacle_dof
    return Observation(
        time=float(d.time),
        q=robot.q_from_mujoco(d.qpos),
        v=robot.v_from_mujoco(d.qpos, d.qvel),
        obstacle_position=d.qpos[a : a + 3].copy(),
        obstacle_velocity=d.qvel[b : b + 3].copy(),
    )


def run_episode(
    robot: Robot,
    controller: Controller,
    trajectory: Trajectory | None,
    config: EpisodeConfig | None = None,
) -> EpisodeRecord:
    """Simulate one episode from the home keyframe; ``trajectory=None`` keeps the obstacle parked."""
    config = config or EpisodeConfig()
    mj = robot.mj_model
    scene = Scene(robot)
    d = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, d, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, "home"))
    d.ctrl[robot.mj_actuators] = robot.u_home
    launched = trajectory is None
    if trajectory is not None and trajectory.launch_time <= 0.0:
        _launch(d, scene, trajectory)
        launched = True
    mujoco.mj_forward(mj, d)

    n_steps = int(round(config.duration / mj.opt.timestep))
    targets = np.zeros((n_steps, robot.nu)) if config.record_targets else None
    hit_time = hit_link = hit_geom = fell_time = None
    min_clearance = np.inf
    fromto = np.zeros(6)
    adr = robot.mj_root_qpos
    start = time.perf_counter()
    controller.reset(_observe(robot, scene, d))
    step = 0
    for step in range(n_steps):
        if not launched and d.time >= trajectory.launch_time:
            _launch(d, scene, trajectory)
            launched = True
        u = np.asarray(controller.act(_observe(robot, scene, d)), dtype=float)
        if u.shape != (robot.nu,) or not np.all(np.isfinite(u)):
            raise InvalidInputError(
                f"controller returned invalid targets at t={d.time:.3f} s: shape {u.shape}, all finite: {np.isfinite(u).all()}"
            )
        d.ctrl[robot.mj_actuators] = u
        if targets is not None:
            targets[step] = u
        mujoco.mj_step(mj, d)

        if trajectory is not None and launched:
            for g in scene.robot_geoms:
                dist = mujoco.mj_geomDistance(mj, d, int(g), scene.obstacle_geom, config.clearance_range, fromto)
                min_clearance = min(min_clearance, dist)
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if hit_time is None and scene.obstacle_geom in (g1, g2):
                other = g2 if g1 == scene.obstacle_geom else g1
                if scene.is_robot_geom[other]:
                    hit_time, hit_link = float(d.time), mj.body(int(mj.geom_bodyid[other])).name
                    hit_geom = mj.geom(other).name
            if fell_time is None and scene.floor in (g1, g2):
                other = g2 if g1 == scene.floor else g1
                if scene.is_robot_geom[other] and other not in scene.sole_geoms:
                    fell_time = float(d.time)
        if fell_time is None and d.qpos[adr + 2] < config.fall_height:
            fell_time = float(d.time)
        if config.stop_on_failure and (hit_time is not None or fell_time is not None):
            break
    wall = time.perf_counter() - start
    steps = step + 1
    failures = [t for t in (hit_time, fell_time) if t is not None]
    stats = dict(controller.stats()) if hasattr(controller, "stats") else {}
    return EpisodeRecord(
        trajectory=-1 if trajectory is None else trajectory.index,
        success=not failures,
        hit=hit_time is not None,
        hit_time=hit_time,
        hit_link=hit_link,
        hit_geom=hit_geom,
        fell=fell_time is not None,
        fell_time=fell_time,
        min_clearance=float(min_clearance),
        survival_time=min(failures) if failures else float(d.time),
        steps=steps,
        wall_time=wall,
        controller_stats=stats,
        targets=None if targets is None else targets[:steps],
    )


def _launch(d: mujoco.MjData, scene: Scene, trajectory: Trajectory) -> None:
    a, b = scene.obstacle_qpos, scene.obstacle_dof
    d.qpos[a : a + 7] = np.r_[trajectory.position, 1.0, 0.0, 0.0, 0.0]
    d.qvel[b : b + 6] = np.r_[trajectory.velocity, 0.0, 0.0, 0.0]
