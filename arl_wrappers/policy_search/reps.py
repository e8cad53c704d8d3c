"""Episodic REPS sample weights, solved batched over rows (torch, float64).

``gamma_i = exp(R_i / eta*) / sum_k exp(R_k / eta*)`` with ``eta*`` minimising the REPS
dual, for many reward vectors at once (EPD's fantasies); C-REPS is in :mod:`.creps`.

Rationale and details: docs/algorithms.md §5 (dual, limits, batched solver and why it
is hand-written) and §6.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from arl_wrappers._validation import _check_kind, check_int, check_positive
from arl_wrappers.errors import ShapeError, ValueRangeError

__all__ = [
    "DEFAULT_ETA_MIN",
    "reps_dual",
    "reps_dual_grad",
    "reps_log_weights",
    "reps_weights",
]

DEFAULT_ETA_MIN = 1e-8
"""Default lower bound on the temperature, in units of the row's reward range."""

_TINY = 1e-300

# --------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------


def _as_tensor(value: Any, name: str, device: torch.device | None = None) -> torch.Tensor:
    """Return ``value`` as a float64 tensor (on ``device``, else where it already is)."""
    if isinstance(value, torch.Tensor):
        if torch.is_complex(value):
            raise ValueRangeError(f"{name}: expected real numbers, got a complex tensor")
        out = value.detach().to(dtype=torch.float64)
    else:
        _check_kind(value, name)  # strings, complex numbers, None: not numbers here
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueRangeError(f"{name}: expected numbers, got {type(value).__name__}") from exc
        out = torch.from_numpy(arr.copy())
    if device is not None:
        out = out.to(device)
    return out


def _check_finite(t: torch.Tensor, name: str) -> None:
    # max/min reductions propagate NaN and reach +-inf: two cheap passes instead of an
    # elementwise isfinite mask (several times slower on large tensors).
    if t.numel() == 0 or bool(torch.isfinite(t.amax()) & torch.isfinite(t.amin())):
        return
    finite = torch.isfinite(t)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise ValueRangeError(f"{name}: expected finite values, got {bad} NaN/inf entries")


def _refuse_bool_rewards(rewards: Any, name: str) -> None:
    """Refuse boolean rewards: a bool tensor, array or scalar, or a list of bools."""
    if isinstance(rewards, torch.Tensor):
        is_bool = rewards.dtype == torch.bool
    elif isinstance(rewards, list | tuple):
        is_bool = any(isinstance(v, bool | np.bool_) for v in rewards)
        if not is_bool:
            try:
                is_bool = np.asarray(rewards).dtype.kind == "b"
            except (TypeError, ValueError):  # ragged: the float64 conversion reports it
                is_bool = False
    else:
        is_bool = isinstance(rewards, bool | np.bool_) or (
            isinstance(rewards, np.ndarray) and rewards.dtype.kind == "b"
        )
    if is_bool:
        raise ValueRangeError(f"{name}: expected numbers, got booleans")


def _rewards_2d(rewards: Any, name: str = "rewards") -> tuple[torch.Tensor, bool]:
    """Validate ``rewards`` (B, N) or (N,); return a (B, N) float64 tensor and 1-D flag.

    Strings, complex numbers and booleans (True is no reward of 1) are refused.
    """
    _refuse_bool_rewards(rewards, name)
    r = _as_tensor(rewards, name)
    if r.ndim not in (1, 2):
        raise ShapeError(f"{name}: expected shape (B, N) or (N,), got {tuple(r.shape)}")
    one_d = r.ndim == 1
    if one_d:
        r = r[None, :]
    if r.shape[0] == 0 or r.shape[1] == 0:
        raise ValueRangeError(
            f"{name}: expected at least one row of at least one sample, got shape "
            f"{tuple(r.shape[1:] if one_d else r.shape)}"
        )
    _check_finite(r, name)
    return r, one_d


def _normalise_rows(
    R: torch.Tensor, inplace: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Return ``r = (R - max) / span`` in [-1, 0], ``span`` (B,), and ``const`` mask (B,).

    Constant rows (``span == 0``) get ``r = 0``. The row maximum maps to exactly 0.
    ``inplace``: overwrite ``R`` with ``r`` (saves an allocation). Rows of finite
    rewards whose span overflows float64 (``max - min > 1.8e308``, e.g. ``[1e308,
    -1e308]``) are normalised from halves, ``(R/2 - max/2) / (max/2 - min/2)``, and
    their ``span`` is ``inf``; every other row is computed as above, unchanged.
    """
    rmax = R.amax(dim=-1)
    rmin = R.amin(dim=-1)
    span = rmax - rmin
    const = span <= 0
    over = torch.isinf(span)
    if bool(over.any()):  # finite rewards (checked) whose span overflows
        return _normalise_overflowing(R, rmax, rmin, span, const, over, inplace)
    safe = torch.where(const, torch.ones_like(span), span)
    r = R.sub_(rmax[:, None]) if inplace else torch.sub(R, rmax[:, None])
    r.div_(safe[:, None])  # constant rows: exactly 0
    return r, span, const


def _normalise_overflowing(
    R: torch.Tensor,
    rmax: torch.Tensor,
    rmin: torch.Tensor,
    span: torch.Tensor,
    const: torch.Tensor,
    over: torch.Tensor,
    inplace: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_normalise_rows` where some rows' span overflows (``over`` (B,)): those
    rows from halves (each half difference is finite), the others as usual."""
    safe = torch.where(const, torch.ones_like(span), span)
    big = R[over]
    half_span = rmax[over] / 2 - rmin[over] / 2
    big_r = (big / 2 - (rmax[over] / 2)[:, None]) / half_span[:, None]
    r = R.sub_(rmax[:, None]) if inplace else torch.sub(R, rmax[:, None])
    r.div_(safe[:, None])  # constant rows: exactly 0
    r[over] = big_r
    return r, span, const


def _check_eta_min(eta_min: Any) -> float:
    out = check_positive(eta_min, "eta_min")
    return out


# --------------------------------------------------------------------------------------
# episodic REPS
# --------------------------------------------------------------------------------------


def _moments(
    r: torch.Tensor,
    a: torch.Tensor,
    buf: torch.Tensor,
    ref: torch.Tensor | None = None,
    third: bool = True,
) -> tuple[torch.Tensor, ...]:
    """Row sums of ``e = exp(a r)``: ``s = Σe, t1 = Σ e r, t2 = Σ e r², t3 = Σ e r³``.

    Args:
        r: (B, N) rows with ``max r = 0`` (so ``s`` lies in [1, N]: no max-shift needed).
        a: (B,) inverse temperatures ``1 / eta`` (> 0).
        buf: (B, N) scratch, overwritten.
        ref: optional (N,) vector; then ``tref = Σ e ref`` is returned too.
        third: compute ``t3`` (else None).

    Returns:
        ``(s, t1, t2, t3, tref)``, each (B,) or None. One exp and ~5 memory passes.
    """
    e = torch.mul(r, a[:, None], out=buf)
    e.exp_()
    s = e.sum(dim=-1)
    tref = e @ ref if ref is not None else None
    e.mul_(r)
    t1 = e.sum(dim=-1)
    e.mul_(r)
    t2 = e.sum(dim=-1)
    t3 = None
    if third:
        e.mul_(r)
        t3 = e.sum(dim=-1)
    return s, t1, t2, t3, tref


def _kl_var(
    r: torch.Tensor, inv_eta: torch.Tensor, log_n: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """KL(w || u) and Var_w(z) for ``z = r / eta``, rows with ``max r = 0`` (B, N).

    Returns two (B,) tensors.
    """
    s, t1, t2, _, _ = _moments(r, inv_eta, torch.empty_like(r), third=False)
    m1 = inv_eta * t1 / s
    m2 = inv_eta * inv_eta * t2 / s
    kl = log_n + m1 - torch.log(s)
    var = (m2 - m1 * m1).clamp_min(0.0)
    return kl.clamp_min(0.0), var


def _solve_log_eta(
    r: torch.Tensor,
    epsilon: torch.Tensor,
    log_eta_min: float,
    tol: float,
    max_iter: int,
    u0: torch.Tensor | None = None,
    ref: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Solve ``KL(softmax(r / eta) || u) = epsilon`` for ``log eta``, batched over rows.

    Args:
        r: (B, N) normalised rewards, row max exactly 0, not all zero.
        epsilon: (B,) KL bounds (> 0).
        log_eta_min: lower bound on ``log eta``.
        tol: tolerance on ``|log KL - log epsilon|``.
        max_iter: maximum number of iterations (passes over the rows still unsolved).
        u0: optional (B,) start values of ``log eta`` (a warm start); default: the
            small-KL asymptote ``KL ~ Var_u(r) / (2 eta^2)``.
        ref: optional (N,) log-weights; then also return ``KL(w || exp(ref))`` per row,
            taken from the pass at which the row's solution was accepted (so it costs no
            extra pass).

    Returns:
        ``(log_eta, greedy, kl_ref)``: (B,), (B,) bool marking rows where the bound
        ``eta >= eta_min`` is active (KL at ``eta_min`` is already below ``epsilon``;
        their ``log_eta`` is ``log_eta_min``), and (B,) or None.

    Safeguarded Halley iteration on ``h(u) = log KL(u) - log epsilon``, ``u = log eta``,
    with ``h'(u) = -Var_w(z) / KL`` and ``KL''(u) = 2 Var_w(z) + c3_w(z)`` (third central
    moment): cubic convergence (two passes from a good start), a Newton step where the
    Halley correction is large (flat regions), a bisection step for any step leaving the
    bracket ``[lo, hi]``. ``h`` is nearly linear for large ``eta`` (``KL ~ c / eta^2``)
    and flattens towards the greedy limit. The greedy check (KL at ``eta_min``) is made
    only for rows whose step would cross ``eta_min``. Rows are dropped from the passes
    as they converge (compacted once at most half remain). Without ``ref``, a row
    whose ``|h|`` falls below ``tol^(1/3) / 10`` takes one final step without
    re-checking (cubic convergence puts it at ``~tol``), saving a pass.
    """
    B, N = r.shape
    log_n = math.log(N)
    dt, dev = r.dtype, r.device
    out_u = torch.full((B,), log_eta_min, dtype=dt, device=dev)
    greedy = torch.zeros(B, dtype=torch.bool, device=dev)
    kl_out = torch.zeros(B, dtype=dt, device=dev) if ref is not None else None
    lo = torch.full((B,), log_eta_min, dtype=dt, device=dev)
    # KL(eta) <= -mean(r) / eta (Jensen): the root lies below log(-mean(r) / epsilon).
    hi = torch.log((-r.mean(dim=-1)).clamp_min(_TINY) / epsilon)
    hi = torch.maximum(hi, lo + 1e-12)
    if u0 is None:
        var_u = r.var(dim=-1, unbiased=False)
        u = 0.5 * torch.log(var_u.clamp_min(_TINY) / (2.0 * epsilon))
    else:
        u = torch.where(torch.isfinite(u0), u0, hi)
    u = torch.minimum(torch.maximum(u, lo), hi)
    lo_known = torch.zeros(B, dtype=torch.bool, device=dev)  # KL(lo) > epsilon verified
    rows = torch.arange(B, device=dev)
    r_a, eps_a = r, epsilon
    log_eps = torch.log(eps_a)
    act = torch.ones(B, dtype=torch.bool, device=dev)
    buf = torch.empty_like(r)
    finish = 0.1 * tol ** (1.0 / 3.0) if ref is None else -1.0

    def kl_of(s: torch.Tensor, t1: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (log_n + a * t1 / s - torch.log(s)).clamp_min(0.0)

    def kl_ref_of(s, t1, tref, a):  # type: ignore[no-untyped-def]
        # log w = a r - log s:  KL(w || ref) = (a Σ e r - Σ e ref) / s - log s
        return ((a * t1 - tref) / s - torch.log(s)).clamp_min(0.0)

    for it in range(max_iter):
        a = torch.exp(-u)
        s, t1, t2, t3, tref = _moments(r_a, a, buf[: r_a.shape[0]], ref)
        m1 = a * t1 / s
        m2 = a * a * t2 / s
        m3 = a * a * a * t3 / s  # type: ignore[operator]
        kl = (log_n + m1 - torch.log(s)).clamp_min(0.0)
        var = (m2 - m1 * m1).clamp_min(0.0)
        kl_safe = kl.clamp_min(_TINY)
        h = torch.log(kl_safe) - log_eps
        above = h > 0  # KL > epsilon: eta too small, the root lies above u
        lo = torch.where(above, u, lo)
        lo_known = lo_known | above
        hi = torch.where(above, hi, u)
        conv = (h.abs() <= tol) | ((hi - lo) <= 1e-14 * torch.clamp(u.abs(), min=1.0))
        if it == max_iter - 1:
            conv = torch.ones_like(conv)
        # Halley on h(u); h' = -V / KL, h'' = KL'' / KL - h'^2 with KL'' = 2 V + c3.
        hp = -var / kl_safe
        c3 = m3 - 3.0 * m1 * m2 + 2.0 * m1 * m1 * m1
        hpp = (2.0 * var + c3) / kl_safe - hp * hp
        # Halley = Newton / (1 - L), L = h h'' / (2 h'^2): used only while |L| <= 1/2
        # (in the flat greedy region h' ~ 0 and Halley would crawl; Newton then leaves
        # the bracket and a bisection step follows).
        step_n = -h / hp
        lev = h * hpp / (2.0 * hp * hp)
        halley = torch.isfinite(lev) & (lev.abs() <= 0.5)
        u_new = u + torch.where(halley, step_n / (1.0 - lev), step_n)
        bad = ~torch.isfinite(u_new) | (u_new <= lo) | (u_new >= hi)
        # A step towards eta_min whose bound is unverified: is the row greedy?
        check = act & ~conv & bad & ~lo_known & ~(u_new >= hi)
        if bool(check.any()):
            ci = check.nonzero().squeeze(-1)
            a_lo = torch.full((ci.numel(),), math.exp(-log_eta_min), dtype=dt, device=dev)
            sl, t1l, _, _, trefl = _moments(r_a[ci], a_lo, torch.empty_like(r_a[ci]), ref, False)
            is_g = kl_of(sl, t1l, a_lo) <= eps_a[ci]
            gi = ci[is_g]
            greedy[rows[gi]] = True
            if kl_out is not None:
                kl_out[rows[gi]] = kl_ref_of(sl, t1l, trefl, a_lo)[is_g]
            lo_known[ci] = True
            act[gi] = False
        last = ~bad & halley & (h.abs() <= finish)
        u_next = torch.where(bad, 0.5 * (lo + hi), u_new)
        new_conv = act & conv
        new_last = act & ~conv & last
        out_u[rows[new_conv]] = u[new_conv]
        out_u[rows[new_last]] = u_next[new_last]
        if kl_out is not None:
            kl_out[rows[new_conv]] = kl_ref_of(s, t1, tref, a)[new_conv]
        act = act & ~(conv | last)
        u = u_next
        n_act = int(act.sum())
        if n_act == 0:
            break
        if n_act <= act.numel() // 2:
            rows, r_a, eps_a, log_eps = rows[act], r_a[act], eps_a[act], log_eps[act]
            u, lo, hi, lo_known = u[act], lo[act], hi[act], lo_known[act]
            act = torch.ones(n_act, dtype=torch.bool, device=dev)
    out_u = torch.where(greedy, torch.full_like(out_u, log_eta_min), out_u)
    return out_u, greedy, kl_out


def _reps_core(
    rewards: Any,
    epsilon: Any,
    eta_min: Any,
    tol: float,
    max_iter: Any,
    want_log: bool,
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Return (log-weights or weights (B, N), eta_raw (B,), one_d)."""
    R, one_d = _rewards_2d(rewards)
    eps = check_positive(epsilon, "epsilon")
    eta_min_f = _check_eta_min(eta_min)
    tol_f = check_positive(tol, "tol")
    n_iter = check_int(max_iter, "max_iter", error=ValueRangeError)
    B, N = R.shape
    r, span, const = _normalise_rows(R)
    log_eta = torch.zeros(B, dtype=R.dtype, device=R.device)
    live = ~const
    if bool(live.any()):
        all_live = bool(live.all())
        r_live = r if all_live else r[live]
        eps_t = torch.full((r_live.shape[0],), eps, dtype=R.dtype, device=R.device)
        u, _, _ = _solve_log_eta(r_live, eps_t, math.log(eta_min_f), tol_f, n_iter)
        if all_live:
            log_eta = u
        else:
            log_eta[live] = u
    # Constant rows have r = 0, hence z = 0 and uniform weights. max z = 0 in every row.
    z = r.mul_(torch.exp(-log_eta)[:, None])
    e = torch.exp(z)
    s = e.sum(dim=-1, keepdim=True)
    out = z.sub_(torch.log(s)) if want_log else e.div_(s)
    eta_raw = torch.where(const, torch.full_like(span, math.inf), torch.exp(log_eta) * span)
    over = torch.isinf(span)  # finite rewards whose span overflows: eta from half the span
    if bool(over.any()):
        big = R[over]
        half = big.amax(dim=-1) / 2 - big.amin(dim=-1) / 2
        eta_raw[over] = torch.exp(log_eta[over]) * half * 2
    return out, eta_raw, one_d


def reps_log_weights(
    rewards: Any,
    epsilon: float,
    *,
    return_eta: bool = False,
    eta_min: float = DEFAULT_ETA_MIN,
    tol: float = 1e-12,
    max_iter: int = 100,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Log of the episodic REPS sample weights, batched over rows.

    Same solution as :func:`reps_weights`, returned as ``log gamma`` computed as
    ``z - logsumexp(z)``: exact (finite) even where ``gamma`` underflows to 0.

    Args:
        rewards: (B, N) or (N,) returns, a torch tensor (any real dtype, any device) or
            array-like.
        epsilon: the KL bound, > 0 (nats).
        return_eta: also return the optimal temperatures.
        eta_min: lower bound on ``eta`` in units of each row's reward range
            ``max R - min R``.
        tol: convergence tolerance on ``|log KL(w||u) - log epsilon|``.
        max_iter: maximum solver iterations (all rows advance together).

    Returns:
        ``log_w`` (B, N) or (N,), float64 on the input tensor's device (CPU for
        array-likes); with ``return_eta``, also ``eta`` (B,) or a 0-d tensor, in reward
        units (``+inf`` for rows of equal rewards).

    Raises:
        ShapeError: ``rewards`` is not 1-D or 2-D.
        ValueRangeError: ``rewards`` empty or not finite; ``epsilon``, ``eta_min`` or
            ``tol`` not > 0; ``max_iter`` not an integer >= 1.
    """
    log_w, eta, one_d = _reps_core(rewards, epsilon, eta_min, tol, max_iter, want_log=True)
    if one_d:
        log_w, eta = log_w[0], eta[0]
    return (log_w, eta) if return_eta else log_w


def reps_weights(
    rewards: Any,
    epsilon: float,
    *,
    return_eta: bool = False,
    eta_min: float = DEFAULT_ETA_MIN,
    tol: float = 1e-12,
    max_iter: int = 100,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Episodic REPS sample weights ``gamma = softmax(R / eta*)``, batched over rows.

    Each row of ``rewards`` is an independent REPS problem: ``eta*`` minimises
    ``g(eta) = eta epsilon + eta log((1/N) sum_i exp(R_i / eta))`` subject to
    ``eta >= eta_min * (max R - min R)``, so that ``KL(gamma || uniform) = epsilon``
    whenever that bound is active. Solved for all rows at once in float64 (see
    docs/algorithms.md §5.3), memory ``O(B N)``.

    Args:
        rewards: (B, N) or (N,) returns, a torch tensor (any real dtype, any device) or
            array-like.
        epsilon: the KL bound, > 0 (nats). Keep it well below ``log N``: for
            ``epsilon >= log(N / n_max)`` the bound can never be active and the
            weights become greedy (concentrated on the maximal samples).
        return_eta: also return the optimal temperatures.
        eta_min: lower bound on ``eta`` in units of each row's reward range.
        tol: convergence tolerance on ``|log KL(w||u) - log epsilon|``.
        max_iter: maximum solver iterations (all rows advance together).

    Returns:
        ``w`` (B, N) or (N,), float64 on the input tensor's device (CPU for
        array-likes), each row non-negative and summing to 1 (uniform for rows of equal
        rewards); with ``return_eta``, also ``eta`` (B,) or 0-d, in reward units
        (``+inf`` for rows of equal rewards, where it is undefined).

    Raises:
        ShapeError: ``rewards`` is not 1-D or 2-D.
        ValueRangeError: ``rewards`` empty or not finite; ``epsilon``, ``eta_min`` or
            ``tol`` not > 0; ``max_iter`` not an integer >= 1.

    Example:
        >>> w = reps_weights([[0.0, 1.0, 2.0], [5.0, 5.0, 5.0]], epsilon=0.1)
        >>> w.shape, [round(float(s), 12) for s in w.sum(dim=1)]
        (torch.Size([2, 3]), [1.0, 1.0])
    """
    w, eta, one_d = _reps_core(rewards, epsilon, eta_min, tol, max_iter, want_log=False)
    if one_d:
        w, eta = w[0], eta[0]
    return (w, eta) if return_eta else w


def _eta_vector(eta: Any, B: int, device: torch.device, name: str = "eta") -> torch.Tensor:
    e = _as_tensor(eta, name, device)
    if e.ndim == 0:
        e = e.expand(B)
    if e.ndim != 1 or e.shape[0] != B:
        raise ShapeError(f"{name}: expected a scalar or shape ({B},), got {tuple(e.shape)}")
    _check_finite(e, name)
    if bool((e <= 0).any()):
        raise ValueRangeError(f"{name}: expected values > 0")
    return e


def reps_dual(eta: Any, rewards: Any, epsilon: float) -> torch.Tensor:
    """The episodic REPS dual ``g(eta) = eta eps + eta log((1/N) sum exp(R_i / eta))``.

    Reference and test helper (the solver does not call it). Evaluated stably as
    ``eta eps + max R + eta (logsumexp((R - max R) / eta) - log N)``.

    Args:
        eta: temperature(s) > 0 in reward units, a scalar or (B,).
        rewards: (B, N) or (N,) returns.
        epsilon: the KL bound, > 0.

    Returns:
        ``g`` (B,), or a 0-d tensor for 1-D ``rewards``; float64.
    """
    R, one_d = _rewards_2d(rewards)
    eps = check_positive(epsilon, "epsilon")
    e = _eta_vector(eta, R.shape[0], R.device)
    rmax = R.amax(dim=-1)
    z = (R - rmax[:, None]) / e[:, None]
    g = e * eps + rmax + e * (torch.logsumexp(z, dim=-1) - math.log(R.shape[1]))
    return g[0] if one_d else g


def reps_dual_grad(eta: Any, rewards: Any, epsilon: float) -> torch.Tensor:
    """Derivative ``g'(eta) = eps - KL(w_eta || uniform)`` of :func:`reps_dual`.

    Args:
        eta: temperature(s) > 0 in reward units, a scalar or (B,).
        rewards: (B, N) or (N,) returns.
        epsilon: the KL bound, > 0.

    Returns:
        ``g'(eta)`` (B,), or a 0-d tensor for 1-D ``rewards``; float64.
    """
    R, one_d = _rewards_2d(rewards)
    eps = check_positive(epsilon, "epsilon")
    e = _eta_vector(eta, R.shape[0], R.device)
    z = (R - R.amax(dim=-1, keepdim=True)) / e[:, None]
    log_w = z - torch.logsumexp(z, dim=-1, keepdim=True)
    kl = (torch.exp(log_w) * log_w).sum(dim=-1) + math.log(R.shape[1])
    grad = eps - kl
    return grad[0] if one_d else grad
