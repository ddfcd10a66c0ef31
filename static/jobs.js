// MPCu Lab dashboard's jobs table: a row per job, newest first, live from each active job's server-sent events and
// a poll of the list; its actions (cancel, resume, delete, details), its files and the plot data read from them.

import { api, describeError, el, fill, formatDuration, formatNumber, formatSize, formatTime } from "./lib.js";
import { fillDatasets, loadModels } from "./form.js";
import { countText, jobScene, jobSummary, percentOf, phaseText, prePostBars, resultFigures } from "./figures.js";
import { drawCalibration, drawLosses, renderDetails } from "./plots.js";
import { showNotice, state } from "./state.js";

const LIVE_PLOT_MS = 3000; // a running job's files (and so its loss curves) are re-read at most this often

// ---------------------------------------------------------------- the jobs table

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
export function upsertJob(job, { fresh = false } = {}) {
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

export async function pollJobs() {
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
