"""The results store: every episode of a results folder in one SQLite file, ``OUT/results.sqlite``.

An episode is stored under its identity, everything that determines it (one UNIQUE key):

==================  ===========================================================================
controller          the controller's name (``mpc``, ``hold``)
options             its keyword options, canonical JSON (sorted keys, compact; ``{}``: none)
config              the sensor set (``cps``, ``tof``, ``cps+tof``, ``cps_unnormalized``)
sensing_range       sensing range [m]
trajectory_set      sha256 (hex) of the canonical data of the whole trajectory set (:class:`TrajectorySet`)
trajectory          the launch's index in that set
episode             simulator and timing settings, canonical JSON of :class:`~wbc_avoid.sim.EpisodeConfig`:
                    duration [s], realtime, latency [s] (null: measured), fall_height [m],
                    clearance_range [m], stop_on_failure, record_targets
==================  ===========================================================================

(in SQL, e.g. ``json_extract(episode, '$.duration')``). The first five but config, range and trajectory
make a run (:class:`RunKey`): the episodes one design, one timing, one trajectory set and one duration
give on a grid of cells. The outcome columns are those of :class:`Outcome`; recorded beside each
episode, not part of its identity: ``trajectory_source`` (the file or seed the set came from),
``code_version`` (git commit, or ``wbc_avoid <version>`` outside a checkout), ``dirty`` (tracked
files had local changes; NULL: unknown) and ``recorded_at`` (UTC, ISO 8601).

The code version is recorded, not keyed: a folder resumes across commits that do not change what an
episode does (most do not), and the summary lists the code versions each run's episodes came from,
so a run made by several commits says so. Keying it would rerun every episode after any commit.

Writes: each episode is one ``INSERT ... ON CONFLICT DO NOTHING`` in its own transaction, in WAL
mode with a busy timeout, so that two processes writing one folder never duplicate an episode (the
first write wins, the second is a no-op), a killed run loses at most the episode it was running,
and a reader sees whole episodes only. :meth:`ResultsStore.export_csv` writes the flat export
(``OUT/results.csv``: :data:`EXPORT_FIELDS`, all runs) atomically (a temporary file, then a rename).
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import hashlib
import io
import json
import os
import sqlite3
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from .errors import InvalidInputError, finite_number
from .launcher import Trajectory
from .sim import EpisodeConfig, EpisodeRecord

__all__ = [
    "EXPORT_FIELDS",
    "EXPORT_NAME",
    "FIELDS",
    "STORE_NAME",
    "CodeVersion",
    "EpisodeKey",
    "Outcome",
    "ResultsStore",
    "RunInfo",
    "RunKey",
    "TrajectorySet",
    "canonical_json",
    "trajectory_digest",
]

STORE_NAME = "results.sqlite"
EXPORT_NAME = "results.csv"
SCHEMA_VERSION = 1
ACTION_STEPS = 220
"""Steps of the action magnitude kept per episode (the paper's Fig. 7)."""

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
"""Columns of a results file before the store (and the first columns of the export)."""
EXPORT_FIELDS = (*FIELDS, "options", "trajectory_set", "episode", "trajectory_source", "code_version", "dirty", "recorded_at")
"""Columns of the flat export: the episode's outcome, the rest of its identity, what is recorded beside it."""

_IDENTITY = ("controller", "options", "config", "sensing_range", "trajectory_set", "trajectory", "episode")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    controller TEXT NOT NULL,
    options TEXT NOT NULL,
    config TEXT NOT NULL,
    sensing_range REAL NOT NULL,
    trajectory_set TEXT NOT NULL,
    trajectory INTEGER NOT NULL,
    episode TEXT NOT NULL,
    success INTEGER NOT NULL,
    hit INTEGER NOT NULL,
    hit_time REAL,
    hit_link TEXT,
    hit_geom TEXT,
    fell INTEGER NOT NULL,
    fell_time REAL,
    min_clearance REAL NOT NULL,
    survival_time REAL NOT NULL,
    steps INTEGER NOT NULL,
    wall_time REAL NOT NULL,
    real_time_factor REAL NOT NULL,
    controller_stats TEXT NOT NULL,
    action_magnitude TEXT NOT NULL,
    trajectory_source TEXT NOT NULL,
    code_version TEXT NOT NULL,
    dirty INTEGER,
    recorded_at TEXT NOT NULL,
    UNIQUE (controller, options, config, sensing_range, trajectory_set, trajectory, episode)
)
"""


def canonical_json(value) -> str:
    """Sorted keys, no spaces, no NaN: equal data give equal text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def trajectory_digest(trajectories: Iterable[Trajectory]) -> str:
    """sha256 (hex) of the canonical JSON of the trajectories' data, in order."""
    data = [asdict(t) for t in trajectories]
    return hashlib.sha256(canonical_json(data).encode()).hexdigest()


@dataclass(frozen=True)
class TrajectorySet:
    """Launches with the digest of the whole set they belong to (:func:`trajectory_digest`).

    :meth:`first` keeps the digest: the first N launches of a file are episodes of that file's set,
    so a run on 10 of them resumes into a run on all 100. ``source`` (a path, ``seed 1``) is recorded.
    """

    trajectories: tuple[Trajectory, ...]
    digest: str
    source: str = ""

    @classmethod
    def of(cls, trajectories: Sequence[Trajectory], source: str = "") -> TrajectorySet:
        trajectories = tuple(trajectories)
        indices = [t.index for t in trajectories]
        if len(set(indices)) != len(indices):
            raise InvalidInputError(f"trajectory set {source or '(given)'}: indices repeat, episodes would share a key")
        return cls(trajectories, trajectory_digest(trajectories), source)

    def first(self, n: int) -> TrajectorySet:
        """The first ``n`` launches (InvalidInputError beyond the set's size)."""
        if not 1 <= n <= len(self.trajectories):
            raise InvalidInputError(f"{self.source or 'the trajectory set'} holds {len(self.trajectories)} trajectories, not {n}")
        return replace(self, trajectories=self.trajectories[:n])

    def __len__(self) -> int:
        return len(self.trajectories)


def _episode_json(episode: EpisodeConfig) -> str:
    settings = {f.name: getattr(episode, f.name) for f in fields(episode)}
    # 3 and 3.0 are the same duration: numbers as floats (booleans and None as they are).
    return canonical_json({k: float(v) if finite_number(v) else v for k, v in settings.items()})


@dataclass(frozen=True, order=True)
class RunKey:
    """What a run holds fixed: controller, its options (canonical JSON), the trajectory set's digest
    and the episode settings (canonical JSON of EpisodeConfig)."""

    controller: str
    options: str
    trajectory_set: str
    episode: str

    @classmethod
    def of(cls, controller: str, options: dict | None, trajectory_set: str, episode: EpisodeConfig) -> RunKey:
        return cls(controller, canonical_json(dict(options or {})), trajectory_set, _episode_json(episode))

    @property
    def settings(self) -> dict:
        """The episode settings (EpisodeConfig's fields)."""
        return json.loads(self.episode)

    def options_text(self) -> str:
        """``n_knots=24 smooth=true``, or ``defaults``."""
        return " ".join(f"{k}={json.dumps(v)}" for k, v in sorted(json.loads(self.options).items())) or "defaults"

    def timing_text(self) -> str:
        """``synchronous``, ``real time, measured`` or ``real time, fixed 40 ms``."""
        settings = self.settings
        if not settings["realtime"]:
            return "synchronous"
        latency = settings["latency"]
        return "real time, measured" if latency is None else f"real time, fixed {1e3 * latency:g} ms"


@dataclass(frozen=True, order=True)
class EpisodeKey:
    """Identity of one episode: its run, grid cell (sensor set, range [m]) and trajectory index."""

    run: RunKey
    config: str
    sensing_range: float
    trajectory: int

    def columns(self) -> dict:
        return {
            "controller": self.run.controller,
            "options": self.run.options,
            "config": self.config,
            "sensing_range": float(self.sensing_range),
            "trajectory_set": self.run.trajectory_set,
            "trajectory": int(self.trajectory),
            "episode": self.run.episode,
        }

    @classmethod
    def of_row(cls, row: dict) -> EpisodeKey:
        """The key of a store row or of an exported text row."""
        run = RunKey(row["controller"], row["options"], row["trajectory_set"], row["episode"])
        return cls(run, row["config"], float(row["sensing_range"]), int(row["trajectory"]))


def action_magnitude(targets: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """L2 norm of the per-step change of the position targets; the first change is from ``initial``."""
    targets = np.asarray(targets, dtype=float)
    previous = np.vstack([np.asarray(initial, dtype=float)[None], targets[:-1]])
    return np.linalg.norm(targets - previous, axis=1)


@dataclass(frozen=True)
class Outcome:
    """What one episode gave (the store's outcome columns). Times in s, distances in m.

    ``hit_time`` / ``fell_time`` are None without a hit / fall, ``hit_link`` / ``hit_geom`` None
    without a hit; ``controller_stats`` is JSON text; ``action_magnitude`` the JSON list of the
    first :data:`ACTION_STEPS` per-step target changes (L2 norm, rad)."""

    success: bool
    hit: bool
    hit_time: float | None
    hit_link: str | None
    hit_geom: str | None
    fell: bool
    fell_time: float | None
    min_clearance: float
    survival_time: float
    steps: int
    wall_time: float
    real_time_factor: float
    controller_stats: str
    action_magnitude: str

    @classmethod
    def of(cls, record: EpisodeRecord, initial: np.ndarray) -> Outcome:
        """The outcome of ``record``; ``initial``: the targets before the first step."""
        magnitude = action_magnitude(record.targets, initial)[:ACTION_STEPS] if record.targets is not None else np.zeros(0)
        return cls(
            success=bool(record.success),
            hit=bool(record.hit),
            hit_time=record.hit_time,
            hit_link=record.hit_link,
            hit_geom=record.hit_geom,
            fell=bool(record.fell),
            fell_time=record.fell_time,
            min_clearance=float(record.min_clearance),
            survival_time=float(record.survival_time),
            steps=int(record.steps),
            wall_time=float(record.wall_time),
            real_time_factor=float(record.real_time_factor),
            controller_stats=json.dumps(record.controller_stats, sort_keys=True),
            action_magnitude=json.dumps([round(float(x), 7) for x in magnitude]),
        )


@dataclass(frozen=True)
class CodeVersion:
    """The code that made an episode: a git commit (``dirty``: tracked files had local changes) or,
    outside a checkout, ``wbc_avoid <version>`` (``dirty`` None)."""

    version: str
    dirty: bool | None

    @classmethod
    def of(cls, provenance: dict) -> CodeVersion:
        """From :func:`wbc_avoid.evaluation.provenance`'s record."""
        if provenance.get("commit"):
            return cls(provenance["commit"], provenance.get("dirty"))
        return cls(f"wbc_avoid {provenance.get('versions', {}).get('wbc_avoid')}", None)

    def text(self) -> str:
        return self.version[:10] + (" (dirty)" if self.dirty else "")


@dataclass(frozen=True)
class RunInfo:
    """What a store holds of one run: its cells ((sensor set, range [m], episodes), sorted), the
    episode count, the trajectory sources and code versions (``short (dirty)``) its episodes name."""

    run: RunKey
    cells: tuple[tuple[str, float, int], ...]
    episodes: int
    sources: tuple[str, ...]
    code_versions: tuple[str, ...]


def _text(row: sqlite3.Row) -> dict[str, str]:
    """A store row as the flat export's text (:data:`EXPORT_FIELDS`), the form report.py reads."""

    def time(x):
        return "" if x is None else f"{x:.3f}"

    return {
        "controller": row["controller"],
        "config": row["config"],
        "sensing_range": repr(float(row["sensing_range"])),
        "trajectory": str(row["trajectory"]),
        "success": str(row["success"]),
        "hit": str(row["hit"]),
        "hit_time": time(row["hit_time"]),
        "hit_link": row["hit_link"] or "",
        "hit_geom": row["hit_geom"] or "",
        "fell": str(row["fell"]),
        "fell_time": time(row["fell_time"]),
        "min_clearance": f"{row['min_clearance']:.6g}",
        "survival_time": f"{row['survival_time']:.3f}",
        "steps": str(row["steps"]),
        "wall_time": f"{row['wall_time']:.4f}",
        "real_time_factor": f"{row['real_time_factor']:.4f}",
        "controller_stats": row["controller_stats"],
        "action_magnitude": row["action_magnitude"],
        "options": row["options"],
        "trajectory_set": row["trajectory_set"],
        "episode": row["episode"],
        "trajectory_source": row["trajectory_source"],
        "code_version": row["code_version"],
        "dirty": "" if row["dirty"] is None else str(row["dirty"]),
        "recorded_at": row["recorded_at"],
    }


class ResultsStore:
    """One results folder's episodes (module docstring): ``with ResultsStore(out / STORE_NAME) as store: ...``.

    Args:
        path: the SQLite file.
        create: make the file (and its schema) if missing; False: InvalidInputError instead.

    A file that is not a store of this schema raises InvalidInputError naming it.
    """

    def __init__(self, path: str | Path, create: bool = True) -> None:
        self.path = Path(path)
        if self.path.exists():
            check_store(self.path)
        elif not create:
            raise InvalidInputError(f"no results store at {self.path}")
        self._db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA busy_timeout = 60000")
        try:
            self._wal()
            with self._transaction():  # two processes creating one store: one at a time
                version = self._db.execute("PRAGMA user_version").fetchone()[0]
                if version not in (0, SCHEMA_VERSION):
                    raise InvalidInputError(f"{self.path}: results store schema {version}, this code reads {SCHEMA_VERSION}")
                self._db.execute(_SCHEMA)
                columns = tuple(r["name"] for r in self._db.execute("PRAGMA table_info(episodes)"))
                if columns != (*_IDENTITY, *(f.name for f in fields(Outcome)), *EXPORT_FIELDS[-4:]):
                    raise InvalidInputError(f"{self.path} is not a wbc_avoid results store (its episodes table differs)")
                self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except BaseException:
            self._db.close()
            raise

    def _wal(self) -> None:
        """Switch the file to WAL. SQLite answers a journal-mode change with "database is locked" at
        once, without waiting on the busy timeout, while another process creates the file: retry
        for up to the busy timeout (60 s)."""
        deadline = time.monotonic() + 60.0
        while True:
            try:
                self._db.execute("PRAGMA journal_mode = WAL")
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(0.01)

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._db.close()

    def add(self, key: EpisodeKey, outcome: Outcome, code: CodeVersion, source: str = "") -> bool:
        """Store one episode in one transaction; False (and nothing written) when its key is held already."""
        values = {
            **key.columns(),
            **asdict(outcome),
            "trajectory_source": source,
            "code_version": code.version,
            "dirty": None if code.dirty is None else int(code.dirty),
            "recorded_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
        names = ", ".join(values)
        marks = ", ".join(f":{k}" for k in values)
        with self._transaction():
            cursor = self._db.execute(f"INSERT INTO episodes ({names}) VALUES ({marks}) ON CONFLICT DO NOTHING", values)
        return cursor.rowcount == 1

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[None]:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")

    def _select(self, run: RunKey | None) -> list[sqlite3.Row]:
        where, args = "", ()
        if run is not None:
            where, args = (
                "WHERE controller = ? AND options = ? AND trajectory_set = ? AND episode = ?",
                (
                    run.controller,
                    run.options,
                    run.trajectory_set,
                    run.episode,
                ),
            )
        return self._db.execute(f"SELECT * FROM episodes {where} ORDER BY {', '.join(_IDENTITY)}", args).fetchall()

    def keys(self, run: RunKey | None = None) -> set[EpisodeKey]:
        """The keys held (of ``run`` only, if given)."""
        return {EpisodeKey.of_row(r) for r in self._select(run)}

    def rows(self, run: RunKey | None = None) -> list[dict[str, str]]:
        """The episodes held (of ``run`` only, if given) as text rows (:data:`EXPORT_FIELDS`), in key order."""
        return [_text(r) for r in self._select(run)]

    def runs(self) -> list[RunInfo]:
        """Every run the store holds, in key order."""
        grouped: dict[RunKey, list[sqlite3.Row]] = {}
        for r in self._select(None):
            grouped.setdefault(EpisodeKey.of_row(r).run, []).append(r)
        out = []
        for run, rows in sorted(grouped.items()):
            cells: dict[tuple[str, float], int] = {}
            for r in rows:
                cells[(r["config"], r["sensing_range"])] = cells.get((r["config"], r["sensing_range"]), 0) + 1
            codes = sorted({CodeVersion(r["code_version"], None if r["dirty"] is None else bool(r["dirty"])).text() for r in rows})
            out.append(
                RunInfo(
                    run,
                    tuple((c, rng, n) for (c, rng), n in sorted(cells.items())),
                    len(rows),
                    tuple(sorted({r["trajectory_source"] for r in rows})),
                    tuple(codes),
                )
            )
        return out

    def export_csv(self, path: str | Path) -> Path:
        """Write every episode as a flat CSV (:data:`EXPORT_FIELDS`), atomically; return the path."""
        path = Path(path)
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, EXPORT_FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.rows())
        temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        temporary.write_text(buffer.getvalue())
        os.replace(temporary, path)
        return path


def check_store(path: str | Path) -> None:
    """InvalidInputError naming ``path`` unless it is an SQLite file (a store, or empty); writes nothing."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"{path} is not a file")
    with path.open("rb") as f:
        head = f.read(16)
    if head and head != b"SQLite format 3\x00":
        raise InvalidInputError(f"{path} is not a wbc_avoid results store (not an SQLite file)")
