"""Our arms of the peer comparison: PPO on a GP reward learned from noisy ratings.

Run from the repository root in the main environment::

    python -m benchmarks.peers.run_ours --task pendulum --arm epd --seed 0

Arms (``--arm``):

- ``epd`` / ``pi``: the task's PPO (hyper-parameters and step budget from
  ``tasks.py``, the same as imitation's arm) on sub-envs wrapped with
  :class:`arl_wrappers.OutcomeWrapper` (the agent never sees the env reward) and
  :class:`arl_wrappers.ActiveRewardCallback`: once per PPO rollout the learner scores
  the rollout's finished episodes with EPD (``EPD(kappa=0.02, epsilon=0.5)``, the
  examples' settings) or PI (``PI(xi=0.01, threshold=1.1)``, the paper's variance
  threshold), asks :class:`arl_wrappers.NoisyOracle` — the episode's true return plus
  N(0, noise_std²) noise (Pendulum σ = 20, Reacher σ = 1, return units) — about the
  chosen ones, refits the GP, and writes μ(o) into the rollout buffer: Pendulum
  ``reward="uniform"`` (μ(o)/T per step; its γ = 0.9 would hide a terminal reward 200
  steps away), Reacher ``reward="sparse"`` (μ(o) at the last step, with t/T appended
  to every arm's observation, as in ``examples/sb3_ppo_reacher.py``).
  ``bootstrap_truncated=False``: the time limit is the true end of what is rated.
  The number of ratings is ``learner.total_queries``.
- ``step-user`` / ``step-flat``: the same PPO and oracle, but a
  :class:`arl_wrappers.StepRewardModel` learns a per-step reward from the episode
  ratings (``OutcomeWrapper(step_features=...)``, the callback's ``reward="dense"``,
  EPD as above, ``max_queries`` from ``tasks.STEP_BUDGETS``): step features the user
  picks (Pendulum (θ², θ̇², u²); Reacher (fingertip distance after the step, ‖a‖²)) or
  the default flattened observation + action (``step-flat``, Pendulum).
- ``step-cmp``: ``step-user`` with comparisons instead of ratings: the learner asks
  which of two of the rollout's episodes is better (``query="comparison"``, pair-EPD
  with the same κ and ε), the oracle answers by comparing two noisy perceptions of the
  true returns (``NoisyOracle.compare``: Thurstone), the step model learns from the
  comparisons (docs/comparisons.md); the unit is a comparison, as imitation's.
- ``sac-step-user``: SB3's default SAC for ``tasks.SAC_STEPS`` steps with the
  ``step-user`` reward (Pendulum); the replay buffer is relabelled after each refit.
- ``true``: the same PPO on the env's own reward (upper reference, 0 interactions).
- ``initial``: the same PPO's policy before any training (the deterministic policy
  every trained arm starts from; on Reacher it barely moves the arm, which already
  beats random actions by far).
- ``random``: uniformly random actions (lower reference, no training).

Outcomes (low-dimensional, what a rater judges; as in ``examples/``, their
components are the terms of the task's cost, so the rated return is a smooth function
of them):

- Pendulum-v1: o = (mean θ², mean θ̇², mean u²) over the episode (θ from the
  observation's cos/sin, u the clipped torque); the true return is
  −T·(o₁ + 0.1·o₂ + 0.001·o₃).
- Reacher-v5: o = (mean ``reward_dist``, Σ ``reward_ctrl``) from Reacher's step infos
  (``examples/sb3_ppo_reacher.py``); the true return is 50·o₁ + o₂.

Every arm ends with the same true-return evaluation as ``run_imitation.py`` (the
deterministic policy, ``EVAL_EPISODES`` episodes, env seeded ``seed + 1000``) and
writes ``benchmarks/peers/out/ours_<task>_<arm>_s<seed>.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, PI, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.episode import Trajectory
from arl_wrappers.experiments.paper import GP_PRIORS
from arl_wrappers.outcomes import Concat, OutcomeFunction, info_mean, info_sum
from arl_wrappers.pair_acquisition import PairEPD
from benchmarks.peers.tasks import (
    EVAL_EPISODES,
    EVAL_SEED_OFFSET,
    SAC_STEPS,
    STEP_BUDGETS,
    STEP_PRIORS,
    TASKS,
    Task,
    versions,
    write_row,
)

OUT = Path(__file__).resolve().parent / "out"
ARMS = (
    "epd",
    "pi",
    "step-user",
    "step-flat",
    "step-cmp",
    "true",
    "initial",
    "random",
    "sac-step-user",
    "sac-true",
)


def _pendulum_outcome(traj: Trajectory) -> np.ndarray:
    """(mean θ², mean θ̇², mean u²) of a Pendulum-v1 episode (the cost's three terms)."""
    obs = np.asarray(traj.observations[:-1], dtype=np.float64)  # the T pre-action states
    theta = np.arctan2(obs[:, 1], obs[:, 0])  # in [-π, π]: Pendulum's angle_normalize
    torque = np.clip(np.asarray(traj.actions, dtype=np.float64).reshape(-1), -2.0, 2.0)
    return np.array([np.mean(theta**2), np.mean(obs[:, 2] ** 2), np.mean(torque**2)])


def _pendulum_step(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """(θ², θ̇², u²) of one Pendulum-v1 step (what the user picks: the cost's terms)."""
    theta = float(np.arctan2(obs[1], obs[0]))
    u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -2.0, 2.0))
    return np.array([theta**2, float(obs[2]) ** 2, u**2])


def _reacher_step(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """(‖fingertip − target‖ after the step, ‖a‖²) of one Reacher-v5 step."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    return np.array([float(np.linalg.norm(np.asarray(next_obs)[8:10])), float(a @ a)])


STEP_FEATURES = {
    "pendulum": arl.step_features.StepFunction(_pendulum_step, dim=3, name="pendulum_cost_terms"),
    "reacher": arl.step_features.StepFunction(_reacher_step, dim=2, name="reacher_dist_ctrl"),
}

OUTCOMES = {
    "pendulum": OutcomeFunction(_pendulum_outcome, dim=3, name="pendulum_cost_terms"),
    "reacher": Concat(info_mean("reward_dist"), info_sum("reward_ctrl")),
}


@dataclass
class Args:
    """One run of our peer-comparison arms (EPD/PI ratings, true-reward PPO, random)."""

    task: str = "pendulum"
    """pendulum | reacher (see benchmarks/peers/tasks.py)"""
    arm: str = "epd"
    """epd | pi (outcome GP) | step-user | step-flat | step-cmp (StepRewardModel, PPO;
    step-cmp asks comparisons) | sac-step-user
    (StepRewardModel, SAC) | true | initial (the untrained PPO policy) | random"""
    seed: int = 0
    """seed of the envs, PPO, the oracle and the GP"""
    total_timesteps: int = 0
    """PPO environment steps (0: the task's budget)"""
    kappa: float = 0.02
    """EPD's query threshold κ (nats)"""
    epsilon: float = 0.5
    """KL bound ε of the surrogate episodic-REPS update EPD scores with"""
    pi_xi: float = 0.01
    """PI's improvement margin ξ"""
    pi_threshold: float = 1.1
    """PI's query threshold λ on σ(o)/√β"""
    noise_std: float = -1.0
    """oracle rating noise std (negative: the task's, Pendulum 20, Reacher 1)"""
    torch_threads: int = 1
    """torch threads"""
    out: str = str(OUT)
    """folder of the JSON rows"""


def make_env(task: Task) -> gym.Env:
    """The task's env as every arm sees it (with t/T appended where ``time_aware``)."""
    env = gym.make(task.env_ours)
    if task.time_aware:
        env = gym.wrappers.TimeAwareObservation(env, normalize_time=True)
    return env


def true_return(model: PPO | None, task: Task, seed: int) -> tuple[float, float]:
    """Mean and std of the env's own return: the deterministic policy, or random actions."""
    env = make_env(task)
    if model is not None:
        env.reset(seed=seed + EVAL_SEED_OFFSET)
        mean, std = evaluate_policy(model, env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
        env.close()
        return float(mean), float(std)
    env.action_space.seed(seed + EVAL_SEED_OFFSET)
    returns = []
    for k in range(EVAL_EPISODES):
        env.reset(seed=seed + EVAL_SEED_OFFSET + k)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def _step_arm(
    task: Task, args: Args, noise_std: float, features: Any, n_envs: int, query: str = "rating"
) -> tuple[Any, arl.ActiveRewardLearner]:
    """The sub-envs (recording step features) and the StepRewardModel learner of a step arm."""
    venv = make_vec_env(
        lambda: make_env(task),
        n_envs=n_envs,
        seed=args.seed,
        wrapper_class=arl.OutcomeWrapper,
        wrapper_kwargs={"step_features": features},
    )
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=noise_std, seed=args.seed)
    priors = GP_PRIORS if (task.name, args.arm) in STEP_PRIORS else None
    learner = arl.ActiveRewardLearner(
        arl.StepRewardModel(seed=args.seed, hyperpriors=priors),
        oracle,
        EPD(kappa=args.kappa, epsilon=args.epsilon),
        max_queries=STEP_BUDGETS[(task.name, args.arm)],
        query=query,
        pair_acquisition=(
            None if query == "rating" else PairEPD(kappa=args.kappa, epsilon=args.epsilon)
        ),
    )
    return venv, learner


def main(args: Args) -> dict[str, Any]:
    """Run one arm, evaluate the true return, write the JSON row; return it."""
    if args.task not in TASKS or args.arm not in ARMS:
        raise SystemExit(f"--task in {sorted(TASKS)}, --arm in {ARMS}")
    torch.set_num_threads(args.torch_threads)
    task = TASKS[args.task]
    total = args.total_timesteps or task.total_timesteps
    noise_std = task.noise_std if args.noise_std < 0 else args.noise_std
    learner = None
    model = None
    t0 = time.perf_counter()
    if args.arm in ("true", "initial"):
        venv = make_vec_env(lambda: make_env(task), n_envs=task.n_envs, seed=args.seed)
        model = PPO("MlpPolicy", venv, seed=args.seed, **task.ppo)
        if args.arm == "true":
            model.learn(total)
        venv.close()
    elif args.arm in ("sac-step-user", "sac-true"):
        total = args.total_timesteps or SAC_STEPS
        if args.arm == "sac-true":
            venv = make_vec_env(lambda: make_env(task), n_envs=1, seed=args.seed)
            model = SAC("MlpPolicy", venv, seed=args.seed)
            model.learn(total)
        else:
            venv, learner = _step_arm(task, args, noise_std, STEP_FEATURES[task.name], 1)
            callback = arl.ActiveRewardCallback(
                learner, policy_update=REPSPolicyUpdate(args.epsilon), refit_every=5
            )
            model = SAC("MlpPolicy", venv, seed=args.seed)
            model.learn(total, callback=callback)
        venv.close()
    elif args.arm in ("step-user", "step-flat", "step-cmp"):
        features = STEP_FEATURES[task.name] if args.arm != "step-flat" else "flat"
        query = "comparison" if args.arm == "step-cmp" else "rating"
        venv, learner = _step_arm(task, args, noise_std, features, task.n_envs, query)
        callback = arl.ActiveRewardCallback(
            learner, policy_update=REPSPolicyUpdate(args.epsilon), bootstrap_truncated=False
        )
        model = PPO("MlpPolicy", venv, seed=args.seed, **task.ppo)
        model.learn(total, callback=callback)
        venv.close()
    elif args.arm in ("epd", "pi"):
        outcome = OUTCOMES[task.name]
        venv = make_vec_env(
            lambda: make_env(task),
            n_envs=task.n_envs,
            seed=args.seed,
            wrapper_class=arl.OutcomeWrapper,
            wrapper_kwargs={"outcome_fn": outcome},
        )
        oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=noise_std, seed=args.seed)
        acquisition = (
            EPD(kappa=args.kappa, epsilon=args.epsilon)
            if args.arm == "epd"
            else PI(xi=args.pi_xi, threshold=args.pi_threshold)
        )
        learner = arl.ActiveRewardLearner(
            arl.GPRewardModel(outcome_dim=outcome.dim, seed=args.seed), oracle, acquisition
        )
        callback = arl.ActiveRewardCallback(
            learner,
            policy_update=REPSPolicyUpdate(args.epsilon),
            reward=task.reward,
            bootstrap_truncated=False,
        )
        model = PPO("MlpPolicy", venv, seed=args.seed, **task.ppo)
        model.learn(total, callback=callback)
        venv.close()
    wall = time.perf_counter() - t0
    mean, std = true_return(model, task, args.seed)
    interactions = int(learner.total_queries) if learner is not None else 0
    row: dict[str, Any] = {
        "task": task.name,
        "arm": args.arm,
        "method": "ours" if learner is not None else args.arm,
        "env": task.env_ours,
        "seed": args.seed,
        "interactions": interactions,
        "interaction_unit": (
            ("comparison" if learner.query == "comparison" else "rating")
            if learner is not None
            else "none"
        ),
        "true_return": mean,
        "true_return_episode_std": std,
        "ppo_timesteps": int(model.num_timesteps) if model is not None else 0,
        "env_steps": int(model.num_timesteps) if model is not None else 0,
        "extra_env_steps": 0,
        "reward_mode": (
            ("dense" if learner.per_step else task.reward) if learner is not None else ""
        ),
        "time_aware": task.time_aware,
        "oracle": f"NoisyOracle(true return, noise_std={noise_std})" if learner else "",
        "acquisition": repr(learner.acquisition) if learner is not None else "",
        "iterations": int(learner.iteration) if learner is not None else 0,
        "wall_s": wall,
        "versions": versions(
            arl_wrappers=getattr(arl, "__version__", "dev"),
            stable_baselines3=stable_baselines3.__version__,
            gymnasium=gym.__version__,
            torch=torch.__version__,
        ),
    }
    path = write_row(row, args.out, f"ours_{task.name}_{args.arm}_s{args.seed}.json")
    print(
        f"ours {task.name} {args.arm} seed {args.seed}: true return {mean:.2f} ± {std:.2f} "
        f"({EVAL_EPISODES} episodes), {interactions} "
        f"{'comparisons' if row['interaction_unit'] == 'comparison' else 'ratings'}, "
        f"{row['env_steps']} env steps, {wall:.0f} s -> {path}"
    )
    return row


if __name__ == "__main__":
    main(parse_args(Args))
