// Monitoring view: live following error and motor current per axis, a rolling plot drawn by hand
// on two canvases. Each axis keeps fixed-size ring buffers, so memory stays bounded however long
// the page is open; the plot redraws at most once per animation frame.
"use strict";
const WINDOW_S = 10, CAP = 4096;
const COLORS = ["#1f4e9c", "#d62728", "#1a9641", "#9467bd", "#e69500", "#17becf", "#8c564b"];

class Ring {
  constructor(n) { this.t = new Float64Array(n); this.fe = new Float32Array(n); this.cur = new Float32Array(n);
                   this.n = n; this.head = 0; this.size = 0; }
  push(t, fe, cur) { this.t[this.head] = t; this.fe[this.head] = fe; this.cur[this.head] = cur;
                     this.head = (this.head + 1) % this.n; this.size = Math.min(this.size + 1, this.n); }
  *items() { for (let i = 0; i < this.size; i++) { const k = (this.head - this.size + i + this.n) % this.n;
                                                  yield [this.t[k], this.fe[k], this.cur[k]]; } }
}

const Monitoring = {
  id: "monitoring", root: null, rings: {}, state: {}, latest: 0, dirty: false, stamps: [],
  init(root) {
    this.root = root;
    this.fe = el("canvas", { id: "plot-fe", width: 1100, height: 260 });
    this.cur = el("canvas", { id: "plot-cur", width: 1100, height: 260 });
    this.legend = el("div", { class: "legend", id: "legend" });
    this.rate = el("span", { id: "rate", class: "muted" }, "waiting for the monitoring stream…");
    root.append(el("h2", {}, "Live monitoring"), el("div", {}, this.rate), this.legend,
      el("div", { class: "muted" }, "following error [µm], last " + WINDOW_S + " s"), this.fe,
      el("div", { class: "muted" }, "motor current [A], last " + WINDOW_S + " s"), this.cur,
      this.captureForm());
    setInterval(() => this.tick(), 1000);
  },
  shown() { this.dirty = true; this.frame(); },

  captureForm() {
    const axis = el("select", { id: "cap-axis" });
    const loop = el("select", { id: "cap-loop" }, ["both", "velocity", "position"].map((x) => el("option", { value: x }, x)));
    const dur = el("input", { id: "cap-duration", type: "number", min: "0.5", max: "120", step: "0.5", size: 5,
                              placeholder: "auto" });
    const go = el("button", { id: "cap-go", onclick: async () => {
      go.disabled = true; message("capturing " + axis.value + "… (the machine is excited)", true);
      const body = { axis: axis.value, loop: loop.value };
      if (dur.value) body.duration_s = Number(dur.value);
      try { const r = await act(base + "/capture", body);
            message("captured " + r.agent.capture_id + " (" + r.agent.upload + ")", true); }
      catch (e) { message("no capture — " + e.message, false); }
      go.disabled = false; History.refresh();
    } }, "Request capture");
    this.axisSelect = axis;
    return el("div", { class: "panel" }, el("b", {}, "Capture (needs the token): "),
      el("label", {}, "axis ", axis), el("label", {}, "loop ", loop), el("label", {}, "duration [s] ", dur), go);
  },

  block(b) {
    window.__machdr.monitorBlocks += 1;
    const ring = this.rings[b.axis] || (this.rings[b.axis] = new Ring(CAP));
    if (!this.axisSelect.querySelector('option[value="' + b.axis + '"]')) {
      this.axisSelect.append(el("option", { value: b.axis }, b.axis));
    }
    const n = b.following_error.length, dt = n ? 1 / b.rate_hz : 0;
    for (let i = 0; i < n; i++) ring.push(b.t0_s + i * dt, b.following_error[i] * 1e6, b.current_a[i]);
    this.state[b.axis] = b.state;
    this.latest = Math.max(this.latest, b.t0_s + n * dt);
    this.stamps.push(performance.now());
    this.dirty = true;
    if (!document.getElementById("view-monitoring").hidden) requestAnimationFrame(() => this.frame());
  },

  tick() {
    const now = performance.now();
    this.stamps = this.stamps.filter((t) => now - t < 1000);
    const axes = Object.keys(this.rings).length;
    window.__machdr.monitorRate = this.stamps.length;
    if (axes) this.rate.textContent = this.stamps.length + " blocks/s from " + axes + " axes (" +
      Object.entries(this.state).map(([a, s]) => a + ": " + s).join(", ") + ")";
  },

  frame() {
    if (!this.dirty) return;
    this.dirty = false;
    const axes = Object.keys(this.rings).sort();
    this.draw(this.fe, axes, 1, "µm");
    this.draw(this.cur, axes, 2, "A");
    this.legend.replaceChildren(...axes.map((a, i) => el("span", {}, el("i", { style: null, "data-c": i }), a)));
    this.legend.querySelectorAll("i").forEach((e, i) => { e.style.background = COLORS[i % COLORS.length]; });
    window.__machdr.draws += 1;
  },

  draw(cv, axes, col, unit) {
    const g = cv.getContext("2d"), W = cv.width, H = cv.height, L = 64, R = 10, T = 8, B = 22;
    g.clearRect(0, 0, W, H);
    const t1 = this.latest, t0 = t1 - WINDOW_S;
    let lo = Infinity, hi = -Infinity;
    for (const a of axes) for (const it of this.rings[a].items()) if (it[0] >= t0) {
      lo = Math.min(lo, it[col]); hi = Math.max(hi, it[col]); }
    if (!isFinite(lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-9) { hi += 1e-3; lo -= 1e-3; }
    const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
    const x = (t) => L + (W - L - R) * (t - t0) / WINDOW_S, y = (v) => T + (H - T - B) * (hi - v) / (hi - lo);
    g.strokeStyle = "#e2e2e2"; g.fillStyle = "#555"; g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
    for (let k = 0; k <= 4; k++) {
      const v = lo + (hi - lo) * k / 4, yy = y(v);
      g.beginPath(); g.moveTo(L, yy); g.lineTo(W - R, yy); g.stroke();
      g.fillText(num(v, 3) + " " + unit, 2, yy + 4);
    }
    for (let s = 0; s <= WINDOW_S; s += 2) {
      const xx = x(t0 + s); g.beginPath(); g.moveTo(xx, T); g.lineTo(xx, H - B); g.stroke();
      g.fillText((s - WINDOW_S) + " s", xx - 12, H - 6);
    }
    axes.forEach((a, i) => {
      g.strokeStyle = COLORS[i % COLORS.length]; g.lineWidth = 1.3; g.beginPath();
      let first = true;
      for (const it of this.rings[a].items()) {
        if (it[0] < t0) continue;
        if (first) { g.moveTo(x(it[0]), y(it[col])); first = false; } else g.lineTo(x(it[0]), y(it[col]));
      }
      g.stroke();
    });
  },
};
