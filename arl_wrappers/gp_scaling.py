"""The frozen outcome/rating transforms and the hyper-parameters in two unit systems."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from arl_wrappers._validation import as_vector, check_positive
from arl_wrappers.errors import ShapeError, ValueRangeError
from arl_wrappers.model_state import MAX_VARIANCE as _MAX_VARIANCE
from arl_wrappers.model_state import MIN_STD as _MIN_STD

__all__ = ["Scaling"]

#: Ratings count as all equal when max − min <= _EQUAL_RTOL · max(1, max |rating|).
_EQUAL_RTOL = 1e-12
#: the internal lengthscales and outputscale a set model keeps (just inside the kernel
#: constraints' bounds, whose inverse transforms are infinite at the bound)
_LENGTHSCALE_BOUNDS = (1.0001e-3, 0.9999e3)
_OUTPUTSCALE_BOUNDS = (1.0001e-6, 1e6)
#: those a restored model keeps: the constraints' intervals less the margins their
#: inverse transforms still take (a several-rater or comparison fit moves the kernel's
#: raw parameters itself, and may leave a lengthscale of 999.98: a load or copy gives it
#: back, not 999.9)
_RESTORED_LENGTHSCALE_BOUNDS = (1e-3 * (1 + 1e-6), 1e3 * (1 - 1e-9))
_RESTORED_OUTPUTSCALE_BOUNDS = (1e-6 * (1 + 1e-6), 1e6)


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


class Scaling:
    """GPRewardModel's transforms and hyper-parameter accessors (a mixin).

    Internally the GP works on scaled outcomes z = (o − shift) / scale and standardised
    ratings; the public hyper-parameters are in outcome and rating units
    (docs/algorithms.md §2).
    """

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
            if not self.ard:  # one scale for all: the lengthscale stays isotropic in o
                std = np.full(d, math.sqrt(float(np.mean(std**2))))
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

    def _degenerate_reason(self) -> str:
        """What :meth:`_degenerate` found, for the warning (ratings of one value)."""
        return f"all {self.n_ratings} ratings are equal ({float(self._y[0]):.6g})"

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
    def _set_internal(
        self, lengthscale: Any, outputscale: float, noise: float, *, restore: bool = False
    ) -> None:
        """Set the internal hyper-parameters, clamped to the bounds a set model keeps
        (``restore``: those of a saved or copied model, which may lie closer to the
        constraints' bounds)."""
        ls_bounds = _RESTORED_LENGTHSCALE_BOUNDS if restore else _LENGTHSCALE_BOUNDS
        os_bounds = _RESTORED_OUTPUTSCALE_BOUNDS if restore else _OUTPUTSCALE_BOUNDS
        kern = self._gp.covar_module
        with torch.no_grad():
            ls = torch.as_tensor(lengthscale, dtype=self.dtype, device=self.device)
            if not self.ard:  # one lengthscale: the geometric mean of those given
                ls = ls.reshape(-1)
                ls = ls[:1] if bool((ls == ls[0]).all()) else ls.log().mean().exp()
            kern.base_kernel.lengthscale = ls.clamp(*ls_bounds).reshape(1, -1)
            kern.outputscale = torch.as_tensor(outputscale, dtype=self.dtype).clamp(*os_bounds)
            floor = self.noise_floor * 1.0001
            self._likelihood.noise = torch.as_tensor(max(float(noise), floor), dtype=self.dtype)
        self._sync_reference_noise()  # type: ignore[attr-defined]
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
        """``(d,)`` lengthscales θ1 in outcome units (all equal with ``ard=False``)."""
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

        Values are accepted as below, then held to the fit's bounds in internal units
        (docs/algorithms.md §2.2): each lengthscale into [1e-3, 1e3] scaled-outcome
        units, θ0² into [1e-6, 1e6] standardised-rating units², β up to at least the
        noise floor. Read the properties back to see the values in use.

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
            if not self.ard and not np.allclose(ls, ls[0], rtol=1e-12, atol=0.0):
                raise ValueRangeError(
                    f"lengthscale: the model is isotropic (ard=False); expected one value, got {ls}"
                )
            raw["lengthscale"] = np.broadcast_to(ls, (self.outcome_dim,)).copy()
        if outputscale is not None:
            raw["outputscale"] = _check_variance(outputscale, "outputscale")
        if noise is not None:
            raw["noise"] = _check_variance(noise, "noise")
        self._set_raw(**raw)
