"""Residuals on the H1-2: Rx (tangent of x) and Ru against central differences; mutants must fail."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_state

from wbc_avoid import InvalidInputError
from wbc_avoid.costs import (
    CoMPositionResidual,
    ControlResidual,
    CostConfigError,
    FramePlacementResidual,
    FrameTranslationResidual,
    LinearStateResidual,
    Residual,
    StateResidual,
)
from wbc_avoid.kinematics import update_kinematics, update_kinematics_derivatives
from wbc_avoid.state import StateMultibody

TOL = 1e-6
SEEDS = (0, 1, 2)
FRAMES = ("left_foot", "right_elbow_link", "cps_torso_link_02", "pelvis")


def kinematics(model: pin.Model, x: np.ndarray, derivatives: bool = True) -> pin.Data:
    """A Pinocchio data fulfilling the kinematics contract at x = (q, v)."""
    data = model.createData()
    q, v = x[: model.nq], x[model.nq :]
    update_kinematics(model, data, q, v)
    if derivatives:
        update_kinematics_derivatives(model, data, q)
    return data


def residual_at(res: Residual, model: pin.Model, x: np.ndarray, u: np.ndarray | None) -> np.ndarray:
    rd = res.create_data()
    res.calc(rd, x, u, kinematics(model, x, derivatives=False))
    return rd.r.copy()


def finite_differences(res: Residual, state: StateMultibody, x: np.ndarray, u: np.ndarray, h: float = 1e-6):
    """Central differences of r: along x ⊕ dx (q with pin.integrate, v additively) and along u."""
    Rx = np.zeros((res.nr, state.ndx))
    Ru = np.zeros((res.nr, res.nu))
    for i in range(state.ndx):
        dx = np.zeros(state.ndx)
        dx[i] = h
        rp = residual_at(res, state.model, state.integrate(x, dx), u)
        rm = residual_at(res, state.model, state.integrate(x, -dx), u)
        Rx[:, i] = (rp - rm) / (2 * h)
    for j in range(res.nu):
        du = np.zeros(res.nu)
        du[j] = h
        Ru[:, j] = (residual_at(res, state.model, x, u + du) - residual_at(res, state.model, x, u - du)) / (2 * h)
    return Rx, Ru


def analytic(res: Residual, model: pin.Model, x: np.ndarray, u: np.ndarray):
    rd = res.create_data()
    data = kinematics(model, x)
    res.calc(rd, x, u, data)
    res.calc_diff(rd, x, u, data)
    return rd


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    """‖a − b‖ / ‖b‖ (Frobenius); ‖a‖ when b = 0."""
    nb = np.linalg.norm(b)
    return float(np.linalg.norm(a - b) / nb) if nb > 0 else float(np.linalg.norm(a))


def jacobian_errors(res: Residual, state: StateMultibody, x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    rd = analytic(res, state.model, x, u)
    Rx_fd, Ru_fd = finite_differences(res, state, x, u)
    return rel_err(rd.Rx, Rx_fd), rel_err(rd.Ru, Ru_fd)


def sample(h12, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q, v = random_state(h12, rng)
    u = h12.u_home + rng.normal(scale=0.3, size=h12.nu)
    return np.r_[q, v], u


def random_placement(rng: np.random.Generator, around: pin.SE3) -> pin.SE3:
    """A placement within ~1 rad and ~0.5 m of ``around`` (log6 stays away from angle pi)."""
    return around * pin.exp6(np.r_[rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.6, 0.6, 3)])


def make_residuals(h12, state: StateMultibody, x: np.ndarray, seed: int) -> dict[str, Residual]:
    rng = np.random.default_rng(100 + seed)
    model, nu = h12.model, h12.nu
    x_ref, _ = sample(h12, 1000 + seed)
    data = kinematics(model, x)
    out: dict[str, Residual] = {
        "state": StateResidual(state, x_ref, nu),
        "control": ControlResidual(nu, h12.u_home, ndx=state.ndx),
        "com": CoMPositionResidual(model, rng.normal(size=3), nu),
        "linear_state": LinearStateResidual(state, x_ref, rng.normal(size=(7, state.ndx)), rng.normal(size=7), nu),
    }
    for name in FRAMES:
        fid = h12.frame_id(name)
        out[f"translation:{name}"] = FrameTranslationResidual(model, fid, rng.normal(size=3), nu)
        out[f"placement:{name}"] = FramePlacementResidual(model, fid, random_placement(rng, data.oMf[fid]), nu)
    return out


@pytest.fixture(scope="module")
def state(h12) -> StateMultibody:
    return StateMultibody(h12.model)


@pytest.mark.parametrize("seed", SEEDS)
def test_jacobians_match_finite_differences(h12, state, seed: int) -> None:
    x, u = sample(h12, seed)
    errors = {}
    for name, res in make_residuals(h12, state, x, seed).items():
        errors[name] = jacobian_errors(res, state, x, u)
    bad = {k: v for k, v in errors.items() if max(v) > TOL}
    assert not bad, f"Rx/Ru relative errors above {TOL}: {bad}"


def test_residual_values(h12, state) -> None:
    x, u = sample(h12, 7)
    model = h12.model
    data = kinematics(model, x)
    fid = h12.frame_id("left_foot")
    ref = np.array([0.1, -0.2, 0.3])
    M_ref = random_placement(np.random.default_rng(3), data.oMf[fid])
    x_ref, _ = sample(h12, 8)
    cases = [
        (StateResidual(state, x_ref, h12.nu), np.r_[pin.difference(model, x_ref[:28], x[:28]), x[28:] - x_ref[28:]]),
        (ControlResidual(h12.nu, h12.u_home, ndx=state.ndx), u - h12.u_home),
        (CoMPositionResidual(model, ref, h12.nu), pin.centerOfMass(model, model.createData(), x[:28]) - ref),
        (FrameTranslationResidual(model, "left_foot", ref, h12.nu), data.oMf[fid].translation - ref),
        (FramePlacementResidual(model, fid, M_ref, h12.nu), pin.log6(M_ref.actInv(data.oMf[fid])).vector),
    ]
    for res, expected in cases:
        rd = res.create_data()
        res.calc(rd, x, u, data)
        assert rd.r.shape == (res.nr,) and rd.Rx.shape == (res.nr, state.ndx) and rd.Ru.shape == (res.nr, h12.nu)
        assert np.allclose(rd.r, expected, atol=1e-12), type(res).__name__
    # at the reference the residual vanishes
    res = FramePlacementResidual(model, fid, data.oMf[fid], h12.nu)
    rd = res.create_data()
    res.calc(rd, x, u, data)
    assert np.allclose(rd.r, 0.0, atol=1e-12)


# ------------------------------------------------------------------- mutants
class NoRotationTranslation(FrameTranslationResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:  # LOCAL Jacobian used as if it were world-aligned
        rdata.Rx[:, : self.model.nv] = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL)[:3]


class WorldJacobianTranslation(FrameTranslationResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:  # WORLD linear part is the velocity of the origin point
        rdata.Rx[:, : self.model.nv] = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.WORLD)[:3]


class NoJlogPlacement(FramePlacementResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:
        rdata.Rx[:, : self.model.nv] = pin.getFrameJacobian(self.model, pin_data, self.frame_id, pin.LOCAL)


class FlippedState(StateResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:  # d/d x_ref instead of d/d x
        rdata.Rx[:] = self.state.Jdiff(self.x_ref, x)[0]


class FlippedCoM(CoMPositionResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:
        rdata.Rx[:, : self.model.nv] = -pin_data.Jcom


class UnmappedLinearState(LinearStateResidual):
    def calc_diff(self, rdata, x, u, pin_data) -> None:  # S applied to the tangent of x_ref, not of x
        rdata.Rx[:] = self.S @ self.difference.state.Jdiff(self.x_ref, x)[0]


def test_mutants_fail_the_check(h12, state) -> None:
    """Each classic mistake is caught by the same finite-difference check."""
    x, u = sample(h12, 0)
    model, nu = h12.model, h12.nu
    data = kinematics(model, x)
    fid = h12.frame_id("cps_torso_link_02")
    x_ref, _ = sample(h12, 5)
    mutants = [
        NoRotationTranslation(model, fid, np.zeros(3), nu),
        WorldJacobianTranslation(model, fid, np.zeros(3), nu),
        NoJlogPlacement(model, fid, random_placement(np.random.default_rng(0), data.oMf[fid]), nu),
        FlippedState(state, x_ref, nu),
        FlippedCoM(model, np.zeros(3), nu),
        UnmappedLinearState(state, x_ref, np.random.default_rng(1).normal(size=(5, state.ndx)), np.zeros(5), nu),
    ]
    for res in mutants:
        err_x, _ = jacobian_errors(res, state, x, u)
        assert err_x > 1e-2, f"{type(res).__name__} passes the check (error {err_x:.1e})"


# ------------------------------------------------------------------ interface
def test_terminal_and_configuration_errors(h12, state) -> None:
    model, nu = h12.model, h12.nu
    x, _ = sample(h12, 0)
    ctrl = ControlResidual(nu, ndx=state.ndx)
    assert ctrl.uses_u and not ctrl.uses_x and np.array_equal(ctrl.u_ref, np.zeros(nu))
    with pytest.raises(CostConfigError):
        ctrl.calc(ctrl.create_data(), x, None, None)
    res = StateResidual(state, x, nu)
    assert res.uses_x and not res.uses_u
    res.calc(res.create_data(), x, None, None)  # no u needed
    with pytest.raises(CostConfigError):
        FrameTranslationResidual(model, model.nframes, np.zeros(3), nu)
    with pytest.raises(CostConfigError):
        FrameTranslationResidual(model, "no_such_frame", np.zeros(3), nu)
    with pytest.raises(InvalidInputError):
        CoMPositionResidual(model, np.zeros(2), nu)
    with pytest.raises(InvalidInputError):
        StateResidual(state, x[:-1], nu)
    with pytest.raises(InvalidInputError):
        ControlResidual(nu, np.full(nu, np.nan), ndx=state.ndx)
    with pytest.raises(InvalidInputError):
        FramePlacementResidual(model, 1, np.eye(4), nu)
    with pytest.raises(TypeError):
        Residual(3, state.ndx, nu)  # abstract


def test_reference_is_copied_and_settable(h12, state) -> None:
    model = h12.model
    ref = np.zeros(3)
    res = CoMPositionResidual(model, ref, h12.nu)
    ref[0] = 5.0
    assert res.ref[0] == 0.0
    res.ref = np.ones(3)
    x, u = sample(h12, 0)
    data = kinematics(model, x)
    rd = res.create_data()
    res.calc(rd, x, u, data)
    assert np.allclose(rd.r, data.com[0] - 1.0)


def test_state_jacobian_free_flyer_block_is_the_full_dDifference(h12, state) -> None:  # noqa: N802
    """The state residual writes only the free-flyer block of dDifference (the rest is the constant
    identity): its Rx equals that of the full model's dDifference at seeded random states, also
    after the data's Rx was rebound to another buffer."""
    assert StateResidual(state, np.r_[h12.q_home, np.zeros(h12.nv)], h12.nu)._ff is not None
    nv = h12.nv
    for seed in SEEDS:
        x, u = sample(h12, seed)
        x_ref, _ = sample(h12, 500 + seed)
        res = StateResidual(state, x_ref, h12.nu)
        rd = res.create_data()
        buf = np.full_like(rd.Rx, np.nan)
        buf[...] = rd.Rx  # a rebinding copies the contents (as CostSumData / CostSumBatch do)
        rd.Rx = buf
        res.calc(rd, x, u, None)
        res.calc_diff(rd, x, u, None)
        expected = np.zeros((2 * nv, 2 * nv))
        expected[:nv, :nv] = pin.dDifference(h12.model, x_ref[: h12.nq], x[: h12.nq], pin.ARG1)
        expected[nv:, nv:] = np.eye(nv)
        np.testing.assert_array_equal(rd.Rx, expected)


def test_kinematic_declarations(h12, state) -> None:
    from wbc_avoid.costs.residuals import kinematic_frames, kinematic_level

    x, _ = sample(h12, 0)
    res = make_residuals(h12, state, x, 0)
    assert kinematic_level(res["state"]) == kinematic_level(res["control"]) == "none"
    assert kinematic_frames(res["state"]) == kinematic_frames(res["control"]) == ()
    assert kinematic_level(res["com"]) == "position" and kinematic_frames(res["com"]) == ()
    fid = h12.frame_id("left_foot")
    for kind in ("translation", "placement"):
        assert kinematic_level(res[f"{kind}:left_foot"]) == "position"
        assert kinematic_frames(res[f"{kind}:left_foot"]) == (fid,)

    class Sub(CoMPositionResidual):  # inherits the declaration only: not trusted
        pass

    class Declared(CoMPositionResidual):
        kinematics = "position"
        frames = (3, 4)

    sub = Sub(h12.model, np.zeros(3), h12.nu)
    assert kinematic_level(sub) == "velocity" and kinematic_frames(sub) is None
    dec = Declared(h12.model, np.zeros(3), h12.nu)
    assert kinematic_level(dec) == "position" and kinematic_frames(dec) == (3, 4)
    sub.kinematics = "none"  # an instance declaration counts
    assert kinematic_level(sub) == "none"
    sub.kinematics = "bogus"
    assert kinematic_level(sub) == "velocity"


def test_linear_state_from_value_is_the_quadratic_model(h12, state) -> None:
    """0.5 |r|^2 of LinearStateResidual.from_value equals 0.5 dx' Vxx dx + Vx' dx up to a constant,
    dx = x ⊖ x_ref, at seeded random states, for a Vxx of full rank and one with a null space
    (the gradient then in Vxx's range); bad inputs are refused."""
    rng = np.random.default_rng(11)
    n, nu = state.ndx, h12.nu
    x_ref, _ = sample(h12, 21)
    A = rng.normal(size=(n, n))  # noqa: N806
    B = rng.normal(size=(n - 4, n))  # noqa: N806
    for Vxx in (A.T @ A + 0.1 * np.eye(n), B.T @ B):  # noqa: N806
        Vx = Vxx @ rng.normal(size=n)  # noqa: N806
        res = LinearStateResidual.from_value(state, x_ref, Vxx, Vx, nu)
        assert res.nr == np.linalg.matrix_rank(Vxx)
        gaps = []
        for seed in range(3):
            x, _ = sample(h12, 30 + seed)
            rd = res.create_data()
            res.calc(rd, x, None, None)
            dx = state.diff(x_ref, x)
            gaps.append(0.5 * rd.r @ rd.r - (0.5 * dx @ Vxx @ dx + Vx @ dx))
        assert np.ptp(gaps) < 1e-8 * max(1.0, abs(gaps[0]))
    with pytest.raises(CostConfigError, match="negative eigenvalue"):
        LinearStateResidual.from_value(state, x_ref, -np.eye(n), np.zeros(n), nu)
    with pytest.raises(CostConfigError, match="symmetric"):
        LinearStateResidual.from_value(state, x_ref, A, np.zeros(n), nu)
    with pytest.raises(CostConfigError, match=r"S must be \(nr, 54\)"):
        LinearStateResidual(state, x_ref, np.eye(3), np.zeros(3), nu)
    with pytest.raises(CostConfigError, match="finite"):
        LinearStateResidual(state, x_ref, np.full((2, n), np.nan), np.zeros(2), nu)
