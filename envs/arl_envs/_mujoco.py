"""MuJoCo helpers shared by the ``arl_envs`` tasks.

- :func:`state_spec`, :func:`get_state`, :func:`set_state`, :func:`state_slices`: the
  full physics state vector (``mjSTATE_FULLPHYSICS``: time, qpos, qvel, act, ...) that
  ``mujoco.rollout`` consumes and returns, and where qpos / qvel sit in it.
- :class:`BatchRollout`: open-loop batches through ``mujoco.rollout`` (C++, optionally
  multi-threaded), chunked so memory stays bounded.
- :class:`OffscreenRenderer`: a lazily created ``mujoco.Renderer`` returning
  ``(H, W, 3)`` uint8 frames, with a clear error when no GL backend is available; its
  GL context is freed by ``close()``, when it is garbage-collected, or at interpreter
  exit (before module teardown), whichever comes first.

Headless rendering: MuJoCo picks its GL backend from ``MUJOCO_GL`` *when ``mujoco`` is
first imported*. On machines without a display or GPU, install ``libosmesa6`` and set
``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`` before anything imports ``mujoco``.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from arl_wrappers._optional import optional_imports

with optional_imports("envs", feature="arl_envs (the paper's MuJoCo tasks)"):
    import gymnasium as gym
    import mujoco
    from gymnasium import spaces
    from gymnasium.error import ResetNeeded
    from mujoco import rollout as _rollout

from arl_wrappers._gl import release_gl_import_frames
from arl_wrappers._validation import as_matrix, as_vector, check_flag, check_int
from arl_wrappers.errors import ConfigurationError, DependencyNotInstalled, ShapeError
from arl_wrappers.policy_search.episodic import EpisodicDMPEnv

__all__ = [
    "OSMESA_HINT",
    "BatchRollout",
    "FastEpisodicEnv",
    "MujocoEnv",
    "MujocoStepEnv",
    "OffscreenRenderer",
    "get_state",
    "mjcf_preamble",
    "set_state",
    "state_size",
    "state_slices",
    "state_spec",
]

OSMESA_HINT = (
    "headless rendering needs the OSMesa backend: `apt-get install -y libosmesa6` and set "
    "MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa in the environment before mujoco is imported"
)


def mjcf_preamble(
    name: str, *, timestep: float, integrator: str, gravity: str, texrepeat: int
) -> str:
    """The opening of a task's MJCF: ``<mujoco>``, compiler (radians), the physics
    option, the off-screen buffer, and the checker texture ``grid`` (repeated
    ``texrepeat`` times) that the tasks' floors and backdrops use."""
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep!r}" integrator="{integrator}" gravity="{gravity}"/>
  <visual><global offwidth="1024" offheight="1024"/><quality shadowsize="0"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".25 .3 .35" rgb2=".15 .2 .25"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="{texrepeat} {texrepeat}"/>
  </asset>
"""


def state_spec() -> int:
    """The ``mjtState`` bit mask used everywhere here: ``mjSTATE_FULLPHYSICS``."""
    return int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


def state_size(model: mujoco.MjModel) -> int:
    """Length of the full physics state vector of ``model``."""
    return int(mujoco.mj_stateSize(model, state_spec()))


def state_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """Where ``time``, ``qpos`` and ``qvel`` lie in the full physics state vector."""
    n_time = int(mujoco.mj_stateSize(model, int(mujoco.mjtState.mjSTATE_TIME)))
    nq, nv = int(model.nq), int(model.nv)
    return {
        "time": slice(0, n_time),
        "qpos": slice(n_time, n_time + nq),
        "qvel": slice(n_time + nq, n_time + nq + nv),
    }


def get_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``(state_size,)`` full physics state of ``data``."""
    out = np.empty(state_size(model))
    mujoco.mj_getState(model, data, out, state_spec())
    return out


def set_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    """Write a full physics state into ``data`` and recompute the kinematics."""
    mujoco.mj_setState(model, data, np.asarray(state, dtype=np.float64), state_spec())
    mujoco.mj_kinematics(model, data)


class BatchRollout:
    """Open-loop rollouts of a batch of control sequences with ``mujoco.rollout``.

    Keeps one ``mujoco.rollout.Rollout`` (and its thread pool, if any) for its lifetime
    and calls it with ``skip_checks=True`` after validating the shapes itself.

    Args:
        model: the compiled model (its ``opt.timestep`` is the step of the controls).
        n_threads: worker threads of ``mujoco.rollout`` (1: run in the calling thread).
        chunk: rollouts per ``mujoco.rollout`` call (bounds the state buffer to
            ``chunk * nstep * state_size`` float64).
    """

    def __init__(self, model: mujoco.MjModel, *, n_threads: int = 1, chunk: int = 1024) -> None:
        n_threads = check_int(n_threads, "n_threads")
        chunk = check_int(chunk, "chunk")
        self.model = model
        self.n_threads = n_threads
        self.chunk = chunk
        self._datas = [mujoco.MjData(model) for _ in range(n_threads)]
        self._nstate = state_size(model)
        self._pool: Any = _rollout.Rollout(nthread=0 if n_threads == 1 else n_threads)

    def run(self, initial_state: Any, control: np.ndarray) -> np.ndarray:
        """Roll out ``B`` control sequences.

        Args:
            initial_state: ``(state_size,)`` (shared) or ``(B, state_size)`` start states.
            control: ``(B, nstep, nu)`` float64 controls, one row per physics step.

        Returns:
            ``(B, nstep, state_size)`` states *after* each physics step (the initial
            state is not included).
        """
        if self._pool is None:
            raise ConfigurationError("BatchRollout: used after close()")
        ctrl = np.ascontiguousarray(control, dtype=np.float64)
        if ctrl.ndim != 3 or ctrl.shape[2] != self.model.nu or ctrl.shape[1] < 1:
            raise ShapeError(
                f"control: expected shape (B, nstep, {self.model.nu}), got {ctrl.shape}"
            )
        n_b, n_step = ctrl.shape[0], ctrl.shape[1]
        init = as_matrix(initial_state, "initial_state", dim=self._nstate)
        if init.shape[0] not in (1, n_b):
            raise ShapeError(f"initial_state: expected 1 or {n_b} rows, got {init.shape[0]}")
        out = np.empty((n_b, n_step, self._nstate))
        for start in range(0, n_b, self.chunk):
            stop = min(n_b, start + self.chunk)
            x0 = init if init.shape[0] == 1 else init[start:stop]
            x0 = np.ascontiguousarray(np.broadcast_to(x0, (stop - start, self._nstate)))
            self._pool.rollout(
                [self.model] * (stop - start),
                self._datas,
                x0,
                ctrl[start:stop],
                nstep=n_step,
                state=out[start:stop],
                skip_checks=True,
            )
        return out

    def close(self) -> None:
        """Shut the thread pool down (idempotent)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __getstate__(self) -> dict[str, Any]:
        # the thread pool cannot be pickled: a copy (deepcopy, pickle) starts its own
        state = self.__dict__.copy()
        state["_pool"] = state["_pool"] is not None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        open_ = state.pop("_pool")
        self.__dict__.update(state)
        n = self.n_threads
        self._pool = _rollout.Rollout(nthread=0 if n == 1 else n) if open_ else None


# ``import mujoco`` imports its GL backend (PyOpenGL for MUJOCO_GL=osmesa / egl), which
# pins the importer's frames; see release_gl_import_frames.
release_gl_import_frames()


def _free_renderer(renderer: Any) -> None:
    """Free a ``mujoco.Renderer``'s GL context and MuJoCo render context (idempotent).

    Called by :meth:`OffscreenRenderer.close`, or by the renderer's ``weakref.finalize``
    when the :class:`OffscreenRenderer` is collected or the interpreter exits. Its own
    GL context is made current first: ``mujoco.Renderer.close`` frees the render
    context's GL objects in whichever context is current, and under OSMesa another
    env's (the last one to render) would lose its framebuffer and textures, whose ids
    are the same.
    """
    context = getattr(renderer, "_gl_context", None)
    if context is not None:
        context.make_current()
    renderer.close()


class OffscreenRenderer:
    """Lazily created offscreen ``mujoco.Renderer``.

    The GL context (OSMesa, EGL or GLFW) is freed deterministically by :meth:`close`
    (``env.close()``). A renderer that is never closed is freed when this object is
    garbage-collected or, at the latest, by ``weakref.finalize``'s exit hook, which runs
    before the interpreter tears modules down: ``mujoco.Renderer.__del__`` running after
    that point (``mujoco.osmesa``'s globals already ``None``) is what printed
    ``Exception ignored in ... 'NoneType' object has no attribute 'OSMesa...'``.

    Args:
        model: the compiled model; its ``visual.global.offwidth/offheight`` must be at
            least ``width`` / ``height``.
        width, height: frame size in pixels.
        camera: camera name (or id) in the model; ``None``: MuJoCo's free camera.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        width: int = 480,
        height: int = 480,
        camera: str | int | None = None,
    ) -> None:
        width, height = check_int(width, "width"), check_int(height, "height")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ConfigurationError(
                f"width, height: at most {model.vis.global_.offwidth} x "
                f"{model.vis.global_.offheight} for this model, got {width} x {height}"
            )
        self.model = model
        self.width = width
        self.height = height
        self.camera = camera
        self._renderer: Any = None
        self._finalizer: weakref.finalize | None = None

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """``(height, width, 3)`` uint8 RGB frame of ``data``'s current state."""
        if self._renderer is None:
            try:
                renderer = mujoco.Renderer(self.model, self.height, self.width)
            except Exception as exc:  # no GL backend: glfw without display, EGL without GPU
                raise DependencyNotInstalled(f"render: {exc}; {OSMESA_HINT}") from exc
            # Holds the renderer, not self: runs at collection of self or at exit.
            self._finalizer = weakref.finalize(self, _free_renderer, renderer)
            self._renderer = renderer
            release_gl_import_frames()
        # Positions, cameras and lights of the current qpos (mj_step leaves them one step
        # stale and mj_kinematics does not place cameras); neither call changes the dynamics.
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_camlight(self.model, data)
        if self.camera is None:
            self._renderer.update_scene(data)
        else:
            self._renderer.update_scene(data, camera=self.camera)
        return np.asarray(self._renderer.render(), dtype=np.uint8)

    @property
    def is_open(self) -> bool:
        """Whether a GL context is held (a frame was rendered since the last close)."""
        return self._renderer is not None

    def close(self) -> None:
        """Free the GL context now (idempotent; a later :meth:`render` opens a new one)."""
        finalizer, self._finalizer, self._renderer = self._finalizer, None, None
        if finalizer is not None:
            finalizer()  # runs _free_renderer once and detaches it from the exit hook

    def __getstate__(self) -> dict[str, Any]:
        # a GL context cannot be pickled: a copy opens its own at its first frame
        return {**self.__dict__, "_renderer": None, "_finalizer": None}


class MujocoEnv(gym.Env[np.ndarray, np.ndarray]):
    """What every MuJoCo task env shares: the render-mode check, rendering, closing,
    reading the physics state. A subclass sets ``model``, ``data`` and ``_renderer``
    (an :class:`OffscreenRenderer`)."""

    def _set_render_mode(self, render_mode: str | None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigurationError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode

    def render(self) -> np.ndarray | None:
        """``(height, width, 3)`` uint8 frame with ``render_mode="rgb_array"``, else None."""
        if self.render_mode != "rgb_array":
            return None
        return self._renderer.render(self.data)

    def close(self) -> None:
        """Free the renderer's GL context."""
        self._renderer.close()

    def physics_state(self) -> np.ndarray:
        """Full physics state vector (``mjSTATE_FULLPHYSICS``) of the current state."""
        return get_state(self.model, self.data)


class MujocoStepEnv(MujocoEnv):
    """What the step-based MuJoCo tasks share besides :class:`MujocoEnv`: reset, the
    control step's physics, setting the physics state.

    A subclass sets ``model``, ``data``, ``_renderer`` (an :class:`OffscreenRenderer`),
    ``action_space``, ``_nstate`` (the full-physics state size) and ``_t`` (control
    steps taken) in its constructor, and the class attributes :attr:`episode_steps`
    and :attr:`substeps`; it implements :meth:`_obs` and ``step`` (which starts with
    :meth:`_advance`), and may extend :meth:`_reset_extra` for per-episode bookkeeping
    of its own.
    """

    #: control steps per episode (after them ``step`` raises ``ResetNeeded``)
    episode_steps: int = 0
    #: physics steps per control step
    substeps: int = 1

    def _init_physics(
        self,
        xml: str,
        *,
        action_dim: int,
        action_limit: float,
        obs_dim: int,
        width: int,
        height: int,
        camera: str,
    ) -> None:
        """Build ``model`` / ``data`` from ``xml``, the renderer (``camera``), the action
        space ``Box(±action_limit, (action_dim,), float32)``, the observation space
        ``Box(±inf, (obs_dim,), float64)``; ``_nstate``; ``_t = 0``."""
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._renderer = OffscreenRenderer(self.model, width, height, camera=camera)
        lim = np.float32(action_limit)
        self.action_space = spaces.Box(-lim, lim, shape=(action_dim,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)
        self._nstate = get_state(self.model, self.data).size
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The task's start state at rest (deterministic, see the class doc); ``seed``
        seeds ``np_random``."""
        super().reset(seed=seed)
        self._reset_physics()
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        """The observation of the current state."""
        raise NotImplementedError

    def _advance(self, action: Any) -> None:
        """Hold ``action`` as the actuator controls for :attr:`substeps` physics steps.

        Raises:
            ShapeError / ValueRangeError: ``action`` not ``action_space.shape[0]``
                finite numbers.
            gymnasium.error.ResetNeeded: the episode's :attr:`episode_steps` are done.
        """
        a = as_vector(action, "action", length=int(self.action_space.shape[0]))
        if self._t >= self.episode_steps:
            raise ResetNeeded(
                f"step: the episode has ended ({self.episode_steps} steps); call reset() first"
            )
        self.data.ctrl[:] = a
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)

    def set_physics_state(self, state: Any, *, episode_over: bool = True) -> None:
        """Show a physics state (e.g. the end of a batched rollout) for rendering.

        Args:
            state: full physics state vector.
            episode_over: mark the episode ended (``step`` then needs a ``reset``).
        """
        set_state(self.model, self.data, as_vector(state, "state", length=self._nstate))
        if episode_over:
            self._t = self.episode_steps

    def _reset_physics(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_kinematics(self.model, self.data)
        self._reset_extra()
        self._t = 0

    def _reset_extra(self) -> None:
        """Per-episode state of the subclass, cleared at every reset (none by default)."""


class FastEpisodicEnv(EpisodicDMPEnv):
    """An :class:`EpisodicDMPEnv` whose ``step`` can run through ``mujoco.rollout``.

    What the episodic tasks share: with ``fast`` set (and no trajectory recording) a
    step is one batched rollout of one ω instead of the generic step loop; ``render``
    shows the final state of the last rollout; ``close`` also closes the rollout pool.
    A subclass calls :meth:`_init_fast` in its constructor, stores the last rollout's
    final physics state in ``_last_state`` from its ``rollout_batch``, and implements
    :meth:`_fast_result`.
    """

    def _init_fast(self, inner: MujocoStepEnv, fast: bool, n_threads: int) -> None:
        """Set ``fast``, the rollout pool ``_runner`` on ``inner``'s model, the start
        state ``_x0`` and its ``_qpos`` / ``_qvel`` slices, and ``_last_state``."""
        self.fast = check_flag(fast, "fast")
        self._runner = BatchRollout(inner.model, n_threads=n_threads)
        self._x0 = get_state(inner.model, inner.data)  # the start at rest, t = 0
        sl = state_slices(inner.model)
        self._qpos, self._qvel = sl["qpos"], sl["qvel"]
        self._last_state: np.ndarray | None = None  # final state of the last fast rollout
        self._shown_over = False  # a render put a fast rollout's end into the inner env

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Seed ``np_random`` and reset the inner env (its fixed start; no context)."""
        self._last_state = None
        self._shown_over = False
        return super().reset(seed=seed, options=options)

    def _reset_inner(self, options: dict[str, Any] | None = None) -> None:
        self._inner_options = options
        super()._reset_inner(options)

    def _generic_batch(self, w: np.ndarray, return_trajectories: bool) -> dict[str, Any]:
        """The base class's step loop over the ``(B, n_params)`` rows ``w`` (the
        ``fast=False`` path of ``rollout_batch``, which returns no trajectories)."""
        if return_trajectories:
            raise ConfigurationError(
                "return_trajectories: only with fast=True (use record_trajectory=True "
                "and step() for the generic path)"
            )
        return super().rollout_batch(w)

    def _simulate(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``(B, n_params)`` rows ``w`` through ``mujoco.rollout`` from the start.

        Returns:
            ``(targets, states)``: the DMP's targets ``(B, T + 1, n_dims)`` (the start
            first) and the physics states ``(B, T * substeps, nstate)`` after each
            physics step, each target held for the inner env's ``substeps``.
        """
        targets, _, _ = self.dmp.rollout(w)
        k = self.step_env.substeps
        return targets, self._runner.run(self._x0, np.repeat(targets[:, 1:], k, axis=1))

    def _fast_result(self, res: dict[str, Any]) -> tuple[float, dict[str, Any]]:
        """``(reward, info)`` of a one-row ``rollout_batch`` result."""
        raise NotImplementedError

    def render(self) -> Any:
        """Render the final state of the last rollout (the start state before any step)."""
        if self._last_state is not None:
            self.step_env.set_physics_state(self._last_state)
            self._last_state = None
            self._shown_over = True  # the inner env no longer holds its reset's start
        return super().render()

    def close(self) -> None:
        """Close the inner env and the rollout thread pool."""
        self._runner.close()
        super().close()

    def _run(self, omega: np.ndarray) -> tuple[float, dict[str, Any]]:
        if not self.fast or self.record_trajectory:
            self._last_state = None
            if self._fresh and self._shown_over:
                # a render showed a fast rollout's end: back to the reset's start (the
                # same seed and options give the same inner reset)
                self._inner_reset = self.step_env.reset(
                    seed=self._inner_seed, options=self._inner_options
                )
            self._shown_over = False
            return super()._run(omega)
        if not self._fresh:  # draw the inner seed as the generic path does (the start is fixed)
            self._inner_seed = int(self.np_random.integers(2**31 - 1))
        self._fresh = False
        reward, info = self._fast_result(self.rollout_batch(omega[None, :]))
        info["return"] = reward
        info["n_steps"] = self.step_env.episode_steps
        info["inner_seed"] = self._inner_seed
        return reward, info
