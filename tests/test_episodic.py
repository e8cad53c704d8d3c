"""EpisodicDMPEnv: step-based env + DMP -> one-step episodic env.

Tested on a tiny pure-python position-tracking env (results computable by hand) and on
the five-link MuJoCo step env (the manual step loop must give the same outcome).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from arl_wrappers.episode import Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.dmp import DMP
from arl_wrappers.policy_search.episodic import EpisodicDMPEnv

N_DIMS, N_BASIS, HORIZON = 2, 4, 20
DT = 0.05  # DMP: T = 1 s, dt = 0.05 s -> 20 steps


class ToyTracker(gym.Env):
    """A point that moves a fraction ``alpha`` of the way to the commanded position.

    ``x <- x + alpha (a - x)``; reward per step ``-|x - goal|_1``; the episode ends after
    ``horizon`` steps (``terminated``) with ``info["outcome"] = x``. ``reset`` puts ``x``
    at ``start + noise * U(-1, 1)`` and draws ``goal ~ U(-1, 1)^2`` from ``np_random``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        alpha: float = 0.5,
        horizon: int = HORIZON,
        noise: float = 0.0,
        end_early: int | None = None,
        never_end: bool = False,
    ) -> None:
        self.alpha, self.horizon, self.noise = alpha, horizon, noise
        self.end_early, self.never_end = end_early, never_end
        self.action_space = spaces.Box(-5.0, 5.0, shape=(N_DIMS,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(N_DIMS,), dtype=np.float64)
        self.x = np.zeros(N_DIMS)
        self.goal = np.zeros(N_DIMS)
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.x = self.noise * self.np_random.uniform(-1.0, 1.0, N_DIMS)
        self.goal = self.np_random.uniform(-1.0, 1.0, N_DIMS)
        self.t = 0
        return self.x.copy(), {"goal": self.goal.copy()}

    def step(self, action: Any):
        self.x = self.x + self.alpha * (np.asarray(action, dtype=np.float64) - self.x)
        self.t += 1
        reward = -float(np.abs(self.x - self.goal).sum())
        end = self.end_early if self.end_early is not None else self.horizon
        done = (not self.never_end) and self.t >= end
        info = {"outcome": self.x.copy(), "t": self.t} if done else {"t": self.t}
        return self.x.copy(), reward, done, False, info


def make_dmp() -> DMP:
    return DMP(n_dims=N_DIMS, n_basis=N_BASIS, duration=1.0, dt=DT)


def hand_rollout(omega: np.ndarray, alpha: float, goal: np.ndarray, x0: np.ndarray):
    """The toy recursion fed with DMP positions y(t_1) .. y(t_n): (final x, summed reward)."""
    pos, _, _ = make_dmp().rollout(omega[None])
    x, total = x0.copy(), 0.0
    for a in pos[0, 1:]:
        x = x + alpha * (a - x)
        total += -float(np.abs(x - goal).sum())
    return x, total


def test_outcome_and_return_match_hand_computed_recursion() -> None:
    env = EpisodicDMPEnv(ToyTracker(alpha=0.5), make_dmp())
    omega = np.random.default_rng(0).normal(0.0, 1.0, env.n_params)
    obs, info0 = env.reset(seed=3)
    goal = env.step_env.goal.copy()
    obs1, reward, terminated, truncated, info = env.step(omega)
    x_ref, r_ref = hand_rollout(omega, 0.5, goal, np.zeros(N_DIMS))
    np.testing.assert_allclose(info["outcome"], x_ref, rtol=0, atol=1e-12)
    assert reward == pytest.approx(r_ref, abs=1e-12)
    assert info["return"] == reward
    assert info["n_steps"] == HORIZON
    assert info["t"] == HORIZON  # the final inner info's other keys are passed through
    assert info["inner_seed"] == info0["inner_seed"]
    assert terminated is True and truncated is False
    np.testing.assert_array_equal(obs, np.zeros(1))
    np.testing.assert_array_equal(obs1, np.zeros(1))
    assert isinstance(reward, float)


def test_perfect_tracker_ends_at_the_dmp_final_position() -> None:
    env = EpisodicDMPEnv(ToyTracker(alpha=1.0), make_dmp())
    omega = np.random.default_rng(1).normal(0.0, 2.0, env.n_params)
    env.reset(seed=0)
    _, _, _, _, info = env.step(omega)
    pos, _, _ = make_dmp().rollout(omega[None])
    np.testing.assert_array_equal(info["outcome"], pos[0, -1])
    # the DMP's weights are attractor offsets: the final position is not the goal (0)
    assert np.abs(info["outcome"]).max() > 0.1


def test_recorded_trajectory_holds_dmp_targets() -> None:
    env = EpisodicDMPEnv(ToyTracker(alpha=0.3), make_dmp(), record_trajectory=True)
    omega = np.random.default_rng(2).normal(0.0, 1.0, env.n_params)
    env.reset(seed=1)
    _, reward, _, _, info = env.step(omega)
    traj = info["trajectory"]
    assert isinstance(traj, Trajectory)
    assert len(traj) == HORIZON and len(traj.observations) == HORIZON + 1
    assert len(traj.rewards) == HORIZON and len(traj.infos) == HORIZON
    pos, _, _ = make_dmp().rollout(omega[None])
    np.testing.assert_array_equal(np.stack(traj.actions), pos[0, 1:])
    assert sum(traj.rewards) == pytest.approx(reward, abs=1e-12)
    np.testing.assert_array_equal(traj.observations[-1], info["outcome"])


def test_seeding_is_deterministic_and_replayable() -> None:
    """Same seed -> same rollouts; the reported inner seed + actions replay the episode."""
    omegas = np.random.default_rng(5).normal(0.0, 1.0, (3, N_DIMS * N_BASIS))

    def run(seed: int) -> tuple[list[np.ndarray], list[float], list[int]]:
        env = EpisodicDMPEnv(ToyTracker(noise=0.5), make_dmp())
        env.reset(seed=seed)
        outs, rews, seeds = [], [], []
        for w in omegas:  # consecutive steps without reset: each draws a fresh inner reset
            _, r, _, _, info = env.step(w)
            outs.append(info["outcome"])
            rews.append(r)
            seeds.append(info["inner_seed"])
        return outs, rews, seeds

    a, b, c = run(7), run(7), run(8)
    for x, y in zip(a[0], b[0], strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[1] == b[1] and a[2] == b[2]
    assert len(set(a[2])) == 3  # a new inner reset per step
    assert a[2] != c[2]  # another seed: other inner resets (start and goal) ...
    assert abs(a[1][0] - c[1][0]) > 1e-3  # ... and so another return

    # replay the second rollout from its inner seed and the DMP targets
    toy = ToyTracker(noise=0.5)
    toy.reset(seed=a[2][1])
    pos, _, _ = make_dmp().rollout(omegas[1][None])
    total = 0.0
    for act in pos[0, 1:]:
        _, r, *_ = toy.step(act)
        total += r
    np.testing.assert_array_equal(toy.x, a[0][1])
    assert total == pytest.approx(a[1][1], abs=1e-12)


def test_rollout_batch_equals_steps() -> None:
    omegas = np.random.default_rng(6).normal(0.0, 1.0, (4, N_DIMS * N_BASIS))
    env1 = EpisodicDMPEnv(ToyTracker(noise=0.2), make_dmp())
    env2 = EpisodicDMPEnv(ToyTracker(noise=0.2), make_dmp())
    env1.reset(seed=11)
    env2.reset(seed=11)
    batch = env1.rollout_batch(omegas)
    assert batch["outcomes"].shape == (4, N_DIMS) and batch["rewards"].shape == (4,)
    for i, w in enumerate(omegas):
        _, r, _, _, info = env2.step(w)
        np.testing.assert_array_equal(batch["outcomes"][i], info["outcome"])
        assert batch["rewards"][i] == r


def test_context_fn_shows_the_reset_that_the_step_uses() -> None:
    env = EpisodicDMPEnv(
        ToyTracker(alpha=1.0), make_dmp(), context_fn=lambda obs, info: info["goal"]
    )
    assert env.observation_space.shape == (N_DIMS,)
    omega = np.zeros(env.n_params)
    for seed in (0, 1):
        ctx, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(ctx, env.step_env.goal)
        _, reward, _, _, _ = env.step(omega)
        # alpha = 1 and omega = 0: x follows the DMP, which stays at 0
        assert reward == pytest.approx(-HORIZON * float(np.abs(ctx).sum()), abs=1e-12)


def test_inner_episode_ending_early_and_never() -> None:
    env = EpisodicDMPEnv(ToyTracker(end_early=7), make_dmp())
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(env.n_params))
    assert info["n_steps"] == 7 and info["t"] == 7
    env = EpisodicDMPEnv(ToyTracker(never_end=True), make_dmp())
    env.reset(seed=0)
    with pytest.raises(ConfigurationError, match=r"step_env: .*did not end .*'outcome'"):
        env.step(np.zeros(env.n_params))


def test_bad_inputs_raise_errors_naming_the_argument() -> None:
    env = EpisodicDMPEnv(ToyTracker(), make_dmp())
    env.reset(seed=0)
    n = env.n_params
    with pytest.raises(ShapeError, match=r"^action: expected 8 entries, got 7"):
        env.step(np.zeros(n - 1))
    with pytest.raises(ShapeError, match=r"^action: "):
        env.step(np.zeros((2, n)))
    bad = np.zeros(n)
    bad[3] = np.nan
    with pytest.raises(ValueRangeError, match=r"^action: expected finite values"):
        env.step(bad)
    with pytest.raises(ShapeError, match=r"^omegas: expected shape \(N, 8\)"):
        env.rollout_batch(np.zeros((3, n + 1)))
    with pytest.raises(ValueRangeError, match=r"^omegas: expected finite"):
        env.rollout_batch(np.full((2, n), np.inf))
    with pytest.raises(ConfigurationError, match=r"^step_env: expected an action space Box"):
        EpisodicDMPEnv(ToyTracker(), DMP(n_dims=3, n_basis=4))
    with pytest.raises(ConfigurationError, match=r"^dmp: expected a DMP"):
        EpisodicDMPEnv(ToyTracker(), "dmp")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match=r"^step_env: expected a gymnasium.Env"):
        EpisodicDMPEnv(object(), make_dmp())  # type: ignore[arg-type]
    with pytest.raises(ValueRangeError, match=r"^action_bound: "):
        EpisodicDMPEnv(ToyTracker(), make_dmp(), action_bound=-1.0)


def test_check_env_on_toy() -> None:
    env = EpisodicDMPEnv(ToyTracker(noise=0.3), make_dmp())
    check_env(env, skip_render_check=True)
    assert env.action_space.shape == (N_DIMS * N_BASIS,)
    assert env.action_space.dtype == np.float64


def test_generic_adapter_on_five_link_matches_a_manual_step_loop() -> None:
    from arl_envs.five_link import FiveLinkReachEnv
    from arl_envs.five_link import make_dmp as five_link_dmp

    dmp = five_link_dmp()
    env = EpisodicDMPEnv(FiveLinkReachEnv(), dmp)
    omega = np.random.default_rng(9).normal(0.0, 1.0, dmp.n_params)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(omega)

    manual = FiveLinkReachEnv()
    manual.reset(seed=0)
    pos, _, _ = dmp.rollout(omega[None])
    for k, a in enumerate(pos[0, 1:]):
        _, r, terminated, _, minfo = manual.step(a)
        assert terminated == (k == dmp.n_steps - 1)
    np.testing.assert_array_equal(info["outcome"], minfo["outcome"])
    assert reward == r == info["true_reward"]
    assert info["n_steps"] == 100
