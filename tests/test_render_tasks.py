"""scripts/render_tasks.py renders a good and a bad rollout of every task (headless)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "render_tasks.py"


def test_render_script_writes_good_and_bad_gifs(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path), "--size", "64", "--every", "40"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    names = ["five_link", "via_point1", "via_point2", "pendulum", "grasp_box", "grasp_pestle"]
    returns = {}
    for line in out.stdout.splitlines():
        name, label, _, value = line.split()[:4]
        returns[(name, label)] = float(value)
    for name in names:
        for label in ("good", "bad"):
            frames = imageio.mimread(tmp_path / f"{name}_{label}.gif")
            assert len(frames) >= 2 and frames[0].shape[:2] == (64, 64)
        assert returns[(name, "good")] > returns[(name, "bad")]
