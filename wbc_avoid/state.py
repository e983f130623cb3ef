"""State spaces: x = (q, v) on a Pinocchio configuration manifold, or a plain vector.

Tangent vectors dx have size ``ndx``; ``diff(x0, x1)`` is x1 ⊖ x0 and
``integrate(x, dx)`` is x ⊕ dx. ``Jdiff`` follows Crocoddyl's convention: it
returns (d diff/d x0, d diff/d x1), both ndx x ndx.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class StateVector:
    """Euclidean state of size ``nx`` (used by linear-quadratic test problems)."""

    def __init__(self, nx: int) -> None:
        self.nx = nx
        self.ndx = nx

    def zero(self) -> np.ndarray:
        return np.zeros(self.nx)

    def integrate(self, x: np.ndarray, dx: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        return np.add(x, dx, out=out)

    def diff(self, x0: np.ndarray, x1: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        return np.subtract(x1, x0, out=out)

    def Jdiff(self, x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N802
        eye = np.eye(self.ndx)
        return -eye, eye


class StateMultibody:
    """x = (q, v) of a Pinocchio model: nx = nq + nv, ndx = 2 nv."""

    def __init__(self, model: pin.Model) -> None:
        self.model = model
        self.nq, self.nv = model.nq, model.nv
        self.nx = model.nq + model.nv
        self.ndx = 2 * model.nv

    def zero(self) -> np.ndarray:
        return np.r_[pin.neutral(self.model), np.zeros(self.nv)]

    def integrate(self, x: np.ndarray, dx: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """x ⊕ dx (into ``out`` (nx) when given; it must not overlap x or dx)."""
        nq, nv = self.nq, self.nv
        if out is None:
            out = np.empty(self.nx)
        out[:nq] = pin.integrate(self.model, x[:nq], dx[:nv])
        np.add(x[nq:], dx[nv:], out=out[nq:])
        return out

    def diff(self, x0: np.ndarray, x1: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """x1 ⊖ x0 (into ``out`` (ndx) when given; it must not overlap x0 or x1)."""
        nq, nv = self.nq, self.nv
        if out is None:
            out = np.empty(self.ndx)
        out[:nv] = pin.difference(self.model, x0[:nq], x1[:nq])
        np.subtract(x1[nq:], x0[nq:], out=out[nv:])
        return out

    def Jdiff(self, x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N802
        nq, nv = self.nq, self.nv
        j0 = np.zeros((self.ndx, self.ndx))
        j1 = np.zeros((self.ndx, self.ndx))
        j0[:nv, :nv] = pin.dDifference(self.model, x0[:nq], x1[:nq], pin.ARG0)
        j1[:nv, :nv] = pin.dDifference(self.model, x0[:nq], x1[:nq], pin.ARG1)
        j0[nv:, nv:] = -np.eye(nv)
        j1[nv:, nv:] = np.eye(nv)
        return j0, j1
