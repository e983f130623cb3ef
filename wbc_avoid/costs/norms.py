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

    __slots__ = ("kind", "p", "q")

    def __init__(self, kind: NormKind | int, p: float | None = None, q: float | None = None) -> None:
        self.kind = _kind(kind)
        names = _PARAMS[self.kind]
        given = {"p": p, "q": q}
        for name, value in given.items():
            if name in names and value is None:
                raise CostConfigError(f"norm {self.kind.name} needs parameter {name}")
            if name not in names and value is not None:
                raise CostConfigError(f"norm {self.kind.name} takes parameters {names or 'none'}, got {name}={value!r}")
        self.p = self._param("p", p) if "p" in names else 0.0
        self.q = self._param("q", q) if "q" in names else 0.0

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
    def value(self, r: np.ndarray) -> float:
        """Norm value at ``r`` (no derivatives)."""
        return self._eval(np.asarray(r, dtype=float), None, None)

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

    def _eval(self, r: np.ndarray, g: np.ndarray | None, H: np.ndarray | None) -> float:
        k, p, q = self.kind, self.p, self.q
        if k == NormKind.NULL:
            self.check_dim(r.shape[0])
            if g is not None:
                g[0] = 1.0
                H[0, 0] = 0.0
            return float(r[0])
        if k == NormKind.QUADRATIC:
            if g is not None:
                g[:] = r
                _set_diag(H, 1.0)
            return 0.5 * float(r @ r)
        if k == NormKind.L22:
            return _l22(r, p, q, g, H)
        if k == NormKind.L2:
            c = float(r @ r)
            s = math.sqrt(c + p * p)
            if g is not None:
                np.divide(r, s, out=g)
                np.multiply.outer(r, r, out=H)
                H *= -1.0 / s**3
                H.flat[:: r.shape[0] + 1] += 1.0 / s
            return c / (s + p)
        if k == NormKind.COSH:
            x = np.clip(r / p, -COSH_ARG_MAX, COSH_ARG_MAX)
            if g is not None:
                np.multiply(p, np.sinh(x), out=g)
                _set_diag(H, np.cosh(x))
            return float(2.0 * p * p * np.sum(np.sinh(0.5 * x) ** 2))
        if k == NormKind.POWER_LOSS:
            return _power(r, p, g, H)
        if k == NormKind.SMOOTH_ABS:
            s = np.sqrt(r * r + p * p)
            if g is not None:
                np.divide(r, s, out=g)
                _set_diag(H, p * p / s**3)
            return float(np.sum(r * r / (s + p)))
        if k == NormKind.SMOOTH_ABS2:
            return _smooth_abs2(r, p, q, g, H)
        if k == NormKind.RECTIFY:
            return _rectify(r, p, g, H)
        raise CostConfigError(f"norm {k!r} has no implementation")  # pragma: no cover


# --------------------------------------------------------------------- helpers
def _set_diag(H: np.ndarray, diag: float | np.ndarray) -> None:
    H.fill(0.0)
    H.flat[:: H.shape[0] + 1] = diag


def _root_sum(a, p: float, q: float):
    """T = (a^q + p^q)^(1/q) for a >= 0 without overflow (scalar or array)."""
    a = np.asarray(a, dtype=float)
    big = a > p
    with np.errstate(divide="ignore", over="ignore"):
        small_form = p * np.exp(np.log1p((np.minimum(a, p) / p) ** q) / q)
        big_form = a * np.exp(np.log1p((p / np.where(big, a, 1.0)) ** q) / q)
    return np.where(big, big_form, small_form)


def _radial_value(a, p: float, q: float):
    """(a^q + p^q)^(1/q) - p, exact near 0 (expm1) and without overflow for a >> p."""
    a = np.asarray(a, dtype=float)
    big = a > p
    with np.errstate(divide="ignore", over="ignore"):
        small_form = p * np.expm1(np.log1p((np.minimum(a, p) / p) ** q) / q)
        big_form = a * np.exp(np.log1p((p / np.where(big, a, 1.0)) ** q) / q) - p
    return np.where(big, big_form, small_form)


def _l22(r: np.ndarray, p: float, q: float, g: np.ndarray | None, H: np.ndarray | None) -> float:
    # Radial function phi(s) = (s^q + p^q)^(1/q) - p of s = |r|. With T = (s^q + p^q)^(1/q):
    # g = (s/T)^(q-1) u, H = a I + b u u', u = r/s,
    # a = (s/T)^(q-2) / T, b = ((q-2) (p/T)^q (s/T)^(q-2) - (s/T)^(2q-2)) / T.
    # Every ratio is <= 1, so nothing overflows for large |r|.
    s = float(np.linalg.norm(r))
    value = float(_radial_value(s, p, q))
    if g is None:
        return value
    n = r.shape[0]
    u = r / s if s > 0.0 else np.zeros(n)
    big_t = float(_root_sum(s, p, q))
    np.multiply((s / big_t) ** (q - 1.0), u, out=g)
    sh = max(s, SINGULAR_HESSIAN_FLOOR) if q < 2.0 else s
    th = float(_root_sum(sh, p, q))
    a = (sh / th) ** (q - 2.0) / th
    b = ((q - 2.0) * (p / th) ** q * (sh / th) ** (q - 2.0) - (sh / th) ** (2.0 * q - 2.0)) / th
    np.multiply.outer(u, u, out=H)
    H *= b
    H.flat[:: n + 1] += a
    return value


def _power(r: np.ndarray, p: float, g: np.ndarray | None, H: np.ndarray | None) -> float:
    a = np.abs(r)
    value = float(np.sum(a**p))
    if g is None:
        return value
    nz = a > 0.0
    g.fill(0.0)
    g[nz] = p * a[nz] ** (p - 1.0) * np.sign(r[nz])
    ah = np.maximum(a, SINGULAR_HESSIAN_FLOOR) if p < 2.0 else a
    _set_diag(H, p * (p - 1.0) * ah ** (p - 2.0))
    return value


def _smooth_abs2(r: np.ndarray, p: float, q: float, g: np.ndarray | None, H: np.ndarray | None) -> float:
    # Per entry phi(a) = (a^q + p^q)^(1/q) - p, a = |r_i|, T = (a^q + p^q)^(1/q):
    # phi' = (a/T)^(q-1), phi'' = (q-1) (p/T)^q (a/T)^(q-2) / T (ratios <= 1: no overflow).
    a = np.abs(r)
    value = float(np.sum(_radial_value(a, p, q)))
    if g is None:
        return value
    big_t = _root_sum(a, p, q)
    np.multiply((a / big_t) ** (q - 1.0), np.sign(r), out=g)
    ah = np.maximum(a, SINGULAR_HESSIAN_FLOOR) if q < 2.0 else a
    th = _root_sum(ah, p, q)
    _set_diag(H, (q - 1.0) * (p / th) ** q * (ah / th) ** (q - 2.0) / th)
    return value


def _rectify(r: np.ndarray, p: float, g: np.ndarray | None, H: np.ndarray | None) -> float:
    if p <= 0.0:
        if g is not None:
            np.greater(r, 0.0, out=g, casting="unsafe")
            H.fill(0.0)
        return float(np.sum(np.maximum(r, 0.0)))
    x = r / p
    e = np.exp(-np.abs(x))  # in (0, 1]: never overflows
    value = float(p * np.sum(np.maximum(x, 0.0) + np.log1p(e)))
    if g is not None:
        # sigmoid(x) = 1/(1+e) for x >= 0, e/(1+e) for x < 0; sigmoid(x) sigmoid(-x) = e/(1+e)^2.
        np.divide(np.where(x >= 0.0, 1.0, e), 1.0 + e, out=g)
        _set_diag(H, e / (1.0 + e) ** 2 / p)
    return value
