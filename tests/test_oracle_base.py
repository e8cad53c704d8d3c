"""Tests of the oracle base classes: the no-op hooks and how the learner uses them."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, RatingStore
from arl_wrappers.acquisition import Acquisition
from arl_wrappers.oracle import (
    ComparisonOracle,
    NoisyOracle,
    Oracle,
    OracleHooks,
    as_oracle,
    rater_name,
)


class Highest(Acquisition):
    """Score = first outcome coordinate; always wants the query."""

    def score(self, model, candidates, policy_update=None, samples=None):  # noqa: ANN001
        return candidates[:, 0].to(torch.float64)

    def wants_query(self, score, model, outcome):  # noqa: ANN001
        return True


def episodes(n: int, prefix: str = "e") -> list[Episode]:
    return [Episode(outcome=[float(i)], episode_id=f"{prefix}{i}") for i in range(n)]


def learner(oracle: Any, **kwargs: Any) -> ActiveRewardLearner:
    return ActiveRewardLearner(
        GPRewardModel(1), oracle, acquisition=Highest(), refit=False, **kwargs
    )


class Minimal(Oracle):
    def rate(self, episode: Episode) -> float | None:
        return float(episode.outcome[0])


class Named(Minimal):
    name = "ann"


class Duck:
    """Not an Oracle subclass: just ``rate`` (and none of the hooks)."""

    def __init__(self) -> None:
        self.asked: list[str] = []

    def rate(self, episode: Episode) -> float | None:
        self.asked.append(str(episode.episode_id))
        return 2.0 * float(episode.outcome[0])


# ------------------------------------------------------------------ the hooks


def test_the_hooks_default_to_nothing() -> None:
    oracle = Minimal()
    before = dict(vars(oracle))
    target = Duck()
    assert oracle.attach(target) is None
    assert vars(oracle) == before and vars(target) == {"asked": []}
    assert oracle.name is None and oracle.store is None and oracle.last_rater is None
    assert oracle.stores_ratings is False and oracle.stores_comparisons is False
    assert rater_name(oracle) == "Minimal"
    assert rater_name(Named()) == "ann"
    # the hooks live on the common base, shared by both kinds of oracle
    for base in (Oracle, ComparisonOracle):
        assert issubclass(base, OracleHooks)
        assert base.attach is OracleHooks.attach and base.stores_ratings is False


def test_abstract_answers_name_the_class() -> None:
    with pytest.raises(TypeError, match="abstract class Oracle .*rate"):
        Oracle()  # type: ignore[abstract]
    with pytest.raises(TypeError, match="abstract class ComparisonOracle .*compare"):
        ComparisonOracle()  # type: ignore[abstract]

    class Forgot(Oracle):
        pass

    with pytest.raises(TypeError, match="Forgot .*rate"):
        Forgot()  # type: ignore[abstract]

    class Delegates(Oracle):
        def rate(self, episode: Episode) -> float | None:
            return super().rate(episode)  # type: ignore[safe-super]

    with pytest.raises(NotImplementedError, match=r"^Delegates\.rate"):
        Delegates().rate(Episode(outcome=[0.0]))


def test_isinstance_is_structural_and_needs_a_callable() -> None:
    class NoRate(Minimal):
        rate = None  # type: ignore[assignment]

    class Both(Oracle, ComparisonOracle):
        def rate(self, episode: Episode) -> float | None:
            return 0.0

        def compare(self, episode_a: Episode, episode_b: Episode) -> float | None:
            return 0.5

    assert isinstance(Minimal(), Oracle) and not isinstance(Minimal(), ComparisonOracle)
    assert not isinstance(NoRate(), Oracle)
    assert isinstance(Both(), Oracle) and isinstance(Both(), ComparisonOracle)
    assert isinstance(Duck(), Oracle) and not isinstance(Duck(), OracleHooks)
    assert not isinstance(Duck(), ComparisonOracle)
    # an inheriting oracle is its own interface; a duck-typed one gets the defaults
    oracle = Minimal()
    assert as_oracle(oracle) is oracle
    duck = Duck()
    seen = as_oracle(duck)
    assert isinstance(seen, OracleHooks) and seen is not duck
    assert seen.name is None and seen.store is None and seen.last_rater is None
    assert seen.stores_ratings is False and seen.stores_comparisons is False
    assert seen.attach(object()) is None
    assert seen.rate(Episode(outcome=[3.0], episode_id="x")) == 6.0 and duck.asked == ["x"]


# ------------------------------------------------------------------ in the learner


class Attached(Minimal):
    def __init__(self) -> None:
        self.attached: list[Any] = []

    def attach(self, learner: Any) -> None:
        self.attached.append((learner, learner.store, learner.model.n_ratings))


def test_the_learner_attaches_itself_once_before_any_question() -> None:
    oracle = Attached()
    store = RatingStore(":memory:")
    lrn = learner(oracle, store=store)
    assert oracle.attached == [(lrn, store, 0)]
    lrn.update(episodes(3))
    assert len(oracle.attached) == 1  # at construction only
    store.close()


def test_a_duck_typed_oracle_still_works_end_to_end() -> None:
    duck = Duck()
    store = RatingStore(":memory:")
    lrn = learner(duck, store=store, max_queries_per_iteration=2, sparse=False)
    first = lrn.update(episodes(4, "a"))
    second = lrn.update(episodes(4, "b"))
    assert [q.episode_id for q in first] == ["a3", "a2"]
    assert [q.episode_id for q in second] == ["b3", "b2"]
    assert duck.asked == ["a3", "a2", "b3", "b2"]
    records = store.records()
    assert [(r.episode_id, r.rating, r.rater) for r in records] == [
        ("a3", 6.0, "Duck"),
        ("a2", 4.0, "Duck"),
        ("b3", 6.0, "Duck"),
        ("b2", 4.0, "Duck"),
    ]
    np.testing.assert_array_equal(lrn.model.train_ratings.numpy(), [6.0, 4.0, 6.0, 4.0])
    store.close()


def test_last_rater_names_who_answered() -> None:
    class Team(Minimal):
        def __init__(self) -> None:
            self.turn = 0

        def rate(self, episode: Episode) -> float | None:
            self.turn += 1
            self.last_rater = f"person-{self.turn}"
            return super().rate(episode)

    store = RatingStore(":memory:")
    lrn = learner(Team(), store=store, max_queries_per_iteration=2, sparse=False)
    lrn.update(episodes(3))
    assert [r.rater for r in store.records()] == ["person-1", "person-2"]
    assert [q.rater for q in lrn.logs[0].queries] == ["person-1", "person-2"]
    store.close()


def test_an_oracle_that_stores_its_ratings_is_not_stored_twice() -> None:
    class Storing(Minimal):
        stores_ratings = True

        def __init__(self) -> None:
            self.metadata: list[Any] = []

        def attach(self, learner: Any) -> None:
            self.store = learner.store

        def rate(self, episode: Episode, metadata: Any = None) -> float | None:
            rating = super().rate(episode)
            self.metadata.append(metadata)
            assert self.store is not None
            self.store.add_episode(episode, rating, rater="self", metadata=metadata)
            return rating

    store = RatingStore(":memory:")
    oracle = Storing()
    lrn = learner(oracle, store=store, max_queries_per_iteration=1)
    lrn.update(episodes(2))
    assert [(r.episode_id, r.rater) for r in store.records()] == [("e1", "self")]
    assert oracle.metadata == [{"iteration": 0, "score": 1.0}]
    assert lrn.model.n_ratings == 1
    store.close()


def test_library_oracles_inherit_the_hooks() -> None:
    from arl_wrappers import BoltzmannOracle, ConsoleOracle, RaterPanel
    from arl_wrappers.ui import WebOracle

    noisy = NoisyOracle(lambda e: 0.0, name="a")
    assert isinstance(noisy, Oracle) and isinstance(noisy, ComparisonOracle)
    assert as_oracle(noisy) is noisy
    assert issubclass(ConsoleOracle, Oracle) and not issubclass(ConsoleOracle, ComparisonOracle)
    assert issubclass(BoltzmannOracle, ComparisonOracle)
    assert issubclass(RaterPanel, Oracle) and issubclass(RaterPanel, ComparisonOracle)
    assert issubclass(WebOracle, Oracle) and issubclass(WebOracle, ComparisonOracle)
    assert RaterPanel([noisy]).last_rater is None
