"""Slow reference implementations, for tests and benchmarks only (not part of the library).

- :func:`scipy_reps_weights`: one episodic REPS dual per call, solved with SciPy
  (``brentq`` on the dual's gradient g'(η) = ε − KL(w_η‖u), in log η).
- :func:`naive_epd`: EPD by building a new GP per candidate and fantasy
  (``GPRewardModel.condition``, hyper-parameters fixed) and solving each REPS dual
  with SciPy — the loop that :class:`arl_wrappers.acquisition.EPD` batches.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from scipy import optimize, special

from arl_wrappers.reward_model import GPRewardModel

__all__ = ["naive_epd", "scipy_reps_weights", "sigma_offsets"]

Offsets = Callable[[float, float, float], list[float]]


def scipy_reps_weights(rewards: np.ndarray, epsilon: float) -> np.ndarray:
    """REPS weights of one reward vector ``(N,)`` → ``(N,)`` (SciPy root of the dual gradient)."""
    r = np.asarray(rewards, dtype=np.float64)
    r = r - r.max()
    n = len(r)
    span = float(np.ptp(r))
    if span == 0:
        return np.full(n, 1.0 / n)

    def kl(log_eta: float) -> float:
        w = special.softmax(r / math.exp(log_eta))
        return float(np.sum(special.xlogy(w, w * n)))

    lo, hi = math.log(span * 1e-8), math.log(span * 1e8)
    if kl(lo) < epsilon:  # the bound is never active: the greedy limit
        log_eta = lo
    else:
        log_eta = optimize.brentq(lambda le: kl(le) - epsilon, lo, hi, xtol=1e-14, rtol=1e-15)
    return special.softmax(r / math.exp(log_eta))


def sigma_offsets(sigma: float, latent_std: float, noise: float) -> list[float]:
    """The paper's sigma points without the mean: [+σ, −σ] (σ includes β)."""
    return [sigma, -sigma]


def naive_epd(
    model: GPRewardModel,
    candidates: torch.Tensor,
    samples: torch.Tensor,
    epsilon: float,
    offsets: Offsets = sigma_offsets,
    update: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """EPD of each candidate ``(N_c, d)`` over the policy samples ``(N_s, d)``, in a loop.

    Args:
        offsets: ``(σ, latent std, β) -> [s_1, ...]``, the fantasised rating offsets
            from the predictive mean.
        update: the policy update of one reward vector; default SciPy REPS with ε.
    """
    weigh = update if update is not None else (lambda r: scipy_reps_weights(r, epsilon))
    base = weigh(model.mean(samples).numpy())
    mean_c, std_c = model.predict(candidates, observation_noise=True)
    latent = model.predict(candidates)[1].numpy()
    out = np.empty(len(candidates))
    for j in range(len(candidates)):
        kls = []
        for s in offsets(float(std_c[j]), float(latent[j]), model.noise):
            fantasy = model.condition(candidates[j : j + 1], [float(mean_c[j]) + s])
            w = weigh(fantasy.mean(samples).numpy())
            kls.append(float(np.sum(special.xlogy(w, w) - special.xlogy(w, base))))
        out[j] = np.mean(kls)
    return out
