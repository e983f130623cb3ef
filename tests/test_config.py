"""MPCConfig: every field checked with an error naming it, immutability, the sensor sets' presets,
flat options, AvoidMPC built from a configuration or from flat options alike; the knot grid."""

from __future__ import annotations

import dataclasses
import json
import pickle
import re

import numpy as np
import pytest

from wbc_avoid import AvoidMPC, CostSettings, InvalidInputError, MPCConfig, ReplanSettings, SolverSettings, Transcription
from wbc_avoid.config import EFFORT_LIMIT_WEIGHT, PRESETS, FrozenMap, knot_durations, preset
from wbc_avoid.costs.avoidance import SENSOR_SETS

GROUPS = {"transcription": Transcription, "solver": SolverSettings, "replan": ReplanSettings, "costs": CostSettings}

# AvoidMPC's settings and their defaults, as plain numbers (the normalised sensor sets)
DEFAULTS = {
    "horizon": 1.0, "dt": 0.015, "n_knots": None, "pd_theta": 1.0,
    "max_iter": 2, "warmup_iter": 10, "standing_iter": None, "standing_tol": None, "dodge_iter": 30, "dodge_seeds": [],
    "dodge_steps": [], "recovery_step": False, "recovery_margin": 0.02, "dodge_score": "cost",
    "time_budget": None, "reg_init": 0.0, "reg_vxx": False, "adaptive_line_search": False, "bounded": True,
    "effort_bounds": "none",
    "replan_rate": 50.0, "feedback_gain": 0.0, "warm_start": None, "targets": "hold", "lookahead": None, "standing_after": "pass",
    "prepare": "none",
    "weights": "paper", "smooth": False, "tof_inside": "signed", "cps_inside": "linear", "skin_faults": False,
    "avoidance_margin": 0.3, "effort_weight": 10.0, "effort_limit_weight": 100.0, "effort_limit_margin": 0.1,
    "contact_weight": 1000.0, "contact_smoothing": 0.05, "capture_weight": 0.0, "capture_margin": 0.03, "capture_after": 0.0,
    "clearance_weight": 0.0, "clearance_margin": 0.05, "tail_value": 0.0, "weight_overrides": {}, "standing_weights": {},
    "swing_weight": 1000.0, "swing_velocity_scale": 0.1, "compiled_costs": None,
}  # fmt: skip


COUNTS = ("max_iter", "warmup_iter", "standing_iter", "dodge_iter")  # iteration counts: integers >= 1
POSITIVE = (("transcription", "horizon"), ("transcription", "dt"), ("replan", "replan_rate"))  # finite numbers > 0
BAD_LOOKAHEADS = ("soon", True, -0.01, float("nan"), float("inf"), 0.5, [0.04])  # 0.5: beyond the horizon of 0.3 s


def named(path: str) -> str:
    """A pattern for an error message that starts with the field ``MPCConfig.<path>``."""
    return "^" + re.escape(f"MPCConfig.{path}")


@pytest.mark.parametrize("bad", ["two", 1.5, True, 0, -1, None, 2.0])
def test_max_iter_must_be_an_integer_of_at_least_one(bad):
    message = f"MPCConfig.solver.max_iter must be an integer >= 1, got {bad!r}"
    for build in (lambda: MPCConfig.from_options("cps", max_iter=bad), lambda: SolverSettings(max_iter=bad)):
        with pytest.raises(InvalidInputError) as err:
            build()
        assert str(err.value) == message


@pytest.mark.parametrize(
    ("options", "path"),
    [
        *[({name: bad}, f"{group}.{name}") for group, name in POSITIVE for bad in (0.0, -1.0, float("nan"), float("inf"), True, "0.2")],
        ({"horizon": 0.01}, "transcription.horizon"),  # shorter than one knot of dt
        ({"n_knots": 2.5}, "transcription.n_knots"),
        ({"n_knots": 0}, "transcription.n_knots"),
        ({"horizon": 0.1, "n_knots": 16}, "transcription.n_knots"),  # 16 knots of 15 ms exceed 0.1 s
        ({"pd_theta": 0.25}, "transcription.pd_theta"),
        *[({name: bad}, f"solver.{name}") for name in COUNTS for bad in (0, 1.5, True, -1, "two")],
        ({"standing_tol": -1.0}, "solver.standing_tol"),
        ({"time_budget": "0.01"}, "solver.time_budget"),
        ({"time_budget": 0.0}, "solver.time_budget"),
        ({"reg_init": -1.0}, "solver.reg_init"),
        ({"bounded": 1}, "solver.bounded"),
        ({"adaptive_line_search": "yes"}, "solver.adaptive_line_search"),
        ({"reg_vxx": 1}, "solver.reg_vxx"),
        ({"effort_bounds": "widen"}, "solver.effort_bounds"),
        ({"dodge_score": "head"}, "solver.dodge_score"),
        ({"dodge_score": 1}, "solver.dodge_score"),
        ({"dodge_seeds": "crouch"}, "solver.dodge_seeds"),
        ({"dodge_seeds": [5]}, "solver.dodge_seeds[0]"),
        ({"dodge_seeds": [{"left_knee_joint": float("nan")}]}, "solver.dodge_seeds[0]['left_knee_joint']"),
        ({"dodge_seeds": ["crouch", "crouch"]}, "solver.dodge_seeds"),
        ({"feedback_gain": 2.0}, "replan.feedback_gain"),
        ({"warm_start": "guess"}, "replan.warm_start"),
        ({"horizon": 0.3, "n_knots": 8, "warm_start": "shift"}, "replan.warm_start"),  # needs equal knots
        ({"targets": "spline"}, "replan.targets"),
        ({"standing_after": "later"}, "replan.standing_after"),
        *[({"horizon": 0.3, "lookahead": bad}, "replan.lookahead") for bad in BAD_LOOKAHEADS],
        ({"weights": "task"}, "costs.weights"),
        ({"smooth": "false"}, "costs.smooth"),
        ({"tof_inside": "zero"}, "costs.tof_inside"),
        ({"cps_inside": 1}, "costs.cps_inside"),
        ({"skin_faults": 0}, "costs.skin_faults"),
        ({"avoidance_margin": -1.0}, "costs.avoidance_margin"),
        ({"effort_weight": -1.0}, "costs.effort_weight"),
        ({"effort_weight": True}, "costs.effort_weight"),
        ({"effort_weight": "1"}, "costs.effort_weight"),
        ({"effort_limit_weight": -1.0}, "costs.effort_limit_weight"),
        ({"effort_limit_margin": 1.0}, "costs.effort_limit_margin"),
        ({"contact_weight": -1.0}, "costs.contact_weight"),
        ({"contact_smoothing": 0.0}, "costs.contact_smoothing"),
        ({"capture_weight": float("nan")}, "costs.capture_weight"),
        ({"capture_margin": -0.01}, "costs.capture_margin"),
        ({"capture_after": 2.0}, "costs.capture_after"),  # beyond the horizon
        ({"clearance_weight": -1.0}, "costs.clearance_weight"),
        ({"clearance_margin": float("nan")}, "costs.clearance_margin"),
        ({"tail_value": -1.0}, "costs.tail_value"),
        ({"tail_value": 11.0}, "costs.tail_value"),
        ({"tail_value": 0.01}, "costs.tail_value"),  # shorter than one knot of dt
        ({"weight_overrides": {"height": -1.0}}, "costs.weight_overrides['height']"),
        ({"weight_overrides": {1: 1.0}}, "costs.weight_overrides"),
        ({"standing_weights": {"height": True}}, "costs.standing_weights['height']"),
        ({"standing_weights": [("height", 1.0)]}, "costs.standing_weights"),
        ({"compiled_costs": "gcc"}, "costs.compiled_costs"),
    ],
)
def test_a_bad_value_raises_naming_its_field(options, path):
    with pytest.raises(InvalidInputError, match=named(path)):
        MPCConfig.from_options("cps", **options)


def test_messages_say_what_the_field_takes():
    for options, message in (
        ({"effort_weight": True}, "MPCConfig.costs.effort_weight must be a finite number >= 0, got True"),
        ({"dt": "1"}, "MPCConfig.transcription.dt must be a finite number > 0 [s], got '1'"),
        ({"weights": "task"}, "MPCConfig.costs.weights must be 'paper' or 'code', got 'task'"),
        ({"feedback_gain": 2.0}, "MPCConfig.replan.feedback_gain must be a finite number in [0, 1], got 2.0"),
        ({"lookahead": "soon"}, "MPCConfig.replan.lookahead must be a finite number >= 0 [s], 'measured' or None, got 'soon'"),
        ({"n_knots": 1.5}, "MPCConfig.transcription.n_knots must be an integer >= 1 or None, got 1.5"),
    ):
        with pytest.raises(InvalidInputError) as err:
            MPCConfig.from_options("cps", **options)
        assert str(err.value) == message


def test_unknown_names_raise_with_the_closest_known_ones_first():
    with pytest.raises(InvalidInputError, match=r"^MPCConfig: unknown option 'max_iters' \(did you mean 'max_iter'") as err:
        MPCConfig.from_options("cps", max_iters=3)
    listed = str(err.value).split("options: ", 1)[1].split(", ")
    assert listed[0] == "max_iter" and sorted(listed) == sorted(MPCConfig.option_names())
    with pytest.raises(InvalidInputError, match=r"^MPCConfig: unknown option 'sensing_range'"):
        MPCConfig.from_options("cps", sensing_range=0.2)  # AvoidMPC's own argument, not a setting
    with pytest.raises(InvalidInputError, match=r"^MPCConfig.solver: unknown field 'max_iters' \(did you mean 'max_iter'"):
        SolverSettings(max_iters=3)
    with pytest.raises(InvalidInputError, match=r"^MPCConfig.costs: unknown field 'weight'"):
        dataclasses.replace(CostSettings(), weight="code")


def test_groups_must_have_their_types():
    with pytest.raises(InvalidInputError, match=r"^MPCConfig.solver must be a SolverSettings, got dict"):
        MPCConfig(solver={"max_iter": 2})
    with pytest.raises(InvalidInputError, match=r"^MPCConfig.transcription must be a Transcription, got SolverSettings"):
        MPCConfig(transcription=SolverSettings())


def test_every_avoidmpc_setting_is_a_field_of_exactly_one_group():
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]  # unique: config.py asserts it at import
    assert sorted(names) == sorted(DEFAULTS) == sorted(MPCConfig.option_names())
    assert [f.name for f in dataclasses.fields(MPCConfig)] == list(GROUPS)


def test_frozen_immutable_and_hashable():
    weights = {"capture_point": 1e4}
    seed = {"left_knee_joint": 0.2}
    config = MPCConfig.from_options("cps", standing_weights=weights, dodge_seeds=["crouch", seed])
    weights["capture_point"], seed["left_knee_joint"] = 0.0, 0.0  # the inputs are copied
    assert config.costs.standing_weights == {"capture_point": 1e4}
    assert config.solver.dodge_seeds == ("crouch", {"left_knee_joint": 0.2})
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.solver.max_iter = 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.costs = CostSettings()
    with pytest.raises(TypeError):
        config.costs.standing_weights["height"] = 1.0
    assert isinstance(config.costs.standing_weights, FrozenMap) and isinstance(config.solver.dodge_seeds, tuple)
    twin = MPCConfig.from_options("cps", standing_weights={"capture_point": 1e4}, dodge_seeds=("crouch", {"left_knee_joint": 0.2}))
    assert twin == config and hash(twin) == hash(config) and len({config, twin, MPCConfig()}) == 2
    assert pickle.loads(pickle.dumps(config)) == config  # configurations travel to worker processes
    assert type(SolverSettings(max_iter=np.int64(3)).max_iter) is int  # numpy integers are integers, stored as int
    assert type(Transcription(horizon=1).horizon) is float  # an integer where a number is asked, stored as float


def test_presets_hold_the_defaults_of_each_sensor_set():
    assert set(PRESETS) == set(SENSOR_SETS)
    for sensors in ("cps", "tof", "cps+tof"):
        assert preset(sensors).options() == DEFAULTS
        assert PRESETS[sensors] == MPCConfig()
    unnormalized = {**DEFAULTS, "effort_bounds": "contain", "effort_limit_weight": 0.0, "standing_weights": {"capture_point": 1e4}}
    assert PRESETS["cps_unnormalized"].options() == unnormalized
    assert EFFORT_LIMIT_WEIGHT == 100.0
    assert preset("tof", "code").costs.weights == "code" and preset("tof", "code").solver == PRESETS["tof"].solver
    with pytest.raises(InvalidInputError, match="sonar"):
        preset("sonar")
    with pytest.raises(InvalidInputError, match=named("costs.weights")):
        preset("cps", "task")


def test_flat_options_land_in_their_groups():
    config = MPCConfig.from_options("tof", n_knots=24, max_iter=1, feedback_gain=0.5, capture_weight=3.0, weights="code")
    base = PRESETS["tof"]
    assert config.transcription == dataclasses.replace(base.transcription, n_knots=24)
    assert config.solver == dataclasses.replace(base.solver, max_iter=1)
    assert config.replan == dataclasses.replace(base.replan, feedback_gain=0.5)
    assert config.costs == dataclasses.replace(base.costs, capture_weight=3.0, weights="code")
    assert config.with_options(max_iter=4).solver.max_iter == 4 and config.with_options(max_iter=4).transcription.n_knots == 24
    assert config.transcription.knot_dts.shape == (24,) and not config.transcription.uniform


def test_effort_limit_weight_follows_an_overridden_effort_box():
    assert MPCConfig.from_options("cps", effort_bounds="contain").costs.effort_limit_weight == 0.0
    assert MPCConfig.from_options("cps_unnormalized", effort_bounds="none").costs.effort_limit_weight == 100.0
    assert MPCConfig.from_options("cps", effort_bounds="clip", effort_limit_weight=5.0).costs.effort_limit_weight == 5.0
    # a weight the base set on purpose is kept when only the box changes
    assert MPCConfig.from_options("cps", effort_limit_weight=50.0).with_options(effort_bounds="clip").costs.effort_limit_weight == 50.0
    # None: the preset's value (as AvoidMPC's keywords took it)
    for sensors in SENSOR_SETS:
        same = MPCConfig.from_options(sensors, effort_bounds=None, effort_limit_weight=None, standing_weights=None)
        assert same == PRESETS[sensors]


def test_options_round_trip_through_json():
    config = MPCConfig.from_options(
        "cps_unnormalized", n_knots=8, horizon=0.3, dodge_seeds=["crouch", {"torso_joint": 0.3}], weight_overrides={"height": 2.0},
        lookahead="measured", compiled_costs="vm",
    )  # fmt: skip
    text = json.dumps(config.options())
    assert MPCConfig.from_options("cps", **json.loads(text)) == config


def test_avoidmpc_from_a_config_or_from_flat_options_alike(h12):
    flat = {"horizon": 0.09, "max_iter": 3, "capture_weight": 20.0, "capture_after": 0.045, "weight_overrides": {"height": 7.0}}
    config = MPCConfig.from_options("cps", **flat)
    a, b = AvoidMPC(h12, config=config), AvoidMPC(h12, **flat)
    assert a.config == b.config == config
    assert (a.T, a.max_iter, a.standing_iter, a.warm_start) == (b.T, b.max_iter, b.standing_iter, b.warm_start) == (6, 3, 3, "shift")
    assert a.running[-1].costs.terms["height"].weight == 7.0 and "capture_point" in a.running[-1].costs
    # options on top of a configuration; the sensor set's preset without one
    assert AvoidMPC(h12, config=config, max_iter=1).config == config.with_options(max_iter=1)
    assert AvoidMPC(h12, sensors="cps_unnormalized", horizon=0.045).config == PRESETS["cps_unnormalized"].with_options(horizon=0.045)
    with pytest.raises(InvalidInputError, match="unknown option 'max_iters'"):
        AvoidMPC(h12, horizon=0.045, max_iters=1)
    with pytest.raises(InvalidInputError, match=named("solver.max_iter")):
        AvoidMPC(h12, horizon=0.045, max_iter="two")
    with pytest.raises(InvalidInputError, match="config must be an MPCConfig"):
        AvoidMPC(h12, config={"max_iter": 1})


def test_knot_durations():
    d = knot_durations(1.0, 0.015, 16)
    assert d.shape == (16,) and d.sum() == pytest.approx(1.0, abs=1e-12)
    assert d[0] == pytest.approx(0.015, rel=1e-9)
    ratios = d[1:] / d[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-9)  # geometric
    assert ratios[0] > 1.0
    np.testing.assert_allclose(knot_durations(1.0, 0.015), np.full(66, 0.015))  # the paper's 66 knots
    np.testing.assert_allclose(knot_durations(0.3, 0.1, 3), [0.1, 0.1, 0.1])
    for bad in (0, -2, 2.5):
        with pytest.raises(InvalidInputError, match="n_knots"):
            knot_durations(1.0, 0.015, bad)
