"""The package's exceptions and its one rule for a number input (``finite_number``), which every
entry point that takes a number applies alike."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from wbc_avoid import AvoidMPC, InvalidInputError
from wbc_avoid.config import MPCConfig
from wbc_avoid.errors import finite_number, finite_vector
from wbc_avoid.observation import Observation
from wbc_avoid.perturbation import Perturbation
from wbc_avoid.sim import EpisodeConfig

NUMBERS = [0.5, 1, np.float64(0.5), np.float32(0.5), np.int64(1), Fraction(1, 2)]
NOT_NUMBERS = [True, np.bool_(True), "0.5", None, float("nan"), float("inf"), np.float32("-inf"), [0.5], 1 + 0j]


@pytest.mark.parametrize("value", NUMBERS)
def test_finite_numbers(value):
    assert finite_number(value)


@pytest.mark.parametrize("value", NOT_NUMBERS, ids=repr)
def test_not_finite_numbers(value):
    assert not finite_number(value)


ENTRY_POINTS = [
    "Observation.time",
    "EpisodeConfig.duration",
    "EpisodeConfig.latency",
    "Perturbation.amount",
    "AvoidMPC.replan_due",
    "AvoidMPC.sensing_range",
    "MPCConfig.transcription.horizon",
]


def _call(h12, where: str):
    """The entry point ``where`` as a call of one number (valid at 0.5)."""
    q, v = np.array(h12.q_home), np.zeros(h12.nv)
    return {
        "Observation.time": lambda x: Observation(x, q, v, np.zeros(3), np.zeros(3)),
        "EpisodeConfig.duration": lambda x: EpisodeConfig(duration=x),
        "EpisodeConfig.latency": lambda x: EpisodeConfig(realtime=True, latency=x),
        "Perturbation.amount": lambda x: Perturbation("mass_scale", x),
        "AvoidMPC.replan_due": lambda x: AvoidMPC(h12, horizon=0.045).replan_due(x),
        "AvoidMPC.sensing_range": lambda x: AvoidMPC(h12, sensing_range=x, horizon=0.045),
        "MPCConfig.transcription.horizon": lambda x: MPCConfig.from_options(horizon=x),
    }[where]


@pytest.mark.parametrize("where", ENTRY_POINTS)
def test_every_entry_point_takes_the_same_numbers(h12, where):
    """numpy's floats and fractions are numbers at every entry point; bools (numpy's too),
    strings, NaN and Inf at none (they used to disagree: some took int | float only, refusing
    np.float32, others any numbers.Real)."""
    call = _call(h12, where)
    for value in (0.5, np.float32(0.5), Fraction(1, 2)):
        call(value)
    for value in (True, np.bool_(True), "0.5", float("nan"), float("inf")):
        with pytest.raises(InvalidInputError):
            call(value)


def test_numbers_are_stored_as_floats(h12):
    """What the checks accept is stored as a Python float (no Fraction or np.float32 downstream)."""
    q, v = np.array(h12.q_home), np.zeros(h12.nv)
    assert type(Observation(Fraction(1, 2), q, v, np.zeros(3), np.zeros(3)).time) is float
    config = EpisodeConfig(duration=np.float32(0.5), realtime=True, latency=Fraction(1, 50))
    assert all(type(getattr(config, n)) is float for n in ("duration", "fall_height", "clearance_range", "latency"))
    assert type(Perturbation("push", np.int64(50)).amount) is float


def test_finite_vector_checks_size_and_values_and_names_the_field():
    np.testing.assert_array_equal(finite_vector([1, 2.5, -3], 3, "p"), [1.0, 2.5, -3.0])
    np.testing.assert_array_equal(finite_vector(np.array([[1.0], [2.0]]), 2, "p"), [1.0, 2.0])
    for bad in ([1.0, 2.0], [1.0, np.nan, 3.0], [1.0, np.inf, 3.0], "abc", None, [[1.0, 2.0], [3.0, 4.0]]):
        with pytest.raises(InvalidInputError, match=r"^obstacle centre must be 3 finite numbers, got"):
            finite_vector(bad, 3, "obstacle centre")
