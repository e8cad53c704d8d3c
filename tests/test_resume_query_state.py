"""The query state in a run's progress record: a resumed learner's acquisition, pair
acquisition and oracle go on with the random state and running state (GP-Hedge's
gains, a panel's turn) they had when the run stopped, so it asks the questions and
gets the answers of the same run without a stop. References: that run."""

from __future__ import annotations

import math
import sqlite3
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, PI, Hedge, Random
from arl_wrappers.comparison_oracle import BoltzmannOracle, PreferenceTeacher
from arl_wrappers.errors import ValueRangeError
from arl_wrappers.oracle import MistakeRater, RaterPanel, SkippingRater
from arl_wrappers.pair_acquisition import RandomPairs
from arl_wrappers.store import RatingStore

pytestmark = pytest.mark.usefixtures("one_thread")

HYPERPRIORS = {"lengthscale": (0.0, 0.5), "outputscale": (0.0, 0.5), "noise": (-2.0, 0.5)}
TEST = np.array([[-1.0, 2.0], [0.0, 1.0], [1.0, 1.0], [2.0, 0.0], [-2.0, 3.0]])


def _truth(ep: arl.Episode) -> float:
    return float(-10.0 * np.sum((ep.outcome - 1.0) ** 2))


def _episodes(it: int) -> list[arl.Episode]:
    rng = np.random.default_rng(2000 + it)
    centre = np.array([-2.0, 3.0]) + 0.3 * it
    return [
        arl.Episode(outcome=centre + 1.5 * rng.normal(size=2), episode_id=f"it{it}-ep{j}")
        for j in range(8)
    ]


Parts = Callable[[], dict[str, Any]]


def _learner(path: Path, parts: Parts, resume: bool = False) -> arl.ActiveRewardLearner:
    model = arl.GPRewardModel(2, n_restarts=1, max_iter=40, hyperpriors=HYPERPRIORS)
    return arl.ActiveRewardLearner(
        model, store=path, resume=resume, sparse=False, max_queries_per_iteration=2, **parts()
    )


def _asked(learner: arl.ActiveRewardLearner, its: range) -> list[list[tuple[Any, ...]]]:
    """Per iteration: (episode id, other episode id, rating or label, rater) of each query."""
    out = []
    for it in its:
        queries = learner.update(_episodes(it))
        out.append(
            [
                (
                    q.episode_id,
                    q.episode_b,
                    q.label if q.kind == "comparison" else q.rating,
                    q.rater,
                )
                for q in queries
            ]
        )
    return out


def _stopped_and_resumed(
    tmp_path: Path, parts: Parts, n: int = 6, stop: int = 3
) -> tuple[arl.ActiveRewardLearner, arl.ActiveRewardLearner]:
    """The run of ``n`` iterations without a stop, and the same run stopped after
    ``stop`` and resumed by a fresh learner over fresh ``parts()``: same questions,
    same answers, same model."""
    whole = _learner(tmp_path / "whole.db", parts)
    asked_whole = _asked(whole, range(n))
    part = _learner(tmp_path / "part.db", parts)
    asked = _asked(part, range(stop))
    part.store.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the record fits: no warning
        resumed = _learner(tmp_path / "part.db", parts, resume=True)
    assert resumed.iteration == stop
    asked += _asked(resumed, range(stop, n))
    assert sum(map(len, asked_whole[stop:])) >= 2  # the resumed part asks something
    assert asked == asked_whole
    # the resumed model is re-fitted from the loaded answers at start: equal up to the
    # optimiser's last digits (ratings about -100)
    np.testing.assert_allclose(
        resumed.model.mean(TEST).numpy(), whole.model.mean(TEST).numpy(), rtol=1e-9, atol=0
    )
    for name in ("outputscale", "noise"):
        assert math.isclose(getattr(resumed.model, name), getattr(whole.model, name), rel_tol=1e-9)
    whole.store.close()
    resumed.store.close()
    return whole, resumed


def test_hedge_and_a_noisy_oracle_go_on_as_without_a_stop(tmp_path: Path) -> None:
    def parts() -> dict[str, Any]:
        return {
            "oracle": arl.NoisyOracle(_truth, 5.0, seed=7),
            "acquisition": Hedge(threshold=None, seed=3),
        }

    whole, resumed = _stopped_and_resumed(tmp_path, parts)
    np.testing.assert_allclose(resumed.acquisition.gains, whole.acquisition.gains, rtol=1e-9)
    assert np.any(resumed.acquisition.gains != 0.0)
    assert resumed.oracle.rng.random() == whole.oracle.rng.random()


def test_random_acquisition_goes_on_as_without_a_stop(tmp_path: Path) -> None:
    def parts() -> dict[str, Any]:
        return {
            "oracle": arl.NoisyOracle(_truth, 0.0, seed=0),  # no random state of its own use
            "acquisition": Random(threshold=None, seed=4),
        }

    _stopped_and_resumed(tmp_path, parts)


def test_random_pairs_go_on_as_without_a_stop(tmp_path: Path) -> None:
    def parts() -> dict[str, Any]:
        return {
            "oracle": arl.NoisyOracle(_truth, 0.0, seed=0),
            "query": "comparison",
            "pair_acquisition": RandomPairs(threshold=None, seed=6),
        }

    _stopped_and_resumed(tmp_path, parts)


@pytest.mark.parametrize("order", ["round", "random"])
def test_a_panel_of_noisy_raters_goes_on_as_without_a_stop(tmp_path: Path, order: str) -> None:
    def parts() -> dict[str, Any]:
        raters = [
            arl.NoisyOracle(_truth, 2.0, seed=1, name="a"),
            arl.NoisyOracle(_truth, 8.0, seed=2, name="b"),
            arl.NoisyOracle(_truth, 4.0, seed=3, name="c"),
        ]
        # PI is deterministic: only the panel's and its raters' state can differ
        return {
            "oracle": RaterPanel(raters, order=order, seed=9),
            "acquisition": PI(threshold=None),
        }

    whole, resumed = _stopped_and_resumed(tmp_path, parts, n=5, stop=2)
    assert resumed.oracle._turn == whole.oracle._turn
    names = {q.rater for log in whole.logs for q in log.queries}
    assert len(names) >= 2


def _strip_query_state(path: Path) -> None:
    """Rewrite the run's progress record as an older version wrote it (no query state)."""
    with RatingStore(path) as store:
        iterations, state = store.progress()
        assert any("/" in key for key in state)
        store.save_progress(iterations, {k: v for k, v in state.items() if "/" not in k})


def _hedge_parts() -> dict[str, Any]:
    return {"oracle": arl.NoisyOracle(_truth, 5.0, seed=7), "acquisition": Hedge(threshold=None)}


def test_an_old_progress_record_resumes_with_fresh_query_state(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    learner = _learner(path, _hedge_parts)
    _asked(learner, range(3))
    observed = learner.model.observation_state()
    learner.store.close()
    _strip_query_state(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resumed = _learner(path, _hedge_parts, resume=True)
    assert resumed.iteration == 3 and resumed.total_queries == learner.total_queries
    for key, value in observed.items():  # the model's part is restored as before
        np.testing.assert_array_equal(resumed.model.observation_state()[key], value)
    fresh = _hedge_parts()
    np.testing.assert_array_equal(resumed.acquisition.gains, np.zeros(3))
    assert resumed.oracle.rng.random() == fresh["oracle"].rng.random()
    _asked(resumed, range(3, 4))  # and it goes on, writing a record with query state
    with RatingStore(path) as store:
        assert "acquisition/gains" in store.progress()[1]
    resumed.store.close()


def test_a_record_that_does_not_fit_warns_and_keeps_the_fresh_state(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    learner = _learner(path, _hedge_parts)
    _asked(learner, range(3))
    learner.store.close()
    recorded_rng = learner.oracle.rng.bit_generator.state

    def other_acquisition() -> dict[str, Any]:
        return {"oracle": arl.NoisyOracle(_truth, 5.0, seed=7), "acquisition": Random(seed=4)}

    with pytest.warns(
        RuntimeWarning, match=r"^resume: .* run 'default' holds the state of a "
    ) as caught:
        resumed = _learner(path, other_acquisition, resume=True)
    assert caught[0].filename == __file__  # it points at the learner's caller
    fresh = other_acquisition()["acquisition"]
    assert resumed.acquisition._gen.get_state().equal(fresh._gen.get_state())
    # the parts the record fits are restored all the same
    assert resumed.oracle.rng.bit_generator.state == recorded_rng
    resumed.store.close()

    def smaller_portfolio() -> dict[str, Any]:
        parts = _hedge_parts()
        parts["acquisition"] = Hedge(portfolio=["pi", "ei"], threshold=None)
        return parts

    with pytest.warns(RuntimeWarning, match=r"state\['gains'\]: expected \(2,\)"):
        resumed = _learner(path, smaller_portfolio, resume=True)
    np.testing.assert_array_equal(resumed.acquisition.gains, np.zeros(2))
    resumed.store.close()

    def another_oracle() -> dict[str, Any]:
        parts = _hedge_parts()
        parts["oracle"] = RaterPanel([arl.NoisyOracle(_truth, 5.0, seed=7, name="a")])
        return parts

    with pytest.warns(
        RuntimeWarning, match=r"holds the state of a arl_wrappers.oracle.NoisyOracle"
    ):
        resumed = _learner(path, another_oracle, resume=True)
    assert resumed.oracle._turn == 0
    resumed.store.close()

    # a corrupt generator state: that part stays fresh, nothing raises
    with RatingStore(path) as store:
        iterations, state = store.progress()
        store.save_progress(iterations, state | {"oracle/rng": np.zeros(4, dtype=np.uint8)})
    with pytest.warns(RuntimeWarning, match=r"state\['rng'\]: not a state of this generator"):
        resumed = _learner(path, _hedge_parts, resume=True)
    assert resumed.oracle.rng.random() == _hedge_parts()["oracle"].rng.random()
    assert np.any(resumed.acquisition.gains != 0.0)  # the acquisition's part is restored
    resumed.store.close()


def test_the_store_keeps_slash_joined_keys_and_refuses_others(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "s.db") as store:
        store.save_progress(1, {"count": 1, "oracle/member0/rng": np.arange(3, dtype=np.uint8)})
        assert store.progress()[1]["oracle/member0/rng"].tolist() == [0, 1, 2]
        for bad in ("oracle/", "/x", "a//b", "a/0"):
            with pytest.raises(ValueRangeError, match="^state: expected identifier keys"):
                store.save_progress(1, {bad: 1})
    conn = sqlite3.connect(tmp_path / "s.db")
    assert conn.execute("SELECT count(*) FROM progress").fetchone() == (1,)
    conn.close()


_EP, _EP2 = (arl.Episode(outcome=[x, 1.0], episode_id=f"e{x}") for x in (0.5, 0.6))


def _rate(oracle: Any) -> Any:
    return oracle.rate(_EP)


def _compare(oracle: Any) -> Any:
    return oracle.compare(_EP, _EP2)


def _fitted() -> arl.GPRewardModel:
    model = arl.GPRewardModel(2, n_restarts=1, max_iter=10)
    model.add(TEST, np.array([_truth(arl.Episode(outcome=t, episode_id="x")) for t in TEST]))
    return model


def _stateful() -> list[tuple[Callable[[], Any], Callable[[Any], Any]]]:
    """(build an object with a state, draw from it) pairs."""
    model = _fitted()
    zeros = np.zeros(3)
    return [
        (
            lambda: Hedge(portfolio=["pi", ("random", {"seed": 2})], seed=1),
            lambda h: h._rng.random(),
        ),
        (lambda: Random(seed=5), lambda r: r.score(model, TEST).tolist()),
        (
            lambda: EPD(strategy="mc", fresh_draws=True, n_samples=3, seed=3),
            lambda e: e._unit_offsets(torch.float64, torch.device("cpu")).tolist(),
        ),
        (lambda: RandomPairs(seed=2), lambda p: p._score(torch.zeros(3), zeros, 1.0).tolist()),
        (lambda: arl.NoisyOracle(_truth, 3.0, seed=4), _rate),
        (lambda: SkippingRater(_truth, -50.0, noise_std=3.0, seed=4), _rate),
        (
            lambda: MistakeRater(
                _truth,
                0.3,
                (-500.0, 100.0),
                noise_std=3.0,
                seed=np.random.Generator(np.random.MT19937(8)),
            ),
            _rate,
        ),
        (lambda: PreferenceTeacher(_truth, beta=0.1, eps_mistake=0.2, seed=5), _compare),
        (lambda: BoltzmannOracle(_truth, temperature=5.0, seed=6), _compare),
        (
            lambda: RaterPanel(
                [
                    arl.NoisyOracle(_truth, 3.0, seed=1, name="a"),
                    arl.NoisyOracle(_truth, 9.0, seed=3, name="b"),
                ],
                "random",
                seed=2,
            ),
            _rate,
        ),
    ]


@pytest.mark.parametrize("index", range(10))
def test_state_reads_without_drawing_and_load_state_rewinds(index: int) -> None:
    build, draw = _stateful()[index]
    obj, twin = build(), build()
    draw(obj)
    draw(twin)
    state = obj.resume_state()
    assert state and all(isinstance(v, np.ndarray) for v in state.values())
    first = [draw(obj) for _ in range(4)]
    assert [draw(twin) for _ in range(4)] == first  # resume_state() drew nothing
    obj.load_resume_state(state)
    assert [draw(obj) for _ in range(4)] == first
    fresh = build()
    fresh.load_resume_state(state)  # into a fresh object, as on resume
    assert [draw(fresh) for _ in range(4)] == first


def test_only_running_state_is_kept() -> None:
    # EPD (mc too) re-seeds on every call
    assert EPD().resume_state() == {} and EPD(strategy="mc").resume_state() == {}
    assert PI().resume_state() == {} and arl.acquisition.UCB().resume_state() == {}
    assert set(Hedge().resume_state()) == {"gains", "rng"}
    assert set(Hedge(portfolio=["pi", "random"]).resume_state()) == {"gains", "rng", "member1/gen"}
    assert arl.ConsoleOracle().resume_state() == {}


def test_a_refused_state_changes_nothing() -> None:
    panel = RaterPanel(
        [
            arl.NoisyOracle(_truth, 3.0, seed=1, name="a"),
            arl.NoisyOracle(_truth, 3.0, seed=2, name="b"),
        ]
    )
    ep = arl.Episode(outcome=[0.5, 1.0], episode_id="e")
    panel.rate(ep)
    before = panel.resume_state()
    bad = dict(before) | {"turn": np.asarray(7), "member1/rng": np.zeros(3, dtype=np.uint8)}
    with pytest.raises(ValueRangeError, match=r"^state\['rng'\]: not a state"):
        panel.load_resume_state(bad)
    for key, value in panel.resume_state().items():
        np.testing.assert_array_equal(value, before[key])
    with pytest.raises(ValueRangeError, match=r"^state: expected the keys"):
        panel.load_resume_state({"turn": np.asarray(1)})
    hedge = Hedge()
    with pytest.raises(ValueRangeError, match=r"^state\['gains'\]"):
        hedge.load_resume_state(hedge.resume_state() | {"gains": np.array([1.0, np.nan, 0.0])})
    other = np.random.Generator(np.random.MT19937(0))
    with pytest.raises(ValueRangeError, match="not of 'PCG64'"):
        arl.NoisyOracle(_truth, seed=0).load_resume_state(
            {"rng": arl.NoisyOracle(_truth, seed=other).resume_state()["rng"]}
        )


def test_an_oracle_state_the_store_cannot_keep_warns_and_the_iteration_completes(
    tmp_path: Path,
) -> None:
    class Texty(arl.NoisyOracle):
        def resume_state(self):  # a user's own hook returning text
            return {"status": np.asarray("waiting")}

    store = RatingStore(tmp_path / "r.db", run_id="run", outcome_dim=2)
    oracle = Texty(lambda ep: float(-np.sum(ep.outcome**2)), noise_std=1.0, seed=0)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2, seed=0), oracle, store=store, max_queries_per_iteration=2
    )
    rng = np.random.default_rng(0)
    episodes = [arl.Episode(outcome=rng.normal(size=2), episode_id=f"e{k}") for k in range(6)]
    with pytest.warns(RuntimeWarning, match="resume_state: the oracle"):
        queries = learner.update(episodes)
    assert queries and store.n_ratings() == len(queries)
    iterations, state = store.progress()
    assert iterations == 1 and not any(key.startswith("oracle/") for key in state)
