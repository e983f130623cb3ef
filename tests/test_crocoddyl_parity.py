"""Parity with Crocoddyl on the benchmark's standing OCP (runs where crocoddyl is installed).

Crocoddyl 3.2.1's wheel needs pin 4.0.0: CI runs this file in a second environment
(``pip install ".[dev,crocoddyl]"``); elsewhere it is skipped.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

crocoddyl = pytest.importorskip("crocoddyl")

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("solver_vs_crocoddyl", BENCH / "solver_vs_crocoddyl.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["solver_vs_crocoddyl"] = module
    spec.loader.exec_module(module)
    return module


def test_versions_match():
    from importlib.metadata import version

    assert version("libpinocchio").split(".")[:2] == pin.__version__.split(".")[:2]


def test_knot_derivatives_match(h12, bench):
    ocp = bench.StandingOCP()
    ours = bench.build_ours(h12, ocp, 2)
    croc = bench.build_crocoddyl(h12, ocp, 2)
    rng = np.random.default_rng(0)
    x = np.array(ours.x0)
    x[7:28] += 0.05 * rng.standard_normal(21)
    x[28:] = 0.2 * rng.standard_normal(27)
    u = np.array(croc.runningModels[0].quasiStatic(croc.runningDatas[0], ours.x0), copy=True) + rng.standard_normal(21)
    cm, cd = croc.runningModels[0], croc.runningDatas[0]
    om = ours.running_models[0]
    od = om.create_data()
    cm.calc(cd, x, u)
    cm.calcDiff(cd, x, u)
    om.calc(od, x, u)
    om.calc_diff(od, x, u)
    np.testing.assert_allclose(od.xnext, cd.xnext, atol=1e-10)
    assert od.cost == pytest.approx(cd.cost, rel=1e-10)
    for name in ("Fx", "Fu", "Lx", "Lu", "Lxx", "Lxu", "Luu"):
        ours_d, croc_d = getattr(od, name), getattr(cd, name)
        err = np.linalg.norm(ours_d - croc_d) / max(np.linalg.norm(croc_d), 1.0)
        assert err < 1e-8, (name, err)


def test_fddp_same_final_cost(h12, bench):
    result = bench.run(8, h12, bench.StandingOCP(), max_iter=200, th_stop=1e-12)
    assert result["ours"]["converged"]
    assert result["cost_rel_diff"] < 1e-6, result
