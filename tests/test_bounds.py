"""The via-point information bound (benchmarks/bounds/via_point_bound.py) that
REPRODUCTION.md's Table 2 verdict rests on: the simulated ideal learner attains the
Cramér-Rao loss σ·sqrt(π/k)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.bounds.via_point_bound import cramer_rao_loss, simulate


def test_cramer_rao_loss_closed_form():
    assert cramer_rao_loss(5) == pytest.approx(20.0 * math.sqrt(math.pi / 5))
    assert cramer_rao_loss(20, noise_std=10.0) == pytest.approx(10.0 * math.sqrt(math.pi / 20))


@pytest.mark.parametrize(("k", "slope"), [(20, 100.0), (10, 1000.0)])
def test_ideal_learner_attains_the_bound(k, slope):
    rewards = simulate(k, radius=0.9 * 100.0 / slope, trials=400, slope=slope, seed=1)
    loss = 1000.0 - rewards
    assert np.all(loss >= 0.0)
    # the MLE's mean loss is the bound to within the Monte-Carlo error (~3 %)
    assert loss.mean() == pytest.approx(cramer_rao_loss(k), rel=0.1)
