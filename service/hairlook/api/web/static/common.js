/* hairlook pages: what the artist page and the job page share (token, API calls, 401 banner, formatting). */
"use strict";

const HL = (() => {
  const TOKEN_KEY = "hairlook.apiToken";
  const authRequired = document.body.dataset.authRequired === "true";

  function token() {
    try { return localStorage.getItem(TOKEN_KEY) || ""; } catch (e) { return ""; }
  }

  function setToken(value) {
    try {
      if (value) localStorage.setItem(TOKEN_KEY, value); else localStorage.removeItem(TOKEN_KEY);
    } catch (e) { /* storage disabled: the token lives for this page only */ }
    showTokenState();
  }

  function showTokenState() {
    const st = document.getElementById("token-state");
    if (!st) return;
    const t = token();
    st.textContent = t ? "saved" : (authRequired ? "writes need a token" : "");
    st.className = t ? "ok" : (authRequired ? "warn" : "muted");
  }

  function el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "class") e.className = v;
      else if (k === "text") e.textContent = v;
      else if (k === "dataset") Object.assign(e.dataset, v);
      else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined || c === false) continue;
      e.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return e;
  }

  /* node.replaceChildren without the null / false entries of conditional children */
  function fill(node, ...children) {
    node.replaceChildren(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
    return node;
  }

  function toast(text, kind) {
    const box = document.getElementById("toasts");
    if (!box) return;
    const t = el("div", { class: "toast " + (kind || "info"), text });
    box.append(t);
    setTimeout(() => t.remove(), kind === "error" ? 9000 : 4000);
  }

  function showAuthBanner(detail) {
    const b = document.getElementById("auth-banner");
    if (!b) return;
    b.hidden = false;
    b.textContent = "401 Unauthorized: " + (detail || "a bearer token is required") +
      ". Enter the service's API token at the top right (kept in this browser) and try again.";
    const input = document.getElementById("api-token");
    if (input) { input.classList.add("invalid"); input.focus(); }
  }

  function clearAuthBanner() {
    const b = document.getElementById("auth-banner");
    if (b) { b.hidden = true; b.textContent = ""; }
    const input = document.getElementById("api-token");
    if (input) input.classList.remove("invalid");
  }

  class ApiError extends Error {
    constructor(status, body) {
      const detail = body && typeof body === "object" ? body.detail : body;
      super(typeof detail === "string" ? detail : `HTTP ${status}`);
      this.status = status;
      this.body = body;
      this.errors = (body && Array.isArray(body.errors)) ? body.errors
        : (typeof detail === "string" ? [detail] : []);
    }
  }

  /* fetch JSON from the API; writes carry the bearer token. Throws ApiError (401 also shows the banner). */
  async function api(method, url, body, opts) {
    const headers = Object.assign({}, (opts && opts.headers) || {});
    const t = token();
    if (t && method !== "GET") headers["Authorization"] = "Bearer " + t;
    let payload = body;
    if (body !== undefined && !(body instanceof FormData)) {
      headers["Content-Type"] = "application/json";
      payload = JSON.stringify(body);
    }
    let r;
    try {
      r = await fetch(url, { method, headers, body: payload });
    } catch (e) {
      throw new ApiError(0, { detail: "the service cannot be reached (" + e.message + ")" });
    }
    const text = await r.text();
    let data = text;
    try { data = text ? JSON.parse(text) : null; } catch (e) { /* not JSON */ }
    if (!r.ok) {
      const err = new ApiError(r.status, data);
      if (r.status === 401) showAuthBanner(err.message);
      throw err;
    }
    if (method !== "GET") clearAuthBanner();
    return data;
  }

  const fmt = {
    ms(v) { return v === null || v === undefined ? "–" : (v >= 100 ? v.toFixed(0) : v >= 10 ? v.toFixed(1) : v.toFixed(2)) + " ms"; },
    mb(v) { return v === null || v === undefined ? "–" : (v / 1048576).toFixed(v >= 10485760 ? 1 : 2) + " MB"; },
    num(v) {
      if (v === null || v === undefined) return "–";
      if (typeof v !== "number") return String(v);
      if (Number.isInteger(v)) return v.toLocaleString("en-US");
      return Math.abs(v) >= 100 ? v.toFixed(1) : Math.abs(v) >= 1 ? v.toFixed(3) : v.toPrecision(3);
    },
    pct(p) { return Math.round((p || 0) * 100) + " %"; },
    ago(iso) {
      if (!iso) return "";
      const s = (Date.now() - Date.parse(iso)) / 1000;
      if (!isFinite(s)) return "";
      if (s < 60) return Math.max(0, Math.round(s)) + " s ago";
      if (s < 3600) return Math.round(s / 60) + " min ago";
      if (s < 86400) return Math.round(s / 3600) + " h ago";
      return new Date(iso).toLocaleString();
    },
    duration(a, b) {
      if (!a) return "";
      const s = ((b ? Date.parse(b) : Date.now()) - Date.parse(a)) / 1000;
      return isFinite(s) ? (s < 90 ? s.toFixed(1) + " s" : (s / 60).toFixed(1) + " min") : "";
    },
  };

  /* The job statuses and the final ones, as the service's JobStatus has them (rendered into the page from
     hairlook.contract.job_statuses; the same enum as components.schemas.JobStatus of /openapi.json). */
  const JOB_STATUSES = JSON.parse(document.getElementById("job-statuses").textContent);
  const STATUSES = Object.freeze([...JOB_STATUSES.statuses]);
  const FINAL = new Set(JOB_STATUSES.final);

  function statusBadge(status) {
    return el("span", { class: "status " + status, text: status });
  }

  /* A flat key/value table of any JSON object (the time-budget answer, unknown shapes). */
  function kvTable(obj, prefix) {
    const rows = [];
    const walk = (o, p) => {
      for (const [k, v] of Object.entries(o)) {
        const key = p ? p + "." + k : k;
        if (v && typeof v === "object" && !Array.isArray(v)) walk(v, key);
        else rows.push(el("tr", {}, el("th", { text: key }), el("td", { text: Array.isArray(v) ? JSON.stringify(v) : fmt.num(v) })));
      }
    };
    walk(obj, prefix || "");
    return el("table", { class: "kv" }, el("tbody", {}, rows));
  }

  /* The job's `budget` (POST /v1/jobs?time_budget_ms=): {chosen, settings, predicted_ms, predicted_error,
     trade_run, budget_ms, device_class, actual_ms}; fields it does not know are listed as they are. */
  function renderBudget(box, budget) {
    if (!box) return;
    box.replaceChildren();
    if (!budget || typeof budget !== "object") { box.hidden = true; return; }
    box.hidden = false;
    box.append(el("h3", { text: "Time budget: what the service chose" }));
    const fact = (label, v, f) => v === undefined || v === null ? null
      : el("span", {}, label + " ", el("b", { text: f ? f(v) : (typeof v === "object" ? JSON.stringify(v) : String(v)) }));
    const ms = (v) => typeof v === "number" ? fmt.ms(v) : String(v);
    box.append(fill(el("div", { class: "facts" }),
      fact("budget", budget.budget_ms, ms), fact("chosen", typeof budget.chosen === "object" ? undefined : budget.chosen),
      fact("predicted time", budget.predicted_ms, ms), fact("predicted error", budget.predicted_error, fmt.num),
      fact("actual time", budget.actual_ms, ms), fact("device class", budget.device_class),
      fact("trade run", budget.trade_run)));
    const knobs = budget.settings && typeof budget.settings === "object" ? budget.settings
      : (budget.chosen && typeof budget.chosen === "object" ? budget.chosen : null);
    if (knobs) box.append(el("h4", { text: "chosen settings" }), kvTable(knobs));
    const known = ["chosen", "settings", "predicted_ms", "predicted_error", "trade_run", "budget_ms", "device_class", "actual_ms"];
    const rest = Object.fromEntries(Object.entries(budget).filter(([k]) => !known.includes(k)));
    if (Object.keys(rest).length) box.append(el("details", {}, el("summary", { text: "more budget fields" }), kvTable(rest)));
  }

  function initTokenField() {
    const input = document.getElementById("api-token");
    const save = document.getElementById("token-save");
    if (!input) return;
    // the form never submits (no inline handler: the pages' Content-Security-Policy allows none)
    document.getElementById("token-form").addEventListener("submit", (e) => e.preventDefault());
    input.value = token();
    const commit = () => { setToken(input.value.trim()); clearAuthBanner(); toast(input.value.trim() ? "Token saved in this browser" : "Token cleared"); };
    save.addEventListener("click", commit);
    input.addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); commit(); } });
    input.addEventListener("change", () => setToken(input.value.trim()));
    showTokenState();
  }

  document.addEventListener("DOMContentLoaded", initTokenField);

  return { api, ApiError, el, fill, toast, fmt, STATUSES, FINAL, statusBadge, token, setToken, kvTable, renderBudget,
           showAuthBanner, clearAuthBanner, authRequired };
})();
