"""Model quantities that had no independent reference, each checked against NumPy/SciPy.

References written here: the Laplace evidence of R&W Eq. 3.32 in latent f space (Newton
mode, closed-form W, ``slogdet``), its MAP over the hyper-parameters by SciPy BFGS; the
moments of a comparison answer's tilted density by ``scipy.integrate.quad``; a dense
closed-form GP (user units, prior mean ȳ) for the posterior covariance and for a naive
EPD loop (one dense GP per fantasy, REPS weights by ``scipy.optimize.brentq``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, optimize, special, stats

import arl_wrappers as arl
from arl_wrappers import laplace
from arl_wrappers.acquisition import EPD

# ----------------------------------------------------------------- NumPy references


def _se(a: np.ndarray, b: np.ndarray, ls: np.ndarray, os_: float) -> np.ndarray:
    """os · exp(−½‖(a − b)/ℓ‖²), ``(len(a), len(b))``."""
    d = (a[:, None, :] - b[None, :, :]) / ls
    return os_ * np.exp(-0.5 * (d**2).sum(-1))


def _dense_gp(
    x: np.ndarray,
    y: np.ndarray,
    q: np.ndarray,
    ls: np.ndarray,
    os_: float,
    beta: float,
    prior_mean: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form GP posterior mean ``(n,)`` and latent covariance ``(n, n)`` at ``q``."""
    kxx = _se(x, x, ls, os_) + beta * np.eye(len(x))
    kxq = _se(x, q, ls, os_)
    mean = prior_mean + kxq.T @ np.linalg.solve(kxx, y - prior_mean)
    cov = _se(q, q, ls, os_) - kxq.T @ np.linalg.solve(kxx, kxq)
    return mean, cov


def _laplace_evidence(
    k: np.ndarray,
    rating_idx: np.ndarray,
    targets: np.ndarray,
    scales: np.ndarray,
    offsets: np.ndarray,
    noises: np.ndarray,
    comp_a: np.ndarray,
    comp_b: np.ndarray,
    labels: np.ndarray,
    comp_var: np.ndarray,
) -> float:
    """R&W Eq. 3.32, log p(y|f̂) − ½ f̂ᵀK⁻¹f̂ − ½ log|I + K W|, over f at the N points.

    A rating i observes t_i ~ N(s_i f[idx_i] + o_i, β_i); a comparison j has the
    likelihood Φ(z)^l Φ(−z)^(1−l), z = (f[a_j] − f[b_j]) / √comp_var_j. The mode f̂ is
    found by Newton's method (f ← K (I + W K)⁻¹ (W f + ∇ log p), R&W Eq. 3.18).
    """
    n = k.shape[0]
    e = np.zeros((len(comp_a), n))
    e[np.arange(len(comp_a)), comp_a] = 1.0
    e[np.arange(len(comp_a)), comp_b] -= 1.0
    s_rows = np.zeros((len(rating_idx), n))
    s_rows[np.arange(len(rating_idx)), rating_idx] = scales
    c = np.sqrt(comp_var)

    def terms(f: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        r = targets - s_rows @ f - offsets
        logp = float(np.sum(-0.5 * r**2 / noises - 0.5 * np.log(2 * np.pi * noises)))
        grad = s_rows.T @ (r / noises)
        w = s_rows.T @ (s_rows / noises[:, None])
        z = (e @ f) / c
        log_pos, log_neg = stats.norm.logcdf(z), stats.norm.logcdf(-z)
        logp += float(np.sum(labels * log_pos + (1 - labels) * log_neg))
        r_pos = np.exp(stats.norm.logpdf(z) - log_pos)
        r_neg = np.exp(stats.norm.logpdf(z) - log_neg)
        grad += e.T @ ((labels * r_pos - (1 - labels) * r_neg) / c)
        curv = (labels * r_pos * (z + r_pos) + (1 - labels) * r_neg * (r_neg - z)) / c**2
        w += e.T @ (curv[:, None] * e)
        return logp, grad, w

    f = np.zeros(n)
    for _ in range(100):
        _, grad, w = terms(f)
        a = np.linalg.solve(np.eye(n) + w @ k, w @ f + grad)
        f_new = k @ a
        step = np.max(np.abs(f_new - f))
        f = f_new
        if step < 1e-13 * (1.0 + np.max(np.abs(f))):
            break
    else:  # pragma: no cover - the log likelihood is concave: Newton converges
        raise AssertionError("reference Newton did not converge")
    logp, _, w = terms(f)
    return logp - 0.5 * float(a @ k @ a) - 0.5 * np.linalg.slogdet(np.eye(n) + k @ w)[1]


def _log_lognormal(value: np.ndarray, loc: float, scale: float) -> float:
    """Σ log density of LogNormal(loc, scale) at θ (a density in θ, not in log θ)."""
    return float(np.sum(stats.lognorm.logpdf(value, s=scale, scale=math.exp(loc))))


def _reps_weights(rewards: np.ndarray, epsilon: float) -> np.ndarray:
    """softmax(r/η) with KL(w ‖ uniform) = ε, η by ``brentq`` in log η."""
    r = rewards - rewards.max()
    n = len(r)

    def kl(log_eta: float) -> float:
        w = special.softmax(r / math.exp(log_eta))
        return float(np.sum(special.xlogy(w, w * n))) - epsilon

    span = float(np.ptp(r))
    log_eta = optimize.brentq(kl, math.log(span * 1e-8), math.log(span * 1e8), xtol=1e-14)
    return special.softmax(r / math.exp(log_eta))


# ------------------------------------------------------ 1. Laplace evidence, MAP fit


def test_laplace_evidence_of_comparisons_and_three_raters_is_rw_eq_3_32():
    """``laplace.evidence`` of 6 ratings (raters a, b: own noise, offset, scale) and 10
    comparisons (labels 1/0/0.5, raters a, b and a comparing-only rater c) against the
    NumPy R&W Eq. 3.32 in f space at set hyper-parameters: measured |difference| < 2e-15
    (value -12.2142); tolerance 1e-10."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(9, 2))
    r_idx = np.array([0, 1, 2, 3, 4, 5])
    r_rater = np.array([0, 0, 0, 1, 1, 1])  # a, b
    t = np.sin(2 * x[r_idx, 0]) + x[r_idx, 1] + 0.1 * rng.normal(size=6)
    t[3:] = 1.6 * t[3:] + 0.3
    ia = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 2])
    ib = np.array([4, 5, 6, 7, 8, 0, 1, 3, 2, 6])
    labels = np.array([1.0, 0.0, 1.0, 0.5, 1.0, 0.0, 1.0, 1.0, 0.0, 0.5])
    c_rater = np.array([0, 1, 2, 0, 1, 2, 0, 1, 2, 2])  # a, b, c
    names = np.array(["a", "b", "c"])
    ls, os_ = np.array([0.8, 1.3]), 1.7
    noise, offset, scale, cnoise_c = [0.15, 0.4], [0.0, 0.3], [1.0, 1.6], 0.7

    model = arl.GPRewardModel(2, standardize=False, scale_outcomes=False)
    model.add(x[r_idx], t, raters=list(names[r_rater]))
    model.add_comparisons(x[ia], x[ib], labels, raters=list(names[c_rater]))
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=noise[0])
    assert model.raters == ["a", "b", "c"]
    kw = {"dtype": torch.float64}
    rp = dict(model._rp)
    rp["noise"] = torch.tensor([noise[0], noise[1], rp["noise"][2]], **kw)
    rp["offset"] = torch.tensor([0.0, offset[1], 0.0], **kw)
    rp["scale"] = torch.tensor([1.0, scale[1], 1.0], **kw)
    rp["cnoise"] = torch.tensor([rp["cnoise"][0], rp["cnoise"][1], cnoise_c], **kw)
    model._rp = rp
    k = model._scaled_gram()
    sites = model._sites()
    got = float(laplace.evidence(k, sites, laplace.laplace_mode(k, sites)))

    # Thurstone with tie_comparison_noise: a rater who rates compares with β_r / s_r²
    beta_c = np.array([noise[0], noise[1] / scale[1] ** 2, cnoise_c])
    ref = _laplace_evidence(
        _se(x, x, ls, os_),
        r_idx,
        t,
        np.array(scale)[r_rater],
        np.array(offset)[r_rater],
        np.array(noise)[r_rater],
        ia,
        ib,
        labels,
        2.0 * beta_c[c_rater],
    )
    assert got == pytest.approx(ref, abs=1e-10, rel=0)


_PRIORS = {"lengthscale": (0.0, 0.7), "outputscale": (0.0, 1.0), "noise": (-2.0, 1.0)}


def test_map_fit_with_comparisons_and_two_raters_maximises_the_reference_objective():
    """``fit`` with hyper-priors on 8 ratings of two affine raters and 8 comparisons
    maximises R&W Eq. 3.32 + Σ log p(θ) (NumPy, 7 hyper-parameters, optimum -8.7835):
    the reported ``mll`` · n equals the reference objective at the fitted θ (measured
    |difference| < 1e-14), SciPy BFGS started there improves it by 3e-11 relative
    (tolerance 1e-7), and BFGS from a generic start reaches the same value (3e-11
    relative, tolerance 1e-6) and θ (4e-6 in log θ, tolerance 1e-3)."""
    rng = np.random.default_rng(7)
    x = rng.uniform(-1.5, 1.5, size=(8, 2))
    f = np.sin(1.5 * x[:, 0]) + 0.5 * x[:, 1]
    r_idx = np.array([0, 1, 2, 3, 4, 5, 6, 7])
    r_rater = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    t = f[r_idx] + 0.2 * rng.normal(size=8)
    t[r_rater == 1] = 1.5 * t[r_rater == 1] - 0.4
    ia = np.array([0, 1, 2, 3, 4, 5, 6, 7])
    ib = np.array([3, 4, 6, 0, 7, 2, 1, 5])
    labels = np.where(f[ia] > f[ib], 1.0, 0.0)
    labels[[2, 5]] = 0.5
    c_rater = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    names = np.array(["a", "b"])

    model = arl.GPRewardModel(
        2, standardize=False, scale_outcomes=False, hyperpriors=_PRIORS, n_restarts=2
    )
    model.add(x[r_idx], t, raters=list(names[r_rater]))
    model.add_comparisons(x[ia], x[ib], labels, raters=list(names[c_rater]))
    fit = model.fit()
    p = model.rater_parameters()
    theta_lib = np.array(
        [
            *np.log(model.lengthscale.numpy()),
            math.log(model.outputscale),
            math.log(p["a"]["noise"]),
            math.log(p["b"]["noise"]),
            p["b"]["offset"],
            math.log(p["b"]["scale"]),
        ]
    )
    assert p["a"]["offset"] == 0.0 and p["a"]["scale"] == 1.0

    def objective(theta: np.ndarray) -> float:
        ls, os_ = np.exp(theta[:2]), math.exp(theta[2])
        noise = np.exp(theta[3:5])
        offset = np.array([0.0, theta[5]])
        scale = np.array([1.0, math.exp(theta[6])])
        ev = _laplace_evidence(
            _se(x, x, ls, os_),
            r_idx,
            t,
            scale[r_rater],
            offset[r_rater],
            noise[r_rater],
            ia,
            ib,
            labels,
            2.0 * (noise / scale**2)[c_rater],
        )
        prior = (
            _log_lognormal(ls, *_PRIORS["lengthscale"])
            + _log_lognormal(np.array([os_]), *_PRIORS["outputscale"])
            + _log_lognormal(noise, *_PRIORS["noise"])
        )
        return ev + prior

    at_lib = objective(theta_lib)
    n_obs = len(r_idx) + len(ia)  # the fit reports the objective per functional
    assert fit["mll"] * n_obs == pytest.approx(at_lib, abs=1e-8, rel=0)
    opts = {"gtol": 1e-9}
    polish = optimize.minimize(lambda th: -objective(th), theta_lib, method="BFGS", options=opts)
    assert -polish.fun - at_lib < 1e-7 * abs(at_lib)
    generic = np.array([0.0, 0.0, 0.0, math.log(0.1), math.log(0.1), 0.0, 0.0])
    fresh = optimize.minimize(lambda th: -objective(th), generic, method="BFGS", options=opts)
    assert -fresh.fun == pytest.approx(at_lib, rel=1e-6, abs=0)
    np.testing.assert_allclose(theta_lib, fresh.x, atol=1e-3)


# ---------------------------------------------- 2. comparison fantasy: mean, variance


def _tilted_moments(m: float, v: float, n: float, label: float) -> tuple[float, float]:
    """Mean and variance of N(u; m, v) · p(label | u), p = Φ(u/√n), Φ(−u/√n) or
    √(Φ Φ(−)) for labels 1, 0, 0.5, by ``scipy.integrate.quad``."""

    def lik(u: float) -> float:
        z = u / math.sqrt(n)
        if label == 1.0:
            return stats.norm.cdf(z)
        if label == 0.0:
            return stats.norm.cdf(-z)
        return math.sqrt(stats.norm.cdf(z) * stats.norm.cdf(-z))

    def dens(u: float) -> float:
        return stats.norm.pdf(u, m, math.sqrt(v)) * lik(u)

    lo, hi = m - 12 * math.sqrt(v), m + 12 * math.sqrt(v)
    kw = {"points": [0.0] if lo < 0 < hi else None, "limit": 500, "epsabs": 0.0}
    z0 = integrate.quad(dens, lo, hi, epsrel=1e-12, **kw)[0]
    m1 = integrate.quad(lambda u: u * dens(u), lo, hi, epsrel=1e-12, **kw)[0] / z0
    m2 = integrate.quad(lambda u: (u - m1) ** 2 * dens(u), lo, hi, epsrel=1e-12, **kw)[0] / z0
    return m1, m2


@pytest.mark.parametrize("label", [1.0, 0.0, 0.5])
def test_comparison_fantasy_moments_equal_the_tilted_moments_by_quadrature(label: float):
    """``condition_comparisons`` on a standardised ratings model (prior N(m, v) of
    f(a) − f(b) from a dense GP): the fantasy's ``difference_moments`` mean and variance
    equal the quadrature moments of N(m, v) · p(label | u) (measured, all three labels:
    mean within 2e-15 of the std, variance within 2e-14 relative; tolerance 1e-10), and
    its ``predict`` at 5 points equals the dense GP updated by that Gaussian site
    (measured 6e-14 relative; tolerance 1e-9)."""
    rng = np.random.default_rng(6)
    x = rng.normal(size=(6, 2))
    y = 30.0 * x[:, 1]
    ls, os_, beta = np.array([1.0, 1.5]), 400.0, 1.0
    model = arl.GPRewardModel(2)
    model.add(x, y)
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=beta)
    a, b = rng.normal(size=(1, 2)), rng.normal(size=(1, 2))
    q = rng.normal(size=(5, 2))
    pts = np.vstack([a, b, q])
    mean, cov = _dense_gp(x, y, pts, ls, os_, beta, float(y.mean()))
    m = mean[0] - mean[1]
    v = cov[0, 0] + cov[1, 1] - 2 * cov[0, 1]
    pm, pv, cn = model.difference_moments(a, b)
    assert float(pm[0]) == pytest.approx(m, rel=1e-10)
    assert float(pv[0]) == pytest.approx(v, rel=1e-10)
    assert cn == pytest.approx(beta)  # tie_comparison_noise: β_c = β of the ratings
    m1, m2 = _tilted_moments(m, v, 2.0 * beta, label)

    fant = model.condition_comparisons(a, b, [label])
    fm, fv, _ = fant.difference_moments(a, b)
    assert abs(float(fm[0]) - m1) < 1e-10 * math.sqrt(m2)
    assert float(fv[0]) == pytest.approx(m2, rel=1e-10)
    # the fantasy's posterior: the dense GP times the Gaussian site on u that moves
    # N(m, v) to N(m1, m2) (a linear-Gaussian update along cov(·, u))
    c_u = cov[2:, 0] - cov[2:, 1]
    ref_mean = mean[2:] + c_u * (m1 - m) / v
    ref_var = np.diag(cov)[2:] - c_u**2 * (v - m2) / v**2
    qm, qs = fant.predict(q)
    np.testing.assert_allclose(qm.numpy(), ref_mean, rtol=1e-9, atol=1e-9 * math.sqrt(os_))
    np.testing.assert_allclose(qs.numpy() ** 2, ref_var, rtol=1e-9, atol=1e-9 * os_)


# ------------------------------------------------- 3. EPD "mc" with remove_human_noise


def _naive_epd(
    x: np.ndarray,
    y: np.ndarray,
    cand: np.ndarray,
    ls: np.ndarray,
    os_: float,
    beta: float,
    epsilon: float,
    draws: np.ndarray,
    remove_human_noise: bool,
) -> np.ndarray:
    """EPD by one dense GP per candidate and draw: R = μ_j + s_j z (s_j the latent std
    with ``remove_human_noise``, else √(latent var + β)), mean KL(w_R ‖ w) over draws."""
    prior_mean = float(y.mean())  # the fantasies keep the model's frozen ȳ
    mean, cov = _dense_gp(x, y, cand, ls, os_, beta, prior_mean)
    base = _reps_weights(mean, epsilon)
    spread = np.sqrt(np.diag(cov) + (0.0 if remove_human_noise else beta))
    out = np.empty(len(cand))
    for j in range(len(cand)):
        kls = []
        for z in draws:
            xf = np.vstack([x, cand[j : j + 1]])
            yf = np.append(y, mean[j] + spread[j] * z)
            w = _reps_weights(_dense_gp(xf, yf, cand, ls, os_, beta, prior_mean)[0], epsilon)
            kls.append(float(np.sum(special.xlogy(w, w) - special.xlogy(w, base))))
        out[j] = np.mean(kls)
    return out


@pytest.mark.parametrize("remove_human_noise", [True, False])
def test_mc_epd_equals_a_naive_dense_gp_loop(remove_human_noise: bool):
    """``EPD(strategy="mc")`` on 15 candidates (the policy samples) against a loop of
    one dense GP per candidate and draw (the same 7 standard normal draws), REPS weights
    by ``brentq``; with ``remove_human_noise`` the draws use the latent std. Measured max
    relative difference 1.1e-12 (with) and 3e-13 (without); tolerance 1e-8."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(12, 3))
    y = 100 * np.sin(2 * x).sum(1) + rng.normal(0, 5, 12)
    ls, os_, beta = np.array([0.6, 0.9, 1.2]), 2000.0, 50.0
    model = arl.GPRewardModel(3)
    model.add(x, y)
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=beta)
    cand = rng.uniform(-1, 1, size=(15, 3))
    draws = torch.randn(7, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    acq = EPD(
        strategy="mc", n_samples=7, seed=11, epsilon=0.4, remove_human_noise=remove_human_noise
    )
    got = acq.score(model, torch.as_tensor(cand)).numpy()
    ref = _naive_epd(x, y, cand, ls, os_, beta, 0.4, draws.numpy(), remove_human_noise)
    assert np.all(ref > 1e-6)
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=0)


# ------------------------------------------ 4. posterior covariance, standardised


def test_standardised_posterior_covariance_is_the_dense_gp_in_rating_units():
    """``posterior(q)`` of a model with ``standardize`` and ``scale_outcomes`` (ratings
    of std ~140, hyper-parameters in user units) against the dense GP with prior mean ȳ:
    mean, variance, the full covariance and a column block agree (measured: covariance
    within 6e-16 of the outputscale, mean 3e-15 relative; tolerance 1e-11)."""
    rng = np.random.default_rng(2)
    x = rng.uniform(-2, 2, size=(15, 3)) * np.array([1.0, 5.0, 0.2])
    y = 100.0 * np.sin(x[:, 0]) + 20.0 * x[:, 1] + 300.0 + rng.normal(0, 3, 15)
    q = rng.uniform(-2, 2, size=(9, 3)) * np.array([1.0, 5.0, 0.2])
    ls, os_, beta = np.array([1.2, 4.0, 0.5]), 9000.0, 16.0
    model = arl.GPRewardModel(3)
    model.add(x, y)
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=beta)
    assert model.rating_scale > 50.0  # the internal units differ from the user's
    mean, cov = _dense_gp(x, y, q, ls, os_, beta, float(y.mean()))
    post = model.posterior(q)
    tol = 1e-11 * os_
    np.testing.assert_allclose(post.mean.numpy(), mean, rtol=1e-12, atol=1e-11 * math.sqrt(os_))
    np.testing.assert_allclose(post.variance.numpy(), np.diag(cov), rtol=0, atol=tol)
    np.testing.assert_allclose(post.covariance().numpy(), cov, rtol=0, atol=tol)
    cols = torch.tensor([4, 0, 7])
    block = post.covariance(cols, rows=slice(1, 6)).numpy()
    np.testing.assert_allclose(block, cov[1:6][:, [4, 0, 7]], rtol=0, atol=tol)
