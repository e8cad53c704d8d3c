"""StepRewardModel learning from comparisons alone: the per-step reward it gives.

A comparison of episodes A and B observes Σ_t f(ψ_At) − Σ_t f(ψ_Bt) (docs/comparisons.md
§1). With no rating, :meth:`StepRewardModel.step_mean` used to return the prior's
constant at every step (it tested ``n_ratings == 0``), so a policy trained on it saw a
flat reward while the episode-level posterior (:meth:`mean`) had learned the order of
the episodes — the peers benchmark's ``step-cmp`` arm on Reacher learned nothing (true
return −13.0, the untrained policy's −12.7).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

import arl_wrappers as arl
from arl_wrappers.experiments.paper import GP_PRIORS

pytestmark = pytest.mark.usefixtures("one_thread")

LS = np.array([0.8, 1.2])
OS = 1.3


def _kern(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (a[:, None, :] - b[None, :, :]) / LS
    return OS * np.exp(-0.5 * (d**2).sum(-1))


def test_comparison_only_step_mean_is_the_laplace_posterior_mean():
    """μ_f(ψ) = k(ψ, functionals) ∇ log p(û) at the Laplace mode û (R&W eq. 3.21),
    computed here by brute force (signed step sums, Newton on the probit)."""
    rng = np.random.default_rng(3)
    eps = [rng.normal(size=(int(rng.integers(2, 6)), 2)) for _ in range(10)]
    ia, ib = [0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 0, 2]
    labels = np.array([1.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    model = arl.StepRewardModel(2, method="exact", standardize=False, scale_outcomes=False)
    model.add_comparisons([eps[i] for i in ia], [eps[i] for i in ib], labels)
    model.set_hyperparameters(lengthscale=LS, outputscale=OS, noise=0.1)

    # brute force: the functionals u_j = Σ f(A_j) − Σ f(B_j), their prior covariance
    funcs = [[(eps[a], 1.0), (eps[b], -1.0)] for a, b in zip(ia, ib, strict=True)]
    k = np.array(
        [
            [sum(sa * sb * _kern(x, y).sum() for x, sa in fa for y, sb in fb) for fb in funcs]
            for fa in funcs
        ]
    )
    sign = 2.0 * labels - 1.0
    scale = np.sqrt(2.0 * model.comparison_noise)  # P(a ≻ b) = Φ(u / √(2 β_c))
    u = np.zeros(len(funcs))
    for _ in range(100):  # Newton on log p(labels | u) − ½ uᵀ K⁻¹ u
        z = sign * u / scale
        ratio = np.exp(norm.logpdf(z) - norm.logcdf(z))
        grad = sign * ratio / scale
        w = (ratio * (z + ratio)) / scale**2
        sw = np.sqrt(w)
        b = np.eye(len(u)) + sw[:, None] * k * sw[None, :]
        rhs = w * u + grad
        u = k @ (rhs - sw * np.linalg.solve(b, sw * (k @ rhs)))
    z = sign * u / scale
    grad = sign * np.exp(norm.logpdf(z) - norm.logcdf(z)) / scale

    queries = rng.normal(size=(7, 2))
    k_q = np.stack(
        [sum(s * _kern(queries, x).sum(1) for x, s in fa) for fa in funcs], axis=1
    )  # (7, c): Cov(f(ψ_q), u_j)
    ref = k_q @ grad
    got = model.step_mean(queries).numpy()
    assert np.std(got) > 0.05  # not the flat prior it was
    np.testing.assert_allclose(got, ref, atol=1e-6)
    # the steps of an episode add up to its predicted rating
    sums = np.array([model.step_mean(e).numpy().sum() for e in eps])
    np.testing.assert_allclose(sums, model.mean(eps).numpy(), atol=1e-9)


def _reacher_like(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """20-step episodes of (fingertip distance, ‖a‖²): each episode its own levels."""
    out = []
    for _ in range(n):
        d0, d1 = rng.uniform(0.02, 0.3, 2)
        dist = np.abs(np.linspace(d0, d1, 20) + rng.normal(0, 0.01, 20))
        ctrl = rng.uniform(0.0, 0.1) * rng.random(20)
        out.append(np.column_stack([dist, ctrl]))
    return out


def test_comparison_only_step_reward_tracks_the_true_step_reward():
    """Thurstone comparisons (σ = 1 per perceived return, as NoisyOracle.compare) of
    Reacher-like episodes whose return is Σ −(dist + ctrl): the fitted per-step reward
    is correlated with the true one (it was constant: std 0)."""
    rng = np.random.default_rng(0)
    eps = _reacher_like(rng, 30)
    ret = np.array([-(e[:, 0] + e[:, 1]).sum() for e in eps])
    ia, ib = rng.integers(0, 30, 40), rng.integers(0, 30, 40)
    perceived_a = ret[ia] + rng.normal(0, 1.0, 40)
    perceived_b = ret[ib] + rng.normal(0, 1.0, 40)
    labels = (perceived_a > perceived_b).astype(float)
    model = arl.StepRewardModel(seed=0, method="exact", hyperpriors=GP_PRIORS)
    model.add_comparisons([eps[i] for i in ia], [eps[i] for i in ib], labels)
    model.fit()
    steps = np.concatenate(eps)
    true = -(steps[:, 0] + steps[:, 1])
    r = model.step_mean(steps).numpy()
    assert model.n_ratings == 0 and model.n_comparisons == 40
    assert 0.5 * true.std() < r.std() < 2.0 * true.std()  # seen: 1.34×
    assert np.corrcoef(r, true)[0, 1] > 0.95  # seen: 0.978
    assert np.corrcoef(model.mean(eps).numpy(), ret)[0, 1] > 0.9


def test_ratings_only_step_mean_unchanged_by_the_comparison_path():
    """With ratings (no comparison) the step mean is the closed-form k(ψ, steps)(w ⊙ α)."""
    rng = np.random.default_rng(1)
    eps = [rng.normal(size=(int(rng.integers(1, 5)), 2)) for _ in range(6)]
    y = rng.normal(size=6)
    model = arl.StepRewardModel(2, method="exact", standardize=False, scale_outcomes=False)
    model.add(eps, y)
    model.set_hyperparameters(lengthscale=LS, outputscale=OS, noise=0.2)
    k = np.array([[_kern(a, b).sum() for b in eps] for a in eps])
    alpha = np.linalg.solve(k + 0.2 * np.eye(6), y)
    q = rng.normal(size=(5, 2))
    ref = np.stack([_kern(q, e).sum(1) for e in eps], 1) @ alpha
    np.testing.assert_allclose(model.step_mean(q).numpy(), ref, atol=1e-9)
