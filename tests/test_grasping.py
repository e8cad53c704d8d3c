"""Grasping a box and a pestle (paper section 6.3): registration, checks, physics, grades.

Numbers pinned here (seeded, deterministic; measured when the test was written):
- 100 uniform random postures ``omega ~ U[-1, 1]^15`` (seed 0): box grades -1/0/+1 =
  98/2/0 %, pestle 97/2/1 %.
- 100 postures from the recommended initial exploration ``N(INITIAL_MEAN, 0.3^2 I)``
  (seed 1): box 68/25/7 %, mean expert rating by grade -801 / -33 / 751 (std 170 / 204
  / 81); pestle 42/22/36 %, means -814 / 118 / 717 (std 171 / 95 / 89). Failures: box
  35 never lifted, 33 dropped by the shake; pestle 29 and 13.
- the known-good fixtures (REPS on the expert rating): box grade +1, rating 886.5;
  pestle grade +1, rating 857.7.
- the step-based view held at one action reproduces the episodic grasp bit for bit.
"""

from __future__ import annotations

import math

import _env_checks as ec
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import arl_envs
from arl_envs import grasping as gr
from arl_envs.grasping import (
    GraspBoxEnv,
    GraspBoxStepEnv,
    GraspEnv,
    GraspPestleEnv,
    GraspPestleStepEnv,
    GraspResult,
    GraspSimulator,
    GraspStepEnv,
    expert_rating,
    grade,
    known_good_omega,
    naive_reward,
    omega_to_joint_targets,
    orientation_change,
)
from arl_wrappers.episode import Episode, Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

pytestmark = pytest.mark.filterwarnings("ignore:.*Box observation space m.* is -?infinity.*")

IDS = {
    "arl/GraspBox-v0": (GraspBoxEnv, None),
    "arl/GraspPestle-v0": (GraspPestleEnv, None),
    "arl/GraspBoxStep-v0": (GraspBoxStepEnv, gr.N_CONTROL_STEPS),
    "arl/GraspPestleStep-v0": (GraspPestleStepEnv, gr.N_CONTROL_STEPS),
}


def result(**kw) -> GraspResult:
    """A synthetic grasp result: held, upright, no slip, unless overridden."""
    base = dict(
        object_name="box",
        forces=np.ones(5),
        lift_height=0.08,
        final_height=0.08,
        held_fraction=1.0,
        tilt=0.0,
        slip=0.0,
        touching=5,
    )
    base.update(kw)
    return GraspResult(**base)


def rot(axis, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` by ``angle`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# ------------------------------------------------------------------ registration / checks
def test_registered_ids_make_and_step() -> None:
    for env_id, (cls, max_steps) in IDS.items():
        assert env_id in arl_envs.ENV_IDS
        env = gym.make(env_id)
        assert isinstance(env.unwrapped, cls)
        assert env.spec.max_episode_steps == max_steps
        env.reset(seed=0)
        obj = env.unwrapped.object_name
        omega = known_good_omega(obj)
        if max_steps is None:
            _, r, terminated, truncated, info = env.step(omega)
        else:
            for k in range(max_steps):
                _, r, terminated, truncated, info = env.step(omega.astype(np.float32))
                assert terminated == (k == max_steps - 1)
                assert truncated == (k == max_steps - 1)  # TimeLimit marks the last step too
        assert terminated
        assert info["grade"] == 1 and r == info["expert_rating"] > 800
        assert info["outcome"].shape == (5,) and info["outcome"].dtype == np.float64
    arl_envs.register_envs()  # idempotent


def test_module_prefixed_ids_make_without_prior_import() -> None:
    ec.assert_module_prefixed_ids_make(
        ("arl/GraspBox-v0", "arl/GraspPestleStep-v0"), ["GraspBoxEnv", "GraspPestleStepEnv"]
    )


test_check_env = ec.check_env_test(
    {
        "box": GraspBoxEnv,
        "pestle": GraspPestleEnv,
        "box-step": GraspBoxStepEnv,
        "pestle-step": GraspPestleStepEnv,
        "box-noise": lambda: GraspEnv("box", position_noise=0.01, yaw_noise=0.2),
        "pestle-step-noise": lambda: GraspStepEnv("pestle", position_noise=0.01, yaw_noise=0.2),
    }
)


def test_spaces() -> None:
    epi = GraspBoxEnv()
    assert epi.action_space.shape == (15,) and epi.action_space.dtype == np.float64
    np.testing.assert_array_equal(epi.action_space.low, -1.0)
    np.testing.assert_array_equal(epi.action_space.high, 1.0)
    obs, info = epi.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.0])  # blind grasping: no context
    step = GraspPestleStepEnv()
    assert step.action_space.shape == (15,) and step.action_space.dtype == np.float32
    obs, _ = step.reset(seed=0)
    assert obs.shape == (36,) == step.observation_space.shape
    assert obs[-1] == 0.0
    np.testing.assert_allclose(obs[:15], gr._OPEN)  # the hand starts open, at rest
    np.testing.assert_array_equal(obs[15:35], 0.0)  # no velocity, no fingertip force
    assert len(gr.JOINT_NAMES) == 15 and gr.JOINT_NAMES[:3] == (
        "thumb_abduction",
        "thumb_proximal",
        "thumb_middle",
    )


# ------------------------------------------------------------------ model / physics
def test_model_matches_the_paper_objects() -> None:
    box = GraspSimulator("box").model
    assert box.body("object").mass[0] == pytest.approx(0.35)
    np.testing.assert_allclose(box.geom("object").size * 2, [0.075, 0.055, 0.02])
    sim = GraspSimulator("pestle")
    pestle, d = sim.model, sim.data
    r1, r2, length = 0.015, 0.0225, 0.18
    volume = math.pi * length / 3 * (r1 * r1 + r1 * r2 + r2 * r2)  # frustum
    polygon = 24 / (2 * math.pi) * math.sin(2 * math.pi / 24)  # 24-gon / circle area
    mass = pestle.body("object").mass[0]
    assert mass == pytest.approx(750 * volume * polygon, rel=1e-3)  # 0.149 kg
    g = pestle.geom("object").id  # mesh vertices live in the geom frame
    verts = pestle.mesh_vert.reshape(-1, 3) @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
    assert np.ptp(verts[:, 0]) == pytest.approx(0.18, abs=2e-3)  # lying along x
    thin, thick = verts[verts[:, 0] < 0], verts[verts[:, 0] > 0]
    assert np.ptp(thin[:, 1]) / 2 == pytest.approx(r1, abs=1e-6)  # thin end at -x
    assert np.ptp(thick[:, 1]) / 2 == pytest.approx(r2, abs=1e-6)
    # 15 actuated finger joints (+ 5 coupled distal joints), 5 arm servos
    for m in (box, pestle):
        assert m.nu == 20 and m.na == 15 and m.neq == 5
        assert m.opt.timestep == gr.PHYSICS_TIMESTEP


@pytest.mark.parametrize("object_name", ["box", "pestle"])
def test_start_pose_is_at_rest_and_the_same_for_both_objects(object_name) -> None:
    sim = GraspSimulator(object_name)
    m, d = sim.model, sim.data
    palm = m.body("palm").id
    # palm underside PREGRASP_GAP above the object's top, centred over it
    g = m.geom("object").id
    if object_name == "box":
        top = d.geom_xpos[g][2] + m.geom_size[g][2]
    else:  # mesh vertices live in the geom frame
        verts = m.mesh_vert.reshape(-1, 3) @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        top = verts[:, 2].max()
        assert verts[:, 2].min() == pytest.approx(0.0, abs=1e-7)  # resting on the table
    under = d.xpos[palm][2] - gr.PALM_SIZE[2] / 2
    assert under - top == pytest.approx(gr.PREGRASP_GAP, abs=1e-6)
    np.testing.assert_allclose(d.xpos[palm][:2], 0.0, atol=1e-12)
    # fully open posture (every flexion target at its lower limit): nothing is touched,
    # the object stays where it lay
    open_omega = np.tile([0.0, -1.0, -1.0], 5)
    res = sim.run(open_omega)
    np.testing.assert_array_equal(res.forces, 0.0)
    assert abs(res.lift_height) < 1e-3 and abs(res.final_height) < 1e-3
    assert res.tilt < 0.01 and res.touching == 0
    assert grade(res) == -1 and expert_rating(res) == pytest.approx(-1000.0, abs=5)


def test_arm_script_lifts_and_shakes() -> None:
    arm = gr.arm_trajectory()
    assert arm.shape == (gr.N_PHYSICS_STEPS, 5)
    np.testing.assert_array_equal(arm[0], 0.0)
    np.testing.assert_allclose(arm[-1], [0, 0, gr.LIFT_HEIGHT, 0, 0], atol=1e-12)
    close_end = gr.PHASES["close"][1] * gr.N_SUBSTEPS
    np.testing.assert_array_equal(arm[:close_end], 0.0)  # no motion while closing
    shake = slice(gr.PHASES["shake"][0] * gr.N_SUBSTEPS, gr.PHASES["shake"][1] * gr.N_SUBSTEPS)
    peak = np.abs(arm[shake][:, [0, 1, 3, 4]]).max(axis=0)
    amp = np.array(gr.SHAKE_AMPLITUDE)
    assert np.all(peak <= amp + 1e-12) and np.all(peak > 0.8 * amp)
    # the servoed hand follows the script (palm height at the end of the lift)
    sim = GraspSimulator("box")
    z0 = sim.data.xpos[sim.model.body("palm").id][2]
    for _ in range(gr.PHASES["hold"][1]):
        sim.advance(np.zeros(15))
    z1 = sim.data.xpos[sim.model.body("palm").id][2]
    assert z1 - z0 == pytest.approx(gr.LIFT_HEIGHT, abs=2e-3)


def test_fingertip_forces_balance_the_held_object() -> None:
    """At the end of the good box grasp the hand's contact forces carry the box's weight.

    Independent of the module: all contacts of the object, force on the object from
    ``mj_contactForce``; and the module's fingertip vectors equal the fingertip subset.
    """
    sim = GraspSimulator("box")
    res = sim.run(known_good_omega("box"))
    m, d = sim.model, sim.data
    obj = m.body("object").id
    tips = [m.body(f"{f}_tip").id for f in gr.FINGER_NAMES]
    total = np.zeros(3)
    per_tip = np.zeros((5, 3))
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if obj not in (b1, b2):
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        on_geom2 = c.frame.reshape(3, 3).T @ f6[:3]
        on_obj = on_geom2 if b2 == obj else -on_geom2
        total += on_obj
        other = b1 if b2 == obj else b2
        if other in tips:
            per_tip[tips.index(other)] -= on_obj
    weight = 0.35 * 9.81
    np.testing.assert_allclose(total, [0, 0, weight], atol=0.15 * weight)
    np.testing.assert_allclose(sim.tip_force_vectors(), per_tip, atol=1e-9)
    # the outcome is the window average of these magnitudes: close to the last step's
    np.testing.assert_allclose(res.forces, np.linalg.norm(per_tip, axis=1), rtol=0.1, atol=0.2)
    assert res.forces.sum() > weight  # squeezing: more than the weight in grip force


def test_omega_mapping_and_clipping() -> None:
    lo, hi = gr._LOWER, gr._UPPER
    np.testing.assert_allclose(omega_to_joint_targets(-np.ones(15)), lo)
    np.testing.assert_allclose(omega_to_joint_targets(np.ones(15)), hi)
    np.testing.assert_allclose(omega_to_joint_targets(np.zeros(15)), (lo + hi) / 2)
    np.testing.assert_allclose(omega_to_joint_targets(3 * np.ones((2, 15))), [hi, hi])
    assert gr._LOWER[0] == -0.5 and gr._LOWER[3] == -0.35  # thumb abducts further
    env = GraspBoxEnv()
    env.reset(seed=0)
    w = known_good_omega("box")
    big = np.where(w > 0.5, 5.0, w)  # beyond the bound: clipped to 1
    a = env.step(np.clip(big, -1, 1))[4]
    b = env.step(big)[4]
    np.testing.assert_array_equal(a["outcome"], b["outcome"])


# ------------------------------------------------------------------ views agree / seeding
@pytest.mark.parametrize("object_name", ["box", "pestle"])
def test_step_view_held_constant_equals_episodic(object_name) -> None:
    omega = np.random.default_rng(7).normal(gr.INITIAL_MEAN, 0.3).astype(np.float32)
    epi = GraspEnv(object_name)
    epi.reset(seed=0)
    _, r_e, _, _, info_e = epi.step(omega.astype(np.float64))
    step = GraspStepEnv(object_name)
    obs, _ = step.reset(seed=0)
    for k in range(gr.N_CONTROL_STEPS):
        obs, r, terminated, truncated, info = step.step(omega)
        if k < gr.N_CONTROL_STEPS - 1:
            assert r == 0.0 and not terminated and info == {}
    assert terminated and not truncated and obs[-1] == 1.0
    np.testing.assert_array_equal(info["outcome"], info_e["outcome"])
    assert r == r_e and info["grasp"] == info_e["grasp"]
    assert (
        set(info)
        == set(info_e)
        == {
            "outcome",
            "grade",
            "expert_rating",
            "true_reward",
            "naive_reward",
            "grasp",
        }
    )
    with pytest.raises(ResetNeeded):
        step.step(omega)


def test_seeded_determinism() -> None:
    omegas = np.random.default_rng(3).normal(gr.INITIAL_MEAN, 0.3, (3, 15))

    def run(seed: int) -> list:
        env = GraspEnv("pestle", position_noise=0.01, yaw_noise=0.2)
        env.reset(seed=seed)
        return [env.step(w)[4] for w in omegas]

    a, b, c = run(5), run(5), run(6)
    for i1, i2 in zip(a, b, strict=True):
        np.testing.assert_array_equal(i1["outcome"], i2["outcome"])
        assert i1["grasp"] == i2["grasp"] and i1["expert_rating"] == i2["expert_rating"]
    assert any(
        not np.array_equal(i1["outcome"], i3["outcome"]) for i1, i3 in zip(a, c, strict=True)
    )
    # without noise every grasp of one posture is the same, whatever the seed
    env = GraspBoxEnv()
    env.reset(seed=1)
    o1 = env.step(omegas[0])[4]["outcome"]
    env.reset(seed=2)
    o2 = env.step(omegas[0])[4]["outcome"]
    np.testing.assert_array_equal(o1, o2)
    # step view with noise: the reset draws the offset
    actions = np.random.default_rng(4).uniform(-1, 1, (gr.N_CONTROL_STEPS, 15))
    ec.assert_step_env_deterministic(
        lambda: GraspStepEnv("box", position_noise=0.01), actions, seed=9
    )


# ------------------------------------------------------------------ grades and ratings
def test_grade_scheme_of_fig3() -> None:
    tol = gr.ORIENTATION_TOLERANCE
    assert grade(result()) == 1
    assert grade(result(lift_height=0.01, final_height=0.0)) == -1  # not lifted
    assert grade(result(final_height=0.0, held_fraction=0.3)) == -1  # dropped when shaken
    assert grade(result(tilt=tol + 0.01)) == 0  # held, orientation changed
    assert grade(result(tilt=tol - 0.01)) == 1
    assert grade({"grasp": result(tilt=1.0)}) == 0  # a step info
    assert grade(Episode(outcome=np.ones(5), info={"grasp": result()})) == 1
    ep = Episode(outcome=np.ones(5), trajectory=Trajectory(infos=[{}, {"grasp": result()}]))
    assert grade(ep) == 1  # what OutcomeWrapper records
    with pytest.raises(ConfigurationError, match="^result: expected a GraspResult"):
        grade(np.ones(5))


def test_expert_rating_formula_bands_and_hidden_quantities() -> None:
    tol = gr.ORIENTATION_TOLERANCE
    assert expert_rating(result()) == 1000.0
    assert expert_rating(result(tilt=tol / 2, slip=0.005)) == pytest.approx(1000 - 150 - 100)
    assert expert_rating(result(tilt=math.pi / 2)) == pytest.approx(-200.0)
    assert expert_rating(result(tilt=math.pi / 2, slip=1.0)) == pytest.approx(-300.0)
    a = (0.5 - tol) / (math.pi / 2 - tol)
    assert expert_rating(result(tilt=0.5)) == pytest.approx(300 - 500 * a)
    never = result(lift_height=0.0, final_height=0.0, held_fraction=0.0, touching=0)
    assert expert_rating(never) == -1000.0
    dropped = result(lift_height=0.08, final_height=-0.001, held_fraction=0.5, touching=5)
    assert expert_rating(dropped) == pytest.approx(-1000 + 150 + 250 + 100)
    # the same forces (outcome) rated differently: the rating sees what the outcome hides
    same_forces = [result(tilt=t, slip=s) for t, s in ((0.0, 0.0), (0.2, 0.008), (0.8, 0.0))]
    ratings = [expert_rating(r) for r in same_forces]
    assert ratings[0] > ratings[1] > 500 > ratings[2]
    # bands are disjoint: any +1 > any 0 > any -1
    rng = np.random.default_rng(0)
    by_grade: dict[int, list[float]] = {-1: [], 0: [], 1: []}
    for _ in range(300):
        r = result(
            lift_height=rng.uniform(0, 0.1),
            final_height=rng.uniform(0, 0.1),
            held_fraction=rng.uniform(),
            tilt=rng.uniform(0, math.pi),
            slip=rng.uniform(0, 0.03),
            touching=int(rng.integers(6)),
        )
        by_grade[grade(r)].append(expert_rating(r))
    assert min(by_grade[1]) >= 500 > 300 >= max(by_grade[0])
    assert min(by_grade[0]) >= -300 > -400 >= max(by_grade[-1]) and min(by_grade[-1]) >= -1000


def test_naive_reward() -> None:
    target = gr.NAIVE_TARGET_FORCE
    assert naive_reward(np.full(5, target / 5)) == pytest.approx(1000.0)
    assert naive_reward(np.zeros(5)) == -1000.0
    assert naive_reward(np.full(5, 2 * target / 5)) == pytest.approx(-1000.0)
    assert naive_reward([10.0, 0, 0, 0, 0], target_total=20.0) == pytest.approx(0.0)
    np.testing.assert_allclose(naive_reward(np.array([[8.0] * 5, [0.0] * 5])), [1000, -1000])
    assert naive_reward(Episode(outcome=np.full(5, 8.0))) == pytest.approx(1000.0)
    with pytest.raises(ShapeError, match=r"^outcome: expected shape \(N, 5\)"):
        naive_reward(np.ones(4))
    with pytest.raises(ValueRangeError, match="^target_total"):
        naive_reward(np.ones(5), target_total=0.0)


def test_orientation_change() -> None:
    r0 = rot([0, 0, 1], 0.3)
    assert orientation_change("box", r0, r0) == pytest.approx(0.0, abs=1e-7)
    assert orientation_change("box", r0, rot([1, 2, 3], 0.4) @ r0) == pytest.approx(0.4)
    axis = gr._pestle_vertices()[1]
    assert axis[0] > 0.99  # the pestle lies along x (tilted by 2.4 deg)
    # a roll about its own long axis is invisible; tipping it is not
    assert orientation_change("pestle", np.eye(3), rot(axis, 1.0)) == pytest.approx(0, abs=1e-7)
    tipped = orientation_change("pestle", np.eye(3), rot([0, 0, 1], 0.5))
    assert tipped == pytest.approx(0.5, abs=1e-3)  # (its axis is 2.4 deg off horizontal)
    assert orientation_change("box", np.eye(3), rot(axis, 1.0)) == pytest.approx(1.0)


# ------------------------------------------------------------------ solvable, not trivial
@pytest.mark.parametrize(("object_name", "min_rating"), [("box", 850.0), ("pestle", 800.0)])
def test_known_good_fixture_is_grade_plus_one(object_name, min_rating) -> None:
    omega = known_good_omega(object_name)
    assert omega.shape == (15,) and np.all(np.abs(omega) <= 1)
    env = GraspEnv(object_name)
    env.reset(seed=0)
    _, r, _, _, info = env.step(omega)
    assert info["grade"] == 1
    assert r >= min_rating  # measured 886.5 (box), 857.7 (pestle)
    g = info["grasp"]
    assert g.held and g.tilt < gr.ORIENTATION_TOLERANCE and g.held_fraction == 1.0
    assert info["outcome"].sum() > 5.0  # it is held by force, not by luck
    stored = ec.stored_fixture(gr._FIXTURE, object_name)
    assert stored["expert_rating"] == pytest.approx(r, abs=1e-6)
    np.testing.assert_allclose(stored["outcome"], info["outcome"], atol=1e-6)


@pytest.mark.parametrize(("object_name", "min_fail"), [("box", 0.9), ("pestle", 0.9)])
def test_random_postures_mostly_fail(object_name, min_fail) -> None:
    omegas = np.random.default_rng(0).uniform(-1, 1, (100, 15))
    res = GraspEnv(object_name).rollout_batch(omegas)
    frac = np.bincount(res["grades"] + 1, minlength=3) / 100
    # measured -1/0/+1: box 0.98/0.02/0.00, pestle 0.97/0.02/0.01
    assert frac[0] >= min_fail, frac
    assert frac[2] <= 0.05, frac
    assert res["rewards"].mean() < -850  # measured -974 (box), -939 (pestle)


@pytest.mark.parametrize("object_name", ["box", "pestle"])
def test_expert_rating_orders_grades_and_varies_within(object_name) -> None:
    """Under the recommended initial exploration every grade occurs, and is rated apart."""
    omegas = np.random.default_rng(1).normal(gr.INITIAL_MEAN, gr.EXPLORATION_SIGMA, (100, 15))
    res = GraspEnv(object_name).rollout_batch(omegas)
    g, e = res["grades"], res["rewards"]
    counts = np.bincount(g + 1, minlength=3)
    assert np.all(counts >= 5), counts  # measured box 68/25/7, pestle 42/22/36
    means = [e[g == k].mean() for k in (-1, 0, 1)]
    assert means[2] > means[1] + 300 and means[1] > means[0] + 300, means
    for k in (-1, 0, 1):
        assert e[g == k].std() > 50, (k, e[g == k].std())  # measured 81 .. 204
    # outcomes: a failed grasp ends with (almost) no fingertip force, a held one with some
    tot = res["outcomes"].sum(axis=1)
    assert np.median(tot[g == -1]) < 0.5 and np.median(tot[g >= 0]) > 5.0
    # both failure kinds of Fig. 3 occur: never lifted, and dropped when shaken
    results = [res["results"][i] for i in np.flatnonzero(g == -1)]
    assert sum(not r.lifted for r in results) >= 5  # measured 35 (box), 29 (pestle)
    assert sum(r.lifted and not r.held for r in results) >= 5  # measured 33, 13


# ------------------------------------------------------------------ bad input
def test_bad_inputs_raise_named_errors() -> None:
    env = GraspBoxEnv()
    ec.assert_bad_actions_raise(env, 15, nan_index=3)  # 14 entries; NaN in the fourth
    with pytest.raises(ShapeError, match=r"^omegas: expected shape \(N, 15\)"):
        env.rollout_batch(np.zeros((2, 14)))
    with pytest.raises(ConfigurationError, match="^object_name: expected one of"):
        GraspEnv("mug")
    with pytest.raises(ConfigurationError, match="^render_mode"):
        GraspStepEnv(render_mode="human")
    with pytest.raises(ValueRangeError, match="^position_noise"):
        GraspEnv(position_noise=-0.1)
    with pytest.raises(ShapeError, match=r"^omega: expected shape \(15,\)"):
        omega_to_joint_targets(np.zeros(3))
    sim = GraspSimulator("box")
    with pytest.raises(ConfigurationError, match="^result: the grasp is not finished"):
        sim.result()
    with pytest.raises(ConfigurationError, match="^object_name: expected one of"):
        known_good_omega("mug")


# ------------------------------------------------------------------ rendering
@ec.requires_osmesa
def test_rgb_array_render_under_osmesa() -> None:
    """In a subprocess: MUJOCO_GL must be set before mujoco is first imported."""
    res = ec.run_render_script(
        """
        from arl_envs.grasping import GraspEnv, GraspStepEnv, known_good_omega
        env, f0 = opened(GraspEnv, "box")
        f1 = stepped(env, known_good_omega("box"))
        env.reset(seed=1)
        f2 = env.render()
        step, s0 = opened(GraspStepEnv, "pestle")
        check_envs(
            GraspEnv("pestle", render_mode="rgb_array"),
            GraspStepEnv("box", render_mode="rgb_array"),
        )
        report(
            f0, GraspEnv().render() is None,
            sshape=list(s0.shape), moved=changed(f1, f0), reset=bool(np.array_equal(f2, f0)),
        )
        """
    )
    # shape / dtype, not blank (std > 5) and no frame without a render mode: checked there
    assert res["sshape"] == [120, 160, 3]
    assert res["moved"] > 200  # the hand closed and lifted the box
    assert res["reset"]  # back to the start pose
