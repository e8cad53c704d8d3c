"""Acquisition functions over a finite set of candidate outcomes (paper Sections 3-5.4).

An acquisition function is a small class with

- ``score(model, candidates, policy_update=None, samples=None) -> (N,)``: one score per
  candidate outcome, all candidates at once;
- ``wants_query(score, model, outcome) -> bool``: whether the learner should ask the
  oracle about the nominee (the argmax of the scores);
- ``after_query(model)``: called after a rating was added to the model (GP-Hedge
  updates its gains there; a no-op otherwise);
- ``resume_state() -> dict[str, np.ndarray]`` and ``load_resume_state(state)``: the running state
  (random generators, GP-Hedge's gains) that the learner's progress record keeps, so
  that a resumed run asks the questions the run that never stopped would have asked
  (default: none, ``{}`` and a no-op).

The classic functions (PI, EI, GP-UCB, LCB, GP-Hedge, Random) use the paper's noise
threshold: query only if σ(o)/√β > λ, where σ²(o) = k(o,o) − kᵀK⁻¹k + β is the
predictive variance *of a rating* (it includes β, paper Section 2.1), so the ratio is
always ≥ 1. Their scores use the latent σ (β excluded), the usual convention for PI/EI.
EPD (Section 4) scores the expected KL divergence between the policy update with and
without a fantasised rating and queries when EPD ≥ κ.

Why PI/EI/UCB are written out instead of taken from BoTorch: BoTorch's analytic
acquisitions need a BoTorch ``Model`` posterior; the reward model here is scored on a
fixed candidate set with its own cached factors, and the closed forms are three lines
each (``tests/test_acquisition.py`` checks them against SciPy). EPD is written by hand
because no library computes it: it is the paper's contribution (see :class:`EPD`).
"""

from __future__ import annotations

import inspect
import math
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from arl_wrappers import _parallel
from arl_wrappers._state import (
    check_state_keys,
    load_all_or_nothing,
    load_nested,
    load_numpy_rng,
    load_torch_generator,
    nested_state,
    numpy_rng_state,
    torch_generator_state,
)
from arl_wrappers._validation import (
    MAX_SEED,
    check_flag,
    check_int,
    check_positive,
    check_probability,
)
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.rank_one import RankOneSolver
from arl_wrappers.policy_search.reps_update import REPSUpdate
from arl_wrappers.policy_search.update import PolicyUpdate, PolicyUpdateLike, as_policy_update

if TYPE_CHECKING:
    from arl_wrappers.reward_model import GPPosterior, GPRewardModel

__all__ = [
    "EI",
    "EPD",
    "LCB",
    "PI",
    "UCB",
    "Acquisition",
    "Hedge",
    "PolicyUpdate",
    "PolicyUpdateLike",
    "REPSPolicyUpdate",
    "Random",
    "gp_ucb_beta",
]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
#: CPU, fused REPS path: most elements of one chunk's gain rows (16 MiB of float64)
_GAIN_ELEMENTS = 2**21
#: CPU, fused REPS path with worker threads: chunks per worker (for balance), and the
#: fewest candidates per chunk (the covariance's matrix product stays efficient)
_CHUNKS_PER_WORKER = 2
_MIN_CHUNK_COLUMNS = 64
#: CPU, fused REPS path, candidates = samples: the numbers of candidates whose whole
#: gain matrix is formed from symmetric panels (:func:`_panel_gains`; beyond the upper
#: end it would not stay small, below the lower the saving is lost in overheads), and
#: the panels it is formed in
_PANEL_RANGE = (512, 2048)
_PANELS = 8


def _normal_pdf(z: torch.Tensor) -> torch.Tensor:
    return torch.exp(-0.5 * z * z) * _INV_SQRT_2PI


def _check_model(model: Any) -> None:
    """Refuse a ``model`` that is not a reward model (``score`` reads its posterior).

    Raises:
        ConfigurationError: (naming ``model``) not a
            :class:`~arl_wrappers.reward_model.GPRewardModel` (or a subclass such as
            the step reward model).
    """
    from arl_wrappers.reward_model import GPRewardModel

    if not isinstance(model, GPRewardModel):
        raise ConfigurationError(f"model: expected a GPRewardModel, got {type(model).__name__}")


def _check_seed(seed: Any) -> int | None:
    """An acquisition's ``seed``: None or an int in [0, MAX_SEED] (NumPy ints pass)."""
    return check_int(seed, "seed", 0, MAX_SEED, optional=True)


def _checked_policy_update(policy_update: Any, default: PolicyUpdate) -> PolicyUpdate:
    """``policy_update`` (``default`` for None) as a :class:`PolicyUpdate`.

    Raises:
        ConfigurationError: (naming ``policy_update``) neither None, a
            :class:`PolicyUpdate` nor a callable.
    """
    if policy_update is None:
        return default
    if not isinstance(policy_update, PolicyUpdate) and not callable(policy_update):
        raise ConfigurationError(
            "policy_update: expected None, a PolicyUpdate or a callable rewards (B, N) "
            f"-> weights (B, N), got {policy_update!r}"
        )
    return as_policy_update(policy_update)


def _refuse_nan_divergence(update: PolicyUpdate, mean: torch.Tensor, kl: torch.Tensor) -> None:
    """Refuse NaN divergences of a policy update (the generic path's output check).

    The generic divergence is NaN where the update's weights are NaN or negative (their
    log is NaN); only then is the update called once more, on the base rewards
    ``mean`` ``(N,)``, to say which.

    Raises:
        ValueRangeError: (naming ``policy_update``) ``kl`` has NaN entries.
    """
    if not bool(torch.isnan(kl).any()):
        return
    why = "its weights must be finite and >= 0 (exact zeros: give log_weights)"
    try:
        w = update(mean[None, :])
    except Exception:  # the call itself failing is not what is reported here
        w = None
    if isinstance(w, torch.Tensor) and w.numel() > 0 and not w.is_complex():
        w = w.detach().to(torch.float64)
        if bool(torch.isnan(w).any()):
            why = "expected finite weights, got NaN weights"
        elif bool((w < 0).any()):
            why = f"expected weights >= 0, got {float(w.min()):g}"
    raise ValueRangeError(f"policy_update: gave NaN divergences; {why}")


#: The episodic REPS policy update, γ ∝ exp(R/η*) with KL(γ‖uniform) = ε, for any N
#: (paper Table 1, no baseline): :class:`~arl_wrappers.policy_search.REPSUpdate` under
#: the name this module has always exported (``REPSPolicyUpdate(epsilon)`` is
#: ``REPSUpdate(epsilon)``, ε = 0.5 by default). The adapters use it as the surrogate
#: of how the agent's update would move, and EPD uses it when given no ``policy_update``.
REPSPolicyUpdate = REPSUpdate


class Acquisition:
    """Base class: the interface the learner calls (see the module docstring)."""

    #: True for acquisitions whose score depends on the policy update (EPD).
    uses_policy_update = False

    def score(
        self,
        model: GPRewardModel,
        candidates: torch.Tensor,
        policy_update: PolicyUpdateLike | None = None,
        samples: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Scores of ``candidates`` ``(N, d)`` → ``(N,)`` float64 (higher is better)."""
        raise NotImplementedError

    def wants_query(self, score: float, model: GPRewardModel, outcome: torch.Tensor) -> bool:
        """Whether to ask the oracle about the nominee ``outcome`` ``(d,)``."""
        raise NotImplementedError

    def after_query(self, model: GPRewardModel) -> None:  # noqa: B027 - optional hook
        """Called after a rating has been added to ``model``."""

    def resume_state(self) -> dict[str, np.ndarray]:
        """The running state a resumed run needs to go on as this one: names
        (identifiers, or identifiers joined by ``/`` for a nested part) to numeric
        arrays, read without drawing from a generator. The learner keeps it in the
        store's progress record (under ``acquisition/``). Default: ``{}``, nothing."""
        return {}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:  # noqa: B027 - optional hook
        """Restore a :meth:`resume_state` of an acquisition like this one (checked first:
        a refused state changes nothing of this object). Default: nothing to do.

        Raises:
            ValueRangeError: (naming ``state``) keys or values that do not fit.
        """


class _NoiseThresholded(Acquisition):
    """Classic acquisition with the paper's query rule σ(o)/√β > λ (σ includes β)."""

    def __init__(self, threshold: float | None) -> None:
        if threshold is not None:
            threshold = check_positive(threshold, "threshold")
        self.threshold = threshold

    def noise_ratio(self, model: GPRewardModel, outcome: torch.Tensor) -> float:
        """σ(o)/√β with σ the predictive std of a rating (β included), ≥ 1."""
        _, std = model.predict(model.as_outcomes(outcome, "outcome"), observation_noise=True)
        return float(std[0]) / math.sqrt(model.noise)

    def wants_query(self, score: float, model: GPRewardModel, outcome: torch.Tensor) -> bool:
        if self.threshold is None:
            return True
        return self.noise_ratio(model, outcome) > self.threshold


def _incumbent(model: GPRewardModel) -> float:
    """f(o*): the best posterior mean over rated outcomes (prior mean with none)."""
    if model.n_ratings == 0:
        return model.prior_mean
    return float(model.mean(model.train_outcomes).max())


_INCUMBENTS = ("mean", "rating")


def _best_rating(model: GPRewardModel) -> float:
    """f(o*) read literally: the best rating in D (prior mean with none), in the
    reference rater's units (several raters' offsets and scales taken out)."""
    if model.n_ratings == 0:
        return model.prior_mean
    return float(model.reference_ratings().max())


class PI(_NoiseThresholded):
    """Probability of improvement Φ((μ(o) − f(o*) − ξ)/σ(o)) (paper Section 5.4).

    Args:
        xi: ξ ≥ 0, the exploration margin, in units of the rating std the model
            standardises with (ξ = 0.01 as suggested by Hoffman et al.).
        threshold: λ of the query rule σ(o)/√β > λ; None queries whenever nominated.
        incumbent: f(o*) — ``"mean"``: the best posterior mean over the rated
            outcomes; ``"rating"``: the best rating in D (the paper's wording, "o* is
            the best sample in the training set"). docs/algorithms.md §4.1.
        observation_noise: σ(o) is the predictive std of a rating (β included, as
            the paper's σ) instead of the latent std.
    """

    def __init__(
        self,
        xi: float = 0.01,
        threshold: float | None = 1.1,
        incumbent: str = "mean",
        observation_noise: bool = False,
    ) -> None:
        super().__init__(threshold)
        self.xi = check_positive(xi, "xi", strict=False)
        if incumbent not in _INCUMBENTS:
            raise ConfigurationError(f"incumbent: expected one of {_INCUMBENTS}, got {incumbent!r}")
        if not isinstance(observation_noise, bool):
            raise ConfigurationError(
                f"observation_noise: expected a bool, got {observation_noise!r}"
            )
        self.incumbent = incumbent
        self.observation_noise = observation_noise

    def _z(self, model: GPRewardModel, candidates: torch.Tensor) -> tuple[torch.Tensor, ...]:
        mean, std = model.predict(
            model.as_outcomes(candidates, "candidates"), observation_noise=self.observation_noise
        )
        best = _incumbent(model) if self.incumbent == "mean" else _best_rating(model)
        improvement = mean - best - self.xi * model.rating_scale
        std = std.clamp_min(1e-12)
        return improvement, std, improvement / std

    def _options(self) -> str:
        extra = "" if self.incumbent == "mean" else f", incumbent={self.incumbent!r}"
        extra += ", observation_noise=True" if self.observation_noise else ""
        return f"xi={self.xi}, threshold={self.threshold}{extra}"

    def score(self, model, candidates, policy_update=None, samples=None) -> torch.Tensor:
        _check_model(model)
        _, _, z = self._z(model, candidates)
        return torch.special.log_ndtr(z).exp()  # accurate far in the lower tail

    def __repr__(self) -> str:
        return f"PI({self._options()})"


class EI(PI):
    """Expected improvement (μ − f* − ξ)Φ(M) + σ φ(M), M = (μ − f* − ξ)/σ (Section 5.4).

    Args: as :class:`PI`.
    """

    def score(self, model, candidates, policy_update=None, samples=None) -> torch.Tensor:
        _check_model(model)
        improvement, std, z = self._z(model, candidates)
        return improvement * torch.special.log_ndtr(z).exp() + std * _normal_pdf(z)

    def __repr__(self) -> str:
        return f"EI({self._options()})"


def gp_ucb_beta(n: int, dim: int, delta: float) -> float:
    """γ_n = 2 log(n^{d/2+2} π² / (3δ)), the GP-UCB schedule as the paper writes it.

    Args:
        n: the sample index t ≥ 1 (ratings so far + 1).
        dim: d, the outcome dimension.
        delta: δ ∈ (0, 1).
    """
    return 2.0 * ((dim / 2.0 + 2.0) * math.log(n) + math.log(math.pi**2 / (3.0 * delta)))


class UCB(_NoiseThresholded):
    """GP-UCB μ(o) + √(v γ_n) σ(o), γ_n per :func:`gp_ucb_beta` (Srinivas et al.).

    Args:
        delta: δ ∈ (0, 1) of the schedule.
        threshold: λ of the query rule.
        v: the scale v of γ_n (1 in the paper; Srinivas et al.'s experiments use 0.2).
    """

    sign = 1.0

    def __init__(self, delta: float = 0.1, threshold: float | None = 1.1, v: float = 1.0) -> None:
        super().__init__(threshold)
        self.delta = check_probability(delta, "delta")
        self.v = check_positive(v, "v")

    def kappa(self, model: GPRewardModel) -> float:
        """√(v γ_n) for the model's current number of ratings."""
        return math.sqrt(self.v * gp_ucb_beta(model.n_ratings + 1, model.outcome_dim, self.delta))

    def score(self, model, candidates, policy_update=None, samples=None) -> torch.Tensor:
        _check_model(model)
        mean, std = model.predict(model.as_outcomes(candidates, "candidates"))
        return mean + self.sign * self.kappa(model) * std

    def __repr__(self) -> str:
        return f"{type(self).__name__}(delta={self.delta}, threshold={self.threshold}, v={self.v})"


class LCB(UCB):
    """Lower confidence bound μ(o) − √(v γ_n) σ(o): a pessimistic, conservative score."""

    sign = -1.0


class Random(_NoiseThresholded):
    """Uniformly random scores (a baseline); same query rule as the classic functions.

    Args:
        threshold: λ of the query rule (None: always query the nominee).
        seed: seed of the generator.
    """

    def __init__(self, threshold: float | None = 1.1, seed: int | None = None) -> None:
        super().__init__(threshold)
        seed = _check_seed(seed)
        self._gen = torch.Generator().manual_seed(0 if seed is None else seed)

    def score(self, model, candidates, policy_update=None, samples=None) -> torch.Tensor:
        _check_model(model)
        n = len(model.as_outcomes(candidates, "candidates"))
        return torch.rand(n, generator=self._gen, dtype=torch.float64)

    def resume_state(self) -> dict[str, np.ndarray]:
        """``{"gen": (n,) uint8}``: the generator's state."""
        return {"gen": torch_generator_state(self._gen)}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        check_state_keys(state, ["gen"])
        load_torch_generator(self._gen, state["gen"], "state['gen']")

    def __repr__(self) -> str:
        return f"Random(threshold={self.threshold})"


class Hedge(_NoiseThresholded):
    """GP-Hedge (Hoffman et al. 2011): a softmax portfolio over acquisition functions.

    Each member nominates its argmax; member j is picked with probability
    ``exp(η g_j) / Σ exp(η g_i)``; after each query the gains grow by the updated
    posterior mean at the members' nominees (in units of the rating std, so η ≈ 1
    is meaningful). ``score`` returns the picked member's scores.

    Args:
        portfolio: the member acquisitions (default PI, EI, UCB): objects, names, or
            ``(name, keyword arguments)`` pairs for :func:`make_acquisition`.
        eta: η > 0, the softmax temperature.
        threshold: λ of the query rule.
        seed: seed of the member draws (None: 0, as for :class:`Random` and EPD's
            ``"mc"`` draws, so that a run repeats).
        update: whose gain grows after a query — ``"all"``: every member's, by the
            mean at its own nominee (Hoffman et al.'s GP-Hedge); ``"selected"``: only
            the picked member's (the paper's Section 5.4: g^j += μ(o^j), the others
            unchanged). The gains are μ / s_y, not centred on the mean rating, as in
            both sources: with ``"all"`` an offset of the ratings shifts every gain
            alike and the softmax ignores it; with ``"selected"`` it does not (ratings
            of one sign lock the first member picked in when positive, rotate the
            members when negative).
    """

    def __init__(
        self,
        portfolio: Sequence[Any] | None = None,
        eta: float = 1.0,
        threshold: float | None = 1.1,
        seed: int | None = None,
        update: str = "all",
    ) -> None:
        super().__init__(threshold)
        if update not in ("all", "selected"):
            raise ConfigurationError(f"update: expected 'all' or 'selected', got {update!r}")
        self.update = update
        members = _portfolio(portfolio) if portfolio is not None else [PI(), EI(), UCB()]
        self.portfolio = members
        self.eta = check_positive(eta, "eta")
        self.gains = np.zeros(len(members))
        seed = _check_seed(seed)
        self._rng = np.random.default_rng(0 if seed is None else seed)
        self._nominees: torch.Tensor | None = None
        self.last_choice: int | None = None

    def probabilities(self) -> np.ndarray:
        """``(J,)`` current softmax probabilities of the members."""
        z = self.eta * (self.gains - self.gains.max())
        p = np.exp(z)
        return p / p.sum()

    def score(self, model, candidates, policy_update=None, samples=None) -> torch.Tensor:
        _check_model(model)
        candidates = model.as_outcomes(candidates, "candidates")
        all_scores = [m.score(model, candidates) for m in self.portfolio]
        best = torch.tensor([int(s.argmax()) for s in all_scores])
        self._nominees = candidates[best]
        self.last_choice = int(self._rng.choice(len(self.portfolio), p=self.probabilities()))
        return all_scores[self.last_choice]

    def after_query(self, model: GPRewardModel) -> None:
        if self._nominees is None:
            return
        gain = (model.mean(self._nominees) / model.rating_scale).numpy()
        if self.update == "selected":
            picked = np.zeros_like(gain)
            picked[self.last_choice] = gain[self.last_choice]
            gain = picked
        self.gains = self.gains + gain
        self._nominees = None

    def resume_state(self) -> dict[str, np.ndarray]:
        """``gains`` ``(J,)``, ``rng`` (the member draws' generator, ``(n,)`` uint8)
        and each member's own state under ``member<j>/``."""
        out = {"gains": self.gains.copy(), "rng": numpy_rng_state(self._rng)}
        for j, member in enumerate(self.portfolio):
            out.update(nested_state(member, f"member{j}"))
        return out

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        load_all_or_nothing(self, state)

    def _load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        gains = np.asarray(state["gains"])
        if (
            gains.shape != self.gains.shape
            or gains.dtype.kind not in "iuf"
            or not np.isfinite(gains).all()
        ):
            raise ValueRangeError(
                f"state['gains']: expected {self.gains.shape} finite numbers, got "
                f"{gains.dtype} {gains.shape}"
            )
        load_numpy_rng(self._rng, state["rng"], "state['rng']")
        self.gains = gains.astype(np.float64)
        for j, member in enumerate(self.portfolio):
            load_nested(member, state, f"member{j}", "state")
        self._nominees = None  # nominees of a scoring before this state: not its gains'

    def __repr__(self) -> str:
        extra = "" if self.update == "all" else f", update={self.update!r}"
        return (
            f"Hedge(portfolio={self.portfolio}, eta={self.eta}, threshold={self.threshold}{extra})"
        )


_STRATEGIES = ("sigma", "ucb", "lcb", "mc")


class EPD(Acquisition):
    """Expected policy divergence (paper Section 4, Eqs. 3, 4 and 6), batched.

    EPD(o_j) = E_{R ~ p(R|o_j, D)} KL(γ*(j, R) ‖ γ̃): γ̃ are the policy-update weights
    of the N policy samples under the current posterior mean, γ*(j, R) the weights
    after a fantasised rating R at candidate j (hyper-parameters fixed). Computed for
    all candidates at once (docs/algorithms.md §9.4): with C the latent posterior covariance
    between samples and candidates, a fantasy R = μ_j + s changes the sample means to
    μ + s·G[:, j] with G[i, j] = C_ij / (C_jj + β) (exact rank-one update); all P·N
    fantasised mean vectors are weighed in one batched call per chunk of candidate
    columns (memory bounded by ``max_elements``), and the KL is taken in weight space
    (Eq. 6). For episodic REPS (a
    :class:`~arl_wrappers.policy_search.reps_update.REPSUpdate` without context features
    that keeps its own ``rank_one_kl``) the update's fused solver is used directly
    (:class:`~arl_wrappers.policy_search.rank_one.RankOneSolver`: the base row solved once,
    then one exponential pass per fantasised row), and on CPU the chunks of candidates,
    their covariance rows included, are shared among ``torch.get_num_threads()`` worker
    threads of one torch thread each (:mod:`arl_wrappers._parallel`), while the calling
    thread runs its own part (the posterior, the row scalars) on one torch thread; the
    caller's thread count is restored on return. Otherwise the call
    is ``policy_update.rank_one_kl(mean, G_chunkᵀ, steps)``
    (:class:`~arl_wrappers.policy_search.update.PolicyUpdate`; a plain callable is
    wrapped, :func:`~arl_wrappers.policy_search.update.as_policy_update`), by default
    :func:`~arl_wrappers.policy_search.update.rank_one_kl` through its ``log_weights``
    (or weights).

    Args:
        kappa: κ, query when EPD ≥ κ (Eq. 4).
        strategy: how E_R is approximated — ``"sigma"``: sigma points μ ± σ (the mean
            point dropped: it does not move the weights); ``"ucb"``: μ + σ; ``"lcb"``:
            μ − σ; ``"mc"``: ``n_samples`` draws R ~ N(μ, σ²). σ is the predictive std
            of a rating (β included), as in the paper.
        remove_human_noise: use σ − √β instead of σ (Section 4.1), clamped at ≥ 0
            (for ``"mc"``: draws with the latent std).
        n_samples: draws for ``"mc"``.
        epsilon: ε of the default policy update
            (:class:`~arl_wrappers.policy_search.REPSUpdate`) used when ``score`` gets no
            ``policy_update``.
        max_elements: bound on the elements of one fantasised-means block
            (P × chunk × N float64); the candidate columns are processed in chunks
            (on CPU with the fused REPS solver also of at most ``_GAIN_ELEMENTS`` gain
            elements, one chunk per worker thread at a time).
        seed: seed of the ``"mc"`` draws (common random numbers for all candidates).
        fresh_draws: ``"mc"`` draws new R offsets on every call (the paper's Monte
            Carlo: a generator seeded once with ``seed``) instead of the same
            ``n_samples`` draws on every call.
    """

    uses_policy_update = True

    def __init__(
        self,
        kappa: float = 0.02,
        strategy: str = "sigma",
        remove_human_noise: bool = False,
        n_samples: int = 10,
        epsilon: float = 0.5,
        max_elements: int = 2**24,
        seed: int | None = 0,
        fresh_draws: bool = False,
    ) -> None:
        self.kappa = check_positive(kappa, "kappa", strict=False)
        if strategy not in _STRATEGIES:
            raise ConfigurationError(f"strategy: expected one of {_STRATEGIES}, got {strategy!r}")
        n_samples = check_int(n_samples, "n_samples")
        max_elements = check_int(max_elements, "max_elements")
        seed = _check_seed(seed)
        self.strategy = strategy
        self.remove_human_noise = check_flag(remove_human_noise, "remove_human_noise")
        self.n_samples = n_samples
        self.default_update = REPSUpdate(epsilon)
        self.max_elements = max_elements
        self.seed = seed
        if not isinstance(fresh_draws, bool):
            raise ConfigurationError(f"fresh_draws: expected a bool, got {fresh_draws!r}")
        self.fresh_draws = fresh_draws
        self._draws = torch.Generator().manual_seed(0 if seed is None else seed)

    def _unit_offsets(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """``(P,)`` offsets in units of the spread: ±1, +1, −1 or standard normal draws."""
        if self.strategy == "sigma":
            return torch.tensor([1.0, -1.0], dtype=dtype, device=device)
        if self.strategy == "ucb":
            return torch.tensor([1.0], dtype=dtype, device=device)
        if self.strategy == "lcb":
            return torch.tensor([-1.0], dtype=dtype, device=device)
        if self.fresh_draws:
            gen = self._draws
        else:
            gen = torch.Generator().manual_seed(0 if self.seed is None else int(self.seed))
        draws = torch.randn(self.n_samples, generator=gen, dtype=dtype)
        return draws.to(device)

    def resume_state(self) -> dict[str, np.ndarray]:
        """``{"draws": (n,) uint8}`` (the ``"mc"`` generator) where the draws go on
        from call to call (``fresh_draws``); else ``{}`` (re-seeded on every call)."""
        if self.strategy == "mc" and self.fresh_draws:
            return {"draws": torch_generator_state(self._draws)}
        return {}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        check_state_keys(state, self.resume_state())
        if "draws" in state:
            load_torch_generator(self._draws, state["draws"], "state['draws']")

    def _spread(self, latent_var: torch.Tensor, noise: float) -> torch.Tensor:
        """Per-candidate spread of the fantasised rating, ``(N_c,)``."""
        if self.strategy == "mc" and self.remove_human_noise:
            return latent_var.clamp_min(0.0).sqrt()
        sigma = (latent_var + noise).sqrt()
        if self.remove_human_noise:
            return (sigma - math.sqrt(noise)).clamp_min(0.0)
        return sigma

    def score(
        self,
        model: GPRewardModel,
        candidates: torch.Tensor,
        policy_update: PolicyUpdateLike | None = None,
        samples: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """EPD of every candidate, ``(N_c,)`` nats (≥ 0).

        Args:
            model: the current reward model.
            candidates: ``(N_c, d)`` outcomes that could be rated.
            policy_update: rewards ``(B, N_s)`` → weights ``(B, N_s)`` of the policy
                samples; default :class:`~arl_wrappers.policy_search.REPSUpdate` with this EPD's ε.
            samples: ``(N_s, d)`` outcomes of the policy samples the update weighs;
                default: the candidates themselves.
        """
        _check_model(model)
        update = _checked_policy_update(policy_update, self.default_update)
        candidates = model.as_outcomes(candidates, "candidates")
        if samples is not None:
            samples = model.as_outcomes(samples, "samples")
        if _fused(update):
            # The worker threads do the parallel work; this thread's own operations (the
            # posterior, row scalars) run on one torch thread meanwhile: with a team of
            # OpenMP threads, each of its many small operations waits for every thread of
            # the team, which on a loaded machine costs more than the team saves.
            with _parallel.caller_on_one_thread(
                torch.device(model.device).type == "cpu"
            ) as threads:
                return self._score(model, candidates, update, samples, threads)
        return self._score(model, candidates, update, samples, None)

    def _score(
        self,
        model: GPRewardModel,
        candidates: torch.Tensor,
        update: PolicyUpdate,
        samples: torch.Tensor | None,
        threads: int | None,
    ) -> torch.Tensor:
        """:meth:`score` on checked inputs; ``threads``: the fused path's workers."""
        n_c = len(candidates)
        # (the fused path: the posterior's blocks on the workers, its factor in this
        # thread's kept buffer, valid for this call)
        scratch = None if threads is None else _parallel.thread_scratch()
        if samples is None:
            post = model.posterior(candidates, threads, scratch)
            n_s, offset = n_c, 0
        else:
            post = model.posterior(model.concat_inputs(samples, candidates), threads, scratch)
            n_s, offset = len(samples), len(samples)
        mu_s = post.mean[:n_s]
        dtype, device = mu_s.dtype, mu_s.device
        spread = self._spread(post.variance[offset:], post.noise)  # (N_c,)
        units = self._unit_offsets(dtype, device)  # (P,)
        p = units.shape[0]
        chunk = max(1, self.max_elements // max(1, p * n_s))
        scores = torch.empty(n_c, dtype=dtype, device=device)
        if _fused(update):
            self._score_fused(
                post, update, mu_s, n_s, offset, spread, units, chunk, scores, threads
            )
            return scores
        # one buffer for every chunk's gain rows (fresh pages for each would be faulted in)
        buf = torch.empty(min(chunk, n_c) * n_s, dtype=dtype, device=device)
        gains = _GainRows(post, n_s)
        for start in range(0, n_c, chunk):
            stop = min(start + chunk, n_c)
            gain = buf[: (stop - start) * n_s].view(stop - start, n_s)
            gains.rows(offset + start, offset + stop, gain)  # (J, N_s)
            shift = units[:, None] * spread[start:stop][None, :]  # (P, J)
            kl = update.rank_one_kl(mu_s, gain, shift)
            if not isinstance(kl, torch.Tensor) or tuple(kl.shape) != (p, stop - start):
                got = tuple(kl.shape) if isinstance(kl, torch.Tensor) else type(kl)
                raise ShapeError(
                    f"policy_update.rank_one_kl: expected shape {(p, stop - start)}, got {got}"
                )
            _refuse_nan_divergence(update, mu_s, kl)
            scores[start:stop] = kl.clamp_min(0.0).mean(0)
        return scores

    @staticmethod
    def _score_fused(
        post: GPPosterior,
        update: REPSUpdate,
        mean: torch.Tensor,
        n_s: int,
        offset: int,
        spread: torch.Tensor,
        units: torch.Tensor,
        chunk: int,
        scores: torch.Tensor,
        threads: int | None,
    ) -> None:
        """EPD through the fused REPS solver: ``scores`` ``(N_c,)`` filled in place.

        The chunks of candidates, each its gain rows (:class:`_GainRows`) and the one
        exponential pass over its fantasised rows (:meth:`RankOneSolver.sums`), are
        shared on CPU among the worker threads of :mod:`arl_wrappers._parallel` (one
        torch thread each), with chunks small enough to share (about
        ``_CHUNKS_PER_WORKER`` per worker) and gain blocks of at most
        ``_GAIN_ELEMENTS``; each worker keeps its gain buffer between calls. The base
        row's solve (``update.rank_one_solver(mean)``) is made on this thread while the
        workers form their first gain rows. Where the candidates are the samples and
        number ``_PANEL_RANGE`` (CPU), the whole gain matrix is formed first instead,
        from symmetric panels (:func:`_panel_gains`, the base row's solve beside them).
        The series solve of all rows (:meth:`RankOneSolver.finish`, row scalars) then
        runs once on this thread.
        """
        n_c = len(scores)
        p = units.shape[0]
        on_cpu = scores.device.type == "cpu"
        if on_cpu:
            chunk = min(chunk, max(1, _GAIN_ELEMENTS // n_s))
            workers = _parallel.n_workers(on_cpu, n_c, threads)
            if workers > 1:
                share = -(-n_c // (_CHUNKS_PER_WORKER * workers))
                chunk = min(chunk, max(_MIN_CHUNK_COLUMNS, share))
        n_chunks = -(-n_c // chunk)
        steps = units[:, None] * spread[None, :]  # (P, N_c)
        made: list[RankOneSolver] = []
        ready = threading.Event()
        sums: dict[str, torch.Tensor] = {}

        def make() -> None:  # on this thread, while the workers form gain rows
            try:
                made.append(update.rank_one_solver(mean))  # type: ignore[arg-type]
                if made[0].start is not None:
                    sums.update(made[0].new_sums(p, n_c))
            finally:
                ready.set()

        def solver() -> RankOneSolver:
            ready.wait()
            if not made:  # make() failed: its error is raised on the calling thread
                raise RuntimeError("EPD: the base row's REPS solve failed")
            return made[0]

        # The whole gain matrix at once from symmetric panels (half the covariance
        # products) where the candidates are the samples and it is small enough to hold.
        # (lazy state of the model, if any, is made here, by has_panels or _GainRows's
        # first covariance block, and not on several threads at once)
        lo, hi = _PANEL_RANGE
        whole = None
        if on_cpu and offset == 0 and lo <= n_c <= hi and post.has_panels():
            whole = _panel_gains(post, threads, make)
        gains = _GainRows(post, n_s) if whole is None else None

        def work(b: int, scratch: dict[str, Any]) -> None:
            start, stop = b * chunk, min((b + 1) * chunk, n_c)
            if whole is not None:
                gain = whole[start:stop]
            else:
                assert gains is not None
                dt, dev = scores.dtype, scores.device  # (kept by each worker between calls)
                buf = _parallel.scratch_tensor(scratch, "epd_gain", chunk * n_s, dt, dev)
                gain = buf[: (stop - start) * n_s].view(stop - start, n_s)
                gains.rows(offset + start, offset + stop, gain)  # (J, N_s)
            fused = solver()
            if fused.start is None:  # a base row without spread: the general solver
                kl = fused.kl(gain, steps[:, start:stop], 1)
                scores[start:stop] = kl.clamp_min(0.0).mean(0)
            else:
                fused.sums(gain, steps[:, start:stop], sums, start, scratch)

        def gains_of(j: torch.Tensor) -> torch.Tensor:
            rows = j + offset
            gain = post.covariance(slice(0, n_s), rows=rows)
            return gain.div_((post.variance[rows] + post.noise)[:, None])

        meanwhile = make if whole is None else None  # (else made beside the panels)
        _parallel.run_blocks(n_chunks, work, on_cpu, threads, meanwhile=meanwhile)
        fused = solver()
        if fused.start is not None:
            scores.copy_(fused.finish(sums, steps, gains_of).clamp_min(0.0).mean(0))

    def wants_query(self, score: float, model: GPRewardModel, outcome: torch.Tensor) -> bool:
        """EPD(o) ≥ κ (Eq. 4)."""
        return score >= self.kappa

    def __repr__(self) -> str:
        return (
            f"EPD(kappa={self.kappa}, strategy={self.strategy!r}, "
            f"remove_human_noise={self.remove_human_noise})"
        )


def _fused(update: PolicyUpdate) -> bool:
    """Whether EPD may use ``update``'s fused REPS solver directly (sharing the base
    row's solve among worker threads) rather than call its ``rank_one_kl``: an episodic
    :class:`~arl_wrappers.policy_search.reps_update.REPSUpdate` whose ``rank_one_kl`` and
    ``rank_one_solver`` are its own (a subclass that overrides them is called as given)."""
    return (
        isinstance(update, REPSUpdate)
        and not update.contextual
        and type(update).rank_one_kl is REPSUpdate.rank_one_kl
        and type(update).rank_one_solver is REPSUpdate.rank_one_solver
    )


def _panel_gains(
    post: GPPosterior, threads: int | None, meanwhile: Callable[[], None]
) -> torch.Tensor:
    """EPD's whole gain matrix ``G = C / (diag C + β)[:, None]`` ``(N, N)`` over the
    posterior's N outcomes (candidates = samples), from ``_PANELS`` panels of about
    equal area, the widest first (:meth:`GPPosterior.divided_panel`), shared among the
    worker threads; ``meanwhile()`` runs on this thread first. The matrix lives in this
    thread's kept buffer (:func:`arl_wrappers._parallel.thread_scratch`)."""
    n = len(post)
    denom = post.variance + post.noise
    dt, dev = denom.dtype, denom.device
    own = _parallel.thread_scratch()
    out = _parallel.scratch_tensor(own, "epd_panels", n * n, dt, dev)[: n * n].view(n, n)
    # (n - r_k)² = n² (1 - k / K): panel k covers about a K-th of the upper triangle
    bounds = [round(n - n * math.sqrt(1.0 - k / _PANELS)) for k in range(_PANELS)] + [n]

    def panel(b: int, scratch: dict[str, Any]) -> None:
        r0, r1 = bounds[b], bounds[b + 1]
        if r1 > r0:
            buf = _parallel.scratch_tensor(scratch, "epd_panel", (r1 - r0) * (n - r0), dt, dev)
            post.divided_panel(r0, r1, denom, out, buf)

    _parallel.run_blocks(_PANELS, panel, True, threads, meanwhile=meanwhile)
    return out


class _GainRows:
    """Rows of EPD's gain matrix ``G[j, :] = C[j, samples] / (C_jj + β)`` (dimensionless).

    The samples are the posterior's first ``n_s`` outcomes; row j is the change of the
    sample means per unit of a fantasised rating at outcome j. The posterior forms
    them (:meth:`~arl_wrappers.reward_model.GPPosterior.divided_rows`). Making one row
    here also makes the posterior's lazy state, on this thread rather than on several
    worker threads at once.

    Args:
        post: the posterior over ``samples + candidates`` (or the candidates alone).
        n_s: the number of samples (the first ``n_s`` outcomes of ``post``).
    """

    def __init__(self, post: GPPosterior, n_s: int) -> None:
        self.post, self.n_s = post, n_s
        self.denom = post.variance + post.noise  # (N,) C_jj + β
        r0 = n_s if len(post) > n_s else 0
        row = torch.empty(1, n_s, dtype=self.denom.dtype, device=self.denom.device)
        post.divided_rows(r0, r0 + 1, n_s, self.denom[r0 : r0 + 1], row)

    def rows(self, r0: int, r1: int, out: torch.Tensor) -> None:
        """Rows ``r0:r1`` (of the posterior's outcomes) into ``out`` ``(r1 - r0, n_s)``
        (contiguous)."""
        self.post.divided_rows(r0, r1, self.n_s, self.denom[r0:r1], out)


def policy_divergence(
    update: PolicyUpdateLike,
) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """``divergence(mean (N,), directions (J, N), steps (P, J)) -> (P, J)`` KL in nats.

    :meth:`PolicyUpdate.rank_one_kl` of the update (a plain callable wrapped by
    :func:`~arl_wrappers.policy_search.update.as_policy_update`): its fused solver
    where it has one, else the generic
    :func:`~arl_wrappers.policy_search.update.rank_one_kl` through its ``log_weights``
    (or its weights).
    """
    return as_policy_update(update).rank_one_kl


def build_named(spec: Any, table: dict[str, type], base: type, name: str, **kwargs: Any) -> Any:
    """``spec`` itself if it is a ``base``, else ``table[spec](**kwargs)``.

    Raises:
        ConfigurationError: (naming ``name``) an unknown name (the table is listed), a
            keyword the named class does not take (its parameters are listed), or
            keywords given with an object, which would be ignored.
    """
    if isinstance(spec, base):
        if kwargs:
            raise ConfigurationError(
                f"{name}: keyword arguments {sorted(kwargs)} go with a name only; the "
                f"{type(spec).__name__} given is already built"
            )
        return spec
    try:
        cls = table[str(spec).lower()]
    except KeyError:
        raise ConfigurationError(
            f"{name}: expected one of {sorted(table)} or an {base.__name__}, got {spec!r}"
        ) from None
    takes = [
        k
        for k, p in inspect.signature(cls).parameters.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    ]
    unknown = sorted(set(kwargs) - set(takes))
    if unknown:
        raise ConfigurationError(f"{name}: {spec!r} takes no {unknown}; it takes {takes}")
    return cls(**kwargs)


def _member(spec: Any) -> Any:
    """A GP-Hedge member from an object, a name or a ``(name, kwargs)`` pair."""
    if isinstance(spec, (tuple, list)) and len(spec) == 2 and isinstance(spec[1], Mapping):
        return make_acquisition(spec[0], **spec[1])
    if isinstance(spec, str):
        return make_acquisition(spec)
    return spec


def _portfolio(portfolio: Any) -> list[Acquisition]:
    """GP-Hedge's members from ``portfolio``, a non-empty iterable of member specs.

    Raises:
        ConfigurationError: (naming ``portfolio``) a string (its characters are not
            members), not iterable, or empty; (naming ``portfolio[i]``) a member that is
            not an Acquisition, a name or a ``(name, kwargs)`` pair, or is EPD. A
            member's own construction error is re-raised with ``portfolio[i]:`` in front.
    """
    if isinstance(portfolio, str | bytes):
        raise ConfigurationError(
            f"portfolio: expected a list of acquisitions (objects, names or (name, kwargs) "
            f"pairs), got the string {portfolio!r}; for one member write [{portfolio!r}]"
        )
    try:
        specs = list(portfolio)
    except TypeError:
        raise ConfigurationError(
            f"portfolio: expected a list of acquisitions, got {type(portfolio).__name__}"
        ) from None
    if not specs:
        raise ConfigurationError("portfolio: expected a non-empty list of Acquisition objects")
    members: list[Acquisition] = []
    for i, spec in enumerate(specs):
        try:
            member = _member(spec)
        except (ConfigurationError, ValueRangeError, ShapeError) as exc:
            raise type(exc)(f"portfolio[{i}]: {exc}") from exc
        if not isinstance(member, Acquisition):
            raise ConfigurationError(
                f"portfolio[{i}]: expected an Acquisition, a name or a (name, kwargs) pair, "
                f"got {spec!r}"
            )
        if member.uses_policy_update:
            raise ConfigurationError(f"portfolio[{i}]: EPD cannot be a GP-Hedge member")
        members.append(member)
    return members


def make_acquisition(spec: str | Acquisition, **kwargs: Any) -> Acquisition:
    """An acquisition from a name (``"epd"``, ``"pi"``, ``"ei"``, ``"ucb"``, ``"lcb"``,
    ``"hedge"``, ``"random"``) and its keyword arguments, or ``spec`` itself."""
    table: dict[str, type] = {
        "epd": EPD,
        "pi": PI,
        "ei": EI,
        "ucb": UCB,
        "lcb": LCB,
        "hedge": Hedge,
        "random": Random,
    }
    return build_named(spec, table, Acquisition, "acquisition", **kwargs)
