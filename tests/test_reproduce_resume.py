"""``run_experiment(resume=True)`` / ``arl reproduce --resume``: the runs an interrupted
experiment finished are reused, exactly, when code, quick flag, budget and settings are
the same; the results equal those of a run never interrupted."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pytest
from _cli import call_cli
from _runs import fake_run

import arl_wrappers.experiments.runner as runner
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.experiments import EXPERIMENTS, Experiment, Method, run_experiment
from arl_wrappers.experiments._run_cache import _decode, _encode
from arl_wrappers.experiments.config import RunResult, method_slug

#: two cheap methods on the one-via-point task (a run: about a second)
_METHODS = (Method("vanilla", acquisition="none"), Method("EPD", params={"kappa": 0.02}))
_BUDGET = {"iterations": 2, "samples": 4, "quick_iterations": 1, "quick_samples": 4}
_EXP = Experiment("resume", "t", "via1", _METHODS, **_BUDGET)  # type: ignore[arg-type]


def _csv(path: Path, drop: tuple[str, ...] = ()) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


#: a quick ``run_method`` stand-in with NumPy values in its records, as real runs have
_fake = fake_run(0.1, np.float32)


def _counting(calls: list[tuple[str, int]], fail_at: int | None = None, real: Any = _fake) -> Any:
    """``real`` (a ``run_method``), counting its runs; raises at run number ``fail_at``."""

    def run(exp: Any, method: Any, seed: int, quick: bool, out: str) -> Any:
        calls.append((method.label, seed))
        if fail_at is not None and len(calls) == fail_at:
            raise RuntimeError("the machine went down")
        return real(exp, method, seed, quick, out)

    return run


def _interrupted(out: Path, fail_at: int = 3, real: Any = _fake, **kw: Any) -> Path:
    """Run ``_EXP`` (seeds 0, 1) into ``out`` until run ``fail_at`` fails; the scratch
    folder that keeps the finished runs."""
    calls: list[tuple[str, int]] = []
    with (
        mock.patch.object(runner, "run_method", _counting(calls, fail_at, real)),
        pytest.raises(RuntimeError, match="went down") as info,
    ):
        run_experiment(_EXP, [0, 1], out=out, workers=1, progress_bar=False, **kw)
    assert "arl reproduce --resume" in info.value.__notes__[-1]
    (scratch,) = out.glob(".resume.tmp-*")
    return scratch


def test_a_resumed_run_reuses_the_finished_runs_and_equals_an_uninterrupted_one(
    tmp_path: Path,
) -> None:
    fresh = tmp_path / "fresh"
    run_experiment(_EXP, [0, 1], out=fresh, workers=1, progress_bar=False)
    out = tmp_path / "out"
    scratch = _interrupted(out, real=runner.run_method)
    first = {p.name: _csv(p) for p in (scratch / "resume" / "runs").glob("*.csv")}
    assert sorted(first) == ["vanilla_seed0.csv", "vanilla_seed1.csv"]

    calls: list[tuple[str, int]] = []
    with mock.patch.object(runner, "run_method", _counting(calls, real=runner.run_method)):
        res = run_experiment(_EXP, [0, 1], out=out, workers=1, progress_bar=False, resume=True)
    assert calls == [("EPD", 0), ("EPD", 1)]  # only the runs that had not finished
    folder = out / "resume"
    # every column but the timing equals the uninterrupted run's, row for row
    assert _csv(folder / "records.csv", ("seconds",)) == _csv(
        fresh / "resume" / "records.csv", ("seconds",)
    )
    # the reused runs keep what they measured, seconds included
    for name, rows in first.items():
        assert _csv(folder / "runs" / name) == rows
        assert [r for r in _csv(folder / "records.csv") if r in rows] == rows
    a = json.loads((folder / "summary.json").read_text())
    b = json.loads((fresh / "resume" / "summary.json").read_text())
    for label in ("vanilla", "EPD"):  # the summary's numbers, timings aside
        mine, theirs = a["methods"][label], b["methods"][label]
        assert {k: v for k, v in mine.items() if k != "wall_s"} == {
            k: v for k, v in theirs.items() if k != "wall_s"
        }
    assert a["resumed"] == {"runs": ["vanilla/seed0", "vanilla/seed1"], "from": [scratch.name]}
    assert "resumed" not in b
    assert res["records"] == folder / "records.csv"
    # the scratch folder is gone, and no cache file is left in the results
    assert [p.name for p in out.iterdir()] == ["resume"]
    assert not (folder / ".resume").exists()


@pytest.mark.parametrize(
    "change",
    ["quick", "budget", "method settings", "code"],
)
def test_runs_made_otherwise_are_not_reused(tmp_path: Path, change: str) -> None:
    scratch = _interrupted(tmp_path, quick=(change == "quick"))
    exp = _EXP
    if change == "budget":
        exp = Experiment(**{**_EXP.__dict__, "iterations": 3})
    elif change == "method settings":
        exp = Experiment(
            **{
                **_EXP.__dict__,
                "methods": (Method("vanilla", acquisition="random"), _EXP.methods[1]),
            }
        )
    calls: list[tuple[str, int]] = []
    digest = "0" * 64 if change == "code" else runner.code_digest()
    with (
        mock.patch.object(runner, "run_method", _counting(calls)),
        mock.patch.object(runner, "code_digest", return_value=digest),
        pytest.warns(RuntimeWarning, match=r"1 scratch folder\(s\) of an earlier run"),
    ):
        run_experiment(exp, [0, 1], out=tmp_path, workers=1, progress_bar=False, resume=True)
    assert len(calls) == 4  # every run again
    summary = json.loads((tmp_path / "resume" / "summary.json").read_text())
    assert "resumed" not in summary
    assert scratch.is_dir()  # what it held was not reused: kept


def test_only_the_seeds_asked_for_are_reused(tmp_path: Path) -> None:
    _interrupted(tmp_path)
    calls: list[tuple[str, int]] = []
    with mock.patch.object(runner, "run_method", _counting(calls)):
        run_experiment(_EXP, [1], out=tmp_path, workers=1, progress_bar=False, resume=True)
    assert calls == [("EPD", 1)]
    summary = json.loads((tmp_path / "resume" / "summary.json").read_text())
    assert summary["resumed"]["runs"] == ["vanilla/seed1"] and summary["seeds"] == [1]
    assert len(list(tmp_path.glob(".resume.tmp-*"))) == 1  # it also held seed 0: kept


def test_an_unreadable_cache_file_is_run_again(tmp_path: Path) -> None:
    scratch = _interrupted(tmp_path)
    (scratch / "resume" / ".resume" / "vanilla_seed0.json").write_text("{not json")
    calls: list[tuple[str, int]] = []
    with mock.patch.object(runner, "run_method", _counting(calls)):
        run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False, resume=True)
    assert calls == [("vanilla", 0), ("EPD", 0), ("EPD", 1)]


def test_resume_must_be_a_bool(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="resume"):
        run_experiment(_EXP, [0], out=tmp_path, resume="yes")  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_the_cache_keeps_values_exactly() -> None:
    values = [
        None,
        True,
        3,
        -0.1,
        float("nan"),
        float("-inf"),
        np.float32(0.1),
        np.float64(1 / 3),
        np.int64(7),
        np.bool_(False),
        "0.5 (mean of 5)",
        (1, 2.5),
        {"a": [np.float32(2.2), None]},
    ]
    back = _decode(json.loads(json.dumps(_encode(values), allow_nan=False)))
    assert [type(v) for v in back] == [type(v) for v in values]
    assert repr(back) == repr(values)  # nan compares unequal; repr shows every bit here
    assert str(back[6]) == "0.1" and float(back[6]) == float(np.float32(0.1))


def test_cli_resume(tmp_path: Path) -> None:
    scratch = _interrupted(tmp_path)
    with mock.patch.dict(EXPERIMENTS, {"resume": _EXP}):
        argv = ["reproduce", "resume", "--seeds", "2", "--out", str(tmp_path), "--workers", "1"]
        code, printed, err = call_cli([*argv, "--no-progress", "--resume"])
    assert code == 0, err
    assert not scratch.exists()
    summary = json.loads((tmp_path / "resume" / "summary.json").read_text())
    assert summary["resumed"]["runs"] == ["vanilla/seed0", "vanilla/seed1"]
    shutil.rmtree(tmp_path / "resume")
    code, _, err = call_cli(["reproduce", "--list", "--resume"])
    assert code == 2 and "--resume" in err


def test_a_cache_file_that_cannot_be_written_is_warned_and_the_run_goes_on(
    tmp_path: Path,
) -> None:
    real_make = runner._make_folder

    def make_and_block(folder: Path) -> None:  # a file where the cache folder goes
        real_make(folder)
        if folder.name == "resume" and folder.parent.name.startswith(".resume.tmp-"):
            (folder / ".resume").write_text("in the way")

    with (
        mock.patch.object(runner, "_make_folder", make_and_block),
        mock.patch.object(runner, "run_method", _fake),
        pytest.warns(RuntimeWarning, match=r"cannot keep run 'vanilla' seed 0 for a resume"),
    ):
        run_experiment(_EXP, [0], out=tmp_path, workers=1, progress_bar=False)
    assert (tmp_path / "resume" / "records.csv").is_file()
    assert not (tmp_path / "resume" / ".resume").exists()


# ------------------------------------------------------- audit BA: resume hardening
def _with_store(exp: Any, method: Any, seed: int, quick: bool, out: str) -> RunResult:
    """A transfer-like run: its rating store is a file in the run's folder."""
    result = _fake(exp, method, seed, quick, out)
    db = Path(out) / exp.name / "stores" / f"{method_slug(method.label)}_seed{seed}.db"
    db.parent.mkdir(parents=True, exist_ok=True)
    db.write_bytes(f"store of {method.label} {seed}".encode())
    result.extra = {"box_ratings": 3, "store": str(db)}
    return result


def test_a_run_with_a_store_survives_two_interruptions_and_another_spelling_of_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cached store path named the first scratch folder: resumed twice (or with
    ``out`` spelled otherwise) the store was not copied, the scratch folders holding it
    were removed, and summary.json named a deleted file."""
    monkeypatch.chdir(tmp_path)
    _interrupted(Path("out"), fail_at=2, real=_with_store)  # vanilla/seed0 kept in A
    firsts = iter([("vanilla", 1), ("EPD", 0)])  # the first run each resume has to do
    for out in (tmp_path / "out", Path("out")):  # absolute, then relative again
        calls: list[tuple[str, int]] = []
        with (
            mock.patch.object(runner, "run_method", _counting(calls, 2, _with_store)),
            pytest.raises(RuntimeError, match="went down"),
        ):
            run_experiment(_EXP, [0, 1], out=out, workers=1, progress_bar=False, resume=True)
        assert calls[0] == next(firsts)  # the runs before it were reused
    calls = []
    with mock.patch.object(runner, "run_method", _counting(calls, None, _with_store)):
        run_experiment(_EXP, [0, 1], out="out", workers=1, progress_bar=False, resume=True)
    folder = tmp_path / "out" / "resume"
    extra = json.loads((folder / "summary.json").read_text())["extra"]
    for key, ex in extra.items():
        label, seed = key.split("/seed")
        store = Path(ex["store"])
        assert store.resolve() == (folder / "stores" / store.name).resolve()
        assert store.read_bytes() == f"store of {label} {seed}".encode()
    assert sorted(p.name for p in (folder / "stores").iterdir()) == [
        "epd_seed0.db",
        "epd_seed1.db",
        "vanilla_seed0.db",
        "vanilla_seed1.db",
    ]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["resume"]  # all spent


def test_a_resume_leaves_the_scratch_folder_of_a_running_experiment_alone(
    tmp_path: Path,
) -> None:
    """A resume removed a live run's scratch folder once it had reused its runs; that
    run then finished with runs/ missing CSVs of its records.csv."""
    from arl_wrappers.experiments import _run_cache

    scratch = _interrupted(tmp_path)
    held = _run_cache.hold(scratch)  # as the running experiment holds it
    try:
        calls: list[tuple[str, int]] = []
        with (
            mock.patch.object(runner, "run_method", _counting(calls)),
            pytest.warns(RuntimeWarning, match="1 scratch folder"),
        ):
            run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False, resume=True)
        assert calls == [("EPD", 0), ("EPD", 1)]  # its finished runs were reused ...
        assert scratch.is_dir()  # ... and its folder kept
    finally:
        held.close()


def test_resume_of_a_finished_experiment_runs_nothing(tmp_path: Path) -> None:
    """``arl reproduce --all --resume`` re-ran every experiment that had finished."""
    run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False)
    before = (tmp_path / "resume" / "records.csv").read_bytes()
    calls: list[tuple[str, int]] = []
    with mock.patch.object(runner, "run_method", _counting(calls)):
        res = run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False, resume=True)
        assert res["complete"] is True and res["records"] == tmp_path / "resume" / "records.csv"
        with mock.patch.dict(EXPERIMENTS, {"resume": _EXP}):
            argv = ["reproduce", "resume", "--seeds", "2", "--out", str(tmp_path)]
            code, printed, err = call_cli([*argv, "--no-progress", "--resume"])
        assert code == 0, err
        assert "already complete (same code and settings)" in printed
        # another seed set is another run: it runs
        run_experiment(
            _EXP, [0], out=tmp_path, workers=1, progress_bar=False, resume=True, overwrite=True
        )
    assert calls == [("vanilla", 0), ("EPD", 0)]
    assert before != (tmp_path / "resume" / "records.csv").read_bytes()


def test_resume_through_a_symlinked_results_folder(tmp_path: Path) -> None:
    """OUT/NAME a link to a folder of another name: the scratch folders sit beside the
    target, named after the experiment, and a resume found none of them."""
    (tmp_path / "target").mkdir()
    out = tmp_path / "out"
    out.mkdir()
    (out / "resume").symlink_to(tmp_path / "target")
    with (
        mock.patch.object(runner, "run_method", _counting([], 3)),
        pytest.raises(RuntimeError, match="went down"),
    ):
        run_experiment(_EXP, [0, 1], out=out, workers=1, progress_bar=False)
    assert len(list(tmp_path.glob(".resume.tmp-*"))) == 1  # beside the link's target
    calls: list[tuple[str, int]] = []
    with mock.patch.object(runner, "run_method", _counting(calls)):
        run_experiment(_EXP, [0, 1], out=out, workers=1, progress_bar=False, resume=True)
    assert calls == [("EPD", 0), ("EPD", 1)]
    assert (out / "resume").is_symlink() and (tmp_path / "target" / "records.csv").is_file()
    assert list(tmp_path.glob(".resume.tmp-*")) == []  # spent: removed


def test_a_failed_final_move_keeps_every_run_for_the_resume(tmp_path: Path) -> None:
    """The cache was dropped before the move into OUT/NAME: a failure there lost it."""
    from arl_wrappers.errors import StoreError

    def fails(*args: Any) -> None:
        raise StoreError("out: the disk went away")

    with (
        mock.patch.object(runner, "run_method", _fake),
        mock.patch.object(runner, "_replace_folder", fails),
        pytest.raises(StoreError, match="disk went away"),
    ):
        run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False)
    calls: list[tuple[str, int]] = []
    with mock.patch.object(runner, "run_method", _counting(calls)):
        run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False, resume=True)
    assert calls == []


def test_a_file_system_without_locks_runs_and_keeps_the_folder(tmp_path: Path) -> None:
    """flock failing (ENOLCK on some NFS) would have failed every run as 'cannot create
    a folder'; the run goes on unmarked, and a resume keeps such a folder."""
    import fcntl

    from arl_wrappers.experiments import _run_cache

    def no_locks(*args: Any) -> None:
        raise OSError(37, "No locks available")

    with mock.patch.object(fcntl, "flock", no_locks):
        scratch = _interrupted(tmp_path)
        assert _run_cache.in_use(scratch)  # cannot tell: kept
        with mock.patch.object(runner, "run_method", _counting([])):
            run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False, resume=True)
    assert scratch.is_dir() and (tmp_path / "resume" / "records.csv").is_file()
