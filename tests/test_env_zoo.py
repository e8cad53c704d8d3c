"""The recorders across Gymnasium's env zoo (audit S): Tuple and nested Dict
observations, replays of kwargs-parameterised envs, extractor mistakes the observation
space already shows, an Autoreset inside, non-finite env rewards."""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import Autoreset

import arl_wrappers as arl
from arl_wrappers import ActiveRewardWrapper, Episode, OutcomeWrapper, Replay
from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.outcomes import (
    EpisodeLength,
    FinalGoalOffset,
    FinalObservation,
    ObservationStatistic,
)
from arl_wrappers.step_features import FlatStepFeatures
from arl_wrappers.ui.replay import ReplayWarning, replay_episode

TUPLE_MIXED = spaces.Tuple((spaces.Discrete(3), spaces.Box(-1.0, 1.0, (3,), np.float32)))
NESTED_DICT = spaces.Dict(
    {"a": spaces.Dict({"x": spaces.Box(-1.0, 1.0, (2,), np.float32)}), "b": spaces.Discrete(3)}
)
TUPLE_SCALARS = spaces.Tuple((spaces.Discrete(3), spaces.Discrete(4)))


class SpaceEnv(gym.Env):
    """Samples its observations from ``obs_space``; ends after ``horizon`` steps.

    Keeps every observation it returned (``returned``) to compare with the record.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    action_space = spaces.Discrete(2)

    def __init__(self, obs_space: Any, horizon: int = 2) -> None:
        self.observation_space = obs_space
        self.horizon = horizon
        self.returned: list[Any] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.t = 0
        self.returned = [self.observation_space.sample()]
        return self.returned[-1], {}

    def step(self, action: Any):
        self.t += 1
        self.returned.append(self.observation_space.sample())
        return self.returned[-1], 0.0, self.t >= self.horizon, False, {}


def run(env: gym.Env, seed: int | None = 0, action: Any = 0) -> Episode:
    """One episode with a constant action; its record."""
    env.reset(seed=seed)
    while True:
        *_, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info["arl_episode"]


def assert_same_obs(recorded: Any, returned: Any) -> None:
    """``recorded`` has the structure of ``returned`` (dict/tuple) with ndarray copies
    of its leaves, equal in value, none of them the env's own object."""
    if isinstance(returned, dict):
        assert type(recorded) is dict and recorded.keys() == returned.keys()
        for key in returned:
            assert_same_obs(recorded[key], returned[key])
    elif isinstance(returned, tuple):
        assert type(recorded) is tuple and len(recorded) == len(returned)
        for rec, ret in zip(recorded, returned, strict=True):
            assert_same_obs(rec, ret)
    else:
        assert isinstance(recorded, np.ndarray) and recorded is not returned
        np.testing.assert_array_equal(recorded, returned)
        if isinstance(returned, np.ndarray):
            assert not np.shares_memory(recorded, returned)


# ------------------------------------------------ 1. Tuple and nested Dict observations
@pytest.mark.parametrize(
    ("space", "flat_dim"), [(TUPLE_MIXED, 8), (NESTED_DICT, 7), (TUPLE_SCALARS, 9)]
)
def test_tuple_and_nested_dict_observations_are_recorded_as_they_came(
    space: Any, flat_dim: int
) -> None:
    inner = SpaceEnv(space)
    env = OutcomeWrapper(inner, step_features="flat")
    ep = run(env)
    observations = ep.trajectory.observations
    assert len(observations) == len(inner.returned) == 3
    for recorded, returned in zip(observations, inner.returned, strict=True):
        assert_same_obs(recorded, returned)
    features = FlatStepFeatures(space, spaces.Discrete(2))
    assert env.step_dim == features.dim == flat_dim
    expected = np.stack([features(inner.returned[t], 0, inner.returned[t + 1]) for t in range(2)])
    np.testing.assert_array_equal(ep.steps, expected)


def test_nested_dict_leaves_are_copies_not_the_envs_arrays() -> None:
    inner = SpaceEnv(NESTED_DICT)
    env = OutcomeWrapper(inner, EpisodeLength())
    env.reset(seed=0)
    first = inner.returned[0]["a"]["x"].copy()
    inner.returned[0]["a"]["x"][:] = 99.0  # the env reuses its buffer in place
    recorded = env._traj.observations[0]
    assert type(recorded["a"]) is dict
    np.testing.assert_array_equal(recorded["a"]["x"], first)


class TupleAsBoxEnv(SpaceEnv):
    """A Box space whose observations the env hands over as tuples of numbers."""

    def __init__(self) -> None:
        super().__init__(spaces.Box(-1.0, 1.0, (2,), np.float64))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = super().reset(seed=seed, options=options)
        return tuple(float(v) for v in obs), info

    def step(self, action: Any):
        obs, *rest = super().step(action)
        return (tuple(float(v) for v in obs), *rest)


def test_a_box_observation_given_as_a_tuple_is_still_recorded_as_an_array() -> None:
    inner = TupleAsBoxEnv()
    ep = run(OutcomeWrapper(inner, FinalObservation(), step_features="flat"))
    last = ep.trajectory.observations[-1]
    assert type(last) is np.ndarray and last.dtype == np.float64 and last.shape == (2,)
    assert ep.outcome.tolist() == last.tolist() == inner.returned[-1].tolist()


def test_final_observation_reads_a_tuple_of_scalars_and_a_nested_dicts_array_entry() -> None:
    inner = SpaceEnv(TUPLE_SCALARS)
    env = OutcomeWrapper(inner, FinalObservation())
    assert env.outcome_dim == 2
    ep = run(env)
    assert ep.outcome.tolist() == [float(v) for v in inner.returned[-1]]

    inner = SpaceEnv(NESTED_DICT)
    env = OutcomeWrapper(inner, FinalObservation(key="b"))
    assert env.outcome_dim == 1
    assert run(env).outcome.tolist() == [float(inner.returned[-1]["b"])]


def test_extractors_refuse_a_tuple_of_arrays_and_a_dict_entry_at_construction() -> None:
    with pytest.raises(ConfigurationError, match=r"^observation_space: FinalObservation .*Tuple"):
        OutcomeWrapper(SpaceEnv(TUPLE_MIXED), FinalObservation())
    with pytest.raises(ConfigurationError, match=r"^key: the observation entry 'a' is a Dict"):
        OutcomeWrapper(SpaceEnv(NESTED_DICT), FinalObservation(key="a"))


def test_blackjack_records_tuples_and_its_outcomes_and_step_features_work() -> None:
    env = OutcomeWrapper(gym.make("Blackjack-v1"), FinalObservation(), step_features="flat")
    assert env.outcome_dim == 3
    assert env.step_dim == 32 + 11 + 2 + 2
    obs, _ = env.reset(seed=1)
    assert obs == (20, 7, 0)
    *_, info = env.step(0)  # stick: the episode ends
    ep = info["arl_episode"]
    first = ep.trajectory.observations[0]
    assert type(first) is tuple and [int(v) for v in first] == [20, 7, 0]
    assert ep.outcome.tolist() == [float(v) for v in ep.trajectory.observations[-1]]
    assert ep.steps.shape == (1, 47)
    assert ep.steps[0, [20, 32 + 7, 32 + 11 + 0, 45 + 0]].tolist() == [1.0, 1.0, 1.0, 1.0]


# -------------------------------------------------- 2. replays keep the make kwargs
def pendulum_episode(**make_kwargs: Any) -> tuple[OutcomeWrapper, Episode]:
    env = OutcomeWrapper(gym.make("Pendulum-v1", **make_kwargs), FinalObservation())
    return env, run(env, seed=3, action=np.array([1.0], np.float32))


def test_replay_handle_keeps_the_make_kwargs_and_the_default_replay_uses_them() -> None:
    _, ep = pendulum_episode(g=2.0, render_mode="rgb_array")
    assert ep.replay.env_id == "Pendulum-v1"
    assert ep.replay.env_kwargs == {"g": 2.0}  # render_mode left out
    made: list[Any] = []
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReplayWarning)
        result = replay_episode(ep, outcome_fn=FinalObservation(), on_env=made.append)
    assert made[0].unwrapped.g == 2.0 and made[0].render_mode == "rgb_array"
    assert result.check.matched is True and result.check.error == 0.0
    assert result.n_steps == 200


def test_make_kwargs_win_over_the_recorded_ones() -> None:
    _, ep = pendulum_episode(g=2.0)
    made: list[Any] = []
    with pytest.warns(ReplayWarning, match="differs") as record:
        result = replay_episode(
            ep, outcome_fn=FinalObservation(), make_kwargs={"g": 9.0}, on_env=made.append
        )
    assert made[0].unwrapped.g == 9.0 and result.check.matched is False
    assert "env_kwargs" not in str(record[0].message)  # the kwargs were known


def test_plain_env_records_no_kwargs_and_a_time_limit_other_than_the_registered() -> None:
    assert run(OutcomeWrapper(gym.make("CartPole-v1"), EpisodeLength())).replay.env_kwargs == {}
    _, ep = pendulum_episode(max_episode_steps=250)
    assert ep.replay.env_kwargs == {"max_episode_steps": 250}
    assert len(ep.replay.actions) == 250
    result = replay_episode(ep, outcome_fn=FinalObservation())
    assert result.n_steps == 250 and result.truncated and result.check.matched is True


def test_an_older_handle_without_kwargs_replays_and_its_mismatch_warning_says_why() -> None:
    _, ep = pendulum_episode(g=2.0)
    old = Replay(seed=ep.replay.seed, actions=ep.replay.actions, env_id="Pendulum-v1")
    del old.__dict__["env_kwargs"]  # as a Replay pickled before the field existed
    old = pickle.loads(pickle.dumps(old))
    assert old.env_kwargs is None
    ep_old = Episode(outcome=ep.outcome, true_return=ep.true_return, replay=old)
    with pytest.warns(ReplayWarning, match=r"does not record the gym.make keywords") as record:
        result = replay_episode(ep_old, outcome_fn=FinalObservation())
    assert result.check.matched is False and "make_kwargs" in str(record[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReplayWarning)
        fixed = replay_episode(ep_old, outcome_fn=FinalObservation(), make_kwargs={"g": 2.0})
    assert fixed.check.matched is True


class KeywordEnv(SpaceEnv):
    """A registered env taking an arbitrary keyword."""

    def __init__(self, fn: Any = None) -> None:
        super().__init__(spaces.Box(-1.0, 1.0, (2,), np.float32))
        self.fn = fn


def test_kwargs_that_cannot_be_pickled_are_left_unknown() -> None:
    env_id = "arl_test_zoo/Keyword-v0"
    gym.register(env_id, entry_point=KeywordEnv)
    try:
        env = OutcomeWrapper(
            gym.make(env_id, fn=lambda x: x, disable_env_checker=True), EpisodeLength()
        )
        ep = run(env)
        assert ep.replay.env_id == env_id and ep.replay.env_kwargs is None
        pickle.dumps(ep)  # the record still travels between processes
        env = OutcomeWrapper(gym.make(env_id, fn=3, disable_env_checker=True), EpisodeLength())
        assert run(env).replay.env_kwargs == {"fn": 3}
    finally:
        del gym.registry[env_id]


# --------------------------------------------------------------- 3. out-of-range index
@pytest.mark.parametrize(
    ("fn", "shown"),
    [
        (FinalObservation(index=7), "7"),
        (FinalObservation(index=[0, 9]), "[0, 9]"),
        (ObservationStatistic(index=-5, statistic="mean"), "-5"),
    ],
)
def test_an_index_outside_the_observation_raises_a_shape_error_naming_it(
    fn: Any, shown: str
) -> None:
    with pytest.raises(ShapeError) as info:
        OutcomeWrapper(gym.make("CartPole-v1"), fn)
    assert isinstance(info.value, ARLError)
    message = str(info.value)
    assert message.startswith(f"index: {shown} is out of range") and "(4,)" in message


def test_an_index_outside_a_dict_entry_names_the_entry() -> None:
    env = SpaceEnv(spaces.Dict({"x": spaces.Box(-1.0, 1.0, (3,)), "y": spaces.Discrete(2)}))
    with pytest.raises(
        ShapeError, match=r"^index: 5 is out of range for the observation entry 'x'"
    ):
        OutcomeWrapper(env, FinalObservation(index=5, key="x"))


# ------------------------------------------------- 4. Dict-space mistakes at construction
def goal_env(achieved: int = 2, desired: int = 3) -> SpaceEnv:
    return SpaceEnv(
        spaces.Dict(
            {
                "achieved_goal": spaces.Box(-1.0, 1.0, (achieved,)),
                "desired_goal": spaces.Box(-1.0, 1.0, (desired,)),
                "observation": spaces.Box(-1.0, 1.0, (4,)),
            }
        ),
        horizon=3,
    )


@pytest.mark.parametrize("fn", [FinalObservation(), ObservationStatistic(statistic="mean")])
def test_an_observation_extractor_without_key_on_a_dict_space_is_refused(fn: Any) -> None:
    with pytest.raises(ConfigurationError, match=r"^key: the observation space is a Dict") as info:
        OutcomeWrapper(goal_env(2, 2), fn)
    assert "['achieved_goal', 'desired_goal', 'observation']" in str(info.value)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(8), arl.NoisyOracle(lambda ep: 0.0, noise_std=1.0, seed=0)
    )
    with pytest.raises(ConfigurationError, match=r"^key: "):
        ActiveRewardWrapper(goal_env(2, 2), fn, learner, update_every=1)


def test_goal_offset_with_goals_of_different_shapes_is_refused_naming_both() -> None:
    with pytest.raises(ShapeError) as info:
        OutcomeWrapper(goal_env(2, 3), FinalGoalOffset())
    message = str(info.value)
    assert message.startswith("achieved_key, desired_key: ")
    assert "'achieved_goal' has shape (2,)" in message
    assert "'desired_goal' has shape (3,)" in message
    # called on such observations directly, the same error instead of numpy's
    traj = arl.Trajectory(
        observations=[{"achieved_goal": np.zeros(2), "desired_goal": np.zeros(3)}]
    )
    with pytest.raises(ShapeError, match=r"^achieved_key, desired_key: "):
        FinalGoalOffset()(traj)
    ep = run(OutcomeWrapper(goal_env(2, 2), FinalGoalOffset()))  # equal shapes: as before
    final = ep.trajectory.observations[-1]
    assert (
        ep.outcome.tolist()
        == (
            final["achieved_goal"].astype(np.float64) - final["desired_goal"].astype(np.float64)
        ).tolist()
    )


@pytest.mark.parametrize("argument", ["achieved_key", "desired_key"])
def test_a_wrong_goal_key_names_its_argument(argument: str) -> None:
    with pytest.raises(ConfigurationError, match=rf"^{argument}: 'ag' is not a key"):
        OutcomeWrapper(goal_env(2, 2), FinalGoalOffset(**{argument: "ag"}))
    # on a Box space the achieved goal's key is the first one read
    with pytest.raises(ConfigurationError, match=r"^achieved_key: 'ag' is not a key"):
        OutcomeWrapper(gym.make("CartPole-v1"), FinalGoalOffset(achieved_key="ag"))


# ------------------------------------------------------------------- 5. Autoreset inside
def test_an_autoreset_inside_is_refused_naming_env() -> None:
    with pytest.raises(ConfigurationError, match=r"^env: .*Autoreset") as info:
        OutcomeWrapper(Autoreset(gym.make("CartPole-v1")), EpisodeLength())
    assert "Autoreset(OutcomeWrapper(env" in str(info.value)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(1), arl.NoisyOracle(lambda ep: 0.0, noise_std=1.0, seed=0)
    )
    inner = gym.wrappers.TimeLimit(Autoreset(gym.make("CartPole-v1")), 50)  # deeper inside
    with pytest.raises(ConfigurationError, match=r"Autoreset\(ActiveRewardWrapper\(env"):
        ActiveRewardWrapper(inner, EpisodeLength(), learner)


def test_an_autoreset_outside_records_every_episode() -> None:
    env = Autoreset(OutcomeWrapper(gym.make("CartPole-v1"), EpisodeLength()))
    env.reset(seed=0)
    lengths = []
    for _ in range(60):
        *_, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            lengths.append(info["arl_episode"].outcome[0])
    assert len(lengths) >= 4 and all(5 <= n <= 12 for n in lengths)


# ------------------------------------------------------------ 6. non-finite env rewards
class InfRewardEnv(gym.Env):
    """A reward of -inf at step 2 of every 3-step episode."""

    metadata: dict[str, Any] = {"render_modes": []}
    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action: Any):
        self.t += 1
        reward = -np.inf if self.t == 2 else 1.0
        return np.full(2, self.t, np.float32), reward, self.t >= 3, False, {}


def test_a_non_finite_env_reward_emits_the_episode_without_true_return() -> None:
    env = OutcomeWrapper(InfRewardEnv(), EpisodeLength())
    with pytest.warns(RuntimeWarning, match=r"^env reward: .* sum to -inf") as record:
        first, second = run(env), run(env, seed=None)
    assert len([w for w in record if "env reward" in str(w.message)]) == 1  # once
    for ep in (first, second):
        assert ep.true_return is None and ep.outcome.tolist() == [3.0]
        assert ep.trajectory.rewards == [1.0, -np.inf, 1.0]
    # the episode replays (rewards -inf = -inf) without a mismatch
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReplayWarning)
        result = replay_episode(first, InfRewardEnv)
    assert result.check.compared == "trajectory rewards" and result.check.matched is True


def test_a_non_finite_env_reward_in_the_active_reward_wrapper_and_an_oracle_of_it() -> None:
    rates_return = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=0.1, seed=0)
    learner = arl.ActiveRewardLearner(arl.GPRewardModel(1), rates_return)
    env = ActiveRewardWrapper(InfRewardEnv(), EpisodeLength(), learner, auto_update=False)
    with pytest.warns(RuntimeWarning, match=r"^env reward: "):
        ep = run(env)
    assert ep.true_return is None and env.pending == []
    with pytest.raises(ValueRangeError, match=r"^reward_fn: expected a finite number.*None"):
        rates_return.rate(ep)


def test_finite_rewards_keep_their_true_return_and_give_no_warning() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        ep = run(OutcomeWrapper(gym.make("CartPole-v1"), FinalObservation(index=[0, 2])))
    assert ep.true_return == 11.0 and type(ep.true_return) is float
