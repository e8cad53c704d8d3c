"""The MuJoCo simulation of one scripted grasp, shared by the episodic and step envs.

Part of :mod:`arl_envs.grasping`; the grasp's phases and measurements are described in
``docs/grasping.md``.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from arl_envs.grasp_grading import HELD_HEIGHT, GraspResult, orientation_change
from arl_envs.grasp_model import (
    _N_MEASURE,
    _OPEN,
    FINGER_NAMES,
    JOINT_NAMES,
    N_CONTROL_STEPS,
    N_FINGERS,
    N_JOINTS,
    N_PHYSICS_STEPS,
    N_SUBSTEPS,
    PHASES,
    _check_object,
    arm_trajectory,
    model_xml,
    omega_to_joint_targets,
)
from arl_wrappers._validation import as_vector
from arl_wrappers.errors import ConfigurationError

__all__ = ["GraspSimulator"]


class GraspSimulator:
    """One MuJoCo model of hand + table + object, stepping through the scripted grasp.

    Shared by both views: :meth:`reset`, then :meth:`advance` with the normalised finger
    targets once per control step (``N_CONTROL_STEPS`` times), then :meth:`result`.

    Args:
        object_name: ``"box"`` or ``"pestle"``.

    Attributes:
        model, data: the MuJoCo model and data. k: physics steps done this episode.
    """

    def __init__(self, object_name: str = "box") -> None:
        self.object_name = _check_object(object_name)
        self.model = mujoco.MjModel.from_xml_string(model_xml(self.object_name))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm = arm_trajectory()
        self._obj = int(m.body("object").id)
        self._palm = int(m.body("palm").id)
        self._obj_qpos = int(m.jnt_qposadr[m.joint("object").id])
        self._tips = {int(m.body(f"{f}_tip").id): i for i, f in enumerate(FINGER_NAMES)}
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._dadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._dist_qadr = np.array([m.jnt_qposadr[m.joint(f"{f}_distal").id] for f in FINGER_NAMES])
        self._finger_act = np.array([m.actuator(n).id for n in JOINT_NAMES])
        self._finger_actadr = m.actuator_actadr[self._finger_act]
        self._f6 = np.zeros(6)
        self.k = 0
        self.reset()

    # ------------------------------------------------------------------ episode
    def reset(self, object_offset: Any = (0.0, 0.0, 0.0)) -> None:
        """Start pose: hand open above the object at rest.

        Args:
            object_offset: ``(dx, dy, dyaw)`` shift (m, m, rad) of the object's start pose
                from the centre (reset noise; zeros by default).
        """
        off = as_vector(object_offset, "object_offset", length=3)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._qadr] = _OPEN
        d.qpos[self._dist_qadr] = _OPEN[2::3]
        d.act[self._finger_actadr] = _OPEN
        d.ctrl[self._finger_act] = _OPEN
        q = self._obj_qpos
        d.qpos[q : q + 2] += off[:2]
        d.qpos[q + 3 : q + 7] = [math.cos(off[2] / 2), 0.0, 0.0, math.sin(off[2] / 2)]
        mujoco.mj_forward(m, d)
        self.k = 0
        self._p0 = d.xipos[self._obj].copy()
        self._r0 = d.xmat[self._obj].reshape(3, 3).copy()
        self._force_sum = np.zeros(N_FINGERS)
        self._n_measured = 0
        self._held_steps = 0
        self._lift_height = 0.0
        self._rel_lift = np.zeros(3)
        self._touching = 0

    @property
    def done(self) -> bool:
        """All ``N_PHYSICS_STEPS`` physics steps are done."""
        return self.k >= N_PHYSICS_STEPS

    def advance(self, omega: np.ndarray) -> None:
        """One control step (``N_SUBSTEPS`` physics steps) with normalised targets.

        Args:
            omega: ``(15,)`` normalised finger targets (clipped to ``[-1, 1]``).
        """
        m, d = self.model, self.data
        d.ctrl[self._finger_act] = omega_to_joint_targets(omega)
        close_end = PHASES["close"][1] * N_SUBSTEPS
        hold_end = PHASES["hold"][1] * N_SUBSTEPS
        measure_from = N_PHYSICS_STEPS - _N_MEASURE
        z0 = self._p0[2]
        for _ in range(N_SUBSTEPS):
            d.ctrl[:5] = self._arm[self.k]
            mujoco.mj_step(m, d)
            self.k += 1
            k = self.k
            if k > hold_end and d.xipos[self._obj, 2] - z0 >= HELD_HEIGHT:
                self._held_steps += 1
            if k == close_end:
                self._touching = int(np.count_nonzero(self._tip_forces()))
            elif k == hold_end:
                self._lift_height = float(d.xipos[self._obj, 2] - z0)
                self._rel_lift = self._relative_position()
            if k > measure_from:
                self._force_sum += np.linalg.norm(self._tip_forces(vectors=True), axis=1)
                self._n_measured += 1

    def tip_force_vectors(self) -> np.ndarray:
        """``(5, 3)`` world-frame force (N) of the object on each fingertip, last physics step.

        The sum over the fingertip's contacts with the object (``mj_contactForce``,
        rotated out of each contact frame); ``FINGER_NAMES`` order.
        """
        return self._tip_forces(vectors=True)

    def tip_force_magnitudes(self) -> np.ndarray:
        """``(5,)`` fingertip-object force magnitudes (N) of the last physics step."""
        return np.linalg.norm(self._tip_forces(vectors=True), axis=1)

    def result(self) -> GraspResult:
        """The :class:`GraspResult` of the finished episode.

        Raises:
            ConfigurationError: the episode is not finished yet.
        """
        if not self.done:
            raise ConfigurationError(
                f"result: the grasp is not finished ({self.k} of {N_PHYSICS_STEPS} steps)"
            )
        d = self.data
        n_after = N_PHYSICS_STEPS - PHASES["hold"][1] * N_SUBSTEPS
        return GraspResult(
            object_name=self.object_name,
            forces=self._force_sum / max(self._n_measured, 1),
            lift_height=self._lift_height,
            final_height=float(d.xipos[self._obj, 2] - self._p0[2]),
            held_fraction=self._held_steps / n_after,
            tilt=orientation_change(self.object_name, self._r0, d.xmat[self._obj]),
            slip=float(np.linalg.norm(self._relative_position() - self._rel_lift)),
            touching=self._touching,
        )

    def run(self, omega: Any, object_offset: Any = (0.0, 0.0, 0.0)) -> GraspResult:
        """Reset, hold ``omega`` for the whole grasp, return the result."""
        w = as_vector(omega, "omega", length=N_JOINTS)
        self.reset(object_offset)
        for _ in range(N_CONTROL_STEPS):
            self.advance(w)
        return self.result()

    # ------------------------------------------------------------------ observations
    def joint_positions(self) -> np.ndarray:
        """``(15,)`` actuated finger joint angles (rad), :data:`JOINT_NAMES` order."""
        return self.data.qpos[self._qadr].copy()

    def joint_velocities(self) -> np.ndarray:
        """``(15,)`` their velocities (rad/s)."""
        return self.data.qvel[self._dadr].copy()

    # ------------------------------------------------------------------ internals
    def _relative_position(self) -> np.ndarray:
        d = self.data
        rot = d.xmat[self._palm].reshape(3, 3)
        return rot.T @ (d.xipos[self._obj] - d.xpos[self._palm])

    def _tip_forces(self, vectors: bool = False) -> np.ndarray:
        """``(5, 3)`` world-frame force of the object on each fingertip (N)."""
        m, d = self.model, self.data
        out = np.zeros((N_FINGERS, 3))
        obj = self._obj
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if b1 == obj:
                tip, sign = self._tips.get(int(b2)), 1.0  # force on geom2 (the tip)
            elif b2 == obj:
                tip, sign = self._tips.get(int(b1)), -1.0
            else:
                continue
            if tip is None:
                continue
            mujoco.mj_contactForce(m, d, i, self._f6)
            out[tip] += sign * (c.frame.reshape(3, 3).T @ self._f6[:3])
        if vectors:
            return out
        return np.linalg.norm(out, axis=1)
