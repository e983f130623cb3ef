"""benchmarks/mutation_check.py: on a tiny repository, a wrong change is killed, an equivalent one survives,
the original tree is never written, and a text that is not found exactly once is refused."""

from __future__ import annotations

import textwrap

import pytest
from conftest import load_benchmark


@pytest.fixture
def tiny_repo(tmp_path):
    root = tmp_path / "tiny"
    (root / "tinypkg").mkdir(parents=True)
    (root / "tests").mkdir()
    (root / "tinypkg" / "__init__.py").write_text("def add(a, b):\n    return a + b\n")
    (root / "tests" / "test_add.py").write_text(
        textwrap.dedent(
            """
            from tinypkg import add


            def test_add():
                assert add(2, 3) == 5
            """
        )
    )
    return root


def test_killed_and_survived(tiny_repo):
    mc = load_benchmark("mutation_check")
    source = (tiny_repo / "tinypkg" / "__init__.py").read_text()
    mutations = [
        mc.Mutation("wrong", "tinypkg/__init__.py", "a + b", "a - b", ("tests/test_add.py",)),
        mc.Mutation("equivalent", "tinypkg/__init__.py", "a + b", "b + a", ("tests/test_add.py",)),
    ]
    lines = []
    results = mc.run_mutations(mutations, tiny_repo, package="tinypkg", timeout=120, log=lines.append)
    assert [r.status for r in results] == ["killed", "survived"]
    assert results[0].failures == ("tests/test_add.py::test_add",)
    assert lines[0].startswith("baseline:") and "passed" in lines[0]
    assert (tiny_repo / "tinypkg" / "__init__.py").read_text() == source  # only the copy was mutated
    with pytest.raises(ValueError, match="occurs 0 times"):
        mc.run_mutations([mc.Mutation("absent", "tinypkg/__init__.py", "a * b", "a", ("tests",))], tiny_repo, package="tinypkg")


def test_built_in_mutations_apply_to_this_tree():
    """Every built-in mutation's text occurs exactly once in its file, and its tests exist."""
    mc = load_benchmark("mutation_check")
    for m in mc.DEFAULT_MUTATIONS:
        assert (mc.ROOT / m.file).read_text().count(m.original) == 1, m.name
        for t in m.tests:
            assert (mc.ROOT / t.split("::")[0]).is_file(), (m.name, t)
