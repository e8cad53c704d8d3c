// Rating page of arl_wrappers: polls the training run for the query waiting on the
// page (an episode to rate, or two episodes to compare), shows the video(s) and
// outcomes, and posts the answer (or a skip). No dependencies.
"use strict";

(function () {
  const app = document.getElementById("app");
  if (!app) return;
  const token = app.dataset.token;
  const low = Number(app.dataset.low);
  const high = Number(app.dataset.high);
  const POLL_MS = 700;

  const el = (id) => document.getElementById(id);
  const progress = el("progress");
  const waiting = el("waiting");
  const waitingText = el("waiting-text");
  const query = el("query");
  const video = el("video");
  const image = el("video-image");
  const noVideo = el("no-video");
  const replayWarning = el("replay-warning");
  const rows = el("outcome-rows");
  const prediction = el("prediction");
  const form = el("rating-form");
  const slider = el("rating-slider");
  const number = el("rating-number");
  const submitButton = el("submit");
  const skipButton = el("skip");
  const message = el("message");
  const confirm = el("confirm");
  const compare = el("compare");
  const compareMessage = el("compare-message");
  const answerButtons = [el("answer-a"), el("answer-b"), el("answer-equal")];
  const compareSkip = el("compare-skip");
  const LABEL_TEXT = { 1: "A better", 0: "B better", 0.5: "Equal" };

  let currentId = null;
  let currentKind = null;
  let busy = false;
  let touched = false;

  function withToken(path) {
    const url = new URL(path, window.location.origin);
    url.searchParams.set("token", token);
    return url.pathname + url.search;
  }

  async function api(path, body) {
    const options = { headers: { "X-ARL-Token": token }, cache: "no-store" };
    if (body !== undefined) {
      options.method = "POST";
      options.headers["Content-Type"] = "application/json";
      options.body = JSON.stringify(body);
    }
    const response = await fetch(path, options);
    let data = {};
    try {
      data = await response.json();
    } catch (err) {
      data = { detail: response.statusText };
    }
    return { ok: response.ok, status: response.status, data };
  }

  function say(text, kind) {
    message.textContent = text;
    message.className = "message" + (kind ? " " + kind : "");
  }

  function format(x) {
    if (x === null || x === undefined || Number.isNaN(x)) return "–";
    return Number(x).toPrecision(4).replace(/\.?0+(e|$)/, "$1");
  }

  function progressText(p, status, rater, kind) {
    const parts = [];
    const comparing = kind === "comparison" || p.session_comparisons > 0;
    if (rater) parts.push("Rater " + rater);
    if (p.iteration !== null && p.iteration !== undefined) parts.push("Iteration " + p.iteration);
    parts.push("queries so far: " + p.queries);
    if (!comparing || p.session) parts.push("rated here: " + p.session);
    if (comparing) parts.push("compared here: " + p.session_comparisons);
    if (p.stored !== null && p.stored !== undefined) {
      const stored = comparing || p.stored_comparisons
        ? p.stored + " ratings and " + (p.stored_comparisons || 0) + " comparisons"
        : String(p.stored);
      parts.push(stored + " stored in run “" + p.run_id + "”");
    }
    if (status === "closed") parts.push("the training run has ended");
    return parts.join(" · ");
  }

  function setBusy(value) {
    busy = value;
    submitButton.disabled = value;
    skipButton.disabled = value;
    for (const b of answerButtons) b.disabled = value;
    compareSkip.disabled = value;
  }

  function confirmText(text, notice) {
    confirm.textContent = text;
    confirm.className = "confirm" + (notice ? " notice" : "");
  }

  // A server message as a sentence of its own ("you already ..." -> "You already ...").
  function sentence(text) {
    return text.charAt(0).toUpperCase() + text.slice(1) + ".";
  }

  // A 404/409 to an answer: the query no longer waits (or was never this page's).
  // When this rater finished it themselves ("yours"), their answer is saved: say so,
  // not "Not saved". Returns true when the page should move on.
  function refused(r, prefix, fallback) {
    if (r.status !== 409 && r.status !== 404) return false;
    if (r.data.yours && r.data.detail) {
      confirmText(sentence(r.data.detail), false);
    } else {
      confirmText(prefix + (r.data.detail || fallback) + ".", true);
    }
    return true;
  }

  // One episode's video, outcome table, replay warning and prediction.
  function fillEpisode(ids, ep, name) {
    ids.rows.replaceChildren(
      ...ep.outcome.map((f) => {
        const tr = document.createElement("tr");
        const th = document.createElement("th");
        th.scope = "row";
        th.textContent = f.name;
        const td = document.createElement("td");
        td.className = "num";
        td.textContent = format(f.value);
        tr.append(th, td);
        return tr;
      })
    );
    ids.video.hidden = true;
    ids.image.hidden = true;
    ids.noVideo.hidden = true;
    ids.video.removeAttribute("src");
    if (ep.video && ep.video.kind === "video") {
      ids.video.src = withToken(ep.video.url);
      ids.video.hidden = false;
      ids.video.load();
      const played = ids.video.play();
      if (played && played.catch) played.catch(() => {});
    } else if (ep.video && ep.video.kind === "image") {
      ids.image.src = withToken(ep.video.url);
      ids.image.alt = "Replay of " + name + " (animated)";
      ids.image.hidden = false;
    } else {
      ids.noVideo.hidden = false;
    }
    ids.warning.hidden = !ep.replay_warning;
    ids.warning.textContent = ep.replay_warning ? "Note: " + ep.replay_warning + "." : "";
    if (ep.prediction) {
      ids.prediction.hidden = false;
      ids.prediction.textContent =
        ep.prediction.mean === null
          ? "Model prediction: none yet (no ratings)."
          : "Model prediction: " + format(ep.prediction.mean) + " ± " +
            format(ep.prediction.std) + " (posterior mean ± 1 std).";
    } else {
      ids.prediction.hidden = true;
    }
  }

  function sideIds(side) {
    return {
      video: el(side + "-video"),
      image: el(side + "-video-image"),
      noVideo: el(side + "-no-video"),
      warning: el(side + "-replay-warning"),
      rows: el(side + "-outcome-rows"),
      prediction: el(side + "-prediction"),
    };
  }
  const sides = { a: sideIds("a"), b: sideIds("b") };

  function showQuery(q) {
    currentId = q.id;
    currentKind = "rating";
    touched = false;
    el("episode-id").textContent = q.episode_id;
    const ids = { video, image, noVideo, warning: replayWarning, rows, prediction };
    fillEpisode(ids, q, "episode " + q.episode_id);
    slider.value = String((low + high) / 2);
    number.value = "";
    say("", "");
    setBusy(false);
    waiting.hidden = true;
    compare.hidden = true;
    pauseSides();
    query.hidden = false;
    slider.focus();
  }

  function pauseSides() {
    for (const s of Object.values(sides)) s.video.pause();
  }

  function showComparison(q) {
    currentId = q.id;
    currentKind = "comparison";
    el("a-episode-id").textContent = q.a.episode_id;
    el("b-episode-id").textContent = q.b.episode_id;
    fillEpisode(sides.a, q.a, "episode A (" + q.a.episode_id + ")");
    fillEpisode(sides.b, q.b, "episode B (" + q.b.episode_id + ")");
    compareMessage.textContent = "";
    compareMessage.className = "message";
    setBusy(false);
    waiting.hidden = true;
    query.hidden = true;
    video.pause();
    compare.hidden = false;
    answerButtons[0].focus();
  }

  // Back to the waiting card (after an answer, a skip, or a 409: someone else answered).
  function moveOn(text) {
    currentId = null;
    currentKind = null;
    query.hidden = true;
    compare.hidden = true;
    video.pause();
    pauseSides();
    waiting.hidden = false;
    waitingText.textContent = text || "Waiting for the next episode…";
  }

  function showWaiting(state) {
    currentId = null;
    currentKind = null;
    query.hidden = true;
    compare.hidden = true;
    waiting.hidden = false;
    video.pause();
    pauseSides();
    if (state.status === "closed") {
      waitingText.textContent = "The training run has ended. You can close this page.";
    } else if (state.status === "rendering") {
      const what = state.rendering_kind === "comparison" ? "episodes " : "episode ";
      waitingText.textContent = "Rendering " + what + state.rendering + "…";
    } else {
      waitingText.textContent = lastText(state) + "Waiting for the learner to pick an episode to rate…";
    }
  }

  // With several raters: who finished the last query ("ann answered the last query.").
  function lastText(state) {
    const last = state.last;
    if (!last || state.raters < 2) return "";
    const who = last.rater === state.rater ? "You" : last.rater;
    return who + (last.skipped ? " skipped" : " answered") + " the last query. ";
  }

  async function poll() {
    let state;
    try {
      const r = await api("/api/state");
      if (!r.ok) {
        progress.textContent = "Cannot read the run's state: " + (r.data.detail || r.status);
        return;
      }
      state = r.data;
    } catch (err) {
      progress.textContent = "Lost contact with the training run; retrying…";
      return;
    }
    progress.textContent = progressText(
      state.progress,
      state.status,
      state.raters > 1 ? state.rater : null,
      state.kind
    );
    if (state.query) {
      if (state.query.id !== currentId && !busy) {
        if (state.query.kind === "comparison") showComparison(state.query);
        else showQuery(state.query);
      }
    } else if (!busy) {
      showWaiting(state);
    }
  }

  slider.addEventListener("input", () => {
    touched = true;
    number.value = slider.value;
  });
  number.addEventListener("input", () => {
    touched = number.value !== "";
    if (number.value !== "" && Number.isFinite(Number(number.value))) slider.value = number.value;
  });

  async function submit() {
    if (busy || !currentId) return;
    const text = number.value.trim();
    if (!touched || text === "") {
      say("Set a rating with the slider or the number box first.", "error");
      return;
    }
    const value = Number(text);
    if (!Number.isFinite(value) || value < low || value > high) {
      say("The rating must be a number from " + low + " to " + high + ".", "error");
      number.focus();
      return;
    }
    setBusy(true);
    const id = currentId;
    try {
      const r = await api("/api/rate", { query_id: id, rating: value });
      if (r.ok) {
        const what = r.data.status === "saved" ? "Saved" : "Sent";
        confirmText(
          what + " rating " + format(r.data.rating) + " for episode " + r.data.episode_id + "."
        );
        moveOn();
      } else if (refused(r, "Not saved: ", "this episode no longer waits")) {
        moveOn();
      } else {
        say("Not saved: " + (r.data.detail || r.status), "error");
      }
    } catch (err) {
      say("Not saved: the training run did not answer. Try again.", "error");
    } finally {
      setBusy(false);
    }
  }

  async function skip() {
    if (busy || !currentId) return;
    setBusy(true);
    try {
      const r = await api("/api/skip", { query_id: currentId });
      if (r.ok) {
        confirmText(
          r.data.episode_id !== undefined
            ? "Skipped episode " + r.data.episode_id + "."
            : "Skipped the comparison of " + r.data.episode_a + " and " + r.data.episode_b + "."
        );
        moveOn();
      } else if (refused(r, "Not skipped: ", "this query no longer waits")) {
        moveOn();
      } else if (currentKind === "comparison") {
        compareMessage.textContent = "Could not skip: " + (r.data.detail || r.status);
        compareMessage.className = "message error";
      } else {
        say("Could not skip: " + (r.data.detail || r.status), "error");
      }
    } catch (err) {
      const text = "Could not skip: the training run did not answer. Try again.";
      if (currentKind === "comparison") compareMessage.textContent = text;
      else say(text, "error");
    } finally {
      setBusy(false);
    }
  }

  form.addEventListener("submit", (event) => {
    event.preventDefault();
    submit();
  });
  slider.addEventListener("keydown", (event) => {
    if (event.key === "Enter") {
      event.preventDefault();
      submit();
    }
  });
  skipButton.addEventListener("click", skip);
  async function answerComparison(label) {
    if (busy || !currentId || currentKind !== "comparison") return;
    setBusy(true);
    const id = currentId;
    try {
      const r = await api("/api/compare", { query_id: id, label: label });
      if (r.ok) {
        const what = r.data.status === "saved" ? "Saved" : "Sent";
        confirmText(
          what + " “" + LABEL_TEXT[r.data.label] + "” for " + r.data.episode_a + " (A) vs " +
            r.data.episode_b + " (B)."
        );
        moveOn("Waiting for the next comparison…");
      } else if (refused(r, "Not saved: ", "this comparison no longer waits")) {
        moveOn();
      } else {
        compareMessage.textContent = "Not saved: " + (r.data.detail || r.status);
        compareMessage.className = "message error";
      }
    } catch (err) {
      compareMessage.textContent = "Not saved: the training run did not answer. Try again.";
      compareMessage.className = "message error";
    } finally {
      setBusy(false);
    }
  }

  for (const button of answerButtons) {
    button.addEventListener("click", () => answerComparison(Number(button.dataset.label)));
  }
  compareSkip.addEventListener("click", skip);

  const COMPARE_KEYS = { "1": 1, "2": 0, "=": 0.5 };
  document.addEventListener("keydown", (event) => {
    if (event.ctrlKey || event.metaKey || event.altKey || event.repeat) return;
    const isSkip = event.key === "s" || event.key === "S";
    if (!compare.hidden) {
      if (Object.prototype.hasOwnProperty.call(COMPARE_KEYS, event.key)) {
        event.preventDefault();
        answerComparison(COMPARE_KEYS[event.key]);
      } else if (isSkip) {
        event.preventDefault();
        skip();
      }
      return;
    }
    const inText = event.target === number;
    if (isSkip && !inText && !query.hidden) {
      event.preventDefault();
      skip();
    }
  });

  poll();
  window.setInterval(poll, POLL_MS);
})();
