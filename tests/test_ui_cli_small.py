"""Small audit fixes: decimal-only rating text, WebOracle rater names, comparison counts
in ``arl ratings list`` and ``arl ratings export --what comparisons``."""

from __future__ import annotations

import csv
import importlib.util
import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from test_hardening_cli import _call

from arl_wrappers.episode import Episode
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.store import RatingStore
from arl_wrappers.ui import WebOracle
from arl_wrappers.ui._queries import parse_rating

#: the page's server needs the ``ui`` extra
_web = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("fastapi", "uvicorn", "jinja2")),
    reason="needs the ui extra (fastapi, uvicorn, jinja2)",
)


# ------------------------------------------------------------------ helpers
def _api(port: int, path: str, token: str, body: Any = None) -> tuple[int, dict[str, Any]]:
    """One JSON request to the page's API: ``(status, JSON reply)``."""
    from test_ui_web import request  # here: that module needs the ui extra

    status, out, _ = request(port, path, body, token=token)
    return status, json.loads(out)


# ------------------------------------------------------------------ 1. rating text
@pytest.mark.parametrize("text", ["5_0", "1_0", "1e3", "1E0", "0x5", "\uff15", "inf", ""])
def test_parse_rating_refuses_text_that_is_not_plain_decimal(text: str) -> None:
    value, why = parse_rating(text, (0.0, 10.0))
    assert value is None
    assert why == f"rating: expected a number in [0, 10], got {text!r} (not a decimal number)"


@pytest.mark.parametrize(
    ("raw", "expected"),
    [(" 7.5 ", 7.5), ("7", 7.0), ("+3", 3.0), (".5", 0.5), ("10.", 10.0), (7.5, 7.5), (0, 0.0)],
)
def test_parse_rating_keeps_numbers_and_decimal_text(raw: Any, expected: float) -> None:
    assert parse_rating(raw, (0.0, 10.0)) == (expected, None)


@_web
def test_underscore_rating_over_http_is_refused_and_decimal_text_stored(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "r.db", run_id="web", outcome_dim=2)
    oracle = WebOracle(
        store, rating_range=(0, 10), print_fn=None, timeout=30, media_dir=tmp_path / "m"
    )
    oracle.start()
    try:
        port, token = oracle.server.port, oracle.token
        result: list[Any] = []
        job = threading.Thread(
            target=lambda: result.append(oracle.rate(Episode(outcome=[0.5, 1.5], episode_id="e1")))
        )
        job.start()
        deadline = time.monotonic() + 20
        query = None
        while query is None and time.monotonic() < deadline:
            query = _api(port, "/api/state", token)[1]["query"]
            time.sleep(0.02)
        assert query is not None
        for text in ("5_0", "1e1"):  # float() reads 50.0 and 10.0
            status, reply = _api(
                port, "/api/rate", token, {"query_id": query["id"], "rating": text}
            )
            assert status == 422
            assert reply["detail"].startswith("rating: expected a number in [0, 10], got ")
            assert repr(text) in reply["detail"]
        assert len(store) == 0 and job.is_alive()
        status, reply = _api(port, "/api/rate", token, {"query_id": query["id"], "rating": "7.5"})
        assert status == 200 and reply["rating"] == 7.5
        job.join(10)
        assert result == [7.5]
        assert [r.rating for r in store.records()] == [7.5]
    finally:
        oracle.close()
        store.close()


# ------------------------------------------------------------------ 2. rater names
@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ("ann\x07", "^raters: expected no control characters, got 'ann\\\\x07'$"),
        ("a\nb", "^raters: expected no control characters"),
        ("x" * 201, "^raters: expected at most 200 characters, got 201$"),
    ],
)
@pytest.mark.parametrize("with_store", [False, True])
@_web
def test_web_oracle_refuses_rater_names_the_store_refuses(
    tmp_path: Path, bad: str, message: str, with_store: bool
) -> None:
    media = tmp_path / "media"
    store = RatingStore(tmp_path / "r.db", run_id="web") if with_store else None
    try:
        with pytest.raises(ConfigurationError, match=message):
            WebOracle(store, raters=["ann", bad], print_fn=None, media_dir=media)
        assert not media.exists()  # nothing was started
        if store is not None:
            assert store.raters() == []  # "ann" was not registered before the refusal
    finally:
        if store is not None:
            store.close()


@_web
def test_web_oracle_accepts_a_200_character_rater_name(tmp_path: Path) -> None:
    name = "x" * 200
    with RatingStore(tmp_path / "r.db", run_id="web") as store:
        oracle = WebOracle(store, raters=["ann", name], print_fn=None, media_dir=tmp_path / "m")
        try:
            assert oracle.raters == ["ann", name]
            assert sorted(store.raters()) == sorted(["ann", name])
        finally:
            oracle.close()


# ------------------------------------------------------------------ 3. the CLI
def _comparison_store(db: Path) -> None:
    """Run ``cmp``: 3 comparisons, no ratings; run ``mix``: 1 rating, 1 comparison."""
    with RatingStore(db, run_id="cmp") as store:
        for label in (1.0, 0.0, 0.5):
            store.add_comparison([0.0, 1.0], [1.0, 0.0], label, "ea", "eb", rater="ann")
    with RatingStore(db, run_id="mix") as store:
        store.add([0.5, 0.5], 4.0, episode_id="e0", rater="bo")
        store.add_comparison([0.5, 0.5], [2.0, 2.0], 0.0, "e0", "e1", rater="bo")


def test_ratings_list_counts_comparisons(tmp_path: Path) -> None:
    db = tmp_path / "r.db"
    _comparison_store(db)
    code, out, err = _call(["ratings", "list", "--store", str(db)])
    assert code == 0, err
    assert out.splitlines() == ["mix\t1 ratings, 1 comparisons", "cmp\t0 ratings, 3 comparisons"]
    code, out, _ = _call(["ratings", "list", "--store", str(db), "--run-id", "cmp"])
    assert code == 0 and out.splitlines() == ["cmp\t0 ratings, 3 comparisons"]
    code, _, err = _call(["ratings", "list", "--store", str(db), "--what", "comparisons"])
    assert code == 2 and "--what: only with export" in err


def test_ratings_export_what_comparisons(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    db = tmp_path / "r.db"
    _comparison_store(db)
    out_csv = tmp_path / "c.csv"
    argv = ["ratings", "export", "--store", str(db), "--what", "comparisons"]
    code, out, err = _call([*argv, "--run-id", "cmp", "--out", str(out_csv)])
    assert code == 0, err
    assert out.strip() == f"wrote 3 comparisons to {out_csv}"
    rows = list(csv.DictReader(out_csv.open()))
    assert [float(r["label"]) for r in rows] == [1.0, 0.0, 0.5]
    assert [(r["episode_a"], r["episode_b"], r["rater"]) for r in rows] == [("ea", "eb", "ann")] * 3
    assert [float(r["a_1"]) for r in rows] == [1.0] * 3
    # the default file name, every run
    monkeypatch.chdir(tmp_path)
    code, out, err = _call(argv)
    assert code == 0, err
    assert out.strip() == "wrote 4 comparisons to comparisons.csv"
    rows = list(csv.DictReader((tmp_path / "comparisons.csv").open()))
    assert [r["run_id"] for r in rows] == ["cmp"] * 3 + ["mix"]
    # ratings stay the default
    code, out, err = _call(["ratings", "export", "--store", str(db)])
    assert code == 0 and out.strip() == "wrote 1 ratings to ratings.csv", err
    assert [float(r["rating"]) for r in csv.DictReader((tmp_path / "ratings.csv").open())] == [4.0]
