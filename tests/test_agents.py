"""Tests of the episodic agents (REPS, C-REPS, HiREPS) on tiny gymnasium bandits."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search import (
    REPS,
    GaussianPolicy,
    HiREPS,
    LinearGaussianPolicy,
    MixturePolicy,
    REPSUpdate,
    creps_weights,
    make_logger,
    quadratic_features,
    reps_weights,
)

pytestmark = pytest.mark.usefixtures("one_thread")


# --------------------------------------------------------------------------------------
# test envs: one step = one rollout with action omega
# --------------------------------------------------------------------------------------


class QuadraticBandit(gym.Env):
    """Reward -||omega - target||^2; constant observation [0] (no context); outcome omega."""

    def __init__(self, target, obs_space=None):
        self.target = np.asarray(target, dtype=np.float64)
        d = self.target.shape[0]
        self.action_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.observation_space = obs_space or spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.steps = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape), {}

    def step(self, action):
        self.steps += 1
        a = np.asarray(action, dtype=np.float64)
        reward = -float(np.sum((a - self.target) ** 2))
        return np.zeros(self.observation_space.shape), reward, True, False, {"outcome": a.copy()}


class BatchQuadraticBandit(QuadraticBandit):
    """The same task with the ``rollout_batch`` fast path."""

    def __init__(self, target, obs_space=None):
        super().__init__(target, obs_space or spaces.Box(0.0, 0.0, (1,), np.float64))
        self.batches = 0

    def rollout_batch(self, omegas):
        self.batches += 1
        w = np.asarray(omegas, dtype=np.float64)
        return {"outcomes": w.copy(), "rewards": -np.sum((w - self.target) ** 2, axis=1)}


class ContextualBandit(gym.Env):
    """Context s ~ U[-1, 1]^k at reset; reward -||omega - (A s + a)||^2."""

    def __init__(self, A, a):
        self.A, self.a = np.asarray(A, float), np.asarray(a, float)
        d, k = self.A.shape
        self.action_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.observation_space = spaces.Box(-1.0, 1.0, (k,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = self.np_random.uniform(-1.0, 1.0, self.A.shape[1])
        return self.s.copy(), {}

    def step(self, action):
        best = self.A @ self.s + self.a
        err = np.asarray(action, float) - best
        return self.s.copy(), -float(err @ err), True, False, {"outcome": err}


MODES = np.array([[-2.0, 0.0], [2.0, 0.0]])


class BimodalBandit(QuadraticBandit):
    """Two equally good optima: reward -min_m ||omega - m||^2."""

    def __init__(self):
        super().__init__(np.zeros(2), obs_space=spaces.Box(0.0, 0.0, (1,), np.float64))

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        reward = -float(np.min(np.sum((a[None] - MODES) ** 2, axis=1)))
        return np.zeros(1), reward, True, False, {"outcome": a.copy()}


class RecordingLogger:
    def __init__(self):
        self.rows, self.current = [], {}

    def record(self, key, value, exclude=None):
        self.current[key] = value

    def dump(self, step=0):
        self.rows.append((step, dict(self.current)))
        self.current = {}


class StubLearner:
    """Test double of ActiveRewardLearner: rates nothing, rewards -||o - goal||^2."""

    def __init__(self, goal):
        self.goal = np.asarray(goal, float)
        self.calls = []

    def update(self, episodes, policy_update=None):
        rewards = self.rewards_for(episodes)
        weights = policy_update(torch.tensor(rewards)[None])[0].numpy()
        self.calls.append({"episodes": list(episodes), "rewards": rewards, "weights": weights})
        return []

    def rewards_for(self, episodes):
        o = np.stack([ep.outcome for ep in episodes])
        return -np.sum((o - self.goal) ** 2, axis=1)


TARGET_10D = np.linspace(-1.0, 1.0, 10) + 0.5


# --------------------------------------------------------------------------------------
# REPS
# --------------------------------------------------------------------------------------


def test_reps_reaches_the_optimum_of_a_10d_quadratic_and_bounds_the_kl():
    """N = 200, eps = 0.5, 30 iterations: ||mean - omega*|| < 1e-3 (measured 3e-4).

    KL: REPS fixes the *sample* KL(w || u) = eps exactly; the Gaussian fitted to the
    weighted samples also carries the estimation noise of its d + d(d+1)/2 parameters,
    about d (d + 3) / (4 n_eff) nats in expectation for n_eff effective samples. We
    require KL(new || old) <= eps + d (d + 3) / (2 n_eff) (twice that) at every
    iteration (measured: KL at most 0.85 = eps + 0.35, n_eff >= 85).
    """
    env = QuadraticBandit(TARGET_10D)
    agent = REPS(env, epsilon=0.5, n_samples=200, m_step="ml", seed=0)  # the analysis is ML's
    agent.learn(200 * 30)
    assert agent.contextual is False  # constant observation: no context
    assert np.linalg.norm(agent.predict() - TARGET_10D) < 1e-3
    d = 10
    for rec in agent.history:
        assert rec["sample_kl"] == pytest.approx(0.5, abs=1e-9)
        assert rec["kl"] <= 0.5 + d * (d + 3) / (2 * rec["n_eff"])
    assert len(agent.history) == 30 and agent.num_episodes == 6000 == env.steps


def test_trust_region_m_step_keeps_the_gaussian_kl_below_epsilon():
    """With N = 50 < 65 parameters plain ML overshoots (measured KL up to 2.6 for eps =
    0.5, and it stalls at 0.13 from the optimum); the trust-region M-step keeps
    KL(new || old) <= eps at every iteration and converges (< 0.01, measured 3e-4)."""
    agent = REPS(
        QuadraticBandit(TARGET_10D), epsilon=0.5, n_samples=50, seed=0, m_step="trust_region"
    )
    agent.learn(50 * 60)
    kls = [rec["kl"] for rec in agent.history]
    assert max(kls) <= 0.5 * (1 + 1e-9)
    assert max(kls) >= 0.49  # the bound is active, not trivially satisfied
    assert any(rec["m_step_nu"] > 0 for rec in agent.history)
    assert np.linalg.norm(agent.predict() - TARGET_10D) < 0.01


def test_contextual_reps_learns_a_linear_optimum():
    """omega*(s) = A* s + a* (d = 3, k = 2): C-REPS with a quadratic baseline recovers
    A*, a* to 1e-3 in 25 iterations of 100 samples (measured 1e-5); detected automatically."""
    A = np.array([[1.0, -0.5], [0.3, 0.8], [-1.0, 0.2]])
    a = np.array([0.5, -0.3, 1.0])
    agent = REPS(ContextualBandit(A, a), epsilon=0.5, n_samples=100, seed=1)
    assert agent.contextual is None  # decided by the first iteration's contexts
    agent.learn(100 * 25)
    assert agent.contextual is True
    assert isinstance(agent.policy, LinearGaussianPolicy)
    np.testing.assert_allclose(agent.policy.A, A, atol=1e-3)
    np.testing.assert_allclose(agent.policy.a, a, atol=1e-3)
    s = np.array([0.3, -0.7])
    np.testing.assert_allclose(agent.predict(s), A @ s + a, atol=2e-3)


def test_policy_update_is_what_the_agent_applies():
    env = QuadraticBandit(np.ones(3))
    agent = REPS(env, epsilon=0.7, n_samples=30, m_step="ml", seed=2)  # compared to the ML refit
    seen = {}

    def callback(loc):
        seen.update(loc)

    old = agent.policy.copy()
    agent.learn(30, callback=callback)
    batch, rewards = seen["batch"], seen["rewards"]
    w = agent.policy_update(torch.tensor(rewards)[None])[0].numpy()
    np.testing.assert_array_equal(w, agent.last_weights)
    np.testing.assert_allclose(w, reps_weights(rewards, 0.7).numpy(), rtol=1e-12)
    ref = old.fit(batch.omegas, w)
    np.testing.assert_allclose(agent.policy.mean, ref.mean, rtol=1e-12)
    np.testing.assert_allclose(agent.policy.cov, ref.cov, rtol=1e-12)
    assert isinstance(agent.policy_update, REPSUpdate) and not agent.policy_update.contextual


def test_stub_learner_gets_each_iteration_and_drives_the_policy():
    """update() once per iteration with the iteration's episodes and the exact update;
    the agent trains on rewards_for(): it converges to the learner's goal, not the env's."""
    env = QuadraticBandit(np.zeros(2))
    goal = np.array([1.0, -1.0])
    stub = StubLearner(goal)
    agent = REPS(env, epsilon=0.5, n_samples=20, seed=3, reward_learner=stub)
    agent.learn(20 * 15)
    assert len(stub.calls) == 15
    for k, call in enumerate(stub.calls):
        eps = call["episodes"]
        assert [ep.episode_id for ep in eps] == [
            f"{agent.episode_prefix}it{k}-{i}" for i in range(20)
        ]
        assert all(ep.true_return == pytest.approx(-np.sum(ep.outcome**2)) for ep in eps)
        assert all(np.array_equal(ep.replay.actions[0], ep.outcome) for ep in eps)
        assert len({ep.replay.seed for ep in eps}) == 20
        np.testing.assert_allclose(
            call["weights"], reps_weights(call["rewards"], 0.5).numpy(), rtol=1e-12
        )
    np.testing.assert_array_equal(stub.calls[-1]["weights"], agent.last_weights)
    assert np.linalg.norm(agent.predict() - goal) < 0.05
    assert agent.history[-1]["learned_reward"] > agent.history[-1]["true_reward"]
    assert agent.total_queries == 0  # the stub rated nothing


def test_stub_learner_with_contextual_reps_gets_creps_weights():
    A, a = np.array([[1.0], [-1.0]]), np.array([0.2, 0.1])
    env = ContextualBandit(A, a)
    stub = StubLearner(np.zeros(2))  # outcome = omega - omega*(s): same optimum
    agent = REPS(env, epsilon=0.5, n_samples=40, seed=4, reward_learner=stub, contextual=True)
    seen = {}
    agent.learn(80, callback=lambda loc: seen.update(loc))
    S = seen["batch"].contexts
    ref = creps_weights(stub.calls[-1]["rewards"], quadratic_features(S), 0.5).numpy()
    np.testing.assert_allclose(stub.calls[-1]["weights"], ref, rtol=1e-12)
    np.testing.assert_array_equal(stub.calls[-1]["weights"], agent.last_weights)


def test_active_reward_learner_with_epd_needs_fewer_queries_than_samples(tmp_path):
    """2-D quadratic, 20 samples x 10 iterations: EPD asks for a fraction of the 200
    ratings vanilla REPS needs (measured 20) and still reaches the goal (measured 0.008)."""
    import arl_wrappers as arl
    from arl_wrappers.acquisition import EPD

    goal = np.array([0.5, -0.3])
    oracle = arl.NoisyOracle(
        lambda ep: -100.0 * float(np.sum((ep.outcome - goal) ** 2)), noise_std=2.0, seed=0
    )
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(2), oracle, acquisition=EPD(kappa=0.02), store=tmp_path / "r.db"
    )
    log = RecordingLogger()
    agent = REPS(
        QuadraticBandit(goal),
        epsilon=0.5,
        n_samples=20,
        seed=0,
        reward_learner=learner,
        m_step="trust_region",
    )
    agent.set_logger(log)
    agent.learn(20 * 10)
    assert 1 <= learner.total_queries <= 60  # of 200 samples
    assert agent.total_queries == learner.total_queries == len(learner.store)
    assert np.linalg.norm(agent.predict() - goal) < 0.2
    last = log.rows[-1][1]
    assert last["arl/total_queries"] == learner.total_queries
    assert {
        "train/true_reward",
        "train/learned_reward",
        "arl/queries",
        "train/kl",
        "train/eta",
        "train/episodes",
    } <= set(last)
    assert log.rows[-1][0] == 200
    # vanilla REPS "rates" every sample
    vanilla = REPS(QuadraticBandit(goal), epsilon=0.5, n_samples=20, seed=0)
    vanilla.learn(40)
    assert vanilla.total_queries == 40 and vanilla.history[-1]["learned_reward"] is None


def test_rollout_batch_fast_path_gives_the_same_run():
    fast_env = BatchQuadraticBandit(np.ones(2))
    fast = REPS(fast_env, epsilon=0.5, n_samples=10, seed=5)
    fast.learn(50)
    assert fast_env.batches == 5 and fast_env.steps == 0
    slow_env = QuadraticBandit(np.ones(2), obs_space=spaces.Box(0.0, 0.0, (1,), np.float64))
    slow = REPS(slow_env, epsilon=0.5, n_samples=10, seed=5)
    slow.learn(50)
    assert slow_env.steps == 50
    np.testing.assert_array_equal(fast.policy.mean, slow.policy.mean)
    np.testing.assert_array_equal(fast.policy.cov, slow.policy.cov)


def test_rollout_batch_is_found_through_gymnasium_wrappers():
    # a constant observation in Box(-1, 1): the first iteration (reset + step per sample)
    # finds no context, the later ones use the fast path
    inner = BatchQuadraticBandit(np.ones(2), spaces.Box(-1.0, 1.0, (1,), np.float64))
    env = gym.wrappers.OrderEnforcing(gym.wrappers.PassiveEnvChecker(inner))
    agent = REPS(env, epsilon=0.5, n_samples=10, seed=5)
    agent.learn(30)
    assert agent.contextual is False
    assert inner.steps == 10 and inner.batches == 2


def test_callback_stop_progress_bar_and_history(capsys):
    agent = REPS(QuadraticBandit(np.ones(2)), epsilon=0.5, n_samples=10, seed=0)
    calls = []

    def callback(loc):
        calls.append(loc["iteration"])
        return loc["iteration"] < 1  # stop after the second iteration

    agent.learn(100, callback=callback, progress_bar=True)
    assert calls == [0, 1] and agent.iteration == 2 and agent.num_episodes == 20
    rec = agent.history[-1]
    assert {"true_reward", "queries", "total_queries", "kl", "eta", "episodes"} <= set(rec)
    json.dumps(agent.history)  # plain values only


def test_loggers(tmp_path, capsys):
    log = make_logger(tmp_path, ("stdout", "csv"), use_sb3=False)
    agent = REPS(QuadraticBandit(np.ones(2)), epsilon=0.5, n_samples=10, seed=0)
    agent.set_logger(log)
    agent.learn(30)
    out = capsys.readouterr().out
    assert "train/true_reward" in out and "arl/total_queries" in out
    lines = (tmp_path / "progress.csv").read_text().strip().splitlines()
    assert len(lines) == 4 and "train/kl" in lines[0]
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.logger import Logger

    assert isinstance(REPS(QuadraticBandit(np.ones(2)), n_samples=10).logger, Logger)
    with pytest.raises(ConfigurationError, match="logger"):
        agent.set_logger(object())


# --------------------------------------------------------------------------------------
# HiREPS
# --------------------------------------------------------------------------------------


def test_hireps_keeps_one_option_on_each_mode_of_a_bimodal_objective():
    """Starting from 20 options (N = 300, eps = 0.3, kappa_rel = 0.8), after 18
    iterations exactly two options remain, one at each optimum.

    Measured over seeds 0-11: 11 of 12 end like this; in one the gating of a mode
    random-walks below p_min before the redundant options have been pruned (the
    gating is a ratio of weight sums, so it drifts; with eps = 0.5 3 of 12 seeds lose a
    mode by iteration 18). Redundant options on the same mode are removed through their
    gating, which is why it takes ~15 iterations.
    """
    agent = HiREPS(
        BimodalBandit(),
        epsilon=0.3,
        n_samples=300,
        n_options=20,
        kappa_rel=0.8,
        init_std=2.0,
        option_cov_scale=0.25,
        seed=0,
    )
    agent.learn(300 * 18)
    pol = agent.policy
    assert pol.n_options == 2
    nearest = [int(np.argmin(np.linalg.norm(MODES - m, axis=1))) for m in pol.means]
    assert sorted(nearest) == [0, 1]
    np.testing.assert_allclose(np.sort(pol.means[:, 0]), [-2.0, 2.0], atol=0.01)
    np.testing.assert_allclose(pol.means[:, 1], 0.0, atol=0.01)
    assert pol.gating.min() > 0.01  # measured 0.034: the drift of the gating (docstring)
    n_opts = [rec["n_options"] for rec in agent.history]
    assert n_opts[0] <= 20 and n_opts == sorted(n_opts, reverse=True)
    assert any(rec["xi"] > 0 for rec in agent.history)  # the overlap bound was active
    assert agent.predict().tolist() == pol.means[pol.most_probable_option()].tolist()


def test_hireps_policy_update_is_what_the_agent_applies():
    agent = HiREPS(BimodalBandit(), epsilon=0.5, n_samples=60, n_options=6, init_std=2.0, seed=1)
    seen = {}
    old = agent.policy.copy()
    agent.learn(60, callback=lambda loc: seen.update(loc))
    rewards, batch = seen["rewards"], seen["batch"]
    w = agent.policy_update(torch.tensor(rewards)[None])[0].numpy()
    np.testing.assert_array_equal(w, agent.last_weights)
    np.testing.assert_allclose(agent.last_joint_weights.sum(axis=1), w, rtol=1e-12)
    ref = old.fit(batch.omegas, agent.last_joint_weights)
    ref.prune(agent.p_min)
    np.testing.assert_allclose(agent.policy.means, ref.means, rtol=1e-12)
    np.testing.assert_allclose(agent.policy.gating, ref.gating, rtol=1e-12)
    # with a stub reward learner, EPD-style calls see the same weights
    stub = StubLearner(np.zeros(2))
    agent2 = HiREPS(BimodalBandit(), n_samples=60, n_options=6, seed=1, reward_learner=stub)
    agent2.learn(60)
    np.testing.assert_array_equal(stub.calls[0]["weights"], agent2.last_weights)


def test_hireps_rejects_contextual_envs():
    agent = HiREPS(ContextualBandit(np.eye(2), np.zeros(2)), n_samples=10, n_options=3)
    with pytest.raises(ConfigurationError, match="env"):
        agent.learn(10)


# --------------------------------------------------------------------------------------
# persistence and errors
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["reps", "creps", "hireps"])
def test_save_load_round_trip_continues_identically(kind, tmp_path):
    def make():
        if kind == "reps":
            return REPS(QuadraticBandit(np.ones(3)), epsilon=0.5, n_samples=20, seed=7)
        if kind == "creps":
            env = ContextualBandit(np.array([[1.0], [0.5]]), np.zeros(2))
            return REPS(env, epsilon=0.5, n_samples=20, seed=7, value_features="linear")
        return HiREPS(BimodalBandit(), epsilon=0.5, n_samples=40, n_options=5, seed=7)

    agent = make()
    agent.learn(agent.n_samples * 2)
    path = tmp_path / "agent.json"
    agent.save(path)
    cls = type(agent)
    loaded = cls.load(path, env=make().env)
    assert loaded.iteration == 2 and loaded.num_episodes == agent.num_episodes
    assert loaded.history == json.loads(json.dumps(agent.history))
    np.testing.assert_array_equal(loaded.predict(np.zeros(1)), agent.predict(np.zeros(1)))
    agent.learn(agent.n_samples)
    loaded.learn(loaded.n_samples)
    np.testing.assert_array_equal(loaded.predict(np.ones(1)), agent.predict(np.ones(1)))
    # predict-only load
    assert cls.load(path).env is None
    with pytest.raises(ConfigurationError, match="env"):
        cls.load(path).learn(10)


def test_load_errors(tmp_path):
    path = tmp_path / "a.json"
    REPS(QuadraticBandit(np.ones(2)), n_samples=10).save(path)
    with pytest.raises(ConfigurationError, match="path"):
        HiREPS.load(path)
    (tmp_path / "b.json").write_text("{}")
    with pytest.raises(ConfigurationError, match="path"):
        REPS.load(tmp_path / "b.json")
    env = ContextualBandit(np.eye(2), np.zeros(2))
    agent = REPS(env, n_samples=10, contextual=True, value_features=lambda S: S**2)
    agent.learn(10)
    agent.save(path)
    with pytest.raises(ConfigurationError, match="value_features"):
        REPS.load(path)
    assert REPS.load(path, value_features=lambda S: S**2).contextual is True


def _env():
    return QuadraticBandit(np.ones(2))


@pytest.mark.parametrize(
    ("call", "exc", "argument"),
    [
        (lambda: REPS(_env(), epsilon=0.0), ValueRangeError, "epsilon"),
        (lambda: REPS(_env(), n_samples=1), ValueRangeError, "n_samples"),
        (lambda: REPS(object()), ConfigurationError, "env"),
        (lambda: REPS(_env(), policy=GaussianPolicy(np.zeros(3), np.eye(3))), ShapeError, "policy"),
        (lambda: REPS(_env(), policy="gauss"), ConfigurationError, "policy"),
        (lambda: REPS(_env(), reward_learner=object()), ConfigurationError, "reward_learner"),
        (lambda: REPS(_env(), contextual="yes"), ConfigurationError, "contextual"),
        (lambda: REPS(_env(), value_features="cubic"), ConfigurationError, "value_features"),
        (lambda: REPS(_env(), m_step="newton"), ConfigurationError, "m_step"),
        (lambda: REPS(_env(), init_mean=np.zeros(3)), ShapeError, "init_mean"),
        (lambda: REPS(_env()).learn(0), ValueRangeError, "total_episodes"),
        (lambda: REPS(_env()).learn(10, callback=3), ConfigurationError, "callback"),
        (lambda: REPS(None), ConfigurationError, "env"),
        (
            lambda: REPS(
                _env(),
                policy=LinearGaussianPolicy(np.zeros(2), np.zeros((2, 1)), np.eye(2)),
                contextual=False,
            ),
            ConfigurationError,
            "policy",
        ),
        (
            lambda: REPS(
                None, policy=LinearGaussianPolicy(np.zeros(2), np.zeros((2, 1)), np.eye(2))
            ).predict([1.0, 2.0]),
            ShapeError,
            "context",
        ),
        (lambda: HiREPS(_env(), kappa_rel=0.0), ValueRangeError, "kappa_rel"),
        (lambda: HiREPS(_env(), n_options=0), ValueRangeError, "n_options"),
        (
            lambda: HiREPS(_env(), policy=GaussianPolicy(np.zeros(2), np.eye(2))),
            ConfigurationError,
            "policy",
        ),
        (
            lambda: HiREPS(_env(), policy=MixturePolicy(np.zeros((2, 3)), np.eye(3))),
            ShapeError,
            "policy",
        ),
        (lambda: REPSUpdate(0.5, 4)(torch.zeros(2, 5)), ShapeError, "rewards"),
    ],
)
def test_bad_inputs_name_the_argument(call, exc, argument):
    with pytest.raises(exc, match=argument) as info:
        call()
    assert isinstance(info.value, ARLError)


def test_env_without_outcome_with_a_learner_is_an_error():
    class NoOutcome(QuadraticBandit):
        def step(self, action):
            obs, r, term, trunc, _ = super().step(action)
            return obs, r, term, trunc, {}

    agent = REPS(NoOutcome(np.ones(2)), n_samples=5, reward_learner=StubLearner(np.ones(2)))
    with pytest.raises(ConfigurationError, match="outcome"):
        agent.learn(5)
    REPS(NoOutcome(np.ones(2)), n_samples=5).learn(5)  # fine without a learner


def test_importing_policy_search_stays_light():
    code = (
        "import sys, arl_wrappers.policy_search;"
        "assert 'gymnasium' not in sys.modules and 'stable_baselines3' not in sys.modules;"
        "assert 'arl_wrappers.learner' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_diagonal_policy_made_contextual_is_announced():
    """The diagonal flag does not carry over to LinearGaussianPolicy: say so."""
    A = np.array([[1.0, -0.5], [0.3, 0.8], [-1.0, 0.2]])
    policy = GaussianPolicy(np.zeros(3), np.eye(3), diagonal=True)
    agent = REPS(ContextualBandit(A, np.zeros(3)), epsilon=0.5, n_samples=20, seed=1, policy=policy)
    with pytest.warns(UserWarning, match="^policy: the contexts vary"):
        agent.learn(20)
    assert agent.contextual is True and isinstance(agent.policy, LinearGaussianPolicy)
    quiet = REPS(
        ContextualBandit(A, np.zeros(3)),
        epsilon=0.5,
        n_samples=20,
        seed=1,
        policy=GaussianPolicy(np.zeros(3), np.eye(3)),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        quiet.learn(20)


@pytest.mark.parametrize("flag", ["no", 1, None])
def test_gaussian_policy_diagonal_must_be_a_bool(flag):
    with pytest.raises(ConfigurationError, match="^diagonal: expected True or False"):
        GaussianPolicy(np.zeros(2), np.eye(2), diagonal=flag)


def test_contextual_true_makes_the_default_policy_linear_as_contextual_none_does():
    """contextual=True once fitted C-REPS weights to a context-free GaussianPolicy
    (predict ignored s); it now runs the same C-REPS as contextual=None on that env."""
    A, a = np.array([[1.0, 0.0], [0.0, -1.0]]), np.array([0.5, 0.2])
    runs = {}
    for mode in (True, None):
        agent = REPS(ContextualBandit(A, a), epsilon=0.5, n_samples=30, seed=3, contextual=mode)
        agent.learn(30 * 6)
        assert isinstance(agent.policy, LinearGaussianPolicy)
        runs[mode] = agent
    np.testing.assert_array_equal(runs[True].policy.A, runs[None].policy.A)
    np.testing.assert_array_equal(runs[True].policy.a, runs[None].policy.a)
    np.testing.assert_array_equal(runs[True].policy.cov, runs[None].policy.cov)
    s = np.array([0.7, -0.4])
    assert np.linalg.norm(runs[True].policy.A) > 0.1  # the context moves the action
    np.testing.assert_array_equal(runs[True].predict(s), runs[None].predict(s))


class _WideContextBandit(ContextualBandit):
    """ContextualBandit with a 5-D context (quadratic value features: 20 columns)."""

    def __init__(self):
        super().__init__(np.eye(2, 5), np.zeros(2))


def test_creps_value_features_of_rank_n_minus_one_are_refused():
    """20 quadratic features of 20 contexts leave only the uniform weights (KL 0 every
    iteration, nothing learned): refused naming value_features; 40 samples learn."""
    agent = REPS(_WideContextBandit(), epsilon=0.5, n_samples=20, seed=0)
    with pytest.raises(ConfigurationError, match=r"value_features: .*rank 19.*n_samples > 20"):
        agent.learn(20)
    agent = REPS(_WideContextBandit(), epsilon=0.5, n_samples=40, seed=0)
    agent.learn(40 * 2)
    assert [round(h["sample_kl"], 6) for h in agent.history] == [0.5, 0.5]


class _BadContextBandit(ContextualBandit):
    """Reset observations NaN (``kind="nan"``) or growing by one value each episode."""

    def __init__(self, kind):
        super().__init__(np.eye(2), np.zeros(2))
        self.kind, self.n = kind, 0

    def reset(self, *, seed=None, options=None):
        s, info = super().reset(seed=seed)
        self.n += 1
        return (np.full_like(s, np.nan) if self.kind == "nan" else np.zeros(self.n)), info


@pytest.mark.parametrize("agent_cls", ["REPS", "HiREPS"])
def test_bad_reset_observations_are_refused_naming_the_episode(agent_cls):
    """A NaN context was blamed on varying contexts (HiREPS) or switched REPS to
    contextual for good before it was refused; ragged ones raised a bare numpy error."""
    cls = REPS if agent_cls == "REPS" else HiREPS
    agent = cls(_BadContextBandit("nan"), epsilon=0.5, n_samples=10, seed=0)
    with pytest.raises(ValueRangeError, match=r"env: reset\(\) observation of episode 0 is not"):
        agent.learn(10)
    if agent_cls == "REPS":
        assert agent.contextual is None and isinstance(agent.policy, GaussianPolicy)
    agent = cls(_BadContextBandit("ragged"), epsilon=0.5, n_samples=10, seed=0)
    with pytest.raises(ShapeError, match=r"episode 1 has 2 values, the first episode's had 1"):
        agent.learn(10)


def test_creps_weights_with_a_bound_beyond_log_n_are_the_log_n_solution():
    """KL(w||u) <= log N always, so eps = 1e20 is the constraint of eps = 5 (N = 50);
    the solver once returned weights on one sample off the feature constraint (0.72)."""
    rng = np.random.default_rng(0)
    S = rng.uniform(-1, 1, (50, 2))
    r = rng.normal(size=50) - S[:, 0]
    F = quadratic_features(S)
    ref = creps_weights(r, F, 5.0).numpy()
    for eps in (1e15, 1e20):
        w = creps_weights(r, F, eps).numpy()
        np.testing.assert_allclose(w, ref, atol=1e-9)
        np.testing.assert_allclose(w @ F, F.mean(axis=0), atol=1e-8)
