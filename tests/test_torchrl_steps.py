"""ActiveRewardTransform / relabel with a StepRewardModel: step features ψ_t recorded at
every step, a per-step reward μ_f(ψ_t) (+ the episode offset at the last step), episodes
with steps handed to the learner, and the outcome-GP paths untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

import gymnasium as gym  # noqa: E402
from _learners import SpyLearner, frozen_learner  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import (  # noqa: E402
    Compose,
    DTypeCastTransform,
    GymEnv,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs  # noqa: E402

import arl_wrappers as arl  # noqa: E402
from arl_wrappers.errors import ConfigurationError, ShapeError  # noqa: E402
from arl_wrappers.step_features import (  # noqa: E402
    FlatStepFeatures,
    StepFeatures,
    StepFunction,
)
from arl_wrappers.step_model import StepRewardModel  # noqa: E402
from arl_wrappers.torchrl import (  # noqa: E402
    OUTCOME_KEY,
    RETURN_KEY,
    STEP_COUNT_KEY,
    STEP_KEY,
    ActiveRewardTransform,
    GymStepFeatures,
    SpecStepFeatures,
    relabel,
)

HORIZON = 5
P = 4  # Pendulum: (cos θ, sin θ, θ̇) and the torque


def step_learner(seed: int = 0) -> arl.ActiveRewardLearner:
    """A frozen step-model learner (fixed ratings and hypers, no queries, no refit)."""
    rng = np.random.default_rng(seed)
    model = StepRewardModel(step_dim=P, standardize=True, scale_outcomes=False)
    episodes = [rng.normal(size=(HORIZON, P)) for _ in range(6)]
    model.add(episodes, np.array([e[:, 0].sum() + 3.0 for e in episodes]))
    model.set_hyperparameters(lengthscale=1.0, outputscale=1.0, noise=0.01)
    oracle = arl.NoisyOracle(lambda ep: 0.0, noise_std=0.0, seed=0)
    learner = arl.ActiveRewardLearner(model, oracle, max_queries=0, refit=False)
    assert learner.per_step
    return learner


def live_step_learner(seed: int = 0) -> arl.ActiveRewardLearner:
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=seed)
    model = StepRewardModel(step_dim=P, n_restarts=1, max_iter=50, seed=seed)
    return arl.ActiveRewardLearner(model, oracle)


def base_env() -> GymEnv:
    return GymEnv("Pendulum-v1", max_episode_steps=HORIZON)


def float64_reward_env(transform: ActiveRewardTransform) -> TransformedEnv:
    """Pendulum whose reward entry is float64 before the transform (exact comparisons)."""
    cast = DTypeCastTransform(torch.float32, torch.float64, in_keys=["reward"])
    return TransformedEnv(base_env(), Compose(cast, transform))


def make_step_worker() -> TransformedEnv:
    """Module level (picklable): an outcome-only worker env recording step features."""
    return TransformedEnv(base_env(), ActiveRewardTransform(step_features=True))


def random_policy(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        td.set("action", 4 * torch.rand(*td.batch_size, 1, generator=gen) - 2)
        return td

    return policy


def zero_policy(td):
    td.set("action", torch.zeros(*td.batch_size, 1))
    return td


def expected_rewards(learner, roll) -> np.ndarray:
    """μ_f(ψ_t) of the recorded ψ, plus the episode offset at done steps (float64)."""
    psi = roll["next", STEP_KEY]
    flat = psi.reshape(-1, psi.shape[-1]).numpy()
    r = learner.step_reward(flat).reshape(psi.shape[:-1])
    done = roll["next", "done"].squeeze(-1).numpy()
    return r + np.where(done, learner.model.episode_offset, 0.0)


# --------------------------------------------------------------- features
def test_specs_and_default_features_from_the_gym_spaces():
    learner = step_learner()
    env = TransformedEnv(base_env(), ActiveRewardTransform(learner=learner))
    check_env_specs(env, seed=0)
    spec = env.observation_spec
    assert spec[STEP_KEY].shape == (P,) and spec[STEP_KEY].dtype == torch.float64
    assert spec[STEP_COUNT_KEY].shape == (1,) and spec[STEP_COUNT_KEY].dtype == torch.int64
    assert spec[OUTCOME_KEY].shape == (P,)  # no outcome function: the mean of the steps
    assert isinstance(env.transform.step_features, GymStepFeatures)
    assert env.transform.step_dim == P


def test_psi_is_flat_step_features_of_obs_and_action():
    env = TransformedEnv(base_env(), ActiveRewardTransform(learner=step_learner()))
    env.set_seed(0)
    roll = env.rollout(2 * HORIZON + 2, policy=random_policy(), break_when_any_done=False)
    flat = FlatStepFeatures.for_env(gym.make("Pendulum-v1"))
    psi = roll["next", STEP_KEY]
    assert psi.shape == (2 * HORIZON + 2, P) and psi.dtype == torch.float64
    for t in range(psi.shape[0]):
        by_hand = flat(
            roll["observation"][t].numpy(),
            roll["action"][t].numpy(),
            roll["next", "observation"][t].numpy(),
        )
        np.testing.assert_array_equal(psi[t].numpy(), by_hand)
    counts = roll["next", STEP_COUNT_KEY].squeeze(-1).tolist()
    assert counts == [t % HORIZON + 1 for t in range(2 * HORIZON + 2)]


def test_spec_features_outside_a_batched_env_and_discrete_actions():
    # outside a SerialEnv the gym spaces are not reachable: the specs are flattened
    env = TransformedEnv(SerialEnv(2, base_env), ActiveRewardTransform(learner=step_learner()))
    check_env_specs(env, seed=0)
    assert isinstance(env.transform.step_features, SpecStepFeatures)
    roll = env.rollout(HORIZON + 1, policy=random_policy(), break_when_any_done=False)
    psi = roll["next", STEP_KEY]
    assert psi.shape == (2, HORIZON + 1, P)
    by_hand = torch.cat([roll["observation"], roll["action"]], -1).double()
    torch.testing.assert_close(psi, by_hand, rtol=0, atol=0)

    # CartPole: a one-hot action in the tensordict, Discrete(2) in the gym space
    cart = TransformedEnv(GymEnv("CartPole-v1"), ActiveRewardTransform(step_features=True))
    check_env_specs(cart, seed=0)
    roll = cart.rollout(4)
    flat = FlatStepFeatures.for_env(gym.make("CartPole-v1"))
    for t in range(roll.batch_size[0]):
        action = int(roll["action"][t].argmax())
        by_hand = flat(roll["observation"][t].numpy(), action, None)
        np.testing.assert_array_equal(roll["next", STEP_KEY][t].numpy(), by_hand)


def test_a_user_function_without_dim_is_probed():
    fn = StepFunction(lambda o, a, n: np.concatenate([o, a, n - o]))
    env = TransformedEnv(base_env(), ActiveRewardTransform(step_features=fn))
    assert env.observation_spec[STEP_KEY].shape == (7,)
    roll = env.rollout(3, policy=random_policy())
    obs, nxt = roll["observation"].double(), roll["next", "observation"].double()
    by_hand = torch.cat([obs, roll["action"].double(), nxt - obs], -1)
    torch.testing.assert_close(roll["next", STEP_KEY], by_hand)


# ---------------------------------------------------------------- rewards
def test_transform_reward_is_the_step_reward_of_the_recorded_psi():
    learner = step_learner()
    env = float64_reward_env(ActiveRewardTransform(learner=learner))
    env.set_seed(0)
    roll = env.rollout(2 * HORIZON + 2, policy=random_policy(), break_when_any_done=False)
    reward = roll["next", "reward"].squeeze(-1)
    assert reward.dtype == torch.float64
    done = roll["next", "done"].squeeze(-1)
    assert done.tolist() == [(t + 1) % HORIZON == 0 for t in range(2 * HORIZON + 2)]
    expected = expected_rewards(learner, roll)
    np.testing.assert_allclose(reward.numpy(), expected, rtol=0, atol=1e-10)
    # the offset sits at the done steps only
    plain = learner.step_reward(roll["next", STEP_KEY].numpy())
    np.testing.assert_allclose(reward[~done].numpy(), plain[~done.numpy()], rtol=0, atol=1e-10)
    offset = learner.model.episode_offset
    np.testing.assert_allclose(
        reward[done].numpy() - plain[done.numpy()], offset, rtol=0, atol=1e-10
    )

    # the env's own float32 reward: the same values, cast to the reward's dtype
    env32 = TransformedEnv(base_env(), ActiveRewardTransform(learner=learner))
    env32.set_seed(0)
    roll32 = env32.rollout(2 * HORIZON + 2, policy=random_policy(), break_when_any_done=False)
    r32 = roll32["next", "reward"].squeeze(-1)
    assert r32.dtype == torch.float32
    torch.testing.assert_close(
        r32, torch.from_numpy(expected_rewards(learner, roll32)).float(), rtol=0, atol=1e-10
    )


def test_the_episode_offset_is_added_at_the_last_step_only(monkeypatch):
    # the model's offset is whatever it is (0 when the prior constant is per step);
    # pin it to 2.5 to see where the transform and relabel put it
    monkeypatch.setattr(StepRewardModel, "episode_offset", property(lambda self: 2.5))
    learner = step_learner()
    assert learner.model.episode_offset == 2.5
    env = float64_reward_env(ActiveRewardTransform(learner=learner))
    env.set_seed(4)
    roll = env.rollout(2 * HORIZON + 1, policy=random_policy(4), break_when_any_done=False)
    reward = roll["next", "reward"].squeeze(-1).numpy()
    done = roll["next", "done"].squeeze(-1).numpy()
    plain = learner.step_reward(roll["next", STEP_KEY].numpy())
    np.testing.assert_allclose(reward - plain, np.where(done, 2.5, 0.0), rtol=0, atol=1e-10)
    expected = roll["next", "reward"].clone()
    roll["next", "reward"] = torch.zeros_like(expected)
    relabel(roll, learner, update=False)
    torch.testing.assert_close(roll["next", "reward"], expected, rtol=0, atol=1e-10)


def test_episode_sums_of_the_rewards_are_the_predicted_ratings():
    learner = step_learner()
    transform = ActiveRewardTransform(learner=learner)
    env = float64_reward_env(transform)
    env.set_seed(1)
    steps = 3 * HORIZON
    roll = env.rollout(steps, policy=random_policy(1), break_when_any_done=False)
    episodes = transform.pop_episodes()
    assert len(episodes) == 3 and transform.pop_episodes() == []
    reward = roll["next", "reward"].squeeze(-1).numpy()
    psi = roll["next", STEP_KEY].numpy()
    returns = roll["next", RETURN_KEY].squeeze(-1)[roll["next", "done"].squeeze(-1)]
    for k, ep in enumerate(episodes):
        span = slice(k * HORIZON, (k + 1) * HORIZON)
        assert ep.steps.shape == (HORIZON, P)
        np.testing.assert_array_equal(ep.steps, psi[span])
        np.testing.assert_allclose(ep.outcome, psi[span].mean(0), rtol=0, atol=1e-12)
        assert ep.true_return == pytest.approx(float(returns[k]))
        predicted = learner.rewards_for([ep])[0]
        assert reward[span].sum() == pytest.approx(predicted, rel=1e-9, abs=1e-9)
        np.testing.assert_allclose(
            learner.step_rewards([ep])[0], reward[span], rtol=1e-9, atol=1e-9
        )
    assert len({ep.episode_id for ep in episodes}) == 3


def test_outcome_only_worker_records_psi_with_zero_reward():
    env = make_step_worker()
    roll = env.rollout(HORIZON + 1, policy=random_policy(), break_when_any_done=False)
    assert torch.all(roll["next", "reward"] == 0)
    assert torch.all(roll["next", STEP_KEY].abs().sum(-1) > 0)
    episodes = env.transform.pop_episodes()
    assert len(episodes) == 1 and episodes[0].steps.shape == (HORIZON, P)


# ---------------------------------------------------------------- relabel
def test_relabel_equals_the_transform_rewards_and_forward_does_too():
    learner = step_learner()
    env = float64_reward_env(ActiveRewardTransform(learner=learner))
    env.set_seed(2)
    roll = env.rollout(2 * HORIZON, policy=random_policy(2), break_when_any_done=False)
    expected = roll["next", "reward"].clone()
    roll["next", "reward"] = torch.full_like(expected, 7.0)
    before = learner.iteration
    result = relabel(roll, learner, update=False)
    assert learner.iteration == before and result.queries == [] and result.partial == 0
    torch.testing.assert_close(roll["next", "reward"], expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(result.step_rewards, expected.squeeze(-1), rtol=0, atol=1e-10)
    assert [ep.steps.shape for ep in result.episodes] == [(HORIZON, P)] * 2
    np.testing.assert_allclose(
        result.rewards.numpy(), learner.rewards_for(result.episodes), rtol=1e-9, atol=1e-9
    )
    roll["next", "reward"] = torch.full_like(expected, 7.0)
    env.transform[-1].forward(roll)
    torch.testing.assert_close(roll["next", "reward"], expected, rtol=0, atol=1e-10)


def test_relabel_collector_batch_hands_the_learner_episodes_with_steps():
    env = SerialEnv(2, make_step_worker)
    collector = Collector(env, policy=None, frames_per_batch=4 * HORIZON, total_frames=4 * HORIZON)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (2, 2 * HORIZON)
    assert torch.all(batch["next", "reward"] == 0)  # the workers compute ψ only
    spy = SpyLearner(live_step_learner())
    result = relabel(batch, spy)
    assert len(spy.calls) == 1 and len(spy.calls[0]) == 4 and result.partial == 0
    psi = batch["next", STEP_KEY]
    for ep in spy.calls[0]:
        row, t = ep.info["index"]
        assert ep.steps.shape == (HORIZON, P)
        np.testing.assert_array_equal(ep.steps, psi[row, t - HORIZON + 1 : t + 1].numpy())
    assert len(result.queries) >= 1  # the prior is uncertain: the learner asked
    reward = batch["next", "reward"].squeeze(-1)
    torch.testing.assert_close(
        reward, torch.from_numpy(expected_rewards(spy.inner, batch)).float(), rtol=0, atol=1e-10
    )
    np.testing.assert_allclose(
        result.rewards.numpy(), spy.inner.rewards_for(result.episodes), rtol=1e-8, atol=1e-8
    )


def test_relabel_skips_episodes_that_began_before_the_batch():
    learner = step_learner()
    env = float64_reward_env(ActiveRewardTransform(learner=learner))
    env.set_seed(3)
    roll = env.rollout(2 * HORIZON, policy=random_policy(3), break_when_any_done=False)
    expected = roll["next", "reward"].clone()
    tail = roll[2:].clone()  # the first episode's head is in an earlier batch
    spy = SpyLearner(learner)
    result = relabel(tail, spy)
    assert result.partial == 1 and len(result.episodes) == 1
    assert len(spy.calls) == 1 and spy.calls[0][0].steps.shape == (HORIZON, P)
    torch.testing.assert_close(tail["next", "reward"], expected[2:], rtol=0, atol=1e-10)

    head = roll[: HORIZON - 1].clone()  # no episode ends: rewards per step, no update
    spy = SpyLearner(learner)
    result = relabel(head, spy)
    assert result.episodes == [] and spy.calls == [] and result.rewards.shape == (0,)
    torch.testing.assert_close(head["next", "reward"], expected[: HORIZON - 1], rtol=0, atol=1e-10)


# ------------------------------------------------------- outcome GP intact
def test_outcome_gp_mode_is_unchanged():
    learner = frozen_learner(2)
    env = TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2), learner))
    assert STEP_KEY not in env.observation_spec
    env.set_seed(0)
    roll = env.rollout(2 * HORIZON, policy=zero_policy, break_when_any_done=False)
    assert STEP_KEY not in roll["next"]
    assert env.transform.pop_episodes()[0].steps is None

    # recording ψ next to an outcome GP changes neither the outcomes nor the rewards
    with_steps = TransformedEnv(
        base_env(), ActiveRewardTransform(slice(0, 2), learner, step_features=True)
    )
    with_steps.set_seed(0)
    roll2 = with_steps.rollout(2 * HORIZON, policy=zero_policy, break_when_any_done=False)
    assert roll2["next", STEP_KEY].shape == (2 * HORIZON, P)
    for key in ("reward", OUTCOME_KEY, RETURN_KEY):
        torch.testing.assert_close(roll2["next", key], roll["next", key], rtol=0, atol=0)
    done = roll2["next", "done"].squeeze(-1)
    result = relabel(roll2, learner, update=False)
    assert result.step_rewards is None and result.partial == 0
    assert all(ep.steps is None for ep in result.episodes)
    torch.testing.assert_close(roll2["next", "reward"], roll["next", "reward"])
    assert torch.all(roll2["next", "reward"].squeeze(-1)[~done] == 0)


# ----------------------------------------------------------------- refusals
@pytest.mark.parametrize("bad", [5, "flat", False, 1.5])
def test_bad_step_features_are_refused(bad):
    with pytest.raises(ConfigurationError, match="step_features"):
        ActiveRewardTransform(step_features=bad)


def test_other_refusals_name_their_argument():
    with pytest.raises(ConfigurationError, match="outcome_fn"):
        ActiveRewardTransform()  # neither an outcome function nor step features
    with pytest.raises(ShapeError, match="step_features"):  # p = 3 vs the model's 4
        ActiveRewardTransform(
            learner=step_learner(), step_features=StepFunction(lambda o, a, n: o, dim=3)
        )

    class BadDim(StepFeatures):
        dim = 0

        def __call__(self, obs, action, next_obs):
            return obs

    with pytest.raises(ConfigurationError, match="step_features"):
        ActiveRewardTransform(step_features=BadDim())
    # no action entry to build the default features from
    env = TransformedEnv(base_env(), ActiveRewardTransform(step_features=True, action_key="act"))
    with pytest.raises(ConfigurationError, match="step_features"):
        _ = env.observation_spec
    # a function returning the wrong length at a step
    fn = StepFunction(lambda o, a, n: np.zeros(3 if np.any(a) else 4), dim=4)
    env = TransformedEnv(base_env(), ActiveRewardTransform(step_features=fn))
    with pytest.raises(ShapeError, match="step_features"):
        env.rollout(2, policy=random_policy())
    # relabelling for a step model needs the step features in the batch
    roll = TransformedEnv(base_env(), ActiveRewardTransform(slice(0, 2))).rollout(HORIZON)
    with pytest.raises(ConfigurationError, match="step_key"):
        relabel(roll, step_learner())


# ------------------------------------------- workers with their own trajectory ids
def _two_workers_batches(frames: int, n_batches: int) -> list[list]:
    """Batches of two independent collectors (each numbers its trajectories from 0, as
    every Ray worker does), per batch one sub-batch of ``frames`` steps per worker."""
    out = []
    collectors = []
    for w in range(2):
        env = make_step_worker()
        env.set_seed(10 + w)
        collectors.append(
            Collector(
                env,
                policy=random_policy(w),
                frames_per_batch=frames,
                total_frames=frames * n_batches,
            )
        )
    try:
        for pair in zip(*collectors, strict=True):
            out.append([b.clone() for b in pair])
    finally:
        for c in collectors:
            c.shutdown()
    return out


def _true_episodes(batches: list[list], worker: int) -> list[np.ndarray]:
    """Worker ``worker``'s episodes, by hand: its timeline cut after each done step."""
    steps = torch.cat([b[worker]["next", STEP_KEY] for b in batches]).numpy()
    done = torch.cat([b[worker]["next", "done"] for b in batches]).reshape(-1).numpy()
    ends = np.flatnonzero(done)
    starts = np.concatenate([[0], ends[:-1] + 1])
    return [steps[a : e + 1] for a, e in zip(starts, ends, strict=True)]


@pytest.mark.parametrize("stacked", [True, False], ids=["sync-stacked", "async-one-at-a-time"])
def test_carry_keeps_each_workers_episodes_apart_when_trajectory_ids_repeat(stacked):
    """Ray's workers each number their trajectories 0, 1, ...: grouped by those ids, an
    episode spanning two batches was completed with the other worker's steps (sync) or
    every spanning episode dropped (async). Grouped by the transform's episode ids,
    each handed episode is one worker's, step for step."""
    frames = 2 * HORIZON - 4  # 6 steps per batch: episodes of 5 span batches
    batches = _two_workers_batches(frames, 4)
    assert batches[0][0]["collector", "traj_ids"][0] == batches[0][1]["collector", "traj_ids"][0]
    spy = SpyLearner(step_learner())
    carry: dict = {}
    handed, partial = [], 0
    for pair in batches:
        for b in [torch.stack(pair)] if stacked else pair:
            result = relabel(b, spy, carry=carry, update=True)
            handed += result.episodes
            partial += result.partial
    truth = _true_episodes(batches, 0) + _true_episodes(batches, 1)
    assert partial == 0 and len(handed) == len(truth) == 8
    got = sorted(ep.steps.tobytes() for ep in handed)
    assert got == sorted(t.tobytes() for t in truth)
    assert all(ep.steps.shape == (HORIZON, P) for ep in handed)
