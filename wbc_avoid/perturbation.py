"""Perturbations of a closed-loop episode (issue 20, part 3: the robustness figures).

One :class:`Perturbation` per episode, set as :attr:`EpisodeConfig.perturbation
<wbc_avoid.sim.EpisodeConfig.perturbation>`: it is part of the episode's identity in the results
store (the episode settings' canonical JSON holds it as ``[kind, amount, seed]``), and every draw
it makes comes from ``(seed, trajectory index)`` alone (:func:`episode_rng`), so an episode is the
same whichever worker runs it, in whatever order. ``perturbation=None`` leaves the episode exactly
as it was (same targets, bit for bit).

Where each kind acts (``amount`` and its unit):

Skin (the planner's skin model). AvoidMPC never reads simulated skin signals: it predicts the
readings of its CPS and ToF sites from the observed obstacle state inside its avoidance costs
(:mod:`wbc_avoid.costs.avoidance`). A skin perturbation therefore perturbs that model, as
per-site errors (:class:`SkinFaults`) drawn once per episode and handed to the controller
before :meth:`reset` through ``controller.set_skin_faults(faults)`` (a controller without that
method cannot take a skin perturbation; AvoidMPC needs ``skin_faults=True``, which builds the
fault parameters into its costs). The two noise kinds are redrawn for every plan: each replan
(the ticks where ``controller.replan_due(time)`` is True; every tick for a controller without
``replan_due``) gets a new draw, as if each plan were made from a new reading, and the plan
holds it over its horizon. The coupling and the dead sites are fixed for the episode.

``tof_noise``
    Scale of the VL53L5CX datasheet accuracy that the paper quotes (1: the datasheet): each ToF
    sensor i reads ``range_i + e_i sigma(range_i)``, ``sigma = 15 mm`` below 0.2 m and ``5 % of
    range`` from 0.2 m (to 4 m), e_i ~ N(0, amount^2) (the accuracy taken as one standard deviation),
    redrawn per plan.
``cps_noise``
    Std of a per-site offset of the CPS reading z_i = 1 / d_i, as a fraction of the reading's
    scale, taken as the reading at the sensing range's edge, z_r = 1 / r (the smallest reading
    the cost counts; 1 % of it moves the distance read at the edge by 1 % of r, and a distance
    d < r by about 1 % of d^2 / r), independent per site, redrawn per plan.
``cps_coupling``
    Strength kappa of the paper's mutual-coupling term: z_i = alpha_i / d_i + sum_{j != i} C_ij
    (alpha_i = 1), with the coupling matrix ``C_ij = kappa u_ij exp(-s_ij / 5 cm) z_r``, s_ij the
    distance of sites i and j at the home posture and u_ij ~ U(0.5, 1.5) (symmetric): neighbouring
    electrodes couple most.
``dead_sites``
    Fraction of the CPS sites and of the ToF sensors (each rounded to the nearest count) dead for
    the episode, chosen at random: their readings are zero (no entry, no centroid weight).

The skin features are evaluated out to 1.5 r + 0.05 m under faults
(:func:`wbc_avoid.costs.avoidance.fault_model_range`), so a site whose faulty reading is in range
from beyond r is read.

With an offset o_i (in units of z_r), the site's reading is z'_i = 1 / d_i + o_i / r, and the cost
reads the distance the nominal model gives for it, ``d'_i = d_i / (1 + o_i d_i / r)`` (no reading,
hence out of range, where z'_i <= 0).

Obstacle state (what the controller observes; the simulator's truth is untouched):

``obstacle_latency``
    [s], a whole number of simulator steps: the obstacle position and velocity the controller
    sees at step n are those of step n - N (of step 0 for n < N), under the current time stamp.
``obstacle_position_noise`` / ``obstacle_velocity_noise``
    Std [m] / [m/s] of independent Gaussian noise added to each axis of the observed obstacle
    position / velocity at every control tick.

Simulator model (MuJoCo only; the planner keeps its nominal model):

``mass_scale``
    Factor on the mass and rotational inertia of every robot body.
``foot_friction_scale``
    Factor on the sliding friction of sole-floor contacts: the soles get this multiple of the
    contact's default friction (MuJoCo takes the larger of the two geoms', 1.0) and a priority
    above the floor's, so their value is the contact's.
``joint_damping_scale``
    Factor on the joint damping. The H1-2 model's joints have no passive damping (``dof_damping``
    0); the damping acting on each joint is its position actuator's velocity gain (the PD loop's
    Kd), which is scaled (the planner keeps its Kd).
``push``
    Force [N] on the pelvis, horizontal in a random direction, for :data:`PUSH_DURATION` from a
    start time drawn uniformly in [0, :data:`PUSH_WINDOW`) (through ``MjData.xfrc_applied``).
"""

from __future__ import annotations

import copy
import math
import numbers
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import mujoco
import numpy as np

from .errors import InvalidInputError, finite_number

__all__ = [
    "KINDS",
    "PUSH_DURATION",
    "PUSH_WINDOW",
    "EpisodeEffects",
    "Perturbation",
    "Push",
    "SKIN_NOISE",
    "SkinFaults",
    "SkinNoise",
    "draw_skin_faults",
    "episode_effects",
    "episode_rng",
    "perturbed_model",
]

PUSH_DURATION = 0.1
"""Duration [s] of a push."""
PUSH_WINDOW = 1.0
"""A push starts at a time drawn uniformly in [0, PUSH_WINDOW) s."""
COUPLING_LENGTH = 0.05
"""Decay length [m] of the CPS coupling with the distance between sites."""
TOF_NEAR, TOF_NEAR_SIGMA, TOF_FAR_FRACTION = 0.2, 0.015, 0.05
"""VL53L5CX accuracy: +-15 mm below 0.2 m, +-5 % of the distance from 0.2 m to 4 m."""

SKIN = ("tof_noise", "cps_noise", "cps_coupling", "dead_sites")
OBSTACLE = ("obstacle_latency", "obstacle_position_noise", "obstacle_velocity_noise")
MODEL = ("mass_scale", "foot_friction_scale", "joint_damping_scale")
KINDS: dict[str, tuple[str, float, float]] = {
    "tof_noise": ("times the datasheet accuracy", 0.0, 10.0),
    "cps_noise": ("fraction of the reading at the range edge", 0.0, 1.0),
    "cps_coupling": ("coupling strength kappa", 0.0, 1.0),
    "dead_sites": ("fraction of the sites", 0.0, 1.0),
    "obstacle_latency": ("s", 0.0, 1.0),
    "obstacle_position_noise": ("m", 0.0, 1.0),
    "obstacle_velocity_noise": ("m/s", 0.0, 10.0),
    "mass_scale": ("factor", 0.0, 10.0),
    "foot_friction_scale": ("factor", 0.0, 10.0),
    "joint_damping_scale": ("factor", 0.0, 100.0),
    "push": ("N", 0.0, 1000.0),
}
"""kind -> (unit of ``amount``, bounds (exclusive low, inclusive high)); the module docstring says what each does."""


class _PerturbationFields(NamedTuple):
    kind: str
    amount: float
    seed: int = 0


class Perturbation(_PerturbationFields):
    """One perturbation of an episode: ``kind`` (a key of :data:`KINDS`), ``amount`` (in the kind's
    unit, module docstring) and ``seed`` (an integer >= 0; with the trajectory index it seeds every
    draw of the episode, :func:`episode_rng`).

    Immutable, and a tuple: the results store keys it as the JSON list ``[kind, amount, seed]``
    (``amount`` a float, so ``push`` 50 and 50.0 are one episode). Construction refuses an unknown
    kind, an amount that is not a finite number within the kind's bounds and a seed that is not an
    integer >= 0, naming the field and the value.
    """

    __slots__ = ()

    def __new__(cls, kind: str, amount: float, seed: int = 0) -> Perturbation:
        if kind not in KINDS:
            raise InvalidInputError(f"Perturbation.kind must be one of {sorted(KINDS)}, got {kind!r}")
        unit, low, high = KINDS[kind]
        if not (finite_number(amount) and low < amount <= high):
            raise InvalidInputError(f"Perturbation.amount of {kind!r} must be a number in ({low:g}, {high:g}] ({unit}), got {amount!r}")
        if kind == "dead_sites" and amount >= 1.0:
            raise InvalidInputError(f"Perturbation.amount of 'dead_sites' must be a fraction below 1, got {amount!r}")
        if isinstance(seed, bool) or not (isinstance(seed, numbers.Integral) and seed >= 0):
            raise InvalidInputError(f"Perturbation.seed must be an integer >= 0, got {seed!r}")
        return super().__new__(cls, str(kind), float(amount), int(seed))

    @classmethod
    def _make(cls, iterable) -> Perturbation:  # _replace and _make validate too
        return cls(*iterable)

    @property
    def name(self) -> str:
        """``kind=amount`` (the seed left out), e.g. ``push=50``."""
        return f"{self.kind}={self.amount:g}"

    @property
    def acts_on_skin(self) -> bool:
        return self.kind in SKIN


def episode_rng(perturbation: Perturbation, index: int) -> np.random.Generator:
    """The random stream of one episode: a function of the perturbation's seed and the trajectory
    index alone (``index`` -1: no trajectory), never of the worker or the order episodes run in."""
    if isinstance(index, bool) or not isinstance(index, numbers.Integral) or index < -1:
        raise InvalidInputError(f"trajectory index must be an integer >= -1, got {index!r}")
    return np.random.default_rng([perturbation.seed, int(index) + 1])


# ---------------------------------------------------------------- skin
def _site_vector(name: str, value, size: int, binary: bool = False) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise InvalidInputError(f"SkinFaults.{name} must have shape ({size},), got {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr) | (binary & ~np.isin(arr, (0.0, 1.0))))
    if bad.size:
        raise InvalidInputError(f"SkinFaults.{name}[{bad[0]}] must be {'0 or 1' if binary else 'finite'}, got {arr[bad[0]]!r}")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class SkinFaults:
    """Per-site errors of the planner's skin model for one episode (module docstring).

    Attributes:
        cps_offset: (n_cps,) offset of each CPS reading, in units of the reading at the range
            edge z_r = 1 / r (0: exact).
        cps_alive: (n_cps,) 1 for a working CPS site, 0 for a dead one (reads zero).
        tof_error: (n_tof,) error of each ToF range in units of the datasheet accuracy at that
            range (0: exact).
        tof_alive: (n_tof,) 1 for a working ToF sensor, 0 for a dead one (no hit).

    Arrays are copied read-only; non-finite values, wrong shapes and alive flags other than 0 and 1
    are refused, naming the field.
    """

    cps_offset: np.ndarray
    cps_alive: np.ndarray
    tof_error: np.ndarray
    tof_alive: np.ndarray
    n_cps: int = field(init=False)
    n_tof: int = field(init=False)

    def __post_init__(self) -> None:
        n_cps, n_tof = np.size(self.cps_offset), np.size(self.tof_error)
        object.__setattr__(self, "n_cps", int(n_cps))
        object.__setattr__(self, "n_tof", int(n_tof))
        layout = (("cps_offset", n_cps, False), ("cps_alive", n_cps, True), ("tof_error", n_tof, False), ("tof_alive", n_tof, True))
        for name, size, binary in layout:
            object.__setattr__(self, name, _site_vector(name, getattr(self, name), size, binary))

    @classmethod
    def identity(cls, n_cps: int, n_tof: int) -> SkinFaults:
        """No fault: the nominal skin model."""
        return cls(np.zeros(n_cps), np.ones(n_cps), np.zeros(n_tof), np.ones(n_tof))

    def is_identity(self) -> bool:
        return bool(not self.cps_offset.any() and self.cps_alive.all() and not self.tof_error.any() and self.tof_alive.all())


def _home_site_positions(robot) -> np.ndarray:
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_home)
    return np.array([data.oMf[int(f)].translation for f in robot.cps_frame_ids])


def coupling_matrix(robot, kappa: float, rng: np.random.Generator) -> np.ndarray:
    """The CPS coupling matrix C (n_cps x n_cps, zero diagonal, symmetric) in units of z_r:
    ``kappa u_ij exp(-s_ij / COUPLING_LENGTH)``, s_ij the distance of sites i and j at home."""
    p = _home_site_positions(robot)
    s = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    u = rng.uniform(0.5, 1.5, s.shape)
    u = np.triu(u, 1)
    u = u + u.T
    return kappa * u * np.exp(-s / COUPLING_LENGTH)


SKIN_NOISE = ("tof_noise", "cps_noise")
"""The skin kinds redrawn for every plan (:class:`SkinNoise`)."""


def draw_skin_faults(perturbation: Perturbation, robot, index: int) -> SkinFaults:
    """The skin faults of one episode (trajectory ``index``) under a skin perturbation: for the
    noise kinds the first draw (the one :meth:`reset` plans with; :class:`SkinNoise` continues)."""
    if not perturbation.acts_on_skin:
        raise InvalidInputError(f"{perturbation.kind!r} is not a skin perturbation (those are {SKIN})")
    return _draw_skin(perturbation, robot, episode_rng(perturbation, index))


class SkinNoise:
    """The successive draws of a skin-noise perturbation in one episode: the first is
    :func:`draw_skin_faults`'s, each call gives the next from the same stream."""

    def __init__(self, perturbation: Perturbation, robot, index: int) -> None:
        if perturbation.kind not in SKIN_NOISE:
            raise InvalidInputError(f"SkinNoise: {perturbation.kind!r} is not redrawn (those are {SKIN_NOISE})")
        self.perturbation, self.robot = perturbation, robot
        self.rng = episode_rng(perturbation, index)
        self.draws = 0

    def __call__(self) -> SkinFaults:
        self.draws += 1
        return _draw_skin(self.perturbation, self.robot, self.rng)


def _draw_skin(perturbation: Perturbation, robot, rng: np.random.Generator) -> SkinFaults:
    n_cps, n_tof = len(robot.cps_sites), len(robot.tof_sites)
    faults = SkinFaults.identity(n_cps, n_tof)
    kind, amount = perturbation.kind, perturbation.amount
    if kind == "tof_noise":
        return replace(faults, tof_error=rng.normal(0.0, amount, n_tof))
    if kind == "cps_noise":
        return replace(faults, cps_offset=rng.normal(0.0, amount, n_cps))
    if kind == "cps_coupling":
        return replace(faults, cps_offset=coupling_matrix(robot, amount, rng).sum(axis=1))
    cps_alive, tof_alive = np.ones(n_cps), np.ones(n_tof)
    cps_alive[rng.choice(n_cps, int(round(amount * n_cps)), replace=False)] = 0.0
    tof_alive[rng.choice(n_tof, int(round(amount * n_tof)), replace=False)] = 0.0
    return replace(faults, cps_alive=cps_alive, tof_alive=tof_alive)


def tof_sigma(ranges):
    """The VL53L5CX accuracy [m] at the given ranges [m] (numpy or CasADi)."""
    import casadi as ca

    if isinstance(ranges, ca.SX | ca.MX | ca.DM):
        return ca.if_else(ranges < TOF_NEAR, TOF_NEAR_SIGMA, TOF_FAR_FRACTION * ranges)
    ranges = np.asarray(ranges, dtype=float)
    return np.where(ranges < TOF_NEAR, TOF_NEAR_SIGMA, TOF_FAR_FRACTION * ranges)


# ---------------------------------------------------------------- simulator
def perturbed_model(robot, perturbation: Perturbation | None) -> mujoco.MjModel:
    """``robot.mj_model`` itself, or a copy with the model mismatch of ``perturbation`` (the robot's
    model is never changed)."""
    if perturbation is None or perturbation.kind not in MODEL:
        return robot.mj_model
    from .sim import _descends  # sim imports this module

    mj = copy.deepcopy(robot.mj_model)
    f = perturbation.amount
    if perturbation.kind == "mass_scale":
        bodies = [b for b in range(mj.nbody) if _descends(mj, b, robot.mj_root_body)]
        mj.body_mass[bodies] *= f
        mj.body_inertia[bodies] *= f
    elif perturbation.kind == "foot_friction_scale":
        floor = mj.geom("floor").id
        for side in ("left", "right"):
            g = mj.geom(f"{side}_foot_sole").id
            mj.geom_friction[g, 0] = f * max(mj.geom_friction[g, 0], mj.geom_friction[floor, 0])
            mj.geom_priority[g] = mj.geom_priority[floor] + 1
    else:  # joint_damping_scale: the position actuators' velocity gain (bias -kv qdot)
        mj.dof_damping[:] *= f
        mj.actuator_biasprm[robot.mj_actuators, 2] *= f
    mujoco.mj_setConst(mj, mujoco.MjData(mj))
    return mj


@dataclass(frozen=True)
class Push:
    """A force ``force`` [N] (world frame) on body ``body`` during steps [start, start + steps)."""

    body: int
    force: np.ndarray
    start: int
    steps: int

    def apply(self, d: mujoco.MjData, step: int) -> None:
        """Set the body's applied force for the step about to be taken."""
        on = self.start <= step < self.start + self.steps
        d.xfrc_applied[self.body, :3] = self.force if on else 0.0
        d.xfrc_applied[self.body, 3:] = 0.0


class ObstacleChannel:
    """The obstacle state the controller sees, step by step, under an obstacle perturbation (one
    object per episode; module docstring)."""

    def __init__(self, perturbation: Perturbation, rng: np.random.Generator, timestep: float) -> None:
        self.kind, self.amount, self.rng = perturbation.kind, perturbation.amount, rng
        self.delay = 0
        if self.kind == "obstacle_latency":
            self.delay = int(round(self.amount / timestep))
            if abs(self.delay * timestep - self.amount) > 1e-9:
                raise InvalidInputError(f"obstacle_latency must be a whole number of {timestep:g} s steps, got {self.amount!r} s")
        self._history: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, observation, step: int):
        """``observation`` (made at simulator step ``step``) as the controller receives it."""
        position, velocity = observation.obstacle_position, observation.obstacle_velocity
        if self.kind == "obstacle_latency":
            self._history[step] = (position.copy(), velocity.copy())
            self._history.pop(step - self.delay - 1, None)
            position, velocity = self._history[max(0, step - self.delay)]
        elif self.kind == "obstacle_position_noise":
            position = position + self.rng.normal(0.0, self.amount, 3)
        else:
            velocity = velocity + self.rng.normal(0.0, self.amount, 3)
        return replace(observation, obstacle_position=position.copy(), obstacle_velocity=velocity.copy())


@dataclass
class EpisodeEffects:
    """What one episode's perturbation does, drawn for that episode (:func:`episode_effects`):
    the MuJoCo model to simulate, the skin faults for the controller (None: none), the obstacle
    the channel (None: the truth), the push (None: none) and, for skin noise, the
    draws after the first (``skin_noise()``: the next; None: the faults are fixed)."""

    model: mujoco.MjModel
    skin_faults: SkinFaults | None = None
    channel: ObstacleChannel | None = None
    push: Push | None = None
    skin_noise: SkinNoise | None = None


def episode_effects(perturbation: Perturbation | None, robot, index: int) -> EpisodeEffects:
    """Draw the effects of ``perturbation`` for the episode of trajectory ``index`` (-1: none)."""
    model = perturbed_model(robot, perturbation)
    if perturbation is None or perturbation.kind in MODEL:
        return EpisodeEffects(model)
    if perturbation.kind in SKIN_NOISE:
        noise = SkinNoise(perturbation, robot, index)
        return EpisodeEffects(model, skin_faults=noise(), skin_noise=noise)
    if perturbation.acts_on_skin:
        return EpisodeEffects(model, skin_faults=draw_skin_faults(perturbation, robot, index))
    rng = episode_rng(perturbation, index)
    timestep = float(model.opt.timestep)
    if perturbation.kind in OBSTACLE:
        return EpisodeEffects(model, channel=ObstacleChannel(perturbation, rng, timestep))
    start = rng.uniform(0.0, PUSH_WINDOW)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    force = perturbation.amount * np.array([np.cos(angle), np.sin(angle), 0.0])
    push = Push(robot.mj_root_body, force, int(math.floor(start / timestep)), int(round(PUSH_DURATION / timestep)))
    return EpisodeEffects(model, push=push)
