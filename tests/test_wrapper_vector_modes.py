"""The wrappers' records in Gymnasium vector envs (every ``autoreset_mode``) and
Gymnasium's ``check_env`` on episodes that end at the first step.

- ``finished_episodes`` finds each episode a vector env ends: at the top level of the
  infos (``NEXT_STEP``, ``DISABLED``) or under ``infos["final_info"]`` (``SAME_STEP``).
- ``Episode`` equality is content equality, the id aside, so two seeded runs of a
  one-step episode give equal step infos (``check_env``'s determinism check).
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from _learners import frozen_learner
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode

from arl_wrappers import ActiveRewardWrapper, OutcomeWrapper
from arl_wrappers.episode import Episode, Replay, Trajectory
from arl_wrappers.outcomes import EpisodeLength, FinalObservation
from arl_wrappers.wrappers import EPISODE_KEY, finished_episodes

try:
    import arl_envs  # noqa: F401  (registers the arl/* envs; needs envs/ on the path)
except ImportError:  # pragma: no cover - run without envs/ on the path
    arl_envs = None

N_ENVS = 3
N_STEPS = 120


def _cartpole() -> gym.Env:
    return OutcomeWrapper(gym.make("CartPole-v1"), FinalObservation(index=[0, 2]))


def _run(envs: gym.vector.VectorEnv, mode: AutoresetMode) -> tuple[list[int], list[Any]]:
    """Step ``envs`` randomly; the lengths of the episodes the env ended (by the
    vector env's own flags, in the order of env index within a step) and the
    ``finished_episodes`` of every step, flattened."""
    envs.reset(seed=0)
    envs.action_space.seed(0)
    length = np.zeros(N_ENVS, dtype=int)
    restart = np.zeros(N_ENVS, dtype=bool)  # NEXT_STEP: this step is a reset step
    ended: list[int] = []
    found: list[Any] = []
    for _ in range(N_STEPS):
        _, _, term, trunc, infos = envs.step(envs.action_space.sample())
        done = term | trunc
        if mode is AutoresetMode.NEXT_STEP:
            length = np.where(restart, 0, length + 1)
        else:
            length += 1
        ended += [int(length[i]) for i in np.flatnonzero(done)]
        batch = finished_episodes(infos)
        assert [i for i, _ in batch] == np.flatnonzero(done).tolist()
        found += [ep for _, ep in batch]
        if mode is AutoresetMode.NEXT_STEP:
            restart = done
        else:
            length[done] = 0
        if mode is AutoresetMode.DISABLED and done.any():
            envs.reset(options={"reset_mask": done})
    return ended, found


@pytest.mark.parametrize(
    "mode",
    [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED],
    ids=lambda m: m.name,
)
def test_finished_episodes_finds_every_episode_of_a_sync_vector_env(
    mode: AutoresetMode,
) -> None:
    envs = gym.vector.SyncVectorEnv([_cartpole] * N_ENVS, autoreset_mode=mode)
    ended, found = _run(envs, mode)
    assert len(ended) >= 10  # CartPole under random actions: ~20 steps per episode
    assert len(found) == len(ended) == sum(env.n_episodes for env in envs.envs)
    assert [ep.info["length"] for ep in found] == ended
    assert all(isinstance(ep, Episode) and ep.outcome.shape == (2,) for ep in found)
    assert len({ep.episode_id for ep in found}) == len(found)
    envs.close()


def test_same_step_records_are_under_final_info_only() -> None:
    """The layout ``finished_episodes`` reads: Gymnasium's ``final_info`` dict of
    arrays with its own ``_key`` masks; the top level holds the reset's info."""
    envs = gym.vector.SyncVectorEnv([_cartpole] * N_ENVS, autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=1)
    envs.action_space.seed(1)
    for _ in range(N_STEPS):
        _, _, term, trunc, infos = envs.step(envs.action_space.sample())
        if (term | trunc).any():
            break
    done = term | trunc
    assert EPISODE_KEY not in infos
    final = infos["final_info"]
    assert infos["_final_info"].tolist() == done.tolist()
    assert final[f"_{EPISODE_KEY}"].tolist() == done.tolist()
    assert [i for i, _ in finished_episodes(infos)] == np.flatnonzero(done).tolist()
    envs.close()


def test_finished_episodes_in_an_async_vector_env_with_same_step_autoreset() -> None:
    envs = gym.vector.AsyncVectorEnv(
        [_cartpole] * N_ENVS, autoreset_mode=AutoresetMode.SAME_STEP, shared_memory=False
    )
    try:
        ended, found = _run(envs, AutoresetMode.SAME_STEP)
    finally:
        envs.close()
    assert len(ended) >= 10
    assert [ep.info["length"] for ep in found] == ended


def test_finished_episodes_skips_masked_out_and_foreign_entries() -> None:
    ep = Episode(outcome=[1.0])
    values = np.array([ep, None, ep], dtype=object)
    infos = {
        EPISODE_KEY: values,
        f"_{EPISODE_KEY}": np.array([True, False, False]),
        "final_info": {EPISODE_KEY: values.copy(), f"_{EPISODE_KEY}": np.ones(3, bool)},
        "_final_info": np.array([False, True, True]),
    }
    assert finished_episodes(infos) == [(0, ep), (2, ep)]
    assert [i for i, _ in finished_episodes([{EPISODE_KEY: ep}, {}, {"x": 1}])] == [0]


# ------------------------------------------------------- check_env on one-step episodes
class OneStepEnv(gym.Env):
    """An episodic task in the shape of the arl/*Episodic envs: one action (the
    policy parameters), the episode ends at once, the result in the info."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.start = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.start = self.np_random.uniform(-0.5, 0.5, 2)
        return self.start.copy(), {}

    def step(self, action: Any) -> Any:
        final = np.clip(self.start + 0.5 * np.asarray(action[:2], np.float64), -1, 1)
        reward = -float(np.abs(final).sum())
        return final, reward, True, False, {"final": final.copy(), "score": reward}


#: the arl/* envs whose episodes end at the first step (not the per-step Grasp*Step)
ONE_STEP_IDS = sorted(
    k
    for k in gym.registry
    if k.endswith("Episodic-v0") or k in ("arl/GraspBox-v0", "arl/GraspPestle-v0")
)


def _checks(env: gym.Env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)


def _two_seeded_runs(env: gym.Env) -> tuple[dict[str, Any], dict[str, Any]]:
    """The infos of the first step after two resets with the same seed."""
    action = np.zeros(env.action_space.shape, env.action_space.dtype)
    env.reset(seed=5)
    first = env.step(action)[4]
    env.reset(seed=5)
    return first, env.step(action)[4]


def test_check_env_passes_on_an_outcome_wrapped_one_step_env() -> None:
    env = OutcomeWrapper(OneStepEnv(), FinalObservation(index=[0, 1]))
    _checks(env)
    first, second = _two_seeded_runs(env)
    a, b = first[EPISODE_KEY], second[EPISODE_KEY]
    assert a.episode_id != b.episode_id  # ids stay unique (store and learner keys)
    assert a == b and data_equivalence(first, second)
    assert a.info == {"length": 1, "terminated": True, "truncated": False}


@pytest.mark.skipif(arl_envs is None, reason="arl_envs not importable (envs/ not on the path)")
def test_the_one_step_arl_envs_are_registered() -> None:
    assert "arl/FiveLinkReachEpisodic-v0" in ONE_STEP_IDS and len(ONE_STEP_IDS) == 6


@pytest.mark.skipif(arl_envs is None, reason="arl_envs not importable (envs/ not on the path)")
@pytest.mark.parametrize("env_id", ONE_STEP_IDS or ["arl/FiveLinkReachEpisodic-v0"])
def test_check_env_passes_on_an_outcome_wrapped_one_step_arl_env(env_id: str) -> None:
    env = OutcomeWrapper(gym.make(env_id), EpisodeLength())
    _checks(env)
    first, second = _two_seeded_runs(env)
    a, b = first[EPISODE_KEY], second[EPISODE_KEY]
    assert a.episode_id != b.episode_id
    assert a == b and data_equivalence(first, second)


def test_check_env_passes_on_an_active_reward_wrapped_one_step_env() -> None:
    env = ActiveRewardWrapper(
        OneStepEnv(), FinalObservation(index=[0, 1]), frozen_learner(2), auto_update=False
    )
    _checks(env)


# ----------------------------------------------------------------- Episode equality
def _episode(**changes: Any) -> Episode:
    fields: dict[str, Any] = {
        "outcome": [1.0, 2.0, 3.0],
        "true_return": 3.0,
        "trajectory": Trajectory(
            observations=[np.zeros(2), np.array([1.0, np.nan])],
            actions=[np.array([0.5])],
            rewards=[3.0],
            infos=[{"x": np.arange(3)}],
        ),
        "replay": Replay(seed=7, actions=[np.array([0.5])], initial_state={"qpos": np.ones(4)}),
        "info": {"length": 1, "terminated": True, "truncated": False},
        "steps": np.ones((1, 2)),
    }
    fields.update(changes)
    return Episode(**fields)


def test_episode_equality_compares_content_not_the_id() -> None:
    a, b = _episode(episode_id="a"), _episode(episode_id="b")
    assert (a == b) is True and (a != b) is False  # NaN in the trajectory: equal to itself
    assert a == copy.deepcopy(a) and a == a
    assert a in [Episode(outcome=[0.0, 0.0, 0.0]), b]


changed: dict[str, Callable[[], Episode]] = {
    "outcome": lambda: _episode(outcome=[1.0, 2.0, 4.0]),
    "outcome length": lambda: _episode(outcome=[1.0, 2.0]),
    "true_return": lambda: _episode(true_return=3.5),
    "trajectory": lambda: _episode(trajectory=None),
    "trajectory obs": lambda: _episode(
        trajectory=Trajectory(
            observations=[np.zeros(2), np.full(2, 2.0)],
            actions=[np.array([0.5])],
            rewards=[3.0],
            infos=[{"x": np.arange(3)}],
        )
    ),
    "replay seed": lambda: _episode(
        replay=Replay(seed=8, actions=[np.array([0.5])], initial_state={"qpos": np.ones(4)})
    ),
    "replay state": lambda: _episode(
        replay=Replay(seed=7, actions=[np.array([0.5])], initial_state={"qpos": np.zeros(4)})
    ),
    "info": lambda: _episode(info={"length": 2, "terminated": True, "truncated": False}),
    "steps": lambda: _episode(steps=np.zeros((1, 2))),
}


@pytest.mark.parametrize("what", sorted(changed))
def test_episodes_with_other_content_are_unequal(what: str) -> None:
    assert (_episode() == changed[what]()) is False and (_episode() != changed[what]()) is True


def test_episode_equality_needs_the_same_class_and_keeps_records_unhashable() -> None:
    class Other(Episode):
        pass

    assert Episode(outcome=[1.0]) != Other(outcome=[1.0])
    assert Episode(outcome=[1.0]) != "ep"
    with pytest.raises(TypeError):
        hash(Episode(outcome=[1.0]))
