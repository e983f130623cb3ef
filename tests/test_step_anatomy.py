"""benchmarks/step_anatomy.py: along the solver's step, the true slope of the cost equals the model's
(per term: a derivative test of the whole problem, dynamics and costs chained through the rollout),
the terms' shares add up to the model, and the script reports."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import BENCHMARKS, load_benchmark


@pytest.fixture(scope="module")
def mid_episode(h12):
    """An AvoidMPC after 0.2 s of trajectory 1 at 0.25 m (the obstacle within reach, the avoidance
    terms on), with fresh derivatives and a backward pass at its last plan. Without the box on the
    targets: the rollout clips the controls a step pushes out of it, which the model does not
    (with it, two clipped targets moved the wrench cone's slope from -105 to +399 here)."""
    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.mpc import AvoidMPC
    from wbc_avoid.sim import EpisodeConfig, run_episode

    trajectory = load_trajectories(BENCHMARKS / "trajectories.json", h12)[1]
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25, horizon=0.3, warmup_iter=3, bounded=False)
    run_episode(h12, mpc, trajectory, EpisodeConfig(duration=0.2, record_targets=False))
    problem = mpc.problem
    problem.invalidate()
    problem.calc()
    problem.calc_diff()
    assert mpc.solver.backward_pass(1e-6) is None
    return mpc


def test_true_slope_is_the_models_per_term(mid_episode):
    module = load_benchmark("step_anatomy")
    profile = module.profile_step(mid_episode.solver, eps=1e-6)
    assert abs(profile.g) > 1e-3 and profile.clipped == 0  # a step that changes the cost, no box
    assert profile.slope == pytest.approx(profile.g, rel=1e-4, abs=1e-6)
    names = {t.name for t in profile.terms}
    assert {"cps_proximity", "contact_wrench_cone", "effort", "posture"} <= names
    for t in profile.terms:
        assert t.slope == pytest.approx(t.model_slope, rel=1e-3, abs=1e-5 * abs(profile.g)), t.name
    # the terms' shares are the model: switching every term off leaves nothing
    assert sum(t.model_slope for t in profile.terms) == pytest.approx(profile.g, rel=1e-9, abs=1e-9)
    assert sum(t.model_curvature for t in profile.terms) == pytest.approx(profile.h, rel=1e-9, abs=1e-9)
    assert sum(t.cost for t in profile.terms) == pytest.approx(mid_episode.problem.cost, rel=1e-9)


def test_the_profile_leaves_the_solver_where_it_was(mid_episode):
    """Profiling is invisible to the solve it interrupts: same cost, derivatives and gains after."""
    module = load_benchmark("step_anatomy")
    problem, solver = mid_episode.problem, mid_episode.solver
    cost, L, F, KK = problem.cost, problem.L.copy(), problem.F.copy(), solver.KK.copy()  # noqa: N806
    module.profile_step(solver)
    assert problem.cost == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(problem.L, L, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(problem.F, F, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(solver.KK, KK)


def test_main_reports(capsys):
    module = load_benchmark("step_anatomy")
    options = ["--duration", "0.06", "--mpc", "horizon=0.15", "--mpc", "warmup_iter=2", "--min-trials", "1", "--reports", "1"]
    assert module.main(options) == 0
    out = capsys.readouterr().out
    assert re.search(r"\d+ backward passes profiled; 1 with at least 1 line-search trials", out), out
    assert "along the step: slope" in out and "cost change of the rollout at alpha 1:" in out
    with pytest.raises(SystemExit):
        module.main(["--eps", "0.5"])
