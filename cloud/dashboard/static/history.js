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
    this.groupBox = el("div", { id: "history-groups" });
    root.append(el("h2", {}, "Operation history"), el("p", { class: "muted" }, "newest first; refusals carry the agent's reason; captures download as MCAP"),
      el("div", { class: "panel" }, el("label", { for: "hist-axis" }, "axis "), this.axis, " ", el("label", { for: "hist-kind" }, "event "), this.kind),
      this.groupBox, el("h3", {}, "Every event"), el("div", { class: "scroll" }, this.table));
  },
  shown() { if (!this.loaded) this.refresh(); },

  text(e) {
    const d = e.detail || {}, g = (x) => x ? ["kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff", "ff_time_s"].filter((k) => k in x).map((k) => k + "=" + num(x[k], 5)).join(" ") + (x.filters && x.filters.length ? " " + x.filters.length + " filter(s)" : "") : "–";
    const reason = (r) => (r || "–").replace(/`machdr-agent apply [0-9a-f]+` to apply/, "approve it in the Tuning tab");
    switch (e.kind) {
      case "capture": return "loops " + (d.loops || []).join(", ") + "; gains " + g(d.gains) + (d.aborted ? "; ✖ ABORTED" : "") +
                             (d.aborted && d.reason ? ": " + d.reason : "") + (d.received === false ? "; not received by the cloud yet" : "");
      case "model": return "fit error " + fixed(d.fit_error, 4) + ", mean coherence γ² " + fixed(d.coherence_mean, 3) +
                           (d.drift && d.drift.message ? "; " + d.drift.message : "") + ((d.warnings || []).length ? "; ⚠ " + d.warnings.length + " warning(s)" : "");
      case "recommendation": return "status " + d.status + ", BW " + num(d.bw_hz, 4, "Hz") + "; reason: " + (d.reason || "–");
      case "request": return d.action + " by " + d.who + ": " + d.outcome + (d.reason ? " — " + d.reason : "") +
                             (d.rec_id ? " (rec " + d.rec_id.slice(0, 12) + ")" : "");
      default: return (d.before || d.after ? g(d.before) + " → " + g(d.after) + "; " : "") + "reason: " + reason(d.reason) +
                      (d.rec_id ? " (rec " + String(d.rec_id).slice(0, 12) + ")" : "");
    }
  },

  // per recommendation its story: received → pending → applied → verified (or refused, rolled back)
  groups(ev) {
    const by = new Map();
    for (const e of ev) if (e.rec_id && e.kind !== "request") {
      if (!by.has(e.rec_id)) by.set(e.rec_id, { rec_id: e.rec_id, seq: e.seq, steps: [] });
      by.get(e.rec_id).steps.push(e);
    }
    const order = ["recommendation", "received", "pending", "refused", "applied", "verified", "rolled_back"];
    const icon = { recommendation: "•", received: "↓", pending: "…", refused: "✖", applied: "✔", verified: "✔", rolled_back: "↩" };
    const rows = Array.from(by.values()).reverse().map((gr) => {
      const steps = [];
      for (const k of order) {
        const s = gr.steps.filter((e) => e.kind === k);
        if (!s.length) continue;
        const axes = Array.from(new Set(s.map((e) => e.axis).filter(Boolean)));
        steps.push(el("span", { class: "step " + k, "data-step": k }, icon[k] + " " + (k === "recommendation" ? "received by the cloud" : k.replace("_", " ")) +
          (axes.length ? " (" + axes.join(",") + ")" : "") + " " + when(s[0].at).slice(11)));
      }
      const parts = steps.flatMap((x, i) => i ? [" → ", x] : [x]);
      return el("tr", { "data-rec": gr.rec_id }, el("td", {}, gr.seq ? "seq " + gr.seq : "–"),
        el("td", { class: "l" }, el("code", {}, gr.rec_id.slice(0, 12))), el("td", { class: "l" }, parts));
    });
    return el("div", { class: "scroll" }, el("table", { id: "rec-groups" }, el("thead", {}, el("tr", {},
      ...["seq", "recommendation", "received → applied → verified (UTC)"].map((h) => el("th", { class: "l" }, h)))), el("tbody", {}, rows)));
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
    // "applying" is the agent's intent before "applied": one row per change, not two
    const applied = new Set(ev.filter((e) => e.kind === "applied").map((e) => e.rec_id + "/" + e.axis));
    const shown = ev.filter((e) => !(e.kind === "applying" && applied.has(e.rec_id + "/" + e.axis)));
    const head = el("thead", {}, el("tr", {}, ...["time (UTC)", "event", "axis", "id", "detail", "files"].map((h) => el("th", { class: "l" }, h))));
    const rows = shown.slice().reverse().map((e) => el("tr", { "data-kind": e.kind, "data-id": e.id, class: e.kind.endsWith("refused") ? "refused" : "" },
      el("td", { class: "l" }, when(e.at)), el("td", { class: "l" }, el("span", { class: "badge " + e.kind }, e.kind)),
      el("td", { class: "l" }, e.axis || (e.axes || []).join("") || "all"), el("td", { class: "l" }, el("code", {}, String(e.id).slice(0, 32))),
      el("td", { class: "l" + (e.kind.endsWith("refused") ? " bad" : "") }, this.text(e)),
      el("td", { class: "l" }, e.download ? [el("a", { href: e.download, download: e.id + ".mcap", class: "mcap" }, "MCAP"), " ",
        el("a", { href: e.foxglove + encodeURIComponent(location.origin + e.download), class: "foxglove", target: "_blank", rel: "noopener" }, "open in Foxglove")] : "")));
    this.groupBox.replaceChildren(el("h3", {}, "Per recommendation"), this.groups(ev));
    this.table.replaceChildren(head, el("tbody", {}, rows));
    window.__machdr.history = ev.map((e) => ({ kind: e.kind, id: e.id, axis: e.axis, detail: e.detail }));
  },
};
