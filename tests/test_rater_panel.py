"""Several raters taking turns (RaterPanel) through the learner and the store."""

from __future__ import annotations

import numpy as np
import pytest

import arl_wrappers as arl
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.store import RatingStore


def _truth(ep) -> float:
    return float(100.0 - 50.0 * np.sum(ep.outcome**2))


def test_panel_takes_turns_and_names_who_answered():
    members = [arl.NoisyOracle(_truth, s, seed=k, name=f"r{s}") for k, s in enumerate((5, 60))]
    panel = arl.RaterPanel(members)
    ep = arl.Episode(outcome=np.zeros(2), episode_id="e")
    got = []
    for _ in range(4):
        panel.rate(ep)
        got.append(panel.last_rater)
    assert got == ["r5", "r60", "r5", "r60"]
    assert panel.compare(ep, ep) in (0.0, 0.5, 1.0) and panel.last_rater == "r5"
    rand = arl.RaterPanel(members, order="random", seed=3)
    seq = [rand.rate(ep) and rand.last_rater for _ in range(20)]
    again = arl.RaterPanel(members, order="random", seed=3)
    assert seq == [again.rate(ep) and again.last_rater for _ in range(20)]
    assert set(seq) == {"r5", "r60"}
    with pytest.raises(ConfigurationError, match="raters"):
        arl.RaterPanel([])
    with pytest.raises(ConfigurationError, match="raters"):
        arl.RaterPanel([members[0], members[0]])
    with pytest.raises(ConfigurationError, match="order"):
        arl.RaterPanel(members, order="sorted")


def test_learner_stores_and_models_each_answer_under_its_rater(tmp_path):
    rng = np.random.default_rng(0)
    members = [
        arl.NoisyOracle(_truth, s, seed=k, name=f"rater-{s}") for k, s in enumerate((5, 20, 60))
    ]
    model = arl.GPRewardModel(2, rater_model="noise", seed=0)
    learner = arl.ActiveRewardLearner(
        model,
        arl.RaterPanel(members),
        acquisition=arl.acquisition.EPD(kappa=0.0),
        store=tmp_path / "s.db",
        sparse=False,
        max_queries_per_iteration=6,
    )
    for it in range(5):
        eps = [
            arl.Episode(outcome=rng.uniform(-1, 1, 2), episode_id=f"it{it}-{i}") for i in range(10)
        ]
        learner.update(eps)
    assert model.raters == ["rater-5", "rater-20", "rater-60"]
    with RatingStore(tmp_path / "s.db") as store:
        stored = [r.rater for r in store.records()]
    assert stored == [["rater-5", "rater-20", "rater-60"][i % 3] for i in range(30)]
    noise = {k: v["noise"] for k, v in model.rater_parameters().items()}
    assert noise["rater-5"] < noise["rater-60"]


def test_a_member_speaking_for_several_raters_labels_each_answer_with_its_rater(tmp_path):
    """A panel inside a panel: the stored rater is the inner member who answered, not
    the inner panel's name (its ``last_rater``), for ratings and comparisons."""
    inner = arl.RaterPanel([arl.NoisyOracle(_truth, 5, seed=k, name=n) for k, n in enumerate("ab")])
    outer = arl.RaterPanel([inner, arl.NoisyOracle(_truth, 60, seed=2, name="c")])
    ep = arl.Episode(outcome=np.zeros(2), episode_id="e")
    got = []
    for _ in range(4):
        outer.rate(ep)
        got.append(outer.last_rater)
    assert got == ["a", "c", "b", "c"]
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2, rater_model="noise", seed=0),
        outer,
        acquisition=arl.acquisition.EPD(kappa=0.0),
        store=tmp_path / "s.db",
        sparse=False,
        max_queries_per_iteration=4,
    )
    rng = np.random.default_rng(1)
    learner.update([arl.Episode(rng.uniform(-1, 1, 2), episode_id=f"e{i}") for i in range(8)])
    with RatingStore(tmp_path / "s.db") as store:
        assert [r.rater for r in store.records()] == ["a", "c", "b", "c"]
    assert sorted(learner.model.raters) == ["a", "b", "c"]
