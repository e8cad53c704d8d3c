"""Episodic policy-search agents: REPS / contextual REPS and HiREPS, with reward learning.

Each iteration samples parameter vectors from the search distribution, rolls each out
as one episode, weights the returns (the env's, or a reward learner's mu(o)) and refits
the distribution.

Rationale and details: docs/policy_search.md §1 (the loop, the env contract, the
M-steps, the logged keys); equations in docs/algorithms.md §5-§8.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from scipy.linalg import solve_triangular

from arl_wrappers._validation import (
    as_matrix,
    as_vector,
    check_int,
    check_positive,
    check_probability,
)
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.creps import _whiten_features
from arl_wrappers.policy_search.episodic_agent import (
    _M_STEPS,
    _MAX_MIN_STD,
    _NOISY_NEFF_PER_DIM,
    _PATH_RATE,
    _Batch,
    _bisect_nu,
    _cov_step,
    _EpisodicAgent,
    _interpolate,
    _positive_number,
    _rebuild,
    _trivial_observation_space,
)
from arl_wrappers.policy_search.hireps import (
    DEFAULT_XI_MAX,
    HiREPSPolicyUpdate,
    MixturePolicy,
    option_entropy,
)
from arl_wrappers.policy_search.policies import (
    GaussianPolicy,
    LinearGaussianPolicy,
    gaussian_kl,
)
from arl_wrappers.policy_search.reps_update import (
    _FEATURES,
    REPSUpdate,
    linear_features,
    quadratic_features,
    rank_one_kl,
)

__all__ = [
    "REPS",
    "HiREPS",
    "REPSUpdate",
    "linear_features",
    "rank_one_kl",
    "quadratic_features",
]


#: the m_steps that bound the mean step by ``mean_epsilon`` and the covariance step by
#: ``cov_epsilon`` (the others ignore both)
_BOUNDED_M_STEPS = ("decoupled", "adaptive")
#: the default ``cov_epsilon`` (nats)
_DEFAULT_COV_EPSILON = 0.1


def _check_no_prior(policy: Any, init_mean: Any, init_std: Any) -> None:
    """Refuse ``init_mean`` / ``init_std`` next to a ``policy`` (they would be ignored)."""
    if policy is None:
        return
    given = [
        name for name, v in (("init_mean", init_mean), ("init_std", init_std)) if v is not None
    ]
    if given:
        raise ConfigurationError(
            f"{given[0]}: only sets the default initial policy N(init_mean, init_std^2 I); "
            f"with policy= given it would be ignored (leave {' and '.join(given)} out, or "
            "build the policy with that mean and covariance)"
        )


# --------------------------------------------------------------------------------------
# REPS / C-REPS
# --------------------------------------------------------------------------------------


class REPS(_EpisodicAgent):
    """Episodic REPS, or contextual REPS (C-REPS), optionally with a reward learner.

    Args:
        env: the episodic env (docs/policy_search.md §1); None only with ``policy`` (predict-only).
        epsilon: the KL bound ε (nats), > 0; keep it well below ``log n_samples``.
        n_samples: samples (episodes) per iteration, >= 2.
        policy: the initial search distribution, a :class:`GaussianPolicy` (episodic)
            or :class:`LinearGaussianPolicy` (contextual); default ``N(init_mean,
            init_std^2 I)`` (``init_mean`` / ``init_std`` are refused next to a policy).
        reward_learner: an :class:`~arl_wrappers.ActiveRewardLearner` (or any object with
            ``update(episodes, policy_update=...)`` and ``rewards_for(episodes)``);
            None trains on the env's reward.
        contextual: True (C-REPS), False (REPS), None (decide; docs/policy_search.md §1.3).
        value_features: C-REPS baseline features: ``"quadratic"``, ``"linear"`` or a
            callable ``(N, k) -> (N, m)``.
        m_step: ``"adaptive"`` (default: weighted ML whose covariance step is KL-bounded
            by ``cov_epsilon`` while the mean keeps moving or the estimate is noisy),
            ``"decoupled"`` (the same bound at every iteration), ``"ml"`` (plain
            weighted ML, the paper's update and the default before) or
            ``"trust_region"`` (joint KL bound ``epsilon``); see docs/policy_search.md §1.
        cov_epsilon: ``m_step="adaptive"/"decoupled"``: bound (nats, > 0) on the
            covariance part of the step, ``KL(N(mu, Sigma_new) || N(mu, Sigma_old))``.
            The default 0.1 keeps REPS exploring when the optimum lies many standard
            deviations from the initial mean (``benchmarks/reps_exploration.py``).
            Another value is refused with the other m_steps (which would ignore it).
        mean_epsilon: ``m_step="adaptive"/"decoupled"``: bound (nats, > 0) on the mean
            part, ``0.5 (mu_new - mu_old)^T Sigma_old^-1 (mu_new - mu_old)`` (for C-REPS
            averaged over the sampled contexts); None (default): the ML mean. Refused
            with the other m_steps (which would ignore it).
        entropy_rate: any ``m_step``: the entropy may fall by at most ``entropy_rate *
            d`` nats per iteration (MORE's entropy bound in per-dimension units: the
            geometric-mean std shrinks by at most ``exp(-entropy_rate)``), enforced by
            scaling the covariance; None (default): off.
        min_std: any ``m_step``: floor on the standard deviation along every principal
            axis of the covariance (units of ``omega``, > 0); None (default): off.
        init_mean: (d,) mean of the default initial policy (zeros if None); only
            without ``policy``.
        init_std: std of the default initial policy (1.0 if None); only without
            ``policy``.
        seed: seed of the agent's generator (samples and reset seeds).
        verbose: 1 prints the logged table every iteration.

    Attributes:
        policy: the current search distribution.
        policy_update: the current iteration's :class:`REPSUpdate` (None before).
        last_weights: (N,) the weights of the latest update.
        history: one dict per iteration (docs/policy_search.md §1).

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
        cov_epsilon: float = _DEFAULT_COV_EPSILON,
        mean_epsilon: float | None = None,
        entropy_rate: float | None = None,
        min_std: float | None = None,
        init_mean: Any = None,
        init_std: float | None = None,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        _check_no_prior(policy, init_mean, init_std)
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
        if mean_epsilon is not None and m_step not in _BOUNDED_M_STEPS:
            raise ConfigurationError(
                f"mean_epsilon: bounds the mean step of m_step='adaptive'/'decoupled' only; "
                f"m_step={m_step!r} would ignore it (leave mean_epsilon out)"
            )
        cov_eps = _positive_number(cov_epsilon, "cov_epsilon", optional=False)
        assert cov_eps is not None
        if cov_eps != _DEFAULT_COV_EPSILON and m_step not in _BOUNDED_M_STEPS:
            raise ConfigurationError(
                f"cov_epsilon: bounds the covariance step of m_step='adaptive'/'decoupled' "
                f"only; m_step={m_step!r} would ignore it (leave cov_epsilon out)"
            )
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
        """First iteration: with ``contextual=None`` decide from the sampled contexts;
        a contextual agent's ``GaussianPolicy`` becomes a ``LinearGaussianPolicy``."""
        S = batch.contexts
        why = "the agent is contextual"
        if self.contextual is None:
            assert S is not None
            self.contextual = bool(S.shape[1] > 0 and not np.all(S[0:1] == S))
            why = "the contexts vary"
            if not self.contextual:
                batch.contexts = None
        pol = self.policy
        if self.contextual and isinstance(pol, GaussianPolicy):
            assert S is not None
            if pol.diagonal:
                warnings.warn(
                    f"policy: {why}, so the diagonal GaussianPolicy becomes a "
                    "LinearGaussianPolicy, whose covariance is full (pass "
                    "contextual=False to keep the context-free diagonal policy)",
                    UserWarning,
                    stacklevel=4,
                )
            self.policy = LinearGaussianPolicy(pol.mean, np.zeros((pol.dim, S.shape[1])), pol.cov)

    def _make_update(self, batch: _Batch) -> REPSUpdate:
        self._decide(batch)
        if self.contextual:
            assert batch.contexts is not None
            F = self._features(batch.contexts)
            self._check_feature_rank(F)
            return REPSUpdate(self.epsilon, self.n_samples, F)
        return REPSUpdate(self.epsilon, self.n_samples)

    def _check_feature_rank(self, F: np.ndarray) -> None:
        """Refuse value features (N, k) whose centred rank is N - 1: C-REPS's
        constraint sum_i w_i phi(s_i) = mean phi then leaves only the uniform weights,
        and the agent would learn nothing."""
        N = F.shape[0]
        rank = _whiten_features(torch.as_tensor(F, dtype=torch.float64))[0].shape[1]
        if rank >= N - 1:
            name = self.value_features if isinstance(self.value_features, str) else "callable"
            raise ConfigurationError(
                f"value_features: the {name!s} features of the {N} contexts have rank {rank} "
                f"after centring, so C-REPS's feature constraint leaves only uniform weights "
                f"and nothing would be learned; use n_samples > {rank + 1} or fewer features"
            )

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
        covariance estimate is noisy (docs/policy_search.md §1). The two parts add up:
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
                saved = json.load(fh).get("config", {})
            saved_vf = saved.get("value_features", "quadratic")
            saved_m_step = saved.get("m_step")
            saved_eps = {key: saved.get(key) for key in ("mean_epsilon", "cov_epsilon")}
        except (OSError, json.JSONDecodeError, AttributeError):
            saved_vf, saved_m_step, saved_eps = "quadratic", None, {}
        if saved_vf is None and "value_features" not in overrides:
            raise ConfigurationError(
                "value_features: the agent was saved with a callable value_features; pass it "
                "again to load()"
            )
        if overrides.get("m_step", saved_m_step) not in (None, *_BOUNDED_M_STEPS):
            # a saved mean_epsilon / cov_epsilon that this m_step ignores (a file from
            # before they were refused, or m_step overridden): drop them, not the file
            unused = {"mean_epsilon": None, "cov_epsilon": _DEFAULT_COV_EPSILON}
            for key, default in unused.items():
                value = saved_eps.get(key)
                if value is not None and value != default and key not in overrides:
                    overrides = {**overrides, key: default}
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
            init_std^2 I)``, covariances ``option_cov_scale * init_std^2 I``); None
            (default): the policy's option count with ``policy``, else 100. With
            ``policy`` it must equal the policy's count.
        policy: an initial :class:`MixturePolicy` instead (``init_mean`` / ``init_std``
            are then refused).
        reward_learner: as in :class:`REPS`.
        kappa_rel: relative overlap bound in (0, 1] (``kappa = kappa_rel * H_q``).
        kappa: a fixed absolute overlap bound (nats) instead of ``kappa_rel``.
        p_min: prune options with gating below this (default ``0.1 / n_options``, the
            option count of the initial mixture).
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
    _prior_keys = (*_EpisodicAgent._prior_keys, "n_options")

    def __init__(
        self,
        env: Any,
        epsilon: float = 0.5,
        n_samples: int = 100,
        n_options: int | None = None,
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
        init_std: float | None = None,
        seed: int | None = None,
        verbose: int = 0,
        contextual: bool | None = None,
    ) -> None:
        _check_no_prior(policy, init_mean, init_std)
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
        if n_options is not None:
            n_options = check_int(n_options, "n_options", 1, error=ValueRangeError)
        if isinstance(policy, MixturePolicy):
            if n_options is not None and n_options != policy.n_options:
                raise ConfigurationError(
                    f"n_options: expected the given policy's {policy.n_options} options, got "
                    f"{n_options} (leave n_options out with a policy)"
                )
            n_options = policy.n_options
        self.n_options: int = 100 if n_options is None else n_options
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

    def _restore_prior(self, saved: dict[str, Any]) -> None:
        super()._restore_prior(saved)
        if "n_options" in saved:  # the initial count (the saved policy may have pruned)
            self.n_options = check_int(saved["n_options"], "n_options", 1, error=ValueRangeError)

    def _extra_state(self) -> dict[str, Any]:
        return {"checked_context": self._checked_context}

    def _set_extra_state(self, state: dict[str, Any]) -> None:
        self._checked_context = bool(state.get("checked_context", self._checked_context))

    @classmethod
    def _policy_from_state(cls, state: dict[str, Any]) -> Any:
        return MixturePolicy.from_state_dict(state)
