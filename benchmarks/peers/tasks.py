"""The two peer-comparison tasks and the one PPO configuration every arm uses.

Plain Python only (no gymnasium, SB3 or arl_wrappers import): both
``run_imitation.py`` (in ``benchmarks/peers/.venv``: imitation 1.0.1, SB3 2.2.1,
gymnasium 0.29.1) and ``run_ours.py`` (the main environment: SB3 2.9, gymnasium 1.4)
read their PPO hyper-parameters, step budget and evaluation protocol from here, so the
arms cannot drift apart.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "EVAL_EPISODES",
    "EVAL_SEED_OFFSET",
    "SAC_STEPS",
    "STEP_BUDGETS",
    "STEP_PRIORS",
    "TASKS",
    "Task",
    "versions",
    "write_row",
]

#: deterministic-policy episodes of the final true-return evaluation
EVAL_EPISODES = 20
#: the evaluation env is reset with seed ``seed + EVAL_SEED_OFFSET``
EVAL_SEED_OFFSET = 1000
#: the rating budgets (``max_queries``) of the step-model arms, (task, arm) → ratings:
#: issue 14's bounds (user features: ≤ 30 on Pendulum, ≤ 20 on Reacher; the default
#: flat features ≤ 100; SAC as the user-feature PPO arm)
STEP_BUDGETS = {
    ("pendulum", "step-user"): 30,
    ("pendulum", "step-flat"): 100,
    ("pendulum", "sac-step-user"): 30,
    ("reacher", "step-user"): 20,
    ("reacher", "step-cmp"): 100,
}
#: step arms whose StepRewardModel fits with the library's log-normal hyper-priors
#: (``arl_wrappers.experiments.paper.GP_PRIORS``, MAP instead of ML-II): Reacher's
#: ``step-user``, where with ML-II seed 0 stopped after 4 ratings with lengthscales
#: collapsed to 0.02 (true return −34.5; row ``step-user-ml`` in RESULTS.md)
STEP_PRIORS = {("reacher", "step-user"), ("reacher", "step-cmp")}
#: environment steps of the SAC arms (SB3's default SAC; issue 14: ≤ 20k)
SAC_STEPS = 20_000


@dataclass(frozen=True)
class Task:
    """One task of the comparison.

    Attributes:
        name: short name used in file names and tables.
        env_ours: Gymnasium id in our environment (gymnasium 1.4).
        env_imitation: Gymnasium id in imitation's environment (gymnasium 0.29).
        total_timesteps: PPO environment steps of every trained arm (a multiple of the
            rollout size ``n_envs * ppo["n_steps"]``).
        n_envs: sub-envs of the DummyVecEnv.
        episode_length: T of the task's time limit.
        ppo: keyword arguments of ``stable_baselines3.PPO`` (besides policy/env/seed).
        fragment_length: imitation's fragment length (steps per compared fragment).
        noise_std: std of our ``NoisyOracle``'s Gaussian rating noise (return units).
        time_aware: every arm's observation gets the normalised time t/T appended
            (gymnasium's ``TimeAwareObservation(normalize_time=True)``; the same
            feature computed by hand in gymnasium 0.29, which lacks the option).
        reward: how our callback spreads μ(o) over the episode: ``"sparse"`` (at its
            last step) or ``"uniform"`` (μ(o)/T at each step).
    """

    name: str
    env_ours: str
    env_imitation: str
    total_timesteps: int
    n_envs: int
    episode_length: int
    ppo: dict[str, Any] = field(default_factory=dict)
    fragment_length: int = 50
    noise_std: float = 1.0
    time_aware: bool = False
    reward: str = "uniform"

    @property
    def rollout_steps(self) -> int:
        """Environment steps per PPO rollout (all sub-envs)."""
        return self.n_envs * int(self.ppo.get("n_steps", 2048))

    @property
    def n_rollouts(self) -> int:
        """PPO rollouts (= policy updates) in the step budget."""
        return self.total_timesteps // self.rollout_steps


TASKS: dict[str, Task] = {
    # RL-Zoo's PPO settings for Pendulum-v1 (its 1e5-step budget reaches about -200).
    "pendulum": Task(
        name="pendulum",
        env_ours="Pendulum-v1",
        env_imitation="Pendulum-v1",
        total_timesteps=24 * 4096,  # 98,304
        n_envs=4,
        episode_length=200,
        ppo={
            "n_steps": 1024,
            "batch_size": 64,
            "gamma": 0.9,
            "gae_lambda": 0.95,
            "n_epochs": 10,
            "learning_rate": 1e-3,
            "clip_range": 0.2,
            "ent_coef": 0.0,
            "use_sde": True,
            "sde_sample_freq": 4,
        },
        fragment_length=100,  # half an episode (imitation's Pendulum tutorial uses 100)
        noise_std=20.0,  # Pendulum returns span about -1600..-100
        time_aware=False,
        reward="uniform",  # γ = 0.9 would hide a terminal reward 200 steps away
    ),
    # examples/sb3_ppo_reacher.py's PPO settings (SB3 defaults otherwise).
    "reacher": Task(
        name="reacher",
        env_ours="Reacher-v5",
        env_imitation="Reacher-v4",
        total_timesteps=72 * 2048,  # 147,456
        n_envs=4,
        episode_length=50,
        ppo={
            "n_steps": 512,
            "batch_size": 128,
            "gamma": 0.99,
            "gae_lambda": 0.95,
            "n_epochs": 10,
            "learning_rate": 3e-4,
            "policy_kwargs": {"log_std_init": -1.0},
        },
        fragment_length=25,  # half an episode
        noise_std=1.0,  # Reacher returns span about -60..-4
        # examples/sb3_ppo_reacher.py: a terminal outcome reward, V sees the time left
        time_aware=True,
        reward="sparse",
    ),
}


def versions(**packages: str) -> dict[str, str]:
    """``packages`` (name -> version) plus the Python version, for a run's row."""
    return {**packages, "python": platform.python_version()}


def write_row(row: dict[str, Any], out: str | Path, name: str) -> Path:
    """Write one run's row as JSON to ``out/name`` (creating ``out``); return the path."""
    path = Path(out) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=1))
    return path
