"""The rating page as a small multi-user web service: its URLs, tokens, hosts and answers.

Every test talks to a real server on 127.0.0.1 (port 0) over HTTP (``http.client``),
as a rater's browser would: the URL the server prints opens the page (a loopback host
name, ``[::1]``, a wildcard bind), tokens stay out of reprs and logs and unusable ones
are refused up front, an episode the store would refuse is never shown, a malformed
or unknown ``query_id`` is told apart from a late answer, and a rater resending their
own saved answer is told it is saved (nothing is stored twice).
"""

from __future__ import annotations

import contextlib
import http.client
import json
import logging
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from arl_wrappers import Episode, RatingStore  # noqa: E402
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError  # noqa: E402
from arl_wrappers.ui import RatingServer, WebOracle  # noqa: E402
from arl_wrappers.ui import server as server_module  # noqa: E402
from arl_wrappers.ui._http import is_loopback_host, is_loopback_literal  # noqa: E402


# --------------------------------------------------------------------- helpers
def call(
    port: int,
    path: str,
    body: Any = None,
    *,
    token: str | None = None,
    host: str | None = None,
) -> tuple[int, Any]:
    """One request to 127.0.0.1:``port`` (POST with a JSON ``body``, else GET).

    ``host``: the Host header to send (default ``127.0.0.1:port``). Returns the status
    and the JSON body (the text when it is not JSON).
    """
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    method = "GET" if body is None else "POST"
    conn.putrequest(method, path, skip_host=True)
    conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
    if token is not None:
        conn.putheader("X-ARL-Token", token)
    data = None if body is None else json.dumps(body).encode()
    if data is not None:
        conn.putheader("Content-Type", "application/json")
        conn.putheader("Content-Length", str(len(data)))
    conn.endheaders(data)
    resp = conn.getresponse()
    text = resp.read().decode("utf-8", "replace")
    conn.close()
    try:
        return resp.status, json.loads(text)
    except ValueError:
        return resp.status, text


def path_of(url: str) -> str:
    """``/?token=...`` of a printed URL."""
    parts = urlsplit(url)
    return f"{parts.path}?{parts.query}"


def episode(eid: str, d: int = 2) -> Episode:
    return Episode(outcome=np.arange(d, dtype=float), episode_id=eid)


class Asking:
    """``oracle.rate(...)`` / ``oracle.compare(...)`` in a thread (the training run)."""

    def __init__(self, oracle: WebOracle, *episodes: Episode) -> None:
        self.result: list[Any] = []
        self.error: list[BaseException] = []

        def run() -> None:
            try:
                if len(episodes) == 1:
                    self.result.append(oracle.rate(episodes[0]))
                else:
                    self.result.append(oracle.compare(*episodes))
            except BaseException as exc:  # surfaced in the test thread
                self.error.append(exc)

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def value(self, timeout: float = 10.0) -> Any:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "rate()/compare() did not return"
        if self.error:
            raise self.error[0]
        return self.result[0]


def wait_for_query(oracle: WebOracle, timeout: float = 20.0) -> dict[str, Any]:
    """The query on the page (``/api/state``), once there."""
    token = next(iter(oracle.tokens.values()))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, state = call(oracle.server.port, "/api/state", token=token)
        assert status == 200, state
        if state["query"] is not None:
            return state["query"]
        time.sleep(0.02)
    raise AssertionError("no query was put on the page")


@pytest.fixture
def store(tmp_path: Path) -> Iterator[RatingStore]:
    s = RatingStore(tmp_path / "r.db", run_id="svc", outcome_dim=2)
    yield s
    s.close()


@pytest.fixture
def oracle(store: RatingStore, tmp_path: Path) -> Iterator[WebOracle]:
    o = WebOracle(
        store,
        rating_range=(0, 100),
        raters=["ann", "bo"],
        renderer=lambda ep: None,
        media_dir=tmp_path / "media",
        print_fn=None,
        timeout=30,
    )
    o.start()
    yield o
    o.close()


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


# ------------------------------------------------- 1. a loopback host by name
def test_a_loopback_host_name_opens_the_url_it_printed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``host`` a name resolving only to loopback (here faked: no DNS in tests) is
    accepted, and its printed URL opens (200); other names still get 403."""
    name = "rater-box.test"
    real_check, real_create = server_module.is_loopback_host, socket.create_server
    monkeypatch.setattr(server_module, "is_loopback_host", lambda h: h == name or real_check(h))

    def create_server(address: tuple[str, int], **kwargs: Any) -> socket.socket:
        if address[0] == name:  # what the name resolves to
            return real_create(("127.0.0.1", address[1]), family=socket.AF_INET)
        return real_create(address, **kwargs)

    monkeypatch.setattr(server_module.socket, "create_server", create_server)
    srv = RatingServer(host=name)  # no allow_remote: the name is loopback
    try:
        url = srv.start()
        assert url.startswith(f"http://{name}:{srv.port}/?token=")
        host = urlsplit(url).netloc
        status, page = call(srv.port, path_of(url), host=host)
        assert status == 200 and "Ratings" in page
        assert call(srv.port, path_of(url), host=host.upper())[0] == 200
        # DNS rebinding: a page of another name (resolving to 127.0.0.1) is refused
        for other in (f"evil.test:{srv.port}", f"{name}.evil.test:{srv.port}", ""):
            status, reply = call(srv.port, path_of(url), host=other)
            assert status == 403 and "localhost" in reply["detail"], other
    finally:
        srv.close()


def test_the_machines_own_loopback_name_opens_its_url() -> None:
    """The same with a real name from /etc/hosts (skipped where there is none)."""
    name = socket.gethostname()
    resolved: set[str] = set()
    with contextlib.suppress(OSError):
        resolved = {i[4][0] for i in socket.getaddrinfo(name, None, socket.AF_INET)}
    if is_loopback_literal(name) or not resolved or not is_loopback_host(name):
        pytest.skip(f"the host name {name!r} does not resolve only to 127.0.0.1 here")
    srv = RatingServer(host=name)
    try:
        url = srv.start()
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200
    finally:
        srv.close()


# --------------------------------------- 2. episodes the store would refuse
def test_an_episode_of_another_outcome_size_is_refused_before_it_is_shown(
    tmp_path: Path,
) -> None:
    rendered: list[str] = []

    def renderer(ep: Episode) -> None:
        rendered.append(str(ep.episode_id))

    store = RatingStore(tmp_path / "d.db", run_id="run1")
    store.add_episode(episode("old", d=3), 5.0, rater="ann")  # the run's outcome_dim: 3
    oracle = WebOracle(
        store, raters=["ann"], renderer=renderer, print_fn=None, timeout=2, media_dir=tmp_path
    )
    oracle.start()
    ann = oracle.tokens["ann"]
    try:
        with pytest.raises(ShapeError, match=r"^episode: outcome: expected 3 entries .*'run1'"):
            oracle.rate(episode("e4", d=4))
        with pytest.raises(ShapeError, match=r"^episode_a: outcome: expected 3 entries"):
            oracle.compare(episode("a4", d=4), episode("b4", d=4))
        with pytest.raises(ShapeError, match=r"^episode_b: outcome: expected 3 entries"):
            oracle.compare(episode("a3", d=3), episode("b4", d=4))
        steps = np.ones((2, 2))
        lone = Episode(outcome=np.zeros(3), episode_id="s", steps=steps)
        with pytest.raises(ValueRangeError, match=r"^episode_b: steps: expected step features"):
            oracle.compare(lone, episode("b3", d=3))
        assert rendered == []  # nothing rendered, nothing shown
        status, state = call(oracle.server.port, "/api/state", token=ann)
        assert status == 200 and state["query"] is None
        assert state["progress"]["queries"] == 0
        # an episode of the run's size is asked and stored as before
        job = Asking(oracle, episode("e3", d=3))
        q = wait_for_query(oracle)
        status, reply = call(
            oracle.server.port, "/api/rate", {"query_id": q["id"], "rating": 50}, token=ann
        )
        assert (status, reply["status"]) == (200, "saved")
        assert job.value() == 50.0 and rendered == ["e3"]
        assert [r.episode_id for r in store.records()] == ["old", "e3"]
    finally:
        oracle.close()
        store.close()


def test_a_declared_outcome_dim_is_checked_on_an_empty_run(
    oracle: WebOracle, store: RatingStore
) -> None:
    oracle.timeout = 2.0  # (a query that is put on the page would wait this long)
    with pytest.raises(ShapeError, match=r"^episode: outcome: expected 2 entries"):
        oracle.rate(episode("e5", d=5))
    status, state = call(oracle.server.port, "/api/state", token=oracle.tokens["ann"])
    assert status == 200 and state["query"] is None and len(store) == 0


# ------------------------------------------------ 3. tokens in reprs and logs
def test_tokens_stay_out_of_the_repr_and_the_log(
    store: RatingStore, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    lines: list[str] = []
    oracle = WebOracle(
        store,
        raters=["ann", "bo"],
        renderer=lambda ep: None,
        media_dir=tmp_path,
        print_fn=lines.append,
    )
    try:
        with caplog.at_level(logging.INFO, logger="arl_wrappers"):
            oracle.start()
        tokens = oracle.tokens
        assert tokens["ann"] not in repr(oracle) and tokens["bo"] not in repr(oracle)
        assert f"127.0.0.1:{oracle.server.port}/?token=…" in repr(oracle)
        logged = caplog.text
        assert "rating page at" in logged and "?token=…" in logged
        assert not any(t in logged for t in tokens.values()), logged
        # only print_fn gets the URLs with the tokens, and they open the page
        assert lines == [f"Rating page for {r}: {oracle.urls[r]}" for r in ("ann", "bo")]
        for rater, url in oracle.urls.items():
            assert tokens[rater] in url
            assert call(oracle.server.port, path_of(url))[0] == 200
    finally:
        oracle.close()


# ------------------------------------------------------- 4. unusable tokens
@pytest.mark.parametrize(
    "token",
    [
        "  my-secret-token-123  ",
        "my-secret-token-123\n",
        "geheimes-passwort-für-alle",
        "a token with spaces inside",
        "tab\tinside-the-token-0123",
    ],
)
def test_a_token_the_page_cannot_send_is_refused(token: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"^token: expected printable ASCII") as info:
        RatingServer(token=token)
    assert token.strip() not in str(info.value)  # the message never repeats the token
    with pytest.raises(ConfigurationError, match=r"^token: .*\(rater 'bo'\)"):
        RatingServer(raters={"ann": "a" * 20, "bo": token})
    with pytest.raises(ConfigurationError, match=r"^token: expected printable ASCII"):
        WebOracle(token=token, renderer=lambda ep: None, print_fn=None, media_dir=tmp_path)


def test_a_printable_token_works_in_the_header_the_page_sends() -> None:
    token = "Fixed~Token!0123456789"
    with RatingServer(token=token) as srv:
        assert call(srv.port, "/api/state", token=token)[0] == 200
        assert call(srv.port, "/?" + urlsplit(srv.url).query)[0] == 200


# ------------------------------------------------------------- 5. [::1]
@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback here")
@pytest.mark.parametrize("host", ["[::1]", "::1"])
def test_a_bracketed_ipv6_host_prints_a_url_that_opens(host: str) -> None:
    with RatingServer(host=host) as srv:
        assert srv.url.startswith(f"http://[::1]:{srv.port}/?token=")
        assert srv.masked_url == f"http://[::1]:{srv.port}/?token=…"
        with urllib.request.urlopen(srv.url, timeout=10) as resp:
            assert resp.status == 200


# ------------------------------------------------------------- 6. query_id
@pytest.mark.parametrize(
    "body, got",
    [
        ({}, "got none"),
        ({"query_id": None}, "got null"),
        ({"query_id": 12345}, "got 12345"),
        ({"query_id": ""}, "got an empty string"),
        ({"query_id": ["x"]}, "got a list"),
        ({"query_id": {"id": "x"}}, "got a dict"),
    ],
)
def test_a_missing_or_non_text_query_id_is_a_422_naming_it(
    oracle: WebOracle, store: RatingStore, body: dict[str, Any], got: str
) -> None:
    port, ann = oracle.server.port, oracle.tokens["ann"]
    job = Asking(oracle, episode("e1"))
    q = wait_for_query(oracle)
    for path, extra in (("/api/rate", {"rating": 5}), ("/api/skip", {})):
        status, reply = call(port, path, {**body, **extra}, token=ann)
        assert status == 422, (path, reply)
        assert reply["detail"].startswith("query_id: expected the id of the waiting query")
        assert got in reply["detail"], reply
    assert wait_for_query(oracle)["id"] == q["id"]  # still waiting
    assert call(port, "/api/rate", {"query_id": q["id"], "rating": 5}, token=ann)[0] == 200
    assert job.value() == 5.0 and len(store) == 1
    # the oracle's own entry points refuse the same (not a crash, not a 409)
    status, reply = oracle.submit(None, 5, "ann")  # type: ignore[arg-type]
    assert status == 422 and reply["detail"].startswith("query_id:")


def test_a_comparison_without_a_text_query_id_is_a_422(oracle: WebOracle) -> None:
    port, ann = oracle.server.port, oracle.tokens["ann"]
    job = Asking(oracle, episode("a"), episode("b"))
    q = wait_for_query(oracle)
    for body in ({"label": 1}, {"query_id": 7, "label": 1}, {"query_id": [q["id"]], "label": 1}):
        status, reply = call(port, "/api/compare", body, token=ann)
        assert status == 422 and reply["detail"].startswith("query_id:"), reply
    assert call(port, "/api/skip", {"query_id": q["id"]}, token=ann)[0] == 200
    assert job.value() is None


def test_an_id_the_page_never_issued_is_a_404_and_an_old_one_a_409(
    oracle: WebOracle, store: RatingStore
) -> None:
    port, ann, bo = oracle.server.port, oracle.tokens["ann"], oracle.tokens["bo"]
    ids = []
    for k in range(3):
        job = Asking(oracle, episode(f"e{k}"))
        q = wait_for_query(oracle)
        ids.append(q["id"])
        for path, extra in (("/api/rate", {"rating": 5}), ("/api/skip", {})):
            status, reply = call(port, path, {"query_id": "not-an-id", **extra}, token=ann)
            assert status == 404, (path, reply)
            assert reply["detail"].startswith("query_id: unknown query"), reply
        assert wait_for_query(oracle)["id"] == q["id"]  # the query still waits
        assert call(port, "/api/rate", {"query_id": q["id"], "rating": k}, token=ann)[0] == 200
        assert job.value() == float(k)
    # ids the page issued that finished: 409, whether the last one or older ones
    status, reply = call(port, "/api/rate", {"query_id": ids[-1], "rating": 9}, token=bo)
    assert status == 409 and "already answered by ann" in reply["detail"], reply
    for qid in ids[:-1]:
        for path, extra in (("/api/rate", {"rating": 9}), ("/api/skip", {})):
            status, reply = call(port, path, {"query_id": qid, **extra}, token=bo)
            assert status == 409, (path, reply)
            assert reply["detail"].startswith("this query is no longer waiting"), reply
    assert [r.rating for r in store.records()] == [0.0, 1.0, 2.0]


# ------------------------------------------------- 7. one's own answer again
def test_a_rater_resending_their_saved_rating_is_told_it_is_saved(
    oracle: WebOracle, store: RatingStore
) -> None:
    port, ann, bo = oracle.server.port, oracle.tokens["ann"], oracle.tokens["bo"]
    job = Asking(oracle, episode("e1"))
    q = wait_for_query(oracle)
    first = call(port, "/api/rate", {"query_id": q["id"], "rating": 42}, token=ann)
    assert first[0] == 200 and first[1]["status"] == "saved"
    assert job.value() == 42.0
    # a retry after a lost response, a second tab: the same answer again
    status, reply = call(port, "/api/rate", {"query_id": q["id"], "rating": 42}, token=ann)
    assert status == 409 and reply["saved"] is True and reply["duplicate"] is True
    assert reply["yours"] is True and reply["record_id"] == first[1]["record_id"]
    assert reply["detail"].startswith("you already answered this episode: your rating 42 is saved")
    assert (reply["episode_id"], reply["rating"]) == ("e1", 42.0)
    # another value from her: her first answer stands, this one is not stored
    status, reply = call(port, "/api/rate", {"query_id": q["id"], "rating": 57}, token=ann)
    assert status == 409 and reply["saved"] is True and reply["duplicate"] is False
    assert "already answered by ann (you): your rating 42 is saved" in reply["detail"]
    assert "57 was not stored" in reply["detail"]
    # a skip from her after her answer: her answer stands
    status, reply = call(port, "/api/skip", {"query_id": q["id"]}, token=ann)
    assert status == 409 and reply["saved"] is True and "it was not skipped" in reply["detail"]
    # another rater is told who answered, not that their answer is saved
    status, reply = call(port, "/api/rate", {"query_id": q["id"], "rating": 42}, token=bo)
    assert status == 409 and "already answered by ann" in reply["detail"]
    assert "saved" not in reply and "yours" not in reply
    assert [(r.rater, r.rating) for r in store.records()] == [("ann", 42.0)]  # once


def test_a_rater_resending_their_saved_comparison_is_told_it_is_saved(
    oracle: WebOracle, store: RatingStore
) -> None:
    port, bo = oracle.server.port, oracle.tokens["bo"]
    job = Asking(oracle, episode("a"), episode("b"))
    q = wait_for_query(oracle)
    assert call(port, "/api/compare", {"query_id": q["id"], "label": 1}, token=bo)[0] == 200
    assert job.value() == 1.0
    status, reply = call(port, "/api/compare", {"query_id": q["id"], "label": 1}, token=bo)
    assert status == 409 and reply["saved"] is True and reply["duplicate"] is True
    assert "your answer “A better” is saved" in reply["detail"]
    assert (reply["episode_a"], reply["episode_b"], reply["label"]) == ("a", "b", 1.0)
    assert [(c.rater, c.label) for c in store.comparisons()] == [("bo", 1.0)]
    # a skip resent by the rater who skipped: "you already skipped"
    job = Asking(oracle, episode("c"))
    q = wait_for_query(oracle)
    assert call(port, "/api/skip", {"query_id": q["id"]}, token=bo)[0] == 200
    assert job.value() is None
    status, reply = call(port, "/api/skip", {"query_id": q["id"]}, token=bo)
    assert status == 409 and reply["yours"] is True
    assert reply["detail"].startswith("you already skipped this episode")
    assert len(store) == 0


def test_the_page_shows_a_resent_own_answer_as_saved(oracle: WebOracle) -> None:
    """In headless Chromium: the page's answer reaches the server twice (its response
    lost, then resent); the page says the rating is saved, not "Not saved"."""
    sync_api = pytest.importorskip("playwright.sync_api")
    from _browser import CHROMIUM, CHROMIUM_ARGS

    if not Path(CHROMIUM).exists():
        pytest.skip("needs chromium (apt-get install chromium)")
    job = Asking(oracle, episode("e1"))
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()

            def twice(route: Any) -> None:
                route.fetch()  # stored; its response never reaches the page
                route.fulfill(response=route.fetch())  # the resend's answer

            page.route("**/api/rate", twice)
            page.goto(oracle.urls["ann"])
            page.wait_for_selector("#query:not([hidden])", timeout=60_000)
            page.fill("#rating-number", "42")
            page.click("#submit")
            page.wait_for_function(
                "() => document.getElementById('confirm').textContent !== ''", timeout=30_000
            )
            text = page.text_content("#confirm") or ""
        finally:
            browser.close()
    assert job.value() == 42.0
    assert text.startswith("You already answered this episode: your rating 42 is saved"), text
    assert "Not saved" not in text
    assert [(r.rater, r.rating) for r in oracle.store.records()] == [("ann", 42.0)]


# ------------------------------------------------------- 8. a wildcard bind
@pytest.mark.parametrize(
    "fqdn, expected", [("rater-box.example.org", "rater-box.example.org"), ("localhost", "vm")]
)
def test_a_wildcard_bind_prints_the_machines_name(
    monkeypatch: pytest.MonkeyPatch, fqdn: str, expected: str
) -> None:
    monkeypatch.setattr(server_module.socket, "getfqdn", lambda *a: fqdn)
    monkeypatch.setattr(server_module.socket, "gethostname", lambda: "vm")
    srv = RatingServer(host="0.0.0.0", allow_remote=True)
    try:
        url = srv.start()
        assert url.startswith(f"http://{expected}:{srv.port}/?token=")
        assert "0.0.0.0" not in url and "0.0.0.0" not in srv.masked_url
        # a rater opening that URL reaches the page (any Host: the bind is remote)
        status, page = call(srv.port, path_of(url), host=f"{expected}:{srv.port}")
        assert status == 200 and "Ratings" in page
    finally:
        srv.close()


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 here")
def test_an_ipv6_wildcard_bind_prints_the_machines_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(server_module.socket, "getfqdn", lambda *a: "rater-box.example.org")
    srv = RatingServer(host="::", allow_remote=True)
    assert srv.url.startswith("http://rater-box.example.org:0/?token=")
    assert "[::]" not in srv.url


def test_an_answer_saved_just_before_ctrl_c_is_handed_to_the_retry_not_asked_again(
    oracle: WebOracle, store: RatingStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The page commits ann's rating, then the operator's Ctrl-C reaches rate() before
    it returns: the retry of the same question returns that rating at once (nothing
    shown, nothing stored again); a different question is asked as usual."""
    port, ann = oracle.server.port, oracle.tokens["ann"]
    real_wait = oracle._wait

    def wait_then_ctrl_c(pending: Any) -> None:
        real_wait(pending)
        raise KeyboardInterrupt

    monkeypatch.setattr(oracle, "_wait", wait_then_ctrl_c)
    job = Asking(oracle, episode("e1"))
    q = wait_for_query(oracle)
    assert call(port, "/api/rate", {"query_id": q["id"], "rating": 42}, token=ann)[0] == 200
    with pytest.raises(KeyboardInterrupt):
        job.value()
    monkeypatch.setattr(oracle, "_wait", real_wait)
    assert oracle.rate(episode("e1")) == 42.0  # returned without being shown again
    assert oracle.last_rater == "ann" and oracle.state()["query"] is None
    assert [(r.episode_id, r.rating) for r in store.records()] == [("e1", 42.0)]
    # kept for that one question only: the next one is asked on the page
    job = Asking(oracle, episode("e1"))
    q = wait_for_query(oracle)
    assert call(port, "/api/rate", {"query_id": q["id"], "rating": 7}, token=ann)[0] == 200
    assert job.value() == 7.0 and len(store.records()) == 2
