"""benchmarks/head_shots.py: the shots it builds and its argument checks (the closed loop it runs:
tests/test_mpc.py, the head shot dodged by a step)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_benchmark, mujoco_at


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("head_shots")


def test_head_centre_is_the_head_sphere_at_home(bench, h12):
    d = mujoco_at(h12, h12.q_home)
    np.testing.assert_allclose(bench.head_centre(h12), d.geom_xpos[h12.mj_model.geom("head_sphere").id], atol=1e-9)
    assert bench._triples("3,0,1.6;0,3,1.6", "--starts") == [(3.0, 0.0, 1.6), (0.0, 3.0, 1.6)]
    assert len(bench.SHOTS) == 7


@pytest.mark.parametrize("argv", [["--starts", "3,0"], ["--offsets", "0,0,x"], ["--speed", "fast"]])
def test_main_rejects_bad_arguments(bench, argv, capsys):
    with pytest.raises(SystemExit):
        bench.main(argv)
    assert "error:" in capsys.readouterr().err
