"""StepRewardModel.fit's degenerate-ratings rule looks at what the step model fits, the
ratings less their prior mean c·W_i: ratings that a constant reward per step explains
hold default hyper-parameters (as equal ratings do for GPRewardModel), and equal ratings
of episodes of unequal length are fitted (they say the per-step reward differs)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from arl_wrappers import StepRewardModel
from arl_wrappers.reward_model import DegenerateRatingsWarning

LENGTHS = [3, 8, 5, 12, 6, 9]


def episodes() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.normal(size=(n, 2)) for n in LENGTHS]


def test_ratings_a_constant_step_reward_explains_keep_default_hyperparameters() -> None:
    model = StepRewardModel(step_dim=2, method="exact")
    model.add(episodes(), np.array(LENGTHS, float))  # reward 1 per step: rating = T_i
    assert np.abs(model._scaled_y().numpy()).max() < 1e-12  # nothing left to explain
    with pytest.warns(DegenerateRatingsWarning, match="equal their prior mean c·W_i"):
        model.fit()
    # the defaults of the degenerate path (internal outputscale 1, noise 0.1), in
    # rating units through the rating std, not ML-II's collapse to the bounds
    y_std = float(np.std(LENGTHS, ddof=1))
    assert model.outputscale == pytest.approx(y_std**2, rel=1e-9)
    assert model.noise == pytest.approx(0.1 * y_std**2, rel=1e-9)
    _, std = model.predict([np.full((10, 2), 8.0)])  # far from every rated step
    assert float(std[0]) == pytest.approx(10 * y_std, rel=1e-6)  # the prior: 10 steps


def test_equal_ratings_of_unequal_lengths_are_fitted() -> None:
    model = StepRewardModel(step_dim=2, method="exact")
    model.add(episodes(), np.full(len(LENGTHS), 6.0))
    assert np.abs(model._scaled_y().numpy()).max() > 1.0  # per-step reward must differ
    with warnings.catch_warnings():
        warnings.simplefilter("error", DegenerateRatingsWarning)
        fit = model.fit()
    assert np.isfinite(fit["mll"]) and fit["outputscale"] > 1e-3


def test_equal_ratings_of_equal_lengths_stay_degenerate() -> None:
    rng = np.random.default_rng(4)
    model = StepRewardModel(step_dim=2, method="exact")
    model.add([rng.normal(size=(5, 2)) for _ in range(6)], np.full(6, 5.0))
    with pytest.warns(DegenerateRatingsWarning):
        model.fit()
