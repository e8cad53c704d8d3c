"""Acquisition functions against closed forms; batched EPD against a naive reference.

The naive EPD (``benchmarks.reference``) builds, per candidate and sigma point, a new
GP on the augmented data with the same hyper-parameters (``GPRewardModel.condition``) and
solves each REPS dual with ``scipy.optimize.brentq`` on its gradient g'(η) = ε − KL(w_η‖u).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy import stats

from arl_wrappers import GPRewardModel
from arl_wrappers.acquisition import (
    EI,
    EPD,
    LCB,
    PI,
    UCB,
    Hedge,
    Random,
    REPSPolicyUpdate,
    gp_ucb_beta,
    make_acquisition,
)
from arl_wrappers.errors import ARLError, ConfigurationError
from benchmarks.reference import naive_epd


def make_model(rng, m=12, d=3, standardize=True):
    x = rng.uniform(-1, 1, size=(m, d))
    y = 100 * np.sin(2 * x).sum(1) + rng.normal(0, 5, m)
    model = GPRewardModel(d, standardize=standardize, scale_outcomes=standardize)
    model.add(x, y)
    model.set_hyperparameters(
        lengthscale=rng.uniform(0.3, 1.5, d),
        outputscale=float(rng.uniform(500, 5000)),
        noise=float(rng.uniform(4, 100)),
    )
    return model


OFFSETS = {
    ("sigma", False): lambda s, lat, b: [s, -s],
    ("sigma", True): lambda s, lat, b: [max(s - math.sqrt(b), 0), -max(s - math.sqrt(b), 0)],
    ("ucb", False): lambda s, lat, b: [s],
    ("lcb", False): lambda s, lat, b: [-s],
    ("ucb", True): lambda s, lat, b: [max(s - math.sqrt(b), 0)],
}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 25),
    m=st.integers(1, 10),
    d=st.integers(1, 4),
    epsilon=st.floats(0.05, 1.0),
    variant=st.sampled_from(sorted(OFFSETS)),
    separate_samples=st.booleans(),
)
def test_batched_epd_matches_naive(seed, n, m, d, epsilon, variant, separate_samples):
    # ε ≥ log N is the greedy limit (docs/algorithms.md §5.2): weights become one-hot and a
    # fantasy that flips the best sample has KL ~ 1/η_min (exact logs: 1e8; the naive
    # reference underflows to inf). Keep the bound active, as REPS users do.
    assume(epsilon < 0.8 * math.log(n))
    rng = np.random.default_rng(seed)
    model = make_model(rng, m=m, d=d)
    samples = torch.as_tensor(rng.uniform(-1.2, 1.2, size=(n, d)))
    if separate_samples:
        candidates = torch.as_tensor(rng.uniform(-1.2, 1.2, size=(max(2, n // 2), d)))
    else:
        candidates = samples
    strategy, remove = variant
    acq = EPD(strategy=strategy, remove_human_noise=remove, epsilon=epsilon)
    batched = acq.score(model, candidates, samples=samples if separate_samples else None)
    ref = naive_epd(model, candidates, samples, epsilon, OFFSETS[variant])
    # A base weight below float64's range (e.g. log weight -1855 for a sample far below
    # the others) makes the naive reference, which takes logs of weights, infinite; the
    # batched EPD keeps exact logs (HEAD's code gives the same numbers there).
    assume(np.isfinite(ref).all())
    np.testing.assert_allclose(batched.numpy(), ref, rtol=1e-6, atol=1e-9)
    assert torch.all(batched >= 0)


def test_mc_strategy_matches_naive_with_the_same_draws():
    rng = np.random.default_rng(3)
    model = make_model(rng)
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(15, 3)))
    acq = EPD(strategy="mc", n_samples=7, seed=11, epsilon=0.4)
    draws = torch.randn(7, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    ref = naive_epd(model, cand, cand, 0.4, lambda s, lat, b: [s * float(z) for z in draws])
    np.testing.assert_allclose(acq.score(model, cand).numpy(), ref, rtol=1e-6, atol=1e-9)


def test_epd_is_zero_where_a_rating_cannot_move_the_weights():
    rng = np.random.default_rng(0)
    model = make_model(rng, d=2)
    near = torch.as_tensor(rng.uniform(-1, 1, size=(10, 2)))
    far = torch.tensor([[1e4, 1e4], [-1e4, 2e4]], dtype=torch.float64)
    scores = EPD().score(model, torch.cat([near, far]), samples=near)
    assert torch.all(scores[:10] > 1e-6)
    np.testing.assert_allclose(scores[10:].numpy(), 0.0, atol=1e-12)


def test_epd_chunking_does_not_change_scores():
    rng = np.random.default_rng(5)
    model = make_model(rng)
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(40, 3)))
    whole = EPD().score(model, cand)
    chunked = EPD(max_elements=2 * 40 * 3).score(model, cand)  # 3 columns per chunk
    torch.testing.assert_close(whole, chunked, rtol=1e-12, atol=1e-15)


def test_epd_on_worker_threads_matches_one_thread_and_the_generic_path():
    """The fused path's chunks shared among worker threads (arl_wrappers._parallel) give
    the one-thread numbers; the generic rank_one_kl path agrees with it."""
    from arl_wrappers import acquisition as acquisition_module

    rng = np.random.default_rng(12)
    model = make_model(rng)
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(300, 3)))
    samples = torch.as_tensor(rng.uniform(-1, 1, size=(120, 3)))
    threads = torch.get_num_threads()
    old = acquisition_module._MIN_CHUNK_COLUMNS
    try:
        acquisition_module._MIN_CHUNK_COLUMNS = 8  # several chunks per worker
        torch.set_num_threads(1)
        one = EPD().score(model, cand)
        one_s = EPD().score(model, cand, samples=samples)
        torch.set_num_threads(2)
        two = EPD().score(model, cand)
        two_s = EPD().score(model, cand, samples=samples)
        assert torch.get_num_threads() == 2  # the caller's setting is restored
    finally:
        acquisition_module._MIN_CHUNK_COLUMNS = old
        torch.set_num_threads(threads)
    torch.testing.assert_close(one, two, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(one_s, two_s, rtol=1e-9, atol=1e-14)
    update = REPSPolicyUpdate(0.5)
    generic = EPD().score(model, cand, policy_update=lambda r: update(r))
    torch.testing.assert_close(one, generic, rtol=1e-8, atol=1e-12)


def test_epd_accepts_any_policy_update_callable():
    rng = np.random.default_rng(2)
    model = make_model(rng)
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(12, 3)))
    update = REPSPolicyUpdate(0.3)
    plain = EPD().score(model, cand, policy_update=lambda r: update(r))
    with_logs = EPD().score(model, cand, policy_update=update)
    torch.testing.assert_close(plain, with_logs, rtol=1e-8, atol=1e-12)

    def softmax_update(rewards):  # a different learner: fixed-temperature softmax
        return torch.softmax(rewards / 50.0, dim=-1)

    ref = naive_epd(
        model, cand, cand, 0.5, update=lambda r: softmax_update(torch.as_tensor(r)[None])[0].numpy()
    )
    np.testing.assert_allclose(
        EPD().score(model, cand, policy_update=softmax_update).numpy(), ref, rtol=1e-8
    )
    with pytest.raises(ARLError, match="policy_update"):
        EPD().score(model, cand, policy_update=lambda r: r[:, :2])


def test_epd_uses_an_updates_rank_one_kl_and_checks_its_shape():
    rng = np.random.default_rng(8)
    model = make_model(rng)
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(9, 3)))
    update = REPSPolicyUpdate(0.4)
    calls = []

    class Fused:
        def __call__(self, rewards):
            return update(rewards)

        def rank_one_kl(self, mean, directions, steps):
            calls.append((tuple(directions.shape), tuple(steps.shape)))
            return update.rank_one_kl(mean, directions, steps)

    fused = EPD(epsilon=0.4).score(model, cand, policy_update=Fused())
    assert calls == [((9, 9), (2, 9))]
    generic = EPD(epsilon=0.4).score(model, cand, policy_update=lambda r: update(r))
    torch.testing.assert_close(fused, generic, rtol=1e-8, atol=1e-12)

    class WrongShape(Fused):
        def rank_one_kl(self, mean, directions, steps):
            return torch.zeros(3)

    with pytest.raises(ARLError, match="rank_one_kl"):
        EPD().score(model, cand, policy_update=WrongShape())


@pytest.fixture
def fitted():
    rng = np.random.default_rng(7)
    model = make_model(rng, m=15, d=2)
    cand = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(50, 2)))
    mean, std = model.predict(cand)
    best = float(model.mean(model.train_outcomes).max())
    return model, cand, mean.numpy(), std.numpy(), best


def test_pi_and_ei_closed_forms(fitted):
    model, cand, mean, std, best = fitted
    xi = 0.05
    margin = xi * model._y_std
    z = (mean - best - margin) / std
    np.testing.assert_allclose(PI(xi=xi).score(model, cand).numpy(), stats.norm.cdf(z), rtol=1e-10)
    ei = (mean - best - margin) * stats.norm.cdf(z) + std * stats.norm.pdf(z)
    np.testing.assert_allclose(EI(xi=xi).score(model, cand).numpy(), ei, rtol=1e-9, atol=1e-9)


def test_gp_ucb_schedule_and_scores(fitted):
    model, cand, mean, std, _ = fitted
    n, d, delta = model.n_ratings + 1, 2, 0.1
    gamma = 2 * math.log(n ** (d / 2 + 2) * math.pi**2 / (3 * delta))
    assert gp_ucb_beta(n, d, delta) == pytest.approx(gamma, rel=1e-12)
    np.testing.assert_allclose(
        UCB(delta=delta).score(model, cand).numpy(), mean + math.sqrt(gamma) * std, rtol=1e-12
    )
    np.testing.assert_allclose(
        LCB(delta=delta, v=0.2).score(model, cand).numpy(),
        mean - math.sqrt(0.2 * gamma) * std,
        rtol=1e-12,
    )


def test_noise_threshold_rule(fitted):
    model, cand, _, std, _ = fitted
    ratio = np.sqrt(std**2 + model.noise) / math.sqrt(model.noise)
    assert np.all(ratio >= 1)
    lam = float(np.median(ratio))
    pi = PI(threshold=lam)
    decisions = [pi.wants_query(0.5, model, cand[i]) for i in range(len(cand))]
    assert decisions == [bool(r > lam) for r in ratio]
    assert PI(threshold=None).wants_query(0.0, model, cand[0])
    epd = EPD(kappa=0.02)
    assert epd.wants_query(0.02, model, cand[0]) and not epd.wants_query(0.0199, model, cand[0])


def test_hedge_softmax_and_gains(fitted):
    model, cand, *_ = fitted
    hedge = Hedge([PI(), EI(), UCB()], eta=2.0, seed=0)
    hedge.gains = np.array([0.0, 1.0, -1.0])
    p = np.exp(2.0 * np.array([0.0, 1.0, -1.0]))
    np.testing.assert_allclose(hedge.probabilities(), p / p.sum(), rtol=1e-12)
    scores = hedge.score(model, cand)
    member = hedge.portfolio[hedge.last_choice]
    torch.testing.assert_close(scores, member.score(model, cand))
    nominees = torch.stack([cand[int(m.score(model, cand).argmax())] for m in hedge.portfolio])
    expected = hedge.gains + (model.mean(nominees) / model._y_std).numpy()
    hedge.after_query(model)
    np.testing.assert_allclose(hedge.gains, expected, rtol=1e-12)
    # picks follow the softmax: with one dominant gain, almost always that member
    hedge.gains = np.array([0.0, 10.0, 0.0])
    picks = [hedge.score(model, cand) is not None and hedge.last_choice for _ in range(200)]
    assert picks.count(1) > 190


def test_random_scores_are_seeded(fitted):
    model, cand, *_ = fitted
    a = Random(seed=3).score(model, cand)
    b = Random(seed=3).score(model, cand)
    torch.testing.assert_close(a, b)
    assert a.shape == (50,) and float(a.min()) >= 0 and float(a.max()) < 1


@pytest.mark.parametrize(
    ("build", "argument"),
    [
        (lambda: EPD(strategy="bogus"), "strategy"),
        (lambda: EPD(kappa=-1), "kappa"),
        (lambda: EPD(n_samples=0), "n_samples"),
        (lambda: PI(threshold=0), "threshold"),
        (lambda: PI(xi=float("nan")), "xi"),
        (lambda: UCB(delta=1.5), "delta"),
        (lambda: Hedge([]), "portfolio"),
        (lambda: Hedge([EPD()]), "portfolio"),
        (lambda: REPSPolicyUpdate(0), "epsilon"),
        (lambda: make_acquisition("nope"), "acquisition"),
    ],
)
def test_bad_configuration_names_the_argument(build, argument):
    with pytest.raises(ARLError, match=argument):
        build()


def test_make_acquisition_by_name():
    assert isinstance(make_acquisition("epd", kappa=0.1), EPD)
    assert make_acquisition("PI").threshold == 1.1
    acq = EI()
    assert make_acquisition(acq) is acq
    assert issubclass(ConfigurationError, ARLError)
    # a misspelt keyword is refused with the class's parameters, not a TypeError
    with pytest.raises(ConfigurationError, match=r"acquisition: 'epd' takes no \['kapa'\]"):
        make_acquisition("epd", kapa=0.1)
    with pytest.raises(ConfigurationError, match=r"takes no \['kappa'\]; it takes \['xi'"):
        make_acquisition("pi", kappa=0.1)
    # keywords with a built object would be ignored: refused
    with pytest.raises(ConfigurationError, match=r"\['threshold'\] go with a name only"):
        make_acquisition(acq, threshold=2.0)
