// History view: captures, models, recommendations, applied changes, refusals with their reasons
// and this dashboard's requests, in time order; filter by axis and kind; captures download as MCAP.
"use strict";
const History = {
  id: "history", root: null, loaded: false,
  init(root) {
    this.root = root;
    this.axis = el("select", { id: "hist-axis", onchange: () => this.refresh() }, el("option", { value: "" }, "all axes"));
    this.kind = el("select", { id: "hist-kind", onchange: () => this.refresh() }, el("option", { value: "" }, "all events"),
      ["capture", "capture_refused", "model", "recommendation", "pending", "applied", "refused", "rolled_back", "verified", "request"]
        .map((k) => el("option", { value: k }, k)));
    this.table = el("table", { id: "history-table" });
    root.append(el("h2", {}, "Operation history"), el("p", { class: "muted" }, "newest first; refusals carry the agent's reason; captures download as MCAP"), el("div", { class: "panel" }, el("label", {}, "axis ", this.axis),
      el("label", {}, "event ", this.kind)), this.table);
  },
  shown() { if (!this.loaded) this.refresh(); },

  text(e) {
    const d = e.detail || {}, g = (x) => x ? ["kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff", "ff_time_s"].filter((k) => k in x).map((k) => k + "=" + num(x[k], 5)).join(" ") + (x.filters && x.filters.length ? " " + x.filters.length + " filter(s)" : "") : "–";
    switch (e.kind) {
      case "capture": return "loops " + (d.loops || []).join(", ") + "; gains " + g(d.gains) + (d.aborted ? "; ABORTED" : "") +
                             (d.aborted && d.reason ? ": " + d.reason : "") + (d.received === false ? "; not received by the cloud yet" : "");
      case "model": return d.drift && d.drift.message ? d.drift.message : "identified";
      case "recommendation": return "status " + d.status + ", BW " + num(d.bw_hz, 4, "Hz") + "; reason: " + (d.reason || "–");
      case "request": return d.action + " by " + d.who + ": " + d.outcome + (d.reason ? " — " + d.reason : "") +
                             (d.rec_id ? " (rec " + d.rec_id.slice(0, 12) + ")" : "");
      default: return (d.before || d.after ? g(d.before) + " → " + g(d.after) + "; " : "") + "reason: " + (d.reason || "–") +
                      (d.rec_id ? " (rec " + String(d.rec_id).slice(0, 12) + ")" : "");
    }
  },

  async refresh() {
    const q = new URLSearchParams();
    if (this.axis.value) q.set("axis", this.axis.value);
    if (this.kind.value) q.set("kind", this.kind.value);
    let ev;
    try { ev = await api(base + "/history" + (q.toString() ? "?" + q : "")); }
    catch (e) { this.table.replaceChildren(el("tr", {}, el("td", { class: "bad" }, e.message))); return; }
    this.loaded = true;
    for (const a of new Set(ev.flatMap((e) => e.axes || []))) {
      if (!this.axis.querySelector('option[value="' + a + '"]')) this.axis.append(el("option", { value: a }, a));
    }
    const head = el("thead", {}, el("tr", {}, ...["time (UTC)", "event", "axis", "id", "detail", ""].map((h) => el("th", { class: "l" }, h))));
    const rows = ev.slice().reverse().map((e) => el("tr", { "data-kind": e.kind, class: e.kind.endsWith("refused") ? "refused" : "" },
      el("td", { class: "l" }, when(e.at)), el("td", { class: "l" }, el("span", { class: "badge " + e.kind }, e.kind)),
      el("td", { class: "l" }, e.axis || (e.axes || []).join("") || "all"), el("td", { class: "l" }, el("code", {}, String(e.id).slice(0, 32))),
      el("td", { class: "l" + (e.kind.endsWith("refused") ? " bad" : "") }, this.text(e)),
      el("td", { class: "l" }, e.download ? el("a", { href: e.download, download: e.id + ".mcap", class: "mcap" }, "MCAP") : "")));
    this.table.replaceChildren(head, el("tbody", {}, rows));
    window.__machdr.history = ev.map((e) => ({ kind: e.kind, id: e.id, axis: e.axis, detail: e.detail }));
  },
};
