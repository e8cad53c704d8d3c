"""Learners shared by the integration tests (Gymnasium wrapper, TorchRL)."""

from __future__ import annotations

import numpy as np

import arl_wrappers as arl


def frozen_learner(dim: int, seed: int = 0) -> arl.ActiveRewardLearner:
    """A learner whose μ never changes: fixed ratings, fixed hypers, no queries, no refit."""
    rng = np.random.default_rng(seed)
    model = arl.GPRewardModel(dim, standardize=False, scale_outcomes=False)
    x = rng.normal(size=(6, dim))
    model.add(x, -np.sum(x**2, axis=1))
    model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.01)
    oracle = arl.NoisyOracle(lambda ep: 0.0, noise_std=0.0, seed=0)
    return arl.ActiveRewardLearner(model, oracle, max_queries=0, refit=False)


def live_learner(dim: int, seed: int = 0) -> arl.ActiveRewardLearner:
    """A learner that queries a noisy oracle (σ = 1) of the episode's true return."""
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=seed)
    return arl.ActiveRewardLearner(arl.GPRewardModel(dim, n_restarts=1, max_iter=50), oracle)


class SpyLearner:
    """Wraps a learner and records every update call's episodes."""

    def __init__(self, learner: arl.ActiveRewardLearner) -> None:
        self.inner = learner
        self.model = learner.model
        self.per_step = learner.per_step
        self.calls: list[list[arl.Episode]] = []

    def update(self, episodes, policy_update=None):
        self.calls.append(list(episodes))
        return self.inner.update(episodes, policy_update=policy_update)

    def reward(self, outcomes):
        return self.inner.reward(outcomes)

    def step_reward(self, features):
        return self.inner.step_reward(features)
