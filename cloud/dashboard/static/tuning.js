// Tuning view: per axis the identified parameters (±1σ), current vs recommended gains with the
// predicted bandwidths and margins, binding/infeasible constraints, and the report's figures.
"use strict";
const PARAM = {
  jm: ["Jm, motor inertia", "kg·m²"], bm: ["Bm, motor viscous damping", "N·m·s/rad"],
  mt: ["Mt, table mass", "kg"], ct: ["Ct, table damping", "N·s/m"], k: ["K, stiffness", "N/m"],
  jm_eff: ["Je = Jm + Mt·R², effective inertia", "kg·m²"], bm_eff: ["Be, effective damping", "N·m·s/rad"],
  k_mt: ["K/Mt", "N/(m·kg)"], ct_mt: ["Ct/Mt", "N·s/(m·kg)"], mass_ratio: ["Mt·R²/Je", "–"],
  coulomb: ["Coulomb friction", ""],
};

const Tuning = {
  id: "tuning", root: null, doc: null, pending: [],
  init(root) { this.root = root; },
  shown() { if (!this.doc) this.refresh(); },

  status(st) {   // a live status: current gains and pending recommendations
    if (!this.doc || !st) return;
    const p = JSON.stringify(st.pending || []);
    if (p !== JSON.stringify(this.pending)) this.refresh();
  },

  async refresh() {
    try { this.doc = await api(base + "/tuning"); }
    catch (e) { this.root.replaceChildren(el("p", { class: "bad" }, e.message)); return; }
    this.pending = this.doc.pending || [];
    this.render();
  },

  render() {
    const d = this.doc, r = d.recommendation;
    const out = [el("h2", {}, "Recommendation")];
    if (!r) out.push(el("p", { class: "note" }, "No recommendation yet: capture every axis first."));
    else out.push(el("p", {}, el("code", { id: "rec-id" }, r.rec_id), " ",
      el("span", { class: "badge " + r.status, id: "rec-status" }, r.status), " — ",
      (d.groups || []).map((g) => "group " + g.axes.join("+") + ": common position bandwidth " +
                             num(g.bw_hz, 4, "Hz") + " (set by " + g.limited_by + ")").join("; "),
      el("div", { class: "muted" }, "created " + when(r.created_at) + "; reason: " + (r.reason || "–"))));
    out.push(this.pendingPanel());
    out.push(el("h2", {}, "Axes"));
    out.push(this.summary());
    for (const a of d.axes) out.push(this.axis(a));
    out.push(this.circle());
    this.root.replaceChildren(...out);
    window.__machdr.tuning = { axes: d.axes.map((a) => ({ axis: a.axis, recommended: a.recommended && a.recommended.after,
                                                          figures: a.figures.length })) };
  },

  pendingPanel() {
    const p = el("div", { class: "panel", id: "pending" }, el("b", {}, "Pending on the machine: "));
    if (!this.pending.length) { p.append("none"); return p; }
    for (const id of this.pending) {
      p.append(el("code", {}, id.slice(0, 12)), " ",
        el("button", { class: "approve", "data-rec": id, onclick: (e) => this.approve(id, e.target) },
           "Approve and apply"), " ");
    }
    p.append(el("span", { class: "muted" }, " the agent checks it again before it writes anything"));
    return p;
  },

  async approve(id, button) {
    button.disabled = true;
    message("approving " + id.slice(0, 12) + "…", true);
    try {
      const r = await act(base + "/approve", { rec_id: id });
      message("applied: " + (r.agent.axes || []).join(", ") + " (" + r.request.who + ")", true);
      window.__machdr.lastAction = { ok: true, status: 200, body: r };
    } catch (e) {
      message("not applied — " + e.message, false);
      window.__machdr.lastAction = { ok: false, status: e.status, body: e.body };
    }
    button.disabled = false;
    this.refresh(); History.refresh();
  },

  summary() {
    const rows = this.doc.axes.map((a) => {
      const t = a.recommended, g = (k) => t ? num(t.before[k], 5) + " → " + num(t.after[k], 5) : "–";
      const bw = (pr) => pr && pr.position ? num(pr.position.bw_hz, 4) : "–";
      return el("tr", { "data-axis": a.axis }, el("td", { class: "l" }, el("a", { href: "#tuning", onclick: (e) => {
        e.preventDefault(); document.getElementById("axis-" + a.axis).scrollIntoView(); } }, a.axis)),
        el("td", { class: "l" }, a.kind || "–"), el("td", { class: "l" }, a.model ? "identified" : "no model"),
        el("td", {}, g("kpp")), el("td", {}, g("kvp")), el("td", {}, g("kvi")),
        el("td", {}, t ? bw(t.predicted_before) + " → " + bw(t.predicted) : "–"),
        el("td", { class: "l" }, t ? (t.binding || []).join(", ") || "none" : "–"));
    });
    return el("table", { id: "summary" }, el("thead", {}, el("tr", {}, el("th", { class: "l" }, "axis"),
      el("th", { class: "l" }, "kind"), el("th", { class: "l" }, "state"), el("th", {}, "Kpp [1/s]"),
      el("th", {}, "Kvp [A·s/rad]"), el("th", {}, "Kvi [A/rad]"), el("th", {}, "BW pos [Hz]"),
      el("th", { class: "l" }, "binding"))), el("tbody", {}, rows));
  },

  params(m) {
    const rows = m.params.map((p) => {
      const [name, unit] = PARAM[p.name] || [p.name, ""];
      return el("tr", {}, el("td", { class: "l" }, name), el("td", {}, num(p.value, 4)),
        el("td", {}, num(p.stderr, 2)), el("td", {}, p.rel_stderr === null ? "–" : num(100 * p.rel_stderr, 2) + " %"),
        el("td", { class: "l" }, p.unit || unit));
    });
    rows.push(el("tr", {}, el("td", { class: "l" }, "table resonance"), el("td", {}, fixed(m.resonance_hz, 2)),
      el("td", {}, ""), el("td", {}, ""), el("td", { class: "l" }, "Hz")));
    rows.push(el("tr", {}, el("td", { class: "l" }, "fit error / mean coherence γ²"),
      el("td", {}, fixed(m.fit_error, 4) + " / " + fixed(m.coherence_mean, 3)), el("td", {}, ""),
      el("td", {}, ""), el("td", { class: "l" }, "–")));
    return el("table", { class: "params" }, el("thead", {}, el("tr", {}, el("th", { class: "l" }, "parameter"),
      el("th", {}, "value"), el("th", {}, "±1σ"), el("th", {}, "±1σ rel."), el("th", { class: "l" }, "unit"))),
      el("tbody", {}, rows));
  },

  gains(a) {
    const t = a.recommended, p = (pr, loop, k, d) => fixed(((pr || {})[loop] || {})[k], d);
    const line = (label, cls, g, pr) => el("tr", { class: cls }, el("td", { class: "l" }, label),
      el("td", {}, num(g && g.kpp, 5)), el("td", {}, num(g && g.kvp, 5)), el("td", {}, num(g && g.kvi, 5)),
      el("td", {}, pr ? p(pr, "position", "bw_hz", 2) : ""), el("td", {}, pr ? p(pr, "velocity", "bw_hz", 1) : ""),
      el("td", {}, pr ? p(pr, "velocity", "gm_db", 1) : ""), el("td", {}, pr ? p(pr, "velocity", "pm_deg", 1) : ""),
      el("td", {}, pr ? p(pr, "position", "gm_db", 1) : ""), el("td", {}, pr ? p(pr, "position", "pm_deg", 1) : ""),
      el("td", {}, pr ? p(pr, "position", "peak_db", 2) : ""));
    const rows = [line("current (" + (a.current_source || "–") + ")", "current", a.current, null)];
    if (t) { rows.push(line("before", "", t.before, t.predicted_before));
             rows.push(line("recommended", "after", t.after, t.predicted)); }
    return el("table", { class: "gains" }, el("thead", {}, el("tr", {}, ...["gains", "Kpp [1/s]",
      "Kvp [A·s/rad]", "Kvi [A/rad]", "BW pos [Hz]", "BW vel [Hz]", "GM vel [dB]", "PM vel [°]",
      "GM pos [dB]", "PM pos [°]", "peak pos [dB]"].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
      el("tbody", {}, rows));
  },

  // tracking x/x_ref before and after, on the circle test it was predicted for (linear model)
  tracking(a) {
    const t = a.recommended;
    const tr = t ? [(t.predicted_before || {}).tracking, (t.predicted || {}).tracking] : [];
    if (!tr.some(Boolean)) return el("div", {});
    const test = tr.find((x) => x && x.radius_mm) || {};
    const line = (label, cls, x) => el("tr", { class: cls }, el("td", { class: "l" }, label),
      el("td", {}, fixed((x || {}).peak_db, 2)), el("td", {}, fixed((x || {}).bw_hz, 2)),
      el("td", {}, fixed((x || {}).circle_radial_um, 1)), el("td", {}, fixed((x || {}).following_um, 0)));
    return el("div", {},
      el("div", { class: "muted" }, "tracking on the circle test R " + fixed(test.radius_mm, 0) + " mm at " +
        fixed(test.feed_mm_min, 0) + " mm/min (linear model)"),
      el("table", { class: "tracking" }, el("thead", {}, el("tr", {}, ...["tracking", "peak T [dB]", "BW T [Hz]",
        "radial [µm]", "following [µm]"].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
        el("tbody", {}, [line("before", "", tr[0]), line("recommended", "after", tr[1])])));
  },

  axis(a) {
    const t = a.recommended, m = a.model;
    const box = el("div", { class: "axis", id: "axis-" + a.axis },
      el("h3", {}, "Axis " + a.axis + " (" + (a.kind || "?") + ")"));
    for (const n of a.notes) box.append(el("p", { class: "note" }, n));
    const cols = el("div", { class: "cols" });
    if (m) {
      const left = el("div", {}, el("div", { class: "muted" }, "model #" + m.model_id + " of " + when(m.created_at) +
        ", solver " + m.solver + ", table mass " + (m.mt_source || "n/a")), this.params(m));
      for (const w of m.warnings) left.append(el("div", { class: "warn" }, w));
      if (m.drift && m.drift.message) left.append(el("div", { class: m.drift.flag ? "warn" : "note" },
        (m.drift.flag ? "drift: " : "change: ") + m.drift.message));
      cols.append(left);
    }
    const right = el("div", {}, this.gains(a), this.tracking(a));
    if (t) {
      right.append(el("div", {}, "binding constraints: ", el("b", { class: "binding" }, (t.binding || []).join(", ") || "none"),
        "; method " + (t.method || "–") + (t.verified === false ? "; python-control disagrees!" : "")));
      for (const x of t.infeasible || []) right.append(el("div", { class: "bad infeasible" },
        "infeasible " + (x.constraint || "") + " (limit " + x.limit + "): " + (x.reason || JSON.stringify(x))));
    }
    cols.append(right);
    box.append(cols);
    const figs = el("div", { class: "cols" });
    for (const f of a.figures) figs.append(el("figure", { class: "half" },
      el("img", { src: f.url, alt: f.title, "data-figure": f.name, loading: "eager" }),
      el("figcaption", {}, f.title, " ", el("a", { href: f.url, download: f.name }, "PNG"))));
    box.append(figs);
    return box;
  },

  circle() {
    const c = this.doc.circle || [];
    const box = el("div", { class: "axis", id: "circle" }, el("h3", {}, "Virtual circular test, before vs after"));
    if (!c.length) { box.append(el("p", { class: "note" }, "no recommendation with a circular test yet")); return box; }
    box.append(el("table", {}, el("thead", {}, el("tr", {}, ...["plane", "R [mm]", "f [Hz]", "max |e| before [µm]",
      "max |e| after [µm]", "mean e before [µm]", "mean e after [µm]"].map((h) => el("th", {}, h)))),
      el("tbody", {}, c.map((x) => el("tr", {}, el("td", {}, x.plane), el("td", {}, num(x.radius_mm, 3)),
        el("td", {}, num(x.freq_hz, 3)), el("td", {}, fixed(x.before.radial_error_um_max_abs)),
        el("td", {}, fixed(x.after.radial_error_um_max_abs)), el("td", {}, fixed(x.before.radial_error_um_mean)),
        el("td", {}, fixed(x.after.radial_error_um_mean)))))));
    const figs = el("div", { class: "cols" });
    for (const x of c) figs.append(el("figure", { class: "half" }, el("img", { src: x.figure.url,
      alt: "circle " + x.plane, "data-figure": x.figure.name, loading: "eager" }), el("figcaption", {}, "Circle test " + x.plane)));
    box.append(figs);
    return box;
  },
};
