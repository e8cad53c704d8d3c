"""What ``run_experiment(resume=True)`` reuses: each finished run of an interrupted
experiment, kept exactly (records, wall time, extras) beside its CSV in the scratch
folder, with the code digest and settings it was made with.

Rationale: docs/experiments.md §1.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers._atomic import atomic_open
from arl_wrappers.errors import StoreError
from arl_wrappers.experiments.config import RunResult, method_slug

#: The folder (inside ``SCRATCH/NAME``) that holds one JSON file per finished run;
#: removed from ``OUT/NAME`` once the finished experiment has moved there.
CACHE_DIR = ".resume"

#: Version of the cached run's layout; another version is not reused.
_FORMAT = 1


class _NotCacheable(TypeError):
    """A value the cache cannot keep exactly (the run is then not cached)."""


def _encode(value: Any) -> Any:
    """``value`` as JSON that :func:`_decode` turns back into an equal value of the same
    type (Python scalars, None, NumPy scalars, lists, tuples, str-keyed dicts)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.generic):
        if value.dtype.kind not in "biuf":
            raise _NotCacheable(f"a NumPy {value.dtype} scalar")
        return {"__np__": value.dtype.str, "v": _encode(value.item())}
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        return {"__float__": repr(value)}
    if isinstance(value, (list, tuple)):
        items = [_encode(v) for v in value]
        return items if isinstance(value, list) else {"__tuple__": items}
    if isinstance(value, Mapping) and all(isinstance(k, str) for k in value):
        if any(k.startswith("__") for k in value):
            raise _NotCacheable("a mapping with a key starting with '__'")
        return {k: _encode(v) for k, v in value.items()}
    raise _NotCacheable(type(value).__name__)


def _decode(value: Any) -> Any:
    """The inverse of :func:`_encode`."""
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if not isinstance(value, dict):
        return value
    if "__np__" in value:
        return np.dtype(value["__np__"]).type(_decode(value["v"]))
    if "__float__" in value:
        return float(value["__float__"])
    if "__tuple__" in value:
        return tuple(_decode(v) for v in value["__tuple__"])
    return {k: _decode(v) for k, v in value.items()}


def run_key(
    config: Mapping[str, Any], label: str, budget: tuple[int, int], quick: bool, digest: str
) -> dict[str, Any]:
    """What a cached run of the method ``label`` must have been made with to be reused:
    the code ``digest``, the ``quick`` flag, the ``budget`` (iterations, samples), the
    experiment's settings and the method's (``config``: the experiment as JSON)."""
    settings = {k: v for k, v in config.items() if k not in ("methods", "name")}
    method = next(m for m in config["methods"] if m.get("label") == label)
    return {
        "format": _FORMAT,
        "digest": digest,
        "quick": bool(quick),
        "budget": {"iterations": budget[0], "samples": budget[1]},
        "experiment": settings,
        "method": method,
    }


def drop_cache(work: Path) -> None:
    """Remove the cache of ``work`` (``OUT/NAME``, once the finished folder is there)."""
    path = work / CACHE_DIR
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def cache_path(work: Path, label: str, seed: int) -> Path:
    """Where the run (``label``, ``seed``) is cached inside ``work`` (``SCRATCH/NAME``)."""
    return work / CACHE_DIR / f"{method_slug(label)}_seed{seed}.json"


def _work_files(work: Path, extra: Mapping[str, Any]) -> dict[str, str]:
    """The entries of ``extra`` that name a file inside ``work`` (a transfer run's
    ``store``), as paths relative to it: a cached run must not depend on how ``out`` was
    spelled, nor on which scratch folder holds it."""
    files = {}
    for k, v in extra.items():
        if isinstance(v, str) and v:
            try:
                rel = Path(v).resolve().relative_to(work.resolve())
            except (OSError, ValueError):
                continue
            files[k] = rel.as_posix()
    return files


def save_run(work: Path, key: Mapping[str, Any], result: RunResult) -> bool:
    """Cache ``result`` (finished, its CSV written) in ``work`` atomically; False (and
    nothing written) when a value of it cannot be kept exactly, or (with a warning) the
    file cannot be written. Files the run made in ``work`` are named relative to it."""
    files = _work_files(work, result.extra)
    try:
        doc = {
            "key": dict(key),
            "seed": int(result.seed),
            "method": result.method,
            "wall_s": float(result.wall_s),
            "records": _encode(list(result.records)),
            "extra": _encode({k: v for k, v in result.extra.items() if k not in files}),
            "work_files": files,
        }
    except _NotCacheable:
        return False
    path = cache_path(work, result.method, result.seed)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(path, "w", name="out") as fh:
            json.dump(doc, fh, allow_nan=False)
    except (OSError, StoreError) as exc:  # the run goes on; only a resume loses it
        warnings.warn(
            f"out: cannot keep run {result.method!r} seed {result.seed} for a resume: {exc}",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    return True


@dataclass
class CachedRun:
    """A finished run found in an earlier scratch folder."""

    result: RunResult  # its extra's files named in ``work``
    key: dict[str, Any]
    work: Path  # the earlier scratch folder's SCRATCH/NAME
    files: dict[str, str]  # extra entries that are files in ``work``, relative to it


def scratch_folders(parent: Path, name: str) -> list[Path]:
    """The scratch folders (``PARENT/.NAME.tmp-*``) of experiment ``name``."""
    return sorted(p for p in parent.glob(f".{name}.tmp-*") if p.is_dir())


def find_runs(
    parent: Path, name: str, keys: Mapping[tuple[str, int], Mapping[str, Any]]
) -> tuple[dict[tuple[str, int], CachedRun], list[Path]]:
    """The runs of ``keys`` (``(label, seed)`` → :func:`run_key`) that scratch folders of
    experiment ``name`` under ``parent`` cached with the same key, whole (their CSV and
    their files there; the newest where several did), and the scratch folders searched."""
    found: dict[tuple[str, int], CachedRun] = {}
    found_mtime: dict[tuple[str, int], float] = {}
    scratches = scratch_folders(parent, name)
    for scratch in scratches:
        work = scratch / name
        for path in sorted((work / CACHE_DIR).glob("*.json")):
            try:
                doc = json.loads(path.read_text(encoding="utf-8"))
                label, seed = doc["method"], int(doc["seed"])
                if (label, seed) not in keys or doc["key"] != keys[(label, seed)]:
                    continue
                csv_path = work / "runs" / f"{method_slug(label)}_seed{seed}.csv"
                files = {str(k): str(v) for k, v in doc.get("work_files", {}).items()}
                if not csv_path.is_file() or not all((work / v).is_file() for v in files.values()):
                    continue
                mtime = path.stat().st_mtime
                records = _decode(doc["records"])
                extra = _decode(doc["extra"])
                extra.update({k: str(work / v) for k, v in files.items()})
                wall = float(doc["wall_s"])
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                continue  # unreadable, or not a file this version wrote: run it again
            if (label, seed) in found and found_mtime[(label, seed)] >= mtime:
                continue
            found[(label, seed)] = CachedRun(
                RunResult(label, seed, records, wall, extra), doc["key"], work, files
            )
            found_mtime[(label, seed)] = mtime
    return found, scratches


def adopt_run(run: CachedRun, work: Path) -> RunResult:
    """Copy ``run``'s CSV and files (a transfer run's store) into ``work`` and cache it
    there anew; its result with the files' paths in ``work``."""
    res = run.result
    name = f"{method_slug(res.method)}_seed{res.seed}"
    (work / "runs").mkdir(parents=True, exist_ok=True)
    shutil.copy2(run.work / "runs" / f"{name}.csv", work / "runs" / f"{name}.csv")
    extra = dict(res.extra)
    for k, rel in run.files.items():
        (work / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(run.work / rel, work / rel)
        extra[k] = str(work / rel)
    adopted = RunResult(res.method, res.seed, res.records, res.wall_s, extra)
    save_run(work, run.key, adopted)
    return adopted


def hold(scratch: Path) -> Any:
    """Mark ``scratch`` as in use by this process (an exclusive ``flock`` on its
    ``.lock``, released when the returned file is closed or the process ends); None
    where the platform or the file system has no ``flock`` (then :func:`in_use` finds
    the folder in use, so that a resume keeps it)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return None
    fh = (scratch / ".lock").open("w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX)  # waits out a resume's probe of it, if any
    except OSError:  # a file system without locks (some NFS): run unmarked
        fh.close()
        return None
    return fh


def in_use(scratch: Path) -> bool:
    """Whether a live process holds ``scratch`` (see :func:`hold`); True where that
    cannot be told (no ``flock``), so that nothing is removed on a guess."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return True
    lock = scratch / ".lock"
    if not lock.exists():
        return False
    try:
        with lock.open("a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return True
    return False


def spent_scratches(
    scratches: Sequence[Path],
    folder_name: str,
    reused: Collection[tuple[str, int]],
    keys: Mapping[tuple[str, int], Mapping[str, Any]],
) -> list[Path]:
    """The scratch folders that no live process holds and that hold nothing but cached
    runs of ``reused`` made with their ``keys`` (safe to remove once the experiment that
    reused them is in place)."""
    spent = []
    for scratch in scratches:
        work = scratch / folder_name
        cached = sorted((work / CACHE_DIR).glob("*.json"))
        if not cached or len(list((work / "runs").glob("*.csv"))) > len(cached):
            continue
        try:
            docs = [json.loads(p.read_text(encoding="utf-8")) for p in cached]
            ok = all(
                (d["method"], int(d["seed"])) in reused
                and d["key"] == keys[(d["method"], int(d["seed"]))]
                for d in docs
            )
        except (OSError, ValueError, KeyError, TypeError):
            ok = False
        if ok and not in_use(scratch):
            spent.append(scratch)
    return spent
