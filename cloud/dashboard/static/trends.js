// Trends view: per axis over time the identified parameters with ±1σ bands, the settings, the
// predicted margins and the measured verification error, with "applied" marked on each plot
// (from GET /api/machines/<id>/trends). Drawn with uPlot, time in UTC.
"use strict";
const Trends = {
  id: "trends", root: null, doc: null, loaded: false,
  init(root) { this.root = root; },
  shown() { if (!this.loaded) this.refresh(); },

  async refresh() {
    if (!this.root || this.root.hidden && !this.loaded) return;
    try { this.doc = await api(base + "/trends"); } catch (e) { this.root.replaceChildren(el("p", { class: "bad" }, e.message)); return; }
    this.loaded = true;
    this.render();
  },

  render() {
    const out = [el("h2", {}, "Trends per axis"),
      el("p", { class: "muted" }, "identified parameters relative to the first model (±1σ dashed), settings and predicted margins per recommendation, " +
        "the agent's measured verification error; vertical lines: applied. Time in UTC.")];
    const grids = [];
    for (const [axis, pts] of Object.entries(this.doc.axes)) {
      const box = el("div", { class: "cols", "data-axis": axis });
      out.push(el("h3", {}, "Axis " + axis), box);
      grids.push([axis, pts, box]);
    }
    this.root.replaceChildren(...out);
    for (const [axis, pts, box] of grids) this.axis(axis, pts, box);
    window.__machdr.trends = Object.fromEntries(Object.entries(this.doc.axes).map(([a, p]) => [a, p.length]));
  },

  chart(box, name, title, yLabel, series, opts) {
    const cell = el("div", { class: "plot", "data-plot": name }); box.append(cell);
    const fg = cssVar("--fg", "#1b1b1b"), grid = cssVar("--line", "#d5d9e0");
    const axis = { stroke: fg, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid } };
    const xs = Array.from(new Set(series.flatMap((s) => s.x))).sort((a, b) => a - b);
    if (!xs.length) { cell.append(el("p", { class: "note" }, title + ": no data")); return; }
    const idx = new Map(xs.map((x, i) => [x, i]));
    const data = [xs].concat(series.map((s) => { const y = new Array(xs.length).fill(null); s.x.forEach((x, i) => { y[idx.get(x)] = s.y[i]; }); return y; }));
    const applied = this.applied || [];
    const span = xs[xs.length - 1] - xs[0], pad = Math.max(60, 0.05 * span);
    const u = new uPlot({ title, width: Plot.width(cell), height: 190,
      // points seconds apart (one session) still get a readable span; labels short, few
      scales: { x: { time: true, range: [xs[0] - pad, xs[xs.length - 1] + pad] },
                y: (opts || {}).log ? { distr: 3, log: 10 } : {} },
      axes: [Object.assign({ space: 120, values: (u, v) => v.map((t) => t === null ? "" :
               new Date(t * 1000).toISOString().slice(span < 86400 ? 11 : 5, span < 86400 ? 19 : 16).replace("T", " ")) }, axis),
             Object.assign({ label: yLabel, size: 60 }, axis)],
      series: [{ label: "UTC", value: (u, v) => v === null ? "–" : when(v) }].concat(series.map((s) => ({
        label: s.label, stroke: s.color, dash: s.dash, width: s.width || 1.6, spanGaps: true,
        points: { show: true, size: 5 }, value: (u, v) => v === null ? "–" : num(v, 4) }))),
      hooks: { draw: [(u) => { const g = u.ctx; g.save(); g.strokeStyle = "#2ca02c"; g.setLineDash([2, 3]); g.fillStyle = "#2ca02c";
        g.font = "10px system-ui, sans-serif";
        for (const a of applied) { const px = u.valToPos(a.at, "x", true);
          if (px < u.bbox.left || px > u.bbox.left + u.bbox.width) continue;
          g.beginPath(); g.moveTo(px, u.bbox.top); g.lineTo(px, u.bbox.top + u.bbox.height); g.stroke();
          g.fillText("applied seq " + a.seq, px + 2, u.bbox.top + 10); }
        g.restore(); window.__machdr.plots = (window.__machdr.plots || 0) + 1; }] } }, data, cell);
    Plot.track(u, cell);
    // the ±1σ lines are drawn but not listed (the legend names each quantity once)
    const rows = u.root.querySelectorAll(".u-legend .u-series");
    series.forEach((sr, i) => { if (sr.band && rows[i + 1]) rows[i + 1].style.display = "none"; });
  },

  axis(axis, pts, box) {
    const COL = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#17becf", "#7f7f7f"];
    this.applied = pts.filter((p) => p.kind === "applied");
    const models = pts.filter((p) => p.kind === "model"), recs = pts.filter((p) => p.kind === "recommendation");
    const ver = pts.filter((p) => p.kind === "verification");
    // identified parameters relative to the first model, so one scale fits all; ±1σ as bands
    // parameters the fit determines (a value indistinguishable from 0 has no relative change)
    const names = models.length ? Object.keys(models[0].values).filter((k) => {
      const v = models[0].values[k], se = models[0].stderr[k];
      return !["fit_error", "coherence_mean", "resonance_hz"].includes(k) && v && (se === null || se === undefined || Math.abs(se / v) < 0.5);
    }) : [];
    const par = [];
    names.slice(0, 4).forEach((k, i) => {
      const v0 = models[0].values[k], x = models.map((p) => p.at), rel = (v) => 100 * (v / v0 - 1);
      par.push({ label: k + " [%]", x, y: models.map((p) => rel(p.values[k])), color: COL[i] });
      const se = models.map((p) => p.stderr[k]);
      if (se.some((s) => s !== null && s !== undefined)) {
        par.push({ label: k + " +1σ", x, y: models.map((p, j) => rel(p.values[k] + (se[j] || 0))), color: COL[i], dash: [3, 3], width: 1, band: true });
        par.push({ label: k + " −1σ", x, y: models.map((p, j) => rel(p.values[k] - (se[j] || 0))), color: COL[i], dash: [3, 3], width: 1, band: true });
      }
    });
    this.chart(box, "params", axis + ": identified parameters vs the first model", "change [%]", par);
    const settings = recs.length ? Object.keys(recs[0].values).filter((k) => ["kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff"].includes(k)) : [];
    this.chart(box, "settings", axis + ": recommended settings (log scale)", "value", settings.map((k, i) => ({
      label: k, x: recs.map((p) => p.at), y: recs.map((p) => p.values[k] > 0 ? p.values[k] : null), color: COL[i] })), { log: true });
    const margins = ["vel_gm_db", "pos_gm_db", "vel_pm_deg", "pos_pm_deg"];
    this.chart(box, "margins", axis + ": predicted margins", "dB / °", margins.map((k, i) => ({
      label: k, x: recs.map((p) => p.at), y: recs.map((p) => p.values[k] === undefined ? null : p.values[k]), color: COL[i] })));
    this.chart(box, "verification", axis + ": measured verification error", "max |Δ| [dB]", [{
      label: "measured vs predicted", x: ver.map((p) => p.at), y: ver.map((p) => p.values.max_error_db), color: "#d62728" }]);
  },
};
