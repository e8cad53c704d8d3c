"""GP reward model: fit and predict times, BoTorch's L-BFGS-B helper vs torch.optim.LBFGS.

Run: ``python -m benchmarks.speed.bench_gp`` (from the repository root).
Goal (issue 2): fitting 500 ratings in 5-D < 2 s, predicting 100,000 outcomes < 1 s,
on a 2-core machine. Prints medians over ``--repeats`` runs.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field

import numpy as np
import torch

from arl_wrappers import GPRewardModel
from arl_wrappers.args import parse_args
from benchmarks.speed._timing import clock


@dataclass
class Args:
    """Arguments of the GP benchmark."""

    n_ratings: list[int] = field(
        default_factory=lambda: [50, 200, 500, 1000], metadata={"help": "training-set sizes m"}
    )
    n_predict: list[int] = field(
        default_factory=lambda: [10_000, 100_000], metadata={"help": "prediction sizes N"}
    )
    dim: int = field(default=5, metadata={"help": "outcome dimension d"})
    repeats: int = field(default=3, metadata={"help": "repeats per setting (median reported)"})
    restarts: int = field(default=2, metadata={"help": "L-BFGS restarts per fit"})
    device: str = field(
        default="cuda" if torch.cuda.is_available() else "cpu", metadata={"help": "torch device"}
    )
    seed: int = field(default=0, metadata={"help": "data seed"})


def synthetic(n: int, d: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Ratings of a smooth 5-D function on the paper's 1000-scale plus N(0, 20²) noise."""
    x = rng.uniform(-1.5, 1.5, size=(n, d))
    f = 1000.0 - 100.0 * np.linalg.norm(np.cumsum(np.cos(x), axis=1)[:, -2:], axis=1)
    return x, f + 20.0 * rng.standard_normal(n)


def main(args: Args) -> None:
    rng = np.random.default_rng(args.seed)
    print(f"device={args.device} torch threads={torch.get_num_threads()} d={args.dim}")
    print(f"{'m':>6} {'optimizer':>9} {'fit s (median)':>15} {'mll/datum':>10}")
    fitted: dict[int, GPRewardModel] = {}
    for m in args.n_ratings:
        x, y = synthetic(m, args.dim, rng)
        for optimizer in ("scipy", "torch"):
            times, mlls = [], []
            for r in range(args.repeats):
                model = GPRewardModel(
                    args.dim,
                    device=args.device,
                    n_restarts=args.restarts,
                    optimizer=optimizer,
                    seed=r,
                )
                model.observe(x)
                model.add(x, y, observe=False)
                t0 = clock()
                out = model.fit()
                times.append(clock() - t0)
                mlls.append(out["mll"])
            print(
                f"{m:>6} {optimizer:>9} {statistics.median(times):>15.3f} "
                f"{statistics.median(mlls):>10.4f}"
            )
            if optimizer == "scipy":
                fitted[m] = model
    print(f"\n{'m':>6} {'N':>8} {'predict s':>10} {'mean-only s':>12}")
    for m, model in fitted.items():
        for n in args.n_predict:
            q = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(n, args.dim)))
            tp, tm = [], []
            for _ in range(args.repeats):
                t0 = clock()
                model.predict(q)
                tp.append(clock() - t0)
                t0 = clock()
                model.mean(q)
                tm.append(clock() - t0)
            print(f"{m:>6} {n:>8} {statistics.median(tp):>10.3f} {statistics.median(tm):>12.3f}")


if __name__ == "__main__":
    main(parse_args(Args))
