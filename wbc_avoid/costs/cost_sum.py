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
from collections.abc import Iterator, Mapping
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError
from . import CostConfigError
from .norms import Norm, NormKind
from .residuals import (
    CoMPositionResidual,
    ControlResidual,
    FramePlacementResidual,
    FrameTranslationResidual,
    Residual,
    ResidualData,
    StateResidual,
)

__all__ = ["CostSum", "CostSumData", "CostTerm", "CostTermData"]


class CostTerm:
    """One named term ``weight * norm(residual)``.

    Args:
        name: unique name inside a :class:`CostSum` (used for logging).
        residual: the residual model.
        norm: the norm applied to the residual (its dimension is checked).
        weight: finite, ≥ 0 (dimensionless multiplier of the norm's value).
        active: whether the term counts.
    """

    __slots__ = ("name", "residual", "norm", "_weight", "_active")

    def __init__(self, name: str, residual: Residual, norm: Norm, weight: float, active: bool = True) -> None:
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
        self._weight = value

    @property
    def active(self) -> bool:
        """Whether the term contributes to the cost."""
        return self._active

    @active.setter
    def active(self, value: bool) -> None:
        self._active = bool(value)

    def __repr__(self) -> str:
        return f"CostTerm({self.name!r}, {self.residual!r}, {self.norm!r}, weight={self._weight}, active={self._active})"


class CostTermData:
    """Buffers of one term: residual data, norm gradient ``g`` (nr), Hessian ``H`` (nr x nr), products."""

    __slots__ = ("residual", "rdata", "g", "H", "HRx", "HRu", "value", "cost")

    def __init__(self, term: CostTerm) -> None:
        res = term.residual
        self.residual = res  # identifies the model this data belongs to
        self.rdata: ResidualData = res.create_data()
        self.g = np.zeros(res.nr)
        self.H = np.zeros((res.nr, res.nr))
        self.HRx = np.zeros((res.nr, res.ndx))
        self.HRu = np.zeros((res.nr, res.nu))
        self.value = 0.0  # norm value (unweighted)
        self.cost = 0.0  # weight * value; 0 when inactive


class CostSumData:
    """Total cost and derivatives plus per-term data and values (by name)."""

    def __init__(self, ndx: int, nu: int, terms: Mapping[str, CostTerm]) -> None:
        self.cost = 0.0
        self.Lx = np.zeros(ndx)
        self.Lu = np.zeros(nu)
        self.Lxx = np.zeros((ndx, ndx))
        self.Lxu = np.zeros((ndx, nu))
        self.Luu = np.zeros((nu, nu))
        self.terms: dict[str, CostTermData] = {name: CostTermData(t) for name, t in terms.items()}
        self.values: dict[str, float] = dict.fromkeys(terms, 0.0)  # weighted cost of each term
        # scratch products
        self._x = np.zeros(ndx)
        self._u = np.zeros(nu)
        self._xx = np.zeros((ndx, ndx))
        self._xu = np.zeros((ndx, nu))
        self._uu = np.zeros((nu, nu))
        # Stacked configuration Jacobians sqrt(w) Rq and residuals sqrt(w) r of the quadratic
        # terms with zero velocity columns (one product for all of them in calc_diff).
        rows = sum(t.residual.nr for t in terms.values())
        nvq = ndx // 2
        self._S = np.zeros((rows, nvq))
        self._sr = np.zeros(rows)
        self._xq = np.zeros(nvq)
        self._xxq = np.zeros((nvq, nvq))
        self._make_views()

    def _make_views(self) -> None:
        ndx, nu = self.Lxx.shape[0], self.Luu.shape[0]
        self._Lxx_vdiag = _diagonal(self.Lxx, ndx // 2, ndx)  # velocity diagonal (view)
        self._Luu_diag = _diagonal(self.Luu, 0, nu)  # view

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


def _diagonal(a: np.ndarray, start: int, stop: int) -> np.ndarray:
    """Writable view of the diagonal entries a[i, i], start <= i < stop, of a 2-D array (any strides)."""
    s0, s1 = a.strides
    return np.lib.stride_tricks.as_strided(a[start:, start:], shape=(max(stop - start, 0),), strides=(s0 + s1,))


class CostSum:
    """Named cost terms on a state space with ``nu`` controls.

    Args:
        state: ``StateMultibody`` or ``StateVector`` (gives nx and ndx).
        nu: control dimension.
        terminal: a terminal cost: terms whose residual uses u are refused.
    """

    def __init__(self, state, nu: int, *, terminal: bool = False) -> None:
        if int(nu) != nu or nu < 0:
            raise CostConfigError(f"CostSum: nu must be an integer >= 0, got {nu!r}")
        self.state = state
        self.nx, self.ndx, self.nu = int(state.nx), int(state.ndx), int(nu)
        self.terminal = bool(terminal)
        self._terms: dict[str, CostTerm] = {}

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
        self._terms[term.name] = term
        return term

    def remove(self, name: str) -> CostTerm:
        """Remove a term by name and return it. Existing data stays usable."""
        self._get(name)
        return self._terms.pop(name)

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
        values, tdatas = cdata.values, cdata.terms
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
            if norm.kind is _QUADRATIC:
                r = rd.r
                td.value = value = 0.5 * float(r @ r)
            else:
                td.value = value = norm.value(rd.r)
            td.cost = c = term._weight * value
            values[name] = c
            total += c
        cdata.cost = total
        return total

    def calc_diff(self, cdata: CostSumData, x: np.ndarray, u: np.ndarray | None = None, pin_data: pin.Data | None = None) -> None:
        """Gauss–Newton gradient and Hessian; ``calc`` has been called at the same (x, u).

        Fast paths (same numbers, fewer operations) for the quadratic norm (g = r, H = I,
        ``td.g``/``td.H``/``td.HRx``/``td.HRu`` are then not written) combined with the
        known sparsity of the library's residuals: state residual on a multibody state
        (Rx = blockdiag(Jq, I)), control residual (Ru = I), and the kinematic residuals
        whose velocity columns are zero (only the nv x nv block of Lxx is touched).
        """
        self._check(x, u)
        Lx, Lu, Lxx, Lxu, Luu = cdata.Lx, cdata.Lu, cdata.Lxx, cdata.Lxu, cdata.Luu
        for buf in (Lx, Lu, Lxx, Lxu, Luu):
            buf.fill(0.0)
        with_u = u is not None
        tdatas = cdata.terms
        S, sr, off = cdata._S, cdata._sr, 0  # noqa: N806
        for name, term in self._terms.items():
            td = tdatas.get(name)
            res = term.residual
            if td is None or td.residual is not res:
                self._term_data(cdata, term)  # raises
            if not term._active:
                continue
            if not with_u and res.uses_u:
                self._needs_u(term, u)
            rd, w = td.rdata, term._weight
            res.calc_diff(rd, x, u, pin_data)
            if term.norm.kind is _QUADRATIC:
                kind = _STRUCTURE.get(type(res).calc_diff)
                if kind is _Q_ONLY or (kind is _STATE and res._multibody):
                    # Lx_q += w Rqᵀ r_q and Lxx_qq += w Rqᵀ Rq, accumulated as Sᵀ sr and SᵀS below.
                    nv = res.ndx // 2
                    sw = math.sqrt(w)
                    if kind is _STATE:  # Rx = blockdiag(Rq, I): the velocity part is diagonal
                        nr = nv
                        r = rd.r
                        np.multiply(r[nv:], w, out=cdata._x[nv:])
                        Lx[nv:] += cdata._x[nv:]
                        cdata._Lxx_vdiag += w
                        np.multiply(rd.Rx[:nv, :nv], sw, out=S[off : off + nr])
                        np.multiply(r[:nv], sw, out=sr[off : off + nr])
                    else:
                        nr = res.nr
                        np.multiply(rd.Rx[:, :nv], sw, out=S[off : off + nr])
                        np.multiply(rd.r, sw, out=sr[off : off + nr])
                    off += nr
                    continue
                if kind is _CONTROL:
                    if with_u:
                        np.multiply(rd.r, w, out=cdata._u)
                        Lu += cdata._u
                        cdata._Luu_diag += w
                    continue
                # quadratic, dense Jacobians: H = I
                if res.uses_x:
                    np.dot(rd.r, rd.Rx, out=cdata._x)
                    cdata._x *= w
                    Lx += cdata._x
                    np.matmul(rd.Rx.T, rd.Rx, out=cdata._xx)
                    cdata._xx *= w
                    Lxx += cdata._xx
                if res.uses_u and with_u:
                    np.dot(rd.r, rd.Ru, out=cdata._u)
                    cdata._u *= w
                    Lu += cdata._u
                    np.matmul(rd.Ru.T, rd.Ru, out=cdata._uu)
                    cdata._uu *= w
                    Luu += cdata._uu
                    if res.uses_x:
                        np.matmul(rd.Rx.T, rd.Ru, out=cdata._xu)
                        cdata._xu *= w
                        Lxu += cdata._xu
                continue
            term.norm.evaluate_into(rd.r, td.g, td.H)
            use_x, use_u = res.uses_x, res.uses_u and with_u
            if use_x:
                np.dot(rd.Rx.T, td.g, out=cdata._x)
                cdata._x *= w
                Lx += cdata._x
                np.dot(td.H, rd.Rx, out=td.HRx)
                np.dot(rd.Rx.T, td.HRx, out=cdata._xx)
                cdata._xx *= w
                Lxx += cdata._xx
            if use_u:
                np.dot(rd.Ru.T, td.g, out=cdata._u)
                cdata._u *= w
                Lu += cdata._u
                np.dot(td.H, rd.Ru, out=td.HRu)
                np.dot(rd.Ru.T, td.HRu, out=cdata._uu)
                cdata._uu *= w
                Luu += cdata._uu
                if use_x:
                    np.dot(rd.Rx.T, td.HRu, out=cdata._xu)
                    cdata._xu *= w
                    Lxu += cdata._xu

        if off:
            nv = S.shape[1]
            Sm = S[:off]  # noqa: N806
            np.matmul(sr[:off], Sm, out=cdata._xq)
            Lx[:nv] += cdata._xq
            np.matmul(Sm.T, Sm, out=cdata._xxq)
            Lxx[:nv, :nv] += cdata._xxq


# Sparsity of the library's residuals, keyed by their calc_diff implementation (a subclass
# overriding calc_diff falls back to the dense path).
_QUADRATIC = NormKind.QUADRATIC
_Q_ONLY, _STATE, _CONTROL = "q_only", "state", "control"
_STRUCTURE = {
    CoMPositionResidual.calc_diff: _Q_ONLY,
    FrameTranslationResidual.calc_diff: _Q_ONLY,
    FramePlacementResidual.calc_diff: _Q_ONLY,
    StateResidual.calc_diff: _STATE,
    ControlResidual.calc_diff: _CONTROL,
}


class CostSumBatch:
    """Gauss–Newton derivatives of the costs of T knots at once, written into stacked arrays.

    Built by a problem-level batch (see :class:`wbc_avoid.dynamics.integrated.IntegratedActionModel`)
    for knots whose :class:`CostSum` objects have the same terms (names, residual kinds, sizes) with
    quadratic norms and the library's sparse residuals (state, control, CoM, frame translation /
    placement). Per call, :meth:`prepare` checks that the structure still holds (terms can be
    edited, switched or reweighted between calls) and gathers the weights; the caller then runs
    each term's residual ``calc_diff`` per knot (``knot_terms[k]``, after the kinematics contract of
    :mod:`wbc_avoid.kinematics`) and :meth:`finish` does the products for all knots with a few
    batched numpy calls: the same numbers as :meth:`CostSum.calc_diff` knot by knot, up to the
    rounding of the summation order.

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
        # Stacked sqrt(w)-free configuration Jacobians / residuals of the q-only and state terms,
        # and lists of the per-knot views they are gathered from (one np.stack per term).
        rows = sum(self._rows[j] for j, kd in enumerate(self._kinds) if kd in (_Q_ONLY, _STATE))
        self._S = np.zeros((T, rows, nv))
        self._sr = np.zeros((T, rows))
        self._sw = np.zeros((T, rows))
        self._xq = np.zeros((T, 1, nv))
        self._gather = []  # (term index, kind, row offset, nr, Rx views, r views, r velocity views)
        off = 0
        for j, kd in enumerate(self._kinds):
            rds = [kt[j][1] for kt in self.knot_terms]
            if kd is _STATE:
                self._gather.append((j, kd, off, nv, [rd.Rx[:nv, :nv] for rd in rds], [rd.r[:nv] for rd in rds], [rd.r[nv:] for rd in rds]))
                off += nv
            elif kd is _Q_ONLY:
                nr = self._rows[j]
                self._gather.append((j, kd, off, nr, [rd.Rx[:, :nv] for rd in rds], [rd.r for rd in rds], None))
                off += nr
            else:  # control
                self._gather.append((j, kd, 0, 0, None, [rd.r for rd in rds], None))
        self._rv = np.zeros((T, nv))
        self._ru = np.zeros((T, nu))
        self._iv = np.arange(1 + nv, 1 + ndx)
        self._iu = np.arange(1 + ndx, 1 + ndx + nu)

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
            names.append(name)
            kinds.append(kind)
            rows.append(res.nr)
        return tuple(names), tuple(kinds), tuple(rows)

    def prepare(self) -> bool:
        """True when every knot still has the planned terms, all active and quadratic (weights gathered)."""
        W, names = self.W, self._names  # noqa: N806
        nt = len(names)
        for k, c in enumerate(self.costs):
            terms = c._terms
            if len(terms) != nt:
                return False
            res_k, tdatas = self._residuals[k], self.cdatas[k].terms
            for j, t in enumerate(terms.values()):
                if t.residual is not res_k[j] or not t._active or t.norm.kind is not _QUADRATIC:
                    return False
                td = tdatas.get(t.name)
                if td is None or td.residual is not t.residual:
                    return False
                W[k, j] = t._weight
        return True

    def finish(self) -> None:
        """Lx, Lu, Lxx, Lxu, Luu of every knot into L (after the residuals' calc_diff at each knot)."""
        L, W, S, sr, sw = self.L, self.W, self._S, self._sr, self._sw  # noqa: N806
        nv, ndx = self.nv, self.ndx
        L[:, 0, 1:] = 0.0
        L[:, 1:, 1:] = 0.0
        Lx = L[:, 0, 1 : 1 + ndx]  # noqa: N806
        Lu = L[:, 0, 1 + ndx :]  # noqa: N806
        rv, ru = self._rv, self._ru
        nrows = 0
        for j, kind, off, nr, rx_views, r_views, rv_views in self._gather:
            w = W[:, j : j + 1]
            if kind is _CONTROL:
                np.stack(r_views, out=ru)
                ru *= w
                Lu += ru
                L[:, self._iu, self._iu] += w
                continue
            np.stack(rx_views, out=S[:, off : off + nr])
            np.stack(r_views, out=sr[:, off : off + nr])
            sw[:, off : off + nr] = np.sqrt(w)
            nrows = off + nr
            if kind is _STATE:
                np.stack(rv_views, out=rv)
                rv *= w
                Lx[:, nv:] += rv
                L[:, self._iv, self._iv] += w
        if nrows:
            Sm, srm, swm = S[:, :nrows], sr[:, :nrows], sw[:, :nrows]  # noqa: N806
            Sm *= swm[:, :, None]
            srm *= swm
            np.matmul(srm[:, None, :], Sm, out=self._xq)
            Lx[:, :nv] += self._xq[:, 0]
            np.matmul(Sm.transpose(0, 2, 1), Sm, out=L[:, 1 : 1 + nv, 1 : 1 + nv])
