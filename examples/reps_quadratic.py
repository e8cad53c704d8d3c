"""REPS learns from a few noisy expert ratings (EPD) instead of a reward function.

The task is a synthetic episodic bandit: one step is one "rollout" with parameters
ω ∈ R^d, and its outcome is ω itself. The expert's hidden reward is
R(o) = 100 (1 − ‖o − g‖²); the programmed expert (:class:`arl_wrappers.NoisyOracle`)
rates it with Gaussian noise. The REPS agent never sees R: an
:class:`arl_wrappers.ActiveRewardLearner` with the EPD acquisition decides, once per
iteration, which samples to ask about (with the agent's exact REPS update as the policy
update EPD compares), and the agent trains on the GP's posterior mean μ(o). Vanilla
REPS would need a rating for every sample.

Run: ``python examples/reps_quadratic.py [--dim 3] [--iterations 15] [--samples 20]``
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD
from arl_wrappers.args import parse_args
from arl_wrappers.policy_search import REPS


class QuadraticTask(gym.Env):
    """Episodic bandit: action ω (d,), reward R(ω), ``info["outcome"] = ω``."""

    def __init__(self, goal: np.ndarray) -> None:
        self.goal = np.asarray(goal, dtype=np.float64)
        d = self.goal.shape[0]
        self.action_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.observation_space = spaces.Box(0.0, 0.0, (1,), np.float64)  # no context

    def reward(self, outcome: np.ndarray) -> float:
        """The expert's hidden reward 100 (1 − ‖o − g‖²)."""
        return 100.0 * (1.0 - float(np.sum((outcome - self.goal) ** 2)))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(1), {}

    def step(self, action):
        omega = np.asarray(action, dtype=np.float64)
        return np.zeros(1), self.reward(omega), True, False, {"outcome": omega.copy()}


@dataclass
class Args:
    """REPS + active reward learning (EPD) on a synthetic quadratic task."""

    dim: int = 3
    """dimension d of the parameters ω (and of the outcome)"""
    iterations: int = 15
    """REPS iterations"""
    samples: int = 20
    """episodes (samples) per iteration"""
    epsilon: float = 0.5
    """REPS KL bound ε (nats)"""
    kappa: float = 0.02
    """EPD query threshold κ: ask when the expected policy divergence is at least κ"""
    noise_std: float = 2.0
    """std of the oracle's rating noise (rating units)"""
    m_step: str = "trust_region"
    """REPS M-step: "ml" (weighted ML) or "trust_region" (Gaussian KL kept <= ε)"""
    store: str = ""
    """SQLite file for the ratings ("" keeps them in memory)"""
    seed: int = 0
    """seed of the agent, the goal and the oracle"""


def main(args: Args) -> list[dict[str, Any]]:
    """Train and print true reward and cumulative queries per iteration; return history."""
    rng = np.random.default_rng(args.seed)
    goal = rng.uniform(-1.0, 1.0, size=args.dim)
    env = QuadraticTask(goal)
    oracle = arl.NoisyOracle(lambda ep: env.reward(ep.outcome), args.noise_std, seed=args.seed)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(args.dim),
        oracle,
        acquisition=EPD(kappa=args.kappa, epsilon=args.epsilon),
        store=args.store or None,
    )
    agent = REPS(
        env,
        epsilon=args.epsilon,
        n_samples=args.samples,
        reward_learner=learner,
        m_step=args.m_step,
        seed=args.seed,
    )

    def report(loc: dict[str, Any]) -> None:
        rec = loc["record"]
        mean_r = env.reward(agent.predict())
        print(
            f"iter {rec['iteration']:2d}  true R(samples) {rec['true_reward']:8.2f}  "
            f"true R(mean) {mean_r:7.2f}  learned R {rec['learned_reward']:8.2f}  "
            f"queries {rec['queries']:2d} (total {rec['total_queries']:3d} of "
            f"{rec['episodes']} samples)"
        )

    agent.learn(args.iterations * args.samples, callback=report)
    return agent.history


if __name__ == "__main__":
    main(parse_args(Args))
