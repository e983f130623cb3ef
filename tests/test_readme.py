"""README.md: its Python snippets run as written (from the repository root), and its two commands are there."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _snippets() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_python_snippets_run(monkeypatch, capsys):
    snippets = _snippets()
    assert len(snippets) == 3
    monkeypatch.chdir(ROOT)
    namespace: dict = {}
    for k, code in enumerate(snippets):  # each snippet reuses the ones before it (robot, mpc, run_episode)
        exec(compile(code, "README.md", "exec"), namespace)
        if k == 0:
            out = capsys.readouterr().out
            assert "replans" in out and "failures" in out
            stats = namespace["record"].controller_stats
            # the obstacle starts 2-3 m away at <= 6 m/s: at least 0.33 s, 16 replans at 50 Hz, whatever the outcome
            assert stats["failures"] == 0 and stats["replans"] >= 16
        if k == 1:
            targets = namespace["targets"]
            assert targets.shape == (21,) and np.all(np.isfinite(targets))
    import pinocchio as pin

    robot, record = namespace["robot"], namespace["record"]  # the side step of the third snippet
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, record.final_q)
    sole = data.oMf[robot.frame_id("left_foot")].translation
    assert record.success and np.linalg.norm(sole[:2] - (0.02, 0.283)) < 0.02, (record, sole)


def test_two_commands():
    text = (ROOT / "README.md").read_text()
    commands = re.findall(r"```bash\n(.*?)```", text.split("## Two commands", 1)[1].split("\n## ", 1)[0], flags=re.S)
    assert [c.strip() for c in commands] == [
        "python -m venv .venv && . .venv/bin/activate && pip install . && python benchmarks/run_mpc.py",
        'pip install ".[dev]" && pytest -q',
    ]
