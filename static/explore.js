// MPCu Lab exploration board: explore jobs' learning curves overlaid, mean and 95% band across seeds (computed by the
// server, GET /api/explore/curves), live while they run; an A/B picker of runs; a form that submits an explore job.

import { ApiError, api, el, fieldOf, formatMeanHalf, formatNumber, markInvalid } from "./lib.js";

const ACTIVE = new Set(["queued", "running"]);
const LIVE_MS = 1500; // while an explore job is queued or running
const IDLE_MS = 8000;
const HIDDEN_KEY = "mpcu.explore.hidden"; // the runs the user unchecked (new runs appear checked)
const CHOICE_FIELDS = ["strategy", "model", "curiosity_target", "curiosity_inputs", "joint_places"]; // selects of the core config's allowed values
const NUMBER_FIELDS = ["seed", "rounds", "per_round", "initial", "steps", "hidden", "layers", "curiosity_steps", "test_n"];
const FOLLOWING = ["steps", "hidden", "layers"]; // defaults that follow the chosen scene or model until set
const FORM_FIELDS = ["env", ...CHOICE_FIELDS, ...NUMBER_FIELDS];
// Scenario counts are integers: ticks at whole numbers only.
const X_INCREMENTS = [1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 2500, 5000, 10000, 20000, 50000, 100000];
const PALETTE = ["#2f6fec", "#e07b39", "#1e9e5a", "#9b51e0", "#d64545", "#00a3a3", "#8a6d1f", "#d6409f"];

const board = {
  options: null,
  runs: [],
  curves: null,
  hidden: loadHidden(),
  plots: new Map(), // metric -> { node, plot: uPlot, keys: "group keys joined" }
  colours: new Map(), // group key -> colour, kept while the page lives (a pick does not recolour the others)
  timer: null,
  refreshes: 0,
};

// ---------------------------------------------------------------- helpers

function loadHidden() {
  try {
    const saved = JSON.parse(window.localStorage.getItem(HIDDEN_KEY) || "[]");
    return new Set(Array.isArray(saved) ? saved.filter((x) => typeof x === "string") : []);
  } catch (_) {
    return new Set();
  }
}

function saveHidden() {
  try { window.localStorage.setItem(HIDDEN_KEY, JSON.stringify([...board.hidden])); } catch (_) { /* private mode */ }
}

/** A group's colour: its strategy's, unless another group shown already has it; then the first free one. */
function colourOf(group) {
  if (!board.colours.has(group.key)) {
    const strategies = (board.options && board.options.choices.strategy) || [];
    const taken = new Set(board.colours.values());
    const own = PALETTE[Math.max(0, strategies.indexOf(group.strategy)) % PALETTE.length];
    board.colours.set(group.key, !taken.has(own) ? own : PALETTE.find((c) => !taken.has(c)) || own);
  }
  return board.colours.get(group.key);
}

function translucent(hex, alpha) {
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${(n >> 16) & 255}, ${(n >> 8) & 255}, ${n & 255}, ${alpha})`;
}

/** uPlot is vendored; load it once, unless the page already did. */
let uplotLoading = null;
function loadUplot() {
  if (window.uPlot) return Promise.resolve(window.uPlot);
  if (!uplotLoading) {
    uplotLoading = new Promise((resolve, reject) => {
      if (!document.querySelector("link[href$='uPlot.min.css']")) {
        document.head.append(el("link", { rel: "stylesheet", href: "/static/vendor/uplot/uPlot.min.css" }));
      }
      const script = el("script", { src: "/static/vendor/uplot/uPlot.iife.min.js" });
      script.addEventListener("load", () => resolve(window.uPlot));
      script.addEventListener("error", () => reject(new Error("could not load the plotting library")));
      document.head.append(script);
    });
  }
  return uplotLoading;
}

// ---------------------------------------------------------------- the form

function clearFormErrors() {
  const form = document.getElementById("explore-form");
  form.querySelectorAll(".field.invalid").forEach((f) => f.classList.remove("invalid"));
  form.querySelectorAll(".field-error").forEach((e) => e.remove());
  const box = document.getElementById("explore-form-error");
  box.hidden = true;
  box.textContent = "";
}

function showFormError(error) {
  const box = document.getElementById("explore-form-error");
  const lines = [];
  if (error instanceof ApiError && Array.isArray(error.detail)) {
    for (const item of error.detail) {
      const key = fieldOf(item.loc, "config");
      const field = key ? document.querySelector(`#explore-form .field[data-field="${key}"]`) : null;
      if (field) markInvalid(field, item.msg);
      lines.push(`${key || "request"}: ${item.msg}`);
    }
  } else {
    lines.push(error instanceof ApiError ? String(error.detail) : String(error && error.message ? error.message : error));
  }
  box.textContent = (error instanceof ApiError ? `Rejected (HTTP ${error.status}): ` : "") + lines.join("; ");
  box.hidden = false;
}

function fillOptions(select, values, chosen) {
  select.replaceChildren(...values.map((v) => el("option", { value: v, selected: v === chosen }, v)));
}

function applyOptions(options) {
  const form = document.getElementById("explore-form");
  const d = options.defaults;
  fillOptions(form.env, options.envs, d.env);
  for (const name of CHOICE_FIELDS) fillOptions(form[name], options.choices[name] || [d[name]], d[name]);
  for (const name of NUMBER_FIELDS) {
    form[name].value = String(d[name]);
    form[name].placeholder = String(d[name]);
  }
  form.rounds.max = String(options.limits.max_rounds);
  form.steps.max = String(options.limits.max_steps);
  followDefaults();
  updateEstimate();
}

/** Steps a round follow the chosen scene's default (the server's ``scene_steps``), the model's width and layers the
 * chosen model kind's (``model_sizes``), each until the user sets it. */
function followDefaults() {
  const form = document.getElementById("explore-form");
  const options = board.options || {};
  const sizes = (options.model_sizes || {})[form.model.value] || {};
  const values = { steps: (options.scene_steps || {})[form.env.value], hidden: sizes.hidden, layers: sizes.layers };
  for (const name of FOLLOWING) {
    if (values[name] === undefined || form[name].dataset.set === "1") continue;
    form[name].value = String(values[name]);
    form[name].placeholder = String(values[name]);
  }
}

function updateEstimate() {
  const form = document.getElementById("explore-form");
  const n = (name) => Number(form[name].value);
  const total = n("initial") + n("rounds") * n("per_round");
  document.getElementById("explore-estimate").textContent = Number.isFinite(total)
    ? `${total} scenarios collected over ${n("rounds") + 1} trainings (round 0 on ${n("initial")} random ones)` : "";
}

function formConfig() {
  const form = document.getElementById("explore-form");
  const config = {};
  for (const name of FORM_FIELDS) {
    const raw = form[name].value.trim();
    if (raw === "") continue; // the server's default
    const number = Number(raw);
    config[name] = form[name].type === "number" && Number.isFinite(number) ? number : raw;
  }
  return config;
}

async function submit(event) {
  event.preventDefault();
  clearFormErrors();
  const button = document.getElementById("explore-submit");
  button.disabled = true;
  try {
    const job = await api("POST", "/api/explore/jobs", { config: formConfig() });
    board.hidden.delete(job.id);
    await refresh();
  } catch (error) {
    showFormError(error);
  } finally {
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- the A/B picker

function renderPicker() {
  const list = document.getElementById("explore-runs");
  const shownGroups = new Map(((board.curves && board.curves.groups) || []).map((g) => [g.key, g]));
  if (!board.runs.length) {
    list.replaceChildren(el("li", { class: "muted" }, "No explore jobs yet: start one with the form."));
    return;
  }
  list.replaceChildren(...board.runs.map((run) => {
    const shown = !board.hidden.has(run.id);
    const group = shownGroups.get(run.group);
    const box = el("input", { type: "checkbox", checked: shown, "data-job-id": run.id,
      "aria-label": `show ${run.strategy} seed ${run.seed} (${run.id})` });
    box.addEventListener("change", () => {
      if (box.checked) board.hidden.delete(run.id);
      else board.hidden.add(run.id);
      saveHidden();
      refresh();
    });
    const done = Math.min(run.rounds_done, run.rounds + 1);
    return el("li", { "data-job-id": run.id, "data-status": run.status },
      el("label", {},
        box,
        el("i", { class: "swatch", style: group === undefined ? null : `background:${colourOf(group)}` }),
        el("span", { class: "run-name" }, `${run.strategy} · ${run.env} · seed ${run.seed}`)),
      el("span", { class: `badge ${run.status}` }, run.status),
      el("span", { class: "run-rounds muted", title: run.phase || "" }, `${done}/${run.rounds + 1} rounds`),
      el("a", { class: "run-rrd", href: `/api/jobs/${run.id}/artifacts/explore.rrd`, download: `${run.id}.rrd`,
        title: "the job's rerun recording" }, ".rrd"));
  }));
}

// ---------------------------------------------------------------- the plots

/** uPlot's columns for one metric: the union of the groups' scenario counts, and per group mean, high, low. */
function columns(groups, metric) {
  const xs = [...new Set(groups.flatMap((g) => g.scenarios))].sort((a, b) => a - b);
  const data = [xs];
  for (const g of groups) {
    const at = new Map(g.scenarios.map((x, i) => [x, i]));
    const s = g.metrics[metric];
    for (const part of ["mean", "high", "low"]) {
      data.push(xs.map((x) => (at.has(x) ? s[part][at.get(x)] : null)));
    }
  }
  return data;
}

function plotOptions(metric, title, groups, width) {
  const series = [{ label: "scenarios" }];
  const bands = [];
  groups.forEach((g, i) => {
    const colour = colourOf(g);
    series.push({ label: g.label, stroke: colour, width: 2, spanGaps: true, points: { show: true, size: 6 } });
    series.push({ label: `${g.label} (95% high)`, stroke: translucent(colour, 0.35), width: 1, spanGaps: true, points: { show: false } });
    series.push({ label: `${g.label} (95% low)`, stroke: translucent(colour, 0.35), width: 1, spanGaps: true, points: { show: false } });
    bands.push({ series: [3 * i + 2, 3 * i + 3], fill: translucent(colour, 0.14) });
  });
  return {
    title, width, height: 260, series, bands,
    legend: { show: false },
    scales: { x: { time: false } },
    axes: [{ label: "scenarios collected", incrs: X_INCREMENTS }, { label: "one-step pose error", size: 60 }],
  };
}

function renderPlots(uPlot) {
  const holder = document.getElementById("explore-plots");
  const curves = board.curves;
  const groups = curves.groups;
  const wanted = new Set(curves.metrics.map((m) => m.key));
  for (const [metric, entry] of board.plots) {
    if (!wanted.has(metric)) {
      entry.plot.destroy();
      entry.node.remove();
      board.plots.delete(metric);
    }
  }
  const keys = groups.map((g) => `${g.key}:${g.label}:${colourOf(g)}`).join("|");
  // Every panel's node first, then the plots: a node measured before its neighbour exists spans the whole row.
  for (const { key: metric } of curves.metrics) {
    if (!board.plots.has(metric)) {
      const node = el("div", { class: "explore-plot", "data-metric": metric });
      holder.append(node);
      board.plots.set(metric, { node, plot: null, keys: null });
    }
  }
  for (const { key: metric, title } of curves.metrics) {
    const entry = board.plots.get(metric);
    const data = columns(groups, metric);
    const width = Math.max(280, entry.node.clientWidth || holder.clientWidth / 2 - 12);
    if (entry.keys !== keys) { // another set of series: build the plot again
      if (entry.plot) entry.plot.destroy();
      entry.node.replaceChildren();
      entry.plot = new uPlot(plotOptions(metric, title, groups, width), data, entry.node);
      entry.keys = keys;
    } else {
      entry.plot.setData(data);
    }
    entry.node.dataset.series = JSON.stringify(groups.map((g) => g.label));
    entry.node.dataset.points = String(data[0].length);
  }
  document.getElementById("explore-empty").hidden = groups.length > 0;
}

function renderTable() {
  const body = document.getElementById("explore-groups-body");
  const metrics = board.curves.metrics;
  const head = document.getElementById("explore-groups-head");
  head.replaceChildren(el("tr", {}, el("th", {}, "Group"), el("th", {}, "Seeds"), el("th", {}, "Scenarios"),
    ...metrics.map((m) => el("th", { title: m.title }, `${m.key.replaceAll("_", " ")} (mean ± 95%)`))));
  body.replaceChildren(...board.curves.groups.map((g) => {
    const last = g.scenarios.length - 1;
    const cells = metrics.map(({ key }) => {
      const s = g.metrics[key];
      if (last < 0) return el("td", { class: "muted", "data-metric": key }, "no round yet");
      const mean = s.mean[last];
      const half = s.half[last];
      return el("td", { class: "num", "data-metric": key, "data-mean": mean === null ? "" : String(mean),
        "data-half": half === null ? "" : String(half), "data-n": String(s.n[last]) },
        half === null ? formatNumber(mean, "—") : formatMeanHalf(mean, half, "—"),
        s.n[last] < g.seeds.length ? el("span", { class: "muted" }, ` (${s.n[last]} of ${g.seeds.length})`) : null);
    });
    return el("tr", { "data-group": g.key, "data-label": g.label, "data-jobs": g.jobs.join(","),
      "data-active": String(g.active) },
      el("td", {}, el("i", { class: "swatch", style: `background:${colourOf(g)}` }), g.label,
        g.active ? el("span", { class: "tag live" }, "live") : null),
      el("td", {}, g.seeds.join(", ")),
      el("td", { class: "num", "data-x": last < 0 ? "" : String(g.scenarios[last]) }, last < 0 ? "—" : String(g.scenarios[last])),
      ...cells);
  }));
}

// ---------------------------------------------------------------- refresh

function schedule() {
  window.clearTimeout(board.timer);
  const live = board.runs.some((r) => ACTIVE.has(r.status));
  board.timer = window.setTimeout(refresh, live ? LIVE_MS : IDLE_MS);
}

let inFlight = null; // the load under way
let again = null; // one more load, asked for while one was under way (a pick, a new job): never a stale answer
function refresh() {
  if (inFlight) {
    if (!again) again = inFlight.then(() => { again = null; return refresh(); });
    return again;
  }
  inFlight = load().finally(() => { inFlight = null; schedule(); });
  return inFlight;
}

async function load() {
  const status = document.getElementById("explore-status");
  try {
    const [{ runs }, uPlot] = await Promise.all([api("GET", "/api/explore/runs"), loadUplot()]);
    board.runs = runs;
    const chosen = runs.filter((r) => !board.hidden.has(r.id)).map((r) => r.id);
    board.curves = await api("GET", `/api/explore/curves?jobs=${encodeURIComponent(chosen.join(","))}`);
    renderPicker();
    renderPlots(uPlot);
    renderTable();
    board.refreshes += 1;
    const live = runs.filter((r) => ACTIVE.has(r.status)).length;
    status.textContent = `${chosen.length} of ${runs.length} runs shown` + (live ? ` · ${live} live` : "");
    document.getElementById("explore-board").dataset.refreshes = String(board.refreshes);
  } catch (error) {
    status.textContent = `could not refresh: ${error && error.message ? error.message : error}`;
  }
}

/** What the board draws now, for tests and the console: per metric the series labels and uPlot's columns. */
function snapshot() {
  const panels = {};
  for (const [metric, entry] of board.plots) {
    const plot = entry.plot;
    panels[metric] = {
      labels: plot.series.slice(1).map((s) => s.label),
      shown: plot.series.slice(1).map((s) => s.show !== false),
      data: plot.data.map((column) => Array.from(column)),
    };
  }
  return { refreshes: board.refreshes, groups: board.curves ? board.curves.groups.map((g) => g.key) : [], panels };
}

async function start() {
  const form = document.getElementById("explore-form");
  if (!form) return;
  form.addEventListener("submit", submit);
  form.addEventListener("input", updateEstimate);
  for (const name of FOLLOWING) {
    form[name].addEventListener("input", () => { form[name].dataset.set = form[name].value.trim() === "" ? "" : "1"; });
  }
  for (const name of ["env", "model"]) form[name].addEventListener("change", () => { followDefaults(); updateEstimate(); });
  window.addEventListener("resize", () => {
    for (const entry of board.plots.values()) {
      if (entry.plot) entry.plot.setSize({ width: Math.max(280, entry.node.clientWidth), height: 260 });
    }
  });
  try {
    board.options = await api("GET", "/api/explore/options");
    applyOptions(board.options);
  } catch (error) {
    showFormError(error);
  }
  await refresh();
}

window.mpcuExploreBoard = { refresh, snapshot };
if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
else start();
