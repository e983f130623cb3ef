"""Where the episodes of an evaluation grid run (:func:`wbc_avoid.evaluation.run_grid`'s ``backend``).

A backend only simulates: it takes the episodes still to run and yields one
:class:`EpisodeResult` per episode as each finishes; the driver (``run_grid``) writes every
result into the results store itself. Resume, no-duplicate and no-loss therefore hold alike on
every backend (and the store's UNIQUE key would refuse a second write of an episode anyway).

- :class:`LocalBackend` (the default): in this process for one worker, else a pool of spawned
  processes on this machine. Needs nothing beyond the package.
- :class:`RayBackend`: one Ray actor per worker, on a local Ray instance or on a cluster
  (``address="auto"``: the one ``ray start`` made). Needs the ``ray`` extra
  (``pip install "wbc_avoid[ray]"``); Ray is imported only when such a backend runs.

Every worker (a pool process, an actor) is an :class:`EpisodeWorker`: it loads the robot model
once and builds each grid cell's controller (an AvoidMPC compiles its functions) the first time
it meets the cell, then reuses both for all its episodes. What getting ready cost is reported
with the episode it preceded (:attr:`EpisodeResult.startup`), so the driver can tell the
start-up cost of each worker apart from the episodes' own wall time.
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import ClassVar, Protocol, runtime_checkable

from .errors import InvalidInputError
from .launcher import Trajectory
from .results import EpisodeKey, Outcome
from .robot import Robot, load_h12
from .sim import Controller, EpisodeConfig, run_episode

__all__ = [
    "BACKENDS",
    "Backend",
    "EpisodeResult",
    "EpisodeWorker",
    "GridTask",
    "LocalBackend",
    "RayBackend",
    "WorkerLostError",
    "WorkerStartError",
    "make_backend",
]

ControllerFactory = Callable[[Robot, str, str, float, dict], Controller]
"""(robot, controller, sensor set, range [m], options) -> controller (:func:`~wbc_avoid.evaluation.make_controller`)."""
Job = tuple[EpisodeKey, Trajectory]
"""One episode to run: its key and its launch."""
Note = Callable[[str], None]
"""Where a backend tells the driver what happened beside the episodes (a lost worker, a cluster joined)."""

RAY_EXTRA = 'pip install "wbc_avoid[ray]"'


@dataclass(frozen=True)
class GridTask:
    """What every worker of a grid shares: the controller factory and the episode settings."""

    factory: ControllerFactory
    episode: EpisodeConfig


@dataclass(frozen=True)
class EpisodeResult:
    """One finished episode, as a worker returns it to the driver.

    ``worker`` names the process (``host:pid``); ``startup`` [s] is what that worker spent
    getting ready for this episode: before its first, its whole start-up as the driver saw it
    (process, imports, robot model, controller); before a cell's first episode there, building
    the cell's controller; 0 when everything was built already."""

    key: EpisodeKey
    outcome: Outcome
    worker: str
    startup: float


class EpisodeWorker:
    """Runs episodes, building the robot once and each cell's controller once (module docstring)."""

    def __init__(self, task: GridTask) -> None:
        start = time.perf_counter()
        self.task = task
        self.robot = load_h12()
        self.controllers: dict[tuple, Controller] = {}
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self._startup = time.perf_counter() - start

    def run(self, job: Job) -> EpisodeResult:
        key, trajectory = job
        start = time.perf_counter()
        cell = (key.run.controller, key.run.options, key.config, key.sensing_range)
        if cell not in self.controllers:
            options = json.loads(key.run.options)
            self.controllers[cell] = self.task.factory(self.robot, key.run.controller, key.config, key.sensing_range, options)
        startup, self._startup = self._startup + time.perf_counter() - start, 0.0
        record = run_episode(self.robot, self.controllers[cell], trajectory, self.task.episode)
        return EpisodeResult(key, Outcome.of(record, self.robot.u_home), self.name, startup)

    def pid(self) -> int:
        return os.getpid()


class _FirstResults:
    """Charges each worker's first episode with its whole start-up as the driver waited for it: the
    time from asking for the worker to that episode's result, less the episode's own wall time
    (the process, its imports, the robot model, the first controller), not only what the worker
    measured of its building (it cannot time the imports that unpickling its task made)."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def __call__(self, result: EpisodeResult, asked: float) -> EpisodeResult:
        if result.worker in self.seen:
            return result
        self.seen.add(result.worker)
        waited = time.perf_counter() - asked - result.outcome.wall_time
        return replace(result, startup=max(result.startup, waited))


@runtime_checkable
class Backend(Protocol):
    """Runs episodes somewhere and yields their results as they finish (in any order), each once.

    ``workers``: how many workers (None: one per CPU the backend has). ``note``: messages for the
    driver's log. A backend writes nothing: the driver stores what it yields. Closing the iterator
    early (an error in the driver, Ctrl-C) stops the workers."""

    name: ClassVar[str]

    def run(self, task: GridTask, jobs: Sequence[Job], workers: int | None, note: Note) -> Iterator[EpisodeResult]: ...


_WORKER: list[EpisodeWorker] = []  # the pool process's worker


def _init_pool_worker(task: GridTask) -> None:
    _WORKER[:] = [EpisodeWorker(task)]


def _run_pool_job(job: Job) -> EpisodeResult:
    return _WORKER[0].run(job)


@dataclass(frozen=True)
class LocalBackend:
    """This machine: one worker runs in this process, more in a pool of spawned processes.

    Args:
        tries: pools started before :class:`WorkerLostError`. A pool worker that dies mid-episode
            (its process killed, e.g. by the out-of-memory killer) breaks the pool: the episodes
            it had not finished fail together, since the pool cannot tell which one killed the
            worker. They are run again in a new pool; an episode that kills every worker it
            runs on thus stops the run after ``tries`` pools. The episodes already finished are
            kept (each is yielded once).
    """

    tries: int = 3
    name: ClassVar[str] = "local"

    def __post_init__(self) -> None:
        if isinstance(self.tries, bool) or not isinstance(self.tries, int) or self.tries < 1:
            raise InvalidInputError(f"LocalBackend.tries must be an integer >= 1, got {self.tries!r}")

    def run(self, task: GridTask, jobs: Sequence[Job], workers: int | None, note: Note) -> Iterator[EpisodeResult]:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        workers = min(workers or os.cpu_count() or 1, len(jobs))
        if workers <= 1:
            if jobs:
                worker = EpisodeWorker(task)
                yield from map(worker.run, jobs)
            return
        first, start = _FirstResults(), time.perf_counter()
        left = list(jobs)
        for attempt in range(1, self.tries + 1):
            pool = ProcessPoolExecutor(min(workers, len(left)), mp.get_context("spawn"), _init_pool_worker, (task,))
            futures = {pool.submit(_run_pool_job, job): job for job in left}
            done = set()
            try:
                for future in as_completed(futures):
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        break
                    done.add(future)
                    yield first(result, start)
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            left = [job for future, job in futures.items() if future not in done]
            if not left:
                return
            if attempt < self.tries:
                note(f"local: a pool worker was lost (pool {attempt}/{self.tries}); {len(left)} unfinished episode(s) go to a new pool")
        lost = f"a local pool worker was lost in each of {self.tries} pools"
        raise WorkerLostError(f"{lost}; {len(left)} episode(s) unfinished (run again to resume from the store)")


class WorkerLostError(RuntimeError):
    """An episode's worker was lost on every one of its tries (e.g. the episode crashes its process)."""


class WorkerStartError(RuntimeError):
    """A Ray worker could not start: building its :class:`EpisodeWorker` raised (e.g. wbc_avoid is
    not installed on the node it was placed on). Not retried: every new worker would fail alike."""


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"the Ray backend needs Ray, an optional extra: {RAY_EXTRA}") from exc
    return ray


_ADDRESS = re.compile(r"(ray://)?[^\s:/]+:[0-9]{1,5}")


@dataclass
class RayBackend:
    """Ray: one actor per worker (each one CPU), an episode at a time each, results to the driver.

    Args:
        address: the cluster to join (``auto``: the one ``ray start`` made on this machine,
            ``HOST:PORT``, ``ray://HOST:10001``); None: a new local Ray instance for the run, with
            as many CPUs as ``workers`` (default: this machine's), stopped after the run. A Ray
            already initialized in this process is used as it is, and left running.
        tries: runs of one episode before :class:`WorkerLostError`: when an actor dies (its process
            killed, its node gone), its episode goes back to the queue and a new actor takes its place.

    Actors rather than plain tasks: an actor is a process that keeps its :class:`EpisodeWorker`
    (robot model, compiled functions, controllers) across its episodes (each episode is one task
    of it), and the driver knows which episode each runs, so a lost one is rerun (its result is
    yielded once: the lost try returns nothing, and the store would refuse a second write anyway).
    On a cluster, wbc_avoid (with its robot files: a plain ``pip install``) must be importable on
    every node; the controller factory is sent by reference, the launches with each episode.
    Workers beyond the CPUs Ray has are not started (their actors would wait for a CPU forever):
    the run notes how many it got.
    """

    address: str | None = None
    tries: int = 3
    name: ClassVar[str] = "ray"
    _started: bool = field(default=False, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.tries < 1:
            raise InvalidInputError(f"RayBackend.tries must be >= 1, got {self.tries}")
        if self.address is not None and self.address != "auto" and not _ADDRESS.fullmatch(self.address):
            raise InvalidInputError(
                f"Ray address {self.address!r}: give auto (the cluster ray start made here), HOST:PORT or ray://HOST:PORT"
            )

    def connect(self, workers: int | None = None, note: Note = print) -> None:
        """Start or join Ray now (``run`` does it when it has not been done): ``workers`` sizes a new
        local instance. Raises InvalidInputError naming the address when no cluster answers there
        (a ``HOST:PORT`` is first tried with a plain TCP connection, 10 s at most)."""
        ray = _import_ray()
        if ray.is_initialized():
            return
        start = time.perf_counter()
        if self.address is None:
            ray.init(address="local", num_cpus=workers, include_dashboard=False)
        else:
            if self.address != "auto":  # Ray itself retries an address where nothing listens for minutes
                host, _, port = self.address.removeprefix("ray://").rpartition(":")
                try:
                    socket.create_connection((host, int(port)), timeout=10.0).close()
                except OSError as exc:
                    raise InvalidInputError(f"Ray address {self.address!r}: nothing answers at {host}:{port} ({exc})") from exc
            try:
                ray.init(address=self.address)
            except ConnectionError as exc:
                raise InvalidInputError(f"Ray address {self.address!r}: no Ray cluster answers there ({exc})") from exc
        self._started = True
        cpus = ray.cluster_resources().get("CPU", 0)
        where = "a local Ray instance" if self.address is None else f"the Ray cluster at {self.address}"
        note(f"ray: {where}, {cpus:g} CPUs, {len(ray.nodes())} node(s), joined in {time.perf_counter() - start:.1f} s")

    def run(self, task: GridTask, jobs: Sequence[Job], workers: int | None, note: Note) -> Iterator[EpisodeResult]:
        ray = _import_ray()
        lost_errors = (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError)
        try:
            if jobs:
                self.connect(workers, note)
                yield from self._run(ray, lost_errors, task, jobs, workers, note)
        finally:
            if self._started:
                ray.shutdown()
                self._started = False

    def _run(self, ray, lost_errors, task: GridTask, jobs: Sequence[Job], workers: int | None, note: Note) -> Iterator[EpisodeResult]:
        # One CPU per actor: Ray sets OMP_NUM_THREADS=1 in its process, which OpenBLAS and MKL follow
        # unless ray start's environment sets their own variables. (A runtime_env setting them
        # costs about a second per worker: Ray can no longer hand it a process it started ahead.)
        actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(EpisodeWorker)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        if workers is not None and workers > cpus:
            note(f"ray: {workers} workers asked, but Ray has {cpus} CPU(s): {cpus} worker(s)")
        workers = min(workers or cpus, cpus, len(jobs))
        created: dict = {}  # actor -> when it was asked for
        first = _FirstResults()

        def new_actor():
            worker = actor.remote(task)
            created[worker] = time.perf_counter()
            return worker

        actors = [new_actor() for _ in range(workers)]
        idle = list(actors)
        queue = deque((job, 1) for job in jobs)  # (job, its try)
        running: dict = {}  # object ref -> (actor, job, try)
        try:
            while queue or running:
                while idle and queue:
                    worker = idle.pop()
                    job, attempt = queue.popleft()
                    running[worker.run.remote(job)] = (worker, job, attempt)
                (ref,), _ = ray.wait(list(running), num_returns=1)
                worker, job, attempt = running.pop(ref)
                try:
                    result = first(ray.get(ref), created[worker])
                except lost_errors as exc:
                    if getattr(exc, "actor_init_failed", False):
                        raise WorkerStartError(f"a Ray worker could not build its EpisodeWorker: {exc}") from exc
                    key = job[0]
                    where = f"{key.run.controller} {key.config} {key.sensing_range:g} m trajectory {key.trajectory}"
                    if attempt >= self.tries:
                        raise WorkerLostError(f"episode {where}: its worker was lost on all {self.tries} tries ({exc})") from exc
                    note(f"ray: a worker was lost running episode {where} (try {attempt}/{self.tries}); rerunning it on a new worker")
                    ray.kill(worker, no_restart=True)
                    actors.remove(worker)
                    worker = new_actor()
                    actors.append(worker)
                    queue.appendleft((job, attempt + 1))
                    idle.append(worker)
                    continue
                idle.append(worker)
                yield result
        finally:
            for worker in actors:
                ray.kill(worker, no_restart=True)


BACKENDS = ("local", "ray")


def make_backend(name: str, address: str | None = None) -> Backend:
    """The backend of a command line's ``--backend NAME [--address ADDRESS]`` (address: Ray only).

    Raises InvalidInputError naming the value for an unknown backend, an address without
    ``--backend ray`` or a malformed address, and for ``ray`` when Ray is not installed; nothing
    is started (:meth:`RayBackend.connect` joins the cluster)."""
    if name == "local":
        if address is not None:
            raise InvalidInputError(f"--address {address!r} is a Ray cluster's: it needs --backend ray")
        return LocalBackend()
    if name == "ray":
        backend = RayBackend(address)
        try:
            _import_ray()
        except ImportError as exc:
            raise InvalidInputError(f"--backend ray: {exc}") from None
        return backend
    raise InvalidInputError(f"unknown backend {name!r}; choose from {BACKENDS}")
