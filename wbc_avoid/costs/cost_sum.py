"""Weighted sums of named cost terms ``weight * norm(residual(x, u))`` with Gauss–Newton derivatives.

``CostSum.calc`` returns ``Σ w_k norm_k(r_k)`` over the active terms;
``CostSum.calc_diff`` (after ``calc`` at the same point) fills

* ``Lx = Σ w Rxᵀ g``, ``Lu = Σ w Ruᵀ g`` (exact gradients),
* ``Lxx = Σ w Rxᵀ H Rx``, ``Lxu = Σ w Rxᵀ H Ru``, ``Luu = Σ w Ruᵀ H Ru``
  (Gauss–Newton: second derivatives of the residuals are dropped),

with ``g``, ``H`` the gradient and Hessian of each norm at its residual. At a
terminal knot ``u`` is None: ``Lu``, ``Lxu``, ``Luu`` are zero and a term whose
residual uses ``u`` is a configuration error.

Terms can be switched on and off, reweighted, added and removed by name.
Switching and reweighting never reallocate; after adding a term, data created
before must be recreated with :meth:`CostSum.create_data`.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator, Mapping
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from .._lazy import LazyAttribute
from ..errors import InvalidInputError, finite_vector
from . import CostConfigError
from .norms import _DERIVS, _VALUE, Norm, NormKind
from .residuals import (
    CoMPositionResidual,
    ControlResidual,
    FramePlacementData,
    FramePlacementResidual,
    FrameTranslationResidual,
    Residual,
    ResidualData,
    StateResidual,
    kinematic_needs,
    link_revisions,
    unlink_revisions,
)

__all__ = ["CostSum", "CostSumData", "CostTerm", "CostTermData"]

class Revision:
    """Edit counts of one :class:`CostSum`, which the batches over its knots compare with the
    counts they planned from. ``structure``: a term added, removed or renamed, its residual or
    norm replaced, a norm's kind or parameters edited in place, or a residual's frame changed (see
    :func:`~wbc_avoid.costs.residuals.link_revisions`);
    ``values``: a term's weight or activity changed. Setting a value it already has is no edit."""

    __slots__ = ("structure", "values")

    def __init__(self) -> None:
        self.structure = 0
        self.values = 0


def revisions(costs) -> tuple:
    """The :attr:`CostSum.revision` of each sum (None for a cost object without one): what a
    batch over these knots compares with the revisions it planned from."""
    return tuple(c.revision if type(c) is CostSum else None for c in costs)


class CostTerm:
    """One named term ``weight * norm(residual)``.

    Args:
        name: unique name inside a :class:`CostSum` (used for logging).
        residual: the residual model.
        norm: the norm applied to the residual (its dimension is checked).
        weight: finite, ≥ 0 (dimensionless multiplier of the norm's value).
        active: whether the term counts.
    """

    __slots__ = ("_name", "_residual", "_norm", "_weight", "_active", "_sums")

    def __init__(self, name: str, residual: Residual, norm: Norm, weight: float, active: bool = True) -> None:
        self._sums: tuple[Revision, ...] = ()  # the revisions of the sums holding this term
        if not isinstance(name, str) or not name:
            raise CostConfigError(f"cost term name must be a non-empty string, got {name!r}")
        if not isinstance(residual, Residual):
            raise CostConfigError(f"cost term {name!r}: residual must be a Residual, got {type(residual).__name__}")
        if not isinstance(norm, Norm):
            raise CostConfigError(f"cost term {name!r}: norm must be a Norm, got {type(norm).__name__}")
        norm.check_dim(residual.nr)
        self.name = name
        self.residual = residual
        self.norm = norm
        self.weight = weight
        self.active = active

    @property
    def name(self) -> str:
        """Name of the term."""
        return self._name

    @name.setter
    def name(self, value: str) -> None:
        self._name = value
        for r in self._sums:
            r.structure += 1

    @property
    def residual(self) -> Residual:
        """Residual model of the term."""
        return self._residual

    @residual.setter
    def residual(self, value: Residual) -> None:
        old = getattr(self, "_residual", None)
        if old is not None:
            unlink_revisions(old, self._sums)
        self._residual = value
        link_revisions(value, self._sums)
        for r in self._sums:
            r.structure += 1

    @property
    def norm(self) -> Norm:
        """Norm applied to the residual (its kind can also be changed in place)."""
        return self._norm

    @norm.setter
    def norm(self, value: Norm) -> None:
        old = getattr(self, "_norm", None)
        if old is not None:
            unlink_revisions(old, self._sums)
        self._norm = value
        link_revisions(value, self._sums)
        for r in self._sums:
            r.structure += 1

    @property
    def weight(self) -> float:
        """Weight of the term (≥ 0)."""
        return self._weight

    @weight.setter
    def weight(self, value: float) -> None:
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise CostConfigError(f"cost term {self.name!r}: weight must be a number, got {value!r}") from None
        if not math.isfinite(value) or value < 0.0:
            raise CostConfigError(f"cost term {self.name!r}: weight must be finite and >= 0, got {value}")
        if getattr(self, "_weight", None) != value:  # an unchanged value is no edit (batches keep their plan)
            self._weight = value
            for r in self._sums:
                r.values += 1

    @property
    def active(self) -> bool:
        """Whether the term contributes to the cost."""
        return self._active

    @active.setter
    def active(self, value: bool) -> None:
        value = bool(value)
        if getattr(self, "_active", None) is not value:
            self._active = value
            for r in self._sums:
                r.values += 1

    def __repr__(self) -> str:
        return f"CostTerm({self.name!r}, {self.residual!r}, {self.norm!r}, weight={self._weight}, active={self._active})"


class CostTermData:
    """Buffers of one term: residual data, norm gradient ``g`` (nr) and Hessian, value and cost.

    The norm's Hessian is kept structured, ``H = diag(hd) + beta u uᵀ`` (``beta`` is 0 but for
    L2 / L22); :attr:`H` assembles the dense nr x nr matrix on access. ``g`` and ``hd`` are
    written by :meth:`CostSum.calc_diff` for active terms (quadratic norm: ``g = r``, ``hd = 1``).
    """

    __slots__ = ("residual", "rdata", "g", "hd", "u", "beta", "_H", "_value", "_cost", "_owner")

    def __init__(self, term: CostTerm, g: np.ndarray | None = None, hd: np.ndarray | None = None) -> None:
        res = term.residual
        self.residual = res  # identifies the model this data belongs to
        self.rdata: ResidualData = res.create_data()
        self.g = np.zeros(res.nr) if g is None else g
        self.hd = np.zeros(res.nr) if hd is None else hd
        self.u = np.zeros(res.nr)
        self.beta = 0.0
        self._H = np.zeros((res.nr, res.nr))
        self._value = 0.0  # norm value (unweighted)
        self._cost = 0.0  # weight * value; 0 when inactive
        self._owner: CostSumData | None = None  # the sum's data (its values may be pending, see CostSumData)

    def _resolve_owner(self) -> None:
        o = self._owner
        if o is not None and o._pending is not None:
            o._resolve()

    value = LazyAttribute("_resolve_owner", "Norm value (unweighted) of the last calc.")
    cost = LazyAttribute("_resolve_owner", "weight * value of the last calc; 0 when inactive.")

    @property
    def H(self) -> np.ndarray:  # noqa: N802
        """Dense norm Hessian ``diag(hd) + beta u uᵀ`` of the last ``calc_diff`` (the same array at every access)."""
        H = self._H  # noqa: N806
        if self.beta != 0.0:
            np.multiply.outer(self.u, self.u, out=H)
            H *= self.beta
        else:
            H.fill(0.0)
        H.flat[:: H.shape[0] + 1] += self.hd
        return H


class _Slot:
    """Where one term's rows live in the stacked Gauss–Newton buffers of a :class:`CostSumData`."""

    __slots__ = (
        "name", "td", "rd", "nr", "kind", "rows", "g", "hd", "x", "xu", "rank", "rank_x", "rank_u", "weight", "unit_hd",
    )  # fmt: skip


# row groups of the stacked buffers
_GROUP_XQ, _GROUP_XF, _GROUP_XU, _GROUP_U, _GROUP_NONE = range(5)
_SPLIT_Q = False


def _velocity_free(res: Residual) -> bool:
    """True when the velocity columns (the last ndx/2) of ``res``'s ``Rx`` are known to stay zero.

    From the residual's ``uses_v`` when it declares it; else from the known calc_diff of the
    library's kinematic residuals, or the features of a symbolic residual (``Rx = (dg/dphi) Phi``).
    """
    uses_v = getattr(res, "uses_v", None)
    if uses_v is not None:
        return not uses_v
    if _STRUCTURE.get(type(res).calc_diff) is _Q_ONLY:
        return True
    sym = sys.modules.get(__package__ + ".symbolic")
    if sym is not None and isinstance(res, sym.SymbolicResidual):
        return not any(f.uses_v for f in res.features)
    return False


def _bindable() -> tuple[type, ...]:
    """Residual data types that only reach ``Rx``/``Ru`` through the attributes (no alias kept)."""
    types = [ResidualData, FramePlacementData]
    sym = sys.modules.get(__package__ + ".symbolic")
    if sym is not None:
        types.append(sym.SymbolicResidualData)
    return tuple(types)


class CostSumData:
    """Total cost and derivatives plus per-term data and values (by name).

    The Gauss–Newton products of all terms are done at once on stacked buffers: the rows of
    every term's ``Rx`` (and ``Ru``) and, per row, the weight, the norm gradient and the norm
    Hessian's diagonal (one more row per rank-one Hessian part, L2 / L22). Rows are grouped by
    structure: x-only residuals whose velocity columns are zero (only the nv x nv block of Lxx),
    other x-only residuals, residuals of x and u, u-only residuals. Where it is safe (the library's
    data types) a term's ``rdata.Rx`` / ``rdata.Ru`` are views of the stacked buffers, so residuals
    write their Jacobians in place; else they are copied there.
    """

    def __init__(self, ndx: int, nu: int, terms: Mapping[str, CostTerm]) -> None:
        self.cost = 0.0
        self.Lx = np.zeros(ndx)
        self.Lu = np.zeros(nu)
        self.Lxx = np.zeros((ndx, ndx))
        self.Lxu = np.zeros((ndx, nu))
        self.Luu = np.zeros((nu, nu))
        self._values: dict[str, float] = dict.fromkeys(terms, 0.0)  # weighted cost of each term
        # (V, C, k, names, term datas): a CostSumBatch's calc left the per-term values of this knot
        # in row k of its arrays V (unweighted) and C (weighted), copied into values / the terms
        # on first read
        self._pending: tuple | None = None
        nv = ndx // 2
        self._nv = nv
        # scratch (rank-one parts without a row of their own)
        self._x = np.zeros(ndx)
        self._u = np.zeros(nu)
        self._vx = np.zeros(ndx)
        self._vu = np.zeros(nu)

        # ---- row layout: groups xq | xf | xu | u, a term's rows then its rank-one row
        groups: list[list[tuple[str, CostTerm, int]]] = [[] for _ in range(5)]
        for name, t in terms.items():
            res = t.residual
            if res.uses_x and res.uses_u:
                grp = _GROUP_XU
            elif res.uses_x:
                grp = _GROUP_XQ if _SPLIT_Q and ndx % 2 == 0 and _velocity_free(res) else _GROUP_XF
            elif res.uses_u:
                grp = _GROUP_U
            else:
                grp = _GROUP_NONE
            groups[grp].append((name, t, res.nr + (1 if t.norm.rank_one else 0)))
        sizes = [sum(n for _, _, n in grp) for grp in groups]
        nq, nf, nb, nuo = sizes[:4]
        rows = nq + nf + nb + nuo
        self._W = np.zeros(rows)  # weight of every row
        self._G = np.zeros(rows)  # norm gradient (0 on rank-one rows)
        self._Hd = np.zeros(rows)  # norm Hessian diagonal (beta on rank-one rows)
        self._GW = np.zeros(rows)
        self._C = np.zeros(rows)
        self._Xq = np.zeros((nq, ndx))
        self._Xf = np.zeros((nf + nb, ndx))
        self._U = np.zeros((nb + nuo, nu))
        self._Aq = np.zeros((nq, nv))
        self._Af = np.zeros((nf + nb, ndx))
        self._Au = np.zeros((nb + nuo, nu))
        self._Tq = np.zeros((nv, nv))
        self._tq = np.zeros(nv)
        self._sizes = (nq, nf, nb, nuo)
        self._q = slice(0, nq)
        self._f = slice(nq, nq + nf + nb)
        self._b = slice(nq + nf, nq + nf + nb)
        self._uo = slice(nq + nf, rows)
        self._Cq = self._C[self._q, None]
        self._Cf = self._C[self._f, None]
        self._Cu = self._C[self._uo, None]

        bindable = _bindable()
        self.terms: dict[str, CostTermData] = {}
        self._slots: list[_Slot] = []
        start = 0
        for grp, members in enumerate(groups):
            for name, t, n in members:
                res, nr = t.residual, t.residual.nr
                s = _Slot()
                s.name, s.nr, s.kind, s.rows = name, nr, grp, slice(start, start + n)
                s.g, s.hd = self._G[start : start + nr], self._Hd[start : start + nr]
                td = CostTermData(t, s.g, s.hd)
                td._owner = self
                rd = td.rdata
                s.td, s.rd = td, rd
                s.x = s.xu = s.rank_x = s.rank_u = None
                bind = type(rd) in bindable
                if grp in (_GROUP_XQ, _GROUP_XF, _GROUP_XU):
                    buf, off = (self._Xq, start) if grp == _GROUP_XQ else (self._Xf, start - nq)
                    s.x = buf[off : off + nr]
                    s.rank_x = buf[off + nr] if n > nr else None
                    if bind:
                        s.x[...] = rd.Rx
                        rd.Rx = s.x
                if grp in (_GROUP_XU, _GROUP_U):
                    off = start - nq - nf
                    s.xu = self._U[off : off + nr]
                    s.rank_u = self._U[off + nr] if n > nr else None
                    if bind:
                        s.xu[...] = rd.Ru
                        rd.Ru = s.xu
                s.rank = start + nr if n > nr else -1
                s.weight = None  # weight written into the row weights (None: rows switched off)
                s.unit_hd = False  # hd holds the quadratic norm's ones
                self.terms[name] = td
                self._slots.append(s)
                start += n
        self.terms = {name: self.terms[name] for name in terms}  # insertion order of the sum
        self._make_views()

    @property
    def values(self) -> dict[str, float]:
        """Weighted cost of each term (by name) of the last calc."""
        if self._pending is not None:
            self._resolve()
        return self._values

    def _resolve(self) -> None:
        """Copy the per-term values a :class:`CostSumBatch` calc left pending into the terms and ``values``."""
        V, C, k, names, tdatas = self._pending  # noqa: N806
        self._pending = None
        values = self._values
        for name, td, v, c in zip(names, tdatas, V[k].tolist(), C[k].tolist(), strict=True):
            td._value = v
            td._cost = c
            values[name] = c

    def _make_views(self) -> None:
        nv = self._nv
        self._Lxx_qq = self.Lxx[:nv, :nv]
        self._Lx_q = self.Lx[:nv]

    def _bind_buffers(self, **buffers: np.ndarray) -> None:
        """Use the given arrays (same shapes, any strides) as Lx, Lu, Lxx, Lxu, Luu (contents kept)."""
        for name, buf in buffers.items():
            old = getattr(self, name)
            if buf.shape != old.shape:
                raise InvalidInputError(f"{name}: buffer of shape {buf.shape}, expected {old.shape}")
            if buf is not old:
                buf[...] = old
                setattr(self, name, buf)
        self._make_views()

    def _switch_off(self, s: _Slot) -> None:
        """Zero a term's row weights, gradient and Hessian (its stale Jacobian rows then add exact zeros)."""
        rows = s.rows
        self._W[rows] = 0.0
        self._G[rows] = 0.0
        self._Hd[rows] = 0.0
        s.weight = None
        s.unit_hd = False
        for view in (s.rank_x, s.rank_u):
            if view is not None:
                view.fill(0.0)
        for view in (s.x, s.xu):  # 0 * inf would not vanish
            if view is not None and not np.isfinite(view).all():
                view.fill(0.0)


class CostSum:
    """Named cost terms on a state space with ``nu`` controls.

    Args:
        state: ``StateMultibody`` or ``StateVector`` (gives nx and ndx).
        nu: control dimension.
        terminal: a terminal cost: terms whose residual uses u are refused.
        compiled: how a horizon of knots with this sum evaluates it (:class:`~wbc_avoid.dynamics.integrated._KnotBatch`):
            None (default) the numeric batch (:class:`~wbc_avoid.costs.horizon.HorizonCostBatch`,
            features from Pinocchio); "vm" or "c" the compiled knot
            (:class:`~wbc_avoid.costs.compiled_knot.CompiledHorizonCosts`, one CasADi function of
            the state for the terms it can write) in CasADi's virtual machine or C-compiled with
            the system compiler (cached on disk). The same numbers up to rounding. A sum evaluated
            alone (:meth:`calc`, :meth:`calc_diff`) always takes the numeric path.
    """

    def __init__(self, state, nu: int, *, terminal: bool = False, compiled: str | None = None) -> None:
        if int(nu) != nu or nu < 0:
            raise CostConfigError(f"CostSum: nu must be an integer >= 0, got {nu!r}")
        if compiled not in (None, "vm", "c"):
            raise CostConfigError(f"CostSum: compiled must be None, 'vm' or 'c', got {compiled!r}")
        self.state = state
        self.nx, self.ndx, self.nu = int(state.nx), int(state.ndx), int(nu)
        self.terminal = bool(terminal)
        self.compiled = compiled
        self._terms: dict[str, CostTerm] = {}
        self._revision = Revision()

    @property
    def revision(self) -> tuple[int, int]:
        """The sum's edit counts ``(structure, values)`` (:class:`Revision`)."""
        return self._revision.structure, self._revision.values

    # ------------------------------------------------------------ containers
    @property
    def terms(self) -> Mapping[str, CostTerm]:
        """Read-only view of the terms by name, in insertion order."""
        return MappingProxyType(self._terms)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._terms)

    @property
    def active_names(self) -> tuple[str, ...]:
        return tuple(n for n, t in self._terms.items() if t.active)

    def __len__(self) -> int:
        return len(self._terms)

    def __contains__(self, name: object) -> bool:
        return name in self._terms

    def __iter__(self) -> Iterator[CostTerm]:
        return iter(self._terms.values())

    def __getitem__(self, name: str) -> CostTerm:
        return self._get(name)

    def kinematic_needs(self) -> tuple[str, tuple[int, ...] | None]:
        """The Pinocchio kinematics the terms read: ``(level, frames)``, the highest
        :func:`~wbc_avoid.costs.residuals.kinematic_level` of their residuals (every term, active or
        not; ``"none"`` without terms) and the union of their
        :func:`~wbc_avoid.costs.residuals.kinematic_frames` (None: any frame; residuals of level
        ``"none"`` read no frame). The knots of :mod:`wbc_avoid.dynamics.integrated` update only
        that much before ``calc``. Cached until a term or sum is edited (a residual's declarations
        are read when its term is added or edited)."""
        cached = self.__dict__.get("_needs_cache")
        if cached is not None and cached[0] == self._revision.structure:
            return cached[1]
        needs = kinematic_needs(t._residual for t in self._terms.values())
        self._needs_cache = (self._revision.structure, needs)
        return needs

    def kinematic_level(self) -> str:
        """The level of :meth:`kinematic_needs`."""
        return self.kinematic_needs()[0]

    @property
    def knot_parameters(self) -> Mapping[str, int]:
        """The knot parameters the terms' residuals read (every term, active or not), name -> size
        (see :mod:`~wbc_avoid.costs.residuals`)."""
        return MappingProxyType({name: size for name, (size, _) in self._parameter_readers().items()})

    def set_knot_parameter(self, name: str, value) -> None:
        """Set the knot parameter ``name`` on every term whose residual reads it (active or not);
        InvalidInputError where no term reads it or the value does not fit."""
        readers = self._parameter_readers().get(name)
        if readers is None:
            raise InvalidInputError(f"no cost term reads the knot parameter {name!r}; the terms read {sorted(self._parameter_readers())}")
        self._set_knot_parameter(name, finite_vector(value, readers[0], f"CostSum: knot parameter {name!r}"))

    def _set_knot_parameter(self, name: str, value: np.ndarray) -> None:
        """Hand the checked value of a knot parameter the terms read to each term that reads it."""
        for res in self._parameter_readers()[name][1]:
            res._set_knot_parameter(name, value)

    def _parameter_readers(self) -> dict[str, tuple[int, tuple[Residual, ...]]]:
        """name -> (size, the residuals that read it), cached until a term is edited."""
        cached = self.__dict__.get("_readers_cache")
        if cached is not None and cached[0] == self._revision.structure:
            return cached[1]
        readers: dict[str, tuple[int, tuple[Residual, ...]]] = {}
        for t in self._terms.values():
            for name, size in t._residual.knot_parameters.items():
                known = readers.get(name, (size, ()))
                if known[0] != size:
                    raise CostConfigError(
                        f"cost term {t.name!r} reads the knot parameter {name!r} with size {size}, another term with size {known[0]}"
                    )
                readers[name] = (size, (*known[1], t._residual))
        self._readers_cache = (self._revision.structure, readers)
        return readers

    def _get(self, name: str) -> CostTerm:
        try:
            return self._terms[name]
        except KeyError:
            raise CostConfigError(f"no cost term {name!r}; terms: {list(self._terms)}") from None

    # ---------------------------------------------------------------- editing
    def add(self, term: CostTerm) -> CostTerm:
        """Add a term; its name must be new and its sizes must match. Returns the term."""
        if not isinstance(term, CostTerm):
            raise CostConfigError(f"CostSum.add takes a CostTerm, got {type(term).__name__}")
        if term.name in self._terms:
            raise CostConfigError(f"cost term {term.name!r} already exists")
        res = term.residual
        if res.ndx != self.ndx or res.nu != self.nu:
            raise CostConfigError(
                f"cost term {term.name!r}: residual has ndx={res.ndx}, nu={res.nu}; the sum has ndx={self.ndx}, nu={self.nu}"
            )
        if self.terminal and res.uses_u:
            raise CostConfigError(f"cost term {term.name!r}: its residual uses u, which a terminal cost does not have")
        known = self.knot_parameters
        for name, size in res.knot_parameters.items():
            if known.get(name, size) != size:
                raise CostConfigError(
                    f"cost term {term.name!r} reads the knot parameter {name!r} with size {size}; the sum's other terms read {known[name]}"
                )
        self._terms[term.name] = term
        rev = self._revision
        term._sums = (*term._sums, rev)
        link_revisions(res, (rev,))
        link_revisions(term.norm, (rev,))
        rev.structure += 1
        return term

    def remove(self, name: str) -> CostTerm:
        """Remove a term by name and return it. Existing data stays usable."""
        self._get(name)
        term = self._terms.pop(name)
        rev = self._revision
        sums = list(term._sums)
        sums.remove(rev)
        term._sums = tuple(sums)
        unlink_revisions(term.residual, (rev,))
        unlink_revisions(term.norm, (rev,))
        rev.structure += 1
        return term

    def set_active(self, name: str, active: bool = True) -> None:
        """Switch a term on or off (no reallocation)."""
        self._get(name).active = active

    def set_weight(self, name: str, weight: float) -> None:
        """Change a term's weight."""
        self._get(name).weight = weight

    # ------------------------------------------------------------------- data
    def create_data(self) -> CostSumData:
        """Preallocated buffers for every term (active or not) and for the totals."""
        return CostSumData(self.ndx, self.nu, self._terms)

    def _term_data(self, cdata: CostSumData, term: CostTerm) -> CostTermData:
        td = cdata.terms.get(term.name)
        if td is None or td.residual is not term.residual:
            raise CostConfigError(f"cost data predates term {term.name!r}; call create_data() again")
        return td

    def _check(self, x: np.ndarray, u: np.ndarray | None) -> None:
        if x.shape != (self.nx,) if isinstance(x, np.ndarray) else np.shape(x) != (self.nx,):
            raise InvalidInputError(f"x must have shape ({self.nx},), got {np.shape(x)}")
        if u is not None and (u.shape != (self.nu,) if isinstance(u, np.ndarray) else np.shape(u) != (self.nu,)):
            raise InvalidInputError(f"u must have shape ({self.nu},), got {np.shape(u)}")

    def _needs_u(self, term: CostTerm, u: np.ndarray | None) -> None:
        if u is None and term.residual.uses_u:
            raise CostConfigError(f"cost term {term.name!r} uses u but u is None (terminal knot)")

    # ------------------------------------------------------------ evaluation
    def calc(self, cdata: CostSumData, x: np.ndarray, u: np.ndarray | None = None, pin_data: pin.Data | None = None) -> float:
        """Total cost ``Σ w norm(r)`` over active terms; stores per-term values in ``cdata.values``."""
        self._check(x, u)
        total = 0.0
        values, tdatas = cdata.values, cdata.terms  # (values resolves what a batch left pending)
        for name, term in self._terms.items():
            td = tdatas.get(name)
            res = term.residual
            if td is None or td.residual is not res:
                self._term_data(cdata, term)  # raises
            if not term._active:
                td.cost = 0.0
                values[name] = 0.0
                continue
            if u is None and res.uses_u:
                self._needs_u(term, u)
            rd = td.rdata
            res.calc(rd, x, u, pin_data)
            norm = term.norm
            td.value = value = _VALUE[norm.kind](rd.r, norm.p, norm.q)
            td.cost = c = term._weight * value
            values[name] = c
            total += c
        cdata.cost = total
        return total

    def calc_diff(self, cdata: CostSumData, x: np.ndarray, u: np.ndarray | None = None, pin_data: pin.Data | None = None) -> None:
        """Gauss–Newton gradient and Hessian; ``calc`` has been called at the same (x, u).

        Every active term writes its residual Jacobian rows, weight, norm gradient and norm
        Hessian diagonal (plus a rank-one row for L2 / L22) into the data's stacked buffers;
        the totals are then a few matrix products over all terms at once (see
        :class:`CostSumData`): ``Lxx = Xᵀ diag(w hd) X``, ``Lx = Xᵀ (w g)``, and the same
        with the ``Ru`` rows, the x-only residuals with zero velocity columns touching only
        the configuration block.
        """
        self._check(x, u)
        with_u = u is not None
        terms = self._terms
        W, G, Hd = cdata._W, cdata._G, cdata._Hd  # noqa: N806
        deferred = None
        matched = 0
        for s in cdata._slots:
            term = terms.get(s.name)
            if term is None or not term._active:
                if s.weight is not None:
                    cdata._switch_off(s)
                matched += term is not None
                continue
            matched += 1
            res, td, rd = term.residual, s.td, s.rd
            if td.residual is not res:
                self._term_data(cdata, term)  # raises
            if not with_u and res.uses_u:
                self._needs_u(term, u)
            res.calc_diff(rd, x, u, pin_data)
            if s.x is not None and rd.Rx is not s.x:
                np.copyto(s.x, rd.Rx)
            if s.xu is not None and rd.Ru is not s.xu:
                np.copyto(s.xu, rd.Ru)
            w = term._weight
            if s.weight != w:
                W[s.rows] = w
                s.weight = w
            norm = term.norm
            if norm.kind is _QUADRATIC:
                np.copyto(s.g, rd.r)
                if not s.unit_hd:
                    s.hd.fill(1.0)
                    s.unit_hd = True
                    if s.rank >= 0:
                        Hd[s.rank] = 0.0
                td.beta = 0.0
                continue
            s.unit_hd = False
            td.beta = beta = _DERIVS[norm.kind](rd.r, norm.p, norm.q, s.g, s.hd, td.u)
            if s.rank >= 0:
                if beta != 0.0:
                    if s.rank_x is not None:
                        np.dot(td.u, s.x, out=s.rank_x)
                    if s.rank_u is not None:
                        np.dot(td.u, s.xu, out=s.rank_u)
                Hd[s.rank] = beta
            elif beta != 0.0:  # the norm changed to a rank-one kind after the data was made
                deferred = [] if deferred is None else deferred
                deferred.append((s, w * beta))
        if matched != len(terms):
            for term in terms.values():
                self._term_data(cdata, term)  # raises for the term the data predates

        Lx, Lu, Lxx, Lxu, Luu = cdata.Lx, cdata.Lu, cdata.Lxx, cdata.Lxu, cdata.Luu
        GW, C = cdata._GW, cdata._C  # noqa: N806
        np.multiply(W, G, out=GW)
        np.multiply(W, Hd, out=C)
        nq, nf, nb, nuo = cdata._sizes
        if nf + nb:
            Xf, Af = cdata._Xf, cdata._Af  # noqa: N806
            np.multiply(Xf, cdata._Cf, out=Af)
            np.matmul(Xf.T, Af, out=Lxx)
            np.matmul(GW[cdata._f], Xf, out=Lx)
        else:
            Lxx.fill(0.0)
            Lx.fill(0.0)
        if nq:
            nv = cdata._nv
            Xq, Aq = cdata._Xq[:, :nv], cdata._Aq  # noqa: N806
            np.multiply(Xq, cdata._Cq, out=Aq)
            if nf + nb:
                np.matmul(Xq.T, Aq, out=cdata._Tq)
                cdata._Lxx_qq += cdata._Tq
                np.matmul(GW[cdata._q], Xq, out=cdata._tq)
                cdata._Lx_q += cdata._tq
            else:
                np.matmul(Xq.T, Aq, out=cdata._Lxx_qq)
                np.matmul(GW[cdata._q], Xq, out=cdata._Lx_q)
        if with_u and nb + nuo:
            U, Au = cdata._U, cdata._Au  # noqa: N806
            np.multiply(U, cdata._Cu, out=Au)
            np.matmul(U.T, Au, out=Luu)
            np.matmul(GW[cdata._uo], U, out=Lu)
            if nb:
                np.matmul(cdata._Xf[nf:].T, Au[:nb], out=Lxu)
            else:
                Lxu.fill(0.0)
        else:
            Lu.fill(0.0)
            Luu.fill(0.0)
            Lxu.fill(0.0)
        if deferred:
            self._rank_one(cdata, deferred, with_u)

    @staticmethod
    def _rank_one(cdata: CostSumData, deferred, with_u: bool) -> None:
        """Add ``c v vᵀ``, v = [Rx Ru]ᵀ u, for rank-one Hessian parts without a row of their own."""
        vx, vu = cdata._vx, cdata._vu
        for s, c in deferred:
            u = s.td.u
            has_x, has_u = s.x is not None, s.xu is not None and with_u
            if has_x:
                np.dot(u, s.x, out=vx)
                cdata.Lxx += c * np.multiply.outer(vx, vx)
            if has_u:
                np.dot(u, s.xu, out=vu)
                cdata.Luu += c * np.multiply.outer(vu, vu)
                if has_x:
                    cdata.Lxu += c * np.multiply.outer(vx, vu)


# Sparsity of the library's residuals, keyed by their calc_diff implementation (a subclass
# overriding calc_diff falls back to the dense path).
_QUADRATIC = NormKind.QUADRATIC
_Q_ONLY, _STATE, _CONTROL = "q_only", "state", "control"
_STATE_FF = "state_ff"  # a multibody state residual whose dDifference is I but for a 6 x 6 block (its ``_ff``)
_STRUCTURE = {
    CoMPositionResidual.calc_diff: _Q_ONLY,
    FrameTranslationResidual.calc_diff: _Q_ONLY,
    FramePlacementResidual.calc_diff: _Q_ONLY,
    StateResidual.calc_diff: _STATE,
    ControlResidual.calc_diff: _CONTROL,
}


def _fused_kind(res: Residual) -> str | None:
    """The residual's kind for :meth:`CostSumBatch.calc_residuals` / :meth:`CostSumBatch.calc_diff_residuals`
    (exact library classes only: a subclass may override calc), or None (its own methods are called)."""
    t = type(res)
    if t is StateResidual and res._multibody:
        return _STATE_FF if res._ff is not None else _STATE
    if t is ControlResidual:
        return _CONTROL
    if t is CoMPositionResidual:
        return _F_COM
    if t is FrameTranslationResidual:
        return _F_FRAME
    return None


_F_COM, _F_FRAME = "com", "frame_translation"


def _terms_as_planned(c: CostSum, cdata: CostSumData, residuals: tuple, tdatas: tuple) -> list[CostTerm] | None:
    """A knot's terms when the sum still holds exactly the planned residuals and term datas, in
    order (a batch's structure check), else None."""
    terms = list(c._terms.values())
    if len(terms) != len(residuals):
        return None
    held = cdata.terms
    for t, res, td in zip(terms, residuals, tdatas, strict=True):
        if t._residual is not res or held.get(t._name) is not td:
            return None
    return terms


def _knot_costs(V, W, C, tot, cdatas, names, tdatas) -> list[float]:  # noqa: N803
    """Weighted costs ``C = W V`` (T knots x terms) and each knot's total in the per-knot order of the sum
    into ``tot``; every cost data gets its ``cost`` and its per-term values pending (copied on first
    read, :meth:`CostSumData._resolve`: V, C keep them until the next call). Returns the totals."""
    np.multiply(W, V, out=C)
    tot[:] = C[:, 0]
    for j in range(1, C.shape[1]):
        tot += C[:, j]
    tl = tot.tolist()
    for k, (cd, c, tds) in enumerate(zip(cdatas, tl, tdatas, strict=True)):
        cd.cost = c
        cd._pending = (V, C, k, names, tds)
    return tl


class CostSumBatch:
    """Gauss–Newton derivatives of the costs of T knots at once, written into stacked arrays.

    Built by a problem-level batch (see :class:`wbc_avoid.dynamics.integrated.IntegratedActionModel`)
    for knots whose :class:`CostSum` objects have the same terms (names, residual kinds, sizes) with
    quadratic norms and the library's sparse residuals (state, control, CoM, frame translation /
    placement). Per call, :meth:`prepare` checks that the structure still holds (terms can be
    edited, switched or reweighted between calls) and gathers the weights; the caller then runs
    each term's residual ``calc_diff`` per knot (``knot_terms[k]``, after the kinematics contract of
    :mod:`wbc_avoid.kinematics`), or :meth:`calc_diff_residuals` for all of them, and :meth:`finish`
    does the products for all knots with a few batched numpy calls: the same numbers as
    :meth:`CostSum.calc_diff` knot by knot, up to the rounding of the summation order.

    The costs themselves (the ``calc`` half): after each term's residual ``calc`` per knot (the
    residual datas' ``r`` are views of stacked arrays; :meth:`calc_residuals` runs them all),
    :meth:`finish_calc` computes the quadratic
    norms and weights of all knots at once and fills every cost data's ``cost``, ``values`` and the
    terms' ``value``/``cost``, as :meth:`CostSum.calc` does.

    ``L`` is the problem's (T, n, n) homogeneous cost array (``L[k, 0, 1:1+ndx]`` is Lx, ...);
    the knots' cost datas must have their buffers bound to its views.
    """

    def __init__(self, costs: list[CostSum], cdatas: list[CostSumData], L: np.ndarray, plan) -> None:  # noqa: N803
        self.costs, self.cdatas, self.L = costs, cdatas, L
        self._names, self._kinds, self._rows = plan
        T, ndx, nu = len(costs), costs[0].ndx, costs[0].nu
        self.T, self.ndx, self.nu, self.nv = T, ndx, nu, ndx // 2
        nt = len(self._names)
        self.W = np.zeros((T, nt))
        self.knot_terms: list[list[tuple[Residual, ResidualData]]] = []
        self._residuals = []
        for c, cd in zip(costs, cdatas, strict=True):
            terms = list(c._terms.values())
            self._residuals.append(tuple(t.residual for t in terms))
            self.knot_terms.append([(t.residual, cd.terms[t.name].rdata) for t in terms])
        nv = self.nv
        # The residual datas of every knot write straight into stacked arrays: ``rd.r`` and
        # ``rd.Rx`` become views of R_j (T, nr) and RX_j (T, nr, ndx) per term j (contents kept;
        # a per-knot CostSum.calc_diff then copies them into its own rows, as for any unbound data).
        # The sqrt(w)-scaled configuration Jacobians / residuals of the q-only and state terms go
        # into S / sr, one multiply per term. A state term whose configuration Jacobian is the
        # identity but for its free-flyer block (_STATE_FF) is added separately: only that block
        # is a product, the rest is its weight on the diagonal.
        rows = sum(self._rows[j] for j, kd in enumerate(self._kinds) if kd in (_Q_ONLY, _STATE))
        self._S = np.zeros((T, rows, nv))
        self._sr = np.zeros((T, rows))
        self._sqw = np.zeros((T, 1))
        self._xq = np.zeros((T, 1, nv))
        self._gather = []  # (term index, kind, row offset, nr, R_j, RX_j)
        off = 0
        for j, kd in enumerate(self._kinds):
            rds = [kt[j][1] for kt in self.knot_terms]
            nr = self._rows[j]
            R = np.zeros((T, nr))  # noqa: N806
            RX = np.zeros((T, nr, ndx)) if kd is not _CONTROL else None  # noqa: N806
            for k, rd in enumerate(rds):
                R[k] = rd.r
                rd.r = R[k]
                if RX is not None:
                    RX[k] = rd.Rx
                    rd.Rx = RX[k]
            if kd is _STATE:
                self._gather.append((j, kd, off, nv, R, RX))
                off += nv
            elif kd is _Q_ONLY:
                self._gather.append((j, kd, off, nr, R, RX))
                off += nr
            elif kd is _STATE_FF:
                self._gather.append((j, kd, 0, 0, R, RX))
            else:  # control
                self._gather.append((j, kd, 0, 0, R, None))
        self._Rs = [R for _, _, _, _, R, _ in self._gather]  # noqa: N806
        # Per term: the residual of every knot, its fused kind (the same at every knot, else None)
        # and a (T, size) buffer for the references gathered per call.
        self._fused = []
        for j in range(nt):
            res_j = [r[j] for r in self._residuals]
            kinds = {_fused_kind(r) for r in res_j}
            kind = kinds.pop() if len(kinds) == 1 else None
            size = {_STATE: nv, _STATE_FF: nv, _CONTROL: nu, _F_COM: 3, _F_FRAME: 3}.get(kind, 0)
            rds = [kt[j][1] for kt in self.knot_terms]
            self._fused.append((kind, res_j, rds, self._gather[j][4], self._gather[j][5], np.zeros((T, size))))
        self._tdatas = [tuple(cd.terms[name] for name in self._names) for cd in cdatas]
        self._V = np.zeros((T, nt))  # unweighted norm values
        self._Cv = np.zeros((T, nt))  # weighted
        self._tot = np.zeros(T)
        self._norms: tuple = ()
        self._stamp, self._ok = None, False
        self._rv = np.zeros((T, nv))
        self._ru = np.zeros((T, nu))
        self._iv = np.arange(1 + nv, 1 + ndx)
        self._iu = np.arange(1 + ndx, 1 + ndx + nu)
        self._ij = np.arange(1 + 6, 1 + nv)  # the 1-dof joints' configuration diagonal (_STATE_FF)
        self._x6 = np.zeros((T, 1, 6))
        self._j6 = np.zeros((T, 6, 6))
        # L holds entries only this batch writes (zeros elsewhere) unless another path wrote it
        # since the last finish (see mark_dirty); then finish clears all of it once.
        self._dirty = True

    @classmethod
    def create(cls, costs, cdatas, L) -> CostSumBatch | None:  # noqa: N803
        """The batch, or None when these costs do not fit it (then use :meth:`CostSum.calc_diff`)."""
        if not costs or any(type(c) is not CostSum for c in costs) or any(type(cd) is not CostSumData for cd in cdatas):
            return None
        plan = cls._plan(costs[0])
        if plan is None or any(cls._plan(c) != plan for c in costs[1:]):
            return None
        for cd in cdatas:
            if cd.Lx.base is None or not np.shares_memory(cd.Lxx, L):
                return None
        return cls(list(costs), list(cdatas), L, plan)

    @staticmethod
    def _plan(c: CostSum):
        if c.terminal or c.ndx % 2 or not c._terms:
            return None
        names, kinds, rows = [], [], []
        for name, t in c._terms.items():
            res = t.residual
            kind = _STRUCTURE.get(type(res).calc_diff)
            if kind is None or (kind is _STATE and not res._multibody) or t.norm.kind is not _QUADRATIC:
                return None
            if kind is _STATE and res._ff is not None:
                kind = _STATE_FF
            names.append(name)
            kinds.append(kind)
            rows.append(res.nr)
        return tuple(names), tuple(kinds), tuple(rows)

    def prepare(self) -> bool:
        """True when every knot still has the planned terms, all active and quadratic (weights gathered).

        The full check runs only after an edit of some sum (:attr:`CostSum.revision`); else
        only the kinds of the (distinct) norms are checked, which can change in place.
        """
        stamp = revisions(self.costs)
        if self._stamp == stamp:
            if self._ok:
                for norm in self._norms:
                    if norm.kind is not _QUADRATIC:
                        return False
            return self._ok
        self._ok = ok = self._check()
        self._stamp = stamp
        return ok

    def _check(self) -> bool:
        W = self.W  # noqa: N806
        norms = {}
        for k, c in enumerate(self.costs):
            terms = _terms_as_planned(c, self.cdatas[k], self._residuals[k], self._tdatas[k])
            if terms is None:
                return False
            for j, t in enumerate(terms):
                norm = t._norm
                if not t._active or norm.kind is not _QUADRATIC:
                    return False
                W[k, j] = t._weight
                norms[id(norm)] = norm
        self._norms = tuple(norms.values())
        return True

    def finish_calc(self) -> list[float]:
        """Costs of every knot after the residuals' calc at each knot (``prepare`` was True): the
        knots' totals (returned), their cost datas' ``cost`` and ``values`` and the terms'
        ``value`` (unweighted 0.5 |r|²) and ``cost``, as :meth:`CostSum.calc` knot by knot."""
        V, C, tot, W = self._V, self._Cv, self._tot, self.W  # noqa: N806
        for j, R in enumerate(self._Rs):  # noqa: N806
            np.einsum("ij,ij->i", R, R, out=V[:, j])
        V *= 0.5
        return _knot_costs(V, W, C, tot, self.cdatas, self._names, self._tdatas)

    def calc_residuals(self, xs: np.ndarray, us: np.ndarray, pin_datas: list) -> None:
        """Every term's residual ``calc`` at every knot (``xs[k]``, ``us[k]``, ``pin_datas[k]``, after the
        kinematics there): the library's residuals evaluated term by term over all knots (the same
        numbers as their ``calc``), any other residual by its own ``calc``.

        The references (read at every call: they can be edited in place) and the CoM and frame
        positions are gathered with one ``np.concatenate`` per term; the positions from views of
        the Pinocchio datas' own storage (see :meth:`_position_views`) when it has them."""
        xs = xs[: self.T]  # a problem's xs has the terminal state too
        nq, nv = xs.shape[1] - self.nv, self.nv
        concatenate = np.concatenate
        for j, (kind, res_j, rds, R, _, ref) in enumerate(self._fused):  # noqa: N806
            if kind is _STATE or kind is _STATE_FF:
                difference = pin.difference
                for k, res in enumerate(res_j):
                    R[k, :nv] = difference(res.state.model, res._q_ref, xs[k, :nq])
                concatenate([res._v_ref for res in res_j], out=ref.reshape(-1))
                np.subtract(xs[:, nq:], ref, out=R[:, nv:])
            elif kind is _CONTROL:
                concatenate([res._u_ref for res in res_j], out=ref.reshape(-1))
                np.subtract(us, ref, out=R)
            elif kind is _F_COM or kind is _F_FRAME:
                views = self._position_views(j, kind, res_j, pin_datas)
                if views is not None:
                    concatenate(views, out=R.reshape(-1))
                elif kind is _F_COM:
                    for k in range(len(res_j)):
                        R[k] = pin_datas[k].com[0]
                else:
                    for k, res in enumerate(res_j):
                        R[k] = pin_datas[k].oMf[res.frame_id].translation
                concatenate([res._ref for res in res_j], out=ref.reshape(-1))
                R -= ref
            else:
                for k, (res, rd) in enumerate(zip(res_j, rds, strict=True)):
                    res.calc(rd, xs[k], us[k], pin_datas[k])

    def _position_views(self, j: int, kind: str, res_j, pin_datas: list) -> list | None:
        """Term j's CoM (``pin_data.com[0]``) or frame positions (``pin_data.oMf[frame].translation``)
        of every knot as arrays viewing the Pinocchio datas' storage (the bindings return references
        there; they stay valid as long as the datas, which the cache holds), cached per list of datas
        and the sums' revisions at the last :meth:`prepare` (a frame id change is an edit); None when
        the bindings return copies."""
        cache = self.__dict__.setdefault("_pos_views", {})
        hit = cache.get(j)
        stamp = self._stamp  # the sums' revisions at the last prepare, which precedes every calc
        if hit is not None and hit[0] is pin_datas and hit[1] == stamp:
            return hit[2]
        if kind is _F_COM:
            get = [lambda k: pin_datas[k].com[0]] * len(res_j)
        else:
            get = [lambda k, f=res.frame_id: pin_datas[k].oMf[f].translation for res in res_j]
        views = [g(k) for k, g in enumerate(get)]
        for k, (g, v) in enumerate(zip(get, views, strict=True)):
            again = g(k)
            # a view of the datas' storage: two reads share memory (copies would not)
            if v.shape != (3,) or v.dtype != np.float64 or not np.shares_memory(v, again):
                views = None
                break
        cache[j] = (pin_datas, stamp, views)
        return views

    def calc_diff_residuals(self, xs: np.ndarray, us: np.ndarray, pin_datas: list) -> None:
        """Every term's residual ``calc_diff`` at every knot (after :meth:`calc_residuals` and the
        kinematics derivatives there): as :meth:`calc_residuals`, the library's residuals term by
        term (the same numbers as their ``calc_diff``), any other by its own ``calc_diff``."""
        xs = xs[: self.T]
        nq, nv = xs.shape[1] - self.nv, self.nv
        arg1 = pin.ARG1
        for kind, res_j, rds, _, RX, _ in self._fused:  # noqa: N806
            if kind is _STATE_FF:
                ddifference = pin.dDifference
                for k, res in enumerate(res_j):
                    RX[k, :6, :6] = ddifference(res._ff, res._q_ref_ff, xs[k, :7], arg1)
            elif kind is _STATE:
                ddifference = pin.dDifference
                for k, res in enumerate(res_j):
                    RX[k, :nv, :nv] = ddifference(res.state.model, res._q_ref, xs[k, :nq], arg1)
            elif kind is _CONTROL:
                continue  # Ru = I, written once
            elif kind is _F_COM:
                views = self._jcom_views(pin_datas)
                if views is not None:
                    np.stack(views, out=RX[:, :, :nv])
                else:
                    for k in range(len(res_j)):
                        RX[k, :, :nv] = pin_datas[k].Jcom
            elif kind is _F_FRAME:
                jacobian, lwa = pin.getFrameJacobian, pin.LOCAL_WORLD_ALIGNED
                for k, res in enumerate(res_j):
                    RX[k, :, :nv] = jacobian(res.model, pin_datas[k], res.frame_id, lwa)[:3]
            else:
                for k, (res, rd) in enumerate(zip(res_j, rds, strict=True)):
                    res.calc_diff(rd, xs[k], us[k], pin_datas[k])

    def _jcom_views(self, pin_datas: list) -> list | None:
        """Every knot's ``pin_data.Jcom`` as arrays viewing the datas' storage (as
        :meth:`_position_views`), cached per list of datas; None when the bindings return copies."""
        hit = self.__dict__.get("_jcom_cache")
        if hit is not None and hit[0] is pin_datas:
            return hit[1]
        views = [pd.Jcom for pd in pin_datas]
        for v, pd in zip(views, pin_datas, strict=True):
            if v.shape != (3, self.nv) or v.dtype != np.float64 or not np.shares_memory(v, pd.Jcom):
                views = None
                break
        self._jcom_cache = (pin_datas, views)
        return views

    def mark_dirty(self) -> None:
        """Tell the batch that something else (the per-knot path) writes the knots' L blocks now."""
        self._dirty = True

    def finish(self) -> None:
        """Lx, Lu, Lxx, Lxu, Luu of every knot into L (after the residuals' calc_diff at each knot)."""
        L, W, S, sr = self.L, self.W, self._S, self._sr  # noqa: N806
        nv, ndx = self.nv, self.ndx
        L[:, 0, 1:] = 0.0
        if self._dirty:  # another writer touched L: clear every block once
            L[:, 1:, 1:] = 0.0
            self._dirty = False
        else:  # only the accumulated diagonals (every other entry below is assigned or stays 0)
            L[:, self._iv, self._iv] = 0.0
            L[:, self._iu, self._iu] = 0.0
        Lx = L[:, 0, 1 : 1 + ndx]  # noqa: N806
        Lu = L[:, 0, 1 + ndx :]  # noqa: N806
        rv, ru, sqw = self._rv, self._ru, self._sqw
        nrows = 0
        states = []
        for j, kind, off, nr, R, RX in self._gather:  # noqa: N806
            w = W[:, j : j + 1]
            if kind is _CONTROL:
                np.multiply(R, w, out=ru)
                Lu += ru
                L[:, self._iu, self._iu] += w
                continue
            if kind is _STATE_FF:
                states.append((w, R, RX))
                np.multiply(R[:, nv:], w, out=rv)
                Lx[:, nv:] += rv
                L[:, self._iv, self._iv] += w
                continue
            np.sqrt(w, out=sqw)
            np.multiply(RX[:, :nr, :nv], sqw[:, :, None], out=S[:, off : off + nr])
            np.multiply(R[:, :nr], sqw, out=sr[:, off : off + nr])
            nrows = off + nr
            if kind is _STATE:
                np.multiply(R[:, nv:], w, out=rv)
                Lx[:, nv:] += rv
                L[:, self._iv, self._iv] += w
        if nrows:
            Sm, srm = S[:, :nrows], sr[:, :nrows]  # noqa: N806
            np.matmul(srm[:, None, :], Sm, out=self._xq)
            Lx[:, :nv] += self._xq[:, 0]
            np.matmul(Sm.transpose(0, 2, 1), Sm, out=L[:, 1 : 1 + nv, 1 : 1 + nv])
        elif states:
            L[:, 1 : 1 + nv, 1 : 1 + nv] = 0.0
        x6, j6 = self._x6, self._j6
        for w, R, RX in states:  # noqa: N806
            # w Jᵀ r and w JᵀJ with J = [[J6, 0], [0, I]] (the configuration block of Rx)
            J6 = RX[:, :6, :6]  # noqa: N806
            np.matmul(R[:, None, :6], J6, out=x6)
            x6 *= w[:, :, None]
            Lx[:, :6] += x6[:, 0]
            np.multiply(R[:, 6:nv], w, out=rv[:, 6:])
            Lx[:, 6:nv] += rv[:, 6:]
            np.matmul(J6.transpose(0, 2, 1), J6, out=j6)
            j6 *= w[:, :, None]
            L[:, 1:7, 1:7] += j6
            L[:, self._ij, self._ij] += w
