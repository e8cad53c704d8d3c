"""Contextual REPS (C-REPS) sample weights, solved batched over rows (docs/algorithms.md §6)."""

from __future__ import annotations

import math
from typing import Any

import torch

from arl_wrappers._validation import check_int, check_positive
from arl_wrappers.errors import ShapeError, ValueRangeError
from arl_wrappers.policy_search.reps import (
    DEFAULT_ETA_MIN,
    _as_tensor,
    _check_eta_min,
    _check_finite,
    _eta_vector,
    _kl_var,
    _normalise_rows,
    _rewards_2d,
    _solve_log_eta,
)

__all__ = ["creps_dual", "creps_dual_grad", "creps_log_weights", "creps_weights"]


def _features_2d(features: Any, n: int, device: torch.device) -> torch.Tensor:
    F = _as_tensor(features, "features", device)
    if F.ndim == 1:
        F = F[:, None]
    if F.ndim != 2 or F.shape[0] != n:
        raise ShapeError(f"features: expected shape ({n}, k), got {tuple(F.shape)}")
    if F.shape[1] == 0:
        raise ValueRangeError("features: expected at least one feature column, got 0")
    _check_finite(F, "features")
    return F


def _whiten_features(F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre and whiten (N, k) features; drop constant and linearly dependent directions.

    Returns ``Fw`` (N, k') with zero mean and ``Fw^T Fw / N = I``, and ``T`` (k, k') with
    ``(F - mean F) T = Fw``; ``theta = T xi`` maps whitened multipliers back (the
    minimum-norm ``theta``, zero along dropped directions).
    """
    N, k = F.shape
    Fc = F - F.mean(dim=0, keepdim=True)
    U, S, Vh = torch.linalg.svd(Fc, full_matrices=False)
    smax = float(S.max()) if S.numel() else 0.0
    thresh = smax * max(N, k) * torch.finfo(F.dtype).eps
    keep = thresh < S if smax > 0 else torch.zeros_like(S, dtype=torch.bool)
    sq = math.sqrt(N)
    Fw = U[:, keep] * sq
    T = Vh[keep].T / S[keep] * sq
    return Fw, T


def _creps_eval(
    r: torch.Tensor,
    Fw: torch.Tensor,
    FF: torch.Tensor,
    log_eta: torch.Tensor,
    xi: torch.Tensor,
    eps: float,
    log_n: float,
    with_hessian: bool,
) -> dict[str, torch.Tensor]:
    """Dual value, gradient and Hessian (in (eta, xi)) of whitened, normalised C-REPS.

    ``g(eta, xi) = eta eps + eta log((1/N) sum exp((r - Fw xi) / eta))`` (the
    ``theta^T phi_hat`` term vanishes for centred features). Shapes: r (B, N), Fw (N, k),
    FF (N, k*k), log_eta (B,), xi (B, k).
    """
    eta = torch.exp(log_eta)
    y = r - xi @ Fw.T
    m = y.amax(dim=-1)
    z = (y - m[:, None]) / eta[:, None]
    e = torch.exp(z)
    s = e.sum(dim=-1)
    log_s = torch.log(s)
    g = eta * eps + m + eta * (log_s - log_n)
    out = {"g": g}
    if not with_hessian:
        return out
    w = e / s[:, None]
    wz = w * z
    Ez = wz.sum(dim=-1)
    kl = log_n + Ez - log_s
    EF = w @ Fw  # (B, k)
    k = Fw.shape[1]
    Ezz = (wz * z).sum(dim=-1)
    EzF = wz @ Fw
    EFF = (w @ FF).reshape(-1, k, k)
    var_z = (Ezz - Ez * Ez).clamp_min(0.0)
    cov_zF = EzF - Ez[:, None] * EF
    cov_FF = EFF - EF[:, :, None] * EF[:, None, :]
    H = torch.empty(r.shape[0], k + 1, k + 1, dtype=r.dtype, device=r.device)
    H[:, 0, 0] = var_z
    H[:, 0, 1:] = cov_zF
    H[:, 1:, 0] = cov_zF
    H[:, 1:, 1:] = cov_FF
    H = H / eta[:, None, None]
    out.update(g_eta=eps - kl, g_xi=-EF, H=H, kl=kl)
    return out


def _damped_solve(H: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``(H + lambda I) X = rhs`` per row with the smallest damping that works.

    ``H`` (B, p, p) is a covariance-type (PSD) matrix, ``rhs`` (B, p, m). The damping
    starts at ``1e-10`` of the mean diagonal of ``H`` and grows 100x for rows whose
    Cholesky factorisation fails (or gives non-finite values). Rows that never factor
    get ``X = rhs / mean diag(H)`` (a scaled gradient step).
    """
    B, p, _ = H.shape
    eye = torch.eye(p, dtype=H.dtype, device=H.device)
    scale = torch.diagonal(H, dim1=-2, dim2=-1).mean(dim=-1).clamp_min(1e-300)
    X = rhs / scale[:, None, None]  # fallback
    pending = torch.ones(B, dtype=torch.bool, device=H.device)
    rel = 1e-10
    for _ in range(8):
        L, info = torch.linalg.cholesky_ex(H + (rel * scale)[:, None, None] * eye)
        ok = (info == 0) & pending
        if bool(ok.any()):
            sol = torch.cholesky_solve(rhs, L)
            good = ok & torch.isfinite(sol).flatten(1).all(dim=-1)
            X = torch.where(good[:, None, None], sol, X)
            pending = pending & ~good
        if not bool(pending.any()):
            break
        rel *= 100.0
    return X


def _solve_creps(
    r: torch.Tensor,
    Fw: torch.Tensor,
    eps: float,
    log_eta_min: float,
    tol: float,
    max_iter: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched damped Newton on the whitened C-REPS dual in ``(log eta, xi)``.

    Args:
        r: (B, N) normalised rewards (row max 0, min -1).
        Fw: (N, k) whitened centred features (``Fw^T Fw / N = I``), k >= 1.
        eps: the KL bound.
        log_eta_min: lower bound on ``log eta``.
        tol: gradient tolerance (normalised units).
        max_iter: maximum Newton iterations.

    Returns:
        ``(log_eta (B,), xi (B, k), converged (B,))``.

    Each iteration, per row:

    - The Hessian in ``(eta, xi)`` is PSD (a ``w``-weighted covariance of ``[z, Fw]``
      divided by ``eta``: the dual is jointly convex).
    - *Centring.* ``g`` is a log-sum-exp at temperature ``eta``; Newton steps are
      reliable only within about ``eta`` (in dual units) of ``min_xi g(eta, .)``. If the
      Newton decrement in ``xi`` alone, ``lambda^2 = g_xi^T H_xixi^-1 g_xi``, exceeds
      ``eta / 2``, the step moves ``xi`` only. Otherwise the step is the joint Newton step,
      applied multiplicatively in ``eta`` (``log eta += d_eta / eta``, a descent direction
      in ``(log eta, xi)`` that keeps ``eta > 0``), with ``|d log eta| <= 2``. This is a
      continuation in ``eta``: when the bound is loose and ``eta`` must fall to
      ``eta_min`` (the near-linear-programme regime), ``xi`` follows the central path
      instead of getting stranded far from it at a tiny temperature. A trust region
      ``||d_xi|| <= 1`` (whitened units, i.e. about one reward range) bounds the steps
      that near-singular ``H_xixi`` (weights on fewer than ``k + 1`` samples) produce.
    - Per-row Armijo backtracking; ``eta`` is projected onto ``[eta_min, inf)`` and rows
      at the bound with ``dg/deta > 0`` keep ``eta`` fixed.
    - Singular systems get growing Levenberg damping, then a gradient step.
    """
    B, N = r.shape
    k = Fw.shape[1]
    log_n = math.log(N)
    # KL(w || uniform) <= log N for every w: a larger bound is the same constraint, and
    # keeping eps at most log N keeps the dual's eta * eps term in range
    eps = min(eps, log_n)
    dev, dt = r.device, r.dtype
    FF = (Fw[:, :, None] * Fw[:, None, :]).reshape(N, k * k)
    # Start from the non-contextual solution (xi = 0), but keep eta off the bound so the
    # first Newton steps are well conditioned.
    eps_t = torch.full((B,), eps, dtype=dt, device=dev)
    kl_min, _ = _kl_var(r, torch.full_like(eps_t, math.exp(-log_eta_min)), log_n)
    eps0 = torch.minimum(eps_t, 0.5 * kl_min).clamp_min(1e-3 * eps)
    log_eta, _, _ = _solve_log_eta(r, eps0, log_eta_min, 1e-6, 60)
    xi = torch.zeros(B, k, dtype=dt, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    active = torch.ones(B, dtype=torch.bool, device=dev)
    for _ in range(max_iter):
        idx = active.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        ra, ua, xa = r[idx], log_eta[idx], xi[idx]
        ev = _creps_eval(ra, Fw, FF, ua, xa, eps, log_n, with_hessian=True)
        eta = torch.exp(ua)
        g0, g_eta, g_xi, H = ev["g"], ev["g_eta"], ev["g_xi"], ev["H"]
        at_bound = (ua <= log_eta_min + 1e-12) & (g_eta > 0)
        g_eta_eff = torch.where(at_bound, torch.zeros_like(g_eta), g_eta)
        gnorm = torch.maximum(g_eta_eff.abs(), g_xi.abs().amax(dim=-1))
        # Block elimination of the Newton system: with Hxx = H_xixi, hxe = H_xi,eta,
        #   d_xi = d0 - v d_eta,  d0 = -Hxx^-1 g_xi,  v = Hxx^-1 hxe,
        #   d_eta = -(g_eta + hxe . d0) / s,  s = H_etaeta - hxe . v (Schur complement).
        hee, hxe = H[:, 0, 0], H[:, 1:, 0]
        sol = _damped_solve(H[:, 1:, 1:], torch.stack([-g_xi, hxe], dim=-1))
        d0, v = sol[..., 0], sol[..., 1]
        lam2 = -(g_xi * d0).sum(dim=-1)  # Newton decrement of the xi-subproblem
        schur = hee - (hxe * v).sum(dim=-1)
        numer = g_eta + (hxe * d0).sum(dim=-1)
        # Centred: close enough to min_xi g(eta, .) for a joint step. Where eta barely
        # matters (tiny Schur complement: the weights sit on a vertex of the feature
        # polytope), also require that the xi residual cannot flip the sign of the eta
        # step (|hxe . d0| <= sqrt(hee) lambda must be well below |g_eta|).
        degenerate = schur <= 1e-3 * hee
        clean = lam2 * hee <= (0.1 * g_eta) ** 2
        centred = (lam2 <= 0.5 * eta) & (~degenerate | clean) & ~at_bound
        d_eta = -numer / schur.clamp_min(1e-300)
        d_u = (d_eta / eta).clamp(-2.0, 2.0)
        d_u = torch.where(schur > 1e-14 * hee, d_u, -2.0 * torch.sign(numer))
        d_u = torch.where(centred, d_u, torch.zeros_like(d_u))
        d_xi = d0 - v * (d_u * eta)[:, None]
        # Trust region in whitened units: ||d_xi|| <= 1 moves the baseline by at most
        # about the reward range (near-singular H_xixi gives huge damped steps otherwise).
        cap = (1.0 / torch.linalg.vector_norm(d_xi, dim=-1).clamp_min(1e-300)).clamp(max=1.0)
        d_u, d_xi = d_u * cap, d_xi * cap[:, None]
        g_u = eta * g_eta_eff  # dg/d(log eta)
        slope = g_u * d_u + (g_xi * d_xi).sum(dim=-1)
        # Not a descent direction (round-off in a near-singular system): steepest descent.
        nondesc = ~(torch.isfinite(slope) & (slope < 0))
        if bool(nondesc.any()):
            d_u = torch.where(nondesc, -g_u, d_u)
            d_xi = torch.where(nondesc[:, None], -g_xi, d_xi)
            slope = torch.where(nondesc, -(g_u * g_u + (g_xi * g_xi).sum(dim=-1)), slope)
        # Converged, or a tiny Newton decrement: take the full step and stop.
        final = (gnorm <= tol) | (~nondesc & (-slope <= 1e-20) & (centred | at_bound))
        # Truncate steps that would cross the eta bound.
        cross = (ua + d_u) < log_eta_min
        t = torch.where(cross, (log_eta_min - ua) / torch.where(cross, d_u, -1.0), 1.0)
        t = t.clamp(0.0, 1.0)
        new_u, new_xi = ua.clone(), xa.clone()
        new_u[final] = torch.clamp(ua[final] + t[final] * d_u[final], min=log_eta_min)
        new_xi[final] = xa[final] + t[final, None] * d_xi[final]
        searching = ~final
        for _ls in range(50):
            sidx = searching.nonzero().squeeze(-1)
            if sidx.numel() == 0:
                break
            tu = torch.clamp(ua[sidx] + t[sidx] * d_u[sidx], min=log_eta_min)
            tx = xa[sidx] + t[sidx, None] * d_xi[sidx]
            g_try = _creps_eval(ra[sidx], Fw, FF, tu, tx, eps, log_n, False)["g"]
            gs = g0[sidx]
            ok = torch.isfinite(g_try) & (
                g_try <= gs + 1e-4 * t[sidx] * slope[sidx] + 1e-15 * gs.abs()
            )
            acc = sidx[ok]
            new_u[acc] = tu[ok]
            new_xi[acc] = tx[ok]
            searching[acc] = False
            t[sidx[~ok]] *= 0.5
        stalled = searching  # line search exhausted: no further progress possible
        log_eta[idx] = new_u
        xi[idx] = new_xi
        converged[idx] = final | (stalled & (gnorm <= 1e3 * tol))
        active[idx] = ~(final | stalled)
    return log_eta, xi, converged


def _creps_core(
    rewards: Any,
    features: Any,
    epsilon: Any,
    eta_min: Any,
    tol: Any,
    max_iter: Any,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, bool]:
    R, one_d = _rewards_2d(rewards)
    B, N = R.shape
    F = _features_2d(features, N, R.device)
    eps = check_positive(epsilon, "epsilon")
    eta_min_f = _check_eta_min(eta_min)
    tol_f = check_positive(tol, "tol")
    n_iter = check_int(max_iter, "max_iter", error=ValueRangeError)
    r, span, const = _normalise_rows(R)
    Fw, T = _whiten_features(F)
    kw = Fw.shape[1]
    log_eta = torch.zeros(B, dtype=R.dtype, device=R.device)
    xi = torch.zeros(B, kw, dtype=R.dtype, device=R.device)
    converged = torch.ones(B, dtype=torch.bool, device=R.device)
    live = ~const
    if bool(live.any()):
        r_live = r[live]
        if kw == 0:  # every feature constant: plain REPS
            eps_t = torch.full((r_live.shape[0],), eps, dtype=R.dtype, device=R.device)
            u, _, _ = _solve_log_eta(r_live, eps_t, math.log(eta_min_f), 1e-12, 100)
            log_eta[live] = u
        else:
            u, x, c = _solve_creps(r_live, Fw, eps, math.log(eta_min_f), tol_f, n_iter)
            log_eta[live], xi[live], converged[live] = u, x, c
    y = r - xi @ Fw.T if kw else r
    z = y / torch.exp(log_eta)[:, None]
    z = torch.where(const[:, None], torch.zeros_like(z), z)
    log_w = z - torch.logsumexp(z, dim=-1, keepdim=True)
    eta_raw = torch.where(const, torch.full_like(span, math.inf), torch.exp(log_eta) * span)
    theta = (xi @ T.T) * span[:, None]  # (B, k); zero when every feature is constant
    return log_w, eta_raw, theta, converged, one_d


def creps_log_weights(
    rewards: Any,
    features: Any,
    epsilon: float,
    *,
    return_params: bool = False,
    eta_min: float = DEFAULT_ETA_MIN,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Log of the contextual REPS weights; see :func:`creps_weights` (same arguments).

    Returns ``log w`` (B, N) (exact where ``w`` underflows), and with ``return_params``
    also ``eta`` (B,), ``theta`` (B, k) and ``converged`` (B,) as in
    :func:`creps_weights`.
    """
    log_w, eta, theta, conv, one_d = _creps_core(rewards, features, epsilon, eta_min, tol, max_iter)
    if one_d:
        log_w, eta, theta, conv = log_w[0], eta[0], theta[0], conv[0]
    return (log_w, eta, theta, conv) if return_params else log_w


def creps_weights(
    rewards: Any,
    features: Any,
    epsilon: float,
    *,
    return_params: bool = False,
    eta_min: float = DEFAULT_ETA_MIN,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Contextual REPS (C-REPS) sample weights, batched over rows of rewards.

    Weights ``w_i ∝ exp((R_i - theta^T phi(s_i)) / eta)`` where ``(eta, theta)`` minimise

        g(eta, theta) = eta eps + theta^T phi_hat + eta log((1/N) sum_i exp(delta_i / eta)),
        delta_i = R_i - theta^T phi(s_i),   phi_hat = (1/N) sum_i phi(s_i),

    subject to ``eta >= eta_min * (max R - min R)``. At the optimum the weighted feature
    mean matches the sample mean, ``sum_i w_i phi(s_i) = phi_hat``, and
    ``KL(w || uniform) = eps`` when the bound is active. All rows share the same contexts
    (``features``), as in EPD, where the rows are fantasised reward vectors.

    Solver: batched damped Newton in ``(log eta, theta)`` with a ``(1+k) x (1+k)`` Hessian
    per row (``torch.linalg`` batched Cholesky solves, growing damping where a
    factorisation fails, gradient-descent fallback), per-row Armijo backtracking, started
    from the episodic REPS solution. Rewards are normalised per row and features centred
    and whitened internally; results are mapped back to the caller's units.

    **Constant and redundant features.** A constant column of ``phi`` is redundant: adding
    ``c`` to its coefficient changes ``theta^T phi_hat`` and every ``theta^T phi(s_i)`` by the
    same amount, so ``g`` does not change (the normalisation constraint already fixes it)
    and its Hessian is singular. Such columns, and more generally every linearly
    dependent direction of the centred features, are **dropped automatically** (no error):
    ``theta`` is returned as the minimum-norm solution, zero along the dropped
    directions, and the weights are unaffected. Passing ``phi(s) = [1, s]`` is therefore
    fine. If every column is constant, the result is plain episodic REPS.

    Args:
        rewards: (B, N) or (N,) returns (tensor or array-like).
        features: (N, k) context features ``phi(s_i)`` (or (N,) for k = 1), e.g. the raw
            contexts, or ``[s, upper-triangle of s s^T]`` for a curved baseline.
        epsilon: the KL bound, > 0 (nats).
        return_params: also return ``eta``, ``theta`` and a convergence flag.
        eta_min: lower bound on ``eta`` in units of each row's reward range.
        tol: convergence tolerance on the dual gradient in normalised units,
            ``max(|eps - KL(w||u)|, max_j |(sum_i w_i phi_w(s_i))_j|)`` with ``phi_w`` the
            whitened features.
        max_iter: maximum Newton iterations.

    Returns:
        ``w`` (B, N) or (N,), float64 on the rewards' device, rows summing to 1 (uniform
        for rows of equal rewards). With ``return_params``: ``(w, eta, theta, converged)``
        with ``eta`` (B,) in reward units (``+inf`` for rows of equal rewards), ``theta``
        (B, k) in reward units per feature unit, ``converged`` (B,) bool. Rows hitting
        ``eta_min`` (``epsilon`` too large to be active) are ill-conditioned and may end
        with ``converged = False``; their weights are still valid (non-negative, sum 1).

    Raises:
        ShapeError: wrong ``rewards``/``features`` shapes or mismatched ``N``.
        ValueRangeError: empty or non-finite inputs, ``epsilon``/``eta_min``/``tol`` not
            > 0, ``max_iter`` not an integer >= 1.
    """
    out = creps_log_weights(
        rewards,
        features,
        epsilon,
        return_params=return_params,
        eta_min=eta_min,
        tol=tol,
        max_iter=max_iter,
    )
    if return_params:
        log_w, eta, theta, conv = out
        return torch.exp(log_w), eta, theta, conv
    return torch.exp(out)


def _theta_matrix(theta: Any, B: int, k: int, device: torch.device) -> torch.Tensor:
    t = _as_tensor(theta, "theta", device)
    if t.ndim == 1 and t.shape[0] == k:
        t = t[None, :].expand(B, k)
    if t.ndim != 2 or tuple(t.shape) != (B, k):
        raise ShapeError(f"theta: expected shape ({k},) or ({B}, {k}), got {tuple(t.shape)}")
    _check_finite(t, "theta")
    return t


def creps_dual(eta: Any, theta: Any, rewards: Any, features: Any, epsilon: float) -> torch.Tensor:
    """The C-REPS dual ``g(eta, theta)`` (reference and test helper), evaluated stably.

    Args:
        eta: scalar or (B,) temperatures > 0, reward units.
        theta: (k,) or (B, k) baseline coefficients.
        rewards: (B, N) or (N,) returns.
        features: (N, k) context features.
        epsilon: the KL bound, > 0.

    Returns:
        ``g`` (B,), or 0-d for 1-D ``rewards``; float64.
    """
    R, one_d = _rewards_2d(rewards)
    B, N = R.shape
    F = _features_2d(features, N, R.device)
    eps = check_positive(epsilon, "epsilon")
    e = _eta_vector(eta, B, R.device)
    th = _theta_matrix(theta, B, F.shape[1], R.device)
    delta = R - th @ F.T
    dmax = delta.amax(dim=-1)
    z = (delta - dmax[:, None]) / e[:, None]
    g = e * eps + th @ F.mean(dim=0) + dmax + e * (torch.logsumexp(z, dim=-1) - math.log(N))
    return g[0] if one_d else g


def creps_dual_grad(
    eta: Any, theta: Any, rewards: Any, features: Any, epsilon: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient of :func:`creps_dual`: ``(dg/deta, dg/dtheta)``.

    ``dg/deta = eps - KL(w || uniform)`` and ``dg/dtheta = phi_hat - sum_i w_i phi(s_i)``
    with ``w = softmax(delta / eta)``. Shapes (B,) and (B, k) (0-d and (k,) for 1-D
    ``rewards``).
    """
    R, one_d = _rewards_2d(rewards)
    B, N = R.shape
    F = _features_2d(features, N, R.device)
    eps = check_positive(epsilon, "epsilon")
    e = _eta_vector(eta, B, R.device)
    th = _theta_matrix(theta, B, F.shape[1], R.device)
    delta = R - th @ F.T
    z = (delta - delta.amax(dim=-1, keepdim=True)) / e[:, None]
    log_w = z - torch.logsumexp(z, dim=-1, keepdim=True)
    w = torch.exp(log_w)
    g_eta = eps - ((w * log_w).sum(dim=-1) + math.log(N))
    g_theta = F.mean(dim=0)[None, :] - w @ F
    if one_d:
        return g_eta[0], g_theta[0]
    return g_eta, g_theta
