"""Episodic policy search: REPS / C-REPS sample weights, Gaussian search distributions, DMPs.

Layer 1 of arl_wrappers: pure math on NumPy/SciPy/torch, importing nothing from the
rest of the package except ``errors`` and ``_validation``. The gymnasium adapter
``policy_search.episodic`` (step env + DMP -> one-step episodic env) is not imported
here, so importing this package never imports gymnasium.
"""

from arl_wrappers.policy_search.dmp import DMP, DMPTrajectory
from arl_wrappers.policy_search.policies import (
    GaussianPolicy,
    LinearGaussianPolicy,
    gaussian_kl,
)
from arl_wrappers.policy_search.reps import (
    DEFAULT_ETA_MIN,
    creps_dual,
    creps_dual_grad,
    creps_log_weights,
    creps_weights,
    reps_dual,
    reps_dual_grad,
    reps_log_weights,
    reps_weights,
)

__all__ = [
    "DEFAULT_ETA_MIN",
    "DMP",
    "DMPTrajectory",
    "GaussianPolicy",
    "LinearGaussianPolicy",
    "creps_dual",
    "creps_dual_grad",
    "creps_log_weights",
    "creps_weights",
    "gaussian_kl",
    "reps_dual",
    "reps_dual_grad",
    "reps_log_weights",
    "reps_weights",
]
