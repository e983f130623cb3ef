"""State spaces: integrate / diff against Pinocchio, both Jdiff blocks against central differences on the manifold."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from conftest import random_state

from wbc_avoid.state import StateMultibody, StateVector


def random_x(robot, rng):
    q, v = random_state(robot, rng)
    return np.r_[q, v]


def plus(model, x, dx):
    """x ⊕ dx written with Pinocchio (independent of the state class)."""
    nq, nv = model.nq, model.nv
    return np.r_[pin.integrate(model, x[:nq], dx[:nv]), x[nq:] + dx[nv:]]


def minus(model, x0, x1):
    """x1 ⊖ x0 written with Pinocchio."""
    nq = model.nq
    return np.r_[pin.difference(model, x0[:nq], x1[:nq]), x1[nq:] - x0[nq:]]


def jdiff_fd(model, x0, x1, eps=1e-6):
    """Central differences of x1 ⊖ x0 along the tangent spaces of x0 and of x1: (d/dx0, d/dx1)."""
    ndx = 2 * model.nv
    j0, j1 = np.zeros((ndx, ndx)), np.zeros((ndx, ndx))
    for i in range(ndx):
        e = np.zeros(ndx)
        e[i] = eps
        j0[:, i] = (minus(model, plus(model, x0, e), x1) - minus(model, plus(model, x0, -e), x1)) / (2 * eps)
        j1[:, i] = (minus(model, x0, plus(model, x1, e)) - minus(model, x0, plus(model, x1, -e))) / (2 * eps)
    return j0, j1


def test_integrate_and_diff_are_pinocchios(h12):
    state = StateMultibody(h12.model)
    rng = np.random.default_rng(0)
    x0, x1 = random_x(h12, rng), random_x(h12, rng)
    dx = state.diff(x0, x1)
    np.testing.assert_allclose(dx, minus(h12.model, x0, x1), atol=1e-14)
    out = np.empty(state.nx)
    assert state.integrate(x0, dx, out=out) is out
    np.testing.assert_allclose(out, plus(h12.model, x0, dx), atol=1e-14)
    np.testing.assert_allclose(state.diff(x1, out), 0.0, atol=1e-10)  # x0 ⊕ (x1 ⊖ x0) = x1
    np.testing.assert_array_equal(state.zero(), np.r_[pin.neutral(h12.model), np.zeros(h12.nv)])


def test_jdiff_both_blocks_match_central_differences(h12):
    """d(x1 ⊖ x0)/dx0 and d(x1 ⊖ x0)/dx1 at random state pairs (far apart: the base turned
    anywhere, so that dDifference is far from ∓identity and a transposed block shows)."""
    model = h12.model
    state = StateMultibody(model)
    rng = np.random.default_rng(11)
    for _ in range(3):
        x0, x1 = random_x(h12, rng), random_x(h12, rng)
        j0, j1 = state.Jdiff(x0, x1)
        fd0, fd1 = jdiff_fd(model, x0, x1)
        for name, jac, fd in (("d/dx0", j0, fd0), ("d/dx1", j1, fd1)):
            err = np.abs(jac - fd).max()
            assert err < 1e-6, (name, err)
        # the blocks are not (anti-)symmetric here: a transposed one is a different matrix
        assert np.abs(j0[:6, :6] - j0[:6, :6].T).max() > 1e-2
        assert np.abs(j1[:6, :6] - j1[:6, :6].T).max() > 1e-2


def test_state_vector():
    state = StateVector(4)
    rng = np.random.default_rng(2)
    x0, x1 = rng.normal(size=4), rng.normal(size=4)
    np.testing.assert_array_equal(state.diff(x0, x1), x1 - x0)
    np.testing.assert_array_equal(state.integrate(x0, x1 - x0), x0 + (x1 - x0))
    j0, j1 = state.Jdiff(x0, x1)
    np.testing.assert_array_equal(j0, -np.eye(4))
    np.testing.assert_array_equal(j1, np.eye(4))
    assert state.nx == state.ndx == 4 and not state.zero().any()
