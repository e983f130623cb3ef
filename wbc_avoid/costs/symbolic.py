"""Residuals written once as CasADi expressions of kinematic features.

``r = g(phi, p[, u])``: phi stacks the :mod:`features <wbc_avoid.costs.features>`
Pinocchio computes at a knot, p the residual's parameters (goals, the obstacle
position predicted at that knot, ...). CasADi gives the exact ``dg/dphi`` and
``dg/du``; the chain rule with the features' analytical Jacobians gives
``Rx = (dg/dphi) Phi`` and ``Ru = dg/du``. Features that depend on the
control (``Feature.uses_u``, e.g. the knot's contact forces) add their part,
``Ru = dg/du + (dg/dphi) Phi_u``; such a residual uses u (``uses_u``).

Evaluation goes through CasADi's buffer interface (no Python-side conversion,
~0.3 us per call for small functions). With ``compile=True`` the function is
turned into C, compiled once with the system C compiler and cached on disk
(``$WBC_AVOID_CACHE`` or ``~/.cache/wbc_avoid/casadi``), so a second start
loads the shared library directly.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin

from . import CostConfigError
from .features import Feature, FeatureGroup
from .residuals import Residual, ResidualData

__all__ = ["SymbolicResidual", "SymbolicResidualData", "compile_function", "cache_dir", "clear_function_cache"]

_FUNCTIONS: dict = {}
"""CasADi functions by (cache_key, sizes, compile): knots with the same expression share one Function."""


def clear_function_cache() -> None:
    """Forget the shared CasADi functions (the next residual rebuilds its function)."""
    _FUNCTIONS.clear()


Expression = Callable[[Mapping[str, ca.SX], Mapping[str, ca.SX], "ca.SX | None"], ca.SX]


def cache_dir() -> Path:
    """Folder of compiled CasADi functions."""
    return Path(os.environ.get("WBC_AVOID_CACHE", Path.home() / ".cache" / "wbc_avoid" / "casadi"))


def compile_function(function: ca.Function, folder: Path | None = None) -> ca.Function:
    """C-compiled copy of a CasADi function, cached on disk by a hash of its definition."""
    folder = Path(folder or cache_dir())
    folder.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(function.serialize().encode()).hexdigest()[:20]
    name = function.name()
    library = folder / f"{name}_{key}.so"
    if not library.is_file():
        compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if compiler is None:
            raise CostConfigError("compile=True needs a C compiler (set CC or install gcc)")
        with tempfile.TemporaryDirectory() as tmp:
            source = f"{name}_{key}.c"
            generator = ca.CodeGenerator(source)
            generator.add(function)
            generator.generate(tmp + os.sep)
            built = Path(tmp) / library.name
            cmd = [compiler, "-O2", "-fPIC", "-shared", str(Path(tmp) / source), "-o", str(built)]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise CostConfigError(f"compiling {name} failed: {proc.stderr[-2000:]}")
            os.replace(built, library)  # atomic: concurrent workers never load a partial file
    return ca.external(name, str(library))


class SymbolicResidualData(ResidualData):
    """Residual buffers plus the features phi (nphi), their Jacobian Phi (nphi x ndx), dg/dphi, dg/du and the CasADi buffer.

    ``Phi_u`` (rows of the features using u, nu columns) is d phi / du of those rows.
    """

    __slots__ = ("phi", "Phi", "Phi_u", "p", "u", "_Jt", "_Jut", "_Jtu", "_buffer", "_eval", "J", "Ju")

    def __init__(self, residual: SymbolicResidual) -> None:
        super().__init__(residual.nr, residual.ndx, residual.nu)
        self.phi = np.zeros(residual.nphi)
        self.Phi = np.zeros((residual.nphi, residual.ndx))
        nur = residual._u_rows.size
        self.Phi_u = np.zeros((nur, residual.nu))
        self._Jtu = np.zeros((nur, residual.nr))  # rows of _Jt of the features using u
        self.p = residual.params.copy()
        expr_u = residual._expr_u
        self.u = np.zeros(residual.nu if expr_u else 0)
        # CasADi writes dense matrices column-major: a C-ordered (ncols, nrows) array, transposed.
        self._Jt = np.zeros((residual.nphi, residual.nr))
        self._Jut = np.zeros((residual.nu if expr_u else 0, residual.nr))
        self.J = self._Jt.T
        self.Ju = self._Jut.T
        self._buffer, self._eval = residual.function.buffer()
        self._buffer.set_arg(0, memoryview(self.phi))
        self._buffer.set_arg(1, memoryview(self.p))
        self._buffer.set_arg(2, memoryview(self.u))
        self._buffer.set_res(0, memoryview(self.r))
        self._buffer.set_res(1, memoryview(self._Jt.reshape(-1)))
        self._buffer.set_res(2, memoryview(self._Jut.reshape(-1)))


class SymbolicResidual(Residual):
    """A residual ``r = expression(phi, params, u)`` over kinematic features.

    Args:
        name: function name (also names the compiled library).
        features: the features phi is stacked from, in order.
        expression: builds r (CasADi SX column) from dicts of feature symbols
            (by feature name), parameter symbols (by parameter name) and the
            control symbol (None unless ``uses_u``).
        params: parameter name -> default value (arrays of fixed size).
        ndx, nu: tangent and control sizes of the knot.
        uses_u: the expression depends on the control (its ``u`` argument). The
            residual also uses u (``self.uses_u``) when a feature does.
        compile: C-compile the function (cached on disk).
        group: a :class:`~wbc_avoid.costs.features.FeatureGroup` holding every
            feature of this residual, shared with the other residuals of the
            knot: features are then evaluated once per knot and point.
        cache_key: hashable identity of ``expression`` (with everything it
            closes over). Residuals with equal keys and sizes share one CasADi
            Function, built once per process (None: always build).
    """

    def __init__(
        self,
        name: str,
        features: Sequence[Feature],
        expression: Expression,
        params: Mapping[str, float | Sequence[float] | np.ndarray] | None,
        ndx: int,
        nu: int,
        *,
        uses_u: bool = False,
        compile: bool = False,
        group: FeatureGroup | None = None,
        cache_key=None,
    ) -> None:
        self.name = name
        self.features = tuple(features)
        if len({f.name for f in self.features}) != len(self.features):
            raise CostConfigError(f"{name}: feature names must be unique")
        self._expr_u = bool(uses_u)  # g takes u
        self.uses_u = self._expr_u or any(f.uses_u for f in self.features)
        self.uses_x = bool(self.features)
        params = dict(params or {})
        self._param_slices: dict[str, slice] = {}
        values, offset = [], 0
        for key, value in params.items():
            arr = np.atleast_1d(np.asarray(value, dtype=float)).ravel()
            self._param_slices[key] = slice(offset, offset + arr.size)
            values.append(arr)
            offset += arr.size
        self.params = np.concatenate(values) if values else np.zeros(0)
        self.nphi = sum(f.size for f in self.features)
        self._feature_slices = []
        offset = 0
        for f in self.features:
            self._feature_slices.append(slice(offset, offset + f.size))
            offset += f.size
        # Features using u: their rows of phi, and where their Phi_u goes in the data's compact Phi_u.
        self._u_features = [(f, s) for f, s in zip(self.features, self._feature_slices, strict=True) if f.uses_u]
        self._u_rows = (
            np.concatenate([np.arange(s.start, s.stop) for _, s in self._u_features]) if self._u_features else np.zeros(0, dtype=int)
        )
        self._u_all_rows = self._u_rows.size == self.nphi  # Ru = J Phi_u without a row gather
        self._u_slices = []
        offset = 0
        for f, _ in self._u_features:
            self._u_slices.append(slice(offset, offset + f.size))
            offset += f.size

        self.group = group
        if group is not None:
            missing = [f.name for f in self.features if f not in group]
            if missing:
                raise CostConfigError(f"{name}: features {missing} are not in the given FeatureGroup")
            rows = [np.arange(group.rows(f).start, group.rows(f).stop) for f in self.features]
            self._group_rows = np.concatenate(rows) if rows else np.zeros(0, dtype=int)
            self._group_feature = [group.index[id(f)] for f in self.features]
            self._group_u_rows = self._group_rows[self._u_rows]

        key = None
        if cache_key is not None:
            sizes = tuple((f.name, f.size) for f in self.features)
            params_key = tuple((k, s.stop - s.start) for k, s in self._param_slices.items())
            key = (cache_key, name, sizes, params_key, int(ndx), int(nu), self._expr_u, bool(compile))
        cached = _FUNCTIONS.get(key) if key is not None else None
        if cached is None:
            phi = ca.SX.sym("phi", self.nphi)
            p = ca.SX.sym("p", self.params.size)
            u = ca.SX.sym("u", nu if self._expr_u else 0)
            phi_blocks = {f.name: phi[s] for f, s in zip(self.features, self._feature_slices, strict=True)}
            p_blocks = {k: p[s] for k, s in self._param_slices.items()}
            r = ca.vec(ca.SX(expression(phi_blocks, p_blocks, u if self._expr_u else None)))
            nr = r.numel()
            jac_phi = ca.densify(ca.jacobian(r, phi))
            jac_u = ca.densify(ca.jacobian(r, u)) if self._expr_u else ca.SX(nr, 0)
            function = ca.Function(name, [phi, p, u], [r, jac_phi, jac_u])
            function = compile_function(function) if compile else function
            cached = (function, nr)
            if key is not None:
                _FUNCTIONS[key] = cached
        self.function, nr = cached
        super().__init__(nr, ndx, nu)
        self.compiled = bool(compile)

    def create_data(self) -> SymbolicResidualData:
        return SymbolicResidualData(self)

    def set_param(self, key: str, value) -> None:
        """Change a parameter (e.g. the obstacle position predicted at this knot)."""
        if key not in self._param_slices:
            raise CostConfigError(f"{self.name}: unknown parameter {key!r}; known: {sorted(self._param_slices)}")
        s = self._param_slices[key]
        arr = np.atleast_1d(np.asarray(value, dtype=float)).ravel()
        if arr.size != s.stop - s.start:
            raise CostConfigError(f"{self.name}: parameter {key!r} has size {s.stop - s.start}, got {arr.size}")
        self.params[s] = arr

    def get_param(self, key: str) -> np.ndarray:
        return self.params[self._param_slices[key]].copy()

    def calc(self, rdata: SymbolicResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        if self.group is not None:
            np.take(self.group.values(pin_data, x, u).phi, self._group_rows, out=rdata.phi)
        else:
            for f, s in zip(self.features, self._feature_slices, strict=True):
                f.value(pin_data, x, rdata.phi[s])
        rdata.p[:] = self.params
        if self._expr_u:
            rdata.u[:] = u
        rdata._eval()

    def _jacobians(self, rdata: SymbolicResidualData, x: np.ndarray, pin_data: pin.Data | None, u: np.ndarray | None = None):
        """Fill ``rdata.Phi`` (and, given u, ``rdata.Phi_u`` of the features using u); returns the group data (None without a group)."""
        with_u = u is not None and self._u_features
        if self.group is not None:
            gd = self.group.jacobians(pin_data, x, u)
            np.take(gd.Phi, self._group_rows, axis=0, out=rdata.Phi)
            if with_u:
                np.take(gd.Phi_u, self._group_u_rows, axis=0, out=rdata.Phi_u)
            return gd
        for f, s in zip(self.features, self._feature_slices, strict=True):
            f.jacobian(pin_data, x, rdata.Phi[s])
        if with_u:
            for (f, _), s in zip(self._u_features, self._u_slices, strict=True):
                f.jacobian_u(pin_data, x, rdata.Phi_u[s])
        return None

    def calc_diff(self, rdata: SymbolicResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        self._jacobians(rdata, x, pin_data, u)
        if self.features:
            np.dot(rdata.J, rdata.Phi, out=rdata.Rx)
        if u is not None and self._u_features:
            # Ru = dg/du + (dg/dphi)[:, u rows] Phi_u
            if self._u_all_rows:
                np.matmul(rdata._Jt.T, rdata.Phi_u, out=rdata.Ru)
            else:
                np.take(rdata._Jt, self._u_rows, axis=0, out=rdata._Jtu)
                np.matmul(rdata._Jtu.T, rdata.Phi_u, out=rdata.Ru)
            if self._expr_u:
                rdata.Ru += rdata.Ju
        elif self._expr_u:
            rdata.Ru[:] = rdata.Ju
