"""The task envs as a Gymnasium user combines them: several rendering envs in one
process (closing one leaves the others' frames alone), a render between a fast
rollout and a generic step, copies and pickles of envs with a rollout pool or a GL
context, and flags refused by type."""

from __future__ import annotations

import copy
import pickle

import _env_checks as ec
import gymnasium as gym
import numpy as np
import pytest

import arl_envs  # noqa: F401  (registers the ids)
from arl_envs.five_link import FiveLinkReachEpisodicEnv, known_good_omega
from arl_wrappers.errors import ConfigurationError


@ec.requires_osmesa
def test_closing_or_collecting_one_rendering_env_leaves_anothers_frames_alone() -> None:
    """Under OSMesa ``mujoco.Renderer.close`` deleted the GL objects of whichever
    context was current: closing env A after env B had rendered garbled every later
    frame of B (18,191 of 19,200 pixels off)."""
    res = ec.run_render_script(
        """
        import gc
        from arl_envs.five_link import FiveLinkReachEnv
        from arl_envs.via_points import ViaPointEnv
        train, ref = opened(ViaPointEnv)
        other, first = opened(FiveLinkReachEnv)
        ref = train.render()  # the train env's context is the current one
        other.close()
        closed = [changed(train.render(), ref) for _ in range(3)]
        other2, _ = opened(FiveLinkReachEnv)
        ref = train.render()
        del other2
        gc.collect()  # the renderer's finalizer
        collected = [int((train.render() != ref).any(-1).sum()) for _ in range(2)]
        report(first, FiveLinkReachEnv().render() is None, closed=closed, collected=collected)
        """
    )
    assert res["closed"] == [0, 0, 0]
    assert res["collected"] == [0, 0]


def test_a_render_between_a_fast_rollout_and_a_generic_step_changes_nothing() -> None:
    """``render()`` showed the batch's end in the inner env and marked it over, and the
    next generic step (``record_trajectory=True``) raised ResetNeeded."""
    omega = known_good_omega()

    def step_reward(render: bool) -> float:
        env = FiveLinkReachEpisodicEnv(record_trajectory=True)
        env.reset(seed=3)
        env.rollout_batch(np.stack([omega, 0.5 * omega]))
        if render:
            env.render()  # no render mode: None, but the state is shown all the same
        _, reward, *_ = env.step(omega)
        env.close()
        return float(reward)

    fast = FiveLinkReachEpisodicEnv()
    fast.reset(seed=3)
    _, expected, *_ = fast.step(omega)  # the same rollout through mujoco.rollout
    assert step_reward(True) == step_reward(False)
    assert step_reward(False) == pytest.approx(float(expected), abs=1e-9)


@pytest.mark.parametrize(
    "env_id",
    ["arl/FiveLinkReachEpisodic-v0", "arl/ViaPoint1Episodic-v0", "arl/PendulumSwingUpEpisodic-v0"],
)
def test_episodic_envs_copy_and_pickle_with_their_own_rollout_pool(env_id: str) -> None:
    env = gym.make(env_id)
    env.reset(seed=0)
    action = env.action_space.sample()
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    _, reward, *_ = env.step(action)
    for twin in twins:
        _, r, *_ = twin.step(action)
        assert r == reward  # the same next rollout, each on its own pool
        twin.close()
    env.close()


@ec.requires_osmesa
def test_a_step_env_that_rendered_copies_without_its_gl_context() -> None:
    res = ec.run_render_script(
        """
        import copy, pickle
        from arl_envs.five_link import FiveLinkReachEnv
        env, first = opened(FiveLinkReachEnv)
        twin = copy.deepcopy(env)
        again = pickle.loads(pickle.dumps(env))
        a = env.action_space.sample()
        obs = [e.step(a)[0].tolist() for e in (env, twin, again)]
        frames = [e.render() for e in (env, twin, again)]
        report(first, FiveLinkReachEnv().render() is None,
               same_obs=obs[0] == obs[1] == obs[2],
               same_frames=all(np.array_equal(frames[0], f) for f in frames[1:]))
        for e in (env, twin, again):
            e.close()
        """
    )
    assert res["same_obs"] and res["same_frames"]


@pytest.mark.parametrize("kwargs", [{"fast": "no"}, {"record_trajectory": "false"}])
def test_flags_are_refused_unless_bools(kwargs: dict) -> None:
    (name,) = kwargs
    with pytest.raises(ConfigurationError, match=rf"^{name}: expected True or False, got"):
        gym.make("arl/PendulumSwingUpEpisodic-v0", **kwargs)
