"""Re-simulate a recorded episode in a fresh env and encode it as a video.

:func:`replay_episode` steps a fresh env through an episode's recorded actions and
checks that the replay reproduces what was recorded; :func:`render_episode` also
encodes the frames (MP4, or GIF without ffmpeg); :class:`EpisodeRenderer` does that
lazily for an oracle. :class:`ReplayOptions` holds the options the three share. How
the check works, headless rendering and examples: ``docs/replay.md``.

Example:
    >>> import gymnasium as gym, numpy as np
    >>> from arl_wrappers import Episode, Replay
    >>> env = gym.make("CartPole-v1")
    >>> _ = env.reset(seed=0)
    >>> actions = [0, 1, 0, 1]
    >>> ret = sum(env.step(a)[1] for a in actions)
    >>> ep = Episode(outcome=[ret], true_return=ret,
    ...              replay=Replay(seed=0, actions=actions, env_id="CartPole-v1"))
    >>> result = replay_episode(ep, lambda: gym.make("CartPole-v1"))
    >>> result.check.matched, result.n_steps
    (True, 4)
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import math
import os
import re
import tempfile
import threading
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from numbers import Real
from pathlib import Path
from typing import Any, TypedDict, Unpack

import numpy as np

from arl_wrappers._atomic import default_permissions, fsync_folder
from arl_wrappers._gl import release_gl_import_frames
from arl_wrappers._optional import require
from arl_wrappers._validation import check_int
from arl_wrappers.episode import Episode, Replay, Trajectory
from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.outcomes import OutcomeFn

__all__ = [
    "EpisodeRenderer",
    "RenderedEpisode",
    "ReplayCheck",
    "ReplayKeywords",
    "ReplayOptions",
    "ReplayResult",
    "ReplayWarning",
    "encode_video",
    "ensure_headless_gl",
    "release_gl_import_frames",
    "render_episode",
    "replay_episode",
    "restore_mujoco_state",
    "video_filename",
]

logger = logging.getLogger(__name__)

#: ``env_factory() -> env``: a fresh env; for rendering with ``render_mode="rgb_array"``.
EnvFactory = Callable[[], Any]
#: ``restore_state(env, initial_state)``: writes a recorded simulator state into ``env``.
RestoreState = Callable[[Any, Any], None]

VIDEO_FORMATS = ("mp4", "gif")


class ReplayWarning(RuntimeWarning):
    """A replay did not (or cannot be known to) reproduce the recorded episode."""


# ---------------------------------------------------------------- rendering setup
def ensure_headless_gl() -> str | None:
    """Select OSMesa for MuJoCo rendering when no GL backend and no display is set.

    Sets ``MUJOCO_GL=osmesa`` and ``PYOPENGL_PLATFORM=osmesa`` only if ``MUJOCO_GL``
    is unset and neither ``DISPLAY`` nor ``WAYLAND_DISPLAY`` is; an explicit choice
    is always kept. It must run before the first env renders (PyOpenGL fixes its
    platform on import).

    Returns:
        The ``MUJOCO_GL`` value in effect afterwards (None: still unset).
    """
    if "MUJOCO_GL" not in os.environ and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    return os.environ.get("MUJOCO_GL")


# ---------------------------------------------------------------------- options
@dataclass(frozen=True)
class ReplayOptions:
    """How to replay and check a recorded episode: the options that travel together.

    :func:`replay_episode`, :func:`render_episode` and :class:`EpisodeRenderer` take
    one as ``options=`` or its fields as keywords (a field given both ways is
    refused).

    Attributes:
        env_factory: ``env_factory() -> env``, a fresh env each call (with
            ``render_mode="rgb_array"`` when frames are wanted). Give the plain env,
            not one wrapped with a learner. None: ``gym.make(replay.env_id,
            render_mode="rgb_array", **make_kwargs)``.
        outcome_fn: ``outcome_fn(trajectory) -> (d,)``; when given, the replay's
            outcome is compared with ``episode.outcome``.
        restore_state: ``restore_state(env, replay.initial_state)``; default
            :func:`restore_mujoco_state`.
        make_kwargs: extra ``gym.make`` keywords for the default factory (e.g.
            ``{"width": 320, "height": 240}``, in pixels, for MuJoCo envs); they win
            over the recorded ``replay.env_kwargs``. Not with ``env_factory`` (it would
            be ignored): the pair is refused.
        frame_skip: render every ``frame_skip``-th step (an int >= 1; the reset frame
            and the last frame are always rendered).
        atol, rtol: tolerance of the replay check (``|a − b| ≤ atol + rtol·max|b|``,
            both >= 0).
        warn: issue a :class:`ReplayWarning` on a mismatch or an unseeded handle.

    Example:
        >>> opts = ReplayOptions(frame_skip=2, warn=False)
        >>> opts.replace(frame_skip=3).frame_skip, opts.warn
        (3, False)
        >>> ReplayOptions.merged(opts, {"atol": 1e-3}).atol
        0.001
    """

    env_factory: EnvFactory | None = None
    outcome_fn: OutcomeFn | None = None
    restore_state: RestoreState | None = None
    make_kwargs: Mapping[str, Any] | None = None
    frame_skip: int = 1
    atol: float = 1e-6
    rtol: float = 1e-6
    warn: bool = True

    def __post_init__(self) -> None:
        check_int(self.frame_skip, "frame_skip", error=ValueRangeError)
        for name in ("env_factory", "outcome_fn", "restore_state"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise ConfigurationError(f"{name}: expected a callable, got {value!r}")
        for name in ("atol", "rtol"):
            tol = getattr(self, name)
            if isinstance(tol, bool) or not isinstance(tol, Real) or not tol >= 0:
                raise ValueRangeError(f"{name}: expected a number >= 0, got {tol!r}")
        if self.make_kwargs is not None:
            if not isinstance(self.make_kwargs, Mapping):
                raise ConfigurationError(
                    f"make_kwargs: expected a mapping of gym.make keywords, got "
                    f"{self.make_kwargs!r}"
                )
            object.__setattr__(self, "make_kwargs", dict(self.make_kwargs))  # a copy
            if self.env_factory is not None:  # only gym.make(replay.env_id, ...) reads them
                raise ConfigurationError(
                    "make_kwargs: keywords of the default gym.make factory; with env_factory "
                    "given they would be ignored (pass them to the env your env_factory "
                    "makes, or leave env_factory out)"
                )

    def replace(self, **changes: Any) -> ReplayOptions:
        """A copy with ``changes`` (field name → value), validated again."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def merged(
        cls,
        options: ReplayOptions | None,
        keywords: Mapping[str, Any],
        *,
        caller: str = "replay_episode",
    ) -> ReplayOptions:
        """``options`` (None: the defaults) with the fields given as ``keywords``.

        Raises:
            TypeError: a keyword that is no field (as Python would, naming ``caller``).
            ConfigurationError: ``options`` of the wrong type, or a field set both in
                ``options`` (to a non-default value) and as a keyword.
        """
        unknown = sorted(set(keywords) - _REPLAY_FIELDS)
        if unknown:
            raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
        return _merge_group(options, cls, "options", keywords)


class ReplayKeywords(TypedDict, total=False):
    """The fields of :class:`ReplayOptions`, accepted as keywords."""

    env_factory: EnvFactory | None
    outcome_fn: OutcomeFn | None
    restore_state: RestoreState | None
    make_kwargs: Mapping[str, Any] | None
    frame_skip: int
    atol: float
    rtol: float
    warn: bool


_REPLAY_FIELDS = frozenset(f.name for f in dataclasses.fields(ReplayOptions))


def _merge_group(given: Any, cls: type[Any], name: str, keywords: Mapping[str, Any]) -> Any:
    """The option group ``given`` (None: ``cls()``) with ``keywords`` (its fields) set.

    Raises:
        ConfigurationError: ``given`` is not a ``cls`` (naming ``name``), or a field is
            set both in ``given`` (to a non-default value) and in ``keywords``.
    """
    default = cls()
    if given is None:
        given = default
    elif not isinstance(given, cls):
        raise ConfigurationError(f"{name}: expected a {cls.__name__} or None, got {given!r}")
    both = sorted(k for k in keywords if getattr(given, k) != getattr(default, k))
    if both:
        raise ConfigurationError(f"{both[0]}: given both as a keyword and in {name}; pass it once")
    return given.replace(**keywords) if keywords else given


# ---------------------------------------------------------------------- results
@dataclass(frozen=True)
class ReplayCheck:
    """Whether a replay reproduced the recorded episode.

    Attributes:
        compared: what was compared (``"outcome_fn"``, ``"info['outcome']"``,
            ``"true_return"``, ``"trajectory rewards"``), or None when nothing
            recorded could be compared.
        matched: True/False, or None when nothing was compared.
        error: largest absolute difference found (None when nothing was compared).
        message: one human-readable line (shown to the rater on a mismatch).
    """

    compared: str | None
    matched: bool | None
    error: float | None
    message: str


@dataclass
class ReplayResult:
    """What a replay did.

    Attributes:
        trajectory: the re-simulated :class:`~arl_wrappers.Trajectory`.
        episode_return: sum of the replay's rewards.
        n_steps: actions replayed (fewer than recorded if the env ended early).
        n_actions: actions in the replay handle.
        terminated: the last step's ``terminated`` flag.
        truncated: the last step's ``truncated`` flag.
        check: the :class:`ReplayCheck` against the recorded episode.
        n_frames: frames rendered (0 when not rendering).
        frame_shape: ``(height, width, 3)`` of the rendered frames, or None.
        fps: the env's ``metadata["render_fps"]`` (None when it has none).
    """

    trajectory: Trajectory
    episode_return: float
    n_steps: int
    n_actions: int
    terminated: bool
    truncated: bool
    check: ReplayCheck
    n_frames: int = 0
    frame_shape: tuple[int, ...] | None = None
    fps: float | None = None


@dataclass(frozen=True)
class RenderedEpisode:
    """The video files of one rendered episode.

    Attributes:
        episode_id: the episode's id.
        paths: format (``"mp4"``/``"gif"``) → file written.
        n_frames: frames encoded (``T + 1`` with ``frame_skip=1``: the reset frame and
            one per step). A GIF may hold fewer images: identical consecutive frames
            are merged into one longer one.
        frame_shape: ``(height, width, 3)`` of the encoded frames (odd sizes are
            padded by one pixel for H.264).
        fps: playback frames per second.
        replay: the :class:`ReplayResult` (its ``check`` says if the video shows the
            recorded episode).
    """

    episode_id: str
    paths: dict[str, Path]
    n_frames: int
    frame_shape: tuple[int, ...]
    fps: float
    replay: ReplayResult = field(repr=False)

    @property
    def path(self) -> Path:
        """The preferred video file: the MP4 when there is one, else the GIF."""
        return self.paths.get("mp4") or next(iter(self.paths.values()))

    @property
    def check(self) -> ReplayCheck:
        """Shortcut for ``replay.check``."""
        return self.replay.check


# ------------------------------------------------------------------- the replay
def _env_factory(replay: Replay, options: ReplayOptions) -> EnvFactory:
    """``options.env_factory``, else one that makes the env from ``replay.env_id``.

    The default factory calls ``gym.make(replay.env_id, **replay.env_kwargs,
    render_mode="rgb_array", **make_kwargs)``: the keywords the recorded env was made
    with (an older handle has none), the render mode, then the caller's
    ``make_kwargs``, which win over both; with ``replay.env_wrappers`` the registered
    spec with those wrappers is made instead of the id, so they are applied again.
    """
    if options.env_factory is not None:
        return options.env_factory
    if replay.env_id is None:
        raise ConfigurationError(
            "env_factory: the episode's replay handle has no env_id; pass "
            "env_factory=lambda: gym.make(..., render_mode='rgb_array')"
        )
    make_kwargs = options.make_kwargs
    # getattr: a Replay unpickled from an older version has no env_kwargs of its own
    env_kwargs = getattr(replay, "env_kwargs", None)
    env_wrappers = getattr(replay, "env_wrappers", None)

    def make() -> Any:
        gym = require("gymnasium", ("envs", "sb3", "torchrl"), feature="replaying by env_id")
        kwargs = {
            **dict(env_kwargs or {}),
            "render_mode": "rgb_array",
            **dict(make_kwargs or {}),
        }
        if env_wrappers:  # the wrappers inside the recorder, applied by gym.make
            spec = dataclasses.replace(gym.spec(replay.env_id), additional_wrappers=env_wrappers)
            return gym.make(spec, **kwargs)
        return gym.make(replay.env_id, **kwargs)

    return make


def _unknown_kwargs_hint(replay: Replay, options: ReplayOptions) -> str:
    """For a mismatch of a default-factory replay whose handle does not say which
    ``gym.make`` keywords the env was made with: a hint to pass them ("" otherwise)."""
    if options.env_factory is not None or getattr(replay, "env_kwargs", None) is not None:
        return ""
    return (
        " (the replay handle does not record the gym.make keywords the env was made "
        "with, replay.env_kwargs: if it had any, pass them as make_kwargs=...)"
    )


def restore_mujoco_state(env: Any, state: Any) -> None:
    """Default ``restore_state``: write a recorded MuJoCo state into ``env``.

    Accepts a mapping with ``"qpos"`` (and optionally ``"qvel"``, ``"time"``), a pair
    ``(qpos, qvel)``, or a full-physics state vector (``mjSTATE_FULLPHYSICS``, as
    ``mujoco.mj_getState`` writes it). The env (unwrapped) must expose MuJoCo's
    ``model`` and ``data``.

    Raises:
        ConfigurationError: (naming ``initial_state``) the env is not a MuJoCo env or
            the state has none of these forms; pass ``restore_state=`` then.
    """
    base = getattr(env, "unwrapped", env)
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    if model is None or data is None or not hasattr(data, "qpos"):
        raise ConfigurationError(
            "initial_state: the env is not a MuJoCo env (no model/data); pass "
            "restore_state=callable(env, state) to restore it"
        )
    mujoco = require("mujoco", "envs", feature="restoring a MuJoCo state")

    qpos = qvel = None
    stamp = None
    if isinstance(state, Mapping):
        if "qpos" not in state:
            raise ConfigurationError(
                f"initial_state: expected keys 'qpos' (and 'qvel'), got {sorted(state)}"
            )
        qpos, qvel, stamp = state["qpos"], state.get("qvel"), state.get("time")
    elif isinstance(state, tuple | list) and len(state) == 2:
        qpos, qvel = state
    else:
        vec = np.asarray(state, dtype=np.float64)
        spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
        size = int(mujoco.mj_stateSize(model, spec))
        if vec.ndim != 1 or vec.shape[0] != size:
            raise ConfigurationError(
                f"initial_state: expected {{'qpos', 'qvel'}}, (qpos, qvel) or a full-physics "
                f"state vector of {size} entries, got shape {vec.shape}"
            )
        mujoco.mj_setState(model, data, vec, spec)
        mujoco.mj_forward(model, data)
        return
    qpos = np.asarray(qpos, dtype=np.float64).reshape(-1)
    qvel = np.zeros(model.nv) if qvel is None else np.asarray(qvel, dtype=np.float64).reshape(-1)
    if qpos.shape[0] != model.nq or qvel.shape[0] != model.nv:
        raise ConfigurationError(
            f"initial_state: expected qpos ({model.nq},) and qvel ({model.nv},), "
            f"got {qpos.shape} and {qvel.shape}"
        )
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    if stamp is not None:
        data.time = float(stamp)
    mujoco.mj_forward(model, data)


def _as_action(action: Any, space: Any) -> Any:
    """A stored action (list, array, number) as the env's action space expects it."""
    dtype = getattr(space, "dtype", None)
    shape = getattr(space, "shape", None)
    if dtype is None or shape is None or not isinstance(action, list | tuple | np.ndarray):
        return action
    return np.asarray(action, dtype=dtype).reshape(shape)


def _max_abs_diff(a: Any, b: Any) -> float:
    """Largest ``|a − b|`` (equal entries, an infinite env reward replayed as the same
    infinity included, differ by 0); ``inf`` when the shapes differ."""
    x = np.asarray(a, dtype=np.float64).reshape(-1)
    y = np.asarray(b, dtype=np.float64).reshape(-1)
    if x.shape != y.shape:
        return math.inf
    if not x.size:
        return 0.0
    with np.errstate(invalid="ignore"):  # inf - inf
        return float(np.max(np.where(x == y, 0.0, np.abs(x - y))))


_LABELS = {
    "outcome_fn": "outcome (outcome_fn of the replay)",
    "info['outcome']": "outcome (info['outcome'] of the replay)",
    "true_return": "return",
    "trajectory rewards": "rewards",
}


def _check(
    episode: Episode,
    traj: Trajectory,
    episode_return: float,
    n_actions: int,
    options: ReplayOptions,
) -> ReplayCheck:
    """The :class:`ReplayCheck` of a replay of ``n_actions`` recorded actions."""
    check = _compare(episode, traj, episode_return, options)
    if len(traj.actions) < n_actions:
        check = ReplayCheck(
            check.compared,
            False,
            check.error,
            f"the env ended after {len(traj.actions)} of {n_actions} recorded actions; "
            + check.message,
        )
    return check


def _compare(
    episode: Episode, traj: Trajectory, episode_return: float, options: ReplayOptions
) -> ReplayCheck:
    """Compare the replay with the first thing recorded (docs/replay.md lists them)."""
    recorded = episode.outcome
    last_info = traj.infos[-1] if traj.infos else {}
    candidates: list[tuple[str, Any, Any]] = []
    if options.outcome_fn is not None:
        candidates.append(("outcome_fn", options.outcome_fn(traj), recorded))
    elif isinstance(last_info, Mapping) and "outcome" in last_info:
        candidates.append(("info['outcome']", last_info["outcome"], recorded))
    if episode.true_return is not None:
        candidates.append(("true_return", episode_return, episode.true_return))
    elif episode.trajectory is not None and len(episode.trajectory.rewards):
        candidates.append(("trajectory rewards", traj.rewards, episode.trajectory.rewards))
    if not candidates:
        return ReplayCheck(None, None, None, "nothing recorded to compare the replay with")
    what, replayed, expected = candidates[0]
    label = _LABELS[what]
    err = _max_abs_diff(replayed, expected)
    scale = float(np.max(np.abs(np.asarray(expected, dtype=np.float64)), initial=0.0))
    ok = err <= options.atol + options.rtol * scale
    if ok:
        return ReplayCheck(what, True, err, f"the replay reproduces the recorded {label}")
    return ReplayCheck(
        what,
        False,
        err,
        f"the replay differs from the recorded {label} (largest difference {err:.3g}); "
        "the env may not be deterministic under this replay handle",
    )


def replay_episode(
    episode: Episode,
    env_factory: EnvFactory | None = None,
    *,
    options: ReplayOptions | None = None,
    frame_callback: Callable[[np.ndarray], None] | None = None,
    on_env: Callable[[Any], None] | None = None,
    **option_keywords: Unpack[ReplayKeywords],
) -> ReplayResult:
    """Re-simulate ``episode`` from its replay handle in a fresh env.

    The env is made by ``env_factory()`` (or ``gym.make(replay.env_id,
    **replay.env_kwargs, render_mode="rgb_array", **make_kwargs)``), reset with the
    recorded seed and options, the recorded initial state restored (if any), then
    stepped through the recorded actions until they run out or the env
    terminates/truncates. The env is closed afterwards.

    Args:
        episode: an :class:`~arl_wrappers.Episode` with a ``replay`` handle.
        env_factory: as in :class:`ReplayOptions` (here also positional).
        options: a :class:`ReplayOptions` (None: the defaults).
        frame_callback: called with each rendered ``(H, W, 3)`` uint8 frame; None
            renders nothing.
        on_env: called with the env right after it is made (to read its metadata,
            set a camera, ...).
        **option_keywords: any field of :class:`ReplayOptions` (``outcome_fn``,
            ``restore_state``, ``make_kwargs``, ``frame_skip``, ``atol``, ``rtol``,
            ``warn``) instead of ``options``; a field set in both is refused.

    Returns:
        A :class:`ReplayResult`.

    Raises:
        ConfigurationError: no replay handle, no way to make the env, an env that
            renders nothing while frames are wanted, a field given twice, or
            ``make_kwargs`` with ``env_factory``.
        TypeError: a keyword that is no field of :class:`ReplayOptions`.
    """
    if env_factory is not None:
        option_keywords["env_factory"] = env_factory
    opts = ReplayOptions.merged(options, option_keywords)
    replay = _replay_handle(episode, opts.warn)
    actions = list(replay.actions)
    ensure_headless_gl()
    env = _env_factory(replay, opts)()
    frames = _Frames(env, frame_callback, opts.frame_skip)
    try:
        if on_env is not None:
            on_env(env)
        obs, _ = env.reset(seed=replay.seed, options=replay.reset_options)
        if replay.initial_state is not None:
            (opts.restore_state or restore_mujoco_state)(env, replay.initial_state)
        frames.render()
        traj, terminated, truncated = _step_through(env, obs, actions, frames)
        fps = env.metadata.get("render_fps") if hasattr(env, "metadata") else None
    finally:
        env.close()
        release_gl_import_frames()  # the first render may have imported OpenGL
    episode_return = float(np.sum(traj.rewards)) if traj.rewards else 0.0
    check = _check(episode, traj, episode_return, len(actions), opts)
    if opts.warn and check.matched is False:
        hint = _unknown_kwargs_hint(replay, opts)
        warnings.warn(f"episode {episode.episode_id!r}: {check.message}{hint}", ReplayWarning, 2)
    return ReplayResult(
        trajectory=traj,
        episode_return=episode_return,
        n_steps=len(traj.actions),
        n_actions=len(actions),
        terminated=terminated,
        truncated=truncated,
        check=check,
        n_frames=frames.count,
        frame_shape=frames.shape,
        fps=None if fps is None else float(fps),
    )


def _replay_handle(episode: Episode, warn: bool) -> Replay:
    """``episode.replay``; warns (for the caller of :func:`replay_episode`) when unseeded."""
    replay = episode.replay
    if replay is None:
        raise ConfigurationError(
            f"episode: episode {episode.episode_id!r} has no replay handle (episode.replay)"
        )
    if warn and replay.seed is None and replay.initial_state is None:
        warnings.warn(
            f"episode {episode.episode_id!r}: the replay handle has neither a seed nor an "
            "initial state, so the replay starts from an arbitrary state",
            ReplayWarning,
            stacklevel=3,
        )
    return replay


class _Frames:
    """Renders ``env`` into ``callback`` (nothing without one), counting the frames."""

    def __init__(
        self, env: Any, callback: Callable[[np.ndarray], None] | None, frame_skip: int
    ) -> None:
        self.env = env
        self.callback = callback
        self.frame_skip = frame_skip
        self.count = 0
        self.shape: tuple[int, ...] | None = None

    def after_step(self, t: int, last: bool) -> None:
        """Render after step ``t`` (0-based) if it is a ``frame_skip``-th or the last."""
        if (t + 1) % self.frame_skip == 0 or last:
            self.render()

    def render(self) -> None:
        if self.callback is None:
            return
        frame = self.env.render()
        if frame is None:
            raise ConfigurationError(
                "env_factory: the env rendered nothing; create it with render_mode='rgb_array'"
            )
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] not in (3, 4):
            raise ConfigurationError(
                f"env_factory: expected (H, W, 3) rgb frames, got shape {frame.shape}"
            )
        self.shape = frame.shape
        self.count += 1
        self.callback(frame)


def _step_through(
    env: Any, obs: Any, actions: list[Any], frames: _Frames
) -> tuple[Trajectory, bool, bool]:
    """Step ``env`` (just reset to ``obs``) through ``actions`` until they run out or it
    ends; the trajectory and the last step's ``terminated``, ``truncated``."""
    traj = Trajectory(observations=[obs])
    terminated = truncated = False
    for t, action in enumerate(actions):
        obs, reward, terminated, truncated, info = env.step(_as_action(action, env.action_space))
        traj.observations.append(obs)
        traj.actions.append(action)
        traj.rewards.append(float(reward))
        traj.infos.append(dict(info))
        frames.after_step(t, last=terminated or truncated or t == len(actions) - 1)
        if terminated or truncated:
            break
    return traj, bool(terminated), bool(truncated)


# --------------------------------------------------------------------- encoding
def _even(frame: np.ndarray) -> np.ndarray:
    """RGB uint8 with even height and width (H.264 4:2:0 needs both even)."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    frame = frame[..., :3]
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if pad_h or pad_w:
        frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)


def _temp_beside(path: Path) -> Path:
    """Create an empty temp file ``.{stem}.tmp-XXXXXXXX{suffix}`` in ``path``'s folder.

    It keeps ``path``'s suffix (the encoders pick the format from it) and lives on the
    same file system, so :func:`_publish` can rename it onto ``path`` atomically.
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _publish(tmp: Path, target: Path) -> None:
    """Make ``tmp`` durable and atomically replace ``target`` with it.

    As :func:`arl_wrappers._atomic.atomic_open` does: fsync the file, give it the
    permissions a plain ``open()`` would, ``os.replace`` it onto ``target``, then
    fsync the folder so that the rename itself is durable. (The encoders need a path
    to write to, not the file object ``atomic_open`` gives.)
    """
    fd = os.open(tmp, os.O_RDWR)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    default_permissions(tmp)
    os.replace(tmp, target)
    fsync_folder(target.parent)


class _Sink:
    """A video encoder that writes to a temp file beside ``path`` (its final name).

    :meth:`close` finishes the video and moves it onto ``path``; :meth:`discard`
    drops it. Either way the temp file is gone afterwards, and until a successful
    :meth:`close` an earlier video at ``path`` is left as it was.
    """

    path: Path
    _tmp: Path
    _n_frames: int

    def _finish(self) -> None:
        """Flush the encoder into the temp file (subclasses)."""
        raise NotImplementedError

    def close(self) -> None:
        """Finish the video and atomically replace ``path`` with it.

        With no frames appended nothing is written (an earlier file stays). On an
        error the temp file is removed and the error re-raised.
        """
        try:
            self._finish()
            if self._n_frames:
                _publish(self._tmp, self.path)
        finally:
            self._tmp.unlink(missing_ok=True)  # gone already after a publish

    def discard(self) -> None:
        """Stop encoding and remove the temp file; ``path`` is not touched."""
        try:
            with contextlib.suppress(Exception):
                self._finish()
        finally:
            self._tmp.unlink(missing_ok=True)


class _Mp4Sink(_Sink):
    """Streams frames into an H.264 MP4 (yuv420p, faststart) through imageio-ffmpeg."""

    def __init__(self, path: Path, fps: float) -> None:
        iio = require("imageio.v2", "ui", feature="MP4 encoding")
        require("imageio_ffmpeg", "ui", feature="MP4 encoding")  # the ffmpeg binary
        self.path = path
        self._n_frames = 0
        self._tmp = _temp_beside(path)
        try:
            self._writer = iio.get_writer(
                str(self._tmp),
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                pixelformat="yuv420p",
                macro_block_size=2,
                ffmpeg_log_level="error",
                output_params=["-movflags", "+faststart"],
            )
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise

    def append(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)
        self._n_frames += 1

    def _finish(self) -> None:
        self._writer.close()


class _GifSink(_Sink):
    """Collects frames and writes a looping GIF (Pillow) on close."""

    def __init__(self, path: Path, fps: float) -> None:
        self._iio = require("imageio.v3", "ui", feature="GIF encoding")  # fail before rendering
        self.path = path
        self.fps = fps
        self._frames: list[np.ndarray] = []
        self._n_frames = 0
        self._tmp = _temp_beside(path)

    def append(self, frame: np.ndarray) -> None:
        self._frames.append(frame)
        self._n_frames += 1

    def _finish(self) -> None:
        frames, self._frames = self._frames, []  # a second call writes nothing
        if frames:
            self._iio.imwrite(
                self._tmp,
                np.stack(frames),
                plugin="pillow",
                duration=1000.0 / self.fps,
                loop=0,
            )


def _open_sinks(base: Path, formats: Sequence[str], fps: float) -> list[_Sink]:
    """One sink per format (MP4 falls back to a GIF); on an error none is left open."""
    sinks: list[_Sink] = []
    try:
        for fmt in formats:
            if fmt == "mp4":
                try:
                    sinks.append(_Mp4Sink(base.with_suffix(".mp4"), fps))
                except Exception as exc:  # no ffmpeg: fall back to a GIF
                    logger.warning("MP4 encoding unavailable (%s); writing a GIF instead", exc)
                    if "gif" not in formats:
                        sinks.append(_GifSink(base.with_suffix(".gif"), fps))
            else:
                sinks.append(_GifSink(base.with_suffix(".gif"), fps))
    except BaseException:
        _discard_sinks(sinks)
        raise
    return sinks


def _close_sinks(sinks: Sequence[_Sink]) -> None:
    """Close (publish) every sink; if one fails, discard the rest and re-raise."""
    for i, sink in enumerate(sinks):
        try:
            sink.close()
        except BaseException:
            _discard_sinks(sinks[i + 1 :])
            raise


def _discard_sinks(sinks: Sequence[_Sink]) -> None:
    """Discard every sink: their temp files go, earlier videos stay."""
    for sink in sinks:
        with contextlib.suppress(Exception):
            sink.discard()


def _check_formats(formats: Sequence[str] | str) -> tuple[str, ...]:
    out = (formats,) if isinstance(formats, str) else tuple(formats)
    if not out or any(f not in VIDEO_FORMATS for f in out):
        raise ConfigurationError(
            f"formats: expected a non-empty subset of {VIDEO_FORMATS}, got {formats!r}"
        )
    return tuple(dict.fromkeys(out))


def encode_video(
    frames: Sequence[np.ndarray] | np.ndarray,
    path: str | os.PathLike[str],
    fps: float = 30.0,
    formats: Sequence[str] | str = ("mp4",),
) -> dict[str, Path]:
    """Encode ``frames`` ``(T, H, W, 3)`` uint8 into video files next to ``path``.

    Args:
        frames: the frames (RGB; RGBA loses alpha; odd sizes are edge-padded by one
            pixel).
        path: file path; its suffix is replaced by each format's (``.mp4``/``.gif``).
        fps: playback frames per second.
        formats: ``"mp4"`` (H.264, yuv420p; falls back to a GIF when ffmpeg is
            unavailable) and/or ``"gif"``.

    Returns:
        Format → path written. Each file is replaced atomically once complete; on an
        error an earlier file at the path is kept.
    """
    fmts = _check_formats(formats)
    if not fps or not math.isfinite(fps) or fps <= 0:
        raise ValueRangeError(f"fps: expected a number > 0, got {fps!r}")
    if len(frames) == 0:
        raise ValueRangeError("frames: expected at least one frame")
    base = Path(path)
    base.parent.mkdir(parents=True, exist_ok=True)
    sinks = _open_sinks(base, fmts, float(fps))
    try:
        for frame in frames:
            even = _even(frame)
            for sink in sinks:
                sink.append(even)
    except BaseException:
        _discard_sinks(sinks)  # an earlier video at the path is kept
        raise
    _close_sinks(sinks)
    return {s.path.suffix[1:]: s.path for s in sinks}


# -------------------------------------------------------------------- rendering
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def video_filename(episode_id: str) -> str:
    """A file-system-safe stem for an episode id (a hash suffix keeps it unique).

    Ids made only of letters, digits, ``.``, ``_`` and ``-`` (and not starting with a
    dot) are used as they are; any other id becomes its safe characters plus the
    first 10 hex digits of its SHA-1.
    """
    safe = _SAFE.sub("_", episode_id).lstrip(".")
    if safe == episode_id and safe:
        return safe
    digest = hashlib.sha1(episode_id.encode("utf-8")).hexdigest()[:10]
    return f"{safe[:80] or 'episode'}-{digest}"


def render_episode(
    episode: Episode,
    media_dir: str | os.PathLike[str],
    *,
    options: ReplayOptions | None = None,
    formats: Sequence[str] | str = ("mp4",),
    fps: float | None = None,
    filename: str | None = None,
    **option_keywords: Unpack[ReplayKeywords],
) -> RenderedEpisode:
    """Replay ``episode`` in a fresh env, render it and encode the frames.

    Frames stream to the encoder as they are rendered (an MP4 never holds the whole
    episode in memory; a GIF does). Each video goes to a temp file beside its target
    and replaces it only once complete: a failed or interrupted render keeps an
    earlier video of the same name.

    Args:
        episode: the episode (with a ``replay`` handle).
        media_dir: folder the video goes to (created if missing).
        options, **option_keywords: the :class:`ReplayOptions` (``env_factory``,
            ``outcome_fn``, ``restore_state``, ``frame_skip``, ``make_kwargs``,
            ``atol``, ``rtol``, ``warn``), as in :func:`replay_episode`.
        formats: ``"mp4"`` and/or ``"gif"`` (MP4 falls back to GIF without ffmpeg).
        fps: playback rate; default the env's ``metadata["render_fps"] /
            frame_skip`` (real time), else 30.
        filename: file stem; default :func:`video_filename` of the episode id.

    Returns:
        A :class:`RenderedEpisode` (paths, frame count and shape, replay check).
    """
    opts = ReplayOptions.merged(options, option_keywords, caller="render_episode")
    fmts = _check_formats(formats)
    folder = Path(media_dir)
    folder.mkdir(parents=True, exist_ok=True)
    stem = filename if filename is not None else video_filename(str(episode.episode_id))
    if not stem or Path(stem).name != stem:
        raise ConfigurationError(f"filename: expected a plain file stem, got {filename!r}")
    base = folder / stem
    if fps is not None:
        fps = float(fps)
        if not math.isfinite(fps) or fps <= 0:
            raise ValueRangeError(f"fps: expected a number > 0, got {fps!r}")
    # The writers open on the first frame, once the env (and its render_fps) exists.
    state: dict[str, Any] = {"sinks": None, "shape": None, "fps": fps}

    def on_frame(frame: np.ndarray) -> None:
        even = _even(frame)
        if state["sinks"] is None:
            state["shape"] = even.shape
            state["sinks"] = _open_sinks(base, fmts, float(state["fps"]))
        for sink in state["sinks"]:
            sink.append(even)

    def on_env(env: Any) -> None:
        if state["fps"] is None:
            rate = (getattr(env, "metadata", None) or {}).get("render_fps")
            state["fps"] = float(rate) / opts.frame_skip if rate else 30.0

    try:
        result = replay_episode(episode, options=opts, frame_callback=on_frame, on_env=on_env)
    except BaseException:
        # no half-written video; an earlier one at the same path is kept
        _discard_sinks(state["sinks"] or ())
        raise
    sinks = state["sinks"] or []
    _close_sinks(sinks)
    return RenderedEpisode(
        episode_id=str(episode.episode_id),
        paths={s.path.suffix[1:]: s.path for s in sinks},
        n_frames=result.n_frames,
        frame_shape=tuple(state["shape"]),
        fps=float(state["fps"]),
        replay=result,
    )


class _Option:
    """An attribute of :class:`EpisodeRenderer` that is a field of its ``options``."""

    def __set_name__(self, owner: type[Any], name: str) -> None:
        self.name = name

    def __get__(self, renderer: Any, owner: type[Any] | None = None) -> Any:
        return self if renderer is None else getattr(renderer.options, self.name)

    def __set__(self, renderer: Any, value: Any) -> None:
        renderer.options = renderer.options.replace(**{self.name: value})


class EpisodeRenderer:
    """Renders queried episodes into one media folder, once each (lazy, cached).

    An instance is a ``video_path_fn``: ``renderer(episode)`` returns the video path,
    or None when the episode has no replay handle (or rendering failed: the error is
    logged, the rating can still go on without a video). Use it with
    :class:`~arl_wrappers.ConsoleOracle` (``video_path_fn=renderer``) or
    :class:`~arl_wrappers.ui.WebOracle` (``renderer=renderer``).

    Args:
        media_dir: the run's media folder (created if missing).
        options, **option_keywords: the :class:`ReplayOptions` (``env_factory``,
            ``outcome_fn``, ``restore_state``, ``frame_skip``, ``make_kwargs``,
            ``atol``, ``rtol``, ``warn``), as in :func:`render_episode`.
        formats, fps: as in :func:`render_episode`.
        raise_errors: re-raise rendering errors instead of logging them.

    Attributes:
        options: the :class:`ReplayOptions`; each of its fields is also an attribute
            (``renderer.frame_skip``; setting one replaces ``options``).
        results: episode id → :class:`RenderedEpisode` of every episode rendered.
    """

    env_factory = _Option()
    outcome_fn = _Option()
    restore_state = _Option()
    make_kwargs = _Option()
    frame_skip = _Option()
    atol = _Option()
    rtol = _Option()
    warn = _Option()

    def __init__(
        self,
        media_dir: str | os.PathLike[str],
        *,
        options: ReplayOptions | None = None,
        formats: Sequence[str] | str = ("mp4",),
        fps: float | None = None,
        raise_errors: bool = False,
        **option_keywords: Unpack[ReplayKeywords],
    ) -> None:
        self.options = ReplayOptions.merged(options, option_keywords, caller="EpisodeRenderer")
        self.media_dir = Path(media_dir)
        self.formats = _check_formats(formats)
        self.fps = fps
        self.raise_errors = bool(raise_errors)
        self.results: dict[str, RenderedEpisode] = {}
        self._lock = threading.Lock()

    @property
    def options(self) -> ReplayOptions:
        """The :class:`ReplayOptions` (set: checked to be one)."""
        return self._options

    @options.setter
    def options(self, value: ReplayOptions) -> None:
        if not isinstance(value, ReplayOptions):
            raise ConfigurationError(f"options: expected a ReplayOptions, got {value!r}")
        self._options = value

    def render(self, episode: Episode) -> RenderedEpisode | None:
        """Render ``episode`` (or return its earlier result); None without a replay."""
        key = str(episode.episode_id)
        with self._lock:
            if key in self.results and all(p.exists() for p in self.results[key].paths.values()):
                return self.results[key]
            if episode.replay is None:
                return None
            try:
                rendered = render_episode(
                    episode,
                    self.media_dir,
                    options=self.options,
                    formats=self.formats,
                    fps=self.fps,
                )
            except Exception:
                if self.raise_errors:
                    raise
                logger.exception("could not render episode %r", key)
                return None
            self.results[key] = rendered
            return rendered

    def __call__(self, episode: Episode) -> Path | None:
        """The video path of ``episode`` (rendered now if needed), or None."""
        rendered = self.render(episode)
        return None if rendered is None else rendered.path

    def __repr__(self) -> str:
        return f"EpisodeRenderer(media_dir={str(self.media_dir)!r}, formats={self.formats})"
