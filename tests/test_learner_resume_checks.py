"""Resume/seed loading order and checks, the iteration counter, and update()'s checks.

Each test pins one audited defect of :class:`arl_wrappers.ActiveRewardLearner`: the
load order of ``seed_ratings`` and the own run, comparisons loaded twice, seed/resumed
comparisons of another length, the iteration counter after a resume, the policy
samples handed to the pair acquisition, a bad ``policy_update``, an episode handed in
twice in the history, and one store opened twice on the same file and run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, NoisyOracle, RatingStore
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.pair_acquisition import PairEPD
from arl_wrappers.policy_search import REPSUpdate


def first(ep: Episode) -> float:
    return float(ep.outcome[0])


def episodes(rng: np.random.Generator, prefix: str, n: int, d: int = 2) -> list[Episode]:
    return [Episode(outcome=rng.normal(size=d), episode_id=f"{prefix}{k}") for k in range(n)]


def model(d: int = 2) -> GPRewardModel:
    return GPRewardModel(d, n_restarts=1, max_iter=30)


class Teacher:
    """Rates with the first outcome entry; prefers the episode with the larger one."""

    name = "teacher"

    def rate(self, episode: Episode) -> float:
        return first(episode)

    def compare(self, a: Episode, b: Episode) -> float:
        ra, rb = first(a), first(b)
        return 1.0 if ra > rb else 0.0 if rb > ra else 0.5


# --------------------------------------------------------------- 1. load order
def test_resume_with_seed_ratings_loads_the_seed_runs_first(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    rng = np.random.default_rng(0)
    with RatingStore(path, run_id="seed") as s:
        for i in range(4):
            x = rng.normal(size=2)
            s.add_episode(Episode(outcome=x, episode_id=f"s{i}"), 10.0 * x[0], rater="alice")
    with RatingStore(path, run_id="main") as s:
        for i in range(3):
            x = rng.normal(size=2)
            s.add_episode(Episode(outcome=x, episode_id=f"m{i}"), 30.0 * x[0] + 50, rater="bob")
    # a fresh run: the seeds at construction, then the own answers
    fresh = ActiveRewardLearner(
        model(), Teacher(), store=path, run_id="other", seed_ratings=["seed"]
    )
    assert fresh.model.raters == ["alice"]
    resumed = ActiveRewardLearner(
        model(), Teacher(), store=path, run_id="main", resume=True, seed_ratings=["seed"]
    )
    assert resumed.model.raters == ["alice", "bob"]  # before: ["bob", "alice"]
    params = resumed.model.rater_parameters()
    assert params["alice"]["offset"] == 0.0 and params["alice"]["scale"] == 1.0  # reference
    assert params["bob"]["scale"] != 1.0
    # the own run's ratings come last, in the stored order
    y = resumed.model.train_ratings.numpy()
    assert np.allclose(y[:4], [r.rating for r in RatingStore(path, run_id="seed").records()])
    assert resumed.total_queries == 3
    assert set(resumed._rated_ids) == {"m0", "m1", "m2"}


# ---------------------------------------------------- 2. comparisons loaded twice
def _comparison_run(path: Path, run_id: str = "r", d: int = 2, n: int = 2) -> None:
    rng = np.random.default_rng(1)
    with RatingStore(path, run_id=run_id) as s:
        for i in range(n):
            a = Episode(outcome=rng.normal(size=d), episode_id=f"a{i}")
            b = Episode(outcome=rng.normal(size=d), episode_id=f"b{i}")
            s.add_comparison_episodes(a, b, 1.0, rater="x", metadata={"iteration": i})


def test_second_resume_of_comparisons_into_one_model_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    _comparison_run(path)
    shared = model()
    first_learner = ActiveRewardLearner(
        shared, Teacher(), store=path, run_id="r", resume=True, query="comparison"
    )
    assert first_learner.total_queries == 2 and shared.n_comparisons == 2
    labels = shared.train_comparisons[2].clone()
    with pytest.raises(
        ConfigurationError,
        match=r"^resume: the model already holds 2 of the 2 comparisons of run 'r'",
    ):
        ActiveRewardLearner(
            shared, Teacher(), store=path, run_id="r", resume=True, query="comparison"
        )
    assert shared.n_comparisons == 2  # unchanged: nothing counted twice
    assert torch.equal(shared.train_comparisons[2], labels)


def test_seed_run_of_comparisons_already_held_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    _comparison_run(path, "seed")
    shared = model()
    ActiveRewardLearner(
        shared, Teacher(), store=path, run_id="a", seed_ratings=["seed"], query="comparison"
    )
    with pytest.raises(
        ConfigurationError, match=r"^seed_ratings: the model already holds 2 of the 2 comparisons"
    ):
        ActiveRewardLearner(
            shared, Teacher(), store=path, run_id="b", seed_ratings=["seed"], query="comparison"
        )
    assert shared.n_comparisons == 2


# ------------------------------------------- 3. comparisons of another length
def test_seed_comparisons_of_another_outcome_length_are_refused_before_loading(
    tmp_path: Path,
) -> None:
    path = tmp_path / "r.db"
    with RatingStore(path, run_id="main") as s:
        s.add_comparison_episodes(
            Episode(outcome=[0.0, 1.0], episode_id="a"),
            Episode(outcome=[1.0, 0.0], episode_id="b"),
            1.0,
        )
        s.add_episode(Episode(outcome=[0.5, 0.5], episode_id="c"), 1.0)
    _comparison_run(path, "d3", d=3, n=1)
    m = model()
    with pytest.raises(
        ConfigurationError,
        match=r"^seed_ratings: run 'd3' holds a comparison with outcomes of 3 entries",
    ):
        ActiveRewardLearner(
            m, Teacher(), store=path, run_id="main", resume=True, seed_ratings=["d3"], query="mixed"
        )
    assert (m.n_comparisons, m.n_ratings, m.n_observed) == (0, 0, 0)


def test_seed_comparison_without_step_features_names_seed_ratings(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    steps = np.ones((3, 2))
    with RatingStore(path, run_id="main") as s:
        s.add_episode(Episode(outcome=[1.0], episode_id="m", steps=steps), 1.0)
        s.add_comparison_episodes(
            Episode(outcome=[0.0], episode_id="p", steps=steps),
            Episode(outcome=[1.0], episode_id="q", steps=2 * steps),
            1.0,
        )
    with RatingStore(path, run_id="seed") as s:
        s.add_comparison_episodes(
            Episode(outcome=[0.0], episode_id="a"), Episode(outcome=[1.0], episode_id="b"), 1.0
        )
    m = arl.StepRewardModel(2, method="exact")
    with pytest.raises(
        ConfigurationError,
        match=r"^seed_ratings: run 'seed' holds a comparison .* without step features",
    ):
        ActiveRewardLearner(
            m,
            Teacher(),
            store=path,
            run_id="main",
            resume=True,
            seed_ratings=["seed"],
            query="mixed",
        )
    assert (m.n_ratings, m.n_comparisons) == (0, 0)


# --------------------------------------------------- 4. pair acquisition samples
class RecordingPairEPD(PairEPD):
    """PairEPD that keeps the ``samples`` each score call got."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[Any] = []

    def score(self, model: Any, candidates: Any, pairs: Any, **kwargs: Any) -> torch.Tensor:
        self.seen.append(kwargs.get("samples"))
        return super().score(model, candidates, pairs, **kwargs)


def test_pair_acquisition_gets_the_policy_samples_when_only_it_uses_the_update() -> None:
    rng = np.random.default_rng(0)
    pair = RecordingPairEPD()
    learner = ActiveRewardLearner(
        model(), NoisyOracle(first, 0.1, seed=0), query="mixed", acquisition="pi",
        pair_acquisition=pair, history=1, max_queries_per_iteration=1, refit=False,
    )  # fmt: skip
    assert not learner.acquisition.uses_policy_update
    learner.update(episodes(rng, "a", 5))
    cur = episodes(rng, "b", 5)
    pair.seen.clear()
    learner.update(cur, policy_update=REPSUpdate(0.5, n_samples=5))  # before: ShapeError
    assert pair.seen and pair.seen[0] is not None
    assert np.array_equal(pair.seen[0].numpy(), np.stack([ep.outcome for ep in cur]))
    assert np.isfinite(learner.last_log.pair_score)


# ----------------------------------------------------------- 5. iteration counter
def test_resume_restores_the_iteration_counter(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    rng = np.random.default_rng(0)
    kw: dict[str, Any] = dict(
        acquisition="random", sparse=False, max_queries_per_iteration=1, refit=False
    )
    fresh = ActiveRewardLearner(
        model(), NoisyOracle(first, 0.1, seed=0), store=path, run_id="r", **kw
    )
    for it in range(3):
        fresh.update(episodes(rng, f"e{it}_", 4))
    assert fresh.iteration == 3
    fresh.store.close()
    resumed = ActiveRewardLearner(
        model(), NoisyOracle(first, 0.1, seed=0), store=path, run_id="r", resume=True, **kw
    )
    assert resumed.iteration == 3  # before: 0
    resumed.update(episodes(rng, "e3_", 4))
    assert [r.metadata["iteration"] for r in resumed.store.records()] == [0, 1, 2, 3]


def test_resume_iteration_counts_comparisons_and_not_seed_runs(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _comparison_run(path, "r", n=2)  # iterations 0, 1
    _comparison_run(path, "seed", n=5)  # iterations 0..4: another run's
    with RatingStore(path, run_id="r") as s:
        s.add_episode(Episode(outcome=[0.1, 0.2], episode_id="x"), 1.0)  # no metadata
    learner = ActiveRewardLearner(
        model(),
        Teacher(),
        store=path,
        run_id="r",
        resume=True,
        seed_ratings=["seed"],
        query="mixed",
    )
    assert learner.iteration == 2
    assert learner.total_queries == 3
    seeded = ActiveRewardLearner(
        model(), Teacher(), store=path, run_id="new", seed_ratings=["seed"]
    )
    assert seeded.iteration == 0


# ----------------------------------------------------------- 6. bad policy update
@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ("reps", r"^policy_update: expected None, a PolicyUpdate or a callable"),
        (3, r"^policy_update: expected None, a PolicyUpdate or a callable"),
        (
            REPSUpdate(0.5, n_samples=7),
            r"^policy_update: weighs n_samples=7 samples, but update\(\) got 4",
        ),
    ],
)
def test_bad_policy_update_is_refused_before_anything_is_observed(bad: Any, message: str) -> None:
    rng = np.random.default_rng(0)
    m = model()
    oracle = NoisyOracle(first, 0.1, seed=0)
    learner = ActiveRewardLearner(m, oracle)
    with pytest.raises(ConfigurationError, match=message):
        learner.update(episodes(rng, "e", 4), policy_update=bad)
    assert (m.n_observed, m.n_ratings, learner.iteration, len(learner.logs)) == (0, 0, 0, 0)
    # the right one goes through
    learner.update(episodes(rng, "f", 4), policy_update=REPSUpdate(0.5, n_samples=4))
    assert m.n_observed == 4 and learner.iteration == 1


# ------------------------------------------------------------- 7. history dupes
def test_episode_handed_in_two_earlier_iterations_enters_the_pool_once() -> None:
    learner = ActiveRewardLearner(
        model(), NoisyOracle(first, 0.1, seed=0), history=2, max_queries_per_iteration=0
    )
    same = Episode(outcome=[0.3, 0.4], episode_id="same")
    learner.update([same])
    learner.update([same, Episode(outcome=[1.0, 1.0], episode_id="x")])
    learner.update([Episode(outcome=[2.0, 2.0], episode_id="cur")])
    assert learner.last_log.n_candidates == 3  # cur, x, same; before: 4


# ------------------------------------------------------ 8. one store, two objects
class StoringOracle:
    """Commits each rating to its own store before returning it (as WebOracle does)."""

    name = "storing"
    stores_ratings = True
    stores_comparisons = False

    def __init__(self, store: RatingStore) -> None:
        self.store = store

    def rate(self, episode: Episode, metadata: Any = None) -> float:
        rating = first(episode)
        self.store.add_episode(episode, rating, rater=self.name, metadata=metadata)
        return rating


def _rate_once(oracle: StoringOracle, store: Any, run_id: str | None) -> ActiveRewardLearner:
    learner = ActiveRewardLearner(
        model(), oracle, store=store, run_id=run_id, acquisition="random", sparse=False,
        max_queries_per_iteration=1, refit=False,
    )  # fmt: skip
    learner.update([Episode(outcome=[0.1 * k, -0.2 * k], episode_id=f"e{k}") for k in range(3)])
    return learner


def test_store_opened_on_the_same_file_and_run_is_written_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    oracle = StoringOracle(RatingStore("r.db", run_id="r"))  # relative path
    learner = _rate_once(oracle, str(tmp_path / "r.db"), "r")  # absolute path
    assert learner.store is not oracle.store
    records = RatingStore(tmp_path / "r.db", run_id="r").records()
    assert [(r.episode_id, r.rater, r.metadata["iteration"]) for r in records] == [
        (learner.logs[0].queries[0].episode_id, "storing", 0)
    ]  # before: two rows


def test_store_of_another_run_or_in_memory_is_not_the_learners(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    oracle = StoringOracle(RatingStore(path, run_id="oracle-run"))
    _rate_once(oracle, path, "r")
    assert len(RatingStore(path, run_id="r").records()) == 1  # the learner wrote its own
    assert len(RatingStore(path, run_id="oracle-run").records()) == 1
    memory_oracle = StoringOracle(RatingStore(":memory:", run_id="r"))
    learner = _rate_once(memory_oracle, RatingStore(":memory:", run_id="r"), None)
    assert len(learner.store.records()) == 1 and len(memory_oracle.store.records()) == 1


# ------------------------------------------------------- a NaN acquisition score
class _NaNAt(arl.acquisition.Acquisition):
    """Scores every candidate 1.0 but one, NaN (torch's argmax would pick the NaN)."""

    def score(self, model, candidates, policy_update=None, samples=None):
        out = torch.ones(len(candidates), dtype=torch.float64)
        out[1] = float("nan")
        return out

    def wants_query(self, score, model, outcome):
        return True


class _NaNPairs(arl.pair_acquisition.PairAcquisition):
    def __init__(self) -> None:
        super().__init__(None)

    def _score(self, mean, var, noise):
        out = torch.ones_like(mean)
        out[0] = float("nan")
        return out


@pytest.mark.parametrize("query", ["rating", "comparison"])
def test_a_nan_score_is_refused_before_anyone_is_asked(query: str) -> None:
    asked: list[Any] = []

    class Counting(Teacher):
        def rate(self, episode: Episode) -> float:
            asked.append(episode)
            return super().rate(episode)

        def compare(self, a: Episode, b: Episode) -> float:
            asked.append((a, b))
            return super().compare(a, b)

    kwargs: dict[str, Any] = {"query": query}
    if query == "comparison":
        kwargs["pair_acquisition"] = _NaNPairs()
    learner = ActiveRewardLearner(model(), Counting(), acquisition=_NaNAt(), **kwargs)
    name = "acquisition" if query == "rating" else "pair_acquisition"
    with pytest.raises(arl.errors.ValueRangeError, match=f"^{name}: .*NaN for 1 of"):
        learner.update(episodes(np.random.default_rng(3), "e", 4))
    assert asked == [] and learner.total_queries == 0


def test_mixed_queries_refuse_a_negative_score_before_anyone_is_asked() -> None:
    asked: list[Any] = []

    class Counting(Teacher):
        def rate(self, episode: Episode) -> float:
            asked.append(episode)
            return super().rate(episode)

    rng = np.random.default_rng(5)
    m = model()
    m.add(rng.normal(size=(6, 2)), -1000.0 + rng.normal(size=6))  # UCB's μ + βσ < 0
    m.fit()
    ucb = arl.acquisition.UCB(threshold=None)  # asks whatever its score
    learner = ActiveRewardLearner(m, Counting(), acquisition=ucb, query="mixed")
    with pytest.raises(arl.errors.ValueRangeError, match="^acquisition: query='mixed' weighs"):
        learner.update(episodes(rng, "e", 4))
    assert asked == [] and learner.total_queries == 0
    # the same scores are fine when only ratings are asked (nothing is weighed)
    rated = ActiveRewardLearner(m, Counting(), acquisition=ucb, max_queries=1)
    far = [Episode(outcome=np.array([8.0, 8.0 + k]), episode_id=f"f{k}") for k in range(3)]
    rated.update(far)  # far from the rated outcomes: the largest σ, the best UCB
    assert len(asked) == 1 and rated.last_log.max_score < 0
