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

// a closed-loop peak of 0 dB (to rounding) is no peak: the response never rises above DC
function peak(pr, loop) {
  const v = ((pr || {})[loop] || {}).peak_db;
  return v === null || v === undefined ? "–" : v < 0.005 ? "none" : fixed(v, 2);
}

// a constraint's short name for the summary table (the verdicts say it in full)
function shortConstraint(c) {
  const m = { vel_peak_db: "velocity peak", vel_gm_db: "velocity GM", vel_pm_deg: "velocity PM",
              pos_peak_db: "position peak", pos_gm_db: "position GM", pos_pm_deg: "position PM",
              bw_ratio: "bandwidth ratio", tracking_peak_db: "tracking peak" };
  const b = /^(kpp|kvp|kvi)_(min|max)$/.exec(c);
  return m[c] || (b ? { kpp: "Kpp", kvp: "Kvp", kvi: "Kvi" }[b[1]] + " at " + (b[2] === "min" ? "lower" : "upper") + " bound" : c);
}

// a change in % with its sign, from the rounded number: 0.0 is "0.0" whichever side of zero it was
function signed(v, d = 1) {
  const t = fixed(v, d);
  return (Number(t) > 0 ? "+" : "") + t;
}

// the design's worst case over the plants it was made to hold on, beside the nominal prediction
function worstTable(w) {
  if (!w) return null;
  const val = (r, v) => r.constraint.endsWith("peak_db") && v !== null && v !== undefined && v < 0.005 ? "none" : fixed(v, 2);
  return el("div", { class: "worst" },
    el("div", { class: "muted" }, "worst case over " + w.cases + " cases: " + (w.labels.join(", ") || "–")),
    w.price && w.price.nominal_bw_hz ? el("div", { class: "muted price" }, "price of robustness: " +
      fixed(w.price.nominal_bw_hz, 3) + " Hz alone on the nominal plant → " + fixed(w.price.robust_bw_hz, 3) +
      " Hz on every case (−" + fixed(w.price.price_pct, 1) + " %); the group runs at " + fixed(w.price.group_bw_hz, 3) + " Hz") : null,
    w.unstable.map((lp) => el("div", { class: "bad", role: "alert" }, "✖ the " + lp + " loop is unstable in one of the cases")),
    el("div", { class: "scroll" }, el("table", { class: "worst" }, el("thead", {}, el("tr", {},
      ...["metric", "limit", "nominal", "worst", "case", ""].map((h, i) => el("th", { class: i && i < 4 ? "" : "l" }, h)))),
      el("tbody", {}, w.rows.map((r) => el("tr", { class: r.ok === false ? "fails" : "", "data-constraint": r.constraint },
        el("td", { class: "l" }, r.words), el("td", {}, r.limit === null || r.limit === undefined ? "–" : (r.sense === ">=" ? "≥ " : "≤ ") + num(r.limit, 3) + " " + r.unit),
        el("td", {}, val(r, r.nominal)), el("td", { class: "worst-value" }, val(r, r.worst)),
        el("td", { class: "l case" }, r.case || "–"),
        el("td", { class: "l" }, r.ok === false ? "✖ broken in a case" : r.ok ? "✔ holds" : "")))))));
}

// the run-to-run spread over repeated capture sets, flagged where the targets are missed
function spreadTable(sp) {
  if (!sp) return null;
  const pct = (v) => v === null || v === undefined ? "–" : fixed(100 * v, 3) + " %";
  return el("div", { class: "spread" },
    el("div", { class: "muted" }, "run-to-run spread over " + sp.sets + " capture sets at one position" +
      (sp.coherence_min === null || sp.coherence_min === undefined ? "" : "; coherence γ² min " + fixed(sp.coherence_min, 3) + ", mean " + fixed(sp.coherence_mean, 3))),
    sp.warnings.map((w) => el("div", { class: "warn spread-warning", role: "alert" }, "⚠ " + w)),
    el("div", { class: "scroll" }, el("table", { class: "spread" }, el("thead", {}, el("tr", {},
      ...["quantity", "n", "mean", "std", "std rel.", "range rel.", "target"].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
      el("tbody", {}, sp.rows.map((q) => el("tr", { class: q.exceeded ? "fails" : "", "data-quantity": q.quantity },
        el("td", { class: "l" }, q.words), el("td", {}, String(q.n)), el("td", {}, num(q.mean, 6)), el("td", {}, num(q.std, 3)),
        el("td", {}, pct(q.rel_std)), el("td", {}, pct(q.rel_range)),
        el("td", {}, q.target === null || q.target === undefined ? "" : (q.exceeded ? "⚠ > " : "✔ ≤ ") + fixed(100 * q.target, 1) + " %")))))));
}

// the settings a scheduled design writes at each support point along the travel
function scheduleTable(sc) {
  if (!sc) return null;
  const cell = (p, k) => num(p.settings[k], 5) + (p.vs_after_pct[k] === null || p.vs_after_pct[k] === undefined ? "" :
    " (" + signed(p.vs_after_pct[k]) + " %)");
  return el("div", { class: "schedule" },
    el("div", { class: "muted" }, "scheduled along the travel: " + sc.points.length +
      " support points, interpolated linearly between them (change from the one set in brackets)"),
    el("div", { class: "scroll" }, el("table", { class: "schedule" }, el("thead", {}, el("tr", {},
      ...["position", ...sc.settings.map((k) => sc.words[k] + (sc.units[k] ? " [" + sc.units[k] + "]" : "")),
          "bandwidth", "worst pos. GM", ""].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
      el("tbody", {}, sc.points.map((p) => el("tr", { class: p.missed.length ? "fails" : "", "data-position": p.position_mm },
        el("td", { class: "l" }, fixed(p.position_mm, 1) + " mm"), ...sc.settings.map((k) => el("td", {}, cell(p, k))),
        el("td", {}, fixed(p.bw_hz, 3) + " Hz"), el("td", {}, fixed(p.worst_pos_gm_db, 2) + " dB"),
        el("td", { class: "l" }, p.missed.length ? "✖ misses " + p.missed.join(", ") : "✔ holds")))))));
}

function statusIcon(s) {
  return { applied: "✔", pending: "…", refused: "✖", rolled_back: "↩", published: "•", no_change: "=" }[s] || "•";
}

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
    const out = [el("h2", {}, "Verdict per axis"), this.verdicts(), el("h2", {}, "Recommendation")];
    if (!r) out.push(el("p", { class: "note" }, "No recommendation yet: capture every axis first."));
    else out.push(el("p", {}, el("code", { id: "rec-id" }, r.rec_id), " ",
      el("span", { class: "badge " + r.status, id: "rec-status" }, r.status), " — ",
      (d.groups || []).map((g) => "group " + g.axes.join("+") + ": common position bandwidth " +
                             num(g.bw_hz, 4, "Hz") + " (set by " + g.limited_by + ")").join("; "),
      el("div", { class: "muted" }, "created " + when(r.created_at) + "; reason: " + (r.reason || "–"))));
    out.push(this.pendingPanel());
    out.push(this.confirmBox = el("div", { id: "confirm", hidden: true }));
    out.push(this.afterBox = el("div", { id: "after-apply", role: "status", "aria-live": "polite" }));
    if (this.applied) this.showVerification(this.applied.r, this.applied.ver);   // kept across refreshes
    out.push(el("h2", {}, "Axes"));
    out.push(this.summary());
    for (const a of d.axes) out.push(this.axis(a));
    out.push(this.circle());
    Plot.clear();
    this.root.replaceChildren(...out);
    window.__machdr.tuning = { axes: d.axes.map((a) => ({ axis: a.axis, recommended: a.recommended && a.recommended.after,
                                                          figures: a.figures.length })) };
  },

  verdicts() {
    const icon = { ok: "✔", warn: "⚠", bad: "✖", note: "ℹ" };
    return el("ul", { id: "verdicts", class: "verdicts" }, (this.doc.verdicts || []).map((v) =>
      el("li", { class: "verdict " + v.level, "data-axis": v.axis, "data-state": v.state },
        el("span", { class: "icon", "aria-hidden": "true" }, icon[v.level] || "•"), " ",
        el("b", {}, v.axis + ": "), v.text)));
  },

  // every recommendation with its seq, time and place; only an approvable one has a button
  pendingPanel() {
    const recs = this.doc.recommendations || [];
    const p = el("div", { class: "panel", id: "pending" }, el("b", {}, "Recommendations (newest first)"));
    if (!recs.length) { p.append(el("p", { class: "note" }, "none yet")); return p; }
    const rows = recs.map((r) => el("tr", { "data-rec": r.rec_id, "data-state": r.state, "data-status": r.status,
        class: r.approvable ? "approvable" : "" },
      el("td", {}, "seq " + r.seq), el("td", { class: "l" }, r.created_utc),
      el("td", { class: "l" }, el("code", {}, r.rec_id.slice(0, 12))),
      el("td", { class: "l" }, el("span", { class: "badge " + r.status }, statusIcon(r.status) + " " + r.status), " ",
        el("span", { class: "badge " + r.state }, r.state), r.pending_on_agent ? el("span", { class: "badge pending" }, "pending on the agent") : null),
      el("td", { class: "l" }, r.approvable
        ? el("button", { class: "approve", "data-rec": r.rec_id, onclick: () => this.review(r) }, "Review and approve…")
        : el("span", { class: "muted not-approvable" }, "not approvable: " + r.not_approvable))));
    p.append(el("div", { class: "scroll" }, el("table", { id: "recs" }, el("thead", {}, el("tr", {},
      ...["seq", "created (UTC)", "id", "state", "action"].map((h) => el("th", { class: "l" }, h)))), el("tbody", {}, rows))),
      el("div", { class: "muted" }, "the agent checks a recommendation again before it writes anything"));
    return p;
  },

  // the confirmation: what approving would change, the predictions against their limits, checks
  review(r) {
    const box = this.confirmBox;
    const pct = (c) => c.setting === "filters" ? (c.large ? "changed" : "same")
      : c.change_pct === null ? (c.before === c.after ? "0 %" : "new") : signed(c.change_pct) + " %";
    const axes = r.axes.map((a) => el("div", { class: "confirm-axis", "data-axis": a.axis },
      el("h4", {}, "Axis " + a.axis + (a.stale ? " — STALE" : "")),
      el("div", { class: "scroll" }, el("table", { class: "changes" }, el("thead", {}, el("tr", {},
        ...["setting", "before", "after", "change", "unit"].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
        el("tbody", {}, a.changes.map((c) => el("tr", { class: c.large ? "large" : "", "data-setting": c.setting },
          el("td", { class: "l" }, c.words), el("td", {}, num(c.before, 5)), el("td", {}, num(c.after, 5)),
          el("td", { class: "pct" }, (c.large ? "⚠ " : "") + pct(c)), el("td", { class: "l" }, c.unit || "–")))))),
      el("div", { class: "scroll" }, el("table", { class: "margins" }, el("thead", {}, el("tr", {},
        ...["predicted", "limit", "before", "after", ""].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
        el("tbody", {}, a.margins.map((m) => el("tr", { class: m.ok === false ? "fails" : "", "data-constraint": m.constraint },
          el("td", { class: "l" }, m.words), el("td", {}, (m.sense === ">=" ? "≥ " : "≤ ") + num(m.limit, 3) + " " + m.unit),
          el("td", {}, fixed(m.before, 2)), el("td", {}, fixed(m.after, 2)),
          el("td", { class: "l" }, m.ok === false ? "✖ violated" : m.infeasible ? "⚠ relaxed" : "✔ holds")))))),
      worstTable(a.worst), spreadTable(a.spread), scheduleTable(a.schedule),
      a.binding.length ? el("div", {}, "binding: " + a.binding.map((b) => b.words).join("; ")) : null,
      a.infeasible.map((x) => el("div", { class: "bad infeasible", role: "alert" }, "✖ infeasible: " + x.words +
        (x.needed !== null && x.needed !== undefined ? " — the design needs " + num(x.needed, 3) : "") + (x.reason ? "; " + x.reason : "")))));
    const ag = r.agent;
    const large = r.axes.reduce((n, a) => n + a.changes.filter((c) => c.large).length, 0);
    box.replaceChildren(el("div", { class: "panel confirm", role: "dialog", "aria-modal": "false", "aria-labelledby": "confirm-title" },
      el("h3", { id: "confirm-title" }, "Approve seq " + r.seq + " (" + r.rec_id.slice(0, 12) + "), created " + r.created_utc + "?"),
      large ? el("p", { class: "warn" }, "⚠ " + large + " setting(s) change by " + 50 + " % or more: look twice") : null,
      axes,
      el("h4", {}, "The agent's checks"),
      el("p", {}, ag.passed ? "✔ passed when the agent received it; it runs them again before writing:" :
        "the agent runs these before writing:"),
      el("ul", {}, ag.checks.map((c) => el("li", {}, c))),
      ag.refused.length ? ag.refused.map((x) => el("div", { class: "bad" }, "✖ refused: " + x)) : null,
      el("div", { class: "muted" }, "agent log: " + (ag.log.map((l) => l.utc + " " + l.action + (l.reason ? " (" + l.reason + ")" : "")).join("; ") || "–")),
      el("div", { class: "actions" },
        el("button", { class: "confirm", "data-rec": r.rec_id, onclick: (e) => this.approve(r, e.target) }, "Apply seq " + r.seq + " to the machine"), " ",
        el("button", { class: "cancel secondary", onclick: () => { box.hidden = true; window.__machdr.confirming = null; } }, "Cancel"))));
    box.hidden = false;
    window.__machdr.confirming = r.rec_id;
    box.scrollIntoView({ block: "start" });
  },

  async approve(r, button) {
    button.disabled = true;
    message("approving seq " + r.seq + "…", true);
    try {
      const res = await act(base + "/approve", { rec_id: r.rec_id });
      message("applied seq " + r.seq + ": " + (res.agent.axes || []).join(", ") + " (" + res.request.who + ")", true);
      window.__machdr.lastAction = { ok: true, status: 200, body: res };
      this.applied = { r, ver: res.agent.verification };
      this.showVerification(r, res.agent.verification);
      this.confirmBox.hidden = true;
    } catch (e) {
      message("not applied — " + e.message, false);
      window.__machdr.lastAction = { ok: false, status: e.status, body: e.body };
    }
    button.disabled = false;
    this.refresh(); History.refresh();
  },

  // after apply: the agent's verification per axis (when its [daemon] verify is on)
  showVerification(r, ver) {
    const byAxis = {};
    for (const x of (ver && ver.axes) || []) byAxis[x.axis] = x;
    this.afterBox.replaceChildren(el("div", { class: "panel" }, el("b", {}, "Verification of seq " + r.seq + " per axis"),
      el("ul", {}, r.axes.map((a) => { const v = byAxis[a.axis];
        return el("li", { "data-axis": a.axis, class: v ? (v.ok ? "ok" : "bad") : "note" }, a.axis + ": " + (v ?
          (v.ok ? "✔ " : "✖ ") + (v.max_error_db !== null && v.max_error_db !== undefined ? "max " + fixed(v.max_error_db, 2) + " dB from the prediction" : v.reason || "") :
          "ℹ not verified by the agent (its [daemon] verify is off): capture the position loop to check")); }))));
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
        el("td", { class: "l", title: t ? (t.binding_words || []).join("; ") : "" },
           t ? (t.binding || []).map(shortConstraint).join(", ") || "none" : "–"));
    });
    return el("table", { id: "summary" }, el("thead", {}, el("tr", {}, el("th", { class: "l" }, "axis"),
      el("th", { class: "l" }, "kind"), el("th", { class: "l" }, "state"), el("th", {}, "Kpp [1/s]"),
      el("th", {}, "Kvp [A·s/rad]"), el("th", {}, "Kvi [A/rad]"), el("th", {}, "BW pos [Hz]"),
      el("th", { class: "l" }, "limited by"))), el("tbody", {}, rows));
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
      el("td", {}, pr ? peak(pr, "velocity") : ""), el("td", {}, pr ? peak(pr, "position") : ""));
    const rows = [line("current (" + (a.current_source || "–") + ")", "current", a.current, null)];
    if (t) { rows.push(line("before", "", t.before, t.predicted_before));
             rows.push(line("recommended", "after", t.after, t.predicted)); }
    return el("table", { class: "gains" }, el("thead", {}, el("tr", {}, ...["gains", "Kpp [1/s]",
      "Kvp [A·s/rad]", "Kvi [A/rad]", "BW pos [Hz]", "BW vel [Hz]", "GM vel [dB]", "PM vel [°]",
      "GM pos [dB]", "PM pos [°]", "peak vel [dB]", "peak pos [dB]"].map((h, i) => el("th", { class: i ? "" : "l" }, h)))),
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
    if (t && t.worst) right.append(worstTable(t.worst));
    if (t && t.spread) right.append(spreadTable(t.spread));
    if (t && t.schedule) right.append(scheduleTable(t.schedule));
    if (t) {
      right.append(el("div", {}, "limited by: ", el("b", { class: "binding", title: (t.binding || []).join(", ") },
        (t.binding_words || []).join("; ") || "no constraint binds"),
        "; method " + (t.method || "–") + (t.verified === false ? "; python-control disagrees!" : "")));
      for (const x of t.infeasible || []) right.append(el("div", { class: "bad infeasible" },
        "✖ could not meet " + (x.constraint || "") + " (limit " + x.limit + (x.needed !== null && x.needed !== undefined ? ", needs " + num(x.needed, 3) : "") +
        "): " + (x.reason || "") + " — the design relaxed it; the agent does not hold the peak it was told is infeasible"));
    }
    cols.append(right);
    box.append(cols);
    if (a.plots) {
      const plots = el("div", { class: "plots", "data-axis": a.axis, "data-src": a.plots });
      box.append(el("h4", {}, "Plots (drag to zoom, double-click to reset; hover for values)"), plots,
        el("div", { class: "muted" }, "as PNG: ", a.figures.flatMap((f) => [el("a", { href: f.url, download: f.name, "data-figure": f.name }, f.name), " "])));
      this.drawPlots(a, plots);
    }
    return box;
  },

  async drawPlots(a, box) {
    let d;
    try { d = await api(a.plots); } catch (e) { box.replaceChildren(el("p", { class: "bad" }, "plots: " + e.message)); return; }
    const cell = (name) => { const c = el("div", { class: "plot", "data-plot": name }); box.append(c); return c; };
    box.classList.add("cols");
    const g = (x) => "Kpp " + num(x.kpp, 4) + ", Kvp " + num(x.kvp, 4) + ", Kvi " + num(x.kvi, 4);
    for (const [loop, b] of Object.entries(d.bode || {})) {
      const ratio = loop === "velocity" ? "θ'/ω_cmd" : (a.kind === "rotary" ? "θ/θ_ref" : "x/x_ref");
      const t = a.axis + " " + loop + " loop " + ratio + ": measured vs model at the capture's gains (" + g(b.gains) + ")";
      Plot.freq(cell("bode-" + loop), t, "|H| [dB]", [
        { label: "measured", x: b.measured.freq_hz, y: b.measured.mag_db, color: PALETTE.measured },
        { label: "model", x: b.model.freq_hz, y: b.model.mag_db, color: PALETTE.model, dash: [6, 4], smooth: true },
        { label: "coherence γ²", x: b.measured.freq_hz, y: b.measured.coherence, color: PALETTE.coherence, width: 1, scale: "y2" }],
        { y: [[-3, "−3 dB"]] }, { y2: { label: "γ²", range: [0, 1] } });
      Plot.freq(cell("phase-" + loop), a.axis + " " + loop + " loop phase", "phase [°]", [
        { label: "measured", x: b.measured.freq_hz, y: b.measured.phase_deg, color: PALETTE.measured },
        { label: "model", x: b.model.freq_hz, y: b.model.phase_deg, color: PALETTE.model, dash: [6, 4], smooth: true }], {}, { height: 170 });
    }
    for (const [loop, ol] of Object.entries(d.open_loop || {})) {
      const mk = (k, col) => { const o = ol[k] || {}; return [[o.gain_crossover_hz, k + " PM " + fixed(o.pm_deg, 1) + "°", col],
                                                         [o.phase_crossover_hz, k + " GM " + fixed(o.gm_db, 1) + " dB", col]]; };
      const b = ol.before || {}, af = ol.after || {};
      Plot.freq(cell("open-" + loop), a.axis + " open " + loop + " loop: before GM " + fixed(b.gm_db, 1) + " dB / PM " + fixed(b.pm_deg, 1) +
        "°, after GM " + fixed(af.gm_db, 1) + " dB / PM " + fixed(af.pm_deg, 1) + "°", "|L| [dB]", [
        { label: "before", x: b.freq_hz, y: b.mag_db, color: PALETTE.before },
        { label: "after", x: af.freq_hz, y: af.mag_db, color: PALETTE.after }],
        { x: mk("before", PALETTE.before).concat(mk("after", PALETTE.after)), y: [[0, "0 dB"]] });
    }
    if (d.position) {
      const p = d.position, c = [
        { label: "model before", x: p.model_before.freq_hz, y: p.model_before.mag_db, color: PALETTE.before, dash: [6, 4], smooth: true },
        { label: "model after (predicted)", x: p.model_after.freq_hz, y: p.model_after.mag_db, color: PALETTE.after, dash: [6, 4], smooth: true }];
      if (p.measured_before) c.push({ label: "measured before", x: p.measured_before.freq_hz, y: p.measured_before.mag_db, color: PALETTE.before });
      if (p.measured_after) c.push({ label: "measured after (verification)", x: p.measured_after.freq_hz, y: p.measured_after.mag_db, color: PALETTE.verify });
      Plot.freq(cell("closed-position"), a.axis + " closed position loop before/after" + (p.measured_after ? "" : " (no verification capture yet)"),
        "|T| [dB]", c, { y: [[-3, "−3 dB"]], x: [[p.bw_hz.before, "BW before " + fixed(p.bw_hz.before, 2) + " Hz", PALETTE.before],
                                                   [p.bw_hz.after, "BW after " + fixed(p.bw_hz.after, 2) + " Hz", PALETTE.after]] });
    }
    box.dataset.drawn = String((Number(box.dataset.drawn) || 0) + 1);
    window.__machdr.plotAxes = (window.__machdr.plotAxes || 0) + 1;
  },

  circle() {
    const c = this.doc.circle || [];
    const box = el("div", { class: "axis", id: "circle" }, el("h3", {}, "Virtual circular test, before vs after"));
    if (!c.length) { box.append(el("p", { class: "note" }, "no recommendation with a circular test yet")); return box; }
    box.append(el("p", { class: "muted" }, "e = r − R: max |e| counts the whole circle shrinking (the mean e, a lag both axes share) " +
      "as well as its distortion; roundness (max r − min r, in the plots) is what matching the axes improves, so a better roundness can come with a larger max |e|."));
    box.append(el("div", { class: "scroll" }, el("table", {}, el("thead", {}, el("tr", {}, ...["plane", "R [mm]", "f [Hz]", "max |e| before [µm]",
      "max |e| after [µm]", "mean e before [µm]", "mean e after [µm]"].map((h) => el("th", {}, h)))),
      el("tbody", {}, c.map((x) => el("tr", {}, el("td", {}, x.plane), el("td", {}, num(x.radius_mm, 3)),
        el("td", {}, num(x.freq_hz, 3)), el("td", {}, fixed(x.before.radial_error_um_max_abs)),
        el("td", {}, fixed(x.after.radial_error_um_max_abs)), el("td", {}, fixed(x.before.radial_error_um_mean)),
        el("td", {}, fixed(x.after.radial_error_um_mean))))))));
    const figs = el("div", { class: "cols", id: "circle-plots" });
    figs.append(...c.map((x) => el("figure", { class: "half" }, el("div", { class: "plot", "data-plot": "circle-" + x.plane }),
      el("figcaption", {}, "Circle test " + x.plane + " (polar, radial error magnified) ",
        el("a", { href: x.figure.url, download: x.figure.name, "data-figure": x.figure.name }, "PNG")))));
    if (c.length) api(c[0].plot).then((d) => {
      for (const x of c) if (d[x.plane]) Plot.polar(figs.querySelector('[data-plot="circle-' + x.plane + '"]'), d[x.plane]);
    }).catch((e) => figs.append(el("p", { class: "bad" }, "circle plots: " + e.message)));
    box.append(figs);
    return box;
  },
};
