"""REPS keeps exploring when the optimum is far: the M-step options and their math.

The default ``m_step="adaptive"`` (and ``"decoupled"``) bound the covariance part of the
weighted-ML step by ``cov_epsilon``; ``entropy_rate`` bounds the entropy loss, ``min_std``
floors the standard deviations. Each mechanism is checked against a reference computed
here (closed-form Gaussian KL with NumPy/SciPy, SciPy's Gaussian entropy) and the
default against the failure of plain ML on an 8-D quadratic whose optimum lies 4.6
initial standard deviations away (``benchmarks/reps_exploration.py`` has the table).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import cho_factor, cho_solve
from scipy.stats import multivariate_normal

from arl_wrappers.errors import ARLError, ConfigurationError, ValueRangeError
from arl_wrappers.policy_search import REPS, GaussianPolicy, LinearGaussianPolicy

pytestmark = pytest.mark.usefixtures("one_thread")


class QuadraticBandit:
    """Reward ``-||omega - goal||^2``; no context (``low == high``); ``rollout_batch``."""

    def __init__(self, goal) -> None:
        self.goal = np.asarray(goal, dtype=np.float64)
        d = self.goal.shape[0]
        self.action_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.observation_space = spaces.Box(0.0, 0.0, (1,), np.float64)
        self.calls = 0

    def reset(self, *, seed=None, options=None):
        self.calls += 1
        return np.zeros(1), {}

    def step(self, omega):
        self.calls += 1
        e = np.asarray(omega, dtype=np.float64) - self.goal
        return np.zeros(1), -float(e @ e), True, False, {}

    def rollout_batch(self, omegas):
        self.calls += 1
        e = np.asarray(omegas, dtype=np.float64) - self.goal
        return {"rewards": -np.sum(e * e, axis=1)}


class ContextualBandit:
    """Context ``s ~ U[-1, 1]^k``; reward ``-||omega - (A s + a)||^2``."""

    def __init__(self, A, a) -> None:
        self.A, self.a = np.asarray(A, float), np.asarray(a, float)
        d, k = self.A.shape
        self.action_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.observation_space = spaces.Box(-1.0, 1.0, (k,), np.float64)
        self.rng = np.random.default_rng(0)

    def reset(self, *, seed=None, options=None):
        self.rng = np.random.default_rng(seed)
        self.s = self.rng.uniform(-1.0, 1.0, self.A.shape[1])
        return self.s.copy(), {}

    def step(self, omega):
        e = np.asarray(omega, float) - (self.A @ self.s + self.a)
        return self.s.copy(), -float(e @ e), True, False, {}


def far_goal(d: int, dist: float, seed: int) -> np.ndarray:
    """A goal ``dist`` away from the origin in a random direction (as in the benchmark)."""
    u = np.random.default_rng(1000 + seed).standard_normal(d)
    return dist * u / np.linalg.norm(u)


def cov_kl(cov: np.ndarray, cov_old: np.ndarray) -> float:
    """Reference ``KL(N(0, cov) || N(0, cov_old))`` via SciPy Cholesky and slogdet."""
    d = cov.shape[0]
    tr = float(np.trace(cho_solve(cho_factor(cov_old), cov)))
    return 0.5 * (tr - d + np.linalg.slogdet(cov_old)[1] - np.linalg.slogdet(cov)[1])


def mean_kl(dm: np.ndarray, cov_old: np.ndarray) -> float:
    """Reference mean part ``0.5 E[dm^T cov_old^-1 dm]`` over the rows of dm (n, d)."""
    sol = cho_solve(cho_factor(cov_old), dm.T)
    return 0.5 * float(np.mean(np.sum(dm.T * sol, axis=0)))


class Tracker:
    """Callback recording (old policy, ML refit of the old policy, new policy, record)."""

    def __init__(self, agent: REPS) -> None:
        self.agent = agent
        self.prev = agent.policy.copy()
        self.steps: list[tuple] = []

    def __call__(self, loc) -> None:
        a = self.agent
        batch, w = loc["batch"], a.last_weights
        if isinstance(a.policy, LinearGaussianPolicy) and isinstance(self.prev, GaussianPolicy):
            # the first C-REPS iteration turns N(mu, Sigma) into N(mu + 0 s, Sigma)
            k = batch.contexts.shape[1]
            self.prev = LinearGaussianPolicy(
                self.prev.mean, np.zeros((self.prev.dim, k)), self.prev.cov
            )
        ml = self.prev.copy()
        if isinstance(ml, LinearGaussianPolicy):
            ml.fit(batch.omegas, batch.contexts, w)
        else:
            ml.fit(batch.omegas, w)
        self.steps.append((self.prev, ml, a.policy.copy(), loc["record"], batch, w))
        self.prev = a.policy.copy()


# --------------------------------------------------------------------------------------
# the default keeps exploring
# --------------------------------------------------------------------------------------


def test_default_reaches_an_optimum_far_from_the_start():
    """8-D quadratic, optimum 4.6 initial stds away, defaults (eps 0.5, 50 samples),
    4,000 episodes: within 0.3 for every seed (measured <= 1e-5). Plain ML (the old
    default) stalls 0.76-1.05 away on these seeds."""
    ml_dists = []
    for seed in range(3):
        goal = far_goal(8, 4.6, seed)
        agent = REPS(QuadraticBandit(goal), seed=seed)
        agent.learn(4000)
        assert np.linalg.norm(agent.predict() - goal) < 0.3
        ml = REPS(QuadraticBandit(goal), seed=seed, m_step="ml")
        ml.learn(4000)
        ml_dists.append(np.linalg.norm(ml.predict() - goal))
    assert min(ml_dists) > 0.3  # the control: the problem defeats plain ML


def test_default_still_converges_near_the_start():
    """Optimum 0.5 away (8-D): the cost of the bound is small. 1,000 episodes: within 0.1
    (measured 0.022; plain ML 0.026; over 10 seeds at most 0.044 and 0.062); 4,000
    episodes: within 1e-3 (measured 1e-6; plain ML stalls at 0.009)."""
    goal = far_goal(8, 0.5, 0)
    agent = REPS(QuadraticBandit(goal), seed=0)
    agent.learn(1000)
    assert np.linalg.norm(agent.predict() - goal) < 0.1
    agent.learn(3000)
    assert np.linalg.norm(agent.predict() - goal) < 1e-3
    # near the optimum the path is short: some iterations take the plain ML step
    assert any(not rec["cov_bounded"] for rec in agent.history)


def test_plain_ml_is_still_the_exact_weighted_ml_fit():
    """``m_step="ml"`` (what the paper's experiments must pin) is the old update, bit for bit."""
    agent = REPS(QuadraticBandit(far_goal(4, 2.0, 1)), n_samples=20, seed=3, m_step="ml")
    tr = Tracker(agent)
    agent.learn(20 * 5, callback=tr)
    for _old, ml, new, rec, _b, _w in tr.steps:
        np.testing.assert_array_equal(new.mean, ml.mean)
        np.testing.assert_array_equal(new.chol, ml.chol)
        assert "cov_step" not in rec and rec["m_step_nu"] is None


# --------------------------------------------------------------------------------------
# the math of each mechanism against references
# --------------------------------------------------------------------------------------


def test_decoupled_covariance_step_meets_its_kl_bound_exactly():
    """Sigma = (1 - s) Sigma_old + s Sigma_ML with KL(N(0, Sigma) || N(0, Sigma_old)) =
    cov_epsilon whenever s < 1 (else the ML step is within the bound); the mean is the ML
    mean; the logged Gaussian KL is the sum of the mean and covariance parts."""
    eps = 0.1
    agent = REPS(QuadraticBandit(far_goal(6, 4.0, 2)), seed=2, m_step="decoupled")
    tr = Tracker(agent)
    agent.learn(50 * 12, callback=tr)
    n_active = 0
    for old, ml, new, rec, _b, _w in tr.steps:
        s = rec["cov_step"]
        assert 0.0 < s <= 1.0 and rec["mean_step"] == 1.0
        np.testing.assert_allclose(new.mean, ml.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(new.cov, (1 - s) * old.cov + s * ml.cov, rtol=1e-10, atol=1e-14)
        if s < 1.0:
            n_active += 1
            assert cov_kl(new.cov, old.cov) == pytest.approx(eps, rel=1e-8)
            # the largest such step: a slightly longer one breaks the bound
            longer = (1 - s - 1e-4) * old.cov + (s + 1e-4) * ml.cov
            assert cov_kl(longer, old.cov) > eps
        else:
            assert cov_kl(ml.cov, old.cov) <= eps * (1 + 1e-9)
        total = mean_kl((new.mean - old.mean)[None], old.cov) + cov_kl(new.cov, old.cov)
        assert rec["kl"] == pytest.approx(total, rel=1e-8)
    assert n_active >= 6  # the bound is active, not trivially met


def test_mean_bound_for_contextual_reps_is_met_exactly():
    """C-REPS with ``mean_epsilon``: W = W_old + t (W_ML - W_old) with the mean KL,
    averaged over the sampled contexts, equal to mean_epsilon when t < 1."""
    A = np.array([[1.0, -0.5], [0.3, 0.8], [-1.0, 0.2]]) * 3.0
    a = np.array([2.5, -2.0, 3.0])
    agent = REPS(
        ContextualBandit(A, a), n_samples=40, seed=5, m_step="decoupled", mean_epsilon=0.05
    )
    tr = Tracker(agent)
    agent.learn(40 * 6, callback=tr)
    assert agent.contextual is True
    n_cut = 0
    for old, ml, new, rec, batch, _w in tr.steps:
        assert isinstance(new, LinearGaussianPolicy)
        t, s = rec["mean_step"], rec["cov_step"]
        np.testing.assert_allclose(new.W, old.W + t * (ml.W - old.W), rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(new.cov, (1 - s) * old.cov + s * ml.cov, rtol=1e-10, atol=1e-14)
        psi = np.concatenate([np.ones((batch.contexts.shape[0], 1)), batch.contexts], axis=1)
        kl_m = mean_kl(psi @ (new.W - old.W).T, old.cov)
        if t < 1.0:
            n_cut += 1
            assert kl_m == pytest.approx(0.05, rel=1e-9)
        else:
            assert kl_m <= 0.05 * (1 + 1e-9)
        if s < 1.0:
            assert cov_kl(new.cov, old.cov) == pytest.approx(0.1, rel=1e-8)
    assert n_cut >= 3


def test_adaptive_gate_follows_the_evolution_path():
    """The gate recomputed here: p <- 0.7 p + sqrt(0.3 * 1.7 * n_eff) L_old^-1 dmu,
    bounded iff ||p||^2 / d > 1 or n_eff < 2 d; unbounded iterations take the exact ML
    step, bounded ones meet the covariance bound."""
    d = 5
    agent = REPS(QuadraticBandit(far_goal(d, 3.0, 4)), n_samples=60, seed=4)
    tr = Tracker(agent)
    agent.learn(60 * 25, callback=tr)
    p = np.zeros(d)
    seen = set()
    for old, ml, new, rec, _b, w in tr.steps:
        n_eff = 1.0 / np.sum(w * w)
        z = np.linalg.solve(np.linalg.cholesky(old.cov), new.mean - old.mean)
        p = 0.7 * p + math.sqrt(0.3 * 1.7 * n_eff) * z
        ratio = float(p @ p) / d
        assert rec["path_ratio"] == pytest.approx(ratio, rel=1e-6)
        assert rec["cov_bounded"] == (ratio > 1.0 or n_eff < 2 * d)
        seen.add(rec["cov_bounded"])
        if not rec["cov_bounded"]:
            assert rec["cov_step"] == 1.0
            np.testing.assert_array_equal(new.chol, ml.chol)
        elif rec["cov_step"] < 1.0:
            assert cov_kl(new.cov, old.cov) == pytest.approx(0.1, rel=1e-8)
    assert seen == {True, False}  # both regimes occur: far (moving), then near


def test_entropy_bound_is_met_exactly():
    """``entropy_rate``: H(new) >= H(old) - rate * d with equality (SciPy's entropy) when
    active; the covariance is then c Sigma_ML (the fit's I-projection onto the bound)."""
    rate, d = 0.03, 6
    agent = REPS(QuadraticBandit(far_goal(d, 3.0, 6)), seed=6, m_step="ml", entropy_rate=rate)
    tr = Tracker(agent)
    agent.learn(50 * 10, callback=tr)
    n_active = 0
    for old, ml, new, rec, _b, _w in tr.steps:
        h_old = multivariate_normal(old.mean, old.cov).entropy()
        h_new = multivariate_normal(new.mean, new.cov).entropy()
        c = rec["entropy_scale"]
        np.testing.assert_allclose(new.cov, c * ml.cov, rtol=1e-10, atol=1e-14)
        np.testing.assert_array_equal(new.mean, ml.mean)
        if c > 1.0:
            n_active += 1
            assert h_new == pytest.approx(h_old - rate * d, abs=1e-9)
        else:
            assert h_new >= h_old - rate * d - 1e-12
    assert n_active >= 5


@pytest.mark.parametrize("diagonal", [False, True])
def test_min_std_floors_the_principal_standard_deviations(diagonal):
    """``min_std``: eigenvalues of the covariance >= min_std^2, the ML fit's eigenvectors
    kept (a diagonal policy stays diagonal), eigenvalues above the floor unchanged."""
    floor = 0.4
    pol = GaussianPolicy(np.zeros(4), np.eye(4), diagonal=diagonal)
    agent = REPS(
        QuadraticBandit(far_goal(4, 1.0, 7)), seed=7, policy=pol, m_step="ml", min_std=floor
    )
    tr = Tracker(agent)
    agent.learn(50 * 10, callback=tr)
    assert any(rec["std_floored"] for *_, rec, _b, _w in tr.steps)
    for _old, ml, new, _rec, _b, _w in tr.steps:
        vals_ml, vecs = np.linalg.eigh(ml.cov)
        expect = (vecs * np.maximum(vals_ml, floor**2)) @ vecs.T
        np.testing.assert_allclose(new.cov, expect, rtol=1e-10, atol=1e-14)
        assert np.linalg.eigvalsh(new.cov).min() >= floor**2 * (1 - 1e-10)
        if diagonal:
            assert np.count_nonzero(new.cov - np.diag(np.diag(new.cov))) == 0


@settings(max_examples=40, deadline=None)
@given(
    d=st.integers(1, 5),
    seed=st.integers(0, 2**32 - 1),
    log_bound=st.floats(-6.0, 2.0),
    spread=st.floats(0.01, 3.0),
)
def test_cov_step_solver_against_the_reference_kl(d, seed, log_bound, spread):
    """Any SPD pair and bound: s in [0, 1], KL(s) <= bound, = bound when s < 1."""
    from arl_wrappers.policy_search.agents import _cov_step

    rng = np.random.default_rng(seed)
    X = rng.standard_normal((d, d))
    cov_old = X @ X.T + 0.1 * np.eye(d)
    Y = rng.standard_normal((d, d)) * spread
    cov_ml = Y @ Y.T + 1e-3 * np.eye(d)
    bound = math.exp(log_bound)
    s, kl = _cov_step(cov_ml, np.linalg.cholesky(cov_old), bound)
    assert 0.0 <= s <= 1.0
    ref = cov_kl((1 - s) * cov_old + s * cov_ml, cov_old)
    assert kl == pytest.approx(ref, rel=1e-7, abs=1e-12)
    assert ref <= bound * (1 + 1e-7) + 1e-12
    if s < 1.0:
        assert ref == pytest.approx(bound, rel=1e-6)


# --------------------------------------------------------------------------------------
# persistence and validation
# --------------------------------------------------------------------------------------


def test_save_load_keeps_the_options_and_the_path(tmp_path):
    """A run saved halfway and continued gives the run without the break (the evolution
    path is saved); the options are saved; an old file (no new keys) loads unchanged."""
    goal = far_goal(3, 3.0, 8)
    kw = dict(n_samples=20, seed=8, cov_epsilon=0.07, mean_epsilon=0.4, entropy_rate=0.2)
    ref = REPS(QuadraticBandit(goal), min_std=1e-3, **kw)
    ref.learn(20 * 8)
    half = REPS(QuadraticBandit(goal), min_std=1e-3, **kw)
    half.learn(20 * 4)
    half.save(tmp_path / "a.json")
    back = REPS.load(tmp_path / "a.json", env=QuadraticBandit(goal))
    assert (back.m_step, back.cov_epsilon, back.mean_epsilon) == ("adaptive", 0.07, 0.4)
    assert (back.entropy_rate, back.min_std) == (0.2, 1e-3)
    np.testing.assert_array_equal(back._path, half._path)
    back.learn(20 * 4)
    np.testing.assert_array_equal(back.policy.mean, ref.policy.mean)
    np.testing.assert_array_equal(back.policy.cov, ref.policy.cov)
    # a file of the old format: no new keys, m_step "ml"
    import json

    old = REPS(QuadraticBandit(goal), n_samples=20, seed=1, m_step="ml")
    old.save(tmp_path / "old.json")
    doc = json.loads((tmp_path / "old.json").read_text())
    for key in ("cov_epsilon", "mean_epsilon", "entropy_rate", "min_std"):
        del doc["config"][key]
    doc["extra"] = {}
    (tmp_path / "old.json").write_text(json.dumps(doc))
    loaded = REPS.load(tmp_path / "old.json", env=QuadraticBandit(goal))
    assert loaded.m_step == "ml" and loaded.entropy_rate is None and loaded.min_std is None


@pytest.mark.parametrize("name", ["cov_epsilon", "mean_epsilon", "entropy_rate", "min_std"])
@pytest.mark.parametrize("value", [0.0, -0.1, float("nan"), float("inf"), "0.1", [0.1], True])
def test_bad_option_values_are_refused_naming_the_argument(name, value):
    env = QuadraticBandit(np.ones(2))
    with pytest.raises(ValueRangeError) as exc:
        REPS(env, **{name: value})
    assert str(exc.value).startswith(name)
    assert env.calls == 0


def test_a_huge_min_std_is_refused():
    with pytest.raises(ValueRangeError, match="^min_std"):
        REPS(QuadraticBandit(np.ones(2)), min_std=1e200)


def test_unknown_m_step_is_refused():
    with pytest.raises(ConfigurationError, match="^m_step"):
        REPS(QuadraticBandit(np.ones(2)), m_step="entropy")


_ANY = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-5, 5),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
    st.lists(st.floats(0.1, 1.0), max_size=2),
)


@settings(max_examples=50, deadline=None)
@given(
    name=st.sampled_from(["cov_epsilon", "mean_epsilon", "entropy_rate", "min_std"]),
    value=_ANY,
)
def test_any_option_value_is_accepted_or_refused_by_name(name, value):
    """Accepted iff a finite number > 0 (None also for the optional ones); otherwise an
    ARLError naming the argument, raised before the env is touched."""
    env = QuadraticBandit(np.ones(2))
    ok_number = (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )
    if name == "min_std" and ok_number:
        ok_number = value <= 1e100  # its square, the variance floor, must be finite
    ok = ok_number or (value is None and name != "cov_epsilon")
    if ok:
        agent = REPS(env, n_samples=5, **{name: value})
        assert getattr(agent, name) == (None if value is None else float(value))
        agent.learn(5)  # and it runs
    else:
        with pytest.raises(ARLError) as exc:
            REPS(env, **{name: value})
        assert str(exc.value).startswith(name)
        assert env.calls == 0
