"""AvoidMPC: the paper's standing + avoidance MPC, solved in receding horizon.

Every knot of the horizon is an :class:`~wbc_avoid.dynamics.IntegratedActionModel`
(two 6D foot contacts, the PD position loop of the simulator treated
implicitly, semi-implicit Euler over ``dt``) with the standing terms of Table V
and the avoidance terms of the configured sensor set. The controls are the 21
joint position targets of the PD actuators.

A contact schedule (:meth:`AvoidMPC.set_steps`, :mod:`wbc_avoid.gait`) puts the knots whose time
falls in a step's swing on the other sole (6D contact, single-support standing terms, the swing
term of the lifted sole) and the first knot after its touchdown on both soles with the swing term
at the target; each replan gives every knot the phase of its time
(:meth:`~wbc_avoid.solvers.ShootingProblem.set_model`). ``dodge_steps`` adds one-step schedules
to the starts of the replan at which an obstacle first comes within reach.

Between replans (``replan_rate``, default 50 Hz) the controller applies the
last plan's feed-forward plus (optionally, ``feedback_gain``) feedback,
``u = u_ff[k] + g K[k] (x ⊖ x_plan[k])`` with k the knot at the elapsed time. Replans warm-start from the previous
solution shifted by the elapsed knots. The obstacle reaches the costs only
through an :class:`ObstacleModel` (default: ballistic prediction from the
observed position and velocity, as the reference planner simulates the obstacle
body) and through the configured sensors and range.

The controller never emits NaN or Inf: on a solver failure it keeps the last
good plan, or holds ``home`` if there is none, and counts the failure in
:meth:`AvoidMPC.stats`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .config import MPCConfig, preset
from .costs import OBSTACLE, CostConfigError
from .costs.avoidance import SENSOR_SETS, AvoidanceConfig, set_skin_faults
from .costs.standing import capture_point_residual
from .costs.swing import SWING_TARGET
from .dynamics import IntegratedActionModel
from .errors import InvalidInputError, SolverError, finite_number
from .gait import STEP_MODES, TIME_TOLERANCE, ContactSchedule, Step, StepMode, other_sole, swing_reference
from .observation import BallisticObstacle, Observation, ObstacleModel
from .perturbation import SkinFaults
from .robot import Robot
from .sensors.clearance import ClearanceModel
from .solvers import ShootingProblem, Solution, SolverBoxFDDP, SolverFDDP
from .task import knot_model, running_weight_scale

__all__ = ["AvoidMPC", "BallisticObstacle", "MPCStats", "ObstacleModel", "Plan"]


@dataclass(frozen=True)
class Plan:
    """One solved horizon, as :meth:`AvoidMPC.control` applies it.

    Attributes:
        time: time [s] of the observation the plan was made from (the start of its knot 0).
        xs: planned states (T+1, nx), Pinocchio conventions.
        us: position targets (T, nu) [rad], each held over its knot.
        K: Riccati feedback gains (T, nu, ndx) [rad per unit of state tangent].
        u_lb, u_ub: bounds (T, nu) [rad] the targets were solved within.
    """

    time: float
    xs: np.ndarray
    us: np.ndarray
    K: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray


@dataclass
class MPCStats:
    """Counters of one episode: replans, solver iterations, failures, time spent solving [s],
    and the wall time of every replan [s] (``plan_times``: warm start, solve and bookkeeping; with
    ``MPCConfig.replan.prepare`` in a real-time loop, the feedback phase only). ``prepare_time``:
    the standing plan :meth:`AvoidMPC.reset` solves; ``preparation_times``: the wall time [s] of
    every :meth:`AvoidMPC.prepare`, and ``lags`` how much later [s] than the time it prepared for
    each prepared replan's observation came. ``dodge_starts``: how often each start of the replan
    with dodge seeds was kept; ``dodge_clearances``: with ``dodge_score="clearance"``, every start's
    predicted clearance [m], in start order; ``recovery_starts``: how often each start of a
    recovery replan (``recovery_step``) was kept."""

    replans: int = 0
    iterations: int = 0
    failures: int = 0
    saturated: int = 0
    solve_time: float = 0.0
    max_solve_time: float = 0.0
    last_error: str = ""
    costs: list[float] = field(default_factory=list)
    dodge_starts: dict[str, int] = field(default_factory=dict)
    dodge_clearances: list[float] = field(default_factory=list)
    recovery_starts: dict[str, int] = field(default_factory=dict)
    plan_times: list[float] = field(default_factory=list)
    prepare_time: float = 0.0
    preparation_times: list[float] = field(default_factory=list)
    lags: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "replans": self.replans,
            "iterations": self.iterations,
            "failures": self.failures,
            "saturated": self.saturated,
            "solve_time": round(self.solve_time, 6),
            "max_solve_time": round(self.max_solve_time, 6),
            "mean_iterations": round(self.iterations / self.replans, 3) if self.replans else 0.0,
            "last_error": self.last_error,
            "dodge_starts": dict(self.dodge_starts),
            "dodge_clearances_m": [round(c, 5) for c in self.dodge_clearances],
            "recovery_starts": dict(self.recovery_starts),
            "prepare_time": round(self.prepare_time, 6),
            "replan_ms": [round(1e3 * t, 2) for t in self.plan_times],
            "preparation_ms": [round(1e3 * t, 2) for t in self.preparation_times],
            "lag_ms": [round(1e3 * t, 2) for t in self.lags],
        }


@dataclass(frozen=True)
class _Prepared:
    """A replan's preparation (:meth:`AvoidMPC.prepare`): the observation time [s] it prepared
    for, the lookahead [s] from there to the plan's start, whether the obstacle came within
    reach at it, the solver iterations to run, and the solver's error if the preparation failed."""

    observe_at: float
    ahead: float
    fresh: bool
    iterations: int  # of the feedback phase
    error: SolverError | None = None


DODGE_SEEDS: dict[str, dict[str, float]] = {
    # knees bent, hips and ankles flexed by half as much: the pelvis drops about 0.1 m with the torso upright
    "crouch": {
        "left_hip_pitch_joint": -0.4, "right_hip_pitch_joint": -0.4,
        "left_knee_joint": 0.8, "right_knee_joint": 0.8,
        "left_ankle_pitch_joint": -0.4, "right_ankle_pitch_joint": -0.4,
    },
    # the torso turned 0.6 rad about the vertical (left: counter-clockwise seen from above)
    "twist_left": {"torso_joint": 0.6},
    "twist_right": {"torso_joint": -0.6},
    # ankle rolls and opposite hip rolls of 0.2 rad: with the soles flat the pelvis moves about 16 cm
    # sideways (left: +y) and 1.5 cm down, the torso upright (a parallelogram of the legs)
    "sway_left": {
        "left_ankle_roll_joint": 0.2, "right_ankle_roll_joint": 0.2, "left_hip_roll_joint": -0.2, "right_hip_roll_joint": -0.2,
    },
    "sway_right": {
        "left_ankle_roll_joint": -0.2, "right_ankle_roll_joint": -0.2, "left_hip_roll_joint": 0.2, "right_hip_roll_joint": 0.2,
    },
}  # fmt: skip
"""Named dodge seeds for ``AvoidMPC(dodge_seeds=...)``: offsets [rad] of joint position targets
from ``home``, by joint name (joints not named keep their home target)."""


def _finite(solution: Solution) -> Solution:
    """``solution``, or SolverError where its targets or gains are not finite."""
    if not (np.all(np.isfinite(solution.us)) and np.all(np.isfinite(solution.K))):
        raise SolverError("non-finite plan")
    return solution


def skin_reach(robot: Robot) -> float:
    """Upper bound [m] of the distance from the floating base origin to any skin site, in any configuration.

    Sum of the lengths of the joint placements along each site's chain plus the site's offset:
    the triangle inequality bounds every reachable position.
    """
    model = robot.model
    frames = list(robot.cps_frame_ids) + list(robot.tof_frame_ids)
    best = 0.0
    for f in frames:
        frame = model.frames[int(f)]
        length = float(np.linalg.norm(frame.placement.translation))
        j = frame.parentJoint
        while j > 1:  # joint 1 is the free flyer: its placement is the base origin
            length += float(np.linalg.norm(model.jointPlacements[j].translation))
            j = int(model.parents[j])
        best = max(best, length)
    return best


class AvoidMPC:
    """Receding-horizon whole-body MPC for obstacle avoidance.

    Args:
        robot: the robot (:func:`wbc_avoid.load_h12`).
        sensors: "cps", "tof", "cps+tof" or "cps_unnormalized".
        sensing_range: r_max [m] of the avoidance costs.
        config: the settings (:class:`~wbc_avoid.config.MPCConfig`: knot grid, solver, replans,
            costs). None: the sensor set's preset (:func:`~wbc_avoid.config.preset`).
        obstacle_model: predictor of the obstacle (default ballistic).
        **options: flat settings by field name, set on top of ``config``
            (:meth:`~wbc_avoid.config.MPCConfig.with_options`), e.g. ``max_iter=1, n_knots=24``;
            every field and its units: :mod:`wbc_avoid.config`. An unknown name raises
            InvalidInputError.

    Attributes:
        config: the :class:`~wbc_avoid.config.MPCConfig` the controller was built with.
        T, knot_dts, knot_times: the number of knots, their durations [s] and their start times
            [s] (T + 1, the horizon's end last).
    """

    def __init__(
        self,
        robot: Robot,
        sensors: str = "cps",
        sensing_range: float = 0.25,
        config: MPCConfig | None = None,
        obstacle_model: ObstacleModel | None = None,
        **options,
    ) -> None:
        if sensors not in SENSOR_SETS:
            raise InvalidInputError(f"unknown sensor set {sensors!r}; choose from {SENSOR_SETS}")
        if not (finite_number(sensing_range) and sensing_range > 0):
            raise InvalidInputError(f"sensing_range must be a positive finite number, got {sensing_range!r}")
        sensing_range = float(sensing_range)
        if config is None:
            config = preset(sensors)
        elif not isinstance(config, MPCConfig):
            raise InvalidInputError(f"AvoidMPC: config must be an MPCConfig or None, got {type(config).__name__}")
        self.config = config = config.with_options(**options)
        grid, solver, replan, costs = config.transcription, config.solver, config.replan, config.costs
        self.robot = robot
        self.sensors, self.sensing_range = sensors, float(sensing_range)
        self.dt, self.horizon, self.pd_theta = grid.dt, grid.horizon, grid.pd_theta
        self.knot_dts = grid.knot_dts
        self.T = len(self.knot_dts)
        self.max_iter, self.warmup_iter, self.dodge_iter = solver.max_iter, solver.warmup_iter, solver.dodge_iter
        self.standing_iter = self.max_iter if solver.standing_iter is None else solver.standing_iter
        self.standing_tol, self.time_budget = solver.standing_tol, solver.time_budget
        self.adaptive_line_search, self.bounded, self.effort_bounds = solver.adaptive_line_search, solver.bounded, solver.effort_bounds
        self.replan_period = 1.0 / replan.replan_rate
        self.feedback_gain, self.targets, self.lookahead = replan.feedback_gain, replan.targets, replan.lookahead
        self.warm_start = replan.warm_start or ("shift" if grid.uniform else "interpolate")
        self.standing_after = replan.standing_after
        self.avoidance_margin = costs.avoidance_margin
        self.standing_weights = costs.standing_weights
        self._last_stop = np.inf
        if obstacle_model is not None and not callable(getattr(obstacle_model, "predict", None)):
            raise InvalidInputError(f"obstacle_model must be an ObstacleModel (with predict(observation, times)), got {obstacle_model!r}")
        self.obstacle_model = obstacle_model or BallisticObstacle()
        self.avoidance_config = AvoidanceConfig(
            sensors=sensors,
            sensing_range=sensing_range,
            weights=costs.weights,
            smooth=costs.smooth,
            tof_inside=costs.tof_inside,
            cps_inside=costs.cps_inside,
            faults=costs.skin_faults,
        )

        starts = np.r_[0.0, np.cumsum(self.knot_dts)]
        knots = [self._knot(terminal=False, dt=h, start=t) for h, t in zip(self.knot_dts, starts, strict=False)]
        knots.append(self._knot(terminal=True, dt=self.knot_dts[-1], start=starts[-1]))
        self.running = [model for model, _ in knots[:-1]]
        self.terminal = knots[-1][0]
        self.avoidance = [terms for _, terms in knots]  # per knot, for the obstacle prediction
        x0 = np.r_[robot.q_home, np.zeros(robot.nv)]
        self.problem = ShootingProblem(x0, self.running, self.terminal)
        self.solver = (SolverBoxFDDP if self.bounded else SolverFDDP)(self.problem, reg_init=solver.reg_init, reg_vxx=solver.reg_vxx)
        self.state = self.terminal.state
        self.knot_times = np.r_[0.0, np.cumsum(self.knot_dts)]
        self._avoid_names = [[t.name for t in terms] for terms in self.avoidance]
        known = set(self.terminal.costs.terms).union(*(m.costs.terms for m in self.running))
        unknown = sorted(set(costs.weight_overrides) - known)
        if unknown:
            raise InvalidInputError(f"weight_overrides: unknown cost terms {unknown}; terms: {sorted(known)}")
        avoid_names = set().union(*self._avoid_names)
        unknown = sorted(set(self.standing_weights) - (known - avoid_names))
        if unknown:
            raise InvalidInputError(f"standing_weights: {unknown} are not standing-time cost terms; terms: {sorted(known - avoid_names)}")
        # the knots in use, per knot: the cost sum, its avoidance term names and weight modes
        self._costs = [m.costs for m in self.running] + [self.terminal.costs]
        self._weight_modes = [self._modes(k, c) for k, c in enumerate(self._costs)]
        # per knot, every contact phase built for it: (stance, swing) -> (model, avoidance terms, weight modes)
        self._phases: list[dict[tuple, tuple]] = [
            {(None, None): (m, terms, modes)}
            for m, terms, modes in zip([*self.running, self.terminal], self.avoidance, self._weight_modes, strict=True)
        ]
        self.schedule = self._requested = ContactSchedule()  # the one followed, and the one set_steps gave
        self._liftoff_at: dict[int, np.ndarray] = {}  # step index -> its sole's position [m] at liftoff
        self._faults: SkinFaults | None = None
        self._standing_mode = False
        self._reach = skin_reach(robot) + self.sensing_range + self.config_radius
        self.u_home = np.array(robot.u_home)
        act = self.running[0].actuation
        self._kp, self._kd, self._effort = np.array(act.kp), np.array(act.kd), np.array(robot.effort_limit)
        self._joint_lb = np.array(self.problem.u_lb[0])
        self._joint_ub = np.array(self.problem.u_ub[0])
        self.dodge_seeds = self._dodge_offsets(solver.dodge_seeds)
        self.dodge_steps = self._step_modes(solver.dodge_steps)
        seeds = [m.seed for m in self.dodge_steps.values() if m.seed is not None and m.seed not in self.dodge_seeds]
        self._step_seeds = self._dodge_offsets(tuple(dict.fromkeys(seeds)))
        self._step_seeds.update(self.dodge_seeds)
        # dodge_score="clearance": the coal model of every collision shape, its data and a Pinocchio data
        self._capture = None  # recovery_step: the capture-point residual at recovery_margin, and its data
        if solver.recovery_step:
            try:
                residual = capture_point_residual(robot, 2 * robot.nv, robot.nu, margin=solver.recovery_margin)
            except CostConfigError as exc:
                raise InvalidInputError(f"MPCConfig.solver.recovery_margin = {solver.recovery_margin!r}: {exc}") from None
            self._capture = (residual, residual.create_data())
        self._clearance = None
        if solver.dodge_score == "clearance":
            model = ClearanceModel(robot, obstacle_radius=self.config_radius)
            self._clearance = (model, model.create_data(), robot.model.createData())
        self._sole_data = robot.model.createData()
        self._standing_knots = True  # every knot in the phase it was built in (both soles)
        self._avoid_was_on = False
        self._ready = False  # reset() starts an episode
        self.stats_ = MPCStats()
        self._plan: Plan | None = None  # the last solved plan (warm starts)
        self._applied: Plan | None = None  # the plan control() follows
        self._previous: Plan | None = None  # the plan it replaced (targets="smooth" blends from it)
        self._applied_at: float | None = None  # the first tick [s] the applied plan acted at
        self._knot_mids = self.knot_times[:-1] + 0.5 * self.knot_dts
        self._alphas = self.solver.alphas  # the full line-search schedule
        self._last_step = 0.0
        self._next_replan = 0.0
        self._prepared: _Prepared | None = None  # the preparation the next plan() goes on from
        self._first_lead = 0.0  # [s] the first preparation's estimate of its time (reset)
        self._predictor = None
        if self.lookahead is not None or replan.prepare == "iterations":  # the step model of the state prediction: no costs
            self._predictor = {}  # stance sole (None: both) -> (step model, data), built when first needed
            self._predictor_at(None)

    # ------------------------------------------------------------------ building
    config_radius = 0.15
    """Obstacle radius [m] the avoidance terms assume (the paper's 30 cm sphere)."""
    PREDICT_DT = 0.004
    """Step [s] of the state prediction over ``lookahead`` (two of the simulator's 2 ms steps)."""

    def _dodge_offsets(self, seeds: tuple[str | Mapping[str, float], ...]) -> dict[str, np.ndarray]:
        """Seed name -> offset (nu,) of the targets from home (``MPCConfig.solver.dodge_seeds``, each
        a name of :data:`DODGE_SEEDS` or a mapping joint -> offset [rad]), checked against the joint ranges."""
        names = list(self.robot.joint_names)
        out: dict[str, np.ndarray] = {}
        for k, seed in enumerate(seeds):
            if isinstance(seed, str):
                if seed not in DODGE_SEEDS:
                    raise InvalidInputError(f"unknown dodge seed {seed!r}; named seeds: {sorted(DODGE_SEEDS)}")
                name, joints = seed, DODGE_SEEDS[seed]
            else:
                name, joints = f"seed {k}", seed
            offset = np.zeros(len(names))
            for joint, value in joints.items():
                if joint not in names:
                    raise InvalidInputError(f"dodge seed {name!r}: unknown actuated joint {joint!r}")
                offset[names.index(joint)] = value
            target = self.u_home + offset
            outside = [names[i] for i in np.flatnonzero((target < self._joint_lb) | (target > self._joint_ub))]
            if outside:
                raise InvalidInputError(f"dodge seed {name!r}: home + offset leaves the joint range of {outside}")
            out[name] = offset
        return out

    def _step_modes(self, names: tuple[str, ...]) -> dict[str, StepMode]:
        """Step mode name -> :class:`~wbc_avoid.gait.StepMode` (``MPCConfig.solver.dodge_steps``),
        checked against the robot's soles."""
        out = {}
        for name in names:
            mode = STEP_MODES.get(name)
            if mode is None:
                raise InvalidInputError(f"MPCConfig.solver.dodge_steps: unknown step mode {name!r}; named modes: {sorted(STEP_MODES)}")
            if not 0 <= mode.sole < len(self.robot.foot_frames):
                n = len(self.robot.foot_frames)
                raise InvalidInputError(f"dodge step {name!r}: sole {mode.sole} is not one of the robot's {n} soles")
            out[name] = mode
        return out

    def _knot(
        self, terminal: bool, dt: float, start: float, stance: str | None = None, swing: str | None = None
    ) -> tuple[IntegratedActionModel, list]:
        """Knot ``dt`` [s] long starting ``start`` [s] into the horizon in a contact phase
        (``stance``, ``swing``), and its avoidance terms (:func:`~wbc_avoid.task.knot_model`)."""
        phase = {"terminal": terminal, "dt": dt, "start": start, "stance": stance, "swing": swing}
        return knot_model(self.robot, self.config, self.avoidance_config, obstacle_radius=self.config_radius, **phase)

    def _modes(self, k: int, costs) -> dict:
        """(weight, active) of each term ``standing_weights`` names in knot ``k``'s ``costs``: at the
        other replans, and at the standing ones."""
        scale = running_weight_scale(self.config, self.knot_dts[k]) if k < self.T else 1.0
        return {
            name: ((costs[name].weight, costs[name].active), (value * scale, value > 0.0))
            for name, value in self.standing_weights.items()
            if name in costs
        }

    # ------------------------------------------------------------------ stepping
    @property
    def _dodge_starts(self) -> bool:
        """Whether the replan at which an obstacle first comes within reach tries more starts."""
        return bool(self.dodge_seeds or self.dodge_steps)

    def set_steps(self, schedule: ContactSchedule | None) -> None:
        """The contact schedule (:class:`~wbc_avoid.gait.ContactSchedule`, episode time) the plans
        follow from the next replan on, and from every :meth:`reset` on (a step that a dodge or a
        recovery replan added lasts until the next reset); None: both soles on the floor.

        At each replan, the knot starting at time t [s] stands on the soles the schedule has on
        the floor at t: a knot in a swing is in single support with the ``swing_foot`` term of the
        swinging sole (its reference :func:`~wbc_avoid.gait.swing_reference` at t, from the sole's
        position observed at the last replan before liftoff), and the first knot after a touchdown
        is on both soles with the term at the target, at rest. InvalidInputError for a step of a
        sole that is not one of the robot's ``foot_frames``.
        """
        schedule = ContactSchedule() if schedule is None else schedule
        if not isinstance(schedule, ContactSchedule):
            raise InvalidInputError(f"set_steps takes a ContactSchedule or None, got {type(schedule).__name__}")
        for k, step in enumerate(schedule.steps):
            if step.foot not in self.robot.foot_frames:
                raise InvalidInputError(
                    f"ContactSchedule.steps[{k}].foot = {step.foot!r} is not a sole of the robot ({list(self.robot.foot_frames)})"
                )
        self._requested = schedule
        self._use_schedule(schedule)

    def _use_schedule(self, schedule: ContactSchedule) -> None:
        """Make ``schedule`` the one the next plans follow (the soles' liftoff positions forgotten)."""
        self.schedule = schedule
        self._liftoff_at = {}

    def _phase_model(self, k: int, stance: str | None, swing: str | None) -> IntegratedActionModel:
        """Knot ``k``'s model in the contact phase (``stance``, ``swing``), built the first time it is
        asked for (with the episode's skin faults and the current weight mode)."""
        key = (stance, swing)
        entry = self._phases[k].get(key)
        if entry is None:
            terminal = k == self.T
            dt = self.knot_dts[-1] if terminal else self.knot_dts[k]
            model, terms = self._knot(terminal=terminal, dt=dt, start=self.knot_times[k], stance=stance, swing=swing)
            if self._faults is not None:
                set_skin_faults(terms, self._faults)
            entry = self._phases[k][key] = (model, terms, self._modes(k, model.costs))
        model, terms, modes = entry
        current = self.problem.running_models[k] if k < self.T else self.problem.terminal_model
        if current is not model:
            self.problem.set_model(k, model)
            self._costs[k], self.avoidance[k], self._weight_modes[k] = model.costs, terms, modes
            self._avoid_names[k] = [t.name for t in terms]
            for name, pair in modes.items():
                weight, active = pair[1] if self._standing_mode else pair[0]
                model.costs.set_weight(name, weight)
                model.costs.set_active(name, active)
        return model

    def _sole_position(self, foot: str, x: np.ndarray) -> np.ndarray:
        """World position [m] of the sole frame ``foot`` at the state ``x``."""
        model, data = self.robot.model, self._sole_data
        pin.framesForwardKinematics(model, data, x[: self.robot.nq])
        return data.oMf[self.robot.frame_id(foot)].translation.copy()

    def _set_phases(self, t_plan: float, x: np.ndarray, t_observed: float) -> None:
        """Give every knot of the plan starting at ``t_plan`` [s] its contact phase of the schedule,
        and the swinging soles their references (``x`` observed at ``t_observed`` [s])."""
        steps = self.schedule.steps
        if not steps and self._standing_knots:
            return  # every knot on both soles, as built
        for i, step in enumerate(steps):
            if t_observed < step.liftoff or i not in self._liftoff_at:
                self._liftoff_at[i] = self._sole_position(step.foot, x)
        times = t_plan + self.knot_times
        refs = np.zeros((self.T + 1, 6))
        swinging = False
        for k, t in enumerate(times):
            step = self.schedule.swing_at(float(t))
            if step is not None:
                self._phase_model(k, other_sole(self.robot.foot_frames, step.foot), step.foot)
            else:
                before = t - (self.knot_dts[k - 1] if k > 0 else self.knot_dts[0])
                step = self.schedule.landed_between(float(before), float(t))
                self._phase_model(k, None, None if step is None else step.foot)
            if step is not None:
                i = steps.index(step)
                refs[k] = swing_reference(step, self._liftoff_at[i], float(t))
                swinging = True
        if swinging:
            self.problem.set_knot_parameter(SWING_TARGET, refs)
        self._standing_knots = not swinging

    # ------------------------------------------------------------------ control
    def set_skin_faults(self, faults: SkinFaults | None) -> None:
        """Give the skin model of the avoidance costs an episode's per-site faults (None: none),
        until the next call; :func:`~wbc_avoid.sim.run_episode` calls it before :meth:`reset`.

        Faults other than none need ``skin_faults=True``; InvalidInputError otherwise, and for
        faults sized for another robot's skin.
        """
        if faults is not None and not isinstance(faults, SkinFaults):
            raise InvalidInputError(f"set_skin_faults takes SkinFaults or None, got {type(faults).__name__}")
        n_cps, n_tof = len(self.robot.cps_sites), len(self.robot.tof_sites)
        if faults is not None and (faults.n_cps, faults.n_tof) != (n_cps, n_tof):
            raise InvalidInputError(f"SkinFaults for {faults.n_cps} CPS and {faults.n_tof} ToF sites; this robot has {n_cps} and {n_tof}")
        if not self.avoidance_config.faults:
            if faults is not None and not faults.is_identity():
                raise InvalidInputError("AvoidMPC: skin faults need AvoidMPC(skin_faults=True)")
            return
        faults = self._faults = faults or SkinFaults.identity(n_cps, n_tof)
        for phases in self._phases:
            for _, terms, _ in phases.values():
                set_skin_faults(terms, faults)

    def reset(self, observation: Observation) -> None:
        """Start an episode at the observed state, with a standing plan already applied.

        The standing plan is solved here from home targets (``warmup_iter`` iterations, every
        avoidance term off: the robot has stood under this controller before it sees the
        obstacle), so no replan of the episode starts cold. Its wall time is
        ``stats()["prepare_time"]``, not a replan's: neither mode of :func:`~wbc_avoid.sim.run_episode`
        charges it. The first replan is due at the observation's time.
        """
        self.stats_ = MPCStats()
        self._plan = self._applied = self._previous = self._applied_at = None
        self._prepared = None
        self._last_step = 0.0
        self._last_stop = np.inf
        self._avoid_was_on = False
        self._ready = False
        x = self._checked_state(observation)
        self._ready = True
        self._use_schedule(self._requested)  # the steps the last episode's dodges added are gone
        self._recovery_after = -np.inf  # the time [s] from which a recovery replan may be made
        self._set_phases(observation.time, x, observation.time)
        self.problem.set_x0(x)
        self.problem.xs[:] = x
        self.problem.us[:] = self.u_home
        if self.bounded:
            self._effort_bounds()
        far = np.tile(x[:3] + np.array([0.0, 0.0, 1e3]), (self.T + 1, 1))  # 1 km above: out of every sensor's range
        self.problem.set_knot_parameter(OBSTACLE, far)
        self._select_avoidance(far)
        self._set_standing_mode(True)
        self.solver.alphas = self._alphas
        start = time.perf_counter()
        mode = self.config.replan.prepare
        self._first_lead = 0.0
        try:
            if mode == "none":
                solution = self.solver.solve(max_iter=self.warmup_iter, time_budget=None)
            else:  # the same solve, in two parts: the first's time is the first replan's estimate of its preparation
                prepared = self.warmup_iter if mode == "iterations" else 1
                self.solver.prepare(iterations=prepared)
                self._first_lead = time.perf_counter() - start
                solution = self.solver.solve(max_iter=self.warmup_iter - prepared + 1, time_budget=None, prepared=True)
            _finite(solution)
        except SolverError as exc:  # the first replan then starts cold; home is held until it succeeds
            self._failed(exc, x)
        else:
            self._store(solution, observation.time)
            self._applied = self._plan
        self.stats_.prepare_time = time.perf_counter() - start
        self._next_replan = observation.time

    def _state_of(self, observation: Observation) -> np.ndarray:
        """The observed state (:meth:`_checked_state`), refused before :meth:`reset` started an episode."""
        if not self._ready:
            raise InvalidInputError("AvoidMPC: call reset(observation) before act, plan or control")
        return self._checked_state(observation)

    def _checked_state(self, observation: Observation) -> np.ndarray:
        """The observed state x = (q, v), checked against the robot (sizes, a unit base quaternion)."""
        q, v = np.asarray(observation.q, dtype=float), np.asarray(observation.v, dtype=float)
        if q.shape != (self.robot.nq,) or v.shape != (self.robot.nv,):
            nq, nv = self.robot.nq, self.robot.nv
            raise InvalidInputError(f"Observation.q and .v must have shapes ({nq},) and ({nv},), got {q.shape} and {v.shape}")
        norm = float(np.linalg.norm(q[3:7]))
        if abs(norm - 1.0) > 1e-6:
            quat = q[3:7]
            raise InvalidInputError(f"Observation.q[3:7] (base quaternion x, y, z, w) must have unit norm, got {quat!r} (norm {norm:.6g})")
        return np.r_[q, v]

    def act(self, observation: Observation) -> np.ndarray:
        """21 joint position targets [rad] for the PD actuators at this control tick.

        Synchronous use: when a replan is due (:meth:`replan_due`) it is solved and applied
        before the targets are computed, as if planning took no time. A real-time loop calls
        :meth:`plan`, :meth:`apply` and :meth:`control` itself (:func:`wbc_avoid.sim.run_episode`
        with ``EpisodeConfig(realtime=True)``).
        """
        if self.replan_due(observation.time):
            plan = self.plan(observation)
            if plan is not None:
                self.apply(plan)
        return self.control(observation)

    def replan_due(self, time: float) -> bool:
        """Whether the replan schedule (``replan_rate``) asks for a replan at ``time`` [s]."""
        if not finite_number(time):
            raise InvalidInputError(f"replan_due: time must be a finite number in s, got {time!r}")
        return time + 1e-12 >= self._next_replan

    def plan(self, observation: Observation) -> Plan | None:
        """Solve a new plan from ``observation`` without applying it (:meth:`apply` does).

        Warm-starts from the last solved plan (applied or not). Returns None when the solver
        failed (counted in :meth:`stats`; the applied plan stays, the next replan restarts from
        home targets). The next replan is due one period later, or one period after
        ``observation.time`` where the schedule fell behind (a slow planner replans back to back).
        """
        x = self._state_of(observation)
        prepared = self._prepared
        if prepared is not None and observation.time < prepared.observe_at - 1e-9:
            raise InvalidInputError(
                f"AvoidMPC.plan: observation at t={observation.time!r} s, before the time prepared for ({prepared.observe_at!r} s)"
            )
        start = time.perf_counter()
        self._prepared = None
        solved = self._replan(observation, x) if prepared is None else self._feedback(prepared, observation, x)
        self.stats_.plan_times.append(time.perf_counter() - start)
        self._next_replan += self.replan_period
        if self._next_replan <= observation.time + 1e-12:
            self._next_replan = observation.time + self.replan_period
        return self._plan if solved else None

    def prepare(self, observation: Observation, lead: float | None = None) -> float | None:
        """The preparation phase of the next replan (``MPCConfig.replan.prepare``), made before
        its observation; the time [s] at which :meth:`plan` should then be given one (None, doing
        nothing, where ``prepare`` is off).

        The plan is prepared for the observation ``lead`` [s] after this one (None: the longest of
        the episode's last five preparations rounded up to whole :attr:`PREDICT_DT` steps; before
        the first, the time :meth:`reset` took for the same part of its standing solve), or for
        the next replan due if later: the warm start shifted there, the obstacle predicted from
        this observation, the avoidance gating and weights, and the solver's part of the mode (``prepare`` "derivatives" or "iterations",
        :meth:`SolverFDDP.prepare`). :meth:`plan` with an observation at that time or later
        goes on from there; a later one (a preparation longer than ``lead``) makes a plan that
        starts at its own time, with the obstacle predicted for the time prepared for
        (``stats()["lag_ms"]``). At the replan where an obstacle first comes within reach with
        ``dodge_seeds``, nothing is prepared and :meth:`plan` solves from scratch.
        """
        mode = self.config.replan.prepare
        if mode == "none":
            return None
        x = self._state_of(observation)
        if lead is None:  # a whole number of prediction steps
            lead = self.PREDICT_DT * math.ceil(max(self.stats_.preparation_times[-5:], default=self._first_lead) / self.PREDICT_DT - 1e-9)
        elif not (finite_number(lead) and lead >= 0.0):
            raise InvalidInputError(f"AvoidMPC.prepare: lead must be a finite time >= 0 in s or None, got {lead!r}")
        start = time.perf_counter()
        lead = float(lead)
        if observation.time + lead < self._next_replan - 1e-9:  # not before the next replan due
            lead = self._next_replan - observation.time
        observe_at = observation.time + lead
        ahead = self._lookahead_time()
        if mode == "iterations" and lead + ahead > 0.0:
            x = self._predict(observation.time, x, lead + ahead)
        self.problem.set_x0(x)  # "derivatives": a stand-in, the feedback phase sets the observed state
        fresh, iterations, _ = self._setup(observation, x, observe_at + ahead, lead + ahead)
        self._prepared = None
        if not (fresh and self._dodge_starts):
            error, prepared, feedback = None, 1, iterations
            if mode == "iterations":
                prepared, feedback = iterations, 1
            try:
                self.solver.prepare(iterations=prepared)
            except SolverError as exc:
                error = exc
            self._prepared = _Prepared(observe_at, ahead, fresh, feedback, error)
        self.stats_.preparation_times.append(time.perf_counter() - start)
        return observe_at

    def apply(self, plan: Plan) -> None:
        """Make ``plan`` the one :meth:`control` follows (with ``targets="smooth"``, blended in from
        the plan it replaces over the first knot's duration from the first tick it acts at)."""
        self._previous, self._applied, self._applied_at = self._applied, plan, None

    def control(self, observation: Observation) -> np.ndarray:
        """Targets [rad] of the applied plan at the observation's time and state (home before any plan)."""
        return self._control(observation.time, self._state_of(observation))

    def _warm_start(self, elapsed: float) -> tuple[np.ndarray, np.ndarray]:
        """The last plan resampled at the new knot times (``elapsed`` [s] after it was made).

        Controls: the plan's control in effect at each new knot time (zero-order hold, as the
        model applies them); states: interpolated on the manifold between the plan's knots;
        past the plan's horizon its last state and control are held.
        """
        xs_old, us_old = self._plan.xs, self._plan.us
        times = self.knot_times
        t_new = elapsed + times
        j = np.clip(np.searchsorted(times, t_new, side="right") - 1, 0, self.T)
        us = us_old[np.minimum(j[:-1], self.T - 1)]
        xs = np.empty_like(xs_old)
        model, nq = self.robot.model, self.robot.nq
        for k, (jk, tk) in enumerate(zip(j, t_new, strict=True)):
            if jk >= self.T:
                xs[k] = xs_old[self.T]
                continue
            a = (tk - times[jk]) / (times[jk + 1] - times[jk])
            x0, x1 = xs_old[jk], xs_old[jk + 1]
            xs[k, :nq] = pin.interpolate(model, x0[:nq], x1[:nq], a)
            xs[k, nq:] = (1.0 - a) * x0[nq:] + a * x1[nq:]
        return xs, us

    def _select_avoidance(self, obstacle: np.ndarray) -> bool:
        """Switch the avoidance terms on only at knots where the obstacle can be in range (see
        ``avoidance_margin``); True when some knot is (with ``avoidance_margin`` None: within reach
        of the warm start's base, every term staying on)."""
        base = self.problem.xs[:, :3]
        near = np.linalg.norm(obstacle - base, axis=1) <= self._reach + (self.avoidance_margin or 0.0)
        if self.avoidance_margin is not None:
            for costs, names, on in zip(self._costs, self._avoid_names, near, strict=True):
                for name in names:
                    costs.set_active(name, bool(on))
        return bool(near.any())

    def _set_standing_mode(self, standing: bool) -> None:
        """Give the terms ``standing_weights`` names their standing (True) or usual weights."""
        if standing == self._standing_mode:
            return
        self._standing_mode = standing
        for costs, modes in zip(self._costs, self._weight_modes, strict=True):
            for name, pair in modes.items():
                weight, active = pair[1] if standing else pair[0]
                costs.set_weight(name, weight)
                costs.set_active(name, active)

    def _lookahead_time(self) -> float:
        """The ``lookahead`` [s] of the next plan, a whole number of :attr:`PREDICT_DT` steps."""
        if self.lookahead is None:
            return 0.0
        if self.lookahead == "measured":
            recent = self.stats_.plan_times[-5:]
            c = float(np.median(recent)) if recent else 0.0
        else:
            c = self.lookahead
        return self.PREDICT_DT * round(c / self.PREDICT_DT)

    def _predict(self, t: float, x: np.ndarray, duration: float) -> np.ndarray:
        """The state ``duration`` [s] after ``x`` observed at ``t`` [s], under the targets
        :meth:`control` will give (:meth:`_targets`: home before any plan), in :attr:`PREDICT_DT`
        steps of the knot model; ``x`` itself where the prediction is not finite."""
        first_tick = t if self._applied_at is None else self._applied_at  # an applied plan acts from t at the latest
        xk = x
        for i in range(int(round(duration / self.PREDICT_DT))):
            ti = t + i * self.PREDICT_DT
            step = self.schedule.swing_at(ti)
            model, data = self._predictor_at(None if step is None else other_sole(self.robot.foot_frames, step.foot))
            model.calc_dynamics(data, xk, self._targets(ti, xk, first_tick, count=False))
            xk = data.xnext.copy()
        return xk if np.all(np.isfinite(xk)) else x

    def _predictor_at(self, stance: str | None) -> tuple[IntegratedActionModel, object]:
        """The step model (no costs) and data of the state prediction on ``stance`` (None: both soles)."""
        entry = self._predictor.get(stance)
        if entry is None:
            contacts = None if stance is None else (stance,)
            model = IntegratedActionModel.from_robot(self.robot, contacts, dt=self.PREDICT_DT, actuation="pd", pd_theta=self.pd_theta)
            entry = self._predictor[stance] = (model, model.create_data())
        return entry

    def _replan(self, observation: Observation, x: np.ndarray) -> bool:
        """Solve from the observation (warm start, bounds, obstacle, gating); True when a plan was stored."""
        ahead = self._lookahead_time()
        t_plan = observation.time + ahead
        if ahead > 0.0:
            x = self._predict(observation.time, x, ahead)
        self.problem.set_x0(x)  # invalidates the problem's evaluations: the warm start below writes xs/us in place
        fresh, iterations, obstacle = self._setup(observation, x, t_plan, ahead)
        return self._solve(x, t_plan, fresh, iterations, obstacle)

    def _feedback(self, prepared: _Prepared, observation: Observation, x: np.ndarray) -> bool:
        """The feedback phase of a prepared replan: the observed state (predicted over the
        lookahead) as x0, then the solve from the prepared backward pass."""
        ahead = prepared.ahead
        self.stats_.lags.append(max(0.0, observation.time - prepared.observe_at))
        if ahead > 0.0:
            x = self._predict(observation.time, x, ahead)
        if prepared.error is not None:
            self._failed(prepared.error, x, prepared.fresh)
            return False
        self.problem.update_x0(x)  # keeps the prepared derivatives: only the gap fs[0] moves
        return self._solve(x, observation.time + ahead, prepared.fresh, prepared.iterations, None, prepared=True)

    def _setup(self, observation: Observation, x: np.ndarray, t_plan: float, lead: float) -> tuple[bool, int, np.ndarray]:
        """Make the problem for a plan starting at ``t_plan`` [s], ``lead`` [s] after the
        observation's time (the warm start shifted there, the effort box, the obstacle predicted
        from ``observation``, gating, the weights, the line-search schedule); whether the
        obstacle first comes within reach at it, the iterations to run, and the predicted obstacle
        centres (T+1, 3) [m]."""
        self._clock = (t_plan, x, observation.time)  # what the starts of a dodge replan set phases from
        self._set_phases(t_plan, x, observation.time)
        if self._plan is not None:
            elapsed = t_plan - self._plan.time
            if self.warm_start == "shift":
                # the stored trajectory is the last solution: shift it by the elapsed knots
                self.problem.shift(min(int(round(elapsed / self.dt)), self.T))
            else:
                self.problem.xs[:], self.problem.us[:] = self._warm_start(elapsed)
        if self.bounded:
            self._effort_bounds()
        obstacle = self.obstacle_model.predict(observation, lead + self.knot_times)
        self.problem.set_knot_parameter(OBSTACLE, obstacle)
        on = self._select_avoidance(obstacle)
        fresh, self._avoid_was_on = on and not self._avoid_was_on, on
        standing = not on or (self.standing_after == "pass" and bool(np.all(np.diff(np.linalg.norm(obstacle - x[:3], axis=1)) > 0.0)))
        self._set_standing_mode(standing)
        if self._plan is None or fresh:
            # a cold start, or the replan at which an obstacle first comes within reach
            iterations = max(self.max_iter, self.warmup_iter)
        else:
            settled = self.standing_tol is None or self._last_stop <= self.standing_tol
            iterations = self.standing_iter if standing and settled else self.max_iter
        if self.adaptive_line_search:
            first = 1.0 if self._plan is None or self._last_step <= 0.0 else min(1.0, 2.0 * self._last_step)
            self.solver.alphas = tuple(a for a in self._alphas if a <= first + 1e-12) or self._alphas[-1:]
        return fresh, iterations, obstacle

    def _solve(
        self, x: np.ndarray, t_plan: float, fresh: bool, iterations: int, obstacle: np.ndarray | None, prepared: bool = False
    ) -> bool:
        """Solve the problem :meth:`_setup` made for ``obstacle`` (read by the dodge seeds at a
        fresh obstacle, which are never prepared), going on from the solver's preparation where
        ``prepared``; True when a plan starting at ``t_plan`` [s] was stored."""
        start = time.perf_counter()
        try:
            recovery = None if fresh or prepared or not self.config.solver.recovery_step else self._recovery_starts(x)
            if fresh and self._dodge_starts:
                solution = self._solve_from_starts(obstacle, self._dodge_candidates(), self._clearance is not None)
            elif recovery:
                solution = self._solve_from_starts(obstacle, recovery, False, self.stats_.recovery_starts)
            else:
                solution = self.solver.solve(max_iter=iterations, time_budget=self.time_budget, prepared=prepared)
            _finite(solution)
        except SolverError as exc:
            self._failed(exc, x, fresh)
            return False
        finally:
            elapsed = time.perf_counter() - start
            self.stats_.solve_time += elapsed
            self.stats_.max_solve_time = max(self.stats_.max_solve_time, elapsed)
        self.stats_.replans += 1
        self.stats_.iterations += solution.iterations
        self.stats_.costs.append(solution.cost)
        self._store(solution, t_plan)
        return True

    def _failed(self, exc: SolverError, x: np.ndarray, fresh: bool = False) -> None:
        """Count a failed solve; the next replan restarts from home targets at ``x`` and iterates
        ``max_iter`` times (not settled), while the applied plan keeps acting; where the obstacle
        had just come within reach (``fresh``), the next replan is its first again."""
        if fresh:
            self._avoid_was_on = False
        self.stats_.failures += 1
        self.stats_.last_error = str(exc)[:200]
        self.problem.xs[:] = x
        self.problem.us[:] = self.u_home
        self._last_stop = np.inf

    def _store(self, solution: Solution, t: float) -> None:
        """Keep a solution as the last solved plan (made at time ``t`` [s]): the next warm start."""
        steps = [h.step for h in solution.history if h.step > 0.0]
        self._last_step = steps[-1] if steps else 0.0
        self._last_stop = solution.stop
        p = self.problem
        self._plan = Plan(float(t), solution.xs.copy(), solution.us.copy(), solution.K.copy(), p.u_lb.copy(), p.u_ub.copy())

    def _dodge_candidates(self) -> list[tuple[str, np.ndarray | None, ContactSchedule]]:
        """The starts of the replan at which an obstacle first comes within reach: (name, target
        offset or None, schedule) of the warm start, each dodge seed, and the warm start (or its
        mode's seed) with each step mode's schedule while no step is to come."""
        t_plan, x, t_observed = self._clock
        base = self.schedule
        starts: list[tuple[str, np.ndarray | None, ContactSchedule]] = [("warm start", None, base)]
        starts += [(name, offset, base) for name, offset in self.dodge_seeds.items()]
        if self.dodge_steps and not any(step.touchdown > t_observed for step in base.steps):
            yaw = float(pin.rpy.matrixToRpy(pin.Quaternion(x[3:7]).toRotationMatrix())[2])
            feet = tuple(self.robot.foot_frames)
            for name, mode in self.dodge_steps.items():
                step = mode.step(feet, self._sole_position(feet[mode.sole], x), yaw, t_plan)
                offset = None if mode.seed is None else self._step_seeds[mode.seed]
                starts.append((name, offset, ContactSchedule((*base.steps, step))))
        return starts

    RECOVERY_REACH = 0.4
    """Longest recovery step [m] (``recovery_step``)."""
    RECOVERY_SWING = 0.3
    """Swing time [s] of a recovery step."""
    RECOVERY_HOLD = 0.1
    """Time [s] after a recovery replan before the next one may be made (staying was kept, or a
    step landed and the capture point is still out)."""

    def _recovery_starts(self, x: np.ndarray) -> list[tuple[str, None, ContactSchedule]] | None:
        """The starts of a recovery replan (``recovery_step``) at the state ``x``: staying, and a
        step of each sole by the observed capture point's excess beyond the support rectangle
        (shrunk by ``recovery_margin``) plus that margin; None where none is due (not standing, a
        step to come, the capture point inside)."""
        t_plan, _, t_observed = self._clock
        if not self._standing_mode or any(step.touchdown > t_observed for step in self.schedule.steps):
            return None
        if t_observed < self._recovery_after - TIME_TOLERANCE:
            return None
        model, data, nq = self.robot.model, self._sole_data, self.robot.nq
        pin.centerOfMass(model, data, x[:nq], x[nq:])
        pin.updateFramePlacements(model, data)
        residual, rdata = self._capture
        residual.calc(rdata, x, None, data)  # [a - X', -X' - a, b - Y', -Y' - b], (a, b) the capture point in the feet's frame
        r = np.maximum(rdata.r, 0.0)
        excess = np.array([r[0] - r[1], r[2] - r[3]])  # beyond the rectangle, along (forward, leftward)
        if not np.any(excess):
            return None
        feet = tuple(self.robot.foot_frames)
        soles = [data.oMf[self.robot.frame_id(f)].translation.copy() for f in feet]
        delta = soles[0][:2] - soles[1][:2]
        ey = delta / max(float(np.linalg.norm(delta)), 1e-6)  # the residual's axes: right -> left sole, and forward
        ex = np.array([ey[1], -ey[0]])
        margin = self.config.solver.recovery_margin
        self._recovery_after = t_observed + self.RECOVERY_HOLD
        move = excess + margin * excess / np.linalg.norm(excess)
        move *= min(1.0, self.RECOVERY_REACH / float(np.linalg.norm(move)))
        shift = move[0] * ex + move[1] * ey  # world xy
        starts: list[tuple[str, None, ContactSchedule]] = [("stay", None, self.schedule)]
        for foot, sole in zip(feet, soles, strict=True):
            step = Step(foot, (float(sole[0] + shift[0]), float(sole[1] + shift[1])), t_plan, self.RECOVERY_SWING)
            starts.append((f"step {foot}", None, ContactSchedule((*self.schedule.steps, step))))
        return starts

    def _solve_from_starts(
        self, obstacle: np.ndarray, starts: list, by_clearance: bool, kept_counts: dict[str, int] | None = None
    ) -> Solution:
        """The plan kept from ``starts`` ((name, target offset or None, schedule); the dodge
        replan's :meth:`_dodge_candidates`, a recovery's :meth:`_recovery_starts`): the lowest-cost
        one, or with ``by_clearance`` the rank of :meth:`_dodge_score`.

        Each start gets its own contact phases, effort box and avoidance gating (they read the
        start's schedule and states), ``dodge_iter`` iterations and an equal share of
        ``time_budget``; a start whose solve fails is skipped. The iterations of the starts not
        kept are counted here (the caller counts the kept one's), the kept start's name in
        ``kept_counts`` (default ``stats()["dodge_starts"]``). Leaves the kept plan, its schedule
        and its box in the problem (the plan stores the box; the next replan gates the avoidance
        terms again)."""
        p = self.problem
        warm_xs, warm_us = p.xs.copy(), p.us.copy()
        base = self.schedule
        budget = None if self.time_budget is None else self.time_budget / len(starts)
        kept: tuple[Solution, str, np.ndarray, np.ndarray, ContactSchedule] | None = None
        kept_score: tuple[float, float, float] | None = None
        spent, errors = 0, []
        for name, offset, schedule in starts:
            self._phases_of(schedule, obstacle)
            p.xs[:], p.us[:] = warm_xs, warm_us
            if offset is not None:
                p.us[:] = self.u_home + offset
                p.rollout(p.us, out=p.xs)
            if self.bounded:
                self._effort_bounds()
            self._select_avoidance(obstacle)
            try:
                solution = self.solver.solve(max_iter=self.dodge_iter, time_budget=budget)
            except SolverError as exc:
                errors.append(f"{name}: {exc}")
                continue
            spent += solution.iterations
            if not (np.isfinite(solution.cost) and np.all(np.isfinite(solution.us)) and np.all(np.isfinite(solution.K))):
                errors.append(f"{name}: non-finite plan")
                continue
            score = self._dodge_score(solution, obstacle, schedule is not base) if by_clearance else (0.0, 0.0, solution.cost)
            if kept_score is None or score < kept_score:
                kept, kept_score = (solution, name, p.u_lb.copy(), p.u_ub.copy(), schedule), score
        if kept is None:
            self._phases_of(base, obstacle)
            raise SolverError("every start of the dodge replan failed: " + "; ".join(errors)[:180])
        solution, name, lb, ub, schedule = kept
        self._phases_of(schedule, obstacle)
        p.xs[:], p.us[:] = solution.xs, solution.us
        p.u_lb[:], p.u_ub[:] = lb, ub
        self.stats_.iterations += spent - solution.iterations
        counts = self.stats_.dodge_starts if kept_counts is None else kept_counts
        counts[name] = counts.get(name, 0) + 1
        return solution

    def _phases_of(self, schedule: ContactSchedule, obstacle: np.ndarray) -> None:
        """Follow ``schedule`` from the plan :meth:`_setup` made (its knots' phases, the swing
        references and the obstacle centres ``obstacle`` (T+1, 3) [m] on the knots set)."""
        if schedule is not self.schedule:
            self._use_schedule(schedule)
            t_plan, x, t_observed = self._clock
            self._set_phases(t_plan, x, t_observed)
            self.problem.set_knot_parameter(OBSTACLE, obstacle)

    def _dodge_score(self, solution: Solution, obstacle: np.ndarray, steps: bool = False) -> tuple[float, float, float]:
        """The ``dodge_score="clearance"`` rank of a start's plan (lower is better): (0, 0, cost)
        where the plan predicts no collision with the obstacle centres ``obstacle`` (T+1, 3) [m]
        on any collision shape, (0, 1, cost) for such a plan that adds a step (``steps``: a step
        is kept only where no fixed-foot plan clears; the costs of different contact schedules
        sum different terms), else (1, 0, -clearance [m]). The clearance goes to
        ``stats()["dodge_clearances"]``."""
        model, data, pin_data = self._clearance
        clearance, _, _ = model.along(data, pin_data, solution.xs, obstacle)
        self.stats_.dodge_clearances.append(clearance)
        return (0.0, float(steps), solution.cost) if clearance >= 0.0 else (1.0, 0.0, -clearance)

    def _effort_bounds(self) -> None:
        """Targets whose PD torque stays within the effort limits along the warm start.

        The simulator saturates tau = Kp (u - q) - Kd v at the effort limits; the smooth
        model does not. Bounding u to q + (Kd v +- tau_max) / Kp at each knot's warm-start
        state (intersected with the joint ranges) keeps plans inside what the actuators deliver.
        With ``effort_bounds="contain"`` the box is widened to hold the warm-start controls.
        """
        if self.effort_bounds == "none":
            self.problem.u_lb[:] = self._joint_lb
            self.problem.u_ub[:] = self._joint_ub
            return
        nq = self.robot.nq
        q = self.problem.xs[:-1, 7:nq]
        v = self.problem.xs[:-1, nq + 6 :]
        centre = q + self._kd * v / self._kp
        half = self._effort / self._kp
        lb = np.maximum(self._joint_lb, centre - half)
        ub = np.minimum(self._joint_ub, centre + half)
        lo, hi = np.minimum(lb, ub), np.maximum(lb, ub)
        if self.effort_bounds == "contain" and self._plan is not None:
            # widened to hold the warm start: the box-FDDP then clips nothing, so updating the
            # bounds opens no dynamic gaps in the shifted plan
            us = self.problem.us
            lo, hi = np.minimum(lo, us), np.maximum(hi, us)
        self.problem.u_lb[:] = lo
        self.problem.u_ub[:] = hi

    def _control(self, t: float, x: np.ndarray) -> np.ndarray:
        if self._applied is not None and self._applied_at is None:
            self._applied_at = t  # the first tick the plan acts at
        u = self._targets(t, x, self._applied_at)
        if not np.all(np.isfinite(u)):
            self.stats_.failures += 1
            return self.u_home.copy()
        return u

    def _targets(self, t: float, x: np.ndarray, first_tick: float | None, count: bool = True) -> np.ndarray:
        """The applied plan's targets [rad] at time ``t`` [s] and state ``x`` (home before any plan),
        with ``targets="smooth"`` blended in from the plan it replaced over the first knot's
        duration from ``first_tick`` [s], the first tick it acts at (saturations counted where ``count``)."""
        plan = self._applied
        if plan is None:
            return self.u_home.copy()
        u = self._plan_targets(plan, t, x, count)
        if self.targets == "smooth" and self._previous is not None:
            blend = (t - first_tick) / self.knot_dts[0]
            if blend < 1.0:
                u = (1.0 - blend) * self._plan_targets(self._previous, t, x, count) + blend * u
        return u

    def _plan_targets(self, plan: Plan, t: float, x: np.ndarray, count: bool = True) -> np.ndarray:
        """The targets [rad] of ``plan`` at time ``t`` [s] and state ``x``: its feed-forward (held
        over each knot, or with ``targets="smooth"`` linear between knot midpoints; its first
        knot's before the plan's start), its feedback, within its bounds at that knot
        (saturations counted where ``count``)."""
        tau = t - plan.time
        k = min(max(int(np.searchsorted(self.knot_times, tau + 1e-9, side="right")) - 1, 0), self.T - 1)
        if self.targets == "smooth":
            j = int(np.searchsorted(self._knot_mids, tau + 1e-12, side="right")) - 1
            if j < 0:
                u = plan.us[0].copy()
            elif j >= self.T - 1:
                u = plan.us[-1].copy()
            else:
                a = (tau - self._knot_mids[j]) / (self._knot_mids[j + 1] - self._knot_mids[j])
                u = (1.0 - a) * plan.us[j] + a * plan.us[j + 1]
        else:
            u = plan.us[k].copy()
        if self.feedback_gain:
            u += self.feedback_gain * (plan.K[k] @ self.state.diff(plan.xs[k], x))
        if self.bounded and np.all(np.isfinite(u)):
            # The plan's bounds (joint ranges, effort limits); saturations are counted, not hidden.
            clipped = np.clip(u, plan.u_lb[k], plan.u_ub[k])
            if count:
                self.stats_.saturated += int(np.count_nonzero(clipped != u))
            u = clipped
        return u

    def stats(self) -> dict:
        """Solver statistics of the episode so far."""
        return self.stats_.as_dict()
