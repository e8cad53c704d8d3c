"""Adapter faults found by an audit: setups that lost or doubled the learned reward.

- ActiveRewardVecEnvWrapper above VecNormalize (off-policy stored the zeros);
- a callback on a replay buffer it did not record (rows it could not relabel);
- sub-envs of one in-process vector env counting ``update_every`` each;
- the callback beside ActiveRewardWrapper(auto_update=True) (every iteration twice);
- TorchRL ``relabel`` with a step model and episodes longer than a batch (``carry``).
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

import arl_wrappers as arl  # noqa: E402
from arl_wrappers import (  # noqa: E402
    ActiveRewardCallback,
    ActiveRewardVecEnvWrapper,
    ActiveRewardWrapper,
    OutcomeWrapper,
)
from arl_wrappers.acquisition import Random  # noqa: E402
from arl_wrappers.errors import ConfigurationError, ShapeError  # noqa: E402
from arl_wrappers.outcomes import EpisodeLength  # noqa: E402
from arl_wrappers.wrappers import STEP_KEY  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def oracle() -> arl.NoisyOracle:
    return arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0)


def pendulum_model() -> arl.StepRewardModel:
    """A step model fitted to hand-made Pendulum episodes (a reward with structure)."""
    rng = np.random.default_rng(0)
    episodes, ratings = [], []
    for length in (4, 7, 5, 9, 6, 8):
        th, dth, u = (
            rng.uniform(-np.pi, np.pi, length),
            rng.uniform(-8, 8, length),
            rng.uniform(-2, 2, length),
        )
        episodes.append(np.stack([np.cos(th), np.sin(th), dth, u], 1))
        ratings.append(float(np.sum(-(th**2 + 0.1 * dth**2))))
    model = arl.StepRewardModel(seed=0, n_restarts=1, max_iter=40)
    model.add(episodes, np.array(ratings))
    model.fit()
    return model


def pendulum_venv(n_envs: int = 1, steps: int = 10, **kwargs: Any):
    return make_vec_env(
        "Pendulum-v1",
        n_envs=n_envs,
        seed=0,
        env_kwargs={"max_episode_steps": steps},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"step_features": "flat", **kwargs},
    )


# ------------------------------------------------------------ VecNormalize order
def test_vec_wrapper_above_vecnormalize_is_refused_and_below_is_not():
    learner = arl.ActiveRewardLearner(pendulum_model(), oracle())
    venv = VecNormalize(pendulum_venv(), norm_reward=False)
    with pytest.raises(ConfigurationError, match=r"^venv: wraps a VecNormalize"):
        ActiveRewardVecEnvWrapper(venv, learner, auto_update=False)
    below = VecNormalize(
        ActiveRewardVecEnvWrapper(pendulum_venv(), learner, auto_update=False), norm_reward=False
    )
    model = SAC(
        "MlpPolicy",
        below,
        buffer_size=100,
        learning_starts=100,
        seed=0,
        policy_kwargs={"net_arch": [8]},
    )
    model.learn(20)
    stored = model.replay_buffer.rewards[:20, 0]
    assert np.all(stored != 0.0) and np.std(stored) > 0.01  # μ_f(ψ), not the env's zeros


# ------------------------------------------------------- replay rows it recorded
class _Probe(ActiveRewardCallback):
    """Keeps every row's ψ as the callback saw it (the reference for the stored rewards)."""

    psi: dict[int, np.ndarray]

    def _on_step(self) -> bool:
        self.psi[int(self.model.replay_buffer.pos)] = np.stack(
            [np.array(info[STEP_KEY]) for info in self.locals["infos"]]
        )
        return super()._on_step()


def _sac_learner():
    learner = arl.ActiveRewardLearner(
        pendulum_model(),
        oracle(),
        acquisition=Random(threshold=None, seed=0),
        sparse=False,
        max_queries_per_iteration=1,
    )
    model = SAC(
        "MlpPolicy",
        pendulum_venv(),
        buffer_size=1000,
        learning_starts=1000,
        seed=0,
        policy_kwargs={"net_arch": [8]},
    )
    return learner, model


def test_a_callback_on_a_replay_buffer_it_did_not_record_is_refused():
    learner, model = _sac_learner()
    first = _Probe(learner, refit_every=2)
    first.psi = {}
    model.learn(60, callback=first)
    before = model.replay_buffer.rewards.copy()
    second = _Probe(learner, refit_every=2)
    second.psi = {}
    with pytest.raises(
        ConfigurationError, match=r"^model: its replay buffer already holds 60 transitions"
    ):
        model.learn(60, callback=second, reset_num_timesteps=False)
    np.testing.assert_array_equal(model.replay_buffer.rewards, before)  # nothing written
    # the same callback on another model (its step count belongs to the first) is refused too
    _, other = _sac_learner()
    # (the message once said the empty buffer "already holds 0 transitions" and advised
    # model.replay_buffer.reset(), which changed nothing)
    with pytest.raises(
        ConfigurationError,
        match=r"^model: this ActiveRewardCallback already relabels another replay buffer.*"
        r"create a new ActiveRewardCallback\(learner\)",
    ):
        other.learn(10, callback=first)


def test_the_same_callback_over_two_learns_relabels_every_row():
    learner, model = _sac_learner()
    probe = _Probe(learner, refit_every=2)
    probe.psi = {}
    model.learn(60, callback=probe)
    model.learn(60, callback=probe, reset_num_timesteps=False)
    assert learner.iteration == 6  # 12 episodes of 10 steps, two per iteration
    rows = sorted(probe.psi)
    assert rows == list(range(120))
    psi = np.stack([probe.psi[r] for r in rows])
    expect = learner.step_reward(psi.reshape(-1, 4)).reshape(120, 1)
    expect[np.arange(9, 120, 10), 0] += learner.model.episode_offset
    np.testing.assert_allclose(model.replay_buffer.rewards[:120], expect, rtol=1e-6, atol=1e-6)
    assert np.std(expect) > 0.1


# ------------------------------------------------ one iteration per shared learner
class _Counting(arl.ActiveRewardLearner):
    calls: list[int]

    def update(self, episodes, policy_update=None):  # type: ignore[override]
        self.calls.append(len(episodes))
        return super().update(episodes, policy_update=policy_update)


def _counting_learner() -> _Counting:
    learner = _Counting(
        arl.GPRewardModel(1, seed=0, n_restarts=1, max_iter=20), oracle(), max_queries=0
    )
    learner.calls = []
    return learner


def test_sync_vector_sub_envs_share_one_iteration_in_progress():
    learner = _counting_learner()

    def make() -> gym.Env:
        return ActiveRewardWrapper(
            gym.make("CartPole-v1"), EpisodeLength(), learner, update_every=6
        )

    venv = gym.vector.SyncVectorEnv([make] * 4)
    venv.reset(seed=0)
    venv.action_space.seed(0)
    finished = 0
    for _ in range(200):
        _, _, terminated, truncated, _ = venv.step(venv.action_space.sample())
        finished += int(np.count_nonzero(terminated | truncated))
    venv.close()
    assert finished >= 24
    # every 6 episodes finished across the four sub-envs, one update of 6
    assert learner.calls == [6] * (finished // 6)
    assert learner.iteration == finished // 6
    assert (
        len(venv.envs[0].pending) == finished % 6 and venv.envs[0].pending is venv.envs[3].pending
    )


def test_dummy_vec_env_sub_envs_share_one_iteration_in_progress():
    learner = _counting_learner()
    venv = make_vec_env(
        "CartPole-v1",
        n_envs=3,
        seed=0,
        wrapper_class=ActiveRewardWrapper,
        wrapper_kwargs={"outcome_fn": EpisodeLength(), "learner": learner, "update_every": 5},
    )
    venv.action_space.seed(0)
    venv.reset()
    finished = 0
    for _ in range(100):
        _, _, dones, _ = venv.step(np.array([venv.action_space.sample() for _ in range(3)]))
        finished += int(np.count_nonzero(dones))
    assert finished >= 10 and learner.calls == [5] * (finished // 5)


def _small_ppo(wrapper_kwargs: dict[str, Any]) -> PPO:
    """PPO (rollouts of 2 x 16 steps) on two CartPole sub-envs in ActiveRewardWrapper."""
    venv = make_vec_env(
        "CartPole-v1",
        n_envs=2,
        seed=0,
        wrapper_class=ActiveRewardWrapper,
        wrapper_kwargs=wrapper_kwargs,
    )
    return PPO(
        "MlpPolicy",
        venv,
        n_steps=16,
        batch_size=16,
        n_epochs=1,
        seed=0,
        policy_kwargs={"net_arch": [8]},
    )


def test_callback_refuses_sub_envs_that_update_themselves():
    learner = arl.ActiveRewardLearner(arl.GPRewardModel(1, seed=0), oracle())
    kwargs = {"outcome_fn": EpisodeLength(), "learner": learner, "update_every": 2}
    ppo = _small_ppo(kwargs)
    with pytest.raises(
        ConfigurationError, match=r"^env: its sub-envs are ActiveRewardWrapper\(auto_update=True\)"
    ):
        ppo.learn(32, callback=ActiveRewardCallback(learner))
    assert learner.iteration == 0
    ppo = _small_ppo({**kwargs, "auto_update": False})
    ppo.learn(64, callback=ActiveRewardCallback(learner))
    assert learner.iteration == 2  # one per rollout of 2 x 16 steps, none from the envs


def test_step_features_of_another_length_name_step_features_at_the_first_step():
    learner = arl.ActiveRewardLearner(arl.StepRewardModel(step_dim=4, seed=0), oracle())
    env = ActiveRewardWrapper(
        gym.make("Pendulum-v1"), learner=learner, step_features=lambda o, a, n: o
    )
    assert env.step_dim == 4
    env.reset(seed=0)
    with pytest.raises(ShapeError, match=r"^step_features: .* returned 3 entries, expected 4"):
        env.step(np.zeros(1, np.float32))


# ------------------------------------------------------------- TorchRL carry
torchrl = pytest.importorskip("torchrl")


def _collect(frames_per_batch: int, total: int) -> list[Any]:
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, TransformedEnv

    from arl_wrappers.torchrl import ActiveRewardTransform

    torch.manual_seed(0)
    env = TransformedEnv(
        GymEnv("Pendulum-v1", max_episode_steps=20), ActiveRewardTransform(step_features=True)
    )
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=total)
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    return batches


def _frozen_step_learner() -> arl.ActiveRewardLearner:
    model = pendulum_model()
    return arl.ActiveRewardLearner(model, oracle(), max_queries=0, refit=False)


@pytest.mark.parametrize("traj_ids", [True, False], ids=["traj-ids", "rows"])
def test_relabel_carry_hands_episodes_longer_than_a_batch_over_whole(traj_ids):
    from arl_wrappers.torchrl import relabel

    batches = _collect(7, 140)  # 7 episodes of 20 steps, none inside one batch
    every = np.concatenate([b["next", "arl_step"].numpy() for b in batches])
    if not traj_ids:
        for b in batches:
            del b["collector"]
    learner = _frozen_step_learner()
    carry: dict[Any, np.ndarray] = {}
    episodes, rewards = [], []
    for b in batches:
        result = relabel(b, learner, carry=carry, update=False)
        assert result.partial == 0
        episodes += result.episodes
        rewards += result.rewards.tolist()
    assert len(episodes) == 7 and carry == {}
    for j, episode in enumerate(episodes):
        np.testing.assert_array_equal(episode.steps, every[20 * j : 20 * (j + 1)])
        # the whole episode's rewards under the current model (offset included)
        expect = float(np.sum(learner.step_reward(episode.steps))) + learner.model.episode_offset
        assert rewards[j] == pytest.approx(expect, rel=1e-9, abs=1e-9)
        assert rewards[j] == pytest.approx(
            float(learner.model.mean(episode.steps[None])[0]), abs=1e-6
        )


def test_relabel_without_carry_warns_and_counts_the_split_episodes():
    from arl_wrappers.torchrl import relabel

    learner = _frozen_step_learner()
    partial = handed = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for b in _collect(7, 140):
            result = relabel(b, learner, update=False)
            partial, handed = partial + result.partial, handed + len(result.episodes)
    assert (partial, handed) == (7, 0)
    assert any("carry={}" in str(w.message) for w in caught)
    with pytest.raises(ConfigurationError, match=r"^carry: expected None or a dict"):
        relabel(_collect(7, 7)[0], learner, carry=[])


# ------------------------------------------------ a copy of the learner elsewhere
def _true_return(episode: Any) -> float:
    return float(episode.true_return)


def _wrap_here(learner: arl.ActiveRewardLearner) -> list[str]:
    """Build an ActiveRewardWrapper around ``learner`` in this process: the warnings."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ActiveRewardWrapper(gym.make("CartPole-v1"), EpisodeLength(), learner)
    return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


def test_a_wrapper_in_another_process_than_its_learner_warns():
    import multiprocessing

    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(1, seed=0), arl.NoisyOracle(_true_return, noise_std=1.0, seed=0)
    )
    assert _wrap_here(learner) == []  # the trainer's own process: no warning
    # what a SubprocVecEnv/AsyncVectorEnv worker does: unpickle a copy, wrap an env
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        messages = pool.apply(_wrap_here, (learner,))
    assert len(messages) == 1
    assert messages[0].startswith("learner: this ActiveRewardWrapper runs in process ")
    assert f"its learner was built in process {os.getpid()}: it holds a copy" in messages[0]
