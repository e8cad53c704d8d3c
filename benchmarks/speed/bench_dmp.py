"""Time batched DMP rollouts of arl_wrappers against dfki's ``movement_primitives``.

Not a test. Run ``python benchmarks/speed/bench_dmp.py [--repeats 7 ...]``.

Both integrate the same discrete DMP (T = ``duration`` s, output every ``dt`` s). Ours is
vectorised over the batch (one call, Python loop over time steps only); movement_primitives
has no batched rollout, so it is called once per parameter vector. Two settings of theirs:
``euler-cython`` with ``int_dt = dt`` (the same number of Euler steps as ours with one
sub-step) and its default ``rk4-cython`` with ``int_dt = 0.001`` (compared with ours at
``dt / 0.001`` sub-steps). Ours also returns velocities and accelerations; theirs positions only.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from arl_wrappers.args import parse_args
from arl_wrappers.policy_search.dmp import DMP


@dataclass
class Args:
    """Batched DMP rollouts vs movement_primitives."""

    batch_sizes: str = "1,10,100,1000"
    """comma-separated numbers of rollouts B per call"""
    n_dims: int = 5
    """joints"""
    n_basis: int = 20
    """basis functions per joint"""
    duration: float = 1.0
    """movement duration T in s"""
    dt: float = 0.01
    """output step in s"""
    repeats: int = 7
    """timed repeats per cell (the median is reported)"""
    seed: int = 0
    """seed of the random weights"""


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    args = parse_args(Args)
    batches = [int(b) for b in args.batch_sizes.split(",")]
    rng = np.random.default_rng(args.seed)
    y0, goal = np.zeros(args.n_dims), np.ones(args.n_dims)
    fine = max(1, round(args.dt / 0.001))
    ours = DMP(args.n_dims, args.n_basis, args.duration, args.dt, y0=y0, goal=goal)
    ours_fine = DMP(
        args.n_dims, args.n_basis, args.duration, args.dt, y0=y0, goal=goal, n_substeps=fine
    )

    try:
        from movement_primitives.dmp import DMP as MPDMP
    except ImportError as exc:
        MPDMP = None
        print(f"movement_primitives not importable ({exc}); timing arl_wrappers only.\n")

    def mp_loop(weights: np.ndarray, int_dt: float, step: str) -> Callable[[], object]:
        mp = MPDMP(
            n_dims=args.n_dims,
            execution_time=args.duration,
            dt=args.dt,
            n_weights_per_dim=args.n_basis,
            int_dt=int_dt,
        )
        mp.configure(start_y=y0, goal_y=goal)

        def run() -> list[np.ndarray]:
            out = []
            for w in weights:
                mp.set_weights(w)
                out.append(mp.open_loop(step_function=step)[1])
            return out

        return run

    print(
        f"DMP rollout: {args.n_dims} joints x {args.n_basis} basis, T = {args.duration} s, "
        f"dt = {args.dt} s; median of {args.repeats} repeats, milliseconds per call of B rollouts"
    )
    head = f"{'B':>6} | {'ours':>9} {'ours-step':>9} {'mp euler':>9} {'ratio':>7} |"
    head += f" {'ours x' + str(fine):>9}"
    head += f" {'mp rk4':>9} {'ratio':>7}"
    print(head)
    print("-" * len(head))
    for n_b in batches:
        weights = rng.normal(0.0, 1.0, (n_b, ours.n_params))
        t_ours = median_seconds(lambda w=weights: ours.rollout(w), args.repeats)
        t_step = median_seconds(lambda w=weights: ours._rollout_euler(w), args.repeats)
        t_fine = median_seconds(lambda w=weights: ours_fine.rollout(w), args.repeats)
        cells = [f"{n_b:>6} | {1e3 * t_ours:>9.3f} {1e3 * t_step:>9.3f}"]
        if MPDMP is not None:
            t_mp = median_seconds(mp_loop(weights, args.dt, "euler-cython"), args.repeats)
            cells.append(f"{1e3 * t_mp:>9.3f} {t_mp / t_ours:>7.1f}")
        else:
            cells.append(f"{'n/a':>9} {'':>7}")
        cells.append(f"| {1e3 * t_fine:>9.3f}")
        if MPDMP is not None:
            t_rk4 = median_seconds(mp_loop(weights, 0.001, "rk4-cython"), args.repeats)
            cells.append(f"{1e3 * t_rk4:>9.3f} {t_rk4 / t_fine:>7.1f}")
        else:
            cells.append(f"{'n/a':>9}")
        print(" ".join(cells))
    print(
        "\nours: DMP.rollout (superposition of precomputed Euler responses); ours-step: the same "
        "Euler recursion stepped through time for the whole batch (DMP._rollout_euler).\n"
        "ratio = movement_primitives time / DMP.rollout time (> 1: ours is faster). "
        f"'mp euler': euler-cython, int_dt = dt; 'mp rk4': its default rk4-cython, int_dt = "
        f"0.001 s, against ours with {fine} Euler sub-steps."
    )


if __name__ == "__main__":
    main()
