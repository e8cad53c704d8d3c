"""Listings and exports do not read step features they do not show (a store of long
episodes is mostly step features): ``records(with_steps=False)``, ``n_ratings``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

import arl_wrappers.store as store_module
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.store import RatingStore


def _filled(path: Path) -> None:
    rng = np.random.default_rng(0)
    with RatingStore(path, run_id="r") as store:
        for i in range(6):
            store.add([float(i), 1.0], float(i), episode_id=f"e{i}", steps=rng.normal(size=(50, 3)))
        store.add_comparison(
            [0.0, 1.0], [1.0, 1.0], 1.0, "e0", "e1",
            steps_a=rng.normal(size=(4, 3)), steps_b=rng.normal(size=(5, 3)),
        )  # fmt: skip
    with RatingStore(path, run_id="s") as store:
        store.add([9.0, 9.0], 9.0, episode_id="x", steps=np.ones((2, 3)))


def test_records_without_steps_are_the_records_less_their_steps(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _filled(path)
    with RatingStore(path, run_id="r") as store:
        full, bare = store.records("all"), store.records("all", with_steps=False)
        assert [r.steps is not None for r in full] == [True] * 7
        assert [r.steps for r in bare] == [None] * 7
        for a, b in zip(full, bare, strict=True):
            assert (a.id, a.episode_id, a.rating, a.rater, a.metadata) == (
                b.id,
                b.episode_id,
                b.rating,
                b.rater,
                b.metadata,
            )
            np.testing.assert_array_equal(a.outcome, b.outcome)
        (c,) = store.comparisons(with_steps=False)
        assert c.steps_a is None and c.steps_b is None and c.label == 1.0
        assert store.comparisons()[0].steps_a.shape == (4, 3)
        assert store.n_ratings() == 6 and store.n_ratings("s") == 1 and store.n_ratings("all") == 7
        with pytest.raises(ConfigurationError, match="^with_steps"):
            store.records(with_steps="no")


def test_listings_and_exports_parse_no_step_blob(tmp_path: Path, monkeypatch) -> None:
    """``arl ratings list``/``export`` and the CSV exports: the same output, and not one
    step blob parsed (they parsed every one)."""
    path = tmp_path / "s.db"
    _filled(path)
    with RatingStore(path, run_id="r") as store:
        store.export_csv(tmp_path / "before.csv", run_id="all")
        store.export_comparisons_csv(tmp_path / "cmp_before.csv", run_id="all")
    parsed: list[object] = []
    real = store_module._parse_steps

    def spy(*args, **kw):
        if args[0] is not None:
            parsed.append(args)
        return real(*args, **kw)

    monkeypatch.setattr(store_module, "_parse_steps", spy)
    import arl_wrappers.store_comparisons as comparisons_module

    monkeypatch.setattr(comparisons_module, "_parse_steps", spy)
    with RatingStore(path, run_id="r") as store:
        assert store.export_csv(tmp_path / "after.csv", run_id="all") == 7
        assert store.export_comparisons_csv(tmp_path / "cmp_after.csv", run_id="all") == 1
        assert store.n_ratings("r") == 6
    assert parsed == []
    for name in ("", "cmp_"):
        with (
            (tmp_path / f"{name}before.csv").open() as a,
            (tmp_path / f"{name}after.csv").open() as b,
        ):
            assert list(csv.reader(a)) == list(csv.reader(b))
    from arl_wrappers import cli

    assert cli.main(["ratings", "list", "--store", str(path)]) == 0
    assert parsed == []
