"""Audit fixes (J D3/D6/D7/D10/D11/D2, K 1-2, L D4): the learner's int arguments and
oracle answers, a refused update's scaling statistics, the store's MAX_ABS bounds,
text a store cannot keep, the model's outcome_dim / observation_noise checks, and
saved states outside the bounds fit keeps."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers import acquisition as acq
from arl_wrappers.errors import ConfigurationError, StoreError, ValueRangeError
from arl_wrappers.oracle import RaterPanel
from arl_wrappers.store import RatingStore


def _learner(**kw: Any) -> arl.ActiveRewardLearner:
    return arl.ActiveRewardLearner(arl.GPRewardModel(1), arl.NoisyOracle(lambda e: 0.0), **kw)


# ------------------------------------------------------------ J D3: int arguments


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("history", True),
        ("history", 10**30),
        ("history", 2.0),
        ("max_queries", False),
        ("max_queries", -1),
        ("max_queries_per_iteration", True),
        ("max_queries_per_iteration", "3"),
    ],
)
def test_learner_refuses_bools_and_huge_ints(key: str, value: Any) -> None:
    with pytest.raises(ConfigurationError, match=f"^{key}: "):
        _learner(**{key: value})


def test_learner_accepts_numpy_ints() -> None:
    lr = _learner(
        history=np.int64(2), max_queries=np.int64(5), max_queries_per_iteration=np.int32(1)
    )
    assert lr._past.maxlen == 2 and lr.history == 2 and type(lr.history) is int
    assert lr.max_queries == 5 and lr.max_queries_per_iteration == 1
    assert _learner(history=None)._past.maxlen is None


# ---------------------------------------- J D6: a refused update leaves the statistics


def _episodes(tag: str, n: int = 6) -> list[arl.Episode]:
    rng = np.random.default_rng(ord(tag))
    shift = 4.0 if tag == "b" else 0.0
    return [
        arl.Episode(rng.normal(size=2) * (3 if i % 2 else 1) + shift, episode_id=f"{tag}{i}")
        for i in range(n)
    ]


def _stat_learner() -> arl.ActiveRewardLearner:
    model = arl.GPRewardModel(2, n_restarts=1, max_iter=20)
    oracle = arl.NoisyOracle(lambda ep: float(ep.outcome.sum()), noise_std=0.1, seed=0)
    lr = arl.ActiveRewardLearner(
        model, oracle, acquisition=acq.EPD(kappa=0.0), max_queries_per_iteration=2
    )
    lr.update(_episodes("a"))
    return lr


def _same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)


def test_refused_update_restores_observation_and_retry_matches() -> None:
    ref = _stat_learner()
    ref.update(_episodes("b"))
    lr = _stat_learner()
    before = lr.model.observation_state()
    with pytest.raises(arl.errors.ShapeError, match="^policy_update"):
        lr.update(_episodes("b"), policy_update=lambda r: torch.ones(3))
    assert _same_state(lr.model.observation_state(), before)
    lr.update(_episodes("b"))  # the retry observes the episodes once
    assert _same_state(lr.model.observation_state(), ref.model.observation_state())
    x = np.stack([ep.outcome for ep in _episodes("b") + _episodes("a")])
    assert torch.equal(lr.reward(x), ref.reward(x))
    assert torch.equal(lr.model.lengthscale, ref.model.lengthscale)


@pytest.mark.parametrize("answer", [math.nan, 1e200])
def test_refused_answer_restores_observation(answer: float) -> None:
    lr = _stat_learner()
    before = lr.model.observation_state()
    lr.oracle.rate = lambda ep: answer  # type: ignore[method-assign]
    with pytest.raises(ValueRangeError, match="^rating"):
        lr.update(_episodes("c"))
    assert _same_state(lr.model.observation_state(), before)


def test_update_refused_after_an_answer_restores_observation_for_the_retry() -> None:
    lr = _stat_learner()
    count, asked = lr.model.n_observed, lr.total_queries
    answers = iter([1.0, math.nan])
    lr.oracle.rate = lambda ep: next(answers)  # type: ignore[method-assign]
    with pytest.raises(ValueRangeError, match="^rating"):
        lr.update(_episodes("c"))
    assert lr.total_queries == asked + 1  # this call's first answer was stored and added
    # the statistics are as before the call (as a resume from the store sees them): the
    # retry, which continues the iteration, observes the episodes once
    assert lr.model.n_observed == count
    lr.oracle.rate = lambda ep: 1.0  # type: ignore[method-assign]
    lr.update(_episodes("c"))
    assert lr.model.n_observed == count + 6
    assert len(lr.logs[-1].queries) >= 1 and lr.logs[-1].queries[0].rating == 1.0


def test_refused_first_update_of_a_step_model_leaves_no_statistics() -> None:
    rng = np.random.default_rng(0)
    eps = [
        arl.Episode(np.zeros(1), episode_id=f"s{i}", steps=rng.normal(size=(4, 2)))
        for i in range(4)
    ]
    oracle = arl.NoisyOracle(lambda ep: 1.0, seed=0)
    lr = arl.ActiveRewardLearner(arl.StepRewardModel(), oracle)
    with pytest.raises(arl.errors.ShapeError, match="^policy_update"):
        lr.update(eps, policy_update=lambda r: torch.ones(3))
    state = lr.model.observation_state()
    assert int(state["count"]) == 0 and int(state["reservoir_seen"]) == 0
    assert state["reservoir"].shape == (0, 2)
    assert not state["mean"].any() and not state["m2"].any()


# ---------------------------------------------- J D7 / K 1: MAX_ABS in the store


@pytest.mark.parametrize(
    ("args", "name"),
    [(([0.0, 1.0], 1e200), "rating"), (([1e200, 1.0], 1.0), "outcome")],
)
def test_store_add_refuses_beyond_max_abs(args: tuple[Any, float], name: str) -> None:
    with RatingStore(":memory:") as store:
        with pytest.raises(ValueRangeError, match=f"^{name}: expected \\|"):
            store.add(*args, episode_id="big")
        assert len(store) == 0
        store.add([1e100, -1e100], -1e100, episode_id="edge")  # the bound itself is kept
        assert store.records()[0].rating == -1e100


def test_store_refuses_steps_and_comparisons_beyond_max_abs() -> None:
    big = np.full((3, 2), 1e200)
    ok = np.zeros((3, 2))
    with RatingStore(":memory:") as store:
        with pytest.raises(ValueRangeError, match="^steps: "):
            store.add([0.0], 1.0, episode_id="e", steps=big)
        with pytest.raises(ValueRangeError, match="^outcome_a: "):
            store.add_comparison([1e200], [0.0], 1.0)
        with pytest.raises(ValueRangeError, match="^outcome_b: "):
            store.add_comparison([0.0], [-1e200], 1.0)
        with pytest.raises(ValueRangeError, match="^steps_b: "):
            store.add_comparison([0.0], [0.0], 1.0, steps_a=ok, steps_b=big)
        episode = arl.Episode([0.0], episode_id="e", steps=big)
        with pytest.raises(ValueRangeError, match="^steps: "):
            store.add_episode(episode, 1.0)
        assert len(store) == 0 and store.n_comparisons() == 0


@pytest.mark.parametrize("bounds", [(0.0, 1e150), (-1e101, 0.0)])
def test_rating_range_beyond_max_abs_refused(bounds: tuple[float, float]) -> None:
    from arl_wrappers.ui import WebOracle

    with pytest.raises(ValueRangeError, match="^rating_range: "):
        RatingStore(":memory:", rating_range=bounds)
    with pytest.raises(ValueRangeError, match="^rating_range: "):
        WebOracle(rating_range=bounds, print_fn=None)
    with RatingStore(":memory:", rating_range=(-1e100, 1e100)) as store:
        assert store.rating_range == (-1e100, 1e100)


# ------------------------------------------------ J D10: an oracle's rating type


class _Duck:
    def __init__(self, answer: Any, last_rater: str | None = None) -> None:
        self.answer, self.asked = answer, 0
        if last_rater is not None:
            self.last_rater = last_rater

    def rate(self, episode: arl.Episode) -> Any:
        self.asked += 1
        return self.answer


def _duck_update(oracle: Any, store: RatingStore) -> arl.ActiveRewardLearner:
    lr = arl.ActiveRewardLearner(
        arl.GPRewardModel(1),
        oracle,
        acquisition=acq.PI(threshold=None),
        store=store,
        max_queries_per_iteration=1,
    )
    lr.update([arl.Episode([0.0], episode_id="e")])
    return lr


@pytest.mark.parametrize(
    "answer",
    [
        "5_0",
        "1e3",
        " 7 ",
        b"7",
        True,
        np.bool_(False),
        1 + 0j,
        np.complex128(2.0),
        torch.tensor(True),
        np.array(True),
    ],
    ids=repr,
)
def test_rating_that_is_not_a_real_number_refused(answer: Any) -> None:
    with RatingStore(":memory:") as store:
        with pytest.raises(ValueRangeError, match="^rating: "):
            _duck_update(_Duck(answer), store)
        assert len(store) == 0


@pytest.mark.parametrize(
    "answer", [5, 5.0, np.float32(5.0), np.int64(5), torch.tensor(5.0), np.array(5.0)], ids=repr
)
def test_real_number_ratings_still_accepted(answer: Any) -> None:
    with RatingStore(":memory:") as store:
        lr = _duck_update(_Duck(answer), store)
        assert [r.rating for r in store.records()] == [5.0]
        assert lr.model.train_ratings.tolist() == [5.0]


# ------------------------------------------------ K 2: text the store cannot keep


def test_episode_id_not_valid_unicode_refused_before_asking() -> None:
    oracle = _Duck(1.0)
    eps = [arl.Episode([float(i)], episode_id=f"ep{i}\udc80") for i in range(3)]
    with RatingStore(":memory:") as store:
        lr = arl.ActiveRewardLearner(arl.GPRewardModel(1), oracle, store=store)
        with pytest.raises(ValueRangeError, match="^episodes: item 0 episode_id"):
            lr.update(eps)
        assert oracle.asked == 0 and len(store) == 0 and lr.model.n_observed == 0


def test_oracle_name_not_valid_unicode_refused_at_construction() -> None:
    bad = arl.NoisyOracle(lambda e: 1.0, seed=0, name="bad\udc80")
    with pytest.raises(ValueRangeError, match="^oracle: "):
        arl.ActiveRewardLearner(arl.GPRewardModel(1), bad)
    panel = RaterPanel([arl.NoisyOracle(lambda e: 1.0, seed=0, name="ok"), bad])
    with pytest.raises(ValueRangeError, match="^oracle: "):
        arl.ActiveRewardLearner(arl.GPRewardModel(1), panel)


def test_last_rater_not_valid_unicode_refused_before_storing() -> None:
    with RatingStore(":memory:") as store:
        with pytest.raises(ValueRangeError, match="^oracle: last_rater"):
            _duck_update(_Duck(5.0, last_rater="x\udc80"), store)
        assert len(store) == 0
        lr = _duck_update(_Duck(5.0, last_rater="ann"), store)
        assert store.records()[0].rater == "ann" and lr.model.raters == ["ann"]


# ---------------------------------------------------- J D11 and D2: model arguments


def test_outcome_dim_too_large_names_it() -> None:
    with pytest.raises(ConfigurationError, match="^outcome_dim: "):
        arl.GPRewardModel(10**30)
    with pytest.raises(ConfigurationError, match="^outcome_dim: "):
        arl.GPRewardModel(10**6 + 1)
    with pytest.raises(ConfigurationError, match=r"^step_dim: expected an int in \[1, 1000000\]"):
        arl.StepRewardModel(step_dim=10**30)  # it named outcome_dim, not an argument here


def test_episode_outcome_beyond_max_abs_names_the_item() -> None:
    lr = _learner()
    eps = [arl.Episode([0.0], episode_id="a"), arl.Episode([1e200], episode_id="b")]
    with pytest.raises(ValueRangeError, match="^episodes: item 1 outcome: "):
        lr.update(eps)
    assert lr.model.n_observed == 0


@pytest.mark.parametrize("flag", ["no", "False", 0, 1, None])
def test_predict_observation_noise_is_a_flag(flag: Any) -> None:
    model = arl.GPRewardModel(1)
    model.add([[0.0], [1.0]], [0.0, 1.0])
    with pytest.raises(ConfigurationError, match="^observation_noise: "):
        model.predict([[0.5]], observation_noise=flag)
    step = arl.StepRewardModel()
    with pytest.raises(ConfigurationError, match="^observation_noise: "):
        step.predict([np.zeros((2, 1))], observation_noise=flag)
    for value in (True, np.bool_(True)):
        assert torch.equal(
            model.predict([[0.5]], observation_noise=value)[1],
            model.predict([[0.5]], observation_noise=True)[1],
        )


# ------------------------------------------- L D4: saved states outside fit's bounds


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 2))
    model = arl.GPRewardModel(2, n_restarts=1, max_iter=30)
    model.add(x, -(x**2).sum(1) * 10, raters=["ann"] * 4 + ["bo"] * 4)
    model.fit()
    path = tmp_path_factory.mktemp("state") / "m.pt"
    model.save(path)
    loaded = arl.GPRewardModel.load(path)  # a file save() wrote loads, unchanged
    test = rng.normal(size=(5, 2))
    assert torch.equal(loaded.mean(test), model.mean(test))
    return path


def _tampered(saved: Path, edit: Any) -> Path:
    state = torch.load(saved, weights_only=True)
    edit(state)
    path = saved.with_name("t.pt")
    torch.save(state, path)
    return path


def _put(key: str, value: Any) -> Any:
    def edit(state: dict[str, Any]) -> None:
        target = state["answers"] if key.startswith("rater_") else state
        if isinstance(value, list):
            target[key] = torch.tensor(value, dtype=torch.float64)
        else:
            target[key] = value

    return edit


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("rater_offset", [0.0, 1e300]),
        ("rater_offset", [0.0, -11.0]),
        ("rater_scale", [1.0, 1e300]),
        ("rater_scale", [1.0, 0.01]),
        ("rater_noise", [1e-9, 0.1]),
        ("rater_noise", [0.1, 1e300]),
        ("lengthscale", [1e300, 1e300]),
        ("lengthscale", [1.0, 1e-5]),
        ("outputscale", 1e7),
        ("outputscale", 1e-8),
        ("noise", 1e-9),
    ],
)
def test_load_refuses_values_outside_the_fit_bounds(saved: Path, key: str, value: Any) -> None:
    path = _tampered(saved, _put(key, value))
    with pytest.raises(StoreError, match=f"^path: .*state: (answers )?{key} expected"):
        arl.GPRewardModel.load(path)
    state = torch.load(path, weights_only=True)
    model = arl.GPRewardModel.load(saved)
    with pytest.raises(ValueRangeError, match="^state: "):
        model.load_state_dict(state)


def test_load_accepts_the_bounds_themselves(saved: Path) -> None:
    def edit(state: dict[str, Any]) -> None:
        state["lengthscale"] = torch.tensor([1e-3, 1e3], dtype=torch.float64)
        state["outputscale"] = 1e6
        state["answers"]["rater_offset"] = torch.tensor([0.0, -10.0], dtype=torch.float64)
        state["answers"]["rater_scale"] = torch.tensor([1.0, 20.0], dtype=torch.float64)

    model = arl.GPRewardModel.load(_tampered(saved, edit))
    assert model.rater_parameters()["bo"]["scale"] == 20.0
