"""Above ``max_exact`` answers, a model with several raters or with comparisons fits
its hyper-parameters on ``fit_ratings`` of them (as the one-rater path does), drawn
within each rater's ratings and comparisons; its posterior conditions on all."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch

import arl_wrappers as arl


def _data(m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.5, 1.5, (m, 2))
    y = 100.0 - 40.0 * np.sum((x - 0.3) ** 2, axis=1) + rng.normal(0, 5.0, m)
    return x, y


def _model(**kw) -> arl.GPRewardModel:
    return arl.GPRewardModel(2, n_restarts=1, max_iter=40, seed=0, **kw)


def _filled(model: arl.GPRewardModel) -> arl.GPRewardModel:
    x, y = _data(300)
    raters = ["a"] * 200 + ["b"] * 97 + ["c"] * 3  # c: a rater with very few ratings
    model.add(x, y + np.where(np.array(raters) == "b", 5.0, 0.0), raters=raters)
    xa, xb = _data(40, seed=1)[0], _data(40, seed=2)[0]
    labels = (np.sum((xa - 0.3) ** 2, 1) < np.sum((xb - 0.3) ** 2, 1)).astype(float)
    model.add_comparisons(xa, xb, labels, raters="a")
    return model


def test_the_subset_keeps_every_rater_and_the_gram_is_the_subsets() -> None:
    model = _filled(_model(max_exact=100, fit_ratings=120))
    n_obs = 340
    keep = model._fit_subset(n_obs)
    assert keep is not None
    idx = keep.numpy()
    assert np.all(np.diff(idx) > 0) and 115 <= len(idx) <= 130
    raters = np.array(["a"] * 200 + ["b"] * 97 + ["c"] * 3)
    per = Counter(raters[idx[idx < 300]])
    # in proportion to each rater's ratings (200 : 97); of c's 3 at least 2
    assert per["c"] == 2 and abs(per["a"] - 71) <= 1 and abs(per["b"] - 34) <= 1
    assert abs(int((idx >= 300).sum()) - 14) <= 1  # comparisons in proportion too
    sizes = []
    real = model._fit_gram
    model._fit_gram = lambda obs: (sizes.append(len(obs)), real(obs))[1]  # type: ignore[method-assign]
    model.fit()
    assert sizes and set(sizes) == {len(idx)}
    assert model._fit_subset(n_obs).tolist() == idx.tolist()  # seeded: the same draw


def test_the_posterior_after_a_subset_fit_conditions_on_every_answer() -> None:
    model = _filled(_model(max_exact=100, fit_ratings=120))
    model.fit()
    exact = _filled(_model(method="exact"))
    exact.load_state_dict(model.state_dict() | {"config": exact.state_dict()["config"]})
    q = torch.as_tensor(_data(50, seed=5)[0])
    mean, std = model.predict(q)
    ref_mean, ref_std = exact.predict(q)
    # (the two Laplace modes agree to Newton's tolerance: ~1e-10 of the ratings' scale)
    torch.testing.assert_close(mean, ref_mean, rtol=0, atol=1e-6)
    torch.testing.assert_close(std, ref_std, rtol=0, atol=1e-6)


@pytest.mark.parametrize("kw", [{"method": "exact"}, {"max_exact": 400}, {"fit_ratings": 400}])
def test_no_subset_where_the_one_rater_path_would_keep_all(kw: dict) -> None:
    model = _filled(_model(**({"max_exact": 100, "fit_ratings": 120} | kw)))
    assert model._fit_subset(340) is None


def test_a_subset_fit_lands_near_the_fit_on_everything() -> None:
    """The hyper-parameters of the subset fit are those of the data, not of noise: within
    a factor 2 of the fit on all 340 answers (ML-II on 120 of them; the lengthscales
    here, 6.6 and 11.3 on outcomes spanning 3, are loosely determined)."""
    sub = _filled(_model(max_exact=100, fit_ratings=120))
    sub.fit()
    full = _filled(_model(method="exact"))
    full.fit()
    ratio = (sub.lengthscale / full.lengthscale).numpy()
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    noise_sub = {k: v["noise"] for k, v in sub.rater_parameters().items()}
    noise_full = {k: v["noise"] for k, v in full.rater_parameters().items()}
    for rater in ("a", "b"):
        assert 0.4 < noise_sub[rater] / noise_full[rater] < 2.5, (rater, noise_sub, noise_full)
    q = torch.as_tensor(_data(50, seed=5)[0])
    gap = (sub.mean(q) - full.mean(q)).abs().max()
    assert float(gap) < 3.0  # rating units; the ratings span about 200, noise std 5


def test_a_step_model_fits_every_episode() -> None:
    model = arl.StepRewardModel(step_dim=2)
    assert model._fit_subset(10**6) is None
