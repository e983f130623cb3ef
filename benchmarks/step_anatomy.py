"""Why a replan's line search backtracks: the cost along the solver's step against its quadratic model.

Runs AvoidMPC in closed loop on one trajectory. At each backward pass of the replans (every
``--every``-th one, at most ``--reports`` of those whose line search then needed at least
``--min-trials`` trials), before the line search, it takes the solver's step direction (the
linear rollout of the new gains from the gaps, the α = 1 step) and measures:

* the quadratic model ``ΔJ(α) = α g + ½ α² h`` the line search accepts against
  (:meth:`SolverFDDP.expected_model`), and the true cost of the rollouts at the step lengths of
  the line search;
* the true slope and curvature of the cost along the step at α = 0 (central differences of the
  rollout's cost at ``±eps``, one-sided at 0, 1 eps and 2 eps: the rollout is defined for α ≥ 0),
  per cost term, against each term's share of ``g`` and ``h`` (the model with the term switched
  off at every knot, then on again, at the same iterate and direction).

Without a box on the controls (``--mpc bounded=false``; with one, the rollout clips the controls
the step pushes out of it, and the report says how many), the slope at α -> 0 must equal the
model's ``g`` (the derivatives of the dynamics and of every
cost term, chained through the rollout): a mismatch names the term whose derivatives are wrong.
The curvature may differ: ``h`` is a Gauss-Newton model (first-order residuals and dynamics), so a
term whose residual curves along the rollout (say contact forces through a stiff, high-gain
closed loop) has a true curvature ``h`` does not see, and the line search backtracks to where the
model holds.

    python benchmarks/step_anatomy.py --range 0.15 --trajectory 2 --mpc compiled_costs='"c"' \\
        --mpc horizon=0.7 --mpc dt=0.02 --mpc tail_value=2.0
"""

import argparse
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent


@dataclass
class TermProfile:
    """One cost term along the step: its cost at the iterate, its share of the model's slope g and
    curvature h, and the true slope and curvature of its cost along the rollout (all summed over knots)."""

    name: str
    cost: float
    model_slope: float
    model_curvature: float
    slope: float
    curvature: float


@dataclass
class StepProfile:
    """The cost along one step direction (see the module docstring)."""

    g: float
    h: float
    slope: float
    curvature: float
    clipped: int = 0  # controls the step pushes outside the problem's box (the rollout clips them)
    trials: dict[float, float] = field(default_factory=dict)  # α -> true cost change of the rollout
    terms: list[TermProfile] = field(default_factory=list)


def _term_costs(problem, solver, alpha: float, names: list[str]) -> tuple[float, dict[str, float]]:
    """The total and per-term cost of the rollout of step ``alpha`` (knot by knot, unbatched)."""
    batched = problem.use_batch
    problem.use_batch = False
    try:
        total = solver.forward_pass(alpha)
        per = dict.fromkeys(names, 0.0)
        for d in [*problem.running_datas, problem.terminal_data]:
            for name, value in d.costs.values.items():
                if name in per:
                    per[name] += value
    finally:
        problem.use_batch = batched
    return float(total), per


def _models(problem):
    return [*problem.running_models, problem.terminal_model]


def profile_step(solver, eps: float = 1e-5, alphas=(1.0, 0.5, 0.25, 0.125, 0.0625)) -> StepProfile:
    """Profile the step of ``solver``'s last backward pass at the problem's current iterate (see
    the module docstring). Leaves the derivatives at the iterate; the datas hold a rollout."""
    from wbc_avoid.solvers import SolverBoxFDDP

    problem = solver.problem
    g, h = solver.expected_model()  # the step's direction comes with it; the gains and F do not move below
    clipped = 0
    if isinstance(solver, SolverBoxFDDP):  # its rollouts clip the controls to the problem's box
        u_step = problem.us + eps * solver.step_direction[: problem.T, 1 + problem.ndx :]
        clipped = int(np.count_nonzero((u_step < problem.u_lb) | (u_step > problem.u_ub)))
    names = sorted({name for m in _models(problem) for name in m.costs.active_names})
    # α = 0 is the iterate itself (the contracted rollout of α = 0 reproduces xs, us); tiny α > 0
    # stand for it so the same rollout code evaluates every point.
    base_total, base = _term_costs(problem, solver, 1e-14, names)
    one_total, one = _term_costs(problem, solver, eps, names)
    two_total, two = _term_costs(problem, solver, 2.0 * eps, names)
    trials = {a: _term_costs(problem, solver, a, names)[0] - base_total for a in alphas}
    shares = {}
    for name in names:
        saved = [(m.costs, m.costs[name].active) for m in _models(problem) if name in m.costs]
        for costs, _ in saved:
            costs.set_active(name, False)
        problem.invalidate()
        problem.calc_diff()  # with a calc first
        g_off, h_off = solver.expected_model()
        for costs, active in saved:
            costs.set_active(name, active)
        shares[name] = (g - g_off, h - h_off)
    problem.invalidate()
    problem.calc_diff()
    problem.datas_overwritten()

    def slope(a0, a1, a2):
        return (-3.0 * a0 + 4.0 * a1 - a2) / (2.0 * eps)  # one-sided, second order

    def curvature(a0, a1, a2):
        return (a0 - 2.0 * a1 + a2) / (eps * eps)

    terms = [
        TermProfile(name, base[name], *shares[name], slope(base[name], one[name], two[name]), curvature(base[name], one[name], two[name]))
        for name in names
    ]
    return StepProfile(g, h, slope(base_total, one_total, two_total), curvature(base_total, one_total, two_total), clipped, trials, terms)


def report(profile: StepProfile, head: str) -> str:
    """The profile as text: the model against the rollouts, then the terms by curvature excess."""
    p = profile
    lines = [head]
    lines.append(f"  model: slope g {p.g:.4g}, curvature h {p.h:.4g}; full step predicted {p.g + 0.5 * p.h:+.4g}")
    lines.append(f"  along the step: slope {p.slope:.4g}, curvature {p.curvature:.4g} ({p.curvature / p.h if p.h else np.inf:.3g} x h)")
    if p.clipped:
        lines.append(f"  ({p.clipped} controls leave the box along the step and are clipped: the slopes need not match)")
    model = ", ".join(f"{a:g}: {c:+.3g} (model {a * p.g + 0.5 * a * a * p.h:+.3g})" for a, c in p.trials.items())
    lines.append(f"  cost change of the rollout at alpha {model}")
    lines.append(f"  {'term':28s} {'cost':>10s} {'slope':>11s} {'model':>11s} {'curvature':>11s} {'model':>11s}")
    for t in sorted(p.terms, key=lambda t: -abs(t.curvature - t.model_curvature)):
        lines.append(f"  {t.name:28s} {t.cost:10.4g} {t.slope:11.4g} {t.model_slope:11.4g} {t.curvature:11.4g} {t.model_curvature:11.4g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid.evaluation import episode_arguments, episode_setup
    from wbc_avoid.sim import EpisodeConfig, run_episode

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, sensing_range=0.15, trajectory=2, trajectories=HERE / "trajectories.json", duration=0.3)
    p.add_argument("--every", type=int, default=1, help="profile every N-th backward pass of the replans (default 1)")
    p.add_argument("--min-trials", type=int, default=4, help="report the profiles whose line search took at least this many trials")
    p.add_argument("--reports", type=int, default=3, help="stop profiling after this many reports (default 3)")
    p.add_argument("--eps", type=float, default=1e-5, help="step length of the differences along the step")
    args = p.parse_args(argv)
    if args.every < 1 or args.reports < 1 or args.min_trials < 1:
        p.error("--every, --reports and --min-trials must be >= 1")
    if not 0.0 < args.eps < 1e-2:
        p.error(f"--eps must be in (0, 0.01), got {args.eps}")
    robot, trajectory, mpc = episode_setup(p, args)
    solver = mpc.solver
    backward, forward, plan = solver.backward_pass, solver.forward_pass, mpc.plan
    state = {"passes": 0, "pending": None, "trials": 0, "reports": [], "profiled": 0, "time": 0.0, "replans": False}

    def flush():
        pending = state["pending"]
        if pending is not None and state["trials"] >= args.min_trials and len(state["reports"]) < args.reports:
            head = f"backward pass {pending[0]} (t = {pending[1]:.3f} s): {state['trials']} line-search trials"
            state["reports"].append(report(pending[2], head))
        state["pending"] = None

    def profiled_backward(reg):
        flush()
        out = backward(reg)
        if out is None and state["replans"] and len(state["reports"]) < args.reports:
            state["passes"] += 1
            if state["passes"] % args.every == 0:
                state["pending"] = (state["passes"], state["time"], profile_step(solver, args.eps))
                state["profiled"] += 1
        state["trials"] = 0
        return out

    def counted_forward(alpha):
        state["trials"] += 1
        return forward(alpha)

    def tracked_plan(observation):
        state["time"], state["replans"] = observation.time, True
        try:
            return plan(observation)
        finally:
            flush()

    solver.backward_pass, solver.forward_pass, mpc.plan = profiled_backward, counted_forward, tracked_plan
    record = run_episode(robot, mpc, trajectory, EpisodeConfig(duration=args.duration, record_targets=False))
    outcome = "success" if record.success else "hit" if record.hit else "fell" if record.fell else "failed"
    print(f"AvoidMPC {args.config} at {args.sensing_range} m, {mpc.T} knots, trajectory {args.trajectory}, {args.duration:g} s: {outcome}")
    print(f"  {state['profiled']} backward passes profiled; {len(state['reports'])} with at least {args.min_trials} line-search trials:")
    for text in state["reports"]:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
