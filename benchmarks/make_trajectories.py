"""Write the fixed obstacle trajectories of the evaluation (paper protocol, seeded).

    python benchmarks/make_trajectories.py                       # benchmarks/trajectories.json (seed 0)
    python benchmarks/make_trajectories.py --seed 1 --out benchmarks/trajectories_seed1.json
    python benchmarks/make_trajectories.py --check               # committed file is up to date
    python benchmarks/make_trajectories.py --check --seed 1 --out benchmarks/trajectories_seed1.json

``--check`` compares the launches, not the text: the same count, sites, launch metadata, and
positions, velocities, speeds and times within ``--tol`` (another numpy or libm may change the
last bits of a float, which changes its printed digits).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import wbc_avoid
from wbc_avoid.launcher import LauncherConfig, Trajectory, load_trajectories, sample_trajectories, save_trajectories

HERE = Path(__file__).resolve().parent


def _numbers(t: Trajectory) -> list[float]:
    return [*t.position, *t.velocity, t.speed, t.flight_time, t.launch_time]


def compare(path: Path, fresh: list[Trajectory], meta: dict, tol: float) -> tuple[bool, str]:
    """(same, why) for the trajectories file ``path`` against a fresh generation with ``meta``."""
    if not path.is_file():
        return False, "no such file"
    stored = load_trajectories(path)
    stored_meta = json.loads(path.read_text()).get("meta", {})
    if json.loads(json.dumps(meta, sort_keys=True)) != stored_meta:
        return False, f"launch metadata differs: {stored_meta} against {meta}"
    if len(stored) != len(fresh):
        return False, f"{len(stored)} trajectories against {len(fresh)}"
    worst = 0.0
    for a, b in zip(stored, fresh, strict=True):
        if (a.index, a.target_site) != (b.index, b.target_site):
            return False, f"trajectory {b.index}: target {a.target_site!r} against {b.target_site!r}"
        diff = float(np.max(np.abs(np.subtract(_numbers(a), _numbers(b)))))
        if not diff <= tol:  # also catches NaN
            return False, f"trajectory {b.index}: numbers differ by {diff:.3g} (> {tol:g})"
        worst = max(worst, diff)
    return True, f"largest difference {worst:.3g}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--out", type=Path, default=HERE / "trajectories.json")
    parser.add_argument("--check", action="store_true", help="exit 1 if --out differs from a fresh generation")
    parser.add_argument("--tol", type=float, default=1e-9, help="--check: largest difference of any number [m, m/s, s]")
    args = parser.parse_args(argv)
    robot = wbc_avoid.load_h12()
    config = LauncherConfig()
    trajectories = sample_trajectories(robot, args.n, args.seed, config)
    meta = {"seed": args.seed, "n": args.n, "generator": "benchmarks/make_trajectories.py", "launcher": vars(config)}
    if args.check:
        same, why = compare(args.out, trajectories, meta, args.tol)
        print(f"{args.out}: {'up to date' if same else 'DIFFERS from a fresh generation'} ({why})")
        return 0 if same else 1
    save_trajectories(args.out, trajectories, meta)
    print(f"wrote {len(trajectories)} trajectories (seed {args.seed}) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
