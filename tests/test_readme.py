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
    assert len(snippets) == 2
    monkeypatch.chdir(ROOT)
    namespace: dict = {}
    for code in snippets:  # the second snippet reuses the first one's robot and mpc
        exec(compile(code, "README.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert "replans" in out and "failures" in out
    stats = namespace["record"].controller_stats
    # the obstacle starts 2-3 m away at <= 6 m/s: at least 0.33 s, 16 replans at 50 Hz, whatever the outcome
    assert stats["failures"] == 0 and stats["replans"] >= 16
    targets = namespace["targets"]
    assert targets.shape == (21,) and np.all(np.isfinite(targets))


def test_two_commands():
    text = (ROOT / "README.md").read_text()
    commands = re.findall(r"```bash\n(.*?)```", text.split("## Two commands", 1)[1].split("\n## ", 1)[0], flags=re.S)
    assert [c.strip() for c in commands] == [
        "python -m venv .venv && . .venv/bin/activate && pip install . && python benchmarks/run_mpc.py",
        'pip install ".[dev]" && pytest -q',
    ]
