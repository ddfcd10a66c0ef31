// MPCu Lab's browser helpers, shared by the dashboard (app.js and its modules) and the exploration board
// (explore.js): building elements, calling the JSON API, reading its errors, formatting numbers, times and sizes.

/** Build an element: el("a", {href: "/x", class: "y"}, "text", child, ...). Text is never parsed as HTML. */
export function el(tag, attrs, ...children) {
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
export function fill(node, ...children) {
  node.replaceChildren(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
  return node;
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
  }
}

/** Call the JSON API; throws ApiError carrying the server's `detail` on a non-2xx answer. */
export async function api(method, path, body) {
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

/** The form field a FastAPI error location points at (["body", "config", "n"] -> "n"), or null. With `under`
 * ("config"), only the key right after that part counts (["body", "config"] -> null): the exploration board's. */
export function fieldOf(loc, under) {
  if (!Array.isArray(loc)) return null;
  if (under !== undefined) {
    const at = loc.indexOf(under);
    return at >= 0 && typeof loc[at + 1] === "string" ? loc[at + 1] : null;
  }
  for (let i = loc.length - 1; i >= 0; i -= 1) {
    if (typeof loc[i] === "string" && loc[i] !== "body") return loc[i];
  }
  return null;
}

/** Mark a form field invalid, the server's message under it; a field folded away (in a <details>) is opened. */
export function markInvalid(field, message) {
  field.classList.add("invalid");
  field.append(el("span", { class: "field-error" }, message));
  const more = field.closest("details");
  if (more) more.open = true;
}

export function describeError(error) {
  if (error instanceof ApiError) {
    if (Array.isArray(error.detail)) {
      return `HTTP ${error.status}: ` + error.detail.map((d) => `${fieldOf(d.loc) || "request"}: ${d.msg}`).join("; ");
    }
    return `HTTP ${error.status}: ${error.detail}`;
  }
  return String(error && error.message ? error.message : error);
}

/** A number in four significant digits (exponent form when tiny or huge); anything else as `fallback`, or as its
 * own text when none is given (the board's tables pass "—"). */
export function formatNumber(value, fallback) {
  if (typeof value !== "number" || !Number.isFinite(value)) return fallback === undefined ? String(value) : fallback;
  if (value !== 0 && (Math.abs(value) < 1e-3 || Math.abs(value) >= 1e5)) return value.toExponential(2);
  return Number(value.toPrecision(4)).toString();
}

/** A mean and its interval's half-width at one precision: the half-width's two significant digits, e.g.
 * "0.598 ± 0.081" (not "0.598 ± 0.08103"); without a usable half-width, the mean as formatNumber gives it. */
export function formatMeanHalf(mean, half, fallback) {
  if (typeof mean !== "number" || !Number.isFinite(mean)) return fallback === undefined ? String(mean) : fallback;
  if (typeof half !== "number" || !Number.isFinite(half) || half <= 0) return formatNumber(mean, fallback);
  const digits = Math.min(12, Math.max(0, 1 - Math.floor(Math.log10(half))));
  return `${mean.toFixed(digits)} ± ${half.toFixed(digits)}`;
}

export function formatDuration(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds) || seconds < 0) return "—";
  const s = Math.round(seconds);
  if (s < 60) return `${s}s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m}m ${String(s % 60).padStart(2, "0")}s`;
  return `${Math.floor(m / 60)}h ${String(m % 60).padStart(2, "0")}m`;
}

export function formatTime(unixSeconds) {
  if (typeof unixSeconds !== "number") return "—";
  const date = new Date(unixSeconds * 1000);
  const today = new Date();
  const time = date.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit" });
  if (date.toDateString() === today.toDateString()) return time;
  return `${date.toLocaleDateString([], { month: "short", day: "numeric" })} ${time}`;
}

export function formatSize(bytes) {
  if (typeof bytes !== "number") return "";
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1024 * 1024) return `${(bytes / 1024).toFixed(1)} kB`;
  return `${(bytes / 1024 / 1024).toFixed(1)} MB`;
}
