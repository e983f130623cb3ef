"""The paper's evaluation grid: configurations x sensing ranges x trajectories.

Each episode's record is appended as one CSV line as soon as it finishes, so an
interrupted run resumes where it stopped: episodes already in the file are
skipped, and a torn last line (a run killed while writing) is dropped and
re-run. Never a duplicate, never a lost episode.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InvalidInputError
from .launcher import Trajectory
from .robot import Robot, load_h12
from .sim import Controller, EpisodeConfig, EpisodeRecord, run_episode

__all__ = [
    "PAPER_MPC_SUCCESS",
    "SENSOR_CONFIGS",
    "EpisodeKey",
    "action_magnitude",
    "episode_arguments",
    "episode_controller",
    "episode_setup",
    "load_results",
    "parse_options",
    "provenance",
    "run_grid",
]

SENSOR_CONFIGS = ("cps", "tof", "cps+tof", "cps_unnormalized")
PAPER_RANGES = (0.1, 0.15, 0.2, 0.25, 0.5, 1.0, 2.0, 4.0)
# Best success rate of the paper's MPC per configuration: (rate, range [m]).
PAPER_MPC_SUCCESS = {"cps": (0.31, 0.25), "tof": (0.11, 1.0), "cps+tof": (0.25, 0.15), "cps_unnormalized": (0.27, 0.2)}
# Mean (std) action magnitude over the first 220 steps in the paper (Fig. 7).
PAPER_ACTION_MAGNITUDE = {"cps": (0.029, 0.022), "tof": (0.056, 0.036), "cps+tof": (0.039, 0.029)}

FIELDS = (
    "controller",
    "config",
    "sensing_range",
    "trajectory",
    "success",
    "hit",
    "hit_time",
    "hit_link",
    "hit_geom",
    "fell",
    "fell_time",
    "min_clearance",
    "survival_time",
    "steps",
    "wall_time",
    "real_time_factor",
    "controller_stats",
    "action_magnitude",
)
LEGACY_FIELDS = tuple(f for f in FIELDS if f != "hit_geom")
"""Header of results files written before ``hit_geom`` was recorded (read with it empty)."""
ACTION_STEPS = 220


@dataclass(frozen=True, order=True)
class EpisodeKey:
    """Identity of one episode in a grid."""

    controller: str
    config: str
    sensing_range: float
    trajectory: int


def action_magnitude(targets: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """L2 norm of the per-step change of the position targets; the first change is from ``initial``."""
    targets = np.asarray(targets, dtype=float)
    previous = np.vstack([np.asarray(initial, dtype=float)[None], targets[:-1]])
    return np.linalg.norm(targets - previous, axis=1)


def provenance(source: str | Path | None = None) -> dict:
    """What produced a run: a git commit (and whether tracked files had local changes), versions, machine.

    Args:
        source: a path inside the checkout to describe (the runner passes its own folder, so an
            installed copy of the package run from a checkout still names the checkout's commit);
            default: the imported package's folder. ``package_path`` says which code was imported.

    ``commit`` and ``dirty`` are None outside a git checkout.
    """
    import importlib.metadata
    import os
    import platform
    import subprocess

    root = Path(source).resolve() if source is not None else Path(__file__).resolve().parent
    if root.is_file():
        root = root.parent
    commit = dirty = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        )
        dirty = bool(status.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit = dirty = None
    versions = {}
    for dist in ("wbc_avoid", "pin", "mujoco", "casadi", "coal", "numpy", "scipy"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "commit": commit,
        "dirty": dirty,
        "package_path": str(Path(__file__).resolve().parent),
        "versions": versions,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }


def _row(key: EpisodeKey, record: EpisodeRecord, initial: np.ndarray) -> dict[str, str]:
    magnitude = action_magnitude(record.targets, initial)[:ACTION_STEPS] if record.targets is not None else np.zeros(0)
    return {
        "controller": key.controller,
        "config": key.config,
        "sensing_range": repr(key.sensing_range),
        "trajectory": str(key.trajectory),
        "success": str(int(record.success)),
        "hit": str(int(record.hit)),
        "hit_time": "" if record.hit_time is None else f"{record.hit_time:.3f}",
        "hit_link": record.hit_link or "",
        "hit_geom": record.hit_geom or "",
        "fell": str(int(record.fell)),
        "fell_time": "" if record.fell_time is None else f"{record.fell_time:.3f}",
        "min_clearance": f"{record.min_clearance:.6g}",
        "survival_time": f"{record.survival_time:.3f}",
        "steps": str(record.steps),
        "wall_time": f"{record.wall_time:.4f}",
        "real_time_factor": f"{record.real_time_factor:.4f}",
        "controller_stats": json.dumps(record.controller_stats, sort_keys=True),
        "action_magnitude": json.dumps([round(float(x), 7) for x in magnitude]),
    }


def _key_of(row: dict[str, str]) -> EpisodeKey:
    return EpisodeKey(row["controller"], row["config"], float(row["sensing_range"]), int(row["trajectory"]))


def load_results(path: str | Path, repair: bool = False) -> list[dict[str, str]]:
    """Rows of a results CSV. A torn last line is dropped (and removed from the file with ``repair``).

    A file written before ``hit_geom`` was recorded (:data:`LEGACY_FIELDS`) reads with it empty; with
    ``repair`` it is rewritten in the current format, so that new rows append to a consistent file.
    """
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if not lines:
        return []
    header = tuple(next(csv.reader([lines[0]])))
    if header not in (FIELDS, LEGACY_FIELDS):
        raise InvalidInputError(f"{path} is not a wbc_avoid results file (header differs)")
    rows, good = [], [lines[0]]
    for line in lines[1:]:
        parsed = next(csv.reader([line]), [])
        if not line.endswith("\n") or len(parsed) != len(header):
            break  # torn write: this and anything after it is re-run
        rows.append({"hit_geom": ""} | dict(zip(header, parsed, strict=True)))
        good.append(line)
    if repair and header != FIELDS:  # a legacy file: rewritten in the current format before any append
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        path.write_text(buffer.getvalue())
    elif repair and len(good) != len(lines):
        path.write_text("".join(good))
    return rows


def _append(path: Path, row: dict[str, str]) -> None:
    buffer = io.StringIO()
    csv.DictWriter(buffer, FIELDS, lineterminator="\n").writerow(row)
    with path.open("a") as f:
        f.write(buffer.getvalue())
        f.flush()


ControllerFactory = Callable[[Robot, str, str, float], Controller]
_WORKER: dict = {}


def _init_worker(factory: ControllerFactory, episode: EpisodeConfig) -> None:
    _WORKER["robot"] = load_h12()
    _WORKER["factory"] = factory
    _WORKER["episode"] = episode
    _WORKER["controllers"] = {}


def _run_one(job: tuple[EpisodeKey, Trajectory]) -> tuple[EpisodeKey, dict[str, str]]:
    key, trajectory = job
    robot = _WORKER["robot"]
    cache = _WORKER["controllers"]
    ident = (key.controller, key.config, key.sensing_range)
    if ident not in cache:
        cache[ident] = _WORKER["factory"](robot, key.controller, key.config, key.sensing_range)
    record = run_episode(robot, cache[ident], trajectory, _WORKER["episode"])
    return key, _row(key, record, robot.u_home)


def run_grid(
    out_csv: str | Path,
    factory: ControllerFactory,
    controller: str,
    configs: Sequence[str],
    ranges: Sequence[float],
    trajectories: Sequence[Trajectory],
    workers: int = 1,
    episode: EpisodeConfig | None = None,
    progress: bool = True,
) -> list[dict[str, str]]:
    """Run every missing episode of the grid, appending to ``out_csv``; return all rows of the grid."""
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    existing = load_results(out_csv, repair=True)
    if not out_csv.is_file() or out_csv.stat().st_size == 0:
        out_csv.write_text(",".join(FIELDS) + "\n")
    done = {_key_of(r) for r in existing}
    jobs = [
        (EpisodeKey(controller, c, float(r), t.index), t)
        for c in configs
        for r in ranges
        for t in trajectories
        if EpisodeKey(controller, c, float(r), t.index) not in done
    ]
    total = len(configs) * len(ranges) * len(trajectories)
    bar = _Progress(total, total - len(jobs), enabled=progress)
    episode = episode or EpisodeConfig()
    if jobs:
        if workers <= 1:
            _init_worker(factory, episode)
            results: Iterable = map(_run_one, jobs)
            for _key, row in results:
                _append(out_csv, row)
                bar.step(row)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(factory, episode)) as pool:
                for _key, row in pool.imap_unordered(_run_one, jobs):
                    _append(out_csv, row)
                    bar.step(row)
    bar.close()
    wanted = {EpisodeKey(controller, c, float(r), t.index) for c in configs for r in ranges for t in trajectories}
    return [r for r in load_results(out_csv) if _key_of(r) in wanted]


class _Progress:
    """A one-line progress bar with ETA on stderr."""

    def __init__(self, total: int, done: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, done, enabled
        self.start, self.new, self.successes = time.perf_counter(), 0, 0

    def step(self, row: dict[str, str]) -> None:
        self.done += 1
        self.new += 1
        self.successes += int(row["success"])
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        remaining = (self.total - self.done) * elapsed / self.new
        width = 30
        filled = int(width * self.done / self.total)
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
            f"success {self.successes}/{self.new} elapsed {elapsed:5.0f}s ETA {remaining:5.0f}s"
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.new:
            sys.stderr.write("\n")


CONTROLLERS = ("mpc", "hold")


def validate_cell(controller: str, config: str, sensing_range: float) -> None:
    """Raise InvalidInputError for a grid cell that cannot run (checked before any simulation)."""
    if controller not in CONTROLLERS:
        raise InvalidInputError(f"unknown controller {controller!r}; choose from {CONTROLLERS}")
    if config not in SENSOR_CONFIGS:
        raise InvalidInputError(f"unknown sensor configuration {config!r}; choose from {SENSOR_CONFIGS}")
    if not np.isfinite(sensing_range) or sensing_range <= 0:
        raise InvalidInputError(f"sensing range must be a positive distance in m, got {sensing_range}")


def parse_options(items: Iterable[str]) -> dict:
    """AvoidMPC keywords from ``KEY=VALUE`` strings (the scripts' ``--mpc``), VALUE as JSON.

    Raises InvalidInputError naming the item when it has no ``=``, the key is not an identifier or
    the value is not JSON (a number, true/false, null, a quoted string, a list or an object).
    """
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise InvalidInputError(f"--mpc takes KEY=VALUE, got {item!r}")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            raise InvalidInputError(
                f"--mpc {key}: VALUE must be JSON (a number, true/false, null or a quoted string), got {value!r}"
            ) from None
    return options


def episode_arguments(
    parser: argparse.ArgumentParser, *, sensing_range: float, trajectory: int, trajectories: Path, duration: float, duration_help: str = ""
) -> None:
    """Add the one-episode options of the diagnostic scripts to an argparse parser (defaults given):
    ``--config``, ``--range``, ``--trajectory``, ``--trajectories``, ``--duration``, ``--mpc KEY=VALUE``."""
    parser.add_argument("--config", default="cps", help="sensor set (default cps)")
    parser.add_argument("--range", type=float, default=sensing_range, dest="sensing_range", help="sensing range [m]")
    parser.add_argument("--trajectory", type=int, default=trajectory, help="index in the trajectories file")
    parser.add_argument("--trajectories", type=Path, default=trajectories)
    parser.add_argument("--duration", type=float, default=duration, help="simulated seconds [s]" + duration_help)
    parser.add_argument("--mpc", action="append", default=[], metavar="KEY=VALUE", help="AvoidMPC option (JSON value)")


def episode_controller(parser: argparse.ArgumentParser, args: argparse.Namespace, robot: Robot) -> Controller:
    """AvoidMPC of :func:`episode_arguments`' options on ``robot`` (:func:`make_controller`); a bad
    ``--mpc`` item, sensor set or range is a parser error."""
    try:
        return make_controller(robot, "mpc", args.config, args.sensing_range, parse_options(args.mpc))
    except InvalidInputError as exc:
        parser.error(str(exc))


def episode_setup(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[Robot, Trajectory, Controller]:
    """(robot, trajectory, AvoidMPC) of :func:`episode_arguments`' options (:func:`episode_controller`)."""
    from .launcher import load_trajectories

    robot = load_h12()
    controller = episode_controller(parser, args, robot)
    return robot, load_trajectories(args.trajectories, robot)[args.trajectory], controller


def make_controller(robot: Robot, controller: str, config: str, sensing_range: float, options: dict | None = None) -> Controller:
    """Controller of a grid cell: ``hold`` (PD loop at home) or ``mpc`` (AvoidMPC with the sensor set and range).

    ``options`` are extra keyword arguments of :class:`~wbc_avoid.mpc.AvoidMPC` (``mpc`` only).
    """
    from .sim import HoldHome

    validate_cell(controller, config, sensing_range)
    options = dict(options or {})
    if controller == "hold":
        if options:
            raise InvalidInputError(f"controller 'hold' takes no options, got {sorted(options)}")
        return HoldHome(robot)
    if controller == "mpc":
        from .mpc import AvoidMPC

        for reserved in ("sensors", "sensing_range"):
            if reserved in options:
                raise InvalidInputError(f"option {reserved!r} is set by the grid cell (--config / --range), not by an option")
        try:
            return AvoidMPC(robot, sensors=config, sensing_range=sensing_range, **options)
        except TypeError as exc:  # an unknown keyword
            raise InvalidInputError(f"bad AvoidMPC option: {exc}") from exc
    raise AssertionError("unreachable: validate_cell checked the controller")
