"""GPRewardModel against the closed-form GP of paper Section 2.1 and synthetic truth."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from arl_wrappers import GPRewardModel
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    NotFittedError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.reward_model import NumericalWarning


def se_kernel(a: np.ndarray, b: np.ndarray, ls: np.ndarray, os_: float) -> np.ndarray:
    diff = (a[:, None, :] - b[None, :, :]) / ls
    return os_ * np.exp(-0.5 * (diff**2).sum(-1))


def closed_form(x, y, q, ls, os_, beta, prior_mean=0.0):
    """μ = m + kᵀK⁻¹(y − m), σ² = k(o,o) − kᵀK⁻¹k (+β for a rating), with K = k(X,X) + βI."""
    k_xx = se_kernel(x, x, ls, os_) + beta * np.eye(len(x))
    k_xq = se_kernel(x, q, ls, os_)
    mean = prior_mean + k_xq.T @ np.linalg.solve(k_xx, y - prior_mean)
    var = os_ - np.einsum("ij,ij->j", k_xq, np.linalg.solve(k_xx, k_xq))
    return mean, var


@pytest.fixture
def data():
    rng = np.random.default_rng(1)
    x = rng.uniform(-2, 2, size=(30, 3))
    y = np.sin(x).sum(1) * 50 + 100 + rng.normal(0, 5, size=30)
    q = rng.uniform(-2.5, 2.5, size=(40, 3))
    return x, y, q


def test_textbook_formulas_without_scaling(data):
    x, y, q = data
    model = GPRewardModel(3, standardize=False, scale_outcomes=False)
    model.add(x, y)
    ls, os_, beta = np.array([0.7, 1.3, 2.0]), 900.0, 16.0
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=beta)
    mean, std = model.predict(q)
    mean_n, std_n = model.predict(q, observation_noise=True)
    ref_mean, ref_var = closed_form(x, y, q, ls, os_, beta)
    assert mean.dtype == torch.float64 and mean.shape == (40,)
    np.testing.assert_allclose(mean.numpy(), ref_mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(std.numpy() ** 2, ref_var, rtol=0, atol=1e-8)
    np.testing.assert_allclose(std_n.numpy() ** 2, ref_var + beta, rtol=0, atol=1e-8)
    np.testing.assert_allclose(model.mean(q).numpy(), ref_mean, rtol=0, atol=1e-8)


def test_scaling_and_standardising_answer_in_user_units(data):
    """Internal transforms are exact re-parameterisations: predictions are the closed form
    of a GP with a constant prior mean (the frozen mean rating) and user-unit hypers."""
    x, y, q = data
    model = GPRewardModel(3, standardize=True, scale_outcomes=True)
    model.observe(q)  # unrated outcomes feed the scaling statistics
    model.add(x, y)
    model.fit()
    ls = model.lengthscale.numpy()
    mean, std = model.predict(q)
    ref_mean, ref_var = closed_form(x, y, q, ls, model.outputscale, model.noise, y.mean())
    np.testing.assert_allclose(mean.numpy(), ref_mean, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(std.numpy() ** 2, ref_var, rtol=1e-8, atol=1e-7)
    # the outcome scaling used all observed outcomes, not only the rated ones
    allx = np.vstack([q, x])
    np.testing.assert_allclose(model._x_shift.numpy(), allx.mean(0), atol=1e-12)
    np.testing.assert_allclose(model._x_scale.numpy(), allx.std(0, ddof=1), atol=1e-12)


def test_observe_between_fits_does_not_move_predictions(data):
    x, y, q = data
    model = GPRewardModel(3)
    model.add(x, y)
    model.fit()
    before = model.predict(q)[0]
    model.observe(q * 10.0)
    after = model.predict(q)[0]
    torch.testing.assert_close(before, after, rtol=0, atol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hyperparameter_recovery_200_points(seed):
    """Data drawn from a GP with known hypers: ML estimates land near the truth.

    Tolerance: lengthscales within 25 %, β and θ0² within a factor 2 of the truth with
    200 points. Over seeds 0-9 the ratios estimate/truth were 0.83-1.12 (lengthscales),
    0.57-1.23 (β) and 0.68-1.28 (θ0²): the estimator's own spread at this n.
    """
    rng = np.random.default_rng(seed)
    d, n = 3, 200
    ls, os_, beta = np.array([0.6, 1.2, 2.5]), 4.0, 0.09
    x = rng.uniform(-3, 3, size=(n, d))
    f = np.linalg.cholesky(se_kernel(x, x, ls, os_) + 1e-8 * np.eye(n)) @ rng.standard_normal(n)
    y = f + np.sqrt(beta) * rng.standard_normal(n)
    model = GPRewardModel(d, seed=seed)
    model.add(x, y)
    model.fit()
    np.testing.assert_allclose(model.lengthscale.numpy(), ls, rtol=0.25)
    assert beta / 2 < model.noise < beta * 2
    assert os_ / 2 < model.outputscale < os_ * 2


def test_fit_optimizers_agree(data):
    x, y, _ = data
    fits = {}
    for optimizer in ("scipy", "torch"):
        model = GPRewardModel(3, optimizer=optimizer, n_restarts=2)
        model.add(x, y)
        fits[optimizer] = model.fit()
    assert fits["scipy"]["mll"] == pytest.approx(fits["torch"]["mll"], abs=1e-4)


_PRIORS = {"lengthscale": (0.5, 0.6), "outputscale": (0.0, 1.0), "noise": (-2.0, 0.8)}


def _log_lognormal(theta: np.ndarray, loc: float, scale: float) -> float:
    """Σ log density of LogNormal(loc, scale) at θ (a density in θ, not in log θ)."""
    z = (np.log(theta) - loc) / scale
    return float(np.sum(-np.log(theta) - np.log(scale * np.sqrt(2 * np.pi)) - 0.5 * z**2))


def test_hyperpriors_give_the_map_estimate():
    """With log-normal hyper-priors, ``fit`` maximises log N(y | 0, K + βI) + Σ log p(θ)
    (the MAP): equal to a SciPy optimisation of the closed-form objective, and
    different from the ML-II fit on 6 ratings (where the priors matter)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(4)
    x = rng.uniform(-1, 1, size=(6, 2))
    y = np.sin(2 * x[:, 0]) + 0.3 * x[:, 1] + 0.1 * rng.normal(size=6)

    def neg_map(log_theta: np.ndarray) -> float:
        ls, os_, beta = np.exp(log_theta[:2]), np.exp(log_theta[2]), np.exp(log_theta[3])
        k = se_kernel(x, x, ls, os_) + beta * np.eye(6)
        _, logdet = np.linalg.slogdet(k)
        loglik = -0.5 * (y @ np.linalg.solve(k, y) + logdet + 6 * np.log(2 * np.pi))
        prior = (
            _log_lognormal(ls, *_PRIORS["lengthscale"])
            + _log_lognormal(np.array([os_]), *_PRIORS["outputscale"])
            + _log_lognormal(np.array([beta]), *_PRIORS["noise"])
        )
        return -(loglik + prior)

    starts = [np.log([0.5, 0.5, 1.0, 0.1]), np.log([2.0, 1.0, 0.5, 0.5]), np.zeros(4)]
    ref = min(
        (
            minimize(
                neg_map,
                s0,
                method="Nelder-Mead",
                options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 20000},
            )
            for s0 in starts
        ),
        key=lambda r: r.fun,
    )
    fits = {}
    for priors in (_PRIORS, None):
        model = GPRewardModel(
            2,
            standardize=False,
            scale_outcomes=False,
            n_restarts=3,
            noise_floor=1e-6,
            hyperpriors=priors,
        )
        model.add(x, y)
        fits[priors is None] = model.fit()
    got = np.log([*fits[False]["lengthscale"], fits[False]["outputscale"], fits[False]["noise"]])
    np.testing.assert_allclose(got, ref.x, atol=2e-3)
    assert fits[False]["mll"] * 6 == pytest.approx(-ref.fun, abs=1e-6)
    ml2 = np.log([*fits[True]["lengthscale"], fits[True]["outputscale"], fits[True]["noise"]])
    assert np.max(np.abs(ml2 - got)) > 0.1


def test_hyperpriors_survive_save_and_condition(tmp_path, data):
    x, y, q = data
    model = GPRewardModel(3, hyperpriors=_PRIORS)
    model.add(x, y)
    model.fit()
    model.save(tmp_path / "m.pt")
    loaded = GPRewardModel.load(tmp_path / "m.pt")
    assert loaded.hyperpriors == _PRIORS
    assert loaded.fit()["mll"] == pytest.approx(model.fit()["mll"], abs=1e-8)
    assert model.condition(q[:1], np.array([0.0])).hyperpriors == _PRIORS


def test_save_load_round_trip(tmp_path, data):
    x, y, q = data
    model = GPRewardModel(3)
    model.observe(q)
    model.add(x, y, observe=False)
    model.fit()
    path = tmp_path / "model.pt"
    model.save(path)
    loaded = GPRewardModel.load(path)
    for a, b in zip(model.predict(q), loaded.predict(q), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(model.lengthscale, loaded.lengthscale)
    assert loaded.noise == pytest.approx(model.noise, rel=1e-12)
    assert loaded.n_ratings == 30 and loaded.n_observed == model.n_observed
    (tmp_path / "junk.pt").write_text("not a model")
    with pytest.raises(StoreError, match="path"):
        GPRewardModel.load(tmp_path / "junk.pt")


@pytest.mark.parametrize("standardize", [False, True])
def test_condition_equals_rebuilt_model(data, standardize):
    x, y, q = data
    model = GPRewardModel(3, standardize=standardize, scale_outcomes=standardize)
    model.add(x[:25], y[:25])
    model.fit()
    fant = model.condition(x[25:], y[25:])
    assert model.n_ratings == 25 and fant.n_ratings == 30  # self unchanged
    prior_mean = y[:25].mean() if standardize else 0.0
    ref_mean, ref_var = closed_form(
        x, y, q, model.lengthscale.numpy(), model.outputscale, model.noise, prior_mean
    )
    mean, std = fant.predict(q)
    np.testing.assert_allclose(mean.numpy(), ref_mean, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(std.numpy() ** 2, ref_var, rtol=1e-8, atol=1e-7)
    # the same as rebuilding a model with the fantasy's hyper-parameters (no re-fit)
    rebuilt = GPRewardModel(3, standardize=False, scale_outcomes=False)
    rebuilt.add(x, y - prior_mean)
    rebuilt.set_hyperparameters(model.lengthscale, model.outputscale, model.noise)
    np.testing.assert_allclose(
        rebuilt.predict(q)[0].numpy() + prior_mean, mean.numpy(), rtol=1e-9, atol=1e-7
    )


def test_posterior_covariance_columns(data):
    x, y, q = data
    model = GPRewardModel(3, standardize=False, scale_outcomes=False)
    model.add(x, y)
    ls, os_, beta = np.array([1.0, 0.5, 2.0]), 100.0, 4.0
    model.set_hyperparameters(ls, os_, beta)
    post = model.posterior(q)
    kxx = se_kernel(x, x, ls, os_) + beta * np.eye(len(x))
    kxq = se_kernel(x, q, ls, os_)
    ref = se_kernel(q, q, ls, os_) - kxq.T @ np.linalg.solve(kxx, kxq)
    np.testing.assert_allclose(post.covariance().numpy(), ref, atol=1e-8)
    cols = torch.tensor([3, 0, 17])
    np.testing.assert_allclose(post.covariance(cols).numpy(), ref[:, [3, 0, 17]], atol=1e-8)
    block = post.covariance(slice(2, 9), rows=cols)
    assert block.is_contiguous()
    np.testing.assert_allclose(block.numpy(), ref[[3, 0, 17], 2:9], atol=1e-8)
    np.testing.assert_allclose(post.variance.numpy(), np.diag(ref), atol=1e-8)
    assert post.noise == pytest.approx(beta)


def test_prior_before_any_rating():
    model = GPRewardModel(2, standardize=False)
    model.set_hyperparameters(outputscale=9.0)
    mean, std = model.predict(np.zeros((4, 2)))
    assert torch.all(mean == 0) and torch.allclose(std, torch.full((4,), 3.0, dtype=torch.float64))


def test_non_positive_definite_kernel_recovers_with_jitter():
    model = GPRewardModel(2, standardize=False, scale_outcomes=False, noise_floor=1e-300)
    x = np.repeat(np.array([[0.0, 0.0], [1e-9, 0.0]]), 40, axis=0)
    model.add(x, np.ones(80))
    model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=1e-300)
    with pytest.warns(NumericalWarning, match="jitter"):
        mean, _ = model.predict(np.array([[0.0, 0.0]]))
    assert float(mean[0]) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize(
    ("call", "exc", "argument"),
    [
        (lambda m: m.add(np.zeros((3, 2)), np.zeros(3)), ShapeError, "outcomes"),
        (lambda m: m.add(np.zeros((3, 3)), np.zeros(4)), ShapeError, "ratings"),
        (lambda m: m.add(np.full((1, 3), np.nan), [1.0]), ValueRangeError, "outcomes"),
        (lambda m: m.add(np.zeros((1, 3)), [np.inf]), ValueRangeError, "ratings"),
        (lambda m: m.add(np.zeros((0, 3)), []), ValueRangeError, "outcomes"),
        (lambda m: m.predict(np.zeros((2, 2, 3))), ShapeError, "outcomes"),
        (lambda m: m.predict(torch.zeros(2, 4)), ShapeError, "outcomes"),
        (lambda m: m.predict(torch.full((2, 3), float("nan"))), ValueRangeError, "outcomes"),
        (lambda m: m.observe("abc"), ValueRangeError, "outcomes"),
        (lambda m: m.fit(), NotFittedError, "fit"),
        (lambda m: m.set_hyperparameters(noise=-1.0), ValueRangeError, "noise"),
        (lambda m: m.set_hyperparameters(lengthscale=[1.0, 2.0]), ShapeError, "lengthscale"),
        (lambda m: m.set_hyperparameters(lengthscale=0.0), ValueRangeError, "lengthscale"),
        (lambda m: m.condition(np.zeros((1, 3)), [1.0, 2.0]), ShapeError, "ratings"),
    ],
)
def test_bad_input_names_the_argument(call, exc, argument):
    model = GPRewardModel(3)
    with pytest.raises(exc, match=argument) as info:
        call(model)
    assert isinstance(info.value, ARLError)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"outcome_dim": 0}, "outcome_dim"),
        ({"outcome_dim": 2, "n_restarts": 0}, "n_restarts"),
        ({"outcome_dim": 2, "optimizer": "adam"}, "optimizer"),
        ({"outcome_dim": 2, "device": "nonsense"}, "device"),
        ({"outcome_dim": 2, "noise_floor": 0.0}, "noise_floor"),
        ({"outcome_dim": 2, "hyperpriors": [(0.0, 1.0)]}, "hyperpriors"),
        ({"outcome_dim": 2, "hyperpriors": {"period": (0.0, 1.0)}}, "hyperpriors"),
        ({"outcome_dim": 2, "hyperpriors": {"noise": (0.0, 0.0)}}, "hyperpriors"),
        ({"outcome_dim": 2, "hyperpriors": {"noise": 1.0}}, "hyperpriors"),
    ],
)
def test_bad_configuration(kwargs, argument):
    with pytest.raises(ARLError, match=argument):
        GPRewardModel(**kwargs)


def test_single_outcome_vector_is_one_row():
    model = GPRewardModel(3, standardize=False, scale_outcomes=False)
    model.add(np.array([0.1, 0.2, 0.3]), [5.0])
    assert model.n_ratings == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mean, _ = model.predict(np.array([0.1, 0.2, 0.3]))
    assert mean.shape == (1,)


def test_repr_and_config_errors_are_arl_errors():
    assert "GPRewardModel(outcome_dim=2" in repr(GPRewardModel(2))
    assert issubclass(ConfigurationError, ARLError)
