"""TorchRL ``relabel`` interrupted inside ``learner.update`` (Ctrl-C or an oracle's error
at its k-th question) and run again on the same batch: the retry hands the learner the
same episodes under the same ids (so it continues its iteration and asks nobody twice),
``carry`` is as before the failed call, and uninterrupted runs are unchanged."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from _learners import SpyLearner  # noqa: E402
from tensordict import TensorDict  # noqa: E402

import arl_wrappers as arl  # noqa: E402
from arl_wrappers.acquisition import Random  # noqa: E402
from arl_wrappers.step_model import StepRewardModel  # noqa: E402
from arl_wrappers.store import RatingStore  # noqa: E402
from arl_wrappers.torchrl import (  # noqa: E402
    END_KEY,
    OUTCOME_KEY,
    RETURN_KEY,
    STEP_COUNT_KEY,
    STEP_KEY,
    relabel,
)

D = 2  # outcome length (outcome model)
P = 3  # step-feature length (step model)


class Interrupting:
    """An oracle that raises ``error`` at its k-th question (k None: never); it keeps
    the episodes it answered (id and a digest of the content)."""

    def __init__(self, inner: Any, k: int | None, error: type[BaseException]) -> None:
        self.inner, self.k, self.error = inner, k, error
        self.name = inner.name
        self.calls = 0
        self.asked: list[tuple[str, bytes]] = []

    def rate(self, ep: arl.Episode) -> float:
        self.calls += 1
        if self.calls == self.k:
            raise self.error("interrupted at the k-th question")
        content = np.asarray(ep.outcome if ep.steps is None else ep.steps).tobytes()
        self.asked.append((str(ep.episode_id), content))
        return self.inner.rate(ep)

    def resume_state(self) -> dict[str, np.ndarray]:
        return self.inner.resume_state()

    def load_resume_state(self, state: Any) -> None:
        self.inner.load_resume_state(state)


def _batch(outcomes: np.ndarray, done: np.ndarray, steps: np.ndarray | None = None) -> TensorDict:
    """A ``(T,)`` collector-like batch with what an ActiveRewardTransform writes."""
    t = len(done)
    done_t = torch.as_tensor(done, dtype=torch.bool).reshape(t, 1)
    nxt: dict[str, torch.Tensor] = {
        "done": done_t.clone(),
        "reward": torch.zeros(t, 1),
        OUTCOME_KEY: torch.as_tensor(outcomes, dtype=torch.float64),
        RETURN_KEY: torch.zeros(t, 1, dtype=torch.float64),
        END_KEY: done_t.clone(),
    }
    if steps is not None:
        nxt[STEP_KEY] = torch.as_tensor(steps, dtype=torch.float64)
    return TensorDict({"next": TensorDict(nxt, batch_size=[t])}, batch_size=[t])


def outcome_batches() -> list[TensorDict]:
    """Two batches of 4 episodes of 3 steps (outcomes only at the done steps)."""
    rng = np.random.default_rng(3)
    out = []
    for _ in range(2):
        done = np.tile([False, False, True], 4)
        outcomes = np.zeros((12, D))
        outcomes[done] = rng.normal(size=(4, D))
        out.append(_batch(outcomes, done))
    return out


def step_batches(n_steps: int = 45, size: int = 15) -> list[TensorDict]:
    """Batches of ``size`` steps of episodes of 10 steps (by default three batches of 15:
    one episode runs from each batch into the next, handed whole only with ``carry``)."""
    rng = np.random.default_rng(4)
    counts = np.tile(np.arange(1, 11), n_steps // 10 + 1)[:n_steps]
    feats = rng.normal(size=(n_steps, P))
    done = counts == 10
    outcomes = np.zeros((n_steps, P))
    for end in np.flatnonzero(done):
        outcomes[end] = feats[end - 9 : end + 1].mean(axis=0)
    out = []
    for start in range(0, n_steps, size):
        sl = slice(start, start + size)
        td = _batch(outcomes[sl], done[sl], feats[sl])
        td["next", STEP_COUNT_KEY] = torch.as_tensor(counts[sl], dtype=torch.int64).reshape(-1, 1)
        out.append(td)
    return out


def outcome_learner(oracle: Interrupting) -> SpyLearner:
    return SpyLearner(
        arl.ActiveRewardLearner(
            arl.GPRewardModel(D, n_restarts=1, max_iter=30, seed=0),
            oracle,
            acquisition=Random(threshold=None, seed=0),
            store=RatingStore(":memory:"),
            max_queries_per_iteration=3,
        )
    )


def step_learner(oracle: Interrupting) -> SpyLearner:
    return SpyLearner(
        arl.ActiveRewardLearner(
            StepRewardModel(n_restarts=1, max_iter=30, seed=0),
            oracle,
            acquisition=Random(threshold=None, seed=0),
            store=RatingStore(":memory:"),
            max_queries_per_iteration=2,
            sparse=False,
        )
    )


def _oracle(k: int | None, error: type[BaseException], steps: bool) -> Interrupting:
    def truth(ep: arl.Episode) -> float:
        return float(-np.sum(np.asarray(ep.steps if steps else ep.outcome) ** 2))

    return Interrupting(arl.NoisyOracle(truth, 0.1, seed=1, name="alice"), k, error)


def _run(
    k: int | None,
    error: type[BaseException],
    *,
    steps: bool,
    batches: list[TensorDict] | None = None,
) -> tuple[SpyLearner, Interrupting, list[Any], int, dict[Any, np.ndarray]]:
    """Relabel every batch once (with ``carry`` for the step model); a call that raises
    is run again on a copy of the same batch. Returns the learner, the oracle, each
    batch's last RelabelResult, the number of failed calls and the final carry."""
    oracle = _oracle(k, error, steps)
    learner = step_learner(oracle) if steps else outcome_learner(oracle)
    carry: dict[Any, np.ndarray] = {}
    results, failed = [], 0
    if batches is None:
        batches = step_batches() if steps else outcome_batches()
    for batch in batches:
        kw: dict[str, Any] = {"carry": carry} if steps else {}
        try:
            res = relabel(batch.clone(), learner, **kw)  # type: ignore[arg-type]
        except error:
            failed += 1
            res = relabel(batch.clone(), learner, **kw)  # type: ignore[arg-type]
        results.append(res)
    return learner, oracle, results, failed, carry


def _contents(oracle: Interrupting) -> list[bytes]:
    return [content for _, content in oracle.asked]


@pytest.mark.parametrize("steps", [False, True], ids=["outcome", "step"])
@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_a_retried_batch_keeps_its_ids_and_asks_nobody_twice(
    steps: bool, error: type[BaseException]
) -> None:
    # the 2nd question of the outcome run's batch 0 and of the step run's batch 1 (its
    # batch 0 asks 1): one answer of the interrupted iteration is stored
    k = 3 if steps else 2
    ref_learner, ref_oracle, ref_results, ref_failed, ref_carry = _run(None, error, steps=steps)
    learner, oracle, results, failed, carry = _run(k, error, steps=steps)
    assert len(ref_learner.inner.logs[0 if not steps else 1].queries) >= 2
    assert ref_failed == 0 and failed == 1
    # the failed call and its retry handed the learner the same episodes, same ids
    calls = learner.calls
    assert len(calls) == len(ref_learner.calls) + 1
    retried = [i for i in range(len(calls) - 1) if calls[i] and calls[i] == calls[i + 1]]
    assert len(retried) == 1, "the retry handed the learner other episodes"
    broken = retried[0]
    assert [ep.episode_id for ep in calls[broken]] == [ep.episode_id for ep in calls[broken + 1]]
    # ... and other batches got their own ids
    prefixes = {str(ep.episode_id).rsplit("-", 1)[0] for call in calls for ep in call}
    assert len(prefixes) == len(ref_learner.calls)
    # nobody asked twice, the same questions as the uninterrupted run
    contents = _contents(oracle)
    assert len(contents) == len(set(contents))
    assert len({i for i, _ in oracle.asked}) == len(oracle.asked)
    assert contents == _contents(ref_oracle)
    assert learner.inner.total_queries == ref_learner.inner.total_queries == len(contents)
    assert [lg.stop_reason for lg in learner.inner.logs] == [
        lg.stop_reason for lg in ref_learner.inner.logs
    ]
    # the same episodes handed (step model: the one spanning two batches too)
    for got, ref in zip(results, ref_results, strict=True):
        assert got.episodes == ref.episodes
        assert got.partial == ref.partial == 0
        torch.testing.assert_close(got.rewards, ref.rewards)
    if steps:
        assert [[len(ep.steps) for ep in r.episodes] for r in results] == [[10], [10, 10], [10]]
        assert carry.keys() == ref_carry.keys()
        for slot, value in carry.items():
            np.testing.assert_array_equal(value, ref_carry[slot])


def test_a_retried_step_batch_of_whole_episodes_keeps_its_ids() -> None:
    """The step path's ids alone (no episode spans two batches)."""
    batches = step_batches(30, 30)  # 3 episodes of 10 steps
    _, ref_oracle, ref_results, _, _ = _run(None, KeyboardInterrupt, steps=True, batches=batches)
    learner, oracle, results, failed, _ = _run(2, KeyboardInterrupt, steps=True, batches=batches)
    assert failed == 1 and len(ref_oracle.asked) == 2
    first, retry = learner.calls
    assert [ep.episode_id for ep in first] == [ep.episode_id for ep in retry]
    assert len({i for i, _ in oracle.asked}) == len(oracle.asked)
    assert _contents(oracle) == _contents(ref_oracle)
    assert results[0].episodes == ref_results[0].episodes


def test_a_failed_step_relabel_leaves_carry_as_it_was() -> None:
    batches = step_batches()
    learner = step_learner(_oracle(2, KeyboardInterrupt, steps=True))  # batch 1's 1st
    carry: dict[Any, np.ndarray] = {}
    relabel(batches[0].clone(), learner, carry=carry)  # type: ignore[arg-type]
    assert [(slot, len(v)) for slot, v in carry.items()] == [(("row", 0), 5)]
    before = {slot: v.copy() for slot, v in carry.items()}
    with pytest.raises(KeyboardInterrupt):
        relabel(batches[1].clone(), learner, carry=carry)  # type: ignore[arg-type]
    assert carry.keys() == before.keys()
    for slot, value in carry.items():
        np.testing.assert_array_equal(value, before[slot])
    res = relabel(batches[1].clone(), learner, carry=carry)  # type: ignore[arg-type]
    assert [len(ep.steps) for ep in res.episodes] == [10, 10] and res.partial == 0
    assert carry == {}  # batch 1 ends with an episode's end: nothing runs on


@pytest.mark.parametrize("steps", [False, True], ids=["outcome", "step"])
def test_uninterrupted_calls_get_fresh_ids_and_id_prefix_is_kept(steps: bool) -> None:
    batch = (step_batches() if steps else outcome_batches())[0]
    make = step_learner if steps else outcome_learner
    learner = make(_oracle(None, KeyboardInterrupt, steps=steps))
    learner.inner.max_queries = 0  # no questions: only the naming matters here
    first = relabel(batch.clone(), learner)  # type: ignore[arg-type]
    again = relabel(batch.clone(), learner)  # type: ignore[arg-type]
    a = {str(ep.episode_id).rsplit("-", 1)[0] for ep in first.episodes}
    b = {str(ep.episode_id).rsplit("-", 1)[0] for ep in again.episodes}
    assert len(a) == len(b) == 1 and a != b  # a finished batch relabelled again: new ids
    named = relabel(batch.clone(), learner, id_prefix="b7")  # type: ignore[arg-type]
    assert all(str(ep.episode_id).startswith("b7-") for ep in named.episodes)


def test_after_a_failure_another_batch_gets_fresh_ids() -> None:
    batches = outcome_batches()
    learner = outcome_learner(_oracle(1, KeyboardInterrupt, steps=False))
    with pytest.raises(KeyboardInterrupt):
        relabel(batches[0].clone(), learner)  # type: ignore[arg-type]
    failed_ids = {ep.episode_id for ep in learner.calls[0]}
    res = relabel(batches[1].clone(), learner)  # type: ignore[arg-type]
    assert failed_ids.isdisjoint(ep.episode_id for ep in res.episodes)
    # the failure is forgotten once a call returned: batch 0 again gets fresh ids
    res0 = relabel(batches[0].clone(), learner)  # type: ignore[arg-type]
    assert failed_ids.isdisjoint(ep.episode_id for ep in res0.episodes)
