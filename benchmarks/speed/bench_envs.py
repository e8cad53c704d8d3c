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

Via-point tasks (one rollout = 100 control steps = 200 MuJoCo steps; ``omega`` 20-D)
and pendulum swing-up (250 control steps = 1000 MuJoCo steps; ``omega`` 10-D): the same
rows (episodic step fast / generic, ``rollout_batch(B)``, step env), with omegas from
each task's initial exploration. ``--tasks`` picks the tasks.

Grasping (``grasp_box``, ``grasp_pestle``; one grasp = 44 control steps = 440 MuJoCo
steps, a Python ``mj_step`` loop): ``GraspEnv.step(omega)`` grasps/s with omegas from
the initial exploration ``N(INITIAL_MEAN, EXPLORATION_SIGMA^2 I)``, and the step view's
``GraspStepEnv.step`` steps/s.

Each number is the median over ``--repeats`` timed repeats (after one warm-up).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from arl_envs import grasping as _grasping
from arl_envs import pendulum as _pendulum
from arl_envs import via_points as _via_points
from arl_envs.five_link import N_PARAMS, N_STEPS, FiveLinkReachEnv, FiveLinkReachEpisodicEnv
from arl_wrappers.args import parse_args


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
    tasks: list[str] = field(
        default_factory=lambda: [
            "five_link",
            "via_point1",
            "via_point2",
            "pendulum",
            "grasp_box",
            "grasp_pestle",
        ]
    )
    """tasks to time: five_link, via_point1, via_point2, pendulum, grasp_box, grasp_pestle"""


#: (title, episodic env factory, step env factory, n_params, exploration sigma, control
#: steps per rollout, step-env action scale).
TaskSpec = tuple[str, Callable[..., Any], Callable[[], Any], int, float, int, float]

#: The other tasks, by name.
OTHER_TASKS: dict[str, TaskSpec] = {
    "via_point1": (
        "via point, 1 VP: 100 control steps (200 MuJoCo steps) per rollout",
        _via_points.ViaPoint1EpisodicEnv,
        _via_points.ViaPoint1Env,
        _via_points.N_PARAMS,
        _via_points.EXPLORATION_SIGMA,
        _via_points.N_STEPS,
        1.0,
    ),
    "via_point2": (
        "via point, 2 VPs: 100 control steps (200 MuJoCo steps) per rollout",
        _via_points.ViaPoint2EpisodicEnv,
        _via_points.ViaPoint2Env,
        _via_points.N_PARAMS,
        _via_points.EXPLORATION_SIGMA,
        _via_points.N_STEPS,
        1.0,
    ),
    "pendulum": (
        "pendulum swing-up: 250 control steps (1000 MuJoCo steps) per rollout",
        _pendulum.PendulumSwingUpEpisodicEnv,
        _pendulum.PendulumSwingUpEnv,
        _pendulum.N_PARAMS,
        _pendulum.EXPLORATION_SIGMA,
        _pendulum.N_STEPS,
        3.0,
    ),
}


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def print_rows(rows: list[tuple[str, float, str]]) -> None:
    """Print ``(name, rate, unit)`` rows as an aligned table."""
    width = max(len(r[0]) for r in rows)
    for name, rate, unit in rows:
        print(f"{name:<{width}}  {rate:>10.0f} {unit}")


def _episodic_rows(make_epi: Any, omegas: np.ndarray, args: Args) -> list[tuple[str, float, str]]:
    """Rows ``(label, rate, unit)`` of an episodic env: ``step`` one rollout at a time
    on the fast and the generic path, then ``rollout_batch`` at each batch size."""
    rows: list[tuple[str, float, str]] = []
    for fast in (True, False):
        env = make_epi(fast=fast)
        env.reset(seed=args.seed)
        n = args.rollouts if fast else max(20, args.rollouts // 4)

        def loop(env: Any = env, n: int = n) -> None:
            for w in omegas[:n]:
                env.step(w)

        t = median_seconds(loop, args.repeats)
        rows.append((f"episodic step ({'fast' if fast else 'generic'})", n / t, "rollouts/s"))
        env.close()
    env = make_epi(n_threads=args.threads)
    for b in args.batch_sizes:
        t = median_seconds(lambda b=b: env.rollout_batch(omegas[:b]), args.repeats)
        rows.append((f"rollout_batch(B={b}, threads={args.threads})", b / t, "rollouts/s"))
    env.close()
    return rows


def bench_other(name: str, args: Args) -> None:
    """Time one of :data:`OTHER_TASKS` (the rows of the five-link table)."""
    title, make_epi, make_step, n_params, sigma, n_steps, scale = OTHER_TASKS[name]
    rng = np.random.default_rng(args.seed)
    omegas = rng.normal(0.0, sigma, (max(args.rollouts, max(args.batch_sizes)), n_params))
    print(f"\n{title}")
    rows = _episodic_rows(make_epi, omegas, args)
    step_env = make_step()
    dim = step_env.action_space.shape[0]
    actions = rng.uniform(-scale, scale, (n_steps, dim)).astype(np.float32)
    n_episodes = max(1, args.episodes * N_STEPS // n_steps)

    def episodes() -> None:
        for _ in range(n_episodes):
            step_env.reset()
            for a in actions:
                step_env.step(a)

    t = median_seconds(episodes, args.repeats)
    rows.append((f"step env {type(step_env).__name__}.step", n_episodes * n_steps / t, "steps/s"))
    print_rows(rows)


#: The grasping tasks, by name -> object.
GRASP_TASKS: dict[str, str] = {"grasp_box": "box", "grasp_pestle": "pestle"}


def bench_grasping(name: str, args: Args) -> None:
    """Time one of :data:`GRASP_TASKS`: episodic grasps/s and step-view steps/s."""
    obj = GRASP_TASKS[name]
    g = _grasping
    n = max(10, args.rollouts // 10)
    rng = np.random.default_rng(args.seed)
    omegas = rng.normal(g.INITIAL_MEAN, g.EXPLORATION_SIGMA, (n, g.N_JOINTS))
    print(
        f"\ngrasping the {obj}: {g.N_CONTROL_STEPS} control steps "
        f"({g.N_PHYSICS_STEPS} MuJoCo steps) per grasp"
    )
    env = g.GraspEnv(obj)
    env.reset(seed=args.seed)

    def grasps() -> None:
        for w in omegas:
            env.step(w)

    t = median_seconds(grasps, args.repeats)
    rows: list[tuple[str, float, str]] = [("episodic step GraspEnv.step", n / t, "grasps/s")]
    env.close()
    step_env = g.GraspStepEnv(obj)
    actions = rng.uniform(-1.0, 1.0, (g.N_CONTROL_STEPS, g.N_JOINTS)).astype(np.float32)
    n_episodes = max(1, args.episodes // 4)

    def episodes() -> None:
        for _ in range(n_episodes):
            step_env.reset()
            for a in actions:
                step_env.step(a)

    t = median_seconds(episodes, args.repeats)
    rows.append(("step env GraspStepEnv.step", n_episodes * g.N_CONTROL_STEPS / t, "steps/s"))
    print_rows(rows)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(Args, argv)
    choices = ["five_link", *OTHER_TASKS, *GRASP_TASKS]
    unknown = sorted(set(args.tasks) - set(choices))
    if unknown:
        raise SystemExit(f"--tasks: unknown {unknown}; choose from {choices}")
    if "five_link" in args.tasks:
        bench_five_link(args)
    for name in OTHER_TASKS:
        if name in args.tasks:
            bench_other(name, args)
    for name in GRASP_TASKS:
        if name in args.tasks:
            bench_grasping(name, args)


def bench_five_link(args: Args) -> None:
    """The five-link reaching table."""
    rng = np.random.default_rng(args.seed)
    omegas = rng.normal(0.0, 1.0, (max(args.rollouts, max(args.batch_sizes)), N_PARAMS))

    print("five-link reaching: 100 control steps (200 MuJoCo steps) per rollout")
    print(f"median of {args.repeats} repeats\n")
    rows = _episodic_rows(FiveLinkReachEpisodicEnv, omegas, args)

    step_env = FiveLinkReachEnv()
    actions = rng.uniform(-1.0, 1.0, (N_STEPS, 5)).astype(np.float32)

    def episodes() -> None:
        for _ in range(args.episodes):
            step_env.reset()
            for a in actions:
                step_env.step(a)

    t = median_seconds(episodes, args.repeats)
    rows.append(("step env FiveLinkReachEnv.step", args.episodes * N_STEPS / t, "steps/s"))

    print_rows(rows)


if __name__ == "__main__":
    main()
