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

import numbers
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pinocchio as pin

from .costs import CostSum, CostTerm, Norm, NormKind
from .costs.avoidance import SENSOR_SETS, AvoidanceConfig, avoidance_terms, set_obstacle, set_skin_faults
from .costs.contact_costs import contact_terms
from .costs.features import JointPositions, JointVelocities
from .costs.safety import ClearanceResidual
from .costs.standing import standing_terms
from .costs.symbolic import SymbolicResidual
from .dynamics import IntegratedActionModel
from .errors import InvalidInputError, SolverError
from .observation import BallisticObstacle, Observation, ObstacleModel
from .perturbation import SkinFaults
from .robot import Robot
from .solvers import ShootingProblem, Solution, SolverBoxFDDP, SolverFDDP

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
    and the wall time of every replan [s] (``plan_times``: warm start, solve and bookkeeping)."""

    replans: int = 0
    iterations: int = 0
    failures: int = 0
    saturated: int = 0
    solve_time: float = 0.0
    max_solve_time: float = 0.0
    last_error: str = ""
    costs: list[float] = field(default_factory=list)
    dodge_starts: dict[str, int] = field(default_factory=dict)
    plan_times: list[float] = field(default_factory=list)
    prepare_time: float = 0.0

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
            "prepare_time": round(self.prepare_time, 6),
            "replan_ms": [round(1e3 * t, 2) for t in self.plan_times],
        }


EFFORT_BOUNDS = {"cps": "none", "tof": "none", "cps+tof": "none", "cps_unnormalized": "contain"}
"""Default ``effort_bounds`` per sensor set (measured on both trajectory sets: issue-5 notes)."""
EFFORT_LIMIT_WEIGHT = 100.0
"""Default ``effort_limit_weight`` where the effort box is off (``effort_bounds="none"``)."""
STANDING_WEIGHTS: dict[str, dict[str, float]] = {
    "cps": {},
    "tof": {},
    "cps+tof": {},
    "cps_unnormalized": {"capture_point": 1e4},
}
"""Default ``standing_weights`` per sensor set (measured on both trajectory sets: issue-5 notes)."""

DODGE_SEEDS: dict[str, dict[str, float]] = {
    # knees bent, hips and ankles flexed by half as much: the pelvis drops about 0.1 m with the torso upright
    "crouch": {
        "left_hip_pitch_joint": -0.4, "right_hip_pitch_joint": -0.4,
        "left_knee_joint": 0.8, "right_knee_joint": 0.8,
        "left_ankle_pitch_joint": -0.4, "right_ankle_pitch_joint": -0.4,
    },
}  # fmt: skip
"""Named dodge seeds for ``AvoidMPC(dodge_seeds=...)``: offsets [rad] of joint position targets
from ``home``, by joint name (joints not named keep their home target)."""


def _check_iterations(name: str, value) -> int:
    """``value`` as an iteration count (an integer >= 1, not a bool); InvalidInputError naming ``name`` otherwise."""
    if isinstance(value, bool) or not (isinstance(value, numbers.Integral) and value >= 1):
        raise InvalidInputError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_weights(name: str, weights: Mapping[str, float] | None) -> dict[str, float]:
    """``weights`` as a dict of finite weights >= 0 by term name; InvalidInputError naming ``name`` otherwise."""
    out: dict[str, float] = {}
    for term, value in dict(weights or {}).items():
        if isinstance(value, bool) or not (isinstance(value, numbers.Real) and np.isfinite(value) and value >= 0):
            raise InvalidInputError(f"{name}[{term!r}] must be a finite weight >= 0, got {value!r}")
        out[str(term)] = float(value)
    return out


def _finite(solution: Solution) -> Solution:
    """``solution``, or SolverError where its targets or gains are not finite."""
    if not (np.all(np.isfinite(solution.us)) and np.all(np.isfinite(solution.K))):
        raise SolverError("non-finite plan")
    return solution


def knot_durations(horizon: float, dt: float, n_knots: int | None = None, fine_knots: int | None = None) -> np.ndarray:
    """Durations [s] of the knots of a horizon.

    ``n_knots`` None: ``floor(horizon / dt)`` knots of ``dt`` (the paper's uniform grid: 66 knots
    of 0.015 s for 1 s).
    Otherwise ``n_knots`` knots whose durations start at ``dt`` and grow geometrically,
    ``dt g^k``, with g >= 1 chosen so that they sum to ``horizon``: fine where the plan is
    applied and where a dodge happens, coarse at the far end.
    """
    if n_knots is None:
        T = int(np.floor(horizon / dt + 1e-9))  # noqa: N806
        if T < 1:
            raise InvalidInputError(f"horizon {horizon} s is shorter than one knot of {dt} s")
        return np.full(T, float(dt))
    n = int(n_knots)
    if n != n_knots or n < 1:
        raise InvalidInputError(f"n_knots must be a positive integer, got {n_knots!r}")
    if n * dt > horizon * (1.0 + 1e-9):
        raise InvalidInputError(f"{n} knots of at least dt = {dt} s exceed the horizon of {horizon} s")
    if fine_knots is not None:
        m = fine_knots
        if isinstance(m, bool) or not isinstance(m, numbers.Integral) or not 1 <= m < n:
            raise InvalidInputError(f"fine_knots must be an integer in [1, n_knots) = [1, {n}), got {fine_knots!r}")
        coarse = (horizon - m * dt) / (n - m)
        return np.r_[np.full(int(m), float(dt)), np.full(n - int(m), coarse)]
    if abs(n * dt - horizon) <= 1e-9 * horizon or n == 1:
        return np.full(n, horizon / n)
    k = np.arange(n)
    lo, hi = 1.0, 2.0
    while dt * np.sum(hi**k) < horizon:
        hi *= 2.0
    for _ in range(200):  # bisection on the growth factor (the sum is increasing in g)
        mid = 0.5 * (lo + hi)
        if dt * np.sum(mid**k) < horizon:
            lo = mid
        else:
            hi = mid
    d = dt * (0.5 * (lo + hi)) ** k
    return d * (horizon / d.sum())  # exact total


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


def _pd_torque_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int, name: str, rows, extra=None) -> SymbolicResidual:
    """A residual ``rows(tau_n, p)`` of the normalised PD torque tau_n = (Kp (u - q_j) - Kd v_j) / tau_max."""
    act = model.actuation
    features = [JointPositions("qj", robot.model), JointVelocities("vj", robot.model)]

    def expression(phi, p, u):
        return rows((p["kp"] * (u - phi["qj"]) - p["kd"] * phi["vj"]) / p["tau_max"], p)

    params = {"kp": act.kp, "kd": act.kd, "tau_max": robot.effort_limit, **(extra or {})}
    return SymbolicResidual(name, features, expression, params, ndx, nu, uses_u=True, cache_key=(name, robot.name))


def _effort_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int) -> SymbolicResidual:
    """PD torque over the effort limit, (Kp (u - q_j) - Kd v_j) / tau_max, per actuated joint."""
    return _pd_torque_residual(robot, model, ndx, nu, "effort", lambda tau, p: tau)


def _effort_limit_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int, margin: float) -> SymbolicResidual:
    """PD torque beyond (1 - margin) of the effort limit, both signs (2 nu; negative inside): ``±tau / tau_max - (1 - margin)``.

    MuJoCo clips the actuator force at the effort limit; the knot model does not. With the rectify
    norm this term is ~0 inside the limits and grows linearly beyond, so plans stay within what the
    actuators deliver at the planned states (the ankles saturate first when the plan leans far).
    """
    limit = {"limit": np.full(nu, 1.0 - margin)}
    return _pd_torque_residual(robot, model, ndx, nu, "effort_limit", lambda tau, p: ca.vertcat(tau - p["limit"], -tau - p["limit"]), limit)


class AvoidMPC:
    """Receding-horizon whole-body MPC for obstacle avoidance.

    Args:
        robot: the robot (:func:`wbc_avoid.load_h12`).
        sensors: "cps", "tof", "cps+tof" or "cps_unnormalized".
        sensing_range: r_max [m] of the avoidance costs.
        horizon: [s].
        dt: duration of the first knot [s] (of every knot with ``n_knots=None``).
        n_knots: None (default): ``floor(horizon / dt)`` knots of ``dt``, the paper's grid (66
            knots for 1 s). An integer: that many knots whose durations start at ``dt`` and grow
            geometrically to fill the horizon (:func:`knot_durations`); 24 knots cut the work
            per replan ~2.7x and stand 3 s, but dodge worse (issue-5 notes), so it is not the
            default.
        fine_knots: with ``n_knots``, the first ``fine_knots`` knots last ``dt`` and the others
            share the rest of the horizon equally (:func:`knot_durations`); None: geometric.
        replan_rate: [Hz]; between replans u_ff + K dx is applied.
        max_iter: solver iterations per replan (2: with 1 the plans near the obstacle stay
            under-converged; see ``contact_weight``).
        standing_iter: solver iterations of a replan that counts as standing (``standing_after``;
            with "reach", no knot has the predicted obstacle within reach, see
            ``avoidance_margin``), after the first plan. None (default): ``max_iter``. Such a
            replan solves the standing problem from the last plan shifted; 1 (with
            ``standing_after="reach"``) cut the wall time of dodged CPS 0.15 m episodes to
            0.64-0.74 (``benchmarks/replan_budget.py --against``) and gave 58 % / 55 % on the two
            100-trajectory sets against the default's 61 % / 54 %, but the unnormalized form lost
            8 episodes to falls and won none (23 % / 14 % against 26 % / 19 %): its recoveries
            after a dodge need the second iteration (``benchmarks/RESULTS.md``, session 11).
        standing_tol: with ``standing_iter``, give such a replan ``standing_iter`` iterations only
            when the last replan's stopping criterion (FDDP's, :attr:`Solution.stop`) was at most
            this; None (default): always. A robot recovering from a dodge keeps ``max_iter``.
        standing_weights: cost term name -> weight (before the dt scaling of running knots) at the
            replans where no avoidance term is on (as for ``standing_iter``): the recovery after a
            dodge, and the standing before an obstacle is near. At the other replans each term has
            its usual weight. ``capture_point`` may be named with ``capture_weight`` 0: the term is
            then built at its knots (``capture_after``) and counts only at those replans. Avoidance
            terms cannot be named (they are off there). None (default): :data:`STANDING_WEIGHTS`
            for the sensor set, ``{"capture_point": 1e4}`` for ``cps_unnormalized`` (its bowing
            dodges fall less: 35 % / 23 % on the two 100-trajectory sets against 26 % / 19 %,
            ``benchmarks/RESULTS.md``, session 12) and no change for the others; ``{}``: no change.
        standing_after: when a replan counts as standing for ``standing_iter`` and
            ``standing_weights``: "pass" (default) when no knot has the predicted obstacle within
            reach, and also once the obstacle is past its closest approach (its predicted distance
            to the observed base grows along the whole horizon), while the avoidance terms still
            count at the knots where it is in reach; "reach" only in the first case (the rule
            behind the session-11 ``standing_iter`` figures).
        time_budget: wall-clock seconds per replan (None: no budget).
        weights: "paper" (Table V) or "code" (the reference task file).
        bounded: keep the position targets inside the joint ranges and the effort bounds (box-FDDP;
            see :meth:`_effort_bounds`).
        effort_bounds: the effort part of the box. None (default): :data:`EFFORT_BOUNDS`, "none"
            for the normalised sensor sets and "contain" for ``cps_unnormalized``. "none": the
            joint ranges only, with the torque limits left to the ``effort_limit`` term. A box
            bounded at each replan's warm-start states keeps a replan's targets within tau_max / Kp
            of the last plan's (0.2 rad at the hips), so CPS plans that predicted a collision kept
            predicting it; without it CPS 0.15 m dodged 61 % / 54 % against 54 % / 50 % on the two
            trajectory sets, ToF 0.25 m 21 % / 17 % against 25 % / 11 %, while the unnormalized
            form got worse (1 / 42 against 7 / 42 on seed 1). "contain": the effort box
            q + (Kd v ± tau_max) / Kp at the warm start's states, widened where needed to hold the
            shifted plan's controls, so the box-FDDP clips nothing and the warm start keeps its
            dynamic consistency. "clip": the plain effort box; the solver clips the warm start into
            it, which opens gaps wherever the last dodge left them (seen up to 1.7 rad/s in joint
            velocity), and on seed-0 trajectory 1 every line-search trial of several consecutive
            replans was then rejected.
        obstacle_model: predictor of the obstacle (default ballistic).
        smooth: smooth variants of the avoidance terms.
        effort_weight: weight of an actuator-effort term ``(Kp (u - q_j) - Kd v_j) / tau_max``
            (quadratic). Not in the paper (0 gives the paper's cost): it keeps the targets
            near what the PD loop can track.
        contact_weight: weight of the contact wrench cone of both feet (rectify norm). Not in
            the paper (0 gives the paper's cost): it keeps the planned foot wrenches inside what
            the floor can deliver (no pulling, friction, centre of pressure in the sole). The
            defaults (1000, ``contact_smoothing`` 0.05, ``max_iter`` 2) against session 1's (100,
            0.01, 1): 42 % vs 24 % success on the 100 seed-0 trajectories (28 vs 54 hits), 28 %
            vs 17 % on the 100 of seed 1; the CoP limit must weigh more than a predicted hit, or
            the plan dodges by leaning past the toes and falls.
        warmup_iter: solver iterations of the standing plan :meth:`reset` solves and of the replan at
            which an obstacle first comes within reach (the dodge is found there; in a real-time
            run these iterations are charged like any replan's).
        avoidance_margin: avoidance terms are evaluated only at the knots where the predicted
            obstacle is within ``skin_reach + sensing_range + radius + avoidance_margin`` [m] of
            the base position of the warm start; elsewhere every sensor is out of range, so the
            terms are exactly zero and are switched off (no evaluation). The margin covers the
            base motion of one replan. None: always evaluate.
        reg_init: initial Levenberg–Marquardt regularisation of the solver at each replan.
        adaptive_line_search: start each replan's line search at twice the step accepted by the
            previous replan (capped at 1) instead of at 1: consecutive replans solve nearly the same
            problem, so the trials above that step are mostly rejected work.
        warm_start: how a replan starts from the last plan. "shift" (default on a uniform grid):
            the plan shifted by ``round(elapsed / dt)`` knots, its tail held. "interpolate"
            (default, and the only choice, on a geometric grid): controls and states resampled at
            the new knot times (:meth:`_warm_start`); the interpolated states do not follow the
            dynamics, so FDDP starts with gaps: on the paper's grid this made the robot fall after
            dodges that the shifted plan held (trajectories 4 and 5 of the seed-0 set). Rolling the
            resampled controls out from the observed state instead diverged (solver failures).
        feedback_gain: scale of the Riccati feedback applied between replans,
            ``u = u_ff + feedback_gain K (x ⊖ x_plan)``. Default 0: in closed loop with MuJoCo the
            full feedback (1.0) made the targets jitter (action magnitude ~0.3 per step) and the
            robot fall or get hit, while feed-forward only dodged (see the issue-5 notes).
        capture_weight: weight of the ``capture_point`` term (capture point outside the support
            rectangle of the soles, rectify norm; :func:`~wbc_avoid.costs.standing.capture_point_residual`)
            at the knots starting at or after ``capture_after`` [s] and at the terminal knot (0: every
            knot; the horizon: the terminal knot only, also where the knots end short of it);
            ``capture_margin`` [m] insets the rectangle. Not in the paper; 0 (default) leaves it out.
            Most failures of the defaults are falls 0.5-2.5 s after a dodge
            that left the capture point past the toes; on the first seed-0 trajectories the term
            turned falls into hits instead (weight 100: 4 successes / 10 hits / 2 falls in 16 vs
            5 / 6 / 5 without; weight 1000 from 0.5 s on: 5 / 12 / 2 in 19 vs 7 / 7 / 5), so it is
            opt-in.
        effort_limit_weight: weight of an ``effort_limit`` term, ``±tau / tau_max - (1 -
            effort_limit_margin)`` per joint with the rectify norm (MuJoCo clips the PD torque at
            the limit, the knot model does not). Not in the paper. None (default):
            :data:`EFFORT_LIMIT_WEIGHT` where ``effort_bounds`` resolves to "none", else 0 (left
            out). With the effort box on, 1000 did as the capture-point term (4 / 11 / 2 in the first
            17 seed-0 trajectories vs 5 / 7 / 5).
        tof_inside: what a ToF sensor inside the predicted obstacle reads
            (:class:`~wbc_avoid.costs.avoidance.AvoidanceConfig`): "signed" (default) its signed
            surface distance, "none" no hit (the task code: a predicted collision then costs
            nothing).
        cps_inside: the capacitance z = 1 / max(1 cm, d) below its floor (forms that use z:
            ``cps_unnormalized``): "linear" (default) its tangent continuation, growing with a
            predicted penetration, "floor" the task code's constant (no gradient there).
        weight_overrides: cost term name -> weight (before the dt scaling of running knots), for
            any term of the knots (standing, avoidance, effort, contact, ...); unknown names raise.
        clearance_weight: weight of a ``clearance`` term, ``clearance_margin - clearance`` [m] of
            every collision shape of the robot against the predicted obstacle sphere (coal; rectify
            norm), at the knots where the avoidance terms are on. Not in the paper, and not a skin
            reading: it sees the obstacle's true geometry against the whole body, so it is an
            oracle for diagnosis (how well the solver dodges when the cost sees every collision),
            not a sensor configuration. 0 (default) leaves it out.
        dodge_seeds: more starting points for the replan at which an obstacle first comes within
            reach (the first replan that switches an avoidance term on after one that had none on;
            with one launch at t = 0, the episode's first plan). Each seed is a target offset from
            ``home`` (a name of :data:`DODGE_SEEDS` or a mapping joint name -> offset [rad]) held
            over the horizon and rolled out from the observed state. That replan solves from its
            warm start and from each seed, ``dodge_iter`` iterations each (a ``time_budget`` is
            shared between them), and keeps the lowest-cost plan; ``stats()["dodge_starts"]``
            counts the starts kept. Why: the solver is local, and from home it can stay in the basin
            of a collision. On seed-0 trajectory 13 (CPS 0.15 m), after 30 iterations of a first
            plan started cold from home targets (before :meth:`reset` solved a standing plan;
            from that plan it clears by about 1 cm), the start from home keeps a torso collision
            (-2.0 cm, cost 2649) and the "crouch" seed finds a dodge of lower cost (+10.5 cm, 1095). But the cost reads only
            the skin: in closed loop (CPS 0.15 m) the crouch seed gave 6 wins and 3 losses on the
            first 40 seed-0 trajectories and 0 wins and 5 losses on the first 31 of seed 1, where
            crouches that take the torso sites out of the path bring the head sphere (no skin)
            into it (``benchmarks/RESULTS.md``). Not in the paper; () (default) leaves the first
            plan as it was.
        dodge_iter: solver iterations of each start at such a replan (>= 1).
        targets: how the plan's position targets reach the actuators between replans. "hold"
            (default): each knot's target held over its knot, as the knot model assumes; they jump
            at every knot boundary and at every replan. "smooth": linear between the knots'
            midpoints (each knot's mean target stays close to the planned one), and a new plan
            blended in from the one it replaces over the first knot's duration.
        pd_theta: where along a knot its implicit PD is evaluated, in [1/2, 1]
            (:class:`~wbc_avoid.dynamics.IntegratedActionModel`): 1 the end of the knot
            (backward Euler, under-predicts the servo response of light joints by 20-30 % at
            15 ms), 1/2 the trapezoidal rule (within a few per cent of MuJoCo,
            ``benchmarks/pd_step_fidelity.py``).
        skin_faults: build per-site skin-fault parameters into the avoidance terms
            (:class:`~wbc_avoid.costs.avoidance.AvoidanceConfig` ``faults``), so that
            :meth:`set_skin_faults` can give each episode its faults (the robustness figures'
            skin perturbations, :mod:`wbc_avoid.perturbation`). False (default): the nominal
            terms, which take no faults.
        compiled_costs: evaluate the running knots' costs as one CasADi function of the state
            per knot, mapped over the horizon (:mod:`wbc_avoid.costs.compiled_knot`; the
            features from symbolic kinematics instead of Pinocchio, the contact-force terms
            numerically): "vm" in CasADi's virtual machine, "c" C-compiled (gcc, cached on disk;
            the first build takes minutes). None (default): the numeric batch. Same plans up to
            rounding.
        lookahead: where a plan starts, for a planner whose plans act only after their compute
            time (:func:`~wbc_avoid.sim.run_episode` with ``realtime``). None (default): at the
            observation, as the synchronous loop applies it. A time c [s] >= 0: at the observation's
            time + c, from the state predicted there (the observed state rolled out under the
            applied plan's targets, which act until the new plan arrives, in steps of
            :attr:`PREDICT_DT`; c is rounded to a whole number of them), with the obstacle
            predicted from there on. "measured": c is the median wall time of this episode's last
            five replans (0 before the first).
    """

    def __init__(
        self,
        robot: Robot,
        sensors: str = "cps",
        sensing_range: float = 0.25,
        horizon: float = 1.0,
        dt: float = 0.015,
        n_knots: int | None = None,
        fine_knots: int | None = None,
        replan_rate: float = 50.0,
        max_iter: int = 2,
        standing_iter: int | None = None,
        standing_tol: float | None = None,
        time_budget: float | None = None,
        weights: str = "paper",
        bounded: bool = True,
        obstacle_model: ObstacleModel | None = None,
        smooth: bool = False,
        effort_weight: float = 10.0,
        contact_weight: float = 1000.0,
        contact_smoothing: float = 0.05,
        warmup_iter: int = 10,
        feedback_gain: float = 0.0,
        avoidance_margin: float | None = 0.3,
        reg_init: float = 0.0,
        warm_start: str | None = None,
        adaptive_line_search: bool = False,
        capture_weight: float = 0.0,
        capture_margin: float = 0.03,
        capture_after: float = 0.0,
        effort_limit_weight: float | None = None,
        effort_limit_margin: float = 0.1,
        weight_overrides: dict[str, float] | None = None,
        tof_inside: str = "signed",
        cps_inside: str = "linear",
        effort_bounds: str | None = None,
        pd_theta: float = 1.0,
        clearance_weight: float = 0.0,
        clearance_margin: float = 0.05,
        dodge_seeds: Sequence[str | Mapping[str, float]] = (),
        dodge_iter: int = 30,
        standing_weights: Mapping[str, float] | None = None,
        standing_after: str = "pass",
        targets: str = "hold",
        skin_faults: bool = False,
        compiled_costs: str | None = None,
        lookahead: float | str | None = None,
    ) -> None:
        if sensors not in SENSOR_SETS:
            raise InvalidInputError(f"unknown sensor set {sensors!r}; choose from {SENSOR_SETS}")
        for name, value in (("sensing_range", sensing_range), ("horizon", horizon), ("dt", dt), ("replan_rate", replan_rate)):
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (np.isfinite(value) and value > 0):
                raise InvalidInputError(f"{name} must be a positive finite number, got {value!r}")
        max_iter = _check_iterations("max_iter", max_iter)
        warmup_iter = _check_iterations("warmup_iter", warmup_iter)
        if not isinstance(skin_faults, bool):
            raise InvalidInputError(f"skin_faults must be True or False, got {skin_faults!r}")
        if targets not in ("hold", "smooth"):
            raise InvalidInputError(f"targets must be 'hold' or 'smooth', got {targets!r}")
        if compiled_costs not in (None, "vm", "c"):
            raise InvalidInputError(f"compiled_costs must be None, 'vm' or 'c', got {compiled_costs!r}")
        self.compiled_costs = compiled_costs
        if not (lookahead is None or lookahead == "measured"):
            is_time = isinstance(lookahead, numbers.Real) and not isinstance(lookahead, bool)
            if not (is_time and np.isfinite(lookahead) and 0 <= lookahead <= horizon):
                raise InvalidInputError(f"lookahead must be None, 'measured' or a time in [0, horizon] s, got {lookahead!r}")
            lookahead = float(lookahead)
        self.lookahead = lookahead
        if standing_iter is not None:
            _check_iterations("standing_iter", standing_iter)
        if effort_bounds is None:
            effort_bounds = EFFORT_BOUNDS[sensors]
        if effort_limit_weight is None:
            effort_limit_weight = EFFORT_LIMIT_WEIGHT if effort_bounds == "none" else 0.0
        self.robot = robot
        self.sensors, self.sensing_range = sensors, float(sensing_range)
        self.dt, self.horizon = float(dt), float(horizon)
        if fine_knots is not None and n_knots is None:
            raise InvalidInputError(f"fine_knots={fine_knots!r} needs n_knots (the fine knots and the coarse ones in all)")
        self.knot_dts = knot_durations(self.horizon, self.dt, n_knots, fine_knots)
        self.T = len(self.knot_dts)
        if avoidance_margin is not None and not (np.isfinite(avoidance_margin) and avoidance_margin >= 0):
            raise InvalidInputError(f"avoidance_margin must be >= 0 m or None, got {avoidance_margin}")
        self.avoidance_margin = avoidance_margin
        uniform = bool(np.all(self.knot_dts == self.knot_dts[0]))
        warm_start = ("shift" if uniform else "interpolate") if warm_start is None else warm_start
        if warm_start not in ("shift", "interpolate"):
            raise InvalidInputError(f"warm_start must be 'shift' or 'interpolate', got {warm_start!r}")
        if warm_start == "shift" and not uniform:
            raise InvalidInputError("warm_start='shift' needs knots of equal duration (n_knots=None)")
        self.warm_start = warm_start
        self.adaptive_line_search = bool(adaptive_line_search)
        self.replan_period = 1.0 / replan_rate
        self.max_iter, self.time_budget = int(max_iter), time_budget
        self.standing_iter = self.max_iter if standing_iter is None else int(standing_iter)
        if standing_tol is not None and not (np.isfinite(standing_tol) and standing_tol >= 0):
            raise InvalidInputError(f"standing_tol must be >= 0 or None, got {standing_tol!r}")
        self.standing_tol = None if standing_tol is None else float(standing_tol)
        self._last_stop = np.inf
        self.obstacle_model = obstacle_model or BallisticObstacle()
        self.config = AvoidanceConfig(
            sensors=sensors,
            sensing_range=sensing_range,
            weights=weights,
            smooth=smooth,
            tof_inside=tof_inside,
            cps_inside=cps_inside,
            faults=skin_faults,
        )
        self.weights = weights
        if effort_weight < 0 or not np.isfinite(effort_weight):
            raise InvalidInputError(f"effort_weight must be >= 0, got {effort_weight}")
        self.effort_weight = float(effort_weight)
        if contact_weight < 0 or not np.isfinite(contact_weight):
            raise InvalidInputError(f"contact_weight must be >= 0, got {contact_weight}")
        self.contact_weight = float(contact_weight)
        if not (np.isfinite(contact_smoothing) and contact_smoothing > 0):
            raise InvalidInputError(f"contact_smoothing must be > 0, got {contact_smoothing}")
        self.contact_smoothing = float(contact_smoothing)
        self.warmup_iter = int(warmup_iter)
        if not (np.isfinite(feedback_gain) and 0.0 <= feedback_gain <= 1.0):
            raise InvalidInputError(f"feedback_gain must be in [0, 1], got {feedback_gain}")
        self.feedback_gain = float(feedback_gain)
        if not (np.isfinite(capture_weight) and capture_weight >= 0):
            raise InvalidInputError(f"capture_weight must be >= 0, got {capture_weight}")
        self.capture_weight, self.capture_margin = float(capture_weight), float(capture_margin)
        if not (np.isfinite(capture_after) and 0.0 <= capture_after <= horizon):
            raise InvalidInputError(f"capture_after must be in [0, horizon] s, got {capture_after}")
        self.capture_after = float(capture_after)
        if not (np.isfinite(effort_limit_weight) and effort_limit_weight >= 0):
            raise InvalidInputError(f"effort_limit_weight must be >= 0, got {effort_limit_weight}")
        if not (np.isfinite(effort_limit_margin) and 0.0 <= effort_limit_margin < 1.0):
            raise InvalidInputError(f"effort_limit_margin must be in [0, 1), got {effort_limit_margin}")
        self.effort_limit_weight, self.effort_limit_margin = float(effort_limit_weight), float(effort_limit_margin)
        self.pd_theta = float(pd_theta)  # checked by the knots built below
        if not (np.isfinite(clearance_weight) and clearance_weight >= 0):
            raise InvalidInputError(f"clearance_weight must be >= 0, got {clearance_weight}")
        if not (np.isfinite(clearance_margin) and clearance_margin >= 0):
            raise InvalidInputError(f"clearance_margin must be a distance >= 0 in m, got {clearance_margin}")
        self.clearance_weight, self.clearance_margin = float(clearance_weight), float(clearance_margin)
        self.weight_overrides = _check_weights("weight_overrides", weight_overrides)
        if standing_weights is None:
            standing_weights = STANDING_WEIGHTS[sensors]
        self.standing_weights = _check_weights("standing_weights", standing_weights)
        if standing_after not in ("reach", "pass"):
            raise InvalidInputError(f"standing_after must be 'reach' or 'pass', got {standing_after!r}")
        self.standing_after = standing_after

        starts = np.r_[0.0, np.cumsum(self.knot_dts)]
        knots = [self._knot(terminal=False, dt=h, start=t) for h, t in zip(self.knot_dts, starts, strict=False)]
        knots.append(self._knot(terminal=True, dt=self.knot_dts[-1], start=starts[-1]))
        self.running = [model for model, _ in knots[:-1]]
        self.terminal = knots[-1][0]
        self.avoidance = [terms for _, terms in knots]  # per knot, for the obstacle prediction
        x0 = np.r_[robot.q_home, np.zeros(robot.nv)]
        self.problem = ShootingProblem(x0, self.running, self.terminal)
        self.solver = (SolverBoxFDDP if bounded else SolverFDDP)(self.problem, reg_init=reg_init)
        self.state = self.terminal.state
        self.knot_times = np.r_[0.0, np.cumsum(self.knot_dts)]
        self._avoid_names = [[t.name for t in terms] for terms in self.avoidance]
        known = set(self.terminal.costs.terms).union(*(m.costs.terms for m in self.running))
        unknown = sorted(set(self.weight_overrides) - known)
        if unknown:
            raise InvalidInputError(f"weight_overrides: unknown cost terms {unknown}; terms: {sorted(known)}")
        avoid_names = set().union(*self._avoid_names)
        unknown = sorted(set(self.standing_weights) - (known - avoid_names))
        if unknown:
            raise InvalidInputError(f"standing_weights: {unknown} are not standing-time cost terms; terms: {sorted(known - avoid_names)}")
        self._costs = [m.costs for m in self.running] + [self.terminal.costs]
        # per knot, (weight, active) of each term standing_weights names: at the other replans, and at the standing ones
        scales = [h / self.dt for h in self.knot_dts] + [1.0]
        self._weight_modes = [
            {
                name: ((c[name].weight, c[name].active), (value * scale, value > 0.0))
                for name, value in self.standing_weights.items()
                if name in c
            }
            for c, scale in zip(self._costs, scales, strict=True)
        ]
        self._standing_mode = False
        self._reach = skin_reach(robot) + self.sensing_range + self.config_radius
        self.u_home = np.array(robot.u_home)
        act = self.running[0].actuation
        self._kp, self._kd, self._effort = np.array(act.kp), np.array(act.kd), np.array(robot.effort_limit)
        self._joint_lb = np.array(self.problem.u_lb[0])
        self._joint_ub = np.array(self.problem.u_ub[0])
        self.bounded = bounded
        if effort_bounds not in ("contain", "clip", "none"):
            raise InvalidInputError(f"effort_bounds must be 'contain', 'clip' or 'none', got {effort_bounds!r}")
        self.effort_bounds = effort_bounds
        self.dodge_seeds = self._dodge_offsets(dodge_seeds)
        self.dodge_iter = _check_iterations("dodge_iter", dodge_iter)
        self._avoid_was_on = False
        self._ready = False  # reset() starts an episode
        self.stats_ = MPCStats()
        self._plan: Plan | None = None  # the last solved plan (warm starts)
        self._applied: Plan | None = None  # the plan control() follows
        self._previous: Plan | None = None  # the plan it replaced (targets="smooth" blends from it)
        self._applied_at: float | None = None  # the first tick [s] the applied plan acted at
        self.targets = targets
        self._knot_mids = self.knot_times[:-1] + 0.5 * self.knot_dts
        self._alphas = self.solver.alphas  # the full line-search schedule
        self._last_step = 0.0
        self._next_replan = 0.0
        self._predictor = None
        if lookahead is not None:  # the step model of the state prediction: no costs
            self._predictor = IntegratedActionModel.from_robot(self.robot, dt=self.PREDICT_DT, actuation="pd", pd_theta=self.pd_theta)
            self._predictor_data = self._predictor.create_data()

    # ------------------------------------------------------------------ building
    config_radius = 0.15
    """Obstacle radius [m] the avoidance terms assume (the paper's 30 cm sphere)."""
    PREDICT_DT = 0.004
    """Step [s] of the state prediction over ``lookahead`` (two of the simulator's 2 ms steps)."""

    def _dodge_offsets(self, seeds) -> dict[str, np.ndarray]:
        """Seed name -> offset (nu,) of the targets from home, checked against the joint ranges."""
        if isinstance(seeds, str | Mapping):
            raise InvalidInputError(f"dodge_seeds must be a list of seeds (names or mappings), got {seeds!r}")
        names = list(self.robot.joint_names)
        out: dict[str, np.ndarray] = {}
        for k, seed in enumerate(seeds):
            if isinstance(seed, str):
                if seed not in DODGE_SEEDS:
                    raise InvalidInputError(f"unknown dodge seed {seed!r}; named seeds: {sorted(DODGE_SEEDS)}")
                name, joints = seed, DODGE_SEEDS[seed]
            elif isinstance(seed, Mapping):
                name, joints = f"seed {k}", seed
            else:
                raise InvalidInputError(f"a dodge seed is a name or a mapping joint -> offset [rad], got {seed!r}")
            if name in out:
                raise InvalidInputError(f"dodge seed {name!r} is listed twice")
            offset = np.zeros(len(names))
            for joint, value in joints.items():
                if joint not in names:
                    raise InvalidInputError(f"dodge seed {name!r}: unknown actuated joint {joint!r}")
                if isinstance(value, bool) or not (isinstance(value, numbers.Real) and np.isfinite(value)):
                    raise InvalidInputError(f"dodge seed {name!r}: offset of {joint} must be a finite angle in rad, got {value!r}")
                offset[names.index(joint)] = float(value)
            target = self.u_home + offset
            outside = [names[i] for i in np.flatnonzero((target < self._joint_lb) | (target > self._joint_ub))]
            if outside:
                raise InvalidInputError(f"dodge seed {name!r}: home + offset leaves the joint range of {outside}")
            out[name] = offset
        return out

    def _knot(self, terminal: bool, dt: float, start: float) -> tuple[IntegratedActionModel, list]:
        model = IntegratedActionModel.from_robot(self.robot, dt=dt, actuation="pd", pd_theta=self.pd_theta)
        ndx, nu = model.state.ndx, model.nu
        costs = CostSum(model.state, nu, terminal=terminal, compiled=None if terminal else self.compiled_costs)
        # the terminal knot is the horizon's end, at or after every capture_after in [0, horizon]
        # (its start, T dt, falls short of the horizon when dt does not divide it: 0.99 s for 1 s)
        capture = self.capture_weight if terminal or start >= self.capture_after - 1e-9 else 0.0
        # a capture term only the standing replans weigh is built with a placeholder weight, then off
        standing_capture = capture == 0.0 and "capture_point" in self.standing_weights and (terminal or start >= self.capture_after - 1e-9)
        extra = {"capture_weight": 1.0 if standing_capture else capture, "capture_margin": self.capture_margin}
        for term in standing_terms(self.robot, ndx, nu, weights=self.weights, **extra):
            if terminal and term.residual.uses_u:
                continue
            costs.add(term)
        if self.effort_weight > 0 and not terminal:
            costs.add(CostTerm("effort", _effort_residual(self.robot, model, ndx, nu), Norm(NormKind.QUADRATIC), self.effort_weight))
        if self.effort_limit_weight > 0 and not terminal:
            residual = _effort_limit_residual(self.robot, model, ndx, nu, self.effort_limit_margin)
            costs.add(CostTerm("effort_limit", residual, Norm(NormKind.RECTIFY, p=0.01), self.effort_limit_weight))
        if self.contact_weight > 0 and not terminal:
            for term in contact_terms(self.robot, ndx, nu, weight=self.contact_weight, p=self.contact_smoothing):
                costs.add(term)
        avoid = avoidance_terms(self.robot, self.config, ndx, nu, obstacle_radius=self.config_radius)
        if self.clearance_weight > 0:
            residual = ClearanceResidual(self.robot, nu, d_safe=self.clearance_margin, obstacle_radius=self.config_radius)
            avoid.append(CostTerm("clearance", residual, Norm(NormKind.RECTIFY, p=0.01), self.clearance_weight))
        for term in avoid:
            costs.add(term)
        for name, value in self.weight_overrides.items():
            if name in costs:
                costs.set_weight(name, value)
        if standing_capture:
            costs.set_weight("capture_point", 0.0)
            costs.set_active("capture_point", False)
        if not terminal:
            # Running costs are a Riemann sum over the horizon: a knot of duration dt_k counts
            # dt_k / dt times a knot of dt (1 on the paper's uniform grid), so coarse far knots
            # keep their share of the future.
            scale = dt / self.dt
            for name, term in costs.terms.items():
                costs.set_weight(name, term.weight * scale)
        model.costs = costs
        return model, avoid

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
        if not self.config.faults:
            if faults is not None and not faults.is_identity():
                raise InvalidInputError("AvoidMPC: skin faults need AvoidMPC(skin_faults=True)")
            return
        faults = faults or SkinFaults.identity(n_cps, n_tof)
        for terms in self.avoidance:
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
        self._last_step = 0.0
        self._last_stop = np.inf
        self._avoid_was_on = False
        self._ready = False
        x = self._checked_state(observation)
        self._ready = True
        self.problem.set_x0(x)
        self.problem.xs[:] = x
        self.problem.us[:] = self.u_home
        if self.bounded:
            self._effort_bounds()
        far = np.tile(x[:3] + np.array([0.0, 0.0, 1e3]), (self.T + 1, 1))  # 1 km above: out of every sensor's range
        for terms, p_obs in zip(self.avoidance, far, strict=True):
            set_obstacle(terms, p_obs)
        self._select_avoidance(far)
        self._set_standing_mode(True)
        self.solver.alphas = self._alphas
        start = time.perf_counter()
        try:
            solution = _finite(self.solver.solve(max_iter=self.warmup_iter, time_budget=None))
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
        if isinstance(time, bool) or not (isinstance(time, numbers.Real) and np.isfinite(time)):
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
        start = time.perf_counter()
        solved = self._replan(observation, x)
        self.stats_.plan_times.append(time.perf_counter() - start)
        self._next_replan += self.replan_period
        if self._next_replan <= observation.time + 1e-12:
            self._next_replan = observation.time + self.replan_period
        return self._plan if solved else None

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
        """The state ``duration`` [s] after ``x`` observed at ``t`` [s], under the applied plan's
        targets (home before any plan), in :attr:`PREDICT_DT` steps of the knot model; ``x`` itself
        where the prediction is not finite."""
        model, data = self._predictor, self._predictor_data
        xk = x
        for i in range(int(round(duration / self.PREDICT_DT))):
            tk = t + i * self.PREDICT_DT
            u = self.u_home if self._applied is None else self._plan_targets(self._applied, tk, xk, count=False)
            model.calc_dynamics(data, xk, u)
            xk = data.xnext.copy()
        return xk if np.all(np.isfinite(xk)) else x

    def _replan(self, observation: Observation, x: np.ndarray) -> bool:
        """Solve from the observation (warm start, bounds, obstacle, gating); True when a plan was stored."""
        ahead = self._lookahead_time()
        t_plan = observation.time + ahead
        if ahead > 0.0:
            x = self._predict(observation.time, x, ahead)
        self.problem.set_x0(x)  # invalidates the problem's evaluations: the warm start below writes xs/us in place
        if self._plan is not None:
            elapsed = t_plan - self._plan.time
            if self.warm_start == "shift":
                # the stored trajectory is the last solution: shift it by the elapsed knots
                self.problem.shift(min(int(round(elapsed / self.dt)), self.T))
            else:
                self.problem.xs[:], self.problem.us[:] = self._warm_start(elapsed)
        if self.bounded:
            self._effort_bounds()
        obstacle = self.obstacle_model.predict(observation, ahead + self.knot_times)
        for terms, p_obs in zip(self.avoidance, obstacle, strict=True):
            set_obstacle(terms, p_obs)
        on = self._select_avoidance(obstacle)
        fresh, self._avoid_was_on = on and not self._avoid_was_on, on
        standing = not on or (self.standing_after == "pass" and bool(np.all(np.diff(np.linalg.norm(obstacle - x[:3], axis=1)) > 0.0)))
        self._set_standing_mode(standing)
        start = time.perf_counter()
        if self._plan is None or fresh:
            # a cold start, or the replan at which an obstacle first comes within reach
            iterations = max(self.max_iter, self.warmup_iter)
        else:
            settled = self.standing_tol is None or self._last_stop <= self.standing_tol
            iterations = self.standing_iter if standing and settled else self.max_iter
        if self.adaptive_line_search:
            first = 1.0 if self._plan is None or self._last_step <= 0.0 else min(1.0, 2.0 * self._last_step)
            self.solver.alphas = tuple(a for a in self._alphas if a <= first + 1e-12) or self._alphas[-1:]
        try:
            if fresh and self.dodge_seeds:
                solution = self._solve_from_starts(obstacle)
            else:
                solution = self.solver.solve(max_iter=iterations, time_budget=self.time_budget)
            _finite(solution)
        except SolverError as exc:
            self._failed(exc, x)
            if fresh:
                self._avoid_was_on = False  # the obstacle's first plan failed: the next replan is its first again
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

    def _failed(self, exc: SolverError, x: np.ndarray) -> None:
        """Count a failed solve; the next replan restarts from home targets at ``x`` and iterates
        ``max_iter`` times (not settled), while the applied plan keeps acting."""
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

    def _solve_from_starts(self, obstacle: np.ndarray) -> Solution:
        """The lowest-cost plan from the warm start and from each dodge seed (see ``dodge_seeds``).

        Each start gets its own effort box and avoidance gating (both read the start's states),
        ``dodge_iter`` iterations and an equal share of ``time_budget``; a start whose solve fails
        is skipped. The iterations of the starts not kept are counted here (the caller counts the
        kept one's). Leaves the kept plan and its box in the problem (the plan stores the box; the
        next replan gates the avoidance terms again)."""
        p = self.problem
        warm_xs, warm_us = p.xs.copy(), p.us.copy()
        budget = None if self.time_budget is None else self.time_budget / (1 + len(self.dodge_seeds))
        kept: tuple[Solution, str, np.ndarray, np.ndarray] | None = None
        spent, errors = 0, []
        for name, offset in (("warm start", None), *self.dodge_seeds.items()):
            if offset is None:
                p.xs[:], p.us[:] = warm_xs, warm_us
            else:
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
            elif kept is None or solution.cost < kept[0].cost:
                kept = (solution, name, p.u_lb.copy(), p.u_ub.copy())
        if kept is None:
            raise SolverError("every start of the dodge replan failed: " + "; ".join(errors)[:180])
        solution, name, lb, ub = kept
        p.xs[:], p.us[:] = solution.xs, solution.us
        p.u_lb[:], p.u_ub[:] = lb, ub
        self.stats_.iterations += spent - solution.iterations
        self.stats_.dodge_starts[name] = self.stats_.dodge_starts.get(name, 0) + 1
        return solution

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
        plan = self._applied
        if plan is None:
            return self.u_home.copy()
        u = self._plan_targets(plan, t, x)
        if self.targets == "smooth" and self._previous is not None:
            if self._applied_at is None:
                self._applied_at = t  # the first tick the plan acts at
            blend = (t - self._applied_at) / self.knot_dts[0]
            if blend < 1.0:
                u = (1.0 - blend) * self._plan_targets(self._previous, t, x) + blend * u
        if not np.all(np.isfinite(u)):
            self.stats_.failures += 1
            return self.u_home.copy()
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
