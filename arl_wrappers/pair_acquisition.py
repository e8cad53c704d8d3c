"""Acquisition functions for comparison queries: which two episodes to show a person.

A pair acquisition scores P candidate pairs (indices into the candidates) at once and
says whether the best pair is worth asking about; docs/comparisons.md has the maths.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from arl_wrappers._state import check_state_keys, load_torch_generator, torch_generator_state
from arl_wrappers._validation import check_int, check_positive
from arl_wrappers.acquisition import (
    PolicyUpdateLike,
    _check_model,
    _check_seed,
    _checked_policy_update,
    build_named,
    policy_divergence,
)
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.laplace import probit_terms
from arl_wrappers.policy_search.reps_update import REPSUpdate

if TYPE_CHECKING:
    from arl_wrappers.reward_model import GPRewardModel

__all__ = [
    "PairAcquisition",
    "PairEPD",
    "PairInfoGain",
    "PairVariance",
    "RandomPairs",
    "candidate_pairs",
    "make_pair_acquisition",
]


def candidate_pairs(n: int, max_pairs: int = 2000, seed: int | None = 0) -> torch.Tensor:
    """``(P, 2)`` index pairs i < j among n candidates: all of them when there are at
    most ``max_pairs``, else ``max_pairs`` distinct pairs drawn uniformly (seeded).

    Raises:
        ValueRangeError: naming the argument: ``n`` not an int >= 0, ``max_pairs``
            not an int >= 1, ``seed`` neither None nor an int >= 0.
    """
    n = check_int(n, "n", minimum=0, error=ValueRangeError)
    max_pairs = check_int(max_pairs, "max_pairs", minimum=1, error=ValueRangeError)
    check_int(seed, "seed", minimum=0, optional=True, error=ValueRangeError)
    if n < 2:
        return torch.empty(0, 2, dtype=torch.long)
    total = n * (n - 1) // 2
    if total <= max_pairs:
        i, j = torch.triu_indices(n, n, offset=1)
        return torch.stack([i, j], 1)
    rng = np.random.default_rng(seed)
    chosen: set[tuple[int, int]] = set()
    while len(chosen) < max_pairs:  # rejection: at most half of all pairs are wanted
        i, j = rng.integers(n, size=(2, 2 * (max_pairs - len(chosen))))
        for a, b in zip(i.tolist(), j.tolist(), strict=True):
            if a != b and len(chosen) < max_pairs:
                chosen.add((min(a, b), max(a, b)))
    return torch.as_tensor(sorted(chosen), dtype=torch.long)


class _Moments:
    """Posterior of the differences h = f(a) − f(b) of candidate pairs (rating units)."""

    def __init__(self, model: GPRewardModel, candidates: Any, samples: Any | None) -> None:
        if samples is None:
            self.post = model.posterior(candidates)
            self.n_s, self.offset = len(candidates), 0
        else:
            self.post = model.posterior(model.concat_inputs(samples, candidates))
            self.n_s, self.offset = len(samples), len(samples)
        self.noise = 2.0 * model.comparison_noise  # the probit's variance, rating units²

    def of(self, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and latent variance of h for ``pairs`` ``(P, 2)``: two ``(P,)``."""
        post = self.post
        a = pairs[:, 0].to(post.mean.device) + self.offset
        b = pairs[:, 1].to(post.mean.device) + self.offset
        mean = post.mean[a] - post.mean[b]
        var = post.variance[a] + post.variance[b] - 2.0 * post.covariance_pairs(a, b)
        return mean, var.clamp_min(0.0)


def _check_pairs(pairs: Any, n: int) -> torch.Tensor:
    p = torch.as_tensor(pairs)
    if p.ndim != 2 or p.shape[1] != 2 or p.is_floating_point():
        raise ShapeError(f"pairs: expected a (P, 2) integer array, got shape {tuple(p.shape)}")
    p = p.to(torch.long)
    if p.numel() and (int(p.min()) < 0 or int(p.max()) >= n):
        raise ShapeError(f"pairs: indices must lie in [0, {n}), got {int(p.min())}..{int(p.max())}")
    if bool((p[:, 0] == p[:, 1]).any()):
        raise ShapeError("pairs: a pair compares two different candidates")
    return p


class PairAcquisition:
    """Base class of comparison-query acquisitions (the learner's interface).

    ``score(model, candidates, pairs, policy_update=None, samples=None) -> (P,)`` and
    ``wants_query(score, model, outcome_a, outcome_b) -> bool``. The default query
    rule is the comparison form of the paper's noise threshold: ask only when
    σ_h/√(2β_c) > λ with σ_h² = Var(f_a − f_b) + 2β_c (the std of a comparison's
    latent judgement over its noise), so a pair the model already tells apart is
    not shown. ``resume_state()`` / ``load_resume_state(state)`` carry the running state (random
    generators) that the learner's progress record keeps, as for
    :class:`~arl_wrappers.acquisition.Acquisition` (default: none).
    """

    uses_policy_update = False

    def __init__(self, threshold: float | None = 1.1) -> None:
        self.threshold = None if threshold is None else check_positive(threshold, "threshold")

    def score(
        self,
        model: GPRewardModel,
        candidates: Any,
        pairs: Any,
        policy_update: PolicyUpdateLike | None = None,
        samples: Any | None = None,
    ) -> torch.Tensor:
        """Scores ``(P,)`` of ``pairs`` (indices into ``candidates``); higher is better.

        Raises:
            ConfigurationError: (naming ``model``) not a reward model.
        """
        _check_model(model)
        candidates = model.as_outcomes(candidates, "candidates")
        pairs = _check_pairs(pairs, len(candidates))
        moments = _Moments(model, candidates, None)
        mean, var = moments.of(pairs)
        return self._score(mean, var, moments.noise)

    def _score(self, mean: torch.Tensor, var: torch.Tensor, noise: float) -> torch.Tensor:
        raise NotImplementedError

    def noise_ratio(self, model: GPRewardModel, outcome_a: Any, outcome_b: Any) -> float:
        """σ_h / √(2β_c) of one pair (≥ 1)."""
        a = model.as_outcomes(outcome_a, "outcome_a")
        b = model.as_outcomes(outcome_b, "outcome_b")
        _, var, noise = model.difference_moments(a, b)
        return math.sqrt((float(var[0]) + 2.0 * noise) / (2.0 * noise))

    def wants_query(
        self, score: float, model: GPRewardModel, outcome_a: Any, outcome_b: Any
    ) -> bool:
        """Whether to show the nominated pair."""
        if self.threshold is None:
            return True
        return self.noise_ratio(model, outcome_a, outcome_b) > self.threshold

    def after_query(self, model: GPRewardModel) -> None:  # noqa: B027 - optional hook
        """Called after a comparison was added to ``model``."""

    def resume_state(self) -> dict[str, np.ndarray]:
        """The running state a resumed run needs to go on as this one: names
        (identifiers, or identifiers joined by ``/``) to numeric arrays, read without
        drawing. The learner keeps it in the store's progress record (under
        ``pair_acquisition/``). Default: ``{}``, nothing."""
        return {}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:  # noqa: B027 - optional hook
        """Restore a :meth:`resume_state` of a pair acquisition like this one (checked first:
        a refused state changes nothing). Default: nothing to do.

        Raises:
            ValueRangeError: (naming ``state``) keys or values that do not fit.
        """


class PairVariance(PairAcquisition):
    """The largest latent variance of the predicted difference, Var(f_a − f_b)."""

    def _score(self, mean: torch.Tensor, var: torch.Tensor, noise: float) -> torch.Tensor:
        return var

    def __repr__(self) -> str:
        return f"PairVariance(threshold={self.threshold})"


class RandomPairs(PairAcquisition):
    """Uniformly random pairs (the usual baseline), with the same query rule."""

    def __init__(self, threshold: float | None = 1.1, seed: int | None = None) -> None:
        super().__init__(threshold)
        seed = _check_seed(seed)
        self._gen = torch.Generator()
        self._gen.manual_seed(0 if seed is None else seed)
        self.seed = seed

    def _score(self, mean: torch.Tensor, var: torch.Tensor, noise: float) -> torch.Tensor:
        return torch.rand(len(mean), generator=self._gen, dtype=mean.dtype).to(mean.device)

    def resume_state(self) -> dict[str, np.ndarray]:
        """``{"gen": (n,) uint8}``: the generator's state."""
        return {"gen": torch_generator_state(self._gen)}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        check_state_keys(state, ["gen"])
        load_torch_generator(self._gen, state["gen"], "state['gen']")

    def __repr__(self) -> str:
        return f"RandomPairs(threshold={self.threshold}, seed={self.seed})"


_GH = np.polynomial.hermite_e.hermegauss(64)


def _entropy(p: torch.Tensor) -> torch.Tensor:
    q = p.clamp(1e-300, 1.0)
    r = (1.0 - p).clamp(1e-300, 1.0)
    return -(p * q.log() + (1.0 - p) * r.log())


def _answer_entropy(z: torch.Tensor) -> torch.Tensor:
    """H(Φ(z)) in nats, accurate in the tails (through Φ(−|z|); H is even in z)."""
    p = torch.special.ndtr(-z.abs()).clamp_min(1e-300)
    return -(p * p.log() + (1.0 - p) * torch.log1p(-p))


class PairInfoGain(PairAcquisition):
    """Expected information gain of the answer about f (mutual information, as APReL).

    I = H(Φ(μ_h/√(2β_c + v))) − E_h H(Φ(h/√(2β_c))) with h ~ N(μ_h, v), nats. The
    expectation by 64-point Gauss–Hermite over whichever factor is narrower: h's
    normal when √v ≤ √(2β_c), else the answer's entropy, a bump of width √(2β_c)
    at h = 0 (nodes spread over h's normal step over it when v is large).
    """

    def _score(self, mean: torch.Tensor, var: torch.Tensor, noise: float) -> torch.Tensor:
        kw = {"dtype": mean.dtype, "device": mean.device}
        x = torch.as_tensor(_GH[0], **kw)
        w = torch.as_tensor(_GH[1] / _GH[1].sum(), **kw)
        c = math.sqrt(noise)
        sd = var.sqrt()
        marginal = torch.special.ndtr(mean / (noise + var).sqrt())
        h = mean[:, None] + sd[:, None] * x[None, :]
        over_h = _answer_entropy(h / c) @ w
        # ∫ N(cz; μ, v) H(Φ(z)) c dz = E_{z~N(0,1)}[H(Φ(z)) (c/√v) e^{z²/2 − (cz − μ)²/(2v)}]
        v = var.clamp_min(1e-300)[:, None]
        log_ratio = 0.5 * x[None, :] ** 2 - (c * x[None, :] - mean[:, None]) ** 2 / (2.0 * v)
        ratio = torch.exp(log_ratio + math.log(c) - 0.5 * v.log())
        over_bump = (_answer_entropy(x)[None, :] * ratio) @ w
        cond = torch.where(sd <= c, over_h, over_bump)
        return (_entropy(marginal) - cond).clamp_min(0.0)

    def __repr__(self) -> str:
        return f"PairInfoGain(threshold={self.threshold})"


class PairEPD(PairAcquisition):
    """Expected policy divergence of a comparison query, batched over pairs.

    EPD(a, b) = Σ_answer P(answer) KL(γ*(answer) ‖ γ̃): each answer (a ≻ b with
    probability Φ(z), b ≻ a with Φ(−z), z = μ_h/√(2β_c + v)) is one fantasy, its site
    matched to the answer's moments; it moves E[h] by Δ = ±v φ(z)/(Φ(±z)√(2β_c + v))
    and every policy sample's mean by Cov(f_s, h)/v · Δ — one rank-one update per
    answer, so all pairs go through one batched policy-update call per chunk, as in
    :class:`~arl_wrappers.acquisition.EPD`. Queries when EPD ≥ κ.

    Args:
        kappa: κ (nats).
        epsilon: ε of the default policy update
            (:class:`~arl_wrappers.policy_search.REPSUpdate`).
        max_elements: bound on one block of fantasised means (2 × pairs × samples).
    """

    uses_policy_update = True

    def __init__(self, kappa: float = 0.02, epsilon: float = 0.5, max_elements: int = 2**24):
        super().__init__(None)
        self.kappa = check_positive(kappa, "kappa", strict=False)
        self.max_elements = check_int(max_elements, "max_elements", error=ConfigurationError)
        self.default_update = REPSUpdate(epsilon)

    def score(
        self,
        model: GPRewardModel,
        candidates: Any,
        pairs: Any,
        policy_update: PolicyUpdateLike | None = None,
        samples: Any | None = None,
    ) -> torch.Tensor:
        """EPD of every pair, ``(P,)`` nats (≥ 0); ``samples`` as in EPD (default: the
        candidates).

        Raises:
            ConfigurationError: (naming ``model``/``policy_update``) not a reward model;
                an update that is neither None, a PolicyUpdate nor a callable.
        """
        _check_model(model)
        if policy_update is not None:
            _checked_policy_update(policy_update, self.default_update)
        candidates = model.as_outcomes(candidates, "candidates")
        pairs = _check_pairs(pairs, len(candidates))
        if samples is not None:
            samples = model.as_outcomes(samples, "samples")
        update = policy_update if policy_update is not None else self.default_update
        divergence = policy_divergence(update)
        mom = _Moments(model, candidates, samples)
        post, n_s, off = mom.post, mom.n_s, mom.offset
        mu_s = post.mean[:n_s]
        mean, var = mom.of(pairs)
        s = (mom.noise + var).sqrt()
        z = mean / s
        ones = torch.ones_like(z)
        _, up, _ = probit_terms(z, ones)  # φ(z)/Φ(z)
        _, down, _ = probit_terms(z, torch.zeros_like(z))  # −φ(z)/Φ(−z)
        steps_all = torch.stack([var * up / s, var * down / s])  # (2, P)
        probs = torch.stack([torch.special.ndtr(z), torch.special.ndtr(-z)])
        n_p = len(pairs)
        scores = torch.zeros(n_p, dtype=mu_s.dtype, device=mu_s.device)
        chunk = max(1, self.max_elements // max(1, 2 * n_s))
        dev = mu_s.device
        for start in range(0, n_p, chunk):
            idx = torch.arange(start, min(start + chunk, n_p), device=dev)
            a = pairs[idx.cpu(), 0].to(dev) + off
            b = pairs[idx.cpu(), 1].to(dev) + off
            direction = post.covariance(slice(0, n_s), rows=a) - post.covariance(
                slice(0, n_s), rows=b
            )  # (J, N_s): Cov(h_j, f_s)
            v = var[idx]
            gain = torch.where(v[:, None] > 0, direction / v.clamp_min(1e-300)[:, None], 0.0)
            kl = divergence(mu_s, gain, steps_all[:, idx])
            if not isinstance(kl, torch.Tensor) or tuple(kl.shape) != (2, len(idx)):
                got = tuple(kl.shape) if isinstance(kl, torch.Tensor) else type(kl)
                raise ShapeError(
                    f"policy_update.rank_one_kl: expected shape {(2, len(idx))}, got {got}"
                )
            scores[idx] = (probs[:, idx] * kl.clamp_min(0.0)).sum(0)
        return scores

    def wants_query(
        self, score: float, model: GPRewardModel, outcome_a: Any, outcome_b: Any
    ) -> bool:
        """EPD ≥ κ."""
        return score >= self.kappa

    def __repr__(self) -> str:
        return f"PairEPD(kappa={self.kappa})"


def make_pair_acquisition(spec: str | PairAcquisition, **kwargs: Any) -> PairAcquisition:
    """A pair acquisition from a name (``"epd"``, ``"variance"``, ``"infogain"``,
    ``"random"``) and its keyword arguments, or ``spec`` itself."""
    table: dict[str, type] = {
        "epd": PairEPD,
        "variance": PairVariance,
        "infogain": PairInfoGain,
        "random": RandomPairs,
    }
    return build_named(spec, table, PairAcquisition, "pair_acquisition", **kwargs)
