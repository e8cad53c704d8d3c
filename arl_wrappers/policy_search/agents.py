"""Episodic policy-search agents: REPS / contextual REPS and HiREPS, with reward learning.

The learner loop of the paper (Table 1): each iteration samples ``n_samples`` parameter
vectors ``omega_i`` from the search distribution, rolls each out as one episode, turns
the returns into REPS (or HiREPS) sample weights and refits the distribution by
weighted maximum likelihood. With a ``reward_learner`` (an
:class:`arl_wrappers.ActiveRewardLearner`, or anything with its interface) the returns
are the learned rewards ``mu(o)`` of the episodes' outcomes instead of the env's reward:

1. the iteration's episodes become :class:`~arl_wrappers.episode.Episode` records
   (``outcome = info["outcome"]``, ``episode_id = f"{prefix}it{k}-{i}"`` with a random
   per-agent ``prefix``, kept by save/load, ``true_return`` = the
   env's reward, for monitoring only, and a ``Replay`` handle: the reset seed -- None
   on the ``rollout_batch`` path -- and the one action ``omega``);
2. ``reward_learner.update(episodes, policy_update=agent.policy_update)`` decides which
   episodes to rate; ``policy_update`` is the agent's *exact* update for these samples
   (``rewards (B, N) -> weights (B, N)``), so EPD measures the divergences the agent
   will really take;
3. the agent trains on ``reward_learner.rewards_for(episodes)``, through the very same
   ``policy_update`` object.

Without a reward learner the env's reward is used: the paper's "vanilla REPS" baseline,
which needs a rating for every sample (logged as ``n_samples`` queries per iteration).

The env
-------
An episodic Gymnasium-style env, used by duck typing (gymnasium is not imported): one
``step(omega)`` is one rollout with parameters ``omega`` (``env.action_space.shape ==
(d,)``); the observation returned by ``reset`` is the *context*; the step's reward is
the true return and ``info["outcome"]`` the outcome vector (needed with a reward
learner). Each episode is ``env.reset(seed=...)`` then ``env.step(omega)``, with seeds
drawn from the agent's generator. If the env has ``rollout_batch(omegas (B, d)) ->
{"outcomes": (B, k), "rewards": (B,), ...}`` (the bundled MuJoCo tasks do; found also
through Gymnasium wrappers with ``get_wrapper_attr``), a
non-contextual iteration calls ``env.reset(seed=base)`` once and then ``rollout_batch``
for all its samples (the loop resets episode ``i`` with ``seed=base + i``; both paths draw
the same numbers from the agent's generator, so a deterministic env gives the same run
either way). Actions are not clipped to the action space: the weights must
refer to the parameters that were actually evaluated.

Contextual or not (:class:`REPS`)
---------------------------------
``contextual=True`` runs C-REPS: a :class:`LinearGaussianPolicy` ``omega ~ N(a + A s,
Sigma)`` on the raw context ``s`` and a value baseline ``V(s) = theta^T phi(s)`` with
``phi(s) = [s, upper triangle of s s^T]`` (``value_features="quadratic"``, or
``"linear"``, or a callable ``(N, k) -> (N, m)``), the joint dual in ``(eta, theta)``
solved by :func:`~arl_wrappers.policy_search.creps_weights`. ``contextual=False`` runs
episodic REPS (:func:`~arl_wrappers.policy_search.reps_weights`) with a
:class:`GaussianPolicy`. ``contextual=None`` (default) decides from the policy if one is
given (linear-Gaussian: contextual), else from the env: an observation space of size 0,
or a ``Box`` with ``low == high``, is non-contextual; otherwise the first iteration
looks at its ``n_samples`` reset observations and runs contextual REPS iff they are not
all equal (a constant observation, like ``EpisodicDMPEnv`` without ``context_fn``
returns, means "no context"). The first iteration samples from the initial Gaussian
either way (a linear-Gaussian policy with ``A = 0`` is the same distribution).

HiREPS (:class:`HiREPS`) is non-contextual only; an env whose contexts vary raises
:class:`~arl_wrappers.errors.ConfigurationError`.

The M-step and the KL bound
---------------------------
REPS bounds the *sample* KL, ``KL(w || uniform) = epsilon``; the Gaussian fitted to the
weighted samples can differ from the old one by more (estimation noise of the
covariance, about ``d (d + 3) / (4 n_eff)`` nats for ``n_eff`` effective samples), and
plain weighted ML shrinks the covariance so fast that the search stalls when the
optimum lies several standard deviations from the start (8-D quadratic, optimum 4.6
away: 4,000 episodes end a median 0.97 away; ``benchmarks/reps_exploration.py``). Options
(``m_step``):

- ``"ml"``: plain weighted ML (the paper's update; the default before).
- ``"trust_region"`` (``docs/algorithms.md`` §8.3, MushroomRL's ``con_wmle`` without
  the entropy bound): interpolates between the ML fit and the old distribution,
  ``mu = (mu_ML + nu mu_old) / (1 + nu)``, ``Sigma = (Sigma_ML + nu Sigma_old + nu /
  (1 + nu) D D^T) / (1 + nu)`` (``D = mu_ML - mu_old``; for the linear-Gaussian policy
  the same on ``[a, A]`` with ``D D^T`` averaged over the sampled contexts), with the
  smallest ``nu >= 0`` for which the closed-form KL (expected over the sampled
  contexts) is at most ``epsilon``.
- ``"decoupled"``: the ML mean (or, with ``mean_epsilon``, the step towards it cut to
  that mean KL) and the covariance ``(1 - s) Sigma_old + s Sigma_ML`` with the largest
  ``s <= 1`` for which ``KL(N(mu, Sigma) || N(mu, Sigma_old)) <= cov_epsilon`` (the
  KL of a Gaussian step is the sum of this covariance part and the mean part).
- ``"adaptive"`` (default): ``"decoupled"``, but the covariance bound applies only
  while the mean keeps moving or the covariance estimate is noisy; otherwise plain ML,
  which converges fastest near an optimum. "Moving" is cumulative step-size control's
  test (CMA-ES): the evolution path ``p <- (1 - c) p + sqrt(c (2 - c) n_eff) L^-1
  (mu_new - mu_old)`` (``c = 0.3``, ``L`` the old Cholesky factor; for C-REPS the step
  at the mean context) has ``E ||p||^2 = d`` when the weights ignore ``omega``; the
  bound applies while ``||p||^2 > d``, and always while ``n_eff < 2 d`` (a rank-poor
  covariance estimate). ``p`` is saved with the agent.

Independently of ``m_step``, ``entropy_rate`` (MORE-style) scales the covariance up so
that the entropy falls by at most ``entropy_rate * d`` nats per iteration (the
I-projection of the fit onto that bound), and ``min_std`` floors the principal standard
deviations. The weights, and hence ``policy_update``, are the same for every option.

Logging
-------
Per iteration the agent records (SB3 ``Logger`` interface, see
:func:`~arl_wrappers.policy_search.logger.make_logger`; set your own with
:meth:`set_logger`) and appends to :attr:`history` (plain dicts, for CSVs):
``train/true_reward`` (mean env reward of the samples), ``train/learned_reward`` (mean
``mu(o)``, with a reward learner), ``arl/queries``, ``arl/total_queries``, ``train/kl``
(closed-form Gaussian KL between successive distributions, ``KL(new || old)``; for
C-REPS averaged over the sampled contexts; for HiREPS a Monte Carlo estimate with 1024
samples), ``train/sample_kl`` (``KL(w || uniform)``), ``train/n_eff``, ``train/eta``,
``train/episodes``, ``train/iteration``, ``time/iteration_seconds``; REPS with the
trust-region M-step also ``train/m_step_nu``, with the decoupled/adaptive ones
``train/mean_step`` and ``train/cov_step`` (the fractions ``t``, ``s`` of the ML step
taken), adaptive also ``train/path_ratio`` (``||p||^2 / d``) and ``train/cov_bounded``;
with ``entropy_rate`` ``train/entropy_scale`` (the covariance factor, 1: inactive), with
``min_std`` ``train/std_floored``; HiREPS also ``train/xi``, ``train/kappa``,
``train/n_options``.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.linalg import solve_triangular
from scipy.optimize import brentq

from arl_wrappers._atomic import atomic_open
from arl_wrappers._validation import as_matrix, as_vector, check_positive, check_probability
from arl_wrappers.episode import Episode, Replay
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.hireps import (
    DEFAULT_XI_MAX,
    HiREPSPolicyUpdate,
    MixturePolicy,
    option_entropy,
)
from arl_wrappers.policy_search.logger import make_logger
from arl_wrappers.policy_search.policies import (
    GaussianPolicy,
    LinearGaussianPolicy,
    gaussian_kl,
)
from arl_wrappers.policy_search.reps import (
    DEFAULT_ETA_MIN,
    RankOneSolver,
    creps_log_weights,
    rank_one_solver,
    reps_log_weights,
    reps_rank_one_kl,
)

__all__ = [
    "REPS",
    "HiREPS",
    "REPSUpdate",
    "linear_features",
    "rank_one_kl",
    "quadratic_features",
]

_FORMAT = "arl_wrappers.policy_search.agents"
_VERSION = 1
_M_STEPS = ("ml", "trust_region", "decoupled", "adaptive")
#: ``m_step="adaptive"``: decay rate of the evolution path of the mean steps
_PATH_RATE = 0.3
#: ``m_step="adaptive"``: the covariance estimate counts as noisy below this many
#: effective samples per dimension (then the covariance bound always applies)
_NOISY_NEFF_PER_DIM = 2.0
#: largest ``min_std`` (its square, the variance floor, must stay far from overflow)
_MAX_MIN_STD = 1e100


# --------------------------------------------------------------------------------------
# features and the REPS policy update
# --------------------------------------------------------------------------------------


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
    """
    n = mean.shape[0]
    p, j = steps.shape
    log_base = log_weights(mean[None, :])[0]
    rows = torch.addcmul(mean, steps[:, :, None], directions[None, :, :]).reshape(p * j, n)
    log_star = log_weights(rows)
    if not isinstance(log_star, torch.Tensor) or tuple(log_star.shape) != (p * j, n):
        raise ShapeError(
            f"policy_update: expected weights of shape {(p * j, n)}, "
            f"got {getattr(log_star, 'shape', type(log_star))}"
        )
    log_star = log_star.reshape(p, j, n)
    return (log_star.exp() * (log_star - log_base)).sum(-1)


def linear_features(contexts: Any) -> np.ndarray:
    """``phi(s) = s``: (N, k) -> (N, k)."""
    return as_matrix(contexts, "contexts")


def quadratic_features(contexts: Any) -> np.ndarray:
    """``phi(s) = [s, s_j s_l for j <= l]``: (N, k) -> (N, k + k (k + 1) / 2)."""
    S = as_matrix(contexts, "contexts")
    j, l = np.triu_indices(S.shape[1])
    return np.concatenate([S, S[:, j] * S[:, l]], axis=1)


_FEATURES: dict[str, Callable[[Any], np.ndarray]] = {
    "linear": linear_features,
    "quadratic": quadratic_features,
}


class REPSUpdate:
    """The exact (C-)REPS policy update of one iteration's samples, batched over rewards.

    ``__call__(rewards (B, N)) -> (B, N)`` sample weights (rows sum to 1) and
    ``log_weights`` (exact logs) — the interface EPD calls — and :meth:`solve`, which
    the agent uses for its own update (same function, same settings).

    Args:
        epsilon: the KL bound (nats).
        n_samples: N, the number of samples the update weighs (checked on every call);
            None accepts any N (episodic REPS only).
        features: None for episodic REPS, else (N, m) value features ``phi(s_i)`` of
            the samples' contexts (C-REPS).
        eta_min: lower bound on ``eta`` (units of each row's reward range).
    """

    def __init__(
        self,
        epsilon: float,
        n_samples: int | None = None,
        features: Any | None = None,
        eta_min: float = DEFAULT_ETA_MIN,
    ) -> None:
        self.epsilon = check_positive(epsilon, "epsilon")
        self.features = None
        if features is not None:
            F = as_matrix(features, "features")
            if n_samples is None:
                n_samples = F.shape[0]
            if F.shape[0] != n_samples:
                raise ShapeError(
                    f"features: expected {n_samples} rows (one per sample), got {F.shape[0]}"
                )
            self.features = torch.from_numpy(F)
        self.n_samples = None if n_samples is None else int(n_samples)
        self.eta_min = check_positive(eta_min, "eta_min")

    @property
    def contextual(self) -> bool:
        """True for C-REPS (a value baseline on context features)."""
        return self.features is not None

    def _check(self, rewards: Any) -> Any:
        if self.n_samples is None:
            return rewards
        shape = tuple(getattr(rewards, "shape", np.shape(rewards)))
        if not shape or shape[-1] != self.n_samples:
            raise ShapeError(f"rewards: expected shape (B, {self.n_samples}), got {shape}")
        return rewards

    def _solve(self, rewards: Any, params: bool) -> Any:
        rewards = self._check(rewards)
        if self.features is None:
            return reps_log_weights(rewards, self.epsilon, return_eta=params, eta_min=self.eta_min)
        F = self.features
        if isinstance(rewards, torch.Tensor) and rewards.device != F.device:
            F = F.to(rewards.device)
        return creps_log_weights(
            rewards, F, self.epsilon, return_params=params, eta_min=self.eta_min
        )

    def log_weights(self, rewards: Any) -> torch.Tensor:
        """``(B, N)`` log sample weights (``(N,)`` for 1-D rewards), float64."""
        return self._solve(rewards, False)

    def __call__(self, rewards: Any) -> torch.Tensor:
        """``(B, N)`` sample weights, rows summing to 1."""
        return self.log_weights(rewards).exp()

    def rank_one_kl(self, mean: Any, directions: Any, steps: Any) -> torch.Tensor:
        """``KL(w(mean + steps[p, j] directions[j]) || w(mean))``, (P, J) nats.

        The divergences EPD takes (see :func:`rank_one_kl`): for episodic REPS the
        fused solver :func:`~arl_wrappers.policy_search.reps_rank_one_kl` (a
        second-order warm start and one exponential pass over the rows), else the
        generic path through :meth:`log_weights`.

        Args:
            mean: (N,) base rewards; directions: (J, N); steps: (P, J).
        """
        if self.features is None:
            self._check(torch.as_tensor(mean)[None, :])
            return reps_rank_one_kl(mean, directions, steps, self.epsilon, eta_min=self.eta_min)
        return rank_one_kl(self.log_weights, mean, directions, steps)

    def rank_one_solver(self, mean: Any) -> RankOneSolver | None:
        """The fused solver behind :meth:`rank_one_kl` around ``mean`` (N,), reusable over
        blocks of directions (and threads); None for C-REPS, which has no fused path."""
        if self.features is not None:
            return None
        self._check(torch.as_tensor(mean)[None, :])
        return rank_one_solver(mean, self.epsilon, eta_min=self.eta_min)

    def solve(self, rewards: Any) -> dict[str, Any]:
        """Weights and multipliers for rewards (N,) (or (B, N)).

        Returns ``{"weights", "log_weights", "eta", "theta"}`` (``theta`` None for
        episodic REPS); ``weights`` equal ``self(rewards)``.
        """
        out = self._solve(rewards, True)
        if self.features is None:
            log_w, eta = out
            theta = None
        else:
            log_w, eta, theta, _ = out
        return {"weights": log_w.exp(), "log_weights": log_w, "eta": eta, "theta": theta}

    def __repr__(self) -> str:
        kind = "C-REPS" if self.contextual else "REPS"
        return f"REPSUpdate({kind}, n_samples={self.n_samples}, epsilon={self.epsilon})"


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


@dataclass
class _Batch:
    """One iteration's samples: ``omegas`` (N, d), ``contexts`` (N, k) or None,
    ``outcomes`` (N, m) or None, ``rewards`` (N,) true rewards, ``seeds`` the N reset
    seeds of the episodes (None on the ``rollout_batch`` path)."""

    omegas: np.ndarray
    contexts: np.ndarray | None
    outcomes: np.ndarray | None
    rewards: np.ndarray
    seeds: list[int] | None = None


def _check_int(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueRangeError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _positive_number(value: Any, name: str, optional: bool = True) -> float | None:
    """``value`` as a finite float > 0 (None passes when ``optional``); strings, bools
    and arrays are refused (ValueRangeError naming ``name``)."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        rel = "> 0 or None" if optional else "> 0"
        raise ValueRangeError(f"{name}: expected a number {rel}, got {value!r}")
    return check_positive(value, name)


def _action_dim(env: Any) -> int:
    for attr in ("reset", "step"):
        if not callable(getattr(env, attr, None)):
            raise ConfigurationError(
                f"env: expected an episodic Gymnasium-style env with reset() and step(), "
                f"got {type(env).__name__} without {attr}()"
            )
    shape = getattr(getattr(env, "action_space", None), "shape", None)
    if shape is None or len(shape) != 1 or int(shape[0]) < 1:
        raise ShapeError(
            f"env: expected an action space of shape (d,) (the parameters omega), got {shape}"
        )
    return int(shape[0])


def _trivial_observation_space(env: Any) -> bool | None:
    """True: the env has no context; None: cannot tell from the space."""
    space = getattr(env, "observation_space", None)
    shape = getattr(space, "shape", None)
    if shape is not None and int(np.prod(shape)) == 0:
        return True
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is not None and high is not None:
        try:
            if np.array_equal(np.asarray(low), np.asarray(high)):
                return True
        except (TypeError, ValueError):
            return None
    return None


def _batch_rollout_fn(env: Any) -> Callable[[Any], Any] | None:
    """``env.rollout_batch``, also through Gymnasium wrappers (``get_wrapper_attr``)."""
    fn = getattr(env, "rollout_batch", None)
    if fn is None and callable(getattr(env, "get_wrapper_attr", None)):
        try:
            fn = env.get_wrapper_attr("rollout_batch")
        except AttributeError:
            fn = None
    return fn if callable(fn) else None


def _check_learner(learner: Any) -> Any:
    if learner is None:
        return None
    for attr in ("update", "rewards_for"):
        if not callable(getattr(learner, attr, None)):
            raise ConfigurationError(
                f"reward_learner: expected an object with update(episodes, policy_update) "
                f"and rewards_for(episodes) (an ActiveRewardLearner), got "
                f"{type(learner).__name__} without {attr}()"
            )
    return learner


def _sample_kl(w: np.ndarray) -> float:
    pos = w > 0
    return float(np.sum(w[pos] * np.log(w.shape[0] * w[pos])))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "shape": list(obj.shape)}
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    return obj


def _from_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            return np.asarray(obj["__ndarray__"], dtype=np.float64).reshape(obj["shape"])
        if "__float__" in obj:
            return float(obj["__float__"])
        return {k: _from_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_jsonable(v) for v in obj]
    return obj


def _interpolate(
    mean_ml: np.ndarray,
    cov_ml: np.ndarray,
    mean_old: np.ndarray,
    cov_old: np.ndarray,
    outer: np.ndarray,
    nu: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The trust-region family: ``(mean, cov)`` for multiplier ``nu`` (module docstring)."""
    mean = (mean_ml + nu * mean_old) / (1.0 + nu)
    cov = (cov_ml + nu * cov_old + nu / (1.0 + nu) * outer) / (1.0 + nu)
    return mean, 0.5 * (cov + cov.T)


def _cov_step(cov_ml: np.ndarray, chol_old: np.ndarray, bound: float) -> tuple[float, float]:
    """Covariance step of the decoupled M-step: the largest ``s`` in [0, 1] with
    ``KL(N(0, Sigma_s) || N(0, Sigma_old)) <= bound``, ``Sigma_s = (1 - s) Sigma_old + s
    Sigma_ML``.

    With ``lambda_j`` the eigenvalues of ``L^-1 Sigma_ML L^-T - I`` (``L`` the Cholesky
    factor of ``Sigma_old``) the KL is ``0.5 sum_j (s lambda_j - log(1 + s lambda_j))``:
    0 at ``s = 0``, convex and increasing in ``s``. The root is found by Brent's method.

    Args:
        cov_ml: (d, d) ML covariance; chol_old: (d, d) lower Cholesky factor of the old.
        bound: the covariance KL bound (nats), > 0.

    Returns:
        ``(s, kl)``: the step and ``KL(N(0, Sigma_s) || N(0, Sigma_old))`` (nats).
    """
    M = solve_triangular(chol_old, cov_ml, lower=True, check_finite=False)
    M = solve_triangular(chol_old, M.T, lower=True, check_finite=False)
    lam = np.linalg.eigvalsh(0.5 * (M + M.T)) - 1.0
    lam = np.maximum(lam, -1.0 + 1e-12)  # Sigma_ML numerically singular: KL(1) finite

    def kl(s: float) -> float:
        return 0.5 * float(np.sum(s * lam - np.log1p(s * lam)))

    kl1 = kl(1.0)
    if kl1 <= bound:
        return 1.0, kl1
    s = float(brentq(lambda t: kl(t) - bound, 0.0, 1.0, xtol=1e-15, rtol=1e-15, maxiter=200))
    return s, kl(s)


def _rebuild(policy: Any, mean: np.ndarray, cov: np.ndarray) -> Any:
    """A policy of ``policy``'s kind with ``mean`` ((d,), or (d, 1+k) ``W = [a, A]``)."""
    cov = 0.5 * (cov + cov.T)
    if isinstance(policy, LinearGaussianPolicy):
        new: Any = LinearGaussianPolicy(mean[:, 0], mean[:, 1:], cov)
    else:
        new = GaussianPolicy(mean, cov, diagonal=policy.diagonal)
    new.last_fit = policy.last_fit
    return new


def _bisect_nu(kl_of: Callable[[float], float], epsilon: float) -> float:
    """A ``nu`` with ``kl_of(nu) <= epsilon``, the smallest up to ``1e-6 (1 + nu)`` or
    a KL within ``1e-4 epsilon`` of the bound (``kl_of`` decreasing in ``nu``)."""
    if kl_of(0.0) <= epsilon:
        return 0.0
    hi = 1.0
    while kl_of(hi) > epsilon:
        hi *= 4.0
        if hi > 1e12:
            return hi
    lo, kl_hi = 0.0, kl_of(hi)
    while (hi - lo) > 1e-6 * (1.0 + hi) and kl_hi < (1.0 - 1e-4) * epsilon:
        mid = 0.5 * (lo + hi)
        kl_mid = kl_of(mid)
        if kl_mid > epsilon:
            lo = mid
        else:
            hi, kl_hi = mid, kl_mid
    return hi


# --------------------------------------------------------------------------------------
# the base agent
# --------------------------------------------------------------------------------------


class _EpisodicAgent:
    """Shared loop of :class:`REPS` and :class:`HiREPS` (see the module docstring)."""

    algorithm = "episodic"
    policy: Any

    def __init__(
        self,
        env: Any,
        *,
        epsilon: float,
        n_samples: int,
        reward_learner: Any,
        seed: int | None,
        verbose: int,
        init_mean: Any,
        init_std: float,
    ) -> None:
        self.env = env
        self._dim = None if env is None else _action_dim(env)
        self.epsilon = check_positive(epsilon, "epsilon")
        self.n_samples = _check_int(n_samples, "n_samples", 2)
        self.reward_learner = _check_learner(reward_learner)
        if seed is not None:
            seed = _check_int(seed, "seed", 0)
        self.seed = seed
        self.verbose = _check_int(verbose, "verbose", 0)
        self.init_std = check_positive(init_std, "init_std")
        self.init_mean = None if init_mean is None else as_vector(init_mean, "init_mean")
        self.rng = np.random.default_rng(seed)
        # episode ids are unique across agents (a fresh agent on a resumed run asks
        # about its own episodes, not about ids an earlier agent already had rated)
        self.episode_prefix = f"{uuid.uuid4().hex[:8]}-"
        self.iteration = 0
        self.num_episodes = 0
        self.total_queries = 0
        self.history: list[dict[str, Any]] = []
        self.policy_update: Any = None
        self.last_weights: np.ndarray | None = None
        self._logger: Any = None

    # ------------------------------------------------------------------ basics
    def _prior(self, d: int) -> tuple[np.ndarray, np.ndarray]:
        mean = np.zeros(d) if self.init_mean is None else self.init_mean
        if mean.shape[0] != d:
            raise ShapeError(f"init_mean: expected {d} entries, got {mean.shape[0]}")
        return mean.copy(), self.init_std**2 * np.eye(d)

    @property
    def logger(self) -> Any:
        """The SB3-style logger (created on first use: stdout if ``verbose``, else silent)."""
        if self._logger is None:
            self._logger = make_logger(format_strings=("stdout",) if self.verbose else ())
        return self._logger

    def set_logger(self, logger: Any) -> None:
        """Use ``logger`` (anything with ``record(key, value)`` and ``dump(step)``)."""
        if not (
            callable(getattr(logger, "record", None)) and callable(getattr(logger, "dump", None))
        ):
            raise ConfigurationError(
                f"logger: expected an object with record(key, value) and dump(step), got "
                f"{type(logger).__name__}"
            )
        self._logger = logger

    # ------------------------------------------------------------------ rollouts
    def _seed(self) -> int:
        return int(self.rng.integers(2**31 - 1))

    def _context_mode(self) -> bool | None:
        """True/False once known; None while undecided (first iteration)."""
        raise NotImplementedError

    def _sample(self, n: int, contexts: np.ndarray | None) -> np.ndarray:
        raise NotImplementedError

    def _step(self, omega: np.ndarray) -> tuple[float, Any]:
        out = self.env.step(omega)
        if not isinstance(out, tuple) or len(out) != 5:
            raise ConfigurationError(
                "env: step() must return (obs, reward, terminated, truncated, info)"
            )
        _, reward, _, _, info = out
        return float(reward), info

    def _outcome(self, info: Any, i: int) -> np.ndarray | None:
        if not isinstance(info, dict) or "outcome" not in info:
            if self.reward_learner is not None:
                raise ConfigurationError(
                    f"env: the info of episode {i} has no 'outcome' (needed by the reward learner)"
                )
            return None
        return as_vector(info["outcome"], "info['outcome']")

    def _collect(self) -> _Batch:
        if self.env is None:
            raise ConfigurationError("env: this agent has no env (pass env= to load())")
        N = self.n_samples
        mode = self._context_mode()
        batch_fn = _batch_rollout_fn(self.env)
        if mode is False:
            omegas = self._sample(N, None)
        base = self._seed()  # episode i resets with seed base + i
        if mode is False and callable(batch_fn):
            self.env.reset(seed=base)
            out = batch_fn(omegas)
            if not isinstance(out, dict) or "rewards" not in out:
                raise ConfigurationError("env: rollout_batch() must return a dict with 'rewards'")
            rewards = as_vector(out["rewards"], "rollout_batch()['rewards']", length=N)
            outcomes = out.get("outcomes")
            if outcomes is None and self.reward_learner is not None:
                raise ConfigurationError("env: rollout_batch() returned no 'outcomes'")
            if outcomes is not None:
                outcomes = as_matrix(outcomes, "rollout_batch()['outcomes']")
                if outcomes.shape[0] != N:
                    raise ShapeError(
                        f"rollout_batch()['outcomes']: expected {N} rows, got {outcomes.shape[0]}"
                    )
            return _Batch(omegas, None, outcomes, rewards)
        omegas_l, contexts_l, outcomes_l, rewards_l = [], [], [], []
        seeds = [(base + i) % (2**31 - 1) for i in range(N)]
        for i in range(N):
            obs, _ = self.env.reset(seed=seeds[i])
            s = np.asarray(obs, dtype=np.float64).reshape(-1)
            ctx = s[None, :] if mode else None
            omega = omegas[i] if mode is False else self._sample(1, ctx)[0]
            r, info = self._step(omega)
            omegas_l.append(omega)
            contexts_l.append(s)
            rewards_l.append(r)
            outcomes_l.append(self._outcome(info, i))
        omegas = np.stack(omegas_l)
        contexts = np.stack(contexts_l) if mode is not False else None
        if not np.all(np.isfinite(rewards_l)):
            raise ValueRangeError("env: step() returned a non-finite reward")
        outcomes = None if any(o is None for o in outcomes_l) else np.stack(outcomes_l)
        return _Batch(omegas, contexts, outcomes, np.asarray(rewards_l), seeds)

    # ------------------------------------------------------------------ learning
    def _make_update(self, batch: _Batch) -> Any:
        raise NotImplementedError

    def _apply_update(self, update: Any, rewards: np.ndarray, batch: _Batch) -> dict[str, Any]:
        raise NotImplementedError

    def _policy_kl(self, old: Any, batch: _Batch) -> float:
        raise NotImplementedError

    def _train_iteration(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        k = self.iteration
        batch = self._collect()
        update = self._make_update(batch)
        self.policy_update = update
        record: dict[str, Any] = {"iteration": k}
        if self.reward_learner is not None:
            assert batch.outcomes is not None
            env_id = getattr(getattr(self.env, "spec", None), "id", None)
            episodes = [
                Episode(
                    outcome=batch.outcomes[i],
                    episode_id=f"{self.episode_prefix}it{k}-{i}",
                    true_return=float(batch.rewards[i]),
                    replay=Replay(
                        seed=None if batch.seeds is None else batch.seeds[i],
                        actions=[batch.omegas[i].copy()],
                        env_id=env_id if isinstance(env_id, str) else None,
                    ),
                    info={"iteration": k, "index": i},
                )
                for i in range(self.n_samples)
            ]
            queries = self.reward_learner.update(episodes, policy_update=update)
            n_queries = len(queries) if queries is not None else 0
            rewards = as_vector(
                self.reward_learner.rewards_for(episodes),
                "reward_learner.rewards_for()",
                length=self.n_samples,
            )
            self.total_queries = int(
                getattr(self.reward_learner, "total_queries", self.total_queries + n_queries)
            )
            record["learned_reward"] = float(rewards.mean())
        else:
            rewards = batch.rewards
            n_queries = self.n_samples  # vanilla REPS rates every sample
            self.total_queries += n_queries
            record["learned_reward"] = None
        old = self.policy.copy()
        stats = self._apply_update(update, rewards, batch)
        w = self.last_weights
        assert w is not None
        record.update(
            true_reward=float(batch.rewards.mean()),
            queries=n_queries,
            total_queries=self.total_queries,
            kl=self._policy_kl(old, batch),
            sample_kl=_sample_kl(w),
            n_eff=float(1.0 / np.sum(w * w)),
            **stats,
        )
        self.iteration += 1
        self.num_episodes += self.n_samples
        record["episodes"] = self.num_episodes
        record["seconds"] = time.perf_counter() - t0
        self.history.append(record)
        self._log(record)
        return {"batch": batch, "rewards": rewards, "record": record}

    def _log(self, record: dict[str, Any]) -> None:
        log = self.logger
        keys = {
            "true_reward": "train/true_reward",
            "learned_reward": "train/learned_reward",
            "queries": "arl/queries",
            "total_queries": "arl/total_queries",
            "kl": "train/kl",
            "sample_kl": "train/sample_kl",
            "n_eff": "train/n_eff",
            "eta": "train/eta",
            "xi": "train/xi",
            "kappa": "train/kappa",
            "n_options": "train/n_options",
            "m_step_nu": "train/m_step_nu",
            "mean_step": "train/mean_step",
            "cov_step": "train/cov_step",
            "path_ratio": "train/path_ratio",
            "cov_bounded": "train/cov_bounded",
            "entropy_scale": "train/entropy_scale",
            "std_floored": "train/std_floored",
            "episodes": "train/episodes",
            "iteration": "train/iteration",
            "seconds": "time/iteration_seconds",
        }
        for name, key in keys.items():
            value = record.get(name)
            if value is not None:
                log.record(key, value)
        log.dump(step=self.num_episodes)

    def learn(
        self,
        total_episodes: int,
        callback: Callable[[dict[str, Any]], bool | None] | None = None,
        progress_bar: bool = False,
    ) -> _EpisodicAgent:
        """Run ``ceil(total_episodes / n_samples)`` iterations (continuing the counters).

        Args:
            total_episodes: episodes to spend (each iteration uses ``n_samples``).
            callback: called after each iteration with a dict of locals (``"self"``,
                ``"iteration"``, ``"record"``, ``"batch"``, ``"rewards"``); returning
                False stops learning.
            progress_bar: show a tqdm progress bar over episodes.

        Returns:
            ``self``.
        """
        total = _check_int(total_episodes, "total_episodes", 1)
        if callback is not None and not callable(callback):
            raise ConfigurationError(
                f"callback: expected a callable(locals) -> bool | None, got "
                f"{type(callback).__name__}"
            )
        n_iter = -(-total // self.n_samples)
        bar = None
        if progress_bar:
            from tqdm.auto import tqdm

            bar = tqdm(total=n_iter * self.n_samples, unit="episode", desc=self.algorithm)
        try:
            for _ in range(n_iter):
                out = self._train_iteration()
                if bar is not None:
                    bar.update(self.n_samples)
                if callback is not None:
                    info = {"self": self, "iteration": self.iteration - 1, **out}
                    if callback(info) is False:
                        break
        finally:
            if bar is not None:
                bar.close()
        return self

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict[str, Any]:
        return {
            "epsilon": self.epsilon,
            "n_samples": self.n_samples,
            "seed": self.seed,
            "verbose": self.verbose,
            "init_mean": self.init_mean,
            "init_std": self.init_std,
        }

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`_extra_state` saved."""

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write config, policy, counters, generator state and history as JSON.

        The env, the reward learner (it has its own store) and the logger are not saved.
        """
        doc = {
            "format": _FORMAT,
            "version": _VERSION,
            "algorithm": type(self).__name__,
            "config": self._config(),
            "policy": self.policy.state_dict(),
            "counters": {
                "iteration": self.iteration,
                "num_episodes": self.num_episodes,
                "total_queries": self.total_queries,
                "episode_prefix": self.episode_prefix,
            },
            "rng": self.rng.bit_generator.state,
            "extra": self._extra_state(),
            "history": self.history,
        }
        with atomic_open(path, "w", name="path") as fh:
            json.dump(_jsonable(doc), fh)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        env: Any = None,
        reward_learner: Any = None,
        **overrides: Any,
    ) -> Any:
        """Rebuild an agent saved by :meth:`save`.

        Args:
            path: the JSON file.
            env: the env to continue learning in (None: predict only).
            reward_learner: the reward learner to continue with (not saved).
            **overrides: constructor arguments replacing saved ones (e.g. a callable
                ``value_features``, which cannot be saved).

        Raises:
            ConfigurationError: not an agent file, or one of another algorithm.
        """
        try:
            with open(os.fspath(path)) as fh:
                doc = _from_jsonable(json.load(fh))
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigurationError(f"path: cannot read an agent file ({exc})") from exc
        if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
            raise ConfigurationError(f"path: {os.fspath(path)!r} is not an episodic agent file")
        if doc.get("algorithm") != cls.__name__:
            raise ConfigurationError(
                f"path: the file holds a {doc.get('algorithm')} agent, not {cls.__name__}"
            )
        config = dict(doc["config"])
        config.update(overrides)
        policy = cls._policy_from_state(doc["policy"])
        agent = cls(env, policy=policy, reward_learner=reward_learner, **config)
        counters = doc["counters"]
        agent.iteration = int(counters["iteration"])
        agent.num_episodes = int(counters["num_episodes"])
        agent.total_queries = int(counters["total_queries"])
        agent.episode_prefix = str(counters.get("episode_prefix", ""))  # "": older files
        agent.rng.bit_generator.state = doc["rng"]
        agent.history = list(doc.get("history", []))
        agent._set_extra_state(doc.get("extra", {}))
        return agent

    @classmethod
    def _policy_from_state(cls, state: dict[str, Any]) -> Any:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(epsilon={self.epsilon}, n_samples={self.n_samples}, "
            f"iteration={self.iteration}, reward_learner={type(self.reward_learner).__name__})"
        )


# --------------------------------------------------------------------------------------
# REPS / C-REPS
# --------------------------------------------------------------------------------------


class REPS(_EpisodicAgent):
    """Episodic REPS, or contextual REPS (C-REPS), optionally with a reward learner.

    Args:
        env: the episodic env (module docstring); None only with ``policy`` (predict-only).
        epsilon: the KL bound ε (nats), > 0; keep it well below ``log n_samples``.
        n_samples: samples (episodes) per iteration, >= 2.
        policy: the initial search distribution, a :class:`GaussianPolicy` (episodic)
            or :class:`LinearGaussianPolicy` (contextual); default ``N(init_mean,
            init_std^2 I)``.
        reward_learner: an :class:`~arl_wrappers.ActiveRewardLearner` (or any object with
            ``update(episodes, policy_update=...)`` and ``rewards_for(episodes)``);
            None trains on the env's reward.
        contextual: True (C-REPS), False (REPS), None (decide; module docstring).
        value_features: C-REPS baseline features: ``"quadratic"``, ``"linear"`` or a
            callable ``(N, k) -> (N, m)``.
        m_step: ``"adaptive"`` (default: weighted ML whose covariance step is KL-bounded
            by ``cov_epsilon`` while the mean keeps moving or the estimate is noisy),
            ``"decoupled"`` (the same bound at every iteration), ``"ml"`` (plain
            weighted ML, the paper's update and the default before) or
            ``"trust_region"`` (joint KL bound ``epsilon``); see the module docstring.
        cov_epsilon: ``m_step="adaptive"/"decoupled"``: bound (nats, > 0) on the
            covariance part of the step, ``KL(N(mu, Sigma_new) || N(mu, Sigma_old))``.
            The default 0.1 keeps REPS exploring when the optimum lies many standard
            deviations from the initial mean (``benchmarks/reps_exploration.py``).
        mean_epsilon: ``m_step="adaptive"/"decoupled"``: bound (nats, > 0) on the mean
            part, ``0.5 (mu_new - mu_old)^T Sigma_old^-1 (mu_new - mu_old)`` (for C-REPS
            averaged over the sampled contexts); None (default): the ML mean.
        entropy_rate: any ``m_step``: the entropy may fall by at most ``entropy_rate *
            d`` nats per iteration (MORE's entropy bound in per-dimension units: the
            geometric-mean std shrinks by at most ``exp(-entropy_rate)``), enforced by
            scaling the covariance; None (default): off.
        min_std: any ``m_step``: floor on the standard deviation along every principal
            axis of the covariance (units of ``omega``, > 0); None (default): off.
        init_mean: (d,) mean of the default initial policy (zeros if None).
        init_std: std of the default initial policy.
        seed: seed of the agent's generator (samples and reset seeds).
        verbose: 1 prints the logged table every iteration.

    Attributes:
        policy: the current search distribution.
        policy_update: the current iteration's :class:`REPSUpdate` (None before).
        last_weights: (N,) the weights of the latest update.
        history: one dict per iteration (module docstring).

    Example:
        >>> agent = REPS(env, epsilon=0.5, n_samples=50, seed=0)   # doctest: +SKIP
        >>> agent.learn(total_episodes=2000)                       # doctest: +SKIP
        >>> omega = agent.predict()                                # doctest: +SKIP
    """

    algorithm = "REPS"

    def __init__(
        self,
        env: Any,
        epsilon: float = 0.5,
        n_samples: int = 50,
        policy: GaussianPolicy | LinearGaussianPolicy | None = None,
        reward_learner: Any = None,
        *,
        contextual: bool | None = None,
        value_features: str | Callable[[Any], Any] = "quadratic",
        m_step: str = "adaptive",
        cov_epsilon: float = 0.1,
        mean_epsilon: float | None = None,
        entropy_rate: float | None = None,
        min_std: float | None = None,
        init_mean: Any = None,
        init_std: float = 1.0,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(
            env,
            epsilon=epsilon,
            n_samples=n_samples,
            reward_learner=reward_learner,
            seed=seed,
            verbose=verbose,
            init_mean=init_mean,
            init_std=init_std,
        )
        if contextual not in (None, True, False):
            raise ConfigurationError(
                f"contextual: expected True, False or None, got {contextual!r}"
            )
        if isinstance(value_features, str):
            if value_features not in _FEATURES:
                raise ConfigurationError(
                    f"value_features: expected one of {sorted(_FEATURES)} or a callable, got "
                    f"{value_features!r}"
                )
        elif not callable(value_features):
            raise ConfigurationError(
                "value_features: expected a name or a callable, got "
                f"{type(value_features).__name__}"
            )
        self.value_features = value_features
        if m_step not in _M_STEPS:
            raise ConfigurationError(f"m_step: expected one of {_M_STEPS}, got {m_step!r}")
        self.m_step = m_step
        cov_eps = _positive_number(cov_epsilon, "cov_epsilon", optional=False)
        assert cov_eps is not None
        self.cov_epsilon: float = cov_eps
        self.mean_epsilon = _positive_number(mean_epsilon, "mean_epsilon")
        self.entropy_rate = _positive_number(entropy_rate, "entropy_rate")
        self.min_std = _positive_number(min_std, "min_std")
        if self.min_std is not None and self.min_std > _MAX_MIN_STD:
            raise ValueRangeError(f"min_std: expected a number <= {_MAX_MIN_STD:g}, got {min_std}")
        self._path: np.ndarray | None = None  # m_step="adaptive": evolution path (d,)
        if policy is None:
            if self._dim is None:
                raise ConfigurationError("env: needed when no policy is given")
            policy = GaussianPolicy(*self._prior(self._dim))
        elif not isinstance(policy, GaussianPolicy | LinearGaussianPolicy):
            raise ConfigurationError(
                f"policy: expected a GaussianPolicy or LinearGaussianPolicy, got "
                f"{type(policy).__name__}"
            )
        if self._dim is not None and policy.dim != self._dim:
            raise ShapeError(
                f"policy: expected dimension {self._dim} (the env's action space), got {policy.dim}"
            )
        self._dim = policy.dim
        is_linear = isinstance(policy, LinearGaussianPolicy)
        if contextual is False and is_linear:
            raise ConfigurationError("policy: a LinearGaussianPolicy needs contextual=True/None")
        if is_linear:
            contextual = True
        elif contextual is None and env is not None and _trivial_observation_space(env):
            contextual = False
        self.contextual: bool | None = contextual
        self.policy = policy

    # ------------------------------------------------------------------ policy
    def _context_mode(self) -> bool | None:
        return self.contextual

    def _sample(self, n: int, contexts: np.ndarray | None) -> np.ndarray:
        if isinstance(self.policy, LinearGaussianPolicy):
            assert contexts is not None
            self._check_context_dim(contexts.shape[1])
            return self.policy.sample(contexts, self.rng)
        return self.policy.sample(n, self.rng)

    def _check_context_dim(self, k: int) -> None:
        if isinstance(self.policy, LinearGaussianPolicy) and self.policy.context_dim != k:
            raise ShapeError(
                f"policy: expected context dimension {k} (the env's observation), got "
                f"{self.policy.context_dim}"
            )

    def _features(self, contexts: np.ndarray) -> np.ndarray:
        fn = self.value_features
        f = _FEATURES[fn] if isinstance(fn, str) else fn
        F = as_matrix(f(contexts), "value_features(contexts)")
        if F.shape[0] != contexts.shape[0]:
            raise ShapeError(
                f"value_features(contexts): expected {contexts.shape[0]} rows, got {F.shape[0]}"
            )
        return F

    def _decide(self, batch: _Batch) -> None:
        """First iteration with ``contextual=None``: decide from the sampled contexts."""
        if self.contextual is not None:
            return
        S = batch.contexts
        assert S is not None
        varies = S.shape[1] > 0 and not np.all(S[0:1] == S)
        self.contextual = bool(varies)
        if varies:
            pol = self.policy
            assert isinstance(pol, GaussianPolicy)
            self.policy = LinearGaussianPolicy(pol.mean, np.zeros((pol.dim, S.shape[1])), pol.cov)
        else:
            batch.contexts = None

    def _make_update(self, batch: _Batch) -> REPSUpdate:
        self._decide(batch)
        if self.contextual:
            assert batch.contexts is not None
            return REPSUpdate(self.epsilon, self.n_samples, self._features(batch.contexts))
        return REPSUpdate(self.epsilon, self.n_samples)

    def _apply_update(
        self, update: REPSUpdate, rewards: np.ndarray, batch: _Batch
    ) -> dict[str, Any]:
        sol = update.solve(torch.from_numpy(np.asarray(rewards, dtype=np.float64)))
        w = sol["weights"].numpy()
        self.last_weights = w
        old = self.policy.copy()
        if isinstance(self.policy, LinearGaussianPolicy):
            assert batch.contexts is not None
            self.policy.fit(batch.omegas, batch.contexts, w)
        else:
            self.policy.fit(batch.omegas, w)
        eta = float(sol["eta"])
        stats: dict[str, Any] = {"eta": eta if math.isfinite(eta) else None, "m_step_nu": None}
        if self.m_step == "trust_region":
            stats["m_step_nu"] = self._trust_region(old, batch)
        elif self.m_step in ("decoupled", "adaptive"):
            stats.update(self._decoupled(old, batch, w))
        if self.entropy_rate is not None:
            stats["entropy_scale"] = self._entropy_bound(old)
        if self.min_std is not None:
            stats["std_floored"] = self._std_floor()
        return stats

    def _mean_params(self, policy: Any) -> np.ndarray:
        return policy.W if isinstance(policy, LinearGaussianPolicy) else policy.mean

    def _decoupled(self, old: Any, batch: _Batch, w: np.ndarray) -> dict[str, Any]:
        """Bound the mean and covariance parts of the ML step separately, in place.

        ``mu = mu_old + t (mu_ML - mu_old)`` with the largest ``t <= 1`` keeping the mean
        KL (with ``Sigma_old``) at most ``mean_epsilon`` (closed form), and ``Sigma =
        (1 - s) Sigma_old + s Sigma_ML`` with the largest ``s <= 1`` keeping
        ``KL(N(0, Sigma) || N(0, Sigma_old))`` at most ``cov_epsilon``: always
        (``"decoupled"``), or (``"adaptive"``) only while the search is moving or the
        covariance estimate is noisy (module docstring). The two parts add up:
        ``KL(new || old) = mean KL + covariance KL``. Returns ``{"mean_step": t,
        "cov_step": s}``, plus ``"path_ratio"`` and ``"cov_bounded"`` when adaptive.
        """
        new = self.policy
        m_ml, m_old = self._mean_params(new), self._mean_params(old)
        psi = None
        if isinstance(new, LinearGaussianPolicy):
            S = batch.contexts
            assert S is not None
            psi = np.concatenate([np.ones((S.shape[0], 1)), S], axis=1)  # (N, 1+k)
        t = 1.0
        if self.mean_epsilon is not None:
            dW = m_ml - m_old
            dm = dW[None, :] if psi is None else psi @ dW.T  # (N or 1, d)
            z = solve_triangular(old.chol, dm.T, lower=True, check_finite=False)
            kl_mean = 0.5 * float(np.mean(np.sum(z * z, axis=0)))
            if kl_mean > self.mean_epsilon:
                t = math.sqrt(self.mean_epsilon / kl_mean)
        mean = m_ml if t == 1.0 else m_old + t * (m_ml - m_old)
        out: dict[str, Any] = {"mean_step": t}
        bounded = True
        if self.m_step == "adaptive":
            # The mean step taken (at the mean context), whitened by the old covariance and
            # scaled by sqrt(n_eff): ~ N(0, I) when the weights do not depend on omega.
            step = mean - m_old if psi is None else (mean - m_old) @ psi.mean(axis=0)
            n_eff = 1.0 / float(np.sum(w * w))
            z = solve_triangular(old.chol, step, lower=True, check_finite=False)
            c = _PATH_RATE
            path = np.zeros(new.dim) if self._path is None else self._path
            self._path = (1.0 - c) * path + math.sqrt(c * (2.0 - c) * n_eff) * z
            ratio = float(self._path @ self._path) / new.dim
            bounded = ratio > 1.0 or n_eff < _NOISY_NEFF_PER_DIM * new.dim
            out.update(path_ratio=ratio, cov_bounded=bounded)
        s = _cov_step(new.cov, old.chol, self.cov_epsilon)[0] if bounded else 1.0
        if t < 1.0 or s < 1.0:
            cov = new.cov if s == 1.0 else (1.0 - s) * old.cov + s * new.cov
            self.policy = _rebuild(new, mean, cov)
        out["cov_step"] = s
        return out

    def _entropy_bound(self, old: Any) -> float:
        """Scale the covariance so that ``H(new) >= H(old) - entropy_rate * d``; return
        the factor ``c >= 1`` (1: inactive). ``c Sigma`` is the I-projection of the fit
        onto the bound (the Gaussian of that entropy closest in KL to the fit)."""
        new = self.policy
        d = new.dim
        assert self.entropy_rate is not None
        h_min = old.entropy() - self.entropy_rate * d
        h = new.entropy()
        if h >= h_min:
            return 1.0
        c = math.exp(2.0 * (h_min - h) / d)
        self.policy = _rebuild(new, self._mean_params(new), c * new.cov)
        return c

    def _std_floor(self) -> bool:
        """Raise every principal variance below ``min_std^2`` to it; True if any was."""
        new = self.policy
        assert self.min_std is not None
        floor = self.min_std**2
        cov = new.cov
        if getattr(new, "diagonal", False):
            var = np.diag(cov)
            if not np.any(var < floor):
                return False
            cov = np.diag(np.maximum(var, floor))
        else:
            vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
            if not np.any(vals < floor):
                return False
            cov = (vecs * np.maximum(vals, floor)) @ vecs.T
        self.policy = _rebuild(new, self._mean_params(new), cov)
        return True

    def _trust_region(self, old: Any, batch: _Batch) -> float:
        """Pull the ML fit towards ``old`` until the KL is at most epsilon; return nu."""
        new = self.policy
        if isinstance(new, LinearGaussianPolicy):
            S = batch.contexts
            assert S is not None
            psi = np.concatenate([np.ones((S.shape[0], 1)), S], axis=1)
            dW = new.W - old.W
            dm = psi @ dW.T
            outer = dm.T @ dm / S.shape[0]
            W_ml, W_old = new.W, old.W

            def build(nu: float) -> LinearGaussianPolicy:
                W, cov = _interpolate(W_ml, new.cov, W_old, old.cov, outer, nu)
                return LinearGaussianPolicy(W[:, 0], W[:, 1:], cov)

            def kl_of(nu: float) -> float:
                return float(np.mean(build(nu).kl(old, S)))

        else:
            D = new.mean - old.mean
            outer = np.outer(D, D)
            m_ml, c_ml = new.mean, new.cov

            def build(nu: float) -> GaussianPolicy:  # type: ignore[misc]
                return GaussianPolicy(
                    *_interpolate(m_ml, c_ml, old.mean, old.cov, outer, nu),
                    diagonal=getattr(old, "diagonal", False),
                )

            def kl_of(nu: float) -> float:
                return build(nu).kl(old)

        nu = _bisect_nu(kl_of, self.epsilon)
        if nu > 0:
            self.policy = build(nu)
        return nu

    def _policy_kl(self, old: Any, batch: _Batch) -> float:
        new = self.policy
        if isinstance(new, LinearGaussianPolicy):
            if not isinstance(old, LinearGaussianPolicy):
                old = LinearGaussianPolicy(old.mean, np.zeros_like(new.A), old.cov)
            assert batch.contexts is not None
            return float(np.mean(new.kl(old, batch.contexts)))
        return gaussian_kl(new.mean, new.cov, old.mean, old.cov)

    def predict(self, context: Any = None) -> np.ndarray:
        """The policy's mean ``omega`` (d,): ``a + A s`` for contextual REPS.

        Args:
            context: (k,) the context (the env's reset observation); needed when
                contextual, ignored otherwise.
        """
        if isinstance(self.policy, LinearGaussianPolicy):
            if context is None:
                raise ShapeError(
                    f"context: expected a ({self.policy.context_dim},) context for contextual REPS"
                )
            s = as_vector(np.asarray(context, dtype=np.float64).reshape(-1), "context")
            if s.shape[0] != self.policy.context_dim:
                raise ShapeError(
                    f"context: expected {self.policy.context_dim} entries, got {s.shape[0]}"
                )
            return self.policy.mean(s[None, :])[0]
        return self.policy.mean

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict[str, Any]:
        cfg = super()._config()
        vf = self.value_features
        cfg.update(
            contextual=self.contextual,
            value_features=vf if isinstance(vf, str) else None,
            m_step=self.m_step,
            cov_epsilon=self.cov_epsilon,
            mean_epsilon=self.mean_epsilon,
            entropy_rate=self.entropy_rate,
            min_std=self.min_std,
        )
        return cfg

    def _extra_state(self) -> dict[str, Any]:
        return {"path": None if self._path is None else self._path.copy()}

    def _set_extra_state(self, state: dict[str, Any]) -> None:
        path = state.get("path")
        if path is not None:
            path = as_vector(path, "state['extra']['path']", length=self._dim)
        self._path = path

    @classmethod
    def _policy_from_state(cls, state: dict[str, Any]) -> Any:
        if state.get("kind") == "LinearGaussianPolicy":
            return LinearGaussianPolicy.from_state_dict(state)
        return GaussianPolicy.from_state_dict(state)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        env: Any = None,
        reward_learner: Any = None,
        **overrides: Any,
    ) -> REPS:
        """Rebuild a REPS agent saved by :meth:`save` (see the base class).

        A callable ``value_features`` is not saved: pass it again in ``overrides``.
        """
        try:
            with open(os.fspath(path)) as fh:
                saved_vf = json.load(fh).get("config", {}).get("value_features", "quadratic")
        except (OSError, json.JSONDecodeError, AttributeError):
            saved_vf = "quadratic"
        if saved_vf is None and "value_features" not in overrides:
            raise ConfigurationError(
                "value_features: the agent was saved with a callable value_features; pass it "
                "again to load()"
            )
        return super().load(path, env=env, reward_learner=reward_learner, **overrides)


# --------------------------------------------------------------------------------------
# HiREPS
# --------------------------------------------------------------------------------------


class HiREPS(_EpisodicAgent):
    """Hierarchical REPS with a mixture of Gaussian options (non-contextual).

    Each iteration: sample from the mixture, E-step (responsibilities ``l = log p~(o |
    omega_i)``), overlap bound ``kappa = kappa_rel * H_q`` (``H_q`` the mean option
    entropy of the samples, :func:`~arl_wrappers.policy_search.hireps.option_entropy`) or a
    fixed ``kappa``, the batched HiREPS dual (:class:`HiREPSPolicyUpdate`, also the
    ``policy_update`` EPD gets: sample weights ``sum_o d_io``), the M-step (per-option
    weighted ML with ``d_io``, gating ``pi(o) ∝ sum_i d_io``) and pruning (options with
    ``pi(o) < p_min`` or, if ``prune_min_ess`` is set, fewer effective samples).

    Args:
        env: the episodic env (non-contextual); None only with ``policy``.
        epsilon: the KL bound (nats).
        n_samples: samples per iteration; several times ``n_options`` in the first
            iterations so that options can be estimated.
        n_options: options of the default initial mixture (means drawn from ``N(init_mean,
            init_std^2 I)``, covariances ``option_cov_scale * init_std^2 I``).
        policy: an initial :class:`MixturePolicy` instead.
        reward_learner: as in :class:`REPS`.
        kappa_rel: relative overlap bound in (0, 1] (``kappa = kappa_rel * H_q``).
        kappa: a fixed absolute overlap bound (nats) instead of ``kappa_rel``.
        p_min: prune options with gating below this (default ``0.1 / n_options``).
        prune_min_ess: also prune options with fewer effective samples (None: off).
        option_min_ess: an option's covariance is re-estimated only with at least this
            many effective samples (default ``d + 2``); otherwise only its mean moves.
        option_cov_scale: the option covariance of the default mixture, relative to the
            prior's.
        xi_max: bound on ``xi`` (normalised units) of the dual solver.
        init_mean, init_std, seed, verbose: as in :class:`REPS`.

    Attributes:
        policy: the current :class:`MixturePolicy`.
        policy_update: the current iteration's :class:`HiREPSPolicyUpdate`.
        last_weights: (N,) sample weights of the latest update; ``last_joint_weights``
            (N, O) the joint weights the M-step used.
    """

    algorithm = "HiREPS"

    def __init__(
        self,
        env: Any,
        epsilon: float = 0.5,
        n_samples: int = 100,
        n_options: int = 100,
        policy: MixturePolicy | None = None,
        reward_learner: Any = None,
        *,
        kappa_rel: float = 0.8,
        kappa: float | None = None,
        p_min: float | None = None,
        prune_min_ess: float | None = None,
        option_min_ess: float | None = None,
        option_cov_scale: float = 0.25,
        xi_max: float = DEFAULT_XI_MAX,
        init_mean: Any = None,
        init_std: float = 1.0,
        seed: int | None = None,
        verbose: int = 0,
        contextual: bool | None = None,
    ) -> None:
        super().__init__(
            env,
            epsilon=epsilon,
            n_samples=n_samples,
            reward_learner=reward_learner,
            seed=seed,
            verbose=verbose,
            init_mean=init_mean,
            init_std=init_std,
        )
        if contextual:
            raise ConfigurationError("contextual: HiREPS here supports non-contextual tasks only")
        self.n_options = _check_int(n_options, "n_options", 1)
        self.kappa_rel = check_probability(kappa_rel, "kappa_rel", open_interval=False)
        if not self.kappa_rel > 0:
            raise ValueRangeError(f"kappa_rel: expected a number in (0, 1], got {kappa_rel}")
        self.kappa = None if kappa is None else check_positive(kappa, "kappa", strict=False)
        self.p_min = (
            0.1 / self.n_options if p_min is None else check_positive(p_min, "p_min", strict=False)
        )
        self.prune_min_ess = (
            None if prune_min_ess is None else check_positive(prune_min_ess, "prune_min_ess")
        )
        self.option_min_ess = (
            None if option_min_ess is None else check_positive(option_min_ess, "option_min_ess")
        )
        self.option_cov_scale = check_positive(option_cov_scale, "option_cov_scale")
        self.xi_max = check_positive(xi_max, "xi_max")
        if policy is None:
            if self._dim is None:
                raise ConfigurationError("env: needed when no policy is given")
            mean, cov = self._prior(self._dim)
            policy = MixturePolicy.from_prior(
                mean, cov, self.n_options, self.rng, self.option_cov_scale
            )
        elif not isinstance(policy, MixturePolicy):
            raise ConfigurationError(
                f"policy: expected a MixturePolicy, got {type(policy).__name__}"
            )
        if self._dim is not None and policy.dim != self._dim:
            raise ShapeError(
                f"policy: expected dimension {self._dim} (the env's action space), got {policy.dim}"
            )
        self._dim = policy.dim
        self.policy: MixturePolicy = policy
        self.last_joint_weights: np.ndarray | None = None
        self._checked_context = env is not None and bool(_trivial_observation_space(env))

    def _context_mode(self) -> bool | None:
        return False if self._checked_context else None

    def _sample(self, n: int, contexts: np.ndarray | None) -> np.ndarray:
        return self.policy.sample(n, self.rng)  # type: ignore[return-value]

    def _make_update(self, batch: _Batch) -> HiREPSPolicyUpdate:
        if not self._checked_context:
            S = batch.contexts
            assert S is not None
            if S.shape[1] > 0 and not np.all(S[0:1] == S):
                raise ConfigurationError(
                    "env: its reset observations (contexts) vary; HiREPS here is "
                    "non-contextual only (use REPS for contextual tasks)"
                )
            self._checked_context = True
            batch.contexts = None
        L = self.policy.log_responsibilities(batch.omegas)
        kappa = self.kappa if self.kappa is not None else self.kappa_rel * option_entropy(L)
        return HiREPSPolicyUpdate(L, self.epsilon, kappa, xi_max=self.xi_max)

    def _apply_update(
        self, update: HiREPSPolicyUpdate, rewards: np.ndarray, batch: _Batch
    ) -> dict[str, Any]:
        sol = update.solve(torch.from_numpy(np.asarray(rewards, dtype=np.float64)))
        joint = sol["joint"].numpy()
        self.last_weights = sol["weights"].numpy()
        self.last_joint_weights = joint
        self.policy.fit(batch.omegas, joint, min_ess=self.option_min_ess)
        self.policy.prune(self.p_min, self.prune_min_ess)
        return {
            "eta": float(sol["eta"]),
            "xi": float(sol["xi"]),
            "kappa": update.kappa,
            "n_options": self.policy.n_options,
        }

    def _policy_kl(self, old: Any, batch: _Batch) -> float:
        return self.policy.kl_mc(old, n=1024, seed=self.iteration)

    def predict(self, context: Any = None) -> np.ndarray:
        """The mean of the most probable option, (d,) (``context`` is ignored)."""
        return self.policy.mode_mean()

    def _config(self) -> dict[str, Any]:
        cfg = super()._config()
        cfg.update(
            n_options=self.n_options,
            kappa_rel=self.kappa_rel,
            kappa=self.kappa,
            p_min=self.p_min,
            prune_min_ess=self.prune_min_ess,
            option_min_ess=self.option_min_ess,
            option_cov_scale=self.option_cov_scale,
            xi_max=self.xi_max,
        )
        return cfg

    def _extra_state(self) -> dict[str, Any]:
        return {"checked_context": self._checked_context}

    def _set_extra_state(self, state: dict[str, Any]) -> None:
        self._checked_context = bool(state.get("checked_context", self._checked_context))

    @classmethod
    def _policy_from_state(cls, state: dict[str, Any]) -> Any:
        return MixturePolicy.from_state_dict(state)
