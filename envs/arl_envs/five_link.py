"""Five-link reaching (Daniel et al. section 6.1), step-based and episodic.

A planar arm of five rigid links joined by hinge joints, simulated in MuJoCo, reaching
with its tip for a fixed target. It moves in a horizontal plane (gravity off: it would
not act on the vertical hinge axes anyway); links do not collide with each other or
anything else.

Model (all lengths in the task's length unit, "units"; angles in rad)
-----------------------------------------------------------------------
- Links: ``LINK_LENGTHS = (1, 1, 1, 1, 1)``, capsules of radius 0.04 and mass
  ``LINK_MASS = 0.05`` each. The base joint sits at the origin; at zero angles the arm
  lies straight along +x with its tip at (5, 0). Joint angles are relative (each link's
  angle to the previous one) and unlimited, so the tip is at
  ``sum_i L_i (cos(q_1 + .. + q_i), sin(q_1 + .. + q_i))`` (:func:`forward_kinematics`).
- Joints: armature (reflected rotor inertia) ``ARMATURE = 1`` per joint, which dominates
  the joint-space inertia of joints 3-5 (the links add about 2.1 at joint 1 and 1.1 at
  joint 2 in the straight start pose) and lets one pair of gains serve all joints.
- Control: one MuJoCo ``position`` actuator per joint, a PD servo
  ``tau = KP (q_des - q) - KV dq/dt`` with ``KP = 2e4`` N m/rad, ``KV = 300`` N m s/rad;
  targets are clamped to ``ctrlrange = [-pi, pi]`` (``JOINT_TARGET_LIMIT``). With these
  gains a DMP trajectory drawn from the initial exploration is tracked to about
  0.02 rad (mean absolute error).
- Time: physics step ``PHYSICS_TIMESTEP = 0.005`` s (``implicitfast`` integrator),
  control step ``CONTROL_DT = 0.01`` s (``N_SUBSTEPS = 2`` physics steps per action),
  horizon ``DURATION = 1`` s = ``N_STEPS = 100`` actions. The arm starts at rest at
  ``q = 0``; the start is deterministic (the task has no context and no reset noise).
- Target: ``TARGET = (1, 3)``, 3.16 units from the base and 5 from the start tip.

True reward (the programmed expert's; paper: ``R = 1000 - 100 ||p_r - p_g||``)
-----------------------------------------------------------------------------
:func:`reward_from_position` of the tip position ``p_r`` at the end of the episode
(``p_g = TARGET``), and :func:`true_reward` of the outcome (final joint angles, through
:func:`forward_kinematics`). At the start pose the reward is 500; it lies in
``[1000 - 100 (5 + |p_g|), 1000] = [184, 1000]``.

Outcome features ``phi(tau)``: the final joint angles ``q(T)`` (5,), in rad, joint space
(relative angles, not wrapped): the reward model has to learn the forward kinematics, as
in the paper. ``info["outcome"]`` at the last step; ``info["end_effector"]`` (2,) and
``info["true_reward"]`` beside it.

Envs
----
- :class:`FiveLinkReachEnv` (``arl/FiveLinkReach-v0``), step-based: action = joint
  position targets ``Box(-pi, pi, (5,), float32)`` rad, observation (13,) float64 =
  ``[q (5) rad, dq/dt (5) rad/s, tip position (2) units, t / T (1)]``; reward 0 at every
  step except the last (step ``N_STEPS``), which returns the true reward with
  ``terminated=True`` (a fixed-horizon task: the time feature makes the state Markov).
- :class:`FiveLinkReachEpisodicEnv` (``arl/FiveLinkReachEpisodic-v0``), episodic: action
  = DMP parameters ``omega`` (100,) (``N_BASIS = 20`` basis functions per joint,
  joint-major; ``"sustained"`` forcing, so the weights are attractor offsets in rad),
  ``Box(-10, 10)`` (``OMEGA_BOUND``; not clipped); observation = the constant context
  ``[0.0]`` (the task has no context); ``step(omega)`` = one rollout, reward = the true
  reward (the "vanilla REPS" signal). :meth:`FiveLinkReachEpisodicEnv.rollout_batch`
  runs B rollouts at once through ``mujoco.rollout``.

Recommended initial exploration: ``omega ~ N(0, EXPLORATION_SIGMA^2 I)`` with
``EXPLORATION_SIGMA = 1`` rad. Under it (500 rollouts, seed 0) the final joint angles
spread with a std of 0.36-0.39 rad per joint, and the true reward has mean 524, std 147,
5th-95th percentile 311-801, range 242-984; see ``tests/test_five_link.py``. (The DMP
alone gives a final-position std of about ``0.37 sigma``; the servo adds little.)
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, SupportsFloat

import mujoco
import numpy as np

from arl_envs._mujoco import (
    FastEpisodicEnv,
    MujocoStepEnv,
    mjcf_preamble,
)
from arl_wrappers._validation import as_matrix, as_vector
from arl_wrappers.errors import ShapeError
from arl_wrappers.policy_search.dmp import DMP

__all__ = [
    "ARMATURE",
    "CONTROL_DT",
    "DURATION",
    "EXPLORATION_SIGMA",
    "JOINT_TARGET_LIMIT",
    "KP",
    "KV",
    "LINK_LENGTHS",
    "LINK_MASS",
    "N_BASIS",
    "N_JOINTS",
    "N_PARAMS",
    "N_STEPS",
    "N_SUBSTEPS",
    "OMEGA_BOUND",
    "PHYSICS_TIMESTEP",
    "TARGET",
    "FiveLinkReachEnv",
    "FiveLinkReachEpisodicEnv",
    "forward_kinematics",
    "known_good_omega",
    "make_dmp",
    "model_xml",
    "reward_from_position",
    "true_reward",
]

N_JOINTS = 5
LINK_LENGTHS: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)
LINK_MASS = 0.05
LINK_RADIUS = 0.04
ARMATURE = 1.0
KP = 2.0e4
KV = 300.0
JOINT_TARGET_LIMIT = math.pi
TARGET: tuple[float, float] = (1.0, 3.0)
DURATION = 1.0
CONTROL_DT = 0.01
N_STEPS = 100
PHYSICS_TIMESTEP = 0.005
N_SUBSTEPS = 2
N_BASIS = 20
N_PARAMS = N_JOINTS * N_BASIS
OMEGA_BOUND = 10.0
EXPLORATION_SIGMA = 1.0

_OBS_DIM = 2 * N_JOINTS + 3
_FIXTURE = Path(__file__).resolve().parent / "fixtures" / "five_link_omega.json"


# --------------------------------------------------------------------------- functions
def forward_kinematics(q: Any, link_lengths: Any = LINK_LENGTHS) -> np.ndarray:
    """Tip position of the planar arm: ``sum_i L_i (cos theta_i, sin theta_i)``.

    Args:
        q: ``(..., n)`` relative joint angles (rad); ``theta_i = q_1 + .. + q_i``.
        link_lengths: ``(n,)`` link lengths (units).

    Returns:
        ``(..., 2)`` tip position (units) in the arm's plane (base at the origin).
    """
    lengths = as_vector(link_lengths, "link_lengths")
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim < 1 or qa.shape[-1] != lengths.shape[0]:
        raise ShapeError(f"q: expected shape (..., {lengths.shape[0]}), got {qa.shape}")
    theta = np.cumsum(qa, axis=-1)
    return np.stack([np.cos(theta) @ lengths, np.sin(theta) @ lengths], axis=-1)


def reward_from_position(position: Any, target: Any = TARGET) -> Any:
    """True reward ``1000 - 100 ||p - p_g||`` of tip position(s).

    Args:
        position: ``(2,)`` or ``(N, 2)`` tip position(s) (units).
        target: ``(2,)`` target ``p_g`` (units).

    Returns:
        A float for one position, else an ``(N,)`` float64 array.
    """
    p = as_matrix(position, "position", dim=2)
    g = as_vector(target, "target", length=2)
    r = 1000.0 - 100.0 * np.linalg.norm(p - g[None, :], axis=1)
    return float(r[0]) if np.ndim(position) == 1 else r


def true_reward(outcome: Any, target: Any = TARGET) -> Any:
    """The programmed expert's reward of an outcome (final joint angles).

    ``reward_from_position(forward_kinematics(outcome), target)``. Use it as the
    oracle's reward function: ``NoisyOracle(true_reward, noise_std=20.0)``.

    Args:
        outcome: ``(5,)`` or ``(N, 5)`` final joint angles (rad), or an object with an
            ``outcome`` attribute (an :class:`arl_wrappers.Episode`).
        target: ``(2,)`` target position (units).

    Returns:
        A float for one outcome, else an ``(N,)`` float64 array.
    """
    o = getattr(outcome, "outcome", outcome)
    q = as_matrix(o, "outcome", dim=N_JOINTS)
    r = reward_from_position(forward_kinematics(q), target)
    return float(r[0]) if np.ndim(o) == 1 else r


def make_dmp() -> DMP:
    """The task's DMP: 5 joints x 20 basis functions, T = 1 s, dt = 0.01 s, from and to 0."""
    return DMP(
        n_dims=N_JOINTS,
        n_basis=N_BASIS,
        duration=DURATION,
        dt=CONTROL_DT,
        y0=np.zeros(N_JOINTS),
        goal=np.zeros(N_JOINTS),
        forcing="sustained",
    )


def known_good_omega() -> np.ndarray:
    """``(100,)`` parameters found by true-reward REPS (``fixtures/``); true reward >= 990."""
    with _FIXTURE.open() as fh:
        data = json.load(fh)
    return np.asarray(data["omega"], dtype=np.float64)


def model_xml(target: Any = TARGET) -> str:
    """The MJCF of the arm (constants of this module), with the target marker at ``target``."""
    g = as_vector(target, "target", length=2)
    lim = repr(JOINT_TARGET_LIMIT)
    bodies, closing = [], []
    for i, length in enumerate(LINK_LENGTHS):
        pos = "0 0 0" if i == 0 else f"{LINK_LENGTHS[i - 1]!r} 0 0"
        bodies.append(
            f'<body name="link{i}" pos="{pos}">'
            f'<joint name="joint{i}"/>'
            f'<geom name="link{i}" fromto="0 0 0 {length!r} 0 0" mass="{LINK_MASS!r}"/>'
        )
        closing.append("</body>")
    tip = f'<site name="end_effector" pos="{LINK_LENGTHS[-1]!r} 0 0" size="0.1" rgba="0 .8 .2 1"/>'
    actuators = "".join(f'<position name="act{i}" joint="joint{i}"/>' for i in range(N_JOINTS))
    head = mjcf_preamble(
        "arl_five_link_reach",
        timestep=PHYSICS_TIMESTEP,
        integrator="implicitfast",
        gravity="0 0 0",
        texrepeat=6,
    )
    return (
        head
        + f"""  <default>
    <joint type="hinge" axis="0 0 1" armature="{ARMATURE!r}"/>
    <geom type="capsule" size="{LINK_RADIUS!r}" contype="0" conaffinity="0" rgba=".85 .6 .3 1"/>
    <position kp="{KP!r}" kv="{KV!r}" ctrlrange="-{lim} {lim}"/>
  </default>
  <worldbody>
    <light pos="0 0 10" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="0 0 12" xyaxes="1 0 0 0 1 0" fovy="55"/>
    <geom name="floor" type="plane" size="6.5 6.5 0.1" pos="0 0 -0.2" material="grid"/>
    <geom name="base" type="cylinder" size="0.12 0.05" pos="0 0 -0.05" rgba=".3 .3 .3 1"/>
    <site name="target" type="sphere" pos="{float(g[0])!r} {float(g[1])!r} 0" size="0.15"
          rgba="1 .2 .2 1"/>
    {"".join(bodies)}{tip}{"".join(closing)}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>
"""
    )


def _final_info(qpos: np.ndarray, end_effector: np.ndarray, reward: float) -> dict[str, Any]:
    return {
        "outcome": np.array(qpos, dtype=np.float64, copy=True),
        "end_effector": np.array(end_effector, dtype=np.float64, copy=True),
        "true_reward": float(reward),
    }


# --------------------------------------------------------------------------- step env
class FiveLinkReachEnv(MujocoStepEnv):
    """Five-link reaching, step-based: action = joint position targets (see module doc).

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (top view, ``(height, width, 3)`` uint8).
        target: ``(2,)`` target position (units); default :data:`TARGET`.
        width, height: frame size for ``rgb_array`` (at most 1024).

    Observation ``(13,)`` float64: ``[q (rad), dq/dt (rad/s), tip (units), t / T]``.
    Action ``(5,)``: position targets (rad); outside ``[-pi, pi]`` they are clamped by the
    actuators. Episode: ``N_STEPS = 100`` actions of ``CONTROL_DT = 0.01`` s; the last
    one returns the true reward, ``terminated=True`` and ``info["outcome"]`` (final
    joint angles, rad), ``info["end_effector"]``, ``info["true_reward"]``.
    """

    episode_steps = N_STEPS
    substeps = N_SUBSTEPS

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        target: Any = TARGET,
        width: int = 480,
        height: int = 480,
    ) -> None:
        self._set_render_mode(render_mode)
        self.target = as_vector(target, "target", length=2).copy()
        self._init_physics(
            model_xml(self.target),
            action_dim=N_JOINTS,
            action_limit=JOINT_TARGET_LIMIT,
            obs_dim=_OBS_DIM,
            width=width,
            height=height,
            camera="top",
        )
        self._site = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector"))
        self._reset_physics()

    # ------------------------------------------------------------------ gym API
    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply position targets for one control step (``N_SUBSTEPS`` physics steps).

        Raises:
            ShapeError / ValueRangeError: ``action`` not 5 finite numbers.
            gymnasium.error.ResetNeeded: stepping after the last step of an episode.
        """
        self._advance(action)
        mujoco.mj_kinematics(self.model, self.data)  # site positions of the new state
        self._t += 1
        obs = self._obs()
        if self._t < N_STEPS:
            return obs, 0.0, False, False, {}
        ee = self.end_effector
        reward = reward_from_position(ee, self.target)
        return obs, reward, True, False, _final_info(self.data.qpos, ee, reward)

    # ------------------------------------------------------------------ helpers
    @property
    def end_effector(self) -> np.ndarray:
        """``(2,)`` tip position (units) of the current state, from MuJoCo's kinematics."""
        return self.data.site_xpos[self._site, :2].copy()

    def _obs(self) -> np.ndarray:
        return np.concatenate(
            [self.data.qpos, self.data.qvel, self.end_effector, [self._t / N_STEPS]]
        )


# --------------------------------------------------------------------------- episodic env
class FiveLinkReachEpisodicEnv(FastEpisodicEnv):
    """Five-link reaching, episodic: action = DMP parameters ``omega`` (100,).

    Built from :class:`FiveLinkReachEnv` and :func:`make_dmp` by
    :class:`~arl_wrappers.policy_search.episodic.EpisodicDMPEnv`; with ``fast=True``
    (default) ``step`` and :meth:`rollout_batch` bypass the Python step loop and simulate
    through ``mujoco.rollout`` (same model, same controls: the outcomes agree with the
    generic path to rounding, see ``tests/test_five_link.py``).

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (the final pose of the last rollout).
        fast: use ``mujoco.rollout`` (default) instead of the generic step loop.
        n_threads: threads of ``mujoco.rollout`` for large batches.
        target: ``(2,)`` target position (units).
        record_trajectory: put the inner step trajectory in ``info["trajectory"]``
            (forces the generic path for ``step``).
        width, height: frame size for ``rgb_array``.
    """

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        fast: bool = True,
        n_threads: int = 1,
        target: Any = TARGET,
        record_trajectory: bool = False,
        width: int = 480,
        height: int = 480,
    ) -> None:
        inner = FiveLinkReachEnv(render_mode=render_mode, target=target, width=width, height=height)
        super().__init__(
            inner,
            make_dmp(),
            action_bound=OMEGA_BOUND,
            record_trajectory=record_trajectory,
        )
        self._init_fast(inner, fast, n_threads)
        self.target = inner.target

    def rollout_batch(self, omegas: Any, *, return_trajectories: bool = False) -> dict[str, Any]:
        """Roll out B parameter vectors at once.

        Args:
            omegas: ``(B, 100)`` DMP parameters (a ``(100,)`` vector is read as B = 1).
            return_trajectories: also return the joint trajectories.

        Returns:
            ``{"outcomes": (B, 5) final joint angles (rad), "rewards": (B,) true rewards,
            "end_effectors": (B, 2) final tip positions (units), "final_velocities":
            (B, 5) rad/s}``, with ``return_trajectories`` also ``"qpos"``
            ``(B, N_STEPS + 1, 5)`` at the control steps (the start pose first). With
            ``fast=False``: the generic loop of the base class, keys ``"outcomes"``,
            ``"rewards"``, ``"end_effectors"`` and ``"infos"`` (the B step infos).

        Raises:
            ShapeError / ValueRangeError: ``omegas`` of the wrong shape or not finite.
        """
        w = as_matrix(omegas, "omegas", dim=self.n_params)
        if not self.fast:
            out = self._generic_batch(w, return_trajectories)
            out["end_effectors"] = np.stack([i["end_effector"] for i in out["infos"]])
            return out
        _, states = self._simulate(w)
        final = states[:, -1]
        q = final[:, self._qpos].copy()
        ee = forward_kinematics(q)
        out = {
            "outcomes": q,
            "rewards": reward_from_position(ee, self.target).reshape(-1),
            "end_effectors": ee,
            "final_velocities": final[:, self._qvel].copy(),
        }
        if return_trajectories:
            traj = states[:, N_SUBSTEPS - 1 :: N_SUBSTEPS, self._qpos]
            start = np.broadcast_to(self._x0[self._qpos], (w.shape[0], 1, N_JOINTS))
            out["qpos"] = np.concatenate([start, traj], axis=1)
        self._last_state = final[-1].copy()
        return out

    def _fast_result(self, res: dict[str, Any]) -> tuple[float, dict[str, Any]]:
        reward = float(res["rewards"][0])
        return reward, _final_info(res["outcomes"][0], res["end_effectors"][0], reward)
