"""Comparisons in the rating store: which of two episodes a rater preferred.

:class:`~arl_wrappers.store.RatingStore` inherits these methods from
:class:`ComparisonsMixin`; use them through a store. A comparison is written like a
rating (validated first, then INSERTed and COMMITted in one ``BEGIN IMMEDIATE``
transaction, together with the per-step features of both episodes, before
:meth:`~ComparisonsMixin.add_comparison` returns) and shares the run's outcome
dimension d and step-feature dimension p with its ratings. A skipped comparison is
not an answer and is not stored.
"""

from __future__ import annotations

import csv
import json
import os
import sqlite3
import threading
import time as _time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arl_wrappers._atomic import atomic_open
from arl_wrappers._validation import (
    MAX_ABS,
    as_vector,
    check_finite_scalar,
    check_flag,
    check_labels,
    check_max_abs,
)
from arl_wrappers.episode import Episode, as_steps
from arl_wrappers.errors import ConfigurationError, ShapeError, StoreError, ValueRangeError
from arl_wrappers.store_records import (
    _STEPS_DTYPE,
    ComparisonRecord,
    _check_str,
    _CorruptRow,
    _immediate,
    _metadata_json,
    _parse_label,
    _parse_metadata,
    _parse_number,
    _parse_outcome,
    _parse_steps,
    _parse_text,
)

__all__ = ["ComparisonsMixin"]


class ComparisonsMixin:
    """The comparison methods of :class:`~arl_wrappers.store.RatingStore`."""

    if TYPE_CHECKING:  # provided by RatingStore
        run_id: str
        path: Path | str
        _lock: threading.RLock
        _declared_dim: int | None
        _tables: frozenset[str]

        @property
        def outcome_dim(self) -> int | None: ...

        def _connection(self) -> sqlite3.Connection: ...

        def _query(self, sql: str, params: Any = ()) -> list[tuple[Any, ...]]: ...

        def _run_filter(self, run_id: str | None, column: str = ...) -> tuple[str, Any]: ...

        def _stored_dim(self, conn: sqlite3.Connection | None = ...) -> int | None: ...

        def _stored_step_dim(self, conn: sqlite3.Connection) -> int | None: ...

        def _check_export(self, path: Any, run_id: str | None) -> None: ...

    # ------------------------------------------------------------------ writing

    def add_comparison(
        self,
        outcome_a: Any,
        outcome_b: Any,
        label: Any,
        episode_a: str = "",
        episode_b: str = "",
        rater: str = "",
        metadata: Mapping[str, Any] | None = None,
        steps_a: Any = None,
        steps_b: Any = None,
        *,
        time: float | None = None,
    ) -> ComparisonRecord:
        """Validate one comparison, store it durably, and return the stored record.

        The row and the step features of both episodes are INSERTed and COMMITted
        (fsync'ed) in one transaction before this returns, as in
        :meth:`~arl_wrappers.store.RatingStore.add`.

        Args:
            outcome_a: ``(d,)`` finite outcome vector of episode a, entries ``|value|
                <= MAX_ABS`` (1e100, what the reward model takes); d must match the
                run's earlier ratings and comparisons (and a declared ``outcome_dim``).
            outcome_b: ``(d,)`` finite outcome vector of episode b (as outcome_a).
            label: 1.0 (a preferred), 0.0 (b preferred) or 0.5 (equal); a number.
            episode_a: id of episode a (may be empty).
            episode_b: id of episode b (may be empty).
            rater: who answered (may be empty).
            metadata: optional JSON-serialisable mapping.
            steps_a: optional ``(T_a, p)`` finite per-step features of episode a
                (``|value| <= MAX_ABS``), stored bit-exact as float64; p must match
                ``steps_b`` and the run's earlier step features (of ratings and
                comparisons).
            steps_b: ``(T_b, p)`` per-step features of episode b; give both or neither.
            time: unix seconds; defaults to now.

        Returns:
            The :class:`~arl_wrappers.store.ComparisonRecord` as stored, with its ``id``.

        Raises:
            ValueRangeError: a label other than 0.0/0.5/1.0 (or not a number),
                non-finite outcomes, steps or ``time``, outcomes or steps beyond
                ``MAX_ABS`` (a row the model would refuse on resume), non-string ids/rater, bad
                ``metadata``, only one of ``steps_a``/``steps_b``.
            ShapeError: outcomes not 1-D, of different lengths or of another d than the
                run's; steps not ``(T >= 1, p >= 1)`` or of another p.
            StoreError: the database cannot be written, or is a read-only file that
                predates the ``comparisons`` table.
        """
        vec_a = as_vector(outcome_a, "outcome_a", max_abs=MAX_ABS)
        vec_b = as_vector(outcome_b, "outcome_b", max_abs=MAX_ABS)
        dim = int(vec_a.shape[0])
        if vec_b.shape[0] != dim:
            raise ShapeError(
                f"outcome_b: expected {dim} entries (as outcome_a), got {vec_b.shape[0]}"
            )
        if self._declared_dim is not None and dim != self._declared_dim:
            raise ShapeError(
                f"outcome_a: expected {self._declared_dim} entries (the store's outcome_dim), "
                f"got {dim}"
            )
        # arrays/tensors as given (a 0-d or 1-element one); anything else as one entry
        value = float(check_labels(label if hasattr(label, "shape") else [label], "label", 1)[0])
        episode_a = _check_str(episode_a, "episode_a")
        episode_b = _check_str(episode_b, "episode_b")
        rater = _check_str(rater, "rater")
        meta_json = _metadata_json(metadata)
        stamp = _time.time() if time is None else check_finite_scalar(time, "time")
        if (steps_a is None) != (steps_b is None):
            missing, given = ("steps_b", "steps_a") if steps_b is None else ("steps_a", "steps_b")
            raise ValueRangeError(
                f"{missing}: expected step features of both episodes or of neither; only "
                f"{given} was given"
            )
        arr_a = None if steps_a is None else as_steps(steps_a, "steps_a")
        arr_b = None if steps_b is None else as_steps(steps_b, "steps_b")
        for side, arr in (("steps_a", arr_a), ("steps_b", arr_b)):
            if arr is not None:
                check_max_abs(arr, side, MAX_ABS)
        if arr_a is not None and arr_b is not None and arr_a.shape[1] != arr_b.shape[1]:
            raise ShapeError(
                f"steps_b: expected step features of {arr_a.shape[1]} entries (as steps_a), "
                f"got {arr_b.shape[1]}"
            )
        where = f"{str(self.path)!r}"
        with self._lock:
            conn = self._connection()
            needed = {"comparisons"} | ({"comparison_steps"} if arr_a is not None else set())
            if not needed <= self._tables:
                raise StoreError(
                    f"path: cannot write comparisons to {where}: the file predates the "
                    f"{sorted(needed - self._tables)} table(s) and could not be upgraded "
                    "(read-only)"
                )
            try:
                with _immediate(conn):
                    stored = self._stored_dim(conn)
                    if stored is not None and stored != dim:
                        raise ShapeError(
                            f"outcome_a: expected {stored} entries (the outcome_dim of run "
                            f"{self.run_id!r}), got {dim}"
                        )
                    if arr_a is not None:
                        step_dim = self._stored_step_dim(conn)
                        if step_dim is not None and step_dim != arr_a.shape[1]:
                            raise ShapeError(
                                f"steps_a: expected step features of {step_dim} entries "
                                f"(those of run {self.run_id!r}), got {arr_a.shape[1]}"
                            )
                    cur = conn.execute(
                        "INSERT INTO comparisons (run_id, episode_a, episode_b, outcome_a, "
                        "outcome_b, outcome_dim, label, rater, time, metadata) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            self.run_id,
                            episode_a,
                            episode_b,
                            json.dumps(vec_a.tolist()),
                            json.dumps(vec_b.tolist()),
                            dim,
                            value,
                            rater,
                            stamp,
                            meta_json,
                        ),
                    )
                    row_id = int(cur.lastrowid)  # type: ignore[arg-type]
                    for side, arr in (("a", arr_a), ("b", arr_b)):
                        if arr is not None:
                            conn.execute(
                                "INSERT INTO comparison_steps (comparison_id, side, n_steps, "
                                "dim, data) VALUES (?, ?, ?, ?, ?)",
                                (row_id, side, *arr.shape, arr.astype(_STEPS_DTYPE).tobytes()),
                            )
            except sqlite3.Error as exc:
                raise StoreError(f"path: cannot write to {where}: {exc}") from exc
        out_a, out_b = vec_a.copy(), vec_b.copy()  # as_vector may return the caller's
        for arr in (out_a, out_b, arr_a, arr_b):
            if arr is not None:
                arr.setflags(write=False)  # steps: copies made by as_steps
        return ComparisonRecord(
            id=row_id,
            run_id=self.run_id,
            episode_a=episode_a,
            episode_b=episode_b,
            outcome_a=out_a,
            outcome_b=out_b,
            label=value,
            rater=rater,
            time=stamp,
            metadata=json.loads(meta_json),
            steps_a=arr_a,
            steps_b=arr_b,
        )

    def add_comparison_episodes(
        self,
        episode_a: Episode,
        episode_b: Episode,
        label: Any,
        rater: str = "",
        metadata: Mapping[str, Any] | None = None,
        *,
        time: float | None = None,
    ) -> ComparisonRecord:
        """Store a comparison of two :class:`~arl_wrappers.Episode` (see
        :meth:`add_comparison`).

        Their ``outcome``, ``episode_id`` and ``steps`` (stored when both have them;
        only one of them having steps is refused) are used; a known ``true_return``
        is added to the metadata as ``"true_return_a"`` / ``"true_return_b"`` (unless
        ``metadata`` already has that key).
        """
        for name, ep in (("episode_a", episode_a), ("episode_b", episode_b)):
            if not isinstance(ep, Episode):
                raise ConfigurationError(
                    f"{name}: expected an arl_wrappers.Episode, got {type(ep).__name__}"
                )
        if metadata is not None and not isinstance(metadata, Mapping):
            raise ValueRangeError(
                f"metadata: expected a dict or None, got {type(metadata).__name__}"
            )
        if (episode_a.steps is None) != (episode_b.steps is None):
            has, lacks = ("a", "b") if episode_b.steps is None else ("b", "a")
            raise ValueRangeError(
                f"episode_{lacks}: steps: expected step features, as episode_{has} has them "
                "(give both episodes step features or neither)"
            )
        meta = dict(metadata) if metadata is not None else {}
        for side, ep in (("a", episode_a), ("b", episode_b)):
            if ep.true_return is not None:
                meta.setdefault(
                    f"true_return_{side}",
                    check_finite_scalar(ep.true_return, f"episode_{side}: true_return"),
                )
        return self.add_comparison(
            episode_a.outcome,
            episode_b.outcome,
            label,
            episode_a=_check_str(episode_a.episode_id, "episode_a: episode_id"),
            episode_b=_check_str(episode_b.episode_id, "episode_b: episode_id"),
            rater=rater,
            metadata=meta,
            steps_a=episode_a.steps,
            steps_b=episode_b.steps,
            time=time,
        )

    # ------------------------------------------------------------------ reading

    def _corrupt_comparison(
        self, row_id: Any, run_id: Any, episode_a: Any, episode_b: Any, why: str
    ) -> StoreError:
        return StoreError(
            f"path: {str(self.path)!r} holds a corrupt comparison: row id {row_id!r} "
            f"(episodes {episode_a!r} vs {episode_b!r}, run_id {run_id!r}): {why}"
        )

    def _comparison_rows(
        self, run_id: str | None, with_steps: bool = True
    ) -> list[tuple[Any, ...]]:
        """Rows of ``comparisons`` with their two ``comparison_steps`` rows (NULLs: none
        or not asked for)."""
        if "comparisons" not in self._tables:  # a read-only file from before the table
            self._run_filter(run_id)  # still validates run_id
            return []
        where, params = self._run_filter(run_id, "c.run_id")
        cols = "c.id, c.run_id, c.episode_a, c.episode_b, c.outcome_a, c.outcome_b, "
        cols += "c.outcome_dim, c.label, c.rater, c.time, c.metadata"
        join = ""
        if with_steps and "comparison_steps" in self._tables:
            for s in "ab":
                cols += f", s{s}.comparison_id, s{s}.n_steps, s{s}.dim, s{s}.data"
                join += (
                    f" LEFT JOIN comparison_steps s{s} ON s{s}.comparison_id = c.id "
                    f"AND s{s}.side = '{s}'"
                )
        else:
            cols += ", NULL" * 8
        return self._query(f"SELECT {cols} FROM comparisons c{join} {where} ORDER BY c.id", params)

    def _comparison_record(self, row: tuple[Any, ...]) -> ComparisonRecord:
        """Parse one stored row; a tampered value raises :class:`StoreError`."""
        row_id, run, ep_a, ep_b, text_a, text_b, dim, label, rater, stamp, meta = row[:11]
        try:
            steps_a = _parse_steps(*row[11:15], what="steps_a")
            steps_b = _parse_steps(*row[15:19], what="steps_b")
            if (steps_a is None) != (steps_b is None):
                side = "a" if steps_b is None else "b"
                raise _CorruptRow(f"step features are stored for side {side!r} only")
            if steps_a is not None and steps_b is not None and steps_a.shape[1] != steps_b.shape[1]:
                raise _CorruptRow(
                    f"steps_a dim {steps_a.shape[1]} differs from steps_b dim {steps_b.shape[1]}"
                )
            record = ComparisonRecord(
                id=int(row_id),
                run_id=_parse_text(run, "run_id"),
                episode_a=_parse_text(ep_a, "episode_a", allow_empty=True),
                episode_b=_parse_text(ep_b, "episode_b", allow_empty=True),
                outcome_a=_parse_outcome(text_a, dim, "outcome_a"),
                outcome_b=_parse_outcome(text_b, dim, "outcome_b"),
                label=_parse_label(label),
                rater=_parse_text(rater, "rater", allow_empty=True),
                time=_parse_number(stamp, "time"),
                metadata=_parse_metadata(meta),
                steps_a=steps_a,
                steps_b=steps_b,
            )
        except _CorruptRow as exc:
            raise self._corrupt_comparison(row_id, run, ep_a, ep_b, str(exc)) from None
        for arr in (record.outcome_a, record.outcome_b, steps_a, steps_b):
            if arr is not None:
                arr.setflags(write=False)
        return record

    def comparisons(
        self, run_id: str | None = None, *, with_steps: bool = True
    ) -> list[ComparisonRecord]:
        """All stored comparisons of a run, in insertion order.

        Args:
            run_id: None for this store's run, a run id, or ``"all"`` for every run.
            with_steps: also read both sides' step features; False leaves them None
                without reading them (as :meth:`~arl_wrappers.store.RatingStore.records`).

        Raises:
            StoreError: (naming ``path`` and the row's id, episodes and run_id) a
                stored row does not parse: broken JSON, outcomes whose length is not
                ``outcome_dim``, NaN/inf values, a label other than 0.0/0.5/1.0, step
                features of one side only or of a bad byte length.
        """
        with_steps = check_flag(with_steps, "with_steps")
        rows = self._comparison_rows(run_id, with_steps)
        return [self._comparison_record(row) for row in rows]

    def load_comparisons(
        self, run_id: str | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Outcomes and labels of a run's comparisons.

        Args:
            run_id: None for this store's run, a run id, or ``"all"`` (every run; all
                must share one d).

        Returns:
            ``(outcomes_a, outcomes_b, labels)``: float64 arrays of shape ``(m, d)``,
            ``(m, d)`` and ``(m,)`` in insertion order. An empty selection gives
            ``(0, d)``, ``(0, d)``, ``(0,)`` when d of this run is known, else
            ``(0, 0)``, ``(0, 0)``, ``(0,)``.

        Raises:
            ShapeError: ``run_id="all"`` over runs of different d.
            StoreError: a stored row does not parse (see :meth:`comparisons`).
        """
        rows = []
        if "comparisons" in self._tables:
            where, params = self._run_filter(run_id)
            rows = self._query(
                "SELECT id, run_id, episode_a, episode_b, outcome_a, outcome_b, outcome_dim, "
                f"label FROM comparisons {where} ORDER BY id",
                params,
            )
        else:
            self._run_filter(run_id)
        if not rows:
            dim = (self.outcome_dim if run_id in (None, self.run_id) else None) or 0
            return np.zeros((0, dim)), np.zeros((0, dim)), np.zeros(0)
        a_rows, b_rows, labels = [], [], []
        for row_id, run, ep_a, ep_b, text_a, text_b, dim, label in rows:
            try:
                a_rows.append(_parse_outcome(text_a, dim, "outcome_a"))
                b_rows.append(_parse_outcome(text_b, dim, "outcome_b"))
                labels.append(_parse_label(label))
            except _CorruptRow as exc:
                raise self._corrupt_comparison(row_id, run, ep_a, ep_b, str(exc)) from None
        dims = {v.shape[0] for v in a_rows}
        if len(dims) > 1:
            raise ShapeError(
                f"run_id: the selected runs have different outcome dims {sorted(dims)}; "
                "load one run at a time"
            )
        return np.array(a_rows), np.array(b_rows), np.array(labels, dtype=np.float64)

    def n_comparisons(self, run_id: str | None = None) -> int:
        """Number of stored comparisons of a run (None: this run; ``"all"``: every run)."""
        where, params = self._run_filter(run_id)
        if "comparisons" not in self._tables:
            return 0
        return int(self._query(f"SELECT count(*) FROM comparisons {where}", params)[0][0])

    def _comparison_runs(self) -> list[str]:
        """Run ids that have comparisons, ordered by their first comparison."""
        if "comparisons" not in self._tables:
            return []
        rows = self._query("SELECT run_id FROM comparisons GROUP BY run_id ORDER BY MIN(id)")
        return [r[0] for r in rows]

    def export_comparisons_csv(
        self, path: str | os.PathLike[str], run_id: str | None = None
    ) -> int:
        """Write a run's comparisons to a CSV file (overwritten), one row per comparison.

        Columns: ``id, run_id, episode_a, episode_b, label, rater, time, a_0 ..
        a_{d-1}, b_0 .. b_{d-1}, metadata``; floats with ``repr`` (exact), ``metadata``
        as a JSON object. With ``run_id="all"`` over runs of different d there are
        ``max d`` columns per side and shorter outcomes leave the extra cells empty.
        Step features are not exported. Written atomically, like
        :meth:`~arl_wrappers.store.RatingStore.export_csv`, with its checks of
        ``path`` and ``run_id``.

        Returns:
            The number of comparisons written.

        Raises:
            StoreError: as :meth:`~arl_wrappers.store.RatingStore.export_csv`; a stored
                row does not parse.
        """
        self._check_export(path, run_id)
        records = self.comparisons(run_id, with_steps=False)
        empty = self._export_dim(run_id)  # type: ignore[attr-defined]
        dim = max((r.outcome_dim for r in records), default=empty)
        header = ["id", "run_id", "episode_a", "episode_b", "label", "rater", "time"]
        header += [f"a_{i}" for i in range(dim)] + [f"b_{i}" for i in range(dim)]
        with atomic_open(path, "w", name="path", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow([*header, "metadata"])
            for r in records:
                cells: list[Any] = [r.id, r.run_id, r.episode_a, r.episode_b, repr(r.label)]
                cells += [r.rater, repr(r.time)]
                for vec in (r.outcome_a, r.outcome_b):
                    cells += [repr(float(x)) for x in vec] + [""] * (dim - r.outcome_dim)
                cells.append(json.dumps(r.metadata))
                writer.writerow(cells)
        return len(records)
