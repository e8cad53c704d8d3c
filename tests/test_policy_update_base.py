"""The explicit PolicyUpdate base class: default hooks, plain callables, REPS names.

EPD only calls ``PolicyUpdate.rank_one_kl``; its defaults go through ``log_weights``
and that through ``__call__``. The numbers here: a subclass with only ``__call__``
scores as its plain-callable twin (bit for bit, same code path) and as the naive
per-candidate loop (``benchmarks.reference.naive_epd``: a conditioned GP and the
weights per fantasy); the default ``rank_one_kl`` of a REPS update agrees with its
fused solver.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_acquisition import make_model

from arl_wrappers import acquisition as acquisition_module
from arl_wrappers.acquisition import EPD, PolicyUpdate, REPSPolicyUpdate, policy_divergence
from arl_wrappers.errors import ShapeError
from arl_wrappers.pair_acquisition import PairEPD, candidate_pairs
from arl_wrappers.policy_search import HiREPSPolicyUpdate, REPSUpdate
from arl_wrappers.policy_search.update import CallableUpdate, as_policy_update
from benchmarks.reference import naive_epd

TEMPERATURE = 40.0


def softmax(rewards):
    return torch.softmax(rewards / TEMPERATURE, dim=-1)


class Softmax(PolicyUpdate):
    """A policy update that implements only ``__call__``: fixed-temperature softmax."""

    def __call__(self, rewards):
        return softmax(rewards)


class OnlyCall(PolicyUpdate):
    """Any update seen only through its weights (the default hooks do the rest)."""

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, rewards):
        return self.inner(rewards)


@pytest.fixture
def problem():
    rng = np.random.default_rng(31)
    model = make_model(rng)
    cand = torch.as_tensor(rng.uniform(-1, 1, size=(14, 3)))
    samples = torch.as_tensor(rng.uniform(-1, 1, size=(9, 3)))
    return model, cand, samples


def test_a_subclass_with_only_call_scores_as_a_plain_callable_and_the_naive_loop(problem):
    model, cand, samples = problem
    sub = EPD().score(model, cand, policy_update=Softmax(), samples=samples)
    plain = EPD().score(model, cand, policy_update=softmax, samples=samples)
    np.testing.assert_allclose(sub.numpy(), plain.numpy(), rtol=1e-10, atol=0)
    assert torch.equal(sub, plain)  # the same code path: bit for bit

    def weigh(r):
        return softmax(torch.as_tensor(r)[None])[0].numpy()

    ref = naive_epd(model, cand, samples, 0.5, update=weigh)
    assert ref.min() > 1e-6  # the fantasies move the weights: a real comparison
    np.testing.assert_allclose(sub.numpy(), ref, rtol=1e-8)


def test_the_default_log_weights_is_the_log_of_the_weights():
    rng = np.random.default_rng(4)
    rewards = torch.as_tensor(rng.normal(0, 50, size=(5, 7)))
    upd = Softmax()
    log_w = upd.log_weights(rewards)
    assert log_w.dtype == torch.float64 and log_w.shape == (5, 7)
    np.testing.assert_allclose(log_w.numpy(), np.log(softmax(rewards).numpy()), rtol=1e-14)
    # the closed form: r / T - logsumexp(r / T)
    z = rewards.numpy() / TEMPERATURE
    exact = z - np.log(np.exp(z).sum(1, keepdims=True))
    np.testing.assert_allclose(log_w.numpy(), exact, rtol=1e-12, atol=1e-14)


def test_the_default_rank_one_kl_equals_the_fused_reps_solver():
    rng = np.random.default_rng(9)
    n, j, p = 20, 6, 2
    mean = torch.as_tensor(rng.normal(0, 30, n))
    directions = torch.as_tensor(rng.normal(0, 1, (j, n)))
    steps = torch.as_tensor(rng.normal(0, 20, (p, j)))
    reps = REPSUpdate(0.5)
    fused = reps.rank_one_kl(mean, directions, steps)
    via_logs = PolicyUpdate.rank_one_kl(reps, mean, directions, steps)  # exact logs
    via_weights = OnlyCall(reps).rank_one_kl(mean, directions, steps)  # log of weights
    assert fused.shape == (p, j) and fused.min() > 1e-4
    np.testing.assert_allclose(via_logs.numpy(), fused.numpy(), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(via_weights.numpy(), fused.numpy(), rtol=1e-8, atol=1e-12)


def test_epd_takes_the_fused_path_exactly_for_plain_episodic_reps(problem):
    model, cand, samples = problem
    assert acquisition_module._fused(REPSUpdate(0.4))
    assert acquisition_module._fused(REPSPolicyUpdate(0.4))
    assert not acquisition_module._fused(REPSUpdate(0.4, 9, np.ones((9, 1))))  # C-REPS
    assert not acquisition_module._fused(OnlyCall(REPSUpdate(0.4)))
    fused = EPD(epsilon=0.4).score(model, cand, samples=samples)
    generic = EPD().score(model, cand, policy_update=OnlyCall(REPSUpdate(0.4)), samples=samples)
    np.testing.assert_allclose(generic.numpy(), fused.numpy(), rtol=1e-8, atol=1e-12)


def test_a_bad_shape_call_raises_a_shape_error_naming_policy_update(problem):
    model, cand, _ = problem

    class Short(PolicyUpdate):
        def __call__(self, rewards):
            return softmax(rewards)[:, :2]

    with pytest.raises(ShapeError, match="policy_update"):
        Short().log_weights(torch.zeros(3, 5, dtype=torch.float64))
    with pytest.raises(ShapeError, match="policy_update"):
        EPD().score(model, cand, policy_update=Short())
    with pytest.raises(ShapeError, match="policy_update"):
        EPD().score(model, cand, policy_update=lambda r: [0.5, 0.5])


def test_duck_typed_updates_keep_their_log_weights(problem):
    model, cand, samples = problem
    calls = []

    class Duck:  # not a PolicyUpdate: __call__ and exact logs
        def __call__(self, rewards):
            raise AssertionError("EPD should use log_weights")

        def log_weights(self, rewards):
            calls.append(tuple(rewards.shape))
            return torch.log_softmax(rewards / TEMPERATURE, dim=-1)

    duck = EPD().score(model, cand, policy_update=Duck(), samples=samples)
    assert calls == [(1, 9), (2 * 14, 9)]
    plain = EPD().score(model, cand, policy_update=softmax, samples=samples)
    np.testing.assert_allclose(duck.numpy(), plain.numpy(), rtol=1e-10, atol=1e-15)


def test_plain_callables_are_wrapped_once_and_updates_pass_through():
    reps = REPSUpdate(0.5)
    assert as_policy_update(reps) is reps
    wrapped = as_policy_update(softmax)
    assert isinstance(wrapped, CallableUpdate) and wrapped.fn is softmax
    assert not isinstance(softmax, PolicyUpdate)
    assert policy_divergence(reps) == reps.rank_one_kl
    with pytest.raises(TypeError):
        PolicyUpdate()  # __call__ is abstract


def test_one_reps_class_under_both_names():
    assert REPSPolicyUpdate is REPSUpdate
    assert REPSPolicyUpdate().epsilon == 0.5
    assert repr(REPSPolicyUpdate(0.3)) == "REPSUpdate(REPS, epsilon=0.3)"
    assert repr(REPSUpdate(0.5, 4)) == "REPSUpdate(REPS, n_samples=4, epsilon=0.5)"
    L = np.log(np.full((4, 2), 0.5))
    assert isinstance(HiREPSPolicyUpdate(L, 0.5, 0.1), PolicyUpdate)
    assert isinstance(REPSUpdate(0.5), PolicyUpdate)


def test_pair_epd_scores_a_subclass_as_its_plain_callable(problem):
    model, cand, samples = problem
    pairs = candidate_pairs(len(cand), max_pairs=20, seed=1)
    sub = PairEPD().score(model, cand, pairs, policy_update=Softmax(), samples=samples)
    plain = PairEPD().score(model, cand, pairs, policy_update=softmax, samples=samples)
    assert torch.equal(sub, plain) and sub.max() > 0
