// MPCu Lab dashboard's shared state: what the page knows of the lab (info, models, jobs) and what it has drawn
// (rows, details, streams, plots), read and written by the dashboard's modules; and its notice line.

// Whether a job still changes by itself (`job.active`), can never change again (`job.terminal`) and what a user
// may do with it (`job.actions`) come from the server, the store's lifecycle rules; no table of statuses here.
export const state = {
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

export function showNotice(text) {
  const notice = document.getElementById("notice");
  notice.textContent = text;
  notice.hidden = !text;
  if (text) window.setTimeout(() => { if (notice.textContent === text) notice.hidden = true; }, 8000);
}
