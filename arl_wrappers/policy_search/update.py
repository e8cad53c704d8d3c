"""The policy-update interface EPD calls: a small base class with default hooks.

A policy update maps reward vectors over one iteration's N policy samples to the
samples' weights. EPD (:class:`arl_wrappers.acquisition.EPD`) only calls
:meth:`PolicyUpdate.rank_one_kl`; the defaults build it from :meth:`~PolicyUpdate.log_weights`,
and that from ``__call__``, so a subclass implements ``__call__`` and overrides the
other two hooks only where it has exact logs or a fused solver
(:class:`~arl_wrappers.policy_search.REPSUpdate`,
:class:`~arl_wrappers.policy_search.HiREPSPolicyUpdate`). A plain callable
``rewards (B, N) -> weights (B, N)`` becomes one through :func:`as_policy_update`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import torch

from arl_wrappers.errors import ShapeError

__all__ = ["CallableUpdate", "PolicyUpdate", "PolicyUpdateLike", "as_policy_update", "rank_one_kl"]


def _shape(x: Any) -> Any:
    return tuple(x.shape) if isinstance(x, torch.Tensor) else type(x)


def rank_one_kl(
    log_weights: Callable[[torch.Tensor], torch.Tensor],
    mean: torch.Tensor,
    directions: torch.Tensor,
    steps: torch.Tensor,
) -> torch.Tensor:
    """``KL(w(mean + steps[p, j] directions[j]) || w(mean))`` for any policy update.

    The generic form of the divergences EPD takes (paper Eq. 6), for a policy update
    given as ``log_weights(rewards (B, N)) -> (B, N)`` log sample weights: the ``P J``
    perturbed reward rows go through one ``log_weights`` call.

    Args:
        log_weights: the update's log-weight function.
        mean: (N,) base rewards.
        directions: (J, N) perturbation directions.
        steps: (P, J) step lengths.

    Returns:
        (P, J) divergences in nats, float64.

    Example:
        >>> w = lambda r: torch.log_softmax(r, dim=-1)
        >>> mean = torch.zeros(3, dtype=torch.float64)
        >>> rank_one_kl(w, mean, torch.eye(3, dtype=torch.float64), torch.zeros(2, 3))
        tensor([[0., 0., 0.],
                [0., 0., 0.]], dtype=torch.float64)
    """
    n = mean.shape[0]
    p, j = steps.shape
    log_base = log_weights(mean[None, :])[0]
    rows = torch.addcmul(mean, steps[:, :, None], directions[None, :, :]).reshape(p * j, n)
    log_star = log_weights(rows)
    if not isinstance(log_star, torch.Tensor) or tuple(log_star.shape) != (p * j, n):
        raise ShapeError(
            f"policy_update: expected weights of shape {(p * j, n)}, got {_shape(log_star)}"
        )
    log_star = log_star.reshape(p, j, n)
    return (log_star.exp() * (log_star - log_base)).sum(-1)


class PolicyUpdate(ABC):
    """Maps reward vectors over the iteration's N policy samples to sample weights.

    Subclasses implement ``__call__(rewards (B, N)) -> weights (B, N)`` (rows
    non-negative, summing to 1) and may override the two hooks EPD uses:

    - :meth:`log_weights` — exact logs (where weights would underflow); default: the
      log of ``__call__``'s weights, shape-checked;
    - :meth:`rank_one_kl` — the (P, J) divergences of rank-one perturbed rewards;
      default: the generic :func:`rank_one_kl` through :meth:`log_weights` (one call
      for all P J rows). An update with a fused solver overrides it.

    Example:
        >>> class Softmax(PolicyUpdate):
        ...     def __call__(self, rewards):
        ...         return torch.softmax(rewards / 2.0, dim=-1)
        >>> r = torch.tensor([[0.0, 2.0]], dtype=torch.float64)
        >>> Softmax().log_weights(r).exp().sum().item()
        1.0
    """

    @abstractmethod
    def __call__(self, rewards: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` sample weights, rows non-negative summing to 1."""

    def log_weights(self, rewards: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` log sample weights, float64: the log of :meth:`__call__`.

        Raises:
            ShapeError: ``__call__`` gave no tensor of the rewards' shape.
        """
        w = self(rewards)
        if not isinstance(w, torch.Tensor) or w.shape != rewards.shape:
            raise ShapeError(
                f"policy_update: expected weights of shape {tuple(rewards.shape)}, got {_shape(w)}"
            )
        return torch.log(w.to(torch.float64))

    def rank_one_kl(
        self, mean: torch.Tensor, directions: torch.Tensor, steps: torch.Tensor
    ) -> torch.Tensor:
        """``KL(w(mean + steps[p, j] directions[j]) || w(mean))``, (P, J) nats.

        Args:
            mean: (N,) base rewards; directions: (J, N); steps: (P, J).
        """
        return rank_one_kl(self.log_weights, mean, directions, steps)


#: what EPD and the adapters accept as a policy update
PolicyUpdateLike = PolicyUpdate | Callable[[torch.Tensor], torch.Tensor]


class CallableUpdate(PolicyUpdate):
    """A policy update given as a callable that does not derive from :class:`PolicyUpdate`.

    ``fn(rewards (B, N)) -> weights (B, N)``. For compatibility with duck-typed
    updates, a ``log_weights`` or ``rank_one_kl`` method of ``fn`` is used in place of
    the default hook (this is the one place such methods are looked up).

    Args:
        fn: the callable.
    """

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
        self.fn = fn
        self._log_weights = getattr(fn, "log_weights", None)
        self._rank_one_kl = getattr(fn, "rank_one_kl", None)

    def __call__(self, rewards: torch.Tensor) -> torch.Tensor:
        return self.fn(rewards)

    def log_weights(self, rewards: torch.Tensor) -> torch.Tensor:
        if self._log_weights is not None:
            return self._log_weights(rewards)
        return super().log_weights(rewards)

    def rank_one_kl(
        self, mean: torch.Tensor, directions: torch.Tensor, steps: torch.Tensor
    ) -> torch.Tensor:
        if self._rank_one_kl is not None:
            return self._rank_one_kl(mean, directions, steps)
        return super().rank_one_kl(mean, directions, steps)

    def __repr__(self) -> str:
        return f"CallableUpdate({self.fn!r})"


def as_policy_update(update: PolicyUpdateLike) -> PolicyUpdate:
    """``update`` itself if it is a :class:`PolicyUpdate`, else :class:`CallableUpdate` of it."""
    return update if isinstance(update, PolicyUpdate) else CallableUpdate(update)
