"""The grasping Gymnasium envs (episodic and step-based) and the search's start point.

Part of :mod:`arl_envs.grasping`; the envs' spaces and the exploration numbers are
explained in ``docs/grasping.md``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, SupportsFloat

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from arl_envs._mujoco import MujocoEnv, OffscreenRenderer, get_state, set_state
from arl_envs.grasp_grading import GraspResult, expert_rating, grade, naive_reward
from arl_envs.grasp_model import (
    CONTROL_DT,
    N_FINGERS,
    N_JOINTS,
    N_PHYSICS_STEPS,
    _check_object,
)
from arl_envs.grasp_sim import GraspSimulator
from arl_wrappers._validation import as_matrix, as_vector, check_positive
from arl_wrappers.errors import ConfigurationError

__all__ = [
    "EXPLORATION_SIGMA",
    "INITIAL_MEAN",
    "GraspBoxEnv",
    "GraspBoxStepEnv",
    "GraspEnv",
    "GraspPestleEnv",
    "GraspPestleStepEnv",
    "GraspStepEnv",
    "known_good_omega",
]

#: recommended initial search distribution: N(INITIAL_MEAN, EXPLORATION_SIGMA^2 I), a
#: half-closed preshape (abduction 0, proximal 0.5, middle 0.7 for every finger)
INITIAL_MEAN: tuple[float, ...] = (0.0, 0.5, 0.7) * N_FINGERS
EXPLORATION_SIGMA = 0.3

_OBS_DIM = 2 * N_JOINTS + N_FINGERS + 1
_FIXTURE = Path(__file__).resolve().parent / "fixtures" / "grasping_omega.json"


def known_good_omega(object_name: str = "box") -> np.ndarray:
    """``(15,)`` a grade-+1 posture for ``object_name`` (``fixtures/grasping_omega.json``)."""
    obj = _check_object(object_name)
    with _FIXTURE.open() as fh:
        data = json.load(fh)
    if obj not in data:
        raise ConfigurationError(f"object_name: no known-good posture stored for {obj!r}")
    return np.asarray(data[obj]["omega"], dtype=np.float64)


def _final_info(result: GraspResult) -> dict[str, Any]:
    rating = expert_rating(result)
    return {
        "outcome": np.array(result.forces, dtype=np.float64, copy=True),
        "grade": grade(result),
        "expert_rating": rating,
        "true_reward": rating,
        "naive_reward": naive_reward(result.forces),
        "grasp": result,
    }


class _GraspBase(MujocoEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(
        self,
        object_name: str,
        render_mode: str | None,
        position_noise: float,
        yaw_noise: float,
        width: int,
        height: int,
    ) -> None:
        self._set_render_mode(render_mode)
        self.object_name = _check_object(object_name)
        self.position_noise = check_positive(position_noise, "position_noise", strict=False)
        self.yaw_noise = check_positive(yaw_noise, "yaw_noise", strict=False)
        self.sim = GraspSimulator(self.object_name)
        self.model, self.data = self.sim.model, self.sim.data
        self._renderer = OffscreenRenderer(self.model, width, height, camera="side")
        self._nstate = get_state(self.model, self.data).size

    def _draw_offset(self) -> np.ndarray:
        """Object start offset ``(dx, dy, dyaw)`` from ``np_random`` (zeros without noise)."""
        if self.position_noise == 0.0 and self.yaw_noise == 0.0:
            return np.zeros(3)
        u = self.np_random.uniform(-1.0, 1.0, 3)
        return u * np.array([self.position_noise, self.position_noise, self.yaw_noise])

    def set_physics_state(self, state: Any) -> None:
        """Show a physics state (for rendering); the current episode is marked ended."""
        set_state(self.model, self.data, as_vector(state, "state", length=self._nstate))
        self.sim.k = N_PHYSICS_STEPS


# --------------------------------------------------------------------------- episodic env
class GraspEnv(_GraspBase):
    """Grasping, episodic (the paper's view): one step = one grasp with posture ``omega``.

    Args:
        object_name: ``"box"`` or ``"pestle"``.
        render_mode: ``None`` or ``"rgb_array"`` (side view; after a step the final state
            of the grasp, before any step the start pose).
        position_noise: half-width (m) of a uniform random shift of the object's start
            position in x and y, drawn from ``np_random`` at every grasp (default 0: the
            start is deterministic).
        yaw_noise: half-width (rad) of a uniform random yaw of the object (default 0).
        width, height: frame size for ``rgb_array`` (at most 1024).

    Action ``(15,)`` float64 in ``[-1, 1]`` (clipped): the normalised grasp posture, see
    ``docs/grasping.md``. Observation: the constant ``[0.0]``. ``step`` returns the expert
    rating as reward, ``terminated=True`` and ``info`` with ``"outcome"`` (``(5,)`` N),
    ``"grade"``, ``"expert_rating"`` (= ``"true_reward"``), ``"naive_reward"`` and
    ``"grasp"`` (:class:`GraspResult`).
    """

    def __init__(
        self,
        object_name: str = "box",
        render_mode: str | None = None,
        *,
        position_noise: float = 0.0,
        yaw_noise: float = 0.0,
        width: int = 480,
        height: int = 480,
    ) -> None:
        super().__init__(object_name, render_mode, position_noise, yaw_noise, width, height)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(N_JOINTS,), dtype=np.float64)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Seed ``np_random`` and show the start pose; returns ``([0.0], {})``."""
        super().reset(seed=seed)
        self.sim.reset()
        return np.zeros(1), {}

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """One whole grasp with posture ``action`` (see the class doc).

        Raises:
            ShapeError / ValueRangeError: ``action`` not 15 finite numbers.
        """
        omega = as_vector(action, "action", length=N_JOINTS)
        result = self.sim.run(omega, self._draw_offset())
        info = _final_info(result)
        return np.zeros(1), info["expert_rating"], True, False, info

    def rollout_batch(self, omegas: Any) -> dict[str, Any]:
        """Run B grasps one after the other.

        Args:
            omegas: ``(B, 15)`` postures (a ``(15,)`` vector is read as B = 1).

        Returns:
            ``{"outcomes": (B, 5) N, "rewards": (B,) expert ratings, "grades": (B,) int,
            "naive_rewards": (B,), "results": list of B GraspResult}``.
        """
        w = as_matrix(omegas, "omegas", dim=N_JOINTS)
        results = [self.sim.run(row, self._draw_offset()) for row in w]
        return {
            "outcomes": np.stack([r.forces for r in results]),
            "rewards": np.array([expert_rating(r) for r in results]),
            "grades": np.array([grade(r) for r in results], dtype=np.int64),
            "naive_rewards": np.array([naive_reward(r.forces) for r in results]),
            "results": results,
        }


class GraspBoxEnv(GraspEnv):
    """:class:`GraspEnv` on the box (``arl/GraspBox-v0``)."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__("box", render_mode, **kwargs)


class GraspPestleEnv(GraspEnv):
    """:class:`GraspEnv` on the pestle (``arl/GraspPestle-v0``)."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__("pestle", render_mode, **kwargs)


# --------------------------------------------------------------------------- step env
class GraspStepEnv(_GraspBase):
    """Grasping, step-based: normalised finger targets every ``CONTROL_DT`` = 40 ms.

    The arm script (close, lift, shake, settle) runs as in :class:`GraspEnv`; the agent
    commands the 15 finger targets at each of the ``N_CONTROL_STEPS`` = 44 steps. A
    constant action reproduces the episodic grasp exactly.

    Args: as :class:`GraspEnv`.

    Observation ``(36,)`` float64: ``[finger joint angles (15, rad), their velocities
    (15, rad/s), fingertip force magnitudes of the last physics step (5, N), t / T]``.
    Action ``(15,)`` float32 in ``[-1, 1]`` (clipped). Reward 0 except at the last step,
    which returns the expert rating with ``terminated=True`` and the same ``info`` as
    :class:`GraspEnv`.
    """

    def __init__(
        self,
        object_name: str = "box",
        render_mode: str | None = None,
        *,
        position_noise: float = 0.0,
        yaw_noise: float = 0.0,
        width: int = 480,
        height: int = 480,
    ) -> None:
        super().__init__(object_name, render_mode, position_noise, yaw_noise, width, height)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(N_JOINTS,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(_OBS_DIM,), dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Seed ``np_random``; the start pose (object offset drawn when noise is set)."""
        super().reset(seed=seed)
        self.sim.reset(self._draw_offset())
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """One control step with finger targets ``action``.

        Raises:
            ShapeError / ValueRangeError: ``action`` not 15 finite numbers.
            gymnasium.error.ResetNeeded: stepping after the last step of an episode.
        """
        a = as_vector(action, "action", length=N_JOINTS)
        if self.sim.done:
            raise ResetNeeded("step: the grasp has ended (44 steps); call reset() first")
        self.sim.advance(a)
        obs = self._obs()
        if not self.sim.done:
            return obs, 0.0, False, False, {}
        info = _final_info(self.sim.result())
        return obs, info["expert_rating"], True, False, info

    def _obs(self) -> np.ndarray:
        return np.concatenate(
            [
                self.sim.joint_positions(),
                self.sim.joint_velocities(),
                self.sim.tip_force_magnitudes(),
                [self.sim.k / N_PHYSICS_STEPS],
            ]
        )


class GraspBoxStepEnv(GraspStepEnv):
    """:class:`GraspStepEnv` on the box (``arl/GraspBoxStep-v0``)."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__("box", render_mode, **kwargs)


class GraspPestleStepEnv(GraspStepEnv):
    """:class:`GraspStepEnv` on the pestle (``arl/GraspPestleStep-v0``)."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__("pestle", render_mode, **kwargs)
