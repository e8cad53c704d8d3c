"""Show episodes to a human: replay/render them, and a local web page to rate them.

- :mod:`arl_wrappers.ui.replay` — :func:`replay_episode`, :func:`render_episode`,
  :class:`EpisodeRenderer` and the :class:`ReplayOptions` they share (imageio /
  imageio-ffmpeg; MuJoCo renders headless through OSMesa; docs/replay.md).
- :mod:`arl_wrappers.ui.web_oracle` — :class:`WebOracle` (an oracle that asks one or
  several raters on a web page to rate an episode or compare two), with its option
  groups :class:`RendererOptions` and :class:`ServerOptions` (:mod:`arl_wrappers.ui.options`).
- :mod:`arl_wrappers.ui.server` — :class:`RatingServer` (the web app; on its own the
  ratings page of ``arl ui``). Both need the ``ui``
  extra (FastAPI, uvicorn, Jinja2; pygame to render the classic-control envs).

Names are imported lazily, so importing this package needs none of the extras.

Example:
    >>> from arl_wrappers import ui
    >>> sorted(ui.__all__)[:3]
    ['EpisodeRenderer', 'RatingServer', 'RenderedEpisode']
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "EpisodeRenderer",
    "RatingServer",
    "RenderedEpisode",
    "ReplayCheck",
    "ReplayOptions",
    "ReplayResult",
    "RendererOptions",
    "ReplayWarning",
    "ServerOptions",
    "WebOracle",
    "encode_video",
    "ensure_headless_gl",
    "render_episode",
    "replay_episode",
]

_LAZY = {
    "EpisodeRenderer": "arl_wrappers.ui.replay",
    "RenderedEpisode": "arl_wrappers.ui.replay",
    "ReplayCheck": "arl_wrappers.ui.replay",
    "ReplayOptions": "arl_wrappers.ui.replay",
    "ReplayResult": "arl_wrappers.ui.replay",
    "ReplayWarning": "arl_wrappers.ui.replay",
    "encode_video": "arl_wrappers.ui.replay",
    "ensure_headless_gl": "arl_wrappers.ui.replay",
    "render_episode": "arl_wrappers.ui.replay",
    "replay_episode": "arl_wrappers.ui.replay",
    "RatingServer": "arl_wrappers.ui.server",
    "WebOracle": "arl_wrappers.ui.web_oracle",
    "RendererOptions": "arl_wrappers.ui.options",
    "ServerOptions": "arl_wrappers.ui.options",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'arl_wrappers.ui' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(__all__) | {"options", "replay", "server", "web_oracle"})
