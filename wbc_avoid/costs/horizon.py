"""The costs of a whole horizon of knots at once: any norm, any residual, terms switched per knot.

:class:`HorizonCostBatch` is the general form of
:class:`~wbc_avoid.costs.cost_sum.CostSumBatch` (quadratic norms of the library's sparse residuals
only). It takes T knots whose :class:`~wbc_avoid.costs.cost_sum.CostSum` objects have the same
terms (names, residual sizes, norms) and does everything but the residuals themselves with one
numpy call per term or per block over all knots:

* every knot's residual data writes into stacked arrays: ``r`` into ``R`` (T, ncols), ``Rx`` into
  ``XR`` (T, rows, ndx), ``Ru`` into ``UR`` (T, rows, nu); the fused symbolic groups
  (:mod:`wbc_avoid.costs.symbolic`) write their whole block there with one CasADi call per knot and
  group, so their members cost nothing per knot;
* the norms' values and derivatives run on the (T, nr) block of each term
  (:func:`~wbc_avoid.costs.norms.values_rows`, :func:`~wbc_avoid.costs.norms.derivatives_rows`);
* the Gauss–Newton products are batched matrix products on the row blocks
  (x-only | x and u | u-only, rank-one rows of L2 / L22 after each block's term rows):
  ``Lxx = XRᵀ diag(w hd) XR``, ``Lx = XRᵀ (w g)``, the same with ``UR``, and ``Lxu`` from the
  rows of the terms of both x and u.

A term may be inactive at some knots (the MPC switches the avoidance terms off where the
obstacle cannot be in range): its weight there is 0, its value and cost are exactly 0, and its
residual is not evaluated. The costs, per-term values and L blocks are those of
:meth:`CostSum.calc` / :meth:`CostSum.calc_diff` knot by knot, up to the rounding of the summation
order (tested). Not filled by the batch: the per-term norm gradients and Hessians of the cost
datas (``CostTermData.g``, ``hd``, ``beta``), which only the per-knot path writes.
"""

from __future__ import annotations

import numpy as np

from .cost_sum import CostSum, CostSumData, _bindable, _knot_costs, _terms_as_planned, revisions
from .norms import derivatives_rows, values_rows

__all__ = ["HorizonCostBatch"]

_X, _XU, _U = 0, 1, 2  # row blocks


def _block(res) -> int | None:
    if res.uses_x and res.uses_u:
        return _XU
    if res.uses_x:
        return _X
    if res.uses_u:
        return _U
    return None


def _fusable(res) -> bool:
    return bool(getattr(res, "_fusable", False))


def _bind_r(rd, view: np.ndarray) -> None:
    """Point a residual data's ``r`` (and a symbolic data's CasADi output) at ``view``."""
    view[...] = rd.r
    rd.r = view
    buffer = getattr(rd, "_buffer", None)
    if buffer is not None:
        buffer.set_res(0, memoryview(view))


class HorizonCostBatch:
    """Costs and Gauss–Newton derivatives of T knots' :class:`CostSum` objects at once (module docstring).

    Built by :meth:`create` (None when the knots do not fit). Per call, :meth:`prepare` checks
    that the structure still holds (terms can be edited, switched or reweighted between calls) and
    gathers the weights and the per-knot activity; :meth:`calc_residuals` /
    :meth:`calc_diff_residuals` then evaluate the residuals of every knot (after the kinematics
    there), and :meth:`finish_calc` / :meth:`finish` do the norms and the products. ``L`` is the
    problem's (T, n, n) homogeneous cost array, to which the cost datas' buffers are bound.
    """

    lxu_zero = False
    """The Lxu block is written (terms of both x and u); the problem mirrors it into Lux."""

    def __init__(self, costs: list[CostSum], cdatas: list[CostSumData], L: np.ndarray, plan) -> None:  # noqa: N803
        self.costs, self.cdatas, self.L = costs, cdatas, L
        T, ndx, nu = len(costs), costs[0].ndx, costs[0].nu
        self.T, self.ndx, self.nu = T, ndx, nu
        names, blocks, sizes, fused_of = plan
        self._names = names
        nt = len(names)
        self._residuals = [tuple(t.residual for t in c._terms.values()) for c in costs]
        self._tdatas = [tuple(cd.terms[n] for n in names) for cd in cdatas]
        self._rdatas = [tuple(td.rdata for td in tds) for tds in self._tdatas]
        norms0 = [t.norm for t in costs[0]._terms.values()]
        self._rank = [n.rank_one for n in norms0]

        # ---- column layout of R: fused group blocks (every member row, fused order), then the
        # other terms by block x | xu | u; the rows of XR / UR follow it, rank-one rows after
        # each block's term rows.
        # terms of each fused group (knot 0's pattern, equal at every knot), by first appearance;
        # fused members use x only (a fusable residual does not use u)
        members: dict[int, list[int]] = {}
        for j, f in enumerate(fused_of):
            if f is not None:
                members.setdefault(f[0], []).append(j)
        self._group_terms = list(members.values())
        cols = [slice(0, 0)] * nt
        group_cols = []
        c = 0
        for terms_g in self._group_terms:
            nr = fused_of[terms_g[0]][3]
            group_cols.append(slice(c, c + nr))
            for j in terms_g:
                cols[j] = slice(c + fused_of[j][1], c + fused_of[j][2])
            c += nr
        rows_in = {_X: c, _XU: 0, _U: 0}  # residual rows per block (a fused block counts whole)
        for b in (_X, _XU, _U):
            for j in range(nt):
                if fused_of[j] is None and blocks[j] == b:
                    cols[j] = slice(c, c + sizes[j])
                    c += sizes[j]
                    rows_in[b] += sizes[j]
        ncols = c
        rank_in = {b: sum(self._rank[j] for j in range(nt) if blocks[j] == b) for b in (_X, _XU, _U)}
        n_x, n_xu, n_u = rows_in[_X], rows_in[_XU], rows_in[_U]
        n_xr, n_xur, n_ur = rank_in[_X], rank_in[_XU], rank_in[_U]
        # row space: [x rows][x rank rows][xu rows][xu rank rows][u rows][u rank rows]
        shift = {_X: 0, _XU: n_xr, _U: n_xr + n_xur}
        self._rows = [slice(cols[j].start + shift[blocks[j]], cols[j].stop + shift[blocks[j]]) for j in range(nt)]
        rank_pos = [-1] * nt
        nxt = {_X: n_x, _XU: n_x + n_xr + n_xu, _U: n_x + n_xr + n_xu + n_xur + n_u}
        for j in range(nt):
            if self._rank[j]:
                rank_pos[j] = nxt[blocks[j]]
                nxt[blocks[j]] += 1
        self._rank_pos = rank_pos
        N = n_x + n_xr + n_xu + n_xur + n_u + n_ur  # noqa: N806
        self._nxrows = n_x + n_xr + n_xu + n_xur  # rows of XR
        self._u0 = n_x + n_xr  # first row of UR in the row space
        self._nxu = n_xu + n_xur  # rows shared by XR (its last) and UR (its first)
        self._row_term = np.full(N, -1)
        for j in range(nt):
            self._row_term[self._rows[j]] = j
            if rank_pos[j] >= 0:
                self._row_term[rank_pos[j]] = j
        self._cols = cols
        self._group_cols = group_cols
        self._grouped = frozenset(j for g in self._group_terms for j in g)  # terms evaluated with their group
        self._blocks = blocks

        self.R = np.zeros((T, ncols))
        self.XR = np.zeros((T, self._nxrows, ndx))
        self.UR = np.zeros((T, N - self._u0, nu))
        self._G = np.zeros((T, N))
        self._Hd = np.zeros((T, N))
        self._Wr = np.zeros((T, N))
        self._GW = np.zeros((T, N))
        self._C = np.zeros((T, N))
        self._AX = np.zeros_like(self.XR)
        self._AU = np.zeros_like(self.UR)
        self._lx = np.zeros((T, 1, ndx))
        self._lu = np.zeros((T, 1, nu))
        self._Udir = [np.zeros((T, sizes[j])) for j in range(nt)]
        self._beta = np.zeros((T, nt))
        self.W = np.zeros((T, nt))
        self._A = np.zeros((T, nt))  # 1 where active
        self._V = np.zeros((T, nt))
        self._Cv = np.zeros((T, nt))
        self._tot = np.zeros(T)
        self._norms = list(norms0)
        self._norm_params = [(n.kind, n.p, n.q) for n in norms0]

        # ---- bind every knot's residual datas to the stacked arrays
        bindable = _bindable()
        self._copy = [[False] * nt for _ in range(T)]  # data not bindable: copied after each call
        for k in range(T):
            for j, rd in enumerate(self._rdatas[k]):
                if type(rd) not in bindable:
                    self._copy[k][j] = True
                    continue
                _bind_r(rd, self.R[k, cols[j]])
                if blocks[j] in (_X, _XU):
                    view = self.XR[k, self._rows[j]]
                    view[...] = rd.Rx
                    rd.Rx = view
                if blocks[j] in (_XU, _U):
                    view = self.UR[k, self._rows[j].start - self._u0 : self._rows[j].stop - self._u0]
                    view[...] = rd.Ru
                    rd.Ru = view
        self._group_views = [
            [(self.R[k, gc], self.XR[k, gc]) for gc in group_cols] for k in range(T)
        ]  # fused blocks: X rows start at the same index as their columns
        self._was_active = np.ones((T, nt), dtype=bool)
        self._actions: list = []
        self._stamp, self._ok = None, False

    # ------------------------------------------------------------------ build
    @classmethod
    def create(cls, costs, cdatas, L) -> HorizonCostBatch | None:  # noqa: N803
        """The batch, or None when these costs do not fit it (then use :meth:`CostSum.calc_diff`)."""
        if len(costs) < 1 or any(type(c) is not CostSum for c in costs) or any(type(cd) is not CostSumData for cd in cdatas):
            return None
        plans = [cls._plan(c) for c in costs]
        if plans[0] is None or any(p != plans[0] for p in plans[1:]):
            return None
        for cd in cdatas:
            if cd.Lx.base is None or not np.shares_memory(cd.Lxx, L):
                return None
        return cls(list(costs), list(cdatas), L, plans[0][:4])

    @staticmethod
    def _plan(c: CostSum):
        """Structure of one knot's sum: names, row blocks, sizes, fused-group pattern, norms; None if unfit."""
        if c.terminal or c.ndx % 2 or not c._terms:
            return None
        names, blocks, sizes, fused_of, norms = [], [], [], [], []
        group_index: dict[int, int] = {}
        for name, t in c._terms.items():
            res = t.residual
            block = _block(res)
            if block is None:
                return None
            if _fusable(res):
                fused = res._fused()
                gi = group_index.setdefault(id(fused), len(group_index))
                fused_of.append((gi, res._fused_rows.start, res._fused_rows.stop, fused.nr))
            else:
                fused_of.append(None)
            names.append(name)
            blocks.append(block)
            sizes.append(res.nr)
            norms.append((t.norm.kind, t.norm.p, t.norm.q))
        return tuple(names), tuple(blocks), tuple(sizes), tuple(fused_of), tuple(norms)

    def prepare(self) -> bool:
        """True when every knot still has the planned terms and norms (weights and activity gathered).

        The full check runs only after an edit of some sum (:attr:`CostSum.revision`, which an
        in-place edit of a norm moves too)."""
        stamp = revisions(self.costs)
        if self._stamp == stamp:
            return self._ok
        self._ok = self._check()
        self._stamp = stamp
        return self._ok

    def _check(self) -> bool:
        W, A = self.W, self._A  # noqa: N806
        nt = len(self._names)
        for k, c in enumerate(self.costs):
            terms = _terms_as_planned(c, self.cdatas[k], self._residuals[k], self._tdatas[k])
            if terms is None:
                return False
            for j, t in enumerate(terms):
                norm = t._norm
                if k == 0:
                    if norm.rank_one != self._rank[j]:
                        return False  # a rank-one norm needs its row
                    self._norms[j] = norm
                    self._norm_params[j] = (norm.kind, norm.p, norm.q)
                if (norm.kind, norm.p, norm.q) != self._norm_params[j]:
                    return False
                if not self._copy[k][j] and self._rdatas[k][j].r.base is None:
                    return False  # a residual replaced its r buffer
                active = t._active
                W[k, j] = t._weight if active else 0.0
                A[k, j] = 1.0 if active else 0.0
        # fused structure unchanged (a member added to a group rebuilds its fused function)
        for k in range(self.T):
            for gi, terms_g in enumerate(self._group_terms):
                res = self._residuals[k][terms_g[0]]
                fused = res._fused()
                if fused.nr != self._group_cols[gi].stop - self._group_cols[gi].start:
                    return False
                for j in terms_g:
                    r = self._residuals[k][j]
                    if not _fusable(r) or r._fused() is not fused:
                        return False
        np.take(W, np.maximum(self._row_term, 0), axis=1, out=self._Wr)
        self._Wr[:, self._row_term < 0] = 0.0
        # rows of terms switched off since the last check: zero their residuals and Jacobians
        # (stale entries would be multiplied by a zero weight, and 0 * inf is not 0); their feature
        # groups' caches no longer match those rows, so a term switched on again recomputes them
        now = A > 0.0
        for k, j in zip(*np.nonzero(self._was_active & ~now), strict=True):
            self.R[k, self._cols[j]] = 0.0
            rows = self._rows[j]
            if self._blocks[j] != 2:
                self.XR[k, rows] = 0.0
            if self._blocks[j] != 0:
                self.UR[k, rows.start - self._u0 : rows.stop - self._u0] = 0.0
            group = getattr(self._residuals[k][j], "group", None)
            if group is not None:
                group.invalidate()
        self._was_active = now
        # per knot: the fused groups with an active member, the other active terms
        self._actions = []
        for k in range(self.T):
            groups = []
            for gi, terms_g in enumerate(self._group_terms):
                if any(now[k, j] for j in terms_g):
                    res = self._residuals[k][terms_g[0]]
                    rds = [self._rdatas[k][j] for j in terms_g]
                    groups.append((res._fused(), self._group_views[k][gi], rds))
            singles = [
                (self._residuals[k][j], self._rdatas[k][j], j, self._copy[k][j]) for j in range(nt) if now[k, j] and j not in self._grouped
            ]
            self._actions.append((groups, singles))
        return True

    # ------------------------------------------------------------------ residuals
    def calc_residuals(self, xs: np.ndarray, us: np.ndarray, pin_datas: list) -> None:
        """Every active residual at every knot (``xs[k]``, ``us[k]``, ``pin_datas[k]``, after the kinematics there)."""
        for k, (groups, singles) in enumerate(self._actions):
            x, u, pd = xs[k], us[k], pin_datas[k]
            for fused, (rv, xv), rds in groups:
                gd = fused.values(pd, x, u)
                fd = gd.fused
                if fd.r is not rv:
                    fd.bind(rv, xv)
                for rd in rds:
                    rd._pending = gd
            for res, rd, j, copy in singles:
                res.calc(rd, x, u, pd)
                if copy:
                    self.R[k, self._cols[j]] = rd.r

    def calc_diff_residuals(self, xs: np.ndarray, us: np.ndarray, pin_datas: list) -> None:
        """Every active residual's Jacobians at every knot (after :meth:`calc_residuals` and the
        kinematics derivatives there)."""
        for k, (groups, singles) in enumerate(self._actions):
            x, u, pd = xs[k], us[k], pin_datas[k]
            for fused, (rv, xv), rds in groups:
                gd = fused.derivatives(pd, x, u)
                fd = gd.fused
                if fd.Rx is not xv:  # (bound with r in calc_residuals; a fresh group data binds here)
                    fd.bind(rv, xv)
                    gd.fused_rx = False
                    fused.derivatives(pd, x, u)
                for rd in rds:
                    rd._pending = gd
            for res, rd, j, copy in singles:
                res.calc_diff(rd, x, u, pd)
                if copy:
                    rows = self._rows[j]
                    if self._blocks[j] != 2:
                        self.XR[k, rows] = rd.Rx
                    if self._blocks[j] != 0:
                        self.UR[k, rows.start - self._u0 : rows.stop - self._u0] = rd.Ru

    # ------------------------------------------------------------------ norms and products
    def finish_calc(self) -> list[float]:
        """Costs of every knot after :meth:`calc_residuals`: the knots' totals (returned), their
        cost datas' ``cost`` and per-term ``values`` (resolved on first read), as
        :meth:`CostSum.calc` knot by knot."""
        V, C, tot, W, A, R = self._V, self._Cv, self._tot, self.W, self._A, self.R  # noqa: N806
        for j, norm in enumerate(self._norms):
            values_rows(norm, R[:, self._cols[j]], V[:, j])
        V *= A
        return _knot_costs(V, W, C, tot, self.cdatas, self._names, self._tdatas)

    def mark_dirty(self) -> None:
        """Another writer (the per-knot path) fills the knots' L blocks now: nothing to do, :meth:`finish`
        assigns every block it owns."""

    def finish(self) -> None:
        """Lx, Lu, Lxx, Lxu, Luu of every knot into L (after :meth:`calc_diff_residuals`)."""
        R, XR, UR, G, Hd, beta = self.R, self.XR, self.UR, self._G, self._Hd, self._beta  # noqa: N806
        for j, norm in enumerate(self._norms):
            rows = self._rows[j]
            Uj = self._Udir[j]  # noqa: N806
            derivatives_rows(norm, R[:, self._cols[j]], G[:, rows], Hd[:, rows], Uj, beta[:, j])
            pos = self._rank_pos[j]
            if pos >= 0:
                G[:, pos] = 0.0
                Hd[:, pos] = beta[:, j]
                if self._blocks[j] != 2:
                    np.matmul(Uj[:, None, :], XR[:, rows], out=XR[:, pos : pos + 1])
                if self._blocks[j] != 0:
                    u0 = self._u0
                    np.matmul(Uj[:, None, :], UR[:, rows.start - u0 : rows.stop - u0], out=UR[:, pos - u0 : pos - u0 + 1])
        C, GW, Wr = self._C, self._GW, self._Wr  # noqa: N806
        np.multiply(Wr, Hd, out=C)
        np.multiply(Wr, G, out=GW)
        L, ndx = self.L, self.ndx
        nx, u0, nxu = self._nxrows, self._u0, self._nxu
        sx, su = slice(1, 1 + ndx), slice(1 + ndx, 1 + ndx + self.nu)
        AX, AU = self._AX, self._AU  # noqa: N806
        np.multiply(XR, C[:, :nx, None], out=AX)
        np.matmul(XR.transpose(0, 2, 1), AX, out=L[:, sx, sx])
        np.matmul(GW[:, None, :nx], XR, out=self._lx)
        L[:, 0, sx] = self._lx[:, 0]
        if UR.shape[1]:
            np.multiply(UR, C[:, u0:, None], out=AU)
            np.matmul(UR.transpose(0, 2, 1), AU, out=L[:, su, su])
            np.matmul(GW[:, None, u0:], UR, out=self._lu)
            L[:, 0, su] = self._lu[:, 0]
        else:
            L[:, su, su] = 0.0
            L[:, 0, su] = 0.0
        if nxu:
            np.matmul(XR[:, nx - nxu :].transpose(0, 2, 1), AU[:, :nxu], out=L[:, sx, su])
        else:
            L[:, sx, su] = 0.0
