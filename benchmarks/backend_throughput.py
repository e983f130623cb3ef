"""Throughput of the grid backends (issue 21): the same episodes on ``--backend local`` and
``--backend ray``, in one run, the same number of workers each.

    python benchmarks/backend_throughput.py                        # hold, the first 20 trajectories x 3 s, 2 workers
    python benchmarks/backend_throughput.py --controller mpc --duration 0.5 --mpc n_knots=8 --mpc horizon=0.3

Each backend runs the grid (CPS at 0.25 m) into a fresh results folder of its own through
:func:`wbc_avoid.evaluation.run_grid`, as the main job does: the local process pool, then a local
Ray instance with as many CPUs as workers (started and stopped inside its run, so its wall time
includes Ray's start). Printed per backend: the wall time [s] from the call to the last stored
episode, episodes per minute, the workers' start-up [s] (process, imports, robot model,
controllers, as the driver waited for it) and the episodes' own wall time; then whether both
gave the same records (everything but wall times).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parent
WALL = {"wall_time", "real_time_factor", "recorded_at"}
STATS_WALL = {"solve_time", "max_solve_time", "prepare_time", "replan_ms", "preparation_ms", "lag_ms"}


def comparable(rows: list[dict[str, str]]) -> list[dict]:
    """Rows without their wall times (nor the solver's timings inside ``controller_stats``)."""
    out = []
    for row in rows:
        row = {k: v for k, v in row.items() if k not in WALL}
        row["controller_stats"] = {k: v for k, v in json.loads(row["controller_stats"]).items() if k not in STATS_WALL}
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid import load_h12
    from wbc_avoid.backends import make_backend
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.evaluation import CONTROLLERS, GridProgress, make_controller, parse_options, run_grid
    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.results import TrajectorySet
    from wbc_avoid.sim import EpisodeConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", choices=CONTROLLERS, default="hold")
    p.add_argument("--limit", type=int, default=20, help="the first N trajectories (default 20)")
    p.add_argument("--duration", type=float, default=3.0, help="episode length [s] (default 3)")
    p.add_argument("--workers", type=int, default=2, help="workers of each backend (default 2)")
    p.add_argument("--trajectories", type=Path, default=HERE / "trajectories.json")
    p.add_argument("--mpc", action="append", default=[], metavar="KEY=VALUE", help="AvoidMPC option (JSON value)")
    p.add_argument("--backends", default="local,ray", help="comma-separated, in the order run (default local,ray)")
    args = p.parse_args(argv)
    if args.limit < 1 or args.workers < 1:
        p.error("--limit and --workers must be >= 1")
    try:
        options = parse_options(args.mpc)
        backends = {name: make_backend(name) for name in args.backends.split(",")}
        episode = EpisodeConfig(duration=args.duration)
    except InvalidInputError as exc:
        p.error(str(exc))
    robot = load_h12()
    trajectories = TrajectorySet.of(load_trajectories(args.trajectories, robot), str(args.trajectories)).first(args.limit)
    n = len(trajectories)
    print(f"{args.controller}, CPS 0.25 m, {n} trajectories x {args.duration:g} s, {args.workers} workers per backend; options {options}")
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, backend in backends.items():
            progress = GridProgress(stream=io.StringIO())
            start = time.perf_counter()
            rows[name] = run_grid(
                Path(tmp) / name, make_controller, args.controller, ["cps"], [0.25], trajectories,
                workers=args.workers, episode=episode, progress=progress, options=options, backend=backend,
            )  # fmt: skip
            wall = time.perf_counter() - start
            startup = sorted(progress.startup.values())
            episodes = sum(float(r["wall_time"]) for r in rows[name])
            notes = "; ".join(progress.notes)
            print(
                f"{name:>5}: {wall:6.1f} s wall, {60 * n / wall:5.1f} episodes/min; {len(startup)} workers, start-up "
                f"{' / '.join(f'{s:.1f}' for s in startup)} s; episodes' own wall time {episodes:.1f} s"
                + (f" ({notes})" if notes else "")
            )
    names = list(rows)
    same = True
    for other in names[1:]:
        for a, b in zip(comparable(rows[names[0]]), comparable(rows[other]), strict=True):
            if a != b:
                same = False
                fields = sorted(k for k in a if a[k] != b[k])
                print(f"trajectory {a['trajectory']}: {names[0]} and {other} differ in {', '.join(fields)}")
    print(f"same records on {', '.join(names)} (but wall times): {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
