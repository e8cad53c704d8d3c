"""The rating store's on-disk schema, its records, and the parsing of stored rows.

:class:`~arl_wrappers.store.RatingStore` (``arl_wrappers.store``, which re-exports
everything public here) writes and reads these tables; see docs/store.md for
what each table holds and how files written by older versions are upgraded. This
module has no SQLite connection of its own: DDL and column lists, the
:class:`RatingRecord` and :class:`ComparisonRecord` dataclasses, argument checks shared
by the store's methods, and parsers that turn one stored value into a checked Python
value or raise :class:`_CorruptRow` (the store names the row).
"""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
import unicodedata
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from arl_wrappers._validation import MAX_ABS, check_finite_scalar, check_range, is_int
from arl_wrappers.errors import ValueRangeError

__all__ = [
    "APPLICATION_ID",
    "SCHEMA_VERSION",
    "ComparisonRecord",
    "RatingRecord",
]

#: Version of the on-disk schema this module writes (``PRAGMA user_version``).
SCHEMA_VERSION = 1

#: ``PRAGMA application_id`` of a rating store: the bytes ``b"ARLs"``.
APPLICATION_ID = 0x41524C73

#: the longest rater name :meth:`~arl_wrappers.store.RatingStore.add_rater` takes
MAX_RATER_NAME = 200

_SCHEMA_V1 = """
CREATE TABLE ratings (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id      TEXT    NOT NULL,
    episode_id  TEXT    NOT NULL,
    outcome     TEXT    NOT NULL,
    outcome_dim INTEGER NOT NULL,
    rating      REAL    NOT NULL,
    rater       TEXT    NOT NULL,
    time        REAL    NOT NULL,
    metadata    TEXT    NOT NULL
);
CREATE INDEX ratings_run ON ratings (run_id, id);
"""

#: Tables added to version-1 files after the version was fixed, in creation order:
#: ``(name, DDL statements, columns)``. Files without one gain it (empty) on open;
#: readers that predate a table ignore it. ``columns`` are ``(name, declared type,
#: NOT NULL, primary-key position)`` as ``PRAGMA table_info`` reports them.
_ADDITIVE_TABLES: tuple[tuple[str, tuple[str, ...], tuple[tuple[str, str, int, int], ...]], ...]
_ADDITIVE_TABLES = (
    (
        "steps",
        (
            """CREATE TABLE steps (
    rating_id INTEGER PRIMARY KEY REFERENCES ratings (id),
    n_steps   INTEGER NOT NULL,
    dim       INTEGER NOT NULL,
    data      BLOB    NOT NULL
)""",
        ),
        (
            ("rating_id", "INTEGER", 0, 1),
            ("n_steps", "INTEGER", 1, 0),
            ("dim", "INTEGER", 1, 0),
            ("data", "BLOB", 1, 0),
        ),
    ),
    (
        "comparisons",
        (
            """CREATE TABLE comparisons (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id      TEXT    NOT NULL,
    episode_a   TEXT    NOT NULL,
    episode_b   TEXT    NOT NULL,
    outcome_a   TEXT    NOT NULL,
    outcome_b   TEXT    NOT NULL,
    outcome_dim INTEGER NOT NULL,
    label       REAL    NOT NULL,
    rater       TEXT    NOT NULL,
    time        REAL    NOT NULL,
    metadata    TEXT    NOT NULL
)""",
            "CREATE INDEX comparisons_run ON comparisons (run_id, id)",
        ),
        (
            ("id", "INTEGER", 0, 1),
            ("run_id", "TEXT", 1, 0),
            ("episode_a", "TEXT", 1, 0),
            ("episode_b", "TEXT", 1, 0),
            ("outcome_a", "TEXT", 1, 0),
            ("outcome_b", "TEXT", 1, 0),
            ("outcome_dim", "INTEGER", 1, 0),
            ("label", "REAL", 1, 0),
            ("rater", "TEXT", 1, 0),
            ("time", "REAL", 1, 0),
            ("metadata", "TEXT", 1, 0),
        ),
    ),
    (
        "comparison_steps",
        (
            """CREATE TABLE comparison_steps (
    comparison_id INTEGER NOT NULL REFERENCES comparisons (id),
    side          TEXT    NOT NULL CHECK (side IN ('a', 'b')),
    n_steps       INTEGER NOT NULL,
    dim           INTEGER NOT NULL,
    data          BLOB    NOT NULL,
    PRIMARY KEY (comparison_id, side)
)""",
        ),
        (
            ("comparison_id", "INTEGER", 1, 1),
            ("side", "TEXT", 1, 2),
            ("n_steps", "INTEGER", 1, 0),
            ("dim", "INTEGER", 1, 0),
            ("data", "BLOB", 1, 0),
        ),
    ),
    (
        "raters",
        (
            """CREATE TABLE raters (
    name     TEXT NOT NULL PRIMARY KEY,
    token    TEXT NOT NULL UNIQUE,
    time     REAL NOT NULL,
    metadata TEXT NOT NULL
)""",
        ),
        (
            ("name", "TEXT", 1, 1),
            ("token", "TEXT", 1, 0),
            ("time", "REAL", 1, 0),
            ("metadata", "TEXT", 1, 0),
        ),
    ),
    (
        "progress",
        (
            """CREATE TABLE progress (
    run_id     TEXT    NOT NULL PRIMARY KEY,
    iterations INTEGER NOT NULL,
    state      BLOB    NOT NULL,
    time       REAL    NOT NULL
)""",
        ),
        (
            ("run_id", "TEXT", 1, 1),
            ("iterations", "INTEGER", 1, 0),
            ("state", "BLOB", 1, 0),
            ("time", "REAL", 1, 0),
        ),
    ),
)

#: ``(name, declared type, NOT NULL, primary-key position)`` of each column of the
#: ``ratings`` table at :data:`SCHEMA_VERSION`, as ``PRAGMA table_info`` reports them.
_COLUMNS_V1 = (
    ("id", "INTEGER", 0, 1),
    ("run_id", "TEXT", 1, 0),
    ("episode_id", "TEXT", 1, 0),
    ("outcome", "TEXT", 1, 0),
    ("outcome_dim", "INTEGER", 1, 0),
    ("rating", "REAL", 1, 0),
    ("rater", "TEXT", 1, 0),
    ("time", "REAL", 1, 0),
    ("metadata", "TEXT", 1, 0),
)

#: byte order and width of the stored step features (``steps``, ``comparison_steps``)
_STEPS_DTYPE = np.dtype("<f8")


def _create_table(conn: sqlite3.Connection, name: str) -> None:
    """Run the DDL of the additive table ``name`` (inside the caller's transaction)."""
    for table, statements, _ in _ADDITIVE_TABLES:
        if table == name:
            for statement in statements:
                conn.execute(statement)


def _create_v1(conn: sqlite3.Connection) -> None:
    """Create every table of a new file (version 0: empty) at schema version 1."""
    for statement in _SCHEMA_V1.split(";"):
        if statement.strip():
            conn.execute(statement)
    for name, _, _ in _ADDITIVE_TABLES:
        _create_table(conn, name)


@contextlib.contextmanager
def _immediate(conn: sqlite3.Connection) -> Iterator[None]:
    """One write transaction: ``BEGIN IMMEDIATE`` (the write lock, so checks and
    INSERTs inside are atomic across processes), COMMIT on success, ROLLBACK on any
    exception (re-raised)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise


def _has_table(conn: sqlite3.Connection, name: str) -> bool:
    row = conn.execute(
        "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?", (name,)
    ).fetchone()
    return bool(row[0])


def _is_read_only(exc: sqlite3.Error) -> bool:
    name = str(getattr(exc, "sqlite_errorname", ""))
    return name.startswith("SQLITE_READONLY") or "readonly" in str(exc)


def _same_steps(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return a is None if b is None else a is not None and np.array_equal(a, b)


@dataclass(frozen=True, eq=False)
class RatingRecord:
    """One stored rating.

    Attributes:
        id: row id, increasing in insertion order within the file.
        run_id: the run the rating belongs to.
        episode_id: id of the rated episode.
        outcome: ``(d,)`` float64 outcome vector of the episode (read-only).
        rating: the rating (finite float, in the rater's units).
        rater: who gave it (oracle name, user name, ...).
        time: when it was stored, unix seconds.
        metadata: free-form JSON-compatible dict (a copy; editing it changes nothing
            on disk).
        steps: ``(T, p)`` float64 per-step features of the episode (read-only), or
            None when the rating was stored without them.
    """

    id: int
    run_id: str
    episode_id: str
    outcome: np.ndarray
    rating: float
    rater: str
    time: float
    metadata: dict[str, Any] = field(default_factory=dict)
    steps: np.ndarray | None = None

    @property
    def outcome_dim(self) -> int:
        """Length d of the outcome vector."""
        return int(self.outcome.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RatingRecord):
            return NotImplemented
        return (
            self.id == other.id
            and self.run_id == other.run_id
            and self.episode_id == other.episode_id
            and np.array_equal(self.outcome, other.outcome)
            and self.rating == other.rating
            and self.rater == other.rater
            and self.time == other.time
            and self.metadata == other.metadata
            and _same_steps(self.steps, other.steps)
        )

    __hash__ = None  # type: ignore[assignment]  # mutable metadata: not hashable


@dataclass(frozen=True, eq=False)
class ComparisonRecord:
    """One stored comparison: which of two episodes a, b a rater preferred.

    Attributes:
        id: row id, increasing in insertion order within the file (its own sequence,
            unrelated to the ids of ratings).
        run_id: the run the comparison belongs to.
        episode_a: id of the first episode (may be ``""``).
        episode_b: id of the second episode (may be ``""``).
        outcome_a: ``(d,)`` float64 outcome vector of episode a (read-only).
        outcome_b: ``(d,)`` float64 outcome vector of episode b (read-only).
        label: 1.0 (a preferred), 0.0 (b preferred) or 0.5 (equal).
        rater: who answered (may be ``""``).
        time: when it was stored, unix seconds.
        metadata: free-form JSON-compatible dict (a copy).
        steps_a: ``(T_a, p)`` float64 per-step features of a (read-only), or None.
        steps_b: ``(T_b, p)`` float64 per-step features of b (read-only), or None;
            both or neither are None.
    """

    id: int
    run_id: str
    episode_a: str
    episode_b: str
    outcome_a: np.ndarray
    outcome_b: np.ndarray
    label: float
    rater: str
    time: float
    metadata: dict[str, Any] = field(default_factory=dict)
    steps_a: np.ndarray | None = None
    steps_b: np.ndarray | None = None

    @property
    def outcome_dim(self) -> int:
        """Length d of both outcome vectors."""
        return int(self.outcome_a.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ComparisonRecord):
            return NotImplemented
        return (
            self.id == other.id
            and self.run_id == other.run_id
            and self.episode_a == other.episode_a
            and self.episode_b == other.episode_b
            and np.array_equal(self.outcome_a, other.outcome_a)
            and np.array_equal(self.outcome_b, other.outcome_b)
            and self.label == other.label
            and self.rater == other.rater
            and self.time == other.time
            and self.metadata == other.metadata
            and _same_steps(self.steps_a, other.steps_a)
            and _same_steps(self.steps_b, other.steps_b)
        )

    __hash__ = None  # type: ignore[assignment]  # mutable metadata: not hashable


# ------------------------------------------------------------------ argument checks


def _json_default(value: Any) -> Any:
    """Let numpy scalars and arrays through ``json.dumps`` (as Python numbers/lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"object of type {type(value).__name__} is not JSON serialisable")


def _metadata_json(metadata: Any) -> str:
    """``metadata`` (a mapping or None) as JSON object text; errors name ``metadata``."""
    meta = {} if metadata is None else metadata
    if not isinstance(meta, Mapping):
        raise ValueRangeError(f"metadata: expected a dict or None, got {type(meta).__name__}")
    try:
        return json.dumps(dict(meta), default=_json_default, allow_nan=False)
    except (TypeError, ValueError, RecursionError) as exc:
        raise ValueRangeError(f"metadata: expected JSON-serialisable values: {exc}") from exc


def _check_str(value: Any, name: str) -> str:
    """A string (empty allowed) that SQLite can store as TEXT."""
    if not isinstance(value, str):
        raise ValueRangeError(f"{name}: expected a string, got {value!r}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:  # lone surrogates cannot be stored as TEXT
        raise ValueRangeError(f"{name}: expected valid unicode text, got {value!r}") from exc
    return value


def _check_text(value: Any, name: str) -> str:
    """A non-empty string that SQLite can store as TEXT."""
    if not isinstance(value, str) or not value:
        raise ValueRangeError(f"{name}: expected a non-empty string, got {value!r}")
    return _check_str(value, name)


def _check_rating(value: Any, name: str = "rating") -> float:
    """A rating as a finite float with ``|value| <= MAX_ABS`` (1e100): the reward model
    refuses larger ones, so a store holding one could never be resumed."""
    out = check_finite_scalar(value, name)
    if abs(out) > MAX_ABS:
        raise ValueRangeError(f"{name}: expected |rating| <= {MAX_ABS:.3g}, got {out:.6g}")
    return out


def _check_rating_range(
    rating_range: Any, name: str = "rating_range"
) -> tuple[float, float] | None:
    """An optional ``(low, high)`` rating range, ``low < high``, both bounds finite with
    ``|bound| <= MAX_ABS`` (a rating beyond it would be stored, then refused by the
    reward model)."""
    checked = check_range(rating_range, name)
    if checked is not None:
        low, high = checked
        if max(abs(low), abs(high)) > MAX_ABS:
            raise ValueRangeError(
                f"{name}: expected bounds with |value| <= {MAX_ABS:.3g} (the largest "
                f"|rating| the reward model takes), got ({low:g}, {high:g})"
            )
    return checked


def _check_rater_name(value: Any, name: str = "name") -> str:
    """A rater's name: non-blank text of at most :data:`MAX_RATER_NAME` characters,
    without control characters."""
    _check_text(value, name)
    if not value.strip():
        raise ValueRangeError(f"{name}: expected a non-blank name, got {value!r}")
    if len(value) > MAX_RATER_NAME:
        raise ValueRangeError(
            f"{name}: expected at most {MAX_RATER_NAME} characters, got {len(value)}"
        )
    if any(unicodedata.category(c) == "Cc" for c in value):
        raise ValueRangeError(f"{name}: expected no control characters, got {value!r}")
    return value


# ------------------------------------------------------------------ parsing stored rows


class _CorruptRow(Exception):
    """A stored value that does not parse; :class:`~arl_wrappers.store.RatingStore`
    names the row."""


def _parse_outcome(text: Any, dim: Any, what: str = "outcome") -> np.ndarray:
    """The stored outcome JSON ``text`` as a finite ``(dim,)`` float64 vector."""
    if not (is_int(dim) and dim >= 1):
        raise _CorruptRow(f"outcome_dim is {dim!r}, expected an int >= 1")
    if not isinstance(text, str):
        raise _CorruptRow(f"{what} is a {type(text).__name__}, expected JSON text")
    try:
        values = json.loads(text)
    except ValueError as exc:
        raise _CorruptRow(f"{what} is not valid JSON ({exc})") from None
    if not isinstance(values, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in values
    ):
        raise _CorruptRow(f"{what} is {text[:80]!r}, expected a JSON list of numbers")
    if len(values) != dim:
        raise _CorruptRow(f"{what} has {len(values)} entries but outcome_dim is {dim}")
    try:
        vec = np.array(values, dtype=np.float64)
    except OverflowError:
        raise _CorruptRow(f"{what} has entries too large for a float") from None
    if not np.all(np.isfinite(vec)):
        raise _CorruptRow(f"{what} {text[:80]!r} has NaN/inf entries")
    return vec


def _parse_steps(
    key: Any, n_steps: Any, dim: Any, data: Any, what: str = "steps"
) -> np.ndarray | None:
    """A stored steps row as a finite ``(n_steps, dim)`` float64 array (``key`` None:
    a LEFT JOIN found no row, the record has no steps)."""
    if key is None:
        return None
    for part, value in (("n_steps", n_steps), ("dim", dim)):
        if not (is_int(value) and value >= 1):
            raise _CorruptRow(f"{what} {part} is {value!r}, expected an int >= 1")
    if not isinstance(data, bytes):
        raise _CorruptRow(f"{what} data is a {type(data).__name__}, expected a BLOB")
    want = n_steps * dim * _STEPS_DTYPE.itemsize
    if len(data) != want:
        raise _CorruptRow(
            f"{what} data has {len(data)} bytes, expected {want} for n_steps {n_steps} x "
            f"dim {dim} float64 values"
        )
    arr = np.frombuffer(data, dtype=_STEPS_DTYPE).astype(np.float64).reshape(n_steps, dim)
    if not np.all(np.isfinite(arr)):
        raise _CorruptRow(f"{what} data has NaN/inf entries")
    return arr


def _parse_number(value: Any, what: str) -> float:
    """A stored REAL column (``rating``, ``time``) as a finite float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _CorruptRow(f"{what} is {value!r}, expected a number")
    out = float(value)
    if not math.isfinite(out):
        raise _CorruptRow(f"{what} is {out}, expected a finite number")
    return out


def _parse_label(value: Any) -> float:
    """A stored comparison label: 0.0, 0.5 or 1.0."""
    out = _parse_number(value, "label")
    if out not in (0.0, 0.5, 1.0):
        raise _CorruptRow(f"label is {out!r}, expected 0.0, 0.5 or 1.0")
    return out


def _parse_text(value: Any, what: str, allow_empty: bool = False) -> str:
    if not isinstance(value, str) or not (value or allow_empty):
        want = "a string" if allow_empty else "a non-empty string"
        raise _CorruptRow(f"{what} is {value!r}, expected {want}")
    return value


def _parse_metadata(text: Any) -> dict[str, Any]:
    if not isinstance(text, str):
        raise _CorruptRow(f"metadata is a {type(text).__name__}, expected JSON text")
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise _CorruptRow(f"metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise _CorruptRow(f"metadata is {text[:80]!r}, expected a JSON object")
    return meta
