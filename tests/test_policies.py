"""Tests of the Gaussian search distributions against explicit formulas and SciPy."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import linalg
from scipy.stats import multivariate_normal

from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search import GaussianPolicy, LinearGaussianPolicy, gaussian_kl


def random_spd(rng: np.random.Generator, d: int) -> np.ndarray:
    M = rng.normal(size=(d, d))
    return M @ M.T + 0.5 * np.eye(d)


def scipy_kl(m0, S0, m1, S1) -> float:
    d = m0.shape[0]
    S1_inv = linalg.inv(S1)
    diff = m1 - m0
    return 0.5 * (
        np.trace(S1_inv @ S0)
        + diff @ S1_inv @ diff
        - d
        + np.linalg.slogdet(S1)[1]
        - np.linalg.slogdet(S0)[1]
    )


def is_spd(C: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return False
    return bool(np.allclose(C, C.T))


# --------------------------------------------------------------------------------------
# GaussianPolicy: density, entropy, KL
# --------------------------------------------------------------------------------------


def test_log_prob_and_entropy_match_scipy():
    rng = np.random.default_rng(0)
    for d in (1, 3, 7):
        mean, cov = rng.normal(size=d), random_spd(rng, d)
        pol = GaussianPolicy(mean, cov)
        x = rng.normal(size=(20, d)) * 2
        ref = multivariate_normal(mean, cov)
        np.testing.assert_allclose(pol.log_prob(x), ref.logpdf(x).reshape(-1), rtol=1e-12)
        assert pol.entropy() == pytest.approx(ref.entropy(), rel=1e-12)
        np.testing.assert_allclose(pol.cov, cov, rtol=1e-12, atol=1e-13)
    # a single (d,) vector counts as one row
    assert pol.log_prob(x[0]).shape == (1,)


def test_kl_closed_form_vs_scipy_and_monte_carlo():
    rng = np.random.default_rng(1)
    d = 4
    m0, S0 = rng.normal(size=d), random_spd(rng, d)
    m1, S1 = rng.normal(size=d), random_spd(rng, d)
    p0, p1 = GaussianPolicy(m0, S0), GaussianPolicy(m1, S1)
    kl = p0.kl(p1)
    assert kl == pytest.approx(scipy_kl(m0, S0, m1, S1), rel=1e-10)
    assert gaussian_kl(m0, S0, m1, S1) == pytest.approx(kl, rel=1e-12)
    assert p0.kl(p0) == pytest.approx(0.0, abs=1e-12)
    # Monte-Carlo: E_p0[log p0 - log p1]
    x = p0.sample(200_000, np.random.default_rng(2))
    diff = p0.log_prob(x) - p1.log_prob(x)
    se = diff.std() / math.sqrt(diff.size)
    assert abs(diff.mean() - kl) < 4 * se


def test_sample_moments():
    rng = np.random.default_rng(3)
    mean, cov = np.array([1.0, -2.0, 0.5]), random_spd(rng, 3)
    x = GaussianPolicy(mean, cov).sample(100_000, np.random.default_rng(4))
    assert x.shape == (100_000, 3)
    np.testing.assert_allclose(x.mean(axis=0), mean, atol=0.03)
    np.testing.assert_allclose(np.cov(x.T), cov, atol=0.05 * np.abs(cov).max())
    # the same seed gives the same samples
    pol = GaussianPolicy(mean, cov)
    np.testing.assert_array_equal(
        pol.sample(5, np.random.default_rng(9)), pol.sample(5, np.random.default_rng(9))
    )
    assert pol.sample(0, rng).shape == (0, 3)


# --------------------------------------------------------------------------------------
# GaussianPolicy: weighted ML fit
# --------------------------------------------------------------------------------------


def explicit_weighted_ml(x: np.ndarray, w: np.ndarray, unbiased: bool):
    mu = sum(wi * xi for wi, xi in zip(w, x, strict=True)) / w.sum()
    S = sum(wi * np.outer(xi - mu, xi - mu) for wi, xi in zip(w, x, strict=True))
    Z = (w.sum() ** 2 - (w**2).sum()) / w.sum() if unbiased else w.sum()
    return mu, S / Z


@pytest.mark.parametrize("unbiased", [True, False])
def test_fit_matches_explicit_formula(unbiased):
    rng = np.random.default_rng(5)
    x = rng.normal(size=(40, 3)) @ random_spd(rng, 3)
    w = rng.exponential(size=40) * 17.0  # unnormalised
    pol = GaussianPolicy(np.zeros(3), np.eye(3)).fit(x, w, unbiased=unbiased, ridge=0.0)
    mu, S = explicit_weighted_ml(x, w, unbiased)
    np.testing.assert_allclose(pol.mean, mu, rtol=1e-12)
    np.testing.assert_allclose(pol.cov, S, rtol=1e-10, atol=1e-12)
    n_eff = w.sum() ** 2 / (w**2).sum()
    assert pol.last_fit["n_eff"] == pytest.approx(n_eff, rel=1e-12)
    assert pol.last_fit["cov_updated"] is True
    # the default ridge adds ridge * mean(diag S) to the diagonal
    pol2 = GaussianPolicy(np.zeros(3), np.eye(3)).fit(x, w, unbiased=unbiased, ridge=1e-3)
    lam = 1e-3 * np.mean(np.diag(S))
    np.testing.assert_allclose(pol2.cov, S + lam * np.eye(3), rtol=1e-10)
    assert pol2.last_fit["jitter"] == pytest.approx(lam, rel=1e-12)


def test_fit_uniform_weights_equals_numpy_mean_and_cov():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(25, 4))
    pol = GaussianPolicy(np.zeros(4), np.eye(4))
    pol.fit(x, np.ones(25), ridge=0.0)
    np.testing.assert_allclose(pol.mean, x.mean(axis=0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pol.cov, np.cov(x.T), rtol=1e-10, atol=1e-14)
    pol.fit(x, np.full(25, 0.3), unbiased=False, ridge=0.0)
    np.testing.assert_allclose(pol.cov, np.cov(x.T, bias=True), rtol=1e-10, atol=1e-14)


def test_fit_with_collapsed_weights_stays_positive_definite():
    rng = np.random.default_rng(7)
    x = rng.normal(size=(10, 3))
    w = np.zeros(10)
    w[4] = 1.0
    old_cov = random_spd(rng, 3)
    pol = GaussianPolicy(np.zeros(3), old_cov).fit(x, w)
    np.testing.assert_allclose(pol.mean, x[4])
    assert pol.last_fit["cov_updated"] is False  # n_eff = 1 < min_ess: old cov kept
    np.testing.assert_allclose(pol.cov, old_cov, rtol=1e-12)
    # forcing the update anyway (min_ess=0): S = 0, jitter from the old covariance scale
    pol = GaussianPolicy(np.zeros(3), old_cov).fit(x, w, min_ess=0.0)
    assert is_spd(pol.cov) and pol.last_fit["cov_updated"]
    # nearly collapsed (REPS with a loose bound): still SPD
    w = np.full(10, 1e-14)
    w[2] = 1.0
    pol = GaussianPolicy(np.zeros(3), old_cov).fit(x, w, min_ess=0.0)
    assert is_spd(pol.cov)
    # fewer effective samples than dimensions: rank-deficient S made SPD by the ridge
    x = rng.normal(size=(3, 6))
    pol = GaussianPolicy(np.zeros(6), np.eye(6)).fit(x, np.ones(3))
    assert is_spd(pol.cov)
    assert np.linalg.eigvalsh(pol.cov).min() > 0


def test_state_dict_round_trip_and_copy():
    rng = np.random.default_rng(8)
    pol = GaussianPolicy(rng.normal(size=3), random_spd(rng, 3))
    state = pol.state_dict()
    back = GaussianPolicy.from_state_dict(state)
    np.testing.assert_allclose(back.mean, pol.mean, rtol=0)
    np.testing.assert_allclose(back.cov, pol.cov, rtol=1e-14)
    # JSON-style lists work too
    as_json = json.loads(json.dumps({k: np.asarray(v).tolist() for k, v in state.items()}))
    as_json["kind"] = "GaussianPolicy"
    np.testing.assert_allclose(GaussianPolicy.from_state_dict(as_json).cov, pol.cov)
    # copies and state dicts are independent of the policy
    cp = pol.copy()
    state["mean"][0] = 99.0
    pol.fit(rng.normal(size=(20, 3)), np.ones(20))
    assert not np.allclose(cp.mean, pol.mean)
    assert back.mean[0] != 99.0
    with pytest.raises(ConfigurationError, match="state"):
        GaussianPolicy.from_state_dict({"kind": "LinearGaussianPolicy", "mean": [0], "cov": [[1]]})
    with pytest.raises(ConfigurationError, match="state"):
        GaussianPolicy.from_state_dict({"mean": [0.0]})


@pytest.mark.parametrize(
    ("mean", "cov", "exc", "name"),
    [
        ([0.0, float("nan")], np.eye(2), ValueRangeError, "mean"),
        ([0.0, 0.0], np.eye(3), ShapeError, "cov"),
        ([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]], ValueRangeError, "cov"),  # indefinite
        ([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]], ValueRangeError, "cov"),  # asymmetric
        ([0.0, 0.0], [[1.0, np.inf], [np.inf, 1.0]], ValueRangeError, "cov"),
        (np.zeros((2, 2)), np.eye(2), ShapeError, "mean"),
    ],
)
def test_gaussian_policy_bad_construction(mean, cov, exc, name):
    with pytest.raises(exc, match=name) as info:
        GaussianPolicy(mean, cov)
    assert isinstance(info.value, ARLError)


def test_gaussian_policy_bad_calls():
    pol = GaussianPolicy(np.zeros(2), np.eye(2))
    x = np.random.default_rng(0).normal(size=(5, 2))
    with pytest.raises(ConfigurationError, match="rng"):
        pol.sample(3, 0)
    with pytest.raises(ValueRangeError, match="n"):
        pol.sample(-1, np.random.default_rng(0))
    with pytest.raises(ShapeError, match="omega"):
        pol.log_prob(np.zeros((4, 3)))
    with pytest.raises(ShapeError, match="weights"):
        pol.fit(x, np.ones(4))
    with pytest.raises(ValueRangeError, match="weights"):
        pol.fit(x, -np.ones(5))
    with pytest.raises(ValueRangeError, match="weights"):
        pol.fit(x, np.zeros(5))
    with pytest.raises(ValueRangeError, match="weights"):
        pol.fit(x, [1, 1, 1, 1, np.nan])
    with pytest.raises(ValueRangeError, match="omega"):
        pol.fit(np.full((5, 2), np.inf), np.ones(5))
    with pytest.raises(ValueRangeError, match="ridge"):
        pol.fit(x, np.ones(5), ridge=-1.0)
    with pytest.raises(ShapeError, match="other"):
        pol.kl(GaussianPolicy(np.zeros(3), np.eye(3)))
    with pytest.raises(ShapeError, match="mean1"):
        gaussian_kl(np.zeros(2), np.eye(2), np.zeros(3), np.eye(3))
    with pytest.raises(ValueRangeError, match="cov1"):
        gaussian_kl(np.zeros(2), np.eye(2), np.zeros(2), -np.eye(2))


# --------------------------------------------------------------------------------------
# LinearGaussianPolicy
# --------------------------------------------------------------------------------------


def test_linear_gaussian_fit_recovers_noiseless_linear_map():
    rng = np.random.default_rng(10)
    d, k, n = 3, 2, 30
    a, A = rng.normal(size=d), rng.normal(size=(d, k))
    s = rng.uniform(-1, 1, size=(n, k))
    omega = a + s @ A.T
    pol = LinearGaussianPolicy(np.zeros(d), np.zeros((d, k)), np.eye(d))
    pol.fit(omega, s, rng.exponential(size=n), reg=0.0)
    np.testing.assert_allclose(pol.a, a, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pol.A, A, rtol=1e-10, atol=1e-12)
    assert is_spd(pol.cov)  # residuals are 0: the jitter keeps it SPD
    np.testing.assert_allclose(pol.mean(s), omega, atol=1e-10)
    # the default (small) ridge only shrinks A a little
    pol.fit(omega, s, np.ones(n))
    np.testing.assert_allclose(pol.A, A, rtol=1e-4, atol=1e-5)


def test_linear_gaussian_fit_matches_normal_equations():
    rng = np.random.default_rng(11)
    d, k, n = 2, 3, 50
    s = rng.normal(size=(n, k))
    omega = rng.normal(size=(n, d)) + s @ rng.normal(size=(d, k)).T
    w = rng.exponential(size=n)
    reg = 0.05
    pol = LinearGaussianPolicy(np.zeros(d), np.zeros((d, k)), np.eye(d))
    pol.fit(omega, s, w, reg=reg, ridge=0.0)
    p = w / w.sum()
    Psi = np.concatenate([np.ones((n, 1)), s], axis=1)
    I_reg = np.diag([0.0] + [1.0] * k)  # bias unregularised
    Wt = np.linalg.solve(Psi.T @ (p[:, None] * Psi) + reg * I_reg, Psi.T @ (p[:, None] * omega))
    np.testing.assert_allclose(pol.W, Wt.T, rtol=1e-9, atol=1e-12)
    # covariance from the residuals of the NEW W, unbiased Z
    E = omega - Psi @ Wt
    S = (p[:, None] * E).T @ E / (1 - (p**2).sum())
    np.testing.assert_allclose(pol.cov, S, rtol=1e-9)


def test_linear_gaussian_log_prob_sample_kl():
    rng = np.random.default_rng(12)
    d, k = 3, 2
    a, A, cov = rng.normal(size=d), rng.normal(size=(d, k)), random_spd(rng, d)
    pol = LinearGaussianPolicy(a, A, cov)
    s = rng.normal(size=(6, k))
    x = rng.normal(size=(6, d))
    ref = [multivariate_normal(a + A @ si, cov).logpdf(xi) for si, xi in zip(s, x, strict=True)]
    np.testing.assert_allclose(pol.log_prob(x, s), ref, rtol=1e-12)
    assert pol.entropy() == pytest.approx(multivariate_normal(a, cov).entropy(), rel=1e-12)
    draws = pol.sample(np.repeat(s[:1], 50_000, axis=0), np.random.default_rng(13))
    np.testing.assert_allclose(draws.mean(axis=0), a + A @ s[0], atol=0.05)
    other = LinearGaussianPolicy(a + 0.1, A * 0.5, cov * 2.0)
    kl = pol.kl(other, s)
    for j in range(6):
        exp = scipy_kl(a + A @ s[j], cov, a + 0.1 + 0.5 * A @ s[j], 2.0 * cov)
        assert kl[j] == pytest.approx(exp, rel=1e-10)


def test_linear_gaussian_state_and_errors():
    rng = np.random.default_rng(14)
    pol = LinearGaussianPolicy(rng.normal(size=2), rng.normal(size=(2, 3)), np.eye(2) * 0.3)
    back = LinearGaussianPolicy.from_state_dict(pol.state_dict())
    np.testing.assert_allclose(back.W, pol.W, rtol=0)
    np.testing.assert_allclose(back.cov, pol.cov, rtol=1e-14)
    cp = pol.copy()
    pol.fit(rng.normal(size=(10, 2)), rng.normal(size=(10, 3)), np.ones(10))
    assert not np.allclose(cp.W, pol.W)
    with pytest.raises(ShapeError, match="A"):
        LinearGaussianPolicy(np.zeros(2), np.zeros((3, 2)), np.eye(2))
    with pytest.raises(ShapeError, match="contexts"):
        pol.mean(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="contexts"):
        pol.log_prob(np.zeros((4, 2)), np.zeros((3, 3)))
    with pytest.raises(ShapeError, match="contexts"):
        pol.fit(np.zeros((4, 2)), np.zeros((3, 3)), np.ones(4))
    with pytest.raises(ValueRangeError, match="reg"):
        pol.fit(np.zeros((4, 2)), np.zeros((4, 3)), np.ones(4), reg=-1.0)
    with pytest.raises(ConfigurationError, match="rng"):
        pol.sample(np.zeros((2, 3)), "seed")


def test_diagonal_policy_fits_only_the_variances():
    rng = np.random.default_rng(4)
    x = rng.multivariate_normal([1.0, -2.0], [[2.0, 1.5], [1.5, 2.0]], size=400)
    w = rng.uniform(0.5, 1.5, size=400)
    full = GaussianPolicy(np.zeros(2), np.eye(2)).fit(x, w)
    diag = GaussianPolicy(np.zeros(2), np.eye(2), diagonal=True).fit(x, w)
    np.testing.assert_allclose(diag.mean, full.mean, rtol=1e-12)
    np.testing.assert_allclose(diag.cov, np.diag(np.diag(full.cov)), rtol=1e-6)
    assert abs(full.cov[0, 1]) > 1.0 and diag.cov[0, 1] == 0.0
    back = GaussianPolicy.from_state_dict(diag.state_dict())
    assert back.diagonal and back.copy().diagonal
    # a full covariance handed to a diagonal policy is reduced to its diagonal
    assert GaussianPolicy(np.zeros(2), [[2.0, 0.5], [0.5, 1.0]], diagonal=True).cov[0, 1] == 0.0


def test_state_keeps_the_factor_bit_for_bit_and_checks_it():
    """A loaded policy takes the saved factor itself, not a Cholesky of its L Lᵀ (which
    may differ in the last bits): a saved factor one ulp off the re-factorisation comes
    back exactly, samples included; a state without the factor (older files) factors
    the covariance; a factor that is not the covariance's is refused."""
    rng = np.random.default_rng(3)
    pol = GaussianPolicy(rng.normal(size=4), random_spd(rng, 4))
    pol.fit(rng.normal(size=(30, 4)), rng.uniform(size=30))
    state = json.loads(json.dumps({k: np.asarray(v).tolist() for k, v in pol.state_dict().items()}))
    state["kind"], state["diagonal"] = "GaussianPolicy", False
    assert np.array_equal(np.asarray(state["chol"]), pol.chol)
    nudged = pol.chol
    nudged[2, 1] = np.nextafter(nudged[2, 1], np.inf)
    back = GaussianPolicy.from_state_dict({**state, "chol": nudged.tolist()})
    assert np.array_equal(back.chol, nudged)
    pol._chol = nudged
    a, b = (p.sample(5, np.random.default_rng(1)) for p in (pol, back))
    assert np.array_equal(a, b)
    old = {k: v for k, v in state.items() if k != "chol"}
    assert np.array_equal(
        GaussianPolicy.from_state_dict(old).chol, np.linalg.cholesky(np.asarray(state["cov"]))
    )
    for bad in (nudged.T, 2.0 * nudged, np.eye(3)):
        with pytest.raises(ConfigurationError, match="chol"):
            GaussianPolicy.from_state_dict({**state, "chol": bad})
    lin = LinearGaussianPolicy(np.zeros(4), np.zeros((4, 2)), pol.cov)
    lin._chol = nudged
    back_lin = LinearGaussianPolicy.from_state_dict(lin.state_dict())
    assert np.array_equal(back_lin._chol, nudged)
    with pytest.raises(ConfigurationError, match="chol"):
        LinearGaussianPolicy.from_state_dict({**lin.state_dict(), "chol": np.eye(4) * 3.0})
