"""HorizonCostBatch: the MPC's costs over the horizon at once equal the per-knot path."""

from __future__ import annotations

import numpy as np
import pytest

from wbc_avoid import AvoidMPC
from wbc_avoid.costs import ControlResidual, CostTerm, Norm, NormKind, Residual
from wbc_avoid.costs.horizon import HorizonCostBatch
from wbc_avoid.costs.residuals import ResidualData
from wbc_avoid.sim import Observation
from wbc_avoid.solvers import ShootingProblem


def _planned(h12, sensors: str) -> AvoidMPC:
    """An MPC that has planned against an obstacle in range at some knots only."""
    mpc = AvoidMPC(h12, sensors=sensors, sensing_range=0.25)
    obs = Observation(0.0, np.array(h12.q_home), np.zeros(h12.nv), np.array([1.8, 0.1, 1.2]), np.array([-5.0, 0.0, 1.0]))
    mpc.reset(obs)
    mpc.act(obs)
    return mpc


def _perturbed(p, seed: int = 0):
    rng = np.random.default_rng(seed)
    xs, us = p.xs.copy(), p.us.copy()
    xs[:, 7:] += rng.normal(scale=0.05, size=xs[:, 7:].shape)
    us += rng.normal(scale=0.05, size=us.shape)
    return xs, us


def _evaluate(p, xs, us, batched: bool):
    p.use_batch = batched
    p.invalidate()
    cost = p.calc(xs, us)
    values = [dict(d.costs.values) for d in p.running_datas]
    p.calc_diff()
    return cost, p.costs.copy(), values, p.L.copy(), p.F.copy()


def _assert_same(a, b):
    cost_a, costs_a, values_a, L_a, F_a = a  # noqa: N806
    cost_b, costs_b, values_b, L_b, F_b = b  # noqa: N806
    assert cost_b == pytest.approx(cost_a, rel=1e-12)
    np.testing.assert_allclose(costs_b, costs_a, rtol=1e-12, atol=1e-12)
    for va, vb in zip(values_a, values_b, strict=True):
        assert va.keys() == vb.keys()
        for name in va:
            assert vb[name] == pytest.approx(va[name], rel=1e-11, abs=1e-12), name
    scale = np.abs(L_a).max()
    np.testing.assert_allclose(L_b, L_a, rtol=0, atol=1e-13 * scale)
    np.testing.assert_array_equal(F_b, F_a)


@pytest.mark.parametrize("sensors", ["cps", "tof", "cps+tof", "cps_unnormalized"])
def test_mpc_costs_match_the_per_knot_path(h12, sensors):
    mpc = _planned(h12, sensors)
    p = mpc.problem
    assert isinstance(p._batch.cost_batch, HorizonCostBatch)  # the MPC takes the batched path
    on = [c.terms[names[0]].active for c, names in zip(mpc._costs, mpc._avoid_names, strict=True)]
    assert 0 < sum(on) < len(on)  # avoidance on at some knots, off at others
    xs, us = _perturbed(p)
    per_knot = _evaluate(p, xs, us, False)
    batched = _evaluate(p, xs, us, True)
    assert np.abs(per_knot[3][:, 1:, 1:][:, :54, 54:]).max() > 0  # Lxu is not trivially zero
    _assert_same(per_knot, batched)


def test_edits_between_calls(h12):
    """Weights, norm parameters and activity edited in place are picked up; a norm that needs a
    rank-one row it has no room for sends the problem to the per-knot path, with the same numbers."""
    mpc = _planned(h12, "cps")
    p = mpc.problem
    xs, us = _perturbed(p, 1)
    _evaluate(p, xs, us, True)
    c5 = mpc._costs[5]
    c5.set_weight("posture", 3.0)
    _assert_same(_evaluate(p, xs, us, False), _evaluate(p, xs, us, True))
    c5["control"].norm.p = 0.7  # in place, this knot's norm only: no other edit moves the revisions
    assert not p._batch.cost_batch.prepare()  # its knots' norms differ now: the per-knot path
    _assert_same(_evaluate(p, xs, us, False), _evaluate(p, xs, us, True))
    name = mpc._avoid_names[5][0]
    was = c5[name].active
    c5.set_active(name, not was)
    _assert_same(_evaluate(p, xs, us, False), _evaluate(p, xs, us, True))
    c5.set_active(name, was)  # back on: rows zeroed while off are evaluated again
    _assert_same(_evaluate(p, xs, us, False), _evaluate(p, xs, us, True))
    for m in p.running_models:
        m.costs["effort"].norm = Norm(NormKind.L2, 0.1)  # rank-one: no row was planned for it
    assert not p._batch.cost_batch.prepare()
    _assert_same(_evaluate(p, xs, us, False), _evaluate(p, xs, us, True))


def test_a_term_switched_back_on_at_the_same_point_is_evaluated_again(h12):
    """Off then on between two batched calls at the same (xs, us), the per-knot path not run in
    between: the term's rows, zeroed while off, hold its values again (its feature group's cache
    from before is not reused)."""
    mpc = _planned(h12, "cps")
    p = mpc.problem
    xs, us = _perturbed(p, 3)
    reference = _evaluate(p, xs, us, False)
    name = mpc._avoid_names[0][0]
    k = next(k for k, values in enumerate(reference[2]) if values[name] > 0.0)
    _evaluate(p, xs, us, True)
    mpc._costs[k].set_active(name, False)
    _evaluate(p, xs, us, True)
    mpc._costs[k].set_active(name, True)
    _assert_same(reference, _evaluate(p, xs, us, True))


def test_terms_switched_off_cost_exactly_zero(h12):
    """Terms switched off at every knot after being evaluated cost exactly 0 and read a value of 0,
    also the contact wrench cone, whose rectify norm is not 0 at r = 0; the rest is the per-knot sum."""
    mpc = _planned(h12, "cps")
    p = mpc.problem
    xs, us = _perturbed(p, 2)
    _evaluate(p, xs, us, True)  # every term evaluated once (its rows hold values)
    off = ["contact_wrench_cone"]
    for m, names in zip(p.running_models, mpc._avoid_names, strict=False):
        for name in [*names, *off]:
            m.costs.set_active(name, False)
    batched = _evaluate(p, xs, us, True)
    for d, names in zip(p.running_datas, mpc._avoid_names, strict=False):
        for name in [*names, *off]:
            assert d.costs.values[name] == 0.0
            assert d.costs.terms[name].cost == 0.0
            assert d.costs.terms[name].value == 0.0
    per_knot = _evaluate(p, xs, us, False)
    assert batched[0] == pytest.approx(per_knot[0], rel=1e-12)
    np.testing.assert_allclose(batched[3], per_knot[3], rtol=0, atol=1e-13 * np.abs(per_knot[3]).max())


def test_not_built_for_unfit_costs(h12):
    """A terminal sum or knots with different terms get no batch (None)."""
    mpc = AvoidMPC(h12, sensors="cps", sensing_range=0.25)
    p = mpc.problem
    assert HorizonCostBatch.create([mpc.terminal.costs], [p.terminal_data.costs], p.L) is None
    costs = [m.costs for m in p.running_models[:2]]
    cdatas = [d.costs for d in p.running_datas[:2]]
    assert HorizonCostBatch.create(costs, cdatas, p.L) is not None
    costs[1].remove("posture")
    assert HorizonCostBatch.create(costs, [costs[0].create_data(), costs[1].create_data()], p.L) is None


class _PairData(ResidualData):
    """A residual data type the batch cannot bind (it is copied after each call)."""


class _Pair(Residual):
    """r = (u_0 q_7 + u_1, v_3 - u_2²): a residual of both x and u with its own data type (replacing ``r``)."""

    uses_u = True
    kinematics = "none"

    def __init__(self, nq: int, ndx: int, nu: int) -> None:
        super().__init__(2, ndx, nu)
        self.nq, self.nv = nq, ndx // 2

    def create_data(self):
        return _PairData(self.nr, self.ndx, self.nu)

    def calc(self, rdata, x, u, pin_data):
        rdata.r = np.array([u[0] * x[7] + u[1], x[self.nq + 3] - u[2] ** 2])  # a new array every call

    def calc_diff(self, rdata, x, u, pin_data):
        rdata.Rx[:] = 0.0
        rdata.Ru[:] = 0.0
        rdata.Rx[0, 6] = u[0]  # q_7 is the first joint: tangent index 6
        rdata.Ru[0, 0], rdata.Ru[0, 1] = x[7], 1.0
        rdata.Rx[1, self.nv + 3] = 1.0
        rdata.Ru[1, 2] = -2.0 * u[2]


def test_rank_one_norms_in_every_block_and_unbound_data(h12):
    """L2 / L22 rows of x-and-u and u-only terms, and a data type that is copied rather than bound."""
    mpc = _planned(h12, "cps")
    st = mpc.running[0].state
    for m in mpc.running:
        m.costs.add(CostTerm("pair", _Pair(st.nq, st.ndx, m.nu), Norm(NormKind.L2, 0.3), 4.0))
        m.costs.add(CostTerm("control_l22", ControlResidual(m.nu, h12.u_home, ndx=st.ndx), Norm(NormKind.L22, 0.1, 4.0), 0.5))
    p = ShootingProblem(mpc.problem.x0, mpc.running, mpc.terminal)
    batch = p._batch.cost_batch
    assert isinstance(batch, HorizonCostBatch)
    j = batch._names.index("pair")
    assert all(batch._copy[k][j] for k in range(p.T))
    xs, us = _perturbed(mpc.problem, 3)
    _assert_same(_evaluate(p, xs, us, False), _evaluate(p, xs, us, True))
