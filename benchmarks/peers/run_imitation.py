"""Peer arm: HumanCompatibleAI ``imitation`` 1.0.1 preference comparisons + PPO.

Runs inside ``benchmarks/peers/.venv`` (``bash benchmarks/peers/setup_imitation.sh``;
imitation pins SB3 ~2.2 / gymnasium ~0.29, so arl_wrappers is not installed there and
this script uses argparse). From the repository root::

    benchmarks/peers/.venv/bin/python -m benchmarks.peers.run_imitation \
        --task pendulum --comparisons 200 --seed 0

What runs (imitation's public API, as in its preference-comparisons tutorial):

- the agent: SB3 PPO with the task's hyper-parameters from ``tasks.py`` (the same as
  our arms), trained by ``AgentTrainer`` on the learned reward (``RewardVecEnvWrapper``
  over a ``BasicRewardNet`` on (s, a) with a ``RunningNorm`` input layer);
- comparisons: ``RandomFragmenter`` fragment pairs of ``fragment_length`` steps,
  labelled by ``SyntheticGatherer`` with its defaults: Boltzmann-rational preferences
  P(f1 ≻ f2) = σ((R(f1) − R(f2)) / temperature) over the fragments' undiscounted true
  returns, temperature 1, sampled (0/1 labels);
- ``BasicRewardTrainer`` (cross-entropy, 1 epoch per iteration, lr 1e-3, batch 32:
  imitation's defaults);
- ``PreferenceComparisons(num_iterations, initial_comparison_frac=0.1,
  initial_epoch_multiplier=50, query_schedule="hyperbolic", transition_oversampling=1)``
  (imitation's defaults except the multiplier: its default 200 made the pre-training
  phase alone take about 4 minutes at 1000 comparisons on Reacher here, about 0.4 s
  per epoch over 100 pairs; its tutorial's 4 (with 3 epochs) left the reward net
  anti-correlated with the true return after pre-training on Pendulum: 8 % accuracy,
  and PPO got worse for half the run. 50 is the per-iteration work reduced for time,
  not the number of comparisons),
  then ``train(total_timesteps, total_comparisons)``.

PPO trains exactly the task's step budget: ``train`` runs ``num_iterations + 1``
agent phases (one after the pre-training comparisons), so ``num_iterations`` is
budget / (``rollouts_per_iteration`` rollouts) − 1 and ``total_timesteps`` its
multiple. imitation also samples extra transitions when an
iteration's fragments need more than the buffer holds (the first iteration's
pre-training comparisons come from the untrained agent): those are counted separately
(``extra_env_steps``) with a counting VecEnv wrapper.

At the end the trained PPO policy's TRUE return is evaluated (deterministic,
``EVAL_EPISODES`` episodes, env seeded ``seed + 1000``) and one JSON row is written to
``benchmarks/peers/out/imitation_<task>_c<comparisons>_s<seed>.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import imitation
import numpy as np
import stable_baselines3
import torch
from imitation.algorithms import preference_comparisons as pc
from imitation.rewards.reward_nets import BasicRewardNet
from imitation.util.networks import RunningNorm
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from benchmarks.peers.tasks import EVAL_EPISODES, EVAL_SEED_OFFSET, TASKS, versions, write_row

OUT = Path(__file__).resolve().parent / "out"


class StepCounter(VecEnvWrapper):
    """Counts the vector env's environment steps (all sub-envs together)."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.steps = 0

    def reset(self) -> Any:
        """Reset the wrapped env."""
        return self.venv.reset()

    def step_wait(self) -> Any:
        """Step the wrapped env and count ``num_envs`` steps."""
        self.steps += self.venv.num_envs
        return self.venv.step_wait()


class NormalizedTime(gym.ObservationWrapper):
    """Appends t/T to the observation (gymnasium 1.x's ``TimeAwareObservation(
    normalize_time=True)``, which gymnasium 0.29 lacks): 0 after reset, k/T after k steps.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.horizon = float(env.spec.max_episode_steps)
        low = np.append(env.observation_space.low, 0.0).astype(np.float64)
        high = np.append(env.observation_space.high, 1.0).astype(np.float64)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float64)
        self.t = 0

    def reset(self, **kwargs: Any) -> Any:
        """Reset the env and the step count."""
        self.t = 0
        return super().reset(**kwargs)

    def step(self, action: Any) -> Any:
        """Step the env and count the step."""
        self.t += 1
        return super().step(action)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """The observation with t/T appended."""
        return np.append(observation, self.t / self.horizon).astype(np.float64)


def make_env(task_name: str) -> gym.Env:
    """The task's env as every arm sees it (with t/T appended where ``time_aware``)."""
    task = TASKS[task_name]
    env = gym.make(task.env_imitation)
    return NormalizedTime(env) if task.time_aware else env


def parse() -> argparse.Namespace:
    """Command-line arguments."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=sorted(TASKS), default="pendulum")
    p.add_argument("--comparisons", type=int, default=200, help="total comparisons")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--total-timesteps", type=int, default=0, help="0: the task's budget")
    p.add_argument(
        "--rollouts-per-iteration",
        type=int,
        default=2,
        help="PPO rollouts per preference-comparison iteration (sets num_iterations)",
    )
    p.add_argument(
        "--epochs", type=int, default=1, help="reward-trainer epochs per iteration (its default)"
    )
    p.add_argument(
        "--initial-epoch-multiplier",
        type=float,
        default=50.0,
        help="epochs multiplier of the pre-training phase (imitation's default 200; see above)",
    )
    p.add_argument("--temperature", type=float, default=1.0, help="SyntheticGatherer temperature")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--out", type=str, default=str(OUT))
    return p.parse_args()


def main(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate on the true reward, write the JSON row; return it."""
    torch.set_num_threads(args.torch_threads)
    task = TASKS[args.task]
    total = args.total_timesteps or task.total_timesteps
    steps_per_iteration = args.rollouts_per_iteration * task.rollout_steps
    # PreferenceComparisons.train runs num_iterations + 1 agent-training phases (the
    # pre-training comparisons get their own phase) of total_timesteps // num_iterations
    # steps each: pass num_iterations = phases - 1 and the matching total so that PPO
    # trains exactly `total` steps, like our arms.
    phases = max(2, total // steps_per_iteration)
    num_iterations = phases - 1
    rng = np.random.default_rng(args.seed)

    counter = StepCounter(
        make_vec_env(lambda: make_env(task.name), n_envs=task.n_envs, seed=args.seed)
    )
    reward_net = BasicRewardNet(
        counter.observation_space, counter.action_space, normalize_input_layer=RunningNorm
    )
    fragmenter = pc.RandomFragmenter(warning_threshold=0, rng=rng)
    gatherer = pc.SyntheticGatherer(temperature=args.temperature, rng=rng)
    reward_trainer = pc.BasicRewardTrainer(
        preference_model=pc.PreferenceModel(reward_net),
        loss=pc.CrossEntropyRewardLoss(),
        epochs=args.epochs,
        rng=rng,
    )
    agent = PPO("MlpPolicy", counter, seed=args.seed, verbose=0, **task.ppo)
    trainer = pc.AgentTrainer(algorithm=agent, reward_fn=reward_net, venv=counter, rng=rng)
    algo = pc.PreferenceComparisons(
        trainer,
        reward_net,
        num_iterations=num_iterations,
        fragmenter=fragmenter,
        preference_gatherer=gatherer,
        reward_trainer=reward_trainer,
        fragment_length=task.fragment_length,
        transition_oversampling=1,
        initial_comparison_frac=0.1,
        initial_epoch_multiplier=args.initial_epoch_multiplier,
        query_schedule="hyperbolic",
    )
    t0 = time.perf_counter()
    metrics = algo.train(
        total_timesteps=num_iterations * steps_per_iteration, total_comparisons=args.comparisons
    )
    wall = time.perf_counter() - t0

    env = make_env(task.name)
    env.reset(seed=args.seed + EVAL_SEED_OFFSET)
    mean, std = evaluate_policy(agent, env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
    env.close()
    row = {
        "task": task.name,
        "arm": f"imitation-{args.comparisons}",
        "method": "imitation",
        "env": task.env_imitation,
        "seed": args.seed,
        "interactions": int(len(algo.dataset)),
        "interaction_unit": "comparison",
        "comparisons_requested": args.comparisons,
        "true_return": float(mean),
        "true_return_episode_std": float(std),
        "ppo_timesteps": int(agent.num_timesteps),
        "env_steps": int(counter.steps),
        "extra_env_steps": int(counter.steps - agent.num_timesteps),
        "num_iterations": num_iterations,
        "fragment_length": task.fragment_length,
        "time_aware": task.time_aware,
        "reward_epochs": args.epochs,
        "initial_epoch_multiplier": args.initial_epoch_multiplier,
        "gatherer": f"SyntheticGatherer(temperature={args.temperature}, sample=True)",
        "reward_accuracy": float(metrics["reward_accuracy"] or float("nan")),
        "wall_s": wall,
        "versions": versions(
            imitation=imitation.__version__,
            stable_baselines3=stable_baselines3.__version__,
            gymnasium=gym.__version__,
            torch=torch.__version__,
        ),
    }
    path = write_row(row, args.out, f"imitation_{task.name}_c{args.comparisons}_s{args.seed}.json")
    print(
        f"imitation {task.name} comparisons {row['interactions']} seed {args.seed}: "
        f"true return {mean:.2f} ± {std:.2f} ({EVAL_EPISODES} episodes), "
        f"{row['env_steps']} env steps, {wall:.0f} s -> {path}"
    )
    return row


if __name__ == "__main__":
    main(parse())
