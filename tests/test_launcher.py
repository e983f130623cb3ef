"""Obstacle launcher: the paper's protocol, the committed trajectory sets, file validation."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from wbc_avoid import InvalidInputError
from wbc_avoid.launcher import LauncherConfig, load_trajectories, sample_trajectories, save_trajectories

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def test_protocol(h12):
    trajectories = sample_trajectories(h12, 200, seed=3)
    data = h12.model.createData()
    pin.framesForwardKinematics(h12.model, data, h12.q_home)
    centre = pin.centerOfMass(h12.model, data, h12.q_home)
    for t in trajectories:
        start = np.asarray(t.position)
        assert 2.0 <= np.linalg.norm(start - centre) <= 3.0
        assert start[2] >= 0.2
        assert 4.0 <= t.speed <= 6.0
        target = data.oMf[h12.frame_id(t.target_site)].translation
        p, _ = t.state_at(t.launch_time + t.flight_time)
        np.testing.assert_allclose(p, target, atol=1e-9)  # the ballistic arc reaches the site
        assert t.flight_time == pytest.approx(np.linalg.norm(target - start) / t.speed)
    # Targets are drawn over the whole skin.
    assert len({t.target_site for t in trajectories}) > 40


def test_same_seed_same_trajectories(h12):
    a, b = sample_trajectories(h12, 5, seed=11), sample_trajectories(h12, 5, seed=11)
    assert a == b
    assert a != sample_trajectories(h12, 5, seed=12)


@pytest.mark.parametrize(("name", "seed"), [("trajectories.json", 0), ("trajectories_seed1.json", 1)])
def test_committed_sets_regenerate(h12, name, seed):
    committed = load_trajectories(BENCH / name, h12)
    assert len(committed) == 100
    fresh = sample_trajectories(h12, 100, seed, LauncherConfig())
    for c, f in zip(committed, fresh, strict=True):
        assert (c.index, c.target_site) == (f.index, f.target_site)
        np.testing.assert_allclose(c.position + c.velocity, f.position + f.velocity, rtol=1e-12, atol=1e-12)


def test_round_trip(h12, tmp_path):
    trajectories = sample_trajectories(h12, 3, seed=0)
    save_trajectories(tmp_path / "t.json", trajectories)
    assert load_trajectories(tmp_path / "t.json", h12) == trajectories


def test_malformed_files_are_rejected(h12, tmp_path):
    bad = tmp_path / "bad.json"
    with pytest.raises(InvalidInputError, match="not found"):
        load_trajectories(tmp_path / "missing.json")
    bad.write_text("{not json")
    with pytest.raises(InvalidInputError, match="malformed"):
        load_trajectories(bad)
    good = json.loads((BENCH / "trajectories.json").read_text())
    row = dict(good["trajectories"][0])
    row["velocity"] = [1.0, "x", 2.0]
    bad.write_text(json.dumps({"trajectories": [row]}))
    with pytest.raises(InvalidInputError, match="velocity"):
        load_trajectories(bad)
    row = dict(good["trajectories"][0], target_site="cps_nowhere_00")
    bad.write_text(json.dumps({"trajectories": [row]}))
    with pytest.raises(InvalidInputError, match="cps_nowhere_00"):
        load_trajectories(bad, h12)
    # each field of an entry is checked for its type: the error names the field and the value
    for key, value in (
        ("index", "abc"),
        ("index", 1.7),
        ("index", True),
        ("index", -1),
        ("position", [True, False, True]),
        ("position", [1.0, 2.0]),
        ("velocity", [0.0, float("nan"), 0.0]),
        ("speed", False),
        ("speed", "5"),
        ("flight_time", -0.1),
        ("target_site", 3),
    ):
        row = dict(good["trajectories"][0], **{key: value})
        bad.write_text(json.dumps({"trajectories": [row]}))
        with pytest.raises(InvalidInputError, match=rf"entry 0 {key} must be .*got {re.escape(repr(value))}"):
            load_trajectories(bad)
    with pytest.raises(InvalidInputError, match=">= 1"):
        sample_trajectories(h12, 0, seed=0)
