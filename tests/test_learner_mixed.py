"""The mixed query rule (query="mixed"): per-kind caps, and no stop while a kind passes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers.acquisition import Acquisition
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.pair_acquisition import PairAcquisition


class Person:
    name = "person"

    def rate(self, episode):
        return float(-np.sum(np.asarray(episode.outcome) ** 2))

    def compare(self, a, b):
        return 1.0 if self.rate(a) > self.rate(b) else 0.0


class RatingAfterComparison(Acquisition):
    """Every candidate scores 1; a rating is wanted once the model holds a comparison
    (``always``: at once)."""

    def __init__(self, always: bool = False) -> None:
        self.always = always

    def score(self, model, candidates, policy_update=None, samples=None):
        return torch.ones(len(candidates), dtype=torch.float64)

    def wants_query(self, score, model, outcome):
        return self.always or model.n_comparisons >= 1


class FirstComparisonOnly(PairAcquisition):
    """Every pair scores 0.5; a comparison is wanted while the model holds none
    (``always``: every time)."""

    def __init__(self, always: bool = False) -> None:
        super().__init__(threshold=None)
        self.always = always

    def score(self, model, candidates, pairs, policy_update=None, samples=None):
        return torch.full((len(pairs),), 0.5, dtype=torch.float64)

    def wants_query(self, score, model, outcome_a, outcome_b):
        return self.always or model.n_comparisons == 0


def _episodes(n=8, seed=0):
    rng = np.random.default_rng(seed)
    return [arl.Episode(outcome=rng.uniform(-1, 1, size=2), episode_id=f"e{i}") for i in range(n)]


def _learner(acq, pair, **kw):
    return arl.ActiveRewardLearner(
        arl.GPRewardModel(2, seed=0),
        Person(),
        acquisition=acq,
        pair_acquisition=pair,
        query="mixed",
        refit=False,
        **kw,
    )


def test_the_mix_asks_a_rating_that_passes_its_rule_after_a_comparison():
    # the rating fails its rule at first, the comparison passes; once the comparison is
    # in the model the rating passes: the iteration must not stop there (the old rule
    # dropped the rating kind for the rest of the iteration and stopped after one answer)
    learner = _learner(RatingAfterComparison(), FirstComparisonOnly())
    queries = learner.update(_episodes())
    assert [q.kind for q in queries] == ["comparison", "rating"]
    # the rating is the sparse argmax (index 0); then it is rated: the sparse stop
    assert queries[1].episode_id == "e0"
    assert learner.logs[-1].stop_reason == "rated"


def _always(**kwargs):
    """A learner whose oracles always answer, sparse sampling off."""
    return _learner(
        RatingAfterComparison(always=True),
        FirstComparisonOnly(always=True),
        sparse=False,
        **kwargs,
    )


def test_per_kind_caps_cap_each_kind_and_not_the_other():
    # ratings uncapped (as alone), comparisons capped at 1 per iteration
    learner = _always(
        max_queries_per_iteration={"comparison": 1},
    )
    queries = learner.update(_episodes(8))
    kinds = [q.kind for q in queries]
    assert kinds.count("comparison") == 1 and kinds.count("rating") == 8
    assert learner.model.n_ratings == 8 and learner.model.n_comparisons == 1
    capped = _always(
        max_queries_per_iteration={"rating": 2, "comparison": 3},
    )
    kinds = [q.kind for q in capped.update(_episodes(8))]
    assert kinds.count("rating") == 2 and kinds.count("comparison") == 3
    assert capped.logs[-1].stop_reason == "budget"


def test_an_int_cap_is_still_one_cap_on_all_answers():
    learner = _always(
        max_queries_per_iteration=3,
    )
    assert len(learner.update(_episodes(8))) == 3


@pytest.mark.parametrize(
    "caps", [{"ratings": 1}, {"rating": -1}, {"comparison": 1.5}, {"rating": True}]
)
def test_bad_per_kind_caps_are_refused(caps):
    with pytest.raises(ConfigurationError, match="max_queries_per_iteration"):
        _learner(None, None, max_queries_per_iteration=caps)
