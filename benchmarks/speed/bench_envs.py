"""Throughput of the arl_envs tasks: episodic rollouts/s and step-env steps/s.

Not a test. Run ``python -m benchmarks.speed.bench_envs [--repeats 5 ...]``.

Five-link reaching (one rollout = 100 control steps = 200 MuJoCo steps):

- ``episodic step (fast)``: ``FiveLinkReachEpisodicEnv.step(omega)`` in a Python loop,
  each step one ``mujoco.rollout`` call of one rollout;
- ``episodic step (generic)``: the same through the generic ``EpisodicDMPEnv`` loop over
  the step env's ``step`` (``fast=False``);
- ``rollout_batch(B)``: B rollouts in one call (``mujoco.rollout``, one thread, or
  ``--threads`` threads);
- ``step env``: ``FiveLinkReachEnv.step`` steps/s with random position targets.

Each number is the median over ``--repeats`` timed repeats (after one warm-up).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from arl_envs.five_link import N_PARAMS, N_STEPS, FiveLinkReachEnv, FiveLinkReachEpisodicEnv
from arl_wrappers._args import parse_args


@dataclass
class Args:
    """Throughput of the arl_envs tasks (median over repeats)."""

    repeats: int = 5
    """timed repeats per cell (the median is reported)"""
    rollouts: int = 200
    """rollouts per timed gym-step loop (a quarter of it for the generic path)"""
    batch_sizes: list[int] = field(default_factory=lambda: [1, 10, 100, 1000])
    """batch sizes B of rollout_batch"""
    threads: int = 1
    """mujoco.rollout threads for rollout_batch"""
    episodes: int = 20
    """step-env episodes (of 100 steps) per repeat"""
    seed: int = 0
    """seed of the random omegas and actions"""


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(Args, argv)
    rng = np.random.default_rng(args.seed)
    omegas = rng.normal(0.0, 1.0, (max(args.rollouts, max(args.batch_sizes)), N_PARAMS))

    print("five-link reaching: 100 control steps (200 MuJoCo steps) per rollout")
    print(f"median of {args.repeats} repeats\n")
    rows: list[tuple[str, float, str]] = []

    for fast in (True, False):
        env = FiveLinkReachEpisodicEnv(fast=fast)
        env.reset(seed=args.seed)
        n = args.rollouts if fast else max(20, args.rollouts // 4)

        def loop(env: FiveLinkReachEpisodicEnv = env, n: int = n) -> None:
            for w in omegas[:n]:
                env.step(w)

        t = median_seconds(loop, args.repeats)
        rows.append((f"episodic step ({'fast' if fast else 'generic'})", n / t, "rollouts/s"))
        env.close()

    env = FiveLinkReachEpisodicEnv(n_threads=args.threads)
    for b in args.batch_sizes:
        t = median_seconds(lambda b=b: env.rollout_batch(omegas[:b]), args.repeats)
        rows.append((f"rollout_batch(B={b}, threads={args.threads})", b / t, "rollouts/s"))
    env.close()

    step_env = FiveLinkReachEnv()
    actions = rng.uniform(-1.0, 1.0, (N_STEPS, 5)).astype(np.float32)

    def episodes() -> None:
        for _ in range(args.episodes):
            step_env.reset()
            for a in actions:
                step_env.step(a)

    t = median_seconds(episodes, args.repeats)
    rows.append(("step env FiveLinkReachEnv.step", args.episodes * N_STEPS / t, "steps/s"))

    width = max(len(r[0]) for r in rows)
    for name, rate, unit in rows:
        print(f"{name:<{width}}  {rate:>10.0f} {unit}")


if __name__ == "__main__":
    main()
