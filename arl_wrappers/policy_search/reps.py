"""Episodic REPS and contextual REPS (C-REPS) sample weights, solved batched over rows.

Episodic REPS (Peters et al. 2010; Deisenroth, Neumann & Peters 2013) turns the returns
``R_1..R_N`` of samples drawn from the current search distribution into sample weights

    gamma_i = exp(R_i / eta*) / sum_k exp(R_k / eta*),

where the temperature ``eta* > 0`` minimises the dual

    g(eta) = eta * epsilon + eta * log( (1/N) sum_i exp(R_i / eta) ).

At the optimum the sample KL divergence ``KL(gamma || uniform)`` equals ``epsilon``
whenever the bound is active. Contextual REPS adds a value baseline ``V(s) = theta^T phi(s)``
and the weights become ``exp((R_i - theta^T phi(s_i)) / eta)`` (see :func:`creps_weights`).
``docs/algorithms.md`` §5 and §6 have the derivations.

Why this is hand-written
------------------------
The EPD acquisition function (``docs/algorithms.md`` §9.4) needs the REPS weights of
*thousands* of reward vectors at once: one per fantasised rating, typically ``B = 2 N``
rows of ``N`` samples, every time the learner considers a query. Existing REPS code
(MushroomRL, bolero, PyCREPS) solves one dual at a time with ``scipy.optimize`` on
NumPy arrays; a Python loop of ``B`` SciPy solves is orders of magnitude too slow and
cannot run on a GPU. No library we know solves batches of REPS / C-REPS duals on torch
tensors. The solvers here are vectorised over rows (no Python loop over rows, only over
a few solver iterations), run in float64 on the device of the input tensor, and use
memory ``O(B N)``.

Numerics
--------
- Each row is normalised first, ``r = (R - max R) / (max R - min R)`` in ``[-1, 0]``. The
  weights are invariant under positive affine maps of ``R`` (``eta`` simply rescales), so
  this changes nothing but the units of ``eta``: every ``eta`` returned to the caller is in
  the caller's reward units (``eta_raw = eta_normalised * (max R - min R)``), while the
  lower bound ``eta_min`` is given in normalised units (bolero's convention).
- Episodic REPS: the dual is 1-D and convex, and ``KL(w_eta || u)`` falls monotonically
  in ``eta``. The optimality condition ``g'(eta) = epsilon - KL(w_eta || u) = 0`` is solved
  per row by a safeguarded Newton iteration on ``log KL`` as a function of ``log eta``
  (quadratic convergence; a bisection step replaces any Newton step leaving the current
  bracket). The bracket ``[eta_min, -mean(r) / epsilon]`` always contains the root, since
  ``KL(w_eta || u) <= -mean(r) / eta`` by Jensen's inequality.
- Rows whose KL cannot reach ``epsilon`` even at ``eta_min`` (in the limit, whenever
  ``epsilon >= log(N / n_max)`` with ``n_max`` samples tied at the maximum) get
  ``eta = eta_min``: the bound-constrained dual optimum. The weights are then concentrated
  on the maximal samples, ties sharing equally.
- Rows whose rewards are all equal get uniform weights; their ``eta`` is undefined and is
  reported as ``+inf``.
- Log-weights are formed as ``z - logsumexp(z)``, so :func:`reps_log_weights` is exact
  even where :func:`reps_weights` underflows to 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from arl_wrappers import _parallel
from arl_wrappers._validation import check_positive
from arl_wrappers.errors import ShapeError, ValueRangeError

__all__ = [
    "DEFAULT_ETA_MIN",
    "creps_dual",
    "creps_dual_grad",
    "creps_log_weights",
    "creps_weights",
    "reps_dual",
    "RankOneSolver",
    "rank_one_solver",
    "reps_dual_grad",
    "reps_log_weights",
    "reps_rank_one_kl",
    "reps_weights",
]

DEFAULT_ETA_MIN = 1e-8
"""Default lower bound on the temperature, in units of the row's reward range."""

_TINY = 1e-300
_LOG2E = 1.0 / math.log(2.0)

#: elements of one block of reward rows in :func:`reps_rank_one_kl` (2 MiB of float64:
#: the rows and the pass's scratch buffer stay in cache through the pass)
_BLOCK_ELEMENTS = 2**18
#: the same off CPU, where no cache is to be kept in and each operation costs a launch
_GPU_BLOCK_ELEMENTS = 2**23
#: highest moment ``sum e r^k`` one pass of :func:`reps_rank_one_kl` takes (the order of
#: the series its solve is finished on, :func:`_series_solve`; >= 2). With the
#: second-order start, 5 certifies every row of the EPD benchmark's problems at once.
_SERIES_ORDER = 5
#: Newton steps of the series solve
_SERIES_STEPS = 3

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


def _rewards_2d(rewards: Any, name: str = "rewards") -> tuple[torch.Tensor, bool]:
    """Validate ``rewards`` (B, N) or (N,); return a (B, N) float64 tensor and 1-D flag."""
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
    ``inplace``: overwrite ``R`` with ``r`` (saves an allocation).
    """
    rmax = R.amax(dim=-1)
    span = rmax - R.amin(dim=-1)
    const = span <= 0
    safe = torch.where(const, torch.ones_like(span), span)
    r = R.sub_(rmax[:, None]) if inplace else torch.sub(R, rmax[:, None])
    r.div_(safe[:, None])  # constant rows: exactly 0
    return r, span, const


def _check_eta_min(eta_min: Any) -> float:
    out = check_positive(eta_min, "eta_min")
    return out


def _check_iter(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueRangeError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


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
    n_iter = _check_iter(max_iter, "max_iter")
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
    whenever that bound is active. Solved for all rows at once in float64 (see the
    module docstring), memory ``O(B N)``.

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


def _block_elements(device: torch.device) -> int:
    """Elements of one block of reward rows of :class:`RankOneSolver` on ``device``."""
    return _BLOCK_ELEMENTS if device.type == "cpu" else _GPU_BLOCK_ELEMENTS


def _kl_solution(
    R: torch.Tensor,
    u0: torch.Tensor | None,
    epsilon: float,
    log_eta_min: float,
    tol: float,
    max_iter: int,
    log_ref: torch.Tensor,
    kl_const: float,
) -> torch.Tensor:
    """``KL(gamma(R_b) || exp(log_ref))`` per row by the general solver, (B,) nats.

    Args:
        R: (B, N) reward rows, overwritten (normalised in place).
        u0: optional (B,) warm starts of ``log eta`` in normalised units.
        epsilon: the KL bound; log_eta_min, tol, max_iter: as :func:`_solve_log_eta`.
        log_ref: (N,) log-weights the divergence is taken to.
        kl_const: the divergence of a row of equal rewards (uniform weights).
    """
    r, _, const = _normalise_rows(R, inplace=True)
    out = torch.full((R.shape[0],), kl_const, dtype=R.dtype, device=R.device)
    live = ~const
    if bool(live.any()):
        all_live = bool(live.all())
        r_live = r if all_live else r[live]
        if u0 is not None and not all_live:
            u0 = u0[live]
        eps_t = torch.full((r_live.shape[0],), epsilon, dtype=R.dtype, device=R.device)
        _, _, kl_live = _solve_log_eta(
            r_live, eps_t, log_eta_min, tol, max_iter, u0=u0, ref=log_ref
        )
        out[live] = kl_live  # type: ignore[index]
    return out


class _RankOneStart:
    """Second-order temperatures of the fantasised rows, from the base row's weights.

    ``b(sigma) = eta0 / eta`` solves ``KL(softmax(b (x + sigma g)) || u) = epsilon`` with
    ``x = mean / eta0`` and ``sigma = s / eta0`` for a row ``mean + s g``; implicit
    differentiation at ``sigma = 0`` (``b = 1``, moments under the base weights ``w``,
    ``~`` centring under ``w``) gives

        b'  = -C / V,
        b'' = -(V_g - 3 C^2 / V + k_xgg - 2 C k_xxg / V + k_xxx C^2 / V^2) / V,

    ``V = Var_w(x)``, ``C = Cov_w(x, g)``, ``V_g = Var_w(g)``, ``k_xgg = E_w[x~ g~^2]``,
    ``k_xxg = E_w[x~^2 g~]``, ``k_xxx = E_w[x~^3]``, and the start
    ``b ~ 1 + sigma b' + sigma^2 b'' / 2``, clamped to ``[1/4, 4]`` (its error is
    ``O(s^3)``): five matrix-vector products over a block of directions and its square
    (:meth:`of`). ``usable`` is False where the base weights have no spread (then there
    is nothing to differentiate).
    """

    def __init__(self, mean: torch.Tensor, log_ref: torch.Tensor, eta0: float) -> None:
        self.eta0 = eta0
        w = torch.exp(log_ref)
        x = (mean - mean.max()) / eta0
        x = x - float((w * x).sum())  # centred under w
        self.w = w
        self.wx = w * x
        self.wxx = self.wx * x
        self.var = float(self.wxx.sum())
        self.k3 = float((self.wxx * x).sum())
        self.usable = math.isfinite(self.var) and self.var > 0.0

    def of(self, directions: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Start temperatures (P, J), reward units, for directions (J, N), steps (P, J)."""
        V = self.var
        eg = torch.mv(directions, self.w)
        C = torch.mv(directions, self.wx)
        k_xxg = torch.mv(directions, self.wxx).sub_(eg, alpha=V)
        sq = directions * directions
        v_g = torch.mv(sq, self.w).sub_(eg * eg)
        k_xgg = torch.mv(sq, self.wx).sub_(eg * C, alpha=2.0)
        b1 = C / -V
        b2 = (v_g - 3.0 / V * C * C + k_xgg - 2.0 / V * C * k_xxg + self.k3 / (V * V) * C * C) / -V
        sig = steps / self.eta0
        b = 1.0 + sig * (b1 + 0.5 * sig * b2)
        return b.clamp_(0.25, 4.0).reciprocal_().mul_(self.eta0)


def _moment_pass(
    rows: torch.Tensor,
    inv_eta: torch.Tensor,
    ref: torch.Tensor,
    buf: torch.Tensor,
    t: torch.Tensor,
    q: torch.Tensor,
) -> torch.Tensor:
    """The sums :func:`_series_solve` needs, in one exponential pass over the rows.

    Each row is shifted in place by its maximum, ``r = x - max x`` (``<= 0``: the sums
    need no guard against overflow, and the weighted mean of ``r``, from which the
    divergence is taken, is formed from small numbers); with ``e = exp(b r)``
    (``b = inv_eta``, formed as a power of 2), ``t[k] = sum e r^k`` for ``k = 0..K``
    and ``q[k] = sum e r^k ref`` for ``k = 0..K-1``: ``2 K + 1`` cheap passes
    (``K`` products, row sums, matrix-vector products) besides the exponential. The
    rows are not scaled: the caller gives them in units where they are of order one.

    Args:
        rows: (B, N) reward rows ``x``, overwritten with ``r``.
        inv_eta: (B,) inverse temperatures in the rows' units (> 0).
        ref: (N,) the (shifted) log-weights of the base row.
        buf: (B, N) scratch, overwritten.
        t: (K + 1, B) output; q: (K, B) output.

    Returns:
        (B,) ``max x - min x`` of each row (NaN/inf for a row that is not finite).
    """
    top = rows.amax(dim=-1)  # (two reductions: faster than one aminmax)
    span = top - rows.amin(dim=-1)
    r = rows.sub_(top[:, None])
    # e = 2^(b log2(e) r): torch's exp2 is faster than its exp, as accurate here
    e = torch.mul(r, (inv_eta * _LOG2E)[:, None], out=buf).exp2_()
    k_max = t.shape[0] - 1
    torch.sum(e, dim=-1, out=t[0])
    torch.mv(e, ref, out=q[0])
    for k in range(1, k_max + 1):
        e.mul_(r)
        torch.sum(e, dim=-1, out=t[k])
        if k < k_max:
            torch.mv(e, ref, out=q[k])
    return span


def _series_solve(
    t: torch.Tensor,
    q: torch.Tensor,
    a0: torch.Tensor,
    log_n: float,
    epsilon: float,
    ref_shift: float,
    ref_bound: float,
    tol: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Finish the REPS solve of each row from the sums of one pass at ``a0``.

    Units: each row's rewards ``r`` lie in ``[-1, 0]`` (shifted by the row's maximum,
    scaled by its range); the pass took ``t[k] = sum e r^k``, ``q[k] = sum e r^k ref``
    with ``e = exp(a0 r)``. For ``a = a0 + d`` the sums at the new inverse temperature
    follow from those at ``a0``, ``sum e r^k exp(d r) = sum_m d^m / m! t[k + m]``, a
    series whose remainder after the terms up to ``d^M`` is at most
    ``|d|^(M+1) / (M+1)! exp(|d|) sum e`` (``|r| <= 1``; ``max |ref|`` times that for
    the sums with the reference log-weights). Newton's method on
    ``log KL(a) = log epsilon`` in ``log a`` runs on the series (row scalars only,
    ``_SERIES_STEPS`` steps; the first step, from ``a0``, is the exact one); a row is
    accepted where the remainder bounds certify ``|log KL - log epsilon| <= tol`` and
    the divergence to the reference to ``1e-3 tol`` nats (absolute), as if a second
    pass at the new temperature had confirmed it.

    Args:
        t: (K + 1, B) and q: (K, B), the sums (see :func:`_moment_pass`), in these units.
        a0: (B,) the inverse temperatures of the pass (> 0).
        log_n: ``log N``; epsilon: the KL bound; tol: as :func:`_solve_log_eta`.
        ref_shift: the constant subtracted from the reference log-weights in ``q``.
        ref_bound: ``max |ref|`` of the shifted reference log-weights.

    Returns:
        ``(kl, a, ok)``: (B,) divergences to the reference (nats, valid where ``ok``),
        (B,) the final inverse temperatures (a warm start where not ``ok``), (B,) bool.
    """
    k_max = t.shape[0] - 1
    s0 = t[0]
    tn = t / s0
    qn = q / s0
    log_s0 = torch.log(s0)
    log_eps = math.log(epsilon)
    inv_m = torch.tensor(
        [1.0] + [1.0 / m for m in range(1, k_max + 1)], dtype=t.dtype, device=t.device
    )[:, None]
    v = torch.log(a0)
    a = a0

    def sums(a: torch.Tensor) -> tuple[torch.Tensor, ...]:
        d = a - a0
        c = torch.cumprod(inv_m * torch.cat([torch.ones_like(d)[None], d.expand(k_max, -1)]), 0)
        T0 = (c * tn).sum(0)
        T1 = (c[:-1] * tn[1:]).sum(0)
        T2 = (c[:-2] * tn[2:]).sum(0)
        # KL(a) = log N + a E_w[r] - log sum exp(a r), sum exp(a r) = s0 T0
        kl = log_n + a * T1 / T0 - log_s0 - torch.log(T0)
        return d, c, T0, T1, T2, kl

    for _ in range(_SERIES_STEPS):
        _, _, T0, T1, T2, kl = sums(a)
        x = T1 / T0
        var = T2 / T0 - x * x
        # d log KL / d log a = a^2 Var_w(r) / KL
        v = v - (torch.log(kl) - log_eps) * kl / (a * a * var)
        a = torch.exp(v)
    d, c, T0, T1, _, kl = sums(a)
    x = T1 / T0
    y = (c[:-1] * qn).sum(0) / T0
    kl_ref = (a * x - log_s0 - torch.log(T0) - y - ref_shift).clamp_min(0.0)
    # remainder bounds, relative to the true sum of e exp(d r)
    ad = d.abs()
    tail = torch.exp(2.0 * ad) * ad.pow(k_max) / math.factorial(k_max)  # T1's, and q's
    rho0 = tail * ad / (k_max + 1)  # T0's
    rho1 = tail
    shrink = 1.0 - rho0
    err_kl = (a * (rho0 + rho1) + rho0) / shrink
    err_ref = err_kl + ref_bound * (rho0 + tail) / shrink
    h = (torch.log(kl) - log_eps).abs()
    ok = (
        (rho0 < 0.5)
        & (err_kl < 0.5 * kl)
        & (h + 2.0 * err_kl / kl <= tol)
        & (err_ref <= 1e-3 * tol)
        & torch.isfinite(kl_ref)
    )
    return kl_ref, a, ok


class RankOneSolver:
    """The fused REPS divergences of rank-one perturbed rewards around one base row.

    What every block of directions shares is solved once here: the base row's REPS
    weights (``log_ref``, temperature ``eta0``), the second-order start
    (:class:`_RankOneStart`) and the units of the one-pass solve. The divergences of
    ``(directions, steps)`` then come in two steps: :meth:`sums`, the one exponential
    pass over a block of columns (any thread; blocks write disjoint columns of one
    :meth:`new_sums` record), and :meth:`finish`, the series solve of all rows at once
    (row scalars), with the second pass and the general solver for the rows the
    series does not certify. :meth:`kl` is both for one directions matrix, and
    :func:`reps_rank_one_kl` is one solver and one :meth:`kl` call.

    Args:
        mean: (N,) base rewards, float64, finite.
        epsilon: the KL bound (> 0); eta_min, tol, max_iter: as
            :func:`reps_rank_one_kl` (checked there).
    """

    def __init__(
        self, mean: torch.Tensor, epsilon: float, eta_min: float, tol: float, max_iter: int
    ) -> None:
        mu = mean
        self.mu, self.eps, self.tol, self.max_iter = mu, epsilon, tol, max_iter
        self.log_eta_min = math.log(eta_min)
        self.log_n = math.log(mu.shape[0])
        self.log_ref, eta0 = reps_log_weights(
            mu, epsilon, return_eta=True, eta_min=eta_min, tol=1e-12, max_iter=max_iter
        )
        # KL(uniform || ref): the divergence of a row of equal rewards
        self.kl_const = float((-self.log_n - self.log_ref.mean()).clamp_min(0.0))
        start = _RankOneStart(mu, self.log_ref, float(eta0)) if math.isfinite(eta0) else None
        #: None for a base row without spread (no temperature to start from): the
        #: general solver then takes every row
        self.start = start if start is not None and start.usable else None
        if self.start is None:
            return
        # The reference log-weights, shifted to centre their range (tightens the bound).
        ref_lo, ref_hi = (float(v) for v in torch.aminmax(self.log_ref))
        self.ref_shift = 0.5 * (ref_lo + ref_hi)
        self.ref = self.log_ref - self.ref_shift
        self.ref_bound = 0.5 * (ref_hi - ref_lo)
        # Rows in units of the base row's range, shifted so that max(mean) = 0: of order
        # one, so that their powers in the pass neither overflow nor underflow.
        self.unit = float(mu.max() - mu.min())
        self.mu_n = (mu - mu.max()) / self.unit

    def new_sums(self, P: int, J: int) -> dict[str, torch.Tensor]:
        """An empty record of the pass's sums for P x J rows (see :meth:`sums`)."""
        dt, dev = self.mu.dtype, self.mu.device
        K = _SERIES_ORDER
        out = {"t": torch.empty(K + 1, P, J, dtype=dt, device=dev)}
        out["q"] = torch.empty(K, P, J, dtype=dt, device=dev)
        for name in ("inv_eta", "span"):
            out[name] = torch.empty(P, J, dtype=dt, device=dev)
        return out

    def sums(
        self,
        directions: torch.Tensor,
        steps: torch.Tensor,
        out: dict[str, torch.Tensor],
        j0: int = 0,
        scratch: dict[str, Any] | None = None,
    ) -> None:
        """The pass over the rows of directions (J, N) and steps (P, J), into columns
        ``j0 : j0 + J`` of ``out`` (a :meth:`new_sums` record), in cache-sized blocks
        on the calling thread; ``scratch``: a dict to keep the block buffers in."""
        start = self.start
        assert start is not None
        G, S = directions, steps
        P, J = S.shape
        N = G.shape[1]
        dt, dev = G.dtype, G.device
        K = _SERIES_ORDER
        S_n = S / self.unit
        scratch = {} if scratch is None else scratch
        cols = max(1, _block_elements(dev) // (P * N))
        for b0 in range(0, J, cols):
            b1 = min(b0 + cols, J)
            ie = torch.div(self.unit, start.of(G[b0:b1], S[:, b0:b1]))  # (P, jb)
            n_el = P * (b1 - b0) * N
            bufs = scratch.get("reps_rows")
            if bufs is None or bufs[0].numel() < n_el or bufs[0].dtype != dt:
                bufs = scratch["reps_rows"] = [
                    torch.empty(n_el, dtype=dt, device=dev) for _ in "ab"
                ]
            rows = bufs[0][:n_el].view(P, b1 - b0, N)
            torch.addcmul(self.mu_n, S_n[:, b0:b1, None], G[None, b0:b1, :], out=rows)
            tb = torch.empty(K + 1, P * (b1 - b0), dtype=dt, device=dev)
            qb = torch.empty(K, P * (b1 - b0), dtype=dt, device=dev)
            buf = bufs[1][:n_el].view(-1, N)
            sp = _moment_pass(rows.view(-1, N), ie.view(-1), self.ref, buf, tb, qb)
            c = slice(j0 + b0, j0 + b1)
            out["t"][:, :, c] = tb.view(K + 1, P, -1)
            out["q"][:, :, c] = qb.view(K, P, -1)
            out["inv_eta"][:, c] = ie
            out["span"][:, c] = sp.view(P, -1)

    def finish(
        self,
        sums: dict[str, torch.Tensor],
        steps: torch.Tensor,
        directions_of: Callable[[torch.Tensor], torch.Tensor],
    ) -> torch.Tensor:
        """The (P, J) divergences from the sums of every row (a filled :meth:`new_sums`).

        ``directions_of(j)`` gives the direction rows ``(len(j), N)`` of columns ``j``
        (a long tensor), for the few rows that need a second pass or the general solver.
        Raises ValueRangeError where a row was not finite (non-finite directions).
        """
        K = _SERIES_ORDER
        P, J = steps.shape
        dt, dev = self.mu.dtype, self.mu.device
        if not bool(torch.isfinite(sums["span"]).all()):
            raise ValueRangeError("directions: expected finite values, got NaN/inf entries")
        flat = P * J
        t, q = sums["t"].view(K + 1, flat), sums["q"].view(K, flat)
        inv_eta, span = sums["inv_eta"].view(flat), sums["span"].view(flat)
        S_n = steps / self.unit
        kl_f = torch.full((flat,), self.kl_const, dtype=dt, device=dev)
        rows = (span > 0).nonzero().squeeze(-1)  # rows of equal rewards keep kl_const
        powers = torch.arange(K + 1, dtype=dt, device=dev)[:, None]
        a_left = inv_eta[rows] * span[rows]
        for round_ in range(2):
            if rows.numel() == 0:
                return kl_f.view(P, J)
            # in units of each row's own range (as _series_solve takes them)
            sp = span[rows]
            scale = sp[None, :].pow(powers)
            a0 = inv_eta[rows] * sp
            kl_r, a_r, ok = _series_solve(
                t[:, rows] / scale,
                q[:, rows] / scale[:K],
                a0,
                self.log_n,
                self.eps,
                self.ref_shift,
                self.ref_bound,
                self.tol,
            )
            kl_f[rows[ok]] = kl_r[ok]
            # a warm start for what is left: the series' estimate where it stayed in range
            good = torch.isfinite(a_r) & (a_r > 0)
            a_next = torch.where(good, torch.minimum(torch.maximum(a_r, 0.25 * a0), 4.0 * a0), a0)
            rows, a_left = rows[~ok], a_next[~ok]
            if round_ == 1 or rows.numel() == 0:
                break
            # a second pass at the improved temperature for the rows not yet certified
            again = self._rows(directions_of, S_n, rows, J)
            ie = a_left / span[rows]
            t_r = torch.empty(K + 1, rows.numel(), dtype=dt, device=dev)
            q_r = torch.empty(K, rows.numel(), dtype=dt, device=dev)
            sp = _moment_pass(again, ie, self.ref, torch.empty_like(again), t_r, q_r)
            t[:, rows], q[:, rows], inv_eta[rows], span[rows] = t_r, q_r, ie, sp
        if rows.numel():
            u0 = -torch.log(a_left)  # log eta in units of each row's range
            kl_f[rows] = self._exact(self._rows(directions_of, S_n, rows, J), u0)
        return kl_f.view(P, J)

    def kl(
        self, directions: torch.Tensor, steps: torch.Tensor, threads: int | None = None
    ) -> torch.Tensor:
        """``KL(gamma(mean + steps[p, j] directions[j]) || gamma(mean))``, (P, J) nats.

        Args:
            directions: (J, N) float64 on the mean's device (non-finite entries raise).
            steps: (P, J) float64, finite.
            threads: workers to share the blocks of columns among
                (:func:`arl_wrappers._parallel.run_blocks`; default the torch threads;
                inline when called on a worker).
        """
        G, S = directions.contiguous(), steps
        _check_finite(S, "steps")
        P, J = S.shape
        N = G.shape[1]
        dt, dev = G.dtype, G.device
        if P * J == 0:
            return torch.zeros(P, J, dtype=dt, device=dev)
        cols = max(1, _block_elements(dev) // (P * N))
        n_blocks = -(-J // cols)
        on_cpu = dev.type == "cpu"
        if self.start is None:
            kl = torch.empty(P, J, dtype=dt, device=dev)

            def exact_block(b: int, scratch: dict[str, Any]) -> None:
                j0, j1 = b * cols, min((b + 1) * cols, J)
                R = torch.addcmul(self.mu, S[:, j0:j1, None], G[None, j0:j1, :]).view(-1, N)
                if not bool(torch.isfinite(R.amax()) & torch.isfinite(R.amin())):
                    raise ValueRangeError("directions: expected finite values, got NaN/inf entries")
                kl[:, j0:j1] = self._exact(R, None).view(P, -1)

            _parallel.run_blocks(n_blocks, exact_block, on_cpu, threads)
            return kl
        out = self.new_sums(P, J)

        def block(b: int, scratch: dict[str, Any]) -> None:
            j0, j1 = b * cols, min((b + 1) * cols, J)
            self.sums(G[j0:j1], S[:, j0:j1], out, j0, scratch)

        _parallel.run_blocks(n_blocks, block, on_cpu, threads)
        return self.finish(out, S, lambda j: G[j])

    def _rows(
        self,
        directions_of: Callable[[torch.Tensor], torch.Tensor],
        S_n: torch.Tensor,
        rows: torch.Tensor,
        J: int,
    ) -> torch.Tensor:
        """The flat rows ``p J + j`` of the (P J, N) fantasised rewards, base-range units."""
        p_i, j_i = rows // J, rows % J
        return torch.addcmul(self.mu_n, S_n[p_i, j_i][:, None], directions_of(j_i))

    def _exact(self, R: torch.Tensor, u0: torch.Tensor | None) -> torch.Tensor:
        """The general solver's divergences of rows ``R`` (overwritten), (B,)."""
        return _kl_solution(
            R, u0, self.eps, self.log_eta_min, self.tol, self.max_iter, self.log_ref, self.kl_const
        )


def reps_rank_one_kl(
    mean: Any,
    directions: Any,
    steps: Any,
    epsilon: float,
    *,
    eta_min: float = DEFAULT_ETA_MIN,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> torch.Tensor:
    """REPS divergences of rank-one perturbed rewards: what EPD takes (paper Eq. 6).

    ``KL(gamma(mean + steps[p, j] * directions[j]) || gamma(mean))`` for every ``(p, j)``,
    ``gamma`` the episodic REPS weights (:func:`reps_weights`) with bound ``epsilon``.
    Same result as building the ``P J`` reward rows and comparing their
    :func:`reps_log_weights` with the base row's, but fused: each row starts from the
    second-order change of ``eta`` along its direction (:class:`_RankOneStart`, five
    matrix-vector products per block of directions), one pass over the row takes its
    sums at that temperature up to order ``_SERIES_ORDER``, and the solve is finished
    on the row's Taylor series in the inverse temperature, whose remainder is bounded
    (:func:`_series_solve`), so a typical row costs one exponential per sample. Rows the
    bound does not certify take another such pass at the improved temperature, and
    what is left after that (bound inactive, far-off starts) goes to the general
    solver. On CPU the blocks of rows are shared among ``torch.get_num_threads()``
    worker threads (:mod:`arl_wrappers._parallel`). See :class:`RankOneSolver` to
    reuse the base row's solve over several calls.

    Args:
        mean: (N,) base rewards (e.g. the GP posterior means of the policy samples).
        directions: (J, N) perturbation directions (rows of the GP gain matrix).
        steps: (P, J) step lengths along each direction (the fantasised rating offsets),
            in reward units per direction unit.
        epsilon: the KL bound, > 0 (nats).
        eta_min: lower bound on ``eta`` in units of each row's reward range.
        tol: convergence tolerance on ``|log KL(w||u) - log epsilon|`` (default 1e-10:
            the divergences are then exact to ~1e-10 relative).
        max_iter: maximum solver iterations.

    Returns:
        (P, J) divergences in nats (>= 0), float64 on ``mean``'s device.

    Raises:
        ShapeError: shapes do not match.
        ValueRangeError: non-finite inputs, ``epsilon``/``eta_min``/``tol`` not > 0,
            ``max_iter`` not an integer >= 1.
    """
    mu = _as_tensor(mean, "mean")
    if mu.ndim != 1 or mu.shape[0] == 0:
        raise ShapeError(f"mean: expected shape (N,) with N >= 1, got {tuple(mu.shape)}")
    N = mu.shape[0]
    G = _as_tensor(directions, "directions", mu.device)
    if G.ndim != 2 or G.shape[1] != N:
        raise ShapeError(f"directions: expected shape (J, {N}), got {tuple(G.shape)}")
    S = _as_tensor(steps, "steps", mu.device)
    if S.ndim != 2 or S.shape[1] != G.shape[0]:
        raise ShapeError(f"steps: expected shape (P, {G.shape[0]}), got {tuple(S.shape)}")
    _check_finite(mu, "mean")
    _check_finite(S, "steps")
    eps = check_positive(epsilon, "epsilon")
    eta_min_f = _check_eta_min(eta_min)
    tol_f = check_positive(tol, "tol")
    n_iter = _check_iter(max_iter, "max_iter")
    if S.numel() == 0:
        return torch.zeros(S.shape, dtype=mu.dtype, device=mu.device)
    with _parallel.caller_on_one_thread(mu.device.type == "cpu") as threads:
        return RankOneSolver(mu, eps, eta_min_f, tol_f, n_iter).kl(G, S, threads)


def rank_one_solver(
    mean: Any,
    epsilon: float,
    *,
    eta_min: float = DEFAULT_ETA_MIN,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> RankOneSolver:
    """A :class:`RankOneSolver` around ``mean`` (N,): :func:`reps_rank_one_kl`'s work that
    does not depend on the directions, done once (arguments as there, checked).

    Its :meth:`RankOneSolver.kl` then takes blocks ``(directions (J, N) float64 on the
    mean's device, steps (P, J) float64)`` from any thread, so a caller can compute
    the directions block by block (EPD: on the worker threads).
    """
    mu = _as_tensor(mean, "mean")
    if mu.ndim != 1 or mu.shape[0] == 0:
        raise ShapeError(f"mean: expected shape (N,) with N >= 1, got {tuple(mu.shape)}")
    _check_finite(mu, "mean")
    eps = check_positive(epsilon, "epsilon")
    return RankOneSolver(
        mu,
        eps,
        _check_eta_min(eta_min),
        check_positive(tol, "tol"),
        _check_iter(max_iter, "max_iter"),
    )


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


# --------------------------------------------------------------------------------------
# contextual REPS
# --------------------------------------------------------------------------------------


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
    n_iter = _check_iter(max_iter, "max_iter")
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
