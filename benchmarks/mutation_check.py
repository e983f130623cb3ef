"""Mutation check: does a wrong change to the code make the tests that cover it fail?

Each mutation replaces one exact piece of text in one file (it must occur exactly once) and
names the tests that should catch it (test files or pytest node ids). The repository is copied
to a temporary directory once (``.git``, caches and virtual environments left out); each
mutation is applied there alone, the named tests run with ``PYTHONPATH`` pointing at the copy
(``python -m pytest -x``, no bytecode written), and the file is restored before the next one.
The working tree itself is never written. A mutation is

* ``killed`` when the tests fail (pytest exit status 1, or a timeout),
* ``survived`` when they pass: the tests let this wrong change through,
* ``error`` when pytest could not run them (no tests collected, usage error, ...).

Before the mutations, the union of their tests runs once on the unmodified copy (the baseline):
a failing baseline makes every ``killed`` meaningless, and the check stops there.

The built-in list holds the wrong changes of issue 20 ("Tests that let wrong code through").
Some of them name a single test: they show that this test, on its own, catches the change
it was written for (the rest of the file may catch it too). The exit status is 0 when every
mutation is killed, 1 when any survived or could not be run, 2 on a failing baseline or a
mutation whose text is not found exactly once.

    python benchmarks/mutation_check.py                                # every built-in mutation
    python benchmarks/mutation_check.py --list                         # names, files, tests
    python benchmarks/mutation_check.py --module wbc_avoid/state.py    # those of one module
    python benchmarks/mutation_check.py --only clearance-overlap-normal
    python benchmarks/mutation_check.py --mutations extra.json         # your own list

A JSON list holds objects with the keys ``name``, ``file``, ``original``, ``replacement`` and
``tests`` (a list), paths relative to the repository root.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]

# Not copied: version control, caches, environments, build outputs.
_IGNORE = shutil.ignore_patterns(
    ".git", "__pycache__", "*.pyc", ".pytest_cache", ".ruff_cache", ".venv", "venv", "build", "dist", "results"
)


class Mutation(NamedTuple):
    """One wrong change: ``original`` (exact text, once in ``file``) becomes ``replacement``."""

    name: str
    file: str
    original: str
    replacement: str
    tests: tuple[str, ...]
    note: str = ""


class Result(NamedTuple):
    mutation: Mutation
    status: str  # "killed", "survived", "error"
    seconds: float
    detail: str = ""
    failures: tuple[str, ...] = ()


# The wrong changes of issue 20 (each passed every test on the main of the time).
# StateMultibody.Jintegrate (first block transposed) is not here: nothing called it, it was removed.
DEFAULT_MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "clearance-overlap-normal",
        "wbc_avoid/sensors/clearance.py",
        "else np.asarray(data.result.normal)",
        "else -np.asarray(data.result.normal)",
        ("tests/test_clearance.py",),
        "the normal's sign flipped where the shapes overlap",
    ),
    Mutation(
        "ddp-multibody-gap-shrink",
        "wbc_avoid/solvers/ddp.py",
        "np.multiply(fs, alpha - 1.0, out=self._scaled_fs)",
        "np.multiply(fs, 1.0 - alpha, out=self._scaled_fs)",
        ("tests/test_solvers.py",),
        "the multibody rollout's gap factor (alpha - 1) replaced by (1 - alpha)",
    ),
    Mutation(
        "state-jdiff-x0-transposed",
        "wbc_avoid/state.py",
        "pin.dDifference(self.model, x0[:nq], x1[:nq], pin.ARG0)",
        "pin.dDifference(self.model, x0[:nq], x1[:nq], pin.ARG0).T",
        ("tests/test_state.py",),
        "StateMultibody.Jdiff's d/dx0 block transposed",
    ),
    Mutation(
        "state-jdiff-x1-transposed",
        "wbc_avoid/state.py",
        "pin.dDifference(self.model, x0[:nq], x1[:nq], pin.ARG1)",
        "pin.dDifference(self.model, x0[:nq], x1[:nq], pin.ARG1).T",
        ("tests/test_state.py",),
        "StateMultibody.Jdiff's d/dx1 block transposed",
    ),
    Mutation(
        "norms-vector-kernel-fd",
        "wbc_avoid/costs/norms.py",
        "np.divide(pp, s3, out=hd)",
        "np.divide(p, s3, out=hd)",
        ("tests/test_norms.py::test_derivatives_match_finite_differences",),
        "smooth abs's vector Hessian kernel (n > 8) wrong: the finite-difference test alone must see it",
    ),
    Mutation(
        "norms-structured-hessian-same-kernel",
        "wbc_avoid/costs/norms.py",
        "np.multiply(u, gs, out=g)",
        "np.multiply(r, gs, out=g)",
        ("tests/test_norms.py::test_structured_hessian",),
        "L22's vector gradient (n > 8) unnormalised: the structured-Hessian test compared the kernel with itself",
    ),
    Mutation(
        "symbolic-frame-velocity-perpendicular",
        "wbc_avoid/costs/features.py",
        "out[:, : self.nv] = rot @ dq[:3] - _skew(v_world) @ jac[3:]",
        "out[:, : self.nv] = rot @ dq[:3] - 0.5 * _skew(v_world) @ jac[3:]",
        ("tests/test_symbolic.py::test_symbolic_residual_end_to_end",),
        "frame velocity's d/dq wrong by a term perpendicular to v (invisible through sumsqr(v))",
    ),
    # The compiled knot (issue 19): wrong changes its tests must catch.
    Mutation(
        "symbolic-base-rotation-sign",
        "wbc_avoid/costs/symbolic_kinematics.py",
        "base_rotation = rot0 @ (ca.SX.eye(3) + skew(dq[3:6]))",
        "base_rotation = rot0 @ (ca.SX.eye(3) - skew(dq[3:6]))",
        ("tests/test_compiled_knot.py::test_every_feature_equals_pinocchio",),
        "the free flyer's rotation perturbed the wrong way round",
    ),
    Mutation(
        "symbolic-base-twist-world",
        "wbc_avoid/costs/symbolic_kinematics.py",
        "base_position = q[0:3] + rot0 @ dq[0:3]",
        "base_position = q[0:3] + dq[0:3]",
        ("tests/test_compiled_knot.py::test_every_feature_equals_pinocchio",),
        "the free flyer's linear perturbation taken in the world frame, not the base frame",
    ),
    Mutation(
        "symbolic-velocity-ignores-dv",
        "wbc_avoid/costs/symbolic_kinematics.py",
        "self.v = v + dv",
        "self.v = v + 0 * dv",
        ("tests/test_compiled_knot.py::test_every_feature_equals_pinocchio",),
        "velocities without their derivative in v",
    ),
    Mutation(
        "compiled-knot-hessian-without-norm",
        "wbc_avoid/costs/compiled_knot.py",
        "blocks = (weight * (jac.T @ g), weight * (jac.T @ hess @ jac))",
        "blocks = (weight * (jac.T @ g), weight * (jac.T @ jac))",
        ("tests/test_compiled_knot.py::test_compiled_knot_equals_the_cost_sum",),
        "the Gauss-Newton Hessian without the norm's Hessian",
    ),
    Mutation(
        "compiled-horizon-drops-skipped-hessian",
        "wbc_avoid/costs/compiled_knot.py",
        "L[:, 1:, 1:] += w[:, None, None] * (Z.transpose(0, 2, 1) @ HZ)",
        "L[:, 1:, 1:] += 0.0 * (Z.transpose(0, 2, 1) @ HZ)",
        ("tests/test_compiled_knot.py::test_skipped_terms_in_the_horizon_equal_the_numeric_batch",),
        "the skipped (ToF) terms' Hessian left out of the horizon's blocks",
    ),
    Mutation(
        "compiled-knot-u-not-perturbed",
        "wbc_avoid/costs/compiled_knot.py",
        "u_at = u + du",
        "u_at = u + 0 * du",
        ("tests/test_compiled_knot.py::test_compiled_knot_equals_the_cost_sum",),
        "the control terms' derivatives in u lost",
    ),
    Mutation(
        "compiled-knot-contact-force-gradient",
        "wbc_avoid/costs/compiled_knot.py",
        "        Lz += np.einsum(\"kr,krz->kz\", gphi[:, ra], ja)",
        "        Lz -= np.einsum(\"kr,krz->kz\", gphi[:, ra], ja)",
        ("tests/test_compiled_knot.py::test_the_compiled_horizon_equals_the_numeric_batch",),
        "the contact-force terms' gradient product with the wrong sign",
    ),
    Mutation(
        "compiled-knot-contact-force-hessian",
        "wbc_avoid/costs/compiled_knot.py",
        "block = ja.transpose(0, 2, 1) @ (hphi[:, ra, rb] @ jb)",
        "block = ja.transpose(0, 2, 1) @ jb",
        ("tests/test_compiled_knot.py::test_the_compiled_horizon_equals_the_numeric_batch",),
        "the contact-force terms' Hessian product without the norm's Hessian",
    ),
    Mutation(
        "norm-rectify-expression",
        "wbc_avoid/costs/norms.py",
        "return p * ca.sum1(ca.fmax(x, 0.0) + ca.log1p(ca.exp(-ca.fabs(x))))",
        "return p * ca.sum1(ca.fmax(x, 0.0) + ca.log1p(ca.exp(ca.fabs(x))))",
        ("tests/test_compiled_knot.py::test_norm_expressions_equal_their_values",),
        "rectify's CasADi softplus with the wrong sign",
    ),
)


def copy_tree(root: Path, dest: Path) -> Path:
    """Copy the repository at ``root`` into ``dest``/repo (what ``_IGNORE`` names left out)."""
    target = dest / "repo"
    shutil.copytree(root, target, ignore=_IGNORE, symlinks=True)
    return target


def _env(repo: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(repo), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # a restored file must never meet a stale .pyc
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def run_tests(repo: Path, tests: Sequence[str], timeout: float, python: str = sys.executable, exitfirst: bool = True):
    """pytest on ``tests`` in the copy: (exit status or None on timeout, output, seconds)."""
    cmd = [python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", *(["-x"] if exitfirst else []), *tests]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=repo, env=_env(repo), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        return None, out, time.perf_counter() - t0
    return proc.returncode, proc.stdout + proc.stderr, time.perf_counter() - t0


def _failures(output: str) -> tuple[str, ...]:
    return tuple(m.group(1) for m in re.finditer(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", output, re.MULTILINE))


def check_package_origin(repo: Path, package: str, python: str = sys.executable) -> None:
    """Raise when ``package`` does not import from the copy (the check would test the wrong code)."""
    code = f"import {package}, sys; print({package}.__file__)"
    out = subprocess.run([python, "-c", code], cwd=repo, env=_env(repo), capture_output=True, text=True, check=True).stdout.strip()
    if not Path(out).resolve().is_relative_to(repo.resolve()):
        raise RuntimeError(f"{package} imports from {out}, not from the copy {repo}")


def apply(repo: Path, mutation: Mutation) -> str:
    """Write the mutated file into the copy; returns the original contents."""
    path = repo / mutation.file
    text = path.read_text()
    count = text.count(mutation.original)
    if count != 1:
        raise ValueError(f"{mutation.name}: the original text occurs {count} times in {mutation.file} (exactly once needed)")
    path.write_text(text.replace(mutation.original, mutation.replacement))
    return text


def run_mutations(
    mutations: Iterable[Mutation],
    root: Path = ROOT,
    *,
    timeout: float = 900.0,
    baseline: bool = True,
    exitfirst: bool = True,
    package: str | None = "wbc_avoid",
    python: str = sys.executable,
    log=print,
) -> list[Result]:
    """Apply each mutation alone to a temporary copy of ``root`` and run its tests (module docstring).

    Raises ValueError when a mutation's text is not found exactly once, RuntimeError on a failing baseline.
    """
    mutations = list(mutations)
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="mutation_check_") as tmp:
        repo = copy_tree(Path(root), Path(tmp))
        for m in mutations:  # every text must be found before anything runs
            count = (repo / m.file).read_text().count(m.original)
            if count != 1:
                raise ValueError(f"{m.name}: the original text occurs {count} times in {m.file} (exactly once needed)")
        if package is not None:
            check_package_origin(repo, package, python)
        if baseline:
            tests = list(dict.fromkeys(t for m in mutations for t in m.tests))
            rc, out, dt = run_tests(repo, tests, timeout, python, exitfirst=False)
            log(f"baseline: {' '.join(tests)}: {'passed' if rc == 0 else f'FAILED (rc={rc})'} ({dt:.1f} s)")
            if rc != 0:
                raise RuntimeError("the tests fail without any mutation:\n" + out[-3000:])
        for m in mutations:
            original = apply(repo, m)
            try:
                rc, out, dt = run_tests(repo, m.tests, timeout, python, exitfirst=exitfirst)
            finally:
                (repo / m.file).write_text(original)
            if rc is None:
                result = Result(m, "killed", dt, "timeout")
            elif rc == 1:
                result = Result(m, "killed", dt, "tests failed", _failures(out))
            elif rc == 0:
                result = Result(m, "survived", dt, "tests passed")
            else:
                result = Result(m, "error", dt, f"pytest exit status {rc}: " + out.strip().splitlines()[-1] if out.strip() else f"rc {rc}")
            results.append(result)
            first = f" [{result.failures[0]}]" if result.failures else ""
            log(f"{result.status.upper():9s} {m.name:40s} {m.file} ({dt:.1f} s){first}")
    return results


def load_mutations(path: Path) -> list[Mutation]:
    items = json.loads(Path(path).read_text())
    return [Mutation(d["name"], d["file"], d["original"], d["replacement"], tuple(d["tests"]), d.get("note", "")) for d in items]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="repository to copy (default: this one)")
    parser.add_argument("--mutations", type=Path, help="JSON list of mutations instead of the built-in one")
    parser.add_argument("--module", action="append", default=[], help="only the mutations of this file (repeatable)")
    parser.add_argument("--only", action="append", default=[], help="only the mutation of this name (repeatable)")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per pytest run; a timeout counts as killed")
    parser.add_argument("--no-baseline", action="store_true", help="skip the run without mutation")
    parser.add_argument("--all-failures", action="store_true", help="run every named test (no -x)")
    args = parser.parse_args(argv)

    mutations = load_mutations(args.mutations) if args.mutations else list(DEFAULT_MUTATIONS)
    if args.module:
        wanted = {Path(m).as_posix() for m in args.module}
        mutations = [m for m in mutations if m.file in wanted]
    if args.only:
        mutations = [m for m in mutations if m.name in set(args.only)]
    if not mutations:
        print("no mutation selected", file=sys.stderr)
        return 2
    if args.list:
        for m in mutations:
            print(f"{m.name}: {m.file}: {m.note}\n    tests: {' '.join(m.tests)}")
        return 0
    try:
        results = run_mutations(mutations, args.root, timeout=args.timeout, baseline=not args.no_baseline, exitfirst=not args.all_failures)
    except (ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    killed = sum(r.status == "killed" for r in results)
    print(f"{killed}/{len(results)} killed")
    return 0 if killed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
