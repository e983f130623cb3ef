"""A shooting problem: x0, T running knots and a terminal knot, with stacked buffers.

Conventions (those of Crocoddyl's FDDP):

* the trajectory is ``xs`` (T+1, nx) and ``us`` (T, nu); it may be infeasible;
* the gaps (defects) ``fs`` (T+1, ndx) are tangent vectors::

      fs[0]   = x0        ⊖ xs[0]      = state.diff(xs[0], x0)
      fs[k+1] = xnext_k   ⊖ xs[k+1]    = state.diff(xs[k+1], xnext_k)

  where ``xnext_k = f(xs[k], us[k])``; ``fs[k]`` lives in the tangent space at
  ``xs[k]``, so the linearised dynamics of a perturbation read
  ``dx[k+1] = Fx dx[k] + Fu du[k] + fs[k+1]`` and ``dx[0] = fs[0]``.

The derivatives of every running knot are gathered after ``calc_diff`` into
two stacked "homogeneous" arrays, which is what the DDP solvers consume
(z = [1, dx, du], n = 1 + ndx + nu):

* ``F`` (T, 1+ndx, n): row 0 is e0, rows 1: are ``[fs[k+1], Fx, Fu]``, i.e.
  ``[1, dx[k+1]] = F[k] @ [1, dx[k], du[k]]``;
* ``L`` (T, n, n): ``[[0, Lxᵀ, Luᵀ], [Lx, Lxx, Lxu], [Lu, Luxᵀ..., Luu]]``,
  so the knot's quadratic cost model is ``0.5 zᵀ L z`` (with z[0] = 1).

Views with the usual names (``Fx``, ``Fu``, ``Lx``, ``Lu``, ``Lxx``, ``Lxu``,
``Luu``, ``LxT``, ``LxxT``) are exposed as attributes. The buffers are
allocated once; :meth:`set_x0` and :meth:`shift` prepare an MPC warm start
without any allocation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError
from ..state import StateMultibody, StateVector
from .action import ActionModel

_FIELDS = ("Fx", "Fu", "Lx", "Lu", "Lxx", "Lxu", "Luu")


class ShootingProblem:
    """x0, ``T`` running :class:`ActionModel` knots and a terminal knot.

    All running knots must share the state space (nx, ndx) and the control
    dimension nu (the stacked buffers need it). The problem holds the current
    iterate ``xs``/``us`` (initially ``x0`` repeated and zero controls clipped
    into the bounds); solvers update it in place.

    Attributes:
        T, nx, ndx, nu: horizon and dimensions.
        x0: initial state (change it with :meth:`set_x0` or ``problem.x0 = x``).
        xs, us: current trajectory (T+1, nx) and (T, nu).
        fs: gaps (T+1, ndx), see the module docstring for the convention.
        costs: per-knot costs (T+1,), the terminal cost last.
        u_lb, u_ub: stacked control bounds (T, nu).
        running_datas, terminal_data: the knots' :class:`ActionData`.
    """

    def __init__(self, x0: np.ndarray, running_models: Sequence[ActionModel], terminal_model: ActionModel) -> None:
        running_models = list(running_models)
        if not running_models:
            raise InvalidInputError("a shooting problem needs at least one running model")
        self.state = terminal_model.state
        nx, ndx = self.state.nx, self.state.ndx
        nu = running_models[0].nu
        for k, m in enumerate(running_models):
            if m.state.nx != nx or m.state.ndx != ndx or m.nu != nu:
                raise InvalidInputError(
                    f"running model {k} has (nx, ndx, nu) = ({m.state.nx}, {m.state.ndx}, {m.nu}), expected ({nx}, {ndx}, {nu})"
                )
        self.T = len(running_models)
        self.nx, self.ndx, self.nu = nx, ndx, nu
        self.running_models = running_models
        self.terminal_model = terminal_model
        self.running_datas = [m.create_data() for m in running_models]
        self.terminal_data = terminal_model.create_data()
        self._vector_state = all(type(m.state) is StateVector for m in running_models) and type(self.state) is StateVector

        T, n = self.T, 1 + ndx + nu
        self._x0 = np.zeros(nx)
        self.x0 = x0
        self.xs = np.tile(self._x0, (T + 1, 1))
        self.u_lb = np.array([m.u_lb for m in running_models], dtype=float).reshape(T, nu)
        self.u_ub = np.array([m.u_ub for m in running_models], dtype=float).reshape(T, nu)
        if np.any(self.u_lb > self.u_ub):
            raise InvalidInputError("a running model has u_lb > u_ub")
        self.us = np.clip(np.zeros((T, nu)), self.u_lb, self.u_ub)
        self.xnexts = np.zeros((T, nx))
        self.fs = np.zeros((T + 1, ndx))
        self.costs = np.zeros(T + 1)
        self.cost = np.nan

        # stacked homogeneous derivatives (see module docstring)
        self.F = np.zeros((T, 1 + ndx, n))
        self.F[:, 0, 0] = 1.0
        self.L = np.zeros((T, n, n))
        self.VT = np.zeros((1 + ndx, 1 + ndx))  # terminal cost model [[0, LxTᵀ], [LxT, LxxT]]
        sx, su = slice(1, 1 + ndx), slice(1 + ndx, n)
        self.Fx, self.Fu = self.F[:, 1:, sx], self.F[:, 1:, su]
        self.Lx, self.Lu = self.L[:, 0, sx], self.L[:, 0, su]
        self.Lxx, self.Lxu, self.Luu = self.L[:, sx, sx], self.L[:, sx, su], self.L[:, su, su]
        self.LxT, self.LxxT = self.VT[0, 1:], self.VT[1:, 1:]
        self._calc_valid = False  # datas hold calc() at (xs, us)
        self._diff_valid = False  # stacked derivatives are those at (xs, us)
        # Datas that can write their derivatives straight into the stacked buffers (views of
        # F, L, VT) skip the copy after calc_diff; the others are copied field by field.
        # Per knot, every model set there (id -> (model, data, fields copied)): set_model reuses them.
        self._slots: list[dict[int, tuple]] = [{} for _ in range(T + 1)]
        self._copy_fields: list[tuple[str, ...]] = []
        for k, (m, d) in enumerate(zip(running_models, self.running_datas, strict=True)):
            self._copy_fields.append(self._bound(k, m, d))
        self._copy_terminal = self._bound(T, terminal_model, self.terminal_data)
        # Problem-level batch of the running knots' calc_diff (chain rules, Fx/Fu assembly and
        # cost products over all knots at once; same numbers as the per-knot loop), when the
        # models offer one and every data writes into the stacked buffers. ``use_batch`` False
        # forces the per-knot path.
        self._batch = None
        self.use_batch = True
        self._make_batch()

    def _bound(self, k: int, model: ActionModel, data) -> tuple[str, ...]:
        """Bind ``data`` (of ``model`` at knot k; k = T the terminal knot) to the stacked buffers of
        knot k where it can, remember the pair at k, and return the fields to copy after calc_diff."""
        bind = getattr(data, "_bind_buffers", None)
        if k < self.T:
            bound = bind(**{name: getattr(self, name)[k] for name in _FIELDS}) if bind is not None else ()
            fields = tuple(n for n in _FIELDS if n not in bound)
        else:
            bound = bind(Lx=self.LxT, Lxx=self.LxxT) if bind is not None else ()
            fields = tuple(n for n in ("Lx", "Lxx") if n not in bound)
        self._slots[k][id(model)] = (model, data, fields)
        return fields

    def _make_batch(self) -> None:
        """The batch of the running knots (None where their models offer none)."""
        models = self.running_models
        m0 = models[0]
        self._batch = None
        self._batch_stale = False
        if isinstance(m0, ActionModel) and all(type(m) is type(m0) for m in models) and not any(self._copy_fields):
            self._batch = type(m0).create_batch(models, self.running_datas, self.F, self.L)

    def set_model(self, k: int, model: ActionModel) -> None:
        """Make ``model`` the model of knot ``k`` (0 <= k < T a running knot, k = T the terminal
        knot), e.g. another contact phase of the same knot; it must have the state and control
        sizes of the problem.

        The model's data is created the first time it is set at knot k and kept: a model that
        comes back to a knot takes up its data again (a data is bound to its knot's stacked
        buffers). A running knot's control bounds become the model's; the evaluations and
        derivatives at (xs, us) are void, and the batch of the running knots is made again (once,
        at the next evaluation) for the new models.
        """
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k <= self.T:
            raise InvalidInputError(f"set_model: knot must be an int in [0, {self.T}], got {k!r}")
        k = int(k)
        if not isinstance(model, ActionModel):
            raise InvalidInputError(f"set_model: model must be an ActionModel, got {type(model).__name__}")
        if model.state.nx != self.nx or model.state.ndx != self.ndx or (k < self.T and model.nu != self.nu):
            raise InvalidInputError(
                f"set_model: model has (nx, ndx, nu) = ({model.state.nx}, {model.state.ndx}, {model.nu}), "
                f"expected ({self.nx}, {self.ndx}, {self.nu})"
            )
        current = self.running_models[k] if k < self.T else self.terminal_model
        if model is current:
            return
        slot = self._slots[k].get(id(model))
        if slot is None:
            data = model.create_data()
            fields = self._bound(k, model, data)
        else:
            _, data, fields = slot
        if k < self.T:
            lb, ub = np.broadcast_to(model.u_lb, (self.nu,)), np.broadcast_to(model.u_ub, (self.nu,))
            if np.any(lb > ub):
                raise InvalidInputError(f"set_model: the model for knot {k} has u_lb > u_ub")
            self.running_models[k], self.running_datas[k], self._copy_fields[k] = model, data, fields
            self.u_lb[k], self.u_ub[k] = lb, ub
            self._batch_stale = True
        else:
            self.terminal_model, self.terminal_data, self._copy_terminal = model, data, fields
        self._calc_valid = self._diff_valid = False

    def _current_batch(self):
        """The batch in use (made again after :meth:`set_model`; None while ``use_batch`` is False)."""
        if not self.use_batch:
            return None
        if self._batch_stale:
            self._make_batch()
        return self._batch

    # ------------------------------------------------------------------ x0 / MPC
    @property
    def x0(self) -> np.ndarray:
        return self._x0

    @x0.setter
    def x0(self, x0: np.ndarray) -> None:
        self.set_x0(x0)

    def set_x0(self, x0: np.ndarray) -> None:
        """Copy a new initial state in place (the gap fs[0] changes, the trajectory does not)."""
        self._copy_x0(x0)
        self._calc_valid = self._diff_valid = False

    def _copy_x0(self, x0: np.ndarray) -> None:
        """Check ``x0`` (size, finite) and copy it in."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (self.nx,) or not np.all(np.isfinite(x0)):
            raise InvalidInputError(f"x0 must be a finite vector of size {self.nx}, got shape {x0.shape}")
        self._x0[:] = x0

    def update_x0(self, x0: np.ndarray) -> None:
        """A new initial state that keeps the evaluations and derivatives at (xs, us).

        No knot reads x0: only the gap ``fs[0] = x0 ⊖ xs[0]`` (and the gap norm) changes, so a
        backward pass made before the call stays valid (the feedback phase of a real-time
        iteration: :meth:`~wbc_avoid.solvers.SolverFDDP.prepare`). Where the gaps are not those
        of (xs, us) (no ``calc`` there yet) this is :meth:`set_x0`.
        """
        if not (self._calc_valid or self._diff_valid):  # derivatives at (xs, us) came after its calc, gaps gathered
            self.set_x0(x0)
            return
        self._copy_x0(x0)
        self._first_gap()

    # ------------------------------------------------------------------ knot parameters
    @property
    def knot_parameters(self) -> dict[str, int]:
        """The knot parameters some knot reads, name -> size (see :mod:`~wbc_avoid.solvers.action`)."""
        out: dict[str, int] = {}
        for m in (*self.running_models, self.terminal_model):
            out.update(m.knot_parameters)
        return out

    def set_knot_parameter(self, name: str, values) -> None:
        """Set the knot parameter ``name``: ``values`` (T+1, size), row k for knot k (row T the
        terminal knot), given to every knot that reads it; the others skip their row. The
        evaluations and derivatives at (xs, us) are void after it (a prepared solve then refuses
        to go on). InvalidInputError, before any knot is touched, for a name no knot reads or
        values of another shape or not finite."""
        models = (*self.running_models, self.terminal_model)
        sizes = [m.knot_parameters.get(name) for m in models]
        readers = [k for k, n in enumerate(sizes) if n is not None]
        if not readers:
            raise InvalidInputError(f"no knot reads the knot parameter {name!r}; the knots read {sorted(self.knot_parameters)}")
        size = sizes[readers[0]]
        try:
            v = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInputError(
                f"knot parameter {name!r}: values must be a ({self.T + 1}, {size}) array of numbers, got {values!r}"
            ) from None
        if v.shape != (self.T + 1, size):
            raise InvalidInputError(f"knot parameter {name!r}: values must have shape ({self.T + 1}, {size}), got {v.shape}")
        bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
        if bad.size:
            raise InvalidInputError(f"knot parameter {name!r}: values at knots {bad[:5].tolist()} are not finite ({v[bad[0]]!r})")
        for k in readers:
            if sizes[k] != size:
                raise InvalidInputError(f"knot parameter {name!r} has size {sizes[k]} at knot {k}, {size} at knot {readers[0]}")
        self._calc_valid = self._diff_valid = False
        for k in readers:
            models[k]._set_knot_parameter(name, v[k])  # checked above, every row at once

    @property
    def differentiated(self) -> bool:
        """The stacked derivatives are those at the current (xs, us)."""
        return self._diff_valid

    def shift(self, steps: int = 1) -> None:
        """Shift the stored trajectory by ``steps`` knots in place (MPC warm start).

        ``xs[k] <- xs[k+steps]``, ``us[k] <- us[k+steps]``; the tail repeats the
        last state / control.
        """
        s = int(steps)
        if s <= 0:
            return
        T = self.T
        s = min(s, T)
        self.xs[: T + 1 - s] = self.xs[s:]  # numpy buffers overlapping assignments
        self.xs[T + 1 - s :] = self.xs[T - s]
        self.us[: T - s] = self.us[s:]
        self.us[T - s :] = self.us[T - s - 1] if s < T else self.us[-1]
        self._calc_valid = self._diff_valid = False

    # ------------------------------------------------------------------ evaluation
    @property
    def batch(self):
        """The :class:`~wbc_avoid.solvers.action.KnotBatch` of the running knots in use (None: knot
        by knot, also while ``use_batch`` is False)."""
        return self._current_batch()

    @property
    def vector_state(self) -> bool:
        """Every knot's state is a :class:`~wbc_avoid.state.StateVector` (x ⊕ dx = x + dx)."""
        return self._vector_state

    @property
    def evaluated(self) -> bool:
        """The knots' datas hold ``calc`` at the current (xs, us) (``cost``, ``fs`` current)."""
        return self._calc_valid

    def invalidate(self) -> None:
        """Forget the evaluations at (xs, us) (after writing ``xs``/``us`` or a cost in place)."""
        self._calc_valid = self._diff_valid = False

    def datas_overwritten(self) -> None:
        """The knots' datas were overwritten at another point (a rejected trial): the next cost
        needs a ``calc``; the stacked derivatives at (xs, us) stay valid."""
        self._calc_valid = False

    def accept(self, xs: np.ndarray, us: np.ndarray) -> float:
        """Make (xs, us), at which every knot's data holds its ``calc`` (a rollout's), the current
        trajectory; returns its cost (costs, next states and gaps gathered)."""
        self.xs[:] = xs
        self.us[:] = us
        return self._gather()

    def set_trajectory(self, xs: np.ndarray | None, us: np.ndarray | None) -> None:
        """Copy ``xs`` (T+1, nx) and ``us`` (T, nu) in as the current trajectory (None keeps it)."""
        if xs is not None and xs is not self.xs:
            xs = np.asarray(xs, dtype=float)
            if xs.shape != self.xs.shape:
                raise InvalidInputError(f"xs must have shape {self.xs.shape}, got {xs.shape}")
            self.xs[:] = xs
            self._calc_valid = self._diff_valid = False
        if us is not None and us is not self.us:
            us = np.asarray(us, dtype=float)
            if us.shape != self.us.shape:
                raise InvalidInputError(f"us must have shape {self.us.shape}, got {us.shape}")
            self.us[:] = us
            self._calc_valid = self._diff_valid = False

    def calc(self, xs: np.ndarray | None = None, us: np.ndarray | None = None) -> float:
        """Evaluate every knot at (xs, us) (stored as the current trajectory); return the total cost.

        Also fills ``costs``, ``xnexts`` and the gaps ``fs``.
        """
        self.set_trajectory(xs, us)
        xs, us = self.xs, self.us
        if self._current_batch() is not None:
            for k, (m, d) in enumerate(zip(self.running_models, self.running_datas, strict=True)):
                m.calc_dynamics(d, xs[k], us[k])
            self.running_costs(xs, us)
        else:
            for k, (m, d) in enumerate(zip(self.running_models, self.running_datas, strict=True)):
                m.calc(d, xs[k], us[k])
        self.terminal_model.calc(self.terminal_data, xs[self.T], None)
        return self._gather()

    def running_costs(self, xs: np.ndarray, us: np.ndarray) -> float:
        """Costs of the running knots at (xs[k], us[k]) after their ``calc_dynamics`` there (the
        problem has a batch): batched, else knot by knot. Returns their sum, in knot order."""
        costs = self._current_batch().calc_costs(xs, us)
        if costs is None:
            costs = [m.calc_costs(d, xs[k], us[k]) for k, (m, d) in enumerate(zip(self.running_models, self.running_datas, strict=True))]
        total = 0.0
        for c in costs:
            total += c
        return total

    def _gather(self) -> float:
        """Collect costs, next states and gaps from the datas (after calc at xs, us)."""
        T, xs = self.T, self.xs
        datas = self.running_datas
        self.costs[:T] = [d.cost for d in datas]
        self.costs[T] = self.terminal_data.cost
        xn = self.xnexts
        for k, d in enumerate(datas):
            xn[k] = d.xnext
        self._first_gap()
        if self._vector_state:
            np.subtract(self.xnexts, xs[1:], out=self.fs[1:])
        else:
            st = self.state
            if type(st) is StateMultibody:  # StateMultibody.diff, the velocity rows at once
                fs, model, nq, nv, difference = self.fs, st.model, st.nq, st.nv, pin.difference
                fq, xq, xnq = fs[1:, :nv], xs[1:, :nq], xn[:, :nq]
                for k in range(T):
                    fq[k] = difference(model, xq[k], xnq[k])
                np.subtract(xn[:, nq:], xs[1:, nq:], out=fs[1:, nv:])
            else:
                for k in range(T):
                    self.fs[k + 1] = st.diff(xs[k + 1], self.xnexts[k])
        self.cost = float(self.costs.sum())
        self._calc_valid = True
        self._diff_valid = False
        return self.cost

    def _first_gap(self) -> None:
        """fs[0] = x0 ⊖ xs[0]."""
        if self._vector_state:
            np.subtract(self._x0, self.xs[0], out=self.fs[0])
        elif type(self.state) is StateMultibody:
            self.state.diff(self.xs[0], self._x0, out=self.fs[0])
        else:
            self.fs[0] = self.state.diff(self.xs[0], self._x0)

    def calc_diff(self, xs: np.ndarray | None = None, us: np.ndarray | None = None) -> None:
        """Derivatives of every knot at (xs, us) into the stacked buffers (calls ``calc`` if needed)."""
        if xs is not None and xs is not self.xs and not np.array_equal(xs, self.xs):
            self.set_trajectory(xs, None)
        if us is not None and us is not self.us and not np.array_equal(us, self.us):
            self.set_trajectory(None, us)
        if not self._calc_valid:
            self.calc()
        xs, us = self.xs, self.us
        batch = self._current_batch()
        batched = batch is not None and batch.calc_diff(xs, us)
        if not batched:
            if self._batch is not None and not self._batch_stale:  # a batch made again starts from a dirty L
                self._batch.mark_dirty()  # the knots below write the stacked L the batch also fills
            for k, (m, d, names) in enumerate(zip(self.running_models, self.running_datas, self._copy_fields, strict=True)):
                m.calc_diff(d, xs[k], us[k])
                for name in names:  # copy, never alias: a data may share its buffers internally
                    getattr(self, name)[k] = getattr(d, name)
        td = self.terminal_data
        self.terminal_model.calc_diff(td, xs[self.T], None)
        if "Lx" in self._copy_terminal:
            self.LxT[:] = td.Lx
        if "Lxx" in self._copy_terminal:
            self.LxxT[:] = td.Lxx
        nd = self.ndx
        F, L = self.F, self.L
        F[:, 1:, 0] = self.fs[1:]
        L[:, 1:, 0] = L[:, 0, 1:]
        if not (batched and getattr(batch, "lxu_zero", False)):  # a batch may leave Lxu = Luxᵀ = 0 itself
            L[:, 1 + nd :, 1 : 1 + nd] = L[:, 1 : 1 + nd, 1 + nd :].transpose(0, 2, 1)
        self.VT[1:, 0] = self.VT[0, 1:]
        self._diff_valid = True

    def rollout(self, us: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """States (T+1, nx) of the dynamics from x0 under ``us`` (the datas are overwritten)."""
        us = np.asarray(us, dtype=float)
        if us.shape != (self.T, self.nu):
            raise InvalidInputError(f"us must have shape {(self.T, self.nu)}, got {us.shape}")
        xs = np.empty((self.T + 1, self.nx)) if out is None else out
        xs[0] = self._x0
        for k, (m, d) in enumerate(zip(self.running_models, self.running_datas, strict=True)):
            m.calc(d, xs[k], us[k])
            xs[k + 1] = d.xnext
        self._calc_valid = self._diff_valid = False
        return xs

    # ------------------------------------------------------------------ helpers
    @property
    def gap_norm(self) -> float:
        """max |fs| (infinity norm of all the gaps) at the last ``calc``."""
        return float(np.abs(self.fs).max())
