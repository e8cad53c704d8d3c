"""RatingStore registers raters (``raters`` table): one url-safe token per name."""

from __future__ import annotations

import json
import re
import sqlite3
import threading
from pathlib import Path
from typing import Any

import pytest

from arl_wrappers.errors import StoreError, ValueRangeError
from arl_wrappers.store import RatingStore

TOKEN = re.compile(r"^[A-Za-z0-9_-]{22}$")  # secrets.token_urlsafe(16)


def _rows(path: Path) -> list[tuple[Any, ...]]:
    conn = sqlite3.connect(path)
    try:
        return conn.execute(
            "SELECT name, token, time, metadata FROM raters ORDER BY rowid"
        ).fetchall()
    finally:
        conn.close()


def test_tokens_are_unique_stable_per_name_and_look_up_their_rater(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    names = ["alice", "bob", "Zoë 山田", "x" * 200, "carol smith"]
    with RatingStore(path, run_id="one") as store:
        tokens = [store.add_rater(name) for name in names]
        assert all(TOKEN.match(t) for t in tokens)
        assert len(set(tokens)) == len(names)
        assert [store.add_rater(name) for name in names] == tokens  # stable per name
        assert store.raters() == names  # in the order they were added
        for name, token in zip(names, tokens, strict=True):
            assert store.rater_for_token(token) == name
    # another run, another connection: raters belong to the file, not to a run
    with RatingStore(path, run_id="two") as store:
        assert store.add_rater("alice") == tokens[0]
        assert store.rater_for_token(tokens[1]) == "bob"
        assert store.raters() == names
        assert store.add_rater("dave") not in tokens
    assert [r[0] for r in _rows(path)] == [*names, "dave"]


def test_unknown_tokens_give_none(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "r.db") as store:
        token = store.add_rater("alice")
        assert store.rater_for_token(token + "x") is None
        assert store.rater_for_token(token[:-1]) is None
        assert store.rater_for_token(token.upper() if token != token.upper() else "A" * 22) is None
        assert store.rater_for_token("") is None
        assert store.rater_for_token(None) is None
        assert store.rater_for_token("alice") is None  # a name is not a token
        assert store.rater_for_token("' OR 1=1 --") is None
        with pytest.raises(ValueRangeError, match="^token: expected a string"):
            store.rater_for_token(123)  # type: ignore[arg-type]


def test_metadata_is_stored_with_a_new_rater_only(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    with RatingStore(path) as store:
        store.add_rater("alice", {"email": "a@example.org", "level": 2})
        store.add_rater("alice", {"email": "changed"})  # known name: left as it was
        store.add_rater("bob")
        with pytest.raises(ValueRangeError, match="^metadata:"):
            store.add_rater("carol", {"x": object()})
        with pytest.raises(ValueRangeError, match="^metadata:"):
            store.add_rater("carol", ["x"])  # type: ignore[arg-type]
    rows = _rows(path)
    assert [(r[0], json.loads(r[3])) for r in rows] == [
        ("alice", {"email": "a@example.org", "level": 2}),
        ("bob", {}),
    ]
    assert all(isinstance(r[2], float) and r[2] > 1e9 for r in rows)


BAD_NAMES = [
    ("", "non-empty"),
    ("   ", "non-blank"),
    ("a\nb", "control characters"),
    ("\x00", "control characters"),
    ("tab\there", "control characters"),
    ("del\x7f", "control characters"),
    ("x" * 201, "at most 200 characters"),
    ("\ud800", "valid unicode"),
    (None, "non-empty string"),
    (42, "non-empty string"),
    (b"alice", "non-empty string"),
]


@pytest.mark.parametrize(("name", "why"), BAD_NAMES)
def test_bad_names_are_refused_naming_name_and_store_nothing(
    tmp_path: Path, name: Any, why: str
) -> None:
    path = tmp_path / "r.db"
    with RatingStore(path) as store:
        with pytest.raises(ValueRangeError, match=f"^name: .*{why}"):
            store.add_rater(name)
        assert store.raters() == []
    assert _rows(path) == []


def test_answers_need_no_registered_rater(tmp_path: Path) -> None:
    """No foreign key ties ratings or comparisons to the raters table."""
    path = tmp_path / "r.db"
    with RatingStore(path) as store:
        store.add_rater("alice")
        store.add([1.0], 2.0, episode_id="e", rater="someone else")
        store.add_comparison([1.0], [2.0], 1.0, rater="nobody registered")
        assert [r.rater for r in store.records()] == ["someone else"]
        assert [c.rater for c in store.comparisons()] == ["nobody registered"]
        assert store.raters() == ["alice"]


def test_two_connections_adding_the_same_names_at_once_agree(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    RatingStore(path).close()
    names = [f"rater-{i}" for i in range(40)]
    results: dict[int, list[str]] = {}
    barrier = threading.Barrier(2)

    def register(k: int) -> None:
        with RatingStore(path, run_id=f"run-{k}") as store:  # its own connection
            barrier.wait()
            results[k] = [store.add_rater(name) for name in (names if k else names[::-1])]

    threads = [threading.Thread(target=register, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert results[0][::-1] == results[1]  # the same token for each name
    rows = _rows(path)
    assert sorted(r[0] for r in rows) == sorted(names)  # one row per name
    assert len({r[1] for r in rows}) == len(names)


def test_a_closed_store_refuses_raters(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "r.db")
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.add_rater("alice")
    with pytest.raises(StoreError, match="closed"):
        store.rater_for_token("abc")
    with pytest.raises(StoreError, match="closed"):
        store.raters()


def test_in_memory_store_has_raters() -> None:
    with RatingStore(":memory:") as store:
        token = store.add_rater("alice")
        assert store.rater_for_token(token) == "alice" and store.raters() == ["alice"]
