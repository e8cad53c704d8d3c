"""The ``arl`` command line.

Subcommands:
    arl ratings list   --store ratings.db                 runs and rating counts
    arl ratings export --store ratings.db --out r.csv     one CSV row per rating
    arl ui --store ratings.db [--run-id RUN]              browse/export on a local web page
    arl --version
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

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


def _ui(args: argparse.Namespace) -> int:
    from arl_wrappers.errors import StoreError
    from arl_wrappers.store import RatingStore
    from arl_wrappers.ui.server import RatingServer

    path = Path(args.store)
    if not path.is_file():
        raise StoreError(f"path: no rating store at {str(path)!r}")
    store = RatingStore(path, run_id=args.run_id or "default")
    media = Path(args.media_dir) if args.media_dir else path.parent / f"{path.stem}-media"
    try:
        server = RatingServer(
            store,
            media_dir=media,
            host=args.host,
            port=args.port,
            allow_remote=args.allow_remote,
            title="Ratings",
            default_run=args.run_id or "all",
        )
        url = server.start()
        print(f"Ratings of {path} at {url}", flush=True)
        if args.open:
            import webbrowser

            webbrowser.open(url)
        try:
            while server.running:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            server.close()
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
    ui = sub.add_parser(
        "ui",
        help="serve a local web page to browse a rating store and export it",
        description="Browse the ratings of a running or finished run (and their videos) "
        "and export them to CSV. The training process's WebOracle serves the rating "
        "page itself; this command only needs the store. Stop with Ctrl-C.",
    )
    ui.add_argument("--store", required=True, help="path of the SQLite rating store")
    ui.add_argument("--run-id", default=None, help="run shown first (default: every run)")
    ui.add_argument(
        "--media-dir", default=None, help="folder of the videos (default: <store stem>-media)"
    )
    ui.add_argument("--host", default="127.0.0.1", help="address to listen on (loopback)")
    ui.add_argument("--port", type=int, default=0, help="port (default: a free one)")
    ui.add_argument(
        "--allow-remote", action="store_true", help="allow a non-loopback --host address"
    )
    ui.add_argument("--open", action="store_true", help="open the page in a browser")
    ui.set_defaults(func=_ui)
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
