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

import ctypes.util
import json
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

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
    code = textwrap.dedent(
        """
        import gymnasium as gym
        for env_id in ("arl/ViaPoint1-v0", "arl/ViaPoint2Episodic-v0"):
            env = gym.make("arl_envs:" + env_id)
            env.reset(seed=0)
            print(type(env.unwrapped).__name__)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ViaPoint1Env", "ViaPoint2EpisodicEnv"]


@pytest.mark.parametrize(
    "make",
    [
        ViaPoint1Env,
        ViaPoint2Env,
        ViaPoint1EpisodicEnv,
        ViaPoint2EpisodicEnv,
        lambda: ViaPoint2EpisodicEnv(fast=False),
        lambda: EpisodicDMPEnv(ViaPoint2Env(), make_dmp()),
    ],
    ids=["step1", "step2", "episodic1", "episodic2", "episodic2-generic", "adapter2"],
)
def test_check_env(make) -> None:
    env = make()
    check_env(env.unwrapped, skip_render_check=True)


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
    rewards, positions = [], [obs[:2]]
    for step, a in enumerate(pos[0, 1:]):
        obs, r, terminated, truncated, info = env.step(a)
        rewards.append(r)
        positions.append(obs[:2])
        assert terminated == (step == vp.N_STEPS - 1) and not truncated
        assert obs[-1] == pytest.approx((step + 1) / vp.N_STEPS)
    positions = np.array(positions)
    assert rewards[:-1] == [0.0] * (vp.N_STEPS - 1)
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
    with pytest.raises(ResetNeeded):
        env.step(np.zeros(2))
    env.reset()
    env.step(np.zeros(2))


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

    def run() -> np.ndarray:
        env = ViaPoint2Env()
        obs = [env.reset(seed=42)[0]]
        obs += [env.step(a)[0] for a in actions]
        return np.stack(obs)

    np.testing.assert_array_equal(run(), run())
    omegas = np.random.default_rng(4).normal(0, 0.5, (3, vp.N_PARAMS))
    for fast in (True, False):
        outs = []
        for _ in range(2):
            env = ViaPoint2EpisodicEnv(fast=fast)
            env.reset(seed=5)
            outs.append([env.step(w)[4] for w in omegas])
        for i1, i2 in zip(*outs, strict=True):
            np.testing.assert_array_equal(i1["outcome"], i2["outcome"])
            assert i1["true_reward"] == i2["true_reward"]
            assert i1["inner_seed"] == i2["inner_seed"]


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
    np.testing.assert_allclose(fast["outcomes"], generic["outcomes"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast["rewards"], generic["rewards"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast["final_positions"], generic["final_positions"], atol=1e-12)
    adapter = EpisodicDMPEnv(ViaPointEnv(k), make_dmp())
    adapter.reset(seed=0)
    fast_env = ViaPointEpisodicEnv(k)
    fast_env.reset(seed=0)
    for i, w in enumerate(omegas):
        _, r_a, _, _, info_a = adapter.step(w)
        _, r_f, _, _, info_f = fast_env.step(w)
        np.testing.assert_allclose(info_a["outcome"], fast["outcomes"][i], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(info_f["outcome"], fast["outcomes"][i])
        assert r_a == pytest.approx(r_f, abs=1e-9)
        assert set(info_a) == set(info_f)
        assert info_a["inner_seed"] == info_f["inner_seed"]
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
    fast = ViaPointEpisodicEnv(k)
    generic = ViaPointEpisodicEnv(k, fast=False)
    fast.reset(seed=0)
    generic.reset(seed=0)
    r_fast = fast.step(omega)[1]
    r_generic = generic.step(omega)[1]
    assert r_fast >= 999 and r_generic >= 999  # measured 999.9999 / 1000.0000
    with open(vp._FIXTURES / f"via_point{k}_omega.json") as fh:
        assert json.load(fh)["true_reward"] == pytest.approx(r_fast, abs=1e-6)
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
@pytest.mark.skipif(
    ctypes.util.find_library("OSMesa") is None,
    reason="libosmesa6 is not installed (apt-get install -y libosmesa6; scripts/install.sh does)",
)
def test_rgb_array_render_under_osmesa() -> None:
    """In a subprocess: MUJOCO_GL must be set before mujoco is first imported."""
    code = textwrap.dedent(
        """
        import os
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"
        import json
        import numpy as np
        from arl_envs.via_points import ViaPoint2Env, ViaPoint2EpisodicEnv, known_good_omega
        env = ViaPoint2Env(render_mode="rgb_array", width=160, height=120)
        env.reset(seed=0)
        f0 = env.render()
        epi = ViaPoint2EpisodicEnv(render_mode="rgb_array", width=160, height=120)
        epi.reset(seed=0)
        e0 = epi.render()
        epi.step(known_good_omega(2))
        e1 = epi.render()
        from gymnasium.utils.env_checker import check_env
        for e in (env, epi, ViaPoint2EpisodicEnv(render_mode="rgb_array", fast=False)):
            check_env(e)  # with its render check
        print(json.dumps({
            "shape": list(f0.shape), "dtype": str(f0.dtype), "std": float(f0.std()),
            "eshape": list(e1.shape), "edtype": str(e1.dtype),
            "start_equal": bool(np.array_equal(f0, e0)),
            "moved": int((np.abs(e1.astype(int) - e0.astype(int)).max(axis=-1) > 40).sum()),
            "none": ViaPoint2Env().render() is None,
        }))
        """
    )
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["shape"] == [120, 160, 3] and res["dtype"] == "uint8"
    assert res["eshape"] == [120, 160, 3] and res["edtype"] == "uint8"
    assert res["std"] > 5.0
    assert res["start_equal"]
    assert res["moved"] > 5  # the mass is drawn elsewhere after the rollout
    assert res["none"]
