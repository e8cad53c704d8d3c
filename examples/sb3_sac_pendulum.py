"""SAC (off-policy) on Pendulum-v1 trained on a learned reward over episode outcomes.

The env is wrapped with :class:`arl_wrappers.OutcomeWrapper` (the agent sees reward 0
from the env); the :class:`arl_wrappers.ActiveRewardCallback` writes μ(o) into SAC's
replay buffer for each stored episode — spread uniformly, μ(o)/T at each of its T
transitions (``--reward sparse``: all at the last one) — and every ``refit_every``
episodes runs the query loop (EPD, a :class:`arl_wrappers.NoisyOracle` on the true
return) and relabels every episode still in the buffer with the updated reward model.

Measured (seed 0, 10k steps, about 3 minutes here): the deterministic policy's true
return went from -1235 to -1119 with 6 ratings (uniform); with ``--reward sparse``
and 15k steps it stayed at -1247 (27 ratings). Sparse episodic rewards make SAC slow
on Pendulum: this example shows the off-policy relabelling, not a tuned agent.

``--step-model true`` rates the same episodes but learns a per-step reward (a
:class:`arl_wrappers.StepRewardModel` over (θ², θ̇², u²)); every stored transition is
relabelled after each refit. The peer benchmark's SAC arm (SB3's default SAC, 20k
steps, ``benchmarks/peers``) reached −148.2 ± 5.8 over 3 seeds with 7.0 ratings that way.

Outcome: (mean cos θ over the episode, final cos θ, final angular velocity) — how
upright the pole was on average and at the end, and whether it ended still.

Run: ``python examples/sb3_sac_pendulum.py [--total-timesteps 10000]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.outcomes import Concat, FinalObservation, ObservationStatistic

#: o = (mean cos θ, final cos θ, final θ̇) of a Pendulum-v1 episode (200 steps).
OUTCOME = Concat(ObservationStatistic(index=[0], statistic="mean"), FinalObservation(index=[0, 2]))


@dataclass
class Args:
    """SAC on Pendulum-v1 trained on a learned reward (EPD + a noisy oracle)."""

    total_timesteps: int = 10_000
    """SAC environment steps"""
    learning_starts: int = 1000
    """random-action steps before SAC's first gradient step"""
    refit_every: int = 5
    """finished episodes per learner iteration (query loop, refit, buffer relabel)"""
    reward: str = "uniform"
    """where μ(o) goes in the replay buffer: uniform (μ/T at each of the episode's 200
    transitions) or sparse (μ at its last one; one reward per 200 steps learns slower)"""
    noise_std: float = 20.0
    """std of the oracle's rating noise, in return units (Pendulum returns ~ -1600..-100)"""
    kappa: float = 0.02
    """EPD's query threshold κ (nats)"""
    epsilon: float = 0.5
    """KL bound ε of the surrogate episodic-REPS policy update"""
    eval_episodes: int = 5
    """episodes of the deterministic policy evaluated on the true reward"""
    torch_threads: int = 1
    """torch threads"""
    seed: int = 0
    """seed of the env, SAC, the oracle and the GP restarts"""
    step_model: bool = False
    """rate the same episodes but learn a per-step reward: a StepRewardModel over the
    step features (θ², θ̇², u²) (the dense reward of every stored transition, relabelled
    after each refit) instead of the outcome GP"""


def true_return(model: SAC, episodes: int, seed: int) -> float:
    """Mean Pendulum return of the deterministic policy."""
    env = gym.make("Pendulum-v1")
    env.reset(seed=seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(mean)


def cost_terms(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """(θ², θ̇², u²) of one Pendulum-v1 step: the step features of ``--step-model``."""
    theta = float(np.arctan2(obs[1], obs[0]))
    u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -2.0, 2.0))
    return np.array([theta**2, float(obs[2]) ** 2, u**2])


def main(args: Args) -> dict[str, float]:
    torch.set_num_threads(args.torch_threads)
    if args.step_model:
        wrapper_kwargs: dict = {"step_features": arl.step_features.StepFunction(cost_terms, 3)}
        model: arl.GPRewardModel = arl.StepRewardModel(seed=args.seed)
    else:
        wrapper_kwargs = {"outcome_fn": OUTCOME}
        model = arl.GPRewardModel(outcome_dim=3, seed=args.seed)
    venv = make_vec_env(
        "Pendulum-v1",
        n_envs=1,
        seed=args.seed,
        wrapper_class=arl.OutcomeWrapper,
        wrapper_kwargs=wrapper_kwargs,
    )
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    learner = arl.ActiveRewardLearner(
        model, oracle, acquisition=EPD(kappa=args.kappa, epsilon=args.epsilon)
    )
    callback = arl.ActiveRewardCallback(
        learner,
        policy_update=REPSPolicyUpdate(args.epsilon),
        reward="dense" if args.step_model else args.reward,
        refit_every=args.refit_every,
    )
    model = SAC("MlpPolicy", venv, learning_starts=args.learning_starts, seed=args.seed)
    before = true_return(model, args.eval_episodes, args.seed + 1000)
    print(f"initial policy: true return {before:.1f}")
    t0 = time.perf_counter()
    done, chunk = 0, 5 * 200
    while done < args.total_timesteps:
        steps = min(chunk, args.total_timesteps - done)
        model.learn(steps, callback=callback, reset_num_timesteps=done == 0)
        done = model.num_timesteps
        recent = [ep["r"] for ep in model.ep_info_buffer][-5:]
        mean_recent = sum(recent) / max(1, len(recent))
        print(
            f"steps {done:6d}  iteration {learner.iteration:3d}  true return (last "
            f"{len(recent)} episodes) {mean_recent:8.1f}  queries {learner.total_queries:3d}  "
            f"[{time.perf_counter() - t0:.0f} s]"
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
