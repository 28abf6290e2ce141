// Machine page: tabs (tuning, monitoring, history), the alive flag, live events.
"use strict";
const MID = decodeURIComponent(location.pathname.split("/").filter(Boolean)[1] || "");
const base = "/api/machines/" + encodeURIComponent(MID);
const views = { tuning: Tuning, monitoring: Monitoring, history: History, trends: Trends };

function show() {
  const name = (location.hash || "#tuning").slice(1);
  const v = views[name] ? name : "tuning";
  for (const k of Object.keys(views)) {
    document.getElementById("view-" + k).hidden = k !== v;
    const tab = document.querySelector('nav.tabs a[data-view="' + k + '"]');
    tab.className = k === v ? "active" : "";
    tab.setAttribute("aria-selected", k === v ? "true" : "false");
    tab.tabIndex = k === v ? 0 : -1;
  }
  window.__machdr.view = v;
  views[v].shown();
}

async function header() {
  try {
    const m = await api(base);
    document.getElementById("alive").className = "dot " + (m.alive ? "on" : "off");
    document.getElementById("alive-text").textContent = m.alive ? "✔ alive" :
      m.alive_source === "live" ? "✖ agent offline" : "last seen " + when(m.last_seen) + " (" + ago(m.last_seen) + ")";
    document.title = "Machine Dr. — " + MID;
    if (!Monitoring.axes.length) Monitoring.setAxes(m.axis_info);
    return m;
  } catch (e) { message(e.message, false); return null; }
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("mid").textContent = MID;
  document.getElementById("auth").append(authPanel(() => Tuning.refresh()));
  for (const v of Object.values(views)) v.init(document.getElementById("view-" + v.id));
  window.addEventListener("hashchange", show);
  header();
  show();
  // actions the dashboard cannot do are disabled, saying why (GET /api/health)
  api("/api/health").then((h) => {
    window.__machdr.health = h;
    const why = !h.actions ? "actions are disabled on this dashboard (no [http] token)" :
      !h.zenoh ? "no connection to the machines (history only): actions are off" : null;
    if (why) { const b = document.getElementById("cap-go"); if (b) { b.disabled = true; b.title = why; }
               document.getElementById("token-state").textContent = why; }
  }).catch(() => null);
  const changed = debounce(() => { header(); Tuning.refresh(); History.refresh(); Trends.refresh(); }, 300);
  live({ machine: MID, monitor: "true" }, {
    hello: (h) => Monitoring.hello(h),
    alive: (d) => { document.getElementById("alive").className = "dot " + (d.alive ? "on" : "off");
                    document.getElementById("alive-text").textContent = d.alive ? "✔ alive" : "✖ agent offline"; },
    status: (d) => { Tuning.status(d.status); },
    recommendation: changed, audit: changed,
    monitor: (d) => Monitoring.block(d),
  });
});
