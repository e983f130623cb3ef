"""benchmarks/make_trajectories.py: the committed trajectory files are what the generator draws."""

from __future__ import annotations

import json

import pytest
from conftest import BENCHMARKS, load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("make_trajectories")


@pytest.mark.parametrize(("seed", "name"), [(0, "trajectories.json"), (1, "trajectories_seed1.json")])
def test_committed_files_are_up_to_date(bench, seed, name, capsys):
    assert bench.main(["--check", "--seed", str(seed), "--out", str(BENCHMARKS / name)]) == 0
    assert "up to date" in capsys.readouterr().out


def test_check_catches_a_changed_launch(bench, tmp_path, capsys):
    doc = json.loads((BENCHMARKS / "trajectories.json").read_text())
    out = tmp_path / "t.json"
    cases = {
        "numbers differ by 1e-06": lambda d: d["trajectories"][7]["velocity"].__setitem__(1, d["trajectories"][7]["velocity"][1] + 1e-6),
        "target": lambda d: d["trajectories"][3].__setitem__("target_site", "cps_pelvis_00"),
        "99 trajectories": lambda d: d["trajectories"].pop(),
        "metadata": lambda d: d["meta"]["launcher"].__setitem__("max_speed", 7.0),
    }
    for why, edit in cases.items():
        changed = json.loads(json.dumps(doc))
        edit(changed)
        out.write_text(json.dumps(changed))
        assert bench.main(["--check", "--out", str(out)]) == 1, why
        assert why in capsys.readouterr().out
    assert bench.main(["--check", "--out", str(tmp_path / "missing.json")]) == 1
    assert "no such file" in capsys.readouterr().out
