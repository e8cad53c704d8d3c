""":class:`WebOracle`: people rating and comparing episodes on a local web page.

The oracle (``rate(episode) -> float | None``, ``compare(a, b) -> float | None``) is
for humans at a browser, like the expert of the paper's robot experiments who watched
the robot repeat an execution and then rated it on a slider. When the learner queries
an episode (or a pair), the oracle renders it (lazily: only queried episodes are
rendered), shows the video(s), the outcome features and, if asked for, the reward
model's prediction on the page, and blocks until a rater answers, skips, or
``timeout`` passes (a skip, logged).

Answers are durable before they are confirmed. With a store, a submitted rating is
validated, written with :meth:`RatingStore.add_episode` (a comparison with
:meth:`RatingStore.add_comparison_episodes`; both commit), and only then is the page
answered ``200 {"status": "saved"}`` and the value returned. Such an oracle has
``stores_ratings = stores_comparisons = True``: a learner must then not store the
returned answer a second time.

Several raters: ``raters=["ann", "bo"]`` gives each rater a token of their own (from
:meth:`RatingStore.add_rater`, so it is the same in the next run; without a store a
fresh one) and a URL of their own; the token of a request names the rater its answer
is stored with. All raters see the same waiting query: the first valid answer wins,
a later answer to it gets ``409`` (and the page moves on), so nothing is lost or
stored twice.

Example (not run: it waits for a human)::

    store = arl.RatingStore("ratings.db", run_id="reacher")
    oracle = WebOracle(store, rating_range=(0, 100), make_kwargs={"width": 320})
    learner = arl.ActiveRewardLearner(model, oracle, store=store)
    oracle.attach(learner)        # progress line and (optional) predictions
    print(oracle.start())         # the URL to open, token included
"""

from __future__ import annotations

import contextlib
import filecmp
import logging
import math
import os
import secrets
import shutil
import threading
import time
import webbrowser
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Unpack

import numpy as np

from arl_wrappers._atomic import atomic_open
from arl_wrappers._validation import MAX_ABS, as_vector, check_max_abs
from arl_wrappers.episode import Episode
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    RatingRangeError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.oracle import ComparisonOracle, Oracle
from arl_wrappers.store import ComparisonRecord, RatingRecord, RatingStore
from arl_wrappers.store_records import _check_rater_name, _check_rating_range
from arl_wrappers.ui._http import MEDIA_TYPES, as_store, same_text
from arl_wrappers.ui._queries import (
    LABEL_TEXT,
    Pending,
    QueryKind,
    Shown,
    parse_label,
    parse_rating,
    query_id_problem,
)
from arl_wrappers.ui._queries import query_json as _query_json
from arl_wrappers.ui.options import (
    _RENDER_FIELDS,
    OracleKeywords,
    RendererOptions,
    ServerOptions,
    merge_options,
)
from arl_wrappers.ui.replay import EpisodeRenderer, RenderedEpisode, video_filename
from arl_wrappers.ui.server import RatingServer

__all__ = ["WebOracle"]

# one logger for the page (its name from before WebOracle had a module of its own)
logger = logging.getLogger("arl_wrappers.ui.server")

#: ``renderer(episode) -> video path | None``
Renderer = Callable[[Episode], str | os.PathLike[str] | None]
#: how many query ids the oracle remembers having issued (an answer to an older one
#: gets 404 "unknown query" instead of 409 "no longer waiting")
ISSUED_IDS = 1024


def _check_rater_names(raters: Any) -> list[str]:
    """``raters`` as a list of distinct names :meth:`RatingStore.add_rater` accepts.

    Raises:
        ConfigurationError: (naming ``raters``) not a sequence of names, empty, a
            name the store refuses (blank, control characters, over 200 characters,
            unencodable), or a repeated name; raised with or without a store.
    """
    if isinstance(raters, str) or not isinstance(raters, Sequence):
        raise ConfigurationError(
            f"raters: expected a sequence of rater names (e.g. ['ann', 'bo']), got {raters!r}"
        )
    names = list(raters)
    if not names:
        raise ConfigurationError("raters: expected at least one rater name, got none")
    for name in names:
        if not isinstance(name, str) or not name.strip():
            raise ConfigurationError(f"raters: expected non-empty names, got {name!r}")
        try:
            _check_rater_name(name, "raters")  # the store's rule (add_rater's)
        except ValueRangeError as exc:
            raise ConfigurationError(str(exc)) from exc
    if len(set(names)) != len(names):
        raise ConfigurationError(f"raters: expected distinct names, got {names!r}")
    return names


class WebOracle(Oracle, ComparisonOracle):
    """People rating or comparing episodes on a local web page (blocks in :meth:`rate`).

    Args:
        store: a :class:`RatingStore` (or a path, opened with ``run_id``) the
            oracle writes every submitted answer to *before* confirming it; None
            takes the learner's store on :meth:`attach` (without any store the page
            confirms answers that only the caller can save).
        rating_range: ``(low, high)`` of the slider and of accepted ratings
            (inclusive, validated server-side); both bounds within ±1e100
            (``MAX_ABS``, the largest |rating| the reward model takes), else a
            ValueRangeError naming ``rating_range`` before anyone is asked.
        rating_step: slider step; None: ``(high − low) / 100``.
        renderer: ``renderer(episode) -> video path | None``, e.g. an
            :class:`~arl_wrappers.ui.EpisodeRenderer`; default an ``EpisodeRenderer``
            over ``media_dir`` with ``renderer_options``. Called in :meth:`rate` and
            :meth:`compare`, so only queried episodes are rendered.
        renderer_options: :class:`~arl_wrappers.ui.RendererOptions` of the default
            renderer (``env_factory``, ``outcome_fn``, ``make_kwargs``,
            ``frame_skip``; see :func:`~arl_wrappers.ui.render_episode`). Only without
            ``renderer`` (these options and their keywords are refused next to it:
            configure the renderer itself).
        server_options: :class:`~arl_wrappers.ui.ServerOptions` of the web server
            (``host``, ``port``, ``token``, ``allow_remote``, ``title``,
            ``max_body_bytes``, ``open_browser``; see :class:`RatingServer`).
        media_dir: the run's media folder (videos are written and served only
            here); default :func:`~arl_wrappers.ui.server.default_media_dir` of the store
            (without a store file: a temporary folder that :meth:`close` removes,
            until :meth:`attach` gives the oracle a store file's folder).
        outcome_names: names of the outcome features, shown next to their values.
        show_prediction: show the reward model's posterior mean ± latent std of
            the episode(s) (off by default: it may anchor the rater).
        model: the reward model for predictions (default: the attached learner's).
        timeout: seconds :meth:`rate` / :meth:`compare` wait for an answer before
            skipping (logged); None waits until an answer or :meth:`close`.
        run_id: run id when ``store`` is a path.
        name: the ``rater`` name of the single rater (None: ``"web"``). Not with
            ``raters`` (refused: list every rater there).
        raters: names of several raters; each gets a token of their own (from
            ``store.add_rater(name)``: the same in every run with that store; without
            a store, a fresh one) and a URL of their own (:attr:`urls`). Not with
            ``token`` or ``name``.
        print_fn: called with a line per rater giving the URL when the server
            starts, and one per queued query (None: silent).
        **keywords: every field of :class:`RendererOptions` and
            :class:`ServerOptions` as a keyword of its own (``port=8000``), as before
            the option groups; a field given both ways is refused.

    Attributes:
        stores_ratings: True when the oracle has a store: every rating ``rate``
            returns is already committed to it, so the caller must not store it.
        stores_comparisons: the same for the labels ``compare`` returns.
        last_record: the :class:`RatingRecord` of the latest stored rating.
        last_comparison: the ``ComparisonRecord`` of the latest stored comparison.
        last_rater: the name of the rater whose answer the latest ``rate`` /
            ``compare`` returned (None before any answer, and after a skip).
        server: the :class:`RatingServer`.
    """

    def __init__(
        self,
        store: RatingStore | str | os.PathLike[str] | None = None,
        *,
        rating_range: Sequence[float] = (0.0, 100.0),
        rating_step: float | None = None,
        renderer: Renderer | None = None,
        renderer_options: RendererOptions | None = None,
        server_options: ServerOptions | None = None,
        media_dir: str | os.PathLike[str] | None = None,
        outcome_names: Sequence[str] | None = None,
        show_prediction: bool = False,
        model: Any = None,
        timeout: float | None = None,
        run_id: str = "default",
        name: str | None = None,
        raters: Sequence[str] | None = None,
        print_fn: Callable[[str], Any] | None = print,
        **keywords: Unpack[OracleKeywords],
    ) -> None:
        render_opts, serve_opts = merge_options(renderer_options, server_options, keywords)
        if renderer is not None:
            ignored = sorted(k for k in keywords if k in _RENDER_FIELDS)
            if ignored:
                raise ConfigurationError(
                    f"{ignored[0]}: an option of the default EpisodeRenderer; with renderer= "
                    f"given it would be ignored (leave {', '.join(ignored)} out and configure "
                    "the renderer itself)"
                )
            if renderer_options is not None and render_opts != RendererOptions():
                raise ConfigurationError(
                    "renderer_options: options of the default EpisodeRenderer; with renderer= "
                    "given they would be ignored (leave renderer_options out and configure "
                    "the renderer itself)"
                )
        checked = _check_rating_range(rating_range, "rating_range")
        if checked is None:
            raise ConfigurationError("rating_range: the rating page needs a (low, high) range")
        self.rating_range: tuple[float, float] = checked
        low, high = checked
        if rating_step is None:
            rating_step = (high - low) / 100.0
        if not isinstance(rating_step, int | float) or not 0 < rating_step <= high - low:
            raise ConfigurationError(
                f"rating_step: expected a number in (0, {high - low:g}], got {rating_step!r}"
            )
        self.rating_step = float(rating_step)
        if timeout is not None and (not isinstance(timeout, int | float) or timeout <= 0):
            raise ConfigurationError(f"timeout: expected seconds > 0 or None, got {timeout!r}")
        if renderer is not None and not callable(renderer):
            raise ConfigurationError(f"renderer: expected a callable or None, got {renderer!r}")
        if print_fn is not None and not callable(print_fn):
            raise ConfigurationError(f"print_fn: expected a callable or None, got {print_fn!r}")
        if name is not None and raters is not None:
            raise ConfigurationError(
                f"name: the single rater's name; with raters= give every rater's name there "
                f"(e.g. raters=[{name!r}, ...]), not name={name!r}"
            )
        if name is None:
            name = "web"
        if not isinstance(name, str) or not name.strip():
            raise ConfigurationError(f"name: expected a non-empty rater name, got {name!r}")
        names = _check_rater_names(raters) if raters is not None else None
        if names is not None and serve_opts.token is not None:
            raise ConfigurationError(
                "token: pass either token= (one rater) or raters= (a token each), not both"
            )
        self._owns_store = store is not None and not isinstance(store, RatingStore)
        self.store: RatingStore | None = as_store(store, run_id)
        if self.store is not None and self.store.rating_range is not None:
            s_low, s_high = self.store.rating_range
            if s_low > low or s_high < high:
                logger.warning(
                    "rating_range %s is wider than the store's %s: the store rejects the rest",
                    self.rating_range,
                    self.store.rating_range,
                )
        self.timeout = None if timeout is None else float(timeout)
        self.outcome_names = list(outcome_names) if outcome_names is not None else None
        self.show_prediction = bool(show_prediction)
        self.model = model
        self.name = name
        self.print_fn = print_fn
        self.open_browser = bool(serve_opts.open_browser)
        self.renderer_options = render_opts
        self.server_options = serve_opts
        self._multi = names is not None
        try:
            self.server = RatingServer(
                self.store,
                media_dir=media_dir,
                host=serve_opts.host,
                port=serve_opts.port,
                allow_remote=serve_opts.allow_remote,
                title=serve_opts.title,
                session=self,
                max_body_bytes=serve_opts.max_body_bytes,
                raters=self._rater_tokens(names, serve_opts.token),
            )
        except BaseException:
            if self._owns_store and self.store is not None:
                self.store.close()  # opened here from a path: not left open
            raise
        self.media_dir = self.server.media_dir
        #: the renderer is the default one over :attr:`media_dir` (moved by attach)
        self._default_renderer = renderer is None
        if renderer is None:
            renderer = EpisodeRenderer(
                self.media_dir,
                env_factory=render_opts.env_factory,
                outcome_fn=render_opts.outcome_fn,
                make_kwargs=render_opts.make_kwargs,
                frame_skip=render_opts.frame_skip,
            )
        self.renderer = renderer
        self.last_record: RatingRecord | None = None
        self.last_comparison: ComparisonRecord | None = None
        self.last_rater: str | None = None
        self.session_ratings = 0
        self.session_comparisons = 0
        self.answers_by_rater: dict[str, int] = dict.fromkeys(self.server.raters, 0)
        self._learner: Any = None
        self._lock = threading.Lock()  # guards _pending/_status; held while storing
        self._rate_lock = threading.Lock()  # one query (rate or compare) at a time
        self._pending: Pending | None = None
        self._last_done: Pending | None = None
        #: a saved answer whose rate()/compare() raised before returning it
        self._undelivered: Pending | None = None
        #: ids of the queries put on the page, oldest first (at most ISSUED_IDS)
        self._issued: dict[str, None] = {}
        self._status = "waiting"
        self._rendering: str | None = None
        self._rendering_kind: QueryKind | None = None
        self._queries = 0
        self._closed = False
        self._started = False

    def _rater_tokens(self, names: list[str] | None, token: str | None) -> dict[str, str]:
        """Rater name → token: the single ``name`` (legacy ``token``), or one per rater."""
        if names is None:
            return {self.name: token if token is not None else secrets.token_urlsafe(24)}
        if self.store is None:
            return {n: secrets.token_urlsafe(24) for n in names}
        return {n: self.store.add_rater(n) for n in names}

    # --------------------------------------------------------------- public
    @property
    def stores_ratings(self) -> bool:
        """True when ratings are committed to :attr:`store` before ``rate`` returns."""
        return self.store is not None

    @property
    def stores_comparisons(self) -> bool:
        """True when labels are committed to :attr:`store` before ``compare`` returns."""
        return self.store is not None

    @property
    def url(self) -> str:
        """The page's URL with the (first) rater's token."""
        return self.server.url

    @property
    def urls(self) -> dict[str, str]:
        """Rater name → that rater's URL (token included)."""
        return self.server.urls

    @property
    def token(self) -> str:
        """The (first) rater's access token."""
        return self.server.token

    @property
    def tokens(self) -> dict[str, str]:
        """Rater name → access token."""
        return self.server.raters

    @property
    def raters(self) -> list[str]:
        """The raters' names (one, :attr:`name`, without ``raters=``)."""
        return list(self.server.raters)

    def attach(self, learner: Any) -> WebOracle:
        """Use a learner's store (if the oracle has none), model and progress.

        Duck-typed: reads ``learner.store``, ``learner.model``, ``learner.iteration``.
        Returns ``self``. (Raters' tokens stay those made at construction.)

        An oracle made without a store and without ``media_dir`` takes the learner's
        store's media folder (:func:`~arl_wrappers.ui.server.default_media_dir`)
        instead of its temporary one, so the videos that stored answers name are kept
        after :meth:`close`.
        """
        self._learner = learner
        learner_store = getattr(learner, "store", None)
        if self.store is None and isinstance(learner_store, RatingStore):
            self.store = learner_store
            self.server.use_store(learner_store)
            self.media_dir = self.server.media_dir
            if self._default_renderer and isinstance(self.renderer, EpisodeRenderer):
                self.renderer.media_dir = self.media_dir
        if self.model is None:
            self.model = getattr(learner, "model", None)
        return self

    def start(self) -> str:
        """Start the web server (idempotent); returns the (first rater's) URL."""
        if self._closed:
            raise ConfigurationError("start: this WebOracle has been closed")
        if not self.server.running:
            self.media_dir.mkdir(parents=True, exist_ok=True)
            url = self.server.start()
            if not self._started:
                self._started = True
                if self.store is None:
                    logger.warning(
                        "WebOracle has no rating store: the page confirms answers before "
                        "anything saves them; pass store= or attach(learner)"
                    )
                if self.print_fn is not None:
                    if self._multi:
                        for rater, rater_url in self.server.urls.items():
                            self.print_fn(f"Rating page for {rater}: {rater_url}")
                    else:
                        self.print_fn(f"Rating page: {url}")
                if self.open_browser:
                    webbrowser.open(url)
        return self.server.url

    def close(self) -> None:
        """Stop the server; a ``rate``/``compare`` still waiting returns None (skipped)."""
        self._closed = True
        with self._lock:
            pending = self._pending
            self._status = "closed"
        if pending is not None:
            pending.event.set()
        self.server.close()
        if self._owns_store and self.store is not None:
            self.store.close()

    def __enter__(self) -> WebOracle:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def rate(self, episode: Episode, metadata: Mapping[str, Any] | None = None) -> float | None:
        """Show ``episode`` on the page and wait for a rater's rating.

        Args:
            episode: the queried episode.
            metadata: extra JSON-serialisable metadata stored with the rating (e.g.
                the learner's iteration and acquisition score).

        Returns:
            The rating (already committed to :attr:`store` when there is one), or
            None when the rater skipped, ``timeout`` passed, or the oracle closed.

        Raises:
            ConfigurationError: ``episode`` is not an :class:`~arl_wrappers.Episode`.
            ShapeError: (naming ``episode``) its outcome has another number of entries
                than the store's run (``store.outcome_dim``), or its step features
                another p than the run's; refused before it is rendered or shown.
            ValueRangeError: bad ``metadata``, or (naming ``episode``) outcome or step
                entries beyond ``MAX_ABS``: what the store would refuse.
        """
        self._check_episode(episode, "episode")
        self._check_storable((episode,), ("episode",))
        if self._multi:
            line = f"Episode {episode.episode_id} is waiting for a rating on the page"
        else:
            line = f"Episode {episode.episode_id} is waiting for your rating at {self.url}"
        return self._ask("rating", (episode,), metadata, line)

    def compare(
        self,
        episode_a: Episode,
        episode_b: Episode,
        metadata: Mapping[str, Any] | None = None,
    ) -> float | None:
        """Show ``episode_a`` and ``episode_b`` side by side and wait for a preference.

        Both are rendered with :attr:`renderer`. The rater answers "A better",
        "B better", "Equal" or "Skip" (keys 1, 2, =, S).

        Args:
            episode_a, episode_b: the two episodes (a is shown on the left).
            metadata: extra JSON-serialisable metadata stored with the comparison.

        Returns:
            The label, 1.0 (a preferred), 0.0 (b preferred) or 0.5 (equal), already
            committed with ``store.add_comparison_episodes`` when there is a store;
            None when the rater skipped, ``timeout`` passed, or the oracle closed.

        Raises:
            ConfigurationError: an argument that is not an :class:`~arl_wrappers.Episode`.
            ShapeError: (naming ``episode_a`` / ``episode_b``) an outcome with another
                number of entries than the store's run or than ``episode_a``'s, or
                step features of another p; refused before anything is rendered.
            ValueRangeError: bad ``metadata``, only one episode with step features,
                or entries beyond ``MAX_ABS`` (with a store: what it would refuse).
        """
        self._check_episode(episode_a, "episode_a")
        self._check_episode(episode_b, "episode_b")
        self._check_storable((episode_a, episode_b), ("episode_a", "episode_b"))
        line = f"Episodes {episode_a.episode_id} and {episode_b.episode_id} are waiting for a " + (
            "comparison on the page" if self._multi else f"comparison at {self.url}"
        )
        return self._ask("comparison", (episode_a, episode_b), metadata, line)

    @staticmethod
    def _check_episode(episode: Any, name: str) -> None:
        if not isinstance(episode, Episode):
            raise ConfigurationError(
                f"{name}: expected an arl_wrappers.Episode, got {type(episode).__name__}"
            )

    def _check_storable(self, episodes: tuple[Episode, ...], names: tuple[str, ...]) -> None:
        """Refuse episodes the store would refuse with every answer, before anyone is asked.

        With a store (without one the caller stores the answer, and its own checks
        apply), each outcome must have the run's ``outcome_dim`` entries (a
        comparison's two episodes the same number), entries within ``MAX_ABS``, and
        step features the run's p; a comparison needs step features on both
        episodes or on neither. The store checks again when it stores the answer (a
        store that cannot be read now is left to that check).

        Raises:
            ShapeError: (naming the episode's argument) another outcome size or p.
            ValueRangeError: (naming it) entries beyond ``MAX_ABS``, or only one
                episode of a comparison with step features.
        """
        store = self.store
        if store is None:
            return
        dim = steps_dim = None
        with contextlib.suppress(StoreError):
            dim = store.outcome_dim
        if any(ep.steps is not None for ep in episodes):
            with contextlib.suppress(StoreError):
                steps_dim = store.step_dim
        first = episodes[0].outcome_dim
        for ep, name in zip(episodes, names, strict=True):
            got = ep.outcome_dim
            if dim is not None and got != dim:
                raise ShapeError(
                    f"{name}: outcome: expected {dim} entries (the outcome_dim of run "
                    f"{store.run_id!r}), got {got}; the store would refuse every answer, "
                    "so it is not shown to a rater"
                )
            if got != first:
                raise ShapeError(
                    f"{name}: outcome: expected {first} entries (as {names[0]}), got {got}"
                )
            as_vector(ep.outcome, f"{name}: outcome", max_abs=MAX_ABS)
            if ep.steps is not None:
                check_max_abs(ep.steps, f"{name}: steps", MAX_ABS)
                if steps_dim is not None and ep.steps.shape[1] != steps_dim:
                    raise ShapeError(
                        f"{name}: steps: expected step features of {steps_dim} entries "
                        f"(those of run {store.run_id!r}), got {ep.steps.shape[1]}"
                    )
        if len(episodes) == 2 and (episodes[0].steps is None) != (episodes[1].steps is None):
            lacks, has = names if episodes[0].steps is None else names[::-1]
            raise ValueRangeError(
                f"{lacks}: steps: expected step features, as {has} has them (give both "
                "episodes step features or neither)"
            )

    def _ask(
        self,
        kind: QueryKind,
        episodes: tuple[Episode, ...],
        metadata: Mapping[str, Any] | None,
        line: str,
    ) -> float | None:
        """Put one query on the page and block until it is answered (or not)."""
        # the store would refuse this metadata with every answer (a 500 each time and
        # the query lost): refuse it here, before a person is asked
        RatingStore.check_metadata(metadata)
        with self._rate_lock:
            kept = self._take_undelivered(kind, episodes)
            if kept is not None:
                return kept
            self.start()
            with self._lock:
                self._status = "rendering"
                self._rendering = " and ".join(str(ep.episode_id) for ep in episodes)
                self._rendering_kind = kind
            pending: Pending | None = None
            try:
                pending = self._prepare(kind, episodes, dict(metadata or {}))
                with self._lock:
                    if self._closed:
                        return None
                    self._issued[pending.query_id] = None
                    while len(self._issued) > ISSUED_IDS:
                        del self._issued[next(iter(self._issued))]
                    self._pending = pending
                    self._status = "query"
                    self._rendering = None
                if self.print_fn is not None:
                    self.print_fn(line)
                self._wait(pending)
                answered = pending.reason in ("rated", "compared")
                self.last_rater = pending.rater if answered else None
                return pending.answer
            except BaseException:
                # an answer the page committed just before the caller's Ctrl-C (or
                # another error) reached this call: kept for the caller's retry (the
                # lock waits for a submit that is storing one)
                with self._lock:
                    if pending is not None and pending.reason in ("rated", "compared"):
                        self._undelivered = pending
                raise
            finally:
                # whatever happened (answer, timeout, close, KeyboardInterrupt), the
                # query stops waiting: a late answer gets 409 and is not stored
                with self._lock:
                    if pending is not None and not pending.done:
                        pending.done = True
                        pending.reason = "interrupted"
                    if pending is not None:
                        self._last_done = pending
                    self._pending = None
                    self._rendering = None
                    if not self._closed:
                        self._status = "waiting"

    def _take_undelivered(self, kind: QueryKind, episodes: tuple[Episode, ...]) -> float | None:
        """The stored answer of a query whose call raised after the page had saved it,
        when this call asks the same (same kind, episode ids and outcomes): returned
        without asking again, as the retry of an interrupted learner update asks it.
        Any other question drops it (it stays in the store, which a resume loads)."""
        kept, self._undelivered = self._undelivered, None
        if kept is None or kept.kind != kind:
            return None
        shown = tuple(s.episode for s in kept.shown)
        same = len(shown) == len(episodes) and all(
            str(a.episode_id) == str(b.episode_id) and np.array_equal(a.outcome, b.outcome)
            for a, b in zip(shown, episodes, strict=True)
        )
        if not same:
            logger.info("%s: its saved answer was not handed back (asked another)", kept.describe())
            return None
        self.last_rater = kept.rater
        return kept.answer

    def _wait(self, pending: Pending) -> None:
        """Block until ``pending`` is answered, the timeout passes, or the oracle closes."""
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        while not pending.event.is_set() and not self._closed:
            wait = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
            if wait <= 0:
                break
            pending.event.wait(wait)
        with self._lock:
            if not pending.done:
                pending.done = True
                pending.reason = "closed" if self._closed else "timeout"
                why = "(oracle closed)" if self._closed else f"within {self.timeout:g} s (timeout)"
                logger.warning("%s: no answer %s; skipped", pending.describe(), why)

    # ------------------------------------------------------------ internals
    def _iteration(self, episode: Episode) -> int | None:
        if self._learner is not None and isinstance(getattr(self._learner, "iteration", None), int):
            return int(self._learner.iteration)
        value = episode.info.get("iteration") if isinstance(episode.info, dict) else None
        return value if isinstance(value, int) else None

    def _render(self, episode: Episode) -> tuple[Path | None, str | None, bool | None]:
        """(video path, warning for the rater, replay matched) — errors are logged."""
        try:
            if isinstance(self.renderer, EpisodeRenderer):
                rendered: RenderedEpisode | None = self.renderer.render(episode)
                if rendered is None:
                    return None, None, None
                check = rendered.check
                warning = check.message if check.matched is False else None
                return rendered.path.resolve(), warning, check.matched
            path = self.renderer(episode)
            return (Path(path).resolve() if path is not None else None), None, None
        except Exception:
            logger.exception(
                "episode %s: rendering failed; asking without a video", episode.episode_id
            )
            return None, "the episode could not be rendered", None

    def _predict(self, episode: Episode) -> dict[str, float] | None:
        model = self.model
        if not self.show_prediction or model is None:
            return None
        if getattr(model, "n_ratings", 0) == 0:
            return {"mean": math.nan, "std": math.nan}
        try:
            mean, std = model.predict(episode.outcome[None, :], observation_noise=False)
        except Exception:
            logger.exception("episode %s: prediction failed", episode.episode_id)
            return None
        return {"mean": float(mean[0]), "std": float(std[0])}

    def _show(self, episode: Episode) -> Shown:
        """Render ``episode`` and make what the page shows of it."""
        video, message, matched = self._render(episode)
        url = self.server.media_url(video) if video is not None else None
        if video is not None and url is None and video.is_file():
            if video.suffix.lower() in MEDIA_TYPES:
                # a custom renderer wrote elsewhere: only the media folder is served
                try:
                    video = self._media_copy(episode, video)
                except (OSError, ARLError):
                    logger.exception(
                        "episode %s: cannot copy %s into the media folder; asking without a video",
                        episode.episode_id,
                        video,
                    )
                    video = None
                url = self.server.media_url(video) if video is not None else None
            else:
                logger.warning("episode %s: %s is not a video file", episode.episode_id, video)
        kind = None
        name = None
        if url is not None and video is not None:
            kind = "image" if MEDIA_TYPES[video.suffix.lower()].startswith("image/") else "video"
            name = video.resolve().relative_to(self.media_dir.resolve()).as_posix()
        return Shown(
            episode=episode,
            video_url=url,
            video_kind=kind,
            video_name=name,
            replay_message=message,
            replay_ok=matched,
            prediction=self._predict(episode),
        )

    def _media_copy(self, episode: Episode, video: Path) -> Path:
        """Copy ``video`` (written outside the media folder) into it, named after the
        episode (:func:`~arl_wrappers.ui.replay.video_filename` and the file's suffix),
        so that renderers reusing one file name do not overwrite each other's videos.

        A file of that name with other content (a video a stored answer names) is
        kept: the copy then gets ``-2``, ``-3``, ... Returns the copy's resolved path.
        """
        self.media_dir.mkdir(parents=True, exist_ok=True)
        stem = video_filename(str(episode.episode_id))
        suffix = video.suffix.lower()
        n = 1
        while True:
            target = self.media_dir / (f"{stem}{suffix}" if n == 1 else f"{stem}-{n}{suffix}")
            if not target.exists():
                break
            if target.is_file() and filecmp.cmp(video, target, shallow=False):
                return target.resolve()  # the same video is there already
            n += 1
        with atomic_open(target, "wb", name="renderer") as out, video.open("rb") as src:
            shutil.copyfileobj(src, out)
        return target.resolve()

    def _prepare(
        self, kind: QueryKind, episodes: tuple[Episode, ...], metadata: dict[str, Any]
    ) -> Pending:
        shown = tuple(self._show(ep) for ep in episodes)
        self._queries += 1
        return Pending(
            query_id=secrets.token_urlsafe(12),
            kind=kind,
            shown=shown,
            number=self._queries,
            iteration=self._iteration(episodes[0]),
            metadata=metadata,
        )

    def _rater(self, rater: str | None) -> str:
        """The name an answer is stored with (the single rater's without a token)."""
        return rater if rater is not None else self.raters[0]

    # ----------------------------------------------------- server callbacks
    def config(self) -> dict[str, Any]:
        """What the page script needs: the rating range, step, prediction flag."""
        low, high = self.rating_range
        return {
            "low": low,
            "high": high,
            "step": self.rating_step,
            "prediction": self.show_prediction,
        }

    def state(self, rater: str | None = None) -> dict[str, Any]:
        """The page's view (JSON-ready): status, the waiting query and its ``kind``,
        progress, and ``last``: who answered (or skipped) the last finished query
        (``{"rater", "skipped", "kind"}``; None before any and after a timeout).

        Args:
            rater: the rater asking (their own count is ``progress.you``).
        """
        with self._lock:
            pending = self._pending
            if pending is not None and pending.done:
                pending = None
            status = self._status
            if pending is None and status == "query":
                status = "waiting"  # answered; rate() is about to return
            rendering = self._rendering
            rendering_kind = self._rendering_kind if rendering is not None else None
            you = self.answers_by_rater.get(self._rater(rater), 0)
            last = self._last_answer()
        stored = compared = None
        if self.store is not None:
            with contextlib.suppress(StoreError):
                stored = len(self.store)
            with contextlib.suppress(StoreError, AttributeError):
                compared = self.store.n_comparisons(self.store.run_id)
        query = _query_json(pending, self.outcome_names) if pending is not None else None
        iteration = pending.iteration if pending is not None else None
        if iteration is None and self._learner is not None:
            iteration = getattr(self._learner, "iteration", None)
        return {
            "status": status,
            "kind": pending.kind if pending is not None else None,
            "rendering": rendering,
            "rendering_kind": rendering_kind,
            "rater": self._rater(rater),
            "raters": len(self.server.raters),
            "query": query,
            "last": last,
            "progress": {
                "run_id": self.store.run_id if self.store is not None else None,
                "stored": stored,
                "stored_comparisons": compared,
                "session": self.session_ratings,
                "session_comparisons": self.session_comparisons,
                "you": you,
                "queries": self._queries,
                "iteration": iteration,
            },
            "config": self.config(),
        }

    def _last_answer(self) -> dict[str, Any] | None:
        """Who finished the last query and how (caller holds the lock), for the page:
        ``{"rater", "skipped", "kind"}``; None before any, or after a timeout/close."""
        done = self._last_done
        if done is None or done.rater is None:
            return None
        if done.reason not in ("rated", "compared", "skipped"):
            return None
        return {"rater": done.rater, "skipped": done.reason == "skipped", "kind": done.kind}

    def _gone(
        self,
        query_id: str,
        rater: str,
        action: QueryKind | None = None,
        value: float | None = None,
    ) -> tuple[int, dict[str, Any]]:
        """The refusal of an answer to a query that does not wait (caller holds the lock).

        An id the page never issued (or one more than :data:`ISSUED_IDS` queries old)
        gets 404 naming ``query_id``; an issued one 409. When ``rater`` itself finished
        that query the 409 says so: ``"yours": true``, and for their own answer
        ``"saved": true`` with its ``record_id`` (``"duplicate": true`` when ``value``
        is that answer again: a resend, which is not stored a second time).

        Args:
            query_id: the id the answer names.
            rater: the rater who sent it.
            action: the kind of answer (``"rating"``, ``"comparison"``), None: a skip.
            value: the answer's rating or label (None: a skip).
        """
        for old in (self._pending, self._last_done):
            if old is None or not old.done or not same_text(old.query_id, query_id):
                continue
            what = "episode" if old.kind == "rating" else "comparison"
            yours = old.rater is not None and old.rater == rater
            if old.reason in ("rated", "compared") and yours:
                return self._own_answer(old, what, action, value)
            if old.reason == "skipped" and yours:
                detail = f"you already skipped this {what}" + (
                    "" if action is None else ": nothing was stored for this answer"
                )
                return 409, {
                    "detail": detail + "; the page shows the next one",
                    "reason": old.reason,
                    "yours": True,
                }
            if old.reason in ("rated", "compared", "skipped") and old.rater is not None:
                why = ("skipped" if old.reason == "skipped" else "answered") + f" by {old.rater}"
            else:
                why = {"timeout": "skipped (timeout)", "closed": "dropped (the run closed)"}.get(
                    old.reason, "dropped"
                )
            return 409, {
                "detail": f"this {what} was already {why}: nothing was stored for this "
                "answer; the page shows the next one",
                "reason": old.reason,
            }
        if query_id not in self._issued:
            return 404, {
                "detail": "query_id: unknown query (not one this page issued); "
                "the page shows the waiting one"
            }
        return 409, {
            "detail": "this query is no longer waiting for an answer (answered, skipped or "
            "timed out); the page shows the next one"
        }

    @staticmethod
    def _own_answer(
        old: Pending, what: str, action: QueryKind | None, value: float | None
    ) -> tuple[int, dict[str, Any]]:
        """The 409 for an answer to a query the same rater already answered: their
        answer is saved (``"saved": true``; without a store: received), and nothing
        is stored again."""
        answer = old.answer if old.answer is not None else math.nan

        def text(x: float) -> str:
            if old.kind == "rating":
                return f"rating {x:g}"
            return f"answer “{LABEL_TEXT.get(x, f'{x:g}')}”"

        body: dict[str, Any] = {
            "reason": old.reason,
            "yours": True,
            "saved": old.record is not None,
            "record_id": getattr(old.record, "id", None),
            "duplicate": False,
        }
        if old.kind == "rating":
            body.update(episode_id=old.episode.episode_id, rating=old.answer)
        else:
            a, b = (s.episode.episode_id for s in old.shown)
            body.update(episode_a=a, episode_b=b, label=old.answer)
        kept = "saved" if old.record is not None else "received"
        if action == old.kind and value is not None and value == answer:
            body["duplicate"] = True
            detail = (
                f"you already answered this {what}: your {text(answer)} is {kept} "
                "(nothing was stored a second time)"
            )
        elif action == old.kind and value is not None:
            detail = (
                f"this {what} was already answered by {old.rater} (you): your "
                f"{text(answer)} is {kept}, this {text(value)} was not stored"
            )
        else:
            detail = f"you already answered this {what}: your {text(answer)} is {kept}"
            if action is None:
                detail += " (it was not skipped)"
        body["detail"] = detail + "; the page shows the next one"
        return 409, body

    def _open_query(
        self, query_id: str, kind: QueryKind, rater: str, value: float
    ) -> tuple[Pending | None, tuple[int, dict[str, Any]] | None]:
        """The waiting query ``query_id`` of ``kind``, or the refusal (404/409) of
        ``rater``'s answer ``value`` to it (caller holds the lock)."""
        pending = self._pending
        if pending is None or pending.done or not same_text(pending.query_id, query_id):
            return None, self._gone(query_id, rater, kind, value)
        if pending.kind != kind:
            route = "/api/rate" if pending.kind == "rating" else "/api/compare"
            return None, (
                409,
                {"detail": f"this query asks for a {pending.kind}: answer it at {route}"},
            )
        return pending, None

    def _finish(self, pending: Pending, answer: float | None, reason: str, rater: str) -> None:
        """Hand the answer to the waiting ``rate``/``compare`` (caller holds the lock)."""
        pending.answer = answer
        pending.rater = rater
        pending.done = True
        pending.reason = reason
        self._last_done = pending
        if reason != "skipped":
            self.answers_by_rater[rater] = self.answers_by_rater.get(rater, 0) + 1
        pending.event.set()

    def _meta(self, pending: Pending) -> dict[str, Any]:
        base: dict[str, Any] = {
            "iteration": pending.iteration,
            "query": pending.number,
            "ui": "web",
        }
        if pending.kind == "rating":
            shown = pending.shown[0]
            base.update(
                seconds_to_rate=pending.seconds(),
                video=shown.video_name,
                replay_ok=shown.replay_ok,
            )
        else:
            a, b = pending.shown
            base.update(
                seconds_to_answer=pending.seconds(),
                video_a=a.video_name,
                video_b=b.video_name,
                replay_ok_a=a.replay_ok,
                replay_ok_b=b.replay_ok,
            )
        return {**base, **pending.metadata}

    def submit(
        self, query_id: str, rating: Any, rater: str | None = None
    ) -> tuple[int, dict[str, Any]]:
        """Validate, store (commit), then hand the rating to the waiting ``rate``.

        Args:
            query_id: the id of the waiting query (from ``/api/state``).
            rating: the answer as it arrived (validated here).
            rater: the answering rater (default the first).

        Returns:
            ``(HTTP status, JSON body)``: 200 saved, 404 an id the page never issued,
            409 not waiting (any more; ``"saved": true`` when the same rater's
            answer to it is stored), 422 invalid, 500 the store failed (nothing is
            confirmed).
        """
        if (bad_id := query_id_problem(query_id)) is not None:
            return 422, {"detail": bad_id}
        value, problem = parse_rating(rating, self.rating_range)
        if problem is not None:
            return 422, {"detail": problem}
        assert value is not None
        name = self._rater(rater)
        with self._lock:
            pending, refused = self._open_query(query_id, "rating", name, value)
            if refused is not None:
                return refused
            assert pending is not None
            record = None
            if self.store is not None:
                try:
                    record = self.store.add_episode(
                        pending.episode, value, rater=name, metadata=self._meta(pending)
                    )
                except RatingRangeError as exc:
                    return 422, {"detail": str(exc)}
                except ARLError as exc:
                    logger.error("%s: rating not saved: %s", pending.describe(), exc)
                    return 500, {"detail": f"the rating could not be saved: {exc}"}
                self.last_record = record
            pending.record = record
            self.session_ratings += 1
            self._finish(pending, value, "rated", name)
        return 200, {
            "status": "saved" if record is not None else "accepted",
            "episode_id": pending.episode.episode_id,
            "rating": value,
            "record_id": None if record is None else record.id,
            "rater": name,
        }

    def submit_comparison(
        self, query_id: str, label: Any, rater: str | None = None
    ) -> tuple[int, dict[str, Any]]:
        """Validate, store (commit), then hand the label to the waiting ``compare``.

        Args:
            query_id: the id of the waiting comparison (from ``/api/state``).
            label: the answer as it arrived: 1.0 (a better), 0.0 (b better), 0.5
                (equal); anything else (text, booleans, 2.0, null) is refused.
            rater: the answering rater (default the first).

        Returns:
            ``(HTTP status, JSON body)`` as :meth:`submit`.
        """
        if (bad_id := query_id_problem(query_id)) is not None:
            return 422, {"detail": bad_id}
        value, problem = parse_label(label)
        if problem is not None:
            return 422, {"detail": problem}
        assert value is not None
        name = self._rater(rater)
        with self._lock:
            pending, refused = self._open_query(query_id, "comparison", name, value)
            if refused is not None:
                return refused
            assert pending is not None
            a, b = (s.episode for s in pending.shown)
            record = None
            if self.store is not None:
                try:
                    record = self.store.add_comparison_episodes(
                        a, b, value, rater=name, metadata=self._meta(pending)
                    )
                except ARLError as exc:
                    logger.error("%s: comparison not saved: %s", pending.describe(), exc)
                    return 500, {"detail": f"the comparison could not be saved: {exc}"}
                self.last_comparison = record
            pending.record = record
            self.session_comparisons += 1
            self._finish(pending, value, "compared", name)
        return 200, {
            "status": "saved" if record is not None else "accepted",
            "episode_a": a.episode_id,
            "episode_b": b.episode_id,
            "label": value,
            "record_id": getattr(record, "id", None),
            "rater": name,
        }

    def skip(self, query_id: str, rater: str | None = None) -> tuple[int, dict[str, Any]]:
        """A rater skipped the waiting query: ``rate``/``compare`` returns None.

        Returns:
            ``(HTTP status, JSON body)``: 200 skipped, 404 an id the page never
            issued, 409 not waiting (any more), 422 not a query id.
        """
        if (bad_id := query_id_problem(query_id)) is not None:
            return 422, {"detail": bad_id}
        name = self._rater(rater)
        with self._lock:
            pending = self._pending
            if pending is None or pending.done or not same_text(pending.query_id, query_id):
                return self._gone(query_id, name)
            self._finish(pending, None, "skipped", name)
        logger.info("%s skipped by %s", pending.describe(), name)
        if pending.kind == "rating":
            return 200, {"status": "skipped", "episode_id": pending.episode.episode_id}
        a, b = (s.episode.episode_id for s in pending.shown)
        return 200, {"status": "skipped", "episode_a": a, "episode_b": b}

    def __repr__(self) -> str:
        # the URL with its token masked: reprs end up in logs and notebooks
        url = self.server.masked_url if self.server.running else None
        return (
            f"WebOracle(url={url!r}, "
            f"rating_range={self.rating_range}, raters={self.raters}, "
            f"stores_ratings={self.stores_ratings})"
        )
