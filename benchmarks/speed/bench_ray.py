"""Rollout throughput: Ray workers (``ray_collector``) beside TorchRL's MultiSyncCollector.

Run: ``python -m benchmarks.speed.bench_ray`` (from the repository root; needs the
``ray`` extra). ``--env HalfCheetah-v5 --horizon 1000`` for a MuJoCo env.

Every arm collects batches of the same ``frames_per_batch`` frames from envs that
carry the outcome-only :class:`~arl_wrappers.torchrl.ActiveRewardTransform` (built by
the same :class:`~arl_wrappers.torchrl_ray.OutcomeEnvFactory`), with the same
deterministic 64-64 tanh MLP policy in every worker. Arms: an in-process ``Collector``
(reference), ``MultiSyncCollector`` with 1 and 2 worker processes, and
``ray_collector`` (``RayCollector``, sync) with 1 and 2 Ray workers on a local Ray
instance; ``bare`` is the in-process ``Collector`` on the env without the transform
(what the transform costs). All collectors are built and warmed up (``warmup`` batches
each, discarded) first; then ``repeats`` rounds time one batch of every arm each, the
arms' order rotating from round to round, so that a shared machine's changing load
falls on all arms alike. A batch's time is wall clock from asking for it to holding
it in the trainer; the table gives the medians of frames/s and episodes/s (episodes
ending in the batch) and the batch time's spread. Idle workers of the other arms
wait on a pipe or a Ray call and use no CPU.
"""

from __future__ import annotations

import functools
import os
import statistics
import subprocess
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch: the workers inherit it

import torch  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.collectors import Collector, MultiSyncCollector  # noqa: E402
from torchrl.envs import GymEnv  # noqa: E402
from torchrl.weight_update import SharedMemWeightSyncScheme  # noqa: E402

from arl_wrappers.args import parse_args  # noqa: E402
from arl_wrappers.outcomes import Concat, FinalObservation, ObservationStatistic  # noqa: E402
from arl_wrappers.torchrl_ray import OutcomeEnvFactory, ray_collector  # noqa: E402

#: a trajectory outcome (the transform keeps every observation): final obs[0:2], mean obs[2]
OUTCOME = Concat(FinalObservation(index=[0, 1]), ObservationStatistic(index=[2], statistic="mean"))


@dataclass
class Args:
    """Episodes/s and frames/s of Ray workers vs MultiSyncCollector (outcome-only envs)."""

    env: str = "Pendulum-v1"
    """Gymnasium env id"""
    horizon: int = 200
    """episode length (the env's time limit)"""
    frames_per_batch: int = 4000
    """frames per batch, all workers together (a multiple of 2 × horizon: whole episodes)"""
    warmup: int = 2
    """batches discarded per arm before timing"""
    repeats: int = 7
    """timed batches per arm (the table shows medians)"""
    num_cpus: int = 2
    """logical CPUs of the local Ray instance (at least the Ray arms' workers together)"""
    arms: str = "bare,collector,msync-1,msync-2,ray-1,ray-2"
    """comma-separated arms ("bare": the in-process Collector without the transform)"""
    seed: int = 0
    """seed of the envs and the policy"""


def make_policy(factory: OutcomeEnvFactory, seed: int) -> TensorDictModule:
    """A deterministic 64-64 tanh MLP, action = tanh(MLP(observation)) ``(n_act,)`` in [-1, 1]
    (inside the action bounds of Pendulum and the MuJoCo locomotion envs)."""
    env = factory()
    n_obs = env.observation_spec["observation"].shape[-1]
    n_act = env.action_spec_unbatched.shape[-1]
    env.close()
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Linear(n_obs, 64),
        nn.Tanh(),
        nn.Linear(64, 64),
        nn.Tanh(),
        nn.Linear(64, n_act),
        nn.Tanh(),
    )
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def build(arm: str, factory: OutcomeEnvFactory, policy: TensorDictModule, args: Args) -> Any:
    """The collector of one arm (endless; shut down by the caller)."""
    common = {
        "frames_per_batch": args.frames_per_batch,
        "total_frames": -1,
        "auto_register_policy_transforms": False,
    }
    kind, _, n = arm.partition("-")
    if kind == "bare":
        return Collector(factory.env_maker, policy, **common)
    if kind == "collector":
        return Collector(factory, policy, **common)
    if kind == "msync":
        # TorchRL's default scheme is shut down only in its __del__, which hangs when it
        # first runs at interpreter exit (it starts a queue thread): pass one, and shut
        # it down after the collector (main)
        scheme = SharedMemWeightSyncScheme()
        makers = [  # worker i's env seeded with seed + i, as ray_collector does
            OutcomeEnvFactory(factory.env_maker, factory.outcome_fn, seed=args.seed + i)
            for i in range(int(n))
        ]
        collector = MultiSyncCollector(
            makers, policy, weight_sync_schemes={"policy": scheme}, **common
        )
        collector.bench_schemes = [scheme]
        return collector
    if kind == "ray":
        return ray_collector(
            factory.env_maker,
            factory.outcome_fn,
            frames_per_batch=args.frames_per_batch,
            num_workers=int(n),
            policy=policy,
            seed=args.seed,
            collector_kwargs={"auto_register_policy_transforms": False},
        )
    raise SystemExit(f"--arms: unknown arm {arm!r}")


def uptime() -> str:
    """The load line of ``uptime``."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:  # pragma: no cover
        return f"load average {os.getloadavg()}"


def main(args: Args) -> dict[str, dict[str, float]]:
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    env_maker: Callable[[], GymEnv] = functools.partial(
        GymEnv, args.env, max_episode_steps=args.horizon
    )
    factory = OutcomeEnvFactory(env_maker, OUTCOME, seed=args.seed)
    policy = make_policy(factory, args.seed)
    print(
        f"{args.env}, horizon {args.horizon}, {args.frames_per_batch} frames per batch, "
        f"{args.warmup} warm-up + {args.repeats} timed batches per arm, interleaved"
    )
    print(f"before: {uptime()}")
    ray = None
    ray_workers = sum(int(a.partition("-")[2]) for a in arms if a.startswith("ray"))
    if ray_workers:
        import ray

        # logical CPUs: every arm's workers exist at once (idle between their batches)
        ray.init(
            num_cpus=max(args.num_cpus, ray_workers), include_dashboard=False, log_to_driver=False
        )
    collectors: dict[str, Any] = {}
    iterators: dict[str, Iterator[Any]] = {}
    setup: dict[str, float] = {}
    timed: dict[str, list[tuple[float, int, int]]] = {arm: [] for arm in arms}
    try:
        for arm in arms:
            t0 = time.perf_counter()
            collectors[arm] = build(arm, factory, policy, args)
            iterators[arm] = iter(collectors[arm])
            for _ in range(args.warmup):
                next(iterators[arm])
            setup[arm] = time.perf_counter() - t0
        for r in range(args.repeats):  # one batch per arm per round, the order rotating
            for arm in arms[r % len(arms) :] + arms[: r % len(arms)]:
                t0 = time.perf_counter()
                batch = next(iterators[arm])
                seconds = time.perf_counter() - t0
                timed[arm].append((seconds, batch.numel(), int(batch["next", "done"].sum())))
    finally:
        for collector in collectors.values():
            collector.shutdown()
            for scheme in getattr(collector, "bench_schemes", ()):
                scheme.shutdown()
        if ray is not None:
            ray.shutdown()
    print(f"after:  {uptime()}")
    results: dict[str, dict[str, float]] = {}
    for arm in arms:
        seconds = [t for t, _, _ in timed[arm]]
        results[arm] = {
            "frames_per_s": statistics.median(f / t for t, f, _ in timed[arm]),
            "episodes_per_s": statistics.median(e / t for t, _, e in timed[arm]),
            "batch_s": statistics.median(seconds),
            "batch_s_min": min(seconds),
            "batch_s_max": max(seconds),
            "setup_s": setup[arm],
        }
    print(
        "\n| arm | workers | frames/s | episodes/s | batch time (s), median [min, max] | "
        "start-up + warm-up (s) |"
    )
    print("|---|---|---|---|---|---|")
    names = {
        "bare": "Collector (in-process), no transform",
        "collector": "Collector (in-process)",
        "msync": "MultiSyncCollector",
        "ray": "ray_collector (RayCollector)",
    }
    for arm, r in results.items():
        kind, _, n = arm.partition("-")
        print(
            f"| {names[kind]} | {n or 0} | {r['frames_per_s']:.0f} | "
            f"{r['episodes_per_s']:.2f} | {r['batch_s']:.3f} [{r['batch_s_min']:.3f}, "
            f"{r['batch_s_max']:.3f}] | {r['setup_s']:.1f} |"
        )
    return results


if __name__ == "__main__":
    main(parse_args(Args))
