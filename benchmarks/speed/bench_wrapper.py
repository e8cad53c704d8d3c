"""Overhead of OutcomeWrapper + ActiveRewardCallback on SB3 PPO (Reacher-v5).

Run: ``python -m benchmarks.speed.bench_wrapper`` (from the repository root).
Goal: ≤ 5 % fewer environment steps per second than plain PPO.

Both arms run the same PPO (same seed, rollout size, epochs and minibatches, so the
same gradient work) for the same number of steps, in pairs within one process, the
order alternating between pairs; each ratio is the median of the per-pair ratios.
Times are CPU seconds of this process (``time.process_time``; torch on one thread),
which a shared machine's load disturbs far less than wall time; the wall-time ratio
is printed too. The oracle costs nothing (a :class:`~arl_wrappers.NoisyOracle` on the
episode's recorded return), so no rating time needs subtracting. Reported:

- ``end to end``: steps per CPU-second with wrapper + callback over plain PPO,
  everything included — also the learner's EPD scoring and GP refits, which depend
  on how many ratings EPD asks for (most in the first iterations: a short run like
  this one is the expensive phase);
- ``plumbing``: the same with the learner's time (the callback's ``learner.update``
  calls) subtracted — recording outcomes, shipping records through infos, relabelling
  the buffer, the value bootstrap, recomputing GAE;
- where the plumbing time goes: the callback's hooks (learner excluded) and the
  wrapper's per-step cost from an interleaved env-only loop.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import arl_wrappers as arl
from arl_wrappers.args import parse_args
from arl_wrappers.outcomes import Concat, info_mean, info_sum

#: the outcome of examples/sb3_ppo_reacher.py
OUTCOME = Concat(info_mean("reward_dist"), info_sum("reward_ctrl"))


@dataclass
class Args:
    """Steps/s of SB3 PPO on Reacher-v5 with and without OutcomeWrapper + callback."""

    timesteps: int = 16_384
    """environment steps per run (8 rollouts of 4 x 512)"""
    n_envs: int = 4
    """sub-envs of the DummyVecEnv"""
    n_steps: int = 512
    """steps per sub-env per rollout"""
    n_epochs: int = 10
    """PPO epochs per rollout (the gradient work, identical in both arms)"""
    repeats: int = 5
    """pairs of runs (plain, with arl), the order alternating"""
    torch_threads: int = 1
    """torch threads (1: CPU time is then a fair measure of work)"""
    seed: int = 0
    """seed of both arms"""


class TimedCallback(arl.ActiveRewardCallback):
    """ActiveRewardCallback that accumulates the CPU time of its hooks and its learner."""

    hook_cpu = 0.0
    learner_cpu = 0.0

    def _on_step(self) -> bool:
        t0 = time.process_time()
        out = super()._on_step()
        self.hook_cpu += time.process_time() - t0
        return out

    def _on_rollout_end(self) -> None:
        t0 = time.process_time()
        super()._on_rollout_end()
        self.hook_cpu += time.process_time() - t0

    def _update(self, episodes: list[arl.Episode]) -> None:
        t0 = time.process_time()
        super()._update(episodes)
        self.learner_cpu += time.process_time() - t0


def run(args: Args, with_arl: bool) -> dict[str, float]:
    """One training run: wall and CPU seconds, and the callback's CPU split."""
    kwargs = {}
    if with_arl:
        kwargs = {"wrapper_class": arl.OutcomeWrapper, "wrapper_kwargs": {"outcome_fn": OUTCOME}}
    venv = make_vec_env("Reacher-v5", n_envs=args.n_envs, seed=args.seed, **kwargs)
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, n_epochs=args.n_epochs, seed=args.seed)
    callback = None
    if with_arl:
        oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=args.seed)
        learner = arl.ActiveRewardLearner(arl.GPRewardModel(2, seed=args.seed), oracle)
        callback = TimedCallback(learner)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    model.learn(args.timesteps, callback=callback)
    out = {"wall": time.perf_counter() - wall0, "cpu": time.process_time() - cpu0}
    venv.close()
    out["learner"] = callback.learner_cpu if callback else 0.0
    out["hooks"] = callback.hook_cpu - callback.learner_cpu if callback else 0.0
    return out


def env_only(args: Args, steps: int = 4000, pairs: int = 5) -> float:
    """Median extra CPU seconds per vector step that OutcomeWrapper adds (random actions)."""
    envs = {
        False: make_vec_env("Reacher-v5", n_envs=args.n_envs, seed=args.seed),
        True: make_vec_env(
            "Reacher-v5",
            n_envs=args.n_envs,
            seed=args.seed,
            wrapper_class=arl.OutcomeWrapper,
            wrapper_kwargs={"outcome_fn": OUTCOME},
        ),
    }
    rng = np.random.default_rng(args.seed)
    actions = rng.uniform(-1, 1, size=(steps, args.n_envs, 2)).astype(np.float32)
    extra = []
    for p in range(pairs):
        seconds = {}
        for wrapped in (False, True) if p % 2 == 0 else (True, False):
            venv = envs[wrapped]
            venv.reset()
            t0 = time.process_time()
            for a in actions:
                venv.step(a)
            seconds[wrapped] = time.process_time() - t0
        extra.append((seconds[True] - seconds[False]) / steps)
    for venv in envs.values():
        venv.close()
    return statistics.median(extra)


def main(args: Args) -> dict[str, float]:
    torch.set_num_threads(args.torch_threads)
    warm = Args(timesteps=args.n_envs * args.n_steps, n_envs=args.n_envs, n_steps=args.n_steps)
    run(warm, False), run(warm, True)  # imports, first-call costs
    cpu, cpu_plumbing, wall, hooks, plain_rate = [], [], [], [], []
    for r in range(args.repeats):
        order = (False, True) if r % 2 == 0 else (True, False)
        res = {with_arl: run(args, with_arl) for with_arl in order}
        plain, arl_ = res[False], res[True]
        plain_rate.append(args.timesteps / plain["cpu"])
        cpu.append(plain["cpu"] / arl_["cpu"])
        cpu_plumbing.append(plain["cpu"] / (arl_["cpu"] - arl_["learner"]))
        wall.append(plain["wall"] / arl_["wall"])
        hooks.append(arl_["hooks"] / plain["cpu"])
        print(
            f"pair {r}: plain {args.timesteps / plain['cpu']:7.1f} steps/CPU-s   with arl "
            f"{args.timesteps / arl_['cpu']:7.1f}   ratio {cpu[-1]:.3f} (wall {wall[-1]:.3f})   "
            f"arl CPU s: learner {arl_['learner']:5.2f}, hooks {arl_['hooks']:5.2f}, "
            f"total {arl_['cpu']:5.1f}"
        )
    per_step = env_only(args)
    plain_cpu = args.timesteps / statistics.median(plain_rate)
    out = {
        "plain_steps_per_cpu_s": statistics.median(plain_rate),
        "ratio_end_to_end": statistics.median(cpu),
        "ratio_plumbing": statistics.median(cpu_plumbing),
        "ratio_wall": statistics.median(wall),
        "hooks_share": statistics.median(hooks),
        "wrapper_share": per_step * args.timesteps / args.n_envs / plain_cpu,
    }
    loss = {k: 100 * (1 - out[k]) for k in ("ratio_end_to_end", "ratio_plumbing", "ratio_wall")}
    print(
        f"plain PPO: {out['plain_steps_per_cpu_s']:.1f} steps per CPU-second (median)\n"
        f"ratio with/without, median of {args.repeats} pairs (goal: loss <= 5 %):\n"
        f"  end to end (EPD + GP refits included): {out['ratio_end_to_end']:.3f}"
        f"  -> loss {loss['ratio_end_to_end']:.1f} %  (wall-time ratio "
        f"{out['ratio_wall']:.3f})\n"
        f"  plumbing (learner.update subtracted):   {out['ratio_plumbing']:.3f}"
        f"  -> loss {loss['ratio_plumbing']:.1f} %\n"
        f"  of which callback hooks {100 * out['hooks_share']:.2f} % and OutcomeWrapper "
        f"{per_step * 1e6:.0f} µs per vector step ({100 * out['wrapper_share']:.2f} %)"
    )
    return out


if __name__ == "__main__":
    main(parse_args(Args))
