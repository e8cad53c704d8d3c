"""The inducing (DTC) posterior of GPRewardModel against closed forms and the exact path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arl_wrappers import GPRewardModel
from arl_wrappers.acquisition import EPD
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.inducing import greedy_inducing, low_rank_posterior


def _se(a: np.ndarray, b: np.ndarray, ls: float, os_: float) -> np.ndarray:
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return os_ * np.exp(-0.5 * d2 / ls**2)


def _data(n: int, d: int = 2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2.0, 2.0, size=(n, d))
    y = np.sin(2.0 * x[:, 0]) + 0.5 * np.cos(x[:, 1]) + 0.1 * rng.standard_normal(n)
    return x, y


def _model(x: np.ndarray, y: np.ndarray, ls: float = 0.7, **kw) -> GPRewardModel:
    m = GPRewardModel(x.shape[1], standardize=False, scale_outcomes=False, **kw)
    m.add(x, y)
    m.set_hyperparameters(lengthscale=ls, outputscale=1.3, noise=0.01)
    return m


def test_greedy_inducing_is_pivoted_cholesky() -> None:
    """The same pivots as a textbook dense pivoted Cholesky (largest residual first)."""
    x, _ = _data(60)
    k = _se(x, x, 0.7, 1.3)
    res, piv, rows = np.diag(k).copy(), [], []
    for _ in range(12):
        i = int(np.argmax(res))
        piv.append(i)
        r = k[i] - sum(rr * rr[i] for rr in rows)
        r = r / np.sqrt(res[i])
        rows.append(r)
        res = res - r * r
        res[piv] = -1.0
    kernel = lambda a, b: torch.as_tensor(_se(a.numpy(), b.numpy(), 0.7, 1.3))  # noqa: E731
    got = greedy_inducing(torch.as_tensor(x), kernel, 12, 1.3)
    assert got.tolist() == piv
    # stops early once every residual is ~0: duplicated points add nothing
    twice = torch.as_tensor(np.concatenate([x[:5], x[:5]]))
    assert len(greedy_inducing(twice, kernel, 10, 1.3)) == 5


def test_low_rank_posterior_matches_dtc_closed_form() -> None:
    """Mean and variance of the DTC predictive (Quiñonero-Candela & Rasmussen 2005)."""
    x, y = _data(80)
    z = x[:15]
    q = np.random.default_rng(1).uniform(-3, 3, size=(40, 2))
    ls, os_, beta = 0.7, 1.3, 0.01
    kzz, kzx, kqz = _se(z, z, ls, os_), _se(z, x, ls, os_), _se(q, z, ls, os_)
    sigma = np.linalg.inv(kzz + kzx @ kzx.T / beta)
    mean_ref = kqz @ sigma @ kzx @ y / beta
    q_qq = np.einsum("ij,jk,ik->i", kqz, np.linalg.inv(kzz), kqz)
    var_ref = os_ - q_qq + np.einsum("ij,jk,ik->i", kqz, sigma, kqz)
    post = low_rank_posterior(
        torch.as_tensor(kzz), torch.as_tensor(kzx), torch.as_tensor(y), beta, jitter=0.0
    )
    kzq = torch.as_tensor(kqz.T)
    mean = (kzq.T @ post.weights).numpy()
    var = os_ - ((post.root @ kzq) ** 2).sum(0).numpy()
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(var, var_ref, rtol=1e-7, atol=1e-8)


def test_inducing_on_every_rating_is_exact() -> None:
    """With M >= m the inducing points are the rated outcomes: the exact GP."""
    x, y = _data(50)
    q = np.random.default_rng(2).uniform(-3, 3, size=(30, 2))
    exact = _model(x, y, ls=0.3, method="exact")
    ind = _model(x, y, ls=0.3, method="inducing", n_inducing=50)
    assert len(ind._factor().points) == 50
    for a, b in zip(exact.predict(q), ind.predict(q), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    ce = exact.posterior(q).covariance()
    ci = ind.posterior(q).covariance()
    torch.testing.assert_close(ce, ci, rtol=1e-6, atol=1e-7)
    # EPD runs on the inducing posterior's covariance columns unchanged
    torch.testing.assert_close(EPD().score(exact, q), EPD().score(ind, q), rtol=1e-5, atol=1e-9)


def test_inducing_error_against_exact() -> None:
    """2,000 ratings, M = 256: std within 2 % of the prior std of the exact path."""
    x, y = _data(2000)
    q = np.random.default_rng(3).uniform(-2, 2, size=(500, 2))
    exact = _model(x, y, method="exact")
    ind = _model(x, y, method="inducing")
    me, se = exact.predict(q)
    mi, si = ind.predict(q)
    prior = 1.3**0.5
    assert float((si - se).abs().max()) <= 0.02 * prior
    assert float((mi - me).abs().max()) <= 0.02 * prior
    # and far from the data the DTC variance returns to the prior (SoR's would not)
    far = ind.predict(np.full((1, 2), 50.0))[1]
    assert float(far[0]) == pytest.approx(prior, rel=1e-9)


def test_auto_switches_at_max_exact_and_fits_on_a_subset() -> None:
    x, y = _data(120)
    small = GPRewardModel(2, max_exact=120, n_restarts=1)
    small.add(x, y)
    small.fit()
    assert isinstance(small._factor(), tuple) and not small.uses_inducing  # exact: (L, α)
    big = GPRewardModel(2, max_exact=100, fit_ratings=60, n_restarts=1)
    big.add(x, y)
    out = big.fit()
    assert not isinstance(big._factor(), tuple) and big.uses_inducing
    # the fit saw 60 ratings drawn with the model's seed: the same as a model given them
    keep = np.sort(np.random.default_rng([0, 120]).choice(120, 60, replace=False))
    ref = GPRewardModel(2, n_restarts=1)
    ref.observe(x)
    ref.add(x[keep], y[keep], observe=False)
    # the transforms stay those of all 120 ratings, as big's
    ref._x_shift, ref._x_scale = big._x_shift, big._x_scale
    ref._y_mean, ref._y_std = big._y_mean, big._y_std
    ref._refresh_transforms = lambda: None  # type: ignore[method-assign]
    ref_out = ref.fit()
    np.testing.assert_allclose(out["lengthscale"], ref_out["lengthscale"], rtol=1e-6)
    assert out["noise"] == pytest.approx(ref_out["noise"], rel=1e-6)


def test_inducing_state_round_trip(tmp_path) -> None:
    x, y = _data(40)
    ind = _model(x, y, method="inducing", n_inducing=10, max_exact=7, fit_ratings=20)
    path = tmp_path / "m.pt"
    ind.save(path)
    back = GPRewardModel.load(path)
    assert (back.method, back.n_inducing, back.max_exact, back.fit_ratings) == (
        "inducing",
        10,
        7,
        20,
    )
    q = np.zeros((3, 2))
    for a, b in zip(ind.predict(q), back.predict(q), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert "method" not in _model(x, y).state_dict()["config"]  # defaults stay unwritten


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "fast"}, "method: expected one of"),
        ({"n_inducing": 0}, "n_inducing: expected an int >= 1"),
        ({"max_exact": 1.5}, "max_exact: expected an int >= 1"),
        ({"fit_ratings": True}, "fit_ratings: expected an int >= 1"),
    ],
)
def test_bad_configuration_is_refused(kwargs, match) -> None:
    with pytest.raises(ConfigurationError, match=match):
        GPRewardModel(2, **kwargs)


def test_inducing_refuses_what_it_does_not_model() -> None:
    x, y = _data(10)
    model = GPRewardModel(2, method="inducing")
    model.add(x, y, raters="ann")
    with pytest.raises(ConfigurationError, match="method: 'inducing'.*comparisons"):
        model.add_comparisons(x[:2], x[2:4], [1.0, 0.0])
    with pytest.raises(ConfigurationError, match="several raters"):
        model.add(x[:2], y[:2], raters="bo")
    assert model.n_ratings == 10 and model.n_comparisons == 0  # nothing kept
    # auto stays exact for such answers
    auto = GPRewardModel(2, max_exact=5)
    auto.add(x, y, raters=["ann"] * 5 + ["bo"] * 5)
    auto.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.1)
    assert not auto.uses_inducing
