"""DDP-family solvers on a :class:`ShootingProblem`: DDP (iLQR), FDDP and box-FDDP.

All three share one backward pass written on the homogeneous quadratic forms
of :mod:`wbc_avoid.solvers.problem` (z = [1, dx], n = 1 + ndx + nu)::

    Q_k  = L_k + F_kᵀ V_{k+1} F_k                      (n x n)
    [k_k | K_k] = -(Quu + μI)⁻¹ [Qu | Qux]              (one Cholesky, one solve)
    V_k  = Qzz + Qzu G + Gᵀ Quz + Gᵀ Quu G,  G = [k | K]

The gap f_{k+1} sits in column 0 of F_k, so the FDDP terms ``Vx + Vxx f`` come
for free, and the value update is the exact closed-loop one (valid for a
regularised Quu and for the clamped gains of the box QP too). The policy is
``du = α k + K dx`` (dx = x ⊖ x̄), so the applied control between replans is
``u = us[t] + K[t] (x ⊖ xs[t])`` with the returned solution.

Expected improvement. With the gaps contracted to ``(1 - α) f`` and the feed
forward scaled by α, the linearised deviation scales as ``α Δz`` where Δz is
the α = 1 linear rollout (dx[0] = f0, dx[k+1] = Fx dx + Fu du + f[k+1],
du = k + K dx). Hence the quadratic cost model is exactly
``ΔJ(α) = α g + ½ α² h`` with ``g = Σ lᵀΔz`` and ``h = Σ ΔzᵀLΔz``: it is
computed by one cheap linear rollout per iteration and is exact on LQ problems
(with or without gaps).

Line search: α in ``alphas`` (1, 1/2, ..., default 10 values); with the
expected reduction ``dVexp = -ΔJ(α)`` and actual ``dV = J - J_try`` a step is
accepted when ``dV >= th_accept * dVexp`` (dVexp >= 0), or when
``dV >= th_accept_neg * dVexp`` (dVexp < 0, i.e. closing gaps is expected to
cost something). Trials with non-finite values are rejected.

Stopping criterion: ``stop = -Σ Quᵀk`` (the Newton decrement; for the box QP,
the decrease of the per-knot QPs' linear term; always >= 0), converged when
``stop <= th_stop`` and the gaps' infinity norm ``<= th_gap``. Alternatives:
``"gradient"`` (``Σ |Qu|²``, Crocoddyl 1.x) and ``"expected"`` (``max(|f|∞, |g + ½h|)``,
the gap norm or the expected full-step improvement, Crocoddyl ≥ 2's criterion).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dpotrf, dpotrs, dtrtri

from ..errors import InvalidInputError, SolverError
from ..state import StateMultibody
from .problem import ShootingProblem


class StopReason(str, Enum):
    """Why :meth:`SolverFDDP.solve` returned."""

    CONVERGED = "converged"
    MAX_ITER = "max_iter"
    TIME_BUDGET = "time_budget"
    LINE_SEARCH_FAILED = "line_search_failed"  # no step accepted even at maximal regularisation
    CALLBACK = "callback"  # a callback returned True


@dataclass(frozen=True)
class IterationLog:
    """One iteration: cost and gap norm after it, accepted step (0: none), the regularisation of
    its backward pass, stopping criterion, expected/actual cost reduction, time since solve() began
    and duration of the iteration (seconds)."""

    iteration: int
    cost: float
    gap_norm: float
    step: float
    reg: float
    stop: float
    expected: float
    actual: float
    time: float
    duration: float


@dataclass
class Solution:
    """Result of a solve. ``iterations`` counts backward passes (on an LQ problem: 2, the full
    step and the one confirming convergence). ``K`` (T, nu, ndx) and ``k`` (T, nu) are from the last backward pass;
    ``gains_current`` tells whether that pass was at the returned (xs, us) (True on convergence)
    or at the previous iterate. Times in seconds."""

    xs: np.ndarray
    us: np.ndarray
    K: np.ndarray
    k: np.ndarray
    cost: float
    gap_norm: float
    iterations: int
    converged: bool
    stop_reason: StopReason
    stop: float
    reg: float
    history: list[IterationLog] = field(default_factory=list)
    time_total: float = 0.0
    time_calc_diff: float = 0.0
    time_backward: float = 0.0
    time_forward: float = 0.0
    gains_current: bool = False

    def control(self, t: int, x: np.ndarray, state=None) -> np.ndarray:
        """Feedback control at knot t: ``us[t] + K[t] (x ⊖ xs[t])`` (``state`` gives ⊖, default minus)."""
        dx = x - self.xs[t] if state is None else state.diff(self.xs[t], x)
        return self.us[t] + self.K[t] @ dx


_REG_FLOOR = 1e-9  # smallest non-zero regularisation


class _NotPositiveDefinite(Exception):
    pass


def box_qp(
    H: np.ndarray,  # noqa: N803
    q: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    max_iter: int = 100,
    tol: float = 1e-11,
    armijo: float = 0.1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """min 0.5 xᵀHx + qᵀx s.t. lb <= x <= ub by projected Newton (Bertsekas 1982).

    H must be positive definite. Returns ``(x, free, chol)``: the solution, the
    mask of the free (not clamped) variables at x and the upper Cholesky
    factor of H[free, free] (LAPACK ``dpotrf`` layout, None if nothing is free).
    Raises ``_NotPositiveDefinite`` if a free block is not positive definite.
    """
    n = q.shape[0]
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    np.clip(x, lb, ub, out=x)
    scale = tol * max(1.0, float(np.abs(q).max(initial=0.0)))
    free_fac = None
    fac = None

    def classify(x):
        g = q + H @ x
        return g, ~(((x <= lb) & (g > 0.0)) | ((x >= ub) & (g < 0.0)))

    def factor(free):
        c, info = dpotrf(H[np.ix_(free, free)], lower=0, clean=0)
        if info != 0:
            raise _NotPositiveDefinite
        return c

    for _ in range(max_iter):
        g, free = classify(x)
        if not free.any():
            break
        if free_fac is None or not np.array_equal(free, free_fac):
            fac, free_fac = factor(free), free
        gf = g[free]
        if np.abs(gf).max() <= scale:
            break
        d = np.zeros(n)
        d[free] = -dpotrs(fac, gf, lower=0)[0]
        fx = 0.5 * x @ (g + q)
        step, accepted = 1.0, False
        while step > 1e-12:
            xn = np.clip(x + step * d, lb, ub)
            if 0.5 * xn @ (H @ xn) + q @ xn <= fx + armijo * (g @ (xn - x)):
                accepted = True
                break
            step *= 0.5
        if not accepted:
            break
        x = xn
    g, free = classify(x)
    if not free.any():
        return x, free, None
    if free_fac is None or not np.array_equal(free, free_fac):
        fac = factor(free)
    return x, free, fac


Callback = Callable[[IterationLog], "bool | None"]


class SolverFDDP:
    """Feasibility-driven DDP (Mastalli et al. 2020) with a Gauss–Newton quadratic model.

    Handles an infeasible warm start (gaps): nonlinear rollout with gap
    contraction ``x_try[k+1] = xnext ⊕ (α - 1) f[k+1]`` and the gap terms in
    the expected improvement (see the module docstring).

    Args:
        problem: the :class:`ShootingProblem`.
        th_stop: threshold on the stopping criterion.
        stop_criterion: "decrement" (``-Σ Quᵀk``, the Newton decrement, scale
            of a cost change), "gradient" (``Σ |Qu|²`` as in Crocoddyl 1.x, free
            controls only for the box solver) or "expected" (``max(|f|∞, |g + ½h|)``:
            the gap norm or the expected improvement of the full step, as in
            Crocoddyl 2.x/3.x; ``|g + ½h|`` is half the Newton decrement on a
            feasible iterate).
        th_gap: threshold on the gaps' infinity norm for convergence.
        reg_init, reg_min, reg_max, reg_factor: Levenberg–Marquardt μ on Quu
            (and on Vxx when ``reg_vxx``): multiplied by ``reg_factor`` (from at
            least 1e-9) after a non-PD Quu, a failed line search or a step
            ``<= th_stepinc``, divided after a step ``> th_stepdec`` (back to
            ``reg_min`` once below 1e-9). The default 0 keeps Newton steps exact
            (one-step convergence on LQ problems) until a Quu fails Cholesky;
            a non-PD Quu beyond ``reg_max`` raises :class:`SolverError`, a
            failed line search beyond it stops with ``LINE_SEARCH_FAILED``.
        reg_vxx: also add μI to V_{k+1}'s state block (Tassa's state regularisation).
        alphas: line-search step lengths, decreasing, first one 1.
        th_accept, th_accept_neg: acceptance ratios (see the module docstring).
        callbacks: callables receiving each :class:`IterationLog`; one returning
            True stops the solve (``StopReason.CALLBACK``).
        history_size: iterations kept in ``history`` (and in the Solution).
    """

    _box = False

    def __init__(
        self,
        problem: ShootingProblem,
        *,
        th_stop: float = 1e-9,
        stop_criterion: str = "decrement",
        th_gap: float = 1e-9,
        reg_init: float = 0.0,
        reg_min: float = 0.0,
        reg_max: float = 1e9,
        reg_factor: float = 10.0,
        reg_vxx: bool = False,
        alphas: Iterable[float] | None = None,
        th_accept: float = 0.1,
        th_accept_neg: float = 2.0,
        th_stepdec: float = 0.5,
        th_stepinc: float = 0.01,
        callbacks: Iterable[Callback] = (),
        history_size: int = 100,
    ) -> None:
        self.problem = problem
        self.th_stop, self.th_gap = float(th_stop), float(th_gap)
        if stop_criterion not in ("decrement", "gradient", "expected"):
            raise InvalidInputError(f"stop_criterion must be 'decrement', 'gradient' or 'expected', got {stop_criterion!r}")
        self.stop_criterion = stop_criterion
        self.reg_init, self.reg_min, self.reg_max = float(reg_init), float(reg_min), float(reg_max)
        if reg_factor <= 1.0:
            raise InvalidInputError("reg_factor must be > 1")
        self.reg_factor = float(reg_factor)
        self.reg_vxx = bool(reg_vxx)
        self.alphas = tuple(float(a) for a in (2.0 ** -np.arange(10) if alphas is None else alphas))
        if not self.alphas or any(a <= 0.0 or a > 1.0 for a in self.alphas):
            raise InvalidInputError("alphas must be a non-empty sequence in (0, 1]")
        self.th_accept, self.th_accept_neg = float(th_accept), float(th_accept_neg)
        self.th_stepdec, self.th_stepinc = float(th_stepdec), float(th_stepinc)
        self.callbacks = list(callbacks)
        self.history: deque[IterationLog] = deque(maxlen=history_size)
        self.reg = self.reg_init

        p = problem
        T, ndx, nu = p.T, p.ndx, p.nu
        z = 1 + ndx
        n = z + nu
        self._z, self._n = z, n
        self.V = np.zeros((T + 1, z, z))  # homogeneous value functions [[c, Vxᵀ], [Vx, Vxx]]
        self.KK = np.zeros((T, nu, z))  # [k | K]
        self.Qu = np.zeros((T, nu))
        self._D = np.zeros((T + 1, n))  # α = 1 linear rollout [1, Δx, Δu]
        self.xs_try = np.zeros((T + 1, p.nx))
        self.us_try = np.zeros((T, nu))
        self._FtV = np.zeros((n, z))
        self._Q = np.zeros((n, n))
        self._Quu_r = np.zeros((nu, nu))
        self._Y = np.zeros((z, nu))
        self._B = np.zeros((nu, z))
        self._B2 = np.zeros((nu, z))
        self._S = np.zeros((z, z))
        self._Vr = np.zeros((z, z))
        self._za = np.zeros(z)
        self._scaled_fs = np.zeros((T + 1, ndx))  # (α - 1) fs of a contracted rollout
        self._eye_u = np.eye(nu)
        self._eye_x = np.diag(np.r_[0.0, np.ones(ndx)])
        self._bounded = np.zeros(T, dtype=bool)
        self._free = np.ones((T, nu))  # 1.0 for the controls free in the last box QP
        self._has_gaps = False
        self._prepared: tuple | None = None  # (cost, reg, history, t_diff, t_bwd, t_fwd) of prepare()

    # ------------------------------------------------------------------ public views
    @property
    def K(self) -> np.ndarray:  # noqa: N802
        """Feedback gains of the last backward pass (T, nu, ndx) (a view)."""
        return self.KK[:, :, 1:]

    @property
    def k(self) -> np.ndarray:
        """Feed-forward terms of the last backward pass (T, nu) (a view)."""
        return self.KK[:, :, 0]

    @property
    def step_direction(self) -> np.ndarray:
        """The α = 1 linear rollout ``[1, dx, du]`` per knot (T+1, 1 + ndx + nu) that the last
        :meth:`expected_model` integrated (dx[0] = f0; a view, rewritten by the next call)."""
        return self._D

    @property
    def xs(self) -> np.ndarray:
        return self.problem.xs

    @property
    def us(self) -> np.ndarray:
        return self.problem.us

    # ------------------------------------------------------------------ initialisation
    def _init_trajectory(self, init_xs: np.ndarray | None, init_us: np.ndarray | None) -> None:
        """FDDP: take (xs, us) as given (any may be infeasible); None keeps the stored one."""
        self.problem.set_trajectory(init_xs, init_us)

    # ------------------------------------------------------------------ backward pass
    def backward_pass(self, reg: float) -> int | None:
        """Riccati sweep at the stored derivatives. Returns None, or the knot whose Quu + reg I is not PD.

        Raises SolverError on non-finite values.
        """
        p = self.problem
        T, z = p.T, self._z
        F, L, V, KK, Qu = p.F, p.L, self.V, self.KK, self.Qu
        FtV, Q, Quu_r, Y, B, S, W = self._FtV, self._Q, self._Quu_r, self._Y, self._B, self._S, self._B2  # noqa: N806
        muI = reg * self._eye_u  # noqa: N806
        regx = self.reg_vxx and reg > 0.0
        muX = reg * self._eye_x if regx else None  # noqa: N806
        box = self._box
        V[T] = p.VT
        for t in range(T - 1, -1, -1):
            Vn = V[t + 1]  # noqa: N806
            if regx:
                Vn = np.add(Vn, muX, out=self._Vr)  # noqa: N806
            Ft = F[t]  # noqa: N806
            np.matmul(Ft.T, Vn, out=FtV)
            np.matmul(FtV, Ft, out=Q)
            Q += L[t]
            Quu = Q[z:, z:]  # noqa: N806
            Gt = KK[t]  # noqa: N806
            bounded = box and self._bounded[t]
            if bounded:
                x0 = Gt[:, 0].copy()  # the box QP's warm start: this knot's last step
                H = np.add(Quu, muI, out=Quu_r)  # noqa: N806
            else:
                H = Quu if reg == 0.0 else np.add(Quu, muI, out=Quu_r)  # noqa: N806
            # The unconstrained step. Quu_r = UᵀU; W = U⁻ᵀ [Qu | Qux], G = -U⁻¹ W (two small GEMMs
            # beat a multi-rhs dpotrs here). dpotrf factors a copy: without regularisation Quu itself.
            c, info = dpotrf(H, lower=0, clean=1)
            if info != 0:
                return self._not_pd(t, Q)
            Ui, info = dtrtri(c, lower=0)  # noqa: N806
            if info != 0:
                return self._not_pd(t, Q)
            np.matmul(Ui.T, Q[z:, :z], out=W)
            np.negative(Ui, out=Ui)
            np.matmul(Ui, W, out=Gt)
            if bounded:
                # Inside the box it is also the box QP's solution (a strictly convex QP): every
                # control free, the DDP gains. Outside, the QP by projected Newton.
                try:
                    self._box_step(t, Q, Quu_r, Gt, x0)
                except _NotPositiveDefinite:
                    return self._not_pd(t, Q)
            Qu[t] = Q[z:, 0]
            # V = sym(Qzz + Gᵀ Quu G + 2 Qzu G) = Qzz + Qzu G + Gᵀ Quz + Gᵀ Quu G (symmetrised):
            # Y = (Quu G)ᵀ + 2 Qzu, then one product Y G.
            np.matmul(Quu, Gt, out=B)
            np.multiply(Q[:z, z:], 2.0, out=Y)
            Y += B.T
            Vt = V[t]  # noqa: N806
            np.matmul(Y, Gt, out=Vt)
            Vt += Q[:z, :z]
            np.add(Vt, Vt.T, out=S)
            np.multiply(S, 0.5, out=Vt)
        if not np.all(np.isfinite(V[0])):
            raise SolverError("non-finite value function in the backward pass (NaN/Inf in the derivatives?)")
        return None

    def _not_pd(self, t: int, Q: np.ndarray) -> int:  # noqa: N803
        if not np.all(np.isfinite(Q)):
            raise SolverError(f"non-finite Q-function at knot {t} in the backward pass (NaN/Inf in the model derivatives)")
        return t

    def _box_step(self, t: int, Q: np.ndarray, Quu_r: np.ndarray, Gt: np.ndarray, x0: np.ndarray) -> None:  # noqa: N803
        raise NotImplementedError  # pragma: no cover (SolverBoxFDDP)

    def stopping_criterion(self, expected: tuple[float, float] | None = None) -> float:
        """Of the last backward pass: ``-Σ Quᵀ k`` ("decrement", >= 0), ``Σ |Qu_free|²``
        ("gradient", Crocoddyl 1.x's criterion; the clamped controls of the box QPs excluded) or
        ``max(|f|∞, |g + ½h|)`` ("expected", Crocoddyl 2.x/3.x's; ``expected`` is (g, h) of
        :meth:`expected_model`, computed when not given)."""
        if self.stop_criterion == "expected":
            g, h = self.expected_model() if expected is None else expected
            return max(self.problem.gap_norm, abs(g + 0.5 * h))
        if self.stop_criterion == "gradient":
            return float(np.einsum("ti,ti->", self.Qu, self.Qu * self._free))
        return float(-np.einsum("ti,ti->", self.Qu, self.KK[:, :, 0]))

    def expected_model(self) -> tuple[float, float]:
        """(g, h) of the model ΔJ(α) = α g + ½ α² h of the last backward pass (module docstring)."""
        p = self.problem
        T, z = p.T, self._z
        D, F, KK = self._D, p.F, self.KK  # noqa: N806
        D[:, 0] = 1.0
        D[0, 1:z] = p.fs[0]
        views = self.__dict__.get("_expected_views")  # per-knot views, cached for these arrays
        if views is None or views[0] is not F or views[1] is not KK or views[2] is not D:
            views = (F, KK, D, [(KK[t], F[t], D[t, :z], D[t, z:], D[t], D[t + 1, :z]) for t in range(T)])
            self._expected_views = views
        dot = np.dot  # matrix-vector products with out: faster than matmul here
        for Kt, Ft, dz, du, Dt, dn in views[3]:  # noqa: N806
            dot(Kt, dz, out=du)
            dot(Ft, Dt, out=dn)
        Dr = D[:T, 1:]  # noqa: N806
        dT = D[T, 1:z]
        g = float(np.einsum("ti,ti->", p.L[:, 0, 1:], Dr) + p.LxT @ dT)
        LD = np.matmul(p.L[:, 1:, 1:], Dr[:, :, None])[:, :, 0]  # noqa: N806
        h = float(np.einsum("ti,ti->", Dr, LD) + dT @ (p.LxxT @ dT))
        return g, h

    # ------------------------------------------------------------------ forward pass
    def forward_pass(self, alpha: float) -> float | None:
        """Nonlinear rollout of the policy with step α into xs_try/us_try; the cost, or None if non-finite.

        A diverging rollout is an expected outcome of a trial: its overflows raise no numpy warnings.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            return self._forward_pass(alpha)

    def _forward_pass(self, alpha: float) -> float | None:
        p = self.problem
        st, T = p.state, p.T
        xs, us, fs = p.xs, p.us, p.fs
        xt, ut, KK, za = self.xs_try, self.us_try, self.KK, self._za
        contract = alpha != 1.0 and self._has_gaps
        vec = p.vector_state
        box = self._box
        lb, ub = p.u_lb, p.u_ub
        multibody = type(st) is StateMultibody  # diff/integrate write into given buffers
        if multibody and not vec and all(type(m.state) is StateMultibody for m in p.running_models[:1]):
            return self._forward_pass_multibody(alpha, contract)
        if contract:
            xt[0] = st.integrate(xs[0], alpha * fs[0])
        else:
            xt[0] = p.x0
        za[0] = alpha
        dza = za[1:]
        cost = 0.0
        if contract:
            scaled_fs = self._scaled_fs
            np.multiply(fs, alpha - 1.0, out=scaled_fs)
        for t, (m, d) in enumerate(zip(p.running_models, p.running_datas, strict=True)):
            if vec:
                np.subtract(xt[t], xs[t], out=dza)
            elif multibody:
                st.diff(xs[t], xt[t], out=dza)
            else:
                dza[:] = st.diff(xs[t], xt[t])
            u = ut[t]
            np.matmul(KK[t], za, out=u)
            u += us[t]
            if box and self._bounded[t]:
                np.clip(u, lb[t], ub[t], out=u)
            m.calc(d, xt[t], u)
            cost += d.cost
            if contract:
                if vec:
                    np.add(d.xnext, scaled_fs[t + 1], out=xt[t + 1])
                elif multibody:
                    st.integrate(d.xnext, scaled_fs[t + 1], out=xt[t + 1])
                else:
                    xt[t + 1] = st.integrate(d.xnext, scaled_fs[t + 1])
            else:
                xt[t + 1] = d.xnext
        p.terminal_model.calc(p.terminal_data, xt[T], None)
        cost += p.terminal_data.cost
        if not (np.isfinite(cost) and np.all(np.isfinite(xt)) and np.all(np.isfinite(ut))):
            return None
        return float(cost)

    def _rollout_views(self) -> list:
        """Per-knot views (q, v of xs and xs_try, the next knot's rows, the scaled gaps, then the
        knot's gains, nominal control, trial control and trial state), cached."""
        p = self.problem
        key = (p.xs, p.us, self.xs_try, self.us_try, self._scaled_fs, p.fs, self.KK)
        cached = getattr(self, "_views_cache", None)
        if cached is not None and len(cached[0]) == len(key) and all(a is b for a, b in zip(cached[0], key, strict=True)):
            return cached[1]
        nq, nv = p.state.nq, p.state.nv
        xs, us, xt, ut, sf, KK = p.xs, p.us, self.xs_try, self.us_try, self._scaled_fs, self.KK  # noqa: N806
        views = [
            (
                xs[t, :nq],
                xs[t, nq:],
                xt[t, :nq],
                xt[t, nq:],
                xt[t + 1],
                xt[t + 1, :nq],
                xt[t + 1, nq:],
                sf[t + 1, :nv],
                sf[t + 1, nv:],
                KK[t],
                us[t],
                ut[t],
                xt[t],
            )
            for t in range(p.T)
        ]
        self._views_cache = (key, views)
        return views

    def _forward_pass_multibody(self, alpha: float, contract: bool) -> float | None:
        """:meth:`forward_pass` on a :class:`StateMultibody` (same operations, per-knot views cached,
        the state's diff/integrate inlined)."""
        p = self.problem
        st, T = p.state, p.T
        model, nv = st.model, st.nv
        xs, fs = p.xs, p.fs
        xt, ut, za = self.xs_try, self.us_try, self._za
        box = self._box
        lb, ub = p.u_lb, p.u_ub
        bounded = self._bounded
        if contract:
            st.integrate(xs[0], alpha * fs[0], out=xt[0])
            np.multiply(fs, alpha - 1.0, out=self._scaled_fs)
        else:
            xt[0] = p.x0
        za[0] = alpha
        dza = za[1:]
        dza_q, dza_v = dza[:nv], dza[nv:]
        difference, integrate, subtract, add, matmul = pin.difference, pin.integrate, np.subtract, np.add, np.matmul
        cost = 0.0
        views = self._rollout_views()
        # With a problem batch the rollout runs only the dynamics; the costs of all knots follow at once.
        batch = p.batch
        batched = batch is not None
        knots = zip(p.running_models, p.running_datas, views, strict=True)
        if batched and not contract and not (box and bounded.any()):
            # the common case without branches: u = ū + K [α, x ⊖ x̄], the step, x_try[t+1] = xnext
            dot = np.dot  # matrix-vector product with out: faster than matmul here
            plan = batch.dynamics_plan()
            if plan is not None:
                # torque actuation with contacts: calc_dynamics inlined (the same operations)
                cdyn, multiply = pin.constraintDynamics, np.multiply
                for step, (sq, sv, xq, xv, xn, _, _, _, _, Kt, ubar, u, _) in zip(plan, views, strict=True):  # noqa: N806
                    pm, pd, cms, cds, prox, tau, tau_j, a, vn, dtv, qn, dt, d, sm = step
                    dza_q[:] = difference(model, sq, xq)
                    subtract(xv, sv, out=dza_v)
                    dot(Kt, za, out=u)
                    u += ubar
                    d.has_forces = True
                    tau_j[:] = u
                    cdyn(pm, pd, xq, xv, tau, cms, cds, prox)
                    multiply(a, dt, out=vn)
                    vn += xv
                    multiply(vn, dt, out=dtv)
                    qn[:] = integrate(sm, xq, dtv)
                    xn[:] = d.xnext
            else:
                for m, d, (sq, sv, xq, xv, xn, _, _, _, _, Kt, ubar, u, x) in knots:  # noqa: N806
                    dza_q[:] = difference(model, sq, xq)
                    subtract(xv, sv, out=dza_v)
                    dot(Kt, za, out=u)
                    u += ubar
                    m.calc_dynamics(d, x, u)
                    xn[:] = d.xnext
            knots = ()
        for t, (m, d, (sq, sv, xq, xv, xn, xnq, xnv, fq, fv, Kt, ubar, u, x)) in enumerate(knots):  # noqa: N806
            dza_q[:] = difference(model, sq, xq)
            subtract(xv, sv, out=dza_v)
            matmul(Kt, za, out=u)
            u += ubar
            if box and bounded[t]:
                np.clip(u, lb[t], ub[t], out=u)
            if batched:
                m.calc_dynamics(d, x, u)
            else:
                m.calc(d, x, u)
                cost += d.cost
            xnext = d.xnext
            if contract:
                nq = xnq.shape[0]
                xnq[:] = integrate(model, xnext[:nq], fq)
                add(xnext[nq:], fv, out=xnv)
            else:
                xn[:] = xnext
        if batched:
            cost = p.running_costs(xt, ut)
        p.terminal_model.calc(p.terminal_data, xt[T], None)
        cost += p.terminal_data.cost
        if not (np.isfinite(cost) and np.all(np.isfinite(xt)) and np.all(np.isfinite(ut))):
            return None
        return float(cost)

    # ------------------------------------------------------------------ solve
    def _increase(self, reg: float) -> float:
        return max(reg * self.reg_factor, self.reg_min, _REG_FLOOR)

    def _decrease(self, reg: float) -> float:
        reg = reg / self.reg_factor
        return self.reg_min if reg < max(self.reg_min, _REG_FLOOR) else reg

    def _start(self, init_xs: np.ndarray | None, init_us: np.ndarray | None) -> float:
        """Take the initial guess and bounds in; its cost (SolverError where it is not finite)."""
        p = self.problem
        if p.T == 0:
            raise InvalidInputError("empty horizon")
        self._bounded[:] = np.isfinite(p.u_lb).any(axis=1) | np.isfinite(p.u_ub).any(axis=1)
        self._init_trajectory(init_xs, init_us)
        cost = p.cost if p.evaluated else p.calc()
        if not np.isfinite(cost) or not np.all(np.isfinite(p.xnexts)):
            bad = [k for k in range(p.T + 1) if not np.isfinite(p.costs[k]) or (k < p.T and not np.all(np.isfinite(p.xnexts[k])))]
            raise SolverError(f"non-finite cost or next state at the initial guess (knots {bad[:5]})")
        return cost

    def _backward(self, reg: float) -> float:
        """The backward pass at the stored derivatives, regularised up from ``reg`` until every
        Quu is positive definite; the regularisation it used."""
        while (bad := self.backward_pass(reg)) is not None:
            reg = self._increase(reg)
            if reg > self.reg_max:
                raise SolverError(f"Quu is not positive definite at knot {bad} even with regularisation {self.reg_max:g}")
        return reg

    def prepare(self, init_xs: np.ndarray | None = None, init_us: np.ndarray | None = None, iterations: int = 1) -> None:
        """The preparation phase of a real-time iteration (Diehl et al. 2005): of the next
        :meth:`solve`, the first ``iterations - 1`` iterations at the current x0 (a predicted
        state), then the next iteration's evaluation, derivatives and backward pass.

        The last three do not read x0 (only the gap fs[0] does, in the expected improvement and
        the forward pass), so the caller may then set the measured state with
        :meth:`ShootingProblem.update_x0` and call ``solve(prepared=True)``, which starts at that
        iteration's line search; with ``max_iter=1`` the solve is then the ``iterations``-th
        iteration alone. Any other change to the problem in between (trajectory, bounds,
        costs) voids the preparation: ``solve(prepared=True)`` then raises InvalidInputError where
        it can tell (the derivatives no longer valid). Raises :class:`SolverError` on numerical
        failure, as :meth:`solve` would.
        """
        if isinstance(iterations, bool) or not isinstance(iterations, int | np.integer) or iterations < 1:
            raise InvalidInputError(f"prepare: iterations must be an integer >= 1, got {iterations!r}")
        self._prepared = None
        if iterations > 1:
            first = self.solve(init_xs, init_us, max_iter=int(iterations) - 1)
            cost, reg, history = first.cost, first.reg, first.history
            t_diff, t_bwd, t_fwd = first.time_calc_diff, first.time_backward, first.time_forward
        else:
            cost, reg, history = self._start(init_xs, init_us), self.reg_init, []
            t_diff = t_bwd = t_fwd = 0.0
        t0 = time.perf_counter()
        if not self.problem.differentiated:  # (a solve that converged stopped at its derivatives)
            self.problem.calc_diff()
        t1 = time.perf_counter()
        reg = self._backward(reg)
        self._prepared = (cost, reg, history, t_diff + t1 - t0, t_bwd + time.perf_counter() - t1, t_fwd)

    def solve(
        self,
        init_xs: np.ndarray | None = None,
        init_us: np.ndarray | None = None,
        max_iter: int = 100,
        time_budget: float | None = None,
        prepared: bool = False,
    ) -> Solution:
        """Iterate from (init_xs, init_us) (None: the problem's stored trajectory, e.g. after
        :meth:`ShootingProblem.shift`) for at most ``max_iter`` iterations and ``time_budget`` s.

        ``prepared``: continue from :meth:`prepare` (``init_xs``/``init_us`` must then be None):
        the first iteration uses its derivatives and backward pass with the current x0;
        ``max_iter`` counts this call's iterations, while the Solution's ``iterations``, history
        and times include the preparation's (its ``time_total`` does not). The budget is
        checked before each iteration and between line-search trials, so one iteration may
        overrun it. Raises :class:`SolverError` on numerical failure.
        """
        t_start = time.perf_counter()
        p = self.problem
        ready, self._prepared = self._prepared, None
        if prepared:
            if init_xs is not None or init_us is not None:
                raise InvalidInputError("solve(prepared=True) continues the prepared trajectory: init_xs and init_us must be None")
            if ready is None or not p.differentiated:
                raise InvalidInputError("solve(prepared=True) needs prepare() first, with only update_x0 on the problem since")
            cost, reg, earlier, t_diff, t_bwd, t_fwd = ready
        else:
            cost, reg, earlier = self._start(init_xs, init_us), self.reg_init, []
            t_diff = t_bwd = t_fwd = 0.0
        self.history.clear()
        self.history.extend(earlier)
        base = len(earlier)  # the prepared iterations, counted and logged first
        need_diff, gains_current = not prepared, False
        converged, reason = False, StopReason.MAX_ITER
        stop = np.nan
        it = 0
        while it < max_iter:
            t_it = time.perf_counter()
            if time_budget is not None and t_it - t_start >= time_budget:
                reason = StopReason.TIME_BUDGET
                break
            if need_diff:
                p.calc_diff()
                need_diff = False
                t1 = time.perf_counter()
                t_diff += t1 - t_it
            t1 = time.perf_counter()
            if not (prepared and it == 0):  # else the prepared backward pass, at regularisation reg
                reg = self._backward(reg)
            reg_used = reg
            gains_current = True
            gap = p.gap_norm
            self._has_gaps = gap > 0.0
            g, h = self.expected_model()
            stop = self.stopping_criterion((g, h))
            if not np.isfinite(stop):
                raise SolverError("non-finite feedback terms in the backward pass")
            t2 = time.perf_counter()
            t_bwd += t2 - t1
            if stop <= self.th_stop and gap <= self.th_gap:
                converged, reason = True, StopReason.CONVERGED
                it += 1
                self._log(base + it, cost, gap, 0.0, reg_used, stop, 0.0, 0.0, t_start, t_it)
                break
            accepted, time_up, n_bad, alpha, dv, dv_exp = False, False, 0, 0.0, 0.0, 0.0
            tol = 1e-12 * max(1.0, abs(cost))
            for i, alpha in enumerate(self.alphas):
                if i > 0 and time_budget is not None and time.perf_counter() - t_start >= time_budget:
                    time_up = True
                    break
                cost_try = self.forward_pass(alpha)
                if cost_try is None:
                    n_bad += 1
                    continue
                dv = cost - cost_try
                dv_exp = -(alpha * g + 0.5 * alpha * alpha * h)
                ratio = self.th_accept if dv_exp >= 0.0 else self.th_accept_neg
                if dv >= ratio * dv_exp - tol:
                    accepted = True
                    break
            t_fwd += time.perf_counter() - t2
            it += 1
            if accepted:
                cost = p.accept(self.xs_try, self.us_try)
                need_diff, gains_current = True, False
                if alpha > self.th_stepdec:
                    reg = self._decrease(reg)
                elif alpha <= self.th_stepinc:
                    reg = self._increase(reg)
            else:
                if n_bad == len(self.alphas):
                    raise SolverError("every line-search trial produced non-finite values (NaN/Inf in the rollout)")
                p.datas_overwritten()  # a rejected trial; the derivatives are still valid
                reg = self._increase(reg)
            stop_cb = self._log(base + it, cost, p.gap_norm, alpha if accepted else 0.0, reg_used, stop, dv_exp, dv, t_start, t_it)
            if stop_cb:
                reason = StopReason.CALLBACK
                break
            if time_up:
                reason = StopReason.TIME_BUDGET
                break
            if not accepted and reg > self.reg_max:
                reason = StopReason.LINE_SEARCH_FAILED
                break
        self.reg = reg
        if not (np.all(np.isfinite(p.xs)) and np.all(np.isfinite(p.us)) and np.all(np.isfinite(self.KK))):
            raise SolverError("non-finite trajectory or gains at the end of the solve")
        return Solution(
            xs=p.xs.copy(),
            us=p.us.copy(),
            K=self.K.copy(),
            k=self.k.copy(),
            cost=float(cost),
            gap_norm=p.gap_norm,
            iterations=base + it,
            converged=converged,
            stop_reason=reason,
            stop=float(stop),
            reg=reg,
            history=list(self.history),
            time_total=time.perf_counter() - t_start,
            time_calc_diff=t_diff,
            time_backward=t_bwd,
            time_forward=t_fwd,
            gains_current=gains_current,
        )

    def _log(self, it, cost, gap, step, reg, stop, expected, actual, t_start, t_it) -> bool:
        now = time.perf_counter()
        entry = IterationLog(
            it - 1, float(cost), float(gap), float(step), float(reg), float(stop), float(expected), float(actual), now - t_start, now - t_it
        )
        self.history.append(entry)
        stop_requested = False
        for cb in self.callbacks:
            if cb(entry) is True:
                stop_requested = True
        return stop_requested


class SolverDDP(SolverFDDP):
    """Classical DDP / iLQR (single shooting): the initial trajectory is the rollout of the
    initial controls from x0 (``init_xs`` is ignored), so every iterate is feasible."""

    def _init_trajectory(self, init_xs: np.ndarray | None, init_us: np.ndarray | None) -> None:
        p = self.problem
        p.set_trajectory(None, init_us)
        xs = p.rollout(p.us)  # the running datas now hold calc at (xs, us)
        p.terminal_model.calc(p.terminal_data, xs[p.T], None)
        p.accept(xs, p.us)


class SolverBoxFDDP(SolverFDDP):
    """FDDP with the control bounds ``u_lb``/``u_ub`` of the running models.

    Backward pass: per bounded knot, the box QP ``min ½ duᵀ(Quu+μI)du + Quᵀdu``,
    ``u_lb - ū <= du <= u_ub - ū`` by projected Newton (warm started at the
    previous k); the feedback gain lives in the free subspace
    (``K_free = -Quu_ff⁻¹ Qux_free``, zero rows for the clamped controls).
    Forward pass: controls clamped into the bounds. The initial controls are
    clipped into the bounds.
    """

    _box = True

    def _init_trajectory(self, init_xs: np.ndarray | None, init_us: np.ndarray | None) -> None:
        p = self.problem
        p.set_trajectory(init_xs, init_us)
        np.clip(p.us, p.u_lb, p.u_ub, out=p.us)
        p.invalidate()

    def _box_step(self, t: int, Q: np.ndarray, Quu_r: np.ndarray, Gt: np.ndarray, x0: np.ndarray) -> None:  # noqa: N803
        """Knot t's step and gains ``Gt`` within its control box, given the unconstrained ones in ``Gt``
        (``x0``: the box QP's warm start)."""
        p, z = self.problem, self._z
        u = p.us[t]
        lb, ub = p.u_lb[t] - u, p.u_ub[t] - u
        x = Gt[:, 0]
        if (x >= lb).all() and (x <= ub).all():
            self._free[t] = 1.0
            return
        x, free, fac = box_qp(Quu_r, Q[z:, 0], lb, ub, x0)
        Gt[:] = 0.0
        Gt[:, 0] = x
        self._free[t] = free
        if fac is not None:
            Gt[free, 1:] = -dpotrs(fac, Q[z:, 1:z][free], lower=0)[0]
