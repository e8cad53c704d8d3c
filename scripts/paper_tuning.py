"""The paper's tuning protocol over a κ search (from records.csv): which EPD curve
matches PI's learning curve, and how the queries then compare.

    python scripts/paper_tuning.py results/fig10_paper --reference "PI lambda=1.1 (paper)" \
        --without "(priors)"

Several folders merge their methods (labels must differ), e.g. ``results/fig10_paper
results/fig10_literal`` to match the κ search against the non-stalling PI.

Per method: final true reward and total queries (mean ± sample std over seeds), the
queries asked up to episode ``--early`` and after episode ``--late`` (means), the
curve distance to the reference (mean over iterations of the absolute difference of
the seed-mean true-reward curves) and the ratio of total queries to the reference's.
The matched method is the one with the smallest curve distance among those whose
final reward is within ``--tolerance`` of the reference's (else the smallest overall).
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from pathlib import Path


def _ms(values: list[float]) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.1f} ± {sd:.1f}"


def _load(folder: Path) -> dict[str, list[list[dict[str, float]]]]:
    runs: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    with (folder / "records.csv").open() as fh:
        for row in csv.DictReader(fh):
            rec = {k: float(row[k]) for k in ("iteration", "episodes", "true_reward", "queries")}
            rec["total_queries"] = float(row["total_queries"])
            runs[(row["method"], row["seed"])].append(rec)
    methods: dict[str, list[list[dict[str, float]]]] = defaultdict(list)
    for (method, _), rows in runs.items():
        methods[method].append(sorted(rows, key=lambda r: r["iteration"]))
    return methods


def _curve(seeds: list[list[dict[str, float]]]) -> list[float]:
    length = min(len(rows) for rows in seeds)
    return [statistics.mean(rows[i]["true_reward"] for rows in seeds) for i in range(length)]


def _asked(rows: list[dict[str, float]], lo: float, hi: float) -> float:
    """Queries asked in the iterations whose episodes counter lies in (lo, hi]."""
    return sum(r["queries"] for r in rows if lo < r["episodes"] <= hi)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "folders", type=Path, nargs="+", help="results/NAME (holds records.csv); several merge"
    )
    parser.add_argument("--reference", required=True, help="the PI method's label")
    parser.add_argument("--tolerance", type=float, default=5.0, help="final-reward match")
    parser.add_argument("--early", type=float, default=400.0, help="episodes (early queries)")
    parser.add_argument("--late", type=float, default=1000.0, help="episodes (late queries)")
    parser.add_argument("--with", dest="with_", default="", help="only labels containing this")
    parser.add_argument("--without", default=None, help="leave out labels containing this")
    args = parser.parse_args()
    loaded: dict[str, list[list[dict[str, float]]]] = {}
    for folder in args.folders:
        for k, v in _load(folder).items():
            if k in loaded:
                parser.error(f"folders: the label {k!r} is in more than one folder")
            loaded[k] = v
    methods = {
        k: v
        for k, v in loaded.items()
        if k == args.reference
        or (args.with_ in k and (args.without is None or args.without not in k))
    }
    if args.reference not in methods:
        parser.error(f"--reference: {args.reference!r} not among {sorted(methods)}")
    ref = methods[args.reference]
    ref_curve = _curve(ref)
    ref_final = statistics.mean(rows[-1]["true_reward"] for rows in ref)
    ref_queries = statistics.mean(rows[-1]["total_queries"] for rows in ref)
    print(
        "| method | final true reward | total queries | queries up to episode "
        f"{args.early:g} | after episode {args.late:g} | curve distance | queries / reference |"
    )
    print("|---|---|---|---|---|---|---|")
    rows_out = []
    for method, seeds in methods.items():
        final = [rows[-1]["true_reward"] for rows in seeds]
        asked = [rows[-1]["total_queries"] for rows in seeds]
        curve = _curve(seeds)
        n = min(len(curve), len(ref_curve))
        distance = statistics.mean(abs(curve[i] - ref_curve[i]) for i in range(n))
        early = statistics.mean(_asked(rows, -1.0, args.early) for rows in seeds)
        late = statistics.mean(_asked(rows, args.late, float("inf")) for rows in seeds)
        ratio = statistics.mean(asked) / ref_queries if ref_queries else float("nan")
        rows_out.append((method, statistics.mean(final), distance, ratio))
        print(
            f"| {method} | {_ms(final)} | {_ms(asked)} | {early:.1f} | {late:.1f} | "
            f"{distance:.1f} | {ratio:.2f} |"
        )
    others = [r for r in rows_out if r[0] != args.reference]
    close = [r for r in others if abs(r[1] - ref_final) <= args.tolerance]
    best = min(close or others, key=lambda r: r[2])
    print(
        f"\nmatched: {best[0]} (curve distance {best[2]:.1f}, final reward "
        f"{best[1]:.1f} vs {ref_final:.1f}{'' if close else ', none within the tolerance'}, "
        f"queries {best[3]:.2f} x the reference's)"
    )


if __name__ == "__main__":
    main()
