"""Maximum-entropy IRL from imperfect demonstrations (the baseline of Table 2).

Sample-based MaxEnt IRL on features of the via-point outcome, with REPS on the learned
reward; a user interaction (UI) is one demonstration.

Rationale and details: docs/experiments.md §2.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["MaxEntIRL", "outcome_features", "run_irl"]


def outcome_features(outcomes: Any, scale: Any = 1.0) -> np.ndarray:
    """``[|o| / s, (o / s)²]``: (N, d) outcomes -> (N, 2d) features."""
    o = np.asarray(outcomes, dtype=float) / np.asarray(scale, dtype=float)
    return np.concatenate([np.abs(o), o**2], axis=1)


def _logsumexp(x: np.ndarray) -> float:
    m = float(np.max(x))
    return m + float(np.log(np.sum(np.exp(x - m))))


class MaxEntIRL:
    """Sample-based MaxEnt IRL as a reward learner for the REPS agents (duck typed).

    Has the learner interface the agents call — ``update(episodes, policy_update)``
    (adds the iteration's rollouts to the background set and re-fits θ; never queries)
    and ``rewards_for(episodes)`` — plus ``total_queries`` = the number of
    demonstrations (the UIs).

    Args:
        demo_outcomes: ``(n, d)`` the demonstrations' outcomes.
        demo_omegas: ``(n, d_ω)`` their DMP weights.
        base: the initial search distribution q₀ (a ``GaussianPolicy``).
        l2: L2 penalty on θ.
    """

    def __init__(self, demo_outcomes: Any, demo_omegas: Any, base: Any, l2: float = 1e-2) -> None:
        self.demo_outcomes = np.asarray(demo_outcomes, dtype=float)
        self.demo_omegas = np.asarray(demo_omegas, dtype=float)
        self.base = base.copy()
        self.l2 = float(l2)
        self.scale: np.ndarray | None = None
        self.theta = np.zeros(2 * self.demo_outcomes.shape[1])
        self.policies: list[Any] = []
        self.bg_omegas: list[np.ndarray] = []
        self.bg_outcomes: list[np.ndarray] = []
        self.policy_fn: Any = None
        self.total_queries = int(self.demo_outcomes.shape[0])
        self.model = None

    def fit(self) -> np.ndarray:
        """Maximise the importance-sampled MaxEnt log-likelihood; returns θ."""
        from scipy.optimize import minimize

        omegas = np.concatenate([*self.bg_omegas, self.demo_omegas])
        outcomes = np.concatenate([*self.bg_outcomes, self.demo_outcomes])
        if self.scale is None:
            self.scale = np.maximum(np.std(outcomes, axis=0), 1e-6)
        F = outcome_features(outcomes, self.scale)
        Fd = outcome_features(self.demo_outcomes, self.scale).mean(axis=0)
        logq = np.stack([p.log_prob(omegas) for p in self.policies] or [self.base.log_prob(omegas)])
        log_mix = np.array([_logsumexp(col) for col in logq.T]) - np.log(logq.shape[0])
        log_w = self.base.log_prob(omegas) - log_mix

        def nll(theta: np.ndarray) -> tuple[float, np.ndarray]:
            a = F @ theta + log_w
            lz = _logsumexp(a)
            p = np.exp(a - lz)
            val = -(Fd @ theta - lz) + self.l2 * theta @ theta
            grad = -(Fd - p @ F) + 2.0 * self.l2 * theta
            return float(val), grad

        res = minimize(nll, self.theta, jac=True, method="L-BFGS-B")
        self.theta = np.asarray(res.x)
        return self.theta

    def reward(self, outcomes: Any) -> np.ndarray:
        """Learned reward ``θᵀ f(o)``: (N, d) -> (N,)."""
        assert self.scale is not None
        return outcome_features(np.atleast_2d(outcomes), self.scale) @ self.theta

    def update(self, episodes: Sequence[Any], policy_update: Any = None) -> list[Any]:
        """Add the iteration's rollouts to the background set and re-fit θ."""
        self.bg_omegas.append(np.stack([np.asarray(ep.replay.actions[0]) for ep in episodes]))
        self.bg_outcomes.append(np.stack([np.asarray(ep.outcome) for ep in episodes]))
        self.policies.append(self.policy_fn().copy() if self.policy_fn else self.base)
        self.fit()
        return []

    def rewards_for(self, episodes: Sequence[Any]) -> np.ndarray:
        """``(N,)`` learned rewards of the episodes."""
        return self.reward(np.stack([np.asarray(ep.outcome) for ep in episodes]))


def run_irl(task: Any, exp: Any, method: Any, seed: int, quick: bool) -> list[dict[str, Any]]:
    """MaxEnt IRL from ``method.max_queries`` demonstrations (None: 10), then REPS on
    its reward.

    Raises:
        ValueRangeError: ``max_queries`` is not None or an int >= 1.
    """
    from arl_envs.via_points import imperfect_demonstrations
    from arl_wrappers._validation import check_int
    from arl_wrappers.errors import ValueRangeError
    from arl_wrappers.experiments.training import train_agent
    from arl_wrappers.policy_search import GaussianPolicy

    env = task.make_env()
    k = int(env.n_via_points)
    # None: the default; 0 or less is refused (it is not "the default")
    n_demos = check_int(
        10 if method.max_queries is None else method.max_queries,
        "max_queries",
        error=ValueRangeError,
    )
    demos = imperfect_demonstrations(n_demos, k, seed=seed, env=env)
    d = env.action_space.shape[0]
    mean, std = task.init(d)
    base = GaussianPolicy(mean, std**2 * np.eye(d), diagonal=True)
    learner = MaxEntIRL(demos.outcomes, demos.omegas, base, l2=float(method.params.get("l2", 1e-2)))
    records, agent = train_agent(task, exp, method, seed, quick, learner, env=env, hook=learner)
    for r in records:
        r["total_queries"] = n_demos
        r["demo_mean_reward"] = float(np.mean(demos.rewards))
    return records
