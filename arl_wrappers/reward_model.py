"""Gaussian-process reward model over episode outcomes (paper Section 2.1).

An ARD squared-exponential GP on scaled outcomes and standardised ratings, defined
with GPyTorch and fitted by ML-II; exact up to ``max_exact`` ratings, inducing points
beyond. Units, value range and the prediction formulas: docs/algorithms.md §2 and §12.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gpytorch
import numpy as np
import torch
from botorch.models.gpytorch import GPyTorchModel

from arl_wrappers import _parallel
from arl_wrappers._atomic import atomic_write
from arl_wrappers._validation import (
    as_matrix,
    as_vector,
    check_flag,
    check_int,
    check_positive,
    is_int,
)
from arl_wrappers.answers import Answers, _cpu_copy, _rater_names
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.gp_fit import DegenerateRatingsWarning, Fitting, NumericalWarning
from arl_wrappers.gp_fit import robust_cholesky as _robust_cholesky
from arl_wrappers.gp_scaling import Scaling, _Stats
from arl_wrappers.inducing import LowRankPosterior, greedy_inducing, low_rank_posterior
from arl_wrappers.model_state import FORMAT_VERSION as _FORMAT_VERSION
from arl_wrappers.model_state import LENGTHSCALE_BOUNDS, MAX_ABS, OUTPUTSCALE_BOUNDS
from arl_wrappers.model_state import validate_state as _validate_state

__all__ = [
    "MAX_ABS",
    "DegenerateRatingsWarning",
    "GPPosterior",
    "GPRewardModel",
    "NumericalWarning",
]

_PREDICT_CHUNK = 8192
#: fewest outcomes per block where the posterior's blocks are shared among threads
_PARALLEL_COLUMNS = 256
#: largest factor (ratings x outcomes) kept in a caller's scratch between calls (32 MiB)
_KEPT_FACTOR_ELEMENTS = 2**22
#: how the posterior is computed (``method`` of GPRewardModel and StepRewardModel)
METHODS = ("auto", "exact", "inducing")
#: the scaling configuration, written to a state only where it differs from these
_SCALING_DEFAULTS = {
    "method": "auto",
    "n_inducing": 256,
    "max_exact": 2000,
    "fit_ratings": 1000,
    "ard": True,
}
#: the configuration a state's numbers depend on: a state saved under another is refused
#: by load_state_dict (the scaling of outcomes and ratings, the noise floor, one or d
#: lengthscales, how raters' parameters and comparison noises are slotted)
_STATE_CONFIG = (
    "standardize",
    "scale_outcomes",
    "noise_floor",
    "ard",
    "rater_model",
    "tie_comparison_noise",
)
#: every configuration a state writes only where it differs from these defaults
_OPTIONAL_CONFIG = {
    "rater_model": "affine",
    "comparison_noise": 1.0,
    "tie_comparison_noise": True,
    **_SCALING_DEFAULTS,
}


def _plain(value: Any) -> Any:
    """A configuration value with tuples as lists and NumPy scalars as Python ones
    (to compare a state's config, as saved and read back, with a model's)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


#: Largest ``noise_floor`` (internal units). The internal outputscale is bounded by
#: 1e6, so a floor of 1e12 already makes every rating noise 1e6 times the largest
#: signal; far larger floors (>= ~3e38, float32's range) break the optimiser's bounds.
_MAX_NOISE_FLOOR = 1e12
#: Largest ``outcome_dim`` (a step model's step_dim too): far above any outcome or
#: step-feature vector the kernel is meant for, and it keeps the (d,) statistics and
#: lengthscales allocatable (``10**30`` failed inside torch, naming no argument).
_MAX_OUTCOME_DIM = 10**6
#: Bounds of a hyperprior's log-normal (loc, scale): exp(loc) and ((log θ − loc)/scale)²
#: stay finite for every θ the constraints allow.
_MAX_PRIOR_LOC = 100.0
_PRIOR_SCALE_RANGE = (1e-6, 1e6)
_LOG2E = 1.0 / math.log(2.0)
#: CPU: elements (rows × columns) of one covariance block ``divided_rows`` forms through
#: ``covariance``, and the fewest columns per block (bounds the kernel calls)
_COV_BLOCK_ELEMENTS = 2**20
_COV_MIN_COLUMNS = 256
#: largest |a|²/2 (a: a scaled outcome over the lengthscales) of the three-pass gain
#: rows: their exponent a·b − |a|²/2 − |b|²/2 then keeps an absolute error near 1e-12
_SE_MAX_HALF = 1e4


class _ExactGP(gpytorch.models.ExactGP, GPyTorchModel):
    """Zero-mean GP with a scaled squared-exponential kernel (ARD, or one lengthscale).

    The BoTorch mixin only supplies what ``fit_gpytorch_mll_scipy`` expects of a model
    (input transforms: none here).
    """

    _num_outputs = 1

    def __init__(
        self,
        train_x: torch.Tensor | None,
        train_y: torch.Tensor | None,
        likelihood: gpytorch.likelihoods.GaussianLikelihood,
        dim: int,
        lengthscale_bounds: tuple[float, float],
        ard: bool = True,
    ) -> None:
        super().__init__(train_x, train_y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(
                ard_num_dims=dim if ard else None,
                lengthscale_constraint=gpytorch.constraints.Interval(*lengthscale_bounds),
            ),
            outputscale_constraint=gpytorch.constraints.Interval(*OUTPUTSCALE_BOUNDS),
        )

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


_PRIOR_NAMES = ("lengthscale", "outputscale", "noise")


def _check_hyperpriors(
    hyperpriors: Mapping[str, tuple[float, float]] | None,
) -> dict[str, tuple[float, float]]:
    if hyperpriors is None:
        return {}
    if not isinstance(hyperpriors, Mapping):
        raise ConfigurationError(
            f"hyperpriors: expected a mapping of {_PRIOR_NAMES} to (loc, scale), got "
            f"{type(hyperpriors).__name__}"
        )
    out: dict[str, tuple[float, float]] = {}
    for name, value in hyperpriors.items():
        if name not in _PRIOR_NAMES:
            raise ConfigurationError(f"hyperpriors: unknown key {name!r}; expected {_PRIOR_NAMES}")
        bad = ConfigurationError(
            f"hyperpriors: {name!r} expected (loc, scale) of a log-normal, got {value!r}"
        )
        if isinstance(value, str | bytes | Mapping):
            raise bad
        try:
            pair = list(value)
        except TypeError:
            raise bad from None
        if len(pair) != 2 or any(isinstance(v, str | bytes) for v in pair):
            raise bad
        try:
            loc, scale = float(pair[0]), float(pair[1])
        except (TypeError, ValueError):
            raise bad from None
        if not (math.isfinite(loc) and math.isfinite(scale) and scale > 0):
            raise ConfigurationError(
                f"hyperpriors: {name!r} needs a finite loc and a scale > 0, got {value!r}"
            )
        lo, hi = _PRIOR_SCALE_RANGE
        if abs(loc) > _MAX_PRIOR_LOC or not lo <= scale <= hi:
            raise ConfigurationError(
                f"hyperpriors: {name!r} needs |loc| <= {_MAX_PRIOR_LOC:g} and a scale in "
                f"[{lo:g}, {hi:g}], got {value!r}"
            )
        out[name] = (loc, scale)
    return out


def _register_prior(
    gp: _ExactGP,
    likelihood: gpytorch.likelihoods.GaussianLikelihood,
    name: str,
    prior: gpytorch.priors.Prior,
) -> None:
    """Attach a log-normal prior on an internal hyper-parameter (MAP instead of ML-II)."""
    if name == "lengthscale":
        k = gp.covar_module.base_kernel
        k.register_prior(
            "lengthscale_prior", prior, lambda m: m.lengthscale, lambda m, v: m._set_lengthscale(v)
        )
    elif name == "outputscale":
        k = gp.covar_module
        k.register_prior(
            "outputscale_prior",
            prior,
            lambda m: m.outputscale,
            lambda m, v: m._set_outputscale(v),
        )
    else:
        likelihood.noise_covar.register_prior(
            "noise_prior", prior, lambda m: m.noise, lambda m, v: m._set_noise(v)
        )


def _check_flag(value: Any, name: str) -> bool:
    """A bool (or 0/1); anything else (e.g. the string ``"False"``) is refused."""
    if isinstance(value, bool | np.bool_) or (is_int(value) and int(value) in (0, 1)):
        return bool(value)
    raise ConfigurationError(f"{name}: expected True or False, got {value!r}")


def _check_device(device: Any) -> torch.device:
    """A torch device on which tensors can actually be created."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ConfigurationError(f"device: expected a torch device, got {device!r}") from exc
    if dev.type == "meta":
        raise ConfigurationError("device: 'meta' tensors hold no values; use 'cpu' or 'cuda'")
    try:
        torch.zeros(1, dtype=torch.float64, device=dev)
    except (RuntimeError, AssertionError, ValueError) as exc:
        raise ConfigurationError(f"device: {device!r} is not usable here: {exc}") from exc
    return dev


@dataclass
class _Inducing:
    """The inducing posterior's cache: scaled inducing points and the DTC factors."""

    points: torch.Tensor  # (M, d) scaled outcomes
    posterior: LowRankPosterior


def _squares(v: torch.Tensor, spare: torch.Tensor) -> torch.Tensor:
    """``v * v`` with ``v``'s layout, written over ``spare`` (a contiguous tensor of as
    many elements that is no longer needed: no fresh pages) where ``v`` is dense by rows
    or by columns; the same values, summed in the same order, as ``v * v``."""
    dense = v.dim() == 2 and (v.is_contiguous() or v.stride() == (1, v.shape[0]))
    if not (dense and spare.is_contiguous() and spare.numel() == v.numel()):
        return v * v
    if spare.dtype != v.dtype or spare.device != v.device:
        return v * v
    return torch.mul(v, v, out=spare.as_strided(v.shape, v.stride()))


class GPPosterior:
    """The latent posterior f(O) | D at N outcomes, in rating units.

    Holds the mean ``(N,)``, the latent variance ``(N,)`` (β excluded) and the factor
    ``V = L⁻¹ k(X, O)`` ``(m, N)`` so that columns of the N×N latent covariance
    ``C = k(O, O) − Vᵀ V`` can be formed on demand (``covariance(cols)``) without
    ever holding all of C: EPD chunks over candidate columns with it.

    Attributes:
        outcomes: ``(N, d)`` the outcomes (raw units), float64.
        mean: ``(N,)`` posterior mean μ in rating units.
        variance: ``(N,)`` latent posterior variance (without β), rating units².
        noise: β, the rating-noise variance (rating units²).
    """

    def __init__(
        self,
        model: GPRewardModel,
        outcomes: torch.Tensor,
        threads: int | None = None,
        scratch: dict[str, Any] | None = None,
    ) -> None:
        self._model = model
        self.outcomes = outcomes.clone()  # the caller's own array/tensor stays theirs
        self._z = model._scale_x(outcomes)
        # the prior variance the kernel leaves out (N,), and each input's first copy
        # among the N (a sample that is also a candidate is one variable), or None;
        # first, so that a model may keep what it computed for it on ``self._z``
        self._residual = model._prior_residual(self._z)
        self.mean, self.variance, self._v = model._latent_moments(
            self._z,
            keep_factor=True,
            offset=model._offset(outcomes),
            threads=threads,
            scratch=scratch,
        )
        self.noise = model.noise
        self._se: tuple[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None] | None = None

    def __len__(self) -> int:
        return int(self.outcomes.shape[0])

    def covariance(
        self,
        cols: torch.Tensor | slice | None = None,
        rows: torch.Tensor | slice | None = None,
    ) -> torch.Tensor:
        """A block ``C[rows, cols]`` of the latent posterior covariance, rating units².

        Args:
            cols: indices (or a slice) of the columns; None for all N.
            rows: indices (or a slice) of the rows; None for all N.

        Returns:
            ``(len(rows), len(cols))``, contiguous; ``(N, N)`` with neither.
        """
        cols = slice(None) if cols is None else cols
        rows = slice(None) if rows is None else rows
        k = self._model._kernel(self._z[rows], self._z[cols])
        if self._residual is not None:  # the prior variance the kernel leaves out
            self._add_residual(k, rows, cols)
        if self._v is not None:
            k.addmm_(self._v[:, rows].T, self._v[:, cols], alpha=-1.0)
        return k.mul_(self._model._y_std**2)

    def _add_residual(self, k: torch.Tensor, rows: Any, cols: Any) -> None:
        """``k[i, j] += r`` where row i and column j are copies of one input (its first
        copy's index equal), in O((R + C) log C) memory: matches found by sorting the
        columns' first copies (no R × C mask)."""
        assert self._residual is not None
        res, first = self._residual
        gr, gc = first[rows].contiguous(), first[cols].contiguous()
        order = torch.argsort(gc)
        sorted_gc = gc[order]
        lo = torch.searchsorted(sorted_gc, gr)
        count = torch.searchsorted(sorted_gc, gr, right=True) - lo
        i = torch.repeat_interleave(torch.arange(len(gr), device=gr.device), count)
        within = torch.arange(len(i), device=gr.device) - torch.repeat_interleave(
            torch.cumsum(count, 0) - count, count
        )
        j = order[lo[i] + within]
        k.index_put_((i, j), res[rows][i], accumulate=True)

    def divided_rows(
        self, r0: int, r1: int, n_cols: int, denom: torch.Tensor, out: torch.Tensor
    ) -> None:
        """``out = C[r0:r1, :n_cols] / denom[:, None]`` in place (``out`` ``(r1 − r0,
        n_cols)`` contiguous, ``denom`` ``(r1 − r0,)`` > 0, rating units²): rows of the
        latent covariance, each over its divisor (EPD's gain rows, with C_jj + β).

        For this model's squared-exponential kernel a block takes three passes over
        ``out``: one small product gives every entry's exponent with the divisor folded
        in, ``log2(e)·(a_j·b_i − |a_j|²/2 − |b_i|²/2 + log(s² θ0² / denom_j))``, then
        ``exp2`` in place and the factor product ``(V_j s² / denom_j)ᵀ V_i`` subtracted in
        place (written by hand: :meth:`covariance` takes about eight passes, over a block
        that leaves the cache). A subclass with another kernel forms :meth:`covariance`
        in column blocks of about ``_COV_BLOCK_ELEMENTS`` entries instead (its
        elementwise passes then run in cache).
        """
        model = self._model
        rows = slice(r0, r1)
        form = self._se_rows(n_cols) if self._se_kernel() else None
        if form is None:
            cpu = self.mean.device.type == "cpu"
            step = max(_COV_MIN_COLUMNS, _COV_BLOCK_ELEMENTS // (r1 - r0)) if cpu else n_cols
            for c0 in range(0, n_cols, step):
                c1 = min(c0 + step, n_cols)
                block = self.covariance(slice(c0, c1), rows=rows)
                torch.div(block, denom[:, None], out=out[:, c0:c1])
            return
        a, half, bt = form
        ys2 = float(model._y_std) ** 2
        log_c = math.log(model._internal()[1] * ys2) - torch.log(denom)
        one = torch.ones(r1 - r0, 1, dtype=a.dtype, device=a.device)
        lhs = torch.cat([a[rows], (log_c - half[rows])[:, None], one], 1).mul_(_LOG2E)
        torch.mm(lhs, bt, out=out)  # (J, n_cols) exponents, base 2
        out.exp2_()  # (as accurate as exp, and faster in torch)
        if self._v is not None:
            vr = self._v[:, rows] * (ys2 / denom)  # (m, J)
            out.addmm_(vr.T, self._v[:, :n_cols], alpha=-1.0)

    def has_panels(self) -> bool:
        """Whether :meth:`divided_panel` can form this posterior's gain matrix (this
        model's squared-exponential kernel, no far outcomes); makes the lazy state it
        needs, so call it on one thread before sharing panels among several."""
        return self._se_kernel() and self._se_rows(len(self)) is not None

    def divided_panel(
        self, r0: int, r1: int, denom: torch.Tensor, out: torch.Tensor, buf: torch.Tensor
    ) -> None:
        """Panel ``r0:r1`` of ``out = C / denom[:, None]`` over all N outcomes (``out``
        ``(N, N)``, ``denom`` ``(N,)`` > 0, rating units²): ``out[r0:r1, r0:]`` and its
        mirror ``out[r1:, r0:r1]``, both from the one block ``C[r0:r1, r0:]`` (C is
        symmetric, so panels of disjoint rows fill ``out`` with half the products of
        :meth:`divided_rows`; written by hand: no library forms a symmetric product's
        blocks with a kernel). ``buf``: scratch of at least ``(r1 − r0)(N − r0)``
        elements. Only where :meth:`has_panels` (called first, on one thread)."""
        n = len(self)
        a, half, top = self._se_rows(n)  # type: ignore[misc]
        ys2 = float(self._model._y_std) ** 2
        log_c = math.log(self._model._internal()[1] * ys2)
        one = torch.ones(r1 - r0, 1, dtype=a.dtype, device=a.device)
        lhs = torch.cat([a[r0:r1], (log_c - half[r0:r1])[:, None], one], 1).mul_(_LOG2E)
        block = buf[: (r1 - r0) * (n - r0)].view(r1 - r0, n - r0)
        torch.mm(lhs, top[:, r0:], out=block)  # exponents, base 2
        block.exp2_()
        if self._v is not None:
            block.addmm_((self._v[:, r0:r1] * ys2).T, self._v[:, r0:], alpha=-1.0)
        torch.div(block, denom[r0:r1, None], out=out[r0:r1, r0:])
        if r1 < n:
            torch.div(block[:, r1 - r0 :].T, denom[r1:, None], out=out[r1:, r0:r1])

    def _se_kernel(self) -> bool:
        """Whether the model's kernel is GPRewardModel's own squared exponential."""
        kind = type(self._model)
        return kind._kernel is GPRewardModel._kernel and (
            kind._unit_kernel is GPRewardModel._unit_kernel
        )

    def _se_rows(self, n_cols: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """``(a (N, d), |a|²/2 (N,), [a; 1; −|a|²/2]ᵀ of the first n_cols (d + 2, n_cols))``
        with ``a`` the scaled outcomes over the lengthscales (made once per ``n_cols``);
        None where some |a|²/2 exceeds ``_SE_MAX_HALF`` (the exponent's three terms would
        cancel to less than its accuracy: far outcomes take ``covariance``)."""
        if self._se is None or self._se[0] != n_cols:
            a = self._z / self._model._internal()[0]
            half = 0.5 * (a * a).sum(-1)
            if not bool((half <= _SE_MAX_HALF).all()):
                self._se = (n_cols, None)
            else:
                one = torch.ones_like(half)[:, None]
                top = torch.cat([a[:n_cols], one[:n_cols], -half[:n_cols, None]], 1)
                self._se = (n_cols, (a, half, top.T.contiguous()))
        return self._se[1]

    def covariance_pairs(self, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """The entries ``C[rows[k], cols[k]]`` ``(K,)`` of the latent covariance (rating units²)."""
        out = torch.empty(len(rows), dtype=self.mean.dtype, device=self.mean.device)
        step = 1024
        for lo in range(0, len(rows), step):
            r, c = rows[lo : lo + step], cols[lo : lo + step]
            k = self._model._pair_kernel(self._z[r], self._z[c])
            if self._residual is not None:
                res, first = self._residual
                k = k + torch.where(first[r] == first[c], res[r], 0.0)
            if self._v is not None:
                k = k - (self._v[:, r] * self._v[:, c]).sum(0)
            out[lo : lo + step] = k
        return out * self._model._y_std**2


class GPRewardModel(Scaling, Fitting, Answers):
    """GP reward model p(R | o, D) over d-dimensional outcomes, from ratings and comparisons.

    Args:
        outcome_dim: d, the length of an outcome vector (an int in [1, 10**6]).
        standardize: standardise ratings internally (zero mean, unit variance of the
            ratings at fit time). ``False``: a raw zero-mean GP on the ratings.
        scale_outcomes: scale outcomes by the mean/std of all observed outcomes.
        device: torch device of all tensors (``"cpu"``, ``"cuda"``).
        noise_floor: lower bound of β in the internal units (standardised ratings
            when ``standardize``, else rating units²), in (0, 1e12].
        n_restarts: L-BFGS restarts of :meth:`fit` (the first starts from the
            current/heuristic hyper-parameters, the others from random ones).
        max_iter: L-BFGS iterations per restart.
        seed: seed of the restart initialisations.
        optimizer: ``"scipy"`` — L-BFGS-B through BoTorch's ``fit_gpytorch_mll_scipy``
            (default); ``"torch"`` — ``torch.optim.LBFGS`` with a strong-Wolfe line
            search on GPyTorch's unconstrained parameters (kept as the reference
            that ``benchmarks/speed/bench_gp.py`` measures BoTorch's helper against).
        hyperpriors: optional log-normal priors on the internal hyper-parameters,
            ``{"lengthscale" | "outputscale" | "noise": (loc, scale)}`` of log θ
            (lengthscales of the scaled outcomes, variances of the standardised
            ratings); :meth:`fit` then maximises the marginal likelihood plus the
            log priors (MAP, GPyTorch's registered priors) instead of ML-II. Default
            None: ML-II, as in the paper. Useful with very few ratings, where ML-II
            may explain every rating as noise or pick extreme lengthscales.
        rater_model: ratings of several raters — ``"affine"``: each rater's own noise,
            offset and scale (the first rater is the reference); ``"noise"``: own noise
            only; ``"pooled"``: one noise for all (one rater: all three are the same).
        comparison_noise: β_c, a comparison's noise (P(a ≻ b) = Φ(Δf/√(2β_c)), internal
            units, in [1e-4, 1e4], the bounds a fit keeps); held fixed when there are no
            ratings (only its ratio to the outputscale is identifiable then; 1.0 is
            BoTorch PairwiseGP's convention), fitted per rater otherwise (for a rater
            who also rates, see ``tie_comparison_noise``).
        tie_comparison_noise: ``True`` (default) — a rater who also rates compares
            with the noise of their ratings, β_c,r = β_r / s_r² (Thurstone's two
            perceptions, each as noisy as a rating), so it is not fitted on its own:
            ML-II drives a free β_c towards its lower bound whenever the GP orders
            every compared pair as answered (docs/comparisons.md §3); ``False`` — each
            comparing rater's β_c fitted on its own. A rater who only compares has
            its own β_c either way.
        method: ``"exact"`` — the posterior on the Cholesky factor of all m ratings;
            ``"inducing"`` — the DTC posterior on ``n_inducing`` inducing points chosen
            among the rated outcomes (greedy pivoted Cholesky), O(m M²) to build and
            O(N M²) to predict, with the hyper-parameters fitted on ``fit_ratings``
            ratings drawn at random; ratings of one rater only (comparisons and
            several raters need the exact posterior); ``"auto"`` (default) — exact up
            to ``max_exact`` ratings, inducing beyond (docs/scaling.md has the
            measured error and speed).
        n_inducing: M, the largest number of inducing points.
        max_exact: with ``method="auto"``, the most ratings the exact posterior takes.
        fit_ratings: with the inducing posterior, the ratings :meth:`fit` uses.
        ard: ``True`` (default) — one lengthscale per outcome dimension (ARD);
            ``False`` — one lengthscale for all (isotropic in outcome units: with
            ``scale_outcomes`` every dimension is then divided by the same scale, the
            root mean square of the per-dimension stds). A model whose kernel has no
            single-lengthscale form (``StepRewardModel``) refuses ``False``.

    Example:
        >>> import numpy as np
        >>> model = GPRewardModel(outcome_dim=2, standardize=False, scale_outcomes=False)
        >>> model.add(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([1.0, -1.0]))
        >>> model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.01)
        >>> mean, std = model.predict(np.array([[0.0, 0.0]]))
        >>> round(float(mean[0]), 3)
        0.984
    """

    #: whether the kernel has a one-lengthscale form (``ard=False``)
    _isotropic_kernel = True

    def __init__(
        self,
        outcome_dim: int,
        standardize: bool = True,
        scale_outcomes: bool = True,
        device: str | torch.device = "cpu",
        noise_floor: float = 1e-4,
        n_restarts: int = 2,
        max_iter: int = 200,
        seed: int = 0,
        optimizer: str = "scipy",
        hyperpriors: Mapping[str, tuple[float, float]] | None = None,
        rater_model: str = "affine",
        comparison_noise: float = 1.0,
        tie_comparison_noise: bool = True,
        method: str = "auto",
        n_inducing: int = 256,
        max_exact: int = 2000,
        fit_ratings: int = 1000,
        ard: bool = True,
    ) -> None:
        if not isinstance(method, str) or method not in METHODS:
            raise ConfigurationError(f"method: expected one of {METHODS}, got {method!r}")
        n_inducing = check_int(n_inducing, "n_inducing")
        max_exact = check_int(max_exact, "max_exact")
        fit_ratings = check_int(fit_ratings, "fit_ratings")
        if not isinstance(optimizer, str) or optimizer not in ("scipy", "torch"):
            raise ConfigurationError(f"optimizer: expected 'scipy' or 'torch', got {optimizer!r}")
        outcome_dim = check_int(outcome_dim, "outcome_dim", 1, _MAX_OUTCOME_DIM)
        n_restarts = check_int(n_restarts, "n_restarts")
        max_iter = check_int(max_iter, "max_iter")
        seed = check_int(seed, "seed", 0)
        standardize = _check_flag(standardize, "standardize")
        self.ard = _check_flag(ard, "ard")
        self.tie_comparison_noise = _check_flag(tie_comparison_noise, "tie_comparison_noise")
        scale_outcomes = _check_flag(scale_outcomes, "scale_outcomes")
        if isinstance(noise_floor, str | bytes):
            raise ValueRangeError(f"noise_floor: expected a number, got {noise_floor!r}")
        noise_floor = check_positive(noise_floor, "noise_floor")
        if noise_floor > _MAX_NOISE_FLOOR:
            raise ValueRangeError(
                f"noise_floor: expected a number <= {_MAX_NOISE_FLOOR:g}, got {noise_floor:g}"
            )
        self.device = _check_device(device)
        hyperpriors = _check_hyperpriors(hyperpriors)
        self.optimizer = optimizer
        self.outcome_dim = outcome_dim
        self.standardize = standardize
        self.scale_outcomes = scale_outcomes
        self.noise_floor = noise_floor
        self.n_restarts = n_restarts
        self.max_iter = max_iter
        self.seed = seed
        self.method = method
        self.n_inducing = n_inducing
        self.max_exact = max_exact
        self.fit_ratings = fit_ratings
        self.dtype = torch.float64

        d = self.outcome_dim
        self._stats = _Stats(0, np.zeros(d), np.zeros(d))
        self._x = torch.empty(0, d, dtype=self.dtype, device=self.device)  # raw outcomes
        self._y = torch.empty(0, dtype=self.dtype, device=self.device)  # raw ratings
        self._fitted = False
        # frozen transforms (docs/algorithms.md §2.2)
        self._x_shift = torch.zeros(d, dtype=self.dtype, device=self.device)
        self._x_scale = torch.ones(d, dtype=self.dtype, device=self.device)
        self._y_mean = 0.0
        self._y_std = 1.0
        self._likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(self.noise_floor)
        )
        self._gp = self._make_gp(d)
        if not self.ard and not self._isotropic_kernel:
            raise ConfigurationError(
                f"ard: {type(self).__name__} has no isotropic kernel; expected True, got False"
            )
        self._gp.to(device=self.device, dtype=self.dtype)
        self._likelihood.to(device=self.device, dtype=self.dtype)
        self.hyperpriors = hyperpriors
        for name, (loc, scale) in self.hyperpriors.items():
            prior = gpytorch.priors.LogNormalPrior(
                torch.tensor(loc, dtype=self.dtype), torch.tensor(scale, dtype=self.dtype)
            )
            _register_prior(self._gp, self._likelihood, name, prior)
        self._set_internal(lengthscale=np.ones(d), outputscale=1.0, noise=0.1)
        # (L, alpha) of the exact posterior, or the inducing one
        self._cache: tuple[torch.Tensor, torch.Tensor] | _Inducing | None = None
        self._init_answers(rater_model, comparison_noise)

    def _make_gp(self, d: int) -> _ExactGP:
        """The GPyTorch model that :meth:`fit` optimises (a subclass may change the kernel)."""
        return _ExactGP(None, None, self._likelihood, d, LENGTHSCALE_BOUNDS, ard=self.ard)

    # ------------------------------------------------------------------ data
    @property
    def n_ratings(self) -> int:
        """m, the number of rated outcomes in the training set."""
        return int(self._y.shape[0])

    @property
    def train_outcomes(self) -> torch.Tensor:
        """``(m, d)`` rated outcomes, raw units (a copy)."""
        return self._x.clone()

    @property
    def train_ratings(self) -> torch.Tensor:
        """``(m,)`` ratings, rating units (a copy)."""
        return self._y.clone()

    @property
    def n_observed(self) -> int:
        """How many outcomes fed the scaling statistics."""
        return self._stats.count

    def as_outcomes(self, outcomes: Any, name: str = "outcomes") -> torch.Tensor:
        """Check ``outcomes`` as this model's inputs (what every method taking outcomes does).

        Args:
            outcomes: ``(N, d)`` array-like or tensor (a ``(d,)`` vector is one row).
            name: the argument name used in error messages.

        Returns:
            ``(N, d)`` finite float64 tensor on the model's device, ``|values| <= MAX_ABS``.

        Raises:
            ShapeError, ValueRangeError: naming ``name``.
        """
        if isinstance(outcomes, torch.Tensor) and outcomes.ndim == 2 and not outcomes.is_complex():
            if outcomes.shape[1] != self.outcome_dim:
                raise ShapeError(
                    f"{name}: expected shape (N, {self.outcome_dim}), got {tuple(outcomes.shape)}"
                )
            if outcomes.shape[0] == 0:
                raise ValueRangeError(f"{name}: expected at least one row, got an empty array")
            out = outcomes.detach().to(device=self.device, dtype=self.dtype)
            if not bool(torch.isfinite(out).all()):
                raise ValueRangeError(f"{name}: expected finite values, got NaN/inf entries")
            largest = float(out.abs().max())
            if largest > MAX_ABS:
                raise ValueRangeError(
                    f"{name}: expected |values| <= {MAX_ABS:.3g}, got {largest:.3g}"
                )
            return out
        arr = as_matrix(outcomes, name, dim=self.outcome_dim, max_abs=MAX_ABS)
        return torch.as_tensor(arr, dtype=self.dtype, device=self.device)

    def _as_ratings(self, ratings: Any, n: int) -> torch.Tensor:
        """``(n,)`` finite float64 ratings with ``|value| <= MAX_ABS`` on the device."""
        arr = as_vector(ratings, "ratings", length=n, max_abs=MAX_ABS)
        return torch.as_tensor(arr, dtype=self.dtype, device=self.device)

    def observe(self, outcomes: Any) -> None:
        """Feed outcomes (rated or not) into the outcome-scaling statistics.

        Args:
            outcomes: ``(n, d)`` outcomes in raw units, finite, ``|value| <= MAX_ABS``.

        Raises:
            ShapeError, ValueRangeError: naming ``outcomes``; nothing is merged then.
        """
        x = self.as_outcomes(outcomes)
        self._stats.merge(self._rows(x))

    def _rows(self, x: Any) -> np.ndarray:
        """The rows of checked inputs that feed the scaling statistics, ``(n, d)`` numpy."""
        return x.detach().cpu().numpy()

    def observation_state(self) -> dict[str, np.ndarray]:
        """What :meth:`observe` (and ``add(..., observe=True)``) accumulated, as copies:
        ``count`` (0-d int), ``mean`` and ``m2`` ``(d,)`` (raw units; Welford's sums).

        A learner with a store records it each iteration (``RatingStore.save_progress``)
        so that a resumed run scales outcomes as the run that never stopped: the
        unrated outcomes that fed the statistics are not stored.
        """
        st = self._stats
        return {"count": np.asarray(st.count), "mean": st.mean.copy(), "m2": st.m2.copy()}

    def check_observation_state(self, state: Any) -> dict[str, np.ndarray]:
        """``state`` checked as :meth:`observation_state` of a model like this one.

        Raises:
            ShapeError, ValueRangeError: naming ``state`` (missing or unknown keys,
                shapes that do not fit ``outcome_dim``, a negative count, negative or
                non-finite sums); nothing changes.
        """
        return _check_observation(state, self.outcome_dim, ())

    def load_observation_state(self, state: Any) -> None:
        """Replace the observation statistics by ``state`` (checked as
        :meth:`check_observation_state`). As after :meth:`observe`, the transforms
        follow at the next :meth:`add` or :meth:`fit`."""
        self._load_observation(self.check_observation_state(state))

    def _load_observation(self, clean: Mapping[str, np.ndarray]) -> None:
        self._stats = _Stats(int(clean["count"]), clean["mean"].copy(), clean["m2"].copy())

    def concat_inputs(self, *inputs: Any) -> Any:
        """Checked inputs (from :meth:`as_outcomes`) joined in order (``torch.cat`` here)."""
        return torch.cat(list(inputs))

    @property
    def prior_mean(self) -> float:
        """The prior mean of a rating (the rating mean the model standardises with)."""
        return float(self._y_mean)

    @property
    def rating_scale(self) -> float:
        """The rating std the model standardises with (1.0 without standardising)."""
        return float(self._y_std)

    def add(self, outcomes: Any, ratings: Any, observe: bool = True, raters: Any = None) -> None:
        """Add rated outcomes to the training set (no re-fit).

        Args:
            outcomes: ``(m, d)`` outcomes in raw units (a single ``(d,)`` vector is one row).
            ratings: ``(m,)`` ratings in rating units.
            observe: also feed the outcomes to the scaling statistics; pass False for
                outcomes already given to :meth:`observe`.
            raters: None (the default rater), one name, or m names.

        Both must be finite with ``|value| <= MAX_ABS`` (1e100, docs/algorithms.md §2.7).

        Raises:
            ShapeError, ValueRangeError: naming ``outcomes`` or ``ratings``, before
                anything (data, statistics, transforms) is changed.
            ConfigurationError: naming ``raters`` or ``observe`` (True or False only).
        """
        x = self.as_outcomes(outcomes)
        y = self._as_ratings(ratings, x.shape[0])
        names = _rater_names(raters, len(y), "raters")
        self._check_inducing(names)
        if check_flag(observe, "observe"):
            self._stats.merge(self._rows(x))
        self._r = torch.cat([self._r, self._register_raters(names)])
        self._x = self.concat_inputs(self._x, x)
        self._y = torch.cat([self._y, y])
        if not self._fitted:
            self._refresh_transforms()
        self._cache = None

    # ------------------------------------------------------------ prediction
    def _kernel(self, z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """Prior covariance in internal units between scaled outcomes, ``(n1, n2)``."""
        return self._unit_kernel(z1, z2).mul_(self._internal()[1])

    def _unit_kernel(self, z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """exp(−½‖(z1 − z2)/ℓ‖²) between scaled outcomes, ``(n1, n2)`` (outputscale 1)."""
        ls = self._internal()[0]
        a = z1 / ls
        b = z2 / ls
        # in place: ‖a‖² + ‖b‖² − 2abᵀ, then exp(−½·); one (n1, n2) buffer
        out = torch.addmm((b * b).sum(-1)[None, :], a, b.T, beta=1.0, alpha=-2.0)
        return out.add_((a * a).sum(-1)[:, None]).clamp_(min=0.0).mul_(-0.5).exp_()

    def _pair_kernel(self, z1: Any, z2: Any) -> torch.Tensor:
        """k(z1[i], z2[i]) of paired scaled inputs, internal units, ``(n,)``."""
        return self._kernel(z1, z2).diagonal()

    def _prior_variance(self, z: Any) -> torch.Tensor:
        """k(z, z), the prior variance at each scaled input, internal units, ``(n,)``."""
        os_ = self._internal()[1]
        return torch.full((len(z),), os_, dtype=self.dtype, device=self.device)

    def _prior_residual(self, z: Any) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The prior variance at each scaled query input that :meth:`_kernel` leaves out,
        ``(n,)`` internal units, and ``(n,)`` the index of each input's first equal copy
        among ``z``; or None where the kernel leaves none out (here: it is exact). The
        posterior covariance adds it between each input and its copies (its diagonal,
        :class:`GPPosterior`)."""
        return None

    def _factor(self) -> tuple[torch.Tensor, torch.Tensor] | _Inducing | None:
        """Cached (L, α) with L Lᵀ = K + βI and α = (K + βI)⁻¹ y (internal units), or
        the inducing posterior's factors (:meth:`_weight_space`)."""
        if self.n_ratings == 0 and self.n_comparisons == 0:
            return None
        if self._cache is None and self._general():
            self._cache = self._general_factor()
        if self._cache is None and self._weight_space():
            self._cache = self._inducing_factor_dtc()
        if self._cache is None:
            z = self._scale_x(self._x)
            _, _, noise = self._internal()
            k = self._kernel(z, z)
            eye = torch.eye(k.shape[0], dtype=self.dtype, device=self.device)
            k = 0.5 * (k + k.T) + noise * eye
            chol = _robust_cholesky(k)
            alpha = torch.cholesky_solve(self._scaled_y()[:, None], chol).squeeze(-1)
            self._cache = (chol, alpha)
        return self._cache

    # ----------------------------------------------------- inducing points
    @property
    def uses_inducing(self) -> bool:
        """Whether the posterior is the inducing-point one (see ``method``)."""
        return self._weight_space()

    def _weight_space(self) -> bool:
        """Whether the posterior is the inducing (DTC) one rather than exact."""
        if self.method == "exact" or self._general():
            return False
        return self.method == "inducing" or self.n_ratings > self.max_exact

    def _inducing_factor_dtc(self) -> _Inducing:
        """Inducing points among the rated outcomes and the DTC factors on them."""
        z = self._scale_x(self._x)
        _, os_, noise = self._internal()
        idx = greedy_inducing(z, self._kernel, self.n_inducing, os_)
        points = z[idx]
        post = low_rank_posterior(
            self._kernel(points, points), self._kernel(points, z), self._scaled_y(), noise
        )
        return _Inducing(points, post)

    def _check_inducing(self, names: Any = None, comparisons: bool = False) -> None:
        """Refuse answers the inducing posterior does not model, before any is kept."""
        if self.method != "inducing":
            return
        several = (
            names is not None
            and self.rater_model != "pooled"
            and (len(set(names) | set(self._rater_list)) > 1)
        )
        if comparisons or several:
            what = "comparisons" if comparisons else "ratings of several raters"
            raise ConfigurationError(
                f"method: 'inducing' takes ratings of one rater, not {what}; use "
                "method='auto' (exact for these answers) or 'exact'"
            )

    def _offset(self, x: Any) -> float | torch.Tensor:
        """The prior mean of a rating of each checked input ``x`` (ȳ for every outcome)."""
        return self._y_mean

    def _latent_moments(
        self,
        z: torch.Tensor,
        keep_factor: bool = False,
        with_var: bool = True,
        offset: float | torch.Tensor | None = None,
        threads: int | None = None,
        scratch: dict[str, Any] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Latent mean/variance at scaled outcomes ``z`` (N, d), in rating units.

        ``offset``: the prior mean of each input's rating (default ȳ). ``threads`` > 1
        (on CPU): blocks of at least ``_PARALLEL_COLUMNS`` outcomes are shared among
        that many worker threads of one torch thread each (:mod:`arl_wrappers._parallel`),
        for a caller that runs on one torch thread itself (EPD); None: one block at a
        time with torch's own threads. ``scratch``: a dict (of the caller's) to keep the
        exact factor's buffers in between calls (up to ``_KEPT_FACTOR_ELEMENTS``); the
        factor returned then lives there until the next call with that dict.
        """
        offset = self._y_mean if offset is None else offset
        factor = self._factor()
        n = len(z)
        if factor is None:
            mean = torch.zeros(n, dtype=self.dtype, device=self.device) + offset
            var = self._prior_variance(z) * self._y_std**2 if with_var else None
            return mean, var, None
        general = self._general()
        inducing = isinstance(factor, _Inducing)
        if inducing:
            rows, alpha = factor.points, factor.posterior.weights
        else:
            chol, alpha = factor
            rows = None if general else self._scale_x(self._x)
        obs = self._observations() if general else None  # built once for all chunks
        scale = self._row_scale() if general else None
        on_cpu = self.device.type == "cpu"
        workers = 1
        if threads is not None:
            workers = _parallel.n_workers(on_cpu, n // _PARALLEL_COLUMNS, threads)
        step = _PREDICT_CHUNK if workers <= 1 else min(_PREDICT_CHUNK, -(-n // workers))
        n_blocks = -(-n // step)
        v_all = None
        m = 0 if inducing else int(chol.shape[0])
        if keep_factor and scratch is not None and 0 < n * m <= _KEPT_FACTOR_ELEMENTS:
            buf = _parallel.scratch_tensor(scratch, "gp_factor", n * m, self.dtype, self.device)
            v_all = buf[: n * m].view(m, n)
        means: list[Any] = [None] * n_blocks
        variances: list[Any] = [None] * n_blocks
        factors: list[Any] = [None] * n_blocks

        def block(b: int, work: dict[str, Any] | None = None) -> None:
            zc = z[b * step : (b + 1) * step]
            # (n_obs, chunk): ratings (and comparisons), or inducing points, x candidates
            kxo = self._general_cross(zc, obs, scale) if general else self._kernel(rows, zc)
            means[b] = kxo.T @ alpha
            if with_var or keep_factor:
                if inducing:
                    v = factor.posterior.root @ kxo
                elif v_all is not None:  # in torch's own layout (by columns), kept
                    nb = kxo.shape[1]
                    own = scratch if work is None else work
                    buf = _parallel.scratch_tensor(own, "gp_solve", nb * m, kxo.dtype, kxo.device)
                    v = buf[: nb * m].view(nb, m).T
                    torch.linalg.solve_triangular(chol, kxo, upper=False, out=v)
                else:
                    v = torch.linalg.solve_triangular(chol, kxo, upper=False)
                if with_var:
                    sq = _squares(v, kxo).sum(0)
                    variances[b] = (self._prior_variance(zc) - sq).clamp_min(0.0)
                if keep_factor and v_all is not None:  # by rows, as torch.cat leaves it
                    v_all[:, b * step : b * step + v.shape[1]].copy_(v)
                elif keep_factor:
                    factors[b] = v

        if workers > 1:
            _parallel.run_blocks(n_blocks, block, on_cpu, threads)
        else:
            for b in range(n_blocks):
                block(b)
        mean = torch.cat(means) * self._y_std + offset
        var = torch.cat(variances) * self._y_std**2 if with_var else None
        if keep_factor and v_all is None:
            v_all = torch.cat(factors, dim=1)
        return mean, var, v_all

    def predict(
        self, outcomes: Any, observation_noise: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and standard deviation of the reward at ``outcomes``.

        Args:
            outcomes: ``(N, d)`` outcomes, raw units.
            observation_noise: include β, i.e. the std of a *rating*:
                σ² = k(o,o) − kᵀK⁻¹k + β (paper Section 2.1). False: latent std.
                True or False (a NumPy bool too); anything else (``"no"``, 0) is
                refused, not read by its truth value.

        Returns:
            ``(mean, std)``, two ``(N,)`` float64 tensors in rating units.

        Raises:
            ConfigurationError: (naming ``observation_noise``) not True/False.
            ShapeError, ValueRangeError: naming ``outcomes``.
        """
        observation_noise = check_flag(observation_noise, "observation_noise")
        x = self.as_outcomes(outcomes)
        mean, var, _ = self._latent_moments(self._scale_x(x), offset=self._offset(x))
        assert var is not None
        if observation_noise:
            var = var + self.noise
        return mean, var.sqrt()

    def mean(self, outcomes: Any) -> torch.Tensor:
        """Posterior mean μ(o) only (the reward given to the agent), ``(N,)`` rating units."""
        x = self.as_outcomes(outcomes)
        return self._latent_moments(self._scale_x(x), with_var=False, offset=self._offset(x))[0]

    def posterior(
        self,
        outcomes: Any,
        threads: int | None = None,
        scratch: dict[str, Any] | None = None,
    ) -> GPPosterior:
        """Latent posterior at ``outcomes`` ``(N, d)`` with on-demand covariance columns.

        Args:
            outcomes: ``(N, d)`` outcomes, raw units.
            threads: worker threads to share its blocks among, for a caller on one torch
                thread (:mod:`arl_wrappers._parallel`); None: torch's own threads.
            scratch: a dict of the caller's to keep the posterior's factor in between
                calls (no fresh pages per call); the posterior is then valid only until
                the next one made with that dict. None: a factor of its own.
        """
        return GPPosterior(self, self.as_outcomes(outcomes), threads, scratch)

    # ------------------------------------------------------------- fantasies
    def condition(self, outcomes: Any, ratings: Any) -> GPRewardModel:
        """A new model with ``(outcomes, ratings)`` added, hyper-parameters and transforms fixed.

        Args:
            outcomes: ``(k, d)`` fantasised outcomes.
            ratings: ``(k,)`` fantasised ratings.

        Returns:
            The fantasised model; ``self`` is unchanged.
        """
        x = self.as_outcomes(outcomes)
        y = self._as_ratings(ratings, x.shape[0])
        frozen = None
        if self.n_comparisons:  # the comparisons keep their current sites
            targets, noises = self._pseudo_sites()
            frozen = (targets[self.n_ratings :], noises[self.n_ratings :])
        ref = self._reference()
        new = self._copy()
        new._x = self.concat_inputs(self._x, x)
        new._y = torch.cat([self._y, y])
        new._r = torch.cat([self._r, self._r.new_full((len(y),), 0 if ref is None else ref)])
        if not new._rater_list:
            new._register_raters([""])
        new._frozen = frozen
        new._fitted = True  # freeze the transforms: a fantasy never refreshes them
        new._cache = None
        return new

    def _copy(self) -> GPRewardModel:
        state = self.state_dict()
        new = type(self)._from_state(state, self.device)
        new._restore(state)
        return new

    @classmethod
    def _from_state(cls, state: Mapping[str, Any], device: torch.device) -> GPRewardModel:
        """A model built with the configuration of a (checked) state, not yet restored."""
        return cls(device=device, **dict(state["config"]))

    @classmethod
    def _check_state(cls, state: Any) -> dict[str, Any]:
        """A state read from a file, checked completely (see :meth:`load_state_dict`)."""
        return _validate_state(state, None)

    # ------------------------------------------------------------ save/load
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the model (tensors on CPU, plain types).

        The tensors are copies: editing them leaves the model as it is."""
        ls, os_, noise = self._internal()
        state: dict[str, Any] = {
            "format_version": _FORMAT_VERSION,
            "config": self._config(),
            "train_x": self._train_x_state(),
            "train_y": _cpu_copy(self._y),
            "stats_count": self._stats.count,
            "stats_mean": torch.tensor(self._stats.mean),
            "stats_m2": torch.tensor(self._stats.m2),
            "x_shift": _cpu_copy(self._x_shift),
            "x_scale": _cpu_copy(self._x_scale),
            "y_mean": self._y_mean,
            "y_std": self._y_std,
            "fitted": self._fitted,
            "lengthscale": ls.expand(self.outcome_dim).cpu(),
            "outputscale": os_,
            "noise": noise,
        }
        answers = self._answers_state()
        if answers is not None:
            state["answers"] = answers
        return state

    def _config(self) -> dict[str, Any]:
        """The constructor arguments a state records (``state["config"]``); the keys
        of :data:`_OPTIONAL_CONFIG` only when they differ from their defaults."""
        config: dict[str, Any] = {
            "outcome_dim": self.outcome_dim,
            "standardize": self.standardize,
            "scale_outcomes": self.scale_outcomes,
            "noise_floor": self.noise_floor,
            "n_restarts": self.n_restarts,
            "max_iter": self.max_iter,
            "seed": self.seed,
            "optimizer": self.optimizer,
            "hyperpriors": {k: list(v) for k, v in self.hyperpriors.items()} or None,
        }
        own = {
            "rater_model": self.rater_model,
            "comparison_noise": self.comparison_noise_init,
            "tie_comparison_noise": self.tie_comparison_noise,
            **{key: getattr(self, key) for key in _SCALING_DEFAULTS},
        }
        for key, value in own.items():
            if value != _OPTIONAL_CONFIG[key]:
                config[key] = value
        return config

    def _check_config(self, state: Mapping[str, Any]) -> None:
        """Refuse a (checked) state saved under a configuration that changes what its
        numbers mean (:data:`_STATE_CONFIG`: internal units, the kernel's lengthscales,
        the raters' parameters). Settings of later fits and of the posterior's
        computation (seed, restarts, hyper-priors, method, ...) may differ.

        Raises:
            StoreError: naming the first differing key, e.g. ``state: config
                standardize is False, the model's is True``.
        """
        theirs, mine = dict(state["config"]), self._config()
        for key in _STATE_CONFIG:
            value = theirs.get(key, _OPTIONAL_CONFIG.get(key))
            own = mine.get(key, _OPTIONAL_CONFIG.get(key))
            if _plain(value) != _plain(own):
                raise StoreError(f"state: config {key} is {value!r}, the model's is {own!r}")

    def _train_x_state(self) -> torch.Tensor:
        """The rated inputs as one CPU tensor of the state (the outcomes here), a copy."""
        return _cpu_copy(self._x)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` of a model of this configuration.

        The whole state is checked before anything is replaced: format version, keys,
        shapes against ``outcome_dim``, finite values within ``MAX_ABS``, positive
        scales and hyper-parameters, a non-negative count, and a ``config`` whose
        entries that the numbers depend on (``standardize``, ``scale_outcomes``,
        ``noise_floor``, ``ard``, ``rater_model``, ``tie_comparison_noise``) equal this
        model's (:meth:`load` builds the model from the state's own config).

        Raises:
            StoreError: not a state of this format (type, version, keys), or one saved
                under another configuration (naming the differing key).
            ShapeError: arrays whose shapes do not fit ``outcome_dim``.
            ValueRangeError: NaN/inf, out-of-range or non-positive values.

        Every message starts with ``state``; the model is unchanged then.
        """
        clean = _validate_state(state, self.outcome_dim)
        self._check_config(clean)
        self._restore(clean)

    def _restore(self, state: Mapping[str, Any]) -> None:
        """Apply a state (from :meth:`state_dict` or checked by ``_validate_state``)."""
        kw = {"dtype": self.dtype, "device": self.device}
        self._x = torch.as_tensor(state["train_x"]).to(**kw)
        self._y = torch.as_tensor(state["train_y"]).to(**kw)
        self._stats = _Stats(
            int(state["stats_count"]),
            torch.as_tensor(state["stats_mean"]).numpy().astype(np.float64),
            torch.as_tensor(state["stats_m2"]).numpy().astype(np.float64),
        )
        self._x_shift = torch.as_tensor(state["x_shift"]).to(**kw)
        self._x_scale = torch.as_tensor(state["x_scale"]).to(**kw)
        self._y_mean = float(state["y_mean"])
        self._y_std = float(state["y_std"])
        self._fitted = bool(state["fitted"])
        self._set_internal(
            torch.as_tensor(state["lengthscale"]).to(**kw),
            float(state["outputscale"]),
            float(state["noise"]),
            restore=True,
        )
        self._restore_answers(state.get("answers"))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model (data, scaling statistics, hyper-parameters) to ``path``.

        The file is written atomically (a temp file in the same folder, then renamed
        over ``path``): a save that fails midway leaves the previous file as it was.

        Raises:
            StoreError: naming ``path``: not a path, a missing or unwritable folder,
                a folder as ``path``, or a failed write (disk full, file-size limit).
        """
        if not isinstance(path, str | os.PathLike):
            raise StoreError(f"path: expected a file path, got {type(path).__name__}")
        state = self.state_dict()
        try:
            atomic_write(path, lambda fh: torch.save(state, fh), binary=True, name="path")
        except StoreError:
            raise
        except (OSError, RuntimeError, ValueError) as exc:  # torch's writer wraps OSError
            raise StoreError(f"path: cannot write {str(path)!r}: {exc}") from exc

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], device: str | torch.device = "cpu"
    ) -> GPRewardModel:
        """Read a model written by :meth:`save`.

        Raises:
            StoreError: naming ``path``: a missing/unreadable file, not a model file,
                or one whose contents fail the checks of :meth:`load_state_dict`.
            ConfigurationError: naming ``device``.
        """
        if not isinstance(path, str | os.PathLike):
            raise StoreError(f"path: expected a file path, got {type(path).__name__}")
        dev = _check_device(device)
        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        except Exception as exc:  # any parse failure of an untrusted file
            raise StoreError(f"path: cannot read a {cls.__name__} from {path!s}: {exc}") from exc
        try:
            clean = cls._check_state(state)
            model = cls._from_state(clean, dev)
            model._restore(clean)
        except ARLError as exc:
            raise StoreError(f"path: {path!s} is not a valid {cls.__name__} file: {exc}") from exc
        return model

    def __repr__(self) -> str:
        ls = ", ".join(f"{v:.3g}" for v in self.lengthscale.tolist())
        return (
            f"GPRewardModel(outcome_dim={self.outcome_dim}, n_ratings={self.n_ratings}, "
            f"lengthscale=[{ls}], outputscale={self.outputscale:.4g}, noise={self.noise:.4g})"
        )


def _check_observation(state: Any, d: int | None, extra: tuple[str, ...]) -> dict[str, np.ndarray]:
    """An observation state's arrays checked (``count``, ``mean``, ``m2`` and the
    ``extra`` keys, which the caller checks); ``d`` None: taken from ``mean``."""
    keys = {"count", "mean", "m2", *extra}
    if not isinstance(state, Mapping) or set(state) != keys:
        got = sorted(state) if isinstance(state, Mapping) else type(state).__name__
        raise ValueRangeError(f"state: expected the keys {sorted(keys)}, got {got}")
    clean = {k: np.asarray(v) for k, v in state.items()}
    count = clean["count"]
    if count.shape != () or count.dtype.kind not in "iu" or int(count) < 0:
        raise ValueRangeError(f"state: 'count' expected an int >= 0, got {count!r}")
    mean = clean["mean"]
    d = mean.shape[0] if d is None and mean.ndim == 1 else d
    for key in ("mean", "m2"):
        arr = clean[key]
        if arr.shape != (d,):
            raise ShapeError(f"state: {key!r} expected shape ({d},), got {arr.shape}")
        if arr.dtype.kind not in "iuf" or not np.isfinite(arr).all():
            raise ValueRangeError(f"state: {key!r} expected finite numbers")
        if float(np.abs(arr).max(initial=0.0)) > MAX_ABS:
            raise ValueRangeError(f"state: {key!r} expected |values| <= {MAX_ABS:.3g}")
        clean[key] = arr.astype(np.float64)
    if (clean["m2"] < 0).any():
        raise ValueRangeError("state: 'm2' expected sums of squares >= 0")
    return clean
