"""Acquisition functions at their public boundary: bad candidates are refused by name."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import arl_wrappers as arl
from arl_wrappers.acquisition import EI, EPD, LCB, PI, UCB, Hedge, Random
from arl_wrappers.errors import ARLError

ACQUISITIONS = [PI, EI, UCB, LCB, Random, Hedge, EPD]


@pytest.fixture(scope="module")
def model() -> arl.GPRewardModel:
    m = arl.GPRewardModel(2, standardize=False, scale_outcomes=False)
    m.add(np.array([[0.0, 0.0], [1.0, 0.5], [0.3, 0.9]]), np.array([1.0, 2.0, 0.5]))
    m.set_hyperparameters(lengthscale=0.7, outputscale=1.5, noise=0.1)
    return m


@pytest.mark.parametrize("cls", ACQUISITIONS, ids=lambda c: c.__name__)
@pytest.mark.parametrize(
    "bad",
    [
        [[0.0, float("nan")]],
        [[0.0, 1.0, 2.0]],
        np.zeros((0, 2)),
        [["a", "b"]],
        torch.tensor([[float("inf"), 0.0]], dtype=torch.float64),
    ],
    ids=["nan", "width", "empty", "strings", "inf-tensor"],
)
def test_bad_candidates_are_refused_by_name(model, cls, bad) -> None:
    # before: the error named `outcomes` (the model's argument), or Random accepted anything
    with pytest.raises(ARLError, match="candidates"):
        cls().score(model, bad)


def test_bad_samples_are_refused_by_name(model) -> None:
    with pytest.raises(ARLError, match="samples"):
        EPD().score(model, np.zeros((3, 2)), samples=np.zeros((2, 3)))


@pytest.mark.parametrize("cls", ACQUISITIONS, ids=lambda c: c.__name__)
def test_lists_score_like_tensors(model, cls) -> None:
    cand = np.array([[0.1, 0.2], [0.8, 0.4], [2.0, -1.0]])
    kw = {"seed": 0} if cls is Hedge else {}
    a = cls(**kw).score(model, cand.tolist())
    b = cls(**kw).score(model, torch.as_tensor(cand))
    torch.testing.assert_close(a, b, rtol=0, atol=0)


@settings(max_examples=40, deadline=None)
@given(
    cand=hnp.arrays(
        dtype=np.float64,
        shape=hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=4),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
    ),
    which=st.sampled_from(ACQUISITIONS),
)
def test_any_candidates_are_scored_or_refused_by_name(model, cand, which) -> None:
    try:
        scores = which().score(model, cand)
    except ARLError as exc:
        assert "candidates" in str(exc)
        return
    rows = cand.reshape(1, -1) if cand.ndim == 1 else cand  # a (d,) vector is one row
    assert rows.ndim == 2 and rows.shape[1] == 2 and rows.shape[0] >= 1
    assert np.isfinite(cand).all() and np.abs(cand).max() <= 1e100
    assert scores.shape == (rows.shape[0],)
    assert bool(torch.isfinite(scores).all())
