"""OutcomeWrapper / ActiveRewardWrapper / ActiveRewardVecEnvWrapper: records, rewards,
composition with Gymnasium and SB3 wrappers and vector envs."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from _learners import frozen_learner, live_learner
from gymnasium.utils.env_checker import check_env

from arl_wrappers import ActiveRewardWrapper, Episode, OutcomeWrapper
from arl_wrappers.errors import ConfigurationError, ShapeError
from arl_wrappers.outcomes import EpisodeLength, FinalGoalOffset, FinalObservation
from arl_wrappers.wrappers import ENV_REWARD_KEY, EPISODE_KEY, finished_episodes

HAS_ROBOTICS = importlib.util.find_spec("gymnasium_robotics") is not None


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # tiny networks on a shared 2-core machine run faster (and steadier) on one thread
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class GoalEnv(gym.Env):
    """A tiny goal-conditioned point env with Dict observations (for fast tests)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, horizon: int = 6) -> None:
        box = gym.spaces.Box(-10.0, 10.0, (2,), np.float64)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.horizon = horizon

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self.pos.copy(),
            "achieved_goal": self.pos.copy(),
            "desired_goal": self.goal.copy(),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, 2)
        self.goal = self.np_random.uniform(-1, 1, 2)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + 0.1 * np.asarray(action, np.float64), -10, 10)
        self.t += 1
        reward = -float(np.linalg.norm(self.pos - self.goal))
        return self._obs(), reward, False, self.t >= self.horizon, {"dist": -reward}


def run_episode(env: gym.Env, seed: int | None = None, policy=None):
    """Steps until the episode ends; returns the per-step tuples."""
    obs, _ = env.reset(seed=seed)
    steps = []
    done = False
    while not done:
        action = env.action_space.sample() if policy is None else policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        steps.append((obs, reward, terminated, truncated, info))
        done = terminated or truncated
    return steps


# ------------------------------------------------------------------ records
def test_episode_record_matches_the_trajectory():
    inner = gym.make("Pendulum-v1", max_episode_steps=12)
    env = OutcomeWrapper(gym.wrappers.RecordEpisodeStatistics(inner), FinalObservation(index=[0]))
    env.action_space.seed(0)
    steps = run_episode(env, seed=3)
    rewards = [r for _, r, *_ in steps]
    env_rewards = [info[ENV_REWARD_KEY] for *_, info in steps]
    assert rewards == [0.0] * 12  # the agent does not see the task reward
    assert all(EPISODE_KEY not in info for *_, info in steps[:-1])
    info = steps[-1][-1]
    ep = info[EPISODE_KEY]
    assert isinstance(ep, Episode)
    # the inner RecordEpisodeStatistics' key is untouched and agrees with our return
    assert info["episode"]["r"] == pytest.approx(ep.true_return)
    assert ep.true_return == pytest.approx(sum(env_rewards))
    assert ep.outcome.tolist() == [float(steps[-1][0][0])]
    assert ep.info == {"length": 12, "terminated": False, "truncated": True}
    traj = ep.trajectory
    assert len(traj.observations) == 13 and len(traj) == 12 and len(traj.infos) == 12
    np.testing.assert_array_equal(traj.observations[-1], steps[-1][0])
    assert traj.rewards == env_rewards
    assert ENV_REWARD_KEY not in traj.infos[0] and EPISODE_KEY not in traj.infos[-1]
    assert ep.replay.seed == 3 and ep.replay.env_id == "Pendulum-v1"
    assert len(ep.replay.actions) == 12
    pid, counter, rand = ep.episode_id.split("-")
    assert int(pid) > 0 and int(counter) >= 0 and len(rand) == 8


def test_env_reward_passthrough_and_keep_trajectory():
    env = OutcomeWrapper(
        gym.make("CartPole-v1"), EpisodeLength(), env_reward=True, keep_trajectory=False
    )
    env.action_space.seed(1)
    steps = run_episode(env, seed=1)
    assert [r for _, r, *_ in steps] == [1.0] * len(steps)
    ep = steps[-1][-1][EPISODE_KEY]
    assert ep.trajectory is None and ep.outcome.tolist() == [float(len(steps))]
    assert ep.info["terminated"] and ep.true_return == float(len(steps))


def test_replay_handle_reproduces_the_episode():
    env = OutcomeWrapper(gym.make("Reacher-v5"), FinalObservation(index=slice(8, 10)))
    env.action_space.seed(0)
    run_episode(env, seed=11)
    ep = run_episode(env)[-1][-1][EPISODE_KEY]  # an unseeded reset: the wrapper drew a seed
    assert ep.replay.seed is not None and ep.replay.seed != 11
    fresh = gym.make("Reacher-v5")
    obs, _ = fresh.reset(seed=ep.replay.seed)
    np.testing.assert_array_equal(obs, ep.trajectory.observations[0])
    np.testing.assert_array_equal(fresh.unwrapped.data.qpos, ep.replay.initial_state["qpos"])
    np.testing.assert_array_equal(fresh.unwrapped.data.qvel, ep.replay.initial_state["qvel"])
    for action in ep.replay.actions:
        obs, *_ = fresh.step(action)
    np.testing.assert_allclose(obs[8:10], ep.outcome)


def test_seeded_runs_are_deterministic():
    def outcomes(seed):
        env = OutcomeWrapper(gym.make("Pendulum-v1", max_episode_steps=5), FinalObservation())
        env.action_space.seed(seed)
        eps = [
            run_episode(env, seed=seed if i == 0 else None)[-1][-1][EPISODE_KEY] for i in range(3)
        ]
        return [e.replay.seed for e in eps], np.stack([e.outcome for e in eps])

    seeds_a, out_a = outcomes(5)
    seeds_b, out_b = outcomes(5)
    assert seeds_a == seeds_b and len(set(seeds_a)) == 3
    np.testing.assert_array_equal(out_a, out_b)
    assert outcomes(6)[0] != seeds_a


def test_ids_are_unique_and_nesting_is_refused():
    env = OutcomeWrapper(gym.make("CartPole-v1"), EpisodeLength())
    ids = {run_episode(env, seed=i)[-1][-1][EPISODE_KEY].episode_id for i in range(20)}
    assert len(ids) == 20
    with pytest.raises(ConfigurationError, match="already wrapped"):
        OutcomeWrapper(gym.wrappers.TimeLimit(env, 5), EpisodeLength())
    with pytest.raises(ConfigurationError, match="outcome_fn"):
        OutcomeWrapper(gym.make("CartPole-v1"), "final")  # type: ignore[arg-type]
    with pytest.raises(gym.error.ResetNeeded):
        OutcomeWrapper(gym.make("CartPole-v1"), EpisodeLength()).step(0)


def test_time_limit_inside_and_outside():
    inside = OutcomeWrapper(gym.wrappers.TimeLimit(GoalEnv(horizon=100), 4), FinalGoalOffset())
    ep = run_episode(inside, seed=0)[-1][-1][EPISODE_KEY]
    assert ep.info["truncated"] and ep.info["length"] == 4
    # a TimeLimit outside ends episodes the wrapper never sees: no record, counted as dropped
    outside = gym.wrappers.TimeLimit(OutcomeWrapper(GoalEnv(horizon=100), FinalGoalOffset()), 4)
    steps = run_episode(outside, seed=0)
    assert EPISODE_KEY not in steps[-1][-1]
    outside.reset()
    assert outside.get_wrapper_attr("n_dropped") == 1


def test_dict_observations_and_outcome_dim():
    env = OutcomeWrapper(GoalEnv(), FinalGoalOffset())
    assert env.outcome_dim == 2
    steps = run_episode(env, seed=2)
    final = steps[-1][0]
    ep = steps[-1][-1][EPISODE_KEY]
    np.testing.assert_allclose(ep.outcome, final["achieved_goal"] - final["desired_goal"])
    assert isinstance(ep.trajectory.observations[0], dict)
    assert env.outcome_dim == 2


@pytest.mark.parametrize(
    "make",
    [
        lambda: gym.make("Pendulum-v1"),
        lambda: gym.make("CartPole-v1"),
        lambda: gym.make("Reacher-v5"),
        lambda: GoalEnv(),
    ],
    ids=["Pendulum", "CartPole", "Reacher", "Dict-goal"],
)
@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version:UserWarning")
def test_check_env_with_a_frozen_model(make):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = make()
    fn = FinalGoalOffset() if isinstance(env, GoalEnv) else FinalObservation(index=[0, 1])
    check_env(OutcomeWrapper(env, fn), skip_render_check=True)
    wrapped = ActiveRewardWrapper(make(), fn, frozen_learner(2), auto_update=False)
    # re-created from its spec around the same learner (the close check calls make())
    check_env(wrapped, skip_render_check=True)
    sb3_check_env(wrapped, warn=False, skip_render_check=True)


# --------------------------------------------------------- ActiveRewardWrapper
def test_active_reward_wrapper_sparse_terminal_reward_and_updates():
    learner = live_learner(1)
    env = ActiveRewardWrapper(gym.make("CartPole-v1"), EpisodeLength(), learner, update_every=2)
    env.action_space.seed(0)
    for k in range(4):
        steps = run_episode(env, seed=k)
        rewards = [r for _, r, *_ in steps]
        assert rewards[:-1] == [0.0] * (len(steps) - 1)
        ep = steps[-1][-1][EPISODE_KEY]
        # the last reward is μ(o) of the model *after* an update the episode completed
        assert rewards[-1] == pytest.approx(float(learner.reward(ep.outcome[None])[0]))
        assert learner.iteration == (k + 1) // 2
        assert len(env.pending) == (k + 1) % 2
    assert learner.total_queries >= 1


def test_active_reward_wrapper_frozen_and_shape_check():
    learner = frozen_learner(2)
    env = ActiveRewardWrapper(
        gym.make("Pendulum-v1", max_episode_steps=5),
        FinalObservation(index=[0, 1]),
        learner,
        update_every=1,
        auto_update=False,
    )
    for _ in range(3):
        run_episode(env)
    assert learner.iteration == 0 and env.pending == []
    with pytest.raises(ShapeError, match="outcome_dim=2"):
        ActiveRewardWrapper(gym.make("Pendulum-v1"), FinalObservation(), learner)
    with pytest.raises(ConfigurationError, match="update_every"):
        ActiveRewardWrapper(
            gym.make("CartPole-v1"), EpisodeLength(), live_learner(1), update_every=0
        )


def test_record_episode_statistics_outside_sees_the_learned_reward():
    learner = frozen_learner(1)
    env = gym.wrappers.RecordEpisodeStatistics(
        ActiveRewardWrapper(gym.make("CartPole-v1"), EpisodeLength(), learner, auto_update=False)
    )
    info = run_episode(env, seed=0)[-1][-1]
    ep = info[EPISODE_KEY]
    assert info["episode"]["r"] == pytest.approx(float(learner.reward(ep.outcome[None])[0]))
    assert ep.true_return == info["episode"]["l"]  # CartPole: +1 per step


# ---------------------------------------------------------------- vector envs
def test_sync_vector_env_next_step_autoreset():
    learner = frozen_learner(2)
    fn = FinalObservation(index=[0, 1])
    venv = gym.vector.SyncVectorEnv(
        [
            lambda h=h: ActiveRewardWrapper(
                gym.make("Pendulum-v1", max_episode_steps=h), fn, learner, auto_update=False
            )
            for h in (3, 4)
        ]
    )
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    venv.reset(seed=0)
    seen: list[tuple[int, int]] = []
    prev_done = np.zeros(2, dtype=bool)
    for t in range(9):
        obs, rewards, terms, truncs, infos = venv.step(venv.action_space.sample())
        found = finished_episodes(infos)
        assert sorted(i for i, _ in found) == list(np.flatnonzero(truncs))
        for i, ep in found:
            seen.append((t, i))
            assert rewards[i] == pytest.approx(float(learner.reward(ep.outcome[None])[0]))
            np.testing.assert_allclose(ep.outcome, obs[i][:2])
        # NEXT_STEP: the step after an episode's end only resets that env (reward 0)
        for i in np.flatnonzero(prev_done):
            assert rewards[i] == 0.0 and i not in [j for j, _ in found]
        prev_done = np.logical_or(terms, truncs)
    # env 0: episodes of 3 steps + 1 reset step; env 1: 4 + 1
    assert seen == [(2, 0), (3, 1), (6, 0), (8, 1)]


def test_async_vector_env_ships_records_from_workers():
    fn = FinalObservation(index=[0, 1])
    venv = gym.vector.AsyncVectorEnv(
        [lambda: OutcomeWrapper(gym.make("Pendulum-v1", max_episode_steps=3), fn)] * 2
    )
    try:
        venv.reset(seed=0)
        found = []
        for _ in range(8):  # two episodes per worker (3 steps + a reset step each)
            obs, _, _, truncs, infos = venv.step(venv.action_space.sample())
            for i, ep in finished_episodes(infos):
                np.testing.assert_allclose(ep.outcome, obs[i][:2], rtol=1e-6)
                found.append((i, ep.episode_id))
        assert sorted(i for i, _ in found) == [0, 0, 1, 1]
        assert len({eid for _, eid in found}) == 4
        pids = {i: eid.split("-")[0] for i, eid in found}
        assert pids[0] != pids[1]
    finally:
        venv.close()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1", "Reacher-v5", "FetchReach-v4"])
def test_one_line_wrap_and_two_ppo_iterations(env_id):
    from stable_baselines3 import PPO

    if env_id == "FetchReach-v4":
        if not HAS_ROBOTICS:
            pytest.skip("gymnasium-robotics not installed")
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        fn, dim, policy = FinalGoalOffset(), 3, "MultiInputPolicy"
    else:
        fn, dim, policy = FinalObservation(index=[0, 1]), 2, "MlpPolicy"
    learner = live_learner(dim)
    env = ActiveRewardWrapper(gym.make(env_id, max_episode_steps=8), fn, learner, update_every=2)
    model = PPO(
        policy, env, n_steps=16, batch_size=16, n_epochs=1, seed=0, policy_kwargs={"net_arch": [16]}
    )
    model.learn(32)
    assert learner.iteration >= 2 and learner.total_queries >= 1
    # rewards only at episode ends (μ(o), plus SB3's bootstrap where truncated)
    buf = model.rollout_buffer
    ends = set(np.flatnonzero(buf.episode_starts[1:, 0]).tolist())
    if model._last_episode_starts[0]:
        ends.add(15)
    assert set(np.flatnonzero(buf.rewards[:, 0]).tolist()) <= ends and ends


def test_sb3_vec_env_wrapper_relabels_at_episode_ends():
    from stable_baselines3.common.env_util import make_vec_env

    from arl_wrappers.sb3 import ActiveRewardVecEnvWrapper

    learner = live_learner(2)
    venv = make_vec_env(
        "Pendulum-v1",
        n_envs=2,
        seed=0,
        env_kwargs={"max_episode_steps": 5},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"outcome_fn": FinalObservation(index=[0, 1])},
    )
    venv = ActiveRewardVecEnvWrapper(venv, learner, update_every=4)
    venv.reset()
    for _ in range(20):
        _, rewards, dones, infos = venv.step(np.zeros((2, 1), np.float32))
        assert rewards.dtype == np.float32
        for i in range(2):
            ep = infos[i].get(EPISODE_KEY)
            assert bool(dones[i]) == (ep is not None)
            expected = float(learner.reward(ep.outcome[None])[0]) if ep else 0.0
            assert rewards[i] == pytest.approx(expected, rel=1e-5, abs=1e-5)
            if ep:  # Monitor sits inside OutcomeWrapper: it records the true return
                assert infos[i]["episode"]["r"] == pytest.approx(ep.true_return, abs=1e-4)
    assert learner.iteration == 2  # 8 episodes, 4 per iteration
    venv.close()

    bare = ActiveRewardVecEnvWrapper(make_vec_env("CartPole-v1", n_envs=1), live_learner(1))
    bare.reset()
    with pytest.raises(ConfigurationError, match="OutcomeWrapper"):
        for _ in range(600):
            bare.step(np.zeros(1, dtype=np.int64))


def test_import_without_sb3():
    code = (
        "import sys; sys.modules['stable_baselines3'] = None\n"
        "import gymnasium as gym\n"
        "import arl_wrappers.wrappers as w\n"
        "from arl_wrappers.outcomes import EpisodeLength\n"
        "env = w.OutcomeWrapper(gym.make('CartPole-v1'), EpisodeLength()); env.reset(seed=0)\n"
        "from arl_wrappers.errors import DependencyNotInstalled\n"
        "import arl_wrappers\n"
        "try:\n"
        "    arl_wrappers.ActiveRewardVecEnvWrapper\n"
        "except DependencyNotInstalled as e:\n"
        "    print('missing:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "missing:" in out.stdout and "stable-baselines3" in out.stdout
