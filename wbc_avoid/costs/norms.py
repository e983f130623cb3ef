"""MuJoCo MPC norms: scalar penalties of a residual vector with gradient and Hessian.

Each norm maps a residual ``r`` (n) to a value, its gradient ``g`` (n) and its
Hessian ``H`` (n x n). Ids and parameters follow MJPC (``p`` and ``q`` are the
norm's first and second parameters; sums run over residual entries):

==== ============ ==================================================
 id   name         value
==== ============ ==================================================
 -1   null         r_0 (dimension 1)
  0   quadratic    0.5 r·r
  1   L22          (‖r‖^q + p^q)^(1/q) − p
  2   L2           sqrt(r·r + p²) − p
  3   cosh         Σ p² (cosh(r_i/p) − 1)
  5   power loss   Σ |r_i|^p
  6   smooth abs   Σ sqrt(r_i² + p²) − p
  7   smooth abs 2 Σ (|r_i|^q + p^q)^(1/q) − p
  8   rectify      Σ p log(1 + exp(r_i/p)); with p ≤ 0, Σ max(r_i, 0)
==== ============ ==================================================

Numerical safety:

* rectify uses a stable softplus ``max(x, 0) + log1p(exp(−|x|))`` and a stable
  sigmoid, finite for any ``r/p`` (checked at ±1000);
* cosh clamps ``r/p`` to ±:data:`COSH_ARG_MAX` (value and derivatives then
  saturate instead of overflowing) and uses ``2 sinh²(x/2)`` for the value;
* L2, L22, smooth abs, smooth abs 2 need ``p > 0`` and are smooth everywhere
  for ``q ≥ 2``;
* power loss with ``p < 2`` and L22 / smooth abs 2 with ``q < 2`` have an
  unbounded Hessian at ``r = 0``. There the Hessian is evaluated with ``|r_i|``
  (or ``‖r‖``) floored at :data:`SINGULAR_HESSIAN_FLOOR`; it is exact wherever
  the magnitude exceeds the floor. The gradient stays exact; at exactly 0 it
  is the subgradient 0. With ``p < 1`` (power loss) or ``q < 1`` the norm is
  concave away from 0 and its exact Hessian is negative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum

import numpy as np

from . import CostConfigError

__all__ = ["COSH_ARG_MAX", "SINGULAR_HESSIAN_FLOOR", "Norm", "NormKind"]

SINGULAR_HESSIAN_FLOOR = 1e-6
"""Magnitude below which a singular Hessian (power loss p < 2, L22 / smooth abs 2 q < 2) is frozen."""

COSH_ARG_MAX = 700.0
"""Largest |r/p| the cosh norm evaluates; beyond, value and derivatives saturate (cosh(710) overflows)."""


class NormKind(IntEnum):
    """MJPC norm ids."""

    NULL = -1
    QUADRATIC = 0
    L22 = 1
    L2 = 2
    COSH = 3
    POWER_LOSS = 5
    SMOOTH_ABS = 6
    SMOOTH_ABS2 = 7
    RECTIFY = 8


# Parameters each norm takes, in MJPC order, and whether they must be > 0.
_PARAMS: dict[NormKind, tuple[str, ...]] = {
    NormKind.NULL: (),
    NormKind.QUADRATIC: (),
    NormKind.L22: ("p", "q"),
    NormKind.L2: ("p",),
    NormKind.COSH: ("p",),
    NormKind.POWER_LOSS: ("p",),
    NormKind.SMOOTH_ABS: ("p",),
    NormKind.SMOOTH_ABS2: ("p", "q"),
    NormKind.RECTIFY: ("p",),
}


def _kind(kind: NormKind | int) -> NormKind:
    try:
        return NormKind(int(kind))
    except (ValueError, TypeError):
        known = ", ".join(f"{k.value} ({k.name.lower()})" for k in NormKind)
        raise CostConfigError(f"unknown MJPC norm id {kind!r}; known ids: {known}") from None


class Norm:
    """One MJPC norm with its parameters.

    Args:
        kind: MJPC norm id (:class:`NormKind` or int).
        p, q: the norm's parameters (see the module table); required exactly
            for the norms that take them. Units are those of the residual.

    Raises:
        CostConfigError: unknown id, missing, extra or invalid parameter.
    """

    __slots__ = ("kind", "p", "q", "_revisions")

    def __init__(self, kind: NormKind | int, p: float | None = None, q: float | None = None) -> None:
        object.__setattr__(self, "_revisions", [])  # the revisions of the cost sums holding a term with this norm
        self.kind = kind
        names = _PARAMS[self.kind]
        given = {"p": p, "q": q}
        for name, value in given.items():
            if name in names and value is None:
                raise CostConfigError(f"norm {self.kind.name} needs parameter {name}")
            if name not in names and value is not None:
                raise CostConfigError(f"norm {self.kind.name} takes parameters {names or 'none'}, got {name}={value!r}")
        object.__setattr__(self, "p", self._param("p", p) if "p" in names else 0.0)
        object.__setattr__(self, "q", self._param("q", q) if "q" in names else 0.0)

    def __setattr__(self, name: str, value) -> None:
        """``kind`` (an int is converted), ``p`` and ``q`` are settable in place, validated as in the
        constructor. An edit is a structural edit of every cost sum holding a term with the norm
        (their batches and compiled functions hold its kind and parameters): it moves their
        revisions' ``structure`` count. Reads stay plain slot reads (the norms are read per knot)."""
        if name == "kind":
            value = _kind(value)
        elif name in ("p", "q"):
            value = self._param(name, value)
        else:  # _revisions (a copy or unpickling sets it too)
            object.__setattr__(self, name, value)
            return
        object.__setattr__(self, name, value)
        for r in getattr(self, "_revisions", ()):  # unset only while unpickling
            r.structure += 1

    def __reduce__(self):
        """Pickle and copy through the constructor (the parameters the kind takes), with the links."""
        names = _PARAMS[self.kind]
        args = (self.kind, self.p if "p" in names else None, self.q if "q" in names else None)
        return Norm, args, (None, {"_revisions": self._revisions})

    def _param(self, name: str, value: float) -> float:
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise CostConfigError(f"norm {self.kind.name}: parameter {name} must be a number, got {value!r}") from None
        if not math.isfinite(value):
            raise CostConfigError(f"norm {self.kind.name}: parameter {name} must be finite, got {value}")
        if value <= 0.0 and self.kind != NormKind.RECTIFY:
            raise CostConfigError(f"norm {self.kind.name}: parameter {name} must be > 0, got {value}")
        return value

    @classmethod
    def from_mjpc(cls, norm_id: int, params: Sequence[float] = ()) -> Norm:
        """Norm from an MJPC id and its parameter list (extra trailing parameters are ignored)."""
        kind = _kind(norm_id)
        names = _PARAMS[kind]
        if len(params) < len(names):
            raise CostConfigError(f"norm {kind.name} needs {len(names)} parameters {names}, got {list(params)}")
        return cls(kind, **dict(zip(names, params, strict=False)))

    def __repr__(self) -> str:
        args = ", ".join(f"{n}={getattr(self, n)!r}" for n in _PARAMS[self.kind])
        return f"Norm({self.kind.name}{', ' + args if args else ''})"

    # --------------------------------------------------------------- checks
    def check_dim(self, n: int) -> None:
        """Raise :class:`CostConfigError` when the norm cannot take a residual of size ``n``."""
        if n < 1:
            raise CostConfigError(f"norm {self.kind.name}: residual dimension must be >= 1, got {n}")
        if self.kind == NormKind.NULL and n != 1:
            raise CostConfigError(f"norm NULL takes a residual of dimension 1, got {n}")

    # ----------------------------------------------------------- evaluation
    @property
    def rank_one(self) -> bool:
        """The Hessian has a rank-one part (L2, L22): see :meth:`derivatives_into`."""
        return self.kind in _RANK_ONE

    def value(self, r: np.ndarray) -> float:
        """Norm value at ``r`` (no derivatives)."""
        return _VALUE[self.kind](np.asarray(r, dtype=float), self.p, self.q)

    def evaluate(self, r: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Value, gradient g (n) and Hessian H (n x n) at ``r``, in new arrays."""
        r = np.asarray(r, dtype=float)
        n = r.shape[0]
        g = np.zeros(n)
        H = np.zeros((n, n))
        return self._eval(r, g, H), g, H

    def evaluate_into(self, r: np.ndarray, g: np.ndarray, H: np.ndarray) -> float:
        """Value at ``r``; writes the gradient into ``g`` (n) and the Hessian into ``H`` (n x n)."""
        return self._eval(r, g, H)

    def derivatives_into(self, r: np.ndarray, g: np.ndarray, hd: np.ndarray, u: np.ndarray) -> float:
        """Gradient and structured Hessian at ``r``: ``H = diag(hd) + beta u uᵀ``; returns ``beta``.

        Writes the gradient into ``g`` (n) and the Hessian's diagonal part into ``hd`` (n).
        ``beta`` is 0.0 for the diagonal norms (``u`` is then not written); for L2 and L22
        (:attr:`rank_one`) ``u`` (n) receives the unit direction ``r / |r|`` (zero at r = 0).
        Same numbers as :meth:`evaluate_into` (which assembles the dense H from these).
        """
        return _DERIVS[self.kind](r, self.p, self.q, g, hd, u)

    def expression(self, r):
        """The value at a CasADi column ``r`` as a CasADi expression (the compiled knot,
        :mod:`wbc_avoid.costs.compiled_knot`, whose derivatives CasADi takes from it): the formulas
        of the table above, with rectify's stable softplus and cosh's clamp at
        :data:`COSH_ARG_MAX`. Equal to :meth:`value` (tested). The norms whose Hessian is singular at
        0 (power loss p < 2, L22 and smooth abs 2 q < 2) have none: NotImplementedError.
        """
        import casadi as ca

        k, p, q = self.kind, self.p, self.q
        if k == NormKind.NULL:
            return r[0]
        if k == NormKind.QUADRATIC:
            return 0.5 * ca.sumsqr(r)
        if k == NormKind.L2:
            return ca.sqrt(ca.sumsqr(r) + p * p) - p
        if k == NormKind.L22 and q >= 2.0:
            return (ca.sumsqr(r) ** (0.5 * q) + p**q) ** (1.0 / q) - p
        if k == NormKind.COSH:
            x = ca.fmin(ca.fmax(r / p, -COSH_ARG_MAX), COSH_ARG_MAX)
            return 2.0 * p * p * ca.sumsqr(ca.sinh(0.5 * x))
        if k == NormKind.POWER_LOSS and p >= 2.0:
            return ca.sum1((r * r) ** (0.5 * p))
        if k == NormKind.SMOOTH_ABS:
            return ca.sum1(ca.sqrt(r * r + p * p) - p)
        if k == NormKind.SMOOTH_ABS2 and q >= 2.0:
            return ca.sum1(((r * r) ** (0.5 * q) + p**q) ** (1.0 / q) - p)
        if k == NormKind.RECTIFY:
            if p <= 0.0:
                return ca.sum1(ca.fmax(r, 0.0))
            x = r / p
            return p * ca.sum1(ca.fmax(x, 0.0) + ca.log1p(ca.exp(-ca.fabs(x))))
        raise NotImplementedError(f"{self!r} has no CasADi form (its Hessian is singular at 0)")

    def _eval(self, r: np.ndarray, g: np.ndarray | None, H: np.ndarray | None) -> float:
        value = _VALUE[self.kind](r, self.p, self.q)
        if g is not None:
            n = r.shape[0]
            hd, u = np.empty(n), np.empty(n)
            beta = _DERIVS[self.kind](r, self.p, self.q, g, hd, u)
            if beta != 0.0:
                np.multiply.outer(u, u, out=H)
                H *= beta
            else:
                H.fill(0.0)
            H.flat[:: n + 1] += hd
        return value


# --------------------------------------------------------------------- helpers
# Residuals with at most this many entries are evaluated with Python floats (math module):
# a numpy call costs about a microsecond whatever the size, a scalar operation 50 ns.
_SCALAR_MAX = 8
_COSH_MAX = np.float64(COSH_ARG_MAX)  # numpy scalars: no conversion per call
_HALF_COSH_MAX = np.float64(0.5 * COSH_ARG_MAX)


def _root_sum(a, p: float, q: float):
    """T = (a^q + p^q)^(1/q) for a >= 0 without overflow (scalar or array), p > 0.

    With m = max(a, p) and t = min(a, p) / m <= 1: T = m exp(log1p(t^q) / q).
    """
    a = np.asarray(a, dtype=float)
    m = np.maximum(a, p)
    t = np.minimum(a, p) / m
    return m * np.exp(np.log1p(t**q) / q)


def _radial_value(a, p: float, q: float):
    """(a^q + p^q)^(1/q) - p, exact near 0 (expm1) and without overflow for a >> p.

    With m = max(a, p), t = min(a, p) / m and E = expm1(log1p(t^q) / q): m E + (m - p)
    (= p E for a <= p, = a exp(...) - p for a > p).
    """
    a = np.asarray(a, dtype=float)
    m = np.maximum(a, p)
    t = np.minimum(a, p) / m
    return m * np.expm1(np.log1p(t**q) / q) + (m - p)


def _root_sum_scalar(a: float, p: float, q: float) -> float:
    if a > p:
        return a * math.exp(math.log1p((p / a) ** q) / q)
    return p * math.exp(math.log1p((a / p) ** q) / q)


def _radial_value_scalar(a: float, p: float, q: float) -> float:
    if a > p:
        return a * math.expm1(math.log1p((p / a) ** q) / q) + (a - p)
    return p * math.expm1(math.log1p((a / p) ** q) / q)


# ---- values: f(r, p, q) -> float
def _v_null(r, p, q):
    if r.shape[0] != 1:
        raise CostConfigError(f"norm NULL takes a residual of dimension 1, got {r.shape[0]}")
    return float(r[0])


def _v_quadratic(r, p, q):
    return 0.5 * float(r @ r)


def _v_l22(r, p, q):
    s = math.hypot(*r.tolist()) if r.shape[0] <= _SCALAR_MAX else math.sqrt(float(r @ r))
    return _radial_value_scalar(s, p, q)


def _v_l2(r, p, q):
    c = float(r @ r)
    return c / (math.sqrt(c + p * p) + p)


def _v_cosh(r, p, q):
    if r.shape[0] <= _SCALAR_MAX:
        total = 0.0
        for ri in r.tolist():
            x = min(max(ri / p, -COSH_ARG_MAX), COSH_ARG_MAX)
            s = math.sinh(0.5 * x)
            total += s * s
        return 2.0 * p * p * total
    x = np.divide(r, 2.0 * p)  # = clip(r / p) / 2 after the clip at COSH_ARG_MAX / 2
    np.minimum(x, _HALF_COSH_MAX, out=x)
    np.maximum(x, -_HALF_COSH_MAX, out=x)
    np.sinh(x, out=x)
    return 2.0 * p * p * float(x @ x)


def _v_power(r, p, q):
    return float(np.sum(np.abs(r) ** p))


def _v_smooth_abs(r, p, q):
    pp = p * p
    if r.shape[0] <= _SCALAR_MAX:
        total = 0.0
        for ri in r.tolist():
            rr = ri * ri
            total += rr / (math.sqrt(rr + pp) + p)
        return total
    rr = r * r
    s = np.sqrt(rr + pp)
    s += p
    return float(np.sum(rr / s))


def _v_smooth_abs2(r, p, q):
    if r.shape[0] <= _SCALAR_MAX:
        total = 0.0
        for ri in r.tolist():
            total += _radial_value_scalar(abs(ri), p, q)
        return total
    return float(np.sum(_radial_value(np.abs(r), p, q)))


def _v_rectify(r, p, q):
    if p <= 0.0:
        return float(np.sum(np.maximum(r, 0.0)))
    x = r / p
    e = np.exp(-np.abs(x))  # in (0, 1]: never overflows
    return float(p * np.sum(np.maximum(x, 0.0) + np.log1p(e)))


# ---- derivatives: f(r, p, q, g, hd, u) -> beta, H = diag(hd) + beta u u'
def _d_null(r, p, q, g, hd, u):
    g[0] = 1.0
    hd[0] = 0.0
    return 0.0


def _d_quadratic(r, p, q, g, hd, u):
    g[:] = r
    hd.fill(1.0)
    return 0.0


def _d_l2(r, p, q, g, hd, u):
    # H = I / s - r r' / s^3 = I / s - (1/s) w w', w = r / s = g.
    s = math.sqrt(float(r @ r) + p * p)
    np.divide(r, s, out=g)
    hd.fill(1.0 / s)
    u[:] = g
    return -1.0 / s


def _d_l22(r, p, q, g, hd, u):
    # Radial function phi(s) = (s^q + p^q)^(1/q) - p of s = |r|. With T = (s^q + p^q)^(1/q):
    # g = (s/T)^(q-1) u, H = a I + b u u', u = r/s,
    # a = (s/T)^(q-2) / T, b = ((q-2) (p/T)^q (s/T)^(q-2) - (s/T)^(2q-2)) / T.
    # Every ratio is <= 1, so nothing overflows for large |r|.
    n = r.shape[0]
    small = n <= _SCALAR_MAX
    if small:
        rl = r.tolist()
        s = math.hypot(*rl)
    else:
        s = math.sqrt(float(r @ r))
    sh = max(s, SINGULAR_HESSIAN_FLOOR) if q < 2.0 else s
    th = _root_sum_scalar(sh, p, q)
    ratio = sh / th
    a = ratio ** (q - 2.0) / th
    if s > 0.0:  # (at s = 0: u = 0 and the gradient is 0, the subgradient at the kink for q < 1)
        gs = (s / _root_sum_scalar(s, p, q)) ** (q - 1.0)
    if small:
        for i, ri in enumerate(rl):
            ui = ri / s if s > 0.0 else 0.0
            u[i] = ui
            g[i] = ui * gs if s > 0.0 else 0.0
            hd[i] = a
    else:
        if s > 0.0:
            np.divide(r, s, out=u)
            np.multiply(u, gs, out=g)
        else:
            u.fill(0.0)
            g.fill(0.0)
        hd.fill(a)
    return ((q - 2.0) * (p / th) ** q * ratio ** (q - 2.0) - ratio ** (2.0 * q - 2.0)) / th


def _d_cosh(r, p, q, g, hd, u):
    n = r.shape[0]
    if n <= _SCALAR_MAX:
        for i, ri in enumerate(r.tolist()):
            x = min(max(ri / p, -COSH_ARG_MAX), COSH_ARG_MAX)
            g[i] = p * math.sinh(x)
            hd[i] = math.cosh(x)
        return 0.0
    _cosh_entries(r, p, g, hd)
    return 0.0


def _cosh_entries(r, p: float, g, hd) -> None:
    """Gradient and Hessian diagonal of cosh entry by entry, for arrays of any shape."""
    x = np.divide(r, p, out=hd)  # hd as scratch
    np.clip(x, -_COSH_MAX, _COSH_MAX, out=x)
    np.sinh(x, out=g)
    g *= p
    np.cosh(x, out=hd)


def _d_power(r, p, q, g, hd, u):
    a = np.abs(r)
    nz = a > 0.0
    g.fill(0.0)
    g[nz] = p * a[nz] ** (p - 1.0) * np.sign(r[nz])
    ah = np.maximum(a, SINGULAR_HESSIAN_FLOOR) if p < 2.0 else a
    np.multiply(p * (p - 1.0), ah ** (p - 2.0), out=hd)
    return 0.0


def _d_smooth_abs(r, p, q, g, hd, u):
    pp = p * p
    if r.shape[0] <= _SCALAR_MAX:
        for i, ri in enumerate(r.tolist()):
            s = math.sqrt(ri * ri + pp)
            g[i] = ri / s
            hd[i] = pp / (s * s * s)
        return 0.0
    _smooth_abs_entries(r, p, g, hd)
    return 0.0


def _smooth_abs_entries(r, p: float, g, hd) -> None:
    """Gradient and Hessian diagonal of smooth abs entry by entry, for arrays of any shape."""
    pp = p * p
    s = np.multiply(r, r, out=hd)  # hd as scratch
    s += pp
    np.sqrt(s, out=s)
    np.divide(r, s, out=g)
    s3 = s * s
    s3 *= s
    np.divide(pp, s3, out=hd)


def _d_smooth_abs2(r, p, q, g, hd, u):
    # Per entry phi(a) = (a^q + p^q)^(1/q) - p, a = |r_i|, T = (a^q + p^q)^(1/q):
    # phi' = (a/T)^(q-1), phi'' = (q-1) (p/T)^q (a/T)^(q-2) / T (ratios <= 1: no overflow).
    floor = q < 2.0
    if r.shape[0] <= _SCALAR_MAX:
        for i, ri in enumerate(r.tolist()):
            a = abs(ri)
            if a > 0.0:
                gi = (a / _root_sum_scalar(a, p, q)) ** (q - 1.0)
                g[i] = gi if ri > 0.0 else -gi
            else:
                g[i] = 0.0
            ah = max(a, SINGULAR_HESSIAN_FLOOR) if floor else a
            th = _root_sum_scalar(ah, p, q)
            hd[i] = (q - 1.0) * (p / th) ** q * (ah / th) ** (q - 2.0) / th
        return 0.0
    _smooth_abs2_entries(r, p, q, g, hd)
    return 0.0


def _smooth_abs2_entries(r, p: float, q: float, g, hd) -> None:
    """Gradient and Hessian diagonal of smooth abs 2 entry by entry, for arrays of any shape."""
    a = np.abs(r)
    if q < 1.0:
        with np.errstate(divide="ignore"):
            gm = (a / _root_sum(a, p, q)) ** (q - 1.0)
        gm[a == 0.0] = 0.0
    else:
        gm = (a / _root_sum(a, p, q)) ** (q - 1.0)
    np.copysign(gm, r, out=g)
    if q >= 1.0:
        g *= a > 0.0  # sign(0) = 0
    ah = np.maximum(a, SINGULAR_HESSIAN_FLOOR) if q < 2.0 else a
    th = _root_sum(ah, p, q)
    np.multiply((q - 1.0) * (p / th) ** q, (ah / th) ** (q - 2.0), out=hd)
    hd /= th


def _d_rectify(r, p, q, g, hd, u):
    if p <= 0.0:
        np.greater(r, 0.0, out=g, casting="unsafe")
        hd.fill(0.0)
        return 0.0
    x = r / p
    e = np.exp(-np.abs(x))  # in (0, 1]: never overflows
    # sigmoid(x) = 1/(1+e) for x >= 0, e/(1+e) for x < 0; sigmoid(x) sigmoid(-x) = e/(1+e)^2.
    one_e = 1.0 + e
    np.divide(np.where(x >= 0.0, 1.0, e), one_e, out=g)
    np.divide(e, one_e * one_e * p, out=hd)
    return 0.0


_VALUE = {
    NormKind.NULL: _v_null,
    NormKind.QUADRATIC: _v_quadratic,
    NormKind.L22: _v_l22,
    NormKind.L2: _v_l2,
    NormKind.COSH: _v_cosh,
    NormKind.POWER_LOSS: _v_power,
    NormKind.SMOOTH_ABS: _v_smooth_abs,
    NormKind.SMOOTH_ABS2: _v_smooth_abs2,
    NormKind.RECTIFY: _v_rectify,
}
_DERIVS = {
    NormKind.NULL: _d_null,
    NormKind.QUADRATIC: _d_quadratic,
    NormKind.L22: _d_l22,
    NormKind.L2: _d_l2,
    NormKind.COSH: _d_cosh,
    NormKind.POWER_LOSS: _d_power,
    NormKind.SMOOTH_ABS: _d_smooth_abs,
    NormKind.SMOOTH_ABS2: _d_smooth_abs2,
    NormKind.RECTIFY: _d_rectify,
}
_RANK_ONE = frozenset((NormKind.L2, NormKind.L22))


# ------------------------------------------------------------- many residuals at once
# The same norms on every row of an (m, n) array (m residuals of one term, e.g. one per knot of a
# horizon): one numpy call per operation instead of one Python call per residual. Same formulas
# as the per-vector kernels above (the scalar shortcuts aside), so the same numbers up to rounding.
def _rows_sq(R: np.ndarray) -> np.ndarray:  # noqa: N803
    return np.einsum("ij,ij->i", R, R)


def values_rows(norm: Norm, R: np.ndarray, out: np.ndarray) -> np.ndarray:  # noqa: N803
    """Norm value of every row of ``R`` (m x n) into ``out`` (m); returns ``out``."""
    kind, p, q = norm.kind, norm.p, norm.q
    if kind is NormKind.QUADRATIC:
        np.einsum("ij,ij->i", R, R, out=out)
        out *= 0.5
    elif kind is NormKind.NULL:
        if R.shape[1] != 1:
            raise CostConfigError(f"norm NULL takes a residual of dimension 1, got {R.shape[1]}")
        out[:] = R[:, 0]
    elif kind is NormKind.L2:
        c = _rows_sq(R)
        np.divide(c, np.sqrt(c + p * p) + p, out=out)
    elif kind is NormKind.L22:
        out[:] = _radial_value(np.sqrt(_rows_sq(R)), p, q)
    elif kind is NormKind.COSH:
        x = np.divide(R, 2.0 * p)
        np.clip(x, -_HALF_COSH_MAX, _HALF_COSH_MAX, out=x)
        np.sinh(x, out=x)
        np.einsum("ij,ij->i", x, x, out=out)
        out *= 2.0 * p * p
    elif kind is NormKind.POWER_LOSS:
        np.sum(np.abs(R) ** p, axis=1, out=out)
    elif kind is NormKind.SMOOTH_ABS:
        rr = R * R
        np.sum(rr / (np.sqrt(rr + p * p) + p), axis=1, out=out)
    elif kind is NormKind.SMOOTH_ABS2:
        np.sum(_radial_value(np.abs(R), p, q), axis=1, out=out)
    elif kind is NormKind.RECTIFY:
        if p <= 0.0:
            np.sum(np.maximum(R, 0.0), axis=1, out=out)
        else:
            x = R / p
            np.sum(np.maximum(x, 0.0) + np.log1p(np.exp(-np.abs(x))), axis=1, out=out)
            out *= p
    else:  # pragma: no cover - every NormKind is handled above
        raise CostConfigError(f"norm {kind!r} has no row kernel")
    return out


def derivatives_rows(norm: Norm, R: np.ndarray, G: np.ndarray, Hd: np.ndarray, U: np.ndarray, beta: np.ndarray) -> None:  # noqa: N803
    """Gradient and structured Hessian of every row of ``R`` (m x n), as :meth:`Norm.derivatives_into`
    row by row: ``G``, ``Hd`` (m x n) get the gradients and the Hessians' diagonal parts, ``beta`` (m)
    the rank-one coefficients (0 for the diagonal norms, whose ``U`` is not written) and ``U`` (m x n)
    the unit directions ``r / |r|`` of L2 / L22 (zero rows at r = 0)."""
    kind, p, q = norm.kind, norm.p, norm.q
    if kind is NormKind.QUADRATIC:
        G[:] = R
        Hd.fill(1.0)
        beta.fill(0.0)
        return
    if kind is NormKind.L2:
        s = np.sqrt(_rows_sq(R) + p * p)[:, None]
        np.divide(R, s, out=G)
        Hd[:] = 1.0 / s
        U[:] = G
        np.divide(-1.0, s[:, 0], out=beta)
        return
    if kind is NormKind.L22:
        s = np.sqrt(_rows_sq(R))
        sh = np.maximum(s, SINGULAR_HESSIAN_FLOOR) if q < 2.0 else s
        th = _root_sum(sh, p, q)
        ratio = sh / th
        Hd[:] = (ratio ** (q - 2.0) / th)[:, None]
        beta[:] = ((q - 2.0) * (p / th) ** q * ratio ** (q - 2.0) - ratio ** (2.0 * q - 2.0)) / th
        pos = s > 0.0
        safe = np.where(pos, s, 1.0)
        np.divide(R, safe[:, None], out=U)
        U[~pos] = 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            gs = np.where(pos, (s / _root_sum(safe, p, q)) ** (q - 1.0), 0.0)
        np.multiply(U, gs[:, None], out=G)
        return
    beta.fill(0.0)
    if kind is NormKind.NULL:
        G.fill(0.0)
        G[:, 0] = 1.0
        Hd.fill(0.0)
    elif kind is NormKind.COSH:
        _cosh_entries(R, p, G, Hd)
    elif kind is NormKind.POWER_LOSS:
        _d_power(R, p, q, G, Hd, U)  # entry by entry: any shape, as rectify's
    elif kind is NormKind.SMOOTH_ABS:
        _smooth_abs_entries(R, p, G, Hd)
    elif kind is NormKind.SMOOTH_ABS2:
        _smooth_abs2_entries(R, p, q, G, Hd)
    elif kind is NormKind.RECTIFY:
        _d_rectify(R, p, q, G, Hd, U)  # entry by entry: any shape
    else:  # pragma: no cover
        raise CostConfigError(f"norm {kind!r} has no row kernel")
