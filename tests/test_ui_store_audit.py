"""Audit fixes of the rating store and the web page: media copies, concurrent opening,
media folder after ``attach``, other runs' videos, metadata checked before asking,
``arl reproduce --list`` flags, "who answered" on the waiting page, token lookup."""

from __future__ import annotations

import json
import math
import secrets
import sqlite3
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from test_ui_web import request  # noqa: E402

from arl_wrappers import Episode, RatingStore  # noqa: E402
from arl_wrappers.cli import main  # noqa: E402
from arl_wrappers.errors import StoreError, ValueRangeError  # noqa: E402
from arl_wrappers.ui import RatingServer, WebOracle  # noqa: E402
from arl_wrappers.ui._http import default_media_dir  # noqa: E402
from arl_wrappers.ui.replay import EpisodeRenderer  # noqa: E402

APP_JS = Path(__file__).resolve().parents[1] / "arl_wrappers" / "ui" / "static" / "app.js"


# --------------------------------------------------------------------- helpers
def get(port: int, path: str, token: str, body: Any = None) -> tuple[int, bytes]:
    """One request to the local server (POST with a JSON ``body``): status and body."""
    return request(port, path, body, token=token)[:2]


def api(port: int, path: str, token: str, body: Any = None) -> tuple[int, dict[str, Any]]:
    status, out = get(port, path, token, body)
    return status, json.loads(out)


def wait_for_query(oracle: WebOracle, token: str | None = None) -> dict[str, Any]:
    token = token or oracle.token
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        if oracle.server.running:
            _, state = api(oracle.server.port, "/api/state", token)
            if state["query"] is not None:
                return state["query"]
        time.sleep(0.02)
    raise AssertionError("no query was put on the page")


class Asking:
    """Runs ``call()`` (``oracle.rate``/``compare``) in a thread, as the learner would."""

    def __init__(self, call: Callable[[], Any]) -> None:
        self.result: list[Any] = []
        self.thread = threading.Thread(target=lambda: self.result.append(call()), daemon=True)
        self.thread.start()

    def value(self) -> Any:
        self.thread.join(10.0)
        assert not self.thread.is_alive(), "the oracle did not return"
        return self.result[0]


def ep(episode_id: str, x: float = 1.0) -> Episode:
    return Episode(outcome=np.array([x, 2.0 * x]), episode_id=episode_id)


# --------------------------------------------- 1. copies of a custom renderer's files
def test_custom_renderer_files_of_one_name_are_copied_per_episode(tmp_path: Path) -> None:
    """A renderer writing ``<folder of the episode>/replay.gif`` for every episode:
    each side of a comparison shows its own video, and a stored video is not
    overwritten by a later one of the same episode id."""
    content = {"A": b"GIF89a-A", "B": b"GIF89a-B"}

    def renderer(episode: Episode) -> Path:
        folder = tmp_path / "render" / episode.episode_id
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "replay.gif"
        path.write_bytes(content[episode.episode_id])
        return path

    store = RatingStore(tmp_path / "r.db", run_id="r")
    oracle = WebOracle(store, renderer=renderer, print_fn=None, timeout=20)
    try:
        asking = Asking(lambda: oracle.compare(ep("A"), ep("B", 3.0)))
        q = wait_for_query(oracle)
        port, token = oracle.server.port, oracle.token
        assert q["a"]["video"]["url"] == "/media/A.gif"
        assert q["b"]["video"]["url"] == "/media/B.gif"
        assert get(port, q["a"]["video"]["url"], token) == (200, b"GIF89a-A")
        assert get(port, q["b"]["video"]["url"], token) == (200, b"GIF89a-B")
        assert api(port, "/api/compare", token, {"query_id": q["id"], "label": 1.0})[0] == 200
        assert asking.value() == 1.0
        # episode A again, rendered differently: A.gif (named by a stored answer) is kept
        content["A"] = b"GIF89a-A-again"
        asking = Asking(lambda: oracle.rate(ep("A")))
        q = wait_for_query(oracle)
        assert q["video"]["url"] == "/media/A-2.gif"
        assert api(port, "/api/rate", token, {"query_id": q["id"], "rating": 40})[0] == 200
        assert asking.value() == 40.0
    finally:
        oracle.close()
    comparison = store.comparisons()[0]
    assert (comparison.metadata["video_a"], comparison.metadata["video_b"]) == ("A.gif", "B.gif")
    assert store.records()[0].metadata["video"] == "A-2.gif"
    media = default_media_dir(store)
    assert (media / "A.gif").read_bytes() == b"GIF89a-A"
    assert (media / "B.gif").read_bytes() == b"GIF89a-B"
    assert (media / "A-2.gif").read_bytes() == b"GIF89a-A-again"
    store.close()


# ----------------------------------------------- 2. several processes open a new store
class _Rows:
    """The rows of a statement already read to its end (its read lock released)."""

    def __init__(self, rows: list[Any]) -> None:
        self._rows = rows

    def fetchone(self) -> Any:
        return self._rows[0] if self._rows else None

    def fetchall(self) -> list[Any]:
        return self._rows


def test_a_store_created_between_header_reads_is_not_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Another process creates the store (tables and application_id, one commit) just
    after this one read the application_id: the header is read in one transaction,
    so the file is not taken for another application's database."""
    path = tmp_path / "new.db"
    real_connect = sqlite3.connect
    fired: list[str] = []

    def other_process_creates_it() -> None:
        fired.append("creating")  # its own connection is a plain one
        other = RatingStore(path, run_id="other")
        other.add([1.0], 1.0, episode_id="e0")
        other.close()
        fired.append("created")

    class Interleaved(sqlite3.Connection):
        seen_app_id = False

        def execute(self, sql: str, *args: Any) -> Any:  # type: ignore[override]
            cursor = super().execute(sql, *args)
            if sql.startswith("PRAGMA application_id"):
                self.seen_app_id = True
            if self.seen_app_id and not self.in_transaction and not fired:
                # the first moment the other process can commit after this one read
                # the application_id (once the header's transaction, if any, ended)
                rows = _Rows(cursor.fetchall())
                other_process_creates_it()
                return rows
            return cursor

    def connect(*args: Any, **kwargs: Any) -> sqlite3.Connection:
        if not fired:
            kwargs["factory"] = Interleaved
        return real_connect(*args, **kwargs)

    monkeypatch.setattr(sqlite3, "connect", connect)
    store = RatingStore(path, run_id="r")  # was: "not an arl_wrappers rating store"
    try:
        assert fired == ["creating", "created"]
        store.add([2.0], 2.0, episode_id="e1")
        assert sorted(store.runs()) == ["other", "r"]
        assert [r.episode_id for r in store.records("all")] == ["e0", "e1"]
    finally:
        store.close()


def test_opening_retries_a_switch_to_wal_that_found_the_file_locked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SQLite takes the exclusive lock of the switch to WAL without its busy handler:
    a process opening a brand-new file that another one is opening got "database is
    locked" at once. The switch is retried (here it fails twice, then works)."""
    real_connect = sqlite3.connect
    refused: list[str] = []

    class LockedAtFirst(sqlite3.Connection):
        def execute(self, sql: str, *args: Any) -> Any:  # type: ignore[override]
            if sql.startswith("PRAGMA journal_mode = WAL") and len(refused) < 2:
                refused.append(sql)
                raise sqlite3.OperationalError("database is locked")
            return super().execute(sql, *args)

    def connect(*args: Any, **kwargs: Any) -> sqlite3.Connection:
        kwargs["factory"] = LockedAtFirst
        return real_connect(*args, **kwargs)

    monkeypatch.setattr(sqlite3, "connect", connect)
    path = tmp_path / "r.db"
    with RatingStore(path, run_id="r") as store:  # was: StoreError "database is locked"
        store.add([1.0], 3.0, episode_id="e")
        assert [r.rating for r in store.records()] == [3.0]
    assert len(refused) == 2
    monkeypatch.setattr(sqlite3, "connect", real_connect)
    conn = sqlite3.connect(str(path))
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()


def test_a_switch_to_wal_failing_otherwise_is_not_retried(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_connect = sqlite3.connect
    tries: list[str] = []

    class Broken(sqlite3.Connection):
        def execute(self, sql: str, *args: Any) -> Any:  # type: ignore[override]
            if sql.startswith("PRAGMA journal_mode = WAL"):
                tries.append(sql)
                raise sqlite3.OperationalError("disk I/O error")
            return super().execute(sql, *args)

    monkeypatch.setattr(
        sqlite3, "connect", lambda *a, **k: real_connect(*a, **{**k, "factory": Broken})
    )
    with pytest.raises(StoreError, match=r"^path: cannot open rating store .*disk I/O error"):
        RatingStore(tmp_path / "r.db", run_id="r")
    assert len(tries) == 1


def test_a_foreign_sqlite_database_is_still_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    conn = sqlite3.connect(str(path))
    conn.execute("CREATE TABLE t (x INTEGER)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"^path:.*not an arl_wrappers rating store"):
        RatingStore(path, run_id="r")
    conn = sqlite3.connect(str(path))  # left as it was
    assert conn.execute("PRAGMA application_id").fetchone()[0] == 0
    assert [r[0] for r in conn.execute("SELECT name FROM sqlite_master")] == ["t"]
    conn.close()


# ----------------------------------------- 3. attach() gives the store's media folder
def test_attach_moves_videos_to_the_stores_media_folder(tmp_path: Path) -> None:
    source = tmp_path / "elsewhere"
    source.mkdir()

    def renderer(episode: Episode) -> Path:
        path = source / f"{episode.episode_id}.gif"
        path.write_bytes(b"GIF89a-" + episode.episode_id.encode())
        return path

    store = RatingStore(tmp_path / "r.db", run_id="run1")
    oracle = WebOracle(None, renderer=renderer, print_fn=None, timeout=20)
    temporary = oracle.media_dir
    assert temporary.is_dir()
    oracle.attach(types.SimpleNamespace(store=store, model=None, iteration=0))
    assert oracle.store is store
    assert oracle.media_dir == oracle.server.media_dir == tmp_path / "r-media" / "run1"
    assert not temporary.exists()
    try:
        asking = Asking(lambda: oracle.rate(ep("e1")))
        q = wait_for_query(oracle)
        status, body = api(
            oracle.server.port, "/api/rate", oracle.token, {"query_id": q["id"], "rating": 50}
        )
        assert (status, body["status"]) == (200, "saved")
        assert asking.value() == 50.0
    finally:
        oracle.close()
    video = store.records()[0].metadata["video"]
    assert video == "e1.gif"
    assert (tmp_path / "r-media" / "run1" / "e1.gif").read_bytes() == b"GIF89a-e1"
    store.close()


def test_attach_moves_the_default_renderer_too(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "s.db", run_id="x")
    oracle = WebOracle(None, print_fn=None)
    try:
        assert isinstance(oracle.renderer, EpisodeRenderer)
        oracle.attach(types.SimpleNamespace(store=store, model=None, iteration=0))
        assert oracle.renderer.media_dir == tmp_path / "s-media" / "x"
    finally:
        oracle.close()
    assert (tmp_path / "s-media" / "x").is_dir()  # not removed as a temporary folder
    store.close()


def test_attach_keeps_a_given_media_dir(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "s.db", run_id="x")
    oracle = WebOracle(None, print_fn=None, media_dir=tmp_path / "mine", renderer=lambda e: None)
    oracle.attach(types.SimpleNamespace(store=store, model=None, iteration=0))
    assert oracle.media_dir == oracle.server.media_dir == tmp_path / "mine"
    oracle.close()
    store.close()


# ------------------------------------------- 4. another run's rating and its video
def _two_runs(tmp_path: Path) -> Path:
    path = tmp_path / "r.db"
    for run in ("A", "B"):
        folder = tmp_path / "r-media" / run
        folder.mkdir(parents=True)
        (folder / "it0-0.gif").write_bytes(b"GIF89a-run" + run.encode())
        s = RatingStore(path, run_id=run)
        s.add([1.0, 2.0], 5.0, episode_id="it0-0", metadata={"video": "it0-0.gif"})
        s.close()
    return path


def test_oracle_page_gives_another_runs_rating_no_link_to_this_runs_video(
    tmp_path: Path,
) -> None:
    store = RatingStore(_two_runs(tmp_path), run_id="B")
    oracle = WebOracle(store, print_fn=None, renderer=lambda e: None)
    oracle.start()
    try:
        port, token = oracle.server.port, oracle.token
        status, body = api(port, "/api/ratings?run=all", token)
        assert status == 200
        urls = {r["run_id"]: r["video_url"] for r in body["ratings"]}
        assert urls == {"A": None, "B": "/media/it0-0.gif"}
        assert get(port, "/media/it0-0.gif", token) == (200, b"GIF89a-runB")
    finally:
        oracle.close()
        store.close()


def test_browsing_links_each_runs_rating_to_its_own_video(tmp_path: Path) -> None:
    path = _two_runs(tmp_path)
    store = RatingStore(path, run_id="A")
    server = RatingServer(store, media_dir=tmp_path / "r-media", token="t" * 24)
    server.start()
    try:
        _, body = api(server.port, "/api/ratings?run=all", server.token)
        urls = {r["run_id"]: r["video_url"] for r in body["ratings"]}
        assert urls == {"A": "/media/A/it0-0.gif", "B": "/media/B/it0-0.gif"}
        assert get(server.port, urls["A"], server.token) == (200, b"GIF89a-runA")
        assert get(server.port, urls["B"], server.token) == (200, b"GIF89a-runB")
    finally:
        server.close()
        store.close()


# --------------------------------------- 5. metadata the store would refuse, refused first
@pytest.mark.parametrize(
    ("metadata", "why"),
    [
        ({"score": math.nan}, "Out of range float"),
        ({"src": Path("/x")}, "PosixPath|WindowsPath"),
        (["not", "a", "dict"], "expected a dict or None"),
    ],
    ids=["nan", "path", "list"],
)
def test_metadata_the_store_refuses_is_refused_before_anyone_is_asked(
    tmp_path: Path, metadata: Any, why: str
) -> None:
    store = RatingStore(tmp_path / "r.db", run_id="r")
    shown: list[str] = []
    oracle = WebOracle(store, renderer=lambda e: None, print_fn=shown.append, timeout=2)
    try:
        with pytest.raises(ValueRangeError, match=rf"^metadata: .*({why})"):
            oracle.rate(ep("e1"), metadata=metadata)
        with pytest.raises(ValueRangeError, match=rf"^metadata: .*({why})"):
            oracle.compare(ep("e1"), ep("e2", 2.0), metadata=metadata)
        state = oracle.state()
        assert state["query"] is None
        assert state["progress"]["queries"] == 0
        assert shown == []  # no URL printed, no query announced
    finally:
        oracle.close()
    assert len(store) == 0 and store.n_comparisons() == 0
    store.close()


def test_store_check_metadata_matches_add(tmp_path: Path) -> None:
    RatingStore.check_metadata({"a": 1, "b": np.float64(2.5), "c": [1, "x"]})
    RatingStore.check_metadata(None)
    with RatingStore(tmp_path / "r.db") as store:
        with pytest.raises(ValueRangeError, match=r"^metadata: "):
            RatingStore.check_metadata({"x": math.inf})
        with pytest.raises(ValueRangeError, match=r"^metadata: "):
            store.add([1.0], 1.0, episode_id="e", metadata={"x": math.inf})
        assert len(store) == 0


# ------------------------------------------------- 6. arl reproduce --list and flags
@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--out", "/nonexistent/x"], "--out"),
        (["--out", "results"], "--out"),
        (["--workers", "7"], "--workers"),
        (["--workers", "2"], "--workers"),
        (["--no-progress"], "--no-progress"),
    ],
)
def test_reproduce_list_refuses_flags_it_would_ignore(
    capsys: pytest.CaptureFixture[str], flags: list[str], named: str
) -> None:
    assert main(["reproduce", "--list", *flags]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("arl: error: --list: ")
    assert f"'{named}'" in captured.err


def test_reproduce_list_alone_lists(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(len(line.split("\t")) == 3 for line in lines)


# ----------------------------------------- 7. the others' pages say who answered
def test_state_says_who_answered_or_skipped_the_last_query(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "r.db", run_id="r")
    oracle = WebOracle(
        store, raters=["ann", "bo"], renderer=lambda e: None, print_fn=None, timeout=20
    )
    try:
        ann, bo = oracle.tokens["ann"], oracle.tokens["bo"]
        assert oracle.state("bo")["last"] is None
        asking = Asking(lambda: oracle.rate(ep("e1")))
        q = wait_for_query(oracle, bo)
        port = oracle.server.port
        assert api(port, "/api/rate", ann, {"query_id": q["id"], "rating": 30})[0] == 200
        assert asking.value() == 30.0
        _, state = api(port, "/api/state", bo)
        assert state["query"] is None
        assert state["last"] == {"rater": "ann", "skipped": False, "kind": "rating"}
        asking = Asking(lambda: oracle.compare(ep("e2"), ep("e3", 2.0)))
        q = wait_for_query(oracle, ann)
        assert api(port, "/api/skip", bo, {"query_id": q["id"]})[0] == 200
        assert asking.value() is None
        _, state = api(port, "/api/state", ann)
        assert state["last"] == {"rater": "bo", "skipped": True, "kind": "comparison"}
    finally:
        oracle.close()
        store.close()


def test_state_has_no_last_rater_after_a_timeout(tmp_path: Path) -> None:
    oracle = WebOracle(None, renderer=lambda e: None, print_fn=None, timeout=0.2)
    try:
        assert oracle.rate(ep("e1")) is None
        assert oracle.state()["last"] is None
    finally:
        oracle.close()


def test_waiting_view_shows_the_last_rater() -> None:
    script = APP_JS.read_text(encoding="utf-8")
    assert "function lastText(state)" in script
    assert "lastText(state) + " in script
    assert '" answered"' in script and '" skipped"' in script
    assert "the last query" in script


# ------------------------------------------------- minor: token lookup in constant time
def test_rater_for_token_compares_every_token_in_constant_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with RatingStore(tmp_path / "r.db", run_id="r") as store:
        tokens = {name: store.add_rater(name) for name in ("ann", "bo", "cy")}
        calls: list[tuple[bytes, bytes]] = []
        real = secrets.compare_digest

        def spy(a: bytes, b: bytes) -> bool:
            calls.append((a, b))
            return real(a, b)

        monkeypatch.setattr(secrets, "compare_digest", spy)
        assert store.rater_for_token(tokens["ann"]) == "ann"
        assert len(calls) == 3  # no early exit at the match
        assert store.rater_for_token(tokens["cy"]) == "cy"
        assert store.rater_for_token(tokens["bo"][:-1]) is None
        assert store.rater_for_token(tokens["bo"] + "x") is None
        assert store.rater_for_token("") is None
        assert len(calls) == 12
