"""Tests of arl_wrappers.store.RatingStore."""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from arl_wrappers.episode import Episode
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    RatingRangeError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.store import SCHEMA_VERSION, RatingRecord, RatingStore

WRITER = Path(__file__).with_name("_store_writer.py")


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "ratings.db"


def test_round_trip_outcomes_ratings_metadata(db: Path) -> None:
    outcomes = np.array([[0.1, -2.5, 1e-12], [3.0, 0.0, -7.25], [np.pi, np.e, 1 / 3]])
    ratings = [12.5, -400.0, 0.1 + 0.2]
    metas = [{"iteration": 3, "tags": ["a", "b"]}, None, {"x": np.float32(0.5), "n": np.int64(7)}]
    with RatingStore(db, run_id="r1") as store:
        added = [
            store.add(o, r, episode_id=f"e{i}", rater="alice", metadata=m, time=1000.0 + i)
            for i, (o, r, m) in enumerate(zip(outcomes, ratings, metas, strict=True))
        ]
    assert [a.id for a in added] == sorted(a.id for a in added)
    assert added[2].metadata == {"x": 0.5, "n": 7}

    with RatingStore(str(db), run_id="r1") as store:
        assert len(store) == 3
        recs = store.records()
        got_o, got_r = store.load()
    assert recs == added
    assert got_o.dtype == np.float64 and got_o.shape == (3, 3)
    np.testing.assert_array_equal(got_o, outcomes)  # exact: JSON keeps float repr
    np.testing.assert_array_equal(got_r, np.array(ratings))
    assert [r.metadata for r in recs] == [metas[0], {}, {"x": 0.5, "n": 7}]
    assert [r.time for r in recs] == [1000.0, 1001.0, 1002.0]
    assert all(r.rater == "alice" and r.run_id == "r1" for r in recs)
    assert recs[0].outcome_dim == 3
    with pytest.raises(ValueError):
        recs[0].outcome[0] = 1.0  # read-only view of stored data


def test_add_returns_record_and_default_time(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "t.db") as store:
        before = time.time()
        rec = store.add([1.0, 2.0], 3.0, episode_id="a")
        after = time.time()
    assert isinstance(rec, RatingRecord)
    assert before <= rec.time <= after
    assert rec.rater == "unknown" and rec.metadata == {} and rec.run_id == "default"
    np.testing.assert_array_equal(rec.outcome, [1.0, 2.0])


def test_add_episode_uses_outcome_id_and_true_return(db: Path) -> None:
    ep = Episode(outcome=[0.5, -0.5], episode_id="it2-4", true_return=-17.0)
    with RatingStore(db) as store:
        rec = store.add_episode(ep, 42.0, rater="oracle", metadata={"iteration": 2})
        rec2 = store.add_episode(Episode(outcome=[1.0, 1.0], episode_id="x"), 1.0)
        with pytest.raises(ConfigurationError, match="episode"):
            store.add_episode({"outcome": [1.0, 2.0]}, 1.0)  # type: ignore[arg-type]
    assert rec.episode_id == "it2-4"
    np.testing.assert_array_equal(rec.outcome, [0.5, -0.5])
    assert rec.metadata == {"iteration": 2, "true_return": -17.0}
    assert rec2.metadata == {}


def test_wal_and_synchronous_full_are_set(db: Path) -> None:
    with RatingStore(db) as store:
        assert store.journal_mode == "wal"
        assert store.synchronous == "FULL"
        # the store's own connection, queried directly
        conn = store._conn
        assert conn is not None
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    # WAL mode is persistent in the file; the schema version is recorded
    raw = sqlite3.connect(db)
    try:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert raw.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        cols = [r[1] for r in raw.execute("PRAGMA table_info(ratings)")]
    finally:
        raw.close()
    assert cols == [
        "id",
        "run_id",
        "episode_id",
        "outcome",
        "outcome_dim",
        "rating",
        "rater",
        "time",
        "metadata",
    ]


def test_load_keeps_insertion_order(db: Path) -> None:
    rng = np.random.default_rng(3)
    ratings = rng.normal(size=50)
    outcomes = rng.normal(size=(50, 2))
    with RatingStore(db) as store:
        # episode ids deliberately not sortable into insertion order
        order = rng.permutation(50)
        for k, i in enumerate(order):
            store.add(outcomes[i], ratings[i], episode_id=f"z{99 - k}")
        got_o, got_r = store.load()
        ids = [r.id for r in store.records()]
    np.testing.assert_array_equal(got_o, outcomes[order])
    np.testing.assert_array_equal(got_r, ratings[order])
    assert ids == sorted(ids) and len(set(ids)) == 50


def test_several_runs_in_one_file(db: Path) -> None:
    with RatingStore(db, run_id="task-a") as a:
        a.add([1.0, 2.0], 1.0, episode_id="a0")
        a.add([3.0, 4.0], 2.0, episode_id="a1")
    with RatingStore(db, run_id="task-b") as b:
        b.add([5.0, 6.0, 7.0], 3.0, episode_id="b0")  # another run may have another d
        assert len(b) == 1
        assert b.runs() == ["task-a", "task-b"]
        o_a, r_a = b.load("task-a")
        o_b, r_b = b.load()
        np.testing.assert_array_equal(o_a, [[1.0, 2.0], [3.0, 4.0]])
        np.testing.assert_array_equal(r_a, [1.0, 2.0])
        np.testing.assert_array_equal(o_b, [[5.0, 6.0, 7.0]])
        np.testing.assert_array_equal(r_b, [3.0])
        assert [r.episode_id for r in b.records("all")] == ["a0", "a1", "b0"]
        assert b.episode_ids("all") == {"a0", "a1", "b0"}
        with pytest.raises(ShapeError, match="run_id"):
            b.load("all")  # d = 2 and d = 3 cannot stack
        o_none, r_none = b.load("no-such-run")
        assert o_none.shape == (0, 0) and r_none.shape == (0,)
        assert b.records("no-such-run") == []


def test_empty_store_shapes(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "e.db") as store:
        o, r = store.load()
        assert o.shape == (0, 0) and r.shape == (0,)
        assert len(store) == 0 and bool(store) is True
        assert store.runs() == [] and store.episode_ids() == set()
        assert store.outcome_dim is None
    with RatingStore(tmp_path / "d.db", outcome_dim=4) as store:
        o, r = store.load()
        assert o.shape == (0, 4) and o.dtype == np.float64 and r.dtype == np.float64
        assert store.outcome_dim == 4
        with pytest.raises(ShapeError, match="outcome"):
            store.add([1.0, 2.0], 0.0, episode_id="e")


def test_episode_ids(db: Path) -> None:
    with RatingStore(db, run_id="r") as store:
        store.add([0.0], 1.0, episode_id="e1")
        store.add([1.0], 2.0, episode_id="e2")
        store.add([2.0], 3.0, episode_id="e1", rater="bob")  # re-rated: both rows kept
        assert store.episode_ids() == {"e1", "e2"}
        assert len(store) == 3
    with RatingStore(db, run_id="other") as other:
        other.add([5.0], 0.0, episode_id="e9")
        assert other.episode_ids() == {"e9"}
        assert other.episode_ids("r") == {"e1", "e2"}


def test_export_csv_round_trip(db: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    outcomes = rng.normal(size=(6, 3))
    ratings = rng.uniform(-1000, 1000, size=6)
    with RatingStore(db, run_id="exp") as store:
        for i in range(6):
            store.add(
                outcomes[i],
                ratings[i],
                episode_id=f"ep,{i}",  # a comma: the csv module must quote it
                rater='r"q',
                metadata={"i": i, "note": "a, b"},
                time=1.7e9 + i / 3,
            )
        out = tmp_path / "ratings.csv"
        assert store.export_csv(out) == 6
        recs = store.records()
    with open(out, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == [
        "id",
        "run_id",
        "episode_id",
        "rating",
        "rater",
        "time",
        "o_0",
        "o_1",
        "o_2",
        "metadata",
    ]
    assert len(rows) == 7
    for rec, row in zip(recs, rows[1:], strict=True):
        assert int(row[0]) == rec.id
        assert row[1] == "exp" and row[2] == rec.episode_id and row[4] == 'r"q'
        assert float(row[3]) == rec.rating  # exact
        assert float(row[5]) == rec.time
        np.testing.assert_array_equal([float(x) for x in row[6:9]], rec.outcome)
        assert json.loads(row[9]) == rec.metadata
    np.testing.assert_array_equal([float(r[3]) for r in rows[1:]], ratings)


def test_export_csv_bad_path(db: Path, tmp_path: Path) -> None:
    with RatingStore(db) as store:
        store.add([1.0], 1.0, episode_id="a")
        with pytest.raises(StoreError, match="path"):
            store.export_csv(tmp_path / "missing-dir" / "x.csv")


@pytest.mark.parametrize(
    ("kwargs", "error", "name"),
    [
        ({"outcome": [1.0, np.nan]}, ValueRangeError, "outcome"),
        ({"outcome": [1.0, np.inf]}, ValueRangeError, "outcome"),
        ({"outcome": []}, ValueRangeError, "outcome"),
        ({"outcome": [[1.0, 2.0]]}, ShapeError, "outcome"),
        ({"outcome": ["a", "b"]}, ValueRangeError, "outcome"),
        ({"outcome": [1.0, 2.0, 3.0]}, ShapeError, "outcome"),  # run has d = 2
        ({"rating": np.nan}, ValueRangeError, "rating"),
        ({"rating": "good"}, ValueRangeError, "rating"),
        ({"rating": 1000.5}, RatingRangeError, "rating"),
        ({"rating": -1001.0}, RatingRangeError, "rating"),
        ({"episode_id": ""}, ValueRangeError, "episode_id"),
        ({"episode_id": 7}, ValueRangeError, "episode_id"),
        ({"rater": ""}, ValueRangeError, "rater"),
        ({"metadata": {"f": object()}}, ValueRangeError, "metadata"),
        ({"metadata": {"x": float("nan")}}, ValueRangeError, "metadata"),
        ({"metadata": [1, 2]}, ValueRangeError, "metadata"),
        ({"time": float("inf")}, ValueRangeError, "time"),
    ],
)
def test_add_rejects_bad_input(db: Path, kwargs: dict, error: type, name: str) -> None:
    with RatingStore(db, rating_range=(-1000, 1000)) as store:
        store.add([0.0, 0.0], 0.0, episode_id="first")
        args = {"outcome": [1.0, 2.0], "rating": 5.0, "episode_id": "e"} | kwargs
        outcome, rating = args.pop("outcome"), args.pop("rating")
        with pytest.raises(error, match=rf"^{name}:") as info:
            store.add(outcome, rating, **args)
        assert isinstance(info.value, ARLError)
        assert len(store) == 1  # nothing was written
        # the range bounds themselves are accepted
        store.add([1.0, 1.0], 1000.0, episode_id="hi")
        store.add([1.0, 1.0], -1000.0, episode_id="lo")


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"run_id": ""}, "run_id"),
        ({"run_id": "all"}, "run_id"),
        ({"run_id": 3}, "run_id"),
        ({"rating_range": (5, 1)}, "rating_range"),
        ({"rating_range": (0, np.inf)}, "rating_range"),
        ({"outcome_dim": 0}, "outcome_dim"),
        ({"outcome_dim": 2.5}, "outcome_dim"),
    ],
)
def test_constructor_rejects_bad_arguments(db: Path, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueRangeError, match=rf"^{name}:"):
        RatingStore(db, **kwargs)


def test_read_methods_reject_bad_run_id(db: Path) -> None:
    with RatingStore(db) as store:
        for method in (store.records, store.load, store.episode_ids):
            with pytest.raises(ValueRangeError, match="^run_id:"):
                method("")


def test_unknown_schema_version_raises(db: Path) -> None:
    RatingStore(db).close()
    raw = sqlite3.connect(db)
    raw.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 98}")
    raw.commit()
    raw.close()
    with pytest.raises(StoreError, match=r"^path:.*schema version 99"):
        RatingStore(db)


def test_text_file_is_not_a_store(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    text = "these are my notes, not a database\n" * 200
    path.write_text(text)
    with pytest.raises(StoreError, match="^path:"):
        RatingStore(path)
    assert path.read_text() == text  # left untouched


def test_foreign_sqlite_database_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    raw = sqlite3.connect(path)
    raw.execute("CREATE TABLE users (name TEXT)")
    raw.commit()
    raw.close()
    with pytest.raises(StoreError, match="^path:.*not an arl_wrappers rating store"):
        RatingStore(path)


@pytest.mark.parametrize("kind", ["directory", "missing_parent", "not_a_path"])
def test_bad_paths_raise_store_error(tmp_path: Path, kind: str) -> None:
    path: object = {
        "directory": tmp_path,
        "missing_parent": tmp_path / "no" / "such" / "dir" / "r.db",
        "not_a_path": 12,
    }[kind]
    with pytest.raises(StoreError, match="^path:"):
        RatingStore(path)  # type: ignore[arg-type]


def test_closed_store_raises(db: Path) -> None:
    store = RatingStore(db)
    store.close()
    store.close()  # idempotent
    assert store.closed
    with pytest.raises(StoreError, match="closed"):
        store.add([1.0], 1.0, episode_id="a")
    with pytest.raises(StoreError, match="closed"):
        store.load()


def test_in_memory_store() -> None:
    with RatingStore(":memory:", run_id="m") as store:
        store.add([1.0, 2.0], 5.0, episode_id="a")
        assert store.journal_mode == "memory"
        o, r = store.load()
    np.testing.assert_array_equal(o, [[1.0, 2.0]])
    np.testing.assert_array_equal(r, [5.0])


def test_concurrent_adds_from_threads(db: Path) -> None:
    n_threads, per_thread = 4, 50
    errors: list[BaseException] = []
    with RatingStore(db) as store:
        barrier = threading.Barrier(n_threads)

        def work(t: int) -> None:
            try:
                barrier.wait()
                for i in range(per_thread):
                    store.add([float(t), float(i)], t * 1000.0 + i, episode_id=f"t{t}-{i}")
            except BaseException as exc:  # pragma: no cover - reported below
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(t,)) for t in range(n_threads)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert errors == []
        recs = store.records()
    assert len(recs) == n_threads * per_thread
    assert {r.episode_id for r in recs} == {
        f"t{t}-{i}" for t in range(n_threads) for i in range(per_thread)
    }
    assert len({r.id for r in recs}) == len(recs)
    for r in recs:
        t, i = (int(x) for x in r.episode_id[1:].split("-"))
        assert r.rating == t * 1000.0 + i
        np.testing.assert_array_equal(r.outcome, [t, i])
    for t in range(n_threads):  # each thread's own order is kept
        mine = [int(r.episode_id.split("-")[1]) for r in recs if r.episode_id.startswith(f"t{t}-")]
        assert mine == list(range(per_thread))


def _read_lines(proc: subprocess.Popen[bytes], want: int, deadline: float) -> list[str]:
    """Read complete stdout lines of ``proc`` until ``want`` ACK lines or the deadline."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    buf = b""
    lines: list[str] = []
    while sum(line.startswith("ACK ") for line in lines) < want:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        ready, _, _ = select.select([fd], [], [], remaining)
        if not ready:
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break  # the writer exited
        buf += chunk
        *complete, buf = buf.split(b"\n")
        lines += [c.decode() for c in complete]
    return lines


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL and select on pipes are POSIX")
def test_acknowledged_ratings_survive_sigkill(tmp_path: Path) -> None:
    db = tmp_path / "kill.db"
    proc = subprocess.Popen(
        # a 2 ms pause per rating keeps the writer close behind the ACKs we read, so
        # a store that acknowledged before committing would lose acknowledged rows
        [sys.executable, str(WRITER), str(db), "killed-run", "0.002"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        # the deadline only bounds a hung writer: reading stops at 30 ACKs, and on a
        # loaded machine importing torch alone can take 10 s
        lines = _read_lines(proc, want=30, deadline=time.monotonic() + 60.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
        # ACKs already in the pipe were also printed after their add returned
        assert proc.stdout is not None
        rest = proc.stdout.read().decode()
        lines += [line for line in rest.split("\n")[:-1]]  # drop a partial last line
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode() if proc.stderr else ""
    acked = [line.split()[1] for line in lines if line.startswith("ACK ")]
    assert len(acked) >= 30, lines

    raw = sqlite3.connect(db)
    try:
        assert raw.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        raw.close()
    with RatingStore(db, run_id="killed-run") as store:
        recs = {r.episode_id: r for r in store.records()}
    assert set(acked) <= set(recs)
    for ep_id in acked:
        i = int(ep_id.split("-")[1])
        assert recs[ep_id].rating == 1.5 * i
        np.testing.assert_array_equal(recs[ep_id].outcome, [float(i), i / 7.0, -float(i)])
    # stored rows are exactly the prefix the writer got to (at most one unacknowledged)
    assert sorted(int(k.split("-")[1]) for k in recs) == list(range(len(recs)))
    assert len(recs) - len(acked) <= 1
