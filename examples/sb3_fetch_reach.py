"""PPO on Gymnasium-Robotics FetchReach-v4 (Dict observations) with a learned reward.

A goal-conditioned env: the observation is a dict (``observation``, ``achieved_goal``,
``desired_goal``). The outcome is the final gripper-to-goal offset,
``achieved_goal − desired_goal`` at the episode's end (3-D, metres;
:class:`arl_wrappers.outcomes.FinalGoalOffset`). The programmed rater
(:class:`arl_wrappers.NoisyOracle`) judges how far from the goal the gripper ended,
−100·‖offset‖ (centimetres) plus noise: the env's own return (−1 per step away from
the goal) is −50 for almost every early episode and would tell the GP nothing. The
printed true return is the env's own.
PPO with ``MultiInputPolicy`` trains on μ(o) at the episode's last step, written by
:class:`arl_wrappers.ActiveRewardCallback`. HER is not used: it recomputes rewards with
``env.compute_reward``, which a learned outcome reward replaces.

Measured (seed 0, 20k steps, about a minute here): true return -50 → -50 with 12
ratings — 20k PPO steps on a terminal reward do not reach FetchReach's goal yet; the
example shows Dict observations end to end, not a tuned agent.

Needs ``pip install gymnasium-robotics`` (1.4.2 works with mujoco 3.8.1).
Run: ``python examples/sb3_fetch_reach.py [--total-timesteps 20000]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.outcomes import FinalGoalOffset

gym.register_envs(gymnasium_robotics)


@dataclass
class Args:
    """PPO on FetchReach-v4 trained on a learned reward over the final goal offset."""

    total_timesteps: int = 20_000
    """PPO environment steps (all sub-envs together)"""
    n_envs: int = 4
    """sub-envs of the DummyVecEnv"""
    n_steps: int = 250
    """steps per sub-env per rollout (5 episodes of 50 steps; one iteration per rollout)"""
    batch_size: int = 250
    """PPO minibatch size"""
    noise_std: float = 1.0
    """std of the rater's noise, in centimetres"""
    kappa: float = 0.02
    """EPD's query threshold κ (nats)"""
    eval_episodes: int = 10
    """episodes of the deterministic policy evaluated on the true reward"""
    torch_threads: int = 1
    """torch threads"""
    seed: int = 0
    """seed of the envs, PPO, the oracle and the GP restarts"""


def final_distance_cm(episode: arl.Episode) -> float:
    """The rater's value of an episode: −100·‖achieved − desired goal‖ at the end."""
    return -100.0 * float(np.linalg.norm(episode.outcome))


def true_return(model: PPO, episodes: int, seed: int) -> float:
    """Mean FetchReach return (−steps away from the goal) of the deterministic policy."""
    env = gym.make("FetchReach-v4")
    env.reset(seed=seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(mean)


def main(args: Args) -> dict[str, float]:
    torch.set_num_threads(args.torch_threads)
    venv = make_vec_env(
        "FetchReach-v4",
        n_envs=args.n_envs,
        seed=args.seed,
        wrapper_class=arl.OutcomeWrapper,
        wrapper_kwargs={"outcome_fn": FinalGoalOffset()},
    )
    oracle = arl.NoisyOracle(final_distance_cm, noise_std=args.noise_std, seed=args.seed)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(outcome_dim=3, seed=args.seed), oracle, acquisition=EPD(args.kappa)
    )
    callback = arl.ActiveRewardCallback(learner, policy_update=REPSPolicyUpdate(0.5))
    model = PPO(
        "MultiInputPolicy", venv, n_steps=args.n_steps, batch_size=args.batch_size, seed=args.seed
    )
    before = true_return(model, args.eval_episodes, args.seed + 1000)
    print(f"initial policy: true return {before:.1f}")
    t0 = time.perf_counter()
    done, chunk = 0, 10 * args.n_envs * args.n_steps
    while done < args.total_timesteps:
        model.learn(
            min(chunk, args.total_timesteps - done),
            callback=callback,
            reset_num_timesteps=done == 0,
        )
        done = model.num_timesteps
        recent = [ep["r"] for ep in model.ep_info_buffer]
        print(
            f"steps {done:6d}  iteration {learner.iteration:3d}  true return (last "
            f"{len(recent)} episodes) {np.mean(recent):6.1f}  queries {learner.total_queries:3d}"
            f"  [{time.perf_counter() - t0:.0f} s]"
        )
    after = true_return(model, args.eval_episodes, args.seed + 1000)
    print(f"final policy:   true return {after:.1f}")
    print(f"queries used: {learner.total_queries} over {learner.iteration} iterations")
    venv.close()
    return {
        "initial_return": before,
        "final_return": after,
        "queries": float(learner.total_queries),
        "iterations": float(learner.iteration),
    }


if __name__ == "__main__":
    main(parse_args(Args))
