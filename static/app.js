// MPCu Lab dashboard: the job form, the live jobs table (server-sent events), artifacts, models, and each job's
// plots (uPlot, vendored under /static/vendor/uplot): loss curves, calibration, pre- vs post-MPCu rates.
"use strict";

// Whether a job still changes by itself (`job.active`), can never change again (`job.terminal`) and what a user
// may do with it (`job.actions`) come from the server, the store's lifecycle rules; no table of statuses here.
const POLL_MS = 4000;
const LIVE_PLOT_MS = 3000; // a running job's files (and so its loss curves) are re-read at most this often
const COLORS = ["#2f6fec", "#e07b39", "#1e9e5a", "#9b59b6", "#d64545", "#7a8599"];

const state = {
  info: null,
  models: [], // the latest /api/models list
  jobs: new Map(), // id -> latest Job JSON
  rows: new Map(), // id -> <tr>
  details: new Map(), // id -> the <tr> under a job's row with its calibration and every result figure
  streams: new Map(), // id -> EventSource
  artifacts: new Map(), // id -> {status, at}: when the job's files were last listed
  fetched: new Map(), // "id name" -> size of the artifact last read (read again when it changes)
  losses: new Map(), // id -> loss history rows, from the job's losses.json (or metrics.json)
  calibration: new Map(), // id -> calibration.json ({predicted, actual, hit})
  plots: new Map(), // id -> {loss: Map(phase -> uPlot), calibration: uPlot | null}
  expanded: new Set(), // ids whose details are open
  moreValues: {}, // kind -> {field: value} typed under "More options"
  curiosityTouched: false, // the user set curiosity steps (else they follow the dynamics steps)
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

// Config keys with an input of their own in the form (an evaluation's `episodes` is typed in the "n" input); every
// other key of a kind's config schema (/api/info `configs`, the server's own) gets one under "More options".
const FORM_INPUT = {
  kind: "kind", env: "env", n: "n", episodes: "n", data: "data", steps: "steps", curiosity_steps: "curiosity_steps",
  planner: "planner", run: "run", seed: "seed",
};

/** The form field a FastAPI error location points at (["body", "config", "n"] -> "n"), or null. */
function fieldOf(loc) {
  if (!Array.isArray(loc)) return null;
  for (let i = loc.length - 1; i >= 0; i -= 1) {
    if (typeof loc[i] === "string" && loc[i] !== "body") return loc[i];
  }
  return null;
}

/** The form field of a config key the server located an error at, or null. */
function formFieldElement(configKey) {
  if (typeof configKey !== "string" || !/^[a-z_]+$/.test(configKey)) return null;
  const name = Object.hasOwn(FORM_INPUT, configKey) ? FORM_INPUT[configKey] : configKey;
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
      // The server names the field in the error's location (`loc`); the message is only shown.
      const key = fieldOf(item.loc);
      const field = formFieldElement(key);
      if (field) {
        field.classList.add("invalid");
        field.append(el("span", { class: "field-error" }, item.msg));
        const more = field.closest("details");
        if (more) more.open = true;
      }
      lines.push(`${key || "request"}: ${item.msg}`);
    }
  } else if (error instanceof ApiError && typeof error.detail === "string") {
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
  saveMoreValues();
  state.kind = kind;
  nInput.value = state.nByKind[kind] !== undefined ? state.nByKind[kind] : nInput.value;
  document.getElementById("f-n-label").textContent = kind === "evaluate" ? "Episodes" : "Scenarios";
  document.querySelectorAll("#job-form [data-kinds]").forEach((field) => {
    field.hidden = !field.dataset.kinds.split(" ").includes(kind);
  });
  renderMoreFields(kind);
  applyData();
  clearFormErrors();
}

/** The type of a JSON-Schema property ("integer", "number", "string", "boolean") and whether null is allowed. */
function schemaType(prop) {
  const types = Array.isArray(prop.anyOf) ? prop.anyOf.map((p) => p.type) : [prop.type];
  return { type: types.find((t) => t && t !== "null") || "string", nullable: types.includes("null") };
}

/** The server's schema of a kind's config (/api/info `configs`): names, types, defaults and each field's doc. */
function configSchema(kind) {
  const configs = state.info && state.info.configs ? state.info.configs : {};
  return configs[kind] && configs[kind].properties ? configs[kind].properties : {};
}

function saveMoreValues() {
  if (!state.kind) return;
  const values = {};
  document.querySelectorAll("#f-more-fields [name]").forEach((input) => { values[input.name] = input.value; });
  state.moreValues[state.kind] = values;
}

/** One input per config field the form has no input of its own for, from the server's schema; empty = default. */
function renderMoreFields(kind) {
  const fields = Object.entries(configSchema(kind)).filter(([key]) => !Object.hasOwn(FORM_INPUT, key));
  const saved = state.moreValues[kind] || {};
  fill(document.getElementById("f-more-fields"), ...fields.map(([key, prop]) => moreField(key, prop, saved[key])));
  document.getElementById("f-more").hidden = fields.length === 0;
  // The form's own inputs get the field's documentation as their tooltip.
  for (const [key, prop] of Object.entries(configSchema(kind))) {
    const field = formFieldElement(key);
    if (field && prop.description) field.title = prop.description;
  }
}

function moreField(key, prop, saved) {
  const { type, nullable } = schemaType(prop);
  const fallback = prop.default === null || prop.default === undefined ? "" : String(prop.default);
  const choices = key === "model" && state.info ? state.info.dynamics_models : null;
  let input;
  if (Array.isArray(choices) && choices.length) {
    input = el("select", { name: key, id: `f-${key}` }, choices.map((c) => el("option", { value: c }, c)));
    input.value = saved !== undefined ? saved : fallback;
  } else {
    input = el("input", {
      name: key, id: `f-${key}`, type: type === "integer" || type === "number" ? "number" : "text",
      step: type === "integer" ? "1" : type === "number" ? "any" : null,
      placeholder: nullable && fallback === "" ? "default" : null,
    });
    input.value = saved !== undefined ? saved : fallback;
  }
  input.dataset.default = fallback;
  input.dataset.type = type;
  return el("label", { class: "field", "data-field": key },
    el("span", {}, key.replace(/_/g, " ")), input,
    prop.description ? el("small", { class: "field-hint muted" }, prop.description) : null);
}

/** A train job generates its scenarios unless a dataset is picked: then it needs no count. */
function applyData() {
  const picked = state.kind === "train" && document.getElementById("f-data").value !== "";
  document.getElementById("field-n").hidden = picked;
  updateEstimate();
}

/** The train form's datasets: the scene's succeeded generate jobs (the lab's job list), or new scenarios. */
function fillDatasets() {
  const env = document.getElementById("f-env").value;
  const select = document.getElementById("f-data");
  const previous = select.value;
  const sets = [...state.jobs.values()].filter((j) => j.kind === "generate" && j.status === "succeeded"
    && j.config && j.config.env === env);
  fill(select, el("option", { value: "" }, "new scenarios (generated first)"),
    ...sets.map((j) => el("option", { value: j.id },
      `${j.id} · ${formatNumber((j.result && j.result.scenarios) || j.config.n)} scenarios`)));
  if (sets.some((j) => j.id === previous)) select.value = previous;
  applyData();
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
  } else if (kind === "train" && form.data.value) {
    config.data = form.data.value;
  } else if (n !== null) {
    config.n = n;
  }
  if (kind === "train") {
    for (const key of ["steps", "curiosity_steps"]) {
      const value = numberOrText(form[key].value);
      if (value !== null) config[key] = value;
    }
  }
  if (seed !== null) config.seed = seed;
  // "More options": only what differs from the server's default goes out; the server checks every value.
  document.querySelectorAll("#f-more-fields [name]").forEach((input) => {
    if (input.value.trim() === input.dataset.default) return;
    const value = input.dataset.type === "string" ? input.value.trim() : numberOrText(input.value);
    if (value !== null && value !== "") config[input.name] = value;
  });
  return { kind, config };
}

/** The curiosity model trains on the dynamics model's errors: half as many steps suffice, so the form follows the
 * dynamics steps until the user sets its own (the core's default of 6000 suits its 12000-step preset). */
function followSteps() {
  if (state.curiosityTouched) return;
  const steps = Number(document.getElementById("f-steps").value);
  if (Number.isInteger(steps) && steps > 0) document.getElementById("f-curiosity_steps").value = Math.max(100, Math.round(steps / 2));
}

// ---------------------------------------------------------------- rough run-time estimates

// A deliberately simple cost model, measured once with one thread on a laptop-class CPU: the lab's machine may be
// three times faster or slower, and a busy one slower still. Generating a scenario: 5 ms per 20 control steps. An
// optimiser step (dynamics or curiosity): 2 ms + 1e-10 s x batch x hidden² x layers, four times that for the
// transformer. Planning one evaluation episode at the default budget: 30 ms + 4 ms per action step (scaled by a
// budget of its own); a train job ends with a short evaluation (/api/info `train_evaluation_episodes`).
const COST = {
  scenario_s_per_control_step: 0.005 / 20, step_s: 0.002, step_s_per_unit: 1e-10, transformer: 4,
  episode_s: 0.03, episode_s_per_action_step: 0.004, default_budget_per_action_step: 1024,
};

/** [[stage, seconds], ...] the form's job would take, roughly; null when a value is missing or not a number. */
function estimateStages(kind) {
  const form = document.getElementById("job-form");
  const facts = state.info && state.info.scenes ? state.info.scenes[form.env.value] : null;
  if (!facts || !facts.action_space) return null;
  const schema = configSchema(kind);
  const value = (key) => {
    const input = form.querySelector(`[name="${key}"]`);
    const text = input ? input.value.trim() : "";
    const fallback = schema[key] ? schema[key].default : undefined;
    if (text === "") return fallback === null || fallback === undefined ? null : fallback;
    return input.dataset.type === "string" || input.tagName === "SELECT" ? text : Number(text);
  };
  const space = facts.action_space;
  const generating = (n) => n * COST.scenario_s_per_control_step * (space.steps || 1);
  const episode = (budget) => (COST.episode_s + COST.episode_s_per_action_step * (space.horizon || 1))
    * (typeof budget === "number" ? budget / (COST.default_budget_per_action_step * (space.horizon || 1)) : 1);
  const stages = [];
  if (kind === "generate") stages.push(["generating", generating(value("n"))]);
  if (kind === "train") {
    if (!form.data.value) stages.push(["generating", generating(value("n"))]);
    const step = (COST.step_s + COST.step_s_per_unit * value("batch_size") * value("hidden") ** 2 * value("layers"))
      * (value("model") === "transformer" ? COST.transformer : 1);
    stages.push(["dynamics", value("steps") * step], ["curiosity", value("curiosity_steps") * step],
      ["evaluating", (state.info.train_evaluation_episodes || 0) * episode(null)]);
  }
  if (kind === "evaluate") stages.push(["evaluating", value("n") * episode(value("budget"))]);
  return stages.every(([, s]) => Number.isFinite(s) && s >= 0) ? stages : null;
}

function updateEstimate() {
  const box = document.getElementById("f-estimate");
  if (!box) return;
  const stages = estimateStages(state.kind);
  if (!stages || !stages.length) {
    box.textContent = "";
    return;
  }
  const total = stages.reduce((sum, [, s]) => sum + s, 0);
  box.textContent = `≈ ${formatDuration(Math.max(1, total))} (rough: ${stages.map(([name, s]) => `${name} ${formatDuration(s)}`).join(", ")})`;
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
  fillDatasets();
}

async function loadInfo() {
  try {
    const info = await api("GET", "/api/info");
    state.info = info;
    fillSelect(document.getElementById("f-env"), info.envs || []);
    renderMoreFields(state.kind);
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

/** A finished job's headline figures from its result: rates and held-out losses first, at most four. */
function resultFigures(job) {
  if (job.status !== "succeeded" || !job.result || typeof job.result !== "object") return [];
  const numeric = Object.entries(job.result).filter(([, v]) => typeof v === "number" && Number.isFinite(v));
  const rank = ([k]) => (/interaction_rate$/.test(k) ? 0 : /rate/.test(k) ? 1 : /heldout.*loss/.test(k) ? 2 : 3);
  return numeric.sort((a, b) => rank(a) - rank(b)).slice(0, 4);
}

/** The bar's fill: the current phase's share done (each phase counts its own units), full once succeeded. */
function percentOf(job) {
  const progress = job.progress || {};
  if (job.status === "succeeded") return 100;
  if (!progress.total) return 0;
  return Math.max(0, Math.min(100, (100 * progress.step) / progress.total));
}

/** "2/4 dynamics": the phase, and where it stands among the job's stages when the worker named them. */
function phaseText(job) {
  const progress = job.progress || {};
  const idle = { queued: "waiting", running: "starting" };
  if (!progress.phase) return idle[job.status] || "";
  const stages = Array.isArray(progress.stages) ? progress.stages : [];
  const index = stages.indexOf(progress.phase);
  return index >= 0 && stages.length > 1 ? `${index + 1}/${stages.length} ${progress.phase}` : progress.phase;
}

/** "120/300 steps · 40%": the phase's own count in its own unit. */
function countText(job) {
  const progress = job.progress || {};
  const pct = Math.round(percentOf(job));
  if (!progress.total) return `${pct}%`;
  return `${progress.step}/${progress.total}${progress.unit ? ` ${progress.unit}` : ""} · ${pct}%`;
}

function jobScene(job) {
  return (job.config && job.config.env) || "—";
}

function jobSummary(job) {
  const c = job.config || {};
  const parts = [];
  if (typeof c.data === "string" && c.data) parts.push(`data ${c.data}`);
  else if (c.n !== undefined) parts.push(`n=${c.n}`);
  if (c.episodes !== undefined) parts.push(`episodes=${c.episodes}`);
  if (c.steps !== undefined) parts.push(`steps=${c.steps}`);
  if (c.curiosity_steps !== undefined) parts.push(`curiosity=${c.curiosity_steps}`);
  if (c.planner !== undefined) parts.push(c.planner);
  if (typeof c.run === "string" && c.run) parts.push(`model ${c.run}`);
  if (c.seed !== undefined) parts.push(`seed=${c.seed}`);
  if (job.attempt > 1) parts.push(`attempt ${job.attempt}`);
  return parts.join(" · ");
}

// ---------------------------------------------------------------- pre vs post, and MPCu below random

/** [key, pre, post] for every figure the result reports both before (`pre_<key>`) and after planning. */
function prePostPairs(result) {
  if (!result || typeof result !== "object") return [];
  const finite = (v) => typeof v === "number" && Number.isFinite(v);
  return Object.keys(result).filter((k) => !k.startsWith("pre_") && finite(result[k]) && finite(result[`pre_${k}`]))
    .map((k) => [k, result[`pre_${k}`], result[k]]);
}

/** Who chose the post-planning actions: MPCu is the gradient planner on the curiosity objective. */
function plannerLabel(job) {
  const planner = (job.config && job.config.planner) || "gradient";
  return planner === "gradient" ? "MPCu" : planner;
}

/** Scenarios of the dataset the job's model trained on: its result says so (train and evaluate jobs). */
function datasetScenarios(job) {
  const own = job.result && job.result.dataset_scenarios;
  if (typeof own === "number") return own;
  const model = job.kind === "evaluate" && job.config ? state.jobs.get(job.config.run) : null;
  return model && model.result && typeof model.result.dataset_scenarios === "number" ? model.result.dataset_scenarios : null;
}

/** A warning when the planner interacted less often than the random initial actions it started from. */
function belowRandomWarning(job) {
  const r = job.result || {};
  const post = r.interaction_rate;
  const pre = r.pre_interaction_rate;
  if (typeof post !== "number" || typeof pre !== "number" || !(post < pre)) return null;
  const env = jobScene(job);
  const seen = datasetScenarios(job);
  const facts = state.info && state.info.scenes ? state.info.scenes[env] : null;
  const reference = facts ? facts.shipped_model_scenarios : null;
  let why;
  if (typeof seen === "number" && typeof reference === "number" && seen < reference) {
    why = `the model saw only ${seen} scenarios; train on more data (≥ ${reference}, what the shipped ${env} model trained on)`;
  } else if (typeof seen === "number") {
    why = `the model saw ${seen} scenarios; train it for more steps, or give the planner a larger budget`;
  } else {
    why = "its model may have seen too little data; train on more";
  }
  return el("p", { class: "warn below-random", role: "note" },
    `${plannerLabel(job)} interacted ${post.toFixed(2)} vs ${pre.toFixed(2)} before (the random initial actions): ${why}.`);
}

/** Bars of each figure before and after planning: rates on [0, 1]; curiosity (a predicted log error) as the error it
 * predicts, relative to the larger of the two. */
function prePostBars(job) {
  if (job.status !== "succeeded") return null;
  const pairs = prePostPairs(job.result);
  if (!pairs.length) return null;
  const who = plannerLabel(job);
  const bar = (which, fraction, value) => el("span", { class: `pp-bar ${which}`, title: `${which === "pre" ? "before" : who}: ${formatNumber(value)}` },
    el("i", { style: `width: ${(100 * Math.max(0, Math.min(1, fraction))).toFixed(1)}%` }),
    el("b", { class: "pp-value" }, formatNumber(value)));
  const rows = pairs.map(([key, pre, post]) => {
    const rate = /_rate$/.test(key);
    const label = rate ? key.replace(/_rate$/, "").replace(/_/g, " ") : key === "objective_mean" ? "curiosity" : key.replace(/_/g, " ");
    const [a, b] = rate ? [pre, post] : [Math.exp(pre), Math.exp(post)];
    const scale = rate ? 1 : Math.max(a, b) || 1;
    return el("div", { class: "pp", "data-key": key },
      el("span", { class: "pp-label", title: key }, label),
      el("span", { class: "pp-bars" }, bar("pre", a / scale, pre), bar("post", b / scale, post)));
  });
  return el("div", { class: "prepost-bars" },
    el("div", { class: "pp-legend" }, el("span", {}, el("i", { class: "pre" }), "before"), " ",
      el("span", {}, el("i", { class: "post" }), who)),
    rows, belowRandomWarning(job));
}

// ---------------------------------------------------------------- plots (uPlot)

const LOSS_SKIP = new Set(["step", "phase", "elapsed_s", "lr"]);

/** Loss history rows by phase (losses.json rows name theirs; metrics.json's share one axis, "training"). */
function lossGroups(rows) {
  const groups = new Map();
  for (const row of rows) {
    if (!row || typeof row.step !== "number") continue;
    const phase = typeof row.phase === "string" && row.phase ? row.phase : "training";
    if (!groups.has(phase)) groups.set(phase, []);
    groups.get(phase).push(row);
  }
  const out = [];
  for (const [phase, list] of groups) {
    const steps = [...new Set(list.map((r) => r.step))].sort((a, b) => a - b);
    const at = new Map(steps.map((s, i) => [s, i]));
    const keys = [...new Set(list.flatMap((r) => Object.keys(r).filter((k) => !LOSS_SKIP.has(k) && typeof r[k] === "number")))];
    const series = keys.map((key) => {
      const values = steps.map(() => null);
      for (const r of list) if (typeof r[key] === "number" && Number.isFinite(r[key])) values[at.get(r.step)] = r[key];
      return { key, values };
    });
    out.push({ phase, steps, series });
  }
  return out;
}

function plotsOf(jobId) {
  if (!state.plots.has(jobId)) state.plots.set(jobId, { loss: new Map(), calibration: null });
  return state.plots.get(jobId);
}

function lossChartOptions(group, width) {
  const positive = group.series.every((s) => s.values.every((v) => v === null || v > 0));
  return {
    width, height: 120, title: group.phase,
    scales: { x: { time: false }, y: { distr: positive ? 3 : 1 } },
    axes: [{ size: 24, font: "10px system-ui", ticks: { size: 3 } }, { size: 44, font: "10px system-ui", ticks: { size: 3 } }],
    legend: { show: false }, // uPlot's legend is a <table>: one of our own instead, not a table inside the jobs table
    cursor: { drag: { x: false, y: false } },
    series: [{ label: "step" }, ...group.series.map((s, i) => ({
      label: s.key, stroke: COLORS[i % COLORS.length], width: 1.4, spanGaps: true,
      points: { show: s.values.filter((v) => v !== null).length < 12, size: 4 },
    }))],
  };
}

/** The job's loss curves, one chart per phase, each on its own step axis, from its stored loss history. */
function drawLosses(jobId) {
  const row = state.rows.get(jobId);
  const rows = state.losses.get(jobId);
  if (!row || !rows || typeof uPlot === "undefined") return;
  const box = row.querySelector(".loss-plots");
  const plots = plotsOf(jobId);
  const groups = lossGroups(rows).filter((g) => g.steps.length > 0 && g.series.length > 0);
  for (const [phase, chart] of plots.loss) {
    if (!groups.some((g) => g.phase === phase)) {
      chart.destroy();
      plots.loss.delete(phase);
    }
  }
  for (const group of groups) {
    const data = [group.steps, ...group.series.map((s) => s.values)];
    const chart = plots.loss.get(group.phase);
    const labels = group.series.map((s) => s.key).join("\n");
    if (chart && chart.mpcuLabels === labels) {
      chart.setData(data);
      continue;
    }
    if (chart) chart.destroy();
    let target = box.querySelector(`[data-phase="${group.phase}"]`);
    if (!target) {
      target = el("div", { class: "loss-plot", "data-phase": group.phase });
      box.append(target);
    }
    target.replaceChildren();
    const options = lossChartOptions(group, 280);
    const made = new uPlot(options, data, target);
    target.append(plotLegend(options.series.slice(1)));
    made.mpcuLabels = labels;
    plots.loss.set(group.phase, made);
  }
}

/** A chart's legend: each series' colour and name (dashed for a reference line). */
function plotLegend(series) {
  return el("div", { class: "plot-legend" }, series.map((s) => el("span", {},
    el("i", { class: s.dash ? "dashed" : null, style: `border-color: ${s.stroke}; background: ${s.dash ? "transparent" : s.stroke}` }),
    s.label)));
}

/** The calibration scatter: each held-out scenario's predicted against actual log error (hits and misses), and the
 * line where they agree; the figures beside it are the job's result (the core's Spearman and bias). */
function drawCalibration(jobId) {
  const details = state.details.get(jobId);
  const doc = state.calibration.get(jobId);
  const job = state.jobs.get(jobId);
  if (!details || !doc || !job || typeof uPlot === "undefined") return;
  const box = details.querySelector(".calibration");
  const plots = plotsOf(jobId);
  if (plots.calibration) return;
  const predicted = Array.isArray(doc.predicted) ? doc.predicted : [];
  const actual = Array.isArray(doc.actual) ? doc.actual : [];
  const hit = Array.isArray(doc.hit) ? doc.hit : [];
  const order = predicted.map((_, i) => i).filter((i) => Number.isFinite(predicted[i]) && Number.isFinite(actual[i]))
    .sort((a, b) => predicted[a] - predicted[b]);
  if (!order.length) return;
  const x = order.map((i) => predicted[i]);
  const values = [...x, ...order.map((i) => actual[i])];
  const lo = Math.min(...values);
  const hi = Math.max(...values);
  const pad = (hi - lo) * 0.04 || 1;
  const dots = (label, color) => ({ label, stroke: color, fill: color, paths: () => null, points: { show: true, size: 3, width: 1, stroke: color, fill: color } });
  const series = [{ label: "predicted" }, dots("hits (an object moved)", COLORS[1]), dots("misses", COLORS[0]),
    { label: "predicted = actual", stroke: "#9aa3b5", width: 1, dash: [4, 4], points: { show: false } }];
  const target = box.querySelector(".calibration-plot");
  target.replaceChildren();
  plots.calibration = new uPlot({
    width: 380, height: 280,
    scales: { x: { time: false, range: [lo - pad, hi + pad] }, y: { range: [lo - pad, hi + pad] } },
    axes: [{ label: "predicted log error (curiosity)", labelSize: 18, size: 30, font: "10px system-ui" },
      { label: "actual log error", labelSize: 18, size: 44, font: "10px system-ui" }],
    legend: { show: false },
    cursor: { drag: { x: false, y: false } },
    series,
  }, [x, order.map((i) => (hit[i] ? actual[i] : null)), order.map((i) => (hit[i] ? null : actual[i])), x.slice()], target);
  target.append(plotLegend(series.slice(1)));
}

function calibrationFigures(job) {
  const r = job.result || {};
  const figure = (key, label, cls) => (typeof r[key] === "number"
    ? el("span", { class: "calib-figure" }, `${label} `, el("b", { class: cls }, formatNumber(r[key]))) : null);
  return el("p", { class: "calib-figures" },
    figure("heldout_curiosity_spearman", "Spearman", "spearman"), " · ",
    figure("heldout_curiosity_bias", "bias", "bias"), " ",
    el("span", { class: "muted" }, "(predicted − actual, held-out scenarios"
      + (typeof r.heldout_scenarios === "number" ? `: ${formatNumber(r.heldout_scenarios)}` : "") + ")"),
    typeof r.heldout_curiosity_spearman_hits === "number"
      ? el("span", { class: "muted" }, ` · hits ${formatNumber(r.heldout_curiosity_spearman_hits)}, misses ${formatNumber(r.heldout_curiosity_spearman_misses)}`)
      : null);
}

/** The details under a job's row: the calibration of a trained model, and every figure of the result. */
function renderDetails(job) {
  const details = state.details.get(job.id);
  if (!details) return;
  let calibration = details.querySelector(".calibration");
  if (job.kind === "train" && !calibration) {
    calibration = el("section", { class: "calibration" }, el("h3", {}, "Calibration (held-out)"),
      el("div", { class: "calib-text" }), el("div", { class: "calibration-plot" }));
    details.querySelector(".details-body").prepend(calibration);
  }
  if (calibration) {
    fill(calibration.querySelector(".calib-text"), job.status === "succeeded" ? calibrationFigures(job)
      : el("p", { class: "muted" }, "drawn once the job has a model"));
  }
  const numbers = Object.entries(job.result || {}).filter(([, v]) => typeof v === "number" && Number.isFinite(v));
  fill(details.querySelector(".result-list"), numbers.length
    ? numbers.map(([k, v]) => el("div", {}, el("span", { class: "k" }, `${k} `), formatNumber(v)))
    : el("span", { class: "muted" }, "no result yet"));
  drawCalibration(job.id);
}

function toggleDetails(jobId) {
  const row = state.rows.get(jobId);
  const job = state.jobs.get(jobId);
  if (!row || !job) return;
  if (state.expanded.has(jobId)) {
    state.expanded.delete(jobId);
    const details = state.details.get(jobId);
    if (details) details.remove();
    state.details.delete(jobId);
    const plots = state.plots.get(jobId);
    if (plots && plots.calibration) {
      plots.calibration.destroy();
      plots.calibration = null;
    }
  } else {
    state.expanded.add(jobId);
    const details = el("tr", { class: "details", "data-details-for": jobId },
      el("td", { colspan: row.children.length },
        el("div", { class: "details-body" },
          el("section", { class: "results" }, el("h3", {}, "Result"), el("div", { class: "metrics result-list" })))));
    row.after(details);
    state.details.set(jobId, details);
    renderDetails(job);
  }
  renderRow(row, job);
}

/** What the page has drawn for a job (for tests and the curious): points per loss chart, the calibration's. */
function drawnPlots(jobId) {
  const plots = state.plots.get(jobId);
  const loss = {};
  if (plots) {
    for (const [phase, chart] of plots.loss) {
      loss[phase] = {
        steps: chart.data[0].length,
        series: chart.series.slice(1).map((s, i) => ({ label: s.label, points: chart.data[i + 1].filter((v) => v !== null && v !== undefined).length })),
        canvas: Boolean(chart.root.querySelector("canvas")),
      };
    }
  }
  const calibration = plots && plots.calibration ? {
    points: plots.calibration.data[1].filter((v) => v !== null).length + plots.calibration.data[2].filter((v) => v !== null).length,
    canvas: Boolean(plots.calibration.root.querySelector("canvas")),
  } : null;
  return { loss, calibration };
}
window.mpcuDashboard = { drawnPlots };

// ---------------------------------------------------------------- the jobs table

function createRow(job) {
  const row = el("tr", { "data-job-id": job.id },
    el("td", { class: "c-job" }),
    el("td", { class: "c-status" }),
    el("td", { class: "c-progress" },
      el("div", { class: "bar", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100, "aria-valuenow": 0 },
        el("div", { class: "bar-fill" })),
      el("div", { class: "bar-text" }, el("span", { class: "phase" }), el("span", { class: "pct" }))),
    el("td", { class: "c-metrics" }, el("div", { class: "now" }), el("div", { class: "prepost" }),
      el("div", { class: "loss-plots" })),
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
  const phase = row.querySelector(".phase");
  phase.textContent = phaseText(job);
  phase.title = Array.isArray(progress.stages) && progress.stages.length ? `stages: ${progress.stages.join(" → ")}` : "";
  row.querySelector(".pct").textContent = countText(job);

  const metrics = Object.entries(progress.metrics || {}).filter(([, v]) => typeof v === "number");
  const results = resultFigures(job);
  fill(row.querySelector(".c-metrics .now"),
    el("div", { class: "metrics" }, metrics.length || results.length
      ? metrics.slice(0, 6).map(([k, v]) => el("div", {}, el("span", { class: "k" }, `${k} `), formatNumber(v)))
      : el("span", { class: "muted" }, "—")),
    results.length ? el("div", { class: "metrics result" }, results.map(([k, v]) =>
      el("div", {}, el("span", { class: "k" }, `${k} `), formatNumber(v)))) : null);
  fill(row.querySelector(".c-metrics .prepost"), prePostBars(job));

  const eta = row.querySelector(".c-eta");
  eta.textContent = job.active ? formatDuration(progress.eta_s) : "—";
  eta.title = job.active ? "time left in this phase" : "";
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
    const title = `continue from ${job.resumes_from || "the start"}`;
    actions.push(el("button", { class: "resume", type: "button", title, onclick: () => jobAction(job.id, "resume") }, "resume"));
  }
  if (allowed.has("delete")) {
    actions.push(el("button", { class: "delete", type: "button", title: "delete the job and its files",
      onclick: () => deleteJob(job.id) }, "delete"));
  }
  if (job.kind === "train" || job.kind === "evaluate") {
    const open = state.expanded.has(job.id);
    actions.push(el("button", { class: "details-toggle", type: "button", "aria-expanded": String(open),
      title: job.kind === "train" ? "calibration and every result figure" : "every result figure",
      onclick: () => toggleDetails(job.id) }, open ? "hide details" : "details"));
  }
  if (links.rerun) actions.push(el("a", { class: "rerun-link", href: links.rerun, target: "_blank", rel: "noopener" }, "rerun viewer"));
  if (links.scene) actions.push(el("a", { class: "scene-link", href: links.scene, target: "_blank", rel: "noopener" }, "3-D scene"));
  fill(row.querySelector(".actions"), ...actions);
  renderDetails(job);
}

function renderArtifacts(jobId, artifacts) {
  const row = state.rows.get(jobId);
  if (!row) return;
  fill(row.querySelector(".files"), ...artifacts.map((a) => el("span", {},
    el("a", { class: "artifact", href: a.url, download: a.name, title: `download ${a.name}` }, a.name),
    " ", el("span", { class: "size" }, formatSize(a.size)))));
}

/** Read an artifact's JSON when it is new or changed size since the last read; null when unchanged. */
async function readArtifact(jobId, artifact) {
  const key = `${jobId} ${artifact.name}`;
  if (state.fetched.get(key) === artifact.size) return null;
  state.fetched.set(key, artifact.size);
  try {
    return await api("GET", artifact.url);
  } catch (error) {
    state.fetched.delete(key); // read it again next time
    return null;
  }
}

/** A train job's plot data from its files: the loss history the worker keeps (losses.json: every report, through
 * a reload), or, for jobs from before it, the run's metrics.json; the calibration pairs once trained. */
async function loadPlotData(job, artifacts) {
  if (job.kind !== "train") return;
  const byName = new Map(artifacts.map((a) => [a.name, a]));
  const history = byName.get("losses.json") || byName.get("metrics.json");
  if (history) {
    const doc = await readArtifact(job.id, history);
    if (doc && Array.isArray(doc.history)) {
      state.losses.set(job.id, doc.history);
      drawLosses(job.id);
    }
  }
  const calibration = byName.get("calibration.json");
  if (calibration) {
    const doc = await readArtifact(job.id, calibration);
    if (doc) {
      state.calibration.set(job.id, doc);
      drawCalibration(job.id);
    }
  }
}

/** List a job's files when its status changes, and every few seconds while a train job runs (its curves grow). */
async function refreshArtifacts(job) {
  const seen = state.artifacts.get(job.id);
  const now = Date.now();
  const live = job.active && job.kind === "train";
  if (seen && seen.status === job.status && !(live && now - seen.at >= LIVE_PLOT_MS)) return;
  state.artifacts.set(job.id, { status: job.status, at: now });
  try {
    const { artifacts } = await api("GET", (job.links && job.links.artifacts) || `/api/jobs/${job.id}/artifacts`);
    renderArtifacts(job.id, artifacts || []);
    await loadPlotData(state.jobs.get(job.id) || job, artifacts || []);
  } catch (error) {
    state.artifacts.delete(job.id); // try again on the next poll
  }
}

function placeRow(row, job) {
  // Newest first: before the first row created earlier than this job (its details row stays under it).
  const body = document.getElementById("jobs-body");
  const details = state.details.get(job.id);
  for (const other of body.children) {
    const otherJob = state.jobs.get(other.dataset.jobId);
    if (other !== row && otherJob && otherJob.created_at < job.created_at) {
      body.insertBefore(row, other);
      if (details) row.after(details);
      return;
    }
  }
  body.append(row);
  if (details) row.after(details);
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
  let row = state.rows.get(job.id);
  if (!row) {
    row = createRow(job);
    state.rows.set(job.id, row);
    placeRow(row, job);
    if (fresh) row.classList.add("fresh");
  }
  renderRow(row, job);
  if (job.active) openStream(job);
  refreshArtifacts(job);
  const changed = !previous || previous.status !== job.status;
  if (job.kind === "train" && job.status === "succeeded" && previous && previous.status !== "succeeded") loadModels();
  if (job.kind === "generate" && changed) fillDatasets();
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
    // EventSource reconnects by itself; stop it only when the job is at rest or the stream is gone for good.
    const latest = state.jobs.get(job.id);
    if (source.readyState === EventSource.CLOSED || (latest && !latest.active)) closeStream(job.id, false);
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

/** Forget a job the server no longer has: its row, details, plots and stream. */
function dropJob(jobId) {
  closeStream(jobId, false);
  const row = state.rows.get(jobId);
  if (row) row.remove();
  const details = state.details.get(jobId);
  if (details) details.remove();
  const plots = state.plots.get(jobId);
  if (plots) {
    for (const chart of plots.loss.values()) chart.destroy();
    if (plots.calibration) plots.calibration.destroy();
  }
  for (const map of [state.rows, state.details, state.plots, state.jobs, state.losses, state.calibration, state.artifacts]) {
    map.delete(jobId);
  }
  state.expanded.delete(jobId);
}

async function deleteJob(jobId) {
  if (!window.confirm(`Delete job ${jobId} and all its files?`)) return;
  try {
    await api("DELETE", `/api/jobs/${jobId}`);
    dropJob(jobId);
    updateSummary();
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
      if (!seen.has(id)) dropJob(id);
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
  form.data.addEventListener("change", applyData);
  form.steps.addEventListener("input", followSteps);
  form.curiosity_steps.addEventListener("input", () => { state.curiosityTouched = true; });
  form.addEventListener("input", (event) => {
    const field = event.target.closest(".field");
    if (field) {
      field.classList.remove("invalid");
      field.querySelectorAll(".field-error").forEach((e) => e.remove());
    }
    updateEstimate();
  });
  form.addEventListener("change", updateEstimate);
  followSteps();
  applyKind(form.kind.value);
  await loadInfo();
  await Promise.all([pollJobs(), loadModels()]);
  window.setInterval(pollJobs, POLL_MS);
}

document.addEventListener("DOMContentLoaded", start);
