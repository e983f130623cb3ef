"""Write the fixed obstacle trajectories of the evaluation (paper protocol, seeded).

    python benchmarks/make_trajectories.py                       # benchmarks/trajectories.json (seed 0)
    python benchmarks/make_trajectories.py --seed 1 --out benchmarks/trajectories_seed1.json
    python benchmarks/make_trajectories.py --check               # committed file is up to date
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import wbc_avoid
from wbc_avoid.launcher import LauncherConfig, sample_trajectories, save_trajectories

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--out", type=Path, default=HERE / "trajectories.json")
    parser.add_argument("--check", action="store_true", help="exit 1 if --out differs from a fresh generation")
    args = parser.parse_args(argv)
    robot = wbc_avoid.load_h12()
    config = LauncherConfig()
    trajectories = sample_trajectories(robot, args.n, args.seed, config)
    meta = {"seed": args.seed, "n": args.n, "generator": "benchmarks/make_trajectories.py", "launcher": vars(config)}
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            fresh = Path(tmp) / "t.json"
            save_trajectories(fresh, trajectories, meta)
            same = args.out.is_file() and args.out.read_text() == fresh.read_text()
        print(f"{args.out}: {'up to date' if same else 'DIFFERS from a fresh generation'}")
        return 0 if same else 1
    save_trajectories(args.out, trajectories, meta)
    print(f"wrote {len(trajectories)} trajectories (seed {args.seed}) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
