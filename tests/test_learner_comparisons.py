"""The learner asking comparisons (and ratings) of a simulated person."""

from __future__ import annotations

import numpy as np
import pytest

import arl_wrappers as arl
from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.store import RatingStore


def truth(o: np.ndarray) -> float:
    return float(100.0 - 50.0 * np.sum((np.asarray(o) - 0.3) ** 2))


class Person:
    """Rates with the truth; prefers the episode with the larger truth."""

    name = "person"

    def __init__(self, bad_label=None):
        self.bad_label = bad_label
        self.compared = 0

    def rate(self, episode):
        return truth(episode.outcome)

    def compare(self, a, b):
        self.compared += 1
        if self.bad_label is not None:
            return self.bad_label
        ra, rb = truth(a.outcome), truth(b.outcome)
        return 1.0 if ra > rb else 0.0 if rb > ra else 0.5


def _episodes(rng, it, n=12):
    return [
        arl.Episode(outcome=rng.uniform(-1, 1, size=2), episode_id=f"it{it}-{i}") for i in range(n)
    ]


def test_comparison_queries_are_stored_before_use_and_resume(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "answers.db"
    model = arl.GPRewardModel(2, seed=0)
    learner = arl.ActiveRewardLearner(
        model,
        Person(),
        store=path,
        query="comparison",
        pair_acquisition="variance",
        max_queries_per_iteration=3,
    )
    for it in range(4):
        queries = learner.update(_episodes(rng, it))
        assert all(q.kind == "comparison" and q.label in (0.0, 0.5, 1.0) for q in queries)
    assert model.n_ratings == 0 and model.n_comparisons == learner.total_queries == 12
    with RatingStore(path) as store:
        assert store.n_comparisons() == 12 and len(store) == 0
        recs = store.comparisons()
    for rec in recs:  # the stored answer is the person's
        expected = 1.0 if truth(rec.outcome_a) > truth(rec.outcome_b) else 0.0
        assert rec.label == expected and rec.rater == "person"
    # the learned reward orders outcomes like the truth
    grid = rng.uniform(-1, 1, size=(200, 2))
    mu = model.mean(grid).numpy()
    t = np.array([truth(g) for g in grid])
    assert np.corrcoef(mu, t)[0, 1] > 0.8
    # resume: a fresh learner on the same store rebuilds the same comparisons
    again = arl.GPRewardModel(2, seed=0)
    resumed = arl.ActiveRewardLearner(again, Person(), store=path, query="comparison", resume=True)
    assert again.n_comparisons == 12 and resumed.total_queries == 12
    a0, b0, l0 = model.train_comparisons
    a1, b1, l1 = again.train_comparisons
    assert np.array_equal(a0.numpy(), a1.numpy()) and np.array_equal(l0.numpy(), l1.numpy())


@pytest.mark.parametrize(
    ("effort", "kind"),
    [({"comparison": 1e6}, "rating"), ({"rating": 1e6}, "comparison")],
)
def test_mixed_queries_follow_the_effort_weights(effort, kind):
    rng = np.random.default_rng(1)
    model = arl.GPRewardModel(2, seed=0)
    learner = arl.ActiveRewardLearner(
        model,
        Person(),
        acquisition=arl.acquisition.EPD(kappa=0.0),
        query="mixed",
        pair_acquisition=arl.pair_acquisition.PairEPD(kappa=0.0),
        effort=effort,
        max_queries_per_iteration=2,
        sparse=False,
    )
    for it in range(2):
        learner.update(_episodes(rng, it))
    kinds = {q.kind for log in learner.logs for q in log.queries}
    assert kinds == {kind}


def test_mixed_queries_ask_both_kinds_at_equal_effort():
    rng = np.random.default_rng(2)
    model = arl.GPRewardModel(2, seed=0)
    learner = arl.ActiveRewardLearner(
        model,
        Person(),
        acquisition=arl.acquisition.EPD(kappa=0.0),
        query="mixed",
        pair_acquisition=arl.pair_acquisition.PairEPD(kappa=0.0),
        max_queries_per_iteration=3,
        sparse=False,
    )
    for it in range(4):
        learner.update(_episodes(rng, it))
    kinds = [q.kind for log in learner.logs for q in log.queries]
    assert "rating" in kinds and "comparison" in kinds
    assert model.n_ratings + model.n_comparisons == len(kinds)


def test_bad_arguments_and_answers_are_refused(tmp_path):
    class RateOnly:
        def rate(self, episode):
            return 1.0

    with pytest.raises(ConfigurationError, match="oracle"):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), RateOnly(), query="comparison")
    with pytest.raises(ConfigurationError, match="query"):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), Person(), query="pairs")
    with pytest.raises(ConfigurationError, match="effort"):
        arl.ActiveRewardLearner(arl.GPRewardModel(2), Person(), effort={"rating": -1})
    path = tmp_path / "s.db"
    model = arl.GPRewardModel(2)
    learner = arl.ActiveRewardLearner(
        model, Person(bad_label=2.0), store=path, query="comparison", pair_acquisition="variance"
    )
    with pytest.raises(ValueRangeError, match="label"):
        learner.update(_episodes(np.random.default_rng(3), 0))
    with RatingStore(path) as store:
        assert store.n_comparisons() == 0
    assert model.n_comparisons == 0
