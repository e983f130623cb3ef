"""A knot's costs and Gauss-Newton blocks as one CasADi function of the state (the compiled knot).

:class:`CompiledKnotCosts` takes a knot's :class:`~wbc_avoid.costs.cost_sum.CostSum` and writes
every term it can (a :class:`~wbc_avoid.costs.symbolic.SymbolicResidual` whose features have a
symbolic form, :meth:`Feature.expression <wbc_avoid.costs.features.Feature.expression>`, and whose
norm has one, :meth:`Norm.expression <wbc_avoid.costs.norms.Norm.expression>`) as one expression of
the knot's state and control: the features from :class:`~wbc_avoid.costs.symbolic_kinematics.SymbolicKinematics`
(no Pinocchio call), the terms' own residual expressions on them, their norms and weights. One
evaluation gives, with z = (dx, u) the tangent of the state (2 nv) and the control (nu) at the point:

* ``cost``: the weighted value ``w n(r)`` of every compiled term;
* the Gauss-Newton blocks of their sum: ``L_z = Σ w J_rᵀ ∇n(r)`` and ``L_zz = Σ w J_rᵀ ∇²n(r) J_r``
  (J_r = dr/dz), split into ``Lx, Lu, Lxx, Lxu, Luu``: what
  :meth:`CostSum.calc_diff <wbc_avoid.costs.cost_sum.CostSum.calc_diff>` writes for those terms.

CasADi's symbolic sparsity skips every zero of the chain rule (a skin site's Jacobian touches only
its chain's joints; a posture residual only the joint columns), which the library's numeric path
pays for as dense products. The weights (0 for a term switched off) and every residual parameter
and the obstacle centre are inputs, read from the terms and the features at each call, so edits
and per-knot obstacle predictions need no rebuild.

The terms it cannot write (contact forces, ToF ranges, any other residual) are listed in
:attr:`CompiledKnotCosts.skipped`; their costs stay on the numeric path. ``compile=True`` turns the
function into C with the system compiler (:func:`~wbc_avoid.costs.symbolic.compile_function`,
cached on disk); without one the same function runs in CasADi's virtual machine, with the same
numbers.
"""

from __future__ import annotations

import os
import shutil
import warnings

import casadi as ca
import numpy as np

from . import CostConfigError
from .cost_sum import CostSum, revisions
from .residuals import kinematic_needs
from .skin_features import ObstacleFeature
from .symbolic import SymbolicResidual, compile_function
from .symbolic_kinematics import SymbolicKinematics

__all__ = ["CompiledHorizonCosts", "CompiledKnotCosts", "CompiledKnotData", "evaluate", "gather_inputs"]


def _feature_signature(f) -> tuple:
    """What a feature's expression depends on besides the state and the obstacle."""
    ids = getattr(f, "frame_ids", None)
    return (
        type(f),
        f.name,
        f.size,
        getattr(f, "frame_id", None),
        None if ids is None else tuple(ids),
        getattr(f, "axis", None),
        getattr(f, "obstacle_radius", None),
    )


def _term_signature(term) -> tuple | None:
    """Everything a compiled term's expression depends on besides its inputs (None: cannot tell,
    the residual has no cache key, so two knots' terms cannot be shown to share one function)."""
    res = term.residual
    key = getattr(res, "_key", None)
    if key is None:
        return None
    norm = term.norm
    return (term.name, type(res), key, (norm.kind, norm.p, norm.q), res.params.size, tuple(_feature_signature(f) for f in res.features))


class CompiledKnotCosts:
    """The compilable terms of a knot's CostSum as one CasADi function (module docstring).

    Args:
        costs: the knot's cost sum (its terms are read, not changed).
        with_u: the knot has a control (a running knot); False: terminal, terms using u are skipped.
        compile: C-compile the functions (cached on disk).

    The function's inputs are ``(q, v, u, params, obstacle, weights)``: the state (nq + nv), the
    control (nu, 0 when ``with_u`` is False), every compiled term's residual parameters in
    order, the obstacle centre [m] and one weight per compiled term; its outputs the terms'
    unweighted norm values, ``L_z`` (ndx + nu) and ``L_zz`` (dense, ndx + nu square).
    ``values_function`` gives the values alone (the line search's need).

    Attributes:
        terms, names: the compiled terms (the cost sum's term objects) and their names, in order.
        skipped: the other terms (name -> why), left to the numeric path.
        signature: per compiled term, what its expression depends on (another knot whose terms
            have the same signature shares these functions), None where it cannot be told.
    """

    def __init__(self, costs: CostSum, *, with_u: bool = True, compile: bool = False) -> None:
        if not isinstance(costs, CostSum):
            raise CostConfigError(f"CompiledKnotCosts takes a CostSum, got {type(costs).__name__}")
        model = getattr(costs.state, "model", None)
        if model is None:
            raise CostConfigError("CompiledKnotCosts needs a cost sum on a multibody state (StateMultibody)")
        nq, nv = model.nq, model.nv
        self.model, self.nq, self.nv, self.ndx = model, nq, nv, 2 * nv
        self.nu = costs.nu if with_u else 0
        q, v, dx = ca.SX.sym("q", nq), ca.SX.sym("v", nv), ca.SX.sym("dx", 2 * nv)
        u = ca.SX.sym("u", self.nu)
        obstacle = ca.SX.sym("obstacle", 3)
        kin = SymbolicKinematics(model, q, v, dx, obstacle)
        nz = 2 * nv + self.nu
        # the blocks are derivatives in z = (dx, du) at 0: the residuals see u + du, the input
        # features their first-order model phi + Phi z
        du = ca.SX.sym("du", self.nu)
        z = ca.vertcat(dx, du)
        u_at = u + du
        self.terms, self.skipped = [], {}
        norms, residuals, params, cache, values_of = [], [], [], {}, {}
        inputs_f: list = []  # (term index, feature index, value symbol, transposed-Jacobian symbol, feature id)
        in_phi_space = []  # per compiled term: it reads input features only (its products are taken in their space)
        for term in costs:
            why = self._why_not(term, with_u)
            if why is None:
                res = term.residual
                try:
                    feats = {}
                    for i, f in enumerate(res.features):
                        if id(f) not in cache:
                            try:
                                cache[id(f)] = ca.vec(f.expression(kin))
                            except NotImplementedError:
                                if not f.uses_u:
                                    raise
                                # a quantity of the dynamics (contact forces): its value and
                                # Jacobian are inputs, the first-order model phi + Phi z
                                value, jac_t = ca.SX.sym(f"fv_{f.name}", f.size), ca.SX.sym(f"fj_{f.name}", nz, f.size)
                                inputs_f.append((len(self.terms), i, value, jac_t, id(f)))
                                cache[id(f)] = value + jac_t.T @ z
                                values_of[id(f)] = value
                        feats[f.name] = cache[id(f)]
                    phi_space = bool(res.features) and not res._expr_u and all(id(f) in values_of for f in res.features)
                    if phi_space:  # r of the input values alone: its Gauss-Newton products in their space
                        feats = {f.name: values_of[id(f)] for f in res.features}
                    p = ca.SX.sym(f"p_{term.name}", res.params.size)
                    blocks = {k: p[s] for k, s in res._param_slices.items()}
                    r = ca.vec(ca.SX(res._expression(feats, blocks, u_at if res._expr_u else None)))
                    r_sym = ca.SX.sym(f"r_{term.name}", r.numel())
                    norm = term.norm.expression(r_sym)
                except NotImplementedError as exc:
                    why = str(exc)
            if why is not None:
                self.skipped[term.name] = why
                for entry in [e for e in inputs_f if e[0] == len(self.terms)]:
                    inputs_f.remove(entry)
                    cache.pop(entry[4], None)
                    values_of.pop(entry[4], None)
                continue
            in_phi_space.append(phi_space)
            self.terms.append(term)
            norms.append((norm, r_sym))
            residuals.append(r)
            params.append(p)
        self.names = tuple(t.name for t in self.terms)
        self.signature = tuple(_term_signature(t) for t in self.terms)
        self.param_sizes = tuple(int(p.numel()) for p in params)
        w = ca.SX.sym("w", len(self.terms))
        P = ca.vertcat(*params) if params else ca.SX(0, 1)  # noqa: N806
        # the input features' values and Jacobians, stacked: per feature its value (size), then its
        # Jacobian (size x nz, C order: the column-major nz x size of its symbol)
        self.input_features, offset, stacked, phi_rows = [], 0, [], []
        for j, i, value, jac_t, _ in inputs_f:
            size = value.numel()
            self.input_features.append((j, i, slice(offset, offset + size), slice(offset + size, offset + size + size * nz)))
            phi_rows.append(slice(sum(s.stop - s.start for s in phi_rows), sum(s.stop - s.start for s in phi_rows) + size))
            offset += size + size * nz
            stacked += [value, ca.vec(jac_t)]
        F = ca.vertcat(*stacked) if stacked else ca.SX(0, 1)  # noqa: N806
        self.n_inputs = offset
        self.phi_rows = tuple(phi_rows)  # each input feature's rows in the stacked input values
        phi_in = ca.vertcat(*(e[2] for e in inputs_f)) if inputs_f else ca.SX(0, 1)
        n_phi = int(phi_in.numel())
        self.n_phi = n_phi
        # Gauss-Newton: the norms' exact derivatives in r, the residuals' first derivatives in z;
        # a term of input features only gives J_phi^T g and J_phi^T H J_phi in their space (the
        # products with their Jacobians Phi, 12 x 75 for the wrench, are numpy's, batched)
        parts = []  # per term: value, L_z, L_zz, g_phi, H_phi contributions
        empty_z, empty_phi = (ca.SX(nz, 1), ca.SX(nz, nz)), (ca.SX(n_phi, 1), ca.SX(n_phi, n_phi))
        for (norm, r_sym), weight, r, phi_space in zip(norms, ca.vertsplit(w) if norms else [], residuals, in_phi_space, strict=True):
            g, hess = ca.gradient(norm, r_sym), ca.hessian(norm, r_sym)[0]
            value, g, hess = ca.substitute([norm, g, hess], [r_sym], [r])
            jac = ca.jacobian(r, phi_in if phi_space else z)
            blocks = (weight * (jac.T @ g), weight * (jac.T @ hess @ jac))
            parts.append((value, *(empty_z + blocks if phi_space else blocks + empty_phi)))
        self.nz = nz
        self.compiled = bool(compile)
        inputs = [q, v, u, P, obstacle, w, F]
        # the terms that read the obstacle (the avoidance terms); a knot where none of them is on
        # runs the variant without them (values 0 there), about half the work on the H12
        self.reads_obstacle = tuple(any(isinstance(f, ObstacleFeature) for f in t.residual.features) for t in self.terms)
        self.function, self.values_function = self._functions("compiled_knot", inputs, parts, z, range(len(parts)))
        clear = [j for j, reads in enumerate(self.reads_obstacle) if not reads]
        if len(clear) < len(parts):
            self.clear_function, self.clear_values_function = self._functions("compiled_knot_clear", inputs, parts, z, clear)
        else:
            self.clear_function, self.clear_values_function = self.function, self.values_function

    def _functions(self, name: str, inputs, parts, z, which) -> tuple[ca.Function, ca.Function]:
        """(values, L_z, L_zz, g_phi, H_phi) and (values) of the terms ``which`` (the others' values are 0)."""
        which = set(which)
        nz = self.nz
        vals = [p[0] if j in which else ca.SX(1, 1) for j, p in enumerate(parts)]
        lz, lzz = ca.SX.zeros(nz), ca.SX(nz, nz)
        gphi, hphi = ca.SX.zeros(self.n_phi), ca.SX(self.n_phi, self.n_phi)
        for j in sorted(which):
            lz += parts[j][1]
            lzz += parts[j][2]
            gphi += parts[j][3]
            hphi += parts[j][4]
        vals = ca.vertcat(*vals) if vals else ca.SX(0, 1)
        zero = ca.SX.zeros(z.numel())
        outs = ca.cse([ca.densify(ca.substitute(e, z, zero)) for e in (vals, lz, lzz, gphi, hphi)])
        function = ca.Function(name, inputs, outs)
        values = ca.Function(name + "_values", inputs, [outs[0]])
        if self.compiled:
            return compile_function(function), compile_function(values)
        return function, values

    @staticmethod
    def _why_not(term, with_u: bool) -> str | None:
        res = term.residual
        if not isinstance(res, SymbolicResidual):
            return f"{type(res).__name__} is not a SymbolicResidual"
        if res.uses_u and not with_u:
            return "uses the control on a terminal knot"
        return None

    def matches(self, costs: CostSum) -> bool:
        """``costs`` (another knot's sum) has, in the same order, terms of this signature where this
        knot has compiled terms, and the same other terms: its terms can share these functions."""
        terms = list(costs)
        if [t.name for t in terms if t.name not in self.skipped] != list(self.names):
            return False
        if any(t.name not in self.names and t.name not in self.skipped for t in terms):
            return False
        mine = iter(self.signature)
        return all(_term_signature(t) == next(mine) for t in terms if t.name in self.names) and None not in self.signature


class CompiledKnotData:
    """Inputs and outputs of one evaluation of a :class:`CompiledKnotCosts` at one knot (buffers bound once).

    Attributes:
        values: the compiled terms' unweighted norm values.
        Lz, Lzz: the Gauss-Newton gradient (ndx + nu) and Hessian of their weighted sum; ``Lx``,
            ``Lu``, ``Lxx``, ``Lxu``, ``Luu`` are views of them.
    """

    def __init__(self, knot: CompiledKnotCosts) -> None:
        nt, ndx, nz = len(knot.terms), knot.ndx, knot.nz
        self.q, self.v, self.u = np.zeros(knot.nq), np.zeros(knot.nv), np.zeros(knot.nu)
        self.params = np.zeros(sum(knot.param_sizes))
        self.obstacle, self.weights = np.zeros(3), np.zeros(nt)
        self.features = np.zeros(knot.n_inputs)
        self.values = np.zeros(nt)
        self.gphi, self.hphi = np.zeros(knot.n_phi), np.zeros((knot.n_phi, knot.n_phi))
        self.Lz = np.zeros(nz)
        self.Lzz = np.zeros((nz, nz))
        self.Lx, self.Lu = self.Lz[:ndx], self.Lz[ndx:]
        self.Lxx, self.Lxu, self.Luu = self.Lzz[:ndx, :ndx], self.Lzz[:ndx, ndx:], self.Lzz[ndx:, ndx:]
        args = (self.q, self.v, self.u, self.params, self.obstacle, self.weights, self.features)
        self._diff, self._run_diff = knot.function.buffer()
        self._calc, self._run_calc = knot.values_function.buffer()
        for i, a in enumerate(args):
            self._diff.set_arg(i, memoryview(a))
            self._calc.set_arg(i, memoryview(a))
        self._diff.set_res(0, memoryview(self.values))
        self._diff.set_res(1, memoryview(self.Lz))
        self._diff.set_res(2, memoryview(self.Lzz.reshape(-1)))  # symmetric: column-major = row-major
        self._diff.set_res(3, memoryview(self.gphi))
        self._diff.set_res(4, memoryview(self.hphi.reshape(-1)))
        self._calc.set_res(0, memoryview(self.values))


def gather_inputs(knot: CompiledKnotCosts, terms, x: np.ndarray, u: np.ndarray | None, params, obstacle, weights) -> None:
    """Write a knot's inputs into the given arrays: its compiled terms' (``terms``, in the order of
    ``knot.terms``) parameters, weights (0 where switched off) and the obstacle centre of their
    skin features (CostConfigError where two differ)."""
    offset, seen = 0, None
    for j, (term, n) in enumerate(zip(terms, knot.param_sizes, strict=True)):
        res = term.residual
        params[offset : offset + n] = res.params
        offset += n
        weights[j] = term.weight if term.active else 0.0
        for f in res.features:
            if isinstance(f, ObstacleFeature):
                if seen is None:
                    seen = f.p_obs
                    obstacle[:] = seen
                elif not np.array_equal(f.p_obs, seen):
                    raise CostConfigError(f"{f.name}: the skin features of one knot must share one obstacle centre")
    if seen is None:
        obstacle[:] = 0.0


def input_features(knot: CompiledKnotCosts, terms) -> list:
    """The features of ``terms`` (a knot's, in the order of ``knot.terms``) whose values and
    Jacobians are inputs, with their slices: ``(feature, value slice, Jacobian slice)``."""
    return [(terms[j].residual.features[i], sv, sj) for j, i, sv, sj in knot.input_features]


def fill_features(features, pin_data, x: np.ndarray, out: np.ndarray, nz: int, derivatives: bool) -> None:
    """Write the input features' values (and, with ``derivatives``, Jacobians) at x into ``out``
    (their reading needs the knot's data on ``pin_data``, as the numeric path)."""
    for f, sv, sj in features:
        f.value(pin_data, x, out[sv])
        if derivatives:
            jac = out[sj].reshape(f.size, nz)
            f.jacobian(pin_data, x, jac[:, : 2 * f.nv])
            f.jacobian_u(pin_data, x, jac[:, 2 * f.nv :])


def evaluate(
    knot: CompiledKnotCosts,
    data: CompiledKnotData,
    terms,
    x: np.ndarray,
    u: np.ndarray | None,
    derivatives: bool = True,
    pin_data=None,
) -> None:
    """Evaluate a knot's compiled terms (``terms``: its cost sum's terms in the order of
    ``knot.terms``) at (x, u) into ``data``: the values, and with ``derivatives`` the blocks.
    ``pin_data``: the knot's Pinocchio data, for the input features (contact forces)."""
    data.q[:] = x[: knot.nq]
    data.v[:] = x[knot.nq :]
    if knot.nu:
        data.u[:] = u
    gather_inputs(knot, terms, x, u, data.params, data.obstacle, data.weights)
    if knot.input_features:
        if pin_data is None:
            raise CostConfigError("these terms read the knot's contact forces: give evaluate() the knot's pin_data")
        fill_features(input_features(knot, terms), pin_data, x, data.features, knot.nz, derivatives)
    (data._run_diff if derivatives else data._run_calc)()
    if derivatives and knot.n_phi:
        add_feature_products(knot, data.features[None], data.gphi[None], data.hphi[None], data.Lz[None], data.Lzz[None])


def add_feature_products(knot: CompiledKnotCosts, F, gphi, hphi, Lz, Lzz) -> None:  # noqa: N803
    """Add ``Phiᵀ g_phi`` to ``Lz`` and ``Phiᵀ H_phi Phi`` to ``Lzz`` (T knots at once): the blocks of
    the terms of input features only, from their Jacobians Phi in the stacked inputs ``F``."""
    T, nz = F.shape[0], knot.nz  # noqa: N806
    jacs = [F[:, sj].reshape(T, sv.stop - sv.start, nz) for (_, _, sv, sj) in knot.input_features]
    for a, (ra, ja) in enumerate(zip(knot.phi_rows, jacs, strict=True)):
        Lz += np.einsum("kr,krz->kz", gphi[:, ra], ja)
        for rb, jb in zip(knot.phi_rows[a:], jacs[a:], strict=True):
            block = ja.transpose(0, 2, 1) @ (hphi[:, ra, rb] @ jb)
            Lzz += block
            if rb != ra:
                Lzz += block.transpose(0, 2, 1)


class CompiledHorizonCosts:
    """The costs of T running knots through one :class:`CompiledKnotCosts` call per knot and
    sweep: the cost batch of :class:`~wbc_avoid.dynamics.integrated._KnotBatch` (the protocol of
    :class:`~wbc_avoid.costs.horizon.HorizonCostBatch`: ``prepare``, ``calc_residuals``,
    ``finish_calc``, ``calc_diff_residuals``, ``finish``) for sums that ask for it
    (:attr:`CostSum.compiled <wbc_avoid.costs.cost_sum.CostSum>`).

    Knot 0's sum is compiled; every other knot must have terms of the same signatures
    (:meth:`CompiledKnotCosts.matches`), whose parameters, obstacle centre (read at each call),
    weights and activity (read after an edit) are the inputs. A knot where no term that reads
    the obstacle is on runs the variant without those terms. The skipped terms (the contact
    forces' wrench cone) are evaluated knot by knot by their residuals, their norms and
    Gauss-Newton products batched over the knots. The knots then need from Pinocchio only what
    the skipped terms read (:meth:`kinematic_needs`: nothing for the wrench cone). The cost datas
    get their ``cost`` and per-term values (as :meth:`CostSum.calc`); the compiled terms'
    residual datas are not written.
    """

    lxu_zero = False
    takes_contact_forces = True
    """The knots' batch may pass the stacked contact forces and their derivatives to
    :meth:`calc_residuals` and :meth:`calc_diff_residuals` (one copy instead of a read per knot)."""

    def __init__(self, knot: CompiledKnotCosts, costs: list[CostSum], cdatas: list, L: np.ndarray) -> None:  # noqa: N803
        self.knot, self.costs, self.cdatas, self.L = knot, costs, cdatas, L
        T, nt = len(costs), len(knot.terms)
        self.T = T
        self.names = tuple(costs[0].names)
        index = {n: j for j, n in enumerate(self.names)}
        self._compiled_cols = np.array([index[n] for n in knot.names], dtype=np.intp)
        self._skipped_cols = [index[n] for n in self.names if n in knot.skipped]
        self._terms = [[c[n] for n in knot.names] for c in costs]
        self._residuals = [[t.residual for t in ts] for ts in self._terms]
        self._obstacle_feature = [
            next((f for r in rs for f in r.features if isinstance(f, ObstacleFeature)), None) for rs in self._residuals
        ]
        self._skipped = [[c[self.names[j]] for j in self._skipped_cols] for c in costs]
        self._skipped_rdatas = [[cd.terms[t.name].rdata for t in ts] for cd, ts in zip(cdatas, self._skipped, strict=True)]
        self._tdatas = [tuple(cd.terms[n] for n in self.names) for cd in cdatas]
        nq, nv, nu, nz = knot.nq, knot.nv, knot.nu, knot.nz
        self.Q, self.V, self.U = np.zeros((T, nq)), np.zeros((T, nv)), np.zeros((T, nu))
        self.P, self.O, self.Wc = np.zeros((T, sum(knot.param_sizes))), np.zeros((T, 3)), np.zeros((T, nt))
        self.F = np.zeros((T, knot.n_inputs))
        self._input_features = [input_features(knot, ts) for ts in self._terms]
        self.values = np.zeros((T, nt))
        self.LZ, self.LZZ = np.zeros((T, nz)), np.zeros((T, nz, nz))
        self.GPHI, self.HPHI = np.zeros((T, knot.n_phi)), np.zeros((T, knot.n_phi, knot.n_phi))
        # per knot, the buffers of both variants bound to its rows (C-order rows are contiguous)
        self._runs = []
        for k in range(T):
            args = (self.Q[k], self.V[k], self.U[k], self.P[k], self.O[k], self.Wc[k], self.F[k])
            runs = []
            for diff, values in ((knot.function, knot.values_function), (knot.clear_function, knot.clear_values_function)):
                bd, rd = diff.buffer()
                bc, rc = values.buffer()
                for i, a in enumerate(args):
                    bd.set_arg(i, memoryview(a))
                    bc.set_arg(i, memoryview(a))
                bd.set_res(0, memoryview(self.values[k]))
                bd.set_res(1, memoryview(self.LZ[k]))
                bd.set_res(2, memoryview(self.LZZ[k].reshape(-1)))  # symmetric: column-major = row-major
                bd.set_res(3, memoryview(self.GPHI[k]))
                bd.set_res(4, memoryview(self.HPHI[k].reshape(-1)))
                bc.set_res(0, memoryview(self.values[k]))
                runs.append(((bd, rd), (bc, rc)))
            self._runs.append(runs)
        self._param_arrays: list = []
        n_all = len(self.names)
        self.W, self._A = np.zeros((T, n_all)), np.zeros((T, n_all))
        self._Vall, self._C, self._tot = np.zeros_like(self.W), np.zeros_like(self.W), np.zeros(T)
        # the skipped terms' residuals and Jacobians [Rx Ru], stacked over the knots
        self._skip_r = [np.zeros((T, t.residual.nr)) for t in self._skipped[0]]
        self._skip_z = [np.zeros((T, t.residual.nr, nz)) for t in self._skipped[0]]
        self._no_obstacle = np.zeros(3)
        self._stamp, self._ok = None, False
        self._reads_obstacle = np.array(knot.reads_obstacle, dtype=bool)
        self._plan: list = [None] * T  # per knot, (diff run, values run) of the variant its activity needs
        self._needs = [kinematic_needs(t.residual for t in ts) for ts in self._skipped]

    @classmethod
    def create(cls, costs, cdatas, L) -> CompiledHorizonCosts | None:  # noqa: N803
        """The batch, or None when these knots do not fit it (then another batch or the per-knot
        path; a warning says why, since the sums asked for it). "c" without a C compiler runs the
        same function in CasADi's virtual machine (same numbers), with a warning."""
        if not costs or any(type(c) is not CostSum or c.terminal for c in costs):
            return None
        if any(not np.shares_memory(cd.Lxx, L) for cd in cdatas):
            return None
        compile = costs[0].compiled == "c"
        if compile and not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")):
            message = "compiled='c' needs a C compiler (set CC or install gcc); the compiled knot runs in CasADi's virtual machine"
            warnings.warn(message, stacklevel=2)
            compile = False
        try:
            knot = CompiledKnotCosts(costs[0], compile=compile)
        except CostConfigError as exc:
            warnings.warn(f"the compiled knot does not fit these costs ({exc}); they take the numeric path", stacklevel=2)
            return None
        if None in knot.signature or not all(knot.matches(c) for c in costs):
            message = "the knots' cost terms differ in structure (or a residual has no cache key); they take the numeric path"
            warnings.warn(message, stacklevel=2)
            return None
        return cls(knot, list(costs), list(cdatas), L)

    def kinematic_needs(self) -> list:
        """Per knot, the Pinocchio kinematics the skipped terms read (``(level, frames)``)."""
        return self._needs

    def prepare(self) -> bool:
        """True when every knot still holds the compiled structure. After a structural edit of a
        knot's sum (:attr:`CostSum.revision <wbc_avoid.costs.cost_sum.CostSum.revision>`) the
        structure is checked again; after any edit of a knot's sum, its weights and activity are
        gathered and its variant picked again."""
        stamp = revisions(self.costs)
        if stamp == self._stamp:  # an in-place norm edit moves the revisions too
            return self._ok
        old = self._stamp
        if old is None or any(a[0] != b[0] for a, b in zip(old, stamp, strict=True)):
            self._ok = self._structure_holds()
            if self._ok:
                # a frame edit is a structural edit: what the skipped terms read may have moved
                self._needs = [kinematic_needs(t.residual for t in ts) for ts in self._skipped]
                # the residuals' parameter arrays (a numeric evaluation can rebind them, which only
                # happens while this batch does not fit, so after an edit that this check follows)
                self._param_arrays = [[r.params for r in rs] for rs in self._residuals]
            changed = range(self.T)
        else:
            changed = [k for k, (a, b) in enumerate(zip(old, stamp, strict=True)) if a != b]
        self._stamp = stamp
        if self._ok:
            reads = self._reads_obstacle
            for k in changed:
                c = self.costs[k]
                for j, t in enumerate(c):
                    self.W[k, j] = t.weight if t.active else 0.0
                    self._A[k, j] = 1.0 if t.active else 0.0
                self.Wc[k] = self.W[k, self._compiled_cols]
                on = self._A[k, self._compiled_cols] > 0.0
                variant = 0 if (on & reads).any() else 1
                (_, diff), (_, values) = self._runs[k][variant]
                self._plan[k] = (diff, values)
        return self._ok

    def _structure_holds(self) -> bool:
        """Every knot has the same term and residual objects as at the build (their expressions
        are fixed), and the norms of the signatures (a norm can be replaced or edited in place)."""
        norms = [sig[3] for sig in self.knot.signature]
        ok = all(c.names == self.names for c in self.costs) and all(
            c[t.name] is t and t.residual is r and (t.norm.kind, t.norm.p, t.norm.q) == n
            for c, ts, rs in zip(self.costs, self._terms, self._residuals, strict=True)
            for t, r, n in zip(ts, rs, norms, strict=True)
        )
        norms = [(t.norm.kind, t.norm.p, t.norm.q) for t in self._skipped[0]]
        ok = ok and all([(t.norm.kind, t.norm.p, t.norm.q) for t in ts] == norms for ts in self._skipped)
        return ok

    def _gather(self, xs: np.ndarray, us: np.ndarray, pin_datas: list, derivatives: bool, forces, dforces) -> None:
        nq, T, nz = self.knot.nq, self.T, self.knot.nz  # noqa: N806
        self.Q[:] = xs[:T, :nq]
        self.V[:] = xs[:T, nq:]
        self.U[:] = us[:T]
        # every knot's parameters and obstacle centre (read at each call: edited in place) in one copy each
        np.concatenate([a for arrays in self._param_arrays for a in arrays] or [np.zeros(0)], out=self.P.reshape(-1))
        np.concatenate([self._no_obstacle if f is None else f.p_obs for f in self._obstacle_feature], out=self.O.reshape(-1))
        if not self.knot.input_features:
            return
        rows = self._force_rows(pin_datas) if forces is not None and (dforces is not None or not derivatives) else None
        if rows is None:
            for k, feats in enumerate(self._input_features):
                fill_features(feats, pin_datas[k], xs[k], self.F[k], nz, derivatives)
            return
        for (_, _, sv, sj), r in zip(self.knot.input_features, rows, strict=True):
            self.F[:, sv] = forces[:T, r]
            if derivatives:
                self.F[:, sj].reshape(T, sv.stop - sv.start, nz)[:] = dforces[:T, r]

    def _force_rows(self, pin_datas: list) -> list | None:
        """Per input feature, its rows in the knots' stacked contact forces, where every input
        feature is a :class:`~wbc_avoid.costs.features.ContactForces` and every knot has the same
        contacts; None otherwise (then the features read each knot's data)."""
        from .features import KNOT_ATTR, ContactForces

        frames = [getattr(pd, KNOT_ATTR, None) for pd in pin_datas[: self.T]]
        if any(k is None or not k.has_forces for k in frames):
            return None
        key = frames[0].contact_frames
        if any(k.contact_frames != key for k in frames):
            return None
        cached = self.__dict__.get("_rows_cache")
        if cached is not None and cached[0] == key:
            return cached[1]
        rows = []
        for f, _, _ in self._input_features[0]:
            if type(f) is not ContactForces:
                rows = None
                break
            rows.append(f._knot(pin_datas[0])[1])
        self._rows_cache = (key, rows)
        return rows

    def calc_residuals(self, xs: np.ndarray, us: np.ndarray, pin_datas: list, forces: np.ndarray | None = None) -> None:
        """The compiled terms' values at every knot and the skipped terms' residuals. ``forces``:
        the knots' contact forces stacked (T, nc) [N, N m] (:attr:`takes_contact_forces`), else
        read from each knot's data."""
        self._gather(xs, us, pin_datas, False, forces, None)
        for _, values in self._plan:
            values()
        for k, (terms, rdatas) in enumerate(zip(self._skipped, self._skipped_rdatas, strict=True)):
            for t, rd in zip(terms, rdatas, strict=True):
                if t.active:
                    t.residual.calc(rd, xs[k], us[k], pin_datas[k])

    def finish_calc(self) -> list[float]:
        """Every knot's cost (returned) and per-term values into its cost data (as :meth:`CostSum.calc`)."""
        from .cost_sum import _knot_costs

        V = self._Vall  # noqa: N806
        V[:, self._compiled_cols] = self.values
        for k, (terms, rdatas) in enumerate(zip(self._skipped, self._skipped_rdatas, strict=True)):
            for j, t, rd in zip(self._skipped_cols, terms, rdatas, strict=True):
                V[k, j] = t.norm.value(rd.r) if t.active else 0.0
        V *= self._A
        return _knot_costs(V, self.W, self._C, self._tot, self.cdatas, self.names, self._tdatas)

    def calc_diff_residuals(
        self, xs: np.ndarray, us: np.ndarray, pin_datas: list, forces: np.ndarray | None = None, dforces: np.ndarray | None = None
    ) -> None:
        """The compiled terms' blocks at every knot and the skipped terms' Jacobians. ``forces``
        as :meth:`calc_residuals`, ``dforces`` their derivatives (T, nc, ndx + nu) in (dx, du)."""
        self._gather(xs, us, pin_datas, True, forces, dforces)
        for diff, _ in self._plan:
            diff()
        ndx = self.knot.ndx
        for k, (terms, rdatas) in enumerate(zip(self._skipped, self._skipped_rdatas, strict=True)):
            for i, (t, rd) in enumerate(zip(terms, rdatas, strict=True)):
                if t.active:
                    t.residual.calc_diff(rd, xs[k], us[k], pin_datas[k])
                    self._skip_r[i][k] = rd.r
                    z = self._skip_z[i][k]
                    z[:, :ndx] = rd.Rx
                    if rd.Ru.size:
                        z[:, ndx:] = rd.Ru

    def mark_dirty(self) -> None:
        """Another writer fills the L blocks: nothing to do, :meth:`finish` assigns every block."""

    def finish(self) -> None:
        """Lx, Lu, Lxx, Lxu, Luu of every knot into L: the compiled blocks plus the skipped terms'."""
        from .norms import derivatives_rows

        L = self.L  # noqa: N806
        if self.knot.n_phi:
            add_feature_products(self.knot, self.F, self.GPHI, self.HPHI, self.LZ, self.LZZ)
        L[:, 0, 1:] = self.LZ
        L[:, 1:, 1:] = self.LZZ
        for i, (t0, R, Z) in enumerate(zip(self._skipped[0], self._skip_r, self._skip_z, strict=True)):  # noqa: N806
            j = self._skipped_cols[i]
            w = self.W[:, j]  # 0 where off (the knot's stale rows are finite)
            n = R.shape[1]
            G, Hd, U, beta = np.zeros((self.T, n)), np.zeros((self.T, n)), np.zeros((self.T, n)), np.zeros(self.T)  # noqa: N806
            derivatives_rows(t0.norm, R, G, Hd, U, beta)
            L[:, 0, 1:] += np.einsum("k,kr,krz->kz", w, G, Z)
            HZ = Hd[:, :, None] * Z  # noqa: N806
            if beta.any():
                HZ += beta[:, None, None] * U[:, :, None] * np.einsum("kr,krz->kz", U, Z)[:, None, :]
            L[:, 1:, 1:] += w[:, None, None] * (Z.transpose(0, 2, 1) @ HZ)
