"""The raw model (``standardize=False``) on ratings of a large scale: the fit starts
where such ratings put it, and says so when its outputscale ends at the bound."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from arl_wrappers.reward_model import GPRewardModel


def _ratings(scale: float, noise_sd: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.5, 1.5, (30, 2))
    y = -scale * np.linalg.norm(x - 0.3, axis=1) + noise_sd * rng.normal(size=30)
    return x, y


def _fit(x: np.ndarray, y: np.ndarray) -> tuple[GPRewardModel, dict, list[str]]:
    model = GPRewardModel(2, standardize=False, scale_outcomes=False)
    model.add(x, y)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = model.fit()
    return model, out, [str(w.message) for w in caught]


def _mll(x: np.ndarray, y: np.ndarray, ls: np.ndarray, os_: float, noise: float) -> float:
    """The exact GP's log marginal likelihood per rating, by hand (zero prior mean)."""
    d2 = (((x[:, None, :] - x[None, :, :]) / ls) ** 2).sum(-1)
    k = os_ * np.exp(-0.5 * d2) + noise * np.eye(len(y))
    c = np.linalg.cholesky(k)
    a = np.linalg.solve(c, y)
    return float(-0.5 * a @ a - np.log(np.diag(c)).sum() - 0.5 * len(y) * np.log(2 * np.pi)) / len(
        y
    )


@pytest.mark.parametrize(("scale", "noise_sd"), [(1e4, 1e3), (1e8, 1e7)])
def test_ratings_of_a_large_scale_fit_their_noise_and_warn_of_the_bound(scale, noise_sd):
    """Started at unit scale only, ML-II stopped at θ0² = 1e6 with a noise of 0.012 (for
    a true noise variance of 1e6) and an mll of -55.8 per rating (-4.3e9 at scale 1e8)."""
    x, y = _ratings(scale, noise_sd)
    model, out, said = _fit(x, y)
    assert model.noise > 0.1 * noise_sd**2  # the spread is in the noise, not ignored
    ls = model.lengthscale.numpy()
    assert out["mll"] == pytest.approx(_mll(x, y, ls, model.outputscale, model.noise), rel=1e-6)
    stuck = _mll(x, y, np.full(2, 0.707), 1e6, 0.0122)  # where the fit stopped before
    assert out["mll"] > stuck + 10
    assert any("ended at its upper bound 1e+06" in s and "standardize=True" in s for s in said)


def test_ratings_the_raw_model_fits_give_no_warning():
    x, y = _ratings(100.0, 20.0)
    y = y + 1000.0
    model, out, said = _fit(x, y)
    assert not [s for s in said if "upper bound" in s]
    assert model.outputscale < 1e6 * (1 - 1e-6)
    assert out["mll"] == pytest.approx(-5.04548, abs=1e-5)  # a SciPy fit of the same mll
