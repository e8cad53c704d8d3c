"""What REPS and HiREPS share: sampling, rollouts, the reward learner, save/load."""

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
from scipy.linalg import solve_triangular
from scipy.optimize import brentq

from arl_wrappers._atomic import atomic_open
from arl_wrappers._validation import as_matrix, as_vector, check_int, check_positive
from arl_wrappers.episode import Episode, Replay
from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.logger import make_logger
from arl_wrappers.policy_search.policies import (
    GaussianPolicy,
    LinearGaussianPolicy,
)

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


@dataclass
class _Unfinished:
    """An iteration whose batch was collected but which has not finished (the learner's
    update, ``rewards_for`` or the policy update raised: Ctrl-C, an oracle's error).

    The next iteration continues it with the same samples and episodes instead of
    drawing new ones (episode ids are per iteration: new samples under the same ids
    would contradict the answers already stored about these).

    Attributes:
        batch: the collected samples.
        update: the policy update built from them (``_make_update``: built once, it
            may decide the agent's context mode).
        episodes: the Episodes handed to the reward learner (built on first use).
        n_queries: the queries of the iteration once its rating step returned (the
            learner's update is then not run again), else None.
        stored: an answer of the iteration may be stored (the batch must be kept).
        seconds: the time the failed attempts spent.
    """

    batch: _Batch
    update: Any
    episodes: list[Episode] | None = None
    n_queries: int | None = None
    stored: bool = False
    seconds: float = 0.0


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


def _check_context(s: np.ndarray, first: np.ndarray | None, i: int) -> None:
    """Refuse a reset observation (the context, flattened (k,)) of episode ``i`` that is
    not finite or not the size of the first one's (``first``), before the agent uses it."""
    if first is not None and s.shape != first.shape:
        raise ShapeError(
            f"env: reset() observation of episode {i} has {s.size} values, the first "
            f"episode's had {first.size}"
        )
    if not np.all(np.isfinite(s)):
        raise ValueRangeError(f"env: reset() observation of episode {i} is not finite")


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
    """The trust-region family: ``(mean, cov)`` for multiplier ``nu`` (policy_search.md §1.4)."""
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
    """Shared loop of :class:`REPS` and :class:`HiREPS` (docs/policy_search.md §1.1)."""

    algorithm = "episodic"
    policy: Any
    #: saved config keys that only describe how the default initial policy is built:
    #: :meth:`load` passes the saved policy instead and restores these afterwards
    _prior_keys: tuple[str, ...] = ("init_mean", "init_std")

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
        init_std: float | None,
    ) -> None:
        self.env = env
        self._dim = None if env is None else _action_dim(env)
        self.epsilon = check_positive(epsilon, "epsilon")
        self.n_samples = check_int(n_samples, "n_samples", 2, error=ValueRangeError)
        self.reward_learner = _check_learner(reward_learner)
        if seed is not None:
            seed = check_int(seed, "seed", 0, error=ValueRangeError)
        self.seed = seed
        self.verbose = check_int(verbose, "verbose", 0, error=ValueRangeError)
        self.init_std = 1.0 if init_std is None else check_positive(init_std, "init_std")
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
        #: the iteration in progress that an exception interrupted (continued next)
        self._unfinished: _Unfinished | None = None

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
            if mode is not False:
                _check_context(s, contexts_l[0] if contexts_l else None, i)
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

    def _episodes(self, batch: _Batch, k: int) -> list[Episode]:
        """The Episodes of iteration ``k``'s ``batch`` for the reward learner."""
        assert batch.outcomes is not None
        env_id = getattr(getattr(self.env, "spec", None), "id", None)
        return [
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

    def _learner_update(self, pending: _Unfinished) -> int:
        """``reward_learner.update`` over the pending iteration's episodes; its number
        of queries.

        When it raises, the batch is kept for the next iteration (which hands the same
        episodes again, so the learner continues its iteration), unless nothing of it
        can have been stored and the learner refused it (an :class:`ARLError`, e.g. an
        invalid outcome): then the next iteration draws a new batch, as the same one
        may be refused again. A learner whose iteration counter moved on although the
        call raised (a failed progress write after the iteration) has taken the
        iteration: it is not updated again.
        """
        learner = self.reward_learner
        assert pending.episodes is not None
        answers = getattr(learner, "total_queries", None)
        iteration = getattr(learner, "iteration", None)
        try:
            queries = learner.update(pending.episodes, policy_update=pending.update)
        except BaseException as exc:
            if answers is None or getattr(learner, "total_queries", None) != answers:
                pending.stored = True
            if iteration is not None and getattr(learner, "iteration", None) != iteration:
                log = getattr(learner, "last_log", None)
                pending.n_queries = len(getattr(log, "queries", None) or [])
            elif isinstance(exc, ARLError) and not pending.stored:
                self._unfinished = None
            raise
        return len(queries) if queries is not None else 0

    def _train_iteration(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        k = self.iteration
        pending = self._unfinished
        if pending is None:
            batch = self._collect()
            pending = _Unfinished(batch, self._make_update(batch))
            self._unfinished = pending
        batch, update = pending.batch, pending.update
        self.policy_update = update
        record: dict[str, Any] = {"iteration": k}
        try:
            if self.reward_learner is not None:
                if pending.episodes is None:
                    pending.episodes = self._episodes(batch, k)
                episodes = pending.episodes
                if pending.n_queries is None:
                    pending.n_queries = self._learner_update(pending)
                n_queries = pending.n_queries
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
                if pending.n_queries is None:
                    pending.n_queries = self.n_samples  # vanilla REPS rates every sample
                    self.total_queries += pending.n_queries
                n_queries = pending.n_queries
                record["learned_reward"] = None
            old = self.policy.copy()
            extra = self._extra_state()
            try:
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
            except BaseException:
                self.policy = old  # a retry updates the policy the batch was drawn from
                self._set_extra_state(extra)
                raise
        except BaseException:
            if self._unfinished is pending:
                pending.seconds += time.perf_counter() - t0
            raise
        self._unfinished = None
        self.iteration += 1
        self.num_episodes += self.n_samples
        record["episodes"] = self.num_episodes
        record["seconds"] = pending.seconds + time.perf_counter() - t0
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

        An iteration interrupted after its samples were drawn (Ctrl-C or an exception
        in the reward learner's update, ``rewards_for`` or the policy update) is
        continued by the next call: the same samples, handed to the reward learner as
        the same episodes (its stored answers stay about them), and the policy as it
        was before the interrupted policy update. Only a batch the learner refused
        before storing any answer of it (an :class:`~arl_wrappers.errors.ARLError`,
        e.g. an invalid outcome) is drawn anew.
        """
        total = check_int(total_episodes, "total_episodes", 1, error=ValueRangeError)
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

    def _restore_prior(self, saved: dict[str, Any]) -> None:
        """Set the saved :attr:`_prior_keys` that :meth:`load` kept from the constructor."""
        if "init_mean" in saved:
            v = saved["init_mean"]
            self.init_mean = None if v is None else as_vector(v, "init_mean")
        if "init_std" in saved:
            self.init_std = check_positive(saved["init_std"], "init_std")

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`_extra_state` saved."""

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write config, policy, counters, generator state and history as JSON.

        The env, the reward learner (it has its own store) and the logger are not saved.
        The batch of an iteration an exception interrupted is saved: the loaded agent
        continues it (the same samples and episode ids).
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
            "unfinished": self._unfinished_state(),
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
        # the saved policy replaces the default initial one: its prior settings are not
        # constructor arguments next to it (refused there), only restored attributes
        prior = {k: config.pop(k) for k in cls._prior_keys if k in config}
        config.update(overrides)
        policy = cls._policy_from_state(doc["policy"])
        agent = cls(env, policy=policy, reward_learner=reward_learner, **config)
        agent._restore_prior(prior)
        counters = doc["counters"]
        agent.iteration = int(counters["iteration"])
        agent.num_episodes = int(counters["num_episodes"])
        agent.total_queries = int(counters["total_queries"])
        agent.episode_prefix = str(counters.get("episode_prefix", ""))  # "": older files
        agent.rng.bit_generator.state = doc["rng"]
        agent.history = list(doc.get("history", []))
        agent._set_extra_state(doc.get("extra", {}))
        agent._load_unfinished(doc.get("unfinished"))
        return agent

    def _unfinished_state(self) -> dict[str, Any] | None:
        """The interrupted iteration's batch for :meth:`save` (None: there is none)."""
        pending = self._unfinished
        if pending is None:
            return None
        b = pending.batch
        return {
            "omegas": b.omegas,
            "contexts": b.contexts,
            "outcomes": b.outcomes,
            "rewards": b.rewards,
            "seeds": b.seeds,
            "n_queries": pending.n_queries,
            "stored": pending.stored,
            "seconds": pending.seconds,
        }

    def _load_unfinished(self, state: Any) -> None:
        """Restore what :meth:`_unfinished_state` saved: the next iteration continues
        the saved batch (its policy update is built again from it)."""
        if not isinstance(state, dict):
            return
        N = self.n_samples
        omegas = as_matrix(state["omegas"], "state['unfinished']['omegas']")
        if omegas.shape[0] != N:
            raise ShapeError(f"state['unfinished']['omegas']: expected {N} rows")
        contexts, outcomes = state.get("contexts"), state.get("outcomes")
        seeds = state.get("seeds")
        batch = _Batch(
            omegas,
            None if contexts is None else as_matrix(contexts, "state['unfinished']['contexts']"),
            None if outcomes is None else as_matrix(outcomes, "state['unfinished']['outcomes']"),
            as_vector(state["rewards"], "state['unfinished']['rewards']", length=N),
            None if seeds is None else [int(v) for v in seeds],
        )
        n_queries = state.get("n_queries")
        self._unfinished = _Unfinished(
            batch,
            self._make_update(batch),
            n_queries=None if n_queries is None else int(n_queries),
            stored=bool(state.get("stored", True)),
            seconds=float(state.get("seconds", 0.0)),
        )

    @classmethod
    def _policy_from_state(cls, state: dict[str, Any]) -> Any:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(epsilon={self.epsilon}, n_samples={self.n_samples}, "
            f"iteration={self.iteration}, reward_learner={type(self.reward_learner).__name__})"
        )
