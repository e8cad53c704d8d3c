"""ActiveRewardLearner.update interrupted (Ctrl-C, a failing fit or store) and called
again in the same process, as in a notebook: the retry continues the iteration, and
the run ends as the one that was never interrupted."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, NoisyOracle
from arl_wrappers.errors import StoreError
from arl_wrappers.oracle import RaterPanel
from arl_wrappers.store import RatingStore


def truth(ep: Episode) -> float:
    return float(-10.0 * np.sum(np.asarray(ep.outcome) ** 2))


def batches(n_iter: int = 3, n: int = 8) -> list[list[Episode]]:
    rng = np.random.default_rng(0)
    return [
        [Episode(outcome=rng.normal(size=2), episode_id=f"it{i}_ep{j}") for j in range(n)]
        for i in range(n_iter)
    ]


class Interrupt:
    """The person presses Ctrl-C at question ``k`` (1-based; None: never), after the
    answers before it were stored. Rates and compares through ``inner``."""

    def __init__(self, inner: Any, k: int | None) -> None:
        self.inner, self.k, self.calls, self.name = inner, k, 0, inner.name
        self.asked: list[Any] = []

    def _tick(self) -> None:
        self.calls += 1
        if self.calls == self.k:
            raise KeyboardInterrupt

    def rate(self, episode: Episode) -> float | None:
        self._tick()
        self.asked.append(episode.episode_id)
        return self.inner.rate(episode)

    def compare(self, a: Episode, b: Episode) -> float | None:
        self._tick()
        self.asked.append((a.episode_id, b.episode_id))
        return self.inner.compare(a, b)

    def resume_state(self) -> dict[str, np.ndarray]:
        return self.inner.resume_state()

    def load_resume_state(self, state: dict[str, np.ndarray]) -> None:
        self.inner.load_resume_state(state)


def run(
    k: int | None = None,
    *,
    acquisition: Any = "epd",
    panel: bool = False,
    break_store: Callable[[RatingStore], None] | None = None,
    **options: Any,
) -> tuple[ActiveRewardLearner, Interrupt, RatingStore]:
    """Three iterations; an update that raises is called again with the same batch."""
    warnings.simplefilter("ignore")
    store = RatingStore(":memory:")
    first = NoisyOracle(truth, 1.0, seed=1, name="alice")
    person = Interrupt(first, k)
    oracle: Any = (
        RaterPanel([person, NoisyOracle(truth, 30.0, seed=2, name="bob")]) if panel else person
    )
    learner = ActiveRewardLearner(
        GPRewardModel(2, n_restarts=1, seed=0),
        oracle,
        acquisition=acquisition,
        store=store,
        max_queries_per_iteration=3,
        **options,
    )
    if break_store is not None:
        break_store(store)
    for batch in batches():
        try:
            learner.update(batch)
        except (KeyboardInterrupt, StoreError):
            learner.update(batch)
    return learner, person, store


def answers(store: RatingStore) -> list[tuple[Any, ...]]:
    return [(r.episode_id, r.rater, r.rating) for r in store.records()] + [
        (c.episode_a, c.episode_b, c.rater, c.label) for c in store.comparisons()
    ]


def same_model(a: ActiveRewardLearner, b: ActiveRewardLearner) -> None:
    x = np.random.default_rng(5).normal(size=(6, 2))
    np.testing.assert_allclose(a.reward(x).numpy(), b.reward(x).numpy(), rtol=1e-9, atol=1e-9)
    for key, value in a.model.observation_state().items():
        np.testing.assert_array_equal(value, b.model.observation_state()[key])


@pytest.mark.parametrize(
    ("acquisition", "panel", "k"), [("hedge", False, 3), ("random", False, 4), ("epd", True, 2)]
)
def test_a_retry_after_ctrl_c_with_nothing_stored_asks_what_the_run_would_have(
    acquisition: str, panel: bool, k: int
) -> None:
    """Ctrl-C at an iteration's first question: Hedge's and Random's draws and a panel's
    turn are put back, so the same questions go to the same raters."""
    ref, _, ref_store = run(acquisition=acquisition, panel=panel)
    got, person, store = run(k, acquisition=acquisition, panel=panel)
    assert person.calls > k  # the interrupt happened and the run went on
    assert answers(store) == answers(ref_store)
    same_model(got, ref)


def test_a_retry_after_a_stored_answer_observes_the_episodes_once() -> None:
    """Ctrl-C after an answer of iteration 1 was stored: the retry continues the
    iteration (3 answers at most per iteration, none asked twice), the scaling
    statistics count each episode once (24 = 3 × 8), and the run asks and ends as the
    one never interrupted."""
    ref, ref_person, ref_store = run(acquisition="random")
    got, person, store = run(5, acquisition="random")
    assert person.asked == ref_person.asked and answers(store) == answers(ref_store)
    same_model(got, ref)
    assert person.calls > 5 and len(got.logs[0].queries) == 3  # Ctrl-C in iteration 1
    assert got.model.observation_state()["count"].item() == 24
    assert len(person.asked) == len(set(person.asked))  # nobody asked twice
    per_iteration = [len(log.queries) for log in got.logs]
    assert [log.iteration for log in got.logs] == [0, 1, 2]
    assert all(n <= 3 for n in per_iteration)
    assert sum(per_iteration) == len(store) == got.model.n_ratings == got.total_queries


def test_a_fit_interrupted_by_ctrl_c_is_made_at_the_retry() -> None:
    """Ctrl-C inside the re-fit that ends iteration 1: the retry (which has nothing more
    to ask) still fits, and the run ends as the one never interrupted."""
    ref, _, ref_store = run()
    hits = {"n": 0}
    real_fit = GPRewardModel.fit

    def fit_once_interrupted(self: GPRewardModel) -> Any:
        hits["n"] += 1
        if hits["n"] == 2:
            raise KeyboardInterrupt
        return real_fit(self)

    mp = pytest.MonkeyPatch()
    mp.setattr(GPRewardModel, "fit", fit_once_interrupted)
    try:
        got, _, store = run()
    finally:
        mp.undo()
    assert hits["n"] == len([log for log in ref.logs if log.queries]) + 1
    assert answers(store) == answers(ref_store)
    same_model(got, ref)


def test_a_failed_progress_record_is_written_by_the_retry_without_asking_again() -> None:
    """The store refuses one progress record: the retry finishes that iteration (its
    record written, nothing asked again) and the run is the one without the failure."""
    ref, _, ref_store = run()

    def fail_second_record(store: RatingStore) -> None:
        real = store.save_progress
        calls = {"n": 0}

        def save(*args: Any, **kwargs: Any) -> None:
            calls["n"] += 1
            if calls["n"] == 2:
                raise StoreError("path: cannot write: database is locked")
            real(*args, **kwargs)

        store.save_progress = save  # type: ignore[method-assign]

    got, _, store = run(break_store=fail_second_record)
    assert [log.iteration for log in got.logs] == [0, 1, 2]
    assert answers(store) == answers(ref_store)
    assert store.progress() is not None and store.progress()[0] == 3
    same_model(got, ref)


def test_a_retried_comparison_iteration_asks_no_pair_twice_and_keeps_its_cap() -> None:
    """Ctrl-C at the 3rd comparison of iteration 0: the retry does not ask the two
    answered pairs again, and the iteration holds 3 comparisons (its cap)."""
    opts = {"query": "comparison", "pair_acquisition": "variance"}
    ref, ref_person, ref_store = run(**opts)
    got, person, store = run(3, **opts)
    assert len(person.asked) == len(set(person.asked))
    assert [len(log.queries) for log in got.logs] == [len(log.queries) for log in ref.logs]
    assert answers(store) == answers(ref_store)
    assert person.asked == ref_person.asked


@pytest.mark.parametrize("query", ["rating", "comparison"])
def test_an_answer_the_store_could_not_write_is_stored_by_the_retry_not_asked_again(
    query: str,
) -> None:
    """The store refuses one answer's write (a locked file): the retry stores that
    answer instead of asking the person again, and the run is the one without it."""
    opts: dict[str, Any] = {"acquisition": "random"}
    if query == "comparison":
        opts.update(query="comparison", pair_acquisition="variance")
    ref, ref_person, ref_store = run(**opts)
    method = "add_episode" if query == "rating" else "add_comparison_episodes"

    def fail_fourth_write(store: RatingStore) -> None:
        real = getattr(store, method)
        calls = {"n": 0}

        def add(*args: Any, **kwargs: Any) -> Any:
            calls["n"] += 1
            if calls["n"] == 4:
                raise StoreError("path: cannot write: database is locked")
            return real(*args, **kwargs)

        setattr(store, method, add)

    got, person, store = run(break_store=fail_fourth_write, **opts)
    assert len(person.asked) == len(set(person.asked))  # nobody asked twice
    assert person.asked == ref_person.asked
    assert answers(store) == answers(ref_store)
    same_model(got, ref)


def test_an_update_with_other_episodes_first_finishes_the_interrupted_iteration() -> None:
    """Ctrl-C after an answer of iteration 1, then the loop goes on with the next batch
    (a collector loop): iteration 1 is finished with the answers it has (stop reason
    "interrupted", observed once, fitted), and the new batch is iteration 2 with its
    own cap of 3."""
    warnings.simplefilter("ignore")
    store = RatingStore(":memory:")
    person = Interrupt(NoisyOracle(truth, 1.0, seed=1, name="alice"), 5)
    learner = ActiveRewardLearner(
        GPRewardModel(2, n_restarts=1, seed=0),
        person,
        acquisition="random",
        store=store,
        max_queries_per_iteration=3,
    )
    b0, b1, b2 = batches()
    learner.update(b0)
    with pytest.raises(KeyboardInterrupt):
        learner.update(b1)
    fits = {"n": 0}
    real_fit = learner.model.fit

    def counting_fit() -> Any:
        fits["n"] += 1
        return real_fit()

    learner.model.fit = counting_fit  # type: ignore[method-assign]
    learner.update(b2)
    assert [(log.iteration, log.stop_reason) for log in learner.logs] == [
        (0, "budget"),
        (1, "interrupted"),
        (2, "budget"),
    ]
    assert [len(log.queries) for log in learner.logs] == [3, 1, 3]
    assert {q.episode_id[:3] for q in learner.logs[2].queries} == {"it2"}
    assert fits["n"] == 2  # the interrupted iteration's owed fit, then iteration 2's
    assert learner.iteration == 3 and learner.model.observation_state()["count"].item() == 24
    assert len(store) == learner.model.n_ratings == learner.total_queries == 7
    assert store.progress() is not None and store.progress()[0] == 3
