"""Durable storage of ratings: one SQLite row per rating, committed before use.

Ratings are precious human effort, so :meth:`RatingStore.add` validates a rating,
INSERTs it and COMMITs the transaction before it returns; only then may the caller
feed the rating to the reward model. The database runs in WAL journal mode with
``synchronous=FULL``, so every commit is fsync'ed to the write-ahead log: a rating
whose ``add`` returned survives the writing process being killed (``SIGKILL``) and,
on ordinary local disks, a power cut.

One file can hold several *runs* (a ``run_id`` column), so ratings gathered on one
task can be reloaded to resume a run or reused to warm-start another.

Schema (version 1, kept in ``PRAGMA user_version``; the file is tagged with
``PRAGMA application_id``)::

    ratings(id          INTEGER PRIMARY KEY AUTOINCREMENT,
            run_id      TEXT    NOT NULL,
            episode_id  TEXT    NOT NULL,
            outcome     TEXT    NOT NULL,   -- JSON list of d floats
            outcome_dim INTEGER NOT NULL,   -- d
            rating      REAL    NOT NULL,
            rater       TEXT    NOT NULL,
            time        REAL    NOT NULL,   -- unix seconds
            metadata    TEXT    NOT NULL)   -- JSON object

Example:
    >>> from arl_wrappers.store import RatingStore
    >>> with RatingStore(":memory:", run_id="demo") as store:
    ...     rec = store.add([0.1, -0.3], 42.0, episode_id="it0-3", rater="alice")
    ...     outcomes, ratings = store.load()
    >>> outcomes.shape, ratings.tolist()
    ((1, 2), [42.0])
"""

from __future__ import annotations

import csv
import json
import os
import sqlite3
import threading
import time as _time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from arl_wrappers._validation import as_vector, check_finite_scalar, check_range
from arl_wrappers.episode import Episode
from arl_wrappers.errors import (
    ConfigurationError,
    RatingRangeError,
    ShapeError,
    StoreError,
    ValueRangeError,
)

__all__ = ["SCHEMA_VERSION", "RatingRecord", "RatingStore"]

#: Version of the on-disk schema this module writes (``PRAGMA user_version``).
SCHEMA_VERSION = 1

#: ``PRAGMA application_id`` of a rating store: the bytes ``b"ARLs"``.
APPLICATION_ID = 0x41524C73

#: Seconds a writer waits for another connection's lock before failing.
BUSY_TIMEOUT_S = 30.0

_ALL_RUNS = "all"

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


def _create_v1(conn: sqlite3.Connection) -> None:
    for statement in _SCHEMA_V1.split(";"):
        if statement.strip():
            conn.execute(statement)


# MIGRATIONS[v] upgrades a database at schema version v to v + 1. Version 0 is an
# empty file. A future schema adds its step here; files are upgraded on open.
_MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {0: _create_v1}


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
    """

    id: int
    run_id: str
    episode_id: str
    outcome: np.ndarray
    rating: float
    rater: str
    time: float
    metadata: dict[str, Any] = field(default_factory=dict)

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
        )

    __hash__ = None  # type: ignore[assignment]  # mutable metadata: not hashable


def _json_default(value: Any) -> Any:
    """Let numpy scalars and arrays through ``json.dumps`` (as Python numbers/lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"object of type {type(value).__name__} is not JSON serialisable")


def _check_text(value: Any, name: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueRangeError(f"{name}: expected a non-empty string, got {value!r}")
    return value


class RatingStore:
    """An SQLite file of ratings, written durably before any rating is used.

    Args:
        path: database file (``str`` or ``os.PathLike``), created if missing, or
            ``":memory:"`` for a throw-away in-memory store (not durable; its
            journal mode is ``memory``, not WAL).
        run_id: the run this store writes to and, by default, reads from. Must be a
            non-empty string other than ``"all"`` (reserved for "every run").
        rating_range: optional ``(low, high)``; :meth:`add` rejects ratings outside
            ``[low, high]`` with :class:`~arl_wrappers.errors.RatingRangeError`.
        outcome_dim: optional d declared up front. Without it, d is fixed by the
            first rating of the run; with it, mismatching outcomes are rejected even
            in an empty run and :meth:`load` of an empty run gives shape ``(0, d)``.

    Raises:
        StoreError: (naming ``path``) the path is not a str/PathLike, cannot be
            opened, is not an SQLite file, is an SQLite file of another application,
            or has a schema version newer than :data:`SCHEMA_VERSION`.

    Thread safety: the store holds **one** connection opened with
    ``check_same_thread=False``; every public method holds a ``threading.RLock`` for
    its whole duration, so a store may be shared between threads (a web UI server
    thread and the trainer). Several processes may open the same file: SQLite's file
    locks serialise them, writers wait up to :data:`BUSY_TIMEOUT_S` seconds, and each
    :meth:`add` runs in a ``BEGIN IMMEDIATE`` transaction so its dimension check and
    INSERT are atomic. WAL needs a local file system (not NFS/SMB).

    A rating is stored once per :meth:`add`; the same episode may be rated more than
    once (by several raters, or again later), so ``episode_id`` is not unique.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        run_id: str = "default",
        rating_range: Sequence[float] | None = None,
        *,
        outcome_dim: int | None = None,
    ) -> None:
        if not isinstance(path, str | os.PathLike):
            raise StoreError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
        self.run_id = _check_text(run_id, "run_id")
        if run_id == _ALL_RUNS:
            raise ValueRangeError(f"run_id: {_ALL_RUNS!r} is reserved for 'every run'")
        self.rating_range: tuple[float, float] | None = check_range(rating_range, "rating_range")
        if outcome_dim is not None and (
            isinstance(outcome_dim, bool)
            or not isinstance(outcome_dim, int | np.integer)
            or outcome_dim < 1
        ):
            raise ValueRangeError(f"outcome_dim: expected an int >= 1, got {outcome_dim!r}")
        self._declared_dim = None if outcome_dim is None else int(outcome_dim)
        self._in_memory = isinstance(path, str) and path == ":memory:"
        self.path: Path | str = ":memory:" if self._in_memory else Path(path)
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = None
        try:
            self._conn = sqlite3.connect(
                str(self.path),
                timeout=BUSY_TIMEOUT_S,
                isolation_level=None,  # autocommit; transactions are explicit below
                check_same_thread=False,
            )
            self._setup(self._conn)
        except sqlite3.Error as exc:
            self._abandon()
            raise StoreError(f"path: cannot open rating store {str(self.path)!r}: {exc}") from exc
        except StoreError:
            self._abandon()
            raise

    # ------------------------------------------------------------------ opening

    def _abandon(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _setup(self, conn: sqlite3.Connection) -> None:
        # Reading the header first makes a non-SQLite file fail here ("file is not a
        # database"), before anything is written to it.
        app_id = conn.execute("PRAGMA application_id").fetchone()[0]
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        n_tables = conn.execute(
            "SELECT count(*) FROM sqlite_master WHERE type = 'table'"
        ).fetchone()[0]
        where = f"{str(self.path)!r}"
        if app_id not in (0, APPLICATION_ID) or (app_id == 0 and n_tables > 0):
            raise StoreError(
                f"path: {where} is an SQLite database but not an arl_wrappers rating store"
            )
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"path: {where} has rating-store schema version {version}, newer than "
                f"the version {SCHEMA_VERSION} this arl_wrappers understands; upgrade "
                "arl_wrappers to read it"
            )
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if not self._in_memory and str(mode).lower() != "wal":
            warnings.warn(
                f"path: WAL journal mode is not available for {where} (got {mode!r}); "
                "ratings are still committed with synchronous=FULL",
                RuntimeWarning,
                stacklevel=3,
            )
        conn.execute("PRAGMA synchronous = FULL")
        if version < SCHEMA_VERSION:
            conn.execute("BEGIN IMMEDIATE")
            try:
                # Re-read under the write lock: another process may have migrated.
                version = conn.execute("PRAGMA user_version").fetchone()[0]
                while version < SCHEMA_VERSION:
                    _MIGRATIONS[version](conn)
                    version += 1
                conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise

    # ------------------------------------------------------------------ plumbing

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"path: the rating store {str(self.path)!r} is closed")
        return self._conn

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            try:
                return self._connection().execute(sql, params).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot read {str(self.path)!r}: {exc}") from exc

    def _run_filter(self, run_id: str | None) -> tuple[str, tuple[Any, ...]]:
        """SQL WHERE clause and parameters selecting ``run_id`` (None: this run)."""
        if run_id is None:
            return "WHERE run_id = ?", (self.run_id,)
        _check_text(run_id, "run_id")
        if run_id == _ALL_RUNS:
            return "", ()
        return "WHERE run_id = ?", (run_id,)

    def close(self) -> None:
        """Close the connection (idempotent). Later calls raise :class:`StoreError`."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called."""
        return self._conn is None

    def __enter__(self) -> RatingStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"{len(self)} ratings"
        return f"RatingStore({str(self.path)!r}, run_id={self.run_id!r}, {state})"

    @property
    def journal_mode(self) -> str:
        """The connection's journal mode: ``"wal"`` for files, ``"memory"`` in memory."""
        return str(self._query("PRAGMA journal_mode")[0][0]).lower()

    @property
    def synchronous(self) -> str:
        """The connection's ``synchronous`` setting by name (``"FULL"``)."""
        level = int(self._query("PRAGMA synchronous")[0][0])
        return {0: "OFF", 1: "NORMAL", 2: "FULL", 3: "EXTRA"}.get(level, str(level))

    @property
    def outcome_dim(self) -> int | None:
        """d of this run: the declared ``outcome_dim``, else that of its first rating,
        else None (empty run)."""
        if self._declared_dim is not None:
            return self._declared_dim
        rows = self._query(
            "SELECT outcome_dim FROM ratings WHERE run_id = ? ORDER BY id LIMIT 1",
            (self.run_id,),
        )
        return int(rows[0][0]) if rows else None

    # ------------------------------------------------------------------ writing

    def add(
        self,
        outcome: Any,
        rating: float,
        *,
        episode_id: str,
        rater: str = "unknown",
        metadata: Mapping[str, Any] | None = None,
        time: float | None = None,
    ) -> RatingRecord:
        """Validate one rating, store it durably, and return the stored record.

        The row is INSERTed and COMMITted (fsync'ed) before this returns, so a
        returned rating survives a crash of the process.

        Args:
            outcome: ``(d,)`` finite outcome vector of the rated episode; d must
                match the run's earlier ratings (and the declared ``outcome_dim``).
            rating: finite rating, inside ``rating_range`` when one is set.
            episode_id: non-empty id of the rated episode.
            rater: non-empty name of who rated it.
            metadata: optional JSON-serialisable mapping (numpy scalars/arrays are
                converted to Python numbers/lists; NaN/inf are rejected).
            time: unix seconds; defaults to now.

        Returns:
            The :class:`RatingRecord` as stored, with its row ``id``.

        Raises:
            ValueRangeError: non-finite/empty ``outcome``, non-finite ``rating`` or
                ``time``, empty ``episode_id``/``rater``, bad ``metadata``.
            RatingRangeError: ``rating`` outside ``rating_range``.
            ShapeError: ``outcome`` not 1-D or of another d than the run's.
            StoreError: the database cannot be written.
        """
        vec = as_vector(outcome, "outcome")
        value = check_finite_scalar(rating, "rating")
        if self.rating_range is not None:
            low, high = self.rating_range
            if not low <= value <= high:
                raise RatingRangeError(f"rating: expected a value in [{low}, {high}], got {value}")
        episode_id = _check_text(episode_id, "episode_id")
        rater = _check_text(rater, "rater")
        stamp = _time.time() if time is None else check_finite_scalar(time, "time")
        meta = {} if metadata is None else metadata
        if not isinstance(meta, Mapping):
            raise ValueRangeError(f"metadata: expected a dict or None, got {type(meta).__name__}")
        try:
            meta_json = json.dumps(dict(meta), default=_json_default, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueRangeError(f"metadata: expected JSON-serialisable values: {exc}") from exc
        dim = int(vec.shape[0])
        if self._declared_dim is not None and dim != self._declared_dim:
            raise ShapeError(
                f"outcome: expected {self._declared_dim} entries (the store's outcome_dim), "
                f"got {dim}"
            )
        outcome_json = json.dumps(vec.tolist())
        with self._lock:
            conn = self._connection()
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    row = conn.execute(
                        "SELECT outcome_dim FROM ratings WHERE run_id = ? ORDER BY id LIMIT 1",
                        (self.run_id,),
                    ).fetchone()
                    if row is not None and int(row[0]) != dim:
                        raise ShapeError(
                            f"outcome: expected {row[0]} entries (the outcome_dim of run "
                            f"{self.run_id!r}), got {dim}"
                        )
                    cur = conn.execute(
                        "INSERT INTO ratings (run_id, episode_id, outcome, outcome_dim, "
                        "rating, rater, time, metadata) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            self.run_id,
                            episode_id,
                            outcome_json,
                            dim,
                            value,
                            rater,
                            stamp,
                            meta_json,
                        ),
                    )
                    row_id = cur.lastrowid
                    conn.execute("COMMIT")
                except BaseException:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot write to {str(self.path)!r}: {exc}") from exc
        out = vec.copy()
        out.setflags(write=False)
        return RatingRecord(
            id=int(row_id),  # type: ignore[arg-type]
            run_id=self.run_id,
            episode_id=episode_id,
            outcome=out,
            rating=value,
            rater=rater,
            time=stamp,
            metadata=json.loads(meta_json),
        )

    def add_episode(
        self,
        episode: Episode,
        rating: float,
        *,
        rater: str = "unknown",
        metadata: Mapping[str, Any] | None = None,
        time: float | None = None,
    ) -> RatingRecord:
        """Store a rating of an :class:`~arl_wrappers.Episode` (see :meth:`add`).

        Its ``outcome`` and ``episode_id`` are used; when the episode's
        ``true_return`` is known it is added to the metadata as ``"true_return"``
        (unless ``metadata`` already has that key), for later analysis of the
        ratings against the env's own return.
        """
        if not isinstance(episode, Episode):
            raise ConfigurationError(
                f"episode: expected an arl_wrappers.Episode, got {type(episode).__name__}"
            )
        meta = dict(metadata) if metadata is not None else {}
        if episode.true_return is not None:
            meta.setdefault("true_return", float(episode.true_return))
        return self.add(
            episode.outcome,
            rating,
            episode_id=str(episode.episode_id),
            rater=rater,
            metadata=meta,
            time=time,
        )

    # ------------------------------------------------------------------ reading

    def _iter_rows(self, run_id: str | None) -> Iterator[tuple[Any, ...]]:
        where, params = self._run_filter(run_id)
        yield from self._query(
            "SELECT id, run_id, episode_id, outcome, rating, rater, time, metadata "
            f"FROM ratings {where} ORDER BY id",
            params,
        )

    def records(self, run_id: str | None = None) -> list[RatingRecord]:
        """All stored ratings of a run, in insertion order.

        Args:
            run_id: None for this store's run, a run id, or ``"all"`` for every run.
        """
        out = []
        for row_id, run, ep_id, outcome_json, rating, rater, stamp, meta_json in self._iter_rows(
            run_id
        ):
            vec = np.asarray(json.loads(outcome_json), dtype=np.float64)
            vec.setflags(write=False)
            out.append(
                RatingRecord(
                    id=int(row_id),
                    run_id=run,
                    episode_id=ep_id,
                    outcome=vec,
                    rating=float(rating),
                    rater=rater,
                    time=float(stamp),
                    metadata=json.loads(meta_json),
                )
            )
        return out

    def load(self, run_id: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Outcomes and ratings of a run, ready for ``GPRewardModel.add``.

        Args:
            run_id: None for this store's run, a run id, or ``"all"`` (every run; all
                must share one d).

        Returns:
            ``(outcomes, ratings)``: float64 arrays of shape ``(m, d)`` and ``(m,)`` in
            insertion order. An empty selection gives ``(0, d)`` and ``(0,)`` when d
            is known (declared ``outcome_dim`` for this run), else ``(0, 0)``.

        Raises:
            ShapeError: ``run_id="all"`` over runs of different d.
        """
        where, params = self._run_filter(run_id)
        rows = self._query(
            f"SELECT outcome, outcome_dim, rating FROM ratings {where} ORDER BY id", params
        )
        if not rows:
            dim = self._declared_dim if run_id in (None, self.run_id) else None
            return np.zeros((0, dim or 0)), np.zeros(0)
        dims = {int(r[1]) for r in rows}
        if len(dims) > 1:
            raise ShapeError(
                f"run_id: the selected runs have different outcome dims {sorted(dims)}; "
                "load one run at a time"
            )
        outcomes = np.array([json.loads(r[0]) for r in rows], dtype=np.float64)
        ratings = np.array([r[2] for r in rows], dtype=np.float64)
        return outcomes.reshape(len(rows), dims.pop()), ratings

    def episode_ids(self, run_id: str | None = None) -> set[str]:
        """Ids of the rated episodes of a run (None: this run; ``"all"``: every run)."""
        where, params = self._run_filter(run_id)
        return {
            r[0] for r in self._query(f"SELECT DISTINCT episode_id FROM ratings {where}", params)
        }

    def runs(self) -> list[str]:
        """Run ids present in the file, ordered by their first rating."""
        rows = self._query("SELECT run_id FROM ratings GROUP BY run_id ORDER BY MIN(id)")
        return [r[0] for r in rows]

    def __bool__(self) -> bool:
        """Always True, so an empty store is not falsy in ``store or default``."""
        return True

    def __len__(self) -> int:
        """Number of ratings of this store's run."""
        return int(
            self._query("SELECT count(*) FROM ratings WHERE run_id = ?", (self.run_id,))[0][0]
        )

    def export_csv(self, path: str | os.PathLike[str], run_id: str | None = None) -> int:
        """Write a run's ratings to a CSV file (overwritten), one row per rating.

        Columns: ``id, run_id, episode_id, rating, rater, time, o_0 .. o_{d-1},
        metadata`` (``time`` in unix seconds, ``metadata`` as a JSON object). Floats
        are written with ``repr`` so they read back exactly. With ``run_id="all"``
        over runs of different d there are ``max d`` outcome columns and shorter
        outcomes leave the extra cells empty.

        Args:
            path: CSV file to write.
            run_id: None for this store's run, a run id, or ``"all"``.

        Returns:
            The number of ratings written.

        Raises:
            StoreError: (naming ``path``) the file cannot be written.
        """
        if not isinstance(path, str | os.PathLike):
            raise StoreError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
        records = self.records(run_id)
        dim = max((r.outcome_dim for r in records), default=self.outcome_dim or 0)
        header = ["id", "run_id", "episode_id", "rating", "rater", "time"]
        header += [f"o_{i}" for i in range(dim)] + ["metadata"]
        try:
            with open(path, "w", newline="", encoding="utf-8") as fh:
                writer = csv.writer(fh)
                writer.writerow(header)
                for r in records:
                    cells: list[Any] = [
                        r.id,
                        r.run_id,
                        r.episode_id,
                        repr(r.rating),
                        r.rater,
                        repr(r.time),
                    ]
                    cells += [repr(float(x)) for x in r.outcome]
                    cells += [""] * (dim - r.outcome_dim)
                    cells.append(json.dumps(r.metadata))
                    writer.writerow(cells)
        except OSError as exc:
            raise StoreError(f"path: cannot write CSV file {os.fspath(path)!r}: {exc}") from exc
        return len(records)
