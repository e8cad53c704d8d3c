"""Outcome extractors against values computed by hand."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from arl_wrappers import Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.outcomes import (
    Concat,
    EpisodeLength,
    FinalGoalOffset,
    FinalObservation,
    InfoStatistic,
    ObservationStatistic,
    OutcomeFn,
    OutcomeFunction,
    compute_outcome,
    info_final,
    info_mean,
    info_sum,
    outcome_dim,
)


@pytest.fixture
def traj() -> Trajectory:
    # T = 3 steps: 4 observations of length 5, 3 actions, 3 rewards, 3 infos
    obs = [np.arange(5.0) + 10 * t for t in range(4)]
    return Trajectory(
        observations=obs,
        actions=[np.array([0.1 * t, -0.1 * t]) for t in range(3)],
        rewards=[-1.0, -2.0, -0.5],
        infos=[
            {"dist": 0.5, "vec": np.array([1.0, 2.0])},
            {"dist": 0.25, "vec": np.array([3.0, -1.0])},
            {"dist": 0.125, "vec": np.array([0.0, 5.0])},
        ],
    )


@pytest.fixture
def dict_traj() -> Trajectory:
    obs = [
        {
            "observation": np.zeros(4),
            "achieved_goal": np.array([0.0, 0.0, 0.0]),
            "desired_goal": np.array([1.0, 2.0, 3.0]),
        },
        {
            "observation": np.ones(4),
            "achieved_goal": np.array([0.5, 1.5, 4.0]),
            "desired_goal": np.array([1.0, 2.0, 3.0]),
        },
    ]
    return Trajectory(observations=obs, actions=[np.zeros(2)], rewards=[0.0], infos=[{}])


def test_final_observation_full_and_slices(traj):
    assert FinalObservation()(traj).tolist() == [30.0, 31.0, 32.0, 33.0, 34.0]
    assert FinalObservation(index=slice(1, 3))(traj).tolist() == [31.0, 32.0]
    assert FinalObservation(index=[4, 0])(traj).tolist() == [34.0, 30.0]
    assert FinalObservation(index=2)(traj).tolist() == [32.0]
    assert FinalObservation(index=slice(-2, None))(traj).tolist() == [33.0, 34.0]


def test_observation_statistics(traj):
    stacked = np.stack(traj.observations)[:, 1:3]  # (T+1, 2)
    for stat, expected in [
        ("initial", stacked[0]),
        ("mean", stacked.mean(0)),
        ("sum", stacked.sum(0)),
        ("min", stacked.min(0)),
        ("max", stacked.max(0)),
    ]:
        got = ObservationStatistic(index=slice(1, 3), statistic=stat)(traj)
        np.testing.assert_allclose(got, expected)


def test_dims_known_in_advance_or_from_the_space():
    space = gym.spaces.Box(-1, 1, shape=(10,))
    assert FinalObservation(index=slice(8, 10)).dim == 2
    assert FinalObservation(index=[1, 2, 3]).dim == 3
    assert FinalObservation(index=4).dim == 1
    assert outcome_dim(FinalObservation(index=slice(8, 10)), space) == 2
    assert outcome_dim(FinalObservation(index=[1, 2, 3]), space) == 3
    assert outcome_dim(FinalObservation(index=4), space) == 1
    assert FinalObservation().dim is None  # needs the space
    assert FinalObservation().output_dim(space) == 10
    assert FinalObservation(index=slice(-3, None)).dim is None
    assert FinalObservation(index=slice(-3, None)).output_dim(space) == 3
    assert outcome_dim(FinalObservation(index=slice(8, None)), space) == 2
    assert EpisodeLength().dim == 1
    assert info_sum("x").dim == 1 and InfoStatistic("v", dim=3).dim == 3
    assert Concat(FinalObservation(index=[0]), EpisodeLength()).dim == 2
    assert outcome_dim(Concat(FinalObservation(index=[0]), EpisodeLength()), space) == 2
    assert Concat(FinalObservation(), EpisodeLength()).output_dim(space) == 11
    assert outcome_dim(lambda t: [0.0]) is None


def test_info_statistics(traj):
    assert info_sum("dist")(traj).tolist() == [0.875]
    np.testing.assert_allclose(info_mean("dist")(traj), [0.875 / 3])
    assert info_final("dist")(traj).tolist() == [0.125]
    assert InfoStatistic("dist", "min")(traj).tolist() == [0.125]
    assert InfoStatistic("dist", "max")(traj).tolist() == [0.5]
    assert InfoStatistic("dist", "initial")(traj).tolist() == [0.5]
    assert InfoStatistic("vec", "sum", dim=2)(traj).tolist() == [4.0, 6.0]
    assert InfoStatistic("vec", "max", dim=2)(traj).tolist() == [3.0, 5.0]


def test_episode_length_and_concat(traj):
    assert EpisodeLength()(traj).tolist() == [3.0]
    fn = Concat(FinalObservation(index=[0]), info_sum("dist"), EpisodeLength())
    assert fn(traj).tolist() == [30.0, 0.875, 3.0]


def test_user_callable(traj):
    energy = OutcomeFunction(lambda t: np.sum(np.square(t.actions), axis=0), dim=2, name="energy")
    # Σ_t a_t² per action dimension: (0 + 0.01 + 0.04) each
    np.testing.assert_allclose(energy(traj), [0.05, 0.05])
    assert isinstance(energy, OutcomeFn) and isinstance(FinalObservation(), OutcomeFn)
    with pytest.raises(ShapeError, match="energy"):
        OutcomeFunction(lambda t: [1.0, 2.0, 3.0], dim=2, name="energy")(traj)


def test_dict_observations(dict_traj):
    assert FinalObservation(key="achieved_goal")(dict_traj).tolist() == [0.5, 1.5, 4.0]
    assert FinalObservation(key="observation", index=[0])(dict_traj).tolist() == [1.0]
    assert FinalGoalOffset()(dict_traj).tolist() == [-0.5, -0.5, 1.0]
    space = gym.spaces.Dict(
        {
            "observation": gym.spaces.Box(-1, 1, (4,)),
            "achieved_goal": gym.spaces.Box(-1, 1, (3,)),
            "desired_goal": gym.spaces.Box(-1, 1, (3,)),
        }
    )
    assert FinalObservation(key="observation").output_dim(space) == 4
    assert FinalGoalOffset().output_dim(space) == 3
    with pytest.raises(ConfigurationError, match="key"):
        FinalObservation()(dict_traj)  # a dict observation needs a key
    with pytest.raises(ConfigurationError, match="nope"):
        FinalObservation(key="nope")(dict_traj)
    with pytest.raises(ConfigurationError, match="nope"):
        FinalObservation(key="nope").output_dim(space)


def test_errors_name_the_problem(traj):
    with pytest.raises(ConfigurationError, match="'missing'"):
        info_sum("missing")(traj)
    with pytest.raises(ConfigurationError, match="statistic"):
        InfoStatistic("dist", "median")
    with pytest.raises(ConfigurationError, match="index"):
        FinalObservation(index="abc")  # type: ignore[arg-type]
    with pytest.raises(ValueRangeError, match="non-finite"):
        compute_outcome(lambda t: [np.nan], traj)
    with pytest.raises(ShapeError, match=r"expected \(2,\)"):
        compute_outcome(FinalObservation(), traj, dim=2)
    with pytest.raises(ShapeError):
        compute_outcome(lambda t: np.zeros((2, 2)), traj)
    with pytest.raises(ValueRangeError, match="numbers"):
        compute_outcome(lambda t: "abc", traj)
    with pytest.raises(ConfigurationError):
        Concat()


def test_compute_outcome_accepts_scalars_and_lists(traj):
    out = compute_outcome(lambda t: len(t.actions), traj)
    assert out.dtype == np.float64 and out.tolist() == [3.0]


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 8),
    t=st.integers(0, 5),
    data=st.data(),
)
def test_final_observation_matches_numpy_indexing(n, t, data):
    rng = np.random.default_rng(n * 31 + t)
    obs = [rng.normal(size=n) for _ in range(t + 1)]
    idx = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=n))
    fn = FinalObservation(index=idx)
    assert fn.dim == len(idx) == outcome_dim(fn, gym.spaces.Box(-1e9, 1e9, (n,)))
    np.testing.assert_array_equal(fn(Trajectory(observations=obs)), obs[-1][idx])
