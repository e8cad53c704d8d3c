"""Saved-state checks of the reward models, and input checks found with them (audit A).

Answers states (``frozen``, comparison rows, MAX_ABS, step lengths), a state's
configuration against the receiving model's, a step model whose p comes from its first
episodes (never from refused input or a query), input kinds of the step model,
``difference_moments`` and the ``observe`` flag.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
import torch

from arl_wrappers import GPRewardModel, StepRewardModel
from arl_wrappers.errors import (
    ConfigurationError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.step_model import StepBatch

PROBE = np.array([[0.1, -0.2], [1.0, 0.5]])


def _same(a: Any, b: Any) -> bool:
    """Exact equality of two state_dict() values."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return (
            isinstance(b, list | tuple)
            and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and bool(torch.equal(a, b))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and np.array_equal(a, b)
    return type(a) is type(b) and a == b


def _gp_with_comparisons(**kwargs: Any) -> GPRewardModel:
    rng = np.random.default_rng(0)
    model = GPRewardModel(2, **kwargs)
    model.add(rng.normal(size=(4, 2)), rng.normal(size=4))
    model.add_comparisons(rng.normal(size=(3, 2)), rng.normal(size=(3, 2)), [1.0, 0.0, 1.0])
    model.set_hyperparameters(lengthscale=[0.8, 1.2], outputscale=1.3, noise=0.05)
    return model


def _step_with_comparisons(**kwargs: Any) -> StepRewardModel:
    rng = np.random.default_rng(1)
    model = StepRewardModel(step_dim=2, **kwargs)
    model.add([rng.normal(size=(t, 2)) for t in (3, 1, 4)], rng.normal(size=3))
    model.add_comparisons(
        [rng.normal(size=(3, 2)), rng.normal(size=(1, 2))],
        [rng.normal(size=(4, 2)), rng.normal(size=(2, 2))],
        [1.0, 0.5],
    )
    model.set_hyperparameters(lengthscale=[0.8, 1.2], outputscale=1.3, noise=0.05)
    return model


def _receiver() -> GPRewardModel:
    """A model of the same configuration with other data, to load states into."""
    model = GPRewardModel(2)
    model.add(np.array([[3.0, 3.0], [-2.0, 1.0]]), [5.0, -1.0])
    return model


def _frozen_state() -> dict[str, Any]:
    """A valid state with ``frozen`` sites (a fantasised comparison's model)."""
    model = _gp_with_comparisons()
    fantasy = model.condition_comparisons(np.array([[0.3, 0.3]]), np.array([[-0.5, 0.2]]), [1.0])
    state = fantasy.state_dict()
    assert state["answers"]["frozen"] is not None
    return state


# ------------------------------------------------------ 1: answers states
def _frozen_cases() -> list[tuple[str, Any, type[Exception], str]]:
    c = 4  # three comparisons and the fantasised one
    ones = torch.ones(c, dtype=torch.float64)
    return [
        ("NaN target", [torch.full((c,), float("nan"), dtype=torch.float64), ones], ValueRangeError,
         "state: answers frozen targets expected finite"),
        ("inf noise", [ones, torch.full((c,), float("inf"), dtype=torch.float64)], ValueRangeError,
         "state: answers frozen noises expected finite"),
        ("negative noise", [ones, -ones], ValueRangeError,
         "state: answers frozen noises expected values > 0, got -1"),
        ("zero noise", [ones, torch.zeros(c, dtype=torch.float64)], ValueRangeError,
         "state: answers frozen noises expected values > 0, got 0"),
        ("wrong length", [torch.ones(5, dtype=torch.float64)] * 2, ShapeError,
         r"state: answers frozen targets expected \(4,\) floats"),
        ("2-D", [ones[None], ones[None]], ShapeError,
         r"state: answers frozen targets expected \(4,\)"),
        ("integers", [ones, torch.ones(c, dtype=torch.long)], ShapeError,
         r"state: answers frozen noises expected \(4,\) floats"),
        ("a string", "xyz", StoreError, "state: answers frozen expected None or two tensors"),
        ("an int", 5, StoreError, "state: answers frozen expected None or two tensors"),
        ("three tensors", [ones, ones, ones], StoreError, "state: answers frozen expected None"),
        ("lists", [[1.0] * c, [1.0] * c], StoreError, "state: answers frozen expected None"),
    ]  # fmt: skip


@pytest.mark.parametrize(("how", "frozen", "error", "message"), _frozen_cases())
def test_a_bad_frozen_entry_is_refused_and_the_model_is_unchanged(how, frozen, error, message):
    state = _frozen_state()
    state["answers"]["frozen"] = frozen
    model = _receiver()
    before = model.state_dict()
    with pytest.raises(error, match="^" + message):
        model.load_state_dict(state)
    assert _same(model.state_dict(), before)


def test_a_valid_frozen_state_loads_and_predicts_as_the_fantasy():
    model = _gp_with_comparisons()
    fantasy = model.condition_comparisons(np.array([[0.3, 0.3]]), np.array([[-0.5, 0.2]]), [1.0])
    back = _receiver()
    back.load_state_dict(fantasy.state_dict())
    for a, b in zip(fantasy.predict(PROBE), back.predict(PROBE), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert back.n_comparisons == 4 and bool(torch.isfinite(back.predict(PROBE)[0]).all())


def _comparison_cases() -> list[tuple[str, Any, type[Exception], str]]:
    f64 = {"dtype": torch.float64}
    return [
        ("5 rows for 3 labels", {"features": torch.zeros(5, 2, **f64)}, ShapeError,
         r"state: answers comp_a features expected shape \(3, 2\), 3 rows, got \(5, 2\)"),
        ("3 columns", {"features": torch.zeros(3, 3, **f64)}, ShapeError,
         r"state: answers comp_a features expected shape \(3, 2\)"),
        ("1e200 > MAX_ABS", {"features": torch.full((3, 2), 1e200, **f64)}, ValueRangeError,
         r"state: answers comp_a features: expected \|values\| <= 1e\+100, got 1e\+200"),
        ("NaN", {"features": torch.full((3, 2), float("nan"), **f64)}, ValueRangeError,
         "state: answers comp_a features expected finite values"),
        ("integers", {"features": torch.zeros(3, 2, dtype=torch.long)}, StoreError,
         "state: answers comp_a features expected floats"),
        ("an extra key", {"features": torch.zeros(3, 2, **f64), "lengths": torch.ones(3)},
         StoreError, "state: answers comp_a expected packed inputs with the keys features"),
        ("not packed", torch.zeros(3, 2, **f64), StoreError,
         "state: answers comp_a expected packed inputs"),
    ]  # fmt: skip


@pytest.mark.parametrize(("how", "packed", "error", "message"), _comparison_cases())
def test_compared_inputs_need_one_row_per_comparison_within_max_abs(how, packed, error, message):
    state = _gp_with_comparisons().state_dict()
    state["answers"]["comp_a"] = packed
    model = _receiver()
    before = model.state_dict()
    with pytest.raises(error, match="^" + message):
        model.load_state_dict(state)
    assert _same(model.state_dict(), before)
    # at the bound itself the state loads
    ok = _gp_with_comparisons().state_dict()
    ok["answers"]["comp_a"] = {"features": torch.full((3, 2), 1e100, dtype=torch.float64)}
    _receiver().load_state_dict(ok)


def test_duplicate_rater_names_are_refused():
    model = GPRewardModel(2)
    model.add(np.zeros((2, 2)), [1.0, 2.0], raters=["ann", "bob"])
    state = model.state_dict()
    state["answers"]["raters"] = ["ann", "ann"]
    with pytest.raises(StoreError, match=r"^state: answers raters expected distinct names"):
        GPRewardModel(2).load_state_dict(state)


def _lengths_cases() -> list[tuple[str, Any, type[Exception], str]]:
    return [
        ("missing", None, StoreError,
         "state: answers comp_a expected packed inputs with the keys features, lengths"),
        ("floats", torch.tensor([3.0, 1.0]), StoreError,
         "state: answers comp_a lengths expected an integer tensor"),
        ("bools", torch.tensor([True, True]), StoreError,
         "state: answers comp_a lengths expected an integer tensor"),
        ("a list", [3, 1], StoreError, "state: answers comp_a lengths expected an integer tensor"),
        ("three entries", torch.tensor([2, 1, 1]), ShapeError,
         r"state: answers comp_a lengths expected shape \(2,\), got \(3,\)"),
        ("sum too large", torch.tensor([5, 5]), ShapeError,
         r"state: answers comp_a features expected shape \(10, 2\), 10 rows \(the steps"),
        ("an empty episode", torch.tensor([0, 4]), ValueRangeError,
         "state: answers comp_a lengths expected values >= 1, got 0"),
        ("negative", torch.tensor([-1, 5]), ValueRangeError,
         "state: answers comp_a lengths expected values >= 1, got -1"),
    ]  # fmt: skip


@pytest.mark.parametrize(("how", "lengths", "error", "message"), _lengths_cases())
def test_step_comparison_lengths_are_checked(tmp_path, how, lengths, error, message):
    state = _step_with_comparisons().state_dict()
    packed = dict(state["answers"]["comp_a"])
    if lengths is None:
        del packed["lengths"]
    else:
        packed["lengths"] = lengths
    state["answers"]["comp_a"] = packed
    model = StepRewardModel(step_dim=2)
    model.add([np.ones((2, 2))], [1.0])
    before = model.state_dict()
    with pytest.raises(error, match="^" + message):
        model.load_state_dict(state)
    assert _same(model.state_dict(), before)
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    with pytest.raises(StoreError, match=r"^path: .*bad\.pt is not a valid StepRewardModel file: "):
        StepRewardModel.load(path)


def test_step_states_with_comparisons_still_round_trip(tmp_path):
    model = _step_with_comparisons(aggregate="mean")
    probe = [np.zeros((2, 2)), np.ones((3, 2))]
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = StepRewardModel.load(path)
    for a, b in zip(model.predict(probe), loaded.predict(probe), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    state = model.condition_comparisons([np.zeros((2, 2))], [np.ones((1, 2))], [0.0]).state_dict()
    assert state["answers"]["frozen"][0].shape == (3,)
    state["answers"]["frozen"] = [state["answers"]["frozen"][0], -state["answers"]["frozen"][1]]
    with pytest.raises(ValueRangeError, match="^state: answers frozen noises expected values > 0"):
        StepRewardModel(step_dim=2, aggregate="mean").load_state_dict(state)


@pytest.mark.parametrize("which", ["gp frozen int", "step no lengths", "step NaN frozen"])
def test_load_names_path_for_bad_answers(tmp_path, which):
    if which == "gp frozen int":
        cls: type[GPRewardModel] = GPRewardModel
        state = _gp_with_comparisons().state_dict()
        state["answers"]["frozen"] = 5
        inner = "state: answers frozen expected None or two tensors"
    elif which == "step no lengths":
        cls = StepRewardModel
        state = _step_with_comparisons().state_dict()
        state["answers"]["comp_b"] = {"features": state["answers"]["comp_b"]["features"]}
        inner = "state: answers comp_b expected packed inputs"
    else:
        cls = StepRewardModel
        state = _step_with_comparisons().state_dict()
        state["answers"]["frozen"] = [
            torch.full((2,), float("nan"), dtype=torch.float64),
            torch.ones(2, dtype=torch.float64),
        ]
        inner = "state: answers frozen targets expected finite values"
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    with pytest.raises(StoreError, match=r"^path: .*bad\.pt is not a valid \w+ file: " + inner):
        cls.load(path)


# ------------------------------------------- 2: p from the first accepted episodes
def _refused_calls() -> list[tuple[str, Any, type[Exception], str]]:
    nan = [np.full((2, 3), np.nan)]
    ok = [np.zeros((2, 3))]
    return [
        ("add NaN", lambda m: m.add(nan, [1.0]), ValueRangeError, "outcomes"),
        ("add ratings", lambda m: m.add(ok, [1.0, 2.0]), ShapeError, "ratings"),
        ("add rating NaN", lambda m: m.add(ok, [np.nan]), ValueRangeError, "ratings"),
        ("add raters", lambda m: m.add(ok, [1.0], raters=["a", "b"]), ShapeError, "raters"),
        ("add observe", lambda m: m.add(ok, [1.0], observe="no"), ConfigurationError, "observe"),
        ("observe NaN", lambda m: m.observe(nan), ValueRangeError, "outcomes"),
        ("compare b dim", lambda m: m.add_comparisons(ok, [np.zeros((2, 2))], [1.0]),
         ShapeError, "outcomes_b"),
        ("compare labels", lambda m: m.add_comparisons(ok, ok, [0.7]), ValueRangeError, "labels"),
        ("compare rows", lambda m: m.add_comparisons(ok, ok + ok, [1.0]), ShapeError, "outcomes_b"),
        ("compare observe", lambda m: m.add_comparisons(ok, ok, [1.0], observe="yes"),
         ConfigurationError, "observe"),
    ]  # fmt: skip


@pytest.mark.parametrize(("how", "call", "error", "name"), _refused_calls())
def test_a_refused_call_does_not_fix_the_step_dimension(how, call, error, name):
    model = StepRewardModel(standardize=False, scale_outcomes=False)
    with pytest.raises(error, match="^" + name):
        call(model)
    assert model.step_dim is None and model.outcome_dim is None
    assert model.n_ratings == 0 and model.n_comparisons == 0 and model.n_observed == 0
    # the model still takes episodes of another p, and equals a model built for it
    rng = np.random.default_rng(4)
    x, y = [rng.normal(size=(t, 2)) for t in (2, 3)], np.array([1.0, -0.5])
    model.add(x, y)
    eager = StepRewardModel(2, standardize=False, scale_outcomes=False)
    eager.add(x, y)
    assert model.step_dim == 2 and model.n_ratings == 2 and model.n_observed == 5
    probe = [rng.normal(size=(3, 2))]
    for a, b in zip(model.predict(probe), eager.predict(probe), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_first_comparisons_and_observe_fix_the_step_dimension():
    rng = np.random.default_rng(5)
    a, b = [rng.normal(size=(2, 3))], [rng.normal(size=(4, 3))]
    lazy, eager = StepRewardModel(), StepRewardModel(3)
    for model in (lazy, eager):
        model.add_comparisons(a, b, [1.0])
    assert lazy.step_dim == 3 and lazy.n_comparisons == 1 and lazy.n_observed == 6
    lazy_obs, eager_obs = StepRewardModel(), StepRewardModel(3)
    for model in (lazy_obs, eager_obs):
        model.observe(b)
    assert lazy_obs.step_dim == 3 and lazy_obs.n_observed == 4
    np.testing.assert_array_equal(lazy_obs._stats.mean, eager_obs._stats.mean)
    for x, y in ((lazy, eager), (lazy_obs, eager_obs)):
        np.testing.assert_array_equal(x._stats.mean, y._stats.mean)
        np.testing.assert_array_equal(x._stats.m2, y._stats.m2)


_QUERIES = [
    ("predict", lambda m, e: m.predict(e, observation_noise=True)),
    ("mean", lambda m, e: m.mean(e)),
    ("posterior", lambda m, e: (m.posterior(e).mean, m.posterior(e).variance)),
    ("condition", lambda m, e: m.condition(e, [1.0, -2.0]).predict(e)),
    ("step_mean", lambda m, e: m.step_mean(e[0])),
    ("step_rewards", lambda m, e: m.step_rewards(e)),
    ("difference_moments", lambda m, e: m.difference_moments(e, e[::-1])[:2]),
    (
        "condition_comparisons",
        lambda m, e: m.condition_comparisons(e, e[::-1], [1.0, 0.0]).predict(e),
    ),
]


def _flat(value: Any) -> np.ndarray:
    if isinstance(value, tuple | list):
        return np.concatenate([_flat(v) for v in value])
    return np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value).ravel()


@pytest.mark.parametrize(("name", "query"), _QUERIES)
def test_a_query_before_the_step_dimension_is_known_answers_the_prior_and_builds_nothing(
    name, query
):
    """As GPRewardModel before any data: the prior (here of the query's p), and p stays
    unknown (before, the query fixed it: a later add of another p was refused)."""
    rng = np.random.default_rng(6)
    episodes = [rng.normal(size=(2, 5)), rng.normal(size=(3, 5))]
    lazy = StepRewardModel(aggregate="mean")
    got = _flat(query(lazy, episodes))
    want = _flat(query(StepRewardModel(5, aggregate="mean"), episodes))
    np.testing.assert_allclose(got, want, rtol=0, atol=0)
    assert np.all(np.isfinite(got))
    assert lazy.step_dim is None and lazy.n_ratings == 0 and lazy.n_observed == 0
    lazy.add([np.zeros((2, 2))], [1.0])  # p is still free: 2, not the query's 5
    assert lazy.step_dim == 2


def test_the_dense_prior_is_zero_per_step_before_any_episode():
    lazy = StepRewardModel()
    np.testing.assert_array_equal(lazy.step_mean(np.ones((3, 4))).numpy(), np.zeros(3))
    mean, std = lazy.predict([np.zeros((2, 4))])
    # sum aggregate, default outputscale 1: var = Σ_tt' k(ψ_t, ψ_t') = 4 for equal steps
    np.testing.assert_allclose(mean.numpy(), [0.0])
    np.testing.assert_allclose(std.numpy(), [2.0], rtol=1e-6)
    with pytest.raises(ValueRangeError, match="^features: expected finite"):
        lazy.step_mean(np.full((1, 4), np.nan))
    assert lazy.step_dim is None


def test_as_outcomes_checks_without_building():
    model = StepRewardModel()
    batch = model.as_outcomes([np.ones((2, 4)), np.zeros((1, 4))])
    assert tuple(batch.features.shape) == (3, 4) and batch.lengths.tolist() == [2, 1]
    assert model.step_dim is None
    with pytest.raises(ValueRangeError, match="^episodes"):
        model.as_outcomes([np.full((1, 4), np.inf)], "episodes")


# ----------------------------------------------------- 3: input kinds
_BAD_EPISODES = [
    ("strings", [np.array([["1.5", "2.0"], ["3", "4"]])], "dtype <U3"),
    ("a string array", np.array([["1.5", "2.0"], ["3", "4"]]), "dtype <U3"),
    ("complex", [np.array([[1 + 2j, 2], [3, 4j]])], "dtype complex128"),
    ("a complex tensor", torch.tensor([[1 + 2j, 2], [3, 4j]]), "complex"),
    ("None entries", [[[1.0, None], [2.0, 3.0]]], "type NoneType"),
    ("str entries", [[[1.0, "2"], [2.0, 3.0]]], "numbers"),
]


@pytest.mark.parametrize(("how", "episodes", "what"), _BAD_EPISODES)
def test_step_inputs_refuse_strings_and_complex_as_the_gp_model(how, episodes, what):
    for step_dim in (2, None):
        model = StepRewardModel(step_dim=step_dim)
        with pytest.raises(ValueRangeError, match=f"^outcomes: .*{what}"):
            model.add(episodes, [1.0])
        with pytest.raises(ValueRangeError, match=f"^outcomes: .*{what}"):
            model.observe(episodes)
        assert model.n_ratings == 0 and model.n_observed == 0 and model.step_dim == step_dim
    gp = GPRewardModel(2)
    with pytest.raises(ValueRangeError, match="^outcomes: expected"):
        gp.add(np.array([["1.5", "2.0"], ["3", "4"]]), [1.0, 2.0])


def test_step_batch_and_step_features_refuse_complex_and_strings():
    model = StepRewardModel(step_dim=2)
    model.add([np.zeros((2, 2))], [1.0])
    batch = StepBatch(torch.ones(2, 2, dtype=torch.complex128), torch.tensor([2]))
    with pytest.raises(ValueRangeError, match="^outcomes: expected real numbers"):
        model.add(batch, [1.0])
    with pytest.raises(
        ValueRangeError, match="^features: expected numbers, got an array of dtype <U"
    ):
        model.step_mean(np.array([["1.5", "2.0"]]))
    with pytest.raises(ValueRangeError, match="^features: expected real numbers"):
        model.step_mean(torch.ones(1, 2, dtype=torch.complex64))
    assert model.n_ratings == 1
    # real numbers in any numeric dtype still pass, and give the float64 result
    ref = model.step_mean(np.array([[1.0, 2.0]]))
    torch.testing.assert_close(model.step_mean(np.array([[1, 2]])), ref, rtol=0, atol=0)
    torch.testing.assert_close(
        model.step_mean(torch.tensor([[1.0, 2.0]], dtype=torch.float32)), ref, rtol=0, atol=0
    )


# ------------------------------------------- 4: a state's config against the model's
def _saved(**config: Any) -> GPRewardModel:
    rng = np.random.default_rng(0)
    model = GPRewardModel(2, **config)
    model.add(rng.normal(size=(6, 2)), rng.normal(size=6))
    ls = [0.5, 2.0] if model.ard else 0.7
    model.set_hyperparameters(lengthscale=ls, outputscale=1.0, noise=1e-6)
    return model


_CONFIGS = [
    ({"noise_floor": 1e-8}, {}, "state: config noise_floor is 1e-08, the model's is 0.0001"),
    ({"standardize": False}, {}, "state: config standardize is False, the model's is True"),
    ({}, {"standardize": False}, "state: config standardize is True, the model's is False"),
    ({"ard": False}, {}, "state: config ard is False, the model's is True"),
    ({}, {"ard": False}, "state: config ard is True, the model's is False"),
    ({"rater_model": "pooled"}, {},
     "state: config rater_model is 'pooled', the model's is 'affine'"),
    ({}, {"tie_comparison_noise": False}, "state: config tie_comparison_noise is True"),
]  # fmt: skip


@pytest.mark.parametrize(("saved", "receiving", "message"), _CONFIGS)
def test_a_state_of_another_config_is_refused(saved, receiving, message):
    state = _saved(**saved).state_dict()
    model = GPRewardModel(2, **receiving)
    model.add(np.array([[1.0, 1.0]]), [2.0])
    before = model.state_dict()
    with pytest.raises(StoreError, match="^" + message.replace("(", r"\(")):
        model.load_state_dict(state)
    assert _same(model.state_dict(), before)
    # the same configuration loads, and predicts as the saved model
    same = GPRewardModel(2, **saved)
    same.load_state_dict(state)
    for a, b in zip(_saved(**saved).predict(PROBE), same.predict(PROBE), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_load_builds_from_the_state_config(tmp_path):
    model = _saved(noise_floor=1e-8, standardize=False, ard=False, seed=4, rater_model="noise")
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = GPRewardModel.load(path)
    assert (loaded.noise_floor, loaded.standardize, loaded.ard, loaded.seed) == (
        1e-8,
        False,
        False,
        4,
    )
    assert loaded.rater_model == "noise" and loaded.noise == pytest.approx(model.noise, rel=1e-12)
    for a, b in zip(model.predict(PROBE), loaded.predict(PROBE), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_config_read_back_with_tuples_or_numpy_values_still_matches():
    state = _saved(hyperpriors={"noise": (-2.0, 1.0)}, seed=2).state_dict()
    state["config"]["hyperpriors"] = {"noise": (np.float64(-2.0), 1.0)}
    state["config"]["seed"] = np.int64(2)
    model = GPRewardModel(2, hyperpriors={"noise": (-2.0, 1.0)}, seed=2)
    model.load_state_dict(state)
    assert model.n_ratings == 6


@pytest.mark.parametrize(
    "settings",
    [{"seed": 3}, {"n_restarts": 1}, {"method": "exact"}, {"hyperpriors": {"noise": (-2.0, 1.0)}}],
)
def test_a_state_loads_into_a_model_with_other_fit_settings(settings):
    saved = _saved(**settings)
    model = GPRewardModel(2)  # the settings of later fits are the receiving model's
    model.load_state_dict(saved.state_dict())
    for a, b in zip(saved.predict(PROBE), model.predict(PROBE), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (model.seed, model.n_restarts, model.method) == (0, 2, "auto")


def test_a_step_state_of_another_config_is_refused(tmp_path):
    model = StepRewardModel(2, method="exact", n_inducing=8, fit_steps=50, max_iter=20)
    model.add([np.zeros((2, 2)), np.ones((3, 2))], [1.0, 2.0])
    state = model.state_dict()
    message = "state: config standardize is True, the model's is False"
    for step_dim in (2, None):
        other = StepRewardModel(step_dim, standardize=False)
        with pytest.raises(StoreError, match="^" + message):
            other.load_state_dict(state)
        assert other.step_dim == step_dim and other.n_ratings == 0
    same = StepRewardModel()  # p from the state; fit and method settings its own
    same.load_state_dict(state)
    assert same.step_dim == 2 and same.n_ratings == 2
    probe = [np.full((2, 2), 0.5)]
    torch.testing.assert_close(same.predict(probe)[0], model.predict(probe)[0])
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = StepRewardModel.load(path)
    for key in ("method", "n_inducing", "fit_steps", "max_iter"):
        assert getattr(loaded, key) == getattr(model, key)
    torch.testing.assert_close(loaded.predict(probe)[0], model.predict(probe)[0], rtol=0, atol=0)


def test_a_step_state_with_scaling_keys_in_its_config_is_refused(tmp_path):
    model = StepRewardModel(2)
    model.add([np.zeros((2, 2))], [1.0])
    state = model.state_dict()
    state["config"]["method"] = "exact"
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    with pytest.raises(StoreError, match=r"^path: .*state: config expected none of the keys"):
        StepRewardModel.load(path)


# ------------------------------------------------------- 5: difference_moments
def test_difference_moments_checks_its_inputs_and_matches_the_closed_form():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(5, 3)), rng.normal(size=5)
    ls, os_, beta = np.array([0.7, 1.3, 1.0]), 1.5, 0.1
    model = GPRewardModel(3, standardize=False, scale_outcomes=False)
    model.add(x, y)
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=beta)

    def k(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return os_ * np.exp(-0.5 * (((a[:, None] - b[None]) / ls) ** 2).sum(-1))

    a, b = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    solve = np.linalg.solve(k(x, x) + beta * np.eye(5), np.column_stack([y, k(x, a), k(x, b)]))
    mean_a, mean_b = k(a, x) @ solve[:, 0], k(b, x) @ solve[:, 0]
    cov = k(np.vstack([a, b]), np.vstack([a, b])) - np.vstack([k(a, x), k(b, x)]) @ solve[:, 1:]
    want_var = np.diag(cov)[:2] + np.diag(cov)[2:] - 2 * np.diag(cov[:2, 2:])
    for form_a, form_b in (
        (a, b),  # NumPy arrays: a TypeError before
        (torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)),
        (a.tolist(), b.tolist()),
    ):
        mean, var, cnoise = model.difference_moments(form_a, form_b)
        np.testing.assert_allclose(mean.numpy(), mean_a - mean_b, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(var.numpy(), want_var, rtol=1e-5, atol=1e-6)
        assert cnoise == model.comparison_noise
    one = model.difference_moments(torch.tensor(a[0]), torch.tensor(b[0]))  # one (3,) row
    np.testing.assert_allclose(one[0].numpy(), (mean_a - mean_b)[:1], rtol=1e-10)
    np.testing.assert_allclose(one[1].numpy(), want_var[:1], rtol=1e-8)
    with pytest.raises(ShapeError, match=r"^outcomes_b: expected 2 rows like outcomes_a, got 1"):
        model.difference_moments(a, b[:1])
    with pytest.raises(ShapeError, match=r"^outcomes_b: expected shape \(N, 3\)"):
        model.difference_moments(a, np.zeros((2, 2)))
    with pytest.raises(ValueRangeError, match="^outcomes_a: expected finite"):
        model.difference_moments(np.full((1, 3), np.nan), b[:1])
    with pytest.raises(ValueRangeError, match="^outcomes_a: expected numbers"):
        model.difference_moments(np.array([["1", "2", "3"]]), b[:1])


def test_condition_comparisons_refuses_mismatched_rows_naming_outcomes_b():
    model = _gp_with_comparisons()
    with pytest.raises(ShapeError, match="^outcomes_b: expected 2 rows like outcomes_a, got 1"):
        model.condition_comparisons(np.zeros((2, 2)), np.ones((1, 2)), [1.0, 0.0])


# --------------------------------------------------------- 6: the observe flag
@pytest.mark.parametrize("flag", ["yes", "", 1, 0, None, 1.0])
def test_observe_must_be_a_bool_in_add_and_add_comparisons(flag):
    model = GPRewardModel(2)
    with pytest.raises(ConfigurationError, match="^observe: expected True or False"):
        model.add(np.zeros((1, 2)), [1.0], observe=flag)
    with pytest.raises(ConfigurationError, match="^observe: expected True or False"):
        model.add_comparisons(np.zeros((1, 2)), np.ones((1, 2)), [1.0], observe=flag)
    assert model.n_ratings == 0 and model.n_comparisons == 0 and model.n_observed == 0
    model.add(np.zeros((1, 2)), [1.0], observe=np.False_)
    model.add_comparisons(np.zeros((1, 2)), np.ones((1, 2)), [1.0], observe=np.True_)
    assert model.n_ratings == 1 and model.n_comparisons == 1 and model.n_observed == 2


def test_copy_of_state_is_not_needed_by_callers():
    """load_state_dict leaves the caller's state as it was (it checks a copy)."""
    model = _gp_with_comparisons()
    state = model.state_dict()
    kept = copy.deepcopy(state)
    _receiver().load_state_dict(state)
    assert _same(state, kept)
