"""Hardening of GPRewardModel (issue 15): atomic saves, value bounds, equal ratings,
validated model files, and property tests over the public boundary."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import textwrap
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import arl_wrappers
from arl_wrappers import GPRewardModel
from arl_wrappers.acquisition import PI
from arl_wrappers.errors import ARLError, StoreError, ValueRangeError
from arl_wrappers.reward_model import NumericalWarning

pytestmark = pytest.mark.usefixtures("one_thread")

PROBE = np.array([[0.2, -0.3], [3.0, 3.0], [-40.0, 25.0]])
FAST = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _fitted(seed: int = 0, m: int = 6) -> GPRewardModel:
    rng = np.random.default_rng(seed)
    model = GPRewardModel(2, seed=seed, n_restarts=1, max_iter=30)
    model.observe(rng.normal(size=(10, 2)))
    model.add(rng.uniform(-1, 1, size=(m, 2)), rng.normal(size=m) * 3 + 1)
    model.fit()
    return model


def _same(a: Any, b: Any) -> bool:
    """Exact equality of two state_dict() values (NaN equal to NaN)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor):
        return (
            isinstance(b, torch.Tensor)
            and a.shape == b.shape
            and bool(torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)))
        )
    return type(a) is type(b) and a == b


def _snapshot(model: GPRewardModel) -> dict[str, Any]:
    return {
        k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in model.state_dict().items()
    }


def _assert_unchanged(model: GPRewardModel, before: dict[str, Any]) -> None:
    after = model.state_dict()
    for key in before:
        assert _same(before[key], after[key]), f"{key} changed by a refused call"


def _predictions_finite(model: GPRewardModel) -> None:
    mean, std = model.predict(PROBE, observation_noise=True)
    assert bool(torch.isfinite(mean).all()) and bool(torch.isfinite(std).all())
    assert bool(torch.isfinite(model.mean(PROBE)).all())


# ------------------------------------------------------------- 1: atomic save
def test_save_that_fails_midway_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "model.pt"
    old = _fitted(0)
    old.save(path)
    reference = torch.load(path, weights_only=True)
    new = _fitted(1, m=9)
    real_save = torch.save

    def half_save(obj: Any, f: Any, *args: Any, **kwargs: Any) -> None:
        # write some bytes of a real file, then fail as a full disk would
        payload = b"PK\x03\x04" + b"x" * 300
        if hasattr(f, "write"):
            f.write(payload)
        else:
            Path(f).write_bytes(payload)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", half_save)
    with pytest.raises(StoreError, match=r"^path: .*No space left"):
        new.save(path)
    monkeypatch.setattr(torch, "save", real_save)
    assert sorted(os.listdir(tmp_path)) == ["model.pt"]  # no temp file left
    again = GPRewardModel.load(path)
    assert _same(torch.load(path, weights_only=True), reference)
    np.testing.assert_allclose(
        again.predict(PROBE)[0].numpy(), old.predict(PROBE)[0].numpy(), rtol=1e-12
    )


def test_save_under_a_file_size_limit_keeps_the_previous_file(tmp_path):
    path = tmp_path / "model.pt"
    small = _fitted(0, m=3)
    small.save(path)
    size = path.stat().st_size
    reference = path.read_bytes()
    # a child process with RLIMIT_FSIZE just above the small file: the bigger model
    # (2000 ratings, ~50 kB) cannot be written
    script = textwrap.dedent(
        f"""
        import resource, signal, sys
        import numpy as np
        from arl_wrappers import GPRewardModel
        from arl_wrappers.errors import StoreError
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        big = GPRewardModel(2)
        rng = np.random.default_rng(0)
        big.add(rng.normal(size=(2000, 2)), rng.normal(size=2000))
        resource.setrlimit(resource.RLIMIT_FSIZE, ({size + 4096}, resource.RLIM_INFINITY))
        try:
            big.save({str(path)!r})
        except StoreError as exc:
            print("STORE_ERROR", str(exc)[:40])
            sys.exit(0)
        except BaseException as exc:
            print("OTHER", type(exc).__name__, exc)
            sys.exit(2)
        print("SAVED")
        sys.exit(3)
        """
    )
    # the child imports the same arl_wrappers as this process (also under PYTHONPATH)
    pkg_root = str(Path(arl_wrappers.__file__).resolve().parents[1])
    path_env = os.pathsep.join(p for p in (pkg_root, os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path_env}
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, env=env
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "STORE_ERROR path:" in proc.stdout
    assert path.read_bytes() == reference
    assert sorted(os.listdir(tmp_path)) == ["model.pt"]
    loaded = GPRewardModel.load(path)
    # (the raw→constrained GPyTorch parameters round-trip to within an ulp)
    np.testing.assert_allclose(
        loaded.predict(PROBE)[1].numpy(), small.predict(PROBE)[1].numpy(), rtol=1e-12
    )


# ---------------------------------------------------------- 3: huge values
@pytest.mark.parametrize("value", [1e200, 1e160, -1.0001e100, 1e300])
def test_huge_ratings_are_refused_before_any_change(value):
    model = _fitted(0)
    before = _snapshot(model)
    with pytest.raises(ValueRangeError, match=r"^ratings: expected \|values\| <= 1e\+100"):
        model.add(np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([1.0, value]))
    _assert_unchanged(model, before)
    with pytest.raises(ValueRangeError, match="^ratings"):
        model.condition(np.array([[0.1, 0.2]]), np.array([value]))
    _assert_unchanged(model, before)
    fresh = GPRewardModel(2)
    fresh_before = _snapshot(fresh)
    with pytest.raises(ValueRangeError, match="^ratings"):
        fresh.add(np.array([[0.0, 0.0]]), [value])
    _assert_unchanged(fresh, fresh_before)


@pytest.mark.parametrize("value", [1e300, -1e300, 1e101])
def test_huge_outcomes_are_refused_and_statistics_stay_finite(value):
    model = _fitted(0)
    before = _snapshot(model)
    bad = np.array([[value, 0.0], [-value, 1.0]])
    for call in (
        lambda: model.observe(bad),
        lambda: model.add(bad, [1.0, 2.0]),
        lambda: model.predict(bad),
        lambda: model.mean(torch.as_tensor(bad)),
        lambda: model.condition(bad, [1.0, 2.0]),
    ):
        with pytest.raises(ValueRangeError, match=r"^outcomes: expected \|values\| <= 1e\+100"):
            call()
        _assert_unchanged(model, before)
    assert model.n_observed == before["stats_count"]
    assert np.isfinite(model.state_dict()["stats_m2"].numpy()).all()


def test_values_at_the_bound_stay_finite():
    model = GPRewardModel(2, n_restarts=1, max_iter=30)
    x = np.array([[1e100, -1e100], [-1e100, 1e100], [0.0, 5e99], [3e99, 0.0]])
    model.observe(np.vstack([x, -x]))
    model.add(x, np.array([1e100, -1e100, 5e99, 0.0]))
    assert np.isfinite(model.state_dict()["stats_m2"].numpy()).all()
    model.fit()
    mean, std = model.predict(np.vstack([x, PROBE]), observation_noise=True)
    assert bool(torch.isfinite(mean).all()) and bool(torch.isfinite(std).all())
    assert math.isfinite(model.outputscale) and math.isfinite(model.noise)


# -------------------------------------------------------- 4: equal ratings
@pytest.mark.parametrize("rating", [50.0, 0.0, 1.598995868e9])
def test_equal_ratings_keep_pis_query_rule_asking(rating):
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, size=(5, 2))
    model = GPRewardModel(2)
    model.observe(rng.uniform(-1, 1, size=(30, 2)))
    model.add(x, np.full(5, rating))
    with pytest.warns(NumericalWarning, match="ratings are equal") as record:
        model.fit()
    assert any(type(w.message).__name__ == "DegenerateRatingsWarning" for w in record)
    pi = PI(threshold=1.1)
    far = torch.tensor([4.0, -4.0], dtype=torch.float64)
    ratio_far = pi.noise_ratio(model, far)
    assert ratio_far > 1.1
    assert ratio_far == pytest.approx(math.sqrt(1 + 1 / 0.1), rel=1e-6)  # prior: θ0²=1, β=0.1
    assert pi.wants_query(0.5, model, far)
    # near the rated outcomes the model is confident: the rule stops asking there
    near = torch.as_tensor(x[0])
    assert pi.noise_ratio(model, near) < ratio_far
    mean, std = model.predict(x)
    np.testing.assert_allclose(mean.numpy(), rating, rtol=1e-9, atol=1e-6)


def test_equal_ratings_without_standardising_keep_uncertainty():
    model = GPRewardModel(2, standardize=False)
    model.add(np.array([[0.0, 0.0], [0.5, 0.5], [1.0, 0.0]]), np.zeros(3))
    with pytest.warns(NumericalWarning, match="ratings are equal"):
        model.fit()
    far = torch.tensor([9.0, 9.0], dtype=torch.float64)
    assert PI(threshold=1.1).noise_ratio(model, far) > 1.1


def test_distinct_ratings_fit_exactly_as_before():
    """Regression: numbers of today's main for a normal fit and a one-rating fit."""
    rng = np.random.default_rng(7)
    x = rng.uniform(-1, 1, size=(6, 2))
    y = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0])
    model = GPRewardModel(2, seed=0)
    model.add(x, y)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        out = model.fit()
    np.testing.assert_allclose(
        model.lengthscale.numpy(), [0.12159331541570564, 0.09178973381672349], rtol=1e-6
    )
    assert model.outputscale == pytest.approx(6.505735568205518, rel=1e-6)
    assert model.noise == pytest.approx(0.966486141830683, rel=1e-6)
    assert out["mll"] == pytest.approx(-1.3277778444336705, rel=1e-6)
    one = GPRewardModel(2, seed=0)
    one.add(x[:1], y[:1])
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        one.fit()  # one rating: left to ML-II as in the paper's runs
    assert one.outputscale == pytest.approx(1.0001e-06, rel=1e-9)
    assert one.noise == pytest.approx(0.00010001, rel=1e-9)


# ------------------------------------------------- 5: validated model files
def _corrupt(state: dict[str, Any], how: str) -> Any:
    state = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in state.items()}
    state["config"] = dict(state["config"])
    if how == "nan rating":
        state["train_y"][0] = float("nan")
    elif how == "inf outcome":
        state["train_x"][1, 0] = float("inf")
    elif how == "huge rating":
        state["train_y"][0] = 1e200
    elif how == "negative noise":
        state["noise"] = -1.0
    elif how == "zero outputscale":
        state["outputscale"] = 0.0
    elif how == "negative lengthscale":
        state["lengthscale"] = -state["lengthscale"]
    elif how == "nan lengthscale":
        state["lengthscale"] = torch.full_like(state["lengthscale"], float("nan"))
    elif how == "train_x shape":
        state["train_x"] = torch.zeros(3, 5, dtype=torch.float64)
    elif how == "train_y length":
        state["train_y"] = state["train_y"][:-1]
    elif how == "x_scale zero":
        state["x_scale"] = torch.zeros(2, dtype=torch.float64)
    elif how == "y_std zero":
        state["y_std"] = 0.0
    elif how == "y_std nan":
        state["y_std"] = float("nan")
    elif how == "negative count":
        state["stats_count"] = -3
    elif how == "negative m2":
        state["stats_m2"] = -torch.ones(2, dtype=torch.float64)
    elif how == "stats_mean shape":
        state["stats_mean"] = torch.zeros(3, dtype=torch.float64)
    elif how == "missing key":
        del state["train_y"]
    elif how == "unknown key":
        state["extra"] = 1
    elif how == "format version":
        state["format_version"] = 2
    elif how == "fitted not bool":
        state["fitted"] = "yes"
    elif how == "noise not number":
        state["noise"] = "0.1"
    elif how == "config key missing":
        del state["config"]["seed"]
    elif how == "config outcome_dim":
        state["config"]["outcome_dim"] = 0
    elif how == "config bad value":
        state["config"]["noise_floor"] = -1.0
    elif how == "not a mapping":
        return torch.zeros(3)
    else:  # pragma: no cover
        raise AssertionError(how)
    return state


CORRUPTIONS = [
    "nan rating",
    "inf outcome",
    "huge rating",
    "negative noise",
    "zero outputscale",
    "negative lengthscale",
    "nan lengthscale",
    "train_x shape",
    "train_y length",
    "x_scale zero",
    "y_std zero",
    "y_std nan",
    "negative count",
    "negative m2",
    "stats_mean shape",
    "missing key",
    "unknown key",
    "format version",
    "fitted not bool",
    "noise not number",
    "config key missing",
    "config outcome_dim",
    "config bad value",
    "not a mapping",
]


@pytest.mark.parametrize("how", CORRUPTIONS)
def test_load_refuses_a_corrupt_model_file(tmp_path, how):
    path = tmp_path / "bad.pt"
    torch.save(_corrupt(_fitted(0).state_dict(), how), path)
    with pytest.raises(StoreError, match=r"^path: .*bad\.pt"):
        GPRewardModel.load(path)


@pytest.mark.parametrize("how", [h for h in CORRUPTIONS if not h.startswith("config ")])
def test_load_state_dict_refuses_and_keeps_the_model(how):
    model = _fitted(3)
    before = _snapshot(model)
    with pytest.raises(ARLError, match="^state"):
        model.load_state_dict(_corrupt(_fitted(0).state_dict(), how))
    _assert_unchanged(model, before)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
@pytest.mark.parametrize(
    "content", [b"", b"not a model at all", b"PK\x03\x04 truncated zip", b"\x80\x04N."]
)
def test_load_refuses_garbage_and_missing_files(tmp_path, content):
    path = tmp_path / "garbage.pt"
    path.write_bytes(content)
    with pytest.raises(StoreError, match="^path"):
        GPRewardModel.load(path)
    with pytest.raises(StoreError, match="^path"):
        GPRewardModel.load(tmp_path / "missing.pt")
    with pytest.raises(StoreError, match="^path"):
        GPRewardModel.load(tmp_path)  # a folder


def test_save_into_missing_or_unwritable_folders_names_path(tmp_path):
    model = _fitted(0)
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    for target in (tmp_path / "no" / "such" / "m.pt", plain / "m.pt", tmp_path):
        with pytest.raises(StoreError, match="^path"):
            model.save(target)
    for target in (None, 3, b"/tmp/m.pt"):
        with pytest.raises(StoreError, match="^path"):
            model.save(target)  # type: ignore[arg-type]
    assert sorted(os.listdir(tmp_path)) == ["plain.txt"]


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux sysfs")
def test_save_into_a_folder_even_root_cannot_write(tmp_path):
    # tests run as root, for whom chmod 0o555 does not stop writes; sysfs refuses
    # to create files for everyone (EACCES from the kernel)
    probe = Path("/sys/kernel/arl-probe.tmp")
    try:
        probe.write_bytes(b"")
    except OSError:
        pass
    else:  # pragma: no cover - an unusual, writable sysfs
        probe.unlink()
        pytest.skip("sysfs is writable here")
    with pytest.raises(StoreError, match=r"^path: .*/sys/kernel"):
        _fitted(0).save("/sys/kernel/model.pt")


# ---------------------------------------------- property tests: the boundary
_SPECIAL = st.sampled_from(
    [0.0, -0.0, 1.0, 1e-300, 1e100, -1e100, 1.0001e100, 1e160, 1e200, 1e300, -1e300]
)
_ELEMENTS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), _SPECIAL)
_JUNK = st.sampled_from(
    [
        None,
        "abc",
        "1.5",
        b"\x00",
        [["a", "b"]],
        [["1", "2"]],
        [[1 + 2j, 0.0]],
        [[0.0, 1.0], [1.0]],
        {"a": 1},
        object(),
        [[None, 1.0]],
    ]
)


def _junk_arrays() -> st.SearchStrategy[Any]:
    return st.sampled_from(
        [
            np.array([[object(), object()]], dtype=object),
            np.array([["1", "2"]]),
            np.array([[1 + 1j, 2.0]]),
            torch.tensor([[1 + 1j, 0j]]),
            np.array([["2020-01-01", "2020-01-02"]], dtype="datetime64[D]"),
            np.array([[1.0, "x"]], dtype=object),
        ]
    )


def _arrays(max_dims: int = 3) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(
        np.float64,
        hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=4),
        elements=_ELEMENTS,
    )


_FINITE = st.one_of(st.floats(-1e3, 1e3), _SPECIAL)


def _good_outcomes() -> st.SearchStrategy[Any]:
    """Mostly valid outcomes for d = 2 (rows, one row, lists, tensors, float32)."""
    rows = hnp.arrays(np.float64, st.tuples(st.integers(1, 5), st.just(2)), elements=_FINITE)
    return st.one_of(
        rows,
        rows.map(torch.as_tensor),
        rows.map(lambda a: a.tolist()),
        hnp.arrays(np.float64, (2,), elements=_FINITE),
        hnp.arrays(np.int32, st.tuples(st.integers(1, 3), st.just(2))),
    )


def _good_ratings(n: int) -> st.SearchStrategy[Any]:
    vec = hnp.arrays(np.float64, (n,), elements=_FINITE)
    return st.one_of(vec, vec.map(torch.as_tensor), vec.map(lambda a: a.tolist()))


def _as_float32(a: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):  # 1e300 becomes inf in float32: still a case
        return a.astype(np.float32)


def _values(max_dims: int = 3) -> st.SearchStrategy[Any]:
    arrays = _arrays(max_dims)
    return st.one_of(
        arrays,
        arrays.map(torch.as_tensor),
        arrays.map(lambda a: a.tolist()),
        arrays.map(_as_float32),
        hnp.arrays(np.int64, hnp.array_shapes(max_dims=2, max_side=4)),
        _JUNK,
        _junk_arrays(),
    )


def _check_call(model: GPRewardModel, call: Any, names: tuple[str, ...]) -> Any:
    """Run ``call``: either it is accepted and predictions are finite, or it raises an
    ARLError whose message starts with one of ``names`` and the model is unchanged."""
    before = _snapshot(model)
    try:
        result = call()
    except ARLError as exc:
        assert str(exc).startswith(names), str(exc)
        _assert_unchanged(model, before)
        event("refused")
        return None
    _predictions_finite(model)
    event("accepted")
    return result


_BASE = _fitted(0)


def _base_copy() -> GPRewardModel:
    model = GPRewardModel(2, seed=0, n_restarts=1, max_iter=30)
    model.load_state_dict(_BASE.state_dict())
    return model


@FAST
@given(outcomes=st.one_of(_good_outcomes(), _values()))
def test_property_outcome_methods(outcomes):
    model = _base_copy()
    _check_call(model, lambda: model.observe(outcomes), ("outcomes",))
    result = _check_call(model, lambda: model.predict(outcomes), ("outcomes",))
    if result is not None:
        assert all(bool(torch.isfinite(t).all()) for t in result)
    result = _check_call(model, lambda: model.mean(outcomes), ("outcomes",))
    if result is not None:
        assert bool(torch.isfinite(result).all())
    result = _check_call(model, lambda: model.posterior(outcomes), ("outcomes",))
    if result is not None:
        assert bool(torch.isfinite(result.covariance()).all())


def _n_rows(outcomes: Any) -> int:
    try:
        shape = np.shape(outcomes)
    except Exception:
        return 1
    return int(shape[0]) if len(shape) == 2 else 1


@FAST
@given(data=st.data(), outcomes=st.one_of(_good_outcomes(), _values()), fit=st.booleans())
def test_property_add_and_condition(data, outcomes, fit):
    n = _n_rows(outcomes)
    ratings = data.draw(st.one_of(_good_ratings(n), _values(2)), label="ratings")
    model = _base_copy()
    new = _check_call(model, lambda: model.condition(outcomes, ratings), ("outcomes", "ratings"))
    if new is not None:
        _predictions_finite(new)
    accepted = _check_call(
        model, lambda: model.add(outcomes, ratings) or True, ("outcomes", "ratings")
    )
    if accepted and fit:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            model.fit()
        _predictions_finite(model)


_SCALARS = st.one_of(
    st.none(),
    st.floats(allow_nan=True, allow_infinity=True),
    _SPECIAL,
    st.integers(-5, 5),
    st.sampled_from(["0.1", "x", [1.0], [], object(), True, 1 + 1j]),
)


@FAST
@given(
    lengthscale=st.one_of(st.none(), _good_ratings(2), _good_ratings(1), _values(2)),
    outputscale=st.one_of(st.floats(1e-8, 1e8), _SCALARS),
    noise=st.one_of(st.floats(1e-8, 1e8), _SCALARS),
)
def test_property_set_hyperparameters(lengthscale, outputscale, noise):
    model = _base_copy()
    _check_call(
        model,
        lambda: model.set_hyperparameters(lengthscale, outputscale, noise),
        ("lengthscale", "outputscale", "noise"),
    )


_CONSTRUCTOR = {
    "outcome_dim": st.one_of(st.integers(-3, 4), st.sampled_from([2.5, "2", None, True])),
    "standardize": st.sampled_from([True, False, 0, 1, 2, "False", None, np.bool_(True)]),
    "scale_outcomes": st.sampled_from([True, False, "yes", None]),
    "device": st.sampled_from(["cpu", torch.device("cpu"), "nosuchdevice", "meta", None, 3]),
    "noise_floor": _SCALARS,
    "n_restarts": st.one_of(st.integers(-2, 3), st.sampled_from([1.5, "2", None])),
    "max_iter": st.one_of(st.integers(-2, 50), st.sampled_from([1.5, "2", None])),
    "seed": st.one_of(st.integers(-3, 2**40), st.sampled_from([1.5, "x", None])),
    "optimizer": st.sampled_from(["scipy", "torch", "adam", None, 3]),
    "hyperpriors": st.one_of(
        st.none(),
        st.dictionaries(
            st.sampled_from(["lengthscale", "outputscale", "noise", "length"]),
            st.one_of(
                st.tuples(_SCALARS, _SCALARS),
                st.sampled_from(["ab", (1.0,), (0.0, 1.0, 2.0), 5, {"a": 1}]),
            ),
            max_size=3,
        ),
        st.sampled_from(["x", [1, 2]]),
    ),
}


@FAST
@given(data=st.data(), arg=st.sampled_from(sorted(_CONSTRUCTOR)))
def test_property_constructor(data, arg):
    value = data.draw(_CONSTRUCTOR[arg], label=arg)
    kwargs: dict[str, Any] = {"outcome_dim": 2, "n_restarts": 1, "max_iter": 10, arg: value}
    try:
        model = GPRewardModel(**kwargs)
    except ARLError as exc:
        assert str(exc).startswith(arg), str(exc)
        event("refused")
        return
    event("accepted")
    d = model.outcome_dim
    rng = np.random.default_rng(0)
    model.add(rng.normal(size=(4, d)), np.array([1.0, 2.0, 0.5, 3.0]))
    model.fit()
    mean, std = model.predict(rng.normal(size=(3, d)) * 10, observation_noise=True)
    assert bool(torch.isfinite(mean).all()) and bool(torch.isfinite(std).all())


_STATE_VALUES = st.one_of(
    _values(2),
    _SCALARS,
    st.booleans(),
    st.integers(-3, 10**6),
    st.dictionaries(st.sampled_from(["outcome_dim", "seed", "x"]), st.integers(0, 3), max_size=2),
)


@FAST
@given(key=st.sampled_from(sorted(_BASE.state_dict())), value=_STATE_VALUES, via_file=st.booleans())
def test_property_corrupt_states(key, value, via_file):
    state = _snapshot(_BASE)
    state[key] = value
    if via_file:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "m.pt"
            try:
                torch.save(state, path)
            except Exception:  # an object torch cannot pickle: nothing to load
                return
            try:
                model = GPRewardModel.load(path)
            except ARLError as exc:
                assert isinstance(exc, StoreError) and str(exc).startswith("path"), str(exc)
                event("refused")
                return
        _predictions_finite(model)
        event("accepted")
        return
    model = _base_copy()
    _check_call(model, lambda: model.load_state_dict(state), ("state",))


@FAST
@given(name=st.one_of(st.text(alphabet="abc.-_ ", max_size=8), st.none(), st.integers()))
def test_property_save_and_load_paths(name):
    model = _base_copy()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        (base / "file").write_text("x")
        targets: list[Any] = (
            [name]
            if not isinstance(name, str)
            else [
                base / name,
                base / "missing" / name,
                base / "file" / name,
                str(base / name),
            ]
        )
        for target in targets:
            try:
                model.save(target)
            except ARLError as exc:
                assert isinstance(exc, StoreError) and str(exc).startswith("path"), str(exc)
                try:
                    GPRewardModel.load(target)
                except ARLError as exc2:
                    assert str(exc2).startswith("path"), str(exc2)
                continue
            loaded = GPRewardModel.load(target)
            assert _same(loaded.state_dict(), model.state_dict())
        left = sorted(p.name for p in base.rglob("*") if p.name.endswith(".tmp"))
        assert left == []


def test_a_state_without_raters_loads_as_the_default_raters():
    """A state whose ``answers`` entry is missing (None) holds ratings of one rater:
    it loads, and predicts as the full state does (hypothesis found the IndexError)."""
    state = _snapshot(_BASE)
    state["answers"] = None
    model = _base_copy()
    model.load_state_dict(state)
    grid = torch.linspace(-1.0, 1.0, 12, dtype=torch.float64).reshape(6, 2)
    mean, std = model.predict(grid)
    ref_mean, ref_std = _base_copy().predict(grid)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(std, ref_std, rtol=0, atol=1e-12)
    assert model.raters == [""]


def test_a_several_rater_fit_reloads_and_conditions_to_the_same_model(tmp_path):
    """The general (several raters) fit leaves unused lengthscales at ~999.98, which
    every load or copy clamped to 999.9: a reloaded model predicted 1.4e-5 apart and
    condition() changed the hyper-parameters it keeps fixed. A restore keeps them."""
    from arl_wrappers import StepRewardModel

    rng = np.random.default_rng(3)
    x = rng.normal(size=(120, 3))
    y = 100.0 * np.sin(x[:, 0]) + 5.0 * rng.normal(size=120)  # dims 1, 2 unused
    xs = rng.normal(size=(64, 3))
    model = GPRewardModel(3)
    model.add(x[:60], y[:60], raters="a")
    model.add(x[60:], 2.0 * y[60:] + 5.0, raters="b")
    model.fit()
    model.save(tmp_path / "m.pt")
    back = GPRewardModel.load(tmp_path / "m.pt")
    # (a restore assigns through the kernel constraints' transforms: near the bound
    # their round trip may move a lengthscale by a few ulps, not by 0.08)
    for a, b in zip(model.predict(xs), back.predict(xs), strict=True):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-10, atol=1e-9)
    fantasy = model.condition(np.full((1, 3), 50.0), [0.0])
    np.testing.assert_allclose(fantasy.lengthscale.numpy(), model.lengthscale.numpy(), rtol=1e-10)

    eps = [rng.normal(size=(4, 3)) for _ in range(40)]
    r = np.array([10.0 * e[:, 0].sum() for e in eps]) + rng.normal(size=40)
    step = StepRewardModel(3, method="exact", n_restarts=1)
    step.add(eps[:20], r[:20], raters="a")
    step.add(eps[20:], 2.0 * r[20:] + 3.0, raters="b")
    step.fit()
    step.save(tmp_path / "s.pt")
    q = [rng.normal(size=(4, 3)) for _ in range(10)]
    again = StepRewardModel.load(tmp_path / "s.pt")
    np.testing.assert_allclose(step.predict(q)[0].numpy(), again.predict(q)[0].numpy(), atol=1e-8)
