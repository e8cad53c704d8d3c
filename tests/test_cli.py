"""The ``arl`` console script."""

from __future__ import annotations

import csv
import shutil
import subprocess

from arl_wrappers.cli import main
from arl_wrappers.store import RatingStore


def test_ratings_list_and_export(tmp_path, capsys):
    db = tmp_path / "r.db"
    with RatingStore(db, run_id="a") as store:
        store.add([0.5, 1.5], 10.0, episode_id="e0", rater="t")
        store.add([0.25, -1.0], -3.0, episode_id="e1", rater="t")
    with RatingStore(db, run_id="b") as store:
        store.add([1.0, 2.0], 7.0, episode_id="e2", rater="t")
    assert main(["ratings", "list", "--store", str(db)]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "a\t2 ratings, 0 comparisons",
        "b\t1 ratings, 0 comparisons",
    ]
    out = tmp_path / "r.csv"
    assert main(["ratings", "export", "--store", str(db), "--out", str(out), "--run-id", "a"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [float(r["rating"]) for r in rows] == [10.0, -3.0]
    assert [float(r["o_1"]) for r in rows] == [1.5, -1.0]


def test_bad_store_is_a_clean_error(tmp_path, capsys):
    bad = tmp_path / "x.db"
    bad.write_text("not sqlite")
    assert main(["ratings", "list", "--store", str(bad)]) == 2
    assert "path" in capsys.readouterr().err


def test_console_script_is_installed():
    exe = shutil.which("arl")
    assert exe is not None, "the README install puts the `arl` console script on PATH"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "arl_wrappers 0.1.0"
