"""Grasping a box and a pestle with a five-finger hand (Daniel et al. section 6.3).

The paper's robot was the DLR five-finger hand (15 joints) on a KUKA arm, grasping
"blind" (no object model, no vision): the policy sets the 15 finger-joint grasp
posture ``omega``, the outcome is the five fingertip force magnitudes, and grasps are
graded by the scheme of the paper's Fig. 3. This module simulates that in MuJoCo.

Hand model (our own, not gymnasium-robotics' Shadow hand)
---------------------------------------------------------
A DLR/HIT-hand-like five-finger hand built from primitives, generated as MJCF by
:func:`model_xml` (no asset files). Why our own model: it has exactly the paper's 15
actuated joints (3 per finger, distal joint coupled 1:1 to the middle one, as in the
DLR/HIT hand), while the Shadow hand has 20 actuators of a different kinematic layout;
it needs no extra dependency (gymnasium-robotics 1.4.2 breaks with mujoco >= 3.17);
and with capsule fingers, one box palm and a coarse timestep a whole grasp costs about
18 ms (box) / 25 ms (pestle) of CPU time on one core (REPS runs many).

- Palm: a box ``PALM_SIZE = (9, 7, 2.4)`` cm (x, y, z), palm down (-z), hanging on a
  floating "arm" of three slide joints (x, y, z) and two hinges (roll about x, pitch
  about y) with stiff position servos (``ARM_KP`` = 1e4 N/m, 1000 N m/rad, ``ARM_KV``);
  gravity is compensated on every hand body (``gravcomp``), as a real arm controller
  would. Hand mass 0.9 kg.
- Fingers (``FINGER_NAMES``, outcome order): the ``thumb`` at the middle of the palm's
  back edge (-y), pointing -y; ``index``, ``middle``, ``ring``, ``little`` side by side
  (``FINGER_X``, 2.1 cm apart) on the front edge (+y), pointing +y. The thumb opposes
  the four fingers across the palm. Each finger: capsules of radius ``FINGER_RADIUS``
  = 0.9 cm and lengths ``LINK_LENGTHS = (5, 3.2, 2.5)`` cm (proximal, middle, distal =
  the fingertip), masses ``LINK_MASSES``; joints ``abduction`` (about the palm normal),
  ``proximal`` (flexion, MCP), ``middle`` (flexion, PIP; the distal DIP joint follows
  it 1:1 through an equality constraint). Flexion curls the finger down (towards the
  object). Joint ranges ``JOINT_RANGES`` (rad): abduction +-0.35 (thumb +-0.5),
  proximal [-0.2, 1.8], middle (and distal) [0, 2.0].
- Finger servos: MuJoCo ``position`` actuators ``tau = kp (q_f - q) - kv dq/dt`` with
  ``FINGER_KP`` = 1.5 N m/rad (thumb ``THUMB_KP`` = 3), ``FINGER_KV`` = 0.1 N m s/rad
  (thumb ``THUMB_KV`` = 0.2), torque limited to ``FINGER_TORQUE`` = 0.5 N m (thumb
  ``THUMB_TORQUE`` = 1 N m); the target ``q_f`` is the commanded target low-pass
  filtered with time constant ``FINGER_TIMECONST`` = 60 ms (the hand closes smoothly even
  when the command jumps). Grip force comes from the posture error: a target posture
  "inside" the object squeezes it.
- Contacts: condim 3 (pyramidal cones), fingers and palm friction ``HAND_FRICTION`` = 1
  (rubber), objects and table ``OBJECT_FRICTION`` = 0.5; the hand collides with the
  object and the table, the middle and distal links also with the palm, the fingers
  not with each other. Physics step ``PHYSICS_TIMESTEP = 4`` ms, ``implicitfast``.

Objects (``OBJECTS``), resting on the table under the palm centre
-----------------------------------------------------------------
- ``"box"``: 7.5 x 5.5 x 2 cm (long side along x, across the fingers), 350 g (the
  paper's cardboard box with two metal bars; uniform density here).
- ``"pestle"``: a frustum 18 cm long with radii 1.5 cm and 2.25 cm at its ends (a convex
  mesh, 24 facets around), lying on its side along x (thin end at -x), tilted by
  atan(0.75 / 18) = 2.4 deg so that it rests on its lowest line; wood of
  ``PESTLE_DENSITY`` = 750 kg/m^3 (the paper gives no mass), 149 g. Its axis midpoint
  is under the palm centre, so its centre of mass is 1.2 cm off towards the thick end.

The hand starts open (flexion joints at their lower limit, abduction 0) with its palm
``PREGRASP_GAP`` = 3 cm above the object's top, centred over it, for both objects: the
outcome features (fingertip forces of the same hand, measured the same way) mean the
same on both objects, so a reward model learned on the box applies to the pestle (the
paper's transfer experiment, section 6.3.2).

One grasp (``EPISODE_DURATION`` = 1.76 s, ``N_PHYSICS_STEPS`` = 440 physics steps)
-----------------------------------------------------------------------------------
1. close, ``[0, 0.48)`` s: the fingers are driven to the target posture;
2. lift, ``[0.48, 0.88)`` s: the arm raises the hand by ``LIFT_HEIGHT`` = 8 cm
   (smooth-step profile), then holds still until 0.96 s;
3. perturb, ``[0.96, 1.56)`` s: a shake of ``SHAKE_FREQUENCY`` = 3 Hz under a
   sin^2 envelope, ``SHAKE_AMPLITUDE`` = 1 cm in x and y and 0.15 rad (8.6 deg) of roll
   and pitch (peak lateral acceleration about 0.36 g);
4. settle, ``[1.56, 1.76)`` s: the hand holds still; the fingertip forces are averaged
   over the last ``MEASURE_DURATION`` = 0.12 s.

Outcome, grade, ratings
-----------------------
- Outcome ``phi`` = ``info["outcome"]``: ``(5,)`` float64, newtons, the magnitude of
  the total contact force between each fingertip (distal link) and the object,
  averaged over the measuring window, in ``FINGER_NAMES`` order (thumb first). A
  dropped object gives zeros; contacts of the proximal/middle links, the palm and the
  table are not counted.
- Grade (:func:`grade`, the paper's Fig. 3): ``-1`` failed (the object is not lifted by
  at least ``HELD_HEIGHT`` = 4 cm at the end of the lift and hold, 0.96 s, or no
  longer at the end);
  ``0`` stable but the object's orientation changed by more than
  ``ORIENTATION_TOLERANCE`` = 15 deg; ``+1`` stable and orientation kept. Orientation
  change (:func:`orientation_change`): the rotation angle between the start and end
  orientation for the box; for the pestle, a near body of revolution, the angle between
  the start and end direction of its long axis (a roll about its own axis is not
  visible).
- Expert rating (:func:`expert_rating`, the programmed stand-in for the paper's human
  ratings on +-1000): a function of the grade and of what a person watching sees but
  the outcome does not show directly -- how much the object tilted and slipped in the
  hand, how high it got and how long it stayed up, how many fingertips touched it after
  closing. Grade bands are disjoint: ``-1`` in ``[-1000, -400]``, ``0`` in
  ``[-300, 300]``, ``+1`` in ``[500, 1000]``.
- Naive reward (:func:`naive_reward`, the paper's hand-coded comparison): reach a total
  fingertip force of ``NAIVE_TARGET_FORCE`` = 40 N. As in the paper it does not see
  orientation: under the initial exploration its mean over grade-0 box grasps (112) is
  close to that over grade-+1 ones (330).

The hidden quantities are returned in a :class:`GraspResult` (``info["grasp"]``).

Envs
----
- :class:`GraspEnv` (``arl/GraspBox-v0``, ``arl/GraspPestle-v0``), episodic as in the
  paper: action ``omega`` = ``Box(-1, 1, (15,), float64)``, the joint-range-normalised
  target posture (joint-major per finger: thumb abduction, proximal, middle; index
  ...; ``-1`` = the joint's lower limit, ``+1`` its upper limit; values outside are
  clipped); observation the constant context ``[0.0]`` (blind grasping: no object
  information); ``step(omega)`` = one whole grasp, reward = the expert rating (the
  "vanilla REPS" signal), ``terminated=True``.
- :class:`GraspStepEnv` (``arl/GraspBoxStep-v0``, ``arl/GraspPestleStep-v0``), the
  step-based view for SB3 / TorchRL agents: the same scripted grasp, but the agent sets
  the normalised finger targets every ``CONTROL_DT`` = 40 ms (``N_CONTROL_STEPS`` = 44
  steps) and sees the finger joints and fingertip forces (a tactile, still blind,
  observation). Holding one action for the whole episode is exactly the episodic grasp.

Random postures mostly fail: of 100 uniform ``omega ~ U[-1, 1]^15`` 98 % (box) / 97 %
(pestle) are graded -1, 0 % / 1 % +1. Recommended initial exploration for REPS:
``omega ~ N(INITIAL_MEAN, EXPLORATION_SIGMA^2 I)`` with a half-closed preshape
``INITIAL_MEAN`` = (0, 0.5, 0.7) per finger and ``EXPLORATION_SIGMA`` = 0.3; under it
(100 grasps) the grades -1/0/+1 are 68/25/7 % (box) and 42/22/36 % (pestle), and REPS
on the expert rating (30 grasps x 20 iterations) reaches grade +1 for every sample
(``fixtures/make_grasping_omega.py``). Numbers pinned in ``tests/test_grasping.py``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, SupportsFloat

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from arl_envs._mujoco import MujocoEnv, OffscreenRenderer, get_state, set_state
from arl_wrappers._validation import as_matrix, as_vector, check_positive
from arl_wrappers.errors import ConfigurationError, ShapeError

__all__ = [
    "ARM_KP",
    "ARM_KV",
    "BOX_MASS",
    "BOX_SIZE",
    "CONTROL_DT",
    "EPISODE_DURATION",
    "EXPLORATION_SIGMA",
    "FINGER_KP",
    "FINGER_KV",
    "FINGER_NAMES",
    "FINGER_RADIUS",
    "FINGER_TIMECONST",
    "FINGER_TORQUE",
    "FINGER_X",
    "HAND_FRICTION",
    "HELD_HEIGHT",
    "INITIAL_MEAN",
    "JOINT_NAMES",
    "JOINT_RANGES",
    "LIFT_HEIGHT",
    "LINK_LENGTHS",
    "LINK_MASSES",
    "MEASURE_DURATION",
    "NAIVE_TARGET_FORCE",
    "N_CONTROL_STEPS",
    "N_FINGERS",
    "N_JOINTS",
    "N_PHYSICS_STEPS",
    "N_SUBSTEPS",
    "OBJECTS",
    "OBJECT_FRICTION",
    "ORIENTATION_TOLERANCE",
    "PALM_SIZE",
    "PESTLE_DENSITY",
    "PESTLE_LENGTH",
    "PESTLE_RADII",
    "PHASES",
    "PHYSICS_TIMESTEP",
    "PREGRASP_GAP",
    "SHAKE_AMPLITUDE",
    "SHAKE_FREQUENCY",
    "SLIP_SCALE",
    "THUMB_KP",
    "THUMB_KV",
    "THUMB_TORQUE",
    "GraspBoxEnv",
    "GraspBoxStepEnv",
    "GraspEnv",
    "GraspPestleEnv",
    "GraspPestleStepEnv",
    "GraspResult",
    "GraspSimulator",
    "GraspStepEnv",
    "arm_trajectory",
    "expert_rating",
    "grade",
    "known_good_omega",
    "model_xml",
    "naive_reward",
    "omega_to_joint_targets",
    "orientation_change",
]

# --------------------------------------------------------------------------- constants
OBJECTS: tuple[str, ...] = ("box", "pestle")
BOX_SIZE: tuple[float, float, float] = (0.075, 0.055, 0.02)  # m (x, y, z)
BOX_MASS = 0.35  # kg
PESTLE_LENGTH = 0.18  # m
PESTLE_RADII: tuple[float, float] = (0.015, 0.0225)  # m (thin end, thick end)
PESTLE_DENSITY = 750.0  # kg / m^3 (wood; an assumption: the paper gives no mass)
_PESTLE_FACETS = 24

FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
_JOINT_KINDS: tuple[str, ...] = ("abduction", "proximal", "middle")
JOINT_NAMES: tuple[str, ...] = tuple(f"{f}_{j}" for f in FINGER_NAMES for j in _JOINT_KINDS)
N_FINGERS = len(FINGER_NAMES)
N_JOINTS = len(JOINT_NAMES)  # 15
#: joint ranges (rad) per joint kind; the thumb abducts further
JOINT_RANGES: dict[str, tuple[float, float]] = {
    "abduction": (-0.35, 0.35),
    "thumb_abduction": (-0.5, 0.5),
    "proximal": (-0.2, 1.8),
    "middle": (0.0, 2.0),
}
PALM_SIZE: tuple[float, float, float] = (0.09, 0.07, 0.024)  # m (full sizes)
FINGER_X: tuple[float, ...] = (-0.0315, -0.0105, 0.0105, 0.0315)  # index .. little
LINK_LENGTHS: tuple[float, float, float] = (0.05, 0.032, 0.025)  # m
LINK_MASSES: tuple[float, float, float] = (0.03, 0.02, 0.015)  # kg
FINGER_RADIUS = 0.009  # m
FINGER_KP = 1.5  # N m / rad
FINGER_KV = 0.1  # N m s / rad
THUMB_KP = 3.0  # N m / rad
THUMB_KV = 0.2  # N m s / rad
FINGER_TORQUE = 0.5  # N m, actuator torque limit per finger joint
THUMB_TORQUE = 1.0  # N m
FINGER_TIMECONST = 0.06  # s
FINGER_ARMATURE = 0.001  # kg m^2
HAND_FRICTION = 1.0
OBJECT_FRICTION = 0.5
ARM_KP: tuple[float, float] = (1.0e4, 1000.0)  # N/m (slides), N m/rad (hinges)
ARM_KV: tuple[float, float] = (300.0, 15.0)  # N s/m, N m s/rad

PREGRASP_GAP = 0.03  # m, palm underside above the object's top
LIFT_HEIGHT = 0.08  # m
HELD_HEIGHT = 0.04  # m, minimal rise of the object's centre of mass to count as held
SHAKE_FREQUENCY = 3.0  # Hz
#: shake amplitudes: x (m), y (m), roll (rad), pitch (rad)
SHAKE_AMPLITUDE: tuple[float, float, float, float] = (0.01, 0.01, 0.15, 0.15)
_SHAKE_PHASES: tuple[float, float, float, float] = (0.0, 1.3, 2.1, 0.7)
ORIENTATION_TOLERANCE = math.radians(15.0)  # rad
SLIP_SCALE = 0.01  # m, slip at which the expert's slip penalty saturates
NAIVE_TARGET_FORCE = 40.0  # N, total fingertip force the naive reward aims at

PHYSICS_TIMESTEP = 0.004  # s
N_SUBSTEPS = 10
CONTROL_DT = PHYSICS_TIMESTEP * N_SUBSTEPS  # 0.04 s
#: phase boundaries in control steps: close, lift, hold, shake, settle
PHASES: dict[str, tuple[int, int]] = {
    "close": (0, 12),
    "lift": (12, 22),
    "hold": (22, 24),
    "shake": (24, 39),
    "settle": (39, 44),
}
N_CONTROL_STEPS = 44
N_PHYSICS_STEPS = N_CONTROL_STEPS * N_SUBSTEPS  # 440
EPISODE_DURATION = N_CONTROL_STEPS * CONTROL_DT  # 1.76 s
_N_MEASURE = 30  # physics steps
MEASURE_DURATION = _N_MEASURE * PHYSICS_TIMESTEP  # 0.12 s
#: recommended initial search distribution: N(INITIAL_MEAN, EXPLORATION_SIGMA^2 I), a
#: half-closed preshape (abduction 0, proximal 0.5, middle 0.7 for every finger)
INITIAL_MEAN: tuple[float, ...] = (0.0, 0.5, 0.7) * N_FINGERS
EXPLORATION_SIGMA = 0.3

_OBS_DIM = 2 * N_JOINTS + N_FINGERS + 1
_FIXTURE = Path(__file__).resolve().parent / "fixtures" / "grasping_omega.json"
_RATING_BANDS = {-1: (-1000.0, -400.0), 0: (-300.0, 300.0), 1: (500.0, 1000.0)}


def _check_object(name: Any) -> str:
    if name not in OBJECTS:
        raise ConfigurationError(f"object_name: expected one of {OBJECTS}, got {name!r}")
    return str(name)


def _joint_range(name: str) -> tuple[float, float]:
    finger, kind = name.split("_", 1)
    if finger == "thumb" and kind == "abduction":
        return JOINT_RANGES["thumb_abduction"]
    return JOINT_RANGES[kind]


_LOWER = np.array([_joint_range(n)[0] for n in JOINT_NAMES])
_UPPER = np.array([_joint_range(n)[1] for n in JOINT_NAMES])
#: open start posture (rad): abduction 0, flexion joints at their lower limit
_OPEN = np.where([n.endswith("abduction") for n in JOINT_NAMES], 0.0, _LOWER)


# --------------------------------------------------------------------------- functions
def omega_to_joint_targets(omega: Any) -> np.ndarray:
    """Map normalised postures to joint targets: ``lo + (clip(omega) + 1) / 2 (hi - lo)``.

    Args:
        omega: ``(15,)`` or ``(N, 15)`` normalised posture(s); clipped to ``[-1, 1]``.

    Returns:
        Joint targets (rad) of the same shape, in :data:`JOINT_NAMES` order.
    """
    w = np.asarray(omega, dtype=np.float64)
    if w.ndim not in (1, 2) or w.shape[-1] != N_JOINTS:
        raise ShapeError(f"omega: expected shape (15,) or (N, 15), got {w.shape}")
    u = (np.clip(w, -1.0, 1.0) + 1.0) / 2.0
    return _LOWER + u * (_UPPER - _LOWER)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def arm_trajectory() -> np.ndarray:
    """The scripted arm targets of one grasp, one row per physics step.

    Returns:
        ``(N_PHYSICS_STEPS, 5)``: x, y, z (m) offsets of the hand from its start and roll,
        pitch (rad), the target applied during physics step ``k`` (time ``k dt``).
    """
    t = np.arange(N_PHYSICS_STEPS) * PHYSICS_TIMESTEP
    t_lift0, t_lift1 = (CONTROL_DT * PHASES["lift"][i] for i in (0, 1))
    t_sh0, t_sh1 = (CONTROL_DT * PHASES["shake"][i] for i in (0, 1))
    out = np.zeros((N_PHYSICS_STEPS, 5))
    out[:, 2] = LIFT_HEIGHT * _smoothstep((t - t_lift0) / (t_lift1 - t_lift0))
    u = np.clip((t - t_sh0) / (t_sh1 - t_sh0), 0.0, 1.0)
    envelope = np.sin(np.pi * u) ** 2
    phase = 2.0 * np.pi * SHAKE_FREQUENCY * np.maximum(t - t_sh0, 0.0)
    for i, (amp, ph) in enumerate(zip(SHAKE_AMPLITUDE, _SHAKE_PHASES, strict=True)):
        d = amp * envelope * np.sin(phase + ph)
        if i < 2:
            out[:, i] = d
        else:
            out[:, i + 1] = d
    return out


def _pestle_vertices() -> tuple[np.ndarray, np.ndarray]:
    """Frustum vertices ``(2 F, 3)`` resting on z = 0, and its unit long axis ``(3,)``."""
    r1, r2 = PESTLE_RADII
    half = PESTLE_LENGTH / 2.0
    ang = 2.0 * np.pi * np.arange(_PESTLE_FACETS) / _PESTLE_FACETS
    rings = [
        np.stack([np.full_like(ang, x), r * np.cos(ang), r * np.sin(ang)], axis=1)
        for x, r in ((-half, r1), (half, r2))
    ]
    v = np.concatenate(rings)
    # tilt about y so that the lowest line of the frustum is horizontal
    a = -math.atan2(r2 - r1, PESTLE_LENGTH)
    rot = np.array(
        [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]]
    )
    v = v @ rot.T
    v[:, 2] -= v[:, 2].min()
    axis = rot @ np.array([1.0, 0.0, 0.0])
    return v, axis


def _object_height(object_name: str) -> float:
    if object_name == "box":
        return BOX_SIZE[2]
    return float(_pestle_vertices()[0][:, 2].max())


def _look_at(pos: tuple[float, float, float], target: tuple[float, float, float]) -> str:
    f = np.subtract(target, pos)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def _finger_xml(name: str, base: tuple[float, float, float], sign: int) -> str:
    """A finger pointing ``sign * y`` from ``base`` (palm frame); flexion curls it down."""
    axis = f"{-sign} 0 0"
    lab = "thumb_abduction" if name == "thumb" else "abduction"
    lo_a, hi_a = JOINT_RANGES[lab]
    lo_p, hi_p = JOINT_RANGES["proximal"]
    lo_m, hi_m = JOINT_RANGES["middle"]
    lengths, masses = LINK_LENGTHS, LINK_MASSES

    def seg(i: int) -> str:
        return f"0 0 0 0 {sign * lengths[i]!r} 0"

    return f"""
      <body name="{name}_base" pos="{base[0]!r} {base[1]!r} {base[2]!r}" gravcomp="1">
        <joint name="{name}_abduction" axis="0 0 1" range="{lo_a!r} {hi_a!r}"/>
        <geom name="{name}_knuckle" type="sphere" size="{FINGER_RADIUS!r}" mass="0.01"
              contype="0" conaffinity="0"/>
        <body name="{name}_proximal" gravcomp="1">
          <joint name="{name}_proximal" axis="{axis}" range="{lo_p!r} {hi_p!r}"/>
          <geom name="{name}_proximal" fromto="{seg(0)}" mass="{masses[0]!r}"/>
          <body name="{name}_middle" pos="0 {sign * lengths[0]!r} 0" gravcomp="1">
            <joint name="{name}_middle" axis="{axis}" range="{lo_m!r} {hi_m!r}"/>
            <geom name="{name}_middle" fromto="{seg(1)}" mass="{masses[1]!r}"/>
            <body name="{name}_tip" pos="0 {sign * lengths[1]!r} 0" gravcomp="1">
              <joint name="{name}_distal" axis="{axis}" range="{lo_m!r} {hi_m!r}"/>
              <geom name="{name}_tip" fromto="{seg(2)}" mass="{masses[2]!r}" material="tip"/>
            </body>
          </body>
        </body>
      </body>"""


def model_xml(object_name: str = "box") -> str:
    """The MJCF of the hand, the table and one object (constants of this module).

    Args:
        object_name: ``"box"`` or ``"pestle"``.

    Returns:
        The model as an XML string (compile with ``mujoco.MjModel.from_xml_string``).
    """
    obj = _check_object(object_name)
    px, py, pz = (s / 2.0 for s in PALM_SIZE)
    palm_z = _object_height(obj) + PREGRASP_GAP + pz
    base_z = -pz / 3.0
    fingers = _finger_xml("thumb", (0.0, -py, base_z), -1)
    for name, x in zip(FINGER_NAMES[1:], FINGER_X, strict=True):
        fingers += _finger_xml(name, (x, py, base_z), 1)
    mesh = ""
    if obj == "box":
        bx, by, bz = (s / 2.0 for s in BOX_SIZE)
        geom = (
            f'<geom name="object" type="box" size="{bx!r} {by!r} {bz!r}" mass="{BOX_MASS!r}" '
            f'material="cardboard"/>'
        )
        body_z = bz
    else:
        verts, _ = _pestle_vertices()
        vtxt = " ".join(f"{v:.7f}" for v in verts.ravel())
        mesh = f'<mesh name="pestle" vertex="{vtxt}"/>'
        geom = (
            f'<geom name="object" type="mesh" mesh="pestle" density="{PESTLE_DENSITY!r}" '
            f'material="wood"/>'
        )
        body_z = 0.0
    acts = []
    for f in FINGER_NAMES:
        kp, kv, fmax = (
            (THUMB_KP, THUMB_KV, THUMB_TORQUE)
            if f == "thumb"
            else (FINGER_KP, FINGER_KV, FINGER_TORQUE)
        )
        for k in _JOINT_KINDS:
            lo, hi = _joint_range(f"{f}_{k}")
            acts.append(
                f'<position name="{f}_{k}" joint="{f}_{k}" kp="{kp!r}" kv="{kv!r}" '
                f'timeconst="{FINGER_TIMECONST!r}" ctrlrange="{lo!r} {hi!r}" '
                f'forcerange="{-fmax!r} {fmax!r}"/>'
            )
    eqs = "".join(
        f'<joint joint1="{f}_distal" joint2="{f}_middle" polycoef="0 1 0 0 0"/>'
        for f in FINGER_NAMES
    )
    excludes = "".join(f'<exclude body1="palm" body2="{f}_proximal"/>' for f in FINGER_NAMES)
    (kps, kph), (kvs, kvh) = ARM_KP, ARM_KV
    arm_acts = "".join(
        f'<position name="arm_{j}" joint="arm_{j}" kp="{kp!r}" kv="{kv!r}" ctrlrange="-1 1"/>'
        for j, kp, kv in (
            ("x", kps, kvs),
            ("y", kps, kvs),
            ("z", kps, kvs),
            ("roll", kph, kvh),
            ("pitch", kph, kvh),
        )
    )
    obj_contact = f'contype="1" conaffinity="7" friction="{OBJECT_FRICTION!r} 0.005 0.0001"'
    cam = _look_at((0.36, -0.3, 0.22), (0.0, 0.0, 0.07))
    return f"""<mujoco model="arl_grasp_{obj}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_TIMESTEP!r}" integrator="implicitfast"/>
  <visual><global offwidth="1024" offheight="1024"/><quality shadowsize="2048"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".45 .47 .5" rgb2=".38 .4 .43"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
    <material name="hand" rgba=".32 .33 .37 1"/>
    <material name="tip" rgba=".8 .25 .2 1"/>
    <material name="cardboard" rgba=".78 .66 .42 1"/>
    <material name="wood" rgba=".72 .5 .3 1"/>
    {mesh}
  </asset>
  <default>
    <geom type="capsule" size="{FINGER_RADIUS!r}" contype="2" conaffinity="5" condim="3"
          friction="{HAND_FRICTION!r} 0.005 0.0001" material="hand"/>
    <joint damping="0.01" armature="{FINGER_ARMATURE!r}"/>
  </default>
  <worldbody>
    <light pos="0.2 -0.3 0.8" dir="-0.2 0.3 -0.8" directional="true" castshadow="true"/>
    <light pos="0 0 1" dir="0 0 -1" directional="true" castshadow="false" diffuse=".3 .3 .3"/>
    <camera name="side" pos="0.36 -0.3 0.22" xyaxes="{cam}" fovy="40"/>
    <geom name="table" type="plane" size="0.4 0.4 0.01" contype="1" conaffinity="7"
          friction="{OBJECT_FRICTION!r} 0.005 0.0001" material="grid"/>
    <body name="object" pos="0 0 {body_z!r}">
      <freejoint name="object"/>
      {geom.replace("<geom ", f"<geom {obj_contact} ", 1)}
    </body>
    <body name="arm" pos="0 0 {palm_z!r}" gravcomp="1">
      <joint name="arm_x" type="slide" axis="1 0 0" armature="1" damping="0"/>
      <joint name="arm_y" type="slide" axis="0 1 0" armature="1" damping="0"/>
      <joint name="arm_z" type="slide" axis="0 0 1" armature="1" damping="0"/>
      <geom name="wrist" type="cylinder" size="0.02 0.03" pos="0 0 {pz + 0.03!r}" mass="0.1"
            contype="0" conaffinity="0"/>
      <body name="wrist" gravcomp="1">
        <joint name="arm_roll" type="hinge" axis="1 0 0" armature="0.05" damping="0"/>
        <joint name="arm_pitch" type="hinge" axis="0 1 0" armature="0.05" damping="0"/>
        <body name="palm" gravcomp="1">
          <geom name="palm" type="box" size="{px!r} {py!r} {pz!r}" mass="0.4" contype="4"
                conaffinity="3"/>{fingers}
        </body>
      </body>
    </body>
  </worldbody>
  <contact>{excludes}</contact>
  <equality>{eqs}</equality>
  <actuator>{arm_acts}{"".join(acts)}</actuator>
</mujoco>
"""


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


def known_good_omega(object_name: str = "box") -> np.ndarray:
    """``(15,)`` a grade-+1 posture for ``object_name`` (``fixtures/grasping_omega.json``)."""
    obj = _check_object(object_name)
    with _FIXTURE.open() as fh:
        data = json.load(fh)
    if obj not in data:
        raise ConfigurationError(f"object_name: no known-good posture stored for {obj!r}")
    return np.asarray(data[obj]["omega"], dtype=np.float64)


# --------------------------------------------------------------------------- simulator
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
    the module doc. Observation: the constant ``[0.0]``. ``step`` returns the expert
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
