"""A ragged batch of episodes' per-step features (the input of aggregate observations)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["StepBatch"]


class StepBatch:
    """N episodes' per-step features as one ragged batch (a step model's input).

    Attributes:
        features: ``(S, p)`` float64 step features ψ of all episodes, episode after episode.
        lengths: ``(N,)`` int64 T_i ≥ 1, the steps of each episode.
        weights: ``(S,)`` float64 aggregation weight of each step (1, or 1/T_i).

    Indexing (an int, a slice, an index tensor/list/array or a bool mask) selects
    episodes and returns a :class:`StepBatch`; ``len`` is N and ``shape`` is ``(N, p)``.
    """

    def __init__(
        self,
        features: torch.Tensor,
        lengths: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> None:
        self.features = features
        self.lengths = lengths
        self.weights = weights if weights is not None else torch.ones_like(features[:, 0])
        self._offsets: torch.Tensor | None = None
        self._index: torch.Tensor | None = None

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Any], dtype: torch.dtype = torch.float64
    ) -> StepBatch:
        """A batch from ``(T_i, p)`` arrays (unchecked; the model's ``as_outcomes`` checks)."""
        parts = [torch.as_tensor(np.asarray(e, dtype=np.float64), dtype=dtype) for e in episodes]
        lengths = torch.tensor([p.shape[0] for p in parts], dtype=torch.long)
        return cls(torch.cat(parts), lengths)

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """``(N, p)``: episodes and the step-feature dimension."""
        return (len(self), int(self.features.shape[1]))

    @property
    def n_steps(self) -> int:
        """S, the steps of all episodes."""
        return int(self.features.shape[0])

    @property
    def offsets(self) -> torch.Tensor:
        """``(N + 1,)`` the first step of each episode (and S at the end)."""
        if self._offsets is None:
            self._offsets = torch.cat(
                [self.lengths.new_zeros(1), torch.cumsum(self.lengths, 0)]
            ).to(self.features.device)
        return self._offsets

    @property
    def episode_index(self) -> torch.Tensor:
        """``(S,)`` the episode of each step."""
        if self._index is None:
            n = torch.arange(len(self), device=self.features.device)
            self._index = torch.repeat_interleave(n, self.lengths.to(self.features.device))
        return self._index

    def _step_index(self, episodes: torch.Tensor) -> torch.Tensor:
        """The step rows of ``episodes`` (an index tensor), in order."""
        lengths = self.lengths.to(episodes.device)[episodes]
        starts = self.offsets.to(episodes.device)[episodes]
        total = int(lengths.sum())
        first = torch.cumsum(lengths, 0) - lengths
        within = torch.arange(total, device=episodes.device) - torch.repeat_interleave(
            first, lengths
        )
        return torch.repeat_interleave(starts, lengths) + within

    def __getitem__(self, idx: Any) -> StepBatch:
        n = len(self)
        if isinstance(idx, int | np.integer):
            i = int(idx)
            if not -n <= i < n:
                raise IndexError(f"episode index {i} out of range for {n} episodes")
            i %= n
            lo, hi = int(self.offsets[i]), int(self.offsets[i + 1])
            return StepBatch(self.features[lo:hi], self.lengths[i : i + 1], self.weights[lo:hi])
        if isinstance(idx, slice):
            start, stop, step = idx.indices(n)
            if step == 1:
                stop = max(start, stop)
                lo, hi = int(self.offsets[start]), int(self.offsets[stop])
                return StepBatch(
                    self.features[lo:hi], self.lengths[start:stop], self.weights[lo:hi]
                )
            idx = torch.arange(start, stop, step)
        index = torch.as_tensor(idx)
        if index.dtype == torch.bool:
            if index.shape != (n,):
                raise IndexError(f"episode mask of shape {tuple(index.shape)} for {n} episodes")
            index = torch.nonzero(index, as_tuple=False).reshape(-1)
        index = index.to(torch.long).reshape(-1)
        if index.numel() and not (-n <= int(index.min()) and int(index.max()) < n):
            raise IndexError(f"episode index out of range for {n} episodes")
        index = index % max(n, 1)
        rows = self._step_index(index.to(self.features.device))
        return StepBatch(
            self.features[rows], self.lengths[index.to(self.lengths.device)], self.weights[rows]
        )

    @staticmethod
    def cat(batches: Sequence[StepBatch]) -> StepBatch:
        """The episodes of ``batches`` in order, as one batch."""
        return StepBatch(
            torch.cat([b.features for b in batches]),
            torch.cat([b.lengths for b in batches]),
            torch.cat([b.weights for b in batches]),
        )

    def clone(self) -> StepBatch:
        return StepBatch(self.features.clone(), self.lengths.clone(), self.weights.clone())

    def with_features(self, features: torch.Tensor) -> StepBatch:
        """The same episodes and weights with other step features ``(S, p')``."""
        return StepBatch(features, self.lengths, self.weights)

    def split(self) -> list[torch.Tensor]:
        """The episodes' ``(T_i, p)`` feature blocks."""
        return list(torch.split(self.features, self.lengths.tolist()))

    def segment_sum(self, values: torch.Tensor) -> torch.Tensor:
        """Σ over each episode's steps of ``values`` ``(S, ...)`` → ``(N, ...)``."""
        out = values.new_zeros((len(self), *values.shape[1:]))
        return out.index_add_(0, self.episode_index, values)

    def __repr__(self) -> str:
        return f"StepBatch(episodes={len(self)}, steps={self.n_steps}, dim={self.shape[1]})"
