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

A knot may read *knot parameters* besides (x, u): values that change from knot to knot and from
one solve to the next (the obstacle centre predicted at the knot). It declares them in
``knot_parameters`` (name -> size) and takes their values through :meth:`ActionModel.set_knot_parameter`;
:meth:`ShootingProblem.set_knot_parameter <wbc_avoid.solvers.problem.ShootingProblem.set_knot_parameter>`
sets one value per knot.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from types import MappingProxyType
from typing import Protocol

import numpy as np

from ..errors import InvalidInputError, finite_vector


class KnotBatch(Protocol):
    """What a :class:`~wbc_avoid.solvers.problem.ShootingProblem` asks of a batch of its running
    knots (:meth:`ActionModel.create_batch`): the costs after the knots' dynamics and the
    derivatives of all knots at once, into the problem's stacked arrays."""

    def calc_costs(self, xs: np.ndarray, us: np.ndarray) -> list[float] | None:
        """The knots' costs at (xs[k], us[k]) after their dynamics there; None: not done (the problem
        then evaluates knot by knot)."""

    def calc_diff(self, xs: np.ndarray, us: np.ndarray) -> bool:
        """Every knot's derivatives at (xs[k], us[k]) into the stacked arrays; False: not done."""

    def mark_dirty(self) -> None:
        """Another writer (the per-knot path) filled the stacked arrays."""

    def dynamics_plan(self) -> list | None:
        """Per knot, what a rollout may inline of the knot's dynamics (see the implementation), or None."""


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

    @classmethod
    def create_batch(cls, models, datas, F: np.ndarray, L: np.ndarray) -> KnotBatch | None:  # noqa: N803
        """A :class:`KnotBatch` of these running knots (all of this class) writing into the
        problem's stacked derivatives ``F`` and ``L``, or None (the default: knot by knot)."""
        return None

    @property
    def knot_parameters(self) -> Mapping[str, int]:
        """The knot parameters this knot reads, name -> size (module docstring; default: none)."""
        return MappingProxyType({})

    def set_knot_parameter(self, name: str, value) -> None:
        """Set the knot parameter ``name`` (one of :attr:`knot_parameters`); InvalidInputError for a
        name it does not read or a value that does not fit."""
        size = self.knot_parameters.get(name)
        if size is None:
            raise InvalidInputError(f"{type(self).__name__} reads no knot parameter {name!r}")
        self._set_knot_parameter(name, finite_vector(value, size, f"{type(self).__name__}: knot parameter {name!r}"))

    def _set_knot_parameter(self, name: str, value: np.ndarray) -> None:
        """Take the checked value (a float vector of the declared size) of a declared knot
        parameter: the hook of :meth:`set_knot_parameter`, which a knot with ``knot_parameters``
        implements (:meth:`ShootingProblem.set_knot_parameter
        <wbc_avoid.solvers.problem.ShootingProblem.set_knot_parameter>` calls it after checking
        every knot's row at once)."""
        raise NotImplementedError(f"{type(self).__name__} declares knot parameters but does not take them")

    @abstractmethod
    def calc(self, data: ActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """Next state and cost at (x, u); terminal cost when ``u`` is None."""

    @abstractmethod
    def calc_diff(self, data: ActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """Derivatives at (x, u); ``calc`` has been called at the same point."""
