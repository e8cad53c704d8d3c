"""arl_wrappers.ui.replay: re-simulating recorded episodes and encoding their videos."""

from __future__ import annotations

import copy
import ctypes.util
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

gym = pytest.importorskip("gymnasium")
iio = pytest.importorskip("imageio.v3")

from arl_wrappers import ConsoleOracle, Episode, Replay, Trajectory  # noqa: E402
from arl_wrappers.ui import replay as replay_mod  # noqa: E402
from arl_wrappers.ui.replay import (  # noqa: E402
    EpisodeRenderer,
    ReplayWarning,
    encode_video,
    render_episode,
    replay_episode,
    video_filename,
)

ENV_ID = "InvertedPendulum-v5"
SIZE = {"width": 96, "height": 72}
needs_osmesa = pytest.mark.skipif(
    os.environ.get("MUJOCO_GL") == "osmesa" and ctypes.util.find_library("OSMesa") is None,
    reason="MuJoCo's headless renderer needs libOSMesa (apt-get install libosmesa6)",
)


def pendulum_outcome(traj: Trajectory) -> np.ndarray:
    """Final cart position and pole angle (the env's observation[:2])."""
    return np.asarray(traj.observations[-1][:2], dtype=np.float64)


def record_pendulum(seed: int, n_steps: int = 12, *, state: Any = None) -> Episode:
    """Run InvertedPendulum with small deterministic actions; an Episode with a replay."""
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=seed)
    if state is not None:
        env.unwrapped.set_state(*state)
        obs = env.unwrapped._get_obs()
    rng = np.random.default_rng(seed)
    traj = Trajectory(observations=[obs])
    for _ in range(n_steps):
        action = rng.uniform(-0.5, 0.5, size=(1,)).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        traj.observations.append(obs)
        traj.actions.append(action.tolist())
        traj.rewards.append(float(reward))
        traj.infos.append(info)
        if terminated or truncated:
            break
    env.close()
    initial = None
    if state is not None:
        initial = {"qpos": state[0], "qvel": state[1]}
    return Episode(
        outcome=pendulum_outcome(traj),
        episode_id=f"pend-{seed}",
        true_return=float(sum(traj.rewards)),
        trajectory=traj,
        replay=Replay(
            seed=None if state is not None else seed,
            actions=list(traj.actions),
            initial_state=initial,
            env_id=ENV_ID,
        ),
    )


class CounterEnv(gym.Env):
    """A tiny deterministic env: the state moves by the action; renders a moving bar."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self, size: tuple[int, int] = (31, 45), drift: float = 0.0, gray: bool = False
    ) -> None:
        self.observation_space = gym.spaces.Box(-100, 100, shape=(1,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1, 1, shape=(1,), dtype=np.float64)
        self.render_mode = "rgb_array"
        self.size = size
        self.drift = drift
        self.gray = gray
        self.x = 0.0
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1, 1)) + self.drift
        self.t = 0
        return np.array([self.x]), {}

    def step(self, action: Any) -> Any:
        self.x += float(np.asarray(action).reshape(-1)[0])
        self.t += 1
        done = self.t >= 5
        info = {"outcome": np.array([self.x, self.t])} if done else {}
        return np.array([self.x]), -abs(self.x), False, done, info

    def render(self) -> np.ndarray:
        frame = np.zeros((*self.size, 3), dtype=np.uint8)
        frame[:, (self.t * 7) % self.size[1]] = 255
        return frame[..., 0] if self.gray else frame


def counter_episode(seed: int = 3) -> Episode:
    env = CounterEnv()
    env.reset(seed=seed)
    actions = [[0.5], [-0.25], [0.125], [0.0], [0.25]]
    rewards, info = [], {}
    for a in actions:
        _, r, _, _, info = env.step(a)
        rewards.append(r)
    return Episode(
        outcome=info["outcome"],
        episode_id="counter",
        true_return=float(sum(rewards)),
        replay=Replay(seed=seed, actions=actions),
    )


# ----------------------------------------------------------------------- replay
def test_replay_reproduces_outcome_and_return() -> None:
    ep = record_pendulum(seed=5)
    result = replay_episode(ep, outcome_fn=pendulum_outcome, warn=False)
    assert result.check.compared == "outcome_fn" and result.check.matched is True
    assert result.check.error == pytest.approx(0.0, abs=1e-9)
    assert result.n_steps == len(ep.replay.actions)
    np.testing.assert_allclose(result.trajectory.rewards, ep.trajectory.rewards)
    # without an outcome_fn the return is compared
    result = replay_episode(ep, warn=False)
    assert result.check.compared == "true_return" and result.check.matched is True
    assert result.episode_return == pytest.approx(ep.true_return)


def test_replay_uses_info_outcome_and_reports_a_mismatch() -> None:
    ep = counter_episode()
    ok = replay_episode(ep, lambda: CounterEnv())
    assert ok.check.compared == "info['outcome']" and ok.check.matched is True
    # an env that starts elsewhere under the same seed is not reproduced: warned
    with pytest.warns(ReplayWarning, match="differs from the recorded outcome"):
        bad = replay_episode(ep, lambda: CounterEnv(drift=0.5))
    assert bad.check.matched is False and bad.check.error == pytest.approx(0.5)


def test_replay_from_initial_state_and_unseeded_warning() -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    qpos = np.array([0.1, -0.05])
    qvel = np.array([0.2, 0.3])
    env.close()
    ep = record_pendulum(seed=11, state=(qpos, qvel))
    assert ep.replay.seed is None
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReplayWarning)  # a state is enough: no warning
        result = replay_episode(ep, outcome_fn=pendulum_outcome)
    assert result.check.matched is True
    # the full-physics state vector form restores the same start
    import mujoco

    probe = gym.make(ENV_ID)
    probe.reset(seed=0)
    probe.unwrapped.set_state(qpos, qvel)
    model, data = probe.unwrapped.model, probe.unwrapped.data
    full = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, full, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    probe.close()
    ep.replay.initial_state = full
    assert replay_episode(ep, outcome_fn=pendulum_outcome).check.matched is True
    # neither seed nor state: the replay cannot be deterministic, and says so
    ep.replay.initial_state = None
    with pytest.warns(ReplayWarning) as caught:
        replay_episode(ep, outcome_fn=pendulum_outcome, warn=True)
    assert any("neither a seed nor an initial state" in str(w.message) for w in caught)


def test_replay_errors_name_the_problem() -> None:
    from arl_wrappers.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="no replay handle"):
        replay_episode(Episode(outcome=[0.0], episode_id="bare"))
    with pytest.raises(ConfigurationError, match="no env_id"):
        replay_episode(Episode(outcome=[0.0], replay=Replay(seed=0, actions=[[0.0]])))
    ep = counter_episode()
    with pytest.raises(ConfigurationError, match="rgb frames"):
        replay_episode(ep, lambda: CounterEnv(gray=True), frame_callback=lambda f: None)


# -------------------------------------------------------------------- rendering
@needs_osmesa
def test_render_episode_mp4_and_gif_decode(tmp_path: Path) -> None:
    ep = record_pendulum(seed=2)
    n_steps = len(ep.replay.actions)
    rendered = render_episode(
        ep,
        tmp_path / "media",
        outcome_fn=pendulum_outcome,
        formats=("mp4", "gif"),
        make_kwargs=SIZE,
    )
    assert rendered.check.matched is True
    assert rendered.n_frames == n_steps + 1  # the reset frame and one per step
    assert rendered.frame_shape == (72, 96, 3)
    assert rendered.fps == pytest.approx(25.0)  # InvertedPendulum's render_fps
    assert rendered.path == tmp_path / "media" / "pend-2.mp4"
    mp4 = iio.imread(rendered.paths["mp4"], index=None, plugin="FFMPEG")
    gif = iio.imread(rendered.paths["gif"], index=None, plugin="pillow")
    assert mp4.shape == (n_steps + 1, 72, 96, 3)
    assert gif.shape[0] == n_steps + 1 and gif.shape[1:3] == (72, 96)
    # the decoded first frame is the env's reset view (H.264 is lossy: a mean bound)
    env = gym.make(ENV_ID, render_mode="rgb_array", **SIZE)
    env.reset(seed=2)
    first = env.render()
    env.close()
    assert np.abs(mp4[0].astype(float) - first.astype(float)).mean() < 8.0
    assert np.abs(gif[0][..., :3].astype(float) - first.astype(float)).mean() < 8.0
    # the pole moves: the last frame differs from the first
    assert np.abs(mp4[-1].astype(float) - mp4[0].astype(float)).mean() > 0.5


def test_frame_skip_and_odd_frames_are_padded(tmp_path: Path) -> None:
    ep = counter_episode()
    rendered = render_episode(ep, tmp_path, env_factory=CounterEnv, frame_skip=2, formats="mp4")
    # frames at reset, after steps 2, 4 and the last (5)
    assert rendered.n_frames == 4
    assert rendered.frame_shape == (32, 46, 3)  # (31, 45) padded to even for H.264
    assert rendered.fps == pytest.approx(5.0)  # render_fps 10 / frame_skip 2
    frames = iio.imread(rendered.path, index=None, plugin="FFMPEG")
    assert frames.shape == (4, 32, 46, 3)


def test_encode_video_falls_back_to_gif(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = [np.full((8, 10, 3), 20 * i, dtype=np.uint8) for i in range(6)]
    paths = encode_video(frames, tmp_path / "clip.mp4", fps=12.0)
    assert set(paths) == {"mp4"} and iio.imread(paths["mp4"], index=None).shape == (6, 8, 10, 3)

    def no_ffmpeg(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("ffmpeg missing")

    monkeypatch.setattr(replay_mod._Mp4Sink, "__init__", no_ffmpeg)
    paths = encode_video(frames, tmp_path / "clip2.mp4", fps=12.0)
    assert set(paths) == {"gif"}
    gif = iio.imread(paths["gif"], index=None, plugin="pillow")
    assert gif.shape[0] == 6 and gif.shape[1:3] == (8, 10)


def test_video_filename_is_safe() -> None:
    assert video_filename("it3-7") == "it3-7"
    for evil in ("../../etc/passwd", "/abs/path", "..", "a b/c", ".hidden"):
        name = video_filename(evil)
        assert "/" not in name and not name.startswith(".") and name
    assert video_filename("a/b") != video_filename("a_b")


def test_renderer_is_lazy_cached_and_feeds_console_oracle(tmp_path: Path) -> None:
    made: list[int] = []

    def factory() -> CounterEnv:
        made.append(1)
        return CounterEnv()

    renderer = EpisodeRenderer(tmp_path / "run", env_factory=factory)
    assert made == [] and not (tmp_path / "run").exists()  # nothing rendered up front
    ep = counter_episode()
    printed: list[str] = []
    answers = iter(["s"])
    oracle = ConsoleOracle(
        (0, 10), input_fn=lambda p: next(answers), print_fn=printed.append, video_path_fn=renderer
    )
    assert oracle.rate(ep) is None  # "s" skips
    assert made == [1]
    video = tmp_path / "run" / "counter.mp4"
    assert video.is_file()
    assert f"video: {video}" in printed[0] and "outcome (d=2)" in printed[0]
    assert renderer(ep) == video and made == [1]  # cached: not rendered again
    assert renderer(Episode(outcome=[0.0], episode_id="no-replay")) is None
    # a rendering failure is logged, and the console oracle still asks
    broken = EpisodeRenderer(tmp_path / "run", env_factory=lambda: CounterEnv(gray=True))
    assert broken(ep) is None

    def failing(episode: Episode) -> Path:
        raise RuntimeError("GL context lost")

    printed.clear()
    answers = iter(["7"])
    oracle = ConsoleOracle(
        (0, 10), input_fn=lambda p: next(answers), print_fn=printed.append, video_path_fn=failing
    )
    assert oracle.rate(ep) == 7.0
    assert "GL context lost" in printed[1]


def test_the_replay_applies_the_gymnasium_wrappers_inside_the_recorder() -> None:
    """A RescaleAction inside OutcomeWrapper was lost: the replay stepped raw Pendulum
    with actions in [-1, 1] (return -122.45 for a recorded -129.27), so a person rated
    a video of another episode. The handle now keeps the wrappers and the replay
    applies them."""
    from arl_wrappers import OutcomeWrapper
    from arl_wrappers.outcomes import FinalObservation

    one = np.ones(1, np.float32)
    inner = gym.wrappers.RescaleAction(gym.make("Pendulum-v1", max_episode_steps=20), -one, one)
    env = OutcomeWrapper(inner, FinalObservation())
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(np.array([0.9], np.float32))
        done = terminated or truncated
    episode = info["arl_episode"]
    assert [w.name for w in episode.replay.env_wrappers] == ["RescaleAction"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReplayWarning)
        result = replay_episode(episode)
    assert result.check.matched and result.check.error == 0.0
    assert result.episode_return == episode.true_return
    # an env made by gym.make alone records no wrappers (the handle as before)
    env = OutcomeWrapper(gym.make("Pendulum-v1", max_episode_steps=3), FinalObservation())
    env.reset(seed=0)
    for _ in range(3):
        info = env.step(np.array([0.5], np.float32))[4]
    assert info["arl_episode"].replay.env_wrappers is None


class _SpacesEnv(gym.Env):
    """Box observations, any action space (checked at every step), 3 steps."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, action_space: Any, render_mode: str | None = None) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = action_space
        self.render_mode = render_mode

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.t, self.total = 0, 0.0
        return np.zeros(2, np.float32), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        assert self.action_space.contains(action), action
        leaves = action.values() if isinstance(action, dict) else action
        self.t += 1
        reward = float(sum(np.sum(leaf) for leaf in leaves))
        return np.full(2, 0.1 * self.t, np.float32), reward, self.t >= 3, False, {}

    def render(self) -> np.ndarray:
        return np.zeros((8, 8, 3), np.uint8)


@pytest.mark.parametrize("kind", ["dict", "tuple"])
def test_dict_and_tuple_actions_are_recorded_as_copies_and_replay(kind: str) -> None:
    """A Tuple action crashed every wrapped step (an inhomogeneous np.array); a Dict
    action was kept as a 0-d object array holding the agent's own dict (an agent
    reusing its buffers rewrote the record) that the replay could not step."""
    from arl_wrappers import OutcomeWrapper
    from arl_wrappers.outcomes import EpisodeLength

    box = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    space: Any = (
        gym.spaces.Dict({"x": box, "y": gym.spaces.Discrete(2)})
        if kind == "dict"
        else gym.spaces.Tuple((gym.spaces.Discrete(2), box))
    )
    env = OutcomeWrapper(_SpacesEnv(space), EpisodeLength())
    env.reset(seed=0)
    space.seed(0)
    taken = []
    for _ in range(3):
        action = space.sample()
        info = env.step(action)[4]
        taken.append(copy.deepcopy(action))
        leaf = action["x"] if kind == "dict" else action[1]
        leaf[:] = 0.5  # the agent reuses its action buffer in place
    episode = info["arl_episode"]
    for got, want in zip(episode.replay.actions, taken, strict=True):
        assert type(got) is type(want)
        keys = want.keys() if kind == "dict" else range(len(want))
        for k in keys:
            np.testing.assert_array_equal(got[k], want[k])
    result = replay_episode(episode, env_factory=lambda: _SpacesEnv(space, "rgb_array"))
    assert result.check.matched and result.episode_return == episode.true_return
