"""GPPosterior.divided_rows: EPD's gain rows C[j, :n] / d_j against the covariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arl_wrappers import GPRewardModel, StepRewardModel
from arl_wrappers.reward_model import GPPosterior


def _model(kind: str) -> GPRewardModel:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 3))
    y = 50.0 * np.cos(x).sum(1) + rng.normal(size=40)
    if kind == "inducing":
        model = GPRewardModel(3, method="inducing", n_inducing=16)
    else:
        model = GPRewardModel(3, ard=kind != "isotropic")
    model.add(x, y)
    model.fit()
    return model


@pytest.mark.parametrize("kind", ["ard", "isotropic", "inducing"])
def test_divided_rows_equal_the_covariance_over_the_divisor(kind: str) -> None:
    model = _model(kind)
    outcomes = torch.as_tensor(np.random.default_rng(2).normal(size=(70, 3)))
    post = GPPosterior(model, outcomes)
    n_s = 30
    denom = post.variance + post.noise
    out = torch.empty(25, n_s, dtype=torch.float64)
    post.divided_rows(40, 65, n_s, denom[40:65], out)
    ref = post.covariance(slice(0, n_s), rows=slice(40, 65)) / denom[40:65, None]
    # k − VᵀV cancels: both forms agree to round-off of the prior's scale, not per entry
    torch.testing.assert_close(out, ref, rtol=0.0, atol=1e-9 * float(ref.abs().max()))


def test_divided_rows_of_another_kernel_take_the_covariance_exactly() -> None:
    """StepRewardModel's kernel is not the SE one: its rows are the covariance's, bit
    for bit (column blocks through ``covariance``)."""
    rng = np.random.default_rng(5)
    eps = [rng.normal(size=(int(rng.integers(3, 8)), 2)) for _ in range(20)]
    model = StepRewardModel(2, method="exact")
    model.add(eps[:10], np.array([float(e.sum()) for e in eps[:10]]))
    model.fit()
    post = model.posterior(eps[10:])
    denom = post.variance + post.noise
    out = torch.empty(4, 6, dtype=torch.float64)
    post.divided_rows(2, 6, 6, denom[2:6], out)
    ref = post.covariance(slice(0, 6), rows=slice(2, 6)) / denom[2:6, None]
    assert torch.equal(out, ref)


def test_far_outcomes_take_the_covariance_path() -> None:
    """An outcome far out (|a|²/2 beyond the three-pass form's accuracy) is formed
    through ``covariance``: finite, and equal to it bit for bit."""
    model = _model("ard")
    outcomes = torch.as_tensor(np.random.default_rng(3).normal(size=(12, 3)))
    outcomes[5, 0] = 5e16
    post = GPPosterior(model, outcomes)
    denom = post.variance + post.noise
    out = torch.empty(6, 6, dtype=torch.float64)
    post.divided_rows(6, 12, 6, denom[6:12], out)
    ref = post.covariance(slice(0, 6), rows=slice(6, 12)) / denom[6:12, None]
    assert bool(torch.isfinite(out).all()) and torch.equal(out, ref)
