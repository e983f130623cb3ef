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
turned into C, compiled once with the system C compiler (``-O1``) and cached on disk
(``$WBC_AVOID_CACHE`` or ``~/.cache/wbc_avoid/casadi``), so a second start
loads the shared library directly.

Fused evaluation (the default, :data:`FUSE_GROUPS`). The residuals of a knot that share a
:class:`~wbc_avoid.costs.features.FeatureGroup` (the standing terms, the avoidance terms) are
evaluated by one CasADi function of the group's stacked features: one call gives every member's
r and the nonzeros of the stacked ``dg/dphi`` (sparse output, scattered into a dense buffer), and
one product ``(dg/dphi) Phi`` gives every member's ``Rx`` (only the rows the gated skin features
wrote, only the configuration columns when no feature uses v). The first member evaluated at a
point does the work, the others copy their rows. The fused results live with the group's buffers
on the Pinocchio data and follow their validity (x, u, and :meth:`FeatureGroup.invalidate
<wbc_avoid.costs.features.FeatureGroup.invalidate>`, which :meth:`SymbolicResidual.set_param`
calls). Members must have a ``cache_key`` (the fused function is shared by every knot) and not
use u; the others keep the per-residual path. A member's data then fills ``phi``, ``Phi``, ``p``,
``J`` and ``Ju`` (the per-residual quantities) only when they are read: the hot path never forms
them. Same numbers as the per-residual path up to the rounding of the product
(``benchmarks/cost_library.py`` times both).
"""

from __future__ import annotations

import functools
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

__all__ = ["FUSE_GROUPS", "SymbolicResidual", "SymbolicResidualData", "compile_function", "cache_dir", "clear_function_cache"]

FUSE_GROUPS = True
"""Default of ``SymbolicResidual(fuse=None)``: evaluate the members of a FeatureGroup with one fused
function (module docstring). Measured faster than the per-residual path on the 66-knot library
(``benchmarks/cost_library.py``)."""

_FUNCTIONS: dict = {}
"""CasADi functions by (cache_key, sizes, compile): knots with the same expression share one Function."""


def clear_function_cache() -> None:
    """Forget the shared CasADi functions (the next residual rebuilds its function)."""
    _FUNCTIONS.clear()


Expression = Callable[[Mapping[str, ca.SX], Mapping[str, ca.SX], "ca.SX | None"], ca.SX]


def cache_dir() -> Path:
    """Folder of compiled CasADi functions."""
    return Path(os.environ.get("WBC_AVOID_CACHE", Path.home() / ".cache" / "wbc_avoid" / "casadi"))


COMPILE_FLAGS = ("-O1", "-fPIC", "-shared")
"""The C compiler's flags for :func:`compile_function` (part of its cache key). -O1: as fast as -O2
on the compiled knot (0.043 against 0.045 ms per evaluation) and compiled in 109 s instead of 190 s
(-O0: 29 s, but 4x slower to run)."""


@functools.lru_cache(maxsize=8)
def _compiler_identity(compiler: str | None) -> str:
    """The compiler's path and its ``--version`` output (a compiler upgraded in place builds anew)."""
    if compiler is None:
        return "none"
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return f"{compiler}\n{out}"


def compile_function(function: ca.Function, folder: Path | None = None) -> ca.Function:
    """C-compiled copy of a CasADi function, cached on disk by a hash of its definition, the CasADi
    version, the compiler and :data:`COMPILE_FLAGS`."""
    folder = Path(folder or cache_dir())
    folder.mkdir(parents=True, exist_ok=True)
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    # the library depends on the definition, the code generator and the build
    recipe = "\n".join([function.serialize(), ca.__version__, _compiler_identity(compiler), *COMPILE_FLAGS])
    key = hashlib.sha256(recipe.encode()).hexdigest()[:20]
    name = function.name()
    library = folder / f"{name}_{key}.so"
    if not library.is_file():
        if compiler is None:
            raise CostConfigError("compile=True needs a C compiler (set CC or install gcc)")
        with tempfile.TemporaryDirectory() as tmp:
            source = f"{name}_{key}.c"
            generator = ca.CodeGenerator(source)
            generator.add(function)
            generator.generate(tmp + os.sep)
            built = Path(tmp) / library.name
            cmd = [compiler, *COMPILE_FLAGS, str(Path(tmp) / source), "-o", str(built)]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise CostConfigError(f"compiling {name} failed: {proc.stderr[-2000:]}")
            os.replace(built, library)  # atomic: concurrent workers never load a partial file
    return ca.external(name, str(library))


class SymbolicResidualData(ResidualData):
    """Residual buffers plus the features phi (nphi), their Jacobian Phi (nphi x ndx), dg/dphi, dg/du and the CasADi buffer.

    ``Phi_u`` (rows of the features using u, nu columns) is d phi / du of those rows.
    After a fused evaluation (module docstring) ``phi``, ``Phi``, ``p``, ``J`` and ``Ju`` are
    filled from the group's buffers when first read.
    """

    __slots__ = (
        "_phi", "_Phi", "Phi_u", "_p", "u", "_Jt", "_Jut", "_Jtu", "_buffer", "_eval", "_J", "_Ju", "_residual", "_pending",
    )  # fmt: skip

    def __init__(self, residual: SymbolicResidual) -> None:
        super().__init__(residual.nr, residual.ndx, residual.nu)
        self._residual = residual
        self._pending = None  # group data of a fused evaluation whose per-residual quantities are not filled yet
        self._phi = np.zeros(residual.nphi)
        self._Phi = np.zeros((residual.nphi, residual.ndx))
        nur = residual._u_rows.size
        self.Phi_u = np.zeros((nur, residual.nu))
        self._Jtu = np.zeros((nur, residual.nr))  # rows of _Jt of the features using u
        self._p = residual.params.copy()
        expr_u = residual._expr_u
        self.u = np.zeros(residual.nu if expr_u else 0)
        # CasADi writes dense matrices column-major: a C-ordered (ncols, nrows) array, transposed.
        self._Jt = np.zeros((residual.nphi, residual.nr))
        self._Jut = np.zeros((residual.nu if expr_u else 0, residual.nr))
        self._J = self._Jt.T
        self._Ju = self._Jut.T
        self._buffer, self._eval = residual.function.buffer()
        self._buffer.set_arg(0, memoryview(self._phi))
        self._buffer.set_arg(1, memoryview(self._p))
        self._buffer.set_arg(2, memoryview(self.u))
        self._buffer.set_res(0, memoryview(self.r))
        self._buffer.set_res(1, memoryview(self._Jt.reshape(-1)))
        self._buffer.set_res(2, memoryview(self._Jut.reshape(-1)))

    def _sync(self) -> None:
        """Fill the per-residual quantities from the group buffers of the last fused evaluation."""
        gd, self._pending = self._pending, None
        res = self._residual
        np.take(gd.phi, res._group_rows, out=self._phi)
        self._p[:] = res.params
        self._eval()
        if gd.has_jacobian:
            np.take(gd.Phi, res._group_rows, axis=0, out=self._Phi)

    @property
    def phi(self) -> np.ndarray:
        if self._pending is not None:
            self._sync()
        return self._phi

    @property
    def Phi(self) -> np.ndarray:  # noqa: N802
        if self._pending is not None:
            self._sync()
        return self._Phi

    @property
    def p(self) -> np.ndarray:
        if self._pending is not None:
            self._sync()
        return self._p

    @property
    def J(self) -> np.ndarray:  # noqa: N802
        if self._pending is not None:
            self._sync()
        return self._J

    @property
    def Ju(self) -> np.ndarray:  # noqa: N802
        if self._pending is not None:
            self._sync()
        return self._Ju


class _FusedGroup:
    """One CasADi function for the fusable members of a FeatureGroup (module docstring)."""

    def __init__(self, group: FeatureGroup) -> None:
        self.group = group
        self.n_registered = len(group.members)
        members = [m for m in group.members if m._fusable]
        self.members = members
        self.nv = group.nv
        self.ndx = members[0].ndx
        # parameters: one vector, the members' params become views of it
        sizes = [m.params.size for m in members]
        self.p = np.concatenate([m.params for m in members]) if members else np.zeros(0)
        offset = 0
        for m, n in zip(members, sizes, strict=True):
            m.params = self.p[offset : offset + n]
            offset += n
        rows, offset = [], 0
        for m in members:
            m._fused_rows = slice(offset, offset + m.nr)
            rows.append(m._fused_rows)
            offset += m.nr
        self.nr = offset
        layout = tuple((f.name, f.size) for f in group.features)
        compiled = all(m.compiled for m in members)
        key = ("fused", layout, tuple((m._key, tuple(group.rows(f).start for f in m.features)) for m in members), compiled)
        cached = _FUNCTIONS.get(key)
        if cached is None:
            phi = ca.SX.sym("phi", group.nphi)
            p = ca.SX.sym("p", self.p.size)
            outs, offset = [], 0
            for m, n in zip(members, sizes, strict=True):
                phi_blocks = {f.name: phi[group.rows(f)] for f in m.features}
                p_blocks = {k: p[offset + s.start : offset + s.stop] for k, s in m._param_slices.items()}
                r = ca.vec(ca.SX(m._expression(phi_blocks, p_blocks, None)))
                if r.numel() != m.nr:
                    raise CostConfigError(f"{m.name}: fused expression has {r.numel()} rows, expected {m.nr}")
                outs.append(r)
                offset += n
            r = ca.vertcat(*outs)
            jac = ca.jacobian(r, phi)  # sparse: only its nonzeros are written
            digest = hashlib.sha256(repr(key).encode()).hexdigest()[:12]
            function = ca.Function(f"fused_{digest}", [phi, p], [r, jac])
            function = compile_function(function) if compiled else function
            sp = function.sparsity_out(1)
            jr, jc = sp.get_triplet()
            # the dense dg/dphi is stored transposed (nphi x nr, C order): flat index col * nr + row
            cached = (function, np.asarray(jc, dtype=np.intp) * self.nr + np.asarray(jr, dtype=np.intp), sp.nnz())
            _FUNCTIONS[key] = cached
        self.function, self.nz_index, self.nnz = cached
        self.gated = [getattr(f, "active_rows", None) is not None for f in group.features]
        self.any_gated = any(self.gated)
        self.ranges = [np.arange(s.start, s.stop) for s in group._slices]

    def values(self, pin_data, x, u):
        """Group data with the fused r (and dg/dphi nonzeros) at (x, u)."""
        gd = self.group.values(pin_data, x, u)
        if not gd.fused_r:
            fd = gd.fused
            if fd is None or fd.owner is not self:
                fd = gd.fused = _FusedData(self, gd)
            fd.eval()
            gd.fused_r = True
        return gd

    def derivatives(self, pin_data, x, u):
        """Group data with the fused Rx (every member's rows) at (x, u)."""
        gd = self.values(pin_data, x, u)
        if not gd.fused_rx:
            fd = gd.fused
            fd.Jt_flat[self.nz_index] = fd.nz
            gj = self.group.jacobians(pin_data, x, u)
            nv = self.nv
            if self.any_gated:
                idx = np.concatenate(
                    [r if a is None else r[0] + a for r, a in zip(self.ranges, gj.active, strict=True)]
                )  # fmt: skip
                if self.group.uses_v:
                    np.matmul(fd.Jt[idx].T, gj.Phi[idx], out=fd.Rx)
                else:
                    np.matmul(fd.Jt[idx].T, gj.Phi[idx, :nv], out=fd.Rx[:, :nv])
            elif self.group.uses_v:
                np.matmul(fd.Jt.T, gj.Phi, out=fd.Rx)
            else:
                np.matmul(fd.Jt.T, gj.Phi[:, :nv], out=fd.Rx[:, :nv])
            gd.fused_rx = True
        return gd


class _FusedData:
    """Buffers of a fused evaluation on one group data (one Pinocchio data)."""

    __slots__ = ("owner", "r", "nz", "Jt", "Jt_flat", "Rx", "_buffer", "eval")

    def __init__(self, fused: _FusedGroup, gd) -> None:
        self.owner = fused
        self.r = np.zeros(fused.nr)
        self.nz = np.zeros(fused.nnz)
        self.Jt = np.zeros((fused.group.nphi, fused.nr))
        self.Jt_flat = self.Jt.reshape(-1)
        self.Rx = np.zeros((fused.nr, fused.ndx))
        self._buffer, self.eval = fused.function.buffer()
        self._buffer.set_arg(0, memoryview(gd.phi))
        self._buffer.set_arg(1, memoryview(fused.p))
        self._buffer.set_res(0, memoryview(self.r))
        self._buffer.set_res(1, memoryview(self.nz))

    def bind(self, r: np.ndarray, Rx: np.ndarray) -> None:  # noqa: N803
        """Use ``r`` (nr, C-contiguous) and ``Rx`` (nr x ndx) as the group's buffers (contents kept):
        CasADi then writes the fused residuals straight into ``r`` (a horizon batch's stacked rows)."""
        if r.shape != self.r.shape or Rx.shape != self.Rx.shape or not r.flags.c_contiguous:
            raise ValueError(f"fused buffers of shapes {self.r.shape}, {self.Rx.shape} expected, got {r.shape}, {Rx.shape}")
        r[...] = self.r
        Rx[...] = self.Rx
        self.r, self.Rx = r, Rx
        self._buffer.set_res(0, memoryview(r))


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
        fuse: evaluate with the other members of ``group`` in one fused function
            (module docstring; needs a group and a cache key, and no use of u).
            None: :data:`FUSE_GROUPS`.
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
        fuse: bool | None = None,
    ) -> None:
        self.name = name
        self._expression = expression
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
        self._key = key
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
        fuse = FUSE_GROUPS if fuse is None else bool(fuse)
        self._fusable = bool(fuse and group is not None and key is not None and not self.uses_u and self.features)
        self._fused_rows = slice(0, 0)
        if group is not None:
            group.members.append(self)
            group.fused = None  # rebuilt with this member at the next evaluation

    def _fused(self) -> _FusedGroup:
        group = self.group
        fused = group.fused
        if fused is None or fused.n_registered != len(group.members):
            fused = group.fused = _FusedGroup(group)
        return fused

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
        if self.group is not None:
            self.group.invalidate()

    def get_param(self, key: str) -> np.ndarray:
        return self.params[self._param_slices[key]].copy()

    def calc(self, rdata: SymbolicResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        if self._fusable:
            gd = self._fused().values(pin_data, x, u)
            np.copyto(rdata.r, gd.fused.r[self._fused_rows])
            rdata._pending = gd
            return
        rdata._pending = None
        if self.group is not None:
            np.take(self.group.values(pin_data, x, u).phi, self._group_rows, out=rdata._phi)
        else:
            for f, s in zip(self.features, self._feature_slices, strict=True):
                f.value(pin_data, x, rdata._phi[s])
        rdata._p[:] = self.params
        if self._expr_u:
            rdata.u[:] = u
        rdata._eval()

    def _jacobians(self, rdata: SymbolicResidualData, x: np.ndarray, pin_data: pin.Data | None, u: np.ndarray | None = None):
        """Fill ``rdata.Phi`` (and, given u, ``rdata.Phi_u`` of the features using u); returns the group data (None without a group)."""
        with_u = u is not None and self._u_features
        if self.group is not None:
            gd = self.group.jacobians(pin_data, x, u)
            np.take(gd.Phi, self._group_rows, axis=0, out=rdata._Phi)
            if with_u:
                np.take(gd.Phi_u, self._group_u_rows, axis=0, out=rdata.Phi_u)
            return gd
        for f, s in zip(self.features, self._feature_slices, strict=True):
            f.jacobian(pin_data, x, rdata._Phi[s])
        if with_u:
            for (f, _), s in zip(self._u_features, self._u_slices, strict=True):
                f.jacobian_u(pin_data, x, rdata.Phi_u[s])
        return None

    def _calc_diff_fused(self, rdata: SymbolicResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        gd = self._fused().derivatives(pin_data, x, u)
        np.copyto(rdata.Rx, gd.fused.Rx[self._fused_rows])
        rdata._pending = gd

    def calc_diff(self, rdata: SymbolicResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        if self._fusable:
            self._calc_diff_fused(rdata, x, u, pin_data)
            return
        if rdata._pending is not None:
            rdata._sync()
        self._jacobians(rdata, x, pin_data, u)
        if self.features:
            np.dot(rdata._J, rdata._Phi, out=rdata.Rx)
        if u is not None and self._u_features:
            # Ru = dg/du + (dg/dphi)[:, u rows] Phi_u
            if self._u_all_rows:
                np.matmul(rdata._Jt.T, rdata.Phi_u, out=rdata.Ru)
            else:
                np.take(rdata._Jt, self._u_rows, axis=0, out=rdata._Jtu)
                np.matmul(rdata._Jtu.T, rdata.Phi_u, out=rdata.Ru)
            if self._expr_u:
                rdata.Ru += rdata._Ju
        elif self._expr_u:
            rdata.Ru[:] = rdata._Ju
