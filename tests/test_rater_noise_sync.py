"""The reference rater's noise is the likelihood's; tie fantasies; comparison inputs copied.

Closed-form references: the exact GP posterior with per-rater noises (numpy), the
tilted moments of a tie by dense quadrature (SciPy), and pair-EPD by a naive loop of
fantasies on a model that holds ratings only.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

import arl_wrappers as arl
from arl_wrappers import laplace
from arl_wrappers.acquisition import REPSPolicyUpdate
from arl_wrappers.pair_acquisition import PairEPD, candidate_pairs


def _rated(seed: int = 0, n: int = 8, **kwargs) -> tuple[arl.GPRewardModel, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    y = 10.0 * x[:, 0] + rng.normal(size=n)
    model = arl.GPRewardModel(2, n_restarts=1, **kwargs)
    model.add(x, y)
    model.fit()
    return model, x


def _closed_form_mean(model, x, y, noises, test):
    """Exact posterior mean y_mean + k*ᵀ (K + diag(β))⁻¹ (y − y_mean), user units."""
    ls = model.lengthscale.numpy()
    os_ = model.outputscale

    def k(a, b):
        d = (a[:, None, :] - b[None, :, :]) / ls
        return os_ * np.exp(-0.5 * (d**2).sum(-1))

    mean = float(np.mean(y)) if model.standardize else 0.0
    alpha = np.linalg.solve(k(x, x) + np.diag(noises), y - mean)
    return mean + k(test, x) @ alpha


def test_a_ratings_only_fit_gives_the_reference_rater_its_noise():
    model, _ = _rated()
    params = model.rater_parameters()[""]
    assert params["noise"] == pytest.approx(model.noise, rel=1e-12)
    assert model.comparison_noise == pytest.approx(model.noise, rel=1e-12)  # tied
    _, _, cnoise = model.difference_moments(
        model.as_outcomes([[0.0, 0.0]]), model.as_outcomes([[1.0, 1.0]])
    )
    assert cnoise == pytest.approx(model.noise, rel=1e-12)


@pytest.mark.parametrize("second", ["comparison", "rater"])
def test_a_far_away_answer_leaves_the_fitted_posterior_where_it_was(second):
    model, x = _rated()
    test = np.random.default_rng(1).normal(size=(5, 2))
    before = model.mean(test).numpy()
    y = model.train_ratings.numpy()
    expect = _closed_form_mean(model, x, y, np.full(len(y), model.noise), test)
    np.testing.assert_allclose(before, expect, rtol=1e-8, atol=1e-8)
    if second == "comparison":  # the model's posterior becomes the Laplace one
        model.add_comparisons([[1e5, 1e5]], [[-1e5, 1e5]], [1.0], observe=False)
    else:  # two raters: the general posterior with one noise per rater
        model.add([[1e5, -1e5]], [0.0], raters="bob", observe=False)
    np.testing.assert_allclose(model.mean(test).numpy(), before, rtol=1e-9, atol=1e-9)


def test_set_hyperparameters_noise_reaches_the_general_posterior():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(10, 2))
    y = 5.0 * np.sin(x[:, 0]) + rng.normal(size=10)
    raters = ["ann"] * 6 + ["bob"] * 4
    model = arl.GPRewardModel(2, rater_model="noise", n_restarts=1)
    model.add(x, y, raters=raters)
    model.fit()
    test = rng.normal(size=(4, 2))
    means = []
    for beta in (0.01, 1.0, 100.0):
        model.set_hyperparameters(noise=beta)
        params = model.rater_parameters()
        assert params["ann"]["noise"] == pytest.approx(beta, rel=1e-9)
        noises = np.array([params[r]["noise"] for r in raters])
        expect = _closed_form_mean(model, x, y, noises, test)
        got = model.mean(test).numpy()
        np.testing.assert_allclose(got, expect, rtol=1e-7, atol=1e-7)
        means.append(got)
    assert np.abs(means[0] - means[2]).max() > 0.1  # the noise mattered


def test_a_state_with_a_stale_reference_slot_is_mended_on_load():
    model, _ = _rated()
    state = model.state_dict()
    state["answers"]["rater_noise"] = state["answers"]["rater_noise"] * 50.0
    other = arl.GPRewardModel(2, n_restarts=1)
    other.load_state_dict(state)
    assert other.rater_parameters()[""]["noise"] == pytest.approx(model.noise, rel=1e-9)


def test_pair_epd_on_a_ratings_only_model_equals_the_naive_loop():
    model, _ = _rated(seed=4, n=6)  # fitted by the ratings-only path, then set
    model.set_hyperparameters(lengthscale=[1.0, 1.5], outputscale=100.0, noise=4.0)
    cands = np.random.default_rng(5).normal(size=(6, 2))
    pairs = candidate_pairs(len(cands))
    update = REPSPolicyUpdate(0.5)
    batched = PairEPD(kappa=0.0).score(model, cands, pairs, policy_update=update)
    w0 = update(model.mean(cands)[None, :])[0]
    naive = torch.zeros(len(pairs), dtype=torch.float64)
    for k, (i, j) in enumerate(pairs.tolist()):
        a, b = model.as_outcomes(cands[i : i + 1]), model.as_outcomes(cands[j : j + 1])
        mean, var, noise = model.difference_moments(a, b)
        p_a = float(stats.norm.cdf(float(mean[0]) / math.sqrt(2 * noise + float(var[0]))))
        for label, prob in ((1.0, p_a), (0.0, 1.0 - p_a)):
            w = update(model.condition_comparisons(a, b, [label]).mean(cands)[None, :])[0]
            naive[k] += prob * float((w * (w.log() - w0.log())).sum())
    assert float(naive.max()) > 1e-4  # the scores carry signal
    torch.testing.assert_close(batched, naive, rtol=1e-6, atol=1e-12)


def _tilted_tie_moments(m: float, v: float, n: float, d: float) -> tuple[float, float]:
    def dens(u: float) -> float:
        z = (u + d) / math.sqrt(n)
        return stats.norm.pdf(u, m, math.sqrt(v)) * math.sqrt(
            stats.norm.cdf(z) * stats.norm.cdf(-z)
        )

    lo, hi = m - 12 * math.sqrt(v), m + 12 * math.sqrt(v)
    kw = {"points": [-d] if lo < -d < hi else None, "limit": 500, "epsabs": 0.0}
    z0 = integrate.quad(dens, lo, hi, epsrel=1e-12, **kw)[0]
    m1 = integrate.quad(lambda u: u * dens(u), lo, hi, epsrel=1e-12, **kw)[0] / z0
    m2 = integrate.quad(lambda u: (u - m1) ** 2 * dens(u), lo, hi, epsrel=1e-12, **kw)[0] / z0
    return m1, m2


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_tie_moments_equal_dense_quadrature_for_narrow_and_wide_likelihoods():
    cases = [  # (mean, var, noise, delta): noise ≪ var is where prior-scaled nodes fail
        (0.5, 2.0, 0.02, 0.0),
        (0.3, 3.0, 2e-4, 0.0),
        (-2.0, 4.0, 1e-4, 1.0),
        (0.0, 1.0, 1.0, 0.0),
        (1.3, 0.2, 5.0, 0.4),
        (0.1, 1e-3, 1.0, 0.0),
        (3.0, 1.0, 0.5, -0.5),
    ]
    t = torch.tensor(cases, dtype=torch.float64).T
    _, _, new_mean = laplace.moment_matched_site(t[0], t[1], t[2], torch.full_like(t[0], 0.5), t[3])
    for k, case in enumerate(cases):
        m1, m2 = _tilted_tie_moments(*case)
        assert float(new_mean[k]) == pytest.approx(m1, abs=1e-9 * math.sqrt(m2))


def test_a_fantasised_tie_moves_the_difference_to_its_tilted_mean():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(6, 2))
    model = arl.GPRewardModel(2)
    model.add(x, 30.0 * x[:, 1])
    model.set_hyperparameters(lengthscale=[1.0, 1.5], outputscale=400.0, noise=1.0)
    a, b = model.as_outcomes(rng.normal(size=(1, 2))), model.as_outcomes(rng.normal(size=(1, 2)))
    mean, var, noise = model.difference_moments(a, b)
    fant = model.condition_comparisons(a, b, [0.5])
    got = fant.mean(torch.cat([a, b])).numpy()
    m1, _ = _tilted_tie_moments(float(mean[0]), float(var[0]), 2.0 * noise, 0.0)
    assert got[0] - got[1] == pytest.approx(m1, rel=1e-7, abs=1e-7)
    assert abs(m1) < 0.5 * abs(float(mean[0]))  # a tie pulls the difference towards 0


def test_a_comparison_fantasy_on_an_empty_model_is_a_default_rater_answer():
    model = arl.GPRewardModel(2)
    model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.1)
    a, b = model.as_outcomes([[0.0, 0.0]]), model.as_outcomes([[1.0, 0.0]])
    mean, var, noise = model.difference_moments(a, b)
    fant = model.condition_comparisons(a, b, [1.0])
    assert fant.raters == [""]
    s = math.sqrt(2.0 * noise + float(var[0]))
    z = float(mean[0]) / s
    expect = float(mean[0]) + float(var[0]) * stats.norm.pdf(z) / stats.norm.cdf(z) / s
    got = fant.mean(torch.cat([a, b])).numpy()
    assert got[0] - got[1] == pytest.approx(expect, rel=1e-9)


def test_add_comparisons_keeps_its_own_copy_of_the_inputs():
    model = arl.GPRewardModel(2)
    a = torch.zeros(1, 2, dtype=torch.float64)
    b = torch.ones(1, 2, dtype=torch.float64)
    model.add_comparisons(a, b, [1.0])
    a.fill_(7.0)
    b.fill_(7.0)
    stored_a, stored_b, _ = model.train_comparisons
    assert stored_a.tolist() == [[0.0, 0.0]]
    assert stored_b.tolist() == [[1.0, 1.0]]


def test_a_comparison_fantasy_is_refused_by_the_inducing_posterior():
    rng = np.random.default_rng(7)
    model = arl.GPRewardModel(2, method="inducing", n_inducing=4)
    model.add(rng.normal(size=(6, 2)), rng.normal(size=6))
    a, b = model.as_outcomes([[0.0, 0.0]]), model.as_outcomes([[1.0, 0.0]])
    with pytest.raises(arl.errors.ConfigurationError, match="^method: 'inducing' takes"):
        model.condition_comparisons(a, b, [1.0])


def _compared(seed: int = 0, n: int = 12) -> arl.GPRewardModel:
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(-2, 2, size=(2, n, 2))
    labels = (3 * np.sin(2 * a[:, 0]) + a[:, 1] > 3 * np.sin(2 * b[:, 0]) + b[:, 1]).astype(float)
    model = arl.GPRewardModel(2, n_restarts=3)
    model.add_comparisons(a, b, labels)
    return model


def _conditioned_vs_closed_form(model: arl.GPRewardModel) -> tuple[np.ndarray, np.ndarray]:
    """condition() on one rating against the Gaussian update with β = ``model.noise``."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-2, 2, size=(4, 2))
    post = model.posterior(pts)
    mu, cov = post.mean.numpy(), post.covariance().numpy()
    y0 = mu[0] + 1.0
    closed = mu + cov[:, 0] / (cov[0, 0] + model.noise) * (y0 - mu[0])
    return model.condition(pts[:1], np.array([y0])).mean(pts).numpy(), closed


def test_a_comparisons_only_fit_leaves_the_rating_noise_where_it_was():
    # the restarts once left model.noise at the last random start's value while the
    # rater's slot (what the next rating is modelled with) kept its own
    model = _compared()
    before = model.noise
    model.fit()
    assert model.noise == before
    assert model.rater_parameters()[""]["noise"] == pytest.approx(model.noise, rel=1e-12)
    got, closed = _conditioned_vs_closed_form(model)
    np.testing.assert_allclose(got, closed, rtol=1e-9, atol=1e-9)


def test_set_hyperparameters_noise_reaches_every_rater_before_any_rating():
    model = _compared()
    model.add_comparisons([[0.5, 0.5]], [[-0.5, 0.0]], [1.0], raters="bob")
    model.fit()
    model.set_hyperparameters(noise=2.0)
    params = model.rater_parameters()
    assert [params[r]["noise"] for r in ("", "bob")] == pytest.approx([2.0, 2.0], rel=1e-12)
    got, closed = _conditioned_vs_closed_form(model)
    np.testing.assert_allclose(got, closed, rtol=1e-9, atol=1e-9)


def test_a_new_comparers_default_noise_does_not_depend_on_the_order_of_answers():
    # its default β_c is ``comparison_noise`` in internal units; it was divided by the
    # rating scale² of the moment the rater was first seen (1 or 1249 rating units²)
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, size=(10, 2))
    y = 50.0 * np.sin(x[:, 0]) + rng.normal(size=10)
    a, b = rng.uniform(-2, 2, size=(2, 4, 2))
    labels = np.array([1.0, 0.0, 1.0, 0.5])
    test = rng.uniform(-2, 2, size=(3, 2))
    got = []
    for ratings_first in (True, False):
        model = arl.GPRewardModel(2, seed=0)
        if ratings_first:
            model.add(x, y, raters="alice")
        model.add_comparisons(a, b, labels, raters="carol")
        if not ratings_first:
            model.add(x, y, raters="alice")
        model.set_hyperparameters(lengthscale=[1.0, 1.0], outputscale=1000.0, noise=4.0)
        cnoise = model.rater_parameters()["carol"]["comparison_noise"]
        assert cnoise == pytest.approx(model.rating_scale**2, rel=1e-9)  # 1 internal unit²
        got.append(model.mean(test).numpy())
    np.testing.assert_allclose(got[0], got[1], rtol=1e-9, atol=1e-9)
