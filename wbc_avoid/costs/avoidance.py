"""The skin avoidance cost terms of the reference MPC (paper Sec. III-E, Eq. 5-6, Table V).

Four terms, each a :class:`~wbc_avoid.costs.symbolic.SymbolicResidual` over
:mod:`skin features <wbc_avoid.costs.skin_features>` (the obstacle position
predicted at the knot is the knot parameter :data:`~wbc_avoid.costs.residuals.OBSTACLE`):

``cps_proximity`` (63 entries, quadratic norm)
    With d_i the site-to-obstacle-surface distance and r = r_max:

    * ``cps_form="paper"`` (Eq. 5): ``c_i = 1 - d_i / r`` for ``d_i <= r``, else 0;
    * ``cps_form="code"`` (reference task code): ``c_i = 1 - r z_i`` for
      ``d_i <= r``, else 0, with ``z_i = 1 / max(0.01, d_i)``;
    * ``sensors="cps_unnormalized"``: the raw reading ``c_i = z_i`` in range, else 0.

    Below the 1 cm floor the task code's reading is flat (``cps_inside="floor"``): a
    site predicted inside the obstacle then has no gradient out of it. The default
    ``cps_inside="linear"`` continues z along its tangent there,
    ``z = (2 f - d) / f^2`` for ``d < f`` (f the floor; value and slope continuous), so a
    predicted penetration costs more the deeper it is. Only the forms that use z (code,
    unnormalized) are affected.

``cps_com_offset`` (2, smooth abs p = 0.1), Eq. 6
    ``c = (d - d_des) (p_com - p_est) / d`` in the xy plane, d = ‖p_com - p_est‖,
    p_est = Σ w_i p_i / Σ w_i over the CPS sites (xy). Weights ("reading-weighted
    centroid"): the sensor's own proximity reading, i.e. ``1 - d_i / r`` for
    the paper form and the capacitance ``z_i`` for the code form and the
    unnormalized configuration (``1 - r z_i`` is negative). Zero when no sensor
    is in range. Numerically safe: Σ w is floored at 1e-12 before the division
    (the result is then switched to 0), d is evaluated as sqrt(Δ·Δ + 1e-18) and
    the direction as Δ / max(d, 1e-6), so no value or derivative is ever
    inf/nan, and all are exact for d >= 1e-6 m.

``tof_proximity`` (58 entries, quadratic)
    ``1 - range_i / r`` when ``0 < range_i < r``, else 0; range_i is the nearest
    zone depth of sensor i's 8x8 image (:class:`~wbc_avoid.costs.skin_features.ToFRanges`,
    no hit = r). A sensor inside the predicted sphere reads its signed surface
    distance (``tof_inside="signed"``, default; the entry is then ``1 - range_i / r >= 1``)
    instead of no hit (``"none"``, the task code, where a predicted collision costs nothing).

``tof_com_offset`` (2, smooth abs p = 0.1)
    Eq. 6 with p_est the weighted centroid of the estimated hit points
    ``h_i = p_i + range_i a_i`` (a_i the sensor's viewing axis, its site z-axis),
    weights ``1 / max(0.1, range_i)`` over the active sensors (0 < range < r).
    The reference text ("along the weighted mean of active viewing
    directions") is ambiguous; hit points along the boresight are the
    "weighted centroid of active sensor detections" of the paper, with the
    reference's weights.

Weights (Table V; code values in parentheses): CPS proximity 200 (2), CPS CoM
offset 100 (1), ToF proximity 100 (100), ToF CoM offset 50 (50). With
``sensors="cps+tof"`` all four terms are used and the CPS terms weigh twice the
ToF ones: Table V already does so; with ``weights="code"`` the ToF terms get
half the CPS code weights (1 and 0.5).

Smooth variants (``smooth=True``; the paper's form is the default). Eq. 5 is
only once differentiable at the range edge (its Gauss-Newton Hessian jumps),
the raw reading and Eq. 6 jump when a sensor switches on, and ToF ranges jump
when the obstacle leaves a zone. With ``smooth=True``, with w = smooth_width:

* every proximity entry and every centroid weight is multiplied by the edge
  gate ``g(s) = S(clip((r - s) / w, 0, 1))``, ``S(t) = 3t² - 2t³`` (C¹, equal
  to 1 for s <= r - w and 0 for s >= r, s the distance or range): entries are
  the paper's for s <= r - w and vanish smoothly at the edge;
* Eq. 6 is multiplied by ``S(clip(W / W_ref, 0, 1))``, W = Σ w_i and W_ref the
  weight of one sensor at the inner edge r - w of the gate, so the offset
  grows from zero as the first sensor switches on;
* the ToF range is replaced by a cone model without zone jumps: the
  site-to-surface distance ``s_i = ‖p_obs - p_i‖ - R``, multiplied by a
  field-of-view gate ``S(clip((cos θ_i - cos(fov/2 + β_i)) / tof_fov_width, 0, 1))``
  (θ_i the angle between the viewing axis and the obstacle centre, β_i the
  sphere's angular radius asin(R / ‖p_obs - p_i‖)). The hit point is
  ``p_i + s_i a_i``. It uses the obstacle position parameter ``p_obs`` directly.

The CPS floor ``max(0.01, d)`` of the code form stays a hard max (deep
contact only).

Skin faults (``faults=True``; :class:`~wbc_avoid.perturbation.SkinFaults`, set per episode with
:func:`set_skin_faults`): the terms take per-site parameters, exact (no fault) until set.
``cps_offset`` o_i (units of the reading at the range edge, 1 / r) adds to the capacitance
reading 1 / d_i, and the CPS terms read the distance the nominal model gives for the faulty
reading, ``d_i / (1 + o_i d_i / r)`` (no reading where it is <= 0); ``tof_error`` e_i moves each
ToF range (or, smooth, its surface distance) by e_i times the VL53L5CX accuracy at that range
(:func:`~wbc_avoid.perturbation.tof_sigma`; a ToF without a hit keeps none); ``cps_alive`` and
``tof_alive`` (0 or 1) multiply every entry and centroid weight of their sites, so a dead site
reads zero. The features are then evaluated out to :func:`fault_model_range` (1.5 r + 0.05 m),
not r, so that a site whose faulty reading falls in range from beyond r is read, with its
Jacobian. ``faults=False`` (default) builds the expressions without them.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import casadi as ca
import numpy as np

from ..errors import finite_number
from ..perturbation import SkinFaults, tof_sigma
from ..robot import Robot
from ..sensors.tof import MAX_RANGE
from . import CostConfigError
from .cost_sum import CostTerm
from .features import CenterOfMass, Feature, FeatureGroup
from .norms import Norm, NormKind
from .residuals import OBSTACLE
from .skin_features import (
    FAR_AWAY,
    CPSDistances,
    ObstacleFeature,
    SiteAxes,
    SitePositions,
    SkinKinematics,
    ToFRanges,
    set_features_obstacle,
)
from .symbolic import SymbolicResidual

__all__ = [
    "SENSOR_SETS",
    "TERM_NAMES",
    "AvoidanceConfig",
    "ObstacleResidual",
    "avoidance_terms",
    "fault_model_range",
    "set_skin_faults",
]

SENSOR_SETS = ("cps", "tof", "cps+tof", "cps_unnormalized")
TERM_NAMES = ("cps_proximity", "cps_com_offset", "tof_proximity", "tof_com_offset")

_WEIGHTS = {
    "paper": {"cps_proximity": 200.0, "cps_com_offset": 100.0, "tof_proximity": 100.0, "tof_com_offset": 50.0},
    "code": {"cps_proximity": 2.0, "cps_com_offset": 1.0, "tof_proximity": 100.0, "tof_com_offset": 50.0},
}

FAR_AWAY_DISTANCE = 1e3  # [m] the distance a CPS site without a reading reads (skin faults)
FAULT_RANGE_FACTOR, FAULT_RANGE_EXTRA = 1.5, 0.05
"""With skin faults the skin features are evaluated out to ``1.5 r + 0.05 m`` (:func:`fault_model_range`)."""


def fault_model_range(sensing_range: float) -> float:
    """Distance [m] out to which the skin features are evaluated when the terms take skin faults.

    A faulty site can read in range from beyond the sensing range r: a CPS offset o > 0 from
    d <= r / (1 - o), a ToF error e < 0 (in datasheet accuracies) from d (1 + 0.05 e) < r. The
    features (distances, ToF ranges and their Jacobian rows) are therefore computed out to
    ``1.5 r + 0.05`` m instead of r: at r = 0.25 m that covers CPS offsets up to 0.41 (the
    coupling rows' largest are about 0.24) and ToF errors down to -8 accuracies. What reads in
    range is still decided on the faulty reading against r; with no fault the values and
    Jacobians of the terms are those of the nominal ones, bit for bit (tested).
    """
    return FAULT_RANGE_FACTOR * float(sensing_range) + FAULT_RANGE_EXTRA


_W_FLOOR = 1e-12  # floor of the sum of centroid weights before dividing
_D_EPS2 = 1e-18  # inside the sqrt of the CoM distance (finite gradient at 0)
_D_MIN = 1e-6  # floor of the CoM distance in the direction's denominator [m]


@dataclass(frozen=True)
class AvoidanceConfig:
    """Configuration of the avoidance terms.

    Attributes:
        sensors: "cps", "tof", "cps+tof" or "cps_unnormalized".
        sensing_range: r_max [m] (> 0; ToF ranges are capped at 4 m by the hardware).
        weights: "paper" (Table V) or "code" (the reference task file).
        cps_form: "paper" (Eq. 5, 1 - d/r) or "code" (1 - r z); ignored for "cps_unnormalized".
        smooth: use the smooth variants (module docstring); default False = the paper's form.
        smooth_width: w [m] of the edge gate, in (0, sensing_range]; None = 0.2 sensing_range.
        d_des: desired CoM-to-obstacle distance of Eq. 6 [m].
        com_norm_p: parameter p of the smooth-abs norm (id 6) of the CoM offset terms.
        cps_min_distance: floor of d in the capacitance z = 1 / max(floor, d) [m].
        cps_inside: z below that floor: "linear" (default) its tangent continuation
            (2 floor - d) / floor^2, growing with the penetration; "floor" the task code's
            constant 1 / floor (no gradient for a predicted penetration).
        tof_weight_floor: floor of the range in the ToF centroid weights 1 / max(floor, range) [m].
        tof_fov_width: width of the smooth ToF field-of-view gate, in cosine units (smooth only).
        tof_resolution, tof_fov: ToF zones per side and field of view [rad].
        tof_inside: what a ToF sensor inside the obstacle sphere (a predicted collision) reads:
            "signed" (default) its signed surface distance (<= 0, so its entry is >= 1 and grows
            with the penetration), "none" no hit (entry 0: a predicted collision would cost less
            than a near miss). See :class:`~wbc_avoid.costs.skin_features.ToFRanges`.
        faults: build per-site skin-fault parameters into the terms (module docstring;
            :func:`set_skin_faults`); False (default): the nominal expressions.
    """

    sensors: str = "cps"
    sensing_range: float = 0.25
    weights: str = "paper"
    cps_form: str = "paper"
    smooth: bool = False
    smooth_width: float | None = None
    d_des: float = 0.2
    com_norm_p: float = 0.1
    cps_min_distance: float = 0.01
    tof_weight_floor: float = 0.1
    tof_fov_width: float = 0.1
    tof_resolution: int = 8
    tof_fov: float = float(np.deg2rad(45.0))
    tof_inside: str = "signed"
    cps_inside: str = "linear"
    faults: bool = False

    def __post_init__(self) -> None:
        if self.sensors not in SENSOR_SETS:
            raise CostConfigError(f"AvoidanceConfig: unknown sensor set sensors={self.sensors!r}; known: {SENSOR_SETS}")
        if self.weights not in _WEIGHTS:
            raise CostConfigError(f"AvoidanceConfig: unknown weights={self.weights!r}; known: {tuple(_WEIGHTS)}")
        if self.cps_form not in ("paper", "code"):
            raise CostConfigError(f"AvoidanceConfig: unknown cps_form={self.cps_form!r}; known: ('paper', 'code')")
        if not _positive(self.sensing_range):
            raise CostConfigError(f"AvoidanceConfig: sensing_range must be a positive finite distance in m, got {self.sensing_range!r}")
        if self.smooth_width is not None and not (_positive(self.smooth_width) and self.smooth_width <= self.sensing_range):
            raise CostConfigError(
                f"AvoidanceConfig: smooth_width must be in (0, sensing_range={self.sensing_range}] m, got {self.smooth_width!r}"
            )
        for name in ("d_des", "com_norm_p", "cps_min_distance", "tof_weight_floor", "tof_fov_width", "tof_fov"):
            if not _positive(getattr(self, name)):
                raise CostConfigError(f"AvoidanceConfig: {name} must be positive and finite, got {getattr(self, name)!r}")
        if not 0 < self.tof_fov < np.pi:
            raise CostConfigError(f"AvoidanceConfig: tof_fov must be in (0, pi) rad, got {self.tof_fov!r}")
        if self.tof_inside not in ("signed", "none"):
            raise CostConfigError(f"AvoidanceConfig: tof_inside must be 'signed' or 'none', got {self.tof_inside!r}")
        if self.cps_inside not in ("linear", "floor"):
            raise CostConfigError(f"AvoidanceConfig: cps_inside must be 'linear' or 'floor', got {self.cps_inside!r}")
        if not isinstance(self.faults, bool):
            raise CostConfigError(f"AvoidanceConfig: faults must be True or False, got {self.faults!r}")
        if int(self.tof_resolution) != self.tof_resolution or self.tof_resolution < 1:
            raise CostConfigError(f"AvoidanceConfig: tof_resolution must be an integer >= 1, got {self.tof_resolution!r}")

    @property
    def width(self) -> float:
        """Edge-gate width w [m] of the smooth variants."""
        return 0.2 * self.sensing_range if self.smooth_width is None else float(self.smooth_width)

    @property
    def uses_cps(self) -> bool:
        return self.sensors in ("cps", "cps+tof", "cps_unnormalized")

    @property
    def uses_tof(self) -> bool:
        return self.sensors in ("tof", "cps+tof")

    @property
    def term_names(self) -> tuple[str, ...]:
        """Names of the terms this configuration uses, in order."""
        return (TERM_NAMES[:2] if self.uses_cps else ()) + (TERM_NAMES[2:] if self.uses_tof else ())

    def term_weights(self) -> dict[str, float]:
        """Weight of every term used (Table V or the code's values; CPS = 2 x ToF with both)."""
        table = dict(_WEIGHTS[self.weights])
        if self.sensors == "cps+tof":
            table["tof_proximity"] = 0.5 * table["cps_proximity"]
            table["tof_com_offset"] = 0.5 * table["cps_com_offset"]
        return {name: table[name] for name in self.term_names}


def _positive(value) -> bool:
    return finite_number(value) and value > 0


class ObstacleResidual(SymbolicResidual):
    """A symbolic residual whose features (and optional parameter ``p_obs``) follow the obstacle position.

    Its features must not depend on the velocity (true of the skin features and the CoM).
    """

    def __init__(
        self, name, features, expression, params, ndx, nu, *, compile: bool = False, group=None, cache_key=None, fuse: bool | None = None
    ) -> None:
        super().__init__(name, features, expression, params, ndx, nu, compile=compile, group=group, cache_key=cache_key, fuse=fuse)
        if any(f.uses_v for f in self.features):
            raise CostConfigError(f"{name}: ObstacleResidual features must not depend on the velocity")
        self._nv = self.features[0].nv

    knot_parameters = MappingProxyType({OBSTACLE: 3})

    def _set_knot_parameter(self, name: str, p_obs: np.ndarray) -> None:
        """The :data:`~wbc_avoid.costs.residuals.OBSTACLE` centre [m] predicted at this knot, set
        on every obstacle feature (and the expression's ``p_obs``)."""
        set_features_obstacle(self.features, p_obs)
        if "p_obs" in self._param_slices:
            self.set_param("p_obs", p_obs)  # invalidates the group
        elif self.group is not None:
            self.group.invalidate()  # the features' values changed

    def calc_diff(self, rdata, x, u, pin_data) -> None:
        """As :meth:`SymbolicResidual.calc_diff`, multiplying only the Jacobian rows the features wrote.

        Skin features leave the rows of sensors far from the obstacle zero
        (:meth:`ObstacleFeature.active_rows`), and none of these features
        depends on v: ``Rx[:, :nv] = J[:, rows] Phi[rows, :nv]`` is the same
        product as ``J Phi`` at a fraction of the cost. The fused path does the same
        product for all members of the group at once.
        """
        if self._fusable:
            self._calc_diff_fused(rdata, x, u, pin_data)
            return
        rows = []
        gd = self._jacobians(rdata, x, pin_data)
        for k, (f, s) in enumerate(zip(self.features, self._feature_slices, strict=True)):
            if isinstance(f, ObstacleFeature):
                active = f.active_rows() if gd is None else gd.active[self._group_feature[k]]
                rows.append(s.start + active)
            else:
                rows.append(np.arange(s.start, s.stop))
        idx = np.concatenate(rows)
        nv = self._nv
        # row gathers of the C-ordered J^T and Phi (a column gather of the transposed view is slower)
        np.matmul(rdata._Jt[idx].T, rdata._Phi[idx, :nv], out=rdata.Rx[:, :nv])


_FAULT_PARAMS = {"cps": ("cps_offset", "cps_alive"), "tof": ("tof_error", "tof_alive")}


def set_skin_faults(terms: Iterable[CostTerm], faults: SkinFaults) -> None:
    """Set the skin faults of an episode on every avoidance term of a knot built with
    ``AvoidanceConfig(faults=True)`` (others are skipped)."""
    if not isinstance(faults, SkinFaults):
        raise CostConfigError(f"set_skin_faults: faults must be SkinFaults, got {type(faults).__name__}")
    for term in terms:
        res = term.residual
        if not isinstance(res, ObstacleResidual):
            continue
        for names in _FAULT_PARAMS.values():
            for name in names:
                if name in res._param_slices:
                    value = getattr(faults, name)
                    if value.size != res._param_slices[name].stop - res._param_slices[name].start:
                        raise CostConfigError(f"set_skin_faults: {name} has {value.size} sites, {res.name} has another count")
                    res.set_param(name, value)


# ---------------------------------------------------------------- expressions
def _smoothstep(t):
    t = ca.fmin(ca.fmax(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def _edge_gate(s, r: float, w: float):
    """1 for s <= r - w, 0 for s >= r, C¹ in between."""
    return _smoothstep((r - s) / w)


def _com_offset(weights, points_xy, com, d_des: float, presence_ref: float | None):
    """Eq. 6 from centroid weights (n), points (n x 2) and the CoM (3); presence_ref=None = the hard switch."""
    total = ca.sum1(weights)
    est = ca.mtimes(points_xy.T, weights) / ca.fmax(total, _W_FLOOR)
    delta = com[:2] - est
    d = ca.sqrt(ca.dot(delta, delta) + _D_EPS2)
    c = (d - d_des) * delta / ca.fmax(d, _D_MIN)
    if presence_ref is None:
        return ca.if_else(total > 0.0, c, ca.SX.zeros(2))
    return c * _smoothstep(total / presence_ref)


def _rows(block, n: int, cols: int = 3):
    """(n*cols) stacked vectors -> n x cols matrix."""
    return ca.reshape(block, cols, n).T


def _cps_reading(d, cfg: AvoidanceConfig):
    """(proximity entries, centroid weights, weight of one sensor at the gate's inner edge)."""
    r, w = cfg.sensing_range, cfg.width
    f = cfg.cps_min_distance
    z = 1.0 / ca.fmax(d, f)
    if cfg.cps_inside == "linear":
        z = ca.if_else(d <= f, (2.0 * f - d) / (f * f), z)  # <=: the slope at the tie is the C1 one
    if cfg.sensors == "cps_unnormalized":
        entry, weight, ref = z, z, 1.0 / max(cfg.cps_min_distance, r - w)
    elif cfg.cps_form == "code":
        entry, weight, ref = 1.0 - r * z, z, 1.0 / max(cfg.cps_min_distance, r - w)
    else:
        entry = 1.0 - d / r
        weight, ref = entry, w / r
    if cfg.smooth:
        gate = _edge_gate(d, r, w)
        return entry * gate, weight * gate, ref
    inside = d <= r
    zero = ca.SX.zeros(d.shape)
    return ca.if_else(inside, entry, zero), ca.if_else(inside, weight, zero), None


def _cps_faulted(d, p, cfg: AvoidanceConfig):
    """The distance the CPS terms read under the skin faults (module docstring); d itself without them."""
    if not cfg.faults:
        return d
    den = 1.0 + p["cps_offset"] * d / cfg.sensing_range
    return ca.if_else(den > 1e-9, d / ca.fmax(den, 1e-9), FAR_AWAY_DISTANCE)


def _alive(values, p, name: str, cfg: AvoidanceConfig):
    """``values`` with the dead sites' entries zero (unchanged without faults)."""
    return [v * p[name] for v in values] if cfg.faults else list(values)


def _tof_faulted(rng, p, cfg: AvoidanceConfig, hit=None):
    """ToF ranges (or surface distances) moved by the episode's errors; ``hit``: where a range counts."""
    if not cfg.faults:
        return rng
    moved = rng + p["tof_error"] * tof_sigma(ca.fmax(rng, 0.0))
    return moved if hit is None else ca.if_else(hit, moved, rng)


def _tof_cone(pos, axes, p_obs, cfg: AvoidanceConfig, radius: float, fault=None):
    """Smooth ToF: (surface distance s, gate) per sensor, from positions and axes (n x 3);
    ``fault(s)``: the surface distance the faulty sensor reads, which the range gate then sees."""
    n = pos.shape[0]
    rel = ca.repmat(p_obs.T, n, 1) - pos  # n x 3
    dist = ca.sqrt(ca.sum2(rel * rel) + _D_EPS2)
    s = dist - radius
    if fault is not None:
        s = fault(s)
    cos_theta = ca.sum2(axes * rel) / ca.fmax(dist, _D_MIN)
    sin_beta = ca.fmin(radius / ca.fmax(dist, _D_MIN), 1.0)
    cos_beta = ca.sqrt(ca.fmax(1.0 - sin_beta * sin_beta, 1e-12))
    half = 0.5 * cfg.tof_fov
    cos_edge = np.cos(half) * cos_beta - np.sin(half) * sin_beta
    gate = _edge_gate(s, cfg.sensing_range, cfg.width) * _smoothstep((cos_theta - cos_edge) / cfg.tof_fov_width)
    return s, gate


# ---------------------------------------------------------------- the terms
def avoidance_terms(
    robot: Robot,
    config: AvoidanceConfig | None = None,
    ndx: int | None = None,
    nu: int | None = None,
    obstacle_radius: float = 0.15,
    compile: bool = False,
) -> list[CostTerm]:
    """The avoidance cost terms of one knot (new feature objects: each knot needs its own).

    Args:
        robot: the robot (its CPS and ToF sites).
        config: which terms and how; default :class:`AvoidanceConfig()`.
        ndx, nu: tangent and control sizes of the knot (default 2 nv and nu of the robot).
        obstacle_radius: R [m] of the obstacle sphere.
        compile: C-compile the CasADi functions (cached on disk).

    Returns:
        The terms named in ``config.term_names`` with the weights of
        ``config.term_weights()``. Each reads the knot parameter
        :data:`~wbc_avoid.costs.residuals.OBSTACLE` (``set_knot_parameter``).
    """
    cfg = config or AvoidanceConfig()
    if not isinstance(cfg, AvoidanceConfig):
        raise CostConfigError(f"avoidance_terms: config must be an AvoidanceConfig, got {type(cfg).__name__}")
    ndx = 2 * robot.nv if ndx is None else int(ndx)
    nu = robot.nu if nu is None else int(nu)
    radius = float(obstacle_radius)
    r = cfg.sensing_range
    rm = fault_model_range(r) if cfg.faults else r  # how far the features are evaluated
    weights = cfg.term_weights()
    com_norm = Norm(NormKind.SMOOTH_ABS, p=cfg.com_norm_p)
    model = robot.model
    # one placement/Jacobian reader shared by every skin feature of this knot
    kin = SkinKinematics(model, list(robot.cps_frame_ids) + list(robot.tof_frame_ids))
    terms: list[CostTerm] = []
    made: list[tuple] = []
    # the expressions depend on the configuration, the radius and the site counts only
    key = ("wbc_avoid.avoidance", cfg, radius, len(robot.cps_sites), len(robot.tof_sites))

    def make(name: str, features: list[Feature], expression, params: Mapping | None, norm: Norm) -> None:
        made.append((name, features, expression, params, norm))

    if cfg.uses_cps:
        n_cps = len(robot.cps_sites)

        def cps_read(phi, p):
            entry, weight, ref = _cps_reading(_cps_faulted(phi["d"], p, cfg), cfg)
            entry, weight = _alive((entry, weight), p, "cps_alive", cfg)
            return entry, weight, ref

        def cps_prox(phi, p, u):
            return cps_read(phi, p)[0]

        cps_params = {"cps_offset": np.zeros(n_cps), "cps_alive": np.ones(n_cps)} if cfg.faults else None

        cps_d = CPSDistances("d", robot, radius, active_range=rm, kinematics=kin)  # shared by both CPS terms
        make("cps_proximity", [cps_d], cps_prox, cps_params, Norm(NormKind.QUADRATIC))

        def cps_com(phi, p, u):
            _, weight, ref = cps_read(phi, p)
            points = _rows(phi["p"], n_cps)[:, :2]
            return _com_offset(weight, points, phi["com"], cfg.d_des, ref)

        com = CenterOfMass("com", model)
        feats = [cps_d, SitePositions("p", model, robot.cps_frame_ids, radius, active_range=rm, kinematics=kin), com]
        make("cps_com_offset", feats, cps_com, cps_params, com_norm)

    if cfg.uses_tof:
        com = com if cfg.uses_cps else CenterOfMass("com", model)
        n_tof = len(robot.tof_sites)
        fid = robot.tof_frame_ids
        floor = cfg.tof_weight_floor
        if cfg.smooth:
            # cone model: positions, axes and the obstacle parameter
            def tof_read(phi, p):
                pos, axes = _rows(phi["p"], n_tof), _rows(phi["a"], n_tof)
                s, gate = _tof_cone(pos, axes, p["p_obs"], cfg, radius, fault=lambda s: _tof_faulted(s, p, cfg))
                if cfg.faults:
                    gate = gate * p["tof_alive"]
                entry = (1.0 - s / r) * gate
                weight = gate / ca.fmax(s, floor)
                hits = pos[:, :2] + ca.repmat(s, 1, 2) * axes[:, :2]
                return entry, weight, hits, 1.0 / max(floor, r - cfg.width)

            def prox_feats():
                return [
                    SitePositions("p", model, fid, radius, active_range=rm, kinematics=kin),
                    SiteAxes("a", model, fid, 2, radius, active_range=rm, kinematics=kin),
                ]

            params = {"p_obs": FAR_AWAY}
        else:
            tof_range = min(rm, MAX_RANGE)

            signed = cfg.tof_inside == "signed"

            def tof_read(phi, p):
                rng = phi["range"]
                rng = _tof_faulted(rng, p, cfg, hit=rng < rm)  # no hit (range rm) stays none
                # a sensor inside the sphere reads its signed distance (<= 0) with tof_inside="signed"
                active = (rng < r) if signed else (rng > 0.0) * (rng < r)
                zero = ca.SX.zeros(n_tof)
                entry = ca.if_else(active, 1.0 - rng / r, zero)
                weight = ca.if_else(active, 1.0 / ca.fmax(rng, floor), zero)
                entry, weight = _alive((entry, weight), p, "tof_alive", cfg)
                hits = None
                if "p" in phi:
                    pos, axes = _rows(phi["p"], n_tof), _rows(phi["a"], n_tof)
                    hits = pos[:, :2] + ca.repmat(ca.fmax(rng, 0.0), 1, 2) * axes[:, :2]
                return entry, weight, hits, None

            def prox_feats():
                return [
                    ToFRanges(
                        "range", robot, radius, tof_range, cfg.tof_resolution, cfg.tof_fov, no_hit=rm, kinematics=kin, inside=cfg.tof_inside
                    )
                ]

            params = None
        if cfg.faults:
            params = {**(params or {}), "tof_error": np.zeros(n_tof), "tof_alive": np.ones(n_tof)}

        def tof_prox(phi, p, u):
            return tof_read(phi, p)[0]

        tof_feats = prox_feats()  # shared by both ToF terms
        make("tof_proximity", tof_feats, tof_prox, params, Norm(NormKind.QUADRATIC))

        def tof_com(phi, p, u):
            _, weight, hits, ref = tof_read(phi, p)
            return _com_offset(weight, hits, phi["com"], cfg.d_des, ref)

        feats = list(tof_feats)
        if not cfg.smooth:
            feats += [
                SitePositions("p", model, fid, radius, active_range=rm, kinematics=kin),
                SiteAxes("a", model, fid, 2, radius, active_range=rm, kinematics=kin),
            ]
        feats.append(com)
        make("tof_com_offset", feats, tof_com, params, com_norm)

    # every feature of the knot evaluated once per point, whichever terms read it
    unique: dict[int, Feature] = {}
    for _, features, _, _, _ in made:
        for f in features:
            unique.setdefault(id(f), f)
    group = FeatureGroup(unique.values())
    for name, features, expression, params, norm in made:
        res = ObstacleResidual(name, features, expression, params, ndx, nu, compile=compile, group=group, cache_key=key)
        terms.append(CostTerm(name, res, norm, weights[name]))
    return terms
