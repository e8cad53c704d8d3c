"""Replay videos are written atomically: a temp file beside the target, renamed on success.

A failed or interrupted re-render of an episode (after a restart the web demo renders the
same episode ids into the same media folder) must keep the earlier, good video that a
stored answer's ``metadata["video"]`` may name, and leave no temp file behind.
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
iio = pytest.importorskip("imageio.v3")

from arl_wrappers import Episode, Replay  # noqa: E402
from arl_wrappers.ui.replay import encode_video, render_episode, replay_episode  # noqa: E402


def _has_ffmpeg() -> bool:
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:
        return False
    return True


needs_ffmpeg = pytest.mark.skipif(
    not _has_ffmpeg(),
    reason="MP4 encoding needs imageio-ffmpeg and its ffmpeg binary (pip install imageio-ffmpeg)",
)
FORMATS = ["gif", pytest.param("mp4", marks=needs_ffmpeg)]
N_STEPS = 5
FPS = 10.0  # BarEnv's render_fps (frame_skip 1)


class BarEnv(gym.Env):
    """A tiny env rendering a moving bar of brightness ``shade`` (even size: no padding).

    ``fail_at``: ``step`` raises ``error`` at that step (after some frames went to the
    encoder). ``peek``: called from ``render`` with the step count, mid-render.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        shade: int = 255,
        fail_at: int | None = None,
        error: BaseException | None = None,
        peek: Callable[[int], None] | None = None,
    ) -> None:
        self.observation_space = gym.spaces.Box(-100, 100, shape=(1,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1, 1, shape=(1,), dtype=np.float64)
        self.render_mode = "rgb_array"
        self.shade = shade
        self.fail_at = fail_at
        self.error = error
        self.peek = peek
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1), {}

    def step(self, action: Any) -> Any:
        self.t += 1
        if self.fail_at is not None and self.t >= self.fail_at:
            raise self.error or RuntimeError("simulated failure mid-render")
        return np.zeros(1), 0.0, False, self.t >= N_STEPS, {}

    def render(self) -> np.ndarray:
        if self.peek is not None:
            self.peek(self.t)
        frame = np.zeros((32, 46, 3), dtype=np.uint8)
        frame[:, (self.t * 7) % 46] = self.shade
        frame[(self.t * 5) % 32, :, 1] = self.shade // 2
        return frame


def episode() -> Episode:
    return Episode(
        outcome=[0.0],
        episode_id="it3-2",
        replay=Replay(seed=0, actions=[[0.0]] * N_STEPS),
    )


def render(media: Path, fmt: str, **env_kwargs: Any) -> Path:
    """Render :func:`episode` with a :class:`BarEnv` into ``media``; the video path."""
    rendered = render_episode(
        episode(), media, env_factory=lambda: BarEnv(**env_kwargs), formats=fmt, warn=False
    )
    assert set(rendered.paths) == {fmt}
    return rendered.paths[fmt]


def reference(path: Path, fmt: str, shade: int) -> None:
    """Encode :class:`BarEnv`'s frames straight to ``path`` as the encoder used to."""
    frames: list[np.ndarray] = []
    replay_episode(episode(), lambda: BarEnv(shade=shade), frame_callback=frames.append, warn=False)
    if fmt == "gif":
        iio.imwrite(path, np.stack(frames), plugin="pillow", duration=1000.0 / FPS, loop=0)
        return
    import imageio.v2 as iio2

    writer = iio2.get_writer(
        str(path),
        format="FFMPEG",
        mode="I",
        fps=FPS,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,
        ffmpeg_log_level="error",
        output_params=["-movflags", "+faststart"],
    )
    for frame in frames:
        writer.append_data(frame)
    writer.close()


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ------------------------------------------------------------------ failures
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    "error",
    [RuntimeError("MuJoCo error"), KeyboardInterrupt(), OSError(errno.ENOSPC, "disk full")],
    ids=["error", "interrupt", "disk-full"],
)
def test_failing_rerender_keeps_the_earlier_video(
    tmp_path: Path, fmt: str, error: BaseException
) -> None:
    good = render(tmp_path, fmt, shade=200)
    before = good.read_bytes()
    with pytest.raises(type(error)):
        render(tmp_path, fmt, shade=90, fail_at=3, error=error)
    assert good.read_bytes() == before  # the earlier video, untouched
    assert listing(tmp_path) == [good.name]  # and no temp file left


@pytest.mark.parametrize("fmt", FORMATS)
def test_failing_first_render_leaves_nothing(tmp_path: Path, fmt: str) -> None:
    with pytest.raises(RuntimeError, match="mid-render"):
        render(tmp_path, fmt, fail_at=2)
    assert listing(tmp_path) == []  # no half-written video, no temp file


def test_gif_write_failing_midway_keeps_the_earlier_video(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The GIF is written on close: a disk that fills up then must not truncate it."""
    good = render(tmp_path, "gif", shade=200)
    before = good.read_bytes()
    real_imwrite = iio.imwrite

    def half_then_full(path: Any, *args: Any, **kwargs: Any) -> None:
        data = real_imwrite("<bytes>", *args, extension=".gif", **kwargs)
        Path(path).write_bytes(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(iio, "imwrite", half_then_full)
    with pytest.raises(OSError, match="No space"):
        render(tmp_path, "gif", shade=90)
    assert good.read_bytes() == before
    assert listing(tmp_path) == [good.name]


def test_encode_video_failing_midway_keeps_the_earlier_video(tmp_path: Path) -> None:
    ok = [np.full((8, 10, 3), 40 * i, dtype=np.uint8) for i in range(4)]
    good = encode_video(ok, tmp_path / "clip.gif", fps=FPS, formats="gif")["gif"]
    before = good.read_bytes()
    bad = [*ok[:2], np.zeros((8, 10), dtype=np.uint8)]  # not an (H, W, 3) frame
    with pytest.raises(ValueError):
        encode_video(bad, tmp_path / "clip.gif", fps=FPS, formats="gif")
    assert good.read_bytes() == before
    assert listing(tmp_path) == [good.name]


# ------------------------------------------------------------------- success
@pytest.mark.parametrize("fmt", FORMATS)
def test_successful_rerender_replaces_the_video_with_the_same_bytes(
    tmp_path: Path, fmt: str
) -> None:
    media = tmp_path / "media"
    first = render(media, fmt, shade=200)
    old = first.read_bytes()
    second = render(media, fmt, shade=90)
    assert second == first == media / f"it3-2.{fmt}"
    expected = tmp_path / f"straight.{fmt}"
    reference(expected, fmt, shade=90)
    assert second.read_bytes() == expected.read_bytes() != old  # byte for byte
    assert listing(media) == [second.name]  # no temp file left
    umask = os.umask(0)
    os.umask(umask)
    assert second.stat().st_mode & 0o777 == 0o666 & ~umask  # as a plain open() makes


@pytest.mark.parametrize("fmt", FORMATS)
def test_render_goes_to_a_temp_file_beside_the_target(tmp_path: Path, fmt: str) -> None:
    """Mid-render the earlier video is intact and the frames go to ``.{stem}.tmp-*{suffix}``."""
    good = render(tmp_path, fmt, shade=200)
    before = good.read_bytes()
    seen: list[tuple[list[str], bytes]] = []

    def peek(t: int) -> None:
        if t == 3:
            seen.append((listing(tmp_path), good.read_bytes()))

    render(tmp_path, fmt, shade=90, peek=peek)
    (names, mid_bytes), *_ = seen
    assert mid_bytes == before
    temps = [n for n in names if n != good.name]
    assert len(temps) == 1 and re.fullmatch(rf"\.it3-2\.tmp-[^/]+\.{fmt}", temps[0]), names
    assert listing(tmp_path) == [good.name]
    assert good.read_bytes() != before
