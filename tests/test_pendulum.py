"""Pendulum swing-up (paper sections 6.2.4, 6.2.5): registration, physics, features, fixtures.

Numbers pinned here (seeded, deterministic; measured when the test was written):
- physics: inertia about the pivot 0.8333 kg m^2, gravity torque at horizontal 24.525
  N m, viscous friction 0.3 N m s/rad, servo torque clamped at 30 N m.
- direct swing-up (the paper says 30 N m is not enough; it is): a constant target of pi
  reaches |theta - pi| < 0.2 rad after 26 steps (0.52 s) and stays within 0.05 rad
  from step 50 on; phi1 = -33.2.
- hanging still: phi1 = -500 exactly.
- initial exploration omega ~ N(0, 2^2 I), 1000 rollouts (seed 0): phi1 mean -436,
  std 48, max -188, 5th-95th percentile -488 .. -346; 2.6 % swing beyond 2.5 rad.
- fixtures: phi1 -39.5 (ends at +pi) and -37.7 (ends at -pi), both within 0.13 rad of
  upright over the last 50 steps; -omega mirrors a rollout (theta -> -theta) with the
  same features to 1e-12.
- batched ``mujoco.rollout`` and the gym step loop: identical outcomes (1e-12).
"""

from __future__ import annotations

import subprocess
import sys

import _env_checks as ec
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import arl_envs
from arl_envs import pendulum as pd
from arl_envs.pendulum import (
    PendulumSwingUpEnv,
    PendulumSwingUpEpisodicEnv,
    angle_to_upright,
    known_good_omega,
    make_dmp,
    phi1,
    phi2,
    true_reward,
)
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.episodic import EpisodicDMPEnv

pytestmark = pytest.mark.filterwarnings("ignore:.*symmetric and normalized space.*")

HOLD = 50  # the last second


def run_step_env(env: PendulumSwingUpEnv, actions) -> dict:
    """Run one episode; return angles / velocities after each step, rewards, final info."""
    env.reset(seed=0)
    th, om, rewards = [], [], []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(np.atleast_1d(a))
        th.append(obs[0])
        om.append(obs[1])
        rewards.append(r)
    assert terminated and not truncated
    return {"theta": np.array(th), "dtheta": np.array(om), "rewards": rewards, "info": info}


@pytest.fixture(scope="module")
def exploration() -> dict:
    omegas = np.random.default_rng(0).normal(0.0, pd.EXPLORATION_SIGMA, (1000, pd.N_PARAMS))
    res = PendulumSwingUpEpisodicEnv().rollout_batch(omegas, return_trajectories=True)
    res["omegas"] = omegas
    return res


# ------------------------------------------------------------------ registration / checks
def test_registered_ids_make() -> None:
    assert {"arl/PendulumSwingUp-v0", "arl/PendulumSwingUpEpisodic-v0"} <= set(arl_envs.ENV_IDS)
    step_env = gym.make("arl/PendulumSwingUp-v0")
    assert type(step_env.unwrapped) is PendulumSwingUpEnv
    assert step_env.spec.max_episode_steps == pd.N_STEPS == 250
    epi = gym.make("arl/PendulumSwingUpEpisodic-v0", features=("phi1", "phi2"))
    assert type(epi.unwrapped) is PendulumSwingUpEpisodicEnv
    epi.reset(seed=0)
    _, r, terminated, truncated, info = epi.step(known_good_omega(1))
    assert terminated and not truncated and r > -45
    assert info["outcome"].shape == (2,) and info["outcome"][0] == pytest.approx(r, abs=1e-9)
    code = "import gymnasium as gym; e = gym.make('arl_envs:arl/PendulumSwingUp-v0'); e.reset()"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr


test_check_env = ec.check_env_test(
    {
        "step": PendulumSwingUpEnv,
        "step-phi2": lambda: PendulumSwingUpEnv(features=("phi1", "phi2"), energy="mechanical"),
        "episodic": PendulumSwingUpEpisodicEnv,
        "episodic-generic": lambda: PendulumSwingUpEpisodicEnv(
            fast=False, features=("phi1", "phi2")
        ),
        "adapter": lambda: EpisodicDMPEnv(PendulumSwingUpEnv(), make_dmp()),
    }
)


def test_spaces() -> None:
    env = PendulumSwingUpEnv()
    assert env.action_space.shape == (1,)
    np.testing.assert_allclose(env.action_space.high, 2 * np.pi, rtol=1e-6)
    assert env.observation_space.shape == (5,)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.0, 0.0, 1.0, 0.0, 0.0])  # hanging at rest
    epi = PendulumSwingUpEpisodicEnv()
    assert epi.action_space.shape == (10,)
    np.testing.assert_array_equal(epi.action_space.high, 20.0)
    dmp = make_dmp()
    assert (dmp.n_dims, dmp.n_basis, dmp.n_steps, dmp.dt) == (1, 10, 250, 0.02)


# ------------------------------------------------------------------ physics
def test_physics_constants_in_the_model() -> None:
    env = PendulumSwingUpEnv()
    m, d = env.model, env.data
    mujoco.mj_forward(m, d)
    full = np.zeros((1, 1))
    mujoco.mj_fullM(m, full, d.qM)
    assert full[0, 0] == pytest.approx(10 * 0.5**2 / 3, rel=1e-5)  # m l^2 / 3
    d.qpos[0] = np.pi / 2  # horizontal
    d.qvel[0] = 0.0
    mujoco.mj_forward(m, d)
    assert d.qfrc_bias[0] == pytest.approx(10 * 9.81 * 0.25, rel=1e-9)  # m g l / 2
    assert m.dof_damping[0] == pytest.approx(0.3)
    assert m.opt.timestep * pd.N_SUBSTEPS == pytest.approx(pd.CONTROL_DT)
    # the servo: PD torque, clamped at 30 N m
    d.qpos[0], d.qvel[0] = 0.0, 0.0
    for target, expect in ((0.1, 15.0), (1.0, 30.0), (-3.0, -30.0)):
        d.ctrl[0] = target
        mujoco.mj_forward(m, d)
        assert d.actuator_force[0] == pytest.approx(expect)
    d.qpos[0], d.qvel[0], d.ctrl[0] = 0.0, 0.5, 0.0
    mujoco.mj_forward(m, d)
    assert d.actuator_force[0] == pytest.approx(-pd.KV * 0.5)


def test_direct_swing_up_is_possible_with_30_nm() -> None:
    """The paper says 30 N m cannot swing the pole straight up; for an even rod it can."""
    res = run_step_env(PendulumSwingUpEnv(), [np.pi] * pd.N_STEPS)
    dev = angle_to_upright(res["theta"])
    first = int(np.argmax(dev < 0.2))
    assert 0 < first <= 50  # within one second (measured: step 26, 0.52 s)
    assert np.all(np.diff(res["theta"][:first]) > 0)  # monotonically up: no pre-swing
    assert dev[50:].max() < 0.1  # and held (measured 0.05 rad)
    assert res["info"]["phi1"] > -40  # measured -33.2
    # with half the torque at hand (below m g l / 2 = 24.5 N m) the same push stalls
    weak = PendulumSwingUpEnv()
    weak.model.actuator_forcerange[0] = [-12.0, 12.0]
    assert angle_to_upright(run_step_env(weak, [np.pi] * pd.N_STEPS)["theta"]).min() > 1.0


# ------------------------------------------------------------------ features and reward
def test_phi1_rewards_and_hanging_still() -> None:
    res = run_step_env(PendulumSwingUpEnv(), [0.0] * pd.N_STEPS)
    np.testing.assert_array_equal(res["theta"], 0.0)
    assert res["info"]["phi1"] == -500.0  # -sum_t (1 - cos(0 + pi)) = -250 * 2
    assert res["info"]["true_reward"] == -500.0
    assert res["info"]["phi2"] == pytest.approx(250 * 10 * (0.5 + 1.0))  # paper formula
    assert sum(res["rewards"]) == -500.0
    mech = run_step_env(PendulumSwingUpEnv(energy="mechanical"), [0.0] * pd.N_STEPS)
    assert mech["info"]["phi2"] == 0.0  # at rest at the bottom


def test_features_match_hand_computation() -> None:
    actions = make_dmp().rollout(known_good_omega(-1)[None])[0][0, 1:]
    for energy in ("paper", "mechanical"):
        env = PendulumSwingUpEnv(features=("phi1", "phi2"), energy=energy)
        res = run_step_env(env, actions)
        th, om = res["theta"], res["dtheta"]
        p1 = -sum(1.0 - np.cos(t + np.pi) for t in th)
        if energy == "paper":
            p2 = sum(
                0.5 * 10 * (0.5 * w) ** 2 + 10 * (0.5 - np.cos(t + np.pi))
                for t, w in zip(th, om, strict=True)
            )
        else:
            p2 = sum(
                0.5 * (10 * 0.25 / 3) * w**2 + 10 * 9.81 * 0.25 * (1 - np.cos(t))
                for t, w in zip(th, om, strict=True)
            )
        info = res["info"]
        assert info["phi1"] == pytest.approx(p1, abs=1e-9)
        assert info["phi2"] == pytest.approx(p2, rel=1e-12)
        np.testing.assert_array_equal(info["outcome"], [info["phi1"], info["phi2"]])
        assert sum(res["rewards"]) == pytest.approx(p1, abs=1e-9)
        assert [r for r in res["rewards"]] == pytest.approx(list(-(1 + np.cos(th))), abs=1e-12)
        assert info["final_angle"] == th[-1]
    assert phi1(np.zeros(3)) == -6.0 and phi1(np.full((2, 4), np.pi)).tolist() == [0.0, 0.0]
    assert phi2([np.pi], [2.0]) == pytest.approx(0.5 * 10 * 1.0**2 + 10 * (0.5 - 1.0))
    assert phi2([np.pi], [0.0], energy="mechanical") == pytest.approx(10 * 9.81 * 0.5)


def test_true_reward_is_phi1() -> None:
    assert true_reward([-40.0]) == -40.0
    assert true_reward([-40.0, 1234.0]) == -40.0
    np.testing.assert_array_equal(true_reward(np.array([[-1.0, 5.0], [-2.0, 6.0]])), [-1, -2])
    assert true_reward(Episode(outcome=np.array([-3.0]))) == -3.0
    with pytest.raises(ShapeError, match=r"^outcome: expected 1 or 2 features"):
        true_reward([1.0, 2.0, 3.0])


# ------------------------------------------------------------------ paths agree, determinism
def test_batched_path_equals_gym_step_path(exploration) -> None:
    omegas = np.vstack([exploration["omegas"][:6], known_good_omega(1), known_good_omega(-1)])
    kw = {"features": ("phi1", "phi2")}
    fast = PendulumSwingUpEpisodicEnv(**kw).rollout_batch(omegas)
    generic = PendulumSwingUpEpisodicEnv(fast=False, **kw).rollout_batch(omegas)
    ec.assert_batched_fast_equals_generic(fast, generic)
    np.testing.assert_array_equal(fast["final_angles"], generic["final_angles"])
    adapter = EpisodicDMPEnv(PendulumSwingUpEnv(**kw), make_dmp())
    fast_env = PendulumSwingUpEpisodicEnv(**kw)
    # the last three omegas (rows 5, 6, 7); numpy's default rtol=1e-7 for the adapter
    ec.assert_adapter_matches_fast_env(
        adapter, fast_env, omegas[-3:], fast["outcomes"][5:], adapter_rtol=1e-7
    )
    np.testing.assert_array_equal(exploration["outcomes"][:6], fast["outcomes"][:6, :1])


def test_seeded_determinism() -> None:
    actions = np.random.default_rng(3).uniform(-3, 3, (pd.N_STEPS, 1))
    ec.assert_step_env_deterministic(PendulumSwingUpEnv, actions)
    omegas = np.random.default_rng(4).normal(0, 2, (2, pd.N_PARAMS))
    ec.assert_episodic_deterministic(
        lambda fast: PendulumSwingUpEpisodicEnv(fast=fast), omegas, ("inner_seed",)
    )


# ------------------------------------------------------------------ exploration, fixtures
def test_initial_exploration_scores_far_below(exploration) -> None:
    r = exploration["rewards"]
    assert -470 < r.mean() < -410  # measured -436
    assert r.max() < -150  # measured -188
    assert r.std() > 25  # measured 48
    np.testing.assert_array_equal(exploration["theta"][:, 0], 0.0)
    reach = np.abs(exploration["theta"]).max(axis=1)
    # symmetric exploration: high swings happen on both sides
    assert (exploration["theta"].max(axis=1) > 1.5).sum() > 50
    assert (exploration["theta"].min(axis=1) < -1.5).sum() > 50
    assert (reach > 2.5).mean() < 0.05  # rarely near the top (measured 2.6 %)


@pytest.mark.parametrize("direction", [1, -1])
def test_fixtures_swing_up_both_directions(exploration, direction: int) -> None:
    omega = known_good_omega(direction)
    env = PendulumSwingUpEpisodicEnv()
    res = env.rollout_batch(omega, return_trajectories=True)
    th = res["theta"][0]
    assert res["rewards"][0] > -45  # measured -39.5 (+pi) / -37.7 (-pi)
    assert np.sign(th[-1]) == direction
    assert abs(th[-1] - direction * np.pi) < 0.2
    assert angle_to_upright(th[-HOLD:]).max() < 0.2  # held upright for the last second
    stored = ec.stored_fixture(pd._FIXTURE, "phi1", "+1" if direction == 1 else "-1")
    assert stored == pytest.approx(res["rewards"][0], abs=1e-9)
    assert res["rewards"][0] - exploration["rewards"].max() > 120  # -39.5 vs -188
    assert res["rewards"][0] - exploration["rewards"].mean() > 350  # vs -436
    generic = PendulumSwingUpEpisodicEnv(fast=False)
    generic.reset(seed=0)
    assert generic.step(omega)[1] == pytest.approx(res["rewards"][0], abs=1e-9)


def test_negated_omega_mirrors_the_swing_up() -> None:
    env = PendulumSwingUpEpisodicEnv(features=("phi1", "phi2"))
    omegas = np.vstack([known_good_omega(1), np.random.default_rng(9).normal(0, 2, (4, 10))])
    a = env.rollout_batch(omegas, return_trajectories=True)
    b = env.rollout_batch(-omegas, return_trajectories=True)
    np.testing.assert_allclose(b["theta"], -a["theta"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b["outcomes"], a["outcomes"], rtol=0, atol=1e-9)
    assert b["final_angles"][0] < -3.0  # the +pi solution negated ends at -pi
    assert angle_to_upright(b["theta"][0, -HOLD:]).max() < 0.2


# ------------------------------------------------------------------ bad input
def test_bad_inputs_raise_named_errors() -> None:
    with pytest.raises(ConfigurationError, match=r"^features: expected \('phi1',\)"):
        PendulumSwingUpEnv(features=("phi2",))
    with pytest.raises(ConfigurationError, match=r"^features"):
        PendulumSwingUpEpisodicEnv(features="phi1")
    with pytest.raises(ConfigurationError, match=r"^energy: expected one of"):
        PendulumSwingUpEnv(energy="kinetic")
    with pytest.raises(ConfigurationError, match=r"^direction: expected \+1 or -1"):
        known_good_omega(0)
    env = PendulumSwingUpEnv()
    env.reset(seed=0)
    with pytest.raises(ShapeError, match=r"^action: expected 1 entries, got 2"):
        env.step(np.zeros(2))
    with pytest.raises(ValueRangeError, match=r"^action: expected finite"):
        env.step(np.array([np.nan]))
    for _ in range(pd.N_STEPS):
        env.step(np.zeros(1))
    with pytest.raises(ResetNeeded):
        env.step(np.zeros(1))
    epi = PendulumSwingUpEpisodicEnv()
    with pytest.raises(ShapeError, match=r"^omegas: expected shape \(N, 10\)"):
        epi.rollout_batch(np.zeros((3, 9)))
    with pytest.raises(ShapeError, match=r"^dtheta: expected the shape of theta"):
        phi2(np.zeros(3), np.zeros(4))


# ------------------------------------------------------------------ rendering
@ec.requires_osmesa
def test_rgb_array_render_under_osmesa() -> None:
    res = ec.run_pair_render_script(
        """
        from arl_envs.pendulum import (
            PendulumSwingUpEnv, PendulumSwingUpEpisodicEnv, known_good_omega)
        env, f0, epi, e0 = opened_pair(PendulumSwingUpEnv, PendulumSwingUpEpisodicEnv)
        e1 = stepped(epi, known_good_omega(1))  # upright
        # upright the other way round: the same picture, nearly
        e2 = stepped(epi, -known_good_omega(1))
        check_envs(env, epi, PendulumSwingUpEpisodicEnv(render_mode="rgb_array", fast=False))
        report_pair(f0, e0, e1, PendulumSwingUpEnv().render() is None, mirror=changed(e1, e2))
        """
    )
    # shape / dtype, not blank, no frame without a render mode, e1's shape / dtype and
    # the start pose before any step (start_equal): asserted by run_pair_render_script
    assert res["moved"] > 30  # hanging vs upright
    assert res["mirror"] < res["moved"]
