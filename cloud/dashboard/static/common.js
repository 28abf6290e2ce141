// Shared helpers of the dashboard pages (no framework, no build step, nothing fetched from
// elsewhere). window.__machdr holds counters that tests and curious users can read.
"use strict";
window.__machdr = { events: {}, errors: [], ready: false, draws: 0, monitorBlocks: 0 };

function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v; else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v); else e.setAttribute(k, v);
  }
  for (const k of kids.flat()) if (k !== null && k !== undefined)
    e.append(k instanceof Node ? k : document.createTextNode(String(k)));
  return e;
}

function num(v, digits = 4, unit = "") {
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  if (typeof v !== "number") return String(v);
  let t = Math.abs(v) >= 1e5 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(digits - 1)
                                                                 : v.toPrecision(digits);
  if (t.indexOf("e") < 0 && t.indexOf(".") >= 0) t = t.replace(/\.?0+$/, "");
  return unit ? t + " " + unit : t;
}

function fixed(v, d = 2) {
  if (v === null || v === undefined) return "–";
  const t = Number(v).toFixed(d);
  return Number(t) === 0 ? t.replace("-", "") : t;   // no "-0.00"
}

function when(t) {
  if (!t) return "–";
  return new Date(t * 1000).toISOString().replace("T", " ").slice(0, 19) + "Z";
}

function ago(t) {
  if (!t) return "";
  const s = Math.max(0, Date.now() / 1000 - t);
  if (s < 90) return Math.round(s) + " s ago";
  if (s < 5400) return Math.round(s / 60) + " min ago";
  if (s < 129600) return Math.round(s / 3600) + " h ago";
  return Math.round(s / 86400) + " d ago";
}

async function api(path, opts) {
  const r = await fetch(path, Object.assign({ headers: { "Accept": "application/json" } }, opts || {}));
  let body = null;
  try { body = await r.json(); } catch (e) { body = null; }
  if (!r.ok) {
    // a read refused for want of a login (off loopback): ask for the token once, then reload
    if (r.status === 401 && !(opts && opts.method && opts.method !== "GET")) showLogin();
    const d = body && (body.detail !== undefined ? body.detail : body);
    const msg = typeof d === "string" ? d : JSON.stringify(d);
    const err = new Error(r.status + ": " + msg); err.status = r.status; err.body = body;
    throw err;
  }
  return body;
}

// The login form, shown when a read answers 401 (the dashboard is served off loopback, or with
// [http] login = true). POST /api/login sets an HttpOnly session cookie: reads and actions then
// work with it; the token itself is not kept by the page.
function showLogin() {
  if (document.getElementById("login")) return;
  window.__machdr.login = "asked";
  const input = el("input", { type: "password", id: "login-token", name: "token", required: true,
                              autocomplete: "current-password", "aria-describedby": "login-why" });
  const status = el("p", { id: "login-status", class: "err", role: "alert" });
  const go = el("button", { type: "submit", id: "login-go" }, "Log in");
  const form = el("form", { id: "login", class: "panel login", "aria-labelledby": "login-title",
    onsubmit: async (e) => {
      e.preventDefault(); status.textContent = ""; go.disabled = true;
      try {
        await api("/api/login", { method: "POST", headers: { "Content-Type": "application/json",
                  "Accept": "application/json" }, body: JSON.stringify({ token: input.value.trim() }) });
        window.__machdr.login = "done"; location.reload();
      } catch (err) {
        status.textContent = err.status === 403 ? "✖ wrong token" : "✖ " + err.message;
        input.select();
      } finally { go.disabled = false; }
    } },
    el("h2", { id: "login-title" }, "Log in"),
    el("p", { id: "login-why", class: "muted" }, "This dashboard needs its token ([http] token of " +
       "cloud.toml) to show the fleet's data."),
    el("label", { for: "login-token" }, "Token "), input, " ", go, status);
  const main = document.querySelector("main") || document.body;
  main.prepend(form);
  input.focus();
}

async function logout() {
  try { await api("/api/logout", { method: "POST" }); } catch (e) { /* ended anyway */ }
  location.reload();
}

// With a session, a "Log out" button in the header; the action panel says actions use it.
document.addEventListener("DOMContentLoaded", () => {
  api("/api/session").then((s) => {
    window.__machdr.session = s;
    if (!s.session) return;
    const h = document.querySelector("header");
    if (h) h.append(el("button", { id: "logout", class: "secondary", onclick: logout }, "Log out"));
    const st = document.getElementById("token-state");
    if (st && !auth.token()) st.textContent = "logged in: actions use the session";
  }).catch(() => null);
});

// The action token lives in this tab's sessionStorage only: sent as a bearer header, never a
// cookie (logged in, the session cookie counts for actions too).
const auth = {
  token() { return sessionStorage.getItem("machdr.token") || ""; },
  who() { return sessionStorage.getItem("machdr.who") || ""; },
  save(token, who) { sessionStorage.setItem("machdr.token", token); sessionStorage.setItem("machdr.who", who); },
};

async function act(path, body) {
  const headers = { "Content-Type": "application/json", "Accept": "application/json" };
  if (auth.token()) headers["Authorization"] = "Bearer " + auth.token();
  if (auth.who()) body = Object.assign({ who: auth.who() }, body);
  return api(path, { method: "POST", headers, body: JSON.stringify(body) });
}

function authPanel(onSaved) {
  const token = el("input", { type: "password", id: "token", size: 18, placeholder: "[http] token",
                              autocomplete: "off", "aria-label": "action token ([http] token)" });
  const who = el("input", { type: "text", id: "who", size: 10, placeholder: "your name", "aria-label": "your name (recorded with each action)" });
  token.value = auth.token(); who.value = auth.who();
  const save = el("button", { id: "save-token", onclick: () => {
    auth.save(token.value.trim(), who.value.trim()); state.textContent = auth.token() ? "token set" : "read-only";
    if (onSaved) onSaved(); } }, "Use");
  const state = el("span", { class: "muted", id: "token-state", role: "status" }, auth.token() ? "token set" : "read-only");
  return el("span", {}, el("label", { for: "token" }, "Actions: "), token, " ", who, " ", save, " ", state);
}

function message(text, ok) {
  const m = document.getElementById("msg");
  if (!m) return;
  m.textContent = (ok ? "✔ " : "✖ ") + text; m.className = ok ? "ok" : "err";
}

// Server-sent events bridged from Zenoh; reconnects by itself (EventSource does).
function live(params, handlers) {
  const q = new URLSearchParams(params).toString();
  const dot = document.getElementById("live");
  const src = new EventSource("/api/events" + (q ? "?" + q : ""));
  const count = (name) => { window.__machdr.events[name] = (window.__machdr.events[name] || 0) + 1; };
  src.addEventListener("hello", (e) => {
    count("hello");
    const h = JSON.parse(e.data);
    if (dot) { dot.className = "dot " + (h.live ? "on" : "off");
               dot.title = h.live ? "live (Zenoh)" : "history only: no Zenoh connection"; }
    const txt = document.getElementById("live-text");
    if (txt) txt.textContent = h.live ? "live" : "history only";
    if (handlers.hello) { try { handlers.hello(h); } catch (err) { window.__machdr.errors.push(String(err)); } }
  });
  for (const name of ["alive", "status", "recommendation", "audit", "monitor"]) {
    src.addEventListener(name, (e) => {
      count(name);
      if (handlers[name]) {
        try { handlers[name](JSON.parse(e.data)); }
        catch (err) { window.__machdr.errors.push(String(err)); }
      }
    });
  }
  src.onerror = () => { if (dot) { dot.className = "dot off"; dot.title = "reconnecting"; } };
  return src;
}

function debounce(fn, ms) {
  let t = null;
  return (...a) => { clearTimeout(t); t = setTimeout(() => fn(...a), ms); };
}

window.addEventListener("error", (e) => window.__machdr.errors.push(String(e.message)));
