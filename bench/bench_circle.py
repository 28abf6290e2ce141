"""Circle test on the simulator: run time of `machdr-sim circle` (realism on) on the MCU-5X at ISO
230-4 style radii and feeds, wall time against the simulated time of each axis (transient + the
evaluated revolution); then the quadrant glitches of the full design (Coulomb feedforward) against
the paper's p-pi design of the same machine (issue 14: >= 5x smaller), with what makes them up."""

from __future__ import annotations

import time

from machdr.cloud import engine
from machdr.shared import circle as circ
from machdr.shared import machine
from machdr.simulator import trajectory
from machdr.simulator.cli import virtual_circle

CASES = [("XY", 10.0, 500.0), ("XY", 10.0, 6000.0), ("XZ", 100.0, 2000.0)]   # plane, mm, mm/min
TARGET = 20.0        # × faster than real time, the slowest case
GLITCH_X = 5.0       # the issue's target: largest quadrant glitch × smaller than p-pi's


def _glitch_um(m, plane: str, gains: dict) -> float:
    """Largest |quadrant glitch| of the simulated circle R 10 mm at 6000 mm/min, µm."""
    d = virtual_circle(m, plane, gains, radius_mm=10.0, feed_mm_min=6000.0, periods=1, seed=1)
    return max(abs(g["height_um"]) for g in d["quadrant_glitches"])


def _realism(m, plane: str, **fields):
    data = m.model_dump()
    for a in plane:
        data["axes"][a]["realism"].update(fields)
    return machine.parse(data, "<bench>")


def glitches(name: str, m) -> bool:
    """p-pi against full, and the full design's glitch taken apart: without its Coulomb current,
    without friction (the measure's floor), and the screw's spring-back 2·Fc/k of each axis."""
    ppi, full = (engine.tune_machine(m, None, verify=False, circle=False, structure=s)
                 for s in ("p-pi", "full"))
    ok = True
    print(f"\n{name}: largest quadrant glitch, R 10 mm at 6000 mm/min (um; target full >= {GLITCH_X:g}x "
          "smaller than p-pi)")
    print(f"{'plane':5} {'p-pi':>6} {'full':>6} {'x':>5}  {'full, no coulomb_ff':>19} {'no friction':>11} "
          f"{'2Fc/k per axis':>16}")
    for plane in ("XY", "XZ"):
        g_p = {a.axis: a.after for a in ppi.axes if a.axis in plane}
        g_f = {a.axis: a.after for a in full.axes if a.axis in plane}
        p, f = _glitch_um(m, plane, g_p), _glitch_um(m, plane, g_f)
        no_ff = _glitch_um(m, plane, {a: g.update(coulomb_ff=0.0) for a, g in g_f.items()})
        floor = _glitch_um(_realism(m, plane, coulomb_friction=0.0), plane, g_f)
        spring = " ".join(f"{a} {2e6 * m.axes[a].realism.coulomb_friction / m.axes[a].plant.k:.2f}"
                          for a in plane)
        ok &= p >= GLITCH_X * f
        print(f"{plane:5} {p:6.2f} {f:6.2f} {p / f:5.1f}  {no_ff:19.2f} {floor:11.2f} {spring:>16}  "
              f"{'met' if p >= GLITCH_X * f else 'MISSED'}")
    return ok


def main() -> bool:
    from bench.bench_feedforward import variant
    m = machine.load("mcu5x")
    fs = m.machine.sample_rate_hz
    virtual_circle(m, "XY", radius_mm=1.0, freq_hz=8.0, periods=1)   # numba compile / cache load
    worst = float("inf")
    print(f"{'plane':5} {'R mm':>6} {'mm/min':>7} {'sim s':>7} {'wall s':>7} {'x real time':>12} "
          f"{'roundness um':>13}")
    for plane, r_mm, feed in CASES:
        f = circ.freq_hz(r_mm * 1e-3, feed / 60e3)
        names = trajectory.linear_axes(m, plane, 2)
        settle = max(trajectory.settle_time_s(m.axes[a], m.axes[a].gains) for a in names)
        n, _ = trajectory.samples(settle, f, 1, fs)
        t0 = time.perf_counter()
        d = virtual_circle(m, plane, radius_mm=r_mm, feed_mm_min=feed, periods=1, seed=1)
        wall = time.perf_counter() - t0
        factor = n / fs / wall
        worst = min(worst, factor)
        print(f"{plane:5} {r_mm:6g} {feed:7g} {n / fs:7.1f} {wall:7.2f} {factor:12.0f} "
              f"{d['roundness_um']:13.2f}")
    print(f"slowest case {worst:.0f}x real time (target >= {TARGET:.0f}x)")
    ok_m = glitches("mcu5x", m)
    ok_v = glitches("mcu5x, heavier tables on softer couplings", variant(m))
    print(f"\nglitch target (full >= {GLITCH_X:g}x smaller than p-pi on XY and XZ): mcu5x "
          f"{'met' if ok_m else 'NOT met'}, variant {'met' if ok_v else 'NOT met'}")
    return worst >= TARGET and ok_m and ok_v


if __name__ == "__main__":
    raise SystemExit(0 if main() else 1)
