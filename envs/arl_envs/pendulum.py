"""Pendulum swing-up (Daniel et al. sections 6.2.4, 6.2.5), step-based and episodic.

A pole on a torque-limited hinge, swung up from hanging and balanced (two symmetric
solutions); the model, the features and the reasons behind the numbers are in
``docs/pendulum.md``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, SupportsFloat

import numpy as np

from arl_envs._mujoco import (
    FastEpisodicEnv,
    MujocoStepEnv,
    mjcf_preamble,
)
from arl_wrappers._validation import as_matrix, as_vector
from arl_wrappers.errors import ConfigurationError, ShapeError
from arl_wrappers.policy_search.dmp import DMP

__all__ = [
    "CONTROL_DT",
    "DURATION",
    "ENERGIES",
    "EXPLORATION_SIGMA",
    "FEATURES",
    "FRICTION",
    "GRAVITY",
    "KP",
    "KV",
    "N_BASIS",
    "N_PARAMS",
    "N_STEPS",
    "N_SUBSTEPS",
    "OMEGA_BOUND",
    "PHYSICS_TIMESTEP",
    "POLE_INERTIA",
    "POLE_LENGTH",
    "POLE_MASS",
    "TARGET_LIMIT",
    "TORQUE_LIMIT",
    "PendulumSwingUpEnv",
    "PendulumSwingUpEpisodicEnv",
    "angle_to_upright",
    "known_good_omega",
    "make_dmp",
    "model_xml",
    "phi1",
    "phi2",
    "true_reward",
]

POLE_LENGTH = 0.5
POLE_MASS = 10.0
POLE_INERTIA = POLE_MASS * POLE_LENGTH**2 / 3.0
POLE_RADIUS = 0.02
GRAVITY = 9.81
FRICTION = 0.3
TORQUE_LIMIT = 30.0
KP = 150.0
KV = 10.0
TARGET_LIMIT = 2.0 * math.pi
DURATION = 5.0
CONTROL_DT = 0.02
N_STEPS = 250
PHYSICS_TIMESTEP = 0.005
N_SUBSTEPS = 4
N_BASIS = 10
N_PARAMS = N_BASIS
OMEGA_BOUND = 20.0
EXPLORATION_SIGMA = 2.0

#: Outcome feature names, in outcome order.
FEATURES: tuple[str, ...] = ("phi1", "phi2")
#: Variants of ``phi2``.
ENERGIES: tuple[str, ...] = ("paper", "mechanical")

Energy = Literal["paper", "mechanical"]

_OBS_DIM = 5
_FIXTURE = Path(__file__).resolve().parent / "fixtures" / "pendulum_omega.json"


# --------------------------------------------------------------------------- features
def phi1(theta: Any) -> Any:
    """``-sum_t (1 - cos(theta_t + pi))`` over the last axis (dimensionless).

    Args:
        theta: ``(T,)`` or ``(B, T)`` joint angles (rad, ``0`` hanging) after each control
            step ``t = 1 .. T``.

    Returns:
        A float for ``(T,)``, else ``(B,)`` float64; 0 is upright throughout.
    """
    th = np.asarray(theta, dtype=np.float64)
    val = -np.sum(1.0 - np.cos(th + np.pi), axis=-1)
    return float(val) if th.ndim == 1 else val


def phi2(theta: Any, dtheta: Any, energy: Energy = "paper") -> Any:
    """The energy feature of section 6.2.5 over the last axis.

    ``energy="paper"``: ``sum_t [1/2 m (l dtheta_t)^2 + m (l - cos(theta_t + pi))]`` with
    ``m = 10`` kg, ``l = 0.5`` m (the paper's formula literally; see ``docs/pendulum.md``
    for its units). ``energy="mechanical"``:
    ``sum_t [1/2 I dtheta_t^2 + m g (l/2) (1 - cos theta_t)]`` in J.

    Args:
        theta: ``(T,)`` or ``(B, T)`` joint angles (rad).
        dtheta: same shape, joint velocities (rad/s).
        energy: ``"paper"`` or ``"mechanical"``.

    Returns:
        A float for ``(T,)`` inputs, else ``(B,)`` float64.
    """
    _check_energy(energy)
    th = np.asarray(theta, dtype=np.float64)
    om = np.asarray(dtheta, dtype=np.float64)
    if th.shape != om.shape:
        raise ShapeError(f"dtheta: expected the shape of theta {th.shape}, got {om.shape}")
    if energy == "paper":
        per_step = 0.5 * POLE_MASS * (POLE_LENGTH * om) ** 2 + POLE_MASS * (
            POLE_LENGTH - np.cos(th + np.pi)
        )
    else:
        per_step = 0.5 * POLE_INERTIA * om**2 + POLE_MASS * GRAVITY * 0.5 * POLE_LENGTH * (
            1.0 - np.cos(th)
        )
    val = np.sum(per_step, axis=-1)
    return float(val) if th.ndim == 1 else val


def true_reward(outcome: Any) -> Any:
    """The programmed expert's reward: ``phi1``, the first outcome feature.

    Use it as the oracle's reward function (the oracle adds the noise).

    Args:
        outcome: ``(d,)`` or ``(N, d)`` outcome (``[phi1]`` or ``[phi1, phi2]``), or an
            object with an ``outcome`` attribute (an :class:`arl_wrappers.Episode`).

    Returns:
        A float for one outcome, else an ``(N,)`` float64 array.
    """
    o = getattr(outcome, "outcome", outcome)
    single = np.ndim(o) == 1
    arr = as_vector(o, "outcome")[None, :] if single else as_matrix(o, "outcome")
    if arr.shape[1] not in (1, 2):
        raise ShapeError(f"outcome: expected 1 or 2 features ([phi1(, phi2)]), got {arr.shape}")
    return float(arr[0, 0]) if single else arr[:, 0].copy()


def angle_to_upright(theta: Any) -> np.ndarray:
    """``|theta - pi|`` wrapped to ``[0, pi]`` (rad): 0 upright (either direction)."""
    th = np.asarray(theta, dtype=np.float64)
    return np.abs(np.angle(np.exp(1j * (th - np.pi))))


def _check_energy(energy: Any) -> str:
    if energy not in ENERGIES:
        raise ConfigurationError(f"energy: expected one of {ENERGIES}, got {energy!r}")
    return str(energy)


def _check_features(features: Any) -> tuple[str, ...]:
    if isinstance(features, str) or not isinstance(features, Sequence):
        raise ConfigurationError(
            f"features: expected ('phi1',) or ('phi1', 'phi2'), got {features!r}"
        )
    feats = tuple(features)
    if feats not in (("phi1",), ("phi1", "phi2")):
        raise ConfigurationError(
            f"features: expected ('phi1',) or ('phi1', 'phi2'), got {features!r}"
        )
    return feats


def _outcome(
    theta: np.ndarray, dtheta: np.ndarray, features: tuple[str, ...], energy: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(outcome (B, d), phi1 (B,), phi2 (B,))`` from ``(B, T)`` angles and velocities."""
    p1 = np.asarray(phi1(theta), dtype=np.float64).reshape(-1)
    p2 = np.asarray(phi2(theta, dtheta, energy), dtype=np.float64).reshape(-1)
    cols = [p1] if features == ("phi1",) else [p1, p2]
    return np.stack(cols, axis=1), p1, p2


# --------------------------------------------------------------------------- model
def make_dmp() -> DMP:
    """The episodic view's DMP: 1 DoF x 10 basis functions, T = 5 s, dt = 0.02 s, 0 -> 0."""
    return DMP(
        n_dims=1,
        n_basis=N_BASIS,
        duration=DURATION,
        dt=CONTROL_DT,
        y0=np.zeros(1),
        goal=np.zeros(1),
        forcing="sustained",
    )


def known_good_omega(direction: int = 1) -> np.ndarray:
    """``(10,)`` swing-up parameters found by true-reward REPS (``fixtures/``).

    Args:
        direction: ``+1`` (ends at ``theta = +pi``) or ``-1`` (ends at ``-pi``).
    """
    if direction not in (1, -1) or isinstance(direction, bool):
        raise ConfigurationError(f"direction: expected +1 or -1, got {direction!r}")
    with _FIXTURE.open() as fh:
        data = json.load(fh)
    return np.asarray(data["omega"]["+1" if direction == 1 else "-1"], dtype=np.float64)


def model_xml() -> str:
    """The MJCF of the pendulum (constants of this module)."""
    l_half = POLE_LENGTH / 2.0
    i_com = POLE_MASS * POLE_LENGTH**2 / 12.0
    lim = repr(TARGET_LIMIT)
    head = mjcf_preamble(
        "arl_pendulum_swing_up",
        timestep=PHYSICS_TIMESTEP,
        integrator="Euler",
        gravity=f"0 0 -{GRAVITY!r}",
        texrepeat=4,
    )
    return (
        head
        + f"""  <worldbody>
    <light pos="0 -3 3" dir="0 1 -1" directional="true"/>
    <camera name="front" pos="0 -2.4 0" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="backdrop" type="plane" size="1.2 1.2 0.1" pos="0 0.3 0" zaxis="0 -1 0"
          material="grid" contype="0" conaffinity="0"/>
    <geom name="mount" type="cylinder" size="0.05 0.05" pos="0 0.06 0" zaxis="0 1 0"
          rgba=".3 .3 .3 1" contype="0" conaffinity="0"/>
    <site name="top" type="sphere" pos="0 0 {POLE_LENGTH!r}" size="0.03" rgba=".3 1 .4 1"/>
    <body name="pole">
      <joint name="hinge" type="hinge" axis="0 -1 0" damping="{FRICTION!r}"/>
      <inertial pos="0 0 -{l_half!r}" mass="{POLE_MASS!r}"
                diaginertia="{i_com!r} {i_com!r} 1e-6"/>
      <geom name="pole" type="capsule" fromto="0 0 0 0 0 -{POLE_LENGTH!r}"
            size="{POLE_RADIUS!r}" mass="0" contype="0" conaffinity="0" rgba=".85 .6 .3 1"/>
      <site name="tip" type="sphere" pos="0 0 -{POLE_LENGTH!r}" size="0.04"
            rgba="1 .2 .2 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="servo" joint="hinge" kp="{KP!r}" kv="{KV!r}" ctrlrange="-{lim} {lim}"
              forcerange="-{TORQUE_LIMIT!r} {TORQUE_LIMIT!r}"/>
  </actuator>
</mujoco>
"""
    )


def _final_info(outcome: np.ndarray, p1: float, p2: float, final_angle: float) -> dict[str, Any]:
    return {
        "outcome": np.array(outcome, dtype=np.float64, copy=True),
        "phi1": float(p1),
        "phi2": float(p2),
        "true_reward": float(p1),
        "final_angle": float(final_angle),
    }


# --------------------------------------------------------------------------- step env
class PendulumSwingUpEnv(MujocoStepEnv):
    """Pendulum swing-up, step-based: action = joint-angle target (``docs/pendulum.md``).

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (front view, ``(height, width, 3)`` uint8).
        features: ``("phi1",)`` (default) or ``("phi1", "phi2")``: the outcome vector.
        energy: ``"paper"`` (default) or ``"mechanical"``: the variant of ``phi2``.
        width, height: frame size for ``rgb_array`` (at most 1024).

    Observation ``(5,)`` float64: ``[theta (rad), dtheta/dt (rad/s), cos theta, sin theta,
    t / T]``. Action ``(1,)``: target angle (rad), clamped to ``[-2 pi, 2 pi]``; the servo
    torque is limited to 30 N m. Reward ``-(1 + cos theta_t)`` per step (return =
    ``phi1``). Episode: ``N_STEPS = 250`` actions of ``CONTROL_DT = 0.02`` s; the last
    has ``terminated=True`` and ``info["outcome"]``, ``"phi1"``, ``"phi2"``,
    ``"true_reward"`` (= ``phi1``), ``"final_angle"`` (rad).
    """

    episode_steps = N_STEPS
    substeps = N_SUBSTEPS

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        features: Sequence[str] = ("phi1",),
        energy: Energy = "paper",
        width: int = 480,
        height: int = 480,
    ) -> None:
        self._set_render_mode(render_mode)
        self.features = _check_features(features)
        self.energy = _check_energy(energy)
        self._init_physics(
            model_xml(),
            action_dim=1,
            action_limit=TARGET_LIMIT,
            obs_dim=_OBS_DIM,
            width=width,
            height=height,
            camera="front",
        )
        self._theta = np.zeros(N_STEPS)
        self._dtheta = np.zeros(N_STEPS)
        self._reset_physics()

    @property
    def outcome_dim(self) -> int:
        """Length of the outcome vector (1 or 2)."""
        return len(self.features)

    # ------------------------------------------------------------------ gym API
    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply a target angle for one control step (``N_SUBSTEPS`` physics steps).

        Raises:
            ShapeError / ValueRangeError: ``action`` not one finite number.
            gymnasium.error.ResetNeeded: stepping after the last step of an episode.
        """
        self._advance(action)
        theta, dtheta = float(self.data.qpos[0]), float(self.data.qvel[0])
        self._theta[self._t] = theta
        self._dtheta[self._t] = dtheta
        self._t += 1
        reward = -(1.0 - math.cos(theta + math.pi))
        obs = self._obs()
        if self._t < N_STEPS:
            return obs, reward, False, False, {}
        out, p1, p2 = _outcome(self._theta[None], self._dtheta[None], self.features, self.energy)
        return obs, reward, True, False, _final_info(out[0], p1[0], p2[0], theta)

    # ------------------------------------------------------------------ helpers
    @property
    def angle(self) -> float:
        """Current joint angle (rad, unwrapped; 0 hanging)."""
        return float(self.data.qpos[0])

    def _obs(self) -> np.ndarray:
        th, om = float(self.data.qpos[0]), float(self.data.qvel[0])
        return np.array([th, om, math.cos(th), math.sin(th), self._t / N_STEPS])

    def _reset_extra(self) -> None:
        self._theta[:] = 0.0
        self._dtheta[:] = 0.0


# --------------------------------------------------------------------------- episodic env


class PendulumSwingUpEpisodicEnv(FastEpisodicEnv):
    """Pendulum swing-up, episodic: action = DMP weights ``omega`` (10,) of the target angle.

    Built from :class:`PendulumSwingUpEnv` and :func:`make_dmp` by
    :class:`~arl_wrappers.policy_search.episodic.EpisodicDMPEnv`; with ``fast=True``
    (default) ``step`` and :meth:`rollout_batch` simulate through ``mujoco.rollout``
    (same model and controls as the generic step loop; the outcomes agree to rounding,
    see ``tests/test_pendulum.py``).

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (the final state of the last rollout).
        features: ``("phi1",)`` (default) or ``("phi1", "phi2")``.
        energy: ``"paper"`` (default) or ``"mechanical"`` (the variant of ``phi2``).
        fast: use ``mujoco.rollout`` (default) instead of the generic step loop.
        n_threads: threads of ``mujoco.rollout`` for large batches.
        record_trajectory: put the inner step trajectory in ``info["trajectory"]``
            (forces the generic path for ``step``).
        width, height: frame size for ``rgb_array``.

    The reward of ``step`` is ``phi1`` (the summed per-step rewards of the inner env).
    """

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        features: Sequence[str] = ("phi1",),
        energy: Energy = "paper",
        fast: bool = True,
        n_threads: int = 1,
        record_trajectory: bool = False,
        width: int = 480,
        height: int = 480,
    ) -> None:
        inner = PendulumSwingUpEnv(
            render_mode, features=features, energy=energy, width=width, height=height
        )
        super().__init__(
            inner, make_dmp(), action_bound=OMEGA_BOUND, record_trajectory=record_trajectory
        )
        self._init_fast(inner, fast, n_threads)
        self.features = inner.features
        self.energy = inner.energy

    def rollout_batch(self, omegas: Any, *, return_trajectories: bool = False) -> dict[str, Any]:
        """Roll out B parameter vectors at once.

        Args:
            omegas: ``(B, 10)`` DMP weights (a ``(10,)`` vector is read as B = 1).
            return_trajectories: also return the angle trajectories.

        Returns:
            ``{"outcomes": (B, d), "rewards": (B,) phi1, "phi1": (B,), "phi2": (B,),
            "final_angles": (B,) rad}``, with ``return_trajectories`` also ``"theta"``
            and ``"dtheta"`` ``(B, N_STEPS + 1)`` (rad, rad/s; the start first) and
            ``"targets"`` ``(B, N_STEPS + 1)`` (the DMP, rad). With ``fast=False``: the
            generic loop of the base class, keys ``"outcomes"``, ``"rewards"`` (summed
            inner rewards), ``"phi1"``, ``"phi2"``, ``"final_angles"``, ``"infos"``.

        Raises:
            ShapeError / ValueRangeError: ``omegas`` of the wrong shape or not finite.
        """
        w = as_matrix(omegas, "omegas", dim=self.n_params)
        if not self.fast:
            out = self._generic_batch(w, return_trajectories)
            for key, src in (("phi1", "phi1"), ("phi2", "phi2"), ("final_angles", "final_angle")):
                out[key] = np.array([i[src] for i in out["infos"]])
            return out
        pos, states = self._simulate(w)
        at_steps = states[:, N_SUBSTEPS - 1 :: N_SUBSTEPS]  # (B, N_STEPS, nstate)
        theta = at_steps[:, :, self._qpos][:, :, 0]
        dtheta = at_steps[:, :, self._qvel][:, :, 0]
        outcomes, p1, p2 = _outcome(theta, dtheta, self.features, self.energy)
        out: dict[str, Any] = {
            "outcomes": outcomes,
            "rewards": p1.copy(),
            "phi1": p1,
            "phi2": p2,
            "final_angles": theta[:, -1].copy(),
        }
        if return_trajectories:
            zeros = np.zeros((w.shape[0], 1))
            out["theta"] = np.concatenate([zeros + self._x0[self._qpos][0], theta], axis=1)
            out["dtheta"] = np.concatenate([zeros + self._x0[self._qvel][0], dtheta], axis=1)
            out["targets"] = pos[:, :, 0]
        self._last_state = states[-1, -1].copy()
        return out

    def _fast_result(self, res: dict[str, Any]) -> tuple[float, dict[str, Any]]:
        info = _final_info(
            res["outcomes"][0], res["phi1"][0], res["phi2"][0], res["final_angles"][0]
        )
        return info["phi1"], info
