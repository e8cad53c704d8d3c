"""scripts/first_reach.py: interactions, iteration and episodes at a method's first
reach of a threshold, from a hand-made records.csv."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "first_reach.py"


def test_first_reach_reports_the_first_iteration_at_the_threshold(tmp_path: Path) -> None:
    # (method, seed): true reward and total queries per iteration
    runs = {
        ("a", 0): ([500.0, 985.0, 970.0, 990.0], [3, 6, 9, 12]),
        ("a", 1): ([500.0, 700.0, 981.0, 999.0], [1, 2, 8, 9]),
        ("b", 0): ([600.0, 900.0, 950.0, 979.9], [5, 5, 5, 5]),
    }
    with (tmp_path / "records.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "seed", "iteration", "episodes", "true_reward", "total_queries"])
        for (method, seed), (rewards, asked) in runs.items():
            for i in reversed(range(4)):  # out of order: the script sorts by iteration
                w.writerow([method, seed, i, 50 * (i + 1), rewards[i], asked[i]])
    out = subprocess.run(
        [sys.executable, str(_SCRIPT), str(tmp_path), "--threshold", "980"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    rows = {line.split(" | ")[0].lstrip("| "): line for line in out.splitlines()[2:]}
    # a: seed 0 first at iteration 1 (6 asked, 100 episodes), seed 1 at 2 (8, 150)
    assert rows["a"] == (
        "| a | 2/2 | 7.0 ± 1.4 | 1.5 ± 0.7 | 125.0 ± 35.4 | 994.5 ± 6.4 | 10.5 ± 2.1 |"
    )
    assert rows["b"] == "| b | 0/1 | — | — | — | 979.9 ± 0.0 | 5.0 ± 0.0 |"
