"""Issue 15 (hardening) for ActiveRewardLearner: run ids, resume/seed checks, input
validation before any oracle question, the store checked at construction, and
property tests of the public inputs."""

from __future__ import annotations

import sqlite3
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import event, given, settings
from hypothesis import strategies as st

from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, RatingStore
from arl_wrappers.acquisition import Acquisition
from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, StoreError


class Highest(Acquisition):
    """Score = first outcome coordinate; always wants the query (forces the oracle)."""

    def score(self, model, candidates, policy_update=None, samples=None):  # noqa: ANN001
        return candidates[:, 0].to(torch.float64)

    def wants_query(self, score, model, outcome):  # noqa: ANN001
        return True


class CountingOracle:
    """Answers from a list (or a constant) and counts the questions."""

    name = "counting"

    def __init__(self, answer: Any = 1.0) -> None:
        self.answer, self.calls = answer, 0

    def rate(self, episode: Episode) -> Any:
        self.calls += 1
        return self.answer


def ep(outcome: Any, episode_id: str) -> Episode:
    return Episode(outcome=np.atleast_1d(np.asarray(outcome, dtype=float)), episode_id=episode_id)


def _filled(path: Path, run_id: str, xs: list[list[float]], prefix: str = "x") -> None:
    with RatingStore(path, run_id=run_id) as store:
        for i, x in enumerate(xs):
            store.add(x, float(10 * i + 1), episode_id=f"{prefix}{i}", rater="t")


def _read_only(store: RatingStore) -> None:
    """Reopen the store's connection with SQLite's ``mode=ro`` (tests run as root, so
    ``chmod`` cannot make a file unwritable; this is the refusal a non-root user
    gets for a file without write permission)."""
    assert store._conn is not None
    store._conn.close()
    store._conn = sqlite3.connect(
        f"file:{store.path}?mode=ro", uri=True, isolation_level=None, check_same_thread=False
    )


# ------------------------------------------------------------------------ run_id
def test_run_id_differing_from_a_store_object_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "a", [[0.0, 0.0]])
    store = RatingStore(path, run_id="a")
    with pytest.raises(ConfigurationError, match=r"^run_id: 'b' differs .*'a'"):
        ActiveRewardLearner(
            GPRewardModel(2), CountingOracle(), store=store, run_id="b", resume=True
        )
    # the same run, or no run_id at all, uses the store's run
    same = ActiveRewardLearner(
        GPRewardModel(2), CountingOracle(), store=store, run_id="a", resume=True
    )
    assert same.run_id == "a" and same.model.n_ratings == 1
    implicit = ActiveRewardLearner(GPRewardModel(2), CountingOracle(), store=store)
    assert implicit.run_id == "a"
    store.close()
    # a path is opened on the run asked for
    by_path = ActiveRewardLearner(
        GPRewardModel(2), CountingOracle(), store=path, run_id="b", resume=True
    )
    assert by_path.run_id == by_path.store.run_id == "b" and by_path.model.n_ratings == 0
    by_path.store.close()
    assert ActiveRewardLearner(GPRewardModel(2), CountingOracle()).run_id == "default"


@pytest.mark.parametrize("run_id", ["", "all", 3])
def test_bad_run_id_is_refused(run_id: Any) -> None:
    with pytest.raises(ConfigurationError, match="^run_id:"):
        ActiveRewardLearner(GPRewardModel(1), CountingOracle(), run_id=run_id)


# ------------------------------------------------------------------ seed_ratings
def test_unknown_seed_run_is_refused_listing_the_runs(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "box", [[0.0, 0.0]])
    _filled(path, "cup", [[1.0, 1.0]])
    with pytest.raises(
        ConfigurationError, match=r"^seed_ratings: no run 'bxo' .*runs there: \['box', 'cup'\]"
    ):
        ActiveRewardLearner(
            GPRewardModel(2), CountingOracle(), store=path, run_id="pestle", seed_ratings=["bxo"]
        )
    ok = ActiveRewardLearner(
        GPRewardModel(2), CountingOracle(), store=path, run_id="pestle", seed_ratings=["box"]
    )
    assert ok.model.n_ratings == 1 and ok.total_queries == 0
    ok.store.close()


@pytest.mark.parametrize("seed", ["box", [3], [""], {"box"}])
def test_seed_ratings_must_be_a_list_of_run_ids(tmp_path: Path, seed: Any) -> None:
    path = tmp_path / "r.db"
    _filled(path, "box", [[0.0, 0.0]])
    with pytest.raises(ConfigurationError, match="^seed_ratings:"):
        ActiveRewardLearner(GPRewardModel(2), CountingOracle(), store=path, seed_ratings=seed)


def test_seed_run_of_another_outcome_dim_is_refused_before_loading(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "box", [[0.0, 0.0, 0.0]])
    _filled(path, "cup", [[1.0, 1.0]])
    model = GPRewardModel(2)
    with pytest.raises(ConfigurationError, match=r"^seed_ratings: run 'box' .*3 entries"):
        ActiveRewardLearner(model, CountingOracle(), store=path, seed_ratings=["cup", "box"])
    assert model.n_ratings == 0  # "cup" was not loaded either


# ------------------------------------------------------------ resume twice
def test_resuming_twice_into_one_model_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "r", [[0.0, 0.0], [1.0, 0.5]])
    model = GPRewardModel(2)
    first = ActiveRewardLearner(model, CountingOracle(), store=path, run_id="r", resume=True)
    assert model.n_ratings == 2 and first.total_queries == 2
    with pytest.raises(ConfigurationError, match=r"^resume: the model already holds 2 of the 2"):
        ActiveRewardLearner(model, CountingOracle(), store=path, run_id="r", resume=True)
    assert model.n_ratings == 2  # not 4
    with pytest.raises(ConfigurationError, match="^seed_ratings: the model already holds"):
        ActiveRewardLearner(model, CountingOracle(), store=path, run_id="s", seed_ratings=["r"])
    assert model.n_ratings == 2
    first.store.close()


def test_resume_after_the_model_already_holds_the_ratings_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "r", [[0.0, 0.0], [1.0, 0.5]])
    model = GPRewardModel(2)
    x, y = RatingStore(path, run_id="r").load()
    model.add(x[1:], y[1:])  # one of the two, added by hand
    with pytest.raises(ConfigurationError, match=r"^resume: .*1 of the 2 .*'x1'"):
        ActiveRewardLearner(model, CountingOracle(), store=path, run_id="r", resume=True)
    assert model.n_ratings == 1


def test_resume_into_a_model_with_other_ratings_and_a_run_named_twice(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "r", [[0.0, 0.0], [1.0, 0.5]])
    model = GPRewardModel(2)
    model.add(np.array([[5.0, 5.0]]), np.array([99.0]))  # unrelated prior rating
    learner = ActiveRewardLearner(
        model, CountingOracle(), store=path, run_id="r", resume=True, seed_ratings=["r"]
    )
    assert model.n_ratings == 3  # 1 + the run once, though named by resume and seed_ratings
    assert learner.total_queries == 2
    np.testing.assert_array_equal(model.train_ratings.numpy(), [99.0, 1.0, 11.0])
    learner.store.close()


# ------------------------------------------------------------------ update input
@pytest.mark.parametrize("bad", [None, 3, 2.5, object(), "episodes", b"x", {"a": 1}])
def test_update_refuses_non_episode_input_naming_episodes(bad: Any) -> None:
    oracle = CountingOracle()
    learner = ActiveRewardLearner(
        GPRewardModel(1), oracle, acquisition=Highest(), store=RatingStore(":memory:")
    )
    with pytest.raises(ConfigurationError, match="^episodes:"):
        learner.update(bad)
    assert oracle.calls == 0 and len(learner.store) == 0 and learner.iteration == 0
    assert learner.model.n_observed == 0  # the model did not see anything


def _mutated(field: str, value: Any) -> Episode:
    e = ep([0.5], "m")
    setattr(e, field, value)  # Episode is a plain dataclass: fields can be replaced
    return e


@pytest.mark.parametrize(
    ("field", "value", "error"),
    [
        ("outcome", np.array([np.nan]), "outcome"),
        ("outcome", [np.inf], "outcome"),
        ("outcome", np.zeros((1, 1)), "outcome"),
        ("outcome", [1.0, 2.0], "length 2"),
        ("outcome", "ab", "outcome"),
        ("episode_id", 5, "episode_id"),
        ("episode_id", "", "episode_id"),
        ("true_return", "lots", "true_return"),
        ("true_return", float("nan"), "true_return"),
    ],
)
def test_mutated_episodes_are_refused_before_the_oracle(field: str, value: Any, error: str) -> None:
    oracle = CountingOracle()
    store = RatingStore(":memory:")
    learner = ActiveRewardLearner(GPRewardModel(1), oracle, acquisition=Highest(), store=store)
    with pytest.raises(ARLError, match=rf"^episodes: item 1 .*{error}"):
        learner.update([ep([0.1], "fine"), _mutated(field, value)])
    assert oracle.calls == 0 and len(store) == 0 and learner.model.n_observed == 0


def test_reused_episode_id_with_a_new_outcome_is_an_error() -> None:
    oracle = CountingOracle(5.0)
    store = RatingStore(":memory:")
    learner = ActiveRewardLearner(GPRewardModel(2), oracle, acquisition=Highest(), store=store)
    assert [q.episode_id for q in learner.update([ep([0.0, 0.0], "same")])] == ["same"]
    assert oracle.calls == 1 and len(store) == 1
    with pytest.raises(ValueError, match=r"^episodes: item 0 has episode_id 'same', already rated"):
        learner.update([ep([5.0, -3.0], "same")])
    assert oracle.calls == 1 and len(store) == 1 and learner.model.n_ratings == 1
    # the same episode again (same id, same outcome) is still "already rated"
    assert learner.update([ep([0.0, 0.0], "same")]) == []
    assert learner.last_log.stop_reason == "rated" and oracle.calls == 1


def test_reused_episode_id_after_resume_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "r", [[0.0, 0.0]], prefix="it0-")
    oracle = CountingOracle()
    learner = ActiveRewardLearner(
        GPRewardModel(2), oracle, acquisition=Highest(), store=path, run_id="r", resume=True
    )
    with pytest.raises(ValueError, match="^episodes: item 0 has episode_id 'it0-0'"):
        learner.update([ep([0.3, 0.3], "it0-0")])
    assert oracle.calls == 0 and len(learner.store) == 1
    learner.store.close()


@pytest.mark.parametrize("answer", ["good", object(), [1.0, 2.0], 10**400])
def test_oracle_answer_that_is_not_a_number_names_rating(answer: Any) -> None:
    store = RatingStore(":memory:")
    learner = ActiveRewardLearner(
        GPRewardModel(1), CountingOracle(answer), acquisition=Highest(), store=store
    )
    with pytest.raises(ARLError, match="^rating:"):
        learner.update([ep([0.5], "a")])
    assert len(store) == 0 and learner.model.n_ratings == 0


# ------------------------------------------------------------- store at construction
def test_store_of_another_outcome_dim_is_refused_at_construction(tmp_path: Path) -> None:
    oracle = CountingOracle()
    declared = RatingStore(":memory:", outcome_dim=2)
    with pytest.raises(ConfigurationError, match=r"^store: .*2 entries.*outcome_dim is 1"):
        ActiveRewardLearner(GPRewardModel(1), oracle, store=declared)
    filled = RatingStore(":memory:")
    filled.add([1.0, 2.0], 1.0, episode_id="a")
    with pytest.raises(ConfigurationError, match=r"^store: .*2 entries.*outcome_dim is 1"):
        ActiveRewardLearner(GPRewardModel(1), oracle, store=filled)
    path = tmp_path / "r.db"
    _filled(path, "default", [[0.0, 0.0, 0.0]])
    with pytest.raises(ConfigurationError, match="^store: .*outcome_dim 2"):
        ActiveRewardLearner(GPRewardModel(2), oracle, store=path)
    assert oracle.calls == 0 and len(filled) == 1


def test_read_only_or_closed_store_is_refused_at_construction(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "default", [[0.0]])
    oracle = CountingOracle()
    store = RatingStore(path)
    _read_only(store)
    with pytest.raises(StoreError, match=r"^store: path: .*r\.db.*cannot be written"):
        ActiveRewardLearner(GPRewardModel(1), oracle, acquisition=Highest(), store=store)
    store.close()
    with pytest.raises(StoreError, match="^store: .*closed"):
        ActiveRewardLearner(GPRewardModel(1), oracle, acquisition=Highest(), store=store)
    assert oracle.calls == 0


class StoringOracle(CountingOracle):
    """An oracle that commits its ratings to its own store (like ``WebOracle``)."""

    stores_ratings = True

    def __init__(self, store: RatingStore) -> None:
        super().__init__(2.0)
        self.store = store

    def rate(self, episode: Episode, metadata: Any = None) -> Any:
        rating = super().rate(episode)
        self.store.add_episode(episode, rating, rater=self.name, metadata=metadata)
        return rating


def test_an_oracle_own_store_is_checked_too(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    _filled(path, "default", [[0.0]])
    own = RatingStore(path)
    _read_only(own)
    oracle = StoringOracle(own)
    with pytest.raises(StoreError, match="^oracle: path:.*cannot be written"):
        ActiveRewardLearner(GPRewardModel(1), oracle, acquisition=Highest())
    wrong_dim = StoringOracle(RatingStore(":memory:", outcome_dim=3))
    with pytest.raises(ConfigurationError, match="^oracle: .*3 entries"):
        ActiveRewardLearner(GPRewardModel(1), wrong_dim, acquisition=Highest())
    good = StoringOracle(RatingStore(":memory:"))
    learner = ActiveRewardLearner(GPRewardModel(1), good, acquisition=Highest())
    learner.update([ep([0.4], "a")])
    assert len(good.store) == 1 and learner.model.n_ratings == 1
    assert oracle.calls == wrong_dim.calls == 0
    own.close()


# ---------------------------------------------------------------- properties
floats = st.floats(allow_nan=True, allow_infinity=True)
outcomes = st.one_of(
    st.lists(st.floats(-10, 10), min_size=2, max_size=2),
    st.lists(floats, min_size=0, max_size=3),
    st.lists(st.lists(st.floats(-1, 1), min_size=1, max_size=2), min_size=1, max_size=2),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.text(max_size=2),
)
episode_ids = st.one_of(st.text(min_size=1, max_size=4), st.integers(), st.just(""))
answers = st.one_of(
    st.floats(-10, 10),
    st.floats(-4, 4),
    floats,
    st.none(),
    st.text(max_size=3),
    st.integers(min_value=-(10**400), max_value=10**400),
)


@st.composite
def episode_lists(draw: st.DrawFn) -> list[Any]:
    n = draw(st.sampled_from([0, 1, 1, 2, 2, 3]))
    items: list[Any] = []
    for k in range(n):
        e = Episode(outcome=[0.1 * k, 0.0], episode_id=f"e{k}")
        if draw(st.integers(0, 3)) == 0:
            e.outcome = draw(outcomes)
        if draw(st.integers(0, 3)) == 0:
            e.episode_id = draw(episode_ids)
        if draw(st.integers(0, 3)) == 0:
            e.true_return = draw(st.one_of(floats, st.text(max_size=2)))
        e.info = {"obj": object()}  # not stored: never a reason to refuse
        items.append(e if draw(st.integers(0, 7)) else draw(st.one_of(st.none(), outcomes)))
    return items


@settings(max_examples=40, deadline=None)
@given(
    episodes=episode_lists(),
    answer=answers,
    rating_range=st.sampled_from([None, (-5.0, 5.0)]),
    on_disk=st.booleans(),
)
def test_property_update_accepts_or_refuses_naming_the_argument(
    episodes: list[Any], answer: Any, rating_range: Any, on_disk: bool
) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path: Any = Path(tmp) / "p.db" if on_disk else ":memory:"
        store = RatingStore(path, rating_range=rating_range)
        store.add([9.0, 9.0], 0.0, episode_id="old")
        oracle = CountingOracle(answer)
        learner = ActiveRewardLearner(
            GPRewardModel(2),
            oracle,
            acquisition=Highest(),
            store=store,
            max_queries_per_iteration=1,
            refit=False,
            sparse=False,
        )
        try:
            queries = learner.update(episodes)
        except ARLError as exc:
            name = str(exc).split(":")[0]
            event(f"refused: {name}")
            assert name in ("episodes", "rating"), exc
            assert len(store) == 1 and learner.model.n_ratings == 0  # nothing stored/added
            if name == "episodes":
                assert oracle.calls == 0 and learner.model.n_observed == 0
            else:  # the oracle's answer itself was refused
                assert oracle.calls == 1
        else:
            event("accepted" if queries else "accepted, no query")
            assert len(store) == 1 + len(queries) == 1 + learner.model.n_ratings
            assert oracle.calls == len(queries) + len(learner.last_log.skipped)
            for q in queries:
                assert np.isfinite(q.rating) and q.rating == float(answer)
                if rating_range is not None:
                    assert rating_range[0] <= q.rating <= rating_range[1]
            assert [r.episode_id for r in store.records()[1:]] == [q.episode_id for q in queries]
        store.close()


@settings(max_examples=30, deadline=None)
@given(
    run_id=st.one_of(st.sampled_from([None, "a", "b", "", "all"]), st.text(max_size=2)),
    seed=st.one_of(
        st.none(),
        st.lists(st.sampled_from(["a", "b"]), max_size=2),
        st.lists(st.one_of(st.sampled_from(["a", "b", "zz", ""]), st.integers()), max_size=2),
        st.text(max_size=2),
    ),
    resume=st.booleans(),
)
def test_property_constructor_accepts_or_names_the_argument(
    run_id: Any, seed: Any, resume: bool
) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.db"
        _filled(path, "a", [[0.0, 1.0]])
        _filled(path, "b", [[2.0, 3.0]])
        oracle = CountingOracle()
        store = RatingStore(path, run_id="a")
        model = GPRewardModel(2)
        try:
            learner = ActiveRewardLearner(
                model, oracle, store=store, run_id=run_id, seed_ratings=seed, resume=resume
            )
        except ARLError as exc:
            event("refused")
            assert str(exc).split(":")[0] in ("run_id", "seed_ratings", "resume"), exc
            assert model.n_ratings == 0
        else:
            event("accepted")
            assert run_id in (None, "a") and learner.run_id == "a"
            runs = {"a"} if resume else set()
            runs |= set(seed or [])
            assert runs <= {"a", "b"}
            assert model.n_ratings == len(runs)
            assert learner.total_queries == (1 if "a" in runs else 0)
        assert oracle.calls == 0 and len(store) == 1
        store.close()


def test_shape_error_is_still_a_shape_error() -> None:
    learner = ActiveRewardLearner(GPRewardModel(1), CountingOracle())
    with pytest.raises(ShapeError, match="^episodes"):
        learner.update([ep([1.0, 2.0], "a")])


# ------------------------------------------------- REPS agents resuming a rated run
class _Bandit:
    """A 2-D quadratic bandit with the ``rollout_batch`` path: outcome = omega."""

    def __init__(self) -> None:
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(0.0, 0.0, (1,), np.float64)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        return np.zeros(1), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        w = np.asarray(action, dtype=np.float64)
        return np.zeros(1), -float(np.sum((w - 1.0) ** 2)), True, False, {"outcome": w.copy()}

    def rollout_batch(self, omegas: np.ndarray) -> dict[str, np.ndarray]:
        w = np.asarray(omegas, dtype=np.float64)
        return {"outcomes": w.copy(), "rewards": -np.sum((w - 1.0) ** 2, axis=1)}


class _SumOracle:
    def __init__(self) -> None:
        self.calls = 0

    def rate(self, episode: Episode) -> float:
        self.calls += 1
        return -float(np.sum((episode.outcome - 1.0) ** 2))


def test_a_fresh_reps_agent_resumes_a_rated_run_without_id_clashes(tmp_path: Path) -> None:
    """Before, REPS named episodes it{k}-{i} in every agent: a fresh agent resuming a
    run re-used the ids the first agent had rated (they were then silently skipped)."""
    from arl_wrappers.acquisition import PI
    from arl_wrappers.policy_search import REPS

    path = tmp_path / "r.db"
    first = ActiveRewardLearner(
        GPRewardModel(2), _SumOracle(), acquisition=PI(threshold=None), store=path, run_id="r"
    )
    REPS(_Bandit(), n_samples=10, seed=0, reward_learner=first, m_step="ml").learn(30)
    rated_first = first.store.episode_ids("r")
    n_first = len(rated_first)
    assert n_first == first.total_queries >= 1
    first.store.close()
    oracle = _SumOracle()
    again = ActiveRewardLearner(
        GPRewardModel(2),
        oracle,
        acquisition=PI(threshold=None),
        store=path,
        run_id="r",
        resume=True,
    )
    assert again.model.n_ratings == n_first
    seen: list[str] = []
    update = again.update

    def spy(episodes: list[Episode], policy_update: Any = None) -> Any:
        seen.extend(ep.episode_id for ep in episodes)
        return update(episodes, policy_update=policy_update)

    again.update = spy  # type: ignore[method-assign]
    agent = REPS(_Bandit(), n_samples=10, seed=1, reward_learner=again, m_step="ml")
    agent.learn(20)  # before: its ids it0-*, it1-* were those the first agent had rated
    assert len(seen) == 20 and not set(seen) & rated_first
    assert len(again.store.episode_ids("r")) == n_first + oracle.calls
    again.store.close()


def test_reps_agent_keeps_its_episode_prefix_through_save_and_load(tmp_path: Path) -> None:
    from arl_wrappers.policy_search import REPS

    agent = REPS(_Bandit(), n_samples=10, seed=0, m_step="ml")
    agent.learn(20)
    other = REPS(_Bandit(), n_samples=10, seed=0, m_step="ml")
    assert agent.episode_prefix != other.episode_prefix
    agent.save(tmp_path / "a.json")
    loaded = REPS.load(tmp_path / "a.json", _Bandit())
    assert loaded.episode_prefix == agent.episode_prefix and loaded.iteration == 2


def test_a_learner_closes_the_store_it_opened_when_the_oracles_store_is_refused(
    tmp_path: Path,
) -> None:
    """The last constructor check (the oracle's own store) closes the store the learner
    opened from a path, as every earlier refusal does; ``close()`` and ``with`` close it
    on a working learner, and a store object passed in stays the caller's."""
    import arl_wrappers as arl

    shut = RatingStore(tmp_path / "oracle.db")
    shut.close()

    class StoringOracle(arl.NoisyOracle):
        stores_ratings = True
        store = shut

    opened: list[RatingStore] = []
    init = RatingStore.__init__

    def spy(self: RatingStore, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        opened.append(self)

    mp = pytest.MonkeyPatch()
    mp.setattr(RatingStore, "__init__", spy)
    try:
        with pytest.raises(StoreError, match="oracle: the rating store .* is closed"):
            ActiveRewardLearner(
                GPRewardModel(2), StoringOracle(lambda ep: 0.0, seed=0), store=tmp_path / "r.db"
            )
        assert len(opened) == 1 and opened[0].closed
        with ActiveRewardLearner(
            GPRewardModel(2), arl.NoisyOracle(lambda ep: 0.0, seed=0), store=tmp_path / "s.db"
        ) as learner:
            assert not learner.store.closed
        assert learner.store.closed
    finally:
        mp.undo()
    mine = RatingStore(tmp_path / "t.db")
    learner = ActiveRewardLearner(
        GPRewardModel(2), arl.NoisyOracle(lambda ep: 0.0, seed=0), store=mine
    )
    learner.close()
    assert not mine.closed
    mine.close()
