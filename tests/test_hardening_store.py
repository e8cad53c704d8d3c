"""Issue 15 (hardening) for RatingStore: schema checks on open, tampered rows,
writability, atomic and strict CSV export, and property tests of add/add_episode."""

from __future__ import annotations

import csv
import math
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from arl_wrappers import store as store_module
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ARLError, ShapeError, StoreError, ValueRangeError
from arl_wrappers.store import APPLICATION_ID, SCHEMA_VERSION, RatingStore


def _raw(path: Path, *sql: str) -> None:
    conn = sqlite3.connect(path)
    try:
        for statement in sql:
            conn.execute(statement)
        conn.commit()
    finally:
        conn.close()


def _store_with_one_row(path: Path) -> None:
    with RatingStore(path, run_id="r") as store:
        store.add([0.5, 1.5], 7.0, episode_id="ep-a", rater="t", metadata={"k": 1}, time=10.0)


def _read_only(store: RatingStore) -> None:
    """Swap the store's connection for one SQLite opened with ``mode=ro``.

    The tests run as root, for whom ``chmod 0444`` does not stop writes, so a file
    without write permission cannot be made; SQLite's read-only URI mode is the same
    refusal ("attempt to write a readonly database") a non-root user gets.
    """
    assert store._conn is not None
    store._conn.close()
    store._conn = sqlite3.connect(
        f"file:{store.path}?mode=ro", uri=True, isolation_level=None, check_same_thread=False
    )


# ------------------------------------------------------------------ schema on open
@pytest.mark.parametrize(
    "tamper",
    [
        # the table replaced by another one
        ("ALTER TABLE ratings RENAME TO ratings_old", "CREATE TABLE ratings (x INTEGER)"),
        # a column dropped
        ("ALTER TABLE ratings DROP COLUMN rater",),
        # a column added
        ("ALTER TABLE ratings ADD COLUMN extra TEXT NOT NULL DEFAULT ''",),
        # no table at all
        ("DROP TABLE ratings",),
    ],
    ids=["replaced", "dropped-column", "extra-column", "no-table"],
)
def test_store_with_right_application_id_but_wrong_schema_is_refused_on_open(
    tmp_path: Path, tamper: tuple[str, ...]
) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    _raw(path, *tamper)
    with pytest.raises(StoreError, match=r"^path: .*s\.db.*(schema version 1|no 'ratings')"):
        RatingStore(path, run_id="r")


def test_tagged_empty_file_without_table_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "tagged.db"
    _raw(
        path, f"PRAGMA application_id = {APPLICATION_ID}", f"PRAGMA user_version = {SCHEMA_VERSION}"
    )
    with pytest.raises(StoreError, match="^path:.*no 'ratings' table"):
        RatingStore(path)


def test_a_good_store_still_opens_and_keeps_its_rows(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    with RatingStore(path, run_id="r") as store:
        assert [(r.episode_id, r.rating, r.outcome.tolist()) for r in store.records()] == [
            ("ep-a", 7.0, [0.5, 1.5])
        ]


def test_declared_outcome_dim_must_match_the_stored_run(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)  # run "r" holds d = 2
    with pytest.raises(ShapeError, match=r"^outcome_dim: declared 3.*'r'.*2 entries"):
        RatingStore(path, run_id="r", outcome_dim=3)
    with RatingStore(path, run_id="r", outcome_dim=2) as store:
        assert store.outcome_dim == 2
    with RatingStore(path, run_id="other", outcome_dim=3) as store:  # another, empty run
        assert store.outcome_dim == 3


# ------------------------------------------------------------------ tampered rows
TAMPERED = [
    ("outcome = '[1.0, '", "outcome is not valid JSON", True),
    ("outcome = '[1.0]'", "outcome has 1 entries but outcome_dim is 2", True),
    ("outcome = '[NaN, 1.0]'", "NaN/inf", True),
    ("outcome = '[1e999, 1.0]'", "NaN/inf", True),
    ("outcome = '\"ab\"'", "expected a JSON list of numbers", True),
    ("outcome = '[true, 1.0]'", "expected a JSON list of numbers", True),
    ("outcome = '[\"a\", 1.0]'", "expected a JSON list of numbers", True),
    ("outcome_dim = 'x'", "outcome_dim is 'x'", True),
    ("outcome_dim = 0", "outcome_dim is 0", True),
    ("rating = 'good'", "rating is 'good'", True),
    ("time = 'noon'", "time is 'noon'", False),
    ("metadata = '{broken'", "metadata is not valid JSON", False),
    ("metadata = '[1, 2]'", "expected a JSON object", False),
]


@pytest.mark.parametrize(("assignment", "why", "in_load"), TAMPERED)
def test_tampered_rows_raise_store_error_naming_the_row(
    tmp_path: Path, assignment: str, why: str, in_load: bool
) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    _raw(path, f"UPDATE ratings SET {assignment}")
    row = r"^path: .*s\.db.* row id 1 \(episode_id 'ep-a', run_id 'r'\): "
    with RatingStore(path, run_id="r") as store:
        with pytest.raises(StoreError, match=row + ".*" + re.escape(why)):
            store.records()
        with pytest.raises(StoreError, match=row):
            store.records("all")
        out = tmp_path / "out.csv"
        with pytest.raises(StoreError, match=row):
            store.export_csv(out)
        assert not out.exists()
        if in_load:
            with pytest.raises(StoreError, match=row + ".*" + re.escape(why)):
                store.load()
        else:  # load() reads only outcome, outcome_dim and rating
            x, y = store.load()
            assert x.tolist() == [[0.5, 1.5]] and y.tolist() == [7.0]


def test_tampered_outcome_dim_fails_cleanly_on_add_and_outcome_dim(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    _raw(path, "UPDATE ratings SET outcome_dim = 'x'")
    with RatingStore(path, run_id="r") as store:
        with pytest.raises(StoreError, match="row id 1 .*outcome_dim is 'x'"):
            _ = store.outcome_dim
        with pytest.raises(StoreError, match="row id 1 .*outcome_dim is 'x'"):
            store.add([1.0, 2.0], 1.0, episode_id="b")
        assert len(store) == 1  # nothing was written


# ------------------------------------------------------------------ writability
def test_check_writable_passes_on_a_normal_store_and_writes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    with RatingStore(path, run_id="r") as store:
        assert store.check_writable() is None
        assert len(store) == 1 and store.records()[0].episode_id == "ep-a"
    with RatingStore(":memory:") as mem:
        mem.check_writable()


def test_check_writable_refuses_read_only_connections(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    store = RatingStore(path, run_id="r")
    _read_only(store)
    with pytest.raises(StoreError, match=r"^path: .*s\.db.*cannot be written.*readonly"):
        store.check_writable()
    assert len(store) == 1  # still readable
    store.close()
    with pytest.raises(StoreError, match="^path:.*closed"):
        store.check_writable()
    # PRAGMA query_only is SQLite's other read-only switch
    with RatingStore(path, run_id="r") as store:
        assert store._conn is not None
        store._conn.execute("PRAGMA query_only = 1")
        with pytest.raises(StoreError, match="^path:.*cannot be written"):
            store.check_writable()


def _snapshot(path: Path, copy: Path) -> None:
    """``VACUUM INTO`` ``copy``: SQLite's snapshot of a live store, in rollback-journal mode."""
    conn = sqlite3.connect(path)
    try:
        conn.execute(f"VACUUM INTO '{copy}'")
    finally:
        conn.close()


def test_a_read_only_snapshot_in_rollback_journal_mode_reads_and_exports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # every open switched the file to WAL, which a read-only file refused: the open failed
    path, copy = tmp_path / "s.db", tmp_path / "snap.db"
    _store_with_one_row(path)
    _snapshot(path, copy)
    before = copy.read_bytes()
    real_connect = sqlite3.connect
    monkeypatch.setattr(  # read-only, as chmod 0444 would make it for a user other than root
        sqlite3,
        "connect",
        lambda database, *a, **kw: real_connect(f"file:{database}?mode=ro", *a, uri=True, **kw),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no warning about the journal mode
        store = RatingStore(copy, run_id="r")
    with store:
        assert [(r.episode_id, r.rating) for r in store.records()] == [("ep-a", 7.0)]
        assert store.export_csv(tmp_path / "out.csv") == 1
        with pytest.raises(StoreError, match=r"^path: cannot write to .*snap\.db.*readonly"):
            store.add([0.0, 0.0], 1.0, episode_id="ep-b")
    monkeypatch.undo()
    assert copy.read_bytes() == before
    with RatingStore(copy, run_id="r") as store:  # writable: it becomes a WAL store
        assert store.journal_mode == "wal" and len(store) == 1


def test_a_store_path_in_a_missing_folder_or_naming_a_folder_says_so(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match=r"^path: folder '.*nope' does not exist$"):
        RatingStore(tmp_path / "nope" / "s.db")
    with pytest.raises(StoreError, match=r"^path: '.*' is a folder, expected a file path$"):
        RatingStore(tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(
    not (hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("setpriv")),
    reason="needs root and setpriv to make file modes apply",
)
def test_a_store_in_a_read_only_folder_names_the_folder(tmp_path: Path) -> None:
    # a cleanly closed WAL store has no -shm file, which SQLite must create to read it
    folder = tmp_path / "ro"
    folder.mkdir()
    _store_with_one_row(folder / "s.db")
    folder.chmod(0o555)
    try:
        code = (
            "from arl_wrappers.store import RatingStore\n"
            "from arl_wrappers.errors import StoreError\n"
            "try:\n"
            f"    RatingStore({str(folder / 's.db')!r})\n"
            "except StoreError as exc:\n"
            "    print(exc)\n"
        )
        nocap = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner"]
        out = subprocess.run(
            [*nocap, sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout
    finally:
        folder.chmod(0o755)
    assert re.match(r"^path: cannot open rating store .*: its folder '.*ro' is not writable", out)
    assert sorted(p.name for p in folder.iterdir()) == ["s.db"]


@pytest.mark.skipif(
    not (hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("setpriv")),
    reason="needs root and setpriv to make file modes apply",
)
def test_a_rollback_journal_store_in_a_read_only_folder_reads_but_is_not_writable(
    tmp_path: Path,
) -> None:
    # it opened and passed check_writable (that write needs no journal file), and the
    # first add then failed: a learner would have asked a person and lost the answer
    folder = tmp_path / "ro"
    folder.mkdir()
    _store_with_one_row(tmp_path / "s.db")
    _snapshot(tmp_path / "s.db", folder / "snap.db")
    folder.chmod(0o555)
    try:
        code = (
            "from arl_wrappers.store import RatingStore\n"
            "from arl_wrappers.errors import StoreError\n"
            f"store = RatingStore({str(folder / 'snap.db')!r}, run_id='r')\n"
            "print(len(store))\n"
            "try:\n"
            "    store.check_writable()\n"
            "except StoreError as exc:\n"
            "    print(exc)\n"
        )
        nocap = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner"]
        out = subprocess.run(
            [*nocap, sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.splitlines()
    finally:
        folder.chmod(0o755)
    assert out[0] == "1"
    assert re.match(r"^path: the rating store .*snap\.db' cannot be written: .*read-only", out[1])


# ------------------------------------------------------------------ export_csv
def test_export_csv_refuses_an_unknown_run_and_lists_the_runs(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _store_with_one_row(path)
    with RatingStore(path, run_id="b") as store:
        store.add([1.0], 2.0, episode_id="b0")
        out = tmp_path / "out.csv"
        out.write_text("keep me\n")
        with pytest.raises(StoreError, match=r"^run_id: no run 'nosuch'.*\['r', 'b'\]"):
            store.export_csv(out, run_id="nosuch")
        assert out.read_text() == "keep me\n"  # not replaced by an empty CSV
        # None (this run), a present run and "all" still work
        assert store.export_csv(out) == 1
        assert store.export_csv(out, run_id="r") == 1
        assert store.export_csv(out, run_id="all") == 2
    with RatingStore(path, run_id="fresh") as empty:  # this store's own, empty run
        assert empty.export_csv(out) == 0
        assert empty.export_csv(out, run_id="fresh") == 0
        with open(out, newline="", encoding="utf-8") as fh:
            assert list(csv.reader(fh)) == [
                ["id", "run_id", "episode_id", "rating", "rater", "time", "metadata"]
            ]


@pytest.mark.parametrize("suffix", ["", "-wal", "-shm", "-journal"])
def test_export_csv_refuses_the_store_own_files(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path, run_id="r") as store:
        store.add([1.0], 2.0, episode_id="e0")
        target = tmp_path / f"s.db{suffix}"
        before = target.read_bytes() if target.exists() else None
        with pytest.raises(StoreError, match="^path: .*own file"):
            store.export_csv(target)
        assert (target.read_bytes() if target.exists() else None) == before
    with RatingStore(path, run_id="r") as again:  # the ratings are still there
        assert [r.rating for r in again.records()] == [2.0]


def test_export_csv_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path, run_id="r") as store:
        for i in range(5):
            store.add([float(i)], float(i), episode_id=f"e{i}")
        out = tmp_path / "out.csv"
        store.export_csv(out)
        before = out.read_bytes()
        real_writer = csv.writer

        class FailingWriter:
            def __init__(self, fh: Any) -> None:
                self.inner, self.rows = real_writer(fh), 0

            def writerow(self, row: list[Any]) -> None:
                self.rows += 1
                if self.rows == 3:
                    raise OSError(28, "No space left on device")
                self.inner.writerow(row)

        monkeypatch.setattr(store_module.csv, "writer", FailingWriter)
        with pytest.raises(StoreError, match=r"^path: .*out\.csv.*No space left"):
            store.export_csv(out)
        assert out.read_bytes() == before  # the earlier export is intact
        assert sorted(p.name for p in tmp_path.iterdir() if "out.csv" in p.name) == ["out.csv"]


# ------------------------------------------------------------------ add edge cases
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"episode_id": "bad\ud800id"}, "episode_id"),
        ({"rater": "\udfff"}, "rater"),
        ({"rating": 10**400}, "rating"),
        ({"time": 10**400}, "time"),
    ],
)
def test_add_refuses_unstorable_text_and_huge_ints(kwargs: dict[str, Any], name: str) -> None:
    with RatingStore(":memory:") as store:
        args: dict[str, Any] = {"episode_id": "e", "rating": 1.0} | kwargs
        rating = args.pop("rating")
        with pytest.raises(ValueRangeError, match=rf"^{name}:"):
            store.add([0.0], rating, **args)
        assert len(store) == 0


def test_add_episode_refuses_mutated_episodes_and_bad_metadata() -> None:
    with RatingStore(":memory:") as store:
        ep = Episode(outcome=[1.0], episode_id="e", true_return=1.0)
        ep.true_return = "lots"  # type: ignore[assignment]  # dataclasses are not frozen
        with pytest.raises(ValueRangeError, match="^episode: true_return"):
            store.add_episode(ep, 1.0)
        ep = Episode(outcome=[1.0], episode_id="e")
        ep.episode_id = 5  # type: ignore[assignment]
        with pytest.raises(ValueRangeError, match="^episode: episode_id"):
            store.add_episode(ep, 1.0)
        with pytest.raises(ValueRangeError, match="^metadata"):
            store.add_episode(Episode(outcome=[1.0]), 1.0, metadata=[1, 2])  # type: ignore[arg-type]
        assert len(store) == 0


# ------------------------------------------------------------------ properties
ARGUMENTS = ("outcome", "rating", "episode_id", "rater", "metadata", "time")
VALID: dict[str, Any] = {
    "outcome": [0.25, -1.5],
    "rating": 3.0,
    "episode_id": "ok",
    "rater": "r",
    "metadata": None,
    "time": 5.0,
}
floats = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(-1e6, 1e6)
huge_ints = st.integers(min_value=-(10**400), max_value=10**400)
numbers = st.one_of(floats, finite, huge_ints, st.booleans())
json_leaf = st.one_of(st.none(), st.booleans(), st.integers(), floats, st.text(max_size=5))
bad_leaf = st.sampled_from([object(), {1, 2}, b"raw", complex(1, 2), Path("p")])
meta_values = st.recursive(
    st.one_of(json_leaf, bad_leaf),
    lambda inner: st.one_of(
        st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=3), inner, max_size=3)
    ),
    max_leaves=6,
)
metadata_values = st.one_of(
    st.none(),
    st.dictionaries(
        st.one_of(st.text(max_size=3), st.integers(), st.tuples(st.integers())),
        meta_values,
        max_size=3,
    ),
    st.lists(st.integers(), max_size=2),
)
ADD_STRATEGIES: dict[str, Any] = {
    "outcome": st.one_of(
        st.lists(finite, min_size=2, max_size=2),
        st.lists(floats, min_size=0, max_size=3),
        st.lists(st.lists(floats, min_size=1, max_size=2), min_size=1, max_size=2),
        st.lists(huge_ints, min_size=2, max_size=2),
        st.text(max_size=3),
        st.none(),
        numbers,
    ),
    "rating": st.one_of(numbers, st.text(max_size=4), st.none()),
    "episode_id": st.one_of(st.text(max_size=6), st.integers(), st.none()),
    "rater": st.one_of(st.text(max_size=6), st.integers()),
    "metadata": metadata_values,
    "time": st.one_of(floats, finite, huge_ints),
}


def _overrides(data: st.DataObject, strategies: dict[str, Any]) -> dict[str, Any]:
    """Zero to two arguments replaced by drawn values, the others left valid."""
    names = data.draw(st.lists(st.sampled_from(sorted(strategies)), max_size=2, unique=True))
    return {name: data.draw(strategies[name], label=name) for name in names}


def _add(store: RatingStore, args: dict[str, Any]) -> Any:
    kw = dict(args)
    return store.add(kw.pop("outcome"), kw.pop("rating"), **kw)


def _refused_argument(exc: ARLError, names: tuple[str, ...]) -> str:
    found = [n for n in names if str(exc).startswith(f"{n}:")]
    assert found, f"error does not start with an argument name: {exc}"
    return found[0]


@settings(max_examples=50, deadline=None)
@given(st.data(), st.sampled_from([None, (-10.0, 10.0)]))
def test_property_add_accepts_or_names_a_bad_argument_and_stores_nothing(
    data: st.DataObject, rating_range: tuple[float, float] | None
) -> None:
    args = VALID | _overrides(data, ADD_STRATEGIES)
    with RatingStore(":memory:", rating_range=rating_range) as store:
        store.add([0.0, 0.0], 0.0, episode_id="first")  # fixes d = 2
        try:
            rec = _add(store, args)
        except ARLError as exc:
            name = _refused_argument(exc, ARGUMENTS)
            event(f"refused: {name}")
            assert len(store) == 1  # nothing was stored
            # the named argument alone, with every other argument valid, is refused too
            with pytest.raises(ARLError, match=rf"^{name}:"):
                _add(store, VALID | {name: args[name]})
            assert len(store) == 1
        else:
            event("accepted")
            assert len(store) == 2
            assert store.records()[-1] == rec
            assert rec.outcome.shape == (2,) and np.all(np.isfinite(rec.outcome))
            np.testing.assert_array_equal(rec.outcome, np.asarray(args["outcome"], dtype=float))
            assert rec.rating == float(args["rating"]) and math.isfinite(rec.rating)
            assert rec.time == float(args["time"]) and rec.episode_id == args["episode_id"]
            if rating_range is not None:
                assert rating_range[0] <= rec.rating <= rating_range[1]
            x, y = store.load()
            assert x.shape == (2, 2) and y[-1] == rec.rating


EPISODE_STRATEGIES: dict[str, Any] = {
    "outcome": st.one_of(
        st.lists(finite, min_size=2, max_size=2),
        st.lists(floats, min_size=1, max_size=3),
        st.just([[1.0, 2.0]]),
        st.text(max_size=2),
    ),
    "episode_id": st.one_of(st.text(max_size=4), st.integers(), st.none()),
    "true_return": st.one_of(st.none(), floats, huge_ints, st.text(max_size=3)),
    "rating": st.one_of(numbers, st.none()),
    "metadata": metadata_values,
}
EPISODE_VALID: dict[str, Any] = {
    "outcome": [1.0, 2.0],
    "episode_id": "e",
    "true_return": 4.0,
    "rating": 2.0,
    "metadata": {"it": 1},
}


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_property_add_episode_accepts_or_refuses_naming_the_argument(
    data: st.DataObject,
) -> None:
    args = EPISODE_VALID | _overrides(data, EPISODE_STRATEGIES)
    ep = Episode(outcome=[0.0, 0.0], episode_id="e")
    # the fields of a (mutable) Episode can be replaced after construction
    ep.outcome, ep.episode_id, ep.true_return = (
        args["outcome"],
        args["episode_id"],
        args["true_return"],
    )
    with tempfile.TemporaryDirectory() as tmp, RatingStore(Path(tmp) / "p.db") as store:
        store.add([0.0, 0.0], 0.0, episode_id="first")
        try:
            rec = store.add_episode(ep, args["rating"], metadata=args["metadata"])
        except ARLError as exc:
            name = _refused_argument(exc, ("episode", "outcome", "rating", "metadata"))
            event(f"refused: {name}")
            assert len(store) == 1
        else:
            event("accepted")
            assert len(store) == 2 and store.records()[-1] == rec
            assert isinstance(args["episode_id"], str) and rec.episode_id == args["episode_id"]
            np.testing.assert_array_equal(rec.outcome, args["outcome"])
            want = dict(args["metadata"] or {})
            if args["true_return"] is not None:
                want.setdefault("true_return", float(args["true_return"]))
            assert rec.metadata == {str(k): v for k, v in want.items()}
