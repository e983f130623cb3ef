"""AvoidMPC: the paper's standing + avoidance MPC, solved in receding horizon.

Every knot of the horizon is an :class:`~wbc_avoid.dynamics.IntegratedActionModel`
(two 6D foot contacts, the PD position loop of the simulator treated
implicitly, semi-implicit Euler over ``dt``) with the standing terms of Table V
and the avoidance terms of the configured sensor set. The controls are the 21
joint position targets of the PD actuators.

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

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .costs import CostSum, CostTerm, Norm, NormKind
from .costs.avoidance import AvoidanceConfig, avoidance_terms, set_obstacle
from .costs.contact_costs import contact_terms
from .costs.features import JointPositions, JointVelocities
from .costs.standing import standing_terms
from .costs.symbolic import SymbolicResidual
from .dynamics import IntegratedActionModel
from .errors import InvalidInputError, SolverError
from .launcher import ballistic
from .robot import Robot
from .sim import Observation
from .solvers import ShootingProblem, SolverBoxFDDP, SolverFDDP

__all__ = ["AvoidMPC", "BallisticObstacle", "MPCStats", "ObstacleModel"]


class ObstacleModel(Protocol):
    """Predicts the obstacle centre [m] at given times [s] after the observation."""

    def predict(self, observation: Observation, times: np.ndarray) -> np.ndarray: ...


class BallisticObstacle:
    """Free flight under gravity from the observed position and velocity (no bounce)."""

    def predict(self, observation: Observation, times: np.ndarray) -> np.ndarray:
        return ballistic(observation.obstacle_position, observation.obstacle_velocity, np.asarray(times, dtype=float)[:, None])[0]


@dataclass
class MPCStats:
    """Counters of one episode: replans, solver iterations, failures, time spent solving [s]."""

    replans: int = 0
    iterations: int = 0
    failures: int = 0
    saturated: int = 0
    solve_time: float = 0.0
    max_solve_time: float = 0.0
    last_error: str = ""
    costs: list[float] = field(default_factory=list)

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
        }


SENSOR_SETS = ("cps", "tof", "cps+tof", "cps_unnormalized")


def _effort_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int) -> SymbolicResidual:
    """PD torque over the effort limit, (Kp (u - q_j) - Kd v_j) / tau_max, per actuated joint."""
    act = model.actuation
    features = [JointPositions("qj", robot.model), JointVelocities("vj", robot.model)]

    def expression(phi, p, u):
        return (p["kp"] * (u - phi["qj"]) - p["kd"] * phi["vj"]) / p["tau_max"]

    params = {"kp": act.kp, "kd": act.kd, "tau_max": robot.effort_limit}
    return SymbolicResidual("effort", features, expression, params, ndx, nu, uses_u=True, cache_key=("effort", robot.name))


class AvoidMPC:
    """Receding-horizon whole-body MPC for obstacle avoidance.

    Args:
        robot: the robot (:func:`wbc_avoid.load_h12`).
        sensors: "cps", "tof", "cps+tof" or "cps_unnormalized".
        sensing_range: r_max [m] of the avoidance costs.
        horizon: [s]; knots = round(horizon / dt).
        dt: knot duration [s].
        replan_rate: [Hz]; between replans u_ff + K dx is applied.
        max_iter: solver iterations per replan.
        time_budget: wall-clock seconds per replan (None: no budget).
        weights: "paper" (Table V) or "code" (the reference task file).
        bounded: keep the position targets inside the joint ranges (box-FDDP).
        obstacle_model: predictor of the obstacle (default ballistic).
        smooth: smooth variants of the avoidance terms.
        effort_weight: weight of an actuator-effort term ``(Kp (u - q_j) - Kd v_j) / tau_max``
            (quadratic). Not in the paper (0 gives the paper's cost): it keeps the targets
            near what the PD loop can track.
        contact_weight: weight of the contact wrench cone of both feet (rectify norm). Not in
            the paper (0 gives the paper's cost): it keeps the planned foot wrenches inside what
            the floor can deliver (no pulling, friction, centre of pressure in the sole).
        warmup_iter: solver iterations of the first plan of an episode (cold start).
        feedback_gain: scale of the Riccati feedback applied between replans,
            ``u = u_ff + feedback_gain K (x ⊖ x_plan)``. Default 0: in closed loop with MuJoCo the
            full feedback (1.0) made the targets jitter (action magnitude ~0.3 per step) and the
            robot fall or get hit, while feed-forward only dodged (see the issue-5 notes).
    """

    def __init__(
        self,
        robot: Robot,
        sensors: str = "cps",
        sensing_range: float = 0.25,
        horizon: float = 1.0,
        dt: float = 0.015,
        replan_rate: float = 50.0,
        max_iter: int = 1,
        time_budget: float | None = None,
        weights: str = "paper",
        bounded: bool = True,
        obstacle_model: ObstacleModel | None = None,
        smooth: bool = False,
        effort_weight: float = 10.0,
        contact_weight: float = 100.0,
        warmup_iter: int = 10,
        feedback_gain: float = 0.0,
    ) -> None:
        if sensors not in SENSOR_SETS:
            raise InvalidInputError(f"unknown sensor set {sensors!r}; choose from {SENSOR_SETS}")
        if not np.isfinite(sensing_range) or sensing_range <= 0:
            raise InvalidInputError(f"sensing_range must be a positive distance in m, got {sensing_range}")
        for name, value in (("horizon", horizon), ("dt", dt), ("replan_rate", replan_rate)):
            if not np.isfinite(value) or value <= 0:
                raise InvalidInputError(f"{name} must be positive, got {value}")
        if max_iter < 1:
            raise InvalidInputError(f"max_iter must be >= 1, got {max_iter}")
        self.robot = robot
        self.sensors, self.sensing_range = sensors, float(sensing_range)
        self.dt, self.T = float(dt), int(round(horizon / dt))
        if self.T < 1:
            raise InvalidInputError(f"horizon {horizon} s is shorter than one knot of {dt} s")
        self.replan_period = 1.0 / replan_rate
        self.max_iter, self.time_budget = int(max_iter), time_budget
        self.obstacle_model = obstacle_model or BallisticObstacle()
        self.config = AvoidanceConfig(sensors=sensors, sensing_range=sensing_range, weights=weights, smooth=smooth)
        self.weights = weights
        if effort_weight < 0 or not np.isfinite(effort_weight):
            raise InvalidInputError(f"effort_weight must be >= 0, got {effort_weight}")
        self.effort_weight = float(effort_weight)
        if contact_weight < 0 or not np.isfinite(contact_weight):
            raise InvalidInputError(f"contact_weight must be >= 0, got {contact_weight}")
        self.contact_weight = float(contact_weight)
        self.warmup_iter = int(warmup_iter)
        if not (np.isfinite(feedback_gain) and 0.0 <= feedback_gain <= 1.0):
            raise InvalidInputError(f"feedback_gain must be in [0, 1], got {feedback_gain}")
        self.feedback_gain = float(feedback_gain)

        knots = [self._knot(terminal=False) for _ in range(self.T)] + [self._knot(terminal=True)]
        self.running = [model for model, _ in knots[:-1]]
        self.terminal = knots[-1][0]
        self.avoidance = [terms for _, terms in knots]  # per knot, for the obstacle prediction
        x0 = np.r_[robot.q_home, np.zeros(robot.nv)]
        self.problem = ShootingProblem(x0, self.running, self.terminal)
        self.solver = (SolverBoxFDDP if bounded else SolverFDDP)(self.problem)
        self.state = self.terminal.state
        self.knot_times = np.arange(self.T + 1) * self.dt
        self.u_home = np.array(robot.u_home)
        act = self.running[0].actuation
        self._kp, self._kd, self._effort = np.array(act.kp), np.array(act.kd), np.array(robot.effort_limit)
        self._joint_lb = np.array(self.problem.u_lb[0])
        self._joint_ub = np.array(self.problem.u_ub[0])
        self.bounded = bounded
        self.stats_ = MPCStats()
        self._plan: tuple[np.ndarray, ...] | None = None
        self._plan_time = 0.0
        self._next_replan = 0.0

    # ------------------------------------------------------------------ building
    def _knot(self, terminal: bool) -> tuple[IntegratedActionModel, list]:
        model = IntegratedActionModel.from_robot(self.robot, dt=self.dt, actuation="pd")
        ndx, nu = model.state.ndx, model.nu
        costs = CostSum(model.state, nu, terminal=terminal)
        for term in standing_terms(self.robot, ndx, nu, weights=self.weights):
            if terminal and term.residual.uses_u:
                continue
            costs.add(term)
        if self.effort_weight > 0 and not terminal:
            costs.add(CostTerm("effort", _effort_residual(self.robot, model, ndx, nu), Norm(NormKind.QUADRATIC), self.effort_weight))
        if self.contact_weight > 0 and not terminal:
            for term in contact_terms(self.robot, ndx, nu, weight=self.contact_weight):
                costs.add(term)
        avoid = avoidance_terms(self.robot, self.config, ndx, nu)
        for term in avoid:
            costs.add(term)
        model.costs = costs
        return model, avoid

    # ------------------------------------------------------------------ control
    def reset(self, observation: Observation) -> None:
        """Start an episode at the observed state: a first plan from a cold start (home targets)."""
        self.stats_ = MPCStats()
        self._plan = None
        x = np.r_[observation.q, observation.v]
        self.problem.set_x0(x)
        self.problem.xs[:] = x
        self.problem.us[:] = self.u_home
        self._next_replan = observation.time
        self._plan_time = observation.time

    def act(self, observation: Observation) -> np.ndarray:
        """21 joint position targets [rad] for the PD actuators at this control tick."""
        x = np.r_[observation.q, observation.v]
        if not np.all(np.isfinite(x)):
            raise InvalidInputError("observation holds non-finite state values")
        if observation.time + 1e-12 >= self._next_replan:
            self._replan(observation, x)
            self._next_replan += self.replan_period
        return self._control(observation.time, x)

    def _replan(self, observation: Observation, x: np.ndarray) -> None:
        if self._plan is not None:
            shift = int(round((observation.time - self._plan_time) / self.dt))
            if shift > 0:
                self.problem.shift(min(shift, self.T))
        self.problem.set_x0(x)
        if self.bounded:
            self._effort_bounds()
        obstacle = self.obstacle_model.predict(observation, self.knot_times)
        for terms, p_obs in zip(self.avoidance, obstacle, strict=True):
            set_obstacle(terms, p_obs)
        start = time.perf_counter()
        iterations = self.max_iter if self._plan is not None else max(self.max_iter, self.warmup_iter)
        try:
            solution = self.solver.solve(max_iter=iterations, time_budget=self.time_budget)
            if not (np.all(np.isfinite(solution.us)) and np.all(np.isfinite(solution.K))):
                raise SolverError("non-finite plan")
        except SolverError as exc:
            self.stats_.failures += 1
            self.stats_.last_error = str(exc)[:200]
            # Restart the next replan from home targets; keep applying the last good plan meanwhile.
            self.problem.xs[:] = x
            self.problem.us[:] = self.u_home
            return
        finally:
            elapsed = time.perf_counter() - start
            self.stats_.solve_time += elapsed
            self.stats_.max_solve_time = max(self.stats_.max_solve_time, elapsed)
        self.stats_.replans += 1
        self.stats_.iterations += solution.iterations
        self.stats_.costs.append(solution.cost)
        self._plan = (solution.xs.copy(), solution.us.copy(), solution.K.copy(), self.problem.u_lb.copy(), self.problem.u_ub.copy())
        self._plan_time = observation.time

    def _effort_bounds(self) -> None:
        """Targets whose PD torque stays within the effort limits along the warm start.

        The simulator saturates tau = Kp (u - q) - Kd v at the effort limits; the smooth
        model does not. Bounding u to q + (Kd v +- tau_max) / Kp at each knot's warm-start
        state (intersected with the joint ranges) keeps plans inside what the actuators deliver.
        """
        nq = self.robot.nq
        q = self.problem.xs[:-1, 7:nq]
        v = self.problem.xs[:-1, nq + 6 :]
        centre = q + self._kd * v / self._kp
        half = self._effort / self._kp
        lb = np.maximum(self._joint_lb, centre - half)
        ub = np.minimum(self._joint_ub, centre + half)
        self.problem.u_lb[:] = np.minimum(lb, ub)
        self.problem.u_ub[:] = np.maximum(lb, ub)

    def _control(self, t: float, x: np.ndarray) -> np.ndarray:
        if self._plan is None:
            return self.u_home.copy()
        xs, us, K, lb, ub = self._plan
        k = min(int((t - self._plan_time) / self.dt + 1e-9), self.T - 1)
        u = us[k] + self.feedback_gain * (K[k] @ self.state.diff(xs[k], x)) if self.feedback_gain else us[k].copy()
        if not np.all(np.isfinite(u)):
            self.stats_.failures += 1
            return self.u_home.copy()
        if self.bounded:
            # The plan's bounds (joint ranges, effort limits); saturations are counted, not hidden.
            clipped = np.clip(u, lb[k], ub[k])
            self.stats_.saturated += int(np.count_nonzero(clipped != u))
            u = clipped
        return u

    def stats(self) -> dict:
        """Solver statistics of the episode so far."""
        return self.stats_.as_dict()
