"""GP reward model at scale: thousands of ratings, 100,000 outcomes (issue 18).

Run: ``python -m benchmarks.speed.bench_scale`` (from the repository root).
Goals: 5,000 ratings, 100,000 outcomes, mean + std <= 1 s on 2 CPU threads, >= 20x the
exact path in the same run, std error <= 2 % of the prior std; fit with 5,000 ratings
<= 30 s. Also times the alternatives the choice was made among: GPyTorch's LOVE
predictive variances (``fast_pred_var``) on the exact GP, and a KeOps kernel for the
exact mean (when ``pykeops`` is installed). Prints one markdown table.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field

import gpytorch
import numpy as np
import torch

from arl_wrappers import GPRewardModel
from arl_wrappers.args import parse_args
from benchmarks.speed._timing import clock


@dataclass
class Args:
    """Arguments of the scaling benchmark."""

    n_ratings: int = field(default=5000, metadata={"help": "ratings m"})
    n_predict: int = field(default=100_000, metadata={"help": "outcomes N to predict"})
    dim: int = field(default=5, metadata={"help": "outcome dimension d"})
    n_inducing: list[int] = field(
        default_factory=lambda: [256, 512], metadata={"help": "inducing points M to time"}
    )
    repeats: int = field(default=3, metadata={"help": "repeats of the fast paths (median)"})
    exact_outcomes: int = field(
        default=0,
        metadata={"help": "time the exact path on this many outcomes and scale to N (0: all N)"},
    )
    threads: int = field(default=2, metadata={"help": "torch threads"})
    love: bool = field(default=True, metadata={"help": "time GPyTorch's LOVE variances"})
    keops: bool = field(default=True, metadata={"help": "time a KeOps exact mean"})
    device: str = field(
        default="cuda" if torch.cuda.is_available() else "cpu", metadata={"help": "torch device"}
    )
    seed: int = field(default=0, metadata={"help": "data seed"})


def reward(x: np.ndarray) -> np.ndarray:
    """The reaching task's form, 1000 − 100‖x − 0.3‖, on the paper's 1000 scale."""
    return 1000.0 - 100.0 * np.linalg.norm(x - 0.3, axis=1)


def timed(fn, repeats: int) -> tuple[float, object]:
    """Median seconds of ``repeats`` calls of ``fn`` and its last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = clock()
        out = fn()
        times.append(clock() - t0)
    return statistics.median(times), out


def love_std(model: GPRewardModel, q: torch.Tensor) -> tuple[float, float, torch.Tensor]:
    """LOVE on the exact GP: (precompute s, predict s, latent std (N,) rating units)."""
    gp, lik = model._gp, model._likelihood
    gp.set_train_data(model._scale_x(model._x), model._scaled_y(), strict=False)
    gp.eval()
    lik.eval()
    z = model._scale_x(q)
    stds = []
    with torch.no_grad(), gpytorch.settings.fast_pred_var(), gpytorch.settings.max_cholesky_size(0):
        t0 = clock()
        _ = gp(z[:10]).variance  # builds the mean and LOVE caches
        t1 = clock()
        for lo in range(0, len(z), 8192):
            stds.append(gp(z[lo : lo + 8192]).variance.clamp_min(0).sqrt())
        t2 = clock()
    return t1 - t0, t2 - t1, torch.cat(stds) * model.rating_scale


def keops_mean(model: GPRewardModel, q: torch.Tensor) -> float:
    """Seconds of the exact posterior mean k(O, X) α through a KeOps reduction."""
    from pykeops.torch import LazyTensor

    chol, alpha = model._factor()  # exact: the model is built with method="exact"
    ls, os_, _ = model._internal()
    a = LazyTensor((model._scale_x(q) / ls)[:, None, :].contiguous())
    b = LazyTensor((model._scale_x(model._x) / ls)[None, :, :].contiguous())
    w = LazyTensor(alpha[None, :, None].contiguous())
    t0 = clock()
    (((-0.5 * ((a - b) ** 2).sum(-1)).exp() * w).sum(1) * os_)
    return clock() - t0


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    d = args.dim
    x = rng.uniform(-1.5, 1.5, size=(args.n_ratings, d))
    y = reward(x) + 20.0 * rng.standard_normal(args.n_ratings)
    q = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(args.n_predict, d)), device=args.device)
    print(
        f"device={args.device} threads={torch.get_num_threads()} m={args.n_ratings} "
        f"N={args.n_predict} d={d}"
    )

    model = GPRewardModel(d, device=args.device, n_inducing=max(args.n_inducing))
    model.observe(x)
    model.add(x, y, observe=False)
    t0 = clock()
    model.fit()
    t_fit = clock() - t0
    t0 = clock()
    model._factor()
    t_build = clock() - t0
    prior_std = math.sqrt(model.outputscale)
    fitted = min(model.fit_ratings, model.n_ratings)
    print(
        f"fit ({fitted} of {model.n_ratings} ratings): {t_fit:.2f} s; "
        f"inducing factor (M={model.n_inducing}): {t_build:.2f} s; prior std {prior_std:.2f}; "
        f"noise std {math.sqrt(model.noise):.2f}"
    )

    exact = GPRewardModel(d, device=args.device, method="exact")
    exact.load_state_dict(model.state_dict() | {"config": exact.state_dict()["config"]})
    t0 = clock()
    exact._factor()
    t_exact_build = clock() - t0
    n_ex = args.exact_outcomes or args.n_predict
    t0 = clock()
    mean_x, std_x = exact.predict(q[:n_ex])
    t_exact = (clock() - t0) * args.n_predict / n_ex
    t0 = clock()
    exact.mean(q[:n_ex])  # the like-for-like reference of the "mean only" rows
    t_exact_mean = (clock() - t0) * args.n_predict / n_ex
    mark = "" if n_ex == args.n_predict else "~"
    truth = torch.as_tensor(reward(q[:n_ex].cpu().numpy()), device=mean_x.device)

    rows = [
        (
            "exact (Cholesky of all m)",
            f"{mark}{t_exact:.2f}",
            "1",
            "0",
            "0",
            f"{float(((mean_x - truth) ** 2).mean().sqrt()):.2f}",
            f"{t_exact_build:.2f}",
        ),
        ("exact, mean only", f"{mark}{t_exact_mean:.2f}", "1", "–", "", "", ""),
    ]

    def row(name: str, t: float, mean: torch.Tensor | None, std: torch.Tensor, build: float):
        err = (std[:n_ex] - std_x).abs()
        m_err = "–" if mean is None else f"{float((mean[:n_ex] - mean_x).abs().max()):.3f}"
        rmse = "–" if mean is None else f"{float(((mean[:n_ex] - truth) ** 2).mean().sqrt()):.2f}"
        rows.append(
            (
                name,
                f"{t:.3f}",
                f"{t_exact / t:.0f}",
                f"{float(err.max()) / prior_std:.2e} (rel. {float((err / std_x).max()):.3f})",
                m_err,
                rmse,
                f"{build:.2f}",
            )
        )

    for m in args.n_inducing:
        ind = GPRewardModel(d, device=args.device, method="inducing", n_inducing=m)
        ind.load_state_dict(model.state_dict() | {"config": ind.state_dict()["config"]})
        t0 = clock()
        ind._factor()
        build = clock() - t0
        t, (mean, std) = timed(lambda ind=ind: ind.predict(q), args.repeats)
        row(f"inducing M={m} (mean + std)", t, mean, std, build)
        t_mean, _ = timed(lambda ind=ind: ind.mean(q), args.repeats)
        rows.append(
            (
                f"inducing M={m}, mean only (× the exact mean only)",
                f"{t_mean:.3f}",
                f"{t_exact_mean / t_mean:.0f}",
                "–",
                "",
                "",
                "",
            )
        )
    if args.love:
        pre, t_love, std_love = love_std(exact, q)
        row("LOVE (GPyTorch fast_pred_var, exact GP)", t_love, None, std_love, pre)
    if args.keops:
        try:
            t_k = keops_mean(exact, q)
            t_k = min(t_k, keops_mean(exact, q))  # the first call compiles
            rows.append(
                (
                    "KeOps exact mean only (× the exact mean only; variance needs m solves)",
                    f"{t_k:.3f}",
                    f"{t_exact_mean / t_k:.0f}",
                    "–",
                    "0",
                    "",
                    "",
                )
            )
        except ImportError:
            print("pykeops not installed: KeOps row skipped")

    print(
        "\n| posterior | mean + std, N outcomes (s) | × exact | max std error / prior std "
        "(max rel. to exact std) | max mean diff. to exact | RMSE to true reward | build (s) |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main(parse_args(Args))
