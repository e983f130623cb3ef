"""Main job: the paper's MPC evaluation (Sec. IV-A, Fig. 3, Fig. 7) in closed loop with MuJoCo.

    python benchmarks/run_mpc.py                 # AvoidMPC, CPS at 0.25 m, the first 10 trajectories
    python benchmarks/run_mpc.py --limit 100     # the same on all 100 (~1 h on 2 cores)
    python benchmarks/run_mpc.py --full          # {CPS, ToF, CPS+ToF, unnormalized CPS} x 8 ranges x 100
    python benchmarks/run_mpc.py --config tof --range 1.0 --limit 10 --workers 2 --out results/tof
    python benchmarks/run_mpc.py --range 0.15 --limit 10 --video 2   # also OUT/video/*.gif of the first 2 episodes
    python benchmarks/run_mpc.py --full --backend ray --address auto  # on the Ray cluster ray start made (pip install ".[ray]")

Each episode is stored in OUT/results.sqlite under everything that determines it
(controller and options, sensor set, range, trajectory set and index, duration,
timing): an interrupted run resumes, and a run with other settings adds its own
episodes beside the others. OUT/results.csv is the flat export of all of them;
OUT/summary.md holds this run's success table beside the paper's figures (and lists
every run the folder holds), OUT/*.png the plots. AvoidMPC runs at ~0.1x real time per worker (issue 5), so the
default run stops after the first 10 trajectories (a few minutes on 2 cores);
``--limit 100`` (or ``--full``) evaluates the whole set. ``--controller hold``
evaluates the PD loop at home (every aimed obstacle hits). ``--video K`` renders the first K
episodes of the run (in the summary's order) into OUT/video/ with benchmarks/render_episode.py,
simulated again (a synchronous episode repeats itself exactly; a measured real-time one may not, and
the line printed says whether the outcome matched the stored one). Where the folder holds the same
grid in another timing (``--realtime`` beside synchronous), the figures plot both.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import sys
import time
from pathlib import Path

# One BLAS thread per worker process (small matrices; workers already use the cores).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# --video renders offscreen: EGL unless told otherwise (mujoco picks its GL backend at import).
os.environ.setdefault("MUJOCO_GL", "egl")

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
    p.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: all cores; with --backend ray, one per CPU Ray has)"
    )
    p.add_argument(
        "--backend",
        default="local",
        help="where the episodes run: local (this machine's processes, the default) or ray (a local Ray instance, or --address)",
    )
    p.add_argument("--address", default=None, help="with --backend ray: the cluster to join (auto: the one ray start made; HOST:PORT)")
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
        "part of each episode's identity (a folder holds each set of options under its own keys)",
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
    p.add_argument("--video", type=int, default=0, metavar="K", help="also render the first K episodes of the run into OUT/video/")
    p.add_argument("--video-format", choices=("gif", "mp4"), default="gif", help="with --video: gif (default) or mp4 (needs ffmpeg)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.full:
        args.config, args.ranges = list(SENSOR_CONFIGS), list(PAPER_RANGES)
    args.config = list(dict.fromkeys(args.config or ["cps"]))
    args.ranges = list(dict.fromkeys(args.ranges or [0.25]))
    for r in args.ranges:
        if not (math.isfinite(r) and r > 0):
            p.error(f"--range must be a positive distance in m, got {r}")
    if args.limit is not None and args.limit < 1:
        p.error(f"--limit must be >= 1, got {args.limit}")
    args.limit_given = args.limit is not None
    if args.limit is None and args.controller == "mpc" and not args.full:
        args.limit = DEFAULT_LIMIT
    if args.workers is not None and args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    from wbc_avoid.backends import make_backend

    try:
        args.grid_backend = make_backend(args.backend, args.address)
    except InvalidInputError as exc:
        p.error(str(exc))
    if args.workers is None and args.backend == "local":
        args.workers = os.cpu_count() or 1
    if args.video < 0:
        p.error(f"--video must be >= 0, got {args.video}")
    if args.video and args.video_format == "mp4":
        try:
            render_module().check_output(Path("video.mp4"))
        except ValueError as exc:
            p.error(f"--video-format mp4: {exc}")
    if args.trajectories is not None and args.seed is not None:
        p.error("give either --trajectories or --seed, not both")
    if args.seed is not None and args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    if args.out.exists() and not args.out.is_dir():
        p.error(f"--out {args.out} is a file, not a folder")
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


def render_module():
    """benchmarks/render_episode.py as a module (the renderer of ``--video``)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("render_episode", HERE / "render_episode.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def render_videos(args: argparse.Namespace, robot, rows: list[dict], trajectories, make_controller) -> list[Path]:
    """Render the first ``args.video`` episodes of ``rows`` (the run's, in key order) into ``args.out / "video"``,
    each simulated again with a fresh controller; prints each file and whether its outcome is the stored one."""
    render = render_module()
    by_index = {t.index: t for t in trajectories.trajectories}
    paths = []
    for row in rows[: args.video]:
        config, rng, index = row["config"], float(row["sensing_range"]), int(row["trajectory"])
        controller = make_controller(robot, args.controller, config, rng, args.options)
        out = args.out / "video" / f"{args.controller}_{config}_{rng:g}_traj{index}.{args.video_format}"
        label = render.episode_label(args.controller, config, rng, index)
        rendered = render.render_episode(
            robot, controller, by_index[index], args.episode, out, rng, label=label, progress=not args.no_progress
        )
        same = int(rendered.record.success) == int(row["success"]) and int(rendered.record.hit) == int(row["hit"])
        stored = "success" if int(row["success"]) else ("hit" if int(row["hit"]) else "fall")
        print(f"video {out}: {render.outcome_text(rendered.record)} ({'as stored' if same else f'stored: {stored}'})")
        paths.append(out)
    return paths


def timing_of(episode) -> dict:
    """The planner timing of a run (``mode``, and ``latency`` [s] or None in real time)."""
    if not episode.realtime:
        return {"mode": "synchronous"}
    return {"mode": "realtime", "latency": episode.latency}


def timing_text(timing: dict) -> str:
    if timing["mode"] == "synchronous":
        return "synchronous (the simulator waits for every plan)"
    if timing["latency"] is None:
        return "real time (each plan acts its measured compute time after its observation)"
    return f"real time with a fixed latency of {timing['latency']:g} s"


def check_folder(out: Path) -> None:
    """Exit with a message unless ``out`` can take this run's episodes (writes nothing): a folder
    with a results.csv but no results.sqlite holds episodes from before the store, whose duration,
    timing and trajectories were not recorded, so they can be neither resumed nor told apart."""
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.results import EXPORT_NAME, STORE_NAME, check_store

    store, export = out / STORE_NAME, out / EXPORT_NAME
    if export.is_file() and not store.exists():
        sys.exit(
            f"{out} holds a {EXPORT_NAME} from before the results store (its episodes' duration, timing and "
            f"trajectories are not recorded): choose another --out, or move {export} away"
        )
    if store.exists():
        try:
            check_store(store)
        except InvalidInputError as exc:
            sys.exit(str(exc))


def _log_run(out: Path, record: dict) -> None:
    """Append one JSON line to ``out/runs.jsonl``."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "runs.jsonl").open("a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import wbc_avoid
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.evaluation import make_controller, provenance, run_grid, validate_cell
    from wbc_avoid.launcher import load_trajectories, sample_trajectories, save_trajectories
    from wbc_avoid.report import companion_runs, summarize, summary_markdown, write_figures
    from wbc_avoid.results import EXPORT_NAME, STORE_NAME, CodeVersion, ResultsStore, RunKey, TrajectorySet

    # Everything is checked before the first file is written.
    robot = wbc_avoid.load_h12()
    if args.seed is not None:
        trajectories = TrajectorySet.of(sample_trajectories(robot, 100, args.seed), f"seed {args.seed}")
    else:
        path = args.trajectories or HERE / "trajectories.json"
        trajectories = TrajectorySet.of(load_trajectories(path, robot), str(path))
    if args.limit and args.limit > len(trajectories):
        if args.limit_given:
            sys.exit(f"--limit {args.limit}: {trajectories.source} holds only {len(trajectories)} trajectories")
        args.limit = None
    if args.limit:
        trajectories = trajectories.first(args.limit)
    controller = args.controller
    # Validate every grid cell's controller before any simulation starts.
    for config in args.config:
        for rng in args.ranges:
            validate_cell(controller, config, rng)
    period = None
    if controller == "mpc":
        # Fail on a bad option now, not in a worker.
        try:
            period = make_controller(robot, controller, args.config[0], args.ranges[0], args.options).replan_period
        except InvalidInputError as exc:
            sys.exit(f"--mpc: {exc}")
    check_folder(args.out)
    if args.video:
        try:
            render_module().check_gl(robot)  # before the grid, not after it
        except RuntimeError as exc:
            sys.exit(f"--video: {exc}")
    if controller == "mpc" and len(trajectories) < 100:
        print(f"AvoidMPC on the first {len(trajectories)} trajectories (~0.1x real time per worker, issue 5); --limit 100 for all.")

    if hasattr(args.grid_backend, "connect"):  # join the Ray cluster before the first file is written
        try:
            args.grid_backend.connect(args.workers, note=lambda message: print(f"[{args.backend}] {message}"))
        except InvalidInputError as exc:
            sys.exit(f"--address: {exc}")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.seed is not None:
        save_trajectories(args.out / f"trajectories_seed{args.seed}.json", trajectories.trajectories, {"seed": args.seed})
    timing = timing_of(args.episode)
    run = RunKey.of(controller, args.options, trajectories.digest, args.episode)
    with ResultsStore(args.out / STORE_NAME) as store:
        before = len(store.keys(run))
    n = len(args.config) * len(args.ranges) * len(trajectories)
    grid = f"{len(args.config)} config(s) x {len(args.ranges)} range(s) x {len(trajectories)} trajectories"
    workers = f"{args.workers} worker(s)" if args.workers else "a worker per CPU"
    print(f"{controller}: {grid} = {n} episodes, {workers} on the {args.backend} backend")
    start = time.perf_counter()
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    # Two lines per invocation (which code made which episodes of a resumed folder): one now, so a
    # run killed midway still names its code, and one at the end with the episode count.
    record = {
        "started": started,
        "argv": sys.argv[1:] if argv is None else list(argv),
        "episodes_before": before,
        "run": {**dataclasses.asdict(run), "trajectory_source": trajectories.source},
    }
    source = provenance(HERE)
    _log_run(args.out, {**record, "event": "start", **source})
    rows = run_grid(
        args.out,
        make_controller,
        controller,
        args.config,
        args.ranges,
        trajectories,
        workers=args.workers,
        episode=args.episode,
        progress=not args.no_progress,
        options=args.options,
        code=CodeVersion.of(source),
        backend=args.grid_backend,
    )
    wall = time.perf_counter() - start
    with ResultsStore(args.out / STORE_NAME) as store:
        run_rows, runs = store.rows(run), store.runs()
        # The same grid in another timing (--realtime beside synchronous), plotted beside this run.
        beside = {other.timing_text(): store.rows(other) for other in companion_runs([i.run for i in runs], run)}
    _log_run(args.out, {**record, "event": "end", "episodes_after": len(run_rows), "wall_s": round(wall, 1)})
    # The summary and figures: every episode of this run the folder holds (all its cells), the
    # other runs listed by their identity.
    markdown = summary_markdown(run_rows, controller, timing_text(timing), period, runs=runs, current=run)
    (args.out / "summary.md").write_text(markdown)
    figures = write_figures(run_rows, args.out, label=run.timing_text(), beside=beside)
    print(markdown)
    sim_seconds = sum(int(r["steps"]) for r in rows) * robot.mj_model.opt.timestep
    episode_wall = sum(float(r["wall_time"]) for r in rows)
    rtf = sim_seconds / episode_wall if episode_wall > 0 else float("nan")
    print(f"real-time factor per worker: {rtf:.2f} (simulated {sim_seconds:.1f} s in {episode_wall:.1f} s of episode wall time)")
    print(
        f"this invocation: {wall:.1f} s wall; results {args.out / STORE_NAME} (flat: {EXPORT_NAME}); "
        f"figures {', '.join(p.name for p in figures)}"
    )
    if args.video:
        render_videos(args, robot, rows, trajectories, make_controller)
    summary = summarize(rows)
    return 0 if summary else 1


if __name__ == "__main__":
    sys.exit(main())
