"""WebOracle.compare and several raters: the comparison API of the rating page.

Over real HTTP (the server runs in its thread, as in training): a comparison label
is validated server-side, committed before the page is answered, stored once (the
first valid answer wins, later ones get 409), with the name of the rater whose
token the request carried. Also: the option groups of ``WebOracle``, and a
``Pendulum-v1`` replay rendered through the page's renderer (needs pygame).
"""

from __future__ import annotations

import http.client
import importlib.util
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from arl_wrappers import Episode, RatingStore, Replay, Trajectory  # noqa: E402
from arl_wrappers.errors import ConfigurationError, StoreError  # noqa: E402
from arl_wrappers.ui import (  # noqa: E402
    EpisodeRenderer,
    RatingServer,
    RendererOptions,
    ServerOptions,
    WebOracle,
)


# --------------------------------------------------------------------- helpers
def request(
    port: int, path: str, body: Any = None, *, token: str | None = None, raw: bytes | None = None
) -> tuple[int, dict[str, Any]]:
    """One JSON request (POST when there is a body); (status, decoded JSON)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    headers = {"X-ARL-Token": token} if token is not None else {}
    data = raw
    if body is not None:
        data = json.dumps(body).encode()
    if data is not None:
        headers["Content-Type"] = "application/json"
    conn.request("POST" if data is not None else "GET", path, body=data, headers=headers)
    resp = conn.getresponse()
    out = resp.read()
    conn.close()
    return resp.status, json.loads(out) if out else {}


def wait_for(oracle: WebOracle, kind: str, token: str | None = None) -> dict[str, Any]:
    """The query of ``kind`` waiting on the page (polls /api/state like the page)."""
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        _, state = request(oracle.server.port, "/api/state", token=token or oracle.token)
        if state["query"] is not None:
            assert state["kind"] == state["query"]["kind"] == kind
            return state["query"]
        time.sleep(0.02)
    raise AssertionError(f"no {kind} was queued on the page")


class Asking:
    """``oracle.compare(a, b)`` (or ``rate``) in a thread, as the learner calls it."""

    def __init__(self, oracle: WebOracle, *episodes: Episode, **kwargs: Any) -> None:
        call = oracle.compare if len(episodes) == 2 else oracle.rate
        self.result: list[Any] = []
        self.thread = threading.Thread(
            target=lambda: self.result.append(call(*episodes, **kwargs)), daemon=True
        )
        self.thread.start()

    def value(self, timeout: float = 10.0) -> Any:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "compare()/rate() did not return"
        return self.result[0]


def pair(k: int) -> tuple[Episode, Episode]:
    return (
        Episode(outcome=[0.1 * k, 1.0], episode_id=f"a{k}", true_return=float(k)),
        Episode(outcome=[-0.1 * k, 2.0], episode_id=f"b{k}"),
    )


@pytest.fixture
def store(tmp_path: Path) -> Iterator[RatingStore]:
    s = RatingStore(tmp_path / "c.db", run_id="cmp", outcome_dim=2)
    yield s
    s.close()


@pytest.fixture
def oracle(store: RatingStore, tmp_path: Path) -> Iterator[WebOracle]:
    lines: list[str] = []
    o = WebOracle(
        store,
        rating_range=(0, 10),
        raters=["ann", "bo"],
        print_fn=lines.append,
        timeout=30,
        media_dir=tmp_path / "media",
    )
    o.start()
    o.lines = lines  # type: ignore[attr-defined]
    yield o
    o.close()


# -------------------------------------------------------------------- compare
def test_label_is_committed_before_the_page_is_answered(
    oracle: WebOracle, store: RatingStore, tmp_path: Path
) -> None:
    port, tokens = oracle.server.port, oracle.tokens
    a, b = pair(1)
    job = Asking(oracle, a, b, metadata={"score": 0.75})
    q = wait_for(oracle, "comparison")
    assert (q["a"]["episode_id"], q["b"]["episode_id"]) == ("a1", "b1")
    assert [f["value"] for f in q["b"]["outcome"]] == [-0.1, 2.0]
    status, reply = request(
        port, "/api/compare", {"query_id": q["id"], "label": 1}, token=tokens["bo"]
    )
    assert status == 200, reply
    # the answer is committed when the page hears "saved": another connection sees it
    with RatingStore(tmp_path / "c.db", run_id="cmp") as other:
        seen = other.comparisons()
    assert [(c.episode_a, c.episode_b, c.label, c.rater) for c in seen] == [("a1", "b1", 1.0, "bo")]
    assert reply == {
        "status": "saved",
        "episode_a": "a1",
        "episode_b": "b1",
        "label": 1.0,
        "record_id": seen[0].id,
        "rater": "bo",
    }
    assert job.value() == 1.0
    assert oracle.last_comparison == store.comparisons()[0]
    meta = seen[0].metadata
    assert meta["ui"] == "web" and meta["query"] == 1 and meta["score"] == 0.75
    assert meta["true_return_a"] == 1.0 and "seconds_to_answer" in meta
    assert len(store) == 0 and oracle.stores_comparisons and oracle.stores_ratings


class FailingStore(RatingStore):
    """A store whose first comparison write fails (a full disk, say)."""

    fail = True

    def add_comparison_episodes(self, *args: Any, **kwargs: Any) -> Any:
        if self.fail:
            self.fail = False
            raise StoreError("path: cannot write (disk full)")
        return super().add_comparison_episodes(*args, **kwargs)


def test_a_label_the_store_refused_is_not_confirmed(tmp_path: Path) -> None:
    store = FailingStore(tmp_path / "f.db", run_id="f", outcome_dim=2)
    o = WebOracle(store, print_fn=None, timeout=30, media_dir=tmp_path)
    o.start()
    try:
        job = Asking(o, *pair(2))
        q = wait_for(o, "comparison")
        body = {"query_id": q["id"], "label": 0}
        status, reply = request(o.server.port, "/api/compare", body, token=o.token)
        assert status == 500 and "could not be saved" in reply["detail"]
        assert job.thread.is_alive() and store.n_comparisons() == 0  # still waiting
        assert request(o.server.port, "/api/compare", body, token=o.token)[0] == 200
        assert job.value() == 0.0
        assert [(c.label, c.rater) for c in store.comparisons()] == [(0.0, "web")]
    finally:
        o.close()
        store.close()


@pytest.mark.parametrize(
    "label",
    [
        "1",
        "0.5",
        "",
        "a",
        "A better",
        2.0,
        -1,
        0.25,
        1.5,
        10**400,
        True,
        False,
        None,
        [1],
        {"v": 1},
    ],
)
def test_bad_labels_are_refused_naming_label(
    oracle: WebOracle, store: RatingStore, label: Any
) -> None:
    job = Asking(oracle, *pair(3))
    q = wait_for(oracle, "comparison")
    status, reply = request(
        oracle.server.port,
        "/api/compare",
        {"query_id": q["id"], "label": label},
        token=oracle.token,
    )
    assert status == 422, (label, reply)
    assert reply["detail"].startswith("label: expected"), reply
    assert store.n_comparisons() == 0 and job.thread.is_alive()
    assert (
        request(oracle.server.port, "/api/skip", {"query_id": q["id"]}, token=oracle.token)[0]
        == 200
    )
    assert job.value() is None and store.n_comparisons() == 0


def test_non_finite_and_malformed_bodies_are_refused(oracle: WebOracle, store: RatingStore) -> None:
    port, token = oracle.server.port, oracle.token
    job = Asking(oracle, *pair(4))
    q = wait_for(oracle, "comparison")
    for raw in (b"NaN", b"Infinity", b"-Infinity", b"1e999"):
        body = b'{"query_id": "%s", "label": %s}' % (q["id"].encode(), raw)
        status, reply = request(port, "/api/compare", token=token, raw=body)
        assert status == 422 and reply["detail"].startswith("label:"), (raw, reply)
    for raw in (b"not json", b"[1]", b"1", b'{"query_id": "x"}'):
        assert request(port, "/api/compare", token=token, raw=raw)[0] == 422, raw
    assert store.n_comparisons() == 0
    request(port, "/api/skip", {"query_id": q["id"]}, token=token)
    assert job.value() is None


def test_skip_returns_none_and_stores_nothing(oracle: WebOracle, store: RatingStore) -> None:
    port, tokens = oracle.server.port, oracle.tokens
    job = Asking(oracle, *pair(5))
    q = wait_for(oracle, "comparison")
    status, reply = request(port, "/api/skip", {"query_id": q["id"]}, token=tokens["ann"])
    assert (status, reply) == (200, {"status": "skipped", "episode_a": "a5", "episode_b": "b5"})
    assert job.value() is None and oracle.last_rater is None
    # the skip was the answer: a label sent after it is refused, nothing stored
    status, reply = request(
        port, "/api/compare", {"query_id": q["id"], "label": 1}, token=tokens["bo"]
    )
    assert status == 409 and "skipped by ann" in reply["detail"]
    assert store.n_comparisons() == 0 and oracle.last_comparison is None


def test_second_answer_gets_409_and_is_not_stored(oracle: WebOracle, store: RatingStore) -> None:
    port, tokens = oracle.server.port, oracle.tokens
    job = Asking(oracle, *pair(6))
    q = wait_for(oracle, "comparison")
    # a rating posted to a comparison query is refused (and vice versa below)
    status, reply = request(
        port, "/api/rate", {"query_id": q["id"], "rating": 5}, token=tokens["ann"]
    )
    assert status == 409 and "/api/compare" in reply["detail"]
    assert (
        request(port, "/api/compare", {"query_id": q["id"], "label": 0.5}, token=tokens["ann"])[0]
        == 200
    )
    for rater, label in (("bo", 1), ("ann", 0)):
        status, reply = request(
            port, "/api/compare", {"query_id": q["id"], "label": label}, token=tokens[rater]
        )
        assert status == 409, reply
        assert "already answered by ann" in reply["detail"] and "next one" in reply["detail"]
    assert request(port, "/api/skip", {"query_id": q["id"]}, token=tokens["bo"])[0] == 409
    assert job.value() == 0.5
    assert [(c.label, c.rater) for c in store.comparisons()] == [(0.5, "ann")]
    # the rating view goes on as before; a label for a rating is refused
    job = Asking(oracle, Episode(outcome=[0.0, 0.0], episode_id="r"))
    q = wait_for(oracle, "rating")
    assert {"episode_id", "video", "outcome", "prediction"} <= set(q)
    status, reply = request(
        port, "/api/compare", {"query_id": q["id"], "label": 1}, token=tokens["bo"]
    )
    assert status == 409 and "/api/rate" in reply["detail"]
    assert (
        request(port, "/api/rate", {"query_id": q["id"], "rating": 4}, token=tokens["bo"])[0] == 200
    )
    assert job.value() == 4.0
    assert [(r.episode_id, r.rating, r.rater) for r in store.records()] == [("r", 4.0, "bo")]


def _answer_together(
    port: int, query_id: str, tokens: dict[str, str], n: int
) -> list[tuple[int, str]]:
    """``n`` threads post a label to ``query_id`` at the same moment; (status, rater)."""
    barrier = threading.Barrier(n)
    statuses: list[tuple[int, str]] = []

    def answer(i: int) -> None:
        rater = "ann" if i % 2 else "bo"
        body = {"query_id": query_id, "label": [1, 0, 0.5][i % 3]}
        barrier.wait()
        statuses.append((request(port, "/api/compare", body, token=tokens[rater])[0], rater))

    threads = [threading.Thread(target=answer, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    return statuses


def test_simultaneous_answers_store_exactly_one(oracle: WebOracle, store: RatingStore) -> None:
    port, tokens = oracle.server.port, oracle.tokens
    for k in range(3):
        job = Asking(oracle, *pair(10 + k))
        q = wait_for(oracle, "comparison")
        statuses = _answer_together(port, q["id"], tokens, 8)
        codes = sorted(s for s, _ in statuses)
        assert codes == [200] + [409] * 7, codes
        winner = next(r for s, r in statuses if s == 200)
        assert job.value() is not None
        assert store.comparisons()[-1].rater == winner
    assert store.n_comparisons() == 3
    assert len({(c.episode_a, c.episode_b) for c in store.comparisons()}) == 3


# ---------------------------------------------------------------------- raters
def test_each_rater_has_a_token_and_url_and_is_stored_by_name(
    oracle: WebOracle, store: RatingStore
) -> None:
    port, tokens = oracle.server.port, oracle.tokens
    assert oracle.raters == ["ann", "bo"] and store.raters() == ["ann", "bo"]
    # the tokens are the store's (the same in the next run), one URL per rater printed
    assert tokens == {"ann": store.add_rater("ann"), "bo": store.add_rater("bo")}
    assert {store.rater_for_token(t) for t in tokens.values()} == {"ann", "bo"}
    assert oracle.lines == [  # type: ignore[attr-defined]
        f"Rating page for ann: {oracle.urls['ann']}",
        f"Rating page for bo: {oracle.urls['bo']}",
    ]
    assert oracle.urls["bo"].endswith(f"/?token={tokens['bo']}")
    assert oracle.token == tokens["ann"] and oracle.url == oracle.urls["ann"]
    # each rater's page carries their own token (the script and links use it)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", f"/?token={tokens['bo']}")
    page = conn.getresponse().read().decode()
    conn.close()
    assert f'data-token="{tokens["bo"]}"' in page and tokens["ann"] not in page
    assert 'data-rater="bo"' in page and "A better" in page and "B better" in page
    for k, rater in enumerate(["bo", "ann", "bo"]):
        job = Asking(oracle, *pair(20 + k))
        q = wait_for(oracle, "comparison", token=tokens[rater])
        body = {"query_id": q["id"], "label": 1.0}
        assert request(port, "/api/compare", body, token=tokens[rater])[0] == 200
        job.value()
        assert oracle.last_rater == rater  # read by a caller after compare() returns
    assert [c.rater for c in store.comparisons()] == ["bo", "ann", "bo"]
    _, state = request(port, "/api/state", token=tokens["bo"])
    assert state["rater"] == "bo" and state["raters"] == 2
    assert state["progress"]["you"] == 2 and state["progress"]["session_comparisons"] == 3
    assert state["progress"]["stored_comparisons"] == 3
    assert oracle.answers_by_rater == {"ann": 1, "bo": 2}


def test_unknown_tokens_are_refused(oracle: WebOracle, store: RatingStore) -> None:
    port = oracle.server.port
    job = Asking(oracle, *pair(30))
    q = wait_for(oracle, "comparison")
    body = {"query_id": q["id"], "label": 1}
    # a token nobody issued: 401 (as every route); no token at all: 401
    for token in (None, "not-a-token-of-anyone-0123", oracle.token + "x"):
        status, reply = request(port, "/api/compare", body, token=token)
        assert status == 401 and "token" in reply["detail"], token
    # a rater of the store who is not asked on this page: 403, named
    carol = store.add_rater("carol")
    for path, payload in (("/api/compare", body), ("/api/state", None), ("/", None)):
        status, reply = request(port, path, payload, token=carol)
        assert status == 403 and "'carol' is not one of the raters" in reply["detail"], path
    assert store.n_comparisons() == 0 and job.thread.is_alive()
    request(port, "/api/skip", {"query_id": q["id"]}, token=oracle.token)
    assert job.value() is None


def test_raters_without_a_store_and_the_legacy_single_token(tmp_path: Path) -> None:
    lines: list[str] = []
    o = WebOracle(raters=["x", "y", "z"], print_fn=lines.append, timeout=30, media_dir=tmp_path)
    o.start()
    try:
        assert not o.stores_comparisons and not o.stores_ratings
        tokens = o.tokens
        assert len(set(tokens.values())) == 3 and all(len(t) >= 16 for t in tokens.values())
        assert lines == [f"Rating page for {r}: {o.urls[r]}" for r in "xyz"]
        job = Asking(o, *pair(40))
        q = wait_for(o, "comparison", token=tokens["z"])
        status, reply = request(
            o.server.port, "/api/compare", {"query_id": q["id"], "label": 0}, token=tokens["z"]
        )
        assert status == 200 and reply["status"] == "accepted" and reply["rater"] == "z"
        assert job.value() == 0.0 and o.last_comparison is None
    finally:
        o.close()
    # one rater named `name`, with the given token (as before raters=)
    store = RatingStore(":memory:", run_id="legacy", outcome_dim=2)
    legacy = WebOracle(store, token="a-fixed-token-0123456789", name="eve", print_fn=lines.append)
    legacy.start()
    try:
        assert legacy.tokens == {"eve": "a-fixed-token-0123456789"} and legacy.raters == ["eve"]
        assert lines[-1] == f"Rating page: {legacy.url}" and store.raters() == []
        job = Asking(legacy, *pair(41))
        q = wait_for(legacy, "comparison")
        body = {"query_id": q["id"], "label": 0.5}
        assert request(legacy.server.port, "/api/compare", body, token=legacy.token)[0] == 200
        assert job.value() == 0.5
        assert [(c.label, c.rater) for c in store.comparisons()] == [(0.5, "eve")]
    finally:
        legacy.close()
        store.close()


def test_attach_gives_compare_the_learners_store(tmp_path: Path) -> None:
    o = WebOracle(print_fn=None, media_dir=tmp_path)
    assert not o.stores_comparisons
    store = RatingStore(":memory:", run_id="att", outcome_dim=2)

    class Learner:
        model = None
        iteration = 3

    Learner.store = store  # type: ignore[attr-defined]
    o.attach(Learner())
    assert o.stores_comparisons and o.stores_ratings
    o.timeout = 30
    o.start()
    try:
        job = Asking(o, *pair(50))
        q = wait_for(o, "comparison")
        body = {"query_id": q["id"], "label": 1}
        assert request(o.server.port, "/api/compare", body, token=o.token)[0] == 200
        assert job.value() == 1.0
        assert store.comparisons()[0].metadata["iteration"] == 3
    finally:
        o.close()
        store.close()


def test_compare_timeout_and_close(tmp_path: Path) -> None:
    o = WebOracle(print_fn=None, media_dir=tmp_path, timeout=0.3)
    try:
        t0 = time.monotonic()
        assert o.compare(*pair(60)) is None
        assert time.monotonic() - t0 < 5
        o.timeout = None
        job = Asking(o, *pair(61))
        wait_for(o, "comparison")
        o.close()
        assert job.value() is None
    finally:
        o.close()
    with pytest.raises(ConfigurationError, match="^episode_b: expected an arl_wrappers.Episode"):
        WebOracle(print_fn=None, media_dir=tmp_path).compare(pair(0)[0], [1.0, 2.0])  # type: ignore[arg-type]


def test_learner_asks_comparisons_on_the_page(tmp_path: Path) -> None:
    """A learner with query="comparison": each label is committed once (by the oracle)."""
    from arl_wrappers import ActiveRewardLearner, GPRewardModel

    store = RatingStore(tmp_path / "loop.db", run_id="loop", outcome_dim=2)
    o = WebOracle(store, raters=["ann", "bo"], print_fn=None, timeout=60, media_dir=tmp_path)
    learner = ActiveRewardLearner(
        GPRewardModel(outcome_dim=2, seed=0),
        o,
        store=store,
        query="comparison",
        max_queries_per_iteration=2,
    )
    o.attach(learner)
    o.start()
    rng = np.random.default_rng(0)
    episodes = [Episode(outcome=rng.uniform(-1, 1, 2), episode_id=f"it0-{k}") for k in range(6)]
    done: list[Any] = []
    t = threading.Thread(target=lambda: done.append(learner.update(episodes)), daemon=True)
    t.start()
    try:
        for rater, label in (("bo", 1.0), ("ann", 0.5)):
            q = wait_for(o, "comparison", token=o.tokens[rater])
            body = {"query_id": q["id"], "label": label}
            assert request(o.server.port, "/api/compare", body, token=o.tokens[rater])[0] == 200
            deadline = time.monotonic() + 20
            while o.session_comparisons < (1 if rater == "bo" else 2):
                assert time.monotonic() < deadline
                time.sleep(0.01)
        t.join(30)
        assert done and [q.label for q in done[0]] == [1.0, 0.5]
        recs = store.comparisons()
        assert [(c.label, c.rater) for c in recs] == [(1.0, "bo"), (0.5, "ann")]
        assert all(c.metadata["iteration"] == 0 for c in recs)
        assert learner.model.n_comparisons == 2 and len(store) == 0
    finally:
        o.close()
        store.close()


# -------------------------------------------------------------- configuration
def test_raters_and_option_groups_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="^token: pass either token="):
        WebOracle(raters=["a"], token="t" * 20, media_dir=tmp_path)
    for bad in ("ann", [], ["a", "a"], ["a", ""], [3]):
        with pytest.raises(ConfigurationError, match="^raters:"):
            WebOracle(raters=bad, media_dir=tmp_path)  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="^raters: two raters have the same token"):
        RatingServer(media_dir=tmp_path, raters={"a": "t" * 20, "b": "t" * 20})
    with pytest.raises(ConfigurationError, match="^token:"):
        RatingServer(media_dir=tmp_path, raters={"a": "short"})
    with pytest.raises(TypeError, match="unexpected keyword argument 'prot'"):
        WebOracle(prot=5, media_dir=tmp_path)  # type: ignore[call-arg]
    with pytest.raises(ConfigurationError, match="^port: given both"):
        WebOracle(server_options=ServerOptions(port=5000), port=5001, media_dir=tmp_path)
    with pytest.raises(ConfigurationError, match="^server_options: expected a ServerOptions"):
        WebOracle(server_options={"port": 1}, media_dir=tmp_path)  # type: ignore[arg-type]

    def factory() -> Any:
        raise AssertionError("not called: nothing is rendered up front")

    # the groups and the plain keywords build the same oracle
    grouped = WebOracle(
        renderer_options=RendererOptions(env_factory=factory, frame_skip=3),
        server_options=ServerOptions(title="Compare reaches", max_body_bytes=4096),
        media_dir=tmp_path,
        print_fn=None,
    )
    plain = WebOracle(
        env_factory=factory,
        frame_skip=3,
        title="Compare reaches",
        max_body_bytes=4096,
        media_dir=tmp_path,
        print_fn=None,
    )
    for o in (grouped, plain):
        assert isinstance(o.renderer, EpisodeRenderer)
        assert o.renderer.env_factory is factory and o.renderer.frame_skip == 3
        assert o.server.title == "Compare reaches" and o.server.max_body_bytes == 4096
    assert grouped.renderer_options == plain.renderer_options
    assert grouped.server_options == plain.server_options
    # a keyword on top of a group sets a field the group left at its default
    mixed = WebOracle(server_options=ServerOptions(title="T"), port=0, media_dir=tmp_path)
    assert mixed.server_options == ServerOptions(title="T", port=0)


# ---------------------------------------------------- Pendulum-v1 through pygame
def pendulum_episode(seed: int, n_steps: int = 30) -> Episode:
    gym = pytest.importorskip("gymnasium")
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    traj = Trajectory(observations=[obs])
    for _ in range(n_steps):
        action = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        traj.observations.append(obs)
        traj.actions.append(action.tolist())
        traj.rewards.append(float(reward))
        traj.infos.append(info)
    env.close()
    return Episode(
        outcome=np.asarray(obs, dtype=np.float64),
        episode_id=f"pendulum-{seed}",
        true_return=float(sum(traj.rewards)),
        trajectory=traj,
        replay=Replay(seed=seed, actions=traj.actions, env_id="Pendulum-v1"),
    )


def test_pendulum_replays_render_through_the_page(tmp_path: Path) -> None:
    """Classic-control rendering needs pygame (in the ``ui`` extra)."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    pytest.importorskip("gymnasium")
    if importlib.util.find_spec("pygame") is None:  # installed but broken: the test fails
        pytest.skip("pygame renders classic control: pip install 'arl-wrappers[ui]'")
    pytest.importorskip("imageio_ffmpeg")
    iio = pytest.importorskip("imageio.v3")
    store = RatingStore(tmp_path / "p.db", run_id="pend", outcome_dim=3)
    o = WebOracle(store, print_fn=None, timeout=60, media_dir=tmp_path / "media")
    o.start()
    try:
        a, b = pendulum_episode(1), pendulum_episode(2)
        job = Asking(o, a, b)
        q = wait_for(o, "comparison")
        for side, ep in (("a", a), ("b", b)):
            assert q[side]["video"] == {"url": f"/media/{ep.episode_id}.mp4", "kind": "video"}
            assert q[side]["replay_warning"] is None  # the replay reproduced the episode
            conn = http.client.HTTPConnection("127.0.0.1", o.server.port, timeout=10)
            conn.request("GET", q[side]["video"]["url"], headers={"X-ARL-Token": o.token})
            resp = conn.getresponse()
            assert resp.status == 200 and resp.getheader("content-type") == "video/mp4"
            assert len(resp.read()) > 1000
            conn.close()
            frames = iio.imread(
                tmp_path / "media" / f"{ep.episode_id}.mp4", index=None, plugin="FFMPEG"
            )
            assert frames.shape[0] == 31 and frames.shape[-1] == 3  # reset + 30 steps
            assert frames.std() > 1  # not a blank picture
        body = {"query_id": q["id"], "label": 0}
        assert request(o.server.port, "/api/compare", body, token=o.token)[0] == 200
        assert job.value() == 0.0
        meta = store.comparisons()[0].metadata
        assert (meta["video_a"], meta["video_b"]) == ("pendulum-1.mp4", "pendulum-2.mp4")
        assert meta["replay_ok_a"] is True and meta["replay_ok_b"] is True
    finally:
        o.close()
        store.close()
