"""Dense per-step rewards of a StepRewardModel in the Gymnasium wrappers and the SB3
callback: ψ_t recorded by OutcomeWrapper(step_features=...), the reward μ_f(ψ_t) of
ActiveRewardWrapper, and ActiveRewardCallback(reward="dense") relabelling every cell of
PPO's rollout buffer and every stored row of SAC's replay buffer (against references
computed here from ψ captured independently of the callback's own bookkeeping)."""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env

import arl_wrappers as arl
from arl_wrappers import ActiveRewardCallback, ActiveRewardWrapper, OutcomeWrapper
from arl_wrappers.acquisition import Random
from arl_wrappers.errors import ConfigurationError, ShapeError
from arl_wrappers.outcomes import FinalObservation
from arl_wrappers.step_features import FlatStepFeatures, StepFunction
from arl_wrappers.wrappers import EPISODE_KEY, STEP_KEY


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # tiny GPs and networks on a busy 2-core machine: one thread is faster and steadier
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def small() -> dict[str, Any]:
    """Tiny networks (a fresh dict each time: SB3 adds keys to policy_kwargs)."""
    return {"net_arch": [16]}


def oracle() -> arl.NoisyOracle:
    return arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0)


def step_learner(model: arl.StepRewardModel | None = None, **kwargs: Any):
    model = model if model is not None else arl.StepRewardModel(seed=0, n_restarts=1, max_iter=50)
    return arl.ActiveRewardLearner(model, oracle(), **kwargs)


class OffsetStepModel(arl.StepRewardModel):
    """A step model with an episode-level constant: integrations must add it at the end."""

    OFFSET = 0.375

    @property
    def episode_offset(self) -> float:
        return self.OFFSET


def run_episode(env: gym.Env, seed: int):
    """One episode with seeded random actions: (obs before each step, actions, rewards,
    infos)."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    before, acts, rewards, infos = [], [], [], []
    done = False
    while not done:
        a = env.action_space.sample()
        before.append(np.array(obs, copy=True))
        acts.append(a)
        obs, r, terminated, truncated, info = env.step(a)
        rewards.append(float(r))
        infos.append(info)
        done = terminated or truncated
    return before, acts, rewards, infos


# ----------------------------------------------------- 1. OutcomeWrapper steps
def test_flat_step_features_cartpole_discrete_one_hot():
    env = OutcomeWrapper(gym.make("CartPole-v1", max_episode_steps=30), step_features="flat")
    assert isinstance(env.step_features, FlatStepFeatures)
    assert env.step_dim == 6 and env.outcome_dim == 6  # 4 obs + one-hot of 2 actions
    before, acts, rewards, infos = run_episode(env, seed=3)
    pairs = zip(before, acts, strict=True)
    hand = np.stack([np.concatenate([o.astype(np.float64), np.eye(2)[int(a)]]) for o, a in pairs])
    got = np.stack([info[STEP_KEY] for info in infos])
    assert got.dtype == np.float64 and got.shape == (len(acts), 6)
    np.testing.assert_array_equal(got, hand)
    assert set(np.unique(got[:, 4:])) == {0.0, 1.0} and np.all(got[:, 4:].sum(1) == 1.0)
    assert all(r == 0.0 for r in rewards)  # the agent does not see the task reward
    episode = infos[-1][EPISODE_KEY]
    assert all(EPISODE_KEY not in info for info in infos[:-1])
    np.testing.assert_array_equal(episode.steps, hand)
    np.testing.assert_allclose(episode.outcome, hand.mean(axis=0), rtol=0, atol=1e-15)
    assert episode.info["length"] == len(acts) == episode.steps.shape[0]


def test_flat_step_features_pendulum_box():
    env = OutcomeWrapper(gym.make("Pendulum-v1", max_episode_steps=9), step_features="flat")
    assert env.step_dim == 4
    before, acts, _, infos = run_episode(env, seed=1)
    assert len(acts) == 9
    hand = np.stack(
        [
            np.concatenate([o.astype(np.float64), np.asarray(a, np.float64)])
            for o, a in zip(before, acts, strict=True)
        ]
    )
    np.testing.assert_array_equal(np.stack([i[STEP_KEY] for i in infos]), hand)
    episode = infos[-1][EPISODE_KEY]
    np.testing.assert_array_equal(episode.steps, hand)
    np.testing.assert_allclose(episode.outcome, hand.mean(axis=0), rtol=0, atol=1e-15)
    # ψ_t is the observation *before* the step: ψ_{t+1}[:3] is the obs after step t
    traj = episode.trajectory
    np.testing.assert_array_equal(hand[1:, :3], np.stack(traj.observations[1:-1]))
    # a second episode starts a fresh step record
    _, acts2, _, infos2 = run_episode(env, seed=2)
    assert infos2[-1][EPISODE_KEY].steps.shape == (len(acts2), 4)


def test_user_step_function_and_outcome_fn_together():
    fn = StepFunction(lambda o, a, n: [o[0], n[0] - o[0], float(a)], dim=3, name="dx")
    env = OutcomeWrapper(
        gym.make("CartPole-v1", max_episode_steps=12),
        FinalObservation(index=[0, 2]),
        step_features=fn,
    )
    assert env.step_dim == 3 and env.outcome_dim == 2
    before, acts, _, infos = run_episode(env, seed=0)
    after = infos[-1][EPISODE_KEY].trajectory.observations[1:]
    triples = zip(before, acts, after, strict=True)
    hand = np.array([[o[0], n[0] - o[0], float(a)] for o, a, n in triples])
    np.testing.assert_allclose(np.stack([i[STEP_KEY] for i in infos]), hand, rtol=0, atol=0)
    episode = infos[-1][EPISODE_KEY]
    np.testing.assert_array_equal(episode.steps, hand)
    # the outcome comes from outcome_fn when there is one, not from the step features
    np.testing.assert_allclose(episode.outcome, after[-1][[0, 2]], rtol=1e-7)

    # a plain callable: the dimension is learnt from the first step
    plain = OutcomeWrapper(
        gym.make("CartPole-v1", max_episode_steps=5), step_features=lambda o, a, n: o[:2]
    )
    assert plain.step_dim is None
    _, _, _, infos = run_episode(plain, seed=0)
    assert plain.step_dim == 2 and infos[-1][EPISODE_KEY].steps.shape == (len(infos), 2)

    # a StepFunction that returns another length than it declares
    liar = OutcomeWrapper(
        gym.make("CartPole-v1"), step_features=StepFunction(lambda o, a, n: o[:3], dim=4)
    )
    liar.reset(seed=0)
    with pytest.raises(ShapeError, match=r"^step_features: .*3 entries, expected 4"):
        liar.step(0)


class InPlaceEnv(gym.Env):
    """Returns the same float64 observation array at every step, updated in place (as
    some envs do), and accepts the caller's reused action array."""

    observation_space = gym.spaces.Box(-100.0, 100.0, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.buf, self.t = np.zeros(2), 0
        return self.buf, {}

    def step(self, action):
        self.t += 1
        self.buf[:] = [self.t, -self.t]
        return self.buf, 0.0, False, self.t >= 4, {}


def test_step_features_keep_each_steps_values_when_arrays_are_reused():
    """Regression: ψ_t that is (a view of) next_obs or the action must not change when
    the env or the caller later updates those arrays in place."""
    env = OutcomeWrapper(InPlaceEnv(), step_features=lambda o, a, n: np.concatenate([n, a]))
    ident = OutcomeWrapper(InPlaceEnv(), step_features=StepFunction(lambda o, a, n: n, dim=2))
    for wrapped in (env, ident):
        wrapped.reset(seed=0)
        action = np.zeros(1)
        infos = []
        for t in range(4):
            action[:] = 0.1 * t  # the caller's action array, reused
            infos.append(wrapped.step(action)[-1])
        steps = infos[-1][EPISODE_KEY].steps
        hand = np.array([[t + 1.0, -(t + 1.0), 0.1 * t] for t in range(4)])[:, : steps.shape[1]]
        np.testing.assert_array_equal(steps, hand)
        np.testing.assert_array_equal(np.stack([i[STEP_KEY] for i in infos]), hand)


@pytest.mark.parametrize("bad", [5, "nope", 1.5, "Flat"])
def test_bad_step_features_are_refused(bad):
    with pytest.raises(ConfigurationError, match=r"^step_features: "):
        OutcomeWrapper(gym.make("CartPole-v1"), step_features=bad)


def test_no_outcome_fn_and_no_step_features_records_the_flat_step_features():
    """The API contract's ``OutcomeWrapper(gym.make("Pendulum-v1"))`` (the SB3 callback
    form, ActiveRewardWrapper's defaults) was refused; it records flat step features."""
    records = []
    for kwargs in ({}, {"step_features": "flat"}):
        env = OutcomeWrapper(gym.make("Pendulum-v1", max_episode_steps=5), **kwargs)
        records.append(run_episode(env, seed=3)[3][-1]["arl_episode"])
    plain, flat = records
    assert plain.steps.shape == (5, 4)
    np.testing.assert_array_equal(plain.steps, flat.steps)
    np.testing.assert_array_equal(plain.outcome, plain.steps.mean(axis=0))


# ------------------------------------------------ 2. ActiveRewardWrapper dense
def fitted_pendulum_model(cls=arl.StepRewardModel, **kwargs: Any) -> arl.StepRewardModel:
    """A StepRewardModel (p = 4: Pendulum's cos θ, sin θ, θ̇ and torque u) fitted on eight
    hand-made episodes rated with Pendulum's own return Σ_t −(θ² + 0.1 θ̇² + 0.001 u²)."""
    rng = np.random.default_rng(0)
    episodes, ratings = [], []
    for t_len in (4, 7, 5, 9, 6, 8, 5, 6):
        theta = rng.uniform(-np.pi, np.pi, t_len)
        dtheta = rng.uniform(-8, 8, t_len)
        torque = rng.uniform(-2, 2, t_len)
        episodes.append(np.stack([np.cos(theta), np.sin(theta), dtheta, torque], axis=1))
        ratings.append(float(np.sum(-(theta**2 + 0.1 * dtheta**2 + 0.001 * torque**2))))
    model = cls(seed=0, **kwargs)
    model.add(episodes, np.array(ratings))
    model.fit()
    return model


def test_active_reward_wrapper_dense_reward_is_step_mean_and_sums_to_the_rating():
    learner = arl.ActiveRewardLearner(fitted_pendulum_model(), oracle())
    env = ActiveRewardWrapper(
        gym.make("Pendulum-v1", max_episode_steps=15), learner=learner, auto_update=False
    )
    assert env.per_step and isinstance(env.step_features, FlatStepFeatures)
    assert env.outcome_fn is None
    for seed in (0, 1):
        before, acts, rewards, infos = run_episode(env, seed=seed)
        rewards = np.array(rewards)
        psi = np.stack([info[STEP_KEY] for info in infos])
        pairs = zip(before, acts, strict=True)
        hand = np.stack([np.concatenate([o, a]).astype(np.float64) for o, a in pairs])
        np.testing.assert_array_equal(psi, hand)
        for r, row in zip(rewards, psi, strict=True):
            assert r == pytest.approx(learner.step_reward(row[None])[0], rel=0, abs=1e-12)
        np.testing.assert_allclose(rewards, learner.step_reward(psi), rtol=0, atol=1e-12)
        assert np.std(rewards) > 1e-3  # a real per-step reward, not a constant
        episode = infos[-1][EPISODE_KEY]
        assert rewards.sum() == pytest.approx(learner.rewards_for([episode])[0], rel=0, abs=1e-8)
        assert rewards.sum() == pytest.approx(
            float(learner.model.mean([episode.steps])[0]), rel=0, abs=1e-8
        )
        np.testing.assert_allclose(learner.step_rewards([episode])[0], rewards, atol=1e-12)
    assert learner.iteration == 0 and env.pending == []  # auto_update=False: frozen


def test_active_reward_wrapper_adds_the_episode_offset_at_the_last_step():
    model = fitted_pendulum_model(OffsetStepModel)
    learner = arl.ActiveRewardLearner(model, oracle())
    env = ActiveRewardWrapper(
        gym.make("Pendulum-v1", max_episode_steps=6), learner=learner, auto_update=False
    )
    _, _, rewards, infos = run_episode(env, seed=4)
    psi = np.stack([info[STEP_KEY] for info in infos])
    expect = learner.step_reward(psi)
    expect[-1] += OffsetStepModel.OFFSET
    np.testing.assert_allclose(rewards, expect, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        rewards, learner.step_rewards([infos[-1][EPISODE_KEY]])[0], rtol=0, atol=1e-12
    )


def test_active_reward_wrapper_dense_with_auto_update():
    """The brief's learner, updated from inside the env: each reward is μ_f(ψ_t) of the
    model as it is at that step (the update runs before the last step's reward)."""
    learner = arl.ActiveRewardLearner(arl.StepRewardModel(seed=0), oracle())
    env = ActiveRewardWrapper(
        gym.make("Pendulum-v1", max_episode_steps=8), learner=learner, update_every=2
    )
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    per_episode: list[list[float]] = [[]]
    expected: list[list[float]] = [[]]
    while len(per_episode) <= 3:
        _, r, terminated, truncated, info = env.step(env.action_space.sample())
        per_episode[-1].append(float(r))
        expected[-1].append(float(learner.step_reward(info[STEP_KEY][None])[0]))
        if terminated or truncated:
            env.reset()
            per_episode.append([])
            expected.append([])
    assert learner.iteration == 1 and learner.total_queries == 1
    for got, want in zip(per_episode[:3], expected[:3], strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # before the first update the model is its (zero) prior; the second episode's last
    # reward already comes from the updated model, as does all of the third episode:
    # with one rating y of a T = 8 episode, μ_f is the per-step prior mean c = y / T
    assert np.all(np.array(per_episode[0]) == 0.0) and np.all(np.array(per_episode[1][:-1]) == 0.0)
    c = learner.logs[0].queries[0].rating / 8
    assert c != 0.0 and per_episode[1][-1] == pytest.approx(c, rel=1e-9)
    np.testing.assert_allclose(per_episode[2], c, rtol=1e-9)


def test_active_reward_wrapper_refusals():
    gp = arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle())
    with pytest.raises(ConfigurationError, match=r"^outcome_fn: "):
        ActiveRewardWrapper(gym.make("Pendulum-v1"), learner=gp)
    with pytest.raises(ConfigurationError, match=r"^step_features: "):
        ActiveRewardWrapper(
            gym.make("Pendulum-v1"), FinalObservation(index=[0, 1]), gp, step_features="flat"
        )
    wrong = step_learner(arl.StepRewardModel(step_dim=7))
    with pytest.raises(ShapeError, match=r"^step_features: .*4 entries.*step_dim=7"):
        ActiveRewardWrapper(gym.make("Pendulum-v1"), learner=wrong)
    with pytest.raises(ConfigurationError, match=r"^step_features: "):
        ActiveRewardWrapper(gym.make("Pendulum-v1"), learner=step_learner(), step_features="nope")


# ------------------------------------------------------------ 3. PPO, on-policy
def step_venv(env_id: str, n_envs: int, max_steps: int, **wrapper_kwargs: Any):
    return make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=0,
        env_kwargs={"max_episode_steps": max_steps},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"step_features": "flat", **wrapper_kwargs},
    )


def values_of(policy, observations: list[Any]) -> np.ndarray:
    obs, _ = policy.obs_to_tensor(np.stack(observations))
    with torch.no_grad():
        return policy.predict_values(obs).numpy().reshape(-1)


class DenseRolloutProbe(ActiveRewardCallback):
    """Captures ψ of every (row, env) cell from the infos (row = its own count of steps
    since the rollout started), the episode ends and truncations, and snapshots the
    buffer around the callback's relabelling."""

    def __init__(self, learner, **kwargs):
        super().__init__(learner, **kwargs)
        self.rollouts: list[dict[str, Any]] = []

    def _on_rollout_start(self) -> None:
        super()._on_rollout_start()
        self.row, self.cells, self.ends = 0, {}, []

    def _on_step(self) -> bool:
        assert int(self.model.rollout_buffer.pos) == self.row
        infos = self.locals["infos"]
        for env, info in enumerate(infos):
            self.cells[(self.row, env)] = np.array(info[STEP_KEY], copy=True)
        for env in np.flatnonzero(self.locals["dones"]):
            info = infos[env]
            self.ends.append(
                dict(
                    row=self.row,
                    env=int(env),
                    truncated=bool(info.get("TimeLimit.truncated", False)),
                    terminal_obs=info.get("terminal_observation"),
                )
            )
        self.row += 1
        return super()._on_step()

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        sb3 = dict(rewards=buf.rewards.copy(), returns=buf.returns.copy())
        super()._on_rollout_end()
        n_steps, n_envs = buf.rewards.shape
        psi = np.stack(
            [np.stack([self.cells[(r, e)] for e in range(n_envs)]) for r in range(n_steps)]
        )
        values = {
            (e["row"], e["env"]): values_of(self.model.policy, [e["terminal_obs"]])[0]
            for e in self.ends
            if e["truncated"]
        }
        self.rollouts.append(
            dict(
                psi=psi,
                step_reward=self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(
                    n_steps, n_envs
                ),
                offset=self.learner.model.episode_offset,
                ends=list(self.ends),
                values=values,
                sb3=sb3,
                buffer=copy.deepcopy(buf),
                last_values=self.locals["values"].clone(),
                dones=self.locals["dones"].copy(),
            )
        )


def expected_dense(snap, gamma: float, bootstrap: bool) -> np.ndarray:
    out = snap["step_reward"].astype(np.float64).copy()
    for end in snap["ends"]:
        out[end["row"], end["env"]] += snap["offset"]
        if bootstrap and end["truncated"]:
            out[end["row"], end["env"]] += gamma * snap["values"][(end["row"], end["env"])]
    return out


@pytest.mark.parametrize(
    "bootstrap, model_cls",
    [(False, arl.StepRewardModel), (True, OffsetStepModel)],
    ids=["no-bootstrap", "bootstrap+offset"],
)
def test_ppo_dense_rollout_rewards_are_step_means_and_gae_is_recomputed(bootstrap, model_cls):
    venv = step_venv("Pendulum-v1", 2, 7)
    learner = step_learner(
        model_cls(seed=0, n_restarts=1, max_iter=50), max_queries_per_iteration=2
    )
    probe = DenseRolloutProbe(learner, bootstrap_truncated=bootstrap)
    assert probe.reward_mode == "dense"
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=16,
        batch_size=32,
        n_epochs=1,
        gamma=0.9,
        gae_lambda=0.8,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(64, callback=probe)  # two rollouts of 16 steps x 2 envs
    assert len(probe.rollouts) == 2 and learner.iteration == 2 and learner.total_queries >= 2
    n_trunc = 0
    for snap in probe.rollouts:
        buf = snap["buffer"]
        # the captured ψ is [obs_t, clip(a_t)] of the very cell it is keyed by
        low, high = venv.action_space.low, venv.action_space.high
        np.testing.assert_array_equal(snap["psi"][..., :3], buf.observations)
        np.testing.assert_array_equal(snap["psi"][..., 3:], np.clip(buf.actions, low, high))
        expect = expected_dense(snap, model.gamma, bootstrap)
        assert np.std(snap["step_reward"]) > 1e-4  # the model moved away from its prior
        np.testing.assert_allclose(buf.rewards, expect, rtol=1e-6, atol=1e-6)
        assert buf.rewards.dtype == np.float32
        truncs = [e for e in snap["ends"] if e["truncated"]]
        n_trunc += len(truncs)
        # SB3's own rewards: 0 from OutcomeWrapper, + γV at the truncations
        sb3_boot = np.zeros_like(expect)
        for e in truncs:
            sb3_boot[e["row"], e["env"]] = model.gamma * snap["values"][(e["row"], e["env"])]
        np.testing.assert_allclose(snap["sb3"]["rewards"], sb3_boot, rtol=1e-5, atol=1e-6)
        # returns/advantages: SB3's GAE on the expected rewards (a fresh copy of the buffer)
        ref = copy.deepcopy(buf)
        ref.rewards[:] = expect.astype(np.float32)
        ref.compute_returns_and_advantage(last_values=snap["last_values"], dones=snap["dones"])
        np.testing.assert_allclose(buf.returns, ref.returns, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(buf.advantages, ref.advantages, rtol=1e-6, atol=1e-6)
        assert not np.allclose(buf.returns, snap["sb3"]["returns"], atol=1e-3)  # recomputed
    assert n_trunc == 8  # ends at rows 6, 13 (rollout 1) and 4, 11 (rollout 2), per env


def test_dense_callback_refusals_and_missing_step_features():
    with pytest.raises(ConfigurationError, match=r"^reward: .*'sparse'"):
        ActiveRewardCallback(step_learner(), reward="sparse")
    with pytest.raises(ConfigurationError, match=r"^reward: .*'uniform'"):
        ActiveRewardCallback(step_learner(), reward="uniform")
    gp = arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle())
    with pytest.raises(ConfigurationError, match=r"^reward: .*'dense'.*GPRewardModel"):
        ActiveRewardCallback(gp, reward="dense")
    assert ActiveRewardCallback(gp).reward_mode == "sparse"
    assert ActiveRewardCallback(step_learner()).reward_mode == "dense"
    # OutcomeWrapper without step_features: no info["arl_step"] for the step model
    venv = make_vec_env(
        "Pendulum-v1",
        n_envs=1,
        seed=0,
        env_kwargs={"max_episode_steps": 5},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"outcome_fn": FinalObservation(index=[0, 1])},
    )
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, policy_kwargs=small())
    with pytest.raises(ConfigurationError, match=r"^env: sub-env 0 gave no info\['arl_step'\]"):
        model.learn(8, callback=ActiveRewardCallback(step_learner()))


# ----------------------------------------------------------- 4. SAC, off-policy
class DenseReplayProbe(ActiveRewardCallback):
    """Captures ψ of each replay row from the infos (row = its own step count modulo the
    buffer size) and checks, at every on_rollout_end, the rows just written (between
    refits) or all rows (after a refit) against the current model."""

    def __init__(self, learner, **kwargs):
        super().__init__(learner, **kwargs)
        self.psi_rows: dict[int, np.ndarray] = {}
        self.t = 0
        self.unwritten: list[int] = []
        self.refits: list[dict[str, Any]] = []
        self.between = 0
        self.end_cells: set[tuple[int, int]] = set()  # (row, env) of episode ends

    def _on_step(self) -> bool:
        row = self.t % self.model.replay_buffer.buffer_size
        assert int(self.model.replay_buffer.pos) == row
        self.psi_rows[row] = np.stack([np.array(i[STEP_KEY]) for i in self.locals["infos"]])
        self.unwritten.append(row)
        self.end_cells |= {(row, int(env)) for env in np.flatnonzero(self.locals["dones"])}
        self.t += 1
        return super()._on_step()

    def _expected(self, rows: list[int]) -> np.ndarray:
        psi = np.stack([self.psi_rows[r] for r in rows])
        out = self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(psi.shape[:2])
        for k, row in enumerate(rows):  # + the episode offset at episode ends
            for env in range(out.shape[1]):
                if (row, env) in self.end_cells:
                    out[k, env] += self.learner.model.episode_offset
        return out

    def _on_rollout_end(self) -> None:
        buf = self.model.replay_buffer
        filled = min(self.t, buf.buffer_size)
        before_iter = self.learner.iteration
        before = buf.rewards[:filled].copy()
        old = self._expected(list(range(filled)))
        super()._on_rollout_end()
        if self.learner.iteration != before_iter:  # a refit: every stored row relabelled
            new = self._expected(list(range(filled)))
            np.testing.assert_allclose(buf.rewards[:filled], new, rtol=1e-6, atol=1e-6)
            self.refits.append(
                dict(
                    filled=filled,
                    changed=float(np.max(np.abs(new - old))),
                    old_rows_rewritten=float(np.max(np.abs(buf.rewards[:filled] - before))),
                )
            )
        else:  # only the new rows, with the current model; older rows untouched
            rows = self.unwritten
            np.testing.assert_allclose(
                buf.rewards[rows], self._expected(rows), rtol=1e-6, atol=1e-6
            )
            rest = np.setdiff1d(np.arange(filled), rows)
            np.testing.assert_array_equal(buf.rewards[rest], before[rest])
            self.between += 1
        self.unwritten = []


@pytest.mark.parametrize(
    "model_cls", [arl.StepRewardModel, OffsetStepModel], ids=["step-model", "offset"]
)
def test_sac_dense_replay_relabelled_under_the_final_model(model_cls):
    venv = step_venv("Pendulum-v1", 1, 10)
    # exactly one query per iteration (random nominee among the unrated), so μ_f moves at
    # every refit; the model starts from hand-made rated episodes so that its per-step
    # reward has structure (from six noisy ratings alone ML-II explains all as noise)
    learner = step_learner(
        fitted_pendulum_model(model_cls, n_restarts=1, max_iter=50),
        acquisition=Random(threshold=None, seed=0),
        sparse=False,
        max_queries_per_iteration=1,
    )
    probe = DenseReplayProbe(learner, refit_every=2)
    model = SAC(
        "MlpPolicy",
        venv,
        buffer_size=1000,
        learning_starts=20,
        train_freq=1,
        batch_size=16,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(120, callback=probe)
    buf = model.replay_buffer
    filled = probe.t
    assert filled == 120 and not buf.full
    # six refits (episodes of 10 steps, refit_every=2), each asked the oracle once
    assert learner.iteration == 6 and learner.total_queries == 6
    assert all(len(log.queries) == 1 for log in learner.logs)  # each iteration refitted
    assert len(probe.refits) == 6 and probe.between == 120 - 6
    assert all(r["changed"] > 1e-4 and r["old_rows_rewritten"] > 1e-4 for r in probe.refits)
    assert [r["filled"] for r in probe.refits] == [20, 40, 60, 80, 100, 120]
    # the captured ψ is [obs_t, unscaled action] of the row it is keyed by
    psi = np.stack([probe.psi_rows[r] for r in range(filled)])  # (filled, 1, 4)
    np.testing.assert_array_equal(psi[..., :3], buf.observations[:filled])
    np.testing.assert_allclose(psi[..., 3:], 2.0 * buf.actions[:filled], rtol=1e-6, atol=1e-6)
    # every stored row holds μ_f(ψ) of the final model
    final = learner.step_reward(psi.reshape(-1, 4)).reshape(filled, 1)
    ends = np.arange(9, filled, 10)  # episodes of 10 steps end at rows 9, 19, ...
    assert probe.end_cells == {(int(r), 0) for r in ends}
    final[ends, 0] += learner.model.episode_offset
    np.testing.assert_allclose(buf.rewards[:filled], final, rtol=1e-6, atol=1e-6)
    assert np.std(final) > 0.1  # a per-step reward with structure, not a constant
    assert np.all(buf.rewards[filled:] == 0.0)


@pytest.mark.parametrize("buffer_size", [200, 25], ids=["unwrapped", "wrapped"])
def test_sac_stopped_early_gets_mu_in_the_rows_stored_since_the_last_rollout_end(
    buffer_size: int,
) -> None:
    # a callback that stops learn() skips the rollout's end: rows 20..28 kept the env's
    # reward until the next learn() (seen when the buffer is saved or the run ends
    # there). SB3 does not store the transition of the step that stopped it: its row
    # (buffer.pos) holds, once the buffer wrapped, the oldest transition, left as it is
    from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes

    venv = step_venv("Pendulum-v1", 1, 10)
    learner = step_learner(fitted_pendulum_model(OffsetStepModel, n_restarts=1, max_iter=50))
    callback = ActiveRewardCallback(learner, refit_every=1000)  # no update in this run
    model = SAC(
        "MlpPolicy",
        venv,
        buffer_size=buffer_size,
        learning_starts=5,
        train_freq=20,  # rollout ends at step 20; the third episode ends at step 30
        batch_size=8,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(1000, callback=CallbackList([callback, StopTrainingOnMaxEpisodes(3)]))
    buf = model.replay_buffer
    rows = min(29, buffer_size)  # 29 transitions stored
    assert int(buf.pos) == 29 % buffer_size and learner.total_queries == 0
    psi = np.concatenate([buf.observations[:rows, 0], 2.0 * buf.actions[:rows, 0]], axis=1)
    expected = learner.step_reward(psi)
    expected[[9, 19]] += OffsetStepModel.OFFSET  # the two stored episode ends (steps 10, 20)
    assert np.std(expected[20:]) > 0.1
    np.testing.assert_allclose(buf.rewards[:rows, 0], expected, rtol=1e-5, atol=1e-5)


def test_a_dense_callback_on_a_loaded_ppo_with_a_longer_rollout_relabels_every_cell(tmp_path):
    """The dense callback kept ψ in an array sized by the first rollout buffer: a PPO
    loaded with n_steps 32 instead of 16 crashed (IndexError at row 16). Every cell of
    the new rollouts now gets μ_f(ψ) (+ the offset at the ends), as in the first."""
    venv = step_venv("Pendulum-v1", 2, 7)
    learner = step_learner(
        arl.StepRewardModel(seed=0, n_restarts=1, max_iter=50), max_queries_per_iteration=2
    )
    probe = DenseRolloutProbe(learner, bootstrap_truncated=False)
    kw = dict(batch_size=32, n_epochs=1, gamma=0.9, seed=0, policy_kwargs=small())
    model = PPO("MlpPolicy", venv, n_steps=16, **kw)
    model.learn(32, callback=probe)
    model.save(tmp_path / "ppo")
    loaded = PPO.load(tmp_path / "ppo", env=venv, custom_objects={"n_steps": 32})
    loaded.learn(64, callback=probe, reset_num_timesteps=False)
    assert [snap["buffer"].buffer_size for snap in probe.rollouts] == [16, 32]
    for snap in probe.rollouts:
        expect = expected_dense(snap, loaded.gamma, bootstrap=False)
        np.testing.assert_allclose(snap["buffer"].rewards, expect, rtol=1e-6, atol=1e-6)
    assert np.std(probe.rollouts[-1]["step_reward"]) > 1e-4
