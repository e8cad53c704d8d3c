"""The generic experiment runner behind ``arl reproduce``.

:func:`run_experiment` runs every (method, seed) pair of an :class:`Experiment` in its
own process and writes per-run CSVs, ``records.csv``, ``summary.json`` and a figure
under ``OUT/NAME/``.

Rationale and details: docs/experiments.md §1.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers._atomic import atomic_open
from arl_wrappers._validation import check_int, is_int
from arl_wrappers.errors import StoreError
from arl_wrappers.experiments import _run_cache
from arl_wrappers.experiments.config import (
    MAX_SEED,
    MAX_SEEDS,
    PESTLE_FAILING_PRESHAPE,
    RECORD_KEYS,
    TASKS,
    Experiment,
    Method,
    RunResult,
    Task,
    method_slug,
)
from arl_wrappers.experiments.training import (
    RATER_KINDS,
    check_method,
    make_acquisition,
    make_learner,
    make_oracle,
    train_agent,
    train_sb3,
)
from arl_wrappers.plots import sample_std

__all__ = [
    "MAX_SEED",
    "MAX_SEEDS",
    "PESTLE_FAILING_PRESHAPE",
    "RATER_KINDS",
    "RECORD_KEYS",
    "TASKS",
    "Experiment",
    "Method",
    "RunResult",
    "Task",
    "check_previous_results",
    "make_acquisition",
    "make_learner",
    "make_oracle",
    "read_records",
    "run_experiment",
    "run_method",
    "seed_list",
    "summarize",
    "train_agent",
    "train_sb3",
]


# --------------------------------------------------------------------------- one run


def run_method(exp: Experiment, method: Method, seed: int, quick: bool, out: str) -> RunResult:
    """Run one (method, seed) of ``exp`` (in a worker process); writes its CSV.

    The run computes on one torch thread; the caller's thread count is restored
    afterwards (``workers=1`` runs this in the caller's process).
    """
    import torch

    import arl_envs  # noqa: F401  (registers the ids)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_method(exp, method, seed, quick, out)
    finally:
        torch.set_num_threads(threads)


def _run_method(exp: Experiment, method: Method, seed: int, quick: bool, out: str) -> RunResult:
    """:func:`run_method` without the thread handling."""
    t0 = time.perf_counter()
    task = TASKS[method.task or exp.task]
    extra: dict[str, Any] = {}
    if method.learner == "bo":
        from arl_wrappers.experiments.bo import run_bo

        records = run_bo(task, exp, method, seed, quick)
    elif method.learner == "irl":
        from arl_wrappers.experiments.irl import run_irl

        records = run_irl(task, exp, method, seed, quick)
    elif method.learner == "sb3":
        records = train_sb3(task, exp, method, seed, quick)
    elif method.learner == "transfer":
        records, extra = _run_transfer(exp, method, seed, quick, out)
    else:
        learner = make_learner(task, method, exp, seed)
        records, _ = train_agent(task, exp, method, seed, quick, learner)
    wall = time.perf_counter() - t0
    path = Path(out) / exp.name / "runs" / f"{method_slug(method.label)}_seed{seed}.csv"
    _write_csv(path, records)
    return RunResult(method.label, seed, records, wall, extra)


def _run_transfer(
    exp: Experiment, method: Method, seed: int, quick: bool, out: str
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Grasping: learn the box with ARL, then each of ``method.options["targets"]``
    (default the pestle) from the box's stored ratings only, with no new queries."""
    from arl_wrappers.store import RatingStore

    folder = Path(out) / exp.name / "stores"
    folder.mkdir(parents=True, exist_ok=True)
    db = folder / f"{method_slug(method.label)}_seed{seed}.db"
    if db.exists():
        db.unlink()
    box_run = f"box-seed{seed}"
    box_task = TASKS["grasp_box"]
    store = RatingStore(db, run_id=box_run, outcome_dim=box_task.outcome_dim)
    box_method = replace(method, label=f"{method.label} box")
    learner = make_learner(box_task, box_method, exp, seed, store=store)
    records, _ = train_agent(box_task, exp, box_method, seed, quick, learner)
    n_box = learner.total_queries
    store.close()
    for name in method.options.get("targets", ("grasp_pestle",)):
        target = TASKS[name]
        suffix = _TRANSFER_LABELS.get(name, name)
        store = RatingStore(
            db, run_id=f"{method_slug(suffix)}-seed{seed}", outcome_dim=target.outcome_dim
        )
        target_method = replace(method, label=f"{method.label} {suffix}")
        learner = make_learner(
            target, target_method, exp, seed, store=store, seed_ratings=[box_run], max_queries=0
        )
        target_records, _ = train_agent(target, exp, target_method, seed, quick, learner)
        store.close()
        for r in target_records:
            r["transferred_ratings"] = n_box
        records += target_records
    return records, {"box_ratings": n_box, "store": str(db)}


#: How :func:`_run_transfer` labels a target task's curve (after the method's label).
_TRANSFER_LABELS = {"grasp_pestle": "pestle", "grasp_pestle_failing": "pestle, failing start"}


# --------------------------------------------------------------------------- I/O
def _write_csv(path: Path, records: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``records`` to ``path`` atomically (the previous file survives a failure)."""
    _make_folder(path.parent)
    keys = list(RECORD_KEYS)
    for r in records:
        keys += [k for k in r if k not in keys]
    with atomic_open(path, "w", name="out", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        for r in records:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})
    return path


def _make_folder(folder: Path) -> None:
    """``mkdir -p folder``; an OSError becomes a :class:`StoreError` naming ``out``."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"out: cannot create folder {str(folder)!r}: {exc}") from exc


def _check_out(out: str | Path) -> Path:
    """``out`` as a Path, refused (naming ``out``) unless it is or can become a folder.

    Creates nothing: a missing ``out`` passes when its nearest existing ancestor is a
    writable folder.
    """
    if not isinstance(out, str | os.PathLike):
        raise StoreError(f"out: expected a str or os.PathLike, got {type(out).__name__}")
    folder = Path(out)
    if not os.fspath(folder).strip():
        raise StoreError(f"out: expected a folder path, got {os.fspath(out)!r}")
    probe = folder
    while not probe.exists() and probe != probe.parent:
        if probe.is_symlink():  # a dangling link cannot become a folder
            raise StoreError(f"out: {str(probe)!r} is a broken symbolic link")
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise StoreError(f"out: {str(probe)!r} is a file, expected a folder")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise StoreError(f"out: folder {str(probe)!r} is not writable")
    return folder


def seed_list(seeds: Any, name: str = "seeds") -> list[int]:
    """The seeds of a run: a count K (seeds ``0..K-1``) or explicit seeds.

    Args:
        seeds: an int K in ``[1, MAX_SEEDS]`` or a non-empty sequence (iterable) of
            at most :data:`MAX_SEEDS` distinct ints in ``[0, MAX_SEED]``.
        name: the argument name used in error messages.

    Returns:
        The seeds, in the given order.

    Raises:
        ValueRangeError: (naming ``name``) anything else -- a count < 1 would run
            nothing and overwrite the results with empty ones.
    """
    from arl_wrappers.errors import ValueRangeError

    if is_int(seeds):
        count = int(seeds)
        if not 1 <= count <= MAX_SEEDS:
            raise ValueRangeError(f"{name}: expected a seed count in [1, {MAX_SEEDS}], got {count}")
        return list(range(count))
    if isinstance(seeds, str | bytes | Mapping) or not isinstance(seeds, Iterable):
        raise ValueRangeError(
            f"{name}: expected a seed count or a sequence of seeds, got {type(seeds).__name__}"
        )
    values = list(seeds)
    if not values:
        raise ValueRangeError(f"{name}: expected at least one seed, got none")
    if len(values) > MAX_SEEDS:
        raise ValueRangeError(f"{name}: expected at most {MAX_SEEDS} seeds, got {len(values)}")
    out: list[int] = []
    for v in values:
        if not is_int(v):
            raise ValueRangeError(f"{name}: expected integer seeds, got {v!r}")
        if not 0 <= int(v) <= MAX_SEED:
            raise ValueRangeError(f"{name}: expected seeds in [0, {MAX_SEED}], got {int(v)}")
        if int(v) in out:
            raise ValueRangeError(f"{name}: seed {int(v)} is given twice")
        out.append(int(v))
    return out


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a CSV written by the runner, numbers parsed (empty cells: None)."""
    rows = []
    with Path(path).open(newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            parsed: dict[str, Any] = {}
            for k, v in row.items():
                if v == "":
                    parsed[k] = None
                    continue
                try:
                    parsed[k] = float(v) if k not in ("method", "lengthscale") else v
                except ValueError:
                    parsed[k] = v
            rows.append(parsed)
    return rows


def _mean_std(values: Iterable[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(sample_std(v)), "n": int(v.size)}


def summarize(exp: Experiment, results: Sequence[RunResult]) -> dict[str, Any]:
    """Per curve, mean ± std over seeds: the final true reward of the policy, the best
    true reward its policy reached over the run (``best_true_reward``: Table 2 reports
    "the best policy reached" after k user interactions), the best rollout's true
    reward over the run (``best_rollout_true_reward``, where the records have it), and
    total queries."""
    # each curve's wall times: those of the runs whose records carry its exact label
    # (a transfer run's "T box" and "T pestle" curves are both run "T"'s)
    walls: dict[str, list[float]] = {}
    for r in results:
        for label in dict.fromkeys(str(rec.get("method", r.method)) for rec in r.records):
            walls.setdefault(label, []).append(r.wall_s)
    out: dict[str, Any] = {}
    for label, runs in _groups(results).items():
        last = [run[-1] for run in runs if run]
        out[label] = {
            "final_true_reward": _mean_std(rec["true_reward"] for rec in last),
            "best_true_reward": _mean_std(
                max(float(rec["true_reward"]) for rec in run) for run in runs if run
            ),
            "total_queries": _mean_std(float(rec.get("total_queries") or 0.0) for rec in last),
            "seeds": sorted(int(rec["seed"]) for rec in last),
            "wall_s": _mean_std(walls.get(label, [])),
        }
        best_rollouts = [
            max(float(r["best_sample_true_reward"]) for r in run)
            for run in runs
            if run and all(r.get("best_sample_true_reward") is not None for r in run)
        ]
        if best_rollouts:  # the best single rollout the run sampled (Table 2's other reading)
            out[label]["best_rollout_true_reward"] = _mean_std(best_rollouts)
        if any(rec.get("grade") is not None for rec in last):
            out[label]["final_grade"] = _mean_std(rec.get("grade") for rec in last)
    return out


def _groups(results: Sequence[RunResult]) -> dict[str, list[list[dict[str, Any]]]]:
    groups: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for r in results:
        for rec in r.records:
            groups.setdefault(str(rec.get("method", r.method)), {}).setdefault(r.seed, []).append(
                rec
            )
    return {k: [v[s] for s in sorted(v)] for k, v in groups.items()}


def plot_experiment(exp: Experiment, results: Sequence[RunResult], path: str | Path) -> Path:
    """The experiment's figure (see :attr:`Experiment.kind`)."""
    from arl_wrappers import plots

    groups = _groups(results)
    if exp.kind == "queries":
        return plots.plot_reward_vs_queries(groups, path, title=exp.title)
    if exp.kind == "table":
        return plots.plot_table_bars(groups, path, title=exp.title)
    return plots.plot_learning_curves(groups, path, title=exp.title)


def _chosen_methods(exp: Experiment, methods: Sequence[str] | None) -> list[Method]:
    """The methods of ``exp`` that ``methods`` (labels; None: all) selects, in the
    experiment's order; a ConfigurationError naming ``methods`` for anything else."""
    from arl_wrappers.errors import ConfigurationError

    labels = [m.label for m in exp.methods]
    if methods is not None:
        if isinstance(methods, str) or not all(isinstance(m, str) for m in methods):
            raise ConfigurationError(f"methods: expected a sequence of labels, got {methods!r}")
        unknown = [m for m in methods if m not in labels]
        if not methods:
            raise ConfigurationError(f"methods: expected at least one of {labels}, got none")
        if unknown:
            raise ConfigurationError(
                f"methods: no method {unknown[0]!r} in {exp.name!r}; expected labels of {labels}"
            )
    return [m for m in exp.methods if methods is None or m.label in methods]


def _curve_methods(curves: Iterable[str], labels: Sequence[str]) -> list[str]:
    """The method labels behind a summary's curves: a curve's own label where it is
    one, else the longest label it extends by a space (a transfer run's "T (priors)
    box" is method "T (priors)", not "T")."""
    found: list[str] = []
    for curve in curves:
        parents = [m for m in labels if curve == m or curve.startswith(m + " ")]
        label = max(parents, key=len) if parents else curve
        if label not in found:
            found.append(label)
    return found


def _seeds_text(seeds: Sequence[int]) -> str:
    """Sorted seeds, shortened beyond 12 of them."""
    s = sorted(seeds)
    return str(s) if len(s) <= 12 else f"{len(s)} seeds {s[0]}..{s[-1]}"


def _check_previous(
    exp: Experiment,
    folder: Path,
    quick: bool,
    seeds: Sequence[int],
    labels: Sequence[str],
    name: str,
    hint: str,
) -> None:
    """Refuse (naming ``name``) to replace ``folder`` when its ``summary.json`` says
    it holds another run of ``exp``: another quick flag, seed set, method set, budget
    or configuration (the experiment's settings and its methods' parameters). A summary
    that cannot be read, or lacks a field, is not known to differ in it."""
    summary = folder / "summary.json"
    try:
        doc = json.loads(summary.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # none there, or not one the runner wrote
        return
    if not isinstance(doc, dict):
        return
    iterations, samples = exp.budget(quick)
    budget = {"iterations": iterations, "samples": samples}
    diffs: list[str] = []
    if "quick" in doc and bool(doc["quick"]) != bool(quick):
        diffs.append(f"quick={bool(doc['quick'])} there, quick={bool(quick)} here")
    old_seeds = doc.get("seeds")
    if isinstance(old_seeds, list) and sorted(map(str, old_seeds)) != sorted(map(str, seeds)):
        try:
            there = _seeds_text([int(v) for v in old_seeds])
        except (TypeError, ValueError):
            there = repr(old_seeds)
        diffs.append(f"seeds {there} there, {_seeds_text(seeds)} here")
    if isinstance(doc.get("methods"), dict):
        old_methods = _curve_methods(map(str, doc["methods"]), [m.label for m in exp.methods])
        if sorted(old_methods) != sorted(labels):
            diffs.append(f"methods {sorted(old_methods)} there, {sorted(labels)} here")
    if "budget" in doc and doc["budget"] != budget:
        diffs.append(f"budget {doc['budget']} there, {budget} here")
    if isinstance(doc.get("config"), dict):
        diffs += _config_diffs(doc["config"], exp)
    if diffs:
        raise StoreError(
            f"{name}: {str(folder)!r} holds another run of {exp.name!r} ({'; '.join(diffs)}); "
            f"give another {name} folder, or {hint} to replace it"
        )


def _strict_json(value: Any) -> Any:
    """``value`` with every non-finite float (a curve with no finite value) as None:
    ``NaN`` is not JSON, and strict readers refuse a file that holds it."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict_json(v) for v in value]
    return value


def _complete_results(
    exp: Experiment,
    folder: Path,
    quick: bool,
    seeds: Sequence[int],
    labels: Sequence[str],
    digest: str,
) -> dict[str, Any] | None:
    """With ``resume``: the results ``folder`` already holds when they are of this very
    run (the same code digest, quick flag, seeds, methods, budget and settings), as
    :func:`run_experiment` returns them (``"complete": True``, ``wall_s`` 0); None
    otherwise."""
    try:
        doc = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not (folder / "records.csv").is_file():
        return None
    iterations, samples = exp.budget(quick)
    same = (
        doc.get("code_sha256") == digest
        and doc.get("code_sha256_end", digest) == digest
        and doc.get("quick") is bool(quick)
        and sorted(map(str, doc.get("seeds") or [])) == sorted(map(str, seeds))
        and doc.get("budget") == {"iterations": iterations, "samples": samples}
        and isinstance(doc.get("methods"), dict)
        and sorted(_curve_methods(map(str, doc["methods"]), [m.label for m in exp.methods]))
        == sorted(labels)
        and isinstance(doc.get("config"), dict)
        and not _config_diffs(doc["config"], exp)
    )
    if not same:
        return None
    figures = sorted(folder.glob("*.png"))
    figure = folder / f"{exp.name}.png"
    return {
        "summary": doc["methods"],
        "figure": figure if figure.is_file() or not figures else figures[0],
        "records": folder / "records.csv",
        "wall_s": 0.0,
        "complete": True,
    }


def _config_diffs(old: dict[str, Any], exp: Experiment) -> list[str]:
    """How a stored ``summary.json`` config differs from ``exp``'s: the settings (and
    the methods, by label) whose values differ, compared as JSON. A field only one side
    has (a config of another version) is not known to differ."""
    new = json.loads(json.dumps(_config_doc(exp), default=str))
    diffs = [
        f"{key} {old[key]!r} there, {new[key]!r} here"
        for key in new
        if key not in ("methods", "name") and key in old and old[key] != new[key]
    ]
    if isinstance(old.get("methods"), list):
        mine = {m.get("label"): m for m in new["methods"]}
        changed = sorted(
            str(m.get("label"))
            for m in old["methods"]
            if isinstance(m, dict)
            and m.get("label") in mine
            and any(k in m and m[k] != v for k, v in mine[m.get("label")].items())
        )
        if changed:
            diffs.append(f"the settings of methods {changed} differ")
    return diffs


def check_previous_results(
    exp: Experiment,
    seeds: int | Sequence[int] | None = None,
    *,
    quick: bool = False,
    out: str | Path = "results",
    methods: Sequence[str] | None = None,
    name: str = "out",
    hint: str = "overwrite=True",
) -> None:
    """Refuse to replace the results of another run of ``exp`` under ``out``.

    What :func:`run_experiment` checks before its first run unless ``overwrite``:
    ``out/exp.name/summary.json``, where there is one, must record the same quick
    flag, seed set, method set and budget as this run (re-running the same
    configuration to refresh its results is allowed).

    Args:
        exp, seeds, quick, out, methods: as for :func:`run_experiment`.
        name: the argument named in the error (``--out`` for the command line).
        hint: how the caller overwrites (``--overwrite`` for the command line).

    Raises:
        StoreError: (naming ``name``) the folder holds another run; the message says
            which settings differ and how to overwrite. ``seeds``, ``methods`` and
            ``out`` are refused as by :func:`run_experiment`.
    """
    from arl_wrappers.errors import ConfigurationError

    if not isinstance(exp, Experiment):
        raise ConfigurationError(f"exp: expected an Experiment, got {type(exp).__name__}")
    seeds_ = seed_list(exp.seeds if seeds is None else seeds)
    labels = [m.label for m in _chosen_methods(exp, methods)]
    folder = _check_out(out) / exp.name
    _check_previous(exp, folder, quick, seeds_, labels, name, hint)


@contextlib.contextmanager
def _one_omp_thread_while_starting() -> Iterator[None]:
    """``OMP_NUM_THREADS=1`` while the worker processes are started (they inherit it:
    one BLAS thread, whatever the caller's setting, so that records do not depend on
    it); the caller's value, or its absence, is restored after."""
    previous = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = previous


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued runs of ``pool`` and end the running ones (a run has
    failed: they are not waited for, and write nothing after the caller cleans up)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.terminate()
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.join(timeout=10)


def _run_jobs(
    exp: Experiment,
    jobs: Sequence[tuple[Method, int]],
    quick: bool,
    out: str,
    workers: int,
    bar: Any,
    on_done: Any = None,
) -> list[RunResult]:
    """Every (method, seed) of ``jobs`` (``workers`` > 1: in spawned processes); their
    results in the order of ``jobs``, each passed to ``on_done`` (if given) as it
    arrives. The first failure is raised at once, with a note naming its run; the other
    runs are cancelled."""
    if workers <= 1:
        done: list[RunResult] = []
        for m, s in jobs:
            try:
                done.append(run_method(exp, m, s, quick, out))
            except Exception as exc:
                exc.add_note(f"in run {m.label!r} seed {s}")
                raise
            if on_done is not None:
                on_done(done[-1])
            if bar is not None:
                bar.update(1)
        return done
    import multiprocessing as mp

    results: list[RunResult | None] = [None] * len(jobs)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        with _one_omp_thread_while_starting():  # the workers start as runs are submitted
            futures: dict[Future[RunResult], int] = {
                pool.submit(run_method, exp, m, s, quick, out): i for i, (m, s) in enumerate(jobs)
            }
        for f in as_completed(futures):
            i = futures[f]
            try:
                results[i] = f.result()
            except Exception as exc:
                exc.add_note(f"in run {jobs[i][0].label!r} seed {jobs[i][1]}")
                raise
            if on_done is not None:
                on_done(results[i])
            if bar is not None:
                bar.update(1)
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown(wait=True)
    return [r for r in results if r is not None]


def _replace_folder(new: Path, folder: Path, scratch: Path) -> None:
    """Put the finished ``new`` folder in the place of ``folder``: the previous one
    (if any) is renamed into ``scratch`` first (and removed with it), and put back if
    ``new`` cannot be moved in."""
    old = None
    if folder.exists():
        old = scratch / f"{folder.name}.previous"
        try:
            os.replace(folder, old)
        except OSError as exc:
            raise StoreError(
                f"out: cannot move {str(folder)!r} aside to replace it: {exc}"
            ) from exc
    try:
        os.replace(new, folder)
    except OSError as exc:
        if old is not None:
            with contextlib.suppress(OSError):
                os.replace(old, folder)
        raise StoreError(f"out: cannot move the new results to {str(folder)!r}: {exc}") from exc


def _warn_left_scratch(parent: Path, name: str) -> None:
    """Warn about scratch folders of experiment ``name`` under ``parent`` that a killed
    run (SIGKILL, power loss) left behind: they may hold its finished runs' CSVs, so they
    are named, not removed."""
    left = [p.name for p in _run_cache.scratch_folders(parent, name)]
    if left:
        warnings.warn(
            f"out: {str(parent)!r} holds {len(left)} scratch folder(s) of an earlier "
            f"run of {name!r} that did not finish ({', '.join(left)}); they keep "
            "that run's finished CSVs, if any (resume=True, arl reproduce --resume, "
            "reuses them); remove them when done with them",
            RuntimeWarning,
            stacklevel=3,
        )


def _keep_finished_runs(exc: BaseException, scratch: Path, runs: Path) -> None:
    """After a failure: keep ``scratch`` if runs finished there (hours of compute,
    named in a note on ``exc``), else remove it."""
    finished = sorted(runs.glob("*.csv")) if runs.is_dir() else []
    if finished:
        exc.add_note(
            f"the {len(finished)} runs that finished are kept in {str(runs)!r}: the same "
            "run again with resume=True (arl reproduce --resume) reuses them (or remove "
            f"{str(scratch)!r} when done with them)"
        )
    else:
        shutil.rmtree(scratch, ignore_errors=True)


def run_experiment(
    exp: Experiment,
    seeds: int | Sequence[int] | None = None,
    *,
    quick: bool = False,
    out: str | Path = "results",
    workers: int = 2,
    progress_bar: bool = True,
    methods: Sequence[str] | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> dict[str, Any]:
    """Run every (method, seed) of ``exp`` in parallel and write CSVs, figure, summary.

    Args:
        exp: the experiment.
        seeds: a count (seeds ``0..K-1``) or explicit seeds; default ``exp.seeds``.
        quick: the reduced ``--quick`` budget.
        out: results root; files go to ``out/exp.name/``.
        workers: worker processes (``spawn``); 1 runs in this process.
        progress_bar: a tqdm bar over runs.
        methods: only these method labels (default all).
        overwrite: replace ``out/exp.name/`` even when its ``summary.json`` records
            another run (another quick flag, seed set, method set or budget; see
            :func:`check_previous_results`). A re-run of the same configuration
            replaces it without this.
        resume: reuse the runs that an interrupted run of ``exp`` finished (kept in
            its scratch folders ``out/.NAME.tmp-*``) when they were made by the same
            code (digest), quick flag, budget and settings; only the other runs are
            run. The results equal those of a run never interrupted (every column,
            ``seconds`` included, as the first run measured it); ``summary.json``'s
            ``wall_s`` is this call's and ``resumed`` names what it reused. Scratch
            folders that held only reused runs, and that no running process holds,
            are removed once the results are in place. When ``out/NAME`` already holds
            this very run's results (same digest, quick flag, seeds, methods, budget and
            settings), nothing runs and they are returned with ``"complete": True``.

    Returns:
        ``{"summary": ..., "figure": path, "records": path, "wall_s": ...}``.

    Raises:
        ValueRangeError: ``seeds`` (see :func:`seed_list`) or ``workers`` (an int
            >= 1) is out of range.
        ConfigurationError: ``exp`` is not an :class:`Experiment`, ``methods``
            names no method of it, ``overwrite`` is not a bool, or what a chosen
            method's runs would build (its acquisitions, oracle, GP and learner)
            refuses its configuration (:func:`check_method`).
        StoreError: ``out`` is a file or cannot be created or written, or (naming
            ``out``) ``out/exp.name`` holds another run and ``overwrite`` is False.
        Exception: the first run that fails, re-raised at once (the other runs are
            cancelled) with a note ``in run 'LABEL' seed K``.

    Every argument is checked before anything runs or is written. The experiment is
    written into a scratch folder beside ``out/exp.name`` (``out/.NAME.tmp-*``) that
    replaces ``out/exp.name`` only once every run, ``records.csv``, the figure and
    ``summary.json`` are written, so the folder's ``runs/`` always match its
    ``records.csv``; a failure (or Ctrl-C) leaves the previous folder as it was, and
    keeps the scratch folder only if runs finished there (a note on the error names
    it). A scratch folder that a killed process left behind is named in a warning at
    the next run, not removed. ``summary.json``'s ``code_sha256`` is the code's
    digest (:func:`code_digest`) when the runs started; if the code changed before
    they ended, a warning names both and ``code_sha256_end`` holds the later one.
    """
    from arl_wrappers._validation import check_flag
    from arl_wrappers.errors import ConfigurationError, ValueRangeError

    if not isinstance(exp, Experiment):
        raise ConfigurationError(f"exp: expected an Experiment, got {type(exp).__name__}")
    seeds_ = seed_list(exp.seeds if seeds is None else seeds)
    workers = check_int(workers, "workers", error=ValueRangeError)
    overwrite = check_flag(overwrite, "overwrite")
    resume = check_flag(resume, "resume")
    chosen = _chosen_methods(exp, methods)
    for m in chosen:
        check_method(m, exp)
    root = _check_out(out)
    folder = root / exp.name
    if folder.is_symlink():  # replace the folder it points to, not the link
        folder = folder.resolve()
    if folder.exists() and not folder.is_dir():
        raise StoreError(f"out: {str(folder)!r} is a file, expected the experiment's folder")
    if not overwrite:
        _check_previous(
            exp, folder, quick, seeds_, [m.label for m in chosen], "out", "overwrite=True"
        )
    jobs = [(m, s) for m in chosen for s in seeds_]
    digest = code_digest()
    config = json.loads(json.dumps(_config_doc(exp), default=str))
    budget = exp.budget(quick)
    keys = {
        (m.label, s): _run_cache.run_key(config, m.label, budget, quick, digest) for m, s in jobs
    }
    if resume:
        complete = _complete_results(exp, folder, quick, seeds_, [m.label for m in chosen], digest)
        if complete is not None:
            return complete
    _make_folder(folder.parent)
    found: dict[tuple[str, int], _run_cache.CachedRun] = {}
    scratches: list[Path] = []
    if resume:
        found, scratches = _run_cache.find_runs(folder.parent, exp.name, keys)
    else:
        _warn_left_scratch(folder.parent, exp.name)
    try:
        scratch = Path(tempfile.mkdtemp(prefix=f".{exp.name}.tmp-", dir=folder.parent))
        lock = _run_cache.hold(scratch)  # a resume elsewhere leaves this folder alone
    except OSError as exc:
        raise StoreError(f"out: cannot create a folder in {str(folder.parent)!r}: {exc}") from exc
    try:
        work = scratch / exp.name  # run_method writes to OUT/NAME/runs: OUT is scratch here
        _make_folder(work)
        t0 = time.perf_counter()
        reused = {k: _run_cache.adopt_run(run, work) for k, run in found.items()}
        todo = [(m, s) for m, s in jobs if (m.label, s) not in reused]
        bar = None
        if progress_bar:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(jobs), initial=len(reused), unit="run", desc=exp.name)
        try:
            new = iter(
                _run_jobs(
                    exp,
                    todo,
                    quick,
                    str(scratch),
                    workers,
                    bar,
                    on_done=lambda r: _run_cache.save_run(work, keys[(r.method, r.seed)], r),
                )
            )
        finally:
            if bar is not None:
                bar.close()
        results = [reused[(m.label, s)] if (m.label, s) in reused else next(new) for m, s in jobs]
        wall = time.perf_counter() - t0
        for r in results:  # a transfer run's store: its path once the folder is in place
            store = r.extra.get("store")
            if isinstance(store, str) and Path(store).is_relative_to(work):
                r.extra["store"] = str(root / exp.name / Path(store).relative_to(work))
        all_records = [rec for r in results for rec in r.records]
        summary = summarize(exp, results)
        figure = Path(plot_experiment(exp, results, work / f"{exp.name}.png"))
        _write_csv(work / "records.csv", all_records)
        doc = {
            "experiment": exp.name,
            "title": exp.title,
            "quick": quick,
            "seeds": seeds_,
            "budget": dict(zip(("iterations", "samples"), exp.budget(quick), strict=True)),
            "wall_s": wall,
            "methods": summary,
            "extra": {f"{r.method}/seed{r.seed}": r.extra for r in results if r.extra},
            "config": _config_doc(exp),
            "code_sha256": digest,
        }
        if reused:
            doc["resumed"] = {
                "runs": [f"{label}/seed{s}" for label, s in keys if (label, s) in reused],
                "from": sorted({found[k].work.parent.name for k in reused}),
            }
        digest_end = code_digest()
        if digest_end != digest:
            warnings.warn(
                f"code_sha256: the code changed while {exp.name!r} ran (digest {digest} at "
                f"the start, {digest_end} at the end); summary.json keeps the start's as "
                "code_sha256 and the end's as code_sha256_end",
                RuntimeWarning,
                stacklevel=2,
            )
            doc["code_sha256_end"] = digest_end
        with atomic_open(work / "summary.json", "w", name="out", encoding="utf-8") as fh:
            json.dump(_strict_json(doc), fh, indent=2, default=str, allow_nan=False)
        _replace_folder(work, folder, scratch)
        _run_cache.drop_cache(folder)  # after the move: until then a resume can reuse it
    except BaseException as exc:
        _keep_finished_runs(exc, scratch, work / "runs")
        raise
    finally:
        if lock is not None:
            lock.close()
    shutil.rmtree(scratch, ignore_errors=True)
    if reused:
        for spent in _run_cache.spent_scratches(scratches, exp.name, set(reused), keys):
            shutil.rmtree(spent, ignore_errors=True)
    if resume:  # what it could not use stays, named as a plain run names it
        _warn_left_scratch(folder.parent, exp.name)
    final = root / exp.name
    return {
        "summary": summary,
        "figure": final / figure.relative_to(work) if figure.is_relative_to(work) else figure,
        "records": final / "records.csv",
        "wall_s": wall,
    }


def code_digest(root: str | Path | None = None) -> str:
    """SHA-256 over the source files that determine an experiment's numbers.

    Covers every ``*.py`` of ``arl_wrappers`` (except ``cli.py``, ``demo.py`` and the
    ``ui`` rating page: no experiment imports them) and every ``*.py`` / ``*.json``
    of ``arl_envs``, in path order.
    ``summary.json`` stores it as ``code_sha256``: a result was produced by the code
    of a checkout exactly when its digest equals ``code_digest()`` there.

    Args:
        root: a checkout (the folder holding ``arl_wrappers`` and ``envs/arl_envs``);
            default: the packages as imported.
    """
    import hashlib

    if root is None:
        import arl_envs
        import arl_wrappers

        pkg = Path(arl_wrappers.__file__).resolve().parent
        envs = Path(arl_envs.__file__).resolve().parent
    else:
        pkg, envs = Path(root) / "arl_wrappers", Path(root) / "envs" / "arl_envs"
    files = [
        (f.relative_to(pkg.parent), f)
        for f in sorted(pkg.rglob("*.py"))
        if f.name not in ("cli.py", "demo.py") and f.relative_to(pkg).parts[0] != "ui"
    ]
    files += [
        (f.relative_to(envs.parent), f)
        for f in sorted(envs.rglob("*"))
        if f.suffix in (".py", ".json") and "__pycache__" not in f.parts
    ]
    h = hashlib.sha256()
    for rel, f in files:
        h.update(rel.as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _config_doc(exp: Experiment) -> dict[str, Any]:
    d = asdict(exp)
    d["methods"] = [
        {**asdict(m), "params": dict(m.params), "options": dict(m.options)} for m in exp.methods
    ]
    return d
