"""ActiveRewardLearner + NoisyOracle on a synthetic 2-D reward, printing each query.

A Gaussian search distribution over ω ∈ R² is improved by episodic REPS; the outcome
of an episode is ω itself, and the hidden reward the programmed expert rates (with
N(0, 20²) noise, as in the paper) is R(o) = 1000 − 100‖o − g‖². The learner sees only
ratings it asks for; REPS trains on the GP's posterior mean μ(o).

Run: ``python examples/synthetic_2d.py [--acquisition epd|pi] [--iterations 15]``
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, PI, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.policy_search import GaussianPolicy, reps_weights

GOAL = np.array([1.5, -0.5])


def true_reward(outcome: np.ndarray) -> float:
    """R(o) = 1000 − 100‖o − g‖² (the expert's hidden reward)."""
    return 1000.0 - 100.0 * float(np.sum((outcome - GOAL) ** 2))


@dataclass
class Args:
    """Synthetic 2-D active reward learning."""

    acquisition: str = field(default="epd", metadata={"help": "epd or pi"})
    iterations: int = field(default=15, metadata={"help": "REPS iterations"})
    samples: int = field(default=25, metadata={"help": "episodes per iteration"})
    epsilon: float = field(default=0.5, metadata={"help": "REPS KL bound"})
    noise_std: float = field(default=20.0, metadata={"help": "the oracle's rating noise"})
    seed: int = field(default=0, metadata={"help": "seed"})


def main(args: Args) -> list[int]:
    rng = np.random.default_rng(args.seed)
    oracle = arl.NoisyOracle(lambda ep: true_reward(ep.outcome), args.noise_std, seed=args.seed)
    acq = EPD(kappa=0.02, epsilon=args.epsilon) if args.acquisition == "epd" else PI(threshold=1.1)
    learner = arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle, acquisition=acq)
    policy = GaussianPolicy(mean=np.zeros(2), cov=np.eye(2))
    update = REPSPolicyUpdate(args.epsilon)
    per_iteration = []
    for it in range(args.iterations):
        omegas = policy.sample(args.samples, rng)
        episodes = [arl.Episode(outcome=w, episode_id=f"it{it}-{i}") for i, w in enumerate(omegas)]
        queries = learner.update(episodes, policy_update=update)
        rewards = learner.rewards_for(episodes)
        policy.fit(omegas, reps_weights(rewards, args.epsilon).numpy())
        per_iteration.append(len(queries))
        chosen = (
            ", ".join(
                f"{q.episode_id} o=({q.outcome[0]:+.2f},{q.outcome[1]:+.2f}) R={q.rating:.0f}"
                for q in queries
            )
            or "-"
        )
        print(
            f"iter {it:2d}  true R(mean) {true_reward(policy.mean):7.1f}  "
            f"queries {len(queries)} (total {learner.total_queries:2d}): {chosen}"
        )
    return per_iteration


if __name__ == "__main__":
    main(parse_args(Args))
