"""The ``arl`` command line.

Subcommands:
    arl ratings list   --store ratings.db                 runs and rating counts
    arl ratings export --store ratings.db --out r.csv     one CSV row per rating
    arl --version
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from arl_wrappers import __version__
from arl_wrappers.errors import ARLError

__all__ = ["main"]


def _ratings(args: argparse.Namespace) -> int:
    from arl_wrappers.store import RatingStore

    store = RatingStore(args.store, run_id=args.run_id or "default")
    try:
        if args.action == "list":
            for run in store.runs():
                print(f"{run}\t{len(store.records(run))} ratings")
        else:
            run = args.run_id if args.run_id else "all"
            n = store.export_csv(args.out, run_id=run)
            print(f"wrote {n} ratings to {args.out}")
    finally:
        store.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``arl`` (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="arl", description="Active reward learning tools.")
    parser.add_argument("--version", action="version", version=f"arl_wrappers {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    ratings = sub.add_parser("ratings", help="inspect or export a rating store")
    ratings.add_argument("action", choices=["list", "export"])
    ratings.add_argument("--store", required=True, help="path of the SQLite rating store")
    ratings.add_argument("--out", default="ratings.csv", help="CSV path for export")
    ratings.add_argument("--run-id", default=None, help="only this run (default: every run)")
    ratings.set_defaults(func=_ratings)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``arl`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ARLError as exc:
        print(f"arl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
