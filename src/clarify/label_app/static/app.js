// The labelling page: shows the query the server hands out, sends the answer for exactly the pair
// on screen (its id and both segment starts), and polls while the server renders or retrains.
"use strict";

const params = new URLSearchParams(location.search);
const token = params.get("token");
const NAME = /^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$/;
let labeler = params.get("labeler") || localStorage.getItem("clarify-labeler");
let state = null;      // last /api/state answer
let shown = null;      // the query whose videos are on screen: the one an answer refers to
let shownAt = 0;       // when both its videos could play
let busy = false;
let pollTimer = null;

const $ = (id) => document.getElementById(id);

async function api(path, body) {
  const headers = { "Accept": "application/json" };
  if (token) headers["Authorization"] = "Bearer " + token;
  const options = { headers, method: body ? "POST" : "GET" };
  if (body) {
    headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  const response = await fetch(path, options);
  const payload = await response.json().catch(() => ({ error: response.statusText }));
  if (!response.ok) throw new Error(payload.error || response.statusText);
  return payload;
}

function setBar(bar, text, done, total) {
  $(bar).style.width = total ? (100 * done / total).toFixed(1) + "%" : "0%";
  $(text).textContent = total ? `${done} / ${total}` : "";
}

function showInstructions(inst) {
  const box = $("instructions");
  if (box.dataset.task === inst.task) return;
  box.dataset.task = inst.task;
  box.replaceChildren();
  const purpose = document.createElement("p");
  purpose.innerHTML = "<b>Task purpose.</b> ";
  purpose.append(inst.purpose);
  const steps = document.createElement("ol");
  for (const step of inst.steps) {
    const li = document.createElement("li");
    li.textContent = step;
    steps.append(li);
  }
  const keys = document.createElement("p");
  keys.className = "keys";
  keys.textContent = inst.keys;
  box.append(purpose, steps, keys);
}

let generation = 0;     // bumped whenever the videos change, so a late event of an older pair is ignored
let displaying = null;  // "batch:query" of the videos on screen (or loading)

function showQuery(query) {
  const key = query ? `${state.batch.id}:${query.id}` : null;
  if (key === displaying) return;
  displaying = key;
  shown = null;
  const mine = ++generation;
  const left = $("left"), right = $("right");
  document.body.dataset.shownQuery = "";
  if (!query) {
    left.removeAttribute("src"); right.removeAttribute("src");
    return;
  }
  const candidate = { ...query, batch: state.batch.id };
  let loaded = 0;
  const ready = () => {
    if (mine !== generation || ++loaded < 2) return;
    left.currentTime = 0; right.currentTime = 0;    // same length and frame rate: start together
    left.play().catch(() => {}); right.play().catch(() => {});
    shown = candidate;
    shownAt = performance.now();
    document.body.dataset.shownQuery = String(candidate.id);
    updateButtons();
  };
  const failed = () => { if (mine === generation) $("error").textContent = "a video failed to load; reload the page"; };
  for (const video of [left, right]) {
    video.addEventListener("loadeddata", ready, { once: true });
    video.addEventListener("error", failed, { once: true });
  }
  left.src = query.left; right.src = query.right;
  $("left-id").textContent = "segment " + query.start0;
  $("right-id").textContent = "segment " + query.start1;
}

function updateButtons() {
  const canAnswer = !!(state && state.query && shown && shown.id === state.query.id) && !busy;
  for (const b of document.querySelectorAll("#answer-buttons button")) b.disabled = !canAnswer;
  $("btn-undo").disabled = !(state && state.can_undo) || busy;
  $("btn-submit").disabled = !(state && state.can_submit) || busy;
}

function showDone(s) {
  const done = $("done");
  done.hidden = s.phase !== "finished";
  if (done.hidden) return;
  done.replaceChildren();
  const p = document.createElement("p");
  p.textContent = s.message;
  done.append(p);
  if (s.next_step) {
    const next = document.createElement("p");
    next.innerHTML = "Next, train the policy on these labels: <code></code>";
    next.querySelector("code").textContent = s.next_step;
    done.append(next);
  }
  if (s.results) {
    const r = s.results;
    const table = document.createElement("table");
    table.innerHTML = "<tr><th>return difference</th><th>pairs</th><th>clarity ratio</th><th>accuracy</th></tr>";
    for (const row of r.per_rd) {
      const tr = document.createElement("tr");
      for (const v of [row.rd, row.pairs, row.clarity_ratio.toFixed(2), row.accuracy == null ? "-" : row.accuracy.toFixed(2)]) {
        const td = document.createElement("td");
        td.textContent = String(v);
        tr.append(td);
      }
      table.append(tr);
    }
    const fit = document.createElement("p");
    const t = r.teacher;
    fit.textContent = `Fitted scripted teacher: skip rate ε = ${t.skip_rate.toFixed(3)} (${t.skip_rule} rule)` +
      (t.rationality ? `, β = ${t.rationality.toPrecision(3)}` : `, mistake probability ${t.mistake_prob.toFixed(2)}`);
    done.append(table, fit);
  }
}

function render() {
  const s = state;
  $("title").textContent = (s.mode === "calibrate" ? "Calibration: " : "Labelling: ") + s.task;
  $("who").textContent = "labeler: " + s.labeler;
  showInstructions(s.instructions);
  const b = s.batch;
  setBar("batch-bar", "batch-text", b ? b.answered : 0, b ? b.size : 0);
  $("run-label").textContent = s.mode === "calibrate" ? "Your pairs" : "Whole run";
  setBar("run-bar", "run-text", s.progress.labels, s.progress.budget);
  const busyPhase = ["starting", "proposing", "training"].includes(s.phase) || (s.phase === "labelling" && !s.query && !s.can_submit);
  $("status").textContent = s.phase === "finished" ? "" : s.message;
  $("status").className = busyPhase ? "busy" : "";
  document.body.dataset.phase = s.phase;
  document.body.dataset.batch = b ? String(b.id) : "";
  $("pair").hidden = !s.query;
  $("answer-buttons").hidden = !s.query;
  $("btn-submit").hidden = !s.can_submit;
  $("btn-undo").hidden = s.phase !== "labelling";
  showQuery(s.query);
  showDone(s);
  updateButtons();
  clearTimeout(pollTimer);
  if (!s.query && !s.can_submit && s.phase !== "finished" && s.phase !== "error") pollTimer = setTimeout(refresh, 700);
}

async function refresh() {
  try {
    state = await api("/api/state?labeler=" + encodeURIComponent(labeler));
    render();
  } catch (error) {
    $("error").textContent = error.message;
    clearTimeout(pollTimer);
    pollTimer = setTimeout(refresh, 2000);
  }
}

async function act(path, body) {
  if (busy) return;
  busy = true;
  updateButtons();
  try {
    await api(path, body);
    $("error").textContent = "";
  } catch (error) {
    $("error").textContent = error.message;   // e.g. someone else answered this query first
  } finally {
    busy = false;
  }
  await refresh();
}

function answer(value) {
  if (!shown || !state.query || shown.id !== state.query.id || busy) return;
  act("/api/answer", {
    labeler, batch: shown.batch, query: shown.id, start0: shown.start0, start1: shown.start1, answer: value,
    seconds: Math.round(performance.now() - shownAt) / 1000,
  });
}
const undo = () => state && state.can_undo && act("/api/undo", { labeler, batch: state.batch.id });
const submit = () => state && state.can_submit && act("/api/submit", { labeler, batch: state.batch.id });

document.addEventListener("keydown", (event) => {
  if (!state || event.target.tagName === "INPUT" || event.ctrlKey || event.metaKey || event.altKey) return;
  const actions = {
    ArrowLeft: () => answer("left"), "1": () => answer("left"),
    ArrowRight: () => answer("right"), "2": () => answer("right"),
    " ": () => answer("cant_tell"), "3": () => answer("cant_tell"),
    Backspace: undo, u: undo, U: undo, Enter: submit,
  };
  const run = actions[event.key];
  if (run) { event.preventDefault(); run(); }
});
for (const b of document.querySelectorAll("#answer-buttons button")) b.addEventListener("click", () => answer(b.dataset.answer));
$("btn-undo").addEventListener("click", undo);
$("btn-submit").addEventListener("click", submit);

function start() {
  $("who-form").hidden = true;
  $("app").hidden = false;
  refresh();
}
if (labeler && NAME.test(labeler)) {
  start();
} else {
  $("who-form").hidden = false;
  $("who-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const name = $("who-input").value.trim();
    if (!NAME.test(name)) return;
    labeler = name;
    localStorage.setItem("clarify-labeler", name);
    start();
  });
}
