// Interactive plots drawn in the browser from the API's JSON with uPlot (vendored in
// static/vendor/, MIT licence): Bode plots on a log frequency axis with zoom (drag) and hover
// values, markers (−3 dB, bandwidths, crossovers) drawn by a hook; the circle test as a polar
// plot drawn by hand on a canvas, its radial error magnified. window.__machdr.plots counts draws.
"use strict";
const PALETTE = { measured: "#1f77b4", model: "#ff7f0e", before: "#7f7f7f", after: "#2ca02c",
                  coherence: "#9467bd", verify: "#d62728" };

function cssVar(name, fallback) {
  const v = getComputedStyle(document.documentElement).getPropertyValue(name).trim();
  return v || fallback;
}

// curves [{label, x, y, color, dash}] on different grids -> uPlot's aligned data (nulls between)
function aligned(curves) {
  const xs = Array.from(new Set(curves.flatMap((c) => c.x))).sort((a, b) => a - b);
  const at = new Map(xs.map((x, i) => [x, i]));
  const data = [xs];
  for (const c of curves) {
    const y = new Array(xs.length).fill(null);
    // every curve at every frequency of the plot (linear in log f between its own points, as it is
    // drawn), so hovering reads the measurement and the model at the same frequency
    if (c.x.length > 1) {
      let k = 0;
      xs.forEach((x, i) => {
        if (x < c.x[0] || x > c.x[c.x.length - 1]) return;
        while (k < c.x.length - 2 && c.x[k + 1] < x) k++;
        const x0 = Math.log(c.x[k]), x1 = Math.log(c.x[k + 1]), w = x1 > x0 ? (Math.log(x) - x0) / (x1 - x0) : 0;
        y[i] = c.y[k] + w * (c.y[k + 1] - c.y[k]);
      });
    } else c.x.forEach((x, i) => { y[at.get(x)] = c.y[i]; });
    data.push(y);
  }
  return data;
}

const Plot = {
  made: [], all: [], polars: [],
  // two plots a row on a wide screen, one on a phone (never wider than the page)
  width(box) {
    const w = (box.parentElement && box.parentElement.clientWidth) || box.clientWidth || 600;
    return Math.floor(Math.max(260, w > 900 ? Math.min(640, (w - 24) / 2) : Math.min(640, w - 4)));
  },

  // one uPlot chart: log-frequency x, curves, markers {x: [[hz, label]], y: [[value, label]]}
  freq(box, title, yLabel, curves, markers, opts) {
    opts = opts || {};
    const fg = cssVar("--fg", "#1b1b1b"), grid = cssVar("--line", "#d5d9e0");
    const axis = { stroke: fg, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid } };
    const m = markers || {};
    const u = new uPlot({
      title, width: this.width(box), height: opts.height || 220,
      scales: Object.assign({ x: { distr: 3, log: 10, time: false }, y: opts.range ? { range: opts.range } : {} },
                            opts.y2 ? { y2: { range: opts.y2.range } } : {}),
      axes: [Object.assign({ label: "frequency [Hz]" }, axis), Object.assign({ label: yLabel, size: 56 }, axis)]
        .concat(opts.y2 ? [Object.assign({ label: opts.y2.label, scale: "y2", side: 1, size: 40 }, axis, { grid: { show: false } })] : []),
      series: [{ label: "f [Hz]", value: (u, v) => v === null ? "–" : num(v, 4) }].concat(curves.map((c) => ({
        label: c.label, stroke: c.color, width: c.width || 1.6, dash: c.dash, spanGaps: true, scale: c.scale || "y",
        points: { show: false }, value: (u, v) => v === null ? "–" : num(v, 4) }))),
      cursor: { drag: { x: true, y: false } },
      hooks: { draw: [(u) => {
        const g = u.ctx; g.save(); g.lineWidth = 1; g.setLineDash([4, 3]); g.font = "11px system-ui, sans-serif";
        let k = 0;
        for (const [x, label, color] of m.x || []) {
          if (!(x > 0)) continue;
          k += 1;
          const px = u.valToPos(x, "x", true);
          if (px < u.bbox.left || px > u.bbox.left + u.bbox.width) continue;
          g.strokeStyle = color || fg; g.fillStyle = color || fg;
          g.beginPath(); g.moveTo(px, u.bbox.top); g.lineTo(px, u.bbox.top + u.bbox.height); g.stroke();
          g.fillText(label, px + 3, u.bbox.top + 12 * k);   // staggered: labels never overlap
        }
        for (const [y, label, color] of m.y || []) {
          const py = u.valToPos(y, "y", true);
          if (py < u.bbox.top || py > u.bbox.top + u.bbox.height) continue;
          g.strokeStyle = color || fg; g.fillStyle = color || fg;
          g.beginPath(); g.moveTo(u.bbox.left, py); g.lineTo(u.bbox.left + u.bbox.width, py); g.stroke();
          g.fillText(label, u.bbox.left + 4, py - 3);
        }
        g.restore();
        window.__machdr.plots = (window.__machdr.plots || 0) + 1;
      }] },
    }, aligned(curves), box);
    this.made.push(u);
    this.track(u, box);
    return u;
  },

  // the circle test in polar form: commanded circle, before and after with e magnified
  // every chart follows the page's width (a window resized, a phone turned)
  track(u, box) { this.all.push([u, box]); },
  resize() {
    this.all = this.all.filter(([u]) => u.root.isConnected);
    for (const [u, box] of this.all) { const w = this.width(box); if (w !== u.width) u.setSize({ width: w, height: u.height }); }
    this.polars = this.polars.filter(([box]) => box.isConnected);
    for (const [box, c] of this.polars) this.polar(box, c, true);
  },

  polar(box, c, again) {
    if (!again) this.polars.push([box, c]);
    const W = Math.min(this.width(box), 420), H = W;
    const cv = el("canvas", { width: W, height: H, class: "polar", "data-plane": c.plane,
                              role: "img", "aria-label": "circle test " + c.plane + ", before and after" });
    box.replaceChildren(cv);
    const g = cv.getContext("2d"), fg = cssVar("--fg", "#1b1b1b"), grid = cssVar("--line", "#d5d9e0");
    const R = c.radius_mm * 1000, worst = Math.max(c.before.max_abs_um, c.after.max_abs_um, 1e-9);
    const mag = niceDown(0.3 * R / worst), cx = W / 2, cy = H / 2, scale = 0.42 * W / (R + mag * worst);
    g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
    const ring = (e, dash, label) => { g.setLineDash(dash); g.strokeStyle = grid; g.beginPath();
      g.arc(cx, cy, (R + mag * e) * scale, 0, 2 * Math.PI); g.stroke();
      if (label) { g.fillStyle = fg; g.fillText(label, cx + 3, cy - (R + mag * e) * scale - 3); } };
    const step = niceDown(worst / 2) || 1;
    ring(0, [], "R = " + c.radius_mm + " mm");
    ring(step, [3, 3], "+" + num(step, 3) + " µm"); ring(-step, [3, 3], "−" + num(step, 3) + " µm");
    g.setLineDash([]);
    for (const [key, color] of [["before", PALETTE.before], ["after", PALETTE.after]]) {
      const p = c[key]; g.strokeStyle = color; g.lineWidth = 2; g.beginPath();
      p.angle_deg.forEach((a, i) => { const r = (R + mag * p.error_um[i]) * scale, t = a * Math.PI / 180;
        const x = cx + r * Math.cos(t), y = cy - r * Math.sin(t); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
      g.closePath(); g.stroke();
    }
    g.fillStyle = fg;
    g.fillText(c.plane + ": error magnified ×" + num(mag, 3), 6, 14);
    g.fillStyle = PALETTE.before; g.fillText("before: max |e| " + fixed(c.before.max_abs_um, 1) + " µm, roundness " + fixed(c.before.roundness_um, 1) + " µm", 6, H - 22);
    g.fillStyle = PALETTE.after; g.fillText("after: max |e| " + fixed(c.after.max_abs_um, 1) + " µm, roundness " + fixed(c.after.roundness_um, 1) + " µm", 6, H - 8);
    window.__machdr.plots = (window.__machdr.plots || 0) + 1;
    return cv;
  },

  clear() { for (const u of this.made) u.destroy(); this.made = []; },
};

function niceDown(x) {
  if (!(x > 0)) return 1;
  const e = Math.pow(10, Math.floor(Math.log10(x))), m = x / e;
  return (m >= 5 ? 5 : m >= 2 ? 2 : 1) * e;
}

window.addEventListener("resize", debounce(() => Plot.resize(), 150));
