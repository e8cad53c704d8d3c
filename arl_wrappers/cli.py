"""The ``arl`` command line.

Subcommands:
    arl demo [--out results/demo] [--seed 0] [--quick]    REPS + EPD on five-link reaching
    arl demo --oracle web [--query comparison] [--raters ann,bo]
                                                          ... with people on a web page
    arl reproduce NAME [--seeds K] [--quick] [--out results] [--workers 2] [--overwrite]
                       [--resume]
                                                          one of the paper's experiments
    arl reproduce --all [--seeds K] [--quick]             every experiment (--quick: 1 seed)
    arl reproduce --list                                  the experiments
    arl ratings list   --store ratings.db                 runs, rating and comparison counts
    arl ratings export --store ratings.db --out r.csv     one CSV row per rating
                       [--what comparisons]               (or per comparison)
    arl ui --store ratings.db [--run-id RUN]              browse/export on a local web page
    arl --version

Bad arguments are refused before anything is run, created or overwritten: argparse
errors (``arl reproduce: error: argument --seeds: ...``) and library errors
(``arl: error: --store: ...``) both exit with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Callable, Collection, Iterator, Sequence
from pathlib import Path
from typing import Any

from arl_wrappers import __version__
from arl_wrappers.errors import ARLError, ConfigurationError, StoreError
from arl_wrappers.experiments.runner import MAX_SEED, MAX_SEEDS

__all__ = ["build_parser", "main"]


# ------------------------------------------------------------------ argument types
def _int_type(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``[low, high]`` (``high`` None: no bound)."""
    expected = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
        return value

    return parse


def _seed_list(text: str) -> list[int]:
    """An argparse ``type``: comma-separated distinct seeds, e.g. ``3,4,5``."""
    parts = text.split(",")
    if len(parts) > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_SEEDS} seeds, got {len(parts)}")
    seeds: list[int] = []
    for part in parts:
        try:
            seed = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated integers in [0, {MAX_SEED}] such as 3,4,5, got {text!r}"
            ) from None
        if not 0 <= seed <= MAX_SEED:
            raise argparse.ArgumentTypeError(f"expected seeds in [0, {MAX_SEED}], got {seed}")
        if seed in seeds:
            raise argparse.ArgumentTypeError(f"seed {seed} is given twice in {text!r}")
        seeds.append(seed)
    return seeds


def _run_id(text: str) -> str:
    """An argparse ``type``: a run id, any non-empty string (as the store takes them)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a non-empty run id")
    return text


def _text(text: str) -> str:
    """An argparse ``type``: a non-empty string (run ids, paths, host names)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected a non-empty value, got {text!r}")
    return text


# ------------------------------------------------------------------ path checks
def _check_out_folder(out: str, flag: str) -> None:
    """Refuse (naming ``flag``) an output folder that is a file, lies under a file, or
    whose nearest existing ancestor is not writable. Creates nothing."""
    probe = Path(out)
    while not os.path.lexists(probe) and probe != probe.parent:
        probe = probe.parent
    if probe.is_symlink() and not probe.exists():
        raise ConfigurationError(f"{flag}: {str(probe)!r} is a broken symbolic link")
    if not probe.is_dir():
        raise ConfigurationError(f"{flag}: {str(probe)!r} is a file, expected a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigurationError(f"{flag}: folder {str(probe)!r} is not writable")


def _check_store_file(store: str) -> Path:
    """``--store`` must name an existing file: a typo must not create an empty store."""
    path = Path(store)
    if path.is_dir():
        raise StoreError(f"--store: {store!r} is a folder, expected a rating store file")
    if not path.is_file():
        raise StoreError(f"--store: no rating store at {store!r}")
    if path.stat().st_size == 0:  # SQLite would make it a new, empty store
        raise StoreError(f"--store: {store!r} is an empty file, not a rating store")
    return path


def _open_store(path: Path, run_id: str = "default") -> Any:
    """The :class:`~arl_wrappers.store.RatingStore` at ``path``; its errors name ``--store``."""
    from arl_wrappers.store import RatingStore

    try:
        return RatingStore(path, run_id=run_id)
    except StoreError as exc:
        raise StoreError(f"--store: {exc}") from exc


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name the same file (by path, or as links to one file)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _check_csv_out(out: str, store: Path) -> None:
    """``ratings export --out``: a file path in an existing folder, not the store."""
    path = Path(out)
    if path.is_dir() or os.path.basename(out) in ("", ".", ".."):  # "dir/", "dir/."
        raise ConfigurationError(f"--out: {out!r} is a folder, expected a CSV file path")
    if path.parent.exists() and not path.parent.is_dir():
        raise ConfigurationError(f"--out: {str(path.parent)!r} is a file, not a folder")
    if not path.parent.is_dir():
        raise ConfigurationError(f"--out: folder {str(path.parent)!r} does not exist")
    companions = [store] + [store.with_name(store.name + s) for s in ("-wal", "-shm", "-journal")]
    if any(_same_file(path, c) for c in companions):
        raise ConfigurationError(
            f"--out: {out!r} is the rating store (--store) or one of its SQLite files"
        )


def _runs_or_error(store: Any, run_id: str) -> None:
    """Refuse (naming ``--run-id``) a run that is not in ``store``."""
    runs = store.runs()
    if run_id not in runs:
        raise StoreError(f"--run-id: no run {run_id!r} in {str(store.path)!r}; the runs are {runs}")


# ------------------------------------------------------------------ subcommands
def _ratings(args: argparse.Namespace) -> int:
    path = _check_store_file(args.store)
    if args.action == "list" and args.out is not None:
        raise ConfigurationError("--out: only with export (list prints to the terminal)")
    if args.action == "list" and args.what is not None:
        raise ConfigurationError("--what: only with export (list counts both)")
    what = "ratings" if args.what is None else args.what
    if args.action == "export":
        args.out = f"{what}.csv" if args.out is None else args.out
        _check_csv_out(args.out, path)
    store = _open_store(path)
    try:
        if args.action == "list":
            every = args.run_id in (None, "all")  # "all": every run, as in export and ui
            if not every:
                _runs_or_error(store, args.run_id)
            for run in store.runs() if every else [args.run_id]:
                n_r, n_c = store.n_ratings(run), store.n_comparisons(run)
                shown = run if run.isprintable() else repr(run)  # a tab or newline in it
                print(f"{shown}\t{n_r} ratings, {n_c} comparisons")
        else:
            run = "all" if args.run_id is None else args.run_id
            if run != "all":
                _runs_or_error(store, run)
            export = store.export_csv if what == "ratings" else store.export_comparisons_csv
            n = export(args.out, run_id=run)
            print(f"wrote {n} {what} to {args.out}")
    finally:
        store.close()
    return 0


def _ui(args: argparse.Namespace) -> int:
    from arl_wrappers.ui.server import RatingServer

    path = _check_store_file(args.store)
    media_arg = Path(args.media_dir) if args.media_dir is not None else None
    if media_arg is not None and media_arg.exists() and not media_arg.is_dir():
        raise ConfigurationError(f"--media-dir: {args.media_dir!r} is a file, expected a folder")
    run_id = "default" if args.run_id in (None, "all") else args.run_id
    store = _open_store(path, run_id)
    if args.run_id not in (None, "all"):
        try:  # a run shows up once its first answer is stored
            _runs_or_error(store, args.run_id)
        except BaseException:
            store.close()
            raise
    media = media_arg if media_arg is not None else path.parent / f"{path.stem}-media"
    try:
        with _as_flags({"host", "port"}):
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


def _rater_list(text: str) -> list[str]:
    """An argparse ``type``: comma-separated distinct rater names, e.g. ``ann,bo``."""
    names = [part.strip() for part in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(
            f"expected comma-separated non-empty names such as ann,bo, got {text!r}"
        )
    for name in names:
        if names.count(name) > 1:
            raise argparse.ArgumentTypeError(f"rater {name!r} is given twice in {text!r}")
    return names


def _seconds(text: str) -> float:
    """An argparse ``type``: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return value


#: ``arl demo`` flags that only the rating page uses (default None: not given)
_WEB_FLAGS = ("raters", "host", "port", "allow_remote", "timeout", "video_size", "frame_skip")
#: DemoConfig fields that are ``arl demo`` flags (run_demo's errors name the field)
_DEMO_FLAGS = {"out", "seed", "iterations", "samples", "max_queries", "oracle", "query"}
_DEMO_FLAGS |= set(_WEB_FLAGS)


def _count(n: int, noun: str) -> str:
    """``"1 rating"``, ``"2 ratings"``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


#: ``arl reproduce`` defaults of ``--out`` and ``--workers``
_REPRODUCE_OUT = "results"
_REPRODUCE_WORKERS = 2


@contextlib.contextmanager
def _as_flags(fields: Collection[str]) -> Iterator[None]:
    """Re-raise an error that names a field of ``fields`` (``"samples: ..."``) as one
    naming its flag (``"--samples: ..."``), of the same class."""
    try:
        yield
    except ARLError as exc:
        field, sep, rest = str(exc).partition(":")
        if sep and field in fields:  # the same exception: its class and notes are kept
            exc.args = (f"--{field.replace('_', '-')}:{rest}", *exc.args[1:])
        raise


def _given(value: Any) -> bool:
    """A flag with default None (or a ``store_true`` one) was given."""
    return value is not None and value is not False


def _demo(args: argparse.Namespace) -> int:
    from arl_wrappers.demo import DemoConfig, run_demo

    if args.oracle != "web":
        for name in _WEB_FLAGS:
            if _given(getattr(args, name)):
                flag = "--" + name.replace("_", "-")
                raise ConfigurationError(f"{flag}: only with --oracle web (the rating page)")
    _check_out_folder(args.out, "--out")
    cfg = DemoConfig(
        out=args.out,
        seed=args.seed,
        progress_bar=not args.no_progress,
        oracle=args.oracle,
        query=args.query,
    )
    if args.quick:
        cfg.iterations, cfg.samples = 4, 20
    if args.iterations is not None:
        cfg.iterations = args.iterations
    if args.samples is not None:
        cfg.samples = args.samples
    cfg.max_queries = args.max_queries
    for name in _WEB_FLAGS:
        value = getattr(args, name)
        if _given(value):
            setattr(cfg, name, value)
    try:
        with _as_flags(_DEMO_FLAGS):
            s = run_demo(cfg)
    except KeyboardInterrupt:
        if cfg.oracle == "web":
            print(
                f"arl demo: stopped; every confirmed answer is in {cfg.out}/ratings.db: run "
                "the same command again to go on from the last finished iteration",
                file=sys.stderr,
            )
        raise
    answers = f"{s['ratings']} ratings"
    if cfg.query != "rating" or cfg.oracle == "web":
        n, n_c = s.get("answers", s["ratings"]), s.get("comparisons", 0)
        kinds = f"{_count(s['ratings'], 'rating')}, {_count(n_c, 'comparison')}"
        answers = f"{_count(n, 'answer')} ({kinds}"
        if cfg.oracle == "web":
            answers += f", {s.get('from_store', 0)} of them from the store"
        answers += ")"
    final = s["final_true_reward"]
    reward = "n/a" if final is None else f"{final:.1f}"
    print(
        f"five-link reaching, REPS + EPD: final true reward {reward} "
        f"of 1000 with {answers} over {s['episodes']} episodes in "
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
    if res.get("complete"):
        print(f"already complete (same code and settings): {res['records']}", flush=True)
        return
    print(f"wrote {res['records']} and {res['figure']} in {res['wall_s']:.0f} s", flush=True)


def _reproduce_seeds(args: argparse.Namespace, exp: Any) -> int | list[int]:
    """The seeds ``arl reproduce`` runs ``exp`` with (``--quick``: 1 unless given)."""
    seeds: int | list[int] = args.seeds if args.seeds is not None else exp.seeds
    if args.seed_list is not None:
        seeds = args.seed_list
    if args.quick and args.seeds is None and args.seed_list is None:
        seeds = 1
    return seeds


def _reproduce(args: argparse.Namespace) -> int:
    from arl_wrappers.experiments import EXPERIMENTS, get_experiment, run_experiment
    from arl_wrappers.experiments.runner import check_previous_results
    from arl_wrappers.experiments.training import check_method

    run_flags = [
        flag
        for flag, value in (
            ("--seeds", args.seeds),
            ("--seed-list", args.seed_list),
            ("--quick", args.quick),
            ("--out", args.out),
            ("--workers", args.workers),
            ("--no-progress", args.no_progress),
            ("--overwrite", args.overwrite),
            ("--resume", args.resume),
        )
        if _given(value)
    ]
    if args.list:
        given = [flag for flag, v in (("NAME", args.name), ("--all", args.all)) if _given(v)]
        if given + run_flags:
            raise ConfigurationError(
                f"--list: lists the experiments and exits; {given + run_flags} do nothing"
            )
    if not (args.name or args.all) and run_flags:
        raise ConfigurationError(
            f"name: give NAME or --all; see --list (got {run_flags} without an experiment)"
        )
    if args.list or not (args.name or args.all):
        for name, exp in EXPERIMENTS.items():
            methods = ", ".join(m.label for m in exp.methods)
            print(f"{name}\t{exp.title}\t[{methods}]")
        return 0
    if args.all and args.name:
        raise ConfigurationError(f"name: give either NAME ({args.name!r}) or --all, not both")
    names = list(EXPERIMENTS) if args.all else [args.name]
    exps = [get_experiment(n) for n in names]
    for exp in exps:  # each is checked again as it starts; a bad one fails before the first
        for method in exp.methods:
            check_method(method, exp)
    out = args.out if args.out is not None else _REPRODUCE_OUT
    workers = args.workers if args.workers is not None else _REPRODUCE_WORKERS
    _check_out_folder(out, "--out")
    if not args.overwrite:  # another run's results under OUT/NAME: refused before the first
        for exp in exps:
            check_previous_results(
                exp,
                _reproduce_seeds(args, exp),
                quick=args.quick,
                out=out,
                name="--out",
                hint="--overwrite",
            )
    t0 = time.perf_counter()
    for exp in exps:
        if args.all:
            print(f"== {exp.name}: {exp.title}", flush=True)
        with _as_flags({"out"}):
            res = run_experiment(
                exp,
                _reproduce_seeds(args, exp),
                quick=args.quick,
                out=out,
                workers=workers,
                progress_bar=not args.no_progress,
                overwrite=args.overwrite,
                resume=args.resume,
            )
        _print_summary(res)
    if args.all:
        wall = time.perf_counter() - t0
        print(f"{len(exps)} experiments in {wall:.0f} s under {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``arl`` (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="arl", description="Active reward learning tools.")
    parser.add_argument("--version", action="version", version=f"arl_wrappers {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="REPS + EPD on five-link reaching, with the paper's noisy oracle or a person",
        description="Learn the five-link reaching task from a GP reward model and a "
        "programmed noisy expert (sigma = 20) queried by EPD; writes the ratings store, a "
        "plot and a per-iteration CSV. --oracle web: people answer on a local web page "
        "instead (its URL, one per rater with their token, is printed first); the run "
        "is resumable: run the same command again after a crash or Ctrl-C.",
    )
    demo.add_argument("--out", type=_text, default="results/demo", help="output folder")
    demo.add_argument(
        "--seed", type=_int_type(0, MAX_SEED), default=0, help=f"seed in [0, {MAX_SEED}]"
    )
    demo.add_argument(
        "--iterations", type=_int_type(1), default=None, help="REPS iterations, >= 1 (40)"
    )
    demo.add_argument(
        "--samples", type=_int_type(2), default=None, help="rollouts per iteration, >= 2 (50)"
    )
    demo.add_argument(
        "--max-queries",
        type=_int_type(1),
        default=None,
        help="answers to ask for over the run, stored ones included (default: no limit)",
    )
    demo.add_argument("--quick", action="store_true", help="a tiny budget (smoke test)")
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")
    demo.add_argument(
        "--oracle",
        choices=["noisy", "web"],
        default="noisy",
        help="who answers: the programmed noisy expert, or people on a web page",
    )
    demo.add_argument(
        "--query",
        choices=["rating", "comparison", "mixed"],
        default="rating",
        help="what to ask: ratings, comparisons of two episodes, or either",
    )
    demo.add_argument(
        "--raters",
        type=_rater_list,
        default=None,
        help="web: several raters, e.g. ann,bo (a URL with a token each)",
    )
    demo.add_argument(
        "--host", type=_text, default=None, help="web: address to listen on (127.0.0.1)"
    )
    demo.add_argument(
        "--port",
        type=_int_type(0, 65535),
        default=None,
        help="web: port in [0, 65535] (0: a free one, the default)",
    )
    demo.add_argument(
        "--allow-remote", action="store_true", help="web: allow a non-loopback --host address"
    )
    demo.add_argument(
        "--timeout",
        type=_seconds,
        default=None,
        help="web: seconds to wait for each answer before skipping it (default: wait)",
    )
    demo.add_argument(
        "--video-size",
        type=_int_type(16, 1024),
        default=None,
        help="web: video width and height in pixels (320)",
    )
    demo.add_argument(
        "--frame-skip",
        type=_int_type(1, 100),
        default=None,
        help="web: render every k-th of the 100 control steps (2)",
    )
    demo.set_defaults(func=_demo)
    rep = sub.add_parser(
        "reproduce",
        help="run one of the paper's experiments (see --list)",
        description="Run a paper experiment (or --all of them) over seeds in parallel "
        "processes; writes per-iteration CSVs, summary.json and the figure under OUT/NAME/. "
        "--quick: a tiny budget and 1 seed unless --seeds/--seed-list say otherwise. "
        "OUT/NAME is replaced as a whole once every run has finished; one that holds "
        "another run (another --quick, seeds, methods or budget) is refused unless "
        "--overwrite.",
    )
    rep.add_argument("name", nargs="?", default=None, help="experiment name (see --list)")
    rep.add_argument("--list", action="store_true", help="list the experiments and exit")
    rep.add_argument("--all", action="store_true", help="run every experiment, one after another")
    seeds = rep.add_mutually_exclusive_group()
    seeds.add_argument(
        "--seeds",
        type=_int_type(1, MAX_SEEDS),
        default=None,
        help=f"seeds 0..K-1, 1 <= K <= {MAX_SEEDS} (default: the experiment's, 10)",
    )
    seeds.add_argument(
        "--seed-list", type=_seed_list, default=None, help="explicit distinct seeds, e.g. 3,4,5"
    )
    rep.add_argument("--quick", action="store_true", help="reduced budget (smoke test)")
    # defaults None (filled in by _reproduce) so that --list can refuse them when given
    rep.add_argument(
        "--out", type=_text, default=None, help=f"results root folder ({_REPRODUCE_OUT})"
    )
    rep.add_argument(
        "--workers",
        type=_int_type(1),
        default=None,
        help=f"worker processes (spawn), >= 1 ({_REPRODUCE_WORKERS})",
    )
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.add_argument(
        "--overwrite",
        action="store_true",
        help="replace OUT/NAME even when it holds another run (another --quick, seeds, "
        "methods or budget); the same run again replaces it without this",
    )
    rep.add_argument(
        "--resume",
        action="store_true",
        help="reuse the runs an interrupted run of the same experiment, code and settings "
        "finished (kept in OUT/.NAME.tmp-*); run only the others",
    )
    rep.set_defaults(func=_reproduce)
    ratings = sub.add_parser("ratings", help="inspect or export a rating store")
    ratings.add_argument("action", choices=["list", "export"])
    ratings.add_argument(
        "--store", type=_text, required=True, help="path of an existing SQLite rating store"
    )
    ratings.add_argument(
        "--out",
        type=_text,
        default=None,
        help="CSV path for export (overwritten; default ratings.csv or comparisons.csv)",
    )
    ratings.add_argument(
        "--what",
        choices=["ratings", "comparisons"],
        default=None,
        help="what export writes: one row per rating (default) or per comparison",
    )
    ratings.add_argument(
        "--run-id", type=_run_id, default=None, help="only this run (default or all: every run)"
    )
    ratings.set_defaults(func=_ratings)
    ui = sub.add_parser(
        "ui",
        help="serve a local web page to browse a rating store and export it",
        description="Browse the ratings of a running or finished run (and their videos) "
        "and export them to CSV. The training process's WebOracle serves the rating "
        "page itself; this command only needs the store. Stop with Ctrl-C.",
    )
    ui.add_argument(
        "--store", type=_text, required=True, help="path of an existing SQLite rating store"
    )
    ui.add_argument(
        "--run-id", type=_run_id, default=None, help="run shown first (default: every run)"
    )
    ui.add_argument(
        "--media-dir",
        type=_text,
        default=None,
        help="folder of the videos (default: <store stem>-media)",
    )
    ui.add_argument(
        "--host", type=_text, default="127.0.0.1", help="address to listen on (loopback)"
    )
    ui.add_argument(
        "--port", type=_int_type(0, 65535), default=0, help="port in [0, 65535] (0: a free one)"
    )
    ui.add_argument(
        "--allow-remote", action="store_true", help="allow a non-loopback --host address"
    )
    ui.add_argument("--open", action="store_true", help="open the page in a browser")
    ui.set_defaults(func=_ui)
    return parser


def _print_notes(exc: BaseException) -> None:
    """Print the exception's notes (``add_note``), one ``arl: note: ...`` line each: e.g.
    the run that failed, or the folder ``arl reproduce`` kept the finished runs in."""
    for note in getattr(exc, "__notes__", None) or ():
        print(f"arl: note: {note}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``arl`` console script; returns the exit status.

    Returns 0 on success and 2 when the library refuses an argument (an
    :class:`~arl_wrappers.errors.ARLError`, printed as ``arl: error: MESSAGE``), 130
    on Ctrl-C (``arl: interrupted``); argparse's own usage errors exit
    (``SystemExit``) with status 2. The error's notes follow, one ``arl: note: NOTE``
    line each (``arl reproduce``: the run that failed, the folder that keeps the runs
    that finished).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ARLError as exc:
        print(f"arl: error: {exc}", file=sys.stderr)
        _print_notes(exc)
        return 2
    except KeyboardInterrupt as exc:
        print("arl: interrupted", file=sys.stderr)
        _print_notes(exc)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
