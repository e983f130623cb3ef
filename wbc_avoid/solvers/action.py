"""The knot interface every solver consumes (Crocoddyl's action model, in Python).

An :class:`ActionModel` is stateless; :meth:`ActionModel.create_data` returns an
:class:`ActionData` with preallocated buffers. ``calc(data, x, u)`` fills
``xnext`` and ``cost``; ``calc_diff(data, x, u)`` (called after ``calc`` at the
same point) fills the derivatives, all with respect to the tangent space:

* ``Fx`` (ndx, ndx), ``Fu`` (ndx, nu): d xnext / d(dx), d xnext / du, where a
  perturbation of xnext is expressed in the tangent space at xnext;
* ``Lx`` (ndx), ``Lu`` (nu), ``Lxx``, ``Lxu`` (ndx, nu), ``Luu``.

A terminal knot is called with ``u=None``: it fills ``cost``, ``Lx``, ``Lxx``
only (``xnext`` is x).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class ActionData:
    """Preallocated buffers of one knot."""

    def __init__(self, nx: int, ndx: int, nu: int) -> None:
        self.xnext = np.zeros(nx)
        self.cost = 0.0
        self.Fx = np.zeros((ndx, ndx))
        self.Fu = np.zeros((ndx, nu))
        self.Lx = np.zeros(ndx)
        self.Lu = np.zeros(nu)
        self.Lxx = np.zeros((ndx, ndx))
        self.Lxu = np.zeros((ndx, nu))
        self.Luu = np.zeros((nu, nu))


class ActionModel(ABC):
    """One knot of a shooting problem: discrete dynamics plus a cost.

    Attributes:
        state: the state space (``StateVector`` or ``StateMultibody``).
        nu: control dimension.
        u_lb, u_ub: control bounds (``-inf``/``+inf`` when unbounded).
    """

    def __init__(self, state, nu: int, u_lb: np.ndarray | None = None, u_ub: np.ndarray | None = None) -> None:
        self.state = state
        self.nu = nu
        self.u_lb = np.full(nu, -np.inf) if u_lb is None else np.asarray(u_lb, dtype=float)
        self.u_ub = np.full(nu, np.inf) if u_ub is None else np.asarray(u_ub, dtype=float)

    def create_data(self) -> ActionData:
        return ActionData(self.state.nx, self.state.ndx, self.nu)

    @abstractmethod
    def calc(self, data: ActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """Next state and cost at (x, u); terminal cost when ``u`` is None."""

    @abstractmethod
    def calc_diff(self, data: ActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """Derivatives at (x, u); ``calc`` has been called at the same point."""
