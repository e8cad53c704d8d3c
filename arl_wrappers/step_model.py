"""A reward model rated per episode that rewards per step (docs/algorithms.md §11).

A latent GP f over per-step features ψ_t; a rating of episode i observes the aggregate
y_i = Σ_t w_it f(ψ_it) + ε (``aggregate="sum"``: w = 1; ``"mean"``: w = 1/T_i). The
ratings are jointly Gaussian with the episode kernel K_ij = Σ_t Σ_t' w_it w_jt' k(ψ_it,
ψ_jt'), so everything :class:`~arl_wrappers.GPRewardModel` does at episode level runs
on it unchanged; the per-step reward is the posterior mean of f at ψ_t.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import gpytorch
import numpy as np
import torch

from arl_wrappers._validation import (
    _tensor_numpy,
    _to_numpy,
    check_int,
    check_max_abs,
    is_int,
)
from arl_wrappers.answers import _cpu_copy
from arl_wrappers.errors import (
    ConfigurationError,
    NotFittedError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.gp_scaling import _EQUAL_RTOL
from arl_wrappers.model_state import LENGTHSCALE_BOUNDS, OUTPUTSCALE_BOUNDS, _state_array
from arl_wrappers.model_state import validate_state as _validate_state
from arl_wrappers.reward_model import (
    _MAX_OUTCOME_DIM,
    _SCALING_DEFAULTS,
    MAX_ABS,
    METHODS,
    GPPosterior,
    GPRewardModel,
    _check_observation,
    _ExactGP,
)
from arl_wrappers.step_batch import StepBatch

__all__ = ["StepBatch", "StepRewardModel"]

_AGGREGATES = ("sum", "mean")
#: kernel entries per block when the exact episode kernel is summed blockwise
_BLOCK = 2**22
#: kernel entries per block of the query episodes' prior variances (EPD forms them in
#: each of its worker threads)
_VARIANCE_BLOCK = 2**18
#: relative jitter on K_ZZ of the inducing construction
_JITTER = 1e-6
#: capacity of the reservoir of observed steps the inducing points are chosen from
_RESERVOIR = 4096


class _Embedded:
    """Scaled episodes under the inducing construction (docs/algorithms.md §11.2).

    ``emb`` Φ̃ ``(N, M)``: their Nyström embeddings, for the kernel; ``steps``: their
    scaled steps, for each one's exact prior variance; ``variance``: that variance
    ``(N,)`` once :meth:`StepRewardModel._prior_variance` has formed it (None before),
    under the hyper-parameters of the moment. Rows index all three, as a
    :class:`StepBatch` does.
    """

    __slots__ = ("emb", "steps", "variance")

    def __init__(
        self, emb: torch.Tensor, steps: StepBatch, variance: torch.Tensor | None = None
    ) -> None:
        self.emb = emb
        self.steps = steps
        self.variance = variance

    def __len__(self) -> int:
        return int(self.emb.shape[0])

    def __getitem__(self, idx: Any) -> _Embedded:
        variance = None if self.variance is None else self.variance[idx]
        return _Embedded(self.emb[idx], self.steps[idx], variance)


class _StepTerms(NamedTuple):
    """What :meth:`StepRewardModel.step_mean` reuses between two changes of the posterior.

    Made from the posterior factor ``key`` (``factor[1]``, compared by identity: the
    base model makes a new factor at every add, fit, set_hyperparameters and load), so
    that a small ``step_mean`` does not re-read the hyper-parameters through GPyTorch's
    constraint transforms nor rescale the points at each call. ``b``, ``b_sq`` and
    ``b_t`` are the terms of ``GPRewardModel._unit_kernel`` on the points side,
    computed by the same operations (the kernel values are bit for bit the same).
    """

    key: Any
    points: torch.Tensor  # (P, p) scaled points
    coef: torch.Tensor  # (P,) their coefficients
    ls: torch.Tensor  # (p,) internal lengthscales
    b: torch.Tensor  # points / ls
    b_sq: torch.Tensor  # (1, P) ‖b‖²
    b_t: torch.Tensor  # bᵀ (a view, as in _unit_kernel)


def _thin(batch: StepBatch, budget: int) -> StepBatch:
    """At most ~``budget`` steps: every k-th step of each episode, weights × T_i / kept_i.

    A quadrature of each episode's sum (Σ of the kept steps' weights equals the
    episode's), used only to fit hyper-parameters when the rated steps exceed
    ``fit_steps``; k = ⌈S / budget⌉, the kept steps sit mid-stride.
    """
    k = -(-batch.n_steps // budget)
    if k <= 1:
        return batch
    within = torch.arange(batch.n_steps, device=batch.features.device) - torch.repeat_interleave(
        batch.offsets[:-1], batch.lengths.to(batch.features.device)
    )
    lengths = batch.lengths.to(batch.features.device)
    t = lengths[batch.episode_index]
    keep = (within % k) == (k - 1) // 2
    keep |= (t <= (k - 1) // 2) & (within == t // 2)  # short episodes keep their middle
    kept = torch.zeros_like(lengths).index_add_(0, batch.episode_index, keep.long())
    total_w = batch.segment_sum(batch.weights)
    w = batch.weights[keep]
    idx = batch.episode_index[keep]
    kept_w = torch.zeros_like(total_w).index_add_(0, idx, w)
    w = w * (total_w / kept_w)[idx]
    return StepBatch(batch.features[keep], kept, w)


def _padded(batch: StepBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """``(N, T_max, p)`` features and ``(N, T_max)`` weights, zero weight past T_i."""
    n, t_max = len(batch), int(batch.lengths.max()) if len(batch) else 0
    feats = batch.features.new_zeros((n, t_max, batch.features.shape[1]))
    weights = batch.weights.new_zeros((n, t_max))
    within = (
        torch.arange(batch.n_steps, device=batch.features.device)
        - batch.offsets[batch.episode_index]
    )
    feats[batch.episode_index, within] = batch.features
    weights[batch.episode_index, within] = batch.weights
    return feats, weights


def _chunks(batch: StepBatch, per: int) -> list[tuple[int, int]]:
    """Consecutive episode ranges of about ``per`` steps each (at least one episode)."""
    offsets = batch.offsets.cpu().numpy()
    out, start, n = [], 0, len(batch)
    while start < n:
        stop = int(np.searchsorted(offsets, offsets[start] + per, side="right")) - 1
        stop = min(max(stop, start + 1), n)
        out.append((start, stop))
        start = stop
    return out


class _EpisodeKernel(gpytorch.kernels.RBFKernel):
    """RBF over steps, summed over the episodes its inputs index (fit only).

    The inputs are ``(n, 1)`` episode indices into :attr:`data` (the scaled training
    steps); with :attr:`inducing` set, k is replaced by its Nyström form on those
    points, k(ψ, Z) K_ZZ⁻¹ k(Z, ψ'). The outputscale comes from the enclosing
    ``ScaleKernel``, as in GPRewardModel's kernel.
    """

    data: StepBatch | None = None
    inducing: torch.Tensor | None = None

    def forward(
        self, x1: torch.Tensor, x2: torch.Tensor, diag: bool = False, **params: Any
    ) -> torch.Tensor:
        assert self.data is not None, "the training steps are set by StepRewardModel.fit"
        b1 = self.data[x1[..., 0].round().long()]
        b2 = self.data[x2[..., 0].round().long()]
        if self.inducing is None:
            k = super().forward(b1.features, b2.features)
            k = k * b1.weights[:, None] * b2.weights[None, :]
            k = b1.segment_sum(k)
            k = b2.segment_sum(k.T).T
        else:
            z = self.inducing / self.lengthscale
            kzz = _se(z, z)
            kzz = kzz + _JITTER * torch.eye(z.shape[0], dtype=z.dtype, device=z.device)
            chol = torch.linalg.cholesky(kzz)
            e1 = self._embed(b1, z, chol)
            e2 = e1 if x1 is x2 or torch.equal(x1, x2) else self._embed(b2, z, chol)
            k = e1 @ e2.T
        return k.diagonal() if diag else k

    def _embed(self, batch: StepBatch, z: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
        kzs = _se(batch.features / self.lengthscale, z) * batch.weights[:, None]  # (S, M)
        summed = batch.segment_sum(kzs)  # (N, M)
        return torch.linalg.solve_triangular(chol, summed.T, upper=False).T


def _se(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """exp(−½‖a − b‖²) for rows already divided by the lengthscales (differentiable)."""
    sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * (a @ b.T)
    return torch.exp(-0.5 * sq.clamp_min(0.0))


def _cached_unit_kernel(z: torch.Tensor, terms: _StepTerms) -> torch.Tensor:
    """``GPRewardModel._unit_kernel(z, terms.points)`` with the points' terms cached.

    The same operations in the same order (only those on the points side are done
    once per posterior), so the values are the same bit for bit.
    """
    a = z / terms.ls
    out = torch.addmm(terms.b_sq, a, terms.b_t, beta=1.0, alpha=-2.0)
    return out.add_((a * a).sum(-1)[:, None]).clamp_(min=0.0).mul_(-0.5).exp_()


class _StepGP(_ExactGP):
    """GPRewardModel's GP with the episode kernel (inputs: episode indices)."""

    def __init__(
        self,
        likelihood: gpytorch.likelihoods.GaussianLikelihood,
        dim: int,
        lengthscale_bounds: tuple[float, float],
    ) -> None:
        super().__init__(None, None, likelihood, dim, lengthscale_bounds)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            _EpisodeKernel(
                ard_num_dims=dim,
                lengthscale_constraint=gpytorch.constraints.Interval(*lengthscale_bounds),
            ),
            outputscale_constraint=gpytorch.constraints.Interval(*OUTPUTSCALE_BOUNDS),
        )


class StepRewardModel(GPRewardModel):
    """GP reward model over per-step features, rated per episode (aggregate observations).

    Args:
        step_dim: p, the length of a step feature vector ψ_t; None: taken from the
            first episodes the model sees.
        aggregate: ``"sum"`` — a rating is Σ_t f(ψ_t) (+ noise); ``"mean"`` — (1/T) Σ_t.
        method: ``"exact"`` — the episode kernel as the double sum over steps;
            ``"inducing"`` — k replaced by its Nyström form on ``n_inducing`` points
            chosen among the rated and observed steps (k-means++ seeding) at each
            :meth:`fit`; ``"auto"`` (default) — exact while the rated episodes hold at
            most ``n_inducing`` steps, inducing beyond.
        n_inducing: M, the inducing points of the scalable construction.
        fit_steps: with the inducing construction, the hyper-parameters are fitted on
            at most about this many rated steps (every k-th step of each episode, its
            weight times k: a quadrature of the episode sum); the posterior always
            uses every step.
        **kwargs: as :class:`~arl_wrappers.GPRewardModel` (``standardize``,
            ``scale_outcomes`` — here the step features —, ``device``, ``noise_floor``,
            ``n_restarts``, ``max_iter``, ``seed``, ``optimizer``, ``hyperpriors``).

    Inputs at episode level (``add``, ``predict``, ``mean``, ``posterior``,
    ``condition``, acquisition candidates) are episodes of step features: a
    :class:`StepBatch`, a list of ``(T_i, p)`` arrays, one ``(T, p)`` array (one
    episode) or a ``(N, T, p)`` array. :meth:`step_mean` and :meth:`step_rewards` give
    the per-step reward. With one step per episode the model is GPRewardModel.

    Example:
        >>> import numpy as np
        >>> model = StepRewardModel(step_dim=1, standardize=False, scale_outcomes=False)
        >>> model.add([np.zeros((3, 1)), np.ones((2, 1))], np.array([3.0, -2.0]))
        >>> model.set_hyperparameters(lengthscale=0.3, outputscale=1.0, noise=1e-4)
        >>> np.round(model.step_mean(np.array([[0.0], [1.0]])).numpy(), 2)
        array([ 1., -1.])
    """

    #: the answers' fit keeps every episode (its steps are thinned to ``fit_steps``
    #: instead; ``_fit_gram`` builds the functionals itself)
    _fit_by_subset = False
    #: the step kernel keeps one lengthscale per step feature: ``ard=False`` is refused
    _isotropic_kernel = False

    def __init__(
        self,
        step_dim: int | None = None,
        aggregate: str = "sum",
        method: str = "auto",
        n_inducing: int = 256,
        fit_steps: int = 4096,
        **kwargs: Any,
    ) -> None:
        if not isinstance(aggregate, str) or aggregate not in _AGGREGATES:
            raise ConfigurationError(f"aggregate: expected one of {_AGGREGATES}, got {aggregate!r}")
        for key in ("outcome_dim", "max_exact", "fit_ratings"):
            if key in kwargs:  # GPRewardModel's, not a step model's (see fit_steps)
                raise ConfigurationError(f"{key}: not an argument of StepRewardModel")
        step_dim = check_int(step_dim, "step_dim", 1, _MAX_OUTCOME_DIM, optional=True)
        self.aggregate = aggregate
        self.fit_steps = check_int(fit_steps, "fit_steps")
        self._kwargs = dict(kwargs, method=method, n_inducing=n_inducing)
        self._inducing: torch.Tensor | None = None  # (M, p) scaled, frozen between fits
        self._reservoir: np.ndarray | None = None  # (≤ _RESERVOIR, p) raw observed steps
        self._reservoir_seen = 0
        self._step_cache: _StepTerms | None = None  # see _step_terms
        self._prior_model: StepRewardModel | None = None  # answers queries while p is unknown
        self.outcome_dim = None  # type: ignore[assignment]
        if step_dim is not None:
            self._build(int(step_dim))
        else:  # the dimension comes with the first episodes (see _build)
            GPRewardModel.__init__(self, 1, **self._kwargs)  # checks the keyword arguments
            self.outcome_dim = None  # type: ignore[assignment]
            self._x = StepBatch(
                torch.empty(0, 1, dtype=self.dtype), torch.empty(0, dtype=torch.long)
            )

    def _build(self, p: int) -> None:
        GPRewardModel.__init__(self, p, **self._kwargs)
        self._x = StepBatch(
            torch.empty(0, p, dtype=self.dtype, device=self.device),
            torch.empty(0, dtype=torch.long, device=self.device),
        )
        self._inducing = None
        self._reservoir = np.empty((0, p))
        self._reservoir_seen = 0
        self._prior_model = None

    @property
    def step_dim(self) -> int | None:
        """p, the step-feature dimension (None until known)."""
        return self.outcome_dim

    def set_hyperparameters(
        self,
        lengthscale: Any | None = None,
        outputscale: float | None = None,
        noise: float | None = None,
    ) -> None:
        """As :meth:`GPRewardModel.set_hyperparameters`; needs the step dimension p."""
        if self.outcome_dim is None:  # _build at the first episodes would discard them
            raise NotFittedError(
                "set_hyperparameters: the step dimension is not known yet; pass step_dim "
                "or add episodes first"
            )
        super().set_hyperparameters(lengthscale, outputscale, noise)

    def _make_gp(self, d: int) -> _ExactGP:
        return _StepGP(self._likelihood, d, LENGTHSCALE_BOUNDS)

    # ------------------------------------------------- p from the first episodes
    def _twin(self, p: int) -> StepRewardModel:
        """A fresh model of this configuration built for step dimension ``p``."""
        return type(self)(p, aggregate=self.aggregate, fit_steps=self.fit_steps, **self._kwargs)

    def _fix_dim(self, outcomes: Any, name: str, call: Callable[[StepRewardModel], None]) -> None:
        """With p unknown, build the model for the p of ``outcomes`` once ``call`` passed.

        ``call`` (the whole add/observe) runs first on a fresh model of this
        configuration built for p, so every check of it (each naming its argument) has
        passed before this model is built; a refused call leaves p unknown.
        """
        if self.outcome_dim is not None:
            return
        p = int(self.as_outcomes(outcomes, name).features.shape[1])
        call(self._twin(p))
        self._build(p)

    def _prior(self, inputs: Any, name: str, steps: bool = False) -> StepRewardModel:
        """What answers a query while p is unknown: this model as it would be once
        built for the p of ``inputs`` (checked here, naming ``name``), without data and
        with the default hyper-parameters (so the prior, as GPRewardModel answers before
        any data). This model stays unbuilt: a query does not fix p. Cached per p."""
        batch = self._steps(inputs, name) if steps else self.as_outcomes(inputs, name)
        p = int(batch.features.shape[1])
        if self._prior_model is None or self._prior_model.outcome_dim != p:
            self._prior_model = self._twin(p)
        return self._prior_model

    def add(self, outcomes: Any, ratings: Any, observe: bool = True, raters: Any = None) -> None:
        """As :meth:`GPRewardModel.add`; with ``step_dim`` None the first accepted
        episodes fix p (a refused call leaves it unknown)."""
        self._fix_dim(outcomes, "outcomes", lambda m: m.add(outcomes, ratings, observe, raters))
        super().add(outcomes, ratings, observe, raters)

    def add_comparisons(
        self,
        outcomes_a: Any,
        outcomes_b: Any,
        labels: Any,
        raters: Any = None,
        observe: bool = True,
    ) -> None:
        """As :meth:`GPRewardModel.add_comparisons` (episodes); with ``step_dim`` None
        the first accepted episodes fix p (a refused call leaves it unknown)."""
        self._fix_dim(
            outcomes_a,
            "outcomes_a",
            lambda m: m.add_comparisons(outcomes_a, outcomes_b, labels, raters, observe),
        )
        super().add_comparisons(outcomes_a, outcomes_b, labels, raters, observe)

    def observe(self, outcomes: Any) -> None:
        """As :meth:`GPRewardModel.observe` (episodes); with ``step_dim`` None the first
        accepted episodes fix p (a refused call leaves it unknown)."""
        self._fix_dim(outcomes, "outcomes", lambda m: m.observe(outcomes))
        super().observe(outcomes)

    def predict(
        self, outcomes: Any, observation_noise: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`GPRewardModel.predict`: ``(mean, std)``, two ``(N,)`` tensors for N
        episodes (the prior while p is unknown; the model stays unbuilt)."""
        if self.outcome_dim is None:
            return self._prior(outcomes, "outcomes").predict(outcomes, observation_noise)
        return super().predict(outcomes, observation_noise)

    def mean(self, outcomes: Any) -> torch.Tensor:
        """As :meth:`GPRewardModel.mean` ``(N,)`` (the prior while p is unknown)."""
        if self.outcome_dim is None:
            return self._prior(outcomes, "outcomes").mean(outcomes)
        return super().mean(outcomes)

    def posterior(
        self,
        outcomes: Any,
        threads: int | None = None,
        scratch: dict[str, Any] | None = None,
    ) -> GPPosterior:
        """As :meth:`GPRewardModel.posterior` (the prior while p is unknown)."""
        if self.outcome_dim is None:
            return self._prior(outcomes, "outcomes").posterior(outcomes, threads, scratch)
        return super().posterior(outcomes, threads, scratch)

    def condition(self, outcomes: Any, ratings: Any) -> GPRewardModel:
        """As :meth:`GPRewardModel.condition` (while p is unknown: the prior conditioned,
        a new model built for p; this one stays unbuilt)."""
        if self.outcome_dim is None:
            return self._prior(outcomes, "outcomes").condition(outcomes, ratings)
        return super().condition(outcomes, ratings)

    def condition_comparisons(self, outcomes_a: Any, outcomes_b: Any, labels: Any) -> Any:
        """As :meth:`GPRewardModel.condition_comparisons` (while p is unknown: the prior
        conditioned, a new model built for p; this one stays unbuilt)."""
        if self.outcome_dim is None:
            prior = self._prior(outcomes_a, "outcomes_a")
            return prior.condition_comparisons(outcomes_a, outcomes_b, labels)
        return super().condition_comparisons(outcomes_a, outcomes_b, labels)

    def difference_moments(self, outcomes_a: Any, outcomes_b: Any) -> tuple[torch.Tensor, ...]:
        """As :meth:`GPRewardModel.difference_moments` ``(c,)`` (the prior's while p is
        unknown)."""
        if self.outcome_dim is None:
            return self._prior(outcomes_a, "outcomes_a").difference_moments(outcomes_a, outcomes_b)
        return super().difference_moments(outcomes_a, outcomes_b)

    # ------------------------------------------------------------------ inputs
    def as_outcomes(self, outcomes: Any, name: str = "outcomes") -> StepBatch:  # type: ignore[override]
        """Check ``outcomes`` as episodes of step features; return a :class:`StepBatch`.

        Accepts a :class:`StepBatch`, a list of ``(T_i, p)`` arrays, one ``(T, p)`` array
        (one episode) or a ``(N, T, p)`` array, of real numbers (strings, complex
        numbers and None are refused as in GPRewardModel). It never builds the model:
        with ``step_dim`` None any p >= 1 passes here, and :meth:`add`,
        :meth:`add_comparisons` and :meth:`observe` fix p once all their checks pass.

        Raises:
            ShapeError, ValueRangeError: naming ``name``.
        """
        if isinstance(outcomes, StepBatch):
            batch = outcomes
            if batch.features.ndim != 2 or len(batch) == 0:
                raise ValueRangeError(f"{name}: expected at least one episode")
            if batch.features.is_complex():
                raise ValueRangeError(
                    f"{name}: expected real numbers, got {batch.features.dtype} step features"
                )
            feats = batch.features.detach().to(device=self.device, dtype=self.dtype)
            self._check_features(feats, name)
            lengths = batch.lengths.to(device=self.device, dtype=torch.long)
            if bool((lengths < 1).any()) or int(lengths.sum()) != feats.shape[0]:
                raise ShapeError(
                    f"{name}: lengths do not add up to the steps, or an episode is empty"
                )
            return self._weighted(StepBatch(feats, lengths))
        if isinstance(outcomes, torch.Tensor | np.ndarray) and outcomes.ndim in (2, 3):
            arr = _tensor_numpy(outcomes) if isinstance(outcomes, torch.Tensor) else outcomes
            episodes = [arr] if arr.ndim == 2 else list(arr)
        elif isinstance(outcomes, list | tuple):
            episodes = list(outcomes)
        else:
            raise ShapeError(
                f"{name}: expected episodes of step features (a StepBatch, a list of (T, p) "
                f"arrays, a (T, p) or (N, T, p) array), got {type(outcomes).__name__}"
            )
        if not episodes:
            raise ValueRangeError(f"{name}: expected at least one episode, got none")
        parts = []
        for i, ep in enumerate(episodes):
            a = _to_numpy(ep, f"{name}: episode {i}")  # refuses strings, complex, None
            if a.ndim != 2 or a.shape[0] < 1:
                raise ShapeError(f"{name}: episode {i} expected shape (T >= 1, p), got {a.shape}")
            parts.append(a)
        dims = {a.shape[1] for a in parts}
        if len(dims) != 1:
            raise ShapeError(f"{name}: episodes have different step dimensions {sorted(dims)}")
        feats = torch.as_tensor(np.concatenate(parts), dtype=self.dtype, device=self.device)
        self._check_features(feats, name)
        lengths = torch.tensor([a.shape[0] for a in parts], dtype=torch.long, device=self.device)
        return self._weighted(StepBatch(feats, lengths))

    def _check_features(self, feats: torch.Tensor, name: str) -> None:
        """Check ``(S, p)`` step features: p (any p >= 1 while unknown), finite, bounded."""
        p = int(feats.shape[1])
        if self.outcome_dim is None:
            if p < 1:
                raise ShapeError(f"{name}: expected step features of at least one entry")
        elif p != self.outcome_dim:
            raise ShapeError(
                f"{name}: expected step features of {self.outcome_dim} entries, got {p}"
            )
        if not bool(torch.isfinite(feats).all()):
            raise ValueRangeError(f"{name}: expected finite values, got NaN/inf entries")
        if feats.numel():
            check_max_abs(feats.cpu().numpy(), name, MAX_ABS)

    def _weighted(self, batch: StepBatch) -> StepBatch:
        """The batch with this model's aggregation weights (1, or 1/T_i)."""
        if self.aggregate == "sum":
            w = torch.ones(batch.n_steps, dtype=self.dtype, device=self.device)
        else:
            w = (1.0 / batch.lengths.to(self.dtype))[batch.episode_index]
        return StepBatch(batch.features, batch.lengths, w)

    def _steps(self, features: Any, name: str = "features") -> StepBatch:
        """``(S, p)`` steps as S one-step episodes of weight 1 (f itself)."""
        if isinstance(features, StepBatch):
            features = features.features
        arr = torch.as_tensor(_to_numpy(features, name), dtype=self.dtype)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ShapeError(
                f"{name}: expected an (S, p) array of step features, got {tuple(arr.shape)}"
            )
        arr = arr.to(self.device)
        self._check_features(arr, name)
        n = arr.shape[0]
        return StepBatch(arr, torch.ones(n, dtype=torch.long, device=self.device))

    def _train_x_state(self) -> torch.Tensor:
        return _cpu_copy(self._x.features)

    # ------------------------------------------------ comparisons (Answers)
    def _empty_inputs(self) -> StepBatch:
        p = self.outcome_dim or 1
        return StepBatch(
            torch.empty(0, p, dtype=self.dtype, device=self.device),
            torch.empty(0, dtype=torch.long, device=self.device),
        )

    def _observations(self, budget: int | None = None) -> StepBatch:
        """Rated episodes, then each comparison as one signed episode (a's steps, then
        b's with negated weights); ``budget``: thinned to about that many steps."""
        parts = [self._x] if self._ca is None else [self._x, self._ca, self._cb]
        if budget is not None:
            total = max(1, sum(b.n_steps for b in parts))
            parts = [_thin(b, max(1, budget * b.n_steps // total)) for b in parts]
        if len(parts) == 1:
            return parts[0]
        x, a, b = parts
        c = len(a)
        both = StepBatch.cat([a, StepBatch(b.features, b.lengths, -b.weights)])
        order = torch.stack([torch.arange(c), torch.arange(c) + c], 1).reshape(-1)
        inter = both[order]
        pairs = StepBatch(inter.features, a.lengths + b.lengths, inter.weights)
        return StepBatch.cat([x, pairs])

    def _obs_kernel(
        self, obs: StepBatch, z: Any = None, other: StepBatch | None = None
    ) -> torch.Tensor:
        return self._kernel(self._scale_x(obs), z if other is None else self._scale_x(other))

    def _fit_gram(self, obs: StepBatch) -> torch.Tensor:
        kern = self._gp.covar_module.base_kernel
        if self._inducing is not None:
            obs = self._observations(self.fit_steps)
        kern.data = obs.with_features((obs.features - self._x_shift) / self._x_scale)
        kern.inducing = self._inducing
        idx = torch.arange(len(obs), dtype=self.dtype, device=self.device)[:, None]
        return self._gp.covar_module(idx, idx).to_dense()

    def _pack(self, x: StepBatch) -> dict[str, Any]:
        return {"features": _cpu_copy(x.features), "lengths": _cpu_copy(x.lengths)}

    def _unpack(self, packed: Mapping[str, Any]) -> StepBatch:
        kw = {"dtype": self.dtype, "device": self.device}
        feats = torch.as_tensor(packed["features"]).to(**kw)
        lengths = torch.as_tensor(packed["lengths"]).to(device=self.device, dtype=torch.long)
        return self._weighted(StepBatch(feats, lengths))

    def _rows(self, x: Any) -> np.ndarray:
        feats = x.features.detach().cpu().numpy()
        if self._reservoir is not None and x is not self._x:
            self._sample_reservoir(feats)
        return feats

    def observation_state(self) -> dict[str, np.ndarray]:
        """As :meth:`GPRewardModel.observation_state` (statistics of the observed
        steps), with ``reservoir`` ``(n, p)`` and ``reservoir_seen`` (0-d int), the
        sample of observed steps the inducing points are chosen from.

        Raises:
            NotFittedError: the model has seen no episodes yet (p unknown).
        """
        if self.outcome_dim is None:
            raise NotFittedError("observation_state: the model has seen no episodes yet")
        state = super().observation_state()
        assert self._reservoir is not None
        state["reservoir"] = self._reservoir.copy()
        state["reservoir_seen"] = np.asarray(self._reservoir_seen)
        return state

    def check_observation_state(self, state: Any) -> dict[str, np.ndarray]:
        """As :meth:`GPRewardModel.check_observation_state`; with ``step_dim`` None
        the state's p is taken (and checked the same way)."""
        clean = _check_observation(state, self.outcome_dim, ("reservoir", "reservoir_seen"))
        p = clean["mean"].shape[0]
        res, seen = clean["reservoir"], clean["reservoir_seen"]
        if res.ndim != 2 or res.shape[1] != p or res.shape[0] > _RESERVOIR:
            raise ShapeError(
                f"state: 'reservoir' expected shape (n <= {_RESERVOIR}, {p}), got {res.shape}"
            )
        if res.dtype.kind not in "iuf" or not np.isfinite(res).all():
            raise ValueRangeError("state: 'reservoir' expected finite numbers")
        if seen.shape != () or seen.dtype.kind not in "iu" or int(seen) < res.shape[0]:
            raise ValueRangeError(
                f"state: 'reservoir_seen' expected an int >= the reservoir's {res.shape[0]} "
                f"rows, got {seen!r}"
            )
        clean["reservoir"] = res.astype(np.float64)
        return clean

    def load_observation_state(self, state: Any) -> None:
        """As :meth:`GPRewardModel.load_observation_state`, the reservoir too; with
        ``step_dim`` None the model is built for the state's p."""
        clean = self.check_observation_state(state)
        if self.outcome_dim is None:
            self._build(int(clean["mean"].shape[0]))
        self._load_observation(clean)
        self._reservoir = clean["reservoir"].copy()
        self._reservoir_seen = int(clean["reservoir_seen"])

    def _sample_reservoir(self, feats: np.ndarray) -> None:
        """Keep a uniform sample of every observed step (inducing-point candidates)."""
        rng = np.random.default_rng([self.seed, self._reservoir_seen])
        res = self._reservoir
        assert res is not None
        room = _RESERVOIR - res.shape[0]
        take = feats[:room]
        res = np.concatenate([res, take]) if take.shape[0] else res.copy()
        seen = self._reservoir_seen + take.shape[0]
        rest = feats[take.shape[0] :]
        if rest.shape[0]:  # Algorithm R, vectorised: row k replaces slot j_k < capacity
            j = rng.integers(seen + 1 + np.arange(rest.shape[0]))
            keep = j < _RESERVOIR
            res[j[keep]] = rest[keep]
            seen += rest.shape[0]
        self._reservoir, self._reservoir_seen = res, seen

    def concat_inputs(self, *inputs: Any) -> StepBatch:
        return StepBatch.cat(list(inputs))

    @property
    def train_outcomes(self) -> StepBatch:  # type: ignore[override]
        """The rated episodes' step features (a copy)."""
        return self._x.clone()

    @property
    def n_steps(self) -> int:
        """Steps of all rated episodes."""
        return self._x.n_steps

    # ------------------------------------------------------- the prior mean
    def _refresh_transforms(self) -> None:
        """As GPRewardModel's, with ȳ as a constant per unit of step weight.

        The prior mean of a rating is c · W_i, W_i = Σ_t w_it (T_i for ``"sum"``, 1 for
        ``"mean"``) and c = mean(y) / mean(W): a constant per-step reward c, so that
        step rewards carry all of an episode's predicted rating (with equal lengths,
        c · W_i is the rating mean as in GPRewardModel).
        """
        super()._refresh_transforms()
        if self.standardize and self.n_ratings > 0:
            weight = float(self._x.segment_sum(self._x.weights).mean())
            self._y_mean = self._y_mean / weight

    def _degenerate(self) -> bool:
        """The step model fits y − c·W_i (the ratings less their prior mean): with two
        or more ratings, those residuals all (near) zero carry no signal (ratings equal
        to a constant reward per step, e.g. rating = length), while equal ratings of
        episodes of unequal weight do."""
        if self.n_ratings < 2:
            return False
        residual = self._y - self._offset(self._x)
        scale = max(1.0, float(self._y.abs().max()))
        return float(residual.abs().max()) <= _EQUAL_RTOL * scale

    def _degenerate_reason(self) -> str:
        return (
            f"all {self.n_ratings} ratings equal their prior mean c·W_i (a constant reward "
            f"of {float(self._y_mean):.6g} per unit of step weight)"
        )

    def _offset(self, x: Any) -> torch.Tensor:
        return x.segment_sum(x.weights) * self._y_mean

    def _scaled_y(self) -> torch.Tensor:
        return (self._y - self._offset(self._x)) / self._y_std

    # ------------------------------------------------------------ the kernel
    @property
    def uses_inducing(self) -> bool:
        """Whether the current posterior uses the inducing (Nyström) construction."""
        return self._inducing is not None

    def _scale_x(self, x: Any) -> Any:
        scaled = x.with_features((x.features - self._x_shift) / self._x_scale)
        if self._inducing is None:
            return scaled
        return _Embedded(self._embed(scaled), scaled)

    def _inducing_factor(self) -> torch.Tensor:
        z = self._inducing
        assert z is not None
        kzz = self._unit_kernel(z, z)
        kzz.diagonal().add_(_JITTER)
        return torch.linalg.cholesky(kzz)

    def _embed(self, scaled: StepBatch) -> torch.Tensor:
        """Φ̃ = L_ZZ⁻¹ Σ_t w_t k̃(Z, ψ_t) per episode, ``(N, M)`` (outputscale 1)."""
        z = self._inducing
        assert z is not None
        chol = self._inducing_factor()
        out = torch.zeros(len(scaled), z.shape[0], dtype=self.dtype, device=self.device)
        for start, stop in _chunks(scaled, max(1, _BLOCK // z.shape[0])):
            part = scaled[start:stop]
            k = self._unit_kernel(part.features, z).mul_(part.weights[:, None])
            out[start:stop] = part.segment_sum(k)
        return torch.linalg.solve_triangular(chol, out.T, upper=False).T

    def _kernel(self, z1: Any, z2: Any) -> torch.Tensor:
        os_ = self._internal()[1]
        if isinstance(z1, _Embedded):  # inducing: the Nyström kernel
            return (z1.emb @ z2.emb.T).mul_(os_)
        out = torch.zeros(len(z1), len(z2), dtype=self.dtype, device=self.device)
        side = max(1, math.isqrt(_BLOCK))  # blocks of about side × side steps
        for lo2, hi2 in _chunks(z2, side):
            b = z2[lo2:hi2]
            for lo1, hi1 in _chunks(z1, max(1, _BLOCK // max(1, b.n_steps))):
                a = z1[lo1:hi1]
                k = self._unit_kernel(a.features, b.features)
                k.mul_(a.weights[:, None]).mul_(b.weights[None, :])
                out[lo1:hi1, lo2:hi2] = b.segment_sum(a.segment_sum(k).T).T
        return out.mul_(os_)

    def _pair_kernel(self, z1: Any, z2: Any, block: int = _BLOCK) -> torch.Tensor:
        """Σ_t Σ_t' w w k(ψ_1it, ψ_2it') of each pair i, ``(n,)``, without the n × n
        episode kernel: the pairs' step blocks, padded to the longest episode, about
        ``block`` kernel entries at a time."""
        os_ = self._internal()[1]
        if isinstance(z1, _Embedded):  # inducing: the Nyström kernel
            return (z1.emb * z2.emb).sum(-1).mul_(os_)
        out = torch.empty(len(z1), dtype=self.dtype, device=self.device)
        a_all, b_all = _padded(z1), _padded(z2)
        t = a_all[0].shape[1] * b_all[0].shape[1]
        per = max(1, block // max(1, t))
        ls = self._internal()[0]
        for lo in range(0, len(z1), per):
            fa, wa = a_all[0][lo : lo + per] / ls, a_all[1][lo : lo + per]
            fb, wb = b_all[0][lo : lo + per] / ls, b_all[1][lo : lo + per]
            sq = (
                (fa * fa).sum(-1)[:, :, None]
                + (fb * fb).sum(-1)[:, None, :]
                - 2.0 * fa @ fb.transpose(1, 2)
            )
            k = sq.clamp_(min=0.0).mul_(-0.5).exp_()
            out[lo : lo + per] = torch.einsum("nt,nts,ns->n", wa, k, wb)
        return out.mul_(os_)

    def _prior_variance(self, z: Any) -> torch.Tensor:
        """Σ_t Σ_t' w w k(ψ_it, ψ_it') of each query episode, ``(n,)`` (exact, with the
        inducing construction too: :meth:`_prior_residual`); episodes of one length at a
        time, as pairs with themselves (:meth:`_pair_kernel`, so nothing is padded).
        Embedded episodes keep it (``z.variance``): a posterior forms it once for its
        residual and its blocks of moments."""
        embedded = z if isinstance(z, _Embedded) else None
        if embedded is not None:
            if embedded.variance is not None:
                return embedded.variance
            z = embedded.steps
        out = torch.empty(len(z), dtype=self.dtype, device=self.device)
        lengths = z.lengths.to(self.device)
        for t in torch.unique(lengths).tolist():
            idx = torch.nonzero(lengths == t).reshape(-1)
            part = z[idx]
            out[idx] = self._pair_kernel(part, part, _VARIANCE_BLOCK)
        if embedded is not None:
            embedded.variance = out
        return out

    def _prior_residual(self, z: Any) -> tuple[torch.Tensor, torch.Tensor] | None:
        """With inducing points: each query episode's exact prior variance less its
        Nyström one, ``(n,)`` ≥ 0 (internal units; docs/algorithms.md §11.2), and the
        index of its first copy among ``z`` (the same steps and weights: an EPD sample
        that is also a candidate); else None."""
        if not isinstance(z, _Embedded):
            return None
        nystrom = (z.emb * z.emb).sum(-1).mul_(self._internal()[1])
        residual = (self._prior_variance(z) - nystrom).clamp_min_(0.0)
        steps = z.steps
        bounds = steps.offsets.tolist()
        feats = steps.features.detach().cpu().numpy()
        weights = steps.weights.detach().cpu().numpy()
        seen: dict[bytes, int] = {}
        first = [
            seen.setdefault(feats[lo:hi].tobytes() + weights[lo:hi].tobytes(), i)
            for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))
        ]
        return residual, torch.tensor(first, dtype=torch.long, device=residual.device)

    # ------------------------------------------------------------------- fit
    def _weight_space(self) -> bool:
        """Never: a step model's inducing construction replaces the step kernel (Nyström
        embeddings, :meth:`_embed`) and keeps the exact posterior over episodes."""
        return False

    def _check_inducing(self, names: Any = None, comparisons: bool = False) -> None:
        """Every answer is modelled (comparisons as signed episodes)."""

    def _use_inducing(self) -> bool:
        if self.method == "exact":
            return False
        if self.method == "inducing":
            return True
        return self._all_steps() > self.n_inducing

    def _all_steps(self) -> int:
        """Steps of every rated and compared episode."""
        extra = 0 if self._ca is None else self._ca.n_steps + self._cb.n_steps
        return self._x.n_steps + extra

    def _choose_inducing(self) -> torch.Tensor:
        """M scaled points by k-means++ seeding over the rated and observed steps."""
        pool = [self._x.features.detach().cpu().numpy()]
        if self._ca is not None:
            pool += [b.features.detach().cpu().numpy() for b in (self._ca, self._cb)]
        if self._reservoir is not None and self._reservoir.shape[0]:
            pool.append(self._reservoir)
        raw = np.unique(np.concatenate(pool), axis=0)
        x = (raw - self._x_shift.cpu().numpy()) / self._x_scale.cpu().numpy()
        m = min(self.n_inducing, x.shape[0])
        rng = np.random.default_rng([self.seed, self.n_ratings, 7])
        chosen = [int(rng.integers(x.shape[0]))]
        d2 = ((x - x[chosen[0]]) ** 2).sum(1)
        for _ in range(m - 1):
            total = d2.sum()
            if total <= 0:
                break
            j = int(rng.choice(x.shape[0], p=d2 / total))
            chosen.append(j)
            d2 = np.minimum(d2, ((x - x[j]) ** 2).sum(1))
        return torch.as_tensor(x[chosen], dtype=self.dtype, device=self.device)

    def fit(self) -> dict[str, Any]:
        """Maximise the log marginal likelihood of the ratings (as GPRewardModel.fit).

        Chooses the construction first (exact, or new inducing points when the rated
        steps exceed ``n_inducing`` with ``method="auto"``); both stay frozen until the
        next fit, as the transforms do. As GPRewardModel's, it computes gradients inside
        ``torch.no_grad()`` / ``torch.inference_mode()`` too, and a fit that raises
        leaves the model as it was (the construction included).
        """
        return super().fit()

    def _prepare_fit(self) -> None:
        """Refresh the transforms and choose the construction (inside :meth:`fit`'s
        grad mode, undone when the fit raises)."""
        if self.n_ratings == 0 and self.n_comparisons == 0:
            raise NotFittedError("fit: the model has no ratings; add(outcomes, ratings) first")
        self._refresh_transforms()
        self._inducing = self._choose_inducing() if self._use_inducing() else None

    def _fit_inputs(self) -> torch.Tensor:
        kern = self._gp.covar_module.base_kernel
        data = self._x.with_features((self._x.features - self._x_shift) / self._x_scale)
        kern.data = _thin(data, self.fit_steps) if self._inducing is not None else data
        kern.inducing = self._inducing
        return torch.arange(len(self._x), dtype=self.dtype, device=self.device)[:, None]

    # ------------------------------------------------------------ per step
    def step_mean(self, features: Any) -> torch.Tensor:
        """μ_f(ψ), the posterior mean of the latent per-step reward, ``(S,)`` rating units.

        Args:
            features: ``(S, p)`` step features (raw units), or a :class:`StepBatch`.

        It includes the prior's constant per-step reward c (see
        :meth:`_refresh_transforms`): with ``aggregate="sum"`` an episode's step means add
        up to its predicted rating :meth:`mean`, with ``"mean"`` they average to it. With
        comparisons only (no rating), it is the posterior mean the comparisons give.

        While p is unknown it is the prior's (c = 0 at every step); the model stays
        unbuilt.
        """
        if self.outcome_dim is None:
            return self._prior(features, "features", steps=True).step_mean(features)
        steps = self._steps(features)
        out = torch.full((len(steps),), self._y_mean, dtype=self.dtype, device=self.device)
        if self.n_ratings == 0 and self.n_comparisons == 0:  # the prior: c at every step
            return out
        psi = (steps.features - self._x_shift) / self._x_scale
        terms = self._step_terms()
        own = type(self)._unit_kernel is GPRewardModel._unit_kernel
        per = max(1, _BLOCK // terms.points.shape[0])
        for start in range(0, psi.shape[0], per):
            part = psi[start : start + per]
            k = _cached_unit_kernel(part, terms) if own else self._unit_kernel(part, terms.points)
            out[start : start + per] += (k @ terms.coef) * self._y_std
        return out

    def _step_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(points, c) with μ_f(ψ) = ȳ-offset + y_std · Σ_j c_j k̃(ψ, point_j), cached.

        Exact: the rated steps, c = os · w_t α_episode. Inducing: Z, c = os · L_ZZ⁻ᵀ Φ̃ᵀ α.
        """
        terms = self._step_terms()
        return terms.points, terms.coef

    def _step_terms(self) -> _StepTerms:
        """The cached :class:`_StepTerms` of the current posterior (remade when its
        factor changes)."""
        factor = self._factor()
        assert factor is not None
        if self._step_cache is not None and self._step_cache.key is factor[1]:
            return self._step_cache
        alpha = factor[1]
        os_ = self._internal()[1]
        obs = self._x
        if self._general():  # the functionals' coefficients: rater scales, signs
            obs, alpha = self._observations(), alpha * self._row_scale()
        if self._inducing is None:
            scaled = self._scale_x(obs)
            points = scaled.features
            coef = scaled.weights * alpha[scaled.episode_index] * os_
        else:
            emb = self._scale_x(obs).emb  # (n_obs, M)
            chol = self._inducing_factor()
            coef = torch.linalg.solve_triangular(chol.T, (emb.T @ alpha)[:, None], upper=True)
            points, coef = self._inducing, coef[:, 0] * os_
        ls = self._internal()[0]
        b = points / ls
        self._step_cache = _StepTerms(alpha, points, coef, ls, b, (b * b).sum(-1)[None, :], b.T)
        return self._step_cache

    @property
    def episode_offset(self) -> float:
        """The part of an episode's predicted rating that no step carries: 0.0 here.

        The prior mean is a per-step constant (see :meth:`step_mean`), so nothing is
        left for the episode's last step; integrations add this value there so that a
        model with an episode-level constant fits the same interface.
        """
        return 0.0

    def step_rewards(self, episodes: Any) -> list[np.ndarray]:
        """Per-step rewards of whole episodes: μ_f(ψ_t), plus :attr:`episode_offset` at the end.

        Args:
            episodes: episodes of step features (anything :meth:`as_outcomes` takes).

        Returns:
            One ``(T_i,)`` float64 array per episode. With ``aggregate="sum"`` each adds
            up to the episode's predicted rating :meth:`mean`; with ``"mean"`` their
            average is.

        While p is unknown they are the prior's; the model stays unbuilt.
        """
        if self.outcome_dim is None:
            return self._prior(episodes, "episodes").step_rewards(episodes)
        batch = self.as_outcomes(episodes, "episodes")
        r = self.step_mean(batch.features).cpu().numpy()
        out = [part.copy() for part in np.split(r, np.cumsum(batch.lengths.tolist())[:-1])]
        for part in out:
            part[-1] += self.episode_offset
        return out

    # ------------------------------------------------------------ copy/save
    @classmethod
    def _from_state(cls, state: Mapping[str, Any], device: torch.device) -> StepRewardModel:
        cfg = dict(state["config"])
        step = state["step"]
        return cls(
            int(cfg.pop("outcome_dim")),
            aggregate=step["aggregate"],
            method=step["method"],
            n_inducing=int(step["n_inducing"]),
            fit_steps=int(step["fit_steps"]),
            device=device,
            **cfg,
        )

    @classmethod
    def _check_state(cls, state: Any) -> dict[str, Any]:
        return _validate_step_state(state, None)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the model (tensors on CPU, plain types)."""
        if self.outcome_dim is None:
            raise NotFittedError("state_dict: the model has seen no episodes yet")
        state = super().state_dict()
        state["step"] = {
            "aggregate": self.aggregate,
            "method": self.method,
            "n_inducing": self.n_inducing,
            "fit_steps": self.fit_steps,
            "lengths": _cpu_copy(self._x.lengths),
            "inducing": None if self._inducing is None else _cpu_copy(self._inducing),
            "reservoir": torch.tensor(self._reservoir),
            "reservoir_seen": self._reservoir_seen,
        }
        return state

    def _config(self) -> dict[str, Any]:
        """GPRewardModel's config without the scaling keys (``method`` and
        ``n_inducing`` are kept in the state's ``step`` part, with ``fit_steps``)."""
        config = super()._config()
        for key in _SCALING_DEFAULTS:
            config.pop(key, None)
        return config

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` of a model of this configuration (checked as
        :meth:`GPRewardModel.load_state_dict`; a model with ``step_dim`` None takes the
        state's). The model is unchanged when it raises.

        Raises:
            StoreError, ShapeError, ValueRangeError: each message starting with ``state``.
        """
        clean = _validate_step_state(state, self.outcome_dim)
        self._check_config(clean)
        self._restore(clean)

    def _restore(self, state: Mapping[str, Any]) -> None:
        step = state["step"]
        kw = {"dtype": self.dtype, "device": self.device}
        if self.outcome_dim is None:
            self._build(int(state["config"]["outcome_dim"]))
        base = dict(state)
        feats = torch.as_tensor(state["train_x"]).to(**kw)
        lengths = torch.as_tensor(step["lengths"]).to(device=self.device, dtype=torch.long)
        base["train_x"] = feats
        super()._restore(base)
        self.aggregate = step["aggregate"]  # before _weighted: the weights follow it
        self._x = self._weighted(StepBatch(feats, lengths))
        self._inducing = (
            None if step["inducing"] is None else torch.as_tensor(step["inducing"]).to(**kw)
        )
        self._reservoir = torch.as_tensor(step["reservoir"]).numpy().astype(np.float64).copy()
        self._reservoir_seen = int(step["reservoir_seen"])
        self._cache = None

    def __repr__(self) -> str:
        if self.outcome_dim is None:
            return f"StepRewardModel(step_dim=None, aggregate={self.aggregate!r})"
        ls = ", ".join(f"{v:.3g}" for v in self.lengthscale.tolist())
        mode = "inducing" if self.uses_inducing else "exact"
        return (
            f"StepRewardModel(step_dim={self.outcome_dim}, aggregate={self.aggregate!r}, "
            f"n_ratings={self.n_ratings}, n_steps={self.n_steps}, {mode}, "
            f"lengthscale=[{ls}], outputscale={self.outputscale:.4g}, noise={self.noise:.4g})"
        )


def _validate_step_state(state: Any, step_dim: int | None) -> dict[str, Any]:
    """Check a :meth:`StepRewardModel.state_dict`; return it with clean values."""
    if not isinstance(state, Mapping) or not isinstance(state.get("step"), Mapping):
        raise StoreError("state: expected a mapping from StepRewardModel.state_dict()")
    step = dict(state["step"])
    keys = {
        "aggregate",
        "method",
        "n_inducing",
        "fit_steps",
        "lengths",
        "inducing",
        "reservoir",
        "reservoir_seen",
    }
    if set(step) != keys:
        raise StoreError(
            f"state: step expected the keys {sorted(keys)}, got {sorted(map(str, step))}"
        )
    if step["aggregate"] not in _AGGREGATES or step["method"] not in METHODS:
        raise StoreError("state: step aggregate/method not recognised")
    cfg = state.get("config")
    if isinstance(cfg, Mapping) and any(key in cfg for key in _SCALING_DEFAULTS):
        raise StoreError(
            "state: config expected none of the keys "
            f"{sorted(_SCALING_DEFAULTS)} (a step model keeps method and n_inducing in step)"
        )
    for key in ("n_inducing", "fit_steps"):
        n_ind = step[key]
        if not (is_int(n_ind) and n_ind >= 1):
            raise StoreError(f"state: step {key} expected an int >= 1, got {n_ind!r}")
    lengths = step["lengths"]
    if not isinstance(lengths, torch.Tensor) or lengths.ndim != 1 or lengths.is_floating_point():
        raise StoreError("state: step lengths expected a 1-D integer tensor")
    if bool((lengths < 1).any()):
        raise ValueRangeError("state: step lengths expected values >= 1")
    step["lengths"] = _cpu_copy(lengths)  # the model restored from it never holds the caller's
    rest = {k: v for k, v in state.items() if k != "step"}
    x = rest.get("train_x")
    y = rest.get("train_y")
    if not isinstance(x, torch.Tensor) or x.ndim != 2 or int(lengths.sum()) != x.shape[0]:
        raise ShapeError("state: train_x expected (S, p) rows matching the step lengths")
    if not isinstance(y, torch.Tensor) or y.shape != lengths.shape:
        raise ShapeError("state: train_y expected one rating per episode")
    # the base checks see one row per rating: the episodes' first steps
    probe = dict(rest)
    probe["train_x"] = x[:0] if x.shape[0] == 0 else x[torch.cumsum(lengths, 0) - lengths]
    clean = _validate_state(probe, step_dim, episodes=True)
    d = int(clean["config"]["outcome_dim"])
    clean["train_x"] = _state_array(rest, "train_x", (int(x.shape[0]), d), max_abs=MAX_ABS)
    for key in ("inducing",):
        if step[key] is not None:
            z = step[key]
            # (an exact model's is None: a model never holds 0 inducing points)
            if not isinstance(z, torch.Tensor) or z.ndim != 2 or z.shape[1] != d or not len(z):
                raise ShapeError(f"state: step {key} expected (M >= 1, {d})")
            step[key] = _state_array(step, key, tuple(z.shape), max_abs=MAX_ABS)
    res = step["reservoir"]
    if not isinstance(res, torch.Tensor) or res.ndim != 2 or res.shape[1] != d:
        raise ShapeError(f"state: step reservoir expected (n, {d})")
    if res.shape[0] > _RESERVOIR:  # the rules of check_observation_state
        raise ShapeError(f"state: step reservoir expected at most {_RESERVOIR} rows")
    step["reservoir"] = _state_array(step, "reservoir", tuple(res.shape), max_abs=MAX_ABS)
    seen = step["reservoir_seen"]
    if not (is_int(seen) and seen >= res.shape[0]):
        raise StoreError(
            f"state: step reservoir_seen expected an int >= the reservoir's {res.shape[0]} "
            f"rows, got {seen!r}"
        )
    clean["step"] = step
    return clean
