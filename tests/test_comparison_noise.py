"""The comparison noise of a rater who also rates: tied to the rating noise by default.

A comparison of rater r observes the sign of f(a) − f(b) + ε, ε ~ N(0, 2 β_c,r). With
``tie_comparison_noise`` (the default) a rater with ratings compares with β_c,r =
β_r / s_r², the noise of their ratings in latent units (Thurstone: two perceptions,
each as noisy as a rating). Fitted on its own, β_c,r runs towards its lower bound
whenever the GP can order every compared pair as answered (the comparisons are
separable), as it did in the five-link mix: as low as 1.6 rating units², against the
expert's 400.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import norm

import arl_wrappers as arl
from arl_wrappers.errors import ConfigurationError

pytestmark = pytest.mark.usefixtures("one_thread")


def _truth(o: np.ndarray) -> np.ndarray:
    return 10.0 * np.sin(o[:, 0]) + 5.0 * np.cos(o[:, 1])


def _answers(seed: int = 0, n: int = 15, c: int = 12):
    """One rater perceiving the reward with noise std 1: ratings, and comparisons of
    two perceptions (P(a ≻ b) = Φ(Δf / √2))."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, size=(n, 2))
    y = _truth(x) + rng.normal(size=n)
    a, b = rng.uniform(-2, 2, size=(c, 2)), rng.uniform(-2, 2, size=(c, 2))
    labels = (_truth(a) + rng.normal(size=c) > _truth(b) + rng.normal(size=c)).astype(float)
    return x, y, a, b, labels


def _model(tie: bool = True, **kw) -> arl.GPRewardModel:
    return arl.GPRewardModel(
        2, standardize=False, scale_outcomes=False, seed=0, tie_comparison_noise=tie, **kw
    )


def _fitted(tie: bool) -> arl.GPRewardModel:
    x, y, a, b, labels = _answers()
    model = _model(tie)
    model.add(x, y)
    model.add_comparisons(a, b, labels)
    model.fit()
    return model


def _se(p: np.ndarray, q: np.ndarray, ls: np.ndarray, os_: float) -> np.ndarray:
    d = (p[:, None, :] - q[None, :, :]) / ls
    return os_ * np.exp(-0.5 * (d**2).sum(-1))


def test_tied_noise_is_the_rating_noise_and_the_posterior_uses_it():
    """The fitted model's posterior mean is the Laplace posterior (brute force: Newton
    on the latent values at every answered outcome) with 2β as each comparison's noise."""
    model = _fitted(tie=True)
    beta = model.noise
    assert model.comparison_noise == pytest.approx(beta, rel=1e-12)
    assert model.rater_parameters()[""]["comparison_noise"] == pytest.approx(beta, rel=1e-12)

    x, y, a, b, labels = _answers()
    n, c = len(x), len(a)
    pts = np.concatenate([x, a, b])
    # the functionals: u_i = f(x_i) (ratings), u_j = f(a_j) − f(b_j) (comparisons)
    amap = np.zeros((n + c, len(pts)))
    amap[np.arange(n), np.arange(n)] = 1.0
    amap[n + np.arange(c), n + np.arange(c)] = 1.0
    amap[n + np.arange(c), n + c + np.arange(c)] = -1.0
    ls, os_ = model.lengthscale.numpy(), model.outputscale
    k = amap @ _se(pts, pts, ls, os_) @ amap.T
    sign, scale = 2.0 * labels - 1.0, np.sqrt(2.0 * beta)

    def grad_and_w(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = sign * u[n:] / scale
        ratio = np.exp(norm.logpdf(z) - norm.logcdf(z))
        grad = np.concatenate([(y - u[:n]) / beta, sign * ratio / scale])
        w = np.concatenate([np.full(n, 1.0 / beta), ratio * (z + ratio) / scale**2])
        return grad, w

    u = np.zeros(n + c)
    for _ in range(100):  # Newton on log p(answers | u) − ½ uᵀ K⁻¹ u (R&W Alg. 3.1)
        grad, w = grad_and_w(u)
        sw = np.sqrt(w)
        bmat = np.eye(n + c) + sw[:, None] * k * sw[None, :]
        rhs = w * u + grad
        u = k @ (rhs - sw * np.linalg.solve(bmat, sw * (k @ rhs)))
    grad, _ = grad_and_w(u)
    queries = np.random.default_rng(9).uniform(-2, 2, size=(20, 2))
    ref = _se(queries, pts, ls, os_) @ amap.T @ grad  # k(q, u) ∇ log p(û)
    np.testing.assert_allclose(model.mean(queries).numpy(), ref, atol=1e-6)


def test_a_free_comparison_noise_collapses_on_separable_comparisons():
    tied, free = _fitted(tie=True), _fitted(tie=False)
    # the same rater, the same answers: ML-II makes the comparisons ~30x less noisy
    assert free.comparison_noise < 0.1 * free.noise  # the pathology the tie removes
    assert tied.comparison_noise == pytest.approx(tied.noise, rel=1e-12)
    # the harm: the free model's predicted answers are overconfident (cross-entropy
    # against the rater's true answer probabilities on new pairs)
    rng = np.random.default_rng(7)
    a, b = rng.uniform(-2, 2, size=(300, 2)), rng.uniform(-2, 2, size=(300, 2))
    p_true = norm.cdf((_truth(a) - _truth(b)) / np.sqrt(2.0))
    loss = {}
    for name, m in (("tied", tied), ("free", free)):
        mu, var, beta_c = m.difference_moments(torch.as_tensor(a), torch.as_tensor(b))
        p = norm.cdf(mu.numpy() / np.sqrt(var.numpy() + 2.0 * beta_c)).clip(1e-12, 1 - 1e-12)
        loss[name] = -np.mean(p_true * np.log(p) + (1 - p_true) * np.log(1 - p))
    assert loss["tied"] < 0.8 * loss["free"]


def test_tie_per_rater_follows_scale_and_leaves_comparers_alone():
    """β_c,r = β_r / s_r² for a rater who rates (affine), and a rater who only
    compares keeps a β_c of their own."""
    rng = np.random.default_rng(2)
    x = rng.uniform(-2, 2, size=(40, 2))
    names = ["ref"] * 20 + ["double"] * 20
    y = _truth(x)
    y[20:] = 2.0 * y[20:] + 3.0
    y = y + rng.normal(size=40)
    a, b = rng.uniform(-2, 2, size=(16, 2)), rng.uniform(-2, 2, size=(16, 2))
    flip = rng.random(16) < 0.3  # the comparer errs on 30 %: not separable
    labels = np.where(flip, _truth(a) < _truth(b), _truth(a) > _truth(b)).astype(float)
    model = _model(tie=True)
    model.add(x, y, raters=names)
    model.add_comparisons(a[:8], b[:8], labels[:8], raters="double")
    model.add_comparisons(a[8:], b[8:], labels[8:], raters="comparer")
    model.fit()
    p = model.rater_parameters()
    want = p["double"]["noise"] / p["double"]["scale"] ** 2
    assert p["double"]["comparison_noise"] == pytest.approx(want, rel=1e-12)
    assert abs(p["double"]["scale"] - 2.0) < 0.5
    assert p["comparer"]["comparison_noise"] != pytest.approx(p["comparer"]["noise"], rel=1e-3)


def test_the_option_survives_save_and_load(tmp_path):
    free = _fitted(tie=False)
    assert free.state_dict()["config"]["tie_comparison_noise"] is False
    assert "tie_comparison_noise" not in _fitted(tie=True).state_dict()["config"]
    free.save(tmp_path / "m.pt")
    back = arl.GPRewardModel.load(tmp_path / "m.pt")
    assert back.tie_comparison_noise is False
    assert back.comparison_noise == free.comparison_noise
    grid = np.random.default_rng(1).uniform(-2, 2, size=(10, 2))
    np.testing.assert_array_equal(back.mean(grid).numpy(), free.mean(grid).numpy())


@pytest.mark.parametrize("bad", ["yes", 2, None])
def test_a_bad_flag_is_refused_naming_it(bad):
    with pytest.raises(ConfigurationError, match="tie_comparison_noise"):
        _model(tie=bad)
