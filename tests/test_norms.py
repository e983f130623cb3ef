"""MJPC norms: values against the table, gradient and Hessian against central differences, safety."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from wbc_avoid import WbcAvoidError
from wbc_avoid.costs import SINGULAR_HESSIAN_FLOOR, CostConfigError, Norm, NormKind

K = NormKind

# (norm, smooth at r = 0)
NORMS = [
    (Norm(K.QUADRATIC), True),
    (Norm(K.L22, 0.02, 4.0), True),
    (Norm(K.L22, 0.5, 2.0), True),
    (Norm(K.L22, 0.3, 3.0), True),
    (Norm(K.L22, 0.2, 1.5), False),
    (Norm(K.L2, 0.01), True),
    (Norm(K.L2, 1.0), True),
    (Norm(K.COSH, 0.3), True),
    (Norm(K.COSH, 2.0), True),
    (Norm(K.POWER_LOSS, 1.5), False),
    (Norm(K.POWER_LOSS, 2.0), True),
    (Norm(K.POWER_LOSS, 3.0), True),
    (Norm(K.POWER_LOSS, 0.7), False),
    (Norm(K.SMOOTH_ABS, 0.1), True),
    (Norm(K.SMOOTH_ABS, 1.0), True),
    (Norm(K.SMOOTH_ABS2, 0.2, 4.0), True),
    (Norm(K.SMOOTH_ABS2, 0.5, 3.0), True),
    (Norm(K.SMOOTH_ABS2, 0.2, 1.5), False),
    (Norm(K.RECTIFY, 0.5), True),
    (Norm(K.RECTIFY, 0.01), True),
    (Norm(K.RECTIFY, 0.0), False),
]
TOL = 1e-6


def reference_value(norm: Norm, r: np.ndarray) -> float:
    """The module table, written naively (moderate r only)."""
    k, p, q = norm.kind, norm.p, norm.q
    if k == K.NULL:
        return r[0]
    if k == K.QUADRATIC:
        return 0.5 * r @ r
    if k == K.L22:
        return (np.linalg.norm(r) ** q + p**q) ** (1 / q) - p
    if k == K.L2:
        return np.sqrt(r @ r + p * p) - p
    if k == K.COSH:
        return np.sum(p * p * (np.cosh(r / p) - 1))
    if k == K.POWER_LOSS:
        return np.sum(np.abs(r) ** p)
    if k == K.SMOOTH_ABS:
        return np.sum(np.sqrt(r * r + p * p) - p)
    if k == K.SMOOTH_ABS2:
        return np.sum((np.abs(r) ** q + p**q) ** (1 / q) - p)
    if k == K.RECTIFY:
        return np.sum(np.maximum(r, 0)) if p <= 0 else np.sum(p * np.log(1 + np.exp(r / p)))
    raise AssertionError(k)


def fd_derivatives(norm: Norm, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Central differences: gradient of the value, Hessian from the analytic gradient.

    Also returns their round-off levels, 10 eps |f| / h and 10 eps |g| / h: a
    Hessian far below |g| / |r| (a saturated norm at large |r|) cannot be
    resolved better than that by differences in double precision.
    """
    n = r.size
    g, H = np.zeros(n), np.zeros((n, n))
    # step 1e-6 x the length over which the norm's curvature changes: |r| (at least a tenth of the
    # largest entry) or p for the norms that are quadratic within |r| < p.
    length = norm.p if norm.kind in (K.L2, K.COSH, K.SMOOTH_ABS, K.RECTIFY) or norm.q == 2.0 else 0.0
    steps = 1e-6 * np.maximum(np.abs(r), max(0.1 * np.max(np.abs(r)), length, 1e-300))
    for i, h in enumerate(steps):
        e = np.zeros(n)
        e[i] = h
        g[i] = (norm.value(r + e) - norm.value(r - e)) / (2 * h)
        H[:, i] = (norm.evaluate(r + e)[1] - norm.evaluate(r - e)[1]) / (2 * h)
    eps = np.finfo(float).eps
    noise_g = 10 * eps * abs(norm.value(r)) / steps.min()
    noise_h = 10 * eps * np.linalg.norm(norm.evaluate(r)[1]) / steps.min()
    return g, 0.5 * (H + H.T), noise_g, noise_h


def fd_error(a: np.ndarray, b: np.ndarray, noise: float) -> float:
    """‖a − b‖ / max(‖b‖, noise / TOL): the relative error, unless b is below what differences resolve."""
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), noise / TOL, 1e-300))


# sizes up to _SCALAR_MAX (8) take the per-entry Python kernels, larger ones the numpy vector kernels
FD_SIZES = (1, 3, 7, 9, 16, 63)


def samples(rng: np.random.Generator, smooth: bool, norm: Norm) -> list[np.ndarray]:
    out = []
    for n in FD_SIZES:
        out.append(rng.normal(scale=0.5, size=n))
        out.append(rng.normal(scale=50.0 if norm.kind != K.COSH else 50.0 * norm.p, size=n))  # large |r|
        near = rng.normal(scale=1e-3, size=n)
        if smooth:
            out.append(near)
            out.append(rng.normal(scale=1e-5, size=n))
        else:  # stay clear of the kink / singular Hessian at 0
            out.append(np.sign(near) * (np.abs(near) + 0.05))
    return out


@pytest.mark.parametrize(("norm", "smooth"), NORMS, ids=[repr(n) for n, _ in NORMS])
def test_derivatives_match_finite_differences(norm: Norm, smooth: bool) -> None:
    rng = np.random.default_rng(1234)
    worst_g = worst_h = 0.0
    for r in samples(rng, smooth, norm):
        value, g, H = norm.evaluate(r)
        g_fd, H_fd, noise_g, noise_h = fd_derivatives(norm, r)
        worst_g = max(worst_g, fd_error(g, g_fd, noise_g))
        worst_h = max(worst_h, fd_error(H, H_fd, noise_h))
        assert np.isfinite(value) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))
        assert np.allclose(H, H.T)
        if norm.p <= 0 or np.max(np.abs(r)) / norm.p < 300:  # the naive formulas overflow beyond
            assert value == pytest.approx(reference_value(norm, r), rel=1e-9, abs=1e-12)
        assert norm.evaluate_into(r, np.empty_like(g), np.empty_like(H)) == value
    assert worst_g <= TOL, f"gradient rel. error {worst_g:.2e}"
    assert worst_h <= TOL, f"Hessian rel. error {worst_h:.2e}"


def test_null_norm() -> None:
    norm = Norm(K.NULL)
    value, g, H = norm.evaluate(np.array([-0.7]))
    assert value == -0.7 and g.tolist() == [1.0] and H.tolist() == [[0.0]]
    with pytest.raises(CostConfigError):
        norm.check_dim(3)
    with pytest.raises(CostConfigError):
        norm.value(np.zeros(2))


@pytest.mark.parametrize(("norm", "smooth"), NORMS, ids=[repr(n) for n, _ in NORMS])
def test_defined_at_zero(norm: Norm, smooth: bool) -> None:
    """Finite value, gradient and Hessian at r = 0 for every norm; symmetric limit where smooth."""
    r = np.zeros(3)
    value, g, H = norm.evaluate(r)
    assert np.isfinite(value) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))
    assert np.allclose(g, 0.0) or norm.kind == K.RECTIFY
    if smooth:  # the Hessian at 0 is the limit of the Hessian nearby
        H_near = norm.evaluate(np.full(3, 1e-12))[2]
        assert np.allclose(H, H_near, rtol=1e-6, atol=1e-9)


def test_singular_hessians_are_floored() -> None:
    p = 1.5
    H0 = Norm(K.POWER_LOSS, p).evaluate(np.zeros(2))[2]
    assert np.allclose(np.diag(H0), p * (p - 1) * SINGULAR_HESSIAN_FLOOR ** (p - 2))
    # exact above the floor
    a = 10 * SINGULAR_HESSIAN_FLOOR
    assert Norm(K.POWER_LOSS, p).evaluate(np.array([a]))[2][0, 0] == pytest.approx(p * (p - 1) * a ** (p - 2))
    assert np.all(np.isfinite(Norm(K.SMOOTH_ABS2, 0.2, 1.2).evaluate(np.zeros(3))[2]))
    assert np.all(np.isfinite(Norm(K.L22, 0.2, 1.2).evaluate(np.zeros(3))[2]))


def test_known_values() -> None:
    r = np.array([3.0, -4.0])
    assert Norm(K.L2, 1.0).value(r) == pytest.approx(np.sqrt(26.0) - 1.0)
    assert Norm(K.L22, 1.0, 2.0).value(r) == pytest.approx(np.sqrt(26.0) - 1.0)
    assert Norm(K.SMOOTH_ABS, 1.0).value(r) == pytest.approx(np.sqrt(10.0) + np.sqrt(17.0) - 2.0)
    assert Norm(K.POWER_LOSS, 2.0).value(r) == pytest.approx(25.0)
    assert Norm(K.RECTIFY, 0.0).value(r) == 3.0
    assert Norm(K.RECTIFY, 1.0).value(np.zeros(4)) == pytest.approx(4 * np.log(2.0))
    # gradients with a known sign: a wrong sign anywhere would fail
    assert np.allclose(Norm(K.L2, 1.0).evaluate(r)[1], r / np.sqrt(26.0))
    assert np.allclose(Norm(K.COSH, 1.0).evaluate(r)[1], np.sinh(r))
    assert np.allclose(Norm(K.RECTIFY, 1.0).evaluate(r)[1], 1 / (1 + np.exp(-r)))


def test_no_overflow() -> None:
    big = np.array([1000.0, -1000.0, 0.0, 710.0, -800.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            for p in (1.0, 0.01, 1e-3):
                value, g, H = Norm(K.RECTIFY, p).evaluate(big * p)  # r/p = ±1000, ±710, ...
                assert value == pytest.approx(p * (1000.0 + np.log(2.0) + 710.0), rel=1e-12)
                assert np.allclose(g, [1.0, 0.0, 0.5, 1.0, 0.0])
                assert np.allclose(np.diag(H), [0.0, 0.0, 0.25 / p, 0.0, 0.0])
            value, g, H = Norm(K.COSH, 0.3).evaluate(np.array([50.0, -100.0, 300.0]))  # r/p up to 1000
            assert np.isfinite(value) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))
            assert g[1] < 0 < g[0]
            value, g, H = Norm(K.COSH, 0.3).evaluate(np.array([60.0]))  # r/p = 200: exact
            assert value == pytest.approx(0.09 * (np.cosh(200.0) - 1.0), rel=1e-12)
            for norm in (Norm(K.L2, 0.01), Norm(K.SMOOTH_ABS, 0.1), Norm(K.L22, 0.02, 4.0), Norm(K.SMOOTH_ABS2, 0.2, 4.0)):
                value, g, H = norm.evaluate(np.array([1e4, -3e3]))
                assert np.isfinite(value) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))


@pytest.mark.parametrize(
    ("kind", "p", "q"),
    [
        (K.L2, 0.0, None),
        (K.L2, -1.0, None),
        (K.L2, None, None),
        (K.L2, float("nan"), None),
        (K.L2, 0.1, 2.0),  # extra parameter
        (K.L22, 0.02, None),
        (K.L22, 0.02, 0.0),
        (K.L22, -0.02, 4.0),
        (K.COSH, 0.0, None),
        (K.POWER_LOSS, 0.0, None),
        (K.SMOOTH_ABS, 0.0, None),
        (K.SMOOTH_ABS2, 0.2, -1.0),
        (K.RECTIFY, float("inf"), None),
        (K.RECTIFY, "a", None),
        (K.QUADRATIC, 1.0, None),
        (4, None, None),
        (9, None, None),
        (-2, None, None),
        ("l2", 0.1, None),
    ],
)
def test_invalid_parameters_raise(kind, p, q) -> None:
    with pytest.raises(CostConfigError) as info:
        Norm(kind, p, q)
    assert isinstance(info.value, WbcAvoidError) and isinstance(info.value, ValueError)
    assert str(info.value)


def test_from_mjpc() -> None:
    norm = Norm.from_mjpc(1, [0.02, 4.0])
    assert norm.kind == K.L22 and (norm.p, norm.q) == (0.02, 4.0)
    assert Norm.from_mjpc(6, [0.1, 7.0]).p == 0.1  # trailing parameters ignored
    assert Norm.from_mjpc(0).kind == K.QUADRATIC
    with pytest.raises(CostConfigError):
        Norm.from_mjpc(7, [0.2])
    with pytest.raises(CostConfigError):
        Norm.from_mjpc(4, [])


@pytest.mark.parametrize("kind", [K.L22, K.SMOOTH_ABS2])
def test_radial_norms_do_not_overflow(kind) -> None:
    """(|r|^q + p^q)^(1/q) - p at |r| = 1e6, q = 4: value ~ |r|, unit gradient, no OverflowError."""
    norm = Norm(kind, 0.02, 4.0)
    r = np.array([1e6, -3e5])
    value, g, H = norm.evaluate(r)
    expected = np.linalg.norm(r) - 0.02 if kind == K.L22 else np.abs(r).sum() - 2 * 0.02
    assert value == pytest.approx(expected, rel=1e-9)
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(H))
    assert np.linalg.norm(g) == pytest.approx(1.0 if kind == K.L22 else np.sqrt(2.0), rel=1e-6)


@pytest.mark.parametrize(("norm", "smooth"), NORMS, ids=[repr(n) for n, _ in NORMS])
def test_scalar_and_vector_paths_agree(norm: Norm, smooth: bool, monkeypatch) -> None:
    """Short residuals are evaluated with Python floats, long ones with numpy: the same numbers."""
    from wbc_avoid.costs import norms

    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 8, 13):
        for scale in (1e-4, 0.3, 40.0):
            r = rng.normal(scale=scale, size=n)
            if not smooth:
                r = np.sign(r) * (np.abs(r) + 0.05)
            r[0] = 0.0 if smooth else r[0]
            out = []
            for limit in (10**6, 0):  # everything scalar, everything vector
                monkeypatch.setattr(norms, "_SCALAR_MAX", limit)
                g, hd, u = np.zeros(n), np.zeros(n), np.zeros(n)
                beta = norm.derivatives_into(r, g, hd, u)
                out.append((norm.value(r), g, hd, beta * np.outer(u, u), *norm.evaluate(r)))
            for a, b in zip(*out, strict=True):
                assert np.allclose(a, b, rtol=1e-13, atol=1e-300), (n, scale)


@pytest.mark.parametrize(("norm", "smooth"), NORMS, ids=[repr(n) for n, _ in NORMS])
def test_structured_hessian(norm: Norm, smooth: bool) -> None:
    """derivatives_into: g and H = diag(hd) + beta u uᵀ against central differences (not against
    evaluate, which assembles its H from the same kernel), nonzero beta only for the rank-one norms."""
    rng = np.random.default_rng(8)
    for n in (1, 3, 9, 21):
        r = rng.normal(size=n)
        if not smooth:  # clear of the kink / singular Hessian at 0
            r = np.sign(r) * (np.abs(r) + 0.05)
        g, hd, u = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n)
        beta = norm.derivatives_into(r, g, hd, u)
        g_fd, H_fd, noise_g, noise_h = fd_derivatives(norm, r)
        assert fd_error(g, g_fd, noise_g) <= TOL, n
        assert fd_error(np.diag(hd) + beta * np.outer(u, u), H_fd, noise_h) <= TOL, n
        assert (beta != 0.0) <= norm.rank_one
    assert Norm(K.L2, 0.1).rank_one and Norm(K.L22, 0.1, 4.0).rank_one and not Norm(K.COSH, 0.1).rank_one


def test_gradient_at_zero_for_concave_radial_norms() -> None:
    """q < 1: the gradient at r = 0 is the subgradient 0 (not nan); the floored Hessian stays finite."""
    for norm in (Norm(K.SMOOTH_ABS2, 0.2, 0.5), Norm(K.L22, 0.2, 0.5)):
        for n in (2, 12):
            r = np.zeros(n)
            r[1] = 0.3
            value, g, H = norm.evaluate(r)
            assert np.isfinite(value) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))
            if norm.kind == K.SMOOTH_ABS2:
                assert g[0] == 0.0 and g[1] > 0.0
            value, g, H = norm.evaluate(np.zeros(n))
            assert value == 0.0 and not g.any() and np.all(np.isfinite(H))


# ---------------------------------------------------------------- row kernels
ROW_CASES = [(norm, n) for norm, _ in NORMS for n in (1, 3, 12)] + [(Norm(K.NULL), 1)]


@pytest.mark.parametrize(("norm", "n"), ROW_CASES, ids=[f"{norm!r}-{n}" for norm, n in ROW_CASES])
def test_row_kernels_match_the_vector_kernels(norm, n, monkeypatch):
    """values_rows / derivatives_rows on a stack of residuals equal the per-vector value and
    derivatives_into row by row, including zero rows, tiny and large entries. The per-vector
    reference takes the Python-float kernels at every size: the row kernels share the numpy
    entry kernels with the per-vector path beyond 8 entries, which would compare a kernel with itself."""
    from wbc_avoid.costs import norms
    from wbc_avoid.costs.norms import derivatives_rows, values_rows

    rng = np.random.default_rng(7 + n)
    R = rng.normal(scale=0.5, size=(9, n))  # noqa: N806
    R[0] = 0.0
    R[1] *= 1e-9
    R[2] *= 300.0
    if n > 1:
        R[3, 0] = 0.0
    m = R.shape[0]
    v, G, Hd, U, beta = np.zeros(m), np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n)), np.full(m, np.nan)  # noqa: N806
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow or invalid-value warnings
        values_rows(norm, R, v)
        derivatives_rows(norm, R, G, Hd, U, beta)
    monkeypatch.setattr(norms, "_SCALAR_MAX", 10**6)
    for i in range(m):
        g, hd, u = np.zeros(n), np.zeros(n), np.zeros(n)
        b = norm.derivatives_into(R[i].copy(), g, hd, u)
        scale = 1.0 + abs(norm.value(R[i]))
        assert abs(v[i] - norm.value(R[i])) <= 1e-12 * scale, (i, v[i], norm.value(R[i]))
        np.testing.assert_allclose(G[i], g, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Hd[i], hd, rtol=1e-11, atol=1e-14)
        assert beta[i] == pytest.approx(b, rel=1e-11, abs=1e-14)
        if b != 0.0:
            np.testing.assert_allclose(U[i], u, rtol=1e-12, atol=1e-14)


def test_row_kernels_write_into_strided_views():
    """The kernels take non-contiguous views (the horizon batch passes column blocks of stacked arrays)."""
    from wbc_avoid.costs.norms import derivatives_rows, values_rows

    norm = Norm(K.SMOOTH_ABS2, 0.2, 4.0)
    rng = np.random.default_rng(3)
    big = rng.normal(size=(5, 10))
    R = big[:, 2:6]  # noqa: N806
    out = np.zeros((5, 3))[:, 1]
    values_rows(norm, R, out)
    np.testing.assert_allclose(out, [norm.value(r) for r in R], rtol=1e-13)
    G, Hd = np.zeros((5, 9))[:, 1:5], np.zeros((5, 9))[:, 5:9]  # noqa: N806
    derivatives_rows(norm, R, G, Hd, np.zeros((5, 4)), np.zeros(5))
    for i in range(5):
        g, hd = np.zeros(4), np.zeros(4)
        norm.derivatives_into(R[i].copy(), g, hd, np.zeros(4))
        np.testing.assert_allclose(G[i], g, rtol=1e-13)
        np.testing.assert_allclose(Hd[i], hd, rtol=1e-13)
