"""Closed-loop evaluation against the MuJoCo ground truth (paper Sec. IV-A).

MuJoCo steps at 0.002 s with the position actuators (the PD loop); a
:class:`Controller` is asked for the 21 joint position targets at every step
(500 Hz). An episode lasts 3.0 s. It succeeds when the obstacle never touches
the robot (a MuJoCo contact between the obstacle and any robot geom) and the
robot stays upright to the end: no robot geom but the soles touches the floor
and the pelvis stays above ``EpisodeConfig.fall_height``.

Two timings of a :class:`Planner` (``EpisodeConfig.realtime``):

* synchronous (default): the world waits while a plan is solved; it acts from the step of the
  observation it was made from;
* real time: the simulator never waits. A plan made from the observation of step n takes effect
  at step n + ceil(c / timestep), c its measured compute time (or ``EpisodeConfig.latency``, a
  fixed charge); until then the previous plan acts. The next replan starts no earlier than the
  step where the last one took effect (an asynchronous planner thread, simulated in one process).
  A :class:`PreparingPlanner` first prepares the replan from the observation of the step it
  starts at (charged its measured time, nothing with a fixed latency); its plan is then made
  from the observation of the step at which the preparation ended or the time it prepared for,
  whichever is later, and charged as above.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from .errors import InvalidInputError, finite_number
from .launcher import Trajectory
from .observation import Observation
from .perturbation import Perturbation, episode_effects
from .robot import Robot

__all__ = ["Controller", "EpisodeConfig", "EpisodeRecord", "HoldHome", "Observation", "Planner", "PreparingPlanner", "Scene", "run_episode"]


class Controller(Protocol):
    """A joint-target policy: ``reset`` once per episode, then ``act`` every control tick."""

    def reset(self, observation: Observation) -> None: ...

    def act(self, observation: Observation) -> np.ndarray: ...


@runtime_checkable
class Planner(Protocol):
    """A controller whose planning can be charged its time: ``plan`` solves from an observation
    (None when it failed), ``apply`` switches :meth:`control` to a plan, ``replan_due`` tells the
    schedule; ``act`` is the synchronous composition of the three."""

    def reset(self, observation: Observation) -> None: ...

    def act(self, observation: Observation) -> np.ndarray: ...

    def replan_due(self, time: float) -> bool: ...

    def plan(self, observation: Observation) -> object | None: ...

    def apply(self, plan: object) -> None: ...

    def control(self, observation: Observation) -> np.ndarray: ...


@runtime_checkable
class PreparingPlanner(Planner, Protocol):
    """A :class:`Planner` that can do part of a replan before its observation: ``prepare`` from
    the latest observation, with ``lead`` [s] the time until the observation it should prepare
    for (None: its own estimate), returns the time [s] from which ``plan`` wants its observation,
    or None where it prepared nothing (``plan`` then does the whole replan)."""

    def prepare(self, observation: Observation, lead: float | None = None) -> float | None: ...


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
    """Episode parameters.

    Attributes:
        duration: simulated time [s].
        fall_height: the robot has fallen when its pelvis is below this height [m].
        clearance_range: distance queries between the obstacle and robot geoms stop here [m].
        stop_on_failure: end the episode at the first hit or fall.
        record_targets: keep the targets of every step in the record.
        realtime: charge a :class:`Planner` its planning time (module docstring); other
            controllers run as in the synchronous mode.
        latency: with ``realtime``, a fixed planning time [s] charged instead of the measured
            one (deterministic: for tests and for comparing machines); None: measured.
        perturbation: a :class:`~wbc_avoid.perturbation.Perturbation` of the episode (skin model,
            observed obstacle state, simulator model or a push; drawn from its seed and the
            trajectory index), part of the episode's identity; None (default): none.
    """

    duration: float = 3.0
    fall_height: float = 0.6
    clearance_range: float = 2.0
    stop_on_failure: bool = True
    record_targets: bool = True
    realtime: bool = False
    latency: float | None = None
    perturbation: Perturbation | None = None

    def __post_init__(self) -> None:
        for name in ("duration", "fall_height", "clearance_range"):
            if not finite_number(getattr(self, name)):
                raise InvalidInputError(f"EpisodeConfig.{name} must be a finite number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, float(getattr(self, name)))  # numpy or exact numbers, stored as floats
        if not self.duration > 0:
            raise InvalidInputError(f"EpisodeConfig.duration must be positive, got {self.duration!r}")
        if not self.clearance_range > 0:
            raise InvalidInputError(f"EpisodeConfig.clearance_range must be positive, got {self.clearance_range!r}")
        for name in ("stop_on_failure", "record_targets", "realtime"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(f"EpisodeConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if self.latency is not None:
            if not self.realtime:
                raise InvalidInputError(f"EpisodeConfig.latency={self.latency!r} needs realtime=True")
            if not (finite_number(self.latency) and self.latency >= 0):
                raise InvalidInputError(f"EpisodeConfig.latency must be a finite time >= 0 in s or None, got {self.latency!r}")
            object.__setattr__(self, "latency", float(self.latency))
        if self.perturbation is not None and not isinstance(self.perturbation, Perturbation):
            raise InvalidInputError(f"EpisodeConfig.perturbation must be a Perturbation or None, got {self.perturbation!r}")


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
    plan_delays: list[int] = field(default_factory=list)
    """Real time only: simulator steps from each plan's observation to the step it took effect
    (plans superseded or failed included as their charge)."""
    final_q: np.ndarray | None = field(default=None, repr=False)
    """The robot's configuration (Pinocchio order) at the episode's end."""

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
    """Simulate one episode from the home keyframe; ``trajectory=None`` keeps the obstacle parked.

    With ``config.perturbation`` the episode's draws (:func:`~wbc_avoid.perturbation.episode_effects`)
    come from its seed and the trajectory's index: the simulator runs a perturbed copy of the MuJoCo
    model, pushes the pelvis, or hands the controller a delayed or noisy obstacle state; a controller
    with ``set_skin_faults`` gets the episode's skin faults (None without a skin perturbation)
    before :meth:`reset`, and a skin perturbation is refused for one without it. Under skin noise
    it gets a new draw before every plan: at the ticks where ``controller.replan_due(time)`` is
    True (every tick for a controller without ``replan_due``).
    """
    config = config or EpisodeConfig()
    effects = episode_effects(config.perturbation, robot, -1 if trajectory is None else trajectory.index)
    if hasattr(controller, "set_skin_faults"):
        controller.set_skin_faults(effects.skin_faults)
    elif effects.skin_faults is not None:
        raise InvalidInputError(
            f"EpisodeConfig.perturbation {config.perturbation.name} acts on the skin model, which "
            f"{type(controller).__name__} has not (no set_skin_faults)"
        )
    mj = effects.model
    scene = Scene(robot)
    channel, push, noise = effects.channel, effects.push, effects.skin_noise
    has_schedule = hasattr(controller, "replan_due")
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
    controller.reset(_observe(robot, scene, d) if channel is None else channel(_observe(robot, scene, d), 0))
    realtime = config.realtime and isinstance(controller, Planner)
    preparing = realtime and isinstance(controller, PreparingPlanner)
    timestep = float(mj.opt.timestep)
    pending = None  # (plan, step at which it takes effect)
    ready = None  # the step from which the replan in progress takes its observation
    delays: list[int] = []
    step = 0
    for step in range(n_steps):
        if not launched and d.time >= trajectory.launch_time:
            _launch(d, scene, trajectory)
            launched = True
        observation = _observe(robot, scene, d)
        if channel is not None:
            observation = channel(observation, step)
        if realtime:
            if pending is not None and step >= pending[1]:
                if pending[0] is not None:  # a failed plan kept the planner busy, and the old plan acting
                    controller.apply(pending[0])
                pending = None
            if pending is None and ready is None and controller.replan_due(observation.time):
                if noise is not None:
                    controller.set_skin_faults(noise())
                ready = step
                if preparing:
                    t0 = time.perf_counter()
                    observe_at = controller.prepare(observation, None if config.latency is None else 0.0)
                    if observe_at is not None:
                        charge = time.perf_counter() - t0 if config.latency is None else 0.0
                        wait = max(charge, observe_at - observation.time)
                        ready = step + math.ceil(wait / timestep - 1e-9)
            if ready is not None and step >= ready:
                ready = None
                t0 = time.perf_counter()
                plan = controller.plan(observation)
                charge = time.perf_counter() - t0 if config.latency is None else config.latency
                delay = math.ceil(charge / timestep - 1e-9)  # steps; 0 for a zero charge
                delays.append(delay)
                if delay > 0:
                    pending = (plan, step + delay)
                elif plan is not None:
                    controller.apply(plan)
            u = np.asarray(controller.control(observation), dtype=float)
        else:
            if noise is not None and (not has_schedule or controller.replan_due(observation.time)):
                controller.set_skin_faults(noise())
            u = np.asarray(controller.act(observation), dtype=float)
        if u.shape != (robot.nu,) or not np.all(np.isfinite(u)):
            raise InvalidInputError(
                f"controller returned invalid targets at t={d.time:.3f} s: shape {u.shape}, all finite: {np.isfinite(u).all()}"
            )
        d.ctrl[robot.mj_actuators] = u
        if targets is not None:
            targets[step] = u
        if push is not None:
            push.apply(d, step)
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
        plan_delays=delays,
        final_q=robot.q_from_mujoco(d.qpos),
    )


def _launch(d: mujoco.MjData, scene: Scene, trajectory: Trajectory) -> None:
    a, b = scene.obstacle_qpos, scene.obstacle_dof
    d.qpos[a : a + 7] = np.r_[trajectory.position, 1.0, 0.0, 0.0, 0.0]
    d.qvel[b : b + 6] = np.r_[trajectory.velocity, 0.0, 0.0, 0.0]
