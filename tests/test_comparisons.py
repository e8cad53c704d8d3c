"""Comparisons and several raters in the GP reward model (Laplace posterior)."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch
from scipy.optimize import minimize

import arl_wrappers as arl
from arl_wrappers import laplace
from arl_wrappers.errors import ShapeError, ValueRangeError


def _pairs(rng: np.random.Generator, f: np.ndarray, n_pairs: int, temp: float = 0.5):
    n = len(f)
    out = []
    for _ in range(n_pairs):
        i, j = rng.choice(n, 2, replace=False)
        p = 1.0 / (1.0 + np.exp(-(f[i] - f[j]) / temp))
        out.append((i, j) if rng.random() < p else (j, i))
    return np.array(out)


def test_comparison_only_posterior_equals_botorch_pairwise_gp():
    from botorch.models.pairwise_gp import PairwiseGP

    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(12, 2))
    f = np.sin(3 * x[:, 0]) + x[:, 1]
    comp = _pairs(rng, f, 25)
    ls, os_ = np.array([0.6, 0.9]), 2.0
    ref = PairwiseGP(torch.tensor(x), torch.tensor(comp))
    ref.covar_module.base_kernel.lengthscale = torch.tensor(ls)
    ref.covar_module.outputscale = torch.tensor(os_)
    ref.set_train_data(torch.tensor(x), torch.tensor(comp), update_model=True)
    ref.eval()
    xt = rng.uniform(-1, 1, size=(9, 2))
    with torch.no_grad():
        post = ref.posterior(torch.tensor(xt))
    model = arl.GPRewardModel(2, standardize=False, scale_outcomes=False)
    # labels 1.0: the first of each pair is preferred (PairwiseGP's [winner, loser])
    model.add_comparisons(x[comp[:, 0]], x[comp[:, 1]], np.ones(len(comp)))
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=0.1)
    mean, std = model.predict(xt)
    assert torch.allclose(mean, post.mean.squeeze(-1), atol=1e-4, rtol=0)
    assert torch.allclose(std**2, post.variance.squeeze(-1), atol=1e-4, rtol=0)
    # the same comparisons written the other way round (label 0.0) give the same posterior
    flipped = arl.GPRewardModel(2, standardize=False, scale_outcomes=False)
    flipped.add_comparisons(x[comp[:, 1]], x[comp[:, 0]], np.zeros(len(comp)))
    flipped.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=0.1)
    assert torch.allclose(flipped.predict(xt)[0], mean, atol=1e-10)


def test_laplace_mode_equals_scipy_optimum():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(8, 2))
    comp = _pairs(rng, x[:, 0], 10)
    labels = rng.choice([0.0, 0.5, 1.0], size=10)
    model = arl.GPRewardModel(2, standardize=False, scale_outcomes=False)
    model.add(x[:4], x[:4, 0])
    model.add_comparisons(x[comp[:, 0]], x[comp[:, 1]], labels)
    model.set_hyperparameters(lengthscale=1.2, outputscale=1.5, noise=0.2)
    obs = model._observations()
    k = model._obs_kernel(obs, other=obs)
    sites = model._sites()
    mode = laplace.laplace_mode(k, sites)
    # reference: SciPy maximises log p(y | A f) − ½ fᵀK⁻¹f over f at the 8 points
    # (A: a rating row e_i, a comparison row e_a − e_b); the mode is A f̂
    a_mat = np.zeros((14, 8))
    a_mat[np.arange(4), np.arange(4)] = 1.0
    a_mat[4 + np.arange(10), comp[:, 0]] = 1.0
    a_mat[4 + np.arange(10), comp[:, 1]] = -1.0
    kx = model._kernel(model._scale_x(torch.tensor(x)), model._scale_x(torch.tensor(x)))
    kinv = torch.linalg.inv(kx)
    amat = torch.tensor(a_mat)

    def neg(f: np.ndarray):
        ft = torch.tensor(f, requires_grad=True)
        val = -(laplace.log_likelihood(amat @ ft, sites)[0].sum()) + 0.5 * ft @ kinv @ ft
        (g,) = torch.autograd.grad(val, ft)
        return float(val.detach()), g.numpy()

    res = minimize(neg, np.zeros(8), jac=True, method="BFGS", options={"gtol": 1e-10})
    assert np.allclose(mode.numpy(), a_mat @ res.x, atol=1e-6)


def test_ratings_of_several_raters_with_equal_parameters_are_the_exact_gp():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(10, 3))
    y = x @ np.array([1.0, -2.0, 0.5]) + 0.1 * rng.normal(size=10)
    exact = arl.GPRewardModel(3)
    exact.add(x, y)
    general = arl.GPRewardModel(3)
    general.add(x, y, raters=["a", "b"] * 5)
    for m in (exact, general):
        m.set_hyperparameters(lengthscale=[1.0, 2.0, 3.0], outputscale=2.0, noise=0.05)
    general._rp["noise"][:] = float(exact._likelihood.noise.detach())
    assert general._general() and not exact._general()
    xt = rng.normal(size=(6, 3))
    m1, s1 = exact.predict(xt)
    m2, s2 = general.predict(xt)
    assert torch.allclose(m1, m2, atol=1e-10) and torch.allclose(s1, s2, atol=1e-10)
    # the Laplace evidence of Gaussian sites is the exact log marginal likelihood
    gp, lik = exact._gp, exact._likelihood
    z = exact._fit_inputs()
    gp.set_train_data(z, exact._scaled_y(), strict=False)
    gp.train(), lik.train()
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, gp)
        ref = float(mll(gp(z), exact._scaled_y())) * len(y)
    gp.eval(), lik.eval()
    obs = general._observations()
    k = general._obs_kernel(obs, other=obs)
    ev = laplace.evidence(k, general._sites(), laplace.laplace_mode(k, general._sites()))
    assert abs(float(ev) - ref) < 1e-8


def test_ratings_only_evidence_and_its_gradient_are_the_gaussian_marginal_likelihoods():
    # ratings only: evidence() takes the Gaussian shortcut (no Laplace mode); its value
    # and gradient in the kernel's parameters are those of log N(t; 0, K + diag β)
    rng = np.random.default_rng(5)
    x = torch.as_tensor(rng.normal(size=(12, 2)))
    t = torch.as_tensor(rng.normal(size=12))
    beta = torch.as_tensor(rng.uniform(0.05, 0.5, size=12))
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    sites = laplace.Sites(
        torch.ones(12, dtype=torch.bool), t, beta, torch.zeros(12), torch.zeros(12)
    )
    grads = []
    values = []
    for kind in ("evidence", "reference"):
        ls = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
        scale = torch.tensor(1.3, dtype=torch.float64, requires_grad=True)
        k = scale * torch.exp(-0.5 * d2 / ls**2)
        if kind == "evidence":
            value = laplace.evidence(k, sites, None)
        else:
            cov = k + torch.diag(beta)
            value = torch.distributions.MultivariateNormal(torch.zeros(12), cov).log_prob(t)
        values.append(float(value.detach()))
        grads.append(torch.stack(torch.autograd.grad(value, [ls, scale])))
    assert abs(values[0] - values[1]) < 1e-10
    assert torch.allclose(grads[0], grads[1], atol=1e-10)
    # the mode of Gaussian sites is the posterior mean K (K + diag β)⁻¹ t
    k = 1.3 * torch.exp(-0.5 * d2 / 0.7**2)
    mean = k @ torch.linalg.solve(k + torch.diag(beta), t)
    assert torch.allclose(laplace.laplace_mode(k, sites), mean, atol=1e-10)
    with pytest.raises(ValueError, match="mode"):
        laplace.evidence(k, laplace.Sites(sites.is_rating & False, t, beta, t * 0, t * 0), None)


def test_three_raters_noise_ranks_and_the_reward_is_at_least_the_pooled_models():
    rng = np.random.default_rng(3)

    def truth(o):
        return 100.0 * np.exp(-0.5 * ((o**2).sum(-1)))

    x = rng.uniform(-2, 2, size=(90, 2))
    names = np.repeat(["careful", "average", "sloppy"], 30)
    noise = {"careful": 5.0, "average": 20.0, "sloppy": 60.0}
    y = truth(x) + np.array([noise[n] for n in names]) * rng.normal(size=90)
    per = arl.GPRewardModel(2, rater_model="noise", seed=0)
    per.add(x, y, raters=list(names))
    per.fit()
    pooled = arl.GPRewardModel(2, rater_model="pooled", seed=0)
    pooled.add(x, y, raters=list(names))
    pooled.fit()
    learned = {k: v["noise"] ** 0.5 for k, v in per.rater_parameters().items()}
    assert learned["careful"] < learned["average"] < learned["sloppy"]
    grid = rng.uniform(-2, 2, size=(400, 2))
    err_per = np.sqrt(np.mean((per.mean(grid).numpy() - truth(grid)) ** 2))
    err_pooled = np.sqrt(np.mean((pooled.mean(grid).numpy() - truth(grid)) ** 2))
    assert err_per <= err_pooled


def test_affine_raters_recover_offset_and_scale():
    rng = np.random.default_rng(4)
    x = rng.uniform(-2, 2, size=(80, 1))
    f = 10.0 * np.sin(x[:, 0])
    names = ["ref"] * 40 + ["shifted"] * 40
    y = f.copy()
    y[40:] = 2.0 * f[40:] + 15.0
    y += 0.5 * rng.normal(size=80)
    model = arl.GPRewardModel(1, seed=0)
    model.add(x, y, raters=names)
    model.fit()
    p = model.rater_parameters()
    assert p["ref"]["scale"] == 1.0 and p["ref"]["offset"] == 0.0
    assert abs(p["shifted"]["scale"] - 2.0) < 0.2
    # the reference rater's scale: the prediction follows f, not the average of both
    grid = np.linspace(-1.5, 1.5, 50)[:, None]
    ref_mean = model.mean(grid).numpy()
    truth = 10.0 * np.sin(grid[:, 0])
    assert np.max(np.abs(ref_mean - truth)) < 2.0


@pytest.mark.parametrize(
    "labels",
    [["1", "0"], [True, False], np.array([True, False]), [2.0, 0.0], [0.3, 1.0], [None, 1.0]],
)
def test_bad_labels_are_refused_naming_the_argument(labels):
    model = arl.GPRewardModel(2)
    with pytest.raises(ValueRangeError, match="labels"):
        model.add_comparisons(np.zeros((2, 2)), np.ones((2, 2)), labels)
    assert model.n_comparisons == 0 and model.n_observed == 0


def test_mismatched_comparison_shapes_are_refused():
    model = arl.GPRewardModel(2)
    with pytest.raises(ShapeError, match="outcomes_b"):
        model.add_comparisons(np.zeros((2, 2)), np.ones((3, 2)), [1.0, 0.0])
    with pytest.raises(ShapeError, match="labels"):
        model.add_comparisons(np.zeros((2, 2)), np.ones((2, 2)), [1.0])
    with pytest.raises(ShapeError, match="raters"):
        model.add_comparisons(np.zeros((2, 2)), np.ones((2, 2)), [1.0, 0.0], raters=["a"])
    assert model.n_comparisons == 0


def test_save_load_keeps_comparisons_and_raters(tmp_path):
    rng = np.random.default_rng(5)
    x = rng.normal(size=(10, 2))
    model = arl.GPRewardModel(2, seed=0)
    model.add(x[:5], x[:5, 0] * 10, raters=["a", "a", "b", "b", "b"])
    model.add_comparisons(x[5:8], x[[8, 9, 0]], [1.0, 0.5, 0.0], raters="c")
    model.fit()
    path = tmp_path / "m.pt"
    model.save(path)
    back = arl.GPRewardModel.load(path)
    assert back.raters == ["a", "b", "c"] and back.n_comparisons == 3
    xt = rng.normal(size=(4, 2))
    assert torch.allclose(back.predict(xt)[0], model.predict(xt)[0], atol=1e-9)
    assert back.rater_parameters() == model.rater_parameters()


def test_step_model_comparisons_are_signed_episode_sums():
    """A comparison of episodes observes Σ f(a's steps) − Σ f(b's steps): brute force."""
    rng = np.random.default_rng(6)
    eps = [rng.normal(size=(int(rng.integers(1, 5)), 2)) for _ in range(8)]
    model = arl.StepRewardModel(2, standardize=False, scale_outcomes=False)
    model.add(eps[:2], [1.0, -1.0])
    model.add_comparisons(eps[2:5], eps[5:8], [1.0, 0.0, 0.5])
    model.set_hyperparameters(lengthscale=[0.7, 1.3], outputscale=1.1, noise=0.3)
    obs = model._observations()
    k = model._obs_kernel(obs, other=obs).numpy()

    def kern(a, b):
        d = (a[:, None, :] - b[None, :, :]) / np.array([0.7, 1.3])
        return 1.1 * np.exp(-0.5 * (d**2).sum(-1))

    funcs = [[(e, 1.0)] for e in eps[:2]] + [
        [(eps[2 + j], 1.0), (eps[5 + j], -1.0)] for j in range(3)
    ]
    ref = np.array(
        [
            [sum(sa * sb * kern(a, b).sum() for a, sa in fa for b, sb in fb) for fb in funcs]
            for fa in funcs
        ]
    )
    assert np.allclose(k, ref, atol=1e-12)


def test_probit_terms_stay_exact_far_in_the_tails():
    """The curvature summed z and φ/Φ, two nearly opposite terms, when an answer
    contradicts the model strongly: 1e-5 off at |z| = 1e3, negative at 1e9. Now it and
    the gradient match mpmath to 1e-10 from z = 0 to ±1e9, with finite gradients."""
    mp = pytest.importorskip("mpmath")
    mp.mp.dps = 60
    zs = [0.0, 3.0, 19.9, 20.1, 40.0, 1e3, 1e5, 1e7, 1e9]
    z = torch.tensor([s * v for v in zs for s in (-1.0, 1.0)], dtype=torch.float64)
    for label in (0.0, 0.5, 1.0):
        logp, grad, curv = laplace.probit_terms(z, torch.full_like(z, label))
        for i, zi in enumerate(z.tolist()):
            terms = []
            for sign, weight in ((1, label), (-1, 1.0 - label)):  # l log Φ(z) + (1-l) log Φ(-z)
                x = mp.mpf(sign * zi)
                r = mp.npdf(x) / mp.ncdf(x)
                terms.append((weight * mp.log(mp.ncdf(x)), weight * sign * r, weight * r * (x + r)))
            ref = [float(sum(t[k] for t in terms)) for k in range(3)]
            for got, want in zip((logp[i], grad[i], curv[i]), ref, strict=True):
                assert abs(float(got) - want) <= 1e-10 * max(1.0, abs(want)), (label, zi)
    zg = z.clone().requires_grad_(True)
    sum(laplace.probit_terms(zg, torch.full_like(zg, 0.0))).sum().backward()
    assert bool(torch.isfinite(zg.grad).all())


def test_a_comparison_that_contradicts_large_ratings_gets_the_laplace_posterior():
    """Ratings 0 and 1e4 (raw units, noise 0.01) and one comparison saying the first is
    better: the mode sits at z ~ 3.5e4, where the cancelled curvature was -402 instead
    of ~ +50 and Newton stopped at a mean of 2207. Reference: Newton on the two latent
    values in NumPy with the curvature's series (the mode: 2500, 7500)."""
    x = np.array([[0.0], [1.0]])
    y = np.array([0.0, 1e4])
    beta, os_, c = 1e-2, 1e6, math.sqrt(2e-2)
    model = arl.GPRewardModel(1, standardize=False, scale_outcomes=False)
    model.add(x, y)
    model.add_comparisons(x[1:2], x[0:1], [0.0])
    model.set_hyperparameters(lengthscale=1.0, outputscale=os_, noise=beta)
    mean, std = model.predict(x)
    K = os_ * np.exp(-0.5 * (x - x.T) ** 2)
    f = y.astype(float).copy()
    for _ in range(100):  # Newton on log p(y, label | f) - f K^-1 f / 2
        zt = torch.tensor([(f[1] - f[0]) / c], dtype=torch.float64)
        _, g, w = (float(v) for v in laplace.probit_terms(zt, torch.zeros(1, dtype=torch.float64)))
        grad = (y - f) / beta + np.array([-g, g]) / c - np.linalg.solve(K, f)
        W = np.eye(2) / beta + (w / c**2) * np.array([[1.0, -1.0], [-1.0, 1.0]])
        f = f + np.linalg.solve(W + np.linalg.inv(K), grad)
    cov = np.linalg.inv(np.linalg.inv(K) + W)
    np.testing.assert_allclose(f, [2500.0, 7500.0], rtol=1e-6)
    np.testing.assert_allclose(mean.numpy(), f, rtol=1e-7)
    np.testing.assert_allclose(std.numpy(), np.sqrt(np.diag(cov)), rtol=1e-6)


def test_comparison_arguments_out_of_reach_are_refused_naming_them():
    """A fantasy of an outcome against itself gave NaN sites and a kernel error naming
    nothing; a comparison noise of 1e-20 failed the fit ("check the answers"), one of
    1e-300 in a saved state loaded; candidate_pairs raised bare TypeErrors."""
    from arl_wrappers.pair_acquisition import candidate_pairs

    x = np.random.default_rng(0).uniform(-1, 1, size=(5, 2))
    model = arl.GPRewardModel(2)
    model.add_comparisons(x[[0, 1, 2]], x[[1, 2, 3]], [1.0, 1.0, 0.5])
    model.fit()
    with pytest.raises(ValueRangeError, match=r"^outcomes_b: comparison 1 compares an outcome"):
        model.condition_comparisons(x[[0, 4]], x[[1, 4]], [1.0, 0.5])
    near = model.condition_comparisons(x[[4]], x[[4]] + 1e-6, [1.0])  # a difference: fine
    assert bool(torch.isfinite(near.predict(x)[0]).all())
    for bad in (1e-20, 1e5):
        with pytest.raises(ValueRangeError, match=r"^comparison_noise: expected a value in"):
            arl.GPRewardModel(2, comparison_noise=bad)
    state = model.state_dict()
    state["answers"]["rater_cnoise"] = torch.tensor([1e-300], dtype=torch.float64)
    with pytest.raises(ValueRangeError, match=r"^state: answers rater_cnoise expected values"):
        arl.GPRewardModel(2).load_state_dict(state)
    for kwargs, name in (
        ({"n": 2.5}, "n"),
        ({"n": 4, "max_pairs": 1.5}, "max_pairs"),
        ({"n": 4, "max_pairs": 0}, "max_pairs"),
        ({"n": 4, "seed": "a"}, "seed"),
    ):
        with pytest.raises(ValueRangeError, match=rf"^{name}: expected an int"):
            candidate_pairs(**kwargs)
    assert candidate_pairs(4, 10, seed=None).tolist() == [
        [0, 1],
        [0, 2],
        [0, 3],
        [1, 2],
        [1, 3],
        [2, 3],
    ]
