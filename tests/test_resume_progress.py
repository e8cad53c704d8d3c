"""A run's progress record (``RatingStore.save_progress``): a resumed learner scales
outcomes with every outcome the stopped run observed (rated or not) and continues at
the iteration it stopped in. References: the same run without a stop."""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import arl_wrappers as arl
from arl_wrappers.errors import ConfigurationError, StoreError, ValueRangeError
from arl_wrappers.pair_acquisition import PairEPD
from arl_wrappers.store import RatingStore

HYPERPRIORS = {"lengthscale": (0.0, 0.5), "outputscale": (0.0, 0.5), "noise": (-2.0, 0.5)}
TEST = np.array([[-1.0, 2.0], [0.0, 1.0], [1.0, 1.0], [2.0, 0.0], [-2.0, 3.0]])


def _truth(ep: arl.Episode) -> float:
    """A rating without random state (so nothing but the model can differ on resume)."""
    jitter = (sum(map(ord, ep.episode_id)) % 17) / 17.0 - 0.5
    return float(-10.0 * np.sum((ep.outcome - 1.0) ** 2) + jitter)


class _Rater(arl.NoisyOracle):
    def __init__(self) -> None:
        super().__init__(_truth, 0.0, seed=0, name="det")


def _episodes(it: int, step: bool) -> list[arl.Episode]:
    """Outcomes that drift (so the unrated ones move the scaling statistics)."""
    rng = np.random.default_rng(1000 + it)
    centre = np.array([-2.0, 3.0]) + 0.35 * it
    out = []
    for j in range(10):
        o = centre + 1.5 * rng.normal(0, 1.0 / (1 + 0.2 * it), 2)
        steps = None
        if step:
            steps = o[None, :] / 5 + rng.normal(0, 0.05, (5, 2))
            o = steps.sum(0)
        out.append(arl.Episode(outcome=o, episode_id=f"it{it}-ep{j}", steps=steps))
    return out


def _learner(step: bool, path: Path, resume: bool = False) -> arl.ActiveRewardLearner:
    kw = {"n_restarts": 1, "max_iter": 60, "hyperpriors": HYPERPRIORS}
    model = arl.StepRewardModel(step_dim=2, **kw) if step else arl.GPRewardModel(2, **kw)
    return arl.ActiveRewardLearner(
        model, _Rater(), store=path, resume=resume, max_queries_per_iteration=3
    )


@contextlib.contextmanager
def _fits_counted(cls: type, fits: list[int]) -> Iterator[None]:
    """Within the block, each ``cls.fit`` call appends 1 to ``fits`` (and fits)."""
    real_fit = cls.fit

    def counting_fit(self: object) -> object:
        fits.append(1)
        return real_fit(self)

    mp = pytest.MonkeyPatch()
    mp.setattr(cls, "fit", counting_fit)
    try:
        yield
    finally:
        mp.undo()


def _test_inputs(step: bool):
    return [np.repeat(t[None, :] / 5, 5, axis=0) for t in TEST] if step else TEST


@pytest.mark.parametrize("step", [False, True])
def test_a_resumed_run_equals_the_run_that_never_stopped(tmp_path: Path, step: bool) -> None:
    n, stop = (6, 3) if step else (8, 4)
    whole = _learner(step, tmp_path / "a.db")
    asked_whole = [[q.episode_id for q in whole.update(_episodes(it, step))] for it in range(n)]
    part = _learner(step, tmp_path / "b.db")
    asked = [[q.episode_id for q in part.update(_episodes(it, step))] for it in range(stop)]
    observed = part.model.observation_state()
    part.store.close()

    resumed = _learner(step, tmp_path / "b.db", resume=True)
    assert resumed.iteration == stop
    state = resumed.model.observation_state()
    assert state.keys() == observed.keys()
    for key, value in observed.items():  # bit for bit: the unrated outcomes are in it
        np.testing.assert_array_equal(state[key], value)
    assert resumed.model.n_observed == stop * 10 * (5 if step else 1)
    asked += [[q.episode_id for q in resumed.update(_episodes(it, step))] for it in range(stop, n)]
    assert asked == asked_whole
    test = _test_inputs(step)
    np.testing.assert_allclose(
        resumed.model.mean(test).numpy(), whole.model.mean(test).numpy(), rtol=0, atol=1e-9
    )
    # without the record (a store of an older version) the statistics are the rated
    # outcomes' only: the model differs, which is what the record is for
    part.store.close()
    conn = sqlite3.connect(tmp_path / "b.db")
    with conn:
        conn.execute("DELETE FROM progress")
    conn.close()
    old = _learner(step, tmp_path / "b.db", resume=True)
    assert old.model.n_observed < resumed.model.n_observed
    gap = np.abs(old.model.mean(test).numpy() - resumed.model.mean(test).numpy()).max()
    assert gap > 1.0  # rating units (ratings about -100 ± 90)
    whole.store.close()
    resumed.store.close()
    old.store.close()


def test_iterations_that_asked_nothing_count_after_a_resume(tmp_path: Path) -> None:
    """The next iteration's number follows the iterations begun, not the last answer."""
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2),
        _Rater(),
        acquisition=arl.acquisition.EPD(kappa=0.0),
        store=tmp_path / "s.db",
        max_queries_per_iteration=1,
    )
    learner.update(_episodes(0, False))
    learner.acquisition.kappa = 1e9  # no query passes from here on
    for it in (1, 2, 3):
        assert learner.update(_episodes(it, False)) == []
    assert learner.iteration == 4
    learner.store.close()
    again = arl.ActiveRewardLearner(
        arl.GPRewardModel(2),
        _Rater(),
        acquisition=arl.acquisition.EPD(kappa=0.0),  # asks whatever the model (the
        sparse=False,  # resumed one keeps the fit of one rating: it scores all ~0)
        max_queries_per_iteration=1,
        store=tmp_path / "s.db",
        resume=True,
    )
    assert again.iteration == 4 and again.total_queries == 1
    (q,) = again.update(_episodes(4, False))
    with RatingStore(tmp_path / "s.db") as store:
        assert [r.metadata["iteration"] for r in store.records()] == [0, 4]
        assert store.progress()[0] == 5
    assert q.episode_id.startswith("it4-")


def test_a_progress_record_that_does_not_fit_the_model_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path, run_id="r") as store:
        store.save_progress(2, {"count": 3, "mean": np.zeros(3), "m2": np.ones(3)})
    model = arl.GPRewardModel(2)
    with pytest.raises(ConfigurationError, match=r"^resume: the progress record of run 'r'"):
        arl.ActiveRewardLearner(model, _Rater(), store=path, run_id="r", resume=True)
    assert model.n_observed == 0
    with RatingStore(path, run_id="r") as store:
        store.save_progress(2, {"count": -1, "mean": np.zeros(2), "m2": np.ones(2)})
    with pytest.raises(ConfigurationError, match=r"'count' expected an int >= 0"):
        arl.ActiveRewardLearner(model, _Rater(), store=path, run_id="r", resume=True)


def test_the_store_keeps_one_exact_record_per_run(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    state = {"count": np.asarray(7), "mean": np.array([0.1, 1 / 3]), "m2": np.array([2.0, 1e-300])}
    with RatingStore(path, run_id="a") as store:
        assert store.progress() is None
        store.save_progress(1, {"count": 1, "mean": np.zeros(2), "m2": np.zeros(2)})
        store.save_progress(3, state)
    with RatingStore(path, run_id="b") as store:
        assert store.progress() is None
        iterations, got = store.progress("a")
    assert iterations == 3 and got.keys() == state.keys()
    for key in state:
        assert got[key].dtype == state[key].dtype
        np.testing.assert_array_equal(got[key], state[key])
    with RatingStore(path, run_id="a") as store:
        for bad, match in [
            ((-1, state), "^iterations: expected an int >= 0"),
            ((True, state), "^iterations: expected an int >= 0"),
            ((1, {}), "^state: expected a non-empty mapping"),
            ((1, {"x": np.array([np.nan])}), r"^state\['x'\]: expected finite"),
            ((1, {"x": np.array(["a"])}), r"^state\['x'\]: expected finite int or float"),
            ((1, {"not a name": 1}), "^state: expected identifier keys"),
        ]:
            with pytest.raises(ValueRangeError, match=match):
                store.save_progress(*bad)
        assert store.progress()[0] == 3  # refused calls changed nothing
    conn = sqlite3.connect(path)
    with conn:
        conn.execute("UPDATE progress SET state = ? WHERE run_id = 'a'", (b"not an npz",))
    conn.close()
    with (
        RatingStore(path, run_id="a") as store,
        pytest.raises(StoreError, match="corrupt progress record of run 'a'"),
    ):
        store.progress()


def test_a_step_model_restores_its_reservoir_and_its_step_dim() -> None:
    model = arl.StepRewardModel(seed=3)
    rng = np.random.default_rng(0)
    model.observe([rng.normal(size=(int(rng.integers(1, 9)), 3)) for _ in range(1200)])
    state = model.observation_state()
    assert state["reservoir"].shape == (4096, 3) and int(state["reservoir_seen"]) > 4096
    copy = arl.StepRewardModel(seed=3)
    copy.load_observation_state(state)
    assert copy.step_dim == 3
    for key, value in copy.observation_state().items():
        np.testing.assert_array_equal(value, state[key])
    more = [rng.normal(size=(4, 3)) for _ in range(20)]
    model.observe(more)
    copy.observe(more)  # the reservoir's sampling goes on the same way
    np.testing.assert_array_equal(
        copy.observation_state()["reservoir"], model.observation_state()["reservoir"]
    )
    with pytest.raises(ValueRangeError, match="reservoir_seen"):
        arl.StepRewardModel().load_observation_state(state | {"reservoir_seen": np.asarray(1)})
    with pytest.raises(ValueRangeError, match="state: expected the keys"):
        arl.GPRewardModel(3).load_observation_state(state)


def test_a_resume_keeps_the_hyperparameters_of_the_last_finished_iteration(
    tmp_path: Path,
) -> None:
    """ML-II without priors: the progress record keeps the fitted hyper-parameters, and
    a resumed model takes them (no re-fit from the defaults, which need not land on
    them): at an iteration boundary it equals the unstopped model to rounding, and the
    answers of an unfinished iteration are added without a fit, as in the run."""

    def learner(path: Path, resume: bool = False) -> arl.ActiveRewardLearner:
        model = arl.GPRewardModel(2, n_restarts=2, max_iter=60, seed=0)
        return arl.ActiveRewardLearner(
            model, _Rater(), store=path, resume=resume, max_queries_per_iteration=3
        )

    whole = learner(tmp_path / "a.db")
    for it in range(4):
        whole.update(_episodes(it, False))
    record = whole.store.progress()
    assert record is not None and {"fit/lengthscale", "fit/noise"} <= set(record[1])
    whole.store.close()
    fits: list[int] = []
    with _fits_counted(arl.GPRewardModel, fits):
        resumed = learner(tmp_path / "a.db", resume=True)
    assert fits == []  # the recorded hyper-parameters, no re-fit
    np.testing.assert_allclose(resumed.model.lengthscale, whole.model.lengthscale, rtol=1e-12)
    assert resumed.model.noise == pytest.approx(whole.model.noise, rel=1e-12)
    np.testing.assert_allclose(
        resumed.model.mean(TEST).numpy(), whole.model.mean(TEST).numpy(), rtol=0, atol=1e-9
    )
    assert not resumed._fit_owed
    resumed.store.close()

    # an answer stored in iteration 4 but the iteration not finished (a crash): it is
    # added with the hyper-parameters of iteration 3's end, and its fit is owed
    store = RatingStore(tmp_path / "a.db")
    store.add([0.5, 0.5], -3.0, episode_id="crash-4", rater="det", metadata={"iteration": 4})
    store.close()
    later = learner(tmp_path / "a.db", resume=True)
    np.testing.assert_allclose(later.model.lengthscale, whole.model.lengthscale, rtol=1e-12)
    assert later._fit_owed and later.iteration == 5  # after the last stored answer's
    later.update(_episodes(4, False))
    assert not later._fit_owed  # the iteration ended with its fit
    later.store.close()


@pytest.mark.parametrize("method", ["inducing", "exact"])
def test_a_step_model_resumes_with_its_fit_and_inducing_points(tmp_path: Path, method) -> None:
    """A step model's progress record keeps its fitted hyper-parameters and its inducing
    points (the construction the fit chose): a resumed model takes them without a fit,
    equals the unstopped model, and the rest of the run asks what that one asks. A
    record without them (older) or with points the model's ``method`` would not have is
    re-fitted from the defaults, as before."""

    def learner(path: Path, resume: bool = False, how: str = method) -> arl.ActiveRewardLearner:
        model = arl.StepRewardModel(
            step_dim=2, method=how, n_inducing=8, n_restarts=1, max_iter=60, seed=0
        )
        return arl.ActiveRewardLearner(
            model, _Rater(), store=path, resume=resume, max_queries_per_iteration=3
        )

    whole = learner(tmp_path / "a.db")
    asked_whole = [[q.episode_id for q in whole.update(_episodes(it, True))] for it in range(6)]
    part = learner(tmp_path / "b.db")
    asked = [[q.episode_id for q in part.update(_episodes(it, True))] for it in range(3)]
    record = part.store.progress()
    assert record is not None
    z = record[1]["fit/inducing"]
    assert z.shape == ((8, 2) if method == "inducing" else (0, 2))
    part.store.close()
    fits: list[int] = []
    with _fits_counted(arl.StepRewardModel, fits):
        resumed = learner(tmp_path / "b.db", resume=True)
    assert fits == []  # the recorded fit, no re-fit from the defaults
    assert resumed.model.uses_inducing == (method == "inducing") == part.model.uses_inducing
    if method == "inducing":
        np.testing.assert_array_equal(resumed.model._inducing.numpy(), part.model._inducing)
    np.testing.assert_allclose(resumed.model.lengthscale, part.model.lengthscale, rtol=1e-12)
    test = _test_inputs(True)
    np.testing.assert_allclose(
        resumed.model.mean(test).numpy(), part.model.mean(test).numpy(), rtol=0, atol=1e-9
    )
    psi = np.concatenate(test)
    np.testing.assert_allclose(
        resumed.model.step_mean(psi).numpy(), part.model.step_mean(psi).numpy(), atol=1e-9
    )
    asked += [[q.episode_id for q in resumed.update(_episodes(it, True))] for it in range(3, 6)]
    assert asked == asked_whole
    np.testing.assert_allclose(
        resumed.model.mean(test).numpy(), whole.model.mean(test).numpy(), rtol=0, atol=1e-9
    )
    resumed.store.close()
    # a model whose method or n_inducing would not have chosen this construction fits
    # again from its defaults
    other = "exact" if method == "inducing" else "inducing"
    with _fits_counted(arl.StepRewardModel, fits):
        learner(tmp_path / "b.db", resume=True, how=other).store.close()
    assert fits == [1]
    model = arl.StepRewardModel(step_dim=2, method=method, n_inducing=64, n_restarts=1, seed=0)
    with _fits_counted(arl.StepRewardModel, fits):
        arl.ActiveRewardLearner(model, _Rater(), store=tmp_path / "b.db", resume=True).close()
    assert fits == [1, 1]


class _Noisy(arl.NoisyOracle):
    """A deterministic rater (no noise) under its own name, with a rating offset."""

    def __init__(self, name: str, offset: float) -> None:
        super().__init__(lambda ep: _truth(ep) + offset, 0.0, seed=0, name=name)


def _panel_learner(
    path: Path,
    raters: tuple[str, ...],
    resume: bool,
    rater_model: str,
    tie: bool = True,
    **kw: object,
) -> arl.ActiveRewardLearner:
    """A learner of a panel of :class:`_Noisy` raters (offsets 0, 3, 6, ...) over a
    GP with hyper-priors, at most 3 answers per iteration."""
    model = arl.GPRewardModel(
        2,
        n_restarts=1,
        max_iter=60,
        seed=0,
        rater_model=rater_model,
        tie_comparison_noise=tie,
        hyperpriors=HYPERPRIORS,
    )
    panel = arl.RaterPanel([_Noisy(n, 3.0 * i) for i, n in enumerate(raters)])
    return arl.ActiveRewardLearner(
        model, panel, store=path, resume=resume, max_queries_per_iteration=3, **kw
    )


@pytest.mark.parametrize(
    ("rater_model", "query"),
    [("noise", "rating"), ("affine", "rating"), ("pooled", "mixed"), ("noise", "mixed")],
)
def test_several_raters_and_comparisons_resume_with_their_fit(
    tmp_path: Path, rater_model: str, query: str
) -> None:
    """Several raters (a panel) and comparisons: the progress record keeps each rater's
    parameters by name beside the kernel's, and a resumed model takes them without a
    fit (its raters' slots may come in another order: comparisons load first), equals
    the unstopped model and asks what it asks."""

    def learner(path: Path, resume: bool = False) -> arl.ActiveRewardLearner:
        kw = {"query": query, "pair_acquisition": PairEPD(kappa=0.0)} if query == "mixed" else {}
        return _panel_learner(path, ("a", "b"), resume, rater_model=rater_model, **kw)

    whole = learner(tmp_path / "a.db")
    asked_whole = [[q.episode_id for q in whole.update(_episodes(it, False))] for it in range(5)]
    part = learner(tmp_path / "b.db")
    asked = [[q.episode_id for q in part.update(_episodes(it, False))] for it in range(3)]
    record = part.store.progress()
    assert record is not None and record[1]["fit/rater_params"].shape == (2, 4)
    expected = part.model.rater_parameters()
    part.store.close()
    fits: list[int] = []
    with _fits_counted(arl.GPRewardModel, fits):
        resumed = learner(tmp_path / "b.db", resume=True)
    assert fits == []
    got = resumed.model.rater_parameters()
    assert got.keys() == expected.keys()
    for name, params in expected.items():
        for key, value in params.items():
            assert got[name][key] == pytest.approx(value, rel=1e-12, abs=1e-12), (name, key)
    np.testing.assert_allclose(
        resumed.model.mean(TEST).numpy(), part.model.mean(TEST).numpy(), rtol=0, atol=1e-8
    )
    asked += [[q.episode_id for q in resumed.update(_episodes(it, False))] for it in range(3, 5)]
    assert asked == asked_whole
    np.testing.assert_allclose(
        resumed.model.mean(TEST).numpy(), whole.model.mean(TEST).numpy(), rtol=0, atol=1e-6
    )
    resumed.store.close()


@pytest.mark.parametrize(
    ("raters", "kind", "who", "rater_model", "tie"),
    [
        (("a", "b"), "rating", "n", "noise", True),  # a rater first seen after the record
        (("a", "b"), "comparison", "n", "noise", True),  # ... who only compares
        (("a", "b"), "comparison", "n", "noise", False),
        (("a", "b"), "rating", "b", "affine", True),  # a known rater
        (("a",), "rating", "a", "noise", True),  # one rater: the rating scale as recorded
        (("a",), "rating", "n", "noise", True),  # one rater's record, a second after it
    ],
)
def test_answers_after_the_last_record_resume_as_the_stopped_model(
    tmp_path: Path, raters: tuple[str, ...], kind: str, who: str, rater_model: str, tie: bool
) -> None:
    """A crash in mid-iteration leaves answers stored after the last progress record.
    The stopped model had added them without a fit (the learner fits at the iteration's
    end). The resumed one adds them to the recorded fit the same way: the recorded
    rating scale (not one recomputed with the new ratings), and a rater first seen
    after the record gets what the stopped model gave it (the likelihood's noise, the
    initial comparison noise in that scale). The fit stays owed."""

    def learner(path: Path, resume: bool = False) -> arl.ActiveRewardLearner:
        return _panel_learner(path, raters, resume, rater_model=rater_model, tie=tie)

    part = learner(tmp_path / "b.db")
    for it in range(3):
        part.update(_episodes(it, False))
    a, b = np.array([0.5, 0.5]), np.array([1.2, 0.8])
    meta = {"iteration": 3}
    if kind == "rating":
        part.store.add(a, -40.0, episode_id="crash", rater=who, metadata=meta)
        part.model.add(a[None], [-40.0], observe=False, raters=[who])
    else:
        part.store.add_comparison(
            a, b, 1.0, episode_a="ca", episode_b="cb", rater=who, metadata=meta
        )
        part.model.add_comparisons(a[None], b[None], [1.0], raters=[who], observe=False)
    part.store.close()
    fits: list[int] = []
    with _fits_counted(arl.GPRewardModel, fits):
        resumed = learner(tmp_path / "b.db", resume=True)
    assert fits == [] and resumed._fit_owed
    mean, std = resumed.model.predict(TEST)
    ref_mean, ref_std = part.model.predict(TEST)
    np.testing.assert_allclose(mean.numpy(), ref_mean.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(std.numpy(), ref_std.numpy(), rtol=0, atol=1e-9)
    got, want = resumed.model.rater_parameters(), part.model.rater_parameters()
    assert got.keys() == want.keys()
    for name in want:
        for key, value in want[name].items():
            assert got[name][key] == pytest.approx(value, rel=1e-9, abs=1e-12), (name, key)
    resumed.store.close()
