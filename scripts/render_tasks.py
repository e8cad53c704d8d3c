"""Render a good and a bad rollout of every paper task to GIF (or MP4) files.

Good: the known-good ω fixture of each task (found by REPS on the true reward, see
``envs/arl_envs/fixtures/``); bad: a draw from the task's initial exploration. Each
rollout runs through the task's step-based env with ``render_mode="rgb_array"`` (the
DMP's positions as per-step targets; for grasping, the posture held for the whole
episode). Headless: OSMesa is selected before MuJoCo is imported.

Run: ``python scripts/render_tasks.py [--out results/videos] [--fmt gif|mp4]``
(not committed: the files are a few MB).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402

from arl_wrappers.args import parse_args  # noqa: E402


@dataclass
class Args:
    """Render a good and a bad rollout of each task."""

    out: str = "results/videos"
    """output folder"""
    fmt: str = "gif"
    """gif or mp4"""
    every: int = 2
    """keep every n-th frame"""
    size: int = 240
    """frame width and height in pixels"""
    seed: int = 0
    """seed of the bad (random) parameter vector"""


def _dmp_frames(step_env, dmp, omega: np.ndarray, every: int) -> tuple[list[np.ndarray], float]:
    obs, _ = step_env.reset(seed=0)
    frames = [step_env.render()]
    total = 0.0
    positions, _, _ = dmp.rollout(omega[None, :])
    for k, target in enumerate(positions[0, 1:]):
        obs, r, terminated, truncated, _ = step_env.step(target.astype(np.float32))
        total += float(r)
        if k % every == 0 or terminated or truncated:
            frames.append(step_env.render())
        if terminated or truncated:
            break
    return frames, total


def _posture_frames(step_env, omega: np.ndarray, every: int) -> tuple[list[np.ndarray], float]:
    step_env.reset(seed=0)
    frames = [step_env.render()]
    total = 0.0
    for k in range(10_000):
        _, r, terminated, truncated, _ = step_env.step(omega.astype(np.float32))
        total += float(r)
        if k % every == 0 or terminated or truncated:
            frames.append(step_env.render())
        if terminated or truncated:
            break
    return frames, total


def tasks(size: int, rng: np.random.Generator):
    """(name, frames function, good ω, bad ω) per task."""
    from arl_envs import five_link, grasping, pendulum, via_points

    kw = {"render_mode": "rgb_array", "width": size, "height": size}
    fl = five_link.FiveLinkReachEnv(**kw)
    yield (
        "five_link",
        (fl, five_link.make_dmp()),
        five_link.known_good_omega(),
        rng.normal(0, 1.0, 100),
    )
    for n in (1, 2):
        env = via_points.ViaPointEnv(n_via_points=n, **kw)
        yield (
            f"via_point{n}",
            (env, via_points.make_dmp()),
            via_points.known_good_omega(n),
            rng.normal(0, 0.5, 20),
        )
    pend = pendulum.PendulumSwingUpEnv(**kw)
    yield (
        "pendulum",
        (pend, pendulum.make_dmp()),
        pendulum.known_good_omega(1),
        rng.normal(0, 2.0, 10),
    )
    for obj in ("box", "pestle"):
        env = grasping.GraspStepEnv(object_name=obj, **kw)
        yield f"grasp_{obj}", (env, None), grasping.known_good_omega(obj), rng.uniform(-1, 1, 15)


def main(args: Args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    for name, (env, dmp), good, bad in tasks(args.size, rng):
        for label, omega in (("good", good), ("bad", bad)):
            if dmp is None:
                frames, ret = _posture_frames(env, np.asarray(omega), args.every)
            else:
                frames, ret = _dmp_frames(env, dmp, np.asarray(omega), args.every)
            path = out / f"{name}_{label}.{args.fmt}"
            if args.fmt == "gif":
                imageio.mimsave(path, frames, duration=0.05, loop=0)
            else:
                imageio.mimsave(path, frames, fps=20)
            print(f"{name:11s} {label:4s} return {ret:9.2f}  {len(frames):3d} frames -> {path}")
        env.close()


if __name__ == "__main__":
    main(parse_args(Args))
