// MPCu Lab dashboard's plots (uPlot, vendored under /static/vendor/uplot): each train job's loss curves, one chart
// per phase, and under its row the calibration scatter with every figure of the result; `window.mpcuDashboard`.

import { el, fill, formatNumber } from "./lib.js";
import { state } from "./state.js";

const COLORS = ["#2f6fec", "#e07b39", "#1e9e5a", "#9b59b6", "#d64545", "#7a8599"];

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
export function drawLosses(jobId) {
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
export function drawCalibration(jobId) {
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
export function renderDetails(job) {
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
