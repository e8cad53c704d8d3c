// Rating page of arl_wrappers: polls the training run for the episode to rate,
// shows its video and outcome, and posts the rating (or a skip). No dependencies.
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

  let currentId = null;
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

  function progressText(p, status) {
    const parts = [];
    if (p.iteration !== null && p.iteration !== undefined) parts.push("Iteration " + p.iteration);
    parts.push("queries so far: " + p.queries);
    parts.push("rated here: " + p.session);
    if (p.stored !== null && p.stored !== undefined) {
      parts.push(p.stored + " stored in run “" + p.run_id + "”");
    }
    if (status === "closed") parts.push("the training run has ended");
    return parts.join(" · ");
  }

  function setBusy(value) {
    busy = value;
    submitButton.disabled = value;
    skipButton.disabled = value;
  }

  function showQuery(q) {
    currentId = q.id;
    touched = false;
    el("episode-id").textContent = q.episode_id;
    rows.replaceChildren(
      ...q.outcome.map((f) => {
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
    video.hidden = true;
    image.hidden = true;
    noVideo.hidden = true;
    video.removeAttribute("src");
    if (q.video && q.video.kind === "video") {
      video.src = withToken(q.video.url);
      video.hidden = false;
      video.load();
      const played = video.play();
      if (played && played.catch) played.catch(() => {});
    } else if (q.video && q.video.kind === "image") {
      image.src = withToken(q.video.url);
      image.alt = "Replay of episode " + q.episode_id + " (animated)";
      image.hidden = false;
    } else {
      noVideo.hidden = false;
    }
    replayWarning.hidden = !q.replay_warning;
    replayWarning.textContent = q.replay_warning ? "Note: " + q.replay_warning + "." : "";
    if (q.prediction) {
      prediction.hidden = false;
      prediction.textContent =
        q.prediction.mean === null
          ? "Model prediction: none yet (no ratings)."
          : "Model prediction: " + format(q.prediction.mean) + " ± " + format(q.prediction.std) +
            " (posterior mean ± 1 std).";
    } else {
      prediction.hidden = true;
    }
    slider.value = String((low + high) / 2);
    number.value = "";
    say("", "");
    setBusy(false);
    waiting.hidden = true;
    query.hidden = false;
    slider.focus();
  }

  function showWaiting(state) {
    currentId = null;
    query.hidden = true;
    waiting.hidden = false;
    video.pause();
    if (state.status === "closed") {
      waitingText.textContent = "The training run has ended. You can close this page.";
    } else if (state.status === "rendering") {
      waitingText.textContent = "Rendering episode " + state.rendering + "…";
    } else {
      waitingText.textContent = "Waiting for the learner to pick an episode to rate…";
    }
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
    progress.textContent = progressText(state.progress, state.status);
    if (state.query) {
      if (state.query.id !== currentId) showQuery(state.query);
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
        confirm.textContent =
          what + " rating " + format(r.data.rating) + " for episode " + r.data.episode_id + ".";
        currentId = null;
        query.hidden = true;
        waiting.hidden = false;
        waitingText.textContent = "Waiting for the next episode…";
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
        confirm.textContent = "Skipped episode " + r.data.episode_id + ".";
        currentId = null;
        query.hidden = true;
        waiting.hidden = false;
        waitingText.textContent = "Waiting for the next episode…";
      } else {
        say("Could not skip: " + (r.data.detail || r.status), "error");
      }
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
  document.addEventListener("keydown", (event) => {
    const inText = event.target === number;
    if ((event.key === "s" || event.key === "S") && !inText && !event.ctrlKey && !event.metaKey &&
        !event.altKey && !query.hidden) {
      event.preventDefault();
      skip();
    }
  });

  poll();
  window.setInterval(poll, POLL_MS);
})();
