"""Observations: field validation; the ballistic obstacle model; the module sits below mpc and sim."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import wbc_avoid
from wbc_avoid import InvalidInputError
from wbc_avoid.observation import BallisticObstacle, Observation


def test_observation_refuses_bad_fields():
    q = np.r_[np.zeros(3), 0.0, 0.0, 0.0, 1.0]
    good = {"time": 0.0, "q": q, "v": np.zeros(6), "obstacle_position": np.ones(3), "obstacle_velocity": np.zeros(3)}
    Observation(**good)
    for name, value, message in (
        ("time", float("nan"), "time must be a finite number"),
        ("time", float("inf"), "time must be a finite number"),
        ("time", True, "time must be a finite number"),
        ("time", "0.1", "time must be a finite number"),
        ("q", np.zeros((2, 7)), "q must be a 1-D array"),
        ("v", np.array(["a"] * 6), "v must be a 1-D array"),
        ("obstacle_position", np.zeros(2), r"obstacle_position must be shape \(3,\)"),
        ("obstacle_position", np.array([True, False, True]), r"obstacle_position must be shape \(3,\)"),
        ("obstacle_velocity", np.array([0.0, np.nan, 0.0]), r"obstacle_velocity\[1\] must be finite, got .*nan"),
        ("q", np.r_[np.zeros(6), np.inf], r"q\[6\] must be finite"),
    ):
        with pytest.raises(InvalidInputError, match=rf"Observation\.{message}"):
            Observation(**(good | {name: value}))


def test_ballistic_prediction():
    obs = Observation(0.0, np.zeros(28), np.zeros(27), np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 2.0]))
    p = BallisticObstacle().predict(obs, np.array([0.0, 0.5]))
    np.testing.assert_allclose(p[1], [1.5, 2.0, 3.0 + 1.0 - 0.5 * 9.81 * 0.25])


def test_mpc_does_not_import_sim():
    root = Path(wbc_avoid.__file__).resolve().parents[1]  # run from there: the child imports the package under test
    code = "import sys, wbc_avoid.mpc; print(wbc_avoid.mpc.__file__); print('wbc_avoid.sim' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root).stdout.splitlines()
    assert Path(out[0]).resolve() == root / "wbc_avoid" / "mpc.py"
    assert out[1] == "False"
