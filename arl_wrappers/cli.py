"""The ``arl`` command line.

Subcommands:
    arl demo [--out results/demo] [--seed 0] [--quick]    REPS + EPD on five-link reaching
    arl reproduce NAME [--seeds K] [--quick] [--out results] [--workers 2]
                                                          one of the paper's experiments
    arl reproduce --all [--seeds K] [--quick]             every experiment (--quick: 1 seed)
    arl reproduce --list                                  the experiments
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
from typing import Any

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


def _demo(args: argparse.Namespace) -> int:
    from arl_wrappers.demo import DemoConfig, run_demo

    cfg = DemoConfig(out=args.out, seed=args.seed, progress_bar=not args.no_progress)
    if args.quick:
        cfg.iterations, cfg.samples = 4, 20
    if args.iterations is not None:
        cfg.iterations = args.iterations
    s = run_demo(cfg)
    print(
        f"five-link reaching, REPS + EPD: final true reward {s['final_true_reward']:.1f} "
        f"of 1000 with {s['ratings']} ratings over {s['episodes']} episodes in "
        f"{s['wall_s']:.0f} s; plot {s['plot']}, ratings {s['store']} (run {s['run_id']})"
    )
    return 0


def _print_summary(res: dict[str, Any]) -> None:
    """Print one experiment's per-method summary lines and where its files went."""
    for label, s in res["summary"].items():
        r, q = s["final_true_reward"], s["total_queries"]
        print(
            f"{label}: final true reward {r['mean']:.1f} +- {r['std']:.1f}, "
            f"queries {q['mean']:.1f} +- {q['std']:.1f} (seeds {s['seeds']})"
        )
    print(f"wrote {res['records']} and {res['figure']} in {res['wall_s']:.0f} s", flush=True)


def _reproduce(args: argparse.Namespace) -> int:
    from arl_wrappers.errors import ConfigurationError
    from arl_wrappers.experiments import EXPERIMENTS, get_experiment, run_experiment

    if args.list or not (args.name or args.all):
        for name, exp in EXPERIMENTS.items():
            methods = ", ".join(m.label for m in exp.methods)
            print(f"{name}\t{exp.title}\t[{methods}]")
        return 0
    if args.all and args.name:
        raise ConfigurationError(f"name: give either NAME ({args.name!r}) or --all, not both")
    names = list(EXPERIMENTS) if args.all else [args.name]
    exps = [get_experiment(n) for n in names]
    t0 = time.perf_counter()
    for exp in exps:
        seeds: int | list[int] = args.seeds if args.seeds is not None else exp.seeds
        if args.seed_list:
            seeds = [int(s) for s in args.seed_list.split(",")]
        if args.quick and args.seeds is None and not args.seed_list:
            seeds = 1
        if args.all:
            print(f"== {exp.name}: {exp.title}", flush=True)
        res = run_experiment(
            exp,
            seeds,
            quick=args.quick,
            out=args.out,
            workers=args.workers,
            progress_bar=not args.no_progress,
        )
        _print_summary(res)
    if args.all:
        wall = time.perf_counter() - t0
        print(f"{len(exps)} experiments in {wall:.0f} s under {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``arl`` (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="arl", description="Active reward learning tools.")
    parser.add_argument("--version", action="version", version=f"arl_wrappers {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="REPS + EPD with the paper's noisy oracle on five-link reaching",
        description="Learn the five-link reaching task from a GP reward model and a "
        "programmed noisy expert (sigma = 20) queried by EPD; writes the ratings store, a "
        "plot and a per-iteration CSV.",
    )
    demo.add_argument("--out", default="results/demo", help="output folder")
    demo.add_argument("--seed", type=int, default=0, help="seed")
    demo.add_argument("--iterations", type=int, default=None, help="REPS iterations (40)")
    demo.add_argument("--quick", action="store_true", help="a tiny budget (smoke test)")
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)
    rep = sub.add_parser(
        "reproduce",
        help="run one of the paper's experiments (see --list)",
        description="Run a paper experiment (or --all of them) over seeds in parallel "
        "processes; writes per-iteration CSVs, summary.json and the figure under OUT/NAME/. "
        "--quick: a tiny budget and 1 seed unless --seeds/--seed-list say otherwise.",
    )
    rep.add_argument("name", nargs="?", default=None, help="experiment name (see --list)")
    rep.add_argument("--list", action="store_true", help="list the experiments and exit")
    rep.add_argument("--all", action="store_true", help="run every experiment, one after another")
    rep.add_argument(
        "--seeds", type=int, default=None, help="seeds 0..K-1 (default: the experiment's, 10)"
    )
    rep.add_argument("--seed-list", default=None, help="explicit seeds, e.g. 3,4,5")
    rep.add_argument("--quick", action="store_true", help="reduced budget (smoke test)")
    rep.add_argument("--out", default="results", help="results root folder")
    rep.add_argument("--workers", type=int, default=2, help="worker processes (spawn)")
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.set_defaults(func=_reproduce)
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
