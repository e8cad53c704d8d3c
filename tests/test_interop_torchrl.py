"""TorchRL interplay of ActiveRewardTransform / relabel with the rest of TorchRL: worker
processes holding a copy of the learner, transforms that end episodes after ours, flat and
split collector batches, replay-buffer samples and copies of the transform."""

from __future__ import annotations

import copy
import multiprocessing
import os
import types
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from _learners import SpyLearner, frozen_learner  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import (  # noqa: E402
    LazyTensorStorage,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
)
from torchrl.envs import Compose, GymEnv, StepCounter, TransformedEnv  # noqa: E402

import arl_wrappers as arl  # noqa: E402
import arl_wrappers.torchrl as trl  # noqa: E402
from arl_wrappers.errors import ConfigurationError  # noqa: E402
from arl_wrappers.step_model import StepRewardModel  # noqa: E402
from arl_wrappers.torchrl import (  # noqa: E402
    END_KEY,
    EPISODE_UID_KEY,
    OUTCOME_KEY,
    RETURN_KEY,
    STEP_COUNT_KEY,
    STEP_KEY,
    ActiveRewardTransform,
    relabel,
)

HORIZON = 5  # the base env's own time limit (steps)
P = 4  # Pendulum's step features: (cos θ, sin θ, θ̇) and the torque


def base_env(max_steps: int = HORIZON) -> GymEnv:
    return GymEnv("Pendulum-v1", max_episode_steps=max_steps)


def step_learner() -> arl.ActiveRewardLearner:
    """A frozen step-model learner (fixed ratings and hypers, no queries, no refit)."""
    rng = np.random.default_rng(0)
    model = StepRewardModel(step_dim=P, standardize=True, scale_outcomes=False)
    episodes = [rng.normal(size=(HORIZON, P)) for _ in range(6)]
    model.add(episodes, np.array([e[:, 0].sum() + 3.0 for e in episodes]))
    model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.01)
    oracle = arl.NoisyOracle(lambda ep: 0.0, noise_std=0.0, seed=0)
    return arl.ActiveRewardLearner(model, oracle, max_queries=0, refit=False)


def random_policy(seed: int):
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        td.set("action", 4 * torch.rand(*td.batch_size, 1, generator=gen) - 2)
        return td

    return policy


def ours(messages) -> list[str]:
    """The warnings of this library among ``messages``."""
    return [
        str(w.message)
        for w in messages
        if "relabel" in str(w.message) or "ActiveRewardTransform" in str(w.message)
    ]


# ------------------------------------------- 1. a learner in another process
def test_a_transform_holding_a_learner_refuses_another_process(monkeypatch):
    env = TransformedEnv(base_env(), ActiveRewardTransform([0, 1], learner=frozen_learner(2)))
    td = env.reset()
    env.rollout(2)  # its own process: runs
    other = types.SimpleNamespace(getpid=lambda: os.getpid() + 1)
    monkeypatch.setattr(trl, "os", other, raising=False)  # as if unpickled in a worker
    td.set("action", torch.zeros(1))
    with pytest.raises(ConfigurationError, match=r"runs in process \d+, but its learner"):
        env.step(td)  # _step
    with pytest.raises(ConfigurationError, match=r"MultiSyncCollector"):
        env.reset()  # _reset
    # the outcome-only mode runs anywhere
    TransformedEnv(base_env(), ActiveRewardTransform([0, 1])).rollout(2)


def test_a_learner_built_in_the_parent_process_is_refused_in_a_child(monkeypatch):
    learner = frozen_learner(2)
    learner._pid = os.getpid() + 1  # a copy of the trainer's learner (an env factory's argument)
    env = TransformedEnv(base_env(), ActiveRewardTransform([0, 1], learner=learner))
    env.rollout(2)  # not a multiprocessing child (e.g. a learner loaded from a pickle): runs
    child = types.SimpleNamespace(parent_process=lambda: object())
    monkeypatch.setattr(trl, "multiprocessing", child, raising=False)
    env = TransformedEnv(base_env(), ActiveRewardTransform([0, 1], learner=learner))
    with pytest.raises(ConfigurationError, match=rf"belongs to process {learner._pid}"):
        env.rollout(2)


def _child(env, learner, queue) -> None:  # runs in a forked process
    out = []
    makers = [
        lambda: env,  # the trainer's env, with the trainer's learner
        lambda: TransformedEnv(base_env(), ActiveRewardTransform([0, 1], learner=learner)),
        lambda: TransformedEnv(base_env(), ActiveRewardTransform([0, 1], frozen_learner(2))),
    ]
    for make in makers:
        try:
            make().rollout(2)
            out.append("ran")
        except ConfigurationError as exc:
            out.append(str(exc))
    queue.put(out)


@pytest.mark.skipif(
    "fork" not in multiprocessing.get_all_start_methods(), reason="needs the fork start method"
)
def test_worker_processes_refuse_the_trainers_learner():
    learner = frozen_learner(2)
    env = TransformedEnv(base_env(), ActiveRewardTransform([0, 1], learner=learner))
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(env, learner, queue))
    proc.start()
    try:
        out = queue.get(timeout=60)
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
    assert [o.startswith("ActiveRewardTransform: this transform runs in process") for o in out] == [
        True,
        True,
        False,
    ]
    assert f"belongs to process {os.getpid()}" in out[0] and out[2] == "ran"


# ---------------------------------------------- 2. episodes ended after ours
def test_an_episode_end_after_the_transform_warns_and_relabel_refuses_it():
    for learner, transform in [
        (frozen_learner(2), ActiveRewardTransform([0, 1])),
        (step_learner(), ActiveRewardTransform(step_features=True)),
    ]:
        env = TransformedEnv(base_env(50), Compose(transform, StepCounter(max_steps=3)))
        env.set_seed(0)
        with pytest.warns(UserWarning, match="reset before this transform saw them end"):
            roll = env.rollout(7, policy=random_policy(0), break_when_any_done=False)
        done = roll["next", "done"].squeeze(-1)
        assert done.nonzero().flatten().tolist() == [2, 5]
        assert not roll["next", END_KEY].any() and not roll["next", OUTCOME_KEY].any()
        spy = SpyLearner(learner)
        with pytest.raises(ConfigurationError, match=r"StepCounter.*before ActiveRewardTransform"):
            relabel(roll, spy)
        assert spy.calls == []  # no episode without its outcome reached the learner


def test_a_step_counter_before_the_transform_ends_recorded_episodes():
    transform = ActiveRewardTransform([0, 1])
    env = TransformedEnv(base_env(50), Compose(StepCounter(max_steps=3), transform))
    env.set_seed(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        roll = env.rollout(7, policy=random_policy(0), break_when_any_done=False)
        env.rollout(2)  # a reset in mid-episode (no reset mask) does not warn
    assert ours(caught) == []
    done = roll["next", "done"].squeeze(-1)
    torch.testing.assert_close(roll["next", END_KEY].squeeze(-1), done, rtol=0, atol=0)
    spy = SpyLearner(frozen_learner(2))
    result = relabel(roll, spy, update=True)
    assert [ep.info["index"] for ep in spy.calls[0]] == [(2,), (5,)]
    obs = roll["next", "observation"][done][:, :2].double().numpy()
    np.testing.assert_array_equal(np.stack([ep.outcome for ep in result.episodes]), obs)
    assert all(ep.true_return < 0 for ep in result.episodes)  # Pendulum's own return


# --------------------------------------------- 3. flat and split batches
def _worker(seed: int, steps: int, worker: int, n_workers: int) -> TensorDict:
    """One worker's timeline ``(steps,)`` from an outcome-only step-feature env, with the
    collector's trajectory ids (unique across workers, a new one after each episode end)."""
    env = TransformedEnv(base_env(), ActiveRewardTransform(step_features=True))
    env.set_seed(seed)
    roll = env.rollout(steps, policy=random_policy(seed), break_when_any_done=False)
    done = roll["next", "done"].reshape(-1).long()
    episode = torch.cumsum(done, 0) - done  # the episode each step belongs to
    roll.set(("collector", "traj_ids"), episode * n_workers + worker)
    return roll


def _flat_batches(frames: int, n_batches: int) -> tuple[list[TensorDict], list[TensorDict]]:
    """Two workers' timelines and the ``(2 * frames,)`` batches a
    ``MultiSyncCollector(cat_results=0)`` makes of them (each worker's frames in a block)."""
    workers = [_worker(seed, frames * n_batches, w, 2) for w, seed in enumerate((1, 2))]
    batches = [
        torch.cat([w[k * frames : (k + 1) * frames] for w in workers]) for k in range(n_batches)
    ]
    return workers, batches


@pytest.mark.parametrize("by", ["episode ids", "trajectory ids"])
def test_relabel_groups_a_flat_batch_of_two_workers_by_trajectory(by):
    workers, batches = _flat_batches(7, 3)  # 4 whole episodes of 5 steps per worker
    if by == "trajectory ids":  # a batch without the transform's episode ids
        batches = [b.exclude(("next", EPISODE_UID_KEY)) for b in batches]
    # worker 0's episode 2 runs into worker 1's episode 1 (no done step between)
    assert batches[1]["collector", "traj_ids"][6:8].tolist() == [4, 3]
    learner = step_learner()
    carry: dict = {}
    episodes = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for batch in batches:
            result = relabel(batch, learner, carry=carry, update=False)
            assert result.partial == 0
            episodes += result.episodes
            expect = learner.step_reward(batch["next", STEP_KEY].numpy())
            expect = expect + np.where(
                batch["next", "done"].reshape(-1).numpy(), learner.model.episode_offset, 0.0
            )
            torch.testing.assert_close(result.step_rewards, torch.from_numpy(expect))
    assert ours(caught) == []
    own = [  # each worker's 4 episodes, from its own timeline
        worker["next", STEP_KEY][e - HORIZON + 1 : e + 1].numpy()
        for worker in workers
        for e in worker["next", "done"].reshape(-1).nonzero().flatten().tolist()
    ]
    assert len(own) == len(episodes) == 8
    order = [0, 4, 1, 5, 2, 3, 6, 7]  # the batches' done steps, in row-major order
    for ep, j in zip(episodes, order, strict=True):
        np.testing.assert_array_equal(ep.steps, own[j])  # exactly its own 5 steps


def test_relabel_warns_about_partial_episodes_also_with_carry():
    _, batches = _flat_batches(7, 3)
    carry: dict = {}  # begins at the third batch: the episodes running then are partial
    with pytest.warns(UserWarning, match=r"relabel: 2 episode\(s\) .* not in carry"):
        result = relabel(batches[2], step_learner(), carry=carry, update=False)
    assert result.partial == 2 and len(result.episodes) == 2
    assert [ep.info["index"] for ep in result.episodes] == [(5,), (12,)]


def test_relabel_refuses_a_row_of_several_timelines_without_trajectory_ids():
    _, batches = _flat_batches(7, 2)
    batch = batches[1].exclude("collector", ("next", EPISODE_UID_KEY))
    with pytest.raises(ConfigurationError, match=r"row \(\) jump from 4 to 3 at step 7"):
        relabel(batch, step_learner(), carry={}, update=False)


def test_relabel_split_trajs_batches_hand_over_whole_episodes():
    env = TransformedEnv(base_env(), ActiveRewardTransform(step_features=True))
    env.set_seed(0)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="split_trajs=True")
        collector = Collector(env, None, frames_per_batch=7, total_frames=28, split_trajs=True)
        batches = [batch.clone() for batch in collector]
        collector.shutdown()
    assert any(not b["collector", "mask"].all() for b in batches)  # padded rows
    steps: dict[int, list[np.ndarray]] = {}  # each trajectory's valid steps, in order
    for b in batches:
        valid = b["collector", "mask"]
        pairs = zip(b["collector", "traj_ids"][valid], b["next", STEP_KEY][valid], strict=True)
        for tid, psi in pairs:
            steps.setdefault(int(tid), []).append(psi.numpy())
    learner = SpyLearner(step_learner())
    carry: dict = {}
    episodes = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for b in batches:
            result = relabel(b, learner, carry=carry)
            assert result.partial == 0
            assert torch.all(result.step_rewards[~b["collector", "mask"]] == 0)  # padding
            episodes += result.episodes
    assert ours(caught) == []
    assert len(episodes) == 5 and all(ep.steps.shape == (HORIZON, P) for ep in episodes)
    whole = [np.stack(s) for s in steps.values() if len(s) == HORIZON]
    assert len(whole) == 5
    for ep, own in zip(episodes, whole, strict=True):
        np.testing.assert_array_equal(ep.steps, own)


# ------------------------------------------------ 4. replay-buffer samples
def test_forward_on_replay_samples_of_a_step_model_rewards_without_warning():
    env = TransformedEnv(base_env(), ActiveRewardTransform(step_features=True))
    env.set_seed(0)
    data = env.rollout(4 * HORIZON, policy=random_policy(0), break_when_any_done=False)
    learner = step_learner()
    transform = ActiveRewardTransform(learner=learner)
    order = torch.cat([torch.tensor([HORIZON - 1]), torch.arange(HORIZON - 1)])
    order = torch.cat([order, torch.arange(HORIZON, 4 * HORIZON).flip(0)])
    sample = data[order].clone()  # begins with a done step: its episode is not there
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(4 * HORIZON),
        sampler=SamplerWithoutReplacement(),
        batch_size=4 * HORIZON,
    )
    rb.append_transform(transform)
    rb.extend(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        samples = [transform.forward(sample), rb.sample()]
    assert ours(caught) == []
    for s in samples:
        expect = learner.step_reward(s["next", STEP_KEY].numpy()) + np.where(
            s["next", "done"].reshape(-1).numpy(), learner.model.episode_offset, 0.0
        )
        torch.testing.assert_close(
            s["next", "reward"].reshape(-1), torch.from_numpy(expect).float(), rtol=0, atol=0
        )


# ---------------------------------------------------------------- 5. copies
def test_deepcopy_shares_the_learner():
    learner = frozen_learner(2)
    transform = ActiveRewardTransform([0, 1], learner=learner)
    env = TransformedEnv(base_env(), transform)
    env.set_seed(0)
    env.rollout(HORIZON)
    copied = copy.deepcopy(transform)
    assert copied.learner is learner and copied._records is not transform._records
    assert [e.episode_id for e in copied.pop_episodes()] == [
        e.episode_id for e in list(transform._episodes)
    ]
    env2 = copy.deepcopy(env)
    assert env2.transform.learner is learner and env2.transform is not transform
    env2.set_seed(0)
    roll = env2.rollout(HORIZON)
    new = env2.transform.pop_episodes()
    old = transform.pop_episodes()
    assert [e.episode_id for e in old] == [new[0].episode_id]  # copied with the env
    assert len(new) == 2 and new[1].episode_id not in {e.episode_id for e in old}
    done = roll["next", "done"].squeeze(-1)
    mu = learner.reward(roll["next", OUTCOME_KEY][done].numpy()).float()
    torch.testing.assert_close(roll["next", "reward"].squeeze(-1)[done], mu)
    assert roll["next", RETURN_KEY][done].item() < 0 and STEP_COUNT_KEY not in roll["next"]
