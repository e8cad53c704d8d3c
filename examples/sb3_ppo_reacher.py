"""PPO on MuJoCo Reacher-v5 without its reward function: a GP reward over episode outcomes.

The agent never sees Reacher's reward. Each sub-env is wrapped with
:class:`arl_wrappers.OutcomeWrapper`; once per PPO rollout the
:class:`arl_wrappers.ActiveRewardCallback` hands the rollout's episodes to the
learner, which asks a programmed expert — :class:`arl_wrappers.NoisyOracle` rating the
episode's true return with Gaussian noise — about the few episodes EPD deems worth it;
PPO then trains on the sparse terminal reward μ(o) written into its rollout buffer.

The outcome, read from Reacher's own per-step info keys, is 2-D:
o = (mean over the episode of ``reward_dist`` = −‖fingertip − target‖ (metres),
Σ over the episode of ``reward_ctrl`` = −Σ‖a‖²). Why: the paper's premise is that
a rating is a (noisy) function of the outcome. Here the rated true return is
exactly 50·o₁ + o₂, so the GP only has to discover a smooth map in two dimensions —
a handful of ratings pin it down, and EPD stops asking once another rating would not
move the policy update. The final fingertip-to-target vector alone (also 2-D) does
not explain the rating of an exploring policy: the path and the control cost
(weight 1 in Reacher-v5) dominate the return. Measured (seed 0): with it, PPO's default
settings asked 227 ratings and the deterministic policy got worse (-11.9 → -17.5);
with the control cost added (3-D) it stayed flat at 10 ratings; with the settings
below and the 3-D outcome, -11.8 → -11.3 at 34 ratings.

Three PPO settings suit a terminal outcome reward: the episode's time-limit end is
the true end of what is rated, so the callback does not bootstrap V there
(``bootstrap_truncated=False``); ``TimeAwareObservation`` lets V see the time left
before the reward; ``log_std_init=-1`` starts with less control noise.

Measured (seed 0, defaults, 2 minutes on an idle 2-core machine): the deterministic
policy's true return went from -12.06 ± 4.91 to -8.06 ± 2.49 (30 episodes each) with
7 ratings over 147 iterations (150k steps: -9.12 ± 2.33, the same 7 ratings).

Run: ``python examples/sb3_ppo_reacher.py [--total-timesteps 300000]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.outcomes import Concat, info_mean, info_sum

#: o = (mean −‖fingertip − target‖ (m), Σ −‖a‖²) over a Reacher-v5 episode (50 steps).
OUTCOME = Concat(info_mean("reward_dist"), info_sum("reward_ctrl"))


@dataclass
class Args:
    """PPO on Reacher-v5 trained on a learned reward (EPD + a noisy oracle)."""

    total_timesteps: int = 300_000
    """PPO environment steps (all sub-envs together)"""
    n_envs: int = 4
    """sub-envs of the DummyVecEnv"""
    n_steps: int = 512
    """steps per sub-env per rollout (one learner iteration per rollout)"""
    batch_size: int = 128
    """PPO minibatch size"""
    noise_std: float = 1.0
    """std of the oracle's rating noise, in return units (Reacher returns span about -60..-4)"""
    kappa: float = 0.02
    """EPD's query threshold κ (nats)"""
    epsilon: float = 0.5
    """KL bound ε of the surrogate episodic-REPS policy update EPD scores with"""
    eval_episodes: int = 30
    """episodes of the deterministic policy evaluated on the true reward, before and after"""
    store: str = ""
    """SQLite rating store path (empty: ratings kept in memory)"""
    log_std_init: float = -1.0
    """initial log std of PPO's Gaussian actions"""
    torch_threads: int = 1
    """torch threads (1 is fastest for these small networks on 2 cores)"""
    seed: int = 0
    """seed of the envs, PPO, the oracle and the GP restarts"""


def make_env() -> gym.Env:
    """Reacher-v5 with the normalised time step appended to the observation."""
    return gym.wrappers.TimeAwareObservation(gym.make("Reacher-v5"), normalize_time=True)


def true_return(policy_model: PPO, episodes: int, seed: int) -> tuple[float, float]:
    """Mean and std of Reacher's own return of the deterministic policy."""
    env = make_env()
    env.reset(seed=seed)
    mean, std = evaluate_policy(policy_model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(mean), float(std)


def main(args: Args) -> dict[str, float]:
    torch.set_num_threads(args.torch_threads)
    venv = make_vec_env(
        make_env,
        n_envs=args.n_envs,
        seed=args.seed,
        wrapper_class=arl.OutcomeWrapper,  # the env the agent sees: outcomes, no task reward
        wrapper_kwargs={"outcome_fn": OUTCOME},
    )
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(outcome_dim=2, seed=args.seed),
        oracle,
        acquisition=EPD(kappa=args.kappa, epsilon=args.epsilon),
        store=args.store or None,
    )
    callback = arl.ActiveRewardCallback(
        learner, policy_update=REPSPolicyUpdate(args.epsilon), bootstrap_truncated=False
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        seed=args.seed,
        policy_kwargs={"log_std_init": args.log_std_init},
    )
    before = true_return(model, args.eval_episodes, args.seed + 1000)
    print(f"initial policy: true return {before[0]:.2f} ± {before[1]:.2f}")

    t0 = time.perf_counter()
    steps_per_rollout = args.n_envs * args.n_steps
    done = 0
    while done < args.total_timesteps:
        chunk = min(10 * steps_per_rollout, args.total_timesteps - done)
        model.learn(chunk, callback=callback, reset_num_timesteps=done == 0)
        done = model.num_timesteps
        log = learner.last_log
        recent = [ep["r"] for ep in model.ep_info_buffer]
        print(
            f"steps {done:7d}  iteration {learner.iteration:3d}  "
            f"true return (last {len(recent)} episodes) {np.mean(recent):7.2f}  "
            f"queries {learner.total_queries:3d}  "
            f"noise β {log.hyperparameters['noise']:.2f}  [{time.perf_counter() - t0:.0f} s]"
        )

    after = true_return(model, args.eval_episodes, args.seed + 1000)
    print(f"final policy:   true return {after[0]:.2f} ± {after[1]:.2f}")
    print(f"queries used: {learner.total_queries} over {learner.iteration} iterations")
    venv.close()
    return {
        "initial_return": before[0],
        "final_return": after[0],
        "queries": float(learner.total_queries),
        "iterations": float(learner.iteration),
    }


if __name__ == "__main__":
    main(parse_args(Args))
