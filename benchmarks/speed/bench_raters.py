"""Fitting the ratings of several raters (the general, per-rater path) against one rater.

Run: ``python -m benchmarks.speed.bench_raters`` (from the repository root).
For each size m: the median ``fit()`` seconds of m ratings by one rater (the exact
Gaussian path) and of the same ratings split among three raters of noise 5 / 20 / 60
with ``rater_model="noise"`` (L-BFGS over the kernel's and the raters' parameters),
the latter also with the evidence in its general Laplace form (a Newton mode, a Newton
step and log|I + W½KW½|: what the ratings-only case computed before it took the
Gaussian marginal likelihood directly), and the fitted noise stds. The paths alternate
within each repeat, so load drifts hit them alike. Prints one markdown table.
"""

from __future__ import annotations

import contextlib
import statistics
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch

from arl_wrappers import GPRewardModel, laplace
from arl_wrappers.args import parse_args
from benchmarks.speed._timing import clock

NOISE = {"careful": 5.0, "average": 20.0, "sloppy": 60.0}


@dataclass
class Args:
    """Arguments of the several-raters fit benchmark."""

    sizes: list[int] = field(default_factory=lambda: [150, 300, 600], metadata={"help": "m"})
    dim: int = field(default=5, metadata={"help": "outcome dimension d"})
    repeats: int = field(default=3, metadata={"help": "fits per size and path (median)"})
    threads: int = field(default=1, metadata={"help": "torch threads"})
    seed: int = field(default=0, metadata={"help": "data seed"})


def newton_evidence(k: torch.Tensor, sites: laplace.Sites, mode: object) -> torch.Tensor:
    """The Laplace evidence in its general form on Gaussian sites (the former path)."""
    with torch.no_grad():
        detached = laplace.Sites(*(t.detach() for t in vars(sites).values()))
        u = torch.zeros(k.shape[0], dtype=k.dtype)
        for _ in range(2):  # the mode: the first Newton step, then one that confirms it
            u = laplace._newton(k.detach(), detached, u)[0]
    u, a, _ = laplace._newton(k, sites, u)
    logp, _, w = laplace.log_likelihood(u, sites)
    sw = w.sqrt()
    b_mat = torch.eye(k.shape[0], dtype=k.dtype) + sw[:, None] * k * sw[None, :]
    chol = torch.linalg.cholesky(b_mat)
    return logp.sum() - 0.5 * (a * u).sum() - torch.log(chol.diagonal()).sum()


@contextlib.contextmanager
def general_form() -> Iterator[None]:
    """Fit with :func:`newton_evidence` in place of the Gaussian shortcut."""
    saved = laplace.evidence
    laplace.evidence = newton_evidence
    try:
        yield
    finally:
        laplace.evidence = saved


def fit_once(x: np.ndarray, y: np.ndarray, raters: list[str] | None) -> tuple[float, object]:
    """Seconds of one fresh fit, and the model."""
    model = GPRewardModel(x.shape[1], rater_model="noise", seed=0)
    model.add(x, y, raters=raters)
    t0 = clock()
    model.fit()
    return clock() - t0, model


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    print(f"threads={torch.get_num_threads()} d={args.dim} repeats={args.repeats}")
    print(
        "| m | one rater s | three raters s | three raters, general form s | speed-up "
        "| noise stds |"
    )
    print("|---|---|---|---|---|---|")
    for m in args.sizes:
        x = rng.uniform(-1.5, 1.5, size=(m, args.dim))
        names = [list(NOISE)[i % 3] for i in range(m)]
        noise = np.array([NOISE[n] for n in names])
        y = 1000.0 - 100.0 * np.linalg.norm(x - 0.3, axis=1) + noise * rng.normal(size=m)
        times: dict[str, list[float]] = {"one": [], "three": [], "general": []}
        for _ in range(args.repeats):
            times["one"].append(fit_once(x, y, None)[0])
            t, model = fit_once(x, y, names)
            times["three"].append(t)
            with general_form():
                t, before = fit_once(x, y, names)
            times["general"].append(t)
        med = {key: statistics.median(v) for key, v in times.items()}
        stds = " / ".join(f"{p['noise'] ** 0.5:.1f}" for p in model.rater_parameters().values())
        same = max(
            abs(p["noise"] - q["noise"]) / q["noise"]
            for p, q in zip(
                model.rater_parameters().values(), before.rater_parameters().values(), strict=True
            )
        )
        print(
            f"| {m} | {med['one']:.2f} | {med['three']:.2f} | {med['general']:.2f} | "
            f"{med['general'] / med['three']:.1f} | {stds} (rel. diff {same:.0e}) |"
        )


if __name__ == "__main__":
    main(parse_args(Args))
