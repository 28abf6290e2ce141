// Fleet page: every machine seen, sorted by what needs attention (offline, failed verification,
// pending, drift, infeasible constraints, following error near its limit); refreshed on every
// live event. Without a live view nothing is shown alive, and values of a machine not alive are
// greyed (they are its last word, not now). Times in UTC.
"use strict";
let machines = [];
const ICON = { bad: "✖", warn: "⚠", ok: "✔" };

function statusCell(m) {
  const worst = (m.attention || [])[0];
  const head = m.alive ? el("span", { class: "ok" }, "✔ alive") :
    el("span", { class: "bad-text" }, m.alive_source === "live" ? "✖ agent offline" : "✖ not live");
  return el("td", { class: "l alive" }, el("span", { class: "dot " + (m.alive ? "on" : "off"), "aria-hidden": "true" }), head,
    el("div", { class: "muted" }, "last seen " + when(m.last_seen) + (m.last_seen ? " (" + ago(m.last_seen) + ")" : "")),
    (m.attention || []).map((a) => el("div", { class: "att " + a.level }, (ICON[a.level] || "•") + " " + a.text)),
    worst ? null : el("div", { class: "muted" }, "nothing needs attention"));
}

function row(m) {
  const lc = m.last_capture, lr = m.last_recommendation;
  // following error RMS per axis (µm, arcsec on rotary axes) and its share of the axis's limit
  const info = Object.fromEntries((m.axis_info || []).map((x) => [x.axis, x]));
  const fe = Object.entries(m.monitor || {}).map(([a, v]) => { const i = info[a] || {}, rot = i.kind === "rotary";
    const lim = i.max_following_error_si, share = lim && v.fe_max ? " (" + fixed(100 * v.fe_max / lim, 1) + " % of limit)" : "";
    return a + " " + fixed((v.fe_rms || 0) * (rot ? 206264.806 : 1e6), 2) + (rot ? "″" : "") + share; }).join("; ");
  return el("tr", { "data-machine": m.machine_id, "data-score": m.attention_score, class: m.alive ? "" : "stale" },
    el("td", { class: "l" }, el("a", { href: "/machines/" + encodeURIComponent(m.machine_id) }, m.machine_id),
       m.name ? el("div", { class: "muted" }, m.name) : null),
    statusCell(m),
    el("td", { class: "l" }, m.policy || "–"),
    el("td", { class: "l" }, lc ? [lc.axis + " ", el("div", { class: "muted" }, when(lc.at)),
       lc.aborted ? el("span", { class: "badge refused" }, "✖ aborted") : null] : "–"),
    el("td", { class: "l" }, lr ? [el("code", {}, "seq " + lr.seq + " " + lr.rec_id.slice(0, 8)), " ",
       el("span", { class: "badge " + lr.status }, lr.status), el("div", { class: "muted" },
       "BW " + num(lr.bw_hz, 3, "Hz") + ", " + when(lr.created_at))] : "–"),
    el("td", { class: "l applied" }, lr ? (lr.applied ? "✔ yes" : "no") : "–"),
    el("td", { class: "l" }, (m.pending || []).length ? (m.pending || []).map((p) => el("code", {}, p.slice(0, 12) + " ")) : "–"),
    el("td", { class: "l fe" }, fe || "–"));
}

function render() {
  const body = document.querySelector("#fleet tbody");
  machines.sort((a, b) => (b.attention_score - a.attention_score) || a.machine_id.localeCompare(b.machine_id));
  body.replaceChildren(...machines.map(row));
  const alive = machines.filter((m) => m.alive).length;
  const need = machines.filter((m) => (m.attention || []).some((a) => a.level !== "ok")).length;
  document.getElementById("summary").textContent = machines.length + " machine(s), " + alive + " alive, " + need +
    " need attention; updated " + when(Date.now() / 1000);
  window.__machdr.machines = machines.map((m) => ({ id: m.machine_id, alive: m.alive, score: m.attention_score }));
}

async function refresh() {
  try { machines = await api("/api/machines"); render(); window.__machdr.ready = true; }
  catch (e) { document.getElementById("summary").textContent = e.status === 401 ? "log in to see the fleet" :
                                                                  "cannot load: " + e.message; }
}

const later = debounce(refresh, 250);
document.addEventListener("DOMContentLoaded", () => {
  refresh();
  live({}, {
    alive: (d) => { const m = machines.find((x) => x.machine_id === d.machine_id);
                    if (m) { m.alive = d.alive; m.alive_source = "live"; render(); } later(); },
    status: later, recommendation: later, audit: later,
  });
  setInterval(refresh, 15000);   // monitoring summaries and "ago" texts
});
