// MPCu Lab dashboard's job form: the kind's fields (those the server's config schema has beyond the form's own go
// under "More options"), its errors as the server located them, rough run-time estimates, the scenes, datasets and
// models to pick from.

import { ApiError, api, describeError, el, fieldOf, fill, formatDuration, formatNumber, markInvalid } from "./lib.js";
import { showNotice, state } from "./state.js";

// ---------------------------------------------------------------- the form

// Config keys with an input of their own in the form (an evaluation's `episodes` is typed in the "n" input); every
// other key of a kind's config schema (/api/info `configs`, the server's own) gets one under "More options".
const FORM_INPUT = {
  kind: "kind", env: "env", n: "n", episodes: "n", data: "data", steps: "steps", curiosity_steps: "curiosity_steps",
  planner: "planner", run: "run", seed: "seed",
};

/** The form field of a config key the server located an error at, or null. */
function formFieldElement(configKey) {
  if (typeof configKey !== "string" || !/^[a-z_]+$/.test(configKey)) return null;
  const name = Object.hasOwn(FORM_INPUT, configKey) ? FORM_INPUT[configKey] : configKey;
  const input = document.querySelector(`#job-form [name="${name}"]`);
  return input ? input.closest(".field") : null;
}

export function clearFormErrors() {
  document.querySelectorAll("#job-form .field.invalid").forEach((f) => f.classList.remove("invalid"));
  document.querySelectorAll("#job-form .field-error").forEach((e) => e.remove());
  const box = document.getElementById("form-error");
  box.hidden = true;
  box.textContent = "";
}

export function showFormError(error) {
  const box = document.getElementById("form-error");
  const lines = [];
  if (error instanceof ApiError && Array.isArray(error.detail)) {
    for (const item of error.detail) {
      // The server names the field in the error's location (`loc`); the message is only shown.
      const key = fieldOf(item.loc);
      const field = formFieldElement(key);
      if (field) markInvalid(field, item.msg);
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

export function applyKind(kind) {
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
  // A text field the core allows a few values of: its schema lists them (`enum`).
  const choices = Array.isArray(prop.enum) ? prop.enum : null;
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
export function applyData() {
  const picked = state.kind === "train" && document.getElementById("f-data").value !== "";
  document.getElementById("field-n").hidden = picked;
  updateEstimate();
}

/** The train form's datasets: the scene's succeeded generate jobs (the lab's job list), or new scenarios. */
export function fillDatasets() {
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

export function buildJobRequest() {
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
export function followSteps() {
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

export function updateEstimate() {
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

export function applyEnv() {
  document.getElementById("f-env-facts").textContent = sceneFacts(document.getElementById("f-env").value);
  fillRuns();
  fillDatasets();
}

export async function loadInfo() {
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

export async function loadModels() {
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
