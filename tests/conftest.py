"""Shared fixtures: the H12 robot is loaded once per test session."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

# Small matrices: multi-threaded BLAS only adds contention on a shared machine (and
# changes timings from run to run). Set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wbc_avoid import Robot, load_h12  # noqa: E402
from wbc_avoid.costs import OBSTACLE  # noqa: E402


@pytest.fixture(scope="session")
def h12() -> Robot:
    return load_h12()


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


class TickingClock:
    """A stand-in for ``time.perf_counter`` that advances ``tick`` seconds per call: budgets and
    charged compute times become deterministic."""

    def __init__(self, tick: float) -> None:
        self.t, self.tick = 0.0, tick

    def __call__(self) -> float:
        self.t += self.tick
        return self.t


def load_benchmark(name: str):
    """The script ``benchmarks/<name>.py`` as a module (its ``main`` is not run)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def random_state(robot: Robot, rng: np.random.Generator, joint_spread: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """A random (q, v): base anywhere with a random orientation, joints within their ranges."""
    model = robot.model
    q = robot.q_home.copy()
    q[0:3] = rng.uniform(-1.0, 1.0, 3) + np.array([0.0, 0.0, 1.0])
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    lo, hi = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    q[7:] = centre + joint_spread * half * rng.uniform(-1.0, 1.0, robot.nu)
    v = rng.normal(scale=1.0, size=robot.nv)
    return q, v


def kinematics_at(robot: Robot, q: np.ndarray, v: np.ndarray | None = None):
    """A Pinocchio data with the kinematics contract fulfilled at (q, v)."""
    from wbc_avoid.kinematics import update_kinematics, update_kinematics_derivatives

    data = robot.model.createData()
    update_kinematics(robot.model, data, q, np.zeros(robot.nv) if v is None else v)
    update_kinematics_derivatives(robot.model, data, q)
    return data


def manifold_fd(robot: Robot, f, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central finite differences of f(q) (array) along the tangent space of q: (f.size, nv)."""
    import pinocchio as pin

    cols = []
    for i in range(robot.nv):
        dq = np.zeros(robot.nv)
        dq[i] = eps
        cols.append((f(pin.integrate(robot.model, q, dq)) - f(pin.integrate(robot.model, q, -dq))).ravel() / (2 * eps))
    return np.stack(cols, axis=1)


def state_fd(robot: Robot, f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central finite differences of f(x) (array) along the tangent space of the state x: (f.size, 2 nv)."""
    from wbc_avoid.state import StateMultibody

    state = StateMultibody(robot.model)
    cols = []
    for i in range(state.ndx):
        dx = np.zeros(state.ndx)
        dx[i] = eps
        cols.append((np.asarray(f(state.integrate(x, dx))) - np.asarray(f(state.integrate(x, -dx)))).ravel() / (2 * eps))
    return np.stack(cols, axis=1)


def residual_fd(robot: Robot, residual, x: np.ndarray, u: np.ndarray | None = None, eps: float = 1e-6) -> np.ndarray:
    """:func:`state_fd` of a residual's r, each evaluation with fresh kinematics and a fresh data: (nr, 2 nv)."""

    def r_at(xx):
        d = residual.create_data()
        residual.calc(d, xx, u, kinematics_at(robot, xx[: robot.nq], xx[robot.nq :]))
        return d.r.copy()

    return state_fd(robot, r_at, x, eps)


def mujoco_at(robot: Robot, q: np.ndarray, p_obs: np.ndarray | None = None):
    """A MuJoCo data at robot configuration q with the obstacle at p_obs, after mj_forward."""
    import mujoco

    mj = robot.mj_model
    d = mujoco.MjData(mj)
    d.qpos[:] = robot.q_to_mujoco(q)
    if p_obs is not None:
        body = mj.body("obstacle")
        adr = mj.jnt_qposadr[body.jntadr[0]]
        d.qpos[adr : adr + 7] = np.r_[p_obs, 1.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(mj, d)
    return d


def set_obstacle(terms, p_obs) -> None:
    """Set the obstacle knot parameter on every term of a list whose residual reads it (the tests'
    lists of terms outside a CostSum; a sum or a problem does it with ``set_knot_parameter``)."""
    for term in terms:
        if OBSTACLE in term.residual.knot_parameters:
            term.residual.set_knot_parameter(OBSTACLE, p_obs)
