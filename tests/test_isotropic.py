"""GPRewardModel(ard=False): one lengthscale, isotropic in outcome units."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arl_wrappers import GPRewardModel, StepRewardModel
from arl_wrappers.errors import ConfigurationError, ValueRangeError


def _closed_form(x, y, xs, ls, os_, noise):
    """Textbook GP posterior mean and std with k = os·exp(−½‖x − x′‖²/ℓ²)."""

    def k(a, b):
        d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
        return os_ * np.exp(-0.5 * d2 / ls**2)

    kxx = k(x, x) + noise * np.eye(len(x))
    kxs = k(x, xs)
    mean = kxs.T @ np.linalg.solve(kxx, y)
    var = os_ - np.einsum("ij,ij->j", kxs, np.linalg.solve(kxx, kxs))
    return mean, np.sqrt(var)


def _data(seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(12, 2)) * np.array([1.0, 5.0])  # dimensions of unequal spread
    y = 10.0 - np.linalg.norm(x, axis=1) + 0.1 * rng.normal(size=12)
    return x, y, rng.normal(size=(7, 2)) * np.array([1.0, 5.0])


def test_isotropic_posterior_equals_the_closed_form_with_one_lengthscale() -> None:
    x, y, xs = _data()
    model = GPRewardModel(2, standardize=False, scale_outcomes=False, ard=False)
    model.add(x, y)
    model.set_hyperparameters(lengthscale=2.5, outputscale=4.0, noise=0.01)
    mean, std = model.predict(xs)
    ref_mean, ref_std = _closed_form(x, y, xs, 2.5, 4.0, 0.01)
    np.testing.assert_allclose(mean.numpy(), ref_mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(std.numpy(), ref_std, rtol=1e-9, atol=1e-9)


def test_isotropic_scaling_uses_one_scale_and_the_fit_one_lengthscale() -> None:
    x, y, xs = _data(1)
    model = GPRewardModel(2, ard=False, seed=3)
    model.add(x, y)
    model.fit()
    ls = model.lengthscale.numpy()
    assert ls.shape == (2,) and ls[0] == pytest.approx(ls[1], rel=1e-12)
    scale = model._x_scale.numpy()
    std = x.std(axis=0, ddof=1)
    np.testing.assert_allclose(scale, np.full(2, np.sqrt(np.mean(std**2))), rtol=1e-12)
    # in outcome and rating units it is the textbook GP with that one lengthscale
    mean, std_ = model.predict(xs)
    prior = model.prior_mean
    assert prior == pytest.approx(y.mean(), rel=1e-12)
    ref_mean, ref_std = _closed_form(x, y - prior, xs, float(ls[0]), model.outputscale, model.noise)
    np.testing.assert_allclose(mean.numpy() - prior, ref_mean, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(std_.numpy(), ref_std, rtol=1e-7, atol=1e-7)


def test_ard_default_differs_from_isotropic_and_keeps_two_lengthscales() -> None:
    x, y, _ = _data(2)
    ard = GPRewardModel(2, seed=0)
    ard.add(x, y)
    ard.fit()
    ls = ard.lengthscale.numpy()
    assert not np.isclose(ls[0], ls[1], rtol=1e-3)
    assert "ard" not in ard.state_dict()["config"]


def test_isotropic_state_round_trip() -> None:
    x, y, xs = _data(3)
    model = GPRewardModel(2, ard=False)
    model.add(x, y)
    model.fit()
    state = model.state_dict()
    assert state["config"]["ard"] is False and tuple(state["lengthscale"].shape) == (2,)
    back = GPRewardModel(2, ard=False)
    back.load_state_dict(state)
    m1, s1 = model.predict(xs)
    m2, s2 = back.predict(xs)
    assert torch.equal(m1, m2) and torch.equal(s1, s2)


def test_isotropic_refusals_name_the_argument() -> None:
    model = GPRewardModel(2, ard=False)
    with pytest.raises(ValueRangeError, match="lengthscale"):
        model.set_hyperparameters(lengthscale=[1.0, 2.0])
    with pytest.raises(ConfigurationError, match="ard"):
        GPRewardModel(2, ard="no")
    with pytest.raises(ConfigurationError, match="ard"):
        StepRewardModel(step_dim=2, ard=False)
    with pytest.raises(ConfigurationError, match="ard"):  # before its first episodes too
        StepRewardModel(ard=False)


def test_isotropic_model_file_round_trip(tmp_path) -> None:
    x, y, xs = _data(4)
    model = GPRewardModel(2, ard=False)
    model.add(x, y)
    model.fit()
    model.save(tmp_path / "m.pt")
    back = GPRewardModel.load(tmp_path / "m.pt")
    assert back.ard is False
    m1, s1 = model.predict(xs)
    m2, s2 = back.predict(xs)
    # GPyTorch's constraint transforms round-trip the outputscale to ~1 ulp
    torch.testing.assert_close(m2, m1, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(s2, s1, rtol=1e-12, atol=1e-12)
