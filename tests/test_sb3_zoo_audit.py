"""SB3 set-ups the callback cannot serve are refused before anything is asked: HER
(also a subclass of its buffer, and through the wrappers' ``compute_reward``), the
callback inside an event callback, a recurrent policy's bootstrap, and off-policy
sub-envs that pass their own reward through."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from _learners import frozen_learner
from gymnasium import spaces

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.callbacks import EveryNTimesteps  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402
from stable_baselines3.her import HerReplayBuffer  # noqa: E402

import arl_wrappers as arl  # noqa: E402
from arl_wrappers.errors import ConfigurationError  # noqa: E402
from arl_wrappers.outcomes import FinalObservation  # noqa: E402
from arl_wrappers.sb3 import ActiveRewardVecEnvWrapper  # noqa: E402


class _PointGoal(gym.Env):
    """A 2-D point reaching a goal; sparse task reward -(distance > 0.3)."""

    def __init__(self) -> None:
        box = spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.observation_space = spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _obs(self) -> dict:
        return {
            "observation": self.p.copy(),
            "achieved_goal": self.p.copy(),
            "desired_goal": self.g,
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self.g = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs(), {}

    def compute_reward(self, achieved_goal, desired_goal, info):
        d = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(d > 0.3).astype(np.float32)

    def step(self, action):
        self.p = np.clip(self.p + 0.2 * np.asarray(action, np.float32), -2, 2).astype(np.float32)
        return self._obs(), float(self.compute_reward(self.p, self.g, {})), False, False, {}


def _goal_env() -> gym.Env:
    return gym.wrappers.TimeLimit(_PointGoal(), 9)


_HER = {"n_sampled_goal": 4, "goal_selection_strategy": "future"}
_OUTCOME = FinalObservation(key="achieved_goal")


def _sac_her(env, buffer_class=HerReplayBuffer) -> SAC:
    return SAC(
        "MultiInputPolicy",
        env,
        replay_buffer_class=buffer_class,
        replay_buffer_kwargs=_HER,
        learning_starts=10,
        batch_size=8,
        seed=0,
        policy_kwargs={"net_arch": [8]},
    )


def test_her_is_refused_through_either_wrapper_and_as_a_subclass():
    """HER's virtual transitions carried the goal env's -1/0 on 200 of 200 samples, the
    learned reward on none; a HerReplayBuffer subclass passed the callback's check."""
    learner = frozen_learner(2)
    wrapped = DummyVecEnv([lambda: arl.ActiveRewardWrapper(_goal_env(), _OUTCOME, learner)])
    with pytest.raises(ConfigurationError, match=r"^env: compute_reward would give the goal"):
        _sac_her(wrapped).learn(40)
    sub_envs = DummyVecEnv([lambda: arl.OutcomeWrapper(_goal_env(), _OUTCOME)])
    vec = ActiveRewardVecEnvWrapper(sub_envs, learner)
    with pytest.raises(ConfigurationError, match=r"^env: compute_reward would give the goal"):
        _sac_her(vec).learn(40)

    class MyHer(HerReplayBuffer):
        pass

    plain = DummyVecEnv([lambda: arl.OutcomeWrapper(_goal_env(), _OUTCOME)])
    calls = []
    learner.update = lambda *a, **k: calls.append(a) or []  # type: ignore[method-assign]
    with pytest.raises(ConfigurationError, match=r"^model: .* got MyHer \(HER recomputes"):
        _sac_her(plain, MyHer).learn(20, callback=arl.ActiveRewardCallback(learner))
    assert calls == []


def _pendulum(**kwargs) -> DummyVecEnv:
    return make_vec_env(
        "Pendulum-v1",
        n_envs=1,
        seed=0,
        wrapper_class=arl.OutcomeWrapper,
        wrapper_kwargs={"outcome_fn": FinalObservation(index=slice(0, 2)), **kwargs},
        env_kwargs={"max_episode_steps": 8},
    )


def test_the_callback_inside_an_event_callback_is_refused():
    """Inside EveryNTimesteps it saw 4 of 16 episode ends and never ran the learner."""
    model = PPO("MlpPolicy", _pendulum(), n_steps=16, batch_size=16, seed=0)
    inner = arl.ActiveRewardCallback(frozen_learner(2))
    with pytest.raises(ConfigurationError, match=r"^callback: .* inside EveryNTimesteps"):
        model.learn(16, callback=EveryNTimesteps(4, inner))


class _RecurrentLike(ActorCriticPolicy):
    """A policy whose values need more than the observation, as RecurrentPPO's do."""

    def predict_values(self, obs, lstm_states=None, episode_starts=None):  # type: ignore[override]
        return super().predict_values(obs)


def test_a_recurrent_policy_needs_bootstrap_truncated_false():
    """RecurrentPPO crashed (TypeError naming nothing) at the first truncated episode,
    after the learner had asked its questions."""
    model = PPO(_RecurrentLike, _pendulum(), n_steps=16, batch_size=16, seed=0)
    learner = frozen_learner(2)
    with pytest.raises(ConfigurationError, match=r"^bootstrap_truncated: _RecurrentLike"):
        model.learn(16, callback=arl.ActiveRewardCallback(learner))
    model.learn(16, callback=arl.ActiveRewardCallback(learner, bootstrap_truncated=False))
    assert np.all(np.isfinite(model.rollout_buffer.rewards))


def test_off_policy_sub_envs_passing_their_reward_through_are_refused():
    """SAC's buffer kept Pendulum's task reward in 16 of 16 rows between episode ends
    (PPO's held 0 there)."""
    model = SAC("MlpPolicy", _pendulum(env_reward=True), learning_starts=4, seed=0)
    with pytest.raises(ConfigurationError, match=r"^env: its sub-envs pass their own reward"):
        model.learn(16, callback=arl.ActiveRewardCallback(frozen_learner(2)))
    on_policy = PPO("MlpPolicy", _pendulum(env_reward=True), n_steps=16, batch_size=16, seed=0)
    on_policy.learn(16, callback=arl.ActiveRewardCallback(frozen_learner(2)))
    rewards = on_policy.rollout_buffer.rewards[:, 0]
    between = np.ones(16, dtype=bool)
    between[[7, 15]] = False  # the two 8-step episodes' last steps
    assert np.all(rewards[between] == 0.0) and np.all(rewards[~between] != 0.0)
