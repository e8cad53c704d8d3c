"""ActiveRewardLearner: the query loop of Table 1 / Section 3.1, store-first, resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, NoisyOracle, RatingStore
from arl_wrappers.acquisition import EPD, PI, Acquisition
from arl_wrappers.errors import ARLError, ConfigurationError, RatingRangeError, ShapeError


class FixedScores(Acquisition):
    """Scores from a user function of the candidates; query rule: score > cut."""

    def __init__(self, fn, cut=-np.inf):
        self.fn, self.cut, self.calls = fn, cut, 0

    def score(self, model, candidates, policy_update=None, samples=None):
        self.calls += 1
        return torch.as_tensor(self.fn(candidates.numpy()), dtype=torch.float64)

    def wants_query(self, score, model, outcome):
        return score > self.cut


class ListOracle:
    name = "list"

    def __init__(self, answers):
        self.answers, self.asked = list(answers), []

    def rate(self, episode):
        self.asked.append(episode.episode_id)
        return self.answers.pop(0)


def episodes(xs, prefix="e"):
    return [Episode(outcome=np.atleast_1d(x), episode_id=f"{prefix}{i}") for i, x in enumerate(xs)]


def model_1d(**kw):
    return GPRewardModel(1, **kw)


def test_sparse_stop_when_nominee_already_rated(tmp_path):
    # score = outcome value: the argmax is the largest outcome
    acq = FixedScores(lambda c: c[:, 0])
    oracle = ListOracle([10.0, 20.0, 30.0])
    learner = ActiveRewardLearner(model_1d(), oracle, acquisition=acq, store=tmp_path / "r.db")
    q = learner.update(episodes([0.1, 0.5, 0.3]))
    assert [x.episode_id for x in q] == ["e1"]  # e1 rated, then it is again the argmax: stop
    assert learner.last_log.stop_reason == "rated"
    assert learner.model.n_ratings == 1 and learner.total_queries == 1


def test_non_sparse_takes_next_best_unrated():
    acq = FixedScores(lambda c: c[:, 0])
    oracle = ListOracle([1.0, 2.0, 3.0])
    learner = ActiveRewardLearner(model_1d(), oracle, acquisition=acq, sparse=False)
    q = learner.update(episodes([0.1, 0.5, 0.3]))
    assert [x.episode_id for x in q] == ["e1", "e2", "e0"]
    assert [x.rating for x in q] == [1.0, 2.0, 3.0]


def test_threshold_and_budgets():
    acq = FixedScores(lambda c: c[:, 0], cut=0.25)
    learner = ActiveRewardLearner(model_1d(), ListOracle([1.0] * 9), acquisition=acq, sparse=False)
    q = learner.update(episodes([0.1, 0.5, 0.3]))
    assert [x.episode_id for x in q] == ["e1", "e2"] and learner.last_log.stop_reason == "threshold"

    capped = ActiveRewardLearner(
        model_1d(),
        ListOracle([1.0] * 9),
        acquisition=FixedScores(lambda c: c[:, 0]),
        sparse=False,
        max_queries_per_iteration=2,
        max_queries=3,
    )
    assert len(capped.update(episodes([0.1, 0.5, 0.3], "a"))) == 2
    assert len(capped.update(episodes([0.7, 0.9], "b"))) == 1  # total budget 3
    assert capped.last_log.stop_reason == "budget"
    assert len(capped.update(episodes([0.8], "c"))) == 0


def test_skipped_episode_is_not_asked_again_in_the_iteration():
    acq = FixedScores(lambda c: c[:, 0])
    oracle = ListOracle([None, 5.0])
    learner = ActiveRewardLearner(
        model_1d(), oracle, acquisition=acq, sparse=False, max_queries_per_iteration=1
    )
    q = learner.update(episodes([0.1, 0.5, 0.3]))
    assert oracle.asked == ["e1", "e2"] and [x.episode_id for x in q] == ["e2"]
    assert learner.last_log.skipped == ["e1"]


def test_history_window_of_candidates():
    sizes = []
    acq = FixedScores(lambda c: (sizes.append(len(c)), -np.ones(len(c)))[1], cut=0.0)
    learner = ActiveRewardLearner(model_1d(), ListOracle([]), acquisition=acq, history=1)
    for it in range(3):
        learner.update(episodes([0.1 * it, 0.2 * it], f"i{it}-"))
    assert sizes == [2, 4, 4]  # current + one earlier iteration
    sizes.clear()
    everything = ActiveRewardLearner(model_1d(), ListOracle([]), acquisition=acq, history=None)
    for it in range(3):
        everything.update(episodes([0.1 * it, 0.2 * it], f"i{it}-"))
    assert sizes == [2, 4, 6]


def test_rating_is_stored_before_the_model_sees_it(tmp_path):
    store = RatingStore(tmp_path / "r.db", rating_range=(-100, 100))
    acq = FixedScores(lambda c: c[:, 0])
    learner = ActiveRewardLearner(
        model_1d(), ListOracle([50.0, 500.0]), acquisition=acq, store=store, sparse=False
    )
    with pytest.raises(RatingRangeError, match="rating"):
        learner.update(episodes([0.1, 0.5]))
    # the first rating is stored and in the GP; the rejected one is in neither
    assert len(store) == 1 and learner.model.n_ratings == 1
    assert store.records()[0].episode_id == "e1"


def test_resume_from_store(tmp_path):
    path = tmp_path / "r.db"
    rng = np.random.default_rng(0)
    xs = rng.uniform(-1, 1, size=(6, 2))
    with RatingStore(path, run_id="run-a") as store:
        for i, x in enumerate(xs):
            store.add(x, float(x.sum() * 10), episode_id=f"old{i}", rater="t")
    learner = ActiveRewardLearner(
        GPRewardModel(2), ListOracle([]), acquisition=PI(), store=path, run_id="run-a", resume=True
    )
    assert learner.model.n_ratings == 6 and learner.total_queries == 6
    torch.testing.assert_close(learner.model.train_outcomes, torch.as_tensor(xs))
    # an episode id already rated in the store is not re-queried even if nominated
    acq = FixedScores(lambda c: np.arange(len(c), 0, -1, dtype=float))
    again = ActiveRewardLearner(
        GPRewardModel(2),
        ListOracle([1.0]),
        acquisition=acq,
        store=path,
        run_id="run-a",
        resume=True,
    )
    q = again.update([Episode(outcome=xs[0], episode_id="old0")])
    assert q == [] and again.last_log.stop_reason == "rated"
    # reward transfer: seed a new run with another run's ratings
    other = ActiveRewardLearner(
        GPRewardModel(2),
        ListOracle([]),
        acquisition=PI(),
        store=path,
        run_id="run-b",
        seed_ratings=["run-a"],
    )
    assert other.model.n_ratings == 6 and other.total_queries == 0


def test_epd_learner_on_a_synthetic_reward(tmp_path):
    """End to end with the paper's noisy oracle: EPD asks a few, informative queries."""
    rng = np.random.default_rng(1)

    def true_reward(ep):
        return 1000.0 - 100.0 * float(np.sum((ep.outcome - 0.5) ** 2))

    oracle = NoisyOracle(true_reward, noise_std=20.0, seed=0)
    learner = ActiveRewardLearner(
        GPRewardModel(2), oracle, acquisition=EPD(kappa=0.02), store=tmp_path / "r.db"
    )
    mean = np.zeros(2)
    for it in range(6):
        eps = episodes(mean + rng.normal(0, 1.0, size=(30, 2)), f"it{it}-")
        learner.update(eps)
        mean = mean + 0.5 * (np.array([0.5, 0.5]) - mean)
    total = learner.total_queries
    assert 3 <= total <= 60
    assert len(learner.store) == total == learner.model.n_ratings
    # the learned reward ranks outcomes like the true one
    probe = rng.uniform(-1, 2, size=(200, 2))
    truth = 1000 - 100 * ((probe - 0.5) ** 2).sum(1)
    corr = np.corrcoef(learner.reward(probe).numpy(), truth)[0, 1]
    assert corr > 0.8
    assert set(learner.last_log.as_dict()) >= {"queries", "total_queries", "noise"}


@pytest.mark.parametrize(
    ("call", "exc", "argument"),
    [
        (lambda: ActiveRewardLearner("model", ListOracle([])), ConfigurationError, "model"),
        (lambda: ActiveRewardLearner(model_1d(), object()), ConfigurationError, "oracle"),
        (
            lambda: ActiveRewardLearner(model_1d(), ListOracle([]), history=-1),
            ConfigurationError,
            "history",
        ),
        (
            lambda: ActiveRewardLearner(model_1d(), ListOracle([]), store=3),
            ConfigurationError,
            "store",
        ),
        (
            lambda: ActiveRewardLearner(model_1d(), ListOracle([]), resume=True),
            ConfigurationError,
            "store",
        ),
        (
            lambda: ActiveRewardLearner(model_1d(), ListOracle([])).update(
                [Episode(outcome=[1.0, 2.0])]
            ),
            ShapeError,
            "episodes",
        ),
        (
            lambda: ActiveRewardLearner(model_1d(), ListOracle([])).update([1.0]),
            ConfigurationError,
            "episodes",
        ),
        (
            lambda: ActiveRewardLearner(model_1d(), ListOracle([])).update(
                [Episode(outcome=[1.0], episode_id="a"), Episode(outcome=[2.0], episode_id="a")]
            ),
            ARLError,
            "episodes",
        ),
    ],
)
def test_bad_input_names_the_argument(call, exc, argument):
    with pytest.raises(exc, match=argument):
        call()
