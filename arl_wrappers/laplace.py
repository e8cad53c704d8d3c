"""Laplace posterior over linear functionals of f: ratings (Gaussian) and comparisons (probit).

The maths, and why Laplace rather than EP: docs/comparisons.md. Everything here works in
the reward model's internal units on plain tensors; the model builds the kernel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = [
    "Sites",
    "evidence",
    "gaussian_sites",
    "laplace_mode",
    "log_likelihood",
    "moment_matched_site",
    "probit_terms",
]

_LOG_2PI = math.log(2.0 * math.pi)
#: smallest curvature W of a site (a site with W below it carries no information)
_MIN_W = 1e-12


#: below z = −_SERIES_T, φ(z)/Φ(z) and z + φ(z)/Φ(z) come from their asymptotic series
#: (directly, z + φ/Φ sums two nearly opposite terms and loses log10(t²) digits)
_SERIES_T = 20.0
#: coefficients of z + φ(z)/Φ(z) = Σ_k c_k t^−(2k+1) at z = −t → −∞ (relative error
#: below 5e-14 for t >= 20, checked against mpmath; the direct form is off by ~1e-11 there)
_SERIES = (1.0, -2.0, 10.0, -74.0, 706.0, -8162.0, 110410.0, -1708394.0)


def _tail_terms(
    x: torch.Tensor, ratio: torch.Tensor, x_plus_ratio: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(φ(x)/Φ(x), x + φ(x)/Φ(x)) from the asymptotic series where x < −_SERIES_T, the
    given direct values elsewhere (there the direct ratio is a difference of two huge
    logs, and x + ratio the sum of two nearly opposite terms)."""
    t = torch.clamp(-x, min=_SERIES_T)  # the series only sees t >= T (finite gradients)
    u = 1.0 / (t * t)
    series = torch.zeros_like(t)
    for c in reversed(_SERIES):
        series = series * u + c
    series = series / t
    far = x < -_SERIES_T
    return torch.where(far, t + series, ratio), torch.where(far, series, x_plus_ratio)


def probit_terms(z: torch.Tensor, label: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """log p, d log p / dz and −d² log p / dz² of l log Φ(z) + (1 − l) log Φ(−z).

    ``label`` l is 1 (a preferred), 0 (b preferred) or 0.5 (equal: half of each, the
    soft label of Bradley–Terry style preference learning). All ``(n,)``, stable for
    large |z| (ratios φ/Φ through log Φ; beyond |z| = _SERIES_T the ratio and the
    curvature's z + φ/Φ by their asymptotic series).
    """
    log_pos = torch.special.log_ndtr(z)
    log_neg = torch.special.log_ndtr(-z)
    log_phi = -0.5 * z * z - 0.5 * _LOG_2PI
    r_pos = torch.exp(log_phi - log_pos)  # φ(z)/Φ(z)
    r_neg = torch.exp(log_phi - log_neg)  # φ(z)/Φ(−z)
    logp = label * log_pos + (1.0 - label) * log_neg
    if not bool((z.abs() > _SERIES_T).any()):  # the direct forms (the usual case)
        grad = label * r_pos - (1.0 - label) * r_neg
        curv = label * r_pos * (z + r_pos) + (1.0 - label) * r_neg * (r_neg - z)
        return logp, grad, curv
    r_pos, zr_pos = _tail_terms(z, r_pos, z + r_pos)
    r_neg, zr_neg = _tail_terms(-z, r_neg, r_neg - z)
    grad = label * r_pos - (1.0 - label) * r_neg
    curv = label * r_pos * zr_pos + (1.0 - label) * r_neg * zr_neg
    return logp, grad, curv


@dataclass
class Sites:
    """The likelihood of n observations of linear functionals u of f (internal units).

    Attributes:
        is_rating: ``(n,)`` bool; a rating observes t ~ N(u, noise).
        target: ``(n,)`` the rating t (ignored for comparisons).
        noise: ``(n,)`` a rating's noise variance β; a comparison's 2 β_c, so that
            P(a ≻ b) = Φ((u + delta) / √noise) with u = f_a − f_b.
        label: ``(n,)`` a comparison's label (ignored for ratings).
        delta: ``(n,)`` a comparison's difference of prior means (ignored for ratings).
    """

    is_rating: torch.Tensor
    target: torch.Tensor
    noise: torch.Tensor
    label: torch.Tensor
    delta: torch.Tensor

    def __len__(self) -> int:
        return int(self.is_rating.shape[0])


def log_likelihood(
    u: torch.Tensor, sites: Sites
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(log p (n,), ∇_u log p (n,), W = −∂²_u log p (n,))`` at the functionals ``u``."""
    r = sites.target - u
    noise = sites.noise
    g_logp = -0.5 * r * r / noise - 0.5 * (torch.log(noise) + _LOG_2PI)
    g_grad = r / noise
    g_w = 1.0 / noise
    c = noise.sqrt()
    z = (u + sites.delta) / c
    p_logp, p_grad, p_curv = probit_terms(z, sites.label)
    rating = sites.is_rating
    logp = torch.where(rating, g_logp, p_logp)
    grad = torch.where(rating, g_grad, p_grad / c)
    w = torch.where(rating, g_w, p_curv / noise)
    return logp, grad, w


def _newton(
    k: torch.Tensor, sites: Sites, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One Newton step (Rasmussen & Williams Alg. 3.1): ``(u_new, a, L)``, u_new = K a.

    B = I + W½ K W½ is factored, never K: K may be singular (a comparison a − c is
    the sum of a − b and b − c).
    """
    _, grad, w = log_likelihood(u, sites)
    sw = w.clamp_min(_MIN_W).sqrt()
    n = k.shape[0]
    b_mat = torch.eye(n, dtype=k.dtype, device=k.device) + sw[:, None] * k * sw[None, :]
    chol = torch.linalg.cholesky(b_mat)
    b = w * u + grad
    rhs = (sw * (k @ b))[:, None]
    a = b - sw * torch.cholesky_solve(rhs, chol)[:, 0]
    return k @ a, a, chol


def _gaussian_alpha(k: torch.Tensor, sites: Sites) -> tuple[torch.Tensor, torch.Tensor]:
    """``((K + diag β)⁻¹ t (n,), its Cholesky factor (n, n))`` for ratings-only sites."""
    chol = torch.linalg.cholesky(k + torch.diag_embed(sites.noise))
    alpha = torch.cholesky_solve(sites.target[:, None], chol)[:, 0]
    return alpha, chol


def _objective(u: torch.Tensor, a: torch.Tensor, sites: Sites) -> torch.Tensor:
    """Ψ(u) = log p(y | u) − ½ uᵀK⁻¹u with K⁻¹u = a."""
    logp, _, _ = log_likelihood(u, sites)
    return logp.sum() - 0.5 * (a * u).sum()


def laplace_mode(
    k: torch.Tensor,
    sites: Sites,
    start: torch.Tensor | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> torch.Tensor:
    """The posterior mode û of the functionals, ``(n,)`` (no gradient).

    Newton's method with step halving; converged when no functional moves by more
    than ``tol`` (relative). The log likelihood is concave in u, so the mode is unique.
    """
    with torch.no_grad():
        n = k.shape[0]
        if n and bool(sites.is_rating.all()):  # Gaussian: the mode is the posterior mean
            return k @ _gaussian_alpha(k, sites)[0]
        warm = start is not None and start.shape == (n,)  # a stale start (other n): cold
        u = start.clone() if warm else torch.zeros(n, dtype=k.dtype, device=k.device)
        # Ψ at u needs a = K⁻¹u; track (u, a) pairs produced by Newton steps
        u_new, a_new, _ = _newton(k, sites, u)
        best_u, best_a = u_new, a_new
        best = float(_objective(u_new, a_new, sites))
        for _ in range(max_iter):
            u_next, a_next, _ = _newton(k, sites, best_u)
            value = float(_objective(u_next, a_next, sites))
            step = 1.0
            while not value >= best and step > 1e-6:  # step halving (also on NaN)
                step *= 0.5
                u_try = best_u + step * (u_next - best_u)
                a_try = best_a + step * (a_next - best_a)
                value = float(_objective(u_try, a_try, sites))
                if value >= best:
                    u_next, a_next = u_try, a_try
            if not value >= best:
                break
            change = float((u_next - best_u).abs().max()) if n else 0.0
            done = change <= tol * (1.0 + float(u_next.abs().max())) if n else True
            best_u, best_a, best = u_next, a_next, value
            if done:
                break
        return best_u


def evidence(k: torch.Tensor, sites: Sites, mode: torch.Tensor | None) -> torch.Tensor:
    """The Laplace approximation of log p(y | θ) (R&W Eq. 3.32), differentiable in θ.

    ``k`` and ``sites`` carry θ's graph; ``mode`` is û (detached; unused, and may be
    None, when every site is a rating). One Newton step from
    û gives the mode's derivative in θ exactly (Newton's map has zero Jacobian at its
    fixed point), so the gradient includes the implicit term of log|B| through W(û).
    For ratings only it is the exact log marginal likelihood, computed as such (one
    Cholesky factor of K + diag(β) instead of a Newton step and two factors).
    """
    n = k.shape[0]
    if n and bool(sites.is_rating.all()):
        alpha, chol = _gaussian_alpha(k, sites)
        return (
            -0.5 * (sites.target * alpha).sum()
            - torch.log(chol.diagonal()).sum()
            - 0.5 * n * _LOG_2PI
        )
    if mode is None:
        raise ValueError("evidence: comparisons need the Laplace mode")
    u, a, _ = _newton(k, sites, mode.detach())
    logp, _, w = log_likelihood(u, sites)
    sw = w.clamp_min(_MIN_W).sqrt()
    b_mat = torch.eye(n, dtype=k.dtype, device=k.device) + sw[:, None] * k * sw[None, :]
    chol = torch.linalg.cholesky(b_mat)
    return logp.sum() - 0.5 * (a * u).sum() - torch.log(chol.diagonal()).sum()


def gaussian_sites(u: torch.Tensor, sites: Sites) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-targets and pseudo-noises ``(n,), (n,)`` of the Laplace posterior at mode ``u``.

    The Laplace posterior equals the exact GP posterior of observations ỹ = u + ∇/W
    with noise variances 1/W: a rating keeps (t, β); a comparison becomes a Gaussian
    observation of f_a − f_b. Prediction, fantasies and EPD then run on one Cholesky
    factor as for ratings alone.
    """
    _, grad, w = log_likelihood(u, sites)
    w = w.clamp_min(_MIN_W)
    target = torch.where(sites.is_rating, sites.target, u + grad / w)
    noise = torch.where(sites.is_rating, sites.noise, 1.0 / w)
    return target, noise


_GH_POINTS = 64


def moment_matched_site(
    mean: torch.Tensor,
    var: torch.Tensor,
    noise: torch.Tensor | float,
    label: torch.Tensor,
    delta: torch.Tensor | float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The Gaussian site of one comparison answer given the predictive N(mean, var) of u.

    Matches the first two moments of N(u; mean, var) · p(label | u) (assumed-density
    filtering, one EP step); closed form for labels 0 and 1, adaptive Gauss–Hermite for
    0.5 (:func:`_tie_moments`). ``noise`` and ``delta``: ``(n,)`` or scalars.

    Returns:
        ``(target, site_noise, new_mean)``, each ``(n,)``: a Gaussian observation
        ``target`` of u with variance ``site_noise`` moves u's mean to ``new_mean``.
    """
    kw = {"dtype": mean.dtype, "device": mean.device}
    delta = torch.as_tensor(delta, **kw).expand_as(mean)
    noise = torch.as_tensor(noise, **kw).expand_as(mean)
    s = (noise + var).sqrt()
    z = (mean + delta) / s
    _, grad, curv = probit_terms(z, label)
    new_mean = mean + var * grad / s
    new_var = var - var * var * curv / (s * s)
    half = label == 0.5
    if bool(half.any()):
        m1, m2 = _tie_moments(mean, var, noise, delta)
        new_mean = torch.where(half, m1, new_mean)
        new_var = torch.where(half, m2, new_var)
    new_var = torch.minimum(new_var, var * (1.0 - 1e-12)).clamp_min(var * 1e-12)
    tau = 1.0 / new_var - 1.0 / var
    site_noise = 1.0 / tau
    target = (new_mean / new_var - mean / var) / tau
    return target, site_noise, new_mean


def _tie_moments(
    mean: torch.Tensor, var: torch.Tensor, noise: torch.Tensor, delta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance ``(n,), (n,)`` of N(u; mean, var) · √(Φ(z) Φ(−z)), z = (u + δ)/√noise.

    No closed form: Gauss–Hermite centred on the tilted density's mode and scaled by
    its curvature there (adaptive quadrature). Nodes spread over the prior N(mean, var)
    miss the tilted mass when √noise ≪ √var (its width is about √noise).
    """
    half = torch.full_like(mean, 0.5)
    c = noise.sqrt()
    # start: N(mean, var) times the tie likelihood's Gaussian fit at its peak u = −δ
    # (curvature 2/(π noise) there); the log density is concave, Newton converges
    w_peak = 2.0 / (math.pi * noise)
    u = (mean / var - delta * w_peak) / (1.0 / var + w_peak)
    for _ in range(50):
        _, g, h = probit_terms((u + delta) / c, half)
        step = (g / c - (u - mean) / var) / (1.0 / var + h / noise)
        u = u + step
        if bool((step.abs() <= 1e-13 * (1.0 + u.abs())).all()):
            break
    _, _, h = probit_terms((u + delta) / c, half)
    sd = (1.0 / var + h / noise).rsqrt()
    x, wts = _hermite(mean.dtype, mean.device)
    pts = u[:, None] + sd[:, None] * x[None, :]  # (n, G)
    zz = (pts + delta[:, None]) / c[:, None]
    logp, _, _ = probit_terms(zz, torch.full_like(zz, 0.5))
    # density / N(x; 0, 1) at the nodes, as log weights
    lw = logp - 0.5 * (pts - mean[:, None]) ** 2 / var[:, None] + 0.5 * x[None, :] ** 2
    p = torch.softmax(lw + torch.log(wts)[None, :], dim=1)
    m1 = (p * pts).sum(1)
    m2 = (p * (pts - m1[:, None]) ** 2).sum(1)
    return m1, m2


def _hermite(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes and weights of ∫ N(x; 0, 1) g(x) dx (probabilists' Gauss–Hermite)."""
    import numpy as np

    x, w = np.polynomial.hermite_e.hermegauss(_GH_POINTS)
    w = w / w.sum()
    return torch.as_tensor(x, dtype=dtype, device=device), torch.as_tensor(
        w, dtype=dtype, device=device
    )
