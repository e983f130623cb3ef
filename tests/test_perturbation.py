"""Perturbations of an episode (issue 20 part 3): each does what it says, is seeded by (seed,
trajectory index), is part of the results store's key, and None leaves the episode as it was."""

from __future__ import annotations

import json
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from conftest import kinematics_at, load_benchmark, set_obstacle

from wbc_avoid.costs.avoidance import AvoidanceConfig, avoidance_terms, set_skin_faults
from wbc_avoid.errors import InvalidInputError
from wbc_avoid.launcher import Trajectory, aimed_trajectory
from wbc_avoid.perturbation import (
    PUSH_DURATION,
    Perturbation,
    SkinFaults,
    draw_skin_faults,
    episode_effects,
    episode_rng,
    perturbed_model,
    tof_sigma,
)
from wbc_avoid.results import STORE_NAME, ResultsStore, RunKey
from wbc_avoid.sim import EpisodeConfig, run_episode

R = 0.25


class Recorder:
    """Holds home; keeps every observation it is given (and the skin faults, if any)."""

    def __init__(self, robot) -> None:
        self.targets = np.array(robot.u_home)
        self.seen, self.faults = [], "unset"

    def set_skin_faults(self, faults) -> None:
        self.faults = faults

    def reset(self, observation) -> None:
        self.seen = [observation]

    def act(self, observation):
        self.seen.append(observation)
        return self.targets


class NoSkin:
    def __init__(self, robot) -> None:
        self.targets = np.array(robot.u_home)

    def reset(self, observation) -> None:
        pass

    def act(self, observation):
        return self.targets


@pytest.fixture(scope="module")
def throw(h12) -> Trajectory:
    """A ball thrown at the torso from 3 m (in flight from t = 0)."""
    return aimed_trajectory(np.array([3.0, 0.2, 1.2]), np.array([0.0, 0.0, 1.1]), 6.0, index=7)


def observed(robot, trajectory, perturbation, duration=0.1):
    rec = Recorder(robot)
    record = run_episode(robot, rec, trajectory, EpisodeConfig(duration=duration, stop_on_failure=False, perturbation=perturbation))
    return rec, record


# ---------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    "args, match",
    [
        (("gravity", 1.0), "kind"),
        (("push", 0.0), "amount"),
        (("push", float("nan")), "amount"),
        (("push", True), "amount"),
        (("push", "50"), "amount"),
        (("dead_sites", 1.0), "fraction below 1"),
        (("mass_scale", -1.0), "amount"),
        (("push", 50.0, -1), "seed"),
        (("push", 50.0, 1.5), "seed"),
    ],
)
def test_bad_perturbations_are_refused(args, match):
    with pytest.raises(InvalidInputError, match=match):
        Perturbation(*args)


def test_episode_config_refuses_what_is_not_a_perturbation():
    with pytest.raises(InvalidInputError, match="EpisodeConfig.perturbation"):
        EpisodeConfig(perturbation=("push", 50.0, 0))
    assert EpisodeConfig(perturbation=Perturbation("push", 50)).perturbation == Perturbation("push", 50.0, 0)
    with pytest.raises(InvalidInputError, match="seed"):
        Perturbation("push", 50.0)._replace(seed=-2)


def test_latency_must_be_whole_steps(h12, throw):
    with pytest.raises(InvalidInputError, match="whole number"):
        run_episode(h12, Recorder(h12), throw, EpisodeConfig(duration=0.01, perturbation=Perturbation("obstacle_latency", 0.003)))


def test_perturbation_is_part_of_the_store_key(h12, throw, tmp_path):
    from wbc_avoid.evaluation import make_controller, run_grid

    keys = {
        p: RunKey.of("hold", {}, "set", EpisodeConfig(perturbation=p)).episode
        for p in (None, Perturbation("push", 50), Perturbation("push", 50, 1), Perturbation("push", 20))
    }
    assert len(set(keys.values())) == 4
    assert json.loads(keys[Perturbation("push", 50)])["perturbation"] == ["push", 50.0, 0]
    assert RunKey.of("hold", {}, "s", EpisodeConfig(perturbation=Perturbation("push", 50))).episode == keys[Perturbation("push", 50.0)]
    for p in (None, Perturbation("push", 50)):
        episode = EpisodeConfig(duration=0.02, perturbation=p)
        run_grid(tmp_path, make_controller, "hold", ["cps"], [R], [throw], episode=episode, progress=False)
    with ResultsStore(tmp_path / STORE_NAME) as store:
        stored = [json.loads(r["episode"])["perturbation"] for r in store.rows()]
    assert sorted(map(json.dumps, stored)) == sorted([json.dumps(None), json.dumps(["push", 50.0, 0])])


# ---------------------------------------------------------------- seeding
def test_same_seed_and_trajectory_same_draw(h12):
    for kind, amount in (("cps_noise", 0.05), ("cps_coupling", 0.1), ("dead_sites", 0.3), ("tof_noise", 1.0)):
        p = Perturbation(kind, amount, 3)
        a, b = draw_skin_faults(p, h12, 5), draw_skin_faults(p, h12, 5)
        other_seed, other_index = draw_skin_faults(Perturbation(kind, amount, 4), h12, 5), draw_skin_faults(p, h12, 6)
        for name in ("cps_offset", "cps_alive", "tof_error", "tof_alive"):
            assert np.array_equal(getattr(a, name), getattr(b, name))
        assert not a.is_identity()
        differs = [
            any(not np.array_equal(getattr(a, n), getattr(o, n)) for n in ("cps_offset", "cps_alive", "tof_error", "tof_alive"))
            for o in (other_seed, other_index)
        ]
        assert all(differs), kind
    assert episode_rng(Perturbation("push", 1.0, 2), -1).random() == episode_rng(Perturbation("push", 9.0, 2), -1).random()


def test_skin_draws_do_what_they_say(h12):
    n_cps, n_tof = len(h12.cps_sites), len(h12.tof_sites)
    dead = draw_skin_faults(Perturbation("dead_sites", 0.3), h12, 0)
    assert (n_cps - dead.cps_alive.sum(), n_tof - dead.tof_alive.sum()) == (round(0.3 * n_cps), round(0.3 * n_tof))
    assert not dead.cps_offset.any() and not dead.tof_error.any()
    offsets = np.concatenate([draw_skin_faults(Perturbation("cps_noise", 0.05, 0), h12, i).cps_offset for i in range(40)])
    assert abs(offsets.std() - 0.05) < 0.004 and abs(offsets.mean()) < 0.004
    errors = np.concatenate([draw_skin_faults(Perturbation("tof_noise", 1.0, 0), h12, i).tof_error for i in range(40)])
    assert abs(errors.std() - 1.0) < 0.08
    coupled = draw_skin_faults(Perturbation("cps_coupling", 0.1), h12, 0).cps_offset
    assert np.all(coupled > 0) and coupled.max() < 1.0  # every site couples to its neighbours, none reads in range alone
    np.testing.assert_allclose(tof_sigma([0.1, 0.2, 1.0]), [0.015, 0.01, 0.05], rtol=1e-15)


# ---------------------------------------------------------------- unperturbed
def test_no_perturbation_changes_nothing(h12, throw):
    effects = episode_effects(None, h12, throw.index)
    assert effects.model is h12.mj_model and effects.skin_faults is effects.channel is effects.push is None
    rec, record = observed(h12, throw, None)
    assert rec.faults is None  # told: no skin faults this episode
    # the controller sees the simulator's truth: the obstacle in flight from its launch state
    assert np.array_equal(rec.seen[0].obstacle_position, throw.position)
    assert np.array_equal(rec.seen[0].obstacle_velocity, throw.velocity)
    with pytest.raises(InvalidInputError, match="acts on the skin model"):
        run_episode(h12, NoSkin(h12), throw, EpisodeConfig(duration=0.01, perturbation=Perturbation("dead_sites", 0.1)))
    run_episode(h12, NoSkin(h12), throw, EpisodeConfig(duration=0.01, perturbation=Perturbation("push", 50.0)))


def test_nominal_avoidance_terms_take_no_fault_parameters(h12):
    for sensors in ("cps", "tof", "cps+tof"):
        nominal = avoidance_terms(h12, AvoidanceConfig(sensors=sensors, sensing_range=R))
        assert all(not set(t.residual._param_slices) & {"cps_offset", "cps_alive", "tof_error", "tof_alive"} for t in nominal)


# ---------------------------------------------------------------- obstacle state
@pytest.mark.parametrize("latency, steps", [(0.01, 5), (0.02, 10), (0.04, 20)])
def test_latency_delays_the_obstacle_state_by_whole_steps(h12, throw, latency, steps):
    truth, _ = observed(h12, throw, None)
    late, _ = observed(h12, throw, Perturbation("obstacle_latency", latency))
    seen_truth, seen_late = truth.seen[1:], late.seen[1:]  # act at steps 0, 1, ...
    for n, (t, o) in enumerate(zip(seen_truth, seen_late, strict=True)):
        source = seen_truth[max(0, n - steps)]
        assert o.time == t.time and np.array_equal(o.q, t.q) and np.array_equal(o.v, t.v)
        assert np.array_equal(o.obstacle_position, source.obstacle_position)
        assert np.array_equal(o.obstacle_velocity, source.obstacle_velocity)
    assert not np.array_equal(seen_late[steps + 1].obstacle_position, seen_truth[steps + 1].obstacle_position)


@pytest.mark.parametrize("kind, std", [("obstacle_position_noise", 0.05), ("obstacle_velocity_noise", 0.5)])
def test_obstacle_noise_has_the_given_std(h12, throw, kind, std):
    truth, _ = observed(h12, throw, None, duration=0.6)
    noisy, _ = observed(h12, throw, Perturbation(kind, std), duration=0.6)
    field, other = ("obstacle_position", "obstacle_velocity")
    if kind == "obstacle_velocity_noise":
        field, other = other, field
    noise = np.array([getattr(o, field) - getattr(t, field) for t, o in zip(truth.seen, noisy.seen, strict=True)])
    assert noise.shape == (301, 3)  # reset and 300 steps: the std within 4 standard errors
    assert abs(noise.std() - std) < 0.1 * std and np.all(np.abs(noise.mean(axis=0)) < 0.2 * std)
    assert all(np.array_equal(getattr(o, other), getattr(t, other)) for t, o in zip(truth.seen, noisy.seen, strict=True))
    again, _ = observed(h12, throw, Perturbation(kind, std), duration=0.6)
    assert all(np.array_equal(getattr(a, field), getattr(o, field)) for a, o in zip(again.seen, noisy.seen, strict=True))


# ---------------------------------------------------------------- simulator model
def test_model_mismatch_changes_a_copy_of_the_mujoco_model(h12):
    mj = h12.mj_model
    mass, friction, bias = mj.body_mass.copy(), mj.geom_friction.copy(), mj.actuator_biasprm.copy()
    robot_bodies = np.arange(h12.mj_root_body, mj.body("obstacle").id)
    heavy = perturbed_model(h12, Perturbation("mass_scale", 1.1))
    np.testing.assert_allclose(heavy.body_mass[robot_bodies], 1.1 * mass[robot_bodies], rtol=1e-15)
    np.testing.assert_allclose(heavy.body_inertia[robot_bodies], 1.1 * mj.body_inertia[robot_bodies], rtol=1e-15)
    assert heavy.body_mass[mj.body("obstacle").id] == mass[mj.body("obstacle").id] and heavy.body_mass[0] == mass[0]
    damped = perturbed_model(h12, Perturbation("joint_damping_scale", 2.0))
    np.testing.assert_array_equal(damped.actuator_biasprm[:, 2], 2.0 * bias[:, 2])
    np.testing.assert_array_equal(damped.actuator_biasprm[:, 1], bias[:, 1])
    assert np.array_equal(mj.body_mass, mass) and np.array_equal(mj.geom_friction, friction) and np.array_equal(mj.actuator_biasprm, bias)
    # the sole-floor contacts use the scaled friction
    for factor in (0.5, 1.5):
        slippery = perturbed_model(h12, Perturbation("foot_friction_scale", factor))
        d = mujoco.MjData(slippery)
        mujoco.mj_resetDataKeyframe(slippery, d, mujoco.mj_name2id(slippery, mujoco.mjtObj.mjOBJ_KEY, "home"))
        mujoco.mj_forward(slippery, d)
        soles = {slippery.geom(f"{s}_foot_sole").id for s in ("left", "right")}
        contacts = [c for c in d.contact[: d.ncon] if {int(c.geom1), int(c.geom2)} & soles]
        assert contacts and all(c.friction[0] == pytest.approx(factor) for c in contacts)


def test_episode_runs_on_the_perturbed_model(h12, throw):
    plain, _ = observed(h12, throw, None, duration=0.1)
    heavy, _ = observed(h12, throw, Perturbation("mass_scale", 1.1), duration=0.1)
    assert not np.array_equal(plain.seen[-1].q, heavy.seen[-1].q)


def test_push_applies_the_force_to_the_pelvis_for_its_duration(h12, throw, monkeypatch):
    p = Perturbation("push", 50.0, 2)
    applied = []
    step = mujoco.mj_step

    def recording_step(m, d):
        applied.append(d.xfrc_applied.copy())
        step(m, d)

    monkeypatch.setattr(mujoco, "mj_step", recording_step)
    run_episode(h12, Recorder(h12), throw, EpisodeConfig(duration=1.2, stop_on_failure=False, perturbation=p))
    forces = np.array(applied)
    pelvis = h12.mj_root_body
    on = np.flatnonzero(np.linalg.norm(forces[:, pelvis, :3], axis=1) > 0)
    assert on.size == round(PUSH_DURATION / 0.002) == 50 and np.all(np.diff(on) == 1) and on[0] < 500
    np.testing.assert_allclose(np.linalg.norm(forces[on, pelvis, :3], axis=1), 50.0)
    assert np.all(forces[on, pelvis, 2] == 0.0) and np.all(forces[:, pelvis, 3:] == 0.0)
    assert np.count_nonzero(np.delete(forces, pelvis, axis=1)) == 0
    push = episode_effects(p, h12, throw.index).push
    assert on[0] == push.start and np.array_equal(forces[on[0], pelvis, :3], push.force)
    starts = {episode_effects(Perturbation("push", 50.0, s), h12, throw.index).push.start for s in range(20)}
    assert len(starts) > 10 and max(starts) < 500


# ---------------------------------------------------------------- skin model in the cost
def _cps_case(h12):
    """Home posture, an obstacle 0.08 m (surface) off a torso-height site: several CPS sites in range."""
    x = np.r_[h12.q_home, np.zeros(h12.nv)]
    pd = kinematics_at(h12, h12.q_home)
    pos = np.array([pd.oMf[int(f)].translation for f in h12.cps_frame_ids])
    site = int(np.argmax(pos[:, 0] + (np.abs(pos[:, 2] - 1.1) < 0.2)))
    p_obs = pos[site] + np.array([0.15 + 0.08, 0.0, 0.0])
    d = np.linalg.norm(pos - p_obs, axis=1) - 0.15
    return x, pd, p_obs, d


def _eval(terms, x, pd):
    out = {}
    for t in terms:
        rd = t.residual.create_data()
        t.residual.calc(rd, x, None, pd)
        t.residual.calc_diff(rd, x, None, pd)
        out[t.name] = (rd.r.copy(), rd.Rx.copy())
    return out


def test_cps_faults_in_the_cost(h12):
    x, pd, p_obs, d = _cps_case(h12)
    inside = np.flatnonzero(d <= R)
    assert inside.size >= 3
    nominal = avoidance_terms(h12, AvoidanceConfig(sensing_range=R))
    faulty = avoidance_terms(h12, AvoidanceConfig(sensing_range=R, faults=True))
    set_obstacle(nominal, p_obs)
    set_obstacle(faulty, p_obs)
    ref = _eval(nominal, x, pd)
    same = _eval(faulty, x, pd)  # no fault set: the nominal values and Jacobians
    for name in ref:
        # equal to the last bit but for the order of a sum: on an AMD EPYC host (2026-12-22) one
        # entry of the cps_com_offset Jacobian differed by 5.6e-17 (of 0.38), bit for bit before
        np.testing.assert_allclose(same[name][0], ref[name][0], rtol=0.0, atol=1e-15, err_msg=name)
        np.testing.assert_allclose(same[name][1], ref[name][1], rtol=0.0, atol=1e-15, err_msg=name)
    n_cps, n_tof = len(h12.cps_sites), len(h12.tof_sites)
    alive = np.ones(n_cps)
    alive[inside[:2]] = 0.0
    set_skin_faults(faulty, replace(SkinFaults.identity(n_cps, n_tof), cps_alive=alive))
    dead = _eval(faulty, x, pd)
    entries = dead["cps_proximity"][0]
    assert np.all(entries[inside[:2]] == 0.0) and np.all(dead["cps_proximity"][1][inside[:2]] == 0.0)
    np.testing.assert_array_equal(np.delete(entries, inside[:2]), np.delete(ref["cps_proximity"][0], inside[:2]))
    assert not np.array_equal(dead["cps_com_offset"][0], ref["cps_com_offset"][0])
    offset = np.linspace(-0.2, 0.2, n_cps)
    set_skin_faults(faulty, replace(SkinFaults.identity(n_cps, n_tof), cps_offset=offset))
    shifted = _eval(faulty, x, pd)["cps_proximity"][0]
    read = d / (1.0 + offset * d / R)  # z' = 1/d + o / r, read through the nominal model
    np.testing.assert_allclose(shifted, np.where(read <= R, 1.0 - read / R, 0.0), atol=1e-12)
    set_skin_faults(faulty, SkinFaults.identity(n_cps, n_tof))
    assert np.array_equal(_eval(faulty, x, pd)["cps_proximity"][0], ref["cps_proximity"][0])


def test_tof_faults_in_the_cost(h12):
    x, pd, _, _ = _cps_case(h12)
    fids = h12.tof_frame_ids
    M = pd.oMf[int(fids[len(fids) // 2])]
    p_obs = M.translation + (0.15 + 0.12) * M.rotation[:, 2]  # 12 cm along a sensor's axis
    nominal = avoidance_terms(h12, AvoidanceConfig(sensors="tof", sensing_range=R))
    faulty = avoidance_terms(h12, AvoidanceConfig(sensors="tof", sensing_range=R, faults=True))
    set_obstacle(nominal, p_obs)
    set_obstacle(faulty, p_obs)
    ref = _eval(nominal, x, pd)["tof_proximity"][0]
    assert np.array_equal(_eval(faulty, x, pd)["tof_proximity"][0], ref)
    hit = np.flatnonzero(ref > 0)
    assert hit.size >= 1
    n_cps, n_tof = len(h12.cps_sites), len(h12.tof_sites)
    error = np.full(n_tof, 0.5)
    set_skin_faults(faulty, replace(SkinFaults.identity(n_cps, n_tof), tof_error=error))
    moved = _eval(faulty, x, pd)["tof_proximity"][0]
    ranges = R * (1.0 - ref[hit])
    np.testing.assert_allclose(moved[hit], 1.0 - (ranges + 0.5 * tof_sigma(ranges)) / R, atol=1e-12)
    assert np.all(moved[ref == 0] == 0.0)  # no hit stays no hit
    alive = np.ones(n_tof)
    alive[hit] = 0.0
    set_skin_faults(faulty, replace(SkinFaults.identity(n_cps, n_tof), tof_alive=alive))
    assert np.all(_eval(faulty, x, pd)["tof_proximity"][0] == 0.0)


def test_skin_faults_reach_the_controller(h12, throw):
    p = Perturbation("dead_sites", 0.1, 1)
    rec, _ = observed(h12, throw, p, duration=0.01)
    expected = draw_skin_faults(p, h12, throw.index)
    assert np.array_equal(rec.faults.cps_alive, expected.cps_alive) and np.array_equal(rec.faults.tof_alive, expected.tof_alive)


def test_avoid_mpc_takes_skin_faults(h12):
    from wbc_avoid.mpc import AvoidMPC

    faults = draw_skin_faults(Perturbation("dead_sites", 0.3), h12, 0)
    plain = AvoidMPC(h12, n_knots=4, horizon=0.2, dt=0.015)
    plain.set_skin_faults(None)
    plain.set_skin_faults(SkinFaults.identity(len(h12.cps_sites), len(h12.tof_sites)))
    with pytest.raises(InvalidInputError, match="skin_faults=True"):
        plain.set_skin_faults(faults)
    with pytest.raises(InvalidInputError, match="skin_faults must be True or False"):
        AvoidMPC(h12, n_knots=4, horizon=0.2, skin_faults=1)
    mpc = AvoidMPC(h12, n_knots=4, horizon=0.2, dt=0.015, skin_faults=True)
    mpc.set_skin_faults(faults)
    for terms in mpc.avoidance:
        for t in terms:
            np.testing.assert_array_equal(t.residual.get_param("cps_alive"), faults.cps_alive)
    mpc.set_skin_faults(None)
    assert all(np.all(t.residual.get_param("cps_alive") == 1.0) for terms in mpc.avoidance for t in terms)
    with pytest.raises(InvalidInputError, match="SkinFaults for"):
        mpc.set_skin_faults(SkinFaults.identity(3, 2))


# ---------------------------------------------------------------- the script
def test_robustness_script(tmp_path, capsys):
    robustness = load_benchmark("robustness")
    out = tmp_path / "rob"
    argv = ["--controller", "hold", "--limit", "1", "--duration", "0.05", "--only", "push=50", "--only", "obstacle_latency=0.02"]
    argv += ["--workers", "1", "--out", str(out), "--no-progress"]
    assert robustness.main(argv) == 0
    text = (out / "robustness.md").read_text()
    assert "| none | cps, 0.25 m | 1 |" in text and "| push=50 |" in text and "| obstacle_latency=0.02 |" in text
    assert (out / "robustness.png").stat().st_size > 0
    with ResultsStore(out / STORE_NAME) as store:
        assert len(store.rows()) == 3
    assert robustness.main(argv) == 0  # resumes: nothing new
    with ResultsStore(out / STORE_NAME) as store:
        assert len(store.rows()) == 3
    with pytest.raises(SystemExit):
        robustness.main(["--controller", "hold", "--only", "dead_sites", "--out", str(out)])
    with pytest.raises(SystemExit):
        robustness.main(["--only", "gravity=1", "--out", str(out)])
    specs = robustness.rows_of(robustness.parse_args(["--only", "tof_noise", "--only", "dead_sites=0.1"]))
    assert [(s["name"], s["cell"], s["options"].get("skin_faults")) for s in specs] == [
        ("none", ("cps", 0.25), None),
        ("none (tof)", ("tof", 0.25), None),
        ("tof_noise=1", ("tof", 0.25), True),
        ("dead_sites=0.1", ("cps", 0.25), True),
    ]
    assert len(robustness.rows_of(robustness.parse_args([]))) == 21


def test_faulty_sites_read_from_beyond_the_range(h12):
    """A CPS site beyond r whose offset brings its reading in range, and a ToF sensor beyond r whose
    negative error does, are read, with the Jacobian of the faulty reading (the features are
    evaluated out to fault_model_range(r), not r)."""
    from wbc_avoid.costs.avoidance import fault_model_range

    x, pd, _, _ = _cps_case(h12)
    n_cps, n_tof = len(h12.cps_sites), len(h12.tof_sites)
    pos = np.array([pd.oMf[int(f)].translation for f in h12.cps_frame_ids])
    site = int(np.argmax(pos[:, 0]))
    p_obs = pos[site] + np.array([0.15 + 1.2 * R, 0.0, 0.0])  # the site 1.2 r from the surface
    d = np.linalg.norm(pos - p_obs, axis=1) - 0.15
    assert d.min() == pytest.approx(1.2 * R) and fault_model_range(R) > 1.2 * R
    far = 1.5 * R  # a nominal model that reads the site: its entry's Jacobian is -(1/far) dd/dx
    wide = avoidance_terms(h12, AvoidanceConfig(sensing_range=far))
    faulty = avoidance_terms(h12, AvoidanceConfig(sensing_range=R, faults=True))
    set_obstacle(wide, p_obs)
    set_obstacle(faulty, p_obs)
    offset = np.zeros(n_cps)
    offset[site] = 0.3  # reads d / (1 + 0.3 d / r) = 0.923 r
    set_skin_faults(faulty, replace(SkinFaults.identity(n_cps, n_tof), cps_offset=offset))
    r_wide, j_wide = _eval(wide, x, pd)["cps_proximity"]
    r_f, j_f = _eval(faulty, x, pd)["cps_proximity"]
    den = 1.0 + 0.3 * d[site] / R
    assert r_f[site] == pytest.approx(1.0 - d[site] / den / R, abs=1e-12) and r_f[site] > 0
    assert np.abs(j_wide[site]).max() > 0
    np.testing.assert_allclose(j_f[site], j_wide[site] * far / R / den**2, rtol=1e-9, atol=1e-12)
    assert np.all(np.delete(r_f, site) == 0.0)

    true_range = 1.08 * R
    tof = avoidance_terms(h12, AvoidanceConfig(sensors="tof", sensing_range=R, faults=True))
    for f in h12.tof_frame_ids:  # the obstacle 1.08 r along a sensor's axis, no sensor in range
        M = pd.oMf[int(f)]
        p_obs = M.translation + (0.15 + true_range) * M.rotation[:, 2]
        set_obstacle(tof, p_obs)
        if np.all(_eval(tof, x, pd)["tof_proximity"][0] == 0.0):
            break
    else:
        pytest.fail("no ToF sensor without another in range")
    error = np.full(n_tof, -2.0)  # reads 0.9 of its range
    set_skin_faults(tof, replace(SkinFaults.identity(n_cps, n_tof), tof_error=error))
    entries, jac = _eval(tof, x, pd)["tof_proximity"]
    hit = np.flatnonzero(entries > 0)
    assert hit.size >= 1 and np.abs(jac[hit]).max() > 0
    seen = R * (1.0 - entries[hit]) / 0.9  # the true ranges (zone depths, off-axis rays: a little longer)
    assert np.all((seen > R) & (seen <= 1.02 * true_range))


class FaultLog(Recorder):
    """A Recorder that keeps the skin faults it acts under, tick by tick; with ``every`` it has a
    replan schedule (a plan every ``every`` ticks of 0.002 s)."""

    def __init__(self, robot, every: int | None = None) -> None:
        super().__init__(robot)
        self.log = []
        if every is not None:
            self.replan_due = lambda time: round(time / 0.002) % every == 0

    def reset(self, observation) -> None:
        super().reset(observation)
        self.at_reset = self.faults

    def act(self, observation):
        self.log.append(self.faults)
        return super().act(observation)


def _fault_log(h12, throw, p, every=None, duration=0.1):
    rec = FaultLog(h12, every)
    run_episode(h12, rec, throw, EpisodeConfig(duration=duration, stop_on_failure=False, perturbation=p))
    return rec


@pytest.mark.parametrize("kind, amount, name", [("cps_noise", 0.05, "cps_offset"), ("tof_noise", 1.0, "tof_error")])
def test_skin_noise_is_redrawn_for_every_plan(h12, throw, kind, amount, name):
    p = Perturbation(kind, amount, 4)
    rec = _fault_log(h12, throw, p)  # no schedule: a new draw at every tick
    first = draw_skin_faults(p, h12, throw.index)
    assert np.array_equal(getattr(rec.at_reset, name), getattr(first, name))
    draws = np.array([getattr(f, name) for f in [rec.at_reset, *rec.log]])
    assert len({d.tobytes() for d in draws}) == len(draws) == 51
    assert abs(draws.std() - amount) < 0.05 * amount and abs(draws.mean()) < 0.05 * amount
    again = _fault_log(h12, throw, p)
    assert all(np.array_equal(getattr(a, name), getattr(b, name)) for a, b in zip(again.log, rec.log, strict=True))
    planned = _fault_log(h12, throw, p, every=10)  # a plan every 10 ticks: a draw for each
    changed = [n for n in range(1, 50) if planned.log[n] is not planned.log[n - 1]]
    assert changed == [10, 20, 30, 40] and planned.log[0] is not planned.at_reset


def test_fixed_skin_faults_are_not_redrawn(h12, throw):
    for p in (Perturbation("dead_sites", 0.3, 2), Perturbation("cps_coupling", 0.1, 2)):
        rec = _fault_log(h12, throw, p, duration=0.02)
        assert all(f is rec.at_reset for f in rec.log) and not rec.at_reset.is_identity()


def test_avoid_mpc_with_fault_parameters_and_no_fault_plans_as_without(h12, throw):
    """The skin rows' controller (skin_faults=True) plans as the baseline's until a fault is set
    (targets equal through a hit: bit for bit until the obstacle is in reach, then to 1e-10 rad,
    the last bit of a Jacobian entry summed in another order, see test_cps_faults_in_the_cost),
    and a fault reaches its plans."""
    from wbc_avoid.mpc import AvoidMPC

    kw = dict(n_knots=6, horizon=0.09, dt=0.015)
    config = EpisodeConfig(duration=0.6, stop_on_failure=False)
    plain = run_episode(h12, AvoidMPC(h12, **kw), throw, config)
    ready = run_episode(h12, AvoidMPC(h12, skin_faults=True, **kw), throw, config)
    assert plain.min_clearance < 0.0  # the obstacle came into range (and hit)
    np.testing.assert_array_equal(plain.targets[:100], ready.targets[:100])
    np.testing.assert_allclose(ready.targets, plain.targets, rtol=0.0, atol=1e-8)
    faulty = run_episode(h12, AvoidMPC(h12, skin_faults=True, **kw), throw, replace(config, perturbation=Perturbation("cps_noise", 0.05)))
    assert not np.array_equal(plain.targets, faulty.targets)
    np.testing.assert_array_equal(plain.targets[:100], faulty.targets[:100])  # the same until the obstacle is in reach


class PlanLog(FaultLog):
    """A Planner (plan / apply / control, a plan every 10 ticks) that keeps the faults each plan was made under."""

    def __init__(self, robot) -> None:
        super().__init__(robot, every=10)
        self.plans = []

    def plan(self, observation):
        self.plans.append(self.faults)
        return len(self.plans)

    def apply(self, plan) -> None:
        pass

    def control(self, observation):
        return self.targets


def test_skin_noise_is_redrawn_for_every_real_time_plan(h12, throw):
    p = Perturbation("cps_noise", 0.01, 3)
    rec = PlanLog(h12)
    config = EpisodeConfig(duration=0.1, stop_on_failure=False, realtime=True, latency=0.004, perturbation=p)
    record = run_episode(h12, rec, throw, config)
    assert len(rec.plans) == 5 and record.plan_delays == [2] * 5
    assert len({id(f) for f in [rec.at_reset, *rec.plans]}) == 6  # a new draw for each plan
    noise = episode_effects(p, h12, throw.index).skin_noise
    for f in rec.plans:
        np.testing.assert_array_equal(f.cps_offset, noise().cps_offset)
