"""MPCConfig: the settings of :class:`~wbc_avoid.mpc.AvoidMPC`, typed, frozen and checked.

Four groups, each a frozen dataclass: :class:`Transcription` (the knot grid and the knot
model), :class:`SolverSettings` (iterations, budget, regularisation, control bounds, dodge
starts), :class:`ReplanSettings` (schedule, feedback, warm start, targets between replans) and
:class:`CostSettings` (the weights, margins and variants of the cost terms). Every field is
checked when a group is built, from its annotation and the group's table of ranges: integers
refuse bools and non-integers, numbers refuse bools, strings and non-finite values, strings of
a fixed set refuse the others, ``X | None`` takes None. Mappings are stored as
:class:`FrozenMap` and sequences as tuples, so a configuration is immutable and hashable. A
misuse raises :class:`~wbc_avoid.errors.InvalidInputError` naming the field with its group,
e.g. ``MPCConfig.solver.max_iter must be an integer >= 1, got 'two'``.

:data:`PRESETS` holds the configuration of each sensor set (:func:`preset` picks the "paper"
or "code" cost weights too); :meth:`MPCConfig.from_options` builds one from flat options, the
keyword names of ``AvoidMPC`` (and of the scripts' ``--mpc KEY=VALUE``)::

    config = MPCConfig.from_options("cps", max_iter=1, n_knots=24)
    config.solver.max_iter, config.transcription.n_knots  # (1, 24)
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import numbers
import types
import typing
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from .errors import InvalidInputError, finite_number

__all__ = [
    "EFFORT_LIMIT_WEIGHT",
    "PRESETS",
    "CostSettings",
    "FrozenMap",
    "MPCConfig",
    "Range",
    "ReplanSettings",
    "SolverSettings",
    "Transcription",
    "knot_durations",
    "preset",
]

EFFORT_LIMIT_WEIGHT = 100.0
"""Weight of the ``effort_limit`` term where the effort box is off (``effort_bounds="none"``)."""


class FrozenMap(Mapping):
    """An immutable, hashable mapping: a configuration's weights by cost term name, a dodge seed's
    offsets by joint name. Equal to a dict with the same items."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping | None = None) -> None:
        self._items = dict(items or {})

    def __getitem__(self, key):
        return self._items[key]

    def __iter__(self) -> Iterator:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(frozenset(self._items.items()))

    def __repr__(self) -> str:
        return repr(self._items)


@dataclass(frozen=True)
class Range:
    """Allowed values of a number field (of each number in a mapping or sequence field):
    ``lo`` <= x <= ``hi`` (strict where ``*_open``; None: unbounded), in ``unit``."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""

    def holds(self, x: float) -> bool:
        above = self.lo is None or (x > self.lo if self.lo_open else x >= self.lo)
        below = self.hi is None or (x < self.hi if self.hi_open else x <= self.hi)
        return above and below

    def __str__(self) -> str:
        if self.lo is not None and self.hi is not None:
            text = f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        elif self.lo is not None:
            text = f"{'>' if self.lo_open else '>='} {self.lo:g}"
        elif self.hi is not None:
            text = f"{'<' if self.hi_open else '<='} {self.hi:g}"
        else:
            text = ""
        return " ".join(s for s in (text, f"[{self.unit}]" if self.unit else "") if s)


_ANY = Range()
_NONE_TYPE = type(None)


def _or(parts: list[str]) -> str:
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]


def _describe(hint, rule: Range) -> str:
    """What a value of ``hint`` (within ``rule``) is, in words."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    bounds = str(rule)
    if hint is _NONE_TYPE:
        return "None"
    if hint is bool:
        return "True or False"
    if hint is int:
        return " ".join(("an integer", bounds)).strip()
    if hint is float:
        return " ".join(("a finite number", bounds)).strip()
    if hint is str:
        return "a name"
    if origin is Literal:
        return _or([repr(a) for a in args])
    if origin in (typing.Union, types.UnionType):
        return _or([_describe(a, rule) for a in args])
    if origin is Mapping:
        return f"a mapping of names to {_describe(args[1], rule)}"
    if origin is tuple:
        return f"a list, each item {_describe(args[0], rule)}"
    raise TypeError(f"unsupported annotation {hint!r}")  # a field declared with a type the checker does not know


def _fits(value, hint) -> bool:
    """Whether ``value`` has the outer type of ``hint`` (the branch of a union it belongs to)."""
    origin = typing.get_origin(hint)
    if hint is _NONE_TYPE:
        return value is None
    if hint is bool:
        return isinstance(value, bool | np.bool_)
    if isinstance(value, bool | np.bool_):
        return False
    if hint is int:
        return isinstance(value, numbers.Integral)
    if hint is float:
        return isinstance(value, numbers.Real)
    if hint is str or origin is Literal:
        return isinstance(value, str)
    if origin is Mapping:
        return isinstance(value, Mapping)
    if origin is tuple:
        return isinstance(value, Sequence) and not isinstance(value, str | bytes)
    return False


def _convert(where: str, value, hint, rule: Range):
    """``value`` as stored for a field of type ``hint`` within ``rule``; InvalidInputError naming ``where`` otherwise."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)

    def wrong() -> InvalidInputError:
        return InvalidInputError(f"{where} must be {_describe(hint, rule)}, got {value!r}")

    if origin in (typing.Union, types.UnionType):
        for alt in args:
            if _fits(value, alt):
                if typing.get_origin(alt) in (Mapping, tuple):
                    return _convert(where, value, alt, rule)  # the error names the item at fault
                try:
                    return _convert(where, value, alt, rule)
                except InvalidInputError:
                    break
        raise wrong()
    if not _fits(value, hint):
        raise wrong()
    if hint is _NONE_TYPE:
        return None
    if hint is bool:
        return bool(value)
    if hint is int:
        if not rule.holds(value):
            raise wrong()
        return int(value)
    if hint is float:
        if not (finite_number(value) and rule.holds(value)):
            raise wrong()
        return float(value)
    if hint is str:
        return value
    if origin is Literal:
        if value not in args:
            raise wrong()
        return value
    if origin is Mapping:
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise InvalidInputError(f"{where} must have names (str) as keys, got {key!r}")
            out[key] = _convert(f"{where}[{key!r}]", item, args[1], rule)
        return FrozenMap(out)
    return tuple(_convert(f"{where}[{k}]", item, args[0], rule) for k, item in enumerate(value))


def _unknown_name(where: str, name: str, known: Iterable[str], what: str) -> InvalidInputError:
    """The error for an unknown ``what`` (field, option) ``name``: the known ones listed, the closest first."""
    known = list(known)
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    hint = f" (did you mean {_or([repr(c) for c in close])}?)" if close else ""
    rest = sorted(set(known) - set(close))
    return InvalidInputError(f"{where}: unknown {what} {name!r}{hint}; {what}s: {', '.join([*close, *rest])}")


def _refuse_unknown_keywords(cls):
    """``cls`` (a dataclass) whose constructor raises InvalidInputError for an unknown keyword (not TypeError)."""
    init, known = cls.__init__, tuple(f.name for f in dataclasses.fields(cls))
    where = getattr(cls, "PATH", cls.__name__)

    @functools.wraps(init)
    def __init__(self, *args, **kwargs) -> None:  # noqa: N807
        for name in kwargs:
            if name not in known:
                raise _unknown_name(where, name, known, "field")
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


class _Group:
    """Base of the settings groups: checks and stores every field from its annotation and ``RANGES``."""

    PATH: ClassVar[str]
    """Where the group sits, as error messages name its fields (``MPCConfig.solver``)."""
    RANGES: ClassVar[Mapping[str, Range]] = {}
    """Allowed values of the number fields (of the numbers in mapping and list fields)."""

    @classmethod
    def _hints(cls) -> dict[str, Any]:
        hints = cls.__dict__.get("_hint_cache")
        if hints is None:
            everything = typing.get_type_hints(cls)
            hints = {f.name: everything[f.name] for f in dataclasses.fields(cls)}
            unknown = set(cls.RANGES) - set(hints)
            assert not unknown, f"{cls.__name__}.RANGES names no field: {unknown}"
            cls._hint_cache = hints
        return hints

    def __post_init__(self) -> None:
        for name, hint in self._hints().items():
            where = f"{self.PATH}.{name}"
            object.__setattr__(self, name, _convert(where, getattr(self, name), hint, self.RANGES.get(name, _ANY)))
        self._check_together()

    def _check_together(self) -> None:
        """Checks across fields of the group (after each field's own)."""


def knot_durations(horizon: float, dt: float, n_knots: int | None = None) -> np.ndarray:
    """Durations [s] of the knots of a horizon.

    ``n_knots`` None: ``floor(horizon / dt)`` knots of ``dt`` (the paper's uniform grid: 66 knots
    of 0.015 s for 1 s).
    Otherwise ``n_knots`` knots whose durations start at ``dt`` and grow geometrically,
    ``dt g^k``, with g >= 1 chosen so that they sum to ``horizon``: fine where the plan is
    applied and where a dodge happens, coarse at the far end.
    """
    if n_knots is None:
        T = int(np.floor(horizon / dt + 1e-9))  # noqa: N806
        if T < 1:
            raise InvalidInputError(f"horizon {horizon} s is shorter than one knot of {dt} s")
        return np.full(T, float(dt))
    n = int(n_knots)
    if n != n_knots or n < 1:
        raise InvalidInputError(f"n_knots must be a positive integer, got {n_knots!r}")
    if n * dt > horizon * (1.0 + 1e-9):
        raise InvalidInputError(f"{n} knots of at least dt = {dt} s exceed the horizon of {horizon} s")
    if abs(n * dt - horizon) <= 1e-9 * horizon or n == 1:
        return np.full(n, horizon / n)
    k = np.arange(n)
    lo, hi = 1.0, 2.0
    while dt * np.sum(hi**k) < horizon:
        hi *= 2.0
    for _ in range(200):  # bisection on the growth factor (the sum is increasing in g)
        mid = 0.5 * (lo + hi)
        if dt * np.sum(mid**k) < horizon:
            lo = mid
        else:
            hi = mid
    d = dt * (0.5 * (lo + hi)) ** k
    return d * (horizon / d.sum())  # exact total


@_refuse_unknown_keywords
@dataclass(frozen=True, kw_only=True)
class Transcription(_Group):
    """The knot grid of the horizon and the knot model.

    Attributes:
        horizon: length of the horizon [s].
        dt: duration of the first knot [s] (of every knot with ``n_knots=None``).
        n_knots: None: ``floor(horizon / dt)`` knots of ``dt``, the paper's grid (66 knots for
            1 s). An integer: that many knots whose durations start at ``dt`` and grow
            geometrically to fill the horizon (:func:`knot_durations`); 24 knots cut the work per
            replan ~2.7x and stand 3 s, but dodge worse (issue-5 notes), so it is not the default.
        pd_theta: where along a knot its implicit PD is evaluated, in [1/2, 1]
            (:class:`~wbc_avoid.dynamics.IntegratedActionModel`): 1 the end of the knot
            (backward Euler, under-predicts the servo response of light joints by 20-30 % at
            15 ms), 1/2 the trapezoidal rule (within a few per cent of MuJoCo,
            ``benchmarks/pd_step_fidelity.py``).
    """

    PATH: ClassVar[str] = "MPCConfig.transcription"
    RANGES: ClassVar[Mapping[str, Range]] = {
        "horizon": Range(0.0, lo_open=True, unit="s"),
        "dt": Range(0.0, lo_open=True, unit="s"),
        "n_knots": Range(1),
        "pd_theta": Range(0.5, 1.0),
    }

    horizon: float = 1.0
    dt: float = 0.015
    n_knots: int | None = None
    pd_theta: float = 1.0

    def _check_together(self) -> None:
        h, dt, n = self.horizon, self.dt, self.n_knots
        if n is None:
            if np.floor(h / dt + 1e-9) < 1:
                raise InvalidInputError(f"{self.PATH}.horizon ({h:g} s) is shorter than one knot of dt = {dt:g} s")
            return
        if n * dt > h * (1.0 + 1e-9):
            raise InvalidInputError(f"{self.PATH}.n_knots: {n} knots of at least dt = {dt:g} s exceed the horizon of {h:g} s")

    @property
    def knot_dts(self) -> np.ndarray:
        """Durations [s] of the knots (:func:`knot_durations`)."""
        return knot_durations(self.horizon, self.dt, self.n_knots)

    @property
    def uniform(self) -> bool:
        """Whether every knot lasts ``dt``."""
        d = self.knot_dts
        return bool(np.all(d == d[0]))


@_refuse_unknown_keywords
@dataclass(frozen=True, kw_only=True)
class SolverSettings(_Group):
    """The solver of each replan (box-FDDP or FDDP): iterations, budget, regularisation, control
    bounds and the extra starts of the replan at which an obstacle first comes within reach.

    Attributes:
        max_iter: solver iterations per replan (2: with 1 the plans near the obstacle stay
            under-converged; see :attr:`CostSettings.contact_weight`).
        warmup_iter: solver iterations of the standing plan ``AvoidMPC.reset`` solves and of the
            replan at which an obstacle first comes within reach (the dodge is found there; in a
            real-time run these iterations are charged like any replan's).
        standing_iter: solver iterations of a replan that counts as standing
            (:attr:`ReplanSettings.standing_after`; with "reach", no knot has the predicted
            obstacle within reach, see :attr:`CostSettings.avoidance_margin`), after the first
            plan. None: ``max_iter``. Such a replan solves the standing problem from the last plan
            shifted; 1 (with ``standing_after="reach"``) cut the wall time of dodged CPS 0.15 m
            episodes to 0.64-0.74 (``benchmarks/replan_budget.py --against``) and gave 58 % / 55 %
            on the two 100-trajectory sets against the default's 61 % / 54 %, but the unnormalized
            form lost 8 episodes to falls and won none (23 % / 14 % against 26 % / 19 %): its
            recoveries after a dodge need the second iteration (``benchmarks/RESULTS.md``, session 11).
        standing_tol: with ``standing_iter``, give such a replan ``standing_iter`` iterations only
            when the last replan's stopping criterion (FDDP's, ``Solution.stop``) was at most
            this; None: always. A robot recovering from a dodge keeps ``max_iter``.
        dodge_iter: solver iterations of each start of the replan at which an obstacle first
            comes within reach, where ``dodge_seeds`` are given.
        dodge_seeds: more starting points for the replan at which an obstacle first comes within
            reach (the first replan that switches an avoidance term on after one that had none on;
            with one launch at t = 0, the episode's first plan). Each seed is a target offset from
            ``home`` (a name of :data:`wbc_avoid.mpc.DODGE_SEEDS` or a mapping joint name ->
            offset [rad]) held over the horizon and rolled out from the observed state. That
            replan solves from its warm start and from each seed, ``dodge_iter`` iterations each
            (a ``time_budget`` is shared between them), and keeps the lowest-cost plan;
            ``stats()["dodge_starts"]`` counts the starts kept. The solver is local, and from home
            it can stay in the basin of a collision. On seed-0 trajectory 13 (CPS 0.15 m), after
            30 iterations of a first plan started cold from home targets (without a standing plan
            solved first; from that plan it clears by about 1 cm), the start from home keeps a
            torso collision (-2.0 cm, cost 2649) and the "crouch" seed finds a dodge of lower cost
            (+10.5 cm, 1095). But the cost reads only the skin: in closed loop (CPS 0.15 m) the
            crouch seed gave 6 wins and 3 losses on the first 40 seed-0 trajectories and 0 wins
            and 5 losses on the first 31 of seed 1, where crouches that take the torso sites out
            of the path bring the head sphere (no skin) into it (``benchmarks/RESULTS.md``). Not
            in the paper; () leaves the first plan as it was.
        dodge_steps: step modes (names of :data:`wbc_avoid.gait.STEP_MODES`) tried at that replan
            besides ``dodge_seeds``: each is a start from the warm start with a one-step contact
            schedule (:class:`~wbc_avoid.gait.StepMode`: a sole lifts at once and lands at an
            offset from where it stands) and ``dodge_iter`` iterations, ranked with the other
            starts by ``dodge_score`` (with "clearance", a step only where no fixed-foot plan
            predicts a clear path). A kept step stays in the schedule until it lands (the
            choice is made at that replan only, so it does not flip between replans). Skipped while
            the schedule (``AvoidMPC.set_steps``) has a step to come. () leaves them out.
        recovery_step: at a standing replan (``ReplanSettings.standing_after``) with no step to
            come, where the observed capture point (linear inverted pendulum, as the
            ``capture_point`` term) lies outside the soles' support rectangle shrunk by
            ``recovery_margin``, try a step of each sole that moves it by the capture point's
            excess beyond the rectangle plus ``recovery_margin`` (at most 0.4 m; a 0.3 s swing
            lifting at once), against staying, ``dodge_iter`` iterations each from the warm
            start; the cheapest plan is kept (``stats()["recovery_starts"]``). Not with ``prepare``.
        recovery_margin: inset [m] of that rectangle from the sole edges (>= 0).
        dodge_score: how that replan picks among its starts' plans. "cost": the lowest cost, which
            reads only the modelled skin. "clearance": a score that sees the whole body. Each plan's
            states are checked against the obstacle predicted at its knots with coal, every
            collision shape included (head, shoulders, legs;
            :meth:`~wbc_avoid.sensors.ClearanceModel.along`). The lowest-cost plan among those that
            predict no collision (clearance >= 0 m) is kept; where every plan predicts one, the
            plan whose clearance is largest. The cost inside each solve still reads only the skin.
            Figures: ``benchmarks/RESULTS.md``, "Dodge modes ranked by a whole-body score".
        time_budget: wall-clock time per replan [s] (None: no budget); with
            :attr:`ReplanSettings.prepare`, of its feedback phase (the preparation has none).
        reg_init: initial Levenberg–Marquardt regularisation of the solver at each replan.
        reg_vxx: regularise the states too: ``reg`` times the identity added to the next knot's
            value Hessian Vxx in the backward pass (Tassa's state regularisation; ``reg_init`` sets
            it), not only to Quu. It shortens the steps in state, where the controls' Quu
            regularisation leaves the posture changes of a dodge at full length: near a dodge the
            contact wrench curves in the posture far beyond the Gauss-Newton model, and FDDP then
            backtracks to steps of 1/64-1/128 (``benchmarks/step_anatomy.py``). With ``reg_init``
            30 on the 0.7 s horizon of 20 ms knots with the tail it takes full steps there;
            ``benchmarks/RESULTS.md``, "Real time: the curvature FDDP's model misses near a dodge".
        adaptive_line_search: start each replan's line search at twice the step accepted by the
            previous replan (capped at 1) instead of at 1: consecutive replans solve nearly the
            same problem, so the trials above that step are mostly rejected work.
        bounded: keep the position targets inside the joint ranges and the effort bounds
            (box-FDDP; ``AvoidMPC._effort_bounds``); False: FDDP without bounds.
        effort_bounds: the effort part of the box. "none": the joint ranges only, with the torque
            limits left to the ``effort_limit`` term (:attr:`CostSettings.effort_limit_weight`).
            A box bounded at each replan's warm-start states keeps a replan's targets within
            tau_max / Kp of the last plan's (0.2 rad at the hips), so CPS plans that predicted a
            collision kept predicting it; without it CPS 0.15 m dodged 61 % / 54 % against 54 % /
            50 % on the two trajectory sets, ToF 0.25 m 21 % / 17 % against 25 % / 11 %, while the
            unnormalized form got worse (1 / 42 against 7 / 42 on seed 1). "contain": the effort
            box q + (Kd v ± tau_max) / Kp at the warm start's states, widened where needed to hold
            the shifted plan's controls, so the box-FDDP clips nothing and the warm start keeps its
            dynamic consistency. "clip": the plain effort box; the solver clips the warm start
            into it, which opens gaps wherever the last dodge left them (seen up to 1.7 rad/s in
            joint velocity), and on seed-0 trajectory 1 every line-search trial of several
            consecutive replans was then rejected. The presets: "none" for the normalised sensor
            sets, "contain" for ``cps_unnormalized``.
    """

    PATH: ClassVar[str] = "MPCConfig.solver"
    RANGES: ClassVar[Mapping[str, Range]] = {
        "max_iter": Range(1),
        "warmup_iter": Range(1),
        "standing_iter": Range(1),
        "standing_tol": Range(0.0),
        "dodge_iter": Range(1),
        "dodge_seeds": Range(unit="rad"),
        "time_budget": Range(0.0, lo_open=True, unit="s"),
        "reg_init": Range(0.0),
        "recovery_margin": Range(0.0, unit="m"),
    }

    max_iter: int = 2
    warmup_iter: int = 10
    standing_iter: int | None = None
    standing_tol: float | None = None
    dodge_iter: int = 30
    dodge_seeds: tuple[str | Mapping[str, float], ...] = ()
    dodge_steps: tuple[str, ...] = ()
    recovery_step: bool = False
    recovery_margin: float = 0.02
    dodge_score: Literal["cost", "clearance"] = "cost"
    time_budget: float | None = None
    reg_init: float = 0.0
    reg_vxx: bool = False
    adaptive_line_search: bool = False
    bounded: bool = True
    effort_bounds: Literal["none", "contain", "clip"] = "none"

    def _check_together(self) -> None:
        names = [seed for seed in self.dodge_seeds if isinstance(seed, str)]
        twice = sorted({name for name in names if names.count(name) > 1})
        if twice:
            raise InvalidInputError(f"{self.PATH}.dodge_seeds lists {twice} twice")
        twice = sorted({name for name in self.dodge_steps if self.dodge_steps.count(name) > 1})
        if twice:
            raise InvalidInputError(f"{self.PATH}.dodge_steps lists {twice} twice")


@_refuse_unknown_keywords
@dataclass(frozen=True, kw_only=True)
class ReplanSettings(_Group):
    """The receding horizon: when replans happen, where each starts from, and what reaches the
    actuators between them.

    Attributes:
        replan_rate: replans per second [Hz]; between replans the last plan's feed-forward (and
            ``feedback_gain`` times its feedback) is applied.
        feedback_gain: scale of the Riccati feedback applied between replans,
            ``u = u_ff + feedback_gain K (x ⊖ x_plan)``, in [0, 1]. 0: in closed loop with MuJoCo
            the full feedback (1.0) made the targets jitter (action magnitude ~0.3 per step) and
            the robot fall or get hit, while feed-forward only dodged (issue-5 notes).
        warm_start: how a replan starts from the last plan. "shift": the plan shifted by
            ``round(elapsed / dt)`` knots, its tail held (knots of equal duration only).
            "interpolate": controls and states resampled at the new knot times
            (``AvoidMPC._warm_start``); the interpolated states do not follow the dynamics, so
            FDDP starts with gaps: on the paper's grid this made the robot fall after dodges that
            the shifted plan held (trajectories 4 and 5 of the seed-0 set). Rolling the resampled
            controls out from the observed state instead diverged (solver failures). None:
            "shift" on a uniform grid, "interpolate" on the others.
        targets: how the plan's position targets reach the actuators between replans. "hold":
            each knot's target held over its knot, as the knot model assumes; they jump at every
            knot boundary and at every replan. "smooth": linear between the knots' midpoints (each
            knot's mean target stays close to the planned one), and a new plan blended in from the
            one it replaces over the first knot's duration.
        lookahead: where a plan starts, for a planner whose plans act only after their compute
            time (:func:`~wbc_avoid.sim.run_episode` with ``realtime``). None: at the observation,
            as the synchronous loop applies it. A time c [s] in [0, horizon]: at the observation's
            time + c, from the state predicted there (the observed state rolled out under the
            applied plan's targets, which act until the new plan arrives, in steps of
            ``AvoidMPC.PREDICT_DT``; c is rounded to a whole number of them), with the obstacle
            predicted from there on. "measured": c is the median wall time of the episode's last
            five replans (0 before the first).
        standing_after: when a replan counts as standing, for
            :attr:`SolverSettings.standing_iter` and :attr:`CostSettings.standing_weights`:
            "pass" when no knot has the predicted obstacle within reach, and also once the
            obstacle is past its closest approach (its predicted distance to the observed base
            grows along the whole horizon), while the avoidance terms still count at the knots
            where it is in reach; "reach" only in the first case (the rule behind the session-11
            ``standing_iter`` figures).
        prepare: how much of each replan a real-time loop runs before its observation (the
            real-time iteration of Diehl et al. 2005), in :meth:`~wbc_avoid.mpc.AvoidMPC.prepare`:
            the warm start shifted to the time the next observation will be taken, the obstacle
            predicted from the latest observation, the avoidance gating and weights, and then
            "derivatives": the first iteration's evaluation, derivatives and backward pass, none
            of which reads the initial state; "iterations": every iteration but the last line
            search, from the state predicted at the observation's time (the observed state rolled
            out under the targets that act until then, as for ``lookahead``), then the last
            iteration's derivatives and backward pass. The feedback phase
            (:meth:`~wbc_avoid.mpc.AvoidMPC.plan`) sets the observed state and goes on from the
            prepared line search. "none": a replan is one solve after its observation. Without a
            preparation (the synchronous loop) every mode solves as "none" does.
    """

    PATH: ClassVar[str] = "MPCConfig.replan"
    RANGES: ClassVar[Mapping[str, Range]] = {
        "replan_rate": Range(0.0, lo_open=True, unit="Hz"),
        "feedback_gain": Range(0.0, 1.0),
        "lookahead": Range(0.0, unit="s"),
    }

    replan_rate: float = 50.0
    feedback_gain: float = 0.0
    warm_start: Literal["shift", "interpolate"] | None = None
    targets: Literal["hold", "smooth"] = "hold"
    lookahead: float | Literal["measured"] | None = None
    standing_after: Literal["pass", "reach"] = "pass"
    prepare: Literal["none", "derivatives", "iterations"] = "none"


@_refuse_unknown_keywords
@dataclass(frozen=True, kw_only=True)
class CostSettings(_Group):
    """The cost of each knot: the standing terms of Table V, the avoidance terms of the sensor set
    and the optional terms, with their weights, margins and variants.

    Attributes:
        weights: the weight table of the standing and avoidance terms: "paper" (Table V) or
            "code" (the reference task file).
        smooth: the smooth variants of the avoidance terms.
        tof_inside: what a ToF sensor inside the predicted obstacle reads
            (:class:`~wbc_avoid.costs.avoidance.AvoidanceConfig`): "signed" its signed surface
            distance, "none" no hit (the task code: a predicted collision then costs nothing).
        cps_inside: the capacitance z = 1 / max(1 cm, d) below its floor (forms that use z:
            ``cps_unnormalized``): "linear" its tangent continuation, growing with a predicted
            penetration, "floor" the task code's constant (no gradient there).
        skin_faults: build per-site skin-fault parameters into the avoidance terms
            (:class:`~wbc_avoid.costs.avoidance.AvoidanceConfig` ``faults``), so that
            ``AvoidMPC.set_skin_faults`` can give each episode its faults (the robustness figures'
            skin perturbations, :mod:`wbc_avoid.perturbation`). False: the nominal terms, which
            take no faults.
        avoidance_margin: avoidance terms are evaluated only at the knots where the predicted
            obstacle is within ``skin_reach + sensing_range + radius + avoidance_margin`` [m] of
            the base position of the warm start; elsewhere every sensor is out of range, so the
            terms are exactly zero and are switched off (no evaluation). The margin covers the
            base motion of one replan. None: always evaluate.
        effort_weight: weight of an actuator-effort term ``(Kp (u - q_j) - Kd v_j) / tau_max``
            (quadratic). Not in the paper (0 gives the paper's cost): it keeps the targets near
            what the PD loop can track.
        effort_limit_weight: weight of an ``effort_limit`` term, ``±tau / tau_max - (1 -
            effort_limit_margin)`` per joint with the rectify norm (MuJoCo clips the PD torque at
            the limit, the knot model does not); 0 leaves it out. Not in the paper. The presets:
            :data:`EFFORT_LIMIT_WEIGHT` where :attr:`SolverSettings.effort_bounds` is "none",
            else 0. With the effort box on, 1000 did as the capture-point term (4 / 11 / 2 in the
            first 17 seed-0 trajectories vs 5 / 7 / 5).
        effort_limit_margin: fraction of the effort limit, in [0, 1), below it where the
            ``effort_limit`` term starts.
        contact_weight: weight of the contact wrench cone of both feet (rectify norm). Not in
            the paper (0 gives the paper's cost): it keeps the planned foot wrenches inside what
            the floor can deliver (no pulling, friction, centre of pressure in the sole). These
            defaults (1000, ``contact_smoothing`` 0.05, ``max_iter`` 2) against (100, 0.01, 1):
            42 % vs 24 % success on the 100 seed-0 trajectories (28 vs 54 hits), 28 % vs 17 % on
            the 100 of seed 1; the CoP limit must weigh more than a predicted hit, or the plan
            dodges by leaning past the toes and falls.
        contact_smoothing: parameter p (> 0) of the contact terms' rectify norm.
        capture_weight: weight of the ``capture_point`` term (capture point outside the support
            rectangle of the soles, rectify norm;
            :func:`~wbc_avoid.costs.standing.capture_point_residual`) at the knots starting at or
            after ``capture_after`` and at the terminal knot. Not in the paper; 0 leaves it out.
            Most failures of the defaults are falls 0.5-2.5 s after a dodge that left the capture
            point past the toes; on the first seed-0 trajectories the term turned falls into hits
            instead (weight 100: 4 successes / 10 hits / 2 falls in 16 vs 5 / 6 / 5 without;
            weight 1000 from 0.5 s on: 5 / 12 / 2 in 19 vs 7 / 7 / 5), so it is opt-in.
        capture_margin: inset [m] of the ``capture_point`` term's support rectangle.
        capture_after: start [s] of the knots with the ``capture_point`` term, in [0, horizon]
            (0: every knot; the horizon: the terminal knot only, also where the knots end short
            of it).
        clearance_weight: weight of a ``clearance`` term, ``clearance_margin - clearance`` [m] of
            every collision shape of the robot against the predicted obstacle sphere (coal;
            rectify norm), at the knots where the avoidance terms are on. Not in the paper, and not
            a skin reading: it sees the obstacle's true geometry against the whole body, so it is
            an oracle for diagnosis (how well the solver dodges when the cost sees every
            collision), not a sensor configuration. 0 leaves it out.
        clearance_margin: distance [m] below which the ``clearance`` term costs.
        tail_value: duration [s] of standing past the horizon whose cost the terminal knot adds,
            as a ``tail_value`` term: the quadratic model, at home (home targets, no obstacle),
            of the cost-to-go of ``tail_value`` more seconds of running knots of ``dt`` (with the
            costs of a knot at the horizon's end) and the terminal knot, from a Riccati sweep of
            that standing problem (:func:`~wbc_avoid.task.tail_value_term`; an LQR terminal
            value), 0 or in [dt, 10]. Built with the usual weights (not ``standing_weights``). Not
            in the paper; 0 leaves it out. It lets a shorter horizon keep the balance the long
            one buys (``benchmarks/RESULTS.md``, "Real time: a standing tail's LQR value").
        weight_overrides: cost term name -> weight (before the dt scaling of running knots), for
            any term of the knots (standing, avoidance, effort, contact, ...); ``AvoidMPC``
            refuses names of no term.
        standing_weights: cost term name -> weight (before the dt scaling of running knots) at the
            replans that count as standing (:attr:`ReplanSettings.standing_after`): the recovery
            after a dodge, and the standing before an obstacle is near. At the other replans each
            term has its usual weight. ``capture_point`` may be named with ``capture_weight`` 0:
            the term is then built at its knots (``capture_after``) and counts only at those
            replans. Avoidance terms cannot be named (they are off there). {}: no change. The
            presets: ``{"capture_point": 1e4}`` for ``cps_unnormalized`` (its bowing dodges fall
            less: 35 % / 23 % on the two 100-trajectory sets against 26 % / 19 %,
            ``benchmarks/RESULTS.md``, session 12), {} for the others.
        swing_weight: weight of the ``swing_foot`` term (quadratic;
            :class:`~wbc_avoid.costs.swing.SwingFootResidual`) of the knots where a sole of the
            contact schedule swings and of the first knot after it lands (``AvoidMPC.set_steps``).
        swing_velocity_scale: c_v [s] of that term's velocity rows (> 0).
        compiled_costs: evaluate the running knots' costs as one CasADi function of the state per
            knot, mapped over the horizon (:mod:`wbc_avoid.costs.compiled_knot`; the features from
            symbolic kinematics instead of Pinocchio, the contact-force terms numerically): "vm" in
            CasADi's virtual machine, "c" C-compiled (gcc, cached on disk; the first build takes
            minutes). None: the numeric batch. Same plans up to rounding.
    """

    PATH: ClassVar[str] = "MPCConfig.costs"
    RANGES: ClassVar[Mapping[str, Range]] = {
        "avoidance_margin": Range(0.0, unit="m"),
        "effort_weight": Range(0.0),
        "effort_limit_weight": Range(0.0),
        "effort_limit_margin": Range(0.0, 1.0, hi_open=True),
        "contact_weight": Range(0.0),
        "contact_smoothing": Range(0.0, lo_open=True),
        "capture_weight": Range(0.0),
        "capture_margin": Range(0.0, unit="m"),
        "capture_after": Range(0.0, unit="s"),
        "clearance_weight": Range(0.0),
        "clearance_margin": Range(0.0, unit="m"),
        "tail_value": Range(0.0, 10.0, unit="s"),
        "weight_overrides": Range(0.0),
        "standing_weights": Range(0.0),
        "swing_weight": Range(0.0),
        "swing_velocity_scale": Range(0.0, lo_open=True, unit="s"),
    }

    weights: Literal["paper", "code"] = "paper"
    smooth: bool = False
    tof_inside: Literal["signed", "none"] = "signed"
    cps_inside: Literal["linear", "floor"] = "linear"
    skin_faults: bool = False
    avoidance_margin: float | None = 0.3
    effort_weight: float = 10.0
    effort_limit_weight: float = EFFORT_LIMIT_WEIGHT
    effort_limit_margin: float = 0.1
    contact_weight: float = 1000.0
    contact_smoothing: float = 0.05
    capture_weight: float = 0.0
    capture_margin: float = 0.03
    capture_after: float = 0.0
    clearance_weight: float = 0.0
    clearance_margin: float = 0.05
    tail_value: float = 0.0
    weight_overrides: Mapping[str, float] = field(default_factory=FrozenMap)
    standing_weights: Mapping[str, float] = field(default_factory=FrozenMap)
    swing_weight: float = 1000.0
    swing_velocity_scale: float = 0.1
    compiled_costs: Literal["vm", "c"] | None = None


_GROUPS: dict[str, type[_Group]] = {
    "transcription": Transcription,
    "solver": SolverSettings,
    "replan": ReplanSettings,
    "costs": CostSettings,
}
_GROUP_OF: dict[str, str] = {f.name: group for group, cls in _GROUPS.items() for f in dataclasses.fields(cls)}
assert len(_GROUP_OF) == sum(len(dataclasses.fields(cls)) for cls in _GROUPS.values()), "a field name in two groups"
_FOLLOWS_PRESET = ("effort_bounds", "effort_limit_weight", "standing_weights")
"""Flat options whose None means the base configuration's value."""


@_refuse_unknown_keywords
@dataclass(frozen=True)
class MPCConfig:
    """The settings of :class:`~wbc_avoid.mpc.AvoidMPC` (all but the robot, the sensor set, the
    sensing range and the obstacle model), in four groups.

    ``MPCConfig()`` is the preset of the normalised sensor sets; :data:`PRESETS` and
    :func:`preset` give each sensor set's, :meth:`from_options` and :meth:`with_options` apply
    flat options by field name, ``dataclasses.replace`` builds variants of a group.

    Attributes:
        transcription: the knot grid and the knot model.
        solver: iterations, budget, bounds and dodge starts of each replan.
        replan: schedule, warm start and targets between replans.
        costs: the cost terms' weights, margins and variants.
    """

    transcription: Transcription = field(default_factory=Transcription)
    solver: SolverSettings = field(default_factory=SolverSettings)
    replan: ReplanSettings = field(default_factory=ReplanSettings)
    costs: CostSettings = field(default_factory=CostSettings)

    def __post_init__(self) -> None:
        for name, cls in _GROUPS.items():
            value = getattr(self, name)
            if not isinstance(value, cls):
                raise InvalidInputError(f"MPCConfig.{name} must be a {cls.__name__}, got {type(value).__name__} {value!r}")
        horizon = self.transcription.horizon
        lookahead = self.replan.lookahead
        if isinstance(lookahead, float) and lookahead > horizon:
            raise InvalidInputError(f"MPCConfig.replan.lookahead must be at most the horizon ({horizon:g} s), got {lookahead!r}")
        if self.costs.capture_after > horizon:
            raise InvalidInputError(
                f"MPCConfig.costs.capture_after must be at most the horizon ({horizon:g} s), got {self.costs.capture_after!r}"
            )
        tail, dt = self.costs.tail_value, self.transcription.dt
        if 0.0 < tail < dt:
            raise InvalidInputError(f"MPCConfig.costs.tail_value must be 0 or at least one knot of dt = {dt:g} s, got {tail!r}")
        if self.replan.warm_start == "shift" and not self.transcription.uniform:
            raise InvalidInputError(
                "MPCConfig.replan.warm_start='shift' needs knots of equal duration (MPCConfig.transcription.n_knots=None)"
            )

    @staticmethod
    def option_names() -> tuple[str, ...]:
        """Every flat option (field) name, in group order."""
        return tuple(_GROUP_OF)

    @classmethod
    def from_options(cls, sensors: str = "cps", **options) -> MPCConfig:
        """The preset of the sensor set ``sensors`` (:data:`PRESETS`) with flat ``options`` by
        field name (:meth:`with_options`)."""
        return preset(sensors).with_options(**options)

    def with_options(self, **options) -> MPCConfig:
        """This configuration with flat ``options`` (``max_iter=1``, ``n_knots=24``, ...) set in
        their groups.

        None for ``effort_bounds``, ``effort_limit_weight`` or ``standing_weights`` keeps this
        configuration's value. ``effort_bounds`` given without ``effort_limit_weight`` sets it too
        (:data:`EFFORT_LIMIT_WEIGHT` for "none", else 0) where this configuration's weight is the
        one its own ``effort_bounds`` implies; a weight set otherwise is kept. An unknown name raises InvalidInputError
        listing the known ones, the closest first.
        """
        for name in options:
            if name not in _GROUP_OF:
                raise _unknown_name("MPCConfig", name, _GROUP_OF, "option")
        options = {k: v for k, v in options.items() if not (k in _FOLLOWS_PRESET and v is None)}
        if "effort_bounds" in options and "effort_limit_weight" not in options:
            implied = EFFORT_LIMIT_WEIGHT if self.solver.effort_bounds == "none" else 0.0
            if self.costs.effort_limit_weight == implied:  # a weight set on purpose is kept
                options["effort_limit_weight"] = EFFORT_LIMIT_WEIGHT if options["effort_bounds"] == "none" else 0.0
        by_group: dict[str, dict[str, Any]] = {}
        for name, value in options.items():
            by_group.setdefault(_GROUP_OF[name], {})[name] = value
        return dataclasses.replace(self, **{g: dataclasses.replace(getattr(self, g), **kw) for g, kw in by_group.items()})

    def options(self) -> dict[str, Any]:
        """Every field as a flat option, in plain Python types (dicts and lists, JSON-ready):
        ``MPCConfig.from_options(s, **c.options()) == c`` for any sensor set s."""

        def plain(value):
            if isinstance(value, Mapping):
                return {k: plain(v) for k, v in value.items()}
            if isinstance(value, tuple):
                return [plain(v) for v in value]
            return value

        return {name: plain(getattr(getattr(self, group), name)) for name, group in _GROUP_OF.items()}


_NORMALISED = MPCConfig()
PRESETS: Mapping[str, MPCConfig] = FrozenMap(
    {
        "cps": _NORMALISED,
        "tof": _NORMALISED,
        "cps+tof": _NORMALISED,
        "cps_unnormalized": MPCConfig(
            solver=SolverSettings(effort_bounds="contain"),
            costs=CostSettings(effort_limit_weight=0.0, standing_weights={"capture_point": 1e4}),
        ),
    }
)
"""The configuration of each sensor set, with the paper's weights (measured on both trajectory sets:
issue-5 notes). The normalised sets: the joint-range box with the ``effort_limit`` term; the
unnormalized form: the "contain" effort box without it, and a ``capture_point`` term at the
standing replans."""


def preset(sensors: str, weights: str = "paper") -> MPCConfig:
    """The configuration of the sensor set ``sensors`` (:data:`PRESETS`) with the ``weights`` table:
    "paper" (Table V) or "code" (the reference task file)."""
    if sensors not in PRESETS:
        raise InvalidInputError(f"unknown sensor set {sensors!r}; choose from {tuple(PRESETS)}")
    return PRESETS[sensors].with_options(weights=weights)
