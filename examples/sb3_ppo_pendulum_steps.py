"""PPO on Pendulum-v1 from episode ratings, with a dense learned reward: the one line.

``arl.ActiveRewardWrapper(env, learner=learner)`` with a learner on a
:class:`arl_wrappers.StepRewardModel` needs no outcome function: it records the
default step features ψ_t (the flattened observation and action), asks the oracle to
rate whole episodes — chosen by EPD once every ``update_every`` episodes — and gives
PPO the posterior mean of the latent per-step reward μ_f(ψ_t) at every step. The
oracle is :class:`arl_wrappers.NoisyOracle` on Pendulum's true return (σ = 20); PPO
uses RL-Zoo's Pendulum settings.

Not measured at its full budget here; the peer benchmark's ``step-flat`` arm (the same
model and default features, 4 sub-envs through the SB3 callback, 98k steps) reached
−162.5 ± 8.7 over 3 seeds with 12.7 ratings.

Run: ``python examples/sb3_ppo_pendulum_steps.py [--total-timesteps 100000]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy

import arl_wrappers as arl
from arl_wrappers.args import parse_args


@dataclass
class Args:
    """PPO on Pendulum-v1 with a dense reward learned from episode ratings."""

    total_timesteps: int = 100_000
    """PPO environment steps"""
    n_steps: int = 4096
    """PPO rollout length"""
    update_every: int = 20
    """finished episodes per learner iteration (query loop and refit)"""
    max_queries: int = 30
    """rating budget"""
    noise_std: float = 20.0
    """std of the oracle's rating noise (return units; Pendulum returns ~ -1600..-100)"""
    eval_episodes: int = 10
    """episodes of the deterministic policy evaluated on the true reward"""
    torch_threads: int = 1
    """torch threads"""
    seed: int = 0
    """seed of the env, PPO, the oracle and the GP"""


def main(args: Args) -> dict[str, float]:
    torch.set_num_threads(args.torch_threads)
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    learner = arl.ActiveRewardLearner(
        arl.StepRewardModel(seed=args.seed), oracle, max_queries=args.max_queries
    )
    env = arl.ActiveRewardWrapper(
        gym.make("Pendulum-v1"), learner=learner, update_every=args.update_every
    )
    env.reset(seed=args.seed)
    agent = PPO(
        "MlpPolicy",
        env,
        n_steps=args.n_steps,
        batch_size=64,
        gamma=0.9,
        gae_lambda=0.95,
        n_epochs=10,
        learning_rate=1e-3,
        use_sde=True,
        sde_sample_freq=4,
        seed=args.seed,
    )
    agent.learn(args.total_timesteps)
    test = gym.make("Pendulum-v1")
    test.reset(seed=args.seed + 1000)
    mean, _ = evaluate_policy(agent, test, n_eval_episodes=args.eval_episodes, deterministic=True)
    print(f"final policy: true return {mean:.1f}")
    print(f"queries used: {learner.total_queries} over {learner.iteration} iterations")
    return {
        "final_return": float(mean),
        "queries": float(learner.total_queries),
        "iterations": float(learner.iteration),
    }


if __name__ == "__main__":
    main(parse_args(Args))
