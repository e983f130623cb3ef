"""The MPC's symbolic residuals written by hand in numpy: ``g(phi, p, u) -> (r, dg/dphi, dg/du)``.

Same maths as the CasADi expressions of :mod:`standing <wbc_avoid.costs.standing>`,
:mod:`avoidance <wbc_avoid.costs.avoidance>` (CPS terms, paper and code forms, hard switch),
:mod:`contact_costs <wbc_avoid.costs.contact_costs>` and the MPC's effort term, including
CasADi's derivative conventions at ties (``fmax``/``fmin``: half to each argument; ``if_else``:
derivative of the taken branch). ``dg/dphi`` is returned per feature block (name -> nr x size).

:class:`NumpyResidual` evaluates such a g over the *same* features and chain rule as a
:class:`~wbc_avoid.costs.symbolic.SymbolicResidual`: members of a FeatureGroup are evaluated
together (first member at a point evaluates all, one product ``(dg/dphi) Phi`` over the written
rows, as the fused CasADi path); residuals using u take the per-residual path
(``Ru = dg/du + (dg/dphi) Phi_u``). :func:`numpy_residual` / :func:`numpy_terms` convert built
symbolic residuals / cost terms (the features, groups and parameters are shared, the obstacle
already set on the features is kept). The default path of the library is unchanged.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from . import CostConfigError
from .contact_costs import wrench_cone_matrix
from .cost_sum import CostTerm
from .features import Feature, FeatureGroup
from .residuals import OBSTACLE, Residual, ResidualData
from .skin_features import ObstacleFeature, set_features_obstacle
from .standing import (
    CAPTURE_TIME,
    FOOT_DISTANCE_EPS,
    SEGMENT_MARGIN,
    STANDING_HEIGHT_SCALE,
    STANDING_OFFSET,
    UPRIGHT_FOOT_SCALE,
    UPRIGHT_PELVIS_SCALE,
)
from .symbolic import SymbolicResidual

__all__ = ["NUMPY_TERM_NAMES", "numpy_g", "NumpyResidual", "numpy_residual", "numpy_terms"]

Blocks = dict[str, np.ndarray]
NumpyG = Callable[[Mapping[str, np.ndarray], Mapping[str, np.ndarray], "np.ndarray | None"], tuple[np.ndarray, Blocks, "np.ndarray | None"]]

_W_FLOOR = 1e-12  # as avoidance._W_FLOOR
_D_EPS2 = 1e-18
_D_MIN = 1e-6
_E3 = np.array([0.0, 0.0, 1.0])
_XY = np.eye(2, 3)  # picks x, y of a 3-vector


_EYES: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    """Shared read-only identity (n x n)."""
    e = _EYES.get(n)
    if e is None:
        e = _EYES[n] = np.eye(n)
        e.flags.writeable = False
    return e


def _dmax(a: float, b: float) -> tuple[float, float]:
    """d max(a, b) / d(a, b), CasADi's convention (0.5 each at a tie)."""
    return (1.0, 0.0) if a > b else (0.0, 1.0) if b > a else (0.5, 0.5)


# ------------------------------------------------------------------ standing
def _height(phi) -> tuple[float, dict[str, np.ndarray]]:
    """h [m] = torso z − mean sole z and dh/d(p_torso, p_left, p_right) (3 each)."""
    h = phi["p_torso"][2] - 0.5 * (phi["p_left"][2] + phi["p_right"][2])
    return float(h), {"p_torso": _E3, "p_left": -0.5 * _E3, "p_right": -0.5 * _E3}


def _standing(h: float) -> tuple[float, float]:
    """s(h) = h / sqrt(h² + 0.45²) − 0.4 and s'(h) [1/m]."""
    a2 = STANDING_HEIGHT_SCALE**2
    q = h * h + a2
    return h / np.sqrt(q) - STANDING_OFFSET, a2 / (q * np.sqrt(q))


def g_height(phi, p, u):
    """r = h − h_goal [m] (1)."""
    h, dh = _height(phi)
    return np.array([h - p["h_goal"][0]]), {k: v[None, :] for k, v in dh.items()}, None


def g_com_velocity(phi, p, u):
    """r = vcom_xy [m/s] (2)."""
    return phi["vcom"][:2].copy(), {"vcom": _XY}, None


def g_joint_velocity(phi, p, u):
    """r = v_joints [rad/s]."""
    return phi["v_joints"].copy(), {"v_joints": _eye(phi["v_joints"].size)}, None


def g_posture(phi, p, u):
    """r = q_joints − q_ref [rad]."""
    return phi["q_joints"] - p["q_ref"], {"q_joints": _eye(phi["q_joints"].size)}, None


def g_balance(phi, p, u):
    """r = s(h) (cp − P(cp)) [m] (2): capture point minus its projection on the shortened foot segment."""
    com, vcom, left, right = phi["com"][:2], phi["vcom"][:2], phi["p_left"][:2], phi["p_right"][:2]
    cp = com + CAPTURE_TIME * vcom
    delta = left - right
    dist = np.sqrt(delta @ delta + FOOT_DISTANCE_EPS**2)
    axis = delta / dist
    daxis = (np.eye(2) - np.outer(axis, axis)) / dist  # d axis / d delta
    hv = 0.5 * dist - SEGMENT_MARGIN
    half = max(hv, 0.0)
    dhalf = _dmax(hv, 0.0)[0] * 0.5 * axis  # d half / d delta
    centre = 0.5 * (left + right)
    w = cp - centre
    proj = float(w @ axis)
    dproj_dw = axis
    dproj_ddelta = daxis.T @ w
    # t = fmax(-half, fmin(half, proj))
    inner = min(half, proj)
    if half < proj:
        di_half, di_proj = 1.0, 0.0
    elif proj < half:
        di_half, di_proj = 0.0, 1.0
    else:
        di_half, di_proj = 0.5, 0.5
    a0, a1 = _dmax(-half, inner)
    t = max(-half, inner)
    dt_half, dt_proj = -a0 + a1 * di_half, a1 * di_proj
    dt_dw = dt_proj * dproj_dw
    dt_ddelta = dt_proj * dproj_ddelta + dt_half * dhalf
    e = w - t * axis
    de_dw = np.eye(2) - np.outer(axis, dt_dw)
    de_ddelta = -np.outer(axis, dt_ddelta) - t * daxis
    h, dh = _height(phi)
    s, ds = _standing(h)
    # w = cp - (left + right) / 2, delta = left - right
    de_dleft = -0.5 * de_dw + de_ddelta
    de_dright = -0.5 * de_dw - de_ddelta
    J = {
        "com": s * de_dw @ _XY,
        "vcom": (s * CAPTURE_TIME) * de_dw @ _XY,
        "p_torso": ds * np.outer(e, dh["p_torso"]),
        "p_left": s * de_dleft @ _XY + ds * np.outer(e, dh["p_left"]),
        "p_right": s * de_dright @ _XY + ds * np.outer(e, dh["p_right"]),
    }
    return s * e, J, None


def g_upright(phi, p, u):
    """r (8) = [z_torso,z − 1; 0.3 (z_pelvis,z − 1); 0.1 s(h) (z_left − e_z); 0.1 s(h) (z_right − e_z)]."""
    h, dh = _height(phi)
    s, ds = _standing(h)
    el, er = phi["z_left"] - _E3, phi["z_right"] - _E3
    k = UPRIGHT_FOOT_SCALE
    r = np.empty(8)
    r[0] = phi["z_torso"][2] - 1.0
    r[1] = UPRIGHT_PELVIS_SCALE * (phi["z_pelvis"][2] - 1.0)
    r[2:5] = k * s * el
    r[5:8] = k * s * er
    zt, zp, zl, zr = (np.zeros((8, 3)) for _ in range(4))
    zt[0, 2] = 1.0
    zp[1, 2] = UPRIGHT_PELVIS_SCALE
    zl[2:5] = k * s * np.eye(3)
    zr[5:8] = k * s * np.eye(3)
    de = np.zeros(8)
    de[2:5], de[5:8] = k * ds * el, k * ds * er
    J = {"z_torso": zt, "z_pelvis": zp, "z_left": zl, "z_right": zr}
    for name, d in dh.items():
        J[name] = np.outer(de, d)
    return r, J, None


def g_foot_velocity(phi, p, u):
    """r = s(h) (vcom_xy − ½ (v_left,xy + v_right,xy)) [m/s] (2)."""
    h, dh = _height(phi)
    s, ds = _standing(h)
    w = phi["vcom"][:2] - 0.5 * (phi["v_left"][:2] + phi["v_right"][:2])
    J = {"vcom": s * _XY, "v_left": -0.5 * s * _XY, "v_right": -0.5 * s * _XY}
    for name, d in dh.items():
        J[name] = ds * np.outer(w, d)
    return s * w, J, None


def g_control(phi, p, u):
    """r = u − u_ref [rad]; dg/du = I."""
    return u - p["u_ref"], {}, _eye(u.size)


# ----------------------------------------------------------------- avoidance
def _cps_reading(d: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(entries, d entries / d d, centroid weights, d weights / d d), hard switch at d <= r (elementwise)."""
    if cfg.smooth:
        raise CostConfigError("numpy CPS terms: only the hard-switch form (smooth=False)")
    r = cfg.sensing_range
    inside = d <= r
    floor = cfg.cps_min_distance
    if cfg.sensors == "cps_unnormalized" or cfg.cps_form == "code":
        dm = np.maximum(d, floor)
        if cfg.cps_inside == "linear":  # tangent continuation below the floor: slope -1/floor^2 there
            z = np.where(d < floor, (2.0 * floor - d) / floor**2, 1.0 / dm)
            dz = -1.0 / (dm * dm)
        else:
            dz = np.where(d > floor, 1.0, np.where(d < floor, 0.0, 0.5))  # d max(d, floor) / d d
            z = 1.0 / dm
            dz = -dz / (dm * dm)
        if cfg.sensors == "cps_unnormalized":
            entry, dentry = z, dz
        else:
            entry, dentry = 1.0 - r * z, -r * dz
        weight, dweight = z, dz
    else:
        entry = 1.0 - d / r
        dentry = np.full(d.shape, -1.0 / r)
        weight, dweight = entry, dentry
    return (np.where(inside, entry, 0.0), np.where(inside, dentry, 0.0), np.where(inside, weight, 0.0), np.where(inside, dweight, 0.0))


def cps_proximity(cfg) -> NumpyG:
    """g of ``cps_proximity``: c_i (63, dimensionless) from the site-to-surface distances d [m]."""

    def g(phi, p, u):
        entry, dentry, _, _ = _cps_reading(phi["d"], cfg)
        return entry, {"d": np.diag(dentry)}, None

    return g


def cps_com_offset(cfg) -> NumpyG:
    """g of ``cps_com_offset`` (Eq. 6, 2) [m]: (d − d_des) (com_xy − p_est) / d, p_est the reading-weighted site centroid (xy)."""

    def g(phi, p, u):
        d = phi["d"]
        n = d.size
        _, _, w, dw = _cps_reading(d, cfg)
        pts = phi["p"].reshape(n, 3)[:, :2]
        total = float(w.sum())
        W = max(total, _W_FLOOR)  # noqa: N806
        dW = _dmax(total, _W_FLOOR)[0]  # noqa: N806
        est = (pts.T @ w) / W
        delta = phi["com"][:2] - est
        dd = float(np.sqrt(delta @ delta + _D_EPS2))
        D = max(dd, _D_MIN)  # noqa: N806
        dD = _dmax(dd, _D_MIN)[0]  # noqa: N806
        c = (dd - cfg.d_des) * delta / D
        zero = {"d": np.zeros((2, n)), "p": np.zeros((2, 3 * n)), "com": np.zeros((2, 3))}
        if not total > 0.0:
            return np.zeros(2), zero, None
        ddd = delta / dd  # d dd / d delta
        dc = np.outer(delta, ddd) / D + (dd - cfg.d_des) / D * np.eye(2) - (dd - cfg.d_des) * dD * np.outer(delta, ddd) / (D * D)
        # d est / d w_i = P_i / W - est dW / W, d est / d P_i = w_i / W (x, y)
        dest_dw = (pts.T - dW * est[:, None]) / W  # (2, n)
        jd = -dc @ dest_dw * dw  # (2, n)
        jp = np.zeros((2, n, 3))
        jp[:, :, :2] = -(dc[:, None, :] * (w / W)[None, :, None])
        return c, {"d": jd, "p": jp.reshape(2, 3 * n), "com": dc @ _XY}, None

    return g


# ----------------------------------------------------------- effort, contact
def g_effort(phi, p, u):
    """r = (kp (u − qj) − kd vj) / tau_max (dimensionless fraction of the torque limit)."""
    kp, kd, tau = p["kp"], p["kd"], p["tau_max"]
    r = (kp * (u - phi["qj"]) - kd * phi["vj"]) / tau
    n = r.size
    a, b = np.broadcast_to(kp / tau, (n,)), np.broadcast_to(kd / tau, (n,))
    return r, {"qj": np.diag(-a), "vj": np.diag(-b)}, np.diag(a)


def wrench_cone(ncontacts: int, yaw: bool) -> NumpyG:
    """g of :class:`~wbc_avoid.costs.contact_costs.ContactWrenchCone`: (A w − b) / force_scale, per contact."""
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def g(phi, p, u):
        key = b"".join(p[k].tobytes() for k in ("mu", "half_length", "half_width", "f_min", "force_scale"))
        ab = cache.get(key)
        if ab is None:
            A, b = wrench_cone_matrix(float(p["mu"][0]), float(p["half_length"][0]), float(p["half_width"][0]), float(p["f_min"][0]), yaw)  # noqa: N806
            scale = float(p["force_scale"][0])
            eye = np.eye(ncontacts)
            ab = cache[key] = (np.kron(eye, A) / scale, np.tile(b, ncontacts) / scale)
        J, b = ab  # noqa: N806
        return J @ phi["w"] - b, {"w": J}, None

    return g


# ------------------------------------------------------------------ residual
class _NumpyGroup:
    """Grouped evaluation of the NumpyResiduals over one FeatureGroup (module docstring)."""

    def __init__(self, group: FeatureGroup) -> None:
        self.group = group
        self.members: list[NumpyResidual] = []
        self.nr = 0
        self.nv = group.nv
        self.ranges = [np.arange(s.start, s.stop) for s in group._slices]
        self.gated = any(getattr(f, "active_rows", None) is not None for f in group.features)

    def add(self, res: NumpyResidual) -> None:
        res._rows = slice(self.nr, self.nr + res.nr)
        res._blocks = [(f.name, self.group.rows(f)) for f in res.features]
        self.members.append(res)
        self.nr += res.nr

    def data(self, pin_data, x, u) -> _NumpyGroupData:
        """This group's numpy buffers on ``pin_data`` with r (and dg/dphi) at x."""
        gd = self.group.values(pin_data, x, u)
        store = getattr(pin_data, "_wbc_numpy_groups", None)
        if store is None:
            store = {}
            pin_data._wbc_numpy_groups = store
        nd = store.get(self)
        if nd is None or nd.nr != self.nr:
            nd = store[self] = _NumpyGroupData(self)
        if nd.x is not gd.x or nd.stamp != gd.stamp:
            phi = gd.phi
            for m in self.members:
                r, J, _ = m.g({n: phi[s] for n, s in m._blocks}, m.p, None)
                nd.r[m._rows] = r
                for n, s in m._blocks:
                    if n in J:
                        nd.Jt[s, m._rows] = J[n].T
            nd.x, nd.stamp, nd.has_rx = gd.x, gd.stamp, False
        return nd

    def derivatives(self, pin_data, x, u) -> _NumpyGroupData:
        nd = self.data(pin_data, x, u)
        if not nd.has_rx:
            gj = self.group.jacobians(pin_data, x, u)
            nv = self.nv
            if self.gated:
                idx = np.concatenate([r if a is None else r[0] + a for r, a in zip(self.ranges, gj.active, strict=True)])
                Jt, Phi = nd.Jt[idx], gj.Phi[idx]  # noqa: N806
            else:
                Jt, Phi = nd.Jt, gj.Phi  # noqa: N806
            if self.group.uses_v:
                np.matmul(Jt.T, Phi, out=nd.Rx)
            else:
                np.matmul(Jt.T, Phi[:, :nv], out=nd.Rx[:, :nv])
            nd.has_rx = True
        return nd


class _NumpyGroupData:
    __slots__ = ("nr", "x", "stamp", "has_rx", "r", "Jt", "Rx")

    def __init__(self, ng: _NumpyGroup) -> None:
        self.nr = ng.nr
        self.x: bytes | None = None
        self.stamp = -1
        self.has_rx = False
        self.r = np.zeros(ng.nr)
        self.Jt = np.zeros((ng.group.nphi, ng.nr))
        ndx = ng.members[0].ndx if ng.members else 2 * ng.nv
        self.Rx = np.zeros((ng.nr, ndx))


_GROUPS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


_READS_OBSTACLE = MappingProxyType({OBSTACLE: 3})


class NumpyResidual(Residual):
    """``r = g(phi, p, u)`` with a hand-written numpy g (module docstring); same features and chain rule as SymbolicResidual.

    Args:
        name: residual name.
        features: the features phi is stacked from.
        g: phi blocks, parameter blocks, u -> (r, dg/dphi blocks, dg/du or None).
        params: parameter name -> value (copied).
        ndx, nu: knot sizes.
        uses_u: g takes u.
        group: FeatureGroup holding every feature (grouped evaluation; not with u).
    """

    def __init__(
        self,
        name: str,
        features: Sequence[Feature],
        g: NumpyG,
        params: Mapping[str, np.ndarray] | None,
        ndx: int,
        nu: int,
        *,
        uses_u: bool = False,
        group: FeatureGroup | None = None,
    ) -> None:
        self.name = name
        self.g = g
        self.features = tuple(features)
        self._expr_u = bool(uses_u)
        self.uses_u = self._expr_u or any(f.uses_u for f in self.features)
        self.uses_x = bool(self.features)
        self.uses_v = any(f.uses_v for f in self.features)
        self.p = {k: np.atleast_1d(np.array(v, dtype=float)).ravel() for k, v in (params or {}).items()}
        self._slices, off = [], 0
        for f in self.features:
            self._slices.append((f, slice(off, off + f.size)))
            off += f.size
        self.nphi = off
        self._phi = np.zeros(off)
        self._Phi = np.zeros((off, ndx))
        self._Phi_u = np.zeros((off, nu))
        r, _, _ = g(self._blocks_of(np.ones(off)), self.p, np.zeros(nu) if self._expr_u else None)
        super().__init__(np.asarray(r).size, ndx, nu)
        self._reads_obstacle = "p_obs" in self.p or any(isinstance(f, ObstacleFeature) for f in self.features)
        self._group = None
        if group is not None and not self.uses_u and self.features:
            ng = _GROUPS.get(group)
            if ng is None:
                ng = _GROUPS[group] = _NumpyGroup(group)
            ng.add(self)
            self._group = ng

    def _blocks_of(self, phi: np.ndarray) -> dict[str, np.ndarray]:
        return {f.name: phi[s] for f, s in self._slices}

    def set_param(self, key: str, value) -> None:
        """Change a parameter in place (same size)."""
        if key not in self.p:
            raise CostConfigError(f"{self.name}: unknown parameter {key!r}; known: {sorted(self.p)}")
        self.p[key][:] = np.atleast_1d(np.asarray(value, dtype=float)).ravel()
        if self._group is not None:
            self._group.group.invalidate()

    @property
    def knot_parameters(self) -> Mapping[str, int]:
        """The obstacle centre where a feature or the expression reads it, else none."""
        return _READS_OBSTACLE if self._reads_obstacle else MappingProxyType({})

    def _set_knot_parameter(self, name: str, p_obs: np.ndarray) -> None:
        """The :data:`~wbc_avoid.costs.residuals.OBSTACLE` centre [m] predicted at this knot
        (where the residual reads it), set on every obstacle feature (and ``p_obs``)."""
        set_features_obstacle(self.features, p_obs)
        if "p_obs" in self.p:
            self.set_param("p_obs", p_obs)  # invalidates the group
        elif self._group is not None:
            self._group.group.invalidate()

    def create_data(self) -> ResidualData:
        return ResidualData(self.nr, self.ndx, self.nu)

    def _values(self, pin_data, x):
        for f, s in self._slices:
            f.value(pin_data, x, self._phi[s])
        return self._blocks_of(self._phi)

    def calc(self, rdata: ResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        if self._group is not None:
            nd = self._group.data(pin_data, x, u)
            np.copyto(rdata.r, nd.r[self._rows])
            return
        r, _, _ = self.g(self._values(pin_data, x), self.p, u)
        rdata.r[:] = r

    def calc_diff(self, rdata: ResidualData, x: np.ndarray, u: np.ndarray | None, pin_data: pin.Data | None) -> None:
        if self._group is not None:
            nd = self._group.derivatives(pin_data, x, u)
            np.copyto(rdata.Rx, nd.Rx[self._rows])
            return
        _, J, Ju = self.g(self._values(pin_data, x), self.p, u)
        Rx, Ru = rdata.Rx, rdata.Ru  # noqa: N806
        first = True
        for f, s in self._slices:
            if f.name not in J:
                continue
            Phi = self._Phi[s]  # noqa: N806
            f.jacobian(pin_data, x, Phi)
            if first:
                np.matmul(J[f.name], Phi, out=Rx)
            else:
                Rx += J[f.name] @ Phi
            first = False
            if u is not None and f.uses_u:
                f.jacobian_u(pin_data, x, self._Phi_u[s])
        if first and self.features:
            Rx.fill(0.0)
        if self.uses_u and u is not None:
            self._finish_ru(Ru, J, Ju)

    def _finish_ru(self, Ru: np.ndarray, J: Blocks, Ju: np.ndarray | None) -> None:  # noqa: N803
        """Ru = dg/du + sum over features using u of (dg/dphi) Phi_u."""
        if Ju is not None:
            Ru[:] = Ju
        else:
            Ru.fill(0.0)
        for f, s in self._slices:
            if f.uses_u and f.name in J:
                Ru += J[f.name] @ self._Phi_u[s]


# ---------------------------------------------------------------- converters
NUMPY_TERM_NAMES = (
    "standing_height", "standing_com_velocity", "standing_joint_velocity", "standing_balance", "standing_upright",
    "standing_posture", "standing_foot_velocity", "standing_control", "effort", "cps_proximity", "cps_com_offset",
    "contact_wrench_cone*",
)  # fmt: skip
"""Symbolic residual names with a numpy g (CPS terms: hard-switch forms; ``*``: any suffix)."""


def numpy_g(res: SymbolicResidual) -> NumpyG | None:
    """The numpy g of a symbolic residual of the library (None: no numpy version)."""
    name = res.name
    simple = {
        "standing_height": g_height,
        "standing_com_velocity": g_com_velocity,
        "standing_joint_velocity": g_joint_velocity,
        "standing_balance": g_balance,
        "standing_upright": g_upright,
        "standing_posture": g_posture,
        "standing_foot_velocity": g_foot_velocity,
        "standing_control": g_control,
        "effort": g_effort,
    }
    if name in simple:
        return simple[name]
    if name in ("cps_proximity", "cps_com_offset"):
        cfg = res._key[0][1] if res._key is not None else None
        if cfg is None or cfg.smooth:
            return None
        return (cps_proximity if name == "cps_proximity" else cps_com_offset)(cfg)
    if name.startswith("contact_wrench_cone"):
        return wrench_cone(len(res.frame_ids), res.yaw)
    return None


def numpy_residual(res: SymbolicResidual) -> NumpyResidual | None:
    """A NumpyResidual over the same features (and group) as ``res``; None when the term has no numpy version."""
    g = numpy_g(res)
    if g is None:
        return None
    params = {k: res.params[s].copy() for k, s in res._param_slices.items()}
    return NumpyResidual(res.name, res.features, g, params, res.ndx, res.nu, uses_u=res._expr_u, group=res.group)


def numpy_terms(terms: Sequence[CostTerm]) -> list[CostTerm]:
    """The same terms with numpy residuals where available (others unchanged); build the data after converting."""
    out = []
    for t in terms:
        res = numpy_residual(t.residual) if isinstance(t.residual, SymbolicResidual) else None
        out.append(t if res is None else CostTerm(t.name, res, t.norm, t.weight, t.active))
    return out
