"""The exact (C-)REPS policy update of one iteration's samples, as EPD calls it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from arl_wrappers._validation import as_matrix, check_positive
from arl_wrappers.errors import ShapeError
from arl_wrappers.policy_search.creps import creps_log_weights
from arl_wrappers.policy_search.rank_one import RankOneSolver, rank_one_solver, reps_rank_one_kl
from arl_wrappers.policy_search.reps import DEFAULT_ETA_MIN, reps_log_weights
from arl_wrappers.policy_search.update import PolicyUpdate, rank_one_kl

__all__ = ["REPSUpdate", "linear_features", "quadratic_features", "rank_one_kl"]


def linear_features(contexts: Any) -> np.ndarray:
    """``phi(s) = s``: (N, k) -> (N, k)."""
    return as_matrix(contexts, "contexts")


def quadratic_features(contexts: Any) -> np.ndarray:
    """``phi(s) = [s, s_j s_l for j <= l]``: (N, k) -> (N, k + k (k + 1) / 2)."""
    S = as_matrix(contexts, "contexts")
    j, l = np.triu_indices(S.shape[1])
    return np.concatenate([S, S[:, j] * S[:, l]], axis=1)


_FEATURES: dict[str, Callable[[Any], np.ndarray]] = {
    "linear": linear_features,
    "quadratic": quadratic_features,
}


class REPSUpdate(PolicyUpdate):
    """The exact (C-)REPS policy update of one iteration's samples, batched over rewards.

    One class for both uses: the agent's own update (:meth:`solve`, built by the
    :class:`~arl_wrappers.policy_search.REPS` agent with its sample count and, for
    C-REPS, the samples' context features) and the surrogate that EPD and the adapters
    score with (``REPSUpdate(epsilon)``: episodic REPS, γ ∝ exp(R/η*) with
    KL(γ‖uniform) = ε, for any N; ``arl_wrappers.acquisition.REPSPolicyUpdate`` is
    this class under its older name).

    ``__call__(rewards (B, N)) -> (B, N)`` sample weights (rows sum to 1),
    ``log_weights`` (exact logs) and :meth:`rank_one_kl` (fused for episodic REPS)
    are the :class:`~arl_wrappers.policy_search.update.PolicyUpdate` hooks EPD calls.

    Args:
        epsilon: the KL bound (nats), > 0.
        n_samples: N, the number of samples the update weighs (checked on every call);
            None accepts any N (episodic REPS only).
        features: None for episodic REPS, else (N, m) value features ``phi(s_i)`` of
            the samples' contexts (C-REPS).
        eta_min: lower bound on ``eta`` (units of each row's reward range).

    Example:
        >>> w = REPSUpdate(0.5)(torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64))
        >>> round(w.sum().item(), 12), bool((w[0, 2] > w[0, 0]).item())
        (1.0, True)
    """

    def __init__(
        self,
        epsilon: float = 0.5,
        n_samples: int | None = None,
        features: Any | None = None,
        eta_min: float = DEFAULT_ETA_MIN,
    ) -> None:
        self.epsilon = check_positive(epsilon, "epsilon")
        self.features = None
        if features is not None:
            F = as_matrix(features, "features")
            if n_samples is None:
                n_samples = F.shape[0]
            if F.shape[0] != n_samples:
                raise ShapeError(
                    f"features: expected {n_samples} rows (one per sample), got {F.shape[0]}"
                )
            self.features = torch.from_numpy(F)
        self.n_samples = None if n_samples is None else int(n_samples)
        self.eta_min = check_positive(eta_min, "eta_min")

    @property
    def contextual(self) -> bool:
        """True for C-REPS (a value baseline on context features)."""
        return self.features is not None

    def _check(self, rewards: Any) -> Any:
        if self.n_samples is None:
            return rewards
        shape = tuple(getattr(rewards, "shape", np.shape(rewards)))
        if not shape or shape[-1] != self.n_samples:
            raise ShapeError(f"rewards: expected shape (B, {self.n_samples}), got {shape}")
        return rewards

    def _solve(self, rewards: Any, params: bool) -> Any:
        rewards = self._check(rewards)
        if self.features is None:
            return reps_log_weights(rewards, self.epsilon, return_eta=params, eta_min=self.eta_min)
        F = self.features
        if isinstance(rewards, torch.Tensor) and rewards.device != F.device:
            F = F.to(rewards.device)
        return creps_log_weights(
            rewards, F, self.epsilon, return_params=params, eta_min=self.eta_min
        )

    def log_weights(self, rewards: Any) -> torch.Tensor:
        """``(B, N)`` log sample weights (``(N,)`` for 1-D rewards), float64."""
        return self._solve(rewards, False)

    def __call__(self, rewards: Any) -> torch.Tensor:
        """``(B, N)`` sample weights, rows summing to 1."""
        return self.log_weights(rewards).exp()

    def rank_one_kl(self, mean: Any, directions: Any, steps: Any) -> torch.Tensor:
        """``KL(w(mean + steps[p, j] directions[j]) || w(mean))``, (P, J) nats.

        The divergences EPD takes (see :func:`rank_one_kl`): for episodic REPS the
        fused solver :func:`~arl_wrappers.policy_search.reps_rank_one_kl` (a
        second-order warm start and one exponential pass over the rows), else the
        generic path through :meth:`log_weights`.

        Args:
            mean: (N,) base rewards; directions: (J, N); steps: (P, J).
        """
        if self.features is None:
            self._check(torch.as_tensor(mean)[None, :])
            return reps_rank_one_kl(mean, directions, steps, self.epsilon, eta_min=self.eta_min)
        return rank_one_kl(self.log_weights, mean, directions, steps)

    def rank_one_solver(self, mean: Any) -> RankOneSolver | None:
        """The fused solver behind :meth:`rank_one_kl` around ``mean`` (N,), reusable over
        blocks of directions (and threads); None for C-REPS, which has no fused path."""
        if self.features is not None:
            return None
        self._check(torch.as_tensor(mean)[None, :])
        return rank_one_solver(mean, self.epsilon, eta_min=self.eta_min)

    def solve(self, rewards: Any) -> dict[str, Any]:
        """Weights and multipliers for rewards (N,) (or (B, N)).

        Returns ``{"weights", "log_weights", "eta", "theta"}`` (``theta`` None for
        episodic REPS); ``weights`` equal ``self(rewards)``.
        """
        out = self._solve(rewards, True)
        if self.features is None:
            log_w, eta = out
            theta = None
        else:
            log_w, eta, theta, _ = out
        return {"weights": log_w.exp(), "log_weights": log_w, "eta": eta, "theta": theta}

    def __repr__(self) -> str:
        kind = "C-REPS" if self.contextual else "REPS"
        n = "" if self.n_samples is None else f", n_samples={self.n_samples}"
        return f"REPSUpdate({kind}{n}, epsilon={self.epsilon})"
