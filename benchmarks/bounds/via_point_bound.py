"""How well can *any* learner do on the via-point task with k noisy ratings?

Table 2 of the paper reports ARL at 995 ± 2.48 after 5 ratings and 999 ± 0.25 after
10 and 20 on one via point. Our task's programmed expert (``arl_envs.via_points``)
rates ``R(o) = 1000 - c ||o||`` (``o`` the offset from the via point, c = 100 per unit,
the slope of the paper's five-link reward) plus N(0, σ²) noise, σ = 20 (the paper's
noisy expert). This script gives the best case for a learner that already *knows* the
reward's form, slope and offset, so only the via point ``p`` (2-D) is unknown, and
whose k ratings surround ``p`` evenly (a design no learner can choose without knowing
``p``): the maximum-likelihood estimate p̂ from the k ratings, and the true reward
``1000 - c ||p̂ - p||`` of a policy that hits p̂ exactly.

Closed form (Cramér-Rao): each rating carries Fisher information (c/σ)² u uᵀ about p
(u the unit direction from p to the rated outcome), k evenly spread ratings
(c/σ)² (k/2) I₂, so an unbiased p̂ has per-coordinate std ≥ (σ/c)·sqrt(2/k), its
distance to p is Rayleigh and the expected loss is ``c·E||p̂ - p|| ≥ σ·sqrt(π/k)``,
independent of c: 15.9 for k = 5, 11.2 for k = 10, 7.9 for k = 20. The simulated MLE
attains it. The paper's 999 ± 0.25 after 10 ratings would need a loss 11× below the
bound, so its via-point task cannot have had this reward with σ = 20 noise (the paper
does not give that task's reward; a cost without a kink at the optimum, such as the
squared distance, allows far smaller losses).

Run: ``python -m benchmarks.bounds.via_point_bound [--trials 2000]``.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from scipy.optimize import least_squares

__all__ = ["cramer_rao_loss", "simulate"]


def cramer_rao_loss(k: int, noise_std: float = 20.0) -> float:
    """Expected reward loss σ·sqrt(π/k) of an efficient estimate from k ratings."""
    return noise_std * math.sqrt(math.pi / k)


def simulate(
    k: int,
    radius: float,
    trials: int,
    noise_std: float = 20.0,
    slope: float = 100.0,
    seed: int = 0,
) -> np.ndarray:
    """True rewards ``(trials,)`` reached by the ideal learner's MLE of the via point.

    Args:
        k: ratings per trial, at ``radius`` units around the via point, evenly spaced
            in angle (random rotation per trial).
        radius: distance (units) of the rated outcomes from the via point.
        trials: Monte-Carlo trials.
        noise_std: σ of the rating noise (rating units).
        slope: c, reward per unit of distance.
        seed: seed of the noise and rotations.
    """
    rng = np.random.default_rng(seed)
    out = np.empty(trials)
    for t in range(trials):
        angle = np.arange(k) * 2.0 * np.pi / k + rng.uniform(0.0, 2.0 * np.pi)
        o = radius * np.c_[np.cos(angle), np.sin(angle)]  # via point at the origin
        y = 1000.0 - slope * np.linalg.norm(o, axis=1) + rng.normal(0.0, noise_std, k)

        def residual(q: np.ndarray, o: np.ndarray = o, y: np.ndarray = y) -> np.ndarray:
            return 1000.0 - slope * np.linalg.norm(o - q, axis=1) - y

        # start from the best-rated outcome (what a learner has), not from p
        q = least_squares(residual, o[np.argmax(y)]).x
        out[t] = 1000.0 - slope * float(np.linalg.norm(q))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=2000)
    args = parser.parse_args(argv)
    print("k  radius  mean reward ± std   P(>= 995)   bound 1000 - σ·sqrt(π/k)")
    for k in (5, 10, 20):
        for radius in (0.3, 0.9):
            r = simulate(k, radius, args.trials, seed=k)
            print(
                f"{k:<3d}{radius:<8.1f}{r.mean():7.1f} ± {r.std(ddof=1):4.1f}"
                f"{np.mean(r >= 995.0):12.3f}{1000.0 - cramer_rao_loss(k):14.1f}"
            )


if __name__ == "__main__":
    main()
