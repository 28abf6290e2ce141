// Fleet page: every machine seen, alive or not; refreshed on every live event.
"use strict";
let machines = [];

function row(m) {
  const lc = m.last_capture, lr = m.last_recommendation;
  const drift = (m.drift || []).filter((d) => d.flag);
  const fe = Object.entries(m.monitor || {}).map(([a, v]) => a + " " + fixed((v.fe_rms || 0) * 1e6, 2)).join("  ");
  return el("tr", { "data-machine": m.machine_id },
    el("td", { class: "l" }, el("a", { href: "/machines/" + encodeURIComponent(m.machine_id) }, m.machine_id),
       m.name ? el("div", { class: "muted" }, m.name) : null),
    el("td", { class: "l alive" }, el("span", { class: "dot " + (m.alive ? "on" : "off") }),
       m.alive ? "alive" : "gone", el("div", { class: "muted" }, m.alive_source === "live" ? "" : "last seen " + ago(m.last_seen))),
    el("td", { class: "l" }, m.policy || "–"),
    el("td", { class: "l" }, lc ? [lc.axis + " ", el("span", { class: "muted" }, ago(lc.at)),
       lc.aborted ? el("span", { class: "badge refused" }, "aborted") : null] : "–"),
    el("td", { class: "l" }, lr ? [el("code", {}, lr.rec_id.slice(0, 12)), " ",
       el("span", { class: "badge " + lr.status }, lr.status), el("div", { class: "muted" },
       "BW " + num(lr.bw_hz, 3, "Hz") + ", " + ago(lr.created_at))] : "–"),
    el("td", { class: "l applied" }, lr ? (lr.applied ? "yes" : "no") : "–"),
    el("td", { class: "l" }, (m.pending || []).length ? (m.pending || []).map((p) => el("code", {}, p.slice(0, 12))) : "–"),
    el("td", { class: "l" }, drift.length ? drift.map((d) => el("div", { class: "warn" }, d.axis + ": " + d.message)) : "–"),
    el("td", {}, fe || "–"));
}

function render() {
  const body = document.querySelector("#fleet tbody");
  body.replaceChildren(...machines.map(row));
  const alive = machines.filter((m) => m.alive).length;
  document.getElementById("summary").textContent =
    machines.length + " machine(s), " + alive + " alive; updated " + new Date().toLocaleTimeString();
  window.__machdr.machines = machines.map((m) => ({ id: m.machine_id, alive: m.alive }));
}

async function refresh() {
  try { machines = await api("/api/machines"); render(); window.__machdr.ready = true; }
  catch (e) { document.getElementById("summary").textContent = "cannot load: " + e.message; }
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
