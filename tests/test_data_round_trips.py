"""Data that leaves the library comes back, and standard readers take it: generated
episode ids unique across processes, the page's export of any run id, a far rating
time on the page, run ids as media folders, the runner's UTF-8 CSVs and strict JSON."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from arl_wrappers.episode import Episode
from arl_wrappers.store import RatingStore


def test_generated_episode_ids_differ_across_processes() -> None:
    """They were ``ep-0, ep-1, ...`` in every process: a resumed run's new episodes
    were refused as already rated, and two workers' episodes shared ids."""
    code = "from arl_wrappers.episode import Episode; print(Episode(outcome=[0.0]).episode_id)"
    theirs = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.strip()
        for _ in range(2)
    }
    mine = {Episode(outcome=[0.0]).episode_id for _ in range(3)}
    assert len(theirs) == 2 and len(mine) == 3 and not theirs & mine
    assert all(i.startswith("ep-") for i in theirs | mine)


def _server_get(store: RatingStore, tmp_path: Path, path: str, run: str) -> tuple[int, dict, bytes]:
    pytest.importorskip("fastapi")
    from arl_wrappers.ui.server import RatingServer

    server = RatingServer(store, media_dir=tmp_path)
    base = server.start().split("?")[0].rstrip("/")
    query = urllib.parse.urlencode({"token": server.token, "run": run})
    try:
        with urllib.request.urlopen(f"{base}{path}?{query}") as resp:
            return resp.status, dict(resp.headers), resp.read()
    finally:
        server.close()


def test_the_pages_export_of_a_run_id_outside_latin1(tmp_path: Path) -> None:
    """``日本`` gave HTTP 500 (the file name went raw into a Latin-1 header)."""
    db = tmp_path / "s.db"
    with RatingStore(db, run_id="日本") as store:
        store.add([0.1], 1 / 3, episode_id="e,1")
    with RatingStore(db, run_id="日本") as store:
        status, headers, body = _server_get(store, tmp_path, "/ratings.csv", "日本")
    assert status == 200
    disposition = {k.lower(): v for k, v in headers.items()}["content-disposition"]
    assert disposition.isascii()
    assert "filename*=UTF-8''ratings-%E6%97%A5%E6%9C%AC.csv" in disposition
    assert 'filename="ratings-__.csv"' in disposition
    assert "日本" in body.decode("utf-8") and "0.3333333333333333" in body.decode("utf-8")


def test_a_far_rating_time_is_shown_as_a_number(tmp_path: Path) -> None:
    """A stored time of 1e300 (the store takes any finite time) made the run's page and
    its API answer 500."""
    db = tmp_path / "s.db"
    with RatingStore(db, run_id="r") as store:
        store.add([1.0], 2.0, episode_id="far", time=1e300)
    with RatingStore(db, run_id="r") as store:
        status, _, body = _server_get(store, tmp_path, "/api/ratings", "r")
    assert status == 200
    assert b"1e+300" in body


@pytest.mark.parametrize("run_id", ["..", "../../escape", "/abs/elsewhere", ".", "a\x00b"])
def test_a_run_ids_media_folder_stays_inside_the_media_root(tmp_path: Path, run_id: str) -> None:
    from arl_wrappers.ui._http import default_media_dir

    with RatingStore(tmp_path / "ratings.db", run_id=run_id) as store:
        folder = default_media_dir(store)
    root = tmp_path / "ratings-media"
    assert folder.parent == root and folder.name not in ("", ".", "..")
    assert "/" not in folder.name and "\x00" not in folder.name


def test_the_runners_files_are_utf8_and_strict_json(tmp_path: Path) -> None:
    from arl_wrappers.experiments import runner

    path = runner._write_csv(tmp_path / "r.csv", [{"method": "EPD é日本", "true_reward": 1.5}])
    assert "EPD é日本" in path.read_bytes().decode("utf-8")
    assert runner.read_records(path)[0]["method"] == "EPD é日本"
    doc = runner._strict_json({"a": [float("nan"), 1.0, np.float64("inf")], "b": {"c": math.nan}})
    assert json.loads(json.dumps(doc, allow_nan=False)) == {
        "a": [None, 1.0, None],
        "b": {"c": None},
    }


def test_an_empty_export_of_another_run_has_that_runs_columns(tmp_path: Path) -> None:
    """The header's outcome columns came from the run the store was opened on."""
    db = tmp_path / "s.db"
    with RatingStore(db, run_id="wide") as store:
        store.add([0.0] * 5, 1.0, episode_id="w")
    with RatingStore(db, run_id="narrow") as store:
        store.add_comparison([0.0, 1.0], [1.0, 0.0], 1.0)  # comparisons only: no ratings
    with RatingStore(db, run_id="wide") as store:
        store.export_csv(tmp_path / "r.csv", run_id="narrow")
        store.export_comparisons_csv(tmp_path / "c.csv", run_id="wide")
    header = (tmp_path / "r.csv").read_text(encoding="utf-8").splitlines()[0].split(",")
    assert [h for h in header if h.startswith("o_")] == ["o_0", "o_1"]
    header = (tmp_path / "c.csv").read_text(encoding="utf-8").splitlines()[0].split(",")
    assert [h for h in header if h.startswith("a_")] == [f"a_{i}" for i in range(5)]


def test_cli_lists_run_ids_with_control_characters_quoted(tmp_path: Path) -> None:
    """A run id with a newline printed as two lines (one of them a fake run)."""
    from _cli import call_cli

    db = tmp_path / "s.db"
    for run in ("plain", "two\nlines\tfake 9", " "):
        with RatingStore(db, run_id=run) as store:
            store.add([0.0], 1.0, episode_id=f"e{len(run)}")
    code, out, err = call_cli(["ratings", "list", "--store", str(db)])
    assert code == 0, err
    assert sorted(out.splitlines()) == sorted(
        [
            "plain\t1 ratings, 0 comparisons",
            "'two\\nlines\\tfake 9'\t1 ratings, 0 comparisons",
            " \t1 ratings, 0 comparisons",
        ]
    )
    code, out, err = call_cli(["ratings", "list", "--store", str(db), "--run-id", " "])
    assert code == 0 and out == " \t1 ratings, 0 comparisons\n", err
