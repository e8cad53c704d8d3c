"""RatingStore keeps comparisons (``comparisons`` and ``comparison_steps`` tables).

Round trip with and without step features, refused arguments that leave the file as it
was, one outcome dimension (and one step dimension) per run shared with the ratings,
older files without the tables (writable: they gain them; read-only: they open without
them), corrupt rows, the CSV export, two processes writing at once and a writer killed
with SIGKILL right after a comparison was stored.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import os
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from arl_wrappers.episode import Episode
from arl_wrappers.errors import ConfigurationError, ShapeError, StoreError, ValueRangeError
from arl_wrappers.store import APPLICATION_ID, SCHEMA_VERSION, ComparisonRecord, RatingStore

pytestmark = pytest.mark.usefixtures("one_thread")

#: The schema of version 1 as first released: the ratings table only.
OLD_DDL = """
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

#: the steps table as the previous release added it
STEPS_DDL = """
CREATE TABLE steps (
    rating_id INTEGER PRIMARY KEY REFERENCES ratings (id),
    n_steps   INTEGER NOT NULL,
    dim       INTEGER NOT NULL,
    data      BLOB    NOT NULL
)
"""

COMPARISON_COLUMNS = [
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
]
COMPARISON_STEPS_COLUMNS = [
    ("comparison_id", "INTEGER", 1, 1),
    ("side", "TEXT", 1, 2),
    ("n_steps", "INTEGER", 1, 0),
    ("dim", "INTEGER", 1, 0),
    ("data", "BLOB", 1, 0),
]
NEW_TABLES = {"steps", "comparisons", "comparison_steps", "raters", "progress"}


def _raw(path: Path, *sql: str) -> None:
    conn = sqlite3.connect(path)
    try:
        for statement in sql:
            conn.execute(statement)
        conn.commit()
    finally:
        conn.close()


def _count(path: Path, table: str) -> int:
    conn = sqlite3.connect(path)
    try:
        return int(conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0])
    finally:
        conn.close()


def _counts(path: Path) -> dict[str, int]:
    return {t: _count(path, t) for t in ("ratings", "steps", "comparisons", "comparison_steps")}


def _tables(path: Path) -> set[str]:
    conn = sqlite3.connect(path)
    try:
        rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    finally:
        conn.close()
    return {r[0] for r in rows} - {"sqlite_sequence"}


def _columns(path: Path, table: str) -> list[tuple[str, str, int, int]]:
    conn = sqlite3.connect(path)
    try:
        return [
            (str(name), str(kind).upper(), int(notnull), int(pk))
            for _, name, kind, notnull, _, pk in conn.execute(f"PRAGMA table_info({table})")
        ]
    finally:
        conn.close()


def _bits(a: np.ndarray | None) -> bytes:
    """The exact float64 bit patterns of ``a`` (distinguishes -0.0 from 0.0)."""
    assert a is not None and a.dtype == np.float64
    return np.ascontiguousarray(a).tobytes()


def _make_old_store(path: Path, with_steps: bool = False) -> None:
    """A version-1 file as an older store wrote it: ratings (and steps) only."""
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("BEGIN")
        for statement in OLD_DDL.split(";"):
            if statement.strip():
                conn.execute(statement)
        if with_steps:
            conn.execute(STEPS_DDL)
        conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        conn.execute("PRAGMA user_version = 1")
        for i, run in enumerate(["old", "old", "other"]):
            conn.execute(
                "INSERT INTO ratings (run_id, episode_id, outcome, outcome_dim, rating, rater, "
                "time, metadata) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (run, f"ep-{i}", json.dumps([i, -i / 3]), 2, 1.5 * i, "alice", 100.0 + i, "{}"),
            )
        conn.execute("COMMIT")
    finally:
        conn.close()


def _dump(path: Path) -> list[str]:
    """Every row of every table of ``path`` as SQL text (``sqlite_sequence`` too)."""
    conn = sqlite3.connect(path)
    try:
        return list(conn.iterdump())
    finally:
        conn.close()


def _read_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make sqlite3.connect open files read-only (the tests run as root: chmod would not)."""
    real_connect = sqlite3.connect

    def connect(database: str, *args: Any, **kwargs: Any) -> sqlite3.Connection:
        return real_connect(f"file:{database}?mode=ro", *args, uri=True, **kwargs)

    monkeypatch.setattr(sqlite3, "connect", connect)


# ------------------------------------------------------------------ round trip
def test_round_trip_without_steps_several_runs(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    a = np.array([[0.1, -2.5, 1e-12], [3.0, -0.0, -7.25], [np.pi, np.e, 1 / 3]])
    # 1e100: the largest |value| the store keeps (MAX_ABS)
    b = np.array([[1e100, 5e-324, 2.0], [0.0, 1.0, 2.0], [-1.0, -2.0, 0.1 + 0.2]])
    labels = [1.0, 0.0, 0.5]
    with RatingStore(path, run_id="r1") as store:
        added = [
            store.add_comparison(
                a[i],
                b[i],
                labels[i],
                episode_a=f"a{i}",
                episode_b=f"b{i}",
                rater="alice",
                metadata={"i": np.int64(i), "w": np.float32(0.5)} if i == 2 else None,
                time=1000.0 + i,
            )
            for i in range(3)
        ]
        plain = store.add_comparison([1.0, 2.0, 3.0], [3.0, 2.0, 1.0], np.float64(1.0))
        assert len(store) == 0 and bool(store)  # len counts ratings, as before
        assert store.n_comparisons() == 4
        assert store.outcome_dim == 3  # fixed by the comparisons of an unrated run
    with RatingStore(path, run_id="r2") as store:
        other = store.add_comparison([5.0], [6.0], 0.0, "x", "y", "bob")
        assert store.runs() == ["r1", "r2"]  # runs with comparisons only are runs

    assert [r.id for r in added] == [1, 2, 3] and plain.id == 4
    assert isinstance(added[0], ComparisonRecord)
    assert added[2].metadata == {"i": 2, "w": 0.5}
    assert (plain.episode_a, plain.episode_b, plain.rater) == ("", "", "")
    assert plain.steps_a is None and plain.steps_b is None
    for rec in added:
        assert not rec.outcome_a.flags.writeable and not rec.outcome_b.flags.writeable

    with RatingStore(path, run_id="r1") as store:  # reopened: read back from disk
        recs = store.comparisons()
        assert recs == [*added, plain]
        assert store.comparisons("r2") == [other]
        assert store.comparisons("all") == [*added, plain, other]
        assert store.n_comparisons("r2") == 1 and store.n_comparisons("all") == 5
        xa, xb, y = store.load_comparisons()
        assert store.load()[0].shape == (0, 3)  # no ratings; d known from comparisons
    for i, rec in enumerate(recs[:3]):
        assert _bits(rec.outcome_a) == _bits(a[i]) and _bits(rec.outcome_b) == _bits(b[i])
        assert (rec.label, rec.episode_a, rec.episode_b) == (labels[i], f"a{i}", f"b{i}")
        assert (rec.rater, rec.time, rec.run_id) == ("alice", 1000.0 + i, "r1")
    assert xa.dtype == xb.dtype == y.dtype == np.float64
    assert xa.shape == xb.shape == (4, 3) and y.shape == (4,)
    assert _bits(xa[:3]) == _bits(a) and _bits(xb[:3]) == _bits(b)
    assert y.tolist() == [1.0, 0.0, 0.5, 1.0]
    assert _counts(path) == {"ratings": 0, "steps": 0, "comparisons": 5, "comparison_steps": 0}


def test_round_trip_with_steps_bit_identical_and_ragged(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    rng = np.random.default_rng(0)
    special = np.array([[0.0, -0.0, 5e-324], [1e100, -1e-300, np.pi]])  # 1e100: MAX_ABS
    pairs = [
        (special, rng.normal(size=(5, 3))),
        (rng.normal(size=(1, 3)) * 1e6, rng.normal(size=(1, 3))),
        (rng.normal(size=(7, 3)), rng.normal(size=(2, 3))),
    ]
    with RatingStore(path, run_id="r") as store:
        returned = []
        for i, (sa, sb) in enumerate(pairs):
            if i == 1:  # through Episodes: their steps and true returns travel along
                ep_a = Episode(outcome=sa.mean(0), steps=sa, episode_id="ea", true_return=-1.5)
                ep_b = Episode(outcome=sb.mean(0), steps=sb, episode_id="eb", true_return=2.0)
                rec = store.add_comparison_episodes(ep_a, ep_b, 0.5, rater="t", metadata={"k": 1})
                assert rec.metadata == {"k": 1, "true_return_a": -1.5, "true_return_b": 2.0}
                assert (rec.episode_a, rec.episode_b) == ("ea", "eb")
            else:
                rec = store.add_comparison(
                    sa.sum(0), sb.sum(0), float(i % 2), f"a{i}", f"b{i}", steps_a=sa, steps_b=sb
                )
            assert _bits(rec.steps_a) == _bits(sa) and _bits(rec.steps_b) == _bits(sb)
            assert rec.steps_a is not None and not rec.steps_a.flags.writeable
            assert not np.shares_memory(rec.steps_a, sa)  # a copy, not the caller's array
            returned.append(rec)
        returned.append(store.add_comparison([0.0] * 3, [1.0] * 3, 1.0))  # no steps: fine
        assert store.step_dim == 3  # fixed by the comparisons of an unrated run
    with RatingStore(path, run_id="r") as store:
        recs = store.comparisons()
    assert recs == returned  # __eq__ compares both sides' steps
    for rec, (sa, sb) in zip(recs, pairs, strict=False):
        assert rec.steps_a is not None and rec.steps_b is not None
        assert rec.steps_a.shape == sa.shape and rec.steps_b.shape == sb.shape
        assert _bits(rec.steps_a) == _bits(sa) and _bits(rec.steps_b) == _bits(sb)
        assert not rec.steps_b.flags.writeable
    assert recs[-1].steps_a is None and recs[-1].steps_b is None
    assert _counts(path)["comparison_steps"] == 6  # two sides for three comparisons


def test_ratings_and_comparisons_live_side_by_side(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="r") as store:
        r1 = store.add([1.0, 2.0], 5.0, episode_id="e1", steps=np.ones((2, 4)))
        c1 = store.add_comparison(
            [1.0, 2.0],
            [3.0, 4.0],
            1.0,
            "e1",
            "e2",
            steps_a=np.ones((1, 4)),
            steps_b=np.ones((3, 4)),
        )
        r2 = store.add([3.0, 4.0], 6.0, episode_id="e2")
        assert len(store) == 2 and store.n_comparisons() == 1
        assert store.records() == [r1, r2] and store.comparisons() == [c1]
        assert store.episode_ids() == {"e1", "e2"}
        x, y = store.load()
        assert x.tolist() == [[1.0, 2.0], [3.0, 4.0]] and y.tolist() == [5.0, 6.0]
        store.check_writable()
    assert _counts(path) == {"ratings": 2, "steps": 1, "comparisons": 1, "comparison_steps": 2}


def test_empty_selections_have_the_right_shapes(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "c.db") as store:
        xa, xb, y = store.load_comparisons()
        assert (xa.shape, xb.shape, y.shape) == ((0, 0), (0, 0), (0,))
        assert store.comparisons() == [] and store.n_comparisons() == 0
        store.add([1.0, 2.0, 3.0], 1.0, episode_id="e")  # d known from a rating
        xa, xb, y = store.load_comparisons()
        assert (xa.shape, xb.shape, y.shape) == ((0, 3), (0, 3), (0,))
        assert xa.dtype == xb.dtype == y.dtype == np.float64
    with RatingStore(tmp_path / "d.db", outcome_dim=4) as store:  # d declared
        assert store.load_comparisons()[0].shape == (0, 4)


# ------------------------------------------------------------------ refused arguments
GOOD: dict[str, Any] = {"outcome_a": [1.0, 2.0], "outcome_b": [3.0, 4.0], "label": 1.0}
STEPS = {"steps_a": np.ones((2, 3)), "steps_b": np.ones((4, 3))}
BAD = [
    ({"label": 2.0}, ValueRangeError, "label"),
    ({"label": 0.25}, ValueRangeError, "label"),
    ({"label": -1}, ValueRangeError, "label"),
    ({"label": float("nan")}, ValueRangeError, "label"),
    ({"label": True}, ValueRangeError, "label"),
    ({"label": np.bool_(False)}, ValueRangeError, "label"),
    ({"label": np.array(True)}, ValueRangeError, "label"),
    ({"label": None}, ValueRangeError, "label"),  # a skipped comparison is not stored
    ({"label": "1"}, ValueRangeError, "label"),
    ({"label": [1.0, 0.0]}, ShapeError, "label"),
    ({"outcome_a": [1.0, float("nan")]}, ValueRangeError, "outcome_a"),
    ({"outcome_a": [[1.0, 2.0]]}, ShapeError, "outcome_a"),
    ({"outcome_a": "ab"}, ValueRangeError, "outcome_a"),
    ({"outcome_a": []}, ValueRangeError, "outcome_a"),
    ({"outcome_b": [1.0, np.inf]}, ValueRangeError, "outcome_b"),
    ({"outcome_b": [1.0, 2.0, 3.0]}, ShapeError, "outcome_b"),
    ({"episode_a": 3}, ValueRangeError, "episode_a"),
    ({"episode_b": "\ud800"}, ValueRangeError, "episode_b"),
    ({"rater": None}, ValueRangeError, "rater"),
    ({"metadata": {"x": object()}}, ValueRangeError, "metadata"),
    ({"metadata": {"x": float("nan")}}, ValueRangeError, "metadata"),
    ({"metadata": [1, 2]}, ValueRangeError, "metadata"),
    ({"time": float("inf")}, ValueRangeError, "time"),
    ({"steps_a": np.ones((2, 3))}, ValueRangeError, "steps_b"),
    ({"steps_b": np.ones((2, 3))}, ValueRangeError, "steps_a"),
    ({**STEPS, "steps_b": np.ones((2, 2))}, ShapeError, "steps_b"),
    ({**STEPS, "steps_a": np.zeros((0, 3))}, ShapeError, "steps_a"),
    ({**STEPS, "steps_a": np.zeros(3)}, ShapeError, "steps_a"),
    ({**STEPS, "steps_b": [[1.0, 2.0, float("nan")]]}, ValueRangeError, "steps_b"),
    ({**STEPS, "steps_b": "abc"}, ValueRangeError, "steps_b"),
]


@pytest.mark.parametrize(("change", "error", "name"), BAD)
def test_bad_arguments_are_refused_naming_them_and_store_nothing(
    tmp_path: Path, change: dict[str, Any], error: type[Exception], name: str
) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="r") as store:
        store.add([0.0, 0.0], 1.0, episode_id="e", steps=np.ones((1, 3)))
        store.add_comparison(**GOOD, **STEPS)
    before, dump = _counts(path), _dump(path)
    assert before == {"ratings": 1, "steps": 1, "comparisons": 1, "comparison_steps": 2}
    with RatingStore(path, run_id="r") as store:
        with pytest.raises(error, match=f"^{name}:"):
            store.add_comparison(**{**GOOD, **change})
        assert store.n_comparisons() == 1 and len(store) == 1
    assert _counts(path) == before and _dump(path) == dump


def test_add_comparison_episodes_refuses_bad_episodes(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    ep = Episode(outcome=[1.0, 2.0], episode_id="a", steps=np.ones((2, 3)))
    plain = Episode(outcome=[1.0, 2.0], episode_id="b")
    with RatingStore(path) as store:
        with pytest.raises(ConfigurationError, match="^episode_b: expected an arl_wrappers"):
            store.add_comparison_episodes(ep, {"outcome": [1.0]}, 1.0)  # type: ignore[arg-type]
        with pytest.raises(ValueRangeError, match="^episode_b: steps: expected step features"):
            store.add_comparison_episodes(ep, plain, 1.0)
        with pytest.raises(ValueRangeError, match="^episode_a: steps"):
            store.add_comparison_episodes(plain, ep, 0.0)
        with pytest.raises(ValueRangeError, match="^label:"):
            store.add_comparison_episodes(plain, plain, 0.7)
        with pytest.raises(ValueRangeError, match="^metadata:"):
            store.add_comparison_episodes(plain, plain, 1.0, metadata=[1])  # type: ignore[arg-type]
        bad = Episode(outcome=[1.0, 2.0], episode_id="c", true_return=1.0)
        bad.true_return = float("nan")
        with pytest.raises(ValueRangeError, match="^episode_b: true_return"):
            store.add_comparison_episodes(plain, bad, 1.0)
        rec = store.add_comparison_episodes(plain, plain, 0.5, metadata={"true_return_a": 9})
        assert rec.metadata == {"true_return_a": 9} and rec.rater == ""
    assert _count(path, "comparisons") == 1


# ------------------------------------------------------------------ one d and one p
def test_ratings_fix_the_outcome_dim_of_comparisons_and_vice_versa(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="rated") as store:
        store.add([1.0, 2.0, 3.0], 1.0, episode_id="e")
        with pytest.raises(ShapeError, match=r"^outcome_a: expected 3 entries .*'rated'.*got 2"):
            store.add_comparison([1.0, 2.0], [3.0, 4.0], 1.0)
        store.add_comparison([1.0, 2.0, 3.0], [3.0, 4.0, 5.0], 1.0)
    with RatingStore(path, run_id="compared") as store:
        store.add_comparison([1.0, 2.0], [3.0, 4.0], 0.0)
        assert store.outcome_dim == 2
        with pytest.raises(ShapeError, match=r"^outcome: expected 2 entries .*'compared'.*got 3"):
            store.add([1.0, 2.0, 3.0], 1.0, episode_id="e")
        store.add([1.0, 2.0], 1.0, episode_id="e")
    with pytest.raises(ShapeError, match="^outcome_dim: declared 3, but run 'compared'"):
        RatingStore(path, run_id="compared", outcome_dim=3)
    with RatingStore(path, run_id="declared", outcome_dim=4) as store:
        with pytest.raises(ShapeError, match=r"^outcome_a: expected 4 entries \(the store's"):
            store.add_comparison([1.0, 2.0], [3.0, 4.0], 0.0)
        with pytest.raises(ShapeError, match="^run_id: the selected runs have different"):
            store.load_comparisons("all")
    assert _counts(path) == {"ratings": 2, "steps": 0, "comparisons": 2, "comparison_steps": 0}


def test_ratings_fix_the_step_dim_of_comparisons_and_vice_versa(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="rated") as store:
        store.add([1.0], 1.0, episode_id="e", steps=np.ones((2, 3)))
        with pytest.raises(ShapeError, match=r"^steps_a: expected step features of 3 .*'rated'"):
            store.add_comparison(
                [1.0], [2.0], 1.0, steps_a=np.ones((1, 2)), steps_b=np.ones((1, 2))
            )
        store.add_comparison([1.0], [2.0], 1.0, steps_a=np.ones((1, 3)), steps_b=np.ones((5, 3)))
    with RatingStore(path, run_id="compared") as store:
        assert store.step_dim is None
        store.add_comparison([1.0], [2.0], 1.0, steps_a=np.ones((1, 2)), steps_b=np.ones((1, 2)))
        assert store.step_dim == 2
        with pytest.raises(ShapeError, match=r"^steps: expected step features of 2 .*'compared'"):
            store.add([1.0], 1.0, episode_id="e", steps=np.ones((2, 3)))
        store.add([1.0], 1.0, episode_id="e", steps=np.ones((4, 2)))
    assert _counts(path) == {"ratings": 2, "steps": 2, "comparisons": 2, "comparison_steps": 4}


# ------------------------------------------------------------------ older files
@pytest.mark.parametrize("with_steps", [False, True])
def test_an_old_file_gains_the_tables_and_keeps_working(tmp_path: Path, with_steps: bool) -> None:
    path = tmp_path / "old.db"
    _make_old_store(path, with_steps=with_steps)
    assert _tables(path) == ({"ratings", "steps"} if with_steps else {"ratings"})
    with RatingStore(path, run_id="old") as store:
        old = store.records()
        assert [(r.episode_id, r.rating) for r in old] == [("ep-0", 0.0), ("ep-1", 1.5)]
        assert store.comparisons() == [] and store.raters() == []
        assert store.runs() == ["old", "other"]
        with pytest.raises(ShapeError, match="^outcome_a: expected 2 entries"):
            store.add_comparison([1.0], [2.0], 1.0)
        new = store.add_comparison(
            [9.0, 8.0],
            [7.0, 6.0],
            0.5,
            "ep-0",
            "ep-1",
            steps_a=np.ones((2, 1)),
            steps_b=np.ones((1, 1)),
        )
        token = store.add_rater("alice")
    assert _tables(path) == {"ratings", *NEW_TABLES}
    assert _columns(path, "comparisons") == COMPARISON_COLUMNS
    assert _columns(path, "comparison_steps") == COMPARISON_STEPS_COLUMNS
    conn = sqlite3.connect(path)
    try:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 1
        assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        conn.close()
    with RatingStore(path, run_id="old") as store:  # reopened: nothing changes twice
        assert store.records() == old and store.comparisons() == [new]
        assert store.rater_for_token(token) == "alice"
    assert _counts(path) == {"ratings": 3, "steps": 0, "comparisons": 1, "comparison_steps": 2}


def test_a_new_file_keeps_the_tables_older_readers_check(tmp_path: Path) -> None:
    """Older arl_wrappers check ratings (and steps) columns and user_version only."""
    path = tmp_path / "new.db"
    RatingStore(path).close()
    old_reader_view = tmp_path / "old.db"
    _make_old_store(old_reader_view, with_steps=True)
    for table in ("ratings", "steps"):
        assert _columns(path, table) == _columns(old_reader_view, table)
    assert _tables(path) == {"ratings", *NEW_TABLES}
    # an older writer's rating (plain INSERT into ratings) reads back beside comparisons
    _raw(
        path,
        "INSERT INTO ratings (run_id, episode_id, outcome, outcome_dim, rating, rater, time, "
        "metadata) VALUES ('default', 'e', '[1.0]', 1, 2.0, 'old', 1.0, '{}')",
    )
    with RatingStore(path) as store:
        store.add_comparison([1.0], [2.0], 1.0)
        assert [r.rating for r in store.records()] == [2.0] and store.n_comparisons() == 1


@pytest.mark.parametrize("with_steps", [False, True])
def test_a_read_only_old_file_opens_without_the_tables(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, with_steps: bool
) -> None:
    path = tmp_path / "old.db"
    _make_old_store(path, with_steps=with_steps)
    dump = _dump(path)
    _read_only(monkeypatch)
    with RatingStore(path, run_id="old") as store:
        assert [r.rating for r in store.records()] == [0.0, 1.5]
        assert store.comparisons() == [] and store.comparisons("all") == []
        xa, xb, y = store.load_comparisons()
        assert (xa.shape, xb.shape, y.shape) == ((0, 2), (0, 2), (0,))
        assert store.n_comparisons() == 0 and store.runs() == ["old", "other"]
        assert store.raters() == [] and store.rater_for_token("abc") is None
        assert store.step_dim is None
        with pytest.raises(StoreError, match=r"^path: cannot write comparisons to .*read-only"):
            store.add_comparison([1.0, 2.0], [3.0, 4.0], 1.0)
        with pytest.raises(StoreError, match=r"^path: cannot add raters to .*read-only"):
            store.add_rater("alice")
        assert store.progress() is None
        with pytest.raises(StoreError, match=r"^path: cannot record progress in .*read-only"):
            store.save_progress(1, {"count": 0})
        assert store.export_comparisons_csv(tmp_path / "c.csv") == 0
        assert store.export_csv(tmp_path / "r.csv") == 2
    monkeypatch.undo()
    assert _tables(path) == ({"ratings", "steps"} if with_steps else {"ratings"})
    assert _dump(path) == dump and _count(path, "ratings") == 3


def test_a_read_only_new_file_reads_its_comparisons(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path) as store:
        steps = {"steps_a": np.ones((1, 1)), "steps_b": np.ones((2, 1))}
        rec = store.add_comparison([1.0], [2.0], 0.0, **steps)
        token = store.add_rater("alice")
    _read_only(monkeypatch)
    with RatingStore(path) as store:
        assert store.comparisons() == [rec]
        assert store.rater_for_token(token) == "alice" and store.raters() == ["alice"]
        assert store.add_rater("alice") == token  # a known name needs no write
        with pytest.raises(StoreError, match="^path: cannot write to .*readonly"):
            store.add_rater("bob")
        with pytest.raises(StoreError, match="^path: cannot write to .*readonly"):
            store.add_comparison([1.0], [2.0], 0.0)
    monkeypatch.undo()
    assert _count(path, "comparisons") == 1


def test_a_comparisons_table_of_another_schema_is_refused_on_open(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    RatingStore(path).close()
    _raw(path, "DROP TABLE comparisons", "CREATE TABLE comparisons (id INTEGER, label TEXT)")
    with pytest.raises(StoreError, match=r"^path: .*c\.db.*'comparisons' table does not match"):
        RatingStore(path)


# ------------------------------------------------------------------ corrupt rows
CORRUPT = [
    ("comparisons", "label = 0.7", "label is 0.7, expected 0.0, 0.5 or 1.0", True),
    ("comparisons", "label = 'x'", "label is 'x', expected a number", True),
    ("comparisons", "outcome_a = '[1.0'", "outcome_a is not valid JSON", True),
    ("comparisons", "outcome_b = '[1.0]'", "outcome_b has 1 entries but outcome_dim is 2", True),
    ("comparisons", "outcome_dim = 3", "outcome_a has 2 entries but outcome_dim is 3", True),
    ("comparisons", "metadata = '[]'", "metadata is '[]', expected a JSON object", False),
    ("comparisons", "time = 'now'", "time is 'now', expected a number", False),
    ("comparisons", "episode_a = X'41'", "episode_a is b'A', expected a string", False),
    ("comparison_steps", "data = zeroblob(8)", "steps_b data has 8 bytes, expected 16", False),
    ("comparison_steps", "dim = 0", "steps_b dim is 0, expected an int >= 1", False),
]


@pytest.mark.parametrize(("table", "assignment", "why", "in_load"), CORRUPT)
def test_corrupt_rows_raise_store_error_naming_the_row(
    tmp_path: Path, table: str, assignment: str, why: str, in_load: bool
) -> None:
    path = tmp_path / "c.db"
    steps = {"steps_a": np.ones((1, 2)), "steps_b": np.ones((1, 2))}
    with RatingStore(path, run_id="r") as store:
        store.add_comparison([0.5, 1.0], [1.0, 2.0], 1.0, "fine", "also", **steps)
        store.add_comparison([0.5, 1.0], [1.0, 2.0], 0.0, "ep-a", "ep-b", **steps)
    key = "id = 2" if table == "comparisons" else "comparison_id = 2 AND side = 'b'"
    _raw(path, f"UPDATE {table} SET {assignment} WHERE {key}")
    row = r"^path: .*c\.db.* holds a corrupt comparison: row id 2 \(episodes 'ep-a' vs "
    row += r"'ep-b', run_id 'r'\): "
    if assignment.startswith("episode_a"):  # a BLOB: TEXT affinity keeps it bytes
        row = row.replace("'ep-a'", "b'A'")
    with RatingStore(path, run_id="r") as store:
        with pytest.raises(StoreError, match=row + re.escape(why)):
            store.comparisons()
        with pytest.raises(StoreError, match=row):
            store.comparisons("all")
        out = tmp_path / "out.csv"
        if table == "comparison_steps":  # the CSV holds no step features: not read
            assert store.export_comparisons_csv(out) == 2
        else:
            with pytest.raises(StoreError, match=row):
                store.export_comparisons_csv(out)
            assert not out.exists()
        if in_load:
            with pytest.raises(StoreError, match=row + re.escape(why)):
                store.load_comparisons()
        else:
            assert store.load_comparisons()[2].tolist() == [1.0, 0.0]


def test_steps_stored_for_one_side_only_is_a_corrupt_row(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="r") as store:
        store.add_comparison(
            [0.5], [1.0], 1.0, "a", "b", steps_a=np.ones((1, 1)), steps_b=np.ones((1, 1))
        )
    _raw(path, "DELETE FROM comparison_steps WHERE side = 'a'")
    why = r"row id 1 .*step features are stored for side 'b' only"
    with RatingStore(path, run_id="r") as store, pytest.raises(StoreError, match=why):
        store.comparisons()


def test_a_corrupt_comparison_dim_fails_cleanly_on_add(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="r") as store:
        store.add_comparison([0.5], [1.0], 1.0, "a", "b")
    _raw(path, "UPDATE comparisons SET outcome_dim = 'x'")
    with RatingStore(path, run_id="r") as store:
        why = r"corrupt comparison: row id 1 \(episodes 'a' vs 'b'.*outcome_dim is 'x'"
        with pytest.raises(StoreError, match=why):
            store.add([0.5], 2.0, episode_id="e")
        with pytest.raises(StoreError, match=why):
            store.add_comparison([0.5], [1.0], 1.0)
        with pytest.raises(StoreError, match=why):
            _ = store.outcome_dim
    assert _counts(path)["ratings"] == 0 and _counts(path)["comparisons"] == 1


# ------------------------------------------------------------------ CSV export
def test_export_comparisons_csv(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    with RatingStore(path, run_id="r") as store:
        store.add_comparison(
            [0.1, 1 / 3], [np.pi, -0.0], 1.0, "a", "b", "alice", {"k": [1]}, time=5.0
        )
        store.add_comparison([1.0, 2.0], [3.0, 4.0], 0.5, time=6.0)
        store.add([1.0, 2.0], 3.0, episode_id="e")
        out = tmp_path / "c.csv"
        assert store.export_comparisons_csv(out) == 2
        with pytest.raises(StoreError, match=r"^run_id: no run 'nope' in .*runs there: \['r'\]"):
            store.export_comparisons_csv(tmp_path / "x.csv", run_id="nope")
        with pytest.raises(StoreError, match="^path: .* is this rating store's own file"):
            store.export_comparisons_csv(path)
        assert store.export_csv(tmp_path / "r.csv") == 1  # the ratings' export is unchanged
    with RatingStore(path, run_id="s") as store:
        store.add_comparison([1.0], [2.0], 0.0)
        assert store.export_comparisons_csv(tmp_path / "all.csv", run_id="all") == 3
    with open(out, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == [
        "id", "run_id", "episode_a", "episode_b", "label", "rater", "time",
        "a_0", "a_1", "b_0", "b_1", "metadata",
    ]  # fmt: skip
    assert rows[1][:7] == ["1", "r", "a", "b", "1.0", "alice", "5.0"]
    assert [float(v) for v in rows[1][7:11]] == [0.1, 1 / 3, np.pi, -0.0]
    assert math.copysign(1.0, float(rows[1][10])) == -1.0  # -0.0 exactly
    assert json.loads(rows[1][11]) == {"k": [1]}
    assert rows[2][:7] == ["2", "r", "", "", "0.5", "", "6.0"]
    with open(tmp_path / "all.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    assert rows[3][1] == "s" and rows[3][7:11] == ["1.0", "", "2.0", ""]  # padded to max d
    header = (tmp_path / "r.csv").read_text(encoding="utf-8").splitlines()[0]
    assert header == "id,run_id,episode_id,rating,rater,time,o_0,o_1,metadata"


# ------------------------------------------------------------------ two processes
def _writer(path: str, tag: str, barrier: Any, n: int) -> None:
    """Add ``n`` comparisons and ``n`` ratings, alternating, to ``path`` (spawned child).

    A short pause after each pair lets the other writer take the lock: without it one
    process re-takes the lock at once and the other waits (SQLite's busy handler
    sleeps), so the two would run one after the other.
    """
    store = RatingStore(path, run_id="shared")
    barrier.wait()
    for i in range(n):
        time.sleep(0.002)
        value = float(i) if tag == "p0" else -float(i) - 0.5
        store.add_comparison(
            [value, 1.0], [value, 2.0], (1.0, 0.0, 0.5)[i % 3], f"{tag}-a{i}", f"{tag}-b{i}", tag
        )
        store.add([value, 3.0], value, episode_id=f"{tag}-r{i}", rater=tag)
    store.close()


def test_two_processes_adding_at_once_store_every_row_exactly_once(tmp_path: Path) -> None:
    path = tmp_path / "shared.db"
    RatingStore(path, run_id="shared").close()
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    n = 200
    procs = [ctx.Process(target=_writer, args=(str(path), tag, barrier, n)) for tag in ("p0", "p1")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=300)
    assert [p.exitcode for p in procs] == [0, 0]
    with RatingStore(path, run_id="shared") as store:
        comparisons = store.comparisons()
        ratings = store.records()
    assert len(comparisons) == len(ratings) == 2 * n
    assert _counts(path)["comparisons"] == 2 * n and _counts(path)["ratings"] == 2 * n
    for tag, sign, offset in (("p0", 1.0, 0.0), ("p1", -1.0, -0.5)):
        mine = [c for c in comparisons if c.rater == tag]
        assert [c.episode_a for c in mine] == [f"{tag}-a{i}" for i in range(n)]  # once, in order
        assert [c.outcome_a[0] for c in mine] == [sign * i + offset for i in range(n)]
        assert [c.label for c in mine] == [(1.0, 0.0, 0.5)[i % 3] for i in range(n)]
        rated = [r for r in ratings if r.rater == tag]
        assert [r.episode_id for r in rated] == [f"{tag}-r{i}" for i in range(n)]
        assert [r.rating for r in rated] == [sign * i + offset for i in range(n)]
    assert len({c.id for c in comparisons}) == 2 * n and len({r.id for r in ratings}) == 2 * n
    order = [c.rater for c in comparisons] + [r.rater for r in ratings]
    switches = sum(a != b for a, b in zip(order, order[1:], strict=False))
    assert switches > 3, "the two writers did not interleave"


# ------------------------------------------------------------------ kill -9
CHILD = textwrap.dedent(
    """
    import os
    import signal
    import sys

    import numpy as np

    from arl_wrappers.store import RatingStore

    path, kill_at = sys.argv[1], int(sys.argv[2])
    store = RatingStore(path, run_id="k")
    for i in range(kill_at):
        steps_a = np.full((i % 3 + 1, 2), i / 7.0)
        store.add_comparison(
            [i / 3.0, -i], [i / 11.0, i], (1.0, 0.0, 0.5)[i % 3], f"a{i}", f"b{i}", "kid",
            {"i": i}, steps_a, -steps_a[:1],
        )
        if i == kill_at - 1:  # right after add_comparison returned
            os.kill(os.getpid(), signal.SIGKILL)
    sys.exit(3)
    """
)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_a_comparison_whose_add_returned_survives_sigkill(tmp_path: Path) -> None:
    path = tmp_path / "k.db"
    script = tmp_path / "child.py"
    script.write_text(CHILD, encoding="utf-8")
    kill_at = 7
    proc = subprocess.run(
        [sys.executable, str(script), str(path), str(kill_at)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == -signal.SIGKILL, proc.stdout + proc.stderr
    with RatingStore(path, run_id="k") as store:
        recs = store.comparisons()
    assert len(recs) == kill_at
    last = recs[-1]
    i = kill_at - 1
    assert (last.episode_a, last.episode_b, last.rater, last.metadata) == (
        "a6",
        "b6",
        "kid",
        {"i": 6},
    )
    assert last.label == (1.0, 0.0, 0.5)[i % 3]
    assert last.outcome_a.tolist() == [i / 3.0, -i] and last.outcome_b.tolist() == [i / 11.0, i]
    assert last.steps_a is not None and last.steps_b is not None
    assert _bits(last.steps_a) == _bits(np.full((i % 3 + 1, 2), i / 7.0))
    assert _bits(last.steps_b) == _bits(-np.full((1, 2), i / 7.0))
    assert _counts(path)["comparison_steps"] == 2 * kill_at
