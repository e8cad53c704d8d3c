"""The experiment runner: ``arl reproduce --all --quick`` (every paper experiment's
quick path, run once per module and checked per experiment), the CLI, the IRL and BO
baselines' pieces; full-budget runs are ``@pytest.mark.slow``."""

from __future__ import annotations

import contextlib
import io
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from arl_wrappers import Episode
from arl_wrappers.cli import main
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.experiments import (
    EXPERIMENTS,
    RECORD_KEYS,
    Method,
    read_records,
    run_experiment,
)
from arl_wrappers.experiments.irl import MaxEntIRL, outcome_features
from arl_wrappers.experiments.runner import code_digest, make_oracle
from arl_wrappers.oracle import (
    BiasedRater,
    MistakeRater,
    NoisyOracle,
    QuantizedRater,
    SkippingRater,
)
from arl_wrappers.plots import resample_by_queries

#: Sane ranges of the true reward of each task.
_RANGES = {
    "five_link": (0.0, 1000.0),
    "via1": (0.0, 1000.0),
    "via1_squared": (0.0, 1000.0),
    "via2": (0.0, 1000.0),
    "pendulum": (-500.0, 0.0),
    "grasp_box": (-1000.0, 1000.0),
}


def _by_run(rows: list[dict]) -> dict[tuple[str, int], list[dict]]:
    runs: dict[tuple[str, int], list[dict]] = {}
    for r in rows:
        runs.setdefault((r["method"], int(r["seed"])), []).append(r)
    return runs


@pytest.fixture(scope="module")
def quick_all(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, float]:
    """``arl reproduce --all --quick`` (1 seed, 1 worker) once for the module:
    ``(results root, printed output, wall seconds)``."""
    out = tmp_path_factory.mktemp("quick_all")
    buf = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        rc = main(
            ["reproduce", "--all", "--quick", "--out", str(out), "--workers", "1", "--no-progress"]
        )
    wall = time.perf_counter() - t0
    assert rc == 0
    return out, buf.getvalue(), wall


def test_reproduce_all_quick_writes_every_experiment(quick_all: tuple[Path, str, float]) -> None:
    """Every experiment's figure, records, per-run CSVs and summary exist; the CSVs hold
    one row per iteration of every (method, seed) with finite true rewards."""
    out, printed, wall = quick_all
    print(f"arl reproduce --all --quick: {wall:.0f} s")  # shown with pytest -s
    assert f"{len(EXPERIMENTS)} experiments in" in printed
    for name, exp in EXPERIMENTS.items():
        folder = out / name
        assert (folder / f"{name}.png").stat().st_size > 5_000, name
        assert (folder / "summary.json").is_file(), name
        rows = read_records(folder / "records.csv")
        iterations, _ = exp.budget(quick=True)
        for (label, _), run in _by_run(rows).items():
            if "BO" in label:  # direct BO: a row after its 5 initial queries, then one per query
                method = next(m for m in exp.methods if label.startswith(m.label))
                budget = min(method.max_queries or 50, 8)  # --quick caps BO at 8 queries
                assert [r["total_queries"] for r in run] == list(range(5, budget + 1)), label
            else:
                assert len(run) == iterations, (name, label)
            assert all(math.isfinite(r["true_reward"]) for r in run), (name, label)
        assert len(list((folder / "runs").glob("*.csv"))) == len(exp.methods), name
        assert f"== {name}:" in printed


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_quick_experiment(name: str, quick_all: tuple[Path, str, float]) -> None:
    """The ``--quick`` output of one experiment (from the ``--all`` run): header, one
    curve per method, episode counts, monotone cumulative queries, reward ranges."""
    out, _, _ = quick_all
    exp = EXPERIMENTS[name]
    folder = out / name
    assert (folder / f"{name}.png").stat().st_size > 5_000
    rows = read_records(folder / "records.csv")
    with (folder / "records.csv").open() as fh:
        header = fh.readline().strip().split(",")
    assert header[: len(RECORD_KEYS)] == list(RECORD_KEYS)
    runs = _by_run(rows)
    iterations, samples = exp.budget(quick=True)
    labels = {r["method"] for r in rows}
    for m in exp.methods:
        assert any(label.startswith(m.label) for label in labels), m.label
    lo, hi = _RANGES[exp.task]
    for (label, _), run in runs.items():
        if "BO" not in label:
            assert len(run) == iterations, label
            assert [r["episodes"] for r in run] == [samples * (i + 1) for i in range(iterations)]
        q = np.array([r["total_queries"] for r in run])
        assert np.all(np.diff(q) >= 0), f"{label}: cumulative queries must not decrease"
        rewards = np.array([r["true_reward"] for r in run])
        assert np.all((rewards >= lo) & (rewards <= hi)), (label, rewards)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["quick"] is True and summary["seeds"] == [0]
    assert summary["code_sha256"] == code_digest()
    for s in summary["methods"].values():
        assert s["best_true_reward"]["mean"] >= s["final_true_reward"]["mean"]
    per_run = list((folder / "runs").glob("*.csv"))
    assert len(per_run) == len(exp.methods)


def test_vanilla_rates_every_sample_and_models_record_gp(
    quick_all: tuple[Path, str, float],
) -> None:
    exp = EXPERIMENTS["fig4_acquisition"]
    runs = _by_run(read_records(quick_all[0] / exp.name / "records.csv"))
    _, samples = exp.budget(quick=True)
    vanilla = runs[("vanilla REPS", 0)]
    assert [r["total_queries"] for r in vanilla] == [samples * (i + 1) for i in range(3)]
    pi = runs[("PI", 0)]
    assert pi[-1]["total_queries"] < vanilla[-1]["total_queries"]
    rated = [r for r in pi if r["total_queries"]]
    assert rated and all(r["noise"] > 0 and r["outputscale"] > 0 for r in rated)
    assert all(len(r["lengthscale"].split()) == 5 for r in rated)


def test_transfer_asks_no_pestle_queries(quick_all: tuple[Path, str, float]) -> None:
    exp = EXPERIMENTS["grasp_transfer"]
    runs = _by_run(read_records(quick_all[0] / exp.name / "records.csv"))
    box = runs[("EPD box", 0)]
    assert box[-1]["total_queries"] >= 1
    for target in ("EPD pestle", "EPD pestle, failing start"):
        pestle = runs[(target, 0)]
        assert len(pestle) == exp.quick_iterations
        assert all(r["total_queries"] == 0 for r in pestle)
        assert all(r["transferred_ratings"] == box[-1]["total_queries"] for r in pestle)
        assert {r["grade"] for r in box + pestle} <= {-1.0, 0.0, 1.0}
    for naive in ("naive reward (box)", "naive reward (pestle, failing start)"):
        assert all(r["total_queries"] == 0 for r in runs[(naive, 0)])


def test_pestle_failing_start_is_the_failing_preshape() -> None:
    """The transfer's hard pestle start: the search mean is the failing preshape
    repeated per finger, with the env's exploration std, and its grasp fails."""
    from arl_envs.grasping import EXPLORATION_SIGMA, GraspPestleEnv, grade
    from arl_wrappers.experiments.runner import PESTLE_FAILING_PRESHAPE, TASKS

    mean, std = TASKS["grasp_pestle_failing"].init(15)
    np.testing.assert_array_equal(mean, np.tile(PESTLE_FAILING_PRESHAPE, 5))
    assert std == EXPLORATION_SIGMA
    standard, _ = TASKS["grasp_pestle"].init(15)
    env = GraspPestleEnv()
    env.reset(seed=0)
    out = env.rollout_batch(np.stack([mean, standard]))
    assert [grade(r) for r in out["results"]] == [-1, 1]


def test_fig7_raters_use_the_imperfect_rater_models(quick_all: tuple[Path, str, float]) -> None:
    """The Fig. 7 substitute: one curve per rater kind; the skipping rater's skips and
    the raters' names reach the records / the oracle objects."""
    exp = EXPERIMENTS["fig7_raters"]
    runs = _by_run(read_records(quick_all[0] / exp.name / "records.csv"))
    kinds = [m.options.get("rater", {"kind": "noisy"})["kind"] for m in exp.methods]
    assert kinds == ["noisy", "skip", "mistake", "quantised", "biased"]
    assert all(r.get("skipped") is not None for r in runs[("EPD skip rater", 0)])
    assert all(r.get("skipped") is None for r in runs[("EPD noisy oracle", 0)])
    expected = {
        "noisy": NoisyOracle,
        "skip": SkippingRater,
        "mistake": MistakeRater,
        "quantised": QuantizedRater,
        "biased": BiasedRater,
    }
    for m, kind in zip(exp.methods, kinds, strict=True):
        oracle = make_oracle(m, exp, lambda ep: 500.0, seed=0)
        assert type(oracle) is expected[kind], kind
        assert oracle.noise_std == exp.noise_std
    quantised = make_oracle(exp.methods[3], exp, lambda ep: 537.0, seed=0)
    assert quantised.rate(Episode(outcome=np.zeros(5))) in {500.0, 600.0}
    with pytest.raises(ConfigurationError, match="rater"):
        make_oracle(Method("x", options={"rater": {"kind": "angry"}}), exp, float, seed=0)


def test_parallel_spawn_workers(tmp_path: Path) -> None:
    exp = EXPERIMENTS["fig6_sparse"]
    res = run_experiment(exp, [0, 1], quick=True, out=tmp_path, workers=2, progress_bar=False)
    runs = _by_run(read_records(res["records"]))
    assert set(runs) == {(m.label, s) for m in exp.methods for s in (0, 1)}
    # seeds differ
    a, b = runs[("PI sparse", 0)], runs[("PI sparse", 1)]
    assert a[-1]["true_reward"] != b[-1]["true_reward"]
    assert res["summary"]["PI sparse"]["final_true_reward"]["n"] == 2


def test_cli_reproduce(
    quick_all: tuple[Path, str, float], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["reproduce", "--list"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in EXPERIMENTS)
    printed = quick_all[1]
    assert "PI lambda=10: final true reward" in printed
    assert "EPD biased rater: final true reward" in printed
    assert main(["reproduce", "no_such_experiment", "--quick"]) != 0
    assert main(["reproduce", "fig5_threshold", "--all", "--quick"]) == 2
    assert "not both" in capsys.readouterr().err


def test_maxent_irl_prefers_demonstrated_outcomes() -> None:
    from arl_wrappers.policy_search import GaussianPolicy

    rng = np.random.default_rng(0)
    base = GaussianPolicy(np.zeros(2), np.eye(2), diagonal=True)
    omegas = rng.standard_normal((400, 2))
    demos = 0.05 * rng.standard_normal((10, 2))
    irl = MaxEntIRL(demos, demos, base, l2=1e-3)
    irl.bg_omegas, irl.bg_outcomes, irl.policies = [omegas], [omegas], [base]
    irl.fit()
    near, far = irl.reward(np.array([[0.0, 0.0], [1.0, -1.0]]))
    assert near > far
    assert outcome_features(np.ones((3, 2))).shape == (3, 4)


def test_code_digest_tracks_the_library_sources(tmp_path: Path) -> None:
    """The digest covers library and env sources, not the CLI; any edit changes it."""
    for rel in ("arl_wrappers/learner.py", "arl_wrappers/cli.py", "envs/arl_envs/task.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x = 1\n")
    base = code_digest(tmp_path)
    (tmp_path / "arl_wrappers/cli.py").write_text("x = 2\n")
    assert code_digest(tmp_path) == base
    (tmp_path / "envs/arl_envs/task.py").write_text("x = 2\n")
    assert code_digest(tmp_path) != base
    assert len(code_digest()) == 64


def test_resample_by_queries() -> None:
    run = [
        {"total_queries": 0, "true_reward": 1.0},
        {"total_queries": 3, "true_reward": 2.0},
        {"total_queries": 5, "true_reward": 4.0},
    ]
    np.testing.assert_allclose(resample_by_queries(run, [0, 2, 3, 4, 5, 9]), [1, 1, 2, 2, 4, 4])


@pytest.mark.slow
def test_full_fig10_one_seed(tmp_path: Path) -> None:
    """Full budget (40 x 50 rollouts): EPD and PI both learn the five-link task."""
    res = run_experiment(
        EXPERIMENTS["fig10_epd_vs_pi"], 1, out=tmp_path, workers=2, progress_bar=False
    )
    for label in ("EPD kappa=0.02", "PI lambda=1.1"):
        s = res["summary"][label]
        assert s["final_true_reward"]["mean"] > 900.0, label
        assert 5 <= s["total_queries"]["mean"] <= 400, label


@pytest.mark.slow
def test_full_table2_via1_one_seed(tmp_path: Path) -> None:
    """Full budget Table 2 (1 via point): ARL and IRL reach high true reward."""
    res = run_experiment(EXPERIMENTS["table2_via1"], 1, out=tmp_path, workers=2)
    assert res["summary"]["ARL 20 UI"]["final_true_reward"]["mean"] > 950.0
    assert res["summary"]["ARL 20 UI"]["total_queries"]["mean"] <= 20
    assert res["summary"]["IRL 20 UI"]["final_true_reward"]["mean"] > 900.0


def test_sb3_runs_need_a_step_env() -> None:
    """The SB3 runs take the step-based env from the task's ``step_env_id`` hook; a
    task without one is refused, naming the task, before anything is built."""
    import gymnasium as gym

    import arl_envs  # noqa: F401 - registers the arl/ env ids
    from arl_wrappers.experiments.paper import get_experiment
    from arl_wrappers.experiments.runner import TASKS
    from arl_wrappers.experiments.training import train_sb3

    assert TASKS["via1"].step_env_id == "arl/ViaPoint1-v0"
    assert TASKS["via2"].step_env_id == "arl/ViaPoint2-v0"
    for name in ("via1", "via2"):
        env = gym.make(TASKS[name].step_env_id)
        assert env.unwrapped.spec.id == TASKS[name].step_env_id
        env.close()
    assert all(TASKS[n].step_env_id is None for n in ("five_link", "pendulum", "grasp_box"))
    exp = get_experiment("fig9_sb3")
    method = next(m for m in exp.methods if m.learner == "sb3")
    with pytest.raises(ConfigurationError, match="task: 'five_link' has no step-based env"):
        train_sb3(TASKS["five_link"], exp, method, seed=0, quick=True)


def test_method_refuses_options_its_learner_does_not_read() -> None:
    with pytest.raises(ConfigurationError, match=r"options: \['hyperprior'\].*'reps' learner"):
        Method("typo", options={"hyperprior": {}})
    with pytest.raises(ConfigurationError, match=r"options: \['n_options'\].*'bo'"):
        Method("bo", learner="bo", options={"n_options": 3})
    with pytest.raises(ConfigurationError, match=r"options: \['pair'\].*give 'query'"):
        Method("pairs", options={"pair": {"kind": "epd"}})
    with pytest.raises(ConfigurationError, match="options: expected a mapping"):
        Method("list", options=[("ard", False)])  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="learner: expected one of"):
        Method("ppo", learner="ppo")
    with pytest.raises(ConfigurationError, match=r"params: \['xi'\].*'bo' learner"):
        Method("bo", learner="bo", params={"xi": 0.5})
    with pytest.raises(ConfigurationError, match=r"params: \['kappa'\].*reads \['l2'\]"):
        Method("irl", learner="irl", acquisition="none", params={"kappa": 0.1})
    # every bundled experiment's methods pass (they are built at import)
    assert sum(len(e.methods) for e in EXPERIMENTS.values()) > 100


def test_rating_methods_keep_their_per_iteration_cap(tmp_path: Path) -> None:
    from dataclasses import replace

    from arl_wrappers.experiments import Experiment

    asks = Method("asks", acquisition="epd", params={"kappa": 0.0, "n_samples": 4})
    capped = replace(asks, label="capped", options={"max_queries_per_iteration": 2})
    exp = Experiment("cap", "cap", "five_link", (asks, capped), quick_iterations=2)
    res = run_experiment(exp, [0], quick=True, out=tmp_path, workers=1, progress_bar=False)
    runs = _by_run(read_records(res["records"]))
    free = [r["queries"] for r in runs[("asks", 0)]]
    kept = [r["queries"] for r in runs[("capped", 0)]]
    # the first iteration asks one rating (no model yet); later, uncapped κ = 0 asks
    # more than the cap
    assert free[0] == kept[0] == 1 and min(free[1:]) > 2
    assert kept[1:] == [2] * (len(kept) - 1)


def test_run_experiment_refuses_a_bad_acquisition_parameter_before_any_run(
    tmp_path: Path,
) -> None:
    from arl_wrappers.experiments import Experiment

    good = Method("good", acquisition="epd", params={"kappa": 0.02})
    typo = Method("typo", acquisition="epd", params={"kapa": 0.02})
    pair = Method("pair", options={"query": "comparison", "pair": {"kind": "epd", "tau": 1}})
    for bad, name in ((typo, r"acquisition: 'epd' takes no \['kapa'\]"), (pair, "pair_acq")):
        exp = Experiment("bad", "bad", "five_link", (good, bad))
        with pytest.raises(ConfigurationError, match=name):
            run_experiment(exp, [0], quick=True, out=tmp_path, workers=1, progress_bar=False)
        assert not (tmp_path / "bad").exists()  # nothing ran, nothing was written
