"""Gaussian-process reward model over episode outcomes (paper Section 2.1).

The model is an exact GP defined with GPyTorch: zero-mean prior, squared-exponential
kernel with one lengthscale per outcome dimension (ARD) and an output scale θ0²,
Gaussian rating noise β with a floor. Hyper-parameters maximise the log marginal
likelihood (L-BFGS-B through BoTorch's ``fit_gpytorch_mll_scipy``, with restarts).

Units. Everything public is in the user's units: outcomes in outcome units,
``predict`` in rating units, ``lengthscale`` in outcome units (d,), ``outputscale``
(θ0²) and ``noise`` (β) as variances in rating units². Internally the GP works on
scaled outcomes z = (o − shift) / scale and, with ``standardize=True``, on
standardised ratings (y − y_mean) / y_std. The ARD-SE kernel makes input scaling an
exact re-parameterisation (a scaled lengthscale), so scaling only conditions the
optimisation: its statistics come from *all* outcomes the model was shown
(:meth:`GPRewardModel.observe`), not just the few rated ones, so that lengthscales
are initialised and bounded relative to the spread of the outcomes the policy
actually produces. The transforms are refreshed by :meth:`fit` (and by :meth:`add`
while the model has never been fitted) and stay frozen otherwise, so fantasies
(:meth:`condition`) and the rank-one EPD updates see fixed hyper-parameters.

Value range. Outcomes and ratings must satisfy ``|value| <= 1e100`` (``MAX_ABS``):
squares are then <= 1e200 and sums of squares over up to 1e100 rows, times the
hyper-parameter factors the GP multiplies in (outputscale <= 1e6, 1/noise floor),
stay far below float64's 1.8e308, so the scaling statistics, the standardisation
and the kernel matrix stay finite. Larger values are refused with a
:class:`~arl_wrappers.errors.ValueRangeError` before anything is stored.

Prediction is written out by hand on top of the cached Cholesky factor (mean
O(N·m·d), variance O(N·m²), chunked over N) instead of GPyTorch's lazy posterior:
the EPD needs the same factors (``posterior``: columns of the N×N latent
covariance on demand), and the explicit form is both faster here and exactly the
textbook formula of Section 2.1.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gpytorch
import numpy as np
import torch
from botorch.models.gpytorch import GPyTorchModel

from arl_wrappers._atomic import atomic_write
from arl_wrappers._validation import (
    as_matrix,
    as_vector,
    check_positive,
)
from arl_wrappers.answers import Answers, _rater_names
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    NotFittedError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.model_state import FORMAT_VERSION as _FORMAT_VERSION
from arl_wrappers.model_state import MAX_ABS
from arl_wrappers.model_state import MAX_VARIANCE as _MAX_VARIANCE
from arl_wrappers.model_state import MIN_STD as _MIN_STD
from arl_wrappers.model_state import is_int as _is_int
from arl_wrappers.model_state import validate_state as _validate_state

__all__ = [
    "MAX_ABS",
    "DegenerateRatingsWarning",
    "GPPosterior",
    "GPRewardModel",
    "NumericalWarning",
]

_PREDICT_CHUNK = 8192

#: Largest ``noise_floor`` (internal units). The internal outputscale is bounded by
#: 1e6, so a floor of 1e12 already makes every rating noise 1e6 times the largest
#: signal; far larger floors (>= ~3e38, float32's range) break the optimiser's bounds.
_MAX_NOISE_FLOOR = 1e12
#: Bounds of a hyperprior's log-normal (loc, scale): exp(loc) and ((log θ − loc)/scale)²
#: stay finite for every θ the constraints allow.
_MAX_PRIOR_LOC = 100.0
_PRIOR_SCALE_RANGE = (1e-6, 1e6)
#: Ratings count as all equal when max − min <= _EQUAL_RTOL · max(1, max |rating|).
_EQUAL_RTOL = 1e-12


class NumericalWarning(RuntimeWarning):
    """A kernel matrix needed added jitter to be positive definite."""


class DegenerateRatingsWarning(NumericalWarning):
    """:meth:`GPRewardModel.fit` saw two or more ratings that are all equal.

    ML-II would then drive the signal variance to its lower bound (the ratings show
    no variation to explain), making the model claim certainty everywhere; the fit
    keeps default hyper-parameters instead. Filter with
    ``warnings.filterwarnings("ignore", category=DegenerateRatingsWarning)``.
    """


class _ExactGP(gpytorch.models.ExactGP, GPyTorchModel):
    """Zero-mean GP with a scaled ARD squared-exponential kernel.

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
    ) -> None:
        super().__init__(train_x, train_y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(
                ard_num_dims=dim,
                lengthscale_constraint=gpytorch.constraints.Interval(*lengthscale_bounds),
            ),
            outputscale_constraint=gpytorch.constraints.Interval(1e-6, 1e6),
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
    if isinstance(value, bool | np.bool_) or (_is_int(value) and int(value) in (0, 1)):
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


def _check_variance(value: Any, name: str) -> float:
    """A variance hyper-parameter in rating units², in (0, _MAX_VARIANCE]."""
    if isinstance(value, str | bytes):
        raise ValueRangeError(f"{name}: expected a number, got {value!r}")
    out = check_positive(value, name)
    if out > _MAX_VARIANCE:
        raise ValueRangeError(f"{name}: expected a number <= {_MAX_VARIANCE:g}, got {out:g}")
    return out


@dataclass
class _Stats:
    """Running count/mean/M2 (parallel Welford) of observed outcomes, (d,) each."""

    count: int
    mean: np.ndarray
    m2: np.ndarray

    def merge(self, x: np.ndarray) -> None:
        n_b = x.shape[0]
        if n_b == 0:
            return
        mean_b = x.mean(axis=0)
        m2_b = ((x - mean_b) ** 2).sum(axis=0)
        n = self.count + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (n_b / n)
        self.m2 = self.m2 + m2_b + delta**2 * (self.count * n_b / n)
        self.count = n

    @property
    def std(self) -> np.ndarray:
        if self.count < 2:
            return np.ones_like(self.mean)
        return np.sqrt(self.m2 / (self.count - 1))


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

    def __init__(self, model: GPRewardModel, outcomes: torch.Tensor) -> None:
        self._model = model
        self.outcomes = outcomes
        self._z = model._scale_x(outcomes)
        self.mean, self.variance, self._v = model._latent_moments(
            self._z, keep_factor=True, offset=model._offset(outcomes)
        )
        self.noise = model.noise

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
        if self._v is not None:
            k.addmm_(self._v[:, rows].T, self._v[:, cols], alpha=-1.0)
        return k.mul_(self._model._y_std**2)

    def covariance_pairs(self, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """The entries ``C[rows[k], cols[k]]`` ``(K,)`` of the latent covariance (rating units²)."""
        out = torch.empty(len(rows), dtype=self.mean.dtype, device=self.mean.device)
        step = 1024
        for lo in range(0, len(rows), step):
            r, c = rows[lo : lo + step], cols[lo : lo + step]
            k = self._model._pair_kernel(self._z[r], self._z[c])
            if self._v is not None:
                k = k - (self._v[:, r] * self._v[:, c]).sum(0)
            out[lo : lo + step] = k
        return out * self._model._y_std**2


class GPRewardModel(Answers):
    """GP reward model p(R | o, D) over d-dimensional outcomes, from ratings and comparisons.

    Args:
        outcome_dim: d, the length of an outcome vector.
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
            units); held fixed when there are no ratings (only its ratio to the
            outputscale is identifiable then; 1.0 is BoTorch PairwiseGP's convention),
            fitted per rater otherwise.

    Example:
        >>> import numpy as np
        >>> model = GPRewardModel(outcome_dim=2, standardize=False, scale_outcomes=False)
        >>> model.add(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([1.0, -1.0]))
        >>> model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.01)
        >>> mean, std = model.predict(np.array([[0.0, 0.0]]))
        >>> round(float(mean[0]), 3)
        0.989
    """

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
    ) -> None:
        if not isinstance(optimizer, str) or optimizer not in ("scipy", "torch"):
            raise ConfigurationError(f"optimizer: expected 'scipy' or 'torch', got {optimizer!r}")
        if not isinstance(outcome_dim, int | np.integer) or outcome_dim < 1:
            raise ConfigurationError(f"outcome_dim: expected an int >= 1, got {outcome_dim!r}")
        if not isinstance(n_restarts, int | np.integer) or n_restarts < 1:
            raise ConfigurationError(f"n_restarts: expected an int >= 1, got {n_restarts!r}")
        if not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise ConfigurationError(f"max_iter: expected an int >= 1, got {max_iter!r}")
        if not _is_int(seed) or seed < 0:
            raise ConfigurationError(f"seed: expected an int >= 0, got {seed!r}")
        standardize = _check_flag(standardize, "standardize")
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
        self.outcome_dim = int(outcome_dim)
        self.standardize = standardize
        self.scale_outcomes = scale_outcomes
        self.noise_floor = noise_floor
        self.n_restarts = int(n_restarts)
        self.max_iter = int(max_iter)
        self.seed = int(seed)
        self.dtype = torch.float64

        d = self.outcome_dim
        self._stats = _Stats(0, np.zeros(d), np.zeros(d))
        self._x = torch.empty(0, d, dtype=self.dtype, device=self.device)  # raw outcomes
        self._y = torch.empty(0, dtype=self.dtype, device=self.device)  # raw ratings
        self._fitted = False
        # frozen transforms (see module docstring)
        self._x_shift = torch.zeros(d, dtype=self.dtype, device=self.device)
        self._x_scale = torch.ones(d, dtype=self.dtype, device=self.device)
        self._y_mean = 0.0
        self._y_std = 1.0
        self._likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(self.noise_floor)
        )
        self._gp = self._make_gp(d)
        self._gp.to(device=self.device, dtype=self.dtype)
        self._likelihood.to(device=self.device, dtype=self.dtype)
        self.hyperpriors = hyperpriors
        for name, (loc, scale) in self.hyperpriors.items():
            prior = gpytorch.priors.LogNormalPrior(
                torch.tensor(loc, dtype=self.dtype), torch.tensor(scale, dtype=self.dtype)
            )
            _register_prior(self._gp, self._likelihood, name, prior)
        self._set_internal(lengthscale=np.ones(d), outputscale=1.0, noise=0.1)
        self._cache: tuple[torch.Tensor, torch.Tensor] | None = None  # (L, alpha)
        self._init_answers(rater_model, comparison_noise)

    def _make_gp(self, d: int) -> _ExactGP:
        """The GPyTorch model that :meth:`fit` optimises (a subclass may change the kernel)."""
        return _ExactGP(None, None, self._likelihood, d, (1e-3, 1e3))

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

        Both must be finite with ``|value| <= MAX_ABS`` (1e100, see the module docstring).

        Raises:
            ShapeError, ValueRangeError: naming ``outcomes`` or ``ratings``, before
                anything (data, statistics, transforms) is changed.
        """
        x = self.as_outcomes(outcomes)
        y = self._as_ratings(ratings, x.shape[0])
        names = _rater_names(raters, len(y), "raters")
        if observe:
            self._stats.merge(self._rows(x))
        self._r = torch.cat([self._r, self._register_raters(names)])
        self._x = self.concat_inputs(self._x, x)
        self._y = torch.cat([self._y, y])
        if not self._fitted:
            self._refresh_transforms()
        self._cache = None

    # ------------------------------------------------------------ transforms
    def _refresh_transforms(self) -> None:
        """Recompute the frozen outcome/rating transforms, keeping raw hyper-parameters."""
        raw = self._raw_hyperparameters()
        d = self.outcome_dim
        if self.scale_outcomes:
            stats = self._stats
            if stats.count == 0 and self.n_ratings > 0:
                stats = _Stats(0, np.zeros(d), np.zeros(d))
                stats.merge(self._rows(self._x))
            std = stats.std
            std = np.where(std > 1e-12, std, 1.0)
            self._x_shift = torch.as_tensor(stats.mean, dtype=self.dtype, device=self.device)
            self._x_scale = torch.as_tensor(std, dtype=self.dtype, device=self.device)
        if self.standardize and self.n_ratings > 0:
            self._y_mean = float(self._y.mean())
            std = float(self._y.std()) if self.n_ratings > 1 else 0.0
            # equal ratings leave a rounding residue as their std (e.g. 3e-7 for five
            # copies of 1.6e9): that is no scale to standardise by
            self._y_std = std if std > _MIN_STD and not self._equal_ratings() else 1.0
        self._set_raw(**raw)

    def _equal_ratings(self) -> bool:
        """Two or more ratings, all equal up to float rounding (``_EQUAL_RTOL``)."""
        if self.n_ratings < 2:
            return False
        y = self._y
        spread = float(y.max() - y.min())
        return spread <= _EQUAL_RTOL * max(1.0, float(y.abs().max()))

    def _degenerate(self) -> bool:
        """The internal targets carry no signal: ML-II would collapse the outputscale.

        Standardised: two or more ratings, all equal. Raw (``standardize=False``): two or
        more ratings, all (near) zero, the GP's prior mean. One rating is left to ML-II
        as it always was (the paper's runs fit after the first rating).
        """
        if self.n_ratings < 2:
            return False
        if self.standardize:
            return self._equal_ratings()
        return float(self._y.abs().max()) <= _EQUAL_RTOL

    def _scale_x(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._x_shift) / self._x_scale

    def _scaled_y(self) -> torch.Tensor:
        return (self._y - self._y_mean) / self._y_std

    # ------------------------------------------------------- hyper-parameters
    def _set_internal(self, lengthscale: Any, outputscale: float, noise: float) -> None:
        kern = self._gp.covar_module
        with torch.no_grad():
            ls = torch.as_tensor(lengthscale, dtype=self.dtype, device=self.device)
            lo, hi = 1.0001e-3, 0.9999e3
            kern.base_kernel.lengthscale = ls.clamp(lo, hi).reshape(1, -1)
            kern.outputscale = torch.as_tensor(outputscale, dtype=self.dtype).clamp(1.0001e-6, 1e6)
            floor = self.noise_floor * 1.0001
            self._likelihood.noise = torch.as_tensor(max(float(noise), floor), dtype=self.dtype)
        self._cache = None

    def _internal(self) -> tuple[torch.Tensor, float, float]:
        kern = self._gp.covar_module
        ls = kern.base_kernel.lengthscale.detach().reshape(-1)
        return ls, float(kern.outputscale.detach()), float(self._likelihood.noise.detach())

    def _raw_hyperparameters(self) -> dict[str, Any]:
        ls, os_, noise = self._internal()
        return {
            "lengthscale": (ls * self._x_scale).cpu().numpy(),
            "outputscale": os_ * self._y_std**2,
            "noise": noise * self._y_std**2,
        }

    def _set_raw(self, lengthscale: Any, outputscale: float, noise: float) -> None:
        ls = torch.as_tensor(lengthscale, dtype=self.dtype, device=self.device) / self._x_scale
        self._set_internal(ls, outputscale / self._y_std**2, noise / self._y_std**2)

    @property
    def lengthscale(self) -> torch.Tensor:
        """``(d,)`` ARD lengthscales θ1 in outcome units."""
        return torch.as_tensor(self._raw_hyperparameters()["lengthscale"], dtype=self.dtype)

    @property
    def outputscale(self) -> float:
        """θ0², the prior variance of the reward, rating units²."""
        return float(self._raw_hyperparameters()["outputscale"])

    @property
    def noise(self) -> float:
        """β, the rating-noise variance, rating units²."""
        return float(self._raw_hyperparameters()["noise"])

    def set_hyperparameters(
        self,
        lengthscale: Any | None = None,
        outputscale: float | None = None,
        noise: float | None = None,
    ) -> None:
        """Set hyper-parameters in user units (see the class attributes); None keeps one.

        Args:
            lengthscale: a scalar or ``(d,)`` lengthscales in outcome units, > 0.
            outputscale: θ0², rating units², in (0, 1e250].
            noise: β, rating units², in (0, 1e250] (raised to the noise floor if below it).

        Raises:
            ShapeError, ValueRangeError: naming the argument; nothing is set then.
        """
        raw = self._raw_hyperparameters()
        if lengthscale is not None:
            ls = as_vector(lengthscale, "lengthscale")
            if ls.shape[0] not in (1, self.outcome_dim):
                raise ShapeError(
                    f"lengthscale: expected a scalar or {self.outcome_dim} entries, "
                    f"got {ls.shape[0]}"
                )
            if np.any(ls <= 0):
                raise ValueRangeError(f"lengthscale: expected positive values, got {ls}")
            raw["lengthscale"] = np.broadcast_to(ls, (self.outcome_dim,)).copy()
        if outputscale is not None:
            raw["outputscale"] = _check_variance(outputscale, "outputscale")
        if noise is not None:
            raw["noise"] = _check_variance(noise, "noise")
        self._set_raw(**raw)

    # ------------------------------------------------------------------- fit
    def fit(self) -> dict[str, Any]:
        """Maximise the log marginal likelihood over (lengthscale, outputscale, β).

        Runs L-BFGS-B (BoTorch's ``fit_gpytorch_mll_scipy``) from ``n_restarts``
        starting points and keeps the best. Refreshes the frozen transforms first.

        Returns:
            dict with the fitted hyper-parameters (user units) and ``mll`` (the
            per-datum log marginal likelihood of the best restart, internal units;
            with ``hyperpriors``, plus the log prior densities divided by the number
            of ratings).

        With two or more ratings that are all equal (and, for ``standardize=False``,
        zero) the ratings show no variation to fit: the hyper-parameters are then held
        at defaults (see :meth:`_fit_degenerate`) and a :class:`DegenerateRatingsWarning`
        is issued, so the posterior keeps honest uncertainty away from the data.

        Raises:
            NotFittedError: with no ratings.
        """
        from botorch.optim.fit import fit_gpytorch_mll_scipy

        if self._general():
            return self._fit_general()
        if self.n_ratings == 0:
            raise NotFittedError("fit: the model has no ratings; add(outcomes, ratings) first")
        self._refresh_transforms()
        x, y = self._fit_inputs(), self._scaled_y()
        self._gp.set_train_data(x, y, strict=False)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self._likelihood, self._gp)
        if self._degenerate():
            return self._fit_degenerate(mll, x, y)
        d = self.outcome_dim
        rng = np.random.default_rng(self.seed + self.n_ratings)
        current = self._internal()
        starts: list[tuple[Any, float, float]] = [
            (current[0].cpu().numpy(), current[1], current[2]),
        ]
        if self._fitted is False:
            starts[0] = (np.full(d, math.sqrt(d) * 0.5), 1.0, 0.1)
        for _ in range(self.n_restarts - 1):
            starts.append(
                (
                    np.exp(rng.uniform(math.log(0.1), math.log(5.0), size=d)),
                    float(np.exp(rng.uniform(math.log(0.3), math.log(3.0)))),
                    float(np.exp(rng.uniform(math.log(1e-3), math.log(0.5)))),
                )
            )
        best: tuple[float, dict[str, torch.Tensor]] | None = None
        self._gp.train()
        self._likelihood.train()
        for ls, os_, noise in starts:
            self._set_internal(ls, os_, noise)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    if self.optimizer == "scipy":
                        fit_gpytorch_mll_scipy(mll, options={"maxiter": self.max_iter})
                    else:
                        self._fit_torch_lbfgs(mll, x, y)
                except (RuntimeError, ValueError):  # pragma: no cover - numerical failure
                    continue
                with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
                    value = float(mll(self._gp(x), y))
            if math.isfinite(value) and (best is None or value > best[0]):
                best = (value, {k: v.detach().clone() for k, v in self._state().items()})
        self._gp.eval()
        self._likelihood.eval()
        if best is None:  # pragma: no cover - all restarts failed
            raise NotFittedError("fit: every L-BFGS restart failed; check the ratings")
        self._load_state(best[1])
        self._fitted = True
        self._cache = None
        out = {k: v for k, v in self._raw_hyperparameters().items()}
        out["mll"] = best[0]
        return out

    def _fit_inputs(self) -> torch.Tensor:
        """The training inputs of the GPyTorch model (the scaled rated outcomes)."""
        return self._scale_x(self._x)

    def _fit_degenerate(
        self, mll: gpytorch.mlls.ExactMarginalLogLikelihood, x: torch.Tensor, y: torch.Tensor
    ) -> dict[str, Any]:
        """Hold default hyper-parameters when all ratings are equal, and warn.

        With constant targets ML-II explains the ratings by no signal at all (the
        outputscale goes to its lower bound, the noise to its floor), so the model
        would predict the mean ± ~0 everywhere and PI's rule σ(o)/√β > λ would never
        ask again. Instead the internal hyper-parameters are the start point of a
        first fit: lengthscales √d/2 of the scaled outcomes, outputscale 1, noise 0.1
        (standardised-rating units, i.e. rating units as the rating std falls back to
        1), or the medians exp(loc) of the ``hyperpriors`` given. Far from the rated
        outcomes σ(o)/√β is then √(1 + 1/0.1) ≈ 3.3, near them it shrinks.
        """
        d = self.outcome_dim
        start: dict[str, Any] = {
            "lengthscale": np.full(d, math.sqrt(d) * 0.5),
            "outputscale": 1.0,
            "noise": 0.1,
        }
        for name, (loc, _) in self.hyperpriors.items():
            start[name] = np.full(d, math.exp(loc)) if name == "lengthscale" else math.exp(loc)
        self._set_internal(start["lengthscale"], start["outputscale"], start["noise"])
        self._gp.train()
        self._likelihood.train()
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
            value = float(mll(self._gp(x), y))
        self._gp.eval()
        self._likelihood.eval()
        self._fitted = True
        self._cache = None
        value_txt = f"{float(self._y[0]):.6g}"
        warnings.warn(
            f"fit: all {self.n_ratings} ratings are equal ({value_txt}); ML-II would claim "
            "certainty everywhere, so default hyper-parameters are kept "
            f"(outputscale {self.outputscale:.3g}, noise {self.noise:.3g} rating units²)",
            DegenerateRatingsWarning,
            stacklevel=3,
        )
        out = {k: v for k, v in self._raw_hyperparameters().items()}
        out["mll"] = value
        return out

    def _fit_torch_lbfgs(
        self, mll: gpytorch.mlls.ExactMarginalLogLikelihood, x: torch.Tensor, y: torch.Tensor
    ) -> None:
        params = [p for p in mll.parameters() if p.requires_grad]
        opt = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=self.max_iter,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-6,
            tolerance_change=1e-10,
        )

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = -mll(self._gp(x), y)
            loss.backward()
            return loss

        opt.step(closure)

    def _state(self) -> dict[str, torch.Tensor]:
        ls, os_, noise = self._internal()
        return {
            "lengthscale": ls,
            "outputscale": torch.tensor(os_),
            "noise": torch.tensor(noise),
        }

    def _load_state(self, state: dict[str, torch.Tensor]) -> None:
        self._set_internal(state["lengthscale"], float(state["outputscale"]), float(state["noise"]))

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

    def _factor(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Cached (L, α) with L Lᵀ = K + βI and α = (K + βI)⁻¹ y (internal units)."""
        if self.n_ratings == 0 and self.n_comparisons == 0:
            return None
        if self._cache is None and self._general():
            self._cache = self._general_factor()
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

    def _offset(self, x: Any) -> float | torch.Tensor:
        """The prior mean of a rating of each checked input ``x`` (ȳ for every outcome)."""
        return self._y_mean

    def _latent_moments(
        self,
        z: torch.Tensor,
        keep_factor: bool = False,
        with_var: bool = True,
        offset: float | torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Latent mean/variance at scaled outcomes ``z`` (N, d), in rating units.

        ``offset``: the prior mean of each input's rating (default ȳ).
        """
        offset = self._y_mean if offset is None else offset
        factor = self._factor()
        n = len(z)
        if factor is None:
            mean = torch.zeros(n, dtype=self.dtype, device=self.device) + offset
            var = self._prior_variance(z) * self._y_std**2 if with_var else None
            return mean, var, None
        chol, alpha = factor
        general = self._general()
        zx = None if general else self._scale_x(self._x)
        obs = self._observations() if general else None  # built once for all chunks
        scale = self._row_scale() if general else None
        means, variances, factors = [], [], []
        for start in range(0, n, _PREDICT_CHUNK):
            zc = z[start : start + _PREDICT_CHUNK]
            # (n_obs, chunk): ratings (and comparisons) x candidates
            kxo = self._general_cross(zc, obs, scale) if general else self._kernel(zx, zc)
            means.append(kxo.T @ alpha)
            if with_var or keep_factor:
                v = torch.linalg.solve_triangular(chol, kxo, upper=False)
                if with_var:
                    variances.append((self._prior_variance(zc) - (v * v).sum(0)).clamp_min(0.0))
                if keep_factor:
                    factors.append(v)
        mean = torch.cat(means) * self._y_std + offset
        var = torch.cat(variances) * self._y_std**2 if with_var else None
        v_all = torch.cat(factors, dim=1) if keep_factor else None
        return mean, var, v_all

    def predict(
        self, outcomes: Any, observation_noise: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and standard deviation of the reward at ``outcomes``.

        Args:
            outcomes: ``(N, d)`` outcomes, raw units.
            observation_noise: include β, i.e. the std of a *rating*:
                σ² = k(o,o) − kᵀK⁻¹k + β (paper Section 2.1). False: latent std.

        Returns:
            ``(mean, std)``, two ``(N,)`` float64 tensors in rating units.
        """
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

    def posterior(self, outcomes: Any) -> GPPosterior:
        """Latent posterior at ``outcomes`` ``(N, d)`` with on-demand covariance columns."""
        return GPPosterior(self, self.as_outcomes(outcomes))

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
        """Everything needed to rebuild the model (tensors on CPU, plain types)."""
        ls, os_, noise = self._internal()
        state: dict[str, Any] = {
            "format_version": _FORMAT_VERSION,
            "config": {
                "outcome_dim": self.outcome_dim,
                "standardize": self.standardize,
                "scale_outcomes": self.scale_outcomes,
                "noise_floor": self.noise_floor,
                "n_restarts": self.n_restarts,
                "max_iter": self.max_iter,
                "seed": self.seed,
                "optimizer": self.optimizer,
                "hyperpriors": {k: list(v) for k, v in self.hyperpriors.items()} or None,
            },
            "train_x": self._train_x_state(),
            "train_y": self._y.cpu(),
            "stats_count": self._stats.count,
            "stats_mean": torch.as_tensor(self._stats.mean),
            "stats_m2": torch.as_tensor(self._stats.m2),
            "x_shift": self._x_shift.cpu(),
            "x_scale": self._x_scale.cpu(),
            "y_mean": self._y_mean,
            "y_std": self._y_std,
            "fitted": self._fitted,
            "lengthscale": ls.cpu(),
            "outputscale": os_,
            "noise": noise,
        }
        if self.rater_model != "affine":
            state["config"]["rater_model"] = self.rater_model
        if self.comparison_noise_init != 1.0:
            state["config"]["comparison_noise"] = self.comparison_noise_init
        answers = self._answers_state()
        if answers is not None:
            state["answers"] = answers
        return state

    def _train_x_state(self) -> torch.Tensor:
        """The rated inputs as one CPU tensor of the state (the outcomes here)."""
        return self._x.cpu()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` (its ``config`` must match ``outcome_dim``).

        The whole state is checked before anything is replaced: format version, keys,
        shapes against ``outcome_dim``, finite values within ``MAX_ABS``, positive
        scales and hyper-parameters, a non-negative count.

        Raises:
            StoreError: not a state of this format (type, version, keys).
            ShapeError: arrays whose shapes do not fit ``outcome_dim``.
            ValueRangeError: NaN/inf, out-of-range or non-positive values.

        Every message starts with ``state``; the model is unchanged then.
        """
        self._restore(_validate_state(state, self.outcome_dim))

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


def _robust_cholesky(k: torch.Tensor, max_tries: int = 8) -> torch.Tensor:
    """Cholesky factor of ``k``; on failure adds growing jitter and warns."""
    chol, info = torch.linalg.cholesky_ex(k)
    if int(info) == 0:
        return chol
    scale = float(k.diagonal().mean().abs()) or 1.0
    eye = torch.eye(k.shape[0], dtype=k.dtype, device=k.device)
    jitter = 1e-10 * scale
    for _ in range(max_tries):
        chol, info = torch.linalg.cholesky_ex(k + jitter * eye)
        if int(info) == 0:
            warnings.warn(
                f"kernel matrix not positive definite; added jitter {jitter:.3g}",
                NumericalWarning,
                stacklevel=3,
            )
            return chol
        jitter *= 100.0
    raise ValueRangeError(  # pragma: no cover - only for pathological inputs
        "kernel matrix: not positive definite even with jitter; check the outcomes"
    )
