"""Option groups of :class:`~arl_wrappers.ui.WebOracle`: how to render, how to serve.

:class:`RendererOptions` configures the default :class:`~arl_wrappers.ui.EpisodeRenderer`
(used when no ``renderer`` is given) and :class:`ServerOptions` the
:class:`~arl_wrappers.ui.RatingServer`. The oracle also accepts every field as a
keyword of its own, as before these groups existed (``WebOracle(port=8000)`` is
``WebOracle(server_options=ServerOptions(port=8000))``); a field given both ways is
refused. :class:`RendererOptions` is the part of
:class:`~arl_wrappers.ui.ReplayOptions` the oracle takes (``replay_options`` builds
that).

Example:
    >>> opts = ServerOptions(port=8765, title="Rate the reach")
    >>> opts.replace(port=0).port
    0
    >>> render, _ = merge_options(None, None, {"frame_skip": 2, "port": 5})
    >>> render.frame_skip, render.replay_options.frame_skip
    (2, 2)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, TypedDict

from arl_wrappers.ui._http import MAX_BODY_BYTES
from arl_wrappers.ui.replay import EnvFactory, OutcomeFn, ReplayOptions, _merge_group

__all__ = ["OracleKeywords", "RendererOptions", "ReplayOptions", "ServerOptions", "merge_options"]


@dataclass(frozen=True)
class RendererOptions:
    """Options of the default renderer (see :func:`~arl_wrappers.ui.render_episode`).

    The fields of :class:`~arl_wrappers.ui.ReplayOptions` the oracle takes, checked
    the same way; :attr:`replay_options` is the whole group.

    Attributes:
        env_factory: ``env_factory() -> env`` (``render_mode="rgb_array"``); None makes
            the env from the episode's ``replay.env_id``.
        outcome_fn: ``outcome_fn(trajectory) -> (d,)`` for the replay check.
        make_kwargs: extra ``gym.make`` keywords (e.g. ``{"width": 320}``, in pixels).
        frame_skip: render every ``frame_skip``-th step (>= 1).
    """

    env_factory: EnvFactory | None = None
    outcome_fn: OutcomeFn | None = None
    make_kwargs: Mapping[str, Any] | None = None
    frame_skip: int = 1

    def __post_init__(self) -> None:
        _ = self.replay_options  # checks the fields as ReplayOptions does

    @property
    def replay_options(self) -> ReplayOptions:
        """These fields as a :class:`~arl_wrappers.ui.ReplayOptions` (others default)."""
        return ReplayOptions(**{f.name: getattr(self, f.name) for f in fields(self)})

    def replace(self, **changes: Any) -> RendererOptions:
        """A copy with ``changes`` (field name → value)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class ServerOptions:
    """Options of the oracle's :class:`~arl_wrappers.ui.RatingServer`.

    Attributes:
        host: address to bind (loopback unless ``allow_remote``).
        port: TCP port; 0 picks a free one.
        token: the single rater's access token (legacy, one rater); None generates
            one. Not with ``raters=`` (each rater has a token of their own).
        allow_remote: allow a non-loopback ``host``.
        title: page title.
        max_body_bytes: the largest request body accepted (bytes, >= 1024).
        open_browser: open the page in the default browser on ``start()``.
    """

    host: str = "127.0.0.1"
    port: int = 0
    token: str | None = None
    allow_remote: bool = False
    title: str = "Rate the episode"
    max_body_bytes: int = MAX_BODY_BYTES
    open_browser: bool = False

    def replace(self, **changes: Any) -> ServerOptions:
        """A copy with ``changes`` (field name → value)."""
        return dataclasses.replace(self, **changes)


class OracleKeywords(TypedDict, total=False):
    """The fields of both option groups, accepted as keywords of ``WebOracle``."""

    env_factory: EnvFactory | None
    outcome_fn: OutcomeFn | None
    make_kwargs: Mapping[str, Any] | None
    frame_skip: int
    host: str
    port: int
    token: str | None
    allow_remote: bool
    title: str
    max_body_bytes: int
    open_browser: bool


_RENDER_FIELDS = frozenset(f.name for f in fields(RendererOptions))
_SERVER_FIELDS = frozenset(f.name for f in fields(ServerOptions))


def _group(
    given: Any, cls: type[Any], name: str, names: frozenset[str], keywords: Mapping[str, Any]
) -> Any:
    return _merge_group(given, cls, name, {k: v for k, v in keywords.items() if k in names})


def merge_options(
    renderer_options: RendererOptions | None,
    server_options: ServerOptions | None,
    keywords: Mapping[str, Any],
    *,
    caller: str = "WebOracle",
) -> tuple[RendererOptions, ServerOptions]:
    """The two option groups, with the fields given as plain ``keywords`` filled in.

    Args:
        renderer_options, server_options: the groups as given (None: defaults).
        keywords: field name → value, each a field of one group.
        caller: name used in the error for an unknown keyword.

    Raises:
        TypeError: a keyword that is no field of either group (as Python would).
        ConfigurationError: a group of the wrong type, or a field set both in its
            group (to a non-default value) and as a keyword.
    """
    unknown = sorted(set(keywords) - _RENDER_FIELDS - _SERVER_FIELDS)
    if unknown:
        raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
    render = _group(renderer_options, RendererOptions, "renderer_options", _RENDER_FIELDS, keywords)
    serve = _group(server_options, ServerOptions, "server_options", _SERVER_FIELDS, keywords)
    return render, serve
