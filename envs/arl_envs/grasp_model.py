"""The grasping tasks' world: hand and object constants, the MJCF, the scripted arm.

Part of :mod:`arl_envs.grasping` (which re-exports every public name); the hand model
and the reasons behind its numbers are in ``docs/grasping.md``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from arl_wrappers.errors import ConfigurationError, ShapeError

__all__ = [
    "ARM_KP",
    "ARM_KV",
    "BOX_MASS",
    "BOX_SIZE",
    "CONTROL_DT",
    "EPISODE_DURATION",
    "FINGER_KP",
    "FINGER_KV",
    "FINGER_NAMES",
    "FINGER_RADIUS",
    "FINGER_TIMECONST",
    "FINGER_TORQUE",
    "FINGER_X",
    "HAND_FRICTION",
    "JOINT_NAMES",
    "JOINT_RANGES",
    "LIFT_HEIGHT",
    "LINK_LENGTHS",
    "LINK_MASSES",
    "MEASURE_DURATION",
    "N_CONTROL_STEPS",
    "N_FINGERS",
    "N_JOINTS",
    "N_PHYSICS_STEPS",
    "N_SUBSTEPS",
    "OBJECTS",
    "OBJECT_FRICTION",
    "PALM_SIZE",
    "PESTLE_DENSITY",
    "PESTLE_LENGTH",
    "PESTLE_RADII",
    "PHASES",
    "PHYSICS_TIMESTEP",
    "PREGRASP_GAP",
    "SHAKE_AMPLITUDE",
    "SHAKE_FREQUENCY",
    "THUMB_KP",
    "THUMB_KV",
    "THUMB_TORQUE",
    "arm_trajectory",
    "model_xml",
    "omega_to_joint_targets",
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
SHAKE_FREQUENCY = 3.0  # Hz
#: shake amplitudes: x (m), y (m), roll (rad), pitch (rad)
SHAKE_AMPLITUDE: tuple[float, float, float, float] = (0.01, 0.01, 0.15, 0.15)
_SHAKE_PHASES: tuple[float, float, float, float] = (0.0, 1.3, 2.1, 0.7)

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
