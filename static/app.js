// MPCu Lab dashboard: the job form, the live jobs table (server-sent events), artifacts, models, and each job's
// plots (uPlot, vendored under /static/vendor/uplot): loss curves, calibration, pre- vs post-MPCu rates.
// The entry module (index.html loads it as a module): it starts the form and the table, from form.js, jobs.js,
// figures.js and plots.js, over the helpers in lib.js and the page's state in state.js.

import { api } from "./lib.js";
import { applyData, applyEnv, applyKind, buildJobRequest, clearFormErrors, followSteps, loadInfo, loadModels,
  showFormError, updateEstimate } from "./form.js";
import { pollJobs, upsertJob } from "./jobs.js";
import { state } from "./state.js";

const POLL_MS = 4000;

// ---------------------------------------------------------------- start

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
