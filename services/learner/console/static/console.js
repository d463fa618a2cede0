// The a2pr console: plain JavaScript, no build step. It speaks the learner's API over the Connect
// protocol on the port that served it: unary calls are POSTs of JSON, WatchRun is a Connect
// server stream read with fetch. Errors are shown as the API words them ("code: message").
"use strict";

const SERVICE = "/a2pr.v1.Learner/";
const POLL_MS = 2000;
const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------------------------------------
// The API
// ---------------------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(code, message) {
    super(`${code}: ${message}`);
    this.code = code;
  }
}

function token() {
  return $("token").value.trim();
}

function headers(contentType) {
  const h = { "Content-Type": contentType, "Connect-Protocol-Version": "1" };
  if (token()) h.Authorization = `Bearer ${token()}`;
  return h;
}

async function call(method, request) {
  let response;
  try {
    response = await fetch(SERVICE + method, {
      method: "POST", headers: headers("application/json"), body: JSON.stringify(request || {}),
    });
  } catch (err) {
    throw new ApiError("unavailable", `the learner does not answer (${err.message})`);
  }
  const text = await response.text();
  let body = {};
  try { body = text ? JSON.parse(text) : {}; } catch (err) { body = { message: text }; }
  if (!response.ok) throw new ApiError(body.code || `http ${response.status}`, body.message || text);
  return body;
}

// A Connect server stream: each message is an envelope (1 flag byte, 4-byte big-endian length,
// the JSON); the last one has flag 2 and carries the end of the stream (and an error, if any).
async function stream(method, request, onMessage, signal) {
  const json = new TextEncoder().encode(JSON.stringify(request || {}));
  const frame = new Uint8Array(5 + json.length);
  new DataView(frame.buffer).setUint32(1, json.length);
  frame.set(json, 5);
  const response = await fetch(SERVICE + method, {
    method: "POST", headers: headers("application/connect+json"), body: frame, signal,
  });
  if (!response.ok) {
    const body = await response.json().catch(() => ({}));
    throw new ApiError(body.code || `http ${response.status}`, body.message || response.statusText);
  }
  const reader = response.body.getReader();
  const decoder = new TextDecoder();
  let buffer = new Uint8Array(0);
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    const joined = new Uint8Array(buffer.length + value.length);
    joined.set(buffer);
    joined.set(value, buffer.length);
    buffer = joined;
    while (buffer.length >= 5) {
      const view = new DataView(buffer.buffer, buffer.byteOffset, buffer.byteLength);
      const flags = view.getUint8(0);
      const length = view.getUint32(1);
      if (buffer.length < 5 + length) break;
      const message = JSON.parse(decoder.decode(buffer.subarray(5, 5 + length)) || "{}");
      buffer = buffer.slice(5 + length);
      if (flags & 2) {
        if (message.error) throw new ApiError(message.error.code, message.error.message || "");
        return;
      }
      onMessage(message);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Formatting
// ---------------------------------------------------------------------------------------------

const shortState = (state) => (state || "RUN_STATE_UNSPECIFIED").replace("RUN_STATE_", "");
const shortKind = (kind) => (kind || "").replace("EVAL_KIND_", "");
const fmt = (x, digits = 1) => (x === undefined || x === null || Number.isNaN(x) ? "" : Number(x).toFixed(digits));

function latest(run, kind) {
  let best = null;
  for (const e of run.latestEvaluations || []) {
    if (shortKind(e.kind) === kind && (!best || Number(e.step) > Number(best.step))) best = e;
  }
  return best;
}

function stateBadge(el, state) {
  el.textContent = shortState(state);
  el.className = `state ${shortState(state)}`;
}

// ---------------------------------------------------------------------------------------------
// Runs table and start form
// ---------------------------------------------------------------------------------------------

let schema = null;
let runsTimer = null;

async function refreshRuns() {
  try {
    const answer = await call("ListRuns", { pageSize: 100 });
    $("runs-error").textContent = "";
    const body = $("runs").querySelector("tbody");
    body.replaceChildren();
    for (const run of answer.runs || []) {
      const tr = document.createElement("tr");
      tr.dataset.runId = run.runId;
      const score = latest(run, "RETURNS");
      const value = latest(run, "VALUE");
      const cells = [
        null, shortState(run.state), run.spec.algorithm, run.spec.task,
        `${run.step || 0} / ${run.totalSteps || 0}`, fmt(run.stepsPerSecond),
        score ? `${fmt(score.normalizedScore)} @${score.step}` : "",
        value ? `${fmt(value.valueErrorMean, 3)} @${value.step}` : "",
      ];
      for (const [i, text] of cells.entries()) {
        const td = document.createElement("td");
        if (i === 0) {
          const a = document.createElement("a");
          a.href = `#/run/${encodeURIComponent(run.runId)}`;
          a.textContent = run.runId;
          td.append(a);
        } else if (i === 1) {
          const span = document.createElement("span");
          stateBadge(span, run.state);
          td.append(span);
        } else {
          td.textContent = text;
        }
        tr.append(td);
      }
      body.append(tr);
    }
  } catch (err) {
    $("runs-error").textContent = err.message;
  }
}

function fieldInput(field, value) {
  const label = document.createElement("label");
  label.title = field.doc || "";
  const name = document.createElement("span");
  name.className = "name";
  name.textContent = field.name;
  let input;
  if (field.choices) {
    input = document.createElement("select");
    for (const choice of field.choices) {
      const option = document.createElement("option");
      option.value = option.textContent = choice;
      input.append(option);
    }
    input.value = value;
  } else if (field.type === "boolean") {
    input = document.createElement("input");
    input.type = "checkbox";
    input.checked = Boolean(value);
  } else {
    input = document.createElement("input");
    input.type = field.type === "integer" || field.type === "number" ? "number" : "text";
    if (field.type === "number") input.step = "any";
    if (field.type === "number_list") input.placeholder = "e.g. 0.1,1";
    input.value = Array.isArray(value) ? value.join(",") : String(value);
  }
  input.name = field.name;
  input.dataset.type = field.type;
  const hint = document.createElement("span");
  hint.className = "hint";
  const bounds = [];
  if (field.positive) bounds.push("> 0");
  if (field.min !== undefined) bounds.push(`>= ${field.min}`);
  if (field.max !== undefined) bounds.push(`<= ${field.max}`);
  if (field.max_items !== undefined) bounds.push(`at most ${field.max_items}`);
  hint.textContent = `${(field.doc || "").split(". ")[0].replace(/\.$/, "")}${bounds.length ? ` (${bounds.join(", ")})` : ""}`;
  label.append(name, input, hint);
  return label;
}

function readInput(input) {
  const type = input.dataset.type;
  if (type === "boolean") return input.checked;
  const raw = input.value.trim();
  if (type === "integer") return raw === "" ? null : Number(raw);
  if (type === "number") return raw === "" ? null : Number(raw);
  if (type === "number_list") return raw === "" ? [] : raw.split(",").map((x) => Number(x.trim()));
  return raw;
}

function presetFor(algo, task) {
  const presets = schema.presets[algo] || {};
  return presets[task] || null;
}

function buildAlgoFields() {
  const form = $("start-form");
  const algo = form.elements.algorithm.value;
  const task = form.elements.task.value.trim();
  const preset = presetFor(algo, task);
  $("preset-note").textContent = preset ? `(the ${task} preset; changed ones are sent as overrides)` : "(defaults; changed ones are sent as overrides)";
  const box = $("algo-fields");
  box.replaceChildren();
  for (const field of schema.algorithms[algo] || []) {
    const start = preset && field.name in preset ? preset[field.name] : field.default;
    const label = fieldInput(field, start);
    const input = label.querySelector("input, select");
    input.dataset.start = JSON.stringify(start);
    input.addEventListener("input", () => label.classList.toggle("changed", JSON.stringify(readInput(input)) !== input.dataset.start));
    box.append(label);
  }
}

function buildForm() {
  const box = $("spec-fields");
  box.replaceChildren();
  for (const field of schema.fields) box.append(fieldInput(field, field.default)); // TrainConfig's defaults
  const task = $("start-form").elements.task;
  const list = document.createElement("datalist");
  list.id = "tasks";
  for (const name of schema.tasks) {
    const option = document.createElement("option");
    option.value = name;
    list.append(option);
  }
  box.append(list);
  task.setAttribute("list", "tasks");
  $("start-form").elements.algorithm.addEventListener("change", buildAlgoFields);
  task.addEventListener("change", buildAlgoFields);
  buildAlgoFields();
}

async function startRun(event) {
  event.preventDefault();
  const form = $("start-form");
  const spec = {};
  for (const input of $("spec-fields").querySelectorAll("input, select")) {
    const value = readInput(input);
    if (value === null || value === "" || (Array.isArray(value) && !value.length)) continue;
    spec[input.name] = value;
  }
  const overrides = {};
  for (const input of $("algo-fields").querySelectorAll("input, select")) {
    const value = readInput(input);
    if (JSON.stringify(value) !== input.dataset.start) overrides[input.name] = value;
  }
  if (Object.keys(overrides).length) spec.overrides = overrides;
  $("start-error").textContent = "";
  form.elements.start.disabled = true;
  try {
    const run = await call("StartTraining", { spec });
    location.hash = `#/run/${encodeURIComponent(run.runId)}`;
  } catch (err) {
    $("start-error").textContent = err.message;
  } finally {
    form.elements.start.disabled = false;
  }
}

// ---------------------------------------------------------------------------------------------
// One run's page
// ---------------------------------------------------------------------------------------------

// A chart over steps: series by name, points by step; uPlot draws it.
class Chart {
  constructor(el, unit) {
    this.el = el;
    this.unit = unit;
    this.series = new Map(); // name -> Map(step -> value)
    this.plot = null;
    this.el.dataset.points = "0";
    this.el.replaceChildren(Object.assign(document.createElement("div"), { className: "empty", textContent: "no points yet" }));
  }

  add(name, step, value) {
    if (value === undefined || value === null || !Number.isFinite(Number(value))) return;
    if (!this.series.has(name)) this.series.set(name, new Map());
    this.series.get(name).set(Number(step), Number(value));
    this.dirty = true;
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    const names = [...this.series.keys()];
    const steps = [...new Set(names.flatMap((n) => [...this.series.get(n).keys()]))].sort((a, b) => a - b);
    const data = [steps, ...names.map((n) => steps.map((s) => (this.series.get(n).has(s) ? this.series.get(n).get(s) : null)))];
    this.el.dataset.points = String(steps.length);
    const width = Math.max(320, this.el.clientWidth || 520);
    if (!this.plot || this.plot.series.length !== names.length + 1) {
      this.el.replaceChildren();
      const palette = ["#2458d6", "#d9480f", "#2b8a3e", "#862e9c", "#c92a2a", "#0b7285", "#5c940d", "#a61e4d"];
      this.plot = new uPlot({
        width, height: 240,
        scales: { x: { time: false } },
        axes: [{ label: "gradient step" }, { label: this.unit, size: 60 }],
        series: [{ label: "step" }, ...names.map((n, i) => ({ label: n, stroke: palette[i % palette.length], width: 1.5, spanGaps: true, points: { show: steps.length < 60 } }))],
      }, data, this.el);
    } else {
      this.plot.setData(data);
    }
  }
}

let page = null; // { runId, abort, charts, timer }

function leaveRun() {
  if (!page) return;
  page.abort.abort();
  clearInterval(page.timer);
  page = null;
}

function addEvaluation(charts, e) {
  const kind = shortKind(e.kind);
  if (kind === "RETURNS") charts.score.add("normalized score", e.step, e.normalizedScore);
  if (kind === "VALUE") {
    charts.value.add("Q estimate", e.step, e.qEstimateMean);
    charts.value.add("Monte-Carlo return", e.step, e.mcTrueMean);
    charts.value.add("error (estimate - return)", e.step, e.valueErrorMean);
  }
  if (kind === "NOISY") charts.noisy.add(`sigma ${e.noiseSigma || 0}`, e.step, e.normalizedScore);
}

function addProgress(charts, step, metrics) {
  for (const [name, value] of Object.entries(metrics || {})) {
    if (name.endsWith("_loss")) charts.losses.add(name, step, value);
  }
}

function showSummary(run) {
  const spec = run.spec || {};
  $("run-summary").textContent = `${spec.algorithm} on ${spec.task}` +
    (spec.dataset ? ` (dataset ${spec.dataset})` : "") +
    `, step ${run.step || 0} of ${run.totalSteps || 0}` +
    (run.stepsPerSecond ? `, ${fmt(run.stepsPerSecond)} steps/s` : "") +
    (run.error ? `; error: ${run.error}` : "");
}

function showRun(run) {
  if (page) page.run = run;
  $("run-id").textContent = run.runId;
  stateBadge($("run-state"), run.state);
  showSummary(run);
  const ended = ["COMPLETED", "STOPPED", "FAILED", "INTERRUPTED"].includes(shortState(run.state));
  $("stop").disabled = ended || shortState(run.state) === "STOPPING";
  const links = $("downloads");
  links.replaceChildren();
  (run.mcapFiles || []).forEach((file, i) => links.append(downloadLink(`/runs/${encodeURIComponent(run.runId)}/mcap/${i}`, `MCAP ${file.split("/").pop()}`)));
  links.append(downloadLink(`/runs/${encodeURIComponent(run.runId)}/export.csv`, "CSV export"));
}

// A download needs the bearer token, which a plain link cannot send: fetch, then save the blob.
function downloadLink(url, text) {
  const a = document.createElement("a");
  a.href = url;
  a.textContent = text;
  a.addEventListener("click", async (event) => {
    event.preventDefault();
    const response = await fetch(url, { headers: token() ? { Authorization: `Bearer ${token()}` } : {} });
    if (!response.ok) {
      $("run-error").textContent = await response.text();
      return;
    }
    const name = (response.headers.get("Content-Disposition") || "").match(/filename="([^"]+)"/);
    const save = document.createElement("a");
    save.href = URL.createObjectURL(await response.blob());
    save.download = name ? name[1] : text;
    save.click();
    setTimeout(() => URL.revokeObjectURL(save.href), 10000);
  });
  return a;
}

async function openRun(runId) {
  leaveRun();
  const charts = {
    score: new Chart($("chart-score"), "score"),
    value: new Chart($("chart-value"), "return"),
    noisy: new Chart($("chart-noisy"), "score"),
    losses: new Chart($("chart-losses"), "loss"),
  };
  page = { runId, abort: new AbortController(), charts, timer: setInterval(() => Object.values(charts).forEach((c) => c.draw()), 500) };
  const mine = page;
  $("run-error").textContent = "";
  $("run-id").textContent = runId;
  try {
    let pageToken = "";
    do {
      const answer = await call("ListEvaluations", { runId, pageSize: 1000, pageToken });
      (answer.results || []).forEach((e) => addEvaluation(charts, e));
      pageToken = answer.nextPageToken || "";
    } while (pageToken && page === mine);
    await stream("WatchRun", { runId }, (event) => {
      if (event.run) {
        showRun(event.run);
        addProgress(charts, event.run.step, event.run.latestMetrics);
      } else if (event.progress) {
        addProgress(charts, event.progress.step, event.progress.metrics);
        if (mine.run) {
          Object.assign(mine.run, { step: event.progress.step, stepsPerSecond: event.progress.stepsPerSecond });
          showSummary(mine.run);
        }
      } else if (event.evaluation) {
        addEvaluation(charts, event.evaluation);
      }
    }, mine.abort.signal);
    if (page === mine) showRun(await call("GetRun", { runId })); // the stream ended with the run
  } catch (err) {
    if (err.name !== "AbortError" && page === mine) $("run-error").textContent = err.message;
  }
}

async function stopRun() {
  if (!page) return;
  $("run-error").textContent = "";
  try {
    showRun(await call("StopTraining", { runId: page.runId }));
  } catch (err) {
    $("run-error").textContent = err.message;
  }
}

// ---------------------------------------------------------------------------------------------
// Routing: #/ is the runs page, #/run/<id> one run's
// ---------------------------------------------------------------------------------------------

function route() {
  const match = location.hash.match(/^#\/run\/(.+)$/);
  $("view-run").hidden = !match;
  $("view-runs").hidden = Boolean(match);
  clearInterval(runsTimer);
  if (match) {
    openRun(decodeURIComponent(match[1]));
  } else {
    leaveRun();
    $("runs").querySelector("tbody").replaceChildren(); // no stale rows: the next answer fills it
    refreshRuns();
    runsTimer = setInterval(refreshRuns, POLL_MS);
  }
}

async function main() {
  $("token").value = sessionStorage.getItem("a2pr-token") || "";
  $("token").addEventListener("change", () => {
    sessionStorage.setItem("a2pr-token", token());
    route();
  });
  $("start-form").addEventListener("submit", startRun);
  $("stop").addEventListener("click", stopRun);
  const response = await fetch("/schema.json");
  schema = await response.json();
  buildForm();
  window.addEventListener("hashchange", route);
  route();
  document.body.dataset.ready = "1";
}

main();
