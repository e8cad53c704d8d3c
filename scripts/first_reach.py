"""When each method of an experiment first reaches a true reward (from records.csv).

    python scripts/first_reach.py results/comparisons --threshold 980

Per method: the seeds whose policy mean reaches the threshold, and at the first
iteration that does, the interactions asked so far (ratings + comparisons), the
iteration itself (0-based) and the episodes; then the final reward and interactions
(mean ± sample std over seeds).
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from pathlib import Path


def _ms(values: list[float]) -> str:
    if not values:
        return "—"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.1f} ± {sd:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="results/NAME (holds records.csv)")
    parser.add_argument("--threshold", type=float, default=980.0)
    args = parser.parse_args()
    runs: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    with (args.folder / "records.csv").open() as fh:
        for row in csv.DictReader(fh):
            runs[(row["method"], row["seed"])].append(row)
    methods: dict[str, list[list[dict[str, str]]]] = defaultdict(list)
    for (method, _), rows in runs.items():
        methods[method].append(sorted(rows, key=lambda r: int(r["iteration"])))
    print(
        "| method | seeds reaching "
        f"{args.threshold:g} | interactions at first reach | iteration at first reach | "
        "episodes at first reach | final true reward | final interactions |"
    )
    print("|---|---|---|---|---|---|---|")
    for method, seeds in methods.items():
        hits = []
        for rows in seeds:
            first = next((r for r in rows if float(r["true_reward"]) >= args.threshold), None)
            if first is not None:
                hit = (first["total_queries"], first["iteration"], first["episodes"])
                hits.append(tuple(float(v) for v in hit))
        final = [float(rows[-1]["true_reward"]) for rows in seeds]
        asked = [float(rows[-1]["total_queries"]) for rows in seeds]
        print(
            f"| {method} | {len(hits)}/{len(seeds)} | {_ms([h[0] for h in hits])} | "
            f"{_ms([h[1] for h in hits])} | {_ms([h[2] for h in hits])} | {_ms(final)} | "
            f"{_ms(asked)} |"
        )


if __name__ == "__main__":
    main()
