"""StepRewardModel against brute-force numpy references and against GPRewardModel.

The references: the episode kernel K_ij = Σ_t Σ_t' w_it w_jt' k(ψ_it, ψ_jt') as a
double loop over steps; the GP posterior from that kernel by a dense K + βI solve; the
per-step mean k(ψ, steps) (w ⊙ α); the Nyström form of k on the model's own inducing
points, with the queries' exact prior variance; and the naive EPD loop of
``benchmarks.reference`` (a conditioned model per candidate and sigma point, REPS weights
solved per fantasy) that EPD batches.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from arl_wrappers import GPRewardModel
from arl_wrappers import step_model as step_module
from arl_wrappers.acquisition import EI, EPD, PI, UCB, Hedge, REPSPolicyUpdate
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    NotFittedError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.step_model import StepBatch, StepRewardModel, _thin
from benchmarks.reference import naive_epd, scipy_reps_weights

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------- references
def se(a: np.ndarray, b: np.ndarray, ls: np.ndarray, os_: float) -> np.ndarray:
    diff = (a[:, None, :] - b[None, :, :]) / ls
    return os_ * np.exp(-0.5 * (diff**2).sum(-1))


def brute_kernel(eps_a, eps_b, ls, os_, aggregate):
    """K_ij = Σ_t Σ_u w_it w_ju os·exp(−½‖(ψ_it − ψ_ju)/ℓ‖²), as plain loops."""
    out = np.zeros((len(eps_a), len(eps_b)))
    for i, a in enumerate(eps_a):
        wa = 1.0 if aggregate == "sum" else 1.0 / len(a)
        for j, b in enumerate(eps_b):
            wb = 1.0 if aggregate == "sum" else 1.0 / len(b)
            total = 0.0
            for t in range(len(a)):
                for u in range(len(b)):
                    total += (
                        wa * wb * os_ * math.exp(-0.5 * float((((a[t] - b[u]) / ls) ** 2).sum()))
                    )
            out[i, j] = total
    return out


def gp_posterior(k_xx, k_xq, k_qq_diag, y, beta, mean_x, mean_q):
    """Closed-form GP posterior mean/variance (latent) with K = k(X, X) + βI and prior
    means ``mean_x`` / ``mean_q`` of the training / query ratings."""
    a = k_xx + beta * np.eye(len(y))
    alpha = np.linalg.solve(a, y - mean_x)
    mean = mean_q + k_xq.T @ alpha
    var = k_qq_diag - np.einsum("ij,ij->j", k_xq, np.linalg.solve(a, k_xq))
    return mean, var, alpha


def prior_means(model, episodes):
    """The prior mean of each episode's rating: c · Σ_t w_t with c = ``model.prior_mean``
    the constant per-step reward (Σ_t w_t = T for "sum", 1 for "mean")."""
    weight = [len(e) if model.aggregate == "sum" else 1.0 for e in episodes]
    return model.prior_mean * np.asarray(weight, dtype=np.float64)


def inducing_moments(model, X, y, Q):
    """Closed-form posterior of the query episodes ``Q`` given ratings ``y`` of ``X`` on
    the model's own inducing points Z and hyper-parameters: the step kernel k(ψ, Z)
    (K_ZZ + jI)⁻¹ k(Z, ψ'), except that each query's prior variance is its exact double
    sum (the Nyström prior's diagonal corrected, as in FITC's predictive).

    Returns mean ``(N,)``, covariance ``(N, N)`` (latent, rating units) and α.
    """
    ls_raw, os_, beta = model.lengthscale.numpy(), model.outputscale, model.noise
    shift, scale = model._x_shift.numpy(), model._x_scale.numpy()
    z = model._inducing.numpy() * scale + shift  # the inducing points in raw units
    k_zz = se(z, z, ls_raw, 1.0) + step_module._JITTER * np.eye(len(z))

    def phi(eps):  # Σ_t w_t k(Z, ψ_t) per episode, (N, M)
        w = (lambda e: 1.0) if model.aggregate == "sum" else (lambda e: 1.0 / len(e))
        return np.stack([w(e) * se(e, z, ls_raw, 1.0).sum(0) for e in eps])

    px, pq = phi(X), phi(Q)
    inv = np.linalg.inv(k_zz)
    k_xx, k_xq = os_ * px @ inv @ px.T, os_ * px @ inv @ pq.T
    k_qq = os_ * pq @ inv @ pq.T
    exact = np.diag(brute_kernel(Q, Q, ls_raw, os_, model.aggregate))
    k_qq += np.diag(exact - np.diag(k_qq))  # each query's exact prior variance
    mean, _, alpha = gp_posterior(
        k_xx, k_xq, np.diag(k_qq), y, beta, prior_means(model, X), prior_means(model, Q)
    )
    cov = k_qq - k_xq.T @ np.linalg.solve(k_xx + beta * np.eye(len(y)), k_xq)
    return mean, cov, alpha, (z, inv, px)


def joint_epd(mean, cov, noise, cands, samples, weigh):
    """EPD of candidate rows ``cands`` over sample rows ``samples`` by conditioning the
    joint Gaussian (mean, cov) on each fantasy rating μ_j ± σ_j (σ² = C_jj + β), in a
    loop: the sample means move by C_sj (R − μ_j) / σ²."""
    base = weigh(mean[samples])
    out = np.empty(len(cands))
    for k, j in enumerate(cands):
        var = cov[j, j] + noise
        kls = []
        for r in (math.sqrt(var), -math.sqrt(var)):
            w = weigh(mean[samples] + cov[samples, j] * r / var)
            kls.append(float(np.sum(w * (np.log(w) - np.log(base)))))
        out[k] = np.mean(kls)
    return out


def walks(rng, n, p, lengths=(1, 7), scale=0.3):
    """Ragged smooth trajectories: cumulative sums of small normal steps."""
    return [
        np.cumsum(rng.normal(0, scale, size=(int(rng.integers(*lengths)), p)), 0) for _ in range(n)
    ]


def reward(e):
    return -(np.asarray(e) ** 2).sum(-1)


def ratings(episodes, aggregate, rng, noise=0.1):
    agg = np.sum if aggregate == "sum" else np.mean
    return np.array([agg(reward(e)) for e in episodes]) + rng.normal(0, noise, len(episodes))


# ------------------------------------------- one step per episode = GPRewardModel
@pytest.mark.parametrize("scaled", [True, False])
def test_one_step_episodes_are_the_gp_reward_model(scaled):
    rng = np.random.default_rng(1)
    x = rng.uniform(-2, 2, size=(25, 3))
    y = np.sin(x).sum(1) * 50 + 100 + rng.normal(0, 5, size=25)
    q = rng.uniform(-2.5, 2.5, size=(15, 3))
    kw = {} if scaled else {"standardize": False, "scale_outcomes": False}
    gp = GPRewardModel(3, seed=3, **kw)
    st = StepRewardModel(3, method="exact", seed=3, **kw)
    gp.observe(q)
    st.observe(q[:, None, :])  # (N, 1, p): N one-step episodes
    gp.add(x, y)
    st.add(list(x[:, None, :]), y)
    fit_gp, fit_st = gp.fit(), st.fit()
    assert not st.uses_inducing
    np.testing.assert_allclose(fit_st["lengthscale"], fit_gp["lengthscale"], rtol=1e-8)
    for key in ("outputscale", "noise", "mll"):
        assert fit_st[key] == pytest.approx(fit_gp[key], rel=1e-8, abs=1e-10)
    for noise in (False, True):
        mg, sg = gp.predict(q, observation_noise=noise)
        ms, ss = st.predict(q[:, None, :], observation_noise=noise)
        np.testing.assert_allclose(ms.numpy(), mg.numpy(), rtol=0, atol=1e-8)
        np.testing.assert_allclose(ss.numpy(), sg.numpy(), rtol=0, atol=1e-8)
    np.testing.assert_allclose(
        st.posterior(q[:, None, :]).covariance().numpy(),
        gp.posterior(q).covariance().numpy(),
        atol=1e-8,
    )
    # the one step's reward is then the GP's posterior mean
    np.testing.assert_allclose(
        np.concatenate(st.step_rewards(q[:, None, :])), gp.mean(q).numpy(), atol=1e-8
    )
    # ... and with hyper-parameters set by hand
    for model in (gp, st):
        model.set_hyperparameters(lengthscale=[0.7, 1.3, 2.0], outputscale=900.0, noise=16.0)
    for noise in (False, True):
        mg, sg = gp.predict(q, observation_noise=noise)
        ms, ss = st.predict(q[:, None, :], observation_noise=noise)
        np.testing.assert_allclose(ms.numpy(), mg.numpy(), rtol=0, atol=1e-8)
        np.testing.assert_allclose(ss.numpy(), sg.numpy(), rtol=0, atol=1e-8)
    # and EPD on the same candidates agrees
    np.testing.assert_allclose(
        EPD().score(st, q[:, None, :]).numpy(), EPD().score(gp, q).numpy(), rtol=1e-8, atol=1e-12
    )


# ------------------------------------------------------ the exact episode kernel
@pytest.mark.parametrize("aggregate", ["sum", "mean"])
@pytest.mark.parametrize("scaled", [False, True])
def test_exact_kernel_and_posterior_equal_brute_force(aggregate, scaled):
    rng = np.random.default_rng(0 if aggregate == "sum" else 5)
    p = 2
    X, Q = walks(rng, 9, p), walks(rng, 6, p)
    assert len({len(e) for e in X + Q}) >= 4  # ragged
    y = ratings(X, aggregate, rng)
    kw = {} if scaled else {"standardize": False, "scale_outcomes": False}
    model = StepRewardModel(p, aggregate=aggregate, method="exact", **kw)
    model.observe(Q)
    model.add(X, y)
    ls, os_, beta = np.array([0.6, 0.9]), 2.0, 0.05
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=beta)
    k_xx = brute_kernel(X, X, ls, os_, aggregate)
    k_xq = brute_kernel(X, Q, ls, os_, aggregate)
    k_qq = brute_kernel(Q, Q, ls, os_, aggregate)
    # the kernel itself (internal units × y_std² = rating units)
    zx, zq = model._scale_x(model.as_outcomes(X)), model._scale_x(model.as_outcomes(Q))
    y_var = model.rating_scale**2
    np.testing.assert_allclose(model._kernel(zx, zq).numpy() * y_var, k_xq, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        model._prior_variance(zq).numpy() * y_var, np.diag(k_qq), rtol=1e-12, atol=1e-12
    )
    # the posterior from a dense solve
    if aggregate == "sum" and scaled:  # c = ȳ / mean(T): a constant reward per step
        lengths = np.array([len(e) for e in X])
        assert model.prior_mean == pytest.approx(y.mean() / lengths.mean(), rel=1e-12)
    mx, mq = prior_means(model, X), prior_means(model, Q)
    mean, var, alpha = gp_posterior(k_xx, k_xq, np.diag(k_qq), y, beta, mx, mq)
    mu, sd = model.predict(Q)
    _, sd_n = model.predict(Q, observation_noise=True)
    np.testing.assert_allclose(mu.numpy(), mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sd.numpy(), np.sqrt(var), rtol=0, atol=1e-8)
    np.testing.assert_allclose(sd_n.numpy(), np.sqrt(var + beta), rtol=0, atol=1e-8)
    np.testing.assert_allclose(model.mean(Q).numpy(), mean, rtol=0, atol=1e-8)
    cov = k_qq - k_xq.T @ np.linalg.solve(k_xx + beta * np.eye(len(X)), k_xq)
    post = model.posterior(Q)
    np.testing.assert_allclose(post.covariance().numpy(), cov, atol=1e-8)
    np.testing.assert_allclose(
        post.covariance(torch.tensor([4, 0]), rows=slice(1, 5)).numpy(),
        cov[1:5][:, [4, 0]],
        atol=1e-8,
    )
    assert post.noise == pytest.approx(beta, rel=1e-12)
    # the per-step reward: μ_f(ψ) = c + k(ψ, steps) (w ⊙ α)
    steps = np.concatenate(X)
    w = np.concatenate([np.full(len(e), 1.0 if aggregate == "sum" else 1.0 / len(e)) for e in X])
    a_steps = np.repeat(alpha, [len(e) for e in X])
    psi = rng.normal(0, 0.6, size=(13, p))
    ref = se(psi, steps, ls, os_) @ (w * a_steps) + model.prior_mean
    np.testing.assert_allclose(model.step_mean(psi).numpy(), ref, rtol=0, atol=1e-9)
    # step rewards add up to the predicted rating ("sum") / average to it ("mean")
    per_step = model.step_rewards(Q)
    assert [r.shape for r in per_step] == [(len(e),) for e in Q]
    agg = np.sum if aggregate == "sum" else np.mean
    np.testing.assert_allclose([agg(r) for r in per_step], mean, rtol=0, atol=1e-9)


@pytest.mark.parametrize("aggregate", ["sum", "mean"])
def test_prior_before_any_rating_is_the_brute_force_kernel(aggregate):
    rng = np.random.default_rng(2)
    Q = walks(rng, 7, 3, lengths=(1, 6))
    ls, os_ = np.array([0.5, 1.0, 2.0]), 3.0
    model = StepRewardModel(3, aggregate=aggregate, standardize=False, scale_outcomes=False)
    model.set_hyperparameters(lengthscale=ls, outputscale=os_, noise=0.1)
    k_qq = brute_kernel(Q, Q, ls, os_, aggregate)
    mean, std = model.predict(Q)
    np.testing.assert_allclose(mean.numpy(), 0.0, atol=0)
    np.testing.assert_allclose(std.numpy() ** 2, np.diag(k_qq), rtol=1e-12)
    np.testing.assert_allclose(model.posterior(Q).covariance().numpy(), k_qq, rtol=1e-12)
    np.testing.assert_allclose(model.step_mean(np.concatenate(Q)).numpy(), 0.0, atol=0)


def test_blockwise_kernel_sums_do_not_change_the_result(monkeypatch):
    """``_BLOCK`` caps the kernel entries per block: tiny blocks give the same numbers."""
    rng = np.random.default_rng(4)
    X, Q = walks(rng, 12, 2, lengths=(1, 9)), walks(rng, 8, 2, lengths=(1, 9))
    y = ratings(X, "sum", rng)
    for method in ("exact", "inducing"):
        model = StepRewardModel(2, method=method, n_inducing=10, n_restarts=1, max_iter=5)
        model.add(X, y)
        model.fit()
        model.set_hyperparameters(lengthscale=0.8, outputscale=2.0, noise=0.05)
        whole = (*model.predict(Q), model.step_mean(np.concatenate(Q)))
        monkeypatch.setattr(step_module, "_BLOCK", 17)
        model._cache = model._step_cache = None
        small = (*model.predict(Q), model.step_mean(np.concatenate(Q)))
        monkeypatch.undo()
        for a, b in zip(whole, small, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------- the inducing construction
@pytest.mark.parametrize("aggregate", ["sum", "mean"])
def test_inducing_posterior_equals_the_closed_form(aggregate):
    """With inducing points Z the step kernel is k(ψ, Z) (K_ZZ + jI)⁻¹ k(Z, ψ'), and a
    query episode keeps its exact prior variance (a diagonal correction of the Nyström
    prior): mean, std, covariance and pairs against the closed form."""
    rng = np.random.default_rng(6)
    p = 2
    X, Q = walks(rng, 10, p, lengths=(2, 8)), walks(rng, 6, p, lengths=(1, 8))
    y = ratings(X, aggregate, rng)
    model = StepRewardModel(
        p, aggregate=aggregate, method="inducing", n_inducing=9, n_restarts=1, max_iter=5
    )
    model.observe(Q)
    model.add(X, y)
    model.fit()
    assert model.uses_inducing and model._inducing.shape == (9, p)
    model.set_hyperparameters(lengthscale=[0.7, 1.1], outputscale=1.5, noise=0.03)
    mean, cov, alpha, (z, inv, px) = inducing_moments(model, X, y, Q)
    ls_raw, os_ = model.lengthscale.numpy(), model.outputscale
    mu, sd = model.predict(Q)
    np.testing.assert_allclose(mu.numpy(), mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sd.numpy(), np.sqrt(np.diag(cov)), rtol=0, atol=1e-8)
    post = model.posterior(Q)
    np.testing.assert_allclose(post.covariance().numpy(), cov, rtol=0, atol=1e-8)
    a, b = torch.tensor([0, 2, 5, 1, -1, 3]), torch.tensor([3, 2, 4, 0, 5, -3])
    np.testing.assert_allclose(
        post.covariance_pairs(a, b).numpy(), cov[a.numpy(), b.numpy()], rtol=0, atol=1e-8
    )
    # an episode asked about twice is one variable: its copies covary by its variance
    twice = model.posterior(Q + Q[:2])
    full = np.block([[cov, cov[:, :2]], [cov[:2], cov[:2, :2]]])
    np.testing.assert_allclose(twice.covariance().numpy(), full, rtol=0, atol=1e-8)
    rows = torch.tensor([6, 0, 0, -1, 7])  # repeated, negative; columns strided
    np.testing.assert_allclose(
        twice.covariance(slice(None, None, 2), rows=rows).numpy(),
        full[rows.numpy()][:, ::2],
        rtol=0,
        atol=1e-8,
    )
    i, j = torch.tensor([0, 1, 6, 2]), torch.tensor([6, 7, 0, 7])
    np.testing.assert_allclose(
        twice.covariance_pairs(i, j).numpy(), full[i.numpy(), j.numpy()], rtol=0, atol=1e-8
    )
    # the per-step mean on Z: os · k(ψ, Z) K_ZZ⁻¹ Φᵀ α
    psi = rng.normal(0, 0.6, size=(11, p))
    ref = os_ * se(psi, z, ls_raw, 1.0) @ inv @ px.T @ alpha + model.prior_mean
    np.testing.assert_allclose(model.step_mean(psi).numpy(), ref, rtol=0, atol=1e-8)
    agg = np.sum if aggregate == "sum" else np.mean
    np.testing.assert_allclose([agg(r) for r in model.step_rewards(Q)], mean, atol=1e-9)


def test_inducing_variance_of_a_far_episode_returns_to_its_prior():
    """400 rated steps (20 × 20, 2-D iid): an episode far from every rated step and
    inducing point has the exact path's latent std, its prior's (the Nyström prior
    alone gave 0 there), and a shifted one the exact path's to 1e-3 relative."""
    rng = np.random.default_rng(8)
    X = [rng.normal(size=(20, 2)) for _ in range(20)]
    y = np.array([np.sin(e).sum() for e in X]) + 0.1 * rng.normal(size=20)
    far, moved = np.full((50, 2), 6.0), rng.normal(size=(20, 2)) + np.array([3.0, 0.0])
    models = [StepRewardModel(2, method=m, n_restarts=1, max_iter=5) for m in ("auto", "exact")]
    for model in models:
        model.add(X, y)
        model.fit()
        model.set_hyperparameters(lengthscale=[1.0, 1.0], outputscale=1.0, noise=0.01)
    auto, exact = models
    assert auto.uses_inducing and not exact.uses_inducing
    sd_auto, sd_exact = auto.predict([far, moved])[1].numpy(), exact.predict([far, moved])[1]
    prior = np.sqrt(brute_kernel([far], [far], np.ones(2), 1.0, "sum")[0, 0])
    assert prior == pytest.approx(50.0)
    np.testing.assert_allclose(sd_auto[0], prior, rtol=1e-9)
    np.testing.assert_allclose(sd_auto, sd_exact.numpy(), rtol=1e-3)


def test_inducing_error_against_exact_is_small():
    """30 episodes × 20 steps, p = 3, f(ψ) = sin ψ1 + cos ψ2 − ψ3²/2: M = 256 inducing
    points (600 rated steps) with the exact fit's hyper-parameters.

    Measured (seed 0, the queries' exact prior): max |Δmean| / prior std 8.7e-6, max
    |Δstd| / prior std 1.0e-5 (prior std of a 20-step episode ≈ 64, posterior std
    0.24-4.1; |Δstd| / posterior std ≤ 8.2e-4, 3.2e-3 with the Nyström prior); seeds 1-2
    gave ≤ 2.1e-5 on both, |Δstd| / posterior std ≤ 1.4e-3. Asserted: < 2e-4 (≈ 10× the
    worst), and |Δstd| < 0.5 % of the posterior std.
    """
    rng = np.random.default_rng(0)
    p, T = 3, 20

    def episodes(n):
        start = rng.normal(0, 0.5, size=(n, 1, p))
        return start + np.cumsum(rng.normal(0, 0.15, size=(n, T, p)), 1)

    def f(e):
        return np.sin(e[..., 0]) + np.cos(e[..., 1]) - 0.5 * e[..., 2] ** 2

    X, Q = episodes(30), episodes(20)
    y = f(X).sum(1) + rng.normal(0, 0.3, 30)
    exact = StepRewardModel(p, method="exact", n_restarts=1)
    exact.observe(Q)
    exact.add(X, y)
    exact.fit()
    assert not exact.uses_inducing
    approx = StepRewardModel(p, method="auto", n_inducing=256, n_restarts=1, max_iter=1)
    approx.observe(Q)
    approx.add(X, y)
    approx.fit()  # chooses Z (600 rated steps > 256); the hypers are then replaced
    assert approx.uses_inducing and approx._inducing.shape == (256, p)
    approx.set_hyperparameters(
        lengthscale=exact.lengthscale, outputscale=exact.outputscale, noise=exact.noise
    )
    me, se_ = exact.predict(Q)
    mi, si = approx.predict(Q)
    prior = exact._prior_variance(exact._scale_x(exact.as_outcomes(Q))).sqrt().numpy()
    prior *= exact.rating_scale
    mean_err = float((np.abs((me - mi).numpy()) / prior).max())
    std_err = float((np.abs((se_ - si).numpy()) / prior).max())
    print(f"inducing vs exact: mean err/prior std {mean_err:.2e}, std err/prior std {std_err:.2e}")
    assert mean_err < 2e-4 and std_err < 2e-4
    assert float((np.abs((se_ - si).numpy()) / se_.numpy()).max()) < 0.005


def test_auto_switches_to_inducing_beyond_n_inducing_steps():
    rng = np.random.default_rng(8)
    X = walks(rng, 6, 2, lengths=(4, 5))  # 24 steps
    y = ratings(X, "sum", rng)
    model = StepRewardModel(2, n_inducing=30, n_restarts=1, max_iter=5)
    model.add(X, y)
    model.fit()
    assert not model.uses_inducing and "exact" in repr(model)
    model.add(walks(rng, 3, 2, lengths=(4, 5)), [0.0, -1.0, -2.0])
    model.fit()  # 36 steps > 30
    assert model.uses_inducing and "inducing" in repr(model)
    assert model._inducing.shape == (30, 2)
    # the inducing points lie among the rated / observed steps (scaled)
    scaled = ((model._x.features - model._x_shift) / model._x_scale).numpy()
    d2 = ((model._inducing.numpy()[:, None, :] - scaled[None]) ** 2).sum(-1)
    assert float(d2.min(1).max()) < 1e-20


def test_thinning_is_a_quadrature_of_each_episode():
    rng = np.random.default_rng(9)
    lengths = torch.tensor([1, 2, 5, 17, 40, 3])
    batch = StepBatch(torch.as_tensor(rng.normal(size=(int(lengths.sum()), 2))), lengths)
    batch.weights = torch.as_tensor(rng.uniform(0.5, 2.0, size=batch.n_steps))
    for budget in (1, 10, 25, 68, 1000):
        thin = _thin(batch, budget)
        assert len(thin) == len(batch) and bool((thin.lengths >= 1).all())
        k = -(-batch.n_steps // budget)
        assert thin.n_steps <= -(-batch.n_steps // k) + len(batch)
        torch.testing.assert_close(thin.segment_sum(thin.weights), batch.segment_sum(batch.weights))
        # every kept step is a step of its own episode
        for i in range(len(batch)):
            rows = batch[i].features
            kept = thin[i].features
            assert bool((kept[:, None, :] == rows[None]).all(-1).any(1).all())
    assert _thin(batch, 1000) is batch
    # a fit on at most fit_steps steps still runs and gives usable hyper-parameters
    X = walks(rng, 12, 2, lengths=(10, 30))
    model = StepRewardModel(2, method="inducing", n_inducing=20, fit_steps=40, n_restarts=1)
    model.add(X, ratings(X, "sum", rng))
    out = model.fit()
    assert model._gp.covar_module.base_kernel.data.n_steps <= 40 + 12
    assert math.isfinite(out["mll"]) and model.uses_inducing


# ---------------------------------------------------------------------- EPD
def _reps(epsilon):
    """The default policy update of EPD, applied to one reward vector (numpy)."""
    update = REPSPolicyUpdate(epsilon)
    return lambda r: update(torch.as_tensor(r)[None])[0].numpy()


@pytest.mark.parametrize("method", ["exact", "inducing"])
@pytest.mark.parametrize("epsilon", [0.3, 0.8])
def test_batched_epd_equals_the_naive_loop(method, epsilon):
    """Naive: for each candidate j and sigma point R = μ_j ± σ_j (σ with β),
    ``model.condition([candidate], [R])``, REPS weights of the samples under the
    fantasised mean, KL against the current weights, averaged over the points.

    Inducing: a fantasy conditions the joint posterior of the candidates and samples,
    whose variances are the episodes' exact prior ones less the reduction (as after the
    next fit, whose inducing points cover the rated episode), where ``condition`` keeps
    Z frozen until the fit (docs/algorithms.md §11.2); the reference is the joint
    Gaussian of the closed form (:func:`inducing_moments`) conditioned in a loop."""
    rng = np.random.default_rng(3)
    p = 2
    X, C = walks(rng, 12, p, lengths=(2, 9)), walks(rng, 10, p, lengths=(1, 9))
    model = StepRewardModel(p, method=method, n_inducing=24, n_restarts=1, max_iter=20)
    y = ratings(X, "sum", rng, noise=0.2)
    model.observe(C)
    model.add(X, y)
    model.fit()
    assert model.uses_inducing == (method == "inducing")
    model.set_hyperparameters(lengthscale=[0.6, 0.8], outputscale=float(np.var(y)), noise=0.05)
    cand = model.as_outcomes(C)
    batched = EPD(epsilon=epsilon).score(model, C).numpy()  # a list of (T, p) arrays
    assert batched.shape == (10,) and np.all(batched >= 0) and batched.max() > 1e-3
    S_eps = walks(rng, 7, p, lengths=(1, 9))
    S = model.as_outcomes(S_eps)
    sep = EPD(epsilon=epsilon).score(model, cand, samples=S).numpy()
    # the samples the candidates themselves (the learner's call): each sample and its
    # candidate copy are one episode, on the inducing path too
    same = EPD(epsilon=epsilon).score(model, cand, samples=cand).numpy()
    np.testing.assert_allclose(same, batched, rtol=1e-9, atol=1e-12)
    if method == "inducing":
        mean, cov, _, _ = inducing_moments(model, X, y, C + S_eps)
        own, other = list(range(10)), list(range(10, 17))
        for weigh in (_reps(epsilon), lambda r: scipy_reps_weights(r, epsilon)):
            ref = joint_epd(mean, cov, model.noise, own, own, weigh)
            np.testing.assert_allclose(batched, ref, rtol=1e-6, atol=1e-9)
        ref = joint_epd(mean, cov, model.noise, own, other, _reps(epsilon))
        np.testing.assert_allclose(sep, ref, rtol=1e-6, atol=1e-9)
        return
    np.testing.assert_allclose(batched, naive_epd(model, cand, cand, epsilon), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        batched, naive_epd(model, cand, cand, epsilon, update=_reps(epsilon)), rtol=1e-6, atol=1e-9
    )
    # policy samples other than the candidates
    np.testing.assert_allclose(sep, naive_epd(model, cand, S, epsilon), rtol=1e-6, atol=1e-9)


def test_classic_acquisitions_take_episodes():
    rng = np.random.default_rng(11)
    X, C = walks(rng, 8, 2), walks(rng, 12, 2)
    model = StepRewardModel(2, method="exact")
    model.add(X, ratings(X, "sum", rng))
    model.set_hyperparameters(lengthscale=0.7, outputscale=2.0, noise=0.05)
    mean, std = (t.numpy() for t in model.predict(C))
    best = float(model.mean(X).max())
    z = (mean - best - 0.01 * model.rating_scale) / std
    np.testing.assert_allclose(PI().score(model, C).numpy(), stats.norm.cdf(z), rtol=1e-9)
    ei = (mean - best - 0.01 * model.rating_scale) * stats.norm.cdf(z) + std * stats.norm.pdf(z)
    np.testing.assert_allclose(EI().score(model, C).numpy(), ei, rtol=1e-8, atol=1e-12)
    ucb = UCB()
    np.testing.assert_allclose(
        ucb.score(model, C).numpy(), mean + ucb.kappa(model) * std, rtol=1e-12
    )
    batch = model.as_outcomes(C)
    j = int(np.argmax(std))
    ratio = math.sqrt(std[j] ** 2 + model.noise) / math.sqrt(model.noise)
    assert PI(threshold=ratio * 0.99).wants_query(0.5, model, batch[j])
    assert not PI(threshold=ratio * 1.01).wants_query(0.5, model, batch[j])
    hedge = Hedge(seed=0)
    hedge.score(model, batch)
    assert isinstance(hedge._nominees, StepBatch) and len(hedge._nominees) == 3
    gains = hedge.gains.copy()
    expected = gains + model.mean(hedge._nominees).numpy() / model.rating_scale
    hedge.after_query(model)
    np.testing.assert_allclose(hedge.gains, expected, rtol=1e-12)


# ------------------------------------------------------------ save / condition
@pytest.mark.parametrize("method", ["exact", "inducing"])
def test_save_load_round_trip(tmp_path, method):
    rng = np.random.default_rng(0)
    X, Q = walks(rng, 10, 3, lengths=(1, 9)), walks(rng, 5, 3, lengths=(1, 9))
    aggregate = "mean" if method == "exact" else "sum"
    config = {"method": method, "n_inducing": 6, "fit_steps": 30, "n_restarts": 1, "max_iter": 30}
    model = StepRewardModel(3, aggregate=aggregate, **config)
    model.observe(Q)
    model.add(X, ratings(X, aggregate, rng))
    model.fit()
    model.set_hyperparameters(lengthscale=[0.5, 0.8, 1.2], outputscale=2.0, noise=0.05)
    path = tmp_path / "step.pt"
    model.save(path)
    loaded = StepRewardModel.load(path)
    assert loaded.aggregate == aggregate and loaded.method == method
    assert loaded.n_inducing == 6 and loaded.fit_steps == 30
    assert loaded.uses_inducing == (method == "inducing") and loaded.n_steps == model.n_steps
    for noise in (False, True):
        for a, b in zip(model.predict(Q, noise), loaded.predict(Q, noise), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for a, b in zip(model.step_rewards(Q), loaded.step_rewards(Q), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        EPD().score(model, Q), EPD().score(loaded, Q), rtol=1e-10, atol=1e-12
    )
    # state_dict into a model of this configuration that has not seen the dimension,
    # and into one of the other aggregate (the state's aggregate and weights win)
    for other in (StepRewardModel(**config), StepRewardModel(3, aggregate="sum", **config)):
        other.load_state_dict(model.state_dict())
        assert other.aggregate == aggregate
        torch.testing.assert_close(other.predict(Q)[0], model.predict(Q)[0], rtol=1e-12, atol=1e-12)


def test_load_refuses_what_is_not_a_step_model(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(StoreError, match="path") as info:
        StepRewardModel.load(junk)
    assert str(junk) in str(info.value)
    with pytest.raises(StoreError, match="path"):
        StepRewardModel.load(tmp_path / "missing.pt")
    with pytest.raises(StoreError, match="path"):
        StepRewardModel.load(42)
    gp = GPRewardModel(3)  # a valid file of the other model
    gp.add(np.zeros((2, 3)), [1.0, 2.0])
    gp.save(tmp_path / "gp.pt")
    with pytest.raises(StoreError, match="path"):
        StepRewardModel.load(tmp_path / "gp.pt")
    torch.save({"step": {"aggregate": "sum"}}, tmp_path / "partial.pt")
    with pytest.raises(StoreError, match="path"):
        StepRewardModel.load(tmp_path / "partial.pt")
    # a state whose lengths do not add up to the steps
    model = StepRewardModel(2)
    model.add([np.zeros((3, 2)), np.ones((2, 2))], [1.0, 2.0])
    state = model.state_dict()
    state["step"]["lengths"] = torch.tensor([3, 3])
    torch.save(state, tmp_path / "bad_lengths.pt")
    with pytest.raises(StoreError, match="path"):
        StepRewardModel.load(tmp_path / "bad_lengths.pt")
    with pytest.raises(ARLError, match="state"):
        StepRewardModel(2).load_state_dict(state)


def test_condition_leaves_the_model_unchanged_and_equals_a_rebuilt_model():
    rng = np.random.default_rng(12)
    X, Q = walks(rng, 9, 2), walks(rng, 5, 2)
    y = ratings(X, "sum", rng)
    model = StepRewardModel(2, method="exact")
    model.observe(Q)
    model.add(X[:7], y[:7])
    model.fit()
    before = model.predict(Q)
    state = model.state_dict()
    fant = model.condition(X[7:], y[7:])
    assert model.n_ratings == 7 and fant.n_ratings == 9 and model.n_steps < fant.n_steps
    for a, b in zip(before, model.predict(Q), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(model.state_dict()["train_x"], state["train_x"], rtol=0, atol=0)
    # the fantasy keeps the frozen transforms and hyper-parameters: the closed form
    ls, os_, beta = model.lengthscale.numpy(), model.outputscale, model.noise
    k_xx = brute_kernel(X, X, ls, os_, "sum")
    k_xq = brute_kernel(X, Q, ls, os_, "sum")
    k_qq = np.diag(brute_kernel(Q, Q, ls, os_, "sum"))
    mean, var, _ = gp_posterior(
        k_xx, k_xq, k_qq, y, beta, prior_means(model, X), prior_means(model, Q)
    )
    mu, sd = fant.predict(Q)
    np.testing.assert_allclose(mu.numpy(), mean, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(sd.numpy() ** 2, var, rtol=1e-8, atol=1e-7)
    assert fant.lengthscale.tolist() == model.lengthscale.tolist()


# --------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("call", "exc", "argument"),
    [
        (lambda m: m.add([np.zeros((2, 4))], [1.0]), ShapeError, "outcomes"),
        (lambda m: m.predict([np.zeros((2, 4))]), ShapeError, "outcomes"),
        (lambda m: m.predict(np.zeros((3, 2, 4))), ShapeError, "outcomes"),
        (lambda m: m.add([np.full((2, 3), np.nan)], [1.0]), ValueRangeError, "outcomes"),
        (lambda m: m.predict([np.full((1, 3), np.inf)]), ValueRangeError, "outcomes"),
        (lambda m: m.predict([np.full((1, 3), 1e200)]), ValueRangeError, "outcomes"),
        (lambda m: m.add([], []), ValueRangeError, "outcomes"),
        (lambda m: m.predict(np.zeros(3)), ShapeError, "outcomes"),
        (lambda m: m.predict(np.zeros((1, 2, 2, 3))), ShapeError, "outcomes"),
        (lambda m: m.predict([np.zeros((0, 3))]), ShapeError, "outcomes"),
        (lambda m: m.predict([np.zeros((2, 3)), np.zeros((2, 2))]), ShapeError, "outcomes"),
        (lambda m: m.predict([[["a", "b", "c"]]]), ValueRangeError, "outcomes"),
        (lambda m: m.predict("abc"), ShapeError, "outcomes"),
        (lambda m: m.observe([np.zeros(3)]), ShapeError, "outcomes"),
        (lambda m: m.add([np.zeros((2, 3))], [1.0, 2.0]), ShapeError, "ratings"),
        (lambda m: m.add([np.zeros((2, 3))], [np.nan]), ValueRangeError, "ratings"),
        (lambda m: m.condition([np.zeros((2, 3))], [1.0, 2.0]), ShapeError, "ratings"),
        (lambda m: m.step_mean(np.zeros((2, 4))), ShapeError, "features"),
        (lambda m: m.step_mean(np.full((2, 3), np.nan)), ValueRangeError, "features"),
        (lambda m: m.step_mean(np.zeros((0, 3))), ShapeError, "features"),
        (lambda m: m.step_mean([["a", "b", "c"]]), ValueRangeError, "features"),
        (lambda m: m.step_rewards(np.zeros(3)), ShapeError, "episodes"),
        (
            lambda m: m.predict(
                StepBatch(torch.zeros(5, 3, dtype=torch.float64), torch.tensor([2, 2]))
            ),
            ShapeError,
            "outcomes",
        ),
        (
            lambda m: m.predict(
                StepBatch(torch.zeros(2, 3, dtype=torch.float64), torch.tensor([2, 0]))
            ),
            ShapeError,
            "outcomes",
        ),
        (lambda m: EPD().score(m, [np.zeros((2, 2))]), ShapeError, "candidates"),
        (lambda m: m.set_hyperparameters(lengthscale=[1.0, 2.0]), ShapeError, "lengthscale"),
        (lambda m: m.fit(), NotFittedError, "fit"),
    ],
)
def test_bad_input_names_the_argument(call, exc, argument):
    model = StepRewardModel(3)
    with pytest.raises(exc, match=argument) as info:
        call(model)
    assert isinstance(info.value, ARLError)
    assert model.n_ratings == 0


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"aggregate": "max"}, "aggregate"),
        ({"aggregate": 1}, "aggregate"),
        ({"method": "sparse"}, "method"),
        ({"n_inducing": 0}, "n_inducing"),
        ({"n_inducing": 2.5}, "n_inducing"),
        ({"n_inducing": True}, "n_inducing"),
        ({"fit_steps": 0}, "fit_steps"),
        ({"fit_steps": "10"}, "fit_steps"),
        ({"step_dim": 0}, "step_dim"),
        ({"step_dim": 2.0}, "step_dim"),
        ({"step_dim": True}, "step_dim"),
        ({"outcome_dim": 3}, "outcome_dim"),
        ({"standardize": "no"}, "standardize"),
        ({"step_dim": None, "seed": -1}, "seed"),
        ({"optimizer": "adam"}, "optimizer"),
    ],
)
def test_bad_configuration_names_the_argument(kwargs, argument):
    kwargs = {"step_dim": 3, **kwargs}
    with pytest.raises(ConfigurationError, match=argument):
        StepRewardModel(**kwargs)


# ---------------------------------------------------------------- StepBatch
def test_step_batch_indexing():
    rng = np.random.default_rng(13)
    eps = [rng.normal(size=(t, 2)) for t in (3, 1, 4, 2, 5)]
    batch = StepBatch.from_episodes(eps)
    assert len(batch) == 5 and batch.shape == (5, 2) and batch.n_steps == 15
    assert batch.offsets.tolist() == [0, 3, 4, 8, 10, 15]
    assert batch.episode_index.tolist() == [0, 0, 0, 1, 2, 2, 2, 2, 3, 3, 4, 4, 4, 4, 4]
    assert [b.shape[0] for b in batch.split()] == [3, 1, 4, 2, 5]
    torch.testing.assert_close(
        batch.segment_sum(batch.weights), torch.tensor([3.0, 1, 4, 2, 5], dtype=torch.float64)
    )
    batch.weights = torch.arange(15, dtype=torch.float64)  # tell steps apart by weight

    def same(sub, picks):
        assert sub.lengths.tolist() == [len(eps[i]) for i in picks]
        assert sub.n_steps == int(sub.lengths.sum()) == sub.features.shape[0]
        ref = np.concatenate([eps[i] for i in picks]) if picks else np.zeros((0, 2))
        np.testing.assert_array_equal(sub.features.numpy(), ref)
        offs = batch.offsets.tolist()
        w = [float(s) for i in picks for s in range(offs[i], offs[i + 1])]
        assert sub.weights.tolist() == w

    same(batch[2], [2])
    same(batch[-1], [4])
    same(batch[np.int64(1)], [1])
    same(batch[1:4], [1, 2, 3])
    same(batch[::2], [0, 2, 4])
    same(batch[::-1], [4, 3, 2, 1, 0])
    same(batch[3:1], [])
    same(batch[torch.tensor([4, 0, 0, -2])], [4, 0, 0, 3])
    same(batch[[2, 1]], [2, 1])
    same(batch[np.array([3])], [3])
    same(batch[torch.tensor([True, False, True, False, True])], [0, 2, 4])
    same(batch[np.array([False] * 5)], [])
    cat = StepBatch.cat([batch[3], batch[0:2]])
    same(cat, [3, 0, 1])
    assert cat.offsets.tolist() == [0, 2, 5, 6]
    for bad in (5, -6, torch.tensor([0, 5]), [-6], torch.tensor([True, False])):
        with pytest.raises(IndexError):
            batch[bad]
    clone = batch.clone()
    clone.features += 1
    assert not torch.equal(clone.features, batch.features)
    assert batch.with_features(batch.features[:, :1]).shape == (5, 1)
    assert "episodes=5" in repr(batch)


def test_inputs_of_every_form_agree():
    rng = np.random.default_rng(14)
    arr = rng.normal(size=(4, 3, 2))  # (N, T, p)
    model = StepRewardModel(2, standardize=False, scale_outcomes=False)
    model.add(arr, [1.0, 2.0, 0.0, -1.0])
    model.set_hyperparameters(lengthscale=0.8, outputscale=1.0, noise=0.1)
    ref = model.predict(list(arr))
    for form in (
        arr,
        torch.as_tensor(arr),
        [torch.as_tensor(e) for e in arr],
        tuple(arr),
        StepBatch.from_episodes(arr),
        model.as_outcomes(list(arr)),
    ):
        for a, b in zip(ref, model.predict(form), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    one = model.predict(arr[1])  # a (T, p) array is one episode
    assert one[0].shape == (1,) and float(one[0][0]) == pytest.approx(float(ref[0][1]), abs=1e-14)
    # a StepBatch's own weights are replaced by the model's aggregation weights
    b = StepBatch.from_episodes(arr)
    b.weights = torch.full_like(b.weights, 7.0)
    torch.testing.assert_close(model.predict(b)[0], ref[0], rtol=0, atol=0)
    assert model.train_outcomes.n_steps == 12 and model.n_steps == 12
    np.testing.assert_allclose(model.step_mean(np.zeros(2)).shape, (1,))


def test_step_dim_none_takes_p_from_the_first_add():
    rng = np.random.default_rng(15)
    X, Q = walks(rng, 6, 3), walks(rng, 4, 3)
    y = ratings(X, "sum", rng)
    lazy = StepRewardModel(standardize=False, scale_outcomes=False)
    assert lazy.step_dim is None and "step_dim=None" in repr(lazy)
    with pytest.raises(NotFittedError, match="state_dict"):
        lazy.state_dict()
    # hyper-parameters set before p is known would be lost when the model is built
    with pytest.raises(NotFittedError, match="set_hyperparameters"):
        lazy.set_hyperparameters(outputscale=5.0)
    with pytest.raises(NotFittedError, match="set_hyperparameters"):
        lazy.set_hyperparameters(lengthscale=0.3)
    lazy.add(X, y)
    assert lazy.step_dim == 3 and lazy.outcome_dim == 3 and lazy.n_ratings == 6
    eager = StepRewardModel(3, standardize=False, scale_outcomes=False)
    eager.add(X, y)
    for m in (lazy, eager):
        m.set_hyperparameters(lengthscale=[0.5, 0.7, 0.9], outputscale=2.0, noise=0.05)
    for a, b in zip(lazy.predict(Q), eager.predict(Q), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ShapeError, match="3 entries"):
        lazy.add([np.zeros((2, 2))], [0.0])
    assert lazy.lengthscale.shape == (3,)


def test_a_run_resumed_with_another_aggregate_refits_instead_of_taking_the_old_fit(tmp_path):
    """The progress record's fit of an aggregate="sum" run (its per-step constant and
    hyper-parameters) was applied to an aggregate="mean" model resumed from it: every
    episode was predicted at the sum model's per-step constant (-1.93 for ratings of
    -51.9 and -19.5). A model of other settings is re-fitted on the answers."""
    import arl_wrappers as arl

    rng = np.random.default_rng(0)

    def episodes(it):
        out = []
        for i in range(6):
            st = rng.normal(size=(int(rng.integers(5, 30)), 2))
            ret = float(-(st**2).sum())
            out.append(
                arl.Episode(outcome=st.mean(0), steps=st, true_return=ret, episode_id=f"{it}-{i}")
            )
        return out

    path = tmp_path / "r.db"
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0)
    learner = arl.ActiveRewardLearner(
        StepRewardModel(aggregate="sum", seed=0),
        oracle,
        store=arl.RatingStore(path, run_id="r"),
        max_queries=8,
        acquisition=UCB(),
    )
    for it in range(3):
        learner.update(episodes(it))
    learner.store.close()
    resumed = arl.ActiveRewardLearner(
        StepRewardModel(aggregate="mean", seed=0),
        oracle,
        store=arl.RatingStore(path, run_id="r"),
        resume=True,
        max_queries=8,
        acquisition=UCB(),
    )
    model = resumed.model
    y = model.train_ratings.numpy()
    assert model.n_ratings >= 2 and math.isclose(model.prior_mean, float(y.mean()), rel_tol=1e-12)
    far = [np.full((10, 2), 50.0)]  # a far episode: the prior, the mean rating
    assert math.isclose(float(model.mean(far)[0]), float(y.mean()), rel_tol=1e-6)
    resumed.store.close()


def test_a_state_whose_step_part_the_model_cannot_use_is_refused(tmp_path):
    """0 inducing points (later a ZeroDivisionError), inducing values of 1e200, a
    reservoir beyond its 4096 rows or seen fewer times than it holds rows all loaded."""
    import copy

    rng = np.random.default_rng(7)
    eps = [rng.normal(size=(t, 2)) for t in (3, 6, 2, 9)]
    model = StepRewardModel(method="inducing", n_inducing=5, seed=0)
    model.add(eps, np.array([e.sum() for e in eps]))
    model.fit()

    def bad_inducing_rows(s):
        s["step"]["inducing"] = torch.zeros(0, 2, dtype=torch.float64)

    def bad_inducing_value(s):
        s["step"]["inducing"][0, 0] = 1e200

    def bad_reservoir_rows(s):
        s["step"]["reservoir"] = torch.zeros(5000, 2, dtype=torch.float64)
        s["step"]["reservoir_seen"] = 5000

    def bad_seen(s):
        s["step"]["reservoir_seen"] = 1

    cases = (
        (bad_inducing_rows, r"step inducing expected \(M >= 1, 2\)"),
        (bad_inducing_value, r"inducing: expected \|values\| <= 1e\+100"),
        (bad_reservoir_rows, r"step reservoir expected at most 4096 rows"),
        (bad_seen, r"step reservoir_seen expected an int >= the reservoir's \d+ rows"),
    )
    for mutate, match in cases:
        state = copy.deepcopy(model.state_dict())
        mutate(state)
        torch.save(state, tmp_path / "m.pt")
        with pytest.raises(StoreError, match=match):
            StepRewardModel.load(tmp_path / "m.pt")
