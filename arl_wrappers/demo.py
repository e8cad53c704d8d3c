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

A seed gives the same numbers on one machine whatever its core count (the run uses
``threads`` = 1 torch / BLAS threads); the BLAS kernels picked for the CPU and the
library versions still change them (the summary's ``environment`` lists both).
"""

from __future__ import annotations

import contextlib
import csv
import os
import platform
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DemoConfig", "run_demo"]

_MAX_THREADS = 1024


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
    threads: int = 1
    """torch and BLAS threads during the run (the numbers depend on it; 1: as documented)"""


@contextlib.contextmanager
def _pinned_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads and ``n`` BLAS / OpenMP threads
    (numpy's OpenBLAS, torch's MKL, through threadpoolctl when installed); the previous
    counts are restored afterwards.

    Why: the GP reward model's predictions (MKL matrix products in torch) differ in the
    last bits between 1 and 2 threads, and 40 REPS iterations amplify such bits into
    other policies and rating counts; torch's default is one thread per core.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - botorch depends on threadpoolctl
            yield
        else:
            with threadpool_limits(limits=n):
                yield
    finally:
        torch.set_num_threads(before)


def _environment() -> dict[str, Any]:
    """What the demo's numbers depend on besides its config: the library versions,
    torch's thread count, the BLAS libraries loaded (kernel architecture, threads) and
    the variables that choose BLAS kernels."""
    from importlib.metadata import PackageNotFoundError, version

    import torch

    versions: dict[str, str | None] = {}
    for dist in ("numpy", "scipy", "torch", "gpytorch", "botorch", "mujoco"):
        try:
            versions[dist] = version(dist)
        except PackageNotFoundError:  # pragma: no cover - all are dependencies
            versions[dist] = None
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # pragma: no cover
        blas: list[dict[str, Any]] = []
    else:
        keep = ("internal_api", "version", "architecture", "num_threads")
        blas = [{k: lib.get(k) for k in keep} for lib in threadpool_info()]
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "versions": versions,
        "torch_threads": torch.get_num_threads(),
        "blas": blas,
        "env": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "MKL_CBWR")},
    }


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run the demo; returns the summary (also printed by the CLI).

    Raises:
        ConfigurationError: ``threads`` not an int in [1, 1024] (before anything is
            written).
    """
    from arl_wrappers.errors import ConfigurationError

    n = cfg.threads
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= _MAX_THREADS:
        raise ConfigurationError(f"threads: expected an int in [1, {_MAX_THREADS}], got {n!r}")
    import arl_envs  # noqa: F401  (registers the ids)
    from arl_envs.five_link import FiveLinkReachEpisodicEnv, true_reward
    from arl_wrappers._atomic import atomic_open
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
        m_step="ml",  # the paper's weighted-ML update, explicit: not whatever REPS defaults to
    )

    def mean_reward(local: dict[str, Any]) -> None:
        rec = local["record"]
        rec["mean_true_reward"] = float(env.rollout_batch(agent.policy.mean[None])["rewards"][0])

    t0 = time.perf_counter()
    with _pinned_threads(cfg.threads):
        agent.learn(
            cfg.iterations * cfg.samples, callback=mean_reward, progress_bar=cfg.progress_bar
        )
        environment = _environment()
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
    with atomic_open(out / "history.csv", "w", name="out", newline="") as fh:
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
        "environment": environment,
    }
    return summary
