"""Tests of the batched REPS / C-REPS weights against SciPy L-BFGS-B references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.special import logsumexp

from arl_wrappers.errors import ARLError, ShapeError, ValueRangeError
from arl_wrappers.policy_search import (
    DEFAULT_ETA_MIN,
    creps_dual,
    creps_dual_grad,
    creps_log_weights,
    creps_weights,
    reps_dual,
    reps_dual_grad,
    reps_log_weights,
    reps_rank_one_kl,
    reps_weights,
)
from arl_wrappers.policy_search import rank_one as reps_module

# --------------------------------------------------------------------------------------
# references (independent NumPy/SciPy code, one row at a time)
# --------------------------------------------------------------------------------------


def scipy_reps(R: np.ndarray, eps: float, eta_min: float = DEFAULT_ETA_MIN):
    """Minimise the episodic REPS dual of one row with L-BFGS-B; return (w, eta)."""
    N = R.shape[0]
    span = R.max() - R.min()

    def dual(x: np.ndarray) -> tuple[float, np.ndarray]:
        eta = x[0]
        z = R / eta
        lse = logsumexp(z)
        log_w = z - lse
        g = eta * eps + eta * (lse - math.log(N))
        kl = float(np.sum(np.exp(log_w) * log_w)) + math.log(N)
        return g, np.array([eps - kl])

    res = minimize(
        dual,
        x0=[span],
        jac=True,
        method="L-BFGS-B",
        bounds=[(eta_min * span, None)],
        options={"ftol": 1e-16, "gtol": 1e-13, "maxiter": 10_000},
    )
    eta = float(res.x[0])
    z = R / eta
    return np.exp(z - logsumexp(z)), eta


def scipy_creps(R: np.ndarray, Phi: np.ndarray, eps: float, eta_min: float = DEFAULT_ETA_MIN):
    """Minimise the joint C-REPS dual g(eta, theta) of one row with L-BFGS-B.

    L-BFGS-B only converges tightly on a well-scaled problem, so the reference solves
    the same dual for rewards divided by their range and features standardised per
    column (an equivalent problem: theta and eta simply rescale), starting from
    (eta, theta) = (1, 0). Returns (w, eta, theta) in the caller's units.
    """
    N, k = Phi.shape
    span = R.max() - R.min()
    r = R / span
    mu, sd = Phi.mean(axis=0), Phi.std(axis=0)
    P = (Phi - mu) / sd
    p_hat = P.mean(axis=0)

    def dual(x: np.ndarray) -> tuple[float, np.ndarray]:
        eta, th = x[0], x[1:]
        z = (r - P @ th) / eta
        lse = logsumexp(z)
        log_w = z - lse
        w = np.exp(log_w)
        g = eta * eps + th @ p_hat + eta * (lse - math.log(N))
        kl = float(np.sum(w * log_w)) + math.log(N)
        return g, np.concatenate([[eps - kl], p_hat - w @ P])

    x0 = np.zeros(k + 1)
    x0[0] = 1.0
    res = minimize(
        dual,
        x0=x0,
        jac=True,
        method="L-BFGS-B",
        bounds=[(eta_min, None)] + [(None, None)] * k,
        options={"ftol": 0.0, "gtol": 1e-14, "maxiter": 20_000, "maxcor": 50, "maxls": 100},
    )
    eta, th = res.x[0], res.x[1:]
    z = (r - P @ th) / eta
    w = np.exp(z - logsumexp(z))
    return w, eta * span, th / sd * span


def sample_kl(w: np.ndarray) -> float:
    pos = w > 0
    return float(np.sum(w[pos] * np.log(w.shape[0] * w[pos])))


def assert_weights_close(w: np.ndarray, ref: np.ndarray, rtol: float) -> None:
    """Relative agreement on every weight that is not negligible (> 1e-12)."""
    big = ref > 1e-12
    rel = np.abs(w[big] - ref[big]) / ref[big]
    assert rel.max() <= rtol, f"max relative weight error {rel.max():.3g}"
    assert np.all(np.abs(w[~big] - ref[~big]) <= 1e-11)


# --------------------------------------------------------------------------------------
# episodic REPS
# --------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    B=st.integers(1, 4),
    N=st.integers(2, 300),
    log_scale=st.floats(-3.0, 4.0),
    eps=st.floats(0.01, 2.0),
    dist=st.sampled_from(["normal", "uniform", "exponential", "rounded"]),
    seed=st.integers(0, 2**31 - 1),
)
def test_reps_weights_match_scipy(B, N, log_scale, eps, dist, seed):
    rng = np.random.default_rng(seed)
    scale = 10.0**log_scale
    if dist == "normal":
        R = rng.normal(size=(B, N))
    elif dist == "uniform":
        R = rng.uniform(size=(B, N))
    elif dist == "exponential":
        R = rng.exponential(size=(B, N)) ** 2
    else:  # ties
        R = np.round(rng.normal(size=(B, N)) * 2.0)
    R = R * scale + rng.normal() * scale
    w, eta = reps_weights(torch.tensor(R), eps, return_eta=True)
    w, eta = w.numpy(), eta.numpy()
    assert w.shape == (B, N)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    for b in range(B):
        span = R[b].max() - R[b].min()
        if span == 0:
            np.testing.assert_allclose(w[b], 1.0 / N, rtol=1e-14)
            continue
        ref, eta_ref = scipy_reps(R[b], eps)
        assert_weights_close(w[b], ref, rtol=1e-6)
        active = eta[b] > DEFAULT_ETA_MIN * span * (1 + 1e-9)
        if active:
            assert abs(sample_kl(w[b]) - eps) <= 1e-8
            np.testing.assert_allclose(eta[b], eta_ref, rtol=1e-6)
        else:  # the bound eta >= eta_min is the active one: KL cannot reach eps
            assert sample_kl(w[b]) <= eps + 1e-12


def test_reps_kl_equals_epsilon_and_dual_gradient_vanishes():
    rng = np.random.default_rng(0)
    R = rng.normal(size=(50, 200)) * 30.0
    for eps in (0.05, 0.5, 1.5):
        w, eta = reps_weights(R, eps, return_eta=True)
        log_w = reps_log_weights(R, eps)
        kl = (w * log_w).sum(dim=1) + math.log(200)
        assert torch.allclose(kl, torch.full_like(kl, eps), atol=1e-10, rtol=0)
        grad = reps_dual_grad(eta, R, eps)
        assert grad.abs().max() < 1e-10
        # eta is the minimiser: moving it either way increases the dual
        g0 = reps_dual(eta, R, eps)
        assert torch.all(reps_dual(eta * 1.001, R, eps) > g0)
        assert torch.all(reps_dual(eta * 0.999, R, eps) > g0)


def test_reps_dual_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    R = rng.normal(size=(5, 40)) * 3.0
    eta = torch.tensor([0.3, 1.0, 2.0, 5.0, 40.0], dtype=torch.float64)
    h = 1e-6
    fd = (reps_dual(eta + h, R, 0.4) - reps_dual(eta - h, R, 0.4)) / (2 * h)
    np.testing.assert_allclose(reps_dual_grad(eta, R, 0.4).numpy(), fd.numpy(), atol=1e-7)
    # the dual against its definition, evaluated naively where that is safe
    naive = eta * 0.4 + eta * torch.log(torch.exp(torch.tensor(R) / eta[:, None]).mean(dim=1))
    np.testing.assert_allclose(reps_dual(eta, R, 0.4).numpy(), naive.numpy(), rtol=1e-12)


def test_reps_affine_invariance():
    rng = np.random.default_rng(2)
    R = rng.normal(size=(6, 120))
    w, eta = reps_weights(R, 0.7, return_eta=True)
    for a, b in [(1e-3, 5.0), (7.5, -300.0), (1e4, 1e6)]:
        w2, eta2 = reps_weights(a * R + b, 0.7, return_eta=True)
        np.testing.assert_allclose(w2.numpy(), w.numpy(), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(eta2.numpy(), a * eta.numpy(), rtol=1e-9)


def test_reps_constant_rows_are_uniform():
    R = np.array([[3.0, 3.0, 3.0, 3.0], [0.0, 1.0, 2.0, 3.0], [-1e6] * 4])
    w, eta = reps_weights(R, 0.3, return_eta=True)
    np.testing.assert_allclose(w[0].numpy(), 0.25, rtol=1e-15)
    np.testing.assert_allclose(w[2].numpy(), 0.25, rtol=1e-15)
    assert math.isinf(eta[0]) and math.isinf(eta[2])
    assert abs(sample_kl(w[1].numpy()) - 0.3) < 1e-10
    np.testing.assert_allclose(reps_log_weights(R, 0.3)[0].numpy(), -math.log(4), rtol=1e-15)
    # N = 1: the only sample gets all the weight
    np.testing.assert_allclose(reps_weights([[2.0]], 0.5).numpy(), [[1.0]])


def test_reps_greedy_limit():
    rng = np.random.default_rng(3)
    R = rng.normal(size=(3, 50))
    # epsilon >= log N: the bound can never be active -> all weight on the argmax
    w, eta = reps_weights(R, math.log(50) + 0.1, return_eta=True)
    expected = np.zeros_like(R)
    expected[np.arange(3), R.argmax(axis=1)] = 1.0
    np.testing.assert_allclose(w.numpy(), expected, atol=1e-12)
    span = R.max(axis=1) - R.min(axis=1)
    np.testing.assert_allclose(eta.numpy(), DEFAULT_ETA_MIN * span, rtol=1e-12)
    # ties at the maximum share the weight; here log(N / n_max) = log 2 < eps
    w = reps_weights([1.0, 3.0, 3.0, 0.0], 1.0)
    np.testing.assert_allclose(w.numpy(), [0.0, 0.5, 0.5, 0.0], atol=1e-15)
    # just below log(N / n_max) the bound is still active
    w = reps_weights([1.0, 3.0, 3.0, 0.0], math.log(2) - 0.01)
    assert abs(sample_kl(w.numpy()) - (math.log(2) - 0.01)) < 1e-10


def test_reps_log_weights_exact_where_weights_underflow():
    R = [0.0, 0.5, 1.0]
    log_w, eta = reps_log_weights(R, 5.0, return_eta=True)  # greedy: eta = eta_min
    assert torch.all(torch.isfinite(log_w))
    np.testing.assert_allclose(
        log_w.numpy(), (np.array(R) - 1.0) / float(eta), rtol=1e-12, atol=1e-12
    )
    w = reps_weights(R, 5.0)
    assert w[0] == 0.0 and w[2] == 1.0
    # and log_w = log(w) wherever w is representable
    rng = np.random.default_rng(4)
    R = rng.normal(size=(4, 100)) * 10
    w, log_w = reps_weights(R, 1.0), reps_log_weights(R, 1.0)
    np.testing.assert_allclose(torch.log(w).numpy(), log_w.numpy(), rtol=1e-12, atol=1e-12)


def test_reps_one_dimensional_input_and_types():
    rng = np.random.default_rng(5)
    R = rng.normal(size=(3, 30))
    w2, eta2 = reps_weights(R, 0.5, return_eta=True)
    w1, eta1 = reps_weights(R[1], 0.5, return_eta=True)
    assert w1.shape == (30,) and eta1.shape == ()
    np.testing.assert_allclose(w1.numpy(), w2[1].numpy(), rtol=1e-13)
    assert float(eta1) == pytest.approx(float(eta2[1]), rel=1e-13)
    # list input, float32 tensor input: float64 result, input left untouched
    assert reps_weights(R[1].tolist(), 0.5).dtype == torch.float64
    t = torch.tensor(R, dtype=torch.float32)
    before = t.clone()
    w32 = reps_weights(t, 0.5)
    assert w32.dtype == torch.float64 and w32.device == t.device
    assert torch.equal(t, before)
    t64 = torch.tensor(R)
    before = t64.clone()
    reps_weights(t64, 0.5)
    reps_log_weights(t64, 0.5)
    assert torch.equal(t64, before)


def test_reps_large_batch_runs():
    torch.manual_seed(0)
    R = torch.randn(2 * 2000, 1000, dtype=torch.float64)
    w = reps_weights(R, 0.5)
    assert w.shape == (4000, 1000)
    assert torch.allclose(w.sum(dim=1), torch.ones(4000, dtype=torch.float64), atol=1e-12)
    assert bool((w >= 0).all())


def _kl_rows(log_w: np.ndarray, log_ref: np.ndarray) -> np.ndarray:
    w = np.exp(log_w)
    return np.sum(np.where(w > 0, w * (log_w - log_ref), 0.0), axis=-1)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    N=st.integers(2, 80),
    J=st.integers(1, 12),
    P=st.integers(1, 3),
    eps_frac=st.floats(0.02, 0.8),
    step_scale=st.floats(0.01, 3.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_reps_rank_one_kl_matches_scipy_rows(N, J, P, eps_frac, step_scale, seed):
    """The fused divergences equal KL(w_row || w_base) of per-row SciPy REPS solves."""
    rng = np.random.default_rng(seed)
    eps = eps_frac * math.log(N)
    mean = rng.normal(1000.0, 100.0, N)
    directions = rng.uniform(0, 1, (J, N)) ** 3
    directions[0] = 0.0  # a direction that cannot move the weights: KL = 0
    steps = rng.normal(0, 100.0 * step_scale, (P, J))
    old = reps_module._BLOCK_ELEMENTS
    reps_module._BLOCK_ELEMENTS = 1  # one column per block: exercises the block loop
    try:
        kl = reps_rank_one_kl(mean, directions, steps, eps).numpy()
    finally:
        reps_module._BLOCK_ELEMENTS = old
    w0, _ = scipy_reps(mean, eps)
    ref = np.empty((P, J))
    for p in range(P):
        for j in range(J):
            w, _ = scipy_reps(mean + steps[p, j] * directions[j], eps)
            ref[p, j] = _kl_rows(np.log(np.maximum(w, 1e-300)), np.log(np.maximum(w0, 1e-300)))
    np.testing.assert_allclose(kl, ref, rtol=2e-6, atol=1e-9)
    np.testing.assert_allclose(kl[:, 0], 0.0, atol=1e-12)
    # and the default block size gives the same numbers
    np.testing.assert_allclose(
        reps_rank_one_kl(mean, directions, steps, eps).numpy(), kl, rtol=1e-10, atol=1e-14
    )


def test_reps_rank_one_kl_greedy_constant_and_large_steps():
    rng = np.random.default_rng(7)
    N, J = 40, 6
    mean = rng.normal(0.0, 1.0, N)
    directions = rng.uniform(0, 1, (J, N))
    steps = rng.normal(0, 5.0, (2, J))
    log_base = reps_log_weights(mean, 0.5)
    for eps in (math.log(N) + 0.5, 0.5):  # greedy (bound never active), active bound
        rows = torch.as_tensor(mean + steps[:, :, None] * directions[None]).reshape(-1, N)
        lw = reps_log_weights(rows, eps).numpy()
        ref = _kl_rows(lw, reps_log_weights(mean, eps).numpy()).reshape(2, J)
        kl = reps_rank_one_kl(mean, directions, steps, eps).numpy()
        np.testing.assert_allclose(kl, ref, rtol=1e-8, atol=1e-10)
    # steps 1000x the reward range: the first-order start is far off, the solver copes
    big = steps * 1000.0
    rows = torch.as_tensor(mean + big[:, :, None] * directions[None]).reshape(-1, N)
    ref = _kl_rows(reps_log_weights(rows, 0.5).numpy(), log_base.numpy()).reshape(2, J)
    np.testing.assert_allclose(
        reps_rank_one_kl(mean, directions, big, 0.5).numpy(), ref, rtol=1e-8, atol=1e-10
    )
    # a constant base row: uniform base weights; a zero direction keeps rows constant
    const = np.full(N, 3.0)
    d2 = directions.copy()
    d2[1] = 0.0
    rows = torch.as_tensor(const + steps[:, :, None] * d2[None]).reshape(-1, N)
    ref = _kl_rows(reps_log_weights(rows, 0.5).numpy(), np.full(N, -math.log(N))).reshape(2, J)
    kl = reps_rank_one_kl(const, d2, steps, 0.5).numpy()
    np.testing.assert_allclose(kl, ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(kl[:, 1], 0.0, atol=1e-12)


def test_reps_rank_one_kl_threads_and_the_series_fallbacks():
    """Blocks shared among threads give the same bits; rows the series bound does not
    certify (a short series) go through the second pass and the general solver."""
    rng = np.random.default_rng(11)
    N, J = 60, 25
    mean = rng.normal(1000.0, 100.0, N)
    directions = rng.uniform(0, 1, (J, N)) ** 2
    steps = rng.normal(0, 30.0, (2, J))
    rows = torch.as_tensor(mean + steps[:, :, None] * directions[None]).reshape(-1, N)
    log_base = reps_log_weights(mean, 0.5).numpy()
    ref = _kl_rows(reps_log_weights(rows, 0.5).numpy(), log_base).reshape(2, J)
    bad = directions.copy()
    bad[3, 5] = np.nan
    threads = torch.get_num_threads()
    old_block, old_order = reps_module._BLOCK_ELEMENTS, reps_module._SERIES_ORDER
    solve = reps_module._kl_solution
    try:
        reps_module._BLOCK_ELEMENTS = 2 * N  # one column per block
        torch.set_num_threads(1)
        one = reps_rank_one_kl(mean, directions, steps, 0.5)
        torch.set_num_threads(2)
        two = reps_rank_one_kl(mean, directions, steps, 0.5)
        assert torch.get_num_threads() == 2  # the caller's setting is restored
        with pytest.raises(ValueRangeError, match="directions"):
            reps_rank_one_kl(mean, bad, steps, 0.5)
        assert torch.get_num_threads() == 2
        calls = []

        def counted(R, *args):
            calls.append(R.shape[0])
            return solve(R, *args)

        reps_module._kl_solution = counted
        reps_module._SERIES_ORDER = 2  # certifies few rows at the first pass
        short = reps_rank_one_kl(mean, directions, steps, 0.5)
    finally:
        reps_module._kl_solution = solve
        reps_module._BLOCK_ELEMENTS, reps_module._SERIES_ORDER = old_block, old_order
        torch.set_num_threads(threads)
    assert torch.equal(one, two)  # each block's operations run on one thread either way
    np.testing.assert_allclose(one.numpy(), ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(short.numpy(), ref, rtol=1e-8, atol=1e-12)
    assert calls and 0 < sum(calls) <= 2 * J


def test_reps_rank_one_kl_bad_inputs_name_the_argument():
    mean, d, s = np.zeros(4) + [0, 1, 2, 3], np.ones((2, 4)), np.ones((1, 2))
    cases = [
        ((mean[:, None], d, s), ShapeError, "mean"),
        ((mean, np.ones((2, 3)), s), ShapeError, "directions"),
        ((mean, d, np.ones((1, 3))), ShapeError, "steps"),
        ((mean + [np.nan, 0, 0, 0], d, s), ValueRangeError, "mean"),
        ((mean, d + [[np.inf, 0, 0, 0], [0, 0, 0, 0]], s), ValueRangeError, "directions"),
        ((mean, d, s * np.nan), ValueRangeError, "steps"),
    ]
    for args, exc, name in cases:
        with pytest.raises(exc, match=name):
            reps_rank_one_kl(*args, 0.5)
    with pytest.raises(ValueRangeError, match="epsilon"):
        reps_rank_one_kl(mean, d, s, 0.0)
    assert reps_rank_one_kl(mean, np.ones((0, 4)), np.ones((2, 0)), 0.5).shape == (2, 0)


@pytest.mark.parametrize(
    ("rewards", "epsilon", "exc", "name"),
    [
        ([1.0, float("nan")], 0.5, ValueRangeError, "rewards"),
        ([[1.0, float("inf")]], 0.5, ValueRangeError, "rewards"),
        ([], 0.5, ValueRangeError, "rewards"),
        (np.zeros((3, 0)), 0.5, ValueRangeError, "rewards"),
        (np.zeros((2, 2, 2)), 0.5, ShapeError, "rewards"),
        (5.0, 0.5, ShapeError, "rewards"),
        (["a", "b"], 0.5, ValueRangeError, "rewards"),
        ([1.0, 2.0], 0.0, ValueRangeError, "epsilon"),
        ([1.0, 2.0], -1.0, ValueRangeError, "epsilon"),
        ([1.0, 2.0], float("nan"), ValueRangeError, "epsilon"),
    ],
)
def test_reps_bad_inputs(rewards, epsilon, exc, name):
    for fn in (reps_weights, reps_log_weights):
        with pytest.raises(exc, match=name) as info:
            fn(rewards, epsilon)
        assert isinstance(info.value, ARLError)


def test_reps_bad_options():
    with pytest.raises(ValueRangeError, match="eta_min"):
        reps_weights([1.0, 2.0], 0.5, eta_min=0.0)
    with pytest.raises(ValueRangeError, match="max_iter"):
        reps_weights([1.0, 2.0], 0.5, max_iter=0)
    with pytest.raises(ValueRangeError, match="eta"):
        reps_dual(-1.0, [1.0, 2.0], 0.5)
    with pytest.raises(ShapeError, match="eta"):
        reps_dual([1.0, 2.0, 3.0], [[1.0, 2.0], [3.0, 4.0]], 0.5)


# --------------------------------------------------------------------------------------
# contextual REPS
# --------------------------------------------------------------------------------------


def _creps_problem(rng: np.random.Generator, B: int, N: int, k: int, scale: float):
    S = rng.uniform(-1.0, 1.0, size=(N, k))
    base = -3.0 * (S**2).sum(axis=1) + S @ rng.normal(size=k)
    R = np.stack([base + rng.normal(size=N) * (0.5 + b) for b in range(B)]) * scale
    return R + rng.normal() * scale, S


@pytest.mark.parametrize(
    ("N", "k", "eps", "scale", "seed"),
    [
        (40, 1, 0.1, 1.0, 0),
        (60, 2, 0.5, 1e-3, 1),
        (100, 3, 1.0, 1e3, 2),
        (250, 2, 0.3, 10.0, 3),
        (150, 4, 0.8, 1.0, 4),
        (30, 2, 1.5, 1e4, 5),
    ],
)
def test_creps_weights_match_scipy(N, k, eps, scale, seed):
    rng = np.random.default_rng(seed)
    R, S = _creps_problem(rng, 3, N, k, scale)
    w, eta, theta, conv = creps_weights(R, S, eps, return_params=True)
    assert bool(conv.all())
    w_np = w.numpy()
    assert np.all(w_np >= 0)
    np.testing.assert_allclose(w_np.sum(axis=1), 1.0, atol=1e-12)
    for b in range(3):
        ref, eta_ref, theta_ref = scipy_creps(R[b], S, eps)
        assert_weights_close(w_np[b], ref, rtol=1e-6)
        # feature-expectation constraint and the KL bound, at the optimum
        np.testing.assert_allclose(w_np[b] @ S, S.mean(axis=0), atol=1e-6)
        assert abs(sample_kl(w_np[b]) - eps) <= 1e-8
        # our optimum is at least as good as SciPy's (the dual is minimised)
        g = creps_dual(eta[b], theta[b], R[b], S, eps)
        g_ref = creps_dual(eta_ref, theta_ref, R[b], S, eps)
        assert float(g) <= float(g_ref) + 1e-12 * abs(float(g_ref)) + 1e-12 * scale
        g_eta, g_theta = creps_dual_grad(eta[b], theta[b], R[b], S, eps)
        assert abs(float(g_eta)) < 1e-8
        assert float(g_theta.abs().max()) < 1e-8


def test_creps_dual_gradient_matches_finite_differences():
    rng = np.random.default_rng(6)
    R, S = _creps_problem(rng, 2, 30, 2, 1.0)
    eta = torch.tensor([0.7, 2.0], dtype=torch.float64)
    theta = torch.tensor([[0.3, -0.2], [1.0, 0.5]], dtype=torch.float64)
    g_eta, g_theta = creps_dual_grad(eta, theta, R, S, 0.5)
    h = 1e-6
    fd_eta = (creps_dual(eta + h, theta, R, S, 0.5) - creps_dual(eta - h, theta, R, S, 0.5)) / (
        2 * h
    )
    np.testing.assert_allclose(g_eta.numpy(), fd_eta.numpy(), atol=1e-7)
    for j in range(2):
        e = torch.zeros(2, 2, dtype=torch.float64)
        e[:, j] = h
        fd = (creps_dual(eta, theta + e, R, S, 0.5) - creps_dual(eta, theta - e, R, S, 0.5)) / (
            2 * h
        )
        np.testing.assert_allclose(g_theta[:, j].numpy(), fd.numpy(), atol=1e-7)


def test_creps_constant_and_redundant_features_are_dropped():
    rng = np.random.default_rng(7)
    R, S = _creps_problem(rng, 4, 80, 2, 1.0)
    w, eta, theta, _ = creps_weights(R, S, 0.5, return_params=True)
    with_const = np.concatenate([np.ones((80, 1)), S], axis=1)
    w1, eta1, theta1, _ = creps_weights(R, with_const, 0.5, return_params=True)
    np.testing.assert_allclose(w1.numpy(), w.numpy(), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(theta1[:, 0].numpy(), 0.0, atol=1e-12)
    np.testing.assert_allclose(theta1[:, 1:].numpy(), theta.numpy(), rtol=1e-6, atol=1e-9)
    dup = np.concatenate([S, S[:, :1] * 2.0], axis=1)  # linearly dependent column
    w2 = creps_weights(R, dup, 0.5)
    np.testing.assert_allclose(w2.numpy(), w.numpy(), rtol=1e-8, atol=1e-14)
    # every feature constant: plain episodic REPS
    w3 = creps_weights(R, np.full((80, 2), 3.0), 0.5)
    np.testing.assert_allclose(w3.numpy(), reps_weights(R, 0.5).numpy(), rtol=1e-10)


def test_creps_batched_rows_match_single_rows_and_invariances():
    rng = np.random.default_rng(8)
    R, S = _creps_problem(rng, 5, 60, 3, 1.0)
    R[2] = 4.0  # a constant row -> uniform
    w = creps_weights(R, S, 0.6)
    np.testing.assert_allclose(w[2].numpy(), 1 / 60, rtol=1e-14)
    for b in (0, 3):
        np.testing.assert_allclose(creps_weights(R[b], S, 0.6).numpy(), w[b].numpy(), rtol=1e-9)
    np.testing.assert_allclose(
        creps_weights(R * 250.0 - 3.0, S, 0.6).numpy(), w.numpy(), rtol=1e-8, atol=1e-15
    )
    # an affine change of the features does not change the weights either
    np.testing.assert_allclose(
        creps_weights(R, S * 5.0 + 1.0, 0.6).numpy(), w.numpy(), rtol=1e-8, atol=1e-15
    )
    lw = creps_log_weights(R, S, 0.6)
    np.testing.assert_allclose(torch.exp(lw).numpy(), w.numpy(), rtol=1e-12, atol=1e-300)


def test_creps_loose_bound_still_valid():
    """epsilon too large for the samples: eta hits eta_min (an LP-like limit)."""
    rng = np.random.default_rng(9)
    R, S = _creps_problem(rng, 6, 20, 2, 1.0)
    w, eta, _, conv = creps_weights(R, S, 3.0, return_params=True)
    assert bool(conv.all())
    w_np = w.numpy()
    assert np.all(w_np >= 0)
    np.testing.assert_allclose(w_np.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w_np @ S, np.broadcast_to(S.mean(axis=0), (6, 2)), atol=1e-6)
    for b in range(6):
        assert sample_kl(w_np[b]) <= 3.0 + 1e-9


def test_creps_bad_inputs():
    R = np.zeros((2, 5)) + np.arange(5)
    S = np.arange(10.0).reshape(5, 2)
    with pytest.raises(ShapeError, match="features"):
        creps_weights(R, np.zeros((4, 2)), 0.5)
    with pytest.raises(ValueRangeError, match="features"):
        creps_weights(R, np.full((5, 2), np.nan), 0.5)
    with pytest.raises(ValueRangeError, match="features"):
        creps_weights(R, np.zeros((5, 0)), 0.5)
    with pytest.raises(ValueRangeError, match="rewards"):
        creps_weights(np.full((2, 5), np.inf), S, 0.5)
    with pytest.raises(ValueRangeError, match="epsilon"):
        creps_weights(R, S, -0.5)
    with pytest.raises(ShapeError, match="theta"):
        creps_dual(1.0, np.zeros(3), R, S, 0.5)
