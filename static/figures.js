// MPCu Lab dashboard: what a job's row says in words and bars: its headline figures, its progress, its config in
// one line, and the pre- vs post-planning bars (with a warning when MPCu did worse than random).

import { el, formatNumber } from "./lib.js";
import { state } from "./state.js";

// ---------------------------------------------------------------- jobs

/** A finished job's headline figures from its result: rates and held-out losses first, at most four. */
export function resultFigures(job) {
  if (job.status !== "succeeded" || !job.result || typeof job.result !== "object") return [];
  const numeric = Object.entries(job.result).filter(([, v]) => typeof v === "number" && Number.isFinite(v));
  const rank = ([k]) => (/interaction_rate$/.test(k) ? 0 : /rate/.test(k) ? 1 : /heldout.*loss/.test(k) ? 2 : 3);
  return numeric.sort((a, b) => rank(a) - rank(b)).slice(0, 4);
}

/** The bar's fill: the current phase's share done (each phase counts its own units), full once succeeded. */
export function percentOf(job) {
  const progress = job.progress || {};
  if (job.status === "succeeded") return 100;
  if (!progress.total) return 0;
  return Math.max(0, Math.min(100, (100 * progress.step) / progress.total));
}

/** "2/4 dynamics": the phase, and where it stands among the job's stages when the worker named them. */
export function phaseText(job) {
  const progress = job.progress || {};
  const idle = { queued: "waiting", running: "starting" };
  if (!progress.phase) return idle[job.status] || "";
  const stages = Array.isArray(progress.stages) ? progress.stages : [];
  const index = stages.indexOf(progress.phase);
  return index >= 0 && stages.length > 1 ? `${index + 1}/${stages.length} ${progress.phase}` : progress.phase;
}

/** "120/300 steps · 40%": the phase's own count in its own unit. */
export function countText(job) {
  const progress = job.progress || {};
  const pct = Math.round(percentOf(job));
  if (!progress.total) return `${pct}%`;
  return `${progress.step}/${progress.total}${progress.unit ? ` ${progress.unit}` : ""} · ${pct}%`;
}

export function jobScene(job) {
  return (job.config && job.config.env) || "—";
}

export function jobSummary(job) {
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
export function prePostBars(job) {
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
