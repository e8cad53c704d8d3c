"""Shared pieces of the rating page's web server: addresses, tokens, media paths, limits.

Kept apart from :mod:`arl_wrappers.ui.server` (the routes) and
:mod:`arl_wrappers.ui.web_oracle` (the oracle) so that both use one definition; none
of it needs the ``ui`` extra (the body limit is plain ASGI).
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from arl_wrappers.errors import ConfigurationError
from arl_wrappers.store import RatingStore

__all__ = [
    "MAX_BODY_BYTES",
    "MEDIA_TYPES",
    "MIN_BODY_BYTES",
    "SECURITY_HEADERS",
    "BodyLimit",
    "as_store",
    "default_media_dir",
    "is_loopback_host",
    "is_loopback_literal",
    "resolve_media",
    "same_text",
]

#: Suffixes the media route serves, with their content types.
MEDIA_TYPES = {
    ".mp4": "video/mp4",
    ".webm": "video/webm",
    ".gif": "image/gif",
    ".png": "image/png",
    ".jpg": "image/jpeg",
}

_LOOPBACK_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost"}
#: default limit of a request body (bytes); a rating or skip needs a few hundred
MAX_BODY_BYTES = 64 * 1024
#: the smallest limit :class:`RatingServer` accepts (bytes)
MIN_BODY_BYTES = 1024
#: headers added to every response (no caching, no framing, scripts from the page only)
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
        "media-src 'self'; connect-src 'self'; form-action 'self'; base-uri 'none'; "
        "frame-ancestors 'none'"
    ),
}


def is_loopback_literal(name: str) -> bool:
    """``localhost`` or a loopback IP literal (no name resolution)."""
    name = name.strip("[]").lower()
    if name in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (an IP address or a name) only reaches this machine.

    Names other than ``localhost`` are resolved; they count as loopback only if every
    address they resolve to is a loopback address.
    """
    name = host.strip("[]")
    if is_loopback_literal(name):
        return True
    try:
        ipaddress.ip_address(name)
        return False  # an IP literal that is not loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(name, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def default_media_dir(store: RatingStore | None) -> Path:
    """The media folder of a run: ``<store folder>/<store stem>-media/<run_id>``, the run
    id made one safe path component (as episode ids are for their videos: ``..``, ``/``
    or a NUL in a run id must not lead out of the media folder).

    A store in memory (or no store) gets a fresh temporary folder.
    """
    from arl_wrappers.ui.replay import video_filename

    if store is None or not isinstance(store.path, Path):
        return Path(tempfile.mkdtemp(prefix="arl-media-"))
    return store.path.parent / f"{store.path.stem}-media" / video_filename(store.run_id)


def resolve_media(root: Path, name: str) -> Path | None:
    """The file ``name`` inside ``root``, or None when it is not a servable file there."""
    try:
        target = (root / name).resolve(strict=True)
    except (OSError, RuntimeError, ValueError):
        return None
    if not target.is_relative_to(root) or not target.is_file():
        return None
    return target


def same_text(expected: str, given: str) -> bool:
    """Constant-time comparison of query ids or tokens (any text: compared as UTF-8 bytes)."""
    return secrets.compare_digest(
        expected.encode("utf-8"), given.encode("utf-8", errors="surrogatepass")
    )


def as_store(store: RatingStore | str | os.PathLike[str] | None, run_id: str) -> RatingStore | None:
    """``store`` itself, a :class:`RatingStore` opened at a path with ``run_id``, or None."""
    if store is None or isinstance(store, RatingStore):
        return store
    if isinstance(store, str | os.PathLike):
        return RatingStore(store, run_id=run_id)
    raise ConfigurationError(f"store: expected a RatingStore, a path or None, got {store!r}")


class BodyLimit:
    """ASGI middleware: an HTTP request body over ``limit()`` bytes is answered 413.

    The body is read here, before any route sees it, and counted as it arrives: a
    declared ``Content-Length`` over the limit is refused before a byte of the body
    is read, a streamed (chunked) body as soon as its running total passes the limit.
    The 413 closes the connection (the rest of the body is never read). A body within
    the limit is handed on to the app as one message.
    """

    def __init__(self, app: Any, limit: Callable[[], int]) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit()
        for name, value in scope.get("headers", []):
            if name.lower() == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0  # h11 refuses malformed lengths before the app
                if declared > limit:
                    await self._refuse(send, limit)
                    return
        chunks: list[bytes] = []
        total = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # the client went away: nothing to answer
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > limit:
                await self._refuse(send, limit)
                return
            chunks.append(chunk)
            more = bool(message.get("more_body", False))
        body = b"".join(chunks)
        delivered = False

        async def replay() -> Any:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _refuse(send: Any, limit: int) -> None:
        detail = f"request body too large: at most {limit} bytes (max_body_bytes)"
        body = json.dumps({"detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body, "more_body": False})
