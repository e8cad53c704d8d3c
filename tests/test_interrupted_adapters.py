"""Adapters interrupted inside the learner's update, then continued in the same process
(a notebook's Ctrl-C): REPS/HiREPS agents continue the interrupted iteration with the
same episodes, the env wrappers keep their pending episodes, and the SB3 callback keeps
its iteration in progress."""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import DummyVecEnv

import arl_wrappers as arl
from arl_wrappers import ActiveRewardCallback, ActiveRewardWrapper, OutcomeWrapper
from arl_wrappers.errors import ValueRangeError
from arl_wrappers.outcomes import FinalObservation
from arl_wrappers.policy_search import REPS, HiREPS
from arl_wrappers.sb3 import ActiveRewardVecEnvWrapper

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny GPs on a busy 2-core machine

FO = FinalObservation(index=[0, 1])


# ------------------------------------------------------------------------ helpers
class Person:
    """An oracle of the episode's true return that raises ``exc`` at its ``k``-th
    question (1-based, before answering; ``k=None``: never)."""

    name = "person"

    def __init__(self, k: int | None = None, exc: type[BaseException] = KeyboardInterrupt):
        self.k, self.exc = k, exc
        self.calls = 0
        self.answered: list[str] = []

    def rate(self, episode: arl.Episode, **kwargs: Any) -> float:
        self.calls += 1
        if self.calls == self.k:
            raise self.exc("interrupted")
        self.answered.append(episode.episode_id)
        return float(episode.true_return)


def learner_of(
    oracle: Person, dim: int = 2, model: Any = None, **kwargs: Any
) -> arl.ActiveRewardLearner:
    """A fast learner (random acquisition, one restart, no sparse stop) asking ``oracle``."""
    kwargs.setdefault("acquisition", "random")
    kwargs.setdefault("sparse", False)
    model = model or arl.GPRewardModel(dim, n_restarts=1, max_iter=50, seed=0)
    return arl.ActiveRewardLearner(model, oracle, **kwargs)


def spy(learner: Any) -> list[list[arl.Episode]]:
    """The episodes of every ``learner.update`` call (in call order, failed ones too)."""
    calls: list[list[arl.Episode]] = []
    update = learner.update

    def recording(episodes: list[arl.Episode], policy_update: Any = None) -> Any:
        calls.append(list(episodes))
        return update(episodes, policy_update=policy_update)

    learner.update = recording
    return calls


def ids(episodes: list[Any]) -> list[str]:
    return [ep.episode_id for ep in episodes]


def no_seconds(history: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in history]


class Toy(gym.Env):
    """One-step episodic task: the action is the 2-d policy parameter omega."""

    observation_space = gym.spaces.Box(0.0, 0.0, (1,), np.float64)
    action_space = gym.spaces.Box(-5.0, 5.0, (2,), np.float64)

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        return np.zeros(1), {}

    def step(self, omega: Any) -> Any:
        omega = np.asarray(omega, dtype=np.float64)
        reward = float(-np.sum((omega - 1.0) ** 2))
        return np.zeros(1), reward, True, False, {"outcome": omega}


class Steps(gym.Env):
    """Every episode ends after ``length`` steps; a random reward and observation."""

    observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float64)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, length: int = 3) -> None:
        self.length = length
        self.t = 0

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2), {}

    def step(self, action: Any) -> Any:
        self.t += 1
        obs = self.np_random.normal(size=2)
        return obs, float(self.np_random.normal()), self.t >= self.length, False, {}


AGENTS = {
    "REPS": lambda learner: REPS(Toy(), epsilon=0.5, n_samples=8, seed=0, reward_learner=learner),
    "HiREPS": lambda learner: HiREPS(
        Toy(), epsilon=0.5, n_samples=8, seed=0, n_options=2, reward_learner=learner
    ),
}


# ------------------------------------------------------------- 1. episodic agents
@pytest.mark.parametrize("algo", sorted(AGENTS))
@pytest.mark.parametrize(
    "k, exc",
    [(4, KeyboardInterrupt), (4, RuntimeError), (3, KeyboardInterrupt)],
    ids=["ctrl-c-after-an-answer", "error-after-an-answer", "ctrl-c-at-the-first-question"],
)
def test_an_agent_continues_the_interrupted_iteration_with_the_same_episodes(
    algo: str, k: int, exc: type[BaseException]
):
    # iteration 0 asks questions 1 and 2; iteration 1 stores 3 and is interrupted at 4
    # (or, k=3, at its first question, nothing of it stored)
    person = Person(k, exc)
    learner = learner_of(person, max_queries_per_iteration=2, store=arl.RatingStore(":memory:"))
    calls = spy(learner)
    agent = AGENTS[algo](learner)
    agent.learn(8)
    with pytest.raises(exc):
        agent.learn(8)
    assert agent.iteration == 1 and len(agent.history) == 1
    assert learner.total_queries == k - 1
    agent.learn(8)  # before the fix: ValueRangeError "already rated with another outcome"
    assert agent.iteration == 2
    assert len(calls) == 3
    assert calls[2] == calls[1]  # the same Episode objects, in the same order
    assert ids(calls[2]) == [f"{agent.episode_prefix}it1-{i}" for i in range(8)]
    # no answer asked twice; every answer stored once and in the model
    assert len(person.answered) == len(set(person.answered)) == learner.total_queries
    assert learner.store.n_ratings() == learner.model.n_ratings == learner.total_queries
    assert sum(1 for i in person.answered if "-it1-" in i) <= 2  # the iteration's cap
    # the samples are those of the run that was never interrupted (no draw was redone)
    ref_learner = learner_of(Person(), max_queries_per_iteration=2)
    ref_calls = spy(ref_learner)
    ref = AGENTS[algo](ref_learner)
    ref.learn(16)
    for ep, ref_ep in zip(calls[2], ref_calls[1], strict=True):
        np.testing.assert_array_equal(ep.outcome, ref_ep.outcome)
    assert agent.rng.bit_generator.state == ref.rng.bit_generator.state
    assert agent.history[1]["true_reward"] == ref.history[1]["true_reward"]
    agent.learn(8)  # and it goes on with new samples
    assert agent.iteration == 3
    assert ids(calls[3]) == [f"{agent.episode_prefix}it2-{i}" for i in range(8)]


def test_a_refused_batch_with_nothing_stored_is_drawn_again():
    # the learner refuses an answer (ValueRangeError) at iteration 1's first question:
    # nothing of the batch is stored, and the same batch might be refused again
    person = Person(3, ValueRangeError)
    learner = learner_of(person, max_queries_per_iteration=2)
    calls = spy(learner)
    agent = AGENTS["REPS"](learner)
    agent.learn(8)
    with pytest.raises(ValueRangeError):
        agent.learn(8)
    assert agent._unfinished is None
    agent.learn(8)
    assert agent.iteration == 2
    assert ids(calls[2]) == ids(calls[1])  # the iteration's ids, new samples
    assert not np.array_equal(calls[2][0].outcome, calls[1][0].outcome)


def test_rewards_for_raising_after_the_update_does_not_update_the_learner_again():
    learner = learner_of(Person(), max_queries_per_iteration=2)
    calls = spy(learner)
    rewards_for = learner.rewards_for
    n = {"calls": 0}

    def failing_once(episodes: list[arl.Episode]) -> Any:
        n["calls"] += 1
        if n["calls"] == 2:  # iteration 1, after its update returned
            raise KeyboardInterrupt
        return rewards_for(episodes)

    learner.rewards_for = failing_once  # type: ignore[method-assign]
    agent = AGENTS["REPS"](learner)
    agent.learn(8)
    with pytest.raises(KeyboardInterrupt):
        agent.learn(8)
    assert learner.iteration == 2 and agent.iteration == 1
    answers = learner.total_queries
    agent.learn(8)
    assert agent.iteration == 2 and learner.iteration == 2  # not updated a second time
    assert len(calls) == 2 and learner.total_queries == answers
    assert agent.history[1]["queries"] == len(learner.logs[1].queries)
    agent.learn(8)
    assert agent.iteration == 3 and learner.iteration == 3


def test_a_policy_update_interrupted_is_redone_from_the_same_policy_and_samples():
    def make() -> REPS:
        return REPS(Toy(), epsilon=0.5, n_samples=8, seed=1, m_step="adaptive")

    ref = make()
    ref.learn(24)
    agent = make()
    apply = agent._apply_update
    n = {"calls": 0}

    def failing_once(update: Any, rewards: np.ndarray, batch: Any) -> dict[str, Any]:
        n["calls"] += 1
        stats = apply(update, rewards, batch)  # the policy (and the path) changed ...
        if n["calls"] == 2:
            raise KeyboardInterrupt  # ... and then the Ctrl-C
        return stats

    agent._apply_update = failing_once  # type: ignore[method-assign]
    agent.learn(8)
    with pytest.raises(KeyboardInterrupt):
        agent.learn(8)
    agent.learn(16)
    assert agent.iteration == 3 and agent.total_queries == ref.total_queries == 24
    assert no_seconds(agent.history) == no_seconds(ref.history)
    np.testing.assert_array_equal(agent.policy.mean, ref.policy.mean)
    np.testing.assert_array_equal(agent.policy.cov, ref.policy.cov)
    np.testing.assert_array_equal(agent._path, ref._path)
    assert agent.rng.bit_generator.state == ref.rng.bit_generator.state


@pytest.mark.parametrize("algo", sorted(AGENTS))
def test_a_saved_interrupted_iteration_is_continued_by_the_loaded_agent(algo: str, tmp_path):
    person = Person(4)
    learner = learner_of(person, max_queries_per_iteration=2)
    calls = spy(learner)
    agent = AGENTS[algo](learner)
    agent.learn(8)
    with pytest.raises(KeyboardInterrupt):
        agent.learn(8)
    path = tmp_path / "agent.json"
    agent.save(path)
    assert json.loads(path.read_text())["unfinished"] is not None
    loaded = type(agent).load(path, env=Toy(), reward_learner=learner)
    loaded.learn(8)  # before the fix: ValueRangeError "already rated with another outcome"
    assert loaded.iteration == 2 and loaded._unfinished is None
    assert ids(calls[2]) == ids(calls[1])
    for ep, old in zip(calls[2], calls[1], strict=True):
        np.testing.assert_array_equal(ep.outcome, old.outcome)
        assert ep.replay.seed == old.replay.seed
    assert len(person.answered) == len(set(person.answered)) == learner.total_queries
    loaded.save(path)
    assert json.loads(path.read_text())["unfinished"] is None


# ------------------------------------------------------------ 2. the env wrappers
def _episode(env: gym.Env) -> None:
    """Reset ``env`` and step it to the episode's end."""
    env.reset()
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(0)
        done = term or trunc


def test_active_reward_wrapper_keeps_its_pending_episodes_when_the_update_raises():
    person = Person(1)
    learner = learner_of(person, max_queries_per_iteration=1)
    calls = spy(learner)
    env = ActiveRewardWrapper(Steps(), FO, learner, update_every=3)
    env.reset(seed=0)
    _episode(env)
    _episode(env)
    with pytest.raises(KeyboardInterrupt):
        _episode(env)  # the 3rd episode's last step runs the update: Ctrl-C
    assert learner.iteration == 0
    assert ids(env.pending) == ids(calls[0])  # before the fix: [] (dropped)
    _episode(env)  # 4 pending: the next update takes the 3 again, and the new one
    assert len(calls) == 2 and ids(calls[1])[:3] == ids(calls[0]) and len(calls[1]) == 4
    assert env.pending == [] and learner.iteration == 1
    assert person.answered and len(person.answered) == len(set(person.answered))


def _vec(n: int) -> DummyVecEnv:
    venv = DummyVecEnv([lambda: OutcomeWrapper(Steps(), FO)] * n)
    venv.seed(0)
    return venv


def test_vec_env_wrapper_keeps_every_episode_of_the_step_when_the_update_raises():
    person = Person(1)
    learner = learner_of(person, max_queries_per_iteration=1)
    calls = spy(learner)
    w = ActiveRewardVecEnvWrapper(_vec(4), learner, update_every=2)
    w.reset()
    actions = np.zeros(4, dtype=np.int64)
    w.step(actions)
    w.step(actions)
    with pytest.raises(KeyboardInterrupt):
        w.step(actions)  # all 4 sub-envs end; the update after the 2nd is interrupted
    assert [i for i, _ in w.pending] == [0, 1, 2, 3]  # before the fix: [] (all 4 lost)
    assert ids([ep for _, ep in w.pending])[:2] == ids(calls[0])
    lost = ids([ep for _, ep in w.pending])
    for _ in range(3):
        w.step(actions)
    assert ids(calls[1])[:4] == lost and len(calls[1]) == 5  # the 4, and sub-env 0's new one
    assert learner.iteration >= 1
    assert len(person.answered) == len(set(person.answered))


def test_vec_env_wrapper_iterations_are_unchanged_without_an_interruption():
    learner = learner_of(Person(), max_queries_per_iteration=1)
    calls = spy(learner)
    w = ActiveRewardVecEnvWrapper(_vec(4), learner, update_every=3)
    w.reset()
    for _ in range(6):
        w.step(np.zeros(4, dtype=np.int64))
    # 4 episodes end at steps 3 and 6: iterations of exactly update_every episodes
    assert [len(c) for c in calls] == [3, 3] and len(w.pending) == 2


# ------------------------------------------------------ 3. the SB3 off-policy callback
class _StepModel(arl.StepRewardModel):
    """A step model with an episode-level constant (the callback adds it at the end)."""

    @property
    def episode_offset(self) -> float:
        return 0.25


@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_the_off_policy_callback_hands_an_interrupted_iteration_again(mode: str):
    dense = mode == "dense"
    kwargs: dict[str, Any] = {"step_features": "flat"} if dense else {"outcome_fn": FO}
    venv = DummyVecEnv([lambda: OutcomeWrapper(Steps(), **kwargs)])
    venv.seed(0)
    person = Person(1)
    model = _StepModel(seed=0, n_restarts=1, max_iter=50) if dense else None
    learner = learner_of(person, model=model, max_queries_per_iteration=1)
    calls = spy(learner)
    cb = ActiveRewardCallback(learner, refit_every=3)
    agent = DQN(
        "MlpPolicy",
        venv,
        learning_starts=10**6,  # no gradient steps: only the buffer matters here
        buffer_size=500,
        train_freq=1,
        seed=0,
        policy_kwargs={"net_arch": [8]},
    )
    with pytest.raises(KeyboardInterrupt):
        agent.learn(60, callback=cb)
    assert len(calls) == 1 and learner.iteration == 0
    assert ids(e.episode for e in cb._iteration) == ids(calls[0])  # before the fix: []
    agent.learn(30, callback=cb, reset_num_timesteps=False)
    # the 3 first, at the next rollout end (sparse: one with a new episode end, so 4)
    assert ids(calls[1])[:3] == ids(calls[0]) and len(calls[1]) == (3 if dense else 4)
    assert learner.iteration >= 2
    assert len(person.answered) == len(set(person.answered))
    if not dense:  # every stored end relabelled with μ after the refits
        buffer = agent.replay_buffer
        rows = [e.pos for e in cb._stored]
        mu = learner.reward(np.stack([e.episode.outcome for e in cb._stored])).numpy()
        np.testing.assert_allclose(buffer.rewards[rows, 0], mu, rtol=1e-5, atol=1e-5)
