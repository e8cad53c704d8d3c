"""The comparison view in headless Chromium: two raters answer at once, nothing is lost.

Needs Debian's ``chromium`` (``scripts/install.sh`` installs it) and the Playwright
Python client (the ``test`` extra); Playwright's own browser download is not used.

``ARL_SCREENSHOT_DIR=docs/images`` writes the comparison view's screenshot (two
replays of the paper's five-link reaching task side by side, rendered by MuJoCo
through OSMesa) to ``docs/images/comparison_view.png`` (for the README); without it
that test is skipped.
"""

from __future__ import annotations

import ctypes.util
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

pytest.importorskip("fastapi")
pytest.importorskip("imageio_ffmpeg")
sync_api = pytest.importorskip("playwright.sync_api")

from _browser import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

from arl_wrappers import Episode, RatingStore, Replay, Trajectory  # noqa: E402
from arl_wrappers.ui import EpisodeRenderer, RendererOptions, WebOracle  # noqa: E402

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="needs chromium (apt-get install chromium)"
)


# ------------------------------------------------------------ a cheap replay
class DotEnv:
    """A renderable env without a simulator: a dot moves with the summed actions."""

    metadata = {"render_fps": 10}

    def __init__(self) -> None:
        self.x = 0.0
        self.action_space = None

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        self.x = float(np.random.default_rng(seed).uniform(0, 4))
        return np.array([self.x]), {}

    def step(self, action: Any) -> Any:
        self.x += float(action)
        return np.array([self.x]), self.x, False, False, {}

    def render(self) -> np.ndarray:
        frame = np.full((64, 96, 3), 30, dtype=np.uint8)
        col = int(abs(self.x) * 8) % 88
        frame[24:40, col : col + 8] = (240, 180, 40)
        return frame

    def close(self) -> None:
        pass


def dot_episode(seed: int, name: str) -> Episode:
    env = DotEnv()
    env.reset(seed=seed)
    actions = [0.5 * np.sin(seed + k) for k in range(8)]
    ret = sum(env.step(a)[1] for a in actions)
    return Episode(
        outcome=[env.x, float(seed)],
        episode_id=name,
        true_return=ret,
        replay=Replay(seed=seed, actions=actions),
    )


# ------------------------------------------------------------------ the page
def show_pair(page: Any, a: str, b: str) -> None:
    """Wait until ``page`` shows the comparison of episodes ``a`` and ``b``."""
    page.wait_for_function(
        "([a, b]) => !document.getElementById('compare').hidden && "
        "document.getElementById('a-episode-id').textContent === a && "
        "document.getElementById('b-episode-id').textContent === b",
        arg=[a, b],
        timeout=120_000,
    )


def videos_play(page: Any) -> None:
    page.wait_for_function(
        "() => ['a', 'b'].every((s) => { const v = document.getElementById(s + '-video');"
        " return !v.hidden && v.readyState >= 2 && v.videoWidth > 0; })",
        timeout=120_000,
    )


def clear_confirm(page: Any) -> None:
    page.evaluate("() => { document.getElementById('confirm').textContent = ''; }")


def confirmation(page: Any) -> str:
    page.wait_for_function(
        "() => document.getElementById('confirm').textContent !== ''", timeout=20_000
    )
    return page.text_content("#confirm") or ""


def hold_polls(page: Any) -> list[Any]:
    """Hold ``page``'s state polls (``/api/state``) until :func:`release_polls`, so
    that the page keeps showing its query while two raters answer it back to back:
    under load a poll could otherwise move the slower rater's page on (to the next
    query) before its answer is sent, where a person would still see the query."""
    held: list[Any] = []
    page.route("**/api/state", held.append)
    return held


def release_polls(page: Any, held: list[Any]) -> None:
    """Send the held polls on, then stop holding (``unroute`` lets the ones that
    arrived meanwhile through)."""
    for route in held:
        route.continue_()
    page.unroute("**/api/state")


def act(page: Any, action: tuple[str, str]) -> None:
    how, what = action
    if how == "key":
        page.keyboard.press(what)
    else:
        page.click(what)


#: what each action answers (None: a skip)
LABEL_OF = {
    ("key", "1"): 1.0,
    ("key", "2"): 0.0,
    ("key", "="): 0.5,
    ("key", "s"): None,
    ("click", "#answer-a"): 1.0,
    ("click", "#answer-b"): 0.0,
    ("click", "#answer-equal"): 0.5,
    ("click", "#compare-skip"): None,
}
#: per comparison: (ann's action, bo's action); both given: they answer at once
PLAN: list[tuple[tuple[str, str] | None, tuple[str, str] | None]] = [
    (("key", "1"), None),
    (None, ("key", "2")),
    (("click", "#answer-equal"), ("key", "=")),
    (("key", "2"), ("click", "#answer-a")),
    (("key", "s"), None),
    (None, ("click", "#compare-skip")),
    (("key", "="), ("click", "#answer-b")),
    (None, ("key", "1")),
    (("click", "#answer-b"), ("key", "s")),
]


def test_two_raters_answer_comparisons_at_once(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "c.db", run_id="two", outcome_dim=2)
    lines: list[str] = []
    oracle = WebOracle(
        store,
        rating_range=(0, 10),
        rating_step=1,
        raters=["ann", "bo"],
        renderer_options=RendererOptions(env_factory=DotEnv),
        media_dir=tmp_path / "media",
        timeout=120,
        print_fn=lines.append,
        title="Compare the episodes",
    )
    pairs = [
        (dot_episode(2 * k, f"a{k}"), dot_episode(2 * k + 1, f"b{k}")) for k in range(len(PLAN))
    ]
    rated = dot_episode(99, "r0")
    returned: list[Any] = []
    errors: list[BaseException] = []

    def training_run() -> None:
        try:
            for k, (a, b) in enumerate(pairs):
                returned.append(oracle.compare(a, b, metadata={"k": k}))
                if k == 3:  # a rating in between: the page switches view by kind
                    returned.append(oracle.rate(rated))
        except BaseException as exc:  # surfaced in the test thread
            errors.append(exc)

    oracle.start()
    assert [line.split(": ")[0] for line in lines] == ["Rating page for ann", "Rating page for bo"]
    run = threading.Thread(target=training_run, daemon=True)
    run.start()
    outcomes: list[dict[str, str]] = []  # per comparison: rater -> what their page said
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            pages = {}
            for rater in ("ann", "bo"):
                context = browser.new_context(viewport={"width": 1100, "height": 800})
                pages[rater] = context.new_page()
                pages[rater].goto(oracle.urls[rater])
            for k, ((a, b), actions) in enumerate(zip(pairs, PLAN, strict=True)):
                for page in pages.values():
                    show_pair(page, a.episode_id, b.episode_id)
                if k == 0:
                    for page in pages.values():
                        videos_play(page)
                acting = [(r, act_) for r, act_ in zip(("ann", "bo"), actions, strict=True) if act_]
                for rater, _ in acting:
                    clear_confirm(pages[rater])
                held = {rater: hold_polls(pages[rater]) for rater, _ in acting}
                for rater, action in acting:  # back to back: both requests race
                    act(pages[rater], action)
                outcomes.append({rater: confirmation(pages[rater]) for rater, _ in acting})
                for rater, routes in held.items():
                    release_polls(pages[rater], routes)
                if k == 3:
                    # the rating view, for both raters; bo rates with the slider + Enter
                    for page in pages.values():
                        page.wait_for_selector("#query:not([hidden])", timeout=120_000)
                        assert page.is_hidden("#compare")
                        assert page.text_content("#episode-id") == "r0"
                    bo = pages["bo"]
                    clear_confirm(bo)
                    bo.fill("#rating-slider", "7")
                    bo.focus("#rating-slider")
                    bo.keyboard.press("Enter")
                    assert confirmation(bo).startswith("Saved rating 7")
            assert "Rater ann" in (pages["ann"].text_content("#progress") or "")
            browser.close()
        run.join(60)
        assert not run.is_alive(), "the training run did not finish"
        if errors:
            raise errors[0]
    finally:
        oracle.close()
    # every comparison answered exactly once, by the rater whose page said so
    labels = [v for i, v in enumerate(returned) if i != 4]
    assert returned[4] == 7.0
    records = {(c.episode_a, c.episode_b): c for c in store.comparisons()}
    assert len(records) == store.n_comparisons()  # no pair stored twice
    for k, ((a, b), actions, seen) in enumerate(zip(pairs, PLAN, outcomes, strict=True)):
        winners = [r for r, text in seen.items() if text.startswith(("Saved", "Skipped"))]
        losers = [r for r, text in seen.items() if text.startswith("Not ")]
        assert len(winners) == 1 and len(losers) == len(seen) - 1, (k, seen)
        for loser in losers:  # a 409: the page said who answered first and moved on
            assert (
                f"already {'skipped' if 'Skipped' in seen[winners[0]] else 'answered'} by "
                f"{winners[0]}" in seen[loser]
            ), seen
        action = actions[0] if winners[0] == "ann" else actions[1]
        label = LABEL_OF[action]
        assert labels[k] == label, (k, seen)
        record = records.pop((a.episode_id, b.episode_id), None)
        if label is None:
            assert record is None, k
        else:
            assert record is not None and (record.label, record.rater) == (label, winners[0]), k
            assert record.metadata["k"] == k and record.metadata["ui"] == "web"
    assert records == {}
    assert [(r.episode_id, r.rating, r.rater) for r in store.records()] == [("r0", 7.0, "bo")]
    store.close()


# ------------------------------------------------------------- the screenshot
def five_link_episode(omega: np.ndarray, episode_id: str) -> Episode:
    """A five-link reach (the paper's task) driven by the DMP of ``omega``."""
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from arl_envs import five_link

    pos, _, _ = five_link.make_dmp().rollout(omega)
    env = gym.make("arl/FiveLinkReach-v0")
    obs, _ = env.reset(seed=0)
    traj = Trajectory(observations=[obs])
    info: dict[str, Any] = {}
    for target in pos[0, 1:]:
        obs, reward, terminated, truncated, info = env.step(target)
        traj.observations.append(obs)
        traj.actions.append(target.tolist())
        traj.rewards.append(float(reward))
        traj.infos.append(info)
        if terminated or truncated:
            break
    env.close()
    return Episode(
        outcome=np.asarray(info["outcome"], dtype=np.float64),
        episode_id=episode_id,
        true_return=float(sum(traj.rewards)),
        trajectory=traj,
        replay=Replay(seed=0, actions=traj.actions, env_id="arl/FiveLinkReach-v0"),
    )


@pytest.mark.skipif(
    ctypes.util.find_library("OSMesa") is None and os.environ.get("MUJOCO_GL") == "osmesa",
    reason="needs libOSMesa (apt-get install libosmesa6) to render MuJoCo",
)
@pytest.mark.skipif(
    not os.environ.get("ARL_SCREENSHOT_DIR"),
    reason="the README screenshot: ARL_SCREENSHOT_DIR=docs/images python -m pytest THIS_TEST "
    "(in a process of its own: rendering the five-link step env from the oracle's thread "
    "aborted in OSMesa after other tests of the session had built five-link envs)",
)
def test_comparison_view_screenshot(tmp_path: Path) -> None:
    pytest.importorskip("arl_envs")
    from arl_envs import five_link

    folder = os.environ.get("ARL_SCREENSHOT_DIR")
    shot = (Path(folder) if folder else tmp_path) / "comparison_view.png"
    good = five_link_episode(five_link.known_good_omega(), "it3-reach-17")
    wide = five_link_episode(np.random.default_rng(3).normal(0, 1.0, 100), "it3-reach-04")
    store = RatingStore(tmp_path / "s.db", run_id="shot", outcome_dim=5)
    renderer = EpisodeRenderer(
        tmp_path / "media", make_kwargs={"width": 400, "height": 400}, frame_skip=2
    )
    oracle = WebOracle(
        store,
        renderer=renderer,
        media_dir=tmp_path / "media",
        outcome_names=[f"joint {i} angle (rad)" for i in range(1, 6)],
        timeout=120,
        print_fn=None,
        title="Teach the five-link reach",
    )
    result: list[Any] = []
    run = threading.Thread(target=lambda: result.append(oracle.compare(good, wide)), daemon=True)
    oracle.start()
    run.start()
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1180, "height": 900})
            page.goto(oracle.url)
            show_pair(page, good.episode_id, wide.episode_id)
            videos_play(page)
            # show both replays near their end (the arm's final pose is the outcome)
            page.evaluate(
                "() => ['a', 'b'].forEach((s) => { const v = document.getElementById(s + '-video');"
                " v.pause(); v.currentTime = Math.max(0, v.duration - 0.05); })"
            )
            page.wait_for_timeout(500)
            shot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(shot), full_page=True)
            page.keyboard.press("1")
            assert confirmation(page).startswith("Saved “A better”")
            browser.close()
        run.join(30)
    finally:
        oracle.close()
    assert result == [1.0] and shot.stat().st_size > 10_000
    assert [(c.episode_a, c.label) for c in store.comparisons()] == [("it3-reach-17", 1.0)]
    store.close()
