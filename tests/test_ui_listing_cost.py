"""The ratings listing (``/api/ratings``, ``/ratings``): its video links, and their cost.

The listing links each rating's video (``metadata["video"]``) when it is a media file
inside the media folder. The links must be what one strict resolution per candidate
path gives (symlinks followed, nothing outside the folder), while the media folder
itself is resolved once per request, not once per row and candidate.
"""

from __future__ import annotations

import html
import http.client
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from arl_wrappers import RatingStore  # noqa: E402
from arl_wrappers.ui import RatingServer  # noqa: E402
from arl_wrappers.ui._http import MEDIA_TYPES, resolve_media  # noqa: E402

TOKEN = "listing-cost-token-0123456789"


def _symlinks_work(tmp_path: Path) -> bool:
    probe = tmp_path / "probe-link"
    try:
        probe.symlink_to(tmp_path)
    except (OSError, NotImplementedError):
        return False
    probe.unlink()
    return True


def _old_media_url(media_dir: Path, path: str | os.PathLike[str]) -> str | None:
    """The link the listing gave before it resolved the folder once: one row's lookup."""
    root = media_dir.resolve()
    target = resolve_media(root, os.fspath(path))
    if target is None or target.suffix.lower() not in MEDIA_TYPES:
        return None
    return "/media/" + quote(target.relative_to(root).as_posix())


def _old_browse_url(media_dir: Path, run_id: str, video: str) -> str | None:
    """Browse mode before: ``<run_id>/<video>``, then ``<video>``."""
    return _old_media_url(media_dir, Path(run_id) / video) or _old_media_url(media_dir, video)


def _get(port: int, path: str) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path, headers={"X-ARL-Token": TOKEN})
    resp = conn.getresponse()
    body = resp.read()
    conn.close()
    return resp.status, body


# --------------------------------------------------------------- the links
@pytest.fixture
def browse(tmp_path: Path) -> Iterator[tuple[RatingServer, dict[str, str | None], Path]]:
    """A browse-mode server over runs a, b, c; episode id → the link it must get."""
    if not _symlinks_work(tmp_path):
        pytest.skip("symlinks are not available here")
    media = tmp_path / "media"
    outside = tmp_path / "outside"
    (media / "a" / "sub").mkdir(parents=True)
    (media / "shared").mkdir()
    outside.mkdir()
    (outside / "secret.mp4").write_bytes(b"secret")
    (outside / "b-plain.mp4").write_bytes(b"outside")
    (media / "a" / "present.mp4").write_bytes(b"v")
    (media / "a" / "LOUD.MP4").write_bytes(b"v")
    (media / "a" / "with space é.mp4").write_bytes(b"v")
    (media / "a" / "sub" / "deep.webm").write_bytes(b"v")
    (media / "a" / "notes.txt").write_text("not media")
    (media / "a" / "..mp4").write_bytes(b"v")  # suffix .mp4 (as pathlib has it)
    (media / "a" / ".mp4").write_bytes(b"v")  # no suffix
    (media / "a" / "folder.mp4").mkdir()
    (media / "a" / "escape.mp4").symlink_to(outside / "secret.mp4")  # out of the folder
    (media / "a" / "dangling.mp4").symlink_to(media / "a" / "gone.mp4")
    (media / "shared" / "clip.mp4").write_bytes(b"clip")
    (media / "a" / "inside.mp4").symlink_to(media / "shared" / "clip.mp4")  # stays inside
    (media / "top.mp4").write_bytes(b"v")  # the fallback: <video> at the root
    (media / "b").symlink_to(outside, target_is_directory=True)  # a run folder outside
    (outside / "b-back.mp4").symlink_to(media / "shared" / "clip.mp4")  # ... pointing back in
    (media / "c").symlink_to(media / "shared", target_is_directory=True)  # a run folder inside
    case_variant = "/media/a/PRESENT.mp4" if (media / "a" / "PRESENT.mp4").exists() else None

    expected: dict[str, tuple[str, Any, str | None]] = {
        # episode id: (run, metadata["video"], the link)
        "present": ("a", "present.mp4", "/media/a/present.mp4"),
        "missing": ("a", "missing.mp4", None),
        "escape": ("a", "escape.mp4", None),
        "dangling": ("a", "dangling.mp4", None),
        "inside": ("a", "inside.mp4", "/media/shared/clip.mp4"),
        "top": ("a", "top.mp4", "/media/top.mp4"),
        "loud": ("a", "LOUD.MP4", "/media/a/LOUD.MP4"),
        "quoted": ("a", "with space é.mp4", "/media/a/with%20space%20%C3%A9.mp4"),
        "deep": ("a", "sub/deep.webm", "/media/a/sub/deep.webm"),
        "deep-missing": ("a", "sub/none.webm", None),
        "no-folder": ("a", "nosuch/x.mp4", None),
        "notes": ("a", "notes.txt", None),
        "dots": ("a", "..mp4", "/media/a/..mp4"),
        "hidden": ("a", ".mp4", None),
        "dot-dir": ("a", "./present.mp4", "/media/a/present.mp4"),
        "folder": ("a", "folder.mp4", None),
        "dotdot-in": ("a", "../shared/clip.mp4", "/media/shared/clip.mp4"),
        "dotdot-out": ("a", "../../outside/secret.mp4", None),
        "absolute-in": ("a", str(media / "a" / "present.mp4"), "/media/a/present.mp4"),
        "absolute-out": ("a", str(outside / "secret.mp4"), None),
        "case": ("a", "PRESENT.mp4", case_variant),
        "not-text": ("a", 7, None),
        "empty": ("a", "", None),
        "b-plain": ("b", "b-plain.mp4", None),
        "b-back": ("b", "b-back.mp4", "/media/shared/clip.mp4"),
        "b-top": ("b", "top.mp4", "/media/top.mp4"),
        "c-clip": ("c", "clip.mp4", "/media/shared/clip.mp4"),
        "c-missing": ("c", "missing.mp4", None),
    }
    db = tmp_path / "r.db"
    for run in ("a", "b", "c"):
        with RatingStore(db, run_id=run) as writer:
            for episode, (run_id, video, _) in expected.items():
                if run_id == run:
                    writer.add([0.0], 1.0, episode_id=episode, rater="t", metadata={"video": video})
    store = RatingStore(db, run_id="a")
    server = RatingServer(store, media_dir=media, token=TOKEN)
    try:
        yield server, {episode: url for episode, (_, _, url) in expected.items()}, media
    finally:
        server.close()
        store.close()


def test_listing_links_are_the_strictly_resolved_files(
    browse: tuple[RatingServer, dict[str, str | None], Path],
) -> None:
    server, expected, media = browse
    rows = server._ratings("all")
    assert {row["episode_id"]: row["video_url"] for row in rows} == expected
    for row in rows:  # the same as the per-row lookup of before, row by row
        record = next(r for r in server.store.records(row["run_id"]) if r.id == row["id"])
        video = record.metadata.get("video")
        if isinstance(video, str) and video:
            assert row["video_url"] == _old_browse_url(media, row["run_id"], video)
    present = next(row for row in rows if row["episode_id"] == "present")
    assert set(present) == {
        "id",
        "run_id",
        "episode_id",
        "rating",
        "rater",
        "time",
        "time_text",
        "outcome",
        "iteration",
        "video_url",
    }
    assert (present["run_id"], present["rating"], present["outcome"]) == ("a", 1.0, [0.0])
    only_a = server._ratings("a")
    assert {row["episode_id"]: row["video_url"] for row in only_a} == {
        k: v for k, v in expected.items() if not k.startswith(("b-", "c-"))
    }


def test_listing_over_http_json_and_html(
    browse: tuple[RatingServer, dict[str, str | None], Path],
) -> None:
    server, expected, _ = browse
    server.start()
    status, body = _get(server.port, "/api/ratings?run=all")
    assert status == 200
    answer = json.loads(body)
    assert answer["run_id"] == "all"
    assert {row["episode_id"]: row["video_url"] for row in answer["ratings"]} == expected
    status, page = _get(server.port, "/ratings?run=all")
    assert status == 200
    links: dict[str, str | None] = {}
    for row in re.findall(r"<tr>\s*<td>.*?</tr>", page.decode(), flags=re.S):
        episode = html.unescape(re.findall(r"<td>([^<]*)</td>", row)[2])
        href = re.search(r'<a href="([^"]*)">watch', row)
        links[episode] = html.unescape(href.group(1)) if href else None
    assert links == {
        episode: None if url is None else f"{url}?token={TOKEN}"
        for episode, url in expected.items()
    }


def test_session_listing_links_its_own_run_only(tmp_path: Path) -> None:
    """With a session the media folder is the run's own; another run's video: no link."""
    media = tmp_path / "media"
    media.mkdir()
    (media / "mine.mp4").write_bytes(b"v")
    db = tmp_path / "r.db"
    with RatingStore(db, run_id="other") as writer:
        writer.add([0.0], 1.0, episode_id="theirs", rater="t", metadata={"video": "mine.mp4"})
    store = RatingStore(db, run_id="own")
    store.add([0.0], 1.0, episode_id="ok", rater="t", metadata={"video": "mine.mp4"})
    store.add([0.0], 1.0, episode_id="gone", rater="t", metadata={"video": "gone.mp4"})

    class _Stub:  # the listing only asks whether there is a session
        pass

    server = RatingServer(store, media_dir=media, token=TOKEN, session=_Stub())  # type: ignore[arg-type]
    try:
        assert server._selected_run(None) == "own"
        rows = server._ratings("all")
        assert {row["episode_id"]: row["video_url"] for row in rows} == {
            "theirs": None,
            "ok": "/media/mine.mp4",
            "gone": None,
        }
        assert server.media_url("mine.mp4") == "/media/mine.mp4"  # one file: as before
        assert server.media_url("gone.mp4") is None
    finally:
        server.close()
        store.close()


def test_listing_sees_the_folder_as_it_is_at_each_request(tmp_path: Path) -> None:
    """The folder is resolved and listed per request: a new video, a moved folder show up."""
    db = tmp_path / "r.db"
    store = RatingStore(db, run_id="a")
    store.add([0.0], 1.0, episode_id="e", rater="t", metadata={"video": "e.mp4"})
    server = RatingServer(store, media_dir=tmp_path / "media", token=TOKEN)
    try:
        assert server._ratings("a")[0]["video_url"] is None  # no media folder yet
        (tmp_path / "media" / "a").mkdir(parents=True)
        (tmp_path / "media" / "a" / "e.mp4").write_bytes(b"v")
        assert server._ratings("a")[0]["video_url"] == "/media/a/e.mp4"
        server.media_dir = tmp_path / "elsewhere"
        assert server._ratings("a")[0]["video_url"] is None
    finally:
        server.close()
        store.close()


# ---------------------------------------------------------------- the cost
def _store_with(tmp_path: Path, n: int) -> tuple[RatingStore, Path]:
    """``n`` ratings of run "big": even ones' videos present, odd ones' missing."""
    media = tmp_path / f"media-{n}"
    (media / "big").mkdir(parents=True)
    store = RatingStore(":memory:", run_id="big")
    for i in range(n):
        store.add([0.0], 1.0, episode_id=f"ep{i}", rater="t", metadata={"video": f"ep{i}.mp4"})
        if i % 2 == 0:
            (media / "big" / f"ep{i}.mp4").write_bytes(b"")
    return store, media


def test_the_media_folder_is_resolved_once_per_listing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Before: the folder was resolved again for every candidate of every row (browse
    mode: two per row for a missing video); now once per listing, and each candidate
    path once (strictly: a symlink may point anywhere)."""
    real = Path.resolve
    resolved: list[Path] = []

    def spy(self: Path, *args: Any, **kw: Any) -> Path:
        resolved.append(self)
        return real(self, *args, **kw)

    monkeypatch.setattr(Path, "resolve", spy)
    for n in (10, 200):
        store, media = _store_with(tmp_path, n)
        server = RatingServer(store, media_dir=media, token=TOKEN)
        resolved.clear()
        try:
            rows = server._ratings("big")
        finally:
            server.close()
            store.close()
        assert [row["video_url"] for row in rows] == [
            f"/media/big/ep{i}.mp4" if i % 2 == 0 else None for i in range(n)
        ]  # both candidates tried for the missing ones (browse mode)
        assert resolved.count(media) == 1
        assert len(resolved) == 1 + n + n // 2  # the folder, then each candidate once
