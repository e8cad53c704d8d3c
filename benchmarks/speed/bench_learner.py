"""Learner overhead per iteration: ActiveRewardLearner.update, split into its parts.

Run: ``python -m benchmarks.speed.bench_learner`` (from the repository root).

A REPS loop on a synthetic 5-D outcome space (outcome = the first 5 policy parameters,
hidden reward ``1000 - 100 ||o - g||^2`` rated by a :class:`~arl_wrappers.NoisyOracle`
with σ = 20, ratings stored in an on-disk :class:`~arl_wrappers.RatingStore`) runs
``--iterations`` iterations of N samples for each N and acquisition. Per iteration the
script records the wall time of ``learner.update`` and, inside it, the time spent in
the acquisition's ``score`` calls (one per query plus the final one), in the GP
hyper-parameter refit, and in the store's durable writes; the rest is the loop's own
bookkeeping (candidate assembly, conditioning the GP on each new rating). Medians over
iterations are printed, with the queries per iteration.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, PI, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.policy_search import GaussianPolicy, reps_weights

GOAL = np.array([0.8, -0.4, 0.3, 0.0, -0.6])


@dataclass
class Args:
    """Arguments of the learner-overhead benchmark."""

    n_samples: list[int] = field(
        default_factory=lambda: [50, 200, 1000], metadata={"help": "episodes per iteration N"}
    )
    acquisitions: list[str] = field(
        default_factory=lambda: ["epd", "pi"], metadata={"help": "epd and/or pi"}
    )
    iterations: int = field(default=8, metadata={"help": "REPS iterations per setting"})
    epsilon: float = field(default=0.5, metadata={"help": "REPS KL bound"})
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    seed: int = field(default=0, metadata={"help": "seed"})


class _Timer:
    """Accumulates the wall time of calls to a wrapped callable."""

    def __init__(self, fn: Any) -> None:
        self.fn = fn
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1

    def take(self) -> tuple[float, int]:
        out = (self.seconds, self.calls)
        self.seconds, self.calls = 0.0, 0
        return out


def run(n: int, acquisition: str, args: Args, db: Path) -> dict[str, float]:
    """One setting; returns medians over iterations (seconds) and mean queries."""
    rng = np.random.default_rng(args.seed)
    oracle = arl.NoisyOracle(
        lambda ep: 1000.0 - 100.0 * float(np.sum((ep.outcome - GOAL) ** 2)), 20.0, seed=args.seed
    )
    acq = EPD(kappa=0.02, epsilon=args.epsilon) if acquisition == "epd" else PI(threshold=1.1)
    store = arl.RatingStore(db, run_id=f"{acquisition}-{n}", outcome_dim=5)
    learner = arl.ActiveRewardLearner(arl.GPRewardModel(5), oracle, acquisition=acq, store=store)
    score = acq.score = _Timer(acq.score)  # type: ignore[method-assign]
    fit = learner.model.fit = _Timer(learner.model.fit)  # type: ignore[method-assign]
    write = store.add = _Timer(store.add)  # type: ignore[method-assign]
    policy = GaussianPolicy(mean=np.zeros(5), cov=np.eye(5))
    update = REPSPolicyUpdate(args.epsilon)
    rows: dict[str, list[float]] = {k: [] for k in ("update", "score", "fit", "store", "q")}
    for it in range(args.iterations):
        omegas = policy.sample(n, rng)
        episodes = [arl.Episode(outcome=w, episode_id=f"it{it}-{i}") for i, w in enumerate(omegas)]
        t0 = time.perf_counter()
        queries = learner.update(episodes, policy_update=update)
        rows["update"].append(time.perf_counter() - t0)
        rows["score"].append(score.take()[0])
        rows["fit"].append(fit.take()[0])
        rows["store"].append(write.take()[0])
        rows["q"].append(len(queries))
        policy.fit(omegas, reps_weights(learner.rewards_for(episodes), args.epsilon).numpy())
    store.close()
    out = {k: statistics.median(v) for k, v in rows.items() if k != "q"}
    out["q"] = float(np.mean(rows["q"]))
    out["total_q"] = float(np.sum(rows["q"]))
    return out


def main(args: Args) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch threads={torch.get_num_threads()} iterations={args.iterations} d=5")
    print(
        f"{'N':>6} {'acq':>4} {'update s':>9} {'score s':>8} {'refit s':>8} {'store s':>8} "
        f"{'other s':>8} {'queries/it':>10}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.n_samples:
            for acquisition in args.acquisitions:
                r = run(n, acquisition, args, Path(tmp) / "ratings.db")
                other = max(0.0, r["update"] - r["score"] - r["fit"] - r["store"])
                print(
                    f"{n:>6} {acquisition:>4} {r['update']:>9.3f} {r['score']:>8.3f} "
                    f"{r['fit']:>8.3f} {r['store']:>8.4f} {other:>8.3f} {r['q']:>10.1f}"
                )
    print("medians over iterations (the parts' medians need not add up to the update's)")


if __name__ == "__main__":
    main(parse_args(Args))
