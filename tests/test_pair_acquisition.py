"""Comparison-query acquisitions: batched pair-EPD against the naive loop, and the rest."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

import arl_wrappers as arl
from arl_wrappers.acquisition import REPSPolicyUpdate
from arl_wrappers.errors import ShapeError
from arl_wrappers.pair_acquisition import (
    PairEPD,
    PairInfoGain,
    PairVariance,
    RandomPairs,
    candidate_pairs,
)


def _model(step: bool = False, seed: int = 0):
    rng = np.random.default_rng(seed)
    if step:
        eps = [rng.normal(size=(int(rng.integers(2, 5)), 2)) for _ in range(14)]
        model = arl.StepRewardModel(2)
        model.add(eps[:4], [e[:, 0].sum() * 10 for e in eps[:4]])
        model.add_comparisons(eps[4:7], eps[7:10], [1.0, 0.0, 0.5])
        model.set_hyperparameters(lengthscale=[1.0, 2.0], outputscale=50.0, noise=4.0)
        return model, eps[10:] + eps[:3]
    x = rng.uniform(-1, 1, size=(30, 2))
    model = arl.GPRewardModel(2)
    model.add(x[:5], 100 * x[:5, 0])
    model.add_comparisons(x[5:9], x[9:13], [1.0, 0.0, 1.0, 0.5])
    model.set_hyperparameters(lengthscale=[0.5, 0.8], outputscale=900.0, noise=40.0)
    return model, x[13:]


@pytest.mark.parametrize("step", [False, True])
def test_batched_pair_epd_equals_the_naive_loop(step):
    model, cands = _model(step)
    n = len(cands)
    pairs = candidate_pairs(n)
    update = REPSPolicyUpdate(0.5)
    acq = PairEPD(kappa=0.0, max_elements=97)  # small chunks: the chunking is exercised
    batched = acq.score(model, cands, pairs, policy_update=update)
    base_mean = model.mean(cands)
    w0 = update(base_mean[None, :])[0]
    naive = torch.zeros(len(pairs), dtype=torch.float64)
    for k, (i, j) in enumerate(pairs.tolist()):
        a = model.as_outcomes([cands[i]] if step else cands[i : i + 1])
        b = model.as_outcomes([cands[j]] if step else cands[j : j + 1])
        mean, var, noise = model.difference_moments(a, b)
        p_a = float(stats.norm.cdf(float(mean[0]) / math.sqrt(2 * noise + float(var[0]))))
        for label, prob in ((1.0, p_a), (0.0, 1.0 - p_a)):
            fant = model.condition_comparisons(a, b, [label])
            w = update(fant.mean(cands)[None, :])[0]
            naive[k] += prob * float((w * (w.log() - w0.log())).sum())
    assert torch.allclose(batched, naive, rtol=1e-6, atol=1e-12)
    assert float(naive.max()) > 1e-3  # the scores carry signal


def _h2(p):
    p = min(max(p, 1e-300), 1 - 1e-16)
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


def _info_gain_by_quad(mu: float, sd: float, noise: float) -> float:
    """I(mu, sd; 2β_c = noise) by adaptive quadrature, breakpoints at the two peaks."""
    c = math.sqrt(noise)
    marg = _h2(stats.norm.cdf(mu / math.sqrt(noise + sd**2)))
    lo, hi = min(mu - 12 * sd, -12 * c), max(mu + 12 * sd, 12 * c)
    cond, _ = integrate.quad(
        lambda h: stats.norm.pdf(h, mu, sd) * _h2(stats.norm.cdf(h / c)),
        lo,
        hi,
        points=sorted({0.0, mu}),
        limit=1000,
        epsabs=1e-15,
        epsrel=1e-13,
    )
    return marg - cond


def test_info_gain_equals_numerical_integration():
    model, cands = _model()
    pairs = candidate_pairs(len(cands))[:20]
    got = PairInfoGain().score(model, cands, pairs)
    mom_a = model.as_outcomes(cands[pairs[:, 0].numpy()])
    mom_b = model.as_outcomes(cands[pairs[:, 1].numpy()])
    mean, var, noise = model.difference_moments(mom_a, mom_b)
    for k in range(len(pairs)):
        ref = _info_gain_by_quad(float(mean[k]), math.sqrt(float(var[k])), 2 * noise)
        assert abs(float(got[k]) - ref) < 1e-9


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_info_gain_is_accurate_when_the_difference_is_far_less_or_more_certain_than_the_answer():
    # sd / √(2β_c) from 0.01 to 100: nodes over h's normal alone were off by 5e-4 at 3
    cases = [(mu, sd) for mu in (0.0, 0.7, -2.5, 6.0) for sd in (0.01, 0.5, 1.0, 3.0, 10.0, 100.0)]
    mean = torch.tensor([m for m, _ in cases], dtype=torch.float64)
    var = torch.tensor([s * s for _, s in cases], dtype=torch.float64)
    got = PairInfoGain()._score(mean, var, 1.0)
    for k, (mu, sd) in enumerate(cases):
        assert float(got[k]) == pytest.approx(_info_gain_by_quad(mu, sd, 1.0), abs=1e-10)


def test_pair_variance_and_threshold_rule():
    model, cands = _model()
    pairs = candidate_pairs(len(cands))
    var = PairVariance().score(model, cands, pairs)
    post = model.posterior(model.as_outcomes(cands))
    full = post.covariance()
    i, j = pairs[:, 0], pairs[:, 1]
    ref = full[i, i] + full[j, j] - 2 * full[i, j]
    assert torch.allclose(var, ref, atol=1e-8)
    best = int(var.argmax())
    a, b = cands[i[best] : i[best] + 1], cands[j[best] : j[best] + 1]
    ratio = PairVariance().noise_ratio(model, a, b)
    assert ratio == pytest.approx(
        math.sqrt((float(ref[best]) + 2 * model.comparison_noise) / (2 * model.comparison_noise))
    )
    assert PairVariance(threshold=ratio * 0.99).wants_query(0.0, model, a, b)
    assert not PairVariance(threshold=ratio * 1.01).wants_query(0.0, model, a, b)


def test_candidate_pairs_all_or_a_seeded_sample():
    assert candidate_pairs(4).tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    p = candidate_pairs(200, max_pairs=500, seed=3)
    assert p.shape == (500, 2) and bool((p[:, 0] < p[:, 1]).all())
    assert len({tuple(r) for r in p.tolist()}) == 500
    assert torch.equal(p, candidate_pairs(200, max_pairs=500, seed=3))
    assert candidate_pairs(1).shape == (0, 2)


def test_random_pairs_is_seeded_and_bad_pairs_are_refused():
    model, cands = _model()
    pairs = candidate_pairs(len(cands))
    s1 = RandomPairs(seed=1).score(model, cands, pairs)
    s2 = RandomPairs(seed=1).score(model, cands, pairs)
    assert torch.equal(s1, s2) and not torch.equal(
        s1, RandomPairs(seed=2).score(model, cands, pairs)
    )
    for bad in ([[0, 0]], [[0, 99]], [[0.0, 1.0]], [0, 1]):
        with pytest.raises(ShapeError, match="pairs"):
            PairVariance().score(model, cands, bad)


@pytest.mark.parametrize("method", ["exact", "inducing"])
def test_step_pair_scores_see_a_sample_and_its_candidate_as_one_episode(method):
    """The learner scores pairs with the candidates as the policy samples too: on the
    inducing path as on the exact one, that equals ``samples=None``, and a pair of one
    episode with itself has a difference of variance 0 (each query episode keeps its
    exact prior variance, added between its copies)."""
    rng = np.random.default_rng(3)
    rated = [rng.normal(size=(6, 2)) for _ in range(12)]
    y = np.array([np.sin(e).sum() for e in rated]) + 0.05 * rng.normal(size=12)
    cands = [rng.normal(size=(5, 2)) for _ in range(5)]
    cands += [np.full((5, 2), 4.0) + 0.1 * rng.normal(size=(5, 2)) for _ in range(2)]
    model = arl.StepRewardModel(2, method=method, n_inducing=10, n_restarts=1, max_iter=5)
    model.add(rated, y)
    model.add_comparisons(rated[:3], rated[3:6], [1.0, 0.0, 0.5])
    model.fit()
    model.set_hyperparameters(lengthscale=[1.0, 1.0], outputscale=1.0, noise=0.05)
    assert model.uses_inducing == (method == "inducing")
    pairs = candidate_pairs(len(cands))
    alone = PairEPD().score(model, cands, pairs)
    assert float(alone.max()) > 0.1  # pairs with a far episode carry signal
    both = PairEPD().score(model, cands, pairs, samples=cands)
    torch.testing.assert_close(both, alone, rtol=1e-9, atol=1e-12)
    _, var, _ = model.difference_moments(cands[5:], cands[5:])
    assert float(var.abs().max()) < 1e-9


@pytest.mark.parametrize("method", ["exact", "inducing"])
def test_step_pair_kernel_is_the_diagonal_of_the_episode_kernel(method):
    rng = np.random.default_rng(7)
    eps = [rng.normal(size=(int(rng.integers(1, 7)), 3)) for _ in range(30)]
    model = arl.StepRewardModel(3, method=method, n_inducing=20)
    model.add(eps[:8], [e[:, 0].sum() for e in eps[:8]])
    model.fit()
    z = model._scale_x(model.as_outcomes(eps[8:]))
    za, zb = z[torch.arange(0, 11)], z[torch.arange(11, 22)]
    assert torch.allclose(model._pair_kernel(za, zb), model._kernel(za, zb).diagonal(), rtol=1e-12)


def test_pair_acquisitions_check_model_seed_update_and_block_size() -> None:
    """As the rating acquisitions: a bad model, seed, policy update or block size is
    refused naming it (they reached an AttributeError, int('x') or a TypeError)."""
    import re

    from arl_wrappers.errors import ConfigurationError
    from arl_wrappers.pair_acquisition import PairEPD, PairVariance, RandomPairs

    model = arl.GPRewardModel(2)
    cand = np.zeros((3, 2))
    pairs = np.array([[0, 1], [1, 2]])
    for acq in (PairVariance(), RandomPairs(seed=0), PairEPD()):
        with pytest.raises(ConfigurationError, match="^model: expected a GPRewardModel"):
            acq.score(None, cand, pairs)
    with pytest.raises(ConfigurationError, match="^policy_update: expected None, a PolicyUpdate"):
        PairEPD().score(model, cand, pairs, policy_update="reps")
    for seed in (2.5, "3", True, -1, 2**32):
        with pytest.raises(ConfigurationError, match=re.escape("seed:")):
            RandomPairs(seed=seed)
    np.testing.assert_array_equal(
        RandomPairs(seed=np.int64(3)).score(model, cand, pairs).numpy(),
        RandomPairs(seed=3).score(model, cand, pairs).numpy(),
    )
    for bad in (True, 0, 1.5):
        with pytest.raises(ConfigurationError, match="^max_elements:"):
            PairEPD(max_elements=bad)
    assert PairEPD(max_elements=np.int64(64)).max_elements == 64
