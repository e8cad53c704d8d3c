"""Durable storage of ratings and comparisons: one SQLite row each, committed before use.

Rationale and details: docs/store.md (durability, runs, schema, older files).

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
import io
import json
import os
import secrets
import sqlite3
import threading
import time as _time
import warnings
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from arl_wrappers._atomic import atomic_open, check_folder
from arl_wrappers._validation import (
    MAX_ABS,
    as_vector,
    check_finite_scalar,
    check_flag,
    check_max_abs,
    is_int,
)
from arl_wrappers.episode import Episode, as_steps
from arl_wrappers.errors import (
    ConfigurationError,
    RatingRangeError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.store_comparisons import ComparisonsMixin
from arl_wrappers.store_records import (
    _ADDITIVE_TABLES,
    _COLUMNS_V1,
    _STEPS_DTYPE,
    APPLICATION_ID,
    SCHEMA_VERSION,
    ComparisonRecord,
    RatingRecord,
    _check_rater_name,
    _check_rating,
    _check_rating_range,
    _check_text,
    _CorruptRow,
    _create_table,
    _create_v1,
    _has_table,
    _immediate,
    _is_read_only,
    _metadata_json,
    _parse_metadata,
    _parse_number,
    _parse_outcome,
    _parse_steps,
    _parse_text,
)

__all__ = [
    "APPLICATION_ID",
    "SCHEMA_VERSION",
    "ComparisonRecord",
    "RatingRecord",
    "RatingStore",
]

#: Seconds a writer waits for another connection's lock before failing.
BUSY_TIMEOUT_S = 30.0

_ALL_RUNS = "all"

# MIGRATIONS[v] upgrades a database at schema version v to v + 1. Version 0 is an
# empty file. A future schema adds its step here; files are upgraded on open.
_MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {0: _create_v1}


#: SQLite's files beside a database file
_SIDE_FILES = ("-wal", "-shm", "-journal")


def _looks_foreign(app_id: int, n_tables: int) -> bool:
    """Whether a file's header marks it as another application's SQLite database."""
    return app_id not in (0, APPLICATION_ID) or (app_id == 0 and n_tables > 0)


def _read_header(conn: sqlite3.Connection) -> tuple[int, int, int]:
    """``(application_id, user_version, number of tables)`` read in one transaction.

    Another process creating the store commits its tables and its application_id in
    one transaction; reading them in one snapshot too means a new store is never
    seen with its tables but without its application_id (and refused as foreign).
    """
    conn.execute("BEGIN")
    try:
        # The first SELECT starts the read transaction (and reads the header: a
        # non-SQLite file fails here, before anything is written to it).
        n_tables = conn.execute(
            "SELECT count(*) FROM sqlite_master WHERE type = 'table'"
        ).fetchone()[0]
        app_id = conn.execute("PRAGMA application_id").fetchone()[0]
        version = conn.execute("PRAGMA user_version").fetchone()[0]
    finally:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
    return int(app_id), int(version), int(n_tables)


def _set_wal(conn: sqlite3.Connection) -> str | None:
    """Switch ``conn`` to WAL and return the journal mode SQLite reports; None for a
    file that cannot be written (it keeps its journal mode, and reads).

    SQLite takes the exclusive lock of a rollback-to-WAL switch without calling the
    busy handler, so a process opening a brand-new file while another one reads it
    gets "database is locked" at once; retry for up to :data:`BUSY_TIMEOUT_S`.
    """
    deadline = _time.monotonic() + BUSY_TIMEOUT_S
    while True:
        try:
            return str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0])
        except sqlite3.OperationalError as exc:
            if _is_read_only(exc):  # e.g. a read-only snapshot made by VACUUM INTO
                return None
            busy = "locked" in str(exc) or "busy" in str(exc)
            if not busy or _time.monotonic() >= deadline:
                raise
            _time.sleep(0.01)


class RatingStore(ComparisonsMixin):
    """An SQLite file of ratings (and comparisons, raters), written durably before
    any answer is used.

    Args:
        path: database file (``str`` or ``os.PathLike``), created if missing, or
            ``":memory:"`` for a throw-away in-memory store (not durable; its
            journal mode is ``memory``, not WAL).
        run_id: the run this store writes to and, by default, reads from. Must be a
            non-empty string other than ``"all"`` (reserved for "every run").
        rating_range: optional ``(low, high)``, ``low < high``, each within ±1e100
            (``MAX_ABS``); :meth:`add` rejects ratings outside ``[low, high]`` with
            :class:`~arl_wrappers.errors.RatingRangeError`.
        outcome_dim: optional d declared up front. Without it, d is fixed by the
            first rating or comparison of the run; with it, mismatching outcomes are rejected even
            in an empty run and :meth:`load` of an empty run gives shape ``(0, d)``.

    Raises:
        StoreError: (naming ``path``) the path is not a str/PathLike, cannot be
            opened, is not an SQLite file, is an SQLite file of another application,
            has a schema version newer than :data:`SCHEMA_VERSION`, or is tagged as a
            rating store but one of its tables (``ratings``, ``steps``, ...) lacks or
            changes columns. A file without an additive table gains it (see
            docs/store.md).
        ShapeError: (naming ``outcome_dim``) the declared ``outcome_dim`` differs
            from the d of the ratings (or comparisons) already stored in the run.

    Opening does not check that the file is writable (a read-only file can still be
    read and exported); :meth:`check_writable` does, and the learner calls it.

    Thread safety: the store holds **one** connection opened with
    ``check_same_thread=False``; every public method holds a ``threading.RLock`` for
    its whole duration, so a store may be shared between threads (a web UI server
    thread and the trainer). Several processes may open the same file: SQLite's file
    locks serialise them, writers wait up to :data:`BUSY_TIMEOUT_S` seconds, and each
    :meth:`add` (:meth:`add_comparison`, :meth:`add_rater`) runs in a ``BEGIN
    IMMEDIATE`` transaction so its dimension check and INSERT are atomic. WAL needs a
    local file system (not NFS/SMB).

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
        self.rating_range: tuple[float, float] | None = _check_rating_range(rating_range)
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
        #: the additive tables the file has (fewer: a read-only older file)
        self._tables: frozenset[str] = frozenset()
        self._read_only_file = False  # set on open: the file refused the switch to WAL
        if isinstance(self.path, Path):  # SQLite would say "unable to open database file"
            check_folder(self.path, "path", writable=False)
        try:
            self._conn = sqlite3.connect(
                str(self.path),
                timeout=BUSY_TIMEOUT_S,
                isolation_level=None,  # autocommit; transactions are explicit below
                check_same_thread=False,
            )
            self._setup(self._conn)
            self._check_declared_dim()
        except sqlite3.Error as exc:
            self._abandon()
            why = str(exc)
            folder = self.path.parent if isinstance(self.path, Path) else None
            if folder is not None and _is_read_only(exc) and not os.access(folder, os.W_OK):
                why = (
                    f"its folder {str(folder)!r} is not writable, and SQLite must create "
                    "the -wal and -shm files beside a store to read it; copy the store "
                    f"into a writable folder ({exc})"
                )
            raise StoreError(f"path: cannot open rating store {str(self.path)!r}: {why}") from exc
        except (StoreError, ShapeError):
            self._abandon()
            raise

    # ------------------------------------------------------------------ opening

    def _abandon(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _setup(self, conn: sqlite3.Connection) -> None:
        # Reading the header first makes a non-SQLite file fail here ("file is not a
        # database"), before anything is written to it; in one transaction, so that
        # another process creating the store is seen before or after, not halfway.
        app_id, version, n_tables = _read_header(conn)
        where = f"{str(self.path)!r}"
        if _looks_foreign(app_id, n_tables):
            raise StoreError(
                f"path: {where} is an SQLite database but not an arl_wrappers rating store"
            )
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"path: {where} has rating-store schema version {version}, newer than "
                f"the version {SCHEMA_VERSION} this arl_wrappers understands; upgrade "
                "arl_wrappers to read it"
            )
        mode = _set_wal(conn)
        #: the file refused the switch to WAL: it, or its folder, cannot be written
        self._read_only_file = mode is None
        if not self._in_memory and mode is not None and mode.lower() != "wal":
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
        self._check_schema(conn, "ratings", _COLUMNS_V1)
        self._tables = self._ensure_tables(conn)
        for name, _, columns in _ADDITIVE_TABLES:
            if name in self._tables:
                self._check_schema(conn, name, columns)

    def _ensure_tables(self, conn: sqlite3.Connection) -> frozenset[str]:
        """Create the additive tables (``steps``, ``comparisons``, ...) that a file
        written before them lacks, in one transaction; return the tables it has.

        A file that lacks some and cannot be written is left as it is: such a
        read-only older store still reads, without what those tables would hold.
        """
        names = [name for name, _, _ in _ADDITIVE_TABLES]
        if all(_has_table(conn, name) for name in names):
            return frozenset(names)
        try:
            conn.execute("BEGIN IMMEDIATE")
            # Re-check under the write lock: another process may have added them.
            for name in names:
                if not _has_table(conn, name):
                    _create_table(conn, name)
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            if _is_read_only(exc):
                return frozenset(name for name in names if _has_table(conn, name))
            raise
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        return frozenset(names)

    def _check_schema(
        self,
        conn: sqlite3.Connection,
        table: str,
        columns: tuple[tuple[str, str, int, int], ...],
    ) -> None:
        """Refuse a file tagged as a rating store whose ``table`` (``ratings``, ``steps``)
        is not the schema of :data:`SCHEMA_VERSION` (a hand-edited or foreign file)."""
        found = tuple(
            (str(name), str(kind).upper(), int(notnull), int(pk))
            for _, name, kind, notnull, _, pk in conn.execute(f"PRAGMA table_info({table})")
        )
        if found == columns:
            return
        where = f"{str(self.path)!r}"
        if not found:
            raise StoreError(
                f"path: {where} is tagged as a rating store (schema version "
                f"{SCHEMA_VERSION}) but has no {table!r} table"
            )
        want = {c[0]: c for c in columns}
        have = {c[0]: c for c in found}
        missing = [n for n in want if n not in have]
        extra = [n for n in have if n not in want]
        changed = [n for n in want if n in have and have[n] != want[n]]
        raise StoreError(
            f"path: {where} is tagged as a rating store but its {table!r} table does not "
            f"match schema version {SCHEMA_VERSION}: missing columns {missing}, unexpected "
            f"columns {extra}, columns of another type/constraint {changed}"
        )

    def _check_declared_dim(self) -> None:
        """A declared ``outcome_dim`` must agree with the answers already in the run."""
        if self._declared_dim is None:
            return
        stored = self._stored_dim()
        if stored is not None and stored != self._declared_dim:
            raise ShapeError(
                f"outcome_dim: declared {self._declared_dim}, but run {self.run_id!r} in "
                f"{str(self.path)!r} already holds outcomes of {stored} entries"
            )

    @staticmethod
    def check_metadata(metadata: Any) -> None:
        """Apply the check :meth:`add` (:meth:`add_comparison`, ...) applies to
        ``metadata`` without storing anything: a mapping (or None) of JSON values.

        Raises:
            ValueRangeError: (naming ``metadata``) not a mapping, or a value JSON
                cannot hold (NaN or infinity, a ``Path``, an object).
        """
        _metadata_json(metadata)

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

    def _run_filter(
        self, run_id: str | None, column: str = "run_id"
    ) -> tuple[str, tuple[Any, ...]]:
        """SQL WHERE clause and parameters selecting ``run_id`` (None: this run)."""
        if run_id is None:
            return f"WHERE {column} = ?", (self.run_id,)
        _check_text(run_id, "run_id")
        if run_id == _ALL_RUNS:
            return "", ()
        return f"WHERE {column} = ?", (run_id,)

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
        else that of its first comparison, else None (empty run)."""
        if self._declared_dim is not None:
            return self._declared_dim
        return self._stored_dim()

    def _first_row(
        self, conn: sqlite3.Connection | None, sql: str, run_id: str | None = None
    ) -> tuple[Any, ...] | None:
        """The first row of ``sql`` (one ``?``: ``run_id``, default this run's) on
        ``conn`` or via ``_query``."""
        args = (self.run_id if run_id is None else run_id,)
        rows = self._query(sql, args) if conn is None else conn.execute(sql, args).fetchall()
        return rows[0] if rows else None

    def _stored_dim(
        self, conn: sqlite3.Connection | None = None, run_id: str | None = None
    ) -> int | None:
        """d of the run's (default this run's) first rating, else of its first
        comparison (None: neither). :meth:`add` and :meth:`add_comparison` keep the two
        equal.
        """
        row = self._first_row(
            conn,
            "SELECT id, episode_id, outcome_dim FROM ratings WHERE run_id = ? ORDER BY id LIMIT 1",
            run_id,
        )
        if row is None and "comparisons" in self._tables:
            row = self._first_row(
                conn,
                "SELECT id, episode_a, outcome_dim, episode_b FROM comparisons WHERE run_id = ? "
                "ORDER BY id LIMIT 1",
                run_id,
            )
        return self._checked_dim(row, "outcome_dim")

    @property
    def step_dim(self) -> int | None:
        """p of this run's stored step features (that of its first rating with steps,
        else of its first comparison with steps; :meth:`add` and :meth:`add_comparison`
        refuse others), else None (no answer of the run has steps)."""
        with self._lock:
            conn = self._connection()
            try:
                return self._stored_step_dim(conn)
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot read {str(self.path)!r}: {exc}") from exc

    def _stored_step_dim(self, conn: sqlite3.Connection) -> int | None:
        """p of the first stored step features of this run's ratings, else of its
        comparisons (None: none yet)."""
        row = None
        if "steps" in self._tables:
            row = self._first_row(
                conn,
                "SELECT r.id, r.episode_id, s.dim FROM ratings r JOIN steps s "
                "ON s.rating_id = r.id WHERE r.run_id = ? ORDER BY r.id LIMIT 1",
            )
        if row is None and {"comparisons", "comparison_steps"} <= self._tables:
            row = self._first_row(
                conn,
                "SELECT c.id, c.episode_a, s.dim, c.episode_b FROM comparisons c JOIN "
                "comparison_steps s ON s.comparison_id = c.id WHERE c.run_id = ? "
                "ORDER BY c.id, s.side LIMIT 1",
            )
        return self._checked_dim(row, "steps dim")

    def _checked_dim(self, row: tuple[Any, ...] | None, what: str) -> int | None:
        """The dimension in ``row[2]`` of a first rating row ``(id, episode_id, dim)``
        or comparison row ``(id, episode_a, dim, episode_b)``; a bad one raises a
        StoreError naming the row."""
        if row is None:
            return None
        dim = row[2]
        if not (is_int(dim) and dim >= 1):
            why = f"{what} is {dim!r}, expected an int >= 1"
            if len(row) == 4:
                raise self._corrupt_comparison(row[0], self.run_id, row[1], row[3], why)
            raise self._corrupt(row[0], self.run_id, row[1], why)
        return dim

    def _corrupt(self, row_id: Any, run_id: Any, episode_id: Any, why: str) -> StoreError:
        return StoreError(
            f"path: {str(self.path)!r} holds a corrupt rating: row id {row_id!r} "
            f"(episode_id {episode_id!r}, run_id {run_id!r}): {why}"
        )

    def check_writable(self) -> None:
        """Raise :class:`StoreError` (naming ``path``) unless a rating can be written now.

        Opens a write transaction, touches the ``ratings`` table (and the others the
        file has) without changing them, and rolls back: a closed store, a read-only
        file or connection (e.g. a file without write permission, opened read-only by
        SQLite) or a locked database fails here instead of at the first :meth:`add`.
        Nothing is written.
        """
        with self._lock:
            conn = self._connection()
            if self._read_only_file:  # a write here would need a journal file it cannot make
                raise StoreError(
                    f"path: the rating store {str(self.path)!r} cannot be written: it refused "
                    "the switch to WAL (the file or its folder is read-only)"
                )
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    for table in ("ratings", *sorted(self._tables)):
                        conn.execute(f"DELETE FROM {table} WHERE 0")
                finally:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
            except sqlite3.Error as exc:
                raise StoreError(
                    f"path: the rating store {str(self.path)!r} cannot be written: {exc}"
                ) from exc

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
        steps: Any = None,
    ) -> RatingRecord:
        """Validate one rating, store it durably, and return the stored record.

        The row (and its step features) is INSERTed and COMMITted (fsync'ed) in one
        transaction before this returns, so a returned rating survives a crash of the
        process, and no crash leaves a rating without its steps or steps without it.

        Args:
            outcome: ``(d,)`` finite outcome vector of the rated episode, entries
                ``|value| <= MAX_ABS`` (1e100, what the reward model takes); d must
                match the run's earlier ratings (and the declared ``outcome_dim``).
            rating: finite rating with ``|rating| <= MAX_ABS``, inside
                ``rating_range`` when one is set.
            episode_id: non-empty id of the rated episode.
            rater: non-empty name of who rated it.
            metadata: optional JSON-serialisable mapping (numpy scalars/arrays are
                converted to Python numbers/lists; NaN/inf are rejected).
            time: unix seconds; defaults to now.
            steps: optional ``(T, p)`` finite per-step features of the episode (what a
                :class:`~arl_wrappers.StepRewardModel` is rated on), ``|value| <=
                MAX_ABS``, stored bit-exact as float64; p must match the run's
                earlier step features. The outcome is still stored (a step model's
                episodes carry a summary vector of one length throughout the run).

        Returns:
            The :class:`RatingRecord` as stored, with its row ``id``.

        Raises:
            ValueRangeError: non-finite/empty ``outcome``, non-finite ``rating`` or
                ``time``, ``outcome``/``rating``/``steps`` beyond ``MAX_ABS`` (a row
                the model would refuse on resume), empty ``episode_id``/``rater``, bad
                ``metadata``, non-numeric or non-finite ``steps``.
            RatingRangeError: ``rating`` outside ``rating_range``.
            ShapeError: ``outcome`` not 1-D or of another d than the run's; ``steps``
                not ``(T >= 1, p >= 1)`` or of another p than the run's.
            StoreError: the database cannot be written (or, with ``steps``, is a
                read-only file without the ``steps`` table).
        """
        vec = as_vector(outcome, "outcome", max_abs=MAX_ABS)
        value = _check_rating(rating, "rating")
        if self.rating_range is not None:
            low, high = self.rating_range
            if not low <= value <= high:
                raise RatingRangeError(f"rating: expected a value in [{low}, {high}], got {value}")
        episode_id = _check_text(episode_id, "episode_id")
        rater = _check_text(rater, "rater")
        stamp = _time.time() if time is None else check_finite_scalar(time, "time")
        meta_json = _metadata_json(metadata)
        dim = int(vec.shape[0])
        if self._declared_dim is not None and dim != self._declared_dim:
            raise ShapeError(
                f"outcome: expected {self._declared_dim} entries (the store's outcome_dim), "
                f"got {dim}"
            )
        outcome_json = json.dumps(vec.tolist())
        arr = None if steps is None else as_steps(steps, "steps")
        if arr is not None:
            check_max_abs(arr, "steps", MAX_ABS)
        blob = None if arr is None else arr.astype(_STEPS_DTYPE).tobytes()
        with self._lock:
            conn = self._connection()
            if arr is not None and "steps" not in self._tables:
                raise StoreError(
                    f"path: cannot write step features to {str(self.path)!r}: the file "
                    "predates the 'steps' table and could not be upgraded (read-only)"
                )
            try:
                with _immediate(conn):
                    stored = self._stored_dim(conn)
                    if stored is not None and stored != dim:
                        raise ShapeError(
                            f"outcome: expected {stored} entries (the outcome_dim of run "
                            f"{self.run_id!r}), got {dim}"
                        )
                    step_dim = None if arr is None else self._stored_step_dim(conn)
                    if arr is not None and step_dim is not None and step_dim != arr.shape[1]:
                        raise ShapeError(
                            f"steps: expected step features of {step_dim} entries (those "
                            f"of run {self.run_id!r}), got {arr.shape[1]}"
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
                    if arr is not None:
                        conn.execute(
                            "INSERT INTO steps (rating_id, n_steps, dim, data) VALUES (?, ?, ?, ?)",
                            (row_id, int(arr.shape[0]), int(arr.shape[1]), blob),
                        )
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot write to {str(self.path)!r}: {exc}") from exc
        out = vec.copy()
        out.setflags(write=False)
        if arr is not None:
            arr.setflags(write=False)  # as_steps made it: a copy of the caller's array
        return RatingRecord(
            id=int(row_id),  # type: ignore[arg-type]
            run_id=self.run_id,
            episode_id=episode_id,
            outcome=out,
            rating=value,
            rater=rater,
            time=stamp,
            metadata=json.loads(meta_json),
            steps=arr,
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

        Its ``outcome``, ``episode_id`` and ``steps`` (when not None: stored with the
        rating, in its transaction) are used; when the episode's ``true_return`` is
        known it is added to the metadata as ``"true_return"`` (unless ``metadata``
        already has that key), for later analysis of the ratings against the env's
        own return.
        """
        if not isinstance(episode, Episode):
            raise ConfigurationError(
                f"episode: expected an arl_wrappers.Episode, got {type(episode).__name__}"
            )
        if metadata is not None and not isinstance(metadata, Mapping):
            raise ValueRangeError(
                f"metadata: expected a dict or None, got {type(metadata).__name__}"
            )
        episode_id = _check_text(episode.episode_id, "episode: episode_id")
        meta = dict(metadata) if metadata is not None else {}
        if episode.true_return is not None:
            meta.setdefault(
                "true_return", check_finite_scalar(episode.true_return, "episode: true_return")
            )
        return self.add(
            episode.outcome,
            rating,
            episode_id=episode_id,
            rater=rater,
            metadata=meta,
            time=time,
            steps=episode.steps,
        )

    # ------------------------------------------------------------------ reading

    def _iter_rows(self, run_id: str | None, with_steps: bool = True) -> Iterator[tuple[Any, ...]]:
        """Rows of ``ratings`` with their ``steps`` row (NULLs: none or not asked for),
        one query."""
        where, params = self._run_filter(run_id, "r.run_id")
        if with_steps and "steps" in self._tables:
            steps_cols = "s.rating_id, s.n_steps, s.dim, s.data"
            join = "LEFT JOIN steps s ON s.rating_id = r.id"
        else:  # a read-only file from before the steps table
            steps_cols, join = "NULL, NULL, NULL, NULL", ""
        yield from self._query(
            "SELECT r.id, r.run_id, r.episode_id, r.outcome, r.outcome_dim, r.rating, "
            f"r.rater, r.time, r.metadata, {steps_cols} FROM ratings r {join} {where} "
            "ORDER BY r.id",
            params,
        )

    def _record(self, row: tuple[Any, ...]) -> RatingRecord:
        """Parse one stored row; a tampered value raises :class:`StoreError`."""
        row_id, run, ep_id, outcome_json, dim, rating, rater, stamp, meta_json = row[:9]
        try:
            vec = _parse_outcome(outcome_json, dim)
            steps = _parse_steps(*row[9:])
            record = RatingRecord(
                id=int(row_id),
                run_id=_parse_text(run, "run_id"),
                episode_id=_parse_text(ep_id, "episode_id"),
                outcome=vec,
                rating=_parse_number(rating, "rating"),
                rater=_parse_text(rater, "rater"),
                time=_parse_number(stamp, "time"),
                metadata=_parse_metadata(meta_json),
                steps=steps,
            )
        except _CorruptRow as exc:
            raise self._corrupt(row_id, run, ep_id, str(exc)) from None
        vec.setflags(write=False)
        if steps is not None:
            steps.setflags(write=False)
        return record

    def records(self, run_id: str | None = None, *, with_steps: bool = True) -> list[RatingRecord]:
        """All stored ratings of a run, in insertion order.

        Args:
            run_id: None for this store's run, a run id, or ``"all"`` for every run.
            with_steps: also read each rating's step features; False leaves
                ``steps`` None without reading them (listings and exports, which do
                not show them: a store of long episodes is mostly step features).

        Raises:
            StoreError: (naming ``path`` and the row's id, episode_id and run_id) a
                stored row does not parse: broken JSON, an outcome whose length is
                not its ``outcome_dim``, NaN/inf values, non-numeric ratings/times,
                step features whose byte length is not ``n_steps * dim * 8`` or
                whose ``n_steps``/``dim`` are not ints >= 1.
        """
        with_steps = check_flag(with_steps, "with_steps")
        return [self._record(row) for row in self._iter_rows(run_id, with_steps)]

    def n_ratings(self, run_id: str | None = None) -> int:
        """Number of stored ratings of a run (None: this run; ``"all"``: every run)."""
        where, params = self._run_filter(run_id)
        return int(self._query(f"SELECT count(*) FROM ratings {where}", params)[0][0])

    def load(self, run_id: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Outcomes and ratings of a run, ready for ``GPRewardModel.add``.

        Args:
            run_id: None for this store's run, a run id, or ``"all"`` (every run; all
                must share one d).

        Returns:
            ``(outcomes, ratings)``: float64 arrays of shape ``(m, d)`` and ``(m,)`` in
            insertion order. An empty selection gives ``(0, d)`` and ``(0,)`` when d
            of this run is known (declared ``outcome_dim``, or its comparisons'),
            else ``(0, 0)``.

        Raises:
            ShapeError: ``run_id="all"`` over runs of different d.
            StoreError: a stored row does not parse (see :meth:`records`).
        """
        where, params = self._run_filter(run_id)
        rows = self._query(
            "SELECT id, run_id, episode_id, outcome, outcome_dim, rating "
            f"FROM ratings {where} ORDER BY id",
            params,
        )
        if not rows:
            dim = self.outcome_dim if run_id in (None, self.run_id) else None
            return np.zeros((0, dim or 0)), np.zeros(0)
        vectors = []
        values = []
        for row_id, run, ep_id, outcome_json, dim, rating in rows:
            try:
                vectors.append(_parse_outcome(outcome_json, dim))
                values.append(_parse_number(rating, "rating"))
            except _CorruptRow as exc:
                raise self._corrupt(row_id, run, ep_id, str(exc)) from None
        dims = {v.shape[0] for v in vectors}
        if len(dims) > 1:
            raise ShapeError(
                f"run_id: the selected runs have different outcome dims {sorted(dims)}; "
                "load one run at a time"
            )
        outcomes = np.array(vectors, dtype=np.float64)
        ratings = np.array(values, dtype=np.float64)
        return outcomes.reshape(len(rows), dims.pop()), ratings

    def episode_ids(self, run_id: str | None = None) -> set[str]:
        """Ids of the rated episodes of a run (None: this run; ``"all"``: every run)."""
        where, params = self._run_filter(run_id)
        return {
            r[0] for r in self._query(f"SELECT DISTINCT episode_id FROM ratings {where}", params)
        }

    def runs(self) -> list[str]:
        """Run ids present in the file: those with ratings, ordered by their first
        rating, then those with comparisons only, ordered by their first comparison."""
        rows = self._query("SELECT run_id FROM ratings GROUP BY run_id ORDER BY MIN(id)")
        out = [r[0] for r in rows]
        seen = set(out)
        return out + [run for run in self._comparison_runs() if run not in seen]

    def __bool__(self) -> bool:
        """Always True, so an empty store is not falsy in ``store or default``."""
        return True

    def __len__(self) -> int:
        """Number of ratings of this store's run (comparisons: :meth:`n_comparisons`)."""
        return int(
            self._query("SELECT count(*) FROM ratings WHERE run_id = ?", (self.run_id,))[0][0]
        )

    def export_csv(self, path: str | os.PathLike[str], run_id: str | None = None) -> int:
        """Write a run's ratings to a CSV file (overwritten), one row per rating.

        Columns: ``id, run_id, episode_id, rating, rater, time, o_0 .. o_{d-1},
        metadata`` (``time`` in unix seconds, ``metadata`` as a JSON object). Floats
        are written with ``repr`` so they read back exactly. With ``run_id="all"``
        over runs of different d there are ``max d`` outcome columns and shorter
        outcomes leave the extra cells empty. Step features
        (:attr:`RatingRecord.steps`) are not exported: they stay in the store only.

        The file is written atomically (a temp file beside it, fsync'ed, then renamed
        over ``path``): a failed export leaves an earlier file at ``path`` as it was.

        Args:
            path: CSV file to write.
            run_id: None for this store's run (an empty run gives a header-only
                file), a run id present in the store, or ``"all"``.

        Returns:
            The number of ratings written.

        Raises:
            StoreError: (naming ``path``) the file cannot be written or is the
                store's own file (or its ``-wal``/``-shm``/``-journal``); (naming
                ``run_id``) ``run_id`` names a run that is not in the store (the
                message lists the runs there); a stored row does not parse.
        """
        self._check_export(path, run_id)
        records = self.records(run_id, with_steps=False)
        dim = max((r.outcome_dim for r in records), default=self._export_dim(run_id))
        header = ["id", "run_id", "episode_id", "rating", "rater", "time"]
        header += [f"o_{i}" for i in range(dim)] + ["metadata"]
        with atomic_open(path, "w", name="path", newline="", encoding="utf-8") as fh:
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
        return len(records)

    def _export_dim(self, run_id: str | None) -> int:
        """The outcome columns of an export of ``run_id`` that has no rows of its kind:
        that run's d (from its other answers), 0 when it has none."""
        if run_id is None or run_id in (_ALL_RUNS, self.run_id):
            return self.outcome_dim or 0
        return self._stored_dim(run_id=run_id) or 0

    def _check_export(self, path: Any, run_id: str | None) -> None:
        """Refuse an export to the store's own files or of a run that is not there."""
        if not isinstance(path, str | os.PathLike):
            raise StoreError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
        if not self._in_memory:
            own = Path(os.path.realpath(self.path))
            target = Path(os.path.realpath(path))
            if target in (own, *(own.with_name(own.name + s) for s in _SIDE_FILES)):
                raise StoreError(
                    f"path: {str(path)!r} is this rating store's own file; exporting there "
                    "would replace the ratings with CSV"
                )
        self._run_filter(run_id)  # validates run_id
        if run_id is not None and run_id not in (_ALL_RUNS, self.run_id):
            runs = self.runs()
            if run_id not in runs:
                raise StoreError(
                    f"run_id: no run {run_id!r} in {str(self.path)!r}; runs there: {runs} "
                    f"(or {_ALL_RUNS!r} for every run)"
                )

    # ------------------------------------------------------------------ raters

    def add_rater(self, name: str, metadata: Mapping[str, Any] | None = None) -> str:
        """Register a rater and return their token for the rating web page.

        A new name gets a new url-safe token (``secrets.token_urlsafe(16)``, 22
        characters), committed before this returns; a name already registered gets
        its existing token back (its stored metadata is left as it was). Answers are
        not tied to this table: ratings and comparisons carry their rater as text.

        Args:
            name: non-blank text of at most 200 characters, without control characters.
            metadata: optional JSON-serialisable mapping stored with a new rater.

        Raises:
            ValueRangeError: (naming ``name``/``metadata``) a bad name or metadata.
            StoreError: the database cannot be written, or is a read-only file that
                predates the ``raters`` table.
        """
        name = _check_rater_name(name, "name")
        meta_json = _metadata_json(metadata)
        where = f"{str(self.path)!r}"
        with self._lock:
            conn = self._connection()
            if "raters" not in self._tables:
                raise StoreError(
                    f"path: cannot add raters to {where}: the file predates the 'raters' "
                    "table and could not be upgraded (read-only)"
                )
            try:
                row = conn.execute("SELECT token FROM raters WHERE name = ?", (name,)).fetchone()
                if row is not None:  # known: no write (a read-only file answers too)
                    return self._token(row[0], name)
                with _immediate(conn):
                    # Re-read under the write lock: another process may have added it.
                    row = conn.execute(
                        "SELECT token FROM raters WHERE name = ?", (name,)
                    ).fetchone()
                    if row is None:
                        token = secrets.token_urlsafe(16)
                        while conn.execute(
                            "SELECT 1 FROM raters WHERE token = ?", (token,)
                        ).fetchone():  # pragma: no cover - 128 random bits
                            token = secrets.token_urlsafe(16)
                        conn.execute(
                            "INSERT INTO raters (name, token, time, metadata) VALUES (?, ?, ?, ?)",
                            (name, token, _time.time(), meta_json),
                        )
                    else:
                        token = row[0]
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot write to {where}: {exc}") from exc
        return self._token(token, name)

    def _token(self, token: Any, name: str) -> str:
        if not isinstance(token, str) or not token:
            raise StoreError(
                f"path: {str(self.path)!r} holds a corrupt token for rater {name!r}: {token!r}"
            )
        return token

    def rater_for_token(self, token: str | None) -> str | None:
        """The name of the rater whose token is ``token``; None for an unknown token
        (also ``None`` or ``""``, and in a file without the ``raters`` table).

        Raises:
            ValueRangeError: (naming ``token``) ``token`` is not a string or None.
        """
        if token is None:
            return None
        if not isinstance(token, str):
            raise ValueRangeError(f"token: expected a string, got {type(token).__name__}")
        if not token or "raters" not in self._tables:
            return None
        # compared in constant time over every rater (as the web server compares
        # tokens), not with SQL ``=``, whose time depends on the matching prefix
        given = token.encode("utf-8", errors="surrogatepass")
        found: str | None = None
        for name, stored in self._query("SELECT name, token FROM raters"):
            if isinstance(stored, str) and secrets.compare_digest(
                given, stored.encode("utf-8", errors="surrogatepass")
            ):
                found = str(name)
        return found

    def raters(self) -> list[str]:
        """Names of the registered raters, in the order they were added."""
        if "raters" not in self._tables:
            return []
        return [str(r[0]) for r in self._query("SELECT name FROM raters ORDER BY rowid")]

    # ------------------------------------------------------------------ progress

    def save_progress(self, iterations: int, state: Mapping[str, Any]) -> None:
        """Record this run's progress, replacing the previous record, committed
        before this returns.

        The learner calls it once per iteration, after the model has observed the
        iteration's episodes, so that a resumed run continues at the same iteration
        with the same outcome-scaling statistics (see docs/store.md).

        Args:
            iterations: the iterations begun so far (the next one's number), an int >= 0.
            state: names to finite numeric arrays: the model's observation state
                (``GPRewardModel.observation_state``, identifier keys) and the query
                state of the learner's acquisition, pair acquisition and oracle (keys
                ``acquisition/...``, ``pair_acquisition/...``, ``oracle/...``: names
                joined by ``/``).

        Raises:
            ValueRangeError: (naming ``iterations``/``state``) a bad count, or a state
                that is not a mapping of names to finite int/float arrays.
            StoreError: the database cannot be written, or is a read-only file that
                predates the ``progress`` table.
        """
        if not is_int(iterations) or iterations < 0:
            raise ValueRangeError(f"iterations: expected an int >= 0, got {iterations!r}")
        blob = _pack_state(state)
        where = f"{str(self.path)!r}"
        with self._lock:
            conn = self._connection()
            if "progress" not in self._tables:
                raise StoreError(
                    f"path: cannot record progress in {where}: the file predates the "
                    "'progress' table and could not be upgraded (read-only)"
                )
            try:
                with _immediate(conn):
                    conn.execute(
                        "INSERT OR REPLACE INTO progress (run_id, iterations, state, time) "
                        "VALUES (?, ?, ?, ?)",
                        (self.run_id, int(iterations), blob, _time.time()),
                    )
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot write to {where}: {exc}") from exc

    def progress(self, run_id: str | None = None) -> tuple[int, dict[str, np.ndarray]] | None:
        """A run's last :meth:`save_progress`: ``(iterations, state)``, or None where
        the run has none (e.g. it was written before the ``progress`` table existed).

        Raises:
            ValueRangeError: (naming ``run_id``) not a non-empty string.
            StoreError: (naming ``path``) the stored record is corrupt.
        """
        run = self.run_id if run_id is None else _check_text(run_id, "run_id")
        if "progress" not in self._tables:
            return None
        rows = self._query("SELECT iterations, state FROM progress WHERE run_id = ?", (run,))
        if not rows:
            return None
        iterations, blob = rows[0]
        try:
            if not is_int(iterations) or iterations < 0:
                raise ValueError(f"iterations {iterations!r}")
            return int(iterations), _unpack_state(blob)
        except (ValueError, TypeError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise StoreError(
                f"path: {str(self.path)!r} holds a corrupt progress record of run {run!r}: {exc}"
            ) from None


def state_entry_problem(key: Any, value: Any) -> str | None:
    """Why a progress record cannot keep the entry ``key: value`` (a message naming
    it), or None: keys are identifiers or ``/``-joined identifiers, values finite int
    or float arrays."""
    if not isinstance(key, str) or not all(part.isidentifier() for part in key.split("/")):
        return f"state: expected identifier keys (or '/'-joined identifiers), got {key!r}"
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf" or not np.isfinite(arr).all():
        return f"state[{key!r}]: expected finite int or float values, got dtype {arr.dtype}"
    return None


def _pack_state(state: Any) -> bytes:
    """``state`` (names — identifiers, or identifiers joined by ``/`` — to finite
    int/float arrays) as the bytes of an ``.npz`` file."""
    if not isinstance(state, Mapping) or not state:
        raise ValueRangeError(f"state: expected a non-empty mapping, got {type(state).__name__}")
    arrays: dict[str, np.ndarray] = {}
    for key, value in state.items():
        problem = state_entry_problem(key, value)
        if problem is not None:
            raise ValueRangeError(problem)
        arrays[key] = np.asarray(value)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _unpack_state(blob: Any) -> dict[str, np.ndarray]:
    """The arrays of :func:`_pack_state`'s bytes (no pickles)."""
    if not isinstance(blob, bytes):
        raise ValueError(f"state is {type(blob).__name__}, not bytes")
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        out = {key: npz[key] for key in npz.files}
    for key, arr in out.items():
        if arr.dtype.kind not in "iuf" or not np.isfinite(arr).all():
            raise ValueError(f"state[{key!r}] is not finite numbers")
    return out
