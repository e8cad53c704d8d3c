"""Five-link reaching (paper section 6.1): registration, checks, physics, spread, fixture.

Numbers pinned here (seeded, deterministic; measured when the test was written):
- initial exploration omega ~ N(0, 1 rad^2 I), 500 rollouts: final-angle std 0.36-0.39
  rad per joint; true reward mean 524, std 147, 5th-95th percentile 311-801, range
  242-984.
- the known-good fixture scores 999.997; 200 random omegas from the initial exploration
  score at most 885 (mean 532).
- the batched ``mujoco.rollout`` path and the generic gym step loop give bit-identical
  final joint angles (asserted to 1e-12 rad) and rewards equal to 1e-9.
"""

from __future__ import annotations

import _env_checks as ec
import gymnasium as gym
import mujoco
import numpy as np
import pytest

import arl_envs
from arl_envs import five_link as fl
from arl_envs.five_link import (
    FiveLinkReachEnv,
    FiveLinkReachEpisodicEnv,
    forward_kinematics,
    known_good_omega,
    make_dmp,
    reward_from_position,
    true_reward,
)
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ShapeError, ValueRangeError
from arl_wrappers.policy_search.episodic import EpisodicDMPEnv

pytestmark = pytest.mark.filterwarnings("ignore:.*symmetric and normalized space.*")


def hand_fk(q: np.ndarray) -> np.ndarray:
    """Tip position as the plain sum of the five link vectors (links of length 1)."""
    x = y = angle = 0.0
    for qi in q:
        angle += qi
        x += 1.0 * np.cos(angle)
        y += 1.0 * np.sin(angle)
    return np.array([x, y])


@pytest.fixture(scope="module")
def exploration() -> dict:
    env = FiveLinkReachEpisodicEnv()
    omegas = np.random.default_rng(0).normal(0.0, fl.EXPLORATION_SIGMA, (500, fl.N_PARAMS))
    res = env.rollout_batch(omegas, return_trajectories=True)
    res["omegas"] = omegas
    return res


# ------------------------------------------------------------------ registration / checks
def test_registered_ids_make() -> None:
    assert {"arl/FiveLinkReach-v0", "arl/FiveLinkReachEpisodic-v0"} <= set(arl_envs.ENV_IDS)
    step_env = gym.make("arl/FiveLinkReach-v0")
    assert isinstance(step_env.unwrapped, FiveLinkReachEnv)
    assert step_env.spec.max_episode_steps == fl.N_STEPS
    epi = gym.make("arl/FiveLinkReachEpisodic-v0")
    assert isinstance(epi.unwrapped, FiveLinkReachEpisodicEnv)
    obs, _ = epi.reset(seed=0)
    _, r, terminated, truncated, info = epi.step(known_good_omega())
    assert terminated and not truncated and r >= 990 and info["outcome"].shape == (5,)
    arl_envs.register_envs()  # idempotent


def test_module_prefixed_id_makes_without_prior_import() -> None:
    """Gymnasium 1.x has no plugin discovery: ``arl_envs:`` imports the package in make."""
    ec.assert_module_prefixed_ids_make(
        ("arl/FiveLinkReach-v0", "arl/FiveLinkReachEpisodic-v0"),
        ["FiveLinkReachEnv", "FiveLinkReachEpisodicEnv"],
    )


test_check_env = ec.check_env_test(
    {
        "step": FiveLinkReachEnv,
        "episodic-fast": FiveLinkReachEpisodicEnv,
        "episodic-generic": lambda: FiveLinkReachEpisodicEnv(fast=False),
        "adapter": lambda: EpisodicDMPEnv(FiveLinkReachEnv(), make_dmp()),
    }
)


def test_spaces() -> None:
    env = FiveLinkReachEnv()
    assert env.action_space.shape == (5,)
    np.testing.assert_allclose(env.action_space.high, np.pi, rtol=1e-6)
    assert env.observation_space.shape == (13,)
    epi = FiveLinkReachEpisodicEnv()
    assert epi.action_space.shape == (100,)
    np.testing.assert_array_equal(epi.action_space.high, 10.0)
    assert epi.observation_space.shape == (1,)
    obs, _ = epi.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.0])


# ------------------------------------------------------------------ step env semantics
def test_step_env_episode_reward_and_outcome() -> None:
    env = FiveLinkReachEnv()
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[:10], 0.0)
    np.testing.assert_allclose(obs[10:12], [5.0, 0.0], atol=1e-12)  # straight arm along +x
    pos, _, _ = make_dmp().rollout(known_good_omega()[None])
    observations, rewards, info = ec.run_dmp_targets_through_step_env(env, pos[0, 1:], fl.N_STEPS)
    obs = observations[-1]
    assert rewards[-1] >= 990
    assert rewards[-1] == pytest.approx(info["true_reward"], abs=0)
    assert info["true_reward"] == pytest.approx(true_reward(info["outcome"]), abs=1e-9)
    np.testing.assert_array_equal(info["outcome"], obs[:5])
    ec.assert_reset_needed_after_the_end(env, np.zeros(5))


def test_registered_step_env_is_not_truncated_early() -> None:
    env = gym.make("arl/FiveLinkReach-v0")
    env.reset(seed=0)
    for k in range(fl.N_STEPS):
        _, _, terminated, truncated, info = env.step(np.zeros(5, dtype=np.float32))
        if k < fl.N_STEPS - 1:
            assert not terminated and not truncated
    assert terminated and "outcome" in info
    # omega = 0 keeps the arm straight: reward 1000 - 100 * |(5, 0) - (1, 3)| = 500
    assert info["true_reward"] == pytest.approx(500.0, abs=1e-6)


def test_seeded_determinism() -> None:
    actions = np.random.default_rng(3).uniform(-1, 1, (fl.N_STEPS, 5))
    ec.assert_step_env_deterministic(FiveLinkReachEnv, actions)
    omegas = np.random.default_rng(4).normal(0, 1, (3, fl.N_PARAMS))
    ec.assert_episodic_deterministic(
        lambda fast: FiveLinkReachEpisodicEnv(fast=fast), omegas, ("true_reward", "inner_seed")
    )


# ------------------------------------------------------------------ kinematics
def test_forward_kinematics_matches_mujoco_and_hand_computed() -> None:
    env = FiveLinkReachEnv()
    m, d = env.model, env.data
    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, (50, 5))
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        ref = hand_fk(q)
        np.testing.assert_allclose(env.end_effector, ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(forward_kinematics(q), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(forward_kinematics(qs), np.stack([hand_fk(q) for q in qs]))
    # the end-of-episode info: MuJoCo's tip vs hand FK of the reported final angles
    env.reset(seed=0)
    for a in np.random.default_rng(1).uniform(-2, 2, (fl.N_STEPS, 5)):
        *_, info = env.step(a)
    np.testing.assert_allclose(info["end_effector"], hand_fk(info["outcome"]), atol=1e-6)


def test_reward_functions() -> None:
    assert reward_from_position([1.0, 3.0]) == 1000.0
    assert reward_from_position([4.0, 7.0]) == pytest.approx(500.0)
    np.testing.assert_allclose(
        reward_from_position(np.array([[1.0, 3.0], [1.0, 4.0]])), [1000, 900]
    )
    assert true_reward(np.zeros(5)) == pytest.approx(500.0)
    q = np.array([0.3, -0.2, 0.5, 0.1, -0.4])
    assert true_reward(q) == pytest.approx(1000 - 100 * np.linalg.norm(hand_fk(q) - [1, 3]))
    assert true_reward(Episode(outcome=q)) == true_reward(q)
    assert true_reward(np.stack([q, q])).shape == (2,)


# ------------------------------------------------------------------ paths agree
def test_batched_path_equals_gym_step_path(exploration) -> None:
    omegas = np.vstack([exploration["omegas"][:15], known_good_omega()])
    fast = FiveLinkReachEpisodicEnv().rollout_batch(omegas)
    generic = FiveLinkReachEpisodicEnv(fast=False).rollout_batch(omegas)
    ec.assert_batched_fast_equals_generic(fast, generic)
    np.testing.assert_allclose(fast["end_effectors"], generic["end_effectors"], atol=1e-9)
    # the plain adapter over the step env, one gym step per omega
    adapter = EpisodicDMPEnv(FiveLinkReachEnv(), make_dmp())
    ec.assert_adapter_matches_fast_env(
        adapter, FiveLinkReachEpisodicEnv(), omegas, fast["outcomes"]
    )
    # first batch row of the exploration fixture (computed in another batch) agrees too
    np.testing.assert_array_equal(exploration["outcomes"][:15], fast["outcomes"][:15])


def test_trajectories_track_the_dmp(exploration) -> None:
    qpos = exploration["qpos"]
    assert qpos.shape == (500, fl.N_STEPS + 1, 5)
    np.testing.assert_array_equal(qpos[:, 0], 0.0)
    np.testing.assert_array_equal(qpos[:, -1], exploration["outcomes"])
    pos, _, _ = make_dmp().rollout(exploration["omegas"])
    err = np.abs(qpos - pos)
    assert err.mean() < 0.05  # measured 0.018 rad
    assert err.max() < 0.3  # measured 0.12 rad


# ------------------------------------------------------------------ spread / fixture
def test_initial_exploration_spreads_outcomes_and_rewards(exploration) -> None:
    q, r = exploration["outcomes"], exploration["rewards"]
    std = q.std(axis=0)
    assert np.all(std > 0.2), std  # measured 0.36-0.39 rad per joint
    assert np.all(std < 0.6), std
    p5, p95 = np.percentile(r, [5, 95])
    assert p95 - p5 > 300, (p5, p95)  # measured 311 .. 801
    assert r.std() > 100  # measured 147
    assert r.max() - r.min() > 500
    assert 450 < r.mean() < 620  # measured 524


def test_fixture_scores_high_and_random_far_below() -> None:
    omega = known_good_omega()
    assert omega.shape == (100,)
    fast = FiveLinkReachEpisodicEnv()
    r_fast, r_generic = ec.first_step_rewards([fast, FiveLinkReachEpisodicEnv(fast=False)], omega)
    assert r_fast >= 990 and r_generic >= 990  # measured 999.997
    assert ec.stored_fixture(fl._FIXTURE, "true_reward") == pytest.approx(r_fast, abs=1e-6)
    rand = np.random.default_rng(123).normal(0, fl.EXPLORATION_SIGMA, (200, fl.N_PARAMS))
    r_rand = fast.rollout_batch(rand)["rewards"]
    assert r_rand.max() < 950  # measured max 885
    assert r_rand.mean() < 650  # measured 532
    assert r_fast - r_rand.mean() > 350


# ------------------------------------------------------------------ bad input
def test_bad_inputs_raise_named_errors() -> None:
    env = FiveLinkReachEpisodicEnv()
    ec.assert_bad_actions_raise(env, 100)  # 99 entries; NaN in the first
    with pytest.raises(ShapeError, match=r"^omegas: expected shape \(N, 100\)"):
        env.rollout_batch(np.zeros((4, 99)))
    with pytest.raises(ValueRangeError, match=r"^omegas: expected finite"):
        env.rollout_batch(np.full((2, 100), np.nan))
    step_env = FiveLinkReachEnv()
    step_env.reset(seed=0)
    with pytest.raises(ShapeError, match=r"^action: expected 5 entries"):
        step_env.step(np.zeros(4))
    with pytest.raises(ValueRangeError, match=r"^action: expected finite"):
        step_env.step(np.array([0.0, np.inf, 0.0, 0.0, 0.0]))
    with pytest.raises(ShapeError, match=r"^outcome: expected shape \(N, 5\)"):
        true_reward(np.zeros(4))
    with pytest.raises(ShapeError, match=r"^target: expected 2 entries"):
        FiveLinkReachEnv(target=[1.0, 2.0, 3.0])


# ------------------------------------------------------------------ rendering
@ec.requires_osmesa
def test_rgb_array_render_under_osmesa() -> None:
    """In a subprocess: MUJOCO_GL must be set before mujoco is first imported."""
    res = ec.run_pair_render_script(
        """
        from arl_envs.five_link import (
            FiveLinkReachEnv, FiveLinkReachEpisodicEnv, known_good_omega)
        env, f0, epi, e0 = opened_pair(FiveLinkReachEnv, FiveLinkReachEpisodicEnv)
        e1 = stepped(epi, known_good_omega())
        e2 = stepped(epi, np.zeros(100))  # omega = 0: the arm stays straight
        epi.step(known_good_omega())
        epi.reset(seed=1)
        e3 = epi.render()  # after reset: the start pose again
        check_envs(env, epi, FiveLinkReachEpisodicEnv(render_mode="rgb_array", fast=False))
        report_pair(
            f0, e0, e1, FiveLinkReachEnv().render() is None,
            back=bool(np.array_equal(e2, e0)), reset=bool(np.array_equal(e3, e0)),
        )
        """
    )
    # shape / dtype, not blank, no frame without a render mode, e1's shape / dtype and
    # the start pose before any step (start_equal): asserted by run_pair_render_script
    assert res["moved"] > 30  # ... and the final pose after a step (measured 46 pixels changed)
    assert res["back"]  # the latest rollout is shown
    assert res["reset"]
