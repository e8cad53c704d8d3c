"""ActiveRewardCallback against SB3 2.9 internals: hook order, buffer relabelling, GAE by
hand, the replay buffer, subprocess envs, logging."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import DQN, PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

import arl_wrappers as arl
from arl_wrappers import ActiveRewardCallback, OutcomeWrapper
from arl_wrappers.acquisition import Random
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.outcomes import FinalObservation
from arl_wrappers.wrappers import EPISODE_KEY


def small() -> dict[str, Any]:
    """Tiny networks (a fresh dict each time: SB3 adds keys to policy_kwargs)."""
    return {"net_arch": [16]}


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def venv_of(env_id: str, n_envs: int, max_steps: int, outcome=None, **kwargs: Any):
    return make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=0,
        env_kwargs={"max_episode_steps": max_steps},
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"outcome_fn": outcome or FinalObservation(index=[0, 1])},
        **kwargs,
    )


def frozen_learner(dim: int) -> arl.ActiveRewardLearner:
    """μ fixed for the whole test: fixed ratings and hypers, no queries, no refit."""
    rng = np.random.default_rng(0)
    model = arl.GPRewardModel(dim, standardize=False, scale_outcomes=False)
    x = rng.normal(size=(6, dim))
    model.add(x, 1.0 - np.sum(x**2, axis=1))
    model.set_hyperparameters(lengthscale=0.7, outputscale=1.0, noise=0.01)
    oracle = arl.NoisyOracle(lambda ep: 0.0, noise_std=0.0, seed=0)
    return arl.ActiveRewardLearner(model, oracle, max_queries=0, refit=False)


def querying_learner(dim: int) -> arl.ActiveRewardLearner:
    """Exactly one query per iteration (random nominee among the unrated), so μ moves."""
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=0.5, seed=0)
    model = arl.GPRewardModel(dim, n_restarts=1, max_iter=30)
    return arl.ActiveRewardLearner(
        model,
        oracle,
        acquisition=Random(threshold=None, seed=0),
        sparse=False,
        max_queries_per_iteration=1,
    )


def values_of(policy, observations: list[Any]) -> np.ndarray:
    obs, _ = policy.obs_to_tensor(np.stack(observations))
    with torch.no_grad():
        return policy.predict_values(obs).numpy().reshape(-1)


class Probe(ActiveRewardCallback):
    """Records, independently of the callback's own bookkeeping, where episodes ended
    (row = steps since the rollout started) and snapshots the buffer around the relabel."""

    def __init__(self, learner, **kwargs):
        super().__init__(learner, **kwargs)
        self.rollouts: list[dict[str, Any]] = []

    def _on_rollout_start(self) -> None:
        super()._on_rollout_start()
        self.row, self.ends = 0, []

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        for i in np.flatnonzero(self.locals["dones"]):
            info = infos[i]
            self.ends.append(
                dict(
                    row=self.row,
                    env=int(i),
                    episode=info[EPISODE_KEY],
                    truncated=bool(info.get("TimeLimit.truncated", False)),
                    terminal_obs=info.get("terminal_observation"),
                )
            )
        self.row += 1
        return super()._on_step()

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        sb3_rewards = buf.rewards.copy()
        super()._on_rollout_end()
        for end in self.ends:  # μ after this iteration's update; V of the unchanged policy
            end["mu"] = float(self.learner.reward(end["episode"].outcome[None])[0])
            if end["truncated"]:
                end["value"] = values_of(self.model.policy, [end["terminal_obs"]])[0]
        self.rollouts.append(
            dict(
                ends=self.ends,
                sb3_rewards=sb3_rewards,
                rewards=buf.rewards.copy(),
                returns=buf.returns.copy(),
                advantages=buf.advantages.copy(),
                values=buf.values.copy(),
                starts=buf.episode_starts.copy(),
                last_values=values_of(self.model.policy, list(self.locals["new_obs"])),
                dones=self.locals["dones"].copy(),
            )
        )


def expected_rewards(model, snap, uniform: bool = False) -> np.ndarray:
    """μ(o) at each end (or μ/T over the episode's rows) + γ V(terminal_obs) if truncated."""
    out = np.zeros_like(snap["rewards"], dtype=np.float64)
    for end in snap["ends"]:
        mu = end["mu"]
        row, env = end["row"], end["env"]
        if uniform:
            length = end["episode"].info["length"]
            for r in range(max(0, row - length + 1), row + 1):
                out[r, env] += mu / length
        else:
            out[row, env] += mu
        if end["truncated"]:
            out[row, env] += model.gamma * end["value"]
    return out


def gae_by_hand(snap, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    rewards, values, starts = snap["rewards"], snap["values"], snap["starts"]
    n_steps, n_envs = rewards.shape
    adv = np.zeros((n_steps, n_envs))
    for i in range(n_envs):
        running = 0.0
        for t in reversed(range(n_steps)):
            if t == n_steps - 1:
                nonterminal = 1.0 - float(snap["dones"][i])
                next_value = snap["last_values"][i]
            else:
                nonterminal = 1.0 - starts[t + 1, i]
                next_value = values[t + 1, i]
            delta = rewards[t, i] + gamma * next_value * nonterminal - values[t, i]
            running = delta + gamma * lam * nonterminal * running
            adv[t, i] = running
    return adv + values, adv


# ------------------------------------------------------- SB3 facts (pinned)
def test_sb3_on_policy_hook_order_pos_and_locals():
    """SB3 (docs/integrations.md): GAE → on_rollout_end → train; pos = the row about to be written;
    locals 'values' (n_envs, 1) = V(last obs), 'dones'; timeout bootstrap in rewards."""
    venv = venv_of("Pendulum-v1", 2, 6)
    model = PPO(
        "MlpPolicy", venv, n_steps=10, batch_size=20, n_epochs=1, seed=0, policy_kwargs=small()
    )
    events: list[str] = []
    buf = model.rollout_buffer
    gae, train = buf.compute_returns_and_advantage, model.train
    buf.compute_returns_and_advantage = lambda **kw: (events.append("gae"), gae(**kw))[1]
    model.train = lambda: (events.append("train"), train())[1]

    class Pin(BaseCallback):
        def _on_rollout_start(self):
            self.rows, self.actions, self.trunc = [], [], []

        def _on_step(self):
            events.append("step")
            self.rows.append(self.model.rollout_buffer.pos)
            self.actions.append(self.locals["actions"].copy())
            for i in np.flatnonzero(self.locals["dones"]):
                info = self.locals["infos"][i]
                assert info["TimeLimit.truncated"] and EPISODE_KEY in info
                self.trunc.append((len(self.rows) - 1, i, info["terminal_observation"]))
            return True

        def _on_rollout_end(self):
            events.append("rollout_end")
            b = self.model.rollout_buffer
            assert self.rows == list(range(10))
            np.testing.assert_array_equal(b.actions, np.stack(self.actions))
            values = self.locals["values"]
            assert tuple(values.shape) == (2, 1)
            np.testing.assert_allclose(
                values.numpy().ravel(),
                values_of(self.model.policy, list(self.locals["new_obs"])),
                rtol=1e-6,
            )
            assert self.locals["dones"].shape == (2,)
            assert b.rewards.dtype == np.float32 and b.rewards.shape == (10, 2)
            boot = np.zeros((10, 2))
            for row, i, obs in self.trunc:  # OutcomeWrapper's reward is 0: only γV remains
                boot[row, i] = self.model.gamma * values_of(self.model.policy, [obs])[0]
            np.testing.assert_allclose(b.rewards, boot, rtol=1e-5, atol=1e-6)
            assert np.count_nonzero(boot) == len(self.trunc) > 0

    model.learn(40, callback=Pin())  # two rollouts of 10 steps x 2 envs
    rollout = ["step"] * 10 + ["gae", "rollout_end", "train"]
    assert events == rollout * 2


def test_sb3_off_policy_hook_order():
    """SB3 (docs/integrations.md): on_step → replay_buffer.add (at the pos seen in on_step) →
    on_rollout_end → train, every step for SAC (train_freq=1)."""
    venv = venv_of("Pendulum-v1", 1, 5)
    model = SAC("MlpPolicy", venv, learning_starts=3, batch_size=4, seed=0, policy_kwargs=small())
    events: list[Any] = []
    rb = model.replay_buffer
    add, train = rb.add, model.train
    rb.add = lambda *a, **k: (events.append(("add", rb.pos)), add(*a, **k))[1]
    model.train = lambda **k: (events.append("train"), train(**k))[1]

    class Pin(BaseCallback):
        def _on_step(self):
            events.append(("step", self.model.replay_buffer.pos))
            return True

        def _on_rollout_end(self):
            events.append("rollout_end")

    model.learn(6, callback=Pin())
    expected: list[Any] = []
    for t in range(6):
        expected += [("step", t), ("add", t), "rollout_end"] + (["train"] if t + 1 > 3 else [])
    assert events == expected


# ------------------------------------------------------------- on-policy
@pytest.mark.parametrize("normalize", [False, True], ids=["plain", "VecNormalize-obs"])
def test_rollout_relabel_is_sb3_plus_mu_and_gae_matches_by_hand(normalize):
    venv = venv_of("CartPole-v1", 2, 12, outcome=FinalObservation(index=[0, 2]))
    if normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False)
    learner = frozen_learner(2)
    probe = Probe(learner)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=24,
        batch_size=48,
        n_epochs=1,
        gamma=0.9,
        gae_lambda=0.8,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(96, callback=probe)
    assert len(probe.rollouts) == 2
    kinds = {e["truncated"] for snap in probe.rollouts for e in snap["ends"]}
    assert kinds == {True, False}  # both terminated and truncated episodes occurred
    for snap in probe.rollouts:
        mu = np.zeros_like(snap["rewards"])
        for e in snap["ends"]:
            mu[e["row"], e["env"]] += float(learner.reward(e["episode"].outcome[None])[0])
        # SB3 wrote 0 (+ γV at truncations); the relabel adds exactly μ at the ends
        np.testing.assert_allclose(snap["rewards"] - snap["sb3_rewards"], mu, atol=1e-5)
        np.testing.assert_allclose(
            snap["rewards"], expected_rewards(model, snap), rtol=1e-5, atol=1e-5
        )
        returns, adv = gae_by_hand(snap, gamma=0.9, lam=0.8)
        np.testing.assert_allclose(snap["advantages"], adv, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(snap["returns"], returns, rtol=1e-4, atol=1e-5)


def test_uniform_reward_spreads_over_the_rows_in_the_buffer():
    venv = venv_of("Pendulum-v1", 2, 10)
    learner = frozen_learner(2)
    probe = Probe(learner, reward="uniform")
    model = PPO(
        "MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, policy_kwargs=small()
    )
    model.learn(64, callback=probe)
    spanning = 0
    for snap in probe.rollouts:
        expect = expected_rewards(model, snap, uniform=True)
        np.testing.assert_allclose(snap["rewards"], expect, rtol=1e-5, atol=1e-5)
        spanning += sum(e["row"] < 9 for e in snap["ends"])  # started in an earlier rollout
        returns, _ = gae_by_hand(snap, gamma=model.gamma, lam=model.gae_lambda)
        np.testing.assert_allclose(snap["returns"], returns, rtol=1e-4, atol=1e-5)
    assert spanning > 0


def test_bootstrap_can_be_switched_off():
    venv = venv_of("Pendulum-v1", 1, 5)
    learner = frozen_learner(2)
    probe = Probe(learner, bootstrap_truncated=False)
    PPO(
        "MlpPolicy", venv, n_steps=10, batch_size=10, n_epochs=1, seed=0, policy_kwargs=small()
    ).learn(10, callback=probe)
    snap = probe.rollouts[0]
    rows = [e["row"] for e in snap["ends"]]
    mu = [float(learner.reward(e["episode"].outcome[None])[0]) for e in snap["ends"]]
    np.testing.assert_allclose(snap["rewards"][rows, 0], mu, rtol=1e-5)
    assert np.count_nonzero(snap["rewards"]) == 2


class Capture(KVWriter):
    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.records.append(dict(key_values))


@pytest.mark.parametrize("progress_bar", [False, True], ids=["plain", "progress-bar"])
def test_logging_queries_and_progress_bar(progress_bar):
    if progress_bar:
        pytest.importorskip("rich", reason="SB3's progress bar needs tqdm and rich")
    venv = venv_of("Pendulum-v1", 2, 8)
    learner = querying_learner(2)
    probe = Probe(learner)
    model = PPO(
        "MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, policy_kwargs=small()
    )
    capture = Capture()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(64, callback=probe, progress_bar=progress_bar)
    arl_records = [r for r in capture.records if "arl/queries" in r]
    assert len(arl_records) == 2
    last = arl_records[-1]
    assert last["arl/total_queries"] == learner.total_queries == 2
    assert last["arl/queries"] == 1
    returns = [e["episode"].true_return for e in probe.rollouts[-1]["ends"]]
    assert last["arl/true_return"] == pytest.approx(np.mean(returns))
    assert last["arl/noise"] == pytest.approx(learner.model.noise)
    assert last["arl/outputscale"] == pytest.approx(learner.model.outputscale)
    assert {"arl/episodes", "arl/reward"} <= set(last)


def test_info_key_agrees_with_the_wrappers():
    from arl_wrappers import sb3, wrappers

    assert sb3.EPISODE_KEY == wrappers.EPISODE_KEY == "arl_episode"


def test_clear_errors():
    bare = make_vec_env("CartPole-v1", n_envs=1, seed=0)
    model = PPO("MlpPolicy", bare, n_steps=64, batch_size=64, n_epochs=1, policy_kwargs=small())
    with pytest.raises(ConfigurationError, match="without info\\['arl_episode'\\].*OutcomeWrapper"):
        model.learn(64, callback=ActiveRewardCallback(frozen_learner(2)))
    normed = VecNormalize(venv_of("Pendulum-v1", 1, 5), norm_reward=True)
    model = PPO("MlpPolicy", normed, n_steps=8, batch_size=8, policy_kwargs=small())
    with pytest.raises(ConfigurationError, match="norm_reward"):
        model.learn(8, callback=ActiveRewardCallback(frozen_learner(2)))
    with pytest.raises(ConfigurationError, match="reward"):
        ActiveRewardCallback(frozen_learner(2), reward="dense")


# ------------------------------------------------------------ off-policy
def test_sac_replay_buffer_relabel_with_wraparound():
    # episodes of 10 steps, a 25-row buffer, 60 steps: ends at steps 9, 19, ..., 59
    venv = venv_of("Pendulum-v1", 1, 10)
    learner = querying_learner(2)
    seen: dict[int, float] = {}

    class Watch(ActiveRewardCallback):
        def _on_step(self) -> bool:
            self.episode = self.locals["infos"][0].get(EPISODE_KEY)
            return super()._on_step()

        def _on_rollout_end(self) -> None:
            super()._on_rollout_end()
            if self.episode is not None:  # the reward just written for this episode
                seen[self.num_timesteps] = float(
                    self.model.replay_buffer.rewards[(self.num_timesteps - 1) % 25, 0]
                )
                self.outcomes[self.num_timesteps] = self.episode.outcome

    cb = Watch(learner, refit_every=2)
    cb.outcomes = {}
    model = SAC(
        "MlpPolicy",
        venv,
        buffer_size=25,
        learning_starts=40,
        batch_size=8,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(60, callback=cb)
    assert learner.iteration == 3 and learner.total_queries == 3
    rewards = model.replay_buffer.rewards[:, 0]
    # still stored: steps 35..59; their ends are steps 39, 49, 59 at rows 14, 24, 9
    final = {t: float(learner.reward(cb.outcomes[t][None])[0]) for t in (40, 50, 60)}
    for t, row in ((40, 14), (50, 24), (60, 9)):
        assert rewards[row] == pytest.approx(final[t], rel=1e-5, abs=1e-5)
    others = np.delete(rewards, [14, 24, 9])
    assert np.all(others == 0.0)  # rows 4 and 19 held ends 29 and 19: overwritten, not relabelled
    # episode 4 (step 40) was rewritten by the refit after episode 6
    assert seen[40] != pytest.approx(final[40], rel=1e-6)


def test_dqn_discrete_replay_relabel():
    venv = venv_of("CartPole-v1", 1, 15, outcome=FinalObservation(index=[0, 2]))
    learner = frozen_learner(2)
    ends: list[tuple[int, np.ndarray]] = []

    class Watch(ActiveRewardCallback):
        def _on_step(self) -> bool:
            ep = self.locals["infos"][0].get(EPISODE_KEY)
            if ep is not None:
                ends.append((self.model.replay_buffer.pos, ep.outcome))
            return super()._on_step()

    model = DQN(
        "MlpPolicy",
        venv,
        buffer_size=500,
        learning_starts=60,
        train_freq=4,
        batch_size=8,
        seed=0,
        policy_kwargs=small(),
    )
    model.learn(80, callback=Watch(learner, refit_every=3))
    rewards = model.replay_buffer.rewards[:80, 0]
    rows = [p for p, _ in ends]
    assert len(rows) >= 5
    mu = learner.reward(np.stack([o for _, o in ends])).numpy()
    np.testing.assert_allclose(rewards[rows], mu, rtol=1e-5)
    assert np.count_nonzero(np.delete(rewards, rows)) == 0


# ------------------------------------------------------------- subprocesses
def test_subproc_vec_env_reward_model_only_in_the_trainer():
    from arl_wrappers.sb3 import ActiveRewardVecEnvWrapper

    venv = venv_of(
        "CartPole-v1", 2, 16, outcome=FinalObservation(index=[0, 2]), vec_env_cls=SubprocVecEnv
    )
    try:
        assert not venv.has_attr("learner")  # the workers hold no reward model
        learner = querying_learner(2)
        probe = Probe(learner)
        model = PPO(
            "MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, policy_kwargs=small()
        )
        model.learn(128, callback=probe)
        ends = [e for snap in probe.rollouts for e in snap["ends"]]
        ids = [e["episode"].episode_id for e in ends]
        assert len(ids) == len(set(ids)) > 4
        pids = {e["env"]: int(e["episode"].episode_id.split("-")[0]) for e in ends}
        assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
        assert learner.iteration == 2 and learner.total_queries == 2
        for snap in probe.rollouts:
            np.testing.assert_allclose(
                snap["rewards"], expected_rewards(model, snap), rtol=1e-5, atol=1e-5
            )
        # the VecEnv wrapper relabels the same subprocess envs at step time
        wrapped = ActiveRewardVecEnvWrapper(venv, learner, auto_update=False)
        wrapped.reset()
        got = 0
        for _ in range(40):
            _, rewards, dones, infos = wrapped.step(np.zeros(2, dtype=np.int64))
            for i in np.flatnonzero(dones):
                mu = float(learner.reward(infos[i][EPISODE_KEY].outcome[None])[0])
                assert rewards[i] == pytest.approx(mu, rel=1e-5, abs=1e-6)
                got += 1
        assert got > 0
    finally:
        venv.close()


def test_monitor_inside_the_wrapper_records_the_true_return():
    """make_vec_env applies wrapper_class after Monitor: SB3's ep_info_buffer holds the
    env's true return while the agent trains on μ."""
    venv = venv_of("Pendulum-v1", 1, 8)
    probe = Probe(frozen_learner(2))
    model = PPO(
        "MlpPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0, policy_kwargs=small()
    )
    model.learn(16, callback=probe)
    true = [e["episode"].true_return for e in probe.rollouts[0]["ends"]]
    monitored = [info["r"] for info in model.ep_info_buffer]
    np.testing.assert_allclose(monitored, true, rtol=1e-5)
