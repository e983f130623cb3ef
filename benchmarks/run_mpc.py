"""Main job: the paper's MPC evaluation (Sec. IV-A, Fig. 3, Fig. 7) in closed loop with MuJoCo.

    python benchmarks/run_mpc.py                 # AvoidMPC, CPS at 0.25 m, the first 10 trajectories
    python benchmarks/run_mpc.py --limit 100     # the same on all 100 (~1 h on 2 cores)
    python benchmarks/run_mpc.py --full          # {CPS, ToF, CPS+ToF, unnormalized CPS} x 8 ranges x 100
    python benchmarks/run_mpc.py --config tof --range 1.0 --limit 10 --workers 2 --out results/tof

Results are appended per episode to OUT/results.csv (an interrupted run resumes);
OUT/summary.md holds the success table beside the paper's figures, OUT/*.png the
plots. AvoidMPC runs at ~0.1x real time per worker (issue 5), so the
default run stops after the first 10 trajectories (a few minutes on 2 cores);
``--limit 100`` (or ``--full``) evaluates the whole set. ``--controller hold``
evaluates the PD loop at home (every aimed obstacle hits).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import sys
import time
from pathlib import Path

# One BLAS thread per worker process (small matrices; workers already use the cores).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parent
DEFAULT_LIMIT = 10
"""Trajectories of the default MPC run: AvoidMPC is far from real time (issue 5)."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.evaluation import CONTROLLERS, PAPER_RANGES, SENSOR_CONFIGS, parse_options

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--full", action="store_true", help="the paper's grid: 4 configurations x 8 ranges")
    p.add_argument("--config", action="append", choices=SENSOR_CONFIGS, help="sensor configuration (repeatable); default cps")
    p.add_argument("--range", action="append", type=float, dest="ranges", help="sensing range [m] (repeatable); default 0.25")
    p.add_argument("--trajectories", type=Path, default=None, help="trajectories JSON (default benchmarks/trajectories.json)")
    p.add_argument("--seed", type=int, default=None, help="draw 100 new trajectories with this seed instead of a file")
    p.add_argument(
        "--limit",
        type=int,
        default=None,
        help=f"only the first N trajectories (default: {DEFAULT_LIMIT} for the MPC without --full, else all)",
    )
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    p.add_argument("--out", type=Path, default=Path("results") / "run_mpc", help="output folder")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="mpc",
        help="mpc: AvoidMPC (default); hold: the PD loop at home",
    )
    p.add_argument(
        "--mpc",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="AvoidMPC keyword (repeatable), VALUE as JSON, e.g. --mpc n_knots=24 --mpc max_iter=2; "
        "recorded in OUT/options.json (a folder resumes only with the same options)",
    )
    p.add_argument("--duration", type=float, default=3.0, help="episode length [s]")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="the simulator never waits for the planner: each plan acts its measured compute time after its observation",
    )
    p.add_argument(
        "--latency",
        type=float,
        default=None,
        metavar="SECONDS",
        help="with --realtime: charge this fixed planning time instead of the measured one (deterministic)",
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.full:
        args.config, args.ranges = list(SENSOR_CONFIGS), list(PAPER_RANGES)
    args.config = args.config or ["cps"]
    args.ranges = args.ranges or [0.25]
    if any(r <= 0 for r in args.ranges):
        p.error(f"sensing ranges must be positive distances in m, got {args.ranges}")
    if args.limit is not None and args.limit < 1:
        p.error(f"--limit must be >= 1, got {args.limit}")
    if args.limit is None and args.controller == "mpc" and not args.full:
        args.limit = DEFAULT_LIMIT
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.trajectories is not None and args.seed is not None:
        p.error("give either --trajectories or --seed, not both")
    try:
        args.options = parse_options(args.mpc)
    except InvalidInputError as exc:
        p.error(str(exc))
    if args.options and args.controller != "mpc":
        p.error("--mpc options need --controller mpc")
    from wbc_avoid.sim import EpisodeConfig

    try:
        args.episode = EpisodeConfig(duration=args.duration, realtime=args.realtime, latency=args.latency)
    except InvalidInputError as exc:
        p.error(str(exc).replace("EpisodeConfig.duration", "--duration").replace("EpisodeConfig.latency", "--latency"))
    return args


def timing_of(episode) -> dict:
    """The planner timing of a run, as recorded in OUT/timing.json."""
    if not episode.realtime:
        return {"mode": "synchronous"}
    return {"mode": "realtime", "latency": episode.latency}


def timing_text(timing: dict) -> str:
    if timing["mode"] == "synchronous":
        return "synchronous (the simulator waits for every plan)"
    if timing["latency"] is None:
        return "real time (each plan acts its measured compute time after its observation)"
    return f"real time with a fixed latency of {timing['latency']:g} s"


def check_options(out: Path, options: dict, timing: dict) -> None:
    """Record the controller options in OUT/options.json and the timing in OUT/timing.json, or
    refuse to mix runs with other options or another timing (a folder without timing.json holds
    synchronous runs)."""
    results = out / "results.csv"
    held = results.is_file() and results.stat().st_size > 0
    timing_path = out / "timing.json"
    recorded_timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {"mode": "synchronous"}
    if held and recorded_timing != timing:
        sys.exit(f"{out} holds results with timing {recorded_timing}, not {timing}: choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    timing_path.write_text(json.dumps(timing, sort_keys=True) + "\n")
    path = out / "options.json"
    if path.is_file():
        recorded = json.loads(path.read_text())
        if recorded != options:
            sys.exit(f"{out} holds results with options {recorded}, not {options}: choose another --out")
        return
    if held and options:
        sys.exit(f"{out} holds results without recorded options: choose another --out for {options}")
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(options, sort_keys=True) + "\n")


def _log_run(out: Path, record: dict) -> None:
    """Append one JSON line to ``out/runs.jsonl``."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "runs.jsonl").open("a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import wbc_avoid
    from wbc_avoid.evaluation import load_results, make_controller, provenance, run_grid, validate_cell
    from wbc_avoid.launcher import load_trajectories, sample_trajectories, save_trajectories
    from wbc_avoid.report import summarize, summary_markdown, write_figures

    robot = wbc_avoid.load_h12()
    if args.seed is not None:
        trajectories = sample_trajectories(robot, 100, args.seed)
        args.out.mkdir(parents=True, exist_ok=True)
        save_trajectories(args.out / f"trajectories_seed{args.seed}.json", trajectories, {"seed": args.seed})
    else:
        trajectories = load_trajectories(args.trajectories or HERE / "trajectories.json", robot)
    if args.limit:
        trajectories = trajectories[: args.limit]
    controller = args.controller
    if controller == "mpc" and len(trajectories) < 100:
        print(f"AvoidMPC on the first {len(trajectories)} trajectories (~0.1x real time per worker, issue 5); --limit 100 for all.")
    # Validate every grid cell's controller before any simulation starts.
    for config in args.config:
        for rng in args.ranges:
            validate_cell(controller, config, rng)
    factory = make_controller
    period = None
    if controller == "mpc":
        # Fail on a bad option now, not in a worker.
        period = make_controller(robot, controller, args.config[0], args.ranges[0], args.options).replan_period
        factory = functools.partial(make_controller, options=args.options)
    timing = timing_of(args.episode)
    check_options(args.out, args.options, timing)
    before = len(load_results(args.out / "results.csv"))
    episode = args.episode
    n = len(args.config) * len(args.ranges) * len(trajectories)
    grid = f"{len(args.config)} config(s) x {len(args.ranges)} range(s) x {len(trajectories)} trajectories"
    print(f"{controller}: {grid} = {n} episodes, {args.workers} worker(s)")
    start = time.perf_counter()
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    # Two lines per invocation (which code made which episodes of a resumed folder): one now, so a
    # run killed midway still names its code, and one at the end with the episode count.
    run = {"started": started, "argv": sys.argv[1:] if argv is None else list(argv), "episodes_before": before}
    _log_run(args.out, {**run, "event": "start", **provenance(HERE)})
    rows = run_grid(
        args.out / "results.csv",
        factory,
        controller,
        args.config,
        args.ranges,
        trajectories,
        workers=args.workers,
        episode=episode,
        progress=not args.no_progress,
    )
    wall = time.perf_counter() - start
    _log_run(args.out, {**run, "event": "end", "episodes_after": len(rows), "wall_s": round(wall, 1)})
    markdown = summary_markdown(rows, controller, timing_text(timing), period)
    (args.out / "summary.md").write_text(markdown)
    figures = write_figures(rows, args.out)
    print(markdown)
    sim_seconds = sum(int(r["steps"]) for r in rows) * robot.mj_model.opt.timestep
    episode_wall = sum(float(r["wall_time"]) for r in rows)
    rtf = sim_seconds / episode_wall if episode_wall > 0 else float("nan")
    print(f"real-time factor per worker: {rtf:.2f} (simulated {sim_seconds:.1f} s in {episode_wall:.1f} s of episode wall time)")
    print(f"this invocation: {wall:.1f} s wall; results {args.out / 'results.csv'}; figures {', '.join(p.name for p in figures)}")
    summary = summarize(rows)
    return 0 if summary else 1


if __name__ == "__main__":
    sys.exit(main())
