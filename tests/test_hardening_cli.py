"""Hardening of the ``arl`` CLI, the experiment runner's arguments and its files.

Bad flags are refused with a one-line error naming the flag (exit status 2) before
anything is run, created or overwritten; the results files (records.csv,
summary.json, figures, the demo's history.csv) are written atomically.
"""

from __future__ import annotations

import contextlib
import csv
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pytest
from _cli import call_cli as _call
from _cli import snapshot as _snapshot
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import arl_wrappers.experiments as experiments
import arl_wrappers.experiments.runner as runner
from arl_wrappers.errors import ARLError, ConfigurationError, StoreError, ValueRangeError
from arl_wrappers.experiments import EXPERIMENTS, run_experiment
from arl_wrappers.store import RatingStore

_SETTINGS = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
_EXP = EXPERIMENTS["fig6_sparse"]  # two methods on five-link


# ------------------------------------------------------------------ helpers
def _old_results(root: Path, name: str = "fig6_sparse") -> dict[str, str]:
    """Committed-looking results under ``root/name``; returns their snapshot."""
    folder = root / name
    (folder / "runs").mkdir(parents=True)
    (folder / "records.csv").write_text("method,seed\nOLD,0\n")
    (folder / "summary.json").write_text('{"old": true}\n')
    (folder / f"{name}.png").write_bytes(b"\x89PNG old figure")
    (folder / "runs" / "pi_sparse_seed0.csv").write_text("OLD run\n")
    return _snapshot(root)


def _fake_records(label: str, seed: int, n: int = 3) -> list[dict[str, Any]]:
    return [
        {
            "method": label,
            "seed": seed,
            "iteration": i,
            "episodes": 12 * (i + 1),
            "true_reward": 100.0 * i + seed,
            "total_queries": i,
        }
        for i in range(n)
    ]


class _RunRecorder:
    """Stands in for ``runner.run_method``: records the (method, seed) pairs asked."""

    def __init__(self, n_records: int = 3) -> None:
        self.calls: list[tuple[str, int]] = []
        self.n_records = n_records

    def __call__(self, exp: Any, method: Any, seed: int, quick: bool, out: str) -> Any:
        self.calls.append((method.label, seed))
        return runner.RunResult(method.label, seed, _fake_records(method.label, seed), 0.0)


class _ExperimentRecorder:
    """Stands in for ``run_experiment`` behind ``arl reproduce``; writes nothing."""

    def __init__(self) -> None:
        self.calls: list[dict[str, Any]] = []

    def __call__(self, exp: Any, seeds: Any, **kwargs: Any) -> dict[str, Any]:
        self.calls.append({"exp": exp.name, "seeds": seeds, **kwargs})
        return {"summary": {}, "records": "records.csv", "figure": "fig.png", "wall_s": 0.0}


@contextlib.contextmanager
def _recorded_reproduce() -> Iterator[_ExperimentRecorder]:
    rec = _ExperimentRecorder()
    with mock.patch.object(experiments, "run_experiment", rec):
        yield rec


def _store(path: Path, runs: dict[str, int]) -> None:
    for run, n in runs.items():
        with RatingStore(path, run_id=run) as s:
            for i in range(n):
                s.add([float(i), 1.0], float(i), episode_id=f"{run}-{i}", rater="t")


# ------------------------------------------------------------- item 2: empty runs
@pytest.mark.parametrize("value", ["0", "-2"])
def test_reproduce_refuses_seed_counts_below_one_and_keeps_the_results(
    tmp_path: Path, value: str
) -> None:
    """``--seeds 0`` / ``-2`` used to exit 0 and replace records.csv, summary.json
    and the figure with empty ones; now argparse refuses the flag first."""
    before = _old_results(tmp_path)
    code, _, err = _call(
        ["reproduce", "fig6_sparse", "--seeds", value, "--quick", "--out", str(tmp_path)]
        + ["--workers", "1", "--no-progress"]
    )
    assert code == 2
    assert "argument --seeds: expected an integer in [1, 10000]" in err
    assert _snapshot(tmp_path) == before  # byte-identical, nothing added


@pytest.mark.parametrize(
    "seeds",
    [0, -2, [], (), [1, 1], [-1], [2**32], [1.5], ["3"], "01", True, np.bool_(True), 10_001],
    ids=repr,
)
def test_run_experiment_refuses_empty_or_bad_seeds_before_writing(
    tmp_path: Path, seeds: Any
) -> None:
    before = _old_results(tmp_path)
    rec = _RunRecorder()
    with (
        mock.patch.object(runner, "run_method", rec),
        pytest.raises(ValueRangeError, match=r"^seeds: "),
    ):
        run_experiment(_EXP, seeds, quick=True, out=tmp_path, workers=1, progress_bar=False)
    assert rec.calls == []
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("workers", [0, -3, True, 1.5, "2"], ids=repr)
def test_run_experiment_refuses_workers_below_one(tmp_path: Path, workers: Any) -> None:
    rec = _RunRecorder()
    with (
        mock.patch.object(runner, "run_method", rec),
        pytest.raises(ValueRangeError, match=r"^workers: expected an int >= 1"),
    ):
        run_experiment(_EXP, 1, out=tmp_path, workers=workers, progress_bar=False)
    assert rec.calls == [] and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("methods", [[], ["no such method"], "PI sparse"], ids=repr)
def test_run_experiment_refuses_methods_that_select_nothing(tmp_path: Path, methods: Any) -> None:
    """An empty/unknown selection ran nothing and wrote empty results; a string
    selected by substring."""
    rec = _RunRecorder()
    with (
        mock.patch.object(runner, "run_method", rec),
        pytest.raises(ConfigurationError, match=r"^methods: "),
    ):
        run_experiment(_EXP, 1, out=tmp_path, workers=1, progress_bar=False, methods=methods)
    assert rec.calls == [] and list(tmp_path.iterdir()) == []


def test_run_experiment_refuses_an_out_that_is_a_file(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("keep")
    rec = _RunRecorder()
    with mock.patch.object(runner, "run_method", rec):
        for out in (afile, afile / "below"):
            with pytest.raises(StoreError, match=r"^out: .*afile' is a file"):
                run_experiment(_EXP, 1, out=out, workers=1, progress_bar=False)
    assert rec.calls == [] and afile.read_text() == "keep"


def test_run_experiment_runs_exactly_the_given_seeds(tmp_path: Path) -> None:
    """Good arguments still run: the seeds as given, files written, per-method stats."""
    rec = _RunRecorder()
    with mock.patch.object(runner, "run_method", rec):
        res = run_experiment(_EXP, (4, 2), quick=True, out=tmp_path, workers=1, progress_bar=False)
    assert rec.calls == [(m.label, s) for m in _EXP.methods for s in (4, 2)]
    with Path(res["records"]).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 3
    s = res["summary"]["PI sparse"]["final_true_reward"]
    assert s["n"] == 2 and s["mean"] == pytest.approx(200.0 + 3.0)
    assert (tmp_path / "fig6_sparse" / "fig6_sparse.png").stat().st_size > 5_000


# ---------------------------------------------------- item 6: every CLI flag refused
def _bad_calls(tmp: Path) -> list[tuple[list[str], str]]:
    """``(argv, text the error must contain)`` of calls that must be refused."""
    out = ["--out", str(tmp / "results"), "--no-progress"]
    rep = ["reproduce", "fig6_sparse", "--quick", *out]
    return [
        (rep + ["--seed-list", "a,b"], "argument --seed-list"),
        (rep + ["--seed-list", ","], "argument --seed-list"),
        (rep + ["--seed-list="], "argument --seed-list"),
        (rep + ["--seed-list", "1,1"], "argument --seed-list: seed 1 is given twice"),
        (rep + ["--seed-list", "-1"], "argument --seed-list"),
        (rep + ["--seed-list", str(2**32)], "argument --seed-list"),
        (rep + ["--seeds", "2", "--seed-list", "3"], "not allowed with argument --seeds"),
        (rep + ["--seeds", "99999999999"], "argument --seeds"),
        (rep + ["--seeds", "1.5"], "argument --seeds"),
        (rep + ["--workers", "0"], "argument --workers"),
        (rep + ["--workers", "-3"], "argument --workers"),
        (rep + ["--out="], "argument --out"),
        (["reproduce", "fig6_sparse", "--quick", "--out", str(tmp / "afile")], "--out: "),
        (["reproduce", "--all", "--quick", "--out", str(tmp / "afile" / "x")], "--out: "),
        (["demo", "--iterations", "-1", "--out", str(tmp / "demo")], "argument --iterations"),
        (["demo", "--iterations", "0", "--out", str(tmp / "demo")], "argument --iterations"),
        (["demo", "--seed", "-1", "--out", str(tmp / "demo")], "argument --seed"),
        (["demo", "--seed", str(2**64), "--out", str(tmp / "demo")], "argument --seed"),
        (["demo", "--quick", "--out", str(tmp / "afile")], "--out: "),
        (["ratings", "list", "--store", str(tmp / "typo.db")], "--store: no rating store"),
        (["ratings", "list", "--store", str(tmp)], "--store: "),
        (["ratings", "list", "--store", str(tmp / "junk.db")], "--store: path: cannot open"),
        (["ui", "--store", str(tmp / "junk.db")], "--store: path: cannot open"),
        (["ratings", "list", "--store", str(tmp / "r.db"), "--run-id", "nosuch"], "--run-id"),
        (
            ["ratings", "export", "--store", str(tmp / "typo.db"), "--out", str(tmp / "y.csv")],
            "--store: no rating store",
        ),
        (
            ["ratings", "export", "--store", str(tmp / "r.db"), "--run-id", "nosuch"]
            + ["--out", str(tmp / "x.csv")],
            "--run-id: no run 'nosuch'",
        ),
        (
            ["ratings", "export", "--store", str(tmp / "r.db"), "--run-id="]
            + ["--out", str(tmp / "x.csv")],
            "argument --run-id",
        ),
        (
            ["ratings", "export", "--store", str(tmp / "r.db"), "--out", str(tmp / "no" / "x")],
            "--out: folder",
        ),
        (["ratings", "export", "--store", str(tmp / "r.db"), "--out", str(tmp)], "--out: "),
        (
            ["ratings", "export", "--store", str(tmp / "r.db"), "--out", str(tmp / "r.db")],
            "--out: ",
        ),
        (
            ["ratings", "export", "--store", str(tmp / "r.db"), "--out", str(tmp / "r.db-wal")],
            "--out: ",
        ),
        (["ui", "--store", str(tmp / "r.db"), "--port", "99999"], "argument --port"),
        (["ui", "--store", str(tmp / "r.db"), "--port", "-1"], "argument --port"),
        (["ui", "--store", str(tmp / "typo.db")], "--store: no rating store"),
        (["ui", "--store", str(tmp / "r.db"), "--run-id="], "argument --run-id"),
        (["ui", "--store", str(tmp / "r.db"), "--media-dir", str(tmp / "afile")], "--media-dir"),
        (["ui", "--store", str(tmp / "r.db"), "--run-id", "reall"], "--run-id: no run 'reall'"),
        (
            ["ratings", "list", "--store", str(tmp / "r.db"), "--out", str(tmp / "x.csv")],
            "--out: only with export",
        ),
        (["reproduce", "--list", "fig6_sparse"], "--list: lists the experiments and exits"),
        (["reproduce", "--list", "--seeds", "3"], "['--seeds'] do nothing"),
    ]


def test_every_bad_flag_is_a_clean_error_that_names_it_and_writes_nothing(
    tmp_path: Path,
) -> None:
    """Each call: exit status 2, one ``error:`` line naming the flag, no traceback,
    nothing run (the runner, the demo and the web server are recorders), nothing
    created or changed under the folder."""
    (tmp_path / "afile").write_text("a file")
    (tmp_path / "x.csv").write_text("OLD csv")
    (tmp_path / "junk.db").write_text("not sqlite\n" * 50)
    _store(tmp_path / "r.db", {"a": 2})
    before = _snapshot(tmp_path)
    failures = []
    server = mock.MagicMock(side_effect=AssertionError("the web server was started"))
    demo = mock.MagicMock(side_effect=AssertionError("the demo was run"))
    with (
        _recorded_reproduce() as rec,
        mock.patch("arl_wrappers.ui.server.RatingServer", server),
        mock.patch("arl_wrappers.demo.run_demo", demo),
    ):
        for argv, needle in _bad_calls(tmp_path):
            code, _, err = _call(argv)
            lines = [ln for ln in err.splitlines() if "error:" in ln]
            if code != 2 or needle not in err or len(lines) != 1 or "Traceback" in err:
                failures.append((argv[:3], code, needle, err.strip()[-300:]))
            if _snapshot(tmp_path) != before:
                failures.append((argv, "changed files", sorted(_snapshot(tmp_path))))
                before = _snapshot(tmp_path)
    assert rec.calls == [] and not server.called and not demo.called
    assert failures == []
    with RatingStore(tmp_path / "r.db") as store:  # the store survived every call
        assert store.runs() == ["a"] and len(store.records("a")) == 2


def test_ratings_export_of_an_unknown_run_lists_the_runs(tmp_path: Path) -> None:
    db, out = tmp_path / "r.db", tmp_path / "x.csv"
    _store(db, {"a": 1, "b": 2})
    code, _, err = _call(
        ["ratings", "export", "--store", str(db), "--run-id", "nosuch"]
        + [
            "--out",
            str(out),
        ]
    )
    assert code == 2 and "['a', 'b']" in err
    assert not out.exists()


def test_ratings_export_refuses_to_overwrite_its_own_store(tmp_path: Path) -> None:
    """``--out`` naming the store replaced the SQLite file with a CSV (ratings lost)."""
    db = tmp_path / "r.db"
    _store(db, {"a": 2})
    code, _, err = _call(["ratings", "export", "--store", str(db), "--out", str(db)])
    assert code == 2 and "--out" in err
    with RatingStore(db) as store:
        assert len(store.records("a")) == 2


def test_ratings_missing_store_is_not_created(tmp_path: Path) -> None:
    for action in ("list", "export"):
        code, _, err = _call(
            ["ratings", action, "--store", str(tmp_path / "typo.db"), "--out", str(tmp_path / "y")]
        )
        assert code == 2 and "--store: no rating store" in err
    assert list(tmp_path.iterdir()) == []


def test_ratings_run_id_filters_list_and_all_exports_every_run(tmp_path: Path) -> None:
    db = tmp_path / "r.db"
    _store(db, {"a": 1, "b": 2})
    code, out, _ = _call(["ratings", "list", "--store", str(db), "--run-id", "b"])
    assert code == 0 and out.splitlines() == ["b\t2 ratings, 0 comparisons"]
    csv_path = tmp_path / "all.csv"
    code, out, err = _call(
        ["ratings", "export", "--store", str(db), "--run-id", "all", "--out", str(csv_path)]
    )
    assert code == 0, err
    assert sorted(r["run_id"] for r in csv.DictReader(csv_path.open())) == ["a", "b", "b"]


def test_reproduce_passes_good_flags_through(tmp_path: Path) -> None:
    with _recorded_reproduce() as rec:
        code, _, err = _call(
            ["reproduce", "fig6_sparse", "--seed-list", " 3, 1", "--workers", "1"]
            + ["--out", str(tmp_path / "new" / "deeper"), "--no-progress"]
        )
        assert code == 0, err
        code, _, err = _call(["reproduce", "fig6_sparse", "--quick", "--out", str(tmp_path)])
        assert code == 0, err
    assert rec.calls[0]["seeds"] == [3, 1] and rec.calls[0]["workers"] == 1
    assert rec.calls[1]["seeds"] == 1 and rec.calls[1]["quick"] is True
    assert not (tmp_path / "new").exists()  # the recorder wrote nothing, the CLI neither


def test_ctrl_c_is_exit_130_without_a_traceback(tmp_path: Path) -> None:
    def interrupted(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    with mock.patch.object(experiments, "run_experiment", interrupted):
        try:
            code, _, err = _call(["reproduce", "fig6_sparse", "--out", str(tmp_path)])
        except KeyboardInterrupt:
            pytest.fail("KeyboardInterrupt escaped main()")
    assert code == 130 and "interrupted" in err


# ------------------------------------------------------------------ atomic writes
_FSIZE_SCRIPT = """
import resource, signal, sys
from pathlib import Path
import arl_wrappers.experiments.runner as runner
from arl_wrappers.experiments import EXPERIMENTS

out, n_records, limit = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
exp = EXPERIMENTS["fig6_sparse"]

def run_method(exp, method, seed, quick, out):
    recs = [{"method": method.label, "seed": seed, "iteration": i, "episodes": 12 * (i + 1),
             "true_reward": float(i), "total_queries": i} for i in range(n_records)]
    return runner.RunResult(method.label, seed, recs, 0.0)

runner.run_method = run_method
runner.plot_experiment = lambda exp, results, path: Path(path)  # figures: another test
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    runner.run_experiment(exp, [0], quick=True, out=out, workers=1, progress_bar=False)
except Exception as exc:
    print(type(exc).__name__, exc)
    sys.exit(3)
"""


@pytest.mark.parametrize(
    ("n_records", "fails"),
    [(400, "records.csv"), (1, "summary.json")],
)
def test_a_write_that_fails_midway_keeps_the_previous_results(
    tmp_path: Path, n_records: int, fails: str
) -> None:
    """A file-size limit of 1000 bytes (a full disk) stops the write of records.csv
    (2 x 400 records, ~30 kB) or of summary.json (~2 kB; records.csv of one record
    per method, ~0.2 kB, fits):
    the previous file stays, no temp file is left behind, the error is a StoreError."""
    before = _old_results(tmp_path)
    script = tmp_path.parent / f"{tmp_path.name}_fsize.py"
    script.write_text(_FSIZE_SCRIPT)
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path), str(n_records), "1000"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert proc.stdout.startswith("StoreError out: "), proc.stdout
    assert fails in proc.stdout
    after = _snapshot(tmp_path)
    for name in ("records.csv", "summary.json"):
        key = f"fig6_sparse/{name}"
        if name == fails or fails == "records.csv":  # summary.json comes after records
            assert after[key] == before[key], name
    assert not [p for p in after if p.endswith(".tmp")]


def test_records_csv_writer_failing_midway_keeps_the_previous_file(tmp_path: Path) -> None:
    before = _old_results(tmp_path)

    class FailingWriter(csv.DictWriter):  # type: ignore[type-arg]
        rows = 0

        def writerow(self, rowdict: Any) -> Any:
            FailingWriter.rows += 1
            if FailingWriter.rows > 2:
                raise OSError(28, "No space left on device")
            return super().writerow(rowdict)

    with (
        mock.patch.object(runner, "run_method", _RunRecorder()),
        mock.patch.object(csv, "DictWriter", FailingWriter),
        pytest.raises(StoreError, match=r"^out: cannot write .*records\.csv"),
    ):
        run_experiment(_EXP, 1, out=tmp_path, workers=1, progress_bar=False)
    after = _snapshot(tmp_path)
    for name in ("records.csv", "summary.json"):
        assert after[f"fig6_sparse/{name}"] == before[f"fig6_sparse/{name}"]
    assert not [p for p in after if p.endswith(".tmp")]


def _curves() -> dict[str, list[list[dict[str, Any]]]]:
    return {"a": [_fake_records("a", 0), _fake_records("a", 1)]}


@pytest.mark.parametrize(
    "plot", ["plot_learning_curves", "plot_reward_vs_queries", "plot_table_bars"]
)
def test_a_figure_whose_savefig_fails_midway_keeps_the_previous_png(
    tmp_path: Path, plot: str
) -> None:
    import matplotlib.figure

    from arl_wrappers import plots

    path = tmp_path / "fig.png"
    path.write_bytes(b"\x89PNG previous figure")

    def savefig(self: Any, fname: Any, **kwargs: Any) -> None:
        if isinstance(fname, str | Path):
            with open(fname, "wb") as fh:
                fh.write(b"\x89PNG half")
        else:
            fname.write(b"\x89PNG half")
        raise OSError(28, "No space left on device")

    with (
        mock.patch.object(matplotlib.figure.Figure, "savefig", savefig),
        pytest.raises(StoreError, match=r"^path: cannot write"),
    ):
        getattr(plots, plot)(_curves(), path)
    assert path.read_bytes() == b"\x89PNG previous figure"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
    # and a normal call replaces it with a real PNG
    getattr(plots, plot)(_curves(), path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_refuse_empty_groups_and_unknown_formats_before_writing(tmp_path: Path) -> None:
    from arl_wrappers import plots

    for fn in (plots.plot_learning_curves, plots.plot_reward_vs_queries, plots.plot_table_bars):
        with pytest.raises(ValueRangeError, match=r"^groups: "):
            fn({}, tmp_path / "empty.png")
        with pytest.raises(ValueRangeError, match=r"^groups: 'a' has no runs"):
            fn({"a": []}, tmp_path / "norun.png")
        with pytest.raises(ValueRangeError, match=r"^path: unsupported figure format 'xyz'"):
            fn(_curves(), tmp_path / "fig.xyz")
    assert list(tmp_path.iterdir()) == []
    # the format still follows the suffix
    plots.plot_learning_curves(_curves(), tmp_path / "fig.svg")
    assert (tmp_path / "fig.svg").read_bytes().lstrip().startswith(b"<?xml")


def test_demo_history_csv_failing_midway_keeps_the_previous_file(tmp_path: Path) -> None:
    from arl_wrappers.demo import DemoConfig, run_demo

    (tmp_path / "history.csv").write_text("iteration\nOLD\n")

    class FailingWriter(csv.DictWriter):  # type: ignore[type-arg]
        def writerows(self, rowdicts: Any) -> None:
            rows = list(rowdicts)
            super().writerow(rows[0])
            raise OSError(28, "No space left on device")

    cfg = DemoConfig(out=str(tmp_path), iterations=2, samples=10, progress_bar=False)
    with (
        mock.patch.object(csv, "DictWriter", FailingWriter),
        pytest.raises(StoreError, match=r"^out: cannot write .*history\.csv"),
    ):
        run_demo(cfg)
    assert (tmp_path / "history.csv").read_text() == "iteration\nOLD\n"
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".history*"))


# ------------------------------------------------------------- property-based tests
_INT_TEXT = st.one_of(
    st.integers(-(10**12), 10**12).map(str),
    st.integers(-5, 12_000).map(str),
    st.text(max_size=8),
)


def _int_or_none(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


def _seed_list_ok(text: str) -> bool:
    values = [_int_or_none(p) for p in text.split(",")]
    return (
        all(v is not None and 0 <= v <= 2**32 - 1 for v in values)
        and len(set(values)) == len(values)
        and len(values) <= 10_000
    )


@_SETTINGS
@given(
    seeds=st.none() | _INT_TEXT,
    seed_list=st.none()
    | st.lists(st.integers(-3, 2**32 + 2), max_size=5).map(lambda v: ",".join(map(str, v)))
    | st.text(max_size=8),
    workers=st.none() | _INT_TEXT,
)
def test_property_reproduce_flags_start_a_run_or_name_the_flag(
    seeds: str | None, seed_list: str | None, workers: str | None
) -> None:
    """Any --seeds/--seed-list/--workers: a run starts with values the runner accepts,
    or exit 2 naming an offending flag; never a traceback, never a file."""
    from arl_wrappers.experiments.runner import seed_list as runner_seed_list

    with tempfile.TemporaryDirectory() as tmp:
        argv = ["reproduce", "fig6_sparse", "--quick", "--out", str(Path(tmp) / "res")]
        flags = {"--seeds": seeds, "--seed-list": seed_list, "--workers": workers}
        for flag, value in flags.items():
            if value is not None:
                argv.append(f"{flag}={value}")
        with _recorded_reproduce() as rec:
            code, _, err = _call(argv)
        assert list(Path(tmp).iterdir()) == []
    bad = []
    if seeds is not None and not 1 <= (_int_or_none(seeds) or 0) <= 10_000:
        bad.append("--seeds")
    if seed_list is not None and not _seed_list_ok(seed_list):
        bad.append("--seed-list")
    if workers is not None and (_int_or_none(workers) or 0) < 1:
        bad.append("--workers")
    if seeds is not None and seed_list is not None:
        bad += ["--seeds", "--seed-list"]
    if not bad:
        assert code == 0, err
        (call,) = rec.calls
        assert runner_seed_list(call["seeds"])  # the runner accepts what the CLI passes
        if seed_list is not None:
            assert call["seeds"] == [int(p) for p in seed_list.split(",")]
        elif seeds is not None:
            assert call["seeds"] == int(seeds)
        assert call["workers"] == (2 if workers is None else int(workers))
    else:
        assert code == 2 and rec.calls == []
        assert any(f"argument {flag}" in err for flag in bad), err


@_SETTINGS
@given(seed=st.none() | _INT_TEXT, iterations=st.none() | _INT_TEXT)
def test_property_demo_flags_start_the_demo_or_name_the_flag(
    seed: str | None, iterations: str | None
) -> None:
    summary = {
        "final_true_reward": 1.0,
        "ratings": 1,
        "episodes": 1,
        "wall_s": 0.0,
        "plot": "p",
        "store": "s",
        "run_id": "r",
    }
    demo = mock.MagicMock(return_value=summary)
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["demo", "--out", str(Path(tmp) / "d" / "e"), "--no-progress"]
        if seed is not None:
            argv.append(f"--seed={seed}")
        if iterations is not None:
            argv.append(f"--iterations={iterations}")
        with mock.patch("arl_wrappers.demo.run_demo", demo):
            code, _, err = _call(argv)
        assert list(Path(tmp).iterdir()) == []
    bad = []
    seed_value = None if seed is None else _int_or_none(seed)
    if seed is not None and (seed_value is None or not 0 <= seed_value <= 2**32 - 1):
        bad.append("--seed")
    if iterations is not None and (_int_or_none(iterations) or 0) < 1:
        bad.append("--iterations")
    if not bad:
        assert code == 0, err
        cfg = demo.call_args.args[0]
        assert cfg.seed == (0 if seed is None else int(seed))
        if iterations is not None:
            assert cfg.iterations == int(iterations)
    else:
        assert code == 2 and not demo.called
        assert any(f"argument {flag}" in err for flag in bad), err


@pytest.fixture(scope="module")
def two_run_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    db = tmp_path_factory.mktemp("cli_store") / "r.db"
    _store(db, {"a": 1, "b c": 2, "ü": 1})
    return db


@_SETTINGS
@given(run_id=st.one_of(st.sampled_from(["a", "b c", "ü", "all", "A", " a", ""]), st.text()))
def test_property_ratings_export_writes_a_known_run_or_refuses_without_a_csv(
    two_run_store: Path, run_id: str
) -> None:
    counts = {"a": 1, "b c": 2, "ü": 1}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "x.csv"
        code, printed, err = _call(
            ["ratings", "export", "--store", str(two_run_store), f"--run-id={run_id}"]
            + ["--out", str(out)]
        )
        if not run_id.strip():
            assert code == 2 and "argument --run-id" in err
            assert not out.exists()
        elif run_id == "all" or run_id in counts:
            assert code == 0, err
            n = sum(counts.values()) if run_id == "all" else counts[run_id]
            assert printed.startswith(f"wrote {n} ratings")
            assert len(list(csv.DictReader(out.open(encoding="utf-8")))) == n
        else:
            assert code == 2 and "--run-id: no run" in err and "['a', 'b c', 'ü']" in err
            assert not out.exists()


@_SETTINGS
@given(
    seeds=st.one_of(
        st.integers(-3, 12_000),
        st.lists(st.integers(-2, 2**32 + 1), max_size=6),
        st.lists(st.one_of(st.integers(0, 5), st.floats(0, 5), st.text(max_size=2)), max_size=3),
        st.booleans(),
        st.text(max_size=3),
        st.none(),
    )
)
def test_property_seed_list_returns_valid_seeds_or_names_seeds(seeds: Any) -> None:
    from arl_wrappers.experiments.runner import MAX_SEED, MAX_SEEDS, seed_list

    try:
        out = seed_list(seeds)
    except ValueRangeError as exc:
        assert str(exc).startswith("seeds: ")
        return
    assert 1 <= len(out) <= MAX_SEEDS and len(set(out)) == len(out)
    assert all(type(s) is int and 0 <= s <= MAX_SEED for s in out)
    assert out == (list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds])


@_SETTINGS
@given(
    seeds=st.one_of(st.integers(-2, 3), st.lists(st.integers(-1, 4), max_size=3)),
    workers=st.one_of(st.integers(-2, 1), st.just(True), st.just(1.0)),
)
def test_property_run_experiment_runs_or_refuses_before_any_file(seeds: Any, workers: Any) -> None:
    """Through the public function: a run of exactly the given seeds, or an ARLError
    naming seeds/workers with no run started and no file written."""
    rec = _RunRecorder(n_records=1)
    with (
        tempfile.TemporaryDirectory() as tmp,
        mock.patch.object(runner, "run_method", rec),
        mock.patch.object(runner, "plot_experiment", lambda exp, results, path: Path(path)),
    ):
        try:
            run_experiment(_EXP, seeds, out=tmp, workers=workers, progress_bar=False)
        except ARLError as exc:
            assert str(exc).split(":")[0] in ("seeds", "workers")
            assert rec.calls == [] and list(Path(tmp).iterdir()) == []
            return
        wanted = list(range(seeds)) if isinstance(seeds, int) else seeds
        # a run only for a non-empty list of distinct seeds >= 0 and an int workers >= 1
        assert wanted and len(set(wanted)) == len(wanted) and min(wanted) >= 0
        assert type(workers) is int and workers >= 1
        assert rec.calls == [(m.label, s) for m in _EXP.methods for s in wanted]
        assert (Path(tmp) / "fig6_sparse" / "summary.json").is_file()


# ------------------------------------------------------------- audit AE (session 20)
def test_ratings_list_run_id_all_lists_every_run_as_export_does(tmp_path: Path) -> None:
    db = tmp_path / "r.db"
    _store(db, {"a": 1, "b": 2})
    code, out, err = _call(["ratings", "list", "--store", str(db), "--run-id", "all"])
    assert code == 0, err
    assert out.splitlines() == ["a\t1 ratings, 0 comparisons", "b\t2 ratings, 0 comparisons"]


@pytest.mark.parametrize("command", [["ratings", "list"], ["ratings", "export"], ["ui"]])
def test_an_empty_store_file_is_refused_and_left_empty(tmp_path: Path, command: list[str]) -> None:
    # SQLite made a 0-byte file a new store: `ratings list` wrote 57 KB of tables into it
    db = tmp_path / "ratings.db"
    db.touch()
    code, _, err = _call([*command, "--store", str(db)])
    assert code == 2 and "--store: " in err and "is an empty file, not a rating store" in err
    assert db.stat().st_size == 0 and sorted(p.name for p in tmp_path.iterdir()) == ["ratings.db"]


def test_ratings_export_to_a_path_ending_in_a_slash_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "r.db"
    _store(db, {"a": 1})
    for suffix in ("/", "/.", "/./"):
        out = str(tmp_path / "newdir") + suffix
        code, _, err = _call(["ratings", "export", "--store", str(db), "--out", out])
        assert code == 2 and "--out: " in err and "is a folder, expected a CSV file path" in err
        assert not (tmp_path / "newdir").exists()


def test_reproduce_names_the_out_flag_for_the_runners_folder_errors(tmp_path: Path) -> None:
    (tmp_path / "fig6_sparse").write_text("not a folder")
    code, _, err = _call(["reproduce", "fig6_sparse", "--quick", "--out", str(tmp_path)])
    assert code == 2 and err.startswith("arl: error: --out: "), err
    assert (tmp_path / "fig6_sparse").read_text() == "not a folder"


def test_ui_and_web_demo_name_the_flag_of_a_busy_port_or_unknown_host(tmp_path: Path) -> None:
    import socket

    db = tmp_path / "r.db"
    _store(db, {"default": 1})
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = str(busy.getsockname()[1])
        code, _, err = _call(["ui", "--store", str(db), "--port", port])
        assert code == 2 and err.startswith("arl: error: --port: cannot listen on"), err
        out = tmp_path / "demo"
        code, _, err = _call(
            ["demo", "--oracle", "web", "--quick", "--out", str(out)]
            + ["--port", port, "--no-progress"]
        )
        assert code == 2 and err.startswith("arl: error: --port: cannot listen on"), err
        assert not out.exists()  # refused before the folder, the store or the media
    for command in (["ui", "--store", str(db)], ["demo", "--oracle", "web", "--out", str(out)]):
        code, _, err = _call([*command, "--host", "nosuch.invalid", "--allow-remote"])
        assert code == 2 and err.startswith("arl: error: --host: cannot listen on"), err
    assert not out.exists()


def test_a_renamed_error_keeps_its_notes(tmp_path: Path) -> None:
    # naming --out re-raised a new error and lost the note on where finished runs are kept
    def run_method(exp: Any, method: Any, seed: int, quick: bool, out: str) -> Any:
        slug = runner.method_slug(method.label)
        path = Path(out) / exp.name / "runs" / f"{slug}_seed{seed}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("method,seed\n")
        record = {"method": method.label, "seed": seed, "iteration": 0, "episodes": 12}
        record |= {"true_reward": 1.0, "total_queries": 0}
        return runner.RunResult(method.label, seed, [record], 0.0)

    def failing_replace(new: Any, folder: Any, scratch: Any) -> None:
        raise StoreError(f"out: cannot move the new results to {str(folder)!r}: simulated")

    with (
        mock.patch.object(runner, "run_method", run_method),
        mock.patch.object(runner, "_replace_folder", failing_replace),
        mock.patch.object(runner, "plot_experiment", lambda exp, res, path: str(path)),
    ):
        code, _, err = _call(
            ["reproduce", "fig6_sparse", "--quick", "--workers", "1", "--no-progress"]
            + ["--out", str(tmp_path)]
        )
    assert code == 2 and err.startswith("arl: error: --out: cannot move the new results"), err
    assert "arl: note: the 2 runs that finished are kept in" in err, err
