"""The generic experiment runner behind ``arl reproduce``.

:func:`run_experiment` runs every (method, seed) pair of an :class:`Experiment` in its
own process and writes per-run CSVs, ``records.csv``, ``summary.json`` and a figure
under ``OUT/NAME/``.

Rationale and details: docs/experiments.md §1.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers._atomic import atomic_open
from arl_wrappers._validation import check_int, is_int
from arl_wrappers.errors import StoreError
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
    """Run one (method, seed) of ``exp`` (in a worker process); writes its CSV."""
    import torch

    import arl_envs  # noqa: F401  (registers the ids)

    torch.set_num_threads(1)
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
    with atomic_open(path, "w", name="out", newline="") as fh:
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
    with Path(path).open(newline="") as fh:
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
    walls: dict[str, list[float]] = {}
    for r in results:
        walls.setdefault(r.method, []).append(r.wall_s)
    out: dict[str, Any] = {}
    for label, runs in _groups(results).items():
        last = [run[-1] for run in runs if run]
        parent = label if label in walls else next((m for m in walls if label.startswith(m)), label)
        out[label] = {
            "final_true_reward": _mean_std(rec["true_reward"] for rec in last),
            "best_true_reward": _mean_std(
                max(float(rec["true_reward"]) for rec in run) for run in runs if run
            ),
            "total_queries": _mean_std(float(rec.get("total_queries") or 0.0) for rec in last),
            "seeds": sorted(int(rec["seed"]) for rec in last),
            "wall_s": _mean_std(walls.get(parent, [])),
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


def run_experiment(
    exp: Experiment,
    seeds: int | Sequence[int] | None = None,
    *,
    quick: bool = False,
    out: str | Path = "results",
    workers: int = 2,
    progress_bar: bool = True,
    methods: Sequence[str] | None = None,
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

    Returns:
        ``{"summary": ..., "figure": path, "records": path, "wall_s": ...}``.

    Raises:
        ValueRangeError: ``seeds`` (see :func:`seed_list`) or ``workers`` (an int
            >= 1) is out of range.
        ConfigurationError: ``exp`` is not an :class:`Experiment`, ``methods``
            names no method of it, or what a chosen method's runs would build (its
            acquisitions, oracle, GP and learner) refuses its configuration
            (:func:`check_method`).
        StoreError: ``out`` is a file or cannot be created or written.

    Every argument is checked before anything runs or is written. The per-run CSVs
    are written as their runs finish; ``records.csv``, the figure and
    ``summary.json`` only once every run has finished, each atomically (a failure
    leaves the previous file as it was).
    """
    from arl_wrappers.errors import ConfigurationError, ValueRangeError

    if not isinstance(exp, Experiment):
        raise ConfigurationError(f"exp: expected an Experiment, got {type(exp).__name__}")
    seeds_ = seed_list(exp.seeds if seeds is None else seeds)
    workers = check_int(workers, "workers", error=ValueRangeError)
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
    chosen = [m for m in exp.methods if methods is None or m.label in methods]
    for m in chosen:
        check_method(m, exp)
    folder = _check_out(out) / exp.name
    jobs = [(m, s) for m in chosen for s in seeds_]
    _make_folder(folder)
    t0 = time.perf_counter()
    results: list[RunResult] = []
    bar = None
    if progress_bar:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), unit="run", desc=exp.name)
    try:
        if workers <= 1:
            for m, s in jobs:
                results.append(run_method(exp, m, s, quick, str(out)))
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing as mp

            os.environ.setdefault("OMP_NUM_THREADS", "1")
            with ProcessPoolExecutor(
                max_workers=workers, mp_context=mp.get_context("spawn")
            ) as pool:
                futures: list[Future[RunResult]] = [
                    pool.submit(run_method, exp, m, s, quick, str(out)) for m, s in jobs
                ]
                for f in futures:
                    results.append(f.result())
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    all_records = [rec for r in results for rec in r.records]
    # summary and figure first: a failure there leaves records.csv as it was
    summary = summarize(exp, results)
    figure = plot_experiment(exp, results, folder / f"{exp.name}.png")
    records_path = _write_csv(folder / "records.csv", all_records)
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
        "code_sha256": code_digest(),
    }
    with atomic_open(folder / "summary.json", "w", name="out") as fh:
        json.dump(doc, fh, indent=2, default=str)
    return {"summary": summary, "figure": figure, "records": records_path, "wall_s": wall}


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
