"""``arl demo --oracle web`` end to end: two people in Chromium, a crash, a resumed run.

The demo runs as a subprocess (``arl demo --oracle web --query mixed --raters ann,bo``
on a small budget). A scripted person reads each query off the page — the outcome
table of the episode(s), the final joint angles — and answers what the paper's
programmed expert would (the true reward / 10 as a rating; the better of two as a
comparison, "equal" within 20 points); ann's and bo's pages show the same query and
both answer it at once (ratings with the slider + Enter, comparisons with the keys
1 / 2 / = or the buttons), so one is saved and the other gets "already answered".
After the first checkpoint and at least one saved answer of the next iteration, the
test kills the process (SIGKILL, while a query waits), starts the same command again
and answers until it finishes; then the store must hold every answer a page confirmed
as saved exactly once, with its rater and kind, nothing else, and the resumed run must
not have asked again about an episode (a pair) answered before the kill.

That test needs Debian's ``chromium``, the Playwright Python client (Playwright's own
browser download is not used) and libOSMesa (the videos are MuJoCo renders); the
others here (the noisy oracle's comparisons, the flags and settings refused, the step
replay of REPS episodes, checkpoints that do not fit) need none of them.
"""

from __future__ import annotations

import ctypes.util
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _browser import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

from arl_envs.five_link import FiveLinkReachEpisodicEnv, true_reward
from arl_wrappers.cli import main
from arl_wrappers.demo import (
    FIVE_LINK_OUTCOME_NAMES,
    STEP_ENV_ID,
    DemoConfig,
    as_step_episode,
    run_demo,
    step_episode,
)
from arl_wrappers.episode import Episode, Replay
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.store import RatingStore


def _missing(module: str) -> bool:
    return importlib.util.find_spec(module) is None


def _no_browser() -> str | None:
    """Why the browser test cannot run here (None: it can)."""
    if any(_missing(m) for m in ("fastapi", "imageio_ffmpeg", "playwright")):
        return "needs fastapi, imageio-ffmpeg and playwright (the ui and test extras)"
    if not Path(CHROMIUM).exists():
        return "needs chromium (apt-get install chromium)"
    if ctypes.util.find_library("OSMesa") is None:
        return "needs libOSMesa (apt-get install libosmesa6) to render MuJoCo"
    return None


NO_BROWSER = _no_browser()
needs_browser = pytest.mark.skipif(NO_BROWSER is not None, reason=NO_BROWSER or "")
needs_page = pytest.mark.skipif(_missing("fastapi"), reason="needs fastapi (the ui extra)")

#: the run's seed: one whose later iterations ask two answers or more, so that the kill
#: can come after an answer of the iteration in progress (seed 0 asks one per
#: iteration after the first since comparisons take the rating noise)
SEED = 1
RUN_ID = f"demo-web-seed{SEED}"
RATERS = ("ann", "bo")
#: a small budget: 3 iterations of 8 rollouts, at most 14 answers, small videos of
#: every 5th control step
BUDGET = ["--iterations", "3", "--samples", "8", "--max-queries", "14", "--seed", str(SEED)]
BUDGET += ["--video-size", "160", "--frame-skip", "5"]
ANSWER_TIMEOUT_S = 60.0

#: what the page shows: the waiting query's kind, episode ids and outcome values
READ_QUERY = """() => {
  const text = (id) => document.getElementById(id).textContent;
  const values = (id) => [...document.querySelectorAll('#' + id + ' td')]
    .map((td) => Number(td.textContent));
  const names = (id) => [...document.querySelectorAll('#' + id + ' th')]
    .map((th) => th.textContent);
  if (!document.getElementById('query').hidden) {
    return {kind: 'rating', ids: [text('episode-id')], outcomes: [values('outcome-rows')],
            names: names('outcome-rows'),
            warned: !document.getElementById('replay-warning').hidden};
  }
  if (!document.getElementById('compare').hidden) {
    return {kind: 'comparison', ids: [text('a-episode-id'), text('b-episode-id')],
            outcomes: [values('a-outcome-rows'), values('b-outcome-rows')],
            names: names('a-outcome-rows'),
            warned: !document.getElementById('a-replay-warning').hidden ||
                    !document.getElementById('b-replay-warning').hidden};
  }
  return null;
}"""

VIDEOS_PLAY = """(ids) => ids.every((id) => { const v = document.getElementById(id);
  return !v.hidden && v.readyState >= 2 && v.videoWidth > 0; })"""

KEY_OF = {1.0: "1", 0.0: "2", 0.5: "="}
BUTTON_OF = {1.0: "#answer-a", 0.0: "#answer-b", 0.5: "#answer-equal"}


# ------------------------------------------------------------------ the demo process
class Demo:
    """``arl demo --oracle web ...`` in a process group of its own; stdout collected."""

    def __init__(self, out: Path) -> None:
        argv = [sys.executable, "-m", "arl_wrappers.cli", "demo", "--oracle", "web"]
        argv += ["--query", "mixed", "--raters", ",".join(RATERS), "--out", str(out)]
        argv += [*BUDGET, "--no-progress"]
        env = {
            **os.environ,
            "MUJOCO_GL": "osmesa",
            "PYOPENGL_PLATFORM": "osmesa",
            "OMP_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
        }
        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            cwd=out.parent,
            start_new_session=True,  # its ffmpeg children die with it
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def urls(self, timeout: float = 90.0) -> dict[str, str]:
        """Rater → URL, from the lines printed before the first query."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = {}
            for line in list(self.lines):
                m = re.match(r"Rating page for (\w+): (http://\S+)$", line)
                if m:
                    found[m.group(1)] = m.group(2)
            if set(found) == set(RATERS):
                return found
            assert self.running, self.output()
            time.sleep(0.1)
        raise AssertionError(f"no rating page URLs within {timeout} s:\n{self.output()}")

    def asked(self) -> list[tuple[str, tuple[str, ...]]]:
        """Every query the run put on the page: ("rating", (id,)) / ("comparison", (a, b))."""
        out: list[tuple[str, tuple[str, ...]]] = []
        for line in list(self.lines):
            m = re.match(r"Episode (\S+) is waiting for a rating", line)
            if m:
                out.append(("rating", (m.group(1),)))
            m = re.match(r"Episodes (\S+) and (\S+) are waiting for a comparison", line)
            if m:
                out.append(("comparison", (m.group(1), m.group(2))))
        return out

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)
        self._reader.join(10)

    def finish(self, timeout: float = 60.0) -> int:
        rc = self.proc.wait(timeout)
        self._reader.join(10)
        return rc

    def output(self) -> str:
        return "\n".join(self.lines[-40:])


# ------------------------------------------------------------------ the scripted person
def answer_of(kind: str, outcomes: list[list[float]]) -> float:
    """The programmed person's answer to what the page shows (4-digit joint angles)."""
    rewards = [float(true_reward(np.asarray(o, dtype=np.float64))) for o in outcomes]
    if kind == "rating":
        return float(np.clip(round(rewards[0] / 10.0), 0, 100))
    if abs(rewards[0] - rewards[1]) < 20.0:
        return 0.5
    return 1.0 if rewards[0] > rewards[1] else 0.0


def iteration_of(episode_id: str) -> int:
    m = re.search(r"-it(\d+)-\d+$", episode_id)
    assert m, episode_id
    return int(m.group(1))


def checkpoint_iteration(out: Path) -> int | None:
    path = out / "agent.json"
    if not path.exists():
        return None
    return int(json.loads(path.read_text())["counters"]["iteration"])


class Person:
    """ann's and bo's pages (two browser contexts) answering whatever is asked."""

    def __init__(self, browser: Any) -> None:
        self.pages = {}
        for rater in RATERS:
            context = browser.new_context(viewport={"width": 1100, "height": 800})
            self.pages[rater] = context.new_page()
        #: confirmed as saved by a page: (kind, ids, answer, rater, run 0/1)
        self.saved: list[tuple[str, tuple[str, ...], float, str, int]] = []
        #: every answer's pair of page messages, for the failure report
        self.messages: list[dict[str, str]] = []
        self.videos_checked: set[str] = set()
        self.n = 0
        #: answers whose second rater got "already answered" (409)
        self.refused = 0

    def open(self, urls: dict[str, str]) -> None:
        for rater, page in self.pages.items():
            page.goto(urls[rater])

    def waiting_query(self, demo: Demo) -> dict[str, Any] | None:
        """The query both pages show (None once the run has ended)."""
        deadline = time.monotonic() + ANSWER_TIMEOUT_S
        while time.monotonic() < deadline:
            shown = [page.evaluate(READ_QUERY) for page in self.pages.values()]
            first = shown[0]
            if first is not None and all(
                q is not None and (q["kind"], q["ids"]) == (first["kind"], first["ids"])
                for q in shown
            ):
                return first
            if not demo.running:
                return None
            self.pages[RATERS[0]].wait_for_timeout(100)
        what = f"no query on both pages within {ANSWER_TIMEOUT_S} s"
        raise AssertionError(f"{what}:\n{demo.output()}")

    def answer(self, query: dict[str, Any], demo: Demo, run: int) -> None:
        """Both raters answer ``query`` back to back; one of them is saved."""
        kind, ids = query["kind"], tuple(query["ids"])
        assert query["names"] == FIVE_LINK_OUTCOME_NAMES
        assert not query["warned"], f"the replay of {ids} does not match its outcome"
        if kind not in self.videos_checked:  # the REPS episodes are shown as videos
            videos = ["video"] if kind == "rating" else ["a-video", "b-video"]
            for page in self.pages.values():
                page.wait_for_function(VIDEOS_PLAY, arg=videos, timeout=30_000)
            self.videos_checked.add(kind)
        value = answer_of(kind, query["outcomes"])
        order = RATERS if self.n % 2 == 0 else RATERS[::-1]
        self.n += 1
        for page in self.pages.values():
            page.evaluate("() => { document.getElementById('confirm').textContent = ''; }")
        if kind == "rating":
            for rater in order:
                self.pages[rater].fill("#rating-slider", str(int(value)))
            for rater in order:  # back to back: both requests race
                self.pages[rater].keyboard.press("Enter")
        else:  # the click first (it waits for the button), then the key, at once
            clicker, presser = order
            self.pages[clicker].click(BUTTON_OF[value])
            self.pages[presser].keyboard.press(KEY_OF[value])
        said = self._confirmations(demo)
        self.messages.append(said)
        winners = [r for r, text in said.items() if text.startswith("Saved")]
        assert len(winners) == 1, said
        (winner,) = winners
        for rater, text in said.items():
            if rater != winner and text:
                assert text.startswith("Not saved:") and f"answered by {winner}" in text, said
                self.refused += 1
        if kind == "rating":
            assert said[winner] == f"Saved rating {int(value)} for episode {ids[0]}.", said
        else:
            label = {1.0: "A better", 0.0: "B better", 0.5: "Equal"}[value]
            assert said[winner] == f"Saved “{label}” for {ids[0]} (A) vs {ids[1]} (B).", said
        self.saved.append((kind, ids, value, winner, run))

    def _confirmations(self, demo: Demo) -> dict[str, str]:
        """Each rater's page message: the winner's "Saved ...", the other's 409 "Not
        saved: ... already answered by ..." (or "" when that page had moved on to the
        waiting card before its answer left, or the run ended first)."""
        said = dict.fromkeys(RATERS, "")
        deadline = time.monotonic() + 20
        saved_at: float | None = None
        while time.monotonic() < deadline:
            for rater, page in self.pages.items():
                said[rater] = said[rater] or page.text_content("#confirm") or ""
            if all(said.values()):
                return said
            if any(text.startswith("Saved") for text in said.values()):
                saved_at = saved_at or time.monotonic()
                if time.monotonic() - saved_at > 3:
                    return said
            self.pages[RATERS[0]].wait_for_timeout(50)
        raise AssertionError(f"no page confirmed the answer ({said}):\n{demo.output()}")


# ------------------------------------------------------------------ the test
@needs_browser
def test_web_demo_two_raters_killed_and_resumed(tmp_path: Path) -> None:
    from playwright import sync_api

    t0 = time.monotonic()
    out = tmp_path / "demo"
    demo = Demo(out)
    asked_before: list[tuple[str, tuple[str, ...]]] = []
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            person = Person(browser)
            first_urls = demo.urls()
            person.open(first_urls)
            # ---- the first run, killed mid-iteration while a query waits
            killed_at: int | None = None
            while killed_at is None:
                query = person.waiting_query(demo)
                assert query is not None, f"the run ended before the kill:\n{demo.output()}"
                done = checkpoint_iteration(out)
                this_iteration = [s for s in person.saved if done and iteration_of(s[1][0]) == done]
                if done and this_iteration and iteration_of(query["ids"][0]) == done:
                    demo.kill()
                    killed_at = done
                    break
                person.answer(query, demo, run=0)
            asked_before = demo.asked()
            saved_before = list(person.saved)
            assert saved_before and killed_at >= 1
            # ---- the same command again: resumes at the checkpoint
            demo = Demo(out)
            urls = demo.urls()
            for rater in RATERS:  # the raters keep their tokens (stored in ratings.db)
                assert urls[rater].split("token=")[1] == first_urls[rater].split("token=")[1]
            person.open(urls)
            while (query := person.waiting_query(demo)) is not None:
                person.answer(query, demo, run=1)
            rc = demo.finish()
            browser.close()
    finally:
        if demo.running:
            demo.kill()
    wall = time.monotonic() - t0
    assert rc == 0, demo.output()
    lines = demo.lines
    n_before = len(saved_before)
    resumed = [ln for ln in lines if ln.startswith("Resuming run")]
    assert resumed == [
        f"Resuming run {RUN_ID} at iteration {killed_at} of 3 ({out / 'agent.json'}) "
        f"with {n_before} stored answers"
    ], lines[:5]
    summary = lines[-1]
    assert summary.startswith("five-link reaching, REPS + EPD: final true reward"), summary
    assert f"{len(person.saved)} answers (" in summary, summary
    assert f"{n_before} of them from the store" in summary, summary

    # ---- the store: every confirmed answer exactly once, nothing else
    with RatingStore(out / "ratings.db", run_id=RUN_ID) as store:
        assert store.runs() == [RUN_ID]
        ratings = [(r.episode_id, r.rating, r.rater) for r in store.records()]
        comparisons = [(c.episode_a, c.episode_b, c.label, c.rater) for c in store.comparisons()]
        metadata = [r.metadata for r in store.records()] + [c.metadata for c in store.comparisons()]
    want_ratings = [(ids[0], v, r) for kind, ids, v, r, _ in person.saved if kind == "rating"]
    want_pairs = [(*ids, v, r) for kind, ids, v, r, _ in person.saved if kind == "comparison"]
    assert sorted(ratings) == sorted(want_ratings)  # none lost, none extra
    assert sorted(comparisons) == sorted(want_pairs)
    assert len({r[0] for r in ratings}) == len(ratings)  # no episode rated twice
    assert len({c[:2] for c in comparisons}) == len(comparisons)  # no pair stored twice
    assert want_ratings and want_pairs, person.saved  # both kinds were asked
    assert {r for *_, r, _ in person.saved} == set(RATERS), person.messages
    assert person.refused >= 1, person.messages  # the two raters did race
    assert all(m["ui"] == "web" and isinstance(m["iteration"], int) for m in metadata)

    # ---- the resumed run asked nothing again that was answered before the kill
    asked_after = demo.asked()
    rated_before = {ids[0] for kind, ids, *_ in saved_before if kind == "rating"}
    pairs_before = {frozenset(ids) for kind, ids, *_ in saved_before if kind == "comparison"}
    again = [
        (kind, ids)
        for kind, ids in asked_after
        if (kind == "rating" and ids[0] in rated_before)
        or (kind == "comparison" and frozenset(ids) in pairs_before)
    ]
    assert again == [], (again, asked_before)
    assert all(iteration_of(ids[0]) >= killed_at for _, ids in asked_after)
    assert checkpoint_iteration(out) == 3
    history = (out / "history.csv").read_text().strip().splitlines()
    assert len(history) == 4 and history[0].startswith("iteration,")
    print(f"web demo: {len(person.saved)} answers ({n_before} before the kill) in {wall:.0f} s")


# ------------------------------------------------------------------ without a browser
@pytest.mark.parametrize("query", ["comparison", "mixed"])
def test_the_noisy_oracle_answers_comparisons(tmp_path: Path, query: str, capsys) -> None:
    out = tmp_path / "d"
    argv = ["demo", "--query", query, "--iterations", "2", "--samples", "8"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    with RatingStore(out / "ratings.db") as store:
        (run,) = store.runs()
        ratings, pairs = store.records(run), store.comparisons(run)
    assert pairs and all(c.rater == "noisy-oracle" for c in pairs)
    assert (len(ratings) == 0) == (query == "comparison")
    n, r, c = len(ratings) + len(pairs), len(ratings), len(pairs)
    kinds = f"{r} rating{'' if r == 1 else 's'}, {c} comparison{'' if c == 1 else 's'}"
    assert f"with {n} answers ({kinds})" in line
    assert not (out / "agent.json").exists()  # only the web run keeps a checkpoint


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--raters", "ann,bo"], "--raters: only with --oracle web"),
        (["--timeout", "30"], "--timeout: only with --oracle web"),
        (["--port", "8000"], "--port: only with --oracle web"),
        (["--oracle", "web", "--raters", "ann,ann"], "argument --raters: rater 'ann' is given"),
        (["--oracle", "web", "--raters", "ann,"], "argument --raters: expected"),
        (["--oracle", "web", "--timeout", "0"], "argument --timeout: expected seconds > 0"),
        (["--oracle", "web", "--timeout", "nan"], "argument --timeout: expected seconds > 0"),
        (["--oracle", "person"], "argument --oracle: invalid choice"),
        (["--query", "pairs"], "argument --query: invalid choice"),
        (["--samples", "1"], "argument --samples"),
        (["--max-queries", "0"], "argument --max-queries"),
        (["--oracle", "web", "--port", "70000"], "argument --port"),
        (["--oracle", "web", "--video-size", "8"], "argument --video-size"),
        (["--oracle", "web", "--host", "192.0.2.1"], "--host: '192.0.2.1' is not a loopback"),
    ],
)
def test_bad_demo_flags_are_refused_before_anything_is_written(
    tmp_path: Path, argv: list[str], needle: str, capsys
) -> None:
    out = tmp_path / "d"
    try:
        code = main(["demo", *argv, "--out", str(out)])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    assert needle in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"oracle": "person"}, "oracle"),
        ({"query": "pairs"}, "query"),
        ({"raters": ["ann"]}, "raters"),  # several raters need the web page
        ({"oracle": "web", "raters": ["ann", "ann"]}, "raters"),
        ({"oracle": "web", "raters": []}, "raters"),
        ({"oracle": "web", "port": 70000}, "port"),
        ({"oracle": "web", "timeout": 0}, "timeout"),
        ({"oracle": "web", "timeout": float("inf")}, "timeout"),
        ({"oracle": "web", "video_size": 8}, "video_size"),
        ({"oracle": "web", "frame_skip": 0}, "frame_skip"),
        ({"samples": 1}, "samples"),
        ({"max_queries": 0}, "max_queries"),
        ({"oracle": "web", "host": " "}, "host"),
        ({"oracle": "web", "host": "192.0.2.1"}, "host"),  # not loopback, no allow_remote
    ],
)
def test_bad_settings_name_the_field(tmp_path: Path, changes: dict[str, Any], field: str) -> None:
    out = tmp_path / "d"
    cfg = DemoConfig(out=str(out), progress_bar=False, **changes)
    with pytest.raises(ConfigurationError, match=rf"^{field}: "):
        run_demo(cfg)
    assert not out.exists()


def test_reps_episodes_replay_in_the_step_env() -> None:
    """The page's video replays the DMP's targets in the step env: it ends where the
    episodic env's rollout ended (the renderer's replay check, at 1e-6)."""
    env = FiveLinkReachEpisodicEnv()
    omega = np.random.default_rng(3).normal(0, 1.0, 100)
    outcome = env.rollout_batch(omega[None])["outcomes"][0]
    reps = Episode(outcome=outcome, episode_id="x-it0-1", replay=Replay(actions=[omega]))
    shown = as_step_episode(reps)
    assert shown.episode_id == reps.episode_id and shown.replay.env_id == STEP_ENV_ID
    assert np.array_equal(shown.outcome, outcome) and len(shown.replay.actions) == 100
    stepped = step_episode(omega, "x-it0-1")
    assert np.allclose(stepped.outcome, outcome, rtol=1e-6, atol=1e-6)
    assert stepped.replay.actions == shown.replay.actions
    assert len(stepped.trajectory.actions) == 100
    assert stepped.true_return == pytest.approx(float(true_reward(stepped.outcome)))
    assert as_step_episode(shown) is shown  # already a step-env episode


def _agent_file(out: Path, **overrides: Any) -> None:
    from arl_wrappers.policy_search import REPS, GaussianPolicy

    out.mkdir(parents=True, exist_ok=True)
    settings = {"seed": 0, "n_samples": 8, "epsilon": 0.5, **overrides}
    policy = GaussianPolicy(np.zeros(100), np.eye(100), diagonal=True)
    REPS(FiveLinkReachEpisodicEnv(), policy=policy, m_step="ml", **settings).save(
        out / "agent.json"
    )


@needs_page
@pytest.mark.parametrize(
    ("agent", "field"),
    [({"seed": 3}, "seed"), ({"n_samples": 10}, "samples"), ({"epsilon": 0.3}, "epsilon")],
)
def test_a_checkpoint_of_other_settings_is_refused(
    tmp_path: Path, agent: dict[str, Any], field: str
) -> None:
    out = tmp_path / "d"
    _agent_file(out, **agent)
    lines: list[str] = []
    cfg = DemoConfig(out=str(out), oracle="web", samples=8, progress_bar=False)
    with pytest.raises(ConfigurationError, match=rf"^{field}: .*agent\.json' continues a run"):
        run_demo(cfg, print_fn=lines.append)
    assert lines == []  # refused before the page's URL was printed


@needs_page
@pytest.mark.parametrize("with_agent", [False, True])
def test_answers_newer_than_the_checkpoint_are_refused(tmp_path: Path, with_agent: bool) -> None:
    """A store holding answers of iteration 2 with no (or an iteration-0) agent.json:
    the agent that asked them is gone, its episodes cannot be made again."""
    out = tmp_path / "d"
    out.mkdir()
    if with_agent:
        _agent_file(out)
    with RatingStore(out / "ratings.db", run_id="demo-web-seed0", outcome_dim=5) as store:
        ep = Episode(outcome=np.zeros(5), episode_id="seed0-it2-0")
        store.add_episode(ep, 50.0, rater="ann", metadata={"iteration": 2})
    cfg = DemoConfig(out=str(out), oracle="web", samples=8, progress_bar=False)
    state = "is at iteration 0" if with_agent else "is missing"
    with pytest.raises(ConfigurationError, match=rf"^out: .*answers of iteration 2, .*{state}"):
        run_demo(cfg, print_fn=lambda line: None)
