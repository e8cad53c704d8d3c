"""Hierarchical REPS (HiREPS; Daniel, Neumann & Peters 2012/2016): mixture-of-options search.

The upper-level policy is a mixture of Gaussian options (non-contextual)::

    pi(omega) = sum_o pi(o) N(omega | mu_o, Sigma_o)          (:class:`MixturePolicy`)

and one HiREPS update turns the returns ``R_i`` of ``N`` samples ``omega_i ~ pi`` into
per-sample, per-option weights ``d_io`` (``docs/algorithms.md`` §7)::

    log d_io = (1 + xi / eta) l_io + R_i / eta - const,   l_io = log p~(o | omega_i),

where ``p~`` are the responsibilities of the current mixture (the E-step), ``eta > 0``
is the multiplier of the KL bound ``epsilon`` and ``xi >= 0`` that of the option-overlap
bound ``kappa`` (an upper bound on the expected cross-entropy of the option posterior,
``-sum_io d_io l_io <= kappa``). ``(eta, xi)`` minimise the dual

    g(eta, xi) = eta epsilon + xi kappa + eta [ LSE_io(log u_io) - log N ],
    log u_io   = (1 + xi / eta) l_io + R_i / eta,

which is jointly convex. The M-step fits option ``o`` by weighted maximum likelihood
with weights ``d_.o`` and the gating by ``pi(o) ∝ sum_i d_io``; options that lose
their weight are pruned (:meth:`MixturePolicy.prune`).

The policy update that EPD sees (``policy_update(rewards (B, N)) -> weights (B, N)``,
:class:`HiREPSPolicyUpdate`) is the sample marginal ``w_i = sum_o d_io`` (normalised):
the weight each sample gets in the responsibility-weighted M-step.

Batched solver
--------------
Like :func:`arl_wrappers.policy_search.creps_weights`, the dual is solved for ``B``
reward vectors at once (EPD's fantasised rewards; the responsibilities, hence ``l`` and
``kappa``, are shared by all rows), vectorised over rows:

- rows are normalised to ``r = (R - max R) / (max R - min R)`` (the weights are
  invariant under positive affine maps of ``R``: ``eta`` and ``xi`` scale with the range);
  ``eta`` and ``xi`` are reported in the caller's reward units;
- start: at ``xi = 0`` the dual's ``eta``-problem *is* episodic REPS on the sample
  marginal (``sum_o exp(l_io) = 1``), so ``eta`` starts at the REPS solution
  (:func:`arl_wrappers.policy_search.reps.reps_log_weights`' solver); rows whose
  overlap bound is already satisfied there (``dg/dxi >= 0``) are done, with exactly the
  REPS weights;
- otherwise projected damped Newton in ``(eta, xi)`` with the analytic ``2 x 2``
  Hessian (a ``W``-weighted covariance, PSD), steps capped so that ``eta`` changes by
  at most a factor ``e^2`` and ``|d xi| <= 2 max(xi, eta)``, bounds ``eta >= eta_min``
  and ``0 <= xi <= xi_max`` handled by freezing variables whose gradient points out of
  the box and projecting the step, per-row Armijo backtracking;
- ``xi_max`` (normalised units: reward ranges per nat) makes the problem always
  solvable: when the overlap bound cannot be met within the KL budget, the dual would be
  unbounded; the box turns the bound into an exact penalty ``xi_max * max(0, H - kappa)``.
  Such rows report ``xi = xi_max`` (in reward units ``xi_max * range``).

Only non-contextual HiREPS is implemented (no value baseline ``theta``, no context
gating): the paper's swing-up task has no context.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from arl_wrappers._validation import as_matrix, as_vector, check_int, check_positive
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.policies import GaussianPolicy, _saved_chol
from arl_wrappers.policy_search.reps import (
    DEFAULT_ETA_MIN,
    _as_tensor,
    _check_finite,
    _normalise_rows,
    _rewards_2d,
    _solve_log_eta,
)
from arl_wrappers.policy_search.update import PolicyUpdate

__all__ = [
    "DEFAULT_XI_MAX",
    "LOG_RESP_FLOOR",
    "HiREPSPolicyUpdate",
    "MixturePolicy",
    "hireps_dual",
    "hireps_dual_grad",
    "hireps_log_weights",
    "hireps_weights",
    "option_entropy",
]

DEFAULT_XI_MAX = 100.0
"""Default upper bound on ``xi``, in reward ranges per nat (see the module docstring)."""

LOG_RESP_FLOOR = -1e3
"""Floor on log-responsibilities (avoids ``-inf * 0 = NaN``; ``exp(-1e3) == 0.0``)."""

_TINY = 1e-300


# --------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------


def _log_resp_2d(log_resp: Any, n: int | None, device: torch.device | None) -> torch.Tensor:
    """Validate log-responsibilities (N, O): finite after flooring, rows LSE to ~0."""
    L = _as_tensor(log_resp, "log_resp", device)
    if L.ndim != 2 or L.shape[1] == 0 or (n is not None and L.shape[0] != n):
        want = f"({n}, O)" if n is not None else "(N, O)"
        raise ShapeError(f"log_resp: expected shape {want}, got {tuple(L.shape)}")
    if bool(torch.isnan(L).any()) or bool((math.inf == L).any()):
        raise ValueRangeError("log_resp: expected log-probabilities, got NaN or +inf entries")
    L = L.clamp_min(LOG_RESP_FLOOR)
    lse = torch.logsumexp(L, dim=1)
    if bool((lse.abs() > 1e-6).any()):
        raise ValueRangeError(
            "log_resp: expected log-responsibilities (each row's probabilities summing to 1), "
            f"got a row with log-sum-exp {float(lse.abs().max()):.3g}"
        )
    return L


def option_entropy(log_resp: Any) -> float:
    """Mean entropy of the option posterior, ``H_q = -(1/N) sum_io p~_io l_io`` (nats).

    The reference value of the relative overlap bound, ``kappa = kappa_rel * H_q``
    (``docs/algorithms.md`` §7.4).

    Args:
        log_resp: (N, O) log-responsibilities ``log p~(o | omega_i)``.
    """
    L = _log_resp_2d(log_resp, None, None)
    return float(-(torch.exp(L) * L).sum(dim=1).mean())


# --------------------------------------------------------------------------------------
# dual (reference helpers)
# --------------------------------------------------------------------------------------


def _param_vector(
    value: Any, B: int, device: torch.device, name: str, strict: bool
) -> torch.Tensor:
    t = _as_tensor(value, name, device)
    if t.ndim == 0:
        t = t.expand(B)
    if t.ndim != 1 or t.shape[0] != B:
        raise ShapeError(f"{name}: expected a scalar or shape ({B},), got {tuple(t.shape)}")
    _check_finite(t, name)
    if bool((t <= 0).any()) if strict else bool((t < 0).any()):
        raise ValueRangeError(f"{name}: expected values {'> 0' if strict else '>= 0'}")
    return t


def hireps_dual(
    eta: Any, xi: Any, rewards: Any, log_resp: Any, epsilon: float, kappa: float
) -> torch.Tensor:
    """The HiREPS dual ``g(eta, xi)`` (module docstring), evaluated stably.

    Reference and test helper. Args: ``eta`` (> 0) and ``xi`` (>= 0), scalars or (B,), in
    reward units; ``rewards`` (B, N) or (N,); ``log_resp`` (N, O); ``epsilon`` > 0;
    ``kappa`` >= 0 (nats). Returns ``g`` (B,) (0-d for 1-D rewards), float64.
    """
    R, one_d = _rewards_2d(rewards)
    B, N = R.shape
    L = _log_resp_2d(log_resp, N, R.device)
    eps = check_positive(epsilon, "epsilon")
    kap = check_positive(kappa, "kappa", strict=False)
    e = _param_vector(eta, B, R.device, "eta", True)
    x = _param_vector(xi, B, R.device, "xi", False)
    logu = (1.0 + x / e)[:, None, None] * L[None] + (R / e[:, None])[:, :, None]
    lse = torch.logsumexp(logu.reshape(B, -1), dim=1)
    g = e * eps + x * kap + e * (lse - math.log(N))
    return g[0] if one_d else g


def hireps_dual_grad(
    eta: Any, xi: Any, rewards: Any, log_resp: Any, epsilon: float, kappa: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient of :func:`hireps_dual`: ``(dg/deta, dg/dxi)``, each (B,) (0-d for 1-D).

    ``dg/deta = eps + LSE(log u) - log N - sum W (xi l + R) / eta`` and
    ``dg/dxi = kappa + sum W l`` with ``W = softmax(log u)`` over all ``(i, o)``.
    """
    R, one_d = _rewards_2d(rewards)
    B, N = R.shape
    L = _log_resp_2d(log_resp, N, R.device)
    eps = check_positive(epsilon, "epsilon")
    kap = check_positive(kappa, "kappa", strict=False)
    e = _param_vector(eta, B, R.device, "eta", True)
    x = _param_vector(xi, B, R.device, "xi", False)
    a = x[:, None, None] * L[None] + R[:, :, None]
    logu = (L[None] + a / e[:, None, None]).reshape(B, -1)
    lse = torch.logsumexp(logu, dim=1)
    W = torch.exp(logu - lse[:, None])
    g_eta = eps + lse - math.log(N) - (W * a.reshape(B, -1)).sum(dim=1) / e
    g_xi = kap + (W * L.reshape(1, -1)).sum(dim=1)
    return (g_eta[0], g_xi[0]) if one_d else (g_eta, g_xi)


# --------------------------------------------------------------------------------------
# batched solver
# --------------------------------------------------------------------------------------


class _Resp:
    """Log-responsibilities ``l`` (N, O) split as ``l = lmax + ls`` (``lmax`` (N,), ``ls <= 0``)."""

    def __init__(self, L: torch.Tensor) -> None:
        self.L = L
        self.lmax = L.amax(dim=1)
        self.ls = L - self.lmax[:, None]


def _eval(
    r: torch.Tensor,
    resp: _Resp,
    log_eta: torch.Tensor,
    xi: torch.Tensor,
    eps: float,
    kappa: float,
    log_n: float,
    with_hessian: bool,
) -> dict[str, torch.Tensor]:
    """Dual value (and gradient, Hessian in ``(eta, xi)``) of the normalised problem.

    Shapes: r (B, N), log_eta (B,), xi (B,). With ``a = xi l + r``,
    ``log u = l + a / eta`` and ``W = softmax(log u)`` over all ``(i, o)``::

        H = [[Var_W(a) / eta^3,       -Cov_W(a, l) / eta^2],
             [-Cov_W(a, l) / eta^2,    Var_W(l) / eta     ]].

    Computed factorised over options: ``log u_io = c l_io + r_i / eta`` with
    ``c = 1 + xi / eta``, so ``W_io = p_i q_io`` with the sample marginal ``p`` and the
    within-sample option posterior ``q_io ∝ exp(c l_io)``; the ``W``-moments follow from
    the per-sample moments of ``l`` under ``q`` (law of total variance). Only three
    passes (seven with the Hessian) over a (B, N, O) array.
    """
    eta = torch.exp(log_eta)
    c = 1.0 + xi / eta
    e = torch.mul(c[:, None, None], resp.ls[None])  # (B, N, O), <= 0
    e.exp_()
    s = e.sum(dim=2)  # (B, N) in [1, O]
    log_U = r / eta[:, None] + c[:, None] * resp.lmax[None, :] + torch.log(s)
    lse = torch.logsumexp(log_U, dim=1)
    g = eta * eps + xi * kappa + eta * (lse - log_n)
    out = {"g": g}
    if not with_hessian:
        return out
    p = torch.exp(log_U - lse[:, None])  # (B, N)
    e.mul_(resp.ls[None])
    q1 = e.sum(dim=2) / s  # E_q[ls]
    e.mul_(resp.ls[None])
    q2 = e.sum(dim=2) / s  # E_q[ls^2]
    m1 = resp.lmax[None, :] + q1  # E_q[l] per sample
    v = (q2 - q1 * q1).clamp_min(0.0)  # Var_q[l] per sample
    A = xi[:, None] * m1 + r  # E_q[a] per sample
    El = (p * m1).sum(dim=1)
    Ea = (p * A).sum(dim=1)
    Ev = (p * v).sum(dim=1)
    Ac = A - Ea[:, None]
    mc = m1 - El[:, None]
    var_a = (p * Ac * Ac).sum(dim=1) + xi * xi * Ev
    cov_al = (p * Ac * mc).sum(dim=1) + xi * Ev
    var_l = (p * mc * mc).sum(dim=1) + Ev
    out["g_eta"] = eps + lse - log_n - Ea / eta
    out["g_xi"] = kappa + El
    out["h_ee"] = var_a / eta**3
    out["h_ex"] = -cov_al / eta**2
    out["h_xx"] = var_l / eta
    return out


def _newton_direction(
    ev: dict[str, torch.Tensor], free_e: torch.Tensor, free_x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Newton direction ``(d_eta, d_xi)`` on the free variables (frozen ones get 0).

    The 2 x 2 system is solved in diagonally scaled form with a small Levenberg damping;
    zero curvature along a free variable falls back to a scaled gradient step.
    """
    g_e, g_x = ev["g_eta"], ev["g_xi"]
    h_ee, h_ex, h_xx = ev["h_ee"], ev["h_ex"], ev["h_xx"]
    se = torch.sqrt(h_ee.clamp_min(_TINY))
    sx = torch.sqrt(h_xx.clamp_min(_TINY))
    rho = (h_ex / (se * sx)).clamp(-1.0, 1.0)
    ge, gx = g_e / se, g_x / sx
    lam = 1e-10
    both = free_e & free_x
    rho_b = torch.where(both, rho, torch.zeros_like(rho))
    det = (1.0 + lam) ** 2 - rho_b * rho_b
    det = det.clamp_min(1e-12)
    de = -((1.0 + lam) * ge - rho_b * gx) / det
    dx = -((1.0 + lam) * gx - rho_b * ge) / det
    d_eta = torch.where(free_e, de / se, torch.zeros_like(de))
    d_xi = torch.where(free_x, dx / sx, torch.zeros_like(dx))
    return d_eta, d_xi


def _solve_hireps(
    r: torch.Tensor,
    L: torch.Tensor,
    eps: float,
    kappa: float,
    log_eta_min: float,
    xi_max: float,
    tol: float,
    max_iter: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Minimise the normalised dual per row; return ``(log_eta, xi, converged)`` (B,).

    ``r`` (B, N) normalised rewards (row max 0; all-zero rows allowed), ``L`` (N, O).
    """
    B, N = r.shape
    log_n = math.log(N)
    dev, dt = r.device, r.dtype
    resp = _Resp(L)
    # Start: the episodic REPS solution (xi = 0) on the sample marginal.
    log_eta = torch.zeros(B, dtype=dt, device=dev)
    live = r.amin(dim=1) < 0
    if bool(live.any()):
        eps_t = torch.full((int(live.sum()),), eps, dtype=dt, device=dev)
        u, _, _ = _solve_log_eta(r[live], eps_t, log_eta_min, 1e-12, 100)
        log_eta[live] = u
    xi = torch.zeros(B, dtype=dt, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    active = torch.ones(B, dtype=torch.bool, device=dev)
    prev_gnorm = torch.full((B,), math.inf, dtype=dt, device=dev)
    eta_min = math.exp(log_eta_min)
    for _ in range(max_iter):
        idx = active.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        ra, ua, xa = r[idx], log_eta[idx], xi[idx]
        ev = _eval(ra, resp, ua, xa, eps, kappa, log_n, with_hessian=True)
        eta = torch.exp(ua)
        g_e, g_x = ev["g_eta"], ev["g_xi"]
        # epsilon-active sets (Bertsekas' projected Newton): a variable within delta of
        # a bound, with its gradient pointing out of the box, is frozen.
        w_u = ua - (ua - eta * g_e).clamp_min(log_eta_min)
        w_x = xa - (xa - g_x).clamp(0.0, xi_max)
        delta = torch.minimum(torch.sqrt(w_u * w_u + w_x * w_x), torch.full_like(ua, 1e-3))
        at_lo_e = (ua <= log_eta_min + delta) & (g_e > 0)
        at_lo_x = (xa <= delta) & (g_x > 0)
        at_hi_x = (xa >= xi_max - delta) & (g_x < 0)
        free_e = ~at_lo_e
        free_x = ~(at_lo_x | at_hi_x)
        pg_e = torch.where(free_e, g_e, torch.zeros_like(g_e))
        pg_x = torch.where(free_x, g_x, torch.zeros_like(g_x))
        gnorm = torch.maximum(pg_e.abs(), pg_x.abs())
        done = gnorm <= tol
        d_eta, d_xi = _newton_direction(ev, free_e, free_x)
        # Steps are taken in (eta, xi) itself, not in log eta: along rays (eta, xi) -> t (eta,
        # xi) the dual is nearly linear when the rewards barely matter (the infeasible
        # regime), and only additive steps follow such a valley. Common cap: eta changes
        # by at most a factor e^2 per step, |d xi| <= 2 max(xi, eta).
        cap_e = torch.where(d_eta < 0, (1.0 - math.exp(-2.0)) * eta, (math.exp(2.0) - 1.0) * eta)
        cap_e = cap_e / d_eta.abs().clamp_min(_TINY)
        cap_x = 2.0 * torch.maximum(xa, eta) / d_xi.abs().clamp_min(_TINY)
        cap = torch.minimum(torch.minimum(cap_e, cap_x), torch.ones_like(cap_e))
        d_eta, d_xi = d_eta * cap, d_xi * cap
        slope = pg_e * d_eta + pg_x * d_xi
        nondesc = ~(torch.isfinite(slope) & (slope < 0))
        if bool(nondesc.any()):
            # Projected steepest descent, scaled by the curvature, capped like the Newton step.
            sd_e = -pg_e / ev["h_ee"].clamp_min(_TINY)
            sd_x = -pg_x / ev["h_xx"].clamp_min(_TINY)
            c2 = torch.minimum(
                (1.0 - math.exp(-2.0)) * eta / sd_e.abs().clamp_min(_TINY),
                2.0 * torch.maximum(xa, eta) / sd_x.abs().clamp_min(_TINY),
            ).clamp(max=1.0)
            d_eta = torch.where(nondesc, sd_e * c2, d_eta)
            d_xi = torch.where(nondesc, sd_x * c2, d_xi)
        new_u, new_x = ua.clone(), xa.clone()
        t = torch.ones_like(ua)
        # Close to the optimum the decrease of g drops below its rounding error: take the
        # full Newton step there (quadratic convergence) instead of a line search.
        final = ~done & ~nondesc & (gnorm <= 1e-7)
        new_u[final] = torch.log(eta[final] + d_eta[final]).clamp_min(log_eta_min)
        new_x[final] = (xa[final] + d_xi[final]).clamp(0.0, xi_max)
        searching = ~done & ~final
        g0 = ev["g"]
        for _ls in range(60):
            sidx = searching.nonzero().squeeze(-1)
            if sidx.numel() == 0:
                break
            te = (eta[sidx] + t[sidx] * d_eta[sidx]).clamp_min(eta_min)
            tx = (xa[sidx] + t[sidx] * d_xi[sidx]).clamp(0.0, xi_max)
            tu = torch.log(te)
            g_try = _eval(ra[sidx], resp, tu, tx, eps, kappa, log_n, with_hessian=False)["g"]
            lin = pg_e[sidx] * (te - eta[sidx]) + pg_x[sidx] * (tx - xa[sidx])
            gs = g0[sidx]
            ok = torch.isfinite(g_try) & (g_try <= gs + 1e-4 * lin + 1e-15 * gs.abs())
            acc = sidx[ok]
            new_u[acc], new_x[acc] = tu[ok], tx[ok]
            searching[acc] = False
            t[sidx[~ok]] *= 0.5
        # Stalled: the line search failed, or full steps no longer reduce the gradient
        # (its own rounding level is reached).
        stalled = searching | (final & (gnorm >= 0.5 * prev_gnorm[idx]))
        prev_gnorm[idx] = gnorm
        log_eta[idx], xi[idx] = new_u, new_x
        converged[idx] = done | (stalled & (gnorm <= 1e3 * tol))
        active[idx] = ~(done | stalled)
    return log_eta, xi, converged


def _hireps_core(
    rewards: Any,
    log_resp: Any,
    epsilon: Any,
    kappa: Any,
    eta_min: Any,
    xi_max: Any,
    tol: Any,
    max_iter: Any,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, bool]:
    """Return joint log-weights (B, N, O), eta, xi (reward units), converged, one_d."""
    R, one_d = _rewards_2d(rewards)
    B, N = R.shape
    L = _log_resp_2d(log_resp, N, R.device)
    eps = check_positive(epsilon, "epsilon")
    kap = check_positive(kappa, "kappa", strict=False)
    eta_min_f = check_positive(eta_min, "eta_min")
    xi_max_f = check_positive(xi_max, "xi_max")
    tol_f = check_positive(tol, "tol")
    n_iter = check_int(max_iter, "max_iter", error=ValueRangeError)
    r, span, const = _normalise_rows(R)
    log_eta, xi, conv = _solve_hireps(r, L, eps, kap, math.log(eta_min_f), xi_max_f, tol_f, n_iter)
    eta = torch.exp(log_eta)
    logu = (1.0 + xi / eta)[:, None, None] * L[None] + (r / eta[:, None])[:, :, None]
    flat = logu.reshape(B, -1)
    log_d = (flat - torch.logsumexp(flat, dim=1, keepdim=True)).reshape(B, N, -1)
    scale = torch.where(const, torch.ones_like(span), span)
    return log_d, eta * scale, xi * scale, conv, one_d


def hireps_log_weights(
    rewards: Any,
    log_resp: Any,
    epsilon: float,
    kappa: float,
    *,
    joint: bool = False,
    return_params: bool = False,
    eta_min: float = DEFAULT_ETA_MIN,
    xi_max: float = DEFAULT_XI_MAX,
    tol: float = 1e-11,
    max_iter: int = 100,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Log of the HiREPS weights, batched over rows of rewards; see :func:`hireps_weights`.

    Returns ``log w`` (B, N) (the sample marginal, log-sum-exp over options), or with
    ``joint=True`` the joint ``log d`` (B, N, O) normalised over all ``(i, o)``; with
    ``return_params`` also ``(eta, xi, converged)``, each (B,).
    """
    log_d, eta, xi, conv, one_d = _hireps_core(
        rewards, log_resp, epsilon, kappa, eta_min, xi_max, tol, max_iter
    )
    out = log_d if joint else torch.logsumexp(log_d, dim=2)
    if one_d:
        out, eta, xi, conv = out[0], eta[0], xi[0], conv[0]
    return (out, eta, xi, conv) if return_params else out


def hireps_weights(
    rewards: Any,
    log_resp: Any,
    epsilon: float,
    kappa: float,
    *,
    joint: bool = False,
    return_params: bool = False,
    eta_min: float = DEFAULT_ETA_MIN,
    xi_max: float = DEFAULT_XI_MAX,
    tol: float = 1e-11,
    max_iter: int = 100,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """HiREPS sample weights (or joint sample-option weights), batched over reward rows.

    Solves the dual of the module docstring for every row of ``rewards``, all rows
    sharing the responsibilities ``log_resp`` and the bounds, and returns
    ``d_io ∝ exp((1 + xi/eta) l_io + R_i/eta)`` normalised over all ``(i, o)``.

    Args:
        rewards: (B, N) or (N,) returns (tensor or array-like).
        log_resp: (N, O) log-responsibilities ``log p~(o | omega_i)`` of the current
            mixture (:meth:`MixturePolicy.log_responsibilities`); floored at
            ``LOG_RESP_FLOOR``; each row's probabilities must sum to 1.
        epsilon: KL bound (nats), > 0.
        kappa: overlap bound (nats), >= 0, e.g. ``kappa_rel * option_entropy(log_resp)``.
        joint: return the (B, N, O) joint weights instead of the (B, N) sample marginal.
        return_params: also return ``eta`` (B,) and ``xi`` (B,) in reward units (for rows
            of equal rewards: in units of 1) and ``converged`` (B,) bool.
        eta_min: lower bound on ``eta`` in units of each row's reward range.
        xi_max: upper bound on ``xi`` in reward ranges per nat (exact-penalty box).
        tol: tolerance on the projected dual gradient (nats).
        max_iter: maximum Newton iterations.

    Returns:
        ``w`` (B, N) (rows sum to 1) or ``d`` (B, N, O) (each row's entries sum to 1),
        float64 on the rewards' device; 1-D rewards drop the leading axis.

    Raises:
        ShapeError: mismatched shapes.
        ValueRangeError: non-finite inputs, responsibilities that do not sum to 1, or
            out-of-range scalars.
    """
    out = hireps_log_weights(
        rewards,
        log_resp,
        epsilon,
        kappa,
        joint=joint,
        return_params=return_params,
        eta_min=eta_min,
        xi_max=xi_max,
        tol=tol,
        max_iter=max_iter,
    )
    if return_params:
        lw, eta, xi, conv = out
        return torch.exp(lw), eta, xi, conv
    return torch.exp(out)


class HiREPSPolicyUpdate(PolicyUpdate):
    """The exact HiREPS policy update of one iteration's samples, batched over rewards.

    A :class:`~arl_wrappers.policy_search.update.PolicyUpdate`:
    ``__call__(rewards (B, N)) -> (B, N)`` sample weights ``sum_o d_io`` (what EPD
    compares), ``log_weights`` the same in log space (EPD's divergences take the
    default :meth:`~arl_wrappers.policy_search.update.PolicyUpdate.rank_one_kl`
    through it), :meth:`solve` the joint weights
    and multipliers that the M-step uses. The :class:`~arl_wrappers.policy_search.agents.HiREPS`
    agent builds one per iteration and updates its policy through :meth:`solve`.

    Args:
        log_resp: (N, O) log-responsibilities of the iteration's samples.
        epsilon: KL bound (nats).
        kappa: overlap bound (nats), absolute.
        eta_min, xi_max, tol, max_iter: solver options of :func:`hireps_weights`.
    """

    def __init__(
        self,
        log_resp: Any,
        epsilon: float,
        kappa: float,
        *,
        eta_min: float = DEFAULT_ETA_MIN,
        xi_max: float = DEFAULT_XI_MAX,
        tol: float = 1e-11,
        max_iter: int = 100,
    ) -> None:
        self.log_resp = _log_resp_2d(log_resp, None, None)
        self.epsilon = check_positive(epsilon, "epsilon")
        self.kappa = check_positive(kappa, "kappa", strict=False)
        self.eta_min = check_positive(eta_min, "eta_min")
        self.xi_max = check_positive(xi_max, "xi_max")
        self.tol = check_positive(tol, "tol")
        self.max_iter = check_int(max_iter, "max_iter", error=ValueRangeError)

    @property
    def n_samples(self) -> int:
        """N, the number of samples the update weighs."""
        return int(self.log_resp.shape[0])

    def _kwargs(self) -> dict[str, Any]:
        return {
            "eta_min": self.eta_min,
            "xi_max": self.xi_max,
            "tol": self.tol,
            "max_iter": self.max_iter,
        }

    def _check(self, rewards: Any) -> Any:
        shape = tuple(getattr(rewards, "shape", np.shape(rewards)))
        if not shape or shape[-1] != self.n_samples:
            raise ShapeError(f"rewards: expected shape (B, {self.n_samples}), got {shape}")
        return rewards

    def log_weights(self, rewards: Any) -> torch.Tensor:
        """``(B, N)`` log sample weights (``(N,)`` for 1-D rewards)."""
        L = self.log_resp.to(rewards.device) if isinstance(rewards, torch.Tensor) else None
        return hireps_log_weights(  # type: ignore[return-value]
            self._check(rewards),
            self.log_resp if L is None else L,
            self.epsilon,
            self.kappa,
            **self._kwargs(),
        )

    def __call__(self, rewards: Any) -> torch.Tensor:
        """``(B, N)`` sample weights, rows summing to 1."""
        return self.log_weights(rewards).exp()

    def solve(self, rewards: Any) -> dict[str, Any]:
        """Full solution for rewards (N,) (or (B, N)).

        Returns a dict with ``joint`` (N, O) (or (B, N, O)) weights ``d`` summing to 1,
        ``weights`` (N,) their sample marginal (equal to ``self(rewards)``), ``eta``,
        ``xi`` (reward units) and ``converged``.
        """
        log_d, eta, xi, conv = hireps_log_weights(
            self._check(rewards),
            self.log_resp,
            self.epsilon,
            self.kappa,
            joint=True,
            return_params=True,
            **self._kwargs(),
        )
        return {
            "joint": torch.exp(log_d),
            "weights": torch.exp(torch.logsumexp(log_d, dim=-1)),
            "eta": eta,
            "xi": xi,
            "converged": conv,
        }

    def __repr__(self) -> str:
        return (
            f"HiREPSPolicyUpdate(n_samples={self.n_samples}, n_options={self.log_resp.shape[1]}, "
            f"epsilon={self.epsilon}, kappa={self.kappa:.4g})"
        )


# --------------------------------------------------------------------------------------
# the mixture-of-options policy
# --------------------------------------------------------------------------------------


class MixturePolicy:
    """Mixture of Gaussian options ``pi(omega) = sum_o pi(o) N(omega | mu_o, Sigma_o)``.

    Each option is a :class:`~arl_wrappers.policy_search.GaussianPolicy` (fitted by its
    weighted ML update); the gating ``pi(o)`` is a categorical distribution.

    Args:
        means: (O, d) option means.
        covs: (O, d, d) option covariances, or one (d, d) shared by all options.
        gating: (O,) option probabilities (non-negative, normalised internally);
            default uniform.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> pol = MixturePolicy.from_prior(np.zeros(2), np.eye(2), n_options=5, rng=rng)
        >>> omega = pol.sample(50, rng)
        >>> pol.log_responsibilities(omega).shape
        (50, 5)
    """

    def __init__(self, means: Any, covs: Any, gating: Any | None = None) -> None:
        mu = as_matrix(means, "means")
        n_opt, d = mu.shape
        C = np.asarray(covs.detach().cpu() if isinstance(covs, torch.Tensor) else covs, float)
        if C.ndim == 2:
            C = np.broadcast_to(C, (n_opt, *C.shape))
        if C.shape != (n_opt, d, d):
            raise ShapeError(
                f"covs: expected shape ({n_opt}, {d}, {d}) or ({d}, {d}), got {C.shape}"
            )
        options = []
        for o in range(n_opt):
            try:
                options.append(GaussianPolicy(mu[o], C[o]))
            except (ShapeError, ValueRangeError) as exc:
                raise type(exc)(f"covs: option {o}: {exc}") from None
        self.options: list[GaussianPolicy] = options
        self._gating = self._check_gating(gating, n_opt)
        self.last_fit: dict[str, Any] | None = None

    @staticmethod
    def _check_gating(gating: Any, n_opt: int) -> np.ndarray:
        if gating is None:
            return np.full(n_opt, 1.0 / n_opt)
        p = as_vector(gating, "gating", length=n_opt)
        if np.any(p < 0) or not p.sum() > 0:
            raise ValueRangeError("gating: expected non-negative values with a positive sum")
        return p / p.sum()

    @classmethod
    def from_prior(
        cls,
        mean: Any,
        cov: Any,
        n_options: int,
        rng: np.random.Generator,
        option_cov_scale: float = 0.25,
    ) -> MixturePolicy:
        """Options spread over a broad prior ``N(mean, cov)`` (``docs/algorithms.md`` §7.7).

        Means are drawn from the prior, every option gets ``option_cov_scale * cov``
        (``< 1`` so that the options tile the prior), the gating is uniform.

        Args:
            mean: (d,) prior mean.
            cov: (d, d) prior covariance.
            n_options: O >= 1.
            rng: NumPy Generator for the means.
            option_cov_scale: c > 0, the option covariance relative to the prior.
        """
        n_options = check_int(n_options, "n_options", error=ValueRangeError)
        c = check_positive(option_cov_scale, "option_cov_scale")
        prior = GaussianPolicy(mean, cov)
        means = prior.sample(int(n_options), rng)
        return cls(means, c * prior.cov)

    # ---------------------------------------------------------------- properties
    @property
    def n_options(self) -> int:
        """Number of options O."""
        return len(self.options)

    @property
    def dim(self) -> int:
        """Number of parameters d."""
        return self.options[0].dim

    @property
    def gating(self) -> np.ndarray:
        """(O,) option probabilities ``pi(o)`` (a copy)."""
        return self._gating.copy()

    @property
    def means(self) -> np.ndarray:
        """(O, d) option means."""
        return np.stack([opt.mean for opt in self.options])

    @property
    def covs(self) -> np.ndarray:
        """(O, d, d) option covariances."""
        return np.stack([opt.cov for opt in self.options])

    def __repr__(self) -> str:
        return f"MixturePolicy(n_options={self.n_options}, dim={self.dim})"

    # ---------------------------------------------------------------- distribution
    def sample(
        self, n: int, rng: np.random.Generator, *, return_options: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Draw ``n`` samples (n, d): ``o ~ pi(o)``, then ``omega ~ N(mu_o, Sigma_o)``.

        With ``return_options`` also the (n,) option indices drawn.
        """
        n = check_int(n, "n", 0, error=ValueRangeError)
        if not isinstance(rng, np.random.Generator):
            raise ConfigurationError(
                f"rng: expected a numpy.random.Generator, got {type(rng).__name__}"
            )
        idx = rng.choice(self.n_options, size=int(n), p=self._gating)
        z = rng.standard_normal((int(n), self.dim))
        out = np.empty((int(n), self.dim))
        for o in np.unique(idx):
            rows = idx == o
            opt = self.options[o]
            out[rows] = opt._mean[None, :] + z[rows] @ opt._chol.T
        return (out, idx) if return_options else out

    def log_joint(self, omega: Any) -> np.ndarray:
        """``log pi(o) + log N(omega_i | mu_o, Sigma_o)``, (n, O) (``-inf`` where pi(o) = 0)."""
        x = as_matrix(omega, "omega", dim=self.dim)
        with np.errstate(divide="ignore"):
            log_g = np.log(self._gating)
        return np.stack([opt.log_prob(x) for opt in self.options], axis=1) + log_g[None, :]

    def log_prob(self, omega: Any) -> np.ndarray:
        """Mixture log-density of ``omega`` (n, d): (n,)."""
        lj = self.log_joint(omega)
        m = lj.max(axis=1, keepdims=True)
        return (m + np.log(np.exp(lj - m).sum(axis=1, keepdims=True)))[:, 0]

    def log_responsibilities(self, omega: Any, floor: float = LOG_RESP_FLOOR) -> np.ndarray:
        """E-step: ``log p~(o | omega_i)`` (n, O), floored at ``floor`` (rows LSE to 0)."""
        lj = self.log_joint(omega)
        lr = lj - self.log_prob(omega)[:, None]
        return np.maximum(lr, floor)

    def most_probable_option(self) -> int:
        """Index of the option with the largest gating probability."""
        return int(np.argmax(self._gating))

    def mode_mean(self) -> np.ndarray:
        """(d,) mean of the most probable option."""
        return self.options[self.most_probable_option()].mean

    def kl_mc(self, other: MixturePolicy, n: int = 1024, seed: int = 0) -> float:
        """Monte Carlo estimate of ``KL(self || other)`` in nats from ``n`` samples of self.

        Deterministic for a given ``seed`` (its own generator; no side effects).
        """
        if not isinstance(other, MixturePolicy) or other.dim != self.dim:
            raise ConfigurationError("other: expected a MixturePolicy of the same dimension")
        x = self.sample(n, np.random.default_rng(seed))
        return float(np.mean(self.log_prob(x) - other.log_prob(x)))

    # ---------------------------------------------------------------- fitting
    def fit(
        self,
        omega: Any,
        weights: Any,
        *,
        unbiased: bool = True,
        ridge: float = 1e-8,
        min_ess: float | None = None,
    ) -> MixturePolicy:
        """M-step from samples and joint weights ``d_io``, in place.

        Option ``o`` gets the weighted ML update of :meth:`GaussianPolicy.fit` with
        weights ``d_.o`` (options with zero total weight are left unchanged); the gating
        becomes ``pi(o) = sum_i d_io / sum_io d_io``.

        Args:
            omega: (n, d) samples.
            weights: (n, O) non-negative joint weights (any scale).
            unbiased, ridge: covariance options of :meth:`GaussianPolicy.fit`.
            min_ess: keep an option's covariance when its effective sample size
                ``(sum_i d_io)^2 / sum_i d_io^2`` is below this; default ``d + 2``.

        Returns:
            ``self``; ``last_fit`` holds per-option ``n_eff`` (O,) and ``mass`` (O,).
        """
        x = as_matrix(omega, "omega", dim=self.dim)
        n = x.shape[0]
        D = np.asarray(
            weights.detach().cpu().numpy() if isinstance(weights, torch.Tensor) else weights,
            dtype=np.float64,
        )
        if D.shape != (n, self.n_options):
            raise ShapeError(f"weights: expected shape ({n}, {self.n_options}), got {D.shape}")
        if not np.all(np.isfinite(D)) or np.any(D < 0):
            raise ValueRangeError("weights: expected finite non-negative values")
        total = float(D.sum())
        if not total > 0:
            raise ValueRangeError("weights: expected a positive sum, got all zeros")
        D = D / total
        mass = D.sum(axis=0)
        sq = (D * D).sum(axis=0)
        n_eff = np.where(mass > 0, mass * mass / np.maximum(sq, _TINY), 0.0)
        ess_min = float(self.dim + 2) if min_ess is None else float(min_ess)
        for o, opt in enumerate(self.options):
            if mass[o] > 0:
                opt.fit(x, D[:, o], unbiased=unbiased, ridge=ridge, min_ess=ess_min)
        self._gating = mass / mass.sum()
        self.last_fit = {"n_eff": n_eff, "mass": mass}
        return self

    def prune(self, p_min: float = 1e-3, min_ess: float | None = None) -> np.ndarray:
        """Delete options with ``pi(o) < p_min`` or (after a fit) ``n_eff,o < min_ess``.

        The most probable option is always kept; the gating is renormalised.

        Args:
            p_min: minimum gating probability, >= 0.
            min_ess: minimum effective sample size of the last :meth:`fit` (None: no
                such criterion).

        Returns:
            (O_kept,) indices of the kept options in the old numbering.
        """
        p = check_positive(p_min, "p_min", strict=False)
        keep = self._gating >= p
        if min_ess is not None:
            m = check_positive(min_ess, "min_ess", strict=False)
            if self.last_fit is None:
                raise ConfigurationError("min_ess: needs a previous fit (its n_eff)")
            keep &= np.asarray(self.last_fit["n_eff"]) >= m
        keep[self.most_probable_option()] = True
        kept = np.flatnonzero(keep)
        self.options = [self.options[o] for o in kept]
        g = self._gating[kept]
        self._gating = g / g.sum()
        if self.last_fit is not None:
            self.last_fit = {k: np.asarray(v)[kept] for k, v in self.last_fit.items()}
        return kept

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """``{"kind": "MixturePolicy", "means": (O, d), "covs": (O, d, d), "chols": (O, d,
        d), "gating": (O,)}`` (``chols``: the options' factors, so that a loaded mixture
        is this one bit for bit)."""
        return {
            "kind": "MixturePolicy",
            "means": self.means,
            "covs": self.covs,
            "chols": np.stack([opt.chol for opt in self.options]),
            "gating": self.gating,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> MixturePolicy:
        """Rebuild a mixture from :meth:`state_dict` output (arrays or nested lists)."""
        if not isinstance(state, dict):
            raise ConfigurationError(f"state: expected a dict, got {type(state).__name__}")
        if state.get("kind", "MixturePolicy") != "MixturePolicy":
            raise ConfigurationError(
                f"state: expected kind 'MixturePolicy', got {state.get('kind')!r}"
            )
        missing = [k for k in ("means", "covs", "gating") if k not in state]
        if missing:
            raise ConfigurationError(f"state: missing keys {missing}")
        new = cls(state["means"], state["covs"], state["gating"])
        if "chols" in state:  # (older files: each option's factor anew from its cov)
            chols = np.asarray(state["chols"], dtype=np.float64)
            if chols.shape != (len(new.options), new.dim, new.dim):
                raise ConfigurationError(
                    f"state['chols']: expected shape {(len(new.options), new.dim, new.dim)}, "
                    f"got {chols.shape}"
                )
            for opt, chol in zip(new.options, chols, strict=True):
                opt._chol = _saved_chol({"chols": chol}, "chols", opt._chol)
        return new

    def copy(self) -> MixturePolicy:
        """An independent copy."""
        new = MixturePolicy.__new__(MixturePolicy)
        new.options = [opt.copy() for opt in self.options]
        new._gating = self._gating.copy()
        new.last_fit = (
            None if self.last_fit is None else {k: np.array(v) for k, v in self.last_fit.items()}
        )
        return new
