"""ActiveRewardLearner refuses, at construction, arguments it would ignore or misread,
and oracles whose answers it could not use, before anything is stored or asked."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import arl_wrappers as arl
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.oracle import (
    MistakeRater,
    QuantizedRater,
    can_compare,
    can_rate,
    check_answer_range,
)
from arl_wrappers.store import RatingStore


class Asked:
    """Counts every question put to a rater (its reward_fn / input_fn)."""

    def __init__(self, answer: Any = "5") -> None:
        self.answer, self.calls = answer, 0

    def reward(self, episode: arl.Episode) -> float:
        self.calls += 1
        return 1.0

    def input(self, prompt: str) -> str:
        self.calls += 1
        return self.answer


def _console(asked: Asked, rating_range: Any = (-1000, 1000), name: str = "alice") -> Any:
    return arl.ConsoleOracle(rating_range, input_fn=asked.input, print_fn=lambda s: None, name=name)


def _episodes(n: int = 4) -> list[arl.Episode]:
    rng = np.random.default_rng(0)
    return [arl.Episode(outcome=rng.uniform(-1, 1, 2), episode_id=f"e{i}") for i in range(n)]


# ---------------------------------------------------------------- 1: strict flags
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"sparse": "no"}, "sparse"),
        ({"sparse": 0}, "sparse"),
        ({"refit": "false"}, "refit"),
        ({"refit": None}, "refit"),
        ({"resume": "yes"}, "resume"),
    ],
)
def test_flags_must_be_booleans(tmp_path, kwargs, name):
    asked = Asked()
    oracle = arl.NoisyOracle(asked.reward, 0.0, seed=0)
    path = tmp_path / "s.db"
    with pytest.raises(ConfigurationError, match=f"^{name}: expected True or False"):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle, store=path, **kwargs)
    assert not path.exists() and asked.calls == 0  # refused before the store is opened


def test_real_and_numpy_booleans_are_taken():
    oracle = arl.NoisyOracle(lambda ep: 1.0, 0.0, seed=0)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2), oracle, sparse=np.bool_(False), refit=False
    )
    assert learner.sparse is False and learner.refit is False


# ------------------------------------------------- 2: comparison-only arguments
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"max_pairs": 50}, "max_pairs"),
        ({"effort": {"rating": 2.0}}, "effort"),
        ({"effort": {"comparison": 2.0}, "query": "comparison"}, "effort"),
        ({"pair_acquisition": "random"}, "pair_acquisition"),
    ],
)
def test_arguments_the_query_does_not_use_are_refused(kwargs, name):
    oracle = arl.NoisyOracle(lambda ep: 1.0, 0.0, seed=0)
    with pytest.raises(ConfigurationError, match=f"^{name}: applies to query="):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle, **kwargs)


def test_arguments_the_query_uses_are_taken():
    oracle = arl.NoisyOracle(lambda ep: 1.0, 0.0, seed=0)
    model = arl.GPRewardModel(2)
    mixed = arl.ActiveRewardLearner(
        model, oracle, query="mixed", effort={"comparison": 2.0}, max_pairs=50
    )
    assert mixed.effort == {"rating": 1.0, "comparison": 2.0} and mixed.max_pairs == 50
    pairs = arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle, query="comparison", max_pairs=7)
    assert pairs.max_pairs == 7
    rating = arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle, max_pairs=2000, effort=None)
    assert rating.max_pairs == 2000


# ------------------------------------------- 3: answers the store would refuse
def test_console_range_wider_than_the_store_is_refused_before_asking():
    asked = Asked("50")
    store = RatingStore(":memory:", rating_range=(0, 10))
    with pytest.raises(ConfigurationError, match=r"^oracle: 'alice' answers ratings in \[-1000"):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), _console(asked), store=store)
    with pytest.raises(ConfigurationError, match="^oracle:"):  # None: any finite number
        arl.ActiveRewardLearner(arl.GPRewardModel(2), _console(asked, None), store=store)
    assert asked.calls == 0 and len(store) == 0
    store.close()


def test_console_range_inside_the_store_is_asked_and_stored():
    asked = Asked("5")
    store = RatingStore(":memory:", rating_range=(0, 10))
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2),
        _console(asked, (0, 10)),
        store=store,
        max_queries_per_iteration=1,
        refit=False,
    )
    queries = learner.update(_episodes())
    assert asked.calls == 1 and len(store) == 1 and queries[0].rating == 5.0
    store.close()


def test_answer_ranges_that_bound_the_answers():
    store_range = (0.0, 10.0)
    wide = (-100.0, 100.0)
    one = [lambda ep: 1.0]
    # a simulated rater's range bounds its answers only when it clips or rounds to it
    check_answer_range(arl.NoisyOracle(*one, rating_range=wide), store_range)
    check_answer_range(MistakeRater(*one, 0.5, wide), store_range)
    for bounded in (
        arl.NoisyOracle(*one, rating_range=wide, clip=True, name="clipped"),
        QuantizedRater(*one, levels=5, rating_range=wide, name="stars"),
        arl.RaterPanel([arl.NoisyOracle(*one, name="bob"), _console(Asked())]),
    ):
        with pytest.raises(ConfigurationError, match="^oracle:"):
            check_answer_range(bounded, store_range)
    check_answer_range(QuantizedRater(*one, levels=5, rating_range=(1, 5)), store_range)
    check_answer_range(_console(Asked()), None)  # a store without a range takes all


def test_a_rating_range_of_the_oracles_own_store_is_checked_too():
    own = RatingStore(":memory:", rating_range=(0, 10))
    asked = Asked()

    class Page:  # a duck-typed oracle storing its own answers, like WebOracle
        name, store, stores_ratings, rating_range = "page", own, True, (0, 100)

        def rate(self, episode, **kwargs):
            return asked.reward(episode)

    with pytest.raises(ConfigurationError, match="^oracle: 'page'"):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), Page())
    assert asked.calls == 0 and len(own) == 0
    # comparisons carry no rating: the range is not asked about
    stars = QuantizedRater(lambda ep: 1.0, levels=5, rating_range=(0, 100))
    store = RatingStore(":memory:", rating_range=(0, 10))
    arl.ActiveRewardLearner(arl.GPRewardModel(2), stars, store=store, query="comparison")
    own.close()
    store.close()


# --------------------------------------------- 4: a panel compares if all do
def test_panel_with_a_member_that_cannot_compare_is_refused_before_asking():
    asked, typed = Asked(), Asked()
    panel = arl.RaterPanel(
        [arl.NoisyOracle(asked.reward, 1.0, seed=0, name="bob"), _console(typed)]
    )
    assert can_rate(panel) and not can_compare(panel)
    assert not can_compare(arl.RaterPanel([panel]))
    store = RatingStore(":memory:")
    for query in ("comparison", "mixed"):
        with pytest.raises(ConfigurationError, match="^oracle: query="):
            arl.ActiveRewardLearner(arl.GPRewardModel(2), panel, store=store, query=query)
    assert asked.calls == 0 and typed.calls == 0
    assert len(store) == 0 and store.n_comparisons() == 0
    store.close()
    both = arl.RaterPanel(
        [arl.NoisyOracle(asked.reward, 1.0, seed=k, name=f"r{k}") for k in (0, 1)]
    )
    assert can_compare(both)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2), both, query="comparison", max_queries_per_iteration=1, refit=False
    )
    assert len(learner.update(_episodes())) == 1
