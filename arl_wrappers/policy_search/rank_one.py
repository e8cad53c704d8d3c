"""EPD's rank-one REPS fantasies: one dual per fantasised reward row, solved in blocks.

The solver behind :meth:`REPSUpdate.rank_one_kl` and EPD (docs/algorithms.md §9.6).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from arl_wrappers import _parallel
from arl_wrappers._validation import check_int, check_positive
from arl_wrappers.errors import ShapeError, ValueRangeError
from arl_wrappers.policy_search.reps import (
    DEFAULT_ETA_MIN,
    _as_tensor,
    _check_eta_min,
    _check_finite,
    _normalise_rows,
    _solve_log_eta,
    reps_log_weights,
)

__all__ = ["RankOneSolver", "rank_one_solver", "reps_rank_one_kl"]

_LOG2E = 1.0 / math.log(2.0)

#: elements of one block of reward rows in :func:`reps_rank_one_kl` (2 MiB of float64:
#: the rows and the pass's scratch buffer stay in cache through the pass)
_BLOCK_ELEMENTS = 2**18
#: the same off CPU, where no cache is to be kept in and each operation costs a launch
_GPU_BLOCK_ELEMENTS = 2**23
#: direction entries (rows x N) that one start computation of :meth:`RankOneSolver.sums`
#: takes at once on CPU (4 MiB of float64: its five passes over them stay in cache)
_START_ELEMENTS = 2**19
#: highest moment ``sum e r^k`` one pass of :func:`reps_rank_one_kl` takes (the order of
#: the series its solve is finished on, :func:`_series_solve`; >= 2). With the
#: second-order start, 5 certifies every row of the EPD benchmark's problems at once.
_SERIES_ORDER = 5
#: Newton steps of the series solve
_SERIES_STEPS = 3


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

    def of(
        self, directions: torch.Tensor, steps: torch.Tensor, sq: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Start temperatures (P, J), reward units, for directions (J, N), steps (P, J);
        ``sq``: optional scratch of at least ``J N`` elements (the squared directions)."""
        V = self.var
        eg = torch.mv(directions, self.w)
        C = torch.mv(directions, self.wx)
        k_xxg = torch.mv(directions, self.wxx).sub_(eg, alpha=V)
        if sq is None:
            sq = directions * directions
        else:
            sq = torch.mul(directions, directions, out=sq[: directions.numel()].view_as(directions))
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
        # The start in groups of blocks of about _START_ELEMENTS direction entries: per
        # block its many small operations would cost more than their arithmetic, and
        # over a whole chunk its passes would stream the directions from memory.
        group = max(cols, _START_ELEMENTS // (N * cols) * cols)
        sq = scratch.get("reps_sq")
        n_sq = min(group, J) * N
        if sq is None or sq.numel() < n_sq or sq.dtype != dt:
            sq = scratch["reps_sq"] = torch.empty(n_sq, dtype=dt, device=dev)
        for g0 in range(0, J, group):
            g1 = min(g0 + group, J)
            ie_g = torch.div(self.unit, start.of(G[g0:g1], S[:, g0:g1], sq))  # (P, jg)
            out["inv_eta"][:, j0 + g0 : j0 + g1] = ie_g
            for b0 in range(g0, g1, cols):
                b1 = min(b0 + cols, g1)
                ie = ie_g[:, b0 - g0 : b1 - g0]  # (P, jb)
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
                sp = _moment_pass(rows.view(-1, N), ie.reshape(-1), self.ref, buf, tb, qb)
                c = slice(j0 + b0, j0 + b1)
                out["t"][:, :, c] = tb.view(K + 1, P, -1)
                out["q"][:, :, c] = qb.view(K, P, -1)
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
    n_iter = check_int(max_iter, "max_iter", error=ValueRangeError)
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
        check_int(max_iter, "max_iter", error=ValueRangeError),
    )
