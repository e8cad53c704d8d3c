"""Paper-style figures: mean ± std over seeds of true reward and cumulative queries.

Layer 1 (matplotlib only, Agg backend). Records are the per-iteration dicts the
bundled agents keep in ``agent.history`` (or rows of the experiment CSVs): each has
an ``episodes`` count and the plotted keys. Figures are written atomically.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers._atomic import atomic_write
from arl_wrappers.errors import StoreError, ValueRangeError

__all__ = [
    "mean_std_curve",
    "plot_learning_curves",
    "plot_reward_vs_queries",
    "plot_table_bars",
    "resample_by_queries",
]


def _figure_path(path: str | Path) -> tuple[Path, str]:
    """``(path, format)``: the format is the file suffix (``.png`` if none)."""
    import matplotlib.figure

    out = Path(path)
    fmt = out.suffix[1:].lower() or "png"
    supported = matplotlib.figure.Figure().canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ValueRangeError(
            f"path: unsupported figure format {fmt!r} ({str(out)!r}); expected one of "
            f"{sorted(supported)}"
        )
    return out, fmt


def _check_groups(groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]]) -> None:
    if not isinstance(groups, Mapping) or not groups:
        raise ValueRangeError(
            f"groups: expected a non-empty mapping of label to runs, got {groups!r}"
        )
    for label, runs in groups.items():
        if not runs:
            raise ValueRangeError(f"groups: {label!r} has no runs")


def _save(fig: Any, out: Path, fmt: str) -> Path:
    """Write ``fig`` to ``out`` atomically (creating its folder) and close it."""
    import matplotlib.pyplot as plt

    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"path: cannot create folder {str(out.parent)!r}: {exc}") from exc
        atomic_write(out, lambda fh: fig.savefig(fh, format=fmt, dpi=120), binary=True)
    finally:
        plt.close(fig)
    return out


def sample_std(values: Any, axis: int | None = None) -> Any:
    """The sample standard deviation (ddof = 1) of ``values`` along ``axis``; 0 where
    there is a single value (one seed: no spread to estimate)."""
    v = np.asarray(values, dtype=float)
    n = v.size if axis is None else v.shape[axis]
    return v.std(axis=axis, ddof=1) if n > 1 else np.zeros_like(v.mean(axis=axis))


def mean_std_curve(
    runs: Sequence[Sequence[Mapping[str, Any]]], key: str, x: str = "episodes"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and sample std over runs of ``key`` against ``x``, truncated to the shortest
    run.

    Args:
        runs: one list of per-iteration records per seed.

    Returns:
        ``(x (T,), mean (T,), std (T,))``.
    """
    if not runs:
        raise ValueRangeError("runs: expected at least one run")
    length = min(len(r) for r in runs)
    xs = np.array([float(rec[x]) for rec in runs[0][:length]])
    ys = np.array([[float(rec[key]) for rec in r[:length]] for r in runs])
    return xs, ys.mean(axis=0), sample_std(ys, axis=0)


def plot_learning_curves(
    groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    path: str | Path,
    *,
    reward_key: str = "true_reward",
    queries_key: str = "total_queries",
    title: str | None = None,
    reward_label: str = "true reward",
) -> Path:
    """Two panels — reward and cumulative queries vs episodes — mean ± std per group.

    Args:
        groups: ``{label: [run records, ...]}``, one entry per method.
        path: PNG path to write.

    Returns:
        The written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, fmt = _figure_path(path)
    _check_groups(groups)
    fig, (ax_r, ax_q) = plt.subplots(1, 2, figsize=(10, 3.8))
    for label, runs in groups.items():
        xs, m, s = mean_std_curve(runs, reward_key)
        (line,) = ax_r.plot(xs, m, label=f"{label} (n={len(runs)})")
        ax_r.fill_between(xs, m - s, m + s, color=line.get_color(), alpha=0.2)
        xs, m, s = mean_std_curve(runs, queries_key)
        ax_q.plot(xs, m, color=line.get_color(), label=label)
        ax_q.fill_between(xs, m - s, m + s, color=line.get_color(), alpha=0.2)
    ax_r.set_xlabel("episodes")
    ax_r.set_ylabel(reward_label)
    ax_q.set_xlabel("episodes")
    ax_q.set_ylabel("cumulative queries")
    ax_r.grid(alpha=0.3)
    ax_q.grid(alpha=0.3)
    ax_r.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out, fmt)


def resample_by_queries(
    run: Sequence[Mapping[str, Any]],
    grid: Sequence[float],
    *,
    reward_key: str = "true_reward",
    queries_key: str = "total_queries",
) -> np.ndarray:
    """A run's reward as a step function of its cumulative queries, on ``grid``.

    For each ``q`` of the grid, the reward of the last record with at most ``q``
    queries (before the first record: the first record's reward); past the run's last
    query count, the final reward (the run did not need more queries).

    Returns:
        ``(len(grid),)`` rewards.
    """
    if not run:
        raise ValueRangeError("run: expected at least one record")
    qs = np.array([float(r.get(queries_key) or 0.0) for r in run])
    ys = np.array([float(r[reward_key]) for r in run])
    out = np.empty(len(grid))
    for i, q in enumerate(grid):
        idx = np.nonzero(qs <= q)[0]
        out[i] = ys[idx[-1]] if idx.size else ys[0]
    return out


def plot_reward_vs_queries(
    groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    path: str | Path,
    *,
    reward_key: str = "true_reward",
    queries_key: str = "total_queries",
    max_queries: float | None = None,
    title: str | None = None,
    standard_error: bool = True,
) -> Path:
    """Reward vs cumulative queries, mean ± standard error (or std) per group (Fig. 8).

    Args:
        groups: ``{label: [run records, ...]}``.
        path: PNG path to write.
        max_queries: right end of the query axis (default: the largest count seen).
        standard_error: shade ± std/√n (the paper's Fig. 8) instead of ± std.

    Returns:
        The written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, fmt = _figure_path(path)
    _check_groups(groups)
    if max_queries is None:
        max_queries = max(
            float(r.get(queries_key) or 0.0)
            for runs in groups.values()
            for run in runs
            for r in run
        )
    grid = np.arange(0.0, float(max_queries) + 1.0)
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for label, runs in groups.items():
        ys = np.stack(
            [
                resample_by_queries(r, grid, reward_key=reward_key, queries_key=queries_key)
                for r in runs
            ]
        )
        m, s = ys.mean(axis=0), sample_std(ys, axis=0)
        if standard_error:
            s = s / np.sqrt(len(runs))
        (line,) = ax.plot(grid, m, label=f"{label} (n={len(runs)})")
        ax.fill_between(grid, m - s, m + s, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("expert queries")
    ax.set_ylabel("true reward" + (" (mean ± s.e.)" if standard_error else " (mean ± std)"))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, out, fmt)


def plot_table_bars(
    groups: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    path: str | Path,
    *,
    reward_key: str = "true_reward",
    title: str | None = None,
) -> Path:
    """Final reward per group as bars with ± std error bars (a table as a figure).

    Args:
        groups: ``{label: [run records, ...]}``; the last record of each run counts.
        path: PNG path to write.

    Returns:
        The written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, fmt = _figure_path(path)
    _check_groups(groups)
    labels = list(groups)
    finals = [np.array([float(run[-1][reward_key]) for run in groups[k]]) for k in labels]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(labels)), 4.0))
    x = np.arange(len(labels))
    spread = [float(sample_std(f)) for f in finals]
    ax.bar(x, [f.mean() for f in finals], yerr=spread, capsize=3)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=8)
    lo = min(float(f.mean()) - s for f, s in zip(finals, spread, strict=True))
    hi = max(float(f.mean()) + s for f, s in zip(finals, spread, strict=True))
    ax.set_ylim(lo - 0.1 * (hi - lo + 1.0), hi + 0.1 * (hi - lo + 1.0))
    ax.set_ylabel("final true reward (mean ± std)")
    ax.grid(alpha=0.3, axis="y")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, out, fmt)
