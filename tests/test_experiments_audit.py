"""Audit fixes of the experiment runner (``run_experiment``, ``arl reproduce``).

- another run's results under ``OUT/NAME`` are not replaced without ``overwrite``, and
  the folder is replaced as a whole (``runs/`` always match ``records.csv``);
- a failing run is raised at once with workers > 1, naming its run;
- the bo / irl / hireps / sb3 learner options and the baselines' ``max_queries`` are
  checked when the ``Method`` is made;
- ``code_sha256`` is the digest of the code the runs started with;
- a transfer curve's ``wall_s`` is its own run's;
- ``arl reproduce`` with run flags but no NAME exits 2;
- ``run_experiment`` leaves the caller's torch threads and ``OMP_NUM_THREADS`` alone.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import threading
import time
import types
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pytest
from _cli import call_cli as _call
from _cli import snapshot as _snapshot
from _runs import fake_run as _fake_run

import arl_wrappers.experiments.runner as runner
from arl_wrappers.errors import ConfigurationError, StoreError, ValueRangeError
from arl_wrappers.experiments import EXPERIMENTS, Experiment, Method, run_experiment
from arl_wrappers.experiments.config import TASKS, RunResult, method_slug

REPO = Path(__file__).resolve().parents[1]

#: two cheap methods on the one-via-point task (a run: well under a second)
_EXP = Experiment(
    "audit",
    "t",
    "via1",
    (Method("vanilla", acquisition="none"), Method("EPD", params={"kappa": 0.02})),
    iterations=2,
    samples=4,
    quick_iterations=1,
    quick_samples=4,
)


# ------------------------------------------------------------------ helpers
def _rows(path: Path) -> list[dict[str, str]]:
    """A CSV's rows without the (timing) ``seconds`` column."""
    with path.open(newline="") as fh:
        return [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(fh)]


def _consistent(folder: Path) -> set[tuple[str, int]]:
    """Assert that ``records.csv``, ``runs/`` and ``summary.json`` of ``folder`` hold
    the same runs; returns them as (method slug, seed)."""
    records = {(method_slug(r["method"]), int(r["seed"])) for r in _rows(folder / "records.csv")}
    files = {p.name for p in (folder / "runs").iterdir()}
    assert files == {f"{m}_seed{s}.csv" for m, s in records}
    summary = json.loads((folder / "summary.json").read_text())
    assert {s for _, s in records} == set(summary["seeds"])
    for path in (folder / "runs").iterdir():  # each run's CSV is its rows of records.csv
        slug, seed = path.stem.rsplit("_seed", 1)
        mine = [
            r
            for r in _rows(folder / "records.csv")
            if (method_slug(r["method"]), r["seed"]) == (slug, seed)
        ]
        assert _rows(path) == mine
    return records


def _no_scratch(out: Path) -> None:
    """No scratch folder (``.NAME.tmp-*``) is left under ``out``."""
    assert [p.name for p in out.iterdir() if ".tmp-" in p.name] == []


# ------------------------------------------------------------------ 1. overwrite
def test_another_run_is_refused_and_the_same_run_replaces_the_folder(tmp_path: Path) -> None:
    full = run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False)
    folder = tmp_path / "audit"
    assert full["records"] == folder / "records.csv" and full["figure"] == folder / "audit.png"
    assert _consistent(folder) == {(m, s) for m in ("vanilla", "epd") for s in (0, 1)}
    before = _snapshot(tmp_path)
    refusals = [
        ({"seeds": [0, 1], "quick": True}, r"quick=False there, quick=True here"),
        ({"seeds": [0]}, r"seeds \[0, 1\] there, \[0\] here"),
        ({"seeds": [0, 1, 2]}, r"seeds \[0, 1\] there, \[0, 1, 2\] here"),
        ({"seeds": [0, 1], "methods": ["EPD"]}, r"methods \['EPD', 'vanilla'\] there, \['EPD'\]"),
    ]
    for kwargs, match in refusals:
        with pytest.raises(StoreError, match=rf"^out: .*'audit'.*{match}.*overwrite=True") as info:
            run_experiment(_EXP, out=tmp_path, workers=1, progress_bar=False, **kwargs)
        assert str(folder) in str(info.value)
    budget = Experiment(**{**_EXP.__dict__, "iterations": 3})
    with pytest.raises(StoreError, match=r"budget \{'iterations': 2, 'samples': 4\} there"):
        run_experiment(budget, [0, 1], out=tmp_path, workers=1, progress_bar=False)
    assert _snapshot(tmp_path) == before  # nothing ran, nothing was written
    first = _rows(folder / "records.csv")
    # the same configuration again (seeds in another order): replaces it, same numbers
    again = run_experiment(_EXP, [1, 0], out=tmp_path, workers=1, progress_bar=False)
    assert again["records"] == folder / "records.csv"
    assert _snapshot(tmp_path) != before
    key = "{0[method]} {0[seed]} {0[iteration]}".format
    assert sorted(_rows(folder / "records.csv"), key=key) == sorted(first, key=key)
    _consistent(folder)
    _no_scratch(tmp_path)


def test_another_configuration_under_the_same_name_is_refused(tmp_path: Path) -> None:
    """Only the quick flag, seeds, labels and budget were compared: a run with another
    noise or another method parameter silently replaced the folder (the audit changed
    noise_std 20 -> 5 and PI's xi 0.5 -> 0.01 without overwrite)."""
    from dataclasses import replace

    run_experiment(_EXP, [0], quick=True, out=tmp_path, workers=1, progress_bar=False)
    before = _snapshot(tmp_path)
    noisy = replace(_EXP, noise_std=5.0)
    with pytest.raises(StoreError, match=r"^out: .*noise_std 20\.0 there, 5\.0 here"):
        run_experiment(noisy, [0], quick=True, out=tmp_path, workers=1, progress_bar=False)
    epd = replace(_EXP.methods[1], params={"kappa": 0.05})
    other = replace(_EXP, methods=(_EXP.methods[0], epd))
    with pytest.raises(StoreError, match=r"the settings of methods \['EPD'\] differ"):
        run_experiment(other, [0], quick=True, out=tmp_path, workers=1, progress_bar=False)
    assert _snapshot(tmp_path) == before
    # a stored config without a field (another version's) is not known to differ in it
    summary = tmp_path / "audit" / "summary.json"
    doc = json.loads(summary.read_text())
    del doc["config"]["noise_std"]
    summary.write_text(json.dumps(doc))
    run_experiment(noisy, [0], quick=True, out=tmp_path, workers=1, progress_bar=False)
    assert json.loads(summary.read_text())["config"]["noise_std"] == 5.0


def test_overwrite_replaces_the_whole_folder_with_the_new_run(tmp_path: Path) -> None:
    run_experiment(_EXP, [0, 1, 2], out=tmp_path, workers=1, progress_bar=False)
    folder = tmp_path / "audit"
    (folder / "stale_note.txt").write_text("from before")
    res = run_experiment(
        _EXP, [1], quick=True, out=tmp_path, workers=1, progress_bar=False, overwrite=True
    )
    assert _consistent(folder) == {("vanilla", 1), ("epd", 1)}  # no old seeds' CSVs left
    assert not (folder / "stale_note.txt").exists()
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["quick"] is True and summary["seeds"] == [1]
    assert summary["budget"] == {"iterations": 1, "samples": 4}
    assert res["summary"]["EPD"]["final_true_reward"]["n"] == 1
    assert len(_rows(folder / "records.csv")) == 2  # one quick iteration per run
    _no_scratch(tmp_path)
    with pytest.raises(ConfigurationError, match="overwrite: expected True or False"):
        run_experiment(_EXP, [1], quick=True, out=tmp_path, workers=1, overwrite="yes")  # type: ignore[arg-type]


def test_a_failing_or_interrupted_run_leaves_the_previous_folder_as_it_was(
    tmp_path: Path,
) -> None:
    with mock.patch.object(runner, "run_method", _fake_run()):
        run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False)
    before = _snapshot(tmp_path)
    for error in (KeyboardInterrupt(), RuntimeError("boom")):
        calls: list[Any] = []

        def dies_on_the_third(
            *args: Any, _error: BaseException = error, _calls: list[Any] = calls
        ) -> RunResult:
            _calls.append(args[1:3])
            if len(_calls) == 3:
                raise _error
            return _fake_run(shift=0.5)(*args)  # new numbers: not under tmp_path/audit

        with (
            mock.patch.object(runner, "run_method", dies_on_the_third),
            pytest.raises(type(error)) as info,
        ):
            run_experiment(_EXP, [0, 1], out=tmp_path, workers=1, progress_bar=False)
        assert len(calls) == 3
        # the previous folder as it was; the two finished runs kept in the scratch folder
        now = _snapshot(tmp_path)
        assert {k: v for k, v in now.items() if not k.startswith(".audit.tmp-")} == before
        kept = sorted(k.split("/", 1)[1] for k in now if k.startswith(".audit.tmp-"))
        assert kept == [
            ".lock",  # released: a resume may remove the folder once it has used it
            "audit/.resume/vanilla_seed0.json",
            "audit/.resume/vanilla_seed1.json",
            "audit/runs/vanilla_seed0.csv",
            "audit/runs/vanilla_seed1.csv",
        ]
        (scratch,) = tmp_path.glob(".audit.tmp-*")
        note = f"the 2 runs that finished are kept in {str(scratch / 'audit' / 'runs')!r}"
        assert note in info.value.__notes__[-1]
        if isinstance(error, RuntimeError):
            assert info.value.__notes__[0] == "in run 'EPD' seed 0"
        shutil.rmtree(scratch)


def test_a_scratch_folder_a_killed_run_left_is_named_and_kept(tmp_path: Path) -> None:
    """A SIGKILL leaves ``.NAME.tmp-*`` behind (no handler runs): the next run names it
    in a warning and leaves it and its CSVs alone; another experiment's is not named."""
    left = tmp_path / ".audit.tmp-killed" / "audit" / "runs"
    left.mkdir(parents=True)
    (left / "vanilla_seed0.csv").write_text("kept\n")
    (tmp_path / ".other.tmp-x").mkdir()
    with (
        mock.patch.object(runner, "run_method", _fake_run()),
        pytest.warns(
            RuntimeWarning, match=r"1 scratch folder\(s\) of an earlier run of 'audit'"
        ) as got,
    ):
        run_experiment(_EXP, [0], out=tmp_path, workers=1, progress_bar=False)
    (message,) = [str(w.message) for w in got if "scratch" in str(w.message)]
    assert ".audit.tmp-killed" in message and ".other" not in message
    assert (left / "vanilla_seed0.csv").read_text() == "kept\n"
    _consistent(tmp_path / "audit")
    with warnings.catch_warnings():  # once removed, the next run says nothing
        warnings.simplefilter("error")
        shutil.rmtree(tmp_path / ".audit.tmp-killed")
        with mock.patch.object(runner, "run_method", _fake_run()):
            run_experiment(_EXP, [0], out=tmp_path, workers=1, progress_bar=False)


def test_a_transfer_runs_store_path_is_the_final_folders(tmp_path: Path) -> None:
    def transfer_like(exp: Any, method: Any, seed: int, quick: bool, out: str) -> RunResult:
        result = _fake_run()(exp, method, seed, quick, out)
        db = Path(out) / exp.name / "stores" / f"{method_slug(method.label)}_seed{seed}.db"
        db.parent.mkdir(parents=True, exist_ok=True)
        db.write_bytes(b"db")
        result.extra = {"box_ratings": 3, "store": str(db)}
        return result

    with mock.patch.object(runner, "run_method", transfer_like):
        run_experiment(_EXP, [0], out=tmp_path, workers=1, progress_bar=False)
    extra = json.loads((tmp_path / "audit" / "summary.json").read_text())["extra"]
    assert extra["EPD/seed0"] == {
        "box_ratings": 3,
        "store": str(tmp_path / "audit/stores/epd_seed0.db"),
    }
    assert Path(extra["EPD/seed0"]["store"]).read_bytes() == b"db"


def test_cli_quick_into_full_results_is_refused_unless_overwrite(tmp_path: Path) -> None:
    shutil.copytree(REPO / "results" / "fig6_sparse", tmp_path / "fig6_sparse")
    before = _snapshot(tmp_path)
    code, _, err = _call(["reproduce", "fig6_sparse", "--quick", "--out", str(tmp_path)])
    assert code == 2
    assert err.startswith("arl: error: --out: ") and "quick=False there, quick=True here" in err
    assert "seeds [0, 1, 2, 3, 4, 5, 6, 7, 8, 9] there, [0] here" in err
    assert "--overwrite to replace it" in err
    code, _, err = _call(["reproduce", "--all", "--quick", "--out", str(tmp_path), "--no-progress"])
    assert code == 2 and "fig6_sparse" in err  # --all: refused before its first experiment
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig6_sparse"]
    assert _snapshot(tmp_path) == before
    argv = ["reproduce", "fig6_sparse", "--quick", "--out", str(tmp_path), "--workers", "1"]
    code, out, err = _call([*argv, "--no-progress", "--overwrite"])
    assert code == 0, err
    folder = tmp_path / "fig6_sparse"
    assert _consistent(folder) == {("pi_sparse", 0), ("pi_not_sparse", 0)}
    assert json.loads((folder / "summary.json").read_text())["quick"] is True
    assert not (folder / "stores").exists() and (folder / "fig6_sparse.png").is_file()
    # the same quick run again needs no --overwrite
    code, _, err = _call([*argv, "--no-progress"])
    assert code == 0, err
    _no_scratch(tmp_path)


def test_cli_into_a_fresh_folder_works_as_before(tmp_path: Path) -> None:
    out = tmp_path / "fresh" / "deeper"
    code, printed, err = _call(
        ["reproduce", "fig6_sparse", "--quick", "--out", str(out), "--workers", "1"]
        + ["--no-progress"]
    )
    assert code == 0, err
    assert f"wrote {out / 'fig6_sparse' / 'records.csv'} and" in printed
    assert sorted(p.name for p in out.iterdir()) == ["fig6_sparse"]
    _consistent(out / "fig6_sparse")


# ------------------------------------------------------------------ 2. fail fast
class _ThreadPool(ThreadPoolExecutor):
    """``ProcessPoolExecutor`` stand-in whose runs share this process (so that a test
    can see how many ran)."""

    def __init__(self, max_workers: int, mp_context: Any = None) -> None:
        super().__init__(max_workers=max_workers)


def test_a_failing_run_is_raised_at_once_and_the_queued_runs_cancelled(tmp_path: Path) -> None:
    release = threading.Event()
    started: list[tuple[str, int]] = []

    def run(exp: Any, method: Any, seed: int, quick: bool, out: str) -> RunResult:
        started.append((method.label, seed))
        if (method.label, seed) == ("vanilla", 0):
            raise RuntimeError("fails at once")
        release.wait(timeout=30)  # the others are slow (and write nothing)
        return RunResult(method.label, seed, [], 30.0)

    t0 = time.perf_counter()
    with (
        mock.patch.object(runner, "ProcessPoolExecutor", _ThreadPool),
        mock.patch.object(runner, "run_method", run),
        pytest.raises(RuntimeError, match="fails at once") as info,
    ):
        # jobs: vanilla 0..3, then EPD 0..3; two workers
        run_experiment(_EXP, [0, 1, 2, 3], out=tmp_path, workers=2, progress_bar=False)
    waited = time.perf_counter() - t0
    left = list(tmp_path.iterdir())
    release.set()
    assert waited < 15, waited  # not after the slow runs (30 s each)
    assert left == []  # nothing written, no scratch folder left
    assert info.value.__notes__ == ["in run 'vanilla' seed 0"]
    time.sleep(0.5)  # the two running runs end; the queued ones were cancelled
    assert set(started) <= {("vanilla", 0), ("vanilla", 1), ("vanilla", 2)}


def test_parallel_results_keep_the_job_order_when_runs_end_out_of_order(tmp_path: Path) -> None:
    fake = _fake_run()

    def run(exp: Any, method: Any, seed: int, quick: bool, out: str) -> RunResult:
        time.sleep(0.3 if seed == 0 else 0.0)  # seed 0 ends last
        return fake(exp, method, seed, quick, out)

    with (
        mock.patch.object(runner, "ProcessPoolExecutor", _ThreadPool),
        mock.patch.object(runner, "run_method", run),
    ):
        res = run_experiment(_EXP, [0, 1, 2], out=tmp_path, workers=2, progress_bar=False)
    order = [(r["method"], int(r["seed"])) for r in _rows(res["records"])][::3]
    assert order == [(m.label, s) for m in _EXP.methods for s in (0, 1, 2)]


def test_a_failing_run_in_a_worker_process_is_raised_naming_it(tmp_path: Path) -> None:
    """Real spawned workers: IRL on five-link fails at once in its run (the task has no
    via points); the error names the run, the EPD runs are cancelled or ended."""
    bad = Method("IRL", learner="irl", acquisition="none", task="five_link")
    exp = Experiment("late", "t", "via1", (bad, Method("EPD", params={"kappa": 0.02})))
    with pytest.raises(AttributeError, match="n_via_points") as info:
        run_experiment(exp, [0, 1, 2], quick=True, out=tmp_path, workers=2, progress_bar=False)
    # each IRL run fails at once: the first of them to end is the one raised
    assert info.value.__notes__ in (["in run 'IRL' seed 0"], ["in run 'IRL' seed 1"])
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ 3./4. options
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"learner": "bo", "options": {"n_init": 0}}, r"options\['n_init'\]: expected an int >= 1"),
        ({"learner": "bo", "options": {"n_init": 2.0}}, r"options\['n_init'\]: .* got 2\.0"),
        ({"learner": "bo", "options": {"n_init": True}}, r"options\['n_init'\]: .* got True"),
        ({"learner": "bo", "options": {"n_candidates": 0}}, r"options\['n_candidates'\]"),
        ({"learner": "bo", "options": {"local_std": 0.0}}, r"options\['local_std'\]: .* > 0"),
        ({"learner": "bo", "options": {"local_std": float("inf")}}, r"options\['local_std'\]"),
        ({"learner": "bo", "options": {"local_std": "0.3"}}, r"options\['local_std'\]"),
        ({"learner": "bo", "max_queries": 0}, r"max_queries: expected an int >= 1, got 0"),
        ({"learner": "bo", "max_queries": -3}, r"max_queries: expected an int >= 1, got -3"),
        ({"learner": "irl", "max_queries": 0}, r"max_queries: expected an int >= 1, got 0"),
        ({"learner": "irl", "max_queries": 2.5}, r"max_queries: .* got 2\.5"),
        ({"learner": "irl", "params": {"l2": -0.1}}, r"params\['l2'\]: .* >= 0, got -0\.1"),
        ({"learner": "irl", "params": {"l2": float("nan")}}, r"params\['l2'\]"),
        ({"learner": "hireps", "options": {"n_options": 0}}, r"options\['n_options'\]: .* got 0"),
        ({"learner": "hireps", "options": {"n_options": 2.5}}, r"options\['n_options'\]"),
        ({"learner": "sb3", "options": {"batch_size": 0}}, r"options\['batch_size'\]"),
        ({"learner": "sb3", "options": {"batch_size": 64.0}}, r"options\['batch_size'\]"),
        ({"learner": "sb3", "options": {"log_std_init": float("nan")}}, r"options\['log_std_"),
        ({"learner": "sb3", "options": {"log_std_init": False}}, r"options\['log_std_init'\]"),
    ],
)
def test_learner_options_are_checked_when_the_method_is_made(
    kwargs: dict[str, Any], match: str
) -> None:
    fixed = {"bo": "pi", "irl": "none"}.get(kwargs["learner"], "epd")
    with pytest.raises(ValueRangeError, match=match + r".*\(method 'm'\)"):
        Method("m", acquisition=fixed, **kwargs)


def test_good_learner_options_are_kept_as_given() -> None:
    bo = Method(
        "m",
        learner="bo",
        acquisition="pi",
        max_queries=np.int64(7),
        options={"n_init": np.int64(2), "n_candidates": 30, "local_std": np.float32(0.5)},
    )
    assert bo.max_queries == 7 and bo.options["n_init"] == 2
    assert Method("m", learner="irl", acquisition="none", params={"l2": 0}).params["l2"] == 0
    assert Method("m", learner="hireps", options={"n_options": 3}).options["n_options"] == 3
    sb3 = Method("m", learner="sb3", options={"batch_size": 50, "log_std_init": -2})
    assert sb3.options["log_std_init"] == -2
    for learner, fixed in (("bo", "pi"), ("irl", "none")):
        assert Method("m", learner=learner, acquisition=fixed).max_queries is None


def test_the_baselines_default_budget_is_for_none_only() -> None:
    from arl_wrappers.experiments.bo import run_bo
    from arl_wrappers.experiments.irl import run_irl

    exp = Experiment("x", "t", "via1", (Method("m"),), quick_iterations=1, quick_samples=4)
    bo = Method("BO", learner="bo", acquisition="pi", options={"n_candidates": 4, "n_init": 7})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # BoTorch's input-scaling warnings
        recs = run_bo(TASKS["via1"], exp, bo, 0, quick=True)
    assert [r["total_queries"] for r in recs] == [7, 8]  # None: 50, --quick: at most 8
    irl = Method("IRL", learner="irl", acquisition="none")
    assert run_irl(TASKS["via1"], exp, irl, 0, quick=True)[-1]["total_queries"] == 10
    irl3 = Method("IRL", learner="irl", acquisition="none", max_queries=3)
    assert run_irl(TASKS["via1"], exp, irl3, 0, quick=True)[-1]["total_queries"] == 3
    for budget in (0, -1):  # a method that skipped Method's checks: refused, not "50"
        fake = types.SimpleNamespace(label="BO", options={}, max_queries=budget, params={})
        with pytest.raises(
            ValueRangeError, match=f"max_queries: expected an int >= 1, got {budget}"
        ):
            run_bo(TASKS["via1"], exp, fake, 0, quick=True)
        with pytest.raises(ValueRangeError, match="max_queries: expected an int >= 1"):
            run_irl(TASKS["via1"], exp, fake, 0, quick=True)


# ------------------------------------------------------------------ 5. digest
def test_code_sha256_is_the_digest_at_the_start_and_a_change_is_warned(tmp_path: Path) -> None:
    events: list[str] = []
    digests = iter(["a" * 64, "b" * 64, "c" * 64, "c" * 64])

    def digest() -> str:
        value = next(digests)
        events.append(f"digest {value[0]}")
        return value

    fake = _fake_run()

    def run(*args: Any) -> RunResult:
        events.append("run")
        return fake(*args)

    with (
        mock.patch.object(runner, "code_digest", digest),
        mock.patch.object(runner, "run_method", run),
    ):
        with pytest.warns(RuntimeWarning, match=f"digest {'a' * 64} at the start, {'b' * 64}"):
            run_experiment(_EXP, [0], out=tmp_path, workers=1, progress_bar=False)
        changed = json.loads((tmp_path / "audit" / "summary.json").read_text())
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            run_experiment(_EXP, [0], out=tmp_path, workers=1, progress_bar=False)
        same = json.loads((tmp_path / "audit" / "summary.json").read_text())
    assert events[:4] == ["digest a", "run", "run", "digest b"]  # taken before the first run
    assert changed["code_sha256"] == "a" * 64 and changed["code_sha256_end"] == "b" * 64
    assert same["code_sha256"] == "c" * 64 and "code_sha256_end" not in same
    assert list(same) == [
        "experiment",
        "title",
        "quick",
        "seeds",
        "budget",
        "wall_s",
        "methods",
        "extra",
        "config",
        "code_sha256",
    ]


# ------------------------------------------------------------------ 6. wall_s
def test_transfer_curves_get_their_own_runs_wall_time() -> None:
    def rec(label: str) -> dict[str, Any]:
        return {"method": label, "seed": 0, "true_reward": 1.0, "total_queries": 0}

    results = [
        RunResult("T", 0, [rec("T box"), rec("T pestle")], 10.0),
        RunResult("T (priors)", 0, [rec("T (priors) box"), rec("T (priors) pestle")], 99.0),
        RunResult("T", 1, [rec("T box"), rec("T pestle")], 12.0),
    ]
    s = runner.summarize(EXPERIMENTS["grasp_paper"], results)
    assert s["T box"]["wall_s"] == s["T pestle"]["wall_s"]
    assert s["T box"]["wall_s"]["mean"] == 11.0 and s["T box"]["wall_s"]["n"] == 2
    assert s["T (priors) box"]["wall_s"] == {"mean": 99.0, "std": 0.0, "n": 1}
    assert s["T (priors) pestle"]["wall_s"]["mean"] == 99.0


# ------------------------------------------------------------------ 7. no NAME
@pytest.mark.parametrize(
    "flags",
    [["--quick"], ["--seeds", "3"], ["--out", "x"], ["--no-progress"], ["--overwrite"]],
)
def test_reproduce_with_run_flags_but_no_name_exits_2(flags: list[str], tmp_path: Path) -> None:
    with mock.patch.object(runner, "run_experiment") as run:
        code, printed, err = _call(["reproduce", *flags])
    assert code == 2 and printed == "" and not run.called
    assert err.startswith("arl: error: name: give NAME or --all; see --list")
    assert flags[0] in err


def test_bare_reproduce_still_lists_the_experiments() -> None:
    code, printed, _ = _call(["reproduce"])
    assert code == 0
    assert [line.split("\t")[0] for line in printed.splitlines()] == list(EXPERIMENTS)


# ------------------------------------------------------------------ 8. threads
@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def test_the_callers_threads_and_environment_are_left_as_they_were(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with _torch_threads(2):
        one = run_experiment(_EXP, [0, 1], out=tmp_path / "w1", workers=1, progress_bar=False)
        assert torch.get_num_threads() == 2
        two = run_experiment(_EXP, [0, 1], out=tmp_path / "w2", workers=2, progress_bar=False)
        assert torch.get_num_threads() == 2
    assert "OMP_NUM_THREADS" not in os.environ
    # the runs computed the same numbers in the caller's process and in the workers
    assert _rows(one["records"]) == _rows(two["records"])
    # the workers start with one BLAS thread whatever the caller set; its value is kept
    seen: list[str | None] = []

    class _Recording(_ThreadPool):
        def submit(self, *args: Any, **kwargs: Any) -> Any:
            seen.append(os.environ.get("OMP_NUM_THREADS"))
            return super().submit(*args, **kwargs)

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    with mock.patch.object(runner, "ProcessPoolExecutor", _Recording):
        run_experiment(_EXP, [0], out=tmp_path / "w3", workers=2, progress_bar=False)
    assert seen == ["1", "1"] and os.environ["OMP_NUM_THREADS"] == "3"
