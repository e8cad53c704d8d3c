"""Grading a grasp: the outcome record, the paper's Fig. 3 grade and the two rewards.

Part of :mod:`arl_envs.grasping`; the grading scheme and its calibration are explained
in ``docs/grasping.md``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from arl_envs.grasp_model import LIFT_HEIGHT, N_FINGERS, _check_object, _pestle_vertices
from arl_wrappers._validation import as_matrix, check_positive
from arl_wrappers.errors import ConfigurationError

__all__ = [
    "HELD_HEIGHT",
    "NAIVE_TARGET_FORCE",
    "ORIENTATION_TOLERANCE",
    "SLIP_SCALE",
    "GraspResult",
    "expert_rating",
    "grade",
    "naive_reward",
    "orientation_change",
]

HELD_HEIGHT = 0.04  # m, minimal rise of the object's centre of mass to count as held
ORIENTATION_TOLERANCE = math.radians(15.0)  # rad
SLIP_SCALE = 0.01  # m, slip at which the expert's slip penalty saturates
NAIVE_TARGET_FORCE = 40.0  # N, total fingertip force the naive reward aims at
_RATING_BANDS = {-1: (-1000.0, -400.0), 0: (-300.0, 300.0), 1: (500.0, 1000.0)}


def orientation_change(object_name: str, rot0: Any, rot1: Any) -> float:
    """How much an object's orientation changed, as a person would judge it (rad).

    Args:
        object_name: ``"box"`` (the full rotation angle between the two orientations) or
            ``"pestle"`` (the angle between the two directions of its long axis; a roll
            about its own axis is ignored).
        rot0, rot1: ``(3, 3)`` rotation matrices (body to world) before and after.

    Returns:
        The angle in ``[0, pi]`` rad.
    """
    obj = _check_object(object_name)
    r0 = np.asarray(rot0, dtype=np.float64).reshape(3, 3)
    r1 = np.asarray(rot1, dtype=np.float64).reshape(3, 3)
    if obj == "box":
        c = (np.trace(r1 @ r0.T) - 1.0) / 2.0
    else:
        axis = _pestle_vertices()[1]
        c = float(np.dot(r0 @ axis, r1 @ axis))
    return float(math.acos(min(1.0, max(-1.0, c))))


@dataclass(frozen=True, eq=False)
class GraspResult:
    """What happened in one grasp: the outcome and what the outcome does not show.

    Attributes:
        object_name: ``"box"`` or ``"pestle"``.
        forces: ``(5,)`` fingertip force magnitudes (N), the outcome (``FINGER_NAMES``
            order).
        lift_height: rise of the object's centre of mass (m) at the end of the lift
            (before the shake).
        final_height: its rise (m) at the end of the grasp.
        held_fraction: fraction of the shake and settle phases during which the rise
            was at least ``HELD_HEIGHT`` (in ``[0, 1]``).
        tilt: orientation change (rad, :func:`orientation_change`) from the start to the
            end of the grasp.
        slip: displacement of the centre of mass relative to the palm (m) from the end of
            the lift to the end of the grasp.
        touching: number of fingertips touching the object at the end of the closing
            phase (0-5).
    """

    object_name: str
    forces: np.ndarray
    lift_height: float
    final_height: float
    held_fraction: float
    tilt: float
    slip: float
    touching: int

    @property
    def lifted(self) -> bool:
        """Lifted at the end of the lift (rise >= ``HELD_HEIGHT``)."""
        return self.lift_height >= HELD_HEIGHT

    @property
    def held(self) -> bool:
        """Lifted and still held at the end (not dropped by the perturbation)."""
        return self.lifted and self.final_height >= HELD_HEIGHT

    def to_dict(self) -> dict[str, Any]:
        """Plain ``dict`` (forces as a list) for JSON."""
        d = asdict(self)
        d["forces"] = [float(v) for v in self.forces]
        return d

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GraspResult):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]


def _result_of(x: Any) -> GraspResult:
    """A :class:`GraspResult` from itself, an info dict or an Episode."""
    if isinstance(x, GraspResult):
        return x
    if isinstance(x, dict) and isinstance(x.get("grasp"), GraspResult):
        return x["grasp"]
    info = getattr(x, "info", None)
    if isinstance(info, dict) and isinstance(info.get("grasp"), GraspResult):
        return info["grasp"]
    traj = getattr(x, "trajectory", None)
    infos = getattr(traj, "infos", None)
    if infos and isinstance(infos[-1], dict) and isinstance(infos[-1].get("grasp"), GraspResult):
        return infos[-1]["grasp"]
    raise ConfigurationError(
        "result: expected a GraspResult, a step info with a 'grasp' entry, or an Episode "
        "whose info or last trajectory info has one (the outcome alone does not hold the "
        f"quantities the expert looks at), got {type(x).__name__}"
    )


def grade(result: Any) -> int:
    """The paper's Fig. 3 grade of a grasp: -1 failed, 0 stable but turned, +1 good.

    Args:
        result: a :class:`GraspResult`, a step info holding one (``info["grasp"]``), or
            an :class:`~arl_wrappers.Episode` whose ``info`` or last trajectory info does.

    Returns:
        ``-1`` if the object was not lifted or was dropped by the perturbation; ``0`` if
        held but its orientation changed by more than ``ORIENTATION_TOLERANCE``; ``+1``
        otherwise.
    """
    r = _result_of(result)
    if not r.held:
        return -1
    return 0 if r.tilt > ORIENTATION_TOLERANCE else 1


def _clip01(x: float) -> float:
    return min(1.0, max(0.0, float(x)))


def expert_rating(result: Any) -> float:
    """The programmed expert's rating of a grasp on the paper's +-1000 scale.

    Depends on the grade and on what the outcome (fingertip forces) does not show:

    - grade ``-1``: ``-1000 + 150 touching/5 + 250 min(1, lift_height/LIFT_HEIGHT)
      + 200 held_fraction`` (a grasp that touched, raised and held the object for a
      while is a nearer miss), in ``[-1000, -400]``;
    - grade ``0``: ``300 - 500 a - 100 s`` with ``a = (tilt - tol) / (pi/2 - tol)`` and
      ``s = slip / SLIP_SCALE`` (both clipped to [0, 1]), in ``[-300, 300]``;
    - grade ``+1``: ``1000 - 300 tilt / tol - 200 s``, in ``[500, 1000]``.

    Use it as the oracle's reward function, e.g. ``NoisyOracle(expert_rating,
    noise_std=20.0)`` on episodes that carry the :class:`GraspResult` (see
    :func:`grade` for what is accepted).

    Returns:
        The rating (float).
    """
    r = _result_of(result)
    g = grade(r)
    slip = _clip01(r.slip / SLIP_SCALE)
    if g < 0:
        value = (
            -1000.0
            + 150.0 * r.touching / N_FINGERS
            + 250.0 * _clip01(r.lift_height / LIFT_HEIGHT)
            + 200.0 * _clip01(r.held_fraction)
        )
    elif g == 0:
        tilt = _clip01((r.tilt - ORIENTATION_TOLERANCE) / (math.pi / 2 - ORIENTATION_TOLERANCE))
        value = 300.0 - 500.0 * tilt - 100.0 * slip
    else:
        value = 1000.0 - 300.0 * _clip01(r.tilt / ORIENTATION_TOLERANCE) - 200.0 * slip
    lo, hi = _RATING_BANDS[g]
    return float(min(hi, max(lo, value)))


def naive_reward(outcome: Any, target_total: float = NAIVE_TARGET_FORCE) -> Any:
    """The paper's naive hand-coded reward: reach a total fingertip force.

    ``1000 - 2000 |sum_i f_i - F*| / F*``, clipped to ``[-1000, 1000]``: 1000 at the
    target total ``F*``, -1000 with no force at all or with twice the target.

    Args:
        outcome: ``(5,)`` or ``(N, 5)`` fingertip force magnitudes (N), or an object with
            an ``outcome`` attribute (an :class:`arl_wrappers.Episode`).
        target_total: ``F*`` (N), > 0.

    Returns:
        A float for one outcome, else an ``(N,)`` float64 array.
    """
    o = getattr(outcome, "outcome", outcome)
    f = as_matrix(o, "outcome", dim=N_FINGERS)
    target = check_positive(target_total, "target_total")
    r = np.clip(1000.0 - 2000.0 * np.abs(f.sum(axis=1) - target) / target, -1000.0, 1000.0)
    return float(r[0]) if np.ndim(o) == 1 else r
