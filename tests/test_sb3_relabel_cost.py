"""The dense off-policy relabel of ActiveRewardCallback does constant work per env step.

Between refits only the rows just written (and the episodes that ended on them) are
touched; a refit still relabels every stored row. The rewards in the replay buffer are
the same, bit for bit, as those of the former implementation (kept here as
``FormerDenseCallback``, which walked every stored episode end at every call), also
when a small buffer wraps around; and a 1-row ``StepRewardModel.step_mean`` reuses the
posterior's cached terms without changing a bit of its result.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from test_dense_rewards import fitted_pendulum_model as _fitted

import arl_wrappers as arl
import arl_wrappers.sb3 as sb3_module
from arl_wrappers import ActiveRewardCallback, OutcomeWrapper
from arl_wrappers.acquisition import Random
from arl_wrappers.wrappers import STEP_KEY


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread() -> Iterator[None]:
    # tiny GPs and networks on a busy machine: one thread is faster and steadier
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class OffsetStepModel(arl.StepRewardModel):
    """A step model with an episode-level constant, so the offset placement matters."""

    @property
    def episode_offset(self) -> float:
        return 0.375


def fitted_pendulum_model() -> arl.StepRewardModel:
    """An OffsetStepModel fitted on test_dense_rewards' hand-made Pendulum episodes, so
    that its per-step reward has structure."""
    return _fitted(OffsetStepModel, n_restarts=1, max_iter=30)


def pendulum_venv(n_envs: int, max_steps: int = 10) -> Any:
    return make_vec_env(
        "Pendulum-v1",
        n_envs=n_envs,
        seed=0,
        env_kwargs={"max_episode_steps": max_steps},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"step_features": "flat"},
    )


def sac(venv: Any, buffer_size: int, train_freq: int, learning_starts: int = 20) -> SAC:
    return SAC(
        "MlpPolicy",
        venv,
        buffer_size=buffer_size,
        learning_starts=learning_starts,
        train_freq=train_freq,
        batch_size=8,
        seed=0,
        policy_kwargs={"net_arch": [8]},
    )


class FormerDenseCallback(ActiveRewardCallback):
    """The dense off-policy relabel as it was: every call filters the stored ends and
    looks each of them up among the rows written (work linear in the ends held)."""

    def _on_training_end(self) -> None:  # the former callback had no training-end write
        pass

    def _relabel_replay_dense(self, update: bool = True) -> None:
        buffer = self.model.replay_buffer
        new, self._new = self._new, []
        self._iteration.extend(new)
        oldest = self._n_steps - buffer.buffer_size
        self._stored.extend(replace(e, episode=sb3_module._light(e.episode)) for e in new)
        self._stored = [e for e in self._stored if e.step >= oldest]  # type: ignore[assignment]
        size = buffer.buffer_size
        filled = min(self._n_steps, size)
        if len(self._iteration) >= self.refit_every:
            iteration, self._iteration = self._iteration, []
            self._update([e.episode for e in iteration])
            rows = np.arange(filled)
        else:
            count = min(self._n_steps - self._written, size)
            rows = (np.arange(self._n_steps - count, self._n_steps)) % size
        self._written = self._n_steps
        if rows.size == 0 or self._psi is None:
            return
        psi = self._psi[rows]
        r = self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(psi.shape[:2])
        where = {int(row): k for k, row in enumerate(rows)}
        offset = self.learner.model.episode_offset
        for e in self._stored:
            k = where.get(int(e.pos))
            if k is not None:
                r[k, e.env] += offset
        buffer.rewards[rows] = r.astype(buffer.rewards.dtype)


def probed(base: type[ActiveRewardCallback]) -> type[ActiveRewardCallback]:
    """``base`` that also keeps ψ and the done flags of each replay row from the infos
    (independently of the callback's bookkeeping) and checks after every relabel: a
    refit rewrote every stored row with the current model (+ the offset where an
    episode ended), otherwise only the rows written since the last call changed."""

    class Probe(base):  # type: ignore[misc, valid-type]
        def __init__(self, learner: Any, **kwargs: Any) -> None:
            super().__init__(learner, **kwargs)
            self.t = 0
            self.psi_rows: dict[int, np.ndarray] = {}
            self.end_rows: dict[int, np.ndarray] = {}
            self.unwritten: set[int] = set()
            self.refits = 0
            self.between = 0
            self.rewards_log: list[np.ndarray] = []

        def _on_step(self) -> bool:
            buf = self.model.replay_buffer
            row = self.t % buf.buffer_size
            assert int(buf.pos) == row
            self.psi_rows[row] = np.stack([np.array(i[STEP_KEY]) for i in self.locals["infos"]])
            self.end_rows[row] = np.asarray(self.locals["dones"], dtype=bool).copy()
            self.unwritten.add(row)
            self.t += 1
            return super()._on_step()

        def expected(self, rows: list[int]) -> np.ndarray:
            psi = np.stack([self.psi_rows[r] for r in rows])
            out = self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(psi.shape[:2])
            ends = np.stack([self.end_rows[r] for r in rows])
            return out + ends * self.learner.model.episode_offset

        def _on_rollout_end(self) -> None:
            buf = self.model.replay_buffer
            filled = min(self.t, buf.buffer_size)
            iteration = self.learner.iteration
            before = buf.rewards[:filled].copy()
            super()._on_rollout_end()
            if self.learner.iteration != iteration:
                rows = list(range(filled))
                self.refits += 1
            else:
                rows = sorted(self.unwritten)
                rest = np.setdiff1d(np.arange(filled), rows)
                np.testing.assert_array_equal(buf.rewards[rest], before[rest])
                self.between += 1
            np.testing.assert_allclose(buf.rewards[rows], self.expected(rows), rtol=1e-6, atol=1e-6)
            self.unwritten = set()
            self.rewards_log.append(buf.rewards[:filled].copy())

    return Probe


# (n_envs, buffer_size, train_freq, refit_every, vector steps): the buffer wraps around
# in each case; with train_freq > buffer_size rows (and episode ends) are overwritten
# within one call
CASES = [(1, 25, 1, 2, 130), (2, 16, 3, 2, 90), (1, 8, 20, 3, 120)]


@pytest.mark.parametrize(("n_envs", "buffer_size", "train_freq", "refit_every", "steps"), CASES)
def test_replay_rewards_equal_the_former_relabel_bit_for_bit(
    n_envs: int, buffer_size: int, train_freq: int, refit_every: int, steps: int
) -> None:
    """Two identical SAC runs, former and current relabel, refits in between and a
    buffer smaller than the run: the same rewards after every relabel, bit for bit."""
    runs = []
    for base in (FormerDenseCallback, ActiveRewardCallback):
        learner = arl.ActiveRewardLearner(
            fitted_pendulum_model(),
            arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0),
            acquisition=Random(threshold=None, seed=0),
            sparse=False,
            max_queries_per_iteration=1,
        )
        probe = probed(base)(learner, refit_every=refit_every)
        model = sac(pendulum_venv(n_envs), buffer_size, train_freq)
        model.learn(steps * n_envs, callback=probe)
        assert probe.t == steps and model.replay_buffer.full
        assert probe.refits >= 2 and probe.between >= 2
        runs.append((probe, model.replay_buffer.rewards.copy(), learner))
    (former, former_rewards, former_learner), (current, rewards, learner) = runs
    assert learner.iteration == former_learner.iteration >= 2
    assert len(current.rewards_log) == len(former.rewards_log)
    for a, b in zip(current.rewards_log, former.rewards_log, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(rewards, former_rewards)
    # the ends still held are exactly those on rows not yet overwritten, in step order
    oldest = current.t - buffer_size
    steps_held = [e.step for e in current._stored]
    assert steps_held == sorted(steps_held) and all(s >= oldest for s in steps_held)
    assert steps_held == [e.step for e in former._stored if e.step >= oldest]
    assert np.std(rewards) > 0.1  # a per-step reward with structure, not a constant


class _Reads:
    """How often the callback reads an episode end's position fields."""

    count = 0


class CountingEnd(sb3_module.EpisodeEnd):
    """An EpisodeEnd that counts reads of ``pos``, ``env`` and ``step``."""

    def __getattribute__(self, name: str) -> Any:
        if name in ("pos", "env", "step"):
            _Reads.count += 1
        return object.__getattribute__(self, name)


class CostProbe(ActiveRewardCallback):
    """Records, per relabel call, the episode-end reads and the step_mean rows."""

    def __init__(self, learner: Any, **kwargs: Any) -> None:
        super().__init__(learner, **kwargs)
        self.calls: list[tuple[int, int, int, int]] = []  # (ends held, reads, rows, written)
        self.rows = 0

    def _on_rollout_end(self) -> None:
        reads, self.rows = _Reads.count, 0
        written = self._n_steps - self._written
        super()._on_rollout_end()
        self.calls.append((len(self._stored), _Reads.count - reads, self.rows, written))


@pytest.mark.parametrize("buffer_size", [5000, 120], ids=["filling", "wrapping"])
def test_work_per_env_step_stays_bounded_as_the_buffer_fills(
    monkeypatch: pytest.MonkeyPatch, buffer_size: int
) -> None:
    """SAC with train_freq=1 relabels at every env step: without a refit each call reads
    a bounded number of episode-end fields (the former code read every stored end,
    twice) and computes step_mean for the new row only."""
    monkeypatch.setattr(sb3_module, "EpisodeEnd", CountingEnd)
    learner = arl.ActiveRewardLearner(
        arl.StepRewardModel(seed=0), arl.NoisyOracle(lambda ep: 0.0, noise_std=1.0, seed=0)
    )
    probe = CostProbe(learner, refit_every=10**6)  # no refit: only the per-step work
    spied = learner.step_reward

    def step_reward(features: Any) -> np.ndarray:
        probe.rows += len(features)
        return spied(features)

    monkeypatch.setattr(learner, "step_reward", step_reward)
    model = sac(pendulum_venv(1), buffer_size, train_freq=1, learning_starts=10**9)
    model.learn(1000, callback=probe)
    assert len(probe.calls) == 1000
    assert all(isinstance(e, CountingEnd) for e in probe._stored)
    held = [c[0] for c in probe.calls]
    # the stored ends grow with the buffer (or stay at what it holds, once it wraps)
    if buffer_size > 1000:
        assert held[-1] == 100
    else:
        assert max(held) <= buffer_size // 10 + 1 and held[-1] >= buffer_size // 10 - 1
    assert max(c[1] for c in probe.calls) <= 12  # 100 ends held: the former code read 200+
    assert all(c[2] == c[3] == 1 for c in probe.calls)  # one new row, one step_mean row


# ------------------------------------------------------- the step_mean terms cache
def _former_step_mean(model: arl.StepRewardModel, features: np.ndarray) -> torch.Tensor:
    """step_mean by the former arithmetic: the unit kernel recomputed from the points."""
    steps = model._steps(features)
    out = torch.full((len(steps),), model._y_mean, dtype=model.dtype)
    psi = (steps.features - model._x_shift) / model._x_scale
    points, coef = model._step_weights()
    out += (model._unit_kernel(psi, points) @ coef) * model._y_std
    return out


def _walks(rng: np.random.Generator, n: int, p: int) -> list[np.ndarray]:
    return [np.cumsum(rng.normal(size=(int(rng.integers(2, 9)), p)), 0) for _ in range(n)]


@pytest.mark.parametrize("method", ["exact", "inducing"])
@pytest.mark.parametrize("aggregate", ["sum", "mean"])
def test_cached_step_mean_is_bit_for_bit_and_follows_every_change(
    method: str, aggregate: str
) -> None:
    rng = np.random.default_rng(3)
    model = arl.StepRewardModel(
        2, aggregate=aggregate, method=method, n_inducing=12, n_restarts=1, max_iter=10
    )
    x = rng.normal(size=(40, 2)) * 2.0

    def check() -> None:
        whole = model.step_mean(x)
        assert torch.equal(whole, _former_step_mean(model, x))
        for i in (0, 17, 39):  # 1-row calls, as the SB3 callback makes them
            assert torch.equal(
                model.step_mean(x[i : i + 1]), _former_step_mean(model, x[i : i + 1])
            )
        fresh = copy.deepcopy(model)
        fresh._cache = fresh._step_cache = None
        assert torch.equal(fresh.step_mean(x), whole)

    model.add(_walks(rng, 10, 2), rng.normal(size=10))
    check()
    model.fit()
    check()
    terms = model._step_cache
    model.add(_walks(rng, 4, 2), rng.normal(size=4))
    check()
    assert model._step_cache is not terms
    model.set_hyperparameters(lengthscale=0.7, outputscale=1.5, noise=0.2)
    check()
    other = arl.StepRewardModel(
        2, aggregate=aggregate, method=method, n_inducing=12, n_restarts=1, max_iter=10
    )
    other.add(_walks(rng, 6, 2), rng.normal(size=6))
    other.set_hyperparameters(lengthscale=2.0, outputscale=0.5, noise=0.1)
    model.load_state_dict(other.state_dict())
    check()
    # the loaded model answers as the saved one (to rounding: load_state_dict itself,
    # with or without the cache, differs from the original by ~1e-15)
    torch.testing.assert_close(model.step_mean(x), other.step_mean(x), rtol=1e-12, atol=1e-12)


def test_small_step_mean_reads_no_hyperparameter_on_a_cache_hit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(5)
    model = arl.StepRewardModel(3, n_restarts=1, max_iter=10)
    model.add(_walks(rng, 8, 3), rng.normal(size=8))
    model.fit()
    x = rng.normal(size=(5, 3))
    first = model.step_mean(x[:1])
    calls = []
    internal = model._internal
    monkeypatch.setattr(model, "_internal", lambda: calls.append(1) or internal())
    again = [model.step_mean(x[i : i + 1]) for i in range(5)]
    assert calls == []
    assert torch.equal(again[0], first)
    model.set_hyperparameters(lengthscale=0.5, outputscale=1.0, noise=0.1)
    model.step_mean(x[:1])
    assert calls  # a change remakes the cached terms
