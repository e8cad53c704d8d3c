"""Tests of the HiREPS math: batched dual vs SciPy, reductions to REPS, MixturePolicy."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search import (
    HiREPSPolicyUpdate,
    MixturePolicy,
    hireps_dual,
    hireps_dual_grad,
    hireps_log_weights,
    hireps_weights,
    option_entropy,
    reps_weights,
)

pytestmark = pytest.mark.usefixtures("one_thread")


# --------------------------------------------------------------------------------------
# reference: one row at a time with SciPy L-BFGS-B (independent NumPy code)
# --------------------------------------------------------------------------------------


def scipy_hireps(R: np.ndarray, L: np.ndarray, eps: float, kappa: float, xi_max: float = 100.0):
    """Minimise the HiREPS dual of one row; return (sample weights, eta, xi) in R's units."""
    N = L.shape[0]
    span = R.max() - R.min()
    r = (R - R.max()) / span

    def dual(x: np.ndarray) -> tuple[float, np.ndarray]:
        eta, xi = x
        a = xi * L + r[:, None]
        logu = L + a / eta
        lse = logsumexp(logu)
        W = np.exp(logu - lse)
        g = eta * eps + xi * kappa + eta * (lse - math.log(N))
        g_eta = eps + lse - math.log(N) - np.sum(W * a) / eta
        g_xi = kappa + np.sum(W * L)
        return g, np.array([g_eta, g_xi])

    best = None
    for x0 in ([1.0, 1.0], [0.1, 0.01]):
        res = minimize(
            dual,
            x0=x0,
            jac=True,
            method="L-BFGS-B",
            bounds=[(1e-8, None), (0.0, xi_max)],
            options={"ftol": 1e-16, "gtol": 1e-13, "maxiter": 20_000, "maxfun": 50_000},
        )
        if best is None or res.fun < best.fun:
            best = res
    eta, xi = best.x
    logu = (1 + xi / eta) * L + r[:, None] / eta
    d = np.exp(logu - logsumexp(logu))
    return d.sum(axis=1), eta * span, xi * span


def assert_weights_close(w: np.ndarray, ref: np.ndarray, rtol: float) -> None:
    """Relative agreement on every weight that is not negligible (> 1e-12)."""
    big = ref > 1e-12
    rel = np.abs(w[big] - ref[big]) / ref[big]
    assert rel.max() <= rtol, f"max relative weight error {rel.max():.3g}"
    assert np.all(np.abs(w[~big] - ref[~big]) <= 1e-11)


def problem(seed: int, N: int, O: int, d: int, B: int):
    """Samples of a random mixture, their log-responsibilities and B reward rows."""
    rng = np.random.default_rng(seed)
    pol = MixturePolicy.from_prior(np.zeros(d), 4.0 * np.eye(d), O, rng, 0.2)
    omega = pol.sample(N, rng)
    L = pol.log_responsibilities(omega)
    targets = 2.0 * rng.normal(size=(B, 1, d))
    R = -np.sum((omega[None] - targets) ** 2, axis=-1) * rng.uniform(0.1, 50.0, size=(B, 1))
    return pol, omega, L, R


# --------------------------------------------------------------------------------------
# the batched dual
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("N", "O", "d", "eps", "kappa_rel"),
    [
        (30, 5, 2, 0.5, 0.8),
        (100, 20, 2, 1.0, 0.5),
        (10, 100, 5, 0.5, 0.8),  # the paper's swing-up shape: 10 samples, 100 options
        (200, 3, 1, 0.1, 0.95),
        (50, 100, 2, 1.0, 0.5),  # overlap bound infeasible: xi ends at xi_max
    ],
)
def test_batched_dual_matches_scipy_per_row(N, O, d, eps, kappa_rel):
    _, _, L, R = problem(N + O, N, O, d, B=6)
    kappa = kappa_rel * option_entropy(L)
    w, eta, xi, conv = hireps_weights(torch.tensor(R), L, eps, kappa, return_params=True)
    assert bool(conv.all())
    np.testing.assert_allclose(w.sum(dim=1).numpy(), 1.0, atol=1e-12)
    for b in range(R.shape[0]):
        w_ref, eta_ref, xi_ref = scipy_hireps(R[b], L, eps, kappa)
        assert_weights_close(w[b].numpy(), w_ref, rtol=1e-6)
        assert float(eta[b]) == pytest.approx(eta_ref, rel=1e-5)
        assert float(xi[b]) == pytest.approx(xi_ref, rel=1e-5, abs=1e-9 * (R[b].max() - R[b].min()))


def test_rows_are_independent_and_one_d_matches():
    _, _, L, R = problem(3, 40, 8, 2, B=5)
    kappa = 0.7 * option_entropy(L)
    batch = hireps_log_weights(R, L, 0.5, kappa)
    for b in range(R.shape[0]):
        single = hireps_log_weights(R[b], L, 0.5, kappa)
        assert single.shape == (40,)
        np.testing.assert_allclose(single.numpy(), batch[b].numpy(), rtol=1e-9, atol=1e-12)


def test_kkt_conditions_at_the_solution():
    """Joint KL(d || q p~) = eps; cross-entropy <= kappa, with equality where xi > 0."""
    _, _, L, R = problem(5, 80, 10, 2, B=4)
    eps, kappa = 0.5, 0.6 * option_entropy(L)
    d, eta, xi, _ = hireps_weights(R, L, eps, kappa, joint=True, return_params=True)
    N = L.shape[0]
    for b in range(R.shape[0]):
        db = d[b].numpy()
        pos = db > 0
        q = np.exp(L) / N  # q(i) p~(o | i)
        kl = float(np.sum(db[pos] * np.log(db[pos] / q[pos])))
        ce = float(-np.sum(db * L))
        assert kl == pytest.approx(eps, abs=1e-8)
        assert ce <= kappa + 1e-8
        if float(xi[b]) > 1e-9:
            assert ce == pytest.approx(kappa, abs=1e-8)


def test_dual_gradient_matches_finite_differences():
    _, _, L, R = problem(7, 25, 4, 2, B=3)
    eps, kappa = 0.4, 0.5 * option_entropy(L)
    eta = torch.tensor([0.7, 3.0, 12.0], dtype=torch.float64)
    xi = torch.tensor([0.2, 1.5, 0.0], dtype=torch.float64)
    g_eta, g_xi = hireps_dual_grad(eta, xi, R, L, eps, kappa)
    h = 1e-6
    fd_eta = (
        hireps_dual(eta + h, xi, R, L, eps, kappa) - hireps_dual(eta - h, xi, R, L, eps, kappa)
    ) / (2 * h)
    fd_xi = (
        hireps_dual(eta, xi + h, R, L, eps, kappa)
        - hireps_dual(eta, (xi - h).clamp_min(0), R, L, eps, kappa)
    ) / (2 * h - h * (xi == 0))
    np.testing.assert_allclose(g_eta.numpy(), fd_eta.numpy(), atol=1e-6)
    np.testing.assert_allclose(g_xi.numpy(), fd_xi.numpy(), atol=1e-5)


def test_reduces_to_reps_when_the_overlap_bound_is_slack():
    _, _, L, R = problem(11, 60, 6, 2, B=3)
    w, _, xi, _ = hireps_weights(R, L, 0.5, kappa=10.0 * option_entropy(L), return_params=True)
    assert torch.all(xi == 0)
    np.testing.assert_allclose(w.numpy(), reps_weights(R, 0.5).numpy(), rtol=1e-12, atol=1e-15)
    # one option: the responsibilities are all 1, kappa = 0, plain REPS again
    w1 = hireps_weights(R, np.zeros((60, 1)), 0.5, 0.0)
    np.testing.assert_allclose(w1.numpy(), reps_weights(R, 0.5).numpy(), rtol=1e-12, atol=1e-15)


def test_equal_rewards_and_affine_invariance():
    _, _, L, R = problem(13, 30, 5, 2, B=2)
    kappa = 0.8 * option_entropy(L)
    w = hireps_weights(np.zeros((1, 30)), L, 0.5, kappa)
    assert torch.all(torch.isfinite(w)) and float(w.sum()) == pytest.approx(1.0)
    w_a = hireps_weights(R, L, 0.5, kappa)
    w_b = hireps_weights(3.0 * R - 7.0, L, 0.5, kappa)
    np.testing.assert_allclose(w_a.numpy(), w_b.numpy(), rtol=1e-8, atol=1e-14)


def test_policy_update_object():
    _, _, L, R = problem(17, 20, 7, 3, B=4)
    kappa = 0.8 * option_entropy(L)
    upd = HiREPSPolicyUpdate(L, 0.5, kappa)
    assert upd.n_samples == 20
    w = upd(torch.tensor(R))
    assert w.shape == (4, 20)
    np.testing.assert_allclose(upd.log_weights(R).exp().numpy(), w.numpy(), rtol=1e-13)
    sol = upd.solve(R[0])
    assert sol["joint"].shape == (20, 7)
    np.testing.assert_allclose(sol["joint"].sum(dim=1).numpy(), sol["weights"].numpy(), rtol=1e-12)
    np.testing.assert_allclose(sol["weights"].numpy(), w[0].numpy(), rtol=1e-12, atol=1e-15)
    with pytest.raises(ShapeError, match="rewards"):
        upd(torch.zeros(2, 19))


@pytest.mark.parametrize(
    ("call", "exc", "argument"),
    [
        (lambda L, R: hireps_weights(R, L[:-1], 0.5, 0.1), ShapeError, "log_resp"),
        (lambda L, R: hireps_weights(R, L + 0.5, 0.5, 0.1), ValueRangeError, "log_resp"),
        (lambda L, R: hireps_weights(R, L, 0.0, 0.1), ValueRangeError, "epsilon"),
        (lambda L, R: hireps_weights(R, L, 0.5, -1.0), ValueRangeError, "kappa"),
        (lambda L, R: hireps_weights(R * np.nan, L, 0.5, 0.1), ValueRangeError, "rewards"),
        (lambda L, R: hireps_weights(R, L, 0.5, 0.1, xi_max=0.0), ValueRangeError, "xi_max"),
        (lambda L, R: HiREPSPolicyUpdate(L[:, :, None], 0.5, 0.1), ShapeError, "log_resp"),
    ],
)
def test_bad_inputs_name_the_argument(call, exc, argument):
    _, _, L, R = problem(19, 12, 3, 2, B=2)
    with pytest.raises(exc, match=argument) as info:
        call(L, R)
    assert isinstance(info.value, ARLError)


# --------------------------------------------------------------------------------------
# MixturePolicy
# --------------------------------------------------------------------------------------


def test_mixture_density_and_responsibilities_match_scipy():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(3, 2))
    covs = np.stack([np.eye(2) * s for s in (0.5, 1.0, 2.0)])
    gating = np.array([0.2, 0.5, 0.3])
    pol = MixturePolicy(means, covs, gating)
    x = rng.normal(size=(40, 2)) * 2
    comp = np.stack(
        [multivariate_normal(means[o], covs[o]).pdf(x) * gating[o] for o in range(3)], axis=1
    )
    np.testing.assert_allclose(pol.log_prob(x), np.log(comp.sum(1)), rtol=1e-12)
    resp = comp / comp.sum(1, keepdims=True)
    np.testing.assert_allclose(np.exp(pol.log_responsibilities(x)), resp, rtol=1e-10)
    H = option_entropy(pol.log_responsibilities(x))
    assert pytest.approx(float(-np.mean(np.sum(resp * np.log(resp), 1))), rel=1e-10) == H


def test_mixture_sampling_follows_the_gating():
    pol = MixturePolicy([[-5.0], [0.0], [5.0]], np.eye(1) * 0.01, [0.1, 0.3, 0.6])
    x, idx = pol.sample(20_000, np.random.default_rng(1), return_options=True)
    freq = np.bincount(idx, minlength=3) / 20_000
    np.testing.assert_allclose(freq, [0.1, 0.3, 0.6], atol=0.015)  # > 4 binomial stds
    np.testing.assert_allclose(x[:, 0], pol.means[idx, 0], atol=0.6)


def test_mixture_fit_and_prune():
    rng = np.random.default_rng(2)
    pol = MixturePolicy(np.zeros((3, 2)), np.eye(2))
    x = rng.normal(size=(200, 2))
    D = np.zeros((200, 3))
    D[:100, 0] = 1.0
    D[100:, 1] = rng.uniform(size=100)
    D[0, 2] = 1e-9  # a nearly empty option
    pol.fit(x, D)
    np.testing.assert_allclose(pol.gating, D.sum(0) / D.sum(), rtol=1e-12)
    np.testing.assert_allclose(pol.means[0], x[:100].mean(0), rtol=1e-12)
    w1 = D[100:, 1] / D[100:, 1].sum()
    np.testing.assert_allclose(pol.means[1], w1 @ x[100:], rtol=1e-12)
    assert pol.last_fit["n_eff"][0] == pytest.approx(100.0)
    kept = pol.prune(p_min=1e-3)
    assert kept.tolist() == [0, 1] and pol.n_options == 2
    assert pol.gating.sum() == pytest.approx(1.0)
    # the most probable option survives any threshold
    assert pol.copy().prune(p_min=0.9).tolist() == [int(np.argmax(D.sum(0)[:2]))]
    # the effective-sample-size criterion uses the last fit
    pol2 = MixturePolicy(np.zeros((3, 2)), np.eye(2))
    pol2.fit(x, D)
    assert pol2.prune(p_min=0.0, min_ess=4.0).tolist() == [0, 1]


def test_mixture_state_round_trip_through_json():
    pol = MixturePolicy.from_prior(np.ones(3), np.eye(3), 4, np.random.default_rng(3))
    state = {
        k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in pol.state_dict().items()
    }
    back = MixturePolicy.from_state_dict(json.loads(json.dumps(state)))
    x = np.random.default_rng(4).normal(size=(10, 3))
    np.testing.assert_allclose(back.log_prob(x), pol.log_prob(x), rtol=1e-12)
    np.testing.assert_allclose(back.gating, pol.gating)
    assert back.copy().n_options == 4
    with pytest.raises(ConfigurationError, match="state"):
        MixturePolicy.from_state_dict({"kind": "GaussianPolicy", "mean": [0.0]})


def test_mixture_kl_estimate():
    a = MixturePolicy([[0.0]], np.eye(1))
    b = MixturePolicy([[1.0]], np.eye(1) * 2.0)
    exact = 0.5 * (0.5 + 0.5 - 1 + math.log(2.0))
    assert a.kl_mc(b, n=20_000, seed=0) == pytest.approx(exact, abs=0.02)
    assert a.kl_mc(a, n=100) == 0.0


@pytest.mark.parametrize(
    ("call", "exc", "argument"),
    [
        (lambda: MixturePolicy(np.zeros((2, 2)), np.zeros((3, 2, 2))), ShapeError, "covs"),
        (lambda: MixturePolicy(np.zeros((2, 2)), -np.eye(2)), ValueRangeError, "covs"),
        (
            lambda: MixturePolicy(np.zeros((2, 2)), np.eye(2), [1.0, -1.0]),
            ValueRangeError,
            "gating",
        ),
        (
            lambda: MixturePolicy(np.zeros((2, 2)), np.eye(2)).fit(
                np.zeros((4, 2)), np.ones((4, 3))
            ),
            ShapeError,
            "weights",
        ),
        (
            lambda: MixturePolicy(np.zeros((2, 2)), np.eye(2)).fit(
                np.zeros((4, 2)), np.zeros((4, 2))
            ),
            ValueRangeError,
            "weights",
        ),
        (
            lambda: MixturePolicy(np.zeros((2, 2)), np.eye(2)).sample(3, rng=0),
            ConfigurationError,
            "rng",
        ),
        (
            lambda: MixturePolicy.from_prior(np.zeros(2), np.eye(2), 0, np.random.default_rng()),
            ValueRangeError,
            "n_options",
        ),
    ],
)
def test_mixture_bad_inputs_name_the_argument(call, exc, argument):
    with pytest.raises(exc, match=argument):
        call()


def test_mixture_state_keeps_the_options_factors_bit_for_bit():
    from arl_wrappers.policy_search import GaussianPolicy

    rng = np.random.default_rng(4)
    opts = []
    for _ in range(3):
        g = GaussianPolicy(rng.normal(size=3), np.eye(3))
        g.fit(rng.normal(size=(25, 3)), rng.uniform(size=25))
        opts.append(g)
    pol = MixturePolicy(np.stack([g.mean for g in opts]), np.stack([g.cov for g in opts]))
    for opt, g in zip(pol.options, opts, strict=True):
        chol = g.chol  # the fitted factor, one ulp off: it comes back as saved
        chol[1, 0] = np.nextafter(chol[1, 0], np.inf)
        opt._chol = g._chol = chol
    state = json.loads(
        json.dumps(
            {
                k: (v.tolist() if isinstance(v, np.ndarray) else v)
                for k, v in pol.state_dict().items()
            }
        )
    )
    back = MixturePolicy.from_state_dict(state)
    for opt, g in zip(back.options, opts, strict=True):
        assert np.array_equal(opt.chol, g.chol)
    old = {k: v for k, v in state.items() if k != "chols"}
    for opt, g in zip(MixturePolicy.from_state_dict(old).options, opts, strict=True):
        assert np.array_equal(opt.chol, np.linalg.cholesky(g.cov))
    with pytest.raises(ConfigurationError, match="chols"):
        MixturePolicy.from_state_dict({**state, "chols": np.ones((2, 3, 3)).tolist()})
    with pytest.raises(ConfigurationError, match="chols"):
        MixturePolicy.from_state_dict(
            {**state, "chols": (2.0 * np.asarray(state["chols"])).tolist()}
        )
