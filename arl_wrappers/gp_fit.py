"""Fitting GPRewardModel's hyper-parameters: ML-II (or MAP) with L-BFGS restarts."""

from __future__ import annotations

import copy
import math
import warnings
from collections import OrderedDict
from typing import Any

import gpytorch
import numpy as np
import torch

from arl_wrappers.errors import NotFittedError, ValueRangeError
from arl_wrappers.model_state import OUTPUTSCALE_BOUNDS
from arl_wrappers.step_batch import StepBatch

__all__ = ["DegenerateRatingsWarning", "Fitting", "NumericalWarning", "robust_cholesky"]


class NumericalWarning(RuntimeWarning):
    """A kernel matrix needed added jitter to be positive definite."""


class DegenerateRatingsWarning(NumericalWarning):
    """:meth:`GPRewardModel.fit` saw two or more ratings that are all equal.

    ML-II would then drive the signal variance to its lower bound (the ratings show
    no variation to explain), making the model claim certainty everywhere; the fit
    keeps default hyper-parameters instead. Filter with
    ``warnings.filterwarnings("ignore", category=DegenerateRatingsWarning)``.
    """


class Fitting:
    """GPRewardModel's :meth:`fit` and its pieces (a mixin; docs/algorithms.md §2.3)."""

    def fit(self) -> dict[str, Any]:
        """Maximise the log marginal likelihood over (lengthscale, outputscale, β).

        Runs L-BFGS-B (BoTorch's ``fit_gpytorch_mll_scipy``) from ``n_restarts``
        starting points (one more for raw ratings far from unit scale, see
        docs/algorithms.md §2.4) and keeps the best. Refreshes the frozen transforms
        first. A raw (``standardize=False``) fit whose outputscale ends at its upper
        bound warns (RuntimeWarning).

        Returns:
            dict with the fitted hyper-parameters (user units) and ``mll`` (the
            per-datum log marginal likelihood of the best restart, internal units;
            with ``hyperpriors``, plus the log prior densities divided by the number
            of ratings).

        With two or more ratings that are all equal (and, for ``standardize=False``,
        zero) the ratings show no variation to fit: the hyper-parameters are then held
        at defaults (see :meth:`_fit_degenerate`) and a :class:`DegenerateRatingsWarning`
        is issued, so the posterior keeps honest uncertainty away from the data.

        The fit computes gradients whatever the caller's mode: inside
        ``torch.no_grad()`` or ``torch.inference_mode()`` (e.g. an RL loop's rollout)
        it gives the same result as outside, also with answers added in inference mode.
        A fit that raises (every restart failed, an interrupt) leaves the model as it
        was before the call: data, transforms, hyper-parameters and raters' parameters.

        Raises:
            NotFittedError: with no ratings, or when every L-BFGS restart failed.
        """
        with torch.inference_mode(False), torch.enable_grad():
            before = _ModelState(self)
            try:
                _leave_inference(self)
                self._prepare_fit()
                if self._general():
                    return self._fit_general()
                return self._fit_ratings()
            except BaseException:
                before.restore()
                raise

    def _prepare_fit(self) -> None:
        """What a subclass does before the fit proper (inside :meth:`fit`'s grad mode;
        what it changes is undone when the fit raises). Nothing here."""

    def _fit_ratings(self) -> dict[str, Any]:
        """:meth:`fit` with ratings of one rater only (the GPyTorch ML-II/MAP fit)."""
        from botorch.optim.fit import fit_gpytorch_mll_scipy

        if self.n_ratings == 0:
            raise NotFittedError("fit: the model has no ratings; add(outcomes, ratings) first")
        self._refresh_transforms()
        x, y = self._fit_inputs(), self._scaled_y()
        if self._weight_space() and self.n_ratings > self.fit_ratings:
            keep = np.random.default_rng([self.seed, self.n_ratings]).choice(
                self.n_ratings, self.fit_ratings, replace=False
            )
            keep = torch.as_tensor(np.sort(keep), device=self.device)
            x, y = x[keep], y[keep]
        self._gp.set_train_data(x, y, strict=False)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self._likelihood, self._gp)
        if self._degenerate():
            return self._fit_degenerate(mll, x, y)
        starts = self._fit_starts(np.random.default_rng(self.seed + self.n_ratings))
        best: tuple[float, dict[str, torch.Tensor]] | None = None
        self._gp.train()
        self._likelihood.train()
        for ls, os_, noise in starts:
            self._set_internal(ls, os_, noise)
            # Cholesky at every size (GPyTorch's default switches to CG beyond 800)
            with warnings.catch_warnings(), gpytorch.settings.max_cholesky_size(10**6):
                warnings.simplefilter("ignore")
                try:
                    if self.optimizer == "scipy":
                        fit_gpytorch_mll_scipy(mll, options={"maxiter": self.max_iter})
                    else:
                        self._fit_torch_lbfgs(mll, x, y)
                except (RuntimeError, ValueError):  # pragma: no cover - numerical failure
                    continue
                with torch.no_grad():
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
        self._warn_raw_bound()
        out = {k: v for k, v in self._raw_hyperparameters().items()}
        out["mll"] = best[0]
        return out

    def _warn_raw_bound(self) -> None:
        """Warn when a raw (``standardize=False``) fit ends with θ0² at its upper bound:
        the ratings are on a scale the raw model cannot fit (its fit then puts their
        spread into the noise)."""
        high = OUTPUTSCALE_BOUNDS[1]
        if self.standardize or self._internal()[1] < high * (1 - 1e-6):
            return
        warnings.warn(
            f"fit: the outputscale θ0² ended at its upper bound {high:g} (rating units², "
            "standardize=False): the ratings are on a larger scale than the raw model "
            "fits, and their spread is taken for noise; use standardize=True (the "
            "default), or ratings in smaller units",
            RuntimeWarning,
            stacklevel=4,
        )

    def _fit_starts(self, rng: np.random.Generator) -> list[tuple[Any, float, float]]:
        """The (lengthscales, θ0², β) internal starting points of a fit: the current
        values (the defaults before the first fit), ``n_restarts - 1`` random ones drawn
        from ``rng`` for targets of unit scale, and with ``standardize=False`` (raw
        targets, whose scale is the user's) one more at the defaults scaled by the
        targets' mean square m when m is outside [0.1, 10]: the unit-scale starts
        leave L-BFGS in a basin of near-zero noise for ratings of spread ≳ 1e3."""
        d = self.outcome_dim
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
        if not self.standardize and self.n_ratings > 0:
            m = float(torch.mean(self._scaled_y() ** 2))
            if math.isfinite(m) and not 0.1 <= m <= 10.0:
                starts.append((np.full(d, math.sqrt(d) * 0.5), m, 0.1 * m))
        return starts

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
        warnings.warn(
            f"fit: {self._degenerate_reason()}; ML-II would claim "
            "certainty everywhere, so default hyper-parameters are kept "
            f"(outputscale {self.outputscale:.3g}, noise {self.noise:.3g} rating units²)",
            DegenerateRatingsWarning,
            stacklevel=4,  # the caller of fit (fit -> _fit_ratings -> here)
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


def _model_modules(model: Any) -> list[torch.nn.Module]:
    """The torch modules a model holds (its GP, likelihood and their submodules), once each."""
    seen: dict[int, torch.nn.Module] = {}
    for value in vars(model).values():
        if isinstance(value, torch.nn.Module):
            for module in value.modules():
                seen.setdefault(id(module), module)
    return list(seen.values())


class _ModelState:
    """What :meth:`Fitting.fit` may change in a model, kept to put back when it raises.

    The model's and its modules' attributes by reference (a fit replaces tensors, the
    raters' parameters, caches and transforms rather than editing them) and copies of
    the values of the modules' parameters and buffers (the optimisers edit those in
    place). Taking it copies only the hyper-parameters; it changes nothing.
    """

    def __init__(self, model: Any) -> None:
        self._model = model
        self._attrs = dict(vars(model))
        self._modules = [(m, dict(vars(m))) for m in _model_modules(model)]
        self._values = [
            (t, t.detach().clone())
            for m in self._modules
            for t in (*m[0]._parameters.values(), *m[0]._buffers.values())
            if t is not None and not t.is_inference()  # an inference tensor is never edited
        ]

    def restore(self) -> None:
        """Put the model back as it was when this was taken."""
        for obj, attrs in [(self._model, self._attrs), *self._modules]:
            held = vars(obj)
            for key in [k for k in held if k not in attrs]:
                del held[key]
            held.update(attrs)
        with torch.no_grad():
            for tensor, value in self._values:
                tensor.copy_(value)


def _normal(value: Any) -> Any:
    """``value`` with each inference tensor in it replaced by a normal copy.

    Tensors made inside ``torch.inference_mode()`` (answers added there, a model built
    there) cannot take part in autograd. Walks tuples, lists, dicts and
    :class:`StepBatch`; returns ``value`` itself where it holds no inference tensor
    (always on the usual path) and new containers otherwise, never editing one. Call
    it outside inference mode (the copies would be inference tensors again).
    """
    if isinstance(value, torch.Tensor):
        if not value.is_inference():
            return value
        out = value.detach().clone()
        if isinstance(value, torch.nn.Parameter):
            return torch.nn.Parameter(out, requires_grad=value.requires_grad)
        return out
    if type(value) in (tuple, list):
        items = [_normal(v) for v in value]
        if all(a is b for a, b in zip(items, value, strict=True)):
            return value
        return type(value)(items)
    if type(value) in (dict, OrderedDict):
        entries = {k: _normal(v) for k, v in value.items()}
        if all(entries[k] is v for k, v in value.items()):
            return value
        return type(value)(entries)
    if isinstance(value, StepBatch):
        attrs = {k: _normal(v) for k, v in vars(value).items()}
        if all(attrs[k] is v for k, v in vars(value).items()):
            return value
        out = copy.copy(value)
        vars(out).update(attrs)
        return out
    return value


def _leave_inference(model: Any) -> None:
    """Replace the inference tensors a model holds (in its attributes, and in its
    modules' parameters, buffers and attributes) by normal copies (see :func:`_normal`)."""
    for obj in [model, *_model_modules(model)]:
        held = vars(obj)
        for key, value in list(held.items()):
            if isinstance(value, torch.nn.Module):
                continue
            new = _normal(value)
            if new is not value:
                held[key] = new


def robust_cholesky(k: torch.Tensor, max_tries: int = 8) -> torch.Tensor:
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
