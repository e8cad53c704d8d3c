"""EPD: batched (arl_wrappers.acquisition.EPD) vs the naive per-candidate loop.

Run: ``python -m benchmarks.speed.bench_epd`` (from the repository root).
Goals (issue 3): batched ≥ 100× the naive loop at N = 1000, n = 200; EPD over
N = 10,000 candidates < 30 s with memory bounded by chunking (peak RSS reported).
Targets of issue 18, in one run: ``python -m benchmarks.speed.bench_epd --issue18 true``
(2 torch threads; N = 1000, n = 200 with the whole naive loop alongside: ≥ 300× the
naive loop and within 3× of the arithmetic floor; N = 10,000, n = 200 in ≤ 2 s, its
floor printed too); the script prints each target met or missed.

``--device cuda`` (the default where CUDA is available) runs the batched EPD and the
floor on the GPU; the naive loop is CPU code and is skipped there.

The naive loop (``benchmarks.reference.naive_epd``) refits per candidate and solves
each REPS dual with SciPy; where it would take longer than ``--naive-budget`` seconds it
is timed on a subset of candidates and extrapolated linearly (it is a loop over
candidates, each costing the same), which the table marks with ``~``.

Both arms run with the same number of torch threads (``--threads``; SciPy's root
finder in the naive loop is single-threaded either way). The load average of the
machine is printed before and after (timings on a shared machine vary with it).

The arithmetic floor (printed per N): the work no EPD implementation can skip — the
``N x N`` posterior covariance block (``2 n N^2`` flops of its ``V^T V`` product plus the
kernel's ``N^2`` exponentials) and one exponential per fantasised weight (``P N^2``: even
with the optimal temperatures known, every weight must be formed once) — timed at the
rates this machine measures in the same run for a matrix product of the same shape and
for ``exp`` over a cache-sized block. For large N the product is timed on blocks of
columns (the same flops, at most 2**24 output elements at a time).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from arl_wrappers import GPRewardModel
from arl_wrappers.acquisition import EPD
from arl_wrappers.args import parse_args
from benchmarks.reference import naive_epd


@dataclass
class Args:
    """Arguments of the EPD benchmark."""

    n_candidates: list[int] = field(
        default_factory=lambda: [100, 1000, 5000], metadata={"help": "N, candidates = samples"}
    )
    n_ratings: list[int] = field(default_factory=lambda: [20, 200], metadata={"help": "n"})
    dim: int = field(default=5, metadata={"help": "outcome dimension d"})
    epsilon: float = field(default=0.5, metadata={"help": "REPS KL bound"})
    repeats: int = field(default=3, metadata={"help": "timed repeats of the batched EPD"})
    warmup: int = field(
        default=2,
        metadata={
            "help": "untimed calls of the batched EPD first (the worker threads and their "
            "buffers are made once per process; the first call's time is printed apart)"
        },
    )
    naive_budget: float = field(
        default=20.0, metadata={"help": "seconds the naive loop may run before extrapolating"}
    )
    large_n: int = field(default=10_000, metadata={"help": "N of the large run (0: skip)"})
    device: str = field(
        default="cuda" if torch.cuda.is_available() else "cpu", metadata={"help": "torch device"}
    )
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    seed: int = field(default=0, metadata={"help": "data seed"})
    issue18: bool = field(
        default=False,
        metadata={
            "help": "the issue-18 configuration: 2 threads, N=1000 n=200 with the whole "
            "naive loop, N=10,000 n=200; prints the targets met or missed"
        },
    )


#: issue 18's targets: ratio to the naive loop (N = 1000, n = 200), batched / floor
#: there, and seconds of EPD at N = 10,000, n = 200 (2 torch threads)
ISSUE18 = {"ratio": 300.0, "floor": 3.0, "large_s": 2.0}


def problem(n_ratings: int, n: int, d: int, seed: int, device: str):
    """A fitted-looking model (fixed hypers) on the 1000-scale and N outcomes around it."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, size=(n_ratings, d))
    y = 1000 - 100 * np.linalg.norm(x - 0.3, axis=1) + rng.normal(0, 20, n_ratings)
    model = GPRewardModel(d, device=device)
    model.observe(x)
    model.add(x, y, observe=False)
    model.set_hyperparameters(lengthscale=1.5, outputscale=float(np.var(y)) + 1.0, noise=400.0)
    cand = torch.as_tensor(rng.normal(0, 1.2, size=(n, d)), device=device)
    return model, cand


def time_batched(model, cand, epsilon, repeats, warmup=0) -> tuple[float, torch.Tensor, float]:
    """``(median seconds of the timed calls, scores, seconds of the first call)``: the
    median over ``repeats`` calls after ``warmup`` calls (the first of all timed too)."""
    acq = EPD(epsilon=epsilon)
    times, scores, first = [], None, float("nan")
    for i in range(warmup):
        t0 = time.perf_counter()
        acq.score(model, cand)
        if cand.is_cuda:
            torch.cuda.synchronize()
        if i == 0:
            first = time.perf_counter() - t0
    for _ in range(repeats):
        t0 = time.perf_counter()
        scores = acq.score(model, cand)
        if cand.is_cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), scores, first if warmup else times[0]


def time_naive(model, cand, epsilon, budget) -> tuple[float, bool, np.ndarray]:
    """Seconds of the naive loop (extrapolated from 10 candidates beyond ``budget``)."""
    n = cand.shape[0]
    probe = min(n, 10)
    t0 = time.perf_counter()
    naive_epd(model, cand[:probe].cpu(), cand.cpu(), epsilon)
    per = (time.perf_counter() - t0) / probe
    if per * n <= budget:
        t0 = time.perf_counter()
        ref = naive_epd(model, cand.cpu(), cand.cpu(), epsilon)
        return time.perf_counter() - t0, False, ref
    return per * n, True, np.array([])


def _median_time(fn, repeats: int, cuda: bool) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def floor_seconds(n: int, n_ratings: int, p: int, device: str) -> tuple[float, float, float]:
    """The arithmetic floor of EPD at N = n: ``(floor s, gemm GFLOP/s, exp Gelem/s)``.

    Rates measured now, on this device: the ``(N x n) @ (n x N)`` product of the
    posterior covariance, and ``exp`` over a 2**17-element block (cache-resident, the
    fastest it goes), repeated to cover ``P N^2`` elements.
    """
    cuda = device.startswith("cuda")
    a = torch.randn(n_ratings, n, dtype=torch.float64, device=device)
    cols = min(n, max(1, 2**24 // n))  # N x N output in blocks of columns beyond 2**24
    out = torch.empty(n, cols, dtype=torch.float64, device=device)
    t_mm = _median_time(lambda: torch.mm(a.T, a[:, :cols], out=out), 5, cuda)
    gemm = 2.0 * n_ratings * n * cols / t_mm
    block = torch.rand(2**17, dtype=torch.float64, device=device)
    buf = torch.empty_like(block)
    reps = max(1, (p + 1) * n * n // block.numel())

    def exps() -> None:
        for _ in range(reps):
            torch.exp(block, out=buf)

    t_exp = _median_time(exps, 3, cuda)
    exp_rate = reps * block.numel() / t_exp
    floor = 2.0 * n_ratings * n * n / gemm + (p + 1) * n * n / exp_rate
    return floor, gemm / 1e9, exp_rate / 1e9


def _rss_mib(field: str) -> float:
    """VmRSS / VmHWM of this process in MiB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak() -> None:
    """Reset VmHWM (the peak RSS) to the current RSS (Linux: clear_refs 5)."""
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def _large(
    n: int, d: int, epsilon: float, seed: int, device: str, threads: int, out: mp.Queue
) -> None:
    if threads:  # a spawned process starts with torch's default
        torch.set_num_threads(threads)
    model, cand = problem(200, n, d, seed, device)
    model.predict(cand[:10])  # warm up (cached factors)
    _reset_peak()
    base = _rss_mib("VmRSS")
    t0 = time.perf_counter()
    model.predict(cand)
    t_pred = time.perf_counter() - t0
    t0 = time.perf_counter()
    EPD(epsilon=epsilon).score(model, cand)
    t_epd = time.perf_counter() - t0
    peak = _rss_mib("VmHWM")
    gpu = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None
    out.put((t_pred, t_epd, base, peak - base, gpu))


def main(args: Args) -> None:
    if args.issue18:
        args.device, args.threads = "cpu", 2
        args.n_candidates, args.n_ratings = [1000], [200]
        args.large_n, args.naive_budget = 10_000, max(args.naive_budget, 900.0)
        args.repeats = max(args.repeats, 11)
    if args.threads:
        torch.set_num_threads(args.threads)
    on_cpu = args.device == "cpu"
    print(
        f"device={args.device} torch threads={torch.get_num_threads()} d={args.dim} "
        f"epsilon={args.epsilon}; load average {_load()}"
    )
    print(
        f"batched: median of {args.repeats} calls after {args.warmup} untimed ones "
        "(the first call of each setting is printed below the table)"
    )
    print(
        f"{'N':>6} {'n':>5} {'batched s':>10} {'naive s':>10} {'ratio':>9} {'max rel err':>12} "
        f"{'floor s':>9} {'/floor':>7}"
    )
    rates, rows, firsts = [], {}, []
    for n in args.n_candidates:
        for m in args.n_ratings:
            model, cand = problem(m, n, args.dim, args.seed, args.device)
            t_b, scores, t_first = time_batched(
                model, cand, args.epsilon, args.repeats, args.warmup
            )
            firsts.append(f"N={n} n={m} {t_first:.4f} s")
            if on_cpu:
                t_n, extrapolated, ref = time_naive(model, cand, args.epsilon, args.naive_budget)
            else:  # the naive loop is CPU code
                t_n, extrapolated, ref = float("nan"), False, np.array([])
            floor, gemm, exp_rate = floor_seconds(n, m, 2, args.device)
            rates.append((gemm, exp_rate))
            rows[(n, m)] = (t_n / t_b, t_b / floor, extrapolated)
            mark = "~" if extrapolated else " "
            if ref.size:
                err = float(np.max(np.abs(scores.cpu().numpy() - ref) / np.maximum(ref, 1e-12)))
                err_s = f"{err:.1e}"
            else:
                err_s = "-"
            naive_s, ratio_s = (
                (f"{t_n:>9.2f}", f"{t_n / t_b:>8.0f}x") if on_cpu else (f"{'-':>9}", f"{'-':>9}")
            )
            print(
                f"{n:>6} {m:>5} {t_b:>10.4f} {mark}{naive_s} {ratio_s} {err_s:>12} "
                f"{floor:>9.4f} {t_b / floor:>6.1f}x"
            )
    print("first call of each setting (untimed above): " + ", ".join(firsts))
    print(
        "floor rates (median over the settings): gemm "
        f"{statistics.median(r[0] for r in rates):.1f} GFLOP/s, exp "
        f"{statistics.median(r[1] for r in rates):.2f} Gelem/s"
    )
    if args.large_n:
        ctx = mp.get_context("spawn")
        q: mp.Queue = ctx.Queue()
        p = ctx.Process(
            target=_large,
            args=(args.large_n, args.dim, args.epsilon, args.seed, args.device, args.threads, q),
        )
        p.start()
        t_pred, t_epd, base, extra, gpu = q.get()
        p.join()
        floor, gemm, exp_rate = floor_seconds(args.large_n, 200, 2, args.device)
        print(
            f"\nN={args.large_n}, n=200: GP predict {t_pred:.3f} s, EPD {t_epd:.2f} s "
            f"(floor {floor:.3f} s: batched / floor {t_epd / floor:.1f}x; gemm {gemm:.1f} "
            f"GFLOP/s, exp {exp_rate:.2f} Gelem/s); RSS before {base:.0f} MiB, peak RSS "
            f"growth during predict + EPD {extra:.0f} MiB (EPD chunks of "
            f"{EPD().max_elements} elements = {EPD().max_elements * 8 / 2**20:.0f} MiB per "
            "fantasised-means block)" + (f", CUDA peak {gpu:.0f} MiB" if gpu is not None else "")
        )
        rows["large"] = t_epd
    print(f"load average {_load()}")
    if args.issue18:
        _report_issue18(rows)


def _load() -> str:
    """The 1/5/15-minute load averages (Unix), as text."""
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def _report_issue18(rows: dict) -> None:
    """Print issue 18's targets, each met or missed, from this run's numbers."""
    ratio, per_floor, extrapolated = rows[(1000, 200)]
    large = rows.get("large", float("nan"))
    checks = [
        (
            f"N=1000 n=200: >= {ISSUE18['ratio']:.0f}x the naive loop",
            ratio >= ISSUE18["ratio"],
            f"{ratio:.0f}x" + (" (naive extrapolated)" if extrapolated else ""),
        ),
        (
            f"N=1000 n=200: within {ISSUE18['floor']:.0f}x of the floor",
            per_floor <= ISSUE18["floor"],
            f"{per_floor:.2f}x",
        ),
        (
            f"N=10000 n=200: EPD <= {ISSUE18['large_s']:.0f} s",
            large <= ISSUE18["large_s"],
            f"{large:.2f} s",
        ),
    ]
    print("\nissue 18 targets (2 torch threads):")
    for name, met, value in checks:
        print(f"  {name}: {value} -> {'met' if met else 'MISSED'}")


if __name__ == "__main__":
    main(parse_args(Args))
