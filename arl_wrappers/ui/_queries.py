"""The queries a :class:`~arl_wrappers.ui.WebOracle` puts on the page, and their answers.

A query is one rating (an episode) or one comparison (episodes a and b) waiting on
the page; :class:`Pending` holds it until the first valid answer, a skip, the
timeout or the oracle's close. :func:`parse_rating`, :func:`parse_label` and
:func:`query_id_problem` validate an answer as it arrives over HTTP (nothing is
trusted from the browser);
:func:`query_json` is the query as ``/api/state`` shows it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from arl_wrappers._validation import check_labels, parse_decimal
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ARLError

__all__ = [
    "LABEL_TEXT",
    "NO_QUERY_ID",
    "QUERY_KINDS",
    "Pending",
    "QueryKind",
    "Shown",
    "parse_label",
    "parse_rating",
    "query_id_problem",
    "query_json",
]

#: what a query asks: a rating of one episode, or a comparison of two
QueryKind = Literal["rating", "comparison"]
QUERY_KINDS: tuple[QueryKind, ...] = ("rating", "comparison")
#: a comparison label as the page's buttons name it
LABEL_TEXT = {1.0: "A better", 0.0: "B better", 0.5: "equal"}


class _NoQueryId:
    """The type of :data:`NO_QUERY_ID` (an answer without a ``query_id`` key)."""

    def __repr__(self) -> str:
        return "NO_QUERY_ID"


#: stands for a ``query_id`` missing from an answer's JSON object
NO_QUERY_ID: Any = _NoQueryId()


def query_id_problem(raw: Any) -> str | None:
    """None when ``raw`` is a query id (non-empty text), else why not (naming ``query_id``).

    ``raw`` is the ``query_id`` of an answer as it arrived (:data:`NO_QUERY_ID`: the
    key is missing). Numbers, null, lists and objects are refused rather than turned
    into text, so that a client bug is not mistaken for an answer that came too late.
    """
    if isinstance(raw, str) and raw:
        return None
    if raw is NO_QUERY_ID:
        got = "none (no query_id in the JSON object)"
    elif raw is None:
        got = "null"
    elif isinstance(raw, str):
        got = "an empty string"
    elif isinstance(raw, bool | float) or (isinstance(raw, int) and abs(raw) < 10**40):
        got = repr(raw)
    else:
        got = f"a {type(raw).__name__}"
    return f"query_id: expected the id of the waiting query (a string, from /api/state), got {got}"


@dataclass
class Shown:
    """One episode as the page shows it: its video and what the rater is told."""

    episode: Episode
    video_url: str | None = None
    video_kind: str | None = None  # "video" | "image"
    video_name: str | None = None  # relative to the media folder (stored in metadata)
    replay_message: str | None = None
    replay_ok: bool | None = None
    prediction: dict[str, float] | None = None


@dataclass
class Pending:
    """One query waiting on the page (answered once: the first valid answer wins).

    Attributes:
        shown: the episode (rating) or episodes a, b (comparison), in that order.
        answer: the rating or label of the winning answer (None: skipped / none).
        rater: name of the rater who answered (or skipped).
        reason: why it stopped waiting: ``"rated"``, ``"compared"``, ``"skipped"``,
            ``"timeout"``, ``"closed"`` or ``"interrupted"``.
    """

    query_id: str
    kind: QueryKind
    shown: tuple[Shown, ...]
    number: int
    iteration: int | None
    metadata: dict[str, Any]
    created: float = field(default_factory=time.monotonic)
    event: threading.Event = field(default_factory=threading.Event)
    done: bool = False
    reason: str = ""
    answer: float | None = None
    rater: str | None = None
    record: Any = None

    @property
    def episode(self) -> Episode:
        """The (first) episode."""
        return self.shown[0].episode

    @property
    def rating(self) -> float | None:
        """The answer (the name ``rate`` has always used)."""
        return self.answer

    def describe(self) -> str:
        """``episode e1`` or ``episodes e1 and e2`` (for messages and logs)."""
        if self.kind == "rating":
            return f"episode {self.episode.episode_id}"
        a, b = (s.episode.episode_id for s in self.shown)
        return f"episodes {a} and {b}"

    def seconds(self) -> float:
        """Seconds since the query was put on the page (rounded to ms)."""
        return round(time.monotonic() - self.created, 3)


def parse_rating(raw: Any, rating_range: tuple[float, float]) -> tuple[float | None, str | None]:
    """``(rating, None)`` for a finite number in range, else ``(None, why)``.

    The page sends a JSON number; text is accepted too when it is a plain decimal
    (``"7"``, ``" 7.5 "``, ``"-0.5"``: ASCII digits, optional sign and point,
    surrounding whitespace ignored). Other text that ``float()`` would read
    (``"5_0"``, ``"1e3"``, ``"inf"``, ``"0x5"``, non-ASCII digits) is refused.
    """
    low, high = rating_range
    expected = f"a number in [{low:g}, {high:g}]"
    if isinstance(raw, bool) or raw is None:
        return None, f"rating: expected {expected}, got {raw!r}"
    if isinstance(raw, str):
        parsed = parse_decimal(raw)  # the console's check too (ConsoleOracle)
        if parsed is None:
            return None, f"rating: expected {expected}, got {raw!r} (not a decimal number)"
        value = parsed
    elif isinstance(raw, int | float):
        try:
            value = float(raw)
        except OverflowError:  # an integer beyond the float range
            return None, f"rating: expected {expected}, got an integer outside the float range"
    else:
        return None, f"rating: expected {expected}, got a {type(raw).__name__}"
    if not math.isfinite(value):
        return None, f"rating: expected {expected}, got {raw!r} (not a finite number)"
    if not low <= value <= high:
        return None, f"rating: expected {expected}, got {value:g} (outside the range)"
    return value, None


def parse_label(raw: Any) -> tuple[float | None, str | None]:
    """``(label, None)`` for a comparison label 1.0 / 0.0 / 0.5, else ``(None, why)``.

    Only JSON numbers count: text (``"1"``), booleans, null, lists and objects are
    refused (a skip is ``/api/skip``, not a label), and the number must be one of
    :func:`~arl_wrappers._validation.check_labels`' values.
    """
    expected = "0.0 (b preferred), 0.5 (equal) or 1.0 (a preferred)"
    if isinstance(raw, bool) or raw is None or not isinstance(raw, int | float):
        what = repr(raw) if isinstance(raw, bool) or raw is None else f"a {type(raw).__name__}"
        return None, f"label: expected {expected}, got {what}"
    try:
        value = float(raw)
    except OverflowError:
        return None, f"label: expected {expected}, got an integer outside the float range"
    try:
        checked = check_labels(np.array([value]), "label", length=1)
    except ARLError as exc:
        return None, str(exc)
    return float(checked[0]), None


def _episode_json(shown: Shown, outcome_names: Sequence[str] | None) -> dict[str, Any]:
    ep = shown.episode
    names = list(outcome_names or [])
    return {
        "episode_id": ep.episode_id,
        "video": ({"url": shown.video_url, "kind": shown.video_kind} if shown.video_url else None),
        "replay_warning": shown.replay_message,
        "outcome": [
            {"name": names[i] if i < len(names) else f"o_{i}", "value": float(x)}
            for i, x in enumerate(ep.outcome)
        ],
        "prediction": (
            None
            if shown.prediction is None
            else {k: (None if not np.isfinite(v) else v) for k, v in shown.prediction.items()}
        ),
    }


def query_json(pending: Pending, outcome_names: Sequence[str] | None) -> dict[str, Any]:
    """The query as ``/api/state`` shows it (JSON-ready).

    A rating: ``id``, ``kind``, ``number`` and the episode's ``episode_id``,
    ``video``, ``replay_warning``, ``outcome``, ``prediction`` at the top level; a
    comparison: ``id``, ``kind``, ``number`` and those per episode under ``a``, ``b``.
    """
    head: dict[str, Any] = {"id": pending.query_id, "kind": pending.kind, "number": pending.number}
    if pending.kind == "rating":
        return {**head, **_episode_json(pending.shown[0], outcome_names)}
    a, b = pending.shown
    return {**head, "a": _episode_json(a, outcome_names), "b": _episode_json(b, outcome_names)}
