"""``arl demo --quick``: the end-to-end five-link REPS + EPD run, on a tiny budget."""

from __future__ import annotations

import csv

from arl_wrappers.cli import main
from arl_wrappers.store import RatingStore


def test_demo_quick_writes_store_plot_and_history(tmp_path, capsys):
    assert main(["demo", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("five-link reaching, REPS + EPD: final true reward")
    rows = list(csv.DictReader((tmp_path / "history.csv").open()))
    assert len(rows) == 4 and [int(r["episodes"]) for r in rows] == [20, 40, 60, 80]
    total = int(rows[-1]["total_queries"])
    assert 1 <= total < 80  # the GP prior is uncertain: the first iteration asks
    with RatingStore(tmp_path / "ratings.db") as store:
        (run,) = store.runs()
        assert len(store.records(run)) == total
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    assert float(rows[-1]["mean_true_reward"]) > 0
