"""Issue 15 (hardening) for the adapters: the rating page's request-body limit and its
HTTP boundary, the install hints of missing optional dependencies, and Gymnasium's
``check_env`` (spec re-creation) on the wrappers."""

from __future__ import annotations

import copy
import http.client
import importlib
import importlib.abc
import json
import math
import re
import socket
import sys
import threading
import time
import tomllib
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from _learners import frozen_learner
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from arl_wrappers import ActiveRewardWrapper, Episode, OutcomeWrapper, RatingStore
from arl_wrappers.acquisition import REPSPolicyUpdate
from arl_wrappers.errors import ARLError, ConfigurationError, DependencyNotInstalled, ShapeError
from arl_wrappers.outcomes import EpisodeLength, FinalObservation

ROOT = Path(__file__).resolve().parents[1]


# ============================================================ the rating page (item 9)
def _ui() -> Any:
    pytest.importorskip("fastapi")
    pytest.importorskip("uvicorn")
    from arl_wrappers import ui

    return ui


def _request(
    port: int,
    path: str,
    *,
    token: str | None,
    body: bytes | None = None,
    headers: dict[str, str] | None = None,
) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    hdrs = {"Content-Type": "application/json", **(headers or {})}
    if token is not None:
        hdrs["X-ARL-Token"] = token
    conn.request("POST" if body is not None else "GET", path, body=body, headers=hdrs)
    resp = conn.getresponse()
    out = resp.read()
    conn.close()
    return resp.status, out


def _raw(
    port: int, head: bytes, parts: list[bytes] = (), timeout: float = 5.0
) -> tuple[int, bytes]:  # type: ignore[assignment]
    """Send ``head`` then ``parts`` on a raw socket; the response's status and body.

    A server that refuses early may close before every part is sent: the rest is
    dropped and the response read all the same.
    """
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    try:
        sock.sendall(head)
        for part in parts:
            try:
                sock.sendall(part)
            except (BrokenPipeError, ConnectionResetError):
                break
        resp = http.client.HTTPResponse(sock)
        resp.begin()
        return resp.status, resp.read()
    finally:
        sock.close()


def _head(port: int, token: str, extra: str) -> bytes:
    return (
        f"POST /api/rate HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-ARL-Token: {token}\r\n"
        f"Content-Type: application/json\r\n{extra}\r\n"
    ).encode()


def _chunked(body: bytes, size: int = 4096) -> list[bytes]:
    parts = [
        b"%x\r\n%s\r\n" % (len(body[i : i + size]), body[i : i + size])
        for i in range(0, len(body), size)
    ]
    return [*parts, b"0\r\n\r\n"]


class _Waiting:
    """``oracle.rate(episode)`` in a thread, as the learner calls it."""

    def __init__(self, oracle: Any, episode_id: str) -> None:
        self.result: list[Any] = []
        episode = Episode(outcome=[0.5, 1.5], episode_id=episode_id)
        self.thread = threading.Thread(
            target=lambda: self.result.append(oracle.rate(episode)), daemon=True
        )
        self.thread.start()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            status, out = _request(oracle.server.port, "/api/state", token=oracle.token)
            query = json.loads(out)["query"] if status == 200 else None
            if query is not None:
                self.query_id: str = query["id"]
                return
            time.sleep(0.01)
        raise AssertionError("no episode was queued on the page")

    def value(self) -> Any:
        self.thread.join(10)
        assert not self.thread.is_alive(), "rate() did not return"
        return self.result[0]


@pytest.fixture
def page(tmp_path: Path) -> Iterator[tuple[Any, RatingStore]]:
    ui = _ui()
    store = RatingStore(tmp_path / "r.db", run_id="web", outcome_dim=2)
    oracle = ui.WebOracle(
        store, rating_range=(0, 10), print_fn=None, timeout=60, media_dir=tmp_path / "m"
    )
    oracle.start()
    yield oracle, store
    oracle.close()
    store.close()


def _rating_body(query_id: str, rating: Any, pad: int = 0) -> bytes:
    return json.dumps({"query_id": query_id, "rating": rating, "pad": "x" * pad}).encode()


def test_declared_oversized_body_is_refused_before_it_is_read(page: Any) -> None:
    """Content-Length: 150 MB, no body sent: 413 at once (the server reads nothing)."""
    oracle, store = page
    port, token = oracle.server.port, oracle.token
    job = _Waiting(oracle, "e1")
    t0 = time.monotonic()
    status, out = _raw(port, _head(port, token, "Content-Length: 150000000\r\n"))
    assert status == 413 and time.monotonic() - t0 < 5
    assert json.loads(out)["detail"].startswith("request body too large: at most 65536 bytes")
    # without the token the guard answers first, still without reading the body
    assert (
        _raw(port, _head(port, "wrong-token-0123456789", "Content-Length: 150000000\r\n"))[0] == 401
    )
    assert len(store) == 0 and job.thread.is_alive()  # still waiting for a real answer
    assert _request(port, "/api/rate", token=token, body=_rating_body(job.query_id, 4))[0] == 200
    assert job.value() == 4.0
    assert [r.rating for r in store.records()] == [4.0]


def test_oversized_valid_rating_is_refused_and_not_stored(page: Any) -> None:
    """A valid answer padded past 64 KiB: 413, with Content-Length or chunked."""
    oracle, store = page
    port, token = oracle.server.port, oracle.token
    job = _Waiting(oracle, "e2")
    big = _rating_body(job.query_id, 7, pad=100_000)
    status, out = _raw(port, _head(port, token, f"Content-Length: {len(big)}\r\n"), [big])
    assert status == 413 and b"at most 65536 bytes" in out
    status, out = _raw(port, _head(port, token, "Transfer-Encoding: chunked\r\n"), _chunked(big))
    assert status == 413 and b"at most 65536 bytes" in out
    status, _ = _request(port, "/api/rate", token=token, body=big)  # http.client, one write
    assert status == 413
    assert len(store) == 0 and job.thread.is_alive()
    # a body just under the limit (chunked) is read whole and accepted
    near = _rating_body(job.query_id, 7, pad=65_000)
    assert len(near) <= 65536
    status, out = _raw(port, _head(port, token, "Transfer-Encoding: chunked\r\n"), _chunked(near))
    assert status == 200 and json.loads(out)["status"] == "saved"
    assert job.value() == 7.0
    assert [r.rating for r in store.records()] == [7.0]


def test_body_limit_is_configurable(tmp_path: Path) -> None:
    ui = _ui()
    for bad in (0, 1023, -5, True, 2048.0, "64k", None):
        with pytest.raises(ConfigurationError, match="^max_body_bytes: expected an int >= 1024"):
            ui.RatingServer(media_dir=tmp_path, max_body_bytes=bad)
        with pytest.raises(ConfigurationError, match="^max_body_bytes:"):
            ui.WebOracle(rating_range=(0, 10), media_dir=tmp_path, max_body_bytes=bad)
    assert ui.RatingServer(media_dir=tmp_path).max_body_bytes == 64 * 1024
    store = RatingStore(":memory:", run_id="small", outcome_dim=2)
    oracle = ui.WebOracle(
        store,
        rating_range=(0, 10),
        print_fn=None,
        timeout=60,
        media_dir=tmp_path,
        max_body_bytes=2048,
    )
    oracle.start()
    try:
        port, token = oracle.server.port, oracle.token
        job = _Waiting(oracle, "e3")
        status, out = _request(
            port, "/api/rate", token=token, body=_rating_body(job.query_id, 3, pad=3000)
        )
        assert status == 413 and b"at most 2048 bytes" in out
        assert len(store) == 0
        body = _rating_body(job.query_id, 3, pad=1500)
        assert _request(port, "/api/rate", token=token, body=body)[0] == 200
        assert job.value() == 3.0 and len(store) == 1
    finally:
        oracle.close()


_MISSING = object()
_CURRENT = object()
_NUMERIC_TEXT = [
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-Infinity",
    "1e999",
    "5",
    " 7.5 ",
    "",
    "abc",
    "1_0",
    "0x5",
    "10.0001",
]
_ratings = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1.0, max_value=11.0),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.integers(min_value=-2, max_value=12),
    st.sampled_from(_NUMERIC_TEXT),
    st.text(max_size=8),
    st.booleans(),
    st.none(),
    st.lists(st.integers(0, 10), max_size=2),
    st.dictionaries(st.text(max_size=3), st.integers(0, 10), max_size=2),
    st.just(_MISSING),
)
_query_ids = st.one_of(
    st.just(_CURRENT),
    st.just(_CURRENT),
    st.text(max_size=16),
    st.integers(),
    st.none(),
    st.just(_MISSING),
)
_requests = st.fixed_dictionaries(
    {
        "endpoint": st.sampled_from(["/api/rate", "/api/rate", "/api/skip"]),
        "token": st.sampled_from(["ok", "ok", "ok", "wrong", "missing"]),
        "shape": st.sampled_from(["object"] * 6 + ["array", "scalar", "garbage"]),
        "query_id": _query_ids,
        "rating": _ratings,
        "extra": st.dictionaries(
            st.sampled_from(["pad", "note", "rater"]),
            st.integers() | st.text(max_size=4),
            max_size=2,
        ),
    }
)


def _req(**fields: Any) -> dict[str, Any]:
    """A request of :data:`_requests` (a valid answer unless ``fields`` say otherwise)."""
    base = {"endpoint": "/api/rate", "token": "ok", "shape": "object", "query_id": _CURRENT}
    return {**base, "rating": 5, "extra": {}, **fields}


def _expected_rating(raw: Any, low: float = 0.0, high: float = 10.0) -> float | None:
    """The value the page documents it accepts: a finite number (or decimal text) in range."""
    if raw is _MISSING or raw is None or isinstance(raw, bool):
        return None
    if isinstance(raw, str):  # plain ASCII decimal text only (not "1_0", "1e3", "inf")
        text = raw.strip()
        if not re.fullmatch(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)", text):
            return None
        value = float(text)
    elif isinstance(raw, int | float):
        try:
            value = float(raw)
        except OverflowError:
            return None
    else:
        return None
    return value if math.isfinite(value) and low <= value <= high else None


def test_answer_endpoint_property(tmp_path: Path) -> None:
    """Random answers over HTTP: refused with a 4xx and nothing stored, or accepted
    (200) and stored exactly once; never a 5xx."""
    ui = _ui()
    store = RatingStore(tmp_path / "p.db", run_id="prop", outcome_dim=2)
    oracle = ui.WebOracle(
        store, rating_range=(0, 10), print_fn=None, timeout=120, media_dir=tmp_path
    )
    oracle.start()
    port, token = oracle.server.port, oracle.token
    state = {"job": _Waiting(oracle, "q0"), "n": 0}

    @settings(
        max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
    )
    @given(req=_requests)
    @example(req=_req(rating=10**400))  # beyond the float range (was a 500)
    @example(req=_req(endpoint="/api/skip", query_id="\u00e9t\u00e9"))  # non-ASCII (was a 500)
    @example(req=_req(query_id="\u00e9t\u00e9", rating=5))
    @example(req=_req(endpoint="/api/skip", query_id="\ud800"))  # a lone surrogate
    @example(req=_req(rating="1e999"))
    @example(req=_req(rating=5))
    def check(req: dict[str, Any]) -> None:
        job: _Waiting = state["job"]
        before = len(store)
        if req["shape"] == "object":
            payload: dict[str, Any] = dict(req["extra"])
            if req["query_id"] is not _MISSING:
                payload["query_id"] = (
                    job.query_id if req["query_id"] is _CURRENT else req["query_id"]
                )
            if req["rating"] is not _MISSING:
                payload["rating"] = req["rating"]
            body = json.dumps(payload).encode()  # NaN/Infinity written as JSON extensions
        elif req["shape"] == "array":
            body = b"[1, 2]"
        elif req["shape"] == "scalar":
            body = b"5"
        else:
            body = b"{not json"
        tok = {"ok": token, "wrong": token[::-1] + "x", "missing": None}[req["token"]]
        status, out = _request(port, req["endpoint"], token=tok, body=body)
        assert status < 500, (status, out)
        event(f"{req['endpoint']} -> {status}")
        matches = req["shape"] == "object" and req["query_id"] is _CURRENT
        if req["endpoint"] == "/api/rate":
            value = _expected_rating(req["rating"])
            ok = tok == token and matches and value is not None
        else:
            value, ok = None, tok == token and matches
        if not ok:
            assert 400 <= status < 500, (status, out)
            if tok != token:
                assert status == 401
            assert len(store) == before and job.thread.is_alive()
            return
        assert status == 200, (status, out)
        assert job.value() == value
        assert len(store) == before + (value is not None)
        if value is not None:
            assert store.records()[-1].rating == value == json.loads(out)["rating"]
        state["n"] += 1
        state["job"] = _Waiting(oracle, f"q{state['n']}")

    try:
        check()
        assert len(store) == len({r.episode_id for r in store.records()})  # once each
    finally:
        oracle.close()
        store.close()


# ========================================================= optional dependencies (item 10)
_EXTRAS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def _in_extra(dist: str, extra: str) -> bool:
    names = {
        req.split(">")[0].split("<")[0].split("=")[0].split("[")[0].strip().lower()
        for req in _EXTRAS[extra]
    }
    return dist.lower() in names


class _Blocker(importlib.abc.MetaPathFinder):
    """A meta-path finder for which the packages ``names`` are not installed."""

    def __init__(self, names: set[str]) -> None:
        self.names = names

    def find_spec(self, fullname: str, path: Any, target: Any = None) -> None:
        if fullname.split(".")[0] in self.names:
            raise ModuleNotFoundError(f"No module named {fullname!r}", name=fullname)
        return None


def _uninstall(monkeypatch: pytest.MonkeyPatch, *names: str) -> None:
    """Make the packages ``names`` look not installed (restored after the test)."""
    for loaded in list(sys.modules):
        if loaded.split(".")[0] in names:
            monkeypatch.delitem(sys.modules, loaded)
    monkeypatch.setattr(sys, "meta_path", [_Blocker(set(names)), *sys.meta_path])


def _blocked_import(
    monkeypatch: pytest.MonkeyPatch, target: str, blocked: str, *, fresh: str | None = None
) -> DependencyNotInstalled:
    """Import ``target`` again (``fresh``: only that module) without ``blocked``."""
    fresh = fresh or target
    for name in list(sys.modules):
        if name == fresh or name.startswith(fresh + "."):
            monkeypatch.delitem(sys.modules, name)
    _uninstall(monkeypatch, blocked)
    with pytest.raises(DependencyNotInstalled) as info:
        importlib.import_module(target)
    return info.value


@pytest.mark.parametrize(
    ("target", "blocked", "extra", "dist", "fresh"),
    [
        ("arl_wrappers.torchrl", "tensordict", "torchrl", "tensordict", None),
        ("arl_wrappers.torchrl", "torchrl", "torchrl", "torchrl", None),
        ("arl_envs", "mujoco", "envs", "mujoco", None),
        ("arl_envs", "gymnasium", "envs", "gymnasium", None),
        ("arl_envs._mujoco", "mujoco", "envs", "mujoco", "arl_envs._mujoco"),
        ("arl_wrappers.wrappers", "gymnasium", "sb3", "gymnasium", None),
        ("arl_wrappers.sb3", "stable_baselines3", "sb3", "stable-baselines3", None),
        ("arl_wrappers.ui.server", "fastapi", "ui", "fastapi", None),
        ("arl_wrappers.policy_search.episodic", "gymnasium", "sb3", "gymnasium", None),
    ],
)
def test_missing_optional_dependency_names_its_extra(
    monkeypatch: pytest.MonkeyPatch,
    target: str,
    blocked: str,
    extra: str,
    dist: str,
    fresh: str | None,
) -> None:
    pytest.importorskip(blocked)  # installed here: the test simulates its absence
    exc = _blocked_import(monkeypatch, target, blocked, fresh=fresh)
    assert str(exc).startswith(f"{blocked}: "), str(exc)
    assert f"needs {dist}, which is not installed: pip install 'arl-wrappers[{extra}]'" in str(exc)
    assert exc.extra == extra and exc.module == blocked and exc.name == blocked
    assert isinstance(exc, ARLError) and isinstance(exc, ImportError)
    assert isinstance(exc.__cause__, ModuleNotFoundError)  # the original error, chained
    assert all(_in_extra(dist, e) for e in exc.extras), (dist, exc.extras)


def test_gymnasium_is_optional_and_every_extra_holding_it_is_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """gymnasium is not a core dependency (pyproject); the hint lists the extras with it."""
    core = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not any(dep.startswith("gymnasium") for dep in core)
    exc = _blocked_import(monkeypatch, "arl_wrappers.wrappers", "gymnasium")
    holding = {e for e in _EXTRAS if e != "all" and _in_extra("gymnasium", e)}
    assert set(exc.extras) == holding == {"sb3", "torchrl", "envs"}
    assert "also in the extras torchrl, envs" in str(exc)


def test_missing_imageio_names_the_ui_extra(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Video encoding without imageio: DependencyNotInstalled (ui), nothing half-written."""
    from arl_wrappers.ui.replay import encode_video

    _uninstall(monkeypatch, "imageio", "imageio_ffmpeg")
    frames = np.zeros((3, 8, 8, 3), dtype=np.uint8)
    for formats in ("gif", ("mp4",)):  # mp4 falls back to a GIF, which needs imageio too
        with pytest.raises(
            DependencyNotInstalled,
            match=r"needs imageio, which is not installed: pip install 'arl-wrappers\[ui\]'",
        ) as info:
            encode_video(frames, tmp_path / "clip.mp4", fps=4, formats=formats)
        assert info.value.extra == "ui" and isinstance(info.value.__cause__, ImportError)
    assert list(tmp_path.iterdir()) == []


def test_missing_gymnasium_for_replay_by_env_id(monkeypatch: pytest.MonkeyPatch) -> None:
    from arl_wrappers import Replay
    from arl_wrappers.ui.replay import replay_episode

    _uninstall(monkeypatch, "gymnasium")
    episode = Episode(
        outcome=[0.0], episode_id="r", replay=Replay(seed=0, actions=[0], env_id="CartPole-v1")
    )
    with pytest.raises(
        DependencyNotInstalled, match=r"^gymnasium: replaying by env_id needs gymnasium"
    ) as info:
        replay_episode(episode)
    assert info.value.extra == "envs"


# ======================================================== Gymnasium check_env (item 13)
class TinyEnv(gym.Env):
    """A 2-d point with a render mode: lets ``check_env`` run every check, fast."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None) -> None:
        self.observation_space = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.render_mode = render_mode
        self.pos = np.zeros(2, np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.pos.copy(), {}

    def step(self, action: Any) -> Any:
        self.pos = np.clip(self.pos + 0.5 * np.asarray(action, np.float32), -5, 5).astype(
            np.float32
        )
        return self.pos.copy(), -float(np.abs(self.pos).sum()), False, False, {}

    def render(self) -> np.ndarray:
        frame = np.zeros((8, 8, 3), np.uint8)
        frame[0, 0] = 255
        return frame


TINY_ID = "arl_test/Tiny-v0"
if TINY_ID not in gym.registry:
    gym.register(id=TINY_ID, entry_point=TinyEnv, max_episode_steps=4)


def _checked(env: gym.Env, **kwargs: Any) -> list[str]:
    """Gymnasium's ``check_env``; the messages of its warnings."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kwargs)
    return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


_README_WRAPPERS = {
    "OutcomeWrapper": lambda env, learner: OutcomeWrapper(env, FinalObservation(index=[0, 1])),
    "ActiveRewardWrapper": lambda env, learner: ActiveRewardWrapper(
        env, FinalObservation(index=[0, 1]), learner, auto_update=False
    ),
}


@pytest.mark.parametrize("name", sorted(_README_WRAPPERS))
def test_gymnasium_check_env_passes_every_check(name: str) -> None:
    """All of Gymnasium's checks, render and close included (both re-create the env
    from ``env.spec``); the only warning is the one every wrapper gets."""
    learner = frozen_learner(2)
    env = _README_WRAPPERS[name](gym.make(TINY_ID, render_mode="rgb_array"), learner)
    messages = _checked(env)
    assert all("different from the unwrapped version" in m for m in messages), messages
    for make in (lambda: gym.make("CartPole-v1"), lambda: gym.make("Pendulum-v1")):
        # their own render needs pygame; every other check runs (close: re-created)
        messages = _checked(_README_WRAPPERS[name](make(), learner), skip_render_check=True)
        assert not any("RecordConstructorArgs" in m for m in messages), messages


def test_spec_recreates_the_active_reward_wrapper_around_the_same_learner() -> None:
    learner = frozen_learner(2)
    outcome = FinalObservation(index=[0, 1])
    update = REPSPolicyUpdate(epsilon=0.3)
    env = ActiveRewardWrapper(
        gym.make(TINY_ID),
        outcome,
        learner,
        update_every=3,
        policy_update=update,
        auto_update=False,
        keep_trajectory=False,
    )
    for outer in (env, gym.wrappers.RecordEpisodeStatistics(env)):
        spec = outer.spec
        assert spec is not None and spec.additional_wrappers[0].kwargs is not None
        for again in (spec.make(), gym.make(spec), copy.deepcopy(spec).make()):
            inner = again if isinstance(again, ActiveRewardWrapper) else again.env
            assert isinstance(inner, ActiveRewardWrapper) and inner is not env
            # the live objects, not copies: the same reward μ(o) as the original
            assert inner.learner is learner and inner.outcome_fn is outcome
            assert inner.policy_update is update
            assert (inner.update_every, inner.auto_update, inner.keep_trajectory) == (
                3,
                False,
                False,
            )
            assert inner.pending == [] and inner.env is not env.env
    rewards = []
    for e in (env, env.spec.make()):
        e.reset(seed=5)
        rewards.append([e.step(np.full(2, 0.3, np.float32))[1] for _ in range(4)])
    assert rewards[0] == rewards[1] and rewards[0][-1] != 0.0
    # OutcomeWrapper: also under an outer wrapper, the outcome function is not copied
    ow = gym.wrappers.RecordEpisodeStatistics(OutcomeWrapper(gym.make(TINY_ID), outcome))
    assert ow.spec.make().env.outcome_fn is outcome


# ================================================ wrapper constructor arguments (property)
_BOOL = st.booleans() | st.sampled_from([np.True_, np.False_])
_NOT_BOOL = st.sampled_from([None, 0, 1, 1.0, "yes", "", "False", [True]])


def _arguments(
    data: st.DataObject, valid: dict[str, Any], invalid: dict[str, Any]
) -> tuple[dict[str, Any], set[str]]:
    """Every argument drawn valid, except a random few (0 to 2): (arguments, the bad ones)."""
    n_bad = data.draw(st.integers(0, 2), label="n_bad")
    bad = data.draw(st.sets(st.sampled_from(sorted(invalid)), min_size=n_bad, max_size=n_bad))
    args = {
        name: data.draw(invalid[name] if name in bad else valid[name], label=name) for name in valid
    }
    return args, bad


def _one_step_fn(traj: Any) -> list[float]:
    return [float(len(traj))]


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_outcome_wrapper_arguments_property(data: st.DataObject) -> None:
    """Accepted (and then records episodes, re-creatable from its spec) or refused with
    a ConfigurationError naming one of the bad arguments."""
    flags = ("env_reward", "keep_trajectory", "record_state", "reseed")
    valid = {
        "env": st.just("tiny"),
        "outcome_fn": st.sampled_from([EpisodeLength(), FinalObservation(index=[0]), _one_step_fn]),
        "info_key": st.text(min_size=1, max_size=6),
        **{f: _BOOL for f in flags},
    }
    invalid = {
        "env": st.sampled_from([None, 3, TINY_ID, "tiny-object"]),
        "outcome_fn": st.sampled_from(["final", 3]),  # None: flat step features (valid)
        "info_key": st.sampled_from([None, "", 3, b"k", ("a",)]),
        **{f: _NOT_BOOL for f in flags},
    }
    args, bad = _arguments(data, valid, invalid)
    env = args.pop("env")
    env = gym.make(TINY_ID) if env == "tiny" else object() if env == "tiny-object" else env
    try:
        wrapped = OutcomeWrapper(env, **args)
    except ARLError as exc:
        assert isinstance(exc, ConfigurationError)
        assert str(exc).split(":")[0] in bad, (str(exc), bad)
        event(f"refused: {type(exc).__name__}")
        return
    assert not bad, f"accepted bad arguments {bad}: {args}"
    event("accepted")
    wrapped.reset(seed=0)
    for _ in range(4):
        _, reward, _, _, info = wrapped.step(wrapped.action_space.sample())
    assert isinstance(info[args["info_key"]], Episode)
    assert (reward != 0.0) == bool(args["env_reward"])
    assert (info[args["info_key"]].trajectory is not None) == bool(args["keep_trajectory"])
    assert wrapped.spec.make().outcome_fn is args["outcome_fn"]


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_active_reward_wrapper_arguments_property(data: st.DataObject) -> None:
    """Accepted (and rewards μ(o) at the episode end) or refused with an ARLError naming
    one of the bad arguments; the learner is not updated or asked while refusing."""
    learner = frozen_learner(1)
    valid = {
        "outcome_fn": st.sampled_from([EpisodeLength(), FinalObservation(index=[0]), _one_step_fn]),
        "learner": st.just(learner),
        "update_every": st.integers(1, 50) | st.sampled_from([np.int64(2)]),
        "policy_update": st.sampled_from([None, REPSPolicyUpdate(epsilon=0.2)]),
        "auto_update": _BOOL,
        "reseed": _BOOL,
        "info_key": st.text(min_size=1, max_size=6),
    }
    invalid = {
        # FinalObservation(index=[0, 1]): 2 outcome features, the learner's model has 1
        "outcome_fn": st.sampled_from([None, "final", FinalObservation(index=[0, 1])]),
        "learner": st.sampled_from([None, "learner", object(), learner.model]),
        "update_every": st.sampled_from([0, -1, True, 2.0, "3", None]),
        "policy_update": st.sampled_from([5, "reps"]),
        "auto_update": _NOT_BOOL,
        "reseed": _NOT_BOOL,
        "info_key": st.sampled_from([None, "", 3]),
    }
    args, bad = _arguments(data, valid, invalid)
    unknown = data.draw(st.sampled_from([{}, {}, {"env_reward": True}, {"bogus": 1}]))
    bad |= set(unknown)
    try:
        env = ActiveRewardWrapper(gym.make(TINY_ID), **args, **unknown)
    except ARLError as exc:
        assert str(exc).split(":")[0] in bad, (str(exc), bad)
        if isinstance(exc, ShapeError):
            assert bad == {"outcome_fn"} and args["outcome_fn"].index == [0, 1]
        else:
            assert isinstance(exc, ConfigurationError)
        assert learner.iteration == 0 and learner.total_queries == 0
        event(f"refused: {type(exc).__name__}")
        return
    assert not bad, f"accepted bad arguments {bad}: {args}"
    event("accepted")
    env.reset(seed=1)
    rewards = [env.step(env.action_space.sample())[1] for _ in range(4)]
    assert rewards[:3] == [0.0, 0.0, 0.0] and rewards[3] != 0.0
    assert env.update_every == int(args["update_every"])
    assert env.auto_update is bool(args["auto_update"])
    assert env.spec.make().learner is learner
