"""Episodic policy search: REPS / C-REPS sample weights, Gaussian search distributions, DMPs.

Layer 1 of arl_wrappers: pure math on NumPy/SciPy/torch (REPS, C-REPS, HiREPS) and the
episodic agents built on it (:class:`REPS`, :class:`HiREPS`), importing nothing from the
rest of the package except ``errors``, ``episode`` and the private helpers; the agents take
any reward learner with the ``ActiveRewardLearner`` interface (duck typing). The gymnasium adapter
``policy_search.episodic`` (step env + DMP -> one-step episodic env) is not imported
here, so importing this package never imports gymnasium.
"""

from arl_wrappers.policy_search.agents import (
    REPS,
    HiREPS,
    REPSUpdate,
    linear_features,
    quadratic_features,
)
from arl_wrappers.policy_search.creps import (
    creps_dual,
    creps_dual_grad,
    creps_log_weights,
    creps_weights,
)
from arl_wrappers.policy_search.dmp import DMP, DMPTrajectory
from arl_wrappers.policy_search.hireps import (
    HiREPSPolicyUpdate,
    MixturePolicy,
    hireps_dual,
    hireps_dual_grad,
    hireps_log_weights,
    hireps_weights,
    option_entropy,
)
from arl_wrappers.policy_search.logger import make_logger
from arl_wrappers.policy_search.policies import (
    GaussianPolicy,
    LinearGaussianPolicy,
    gaussian_kl,
)
from arl_wrappers.policy_search.rank_one import reps_rank_one_kl
from arl_wrappers.policy_search.reps import (
    DEFAULT_ETA_MIN,
    reps_dual,
    reps_dual_grad,
    reps_log_weights,
    reps_weights,
)
from arl_wrappers.policy_search.update import PolicyUpdate

__all__ = [
    "DEFAULT_ETA_MIN",
    "DMP",
    "REPS",
    "DMPTrajectory",
    "GaussianPolicy",
    "HiREPS",
    "HiREPSPolicyUpdate",
    "LinearGaussianPolicy",
    "MixturePolicy",
    "PolicyUpdate",
    "REPSUpdate",
    "creps_dual",
    "creps_dual_grad",
    "creps_log_weights",
    "creps_weights",
    "gaussian_kl",
    "hireps_dual",
    "hireps_dual_grad",
    "hireps_log_weights",
    "hireps_weights",
    "linear_features",
    "make_logger",
    "option_entropy",
    "quadratic_features",
    "reps_dual",
    "reps_dual_grad",
    "reps_log_weights",
    "reps_rank_one_kl",
    "reps_weights",
]
