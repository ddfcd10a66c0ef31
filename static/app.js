// MPCu Lab dashboard: the job form, the live jobs table (server-sent events), artifacts and models.
"use strict";

// Only these statuses still change by themselves; what a user may do with a job comes from the server
// (`job.actions`, the store's lifecycle rules), never from a table here.
const ACTIVE = new Set(["queued", "running"]);
const TERMINAL = { has: (status) => !ACTIVE.has(status) };
const POLL_MS = 4000;
const HISTORY_CAP = 600;

const state = {
  info: null,
  models: [], // the latest /api/models list
  jobs: new Map(), // id -> latest Job JSON
  rows: new Map(), // id -> <tr>
  streams: new Map(), // id -> EventSource
  history: new Map(), // id -> Map(metric -> [[step, value], ...]), from the event stream
  artifacts: new Map(), // id -> status the artifacts were last fetched at
  nByKind: { generate: 2000, train: 2000, evaluate: 100 },
  kind: "train",
};

// ---------------------------------------------------------------- helpers

/** Build an element: el("a", {href: "/x", class: "y"}, "text", child, ...). Text is never parsed as HTML. */
function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") node.className = value;
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

/** Replace a node's children, skipping null/undefined/false (the DOM would print them as text). */
function fill(node, ...children) {
  node.replaceChildren(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
  return node;
}

const SVG_NS = "http://www.w3.org/2000/svg";
function svg(tag, attrs) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [key, value] of Object.entries(attrs || {})) node.setAttribute(key, String(value));
  return node;
}

class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
  }
}

/** Call the JSON API; throws ApiError carrying the server's `detail` on a non-2xx answer. */
async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  // A lab with a token knows this browser by its cookie (HttpOnly, set by one visit to /?token=...): page scripts
  // never hold the token. Same-origin requests carry the cookie, and the server checks their Origin.
  const response = await fetch(path, {
    method,
    credentials: "same-origin",
    headers,
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  let payload = null;
  try {
    payload = await response.json();
  } catch (_) {
    payload = null;
  }
  if (!response.ok) {
    const detail = payload && payload.detail !== undefined ? payload.detail : response.statusText;
    throw new ApiError(response.status, detail);
  }
  return payload;
}

function describeError(error) {
  if (error instanceof ApiError) {
    if (Array.isArray(error.detail)) {
      return `HTTP ${error.status}: ` + error.detail.map((d) => `${fieldOf(d.loc) || "request"}: ${d.msg}`).join("; ");
    }
    return `HTTP ${error.status}: ${error.detail}`;
  }
  return String(error && error.message ? error.message : error);
}

function showNotice(text) {
  const notice = document.getElementById("notice");
  notice.textContent = text;
  notice.hidden = !text;
  if (text) window.setTimeout(() => { if (notice.textContent === text) notice.hidden = true; }, 8000);
}

function formatNumber(value) {
  if (typeof value !== "number" || !Number.isFinite(value)) return String(value);
  if (value !== 0 && (Math.abs(value) < 1e-3 || Math.abs(value) >= 1e5)) return value.toExponential(2);
  return Number(value.toPrecision(4)).toString();
}

function formatDuration(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds) || seconds < 0) return "—";
  const s = Math.round(seconds);
  if (s < 60) return `${s}s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m}m ${String(s % 60).padStart(2, "0")}s`;
  return `${Math.floor(m / 60)}h ${String(m % 60).padStart(2, "0")}m`;
}

function formatTime(unixSeconds) {
  if (typeof unixSeconds !== "number") return "—";
  const date = new Date(unixSeconds * 1000);
  const today = new Date();
  const time = date.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit" });
  if (date.toDateString() === today.toDateString()) return time;
  return `${date.toLocaleDateString([], { month: "short", day: "numeric" })} ${time}`;
}

function formatSize(bytes) {
  if (typeof bytes !== "number") return "";
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1024 * 1024) return `${(bytes / 1024).toFixed(1)} kB`;
  return `${(bytes / 1024 / 1024).toFixed(1)} MB`;
}

// ---------------------------------------------------------------- the form

const FIELD_BY_CONFIG_KEY = {
  kind: "kind", env: "env", n: "n", episodes: "n", steps: "steps", planner: "planner", run: "run", seed: "seed",
};

/** The form field a FastAPI error location points at (["body", "config", "n"] -> "n"), or null. */
function fieldOf(loc) {
  if (!Array.isArray(loc)) return null;
  for (let i = loc.length - 1; i >= 0; i -= 1) {
    if (typeof loc[i] === "string" && loc[i] !== "body") return loc[i];
  }
  return null;
}

/** The first config field a message names as a word ("n must be positive" -> "n"), or null. */
function fieldNamedIn(text) {
  return Object.keys(FIELD_BY_CONFIG_KEY).find((key) => new RegExp(`\\b${key}\\b`).test(text)) || null;
}

function formFieldElement(configKey) {
  if (!configKey || !Object.hasOwn(FIELD_BY_CONFIG_KEY, configKey)) return null;
  const name = FIELD_BY_CONFIG_KEY[configKey];
  if (!name) return null;
  const input = document.querySelector(`#job-form [name="${name}"]`);
  return input ? input.closest(".field") : null;
}

function clearFormErrors() {
  document.querySelectorAll("#job-form .field.invalid").forEach((f) => f.classList.remove("invalid"));
  document.querySelectorAll("#job-form .field-error").forEach((e) => e.remove());
  const box = document.getElementById("form-error");
  box.hidden = true;
  box.textContent = "";
}

function showFormError(error) {
  const box = document.getElementById("form-error");
  const lines = [];
  if (error instanceof ApiError && Array.isArray(error.detail)) {
    for (const item of error.detail) {
      let key = fieldOf(item.loc);
      // A check that runs after the fields parse (a dataclass's __post_init__) is located at the whole
      // config; its message still names the field ("n must be positive"), so mark that one.
      if (!formFieldElement(key)) key = fieldNamedIn(String(item.msg)) || key;
      const field = formFieldElement(key);
      if (field) {
        field.classList.add("invalid");
        field.append(el("span", { class: "field-error" }, item.msg));
      }
      lines.push(`${key || "request"}: ${item.msg}`);
    }
  } else if (error instanceof ApiError && typeof error.detail === "string") {
    const field = formFieldElement(fieldNamedIn(error.detail));
    if (field) field.classList.add("invalid");
    lines.push(error.detail);
  } else {
    lines.push(describeError(error));
  }
  box.textContent = (error instanceof ApiError ? `Rejected (HTTP ${error.status}): ` : "") + lines.join("; ");
  box.hidden = false;
}

function applyKind(kind) {
  const nInput = document.getElementById("f-n");
  if (state.kind && nInput.value !== "") state.nByKind[state.kind] = nInput.value;
  state.kind = kind;
  nInput.value = state.nByKind[kind] !== undefined ? state.nByKind[kind] : nInput.value;
  document.getElementById("f-n-label").textContent = kind === "evaluate" ? "Episodes" : "Scenarios";
  document.querySelectorAll("#job-form [data-kinds]").forEach((field) => {
    field.hidden = !field.dataset.kinds.split(" ").includes(kind);
  });
  clearFormErrors();
}

/** A number when the input holds one; otherwise the raw text, so the server names the bad field. */
function numberOrText(value) {
  const trimmed = value.trim();
  if (trimmed === "") return null;
  const number = Number(trimmed);
  return Number.isFinite(number) ? number : trimmed;
}

function buildJobRequest() {
  const form = document.getElementById("job-form");
  const kind = form.kind.value;
  const config = { env: form.env.value };
  const n = numberOrText(form.n.value);
  const seed = numberOrText(form.seed.value);
  if (kind === "evaluate") {
    config.planner = form.planner.value;
    if (form.run.value) config.run = form.run.value;
    if (n !== null) config.episodes = n;
  } else if (n !== null) {
    config.n = n;
  }
  if (kind === "train") {
    const steps = numberOrText(form.steps.value);
    if (steps !== null) {
      config.steps = steps;
      // The curiosity model trains on the dynamics model's errors; half as many steps suffice
      // (the core's default of 6000 is sized for the 12000-step shipped preset).
      if (Number.isInteger(steps) && steps > 0) config.curiosity_steps = Math.max(100, Math.round(steps / 2));
    }
  }
  if (seed !== null) config.seed = seed;
  return { kind, config };
}

async function submitJob(event) {
  event.preventDefault();
  clearFormErrors();
  const button = document.getElementById("f-submit");
  button.disabled = true;
  try {
    const job = await api("POST", "/api/jobs", buildJobRequest());
    upsertJob(job, { fresh: true });
  } catch (error) {
    showFormError(error);
  } finally {
    button.disabled = false;
  }
}

function fillSelect(select, values) {
  const previous = select.value;
  fill(select, ...values.map((v) => el("option", { value: v }, v)));
  if (values.includes(previous)) select.value = previous;
}

/** One line on a scene from its contract facts (/api/info `scenes`): its action, its rows, the 3-D scene. */
function sceneFacts(name) {
  const facts = state.info && state.info.scenes ? state.info.scenes[name] : null;
  if (!facts) return "";
  const space = facts.action_space || {};
  const names = (space.names || []).join(", ");
  const limit = space.limit || [];
  const bound = space.shape === "ball" ? `norm ≤ ${formatNumber(limit[0])} per step`
    : (space.names || []).map((n, i) => `|${n}| ≤ ${formatNumber(limit[i])}`).join(", ");
  const rows = (facts.rows || []).map((r) => r.name).join(", ");
  const parts = [
    `action ${space.horizon} × ${space.dim} (${names}; ${space.unit}), ${bound}`,
    `rows ${rows}`,
    `targets ${(facts.targets || []).join(", ")}`,
    facts.interactive ? "in the 3-D scene" : "not in the 3-D scene yet",
  ];
  if (!facts.shipped_model) parts.push("no shipped model: train one to evaluate");
  return parts.join(" · ");
}

/** The evaluate form's models: those of the chosen scene (shipped first, then train jobs). */
function fillRuns() {
  const env = document.getElementById("f-env").value;
  const select = document.getElementById("f-run");
  const previous = select.value;
  const models = state.models.filter((m) => m.env === env);
  if (!models.length) {
    fill(select, el("option", { value: "" }, "no model of this scene yet: train one"));
    return;
  }
  fill(select, ...models.map((m) => el("option", { value: m.id }, m.source === "shipped" ? `${m.id} (shipped)` : m.id)));
  if (models.some((m) => m.id === previous)) select.value = previous;
}

function applyEnv() {
  document.getElementById("f-env-facts").textContent = sceneFacts(document.getElementById("f-env").value);
  fillRuns();
}

async function loadInfo() {
  try {
    const info = await api("GET", "/api/info");
    state.info = info;
    fillSelect(document.getElementById("f-env"), info.envs || []);
    applyEnv();
    fillSelect(document.getElementById("f-planner"), info.planners || []);
    const kinds = new Set(info.kinds || []);
    document.querySelectorAll("#f-kind option").forEach((option) => {
      option.disabled = kinds.size > 0 && !kinds.has(option.value);
    });
    document.getElementById("server-version").textContent = info.version ? `v${info.version}` : "";
    const sceneLink = document.getElementById("scene-link");
    if (info.scene_url) {
      sceneLink.href = info.scene_url;
      sceneLink.hidden = false;
    }
  } catch (error) {
    showNotice(`Could not load /api/info: ${describeError(error)}`);
  }
}

// ---------------------------------------------------------------- models

async function loadModels() {
  const list = document.getElementById("models");
  try {
    const { models } = await api("GET", "/api/models");
    state.models = models;
    fillRuns();
    if (!models.length) {
      fill(list, el("li", { class: "muted" }, "no models yet"));
      return;
    }
    fill(list, ...models.map((m) => el("li", { title: m.job_id ? `from job ${m.job_id}` : "shipped with the lab" },
      el("span", { class: "model-id" }, m.id),
      el("span", {}, el("span", { class: "tag" }, m.env), " ", el("span", { class: "tag" }, m.source),
        m.interactive ? [" ", el("span", { class: "tag", title: "shown in the interactive 3-D scene" }, "3-D")] : null))));
  } catch (error) {
    fill(list, el("li", { class: "muted" }, `could not load models (${describeError(error)})`));
  }
}

// ---------------------------------------------------------------- jobs

function recordHistory(job) {
  const metrics = (job.progress && job.progress.metrics) || {};
  const step = job.progress ? job.progress.step : 0;
  let perJob = state.history.get(job.id);
  if (!perJob) {
    perJob = new Map();
    state.history.set(job.id, perJob);
  }
  for (const [key, value] of Object.entries(metrics)) {
    if (typeof value !== "number" || !Number.isFinite(value)) continue;
    let series = perJob.get(key);
    if (!series) {
      series = [];
      perJob.set(key, series);
    }
    const last = series[series.length - 1];
    if (last && last[0] === step && last[1] === value) continue;
    if (last && last[0] === step) series[series.length - 1] = [step, value];
    else series.push([step, value]);
    if (series.length > HISTORY_CAP) series.splice(0, series.length - HISTORY_CAP);
  }
}

/** The series worth a sparkline: held-out losses first, else any loss; at most two. */
function sparkSeries(jobId) {
  const perJob = state.history.get(jobId);
  if (!perJob) return [];
  const keys = [...perJob.keys()];
  const held = keys.filter((k) => /held/i.test(k));
  let chosen = [...held.filter((k) => /loss/i.test(k)), ...held.filter((k) => !/loss/i.test(k))];
  if (!chosen.length) chosen = keys.filter((k) => /loss/i.test(k));
  return chosen.map((k) => [k, perJob.get(k)]).filter(([, s]) => s.length >= 2).slice(0, 2);
}

function sparkline(jobId) {
  const series = sparkSeries(jobId);
  if (!series.length) return null;
  const width = 150;
  const height = 30;
  const pad = 2;
  const chart = svg("svg", { class: "spark", width, height, viewBox: `0 0 ${width} ${height}`, role: "img" });
  const title = svg("title", {});
  title.textContent = series.map(([k, s]) => `${k}: ${formatNumber(s[0][1])} → ${formatNumber(s[s.length - 1][1])}`).join("\n");
  chart.append(title);
  series.forEach(([, points], index) => {
    // Each series is scaled on its own: the sparkline shows the trend, the numbers beside it the values.
    const xs = points.map((p) => p[0]);
    const ys = points.map((p) => p[1]);
    const x0 = Math.min(...xs);
    const x1 = Math.max(...xs);
    const y0 = Math.min(...ys);
    const y1 = Math.max(...ys);
    const d = points.map(([x, y], i) => {
      const px = pad + (x1 > x0 ? (x - x0) / (x1 - x0) : i / Math.max(1, points.length - 1)) * (width - 2 * pad);
      const py = pad + (y1 > y0 ? 1 - (y - y0) / (y1 - y0) : 0.5) * (height - 2 * pad);
      return `${i ? "L" : "M"}${px.toFixed(1)},${py.toFixed(1)}`;
    }).join("");
    chart.append(svg("path", { d, class: `s${index}` }));
  });
  const legend = el("div", { class: "spark-legend" }, series.map(([k], index) => el("span", {},
    el("i", { style: `background: ${index ? "#e07b39" : "#2f6fec"}` }), k, index < series.length - 1 ? "  " : "")));
  return el("div", {}, chart, legend);
}

/** A finished job's headline figures from its result: rates and held-out losses first, at most four. */
function resultFigures(job) {
  if (job.status !== "succeeded" || !job.result || typeof job.result !== "object") return [];
  const numeric = Object.entries(job.result).filter(([, v]) => typeof v === "number" && Number.isFinite(v));
  const rank = ([k]) => (/interaction_rate$/.test(k) ? 0 : /rate/.test(k) ? 1 : /heldout.*loss/.test(k) ? 2 : 3);
  return numeric.sort((a, b) => rank(a) - rank(b)).slice(0, 4);
}

function percentOf(job) {
  const progress = job.progress || {};
  if (job.status === "succeeded") return 100;
  if (!progress.total) return 0;
  return Math.max(0, Math.min(100, (100 * progress.step) / progress.total));
}

function jobScene(job) {
  return (job.config && job.config.env) || "—";
}

function jobSummary(job) {
  const c = job.config || {};
  const parts = [];
  if (c.n !== undefined) parts.push(`n=${c.n}`);
  if (c.episodes !== undefined) parts.push(`episodes=${c.episodes}`);
  if (c.steps !== undefined) parts.push(`steps=${c.steps}`);
  if (c.planner !== undefined) parts.push(c.planner);
  if (typeof c.run === "string" && c.run) parts.push(`model ${c.run}`);
  if (c.seed !== undefined) parts.push(`seed=${c.seed}`);
  if (job.attempt > 1) parts.push(`attempt ${job.attempt}`);
  return parts.join(" · ");
}

function createRow(job) {
  const row = el("tr", { "data-job-id": job.id },
    el("td", { class: "c-job" }),
    el("td", { class: "c-status" }),
    el("td", { class: "c-progress" },
      el("div", { class: "bar", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100, "aria-valuenow": 0 },
        el("div", { class: "bar-fill" })),
      el("div", { class: "bar-text" }, el("span", { class: "phase" }), el("span", { class: "pct" }))),
    el("td", { class: "c-metrics" }),
    el("td", { class: "c-eta nowrap" }),
    el("td", { class: "c-created nowrap" }),
    el("td", { class: "c-actions" }, el("div", { class: "actions" }), el("div", { class: "files" })));
  row.dataset.events = "0";
  return row;
}

function renderRow(row, job) {
  row.dataset.status = job.status;
  const progress = job.progress || { step: 0, total: 0, phase: "", metrics: {}, eta_s: null };

  fill(row.querySelector(".c-job"),
    el("div", {}, el("span", { class: "job-kind" }, job.kind), " ", el("span", { class: "tag" }, jobScene(job))),
    el("div", { class: "job-id", title: job.id }, job.id),
    el("div", { class: "job-sub" }, jobSummary(job)));

  fill(row.querySelector(".c-status"),
    el("span", { class: `badge ${job.status}` }, job.status),
    job.error ? el("div", { class: "job-error", title: job.error }, job.error) : null);

  const pct = percentOf(job);
  const bar = row.querySelector(".bar");
  bar.className = `bar ${job.status}`;
  bar.setAttribute("aria-valuenow", String(Math.round(pct)));
  bar.querySelector(".bar-fill").style.width = `${pct.toFixed(1)}%`;
  const idle = { queued: "waiting", running: "starting" };
  row.querySelector(".phase").textContent = progress.phase || idle[job.status] || "";
  row.querySelector(".phase").title = progress.phase || "";
  row.querySelector(".pct").textContent = progress.total ? `${progress.step}/${progress.total} · ${Math.round(pct)}%` : `${Math.round(pct)}%`;

  const metrics = Object.entries(progress.metrics || {}).filter(([, v]) => typeof v === "number");
  const results = resultFigures(job);
  fill(row.querySelector(".c-metrics"),
    el("div", { class: "metrics" }, metrics.length || results.length
      ? metrics.slice(0, 6).map(([k, v]) => el("div", {}, el("span", { class: "k" }, `${k} `), formatNumber(v)))
      : el("span", { class: "muted" }, "—")),
    results.length ? el("div", { class: "metrics result" }, results.map(([k, v]) =>
      el("div", {}, el("span", { class: "k" }, `${k} `), formatNumber(v)))) : null,
    sparkline(job.id));

  row.querySelector(".c-eta").textContent = TERMINAL.has(job.status) ? "—" : formatDuration(progress.eta_s);
  const created = row.querySelector(".c-created");
  created.textContent = formatTime(job.created_at);
  created.title = typeof job.created_at === "number" ? new Date(job.created_at * 1000).toISOString() : "";

  const links = job.links || {};
  const actions = [];
  const allowed = new Set(job.actions || []);
  if (allowed.has("cancel")) {
    actions.push(el("button", { class: "danger cancel", type: "button", onclick: () => jobAction(job.id, "cancel") }, "cancel"));
  }
  if (allowed.has("resume")) {
    const title = job.kind === "train" ? "continue from the last checkpoint" : "run again from the start";
    actions.push(el("button", { class: "resume", type: "button", title, onclick: () => jobAction(job.id, "resume") }, "resume"));
  }
  if (allowed.has("delete")) {
    actions.push(el("button", { class: "delete", type: "button", title: "delete the job and its files",
      onclick: () => deleteJob(job.id) }, "delete"));
  }
  if (links.rerun) actions.push(el("a", { class: "rerun-link", href: links.rerun, target: "_blank", rel: "noopener" }, "rerun viewer"));
  if (links.scene) actions.push(el("a", { class: "scene-link", href: links.scene, target: "_blank", rel: "noopener" }, "3-D scene"));
  fill(row.querySelector(".actions"), ...actions);
}

function renderArtifacts(jobId, artifacts) {
  const row = state.rows.get(jobId);
  if (!row) return;
  fill(row.querySelector(".files"), ...artifacts.map((a) => el("span", {},
    el("a", { class: "artifact", href: a.url, download: a.name, title: `download ${a.name}` }, a.name),
    " ", el("span", { class: "size" }, formatSize(a.size)))));
}

async function refreshArtifacts(job) {
  if (state.artifacts.get(job.id) === job.status) return;
  state.artifacts.set(job.id, job.status);
  try {
    const { artifacts } = await api("GET", (job.links && job.links.artifacts) || `/api/jobs/${job.id}/artifacts`);
    renderArtifacts(job.id, artifacts || []);
  } catch (error) {
    state.artifacts.delete(job.id); // try again on the next poll
  }
}

function placeRow(row, job) {
  // Newest first: before the first row created earlier than this job.
  const body = document.getElementById("jobs-body");
  for (const other of body.children) {
    const otherJob = state.jobs.get(other.dataset.jobId);
    if (other !== row && otherJob && otherJob.created_at < job.created_at) {
      body.insertBefore(row, other);
      return;
    }
  }
  body.append(row);
}

function updateSummary() {
  const jobs = [...state.jobs.values()];
  const running = jobs.filter((j) => j.status === "running").length;
  const queued = jobs.filter((j) => j.status === "queued").length;
  const parts = [`${jobs.length} job${jobs.length === 1 ? "" : "s"}`];
  if (running) parts.push(`${running} running`);
  if (queued) parts.push(`${queued} queued`);
  document.getElementById("jobs-summary").textContent = parts.join(" · ");
  document.getElementById("jobs-empty").hidden = jobs.length > 0;
}

/** Merge one Job JSON into the table: create or update its row, open its stream, fetch its files. */
function upsertJob(job, { fresh = false } = {}) {
  const previous = state.jobs.get(job.id);
  state.jobs.set(job.id, job);
  recordHistory(job);
  let row = state.rows.get(job.id);
  if (!row) {
    row = createRow(job);
    state.rows.set(job.id, row);
    placeRow(row, job);
    if (fresh) row.classList.add("fresh");
  }
  renderRow(row, job);
  if (!TERMINAL.has(job.status)) openStream(job);
  refreshArtifacts(job);
  if (job.kind === "train" && job.status === "succeeded" && previous && previous.status !== "succeeded") loadModels();
  updateSummary();
}

function openStream(job) {
  if (state.streams.has(job.id) || typeof EventSource === "undefined") return;
  // Same-origin EventSource requests carry the lab's cookie, so the stream needs no token in its URL.
  const source = new EventSource((job.links && job.links.events) || `/api/jobs/${job.id}/events`);
  state.streams.set(job.id, source);
  source.addEventListener("progress", (event) => {
    let update = null;
    try {
      update = JSON.parse(event.data);
    } catch (_) {
      return;
    }
    const row = state.rows.get(job.id);
    if (row) row.dataset.events = String(Number(row.dataset.events || "0") + 1);
    upsertJob(update);
  });
  source.addEventListener("end", () => closeStream(job.id, true));
  source.addEventListener("error", () => {
    // EventSource reconnects by itself; stop it only when the job is over or the stream is gone for good.
    const latest = state.jobs.get(job.id);
    if (source.readyState === EventSource.CLOSED || (latest && TERMINAL.has(latest.status))) closeStream(job.id, false);
  });
}

async function closeStream(jobId, refresh) {
  const source = state.streams.get(jobId);
  if (source) source.close();
  state.streams.delete(jobId);
  if (!refresh) return;
  try {
    upsertJob(await api("GET", `/api/jobs/${jobId}`));
  } catch (_) {
    // the next poll brings the final state
  }
}

async function jobAction(jobId, action) {
  try {
    const job = await api("POST", `/api/jobs/${jobId}/${action}`);
    upsertJob(job);
  } catch (error) {
    showNotice(`Could not ${action} job ${jobId}: ${describeError(error)}`);
  }
}

async function deleteJob(jobId) {
  if (!window.confirm(`Delete job ${jobId} and all its files?`)) return;
  try {
    await api("DELETE", `/api/jobs/${jobId}`);
    closeStream(jobId, false);
    const row = state.rows.get(jobId);
    if (row) row.remove();
    state.rows.delete(jobId);
  } catch (error) {
    showNotice(`Could not delete job ${jobId}: ${describeError(error)}`);
  }
}

async function pollJobs() {
  try {
    const { jobs } = await api("GET", "/api/jobs");
    const seen = new Set();
    for (const job of jobs) {
      seen.add(job.id);
      upsertJob(job);
    }
    for (const id of [...state.rows.keys()]) {
      if (seen.has(id)) continue;
      state.rows.get(id).remove();
      state.rows.delete(id);
      state.jobs.delete(id);
      closeStream(id, false);
    }
    updateSummary();
  } catch (error) {
    showNotice(`Could not list jobs: ${describeError(error)}`);
  }
}

// ---------------------------------------------------------------- start

async function start() {
  const form = document.getElementById("job-form");
  form.addEventListener("submit", submitJob);
  form.kind.addEventListener("change", () => applyKind(form.kind.value));
  form.env.addEventListener("change", applyEnv);
  form.addEventListener("input", (event) => {
    const field = event.target.closest(".field");
    if (field) {
      field.classList.remove("invalid");
      field.querySelectorAll(".field-error").forEach((e) => e.remove());
    }
  });
  applyKind(form.kind.value);
  await loadInfo();
  await Promise.all([pollJobs(), loadModels()]);
  window.setInterval(pollJobs, POLL_MS);
}

document.addEventListener("DOMContentLoaded", start);
