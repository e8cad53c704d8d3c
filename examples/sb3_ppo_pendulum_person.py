"""PPO on Pendulum-v1 taught by a person on a web page: ratings or comparisons.

The reward is a :class:`arl_wrappers.StepRewardModel` (a dense per-step reward learned
from whole-episode answers, as in ``sb3_ppo_pendulum_steps.py``). Every
``update_every`` finished episodes, EPD picks the episodes worth asking about and a
:class:`arl_wrappers.ui.WebOracle` puts them on a local page: the episode is replayed
from its seed and actions and shown as a video (Pendulum's ``rgb_array``, drawn by
pygame), and the person rates it on a 0-100 slider (``--query rating``) or says which
of two is better (``--query comparison``, keys 1 / 2 / =). Training waits for the
answer; each answer is committed to ``--store`` before the page confirms it, and a
restarted run (same ``--store`` and ``--run-id``) reloads them into the reward model.

The page's URL, with the access token, is printed first (one per rater with
``--raters ann,bo``; the first answer to a query wins). ``--oracle noisy`` runs
unattended instead: :class:`arl_wrappers.NoisyOracle` on the true return (σ = 20),
which also answers comparisons (two noisy ratings compared).

Run: ``python examples/sb3_ppo_pendulum_person.py [--query comparison]
[--raters ann,bo] [--total-timesteps 100000]``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy

import arl_wrappers as arl
from arl_wrappers.args import parse_args

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame draws off-screen (rgb_array)

DEFAULT_STORE = "results/pendulum_person/ratings.db"
#: the episode summary the page shows: the mean of the default step features ψ_t
#: (Pendulum's observation, then the action)
OUTCOME_NAMES = [
    "mean cos(angle)",
    "mean sin(angle)",
    "mean angular velocity (rad/s)",
    "mean torque (N m)",
]


@dataclass
class Args:
    """PPO on Pendulum-v1 with a dense reward learned from a person's answers."""

    oracle: str = "web"
    """who answers: "web" (people on the rating page) or "noisy" (programmed, unattended)"""
    query: str = "rating"
    """what to ask: "rating" (one episode) or "comparison" (two episodes)"""
    raters: str = ""
    """web: comma-separated names of several raters, e.g. ann,bo ("": one rater)"""
    host: str = "127.0.0.1"
    """web: address the page listens on"""
    port: int = 0
    """web: port of the page (0: a free one; the printed URL has it)"""
    timeout: float = 0.0
    """web: seconds to wait for each answer before skipping it (0: wait)"""
    frame_skip: int = 2
    """web: show every k-th of the 200 frames of an episode"""
    store: str = ""
    """the answers' SQLite store ("": results/pendulum_person/ratings.db for the web,
    none for the noisy oracle)"""
    run_id: str = "ppo-pendulum-person"
    """run id in the store (a restart with the same id reloads its answers)"""
    total_timesteps: int = 100_000
    """PPO environment steps"""
    n_steps: int = 4096
    """PPO rollout length"""
    update_every: int = 20
    """finished episodes per learner iteration (query loop and refit)"""
    max_queries: int = 30
    """answer budget (resumed answers included)"""
    noise_std: float = 20.0
    """noisy oracle: std of its rating noise (return units; returns ~ -1600..-100)"""
    eval_episodes: int = 10
    """episodes of the deterministic policy evaluated on the true reward"""
    torch_threads: int = 1
    """torch threads"""
    seed: int = 0
    """seed of the env, PPO, the oracle and the GP"""


def make_oracle(args: Args, store: arl.RatingStore | None) -> Any:
    """The person's page (``web``) or the programmed noisy rater (``noisy``)."""
    if args.oracle == "noisy":
        return arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    if args.oracle != "web":
        raise SystemExit(f"--oracle: expected 'web' or 'noisy', got {args.oracle!r}")
    from arl_wrappers.ui import WebOracle

    raters = [name.strip() for name in args.raters.split(",") if name.strip()] or None
    return WebOracle(
        store,
        rating_range=(0, 100),
        rating_step=1,
        raters=raters,
        timeout=args.timeout if args.timeout > 0 else None,
        host=args.host,
        port=args.port,
        frame_skip=args.frame_skip,
        outcome_names=OUTCOME_NAMES,
        title="Teach the pendulum to swing up and stay upright",
    )


def main(args: Args) -> dict[str, float]:
    if args.query not in ("rating", "comparison"):
        raise SystemExit(f"--query: expected 'rating' or 'comparison', got {args.query!r}")
    torch.set_num_threads(args.torch_threads)
    path = args.store or (DEFAULT_STORE if args.oracle == "web" else "")
    store = None
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        store = arl.RatingStore(path, run_id=args.run_id)
    oracle = make_oracle(args, store)
    try:
        learner = arl.ActiveRewardLearner(
            arl.StepRewardModel(seed=args.seed),
            oracle,
            store=store,
            resume=store is not None,
            query=args.query,
            max_queries=args.max_queries,
        )
        if learner.total_queries:
            print(f"{learner.total_queries} answers of run {args.run_id} reloaded from {path}")
        if hasattr(oracle, "start"):
            oracle.start()  # prints the URL(s), token included, before the first query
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
    finally:
        if hasattr(oracle, "close"):
            oracle.close()
        if store is not None:
            store.close()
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
