"""Does REPS keep exploring when the optimum is far? M-step variants on quadratic bandits.

Not a test. Run ``python benchmarks/reps_exploration.py [--seeds 10 --problems ...]``.

Each problem is a one-step bandit with reward ``-(omega - omega*)^T Q (omega - omega*)``,
the agent :class:`~arl_wrappers.policy_search.REPS` with ``epsilon = 0.5``, 50 samples
per iteration and the initial search distribution ``N(0, I)`` (full covariance) unless
the problem says otherwise; ``omega*`` lies ``dist`` initial standard deviations away in
a random direction (per seed). The number reported is the final distance
``||mean - omega*||`` after the problem's episode budget, median and maximum over the
seeds, and the fraction of seeds within 0.3. Problems: ``Kd-far`` (K dimensions,
optimum 4.6 away), ``8d-farther`` (9.2 away), ``rot8d-far`` (``Q`` randomly rotated,
eigenvalues 1..100), ``-N20`` (20 samples per iteration), ``-eps1`` (``epsilon = 1``),
``-diag`` (diagonal covariance, as in the paper's runs), ``Kd-near`` (0.5 away), ``-1k``
/ ``-2k`` (1,000 / 2,000 episodes), ``-N200`` (200 samples per iteration, 30
iterations). The mechanisms (all options of ``REPS``):

- ``ml``: plain weighted ML (``m_step="ml"``, the paper's update, the old default);
- ``trust_region``: the joint KL bound ``epsilon`` on the fitted Gaussian;
- ``adaptive``: ``m_step="adaptive"`` with ``cov_epsilon=0.1``, the new default (the
  covariance bound only while the mean keeps moving or ``n_eff < 2 d``);
  ``adaptive-0.2``: with ``cov_epsilon=0.2``;
- ``dec-X``: ``m_step="decoupled"`` with ``cov_epsilon=X`` (the ML mean, the covariance
  step bounded to ``X`` nats at every iteration);
- ``dec-0.1-m0.5``: the same with the mean step bounded too (``mean_epsilon=0.5``);
- ``ent-X``: ML with the entropy bound ``entropy_rate=X`` (MORE-style, per dimension);
- ``floor-0.1``: ML with ``min_std=0.1`` (a variance floor).

Measured (10 seeds, ``python benchmarks/reps_exploration.py``; final distance, median /
max over the seeds; 0.000 means below 5e-4):

==============  ===========  ============  ===========  ===========  ===========  ===========
problem         ml (old)     trust_region  adaptive     dec-0.1      ent-0.05     floor-0.1
==============  ===========  ============  ===========  ===========  ===========  ===========
2d-far          0.000/0.398  0.000/0.006   0.001/0.002  0.002/0.004  0.039/0.095  0.014/0.034
8d-far          0.969/1.384  0.000/0.024   0.000/0.000  0.000/0.001  0.012/0.019  0.045/0.067
8d-farther      4.396/5.228  0.146/1.345   0.000/0.005  0.001/0.005  0.019/1.636  0.045/0.067
20d-far         2.434/2.667  0.103/0.328   0.003/0.004  0.003/0.004  2.025/2.554  0.124/0.165
rot8d-far       1.177/2.419  0.001/0.094   0.000/0.000  0.001/0.001  0.015/0.033  0.150/0.481
8d-far-N20      2.112/3.352  0.164/0.476   0.000/0.000  0.000/0.000  0.895/2.643  0.073/0.142
8d-far-eps1     1.260/2.153  0.004/0.229   0.000/0.000  0.000/0.000  0.013/0.021  0.055/0.073
8d-far-diag     0.000/0.000  0.000/0.000   0.000/0.000  0.000/0.000  0.009/0.015  0.045/0.068
8d-near         0.004/0.050  0.000/0.000   0.000/0.000  0.000/0.001  0.012/0.019  0.045/0.067
8d-near-1k      0.013/0.062  0.019/0.039   0.018/0.044  0.085/0.128  0.225/0.292  0.047/0.063
20d-near-2k     0.470/0.770  0.131/0.213   0.353/0.466  0.353/0.466  1.412/1.785  0.121/0.165
10d-near-N200   0.000/0.000  0.001/0.001   0.001/0.002  0.020/0.026  0.069/0.094  0.029/0.036
==============  ===========  ============  ===========  ===========  ===========  ===========

The bound's size (same runs):

==============  ============  ===========  ===========  ===========  ============  ===========
problem         adaptive-0.2  dec-0.05     dec-0.2      dec-0.3      dec-0.1-m0.5  ent-0.1
==============  ============  ===========  ===========  ===========  ============  ===========
2d-far          0.001/0.179   0.006/0.013  0.001/0.179  0.001/0.398  0.002/0.004   0.017/0.039
8d-far          0.000/0.000   0.003/0.005  0.000/0.000  0.000/0.145  0.000/0.001   0.000/0.333
8d-farther      0.541/2.393   0.004/0.006  0.493/2.393  1.611/3.554  0.001/0.156   3.105/4.272
20d-far         0.000/0.000   0.017/0.022  0.000/0.000  0.000/0.002  0.003/0.004   2.043/2.435
rot8d-far       0.000/0.208   0.006/0.007  0.000/0.000  0.014/0.544  0.001/0.001   0.000/0.592
8d-far-N20      0.000/0.001   0.000/0.000  0.000/0.001  0.013/0.157  0.000/0.000   1.023/2.705
8d-far-eps1     0.000/0.000   0.002/0.003  0.000/0.000  0.000/0.000  0.000/0.000   0.000/0.315
8d-near-1k      0.015/0.031   0.136/0.208  0.042/0.065  0.026/0.039  0.085/0.128   0.093/0.116
20d-near-2k     0.221/0.320   0.502/0.628  0.221/0.320  0.155/0.254  0.353/0.464   0.649/0.984
10d-near-N200   0.001/0.001   0.045/0.056  0.006/0.008  0.003/0.004  0.020/0.026   0.017/0.023
==============  ============  ===========  ===========  ===========  ============  ===========

Reading: plain ML stalls 1-4 away on every far problem in 8 or more dimensions with a
full covariance (the diagonal covariance of the paper's runs does not stall here). The
entropy bound fails where the ML covariance is rank-poor (20-D, N = 20: scaling a
collapsed covariance up does not restore the lost directions); the floor caps the
precision at about ``min_std``; a fixed covariance bound reaches far optima only while it
is small (0.1: every problem; 0.2 and up: fails at 9.2 stds), and then costs precision
near the start (8d-near-1k 0.085 vs 0.013, 10d-near-N200 0.020 vs 3e-4). ``adaptive``
(bound 0.1 only while the evolution path says the mean is moving, or ``n_eff < 2 d``)
reaches every far optimum like ``dec-0.1`` and keeps most of ML's speed near the start:
the default. Its path constants were checked at ``c`` 0.2-0.5, threshold 1-1.5 and noise
gate 1.5-3 d (all far problems pass); a threshold of 2 fails 8d-farther (max 1.27).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from arl_wrappers.args import parse_args
from arl_wrappers.policy_search import REPS, GaussianPolicy


class _Space:
    """A minimal Box stand-in: ``shape`` plus ``low == high`` for the observation."""

    def __init__(self, shape: tuple[int, ...], low: float = -np.inf, high: float = np.inf):
        self.shape = shape
        self.low = np.full(shape, low)
        self.high = np.full(shape, high)


class QuadraticBandit:
    """Reward ``-(omega - goal)^T Q (omega - goal)``; no context; ``rollout_batch``."""

    def __init__(self, goal: np.ndarray, Q: np.ndarray | None = None) -> None:
        self.goal = np.asarray(goal, dtype=np.float64)
        d = self.goal.shape[0]
        self.Q = np.eye(d) if Q is None else Q
        self.action_space = _Space((d,))
        self.observation_space = _Space((1,), 0.0, 0.0)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        return np.zeros(1), {}

    def _rewards(self, omegas: np.ndarray) -> np.ndarray:
        e = np.asarray(omegas, dtype=np.float64) - self.goal
        return -np.einsum("ni,ij,nj->n", e, self.Q, e)

    def step(self, omega: Any) -> tuple[Any, float, bool, bool, dict]:
        return np.zeros(1), float(self._rewards(np.atleast_2d(omega))[0]), True, False, {}

    def rollout_batch(self, omegas: Any) -> dict[str, np.ndarray]:
        return {"rewards": self._rewards(omegas)}


@dataclass(frozen=True)
class Problem:
    """One benchmark problem."""

    d: int
    dist: float
    episodes: int
    condition: float = 1.0  # eigenvalue ratio of Q (rotated randomly when > 1)
    n_samples: int = 50
    epsilon: float = 0.5
    diagonal: bool = False

    def make(self, seed: int) -> QuadraticBandit:
        rng = np.random.default_rng(1000 + seed)
        u = rng.standard_normal(self.d)
        goal = self.dist * u / np.linalg.norm(u)
        Q = None
        if self.condition != 1.0:
            R, _ = np.linalg.qr(rng.standard_normal((self.d, self.d)))
            Q = R @ np.diag(np.logspace(0.0, np.log10(self.condition), self.d)) @ R.T
            Q = Q / np.mean(np.diag(Q))
        return QuadraticBandit(goal, Q)


PROBLEMS: dict[str, Problem] = {
    "2d-far": Problem(2, 4.6, 1000),
    "8d-far": Problem(8, 4.6, 4000),
    "8d-farther": Problem(8, 9.2, 4000),
    "20d-far": Problem(20, 4.6, 10000),
    "rot8d-far": Problem(8, 4.6, 4000, condition=100.0),
    "8d-far-N20": Problem(8, 4.6, 4000, n_samples=20),
    "8d-far-eps1": Problem(8, 4.6, 4000, epsilon=1.0),
    "8d-far-diag": Problem(8, 4.6, 4000, diagonal=True),
    "8d-near": Problem(8, 0.5, 4000),
    "8d-near-1k": Problem(8, 0.5, 1000),
    "20d-near-2k": Problem(20, 0.5, 2000),
    "10d-near-N200": Problem(10, 0.5, 6000, n_samples=200),
}

MECHANISMS: dict[str, dict[str, Any]] = {
    "ml": {"m_step": "ml"},
    "trust_region": {"m_step": "trust_region"},
    "adaptive": {"m_step": "adaptive", "cov_epsilon": 0.1},
    "adaptive-0.2": {"m_step": "adaptive", "cov_epsilon": 0.2},
    "dec-0.05": {"m_step": "decoupled", "cov_epsilon": 0.05},
    "dec-0.1": {"m_step": "decoupled", "cov_epsilon": 0.1},
    "dec-0.2": {"m_step": "decoupled", "cov_epsilon": 0.2},
    "dec-0.3": {"m_step": "decoupled", "cov_epsilon": 0.3},
    "dec-0.1-m0.5": {"m_step": "decoupled", "cov_epsilon": 0.1, "mean_epsilon": 0.5},
    "ent-0.05": {"m_step": "ml", "entropy_rate": 0.05},
    "ent-0.1": {"m_step": "ml", "entropy_rate": 0.1},
    "floor-0.1": {"m_step": "ml", "min_std": 0.1},
}


def final_distance(problem: Problem, options: dict[str, Any], seed: int) -> float:
    """``||mean - omega*||`` after ``problem.episodes`` episodes of REPS with ``options``."""
    env = problem.make(seed)
    policy = GaussianPolicy(np.zeros(problem.d), np.eye(problem.d), diagonal=problem.diagonal)
    agent = REPS(
        env,
        epsilon=problem.epsilon,
        n_samples=problem.n_samples,
        policy=policy,
        seed=seed,
        **options,
    )
    agent.learn(problem.episodes)
    return float(np.linalg.norm(agent.predict() - env.goal))


@dataclass
class Args:
    """REPS M-step variants on quadratic bandits with far and near optima."""

    seeds: int = 10
    """seeds per problem and mechanism"""
    problems: str = ",".join(PROBLEMS)
    """comma-separated problem names"""
    mechanisms: str = ",".join(MECHANISMS)
    """comma-separated mechanism names"""
    within: float = 0.3
    """distance counted as a success"""


def main() -> None:
    args = parse_args(Args)
    mechs = [m.strip() for m in args.mechanisms.split(",") if m.strip()]
    probs = [p.strip() for p in args.problems.split(",") if p.strip()]
    for name in mechs + probs:
        if name not in MECHANISMS and name not in PROBLEMS:
            raise SystemExit(
                f"unknown name {name!r}; problems: {sorted(PROBLEMS)}, "
                f"mechanisms: {sorted(MECHANISMS)}"
            )
    print(
        f"final ||mean - omega*||: median / max over {args.seeds} seeds (fraction <= {args.within})"
    )
    header = f"{'problem':<13}" + "".join(f"{m:>22}" for m in mechs)
    print(header)
    for p in probs:
        cells = []
        for m in mechs:
            dists = np.array(
                [final_distance(PROBLEMS[p], MECHANISMS[m], s) for s in range(args.seeds)]
            )
            cells.append(
                f"{np.median(dists):.3f}/{dists.max():.3f} ({np.mean(dists <= args.within):.1f})"
            )
        print(f"{p:<13}" + "".join(f"{c:>22}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
