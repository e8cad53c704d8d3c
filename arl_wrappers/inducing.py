"""Inducing points and the weight-space posterior of a low-rank GP (docs/algorithms.md §12)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = ["LowRankPosterior", "greedy_inducing", "low_rank_posterior"]

#: relative residual variance below which the greedy selection stops early
RESIDUAL_TOL = 1e-10


def greedy_inducing(
    points: torch.Tensor,
    kernel: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    m: int,
    prior_variance: float,
) -> torch.Tensor:
    """Indices of up to ``m`` inducing points among ``points``: greedy pivoted Cholesky.

    Each step takes the point whose variance is least explained by those already
    taken (the largest diagonal of k − Q), so the points cover the data where the
    kernel sees it as distinct; it stops early when every residual is below
    ``RESIDUAL_TOL · prior_variance``. Written here (not linear_operator's
    ``pivoted_cholesky``) because that one forms the n × n kernel; this forms m rows.

    Args:
        points: ``(n, d)`` candidate inputs (the model's scaled rated outcomes).
        kernel: ``k(a, b) -> (len(a), len(b))`` the prior covariance.
        m: the largest number of points to return.
        prior_variance: k(x, x), the same for every x (a stationary kernel).

    Returns:
        ``(M,)`` int64 indices, M ≤ min(m, n), in the order they were chosen.
    """
    n = points.shape[0]
    m = min(int(m), n)
    residual = torch.full((n,), float(prior_variance), dtype=points.dtype, device=points.device)
    rows = torch.empty(m, n, dtype=points.dtype, device=points.device)
    chosen: list[int] = []
    for j in range(m):
        i = int(torch.argmax(residual))
        pivot = float(residual[i])
        if pivot <= RESIDUAL_TOL * prior_variance:
            break
        row = kernel(points[i : i + 1], points)[0]
        if j:
            row.sub_(rows[:j, i] @ rows[:j])
        row.div_(pivot**0.5)
        rows[j] = row
        residual.sub_(row * row)
        residual[i] = -1.0  # never again
        chosen.append(i)
    return torch.tensor(chosen, dtype=torch.long, device=points.device)


@dataclass
class LowRankPosterior:
    """The posterior of f(x) = φ(x)ᵀ w, w ~ N(0, I), from y = Φ w + ε, ε ~ N(0, β I).

    With φ(x) = L_Z⁻¹ k(Z, x) (L_Z L_Zᵀ = K_ZZ) this is the deterministic training
    conditional (DTC, subset of regressors for the mean): at an input x with
    cross-covariance k_x = k(Z, x) ``(M,)``,

        mean(x) = k_xᵀ a,      cov(x, x') = k(x, x') − (R k_x)ᵀ (R k_x'),

    so a caller keeps its exact prior k(x, x') and replaces the exact factor
    L⁻¹ k(X, x) by ``R k_x``: far from the data the variance returns to the prior.

    Attributes:
        weights: a ``(M,)``, the mean's coefficients on k(Z, ·).
        root: R ``(M, M)``, the variance reduction's root on k(Z, ·).
    """

    weights: torch.Tensor
    root: torch.Tensor


def low_rank_posterior(
    kzz: torch.Tensor, kzx: torch.Tensor, y: torch.Tensor, noise: float, jitter: float = 1e-8
) -> LowRankPosterior:
    """The DTC posterior of ``y`` ``(n,)`` given M inducing points, in O(n M²).

    Args:
        kzz: K_ZZ ``(M, M)``, the prior covariance of the inducing points.
        kzx: k(Z, X) ``(M, n)``, their covariance with the observed inputs.
        y: ``(n,)`` observations (prior mean removed).
        noise: β > 0, the observation-noise variance.
        jitter: added to K_ZZ's diagonal, relative to its largest entry.

    Returns:
        :class:`LowRankPosterior`. In weight space, Φ = (L_Z⁻¹ K_ZX)ᵀ and
        Φᵀ Φ / β = U Λ Uᵀ: the posterior of w is N(U (I + Λ)⁻¹ Uᵀ Φᵀ y / β,
        U (I + Λ)⁻¹ Uᵀ), so a = L_Z⁻ᵀ U (I + Λ)⁻¹ Uᵀ Φᵀ y / β and
        R = diag(√(λ / (1 + λ))) Uᵀ L_Z⁻¹ (I − Σ_w = U Λ (I + Λ)⁻¹ Uᵀ).
    """
    m = kzz.shape[0]
    eye = torch.eye(m, dtype=kzz.dtype, device=kzz.device)
    chol = torch.linalg.cholesky(0.5 * (kzz + kzz.T) + jitter * float(kzz.diagonal().max()) * eye)
    phi_t = torch.linalg.solve_triangular(chol, kzx, upper=False)  # Φᵀ (M, n)
    gram = phi_t @ phi_t.T / noise
    lam, u = torch.linalg.eigh(0.5 * (gram + gram.T))
    lam = lam.clamp_min(0.0)
    w = u @ ((u.T @ (phi_t @ y)) / (1.0 + lam)) / noise
    weights = torch.linalg.solve_triangular(chol.T, w[:, None], upper=True)[:, 0]
    inv_chol = torch.linalg.solve_triangular(chol, eye, upper=False)
    root = (lam / (1.0 + lam)).sqrt()[:, None] * (u.T @ inv_chol)
    return LowRankPosterior(weights, root)
