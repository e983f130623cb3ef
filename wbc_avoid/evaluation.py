"""The paper's evaluation grid: configurations x sensing ranges x trajectories.

Each episode is stored in the results folder's store (:mod:`wbc_avoid.results`,
``OUT/results.sqlite``) under its full identity as soon as it finishes, so an
interrupted run resumes where it stopped and a run with another duration, timing,
controller option or trajectory set adds its own episodes beside the others.
Never a duplicate (even with two processes on one folder), never a lost episode.
``OUT/results.csv`` is the flat export, rewritten from the store after each run.
The episodes run on a backend (:mod:`wbc_avoid.backends`: this machine's processes, or Ray
on one machine or a cluster); on every backend the workers only return their episodes and
this process writes them into the store.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TextIO

import numpy as np

from .backends import Backend, ControllerFactory, EpisodeResult, GridTask, LocalBackend
from .errors import InvalidInputError
from .launcher import Trajectory
from .results import (
    EXPORT_FIELDS,
    EXPORT_NAME,
    FIELDS,
    STORE_NAME,
    CodeVersion,
    EpisodeKey,
    ResultsStore,
    RunKey,
    TrajectorySet,
    action_magnitude,
)
from .robot import Robot, load_h12
from .sim import Controller, EpisodeConfig

__all__ = [
    "PAPER_MPC_SUCCESS",
    "SENSOR_CONFIGS",
    "LEGACY_FIELDS",
    "EpisodeKey",
    "GridProgress",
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

LEGACY_FIELDS = tuple(f for f in FIELDS if f != "hit_geom")
"""Header of results files written before ``hit_geom`` was recorded (read with it empty)."""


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


def load_results(path: str | Path) -> list[dict[str, str]]:
    """Rows of a flat results CSV: the store's export (:data:`~wbc_avoid.results.EXPORT_FIELDS`) or a
    file from before the store (:data:`FIELDS`, or :data:`LEGACY_FIELDS` read with ``hit_geom`` empty).

    Blank lines are skipped; a torn last line (a run killed while writing) is dropped; any other
    line with the wrong number of fields raises InvalidInputError naming the line. A missing file
    reads as no rows. Resuming reads the store, never this file.
    """
    path = Path(path)
    if not path.is_file():
        return []
    lines = path.read_text().splitlines(keepends=True)
    if not lines:
        return []
    header = tuple(next(csv.reader([lines[0]])))
    if header not in (EXPORT_FIELDS, FIELDS, LEGACY_FIELDS):
        raise InvalidInputError(f"{path} is not a wbc_avoid results file (header differs)")
    rows = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parsed = next(csv.reader([line]), [])
        if len(parsed) != len(header) or not line.endswith("\n"):
            if number == len(lines):
                break  # torn last line
            raise InvalidInputError(f"{path}:{number}: {len(parsed)} fields, not {len(header)}")
        rows.append({"hit_geom": ""} | dict(zip(header, parsed, strict=True)))
    return rows


def run_grid(
    out: str | Path,
    factory: ControllerFactory,
    controller: str,
    configs: Sequence[str],
    ranges: Sequence[float],
    trajectories: TrajectorySet | Sequence[Trajectory],
    workers: int | None = 1,
    episode: EpisodeConfig | None = None,
    progress: bool | GridProgress = True,
    options: dict | None = None,
    code: CodeVersion | None = None,
    backend: Backend | None = None,
) -> list[dict[str, str]]:
    """Run every episode of the grid the results folder ``out`` does not hold yet; return the grid's rows.

    Args:
        out: the results folder: episodes go to ``out/results.sqlite`` (:class:`ResultsStore`), and
            ``out/results.csv`` is rewritten from it at the end (all runs, even after an interruption).
        factory: makes the controller of a cell, given ``options``.
        trajectories: the launches, with their set's digest (a plain sequence is its own set).
        workers: worker processes (None: one per CPU of the backend: this machine's, the Ray cluster's).
        progress: print progress lines on stderr (a :class:`GridProgress` to choose the stream and
            read the workers' start-up costs after the run).
        options: the controller's keyword options (part of each episode's identity).
        code: the code version recorded beside each new episode (default: :func:`provenance`'s).
        backend: where the episodes run (:mod:`wbc_avoid.backends`): :class:`LocalBackend` (default:
            this process, or a pool of processes) or :class:`RayBackend` (a local Ray or a cluster).

    Returns:
        The grid's rows (configs x ranges x trajectories) as text (:data:`~wbc_avoid.results.EXPORT_FIELDS`),
        in key order. Workers only simulate and return their episodes; this process writes every
        one into the store, on any backend.
    """
    out = Path(out)
    if out.suffix == ".csv":
        raise InvalidInputError(f"run_grid takes the results folder, not a CSV path: {out}")
    if workers is not None and workers < 1:
        raise InvalidInputError(f"workers must be >= 1 (or None: one per CPU), got {workers}")
    backend = backend or LocalBackend()
    if not isinstance(backend, Backend):
        raise InvalidInputError(f"backend must be a wbc_avoid.backends.Backend (LocalBackend, RayBackend), got {backend!r}")
    trajectories = trajectories if isinstance(trajectories, TrajectorySet) else TrajectorySet.of(trajectories)
    episode = episode or EpisodeConfig()
    run = RunKey.of(controller, options, trajectories.digest, episode)
    cells = [(c, float(r)) for c in dict.fromkeys(configs) for r in dict.fromkeys(float(x) for x in ranges)]
    wanted = {EpisodeKey(run, c, r, t.index): t for c, r in cells for t in trajectories.trajectories}
    code = code or CodeVersion.of(provenance())
    bar = progress if isinstance(progress, GridProgress) else GridProgress(enabled=progress)
    out.mkdir(parents=True, exist_ok=True)
    with ResultsStore(out / STORE_NAME) as store:
        try:
            held = store.keys(run)
            jobs = [(key, t) for key, t in wanted.items() if key not in held]
            bar.start(len(wanted), len(wanted) - len(jobs), backend.name)
            results = backend.run(GridTask(factory, episode), jobs, workers, bar.note)
            try:
                for result in results:
                    if result.key in wanted:  # a backend yields only what it was given; the store refuses a repeat
                        store.add(result.key, result.outcome, code, trajectories.source)
                        bar.step(result)
            finally:
                getattr(results, "close", lambda: None)()  # a generator's: stops the workers when the loop ends early
                bar.close()
        finally:
            store.export_csv(out / EXPORT_NAME)
        return [row for row in store.rows(run) if EpisodeKey.of_row(row) in wanted]


class GridProgress:
    """The driver's progress bar on stderr (both backends), a tqdm bar: done / total, this run's
    episodes, successes and episodes per minute, elapsed time and ETA, redrawn at most every
    ``every`` seconds (and at the end); the backend's notes (a lost worker, the cluster joined)
    printed above it; at the end, one line with the workers' start-up costs.

    After a run: ``startup`` (worker -> seconds it spent getting ready: process, imports, robot
    model, controllers), ``episodes`` (worker -> episodes it ran), ``new`` (episodes this run),
    ``elapsed`` [s], ``notes`` (the backend's messages).
    """

    def __init__(self, enabled: bool = True, stream: TextIO | None = None, every: float = 5.0) -> None:
        self.enabled, self.stream, self.every = enabled, stream, every
        self._bar = None
        self._reset(0, 0, "local")

    def _reset(self, total: int, done: int, backend: str) -> None:
        self.total, self.done, self.backend = total, done, backend
        self.t0, self.new, self.successes = time.perf_counter(), 0, 0
        self.startup: dict[str, float] = {}
        self.episodes: dict[str, int] = {}
        self.notes: list[str] = []

    def start(self, total: int, done: int, backend: str) -> None:
        """A run of ``total`` episodes of which ``done`` are in the store already, on ``backend``."""
        from tqdm import tqdm

        self._reset(total, done, backend)
        self._bar = tqdm(
            total=total,
            initial=done,
            desc=self._counts(),
            file=self._stream,
            disable=not self.enabled,
            mininterval=self.every,
            miniters=1,
            smoothing=0.0,  # the ETA from this run's mean rate
            dynamic_ncols=True,
            bar_format=f"[{backend}] {{n_fmt}}/{{total_fmt}} episodes |{{bar:16}}| {{desc}}, elapsed {{elapsed}}, ETA {{remaining}}",
        )

    @property
    def _stream(self) -> TextIO:
        return self.stream or sys.stderr

    @property
    def elapsed(self) -> float:
        """Seconds since :meth:`start` [s]."""
        return time.perf_counter() - self.t0

    def _counts(self) -> str:
        elapsed = self.elapsed
        rate = 60.0 * self.new / elapsed if elapsed > 0 else 0.0
        return f"{self.new} this run, {self.successes} successes, {rate:.1f} episodes/min"

    def note(self, message: str) -> None:
        """A backend's message: kept in ``notes`` and printed above the bar."""
        self.notes.append(message)
        if self.enabled:
            from tqdm import tqdm

            tqdm.write(f"[{self.backend}] {message}", file=self._stream)

    def step(self, result: EpisodeResult) -> None:
        """One episode stored."""
        self.done += 1
        self.new += 1
        self.successes += int(result.outcome.success)
        self.startup[result.worker] = self.startup.get(result.worker, 0.0) + result.startup
        self.episodes[result.worker] = self.episodes.get(result.worker, 0) + 1
        if self._bar is not None:
            self._bar.set_description_str(self._counts(), refresh=False)
            self._bar.update(1)

    def close(self) -> None:
        """The bar's last state, then the workers' start-up costs."""
        if self._bar is not None:
            self._bar.set_description_str(self._counts(), refresh=False)
            self._bar.close()
            self._bar = None
        if self.startup and self.enabled:
            costs = sorted(self.startup.values())
            stream = self._stream
            stream.write(
                f"[{self.backend}] {len(costs)} worker(s), start-up (process, robot model, compiled functions, controllers) "
                f"per worker: mean {np.mean(costs):.1f} s, max {costs[-1]:.1f} s\n"
            )
            stream.flush()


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

    ``options`` are flat settings of :class:`~wbc_avoid.mpc.AvoidMPC` (``mpc`` only; the fields of
    :class:`~wbc_avoid.config.MPCConfig`, InvalidInputError for others).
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
        return AvoidMPC(robot, sensors=config, sensing_range=sensing_range, **options)  # unknown options raise InvalidInputError
    raise AssertionError("unreachable: validate_cell checked the controller")
