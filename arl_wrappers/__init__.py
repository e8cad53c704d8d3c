"""arl_wrappers: active reward learning for Gymnasium, Stable-Baselines3 and TorchRL.

Implements Daniel et al., "Active Reward Learning with a Novel Acquisition
Function": a Gaussian-process reward model over low-dimensional episode outcomes,
queried sparingly through an acquisition function (EPD, PI, EI, GP-UCB, GP-Hedge).

Public names are imported lazily (module ``__getattr__``), so ``import
arl_wrappers`` stays cheap and optional integrations load only when used.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY: dict[str, str] = {
    "ARLError": "arl_wrappers.errors",
    "Episode": "arl_wrappers.episode",
    "Replay": "arl_wrappers.episode",
    "Trajectory": "arl_wrappers.episode",
    "GPRewardModel": "arl_wrappers.reward_model",
    "StepRewardModel": "arl_wrappers.step_model",
    "StepBatch": "arl_wrappers.step_model",
    "FlatStepFeatures": "arl_wrappers.step_features",
    "RatingStore": "arl_wrappers.store",
    "Oracle": "arl_wrappers.oracle",
    "NoisyOracle": "arl_wrappers.oracle",
    "ConsoleOracle": "arl_wrappers.oracle",
    "ComparisonOracle": "arl_wrappers.oracle",
    "RaterPanel": "arl_wrappers.oracle",
    "can_compare": "arl_wrappers.oracle",
    "BoltzmannOracle": "arl_wrappers.comparison_oracle",
    "PreferenceTeacher": "arl_wrappers.comparison_oracle",
    "bpref_teacher": "arl_wrappers.comparison_oracle",
    "ActiveRewardLearner": "arl_wrappers.learner",
    "ActiveRewardWrapper": "arl_wrappers.wrappers",
    "OutcomeWrapper": "arl_wrappers.wrappers",
    "ActiveRewardCallback": "arl_wrappers.sb3",
    "ActiveRewardVecEnvWrapper": "arl_wrappers.sb3",
    "WebOracle": "arl_wrappers.ui",
}
_SUBMODULES = {
    "acquisition",
    "comparison_oracle",
    "errors",
    "episode",
    "learner",
    "oracle",
    "outcomes",
    "pair_acquisition",
    "policy_search",
    "reward_model",
    "step_features",
    "step_model",
    "store",
    "ui",
}

__all__ = sorted(set(_LAZY) | _SUBMODULES | {"__version__"})


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        module = importlib.import_module(f"arl_wrappers.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module 'arl_wrappers' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
