"""arl_wrappers.ui.server: the rating web app, its security and durability, and `arl ui`."""

from __future__ import annotations

import http.client
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from arl_wrappers import (  # noqa: E402
    ActiveRewardLearner,
    Episode,
    GPRewardModel,
    NoisyOracle,
    RatingStore,
)
from arl_wrappers.acquisition import Random  # noqa: E402
from arl_wrappers.errors import ConfigurationError  # noqa: E402
from arl_wrappers.ui import RatingServer, WebOracle  # noqa: E402


# --------------------------------------------------------------------- helpers
def request(
    port: int,
    path: str,
    body: Any = None,
    *,
    token: str | None = None,
    headers: dict[str, str] | None = None,
    raw_body: bytes | None = None,
) -> tuple[int, bytes, dict[str, str]]:
    """One HTTP request with http.client (the path is sent exactly as given)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    hdrs = dict(headers or {})
    if token is not None:
        hdrs["X-ARL-Token"] = token
    data = raw_body
    if body is not None:
        data = json.dumps(body).encode()
        hdrs["Content-Type"] = "application/json"
    conn.request("POST" if data is not None else "GET", path, body=data, headers=hdrs)
    resp = conn.getresponse()
    out = resp.read()
    conn.close()
    return resp.status, out, {k.lower(): v for k, v in resp.getheaders()}


def api(port: int, path: str, token: str, body: Any = None) -> tuple[int, dict[str, Any]]:
    status, out, _ = request(port, path, body, token=token)
    return status, json.loads(out)


def wait_for_query(oracle: WebOracle, timeout: float = 20.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        _, state = api(oracle.server.port, "/api/state", oracle.token)
        if state["query"] is not None:
            return state["query"]
        time.sleep(0.02)
    raise AssertionError("no episode was queued on the page")


@pytest.fixture
def oracle(tmp_path: Path) -> Iterator[WebOracle]:
    store = RatingStore(tmp_path / "r.db", run_id="web", outcome_dim=2)
    o = WebOracle(store, rating_range=(0, 10), print_fn=None, timeout=30)
    o.start()
    yield o
    o.close()
    store.close()


class Rating:
    """Runs ``oracle.rate(episode)`` in a thread (as the learner would)."""

    def __init__(self, oracle: WebOracle, episode: Episode, **kwargs: Any) -> None:
        self.result: list[Any] = []
        self.thread = threading.Thread(
            target=lambda: self.result.append(oracle.rate(episode, **kwargs)), daemon=True
        )
        self.thread.start()

    def value(self, timeout: float = 10.0) -> Any:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "rate() did not return"
        return self.result[0]


# -------------------------------------------------------------------- security
def test_every_request_needs_the_token(oracle: WebOracle, tmp_path: Path) -> None:
    port, token = oracle.server.port, oracle.token
    (oracle.media_dir / "ok.mp4").write_bytes(b"\x00" * 16)
    for path in (
        "/",
        "/ratings",
        "/api/state",
        "/api/ratings",
        "/ratings.csv",
        "/static/app.js",
        "/media/ok.mp4",
    ):
        status, body, _ = request(port, path)
        assert status == 401, path
        assert b"token" in body
        assert request(port, path + "?token=wrong-token-0123456789")[0] == 401, path
        assert request(port, path, headers={"X-ARL-Token": token + "x"})[0] == 401, path
    status, _, _ = request(port, "/api/rate", {"query_id": "x", "rating": 1})
    assert status == 401
    # the token in the query, a header, or a bearer header
    assert request(port, f"/?token={token}")[0] == 200
    assert request(port, "/api/state", token=token)[0] == 200
    assert request(port, "/api/state", headers={"Authorization": f"Bearer {token}"})[0] == 200
    status, _, headers = request(port, "/media/ok.mp4", token=token)
    assert status == 200 and headers["content-type"] == "video/mp4"
    assert headers["referrer-policy"] == "no-referrer"
    assert "script-src 'self'" in headers["content-security-policy"]
    # a request naming a foreign Host (DNS rebinding) is refused even with the token
    assert request(port, "/api/state", token=token, headers={"Host": "evil.example"})[0] == 403
    assert oracle.url.startswith(f"http://127.0.0.1:{port}/?token=")


def test_media_route_refuses_traversal(oracle: WebOracle, tmp_path: Path) -> None:
    port, token = oracle.server.port, oracle.token
    media = oracle.media_dir.resolve()
    secret = media.parent / "secret.mp4"
    secret.write_bytes(b"secret")
    (media / "sub").mkdir()
    (media / "sub" / "clip.mp4").write_bytes(b"clip")
    (media / "notes.txt").write_text("not media")
    (media / "link.mp4").symlink_to(secret)
    assert request(port, "/media/sub/clip.mp4", token=token)[:2] == (200, b"clip")
    attempts = [
        "/media/../secret.mp4",
        "/media/..%2Fsecret.mp4",
        "/media/%2e%2e/secret.mp4",
        "/media/sub/../../secret.mp4",
        "/media/%2E%2E%2F%2E%2E%2Fr.db",
        f"/media/{secret}",
        f"/media/%2F{str(secret).lstrip('/')}",
        "/media/link.mp4",  # a symlink out of the folder
        "/media/notes.txt",  # not a media file
        "/media/..%5Csecret.mp4",
        "/media/%00.mp4",
    ]
    for path in attempts:
        status, body, _ = request(port, path, token=token)
        assert status in (403, 404), (path, status)
        assert b"secret" not in body, path
    assert request(port, "/media/..%2Fsecret.mp4", token=token)[0] == 403
    assert request(port, "/static/../server.py", token=token)[0] == 404


def test_ratings_are_validated_server_side(oracle: WebOracle) -> None:
    port, token = oracle.server.port, oracle.token
    job = Rating(oracle, Episode(outcome=[0.5, 1.5], episode_id="e1"))
    q = wait_for_query(oracle)
    bad = ["abc", "", None, True, "nan", "inf", -0.5, 10.01, 1e9, "12", [5], {"v": 5}]
    for value in bad:
        status, reply = api(port, "/api/rate", token, {"query_id": q["id"], "rating": value})
        assert status == 422, value
        assert reply["detail"].startswith("rating: expected a number in [0, 10]"), value
    for raw in (b"1e999", b"Infinity", b"NaN"):  # non-finite JSON numbers
        body = b'{"query_id": "%s", "rating": %s}' % (q["id"].encode(), raw)
        status, out, _ = request(
            port,
            "/api/rate",
            token=token,
            raw_body=body,
            headers={"Content-Type": "application/json"},
        )
        assert status == 422 and b"finite" in out, raw
    status, reply = api(port, "/api/rate", token, {"query_id": q["id"], "rating": "x"})
    assert "expected a number in [0, 10]" in reply["detail"]
    assert (
        request(
            port,
            "/api/rate",
            token=token,
            raw_body=b"not json",
            headers={"Content-Type": "application/json"},
        )[0]
        == 422
    )
    assert api(port, "/api/rate", token, {"query_id": "other", "rating": 5})[0] == 404
    assert len(oracle.store) == 0  # nothing invalid was stored
    status, reply = api(port, "/api/rate", token, {"query_id": q["id"], "rating": 10})
    assert status == 200 and reply["status"] == "saved" and reply["rating"] == 10.0
    assert job.value() == 10.0
    # a second answer to the same query is refused: the rating is stored once
    assert api(port, "/api/rate", token, {"query_id": q["id"], "rating": 3})[0] == 409
    records = oracle.store.records()
    assert [(r.episode_id, r.rating, r.rater) for r in records] == [("e1", 10.0, "web")]
    assert oracle.last_record == records[0]


def test_loopback_only_unless_asked(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="^host: .*allow_remote"):
        WebOracle(rating_range=(0, 1), host="0.0.0.0", media_dir=tmp_path)
    with pytest.raises(ConfigurationError, match="^host:"):
        RatingServer(host="192.0.2.7", media_dir=tmp_path)
    server = RatingServer(media_dir=tmp_path)
    server.start()
    try:
        assert server.host == "127.0.0.1"
        assert server._socket is not None and server._socket.getsockname()[0] == "127.0.0.1"
        # the machine's own non-loopback address does not reach the server
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.connect(("192.0.2.1", 9))  # no packet is sent: picks the outgoing address
            own = probe.getsockname()[0]
        except OSError:
            own = None
        finally:
            probe.close()
        if own and not own.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((own, server.port), timeout=2).close()
    finally:
        server.close()
    remote = RatingServer(media_dir=tmp_path, host="0.0.0.0", allow_remote=True)
    remote.start()
    try:
        assert remote._socket is not None and remote._socket.getsockname()[0] == "0.0.0.0"
    finally:
        remote.close()


# ------------------------------------------------------------------- behaviour
def test_skip_timeout_close_and_prediction(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    model = GPRewardModel(outcome_dim=2)
    model.add(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([2.0, 8.0]))
    store = RatingStore(":memory:", run_id="s")
    o = WebOracle(store, rating_range=(0, 10), print_fn=None, timeout=0.5, media_dir=tmp_path)
    o.start()
    port, token = o.server.port, o.token
    try:
        assert o.stores_ratings
        # skip
        job = Rating(o, Episode(outcome=[0.2, 0.1], episode_id="skipme"))
        q = wait_for_query(o)
        assert q["prediction"] is None  # off by default
        assert api(port, "/api/skip", token, {"query_id": q["id"]}) == (
            200,
            {"status": "skipped", "episode_id": "skipme"},
        )
        assert job.value() is None
        # timeout: skipped and logged
        with caplog.at_level(logging.WARNING, logger="arl_wrappers.ui.server"):
            t0 = time.monotonic()
            assert o.rate(Episode(outcome=[0.0, 1.0], episode_id="slow")) is None
            assert 0.4 < time.monotonic() - t0 < 5
        assert any("slow" in r.message and "timeout" in r.message for r in caplog.records)
        # prediction shown on request, with the attached learner's model; metadata kept
        o.show_prediction = True
        o.timeout = 30
        o.model = model
        job = Rating(o, Episode(outcome=[1.0, 1.0], episode_id="p"), metadata={"score": 0.25})
        q = wait_for_query(o)
        mean, std = model.predict(np.array([[1.0, 1.0]]))
        assert q["prediction"]["mean"] == pytest.approx(float(mean[0]))
        assert q["prediction"]["std"] == pytest.approx(float(std[0]))
        assert [f["value"] for f in q["outcome"]] == [1.0, 1.0]
        assert api(port, "/api/rate", token, {"query_id": q["id"], "rating": 6.5})[0] == 200
        assert job.value() == 6.5
        assert store.records()[-1].metadata["score"] == 0.25
        # close() releases a waiting rate()
        o.timeout = None
        job = Rating(o, Episode(outcome=[0.0, 0.0], episode_id="late"))
        wait_for_query(o)
        o.close()
        assert job.value() is None
    finally:
        o.close()
    assert [r.episode_id for r in store.records()] == ["p"]


class BarEnv:
    """A minimal renderable env (no MuJoCo): a bar moves with the summed actions."""

    metadata = {"render_fps": 10}

    def __init__(self, offset: float = 0.0) -> None:
        self.offset = offset
        self.x = 0.0
        self.action_space = None

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        self.x = float(np.random.default_rng(seed).uniform()) + self.offset
        return np.array([self.x]), {}

    def step(self, action: Any) -> Any:
        self.x += float(action)
        return np.array([self.x]), self.x, False, False, {}

    def render(self) -> np.ndarray:
        frame = np.zeros((24, 32, 3), dtype=np.uint8)
        frame[:, int(abs(self.x) * 5) % 32] = 255
        return frame

    def close(self) -> None:
        pass


def test_videos_are_rendered_lazily_and_replay_mismatches_shown(tmp_path: Path) -> None:
    from arl_wrappers import Replay

    pytest.importorskip("imageio_ffmpeg")
    env = BarEnv()
    env.reset(seed=4)
    actions = [0.5, 0.5, -0.25]
    ret = sum(env.step(a)[1] for a in actions)
    good = Episode(
        outcome=[env.x, 0.0],
        episode_id="good",
        true_return=ret,
        replay=Replay(seed=4, actions=actions),
    )
    offsets = {"good": 0.0}

    def factory() -> BarEnv:
        return BarEnv(offsets.get("current", 0.0))

    o = WebOracle(
        rating_range=(0, 10),
        print_fn=None,
        timeout=30,
        env_factory=factory,
        media_dir=tmp_path / "media",
    )
    o.start()
    port, token = o.server.port, o.token
    try:
        assert not (tmp_path / "media" / "good.mp4").exists()  # nothing rendered up front
        job = Rating(o, good)
        q = wait_for_query(o)
        assert q["video"] == {"url": "/media/good.mp4", "kind": "video"}
        assert q["replay_warning"] is None
        status, data, headers = request(port, q["video"]["url"], token=token)
        assert status == 200 and headers["content-type"] == "video/mp4" and len(data) > 100
        assert api(port, "/api/skip", token, {"query_id": q["id"]})[0] == 200
        assert job.value() is None
        # an env that does not reproduce the episode: the rater is told
        offsets["current"] = 1.0
        bad = Episode(
            outcome=[0.0, 0.0],
            episode_id="bad",
            true_return=ret,
            replay=Replay(seed=4, actions=actions),
        )
        with pytest.warns(Warning, match="differs from the recorded return"):
            job = Rating(o, bad)
            q = wait_for_query(o)
        assert "differs from the recorded return" in q["replay_warning"]
        assert api(port, "/api/skip", token, {"query_id": q["id"]})[0] == 200
        job.value()
        # a custom renderer writing elsewhere: the file is copied into the media folder
        outside = tmp_path / "elsewhere" / "x.gif"
        outside.parent.mkdir()
        outside.write_bytes(b"GIF89a")
        o.renderer = lambda ep: outside
        job = Rating(o, Episode(outcome=[0.0, 1.0], episode_id="custom"))
        q = wait_for_query(o)
        # (named after the episode: renderers that reuse one file name do not clash)
        assert q["video"] == {"url": "/media/custom.gif", "kind": "image"}
        assert request(port, "/media/custom.gif", token=token)[:2] == (200, b"GIF89a")
        api(port, "/api/skip", token, {"query_id": q["id"]})
        job.value()
    finally:
        o.close()


def test_attach_takes_the_learners_store_and_model(tmp_path: Path) -> None:
    o = WebOracle(rating_range=(0, 10), print_fn=None, media_dir=tmp_path)
    assert not o.stores_ratings
    store = RatingStore(tmp_path / "l.db", run_id="l", outcome_dim=1)
    learner = ActiveRewardLearner(GPRewardModel(outcome_dim=1), o, store=store)
    assert o.attach(learner) is o
    assert o.stores_ratings and o.store is store and o.model is learner.model
    assert o.server.store is store
    store.close()


def test_learner_loop_with_web_rater(tmp_path: Path) -> None:
    """A learner querying the page: the rating is committed once and enters the GP."""
    store = RatingStore(tmp_path / "run.db", run_id="loop", outcome_dim=2)
    o = WebOracle(store, rating_range=(0, 10), print_fn=None, timeout=30)
    # the learner keeps no store of its own: the oracle commits (stores_ratings)
    learner = ActiveRewardLearner(
        GPRewardModel(outcome_dim=2),
        o,
        acquisition=Random(threshold=None, seed=1),
        max_queries_per_iteration=1,
    )
    o.attach(learner)
    o.start()
    episodes = [Episode(outcome=[0.1 * k, -0.2 * k], episode_id=f"it0-{k}") for k in range(3)]
    done: list[Any] = []
    t = threading.Thread(target=lambda: done.append(learner.update(episodes)), daemon=True)
    t.start()
    try:
        q = wait_for_query(o)
        assert (
            api(o.server.port, "/api/rate", o.token, {"query_id": q["id"], "rating": 4})[0] == 200
        )
        t.join(20)
        assert done and [x.rating for x in done[0]] == [4.0]
        assert [(r.episode_id, r.rating) for r in store.records()] == [(q["episode_id"], 4.0)]
        assert store.records()[0].metadata["iteration"] == 0
        assert learner.model.n_ratings == 1
        _, state = api(o.server.port, "/api/state", o.token)
        assert state["progress"]["stored"] == 1 and state["progress"]["session"] == 1
        status, csv_text, headers = request(o.server.port, "/ratings.csv", token=o.token)
        assert status == 200 and headers["content-type"].startswith("text/csv")
        assert q["episode_id"].encode() in csv_text
    finally:
        o.close()
        store.close()


# ------------------------------------------------------------------- durability
LOOP = r"""
import json, os, sys
import numpy as np
from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, RatingStore
from arl_wrappers.acquisition import Random
from arl_wrappers.ui import WebOracle

db, info = sys.argv[1], sys.argv[2]
store = RatingStore(db, run_id="dur", outcome_dim=2)
oracle = WebOracle(store, rating_range=(0, 100), print_fn=None)
# the oracle commits every rating itself (stores_ratings): the learner holds no store
learner = ActiveRewardLearner(GPRewardModel(outcome_dim=2), oracle,
                              acquisition=Random(threshold=None, seed=0),
                              max_queries_per_iteration=1, refit=False)
oracle.attach(learner)
oracle.start()
with open(info + ".tmp", "w") as fh:
    json.dump({"port": oracle.server.port, "token": oracle.token}, fh)
os.replace(info + ".tmp", info)
rng = np.random.default_rng(0)
for it in range(10_000):
    learner.update([Episode(outcome=rng.normal(size=2), episode_id=f"it{it}-{k}")
                    for k in range(4)])
"""


def test_confirmed_ratings_survive_sigkill(tmp_path: Path) -> None:
    script = tmp_path / "loop.py"
    script.write_text(LOOP)
    db, info = tmp_path / "dur.db", tmp_path / "info.json"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(db), str(info)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    confirmed: list[tuple[str, float]] = []
    try:
        deadline = time.monotonic() + 60
        while not info.exists():
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.monotonic() < deadline, "the training process did not start its page"
            time.sleep(0.05)
        meta = json.loads(info.read_text())
        port, token = meta["port"], meta["token"]
        for rating in (12.5, 87.0, 40.25):
            deadline = time.monotonic() + 30
            while True:
                _, state = api(port, "/api/state", token)
                if state["query"] is not None:
                    break
                assert time.monotonic() < deadline
                time.sleep(0.02)
            q = state["query"]
            status, reply = api(port, "/api/rate", token, {"query_id": q["id"], "rating": rating})
            assert status == 200 and reply["status"] == "saved"
            confirmed.append((q["episode_id"], rating))
        os.kill(proc.pid, signal.SIGKILL)  # right after the last confirmation
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    with RatingStore(db, run_id="dur") as store:
        assert [(r.episode_id, r.rating) for r in store.records()] == confirmed
    resumed = ActiveRewardLearner(
        GPRewardModel(outcome_dim=2),
        NoisyOracle(lambda ep: 0.0, noise_std=0.0),
        store=db,
        run_id="dur",
        resume=True,
    )
    assert resumed.model.n_ratings == 3 and resumed.total_queries == 3
    np.testing.assert_allclose(resumed.model.train_ratings.cpu().numpy(), [r for _, r in confirmed])
    resumed.store.close()


# --------------------------------------------------------------------- arl ui
def test_arl_ui_serves_a_store(tmp_path: Path) -> None:
    db = tmp_path / "r.db"
    with RatingStore(db, run_id="a") as store:
        store.add([0.5, 1.5], 10.0, episode_id="ep-a0", rater="t", metadata={"video": "ep-a0.mp4"})
    media = tmp_path / "r-media" / "a"
    media.mkdir(parents=True)
    (media / "ep-a0.mp4").write_bytes(b"\x00" * 8)
    with RatingStore(db, run_id="b") as store:
        store.add([1.0, 2.0], 7.0, episode_id="ep-b0", rater="t")
    proc = subprocess.Popen(
        [sys.executable, "-m", "arl_wrappers.cli", "ui", "--store", str(db), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "http://127.0.0.1:" in line, line
        url = line.split()[-1]
        port = int(url.split(":")[2].split("/")[0])
        token = url.split("token=")[1]
        status, page, _ = request(port, f"/?token={token}")
        assert status == 200
        assert b"ep-a0" in page and b"ep-b0" in page and b"Export CSV" in page
        assert b"/media/a/ep-a0.mp4" in page  # its video is linked
        assert request(port, "/media/a/ep-a0.mp4", token=token)[0] == 200
        status, page, _ = request(port, f"/ratings?run=b&token={token}")
        assert b"ep-b0" in page and b"ep-a0" not in page
        status, text, _ = request(port, f"/ratings.csv?run=a&token={token}")
        assert status == 200 and b"ep-a0" in text and b"ep-b0" not in text
        status, text, _ = request(port, f"/ratings.csv?run=nosuch&token={token}")
        assert status == 404 and b"no run 'nosuch'" in text  # was a 500
        assert request(port, "/ratings")[0] == 401
        _, state = api(port, "/api/state", token)
        assert state["status"] == "browse"
        assert api(port, "/api/rate", token, {"query_id": "x", "rating": 1})[0] == 409
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0


def test_arl_ui_refuses_remote_hosts_and_missing_stores(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from arl_wrappers.cli import main

    db = tmp_path / "r.db"
    RatingStore(db).close()
    assert main(["ui", "--store", str(db), "--host", "0.0.0.0"]) == 2
    assert "allow_remote" in capsys.readouterr().err
    assert main(["ui", "--store", str(tmp_path / "missing.db")]) == 2
    assert "no rating store" in capsys.readouterr().err
    assert not (tmp_path / "missing.db").exists()


# ------------------------------------------------------------- media folder
def test_a_temporary_media_folder_is_removed_at_close(tmp_path: Path) -> None:
    """Without a store file the videos go to a temporary folder; close() removes it,
    and a folder that was given, or the store's, is kept."""
    server = RatingServer()
    media = server.media_dir
    assert media.is_dir() and media.name.startswith("arl-media-")
    (media / "clip.mp4").write_bytes(b"\x00" * 8)
    server.start()
    server.close()
    assert not media.exists()
    server.close()  # a second close is harmless

    oracle = WebOracle(rating_range=(0, 10), print_fn=None)
    oracle_media = oracle.media_dir
    assert oracle_media.is_dir()
    oracle.close()
    assert not oracle_media.exists()

    given = RatingServer(media_dir=tmp_path / "given")
    (tmp_path / "given").mkdir()
    given.close()
    assert (tmp_path / "given").is_dir()
    store = RatingStore(tmp_path / "answers.db", run_id="r1")
    try:
        stored = RatingServer(store)
        assert stored.media_dir == tmp_path / "answers-media" / "r1"
        stored.media_dir.mkdir(parents=True)
        stored.close()
        assert stored.media_dir.is_dir()
    finally:
        store.close()
