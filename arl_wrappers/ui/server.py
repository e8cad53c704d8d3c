"""A local web page for rating episodes: :class:`WebOracle` and :class:`RatingServer`.

:class:`WebOracle` is an oracle (``rate(episode) -> float | None``) for a human at a
browser, like the expert of the paper's robot experiments who watched the robot
repeat an execution and then rated it on a slider. When the learner queries an
episode, the oracle renders it (lazily: only queried episodes are rendered), shows
the video, the outcome features and, if asked for, the reward model's prediction
on the page, and blocks until the human submits a rating, skips, or ``timeout``
passes (a skip, logged).

Ratings are durable before they are confirmed. With a store, a submitted rating is
validated, written with :meth:`RatingStore.add_episode` (which commits), and only
then is the page answered ``200 {"status": "saved"}`` and the value returned from
``rate``. Such an oracle has ``stores_ratings = True``: a learner must then not store
the returned rating a second time.

Security: the server binds to 127.0.0.1 unless told otherwise (``allow_remote``),
every request must carry the per-run token (``?token=``, an ``X-ARL-Token`` header or
``Authorization: Bearer``), the ``Host`` header of a loopback server must name a
loopback host, request bodies over ``max_body_bytes`` (64 KiB) are refused with 413
before they are read, ratings are validated server-side, and only files inside the
run's media folder can be served.

The web app is FastAPI on uvicorn, running in a daemon thread of the training
process; the pages are Jinja2 templates with a small hand-written script and style
sheet (no CDN, works offline).

Example (not run: it waits for a human)::

    store = arl.RatingStore("ratings.db", run_id="reacher")
    oracle = WebOracle(store, rating_range=(0, 100), make_kwargs={"width": 320})
    learner = arl.ActiveRewardLearner(model, oracle, store=store)
    oracle.attach(learner)        # progress line and (optional) predictions
    print(oracle.start())         # the URL to open, token included
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import math
import os
import secrets
import shutil
import socket
import tempfile
import threading
import time
import webbrowser
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import quote, urlencode

import numpy as np

from arl_wrappers._optional import optional_imports
from arl_wrappers._validation import check_range
from arl_wrappers.episode import Episode
from arl_wrappers.errors import (
    ARLError,
    ConfigurationError,
    RatingRangeError,
    StoreError,
)
from arl_wrappers.store import RatingRecord, RatingStore
from arl_wrappers.ui.replay import EnvFactory, EpisodeRenderer, OutcomeFn, RenderedEpisode

with optional_imports("ui", feature="the rating page (arl_wrappers.ui.server)"):
    import jinja2
    import uvicorn
    from fastapi import Body, FastAPI, Request
    from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

__all__ = ["RatingServer", "WebOracle", "default_media_dir", "is_loopback_host"]

logger = logging.getLogger(__name__)

_HERE = Path(__file__).resolve().parent
_STATIC = {
    "app.js": ("text/javascript; charset=utf-8", _HERE / "static" / "app.js"),
    "style.css": ("text/css; charset=utf-8", _HERE / "static" / "style.css"),
}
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
_HEADERS = {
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


def _is_loopback_literal(name: str) -> bool:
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
    if _is_loopback_literal(name):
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
    """The media folder of a run: ``<store folder>/<store stem>-media/<run_id>``.

    A store in memory (or no store) gets a fresh temporary folder.
    """
    if store is None or not isinstance(store.path, Path):
        return Path(tempfile.mkdtemp(prefix="arl-media-"))
    return store.path.parent / f"{store.path.stem}-media" / store.run_id


def _resolve_media(root: Path, name: str) -> Path | None:
    """The file ``name`` inside ``root``, or None when it is not a servable file there."""
    try:
        target = (root / name).resolve(strict=True)
    except (OSError, RuntimeError, ValueError):
        return None
    if not target.is_relative_to(root) or not target.is_file():
        return None
    return target


def _same_id(expected: str, given: str) -> bool:
    """Constant-time comparison of query ids (any text: compared as UTF-8 bytes)."""
    return secrets.compare_digest(
        expected.encode("utf-8"), given.encode("utf-8", errors="surrogatepass")
    )


def _as_store(
    store: RatingStore | str | os.PathLike[str] | None, run_id: str
) -> RatingStore | None:
    if store is None or isinstance(store, RatingStore):
        return store
    if isinstance(store, str | os.PathLike):
        return RatingStore(store, run_id=run_id)
    raise ConfigurationError(f"store: expected a RatingStore, a path or None, got {store!r}")


class _BodyLimit:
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


class _Session(Protocol):
    """What the app asks of its query source (a :class:`WebOracle`); None: browse only."""

    def config(self) -> dict[str, Any]:
        """Rating range, step and the prediction flag, for the page."""
        ...

    def state(self) -> dict[str, Any]:
        """Status, the waiting episode and progress (JSON-ready)."""
        ...

    def submit(self, query_id: str, rating: Any) -> tuple[int, dict[str, Any]]:
        """Validate and store a rating: (HTTP status, JSON body)."""
        ...

    def skip(self, query_id: str) -> tuple[int, dict[str, Any]]:
        """Skip the waiting episode: (HTTP status, JSON body)."""
        ...


class RatingServer:
    """The local web app (FastAPI + uvicorn in a daemon thread) over a rating store.

    On its own (``arl ui``) it lets the user browse a store's ratings, watch their
    videos and export them to CSV; a :class:`WebOracle` adds the rating page.

    Args:
        store: the :class:`RatingStore` (or None: the ratings page is empty). Read
            at each request, so the ratings of a running training process show up.
        media_dir: the only folder the ``/media/`` route serves files from.
        host: address to bind; must be a loopback address unless ``allow_remote``.
        port: TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
        token: the access token; default ``secrets.token_urlsafe(24)``.
        allow_remote: allow a non-loopback ``host`` (anyone who can reach it and
            knows the token can then rate).
        title: page title.
        default_run: run the ratings page shows without ``?run=`` (browse mode;
            ``"all"``: every run). With a session: the store's run.
        session: internal (the :class:`WebOracle` serving queries).
        max_body_bytes: the largest request body accepted (bytes, >= 1024; default
            64 KiB); a larger one is answered ``413`` before it is read (declared
            ``Content-Length``) or as soon as it passes the limit (chunked), and
            nothing is stored.

    Raises:
        ConfigurationError: a non-loopback ``host`` without ``allow_remote``, a bad
            port, a token shorter than 16 characters, or a bad ``max_body_bytes``.
    """

    def __init__(
        self,
        store: RatingStore | None = None,
        *,
        media_dir: str | os.PathLike[str] | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        allow_remote: bool = False,
        title: str = "Rate episodes",
        default_run: str = "all",
        session: _Session | None = None,
        max_body_bytes: int = MAX_BODY_BYTES,
    ) -> None:
        if (
            isinstance(max_body_bytes, bool)
            or not isinstance(max_body_bytes, int)
            or max_body_bytes < MIN_BODY_BYTES
        ):
            raise ConfigurationError(
                f"max_body_bytes: expected an int >= {MIN_BODY_BYTES} (bytes), got "
                f"{max_body_bytes!r}"
            )
        if not isinstance(host, str) or not host:
            raise ConfigurationError(f"host: expected a host name or address, got {host!r}")
        self.loopback = is_loopback_host(host)
        if not self.loopback and not allow_remote:
            raise ConfigurationError(
                f"host: {host!r} is not a loopback address; the rating page listens on "
                "127.0.0.1 only unless you pass allow_remote=True (--allow-remote)"
            )
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigurationError(f"port: expected an int in [0, 65535], got {port!r}")
        if token is None:
            token = secrets.token_urlsafe(24)
        if not isinstance(token, str) or len(token) < 16:
            raise ConfigurationError("token: expected a string of at least 16 characters")
        self.store = store
        self.media_dir = Path(media_dir) if media_dir is not None else default_media_dir(store)
        self.default_run = default_run
        self.host = host
        self.port = port
        self.token = token
        self.title = title
        self.session = session
        self.max_body_bytes = max_body_bytes
        self._templates = jinja2.Environment(
            loader=jinja2.FileSystemLoader(str(_HERE / "templates")),
            autoescape=jinja2.select_autoescape(["html"]),
            undefined=jinja2.StrictUndefined,
        )
        self.app = self._build_app()
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._socket: socket.socket | None = None

    # ------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        """The page's URL with the token (after :meth:`start`, with the real port)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?{urlencode({'token': self.token})}"

    @property
    def running(self) -> bool:
        """Whether the server thread is serving."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, timeout: float = 10.0) -> str:
        """Bind the socket, start serving in a daemon thread; returns :attr:`url`.

        Idempotent. Raises :class:`~arl_wrappers.errors.ConfigurationError` when the
        address cannot be bound (port in use).
        """
        if self.running:
            return self.url
        family = socket.AF_INET6 if ":" in self.host.strip("[]") else socket.AF_INET
        try:
            sock = socket.create_server((self.host.strip("[]"), self.port), family=family)
        except OSError as exc:
            raise ConfigurationError(
                f"port: cannot listen on {self.host}:{self.port}: {exc}"
            ) from exc
        self._socket = sock
        self.port = int(sock.getsockname()[1])
        config = uvicorn.Config(
            self.app,
            log_config=None,
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=2,
        )
        server = uvicorn.Server(config)
        self._server = server
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name="arl-ui-server", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.close()
                raise ConfigurationError(f"port: the web server did not start on {self.url}")
            time.sleep(0.01)
        logger.info("rating page at %s", self.url)
        return self.url

    def close(self) -> None:
        """Stop serving (waits up to a few seconds for the thread)."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._socket is not None:
            with contextlib.suppress(OSError):
                self._socket.close()
        self._server = self._thread = self._socket = None

    def __enter__(self) -> RatingServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------- helpers
    def media_url(self, path: str | os.PathLike[str] | None) -> str | None:
        """URL (without token) of a file inside the media folder, or None."""
        if path is None:
            return None
        root = self.media_dir.resolve()
        target = _resolve_media(root, os.fspath(path))  # relative paths: inside root
        if target is None or target.suffix.lower() not in MEDIA_TYPES:
            return None
        return "/media/" + quote(target.relative_to(root).as_posix())

    def _record_json(self, record: RatingRecord) -> dict[str, Any]:
        video = record.metadata.get("video") if isinstance(record.metadata, dict) else None
        url = None
        if isinstance(video, str) and video:
            url = self.media_url(video) or self.media_url(Path(record.run_id) / video)
        return {
            "id": record.id,
            "run_id": record.run_id,
            "episode_id": record.episode_id,
            "rating": record.rating,
            "rater": record.rater,
            "time": record.time,
            "time_text": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record.time)),
            "outcome": [float(x) for x in record.outcome],
            "iteration": record.metadata.get("iteration"),
            "video_url": url,
        }

    def _selected_run(self, run: str | None) -> str | None:
        if self.store is None:
            return None
        if run:
            return run
        return self.store.run_id if self.session is not None else self.default_run

    def _ratings(self, run: str | None) -> list[dict[str, Any]]:
        if self.store is None:
            return []
        return [self._record_json(r) for r in self.store.records(self._selected_run(run))]

    def _authorised(self, request: Request) -> bool:
        supplied = request.query_params.get("token") or request.headers.get("x-arl-token")
        auth = request.headers.get("authorization", "")
        if not supplied and auth.lower().startswith("bearer "):
            supplied = auth[7:].strip()
        return bool(supplied) and secrets.compare_digest(
            supplied.encode("utf-8"), self.token.encode("utf-8")
        )

    def _host_ok(self, request: Request) -> bool:
        """A loopback server answers only Host headers naming a loopback host (no DNS)."""
        if not self.loopback:
            return True
        host = request.headers.get("host", "")
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host[1:].split("]")[0]
        return _is_loopback_literal(name)

    # ------------------------------------------------------------- the app
    def _page(self, template: str, **context: Any) -> HTMLResponse:
        html = self._templates.get_template(template).render(
            title=self.title,
            token=self.token,
            token_q=urlencode({"token": self.token}),
            live=self.session is not None,
            **context,
        )
        return HTMLResponse(html)

    def _build_app(self) -> FastAPI:
        app = FastAPI(
            title="arl_wrappers rating page", docs_url=None, redoc_url=None, openapi_url=None
        )
        server = self
        # inside the guard (added first = innermost): the token is checked first, then
        # the body is read, at most max_body_bytes of it
        app.add_middleware(_BodyLimit, limit=lambda: server.max_body_bytes)

        @app.middleware("http")
        async def guard(request: Request, call_next: Callable[..., Any]) -> Response:
            if not server._host_ok(request):
                response: Response = JSONResponse(
                    {"detail": "this server only answers requests addressed to localhost"},
                    status_code=403,
                )
            elif not server._authorised(request):
                response = JSONResponse(
                    {
                        "detail": "missing or wrong token: open the URL (with ?token=...) "
                        "that the training run printed"
                    },
                    status_code=401,
                )
            else:
                response = await call_next(request)
            for key, value in _HEADERS.items():
                response.headers.setdefault(key, value)
            return response

        @app.get("/", response_class=HTMLResponse)
        def index(run: str | None = None) -> HTMLResponse:
            if server.session is None:
                return ratings_page(run)
            return server._page("rate.html", config=server.session.config())

        @app.get("/ratings", response_class=HTMLResponse)
        def ratings_page(run: str | None = None) -> HTMLResponse:
            runs = server.store.runs() if server.store is not None else []
            selected = server._selected_run(run)
            return server._page(
                "ratings.html",
                ratings=server._ratings(run),
                runs=runs,
                selected=selected,
                store_path=str(server.store.path) if server.store is not None else None,
                export_q=urlencode({"token": server.token, "run": selected or "all"}),
            )

        @app.get("/api/state")
        def api_state() -> JSONResponse:
            if server.session is None:
                return JSONResponse({"status": "browse", "query": None})
            return JSONResponse(server.session.state())

        @app.post("/api/rate")
        def api_rate(payload: Any = Body(None)) -> JSONResponse:  # noqa: B008
            if server.session is None:
                return JSONResponse({"detail": "no episode is waiting for a rating"}, 409)
            if not isinstance(payload, Mapping):
                return JSONResponse(
                    {"detail": 'expected a JSON object {"query_id": ..., "rating": number}'}, 422
                )
            status, body = server.session.submit(
                str(payload.get("query_id", "")), payload.get("rating")
            )
            return JSONResponse(body, status_code=status)

        @app.post("/api/skip")
        def api_skip(payload: Any = Body(None)) -> JSONResponse:  # noqa: B008
            if server.session is None:
                return JSONResponse({"detail": "no episode is waiting for a rating"}, 409)
            query_id = payload.get("query_id", "") if isinstance(payload, Mapping) else ""
            status, body = server.session.skip(str(query_id))
            return JSONResponse(body, status_code=status)

        @app.get("/api/ratings")
        def api_ratings(run: str | None = None) -> JSONResponse:
            return JSONResponse(
                {"run_id": server._selected_run(run), "ratings": server._ratings(run)}
            )

        @app.get("/ratings.csv")
        def ratings_csv(run: str | None = None) -> Response:
            if server.store is None:
                return JSONResponse({"detail": "no rating store"}, 404)
            selected = server._selected_run(run) or "all"
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "ratings.csv"
                try:
                    server.store.export_csv(out, run_id=selected)
                except ARLError as exc:  # an unknown run is the caller's 404, not ours
                    unknown = selected not in ("all", server.store.run_id, *server.store.runs())
                    return JSONResponse({"detail": str(exc)}, 404 if unknown else 500)
                text = out.read_text(encoding="utf-8")
            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in selected)
            return Response(
                text,
                media_type="text/csv; charset=utf-8",
                headers={"Content-Disposition": f'attachment; filename="ratings-{safe}.csv"'},
            )

        @app.get("/static/{name}")
        def static(name: str) -> Response:
            entry = _STATIC.get(name)
            if entry is None:
                return JSONResponse({"detail": "not found"}, 404)
            return FileResponse(entry[1], media_type=entry[0])

        @app.get("/media/{name:path}")
        def media(name: str) -> Response:
            root = server.media_dir.resolve()
            target = _resolve_media(root, name)
            if target is None:
                lexical = os.path.normpath(os.path.join(str(root), name))
                if not Path(lexical).is_relative_to(root) or ".." in Path(name).parts:
                    return JSONResponse({"detail": "path outside the media folder"}, 403)
                return JSONResponse({"detail": "no such media file"}, 404)
            media_type = MEDIA_TYPES.get(target.suffix.lower())
            if media_type is None:
                return JSONResponse({"detail": "not a media file"}, 403)
            return FileResponse(target, media_type=media_type)

        return app


# ---------------------------------------------------------------- the oracle
@dataclass
class _Pending:
    """One episode waiting on the page."""

    query_id: str
    episode: Episode
    number: int
    iteration: int | None
    video_url: str | None
    video_kind: str | None
    video_name: str | None
    replay_message: str | None
    replay_ok: bool | None
    prediction: dict[str, float] | None
    metadata: dict[str, Any]
    created: float = field(default_factory=time.monotonic)
    event: threading.Event = field(default_factory=threading.Event)
    done: bool = False
    reason: str = ""
    rating: float | None = None
    record: RatingRecord | None = None


class WebOracle:
    """A human rating episodes on a local web page (blocks in :meth:`rate`).

    Args:
        store: a :class:`RatingStore` (or a path, opened with ``run_id``) the
            oracle writes every submitted rating to *before* confirming it; None
            takes the learner's store on :meth:`attach` (without any store the page
            confirms ratings that only the caller can save).
        rating_range: ``(low, high)`` of the slider and of accepted ratings
            (inclusive, validated server-side).
        rating_step: slider step; None: ``(high − low) / 100``.
        renderer: ``renderer(episode) -> video path | None``, e.g. an
            :class:`~arl_wrappers.ui.EpisodeRenderer`; default an ``EpisodeRenderer``
            over ``media_dir`` with ``env_factory``, ``outcome_fn``, ``make_kwargs``.
            Called in :meth:`rate`, so only queried episodes are rendered.
        media_dir: the run's media folder (videos are written and served only
            here); default :func:`default_media_dir` of the store.
        env_factory, outcome_fn, make_kwargs, frame_skip: for the default renderer
            (see :func:`~arl_wrappers.ui.render_episode`).
        outcome_names: names of the outcome features, shown next to their values.
        show_prediction: show the reward model's posterior mean ± latent std of
            the episode (off by default: it may anchor the rater).
        model: the reward model for predictions (default: the attached learner's).
        timeout: seconds :meth:`rate` waits for an answer before skipping (logged);
            None waits until an answer or :meth:`close`.
        run_id: run id when ``store`` is a path.
        host, port, token, allow_remote, title, max_body_bytes: as in
            :class:`RatingServer`.
        name: the ``rater`` label stored with the ratings.
        print_fn: called with a line giving the URL when the server starts, and one
            per queued episode (None: silent).
        open_browser: open the page in the default browser on :meth:`start`.

    Attributes:
        stores_ratings: True when the oracle has a store: every rating ``rate``
            returns is already committed to it, so the caller must not store it.
        last_record: the :class:`RatingRecord` of the latest stored rating.
        server: the :class:`RatingServer`.
    """

    def __init__(
        self,
        store: RatingStore | str | os.PathLike[str] | None = None,
        *,
        rating_range: Sequence[float] = (0.0, 100.0),
        rating_step: float | None = None,
        renderer: Callable[[Episode], str | os.PathLike[str] | None] | None = None,
        media_dir: str | os.PathLike[str] | None = None,
        env_factory: EnvFactory | None = None,
        outcome_fn: OutcomeFn | None = None,
        make_kwargs: Mapping[str, Any] | None = None,
        frame_skip: int = 1,
        outcome_names: Sequence[str] | None = None,
        show_prediction: bool = False,
        model: Any = None,
        timeout: float | None = None,
        run_id: str = "default",
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        allow_remote: bool = False,
        title: str = "Rate the episode",
        name: str = "web",
        print_fn: Callable[[str], Any] | None = print,
        open_browser: bool = False,
        max_body_bytes: int = MAX_BODY_BYTES,
    ) -> None:
        checked = check_range(rating_range, "rating_range")
        if checked is None:
            raise ConfigurationError("rating_range: the rating page needs a (low, high) range")
        self.rating_range: tuple[float, float] = checked
        low, high = checked
        if rating_step is None:
            rating_step = (high - low) / 100.0
        if not isinstance(rating_step, int | float) or not 0 < rating_step <= high - low:
            raise ConfigurationError(
                f"rating_step: expected a number in (0, {high - low:g}], got {rating_step!r}"
            )
        self.rating_step = float(rating_step)
        if timeout is not None and (not isinstance(timeout, int | float) or timeout <= 0):
            raise ConfigurationError(f"timeout: expected seconds > 0 or None, got {timeout!r}")
        if renderer is not None and not callable(renderer):
            raise ConfigurationError(f"renderer: expected a callable or None, got {renderer!r}")
        if print_fn is not None and not callable(print_fn):
            raise ConfigurationError(f"print_fn: expected a callable or None, got {print_fn!r}")
        self._owns_store = store is not None and not isinstance(store, RatingStore)
        self.store: RatingStore | None = _as_store(store, run_id)
        if self.store is not None and self.store.rating_range is not None:
            s_low, s_high = self.store.rating_range
            if s_low > low or s_high < high:
                logger.warning(
                    "rating_range %s is wider than the store's %s: the store rejects the rest",
                    self.rating_range,
                    self.store.rating_range,
                )
        self.timeout = None if timeout is None else float(timeout)
        self.outcome_names = list(outcome_names) if outcome_names is not None else None
        self.show_prediction = bool(show_prediction)
        self.model = model
        self.name = name
        self.print_fn = print_fn
        self.open_browser = bool(open_browser)
        self.server = RatingServer(
            self.store,
            media_dir=media_dir if media_dir is not None else None,
            host=host,
            port=port,
            token=token,
            allow_remote=allow_remote,
            title=title,
            session=self,
            max_body_bytes=max_body_bytes,
        )
        self.media_dir = self.server.media_dir
        if renderer is None:
            renderer = EpisodeRenderer(
                self.media_dir,
                env_factory=env_factory,
                outcome_fn=outcome_fn,
                make_kwargs=make_kwargs,
                frame_skip=frame_skip,
            )
        self.renderer = renderer
        self.last_record: RatingRecord | None = None
        self.session_ratings = 0
        self._learner: Any = None
        self._lock = threading.Lock()  # guards _pending/_status; held while storing
        self._rate_lock = threading.Lock()  # one rate() at a time
        self._pending: _Pending | None = None
        self._status = "waiting"
        self._rendering: str | None = None
        self._queries = 0
        self._closed = False
        self._started = False

    # --------------------------------------------------------------- public
    @property
    def stores_ratings(self) -> bool:
        """True when ratings are committed to :attr:`store` before ``rate`` returns."""
        return self.store is not None

    @property
    def url(self) -> str:
        """The rating page's URL, token included."""
        return self.server.url

    @property
    def token(self) -> str:
        """The per-run access token."""
        return self.server.token

    def attach(self, learner: Any) -> WebOracle:
        """Use a learner's store (if the oracle has none), model and progress.

        Duck-typed: reads ``learner.store``, ``learner.model``, ``learner.iteration``.
        Returns ``self``.
        """
        self._learner = learner
        learner_store = getattr(learner, "store", None)
        if self.store is None and isinstance(learner_store, RatingStore):
            self.store = learner_store
            self.server.store = learner_store
        if self.model is None:
            self.model = getattr(learner, "model", None)
        return self

    def start(self) -> str:
        """Start the web server (idempotent); returns the URL with the token."""
        if self._closed:
            raise ConfigurationError("start: this WebOracle has been closed")
        if not self.server.running:
            self.media_dir.mkdir(parents=True, exist_ok=True)
            url = self.server.start()
            if not self._started:
                self._started = True
                if self.store is None:
                    logger.warning(
                        "WebOracle has no rating store: the page confirms ratings before "
                        "anything saves them; pass store= or attach(learner)"
                    )
                if self.print_fn is not None:
                    self.print_fn(f"Rating page: {url}")
                if self.open_browser:
                    webbrowser.open(url)
        return self.server.url

    def close(self) -> None:
        """Stop the server; a ``rate`` still waiting returns None (skipped)."""
        self._closed = True
        with self._lock:
            pending = self._pending
            self._status = "closed"
        if pending is not None:
            pending.event.set()
        self.server.close()
        if self._owns_store and self.store is not None:
            self.store.close()

    def __enter__(self) -> WebOracle:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def rate(self, episode: Episode, metadata: Mapping[str, Any] | None = None) -> float | None:
        """Show ``episode`` on the page and wait for the human's rating.

        Args:
            episode: the queried episode.
            metadata: extra JSON-serialisable metadata stored with the rating (e.g.
                the learner's iteration and acquisition score).

        Returns:
            The rating (already committed to :attr:`store` when there is one), or
            None when the human skipped, ``timeout`` passed, or the oracle closed.
        """
        if not isinstance(episode, Episode):
            raise ConfigurationError(
                f"episode: expected an arl_wrappers.Episode, got {type(episode).__name__}"
            )
        with self._rate_lock:
            self.start()
            with self._lock:
                self._status = "rendering"
                self._rendering = str(episode.episode_id)
            pending: _Pending | None = None
            try:
                pending = self._prepare(episode, dict(metadata or {}))
                with self._lock:
                    if self._closed:
                        return None
                    self._pending = pending
                    self._status = "query"
                    self._rendering = None
                if self.print_fn is not None:
                    self.print_fn(
                        f"Episode {episode.episode_id} is waiting for your rating at {self.url}"
                    )
                self._wait(pending)
                return pending.rating
            finally:
                # whatever happened (answer, timeout, close, KeyboardInterrupt), the
                # episode stops waiting: a late answer gets 409 and is not stored
                with self._lock:
                    if pending is not None and not pending.done:
                        pending.done = True
                        pending.reason = "interrupted"
                    self._pending = None
                    self._rendering = None
                    if not self._closed:
                        self._status = "waiting"

    def _wait(self, pending: _Pending) -> None:
        """Block until ``pending`` is answered, the timeout passes, or the oracle closes."""
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        while not pending.event.is_set() and not self._closed:
            wait = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
            if wait <= 0:
                break
            pending.event.wait(wait)
        with self._lock:
            if not pending.done:
                pending.done = True
                pending.reason = "closed" if self._closed else "timeout"
                why = "(oracle closed)" if self._closed else f"within {self.timeout:g} s (timeout)"
                logger.warning("episode %s: no rating %s; skipped", pending.episode.episode_id, why)

    # ------------------------------------------------------------ internals
    def _iteration(self, episode: Episode) -> int | None:
        if self._learner is not None and isinstance(getattr(self._learner, "iteration", None), int):
            return int(self._learner.iteration)
        value = episode.info.get("iteration") if isinstance(episode.info, dict) else None
        return value if isinstance(value, int) else None

    def _render(self, episode: Episode) -> tuple[Path | None, str | None, bool | None]:
        """(video path, warning for the rater, replay matched) — errors are logged."""
        try:
            if isinstance(self.renderer, EpisodeRenderer):
                rendered: RenderedEpisode | None = self.renderer.render(episode)
                if rendered is None:
                    return None, None, None
                check = rendered.check
                warning = check.message if check.matched is False else None
                return rendered.path.resolve(), warning, check.matched
            path = self.renderer(episode)
            return (Path(path).resolve() if path is not None else None), None, None
        except Exception:
            logger.exception(
                "episode %s: rendering failed; asking without a video", episode.episode_id
            )
            return None, "the episode could not be rendered", None

    def _predict(self, episode: Episode) -> dict[str, float] | None:
        model = self.model
        if not self.show_prediction or model is None:
            return None
        if getattr(model, "n_ratings", 0) == 0:
            return {"mean": math.nan, "std": math.nan}
        try:
            mean, std = model.predict(episode.outcome[None, :], observation_noise=False)
        except Exception:
            logger.exception("episode %s: prediction failed", episode.episode_id)
            return None
        return {"mean": float(mean[0]), "std": float(std[0])}

    def _prepare(self, episode: Episode, metadata: dict[str, Any]) -> _Pending:
        video, message, matched = self._render(episode)
        url = self.server.media_url(video) if video is not None else None
        if video is not None and url is None and video.is_file():
            if video.suffix.lower() in MEDIA_TYPES:
                # a custom renderer wrote elsewhere: only the media folder is served
                self.media_dir.mkdir(parents=True, exist_ok=True)
                copy = self.media_dir / video.name
                shutil.copy2(video, copy)
                video = copy.resolve()
                url = self.server.media_url(video)
            else:
                logger.warning("episode %s: %s is not a video file", episode.episode_id, video)
        kind = None
        name = None
        if url is not None and video is not None:
            kind = "image" if MEDIA_TYPES[video.suffix.lower()].startswith("image/") else "video"
            name = video.resolve().relative_to(self.media_dir.resolve()).as_posix()
        self._queries += 1
        return _Pending(
            query_id=secrets.token_urlsafe(12),
            episode=episode,
            number=self._queries,
            iteration=self._iteration(episode),
            video_url=url,
            video_kind=kind,
            video_name=name,
            replay_message=message,
            replay_ok=matched,
            prediction=self._predict(episode),
            metadata=metadata,
        )

    def _parse(self, raw: Any) -> tuple[float | None, str | None]:
        low, high = self.rating_range
        expected = f"a number in [{low:g}, {high:g}]"
        if isinstance(raw, bool) or raw is None:
            return None, f"rating: expected {expected}, got {raw!r}"
        if isinstance(raw, str):
            try:
                value = float(raw.strip())
            except ValueError:
                return None, f"rating: expected {expected}, got {raw!r} (not a number)"
        elif isinstance(raw, int | float):
            try:
                value = float(raw)
            except OverflowError:  # an integer beyond the float range
                return (
                    None,
                    f"rating: expected {expected}, got an integer outside the float range",
                )
        else:
            return None, f"rating: expected {expected}, got a {type(raw).__name__}"
        if not math.isfinite(value):
            return None, f"rating: expected {expected}, got {raw!r} (not a finite number)"
        if not low <= value <= high:
            return None, f"rating: expected {expected}, got {value:g} (outside the range)"
        return value, None

    # ----------------------------------------------------- server callbacks
    def config(self) -> dict[str, Any]:
        """What the page script needs: the rating range, step, prediction flag."""
        low, high = self.rating_range
        return {
            "low": low,
            "high": high,
            "step": self.rating_step,
            "prediction": self.show_prediction,
        }

    def state(self) -> dict[str, Any]:
        """The page's view (JSON-ready): status, the waiting episode, progress."""
        with self._lock:
            pending = self._pending
            if pending is not None and pending.done:
                pending = None
            status = self._status
            if pending is None and status == "query":
                status = "waiting"  # answered; rate() is about to return
            rendering = self._rendering
        stored = None
        if self.store is not None:
            with contextlib.suppress(StoreError):
                stored = len(self.store)
        query = None
        if pending is not None:
            ep = pending.episode
            names = self.outcome_names or []
            query = {
                "id": pending.query_id,
                "number": pending.number,
                "episode_id": ep.episode_id,
                "video": (
                    {"url": pending.video_url, "kind": pending.video_kind}
                    if pending.video_url
                    else None
                ),
                "replay_warning": pending.replay_message,
                "outcome": [
                    {"name": names[i] if i < len(names) else f"o_{i}", "value": float(x)}
                    for i, x in enumerate(ep.outcome)
                ],
                "prediction": (
                    None
                    if pending.prediction is None
                    else {
                        k: (None if not np.isfinite(v) else v)
                        for k, v in pending.prediction.items()
                    }
                ),
            }
        iteration = pending.iteration if pending is not None else None
        if iteration is None and self._learner is not None:
            iteration = getattr(self._learner, "iteration", None)
        return {
            "status": status,
            "rendering": rendering,
            "query": query,
            "progress": {
                "run_id": self.store.run_id if self.store is not None else None,
                "stored": stored,
                "session": self.session_ratings,
                "queries": self._queries,
                "iteration": iteration,
            },
            "config": self.config(),
        }

    def submit(self, query_id: str, rating: Any) -> tuple[int, dict[str, Any]]:
        """Validate, store (commit), then hand the rating to the waiting ``rate``."""
        value, problem = self._parse(rating)
        if problem is not None:
            return 422, {"detail": problem}
        assert value is not None
        with self._lock:
            pending = self._pending
            if pending is None or pending.done or not _same_id(pending.query_id, query_id):
                return 409, {
                    "detail": "this episode is no longer waiting for a rating "
                    "(answered, skipped or timed out); the page shows the next one"
                }
            record = None
            if self.store is not None:
                meta = {
                    "iteration": pending.iteration,
                    "query": pending.number,
                    "ui": "web",
                    "seconds_to_rate": round(time.monotonic() - pending.created, 3),
                    "video": pending.video_name,
                    "replay_ok": pending.replay_ok,
                    **pending.metadata,
                }
                try:
                    record = self.store.add_episode(
                        pending.episode, value, rater=self.name, metadata=meta
                    )
                except RatingRangeError as exc:
                    return 422, {"detail": str(exc)}
                except ARLError as exc:
                    logger.error(
                        "episode %s: rating not saved: %s", pending.episode.episode_id, exc
                    )
                    return 500, {"detail": f"the rating could not be saved: {exc}"}
                self.last_record = record
            pending.rating = value
            pending.record = record
            pending.done = True
            pending.reason = "rated"
            self.session_ratings += 1
            pending.event.set()
        return 200, {
            "status": "saved" if record is not None else "accepted",
            "episode_id": pending.episode.episode_id,
            "rating": value,
            "record_id": None if record is None else record.id,
        }

    def skip(self, query_id: str) -> tuple[int, dict[str, Any]]:
        """The human skipped the waiting episode: ``rate`` returns None."""
        with self._lock:
            pending = self._pending
            if pending is None or pending.done or not _same_id(pending.query_id, query_id):
                return 409, {"detail": "this episode is no longer waiting for a rating"}
            pending.done = True
            pending.reason = "skipped"
            pending.event.set()
        logger.info("episode %s skipped by the rater", pending.episode.episode_id)
        return 200, {"status": "skipped", "episode_id": pending.episode.episode_id}

    def __repr__(self) -> str:
        return (
            f"WebOracle(url={self.server.url if self.server.running else None!r}, "
            f"rating_range={self.rating_range}, stores_ratings={self.stores_ratings})"
        )
