"""Comparisons and several raters in the GP reward model (docs/comparisons.md).

:class:`Answers` is the part of :class:`~arl_wrappers.GPRewardModel` that holds the
answers beyond one rater's ratings and turns them into the one Cholesky factor the
rest of the model uses (the Laplace posterior as Gaussian sites, :mod:`laplace`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from arl_wrappers import laplace
from arl_wrappers._validation import MAX_ABS, check_labels, check_max_abs, check_positive
from arl_wrappers.errors import (
    ConfigurationError,
    NotFittedError,
    ShapeError,
    StoreError,
    ValueRangeError,
)
from arl_wrappers.step_batch import StepBatch

__all__ = ["RATER_KEYS", "RATER_MODELS", "Answers"]

#: each rater's parameters, in this order (internal units): rating noise β_r, offset
#: o_r, scale s_r, comparison noise β_c,r
RATER_KEYS = ("noise", "offset", "scale", "cnoise")

#: how ratings of several raters are modelled: "affine" — each rater's own noise,
#: offset and scale (the first rater who rated is the reference, offset 0 and scale 1);
#: "noise" — each rater's own noise; "pooled" — one noise for everyone.
RATER_MODELS = ("affine", "noise", "pooled")
_DEFAULT_RATER = ""
_OFFSET_BOUND = 10.0  # internal units (standardised ratings)
_SCALE_BOUNDS = (0.05, 20.0)
_NOISE_CEIL = 1e4
_CNOISE_BOUNDS = (1e-4, 1e4)
#: relative slack of the load-time bound checks (:func:`check_bounds`): a value the
#: fit's own clamping or the constraints' transforms produce may sit a few ulps outside
_BOUND_RTOL = 1e-6


def _rater_names(raters: Any, n: int, name: str) -> list[str]:
    """``n`` rater names from None (the default rater), one name, or n names."""
    if raters is None:
        return [_DEFAULT_RATER] * n
    if isinstance(raters, str):
        return [raters] * n
    if not isinstance(raters, Sequence) or isinstance(raters, bytes):
        raise ConfigurationError(
            f"{name}: expected a rater name or a list of names, got {raters!r}"
        )
    out = list(raters)
    if len(out) != n:
        raise ShapeError(f"{name}: expected {n} rater names, got {len(out)}")
    for r in out:
        if not isinstance(r, str):
            raise ConfigurationError(f"{name}: expected rater names (str), got {r!r}")
    return out


class Answers:
    """Comparisons and per-rater parameters of a GP reward model (a mixin).

    Observations are linear functionals of the latent f: a rating of rater r observes
    s_r f(o) + o_r + ε (ε ~ N(0, β_r)); a comparison observes the sign of f(a) − f(b)
    + ε_c with ε_c ~ N(0, 2 β_c,r) (Thurstone; with ``tie_comparison_noise`` β_c,r =
    β_r / s_r² for a rater who also rates). With comparisons the posterior is the
    Laplace approximation; with ratings of several raters only it is exact.
    """

    # set by GPRewardModel.__init__ / subclasses
    _x: Any
    _y: torch.Tensor
    dtype: torch.dtype
    device: torch.device

    def _init_answers(self, rater_model: str, comparison_noise: float) -> None:
        if not isinstance(rater_model, str) or rater_model not in RATER_MODELS:
            raise ConfigurationError(
                f"rater_model: expected one of {RATER_MODELS}, got {rater_model!r}"
            )
        self.rater_model = rater_model
        cnoise = check_positive(comparison_noise, "comparison_noise")
        if not _CNOISE_BOUNDS[0] <= cnoise <= _CNOISE_BOUNDS[1]:  # the bounds fit keeps
            raise ValueRangeError(
                f"comparison_noise: expected a value in [{_CNOISE_BOUNDS[0]:g}, "
                f"{_CNOISE_BOUNDS[1]:g}] (internal units: the bounds a fit keeps), got {cnoise:g}"
            )
        self.comparison_noise_init = cnoise
        kw = {"dtype": self.dtype, "device": self.device}
        self._rater_list: list[str] = []
        self._r = torch.empty(0, dtype=torch.long, device=self.device)
        self._ca: Any = None
        self._cb: Any = None
        self._cl = torch.empty(0, **kw)
        self._cr = torch.empty(0, dtype=torch.long, device=self.device)
        self._rp = {k: torch.empty(0, **kw) for k in ("noise", "offset", "scale", "cnoise")}
        self._mode: torch.Tensor | None = None
        self._frozen: tuple[torch.Tensor, torch.Tensor] | None = None

    # ------------------------------------------------------------- public
    @property
    def n_comparisons(self) -> int:
        """c, the comparisons in the training set."""
        return 0 if self._ca is None else len(self._ca)

    @property
    def raters(self) -> list[str]:
        """The raters seen, in order of first answer (``""`` is the default rater)."""
        return list(self._rater_list)

    @property
    def train_comparisons(self) -> tuple[Any, Any, torch.Tensor]:
        """``(outcomes_a, outcomes_b, labels)`` of the comparisons (copies)."""
        if self._ca is None:
            empty = self._empty_inputs()
            return empty, empty, self._cl.clone()
        return self._ca.clone(), self._cb.clone(), self._cl.clone()

    @property
    def comparison_noise(self) -> float:
        """β_c of the reference rater in rating units² (P(a ≻ b) = Φ(Δf / √(2 β_c)))."""
        slot = self._reference()
        if slot is None and self.n_comparisons:  # comparisons only: the first comparer's
            slot = self._group(int(self._cr[0]))
        if slot is None:
            return self.comparison_noise_init * self._y_std**2  # type: ignore[attr-defined]
        return float(self._comparison_noises()[slot]) * self._y_std**2  # type: ignore[attr-defined]

    def reference_ratings(self) -> torch.Tensor:
        """``(m,)`` the ratings in the reference rater's units (rating units): each
        rater's offset o_r and scale s_r taken out, as the likelihood does
        (s_r f + o_r); the ratings themselves with one rater or no affine raters."""
        y = self._y  # type: ignore[attr-defined]
        if not len(y):
            return y.clone()
        groups = self._groups(self._r)
        t = self._scaled_y()  # type: ignore[attr-defined]
        ref = (t - self._rp["offset"][groups]) / self._rp["scale"][groups]
        return y + self._y_std * (ref - t)  # type: ignore[attr-defined]

    def rater_parameters(self) -> dict[str, dict[str, float]]:
        """Per rater: ``noise`` β_r and ``comparison_noise`` β_c,r (rating units²),
        ``offset`` o_r (rating units) and ``scale`` s_r of their ratings."""
        y_std = self._y_std  # type: ignore[attr-defined]
        cnoise = self._comparison_noises()
        out = {}
        for i, name in enumerate(self._rater_list):
            g = self._group(i)
            out[name] = {
                "noise": float(self._rp["noise"][g]) * y_std**2,
                "comparison_noise": float(cnoise[g]) * y_std**2,
                "offset": float(self._rp["offset"][g]) * y_std,
                "scale": float(self._rp["scale"][g]),
            }
        return out

    def add_comparisons(
        self,
        outcomes_a: Any,
        outcomes_b: Any,
        labels: Any,
        raters: Any = None,
        observe: bool = True,
    ) -> None:
        """Add comparisons of ``outcomes_a[i]`` with ``outcomes_b[i]`` (no re-fit).

        Args:
            outcomes_a, outcomes_b: ``(c, d)`` outcomes (a step model: episodes).
            labels: ``(c,)`` 1.0 (a preferred), 0.0 (b preferred) or 0.5 (equal).
            raters: None (the default rater), a name, or c names.
            observe: feed the outcomes to the scaling statistics.

        Raises:
            ShapeError, ValueRangeError, ConfigurationError: naming the argument,
                before anything is changed.
        """
        a = self.as_outcomes(outcomes_a, "outcomes_a")  # type: ignore[attr-defined]
        b = self.as_outcomes(outcomes_b, "outcomes_b")  # type: ignore[attr-defined]
        if len(a) != len(b):
            raise ShapeError(f"outcomes_b: expected {len(a)} rows like outcomes_a, got {len(b)}")
        lab = check_labels(labels, "labels", length=len(a))
        names = _rater_names(raters, len(a), "raters")
        self._check_inducing(names, comparisons=True)  # type: ignore[attr-defined]
        from arl_wrappers._validation import check_flag  # (as GPRewardModel.add)

        if check_flag(observe, "observe"):
            self._stats.merge(self._rows(a))  # type: ignore[attr-defined]
            self._stats.merge(self._rows(b))  # type: ignore[attr-defined]
        idx = self._register_raters(names)
        # a copy: as_outcomes may return the caller's own tensor
        self._ca = a.clone() if self._ca is None else self.concat_inputs(self._ca, a)  # type: ignore[attr-defined]
        self._cb = b.clone() if self._cb is None else self.concat_inputs(self._cb, b)  # type: ignore[attr-defined]
        self._cl = torch.cat([self._cl, torch.as_tensor(lab, dtype=self.dtype, device=self.device)])
        self._cr = torch.cat([self._cr, idx])
        if not self._fitted:  # type: ignore[attr-defined]
            self._refresh_transforms()  # type: ignore[attr-defined]
        self._cache = None
        self._frozen = None

    def condition_comparisons(self, outcomes_a: Any, outcomes_b: Any, labels: Any) -> Any:
        """A fantasised model with comparisons added, everything else held fixed.

        Each new comparison becomes the Gaussian site that matches the moments of its
        answer under the current posterior (one assumed-density step); the existing
        answers keep their sites. EPD's batched rank-one update is this, exactly.
        """
        self._check_inducing(comparisons=True)  # type: ignore[attr-defined]
        a = self.as_outcomes(outcomes_a, "outcomes_a")  # type: ignore[attr-defined]
        b = self.as_outcomes(outcomes_b, "outcomes_b")  # type: ignore[attr-defined]
        lab = torch.as_tensor(check_labels(labels, "labels", length=len(a)), dtype=self.dtype)
        lab = lab.to(self.device)
        mean, var, cnoise = self.difference_moments(a, b)
        same = (var <= 0.0).nonzero().reshape(-1)
        if len(same):  # f(a) − f(b) is 0 for sure: its answer says nothing, no site fits
            raise ValueRangeError(
                f"outcomes_b: comparison {int(same[0])} compares an outcome with itself (the "
                "difference has no variance): nothing to condition on"
            )
        y_std = self._y_std  # type: ignore[attr-defined]
        # internal units: the site is on (f_a − f_b − prior offset difference) / y_std
        delta = self._delta(a, b)
        mu_int = mean / y_std - delta
        var_int = var / y_std**2
        target, site_noise, _ = laplace.moment_matched_site(
            mu_int, var_int, 2.0 * cnoise / y_std**2, lab, delta
        )
        targets, noises = self._pseudo_sites()
        new = self._copy()  # type: ignore[attr-defined]
        if not new._rater_list:  # no answers yet: the new comparisons are the default rater's
            new._register_raters([_DEFAULT_RATER])
        new._ca = a.clone() if self._ca is None else self.concat_inputs(self._ca, a)  # type: ignore[attr-defined]
        new._cb = b.clone() if self._cb is None else self.concat_inputs(self._cb, b)  # type: ignore[attr-defined]
        new._cl = torch.cat([self._cl, lab])
        ref = self._reference()
        new._cr = torch.cat([self._cr, self._cr.new_full((len(a),), 0 if ref is None else ref)])
        m = self.n_ratings  # type: ignore[attr-defined]
        new._frozen = (torch.cat([targets[m:], target]), torch.cat([noises[m:], site_noise]))
        new._fitted = True
        new._cache = None
        return new

    def difference_moments(self, outcomes_a: Any, outcomes_b: Any) -> tuple[torch.Tensor, ...]:
        """Posterior mean and latent variance of f(a) − f(b) ``(c,)`` (rating units), and
        the comparison noise β_c (rating units²) of the reference rater.

        Args:
            outcomes_a, outcomes_b: ``(c, d)`` outcomes (a step model: c episodes each),
                checked as every method taking outcomes does.

        Raises:
            ShapeError, ValueRangeError: naming ``outcomes_a`` or ``outcomes_b`` (also
                when their numbers of rows differ).
        """
        a = self.as_outcomes(outcomes_a, "outcomes_a")  # type: ignore[attr-defined]
        b = self.as_outcomes(outcomes_b, "outcomes_b")  # type: ignore[attr-defined]
        if len(a) != len(b):
            raise ShapeError(f"outcomes_b: expected {len(a)} rows like outcomes_a, got {len(b)}")
        n = len(a)
        post = self.posterior(self.concat_inputs(a, b))  # type: ignore[attr-defined]
        idx = torch.arange(n, device=self.device)
        cov_ab = post.covariance_pairs(idx, idx + n)
        mean = post.mean[:n] - post.mean[n:]
        var = (post.variance[:n] + post.variance[n:] - 2.0 * cov_ab).clamp_min(0.0)
        return mean, var, self.comparison_noise

    # ------------------------------------------------------------ raters
    def _register_raters(self, names: list[str]) -> torch.Tensor:
        """Indices of ``names``, adding unseen raters with default parameters."""
        for name in names:
            if name not in self._rater_list:
                self._rater_list.append(name)
                noise = float(self._likelihood.noise.detach())  # type: ignore[attr-defined]
                for key, value in zip(RATER_KEYS, self._new_rater(noise), strict=True):
                    v = torch.tensor([value], dtype=self.dtype, device=self.device)
                    self._rp[key] = torch.cat([self._rp[key], v])
        lookup = {n: i for i, n in enumerate(self._rater_list)}
        return torch.tensor([lookup[n] for n in names], dtype=torch.long, device=self.device)

    def _new_rater(self, noise: float) -> tuple[float, float, float, float]:
        """A rater's parameters until a fit, in the order of :data:`RATER_KEYS`: the
        rating noise ``noise`` (internal units), no offset, scale 1, and the comparison
        noise ``comparison_noise`` (internal units, whatever the rating scale then)."""
        return noise, 0.0, 1.0, self.comparison_noise_init

    def _sync_reference_noise(self) -> None:
        """Give the reference rater's slot the likelihood's noise (called whenever that
        noise is set outside the general fit: the simple fit, ``set_hyperparameters``,
        a restored state). Without it the slot kept the noise of the moment the rater
        was first seen, and the first comparison, a second rater's first answer, or a
        fantasised comparison changed the posterior of every rating."""
        if not hasattr(self, "_rp"):
            return
        noise = self._rp["noise"]
        value = self._likelihood.noise.detach().reshape(1).to(noise)  # type: ignore[attr-defined]
        if not len(self._r):  # no ratings yet: every rater's first rating has this noise
            self._rp = {**self._rp, "noise": value.expand(len(noise)).clone()}
            return
        ref = self._group(int(self._r[0]))
        if ref >= len(noise):  # raters not restored yet (a state being applied)
            return
        index = torch.tensor([ref], device=noise.device)
        self._rp = {**self._rp, "noise": noise.index_put((index,), value)}

    def _group(self, rater: int) -> int:
        """The parameter slot of a rater (all share slot 0 when pooled)."""
        return 0 if self.rater_model == "pooled" else rater

    def _reference(self) -> int | None:
        """The parameter slot of the first rater who rated (offset 0, scale 1)."""
        if self.n_ratings == 0:  # type: ignore[attr-defined]
            return None
        return self._group(int(self._r[0]))

    def _general(self) -> bool:
        """Whether the posterior needs this module (comparisons, or several raters)."""
        if self.n_comparisons:
            return True
        if self.rater_model == "pooled" or self.n_ratings < 2:  # type: ignore[attr-defined]
            return False
        return bool((self._r != self._r[0]).any())

    # ------------------------------------------------------- functionals
    def _empty_inputs(self) -> Any:
        return torch.empty(0, self.outcome_dim, dtype=self.dtype, device=self.device)  # type: ignore[attr-defined]

    def _delta(self, a: Any, b: Any) -> torch.Tensor:
        """Prior-mean difference of f(a) − f(b) in internal units ``(c,)``."""
        kw = {"dtype": self.dtype, "device": self.device}
        off_a = torch.as_tensor(self._offset(a), **kw)  # type: ignore[attr-defined]
        off_b = torch.as_tensor(self._offset(b), **kw)  # type: ignore[attr-defined]
        diff = (off_a - off_b).expand(len(a))  # a constant prior mean cancels: zeros
        return diff / self._y_std  # type: ignore[attr-defined]

    def _observations(self) -> StepBatch:
        """The observed functionals as signed sums of inputs (ratings, then comparisons)."""
        x = self._x
        m, d = x.shape[0], x.shape[1]
        feats, lengths, weights = [x], [torch.ones(m, dtype=torch.long)], [x.new_ones(m)]
        if self.n_comparisons:
            c = self.n_comparisons
            feats.append(torch.stack([self._ca, self._cb], 1).reshape(2 * c, d))
            lengths.append(torch.full((c,), 2, dtype=torch.long))
            weights.append(torch.tensor([1.0, -1.0], dtype=self.dtype).repeat(c).to(x))
        return StepBatch(torch.cat(feats), torch.cat(lengths).to(self.device), torch.cat(weights))

    def _obs_kernel(
        self, obs: StepBatch, z: Any = None, other: StepBatch | None = None
    ) -> torch.Tensor:
        """Prior covariance (internal units) of the functionals ``obs`` with scaled
        inputs ``z`` ``(N, ·)`` or with the functionals ``other``: ``(n_obs, N)``."""
        zo = self._scale_x(obs.features)  # type: ignore[attr-defined]
        if other is not None:
            z = self._scale_x(other.features)  # type: ignore[attr-defined]
        k = self._kernel(zo, z).mul_(obs.weights[:, None])  # type: ignore[attr-defined]
        k = obs.segment_sum(k)
        if other is not None:
            k = other.segment_sum((k * other.weights[None, :]).T).T
        return k

    def _fit_gram(self, obs: StepBatch) -> torch.Tensor:
        """The functionals' prior covariance through GPyTorch's kernel (differentiable)."""
        z = self._scale_x(obs.features)  # type: ignore[attr-defined]
        k = self._gp.covar_module(z, z).to_dense()  # type: ignore[attr-defined]
        k = obs.segment_sum(k * obs.weights[:, None])
        return obs.segment_sum((k * obs.weights[None, :]).T).T

    def _row_scale(self) -> torch.Tensor:
        """``(n_obs,)`` each functional's scale: s_r for ratings, 1 for comparisons."""
        groups = self._groups(self._r)
        s = self._rp["scale"][groups] if len(groups) else self._rp["scale"][:0]
        return torch.cat([s, s.new_ones(self.n_comparisons)])

    def _groups(self, raters: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(raters) if self.rater_model == "pooled" else raters

    def _sites(self, rp: Mapping[str, torch.Tensor] | None = None) -> laplace.Sites:
        """The likelihood of every functional (internal units)."""
        rp = self._rp if rp is None else rp
        gr, gc = self._groups(self._r), self._groups(self._cr)
        m, c = len(gr), self.n_comparisons
        t = self._scaled_y() - rp["offset"][gr]  # type: ignore[attr-defined]
        zeros = t.new_zeros(c)
        delta = self._delta(self._ca, self._cb) if c else zeros
        return laplace.Sites(
            is_rating=torch.cat(
                [torch.ones(m, dtype=torch.bool), torch.zeros(c, dtype=torch.bool)]
            ).to(self.device),
            target=torch.cat([t, zeros]),
            noise=torch.cat([rp["noise"][gr], 2.0 * self._comparison_noises(rp)[gc]]),
            label=torch.cat([t.new_zeros(m), self._cl]),
            delta=torch.cat([t.new_zeros(m), delta]),
        )

    def _comparison_noises(self, rp: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """β_c of every rater slot ``(n_slots,)``, internal units: with
        ``tie_comparison_noise`` a slot with ratings compares with the noise of its
        ratings in latent units, β_r / s_r² (Thurstone: two perceptions, each as noisy as
        a rating); any other slot with its own ``cnoise``."""
        rp = self._rp if rp is None else rp
        if not self.tie_comparison_noise or not len(self._r):  # type: ignore[attr-defined]
            return rp["cnoise"]
        rated = torch.zeros(len(rp["cnoise"]), dtype=torch.bool, device=self.device)
        rated[self._groups(self._r)] = True
        return torch.where(rated, rp["noise"] / rp["scale"] ** 2, rp["cnoise"])

    def _pseudo_sites(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian pseudo-targets and noises of every functional (internal units)."""
        sites = self._sites()
        m = self.n_ratings  # type: ignore[attr-defined]
        if self._frozen is not None:
            return (
                torch.cat([sites.target[:m], self._frozen[0]]),
                torch.cat([sites.noise[:m], self._frozen[1]]),
            )
        if not self.n_comparisons:
            return sites.target, sites.noise
        k = self._scaled_gram()
        self._mode = laplace.laplace_mode(k, sites, self._mode)
        return laplace.gaussian_sites(self._mode, sites)

    def _scaled_gram(self) -> torch.Tensor:
        obs = self._observations()
        k = self._obs_kernel(obs, other=obs)
        k = 0.5 * (k + k.T)
        s = self._row_scale()
        return k * s[:, None] * s[None, :]

    def _general_factor(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(L, α) of the Gaussian-site form: L Lᵀ = K + diag(noise), α = (·)⁻¹ ỹ."""
        from arl_wrappers.gp_fit import robust_cholesky as _robust_cholesky

        k = self._scaled_gram()
        target, noise = self._pseudo_sites()
        chol = _robust_cholesky(k + torch.diag(noise))
        alpha = torch.cholesky_solve(target[:, None], chol).squeeze(-1)
        return chol, alpha

    def _general_cross(
        self, z: Any, obs: StepBatch | None = None, scale: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(n_obs, N)`` prior covariance of the functionals with scaled inputs ``z``
        (``obs``, ``scale``: the functionals and their row scales, when already built)."""
        obs = self._observations() if obs is None else obs
        scale = self._row_scale() if scale is None else scale
        return self._obs_kernel(obs, z).mul_(scale[:, None])

    # --------------------------------------------------------------- fit
    def _fit_general(self) -> dict[str, Any]:
        """Maximise the Laplace evidence over the kernel's and the raters' parameters."""
        from scipy.optimize import minimize

        if self.n_ratings == 0 and self.n_comparisons == 0:  # type: ignore[attr-defined]
            raise NotFittedError("fit: the model has no answers; add ratings or comparisons")
        self._refresh_transforms()  # type: ignore[attr-defined]
        self._frozen = None
        obs = self._observations()
        keep = self._fit_subset(len(obs))
        fit_obs = obs if keep is None else obs[keep]
        gp = self._gp  # type: ignore[attr-defined]
        kern = gp.covar_module
        raw = [kern.base_kernel.raw_lengthscale, kern.raw_outputscale]
        shapes = [p.shape for p in raw]
        sizes = [p.numel() for p in raw]
        n_r = len(self._rater_list)
        rated = torch.zeros(n_r, dtype=torch.bool)
        compared = torch.zeros(n_r, dtype=torch.bool)
        rated[self._groups(self._r).cpu()] = True
        compared[self._groups(self._cr).cpu()] = True
        ref = self._reference()
        affine = rated.clone()
        if ref is not None:
            affine[ref] = False
        if self.rater_model != "affine":
            affine[:] = False
        fit_cnoise = compared & bool(self.n_ratings)  # type: ignore[attr-defined]
        if self.tie_comparison_noise:  # type: ignore[attr-defined]
            fit_cnoise &= ~rated  # a rater's comparisons take the noise of their ratings
        free = {
            "noise": rated.nonzero().reshape(-1),
            "cnoise": fit_cnoise.nonzero().reshape(-1),
            "offset": affine.nonzero().reshape(-1),
            "scale": affine.nonzero().reshape(-1),
        }
        floor = math.log(self.noise_floor * 1.0001)  # type: ignore[attr-defined]
        bounds_of = {
            "noise": (floor, math.log(_NOISE_CEIL)),
            "cnoise": tuple(math.log(b) for b in _CNOISE_BOUNDS),
            "offset": (-_OFFSET_BOUND, _OFFSET_BOUND),
            "scale": tuple(math.log(b) for b in _SCALE_BOUNDS),
        }
        n_obs = len(fit_obs)
        priors = self.hyperpriors  # type: ignore[attr-defined]
        fit_mode: list[torch.Tensor | None] = [None]  # the subset's Laplace mode (warm start)

        def unpack(theta: torch.Tensor) -> dict[str, torch.Tensor]:
            rp = {k: v.detach().clone() for k, v in self._rp.items()}
            pos = sum(sizes)
            for key in ("noise", "cnoise", "offset", "scale"):
                idx = free[key].to(self.device)
                part = theta[pos : pos + len(idx)]
                pos += len(idx)
                value = part if key == "offset" else part.exp()
                rp[key] = rp[key].index_put((idx,), value)
            return rp

        def loss_and_grad(vec: np.ndarray) -> tuple[float, np.ndarray]:
            theta = torch.tensor(vec, dtype=self.dtype, device=self.device, requires_grad=True)
            pos = 0
            with torch.no_grad():
                for p, shape, size in zip(raw, shapes, sizes, strict=True):
                    p.copy_(theta[pos : pos + size].detach().reshape(shape))
                    pos += size
            for p in raw:
                p.requires_grad_(True)
                p.grad = None
            rp = unpack(theta)
            self._rp = rp
            k = self._fit_gram(fit_obs)
            k = 0.5 * (k + k.T)
            groups = self._groups(self._r)
            s = torch.cat([rp["scale"][groups], k.new_ones(self.n_comparisons)])
            sites = self._sites(rp)
            if keep is not None:
                s, sites = s[keep], _select_sites(sites, keep)
            k = k * s[:, None] * s[None, :]
            try:
                mode = None  # ratings only: the evidence is Gaussian, no mode needed
                if not bool(sites.is_rating.all()):
                    with torch.no_grad():
                        warm = self._mode if keep is None else fit_mode[0]
                        mode = laplace.laplace_mode(k.detach(), _detach_sites(sites), warm)
                    if keep is None:
                        self._mode = mode
                    else:
                        fit_mode[0] = mode
                value = laplace.evidence(k, sites, mode)
                value = value + self._log_prior(kern, rp, free, priors)
                loss = -value / n_obs
                grads = torch.autograd.grad(loss, [*raw, theta], allow_unused=True)
            except (RuntimeError, ValueError):  # pragma: no cover - numerical failure
                return float("inf"), np.zeros_like(vec)
            g_raw = [
                (g if g is not None else torch.zeros_like(p)).reshape(-1)
                for g, p in zip(grads[: len(raw)], raw, strict=True)
            ]
            g_theta = grads[-1] if grads[-1] is not None else torch.zeros_like(theta)
            grad = g_theta.detach().clone()
            grad[: sum(sizes)] += torch.cat(g_raw)
            out = float(loss)
            if not math.isfinite(out):
                return float("inf"), np.zeros_like(vec)
            return out, grad.cpu().numpy()

        rng = np.random.default_rng(self.seed + self.n_ratings + 7919 * self.n_comparisons)  # type: ignore[attr-defined]
        starts = self._fit_starts(rng)  # type: ignore[attr-defined]
        rp0 = {k: v.detach().clone() for k, v in self._rp.items()}
        noise0 = self._likelihood.noise.detach().clone()  # type: ignore[attr-defined]
        best: tuple[float, np.ndarray] | None = None
        for ls, os_, noise in starts:
            self._set_internal(ls, os_, noise)  # type: ignore[attr-defined]
            self._mode = None
            fit_mode[0] = None
            vec = [p.detach().reshape(-1) for p in raw]
            bounds: list[tuple[float | None, float | None]] = [(None, None)] * sum(sizes)
            for key in ("noise", "cnoise", "offset", "scale"):
                idx = free[key]
                lo, hi = bounds_of[key]
                if key == "noise":
                    start = torch.full((len(idx),), math.log(max(noise, self.noise_floor * 1.001)))  # type: ignore[attr-defined]
                elif key == "offset" or key == "scale":
                    start = torch.zeros(len(idx))
                else:
                    start = rp0["cnoise"][idx].log().cpu()
                vec.append(start.clamp(lo, hi).to(self.dtype).to(self.device))
                bounds += [(lo, hi)] * len(idx)
            x0 = torch.cat(vec).cpu().numpy()
            self._rp = {k: v.clone() for k, v in rp0.items()}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = minimize(
                    loss_and_grad,
                    x0,
                    jac=True,
                    method="L-BFGS-B",
                    bounds=bounds,
                    options={"maxiter": self.max_iter},  # type: ignore[attr-defined]
                )
            value = float(res.fun)
            if math.isfinite(value) and (best is None or value < best[0]):
                best = (value, np.asarray(res.x).copy())
        for p in raw:
            p.requires_grad_(True)
            p.grad = None
        if best is None:  # pragma: no cover - all restarts failed
            raise NotFittedError("fit: every L-BFGS restart failed; check the answers")
        self._mode = None
        fit_mode[0] = None
        loss_and_grad(best[1])
        with torch.no_grad():
            self._rp = {k: v.detach().clone() for k, v in self._rp.items()}
            if ref is not None:
                self._likelihood.noise = self._rp["noise"][ref].clamp_min(  # type: ignore[attr-defined]
                    self.noise_floor * 1.0001  # type: ignore[attr-defined]
                )
            else:  # no ratings: no rating noise was fitted (the starts only moved it)
                self._likelihood.noise = noise0  # type: ignore[attr-defined]
        self._fitted = True  # type: ignore[attr-defined]
        self._cache = None
        self._mode = None
        if self.n_ratings:  # type: ignore[attr-defined]
            self._warn_raw_bound()  # type: ignore[attr-defined]
        out = dict(self._raw_hyperparameters())  # type: ignore[attr-defined]
        out["mll"] = -best[0]
        out["raters"] = self.rater_parameters()
        return out

    #: whether :meth:`_fit_general` may fit on a subset of the functionals (a model
    #: whose ``_fit_gram`` builds the Gram matrix of the functionals it is given)
    _fit_by_subset = True

    def _fit_subset(self, n_obs: int) -> torch.Tensor | None:
        """The functionals (indices, sorted) the hyper-parameters are fitted on, or
        None for all of them.

        As the one-rater path above ``max_exact`` ratings: with ``method`` other than
        ``"exact"`` and more than ``max_exact`` functionals (ratings and comparisons),
        ``fit_ratings`` of them drawn at random, within each rater's ratings and
        each rater's comparisons in proportion (at least two of each group, or all
        it has), so every rater's parameters stay fitted. The posterior then
        conditions on all of them.
        """
        method = self.method  # type: ignore[attr-defined]
        budget = self.fit_ratings  # type: ignore[attr-defined]
        if not self._fit_by_subset or method == "exact" or n_obs <= self.max_exact:  # type: ignore[attr-defined]
            return None
        if n_obs <= budget:
            return None
        m = self.n_ratings  # type: ignore[attr-defined]
        rng = np.random.default_rng([self.seed, m, self.n_comparisons])  # type: ignore[attr-defined]
        groups = [
            (0, self._groups(self._r).cpu().numpy()),
            (m, self._groups(self._cr).cpu().numpy()),
        ]
        chosen = []
        for start, labels in groups:
            for g in np.unique(labels):
                idx = np.flatnonzero(labels == g) + start
                quota = max(min(len(idx), 2), round(len(idx) * budget / n_obs))
                chosen.append(rng.choice(idx, min(quota, len(idx)), replace=False))
        return torch.as_tensor(np.sort(np.concatenate(chosen)), device=self.device)  # type: ignore[attr-defined]

    def _log_prior(
        self,
        kern: Any,
        rp: Mapping[str, torch.Tensor],
        free: Mapping[str, torch.Tensor],
        priors: Mapping[str, tuple[float, float]],
    ) -> torch.Tensor:
        """Σ log p(θ) of the log-normal hyper-priors (on every rater's noise)."""
        total = torch.zeros((), dtype=self.dtype, device=self.device)
        for name, (loc, scale) in priors.items():
            if name == "lengthscale":
                value = kern.base_kernel.lengthscale.reshape(-1)
            elif name == "outputscale":
                value = kern.outputscale.reshape(-1)
            else:
                value = rp["noise"][free["noise"].to(self.device)]
            dist = torch.distributions.LogNormal(
                torch.tensor(loc, dtype=self.dtype), torch.tensor(scale, dtype=self.dtype)
            )
            total = total + dist.log_prob(value).sum()
        return total

    # -------------------------------------------------------- save/load
    def _answers_state(self) -> dict[str, Any] | None:
        """The ``answers`` entry of :meth:`state_dict` (CPU copies, never the model's
        own tensors), or None with no raters and no comparisons."""
        if not self._rater_list and self._ca is None:
            return None
        return {
            "raters": list(self._rater_list),
            "rating_raters": _cpu_copy(self._r),
            "comp_a": None if self._ca is None else self._pack(self._ca),
            "comp_b": None if self._cb is None else self._pack(self._cb),
            "labels": _cpu_copy(self._cl),
            "comp_raters": _cpu_copy(self._cr),
            **{f"rater_{k}": _cpu_copy(v) for k, v in self._rp.items()},
            "frozen": None if self._frozen is None else [_cpu_copy(t) for t in self._frozen],
        }

    def _pack(self, x: Any) -> dict[str, Any]:
        return {"features": _cpu_copy(x)}

    def _unpack(self, packed: Mapping[str, Any]) -> Any:
        return torch.as_tensor(packed["features"]).to(dtype=self.dtype, device=self.device)

    def _restore_answers(self, state: Mapping[str, Any] | None) -> None:
        kw = {"dtype": self.dtype, "device": self.device}
        if state is None:  # no raters saved: every rating is the default rater's
            self._init_answers(self.rater_model, self.comparison_noise_init)
            if self.n_ratings:  # type: ignore[attr-defined]
                self._r = self._register_raters([""] * self.n_ratings)  # type: ignore[attr-defined]
            return
        self._rater_list = list(state["raters"])
        self._r = torch.as_tensor(state["rating_raters"]).to(device=self.device, dtype=torch.long)
        self._ca = None if state["comp_a"] is None else self._unpack(state["comp_a"])
        self._cb = None if state["comp_b"] is None else self._unpack(state["comp_b"])
        self._cl = torch.as_tensor(state["labels"]).to(**kw)
        self._cr = torch.as_tensor(state["comp_raters"]).to(device=self.device, dtype=torch.long)
        self._rp = {k: torch.as_tensor(state[f"rater_{k}"]).to(**kw) for k in self._rp}
        frozen = state.get("frozen")
        self._frozen = (
            None if frozen is None else tuple(torch.as_tensor(t).to(**kw) for t in frozen)
        )  # type: ignore[assignment]
        self._mode = None
        if not self._general():  # states saved before the sync may hold a stale slot
            self._sync_reference_noise()


def _select_sites(sites: laplace.Sites, keep: torch.Tensor) -> laplace.Sites:
    """The sites of the functionals ``keep`` (indices)."""
    return laplace.Sites(*(getattr(sites, f.name)[keep] for f in dataclasses.fields(sites)))


def _detach_sites(sites: laplace.Sites) -> laplace.Sites:
    return laplace.Sites(
        sites.is_rating,
        sites.target.detach(),
        sites.noise.detach(),
        sites.label,
        sites.delta.detach(),
    )


def _check_finite(t: torch.Tensor, what: str) -> None:
    """Refuse NaN/inf entries of a saved tensor (ValueRangeError starting with ``what``)."""
    if not bool(torch.isfinite(t).all()):
        raise ValueRangeError(f"{what} expected finite values, got NaN/inf entries")


def check_bounds(values: Any, what: str, low: float | None, high: float | None, why: str) -> None:
    """Refuse, with a ValueRangeError starting with ``what``, entries of ``values`` (a
    tensor or a number) outside ``[low, high]`` (a bound None: open), with a relative
    slack of :data:`_BOUND_RTOL` for values the bounds' own clamping produces.

    Args:
        values: the checked (finite) tensor or number.
        what: the message's start, e.g. ``"state: answers rater_offset"``.
        low, high: the bounds.
        why: where the bounds come from, for the message.
    """
    t = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    if t.numel() == 0:
        return
    smallest, largest = float(t.min()), float(t.max())
    lo_ok = low is None or smallest >= low - _BOUND_RTOL * abs(low)
    hi_ok = high is None or largest <= high + _BOUND_RTOL * abs(high)
    if lo_ok and hi_ok:
        return
    if low is None:
        want = f"<= {high:g}"
    elif high is None:
        want = f">= {low:g}"
    else:
        want = f"in [{low:g}, {high:g}]"
    got = largest if lo_ok else smallest
    raise ValueRangeError(f"{what} expected values {want} ({why}), got {got:g}")


def _cpu_copy(t: torch.Tensor) -> torch.Tensor:
    """A detached CPU copy of ``t`` for a state: never ``t`` itself (``.cpu()`` of a CPU
    tensor is the same tensor, so editing the state would edit the model)."""
    return t.detach().to("cpu", copy=True)


def check_answers_state(
    state: Any,
    n_ratings: int,
    dim: int,
    *,
    episodes: bool = False,
    noise_floor: float | None = None,
    max_noise: float | None = None,
) -> dict[str, Any] | None:
    """Check the ``answers`` entry of a model state (None when absent).

    Args:
        state: the entry, from :meth:`Answers._answers_state` (or a file).
        n_ratings: m, the ratings of the state (``rating_raters`` has m entries).
        dim: d, the outcome (a step model: step-feature) dimension.
        episodes: a step model's state: ``comp_a``/``comp_b`` hold ``features``
            ``(S, d)`` and ``lengths`` ``(c,)`` (ints >= 1 adding up to S); else
            ``features`` ``(c, d)`` only.
        noise_floor: the model's noise floor (internal units), the least rater noise
            a model holds; None: not checked.
        max_noise: the largest rater noise in internal units (``MAX_VARIANCE /
            y_std²``); None: not checked.

    The raters' parameters must lie within the bounds :meth:`Answers.fit` keeps them
    in (internal units): ``|rater_offset| <= 10``, ``rater_scale`` in [0.05, 20],
    ``rater_noise`` in [``noise_floor``, ``max_noise``]; a model never holds others
    (an offset of 1e300 would serve rewards beyond ``MAX_ABS``, a huge scale fails
    every prediction).

    With c comparisons (``labels`` ``(c,)``): ``comp_a``/``comp_b`` have c rows
    (episodes) of finite values with ``|value| <= MAX_ABS``, and ``frozen`` is None or
    two finite ``(c,)`` float tensors (site targets, site noises > 0).

    Raises:
        StoreError, ShapeError, ValueRangeError: each message starting with ``state``.
    """
    if state is None:
        return None
    keys = {
        "raters",
        "rating_raters",
        "comp_a",
        "comp_b",
        "labels",
        "comp_raters",
        "rater_noise",
        "rater_offset",
        "rater_scale",
        "rater_cnoise",
        "frozen",
    }
    if not isinstance(state, Mapping) or set(state) != keys:
        raise StoreError("state: answers expected the keys " + ", ".join(sorted(keys)))
    raters = state["raters"]
    if not isinstance(raters, list) or not all(isinstance(r, str) for r in raters):
        raise StoreError("state: answers raters expected a list of names")
    if len(set(raters)) != len(raters):
        raise StoreError(f"state: answers raters expected distinct names, got {raters!r}")
    n_r = len(raters)
    rr = state["rating_raters"]
    if not isinstance(rr, torch.Tensor) or rr.shape != (n_ratings,) or rr.is_floating_point():
        raise ShapeError(f"state: answers rating_raters expected ({n_ratings},) integers")
    labels = state["labels"]
    if not isinstance(labels, torch.Tensor) or labels.ndim != 1:
        raise ShapeError("state: answers labels expected a vector")
    if labels.numel():
        check_labels(labels.numpy(), "state: answers labels")
    c = int(labels.shape[0])
    cr = state["comp_raters"]
    if not isinstance(cr, torch.Tensor) or cr.shape != (c,) or cr.is_floating_point():
        raise ShapeError(f"state: answers comp_raters expected ({c},) integers")
    for t in (rr, cr):
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n_r):
            raise StoreError("state: answers rater index out of range")
    for key in ("rater_noise", "rater_offset", "rater_scale", "rater_cnoise"):
        v = state[key]
        if (
            not isinstance(v, torch.Tensor)
            or v.shape != (n_r,)
            or not bool(torch.isfinite(v).all())
        ):
            raise ShapeError(f"state: answers {key} expected ({n_r},) finite values")
        if key != "rater_offset" and bool((v <= 0).any()):
            raise StoreError(f"state: answers {key} expected values > 0")
    fit_bounds = "internal units, the bounds fit keeps"
    check_bounds(
        state["rater_offset"],
        "state: answers rater_offset",
        -_OFFSET_BOUND,
        _OFFSET_BOUND,
        fit_bounds,
    )
    check_bounds(state["rater_scale"], "state: answers rater_scale", *_SCALE_BOUNDS, fit_bounds)
    check_bounds(state["rater_cnoise"], "state: answers rater_cnoise", *_CNOISE_BOUNDS, fit_bounds)
    check_bounds(
        state["rater_noise"],
        "state: answers rater_noise",
        noise_floor,
        max_noise,
        "internal units: the noise floor to the largest variance",
    )
    packed_keys = {"features", "lengths"} if episodes else {"features"}
    for key in ("comp_a", "comp_b"):
        packed = state[key]
        if c == 0:
            if packed is not None:
                raise StoreError(f"state: answers {key} expected None without comparisons")
            continue
        if (
            not isinstance(packed, Mapping)
            or set(packed) != packed_keys
            or not isinstance(packed["features"], torch.Tensor)
        ):
            raise StoreError(
                f"state: answers {key} expected packed inputs with the keys "
                + ", ".join(sorted(packed_keys))
            )
        f = packed["features"]
        if not f.is_floating_point():
            raise StoreError(f"state: answers {key} features expected floats, got {f.dtype}")
        rows = c
        if episodes:
            lengths = packed["lengths"]
            if (
                not isinstance(lengths, torch.Tensor)
                or lengths.is_floating_point()
                or lengths.is_complex()
                or lengths.dtype == torch.bool
            ):
                raise StoreError(f"state: answers {key} lengths expected an integer tensor")
            if tuple(lengths.shape) != (c,):
                raise ShapeError(
                    f"state: answers {key} lengths expected shape ({c},), "
                    f"got {tuple(lengths.shape)}"
                )
            if bool((lengths < 1).any()):
                raise ValueRangeError(
                    f"state: answers {key} lengths expected values >= 1, got {int(lengths.min())}"
                )
            rows = int(lengths.sum())
        if tuple(f.shape) != (rows, dim):
            what = f"{rows} rows (the steps its lengths add up to)" if episodes else f"{rows} rows"
            raise ShapeError(
                f"state: answers {key} features expected shape ({rows}, {dim}), {what}, "
                f"got {tuple(f.shape)}"
            )
        _check_finite(f, f"state: answers {key} features")
        check_max_abs(f.detach().cpu().numpy(), f"state: answers {key} features", MAX_ABS)
    frozen = state["frozen"]
    if frozen is not None:
        if (
            not isinstance(frozen, list | tuple)
            or len(frozen) != 2
            or not all(isinstance(t, torch.Tensor) for t in frozen)
        ):
            raise StoreError(
                "state: answers frozen expected None or two tensors (site targets, site "
                f"noises), got {type(frozen).__name__}"
            )
        for part, t in zip(("targets", "noises"), frozen, strict=True):
            if not t.is_floating_point() or tuple(t.shape) != (c,):
                raise ShapeError(
                    f"state: answers frozen {part} expected ({c},) floats, got "
                    f"{t.dtype} of shape {tuple(t.shape)}"
                )
            _check_finite(t, f"state: answers frozen {part}")
        if c and bool((frozen[1] <= 0).any()):
            raise ValueRangeError(
                f"state: answers frozen noises expected values > 0, got {float(frozen[1].min()):g}"
            )
    out = dict(state)  # tensors copied: the model restored from it never holds the caller's
    rater_keys = ("rater_noise", "rater_offset", "rater_scale", "rater_cnoise")
    for key in ("rating_raters", "labels", "comp_raters", *rater_keys):
        out[key] = _cpu_copy(state[key])
    for key in ("comp_a", "comp_b"):
        if state[key] is not None:
            out[key] = {k: _cpu_copy(v) for k, v in state[key].items()}
    if frozen is not None:
        out["frozen"] = [_cpu_copy(t) for t in frozen]
    return out
