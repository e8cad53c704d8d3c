"""ActiveRewardTransform / relabel: specs on single, serial and parallel envs, sparse
terminal rewards μ(o), trajectories, and trainer-side relabelling of collector batches."""

from __future__ import annotations

import functools
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from _learners import SpyLearner, frozen_learner, live_learner  # noqa: E402
from torchrl.collectors import Collector, MultiSyncCollector  # noqa: E402
from torchrl.data import Unbounded  # noqa: E402
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv, TransformedEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from arl_wrappers.errors import ConfigurationError, ShapeError  # noqa: E402
from arl_wrappers.outcomes import FinalObservation, OutcomeFunction  # noqa: E402
from arl_wrappers.torchrl import (  # noqa: E402
    OUTCOME_KEY,
    RETURN_KEY,
    ActiveRewardTransform,
    relabel,
)

HORIZON = 5


def base_env() -> GymEnv:
    return GymEnv("Pendulum-v1", max_episode_steps=HORIZON)


def make_worker_env() -> TransformedEnv:
    """Module level (picklable): a worker env in the outcome-only mode."""
    return TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2)))


def zero_policy(td):
    td.set("action", torch.zeros(*td.batch_size, 1))
    return td


# ----------------------------------------------------------------- imports
def test_import_arl_wrappers_does_not_import_torchrl():
    code = (
        "import sys, arl_wrappers; arl_wrappers.ActiveRewardLearner; "
        "print('torchrl' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_installed_collector_names():
    # TorchRL 0.14 names the former SyncDataCollector / MultiSyncDataCollector so
    import torchrl.collectors as collectors

    assert not hasattr(collectors, "SyncDataCollector")
    assert hasattr(collectors, "Collector") and hasattr(collectors, "MultiSyncCollector")


# ------------------------------------------------------------------- specs
def test_check_env_specs_single_env():
    learner = frozen_learner(2)
    env = TransformedEnv(base_env(), ActiveRewardTransform(FinalObservation(index=[0, 1]), learner))
    check_env_specs(env, seed=0)
    spec = env.observation_spec
    assert spec[OUTCOME_KEY].shape == (2,) and spec[OUTCOME_KEY].dtype == torch.float64
    assert spec[RETURN_KEY].shape == (1,)
    assert isinstance(env.reward_spec, Unbounded)


def test_check_env_specs_serial_env_with_learner_outside():
    learner = frozen_learner(2)
    env = TransformedEnv(SerialEnv(2, base_env), ActiveRewardTransform(slice(0, 2), learner))
    check_env_specs(env, seed=0)
    assert env.observation_spec[OUTCOME_KEY].shape == (2, 2)


def test_check_env_specs_serial_env_outcome_only_workers():
    env = SerialEnv(2, make_worker_env)
    check_env_specs(env, seed=0)


def test_check_env_specs_parallel_env_outcome_only_workers():
    env = ParallelEnv(2, make_worker_env, mp_start_method="fork")
    try:
        check_env_specs(env, seed=0)
        assert env.observation_spec[OUTCOME_KEY].shape == (2, 2)
    finally:
        env.close()


def test_learner_in_a_batched_worker_is_refused():
    learner = frozen_learner(2)

    def make():
        return TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2), learner))

    with pytest.raises(ConfigurationError, match="trainer"):
        SerialEnv(2, make).reset()


def test_outcome_dim_must_agree_with_the_learner():
    with pytest.raises(ShapeError):
        ActiveRewardTransform(slice(0, 2), frozen_learner(3), outcome_dim=2)
    env = TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2), frozen_learner(3)))
    with pytest.raises(ShapeError):
        _ = env.observation_spec


# ------------------------------------------------------------ rollouts
def test_rollout_sparse_terminal_reward_is_mu_of_the_outcome():
    learner = frozen_learner(2)
    env = TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2), learner))
    env.set_seed(0)
    steps = 2 * HORIZON + 2
    roll = env.rollout(steps, policy=zero_policy, break_when_any_done=False)
    done = roll["next", "done"].squeeze(-1)
    reward = roll["next", "reward"].squeeze(-1)
    assert done.tolist() == [(t + 1) % HORIZON == 0 for t in range(steps)]
    assert torch.all(reward[~done] == 0)
    outcome = roll["next", OUTCOME_KEY]
    assert torch.all(outcome[~done] == 0)
    final_obs = roll["next", "observation"][done][:, :2].double()
    torch.testing.assert_close(outcome[done], final_obs)
    by_hand = learner.reward(outcome[done].numpy()).to(reward.dtype)
    torch.testing.assert_close(reward[done], by_hand)
    assert torch.all(by_hand != 0)

    # the env's own return at the episode end equals the plain env's summed reward
    plain = base_env()
    plain.set_seed(0)
    ref = plain.rollout(HORIZON, policy=zero_policy)
    ret = roll["next", RETURN_KEY][done].squeeze(-1)
    assert ret[0].item() == pytest.approx(ref["next", "reward"].sum().item(), rel=1e-5)


def _traj_summary(traj):
    return [
        len(traj),
        len(traj.observations),
        traj.observations[0][0],
        traj.observations[-1][0],
        sum(traj.rewards),
        float(np.sum(np.abs(traj.actions))),
    ]


def test_trajectory_mode_batched_env_records_each_episode():
    fn = OutcomeFunction(_traj_summary, dim=6, name="summary")
    env = TransformedEnv(SerialEnv(2, base_env), ActiveRewardTransform(fn, outcome_dim=6))
    env.set_seed(0)
    roll = env.rollout(2 * HORIZON, policy=zero_policy, break_when_any_done=False)
    assert roll.batch_size == (2, 2 * HORIZON)
    done = roll["next", "done"].squeeze(-1)
    assert done.sum().item() == 4
    assert torch.all(roll["next", "reward"] == 0)  # outcome-only: no learner
    out = roll["next", OUTCOME_KEY]
    for env_i in range(2):
        for k, t in enumerate(np.nonzero(done[env_i].numpy())[0]):
            length, n_obs, first, last, ret, act = out[env_i, t].tolist()
            assert (length, n_obs, act) == (HORIZON, HORIZON + 1, 0.0)
            start = k * HORIZON  # the reset observation is the root observation there
            assert first == pytest.approx(roll["observation"][env_i, start, 0].item())
            assert last == pytest.approx(roll["next", "observation"][env_i, t, 0].item())
            assert ret == pytest.approx(roll["next", RETURN_KEY][env_i, t, 0].item())


def test_partial_resets_keep_each_envs_episode_separate():
    # two envs with different horizons end (and are reset) at different steps
    makers = [functools.partial(GymEnv, "Pendulum-v1", max_episode_steps=h) for h in (3, 4)]
    fn = OutcomeFunction(_traj_summary, dim=6, name="summary")
    env = TransformedEnv(SerialEnv(2, makers), ActiveRewardTransform(fn, outcome_dim=6))
    env.set_seed(0)
    roll = env.rollout(12, policy=zero_policy, break_when_any_done=False)
    done = roll["next", "done"].squeeze(-1)
    for env_i, horizon in enumerate((3, 4)):
        ends = np.nonzero(done[env_i].numpy())[0].tolist()
        assert ends == [t for t in range(12) if (t + 1) % horizon == 0]
        for t in ends:
            length, n_obs, first, last, _, _ = roll["next", OUTCOME_KEY][env_i, t].tolist()
            assert (length, n_obs) == (horizon, horizon + 1)
            start = t + 1 - horizon
            assert first == pytest.approx(roll["observation"][env_i, start, 0].item())
            assert last == pytest.approx(roll["next", "observation"][env_i, t, 0].item())


# ------------------------------------------------------------- relabel
def _check_relabelled(batch, spy, result, before_done):
    done = batch["next", "done"].squeeze(-1)
    assert torch.equal(done, before_done)
    reward = batch["next", "reward"].squeeze(-1)
    assert torch.all(reward[~done] == 0)
    n_done = int(done.sum())
    assert n_done >= 2
    assert len(spy.calls) == 1 and len(spy.calls[0]) == n_done
    assert len(result.episodes) == n_done
    outcomes = batch["next", OUTCOME_KEY][done]
    np.testing.assert_array_equal(np.stack([ep.outcome for ep in spy.calls[0]]), outcomes.numpy())
    by_hand = spy.reward(outcomes.numpy()).to(reward.dtype)
    torch.testing.assert_close(reward[done], by_hand)
    returns = batch["next", RETURN_KEY][done].squeeze(-1).tolist()
    assert [ep.true_return for ep in result.episodes] == pytest.approx(returns)
    assert len({ep.episode_id for ep in result.episodes}) == n_done


def test_relabel_sync_collector_batch_with_a_live_learner():
    collector = Collector(
        make_worker_env, policy=None, frames_per_batch=3 * HORIZON, total_frames=3 * HORIZON
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (3 * HORIZON,)
    assert torch.all(batch["next", "reward"] == 0)  # the workers compute outcomes only
    spy = SpyLearner(live_learner(2))
    done = batch["next", "done"].squeeze(-1).clone()
    result = relabel(batch, spy)
    _check_relabelled(batch, spy, result, done)
    assert len(result.queries) >= 1  # the prior is uncertain: the learner asked


def test_relabel_sync_collector_over_a_parallel_env():
    env = ParallelEnv(2, make_worker_env, mp_start_method="fork")
    collector = Collector(env, policy=None, frames_per_batch=4 * HORIZON, total_frames=4 * HORIZON)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (2, 2 * HORIZON)
    spy = SpyLearner(frozen_learner(2))
    done = batch["next", "done"].squeeze(-1).clone()
    result = relabel(batch, spy)
    _check_relabelled(batch, spy, result, done)
    assert result.episodes[0].info["index"] == (0, HORIZON - 1)


def test_relabel_multi_sync_collector_batch():
    collector = MultiSyncCollector(
        [make_worker_env, make_worker_env],
        policy=None,
        frames_per_batch=4 * HORIZON,
        total_frames=4 * HORIZON,
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (2, 2 * HORIZON)  # stacked per worker
    spy = SpyLearner(frozen_learner(2))
    done = batch["next", "done"].squeeze(-1).clone()
    result = relabel(batch, spy)
    _check_relabelled(batch, spy, result, done)


def test_forward_relabels_without_updating():
    learner = frozen_learner(2)
    env = TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2), learner))
    roll = env.rollout(2 * HORIZON, policy=zero_policy, break_when_any_done=False)
    expected = roll["next", "reward"].clone()
    roll["next", "reward"] = torch.full_like(expected, 7.0)
    before = learner.iteration
    env.transform.forward(roll)
    assert learner.iteration == before
    torch.testing.assert_close(roll["next", "reward"], expected)


def test_relabel_with_no_finished_episode_writes_zeros_and_skips_update():
    env = make_worker_env()
    roll = env.rollout(HORIZON - 1, policy=zero_policy)
    roll["next", "reward"] = torch.ones_like(roll["next", "reward"])
    spy = SpyLearner(frozen_learner(2))
    result = relabel(roll, spy)
    assert result.episodes == [] and spy.calls == [] and result.rewards.shape == (0,)
    assert torch.all(roll["next", "reward"] == 0)


# ----------------------------------------------------------- keys it cannot find
def _four_step_env(transform: ActiveRewardTransform) -> TransformedEnv:
    return TransformedEnv(GymEnv("Pendulum-v1", max_episode_steps=4), transform)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"outcome_fn": 5}, r"^outcome_fn: index 5 is out of range .* 3 entries"),
        ({"outcome_fn": slice(5, 9)}, r"^outcome_fn: index slice\(5, 9, None\) selects no"),
        ({"action_key": "act"}, r"^action_key: 'act' is not in the step's tensordict"),
        ({"reward_key": "rew"}, r"^reward_key: 'rew' is not in the env's reward spec"),
        ({"done_key": "finished"}, r"^done_key: 'finished' is not in the step's tensordict"),
        ({"info_keys": ["cost"]}, r"^info_keys: 'cost' is not in the step's tensordict"),
    ],
)
def test_a_key_or_index_the_env_lacks_is_refused_naming_its_argument(kwargs, message):
    """A wrong action_key gave every episode no actions (EpisodeLength 0.0 for 4
    steps); the others failed with IndexError/KeyError/AttributeError naming nothing."""
    from arl_wrappers.outcomes import EpisodeLength

    outcome_fn = kwargs.pop("outcome_fn", EpisodeLength())
    env = _four_step_env(ActiveRewardTransform(outcome_fn, **kwargs))
    with pytest.raises(ConfigurationError, match=message):
        env.rollout(4)


def test_episode_length_counts_the_actions():
    from arl_wrappers.outcomes import EpisodeLength

    roll = _four_step_env(ActiveRewardTransform(EpisodeLength())).rollout(4)
    assert roll["next", OUTCOME_KEY][-1].tolist() == [4.0]


@pytest.mark.parametrize("name", ["outcome_key", "done_key", "reward_key"])
def test_relabel_refuses_a_key_the_batch_lacks_naming_it(name):
    batch = _four_step_env(ActiveRewardTransform(slice(0, 3))).rollout(4)
    with pytest.raises(ConfigurationError, match=rf"^{name}: \('next', 'typo'\) is not in the"):
        relabel(batch, frozen_learner(3), **{name: ("next", "typo")})


def test_ray_collector_refuses_max_frames_per_traj():
    pytest.importorskip("ray")
    from arl_wrappers.torchrl_ray import ray_collector

    with pytest.raises(ConfigurationError, match=r"^max_frames_per_traj: ends episodes after"):
        ray_collector(base_env, slice(0, 2), frames_per_batch=10, max_frames_per_traj=8)


def test_an_index_outcome_needs_no_action_key():
    """An index into the final observation reads no action: an env whose action sits
    under another key (nested, multi-agent) works without naming it."""
    env = _four_step_env(ActiveRewardTransform(slice(0, 2), action_key=("agents", "action")))
    roll = env.rollout(4)
    np.testing.assert_array_equal(
        roll["next", OUTCOME_KEY][-1].numpy(), roll["next", "observation"][-1, :2].double().numpy()
    )


@pytest.mark.parametrize("no_limit", [0, -1, None])
def test_ray_collector_takes_torchrls_no_limit_values(no_limit):
    pytest.importorskip("ray")
    from arl_wrappers.torchrl_ray import ray_collector

    with pytest.raises(ConfigurationError, match=r"^num_workers"):  # past the limit's check
        ray_collector(
            base_env, slice(0, 2), frames_per_batch=10, max_frames_per_traj=no_limit, num_workers=0
        )
