"""Gymnasium/SB3 interop: learner copies in workers, wrappers outside the recorder, two
iteration loops, evaluation envs, stopping and continuing SAC, deep copies."""

from __future__ import annotations

import copy
import multiprocessing
import os
import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from _learners import frozen_learner
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import CallbackList, EvalCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecCheckNan

import arl_wrappers as arl
from arl_wrappers import ActiveRewardCallback, ActiveRewardWrapper, OutcomeWrapper
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.outcomes import FinalObservation
from arl_wrappers.sb3 import ActiveRewardVecEnvWrapper
from arl_wrappers.wrappers import EPISODE_KEY

FO = FinalObservation(index=[0, 2])
COPY_WARNING = "learner: this ActiveRewardWrapper runs in process "
DROP_WARNING = r"episodes were abandoned by reset\(\) before their end"


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny GPs on a busy 2-core machine


def _true_return(episode: Any) -> float:
    return float(episode.true_return)


def querying_learner(dim: int = 2, **kwargs: Any) -> arl.ActiveRewardLearner:
    """A learner that rates every episode it is handed (random acquisition: fast)."""
    kwargs.setdefault("acquisition", "random")
    model = kwargs.pop("model", None) or arl.GPRewardModel(dim, n_restarts=1, max_iter=50)
    oracle = arl.NoisyOracle(_true_return, noise_std=1.0, seed=0)
    return arl.ActiveRewardLearner(model, oracle, **kwargs)


def spy_updates(learner: arl.ActiveRewardLearner) -> list[str]:
    """Record the ids of the episodes handed to ``learner.update`` (in call order)."""
    handed: list[str] = []
    update = learner.update

    def counting(episodes: list[arl.Episode], policy_update: Any = None) -> Any:
        handed.extend(ep.episode_id for ep in episodes)
        return update(episodes, policy_update=policy_update)

    learner.update = counting  # type: ignore[method-assign]
    return handed


def small() -> dict[str, Any]:
    """Tiny networks (a fresh dict each time: SB3 adds keys to policy_kwargs)."""
    return {"net_arch": [16]}


# ------------------------------------------- 1. a learner copied into another process
#: the env a forked worker inherits (not pickled): set before the pool forks
_FORKED: ActiveRewardWrapper | None = None


def _reset_in_worker(payload: bytes | None) -> tuple[int, list[str]]:
    """In a worker: unpickle ``payload`` (or take the forked env), reset twice, step."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = pickle.loads(payload) if payload is not None else _FORKED
        assert env is not None
        env.reset(seed=0)
        env.step(0)
        env.reset()
    return os.getpid(), [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


def test_a_wrapper_copied_into_a_worker_warns_once_at_its_first_reset():
    global _FORKED
    learner = querying_learner()  # picklable (a module-level rating function)
    env = ActiveRewardWrapper(gym.make("CartPole-v1"), FO, learner, auto_update=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env.reset(seed=0)  # the learner's own process: no warning
        pickle.loads(pickle.dumps(env)).reset(seed=0)  # a copy, but in this process
    assert [w for w in caught if COPY_WARNING in str(w.message)] == []
    _FORKED = env
    try:  # fork: what AsyncVectorEnv does by default; pickling: SubprocVecEnv, spawn
        with multiprocessing.get_context("fork").Pool(1) as pool:
            forked = pool.apply_async(_reset_in_worker, (None,)).get(timeout=60)
            unpickled = pool.apply_async(_reset_in_worker, (pickle.dumps(env),)).get(timeout=60)
    finally:
        _FORKED = None
    for pid, messages in (forked, unpickled):
        assert pid != os.getpid()
        assert len(messages) == 1  # once per wrapper, not at every reset
        assert messages[0].startswith(f"{COPY_WARNING}{pid}, but its learner was built in ")
        assert f"built in process {os.getpid()}: it holds a copy" in messages[0]


# ----------------------------------------- 2. a wrapper outside that ends the episodes
@pytest.mark.parametrize("kind", ["ActiveRewardWrapper", "OutcomeWrapper"])
def test_a_time_limit_outside_the_wrapper_warns_once(kind: str):
    base = gym.make("Pendulum-v1")
    if kind == "ActiveRewardWrapper":
        inner: Any = ActiveRewardWrapper(base, FO, frozen_learner(2), update_every=2)
    else:
        inner = OutcomeWrapper(base, FO)
    env = TimeLimit(inner, max_episode_steps=20)
    env.reset(seed=0)
    env.action_space.seed(0)
    with pytest.warns(UserWarning, match=DROP_WARNING) as caught:
        for _ in range(300):  # 15 episodes that end outside the wrapper
            *_, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
    drops = [w for w in caught if "abandoned by reset()" in str(w.message)]
    assert len(drops) == 1
    message = str(drops[0].message)
    assert message.startswith(
        f"env: 10 episodes were abandoned by reset() before their end and "
        f"none has ended through this {kind}"
    )
    assert "put time limits and other wrappers that end episodes inside" in message
    assert (inner.n_episodes, inner.n_dropped) == (0, 15)


def test_early_resets_and_check_env_do_not_warn():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(OutcomeWrapper(gym.make("CartPole-v1"), FO), skip_render_check=True)
        env = OutcomeWrapper(gym.make("Pendulum-v1", max_episode_steps=10), FO)
        env.reset(seed=0)
        for _ in range(9):  # 9 abandoned episodes: below the rule
            env.step(env.action_space.sample())
            env.reset()
        for _ in range(10):  # an episode ends through the wrapper
            env.step(env.action_space.sample())
        env.reset()
        for _ in range(20):  # from now on, abandoning episodes is the user's business
            env.step(env.action_space.sample())
            env.reset()
    assert (env.n_episodes, env.n_dropped) == (1, 29)
    assert [str(w.message) for w in caught if "abandoned by reset()" in str(w.message)] == []


# --------------------------------------- 3. two iteration loops on the same learner
def test_callback_refuses_an_auto_updating_vec_env_wrapper():
    learner = querying_learner(max_queries_per_iteration=1)
    handed = spy_updates(learner)

    def venv() -> Any:
        return make_vec_env(
            "CartPole-v1",
            n_envs=2,
            seed=0,
            wrapper_class=OutcomeWrapper,
            wrapper_kwargs={"outcome_fn": FO},
        )

    for wrapped in (
        ActiveRewardVecEnvWrapper(venv(), learner, update_every=4),
        VecCheckNan(ActiveRewardVecEnvWrapper(venv(), learner, update_every=4)),  # deeper
    ):
        model = PPO("MlpPolicy", wrapped, n_steps=32, batch_size=64, n_epochs=1, seed=0)
        with pytest.raises(
            ConfigurationError,
            match=r"^env: is wrapped in ActiveRewardVecEnvWrapper\(auto_update=True\).*"
            r"every iteration would run twice; give it auto_update=False",
        ):
            model.learn(64, callback=ActiveRewardCallback(learner))
    assert handed == [] and learner.iteration == 0
    # auto_update=False: the wrapper only reads the model, the callback iterates
    wrapped = ActiveRewardVecEnvWrapper(venv(), learner, update_every=4, auto_update=False)
    model = PPO("MlpPolicy", wrapped, n_steps=32, batch_size=64, n_epochs=1, seed=0)
    model.learn(128, callback=ActiveRewardCallback(learner))
    assert learner.iteration == 2 and len(handed) > 0
    assert len(set(handed)) == len(handed)  # every episode handed to update once


# -------------------------------------------------------------- 4. evaluation envs
class _EndRewards(gym.Wrapper):
    """Records (episode id, reward served, μ(o) of the learner then) at every end."""

    def __init__(self, env: gym.Env, learner: arl.ActiveRewardLearner) -> None:
        super().__init__(env)
        self.learner = learner
        self.ends: list[tuple[str, float, float]] = []

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        episode = info.get(EPISODE_KEY)
        if episode is not None:
            mu = float(self.learner.reward(episode.outcome[None, :])[0])
            self.ends.append((episode.episode_id, float(reward), mu))
        return obs, reward, terminated, truncated, info


def test_an_eval_env_with_auto_update_false_serves_mu_but_hands_no_episode_to_the_learner():
    learner = querying_learner()
    handed = spy_updates(learner)
    train_env = ActiveRewardWrapper(gym.make("CartPole-v1"), FO, learner, update_every=5)
    evaluated = _EndRewards(
        ActiveRewardWrapper(gym.make("CartPole-v1"), FO, learner, auto_update=False), learner
    )
    callback = EvalCallback(Monitor(evaluated), eval_freq=100, n_eval_episodes=2, verbose=0)
    model = PPO("MlpPolicy", train_env, n_steps=100, batch_size=50, n_epochs=1, seed=0)
    model.learn(300, callback=callback)
    assert learner.iteration >= 2 and len(evaluated.ends) == 6  # 3 evaluations of 2
    assert not {end[0] for end in evaluated.ends} & set(handed)
    served, mu = np.array([end[1:] for end in evaluated.ends]).T
    np.testing.assert_allclose(served, mu, rtol=1e-6)  # the learned reward, not 0
    assert np.any(served != 0.0)
    # the recipe is documented where users look for it
    doc = ActiveRewardWrapper.__doc__ or ""
    assert "EvalCallback" in doc and "auto_update=False" in doc


# ----------------------------------------- 5. SAC stopped by a callback, continued
class _OffsetStepModel(arl.StepRewardModel):
    """A step model with an episode-level constant (integrations add it at the end)."""

    @property
    def episode_offset(self) -> float:
        return 0.375


@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_sac_stopped_by_a_callback_then_continued_keeps_rewards_on_the_stored_rows(mode: str):
    dense = mode == "dense"
    wrapper_kwargs: dict[str, Any] = (
        {"step_features": "flat"} if dense else {"outcome_fn": FinalObservation(index=[0, 1])}
    )
    venv = make_vec_env(
        "Pendulum-v1",
        n_envs=1,
        seed=0,
        env_kwargs={"max_episode_steps": 20},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs=wrapper_kwargs,
    )
    model_kw = {"model": _OffsetStepModel(seed=0, n_restarts=1, max_iter=50)} if dense else {}
    learner = querying_learner(2, max_queries=4, **model_kw)
    cb = ActiveRewardCallback(learner, refit_every=1)
    model = SAC(
        "MlpPolicy",
        venv,
        buffer_size=1000,
        learning_starts=10_000,  # no gradient steps: only the buffer matters here
        train_freq=16,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(10_000, callback=CallbackList([cb, StopTrainingOnMaxEpisodes(2)]))
    buffer = model.replay_buffer
    assert buffer.pos == 39  # SB3 did not store the stopping step (the 2nd episode's end)
    model.learn(200, callback=cb, reset_num_timesteps=False)
    pos = int(buffer.pos)
    assert pos == 247  # 13 rollouts of 16 steps after the stop
    rewards = buffer.rewards[:pos, 0].astype(np.float64)
    ends = np.flatnonzero(buffer.dones[:pos, 0] > 0)
    assert ends.tolist() == [19, *range(58, pos, 20)]  # the env reset at the stop
    if dense:  # μ_f(ψ) at every stored row, the offset at the episode ends only
        assert cb._psi is not None
        expected = learner.step_reward(cb._psi[:pos, 0]).astype(np.float64)
        expected[ends] += 0.375
        np.testing.assert_allclose(rewards, expected, rtol=1e-5, atol=1e-5)
    else:  # μ(o) at the episode ends, 0 on every other row
        assert np.flatnonzero(rewards).tolist() == ends.tolist()
        outcomes = np.stack([e.episode.outcome for e in cb._stored])
        mu = learner.reward(outcomes).cpu().numpy()
        np.testing.assert_allclose(rewards[ends], mu, rtol=1e-5, atol=1e-5)
    assert cb._n_steps == pos  # the callback's step count is the buffer's
    assert sorted(e.pos for e in cb._stored) == ends.tolist()  # and its ends


# --------------------------------------------------------------------- 6. deepcopy
def test_deepcopy_shares_the_learner_and_its_pending_episodes():
    learner = querying_learner()
    env = ActiveRewardWrapper(gym.make("CartPole-v1"), FO, learner, update_every=2)
    env.reset(seed=0)
    twin = copy.deepcopy(env)
    assert twin.learner is learner and twin.pending is env.pending
    assert twin.policy_update is env.policy_update and twin.outcome_fn is env.outcome_fn
    assert twin.env is not env.env and twin.unwrapped is not env.unwrapped
    twin.action_space.seed(0)
    served = []
    for _ in range(150):
        *_, reward, terminated, truncated, info = twin.step(twin.action_space.sample())
        if terminated or truncated:
            served.append((info[EPISODE_KEY].outcome, float(reward)))
            twin.reset()
    assert learner.iteration == len(served) // 2 >= 2  # the original's learner ran
    assert env.n_episodes == 0 and twin.n_episodes == len(served)  # separate recorders
    outcome, reward = served[-1]
    assert reward == pytest.approx(float(learner.reward(outcome[None, :])[0]), rel=1e-6)
