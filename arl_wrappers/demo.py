"""``arl demo``: REPS + EPD with the paper's noisy oracle on five-link reaching.

The first end-to-end run of the product (paper Section 6.2.1): a 100-parameter DMP
policy on the simulated five-link arm learns from a Gaussian-process reward model over
the final joint angles (5-D); a programmed expert (the true reward plus N(0, 20²)
noise) rates only the episodes that the expected policy divergence picks. Writes, under
``--out``:

- ``ratings.db`` — every rating (SQLite, committed before use);
- ``demo.png`` — true reward (of the samples and of the policy mean) and cumulative
  queries vs episodes;
- ``history.csv`` — one row per iteration;

and prints a one-line summary (final true reward of the policy mean, ratings used,
wall time).

Settings (measured on 2-core machines, see REPRODUCTION.md): 50 rollouts per
iteration, 40 iterations, REPS ε = 0.5 with a *diagonal* Gaussian over the 100 DMP
weights (σ₀ = 1 rad; the full weighted covariance of 50 samples in 100-D has rank
≤ 49 and collapses), EPD κ = 0.02 with sigma points, GP re-fitted after each
iteration's queries.
"""

from __future__ import annotations

import csv
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """Configuration of ``arl demo``."""

    out: str = "results/demo"
    """output folder (ratings.db, demo.png, history.csv)"""
    seed: int = 0
    """seed of the policy, the oracle noise and the GP restarts"""
    iterations: int = 40
    """REPS iterations"""
    samples: int = 50
    """rollouts per iteration"""
    epsilon: float = 0.5
    """REPS KL bound"""
    kappa: float = 0.02
    """EPD query threshold"""
    noise_std: float = 20.0
    """the programmed expert's rating noise (the paper: 20)"""
    progress_bar: bool = True
    """show a progress bar"""


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run the demo; returns the summary (also printed by the CLI)."""
    import arl_envs  # noqa: F401  (registers the ids)
    from arl_envs.five_link import FiveLinkReachEpisodicEnv, true_reward
    from arl_wrappers.acquisition import EPD
    from arl_wrappers.learner import ActiveRewardLearner
    from arl_wrappers.oracle import NoisyOracle
    from arl_wrappers.plots import plot_learning_curves
    from arl_wrappers.policy_search import REPS, GaussianPolicy
    from arl_wrappers.reward_model import GPRewardModel
    from arl_wrappers.store import RatingStore

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    db = out / "ratings.db"
    run_id = f"demo-seed{cfg.seed}-{int(time.time())}"
    env = FiveLinkReachEpisodicEnv()
    store = RatingStore(db, run_id=run_id, outcome_dim=5)
    oracle = NoisyOracle(
        lambda ep: true_reward(ep.outcome), cfg.noise_std, seed=cfg.seed, name="noisy-oracle"
    )
    learner = ActiveRewardLearner(
        GPRewardModel(5, seed=cfg.seed),
        oracle,
        acquisition=EPD(kappa=cfg.kappa, epsilon=cfg.epsilon),
        store=store,
    )
    d = env.action_space.shape[0]
    policy = GaussianPolicy(np.zeros(d), np.eye(d), diagonal=True)
    agent = REPS(
        env,
        epsilon=cfg.epsilon,
        n_samples=cfg.samples,
        policy=policy,
        reward_learner=learner,
        seed=cfg.seed,
    )

    def mean_reward(local: dict[str, Any]) -> None:
        rec = local["record"]
        rec["mean_true_reward"] = float(env.rollout_batch(agent.policy.mean[None])["rewards"][0])

    t0 = time.perf_counter()
    agent.learn(cfg.iterations * cfg.samples, callback=mean_reward, progress_bar=cfg.progress_bar)
    wall = time.perf_counter() - t0
    store.close()
    history = agent.history
    keys = [
        "iteration",
        "episodes",
        "true_reward",
        "mean_true_reward",
        "learned_reward",
        "queries",
        "total_queries",
        "kl",
    ]
    with (out / "history.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(history)
    plot_learning_curves(
        {"EPD (samples)": [history]},
        out / "demo.png",
        title=f"five-link reaching, REPS + EPD (kappa={cfg.kappa}), seed {cfg.seed}",
    )
    summary = {
        "final_true_reward": history[-1]["mean_true_reward"],
        "final_sample_true_reward": history[-1]["true_reward"],
        "ratings": learner.total_queries,
        "episodes": agent.num_episodes,
        "wall_s": wall,
        "store": str(db),
        "run_id": run_id,
        "plot": str(out / "demo.png"),
        "config": asdict(cfg),
    }
    return summary
