"""A local web page for rating and comparing episodes: :class:`RatingServer` (the routes).

:class:`~arl_wrappers.ui.web_oracle.WebOracle` (re-exported here) is an oracle for
people at a browser, like the expert of the paper's robot experiments who watched the
robot repeat an execution and then rated it on a slider: when the learner queries an
episode (``rate``) or a pair of episodes (``compare``), the oracle renders them, shows
them on the page, and blocks until a rater answers, skips, or ``timeout`` passes.
:class:`RatingServer` is the web app under it; on its own (``arl ui``) it lets the
user browse a store's ratings.

Answers are durable before they are confirmed: a submitted answer is validated,
written to the :class:`~arl_wrappers.RatingStore` (which commits), and only then is the
page answered ``200 {"status": "saved"}`` and the value returned to the learner.

Security: the server binds to 127.0.0.1 unless told otherwise (``allow_remote``),
every request must carry a rater's token (``?token=``, an ``X-ARL-Token`` header or
``Authorization: Bearer``; a missing or unknown token is answered 401, the token of
a rater registered in the store but not asked on this page 403; tokens are never
logged), the ``Host`` header of a loopback server must name a loopback host or the
server's own ``host`` (against DNS rebinding), request bodies over
``max_body_bytes`` (64 KiB) are refused with 413 before they are read, answers are
validated server-side, and only files inside the run's media folder can be served.

The web app is FastAPI on uvicorn, running in a daemon thread of the training
process; the pages are Jinja2 templates with a small hand-written script and style
sheet (no CDN, works offline).

Routes (all need a token): ``GET /`` (the rating/comparison page, or the ratings
table without a session), ``GET /ratings``, ``GET /ratings.csv``, ``GET /api/state``,
``GET /api/ratings``, ``POST /api/rate {"query_id", "rating"}``,
``POST /api/compare {"query_id", "label"}``, ``POST /api/skip {"query_id"}``,
``GET /static/{name}``, ``GET /media/{path}``. An answer without a text
``query_id`` gets 422, one with an id the page never issued 404, one to a query that
no longer waits 409 (``"saved": true`` when it was the same rater's own answer).

Example (not run: it waits for a human)::

    store = arl.RatingStore("ratings.db", run_id="reacher")
    oracle = WebOracle(store, rating_range=(0, 100), raters=["ann", "bo"])
    learner = arl.ActiveRewardLearner(model, oracle, store=store)
    oracle.attach(learner)        # progress line and (optional) predictions
    oracle.start()                # prints one URL per rater, token included
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import logging
import os
import secrets
import shutil
import socket
import tempfile
import threading
import time
import weakref
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol
from urllib.parse import quote, urlencode

from arl_wrappers._optional import optional_imports
from arl_wrappers._validation import check_int
from arl_wrappers.errors import ARLError, ConfigurationError
from arl_wrappers.store import RatingRecord, RatingStore
from arl_wrappers.ui._http import (
    MAX_BODY_BYTES,
    MEDIA_TYPES,
    MIN_BODY_BYTES,
    SECURITY_HEADERS,
    BodyLimit,
    default_media_dir,
    is_loopback_host,
    is_loopback_literal,
    resolve_media,
)
from arl_wrappers.ui._queries import NO_QUERY_ID, query_id_problem

with optional_imports("ui", feature="the rating page (arl_wrappers.ui.server)"):
    import jinja2
    import uvicorn
    from fastapi import Body, FastAPI, Request
    from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

if TYPE_CHECKING:
    pass

__all__ = [
    "MAX_BODY_BYTES",
    "MEDIA_TYPES",
    "RatingServer",
    "default_media_dir",
    "is_loopback_host",
]

logger = logging.getLogger(__name__)

_HERE = Path(__file__).resolve().parent
_STATIC = {
    "app.js": ("text/javascript; charset=utf-8", _HERE / "static" / "app.js"),
    "style.css": ("text/css; charset=utf-8", _HERE / "static" / "style.css"),
}
#: the rater name of a server given one plain ``token`` (the oracle names its own)
DEFAULT_RATER = "web"


def _media_url_of(root: Path, path: str | os.PathLike[str]) -> str | None:
    """URL (without token) of the file ``path`` inside the resolved folder ``root``, or None.

    The one check every media link passes: ``path`` (relative: inside ``root``) is resolved
    strictly, symlinks followed, and must be a file inside ``root`` with a media suffix.
    """
    target = resolve_media(root, os.fspath(path))
    if target is None or target.suffix.lower() not in MEDIA_TYPES:
        return None
    return "/media/" + quote(target.relative_to(root).as_posix())


class _Session(Protocol):
    """What the app asks of its query source (a :class:`WebOracle`); None: browse only.

    ``rater`` is the name of the rater whose token the request carried.
    """

    def config(self) -> dict[str, Any]:
        """Rating range, step and the prediction flag, for the page."""
        ...

    def state(self, rater: str | None = None) -> dict[str, Any]:
        """Status, the waiting query (its ``kind``) and progress (JSON-ready)."""
        ...

    def submit(self, query_id: str, rating: Any, rater: str | None = None) -> tuple[int, Any]:
        """Validate and store a rating: (HTTP status, JSON body)."""
        ...

    def submit_comparison(
        self, query_id: str, label: Any, rater: str | None = None
    ) -> tuple[int, Any]:
        """Validate and store a comparison label: (HTTP status, JSON body)."""
        ...

    def skip(self, query_id: str, rater: str | None = None) -> tuple[int, Any]:
        """Skip the waiting query: (HTTP status, JSON body)."""
        ...


def _time_text(seconds: float) -> str:
    """Local ``YYYY-MM-DD HH:MM:SS`` of a unix time; the number itself where the
    platform cannot represent it (the store takes any finite time)."""
    try:
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(seconds))
    except (OverflowError, OSError, ValueError):
        return repr(float(seconds))


def _attachment(filename: str) -> str:
    """A ``Content-Disposition`` for ``filename``: an ASCII fallback name and the
    UTF-8 name (RFC 6266; headers are Latin-1, so a run id like ``日本`` must not
    reach them raw)."""
    fallback = "".join(c if c.isascii() and (c.isalnum() or c in "-_.") else "_" for c in filename)
    return f"attachment; filename=\"{fallback}\"; filename*=UTF-8''{quote(filename, safe='')}"


def _check_token(token: Any, rater: str | None = None) -> str:
    """``token`` checked: text of at least 16 printable ASCII characters, no spaces.

    The page script sends the token in the ``X-ARL-Token`` header, where HTTP strips
    surrounding whitespace and browsers refuse text beyond Latin-1: a token with
    either could open the page but never answer, so it is refused here. Generated
    tokens (``secrets.token_urlsafe``) always pass. The message never repeats the
    token; ``rater`` (with ``raters=``) is named in it.

    Raises:
        ConfigurationError: (naming ``token``) not such a string.
    """
    who = "" if rater is None else f" (rater {rater!r})"
    if not isinstance(token, str) or len(token) < 16:
        raise ConfigurationError(f"token: expected a string of at least 16 characters{who}")
    if token != token.strip():
        why = "leading/trailing whitespace"
    else:
        bad = next((c for c in token if not 33 <= ord(c) < 127), None)
        why = "" if bad is None else f"the character {bad!r}"
    if why:
        raise ConfigurationError(
            f"token: expected printable ASCII without spaces (got {why}){who}; the page "
            "sends the token in an HTTP header, which cannot carry it"
        )
    return token


def _check_raters(raters: Mapping[str, str]) -> dict[str, str]:
    """``raters`` (name → token) checked: names non-empty text, tokens as
    :func:`_check_token` (>= 16 printable ASCII characters), distinct."""
    if not isinstance(raters, Mapping) or not raters:
        raise ConfigurationError(
            f"raters: expected a non-empty name → token mapping, got {raters!r}"
        )
    out: dict[str, str] = {}
    for name, token in raters.items():
        if not isinstance(name, str) or not name.strip():
            raise ConfigurationError(f"raters: expected non-empty rater names, got {name!r}")
        out[name] = _check_token(token, name)
    if len(set(out.values())) != len(out):
        raise ConfigurationError("raters: two raters have the same token")
    return out


#: errnos of a host that does not resolve or is no address of this machine
_HOST_ERRORS = {errno.EADDRNOTAVAIL} | {
    getattr(socket, name)
    for name in ("EAI_NONAME", "EAI_AGAIN", "EAI_FAIL", "EAI_NODATA", "EAI_ADDRFAMILY")
    if hasattr(socket, name)
}


def listen(host: str, port: int) -> socket.socket:
    """A socket listening on ``host:port`` (``[::1]`` or ``::1``: IPv6; port 0: a free one).

    Raises:
        ConfigurationError: naming ``host`` when it does not resolve or is no address of
            this machine, ``port`` when the port cannot be had (in use, privileged).
    """
    bare = host.strip("[]")
    family = socket.AF_INET6 if ":" in bare else socket.AF_INET
    try:
        return socket.create_server((bare, port), family=family)
    except OSError as exc:  # create_server re-raises a resolver's error as an OSError
        bad_host = isinstance(exc, socket.gaierror) or exc.errno in _HOST_ERRORS
        name = "host" if bad_host else "port"
        raise ConfigurationError(f"{name}: cannot listen on {host}:{port}: {exc}") from exc


class RatingServer:
    """The local web app (FastAPI + uvicorn in a daemon thread) over a rating store.

    On its own (``arl ui``) it lets the user browse a store's ratings, watch their
    videos and export them to CSV; a :class:`WebOracle` adds the rating and
    comparison page.

    Args:
        store: the :class:`RatingStore` (or None: the ratings page is empty). Read
            at each request, so the ratings of a running training process show up.
        media_dir: the only folder the ``/media/`` route serves files from; default
            ``<store folder>/<store stem>-media/<run_id>``, or, with no store file, a
            temporary folder that :meth:`close` removes.
        host: address to bind; must be a loopback address (or a name resolving only
            to loopback addresses) unless ``allow_remote``. ``"[::1]"`` and ``"::1"``
            are the same. A wildcard (``"0.0.0.0"``, ``"::"``, with ``allow_remote``)
            listens on every interface, and the printed URLs name this machine
            (``socket.getfqdn()``, else ``socket.gethostname()``).
        port: TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
        token: the access token of a single rater (named ``"web"``); default
            ``secrets.token_urlsafe(24)``; at least 16 printable ASCII characters
            without spaces. With ``raters``: None, or one of their tokens (the one
            :attr:`url` carries).
        allow_remote: allow a non-loopback ``host`` (anyone who can reach it and
            knows a token can then rate).
        title: page title.
        default_run: run the ratings page shows without ``?run=`` (browse mode;
            ``"all"``: every run). With a session: the store's run.
        session: internal (the :class:`WebOracle` serving queries).
        max_body_bytes: the largest request body accepted (bytes, >= 1024; default
            64 KiB); a larger one is answered ``413`` before it is read (declared
            ``Content-Length``) or as soon as it passes the limit (chunked), and
            nothing is stored.
        raters: rater name → token; each rater opens the page with their own token,
            and the request's token names the rater its answer is stored with.
            Default: one rater, ``{"web": token}``.

    Raises:
        ConfigurationError: a non-loopback ``host`` without ``allow_remote``, a bad
            port, a token shorter than 16 characters, with whitespace or characters
            outside printable ASCII (or shared by two raters), a ``token`` that is
            none of ``raters``', or a bad ``max_body_bytes``.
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
        raters: Mapping[str, str] | None = None,
    ) -> None:
        max_body_bytes = check_int(max_body_bytes, "max_body_bytes", MIN_BODY_BYTES)
        if not isinstance(host, str) or not host:
            raise ConfigurationError(f"host: expected a host name or address, got {host!r}")
        self.loopback = is_loopback_host(host)
        if not self.loopback and not allow_remote:
            raise ConfigurationError(
                f"host: {host!r} is not a loopback address; the rating page listens on "
                "127.0.0.1 only unless you pass allow_remote=True (--allow-remote)"
            )
        port = check_int(port, "port", 0, 65535)
        if raters is None:
            if token is None:
                token = secrets.token_urlsafe(24)
            raters = {DEFAULT_RATER: _check_token(token)}
        checked = _check_raters(raters)
        if token is None:
            token = next(iter(checked.values()))
        elif token not in checked.values():
            raise ConfigurationError("token: expected one of the raters' tokens (or None)")
        self.store = store
        self.media_dir = Path(media_dir) if media_dir is not None else default_media_dir(store)
        # a temporary folder (no media_dir, no store file) is this server's to remove
        self._temporary_media = media_dir is None and (
            store is None or not isinstance(store.path, Path)
        )
        self._cleanup: weakref.finalize | None = None
        if self._temporary_media:  # also when the server is dropped without close()
            self._cleanup = weakref.finalize(self, shutil.rmtree, self.media_dir, True)
        self.default_run = default_run
        self.host = host
        self.port = port
        self.token = token
        self.title = title
        self.session = session
        self.max_body_bytes = max_body_bytes
        self._raters = checked
        self._templates = jinja2.Environment(
            loader=jinja2.FileSystemLoader(str(_HERE / "templates")),
            autoescape=jinja2.select_autoescape(["html"]),
            undefined=jinja2.StrictUndefined,
        )
        self.app = self._build_app()
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._socket: socket.socket | None = None
        self._url_host: str | None = None  # the host part of the URLs (computed once)

    # ------------------------------------------------------------ lifecycle
    @property
    def raters(self) -> dict[str, str]:
        """Rater name → token (a copy)."""
        return dict(self._raters)

    def url_for(self, rater: str) -> str:
        """The page's URL with the token of ``rater`` (a name of :attr:`raters`)."""
        if rater not in self._raters:
            raise ConfigurationError(
                f"rater: expected one of {sorted(self._raters)}, got {rater!r}"
            )
        return self._url(self._raters[rater])

    @property
    def urls(self) -> dict[str, str]:
        """Rater name → that rater's URL (token included)."""
        return {name: self._url(token) for name, token in self._raters.items()}

    def _host_in_url(self) -> str:
        """The host part of the page's URLs (computed once).

        ``host`` without brackets, then bracketed if it is an IPv6 address
        (``"[::1]"`` and ``"::1"`` both give ``[::1]``). A wildcard bind
        (``0.0.0.0``, ``::``) cannot be opened from another machine: the URLs name
        this machine instead, ``socket.getfqdn()`` unless that is only a loopback
        name (``localhost``), else ``socket.gethostname()``.
        """
        if self._url_host is None:
            bare = self.host.strip("[]")
            try:
                wildcard = ipaddress.ip_address(bare).is_unspecified
            except ValueError:
                wildcard = False
            if wildcard:
                name = ""
                with contextlib.suppress(OSError):
                    name = socket.getfqdn()
                if not name or is_loopback_literal(name) or name.lower().startswith("localhost"):
                    name = socket.gethostname() or bare
                bare = name
            self._url_host = f"[{bare}]" if ":" in bare else bare
        return self._url_host

    def _url(self, token: str) -> str:
        return f"http://{self._host_in_url()}:{self.port}/?{urlencode({'token': token})}"

    @property
    def masked_url(self) -> str:
        """The page's URL with the token masked (``?token=…``): for logs and reprs.

        Only :attr:`url` / :attr:`urls` carry the tokens, to be handed to the raters.
        """
        return f"http://{self._host_in_url()}:{self.port}/?token=…"

    @property
    def url(self) -> str:
        """The page's URL with :attr:`token` (after :meth:`start`, with the real port)."""
        return self._url(self.token)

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
        sock = listen(self.host, self.port)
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
        # never the token: a log file would keep a credential that works again
        logger.info("rating page at %s (%d rater(s))", self.masked_url, len(self._raters))
        return self.url

    def close(self) -> None:
        """Stop serving (waits up to a few seconds for the thread).

        A temporary media folder (made because neither ``media_dir`` nor a store file
        was given) is removed with its videos, as the in-memory answers go with it.
        """
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._socket is not None:
            with contextlib.suppress(OSError):
                self._socket.close()
        self._server = self._thread = self._socket = None
        if self._temporary_media:
            shutil.rmtree(self.media_dir, ignore_errors=True)

    def use_store(self, store: RatingStore) -> None:
        """Serve ``store`` (a :class:`WebOracle` attached to a learner's store).

        A server with a temporary media folder (no ``media_dir``, no store file)
        moves to the store's :func:`default_media_dir`, which :meth:`close` keeps:
        the stored answers name the videos in it. Videos already in the temporary
        folder are moved along (an existing file of the same name is kept).
        """
        self.store = store
        if not self._temporary_media or not isinstance(store.path, Path):
            return
        old = self.media_dir
        new = default_media_dir(store)
        new.mkdir(parents=True, exist_ok=True)
        if old.is_dir():
            for item in old.iterdir():
                if item.is_file() and not (new / item.name).exists():
                    shutil.move(str(item), new / item.name)
        self.media_dir = new
        self._temporary_media = False
        if self._cleanup is not None:
            self._cleanup()  # removes the temporary folder now, and not again
            self._cleanup = None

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
        return _media_url_of(self.media_dir.resolve(), path)  # relative paths: inside root

    def _video_url(self, run_id: str, video: str, root: Path) -> str | None:
        """URL of the video ``video`` of a rating of run ``run_id``, or None.

        With a session (a :class:`WebOracle`) the media folder is that of the store's
        run only: another run's rating gets no link (a video of the same name there
        is this run's, not its own). Browsing (``arl ui``), the folder holds one
        subfolder per run: ``<run_id>/<video>`` first, then ``<video>`` itself.
        ``root``: the media folder, resolved once per listing.
        """
        if self.session is not None:
            own = self.store is not None and run_id == self.store.run_id
            return _media_url_of(root, video) if own else None
        return _media_url_of(root, Path(run_id) / video) or _media_url_of(root, video)

    def _record_json(self, record: RatingRecord, root: Path) -> dict[str, Any]:
        video = record.metadata.get("video") if isinstance(record.metadata, dict) else None
        url = None
        if isinstance(video, str) and video:
            url = self._video_url(record.run_id, video, root)
        return {
            "id": record.id,
            "run_id": record.run_id,
            "episode_id": record.episode_id,
            "rating": record.rating,
            "rater": record.rater,
            "time": record.time,
            "time_text": _time_text(record.time),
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
        """The rows of the ratings listing (``/api/ratings``, ``/ratings``) of ``run``.

        The media folder is resolved once here, not once per row and candidate.
        """
        if self.store is None:
            return []
        records = self.store.records(self._selected_run(run), with_steps=False)
        root = self.media_dir.resolve()
        return [self._record_json(r, root) for r in records]

    @staticmethod
    def _supplied_token(request: Request) -> str:
        supplied = request.query_params.get("token") or request.headers.get("x-arl-token")
        auth = request.headers.get("authorization", "")
        if not supplied and auth.lower().startswith("bearer "):
            supplied = auth[7:].strip()
        return supplied or ""

    def _rater_of(self, supplied: str) -> str | None:
        """The rater whose token ``supplied`` is (constant time over all raters), or None."""
        if not supplied:
            return None
        given = supplied.encode("utf-8", errors="surrogatepass")
        found = None
        for name, token in self._raters.items():  # no early exit: same time for every token
            if secrets.compare_digest(given, token.encode("utf-8")):
                found = name
        return found

    def _stranger(self, supplied: str) -> str | None:
        """The name of a store rater whose token this is but who is not asked here."""
        lookup = getattr(self.store, "rater_for_token", None)
        if not supplied or lookup is None:
            return None
        try:
            name = lookup(supplied)
        except Exception:  # a closed or broken store: the token is just unknown (401)
            logger.debug("rater_for_token failed", exc_info=True)
            return None
        return name if isinstance(name, str) else None

    def _authorised(self, request: Request) -> bool:
        """Whether the request carries the token of one of :attr:`raters`."""
        return self._rater_of(self._supplied_token(request)) is not None

    def _host_ok(self, request: Request) -> bool:
        """A loopback server answers only Host headers naming a loopback host (no DNS)
        or its configured ``host`` itself, so that the URL it printed opens.

        The configured name was checked to resolve only to loopback addresses when the
        server was built; a DNS-rebinding page sends its own host name, which is
        neither, and gets 403.
        """
        if not self.loopback:
            return True
        host = request.headers.get("host", "")
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host[1:].split("]")[0]
        return is_loopback_literal(name) or (
            bool(name) and name.lower() == self.host.strip("[]").lower()
        )

    # ------------------------------------------------------------- the app
    def _page(self, request: Request, template: str, **context: Any) -> HTMLResponse:
        token = request.state.token
        html = self._templates.get_template(template).render(
            title=self.title,
            token=token,
            token_q=urlencode({"token": token}),
            rater=request.state.rater,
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
        app.add_middleware(BodyLimit, limit=lambda: server.max_body_bytes)

        @app.middleware("http")
        async def guard(request: Request, call_next: Callable[..., Any]) -> Response:
            supplied = server._supplied_token(request)
            host_ok = server._host_ok(request)
            rater = server._rater_of(supplied) if host_ok else None
            if not host_ok:
                response: Response = JSONResponse(
                    {"detail": "this server only answers requests addressed to localhost"},
                    status_code=403,
                )
            elif rater is None and (stranger := server._stranger(supplied)) is not None:
                response = JSONResponse(
                    {
                        "detail": f"rater {stranger!r} is not one of the raters of this page; "
                        "open the URL the training run printed for you"
                    },
                    status_code=403,
                )
            elif rater is None:
                response = JSONResponse(
                    {
                        "detail": "missing or wrong token: open the URL (with ?token=...) "
                        "that the training run printed"
                    },
                    status_code=401,
                )
            else:
                request.state.rater = rater
                request.state.token = server._raters[rater]
                response = await call_next(request)
            for key, value in SECURITY_HEADERS.items():
                response.headers.setdefault(key, value)
            return response

        def answer(call: Callable[[], tuple[int, Any]]) -> JSONResponse:
            status, body = call()
            return JSONResponse(body, status_code=status)

        def bad_query_id(payload: Mapping[str, Any]) -> JSONResponse | None:
            """The 422 for a missing or non-string ``query_id`` (None: it is text)."""
            problem = query_id_problem(payload.get("query_id", NO_QUERY_ID))
            return None if problem is None else JSONResponse({"detail": problem}, 422)

        @app.get("/", response_class=HTMLResponse)
        def index(request: Request, run: str | None = None) -> HTMLResponse:
            if server.session is None:
                return ratings_page(request, run)
            return server._page(request, "rate.html", config=server.session.config())

        @app.get("/ratings", response_class=HTMLResponse)
        def ratings_page(request: Request, run: str | None = None) -> HTMLResponse:
            runs = server.store.runs() if server.store is not None else []
            selected = server._selected_run(run)
            return server._page(
                request,
                "ratings.html",
                ratings=server._ratings(run),
                runs=runs,
                selected=selected,
                store_path=str(server.store.path) if server.store is not None else None,
                export_q=urlencode({"token": request.state.token, "run": selected or "all"}),
            )

        @app.get("/api/state")
        def api_state(request: Request) -> JSONResponse:
            if server.session is None:
                return JSONResponse({"status": "browse", "kind": None, "query": None})
            return JSONResponse(server.session.state(request.state.rater))

        @app.post("/api/rate")
        def api_rate(request: Request, payload: Any = Body(None)) -> JSONResponse:  # noqa: B008
            session = server.session
            if session is None:
                return JSONResponse({"detail": "no episode is waiting for a rating"}, 409)
            if not isinstance(payload, Mapping):
                return JSONResponse(
                    {"detail": 'expected a JSON object {"query_id": ..., "rating": number}'}, 422
                )
            if (refused := bad_query_id(payload)) is not None:
                return refused
            query_id, rating = payload["query_id"], payload.get("rating")
            return answer(lambda: session.submit(query_id, rating, request.state.rater))

        @app.post("/api/compare")
        def api_compare(request: Request, payload: Any = Body(None)) -> JSONResponse:  # noqa: B008
            session = server.session
            if session is None:
                return JSONResponse({"detail": "no comparison is waiting for an answer"}, 409)
            if not isinstance(payload, Mapping) or "label" not in payload:
                return JSONResponse(
                    {
                        "detail": "label: expected a JSON object "
                        '{"query_id": ..., "label": 1.0 | 0.0 | 0.5} (skip: /api/skip)'
                    },
                    422,
                )
            if (refused := bad_query_id(payload)) is not None:
                return refused
            query_id, label = payload["query_id"], payload.get("label")
            return answer(lambda: session.submit_comparison(query_id, label, request.state.rater))

        @app.post("/api/skip")
        def api_skip(request: Request, payload: Any = Body(None)) -> JSONResponse:  # noqa: B008
            session = server.session
            if session is None:
                return JSONResponse({"detail": "no episode is waiting for a rating"}, 409)
            if not isinstance(payload, Mapping):
                return JSONResponse({"detail": 'expected a JSON object {"query_id": ...}'}, 422)
            if (refused := bad_query_id(payload)) is not None:
                return refused
            query_id = payload["query_id"]
            return answer(lambda: session.skip(query_id, request.state.rater))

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
            return Response(
                text,
                media_type="text/csv; charset=utf-8",
                headers={"Content-Disposition": _attachment(f"ratings-{selected}.csv")},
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
            target = resolve_media(root, name)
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
