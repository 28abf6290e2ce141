// Monitoring view: one strip per axis of the machine file, each with its own scale and unit
// (following error in µm on linear axes, arcsec on rotary ones), its RMS and peak over the
// window, the motor current's RMS; a pause in the stream is drawn as a gap, not a line across
// it. Each axis keeps fixed-size ring buffers, so memory stays bounded however long the page is
// open; the strips redraw at most once per animation frame. States: capturing (the axis is
// excited), no data, offline (history only: no monitoring stream at all).
"use strict";
const WINDOW_S = 10, CAP = 4096, ARCSEC_PER_RAD = 206264.806;
const COLORS = ["#1f4e9c", "#d62728", "#1a9641", "#9467bd", "#e69500", "#17becf", "#8c564b"];

class Ring {
  constructor(n) { this.t = new Float64Array(n); this.fe = new Float32Array(n); this.cur = new Float32Array(n);
                   this.gap = new Uint8Array(n); this.n = n; this.head = 0; this.size = 0; }
  push(t, fe, cur, gap) { const h = this.head; this.t[h] = t; this.fe[h] = fe; this.cur[h] = cur; this.gap[h] = gap ? 1 : 0;
                          this.head = (h + 1) % this.n; this.size = Math.min(this.size + 1, this.n); }
  *items() { for (let i = 0; i < this.size; i++) { const k = (this.head - this.size + i + this.n) % this.n;
                                                  yield [this.t[k], this.fe[k], this.cur[k], this.gap[k]]; } }
}

const Monitoring = {
  id: "monitoring", root: null, rings: {}, state: {}, seen: {}, strips: {}, axes: [], latest: 0, dirty: false,
  stamps: [], live: null, ends: {}, capturingUntil: {},
  init(root) {
    this.root = root;
    this.rate = el("div", { id: "rate", class: "muted", role: "status", "aria-live": "polite" }, "connecting to the monitoring stream…");
    this.box = el("div", { id: "strips" });
    root.append(el("h2", {}, "Live monitoring"), this.rate,
      el("div", { class: "muted" }, "following error per axis over the last " + WINDOW_S + " s (µm on linear axes, arcsec on rotary axes); a gap is a pause in the stream"),
      this.box, this.captureForm());
    setInterval(() => this.tick(), 1000);
  },
  shown() { this.dirty = true; this.frame(); },

  // the axes of the machine file (with their kind), before any block arrives
  setAxes(info) {
    this.axes = info || [];
    // strips made by early blocks get their unit now, and every strip the file's order
    for (const a of this.axes) { const s = this.strip(a.axis); s.unit.textContent = "[" + this.unit(a.axis) + "]"; this.box.append(s.box); }
    for (const a of this.axes) if (!this.axisSelect.querySelector('option[value="' + a.axis + '"]'))
      this.axisSelect.append(el("option", { value: a.axis }, a.axis));
    this.dirty = true;
  },
  kind(axis) { const a = this.axes.find((x) => x.axis === axis); return a ? a.kind : "linear"; },
  unit(axis) { return this.kind(axis) === "rotary" ? "arcsec" : "µm"; },
  scale(axis) { return this.kind(axis) === "rotary" ? ARCSEC_PER_RAD : 1e6; },

  strip(axis) {
    if (this.strips[axis]) return this.strips[axis];
    const i = Object.keys(this.strips).length;
    const s = { canvas: el("canvas", { id: "strip-" + axis, class: "strip-canvas", width: 1100, height: 110,
                                       role: "img", "aria-label": "following error of axis " + axis }),
                stats: el("span", { class: "stats" }, "–"), unit: el("span", { class: "muted unit" }, "[" + this.unit(axis) + "]"), state: el("span", { class: "state" + (this.live === false ? " state-offline" : "") },
                                              this.live === false ? "offline" : "no data yet"), color: COLORS[i % COLORS.length] };
    s.box = el("div", { class: "strip", "data-axis": axis },
      el("div", { class: "head" }, el("b", {}, "Axis " + axis), s.unit, s.state, s.stats), s.canvas);
    this.box.append(s.box);
    this.strips[axis] = s;
    return s;
  },

  // the stream's hello: live (Zenoh) or history only (no monitoring at all)
  hello(h) {
    this.live = !!h.live;
    if (!this.live) {
      this.rate.textContent = "offline: this dashboard has no live connection (history only), so there is no monitoring stream; start it with --connect";
      this.rate.className = "state-offline";
      for (const s of Object.values(this.strips)) { s.state.textContent = "offline"; s.state.className = "state state-offline"; }
    }
  },

  captureForm() {
    const axis = el("select", { id: "cap-axis", "aria-label": "axis to capture" });
    const loop = el("select", { id: "cap-loop", "aria-label": "loop" }, ["both", "velocity", "position"].map((x) => el("option", { value: x }, x)));
    const dur = el("input", { id: "cap-duration", type: "number", min: "0.5", max: "120", step: "0.5", size: 5,
                              placeholder: "auto", "aria-label": "duration per loop in seconds" });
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
      el("label", { for: "cap-axis" }, "axis "), axis, " ", el("label", { for: "cap-loop" }, "loop "), loop, " ",
      el("label", { for: "cap-duration" }, "duration [s] "), dur, " ", go);
  },

  block(b) {
    window.__machdr.monitorBlocks += 1;
    const ring = this.rings[b.axis] || (this.rings[b.axis] = new Ring(CAP));
    this.strip(b.axis);
    if (!this.axisSelect.querySelector('option[value="' + b.axis + '"]')) this.axisSelect.append(el("option", { value: b.axis }, b.axis));
    const n = b.following_error.length, dt = n ? 1 / b.rate_hz : 0;   // kept in SI, scaled when drawn
    // a block that does not start where the last one ended follows a pause: a gap
    const end = this.ends[b.axis], gap = end !== undefined && b.t0_s - end > Math.max(3 * dt, 0.05);
    for (let i = 0; i < n; i++) ring.push(b.t0_s + i * dt, b.following_error[i], b.current_a[i], gap && i === 0);
    this.ends[b.axis] = b.t0_s + n * dt;
    // "capturing" holds 2 s after the last excited block: blocks of one capture may interleave
    const excited = b.state === "exciting" || b.activity === "capture" || b.activity === "verify";
    if (excited) this.capturingUntil[b.axis] = performance.now() + 2000;
    this.state[b.axis] = excited || performance.now() < (this.capturingUntil[b.axis] || 0) ? "capturing" : (b.activity || b.state || "idle");
    if (excited) { const st = this.strips[b.axis].state; st.textContent = "● capturing"; st.className = "state state-capturing"; }
    this.seen[b.axis] = performance.now();
    const sp = this.strips[b.axis];
    if (sp.box.classList.contains("stale") && !excited) {   // back: say so now, not at the next tick
      sp.box.classList.remove("stale"); sp.state.textContent = this.state[b.axis]; sp.state.className = "state";
    }
    this.latest = Math.max(this.latest, b.t0_s + n * dt);
    this.stamps.push(performance.now());
    this.dirty = true;
    if (!document.getElementById("view-monitoring").hidden) requestAnimationFrame(() => this.frame());
  },

  tick() {
    const now = performance.now();
    this.stamps = this.stamps.filter((t) => now - t < 1000);
    window.__machdr.monitorRate = this.stamps.length;
    if (this.live === false) return;
    const axes = Object.keys(this.rings).length;
    if (axes) { this.rate.textContent = this.stamps.length + " blocks/s from " + axes + " axes"; this.rate.className = "muted"; }
    else if (this.live) this.rate.textContent = "live, but no monitoring block yet (is the agent running?)";
    for (const [a, s] of Object.entries(this.strips)) {
      const fresh = this.seen[a] && now - this.seen[a] < 3000;
      const st = !this.seen[a] ? "no data yet" : now < (this.capturingUntil[a] || 0) ? "capturing" : fresh ? this.state[a] : "no data for " + Math.round((now - this.seen[a]) / 1000) + " s (stream paused or agent stopped)";
      s.state.textContent = (st === "capturing" ? "● capturing" : st);
      s.state.className = "state" + (st === "capturing" ? " state-capturing" : fresh ? "" : " state-offline");
      s.box.classList.toggle("stale", !fresh);
    }
  },

  frame() {
    if (!this.dirty) return;
    this.dirty = false;
    for (const a of Object.keys(this.rings)) this.draw(a);
    window.__machdr.draws += 1;
  },

  draw(axis) {
    const s = this.strips[axis], cv = s.canvas, ring = this.rings[axis];
    const w = Math.max(280, Math.floor(cv.parentElement.clientWidth || 1100));
    if (cv.width !== w) cv.width = w;
    const g = cv.getContext("2d"), W = cv.width, H = cv.height, L = 70, R = 8, T = 6, B = 18;
    g.clearRect(0, 0, W, H);
    const t1 = this.latest, t0 = t1 - WINDOW_S;
    const k = this.scale(axis);
    let lo = Infinity, hi = -Infinity, ss = 0, n = 0, peak = 0, cs = 0;
    for (const it of ring.items()) if (it[0] >= t0) {
      const v = it[1] * k;
      lo = Math.min(lo, v); hi = Math.max(hi, v); ss += v * v; cs += it[2] * it[2]; n++;
      peak = Math.max(peak, Math.abs(v)); }
    if (!isFinite(lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-6) { hi += 0.5; lo -= 0.5; }
    const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
    const unit = this.unit(axis);
    s.stats.textContent = n ? "RMS " + num(Math.sqrt(ss / n), 3) + " " + unit + ", peak " + num(peak, 3) + " " + unit +
                              "; current RMS " + num(Math.sqrt(cs / n), 3) + " A" : "–";
    const x = (t) => L + (W - L - R) * (t - t0) / WINDOW_S, y = (v) => T + (H - T - B) * (hi - v) / (hi - lo);
    const fg = cssVar("--grey", "#555"), grid = cssVar("--line", "#e2e2e2");
    g.strokeStyle = grid; g.fillStyle = fg; g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
    for (let k = 0; k <= 2; k++) {
      const v = lo + (hi - lo) * k / 2, yy = y(v);
      g.beginPath(); g.moveTo(L, yy); g.lineTo(W - R, yy); g.stroke();
      g.fillText(num(v, 3) + " " + unit, 2, yy + 4);
    }
    for (let t = 0; t <= WINDOW_S; t += 2) { const xx = x(t0 + t); g.fillText((t - WINDOW_S) + " s", xx - 12, H - 4); }
    g.strokeStyle = s.color; g.lineWidth = 1.3; g.beginPath();
    let first = true;
    for (const it of ring.items()) {
      if (it[0] < t0) continue;
      if (first || it[3]) { g.moveTo(x(it[0]), y(it[1] * k)); first = false; } else g.lineTo(x(it[0]), y(it[1] * k));
    }
    g.stroke();
  },
};
