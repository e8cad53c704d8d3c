"""Via-point tasks (paper sections 6.1.5, 6.1.6): registration, checks, physics, fixtures, demos.

Numbers pinned here (seeded, deterministic; measured when the test was written):
- initial exploration omega ~ N(0, 0.5^2 I), 1000 rollouts (seed 0): offset std
  0.23-0.25 units per coordinate; true reward with one via point mean 904, std 23,
  max 972; with two via points mean 809, std 31, max 915 (omega = 0: 906.7, 815.9).
- known-good fixtures (true-reward REPS): 999.9999 (one via point), 1000.0000 (two).
- batched ``mujoco.rollout`` and the generic gym step loop agree bit for bit (asserted
  to 1e-12 units).
- imperfect demonstrations: distances 0.020-0.100 units from each via point.
"""

from __future__ import annotations

import _env_checks as ec
import gymnasium as gym
import numpy as np
import pytest

import arl_envs
from arl_envs import via_points as vp
from arl_envs.via_points import (
    ViaPoint1Env,
    ViaPoint1EpisodicEnv,
    ViaPoint2Env,
    ViaPoint2EpisodicEnv,
    ViaPointEnv,
    ViaPointEpisodicEnv,
    imperfect_demonstrations,
    known_good_omega,
    make_dmp,
    true_reward,
    via_point_distances,
)
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.episodic import EpisodicDMPEnv

pytestmark = pytest.mark.filterwarnings("ignore:.*symmetric and normalized space.*")

IDS = {
    "arl/ViaPoint1-v0": (ViaPoint1Env, 1),
    "arl/ViaPoint1Episodic-v0": (ViaPoint1EpisodicEnv, 1),
    "arl/ViaPoint2-v0": (ViaPoint2Env, 2),
    "arl/ViaPoint2Episodic-v0": (ViaPoint2EpisodicEnv, 2),
}


@pytest.fixture(scope="module")
def exploration() -> dict[int, dict]:
    omegas = np.random.default_rng(0).normal(0.0, vp.EXPLORATION_SIGMA, (1000, vp.N_PARAMS))
    out = {}
    for k in (1, 2):
        res = ViaPointEpisodicEnv(k).rollout_batch(omegas, return_trajectories=True)
        res["omegas"] = omegas
        out[k] = res
    return out


# ------------------------------------------------------------------ registration / checks
def test_registered_ids_make() -> None:
    assert set(IDS) <= set(arl_envs.ENV_IDS)
    for env_id, (cls, k) in IDS.items():
        env = gym.make(env_id)
        assert type(env.unwrapped) is cls
        assert env.unwrapped.n_via_points == k
        if "Episodic" in env_id:
            assert env.spec.max_episode_steps is None
            env.reset(seed=0)
            _, r, terminated, truncated, info = env.step(known_good_omega(k))
            assert terminated and not truncated and r >= 995
            assert info["outcome"].shape == (2 * k,)
        else:
            assert env.spec.max_episode_steps == vp.N_STEPS
    arl_envs.register_envs()  # idempotent


def test_module_prefixed_ids_make_without_prior_import() -> None:
    ec.assert_module_prefixed_ids_make(
        ("arl/ViaPoint1-v0", "arl/ViaPoint2Episodic-v0"), ["ViaPoint1Env", "ViaPoint2EpisodicEnv"]
    )


test_check_env = ec.check_env_test(
    {
        "step1": ViaPoint1Env,
        "step2": ViaPoint2Env,
        "episodic1": ViaPoint1EpisodicEnv,
        "episodic2": ViaPoint2EpisodicEnv,
        "episodic2-generic": lambda: ViaPoint2EpisodicEnv(fast=False),
        "adapter2": lambda: EpisodicDMPEnv(ViaPoint2Env(), make_dmp()),
    }
)


def test_spaces_and_layout() -> None:
    env = ViaPoint2Env()
    assert env.action_space.shape == (2,)
    np.testing.assert_allclose(env.action_space.high, 3.0)
    assert env.observation_space.shape == (5,)
    np.testing.assert_array_equal(env.via_points, [[0.3, 0.8], [0.7, -0.8]])
    np.testing.assert_array_equal(env.via_times, [0.3, 0.7])
    epi = ViaPoint1EpisodicEnv()
    assert epi.action_space.shape == (20,)
    np.testing.assert_array_equal(epi.action_space.high, 5.0)
    obs, _ = epi.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.0])
    dmp = make_dmp()
    assert (dmp.n_dims, dmp.n_basis, dmp.n_steps) == (2, 10, 100)


# ------------------------------------------------------------------ step env semantics
@pytest.mark.parametrize("k", [1, 2])
def test_step_env_episode_reward_and_outcome(k: int) -> None:
    env = ViaPointEnv(k)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, 0.0)  # at rest at START = (0, 0), t = 0
    pos, _, _ = make_dmp().rollout(known_good_omega(k)[None])
    observations, rewards, info = ec.run_dmp_targets_through_step_env(env, pos[0, 1:], vp.N_STEPS)
    positions = np.array([obs[:2]] + [o[:2] for o in observations])
    # outcome = position at the via time (read from the observation at that step) - p_v
    steps = [round(t / vp.CONTROL_DT) for t in vp.VIA_TIMES[k]]
    expected = np.concatenate(
        [positions[s] - np.array(p) for s, p in zip(steps, vp.VIA_POINTS[k], strict=True)]
    )
    np.testing.assert_array_equal(info["outcome"], expected)
    np.testing.assert_array_equal(info["via_positions"], positions[steps])
    np.testing.assert_array_equal(info["final_position"], positions[-1])
    assert rewards[-1] == info["true_reward"] == true_reward(expected)
    assert rewards[-1] >= 995
    ec.assert_reset_needed_after_the_end(env, np.zeros(2))


def test_servo_tracks_the_dmp(exploration) -> None:
    res = exploration[1]
    err = np.abs(res["positions"] - res["targets"])
    assert err.mean() < 0.03  # measured 0.010 units
    assert err.max() < 0.2
    np.testing.assert_array_equal(res["positions"][:, 0], 0.0)
    # omega = 0: straight to the goal (1, 0), along the x axis
    zero = ViaPointEpisodicEnv(1).rollout_batch(np.zeros(20), return_trajectories=True)
    np.testing.assert_allclose(zero["positions"][0, :, 1], 0.0, atol=1e-12)
    assert zero["final_positions"][0, 0] == pytest.approx(1.0, abs=1e-3)


def test_seeded_determinism() -> None:
    actions = np.random.default_rng(3).uniform(-1, 1, (vp.N_STEPS, 2))
    ec.assert_step_env_deterministic(ViaPoint2Env, actions)
    omegas = np.random.default_rng(4).normal(0, 0.5, (3, vp.N_PARAMS))
    ec.assert_episodic_deterministic(
        lambda fast: ViaPoint2EpisodicEnv(fast=fast), omegas, ("true_reward", "inner_seed")
    )


# ------------------------------------------------------------------ reward
def test_true_reward_and_distances() -> None:
    assert true_reward([0.0, 0.0]) == 1000.0
    assert true_reward([0.03, 0.04]) == pytest.approx(995.0)  # 0.05 units off
    assert true_reward([0.1, 0.0, 0.0, -0.1]) == pytest.approx(980.0)
    np.testing.assert_allclose(true_reward(np.array([[0.3, 0.4], [0.0, 1.0]])), [950.0, 900.0])
    np.testing.assert_allclose(via_point_distances([0.3, 0.4, 0.0, 2.0]), [0.5, 2.0])
    assert true_reward(Episode(outcome=np.array([0.3, 0.4]))) == pytest.approx(950.0)
    with pytest.raises(ShapeError, match=r"^outcome: expected 2 entries per via point"):
        true_reward([0.1, 0.2, 0.3])


# ------------------------------------------------------------------ paths agree
@pytest.mark.parametrize("k", [1, 2])
def test_batched_path_equals_gym_step_path(exploration, k: int) -> None:
    omegas = np.vstack([exploration[k]["omegas"][:10], known_good_omega(k)])
    fast = ViaPointEpisodicEnv(k).rollout_batch(omegas)
    generic = ViaPointEpisodicEnv(k, fast=False).rollout_batch(omegas)
    ec.assert_batched_fast_equals_generic(fast, generic)
    np.testing.assert_allclose(fast["final_positions"], generic["final_positions"], atol=1e-12)
    adapter = EpisodicDMPEnv(ViaPointEnv(k), make_dmp())
    ec.assert_adapter_matches_fast_env(adapter, ViaPointEpisodicEnv(k), omegas, fast["outcomes"])
    np.testing.assert_array_equal(exploration[k]["outcomes"][:10], fast["outcomes"][:10])


# ------------------------------------------------------------------ spread / fixtures
def test_initial_exploration_spreads_and_scores_far_below_optimum(exploration) -> None:
    for k, (mean_lo, mean_hi, max_hi) in {1: (880, 930, 985), 2: (780, 840, 950)}.items():
        o, r = exploration[k]["outcomes"], exploration[k]["rewards"]
        std = o.std(axis=0)
        assert np.all(std > 0.15) and np.all(std < 0.35), std  # measured 0.23-0.25 units
        assert mean_lo < r.mean() < mean_hi, r.mean()  # measured 904 / 809
        assert r.max() < max_hi, r.max()  # measured 972 / 915
        assert r.std() > 15  # measured 23 / 31


@pytest.mark.parametrize("k", [1, 2])
def test_fixture_scores_near_optimum(exploration, k: int) -> None:
    omega = known_good_omega(k)
    assert omega.shape == (20,)
    envs = [ViaPointEpisodicEnv(k), ViaPointEpisodicEnv(k, fast=False)]
    r_fast, r_generic = ec.first_step_rewards(envs, omega)
    assert r_fast >= 999 and r_generic >= 999  # measured 999.9999 / 1000.0000
    stored = ec.stored_fixture(vp._FIXTURES / f"via_point{k}_omega.json", "true_reward")
    assert stored == pytest.approx(r_fast, abs=1e-6)
    assert r_fast - exploration[k]["rewards"].max() > 10
    assert r_fast - exploration[k]["rewards"].mean() > 80


# ------------------------------------------------------------------ demonstrations
@pytest.mark.parametrize("k", [1, 2])
def test_imperfect_demonstrations_pass_close_but_not_through(k: int) -> None:
    demos = imperfect_demonstrations(25, k, seed=7)
    assert len(demos) == 25
    assert demos.omegas.shape == (25, 20)
    assert demos.positions.shape == demos.targets.shape == (25, vp.N_STEPS + 1, 2)
    assert demos.outcomes.shape == (25, 2 * k) and demos.distances.shape == (25, k)
    # distances recomputed from the demonstrated paths themselves
    steps = [round(t / vp.CONTROL_DT) for t in vp.VIA_TIMES[k]]
    dist = np.linalg.norm(demos.positions[:, steps] - np.array(vp.VIA_POINTS[k])[None], axis=2)
    np.testing.assert_allclose(dist, demos.distances, atol=1e-12)
    assert np.all(dist <= vp.DEMO_MAX_OFFSET)  # within 0.1 units of every via point
    assert np.all(dist >= vp.DEMO_MIN_OFFSET - 1e-6)  # ... and never exactly through it
    assert dist.max() > 0.08 and dist.min() < 0.04  # the band is used, not one radius
    # the stored omegas reproduce the demonstrations through the gym step path
    env = ViaPointEpisodicEnv(k, fast=False)
    res = env.rollout_batch(demos.omegas[:3])
    np.testing.assert_allclose(res["outcomes"], demos.outcomes[:3], atol=1e-12)
    np.testing.assert_allclose(demos.rewards, true_reward(demos.outcomes))
    assert np.all(demos.rewards < 1000 - 100 * k * vp.DEMO_MIN_OFFSET + 1e-6)
    assert np.all(demos.rewards >= 1000 - 100 * k * vp.DEMO_MAX_OFFSET)
    # imperfect in different ways: directions of the offsets spread around the circle
    angles = np.arctan2(demos.outcomes[:, 1], demos.outcomes[:, 0])
    assert np.ptp(angles) > 3.0
    assert demos.omegas.std(axis=0).min() > 0.01


def test_demonstrations_are_seeded() -> None:
    a = imperfect_demonstrations(5, 2, seed=3)
    b = imperfect_demonstrations(5, 2, seed=3)
    c = imperfect_demonstrations(5, 2, seed=4)
    np.testing.assert_array_equal(a.omegas, b.omegas)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.allclose(a.omegas, c.omegas)
    tight = imperfect_demonstrations(5, 1, seed=0, max_offset=0.03, min_offset=0.01)
    assert np.all((tight.distances <= 0.03) & (tight.distances >= 0.01 - 1e-6))
    with pytest.raises(ValueRangeError, match=r"^min_offset: expected < max_offset"):
        imperfect_demonstrations(2, 1, min_offset=0.2)
    with pytest.raises(ValueRangeError, match=r"^n: expected an int >= 1"):
        imperfect_demonstrations(0)


# ------------------------------------------------------------------ custom via points, bad input
def test_custom_via_points_and_validation() -> None:
    env = ViaPointEpisodicEnv(
        via_points=[[0.2, 0.1], [0.5, 0.3], [0.9, 0.0]], via_times=[0.2, 0.5, 0.9]
    )
    res = env.rollout_batch(np.zeros((2, 20)))
    assert res["outcomes"].shape == (2, 6)
    with pytest.raises(ValueRangeError, match=r"^via_times: expected multiples of 0.01"):
        ViaPointEnv(via_points=[[0.5, 0.5]], via_times=[0.505])
    with pytest.raises(ValueRangeError, match=r"^via_times: expected times <= 1.0"):
        ViaPointEnv(via_points=[[0.5, 0.5]], via_times=[1.5])
    with pytest.raises(ShapeError, match=r"^via_times: expected one time per via point"):
        ViaPointEnv(via_points=[[0.5, 0.5]], via_times=[0.2, 0.4])
    with pytest.raises(ConfigurationError, match=r"^n_via_points: expected one of \[1, 2\]"):
        ViaPointEnv(3)
    with pytest.raises(ConfigurationError, match=r"^render_mode"):
        ViaPointEnv(render_mode="human")
    epi = ViaPoint1EpisodicEnv()
    epi.reset(seed=0)
    with pytest.raises(ShapeError, match=r"^action: expected 20 entries, got 19"):
        epi.step(np.zeros(19))
    with pytest.raises(ValueRangeError, match=r"^omegas: expected finite"):
        epi.rollout_batch(np.full((2, 20), np.nan))
    with pytest.raises(ShapeError, match=r"^action: expected 2 entries"):
        ViaPoint1Env().step(np.zeros(3))


# ------------------------------------------------------------------ rendering
@ec.requires_osmesa
def test_rgb_array_render_under_osmesa() -> None:
    """In a subprocess: MUJOCO_GL must be set before mujoco is first imported."""
    res = ec.run_pair_render_script(
        """
        from arl_envs.via_points import ViaPoint2Env, ViaPoint2EpisodicEnv, known_good_omega
        env, f0, epi, e0 = opened_pair(ViaPoint2Env, ViaPoint2EpisodicEnv)
        e1 = stepped(epi, known_good_omega(2))
        check_envs(env, epi, ViaPoint2EpisodicEnv(render_mode="rgb_array", fast=False))
        report_pair(f0, e0, e1, ViaPoint2Env().render() is None)
        """
    )
    # shape / dtype, not blank, no frame without a render mode, e1's shape / dtype and
    # the start pose before any step (start_equal): asserted by run_pair_render_script
    assert res["moved"] > 5  # the mass is drawn elsewhere after the rollout
