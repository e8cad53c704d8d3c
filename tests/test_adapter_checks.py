"""Constructor checks of the adapters: SB3 callback/VecEnv wrapper, REPS/HiREPS, WebOracle
and the replay options. Bad input is refused at construction, naming the argument."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from _learners import frozen_learner
from gymnasium import spaces

from arl_wrappers.errors import ConfigurationError
from arl_wrappers.policy_search import REPS, GaussianPolicy, HiREPS, MixturePolicy


def _refused(exc_type: type[Exception], name: str, call: Any) -> str:
    with pytest.raises(exc_type) as info:
        call()
    message = str(info.value)
    assert message.startswith(f"{name}:"), message
    return message


# --------------------------------------------------------------------------------------
# SB3
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sb3() -> Any:
    pytest.importorskip("stable_baselines3")
    from arl_wrappers import sb3 as module

    return module


@pytest.fixture()
def venv() -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: gym.make("CartPole-v1")])
    yield env
    env.close()


class _NoRewards:
    """Has update() and model, but not rewards_for() / reward()."""

    model = object()

    def update(self, episodes: Any, policy_update: Any = None) -> list[Any]:
        return []


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"policy_update": "reps"}, "policy_update"),
        ({"policy_update": 0.5}, "policy_update"),
        ({"bootstrap_truncated": "no"}, "bootstrap_truncated"),
        ({"bootstrap_truncated": 0}, "bootstrap_truncated"),
        ({"info_key": ""}, "info_key"),
        ({"info_key": 3}, "info_key"),
        ({"refit_every": True}, "refit_every"),
        ({"verbose": "1"}, "verbose"),
    ],
)
def test_callback_refuses_bad_arguments(sb3: Any, kwargs: dict[str, Any], name: str) -> None:
    _refused(
        ConfigurationError, name, lambda: sb3.ActiveRewardCallback(frozen_learner(2), **kwargs)
    )


@pytest.mark.parametrize("learner", [None, "learner", _NoRewards()])
def test_callback_refuses_a_learner_without_its_methods(sb3: Any, learner: Any) -> None:
    _refused(ConfigurationError, "learner", lambda: sb3.ActiveRewardCallback(learner))


def test_callback_keeps_valid_arguments(sb3: Any) -> None:
    def update(rewards: Any) -> Any:
        return rewards

    cb = sb3.ActiveRewardCallback(
        frozen_learner(2), policy_update=update, bootstrap_truncated=False, info_key="ep"
    )
    assert cb.policy_update is update and cb.bootstrap_truncated is False
    assert cb.info_key == "ep"
    assert (
        sb3.ActiveRewardCallback(
            frozen_learner(2), bootstrap_truncated=np.True_
        ).bootstrap_truncated
        is True
    )


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"learner": None}, "learner"),
        ({"learner": _NoRewards()}, "learner"),
        ({"policy_update": "reps"}, "policy_update"),
        ({"auto_update": "yes"}, "auto_update"),
        ({"info_key": None}, "info_key"),
        ({"update_every": True}, "update_every"),
    ],
)
def test_vec_env_wrapper_refuses_bad_arguments(
    sb3: Any, venv: Any, kwargs: dict[str, Any], name: str
) -> None:
    args = {"learner": frozen_learner(2), **kwargs}
    _refused(ConfigurationError, name, lambda: sb3.ActiveRewardVecEnvWrapper(venv, **args))


def test_vec_env_wrapper_keeps_valid_arguments(sb3: Any, venv: Any) -> None:
    wrapped = sb3.ActiveRewardVecEnvWrapper(venv, frozen_learner(2), auto_update=False)
    assert wrapped.auto_update is False and wrapped.update_every == 10


# --------------------------------------------------------------------------------------
# REPS / HiREPS
# --------------------------------------------------------------------------------------


class _Bandit(gym.Env):
    """One step = one rollout: reward -||omega||^2; constant observation."""

    def __init__(self, d: int = 2) -> None:
        self.action_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.observation_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        return np.zeros(1), {}

    def step(self, action: Any) -> Any:
        self.steps += 1
        a = np.asarray(action, dtype=np.float64)
        return np.zeros(1), -float(a @ a), True, False, {"outcome": a.copy()}


def _mixture(n: int, d: int = 2) -> MixturePolicy:
    rng = np.random.default_rng(0)
    return MixturePolicy.from_prior(np.zeros(d), np.eye(d), n_options=n, rng=rng)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"init_mean": 5}, "init_mean"),
        ({"init_mean": [5.0, 5.0], "init_std": 3}, "init_mean"),
        ({"init_std": 3}, "init_std"),
    ],
)
def test_reps_refuses_prior_arguments_next_to_a_policy(kwargs: dict[str, Any], name: str) -> None:
    env = _Bandit()
    policy = GaussianPolicy(np.zeros(2), np.eye(2))
    _refused(ConfigurationError, name, lambda: REPS(env, policy=policy, **kwargs))
    assert env.steps == 0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"init_mean": [1.0, 1.0]}, "init_mean"), ({"init_std": 3.0}, "init_std")],
)
def test_hireps_refuses_prior_arguments_next_to_a_policy(kwargs: dict[str, Any], name: str) -> None:
    _refused(ConfigurationError, name, lambda: HiREPS(_Bandit(), policy=_mixture(5), **kwargs))


def test_hireps_refuses_an_n_options_that_is_not_the_policys() -> None:
    env = _Bandit()
    message = _refused(
        ConfigurationError, "n_options", lambda: HiREPS(env, policy=_mixture(5), n_options=100)
    )
    assert "5" in message
    assert env.steps == 0


def test_hireps_takes_n_options_and_p_min_from_the_policy() -> None:
    agent = HiREPS(_Bandit(), policy=_mixture(5))
    assert agent.n_options == 5 and agent.p_min == pytest.approx(0.1 / 5)
    assert HiREPS(_Bandit(), policy=_mixture(5), n_options=5).n_options == 5
    default = HiREPS(_Bandit(), seed=0)  # no policy: 100 options, as before
    assert default.n_options == default.policy.n_options == 100
    assert default.p_min == pytest.approx(0.1 / 100)


@pytest.mark.parametrize("m_step", ["ml", "trust_region"])
def test_reps_refuses_mean_epsilon_with_an_m_step_that_ignores_it(m_step: str) -> None:
    env = _Bandit()
    _refused(ConfigurationError, "mean_epsilon", lambda: REPS(env, m_step=m_step, mean_epsilon=0.1))
    assert env.steps == 0
    assert REPS(_Bandit(), m_step="decoupled", mean_epsilon=0.1).mean_epsilon == 0.1


@pytest.mark.parametrize("m_step", ["ml", "trust_region"])
def test_reps_refuses_a_cov_epsilon_the_m_step_ignores(m_step: str) -> None:
    env = _Bandit()
    message = _refused(
        ConfigurationError, "cov_epsilon", lambda: REPS(env, m_step=m_step, cov_epsilon=0.3)
    )
    assert repr(m_step) in message
    assert env.steps == 0
    assert REPS(_Bandit(), m_step=m_step, cov_epsilon=0.1).cov_epsilon == 0.1  # the default
    for bounded in ("adaptive", "decoupled"):
        assert REPS(_Bandit(), m_step=bounded, cov_epsilon=0.3).cov_epsilon == 0.3


def test_saved_agents_still_load(tmp_path: Path) -> None:
    """load() passes the saved policy; the saved prior settings come back as attributes."""
    agent = HiREPS(_Bandit(), n_samples=20, n_options=6, init_std=2.0, p_min=0.2, seed=0)
    agent.learn(40)
    assert agent.policy.n_options < 6  # pruned: the saved n_options is not the policy's
    agent.save(tmp_path / "h.json")
    back = HiREPS.load(tmp_path / "h.json", env=_Bandit())
    assert (back.n_options, back.init_std, back.p_min) == (6, 2.0, 0.2)
    assert back.policy.n_options == agent.policy.n_options
    with pytest.raises(ConfigurationError, match="^init_std:"):
        HiREPS.load(tmp_path / "h.json", init_std=3.0)

    reps = REPS(_Bandit(), n_samples=10, init_mean=[1.0, 2.0], init_std=0.5, seed=0)
    reps.save(tmp_path / "r.json")
    loaded = REPS.load(tmp_path / "r.json")
    assert loaded.init_std == 0.5 and loaded.init_mean.tolist() == [1.0, 2.0]
    # a file saved before mean_epsilon was refused with m_step="ml" (which ignored it)
    ml = REPS(_Bandit(), n_samples=10, m_step="ml", seed=0)
    ml.save(tmp_path / "ml.json")
    doc = json.loads((tmp_path / "ml.json").read_text())
    doc["config"]["mean_epsilon"] = 0.3
    doc["config"]["cov_epsilon"] = 0.25  # and a cov_epsilon it ignored
    (tmp_path / "ml.json").write_text(json.dumps(doc))
    back_ml = REPS.load(tmp_path / "ml.json")
    assert (back_ml.m_step, back_ml.mean_epsilon, back_ml.cov_epsilon) == ("ml", None, 0.1)
    # an adaptive file loaded with m_step="ml": its bounds are dropped, not refused
    bounded = REPS(_Bandit(), n_samples=10, cov_epsilon=0.25, mean_epsilon=0.3, seed=0)
    bounded.save(tmp_path / "ad.json")
    as_ml = REPS.load(tmp_path / "ad.json", m_step="ml")
    assert (as_ml.m_step, as_ml.mean_epsilon, as_ml.cov_epsilon) == ("ml", None, 0.1)
    kept = REPS.load(tmp_path / "ad.json")
    assert (kept.m_step, kept.mean_epsilon, kept.cov_epsilon) == ("adaptive", 0.3, 0.25)
    with pytest.raises(ConfigurationError, match="^cov_epsilon:"):
        REPS.load(tmp_path / "ad.json", m_step="ml", cov_epsilon=0.25)  # given: refused


# --------------------------------------------------------------------------------------
# WebOracle and the replay options
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ui() -> Any:
    pytest.importorskip("imageio.v3")
    from arl_wrappers import ui as module

    return module


def _factory() -> Any:
    return gym.make("CartPole-v1", render_mode="rgb_array")


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"frame_skip": 5}, "frame_skip"),
        ({"make_kwargs": {"width": 32}}, "make_kwargs"),
        ({"env_factory": _factory}, "env_factory"),
        ({"outcome_fn": lambda traj: np.zeros(2)}, "outcome_fn"),
    ],
)
def test_web_oracle_refuses_renderer_options_next_to_a_renderer(
    ui: Any, tmp_path: Path, kwargs: dict[str, Any], name: str
) -> None:
    def renderer(episode: Any) -> None:
        return None

    _refused(
        ConfigurationError,
        name,
        lambda: ui.WebOracle(renderer=renderer, media_dir=tmp_path, print_fn=None, **kwargs),
    )
    group = ui.RendererOptions(frame_skip=2)
    _refused(
        ConfigurationError,
        "renderer_options",
        lambda: ui.WebOracle(
            renderer=renderer, renderer_options=group, media_dir=tmp_path, print_fn=None
        ),
    )


def test_web_oracle_refuses_name_with_raters(ui: Any, tmp_path: Path) -> None:
    message = _refused(
        ConfigurationError,
        "name",
        lambda: ui.WebOracle(name="ann", raters=["bo", "cy"], media_dir=tmp_path, print_fn=None),
    )
    assert "raters" in message


def test_web_oracle_refuses_make_kwargs_with_env_factory(ui: Any, tmp_path: Path) -> None:
    _refused(
        ConfigurationError,
        "make_kwargs",
        lambda: ui.WebOracle(
            env_factory=_factory, make_kwargs={"width": 32}, media_dir=tmp_path, print_fn=None
        ),
    )


def test_replay_refuses_make_kwargs_with_env_factory(ui: Any, tmp_path: Path) -> None:
    from arl_wrappers.episode import Episode, Replay

    _refused(
        ConfigurationError,
        "make_kwargs",
        lambda: ui.ReplayOptions(env_factory=_factory, make_kwargs={"width": 32}),
    )
    opts = ui.ReplayOptions(env_factory=_factory)
    _refused(
        ConfigurationError,
        "make_kwargs",
        lambda: ui.EpisodeRenderer(tmp_path, options=opts, make_kwargs={"width": 32}),
    )
    _refused(
        ConfigurationError,
        "make_kwargs",
        lambda: ui.EpisodeRenderer(tmp_path, env_factory=_factory, make_kwargs={"width": 32}),
    )
    renderer = ui.EpisodeRenderer(tmp_path, make_kwargs={"width": 32})
    _refused(ConfigurationError, "make_kwargs", lambda: setattr(renderer, "env_factory", _factory))
    assert renderer.env_factory is None  # unchanged
    episode = Episode(
        outcome=np.zeros(2),
        episode_id="e",
        replay=Replay(seed=0, actions=[0], env_id="CartPole-v1"),
    )
    made: list[Any] = []

    def factory() -> Any:
        made.append(1)
        return _factory()

    _refused(
        ConfigurationError,
        "make_kwargs",
        lambda: ui.replay_episode(episode, factory, make_kwargs={"width": 32}),
    )
    _refused(
        ConfigurationError,
        "make_kwargs",
        lambda: ui.render_episode(episode, tmp_path / "m", options=opts, make_kwargs={"width": 32}),
    )
    assert made == [] and not (tmp_path / "m").exists()
