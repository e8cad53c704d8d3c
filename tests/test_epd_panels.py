"""EPD's gain matrix from symmetric panels, and the posterior shared among worker threads.

References: the covariance formed directly (``GPPosterior.covariance``), the row path
(``divided_rows``), the naive per-candidate EPD loop, and the one-thread posterior.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arl_wrappers import GPRewardModel, StepRewardModel
from arl_wrappers import acquisition as acquisition_module
from arl_wrappers import reward_model as reward_model_module
from arl_wrappers.acquisition import EPD
from arl_wrappers.reward_model import GPPosterior
from benchmarks.reference import naive_epd


def _model(kind: str, m: int = 40, d: int = 3) -> GPRewardModel:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(m, d))
    y = 50.0 * np.cos(x).sum(1) + rng.normal(size=m)
    if kind == "inducing":
        model = GPRewardModel(d, method="inducing", n_inducing=16)
    else:
        model = GPRewardModel(d, ard=kind != "isotropic")
    model.add(x, y)
    model.fit()
    return model


@pytest.mark.parametrize("kind", ["ard", "isotropic", "inducing"])
def test_panels_fill_the_gain_matrix_of_the_covariance(kind: str) -> None:
    """Panels of disjoint rows (some of one row, the last short) give C / d[:, None]
    for all N x N entries: each upper block formed once, its mirror from it."""
    model = _model(kind)
    outcomes = torch.as_tensor(np.random.default_rng(2).normal(size=(37, 3)))
    post = GPPosterior(model, outcomes)
    assert post.has_panels()
    denom = post.variance + post.noise
    out = torch.full((37, 37), float("nan"), dtype=torch.float64)
    buf = torch.empty(37 * 37, dtype=torch.float64)
    for r0, r1 in [(0, 10), (10, 11), (11, 30), (30, 37)]:
        post.divided_panel(r0, r1, denom, out, buf)
    ref = post.covariance() / denom[:, None]
    torch.testing.assert_close(out, ref, rtol=0.0, atol=1e-9 * float(ref.abs().max()))
    rows = torch.empty(37, 37, dtype=torch.float64)
    post.divided_rows(0, 37, 37, denom, rows)
    torch.testing.assert_close(out, rows, rtol=0.0, atol=1e-9 * float(ref.abs().max()))


def test_no_panels_for_another_kernel_or_far_outcomes() -> None:
    rng = np.random.default_rng(5)
    eps = [rng.normal(size=(int(rng.integers(3, 8)), 2)) for _ in range(12)]
    step = StepRewardModel(2, method="exact")
    step.add(eps[:6], np.array([float(e.sum()) for e in eps[:6]]))
    step.fit()
    assert not step.posterior(eps[6:]).has_panels()
    outcomes = torch.as_tensor(rng.normal(size=(8, 3)))
    outcomes[3, 1] = 5e16
    assert not GPPosterior(_model("ard"), outcomes).has_panels()


@pytest.mark.parametrize("threads", [1, 2])
def test_epd_from_panels_matches_the_rows_and_the_naive_loop(threads: int) -> None:
    """With the panel path switched on for a small problem, EPD equals the naive loop
    (refit and SciPy REPS per candidate) and the row path (candidates = samples)."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(15, 3))
    model = GPRewardModel(3)
    model.add(x, 100 * np.sin(2 * x).sum(1) + rng.normal(0, 5, 15))
    model.fit()
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(70, 3)))
    saved, old_threads = acquisition_module._PANEL_RANGE, torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        acquisition_module._PANEL_RANGE = (10**9, 10**9)
        rows = EPD().score(model, cand)
        acquisition_module._PANEL_RANGE = (16, 2048)
        panels = EPD().score(model, cand)
    finally:
        acquisition_module._PANEL_RANGE = saved
        torch.set_num_threads(old_threads)
    ref = naive_epd(model, cand, cand, 0.5)
    np.testing.assert_allclose(panels.numpy(), ref, rtol=1e-6)
    torch.testing.assert_close(panels, rows, rtol=1e-8, atol=1e-14)


def test_epd_of_separate_samples_keeps_the_row_path() -> None:
    """Samples other than the candidates: no symmetry, the row path (scores unchanged
    whatever the panel range)."""
    rng = np.random.default_rng(4)
    model = _model("ard")
    cand = torch.as_tensor(rng.normal(size=(30, 3)))
    samples = torch.as_tensor(rng.normal(size=(20, 3)))
    saved = acquisition_module._PANEL_RANGE
    try:
        acquisition_module._PANEL_RANGE = (1, 2048)
        a = EPD().score(model, cand, samples=samples)
    finally:
        acquisition_module._PANEL_RANGE = saved
    assert torch.equal(a, EPD().score(model, cand, samples=samples))


def test_posterior_shared_among_threads_and_kept_in_scratch() -> None:
    """Blocks of the posterior on two worker threads give the one-block posterior to
    round-off; a scratch dict keeps the factor (the same buffer on the next call) and
    changes no value."""
    model = _model("ard", m=60)
    outcomes = torch.as_tensor(np.random.default_rng(6).normal(size=(700, 3)))
    one = model.posterior(outcomes)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # the caller on one thread, as EPD runs it
        shared = model.posterior(outcomes, threads=2)
        scratch: dict = {}
        kept = model.posterior(outcomes, threads=2, scratch=scratch)
        assert torch.equal(kept._v, shared._v)
        ptr = kept._v.data_ptr()
        again = model.posterior(outcomes[:500], threads=2, scratch=scratch)
        alone = model.posterior(outcomes, scratch={})
    finally:
        torch.set_num_threads(old)
    for post in (shared, kept):
        torch.testing.assert_close(post.mean, one.mean, rtol=1e-12, atol=1e-9)
        torch.testing.assert_close(post.variance, one.variance, rtol=1e-10, atol=1e-9)
    assert again._v.data_ptr() == ptr == scratch["gp_factor"].data_ptr()
    # one block with a scratch: the very numbers (and layout) of the plain posterior
    assert torch.equal(alone.mean, one.mean) and torch.equal(alone.variance, one.variance)
    assert torch.equal(alone._v, one._v) and alone._v.stride() == one._v.stride()


def test_large_factor_is_not_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(reward_model_module, "_KEPT_FACTOR_ELEMENTS", 100)
    model = _model("ard")
    scratch: dict = {}
    post = model.posterior(torch.zeros(10, 3, dtype=torch.float64), scratch=scratch)
    assert "gp_factor" not in scratch and post._v.shape == (40, 10)
