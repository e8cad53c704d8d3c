"""Via-point tasks (Daniel et al. sections 6.1.5, 6.1.6, Table 2), step-based and episodic.

A planar point mass tracks a two-dimensional DMP trajectory and has to pass one or two
via points at fixed times. Simulated in MuJoCo so that the tasks render and share the
machinery of the other ``arl_envs`` tasks; the plane is horizontal (gravity off) and
nothing collides.

Model (lengths in the task's length unit, "units"; times in s)
--------------------------------------------------------------
- Point mass: a sphere of mass ``MASS = 1`` (radius 0.05 units, drawn only) on two
  slide joints ``x`` and ``y`` (unlimited).
- Control: one MuJoCo ``position`` actuator per joint, a PD servo
  ``F = KP (y_des - y) - KV dy/dt`` with ``KP = 2e4``, ``KV = 300`` (the five-link
  task's gains; critically damped, natural frequency 141 rad/s). Targets are clamped to
  ``ctrlrange = [-3, 3]`` (``TARGET_LIMIT``); the mass tracks a DMP drawn from the
  initial exploration to about 0.01 units (mean absolute error).
- Time: physics step ``PHYSICS_TIMESTEP = 0.005`` s (``implicitfast``), control step
  ``CONTROL_DT = 0.01`` s (``N_SUBSTEPS = 2``), horizon ``DURATION = 1`` s =
  ``N_STEPS = 100`` actions. The mass starts at rest at ``START = (0, 0)``;
  the start is deterministic (no context, no reset noise).
- DMP (:func:`make_dmp`): 2 DoF x ``N_BASIS = 10`` basis functions = 20 parameters
  (the paper's "20 dimensional action space"), from ``START`` towards ``GOAL = (1, 0)``,
  ``T = 1`` s, ``dt = 0.01`` s, ``"sustained"`` forcing: the weights are offsets of the
  moving attractor in units (see :mod:`arl_wrappers.policy_search.dmp`), so ``omega = 0``
  moves straight to the goal and the weights can bend the path anywhere. Layout:
  ``omega[:10]`` for x, ``omega[10:]`` for y.
- Via points (``VIA_POINTS``, ``VIA_TIMES``): one via point ``p_1 = (0.5, 0.8)`` at
  ``t_1 = 0.5`` s (``arl/ViaPoint1*``); two via points ``p_1 = (0.3, 0.8)`` at
  ``t_1 = 0.3`` s and ``p_2 = (0.7, -0.8)`` at ``t_2 = 0.7`` s (``arl/ViaPoint2*``).
  The via times are control steps (``t_v / CONTROL_DT`` is an integer); other via
  points can be passed to the constructors.

Outcome features ``phi(tau)`` and true reward
---------------------------------------------
- Outcome: the via-point offsets ``o = [y(t_1) - p_1, y(t_2) - p_2]`` of the *simulated*
  mass position (not of the DMP target), in units: ``(2,)`` for one via point,
  ``(4,)`` for two, ordered ``[dx_1, dy_1, dx_2, dy_2]``. In ``info["outcome"]`` at the
  last step, beside ``info["via_positions"]`` ``(k, 2)`` (units),
  ``info["final_position"]`` ``(2,)`` and ``info["true_reward"]``.
- True reward (the programmed expert's, :func:`true_reward`):
  ``R(o) = 1000 - REWARD_SCALE * sum_v ||y(t_v) - p_v||`` with ``REWARD_SCALE = c = 100``
  per unit: the paper's 1000-scale and the same slope as its five-link reward
  (``1000 - 100 ||p_r - p_g||``), so the oracle noise of std 20 means 0.2 units in both
  tasks. It is a function of the outcome only (no effort term), so a rater who sees the
  outcome sees everything the reward depends on. A policy within 0.05 units in total
  scores >= 995 (Table 2's good policies reach 995-999); a demonstration passing 0.1
  units from each of two via points scores 980.

Envs
----
- :class:`ViaPointEnv` (``arl/ViaPoint1-v0`` = :class:`ViaPoint1Env`,
  ``arl/ViaPoint2-v0`` = :class:`ViaPoint2Env`), step-based: action = position targets
  ``Box(-3, 3, (2,), float32)`` units; observation ``(5,)`` float64 =
  ``[x, y (units), dx/dt, dy/dt (units/s), t / T]``; reward 0 at every step but the
  last (step ``N_STEPS``), which returns the true reward with ``terminated=True``.
- :class:`ViaPointEpisodicEnv` (``arl/ViaPoint1Episodic-v0`` =
  :class:`ViaPoint1EpisodicEnv`, ``arl/ViaPoint2Episodic-v0`` =
  :class:`ViaPoint2EpisodicEnv`), episodic: action = ``omega`` ``(20,)``,
  ``Box(-5, 5)`` (``OMEGA_BOUND``; informational, not clipped); observation the constant
  context ``[0.0]``; ``step(omega)`` = one rollout, reward = the true reward.
  :meth:`ViaPointEpisodicEnv.rollout_batch` runs B rollouts through ``mujoco.rollout``.

Recommended initial exploration: ``omega ~ N(0, EXPLORATION_SIGMA^2 I)`` with
``EXPLORATION_SIGMA = 0.5`` units. Under it (1000 rollouts, seed 0) the via-point offsets
spread with a std of 0.23-0.25 units per coordinate; the true reward of one via point
has mean 904, std 23, maximum 972; of two via points mean 809, std 31, maximum 915
(``omega = 0``: 907 and 816). True-reward REPS reaches > 999.9 on both
(``fixtures/make_via_points_omega.py``).

Imperfect demonstrations (for the MaxEnt IRL baseline of Table 2):
:func:`imperfect_demonstrations` returns seeded demonstrations whose simulated paths pass
between ``min_offset`` (0.02) and ``max_offset`` (0.1) units from every via point, with
their ``omega``, trajectories, outcomes and true rewards.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, SupportsFloat

import numpy as np

from arl_envs._mujoco import (
    FastEpisodicEnv,
    MujocoStepEnv,
    mjcf_preamble,
)
from arl_wrappers._validation import as_matrix, as_vector, check_int, check_positive
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.dmp import DMP

__all__ = [
    "CONTROL_DT",
    "DEMO_MAX_OFFSET",
    "DEMO_MIN_OFFSET",
    "DURATION",
    "EXPLORATION_SIGMA",
    "GOAL",
    "KP",
    "KV",
    "MASS",
    "N_BASIS",
    "N_DIMS",
    "N_PARAMS",
    "N_STEPS",
    "N_SUBSTEPS",
    "OMEGA_BOUND",
    "PHYSICS_TIMESTEP",
    "REWARD_SCALE",
    "START",
    "TARGET_LIMIT",
    "VIA_POINTS",
    "VIA_TIMES",
    "Demonstrations",
    "ViaPoint1Env",
    "ViaPoint1EpisodicEnv",
    "ViaPoint2Env",
    "ViaPoint2EpisodicEnv",
    "ViaPointEnv",
    "ViaPointEpisodicEnv",
    "imperfect_demonstrations",
    "known_good_omega",
    "make_dmp",
    "model_xml",
    "true_reward",
    "via_point_distances",
]

N_DIMS = 2
N_BASIS = 10
N_PARAMS = N_DIMS * N_BASIS
MASS = 1.0
MASS_RADIUS = 0.05
KP = 2.0e4
KV = 300.0
TARGET_LIMIT = 3.0
START: tuple[float, float] = (0.0, 0.0)
GOAL: tuple[float, float] = (1.0, 0.0)
DURATION = 1.0
CONTROL_DT = 0.01
N_STEPS = 100
PHYSICS_TIMESTEP = 0.005
N_SUBSTEPS = 2
REWARD_SCALE = 100.0
OMEGA_BOUND = 5.0
EXPLORATION_SIGMA = 0.5
DEMO_MAX_OFFSET = 0.1
DEMO_MIN_OFFSET = 0.02

#: Default via points (units) per task: number of via points -> ((x, y), ...).
VIA_POINTS: dict[int, tuple[tuple[float, float], ...]] = {
    1: ((0.5, 0.8),),
    2: ((0.3, 0.8), (0.7, -0.8)),
}
#: Default via times (s) per task: number of via points -> (t_1, ...).
VIA_TIMES: dict[int, tuple[float, ...]] = {1: (0.5,), 2: (0.3, 0.7)}

_OBS_DIM = 2 * N_DIMS + 1
_FIXTURES = Path(__file__).resolve().parent / "fixtures"


# --------------------------------------------------------------------------- functions
def via_point_distances(outcome: Any) -> np.ndarray:
    """Distances ``||y(t_v) - p_v||`` (units) of outcome(s).

    Args:
        outcome: ``(2k,)`` or ``(N, 2k)`` via-point offsets ``[dx_1, dy_1, ...]`` (units),
            or an object with an ``outcome`` attribute (an :class:`arl_wrappers.Episode`).

    Returns:
        ``(k,)`` for one outcome, else ``(N, k)`` float64.
    """
    o = getattr(outcome, "outcome", outcome)
    single = np.ndim(o) == 1
    arr = as_vector(o, "outcome")[None, :] if single else as_matrix(o, "outcome")
    if arr.shape[1] % 2:
        raise ShapeError(
            f"outcome: expected 2 entries per via point (shape (N, 2k)), got {arr.shape}"
        )
    dist = np.linalg.norm(arr.reshape(arr.shape[0], -1, 2), axis=2)
    return dist[0] if single else dist


def true_reward(outcome: Any) -> Any:
    """The programmed expert's reward ``1000 - 100 * sum_v ||y(t_v) - p_v||``.

    Use it as the oracle's reward function: ``NoisyOracle(true_reward, noise_std=20.0)``.

    Args:
        outcome: ``(2k,)`` or ``(N, 2k)`` via-point offsets (units), or an object with an
            ``outcome`` attribute (an :class:`arl_wrappers.Episode`). ``k`` (the number
            of via points) is read from the length.

    Returns:
        A float for one outcome, else an ``(N,)`` float64 array.
    """
    o = getattr(outcome, "outcome", outcome)
    dist = via_point_distances(o)
    r = 1000.0 - REWARD_SCALE * np.sum(dist, axis=-1)
    return float(r) if np.ndim(o) == 1 else np.asarray(r, dtype=np.float64)


def make_dmp() -> DMP:
    """The tasks' DMP: 2 DoF x 10 basis functions, T = 1 s, dt = 0.01 s, START -> GOAL."""
    return DMP(
        n_dims=N_DIMS,
        n_basis=N_BASIS,
        duration=DURATION,
        dt=CONTROL_DT,
        y0=np.array(START),
        goal=np.array(GOAL),
        forcing="sustained",
    )


def known_good_omega(n_via_points: int = 1) -> np.ndarray:
    """``(20,)`` parameters found by true-reward REPS (``fixtures/``); true reward >= 999.

    Args:
        n_via_points: 1 or 2 (the default via points of that task).
    """
    k = _check_n_via(n_via_points)
    with (_FIXTURES / f"via_point{k}_omega.json").open() as fh:
        data = json.load(fh)
    return np.asarray(data["omega"], dtype=np.float64)


def _check_n_via(n_via_points: Any) -> int:
    if isinstance(n_via_points, bool) or n_via_points not in VIA_POINTS:
        raise ConfigurationError(
            f"n_via_points: expected one of {sorted(VIA_POINTS)}, got {n_via_points!r}"
        )
    return int(n_via_points)


def _via_config(
    n_via_points: int, via_points: Any, via_times: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated ``(k, 2)`` via points, ``(k,)`` times (s) and ``(k,)`` control-step indices."""
    k = _check_n_via(n_via_points) if via_points is None or via_times is None else None
    pts = as_matrix(VIA_POINTS[k] if via_points is None else via_points, "via_points", dim=2)
    times = as_vector(VIA_TIMES[k] if via_times is None else via_times, "via_times")
    if times.shape[0] != pts.shape[0]:
        raise ShapeError(
            f"via_times: expected one time per via point ({pts.shape[0]}), got {times.shape[0]}"
        )
    steps = np.rint(times / CONTROL_DT).astype(np.int64)
    if np.any(np.abs(steps * CONTROL_DT - times) > 1e-9) or np.any(steps < 1):
        raise ValueRangeError(
            f"via_times: expected multiples of {CONTROL_DT} s in (0, {DURATION}], got {times}"
        )
    if np.any(steps > N_STEPS):
        raise ValueRangeError(f"via_times: expected times <= {DURATION} s, got {times}")
    return pts, times, steps


def model_xml(via_points: Any = VIA_POINTS[1]) -> str:
    """The MJCF of the point mass (constants of this module) with via-point markers."""
    pts = as_matrix(via_points, "via_points", dim=2)
    lim = repr(TARGET_LIMIT)
    markers = "".join(
        f'<site name="via{i}" type="sphere" pos="{p[0]!r} {p[1]!r} 0" size="0.06"'
        f' rgba="1 .2 .2 1"/>'
        for i, p in enumerate(pts.tolist())
    )
    head = mjcf_preamble(
        "arl_via_points",
        timestep=PHYSICS_TIMESTEP,
        integrator="implicitfast",
        gravity="0 0 0",
        texrepeat=4,
    )
    return (
        head
        + f"""  <default>
    <position kp="{KP!r}" kv="{KV!r}" ctrlrange="-{lim} {lim}"/>
  </default>
  <worldbody>
    <light pos="0.5 0 5" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="0.5 0 3.2" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.1" pos="0.5 0 -0.1" material="grid"
          contype="0" conaffinity="0"/>
    <site name="start" type="box" pos="{START[0]!r} {START[1]!r} 0" size="0.04 0.04 0.01"
          rgba=".3 .6 1 1"/>
    <site name="goal" type="box" pos="{GOAL[0]!r} {GOAL[1]!r} 0" size="0.04 0.04 0.01"
          rgba=".3 1 .4 1"/>
    {markers}
    <body name="mass" pos="{START[0]!r} {START[1]!r} 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="mass" type="sphere" size="{MASS_RADIUS!r}" mass="{MASS!r}" contype="0"
            conaffinity="0" rgba=".95 .75 .2 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="act_x" joint="x"/>
    <position name="act_y" joint="y"/>
  </actuator>
</mujoco>
"""
    )


def _final_info(
    via_positions: np.ndarray, via_points: np.ndarray, final_position: np.ndarray
) -> dict[str, Any]:
    outcome = (via_positions - via_points).reshape(-1)
    return {
        "outcome": np.array(outcome, dtype=np.float64, copy=True),
        "via_positions": np.array(via_positions, dtype=np.float64, copy=True),
        "final_position": np.array(final_position, dtype=np.float64, copy=True),
        "true_reward": true_reward(outcome),
    }


# --------------------------------------------------------------------------- step env
class ViaPointEnv(MujocoStepEnv):
    """Via-point task, step-based: action = position targets of the point mass (module doc).

    Args:
        n_via_points: 1 or 2: which default task (``VIA_POINTS``, ``VIA_TIMES``).
        render_mode: ``None`` or ``"rgb_array"`` (top view, ``(height, width, 3)`` uint8).
        via_points: ``(k, 2)`` via points (units), overriding the default (with
            ``via_times``).
        via_times: ``(k,)`` via times (s), multiples of ``CONTROL_DT`` in ``(0, 1]``.
        width, height: frame size for ``rgb_array`` (at most 1024).

    Observation ``(5,)`` float64: ``[x, y (units), dx/dt, dy/dt (units/s), t / T]``.
    Action ``(2,)``: position targets (units), clamped to ``[-3, 3]`` by the actuators.
    Episode: ``N_STEPS = 100`` actions of ``CONTROL_DT = 0.01`` s; the last returns the
    true reward, ``terminated=True``, ``info["outcome"]`` ``(2k,)`` via-point offsets
    (units), ``info["via_positions"]`` ``(k, 2)``, ``info["final_position"]``,
    ``info["true_reward"]``.
    """

    episode_steps = N_STEPS
    substeps = N_SUBSTEPS

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(
        self,
        n_via_points: int = 1,
        render_mode: str | None = None,
        *,
        via_points: Any = None,
        via_times: Any = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        self._set_render_mode(render_mode)
        self.via_points, self.via_times, self._via_steps = _via_config(
            n_via_points, via_points, via_times
        )
        self.n_via_points = int(self.via_points.shape[0])
        self._init_physics(
            model_xml(self.via_points),
            action_dim=N_DIMS,
            action_limit=TARGET_LIMIT,
            obs_dim=_OBS_DIM,
            width=width,
            height=height,
            camera="top",
        )
        self._via_pos = np.zeros((self.n_via_points, 2))
        self._reset_physics()

    # ------------------------------------------------------------------ gym API
    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply position targets for one control step (``N_SUBSTEPS`` physics steps).

        Raises:
            ShapeError / ValueRangeError: ``action`` not 2 finite numbers.
            gymnasium.error.ResetNeeded: stepping after the last step of an episode.
        """
        self._advance(action)
        self._t += 1
        hit = self._via_steps == self._t
        if np.any(hit):
            self._via_pos[hit] = self.data.qpos
        obs = self._obs()
        if self._t < N_STEPS:
            return obs, 0.0, False, False, {}
        info = _final_info(self._via_pos, self.via_points, self.data.qpos)
        return obs, info["true_reward"], True, False, info

    # ------------------------------------------------------------------ helpers
    @property
    def position(self) -> np.ndarray:
        """``(2,)`` current position of the mass (units)."""
        return self.data.qpos.copy()

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel, [self._t / N_STEPS]])

    def _reset_extra(self) -> None:
        self._via_pos[:] = 0.0


class ViaPoint1Env(ViaPointEnv):
    """``arl/ViaPoint1-v0``: :class:`ViaPointEnv` with one via point (0.5, 0.8) at 0.5 s."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(1, render_mode, **kwargs)


class ViaPoint2Env(ViaPointEnv):
    """``arl/ViaPoint2-v0``: two via points, (0.3, 0.8) at 0.3 s and (0.7, -0.8) at 0.7 s."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(2, render_mode, **kwargs)


# --------------------------------------------------------------------------- episodic env
class ViaPointEpisodicEnv(FastEpisodicEnv):
    """Via-point task, episodic: action = DMP parameters ``omega`` (20,).

    Built from :class:`ViaPointEnv` and :func:`make_dmp` by
    :class:`~arl_wrappers.policy_search.episodic.EpisodicDMPEnv`; with ``fast=True``
    (default) ``step`` and :meth:`rollout_batch` simulate through ``mujoco.rollout``
    (same model and controls as the generic step loop; the outcomes agree to rounding,
    see ``tests/test_via_points.py``).

    Args:
        n_via_points: 1 or 2 (default task).
        render_mode: ``None`` or ``"rgb_array"`` (the final state of the last rollout).
        fast: use ``mujoco.rollout`` (default) instead of the generic step loop.
        n_threads: threads of ``mujoco.rollout`` for large batches.
        via_points, via_times: override the default via points (units) / times (s).
        record_trajectory: put the inner step trajectory in ``info["trajectory"]``
            (forces the generic path for ``step``).
        width, height: frame size for ``rgb_array``.
    """

    def __init__(
        self,
        n_via_points: int = 1,
        render_mode: str | None = None,
        *,
        fast: bool = True,
        n_threads: int = 1,
        via_points: Any = None,
        via_times: Any = None,
        record_trajectory: bool = False,
        width: int = 480,
        height: int = 480,
    ) -> None:
        inner = ViaPointEnv(
            n_via_points,
            render_mode,
            via_points=via_points,
            via_times=via_times,
            width=width,
            height=height,
        )
        super().__init__(
            inner, make_dmp(), action_bound=OMEGA_BOUND, record_trajectory=record_trajectory
        )
        self._init_fast(inner, fast, n_threads)
        self.via_points = inner.via_points
        self.via_times = inner.via_times
        self.n_via_points = inner.n_via_points
        self._via_idx = N_SUBSTEPS * inner._via_steps - 1  # physics-step rows of the via times

    def rollout_batch(self, omegas: Any, *, return_trajectories: bool = False) -> dict[str, Any]:
        """Roll out B parameter vectors at once.

        Args:
            omegas: ``(B, 20)`` DMP parameters (a ``(20,)`` vector is read as B = 1).
            return_trajectories: also return the positions at every control step.

        Returns:
            ``{"outcomes": (B, 2k) via-point offsets (units), "rewards": (B,) true
            rewards, "via_positions": (B, k, 2) (units), "final_positions": (B, 2)}``,
            with ``return_trajectories`` also ``"positions"`` ``(B, N_STEPS + 1, 2)``
            (the start first) and ``"targets"`` ``(B, N_STEPS + 1, 2)`` (the DMP).
            With ``fast=False``: the generic loop of the base class, keys
            ``"outcomes"``, ``"rewards"``, ``"via_positions"``, ``"final_positions"``,
            ``"infos"``.

        Raises:
            ShapeError / ValueRangeError: ``omegas`` of the wrong shape or not finite.
        """
        w = as_matrix(omegas, "omegas", dim=self.n_params)
        if not self.fast:
            out = self._generic_batch(w, return_trajectories)
            out["via_positions"] = np.stack([i["via_positions"] for i in out["infos"]])
            out["final_positions"] = np.stack([i["final_position"] for i in out["infos"]])
            return out
        pos, states = self._simulate(w)
        via = states[:, self._via_idx][:, :, self._qpos]  # (B, k, 2)
        offsets = (via - self.via_points[None]).reshape(w.shape[0], -1)
        final = states[:, -1]
        out: dict[str, Any] = {
            "outcomes": offsets,
            "rewards": np.asarray(true_reward(offsets), dtype=np.float64).reshape(-1),
            "via_positions": via.copy(),
            "final_positions": final[:, self._qpos].copy(),
        }
        if return_trajectories:
            traj = states[:, N_SUBSTEPS - 1 :: N_SUBSTEPS, self._qpos]
            start = np.broadcast_to(self._x0[self._qpos], (w.shape[0], 1, N_DIMS))
            out["positions"] = np.concatenate([start, traj], axis=1)
            out["targets"] = pos
        self._last_state = final[-1].copy()
        return out

    def _fast_result(self, res: dict[str, Any]) -> tuple[float, dict[str, Any]]:
        info = _final_info(res["via_positions"][0], self.via_points, res["final_positions"][0])
        return info["true_reward"], info


class ViaPoint1EpisodicEnv(ViaPointEpisodicEnv):
    """``arl/ViaPoint1Episodic-v0``: :class:`ViaPointEpisodicEnv` with one via point."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(1, render_mode, **kwargs)


class ViaPoint2EpisodicEnv(ViaPointEpisodicEnv):
    """``arl/ViaPoint2Episodic-v0``: :class:`ViaPointEpisodicEnv` with two via points."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(2, render_mode, **kwargs)


# --------------------------------------------------------------------------- demonstrations
@dataclass(frozen=True, eq=False)
class Demonstrations:
    """Imperfect demonstrations of a via-point task (see :func:`imperfect_demonstrations`).

    Attributes:
        omegas: ``(n, 20)`` DMP parameters that produce them.
        positions: ``(n, N_STEPS + 1, 2)`` simulated mass positions (units) at the control
            steps ``t_k = k * CONTROL_DT`` (the start first): the demonstrated paths.
        targets: ``(n, N_STEPS + 1, 2)`` the DMP trajectories (position targets, units).
        times: ``(N_STEPS + 1,)`` sample times (s).
        outcomes: ``(n, 2k)`` outcome features (via-point offsets, units).
        distances: ``(n, k)`` distance of each demonstration from each via point (units).
        rewards: ``(n,)`` true rewards.
        via_points: ``(k, 2)`` the via points (units). via_times: ``(k,)`` (s).
        seed: the seed they were drawn with.
    """

    omegas: np.ndarray
    positions: np.ndarray
    targets: np.ndarray
    times: np.ndarray
    outcomes: np.ndarray
    distances: np.ndarray
    rewards: np.ndarray
    via_points: np.ndarray
    via_times: np.ndarray
    seed: int

    def __len__(self) -> int:
        return int(self.omegas.shape[0])


def imperfect_demonstrations(
    n: int,
    n_via_points: int = 1,
    *,
    seed: int = 0,
    max_offset: float = DEMO_MAX_OFFSET,
    min_offset: float = DEMO_MIN_OFFSET,
    variation: float = 0.1,
    env: ViaPointEpisodicEnv | None = None,
) -> Demonstrations:
    """Seeded imperfect demonstrations passing close to, but not through, the via points.

    For the MaxEnt IRL comparison of Table 2 ("demonstrations that passed close to the via
    point (at most 0.1 units away)"). For demonstration ``i`` and via point ``v`` an aim
    point ``p_v + r (cos a, sin a)`` is drawn with ``a ~ U(0, 2 pi)`` and
    ``r ~ U(min_offset, max_offset)``; the demonstration's ``omega`` is the one closest to
    ``xi_i ~ N(0, variation^2 I)`` (units; a per-demonstration style, so that
    demonstrations differ away from the via points too) whose simulated path passes
    exactly through the aim points. The point mass and servo are linear (no contacts, no
    gravity, targets inside the actuator range), so the via positions are affine in
    ``omega`` and this is one least-norm solve; every demonstration is simulated and
    checked (redrawn if the check fails, e.g. because a target left the actuator range).

    Args:
        n: number of demonstrations.
        n_via_points: 1 or 2 (the default tasks), unless ``env`` is given.
        seed: seed of the draws (same seed, same demonstrations).
        max_offset: largest distance from a via point (units), > ``min_offset``.
        min_offset: smallest distance from a via point (units), >= 0.
        variation: std of the per-demonstration style ``xi`` (units).
        env: the episodic env to demonstrate (its via points); default a new
            :class:`ViaPointEpisodicEnv` for ``n_via_points``.

    Returns:
        :class:`Demonstrations` with ``n`` demonstrations.

    Raises:
        ValueRangeError: bad ``n`` / offsets; ConfigurationError: bad ``n_via_points``.
    """
    n = check_int(n, "n", error=ValueRangeError)
    hi = check_positive(max_offset, "max_offset")
    lo = check_positive(min_offset, "min_offset", strict=False)
    if not lo < hi:
        raise ValueRangeError(f"min_offset: expected < max_offset = {hi}, got {lo}")
    var = check_positive(variation, "variation", strict=False)
    own = env is None
    e = ViaPointEpisodicEnv(n_via_points) if env is None else env
    try:
        k = e.n_via_points
        # Affine map omega -> via positions, from 1 + 20 rollouts: y = b + A omega.
        basis = np.vstack([np.zeros(e.n_params), np.eye(e.n_params)])
        via = e.rollout_batch(basis)["via_positions"].reshape(basis.shape[0], 2 * k)
        b = via[0]
        a_mat = (via[1:] - b).T  # (2k, 20)
        a_pinv = np.linalg.pinv(a_mat)
        rng = np.random.default_rng(seed)
        omegas: list[np.ndarray] = []
        tries = 0
        while len(omegas) < n:
            tries += 1
            if tries > 100 * n:
                raise ValueRangeError(
                    "imperfect_demonstrations: could not place demonstrations inside the "
                    "offset band; widen max_offset - min_offset or reduce variation"
                )
            angle = rng.uniform(0.0, 2.0 * math.pi, k)
            radius = rng.uniform(lo, hi, k)
            aim = e.via_points + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
            xi = rng.normal(0.0, var, e.n_params)
            omega = xi + a_pinv @ (aim.reshape(-1) - b - a_mat @ xi)
            dist = via_point_distances(e.rollout_batch(omega[None])["outcomes"][0])
            if np.all(dist <= hi) and np.all(dist >= lo - 1e-6):
                omegas.append(omega)
        w = np.stack(omegas)
        res = e.rollout_batch(w, return_trajectories=True)
        return Demonstrations(
            omegas=w,
            positions=res["positions"],
            targets=res["targets"],
            times=e.dmp.times.copy(),
            outcomes=res["outcomes"],
            distances=via_point_distances(res["outcomes"]),
            rewards=res["rewards"],
            via_points=e.via_points.copy(),
            via_times=e.via_times.copy(),
            seed=int(seed),
        )
    finally:
        if own:
            e.close()
