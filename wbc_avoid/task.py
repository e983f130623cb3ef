"""The knots of :class:`~wbc_avoid.mpc.AvoidMPC`: each a knot model (two 6D foot contacts, the
PD position actuators treated implicitly, semi-implicit Euler over its duration [s]) with the
cost terms a :class:`~wbc_avoid.config.MPCConfig` asks for: the standing terms of Table V, the
actuator-effort terms, the contact wrench cone and the avoidance terms of the sensor set.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .config import MPCConfig
from .costs import OBSTACLE, CostConfigError, CostSum, CostTerm, LinearStateResidual, Norm, NormKind
from .costs.avoidance import AvoidanceConfig, avoidance_terms
from .costs.contact_costs import contact_terms
from .costs.features import JointPositions, JointVelocities
from .costs.safety import ClearanceResidual
from .costs.standing import standing_terms
from .costs.swing import swing_term
from .costs.symbolic import SymbolicResidual
from .dynamics import IntegratedActionModel
from .errors import InvalidInputError
from .robot import Robot
from .solvers import ShootingProblem, SolverFDDP

__all__ = ["TAIL_ITERATIONS", "effort_limit_residual", "effort_residual", "knot_model", "running_weight_scale", "tail_value_term"]

TAIL_ITERATIONS = 10
"""FDDP iterations of the standing problem whose value :func:`tail_value_term` takes."""


def _pd_torque_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int, name: str, rows, extra=None) -> SymbolicResidual:
    """A residual ``rows(tau_n, p)`` of the normalised PD torque tau_n = (Kp (u - q_j) - Kd v_j) / tau_max."""
    act = model.actuation
    features = [JointPositions("qj", robot.model), JointVelocities("vj", robot.model)]

    def expression(phi, p, u):
        return rows((p["kp"] * (u - phi["qj"]) - p["kd"] * phi["vj"]) / p["tau_max"], p)

    params = {"kp": act.kp, "kd": act.kd, "tau_max": robot.effort_limit, **(extra or {})}
    return SymbolicResidual(name, features, expression, params, ndx, nu, uses_u=True, cache_key=(name, robot.name))


def effort_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int) -> SymbolicResidual:
    """PD torque over the effort limit, (Kp (u - q_j) - Kd v_j) / tau_max, per actuated joint."""
    return _pd_torque_residual(robot, model, ndx, nu, "effort", lambda tau, p: tau)


def effort_limit_residual(robot: Robot, model: IntegratedActionModel, ndx: int, nu: int, margin: float) -> SymbolicResidual:
    """PD torque beyond (1 - margin) of the effort limit, both signs (2 nu; negative inside): ``±tau / tau_max - (1 - margin)``.

    MuJoCo clips the actuator force at the effort limit; the knot model does not. With the rectify
    norm this term is ~0 inside the limits and grows linearly beyond, so plans stay within what the
    actuators deliver at the planned states (the ankles saturate first when the plan leans far).
    """
    limit = {"limit": np.full(nu, 1.0 - margin)}
    return _pd_torque_residual(robot, model, ndx, nu, "effort_limit", lambda tau, p: ca.vertcat(tau - p["limit"], -tau - p["limit"]), limit)


def running_weight_scale(config: MPCConfig, dt: float) -> float:
    """How many knots of ``config.transcription.dt`` a running knot of ``dt`` [s] counts for (its
    weights' factor: the running costs are a Riemann sum over the horizon)."""
    return dt / config.transcription.dt


def knot_model(
    robot: Robot,
    config: MPCConfig,
    avoidance: AvoidanceConfig,
    *,
    terminal: bool,
    dt: float,
    start: float,
    obstacle_radius: float,
    stance: str | None = None,
    swing: str | None = None,
) -> tuple[IntegratedActionModel, list[CostTerm]]:
    """A knot of ``dt`` [s] starting ``start`` [s] into the horizon (the terminal knot with
    ``terminal``) with its costs, and the knot's avoidance terms (the ones that read the
    obstacle, whose centre is predicted per knot; ``obstacle_radius`` [m] the sphere they assume).
    Running weights count ``dt / config.transcription.dt`` times (a Riemann sum over the horizon).

    Contacts: both soles, or with ``stance`` (a sole of ``robot.foot_frames``) that sole alone,
    whose standing terms are those of single support (:func:`~wbc_avoid.costs.standing.standing_terms`
    ``support``) and whose wrench cone is the stance sole's. ``swing`` adds the ``swing_foot``
    term of that sole (:func:`~wbc_avoid.costs.swing.swing_term`, weight ``swing_weight``): the
    swinging sole of single support, or the sole landing at a knot on both soles."""
    feet = tuple(robot.foot_frames)
    if stance is not None and stance not in feet:
        raise InvalidInputError(f"knot_model: stance must be None or one of {list(feet)}, got {stance!r}")
    if swing is not None and (swing not in feet or swing == stance):
        raise InvalidInputError(f"knot_model: swing must be None or a sole of {list(feet)} other than the stance, got {swing!r}")
    if stance is not None and swing is None:
        raise InvalidInputError("knot_model: a knot in single support needs its swinging sole (swing)")
    contacts = feet if stance is None else (stance,)
    model = IntegratedActionModel.from_robot(robot, contacts, dt=dt, actuation="pd", pd_theta=config.transcription.pd_theta)
    ndx, nu = model.state.ndx, model.nu
    c = config.costs
    costs = CostSum(model.state, nu, terminal=terminal, compiled=None if terminal else c.compiled_costs)
    # the terminal knot is the horizon's end, at or after every capture_after in [0, horizon]
    # (its start, T dt, falls short of the horizon when dt does not divide it: 0.99 s for 1 s)
    capture = c.capture_weight if terminal or start >= c.capture_after - 1e-9 else 0.0
    # a capture term only the standing replans weigh is built with a placeholder weight, then off
    standing_capture = capture == 0.0 and "capture_point" in c.standing_weights and (terminal or start >= c.capture_after - 1e-9)
    extra = {"capture_weight": 1.0 if standing_capture else capture, "capture_margin": c.capture_margin, "support": stance}
    for term in standing_terms(robot, ndx, nu, weights=c.weights, **extra):
        if terminal and term.residual.uses_u:
            continue
        costs.add(term)
    if c.effort_weight > 0 and not terminal:
        costs.add(CostTerm("effort", effort_residual(robot, model, ndx, nu), Norm(NormKind.QUADRATIC), c.effort_weight))
    if c.effort_limit_weight > 0 and not terminal:
        residual = effort_limit_residual(robot, model, ndx, nu, c.effort_limit_margin)
        costs.add(CostTerm("effort_limit", residual, Norm(NormKind.RECTIFY, p=0.01), c.effort_limit_weight))
    if c.contact_weight > 0 and not terminal:
        for term in contact_terms(robot, ndx, nu, weight=c.contact_weight, p=c.contact_smoothing, frames=contacts):
            costs.add(term)
    if swing is not None:
        costs.add(swing_term(robot, swing, ndx, nu, weight=c.swing_weight, velocity_scale=c.swing_velocity_scale))
    avoid = avoidance_terms(robot, avoidance, ndx, nu, obstacle_radius=obstacle_radius)
    if c.clearance_weight > 0:
        residual = ClearanceResidual(robot, nu, d_safe=c.clearance_margin, obstacle_radius=obstacle_radius)
        avoid.append(CostTerm("clearance", residual, Norm(NormKind.RECTIFY, p=0.01), c.clearance_weight))
    for term in avoid:
        costs.add(term)
    if terminal and c.tail_value > 0:
        costs.add(tail_value_term(robot, config, avoidance, obstacle_radius))
    for name, value in c.weight_overrides.items():
        if name in costs:
            costs.set_weight(name, value)
    if standing_capture:
        costs.set_weight("capture_point", 0.0)
        costs.set_active("capture_point", False)
    if not terminal:
        # Running costs are a Riemann sum over the horizon: a knot of duration dt_k counts
        # dt_k / dt times a knot of dt (1 on the paper's uniform grid), so coarse far knots
        # keep their share of the future.
        scale = running_weight_scale(config, dt)
        for name, term in costs.terms.items():
            costs.set_weight(name, term.weight * scale)
    model.costs = costs
    return model, avoid


def tail_value_term(robot: Robot, config: MPCConfig, avoidance: AvoidanceConfig, obstacle_radius: float) -> CostTerm:
    """The ``tail_value`` term of the terminal knot (``config.costs.tail_value`` > 0 seconds).

    The standing problem from home, x_home = (q_home, 0), is ``tail_value`` seconds of running
    knots of ``config.transcription.dt`` (the costs of the horizon's end: its ``capture_after``
    rule, the avoidance terms with the obstacle out of reach) and the terminal knot. It is solved
    from home targets by :data:`TAIL_ITERATIONS` FDDP iterations; a Riccati sweep at the solution
    gives the value's Hessian Vxx and gradient Vx at x_home (the same backward pass the replans
    use). The term is ``0.5 dxᵀ Vxx dx`` (:meth:`LinearStateResidual.from_value`, quadratic
    norm, weight 1), dx = x ⊖ x_home: an LQR terminal cost about home, truncated at
    ``tail_value`` seconds (the gradient Vx is left out, see the code).

    Limits: it is built with the usual weights, so at the replans that use ``standing_weights``
    it is the usual tail's value; and the horizon's last state counts in both the terminal knot's
    own terms and the tail's first knot (one knot's costs against ``tail_value / dt`` of them).
    """
    dt, duration = config.transcription.dt, config.costs.tail_value
    where = f"MPCConfig.costs.tail_value = {duration!r}"
    if not duration >= dt:  # the configuration refuses 0 < tail_value < dt; 0 means no term
        raise InvalidInputError(f"{where}: tail_value_term needs a tail of at least one knot (dt = {dt!r} s)")
    n = round(duration / dt)
    flat = config.with_options(tail_value=0.0)
    start = config.transcription.horizon
    model, _ = knot_model(robot, flat, avoidance, terminal=False, dt=dt, start=start, obstacle_radius=obstacle_radius)
    end, _ = knot_model(robot, flat, avoidance, terminal=True, dt=dt, start=start + n * dt, obstacle_radius=obstacle_radius)
    x_home = np.r_[robot.q_home, np.zeros(robot.nv)]
    far = x_home[:3] + np.array([0.0, 0.0, 1e3])  # 1 km above: out of every sensor's range
    problem = ShootingProblem(x_home, [model] * n, end)
    problem.set_knot_parameter(OBSTACLE, np.tile(far, (n + 1, 1)))
    solver = SolverFDDP(problem, reg_init=config.solver.reg_init)
    solver.solve(np.tile(x_home, (n + 1, 1)), np.tile(robot.u_home, (n, 1)), max_iter=TAIL_ITERATIONS)
    problem.calc_diff()
    if solver.backward_pass(0.0) is not None:
        raise InvalidInputError(f"{where}: the standing tail's Riccati sweep met a Quu that is not positive definite")
    V = solver.V[0]  # noqa: N806  [[c, Vxᵀ], [Vx, Vxx]]
    # The quadratic part only: the gradient at home is not zero (the standing solution from home
    # moves a little), and along Vxx's weak directions (eigenvalues down to 1e-3) it puts the
    # model's minimum far from home (knees bent 0.5 rad, velocities of norm 15): measured, a
    # 0.5 s horizon with it drifted sideways and fell 17 of the first 30 seed-0 launches.
    try:
        residual = LinearStateResidual.from_value(model.state, x_home, V[1:, 1:], np.zeros(model.state.ndx), model.nu)
    except CostConfigError as exc:
        raise InvalidInputError(f"{where}: the standing tail's value is not a convex quadratic ({exc})") from None
    return CostTerm("tail_value", residual, Norm(NormKind.QUADRATIC), 1.0)
