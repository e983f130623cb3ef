"""benchmarks/skin_coverage.py: the shape a launch first touches and whether the CPS skin reads it before."""

from __future__ import annotations

import ast

import numpy as np
import pinocchio as pin
import pytest
from conftest import load_benchmark

from wbc_avoid.evaluation import make_controller, run_grid
from wbc_avoid.launcher import aimed_trajectory, load_trajectories
from wbc_avoid.sim import EpisodeConfig


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("skin_coverage")


def test_head_shot_is_blind_and_torso_shot_is_not(h12, bench):
    data = h12.model.createData()
    pin.framesForwardKinematics(h12.model, data, h12.q_home)
    torso = data.oMf[h12.model.getFrameId("torso_link")]
    head = torso.act(np.array([0.02, 0.0, 0.6]))  # the head sphere's centre (generate.py), no skin on it
    chest = data.oMf[h12.frame_id("cps_torso_link_04")].translation  # front of the torso box
    start = np.array([2.5, 0.0, 0.0])
    shots = [aimed_trajectory(start + [0, 0, head[2]], head, 5.0, 0), aimed_trajectory(start + [0, 0, chest[2]], chest, 5.0, 1)]
    miss = aimed_trajectory(start + [0, 0, chest[2]], chest + [0.0, 1.5, 0.0], 5.0, 2)
    out = bench.first_contacts(h12, [*shots, miss])
    (g_head, s_head), (g_chest, s_chest) = out[0], out[1]
    assert g_head == "head_sphere" and s_head > 0.15  # no CPS site within 0.15 m when it touches
    assert g_chest == "torso_box" and s_chest < 0.02  # it lands on the sites
    assert out[2] == (None, None)


def test_main_splits_the_hits_of_a_results_file(h12, bench, tmp_path, capsys):
    trajectories = load_trajectories(bench.HERE / "trajectories.json", h12)[:3]
    out = tmp_path / "results.csv"  # the flat export of the results folder tmp_path
    run_grid(
        tmp_path, make_controller, "hold", ["cps"], [0.15], trajectories, workers=1, episode=EpisodeConfig(duration=1.0), progress=False
    )
    assert bench.main(["--range", "0.15", "--results", str(out)]) == 0
    text = capsys.readouterr().out
    assert "first shape touched: " in text and "blind at 0.15 m: [" in text
    blind = ast.literal_eval(text.split("blind at 0.15 m: ")[1].splitlines()[0])
    n_blind = len([k for k in blind if k < 3])  # trajectory 0 of the seed-0 set is a blind launch at home
    assert n_blind >= 1 and f"cps at 0.15 m, 3 episodes: 3 hits, {n_blind} of them blind launches" in text  # hold: all hit
    with pytest.raises(SystemExit):
        bench.main(["--range", "-1"])
