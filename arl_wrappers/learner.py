"""The per-iteration query loop of active reward learning (paper Table 1, Section 3.1).

Once per policy-learning iteration an integration (the bundled REPS agents, the SB3
callback, the TorchRL hook) hands the iteration's finished episodes to
:meth:`ActiveRewardLearner.update`. The learner

1. feeds their outcomes to the reward model's scaling statistics;
2. scores the candidates — this iteration's episodes, a window of earlier iterations
   (``history``), and the already rated outcomes — with the acquisition function;
3. nominates the argmax; stops if it is already rated (``sparse=True``; otherwise it
   takes the best unrated candidate) or fails the acquisition's query rule, or a
   budget is spent; otherwise asks the oracle, stores the rating (the store commits
   before anything else sees it), adds it to the GP, re-scores, and repeats;
4. re-fits the GP hyper-parameters once after the iteration's queries;

and then :meth:`reward` gives the posterior mean μ(o) the agent trains on.

This loop is written by hand because it is the paper's algorithm: no library runs a
sample-based, sparse, thresholded query loop over a policy learner's own outcomes.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import torch

from arl_wrappers._resume import _query_parts, fit_record, load_runs, query_state
from arl_wrappers._resume import digest as _digest
from arl_wrappers._validation import (
    DEFAULT_MAX_PAIRS,
    as_matrix,
    as_vector,
    check_effort,
    check_finite_scalar,
    check_flag,
    check_int,
    check_labels,
    check_max_abs,
    check_max_pairs,
    refuse_non_real,
)
from arl_wrappers.acquisition import EPD, Acquisition, PolicyUpdate, make_acquisition
from arl_wrappers.episode import Episode, as_steps
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.oracle import (
    RaterPanel,
    as_oracle,
    can_compare,
    can_rate,
    check_answer_range,
    rater_name,
)
from arl_wrappers.pair_acquisition import (
    PairAcquisition,
    PairEPD,
    candidate_pairs,
    make_pair_acquisition,
)
from arl_wrappers.reward_model import MAX_ABS, GPRewardModel
from arl_wrappers.step_model import StepRewardModel
from arl_wrappers.store import RatingRecord, RatingStore
from arl_wrappers.store_records import _check_str, _check_text

__all__ = ["ActiveRewardLearner", "IterationLog", "Query"]

logger = logging.getLogger(__name__)

_QUERIES = ("rating", "comparison", "mixed")
#: the observation snapshot of a step model whose step dimension is not known yet
_UNBUILT = object()


def _check_kind_caps(caps: Any) -> dict[str, int | None] | None:
    """``max_queries_per_iteration`` given per kind: ``{"rating": n, "comparison": m}``
    (a missing kind or None: uncapped); None where it is not a mapping."""
    if not isinstance(caps, Mapping):
        return None
    if not set(caps) <= {"rating", "comparison"}:
        raise ConfigurationError(
            "max_queries_per_iteration: expected an int, None or a mapping with keys "
            f"'rating' and/or 'comparison', got {dict(caps)!r}"
        )
    return {
        key: check_int(value, f"max_queries_per_iteration[{key!r}]", 0, optional=True)
        for key, value in caps.items()
    }


@dataclass(frozen=True)
class Query:
    """One rating the learner asked for and got.

    Attributes:
        episode_id: id of the rated episode.
        outcome: ``(d,)`` its outcome.
        rating: the oracle's rating (rating units).
        score: the acquisition score that nominated it.
        iteration: the learner iteration it was asked in.
        rater: the oracle's name.
    """

    episode_id: str
    outcome: np.ndarray
    rating: float
    score: float
    iteration: int
    rater: str
    #: "rating", or "comparison": then ``episode_b``/``label`` hold the other episode's
    #: id and the answer (1.0: this episode preferred, 0.0: the other, 0.5: equal) and
    #: ``rating`` is NaN
    kind: str = "rating"
    episode_b: str | None = None
    label: float | None = None


@dataclass
class IterationLog:
    """What one :meth:`ActiveRewardLearner.update` did (forwarded to loggers).

    Attributes:
        iteration: index of the update (0-based).
        n_episodes: episodes handed in.
        n_candidates: candidates scored (episodes + history + rated).
        queries: ratings obtained this iteration.
        skipped: episode ids the oracle skipped.
        total_queries: ratings obtained so far (this run, resumed ones included).
        stop_reason: why the loop stopped ("rated", "threshold", "budget", "no candidates";
            "interrupted": an interrupted iteration finished without asking more).
        max_score: the last nominee's score (None if nothing was scored).
        hyperparameters: lengthscale (list), outputscale, noise after the update.
        seconds: wall time of the update.
    """

    iteration: int
    n_episodes: int
    n_candidates: int
    queries: list[Query] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    total_queries: int = 0
    stop_reason: str = ""
    max_score: float | None = None
    #: the last comparison nominee's score (None if no pair was scored)
    pair_score: float | None = None
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """Flat scalars for a logger (``arl/...`` keys are up to the integration)."""
        out: dict[str, Any] = {
            "iteration": self.iteration,
            "queries": len(self.queries),
            "total_queries": self.total_queries,
            "n_candidates": self.n_candidates,
            "skipped": len(self.skipped),
            "stop_reason": self.stop_reason,
            "max_score": self.max_score,
            "seconds": self.seconds,
            "outputscale": self.hyperparameters.get("outputscale"),
            "noise": self.hyperparameters.get("noise"),
        }
        for i, ls in enumerate(self.hyperparameters.get("lengthscale", [])):
            out[f"lengthscale_{i}"] = ls
        return out


class ActiveRewardLearner:
    """Decides which episodes to rate, asks, stores, and serves rewards μ(o).

    Args:
        model: the reward model (its ``outcome_dim`` fixes d).
        oracle: an :class:`~arl_wrappers.oracle.Oracle`, or anything with
            ``rate(episode) -> float | None`` (None = skipped); for comparison
            queries a :class:`~arl_wrappers.oracle.ComparisonOracle` (``compare(
            episode_a, episode_b) -> 1.0 | 0.0 | 0.5 | None``). Its hooks
            (:class:`~arl_wrappers.oracle.OracleHooks`: ``attach``, ``store``,
            ``stores_ratings``, ``stores_comparisons``, ``last_rater``) are read;
            an oracle that lacks one gets the hook's no-op default.
        acquisition: an :class:`~arl_wrappers.acquisition.Acquisition`, or a name
            (``"epd"``, ``"pi"``, ...) built with default parameters; default EPD().
        store: a :class:`RatingStore`, a path to one, or None (ratings kept in memory
            only — not recommended with a human rater). A store opened from a path
            belongs to the learner: :meth:`close` (or ``with learner:``) closes it.
        history: how many *earlier* iterations' episodes stay candidates besides the
            current ones (``None``: all; 0: only the current iteration — the paper's
            "history limited to the last iteration", Section 6.2.2).
        sparse: stop the iteration's queries as soon as the nominee is already rated
            (Section 3.1). False: nominate the best unrated candidate instead.
        max_queries_per_iteration: per-update query budget (None: unlimited), or per
            kind, ``{"rating": n, "comparison": m}`` (a kind left out or None:
            uncapped), e.g. a mix that asks ratings as a rating-only learner does and
            comparisons under the cap a comparison-only learner needs.
        max_queries: total query budget over the run, resumed ratings included.
        refit: re-fit the GP hyper-parameters after an iteration with new ratings.
        run_id: run id in the store; ratings of this run are what ``resume`` reloads.
            None (default): the run of a given :class:`RatingStore` object, else
            ``"default"``. With a store *object* it must equal ``store.run_id`` (a
            store writes to one run, so a different ``run_id`` is refused rather
            than ignored); with a store *path* the store is opened on this run.
        resume: load this run's ratings and comparisons from the store into the
            model at start (an empty or new run loads nothing); ``total_queries`` counts
            them. The run's progress record (``RatingStore.progress``, written at the
            end of each iteration) restores the model's outcome-scaling statistics,
            unrated outcomes included, as they were after the last finished
            iteration; ``iteration`` continues after it, or after the highest stored
            ``metadata["iteration"]`` if answers of a later, interrupted iteration
            were stored. The record also restores the query state of the
            acquisition, pair acquisition and oracle (their ``resume_state()``: random
            generators, Hedge's gains, a panel's turn), so the resumed run asks and
            is answered as the unstopped one; a part it does not fit (another class,
            other keys) keeps its fresh state, with a ``RuntimeWarning``. A run
            stored without a record (an older version) rebuilds the statistics from
            the answers. The history window starts empty: unrated episodes are not
            stored.
        seed_ratings: also load ratings (and comparisons) of these other runs (reward
            transfer); each must be a run present in the store, of the model's
            outcome_dim. They are loaded before this run's answers, as in a fresh run,
            so the reference rater is the same after a resume.
        query: what to ask — ``"rating"`` (default), ``"comparison"`` (two episodes,
            chosen by ``pair_acquisition``) or ``"mixed"``: each time the one whose
            best score per unit of ``effort`` is higher (among those that pass their
            query rule; a kind that fails its rule is nominated again after an answer
            of the other kind, so the iteration stops only when neither passes).
        pair_acquisition: a :class:`~arl_wrappers.pair_acquisition.PairAcquisition`
            or a name (``"epd"``, ``"variance"``, ``"infogain"``, ``"random"``);
            default pair-EPD.
        effort: ``{"rating": 1.0, "comparison": 1.0}``, the cost of one answer of
            each kind (mixed queries divide scores by it; other queries refuse it).
        max_pairs: candidate pairs scored per query (all pairs up to this many, else
            a seeded random sample); ``query="rating"`` refuses another value.

    Raises:
        ConfigurationError: bad or inconsistent arguments, each naming the argument:
            ``run_id`` differing from the store object's run; a ``store`` holding
            outcomes of another length than ``model.outcome_dim``; ``seed_ratings``
            naming runs that are not in the store (the message lists those that
            are); ``resume``/``seed_ratings`` asking to load ratings or comparisons
            that ``model`` already holds — e.g. a second learner resumed on the same
            model — which are refused, not skipped, so no answer is counted twice;
            ``resume``/``seed_ratings`` runs holding answers of another outcome length
            (a step model: without step features or of another step_dim), refused
            before the model changes; ``sparse``,
            ``refit``, ``resume`` not True/False; ``history``,
            ``max_queries_per_iteration``, ``max_queries`` not None or an int >= 0
            (NumPy ints pass, bools do not; ``history`` at most ``sys.maxsize``);
            (naming ``oracle``) an oracle whose declared answer range (a person's
            page or console, a clipped or quantised simulated rater) is not inside a
            store's ``rating_range`` (``check_answer_range``); an unclipped simulated
            rater's ratings are checked one by one, and one outside the range raises
            ``RatingRangeError`` before it is stored.
        ValueRangeError: (naming ``oracle``) the oracle's rater name (a
            :class:`~arl_wrappers.oracle.RaterPanel`'s members' too) is not text a
            store can keep (not valid Unicode, e.g. a lone surrogate).
        StoreError: (naming ``store``) the store is closed or cannot be written
            (read-only file or connection); checked here, before any oracle
            question, so no rating is asked for that could not be stored.
    """

    #: the log of an iteration whose update raised after storing answers (a retry
    #: continues it), or None
    _unfinished: IterationLog | None = None
    #: the episodes that iteration's update was called with
    _unfinished_episodes: list[Episode] = []  # noqa: RUF012 - replaced, never mutated
    #: answers were added since the last fit (a fit that raised is made up)
    _fit_owed: bool = False
    #: an answer whose store write failed: (kind, ((episode id, key), ...), answer)
    _unstored: tuple[str, tuple[tuple[str, Any], ...], float] | None = None
    #: the query state just after the last stored answer (or the update's start)
    _query_mark: list[tuple[Any, dict[str, np.ndarray]]] = []  # noqa: RUF012 - replaced

    def __init__(
        self,
        model: GPRewardModel,
        oracle: Any,
        acquisition: Acquisition | str | None = None,
        store: RatingStore | str | Path | None = None,
        history: int | None = 0,
        sparse: bool = True,
        max_queries_per_iteration: int | Mapping[str, int | None] | None = None,
        max_queries: int | None = None,
        refit: bool = True,
        run_id: str | None = None,
        resume: bool = False,
        seed_ratings: list[str] | None = None,
        query: str = "rating",
        pair_acquisition: PairAcquisition | str | None = None,
        effort: Mapping[str, float] | None = None,
        max_pairs: int = DEFAULT_MAX_PAIRS,
    ) -> None:
        if not isinstance(model, GPRewardModel):
            raise ConfigurationError(f"model: expected a GPRewardModel, got {type(model).__name__}")
        if not isinstance(query, str) or query not in _QUERIES:
            raise ConfigurationError(f"query: expected one of {_QUERIES}, got {query!r}")
        if query != "comparison" and not can_rate(oracle):
            raise ConfigurationError("oracle: expected an object with rate(episode) -> float")
        if query != "rating" and not can_compare(oracle):
            raise ConfigurationError(
                f"oracle: query={query!r} needs an object with compare(episode_a, episode_b) "
                "(a RaterPanel: each of its raters)"
            )
        if query == "rating" and pair_acquisition is not None:
            raise ConfigurationError(
                "pair_acquisition: applies to query='comparison' or 'mixed' only, got "
                "query='rating'"
            )
        self.effort = check_effort(effort, query)
        self.max_pairs = check_max_pairs(max_pairs, query)
        sparse, refit = check_flag(sparse, "sparse"), check_flag(refit, "refit")
        resume = check_flag(resume, "resume")
        kind_caps = _check_kind_caps(max_queries_per_iteration)
        if kind_caps is not None:
            max_queries_per_iteration = None
        # ints (NumPy's too), not bools; a history beyond sys.maxsize is no deque length
        history = check_int(history, "history", 0, sys.maxsize, optional=True)
        max_queries_per_iteration = check_int(
            max_queries_per_iteration, "max_queries_per_iteration", 0, optional=True
        )
        max_queries = check_int(max_queries, "max_queries", 0, optional=True)
        self._check_rater_names(oracle)
        if run_id is not None and (not isinstance(run_id, str) or not run_id or run_id == "all"):
            raise ConfigurationError(
                f"run_id: expected None or a non-empty string other than 'all', got {run_id!r}"
            )
        seed_runs = self._check_seed_ratings(seed_ratings)
        if store is not None and not isinstance(store, RatingStore | str | Path):
            raise ConfigurationError(f"store: expected a RatingStore or a path, got {store!r}")
        if isinstance(store, RatingStore) and run_id is not None and run_id != store.run_id:
            raise ConfigurationError(
                f"run_id: {run_id!r} differs from the run_id {store.run_id!r} of the given "
                "RatingStore; open the store with RatingStore(path, run_id=...) for that "
                "run, or leave run_id out to use the store's run"
            )
        self.model = model
        #: the model is rated on episodes' step features (Episode.steps), not outcomes
        self.per_step = isinstance(model, StepRewardModel)
        self.oracle = oracle
        #: the oracle as seen through the hooks of oracle.OracleHooks (no-op defaults
        #: for a duck-typed oracle that lacks some): all the learner asks it goes here
        self._oracle = as_oracle(oracle)
        self.acquisition = make_acquisition(acquisition if acquisition is not None else EPD())
        self.query = query
        self.pair_acquisition = make_pair_acquisition(
            pair_acquisition if pair_acquisition is not None else PairEPD()
        )
        opened = isinstance(store, str | Path)
        if isinstance(store, str | Path):
            try:
                store = RatingStore(
                    store,
                    run_id=run_id or "default",
                    outcome_dim=None if isinstance(model, StepRewardModel) else model.outcome_dim,
                )
            except ShapeError as exc:  # the run holds outcomes of another d
                raise ConfigurationError(
                    f"store: the stored ratings do not fit the model's outcome_dim "
                    f"{model.outcome_dim}: {exc}"
                ) from exc
        self.store = store
        self.run_id = store.run_id if store is not None else (run_id or "default")
        if store is not None:
            try:
                self._check_store(store, "store")
            except BaseException:
                if opened:
                    store.close()
                raise
        self.history = history
        self.sparse = bool(sparse)
        self.max_queries_per_iteration = max_queries_per_iteration
        #: per-kind caps of one update's answers (``max_queries_per_iteration`` given as
        #: a mapping); None: one cap, ``max_queries_per_iteration``, on all answers
        self.kind_caps = kind_caps
        self.max_queries = max_queries
        self.refit = bool(refit)
        self.iteration = 0
        # the process that built it: a copy unpickled elsewhere (a subprocess vector
        # env's worker) keeps this pid, so the env wrappers can tell a copy (wrappers.py)
        self._pid = os.getpid()
        self.total_queries = 0
        self.logs: list[IterationLog] = []
        # rated episode ids -> the outcomes they were rated with (exact float tuples)
        self._rated_ids: dict[str, set[tuple[float, ...]]] = {}
        # earlier iterations' episodes, newest first; maxlen None keeps all, 0 none
        self._past: deque[list[Episode]] = deque(maxlen=history)
        self._owns_store = opened and store is not None
        try:
            if resume or seed_runs:
                load_runs(self, bool(resume), seed_runs)
            self._oracle.attach(self)  # e.g. WebOracle: share this learner's store and model
            own_store = self._oracle.store
            if (
                (self._oracle.stores_ratings or self._oracle.stores_comparisons)
                and isinstance(own_store, RatingStore)
                and own_store is not store
            ):
                self._check_store(own_store, "oracle")
        except BaseException:  # a refused resume, a RaterPanel refusing a rater that
            self.close()  # stores, the oracle's own store: the store opened here is closed
            raise

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Close the store this learner opened from a path (idempotent).

        A :class:`RatingStore` object passed as ``store`` belongs to the caller and is
        left open. Every answer is committed when it is stored, so closing loses nothing.
        """
        if getattr(self, "_owns_store", False) and self.store is not None:
            self.store.close()

    def __enter__(self) -> ActiveRewardLearner:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------ validation
    @staticmethod
    def _check_seed_ratings(seed_ratings: Any) -> list[str]:
        """``seed_ratings`` as a list of run-id strings (None: empty)."""
        if seed_ratings is None:
            return []
        if not isinstance(seed_ratings, list | tuple):  # ordered: it fixes the load order
            raise ConfigurationError(
                f"seed_ratings: expected a list of run ids, got {seed_ratings!r}"
            )
        runs = list(seed_ratings)
        for run in runs:
            if not isinstance(run, str) or not run:
                raise ConfigurationError(
                    f"seed_ratings: expected non-empty run-id strings, got {run!r}"
                )
        return runs

    @staticmethod
    def _check_rater_names(oracle: Any) -> None:
        """Refuse, naming ``oracle``, a rater name the store could not keep (text that is
        not valid Unicode, e.g. a lone surrogate from ``os.fsdecode``): the answer would
        be asked for, then refused by the store and lost. The oracle's own name, and a
        :class:`~arl_wrappers.oracle.RaterPanel`'s members' names."""
        names = [rater_name(oracle)]
        if isinstance(oracle, RaterPanel):
            names += [rater_name(member) for member in oracle.raters]
        for name in names:
            _check_text(name, "oracle: rater name")

    def _check_store(self, store: RatingStore, name: str) -> None:
        """Refuse a store this learner could not write its ratings to.

        Runs at construction, before any oracle question: a rating asked for and then
        refused by the store would be a person's effort lost.
        """
        if store.closed:
            raise StoreError(f"{name}: the rating store {str(store.path)!r} is closed")
        dim = store.outcome_dim
        step_dim = store.step_dim if self.per_step else None
        if step_dim is not None and self.model.outcome_dim not in (None, step_dim):
            raise ConfigurationError(
                f"{name}: run {store.run_id!r} of the rating store {str(store.path)!r} holds "
                f"step features of {step_dim} entries, but the model's step_dim is "
                f"{self.model.outcome_dim}"
            )
        if dim is not None and not self.per_step and dim != self.model.outcome_dim:
            raise ConfigurationError(
                f"{name}: run {store.run_id!r} of the rating store {str(store.path)!r} holds "
                f"outcomes of {dim} entries, but the model's outcome_dim is "
                f"{self.model.outcome_dim}"
            )
        if self.query != "comparison":  # a rating the store would refuse is asked in vain
            check_answer_range(self.oracle, getattr(store, "rating_range", None))
        try:
            store.check_writable()
        except StoreError as exc:
            raise StoreError(f"{name}: {exc}") from exc

    def _episodes(self, episodes: Any) -> list[Episode]:
        """Validate an update's input: a list of well-formed, non-conflicting Episodes."""
        if isinstance(episodes, Episode):
            episodes = [episodes]
        if isinstance(episodes, str | bytes | Mapping) or not isinstance(episodes, Iterable):
            raise ConfigurationError(
                f"episodes: expected an Episode or a list of Episodes, got "
                f"{type(episodes).__name__}"
            )
        episodes = list(episodes)
        d = None if self.per_step else self.model.outcome_dim
        for i, ep in enumerate(episodes):
            if not isinstance(ep, Episode):
                raise ConfigurationError(
                    f"episodes: item {i} is a {type(ep).__name__}, expected an Episode"
                )
            if not isinstance(ep.episode_id, str) or not ep.episode_id:
                raise ValueRangeError(
                    f"episodes: item {i} has episode_id {ep.episode_id!r}, expected a "
                    "non-empty string"
                )
            # the store's check: text it can keep (not a lone surrogate), checked here
            # before the oracle is asked about an answer the store would refuse
            _check_str(ep.episode_id, f"episodes: item {i} episode_id")
            if self.per_step:
                self._check_steps(ep, i)
            try:
                # |values| <= MAX_ABS: what the model (and the store) take
                vec = as_vector(ep.outcome, f"episodes: item {i} outcome", max_abs=MAX_ABS)
            except ShapeError as exc:
                raise ShapeError(f"{exc} (expected {d} entries)") from exc
            ep.outcome = vec  # as Episode() stores it, also if it was changed since
            if self.per_step:  # the summary outcome goes to the store: one length per run
                d = self._summary_dim(vec.shape[0]) if d is None else d
            if vec.shape[0] != d:
                raise ShapeError(
                    f"episodes: item {i} has outcome of length {vec.shape[0]}, expected {d}"
                )
            if ep.true_return is not None:
                check_finite_scalar(ep.true_return, f"episodes: item {i} true_return")
            known = self._rated_ids.get(ep.episode_id)
            if known is not None and self._key(ep) not in known:
                what = "step features" if self.per_step else "outcome"
                raise ValueRangeError(
                    f"episodes: item {i} has episode_id {ep.episode_id!r}, already rated "
                    f"with another {what}; give new episodes new ids"
                )
        ids = [ep.episode_id for ep in episodes]
        if len(set(ids)) != len(ids):
            raise ValueRangeError("episodes: episode_id values must be unique within an update")
        return episodes

    def _check_steps(self, ep: Episode, i: int) -> None:
        """A step model's episode must carry ``(T, p)`` step features."""
        if ep.steps is None:
            raise ConfigurationError(
                f"episodes: item {i} has no step features (Episode.steps is None); the "
                "StepRewardModel is rated on them: record episodes with "
                "ActiveRewardWrapper/OutcomeWrapper(step_features=...) or set Episode.steps"
            )
        ep.steps = as_steps(ep.steps, f"episodes: item {i} steps")
        check_max_abs(ep.steps, f"episodes: item {i} steps", MAX_ABS)
        p = self.model.outcome_dim
        if p is None and self.store is not None:
            p = self.store.step_dim
        if p is not None and ep.steps.shape[1] != p:
            raise ShapeError(
                f"episodes: item {i} has step features of {ep.steps.shape[1]} entries, expected {p}"
            )

    def _summary_dim(self, first: int) -> int:
        """The outcome length a step model's episodes must have (the store's, if any)."""
        if self.store is not None and self.store.outcome_dim is not None:
            return int(self.store.outcome_dim)
        return first

    def _key(self, ep: Episode | RatingRecord) -> tuple[float, ...] | str:
        """What identifies a rated episode's model input: its outcome, or a step digest."""
        if self.per_step:
            return _digest(ep.steps)
        return tuple(np.asarray(ep.outcome, dtype=np.float64).tolist())

    def _inputs(self, episodes: list[Episode]) -> Any:
        """The model's inputs for ``episodes``: stacked outcomes, or their steps."""
        if self.per_step:
            return self.model.as_outcomes([ep.steps for ep in episodes], "episodes")
        return np.stack([ep.outcome for ep in episodes])

    # ------------------------------------------------------------- the loop
    def _kind_spent(self, kind: str, made: dict[str, int]) -> bool:
        cap = None if self.kind_caps is None else self.kind_caps.get(kind)
        return cap is not None and made[kind] >= cap

    def _budget_left(self, made: int) -> bool:
        if self.max_queries_per_iteration is not None and made >= self.max_queries_per_iteration:
            return False
        return self.max_queries is None or self.total_queries < self.max_queries

    def update(self, episodes: Any, policy_update: PolicyUpdate | None = None) -> list[Query]:
        """Run one iteration's query loop over ``episodes``.

        Args:
            episodes: the iteration's finished :class:`Episode` records (the policy
                samples whose rewards the agent will use).
            policy_update: rewards ``(B, N)`` → sample weights ``(B, N)`` over these
                episodes, for EPD (default: episodic REPS with EPD's ε).

        Returns:
            The queries made (also in ``self.logs[-1]``).

        Raises:
            ConfigurationError, ShapeError, ValueRangeError: (naming ``episodes``,
                before the model or the oracle sees anything) ``episodes`` is not an
                Episode or an iterable of Episodes; an item's outcome is not a finite
                ``(d,)`` vector with ``|values| <= MAX_ABS``, its ``episode_id`` is not
                a non-empty string of valid Unicode text (what the store keeps), or
                its ``true_return`` is not None/finite; ids repeat within the update;
                or an ``episode_id`` already rated (this run, resumed ratings
                included) comes back with another outcome.
            ConfigurationError: (naming ``policy_update``, before the model or the
                oracle sees anything) ``policy_update`` is not None, a
                :class:`PolicyUpdate` or a callable, or (when an acquisition in use
                scores through it) its ``n_samples`` is not the number of episodes.
            ValueRangeError: (naming ``rating``) the oracle's answer is not a finite
                real number (text, bools and complex numbers are refused) or None, or
                ``|rating| > MAX_ABS``; (naming ``oracle``) its ``last_rater`` is not
                valid Unicode text; nothing is stored or added to the model for it.

        A call that raises (an oracle's error, Ctrl-C, a failed fit or progress record)
        leaves the iteration unfinished: the answers stored so far stay stored and in
        the model; the model's outcome-scaling statistics (``observation_state``) are
        as at the start of the call; the query state (``resume_state()`` of the
        acquisition, pair acquisition and oracle) is as just after the last stored
        answer, unless the asking had finished. A retry with the same episodes then
        observes them once and asks what the failed call would have asked from its
        failed question on. A retry of an iteration that had stored answers (a call
        with at least one of its episodes) continues it: its answers, skipped questions
        and per-iteration caps carry over (no pair is asked twice, the caps hold for
        the iteration), a finished asking is not redone, and the re-fit its answers are
        owed is made even if it asks nothing more. A call with none of its episodes (a
        loop that went on with new ones) first finishes that iteration without asking
        more (its log's ``stop_reason`` "interrupted"), then runs its own.
        """
        t0 = time.perf_counter()
        current = self._episodes(episodes)
        uses_update = self._uses_policy_update()
        self._check_policy_update(policy_update, len(current), uses_update)
        carried = self._unfinished
        if carried is not None and carried.iteration != self.iteration:
            carried = None
        if carried is not None and {ep.episode_id for ep in self._unfinished_episodes}.isdisjoint(
            ep.episode_id for ep in current
        ):
            # other episodes than the interrupted iteration's (a loop that went on):
            # that iteration is finished first, its answers kept, nothing more asked
            carried.stop_reason = carried.stop_reason or "interrupted"
            self.update(self._unfinished_episodes)
            carried = None
        log = carried if carried is not None else IterationLog(self.iteration, len(current), 0)
        log.n_episodes = len(current)
        pool: list[Episode] = list(current)
        seen = {ep.episode_id for ep in pool}
        for past in self._past:  # newest first: an episode handed in twice enters once
            for ep in past:
                if ep.episode_id not in seen:
                    seen.add(ep.episode_id)
                    pool.append(ep)
        snapshot = self._observation_snapshot() if current else None
        self._query_mark = self._query_snapshot()  # (renewed after each answer)
        answered = self.total_queries
        try:
            if carried is not None and carried.stop_reason:
                # the interrupted call had finished asking (its fit or its progress
                # record failed): observe again (undone below) and finish the iteration
                if current:
                    self.model.observe(self._inputs(current))
            else:
                log.stop_reason = self._ask(current, pool, policy_update, uses_update, log)
            if self.refit and self._fit_owed:
                self.model.fit()  # (a fit that raises leaves the model as it was)
                self._fit_owed = False
            log.total_queries = self.total_queries
            log.hyperparameters = {
                "lengthscale": self.model.lengthscale.tolist(),
                "outputscale": self.model.outputscale,
                "noise": self.model.noise,
            }
            self._save_progress()
        except BaseException:
            # the statistics of the call's start (a retry observes the episodes once)
            # and, unless the asking had finished, the query state just after the last
            # answer stored (a retry asks what the failed question would have been
            # followed by); the answers stay stored and in the model
            if snapshot is not None:
                self._restore_observation(snapshot)
            if not log.stop_reason:
                self._restore_query_state(self._query_mark)
            if self.total_queries != answered or carried is not None:
                self._unfinished = log  # a retry of this iteration continues it
                self._unfinished_episodes = current
            raise
        self._unfinished = None
        self._past.appendleft(current)
        log.seconds += time.perf_counter() - t0
        self.logs.append(log)
        self.iteration += 1
        return log.queries

    def _query_snapshot(self) -> list[tuple[Any, dict[str, np.ndarray]]]:
        """Each query part's ``resume_state()`` (copies), for :meth:`_restore_query_state`."""
        out = []
        for _, part, _ in _query_parts(self):
            state = self._query_snapshot_of(part)
            if state:
                out.append((part, state))
        return out

    @staticmethod
    def _query_snapshot_of(part: Any) -> dict[str, np.ndarray]:
        """``part.resume_state()`` copied ({} without one)."""
        get = getattr(part, "resume_state", None)
        state = dict(get()) if callable(get) else {}
        return {k: np.array(v, copy=True) for k, v in state.items()}

    def _restore_query_state(self, saved: list[tuple[Any, dict[str, np.ndarray]]]) -> None:
        """Put back a :meth:`_query_snapshot` after a failed update (a part that
        refuses its own state keeps what it has, with a log line)."""
        for part, state in saved:
            try:
                part.load_resume_state(state)
            except (ARLError, ValueError, TypeError, KeyError):  # pragma: no cover
                logger.warning("update: could not restore the query state", exc_info=True)

    def _ask(
        self,
        current: list[Episode],
        pool: list[Episode],
        policy_update: PolicyUpdate | None,
        uses_update: bool,
        log: IterationLog,
    ) -> str:
        """Observe ``current``, then nominate, ask, store and add until a stop; the
        stop reason (:meth:`update` step 1 to 3)."""
        n_pool = len(pool)
        if current:
            self.model.observe(self._inputs(current))
        # a retried iteration's candidates are those of its start: its own ratings
        # (the last ones the model got) are in the pool already
        own = sum(q.kind == "rating" for q in log.queries)
        candidates = self._candidates(pool, own)
        rated = torch.zeros(len(candidates), dtype=torch.bool)
        rated[n_pool:] = True
        for i, ep in enumerate(pool):
            rated[i] = ep.episode_id in self._rated_ids
        excluded = torch.zeros_like(rated)  # skipped by the oracle this iteration
        skipped = set(log.skipped)  # (a retried iteration's earlier skips too)
        for i, ep in enumerate(pool):
            excluded[i] = str(ep.episode_id) in skipped
        # the policy samples the update weighs: this iteration's episodes (for the
        # rating and/or the pair acquisition, whichever scores through the update)
        samples = candidates[: len(current)] if uses_update and current else None
        log.n_candidates = len(candidates)
        stop = "no candidates"
        want_rating = self.query != "comparison"
        want_pairs = self.query != "rating"
        n_pairs = n_pool if want_pairs else 0
        pairs = candidate_pairs(n_pairs, self.max_pairs, seed=self.iteration)
        asked = torch.zeros(len(pairs), dtype=torch.bool)  # pairs answered/skipped now
        done_pairs = skipped | {
            f"{q.episode_id}|{q.episode_b}" for q in log.queries if q.kind == "comparison"
        }
        if done_pairs:
            for j, (a, b) in enumerate(pairs.tolist()):
                asked[j] = f"{pool[a].episode_id}|{pool[b].episode_id}" in done_pairs
        reasons: dict[str, str] = {}
        made = {"rating": 0, "comparison": 0}
        for q in log.queries:  # a retried iteration's answers count toward its caps
            made[q.kind] += 1
        # mixed: a kind stopped by its rule is nominated again after the other kind's
        # answer changed the posterior (the mix stops only when neither passes)
        recheck = self.query == "mixed"
        while True:
            no_ratings = len(candidates) == 0 or not bool((~excluded).any())
            if no_ratings and not want_pairs:
                reasons.setdefault("rating", "no candidates")
                break
            if not self._budget_left(len(log.queries)):
                reasons = {"rating": "budget"}
                break
            # (kind, index, score, score per unit of effort)
            pick: tuple[str, int, float, float] | None = None
            if want_rating and self._kind_spent("rating", made):
                reasons["rating"], want_rating = "budget", False
            if want_pairs and self._kind_spent("comparison", made):
                reasons["comparison"], want_pairs = "budget", False
            if want_rating:
                got = self._nominate(
                    candidates,
                    rated,
                    excluded,
                    policy_update,
                    samples if self.acquisition.uses_policy_update else None,
                    log,
                )
                if isinstance(got, str):
                    reasons["rating"], want_rating = got, False
                else:
                    self._check_mixed_score(got[1], self.acquisition, "acquisition")
                    pick = ("rating", got[0], got[1], got[1] / self.effort["rating"])
            if want_pairs:
                got = self._nominate_pair(candidates, pairs, asked, policy_update, samples, log)
                if isinstance(got, str):
                    reasons["comparison"], want_pairs = got, False
                else:
                    self._check_mixed_score(got[1], self.pair_acquisition, "pair_acquisition")
                    per_effort = got[1] / self.effort["comparison"]
                    if pick is None or per_effort > pick[3]:
                        pick = ("comparison", got[0], got[1], per_effort)
            if pick is None:
                break
            kind, j, score, _ = pick
            if kind == "rating":
                episode = pool[j]
                kept = self._take_unstored("rating", (episode,))
                if kept is not None:  # answered, but the store could not keep it
                    rating = kept
                elif self._oracle_stores():
                    rating = self._oracle.rate(
                        episode, metadata={"iteration": self.iteration, "score": score}
                    )
                else:
                    rating = self._oracle.rate(episode)
                if rating is None:
                    log.skipped.append(str(episode.episode_id))
                    excluded[j] = True
                    continue
                query = self._record(episode, self._rating(rating), score)
                log.queries.append(query)
                made["rating"] += 1
                rated[j] = True
                self.acquisition.after_query(self.model)
                self._query_mark = self._query_snapshot()
                if recheck and reasons.get("comparison") == "threshold":
                    del reasons["comparison"]
                    want_pairs = True
                continue
            asked[j] = True
            ep_a, ep_b = pool[int(pairs[j, 0])], pool[int(pairs[j, 1])]
            kept = self._take_unstored("comparison", (ep_a, ep_b))
            label = kept if kept is not None else self._compare(ep_a, ep_b, score)
            if label is None:
                log.skipped.append(f"{ep_a.episode_id}|{ep_b.episode_id}")
                continue
            log.queries.append(self._record_comparison(ep_a, ep_b, label, score))
            made["comparison"] += 1
            self.pair_acquisition.after_query(self.model)
            self._query_mark = self._query_snapshot()
            if recheck and reasons.get("rating") in ("threshold", "rated"):
                del reasons["rating"]
                want_rating = True
        stop = reasons.get("rating", reasons.get("comparison", stop))
        return stop

    def _observation_snapshot(self) -> Any:
        """The model's observation statistics before :meth:`update` observes: its
        ``observation_state()`` (None: a model without ``observation_state`` /
        ``load_observation_state``, nothing to restore; :data:`_UNBUILT`: a step model
        whose step dimension the first episodes are about to fix)."""
        state = getattr(self.model, "observation_state", None)
        if state is None or getattr(self.model, "load_observation_state", None) is None:
            return None
        if getattr(self.model, "outcome_dim", 0) is None:
            return _UNBUILT
        try:
            return state()
        except ARLError:  # a model that cannot tell: its statistics stay as observe leaves them
            return None

    def _restore_observation(self, snapshot: Any) -> None:
        """Put back the statistics of :meth:`_observation_snapshot` after a refused
        update (the transforms follow the statistics only at an add or fit, so they
        are as before too)."""
        model = self.model
        if snapshot is _UNBUILT:
            if getattr(model, "outcome_dim", None) is None:
                return  # nothing was observed
            # the episodes fixed the step dimension: the statistics of none observed
            snapshot = {
                key: np.zeros_like(value) if value.ndim < 2 else value[:0]
                for key, value in model.observation_state().items()
            }
        try:
            model.load_observation_state(snapshot)
        except ARLError:  # pragma: no cover - a state the model itself gave
            logger.warning("update: could not restore the observation statistics", exc_info=True)

    def _save_progress(self) -> None:
        """Record in the store that this iteration is done, with the model's
        observation statistics and the query state of its acquisition, pair
        acquisition and oracle (``resume_state()``, :func:`~arl_wrappers._resume.query_state`):
        a resumed run continues from here. (An agent that
        checkpoints after each iteration and replays the interrupted one, as the web
        demo does, then observes that iteration's episodes once, as without a stop.)"""
        state = getattr(self.model, "observation_state", None)
        if self.store is None or state is None or not hasattr(self.store, "save_progress"):
            return
        if getattr(self.model, "outcome_dim", 0) is None:  # a step model before any episode
            return
        # the query state (read without drawing) beside it, under '/'-joined keys
        record = {**state(), **query_state(self), **fit_record(self)}
        self.store.save_progress(self.iteration + 1, record)

    def _check_mixed_score(self, score: float, acquisition: Any, name: str) -> None:
        """With ``query="mixed"`` a nominee's score is weighed per unit of effort, a
        value per cost: a negative one (UCB's μ + βσ) would favour the costlier kind.
        Refuse it, before the person is asked."""
        if self.query == "mixed" and score < 0.0:
            raise ValueRangeError(
                f"{name}: query='mixed' weighs each kind's best score per unit of effort, "
                f"which needs scores >= 0; {acquisition!r} gave {score:.6g} (use EPD with "
                "pair-EPD, or PI / EI / variance-type scores)"
            )

    def _uses_policy_update(self) -> bool:
        """Whether an acquisition this learner scores with weighs the policy update."""
        rating = self.query != "comparison" and self.acquisition.uses_policy_update
        pairs = self.query != "rating" and self.pair_acquisition.uses_policy_update
        return bool(rating or pairs)

    @staticmethod
    def _check_policy_update(policy_update: Any, n_episodes: int, used: bool) -> None:
        """Refuse a ``policy_update`` that scoring would fail on, before anything changes.

        Args:
            policy_update: :meth:`update`'s argument.
            n_episodes: the iteration's episodes (the samples the update weighs).
            used: whether an acquisition scores through it (only then is its
                ``n_samples`` checked).

        Raises:
            ConfigurationError: (naming ``policy_update``) neither None, a
                :class:`PolicyUpdate` nor a callable; or its ``n_samples`` differs from
                the number of episodes.
        """
        if policy_update is None:
            return
        if not isinstance(policy_update, PolicyUpdate) and not callable(policy_update):
            raise ConfigurationError(
                "policy_update: expected None, a PolicyUpdate or a callable rewards (B, N) "
                f"-> weights (B, N), got {policy_update!r}"
            )
        n = getattr(policy_update, "n_samples", None)
        counted = isinstance(n, int) and not isinstance(n, bool)
        if used and n_episodes and counted and n != n_episodes:
            raise ConfigurationError(
                f"policy_update: weighs n_samples={n} samples, but update() got "
                f"{n_episodes} episodes (the samples it weighs)"
            )

    def _nominate(
        self,
        candidates: Any,
        rated: torch.Tensor,
        excluded: torch.Tensor,
        policy_update: PolicyUpdate | None,
        samples: Any,
        log: IterationLog,
    ) -> tuple[int, float] | str:
        """The rating nominee ``(index, score)``, or why there is none (a stop reason)."""
        if len(candidates) == 0 or not bool((~excluded).any()):
            return "no candidates"
        scores = self.acquisition.score(
            self.model, candidates, policy_update=policy_update, samples=samples
        ).to("cpu")
        _refuse_nan(scores, self.acquisition, "acquisition")
        scores = scores.masked_fill(excluded, -torch.inf)
        if not self.sparse:
            scores = scores.masked_fill(rated, -torch.inf)
        j = int(scores.argmax())
        if not torch.isfinite(scores[j]):
            return "rated"
        log.max_score = float(scores[j])
        if bool(rated[j]):
            return "rated"
        if not self.acquisition.wants_query(log.max_score, self.model, candidates[j]):
            return "threshold"
        return j, log.max_score

    def _nominate_pair(
        self,
        candidates: Any,
        pairs: torch.Tensor,
        asked: torch.Tensor,
        policy_update: PolicyUpdate | None,
        samples: Any,
        log: IterationLog,
    ) -> tuple[int, float] | str:
        """The comparison nominee ``(pair index, score)``, or a stop reason."""
        if len(pairs) == 0 or bool(asked.all()):
            return "no candidates"
        acq = self.pair_acquisition
        kwargs: dict[str, Any] = {}
        if acq.uses_policy_update:
            kwargs = {"policy_update": policy_update, "samples": samples}
        scores = acq.score(self.model, candidates, pairs, **kwargs).to("cpu")
        _refuse_nan(scores, acq, "pair_acquisition")
        scores = scores.masked_fill(asked, -torch.inf)
        j = int(scores.argmax())
        if not torch.isfinite(scores[j]):
            return "no candidates"
        score = float(scores[j])
        log.pair_score = score
        a, b = int(pairs[j, 0]), int(pairs[j, 1])
        if not acq.wants_query(score, self.model, candidates[a : a + 1], candidates[b : b + 1]):
            return "threshold"
        return j, score

    def _take_unstored(self, kind: str, episodes: tuple[Episode, ...]) -> float | None:
        """The answer a failed store write left (:attr:`_unstored`) when this question
        is the same (kind, episode ids and outcomes): a retry stores it instead of
        asking again. Any other question drops it."""
        kept, self._unstored = self._unstored, None
        if kept is None or kept[0] != kind:
            return None
        same = kept[1] == tuple((str(ep.episode_id), self._key(ep)) for ep in episodes)
        return kept[2] if same else None

    def _keep_unstored(self, kind: str, episodes: tuple[Episode, ...], answer: float) -> None:
        """Remember an answer whose store write failed, for :meth:`_take_unstored`."""
        ids = tuple((str(ep.episode_id), self._key(ep)) for ep in episodes)
        self._unstored = (kind, ids, answer)
        # the retry takes this answer instead of asking: the oracle's state stays as
        # after answering it (the acquisitions' go back to before the nomination)
        self._query_mark = [
            (part, self._query_snapshot_of(part) if part is self._oracle else state)
            for part, state in self._query_mark
        ]

    def _compare(self, ep_a: Episode, ep_b: Episode, score: float) -> float | None:
        """The oracle's comparison, checked (a bad answer raises naming ``label``)."""
        if self._oracle_stores("comparisons"):
            label = self._oracle.compare(
                ep_a, ep_b, metadata={"iteration": self.iteration, "score": score}
            )
        else:
            label = self._oracle.compare(ep_a, ep_b)
        if label is None:
            return None
        return float(check_labels([label], "label")[0])

    def _record_comparison(self, ep_a: Episode, ep_b: Episode, label: float, score: float) -> Query:
        """Store first (commit), then add the comparison to the GP."""
        rater = self._rater()
        if self.store is not None and not self._oracle_stores("comparisons"):
            try:
                self.store.add_comparison_episodes(
                    ep_a,
                    ep_b,
                    label,
                    rater=rater,
                    metadata={"iteration": self.iteration, "score": score},
                )
            except StoreError:  # (a locked file): a retry stores it, not asking again
                self._keep_unstored("comparison", (ep_a, ep_b), label)
                raise
        if self.per_step:
            xa: Any = [ep_a.steps]
            xb: Any = [ep_b.steps]
        else:
            xa, xb = ep_a.outcome[None, :], ep_b.outcome[None, :]
        self.model.add_comparisons(xa, xb, [label], raters=rater, observe=False)
        self.total_queries += 1
        self._fit_owed = True
        return Query(
            episode_id=str(ep_a.episode_id),
            outcome=ep_a.outcome.copy(),
            rating=float("nan"),
            score=score,
            iteration=self.iteration,
            rater=rater,
            kind="comparison",
            episode_b=str(ep_b.episode_id),
            label=label,
        )

    def _rater(self) -> str:
        """Who gave the last answer: the oracle's ``last_rater`` (a page with several
        raters) or its name."""
        last = self._oracle.last_rater
        if isinstance(last, str) and last:  # checked before the answer is stored
            return _check_str(last, "oracle: last_rater")
        return rater_name(self.oracle)

    def _candidates(self, pool: list[Episode], leave_out: int = 0) -> Any:
        """The pool's model inputs followed by the rated ones (``(N, d)`` or a StepBatch),
        without the last ``leave_out`` ratings (a retried iteration's own: the
        candidates are those of the iteration's start)."""
        rated_x = self.model.train_outcomes
        n_rated = self.model.n_ratings - leave_out
        if leave_out:
            rated_x = rated_x[:n_rated]
        if self.per_step:
            parts = ([self._inputs(pool)] if pool else []) + ([rated_x] if n_rated else [])
            if not parts:
                return torch.empty(0, 0, dtype=torch.float64)
            return self.model.concat_inputs(*parts)
        pool_x = np.stack([ep.outcome for ep in pool]) if pool else np.empty((0, rated_x.shape[1]))
        return torch.cat([torch.as_tensor(pool_x).to(rated_x), rated_x])

    def _oracle_stores(self, what: str = "ratings") -> bool:
        """Whether the oracle commits each rating (comparison) to this learner's store.

        An oracle with ``stores_ratings = True`` (``stores_comparisons``; e.g. the web
        page's ``WebOracle``) writes the answer to its ``store`` before it returns it;
        when that is this learner's store (or the learner has none) the learner must
        not write it again. Two store objects are the same store when they are one
        object, or when they open the same file (resolved path) on the same run — e.g.
        ``WebOracle("r.db", run_id="r")`` with a learner given ``store="r.db",
        run_id="r"``; an in-memory store only when it is the same object.
        """
        stores = (
            self._oracle.stores_ratings if what == "ratings" else self._oracle.stores_comparisons
        )
        if not stores:
            return False
        return self.store is None or _same_store(self._oracle.store, self.store)

    def _rating(self, rating: Any) -> float:
        """The oracle's answer as a float; a non-number raises naming ``rating``.

        Only real numbers: text (``"5_0"``, ``"1e3"``, ``" 7 "`` would parse), bools
        and complex numbers are refused, as a comparison answer ``True`` is, before
        anything is stored (a person's typed rating is parsed by the page or console,
        which accept plain decimals only).
        """
        try:
            refuse_non_real(rating, "rating")
        except ValueRangeError:
            raise ValueRangeError(
                f"rating: the oracle returned {rating!r} ({type(rating).__name__}), expected "
                "a real number or None"
            ) from None
        try:
            value = float(rating)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueRangeError(
                f"rating: the oracle returned {rating!r}, expected a number or None"
            ) from exc
        if abs(value) > MAX_ABS:  # the model would refuse it after the store kept it
            raise ValueRangeError(
                f"rating: the oracle returned {value:.6g}, expected |rating| <= {MAX_ABS:.3g}"
            )
        return value

    def _record(self, episode: Episode, rating: float, score: float) -> Query:
        """Store first (commit), then add to the GP."""
        rater = self._rater()
        if self.store is not None and not self._oracle_stores():
            try:
                self.store.add_episode(
                    episode,
                    rating,
                    rater=rater,
                    metadata={"iteration": self.iteration, "score": score},
                )
            except StoreError:  # (a locked file): a retry stores it, not asking again
                self._keep_unstored("rating", (episode,), rating)
                raise
        elif not np.isfinite(rating):
            raise ValueRangeError(f"rating: the oracle returned a non-finite rating {rating}")
        x = [episode.steps] if self.per_step else episode.outcome[None, :]
        self.model.add(x, np.array([rating]), observe=False, raters=rater)
        self._rated_ids.setdefault(str(episode.episode_id), set()).add(self._key(episode))
        self.total_queries += 1
        self._fit_owed = True
        return Query(
            episode_id=str(episode.episode_id),
            outcome=episode.outcome.copy(),
            rating=rating,
            score=score,
            iteration=self.iteration,
            rater=rater,
        )

    # --------------------------------------------------------------- rewards
    def reward(self, outcomes: Any) -> torch.Tensor:
        """μ(o), the posterior mean reward, ``(N,)`` rating units, for ``(N, d)`` outcomes.

        With a :class:`~arl_wrappers.StepRewardModel`: the predicted rating of episodes
        (Episodes, or anything its ``as_outcomes`` takes).
        """
        if isinstance(outcomes, list) and outcomes and isinstance(outcomes[0], Episode):
            if self.per_step:
                return self.model.mean(self._inputs(self._episodes_with_steps(outcomes)))
            outcomes = np.stack([ep.outcome for ep in outcomes])
        if self.per_step:
            return self.model.mean(outcomes)
        x = as_matrix(outcomes, "outcomes", dim=self.model.outcome_dim)
        return self.model.mean(x)

    def rewards_for(self, episodes: list[Episode]) -> np.ndarray:
        """μ(o) of each episode (its predicted rating) as a float64 numpy array ``(N,)``."""
        if not episodes:
            return np.empty(0)
        if self.per_step:
            return self.reward(list(episodes)).cpu().numpy()
        return self.reward(np.stack([ep.outcome for ep in episodes])).cpu().numpy()

    def _episodes_with_steps(self, episodes: list[Episode]) -> list[Episode]:
        for i, ep in enumerate(episodes):
            self._check_steps(ep, i)
        return episodes

    def step_reward(self, features: Any) -> np.ndarray:
        """μ_f(ψ) per step, ``(S,)`` float64, for ``(S, p)`` step features (step model).

        The episode's constant :attr:`StepRewardModel.episode_offset` is not included
        (the integrations add it at each episode's last step).
        """
        if not self.per_step:
            raise ConfigurationError(
                "model: step_reward needs a StepRewardModel (a GPRewardModel rewards "
                "whole episodes: use reward(outcomes))"
            )
        return self.model.step_mean(features).cpu().numpy()

    def step_rewards(self, episodes: list[Episode]) -> list[np.ndarray]:
        """Per-step rewards ``(T_i,)`` of each episode (offset at the last step)."""
        if not self.per_step:
            raise ConfigurationError("model: step_rewards needs a StepRewardModel")
        if not episodes:
            return []
        return self.model.step_rewards([ep.steps for ep in self._episodes_with_steps(episodes)])

    @property
    def last_log(self) -> IterationLog | None:
        """The log of the latest update, or None before the first."""
        return self.logs[-1] if self.logs else None

    def __repr__(self) -> str:
        return (
            f"ActiveRewardLearner(acquisition={self.acquisition!r}, history={self.history}, "
            f"sparse={self.sparse}, total_queries={self.total_queries})"
        )


def _refuse_nan(scores: torch.Tensor, acquisition: Any, name: str) -> None:
    """A NaN score would be taken as the best (``argmax``) and end the loop as if
    everything were rated: refuse it, naming the acquisition."""
    bad = torch.isnan(scores)
    if bool(bad.any()):
        raise ValueRangeError(
            f"{name}: {acquisition!r}.score returned NaN for {int(bad.sum())} of "
            f"{len(scores)} candidates; check the model and the acquisition"
        )


def _same_store(a: Any, b: Any) -> bool:
    """Whether two rating stores write the same rows: one object, or the same file
    (resolved path) and run id; an in-memory store (``":memory:"``) only itself."""
    if a is b:
        return True
    if a is None or b is None:
        return False
    run_a, run_b = getattr(a, "run_id", None), getattr(b, "run_id", None)
    path_a, path_b = getattr(a, "path", None), getattr(b, "path", None)
    if run_a is None or run_a != run_b or path_a is None or path_b is None:
        return False
    if str(path_a) == ":memory:" or str(path_b) == ":memory:":
        return False
    try:
        return os.path.realpath(path_a) == os.path.realpath(path_b)
    except (TypeError, ValueError, OSError):
        return False
