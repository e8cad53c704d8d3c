"""Gaussian search distributions for the episodic REPS agents (NumPy, float64).

Fitted by the weighted maximum-likelihood update of REPS from sample weights.

Rationale and details: docs/policy_search.md §2; equations in docs/algorithms.md
§8.1-§8.2.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular

from arl_wrappers._validation import (
    as_matrix,
    as_vector,
    check_flag,
    check_int,
    check_positive,
)
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

__all__ = ["GaussianPolicy", "LinearGaussianPolicy", "gaussian_kl"]

_LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _as_cov(value: Any, d: int, name: str) -> np.ndarray:
    """Validate a (d, d) symmetric positive-definite matrix; return its Cholesky factor."""
    arr = as_matrix(value, name)
    if arr.shape != (d, d):
        raise ShapeError(f"{name}: expected shape ({d}, {d}), got {arr.shape}")
    scale = float(np.max(np.abs(arr))) if arr.size else 0.0
    if np.max(np.abs(arr - arr.T)) > 1e-10 * max(scale, 1e-300):
        raise ValueRangeError(f"{name}: expected a symmetric matrix")
    arr = 0.5 * (arr + arr.T)
    try:
        return np.linalg.cholesky(arr)
    except np.linalg.LinAlgError as exc:
        raise ValueRangeError(f"{name}: expected a positive-definite matrix") from exc


def _saved_chol(state: dict[str, Any], key: str, chol: np.ndarray) -> np.ndarray:
    """The Cholesky factor a state kept beside its covariance (``state[key]``), checked
    against ``chol`` (the one just computed from that covariance); ``chol`` itself
    where the state has none (older files). Restoring the saved factor makes a
    resumed run the run without the break, bit for bit: a factor recomputed from
    ``L Lᵀ`` may differ from ``L`` in its last bits."""
    if key not in state:
        return chol
    saved = np.asarray(state[key], dtype=np.float64)
    tol = 1e-9 * max(1.0, float(np.abs(chol).max()))
    if (
        saved.shape != chol.shape
        or not np.isfinite(saved).all()
        or np.any(np.triu(saved, 1) != 0.0)
        or np.any(np.diagonal(saved, axis1=-2, axis2=-1) <= 0.0)
        or not np.allclose(saved, chol, rtol=1e-9, atol=tol)
    ):
        raise ConfigurationError(
            f"state[{key!r}]: expected the lower Cholesky factor of the saved covariance"
        )
    return saved.copy()


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ConfigurationError(
            f"rng: expected a numpy.random.Generator (np.random.default_rng(seed)), "
            f"got {type(rng).__name__}"
        )
    return rng


def _normalised_weights(weights: Any, n: int) -> np.ndarray:
    w = as_vector(weights, "weights", length=n)
    if np.any(w < 0):
        raise ValueRangeError("weights: expected non-negative values")
    total = float(w.sum())
    if not total > 0:
        raise ValueRangeError("weights: expected a positive sum, got all zeros")
    return w / total


def _chol_logdet(chol: np.ndarray) -> float:
    return 2.0 * float(np.sum(np.log(np.diag(chol))))


def _solve_lower(chol: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``L x = b`` for lower-triangular ``L`` (b (d,) or (d, m))."""
    return solve_triangular(chol, b, lower=True, check_finite=False)


def _regularised_chol(
    S: np.ndarray, ridge: float, fallback_scale: float
) -> tuple[np.ndarray, float]:
    """Cholesky factor of ``S + lambda I``, ``lambda = ridge * mean(diag S)``.

    ``fallback_scale`` replaces ``mean(diag S)`` when that is 0 (all weighted samples
    equal). ``lambda`` grows tenfold until the factorisation succeeds. Returns
    ``(L, lambda)``.
    """
    S = 0.5 * (S + S.T)
    d = S.shape[0]
    scale = float(np.mean(np.diag(S)))
    if not scale > 0:
        scale = fallback_scale
    lam = ridge * scale
    eye = np.eye(d)
    for _ in range(20):
        try:
            return np.linalg.cholesky(S + lam * eye), lam
        except np.linalg.LinAlgError:
            lam = max(lam * 10.0, 1e-12 * scale, 1e-300)
    raise ValueRangeError("omega: weighted covariance could not be made positive definite")


def _weighted_cov(resid: np.ndarray, p: np.ndarray, unbiased: bool) -> np.ndarray:
    S = (resid * p[:, None]).T @ resid
    if unbiased:
        # Z = 1 - sum p^2 -> 0 as the weights collapse onto one sample (then S -> 0 too);
        # below 1e-12 use plain ML rather than divide 0 by 0.
        z = 1.0 - float(np.sum(p * p))
        if z > 1e-12:
            S = S / z
    return S


def _fit_options(ridge: Any, min_ess: Any) -> tuple[float, float]:
    ridge_f = check_positive(ridge, "ridge", strict=False)
    min_ess_f = check_positive(min_ess, "min_ess", strict=False)
    return ridge_f, min_ess_f


def _kl_terms(
    mean0: np.ndarray, chol0: np.ndarray, mean1: np.ndarray, chol1: np.ndarray
) -> np.ndarray:
    """KL(N(mean0_j, L0 L0^T) || N(mean1_j, L1 L1^T)) for rows j of (m, d) means."""
    d = chol0.shape[0]
    M = _solve_lower(chol1, chol0)  # L1^-1 L0
    trace = float(np.sum(M * M))
    diff = _solve_lower(chol1, (mean1 - mean0).T)  # (d, m)
    maha = np.sum(diff * diff, axis=0)
    return 0.5 * (trace + maha - d + _chol_logdet(chol1) - _chol_logdet(chol0))


def gaussian_kl(mean0: Any, cov0: Any, mean1: Any, cov1: Any) -> float:
    """Closed-form ``KL(N(mean0, cov0) || N(mean1, cov1))`` in nats (float64).

    ``0.5 [tr(cov1^-1 cov0) + (mean1 - mean0)^T cov1^-1 (mean1 - mean0) - d
    + log det cov1 - log det cov0]``, via Cholesky factors.

    Args:
        mean0, mean1: (d,) means.
        cov0, cov1: (d, d) symmetric positive-definite covariances.

    Raises:
        ShapeError: mismatched shapes.
        ValueRangeError: non-finite values or a covariance that is not SPD.
    """
    m0 = as_vector(mean0, "mean0")
    d = m0.shape[0]
    m1 = as_vector(mean1, "mean1", length=d)
    L0 = _as_cov(cov0, d, "cov0")
    L1 = _as_cov(cov1, d, "cov1")
    return float(_kl_terms(m0[None, :], L0, m1[None, :], L1)[0])


# --------------------------------------------------------------------------------------
# GaussianPolicy
# --------------------------------------------------------------------------------------


class GaussianPolicy:
    """Gaussian search distribution ``omega ~ N(mean, cov)`` over ``d`` parameters.

    Args:
        mean: (d,) mean.
        cov: (d, d) symmetric positive-definite covariance (stored as its Cholesky
            factor).
        diagonal: keep the covariance diagonal: :meth:`fit` estimates only the
            weighted variances. With few samples per iteration in many dimensions
            (the five-link task: 50 samples of 100 parameters) the full weighted
            covariance has rank < d and collapses within a few iterations; the
            diagonal estimate does not.

    Example:
        >>> pol = GaussianPolicy(np.zeros(2), np.eye(2))
        >>> omega = pol.sample(100, np.random.default_rng(0))
        >>> w = np.exp(-np.sum((omega - 1.0) ** 2, axis=1))
        >>> _ = pol.fit(omega, w)          # weighted ML update, in place
        >>> pol.mean.shape, pol.cov.shape
        ((2,), (2, 2))
    """

    def __init__(self, mean: Any, cov: Any, diagonal: bool = False) -> None:
        self._mean = as_vector(mean, "mean").copy()
        self.diagonal = check_flag(diagonal, "diagonal")
        cov_m = np.asarray(cov, dtype=np.float64)
        if self.diagonal and cov_m.ndim == 2 and cov_m.shape[0] == cov_m.shape[1]:
            cov_m = np.diag(np.diag(cov_m))
        self._chol = _as_cov(cov_m, self._mean.shape[0], "cov")
        self.last_fit: dict[str, Any] | None = None

    # ---------------------------------------------------------------- properties
    @property
    def dim(self) -> int:
        """Number of parameters ``d``."""
        return int(self._mean.shape[0])

    @property
    def mean(self) -> np.ndarray:
        """(d,) mean (a copy)."""
        return self._mean.copy()

    @property
    def cov(self) -> np.ndarray:
        """(d, d) covariance ``L L^T``."""
        return self._chol @ self._chol.T

    @property
    def chol(self) -> np.ndarray:
        """(d, d) lower Cholesky factor ``L`` of the covariance (a copy)."""
        return self._chol.copy()

    def __repr__(self) -> str:
        return f"GaussianPolicy(dim={self.dim})"

    # ---------------------------------------------------------------- distribution
    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` parameter vectors, (n, d), from ``rng`` (a NumPy Generator)."""
        n = check_int(n, "n", 0, error=ValueRangeError)
        rng = _check_rng(rng)
        z = rng.standard_normal((n, self.dim))
        return self._mean[None, :] + z @ self._chol.T

    def log_prob(self, omega: Any) -> np.ndarray:
        """Log-density of ``omega`` (n, d) (a single (d,) vector counts as one row): (n,)."""
        x = as_matrix(omega, "omega", dim=self.dim)
        diff = _solve_lower(self._chol, (x - self._mean[None, :]).T)
        maha = np.sum(diff * diff, axis=0)
        return -0.5 * (maha + self.dim * _LOG_2PI + _chol_logdet(self._chol))

    def entropy(self) -> float:
        """Differential entropy in nats: ``0.5 d (1 + log 2 pi) + 0.5 log det cov``."""
        return 0.5 * self.dim * (1.0 + _LOG_2PI) + 0.5 * _chol_logdet(self._chol)

    def kl(self, other: GaussianPolicy) -> float:
        """Closed-form ``KL(self || other)`` in nats."""
        if not isinstance(other, GaussianPolicy):
            raise ConfigurationError(
                f"other: expected a GaussianPolicy, got {type(other).__name__}"
            )
        if other.dim != self.dim:
            raise ShapeError(f"other: expected dimension {self.dim}, got {other.dim}")
        return float(_kl_terms(self._mean[None], self._chol, other._mean[None], other._chol)[0])

    # ---------------------------------------------------------------- fitting
    def fit(
        self,
        omega: Any,
        weights: Any,
        *,
        unbiased: bool = True,
        ridge: float = 1e-8,
        min_ess: float = 2.0,
    ) -> GaussianPolicy:
        """Weighted maximum-likelihood update from samples and (REPS) weights, in place.

        ``mean = sum_i p_i omega_i``; covariance as in docs/policy_search.md §2.

        Args:
            omega: (n, d) samples.
            weights: (n,) non-negative weights (any scale; normalised internally).
            unbiased: divide by ``Z = 1 - sum p_i^2`` (unbiased weighted estimator)
                instead of ``Z = 1`` (plain ML).
            ridge: jitter relative to the mean variance, ``lambda = ridge *
                mean(diag S)``.
            min_ess: keep the previous covariance when the effective sample size
                ``1 / sum p_i^2`` is below this.

        Returns:
            ``self`` (updated); ``self.last_fit`` holds ``n_eff``, ``cov_updated`` and
            ``jitter``.
        """
        x = as_matrix(omega, "omega", dim=self.dim)
        p = _normalised_weights(weights, x.shape[0])
        ridge_f, min_ess_f = _fit_options(ridge, min_ess)
        n_eff = 1.0 / float(np.sum(p * p))
        mean = p @ x
        updated = n_eff >= min_ess_f
        jitter = 0.0
        chol = self._chol
        if updated:
            S = _weighted_cov(x - mean[None, :], p, unbiased)
            if self.diagonal:
                S = np.diag(np.diag(S))
            fallback = float(np.mean(np.diag(self.cov)))
            chol, jitter = _regularised_chol(S, ridge_f, fallback)
        self._mean, self._chol = mean, chol
        self.last_fit = {"n_eff": n_eff, "cov_updated": updated, "jitter": jitter}
        return self

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """``{"kind": "GaussianPolicy", "mean": (d,), "cov": (d, d), "chol": (d, d),
        "diagonal": bool}`` (``chol``: the factor itself, so that a loaded policy is this
        one bit for bit)."""
        return {
            "kind": "GaussianPolicy",
            "mean": self.mean,
            "cov": self.cov,
            "chol": self.chol,
            "diagonal": self.diagonal,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> GaussianPolicy:
        """Rebuild a policy from :meth:`state_dict` output (arrays or nested lists; a
        state without ``chol`` factors ``cov`` anew)."""
        _check_state(state, "GaussianPolicy", ("mean", "cov"))
        new = cls(state["mean"], state["cov"], diagonal=bool(state.get("diagonal", False)))
        new._chol = _saved_chol(state, "chol", new._chol)
        return new

    def copy(self) -> GaussianPolicy:
        """An independent copy."""
        new = GaussianPolicy.__new__(GaussianPolicy)
        new.diagonal = self.diagonal
        new._mean = self._mean.copy()
        new._chol = self._chol.copy()
        new.last_fit = None if self.last_fit is None else dict(self.last_fit)
        return new


def _check_state(state: Any, kind: str, keys: tuple[str, ...]) -> None:
    if not isinstance(state, dict):
        raise ConfigurationError(f"state: expected a dict, got {type(state).__name__}")
    if state.get("kind", kind) != kind:
        raise ConfigurationError(f"state: expected kind {kind!r}, got {state.get('kind')!r}")
    missing = [k for k in keys if k not in state]
    if missing:
        raise ConfigurationError(f"state: missing keys {missing}")


# --------------------------------------------------------------------------------------
# LinearGaussianPolicy
# --------------------------------------------------------------------------------------


class LinearGaussianPolicy:
    """Linear-Gaussian contextual policy ``omega ~ N(a + A psi, cov)``.

    ``psi`` (k,) are context features supplied by the caller, for example the raw
    context ``s`` itself; the constant term is the separate bias ``a``, so do not
    include a column of ones in ``psi``. Internally ``W = [a, A]`` (d, 1+k) acts on
    ``[1, psi]``.

    Args:
        a: (d,) bias.
        A: (d, k) gain.
        cov: (d, d) symmetric positive-definite covariance (context-independent).
    """

    def __init__(self, a: Any, A: Any, cov: Any) -> None:
        self._a = as_vector(a, "a").copy()
        d = self._a.shape[0]
        A_arr = as_matrix(A, "A", allow_empty=True)
        if A_arr.shape[0] != d:
            raise ShapeError(f"A: expected shape ({d}, k), got {A_arr.shape}")
        self._A = A_arr.copy()
        self._chol = _as_cov(cov, d, "cov")
        self.last_fit: dict[str, Any] | None = None

    # ---------------------------------------------------------------- properties
    @property
    def dim(self) -> int:
        """Number of parameters ``d``."""
        return int(self._a.shape[0])

    @property
    def context_dim(self) -> int:
        """Number of context features ``k``."""
        return int(self._A.shape[1])

    @property
    def a(self) -> np.ndarray:
        """(d,) bias (a copy)."""
        return self._a.copy()

    @property
    def A(self) -> np.ndarray:
        """(d, k) gain (a copy)."""
        return self._A.copy()

    @property
    def W(self) -> np.ndarray:
        """(d, 1+k) stacked ``[a, A]``."""
        return np.concatenate([self._a[:, None], self._A], axis=1)

    @property
    def cov(self) -> np.ndarray:
        """(d, d) covariance."""
        return self._chol @ self._chol.T

    @property
    def chol(self) -> np.ndarray:
        """(d, d) lower Cholesky factor of the covariance (a copy)."""
        return self._chol.copy()

    def __repr__(self) -> str:
        return f"LinearGaussianPolicy(dim={self.dim}, context_dim={self.context_dim})"

    # ---------------------------------------------------------------- distribution
    def _contexts(self, contexts: Any) -> np.ndarray:
        return as_matrix(contexts, "contexts", dim=self.context_dim)

    def mean(self, contexts: Any) -> np.ndarray:
        """Means ``a + A psi`` for contexts (n, k) (one (k,) vector counts as one row): (n, d)."""
        c = self._contexts(contexts)
        return self._a[None, :] + c @ self._A.T

    def sample(self, contexts: Any, rng: np.random.Generator) -> np.ndarray:
        """One draw per context row, (n, d), from ``rng`` (a NumPy Generator)."""
        mu = self.mean(contexts)
        rng = _check_rng(rng)
        z = rng.standard_normal(mu.shape)
        return mu + z @ self._chol.T

    def log_prob(self, omega: Any, contexts: Any) -> np.ndarray:
        """Log-density of ``omega`` (n, d) given ``contexts`` (n, k): (n,)."""
        x = as_matrix(omega, "omega", dim=self.dim)
        mu = self.mean(contexts)
        if mu.shape[0] != x.shape[0]:
            raise ShapeError(
                f"contexts: expected {x.shape[0]} rows (one per omega), got {mu.shape[0]}"
            )
        diff = _solve_lower(self._chol, (x - mu).T)
        maha = np.sum(diff * diff, axis=0)
        return -0.5 * (maha + self.dim * _LOG_2PI + _chol_logdet(self._chol))

    def entropy(self) -> float:
        """Differential entropy of ``pi(omega | s)`` in nats (the same for every context)."""
        return 0.5 * self.dim * (1.0 + _LOG_2PI) + 0.5 * _chol_logdet(self._chol)

    def kl(self, other: LinearGaussianPolicy, contexts: Any) -> np.ndarray:
        """Per-context ``KL(self(.|s) || other(.|s))`` for contexts (n, k): (n,) nats.

        Average it over the sampled contexts for the expected KL.
        """
        if not isinstance(other, LinearGaussianPolicy):
            raise ConfigurationError(
                f"other: expected a LinearGaussianPolicy, got {type(other).__name__}"
            )
        if (other.dim, other.context_dim) != (self.dim, self.context_dim):
            raise ShapeError(
                f"other: expected dimensions ({self.dim}, {self.context_dim}), got "
                f"({other.dim}, {other.context_dim})"
            )
        return _kl_terms(self.mean(contexts), self._chol, other.mean(contexts), other._chol)

    # ---------------------------------------------------------------- fitting
    def fit(
        self,
        omega: Any,
        contexts: Any,
        weights: Any,
        *,
        reg: float = 1e-6,
        unbiased: bool = True,
        ridge: float = 1e-8,
        min_ess: float = 2.0,
    ) -> LinearGaussianPolicy:
        """Weighted ridge-regression ML update, in place (``docs/algorithms.md`` §8.2).

        ``W = argmin sum_i p_i ||omega_i - W [1, psi_i]||^2 + reg ||A||_F^2`` with the
        weights normalised to ``p = w / sum(w)`` (so ``reg`` is relative to a unit total
        weight, in units of ``omega^2 / psi^2``) and the bias row unregularised; solved
        as a least-squares problem with rows scaled by ``sqrt(p_i)``. The covariance is
        then estimated from the residuals of the **new** ``W`` (docs/policy_search.md §2).

        Args:
            omega: (n, d) samples.
            contexts: (n, k) context features of the samples.
            weights: (n,) non-negative weights (any scale).
            reg: ridge strength on ``A`` (>= 0).
            unbiased, ridge, min_ess: covariance options, as in
                :meth:`GaussianPolicy.fit`.

        Returns:
            ``self`` (updated); ``self.last_fit`` holds ``n_eff``, ``cov_updated`` and
            ``jitter``.
        """
        x = as_matrix(omega, "omega", dim=self.dim)
        c = self._contexts(contexts)
        n = x.shape[0]
        if c.shape[0] != n:
            raise ShapeError(f"contexts: expected {n} rows (one per omega), got {c.shape[0]}")
        p = _normalised_weights(weights, n)
        reg_f = check_positive(reg, "reg", strict=False)
        ridge_f, min_ess_f = _fit_options(ridge, min_ess)
        k = self.context_dim
        psi = np.concatenate([np.ones((n, 1)), c], axis=1)  # (n, 1+k)
        sq = np.sqrt(p)[:, None]
        lhs = psi * sq
        rhs = x * sq
        if reg_f > 0 and k > 0:
            reg_rows = np.concatenate([np.zeros((k, 1)), math.sqrt(reg_f) * np.eye(k)], axis=1)
            lhs = np.concatenate([lhs, reg_rows], axis=0)
            rhs = np.concatenate([rhs, np.zeros((k, self.dim))], axis=0)
        Wt, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)  # (1+k, d)
        W = Wt.T
        n_eff = 1.0 / float(np.sum(p * p))
        updated = n_eff >= min_ess_f
        jitter = 0.0
        chol = self._chol
        if updated:
            resid = x - psi @ Wt
            S = _weighted_cov(resid, p, unbiased)
            fallback = float(np.mean(np.diag(self.cov)))
            chol, jitter = _regularised_chol(S, ridge_f, fallback)
        self._a, self._A, self._chol = W[:, 0].copy(), W[:, 1:].copy(), chol
        self.last_fit = {"n_eff": n_eff, "cov_updated": updated, "jitter": jitter}
        return self

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """``{"kind": "LinearGaussianPolicy", "a": (d,), "A": (d, k), "cov": (d, d),
        "chol": (d, d)}`` (``chol`` as in :meth:`GaussianPolicy.state_dict`)."""
        return {
            "kind": "LinearGaussianPolicy",
            "a": self.a,
            "A": self.A,
            "cov": self.cov,
            "chol": self._chol.copy(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> LinearGaussianPolicy:
        """Rebuild a policy from :meth:`state_dict` output (arrays or nested lists)."""
        _check_state(state, "LinearGaussianPolicy", ("a", "A", "cov"))
        A = np.asarray(state["A"], dtype=np.float64)
        if A.ndim == 2 and A.shape[1] == 0:
            A = A.reshape(-1, 0)
        new = cls(state["a"], A, state["cov"])
        new._chol = _saved_chol(state, "chol", new._chol)
        return new

    def copy(self) -> LinearGaussianPolicy:
        """An independent copy."""
        new = LinearGaussianPolicy.__new__(LinearGaussianPolicy)
        new._a, new._A, new._chol = self._a.copy(), self._A.copy(), self._chol.copy()
        new.last_fit = None if self.last_fit is None else dict(self.last_fit)
        return new
